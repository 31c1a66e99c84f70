"""3-D and switching-graph report figures (``deploy.report3d``) on a synthetic truth."""

from __future__ import annotations

import numpy as np
import pytest

from deploy.report3d import error_series_3d, layer_figures, layers, switching_figures
from protocol.geometry import rot2
from protocol.mission import load_mission


def test_layer_figures_of_a_flown_antiprism() -> None:
    m = load_mission("prism6")
    shape = np.array(m.formation.shape, float)
    assert layers(shape) == [[0, 2, 4], [1, 3, 5]]
    t = np.arange(0.0, 60.0, 0.5)
    R = np.eye(3)
    R[:2, :2] = rot2(0.4)
    final = shape @ R.T + np.array([10.0, 5.0, 18.0])
    pos = np.repeat(final[None], len(t), axis=0)
    pos[: 20, :, 2] = 20.0  # level at the start
    agl = pos[:, :, 2] + 1.0  # the ground 1 m below z = 0
    err = error_series_3d(pos, shape, range(6))
    assert err[0] > 0.1 and err[-1] == pytest.approx(0.0, abs=1e-9)
    fig = layer_figures(m, t, pos, agl, {"t_land": 50.0})
    assert fig["formation_dim"] == 3
    assert fig["layer_heights_m"] == [18.0, 22.0]
    assert fig["layer_agl_m"] == [19.0, 23.0]
    assert fig["layer_gaps_m"] == [4.0]
    assert fig["layer_gaps_desired_m"] == [pytest.approx(4.0, abs=0.01)]
    assert fig["final_formation_error_xy"] == pytest.approx(0.0, abs=1e-4)
    assert layer_figures(load_mission("triangle3"), t, pos[:, :3], agl[:, :3], {}) == {}


def test_switching_figures_count_the_schedule_over_the_formation() -> None:
    m = load_mission("quad4_switch")
    ev = {0: [{"t": 101.6, "text": "sensing graph switch: neighbours [1, 3] -> [1, 2, 3]"},
              {"t": 125.0, "text": "sensing graph switch: neighbours [1, 2, 3] -> [1, 3]"},
              {"t": 102.0, "text": "vision ready"}], 1: []}
    fig = switching_figures(m, {"t_alt": 100.0, "t_conv": 121.0, "t_land": 130.0}, ev)
    assert fig["switching_gains"] == "joint" and fig["switching_graphs"] == 2
    assert fig["switches_to_convergence"] == 21  # every 1 s up to 21 s
    assert fig["switches_total"] == 30
    assert fig["time_per_graph_s"] == [15.0, 15.0]
    assert fig["switch_events"] == {"0": 2, "1": 0}
    assert fig["switch_events_to_convergence"] == {"0": 1, "1": 0}
    assert switching_figures(load_mission("triangle3"), {}, {}) == {}
