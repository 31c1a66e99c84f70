"""Matching a neighbour's compressed features against the agent's own full feature set.

Nearest neighbours by L2 distance (PCA-projected RootSIFT) or Hamming distance (ORB), with
Lowe's ratio test on the two nearest own features and a mutual (cross) check: a pair is
kept only if each is the other's nearest neighbour.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba as nb
import numpy as np

from agent.vision.features import FeatureSet, PcaBasis
from protocol.feature_frame import FeatureFrame

#: descriptor kinds that are codes on the shipped PCA basis
PCA_KINDS = ("rootsift_pca_i8", "rootsift_pca_i4", "rootsift_pca_b3")


@dataclass(frozen=True)
class Matches:
    """Putative correspondences. ``query``: ``(M,)`` indices into the neighbour's features;
    ``train``: ``(M,)`` indices into the agent's own features; ``distance`` ``(M,)`` and
    ``ratio`` ``(M,)`` (nearest / second nearest distance, < 1)."""

    query: np.ndarray
    train: np.ndarray
    distance: np.ndarray
    ratio: np.ndarray
    rank: np.ndarray | None = None  # candidate rank per query (0 = nearest), multi-candidate

    @property
    def n(self) -> int:
        """Number of correspondences (rows)."""
        return int(self.query.shape[0])


def _empty() -> Matches:
    """No correspondences."""
    z = np.zeros(0, dtype=np.int64)
    return Matches(z, z, np.zeros(0), np.zeros(0))


@nb.njit(cache=True, nogil=True)
def _scan(d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One pass over a ``(Nq, Nt)`` distance matrix (Nt >= 2): per row the nearest column,
    its distance and the second-nearest distance; per column the nearest row (first index
    on ties, like ``argmin``)."""
    nq, nt = d.shape
    best = np.empty(nq, np.int64)
    first = np.empty(nq, d.dtype)
    second = np.empty(nq, d.dtype)
    col_best = np.zeros(nt, np.int64)
    col_d = np.full(nt, np.inf, d.dtype)
    for i in range(nq):
        b0 = np.inf
        b1 = np.inf
        k0 = 0
        for j in range(nt):
            v = d[i, j]
            if v < b0:
                b1 = b0
                b0 = v
                k0 = j
            elif v < b1:
                b1 = v
            if v < col_d[j]:
                col_d[j] = v
                col_best[j] = i
        best[i] = k0
        first[i] = b0
        second[i] = b1
    return best, first, second, col_best


def _select(d: np.ndarray, ratio: float, mutual: bool, squared: bool = False) -> Matches:
    """Ratio test + mutual check on a ``(Nq, Nt)`` distance matrix (``squared``: the
    matrix holds squared distances; the returned distances and ratios are not squared)."""
    nq, nt = d.shape
    if nq == 0 or nt < 2:
        return _empty()
    dd = np.ascontiguousarray(d, dtype=np.float64 if d.dtype == np.float64 else np.float32)
    best, first, second, back = _scan(dd)
    first = first.astype(np.float64)
    second = second.astype(np.float64)
    if squared:
        first = np.sqrt(np.maximum(first, 0.0))
        second = np.sqrt(np.maximum(second, 0.0))
    r = first / np.maximum(second, 1e-12)
    keep = r < ratio
    if mutual:
        keep &= back[best] == np.arange(nq)
    q = np.flatnonzero(keep)
    return Matches(q, best[q], first[q], r[q])


def match_l2(query: np.ndarray, train: np.ndarray, *, ratio: float = 0.85,
             mutual: bool = True) -> Matches:
    """Match ``(Nq, D)`` float descriptors against ``(Nt, D)`` by Euclidean distance."""
    q = np.asarray(query, np.float32)
    t = np.asarray(train, np.float32)
    if q.ndim != 2 or t.ndim != 2 or (len(q) and len(t) and q.shape[1] != t.shape[1]):
        raise ValueError(f"descriptor shapes {q.shape} and {t.shape} do not match")
    d2 = (q * q).sum(1)[:, None] + (t * t).sum(1)[None, :] - 2.0 * (q @ t.T)
    return _select(d2, ratio, mutual, squared=True)


