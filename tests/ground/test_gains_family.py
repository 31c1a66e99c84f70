"""Leader-free-row and switching designs by the eigenvalue engine, cross-checked with cvxpy;
the sparse eigen path against dense; a jointly infeasible switching family rejected."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bench.formation import _random_shape as bench_shape
from ground import sdp_eig
from ground.gain_problem import _check_inputs
from ground.gains import (
    GainDesignError,
    complete_graph,
    design_gains,
    design_switching_gains,
    knn_graph,
    similarity_basis,
)
from ground.gains_family import _family, _initial_point
from protocol.gains_file import dumps_gains, loads_gains
from protocol.mission import load_mission


def _grid9() -> tuple[np.ndarray, np.ndarray]:
    f = load_mission("grid9").formation
    return np.array(f.shape, dtype=float), f.adjacency()


def _random_shape(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    pts: list[np.ndarray] = []
    while len(pts) < n:
        c = rng.uniform(0, 4 * math.sqrt(n), 2)
        if all(np.linalg.norm(c - p) >= 2.0 for p in pts):
            pts.append(c)
    return np.array(pts)


def _adj(n: int, edges: list[tuple[int, int]]) -> np.ndarray:
    a = np.zeros((n, n), dtype=bool)
    for i, j in edges:
        a[i, j] = a[j, i] = True
    return a


PENTAGON = np.array([[0, 0], [4, 0], [4, 4], [0, 4], [2, 6.0]])


def _follower_checks(d, leader: int) -> tuple[float, np.ndarray]:
    """Residual of the followers' rows on the similarity basis, and the eigenvalues of
    ``A_FF`` off the kernel ``q*_F - q*_leader`` (and its 90-degree rotation)."""
    dim, n = d.dim, d.n
    rows = np.ones(dim * n, dtype=bool)
    rows[dim * leader:dim * leader + dim] = False
    N = similarity_basis(d.shape, dim)
    resid = np.linalg.norm(d.A[rows] @ N) / np.linalg.norm(d.A)
    AFF = d.A[np.ix_(rows, rows)]
    rel = (d.shape - d.shape[leader])[np.arange(n) != leader]
    kern = np.stack([rel.reshape(-1), np.stack([-rel[:, 1], rel[:, 0]], 1).reshape(-1)], 1)
    Qk, _ = np.linalg.qr(kern)
    u, _, _ = np.linalg.svd(Qk, full_matrices=True)
    P = u[:, 2:]
    return float(resid), np.linalg.eigvalsh(P.T @ AFF @ P)


@pytest.mark.parametrize("leader", [0, 4])
def test_leader_design_kernel_and_agreement_with_cvxpy(leader: int) -> None:
    shape, adj = _grid9()
    a = design_gains(shape, adj, leader=leader, solver="cvxpy")
    b = design_gains(shape, adj, leader=leader, solver="eig")
    assert a.eig_ok and b.eig_ok and b.info["leader"] == leader
    assert b.lambda_star == pytest.approx(a.lambda_star, rel=1e-2)
    for d in (a, b):
        resid, ev = _follower_checks(d, leader)
        assert resid < 1e-8
        assert np.all(ev < 0)
        # lambda_star: smallest non-kernel eigenvalue of -A_FF over their mean
        assert d.lambda_star == pytest.approx(-ev.max() / np.mean(-ev), rel=1e-6)
    # Not the plain design (whose leader row would also annihilate the similarity basis),
    # and the gains file round trip stays exact.
    assert not np.allclose(b.A, design_gains(shape, adj).A)
    assert np.array_equal(loads_gains(dumps_gains(b)).A, b.A)


def test_leader_design_on_complete_graph_gives_one_and_3d() -> None:
    shape, _ = _grid9()
    d = design_gains(shape, complete_graph(9), leader=2, solver="eig")
    assert d.lambda_star == pytest.approx(1.0, abs=1e-3)
    prism = np.array([[0, 0, 0], [6, 0, 0], [3, 5, 0], [3, -2, 3], [0, 4, 3], [6, 4, 3]], float)
    a = design_gains(prism, complete_graph(6), leader=0, solver="cvxpy")
    b = design_gains(prism, complete_graph(6), leader=0, solver="eig")
    assert a.eig_ok and b.eig_ok
    assert b.lambda_star == pytest.approx(a.lambda_star, rel=1e-2)


def test_followers_hold_the_formation_around_a_moving_leader() -> None:
    """q' = A q + v (every follower feeds the leader's velocity forward; the leader flies
    v): the followers converge to a similar copy of the shape around the leader, from any
    start, with each agent's unknown heading irrelevant (blocks commute with rotations)."""
    shape, adj = _grid9()
    leader = 4
    d = design_gains(shape, adj, leader=leader, solver="eig")
    rng = np.random.default_rng(3)
    q = rng.uniform(-20, 20, (9, 2))
    v = np.array([1.0, -0.5])
    A = d.A.copy()
    A[2 * leader:2 * leader + 2] = 0.0  # the leader ignores its row
    dt = 0.2 / float(np.max(np.abs(np.linalg.eigvals(A))))
    for _ in range(int(400 / (d.lambda_star * dt))):
        q = q + dt * ((A @ q.reshape(-1)).reshape(9, 2) + v)
        if np.linalg.norm(A @ q.reshape(-1)) < 1e-9:
            break
    rel = q - q[leader]
    want = shape - shape[leader]
    zr, zw = rel[:, 0] + 1j * rel[:, 1], want[:, 0] + 1j * want[:, 1]
    c = np.vdot(zw, zr) / np.vdot(zw, zw)  # best rotation+scale about the leader
    assert abs(c) > 1e-3
    assert np.linalg.norm(zr - c * zw) <= 1e-6 * np.linalg.norm(zr)


