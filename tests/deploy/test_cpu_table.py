"""The per-stage CPU table of a run report: agents' cumulative stage CPU (last status record
each) summed, the simulator's stages with its remainder, per simulated second."""

from __future__ import annotations

import pytest

from deploy.report import cpu_stage_table


def test_cpu_stage_table_sums_agents_and_splits_the_simulator() -> None:
    status = {
        0: [{"kind": "status", "cpu": {"extract": 1.0, "core": 0.1, "process": 2.0}},
            {"kind": "status", "cpu": {"extract": 2.0, "estimate": 1.0, "core": 0.2,
                                       "autopilot": 0.5, "process": 3.0}}],
        1: [{"kind": "status", "cpu": {"extract": 3.0, "estimate": 2.0, "core": 0.3,
                                       "autopilot": 0.5, "process": 2.0}}],
        2: [{"kind": "status"}],  # an agent without CPU figures adds nothing
    }
    summary = {"cpu_stages_s": {"dynamics": 2.0, "mavlink": 1.0, "render": 0.5},
               "cpu_process_s": 4.0, "render_worker_cpu_s": 6.0}
    t = cpu_stage_table(status, summary, 10.0)
    assert t["agents_s"]["extract"] == 5.0 and t["agents_s"]["estimate"] == 3.0
    # the agent processes' CPU (5.0) minus their own stages (core 0.5, autopilot 1.0)
    assert t["agents_s"]["agent_other"] == pytest.approx(3.5)
    assert t["agents_worker_s"] == 8.0
    assert t["sim_s"] == {"dynamics": 2.0, "mavlink": 1.0, "render": 0.5, "other": 0.5,
                          "render_workers": 6.0}
    per = t["per_sim_s"]
    assert per["extract"] == 0.5 and per["sim_render_workers"] == 0.6
    assert per["total"] == pytest.approx((5 + 3 + 0.5 + 1 + 3.5 + 10) / 10.0)
    assert list(per)[:4] == ["extract", "estimate", "core", "autopilot"]


def test_cpu_stage_table_without_records_is_empty() -> None:
    t = cpu_stage_table({}, {}, float("nan"))
    assert t == {"agents_s": {}, "agents_worker_s": 0.0, "sim_s": {}, "per_sim_s": {}}
