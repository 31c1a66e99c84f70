"""The autopilot seam: an :class:`Autopilot` protocol and its MAVSDK 4.x implementation.

The agent core decides *what* the vehicle should do (a :class:`agent.types.Setpoint`:
idle, take off, body-frame velocity with altitude/heading hold, land); the autopilot shell
makes PX4 do it and reports a :class:`agent.types.Telemetry` snapshot.

MAVSDK 4.x is a native (ctypes) binding: ``Mavsdk(Configuration...)``,
``add_any_connection(url)``, ``first_autopilot(timeout_s)``, per-system plugins from
``mavsdk.asyncio``. **Telemetry is polled**, once per control tick: MAVSDK's native side
keeps the newest value of every stream it parses, and the plugins' plain getters read it
(a few microseconds each). A subscription instead costs, per message, a native thread taking
the GIL, a ``call_soon_threadsafe`` wake-up of the loop, a queue and a generator step
(issue 11: the autopilot link was the agent's largest CPU stage after vision). The one
subscription left is the distance sensor's, whose messages carry no time stamp: its callback
stamps the reading so a sensor gone silent falls back to the barometer. Setpoints and the
other non-blocking calls go to the plugin directly (the ``mavsdk.asyncio`` wrappers send
every call through a thread-pool executor); actions that wait for an acknowledgement
(arm, takeoff, land, offboard start/stop) stay awaited.

Streams read: attitude (Euler), velocity NED (the autopilot's own estimate), distance sensor
(altitude above ground; the ALTITUDE message's relative altitude as fallback), in-air,
armed, health, flight mode, connection state; the vehicle is asked for those at the rates
the agent uses and to stop the ones it never reads (:attr:`MavsdkAutopilot.STREAM_RATES_HZ`).
**No horizontal position is read.**

PX4 leaving offboard for a mode the agent did not ask for (an operator's Hold or Land from a
ground-control station, or PX4's own failsafe) is logged and counted (``px4_mode:<MODE>``);
the agent then follows PX4: it keeps streaming setpoints (so the operator can hand back
with OFFBOARD) but never re-enters offboard itself.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import mavsdk
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.offboard import OffboardAsync, VelocityBodyYawspeed
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
from mavsdk.plugins.telemetry import Telemetry as _SyncTelemetry

from agent.types import Mode, Setpoint, Telemetry


class Autopilot(Protocol):
    """What the agent shell needs from a flight controller."""

    @property
    def url(self) -> str:
        """Where the vehicle is reached (for the logs), e.g. ``udpin://0.0.0.0:14540``."""
        ...

    async def connect(self, timeout_s: float) -> None:
        """Open the link and wait for the vehicle (raises TimeoutError)."""
        ...

    def telemetry(self) -> Telemetry:
        """The newest telemetry snapshot (never blocks)."""
        ...

    async def apply(self, setpoint: Setpoint) -> None:
        """Make the vehicle follow ``setpoint``; called at the control rate (>= 10 Hz)."""
        ...

    async def close(self) -> None:
        """Stop following the vehicle and release the link."""
        ...


@dataclass
class TelemetryState:
    """Mutable newest values (written by :meth:`MavsdkAutopilot.poll` on the asyncio thread;
    the range and its stamp by the distance-sensor callback)."""

    connected: bool = False
    healthy: bool = False
    armed: bool = False
    in_air: bool = False
    range_m: float = float("nan")
    range_stamp: float = 0.0
    baro_rel_m: float = float("nan")
    velocity_ned: tuple[float, float, float] = (0.0, 0.0, 0.0)
    roll_rad: float = 0.0
    pitch_rad: float = 0.0
    yaw_rad: float = 0.0
    updates: int = 0
    takeover: str = ""  # PX4 mode that took over from the agent's offboard ("" : none)
    stamp_us: int = 0  # the vehicle's time stamp of the newest ATTITUDE (µs; 0: none yet)

    def snapshot(self, now: float) -> Telemetry:
        """The telemetry at monotonic time ``now`` (s): the rangefinder altitude while it is
        fresh (< 1 s old), else the barometric relative altitude."""
        alt = self.range_m if now - self.range_stamp < 1.0 and math.isfinite(self.range_m) \
            else self.baro_rel_m
        return Telemetry(connected=self.connected, healthy=self.healthy, armed=self.armed,
                         in_air=self.in_air, altitude_m=alt, velocity_ned_mps=self.velocity_ned,
                         roll_rad=self.roll_rad, pitch_rad=self.pitch_rad, yaw_rad=self.yaw_rad,
                         px4_takeover=self.takeover, stamp_us=self.stamp_us)


