"""The run report: ``DIR/report.json`` and the plots a reviewer would put in the paper.

The ground station has no ground truth; this module runs **after** the mission and joins
the simulator's truth record (evaluation only) with the ground's record (``ground.jsonl``),
the agents' records (``agent<i>.jsonl``: their relative-position estimates) and the bandwidth
profiler's JSON.

Metrics (pure functions over arrays; truth positions ENU metres, yaw NED radians):
- formation error: ``protocol.formation.formation_error`` of the true horizontal positions
  (the same metric the agents and the ground station compute from their estimates);
- ``converged`` / ``convergence_time_s``: the error stays below ``flight.converge_error``
  for at least ``max(1, flight.converge_hold_s)`` s; time counted from the moment every
  vehicle reached the mission altitude;
- ``final_formation_error``: median error over the last 2 s before the landing started;
- ``min_separation_m`` (3-D, over the whole run) and ``collisions`` (simulator events, or
  separations below twice the body radius);
- ``max_link_wire_kbps``: worst 1 s window of any directed link (profiler);
- ``real_time_factor``: simulated seconds per wall second (simulator);
- ``estimate_error_med``: median of |estimate - truth| / |truth| over every relative position
  estimate the agents made (plus the median in metres): the raw vision fixes;
- ``fused_error_med``: the same over the agents' filtered estimates (``agent.fusion``: what
  the control law flies on), at the same capture stamps as the fixes they were fused from;
- ``security`` (``mtls`` or ``insecure``), ``processes`` (per process: exit code, ``died``
  when it exited unexpectedly, refused connections with reasons and refused messages from
  its log, rejected decodes and refused commands from its record), ``died``, and the
  traffic the profiler saw that was not the mission's own (``foreign_messages``,
  ``foreign_wire_kbps``; never part of ``max_link_wire_kbps``);
- ``hosts`` (how many hosts ran the processes: 1 on loopback), ``topology`` (mesh |
  router), ``namespaces`` (per process its network namespace, None on loopback) and
  ``partition`` (the partition fault and its events), from ``hosts.json``
  (``deploy.multihost``).
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from deploy.figures import save_figure
from deploy.frames_report import clock_fields, heading_fields, load_frames, to_sim_time
from deploy.lead_report import leader_figures, plot_leader
from deploy.report3d import error_series_3d, layer_figures, plot_layers, switching_figures
from protocol.formation import formation_error
from protocol.geometry import wrap_pi
from protocol.mission import Mission
from protocol.security import count_refusals
from sim_bridge.truth import read_truth

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

# --------------------------------------------------------------------------- truth record


@dataclass(frozen=True)
class Truth:
    """Ground truth resampled on a common time base.

    t_s: ``(T,)`` simulated seconds; pos_enu: ``(T, n, 3)`` metres; yaw_ned: ``(T, n)`` rad;
    agl: ``(T, n)`` metres above the ground under each vehicle; collisions: vehicle
    collision events; rtf: achieved real-time factor reported by the simulator (NaN if
    unknown).
    """

    t_s: np.ndarray
    pos_enu: np.ndarray
    yaw_ned: np.ndarray
    agl: np.ndarray
    collisions: tuple[dict[str, Any], ...]
    rtf: float


def load_truth(out_dir: Path, n: int) -> Truth:
    """Read the simulator's truth record (``truth.jsonl``, via ``sim_bridge.truth``) and its
    run summary (``sim_summary.json``: achieved real-time factor) from ``out_dir``; ``n``
    vehicles. The simulator owns the record format (``sim_bridge.truth``)."""
    rec = read_truth(Path(out_dir) / "truth.jsonl")
    t = np.asarray(rec.t, float)
    pos = np.asarray(rec.pos_enu, float).reshape(len(t), n, 3)
    yaw = np.asarray(rec.att, float).reshape(len(t), n, 3)[:, :, 2]
    agl = np.asarray(rec.agl, float).reshape(len(t), n)
    cols = tuple(e for e in rec.events if e.get("event") == "vehicle_collision")
    rtf = math.nan
    summ = Path(out_dir) / "sim_summary.json"
    if summ.exists():
        try:
            v = json.loads(summ.read_text()).get("achieved_rtf")
            rtf = float(v) if v is not None else math.nan
        except (ValueError, TypeError):
            pass
    return Truth(t, pos, yaw, agl, cols, rtf)


# --------------------------------------------------------------------------- pure metrics


def error_series(pos_enu: np.ndarray, shape: np.ndarray, ids: Sequence[int],
                 slots: np.ndarray | None = None) -> np.ndarray:
    """Formation error (``protocol.formation``) over time for the vehicles ``ids``: ``(T,)``,
    from ``(T, n, >= 2)`` ENU positions and the ``(n, >= 2)`` desired shape. ``slots``
    ``(T, n)``: the formation slot each vehicle flies at each time (gridlock swaps), None =
    its own. A 3-D shape ``(n, 3)`` gives the 3-D figure
    (``protocol.formation.formation_error_3d`` on the ENU positions)."""
    idx = list(ids)
    if shape.shape[1] == 3:
        return error_series_3d(pos_enu, shape, idx, slots)
    if slots is None:
        sub = shape[idx, :2]
        return np.array([formation_error(p[idx, :2], sub) for p in pos_enu])
    return np.array([formation_error(p[idx, :2], shape[sl[idx], :2])
                     for p, sl in zip(pos_enu, slots, strict=True)])


def slot_series(t_s: np.ndarray, status: dict[int, list[dict[str, Any]]], n: int
                ) -> np.ndarray | None:
    """``(T, n)`` slot of each vehicle over time from the agents' status records (``slot``,
    logged when gridlock swaps are on); None when no vehicle ever left its own slot or the
    map is not a permutation (then the vehicle's own slot is used)."""
    out = np.tile(np.arange(n), (len(t_s), 1))
    moved = False
    for i, recs in status.items():
        pts = [(float(r["t"]), int(r["slot"])) for r in recs
               if isinstance(r.get("slot"), int) and 0 <= r["slot"] < n]
        if not pts:
            continue
        ts = np.array([p[0] for p in pts])
        sl = np.array([p[1] for p in pts])
        k = np.searchsorted(ts, t_s, side="right") - 1
        col = np.where(k >= 0, sl[np.maximum(k, 0)], i)
        moved |= bool(np.any(col != i))
        out[:, i] = col
    if not moved:
        return None
    ok = np.all(np.sort(out, axis=1) == np.arange(n), axis=1)
    out[~ok] = out[ok][0] if ok.any() else np.arange(n)  # transient disagreements
    return out


def min_separation_series(pos_enu: np.ndarray, ids: Sequence[int] | None = None) -> np.ndarray:
    """Minimum pairwise 3-D distance over time: ``(T,)`` metres."""
    p = pos_enu if ids is None else pos_enu[:, list(ids)]
    d = np.linalg.norm(p[:, :, None, :] - p[:, None, :, :], axis=3)
    k = p.shape[1]
    d[:, np.arange(k), np.arange(k)] = np.inf
    return d.reshape(len(p), -1).min(axis=1)


def convergence(t: np.ndarray, err: np.ndarray, t_start: float, threshold: float,
                hold_s: float, t_end: float | None = None) -> float | None:
    """First time >= ``t_start`` from which ``err`` stays below ``threshold`` for ``hold_s``
    (within ``t_end``); None if never."""
    sel = (t >= t_start) & (t <= (t_end if t_end is not None else np.inf))
    ts, es = t[sel], err[sel]
    since = None
    for ti, ei in zip(ts, es, strict=True):
        if ei < threshold:
            since = ti if since is None else since
            if ti - since >= hold_s:
                return float(since)
        else:
            since = None
    return None


def true_relative_level(p_i: np.ndarray, yaw_i: float, p_j: np.ndarray) -> np.ndarray:
    """Neighbour j in vehicle i's level frame (x forward, y right), metres, from ENU truth
    positions ``p_i``, ``p_j`` (metres) and vehicle i's NED yaw ``yaw_i`` (rad). The
    evaluation's reference for the agents' relative estimates: agents never see it."""
    d = np.asarray(p_j, float) - np.asarray(p_i, float)
    north, east = d[1], d[0]
    c, s = math.cos(yaw_i), math.sin(yaw_i)
    return np.array([c * north + s * east, -s * north + c * east])


# --------------------------------------------------------------------------- records


def _jsonl(path: Path) -> list[dict[str, Any]]:
    """The records of a JSON-lines file (missing file: none; a cut last line is skipped)."""
    out: list[dict[str, Any]] = []
    if not path.exists():
        return out
    with open(path) as fh:
        for line in fh:
            line = line.strip()
            if not line:
                continue
            try:
                out.append(json.loads(line))
            except ValueError:
                continue  # a line cut by a killed process
    return out


def _sim_time_at(truth: Truth, stamp_us: float) -> float:
    return float(stamp_us) * 1e-6


def estimate_errors(truth: Truth, fixes: dict[int, list[dict[str, Any]]]) -> tuple[
        np.ndarray, np.ndarray]:
    """Relative (fraction of distance) and absolute (m) errors of every agent estimate."""
    rel, ab = [], []
    t = truth.t_s
    if len(t) < 2:
        return np.zeros(0), np.zeros(0)
    for i, recs in fixes.items():
        for r in recs:
            ts = _sim_time_at(truth, r["stamp_us"])
            if ts < t[0] or ts > t[-1]:
                continue
            k = int(np.clip(np.searchsorted(t, ts), 1, len(t) - 1))
            f = (ts - t[k - 1]) / max(t[k] - t[k - 1], 1e-9)
            p = truth.pos_enu[k - 1] * (1 - f) + truth.pos_enu[k] * f
            yaw = truth.yaw_ned[k - 1, i] + f * wrap_pi(
                truth.yaw_ned[k, i] - truth.yaw_ned[k - 1, i])
            j = int(r["j"])
            q = true_relative_level(p[i], yaw, p[j])
            e = float(np.hypot(r["x"] - q[0], r["y"] - q[1]))
            ab.append(e)
            rel.append(e / max(float(np.hypot(*q)), 1e-6))
    return np.asarray(rel), np.asarray(ab)


def ground_convergence_time(ground: list[dict[str, Any]],
                            agent_records: list[dict[str, Any]]) -> float | None:
    """Simulated seconds from "all at altitude" to "converged" as the ground station judged
    them (its own clock is monotonic wall time): ground times -> wall clock (offset of its
    records) -> simulated time (the agents' records carry both their simulated ``t`` and
    ``wall``). None when the ground did not converge or the records do not allow it."""
    res = next((r for r in reversed(ground) if r.get("kind") == "result"), None)
    if not res or res.get("converged_at") is None or res.get("altitude_at") is None:
        return None
    offs = [r["wall"] - r["t"] for r in ground if "wall" in r and "t" in r]
    pairs = sorted((r["wall"], r["t"]) for r in agent_records if "wall" in r and "t" in r)
    if not offs or len(pairs) < 2:
        return None
    off = float(np.median(offs))
    w, ts = np.array([p[0] for p in pairs]), np.array([p[1] for p in pairs])

    def sim(t_ground: float) -> float:
        return float(np.interp(t_ground + off, w, ts))

    return sim(float(res["converged_at"])) - sim(float(res["altitude_at"]))


def link_usage(bandwidth: dict[str, Any]) -> tuple[float, dict[str, float]]:
    """Worst 1 s window of any directed link (kB/s of estimated wire bytes) and each link's
    worst window, from the profiler's JSON (``deploy.bandwidth``)."""
    peaks = {name: float(e["total"]["peak_wire_bytes_1s"]) / 1000.0
             for name, e in bandwidth["links"].items()}
    return (max(peaks.values()) if peaks else math.nan), peaks


# --------------------------------------------------------------------------- report


def compute_report(mission: Mission, truth: Truth, ground: list[dict[str, Any]],
                   fixes: dict[int, list[dict[str, Any]]], bandwidth: dict[str, Any] | None,
                   killed: int | None = None, kill_t_s: float | None = None,
                   fused: dict[int, list[dict[str, Any]]] | None = None,
                   slots: np.ndarray | None = None
                   ) -> tuple[dict[str, Any], dict[str, Any]]:
    """(report dict, series for the plots)."""
    fl = mission.flight
    shape = np.asarray(mission.formation.shape, float)
    n = mission.n
    t, pos = truth.t_s, truth.pos_enu
    alt = pos[:, :, 2] - 0.0
    ids = [i for i in range(n) if i != killed]
    # altitude reached: every (remaining) vehicle within 1 m of the mission altitude
    at_alt = np.all(np.abs(_agl(truth, alt)[:, ids] - fl.altitude_m) <= 1.0, axis=1)
    t_alt = float(t[np.argmax(at_alt)]) if at_alt.any() else None
    # landing start: after t_alt, the first time the mean altitude drops 2 m below
    t_land = None
    if t_alt is not None:
        after = (t > t_alt) & (np.mean(_agl(truth, alt)[:, ids], axis=1) < fl.altitude_m - 2.0)
        t_land = float(t[np.argmax(after)]) if after.any() else float(t[-1])
    t_kill = kill_t_s if killed is not None else None
    err_all = error_series(pos, shape, range(n), slots)
    if killed is None:
        err = err_all
    elif len(ids) >= 3:
        err = error_series(pos, shape, ids, slots)
    else:  # two points always fit a similarity: no formation left to evaluate
        err = np.full(len(t), np.nan)
    hold = max(1.0, fl.converge_hold_s)
    t_conv = None
    if t_alt is not None:
        t_conv = convergence(t, err, t_alt, fl.converge_error, hold, t_land)
    final = math.nan
    if t_land is not None:
        sel = (t >= t_land - 2.0) & (t <= t_land)
        if sel.any() and np.isfinite(err[sel]).any():
            final = float(np.nanmedian(err[sel]))
    sep = min_separation_series(pos)
    cols = list(truth.collisions)
    body = fl.body_radius_m
    n_close = int(np.sum(np.diff(np.concatenate([[0], (sep < 2 * body).astype(int)])) == 1))
    collisions = max(len(cols), n_close)
    rel, ab = estimate_errors(truth, fixes)
    frel, fab = estimate_errors(truth, fused or {})
    link_series: dict[str, float] = {}
    max_kbps = math.nan
    if bandwidth:
        try:
            max_kbps, link_series = link_usage(bandwidth)
        except (KeyError, ValueError, TypeError, ImportError):
            max_kbps, link_series = math.nan, {}
    ground_result: dict[str, Any] = next(
        (r for r in reversed(ground) if r.get("kind") == "result"), {})
    report = {
        "mission": mission.name,
        "vehicles": n,
        "converged": t_conv is not None,
        "convergence_time_s": None if t_conv is None or t_alt is None
        else round(t_conv - t_alt, 2),
        "final_formation_error": _r(final, 4),
        "min_separation_m": _r(float(np.min(sep)) if len(sep) else math.nan, 3),
        "collisions": collisions,
        "max_link_wire_kbps": _r(max_kbps, 3),
        "link_budget_kbps": mission.link.budget_bytes_per_s / 1000.0,
        "real_time_factor": _r(truth.rtf, 3),
        "speed_factor": mission.sim.speed_factor,
        "estimate_error_med": _r(float(np.median(rel)) if len(rel) else math.nan, 4),
        "estimate_error_med_m": _r(float(np.median(ab)) if len(ab) else math.nan, 3),
        "estimate_error_p90": _r(float(np.quantile(rel, 0.9)) if len(rel) else math.nan, 4),
        "estimates": int(len(rel)),
        "fused_error_med": _r(float(np.median(frel)) if len(frel) else math.nan, 4),
        "fused_error_med_m": _r(float(np.median(fab)) if len(fab) else math.nan, 3),
        "fused_error_p90": _r(float(np.quantile(frel, 0.9)) if len(frel) else math.nan, 4),
        "fused_estimates": int(len(frel)),
        "altitude_reached_s": _r(t_alt, 2),
        "landing_started_s": _r(t_land, 2),
        "sim_duration_s": _r(float(t[-1] - t[0]) if len(t) else math.nan, 2),
        "ground_success": bool(ground_result.get("success", False)),
        "ground_convergence_time_s": None,
        "ground_result": ground_result.get("result", "no result (ground did not finish)"),
        "killed_agent": killed,
        "kill_time_s": _r(t_kill, 2),
        "position_drift_mps": mission.sim.position_drift_mps,
        "feature_drop": None,
    }
    series = {"t": t, "err": err_all, "err_eval": err, "sep": sep, "links": link_series,
              "t_alt": t_alt, "t_land": t_land, "t_conv": t_conv, "t_kill": t_kill}
    return report, series


def _agl(truth: Truth, alt: np.ndarray) -> np.ndarray:
    """Altitude above the ground under each vehicle (from the truth record)."""
    return truth.agl


def _r(x: float | None, nd: int) -> float | None:
    if x is None or not math.isfinite(x):
        return None
    return round(float(x), nd)


# --------------------------------------------------------------------------- plots


def plot(out_dir: Path, mission: Mission, truth: Truth, series: dict[str, Any]) -> list[str]:
    """Write the four figures; returns their file names."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files: list[str] = []

    def save(fig: Figure, name: str) -> None:
        save_figure(fig, out_dir, name, files)

    pos, t = truth.pos_enu, truth.t_s
    n = mission.n
    # 1. top view with the sensing graph at the final formation (seed Fig. 4)
    fig, ax = plt.subplots(figsize=(6, 6))
    k_end = len(t) - 1
    if series.get("t_land") is not None:
        k_end = int(np.clip(np.searchsorted(t, series["t_land"]), 0, len(t) - 1))
    for i, j in mission.formation.edges:
        ax.plot(pos[k_end, [i, j], 0], pos[k_end, [i, j], 1], color="0.7", lw=1.5, zorder=1)
    cmap = plt.get_cmap("tab10")
    for i in range(n):
        ax.plot(pos[: k_end + 1, i, 0], pos[: k_end + 1, i, 1], color=cmap(i % 10), lw=1.2)
        ax.plot(*pos[0, i, :2], "o", mfc="none", color=cmap(i % 10))
        ax.plot(*pos[k_end, i, :2], "^", color=cmap(i % 10), ms=9)
        ax.annotate(str(i), tuple(pos[k_end, i, :2]), textcoords="offset points", xytext=(5, 5))
    ax.set_aspect("equal")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_title(f"{mission.name}: trajectories (o start, ^ end), sensing graph in grey")
    ax.grid(alpha=0.3)
    save(fig, "trajectories.png")

    def marks(ax: Axes) -> None:
        for key, lab, c in (("t_alt", "at altitude", "g"), ("t_conv", "converged", "b"),
                            ("t_land", "landing", "k"), ("t_kill", "agent killed", "r")):
            if series.get(key) is not None:
                ax.axvline(series[key], color=c, ls="--", lw=1, label=lab)

    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.plot(t, 100 * series["err"], label="all vehicles")
    if series.get("t_kill") is not None:
        ax.plot(t, 100 * series["err_eval"], label="remaining vehicles")
    ax.axhline(100 * mission.flight.converge_error, color="0.5", lw=1, label="threshold")
    marks(ax)
    ax.set_yscale("log")
    ax.set_xlabel("simulated time (s)")
    ax.set_ylabel("formation error (% of size)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    save(fig, "formation_error.png")

    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.plot(t, series["sep"])
    ax.axhline(2 * mission.flight.body_radius_m, color="r", lw=1, label="collision")
    ax.axhline(mission.flight.safety_radius_m, color="0.5", lw=1, ls=":", label="safety radius")
    marks(ax)
    ax.set_xlabel("simulated time (s)")
    ax.set_ylabel("minimum separation (m)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    save(fig, "min_separation.png")

    peaks = series.get("links", {})
    if peaks:
        fig, ax = plt.subplots(figsize=(max(6, 0.35 * len(peaks)), 3.5))
        names = sorted(peaks)
        ax.bar(range(len(names)), [peaks[k] for k in names], color="tab:blue")
        ax.axhline(mission.link.budget_bytes_per_s / 1000.0, color="r", lw=1, label="budget")
        ax.set_xticks(range(len(names)), names, rotation=90, fontsize=7)
        ax.set_ylabel("worst 1 s window (wire kB/s)")
        ax.set_title("per directed link (time series: bandwidth_links.png)")
        ax.legend(fontsize=8)
        save(fig, "bandwidth_peaks.png")
    if (out_dir / "bandwidth_links.png").exists():
        files.append("bandwidth_links.png")
    return files


#: the agents' CPU stages (``agent.shell`` status records, ``cpu``) in table order
AGENT_STAGES = ("extract", "encode", "match", "estimate", "vision_other", "vision_pump",
                "core", "autopilot", "shell", "transport")


def cpu_stage_table(status: dict[int, list[dict[str, Any]]], sim_summary: dict[str, Any],
                    sim_duration_s: float) -> dict[str, Any]:
    """The per-stage CPU table of a run: CPU seconds per stage summed over the agents (their
    last status record's cumulative ``cpu``; ``core`` is fusion + control, ``autopilot`` the
    MAVSDK link, ``transport`` Zenoh's threads) and of the simulator (``sim_summary.json``:
    ``dynamics``, ``mavlink``, ``render`` main-thread shares, ``render_workers``, ``other``:
    the rest of its process), and the same per simulated second (``per_sim_s``: agent
    stages by name, simulator stages as ``sim_<stage>``). Missing records give empty parts."""
    agents: dict[str, float] = {}
    agent_process = 0.0
    for recs in status.values():
        last = next((r["cpu"] for r in reversed(recs) if isinstance(r.get("cpu"), dict)), None)
        if not last:
            continue
        for k, v in last.items():
            if k == "process":
                agent_process += float(v)
            elif isinstance(v, (int, float)):
                agents[k] = agents.get(k, 0.0) + float(v)
    worker = sum(agents.get(k, 0.0) for k in ("extract", "encode", "match", "estimate",
                                               "vision_other"))
    if agents:
        # the agent process (all threads) minus what the stages hold
        agents["agent_other"] = max(0.0, agent_process - sum(
            v for k, v in agents.items() if k not in ("extract", "encode", "match", "estimate",
                                                      "vision_other")))
    sim: dict[str, float] = {k: float(v) for k, v in
                             (sim_summary.get("cpu_stages_s") or {}).items()}
    if sim:
        proc = float(sim_summary.get("cpu_process_s") or 0.0)
        sim["other"] = max(0.0, proc - sum(sim.values()))
        sim["render_workers"] = float(sim_summary.get("render_worker_cpu_s") or 0.0)
    per: dict[str, float] = {}
    if sim_duration_s and math.isfinite(sim_duration_s) and sim_duration_s > 0:
        order = [k for k in AGENT_STAGES if k in agents] + \
            sorted(k for k in agents if k not in AGENT_STAGES)
        per = {k: round(agents[k] / sim_duration_s, 4) for k in order}
        per.update({f"sim_{k}": round(v / sim_duration_s, 4) for k, v in sim.items()})
        per["total"] = round(sum(per.values()), 4)
    return {"agents_s": {k: round(v, 2) for k, v in agents.items()},
            "agents_worker_s": round(worker, 2),
            "sim_s": {k: round(v, 2) for k, v in sim.items()}, "per_sim_s": per}
def process_summary(out_dir: Path, mission: Mission) -> dict[str, dict[str, Any]]:
    """Per process of the run: exit code and whether it died unexpectedly
    (``processes.json`` from the launcher), refused connections (with reasons) and refused
    messages counted in its log (``protocol.security.count_refusals``), and its rejected
    decodes (agents: last status record; ground: result record; profiler: foreign
    messages)."""
    exits_path = out_dir / "processes.json"
    exits = json.loads(exits_path.read_text()) if exits_path.exists() else {}
    names = ["sim", "ground", "profiler", *(f"agent{v.id}" for v in mission.vehicles)]
    out: dict[str, dict[str, Any]] = {}
    for name in names:
        log = out_dir / "logs" / f"{name}.log"
        if not log.exists() and name not in exits:
            continue
        ref = count_refusals(log.read_text(errors="replace") if log.exists() else "")
        entry: dict[str, Any] = {**exits.get(name, {}), "refused_connections": ref.connections,
                                 "refused_connection_reasons": ref.connection_reasons,
                                 "refused_messages": ref.messages}
        rejects: dict[str, int] | None = None
        if name.startswith("agent"):
            st = [r for r in _jsonl(out_dir / f"{name}.jsonl") if r.get("kind") == "status"]
            rejects = st[-1].get("rejects") if st else None
        elif name == "ground":
            res = [r for r in _jsonl(out_dir / "ground.jsonl") if r.get("kind") == "result"]
            rejects = res[-1].get("rejects") if res else None
        if isinstance(rejects, dict):
            entry["rejected_decodes"] = int(sum(v for k, v in rejects.items()
                                                if not k.startswith("cmd/")))
            entry["refused_commands"] = int(sum(v for k, v in rejects.items()
                                                if k.startswith("cmd/")))
        out[name] = entry
    return out


def _security_fields(out_dir: Path, mission: Mission, bandwidth: dict[str, Any] | None
                     ) -> dict[str, Any]:
    """``security`` (mtls | insecure), per-process refusals, and the traffic seen by the
    profiler that was not the mission's own (``foreign_*``)."""
    launch = out_dir / "launch.json"
    sec = json.loads(launch.read_text()).get("security") if launch.exists() else None
    procs = process_summary(out_dir, mission)
    foreign = (bandwidth or {}).get("foreign") or {}
    return {
        "security": sec or "insecure",
        "processes": procs,
        "died": sorted(n for n, p in procs.items() if p.get("died")),
        "refused_connections_total": sum(p["refused_connections"] for p in procs.values()),
        "refused_messages_total": sum(p["refused_messages"] for p in procs.values()),
        "foreign_messages": int(foreign.get("messages", 0)),
        "foreign_wire_kbps": _r(float(foreign.get("wire_bytes_per_s", 0.0)) / 1000.0, 3),
    }


def _host_fields(out_dir: Path) -> dict[str, Any]:
    """``hosts``, ``topology``, ``namespaces`` and ``partition`` of ``hosts.json`` (one
    host, mesh, no namespaces when the run has none)."""
    try:
        h = json.loads((out_dir / "hosts.json").read_text())
    except (OSError, ValueError):
        return {"hosts": 1, "topology": "mesh", "namespaces": None, "partition": None}
    procs = h.get("processes") or {}
    return {"hosts": int(h.get("hosts", 1)), "topology": h.get("topology", "mesh"),
            "namespaces": {n: p.get("netns") for n, p in procs.items()} if h.get("netns")
            else None, "link_impairment": (h.get("fabric") or {}).get("impairment"),
            "partition": h.get("partition")}


def write_report(out_dir: Path, mission: Mission) -> dict[str, Any]:
    """Join the records in ``out_dir``, write ``report.json`` and the plots; return the
    report."""
    out_dir = Path(out_dir)
    truth = load_truth(out_dir, mission.n)
    ground = _jsonl(out_dir / "ground.jsonl")
    fixes = {v.id: [r for r in _jsonl(out_dir / f"agent{v.id}.jsonl") if r.get("kind") == "fix"]
             for v in mission.vehicles}
    fused = {v.id: [r for r in _jsonl(out_dir / f"agent{v.id}.jsonl") if r.get("kind") == "est"]
             for v in mission.vehicles}
    bw_path = out_dir / "bandwidth.json"
    bandwidth = json.loads(bw_path.read_text()) if bw_path.exists() else None
    frames = load_frames(out_dir)
    killed = kill_t = None
    fpath = out_dir / "fault.json"
    if fpath.exists():
        killed = json.loads(fpath.read_text()).get("kill")
        # the victim's last record is the kill time (agents log simulated seconds)
        last = _jsonl(out_dir / f"agent{killed}.jsonl")
        kill_t = float(last[-1]["t"]) if last else None
        kill_t = kill_t if frames is None or kill_t is None else frames.sim_time_s(killed, kill_t)
    status = {v.id: [r for r in _jsonl(out_dir / f"agent{v.id}.jsonl")
                     if r.get("kind") == "status"] for v in mission.vehicles}
    # the agents stamp their records on their own clocks (sim.clock_offset_s): to sim time
    fixes, fused, status = (to_sim_time(frames, x) for x in (fixes, fused, status))
    slots = slot_series(truth.t_s, status, mission.n) if killed is None else None
    report, series = compute_report(mission, truth, ground, fixes, bandwidth, killed, kill_t,
                                    fused=fused, slots=slots)
    summ_path = out_dir / "sim_summary.json"
    try:
        summ = json.loads(summ_path.read_text()) if summ_path.exists() else {}
    except ValueError:
        summ = {}
    report["cpu_stages"] = cpu_stage_table(status, summ, float(report.get("sim_duration_s")
                                                              or math.nan))
    report["slot_swaps"] = 0 if slots is None else int(np.sum(np.any(np.diff(slots, axis=0)
                                                                      != 0, axis=1)))
    alive = [v.id for v in mission.vehicles if v.id != killed]
    if alive:
        recs = [r for r in _jsonl(out_dir / f"agent{alive[0]}.jsonl") if r.get("kind") == "status"]
        report["ground_convergence_time_s"] = _r(ground_convergence_time(ground, recs), 2)
    launch = out_dir / "launch.json"
    if launch.exists():
        report["feature_drop"] = json.loads(launch.read_text()).get("drop_features")
        lj = json.loads(launch.read_text())
        report["arbitrary_frames"] = bool(lj.get("arbitrary_frames", False))
        report["seed"] = lj.get("seed")
    report.update(clock_fields(frames, status, report.get("altitude_reached_s")))
    report.update(heading_fields(truth.t_s, truth.yaw_ned, report.get("altitude_reached_s"),
                                 report.get("landing_started_s")))
    report.update(_security_fields(out_dir, mission, bandwidth))
    fjson = out_dir / "faults.json"  # --fault (deploy.faults): what was injected, when
    if fjson.exists():
        try:
            report["faults"] = json.loads(fjson.read_text())
        except ValueError:
            report["faults"] = "unreadable faults.json"
    report.update(_host_fields(out_dir))
    lead_series: dict[str, Any] = {}
    if mission.formation.leader is not None:  # leader-follower figures (deploy.lead_report)
        steer = [r for r in _jsonl(out_dir / f"agent{mission.formation.leader}.jsonl")
                 if r.get("kind") == "steer"]
        lead_rep, lead_series = leader_figures(mission, truth.t_s, truth.pos_enu,
                                               truth.yaw_ned, series["err"], steer,
                                               series.get("t_land"), convergence)
        report.update(lead_rep)
    report.update(layer_figures(mission, truth.t_s, truth.pos_enu, truth.agl, series))
    if mission.formation.switching is not None:  # switching graphs (deploy.report3d)
        events = to_sim_time(frames, {v.id: [r for r in _jsonl(out_dir / f"agent{v.id}.jsonl")
                                             if r.get("kind") == "event"]
                                      for v in mission.vehicles})
        report.update(switching_figures(mission, series, events))
    try:
        report["plots"] = plot(out_dir, mission, truth, series)
        report["plots"] += plot_leader(out_dir, mission, truth.t_s, truth.pos_enu,
                                       series["err"], lead_series)
        report["plots"] += plot_layers(out_dir, mission, truth.t_s, truth.pos_enu, truth.agl,
                                       series)
    except Exception as exc:  # a plot must not lose the figures
        report["plots_error"] = f"{type(exc).__name__}: {exc}"
    (out_dir / "report.json").write_text(json.dumps(report, indent=2))
    return report
