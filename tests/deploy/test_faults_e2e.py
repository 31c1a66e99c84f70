"""End to end, CI size (triangle3 through the launcher): a hung agent is found by the lease
of its liveliness token, and a ground station killed and started again mid-mission resumes
the mission from what the agents report (no second takeoff, the same gains)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from deploy.faults import parse_fault
from deploy.launch import LaunchOptions, launch
from tests.conftest import free_port_offset

pytestmark = pytest.mark.slow


def _events(path: Path) -> list[dict]:
    out = []
    for ln in path.read_text().splitlines():
        rec = json.loads(ln)
        if rec.get("kind") == "event":
            out.append(rec)
    return out


def _offset(default: int) -> int:
    return free_port_offset("triangle3", default)


@pytest.mark.timeout(900)
def test_hung_agent_is_lost_by_its_lease_and_the_rest_land(tmp_path: Path) -> None:
    out = tmp_path / "hang"
    launch(LaunchOptions(mission="triangle3", out=out, quiet=True, record=False,
                         dashboard=False, port_offset=_offset(3100),
                         faults=(parse_fault("agent_hang:1@4"),)))
    faults = json.loads((out / "faults.json").read_text())
    assert faults[0]["detail"].startswith("SIGSTOP agent1")
    ev = _events(out / "ground.jsonl")
    t_stop = faults[0]["applied_wall"]
    # the token went with the lease (the process is alive, stopped): "liveliness lost"
    lost = [e for e in ev if e["text"] == "vehicle 1 liveliness lost" and e["wall"] >= t_stop]
    assert lost and lost[0]["wall"] - t_stop <= 3.0
    assert any(e["text"].startswith("vehicle 1 lost") for e in ev)
    report = json.loads((out / "report.json").read_text())
    assert report["collisions"] == 0
    assert report["ground_result"].startswith("vehicle [1] lost")
    procs = json.loads((out / "processes.json").read_text())
    assert not any(p["died"] for p in procs.values())
    for vid in (0, 2):
        st = [json.loads(x) for x in (out / f"agent{vid}.jsonl").read_text().splitlines()]
        assert [r for r in st if r.get("kind") == "status"][-1]["phase"] == "landed"


@pytest.mark.timeout(900)
def test_restarted_ground_resumes_without_a_new_takeoff(tmp_path: Path) -> None:
    out = tmp_path / "restart"
    rc = launch(LaunchOptions(mission="triangle3", out=out, quiet=True, record=False,
                              dashboard=False, port_offset=_offset(3200),
                              faults=(parse_fault("ground_restart@2+2"),)))
    ev = _events(out / "ground.jsonl")
    texts = [e["text"] for e in ev]
    assert any("resumed in flight" in t for t in texts), texts[-20:]
    assert sum("wait_agents -> takeoff" in t for t in texts) == 1  # no second takeoff
    gains = [t for t in texts if t.startswith("gains v")]
    assert len(gains) == 2 and all(t.startswith("gains v1 ready") for t in gains)
    for vid in range(3):
        agent = [json.loads(x) for x in (out / f"agent{vid}.jsonl").read_text().splitlines()]
        assert sum(1 for r in agent if r.get("kind") == "event"
                   and "phase ready -> takeoff" in r.get("text", "")) == 1
    report = json.loads((out / "report.json").read_text())
    assert report["collisions"] == 0
    assert report["converged"], report.get("ground_result")
    assert rc == 0


@pytest.mark.timeout(300)
@pytest.mark.parametrize("sig", ["SIGINT", "SIGHUP"])
def test_interrupted_launcher_whose_output_is_gone_leaves_no_process(tmp_path: Path,
                                                                     sig: str) -> None:
    """The launcher's output pipe closed (its reader died, ``| head``), then Ctrl-C or a
    lost terminal (SIGHUP): every child stops and the run folder is complete. Before, the
    launcher died at its first line under a closed pipe (and, when the pipe closed later,
    half-way through stopping its children: the simulator and profiler went on running),
    and a SIGHUP ended the launcher alone."""
    import signal
    import subprocess
    import sys
    import time

    import psutil

    out = tmp_path / "gone"
    proc = subprocess.Popen(
        [sys.executable, "-m", "deploy.cli", "launch", "triangle3", "--out", str(out),
         "--no-dashboard", "--port-offset", str(_offset(3400))],
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)
    assert proc.stdout is not None
    proc.stdout.close()  # nobody reads the launcher's lines any more
    deadline = time.monotonic() + 120
    while not (out / "agent2.jsonl").exists():  # every child is up
        assert proc.poll() is None and time.monotonic() < deadline
        time.sleep(0.5)
    kids = [c.pid for c in psutil.Process(proc.pid).children(recursive=True)]
    assert len(kids) >= 6  # sim, profiler, ground, three agents (and mavsdk servers)
    proc.send_signal(getattr(signal, sig))
    proc.wait(timeout=120)
    time.sleep(1.0)
    left = [p for p in kids if psutil.pid_exists(p) and
            psutil.Process(p).status() != psutil.STATUS_ZOMBIE]
    assert left == [], [psutil.Process(p).cmdline()[:4] for p in left]
    assert (out / "report.json").exists() and (out / "processes.json").exists()
