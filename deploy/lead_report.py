"""Leader-follower figures of a run (``formation.leader``), joined with the truth after the
run like the rest of ``deploy.report`` (evaluation only: no process sees any of it).

From the leader's record (``agent<leader>.jsonl``: ``steer``, each operator command as it
arrived, in simulated seconds) and the simulator's truth:

- ``lead_moving_s``: the window the operator steered (first to last command);
- ``lead_moving_error_med`` / ``_p90`` / ``_max``: the truth formation error over it;
- ``lead_reconverge_s``: seconds from the last command until the error stays below
  ``flight.converge_error`` for the hold time (0 when it never left);
- ``lead_path_m``: the leader's flown (true) path length over the window;
  ``lead_commanded_path_m``: the length the commands describe;
- ``lead_velocity_error_med_mps`` / ``_p90``: |true velocity in the leader's own level
  frame - the command it held| (whether it flies the operator's velocity);
- ``lead_path_error_m`` / ``lead_path_error_max_m``: where the leader ended up vs where
  the commands take it (integrated with the leader's true heading from its true start), at
  the end and at worst; ``lead_path_error_frac``: the end figure over the path length;
- ``lead_yaw_error_deg``: the leader's true heading change minus the commanded one.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from deploy.figures import save_figure
from protocol.geometry import rot2, wrap_pi
from protocol.mission import Mission

#: ``deploy.report.convergence``'s signature: (t, err, t_start, threshold, hold_s, t_end)
Convergence = Callable[[np.ndarray, np.ndarray, float, float, float, float | None],
                       float | None]


def _r(x: float | None, nd: int) -> float | None:
    if x is None or not math.isfinite(x):
        return None
    return round(float(x), nd)


def commands_at(steer: list[dict[str, Any]], t: np.ndarray) -> np.ndarray:
    """``(T, 3)`` the command ``(forward, right, yaw_rate_dps)`` the leader held at each
    time ``t``: the newest received, zero once its ``valid`` seconds ran out."""
    out = np.zeros((len(t), 3))
    if not steer:
        return out
    ts = np.array([float(r["t"]) for r in steer])
    vals = np.array([[float(r["f"]), float(r["r"]), float(r["w"])] for r in steer])
    valid = np.array([float(r.get("valid", 1.0)) for r in steer])
    k = np.searchsorted(ts, t, side="right") - 1
    ok = (k >= 0) & (t - ts[np.maximum(k, 0)] <= valid[np.maximum(k, 0)])
    out[ok] = vals[k[ok]]
    return out


def leader_figures(mission: Mission, t: np.ndarray, pos_enu: np.ndarray, yaw_ned: np.ndarray,
                   err: np.ndarray, steer: list[dict[str, Any]], t_end: float | None,
                   convergence: Convergence) -> tuple[dict[str, Any], dict[str, Any]]:
    """(report fields, plot series) of a leader-follower run (module docstring) from the
    truth (``t`` (T,) s, ``pos_enu`` (T, n, 3) m, ``yaw_ned`` (T, n) rad), ``err`` the truth
    formation error on ``t``, the leader's ``steer`` records, ``t_end`` when the landing
    began, and ``deploy.report.convergence``."""
    lead = mission.formation.leader
    if lead is None or not steer or len(t) < 3:
        return {}, {}
    t0, t1 = float(steer[0]["t"]), float(steer[-1]["t"])
    sel = (t >= t0) & (t <= t1)
    fl = mission.flight
    moving = err[sel]
    moving = moving[np.isfinite(moving)]
    hold = max(1.0, fl.converge_hold_s)
    t_re = convergence(t, err, t1, fl.converge_error, hold, t_end)
    # the leader: true horizontal track (NED), heading, velocity in its own level frame
    p_ned = pos_enu[:, lead, :2][:, ::-1]
    yaw = yaw_ned[:, lead]
    dt = np.gradient(t)
    v_ned = np.gradient(p_ned, axis=0) / np.maximum(dt, 1e-9)[:, None]
    v_level = np.einsum("tji,tj->ti", np.array([rot2(y) for y in yaw]), v_ned)
    cmd = commands_at(steer, t)
    verr = np.hypot(*(v_level[sel] - cmd[sel, :2]).T)
    # where the commands take the leader (its true heading), from its true start
    ks = np.nonzero(sel)[0]
    path_err = np.zeros(0)
    if len(ks) > 2:
        vc = np.einsum("tij,tj->ti", np.array([rot2(y) for y in yaw[ks]]), cmd[ks, :2])
        step = np.diff(t[ks])[:, None] * 0.5 * (vc[1:] + vc[:-1])
        p_cmd = p_ned[ks[0]] + np.vstack([np.zeros((1, 2)), np.cumsum(step, axis=0)])
        path_err = np.hypot(*(p_ned[ks] - p_cmd).T)
    flown = float(np.sum(np.hypot(*np.diff(p_ned[ks], axis=0).T))) if len(ks) > 1 else 0.0
    commanded = float(np.sum(np.hypot(cmd[ks[:-1], 0], cmd[ks[:-1], 1])
                             * np.diff(t[ks]))) if len(ks) > 1 else 0.0
    yaw_cmd = float(np.sum(np.radians(cmd[ks[:-1], 2]) * np.diff(t[ks]))) if len(ks) > 1 \
        else 0.0
    yaw_true = float(np.sum(wrap_pi(np.diff(np.unwrap(yaw[ks]))))) if len(ks) > 1 else 0.0
    rep = {
        "lead_moving_s": _r(t1 - t0, 2),
        "lead_moving_error_med": _r(float(np.median(moving)) if len(moving) else math.nan, 4),
        "lead_moving_error_p90": _r(float(np.quantile(moving, 0.9)) if len(moving)
                                    else math.nan, 4),
        "lead_moving_error_max": _r(float(np.max(moving)) if len(moving) else math.nan, 4),
        "lead_reconverge_s": None if t_re is None else _r(max(0.0, t_re - t1), 2),
        "lead_path_m": _r(flown, 2),
        "lead_commanded_path_m": _r(commanded, 2),
        "lead_velocity_error_med_mps": _r(float(np.median(verr)) if len(verr) else math.nan, 3),
        "lead_velocity_error_p90_mps": _r(float(np.quantile(verr, 0.9)) if len(verr)
                                          else math.nan, 3),
        "lead_path_error_m": _r(float(path_err[-1]) if len(path_err) else math.nan, 2),
        "lead_path_error_max_m": _r(float(np.max(path_err)) if len(path_err) else math.nan, 2),
        "lead_path_error_frac": _r(float(path_err[-1]) / flown if len(path_err) and flown > 0
                                   else math.nan, 4),
        "lead_yaw_error_deg": _r(math.degrees(yaw_true - yaw_cmd), 2),
    }
    series = {"t_steer": (t0, t1), "t_reconv": t_re,
              "p_cmd_enu": p_cmd[:, ::-1] if len(ks) > 2 else None}
    return rep, series


def plot_leader(out_dir: Path, mission: Mission, t: np.ndarray, pos: np.ndarray,
                err: np.ndarray, series: dict[str, Any]) -> list[str]:
    """``leader_path.png`` (top view: every vehicle's true track, the leader's commanded
    path, the formation drawn every 20 s) and ``formation_error_moving.png``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not series:
        return []
    files: list[str] = []
    t0, t1 = series["t_steer"]
    lead = int(mission.formation.leader or 0)
    fig, ax = plt.subplots(figsize=(7, 7))
    cmap = plt.get_cmap("tab10")
    for i in range(mission.n):
        ax.plot(pos[:, i, 0], pos[:, i, 1], color=cmap(i % 10), lw=1.0,
                label=f"vehicle {i}" + (" (leader)" if i == lead else ""))
    if series.get("p_cmd_enu") is not None:
        pc = series["p_cmd_enu"]
        ax.plot(pc[:, 0], pc[:, 1], "k--", lw=1.0, label="operator's commands")
    for tk in np.arange(t0, t1 + 1e-9, 20.0):
        k = int(np.clip(np.searchsorted(t, tk), 0, len(t) - 1))
        for a, b in mission.formation.edges:
            ax.plot(pos[k, [a, b], 0], pos[k, [a, b], 1], color="0.6", lw=0.8)
    ax.set_aspect("equal")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_title(f"{mission.name}: tracks, the leader's commanded path, formation every 20 s")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    save_figure(fig, out_dir, "leader_path.png", files)
    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.plot(t, 100 * err, lw=1)
    ax.axvspan(t0, t1, color="tab:orange", alpha=0.15, label="operator steering")
    ax.axhline(100 * mission.flight.converge_error, color="0.5", lw=1, label="threshold")
    if series.get("t_reconv") is not None:
        ax.axvline(series["t_reconv"], color="b", ls="--", lw=1, label="settled again")
    ax.set_yscale("log")
    ax.set_xlabel("simulated time (s)")
    ax.set_ylabel("formation error (% of size)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    save_figure(fig, out_dir, "formation_error_moving.png", files)
    return files
