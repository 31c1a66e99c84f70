"""The gain-design problem shared by the plain, leader and switching designs
(:mod:`ground.gains`, :mod:`ground.gains_family`): input checks, the problem's operators
(the similarity kernel, the edge variables and their constraints), the cvxpy form, and the
checks every designed matrix passes (eigenvalues on the kernel's complement).

Shapes: ``q`` the desired formation ``(n, dim)`` (metres), adjacency ``(n, n)`` boolean;
gains ``A`` ``(n dim, n dim)``, blocks of ``dim x dim`` per agent pair.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Sequence
from contextlib import AbstractContextManager
from dataclasses import dataclass

import numpy as np
import scipy.linalg
from threadpoolctl import threadpool_limits

from protocol.gains_file import (
    GainDesign,
    assemble_gain_matrix,
)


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
