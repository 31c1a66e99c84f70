"""Launcher planning, mission overrides, CLI rejection of bad mission files."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import yaml

from deploy.launch import LaunchOptions, effective_mission, plan, zenoh_flags
from protocol.mission import EXIT_BAD_MISSION, load_mission, resolve_mission_path

ROOT = Path(__file__).resolve().parents[2]  # the repository


def test_effective_mission_overrides() -> None:
    m = effective_mission(LaunchOptions(mission="triangle3", speed=0.5, drift=True))
    assert m.sim.speed_factor == 0.5
    assert m.sim.position_drift_mps > 0 and m.sim.position_offset_m != (0.0, 0.0)
    base = load_mission("triangle3")
    assert m.formation == base.formation and m.vehicles == base.vehicles


def test_plan_full_mesh_and_processes(tmp_path) -> None:
    m = load_mission("grid9")
    kids = plan(m, LaunchOptions(mission="grid9", drop_features=0.2), tmp_path / "m.yaml",
                tmp_path)
    names = [c.name for c in kids]
    assert names[0] == "sim" and "ground" in names and "profiler" in names
    assert sorted(c.vehicle_id for c in kids if c.role == "agent") == list(range(9))
    agent3 = next(c for c in kids if c.name == "agent3")
    assert "--drop-features" in agent3.argv and "0.2" in agent3.argv
    flags = zenoh_flags(m, "agent3", names)
    listen = flags[flags.index("--listen") + 1]
    connects = [flags[k + 1] for k, f in enumerate(flags) if f == "--connect"]
    assert listen == m.network.vehicle_endpoint(3)
    assert m.network.sim_endpoint in connects and m.network.ground_endpoint not in connects
    assert m.network.vehicle_endpoint(4) in connects  # started after agent3
    # a full mesh in which each pair is dialled exactly once: by the earlier-started
    # process (it has declared everything by then), the simulator by everyone
    dials = {}
    for c in kids:
        fl = zenoh_flags(m, c.name, names)
        dials[c.name] = {fl[k + 1] for k, f in enumerate(fl) if f == "--connect"}
    eps = {c.name: zenoh_flags(m, c.name, names)[3] for c in kids}
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            assert (eps[a] in dials[b]) != (eps[b] in dials[a]), (a, b)
            if a == "sim":
                assert eps[a] in dials[b], f"{b} dials the simulator"
            else:
                assert eps[b] in dials[a], f"{a} (started earlier) dials {b}"
    assert names.index("agent3") > names.index("ground") > names.index("sim")


def _bad_mission(tmp_path: Path) -> Path:
    doc = yaml.safe_load(resolve_mission_path("triangle3").read_text())
    doc["flight"]["altitude_m"] = -5
    p = tmp_path / "bad.yaml"
    p.write_text(yaml.safe_dump(doc))
    return p


def test_commands_reject_bad_mission_naming_the_field(tmp_path) -> None:
    bad = _bad_mission(tmp_path)
    for argv in (["launch", str(bad), "--out", str(tmp_path / "run")],
                 ["ground", "--mission", str(bad)],
                 ["agent", "--mission", str(bad), "--vehicle-id", "0"],
                 ["bandwidth", "--mission", str(bad), "--duration", "0.1", "--quiet"],
                 ["mission", str(bad)]):
        r = subprocess.run([sys.executable, "-m", "deploy.cli", *argv], capture_output=True,
                           text=True, timeout=60, cwd=ROOT)
        assert r.returncode == EXIT_BAD_MISSION == 2, (argv, r.stdout, r.stderr)
        assert "flight.altitude_m" in r.stderr
    r = subprocess.run([sys.executable, "-m", "deploy.cli", "agent", "--mission", "triangle3",
                        "--vehicle-id", "7"], capture_output=True, text=True, timeout=60,
                       cwd=ROOT)
    assert r.returncode == 2 and "no vehicle with id 7" in r.stderr
