"""Report metrics on a synthetic truth record with known answers."""

from __future__ import annotations

import math

import numpy as np

from deploy.report import (
    Truth,
    compute_report,
    error_series,
    slot_series,
    true_relative_level,
)
from protocol.formation import formation_error
from protocol.mission import load_mission


def _flight() -> Truth:
    m = load_mission("triangle3")
    shape = np.asarray(m.formation.shape)
    t = np.arange(0.0, 100.0, 0.1)
    start = np.array([[0.0, 0.0], [4.0, 0.0], [8.0, 0.0]])
    c, s = math.cos(0.7), math.sin(0.7)
    goal = (shape - shape.mean(0)) @ np.array([[c, s], [-s, c]]) * 1.2 + [4.0, 3.0]
    pos = np.zeros((len(t), 3, 3))
    agl = np.zeros((len(t), 3))
    for k, tk in enumerate(t):
        f = np.clip((tk - 20.0) / 20.0, 0, 1)  # formation from 20 s to 40 s
        pos[k, :, :2] = (1 - f) * start + f * goal
        agl[k] = np.clip(tk - 0.0, 0, 20) if tk < 80 else max(0.0, 20 - (tk - 80) * 2)
    pos[:, :, 2] = agl
    yaw = np.tile([0.1, -1.0, 2.0], (len(t), 1))
    return Truth(t, pos, yaw, agl, ({"event": "vehicle_collision", "t": 1.0},), 0.97)


def _level_by_axes(p_i: np.ndarray, yaw_ned: float, p_j: np.ndarray) -> np.ndarray:
    """Independent oracle for the level-frame offset: project the ENU offset on the body's
    forward and right axes, written as ENU vectors (yaw is measured from north to east)."""
    forward = np.array([math.sin(yaw_ned), math.cos(yaw_ned)])  # (east, north)
    right = np.array([math.cos(yaw_ned), -math.sin(yaw_ned)])
    d = (np.asarray(p_j, float) - np.asarray(p_i, float))[:2]
    return np.array([d @ forward, d @ right])


def test_true_relative_level_known_answers() -> None:
    o = np.zeros(3)
    north5, east3 = np.array([0.0, 5.0, 0.0]), np.array([3.0, 0.0, 0.0])
    assert np.allclose(true_relative_level(o, 0.0, north5), [5.0, 0.0])  # ahead
    assert np.allclose(true_relative_level(o, 0.0, east3), [0.0, 3.0])  # to the right
    assert np.allclose(true_relative_level(o, math.pi / 2, east3), [3.0, 0.0])  # facing east
    assert np.allclose(true_relative_level(o, math.pi / 2, north5), [0.0, -5.0])  # left
    assert np.allclose(true_relative_level(o, math.pi, north5), [-5.0, 0.0])  # behind
    rng = np.random.default_rng(5)
    for _ in range(50):
        a, b, yaw = rng.normal(size=3) * 20, rng.normal(size=3) * 20, rng.uniform(-4, 4)
        assert np.allclose(true_relative_level(a, yaw, b), _level_by_axes(a, yaw, b))


def test_report_metrics_known_answers() -> None:
    m = load_mission("triangle3")
    truth = _flight()
    # two exact estimates and one 10% off (made with the independent oracle)
    k = 300  # t = 30 s
    q01 = _level_by_axes(truth.pos_enu[k, 0], truth.yaw_ned[k, 0], truth.pos_enu[k, 1])
    q02 = _level_by_axes(truth.pos_enu[k, 0], truth.yaw_ned[k, 0], truth.pos_enu[k, 2])
    fixes = {0: [{"j": 1, "stamp_us": 30_000_000, "x": q01[0], "y": q01[1]},
                 {"j": 2, "stamp_us": 30_000_000, "x": q02[0], "y": q02[1]},
                 {"j": 2, "stamp_us": 30_000_000, "x": 1.1 * q02[0], "y": 1.1 * q02[1]}]}
    bw = {"links": {"uav0->uav1": {"total": {"peak_wire_bytes_1s": 2500}},
                    "uav1->uav0": {"total": {"peak_wire_bytes_1s": 4100}}}}
    rep, series = compute_report(m, truth, [{"kind": "result", "success": True,
                                             "result": "converged"}], fixes, bw)
    assert rep["converged"] is True
    assert rep["altitude_reached_s"] == 19.0  # within 1 m of 20 m
    # the error falls below 5% shortly before 40 s; from altitude that is ~20 s
    assert 15.0 < rep["convergence_time_s"] < 21.0
    assert rep["final_formation_error"] < 1e-6
    assert rep["landing_started_s"] == 81.1
    assert rep["collisions"] == 1
    assert rep["max_link_wire_kbps"] == 4.1
    assert rep["real_time_factor"] == 0.97
    assert rep["estimates"] == 3 and rep["estimate_error_med"] == 0.0
    assert abs(rep["estimate_error_p90"] - 0.08) < 1e-3
    assert len(series["err"]) == len(truth.t_s)


