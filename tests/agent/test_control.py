"""Control law, avoidance and gridlock resolution (pure modules and the planar simulator)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agent.control.avoidance import avoid, choose_rotation
from agent.control.gridlock import mutual_best, pair_cost, slot_matrices
from agent.control.law import formation_control, saturate
from bench.sim2d import (
    SimParams,
    random_starts,
    simulate,
    simulate_agents,
)
from ground.gains import complete_graph, design_gains
from protocol.formation import formation_errors
from protocol.mission import load_mission


@pytest.fixture(scope="module")
def tri():
    f = load_mission("triangle3").formation
    return design_gains(np.array(f.shape, dtype=float), complete_graph(3))


def _rot(a: float) -> np.ndarray:
    return np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])


# --------------------------------------------------------------------------- control law


def test_control_is_invariant_to_each_agents_heading(grid9_design) -> None:
    rng = np.random.default_rng(0)
    q = rng.uniform(0, 10, (9, 2))
    world = (grid9_design.A @ q.reshape(-1)).reshape(9, 2)  # u_i = sum_j A_ij (q_j - q_i)
    for i in range(9):
        g = grid9_design.agent_gains(i)
        for yaw in rng.uniform(-np.pi, np.pi, 5):
            R = _rot(yaw)  # agent frame -> world
            local = {j: R.T @ (q[j] - q[i]) for j in g.neighbours}
            u_local = formation_control(local, g)
            assert np.allclose(R @ u_local, world[i], atol=1e-9)


def test_3d_control_is_invariant_to_heading_about_up() -> None:
    prism = np.array([[0, 0, 0], [6, 0, 0], [3, 5, 0], [3, -2, 3], [0, 4, 3], [6, 4, 3]],
                     dtype=float)
    d = design_gains(prism, complete_graph(6))
    rng = np.random.default_rng(4)
    q = rng.uniform(0, 10, (6, 3))
    world = (d.A @ q.reshape(-1)).reshape(6, 3)
    for i in range(6):
        g = d.agent_gains(i)
        yaw = rng.uniform(-np.pi, np.pi)
        R = np.eye(3)
        R[:2, :2] = _rot(yaw)
        u = formation_control({j: R.T @ (q[j] - q[i]) for j in g.neighbours}, g)
        assert np.allclose(R @ u, world[i], atol=1e-9)


def test_law_inputs_array_dict_missing_and_errors(grid9_design) -> None:
    g = grid9_design.agent_gains(0)
    rel = np.array([[6.0, 0.0], [0.0, 6.0], [6.0, 6.0]])
    as_dict = dict(zip(g.neighbours, rel, strict=True))
    assert np.allclose(formation_control(rel, g), formation_control(as_dict, g))
    partial = formation_control({g.neighbours[0]: rel[0]}, g)
    assert np.allclose(partial, g.blocks[0] @ rel[0])
    with_nan = dict(as_dict)
    with_nan[g.neighbours[1]] = np.array([np.nan, 0.0])
    assert np.all(np.isfinite(formation_control(with_nan, g)))
    with pytest.raises(ValueError, match="must be"):
        formation_control(rel[:2], g)
    with pytest.raises(ValueError, match="non-neighbours"):
        formation_control({8: rel[0]}, g)
    with pytest.raises(ValueError, match="gain"):
        formation_control(rel, g, gain=-1.0)
    # At the desired formation (any rotation/scale) the command vanishes...
    assert np.allclose(formation_control(rel * 0.3 @ _rot(1.0).T, g), 0.0, atol=1e-12)
    # ...and the fixed-scale term pulls towards the metric size only.
    u = formation_control(rel * 0.5, g, scale_gain=1.0)
    assert u @ rel.sum(axis=0) < 0  # neighbours too close: the scale term moves away
    assert np.linalg.norm(formation_control(rel, g, scale_gain=1.0)) < 1e-12


def test_saturation_keeps_direction() -> None:
    u = np.array([[3.0, 4.0], [0.3, 0.4]])
    s = saturate(u, 1.0)
    assert np.allclose(s[0], [0.6, 0.8]) and np.allclose(s[1], u[1])


@pytest.mark.parametrize("name", ["tri", "grid9_design"])
def test_converges_under_rotated_and_scaled_controls(name, request) -> None:
    """Forced per-agent rotations up to 85 deg and scale errors in [0.5, 2]: all converge."""
    design = request.getfixturevalue(name)
    starts = random_starts(np.random.default_rng(7), 40, design.n, 10.0, 1.0)
    p = SimParams(controller="no_avoidance", scale_gain=0.0, gain=0.5, dt_s=0.05,
                  rotation_max_rad=math.radians(85), scale_err=(0.5, 2.0), t_max_s=200.0)
    res = simulate(design, starts, p, seed=1)
    assert res.converged.all(), res.final_error[~res.converged]


def test_rotations_beyond_90_degrees_can_fail(grid9_design) -> None:
    starts = random_starts(np.random.default_rng(8), 40, 9, 10.0, 1.0)
    p = SimParams(controller="no_avoidance", scale_gain=0.0, gain=0.5, dt_s=0.05,
                  rotation_max_rad=math.radians(150), scale_err=(0.5, 2.0), t_max_s=60.0)
    assert simulate(grid9_design, starts, p, seed=1).converged.mean() < 0.9


def test_similarity_error_is_scale_and_rotation_free() -> None:
    s = np.array([[0.0, 0.0], [6.0, 0.0], [3.0, 5.0], [1.0, 1.0]])
    q = 0.2 * s @ _rot(2.0).T + np.array([5.0, -3.0])
    assert formation_errors(q, s) < 1e-6  # sqrt(1 - cos^2) of rounding
    assert formation_errors(q[[1, 0, 2, 3]], s) > 0.1


# --------------------------------------------------------------------------- avoidance


def _blocked(direction: np.ndarray, rel: np.ndarray, radius: float, keep: float,
             method: str) -> bool:
    ang = math.atan2(direction[1], direction[0])
    for r in rel:
        d = float(np.linalg.norm(r))
        if d >= radius:
            continue
        half = math.pi / 2 if method == "halfplane" else math.asin(min(1.0, keep / d))
        off = abs((ang - math.atan2(r[1], r[0]) + math.pi) % (2 * math.pi) - math.pi)
        if off < half - 1e-6:
            return True
    return False


@pytest.mark.parametrize("method", ["sector", "halfplane"])
def test_avoidance_never_rotates_more_than_90_degrees(method: str) -> None:
    rng = np.random.default_rng(3)
    stops = rotations = 0
    for _ in range(2000):
        u = rng.normal(size=2)
        rel = rng.uniform(-2.5, 2.5, (rng.integers(0, 7), 2))
        res = avoid(u, rel, 1.5, keep_out_m=0.8, method=method,
                    prefer_right_rad=rng.uniform(0, 0.3), brake_horizon_s=None)
        assert abs(res.angle_rad) <= math.pi / 2 + 1e-9
        if res.stopped:
            stops += 1
            assert not np.any(res.u)
            continue
        assert np.linalg.norm(res.u) == pytest.approx(np.linalg.norm(u))
        cosang = res.u @ u / (np.linalg.norm(u) ** 2)
        assert cosang >= -1e-9  # within 90 degrees of the command
        assert not _blocked(res.u, rel, 1.5, 0.8, method)
        rotations += res.angle_rad != 0
    assert stops > 0 and rotations > 0  # both branches exercised


def test_braking_holds_every_cap_and_never_turns_back() -> None:
    rng = np.random.default_rng(5)
    for _ in range(2000):
        u = rng.normal(size=2)
        rel = rng.uniform(-6, 6, (rng.integers(1, 6), 2))
        res = avoid(u, rel, 1.5, keep_out_m=0.75, brake_horizon_s=4.0)
        rot = avoid(u, rel, 1.5, keep_out_m=0.75, brake_horizon_s=None)
        if res.stopped:
            assert not np.any(res.u)
            continue
        assert res.u @ u >= -1e-9  # within 90 degrees of the command
        # at most the opening speed inside the keep-out disc faster than the law asked
        assert np.linalg.norm(res.u) <= np.linalg.norm(rot.u) + 0.75 / 4.0 + 1e-9
        for r in rel:  # every agent's cap holds at once
            d = float(np.linalg.norm(r))
            assert res.u @ (r / d) <= max(0.0, d - 0.75) / 4.0 + 1e-9  # scaled: >= 0 caps


def _head_on(latency_s: float, offset_m: float, **kw: object) -> tuple[float, float]:
    """Two agents 10 m apart flying at 1 m/s to each other's start (``offset_m`` sideways),
    each seeing the other where it was ``latency_s`` ago: (closest pass m, worst final
    distance to the goal m)."""
    dt = 0.05
    p = [np.array([-5.0, 0.0]), np.array([5.0, offset_m])]
    goal = [np.array([5.0, 0.0]), np.array([-5.0, offset_m])]
    hist: list[list[np.ndarray]] = []
    lag = round(latency_s / dt)
    closest = math.inf
    for _ in range(round(30 / dt)):
        hist.append([q.copy() for q in p])
        seen = hist[max(0, len(hist) - 1 - lag)]
        nxt = []
        for i in range(2):
            u = goal[i] - p[i]
            n = float(np.linalg.norm(u))
            u = u / n * min(1.0, n) if n > 1e-9 else 0 * u
            nxt.append(p[i] + dt * avoid(u, (seen[1 - i] - seen[i]).reshape(1, 2), 1.5,
                                         **kw).u)  # type: ignore[arg-type]
        p = nxt
        closest = min(closest, float(np.linalg.norm(p[0] - p[1])))
    return closest, max(float(np.linalg.norm(p[i] - goal[i])) for i in range(2))


@pytest.mark.parametrize("offset_m", [0.0, 0.3, 1.0])
def test_head_on_with_late_fixes_keeps_clear(offset_m: float) -> None:
    # fixes half a second old: the rotation alone let head-on agents collide (0.04 m,
    # grid9 at speed 1.0 had a 0.71 m pass); with braking they stay beyond the keep-out
    # disc (safety radius / 2 = 0.75 m), far from touching (2 body radii = 0.5 m), and still
    # get past each other
    closest, left = _head_on(0.5, offset_m)
    assert closest >= 0.75
    assert left < 0.05
    if offset_m == 0.0:
        assert _head_on(0.5, offset_m, brake_horizon_s=None)[0] < 0.5  # the defect


def test_avoidance_smallest_rotation_and_3d() -> None:
    u = np.array([1.0, 0.0])
    # Agent dead ahead at 1 m, keep-out 0.5: sector half-angle 30 deg.
    res = avoid(u, np.array([[1.0, 0.0]]), 1.5, keep_out_m=0.5)
    assert abs(res.angle_rad) == pytest.approx(math.radians(30), abs=1e-4)
    res_r = avoid(u, np.array([[1.0, 0.0]]), 1.5, keep_out_m=0.5, prefer_right_rad=0.1)
    assert res_r.angle_rad < 0  # clockwise preference
    far = avoid(u, np.array([[3.0, 0.0]]), 1.5)
    assert far.angle_rad == 0 and not far.active
    # Boxed in by the half-plane rule: stop.
    box = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
    assert avoid(u, box, 1.5, method="halfplane").stopped
    # 3-D: rotation about up; an agent well above is ignored; z component kept.
    u3 = np.array([1.0, 0.0, 0.3])
    r3 = avoid(u3, np.array([[1.0, 0.0, 0.0]]), 1.5, keep_out_m=0.5)
    assert r3.u[2] == 0.3 and abs(r3.angle_rad) > 0
    assert avoid(u3, np.array([[1.0, 0.0, 3.0]]), 1.5).angle_rad == 0


def test_avoidance_bad_input() -> None:
    with pytest.raises(ValueError, match="u must"):
        avoid(np.zeros(4), np.zeros((0, 4)), 1.0)
    with pytest.raises(ValueError, match="neighbour positions"):
        avoid(np.ones(2), np.zeros((3, 3)), 1.0)
    with pytest.raises(ValueError, match="safety_radius"):
        avoid(np.ones(2), np.zeros((1, 2)), -1.0)
    with pytest.raises(ValueError, match="max_rotation"):
        avoid(np.ones(2), np.zeros((1, 2)), 1.0, max_rotation_rad=2.0)
    res = avoid(np.ones(2), np.array([[np.nan, 0.0], [5.0, 5.0]]), 1.0)  # NaN row dropped
    assert not res.stopped and res.angle_rad == 0


def test_extra_keep_out_for_positions_known_less_well(grid9_design) -> None:
    """``extra_keep_out_m`` widens one row's keep-out: an agent 1.0 m ahead with the plain
    keep-out (0.75 m) allows a slow approach, with 0.5 m more it blocks the half-plane (a
    head-on command stops) and a sideways command is braked to open the gap. The
    controller gives the margin to the second-hand positions only."""
    ahead = np.array([[1.0, 0.0]])
    plain = avoid(np.array([1.0, 0.0]), ahead, 1.5)
    assert not plain.stopped and 0.0 < plain.u[0] <= (1.0 - 0.75) / 4.0 + 1e-9
    wide = avoid(np.array([1.0, 0.0]), ahead, 1.5, extra_keep_out_m=np.array([0.5]))
    assert wide.stopped and np.allclose(wide.u, 0.0)
    side = avoid(np.array([0.3, 1.0]), ahead, 1.5, extra_keep_out_m=np.array([0.5]))
    assert not side.stopped and side.u[0] < 0.0  # moving away from it: the gap opens
    with pytest.raises(ValueError, match="extra_keep_out_m"):
        avoid(np.ones(2), ahead, 1.5, extra_keep_out_m=np.array([0.5, 0.5]))
    with pytest.raises(ValueError, match="extra_keep_out_m"):
        avoid(np.ones(2), ahead, 1.5, extra_keep_out_m=np.array([-0.1]))
    # the agents' controller: the same place as a neighbour or as a second-hand position
    from agent.controller import GainsController
    from protocol.gains_file import dumps_gains
    from protocol.mission import FlightConfig
    fl = FlightConfig(safety_radius_m=1.5)
    ctrl = GainsController(dumps_gains(grid9_design).encode(), tuple(range(9)), 4, fl)
    q = {j: np.array([6.0, 6.0]) for j in ctrl.neighbours}  # the law: forward and right
    near = np.array([1.05, 0.0])  # level frame: 1.05 m ahead
    u = np.asarray(ctrl.compute(0.0, q, {99: near}).u_mps)
    assert u[0] <= 1e-9  # second hand: inside its 1.25 m keep-out, no approach
    u_plain = np.asarray(ctrl.compute(0.0, q).u_mps)
    assert u_plain[0] > 0.1  # without it the command heads that way


# --------------------------------------------------------------------------- gridlock


def test_swap_cost_is_the_exact_change_of_V(grid9_design) -> None:
    rng = np.random.default_rng(5)
    Ac, abar = slot_matrices(grid9_design)
    A = grid9_design.A
    for _ in range(20):
        q = rng.uniform(0, 10, (9, 2))
        slots = rng.permutation(9)  # agent -> slot
        qs = np.zeros((9, 2))
        qs[slots] = q  # slot-ordered positions

        def V(x: np.ndarray) -> float:
            return float(-0.5 * x.reshape(-1) @ A @ x.reshape(-1))

        u = (A @ qs.reshape(-1)).reshape(9, 2)[slots]  # agent-ordered formation term
        i, j = rng.choice(9, 2, replace=False)
        d = q[j] - q[i]
        dv = pair_cost(np.array(-(u[i] @ d)), np.array(u[j] @ d), np.array(d @ d),
                       np.array(d @ d), np.array(slots[i]), np.array(slots[j]), Ac, abar)
        swapped = slots.copy()
        swapped[i], swapped[j] = slots[j], slots[i]
        qs2 = np.zeros((9, 2))
        qs2[swapped] = q
        assert float(dv) == pytest.approx(V(qs2) - V(qs), abs=1e-9)


def test_mutual_best_pairs_are_disjoint() -> None:
    rng = np.random.default_rng(2)
    for _ in range(50):
        dv = rng.normal(size=(7, 7))
        dv = dv + dv.T
        cand = rng.random((7, 7)) < 0.7
        cand = cand & cand.T
        part = mutual_best(dv, cand, 0.1)
        for i, j in enumerate(part):
            if j >= 0:
                assert part[j] == i and dv[i, j] < -0.1 and cand[i, j]


def test_concurrent_swaps_do_not_interfere_and_lower_V(grid9_design) -> None:
    from agent.control.gridlock import non_interfering

    rng = np.random.default_rng(9)
    Ac, abar = slot_matrices(grid9_design)
    A, adj = grid9_design.A, grid9_design.adjacency
    went = 0
    for _ in range(100):
        q = rng.uniform(0, 10, (9, 2))
        slots = rng.permutation(9)
        qs = np.zeros((9, 2))
        qs[slots] = q
        u = (A @ qs.reshape(-1)).reshape(9, 2)[slots]
        d = q[None, :, :] - q[:, None, :]  # [i, j] = q_j - q_i
        h = -np.einsum("id,ijd->ij", u, d)
        d2 = np.sum(d * d, axis=2)
        dv = pair_cost(h, h.T, d2, d2.T, slots[:, None], slots[None, :], Ac, abar)
        part = non_interfering(mutual_best(dv, ~np.eye(9, dtype=bool), 0.0), dv, slots, adj)
        new = slots.copy()
        total = 0.0
        for i, j in enumerate(part):
            if j > i:
                new[i], new[j] = slots[j], slots[i]
                total += dv[i, j]
                went += 1
        qs2 = np.zeros((9, 2))
        qs2[new] = q
        v0 = -0.5 * qs.reshape(-1) @ A @ qs.reshape(-1)
        v1 = -0.5 * qs2.reshape(-1) @ A @ qs2.reshape(-1)
        assert v1 - v0 == pytest.approx(total, abs=1e-8)  # costs add: no cross terms
        assert total <= 0
    assert went > 100


def test_gridlock_monitor() -> None:
    from agent.control.gridlock import GridlockMonitor

    m = GridlockMonitor()
    flags = [m.update(0.1 * k, avoiding=True, stopped=False, u_norm=0.5) for k in range(15)]
    assert not any(flags[:9]) and flags[-1]  # needs a full window of avoidance
    assert not m.update(1.6, avoiding=True, stopped=False, u_norm=0.0)  # at its slot
    m2 = GridlockMonitor()
    out = [m2.update(0.1 * k, avoiding=k % 2 == 0, stopped=False, u_norm=0.5)
           for k in range(30)]
    assert not any(out)  # half the time avoiding: not locked
    m3 = GridlockMonitor(fraction=1.1)  # only the long-stop rule can fire
    res = [m3.update(0.1 * k, avoiding=False, stopped=True, u_norm=0.5) for k in range(35)]
    assert not res[29] and res[30] and res[34]


def _gridlock_case(design):
    """Random grid9 starts where the paper's rule ends in gridlock (searched once)."""
    starts = random_starts(np.random.default_rng(12), 60, 9, 10.0, 1.0)
    res = simulate(design, starts, SimParams(controller="paper_rule", t_max_s=60.0), seed=2)
    idx = np.nonzero(res.gridlock)[0]
    assert idx.size >= 2
    return starts[idx[:2]]


