"""A pymavlink peer on a real UDP socket for the simulator's MAVLink tests (the GCS side of
a vehicle's port, or an offboard client): binds ``port`` (the vehicle sends to it, udpin
style), sends to ``peer``, and keeps only what ``peer`` sent (another process on this
shared machine may use nearby ports: counted in ``strangers``)."""

from __future__ import annotations

import socket

from pymavlink.dialects.v20 import common as mav


class MavPeer:
    """Bound to ``port`` on loopback, talking to ``peer`` as system ``sysid``."""

    def __init__(self, port: int, peer: tuple[str, int], sysid: int = 255) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.sock.setblocking(False)
        self.mav = mav.MAVLink(self, srcSystem=sysid, srcComponent=190)
        self.mav.robust_parsing = True
        self.peer = peer
        self.strangers = 0
        self.inbox: list = []

    def write(self, buf: bytes) -> None:
        """pymavlink's file interface: one encoded message out."""
        self.sock.sendto(buf, self.peer)

    def raw(self, data: bytes) -> None:
        """Arbitrary bytes to the peer (malformed-input tests)."""
        self.sock.sendto(data, self.peer)

    def pump(self) -> list:
        """Parse everything received since the last call (kept in ``inbox`` too)."""
        out = []
        while True:
            try:
                data, addr = self.sock.recvfrom(65535)
            except BlockingIOError:
                break
            if addr != self.peer:
                self.strangers += 1
                continue
            out += [m for m in self.mav.parse_buffer(data) or [] if m.get_type() != "BAD_DATA"]
        self.inbox += out
        return out

    def of(self, mtype: str, sysid: int | None = None) -> list:
        """Received messages of type ``mtype`` (from system ``sysid`` when given)."""
        return [m for m in self.inbox if m.get_type() == mtype and
                (sysid is None or m.get_srcSystem() == sysid)]

    def close(self) -> None:
        self.sock.close()
