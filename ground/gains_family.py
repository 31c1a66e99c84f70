"""Gain design for switching sensing graphs (``ground.gains.design_switching_gains``): one
gain set per graph of a family, all sharing one Lyapunov certificate, so the formation
converges whatever the switching between them. Each graph is the plain design's problem
(:mod:`ground.gain_problem`); the rows of an agent whose neighbour set is the same in two
graphs are tied (one variable per tied class); solved by the eigenvalue engine
(:mod:`ground.sdp_eig`) or cvxpy. A leader's design is a family of one graph with the
leader's row free.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ground import sdp_eig
from ground.gain_problem import (
    GainDesignError,
    _check_inputs,
    _edge_list,
    _orth_complement,
    _single_thread_blas,
    eigen_checks,
    similarity_basis,
)
from protocol.gains_file import (
    AgentGains,
    GainDesign,
    assemble_gain_matrix,
)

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
