"""Fixtures of the deploy tests.

``synthetic_run``: a small synthetic run folder written by the real record writers (the
simulator's truth recorder and snapshot sink, the agents' and the ground's record formats,
the profiler's report), for the recording and replay tests. Known counts:
:class:`SyntheticRun`."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import yaml

from deploy.bandwidth import LinkProfiler, mission_subscribers
from protocol.camera import Frame
from protocol.keys import FleetKeys
from protocol.messages import AgentReport
from protocol.mission import Mission, load_mission
from sim_bridge.snapshots import SnapshotSink
from sim_bridge.truth import TruthRecorder

WALL0 = 1_800_000_000.0  # wall clock of simulated t = 0 (s)


@dataclass(frozen=True)
class SyntheticRun:
    """What :func:`make_run_folder` wrote."""

    path: Path
    mission: Mission
    duration_s: float
    truth_rate_hz: float
    states: int  # truth state lines
    est: dict[int, int]  # fused estimate records per agent
    status: dict[int, int]  # status records per agent
    snapshots: dict[int, int]  # JPEG snapshots per vehicle
    events: int  # event records (ground + agents) + truth events
    commands: int


def make_run_folder(out: Path, duration_s: float = 30.0) -> SyntheticRun:
    """Three vehicles climb to 20 m in 10 s and form the triangle by 20 s (ENU metres)."""
    m = load_mission("triangle3")
    out.mkdir(parents=True, exist_ok=True)
    (out / "mission.yaml").write_text(yaml.safe_dump(m.to_dict(), sort_keys=False))
    (out / "launch.json").write_text(json.dumps({"mission": m.name, "speed_factor": 1.0,
                                                 "drop_features": 0.0}))
    (out / "sim_summary.json").write_text(json.dumps({"achieved_rtf": 0.98}))
    rate = m.sim.truth_rate_hz
    shape = np.asarray(m.formation.shape, float)
    start = np.array([[8.0, 8.0], [12.0, 8.0], [16.0, 8.0]])
    goal = shape - shape.mean(0) + [12.0, 10.0]
    rec = TruthRecorder(out / "truth.jsonl", {"mission": m.name, "n": 3})
    ts = np.arange(0.0, duration_s + 1e-9, 1.0 / rate)

    def pos_at(t: float) -> np.ndarray:
        f = float(np.clip((t - 10.0) / 10.0, 0, 1))
        p = np.zeros((3, 3))
        p[:, :2] = (1 - f) * start + f * goal
        p[:, 2] = min(20.0, 2.0 * t)
        return p

    for t in ts:
        p = pos_at(t)
        att = np.tile([0.0, 0.0, 0.3], (3, 1))
        rec.state(t, p, np.zeros((3, 3)), att, p[:, 2], [True] * 3, [True] * 3, ["OFFBOARD"] * 3)
    rec.event(5.0, "arming", vehicle=0)
    rec.close()
    snaps = SnapshotSink(out)
    for t in np.arange(0.0, duration_s, 0.5):  # 2 Hz cameras, one snapshot every 2 s
        for i in range(3):
            img = (np.random.default_rng(int(t * 10) + i).random((60, 80)) * 255).astype(np.uint8)
            snaps(Frame(vehicle_id=i, camera_id=0, stamp_us=int(round(t * 1e6)), image=img,
                        K=np.eye(3), roll_rad=0.0, pitch_rad=0.0, yaw_rad=0.3,
                        mount_pitch_deg=90.0))
    est = {i: 0 for i in range(3)}
    status = {i: 0 for i in range(3)}
    events = 1
    for i in range(3):
        with open(out / f"agent{i}.jsonl", "w") as fh:
            def put(t: float, kind: str, fh=fh, **data: object) -> None:
                fh.write(json.dumps({"t": round(t, 3), "wall": WALL0 + t, "kind": kind,
                                     **data}) + "\n")

            put(0.1, "event", text="autopilot connected")
            events += 1
            for t in np.arange(0.5, duration_s, 0.5):
                p = pos_at(t)
                put(t, "status", phase="formation" if t > 10 else "takeoff", failsafes=[],
                    err=None if t < 10 else 0.02, alt=float(p[i, 2]), vision={}, outliers=0,
                    slot=i, rejects={}, sp=["velocity", 0.1, 0.0, 0.0])
                status[i] += 1
                for j in range(3):
                    if j == i or t < 10:
                        continue
                    d = p[j, :2] - p[i, :2]
                    c, s = math.cos(0.3), math.sin(0.3)
                    x, y = c * d[1] + s * d[0], -s * d[1] + c * d[0]
                    stamp = int(round((t - 0.1) * 1e6))
                    put(t, "fix", j=j, stamp_us=stamp, nb_stamp_us=stamp, x=round(x + 0.05, 3),
                        y=round(y, 3), q=0.8)
                    put(t, "est", j=j, stamp_us=stamp, x=round(x, 3), y=round(y, 3))
                    est[i] += 1
            if i == 2:
                fh.write('{"t": 29.9, "wall": 18000')  # a line cut by a kill -9
    prof = LinkProfiler(FleetKeys.for_fleet(m.fleet), mission_subscribers(m))
    keys = FleetKeys.for_fleet(m.fleet)
    commands = 0
    with open(out / "ground.jsonl", "w") as fh:
        def gput(t: float, kind: str, **data: object) -> None:
            fh.write(json.dumps({"t": round(t + 2.0, 3), "wall": round(WALL0 + t, 3),
                                 "kind": kind, **data}) + "\n")

        for t, text in ((0.2, "gains v1 ready for [0, 1, 2]"),
                        (1.0, "mission wait_agents -> takeoff (all agents ready)"),
                        (10.0, "mission takeoff -> formation (all at altitude)"),
                        (22.0, "mission formation -> hold (converged)"),
                        (27.0, "mission hold -> landing (hold done)")):
            gput(t, "event", text=text)
            events += 1
        for seq, (t, name) in enumerate(((1.0, "takeoff"), (10.0, "start"), (27.0, "land")), 1):
            gput(t, "command", seq=seq, name=name)
            commands += 1
        for t in np.arange(0.5, duration_s, 0.5):
            for i in range(3):
                p = pos_at(t)
                rep = AgentReport(i, int(t * 2), int((WALL0 + t) * 1e6), "formation", (),
                                  float(p[i, 2]), 1, 0.02, 0.0, False, "none", 0.5,
                                  ((int((i + 1) % 3), 300, 800, 500, 100, 0),), 2400.0, 4800.0)
                gput(t, "report", **rep.to_record())
                prof.observe(t, keys.status(i), 120)
            if t > 10:
                gput(t, "team", err=0.02)
        gput(duration_s, "result", success=True, converged=True, result="converged",
             converged_at=24.0, altitude_at=12.0, rejects={})
    (out / "bandwidth.json").write_text(json.dumps(prof.report(), indent=2))
    n_snap = {i: len(list((out / "snapshots" / f"uav{i}").glob("*.jpg"))) for i in range(3)}
    return SyntheticRun(out, m, duration_s, rate, len(ts), est, status, n_snap, events,
                        commands)


@pytest.fixture()
def synthetic_run(tmp_path: Path) -> SyntheticRun:
    """A 30 s synthetic run folder (:func:`make_run_folder`) in ``tmp_path/run``."""
    return make_run_folder(tmp_path / "run")
