"""3-D formations, pure core: the 3-D gain identities, the vertical offsets from altitudes
and camera, the 3-D collision avoidance, and a team of six agent cores flying the
triangular antiprism of ``deploy/missions/prism6.yaml`` from a level line start over terrain.

World here: ENU metres (x east, y north, z up) with a terrain ``ground(x, y)``; each agent
has its own unknown heading and measures only its neighbours' horizontal positions in its
level frame, its own altitude above the ground beneath it, the neighbours' reported
altitudes and the camera's vertical offset of each neighbour.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from agent.control.vertical import VerticalOffsets, avoid_3d, brake_3d
from agent.controller import GainsController
from ground.gains import design_gains, similarity_basis
from protocol.formation import formation_error_3d
from protocol.gains_file import dumps_gains, loads_gains
from protocol.geometry import rot2, wrap_pi
from protocol.mission import load_mission
from tests.agent.team import take_off_and_start, telemetry

MISSION = load_mission("prism6")
SHAPE = np.array(MISSION.formation.shape, float)
N = len(SHAPE)


@pytest.fixture(scope="module")
def design():  # type: ignore[no-untyped-def]
    d = design_gains(SHAPE, MISSION.formation.adjacency(), dim=3)
    assert d.eig_ok
    return d


# --------------------------------------------------------------------------- gain identities


def test_3d_gain_blocks_kernel_and_spectrum(design) -> None:  # type: ignore[no-untyped-def]
    """The 3-D design's identities: every block is ``[[a, -b, 0], [b, a, 0], [0, 0, c]]``
    (commutes with rotations about up), ``A`` is symmetric, annihilates translations in
    x, y, z, the shape, the shape turned about up and the vertical scale direction, and is
    negative definite on the rest; the gains file round-trips exactly."""
    A = design.A
    assert A.shape == (3 * N, 3 * N)
    assert np.allclose(A, A.T, atol=1e-9)
    for i in range(N):
        for j in range(N):
            B = A[3 * i:3 * i + 3, 3 * j:3 * j + 3]
            assert B[0, 0] == pytest.approx(B[1, 1], abs=1e-9)
            assert B[0, 1] == pytest.approx(-B[1, 0], abs=1e-9)
            assert np.allclose([B[0, 2], B[1, 2], B[2, 0], B[2, 1]], 0, atol=1e-12)
            if i != j and not MISSION.formation.adjacency()[i, j]:
                assert np.allclose(B, 0)
            R = np.eye(3)
            R[:2, :2] = rot2(0.7)
            assert np.allclose(B @ R, R @ B, atol=1e-9)
    Nb = similarity_basis(SHAPE, 3)
    assert Nb.shape[1] == 6  # 1x, 1y, 1z, shape_xy, shape_xy turned, shape_z
    assert np.linalg.norm(A @ Nb) <= 1e-6 * np.linalg.norm(A)
    ev = np.linalg.eigvalsh(0.5 * (A + A.T))
    assert np.sum(np.abs(ev) < 1e-6) == 6
    assert ev[-7] < -1e-3  # every eigenvalue off the kernel negative
    assert 0 < design.lambda_star <= 1.0
    back = loads_gains(dumps_gains(design).encode())
    assert np.array_equal(back.A, design.A)


def test_3d_design_needs_vertical_constraints() -> None:
    """A 3-D shape whose graph gives some agent a single neighbour is refused."""
    adj = np.zeros((N, N), bool)
    for i, j in [(0, 1), (1, 2), (0, 2), (3, 4), (4, 5), (3, 5), (0, 3)]:
        adj[i, j] = adj[j, i] = True
    with pytest.raises(ValueError, match="infeasible"):
        design_gains(SHAPE, adj, dim=3)


def test_formation_error_3d_invariances() -> None:
    """Zero for the shape turned about up, scaled and moved; not zero for a tilt or a
    vertical stretch alone (agents share up; one scale for all axes)."""
    R = np.eye(3)
    R[:2, :2] = rot2(1.1)
    p = 1.7 * SHAPE @ R.T + np.array([5.0, -3.0, 20.0])
    assert formation_error_3d(p, SHAPE) == pytest.approx(0.0, abs=1e-12)
    tilt = np.array([[1, 0, 0], [0, math.cos(0.3), -math.sin(0.3)],
                     [0, math.sin(0.3), math.cos(0.3)]])
    assert formation_error_3d(SHAPE @ tilt.T, SHAPE) > 0.05
    stretched = SHAPE * np.array([1.0, 1.0, 2.0])
    assert formation_error_3d(stretched, SHAPE) > 0.05
    assert math.isnan(formation_error_3d(np.full((N, 3), np.nan), SHAPE))


# --------------------------------------------------------------------------- vertical offsets


def test_vertical_offsets_correct_the_terrain_with_the_camera() -> None:
    """Altitudes alone are off by the ground's height difference; the camera's vertical
    offset gives it, filtered, gated against one outlier, and used with newer altitudes."""
    vo = VerticalOffsets()
    vo.on_altitude(1, 22.0, 10.0)
    assert vo.offsets(10.5, 20.0, (1,)) == {1: pytest.approx(2.0)}  # flat guess
    # the ground under 1 is 0.8 m higher: true offset 2.8 m
    for k in range(10):
        assert vo.on_vision(1, 2.8 + 0.02 * (-1) ** k, 2.0, 10.0 + 0.5 * k)
    assert vo.ground_offset_m(1) == pytest.approx(0.8, abs=0.05)
    assert not vo.on_vision(1, 9.0, 2.0, 15.5)  # one outlier: dropped
    vo.on_altitude(1, 23.0, 16.0)
    assert vo.offsets(16.2, 20.5, (1,))[1] == pytest.approx(23.0 - 20.5 + 0.8, abs=0.05)
    assert vo.offsets(30.0, 20.5, (1,)) == {}  # stale altitude
    assert vo.offsets(16.2, float("nan"), (1,)) == {}
    assert not vo.on_vision(1, float("nan"), 2.0, 17.0)
    vo.on_altitude(1, float("inf"), 17.0)  # ignored
    assert vo.offsets(16.5, 20.5, (1,))[1] == pytest.approx(3.3, abs=0.05)


# --------------------------------------------------------------------------- 3-D avoidance


def test_avoid_3d_turns_over_an_agent_ahead_and_keeps_the_90_degree_bound() -> None:
    """An agent straight ahead at the same altitude blocks the command: it turns by
    the cone's half-angle (less than 90 degrees, positive progress along the command),
    and never moves into the keep-out ball."""
    u = np.array([1.0, 0.0, 0.0])
    res = avoid_3d(u, np.array([[1.0, 0.0, 0.0]]), 1.5, brake_horizon_s=None)
    assert res.active and not res.stopped
    assert 0 < res.angle_rad < math.pi / 2
    assert float(res.u @ u) > 0
    assert np.linalg.norm(res.u) == pytest.approx(1.0)
    e = np.array([1.0, 0.0, 0.0])
    assert float(res.u @ e) / np.linalg.norm(res.u) <= math.cos(math.asin(0.75)) + 1e-6
    # surrounded on every side within the cone limit: stop
    ring = np.array([[math.cos(a), math.sin(a), z] for a in np.linspace(0, 2 * math.pi, 12,
                                                                          endpoint=False)
                     for z in (-0.6, 0.0, 0.6)])
    ring = np.vstack([ring, [[0, 0, 0.6], [0, 0, -0.6]]])
    assert avoid_3d(u, ring, 1.5).stopped
    # far agents and agents outside the radius change nothing
    far = avoid_3d(u, np.array([[5.0, 0.0, 0.0], [0.0, 0.0, 3.0]]), 1.5)
    assert not far.active and np.allclose(far.u, u)


def test_avoid_3d_vertical_approach_is_braked() -> None:
    """Climbing at an agent right above: the cone turns the climb sideways or the brake
    stops it before the keep-out ball; inside the ball the command opens the gap."""
    u = np.array([0.0, 0.0, 1.0])
    res = avoid_3d(u, np.array([[0.0, 0.0, 1.2]]), 1.5)
    assert res.stopped or float(res.u @ np.array([0.0, 0.0, 1.0])) <= (1.2 - 0.75) / 4 + 1e-9
    inside = brake_3d(np.array([0.0, 0.0, 0.5]), np.array([[0.0, 0.0, 0.5]]), 0.75, 4.0)
    assert inside[2] < 0
    with pytest.raises(ValueError):
        avoid_3d(np.array([1.0, 0.0]), np.zeros((0, 3)), 1.5)
    with pytest.raises(ValueError):
        avoid_3d(u, np.zeros((1, 2)), 1.5)


# --------------------------------------------------------------------------- the 3-D path


def _ground(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """A terrain of a few metres relief (ENU metres)."""
    return 1.5 * np.sin(0.11 * x + 0.3) + 1.0 * np.cos(0.07 * y - 0.5)


def _team_run(design, t_end: float, terrain: bool = True, camera_dz: bool = True,  # type: ignore[no-untyped-def]
              seed: int = 1) -> dict[str, np.ndarray]:
    """Six pure :class:`AgentCore` s on a kinematic 3-D world, each with its own heading;
    exact horizontal fixes at 2 Hz with relative yaws, the camera's vertical offset and the
    altitude difference at the capture, neighbours' altitudes every 0.5 s. Start: level on
    a line at the mission altitude above the terrain."""
    from agent.core import AgentCore, CoreConfig
    from agent.types import AgentInputs, Mode, NeighbourFix, Telemetry

    gains = dumps_gains(design).encode()
    fl = MISSION.flight
    active = tuple(range(N))
    cores = [AgentCore(i, SHAPE, CoreConfig(flight=fl),
                       controller_factory=lambda g, i=i: GainsController(g, active, i, fl))
             for i in range(N)]
    for c in cores:
        assert c.set_gains(gains, 1) is None
    rng = np.random.default_rng(seed)
    gz = _ground if terrain else (lambda x, y: 0.0 * x)
    p = np.column_stack([8.0 + 4.0 * np.arange(N), np.full(N, 8.0), np.zeros(N)])
    p[:, 2] = gz(p[:, 0], p[:, 1]) + fl.altitude_m
    th = rng.uniform(-math.pi, math.pi, N)  # NED yaw
    v = np.zeros((N, 3))

    def agl(i: int) -> float:
        return float(p[i, 2] - gz(p[i, 0], p[i, 1]))

    def tel(i: int, air: bool = True) -> Telemetry:
        return telemetry((v[i, 1], v[i, 0], -v[i, 2]), th[i], agl(i), air)

    take_off_and_start(cores, tel)
    t, dt, k = 0.1, 0.1, 0
    errs, mins = [], []
    while t < t_end:
        u = np.zeros((N, 3))
        w = np.zeros(N)
        for i, c in enumerate(cores):
            fixes, alts = [], []
            for j in c.controller.neighbours:
                if k % 5 == (i % 5):
                    d_ned = np.array([p[j, 1] - p[i, 1], p[j, 0] - p[i, 0]])
                    q = rot2(th[i]).T @ d_ned
                    up = float(p[j, 2] - p[i, 2]) if camera_dz else float("nan")
                    fixes.append(NeighbourFix(j, (float(q[0]), float(q[1])), t, 0.9,
                                              float(wrap_pi(th[j] - th[i])), up_m=up,
                                              alt_diff_m=agl(j) - agl(i)))
                if k % 5 == 0:
                    alts.append((j, agl(j), t))
            out = c.step(AgentInputs(t_s=t, telemetry=tel(i), fixes=tuple(fixes),
                                     alive=frozenset(active), ground_alive=True,
                                     neighbour_altitudes=tuple(alts)))
            sp = out.setpoint
            if sp.mode == Mode.VELOCITY:
                vn = rot2(th[i]) @ np.array([sp.forward_mps, sp.right_mps])
                u[i] = (vn[1], vn[0], -sp.down_mps)
                w[i] = math.radians(sp.yawspeed_dps)
        v = u
        p = p + dt * u
        th = th + dt * w
        t += dt
        k += 1
        errs.append((t, formation_error_3d(p, SHAPE)))
        d = np.linalg.norm(p[:, None] - p[None], axis=2)
        mins.append(float(np.min(d[np.triu_indices(N, 1)])))
    return {"errs": np.array(errs), "min_sep": np.array(mins), "p": p,
            "local": np.array([c.snapshot().local_error for c in cores])}


def test_core_team_forms_the_antiprism_over_terrain(design) -> None:  # type: ignore[no-untyped-def]
    """The agent core's 3-D path: from a level line the team separates into the two
    layers and forms the antiprism, 3-D formation error under 2 %, no two agents closer than
    the keep-out distance, every agent's own 3-D figure agreeing; the layers end up at
    the designed gap (one scale for all axes, from the fixed-scale term)."""
    r = _team_run(design, 120.0)
    errs = r["errs"]
    assert errs[-1, 1] < 0.02, errs[-50:, 1]
    assert np.min(r["min_sep"]) > 0.75
    assert np.all(r["local"] < 0.03)
    z = r["p"][:, 2]
    gap = float(np.mean(z[3:]) - np.mean(z[:3]))
    want = float(np.mean(SHAPE[3:, 2]) - np.mean(SHAPE[:3, 2]))
    assert gap == pytest.approx(want, rel=0.1)
    # seen from above no vehicle is near another (the layers can land straight down)
    d = np.linalg.norm(r["p"][:, None, :2] - r["p"][None, :, :2], axis=2)
    assert np.min(d[np.triu_indices(N, 1)]) > 3.0


def test_camera_offsets_beat_altitudes_alone_over_terrain(design) -> None:  # type: ignore[no-untyped-def]
    """Without the camera's vertical offsets the altitude differences carry the terrain
    into the formation: its error stays larger than with them."""
    with_cam = _team_run(design, 90.0)["errs"][-1, 1]
    alts_only = _team_run(design, 90.0, camera_dz=False)["errs"][-1, 1]
    assert with_cam < 0.02
    assert alts_only > 2 * with_cam
