"""Gain design: SDP identities, solver agreement, infeasible graphs, bad input, gains file."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from ground.gains import (
    GainDesignError,
    complete_graph,
    design_for_formation,
    design_gains,
    design_switching_gains,
    knn_graph,
    similarity_basis,
)
from protocol.gains_file import GainsFileError, dumps_gains, loads_gains
from protocol.mission import load_mission


def _grid9():
    f = load_mission("grid9").formation
    return np.array(f.shape, dtype=float), f.adjacency()


def _lattice(n_side: int = 3) -> np.ndarray:
    n = n_side * n_side
    adj = np.zeros((n, n), dtype=bool)
    for i in range(n):
        r, c = divmod(i, n_side)
        if c < n_side - 1:
            adj[i, i + 1] = adj[i + 1, i] = True
        if r < n_side - 1:
            adj[i, i + n_side] = adj[i + n_side, i] = True
    return adj


def _random_shape(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    pts: list[np.ndarray] = []
    while len(pts) < n:
        c = rng.uniform(0, 4 * math.sqrt(n), 2)
        if all(np.linalg.norm(c - p) >= 2.0 for p in pts):
            pts.append(c)
    return np.array(pts)


TRIANGLE = np.array([[0.0, 0.0], [6.0, 0.0], [3.0, 5.196]])
PRISM = np.array([[0, 0, 0], [6, 0, 0], [3, 5, 0], [3, -2, 3], [0, 4, 3], [6, 4, 3]], float)


@pytest.mark.parametrize("solver", ["cvxpy", "eig"])
def test_triangle_and_complete_graphs_give_lambda_one(solver: str) -> None:
    d = design_gains(TRIANGLE, complete_graph(3), solver=solver)
    assert d.lambda_star == pytest.approx(1.0, abs=1e-4)
    shape, _ = _grid9()
    dk = design_gains(shape, complete_graph(9), solver=solver)
    assert dk.lambda_star == pytest.approx(1.0, abs=1e-4)
    for dsg in (d, dk):
        assert dsg.eig_ok and dsg.kernel_dim == 4


@pytest.mark.parametrize("solver", ["cvxpy", "eig"])
def test_kernel_is_exactly_the_similarity_directions(solver: str) -> None:
    shape, adj = _grid9()
    d = design_gains(shape, adj, solver=solver)
    N = similarity_basis(shape, 2)
    assert np.linalg.norm(d.A @ N) <= 1e-9 * np.linalg.norm(d.A)
    ev = np.linalg.eigvalsh(d.A)
    assert np.sum(np.abs(ev) < 1e-8) == 4  # kernel dimension exactly 4
    nonzero = ev[np.abs(ev) >= 1e-8]
    assert np.all(nonzero < 0)
    # lambda_star: smallest non-kernel eigenvalue of -A over their mean
    assert d.lambda_star == pytest.approx(-nonzero.max() / np.mean(-nonzero), rel=1e-6)
    # Published values for the 16-edge grid graph and the lattice.
    assert d.lambda_star == pytest.approx(0.323, abs=2e-3)
    assert design_gains(shape, _lattice(), solver=solver).lambda_star == pytest.approx(
        0.167, abs=2e-3)


def test_blocks_have_the_complex_form_and_symmetry() -> None:
    shape, adj = _grid9()
    d = design_gains(shape, adj)
    assert np.allclose(d.A, d.A.T)
    for i, j in d.edges:
        b = d.block(i, j)
        assert b[0, 0] == b[1, 1] and b[0, 1] == -b[1, 0]
    assert not np.any(d.block(0, 8))  # non-neighbours get no gain
    g = d.agent_gains(4)
    assert g.neighbours == (0, 1, 3, 5, 7, 8)
    assert g.blocks.shape == (6, 2, 2)
    assert g.desired_dist_m[0] == pytest.approx(math.hypot(6, 6))


def test_eig_solver_matches_cvxpy_on_random_formations() -> None:
    for n, seed in ((10, 1), (14, 2)):
        shape = _random_shape(n, seed)
        adj = knn_graph(shape, 5)
        a = design_gains(shape, adj, solver="cvxpy")
        b = design_gains(shape, adj, solver="eig")
        assert a.eig_ok and b.eig_ok
        assert b.lambda_star == pytest.approx(a.lambda_star, rel=1e-2)


def test_eig_solver_handles_larger_teams() -> None:
    shape = _random_shape(40, 3)
    d = design_gains(shape, knn_graph(shape, 6))
    assert d.solver == "eig" and d.eig_ok and d.lambda_star > 0.01


def test_3d_design_shared_up_and_flat_case() -> None:
    # Two-level prism (non-flat): kernel = xy rot/scale, z scale, 3 translations = 6.
    d = design_gains(PRISM, complete_graph(6))
    assert d.dim == 3 and d.kernel_dim == 6 and d.eig_ok
    assert d.lambda_star == pytest.approx(1.0, abs=1e-3)
    for i, j in d.edges:
        b = d.block(i, j)
        assert b[0, 2] == b[1, 2] == b[2, 0] == b[2, 1] == 0.0
        assert b[0, 0] == b[1, 1] and b[0, 1] == -b[1, 0]
    # A square pyramid cannot be held: its apex sees every neighbour at the same altitude
    # difference, which forces all its vertical gains to zero.
    pyr = np.array([[0, 0, 0], [4, 0, 0], [4, 4, 0], [0, 4, 0], [2, 2, 3]], dtype=float)
    with pytest.raises(GainDesignError, match="agent 4 has fewer than 2"):
        design_gains(pyr, complete_graph(5))
    # Flat 3-D formation: no vertical scale direction, kernel 5.
    flat = design_gains(TRIANGLE, complete_graph(3), dim=3)
    assert flat.kernel_dim == 5 and flat.eig_ok
    assert np.linalg.norm(flat.A @ similarity_basis(flat.shape, 3)) < 1e-9


def test_infeasible_graphs_name_the_agents() -> None:
    shape, adj = _grid9()
    adj = adj.copy()
    for j in (3, 7):  # agent 4 keeps neighbours 0, 1, 5, 8; make agent 6 have one neighbour
        adj[6, j] = adj[j, 6] = False
    adj[6, 3] = adj[3, 6] = True
    adj[6, 7] = adj[7, 6] = False
    with pytest.raises(GainDesignError, match="agent 6 has fewer than 2"):
        design_gains(shape, adj)
    # The 8-agent cube with its 12 edges (each vertex has one neighbour at another
    # altitude): with the vertical scale free (kernel [xy, xy rot90, z, 1x, 1y, 1z]) the two
    # layers only need same-level vertical coupling, so this design holds it (lambda* 0.75).
    cube = np.array([[x, y, z] for z in (0, 4) for y in (0, 4) for x in (0, 4)], dtype=float)
    cadj = np.zeros((8, 8), dtype=bool)
    for i in range(8):
        for j in range(8):
            if np.sum(np.abs(cube[i] - cube[j]) > 0) == 1:
                cadj[i, j] = True
    assert cadj.sum() == 24
    dc = design_gains(cube, cadj)
    assert dc.eig_ok and dc.lambda_star == pytest.approx(0.75, abs=1e-3)


@pytest.mark.parametrize(
    ("shape", "adj", "match"),
    [
        (np.zeros((4, 4)), complete_graph(4), "shape must be"),
        (TRIANGLE, complete_graph(4), "adjacency must be"),
        (TRIANGLE, np.triu(complete_graph(3)), "symmetric"),
        (np.array([[0, 0], [1, 0], [1, 0], [0, 1.0]]), complete_graph(4), "duplicate"),
        (TRIANGLE, np.full((3, 3), 2), "boolean"),
        (np.array([[0, 0], [1, np.nan], [0, 1.0]]), complete_graph(3), "non-finite"),
        (TRIANGLE[:2], complete_graph(2), "at least 3"),
        (TRIANGLE, np.ones((3, 3), dtype=bool), "self-loop"),
    ],
)
def test_bad_input_gives_clear_errors(shape, adj, match) -> None:
    with pytest.raises(GainDesignError, match=match):
        design_gains(shape, adj)


def test_design_for_mission_formation() -> None:
    d = design_for_formation(load_mission("triangle3").formation)
    assert d.n == 3 and d.lambda_star == pytest.approx(1.0, abs=1e-4)


def test_unknown_solver_rejected() -> None:
    with pytest.raises(GainDesignError, match="unknown solver"):
        design_gains(TRIANGLE, complete_graph(3), solver="magic")


def test_gains_file_round_trips_exactly() -> None:
    shape, adj = _grid9()
    d = design_gains(shape, adj)
    text = dumps_gains(d)
    back = loads_gains(text)
    assert np.array_equal(back.A, d.A)
    assert np.array_equal(back.edge_gains, d.edge_gains)
    assert np.array_equal(back.shape, d.shape)
    assert back.edges == d.edges and back.lambda_star == d.lambda_star
    assert dumps_gains(back) == text
    d3 = design_gains(PRISM, complete_graph(6))
    assert np.array_equal(loads_gains(dumps_gains(d3)).A, d3.A)


def test_gains_file_rejects_tampering() -> None:
    d = design_gains(TRIANGLE, complete_graph(3))
    doc = json.loads(dumps_gains(d))
    for mutate, match in (
        (lambda x: x.update(format="other"), "not a swarmsight"),
        (lambda x: x.update(version=99), "version"),
        (lambda x: x["edges"][0].__setitem__(2, 1.5), "float.hex"),
        (lambda x: x["edges"][0].__setitem__(1, 7), "bad agent ids"),
        (lambda x: x["edges"].append(list(x["edges"][0])), "duplicated"),
        (lambda x: x["shape"].pop(), "n points"),
        (lambda x: x["edges"][0].__setitem__(2, "inf"), "float.hex|finite"),
    ):
        bad = json.loads(json.dumps(doc))
        mutate(bad)
        with pytest.raises(GainsFileError, match=match):
            loads_gains(json.dumps(bad))
    with pytest.raises(GainsFileError, match="not JSON"):
        loads_gains(b"\xff\x00")


def test_switching_design_shares_rows_and_certificate() -> None:
    shape, a1 = _grid9()
    a2 = a1.copy()
    a2[4, 8] = a2[8, 4] = False  # drop one diagonal, add the crossing one
    a2[5, 7] = a2[7, 5] = True
    sw = design_switching_gains(shape, [a1, a2])
    d1, d2 = sw.designs
    assert d1.eig_ok and d2.eig_ok
    same = [i for i in range(9) if d1.neighbours(i) == d2.neighbours(i)]
    assert same == [0, 1, 2, 3, 6]
    for i in same:
        assert np.allclose(d1.agent_gains(i).blocks, d2.agent_gains(i).blocks, atol=1e-7)
    single = min(design_gains(shape, a).lambda_star for a in (a1, a2))
    assert 0 < sw.lambda_star <= single + 1e-4
    assert sw.gains_for(4, d2.neighbours(4)).neighbours == d2.neighbours(4)
    with pytest.raises(KeyError):
        sw.gains_for(4, (0,))
