"""End to end: the paper's first run (triangle3) as separate processes — simulator, ground
station, three agents, bandwidth profiler — started by the launcher, stopped by process
group, judged from the report (truth joined after the run). Logs stay in the run folder.
Secure, as launched by default: a fresh key set in the run folder, mutual TLS and every
process's own access control; a legit run refuses no connection."""

from __future__ import annotations

import json
import os
import stat
from pathlib import Path

import pytest

from deploy.launch import LaunchOptions, launch
from tests.conftest import free_port_offset

pytestmark = pytest.mark.slow


@pytest.mark.timeout(900)
def test_triangle3_end_to_end(tmp_path: Path) -> None:
    out = Path(os.environ.get("SWARMSIGHT_E2E_OUT", tmp_path / "triangle3"))
    speed = float(os.environ.get("SWARMSIGHT_E2E_SPEED", "1.0"))
    offset = free_port_offset("triangle3", 3000)
    rc = launch(LaunchOptions(mission="triangle3", out=out, speed=speed, quiet=True,
                              port_offset=offset))
    report = json.loads((out / "report.json").read_text())
    logs = sorted(p.name for p in (out / "logs").iterdir())
    for log in ("agent0.log", "ground.log", "sim.log", "profiler.log"):
        assert "security: mutual TLS + access control" in (out / "logs" / log).read_text()
    assert logs == ["agent0.log", "agent1.log", "agent2.log", "ground.log", "profiler.log",
                    "sim.log"]
    assert report["security"] == "mtls"
    assert report["died"] == []
    assert report["refused_connections_total"] == 0
    # a legit run refuses no data; 0-2 refusals per process were seen at start-up in grid9
    # (declarations crossing the link set-up), never during flight
    assert report["refused_messages_total"] <= 2 * len(report["processes"])
    assert report["foreign_messages"] == 0
    assert all(p.get("refused_commands", 0) == 0 for p in report["processes"].values())
    keys = sorted((out / "keys").glob("*.key"))
    assert len(keys) == 6 and all(stat.S_IMODE(k.stat().st_mode) == 0o600 for k in keys)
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
