"""Leader-follower report figures (``deploy.lead_report``) on a synthetic truth: a leader
that flies exactly its commands scores ~0 velocity and path error; the moving window, the
moving error and the settling after the path come from the records."""

from __future__ import annotations

import math

import numpy as np
import pytest

from deploy.lead_report import commands_at, leader_figures
from deploy.report import convergence
from protocol.mission import load_mission


def test_commands_held_until_their_deadman() -> None:
    steer = [{"t": 1.0, "f": 1.0, "r": 0.0, "w": 5.0, "valid": 1.0},
             {"t": 1.5, "f": 0.5, "r": 0.25, "w": 0.0, "valid": 1.0}]
    c = commands_at(steer, np.array([0.5, 1.2, 2.0, 2.6]))
    assert c.tolist() == [[0, 0, 0], [1.0, 0.0, 5.0], [0.5, 0.25, 0.0], [0, 0, 0]]


def test_a_leader_flying_its_commands_scores_no_path_error() -> None:
    m = load_mission("triangle3_lead")
    t = np.arange(0.0, 60.0, 0.05)
    n = len(t)
    # from 10 s to 40 s the leader (0) flies 1 m/s forward while yawing 3 deg/s; the
    # others keep their place in its frame (the formation turns with it)
    w = math.radians(3.0)
    yaw = np.where(t < 10, 0.0, w * (np.clip(t, 10, 40) - 10))
    heading = yaw
    v_ned = np.stack([np.cos(heading), np.sin(heading)], 1) * ((t >= 10) & (t < 40))[:, None]
    p_ned = np.cumsum(v_ned * 0.05, axis=0)
    pos = np.zeros((n, 3, 3))
    pos[:, 0, :2] = p_ned[:, ::-1]  # ENU
    yaw_ned = np.tile(yaw[:, None], (1, 3))
    steer = [{"t": float(tk), "f": 1.0, "r": 0.0, "w": 3.0, "valid": 1.0}
             for tk in np.arange(10.0, 40.0, 0.2)]
    steer.append({"t": 40.0, "f": 0.0, "r": 0.0, "w": 0.0, "valid": 1.0})
    err = np.where((t > 20) & (t < 30), 0.04, 0.01)
    rep, series = leader_figures(m, t, pos, yaw_ned, err, steer, 55.0, convergence)
    assert rep["lead_moving_s"] == pytest.approx(30.0)
    assert rep["lead_moving_error_med"] == pytest.approx(0.01)
    assert rep["lead_moving_error_max"] == pytest.approx(0.04)
    assert rep["lead_reconverge_s"] == pytest.approx(0.0, abs=0.1)
    assert rep["lead_path_m"] == pytest.approx(30.0, rel=0.01)
    assert rep["lead_commanded_path_m"] == pytest.approx(30.0, rel=0.01)
    assert rep["lead_velocity_error_med_mps"] < 0.01
    assert rep["lead_path_error_m"] < 0.1 and rep["lead_path_error_frac"] < 0.01
    assert rep["lead_yaw_error_deg"] == pytest.approx(0.0, abs=0.5)
    assert series["t_steer"] == (10.0, 40.0)
    # no leader, or no steering records: no figures
    assert leader_figures(load_mission("triangle3"), t, pos, yaw_ned, err, steer, 55.0,
                          convergence) == ({}, {})
    assert leader_figures(m, t, pos, yaw_ned, err, [], 55.0, convergence) == ({}, {})
