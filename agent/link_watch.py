"""Is the autopilot link alive? Pure (time in): MAVSDK's connection flag plus telemetry
freshness.

MAVSDK declares a vehicle disconnected only after its heartbeat timeout (3 s, not
configurable from the binding), and its telemetry getters keep returning the last values
they parsed meanwhile. Counting the agent's reconnect grace from that declaration put the
``mavlink_lost`` failsafe 4.5-5.2 s after a cut (issue 18's campaign), and the agent's
odometry integrated the frozen velocity the whole time: its neighbour tracks moved with
a vehicle that PX4 had stopped.

So the watch also reads the vehicle's own time stamp of its newest attitude message
(``Telemetry.stamp_us``: PX4's ``time_boot_ms`` of ATTITUDE, streamed at 10 Hz). When
that stamp has not changed for ``stale_s`` of the agent's clock, the telemetry is stale: the
link counts as down *since the last fresh message*, and the velocity is reported as
unknown (PX4 stops on its own after ``COM_OF_LOSS_T``, 1 s by default, without
setpoints). An autopilot that never stamps its attitude (stamp 0) is judged by the
connection flag alone. The agent's clock is the simulator's in simulation, so a stalled
simulator stops this clock too and is not taken for a lost link.

When fresh telemetry returns, ``blind_s`` says for how long the own motion went
unmeasured: the agent widens its neighbour tracks by what it may have moved meanwhile
(``agent.fusion.NeighbourTrack.own_motion_unknown``), so the next fixes re-anchor them
(the campaign found a 5 s cut leaving the tracks ~0.5 m off: the team settled at 8 % true
error while its own figure read 4.6 %).
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class LinkState:
    """One tick's verdict: ``down`` (no connection, or stale telemetry), since when
    (``down_since_s``, the agent's clock, s; None while up) and whether the telemetry's
    values are stale (``stale``: do not integrate its velocity)."""

    down: bool
    down_since_s: float | None
    stale: bool
    #: on the tick fresh telemetry returns after stale telemetry: how long (s) since the
    #: last fresh message before the gap, the time the own motion went unmeasured (PX4
    #: flew on, then braked and held, none of it in the odometry); else 0
    blind_s: float = 0.0


class LinkWatch:
    """Follows the autopilot link tick by tick (:meth:`update`)."""

    def __init__(self, stale_s: float = 1.0) -> None:
        self.stale_s = float(stale_s)
        self._stamp_us = 0
        self._fresh_s: float | None = None  # agent time the stamp last changed
        self._disconnected_since_s: float | None = None
        self._was_stale = False
        self._updated = False

    @property
    def started(self) -> bool:
        """Whether any update came yet."""
        return self._updated

    def shift(self, dt_s: float) -> None:
        """The agent's clock stepped by ``dt_s`` (s): the times kept move with it."""
        if self._fresh_s is not None:
            self._fresh_s += dt_s
        if self._disconnected_since_s is not None:
            self._disconnected_since_s += dt_s

    def update(self, t_s: float, connected: bool, stamp_us: int = 0) -> LinkState:
        """The link at agent time ``t_s`` (s) given MAVSDK's connection flag and the
        vehicle's attitude stamp (µs of its own clock; 0: not reported)."""
        blind, self._updated = 0.0, True
        if stamp_us and stamp_us != self._stamp_us:
            if self._was_stale and self._fresh_s is not None:
                blind = t_s - self._fresh_s
            self._stamp_us, self._fresh_s = int(stamp_us), t_s
        stale = (self._stamp_us != 0 and self._fresh_s is not None
                 and t_s - self._fresh_s > self.stale_s)
        self._was_stale = stale
        if not connected:
            if self._disconnected_since_s is None:
                self._disconnected_since_s = t_s
        else:
            self._disconnected_since_s = None
        since = [s for s in (self._disconnected_since_s, self._fresh_s if stale else None)
                 if s is not None]
        if not since:
            return LinkState(False, None, False, blind)
        return LinkState(True, min(since), stale or not connected, blind)
