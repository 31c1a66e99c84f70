"""The ground-control link of the simulated vehicles (PX4 SITL's GCS MAVLink instance).

PX4 SITL streams every vehicle to a ground-control station on UDP 14550 next to the
offboard-API port 14540 + i; QGroundControl and MAVProxy attach there and tell the
vehicles apart by system id. :class:`GcsLink` does the same for all vehicles of one
simulator over **one** UDP socket (so a GCS's replies always come back to it, whichever
vehicle it addresses): per vehicle a MAVLink 2 encoder with that vehicle's system id, the
GCS stream profile (:data:`GCS_RATES_HZ`: HEARTBEAT with PX4 custom modes, SYS_STATUS,
ATTITUDE, ALTITUDE, LOCAL_POSITION_NED, GLOBAL_POSITION_INT, EXTENDED_SYS_STATE,
BATTERY_STATUS, VFR_HUD, HOME_POSITION) and STATUSTEXT for the vehicle's events.

Inbound messages go to the addressed vehicle's :class:`sim_bridge.px4.Px4Vehicle` exactly
as offboard-link messages do (``target_system`` 0 addresses all), so an operator's mode
change, arm/disarm, land or parameter read is obeyed the way PX4 obeys it and answered on
this link: a HOLD (AUTO_LOITER) taken from the GCS leaves offboard and the vehicle holds
where it is; the offboard link's HEARTBEAT shows the new mode at once, which is how the
agent learns of it. SET_MESSAGE_INTERVAL sets this link's rates; MISSION_REQUEST_LIST is
answered with an empty mission; MAVFTP requests are refused (NAK), so a GCS falls back to
PARAM_REQUEST_LIST at once. Positions are what the simulated PX4 reports (with the
simulated report error), for display on the GCS only: agents never connect to this link.
Times are simulation seconds.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Sequence
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from sim_bridge.px4 import MavlinkEndpoint, Px4Vehicle

#: default GCS endpoint (the GCS listens here, as QGroundControl and MAVProxy do)
DEFAULT_GCS_URL = "udpin://0.0.0.0:14550"

#: GCS stream profile (Hz of simulation time), roughly PX4's "normal" MAVLink mode
GCS_RATES_HZ: dict[int, float] = {
    mavlink.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    mavlink.MAVLINK_MSG_ID_ATTITUDE: 5.0,
    mavlink.MAVLINK_MSG_ID_ALTITUDE: 1.0,
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 1.0,
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 2.0,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0,
    mavlink.MAVLINK_MSG_ID_BATTERY_STATUS: 0.5,
    mavlink.MAVLINK_MSG_ID_VFR_HUD: 2.0,
    mavlink.MAVLINK_MSG_ID_HOME_POSITION: 0.2,
}

_SEVERITY = {"killed": mavlink.MAV_SEVERITY_CRITICAL,
             "offboard_lost": mavlink.MAV_SEVERITY_WARNING}


def parse_gcs_url(url: str) -> tuple[tuple[str, int] | None, tuple[str, int]]:
    """GCS-side URL -> ``(remote to send to, local bind)`` of the simulator's socket.

    ``udpin://HOST:PORT``: the GCS listens there (QGroundControl, ``mavproxy.py
    --master=udpin:...``), the simulator sends to it (0.0.0.0 means loopback) from an
    ephemeral port. ``udpout://HOST:PORT``: the GCS sends to us; we bind HOST:PORT.
    Raises ValueError for anything else.
    """
    scheme, sep, rest = url.partition("://")
    host, _, port_s = rest.rpartition(":")
    if not sep or not port_s.isdigit() or not 0 < int(port_s) < 65536:
        raise ValueError(f"GCS URL must look like udpin://0.0.0.0:14550, got {url!r}")
    port = int(port_s)
    if scheme == "udpin":
        return ("127.0.0.1" if host in ("0.0.0.0", "") else host, port), ("127.0.0.1", 0)
    if scheme == "udpout":
        return None, (host or "127.0.0.1", port)
    raise ValueError(f"the GCS link serves udpin/udpout URLs, got {url!r}")


def statustext(event: dict[str, Any]) -> str | None:
    """The STATUSTEXT line (<= 50 characters) of one vehicle event, None for no text."""
    kind = event.get("event")
    via = " (GCS)" if event.get("via") == "gcs" else ""
    if kind == "mode":
        text = f"Mode {event.get('mode')}{via}"
    elif kind == "armed":
        text = f"Armed{via}"
    elif kind == "disarmed":
        text = f"Disarmed: {event.get('reason', '')}{via}"
    elif kind == "offboard_lost":
        text = "Offboard setpoints lost: holding"
    elif kind == "killed":
        text = "Vehicle killed (simulated fault)"
    else:
        return None
    return text[:50]


def ftp_nak(request: bytes) -> list[int]:
    """The MAVFTP NAK payload (251 bytes) answering ``request``: sequence + 1, same
    session, opcode NAK (129), the request's opcode, error FileNotFound (10)."""
    req = request.ljust(12, b"\0")
    seq = (int.from_bytes(req[0:2], "little") + 1) & 0xFFFF
    reply = seq.to_bytes(2, "little") + req[2:3] + bytes([129, 1, req[3], 0, 0]) + req[8:12] \
        + bytes([10])
    return list(reply.ljust(251, b"\0"))