class MavsdkAutopilot:
    """PX4 through MAVSDK 4.x. ``url`` e.g. ``udpin://0.0.0.0:14540`` or
    ``serial:///dev/ttyACM0:921600``. ``log`` receives one line per notable event."""

    def __init__(self, url: str, *, takeoff_altitude_m: float = 3.0,
                 log: Callable[[str], None] | None = None) -> None:
        self.url = url
        self.takeoff_altitude_m = float(takeoff_altitude_m)
        self.state = TelemetryState()
        self._log = log or (lambda s: None)
        self._tasks: list[asyncio.Task[Any]] = []
        self._mavsdk: Mavsdk | None = None
        self._system: Any = None  # mavsdk.asyncio System, set by connect()
        self._action: ActionAsync | None = None
        self._offboard: OffboardAsync | None = None
        self._telemetry: TelemetryAsync | None = None
        self._tel: _SyncTelemetry | None = None  # the plugin's getters (poll)
        self._mode = Mode.IDLE
        self._offboard_on = False
        self._last_attempt = 0.0
        self._was_connected = False
        self.flight_mode = "UNKNOWN"  # PX4's, as MAVSDK names it (HOLD, OFFBOARD, ...)
        self._taken_over = False  # PX4 left the agent's offboard for another mode
        self.setpoints_sent = 0
        self.errors: dict[str, int] = {}

    # ---------------------------------------------------------------- connection
    async def connect(self, timeout_s: float = 30.0) -> None:
        """Open the MAVLink connection, set the stream rates and start the distance-sensor
        task; raises TimeoutError when no autopilot shows up within ``timeout_s``."""

        def quiet(level: Any, message: str, file: Any, line: int) -> bool:
            if getattr(level, "name", "") in ("WARN", "ERR", "ERROR", "WARNING"):
                self._log(f"mavsdk {level.name}: {message}")
            return True

        with contextlib.suppress(Exception):
            mavsdk.log_subscribe(quiet)
        self._mavsdk = sdk = Mavsdk(Configuration.create_with_component_type(
            ComponentType.GROUND_STATION))
        await sdk.add_any_connection(self.url)
        system = await sdk.first_autopilot(timeout_s)
        if system is None:
            raise TimeoutError(f"no autopilot on {self.url} within {timeout_s:g} s")
        self._system = system
        self._action = action = ActionAsync(system)
        self._offboard = OffboardAsync(system)
        self._telemetry = tel = TelemetryAsync(system)
        self._tel = tel._plugin
        self.state.connected = True
        self._was_connected = True
        with contextlib.suppress(Exception):
            await action.set_takeoff_altitude(self.takeoff_altitude_m)
        await self._set_stream_rates(tel)
        self._tasks = [
            asyncio.create_task(self._follow(tel.subscribe_distance_sensor(), self._on_range)),
        ]
        self.poll()
        self._log(f"autopilot connected on {self.url}")

    #: stream rates asked of the vehicle (Hz; -1: stop the stream): the control loop polls
    #: at 10 Hz; PX4 streams attitude and positions at 30-50 Hz by default, and every
    #: message costs MAVSDK parsing here and sending on the vehicle. Velocity NED comes
    #: from GLOBAL_POSITION_INT (``position``), attitude from ATTITUDE; the quaternion, the
    #: local position and the battery are never read; the barometric altitude is only the
    #: rangefinder's fallback.
    STREAM_RATES_HZ = {"attitude_euler": 10.0, "attitude_quaternion": -1.0,
                       "position_velocity_ned": -1.0, "position": 10.0,
                       "distance_sensor": 5.0, "altitude": 2.0, "in_air": 2.0,
                       "battery": -1.0}

    async def _set_stream_rates(self, tel: TelemetryAsync) -> None:
        """Ask for :attr:`STREAM_RATES_HZ` (SET_MESSAGE_INTERVAL); a vehicle that refuses
        keeps its defaults (counted in ``errors``)."""
        for name, hz in self.STREAM_RATES_HZ.items():
            try:
                await asyncio.wait_for(getattr(tel, f"set_rate_{name}")(hz), 3.0)
            except Exception:  # an old or refusing autopilot: its own rates stay
                self._count(f"set_rate:{name}")

    async def _follow(self, gen: Any, handler: Callable[[Any], None]) -> None:
        """Consume one telemetry stream (the only subscription to it) into the state."""
        try:
            async for item in gen:
                try:
                    handler(item)
                    self.state.updates += 1
                except (TypeError, ValueError, AttributeError) as exc:
                    self._count(f"telemetry:{type(exc).__name__}")
        except asyncio.CancelledError:
            raise
        except Exception as exc:  # a stream that dies is logged, the others continue
            self._log(f"telemetry stream ended: {type(exc).__name__}: {exc}")
        finally:
            with contextlib.suppress(Exception):
                await gen.aclose()

    def poll(self) -> None:
        """Read the newest telemetry from MAVSDK's cache into :attr:`state` (a few ctypes
        getter calls; module docstring). Never blocks; a getter that fails is counted."""
        tel, system = self._tel, self._system
        if tel is None or system is None:
            return
        try:
            self._on_connected(system._system.is_connected())
            e = tel.attitude_euler()
            self.state.roll_rad = math.radians(e.roll_deg)
            self.state.pitch_rad = math.radians(e.pitch_deg)
            self.state.yaw_rad = math.radians(e.yaw_deg)
            self.state.stamp_us = int(e.timestamp_us)
            v = tel.velocity_ned()
            vel = (float(v.north_m_s), float(v.east_m_s), float(v.down_m_s))
            if all(math.isfinite(x) for x in vel):
                self.state.velocity_ned = vel
            r = float(tel.altitude().altitude_relative_m)
            if math.isfinite(r):
                self.state.baro_rel_m = r
            self.state.in_air = bool(tel.in_air())
            self.state.armed = bool(tel.armed())
            self._on_flight_mode(tel.flight_mode())
            h = tel.health()
            # no local/global position requirement: this agent never uses position
            self.state.healthy = bool(h.is_gyrometer_calibration_ok
                                      and h.is_accelerometer_calibration_ok and h.is_armable)
            self.state.updates += 1
        except (TypeError, ValueError, AttributeError, OSError) as exc:
            self._count(f"telemetry:{type(exc).__name__}")

    def _on_connected(self, c: bool) -> None:
        c = bool(c)
        if c != self.state.connected:
            self._log(f"MAVLink {'reconnected' if c else 'lost (PX4 holds on its own)'}")
        self.state.connected = c
        if not c:
            self._offboard_on = False  # PX4 left offboard when setpoints stopped

    def _on_range(self, d: Any) -> None:
        r = float(d.current_distance_m)
        if math.isfinite(r):
            self.state.range_m = r
            self.state.range_stamp = time.monotonic()

    def _on_flight_mode(self, m: Any) -> None:
        name = str(getattr(m, "name", m))
        if name == self.flight_mode:
            return
        if self._offboard_on and self.flight_mode == "OFFBOARD":
            self._taken_over = True
            self.state.takeover = name
            self._count(f"px4_mode:{name}")
            self._log(f"PX4 left offboard for {name} (operator or failsafe): following PX4, "
                      "offboard is not re-entered by the agent")
        elif name == "OFFBOARD" and self._taken_over:
            self._taken_over = False
            self.state.takeover = ""
            self._log("PX4 back in offboard (handed back): following the agent's setpoints")
        self.flight_mode = name

    def telemetry(self) -> Telemetry:
        """The newest telemetry snapshot, polled now (never blocks)."""
        self.poll()
        return self.state.snapshot(time.monotonic())

    def _count(self, what: str) -> None:
        self.errors[what] = self.errors.get(what, 0) + 1

    # ---------------------------------------------------------------- commands
    async def apply(self, sp: Setpoint) -> None:
        """Follow ``sp``. Mode changes issue MAVSDK actions once (retried after 2 s if they
        failed); VELOCITY streams a body-frame setpoint and (re)enters offboard."""
        action, offboard = self._action, self._offboard
        if self._system is None or action is None or offboard is None or \
                not self.state.connected:
            return
        now = time.monotonic()
        changed = sp.mode != self._mode
        retry = now - self._last_attempt >= 2.0
        try:
            if sp.mode == Mode.TAKEOFF:
                if (changed or (retry and not self.state.in_air)):
                    self._last_attempt = now
                    self._mode = sp.mode
                    if not self.state.armed:
                        await action.arm()
                        self._log("armed")
                    await action.takeoff()
                    self._log(f"takeoff to {self.takeoff_altitude_m:g} m")
            elif sp.mode == Mode.VELOCITY:
                self._mode = sp.mode
                vb = VelocityBodyYawspeed(sp.forward_mps, sp.right_mps, sp.down_mps,
                                          sp.yawspeed_dps)
                # non-blocking (MAVSDK stores it and sends one message): no executor hop
                offboard._plugin.set_velocity_body(vb)
                self.setpoints_sent += 1
                if not self._offboard_on and (changed or retry):
                    self._last_attempt = now
                    await offboard.start()
                    self._offboard_on = True
                    self._log("offboard started (body-frame velocity)")
            elif sp.mode == Mode.LAND:
                if changed or (now - self._last_attempt >= 5.0 and self.state.in_air):
                    self._last_attempt = now
                    self._mode = sp.mode
                    if self._offboard_on:
                        # cleared first: PX4 leaving offboard now is the agent's own doing,
                        # not an operator's takeover (a poll may run while this awaits)
                        self._offboard_on = False
                        with contextlib.suppress(Exception):
                            await offboard.stop()
                    await action.land()
                    self._log("land")
            else:
                self._mode = sp.mode
        except Exception as exc:  # MAVSDK raises ActionError/OffboardError with a result
            name = getattr(getattr(exc, "result", None), "name", type(exc).__name__)
            self._count(f"{sp.mode.value}:{name}")
            self._log(f"{sp.mode.value} failed: {name}: {exc}")

    async def close(self) -> None:
        """Cancel the stream tasks and destroy the MAVSDK plugins and instance."""
        for t in self._tasks:
            t.cancel()
        for t in self._tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await t
        self._tasks.clear()
        for plugin in (self._offboard, self._action, self._telemetry):
            if plugin is not None:
                with contextlib.suppress(Exception):
                    plugin._plugin.destroy()
        if self._mavsdk is not None:
            with contextlib.suppress(Exception):
                self._mavsdk.destroy()
            self._mavsdk = None
