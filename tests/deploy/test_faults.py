"""The launcher's fault injection (``deploy.faults``): the ``--fault`` grammar, the record
followers, the simulator's control file, and a real process group stopped, resumed and
killed by the injector (no Zenoh, no simulator)."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

from deploy.faults import (
    LEASE_MS,
    FaultInjector,
    FaultSpec,
    agent_phase,
    parse_fault,
    sim_time_s,
    tail_records,
)
from deploy.launch import LaunchOptions, _options, _parser, effective_mission, plan
from protocol.mission import load_mission


def test_parse_every_kind_and_defaults() -> None:
    assert parse_fault("agent_hang:1@10+5") == FaultSpec("agent_hang", 1, 10.0, 5.0)
    assert parse_fault("agent_kill@3") == FaultSpec("agent_kill", 0, 3.0, None)
    assert parse_fault("ground_restart@4") == FaultSpec("ground_restart", None, 4.0, 2.0)
    assert parse_fault("sim_stall@4.5") == FaultSpec("sim_stall", None, 4.5, 5.0)
    assert parse_fault("mavlink_cut:2@1+3").text() == "mavlink_cut:2@1+3"
    for text, msg in (("agent_sleep:1@3", "unknown kind"), ("ground_kill:1@3", "no target"),
                      ("agent_kill:1", "expected KIND"), ("agent_kill:1@3+0", "FOR_S"),
                      ("agent_kill:x@3", "expected KIND")):
        with pytest.raises(ValueError, match=msg):
            parse_fault(text)
    with pytest.raises(ValueError, match="0..2"):
        parse_fault("camera_freeze:3@1", n_vehicles=3)


def test_cli_flag_and_lease_in_every_child(tmp_path: Path) -> None:
    ap = _parser("swarmsight launch")
    ap.add_argument("mission")
    args = ap.parse_args(["triangle3", "--fault", "agent_hang:1@10+5", "--fault",
                          "profiler_kill@2"])
    opts = _options(args, args.mission)
    assert [f.text() for f in opts.faults] == ["agent_hang:1@10+5", "profiler_kill@2"]
    m = effective_mission(opts)
    for c in plan(m, opts, tmp_path / "m.yaml", tmp_path):
        i = c.argv.index("--cfg")
        assert c.argv[i + 1] == f"transport/link/tx/lease:{LEASE_MS}"
    # a lossy radio: a longer lease for every child (--lease-ms)
    long = _options(ap.parse_args(["triangle3", "--lease-ms", "10000"]), "triangle3")
    for c in plan(effective_mission(long), long, tmp_path / "m.yaml", tmp_path):
        # (what it raises with it, each process's build_config does: test_zenoh_configs)
        assert c.argv[c.argv.index("--cfg") + 1] == "transport/link/tx/lease:10000"
    # a lossy radio drops sessions: the ground lets a lost vehicle that is back rejoin
    lossy = _options(ap.parse_args(["triangle3", "--netns", "--link-loss", "0.3"]), "triangle3")
    ground = next(c for c in plan(effective_mission(lossy), lossy, tmp_path / "m.yaml", tmp_path)
                  if c.name == "ground")
    assert ground.argv[ground.argv.index("--rejoin") + 1] == "30.0"
    assert "--rejoin" not in next(c for c in plan(effective_mission(long), long,
                                                  tmp_path / "m.yaml", tmp_path)
                                  if c.name == "ground").argv
    r = subprocess.run([sys.executable, "-m", "deploy.cli", "launch", "triangle3",
                        "--fault", "agent_nap:1@3"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "unknown kind" in r.stderr


def test_record_followers_read_whole_lines_of_growing_files(tmp_path: Path) -> None:
    truth = tmp_path / "truth.jsonl"
    assert sim_time_s(tmp_path) is None and tail_records(truth) == []
    with open(truth, "w") as fh:
        fh.write(json.dumps({"type": "meta"}) + "\n")
        for k in range(2000):
            fh.write(json.dumps({"type": "state", "t": k * 0.1, "pad": "x" * 40}) + "\n")
        fh.write('{"type": "state", "t": 999')  # a line being written
    assert sim_time_s(tmp_path) == pytest.approx(199.9)
    (tmp_path / "agent1.jsonl").write_text(
        json.dumps({"kind": "status", "phase": "formation"}) + "\n"
        + json.dumps({"kind": "event", "text": "x"}) + "\n")
    assert agent_phase(tmp_path, 1) == "formation" and agent_phase(tmp_path, 2) is None


@dataclass
class _Child:
    name: str
    role: str
    vehicle_id: int | None = None
    proc: Any = None
    log_path: Path | None = None
    expected_exit: bool = False
    died: bool = False
    argv: list[str] = field(default_factory=list)


@dataclass
class _Launcher:
    out: Path
    children: list[Any]
    said: list[str] = field(default_factory=list)

    def say(self, text: str) -> None:
        self.said.append(text)

    def signal_child(self, child: Any, sig: int) -> None:
        import os
        if child.proc is not None and child.proc.poll() is None:
            os.killpg(child.proc.pid, sig)

    def start(self, child: Any) -> None:
        child.proc = subprocess.Popen(child.argv, start_new_session=True)


def _state(pid: int) -> str:
    return Path(f"/proc/{pid}/stat").read_text().split(")")[1].split()[0]


def _write_clock(out: Path, t: float) -> None:
    with open(out / "truth.jsonl", "a") as fh:
        fh.write(json.dumps({"type": "state", "t": t}) + "\n")


def test_injector_stops_resumes_kills_and_restarts_real_processes(tmp_path: Path) -> None:
    sleeper = [sys.executable, "-c", "import time; time.sleep(60)"]
    kids = [_Child("agent1", "agent", 1, argv=sleeper), _Child("ground", "ground", argv=sleeper),
            _Child("profiler", "profiler", argv=sleeper)]
    la = _Launcher(tmp_path, kids)
    for c in kids:
        la.start(c)
    inj = FaultInjector([parse_fault("agent_hang:1@1+0.5"), parse_fault("ground_restart@2+0.2"),
                         parse_fault("profiler_kill@3"), parse_fault("camera_freeze:2@3+4")],
                        tmp_path, speed=1.0)
    try:
        _write_clock(tmp_path, 10.0)
        assert inj.tick(la) is None and inj.formation_sim_s is None  # formation not started
        (tmp_path / "ground.jsonl").write_text(
            '{"kind": "event", "text": "mission takeoff -> formation (all at altitude)"}\n')
        inj.tick(la)
        assert inj.formation_sim_s == 10.0
        _write_clock(tmp_path, 11.0)
        inj.tick(la)
        deadline = time.monotonic() + 5
        while _state(kids[0].proc.pid) != "T" and time.monotonic() < deadline:
            time.sleep(0.01)
        assert _state(kids[0].proc.pid) == "T"  # SIGSTOPped
        old_ground = kids[1].proc
        _write_clock(tmp_path, 12.5)
        time.sleep(0.6)
        inj.tick(la)  # SIGCONT the agent, kill the ground
        assert _state(kids[0].proc.pid) in ("S", "R")
        assert old_ground.wait(timeout=5) == -signal.SIGKILL and kids[1].expected_exit
        time.sleep(0.3)
        inj.tick(la)  # the ground again, same argv
        assert kids[1].proc is not old_ground and kids[1].proc.poll() is None
        assert not kids[1].expected_exit
        assert kids[2].proc.poll() is None
        _write_clock(tmp_path, 13.5)
        inj.tick(la)
        assert kids[2].proc.wait(timeout=5) == -signal.SIGKILL
        ctl = [json.loads(x) for x in (tmp_path / "sim_control.jsonl").read_text().splitlines()]
        assert ctl == [{"kind": "freeze_camera", "vehicle": 2, "duration_s": 4.0}]
        inj.release(la)
        rows = json.loads((tmp_path / "faults.json").read_text())
        assert [r["text"] for r in rows] == ["agent_hang:1@1+0.5", "ground_restart@2+0.2",
                                             "profiler_kill@3", "camera_freeze:2@3+4"]
        assert all(r["applied_sim_s"] is not None and r["formation_sim_s"] == 10.0
                   for r in rows)
    finally:
        for c in kids:
            if c.proc is not None and c.proc.poll() is None:
                la.signal_child(c, signal.SIGCONT)
                c.proc.kill()
                c.proc.wait()


def test_killed_ground_ends_the_run_once_every_agent_is_down(tmp_path: Path) -> None:
    sleeper = [sys.executable, "-c", "import time; time.sleep(60)"]
    kids = [_Child("agent0", "agent", 0, argv=sleeper), _Child("ground", "ground", argv=sleeper)]
    la = _Launcher(tmp_path, kids)
    for c in kids:
        la.start(c)
    inj = FaultInjector([parse_fault("ground_kill@0")], tmp_path)
    try:
        (tmp_path / "ground.jsonl").write_text('{"text": "mission takeoff -> formation"}\n')
        _write_clock(tmp_path, 5.0)
        (tmp_path / "agent0.jsonl").write_text('{"kind": "status", "phase": "formation"}\n')
        assert inj.tick(la) is None
        assert kids[1].proc.wait(timeout=5) == -signal.SIGKILL
        assert inj.tick(la) is None  # agent 0 still flies
        with open(tmp_path / "agent0.jsonl", "a") as fh:
            fh.write('{"kind": "status", "phase": "landed"}\n')
        assert inj.tick(la) is None  # down, but not yet for 2 s
        time.sleep(2.1)
        assert "every vehicle landed" in (inj.tick(la) or "")
    finally:
        for c in kids:
            if c.proc is not None and c.proc.poll() is None:
                c.proc.kill()
                c.proc.wait()


def test_launch_options_default_no_faults() -> None:
    assert LaunchOptions().faults == ()
    assert load_mission("triangle3").sim.faults == ()
