"""Neighbour pose: frame conventions on synthetic geometry, homography decomposition, the
gravity-aware prefilter, bad input, and the whole link on rendered pairs with known truth."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agent.vision import epipolar
from agent.vision.features import (
    DEFAULT_DESCRIPTOR,
    DEFAULT_FEATURES_PER_FRAME,
    link_feature_bytes,
    link_frame_bytes,
    make_feature_frame,
)
from agent.vision.homography import decompose_homography, planar_prefilter
from agent.vision.neighbour_pose import PoseOptions, ViewInfo, estimate_neighbour
from agent.vision.upright import upright_ransac
from bench import featurelink as fl
from bench.synthetic import true_relative
from protocol.budget import TLS_RECORD_BYTES, FeatureRatePlanner, wire_bytes
from sim_bridge.render import camera_pose_from_vehicle

K = np.array([[160.0, 0.0, 160.0], [0.0, 160.0, 120.0], [0.0, 0.0, 1.0]])


def ground(x, y):
    """Synthetic relief (m): gentle waves, +-1.4 m."""
    return 0.8 * np.sin(x / 7.0) + 0.6 * np.cos(y / 5.0)


def ned_to_enu(v):
    return np.array([v[1], v[0], -v[2]])


def synth_pair(own_yaw, fwd, right, up, rel_yaw, mount=90.0, alt=20.0, n=120, noise=0.3,
               outliers=0.0, seed=0, att=(0.03, -0.02, -0.025, 0.04)):
    """Matched pixels of ground points seen by two vehicles; returns x1, x2, own, nbr."""
    rng = np.random.default_rng(seed)
    p1 = np.array([10.0, 20.0, 0.0])
    p1[2] = ground(p1[0], p1[1]) + alt
    f = np.array([math.cos(own_yaw), math.sin(own_yaw), 0.0])
    r = np.array([-math.sin(own_yaw), math.cos(own_yaw), 0.0])
    d_ned = fwd * f + right * r + np.array([0.0, 0.0, -up])
    p2 = p1 + ned_to_enu(d_ned)
    c1, R1 = camera_pose_from_vehicle(p1, att[0], att[1], own_yaw, mount)
    c2, R2 = camera_pose_from_vehicle(p2, att[2], att[3], own_yaw + rel_yaw, mount)
    # ground points along camera-1 rays through random pixels
    uv = np.column_stack([rng.uniform(5, 315, 4 * n), rng.uniform(5, 235, 4 * n)])
    rays = (np.column_stack([uv, np.ones(len(uv))]) @ np.linalg.inv(K).T) @ R1.T
    pts = []
    for ray in rays:
        if ray[2] >= -0.05:
            continue
        lam = (c1[2] - ground(c1[0], c1[1])) / -ray[2]
        for _ in range(8):  # fixed point onto the relief
            q = c1 + lam * ray
            lam = (c1[2] - ground(q[0], q[1])) / -ray[2]
        pts.append(c1 + lam * ray)
    X = np.array(pts)

    def project(c, R):
        Xc = (X - c) @ R
        uvw = Xc @ K.T
        return uvw[:, :2] / uvw[:, 2:3], Xc[:, 2] > 0

    x1, v1 = project(c1, R1)
    x2, v2 = project(c2, R2)
    ok = v1 & v2 & (x2[:, 0] > 0) & (x2[:, 0] < 320) & (x2[:, 1] > 0) & (x2[:, 1] < 240)
    x1, x2 = x1[ok][:n], x2[ok][:n]
    x1 = x1 + rng.normal(0, noise, x1.shape)
    x2 = x2 + rng.normal(0, noise, x2.shape)
    k = int(outliers * len(x2))
    x2[:k] = np.column_stack([rng.uniform(0, 320, k), rng.uniform(0, 240, k)])
    own = ViewInfo(K, att[0], att[1], mount, float(c1[2] - ground(c1[0], c1[1])), 100)
    nbr = ViewInfo(K, att[2], att[3], mount, float(c2[2] - ground(c2[0], c2[1])), 140)
    truth, yaw_t = true_relative(p1, own_yaw, p2, own_yaw + rel_yaw)
    return x1, x2, own, nbr, truth, yaw_t


@pytest.mark.parametrize("own_yaw_deg", [0.0, 30.0, -120.0])
def test_position_is_in_own_horizontal_frame(own_yaw_deg: float) -> None:
    """Neighbour 8 m ahead, 3 m right and 1 m above, rotated 20 deg clockwise: the estimate
    reads (8, 3, -1) in x forward / y right / z down, whatever the own heading."""
    x1, x2, own, nbr, truth, yaw_t = synth_pair(math.radians(own_yaw_deg), 8.0, 3.0, 1.0,
                                                math.radians(20.0), outliers=0.3)
    assert np.allclose(truth, [8.0, 3.0, -1.0], atol=1e-9)
    assert yaw_t == pytest.approx(math.radians(20.0))
    est = estimate_neighbour(x1, x2, own, nbr)
    assert est.ok, est.reason
    assert np.linalg.norm(est.position_m - truth) < 0.03 * np.linalg.norm(truth)
    assert est.bearing_rad == pytest.approx(math.atan2(3.0, 8.0), abs=math.radians(1.0))
    assert est.relative_yaw_rad == pytest.approx(math.radians(20.0), abs=math.radians(0.5))
    assert est.distance_m == pytest.approx(math.hypot(8.0, 3.0), rel=0.03)
    assert est.model in ("E", "H") and est.num_inliers >= 40
    assert (est.stamp_own_us, est.stamp_neighbour_us) == (100, 140)
    assert 0 < est.quality <= 1 and 0 < est.sigma_m < 1.0


def test_forward_camera_behind_and_left() -> None:
    x1, x2, own, nbr, truth, _ = synth_pair(0.7, -6.0, -4.0, 0.0, math.radians(-10.0),
                                            mount=0.0, alt=40.0, n=150, att=(0.02, -0.3, 0.0,
                                                                             -0.3))
    est = estimate_neighbour(x1, x2, own, nbr)
    assert est.ok, est.reason
    assert est.position_m[0] < 0 and est.position_m[1] < 0  # behind and to the left
    assert np.linalg.norm(est.position_m - truth) < 0.15 * np.linalg.norm(truth)


def test_true_relative_conventions() -> None:
    # own heading east (NED yaw +90 deg); neighbour 5 m east, 2 m north -> ahead and left
    p, yaw = true_relative(np.zeros(3), math.pi / 2, np.array([5.0, 2.0, 1.0]), math.pi)
    assert np.allclose(p, [5.0, -2.0, -1.0]) and yaw == pytest.approx(math.pi / 2)


def test_decompose_homography_recovers_motion_and_plane() -> None:
    rng = np.random.default_rng(4)
    ang = 0.3
    R = np.array([[math.cos(ang), -math.sin(ang), 0], [math.sin(ang), math.cos(ang), 0],
                  [0, 0, 1.0]])
    t = np.array([0.3, -0.1, 0.05])
    nrm = np.array([0.1, 0.05, 1.0]) / np.linalg.norm([0.1, 0.05, 1.0])
    G = (R + np.outer(t, nrm)) * -2.7  # any scale and sign
    m = rng.normal(size=(20, 3)) * [0.5, 0.5, 0] + [0, 0, 1]
    X = m * (1.0 / (m @ nrm))[:, None]  # points on the plane nrm . X = 1
    n = X @ R.T + t
    sols = decompose_homography(G, m, n / n[:, 2:3])
    assert len(sols) == 4
    good = [(Rs, Ts, Ns) for Rs, Ts, Ns in sols if np.all(m @ Ns > 0)]
    errs = [np.abs(Rs - R).max() + np.abs(Ts - t).max() + np.abs(Ns - nrm).max()
            for Rs, Ts, Ns in good]
    assert min(errs) < 1e-8


def test_planar_prefilter_finds_ground_inliers_among_outliers() -> None:
    x1, x2, own, nbr, _, _ = synth_pair(0.2, 5.0, -6.0, 0.0, 1.0, outliers=0.6, seed=5)
    fit = planar_prefilter(x1, x2, own, nbr, rng=np.random.default_rng(0))
    assert fit is not None
    k = int(0.6 * len(x1))
    assert fit.inliers[k:].mean() > 0.9 and fit.inliers[:k].mean() < 0.1
    assert abs(abs(fit.a) - 1.0) < 0.05


def test_upright_ransac_finds_few_inliers_among_many_outliers() -> None:
    x1, x2, own, nbr, _, _ = synth_pair(0.4, 6.0, 4.0, 0.5, 0.8, outliers=0.75, seed=6, n=60)
    mask = upright_ransac(epipolar.rays(x1, own.K), epipolar.rays(x2, nbr.K), own, nbr, 3.0,
                          rng=np.random.default_rng(1))
    assert mask is not None
    k = int(0.75 * len(x1))
    assert mask[k:].mean() > 0.9 and mask[:k].mean() < 0.1


def test_bad_input_is_reported_not_raised() -> None:
    x1, x2, own, nbr, _, _ = synth_pair(0.0, 5.0, 0.0, 0.0, 0.0)
    assert estimate_neighbour(x1[:5], x2[:5], own, nbr).reason == "too_few_matches"
    bad = x1.copy()
    bad[3, 0] = np.nan
    assert estimate_neighbour(bad, x2, own, nbr).reason == "non_finite"
    rnd = np.random.default_rng(0).uniform(0, 240, x2.shape)
    r = estimate_neighbour(x1, rnd, own, nbr)
    assert not r.ok and np.isnan(r.position_m).all()
    no_alt = ViewInfo(K, 0.0, 0.0, 90.0, 0.0)
    assert estimate_neighbour(x1, x2, no_alt, nbr).reason == "no_altitude"
    with pytest.raises(ValueError):
        estimate_neighbour(x1, x2[:-1], own, nbr)
    # a rotation the IMUs rule out (neighbour claims a 10 deg roll it does not have)
    lying = ViewInfo(K, nbr.roll_rad + math.radians(10), nbr.pitch_rad, 90.0, nbr.altitude_m)
    r = estimate_neighbour(x1, x2, own, lying, PoseOptions(prefilter=False))
    assert not r.ok and r.reason == "impossible_rotation"


def test_default_setting_plan_fits_half_the_link() -> None:
    s = fl.SETTINGS[fl.DEFAULT]
    fs = fl.FeatureSet(np.zeros((0, 2)), np.zeros((0, 128), np.float32), np.zeros(0),
                       np.zeros(0), "sift", (320, 240))
    header = len(fl.encode_frame(fs, s, ViewInfo(K, 0.0, 0.0, 90.0, 20.0)))
    assert s.descriptor == DEFAULT_DESCRIPTOR and s.features == DEFAULT_FEATURES_PER_FRAME == 225
    fb = link_feature_bytes(320, 240, s.descriptor, s.dim)

    # the half-link figure is the plain-TCP one (tls=False); over mutual TLS (the default)
    # each frame carries one 22 B TLS record more: checked below
    def planner(budget: float, hdr: int, guard_s: float = 0.0,
                tls: bool = False) -> FeatureRatePlanner:
        return FeatureRatePlanner(budget_bytes_per_s=budget, header_bytes=hdr, feature_bytes=fb,
                                  target_rate_hz=2.0, max_features=s.features, guard_s=guard_s,
                                  frame_bytes=lambda n: link_frame_bytes(hdr, n, 320, 240),
                                  tls=tls)

    mean = planner(2500, header).plan()
    assert mean.features == s.features and mean.rate_hz >= 2.0
    assert mean.wire_bytes_per_s <= 2500
    secure = planner(2500, header, tls=True).plan()  # TLS records: 2 features fewer
    assert secure.features >= s.features - 2 and secure.rate_hz >= 2.0
    assert secure.wire_bytes_per_s <= 2500
    # the planner's size bound holds for real frames, tightly, even with the worst-case
    # header (largest ids and stamps), and still fits 2.5 KB/s at 2 Hz
    rng = np.random.default_rng(0)
    kp = np.column_stack([rng.uniform(0, 320, 400), rng.uniform(0, 240, 400)])
    full = fl.FeatureSet(kp, rng.random((400, 128), np.float32),
                         rng.random(400, np.float32), np.ones(400, np.float32), "sift",
                         (320, 240))
    kw = dict(sender=65535, sequence=2**32 - 1, stamp_us=2**62, K=K, mount_pitch_deg=90.0,
              altitude_m=20.0, roll_rad=0.0, pitch_rad=0.0)
    big = make_feature_frame(full, s.features, **kw).encode()
    probe = make_feature_frame(full, 0, **kw).encode()
    worst = planner(2500, len(probe))
    bound = worst.frame_wire(s.features)
    assert wire_bytes(len(big), tls=False) <= bound <= wire_bytes(len(big), tls=False) + 16
    assert 2 * bound <= 2500
    for n in (1, 20, 100, 400):  # the bound holds at every count
        data = make_feature_frame(full, n, **kw).encode()
        assert len(data) <= link_frame_bytes(len(probe), n, 320, 240)
    # on a 5 KB/s link less a status share, with the 0.1 s transmit-jitter guard
    link = planner(4700, header, guard_s=0.1).plan()
    assert link.features == s.features and link.rate_hz >= 2.0
    link = planner(4700, header, guard_s=0.1, tls=True).plan()
    assert link.features == s.features and link.rate_hz >= 2.0


@pytest.fixture(scope="module")
def down_pairs():
    return fl.make_pairs("down20", 8, seed=11, world_seeds=(2006,))


def test_rendered_downward_pairs_end_to_end(down_pairs) -> None:
    """Render -> extract -> select -> encode -> decode -> match -> pose, against truth."""
    r = fl.evaluate(down_pairs, fl.SETTINGS[fl.DEFAULT])
    # half the link on the plain-TCP model; the wire figure now counts the one TLS record
    # per frame of the secure default (protocol.budget.TLS_RECORD_BYTES, 2 frames/s)
    assert r["bytes_per_frame_med"] <= 1200
    assert r["wire_kbps_max"] <= 2.5 + 2 * TLS_RECORD_BYTES / 1000.0
    assert r["success_rate"] >= 0.75, r
    assert r["rot_err_med_deg"] <= 0.5 and r["relpos_err_med_pct"] <= 3.0, r
