"""The embedded simulator: physics, PX4 endpoints, cameras, clock, truth, faults.

One process steps the vectorised dynamics of every vehicle at ``physics_hz`` (200 Hz by
default) in real time times a speed factor, runs each vehicle's PX4 logic at 50 Hz,
serves one MAVLink endpoint per vehicle, schedules camera captures at each camera's rate
(rendered in a separate process so drawing never stalls physics), publishes frames and the
sim clock on sim-only Zenoh keys, and records ground truth to ``truth.jsonl``.

World/truth frame: ENU metres (x east, y north, z up). Each vehicle's PX4 local frame is
NED with its origin on the ground at its spawn point; the *reported* horizontal position
gets ``position_offset_m`` plus a drift of ``position_drift_mps`` in a random direction
(PX4's own hold/takeoff/land use a good internal estimate, see :class:`Px4Vehicle`).
"""

from __future__ import annotations

import json
import math
import select
import socket
import threading
import time
from collections import Counter, defaultdict
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from protocol.camera import Frame, encode_clock, encode_frame
from protocol.errors import RejectCounter
from protocol.geometry import wrap_pi
from protocol.keys import FleetKeys
from protocol.mission import Mission
from protocol.zenoh_config import ZenohSettings, open_session
from sim_bridge import dynamics as dyn
from sim_bridge.faults import check_faults
from sim_bridge.frames import VehicleFrames, resolve
from sim_bridge.gcs import GcsLink
from sim_bridge.px4 import HOME_AMSL_M, MavlinkEndpoint, Px4Vehicle, Reading, mode_name
from sim_bridge.render import Renderer, camera_pose_from_vehicle, create_renderer
from sim_bridge.render_worker import RenderWorker
from sim_bridge.snapshots import SnapshotSink
from sim_bridge.truth import TruthRecorder
from sim_bridge.world import World

CONTROL_HZ = 50.0
CAMERA_ABOVE_FEET_M = 0.25  # the state is the landing-gear point; cameras sit above it
IMPACT_MPS = 1.0  # touching the ground faster than this is a collision
RANGE_MAX_M = 100.0
CLOCK_HZ = 10.0


@dataclass
class SimOptions:
    """Process-level choices (the mission holds the rest)."""

    out_dir: Path | None = None
    speed_factor: float | None = None  # overrides mission.sim.speed_factor
    port_base: int | None = None  # overrides the vehicles' MAVLink ports (base + i)
    render: str = "worker"  # worker | inline | off
    render_workers: int = 1  # render processes (worker mode); frames go to the least busy
    render_backend: str | None = None  # overrides mission.sim.render_backend
    zenoh: ZenohSettings | None = None  # None: no Zenoh session (no frames or clock out)
    seed: int = 0  # sensor-noise seed offset
    gcs_url: str | None = None  # ground-control link; None: mission.sim.gcs_mavlink, "": off
    #: called with every delivered frame, in the simulator's thread (tests, benchmarks)
    frame_sinks: list[Callable[[Frame], None]] = field(default_factory=list)


@dataclass
class _Camera:
    """One simulated camera: intrinsics, mount, capture schedule (sim seconds) and faults."""

    vehicle: int
    index: int
    K: np.ndarray
    width: int
    height: int
    mount_pitch_deg: float
    period_s: float
    next_t: float
    seq: int = 0
    frozen: bool = False
    dropped: bool = False
    last_image: bytes | None = None
    published: int = 0


