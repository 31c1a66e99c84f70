"""Gain design at scale: the formation SDP as sparse eigenvalue optimisation (pure numpy/scipy).

The designs of ``ground.gains`` (plain, leader-free row, switching families) all share one
form. Real decision variables ``x`` (edge weights of ``L = -A`` in complex form, one set per
graph); sparse linear constraints ``C x = 0`` (kernel = the similarity directions, real
diagonal, rows shared across graphs); Hermitian blocks ``L_b(x)`` (horizontal, complex; in
3-D also vertical, real) whose kernel ``K_b`` is known; and a linear real-form trace per graph.
The problem is

    maximise   min_b lambda_min(K_b^perp-part of L_b(x)) * target / max_s trace_s(x)

which is the SDP's ``lambda_star`` (homogeneous of degree 0 in ``x``). It is solved by a
soft-min of all non-kernel eigenvalues (log-sum-exp at sharpness ``beta``, raised stage by
stage) maximised by L-BFGS on the constraint subspace (a sparse projector: one sparse LU of
``C C^T``). Eigenvalues: dense Hermitian ``eigh`` for blocks up to ``DENSE_MAX`` agents;
above, a warm-started block shift-invert subspace iteration (one sparse LU of ``L_b - sigma
I`` per evaluation, Rayleigh-Ritz in the kernel's complement) for the few lowest
eigenvalues that carry soft-min weight.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg
import scipy.sparse as sp
import scipy.sparse.linalg as spla

DENSE_MAX = 400  # blocks larger than this use the sparse subspace iteration
BUDGET_MIN = 400  # blocks larger than this get a fixed evaluation budget (ground.gains)


@dataclass(frozen=True, eq=False)
class Block:
    """One Hermitian block ``L_b(x)``: entries at ``(rows, cols)`` are ``coef @ x`` (complex).

    ``size``: matrix order; ``kernel``: ``(size, k)`` orthonormal basis of its required
    kernel; ``mult``: how often each eigenvalue counts in the real form of ``-A`` (2 for the
    complex horizontal block, 1 for the real vertical one); ``graph``: index of the graph."""

    size: int
    rows: np.ndarray
    cols: np.ndarray
    coef: sp.csr_matrix
    kernel: np.ndarray
    mult: float
    graph: int
    _dense: tuple[np.ndarray, np.ndarray, np.ndarray] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        # Derived once (the optimiser evaluates the block hundreds of times): the entries'
        # flat positions (unique) in the dense matrix, the kernel's projector, coef^T.
        flat = self.rows * self.size + self.cols
        if np.unique(flat).size != flat.size:
            raise ValueError("block entries must be unique (row, col) positions")
        K = self.kernel
        object.__setattr__(self, "_dense", (flat, K @ K.conj().T, self.coef.T.tocsr()))

    @property
    def n_eigs(self) -> float:
        return self.mult * (self.size - self.kernel.shape[1])

    def matrix(self, x: np.ndarray) -> sp.csr_matrix:
        vals = self.coef @ x
        return sp.csr_matrix((vals, (self.rows, self.cols)), shape=(self.size, self.size))

    def trace_vector(self) -> np.ndarray:
        """``(P,)`` real: the block's contribution to the real-form trace is ``t @ x``."""
        diag = self.rows == self.cols
        return self.mult * np.asarray(self.coef[diag].sum(axis=0)).ravel().real


@dataclass(eq=False)
class _EigState:
    """Warm start of the sparse eigen solver of one block."""

    X: np.ndarray | None = None
    lam: np.ndarray | None = None
    k: int = 24
    live: int = 1 << 30
    rng: np.random.Generator = field(default_factory=lambda: np.random.default_rng(0))


def _project_out(X: np.ndarray, K: np.ndarray) -> np.ndarray:
    if K.shape[1] == 0:
        return X
    return X - K @ (K.conj().T @ X)


