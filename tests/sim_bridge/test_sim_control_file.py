"""The simulator applies the launcher's fault messages from ``DIR/sim_control.jsonl``
(``deploy.faults``): the same checked ``sim_control`` messages, on arrival, undone after
``duration_s`` of simulated time; a bad line is refused and counted."""

from __future__ import annotations

import json
from pathlib import Path

from protocol.mission import load_mission
from sim_bridge.simulator import SimOptions, Simulator, find_free_port_base


def test_control_file_faults_apply_and_restore(tmp_path: Path) -> None:
    sim = Simulator(load_mission("triangle3"),
                    SimOptions(render="off", port_base=find_free_port_base(4), out_dir=tmp_path,
                               gcs_url=""))
    ctl = tmp_path / "sim_control.jsonl"
    try:
        sim.advance(0.5)
        with open(ctl, "a") as fh:
            fh.write(json.dumps({"kind": "cut_link", "vehicle": 1, "duration_s": 1.0}) + "\n")
            fh.write("not json\n")
            fh.write('{"kind": "cut_link", "vehicle": 1')  # still being written: later
        sim.advance(0.5)
        assert sim.endpoints[1].cut and not sim.endpoints[0].cut
        assert sim.control_rejects.snapshot()
        sim.advance(1.2)
        assert not sim.endpoints[1].cut  # restored after 1 s of simulated time
    finally:
        sim.close()
