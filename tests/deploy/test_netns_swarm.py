"""End to end across hosts (issue 13): triangle3 launched with ``--netns`` — the ground,
simulator and profiler in one network namespace, each agent in its own, joined by veth
links to bridges in a namespace of their own — secure by default, judged from the report
as on loopback, and every namespace gone afterwards. Skipped, naming the reason, where
namespaces cannot be made."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import pytest

from deploy.launch import LaunchOptions, launch
from deploy.netns import netns_unavailable

REASON = netns_unavailable()
pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(REASON is not None, reason=f"no network namespaces: {REASON}")]


@pytest.mark.timeout(900)
def test_triangle3_over_namespaces(tmp_path: Path) -> None:
    out = tmp_path / "triangle3-netns"
    offset = int(os.environ.get("SWARMSIGHT_E2E_PORT_OFFSET", "3000")) + 200
    rc = launch(LaunchOptions(mission="triangle3", out=out, quiet=True, port_offset=offset,
                              netns=True, record=False))
    report = json.loads((out / "report.json").read_text())
    hosts = json.loads((out / "hosts.json").read_text())
    assert report["hosts"] == 4 and report["security"] == "mtls"
    ns = report["namespaces"]
    assert ns["sim"] == ns["ground"] == ns["profiler"]
    assert len({ns["agent0"], ns["agent1"], ns["agent2"], ns["ground"]}) == 4
    assert hosts["processes"]["agent1"]["address"] == "10.213.0.11"
    left = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    assert not any(name in left for name in ns.values()), left
    assert report["died"] == [] and report["refused_connections_total"] == 0
    assert rc == 0, report
    assert report["converged"] and report["collisions"] == 0
    assert report["final_formation_error"] <= 0.05
    assert report["max_link_wire_kbps"] <= 5.0