def _dense_eigs(blk: Block, x: np.ndarray, want: int | None = None
                ) -> tuple[np.ndarray, np.ndarray]:
    """Non-kernel eigenpairs (ascending) of a small block: all, or the lowest ``want``."""
    n = blk.size
    flat, kkh, _ = blk._dense
    vals = blk.coef @ x
    D = np.zeros((n, n), dtype=complex)
    D.ravel()[flat] = vals
    k = blk.kernel.shape[1]
    if k:
        mu = 2.0 * float(np.abs(D).sum(axis=1).max()) + 1.0
        D += mu * kkh
    free = n - k
    if want is not None and want < 0.6 * free:
        lam, V = scipy.linalg.eigh(D, subset_by_index=[0, want - 1], driver="evr",
                                   check_finite=False)
        return lam, V
    lam, V = np.linalg.eigh(D)
    return lam[:free], V[:, :free]


def _sparse_eigs(blk: Block, M: sp.csr_matrix, st: _EigState, beta: float
                 ) -> tuple[np.ndarray, np.ndarray]:
    """The lowest ``st.k`` non-kernel eigenpairs by block shift-invert subspace iteration,
    warm-started from the previous call; ``st.k`` grows until the highest returned
    eigenvalue carries negligible soft-min weight."""
    n = blk.size
    K = blk.kernel
    for _grow in range(6):
        k = min(st.k, n - K.shape[1] - 1)
        X = None if st.X is None else st.X[:, :k]
        if X is None or X.shape[1] < k:
            extra = k - (0 if X is None else X.shape[1])
            R = st.rng.standard_normal((n, extra)) + 1j * st.rng.standard_normal((n, extra))
            X = R if X is None else np.hstack([X, R])
        X = _project_out(X, K)
        X, _ = np.linalg.qr(X)
        if st.lam is None:  # cold: just below a nonnegative spectrum's bottom
            sigma = -1e-3 * float(M.diagonal().real.mean())
        else:
            lam0 = st.lam
            spread = max(float(lam0[-1] - lam0[0]), 1e-3 * max(abs(float(lam0[0])), 1e-12))
            sigma = float(lam0[0]) - 0.3 * spread
        lu = spla.splu((M - sigma * sp.identity(n, format="csr", dtype=complex)).tocsc())
        scale = max(float(abs(M).sum(axis=1).max()), 1e-300)
        lam = np.zeros(0)
        V = X
        for _it in range(40 if st.lam is None else 10):
            Y = _project_out(lu.solve(X), K)
            S = np.hstack([X, Y / np.linalg.norm(Y, axis=0)])
            try:  # Cholesky QR (BLAS-3); Householder QR if the basis is near dependent
                R = np.linalg.cholesky(S.conj().T @ S).conj().T
                S = scipy.linalg.solve_triangular(R, S.T, trans="T", lower=False).T
            except np.linalg.LinAlgError:
                S, _ = np.linalg.qr(S)
            S = _project_out(S, K)
            H = S.conj().T @ (M @ S)
            lam_all, W = np.linalg.eigh(0.5 * (H + H.conj().T))
            lam, V = lam_all[:k], S @ W[:, :k]
            X = V
            res = np.linalg.norm(M @ V - V * lam, axis=0)
            wts = np.exp(-beta * (lam - lam[0]))
            live = wts > 1e-10
            if np.all(res[live] <= 1e-5 * scale):
                break
        st.X, st.lam = V, lam
        if math.exp(-beta * (float(lam[-1]) - float(lam[0]))) < 1e-12 or k >= n - K.shape[1] - 1:
            return lam, V
        st.k = int(st.k * 1.6) + 4
    return lam, V