def match_l2_candidates(query: np.ndarray, train: np.ndarray, *, k: int = 3,
                        ratio: float = 0.95, spread: float = 1.15) -> Matches:
    """Up to ``k`` candidates per query for geometric verification downstream.

    A query is kept when its nearest/second-nearest ratio is below ``ratio``; its rank-r
    candidate (r >= 1) is kept when its distance is within ``spread`` times the nearest.
    No mutual check (it would drop every candidate but the first). Rows of one query share
    ``query``; ``rank`` gives each row's rank.
    """
    q = np.asarray(query, np.float32)
    t = np.asarray(train, np.float32)
    if len(q) == 0 or len(t) < k + 1:
        return _empty()
    d2 = (q * q).sum(1)[:, None] + (t * t).sum(1)[None, :] - 2.0 * (q @ t.T)
    d = np.sqrt(np.maximum(d2, 0.0))
    part = np.argpartition(d, k, axis=1)[:, : k + 1]
    rows = np.arange(len(q))[:, None]
    order = np.argsort(d[rows, part], axis=1)
    idx = part[rows, order]  # (Nq, k+1) nearest first
    dd = d[rows, idx]
    r0 = dd[:, 0] / np.maximum(dd[:, 1], 1e-12)
    qs, ts, ds, rs, ks = [], [], [], [], []
    for r in range(k):
        keep = r0 < ratio if r == 0 else (r0 < ratio) & (dd[:, r] <= spread * dd[:, 0])
        qi = np.flatnonzero(keep)
        qs.append(qi)
        ts.append(idx[qi, r])
        ds.append(dd[qi, r])
        rs.append(dd[qi, r] / np.maximum(dd[qi, k], 1e-12))
        ks.append(np.full(len(qi), r))
    return Matches(np.concatenate(qs).astype(np.int64), np.concatenate(ts).astype(np.int64),
                   np.concatenate(ds), np.concatenate(rs), np.concatenate(ks).astype(np.int64))


_POPCOUNT = np.unpackbits(np.arange(256, dtype=np.uint8)[:, None], axis=1).sum(1).astype(np.uint8)


def match_hamming(query: np.ndarray, train: np.ndarray, *, ratio: float = 0.85,
                  mutual: bool = True) -> Matches:
    """Match ``(Nq, 32)`` uint8 binary descriptors by Hamming distance."""
    q = np.ascontiguousarray(query, np.uint8)
    t = np.ascontiguousarray(train, np.uint8)
    if len(q) == 0 or len(t) < 2:
        return _empty()
    d = _POPCOUNT[q[:, None, :] ^ t[None, :, :]].sum(axis=2, dtype=np.int32)
    return _select(d.astype(np.float64), ratio, mutual)


def own_descriptors_for(frame: FeatureFrame, own: FeatureSet, basis: PcaBasis | None
                        ) -> np.ndarray:
    """The agent's own descriptors in the space of the neighbour's frame (for PCA codes: all
    D projected dimensions; :func:`match_frame` uses the leading ones the frame carries)."""
    if frame.descriptor_kind in PCA_KINDS:
        if basis is None or basis.basis_id != frame.basis_id:
            raise ValueError(f"frame uses PCA basis {frame.basis_id}, have "
                             f"{None if basis is None else basis.basis_id}")
        return basis.project(own.descriptors)
    return own.descriptors  # sift_u8 and orb frames match the full descriptors


def match_frame(frame: FeatureFrame, own: FeatureSet, basis: PcaBasis | None, *,
                ratio: float = 0.9, own_projected: np.ndarray | None = None,
                candidates: int = 1) -> tuple[np.ndarray, np.ndarray, Matches]:
    """Match a received frame against the agent's own features.

    Returns ``(x_own (M, 2), x_neighbour (M, 2), matches)`` pixel coordinates.
    ``ratio`` 0.9 is looser than Lowe's 0.8: the gravity-aware prefilter and RANSAC of
    :mod:`agent.vision.neighbour_pose` remove the extra outliers, and with a few hundred
    features per frame every true match counts. ``own_projected`` may carry
    :func:`own_descriptors_for`'s result computed once per own frame (the same for every
    neighbour). ``candidates > 1`` (float descriptors only) returns up to that many
    candidates per neighbour feature (:func:`match_l2_candidates`): pass the returned
    ``matches`` to :func:`agent.vision.neighbour_pose.estimate_neighbour` so that geometric
    verification picks one per feature.
    """
    if frame.descriptor_kind == "orb":
        if own.kind != "orb":
            raise ValueError("ORB frame needs an ORB own feature set")
        m = match_hamming(frame.descriptors, own.descriptors, ratio=ratio)
    else:
        if own.kind != "sift":
            raise ValueError("SIFT frame needs a SIFT own feature set")
        own_d = own_projected if own_projected is not None else own_descriptors_for(
            frame, own, basis)
        if frame.descriptor_kind in PCA_KINDS:
            if basis is None:
                raise ValueError("PCA descriptors need the PCA basis")
            kind = frame.descriptor_kind
            q = (basis.dequantize(frame.descriptors) if kind.endswith("i8")
                 else basis.dequantize3(frame.descriptors) if kind.endswith("b3")
                 else basis.dequantize4(frame.descriptors))
            own_d = own_d[:, : q.shape[1]]  # nested PCA: a shorter code uses the leading dims
        else:
            q = frame.descriptors.astype(np.float32) / 255.0
        if candidates > 1:
            m = match_l2_candidates(q, own_d, k=candidates)
        else:
            m = match_l2(q, own_d, ratio=ratio)
    return own.keypoints[m.train], frame.keypoints_px()[m.query], m