def test_formation_error_similarity_invariant_and_mirror_sensitive() -> None:
    shape = np.array([[0.0, 0.0], [6.0, 0.0], [2.0, 5.0]])
    rng = np.random.default_rng(0)
    th = rng.uniform(-3, 3)
    R = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
    assert formation_error(3.0 * shape @ R.T + 7.0, shape) < 1e-12
    mirrored = shape * [1.0, -1.0]
    assert formation_error(mirrored, shape) > 0.3


def test_truth_error_follows_the_agents_slot_swaps() -> None:
    shape = np.array([[0.0, 0.0], [6.0, 0.0], [3.0, 5.0], [3.0, 2.0]])
    t = np.array([0.0, 1.0, 2.0, 3.0])
    # vehicles 0 and 1 exchange places at t = 1.5, and report the swapped slots from t = 2
    pos = np.array([np.c_[shape, np.zeros(4)]] * 4)
    pos[2:, [0, 1]] = pos[2:, [1, 0]]
    status = {0: [{"t": 0.0, "slot": 0}, {"t": 2.0, "slot": 1}],
              1: [{"t": 0.0, "slot": 1}, {"t": 2.0, "slot": 0}],
              2: [{"t": 0.0, "slot": 2}], 3: [{"t": 0.5, "slot": -1}]}
    slots = slot_series(t, status, 4)
    assert slots is not None and slots[3].tolist() == [1, 0, 2, 3]
    err = error_series(pos, shape, range(4), slots)
    assert np.all(err < 1e-9)
    assert slot_series(t, {0: [{"t": 0.0, "slot": 0}]}, 4) is None


def test_report_marks_dead_processes_and_counts_refusals(tmp_path) -> None:
    """Per-process figures of a run folder: a process that died is marked; refused
    connections (with the reason) and refused messages come from the zenoh lines of its
    log, rejected decodes and refused commands from its record."""
    import json as _json

    from deploy.report import _security_fields, process_summary
    from protocol.mission import load_mission

    m = load_mission("triangle3")
    logs = tmp_path / "logs"
    logs.mkdir()
    warn = ("2026-12-17T19:43:09Z  WARN acc-0 ThreadId(05) zenoh_link_tls::unicast: invalid "
            "peer certificate: UnknownIssuer. Hint: increase the system open file limit.\n")
    drop = "2026-12-17T19:43:17Z TRACE rx-1 ThreadId(13) zenoh::net::routing::interceptor: " \
           "Msg intercepted!\n"
    (logs / "agent0.log").write_text("[agent0 0.0s] hello\n" + warn * 2 + drop * 3)
    (logs / "agent1.log").write_text("")
    (logs / "ground.log").write_text(drop)
    (tmp_path / "agent0.jsonl").write_text(_json.dumps(
        {"kind": "status", "rejects": {"status/schema": 4, "cmd/stale": 1}}) + "\n")
    (tmp_path / "processes.json").write_text(_json.dumps(
        {"agent0": {"exit": 0, "died": False}, "agent1": {"exit": -9, "died": True},
         "ground": {"exit": 0, "died": False}}))
    (tmp_path / "launch.json").write_text(_json.dumps({"security": "mtls"}))
    procs = process_summary(tmp_path, m)
    a0 = procs["agent0"]
    assert a0["refused_connections"] == 2 and a0["refused_messages"] == 3
    assert a0["refused_connection_reasons"] == {"invalid peer certificate: UnknownIssuer": 2}
    assert a0["rejected_decodes"] == 4 and a0["refused_commands"] == 1
    sec = _security_fields(tmp_path, m, {"foreign": {"messages": 12, "wire_bytes_per_s": 1500}})
    assert sec["security"] == "mtls" and sec["died"] == ["agent1"]
    assert sec["refused_messages_total"] == 4 and sec["refused_connections_total"] == 2
    assert sec["foreign_messages"] == 12 and sec["foreign_wire_kbps"] == 1.5
