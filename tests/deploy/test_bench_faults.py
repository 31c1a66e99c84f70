"""bench/faults.py's reading of the faults the launcher applies itself (no faults.json
entry): a clock step counts as applied only once the simulator counted it."""

from __future__ import annotations

import json
from pathlib import Path

from bench.faults import launcher_faults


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
