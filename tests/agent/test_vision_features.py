"""Feature extraction, grid selection, PCA codes and matching (pure cores + one render)."""

from __future__ import annotations

import numpy as np
import pytest

from agent.vision.features import (
    DEFAULT_I4_DIM,
    ExtractorOptions,
    close_pairs,
    extract,
    grid_select,
    load_basis,
    root_sift,
)
from agent.vision.match import match_hamming, match_l2, match_l2_candidates
from protocol.feature_frame import pack_nibbles, unpack_nibbles


def test_root_sift_is_unit_and_nonnegative() -> None:
    d = np.random.default_rng(0).integers(0, 200, (50, 128)).astype(np.float32)
    r = root_sift(d)
    assert np.allclose(np.linalg.norm(r, axis=1), 1.0, atol=1e-5) and (r >= 0).all()


def test_grid_select_spreads_and_keeps_priority_prefix() -> None:
    rng = np.random.default_rng(1)
    corner = rng.uniform(0, 60, (200, 2))  # a strong cluster in the top-left cell
    rest = np.column_stack([rng.uniform(0, 320, 40), rng.uniform(0, 240, 40)])
    kp = np.vstack([corner, rest])
    resp = np.concatenate([np.full(200, 10.0) + rng.random(200), rng.random(40)])
    idx = grid_select(kp, resp, 24, (320, 240), grid=(4, 3))
    cells = (np.clip(kp[idx, 0] // 80, 0, 3) + 4 * np.clip(kp[idx, 1] // 80, 0, 2)).astype(int)
    occupied = len(set(cells[:12]))
    assert occupied >= 10  # first round: one feature per (non-empty) cell
    assert len(set(idx.tolist())) == len(idx)
    d = np.linalg.norm(kp[idx][:, None] - kp[idx][None], axis=2) + np.eye(len(idx)) * 1e9
    assert d.min() >= 4.0
    assert np.array_equal(grid_select(kp, resp, 10, (320, 240)), idx[:10])
    roi = grid_select(kp, resp, 10, (320, 240), roi=(0.25, 0.25, 0.75, 0.75))
    inside = (kp[roi, 0] >= 80) & (kp[roi, 0] < 240) & (kp[roi, 1] >= 60) & (kp[roi, 1] < 180)
    n_inside = int(((kp[:, 0] >= 80) & (kp[:, 0] < 240) & (kp[:, 1] >= 60)
                    & (kp[:, 1] < 180)).sum())
    assert inside[: min(n_inside, 10)].all()


def test_close_pairs_equals_brute_force_with_ties_and_duplicates() -> None:
    rng = np.random.default_rng(3)
    for n in (0, 1, 2, 7, 300, 1200):
        kp = rng.uniform(0, [320, 240], (n, 2))
        if n > 20:  # integer positions (exact ties in x) and exact duplicates
            m = n // 10
            kp[:m] = np.round(kp[:m])
            kp[m:2 * m] = kp[:m]
        d = np.hypot(*(kp[:, None, :] - kp[None, :, :]).transpose(2, 0, 1))
        i, j = np.nonzero(np.triu(d < 4.0, k=1))
        want = set(zip(i.tolist(), j.tolist(), strict=True))
        got = close_pairs(kp, 4.0)
        assert got.shape[1] == 2 and np.all(got[:, 0] < got[:, 1])
        assert {tuple(p) for p in got.tolist()} == want and len(got) == len(want)


def test_pca_basis_is_orthonormal_nested_and_quantises_finely() -> None:
    b = load_basis()
    assert b.dim == 32 and b.mean.shape == (128,)
    gram = b.components @ b.components.T
    assert np.abs(gram - np.eye(32)).max() < 5e-3  # float16 storage
    d = root_sift(np.random.default_rng(2).integers(0, 100, (40, 128)).astype(np.float32))
    full = b.project(d)
    assert np.allclose(b.project(d, 12), full[:, :12])
    q = b.quantize(d, 32)
    assert q.dtype == np.int8 and q.shape == (40, 32)
    err = np.abs(b.dequantize(q) - full)
    assert (err <= b.steps / 2 + 1e-6).mean() > 0.95  # only clipped values exceed half a step
    q4 = b.quantize4(d, DEFAULT_I4_DIM)
    assert q4.min() >= -7 and q4.max() <= 7 and q4.shape == (40, DEFAULT_I4_DIM)
    assert np.array_equal(unpack_nibbles(pack_nibbles(q4), 40, DEFAULT_I4_DIM), q4)
    with pytest.raises(ValueError):
        b.quantize4(d, 15)


def test_three_bit_codes_are_midrise_cells_of_the_projection() -> None:
    b = load_basis()
    rng = np.random.default_rng(3)
    d = root_sift(rng.integers(0, 100, (500, 128)).astype(np.float32))
    y = b.project(d, 8)
    q = b.quantize3(d, 8)
    assert q.dtype == np.int8 and q.shape == (500, 8) and q.min() >= -4 and q.max() <= 3
    err = np.abs(b.dequantize3(q) - y)
    inner = (q > -4) & (q < 3)  # the two outer cells are open (clipped)
    assert inner.mean() > 0.5
    assert (err[inner] <= np.broadcast_to(b.steps3(8) / 2, err.shape)[inner] + 1e-6).all()
    with pytest.raises(ValueError):
        b.quantize3(d, 33)


def test_match_l2_recovers_a_permutation_and_rejects_ambiguous() -> None:
    rng = np.random.default_rng(3)
    train = rng.normal(size=(300, 16)).astype(np.float32)
    perm = rng.permutation(300)[:60]
    query = train[perm] + rng.normal(scale=0.05, size=(60, 16)).astype(np.float32)
    m = match_l2(query, train, ratio=0.8)
    assert m.n >= 58 and np.array_equal(m.train, perm[m.query])
    dup = np.vstack([train, train[:5] + 1e-4])  # twins: ratio test must drop them
    m2 = match_l2(query, dup, ratio=0.8)
    assert not set(m2.train.tolist()) & set(range(5))
    c = match_l2_candidates(query, train, k=3)
    assert (c.rank == 0).sum() >= 58 and set(c.query.tolist()) <= set(range(60))


def test_match_l2_agrees_with_a_brute_force_reference() -> None:
    """The compiled one-pass scan gives the textbook ratio test + mutual check."""
    rng = np.random.default_rng(5)
    for nq, nt, dim in ((1, 2, 8), (37, 200, 8), (195, 800, 8), (50, 3, 32)):
        q = rng.normal(size=(nq, dim)).astype(np.float32)
        t = rng.normal(size=(nt, dim)).astype(np.float32)
        d = np.linalg.norm(q[:, None].astype(np.float64) - t[None], axis=2)
        srt = np.sort(d, axis=1)
        best = np.argmin(d, axis=1)
        ratio = srt[:, 0] / srt[:, 1]
        mutual = np.argmin(d, axis=0)[best] == np.arange(nq)
        for r in (0.8, 0.95):
            ref = np.flatnonzero((ratio < r) & mutual)
            m = match_l2(q, t, ratio=r)
            assert np.array_equal(m.query, ref) and np.array_equal(m.train, best[ref])
            assert np.allclose(m.ratio, ratio[ref], atol=1e-4)
            assert np.allclose(m.distance, srt[ref, 0], atol=1e-4)
    assert match_l2(np.zeros((0, dim), np.float32), t).n == 0


def test_match_hamming_on_binary_descriptors() -> None:
    rng = np.random.default_rng(4)
    train = rng.integers(0, 256, (200, 32), dtype=np.uint8)
    perm = rng.permutation(200)[:40]
    query = train[perm].copy()
    flips = rng.integers(0, 32, 40)
    query[np.arange(40), flips] ^= 0x01  # one bit off
    m = match_hamming(query, train)
    assert m.n == 40 and np.array_equal(m.train, perm[m.query])
    assert np.all(m.distance == 1.0)


@pytest.fixture(scope="module")
def rendered():
    from sim_bridge.render import camera_pose_from_vehicle, create_renderer
    from sim_bridge.world import World

    world = World(2005)
    r = create_renderer(world)
    K = np.array([[160.0, 0, 160], [0, 160, 120], [0, 0, 1]])
    z = float(world.ground_height(40.0, 60.0))
    c, R = camera_pose_from_vehicle(np.array([40.0, 60.0, z + 20.0]), 0.02, -0.01, 0.4, 90.0)
    img = r.render(c, R, K, 320, 240)
    r.close()
    return img


def test_extract_sift_and_orb_on_a_render(rendered) -> None:
    fs = extract(rendered)
    assert fs.kind == "sift" and 200 <= fs.n <= 800 and fs.descriptors.shape == (fs.n, 128)
    assert np.all(np.diff(fs.responses) <= 0)
    assert np.allclose(np.linalg.norm(fs.descriptors, axis=1), 1.0, atol=1e-4)
    orb = extract(rendered, ExtractorOptions(method="orb", max_features=300))
    assert orb.kind == "orb" and orb.descriptors.dtype == np.uint8 and orb.n > 100
    assert extract(np.zeros((240, 320), np.uint8)).n == 0
    with pytest.raises(ValueError):
        extract(np.zeros((240, 320), np.float32))
