"""End to end: the paper's first run (triangle3) as separate processes — simulator, ground
station, three agents, bandwidth profiler — started by the launcher, stopped by process
group, judged from the report (truth joined after the run). Logs stay in the run folder."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from deploy.launch import LaunchOptions, launch

pytestmark = pytest.mark.slow


@pytest.mark.timeout(900)
def test_triangle3_end_to_end(tmp_path: Path) -> None:
    out = Path(os.environ.get("SWARMSIGHT_E2E_OUT", tmp_path / "triangle3"))
    speed = float(os.environ.get("SWARMSIGHT_E2E_SPEED", "1.0"))
    rc = launch(LaunchOptions(mission="triangle3", out=out, speed=speed, quiet=True,
                              port_offset=3000))
    report = json.loads((out / "report.json").read_text())
    logs = sorted(p.name for p in (out / "logs").iterdir())
    assert logs == ["agent0.log", "agent1.log", "agent2.log", "ground.log", "profiler.log",
                    "sim.log"]
    assert rc == 0, report
    assert report["converged"] and report["ground_success"]
    assert report["collisions"] == 0
    assert report["final_formation_error"] <= 0.05
    assert report["convergence_time_s"] is not None
    assert report["max_link_wire_kbps"] <= 5.0
    assert report["estimate_error_med"] < 0.10
    assert report["min_separation_m"] > 2 * 0.25
    for name in ("trajectories.png", "formation_error.png", "min_separation.png"):
        assert (out / name).stat().st_size > 10_000
