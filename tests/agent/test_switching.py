"""Switching sensing graphs: the joint switching design (feasible family, a known
infeasible family rejected), the schedule parsed strictly, the gains family file, and a
team of four pure agent cores flying ``deploy/missions/quad4_switch.yaml``'s schedule with
the joint gains against the union graph's gains alone (``quad4_switch_single.yaml``).

World here: NED metres; each agent has its own unknown heading and measures only its
current neighbours' positions in its level frame (exact, 2 Hz, staggered).
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import yaml

from agent.control.switching import SwitchingController, scheduled_graph
from ground.gains import GainDesignError, design_gains, design_switching_gains, similarity_basis
from protocol.formation import formation_error
from protocol.gains_file import (
    GainsFileError,
    dumps_gains,
    dumps_gains_family,
    loads_gains_family,
)
from protocol.geometry import rot2, wrap_pi
from protocol.mission import MISSIONS_DIR, MissionError, load_mission, parse_mission
from tests.agent.team import take_off_and_start, telemetry

JOINT = load_mission("quad4_switch")
SINGLE = load_mission("quad4_switch_single")
SHAPE = np.array(JOINT.formation.shape, float)
N = len(SHAPE)
SW = JOINT.formation.switching
assert SW is not None


def _adj(edges: object) -> np.ndarray:
    a = np.zeros((N, N), bool)
    for i, j in edges:  # type: ignore[attr-defined]
        a[i, j] = a[j, i] = True
    return a


@pytest.fixture(scope="module")
def family() -> bytes:
    fam = design_switching_gains(SHAPE, [JOINT.formation.adjacency(g)
                                         for g in range(len(SW.graphs))], solver="cvxpy")
    return dumps_gains_family(fam.designs).encode()


@pytest.fixture(scope="module")
def union() -> bytes:
    return dumps_gains(design_gains(SHAPE, SINGLE.formation.adjacency())).encode()


# --------------------------------------------------------------------------- design


def test_switching_design_is_feasible_with_a_common_certificate() -> None:
    """Both graphs of the mission's family: every A_s annihilates the similarity basis,
    symmetric, negative definite off it with the common lambda* (the shared Lyapunov
    function), the two solvers agree on lambda* within 1 %."""
    adjs = [JOINT.formation.adjacency(g) for g in range(len(SW.graphs))]
    a = design_switching_gains(SHAPE, adjs, solver="cvxpy")
    b = design_switching_gains(SHAPE, adjs, solver="eig")
    assert a.lambda_star > 0.1
    assert b.lambda_star == pytest.approx(a.lambda_star, rel=0.01)
    Nb = similarity_basis(SHAPE, 2)
    for d, adj in zip(a.designs, adjs, strict=True):
        assert d.eig_ok
        assert np.linalg.norm(d.A @ Nb) <= 1e-6 * np.linalg.norm(d.A)
        assert np.allclose(d.A, d.A.T, atol=1e-9)
        ev = np.linalg.eigvalsh(d.A)
        assert ev[-5] < 0 and np.sum(np.abs(ev) < 1e-7) == 4
        for i, j in itertools.product(range(N), repeat=2):
            if i != j and not adj[i, j]:
                assert np.allclose(d.A[2 * i:2 * i + 2, 2 * j:2 * j + 2], 0)
    assert min(d.lambda_star for d in a.designs) == pytest.approx(a.lambda_star, rel=1e-6)


def test_a_known_infeasible_family_is_rejected() -> None:
    """The complete graph with the two diagonal-less graphs: agent 1 has the same
    neighbours in K4 and in the graph without (0, 2), so its row must be shared, and the
    two-neighbour rows of 0 and 2 leave no symmetric completion: no common design."""
    k4 = list(itertools.combinations(range(N), 2))
    cyc = [(0, 1), (1, 2), (2, 3), (0, 3)]
    fam = [_adj(k4), _adj(cyc + [(0, 2)]), _adj(cyc + [(1, 3)])]
    with pytest.raises(GainDesignError, match="infeasible"):
        design_switching_gains(SHAPE, fam, solver="cvxpy")
    # each graph alone is fine: it is the family that cannot be held
    for a in fam:
        assert design_gains(SHAPE, a).eig_ok
    # an agent with a single neighbour in one graph: named
    with pytest.raises(GainDesignError, match="graph 1: agent 3 has fewer than 2"):
        design_switching_gains(SHAPE, [fam[1], _adj([(0, 1), (1, 2), (0, 2), (2, 3)])])


def test_gains_family_round_trip_and_bad_input(family: bytes) -> None:
    back = loads_gains_family(family)
    assert len(back) == 2 and all(d.eig_ok for d in back)
    assert dumps_gains_family(back).encode() == family
    for bad in (b"", b"[]", b'{"format": "swarmsight-gains-family", "version": 1}',
                b'{"format": "swarmsight-gains-family", "version": 1, "designs": [1, 2]}',
                family.replace(b'"version":1', b'"version":7', 1)):
        with pytest.raises(GainsFileError):
            loads_gains_family(bad)


# --------------------------------------------------------------------------- schedule


def _doc() -> dict:
    return yaml.safe_load((MISSIONS_DIR / "quad4_switch.yaml").read_text())


@pytest.mark.parametrize(("edit", "message"), [
    (lambda s: s.update(schedule=[[1, 0], [4, 1]]), "switching.schedule[0]: times must start"),
    (lambda s: s.update(schedule=[[0, 0], [4, 1], [4, 0]]), "schedule[2]: times must start"),
    (lambda s: s.update(schedule=[[0, 0], [4, 2]]), "switching.schedule[1]: graph must be in 0..1"),
    (lambda s: s.update(schedule=[[0, 0], ["4", 1]]), "must be a number"),
    (lambda s: s.update(schedule=[]), "needs at least one point"),
    (lambda s: s.update(graphs=[[[0, 1], [1, 2]]]), "needs at least 2 graphs"),
    (lambda s: s["graphs"][1].append([2, 9]), "switching.graphs[1][5]: agents must be in 0..3"),
    (lambda s: s["graphs"][0].append([1, 1]), "switching.graphs[0][5]: self-loop"),
    (lambda s: s.update(gains="both"), "switching.gains: must be one of"),
    (lambda s: s.update(period_s=4), "unknown field"),
])
def test_schedule_parsed_strictly(edit, message: str) -> None:  # type: ignore[no-untyped-def]
    doc = _doc()
    edit(doc["formation"]["switching"])
    with pytest.raises(MissionError, match=message.replace("[", r"\[").replace("]", r"\]")
                       .replace("(", r"\(").replace(")", r"\)")):
        parse_mission(doc)


def test_schedule_edges_must_be_links_that_may_exist() -> None:
    doc = _doc()
    doc["formation"]["graph"] = [[0, 1], [1, 2], [2, 3], [0, 3], [0, 2]]
    with pytest.raises(MissionError, match=r"graphs\[1\]\[4\]: edge \[1, 3\] is not in "
                                           r"formation.graph"):
        parse_mission(doc)


def test_graph_at_follows_the_schedule() -> None:
    assert [scheduled_graph(SW, t) for t in (-1.0, 0.0, 0.99, 1.0, 1.99, 2.0, 500.0)] == \
        [0, 0, 0, 1, 1, 0, 1]
    assert JOINT.digest() != SINGLE.digest()  # the gain cache tells them apart


# --------------------------------------------------------------------------- flying


def _team_run(gains: bytes, mission: object, t_end: float, seed: int) -> dict[str, object]:
    """Four pure :class:`AgentCore` s with :class:`SwitchingController` s on a kinematic
    plane; exact fixes of each agent's *current* neighbours at 2 Hz; NED metres."""
    from agent.core import AgentCore, CoreConfig
    from agent.types import AgentInputs, Mode, NeighbourFix, Telemetry

    sw = mission.formation.switching  # type: ignore[attr-defined]
    fl = mission.flight  # type: ignore[attr-defined]
    active = tuple(range(N))
    cores = [AgentCore(i, SHAPE, CoreConfig(flight=fl), controller_factory=lambda g, i=i:
                       SwitchingController(g, active, i, fl, sw)) for i in range(N)]
    for c in cores:
        assert c.set_gains(gains, 1) is None
    rng = np.random.default_rng(seed)
    p = np.column_stack([np.zeros(N), 8.0 + 4.0 * np.arange(N)]) + rng.normal(0, 0.3, (N, 2))
    th = rng.uniform(-math.pi, math.pi, N)
    v = np.zeros((N, 2))

    def tel(i: int, air: bool = True) -> Telemetry:
        return telemetry((v[i, 0], v[i, 1], 0.0), th[i], fl.altitude_m, air)

    take_off_and_start(cores, tel)
    t, dt, k = 0.1, 0.1, 0
    errs = []
    while t < t_end:
        u = np.zeros((N, 2))
        for i, c in enumerate(cores):
            fixes = []
            if k % 5 == i % 5:
                for j in c.controller.neighbours:
                    q = rot2(th[i]).T @ (p[j] - p[i])
                    fixes.append(NeighbourFix(j, (float(q[0]), float(q[1])), t, 0.9,
                                              float(wrap_pi(th[j] - th[i]))))
            sp = c.step(AgentInputs(t_s=t, telemetry=tel(i), fixes=tuple(fixes),
                                    alive=frozenset(active), ground_alive=True)).setpoint
            if sp.mode == Mode.VELOCITY:
                u[i] = rot2(th[i]) @ np.array([sp.forward_mps, sp.right_mps])
        v = u
        p = p + dt * u
        t += dt
        k += 1
        errs.append((t, formation_error(p[:, ::-1], SHAPE)))
    ctrl = cores[0].controller
    assert isinstance(ctrl, SwitchingController)
    return {"errs": np.array(errs), "switches": ctrl.switches}


def test_joint_gains_converge_through_the_switching_and_single_ones_do_not(
        family: bytes, union: bytes) -> None:
    """Same seeds, same schedule (a switch every 1 s): the joint design converges (error
    under 1 % after 40 s, through every switch), the union graph's gains with links left
    out keep a larger error that jumps at each switch."""
    for seed in (1, 2, 3):
        j = _team_run(family, JOINT, 80.0, seed)
        s = _team_run(union, SINGLE, 80.0, seed)
        ej, es = j["errs"], s["errs"]
        assert isinstance(ej, np.ndarray) and isinstance(es, np.ndarray)
        late = ej[:, 0] > 40
        assert j["switches"] >= 50
        assert np.max(ej[late, 1]) < 0.01, seed
        assert np.median(es[late, 1]) > 3 * max(np.median(ej[late, 1]), 1e-3), seed
