"""End to end, CI-sized: leader-follower (issue 15). ``triangle3_lead`` with a short
operator script (30 s: ahead, a 45 deg right turn, ahead, stop) flown by the full process
swarm: the triangle forms around the standing leader, the ground plays the script to the
leader over ``ground/steer``, the followers keep the formation with the feed-forward, and
the formation settles again after the script. Judged from the report (truth joined after
the run)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
import yaml

from deploy.launch import LaunchOptions, launch
from protocol.mission import load_mission
from tests.conftest import free_port_offset

pytestmark = pytest.mark.slow

SCRIPT = [[0, 0.0, 0.0, 0.0], [4, 1.0, 0.0, 0.0], [12, 1.0, 0.0, 0.0], [13, 1.0, 0.0, 5.0],
          [21, 1.0, 0.0, 5.0], [22, 1.0, 0.0, 0.0], [27, 1.0, 0.0, 0.0], [30, 0.0, 0.0, 0.0]]


@pytest.mark.timeout(900)
def test_leader_follower_end_to_end(tmp_path: Path) -> None:
    out = Path(os.environ.get("SWARMSIGHT_E2E_OUT", tmp_path / "lead"))
    speed = float(os.environ.get("SWARMSIGHT_E2E_SPEED", "1.0"))
    offset = free_port_offset("triangle3_lead", 3100)
    doc = load_mission("triangle3_lead").to_dict()
    doc["formation"]["steer"] = SCRIPT
    doc["flight"]["mission_timeout_s"] = 240
    path = tmp_path / "triangle3_lead_ci.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    rc = launch(LaunchOptions(mission=str(path), out=out, speed=speed, quiet=True,
                              port_offset=offset, record=False, dashboard=False))
    report = json.loads((out / "report.json").read_text())
    assert rc == 0, report
    assert report["converged"] and report["ground_success"]
    assert report["collisions"] == 0
    assert report["lead_moving_s"] == pytest.approx(30.0, abs=3.0)
    assert report["lead_commanded_path_m"] == pytest.approx(26.5, abs=2.0)
    assert report["lead_moving_error_med"] <= 0.05
    assert report["lead_reconverge_s"] is not None and report["lead_reconverge_s"] <= 10.0
    assert report["lead_velocity_error_med_mps"] < 0.2
    assert report["lead_path_error_frac"] < 0.1
    for name in ("leader_path.png", "formation_error_moving.png"):
        assert (out / name).stat().st_size > 10_000