def test_bad_leader_rejected() -> None:
    shape, adj = _grid9()
    with pytest.raises(GainDesignError, match="leader must be a slot"):
        design_gains(shape, adj, leader=9)


def _switch_family() -> tuple[np.ndarray, list[np.ndarray]]:
    shape, a1 = _grid9()
    a2 = a1.copy()
    a2[4, 8] = a2[8, 4] = False
    a2[5, 7] = a2[7, 5] = True
    a3 = a1.copy()
    a3[0, 4] = a3[4, 0] = False
    a3[1, 3] = a3[3, 1] = True
    return shape, [a1, a2, a3]


def test_switching_eig_matches_cvxpy_and_shares_rows() -> None:
    shape, adjs = _switch_family()
    a = design_switching_gains(shape, adjs, solver="cvxpy")
    b = design_switching_gains(shape, adjs, solver="eig")
    assert b.solver == "eig" and all(d.eig_ok for d in b.designs)
    assert b.lambda_star == pytest.approx(a.lambda_star, rel=1e-2)
    for i in range(9):
        nbs = [d.neighbours(i) for d in b.designs]
        for s in range(1, 3):
            if nbs[s] == nbs[0]:
                assert np.allclose(b.designs[s].agent_gains(i).blocks,
                                   b.designs[0].agent_gains(i).blocks, atol=1e-9)
    single = min(design_gains(shape, adj, solver="eig").lambda_star for adj in adjs)
    assert 0 < b.lambda_star <= single * 1.01


@pytest.mark.parametrize("leader", [None, 2])
def test_tied_rows_are_eliminated_exactly(leader: int | None) -> None:
    """The family's shared rows are one variable per tied class (fewer variables than the
    full layout, repeated kernel rows kept once), and any point of the reduced constraint
    subspace is, in the full layout, a point where every graph's kernel rows hold and every
    tied agent's weights agree across graphs."""
    shape, adjs = _switch_family()
    q, _, dim = _check_inputs(shape, adjs[0], None)
    fam = _family(q, adjs, dim, leader)
    pb = fam.problem
    assert pb.P < fam.expand.shape[0]
    y = pb.project(np.random.default_rng(3).standard_normal(pb.P))
    x = fam.full(y)
    P = x.size
    for s, gv in enumerate(fam.graphs):
        blocks, C, _, _ = sdp_eig.graph_problem(q, gv.edges, dim, s, gv.offset, leader)
        C = sdp_eig.stack_columns([C], P)[0]
        assert np.abs(C @ x).max() < 1e-9 * np.abs(x).max()
        for blk in blocks:
            assert sdp_eig.kernel_residual(sdp_eig.pad_block(blk, P), x) < 1e-9
    for i in fam.shared_rows:
        nbs = [tuple(np.flatnonzero(a[i])) for a in adjs]
        for s in range(1, len(adjs)):
            r = nbs.index(nbs[s])
            for j in nbs[s]:
                e = (min(i, j), max(i, j))
                es = [int(np.flatnonzero((fam.graphs[t].edges == e).all(axis=1))[0])
                      for t in (s, r)]
                assert x[fam.graphs[s].edge_indices(es[0])] == pytest.approx(
                    x[fam.graphs[r].edge_indices(es[1])], abs=1e-12)