class GcsLink:
    """One UDP socket speaking MAVLink 2 to a GCS for every vehicle of a simulator.

    ``vehicles``: the vehicles (system id = index + 1); ``url``: see
    :func:`parse_gcs_url`; ``speed``: the simulator's real-time factor (the heartbeat is
    kept at >= 1 Hz of wall time, as GCSs expect). Call :meth:`poll` with the inbound
    traffic, :meth:`tick` every control tick (before the vehicles' events are flushed).
    """

    def __init__(self, vehicles: Sequence[Px4Vehicle], url: str = DEFAULT_GCS_URL,
                 speed: float = 1.0) -> None:
        remote, bind = parse_gcs_url(url)
        self.url = url
        self.vehicles = list(vehicles)
        self.ep = MavlinkEndpoint(0, remote, bind)  # the socket and the inbound parser
        self.mavs = [mavlink.MAVLink(self.ep, srcSystem=px.sysid, srcComponent=1)
                     for px in self.vehicles]
        hb = mavlink.MAVLINK_MSG_ID_HEARTBEAT
        self.rates = [{**GCS_RATES_HZ, hb: max(GCS_RATES_HZ[hb], 1.0 / max(speed, 1e-6))}
                      for _ in self.vehicles]
        self.next_send = [dict.fromkeys(GCS_RATES_HZ, 0.0) for _ in self.vehicles]
        self.counters: Counter[str] = Counter()
        self.operators: set[int] = set()  # system ids of the GCSs heard

    @property
    def local_address(self) -> tuple[str, int]:
        """The bound ``(host, port)`` of the link's socket."""
        return self.ep.local_address

    def poll(self, t: float) -> None:
        """Receive GCS messages and hand each to the vehicle(s) it addresses."""
        for msg in self.ep.poll():
            self.counters["rx"] += 1
            if msg.get_type() == "HEARTBEAT":
                self.operators.add(msg.get_srcSystem())
                continue
            target = getattr(msg, "target_system", None)
            if target is None:
                continue
            hit = False
            for i, px in enumerate(self.vehicles):
                if target in (0, px.sysid):
                    hit = True
                    self._handle(i, px, msg, t)
            if not hit:
                self.counters["not_for_any_vehicle"] += 1

    def _handle(self, i: int, px: Px4Vehicle, msg: mavlink.MAVLink_message, t: float) -> None:
        mav = self.mavs[i]
        mtype = msg.get_type()
        if mtype == "MISSION_REQUEST_LIST":  # no missions here: PX4 answers with 0 items
            mav.mission_count_send(msg.get_srcSystem(), msg.get_srcComponent(), 0,
                                   getattr(msg, "mission_type", 0))
            return
        if mtype == "FILE_TRANSFER_PROTOCOL":  # no MAVFTP: refuse, so GCSs use PARAM_*
            mav.file_transfer_protocol_send(0, msg.get_srcSystem(), msg.get_srcComponent(),
                                            ftp_nak(bytes(msg.payload)))
            self.counters["ftp_refused"] += 1
            return
        if mtype in ("COMMAND_LONG", "COMMAND_INT") and \
                msg.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            ok = self._set_interval(i, msg.param1, msg.param2)
            mav.command_ack_send(msg.command, mavlink.MAV_RESULT_ACCEPTED if ok else
                                 mavlink.MAV_RESULT_DENIED, 0, 0, msg.get_srcSystem(),
                                 msg.get_srcComponent())
            return
        if mtype in ("COMMAND_LONG", "COMMAND_INT", "SET_MODE"):
            self.counters["commands"] += 1
        px.handle(msg, t, link=mav)

    def _set_interval(self, i: int, msg_id: float, interval_us: float) -> bool:
        if not (math.isfinite(msg_id) and math.isfinite(interval_us)):
            return False
        mid = int(msg_id)
        if interval_us == -1:
            rate = 0.0
        elif interval_us == 0:
            rate = GCS_RATES_HZ.get(mid, 1.0)
        elif interval_us > 0:
            rate = min(1e6 / interval_us, 50.0)
        else:
            return False
        self.rates[i][mid] = rate
        self.next_send[i][mid] = 0.0
        return True

    def tick(self, t: float) -> None:
        """STATUSTEXT for the vehicles' new events, then every telemetry message due."""
        hb = mavlink.MAVLINK_MSG_ID_HEARTBEAT
        for i, px in enumerate(self.vehicles):
            for event in px.events:
                text = statustext(event)
                if text is not None:
                    self.mavs[i].statustext_send(
                        _SEVERITY.get(str(event.get("event")), mavlink.MAV_SEVERITY_INFO),
                        text.encode())
                    self.counters["statustext"] += 1
                if event.get("event") in ("mode", "armed", "disarmed"):
                    self.next_send[i][hb] = 0.0  # announce the change now
            if not px.alive or px.last is None:
                continue
            for mid, rate in self.rates[i].items():
                due = self.next_send[i].get(mid, 0.0)
                if rate <= 0 or t < due:
                    continue
                nxt = due + 1.0 / rate
                self.next_send[i][mid] = nxt if nxt > t else t + 1.0 / rate
                if px.send_message(mid, self.mavs[i]):
                    self.counters["tx"] += 1

    def summary(self) -> dict[str, Any]:
        """JSON-ready counters: URL, bytes, messages, commands, operators heard."""
        return {"url": self.url, "rx_bytes": self.ep.rx_bytes, "tx_bytes": self.ep.tx_bytes,
                "bad_packets": self.ep.bad_packets, "operators": sorted(self.operators),
                **dict(self.counters)}

    def close(self) -> None:
        """Close the socket."""
        self.ep.close()
