"""bench/faults.py's reading of the faults the launcher applies itself (no faults.json
entry): a clock step counts as applied only once the simulator counted it."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from bench.faults import detection, launcher_faults, main, run_faults, run_stoppable


def test_clock_step_applied_at_its_time_once_the_simulator_counted_it(tmp_path: Path) -> None:
    flags = ["--clock-step", "2:22.7:-2"]
    assert launcher_faults(tmp_path, ["clock_step"], flags) == [
        {"kind": "clock_step", "target": 2}]  # no simulator summary: not applied
    (tmp_path / "sim_summary.json").write_text(json.dumps(
        {"counters": {"event:clock_step": 1}}))
    assert launcher_faults(tmp_path, ["clock_step"], flags) == [
        {"kind": "clock_step", "target": 2, "applied_sim_s": 22.7}]


def test_link_loss_applies_from_the_start(tmp_path: Path) -> None:
    flags = ["--netns", "--link-loss", "0.3", "--link-delay-ms", "200"]
    assert launcher_faults(tmp_path, ["link_loss"], flags) == [
        {"kind": "link_loss", "applied_sim_s": 0.0}]
    assert launcher_faults(tmp_path, ["link_loss"], []) == [{"kind": "link_loss"}]


def test_a_double_fault_pairs_each_kind_with_its_own_record(tmp_path: Path) -> None:
    # faults.json holds the --fault ones in the order applied; the launcher's own join them
    (tmp_path / "faults.json").write_text(json.dumps(
        [{"kind": "sim_stall", "target": None}, {"kind": "agent_hang", "target": 0}]))
    (tmp_path / "sim_summary.json").write_text(json.dumps(
        {"counters": {"event:clock_step": 1}}))
    got = run_faults(tmp_path, ["agent_hang", "clock_step"], ["--clock-step", "1:20:-2"])
    assert [f["kind"] for f in got] == ["sim_stall", "agent_hang", "clock_step"]
    assert got[2] == {"kind": "clock_step", "target": 1, "applied_sim_s": 20.0}


def test_a_loss_with_the_ground_gone_is_detected_by_the_agents() -> None:
    assert detection("agent_kill", ["agent_kill"], 2) == ("ground", "vehicle 2 liveliness lost")
    assert detection("agent_kill", ["agent_kill", "ground_kill"], 2) == (
        "agents", "failsafe on: neighbour_lost:2")
    assert detection("agent_hang", ["ground_restart", "agent_hang"], 0)[0] == "agents"
    assert detection("mavlink_cut", ["mavlink_cut", "ground_kill"], 1) == (
        "agent1", "failsafe on: mavlink_lost")


def _run(name: str, kind: str, ok: bool, detect: float | None) -> dict:
    return {"run": name, "mission": "triangle3", "kinds": [kind], "as_expected": ok,
            "collisions": 0, "time_to_detect_s": detect, "time_to_safe_s": 5.0,
            "problems": [] if ok else [f"{kind}: detected after 4 s > 3 s"]}


def test_merge_joins_campaigns_as_judged_without_their_run_folders(tmp_path: Path) -> None:
    a, b, out = tmp_path / "a.json", tmp_path / "b.json", tmp_path / "out.json"
    a.write_text(json.dumps({"seed": 1, "runs": [_run("gone/1", "agent_kill", True, 0.1)]}))
    b.write_text(json.dumps({"seed": 2, "runs": [_run("gone/2", "agent_kill", False, 4.0),
                                                 _run("gone/3", "mavlink_cut", True, 2.2)]}))
    assert main(["--json", str(out), "--merge", str(a), str(b)]) == 0
    d = json.loads(out.read_text())
    assert len(d["runs"]) == 3 and d["inputs"] == [str(a), str(b)]
    kill = d["faults"]["agent_kill"]
    assert (kill["runs"], kill["as_expected"], kill["as_expected_rate"]) == (2, 1, 0.5)
    assert kill["time_to_detect_s"] == {"med": 2.05, "max": 4.0}
    assert kill["failures"] == ["gone/2: agent_kill: detected after 4 s > 3 s"]
    assert d["faults"]["mavlink_cut"]["as_expected_rate"] == 1.0
    # a kind whose behaviour changed since b's tree: b's runs of it retired, counted
    again = tmp_path / "again.json"
    c = tmp_path / "c.json"
    c.write_text(json.dumps({"seed": 3, "runs": [_run("new/4", "agent_kill", True, 0.2)]}))
    assert main(["--json", str(again), "--merge", str(out), str(c),
                 "--retire", f"{out}:agent_kill"]) == 0
    d = json.loads(again.read_text())
    assert d["inputs"] == [str(a), str(b), str(c)]  # the merged file's own inputs kept
    assert [r["run"] for r in d["runs"]] == ["gone/3", "new/4"]
    assert d["retired"] == {str(out): {"agent_kill": 2}}
    assert d["faults"]["agent_kill"]["runs"] == 1
    assert d["faults"]["mavlink_cut"]["by_mission"] == {
        "triangle3": {"runs": 1, "as_expected": 1, "collisions": 0,
                      "time_to_detect_s": {"min": 2.2, "max": 2.2}}}
    # one mission's runs only
    g = tmp_path / "g.json"
    c.write_text(json.dumps({"seed": 3, "runs": [
        _run("new/4", "agent_kill", True, 0.2),
        {**_run("new/5", "agent_kill", True, 0.3), "mission": "grid9"}]}))
    assert main(["--json", str(g), "--merge", str(c), "--mission", "grid9"]) == 0
    assert [r["run"] for r in json.loads(g.read_text())["runs"]] == ["new/5"]


def test_a_launcher_out_of_time_is_asked_to_stop_not_killed(tmp_path: Path) -> None:
    """A run over its time gets SIGINT (the launcher then stops its children and writes its
    records) rather than SIGKILL, which left the run's processes running."""
    mark = tmp_path / "stopped"
    child = ("import signal, sys, time\n"
             "def stop(*_):\n"
             f"    open({str(mark)!r}, 'w').write('sigint')\n"
             "    sys.exit(3)\n"
             "signal.signal(signal.SIGINT, stop)\n"
             "print('up', flush=True)\n"
             "time.sleep(60)\n")
    rc, out = run_stoppable([sys.executable, "-c", child], {}, timeout_s=2.0)
    assert rc == -1 and "timed out" in out and "up" in out
    assert mark.read_text() == "sigint"