def test_constructed_gridlock_is_broken_by_slot_swaps(grid9_design) -> None:
    cases = _gridlock_case(grid9_design)
    for k, start in enumerate(cases):
        paper = simulate_agents(grid9_design, start, SimParams(controller="paper_rule", t_max_s=40),
                                seed=k)
        assert not paper["converged"]
        fixed = simulate_agents(grid9_design, start, SimParams(controller="resolved", t_max_s=60),
                                seed=k)
        assert fixed["converged"] and fixed["consistent"], fixed
        assert fixed["swaps"] > 0
        assert fixed["min_separation_m"] > 0.5
        assert sorted(fixed["slots"]) == list(range(9))


def test_head_on_pair_does_not_collide(tri) -> None:
    # Two agents that must pass through each other's position.
    start = np.array([[0.0, 0.0], [6.0, 0.0], [3.0, -5.196]])
    for c in ("paper_rule", "resolved"):
        out = simulate_agents(tri, start, SimParams(controller=c, t_max_s=60), seed=0)
        assert out["min_separation_m"] > 0.5


def test_resolved_beats_paper_rule_on_grid9(grid9_design) -> None:
    starts = random_starts(np.random.default_rng(21), 80, 9, 10.0, 1.0)
    res = {c: simulate(grid9_design, starts, SimParams(controller=c, t_max_s=80.0), seed=3)
           for c in ("no_avoidance", "paper_rule", "resolved")}
    assert res["resolved"].success.all()
    assert not res["resolved"].collision.any()
    assert res["no_avoidance"].collision.mean() > 0.5
    assert res["paper_rule"].success.mean() < res["resolved"].success.mean()
    assert res["resolved"].min_separation_m.min() > 0.5


