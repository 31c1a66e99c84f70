"""Formation gain design by semidefinite programming (pure: numpy in, frozen dataclasses out).

The team applies ``u_i = sum_j A_ij q_j^i`` (``q_j^i`` = neighbour j in agent i's frame).
``A`` (``(d n, d n)``, row/column layout ``[x0, y0, (z0), x1, y1, ...]``) is designed so that
its kernel is exactly the formation's similarity directions (translations, rotation about
"up", scale; in 3-D a separate vertical scale) and every other eigenvalue is negative.

Blocks: 2-D ``A_ij = [[a, -b], [b, a]]`` (complex gain ``a + i b``, commutes with every
planar rotation, so agents need no shared heading); 3-D ``[[a, -b, 0], [b, a, 0], [0, 0, c]]``
(shared "up", no shared heading). Because the blocks decouple, the design splits into a
complex Hermitian problem on the horizontal coordinates ``z = x + i y`` and a real one on the
altitudes. Let ``L = -A`` (complex form); the decision variables are the edge weights
``L_kl`` (2 reals per undirected edge, plus 1 for the vertical gain in 3-D), restricted to
the subspace where ``L 1 = 0``, ``L z* = 0`` (and ``L_z h* = 0``) and the diagonal is real.
With ``Q`` an orthonormal basis of the kernel's complement,

    maximise lambda_min(Q^H L Q)   subject to   trace(-A) = d n - dim(kernel)

so ``lambda_star`` (the smallest non-kernel eigenvalue of ``-A`` divided by their mean) is a
scale-free graph quality in (0, 1]; the complete graph gives 1.

Solvers: ``"cvxpy"`` (Clarabel, falling back to SCS) for small teams, and ``"eig"``, this
project's structure-exploiting solver (:mod:`ground.sdp_eig`): smoothed eigenvalue
optimisation over the edge weights (soft-min of the non-kernel eigenvalues, log-sum-exp with
increasing sharpness, L-BFGS on the constraint subspace through a sparse projector), with a
dense Hermitian eigendecomposition per step up to 400 agents and a warm-started sparse
shift-invert subspace iteration for the lowest eigenvalues above. ``"auto"`` picks cvxpy up
to 16 agents and ``"eig"`` above. Both are checked against each other in the tests.

Variants (keyword arguments): ``design_gains(..., leader=k)`` designs with the leader's row
free (the leader flies the operator's velocity; see :func:`design_gains`), and
:func:`design_switching_gains` designs a family of graphs jointly (either solver, with or
without a leader).

The result is a ``protocol.gains_file.GainDesign``; the gains file format (data and codec,
``dumps_gains`` / ``loads_gains``) is a shared contract and lives in ``protocol.gains_file``.
The ground station hands the whole file to every agent, because a slot swap
(``agent.control.gridlock``) makes an agent use another slot's row.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Sequence
from contextlib import AbstractContextManager
from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.sparse as sp
from threadpoolctl import threadpool_limits

from ground import sdp_eig
from protocol.gains_file import (
    AgentGains,
    GainDesign,
    assemble_gain_matrix,
)
from protocol.mission import FormationConfig


class GainDesignError(ValueError):
    """The formation/graph cannot be given gains; the message names the agents at fault."""


# --------------------------------------------------------------------------- input checks


def _check_inputs(shape: object, adjacency: object, dim: int | None
                  ) -> tuple[np.ndarray, np.ndarray, int]:
    q = np.asarray(shape, dtype=float)
    if q.ndim != 2 or q.shape[1] not in (2, 3):
        raise GainDesignError(f"shape must be (n, 2) or (n, 3), got {q.shape}")
    n = q.shape[0]
    if n < 3:
        raise GainDesignError(f"need at least 3 agents, got {n}")
    if not np.all(np.isfinite(q)):
        raise GainDesignError("shape has non-finite coordinates")
    if dim is None:
        dim = q.shape[1]
    if dim not in (2, 3):
        raise GainDesignError(f"dim must be 2 or 3, got {dim}")
    if q.shape[1] == 2 and dim == 3:
        q = np.hstack([q, np.zeros((n, 1))])
    elif q.shape[1] == 3 and dim == 2:
        raise GainDesignError("shape is (n, 3) but dim=2 was asked")
    span = float(np.max(np.ptp(q, axis=0)))
    diff = np.linalg.norm(q[:, None, :] - q[None, :, :], axis=2)
    iu = np.triu_indices(n, 1)
    close = diff[iu] < 1e-9 * max(span, 1.0)
    if np.any(close):
        k = int(np.argmax(close))
        raise GainDesignError(f"agents {iu[0][k]} and {iu[1][k]} have duplicate formation "
                              f"points {q[iu[1][k]].tolist()}")
    adj = np.asarray(adjacency)
    if adj.shape != (n, n):
        raise GainDesignError(f"adjacency must be ({n}, {n}) for {n} agents, got {adj.shape}")
    if adj.dtype != bool:
        if not np.all(np.isin(adj, (0, 1))):
            raise GainDesignError("adjacency must be boolean (0/1 entries)")
        adj = adj.astype(bool)
    if not np.array_equal(adj, adj.T):
        i, j = np.argwhere(adj != adj.T)[0]
        raise GainDesignError(f"adjacency must be symmetric: [{i}, {j}] != [{j}, {i}]")
    if np.any(np.diag(adj)):
        raise GainDesignError(f"adjacency has a self-loop on agent {int(np.argmax(np.diag(adj)))}")
    return q, adj, dim


# --------------------------------------------------------------------------- problem set-up


def _orth_complement(basis: np.ndarray, tol: float = 1e-9) -> tuple[np.ndarray, int]:
    """Orthonormal basis of the complement of span(basis columns); and the span's rank."""
    u, s, _ = np.linalg.svd(basis, full_matrices=True)
    rank = int(np.sum(s > tol * max(s[0], 1.0)))
    return u[:, rank:], rank


