"""QuEst minimal solver: relative pose from 5 ray correspondences, batched over samples.

Model (Fathian et al., RA-L 2018): rays ``m_i`` (view 1) and ``n_i`` (view 2), any per-ray
scale, with ``z_i R m_i + t = z'_i n_i`` (``X_cam2 = R @ X_cam1 + t``). The rotation is a
Hamilton quaternion ``q = (w, x, y, z)`` and ``R(q)`` is written homogeneously as
``sum_k mu_k(q) R_k`` over the 10 quadratic monomials. Eliminating depths and ``t``
gives 10 quartics in ``q``; multiplied by ``w, x, y, z`` they form a 40x56 linear system
in the degree-5 monomials whose 20-dimensional null space holds the solutions. The
action of ``x/w`` on that null space (a 20x20 matrix) has the solutions as eigenvectors;
the quaternion is read off the eigenvector without root finding. Translation and depths
then follow in closed form.

Two implementations, float64, batched (rays come in as ``(B, 5, 3)``):
- :func:`solve_batch`: numpy reference (complete-QR null space, least-squares action);
- :func:`hypotheses`: the fast path used by RANSAC, compiled with numba
  (:mod:`agent.vision.quest_kernels`): the system, an elimination template (the 20
  monomials divisible by w^2 as basis; forward elimination only), the eigenvalues alone
  of the 20x20 action (:mod:`agent.vision.eigen_kernels`), and each kept eigenvector by
  back-substitution on a 10x10 system; samples whose template pivots are tiny or whose
  eigenvalue iteration fails fall back to the reference route.
Both keep the phase-aligned real parts of complex solutions (optionally polished on
the sample), add twisted pairs (recovering rotations near 180 deg, where the x/w action
degenerates) and report cheirality. Pure rotation makes the system lose rank: flagged
by :func:`solve_batch`; :func:`rotation_only_batch` is the fallback solve.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import combinations, combinations_with_replacement
from typing import Any

import numpy as np

from agent.vision import quest_kernels as qk
from agent.vision import ransac_kernels as kernels
from agent.vision.epipolar import cross3


def _monomials(degree: int) -> np.ndarray:
    """Exponent rows ``(n, 4)`` of all degree-``degree`` monomials in (w, x, y, z)."""
    out = []
    for combo in combinations_with_replacement(range(4), degree):
        e = [0, 0, 0, 0]
        for v in combo:
            e[v] += 1
        out.append(e)
    return np.array(out, dtype=np.int64)


MONO2 = _monomials(2)  # 10: w2 wx wy wz x2 xy xz y2 yz z2
MONO4 = _monomials(4)  # 35
MONO5 = _monomials(5)  # 56
_INDEX5 = {tuple(e): i for i, e in enumerate(MONO5)}
_INDEX4 = {tuple(e): i for i, e in enumerate(MONO4)}


def _rotation_basis() -> np.ndarray:
    """``(10, 3, 3)`` constant matrices ``R_k`` with ``R(q) = sum_k mu_k(q) R_k``."""
    rk = np.zeros((10, 3, 3))
    table = {
        (2, 0, 0, 0): np.eye(3),
        (0, 2, 0, 0): np.diag([1.0, -1.0, -1.0]),
        (0, 0, 2, 0): np.diag([-1.0, 1.0, -1.0]),
        (0, 0, 0, 2): np.diag([-1.0, -1.0, 1.0]),
        (1, 1, 0, 0): np.array([[0, 0, 0], [0, 0, -2], [0, 2, 0]], dtype=float),
        (1, 0, 1, 0): np.array([[0, 0, 2], [0, 0, 0], [-2, 0, 0]], dtype=float),
        (1, 0, 0, 1): np.array([[0, -2, 0], [2, 0, 0], [0, 0, 0]], dtype=float),
        (0, 1, 1, 0): np.array([[0, 2, 0], [2, 0, 0], [0, 0, 0]], dtype=float),
        (0, 1, 0, 1): np.array([[0, 0, 2], [0, 0, 0], [2, 0, 0]], dtype=float),
        (0, 0, 1, 1): np.array([[0, 0, 0], [0, 0, 2], [0, 2, 0]], dtype=float),
    }
    for k, e in enumerate(MONO2):
        rk[k] = table[tuple(e)]
    return rk


R_BASIS = _rotation_basis()


def _product_map() -> np.ndarray:
    """``(100, 35)``: flattened outer product of two quadratics -> quartic coefficients."""
    p = np.zeros((10, 10, 35))
    for a, ea in enumerate(MONO2):
        for b, eb in enumerate(MONO2):
            p[a, b, _INDEX4[tuple(ea + eb)]] = 1.0
    return p.reshape(100, 35)


_PROD = _product_map()
#: ``_MUL[v]``: degree-5 index of (v-th variable) x (each degree-4 monomial), shape (4, 35).
_MUL = np.array([[_INDEX5[tuple(e + np.eye(4, dtype=np.int64)[v])] for e in MONO4]
                 for v in range(4)])
#: ``_READ[v]``: degree-5 indices of v^4 * (w, x, y, z): read-off groups, shape (4, 4).
_READ = np.array([[_INDEX5[tuple(4 * np.eye(4, dtype=np.int64)[v] + np.eye(4, dtype=np.int64)[c])]
                   for c in range(4)] for v in range(4)])
PAIRS = np.array(list(combinations(range(5), 2)))  # 10 (i, j), i < j
TRIPLES = np.array(list(combinations(range(5), 3)))  # 10 (i, j, k)
_PAIR_INDEX = {tuple(p): r for r, p in enumerate(PAIRS)}
_TRI_IJ = np.array([_PAIR_INDEX[(i, j)] for i, j, _ in TRIPLES])
_TRI_IK = np.array([_PAIR_INDEX[(i, k)] for i, _, k in TRIPLES])
_TRI_PAIRS = np.column_stack([_TRI_IJ, _TRI_IK])
#: Quartics used for the 36x56 system (the 10th is generically in the span of the rest).
N_QUARTICS_USED = 9
#: LM steps polishing the real part of a complex solution on its own 5 points.
POLISH_ITERATIONS = 5


@dataclass(frozen=True)
class QuestCandidates:
    """All candidate poses from a batch of minimal samples (``M`` candidates in total).

    R: ``(M, 3, 3)`` rotations, t: ``(M, 3)`` unit translations (``X2 = R X1 + t``).
    sample: ``(M,)`` int index of the sample each candidate came from.
    real: ``(M,)`` bool, True if from a real eigenvalue (False: real part of a complex one).
    depths1, depths2: ``(M, 5)`` depths of the sample points along the given rays
    (for unit t; in units of the ray's own scale).
    cheiral: ``(M,)`` bool, all 10 depths positive.
    degenerate: ``(B,)`` bool per sample: the 36x56 system lost rank (near-pure rotation
    or a degenerate configuration), candidates of such samples are unreliable.
    """

    R: np.ndarray
    t: np.ndarray
    sample: np.ndarray
    real: np.ndarray
    depths1: np.ndarray
    depths2: np.ndarray
    cheiral: np.ndarray
    degenerate: np.ndarray


def quartic_coefficients(m: np.ndarray, n: np.ndarray) -> np.ndarray:
    """``(B, 10, 35)`` coefficients of the 10 QuEst quartics for rays ``(B, 5, 3)``.

    Quartic for the triple (i, j, k): ``num_ij den_ik - den_ij num_ik`` where
    ``num_ij = n_j^T R (m_i x m_j)`` and ``den_ij = (n_j x n_i)^T R m_j``.
    """
    mi, mj = m[:, PAIRS[:, 0]], m[:, PAIRS[:, 1]]
    ni, nj = n[:, PAIRS[:, 0]], n[:, PAIRS[:, 1]]
    num = np.einsum("kab,...a,...b->...k", R_BASIS, nj, cross3(mi, mj))  # (B, 10, 10)
    den = np.einsum("kab,...a,...b->...k", R_BASIS, cross3(nj, ni), mj)
    bsz = m.shape[0]
    outer = (num[:, _TRI_IJ, :, None] * den[:, _TRI_IK, None, :]
             - den[:, _TRI_IJ, :, None] * num[:, _TRI_IK, None, :])
    return (outer.reshape(bsz, 10, 100) @ _PROD).reshape(bsz, 10, 35)


def degree5_system(coef4: np.ndarray, n_quartics: int = N_QUARTICS_USED) -> np.ndarray:
    """``(B, 4 n_quartics, 56)``: each quartic times w, x, y, z over the degree-5 monomials."""
    bsz = coef4.shape[0]
    a = np.zeros((bsz, n_quartics, 4, 56))
    for v in range(4):
        a[:, :, v, _MUL[v]] = coef4[:, :n_quartics]
    return a.reshape(bsz, 4 * n_quartics, 56)


def quat_to_rotation(q: np.ndarray) -> np.ndarray:
    """``(..., 4)`` quaternions (w, x, y, z), any norm -> ``(..., 3, 3)`` rotations."""
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    r = np.empty(q.shape[:-1] + (3, 3))
    r[..., 0, 0] = w * w + x * x - y * y - z * z
    r[..., 0, 1] = 2 * (x * y - w * z)
    r[..., 0, 2] = 2 * (x * z + w * y)
    r[..., 1, 0] = 2 * (x * y + w * z)
    r[..., 1, 1] = w * w - x * x + y * y - z * z
    r[..., 1, 2] = 2 * (y * z - w * x)
    r[..., 2, 0] = 2 * (x * z - w * y)
    r[..., 2, 1] = 2 * (y * z + w * x)
    r[..., 2, 2] = w * w - x * x - y * y + z * z
    return r


def translation_and_depths(R: np.ndarray, m: np.ndarray, n: np.ndarray
                           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closed-form unit ``t`` and depths for rotations ``(M, 3, 3)`` and rays ``(M, P, 3)``.

    ``t`` is the least-squares null vector of ``c_i = (R m_i) x n_i`` (smallest eigenvector
    of ``sum c_i c_i^T``), its sign chosen so most depths are positive. Depths ``(M, P)``
    solve ``z R m + t = z' n`` per point in least squares.
    """
    rm = np.einsum("mab,mpb->mpa", R, m)
    c = cross3(rm, n)
    _, vec = np.linalg.eigh(np.einsum("mpa,mpb->mab", c, c))
    t = vec[:, :, 0]
    # 2x2 normal equations of [rm, -n] [z, z']^T = -t.
    a11 = np.einsum("mpa,mpa->mp", rm, rm)
    a22 = np.einsum("mpa,mpa->mp", n, n)
    a12 = -np.einsum("mpa,mpa->mp", rm, n)
    b1 = -np.einsum("mpa,ma->mp", rm, t)
    b2 = np.einsum("mpa,ma->mp", n, t)
    det = a11 * a22 - a12 * a12
    det = np.where(np.abs(det) < 1e-300, 1e-300, det)
    z1 = (a22 * b1 - a12 * b2) / det
    z2 = (a11 * b2 - a12 * b1) / det
    flip = np.sum(z1 > 0, axis=1) + np.sum(z2 > 0, axis=1) < m.shape[1]
    sgn = np.where(flip, -1.0, 1.0)
    return t * sgn[:, None], z1 * sgn[:, None], z2 * sgn[:, None]


def _real_part_aligned(x: np.ndarray) -> np.ndarray:
    """Real part of complex vectors ``(M, 56)`` after the phase that maximises it.

    The phase is chosen on the 16 read-off entries (the quaternion groups), so the
    quaternion read from a complex solution is as real as a common phase can make it.
    """
    r = x[:, _READ.ravel()]
    a, b = r.real, r.imag
    aa = np.sum(a * a, axis=-1)
    bb = np.sum(b * b, axis=-1)
    ab = np.sum(a * b, axis=-1)
    th = 0.5 * np.arctan2(2.0 * ab, aa - bb)
    return np.cos(th)[..., None] * x.real + np.sin(th)[..., None] * x.imag


def null_space_batch(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Null basis ``(B, 56, 20)`` of ``(B, 36, 56)`` systems via complete QR of ``a^T``.

    Also returns ``(B,)`` the rank indicator ``|r_36| / |r_1|`` (tiny = rank lost).
    """
    q, r = np.linalg.qr(np.swapaxes(a, 1, 2), mode="complete")
    rank_ratio = np.abs(r[:, a.shape[1] - 1, a.shape[1] - 1]) / np.maximum(
        np.abs(r[:, 0, 0]), 1e-300)
    return q[:, :, a.shape[1]:], rank_ratio


def _least_squares_action(null: np.ndarray) -> np.ndarray:
    """``(B, 20, 20)`` action of x/w on null bases ``(B, 56, 20)`` (least squares)."""
    a0 = null[:, _MUL[0], :]  # w * (degree-4 monomials)
    a1 = null[:, _MUL[1], :]  # x * (degree-4 monomials)
    q0, r0 = np.linalg.qr(a0)
    with np.errstate(all="ignore"):
        try:
            return np.linalg.solve(r0, np.swapaxes(q0, 1, 2) @ a1)
        except np.linalg.LinAlgError:
            out = np.full((null.shape[0], 20, 20), np.nan)
            for b in range(null.shape[0]):
                try:
                    out[b] = np.linalg.solve(r0[b], q0[b].T @ a1[b])
                except np.linalg.LinAlgError:
                    pass
            return out


def solution_vectors(
    m: np.ndarray,
    n: np.ndarray,
    *,
    keep_complex: bool = True,
    complex_ratio_max: float = 1.0,
    rank_tol: float = 1e-9,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Real degree-5 solution vectors of ``B`` samples of rays ``(B, 5, 3)``.

    Returns ``(x, sample, real, degenerate, m_unit, n_unit)``: ``x`` ``(M, 56)`` monomial
    vectors (phase-aligned real parts for complex eigenvalues), ``sample`` ``(M,)`` the
    sample index, ``real`` ``(M,)`` True for real eigenvalues, ``degenerate`` ``(B,)`` rank
    loss flags, and the unit-normalised rays.
    """
    m = np.asarray(m, dtype=np.float64)
    n = np.asarray(n, dtype=np.float64)
    if m.ndim != 3 or m.shape[1:] != (5, 3) or n.shape != m.shape:
        raise ValueError(f"rays must both be (B, 5, 3); got {m.shape} and {n.shape}")
    # Rays of unit length keep the system well scaled.
    m = m / np.linalg.norm(m, axis=2, keepdims=True)
    n = n / np.linalg.norm(n, axis=2, keepdims=True)
    coef = quartic_coefficients(m, n)
    coef /= np.maximum(np.linalg.norm(coef, axis=2, keepdims=True), 1e-300)
    null, rank_ratio = null_space_batch(degree5_system(coef))
    degenerate = ~(rank_ratio > rank_tol)
    act = _least_squares_action(null)
    ok = np.all(np.isfinite(act), axis=(1, 2))
    act[~ok] = 0.0
    lam, vec = np.linalg.eig(act)
    rel = np.abs(lam.imag) / np.maximum(np.abs(lam), 1e-300)
    is_real = rel <= 1e-10
    keep = is_real.copy()
    if keep_complex:
        keep |= (lam.imag > 0) & (rel <= complex_ratio_max)
    keep &= ok[:, None]
    bi, ei = np.nonzero(keep)
    # Solution vectors N c of the kept eigenvectors only.
    nb_ = null[bi]
    v = vec[bi, :, ei]
    xs = (nb_ @ v.real[:, :, None])[:, :, 0] + 1j * (nb_ @ v.imag[:, :, None])[:, :, 0]
    x = _real_part_aligned(xs)  # (M, 56)
    return x, bi, is_real[bi, ei], degenerate, m, n


def solve_batch(
    m: np.ndarray,
    n: np.ndarray,
    *,
    keep_complex: bool = True,
    complex_ratio_max: float = 1.0,
    twisted: bool = True,
    rank_tol: float = 1e-9,
    polish_iterations: int = POLISH_ITERATIONS,
) -> QuestCandidates:
    """All QuEst candidates for ``B`` minimal samples of rays ``m``, ``n`` ``(B, 5, 3)``.

    keep_complex: also return the (phase-aligned) real parts of complex eigenvectors whose
    eigenvalue has ``|Im| / |lambda| <= complex_ratio_max`` (one per conjugate pair).
    twisted: add each candidate's twisted pair ``(2 t t^T - I) R`` (same essential matrix)
    so that a rotation near 180 deg, badly read off the x/w action, is recovered through
    its well-conditioned partner. polish_iterations: a complex solution's real part is not
    an exact solution; that many LM steps on the sample's own 5 Sampson errors move it to
    the nearest real near-solution, added as a further candidate (0: off). Cheirality is
    reported, not enforced.
    """
    x, bi, real, degenerate, m, n = solution_vectors(
        m, n, keep_complex=keep_complex, complex_ratio_max=complex_ratio_max,
        rank_tol=rank_tol)
    groups = x[:, _READ]  # (M, 4 groups, 4)
    best = np.argmax(np.sum(groups * groups, axis=2), axis=1)
    q = groups[np.arange(len(best)), best]
    good = np.linalg.norm(q, axis=1) > 0
    q, bi, real = q[good], bi[good], real[good]
    R = quat_to_rotation(q)
    if polish_iterations > 0 and np.any(~real):
        idx = np.nonzero(~real)[0]
        t0, _, _ = translation_and_depths(R[idx], m[bi[idx]], n[bi[idx]])
        mask = np.ones(5, dtype=bool)
        Rp = np.array([kernels.refine_pose(R[i], t0[j], np.ascontiguousarray(m[bi[i]]),
                                           np.ascontiguousarray(n[bi[i]]), mask, True,
                                           polish_iterations, 0.0)[0]
                       for j, i in enumerate(idx)])
        R = np.concatenate([R, Rp.reshape(-1, 3, 3)])
        bi = np.concatenate([bi, bi[idx]])
        real = np.concatenate([real, real[idx]])
    mm, nn = m[bi], n[bi]
    t, z1, z2 = translation_and_depths(R, mm, nn)
    if twisted:
        tw = 2.0 * t[:, :, None] * t[:, None, :] - np.eye(3)
        R2 = tw @ R
        t2, z1b, z2b = translation_and_depths(R2, mm, nn)
        R = np.concatenate([R, R2])
        t = np.concatenate([t, t2])
        z1 = np.concatenate([z1, z1b])
        z2 = np.concatenate([z2, z2b])
        bi = np.concatenate([bi, bi])
        real = np.concatenate([real, real])
    cheiral = np.all(z1 > 0, axis=1) & np.all(z2 > 0, axis=1)
    return QuestCandidates(R=R, t=t, sample=bi, real=real, depths1=z1, depths2=z2,
                           cheiral=cheiral, degenerate=degenerate)


def rotation_only_batch(m: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Pure-rotation fallback: ``(B, 3, 3)`` least-squares ``R`` with ``n ~ R m`` (Kabsch).

    Rays ``(B, P, 3)`` of any scale (normalised here). Used when the sample is consistent
    with a rotation alone, where the 5-point system loses rank.
    """
    m = m / np.linalg.norm(m, axis=2, keepdims=True)
    n = n / np.linalg.norm(n, axis=2, keepdims=True)
    h = np.einsum("bpa,bpc->bac", n, m)
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(u @ vt))
    u[:, :, 2] *= d[:, None]
    return u @ vt


def solve(m: np.ndarray, n: np.ndarray, **kwargs: Any) -> list[tuple[np.ndarray, np.ndarray]]:
    """Cheiral candidate poses ``[(R, t), ...]`` for one sample of rays ``(5, 3)``.

    Real-eigenvalue candidates only unless ``keep_complex=True`` is passed; other keyword
    arguments go to :func:`solve_batch`.
    """
    kwargs.setdefault("keep_complex", False)
    c = solve_batch(np.asarray(m)[None], np.asarray(n)[None], **kwargs)
    return [(c.R[i], c.t[i]) for i in np.nonzero(c.cheiral)[0]]


# --- compiled fast path (numba, agent.vision.quest_kernels) ------------------------------

#: Elimination template: the 20 degree-5 monomials divisible by w^2 form the basis; the
#: 36 with w-degree <= 1 are eliminated. The action of x/w on a basis monomial w^2 mu
#: is w x mu: a basis monomial again (a shift row), or one of 10 eliminated monomials
#: of w-degree 1 expressed in the basis (a dense row).
_BASIS = np.nonzero(MONO5[:, 0] >= 2)[0]
_ACTION_TARGET = np.array([_INDEX5[tuple(e + np.array([-1, 1, 0, 0]))] for e in MONO5[_BASIS]])
_IS_BASIS = MONO5[:, 0] >= 2
_POS = np.full(56, -1)
_POS[_BASIS] = np.arange(20)
_DENSE_ROWS = np.nonzero(~_IS_BASIS[_ACTION_TARGET])[0]  # basis rows with w-degree 2
_NEEDED = _ACTION_TARGET[_DENSE_ROWS]
_OTHER_ELIM = np.array([i for i in np.nonzero(~_IS_BASIS)[0] if i not in set(_NEEDED)])
#: columns in elimination order: other eliminated, the 10 needed ones, then the basis
_COLS = np.concatenate([_OTHER_ELIM, _NEEDED, _BASIS])
_N_ELIM = len(_OTHER_ELIM) + len(_NEEDED)
_SHIFT_TO = np.where(_IS_BASIS[_ACTION_TARGET], _POS[_ACTION_TARGET], -1)
_DENSE_FROM = np.full(20, -1)
_DENSE_FROM[_DENSE_ROWS] = np.arange(len(_DENSE_ROWS))
_AX = MONO5[_BASIS, 1].copy()
_AW = MONO5[_BASIS, 0].copy()
#: index of a basis monomial's (y, z) exponents: 0 for 1, 1 for y, 2 for z, then the rest
_YZ = [(0, 0), (1, 0), (0, 1)] + sorted({(int(e[2]), int(e[3])) for e in MONO5[_BASIS]}
                                        - {(0, 0), (1, 0), (0, 1)})
_NU = np.array([_YZ.index((int(e[2]), int(e[3]))) for e in MONO5[_BASIS]])
_PROD_INDEX = np.array([[_INDEX4[tuple(ea + eb)] for eb in MONO2] for ea in MONO2])
_READ_ROWS = _READ.ravel().copy()
_READ_COMPACT = np.arange(16).reshape(4, 4)


def hypotheses(m: np.ndarray, n: np.ndarray, *, keep_complex: bool = True,
               complex_ratio_max: float = 1.0, twisted: bool = True,
               rank_tol: float = 1e-10, template_pivot_tol: float = 1e-8,
               polish_iterations: int = POLISH_ITERATIONS, twisted_real: bool = True
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Compiled fast path: cheiral candidate poses of ``B`` samples of rays ``(B, 5, 3)``.

    Same candidates as :func:`solve_batch` (real and phase-aligned complex solutions,
    twisted pairs, cheirality on the sample enforced) computed without any eigenvector
    decomposition: elimination template -> 20x20 action -> eigenvalues only -> each kept
    eigenvector by a 10x10 back-substitution (:mod:`agent.vision.quest_kernels`).
    Samples whose template pivots fall below ``template_pivot_tol`` (0 disables the
    template) or whose eigenvalue iteration fails take the reference route (orthonormal
    null space, least-squares action, LAPACK eigenpairs). ``polish_iterations``: LM steps
    that polish complex-solution candidates on the sample's own 5 points (0: off), see
    :func:`solve_batch`. ``twisted_real=False``: no twisted partners for real solutions
    (the partner is itself a real solution, so this only drops duplicates; RANSAC uses
    it). Returns ``R (K, 3, 3)``, ``t (K, 3)``, ``sample (K,)``.
    """
    m = np.ascontiguousarray(m / np.linalg.norm(m, axis=2, keepdims=True))
    n = np.ascontiguousarray(n / np.linalg.norm(n, axis=2, keepdims=True))
    xs, si, real, ok, systems = qk.fast_vectors(
        m, n, R_BASIS, _PROD_INDEX, _MUL, PAIRS, _TRI_PAIRS, _COLS, 4 * N_QUARTICS_USED,
        _N_ELIM, _SHIFT_TO, _DENSE_FROM, _DENSE_ROWS, _AX, _AW, _NU, keep_complex,
        complex_ratio_max, template_pivot_tol)
    bad = np.nonzero(~ok)[0]
    if len(bad):
        # Ill-conditioned template: orthonormal null space (QR) and least-squares action.
        null, rank_ratio = null_space_batch(systems[bad])
        a_ls = _least_squares_action(null)
        good = (rank_ratio > rank_tol) & np.all(np.isfinite(a_ls), axis=(1, 2))
        if np.any(good):
            lam, vec = np.linalg.eig(a_ls[good])
            xb, sb, rb = qk.vectors_from_eig(null[good], lam.astype(np.complex128),
                                             vec.astype(np.complex128),
                                             np.ones(int(good.sum()), dtype=np.bool_),
                                             keep_complex, complex_ratio_max, _READ_ROWS)
            xs = np.concatenate([xs, xb])
            si = np.concatenate([si, bad[good][sb]])
            real = np.concatenate([real, rb])
    # Real solutions come in twisted pairs already: their twisted partners are only
    # duplicates unless asked for (``twisted_real``).
    tw = np.full(len(xs), twisted) & (~real | twisted_real)
    R, t, s = kernels.candidates_from_vectors(xs, si, m, n, _READ_COMPACT, tw)
    if polish_iterations > 0 and not np.all(real):
        Rp, tp, sp = kernels.polished_candidates(xs, si, real, m, n, _READ_COMPACT, twisted,
                                                 polish_iterations)
        R, t, s = np.concatenate([R, Rp]), np.concatenate([t, tp]), np.concatenate([s, sp])
    return R, t, s
