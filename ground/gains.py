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

import numpy as np

from ground.gain_problem import (
    GainDesignError,
    _build_problem,
    _check_inputs,
    _diagnose,
    _finish,
    _single_thread_blas,
    _solve_cvxpy,
    eigen_checks,
    similarity_basis,
)
from ground.gains_family import SwitchingGainDesign, _design_family, design_switching_gains
from protocol.gains_file import (
    GainDesign,
)
from protocol.mission import FormationConfig

#: the names other code calls from here (the problem's and the family's live beside it)
__all__ = ["GainDesign", "GainDesignError", "SwitchingGainDesign", "complete_graph",
           "design_for_formation", "design_gains", "design_switching_gains", "eigen_checks",
           "knn_graph", "similarity_basis"]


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