def test_switching_with_leader_and_random_family() -> None:
    shape = _random_shape(10, 5)
    base = knn_graph(shape, 4)
    other = base.copy()
    i, j = np.argwhere(np.triu(base, 1))[0]
    other[i, j] = other[j, i] = False
    fam = [base, other]
    for leader in (None, 3):
        a = design_switching_gains(shape, fam, solver="cvxpy", leader=leader)
        b = design_switching_gains(shape, fam, solver="eig", leader=leader)
        assert all(d.eig_ok for d in a.designs + b.designs)
        assert b.lambda_star == pytest.approx(a.lambda_star, rel=1e-2)


@pytest.mark.parametrize("solver", ["cvxpy", "eig"])
def test_jointly_infeasible_switching_family_is_rejected(solver: str) -> None:
    """Each graph alone holds the pentagon, but agent 0 keeps the neighbours {1, 2, 3} in
    both, so its row (and those weights) must be shared, and no shared row holds both."""
    g1 = _adj(5, [(0, 1), (1, 4), (1, 3), (0, 2), (1, 2), (0, 3), (3, 4)])
    g2 = _adj(5, [(2, 3), (0, 2), (2, 4), (0, 1), (0, 3), (3, 4), (1, 4)])
    for g in (g1, g2):
        assert design_gains(PENTAGON, g, solver=solver).lambda_star > 0.1
    with pytest.raises(GainDesignError, match=r"no gains hold every graph.*agents \[0\]"):
        design_switching_gains(PENTAGON, [g1, g2], solver=solver)


def test_switching_rejects_bad_families() -> None:
    shape, adj = _grid9()
    with pytest.raises(GainDesignError, match="at least one graph"):
        design_switching_gains(shape, [])
    lone = adj.copy()
    lone[6] = lone[:, 6] = False
    lone[6, 3] = lone[3, 6] = True
    with pytest.raises(GainDesignError, match="graph 1: agent 6 has fewer than 2"):
        design_switching_gains(shape, [adj, lone], solver="eig")
    with pytest.raises(GainDesignError, match="unknown solver"):
        design_switching_gains(shape, [adj], solver="magic")


def test_sparse_eigen_path_matches_dense() -> None:
    """The subspace iteration used above ``DENSE_MAX`` agents, run on a 60-agent block
    against the dense eigendecomposition; warm-started on a perturbed matrix too."""
    shape = _random_shape(60, 7)
    q, adj, dim = _check_inputs(shape, knn_graph(shape, 6), None)
    fam = _family(q, [adj], dim, None)
    pb = fam.problem
    x = pb.project(_initial_point(fam))
    blk = pb.blocks[0]
    dense, _ = sdp_eig._dense_eigs(blk, x)
    st = sdp_eig._EigState(k=12)
    lam, V = sdp_eig._sparse_eigs(blk, blk.matrix(x), st, beta=2.0 / float(dense[0]))
    assert lam[:5] == pytest.approx(dense[:5], rel=1e-8)
    assert np.linalg.norm(blk.kernel.conj().T @ V) < 1e-8  # off the kernel
    x2 = x + 1e-3 * pb.project(np.random.default_rng(1).standard_normal(x.size))
    lam2, _ = sdp_eig._sparse_eigs(blk, blk.matrix(x2), st, beta=2.0 / float(dense[0]))
    assert lam2[:5] == pytest.approx(sdp_eig._dense_eigs(blk, x2)[0][:5], rel=1e-8)


def test_projection_keeps_the_kernel_exact() -> None:
    shape = _random_shape(30, 2)
    q, adj, dim = _check_inputs(shape, knn_graph(shape, 5), None)
    fam = _family(q, [adj], dim, None)
    pb = fam.problem
    x = pb.project(np.random.default_rng(0).standard_normal(pb.P))
    assert np.abs(pb.C @ x).max() < 1e-9 * np.abs(x).max()
    assert sdp_eig.kernel_residual(pb.blocks[0], x) < 1e-9


@pytest.mark.parametrize("leader", [None, 0])
def test_random_team_agrees_with_cvxpy_to_one_percent(leader: int | None) -> None:
    """The bench's small case (12 agents, 5-nearest-neighbour graph)."""
    shape = bench_shape(12, 1013)
    adj = knn_graph(shape, 5)
    a = design_gains(shape, adj, solver="cvxpy", leader=leader)
    b = design_gains(shape, adj, solver="eig", leader=leader)
    assert b.lambda_star == pytest.approx(a.lambda_star, rel=1e-2)
    assert b.lambda_star <= a.lambda_star * (1 + 1e-4)


def test_unknown_effort_rejected() -> None:
    with pytest.raises(GainDesignError, match="unknown effort"):
        design_gains(PENTAGON, complete_graph(5), effort="max")