def find_free_port_base(n: int, start: int = 20000, stop: int = 60000, step: int = 20) -> int:
    """A UDP port ``base`` such that ``base .. base + n - 1`` are free on loopback now
    (for running several swarms, or tests, side by side)."""
    first = start + (int(time.time() * 1000) * 7 % max(1, (stop - start) // step)) * step
    for base in list(range(first, stop, step)) + list(range(start, first, step)):
        socks = []
        try:
            for i in range(n):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind(("127.0.0.1", base + i))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise RuntimeError(f"no {n} consecutive free UDP ports in [{start}, {stop})")


def _spawn_points(mission: Mission) -> np.ndarray:
    """``(N, 2)`` ENU spawn positions (m)."""
    sim = mission.sim
    n = mission.n
    if isinstance(sim.spawn, tuple):
        return np.array(sim.spawn, float)
    if sim.spawn == "line":
        return np.column_stack([np.arange(n) * sim.spawn_spacing_m, np.zeros(n)]) + 8.0
    rng = np.random.default_rng(sim.world_seed + 99)
    side = sim.spawn_spacing_m * math.ceil(math.sqrt(n)) * 1.5
    pts: list[np.ndarray] = []
    while len(pts) < n:
        q = rng.uniform(0, side, 2)
        if all(np.linalg.norm(q - p) >= sim.spawn_spacing_m for p in pts):
            pts.append(q)
    return np.array(pts) + 8.0


def _parse_url(url: str, i: int, port_base: int | None) -> tuple[tuple[str, int] | None,
                                                                 tuple[str, int]]:
    """MAVSDK-side URL -> (remote to send to, local bind) for the vehicle side."""
    scheme, rest = url.split("://", 1)
    host, port_s = rest.rsplit(":", 1)
    port = int(port_s) if port_base is None else port_base + i
    if scheme == "udpin":  # MAVSDK binds: we send to it
        target = "127.0.0.1" if host in ("0.0.0.0", "") else host
        return (target, port), ("127.0.0.1", 0)
    if scheme == "udpout":  # MAVSDK sends to us: we bind
        return None, (host, port)
    raise ValueError(f"vehicle {i}: the simulator serves udpin/udpout URLs, got {url!r}")


class Simulator:
    """All vehicles of one mission. Use as a context manager; :meth:`run` paces real time,
    :meth:`advance` steps as fast as possible (tests)."""

    def __init__(self, mission: Mission, options: SimOptions | None = None) -> None:
        self.mission = mission
        self.opt = options or SimOptions()
        sim = mission.sim
        self.n = n = mission.n
        self.dt = 1.0 / sim.physics_hz
        self.ctrl_every = max(1, int(round(sim.physics_hz / CONTROL_HZ)))
        self.speed = float(self.opt.speed_factor or sim.speed_factor)
        self.world = World(sim.world_seed)
        self.keys = FleetKeys.for_fleet(mission.fleet)
        self.prm = dyn.QuadParams()
        self.body_radius = mission.flight.body_radius_m
        self.t = 0.0
        self.steps = 0
        self.counters: Counter[str] = Counter()
        #: CPU seconds of this process's main thread per stage (``time.thread_time``):
        #: dynamics (physics, sensors), mavlink (PX4 emulation: receive, handle, stream),
        #: render (camera poses, render submission, frame delivery and publishing), truth
        #: (truth record, collision checks, events); render workers: render_worker_cpu_s()
        self.cpu_stages: dict[str, float] = defaultdict(float)
        self.control_rejects = RejectCounter()

        spawn = _spawn_points(mission)
        ground = np.asarray(self.world.ground_height(spawn[:, 0], spawn[:, 1]))
        p0 = np.column_stack([spawn[:, 1], spawn[:, 0], -ground])  # NED
        self.origin = p0.copy()
        self.alive = np.ones(n, bool)

        rng = np.random.default_rng(sim.world_seed * 7919 + 17 + self.opt.seed)
        self.rng = rng
        #: per-vehicle local frame yaws (heading bias included), spawn headings, clocks
        self.frames: VehicleFrames = resolve(sim, n, rng)
        self.state = dyn.QuadState.at_rest(p0, self.frames.spawn_yaw)
        ang = rng.uniform(0, 2 * math.pi, n)
        self.drift_vel = sim.position_drift_mps * np.column_stack([np.cos(ang), np.sin(ang)])
        self.offset = np.array(sim.position_offset_m, float)
        self.baro_bias = rng.normal(0, 0.5, n) * (sim.baro_noise_m > 0)
        self.wind = np.array([sim.wind_mps[1], sim.wind_mps[0], 0.0])  # ENU pair -> NED
        self.gust = np.zeros((n, 3))
        self.prev_att = self.state.att.copy()
        self.p_est = np.zeros((n, 3))
        self.readings: list[Reading] = []

        self.endpoints: list[MavlinkEndpoint] = []
        self.gcs: GcsLink | None = None
        self.vehicles: list[Px4Vehicle] = []
        try:
            for v in mission.vehicles:
                remote, bind = _parse_url(v.mavlink, v.id, self.opt.port_base)
                ep = MavlinkEndpoint(v.id + 1, remote, bind)
                self.endpoints.append(ep)
                px = Px4Vehicle(v.id, ep, self.origin[v.id], takeoff_alt_m=2.5)
                # MAVSDK drops a vehicle silent for ~3 wall seconds: keep >= 1 Hz wall
                px.rates[0] = max(px.rates[0], 1.0 / self.speed)
                self.vehicles.append(px)
            gcs_url = sim.gcs_mavlink if self.opt.gcs_url is None else self.opt.gcs_url
            self.gcs = GcsLink(self.vehicles, gcs_url, self.speed) if gcs_url else None
        except Exception:
            self._close_endpoints()
            raise

        self.cameras: list[_Camera] = []
        for v in mission.vehicles:
            c = v.camera
            period = 1.0 / c.rate_hz
            self.cameras.append(_Camera(vehicle=v.id, index=0, K=c.intrinsics(), width=c.width,
                                        height=c.height, mount_pitch_deg=c.effective_pitch_deg,
                                        period_s=period, next_t=period * (1 + v.id / n)))
        self.faults = check_faults(sim.faults, n)
        self._restores: list[dict[str, Any]] = []
        self.collisions: set[tuple[int, int]] = set()
        self.truth_period = 1.0 / sim.truth_rate_hz
        self._next_truth = 0.0
        self.recorder: TruthRecorder | None = None
        self._workers: list[RenderWorker] = []
        self._renderer: Renderer | None = None
        #: worker | off | the inline renderer's backend (gl/cv); a worker's once it is ready
        self.render_backend = "off"
        self._pending: dict[int, tuple[_Camera, Frame]] = {}
        self._rid = 0
        self._zenoh_session: zenoh.Session | None = None
        self._publishers: dict[tuple[int, int], zenoh.Publisher] = {}
        self._clock_pub: zenoh.Publisher | None = None
        self._control_sub: zenoh.Subscriber[None] | None = None
        self._control_queue: list[bytes] = []
        self._control_file_pos, self._control_file_next = 0, 0.0  # DIR/sim_control.jsonl
        self._control_lock = threading.Lock()
        self._alive_token: zenoh.LivelinessToken | None = None
        self._wall0: float | None = None
        self._t_run0 = 0.0
        self._run_wall_s: float | None = None  # of the last run(), for summary()
        self._run_sim_s = 0.0
        self._sp = dyn.Setpoints.idle(n)  # replaced at every control tick (the first step)
        self._agl = np.zeros(n)
        self._closed = False
        self.render_ms: list[float] = []
        try:
            self._open_outputs()
        except Exception:
            self.close()
            raise
        self._read_sensors()

    # ------------------------------------------------------------------ setup / teardown

    def _open_outputs(self) -> None:
        sim = self.mission.sim
        if self.opt.out_dir is not None:
            spawn_enu = np.column_stack([self.origin[:, 1], self.origin[:, 0], -self.origin[:, 2]])
            self.recorder = TruthRecorder(Path(self.opt.out_dir) / "truth.jsonl", {
                "mission": self.mission.name, "fleet": self.mission.fleet, "n": self.n,
                "world_seed": sim.world_seed, "physics_hz": sim.physics_hz,
                "speed_factor": self.speed, "spawn_enu": spawn_enu.round(4).tolist(),
                "body_radius_m": self.body_radius, "frame": "ENU metres, att = FRD/NED rad",
                "vehicle_frames": self.frames.record(),
            })
        backend = self.opt.render_backend or sim.render_backend
        if self.opt.out_dir is not None and backend != "off" and self.opt.render != "off":
            self.opt = replace(self.opt, frame_sinks=[*self.opt.frame_sinks,  # recording
                                                      SnapshotSink(Path(self.opt.out_dir))])
        if self.opt.render == "worker":
            if not 1 <= self.opt.render_workers <= 8:
                raise ValueError("render_workers must be in 1..8")
            self._workers = [RenderWorker(sim.world_seed, backend)
                             for _ in range(self.opt.render_workers)]
            self.render_backend = "worker"
        elif self.opt.render == "inline":
            self._renderer = create_renderer(self.world, backend)
            self.render_backend = self._renderer.backend
        elif self.opt.render == "off":
            self.render_backend = "off"
        else:
            raise ValueError(f"render must be worker, inline or off, got {self.opt.render!r}")
        if self.opt.zenoh is not None:
            settings = self.opt.zenoh.with_endpoints(listen=[self.mission.network.sim_endpoint])
            s: zenoh.Session = open_session(settings)
            self._zenoh_session = s
            for cam in self.cameras:
                key = self.keys.sim_camera(cam.vehicle, cam.index)
                self._publishers[(cam.vehicle, cam.index)] = s.declare_publisher(
                    key, congestion_control=zenoh.CongestionControl.DROP)
            self._clock_pub = s.declare_publisher(self.keys.sim_clock)
            self._control_sub = s.declare_subscriber(self.keys.sim_control, self._on_control)
            self._alive_token = s.liveliness().declare_token(self.keys.alive_sim)

    def _close_endpoints(self) -> None:
        for ep in self.endpoints:
            ep.close()
        if self.gcs is not None:
            self.gcs.close()

    def render_worker_cpu_s(self) -> float:
        """CPU seconds used so far by the render processes."""
        return sum(w.cpu_seconds() for w in self._workers)

    def render_backlog(self) -> int:
        """Frames submitted to render processes and not yet delivered."""
        return sum(w.pending for w in self._workers)

    def wait_render_ready(self, timeout_s: float = 120.0) -> bool:
        """Block until the render worker is up (True at once for inline/off rendering)."""
        deadline = time.monotonic() + timeout_s
        for w in self._workers:
            if not w.wait_ready(max(0.0, deadline - time.monotonic())):
                return False
            self.render_backend = w.backend
        return True

    def close(self) -> None:
        """Stop rendering, close sockets and Zenoh, flush the truth record and summary."""
        if self._closed:
            return
        self._closed = True
        summary = self.summary()
        if self._workers:
            summary["render_worker_cpu_s"] = self.render_worker_cpu_s()
            for w in self._workers:
                w.close()
        if self._renderer is not None:
            self._renderer.close()
        self._close_endpoints()
        if self._zenoh_session is not None:
            try:
                if self._alive_token is not None:
                    self._alive_token.undeclare()
                if self._control_sub is not None:
                    self._control_sub.undeclare()
            finally:
                self._zenoh_session.close()
        if self.recorder is not None:
            self._flush_events()
            self.recorder.event(self.t, "shutdown")
            self.recorder.close()
        if self.opt.out_dir is not None:
            path = Path(self.opt.out_dir) / "sim_summary.json"
            path.write_text(json.dumps(summary, indent=2, default=float))

    def __enter__(self) -> Simulator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ sensors

    def _read_sensors(self) -> None:
        """Sensor/estimator readings of every vehicle at the current time."""
        s = self.state
        sim = self.mission.sim
        rng = self.rng
        n = self.n
        ground = np.asarray(self.world.ground_height(s.p[:, 1], s.p[:, 0]))
        agl = -s.p[:, 2] - ground
        # PX4's own estimate: true NED from the origin (what the dynamics controls against),
        # reported in the vehicle's local frame (turned by its frame yaw)
        self.p_est = s.p - self.origin + rng.normal(0, 0.02, (n, 3))
        fr = self.frames
        internal = fr.to_local(self.p_est)
        rep = internal.copy()
        rep[:, :2] += self.offset + self.drift_vel * self.t  # the reported (faulty) one
        vel = fr.to_local(s.v + rng.normal(0, sim.velocity_noise_mps, (n, 3)))
        att_noise = np.radians(sim.attitude_noise_deg) * rng.standard_normal((n, 3))
        att = s.att + att_noise
        att[:, 2] = wrap_pi(att[:, 2] - fr.frame_yaw)
        dt_c = self.dt * self.ctrl_every
        rates = (s.att - self.prev_att) / dt_c
        rates[:, 2] = s.yaw_rate
        self.prev_att = s.att.copy()
        R = dyn.rotation_ned_body(s.att)
        f_body = np.einsum("nji,nj->ni", R, s.acc - np.array([0.0, 0.0, dyn.G]))
        tilt = np.cos(s.att[:, 0]) * np.cos(s.att[:, 1])
        rng_m = agl / np.maximum(tilt, 1e-3) + rng.normal(0, sim.range_noise_m, n)
        rng_m = np.where((rng_m > RANGE_MAX_M) | (tilt < 0.5), np.inf, np.maximum(rng_m, 0.0))
        baro = HOME_AMSL_M - s.p[:, 2] + self.baro_bias + rng.normal(0, sim.baro_noise_m, n)
        self.readings = []
        # Python floats once per array (tolist), not per element
        att_l, rates_l, rep_l, int_l = att.tolist(), rates.tolist(), rep.tolist(), \
            internal.tolist()
        vel_l, fb_l, rng_l, baro_l = vel.tolist(), f_body.tolist(), rng_m.tolist(), \
            baro.tolist()
        ground_l, og_l = np.asarray(ground, float).tolist(), s.on_ground.tolist()
        for i in range(n):
            px = self.vehicles[i]
            home_amsl = px.origin_amsl_m - px.home_local[2]
            a_i = att_l[i]
            self.readings.append(Reading(
                t=self.t, roll=a_i[0], pitch=a_i[1], yaw=a_i[2],
                rates=tuple(rates_l[i][:3]), pos=tuple(rep_l[i][:3]),
                pos_internal=tuple(int_l[i][:3]), vel=tuple(vel_l[i][:3]),
                acc_body=tuple(fb_l[i][:3]), range_m=rng_l[i], baro_amsl_m=baro_l[i],
                alt_rel_m=float(baro_l[i] - home_amsl),
                terrain_amsl_m=float(HOME_AMSL_M + ground_l[i]), on_ground=bool(og_l[i])))
        self._agl = agl

    # ------------------------------------------------------------------ stepping

    def _control_tick(self) -> None:
        cpu = self.cpu_stages
        c0 = time.thread_time()
        self._read_sensors()
        c1 = time.thread_time()
        cpu["dynamics"] += c1 - c0
        n = self.n
        sp = dyn.Setpoints.idle(n)
        for i, px in enumerate(self.vehicles):
            px.update(self.readings[i])
            kind, p, v, a, yaw, yaw_rate, rate_mode = px.setpoint()
            sp.kind[i] = kind
            sp.p[i] = p
            sp.v[i] = v
            sp.a[i] = a
            sp.yaw[i] = yaw
            sp.yaw_rate[i] = yaw_rate  # about the vertical: the same in every frame
            sp.yaw_rate_mode[i] = rate_mode
        # the vehicles' local frames -> true NED (positions relative to the origin)
        fr = self.frames
        sp.p, sp.v, sp.a = fr.to_true(sp.p), fr.to_true(sp.v), fr.to_true(sp.a)
        sp.yaw = wrap_pi(sp.yaw + fr.frame_yaw)
        self._sp = sp
        c2 = time.thread_time()
        self._check_collisions()
        self._run_faults()
        c3 = time.thread_time()
        for i, px in enumerate(self.vehicles):
            if px.alive and not self.endpoints[i].cut:
                px.stream(self.t)
        if self.gcs is not None:
            self.gcs.tick(self.t)  # reads the events: before they are flushed
        c4 = time.thread_time()
        cpu["mavlink"] += (c2 - c1) + (c4 - c3)
        self._flush_events()
        c5 = time.thread_time()
        self._capture_cameras()
        c6 = time.thread_time()
        cpu["render"] += c6 - c5
        if self.t >= self._next_truth:
            self._next_truth += self.truth_period
            if self._next_truth <= self.t:
                self._next_truth = self.t + self.truth_period
            self._record_truth()
        cpu["truth"] += (c3 - c2) + (c5 - c4) + (time.thread_time() - c6)

    def _physics_step(self) -> None:
        s = self.state
        if self.steps % self.ctrl_every == 0:
            self._control_tick()
        c0 = time.thread_time()
        sim = self.mission.sim
        if sim.gust_mps > 0:
            tau = 2.0
            self.gust += -self.gust / tau * self.dt + sim.gust_mps * math.sqrt(
                2 * self.dt / tau) * self.rng.standard_normal((self.n, 3)) * [1, 1, 0.3]
        ground_ned = -np.asarray(self.world.ground_height(s.p[:, 1], s.p[:, 0]))
        vz_before = s.v[:, 2].copy()
        was_ground = s.on_ground.copy()
        dyn.step(s, self._sp, self.prm, self.dt, self.p_est, ground_ned, self.wind + self.gust,
                 self.alive)
        self.t += self.dt
        self.steps += 1
        hit = s.on_ground & ~was_ground & (vz_before > IMPACT_MPS)
        for i in np.nonzero(hit)[0]:
            self._event("ground_collision", vehicle=int(i), speed_mps=round(float(vz_before[i]), 3))
        self.cpu_stages["dynamics"] += time.thread_time() - c0

    def advance(self, sim_seconds: float, poll: bool = True) -> None:
        """Step ``sim_seconds`` of simulation as fast as possible, polling I/O between
        control ticks (tests and benchmarks)."""
        for _ in range(max(0, int(round(sim_seconds / self.dt)))):
            self._physics_step()
            if poll and self.steps % self.ctrl_every == 0:
                self.poll_io()

    def run(self, stop: threading.Event | None = None, duration_s: float | None = None,
            on_status: Callable[[dict[str, Any]], None] | None = None,
            status_every_s: float = 10.0) -> dict[str, float]:
        """Real-time loop (times the speed factor) until ``stop`` is set or ``duration_s``
        simulated seconds have passed. ``on_status`` gets a small dict every
        ``status_every_s`` wall seconds. Returns ``{"sim_s", "wall_s", "rtf", "cpu_s"}``
        of this run (``cpu_s``: this process; render workers: :meth:`render_worker_cpu_s`).
        """
        stop = stop or threading.Event()
        next_status = time.monotonic() + status_every_s
        wall0 = time.monotonic()
        self._wall0 = wall0
        self._t_run0 = t0 = self.t
        cpu0 = time.process_time()
        next_clock = 0.0
        # select() waits on anything with a fileno(): MAVLink sockets and render pipes
        socks: list[socket.socket | RenderWorker] = [ep.sock for ep in self.endpoints]
        socks.extend(self._workers)
        lag_resets = 0
        while not stop.is_set():
            if duration_s is not None and self.t - t0 >= duration_s:
                break
            now = time.monotonic()
            target = t0 + (now - wall0) * self.speed
            if target - self.t > 0.25:  # cannot keep up: slip the schedule (RTF < speed)
                lag_resets += 1
                wall0 += (target - self.t - 0.25) / self.speed
                target = self.t + 0.25
            batch = 0
            while self.t + self.dt <= target and batch < 40:
                self._physics_step()
                batch += 1
                if self.steps % self.ctrl_every == 0:
                    self.poll_io()
            self.poll_io()
            if now >= next_clock:
                next_clock = now + 1.0 / CLOCK_HZ
                self._publish_clock(now)
            if on_status is not None and now >= next_status:
                next_status = now + status_every_s
                on_status({"t": round(self.t, 2), "rtf": round(self.achieved_rtf, 3),
                           "frames": self.counters["frames"], "lag_resets": lag_resets,
                           "render_overruns": self.counters.get("render_overrun", 0)})
            wait = (self.t + self.dt - t0) / self.speed + wall0 - time.monotonic()
            if wait > 0:
                try:
                    select.select(socks, [], [], wait)
                except (OSError, ValueError):
                    time.sleep(wait)
        self.counters["lag_resets"] += lag_resets
        self.counters["run_cpu_s_x1000"] += int(1000 * (time.process_time() - cpu0))
        self._run_wall_s = time.monotonic() - self._wall0
        self._run_sim_s = self.t - t0
        return {"sim_s": self._run_sim_s, "wall_s": self._run_wall_s,
                "rtf": self._run_sim_s / self._run_wall_s if self._run_wall_s > 0 else 0.0,
                "cpu_s": time.process_time() - cpu0}

    @property
    def agl_m(self) -> np.ndarray:
        """``(N,)`` true heights above the terrain (m) at the last control tick (truth)."""
        return self._agl.copy()

    @property
    def achieved_rtf(self) -> float:
        """Simulated seconds per wall second of the last/current :meth:`run`."""
        if self._wall0 is None:
            return 0.0
        wall = time.monotonic() - self._wall0
        return (self.t - self._t_run0) / wall if wall > 0 else 0.0

    # ------------------------------------------------------------------ I/O

    def poll_io(self) -> None:
        """Receive MAVLink, apply control messages, collect rendered frames."""
        c0 = time.thread_time()
        for i, ep in enumerate(self.endpoints):
            msgs = ep.poll()
            px = self.vehicles[i]
            for m in msgs:
                px.handle(m, self.t)
            if msgs:
                # answer mode/arming changes without waiting for the next control tick
                px.stream(self.t)
        if self.gcs is not None:
            self.gcs.poll(self.t)
        if self._control_queue:
            with self._control_lock:
                queue, self._control_queue = self._control_queue, []
            for raw in queue:
                self._apply_control(raw)
        c1 = time.thread_time()
        self.cpu_stages["mavlink"] += c1 - c0
        for w in self._workers:
            for rid, img in w.results():
                item = self._pending.pop(rid, None)
                if item is not None:
                    cam, meta = item
                    self._deliver(cam, meta, img)
        self.cpu_stages["render"] += time.thread_time() - c1

    def _on_control(self, sample: zenoh.Sample) -> None:
        """Zenoh callback (a Zenoh thread): queue the payload for :meth:`poll_io`."""
        with self._control_lock:
            if len(self._control_queue) < 1000:
                self._control_queue.append(bytes(sample.payload.to_bytes()))

    def _apply_control(self, raw: bytes) -> None:
        try:
            msg = json.loads(raw.decode("utf-8"))
            if not isinstance(msg, dict):
                raise ValueError("not an object")
            fault = check_faults(({**msg, "at_s": 0.0},), self.n)[0]
        except (ValueError, UnicodeDecodeError) as exc:
            self.control_rejects.add("sim_control", "schema")
            self._event("control_rejected", reason=str(exc)[:200])
            return
        self.apply_fault(fault)

    def apply_fault(self, fault: dict[str, Any]) -> None:
        """Apply one fault now: kill, freeze_camera, drop_camera, cut_link, restore_*."""
        kind, v = fault["kind"], fault["vehicle"]
        cam = next((c for c in self.cameras if c.vehicle == v and c.index == fault["camera"]),
                   None)
        if kind == "kill":
            self.alive[v] = False
            self.vehicles[v].kill()
        elif kind == "freeze_camera" and cam is not None:
            cam.frozen = True
        elif kind == "drop_camera" and cam is not None:
            cam.dropped = True
        elif kind == "restore_camera" and cam is not None:
            cam.frozen = cam.dropped = False
        elif kind == "cut_link":
            self.endpoints[v].cut = True
        elif kind == "restore_link":
            self.endpoints[v].cut = False
        elif kind == "clock_step":
            self.frames.step_clock(v, self.t, fault["step_s"])
            self._event("clock_step", vehicle=v, step_s=fault["step_s"])
        self._event("fault", fault=kind, vehicle=v, camera=fault["camera"])
        if fault.get("duration_s") and kind in ("freeze_camera", "drop_camera", "cut_link"):
            undo = "restore_link" if kind == "cut_link" else "restore_camera"
            self._restores.append({"kind": undo, "vehicle": v, "camera": fault["camera"],
                                   "at_s": self.t + fault["duration_s"], "duration_s": None})

    def _poll_control_file(self) -> None:
        """Lines appended to ``DIR/sim_control.jsonl`` (the launcher's ``--fault``,
        ``deploy.faults``): the same messages as ``sim_control``, checked and applied on
        arrival (every 0.2 s of simulated time)."""
        if self.opt.out_dir is None or self.t < self._control_file_next:
            return
        self._control_file_next = self.t + 0.2
        try:
            with open(Path(self.opt.out_dir) / "sim_control.jsonl", "rb") as fh:
                fh.seek(self._control_file_pos)
                data = fh.read()
        except OSError:
            return
        cut = data.rfind(b"\n") + 1
        self._control_file_pos += cut
        for line in data[:cut].splitlines():
            if line.strip():
                self._apply_control(line)

    def _run_faults(self) -> None:
        self._poll_control_file()
        while self.faults and self.faults[0]["at_s"] <= self.t:
            self.apply_fault(self.faults.pop(0))
        due = [f for f in self._restores if f["at_s"] <= self.t]
        if due:
            self._restores = [f for f in self._restores if f["at_s"] > self.t]
            for f in due:
                self.apply_fault(f)

    def _capture_cameras(self) -> None:
        s = self.state
        for cam in self.cameras:
            if self.t < cam.next_t:
                continue
            cam.next_t += cam.period_s
            if cam.next_t <= self.t:
                cam.next_t = self.t + cam.period_s
            i = cam.vehicle
            if cam.dropped or not self.alive[i] or self.render_backend == "off" and \
                    not self.opt.frame_sinks and self._zenoh_session is None:
                continue
            r = self.readings[i]
            lever_ned = dyn.rotation_ned_body(s.att[i:i + 1])[0] @ [0, 0, -CAMERA_ABOVE_FEET_M]
            p_cam = s.p[i] + lever_ned
            pos_enu = np.array([p_cam[1], p_cam[0], -p_cam[2]])
            c, R = camera_pose_from_vehicle(pos_enu, s.att[i, 0], s.att[i, 1], s.att[i, 2],
                                            cam.mount_pitch_deg)
            stamp_us = max(0, int(round(self.frames.vehicle_time_s(i, self.t) * 1e6)))
            meta = Frame(vehicle_id=i, camera_id=cam.index, stamp_us=stamp_us,
                         image=np.zeros((0, 0), np.uint8), K=cam.K, roll_rad=r.roll,
                         pitch_rad=r.pitch, yaw_rad=r.yaw, mount_pitch_deg=cam.mount_pitch_deg,
                         sequence=cam.seq)
            cam.seq += 1
            if cam.frozen and cam.last_image is not None:
                self._deliver(cam, meta, cam.last_image)
            elif self._workers:
                ready = [w for w in self._workers if w.ready]
                if not ready:
                    self.counters["camera_not_ready"] += 1
                    continue
                worker = min(ready, key=lambda w: w.pending)
                self.render_backend = worker.backend
                if worker.pending >= 2:  # it is behind: drop this frame, never queue up lag
                    self.counters["render_overrun"] += 1
                    continue
                self._rid += 1
                self._pending[self._rid] = (cam, meta)
                worker.submit(self._rid, c, R, cam.K, cam.width, cam.height)
            elif self._renderer is not None:
                t0 = time.perf_counter()
                img = self._renderer.render(c, R, cam.K, cam.width, cam.height)
                self.render_ms.append(1000 * (time.perf_counter() - t0))
                self._deliver(cam, meta, img.tobytes())

    def _deliver(self, cam: _Camera, meta: Frame, img: bytes) -> None:
        cam.last_image = img
        image = np.frombuffer(img, np.uint8).reshape(cam.height, cam.width)
        frame = Frame(vehicle_id=meta.vehicle_id, camera_id=meta.camera_id,
                      stamp_us=meta.stamp_us, image=image, K=meta.K, roll_rad=meta.roll_rad,
                      pitch_rad=meta.pitch_rad, yaw_rad=meta.yaw_rad,
                      mount_pitch_deg=meta.mount_pitch_deg, sequence=meta.sequence)
        cam.published += 1
        self.counters["frames"] += 1
        for sink in self.opt.frame_sinks:
            sink(frame)
        pub = self._publishers.get((cam.vehicle, cam.index))
        if pub is not None:
            pub.put(encode_frame(frame))

    def _publish_clock(self, now: float) -> None:
        if self._clock_pub is not None:
            # each vehicle computer's clock error rides along (only its own agent reads it)
            err_us = (self.frames.clock_error_s(self.t) * 1e6).round().astype(int).tolist()
            self._clock_pub.put(encode_clock(int(self.t * 1e6), self.achieved_rtf, self.speed,
                                             err_us))

    # ------------------------------------------------------------------ truth and events

    def _event(self, name: str, **data: Any) -> None:
        self.counters[f"event:{name}"] += 1
        if self.recorder is not None:
            self.recorder.event(self.t, name, **data)

    def _flush_events(self) -> None:
        for px in self.vehicles:
            if px.events:
                for e in px.events:
                    if self.recorder is not None:
                        self.recorder.event(e.pop("t"), e.pop("event"), **e)
                px.events.clear()

    def _check_collisions(self) -> None:
        p = self.state.p
        d = np.linalg.norm(p[:, None, :] - p[None, :, :], axis=-1)
        close = np.argwhere(np.triu(d < 2 * self.body_radius, 1))
        now = {(int(i), int(j)) for i, j in close}
        for i, j in sorted(now - self.collisions):
            self._event("vehicle_collision", vehicles=[i, j], distance_m=round(float(d[i, j]), 3))
        self.collisions = now

    def _record_truth(self) -> None:
        if self.recorder is None:
            return
        s = self.state
        self.recorder.state(
            self.t, np.column_stack([s.p[:, 1], s.p[:, 0], -s.p[:, 2]]),
            np.column_stack([s.v[:, 1], s.v[:, 0], -s.v[:, 2]]), s.att, self._agl,
            [px.armed for px in self.vehicles], list(self.alive),
            [_mode(px) for px in self.vehicles])

    def truth_positions_enu(self) -> np.ndarray:
        """``(N, 3)`` true ENU positions (for tests and benchmarks, never sent to agents)."""
        s = self.state
        return np.column_stack([s.p[:, 1], s.p[:, 0], -s.p[:, 2]])

    def summary(self) -> dict[str, Any]:
        """JSON-ready run summary (``sim_summary.json``): time, steps, speed, achieved RTF of
        the last :meth:`run` (None before one), counters, MAVLink rejects and bytes per
        vehicle, control rejects, frames per camera."""
        wall = self._run_wall_s
        return {
            "sim_time_s": round(self.t, 4), "steps": self.steps, "speed_factor": self.speed,
            "achieved_rtf": round(self._run_sim_s / wall, 4) if wall else None,
            "render_backend": self.render_backend, "counters": dict(self.counters),
            "mavlink": [{"vehicle": i, "rejects": dict(px.rejects),
                         "bad_packets": self.endpoints[i].bad_packets,
                         "rx_bytes": self.endpoints[i].rx_bytes,
                         "tx_bytes": self.endpoints[i].tx_bytes}
                        for i, px in enumerate(self.vehicles)],
            "control_rejects": self.control_rejects.snapshot(),
            "frames_per_camera": [c.published for c in self.cameras],
            "cpu_stages_s": {k: round(v, 3) for k, v in sorted(self.cpu_stages.items())},
            "cpu_process_s": round(time.process_time(), 3),
            "gcs": self.gcs.summary() if self.gcs is not None else None,
        }


def _vec3(a: np.ndarray) -> tuple[float, float, float]:
    """The first three entries of ``a`` as Python floats."""
    return float(a[0]), float(a[1]), float(a[2])


def _mode(px: Px4Vehicle) -> str:
    """The truth record's mode of a vehicle: its PX4 mode name, or ``DEAD``."""
    return mode_name(px.mode) if px.alive else "DEAD"