@dataclass(frozen=True, eq=False)
class _Problem:
    """Edge-weight parametrisation. Weights ``w = F y``: first ``2m`` entries are (Re, Im) of
    the complex ``L_kl`` (k < l), then (3-D) ``m`` vertical weights ``Lz_kl``."""

    n: int
    dim: int
    shape: np.ndarray
    edges: np.ndarray  # (m, 2)
    F: np.ndarray  # (nw, p)
    Qxy: np.ndarray  # (n, n - kxy) complex
    Qz: np.ndarray | None  # (n, n - kz) real
    kernel_dim: int
    target_trace: float  # trace of -A (real form) after normalisation
    n_eigs: int  # number of real non-kernel eigenvalues of -A
    dead_agents: tuple[int, ...]
    Nxy_proj: np.ndarray  # (n, n) orthogonal projector onto the horizontal kernel
    Nz_proj: np.ndarray | None

    @property
    def m(self) -> int:
        return int(self.edges.shape[0])

    def laplacians(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """Complex ``L`` (n, n) Hermitian and real ``Lz`` (n, n) from the weight vector."""
        n, m = self.n, self.m
        k, l_ = self.edges[:, 0], self.edges[:, 1]
        wc = w[0:2 * m:2] + 1j * w[1:2 * m:2]
        L = np.zeros((n, n), dtype=complex)
        L[k, l_] = wc
        L[l_, k] = np.conj(wc)
        L[np.arange(n), np.arange(n)] = -L.sum(axis=1).real
        Lz = None
        if self.dim == 3:
            wz = w[2 * m:3 * m]
            Lz = np.zeros((n, n))
            Lz[k, l_] = wz
            Lz[l_, k] = wz
            Lz[np.arange(n), np.arange(n)] = -Lz.sum(axis=1)
        return L, Lz

    def real_trace(self, w: np.ndarray) -> float:
        m = self.m
        t = -4.0 * float(np.sum(w[0:2 * m:2]))  # 2 * trace(L) = 2 * (-2 sum Re w)
        if self.dim == 3:
            t += -2.0 * float(np.sum(w[2 * m:3 * m]))
        return t

    def reduced(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        L, Lz = self.laplacians(w)
        Mxy = self.Qxy.conj().T @ L @ self.Qxy
        Mz = None if Lz is None or self.Qz is None else self.Qz.T @ Lz @ self.Qz
        return Mxy, Mz

    def min_eig(self, w: np.ndarray) -> float:
        Mxy, Mz = self.reduced(w)
        lam = float(np.linalg.eigvalsh(0.5 * (Mxy + Mxy.conj().T))[0])
        if Mz is not None and Mz.shape[0] > 0:
            lam = min(lam, float(np.linalg.eigvalsh(0.5 * (Mz + Mz.T))[0]))
        return lam


def _null_space(C: np.ndarray, rtol: float = 1e-10) -> np.ndarray:
    """Orthonormal basis of the null space of ``C`` by rank-revealing QR of ``C^T`` (much
    cheaper than an SVD for the sparse, wide constraint matrices here)."""
    if C.shape[0] == 0:
        return np.eye(C.shape[1])
    Q, R, _ = scipy.linalg.qr(C.T, pivoting=True, mode="full")
    diag = np.abs(np.diag(R))
    rank = int(np.sum(diag > rtol * max(float(diag[0]) if diag.size else 0.0, 1.0)))
    return Q[:, rank:]


def _edge_list(adj: np.ndarray) -> np.ndarray:
    i, j = np.nonzero(np.triu(adj, 1))
    return np.stack([i, j], axis=1).astype(int)


def _build_problem(q: np.ndarray, adj: np.ndarray, dim: int) -> _Problem:
    n = q.shape[0]
    edges = _edge_list(adj)
    m = edges.shape[0]
    z = q[:, 0] + 1j * q[:, 1]
    rows = []
    # Horizontal: per agent k, sum_l L_kl (z_l - z_k) = 0 (2 reals) and Im sum_l L_kl = 0.
    for k in range(n):
        re = np.zeros(2 * m)
        im = np.zeros(2 * m)
        ims = np.zeros(2 * m)
        for e, (a, b) in enumerate(edges):
            if k not in (a, b):
                continue
            other = b if k == a else a
            dz = z[other] - z[k]
            sgn = 1.0 if k == a else -1.0  # row b holds conj(w)
            # (wr + i sgn wi) * dz
            re[2 * e] += dz.real
            re[2 * e + 1] += -sgn * dz.imag
            im[2 * e] += dz.imag
            im[2 * e + 1] += sgn * dz.real
            ims[2 * e + 1] += sgn
        rows += [re, im, ims]
    Cxy = np.array(rows)
    Fxy = _null_space(Cxy)
    Nxy = np.stack([np.ones(n, dtype=complex), z - z.mean()], axis=1)
    Qxy, kxy = _orth_complement(Nxy)
    kernel_dim = 2 * kxy
    n_eigs = 2 * (n - kxy)
    Qz = None
    F = Fxy
    if dim == 3:
        h = q[:, 2]
        flat = float(np.ptp(h)) <= 1e-9 * max(float(np.max(np.ptp(q, axis=0))), 1.0)
        Nz = np.ones((n, 1)) if flat else np.stack([np.ones(n), h - h.mean()], axis=1)
        Qz, kz = _orth_complement(Nz)
        Cz = np.zeros((n, m)) if flat else np.zeros((n, m))
        if not flat:
            for e, (a, b) in enumerate(edges):
                Cz[a, e] += h[b] - h[a]
                Cz[b, e] += h[a] - h[b]
            Fz = _null_space(Cz)
        else:
            Fz = np.eye(m)
        F = scipy.linalg.block_diag(Fxy, Fz)
        kernel_dim += kz
        n_eigs += n - kz
    # Agents all of whose weights are forced to zero by the kernel constraints.
    dead = []
    nz = np.abs(F) > 1e-9
    for k in range(n):
        inc = [e for e, (a, b) in enumerate(edges) if k in (a, b)]
        idx_xy = [2 * e for e in inc] + [2 * e + 1 for e in inc]
        idx = list(idx_xy) + ([2 * m + e for e in inc] if dim == 3 else [])
        if not np.any(nz[idx_xy]) or (dim == 3 and not np.any(nz[[2 * m + e for e in inc]])):
            dead.append(k)
        del idx
    target = float(n_eigs)  # mean non-kernel eigenvalue of -A normalised to 1
    Pxy = np.eye(n) - Qxy @ Qxy.conj().T
    Pz = None if Qz is None else np.eye(n) - Qz @ Qz.T
    return _Problem(n=n, dim=dim, shape=q, edges=edges, F=F, Qxy=Qxy, Qz=Qz,
                    kernel_dim=kernel_dim, target_trace=target, n_eigs=n_eigs,
                    dead_agents=tuple(dead), Nxy_proj=Pxy, Nz_proj=Pz)


def _diagnose(prob: _Problem, w: np.ndarray | None) -> str:
    """Name the agents whose motion the graph leaves unconstrained."""
    deg = np.zeros(prob.n, dtype=int)
    for a, b in prob.edges:
        deg[a] += 1
        deg[b] += 1
    msgs = []
    low = [k for k in range(prob.n) if deg[k] < 2]
    for k in low:
        msgs.append(f"agent {k} has fewer than 2 neighbours")
    for k in prob.dead_agents:
        if k not in low:
            what = ("non-collinear neighbours" if prob.dim == 2 else
                    "neighbours giving it horizontal and vertical constraints")
            msgs.append(f"agent {k} has fewer than 2 {what}")
    if not msgs and w is not None:
        Mxy, Mz = prob.reduced(w)
        vals, vecs = np.linalg.eigh(0.5 * (Mxy + Mxy.conj().T))
        v, lam = prob.Qxy @ vecs[:, 0], vals[0]
        if Mz is not None and Mz.shape[0]:
            vz, vecz = np.linalg.eigh(0.5 * (Mz + Mz.T))
            if vz[0] < lam:
                v = prob.Qz @ vecz[:, 0]
        mag = np.abs(v) / max(np.max(np.abs(v)), 1e-300)
        worst = [int(k) for k in np.argsort(-mag) if mag[k] > 0.5]
        msgs.append(f"agents {worst} have a motion no neighbour constrains (the graph is not "
                    f"rigid enough for this shape)")
    return "; ".join(msgs)


# --------------------------------------------------------------------------- solvers


def _reduced_operators(prob: _Problem) -> tuple[list[np.ndarray], list[int]]:
    """For each LMI block, the (k*k, p) real matrix mapping y to the vectorised real block."""
    p = prob.F.shape[1]
    blocks: list[np.ndarray] = []
    sizes: list[int] = []
    dxy = prob.Qxy.shape[1]
    Bxy = np.zeros(((2 * dxy) ** 2, p))
    dz = prob.Qz.shape[1] if prob.Qz is not None else 0
    Bz = np.zeros((dz * dz, p)) if dz else None
    for c in range(p):
        Mxy, Mz = prob.reduced(prob.F[:, c])
        E = np.block([[Mxy.real, -Mxy.imag], [Mxy.imag, Mxy.real]])
        Bxy[:, c] = E.reshape(-1, order="F")
        if Bz is not None and Mz is not None:
            Bz[:, c] = Mz.reshape(-1, order="F")
    blocks.append(Bxy)
    sizes.append(2 * dxy)
    if Bz is not None:
        blocks.append(Bz)
        sizes.append(dz)
    return blocks, sizes


def _solve_cvxpy(prob: _Problem, solvers: Sequence[str] = ("CLARABEL", "SCS")
                 ) -> tuple[np.ndarray, str]:
    import cvxpy as cp

    p = prob.F.shape[1]
    blocks, sizes = _reduced_operators(prob)
    trace_vec = np.array([prob.real_trace(prob.F[:, c]) for c in range(p)])
    # Homogeneous form of "maximise lambda_min at fixed trace": minimise the trace subject to
    # Q^H L Q >= I (strictly feasible, which Clarabel needs); _finish rescales the trace.
    y = cp.Variable(p)
    cons = []
    for B, k in zip(blocks, sizes, strict=True):
        S = cp.reshape(B @ y, (k, k), order="F")
        cons.append(0.5 * (S + S.T) - np.eye(k) >> 0)
    problem = cp.Problem(cp.Minimize(trace_vec @ y), cons)
    last = "no solver ran"
    for name in solvers:
        if name not in cp.installed_solvers():
            last = f"{name} not installed"
            continue
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)  # "may be inaccurate": checked
                problem.solve(solver=name)
        except cp.error.SolverError as exc:
            last = f"{name}: {exc}"
            continue
        if problem.status in ("optimal", "optimal_inaccurate") and y.value is not None:
            return prob.F @ y.value, f"cvxpy/{name.lower()}"
        last = f"{name}: status {problem.status}"
    raise GainDesignError(f"SDP solvers failed ({last}); {_diagnose(prob, None)}")


# --------------------------------------------------------------------------- assembly/checks


def _edge_gains_from_w(prob: _Problem, w: np.ndarray) -> np.ndarray:
    m = prob.m
    a = -w[0:2 * m:2]
    b = -w[1:2 * m:2]
    if prob.dim == 2:
        return np.stack([a, b], axis=1)
    return np.stack([a, b, -w[2 * m:3 * m]], axis=1)


def similarity_basis(shape: np.ndarray, dim: int) -> np.ndarray:
    """Real ``(d n, k)`` basis of the formation's similarity directions (the desired kernel):
    translations, rotation about "up" and scale (3-D: horizontal scale and, unless flat,
    vertical scale)."""
    q = np.asarray(shape, dtype=float)
    n = q.shape[0]
    cols = []
    xy = q[:, :2] - q[:, :2].mean(axis=0)
    rot = np.stack([-xy[:, 1], xy[:, 0]], axis=1)
    d = dim
    for vec2 in (xy, rot):
        v = np.zeros((n, d))
        v[:, :2] = vec2
        cols.append(v.reshape(-1))
    for ax in range(d):
        v = np.zeros((n, d))
        v[:, ax] = 1.0
        cols.append(v.reshape(-1))
    if d == 3 and np.ptp(q[:, 2]) > 1e-9 * max(float(np.max(np.ptp(q, axis=0))), 1.0):
        v = np.zeros((n, d))
        v[:, 2] = q[:, 2] - q[:, 2].mean()
        cols.append(v.reshape(-1))
    return np.stack(cols, axis=1)


def eigen_checks(A: np.ndarray, shape: np.ndarray, dim: int) -> tuple[float, float, int]:
    """``(kernel_residual, max_nonkernel_eig, kernel_dim)`` of ``A`` against the similarity
    basis: ``||A N|| / ||A||`` and the largest eigenvalue of ``A`` on span(N)^perp."""
    N = similarity_basis(shape, dim)
    Nq, _ = np.linalg.qr(N)
    resid = float(np.linalg.norm(A @ Nq)) / max(float(np.linalg.norm(A)), 1e-300)
    P, _ = _orth_complement(Nq)
    ev = np.linalg.eigvalsh(0.5 * (P.T @ A @ P + (P.T @ A @ P).T))
    return resid, float(ev[-1]), Nq.shape[1]


def _finish(prob: _Problem, w: np.ndarray, solver: str, t0: float, eps: float,
            factor: float | None = None) -> GainDesign:
    tr = prob.real_trace(w)
    if not tr > 0:
        raise GainDesignError(f"no positive design found; {_diagnose(prob, w)}")
    w = w * (prob.target_trace / tr if factor is None else factor)
    lam = prob.min_eig(w) * prob.n_eigs / prob.target_trace
    if lam <= eps:
        raise GainDesignError(f"lambda_star = {lam:.3g} <= {eps:g}: {_diagnose(prob, w)}")
    edges = tuple((int(a), int(b)) for a, b in prob.edges)
    eg = _edge_gains_from_w(prob, w)
    A = assemble_gain_matrix(prob.n, prob.dim, edges, eg)
    resid, top, kdim = eigen_checks(A, prob.shape, prob.dim)
    ok = resid < 1e-6 and top < -0.5 * lam * prob.target_trace / prob.n_eigs
    return GainDesign(dim=prob.dim, shape=prob.shape.copy(), edges=edges, edge_gains=eg, A=A,
                      lambda_star=float(min(lam, 1.0)), solver=solver,
                      solve_time_s=time.perf_counter() - t0, kernel_dim=kdim,
                      eig_kernel_residual=resid, eig_max_nonkernel=top, eig_ok=bool(ok))


def _single_thread_blas() -> AbstractContextManager[object]:
    """One BLAS thread for the duration: small eigenproblems run fastest on one thread, and
    much faster than with oversubscribed threads on a loaded machine."""
    return threadpool_limits(limits=1, user_api="blas")


def design_gains(shape: object, adjacency: object, *, dim: int | None = None,
                 solver: str = "auto", eps: float = 1e-3, leader: int | None = None,
                 effort: str = "auto") -> GainDesign:
    """Design formation gains.

    ``shape``: ``(n, 2)`` or ``(n, 3)`` desired positions in metres (any world frame; only the
    shape up to translation, rotation about "up" and scale matters). ``adjacency``: symmetric
    boolean ``(n, n)`` sensing graph. ``dim``: 2 or 3 (default: the shape's columns; a 2-D
    shape with ``dim=3`` is a flat 3-D formation). ``solver``: ``"auto"``, ``"cvxpy"``
    (Clarabel then SCS), ``"clarabel"``, ``"scs"`` or ``"eig"`` (sparse eigenvalue
    optimisation, :mod:`ground.sdp_eig`; scales to n = 1000 on sparse graphs). ``eps``:
    smallest accepted ``lambda_star``. Raises :class:`GainDesignError` for bad input or a
    graph that cannot hold the shape (naming the agents that lack constraints).
    ``effort`` (``"eig"`` only): ``"auto"`` runs the full continuation up to 400 agents and a
    fixed, much smaller evaluation budget above (seconds instead of minutes at n = 1000, at a
    lower ``lambda_star``); ``"full"`` always runs the full continuation.

    ``leader``: the slot that flies the operator's velocity instead of the law (its row of
    ``A`` is *free*). The followers' rows still annihilate every similarity direction (so
    the formation is an equilibrium wherever the leader is); the leader's row is not
    constrained, and the leader's edges carry directed gains ``A_f,leader`` used only by
    the follower ``f``. With the leader's position fixed (or moving with a velocity every
    follower feeds forward) the followers' offsets ``e = q_F - 1 q_leader`` obey
    ``e' = A_FF e``, and ``-A_FF`` (Hermitian in complex form) is designed as above: kernel
    exactly rotation and scale about the leader (``q*_F - q*_leader``; 3-D: plus vertical
    scale unless flat), every other eigenvalue negative, trace normalised to the count of
    those eigenvalues, and ``lambda_star`` its smallest one over their mean (complete graph:
    1). The file keeps its symmetric layout: the leader's row holds the transposes
    ``A_leader,f = A_f,leader^T`` and its diagonal the matching sum, which the leader
    ignores; ``info["leader"]`` names the slot; the eigen-checks are those of the
    followers' rows (``eig_kernel_residual`` = ``||A_F N|| / ||A||``, ``eig_max_nonkernel``
    = the largest eigenvalue of ``A_FF`` off its kernel).
    """
    if effort not in ("auto", "full"):
        raise GainDesignError(f"unknown effort {effort!r} (auto, full)")
    with _single_thread_blas():
        return _design(shape, adjacency, dim, solver, eps, leader, effort)


def _design(shape: object, adjacency: object, dim: int | None, solver: str, eps: float,
            leader: int | None, effort: str = "auto") -> GainDesign:
    t0 = time.perf_counter()
    q, adj, dim = _check_inputs(shape, adjacency, dim)
    if solver not in ("auto", "cvxpy", "clarabel", "scs", "eig"):
        raise GainDesignError(f"unknown solver {solver!r} (auto, cvxpy, clarabel, scs, eig)")
    if solver == "auto":
        solver = "cvxpy" if q.shape[0] <= 16 else "eig"
    if leader is not None or solver == "eig":
        if solver in ("clarabel", "scs"):
            solver = "cvxpy"
        try:
            return _design_family(q, [adj], dim, leader, solver, eps, t0, effort)[0][0]
        except GainDesignError:
            if leader is not None or q.shape[0] > 200:
                raise
            # Name the agents at fault with the small-team diagnosis below.
    prob = _build_problem(q, adj, dim)
    if prob.dead_agents or np.any(adj.sum(axis=1) < 2):
        raise GainDesignError(f"infeasible: {_diagnose(prob, None)}")
    if prob.F.shape[1] == 0:
        raise GainDesignError(f"infeasible: no admissible gains; {_diagnose(prob, None)}")
    if solver == "eig":
        raise GainDesignError(f"infeasible: {_diagnose(prob, prob.F @ np.ones(prob.F.shape[1]))}")
    if solver == "cvxpy":
        w, used = _solve_cvxpy(prob)
    else:
        w, used = _solve_cvxpy(prob, (solver.upper(),))
    return _finish(prob, w, used, t0, eps)


# --------------------------------------------------------------------------- switching graphs


@dataclass(frozen=True, eq=False)
class SwitchingGainDesign:
    """One gain set per graph of a switching family, sharing the Lyapunov certificate
    ``V = 1/2 ||Q^T q||^2``: every ``-A_s`` has non-kernel eigenvalues >= ``lambda_star``
    (normalised as in :class:`GainDesign`), and an agent whose neighbour set is the same in
    two graphs has the same gains in both (so it only needs to know its own neighbours)."""

    designs: tuple[GainDesign, ...]
    lambda_star: float
    solver: str
    solve_time_s: float

    def gains_for(self, slot: int, neighbours: Sequence[int]) -> AgentGains:
        """The gains of ``slot`` for its current neighbour set (any graph that has it)."""
        want = tuple(sorted(int(j) for j in neighbours))
        for dsg in self.designs:
            if dsg.neighbours(slot) == want:
                return dsg.agent_gains(slot)
        raise KeyError(f"no graph of the family gives slot {slot} the neighbours {list(want)}")


def design_switching_gains(shape: object, adjacencies: Sequence[object], *,
                           dim: int | None = None, eps: float = 1e-3, solver: str = "auto",
                           leader: int | None = None) -> SwitchingGainDesign:
    """Joint design over a family of graphs: maximise a common ``t`` with
    ``Q^T (-A_s) Q >= t I`` for every graph ``s`` and ``max_s trace(-A_s)`` normalised, with
    agent ``i``'s row of gains equal across graphs where its neighbour set is equal.

    ``solver``: ``"cvxpy"`` (Clarabel then SCS), ``"eig"`` (this project's eigenvalue
    optimisation, :mod:`ground.sdp_eig`) or ``"auto"`` (cvxpy up to 12 agents). ``leader``:
    design every graph with that slot's row free (see :func:`design_gains`)."""
    with _single_thread_blas():
        t0 = time.perf_counter()
        if len(adjacencies) == 0:
            raise GainDesignError("need at least one graph")
        checked = [_check_inputs(shape, adj, dim) for adj in adjacencies]
        q, d = checked[0][0], checked[0][2]
        adjs = [a for _, a, _ in checked]
        if solver == "auto":
            solver = "cvxpy" if q.shape[0] <= 12 else "eig"
        if solver not in ("cvxpy", "eig"):
            raise GainDesignError(f"unknown solver {solver!r} (auto, cvxpy, eig)")
        designs, lam = _design_family(q, adjs, d, leader, solver, eps, t0)
        return SwitchingGainDesign(designs=tuple(designs), lambda_star=lam,
                                   solver=designs[0].solver,
                                   solve_time_s=time.perf_counter() - t0)


@dataclass(frozen=True, eq=False)
class _Family:
    """A family of graphs as one :class:`ground.sdp_eig.EigProblem` and its layout."""

    problem: sdp_eig.EigProblem
    graphs: tuple[sdp_eig.GraphVars, ...]
    leader: int | None
    shared_rows: tuple[int, ...]  # agents whose row is tied across two or more graphs
    expand: sp.csr_matrix  # (P, P') the full variables x = expand @ y of the problem's y
    reps: np.ndarray  # (P',) the index in x of each y variable's first copy

    def full(self, y: np.ndarray) -> np.ndarray:
        """The full edge-weight vector ``x`` (layout of ``graphs``) of the problem's ``y``."""
        return np.asarray(self.expand @ y)

    def infeasible(self, detail: str) -> GainDesignError:
        """The error for a design that found no positive certificate."""
        if len(self.graphs) == 1:
            return GainDesignError(f"infeasible: {detail}: the graph cannot hold the shape "
                                   f"(a motion no neighbour constrains)")
        return GainDesignError(
            f"infeasible: {detail}: no gains hold every graph of the family with each "
            f"agent's row shared where its neighbour set repeats (shared rows: agents "
            f"{list(self.shared_rows)}); design the graphs separately or change the family")


def _family(q: np.ndarray, adjs: Sequence[np.ndarray], dim: int, leader: int | None
            ) -> _Family:
    n = q.shape[0]
    if leader is not None and not (isinstance(leader, int | np.integer) and 0 <= leader < n):
        raise GainDesignError(f"leader must be a slot in 0..{n - 1}, got {leader!r}")
    for s, adj in enumerate(adjs):
        deg = adj.sum(axis=1)
        low = [k for k in range(n) if deg[k] < 2 and k != leader]
        if low:
            where = f"graph {s}: " if len(adjs) > 1 else ""
            raise GainDesignError(f"infeasible: {where}" + "; ".join(
                f"agent {k} has fewer than 2 neighbours" for k in low))
        if leader is not None and deg[leader] < 1:
            raise GainDesignError(f"infeasible: graph {s}: the leader {leader} has no neighbour")
    blocks: list[sdp_eig.Block] = []
    cons: list[sp.spmatrix] = []
    gvs: list[sdp_eig.GraphVars] = []
    offset = 0
    for s, adj in enumerate(adjs):
        bl, C, gv, _ = sdp_eig.graph_problem(q, _edge_list(adj), dim, s, offset, leader)
        blocks += bl
        cons.append(C)
        gvs.append(gv)
        offset += gv.count
    P = offset
    # Shared rows: an agent's edge weights equal those of the first graph with its neighbours.
    # The ties are eliminated (one variable per tied class, ``x = expand @ y``) rather than
    # kept as constraints: a tied family has far fewer variables and its rows repeat.
    parent = np.arange(P)

    def root(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = int(parent[a])
        return a

    shared: set[int] = set()
    lookup = [{(int(a), int(b)): e for e, (a, b) in enumerate(gv.edges)} for gv in gvs]
    for i in range(n):
        if i == leader:
            continue
        first: dict[tuple[int, ...], int] = {}
        for s, adj in enumerate(adjs):
            nb = tuple(int(j) for j in np.flatnonzero(adj[i]))
            r = first.setdefault(nb, s)
            if r == s:
                continue
            shared.add(i)
            for j in nb:
                e = (min(i, j), max(i, j))
                for a, b in zip(gvs[s].edge_indices(lookup[s][e]),
                                gvs[r].edge_indices(lookup[r][e]), strict=True):
                    ra, rb = root(a), root(b)
                    if ra != rb:
                        parent[max(ra, rb)] = min(ra, rb)
    roots = np.array([root(a) for a in range(P)])
    reps, cls = np.unique(roots, return_inverse=True)
    expand = sp.csr_matrix((np.ones(P), (np.arange(P), cls)), shape=(P, reps.size))
    C_all = _unique_rows(sp.vstack(sdp_eig.stack_columns(cons, P)).tocsr() @ expand)
    blocks = [sdp_eig.reduce_block(sdp_eig.pad_block(b, P), expand) for b in blocks]
    traces = np.zeros((len(adjs), reps.size))
    for blk in blocks:
        traces[blk.graph] += blk.trace_vector()
    target = float(sum(b.n_eigs for b in blocks if b.graph == 0))
    return _Family(problem=sdp_eig.EigProblem(blocks, C_all, traces, target), graphs=tuple(gvs),
                   leader=leader, shared_rows=tuple(sorted(shared)), expand=expand,
                   reps=reps)


def _unique_rows(M: sp.csr_matrix) -> sp.csr_matrix:
    """``M`` without its all-zero rows and with each repeated row kept once (exact repeats:
    a tied agent's kernel rows are the same in every graph that shares its row)."""
    M = M.tocsr()
    M.sum_duplicates()
    M.eliminate_zeros()
    M.sort_indices()
    seen: set[tuple[bytes, bytes]] = set()
    keep = []
    for r in range(M.shape[0]):
        lo, hi = M.indptr[r], M.indptr[r + 1]
        if lo == hi:
            continue
        key = (M.indices[lo:hi].tobytes(), M.data[lo:hi].tobytes())
        if key not in seen:
            seen.add(key)
            keep.append(r)
    return M[keep]


def _family_cvxpy(fam: _Family) -> tuple[np.ndarray, str]:
    """The same family as a cvxpy SDP (small teams): minimise ``max_s trace_s`` subject to
    every block's non-kernel part ``>= I`` and ``C x = 0``."""
    import cvxpy as cp

    pb = fam.problem
    x = cp.Variable(pb.P)
    tau = cp.Variable()
    cons = [pb.traces @ x <= tau]
    if pb.C.shape[0]:
        cons.append(pb.C @ x == 0)
    for blk in pb.blocks:
        Qc, _ = _orth_complement(blk.kernel)
        k = Qc.shape[1]
        Bre = np.zeros((4 * k * k, pb.P))
        coef = blk.coef.tocsc()
        for t in np.unique(blk.coef.tocoo().col):
            col = coef[:, t]
            E = sp.csr_matrix((col.toarray().ravel(), (blk.rows, blk.cols)),
                              shape=(blk.size, blk.size)).toarray()
            R = Qc.conj().T @ E @ Qc
            Bre[:, t] = np.block([[R.real, -R.imag], [R.imag, R.real]]).reshape(-1, order="F")
        S = cp.reshape(Bre @ x, (2 * k, 2 * k), order="F")
        cons.append(0.5 * (S + S.T) - np.eye(2 * k) >> 0)
    problem = cp.Problem(cp.Minimize(tau), cons)
    last = "no solver ran"
    for name in ("CLARABEL", "SCS"):
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)
                problem.solve(solver=name)
        except cp.error.SolverError as exc:
            last = f"{name}: {exc}"
            continue
        if problem.status in ("optimal", "optimal_inaccurate") and x.value is not None:
            return np.asarray(x.value, dtype=float), f"cvxpy/{name.lower()}"
        last = f"{name}: status {problem.status}"
    raise fam.infeasible(f"the SDP solvers found no design ({last})")


def _initial_point(fam: _Family) -> np.ndarray:
    """Laplacian-like start: every edge weight ``L_kl = -1`` (vertical too), in the problem's
    variables (not projected)."""
    x = np.zeros(fam.expand.shape[0])
    for gv in fam.graphs:
        x[gv.offset:gv.offset + 2 * gv.m:2] = -1.0
        if gv.dim == 3:
            x[gv.offset + 2 * gv.m:gv.offset + 3 * gv.m] = -1.0
    return x[fam.reps]


def _design_family(q: np.ndarray, adjs: Sequence[np.ndarray], dim: int, leader: int | None,
                   solver: str, eps: float, t0: float, effort: str = "auto"
                   ) -> tuple[list[GainDesign], float]:
    fam = _family(q, adjs, dim, leader)
    pb = fam.problem
    if solver == "eig":
        x0 = pb.project(_initial_point(fam))
        if not float(np.max(pb.traces @ x0)) > 0:
            x0 = pb.project(pb.traces.sum(axis=0))
        if not float(np.max(pb.traces @ x0)) > 0:
            raise GainDesignError("infeasible: no admissible gains (the kernel constraints "
                                  "force every weight to zero)")
        large = max(b.size for b in pb.blocks) > sdp_eig.BUDGET_MIN
        # Large teams: a fixed evaluation budget (the sparse eigen-solve dominates), unless
        # the caller asks for the full continuation.
        x = (pb.optimise(x0, stages=(8.0, 40.0), max_iter=8, tol=1e-2)
             if large and effort == "auto" else pb.optimise(x0))
        used = "eig"
    else:
        x, used = _family_cvxpy(fam)
    tmax = float(np.max(pb.traces @ x))
    if not tmax > 0:
        raise fam.infeasible("no positive design found")
    x = x * (pb.target / tmax)
    lows = pb.lowest(x)
    full = fam.full(x)
    designs = []
    for s, gv in enumerate(fam.graphs):
        blocks = [b for b in pb.blocks if b.graph == s]
        lam = min(v for b, v in zip(pb.blocks, lows, strict=True) if b.graph == s)
        if not lam > eps:
            where = f"graph {s}: " if len(adjs) > 1 else ""
            raise fam.infeasible(f"{where}lambda_star = {lam:.3g} <= {eps:g}")
        designs.append(_family_design(q, dim, gv, full, lam, leader, blocks, x, used, t0))
    return designs, min(d.lambda_star for d in designs)


def _family_design(q: np.ndarray, dim: int, gv: sdp_eig.GraphVars, x: np.ndarray, lam: float,
                   leader: int | None, blocks: Sequence[sdp_eig.Block], y: np.ndarray,
                   used: str, t0: float) -> GainDesign:
    """One graph's gains from the family solution ``x`` (full layout, normalised), with
    eigen-checks; ``blocks`` and ``y``: the graph's blocks and the solution in the problem's
    (tie-reduced) variables."""
    m, o = gv.m, gv.offset
    a = -x[o:o + 2 * m:2]
    b = -x[o + 1:o + 2 * m:2].copy()
    if leader is not None:
        b[gv.edges[:, 0] == leader] *= -1.0  # weight is A_f,leader; the file holds A_leader,f
    cols = [a, b] + ([-x[o + 2 * m:o + 3 * m]] if dim == 3 else [])
    eg = np.stack(cols, axis=1)
    edges = tuple((int(i), int(j)) for i, j in gv.edges)
    A = assemble_gain_matrix(q.shape[0], dim, edges, eg)
    N = similarity_basis(q, dim)
    if leader is None and q.shape[0] * dim <= 600:
        resid, top, kdim = eigen_checks(A, q, dim)
    else:
        rows = np.ones(A.shape[0], dtype=bool)
        if leader is not None:
            rows[dim * leader:dim * leader + dim] = False
        Nq, _ = np.linalg.qr(N)
        resid = float(np.linalg.norm(A[rows] @ Nq)) / max(float(np.linalg.norm(A)), 1e-300)
        resid = max(resid, max(sdp_eig.kernel_residual(bk, y) for bk in blocks))
        top, kdim = -lam, N.shape[1]
    ok = resid < 1e-6 and top < -0.5 * lam
    info: dict[str, object] = {} if leader is None else {"leader": int(leader)}
    return GainDesign(dim=dim, shape=q.copy(), edges=edges, edge_gains=eg, A=A,
                      lambda_star=float(min(lam, 1.0)), solver=used,
                      solve_time_s=time.perf_counter() - t0, kernel_dim=kdim,
                      eig_kernel_residual=resid, eig_max_nonkernel=top, eig_ok=bool(ok),
                      info=info)

# --------------------------------------------------------------------------- helpers


def design_for_formation(formation: FormationConfig, *, solver: str = "auto") -> GainDesign:
    """Design gains for a mission's formation (``protocol.mission.FormationConfig``): its
    ``dim``, ``shape`` and sensing graph (``adjacency()``)."""
    shape = np.array(formation.shape, dtype=float)
    return design_gains(shape, formation.adjacency(), dim=int(formation.dim), solver=solver)


def knn_graph(points: np.ndarray, k: int) -> np.ndarray:
    """Symmetrised k-nearest-neighbour boolean adjacency of ``(n, d)`` points."""
    p = np.asarray(points, dtype=float)
    dist = np.linalg.norm(p[:, None] - p[None], axis=2)
    np.fill_diagonal(dist, np.inf)
    adj = np.zeros(dist.shape, dtype=bool)
    nn = np.argsort(dist, axis=1)[:, :k]
    adj[np.repeat(np.arange(p.shape[0]), k), nn.reshape(-1)] = True
    return adj | adj.T


def complete_graph(n: int) -> np.ndarray:
    """Boolean ``(n, n)`` adjacency of the complete graph."""
    return ~np.eye(n, dtype=bool)
