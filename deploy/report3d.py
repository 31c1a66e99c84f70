"""3-D formations in the run report (evaluation only: the simulator's truth joined after
the run): the 3-D formation error series, the altitude layers' figures and their plot.

Truth positions ENU metres (``z`` up, terrain included: the true 3-D shape, not the
altitudes above ground the agents measure); ``agl`` the height above the ground beneath
each vehicle. A layer is the set of vehicles with the same desired ``z`` in the shape.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from deploy.figures import save_figure
from protocol.formation import formation_error, formation_error_3d
from protocol.mission import Mission


def error_series_3d(pos_enu: np.ndarray, shape: np.ndarray, ids: Sequence[int],
                    slots: np.ndarray | None = None) -> np.ndarray:
    """3-D formation error over time (``protocol.formation.formation_error_3d``) for the
    vehicles ``ids``: ``(T,)`` from ``(T, n, 3)`` ENU positions and the ``(n, 3)`` shape;
    ``slots`` ``(T, n)`` the slot each vehicle flies (None: its own)."""
    idx = list(ids)
    if slots is None:
        sub = shape[idx]
        return np.array([formation_error_3d(p[idx], sub) for p in pos_enu])
    return np.array([formation_error_3d(p[idx], shape[sl[idx]])
                     for p, sl in zip(pos_enu, slots, strict=True)])


def layers(shape: np.ndarray) -> list[list[int]]:
    """Vehicle ids grouped by desired height (``shape[:, 2]`` to 1 mm), lowest first."""
    z = np.round(np.asarray(shape, float)[:, 2], 3)
    return [[int(i) for i in np.flatnonzero(z == v)] for v in np.unique(z)]


def _r(x: float | None, nd: int) -> float | None:
    return None if x is None or not math.isfinite(x) else round(float(x), nd)


def layer_figures(mission: Mission, t: np.ndarray, pos_enu: np.ndarray, agl: np.ndarray,
                  series: dict[str, Any]) -> dict[str, Any]:
    """``report.json`` figures of a 3-D mission (empty for 2-D ones), over the last 2 s
    before the landing started: ``formation_dim`` 3; ``final_formation_error_xy`` (the
    top view alone, 2-D metric); per layer the mean true height and height above ground
    (``layer_heights_m``, ``layer_agl_m``, lowest first), ``layer_gaps_m`` between
    consecutive layers (true heights) against ``layer_gaps_desired_m`` (the shape's, at
    the size the team actually took: the metric's fitted scale), and
    ``layer_spread_max_m`` (largest height spread inside one layer)."""
    shape = np.asarray(mission.formation.shape, float)
    if mission.formation.dim != 3 or shape.shape[1] != 3:
        return {}
    t_land = series.get("t_land")
    out: dict[str, Any] = {"formation_dim": 3}
    if t_land is None or not len(t):
        return out
    sel = (t >= t_land - 2.0) & (t <= t_land)
    if not sel.any():
        return out
    p = np.median(pos_enu[sel], axis=0)
    h = np.median(agl[sel], axis=0)
    out["final_formation_error_xy"] = _r(formation_error(p[:, :2], shape[:, :2]), 4)
    groups = layers(shape)
    zs = [float(np.mean(p[g, 2])) for g in groups]
    out["layer_heights_m"] = [_r(z, 2) for z in zs]
    out["layer_agl_m"] = [_r(float(np.mean(h[g])), 2) for g in groups]
    out["layer_spread_max_m"] = _r(max(float(np.ptp(p[g, 2])) for g in groups), 3)
    # the size the team took: horizontal RMS radius against the shape's
    pc = p[:, :2] - p[:, :2].mean(axis=0)
    wc = shape[:, :2] - shape[:, :2].mean(axis=0)
    scale = math.sqrt(float(np.sum(pc ** 2)) / max(float(np.sum(wc ** 2)), 1e-12))
    zw = [float(np.mean(shape[g, 2])) for g in groups]
    out["layer_gaps_m"] = [_r(b - a, 3) for a, b in zip(zs, zs[1:], strict=False)]
    out["layer_gaps_desired_m"] = [_r(scale * (b - a), 3) for a, b in
                                   zip(zw, zw[1:], strict=False)]
    return out


def plot_layers(out_dir: Path, mission: Mission, t: np.ndarray, pos: np.ndarray,
                agl: np.ndarray, series: dict[str, Any]) -> list[str]:
    """``altitude_layers.png`` for a 3-D mission (nothing for 2-D ones): every vehicle's
    true height over time coloured by its layer (and its height above ground, dashed),
    and a side view of the final formation with the sensing graph."""
    if mission.formation.dim != 3:
        return []
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shape = np.asarray(mission.formation.shape, float)
    groups = layers(shape)
    layer_of = {i: k for k, g in enumerate(groups) for i in g}
    cmap = plt.get_cmap("tab10")
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(13, 5), gridspec_kw={"width_ratios": [3, 2]})
    for i in range(mission.n):
        c = cmap(layer_of.get(i, 0) % 10)
        ax.plot(t, pos[:, i, 2], color=c, lw=1.2,
                label=f"layer {layer_of.get(i, 0)}" if i == groups[layer_of.get(i, 0)][0]
                else None)
        ax.plot(t, agl[:, i], color=c, lw=0.6, ls="--")
    for key, lab, col in (("t_alt", "at altitude", "g"), ("t_conv", "converged", "b"),
                          ("t_land", "landing", "k")):
        if series.get(key) is not None:
            ax.axvline(float(series[key]), color=col, ls=":", lw=1, label=lab)
    up = np.flatnonzero(np.max(agl, axis=1) > 0.5)
    if len(up):  # from the take-off on (the simulator runs while the agents start up)
        ax.set_xlim(float(t[up[0]]) - 5.0, float(t[-1]))
    ax.set_xlabel("simulated time (s)")
    ax.set_ylabel("height (m): true ENU (solid), above ground (dashed)")
    ax.set_title(f"{mission.name}: altitude layers")
    ax.legend(fontsize=8)
    k = len(t) - 1
    if series.get("t_land") is not None:
        k = int(np.clip(np.searchsorted(t, float(series["t_land"])) - 1, 0, len(t) - 1))
    p = pos[k]
    # side view along the direction of the largest horizontal spread
    pc = p[:, :2] - p[:, :2].mean(axis=0)
    _, _, vt = np.linalg.svd(pc, full_matrices=False)
    s = pc @ vt[0]
    for a, b in mission.formation.edges:
        bx.plot(s[[a, b]], p[[a, b], 2], color="0.6", lw=0.8)
    for i in range(mission.n):
        bx.scatter(s[i], p[i, 2], color=cmap(layer_of.get(i, 0) % 10), s=40, zorder=3)
        bx.annotate(str(i), (s[i], p[i, 2]), fontsize=8, xytext=(3, 3),
                    textcoords="offset points")
    bx.set_aspect("equal")
    bx.set_xlabel("horizontal, along the largest spread (m)")
    bx.set_ylabel("true height (m)")
    bx.set_title(f"side view at t = {t[k]:.0f} s")
    return [save_figure(fig, out_dir, "altitude_layers.png", dpi=110)]


# --------------------------------------------------------------------------- switching graphs


def switching_figures(mission: Mission, series: dict[str, Any],
                      events: dict[int, list[dict[str, Any]]]) -> dict[str, Any]:
    """``report.json`` figures of a switching-graph mission (empty otherwise). The schedule
    runs from the start of formation flight, taken as the instant every vehicle reached
    the mission altitude (``series["t_alt"]``; the ground's ``start`` follows within a
    report period): ``switching_gains`` (joint | single), ``switches_to_convergence``
    (schedule changes between that start and the truth's convergence), ``switches_total``
    (up to the landing start), ``time_per_graph_s`` (simulated seconds each graph held
    over the same span) and, as a check on the agents, ``switch_events`` per vehicle (its
    logged neighbour-set changes, ``events`` with ``t`` in simulated seconds) and
    ``switch_events_to_convergence`` (those before the truth's convergence)."""
    sw = mission.formation.switching
    if sw is None:
        return {}
    out: dict[str, Any] = {"switching_gains": sw.gains, "switching_graphs": len(sw.graphs)}
    t0, t_conv, t_land = series.get("t_alt"), series.get("t_conv"), series.get("t_land")
    out["switch_events"] = {str(v): sum(1 for r in recs if str(r.get("text", ""))
                                        .startswith("sensing graph switch"))
                            for v, recs in sorted(events.items())}
    if t0 is None:
        return out

    def changes(until: float | None) -> int | None:
        if until is None:
            return None
        span = float(until) - float(t0)
        return sum(1 for k, (t, g) in enumerate(sw.schedule)
                   if k and 0 < t <= span and g != sw.schedule[k - 1][1])

    out["switches_to_convergence"] = changes(t_conv)
    if t_conv is not None:  # what the agents did before the truth's convergence
        out["switch_events_to_convergence"] = {
            str(v): sum(1 for r in recs if str(r.get("text", "")).startswith(
                "sensing graph switch") and float(r.get("t", np.inf)) <= float(t_conv))
            for v, recs in sorted(events.items())}
    out["switches_total"] = changes(t_land)
    if t_land is not None:
        span = float(t_land) - float(t0)
        per = [0.0] * len(sw.graphs)
        pts = [(t, g) for t, g in sw.schedule if t < span]
        for k, (t, g) in enumerate(pts):
            end = pts[k + 1][0] if k + 1 < len(pts) else span
            per[g] += max(0.0, end - t)
        out["time_per_graph_s"] = [_r(x, 1) for x in per]
    return out
