"""``swarmsight launch --arbitrary-frames / --seed / --clock-step`` and the report's view of
the vehicles' frames and clocks (``deploy.frames_report``)."""

from __future__ import annotations

import numpy as np
import pytest

from deploy.frames_report import clock_fields, heading_fields, to_sim_time
from deploy.launch import LaunchOptions, _options, _parser, effective_mission
from protocol.mission import MissionError
from sim_bridge.frames import VehicleFrames


def test_arbitrary_frames_come_from_the_seed_and_clock_steps_become_faults() -> None:
    a = effective_mission(LaunchOptions(mission="grid9", arbitrary_frames=True, seed=3))
    b = effective_mission(LaunchOptions(mission="grid9", arbitrary_frames=True, seed=3))
    c = effective_mission(LaunchOptions(mission="grid9", arbitrary_frames=True, seed=4))
    assert a.sim.frame_yaw == b.sim.frame_yaw != c.sim.frame_yaw
    for m in (a, c):
        assert len(m.sim.frame_yaw) == len(m.sim.spawn_yaw) == len(m.sim.clock_offset_s) == 9
        assert max(abs(x) for x in m.sim.clock_offset_s) <= 0.3
    plain = effective_mission(LaunchOptions(mission="grid9"))
    assert plain.sim.frame_yaw == 0.0 and plain.sim.clock_offset_s == 0.0
    args = _parser("t").parse_args(["--arbitrary-frames", "--seed", "7", "--clock-step",
                                    "1:40:0.5", "--clock-step", "2:10:-0.25"])
    opts = _options(args, "triangle3")
    assert opts.arbitrary_frames and opts.seed == 7
    m = effective_mission(opts)
    steps = [f for f in m.sim.faults if f["kind"] == "clock_step"]
    assert steps == [{"kind": "clock_step", "at_s": 40.0, "vehicle": 1, "step_s": 0.5},
                     {"kind": "clock_step", "at_s": 10.0, "vehicle": 2, "step_s": -0.25}]
    with pytest.raises(MissionError, match="ID:AT_S:STEP_S"):
        effective_mission(LaunchOptions(mission="triangle3", clock_steps=("1:40",)))


def _frames() -> VehicleFrames:
    fr = VehicleFrames(frame_yaw=np.zeros(3), spawn_yaw=np.zeros(3),
                       clock_offset_s=np.array([0.3, -0.2, 0.0]),
                       clock_drift=np.array([0.0, 0.0, 1e-4]))
    fr.step_clock(1, 50.0, 0.5)
    return fr


def test_agent_records_map_to_sim_time_and_offsets_are_scored() -> None:
    fr = _frames()
    recs = {0: [{"t": 10.3, "stamp_us": 10_300_000}], 1: [{"t": 60.3}], 2: [{"t": 100.01}]}
    out = to_sim_time(fr, recs)
    assert out[0][0]["t"] == pytest.approx(10.0) and out[0][0]["stamp_us"] == pytest.approx(1e7)
    assert out[1][0]["t"] == pytest.approx(60.0)  # -0.2 + 0.5 after the step at 50 s
    assert out[2][0]["t"] == pytest.approx(100.0, abs=1e-6)
    assert recs[0][0]["t"] == 10.3  # copies
    status = {0: [{"t": 20.0, "clock_ms": {"1": -498.0, "2": -300.0}},
                  {"t": 52.0, "clock_ms": {"1": 0.0}},  # just after the step: not scored
                  {"t": 70.0, "clock_ms": {"1": 3.0, "bad": 1, "9": 2}}]}
    f = clock_fields(fr, status, t_from_s=15.0)
    cs = f["clock_sync"]
    assert cs["samples"] == 3 and cs["error_max_ms"] == pytest.approx(3.0)
    last = {(e["i"], e["j"]): e for e in cs["links"]}
    assert last[(0, 1)]["true_ms"] == pytest.approx(0.0) and last[(0, 2)]["true_ms"] == \
        pytest.approx(-300.0 + 2.0)
    assert f["vehicle_frames"]["clock_offset_s"] == [0.3, -0.2, 0.0]
    assert clock_fields(None, status, None) == {}


def test_heading_spread_is_the_largest_pairwise_difference_across_the_wrap() -> None:
    t = np.array([0.0, 10.0, 20.0])
    yaw = np.radians([[170.0, -170.0, 150.0], [175.0, -178.0, 179.0], [179.0, 179.5, 179.0]])
    out = heading_fields(t, yaw, 10.0, 20.0)["heading_spread_deg"]
    assert out["start"] == pytest.approx(40.0)  # 150 vs -170: 40 deg, not 320
    assert out["altitude"] == pytest.approx(7.0)
    assert out["landing"] == pytest.approx(0.5)
    assert heading_fields(t, yaw, None, None)["heading_spread_deg"]["landing"] is None
    assert heading_fields(t, yaw[:, :1], 10.0, 20.0) == {}