class EigProblem:
    """Evaluate and optimise the normalised soft-min objective (see the module docstring).

    ``blocks``: the Hermitian blocks; ``C``: ``(r, P)`` sparse constraints ``C x = 0``;
    ``traces``: ``(S, P)`` real-form trace functionals, one per graph; ``target``: the
    normalised trace (sum of the blocks' ``n_eigs`` of one graph)."""

    def __init__(self, blocks: Sequence[Block], C: sp.csr_matrix, traces: np.ndarray,
                 target: float) -> None:
        self.blocks = list(blocks)
        self.C = C.tocsr()
        self._CT = self.C.T.tocsr()
        self.traces = np.atleast_2d(traces)
        self.target = float(target)
        self.P = C.shape[1]
        self._states = [_EigState() for _ in self.blocks]
        if C.shape[0]:
            G = (self.C @ self.C.T).tocsc()
            delta = 1e-12 * max(float(G.diagonal().max()), 1.0)
            self._lu = spla.splu(G + delta * sp.identity(G.shape[0], format="csc"))
        self.evals = 0

    def project(self, v: np.ndarray) -> np.ndarray:
        """Orthogonal projection onto ``null(C)`` (one refinement sweep)."""
        if self.C.shape[0] == 0:
            return v
        for _ in range(2):
            v = v - self._CT @ self._lu.solve(self.C @ v)
        return v

    def max_trace(self, x: np.ndarray) -> tuple[float, np.ndarray]:
        """Smooth maximum of the graphs' traces (exact for one graph) and its gradient."""
        t = self.traces @ x
        if t.size == 1:
            return float(t[0]), self.traces[0].copy()
        b = 2000.0 / self.target
        e = np.exp(b * (t - t.max()))
        p = e / e.sum()
        return float(t.max() + math.log(e.sum()) / b), p @ self.traces

    def spectra(self, x: np.ndarray, beta: float = 0.0
                ) -> list[tuple[np.ndarray, np.ndarray]]:
        """Non-kernel eigenpairs of every block: dense (all of them, or the lowest that carry
        soft-min weight) up to ``DENSE_MAX`` agents, else the lowest few by the warm-started
        sparse subspace iteration. ``beta = 0``: the exact smallest eigenvalue is wanted."""
        out = []
        for blk, st in zip(self.blocks, self._states, strict=True):
            free = blk.size - blk.kernel.shape[1]
            if blk.size > DENSE_MAX:
                lam, V = _sparse_eigs(blk, blk.matrix(x), st, beta if beta > 0 else 1e3)
            else:
                want = st.k if beta > 0 and st.live < free else None
                lam, V = _dense_eigs(blk, x, want)
                if want is not None and math.exp(-beta * float(lam[-1] - lam[0])) > 1e-14:
                    lam, V = _dense_eigs(blk, x, None)
            if beta > 0:
                st.live = int(np.sum(np.exp(-beta * (lam - lam[0])) > 1e-14))
                st.k = min(free, st.live + max(10, st.live // 2))
            out.append((lam, V))
        return out

    def lowest(self, x: np.ndarray) -> list[float]:
        """Each block's smallest non-kernel eigenvalue at ``x`` (unnormalised; large blocks
        warm-started from the optimisation)."""
        return [float(lam[0]) for lam, _ in self.spectra(x)]

    def lambda_min(self, x: np.ndarray) -> float:
        """Smallest non-kernel eigenvalue over all blocks, normalised: ``lambda_star``."""
        lmin = min(float(lam[0]) for lam, _ in self.spectra(x))
        tmax = float(np.max(self.traces @ x))
        return lmin * self.target / tmax

    def value_grad(self, x: np.ndarray, beta: float) -> tuple[float, np.ndarray]:
        """Soft-min (sharpness ``beta``) of the normalised eigenvalues and its gradient."""
        self.evals += 1
        M, gM = self.max_trace(x)
        if not M > 0:  # outside the cone of positive designs: reject the step
            return -1e30, np.zeros(self.P)
        s = self.target / M
        spec = self.spectra(x, beta * s)
        lmin = min(float(lam[0]) for lam, _ in spec) * s
        Z = 0.0
        wts = []
        for blk, (lam, _) in zip(self.blocks, spec, strict=True):
            e = blk.mult * np.exp(-beta * (lam * s - lmin))
            wts.append(e)
            Z += float(e.sum())
        f = lmin - math.log(Z) / beta
        g = np.zeros(self.P)
        mean_lam = 0.0
        for blk, (lam, V), e in zip(self.blocks, spec, wts, strict=True):
            keep = e > 1e-14 * Z
            p = e[keep] / Z
            Vk = V[:, keep]
            h = np.einsum("er,er,r->e", Vk[blk.rows].conj(), Vk[blk.cols], p)
            g += (blk._dense[2] @ h).real
            mean_lam += float(p @ lam[keep])
        # d(lam * target / M) = s dlam - lam * s / M dM
        g = s * g - (mean_lam * s / M) * gM
        return f, g

    def optimise(self, x0: np.ndarray, tol: float = 2e-3,
                 stages: Sequence[float] = (8.0, 40.0, 200.0, 1000.0, 5000.0),
                 max_iter: int = 60) -> np.ndarray:
        """Maximise ``lambda_star`` from ``x0`` (projected onto the constraints)."""
        x = self.project(x0)
        x *= self.target / self.max_trace(x)[0]
        lam = self.lambda_min(x)
        for stage, cfac in enumerate(stages):
            beta = cfac / max(lam, 0.02)

            def fun(v: np.ndarray, beta: float = beta) -> tuple[float, np.ndarray]:
                f, g = self.value_grad(v, beta)
                return -f, -self.project(g)

            x = self.project(lbfgs(fun, x, max_iter=max_iter))
            x *= self.target / self.max_trace(x)[0]
            new = self.lambda_min(x)
            done = stage >= 1 and new - lam < tol * max(abs(new), 1e-12)
            lam = max(new, lam)
            if done:
                break
        return x


def lbfgs(fun: Callable[[np.ndarray], tuple[float, np.ndarray]], x: np.ndarray,
          max_iter: int = 150, memory: int = 12, gtol: float = 1e-10, ftol: float = 1e-12
          ) -> np.ndarray:
    """Minimise a smooth ``fun(x) -> (f, g)`` by L-BFGS with Armijo backtracking.

    (Plain numpy: for the problem sizes here scipy's L-BFGS-B wrapper cost more per
    iteration than the eigendecomposition it drives.)"""
    f, g = fun(x)
    S: list[np.ndarray] = []
    Y: list[np.ndarray] = []
    for _ in range(max_iter):
        if float(np.linalg.norm(g)) < gtol:
            break
        q = g.copy()
        alphas = []
        for s, yv in zip(reversed(S), reversed(Y), strict=True):
            a = (s @ q) / (yv @ s)
            alphas.append(a)
            q -= a * yv
        if S:
            q *= (S[-1] @ Y[-1]) / (Y[-1] @ Y[-1])
        else:
            q *= 1e-2 * max(float(np.linalg.norm(x)), 1.0) / max(float(np.linalg.norm(g)),
                                                                 1e-300)
        for (s, yv), a in zip(zip(S, Y, strict=True), reversed(alphas), strict=True):
            b = (yv @ q) / (yv @ s)
            q += (a - b) * s
        d = -q
        slope = float(g @ d)
        if slope >= 0:
            d = -g * (1e-2 * max(float(np.linalg.norm(x)), 1.0)
                      / max(float(np.linalg.norm(g)), 1e-300))
            slope = float(g @ d)
            S.clear()
            Y.clear()
        step = 1.0
        for _ls in range(30):
            xn = x + step * d
            fn, gn = fun(xn)
            if fn <= f + 1e-4 * step * slope:
                break
            step *= 0.5
        else:
            break
        s, yv = xn - x, gn - g
        if float(s @ yv) > 1e-16:
            S.append(s)
            Y.append(yv)
            if len(S) > memory:
                S.pop(0)
                Y.pop(0)
        converged = abs(f - fn) <= ftol * max(abs(f), 1e-300)
        x, f, g = xn, fn, gn
        if converged:
            break
    return x


# --------------------------------------------------------------------------- problem builders


@dataclass(frozen=True, eq=False)
class GraphVars:
    """Where one graph's variables sit in ``x``: edge ``e`` has (Re, Im) at
    ``offset + 2 e`` and ``+1``, and (3-D) its vertical weight at ``offset + 2 m + e``.
    For an edge touching the leader the weight is the follower's entry ``L_f,leader``;
    otherwise it is ``L_kl`` for ``k < l`` (with ``L_lk`` its conjugate)."""

    offset: int
    edges: np.ndarray  # (m, 2), k < l
    dim: int

    @property
    def m(self) -> int:
        return int(self.edges.shape[0])

    @property
    def count(self) -> int:
        return (3 if self.dim == 3 else 2) * self.m

    def edge_indices(self, e: int) -> list[int]:
        idx = [self.offset + 2 * e, self.offset + 2 * e + 1]
        if self.dim == 3:
            idx.append(self.offset + 2 * self.m + e)
        return idx


def _orthonormal(cols: list[np.ndarray], n: int) -> np.ndarray:
    if not cols:
        return np.zeros((n, 0), dtype=complex)
    Q, R = np.linalg.qr(np.stack(cols, axis=1).astype(complex))
    keep = np.abs(np.diag(R)) > 1e-9 * max(float(np.abs(R).max()), 1.0)
    return Q[:, keep]


def graph_problem(shape: np.ndarray, edges: np.ndarray, dim: int, graph: int, offset: int,
                  leader: int | None = None
                  ) -> tuple[list[Block], sp.coo_matrix, GraphVars, bool]:
    """Blocks, constraint rows (COO over the global ``x`` length unknown yet: columns are
    global indices, rows local) and variable layout of one graph.

    Designed rows: every agent, or every agent but ``leader`` (whose row is left free). The
    blocks are indexed by the designed agents in increasing order. Returns also whether the
    formation is flat (3-D only)."""
    n = shape.shape[0]
    m = edges.shape[0]
    gv = GraphVars(offset=offset, edges=edges, dim=dim)
    designed = np.array([i for i in range(n) if i != leader])
    pos = -np.ones(n, dtype=int)
    pos[designed] = np.arange(designed.size)
    z = shape[:, 0] + 1j * shape[:, 1]
    k_, l_ = edges[:, 0], edges[:, 1]
    xr = offset + 2 * np.arange(m)
    xi = xr + 1
    normal = (k_ != leader) & (l_ != leader)
    fol = np.where(k_ == leader, l_, k_)  # the follower of a leader edge
    # --- horizontal block entries
    r_: list[np.ndarray] = []  # entry index
    t_: list[np.ndarray] = []  # variable index
    v_: list[np.ndarray] = []  # coefficient

    def put(entry: np.ndarray, var: np.ndarray, val: np.ndarray) -> None:
        r_.append(entry)
        t_.append(var)
        v_.append(val)

    e_idx = np.arange(m)
    nm = e_idx[normal]
    kk, ll = pos[k_[nm]], pos[l_[nm]]
    ent = 0
    entries: list[tuple[np.ndarray, np.ndarray]] = []
    for rows, cols, re_c, im_c in ((kk, ll, 1.0, 1j), (ll, kk, 1.0, -1j)):
        entries.append((rows, cols))
        put(np.arange(ent, ent + nm.size), xr[nm], np.full(nm.size, re_c))
        put(np.arange(ent, ent + nm.size), xi[nm], np.full(nm.size, im_c))
        ent += nm.size
    # Diagonal: L_kk = -Re sum_l L_kl over the designed row's neighbours.
    diag_rows = np.arange(ent, ent + designed.size)
    entries.append((np.arange(designed.size), np.arange(designed.size)))
    ent += designed.size
    put(diag_rows[kk], xr[nm], -np.ones(nm.size))
    put(diag_rows[ll], xr[nm], -np.ones(nm.size))
    le = e_idx[~normal]
    put(diag_rows[pos[fol[le]]], xr[le], -np.ones(le.size))
    rows_all = np.concatenate([a for a, _ in entries])
    cols_all = np.concatenate([b for _, b in entries])
    coef = sp.coo_matrix((np.concatenate(v_).astype(complex),
                          (np.concatenate(r_), np.concatenate(t_))),
                         shape=(ent, offset + gv.count)).tocsr()
    if leader is None:
        kern = _orthonormal([np.ones(n, complex), z - z.mean()], n)
    else:
        kern = _orthonormal([(z - z[leader])[designed]], designed.size)
    blocks = [Block(size=designed.size, rows=rows_all, cols=cols_all, coef=coef, kernel=kern,
                    mult=2.0, graph=graph)]
    # --- constraints: per designed agent k, sum_l L_kl (z_l - z_k) = 0, Im sum_l L_kl = 0
    cr: list[np.ndarray] = []
    cc: list[np.ndarray] = []
    cv: list[np.ndarray] = []

    def con(row: np.ndarray, var: np.ndarray, val: np.ndarray) -> None:
        cr.append(row)
        cc.append(var)
        cv.append(val)

    for holder, other, sgn, sel in ((k_, l_, 1.0, normal), (l_, k_, -1.0, normal),
                                    (fol, np.where(k_ == leader, k_, l_), 1.0, ~normal)):
        h, o = holder[sel], other[sel]
        dz = z[o] - z[h]
        base = 3 * pos[h]
        con(base, xr[sel], dz.real)
        con(base, xi[sel], -sgn * dz.imag)
        con(base + 1, xr[sel], dz.imag)
        con(base + 1, xi[sel], sgn * dz.real)
        con(base + 2, xi[sel], np.full(h.size, sgn))
    n_rows = 3 * designed.size
    flat = True
    if dim == 3:
        h = shape[:, 2]
        flat = float(np.ptp(h)) <= 1e-9 * max(float(np.max(np.ptp(shape, axis=0))), 1.0)
        xz = offset + 2 * m + np.arange(m)
        vr = [kk, ll, np.arange(designed.size)]
        vc = [ll, kk, np.arange(designed.size)]
        zr = [np.arange(nm.size), nm.size + np.arange(nm.size)]
        dbase = 2 * nm.size
        zr += [dbase + kk, dbase + ll, dbase + pos[fol[le]]]
        zt = [xz[nm], xz[nm], xz[nm], xz[nm], xz[le]]
        zv = [np.ones(nm.size), np.ones(nm.size), -np.ones(nm.size), -np.ones(nm.size),
              -np.ones(le.size)]
        zcoef = sp.coo_matrix((np.concatenate(zv).astype(complex),
                               (np.concatenate(zr), np.concatenate(zt))),
                              shape=(dbase + designed.size, offset + gv.count)).tocsr()
        if leader is None:
            kz = _orthonormal([np.ones(n, complex)] + ([] if flat else
                                                        [(h - h.mean()).astype(complex)]), n)
        else:
            kz = _orthonormal([] if flat else [(h - h[leader])[designed].astype(complex)],
                              designed.size)
        blocks.append(Block(size=designed.size, rows=np.concatenate(vr),
                            cols=np.concatenate(vc), coef=zcoef, kernel=kz, mult=1.0,
                            graph=graph))
        if not flat:
            for holder, other, sel in ((k_, l_, normal), (l_, k_, normal),
                                       (fol, np.where(k_ == leader, k_, l_), ~normal)):
                hh, o = holder[sel], other[sel]
                con(n_rows + pos[hh], xz[sel], h[o] - h[hh])
            n_rows += designed.size
    C = sp.coo_matrix((np.concatenate(cv), (np.concatenate(cr), np.concatenate(cc))),
                      shape=(n_rows, offset + gv.count))
    return blocks, C, gv, flat


def stack_columns(mats: Sequence[sp.spmatrix], P: int) -> list[sp.csr_matrix]:
    """Pad each sparse matrix's columns to the global variable count ``P``."""
    out = []
    for M in mats:
        M = sp.csr_matrix(M)
        out.append(sp.csr_matrix((M.data, M.indices, M.indptr), shape=(M.shape[0], P)))
    return out


def pad_block(blk: Block, P: int) -> Block:
    """The block with its coefficient matrix widened to ``P`` variables."""
    c = blk.coef
    coef = sp.csr_matrix((c.data, c.indices, c.indptr), shape=(c.shape[0], P))
    return Block(size=blk.size, rows=blk.rows, cols=blk.cols, coef=coef, kernel=blk.kernel,
                 mult=blk.mult, graph=blk.graph)


def reduce_block(blk: Block, expand: sp.csr_matrix) -> Block:
    """The block in reduced variables ``y`` (``x = expand @ y``): same matrix, ``coef @ expand``."""
    return Block(size=blk.size, rows=blk.rows, cols=blk.cols, coef=(blk.coef @ expand).tocsr(),
                 kernel=blk.kernel, mult=blk.mult, graph=blk.graph)


def kernel_residual(blk: Block, x: np.ndarray) -> float:
    """``||L_b K_b|| / ||L_b||`` (Frobenius)."""
    M = blk.matrix(x)
    if blk.kernel.shape[1] == 0:
        return 0.0
    return float(np.linalg.norm(M @ blk.kernel)) / max(float(spla.norm(M)), 1e-300)