def test_sim_rejects_bad_arguments(grid9_design, tri) -> None:
    with pytest.raises(ValueError, match="controller"):
        simulate(grid9_design, np.zeros((1, 9, 2)), SimParams(controller="magic"))
    with pytest.raises(ValueError, match="agents"):
        simulate(grid9_design, np.zeros((1, 3, 2)), SimParams())


def test_avoid_matches_the_vectorised_core_with_and_without_agents_near() -> None:
    """``avoid`` skips the candidate search when nobody is inside the safety radius; on random
    scenes (some agents near, some not) its rotation and flags equal ``choose_rotation``'s."""
    rng = np.random.default_rng(5)
    near_seen = far_seen = 0
    for _ in range(2000):
        k = int(rng.integers(0, 5))
        rel = rng.normal(0.0, 5.0, (k, 2))
        u = rng.normal(0.0, 1.0, 2)
        r = avoid(u, rel, 3.0, brake_horizon_s=None)
        rc = rel[:, 0] + 1j * rel[:, 1]
        th, stopped, active = choose_rotation(np.array(complex(u[0], u[1])), rc,
                                              np.ones(k, bool), 3.0, 1.5)
        assert r.stopped == bool(stopped) and r.active == bool(active)
        assert r.angle_rad == float(th)
        near_seen += bool(active)
        far_seen += not bool(active)
    assert near_seen > 100 and far_seen > 100
