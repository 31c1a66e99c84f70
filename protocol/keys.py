"""Canonical Zenoh key expressions, built once per fleet.

Every key lives under a verbatim version chunk (``@v1``) so wildcards from other protocol
versions never match: ``swarmsight/<fleet>/@v1/...``. A profiler or recorder subscribes to
``swarmsight/<fleet>/@v1/**`` explicitly (``swarmsight/**`` does not see verbatim chunks).

Inter-agent streams (counted against the per-link budget):
    uav/<id>/features   FeatureFrame from vehicle <id> to its neighbours
    uav/<id>/status     small status/heartbeat of vehicle <id>
    uav/<id>/coord      gridlock/assignment coordination messages from <id>
    uav/<id>/lead       leader-follower velocity feed-forward from <id> (its level frame)
Ground <-> agents:
    ground/gains/<id>   queryable: gains for vehicle <id>
    ground/cmd          mission commands from the ground station
    uav/<id>/ack        command acknowledgements from vehicle <id>
    ground/status       ground station mission state
    ground/steer        the operator's steering of the leader (leader-follower missions)
Presence (liveliness tokens):
    alive/uav/<id>, alive/ground, alive/sim, alive/profiler
Simulation only (loopback, never budgeted):
    sim/clock, sim/uav/<id>/camera/<cam>, sim/truth
"""

from __future__ import annotations

from dataclasses import dataclass

PROTOCOL_VERSION = 1
ROOT = "swarmsight"


@dataclass(frozen=True)
class FleetKeys:
    """All key expressions of one fleet. Build with ``FleetKeys.for_fleet("demo")``."""

    fleet: str
    prefix: str

    @classmethod
    def for_fleet(cls, fleet: str) -> FleetKeys:
        if not fleet or any(c in fleet for c in "/*$?#@ "):
            raise ValueError(f"fleet must be a single plain key chunk, got {fleet!r}")
        return cls(fleet=fleet, prefix=f"{ROOT}/{fleet}/@v{PROTOCOL_VERSION}")

    # --- inter-agent streams
    def features(self, vehicle_id: int) -> str:
        return f"{self.prefix}/uav/{int(vehicle_id)}/features"

    def status(self, vehicle_id: int) -> str:
        return f"{self.prefix}/uav/{int(vehicle_id)}/status"

    def coord(self, vehicle_id: int) -> str:
        return f"{self.prefix}/uav/{int(vehicle_id)}/coord"

    def lead(self, vehicle_id: int) -> str:
        """Leader-follower feed-forward of vehicle ``vehicle_id`` (``LeadVelocity``)."""
        return f"{self.prefix}/uav/{int(vehicle_id)}/lead"

    def ack(self, vehicle_id: int) -> str:
        return f"{self.prefix}/uav/{int(vehicle_id)}/ack"

    def uav_all(self, stream: str) -> str:
        """Wildcard over every vehicle's ``stream`` (e.g. ``uav/*/status``)."""
        if not stream or any(c in stream for c in "/*$?#@ "):
            raise ValueError(f"stream must be a single plain key chunk, got {stream!r}")
        return f"{self.prefix}/uav/*/{stream}"

    # --- ground station
    def gains(self, vehicle_id: int) -> str:
        return f"{self.prefix}/ground/gains/{int(vehicle_id)}"

    @property
    def gains_all(self) -> str:
        return f"{self.prefix}/ground/gains/*"

    @property
    def command(self) -> str:
        return f"{self.prefix}/ground/cmd"

    @property
    def ground_status(self) -> str:
        return f"{self.prefix}/ground/status"

    @property
    def steer(self) -> str:
        """The operator's steering commands to the leader (``Steer``)."""
        return f"{self.prefix}/ground/steer"

    # --- presence
    def alive_uav(self, vehicle_id: int) -> str:
        return f"{self.prefix}/alive/uav/{int(vehicle_id)}"

    @property
    def alive_uav_all(self) -> str:
        return f"{self.prefix}/alive/uav/*"

    @property
    def alive_ground(self) -> str:
        return f"{self.prefix}/alive/ground"

    @property
    def alive_sim(self) -> str:
        return f"{self.prefix}/alive/sim"

    @property
    def alive_profiler(self) -> str:
        return f"{self.prefix}/alive/profiler"

    # --- simulation only
    @property
    def sim_clock(self) -> str:
        return f"{self.prefix}/sim/clock"

    def sim_camera(self, vehicle_id: int, camera: int = 0) -> str:
        return f"{self.prefix}/sim/uav/{int(vehicle_id)}/camera/{int(camera)}"

    @property
    def sim_control(self) -> str:
        return f"{self.prefix}/sim/control"

    # --- wildcards
    @property
    def everything(self) -> str:
        return f"{self.prefix}/**"

    @property
    def all_uav_streams(self) -> str:
        return f"{self.prefix}/uav/**"

    @staticmethod
    def parse_uav_key(key: str) -> tuple[int, str] | None:
        """``.../uav/<id>/<stream>`` -> (id, stream), or None if not an inter-agent key."""
        parts = key.split("/")
        try:
            k = parts.index("uav")
        except ValueError:
            return None
        if k + 2 >= len(parts) + 0 or "sim" in parts[:k]:
            return None
        try:
            return int(parts[k + 1]), "/".join(parts[k + 2:])
        except (ValueError, IndexError):
            return None

    @staticmethod
    def stream_of(key: str) -> str:
        """The last chunk of a key (``features``, ``status``, ``cmd``, ...): what selects a
        stream's QoS and default faults."""
        return key.rsplit("/", 1)[-1]

    @staticmethod
    def parse_trailing_id(key: str) -> int | None:
        """The vehicle id that ends a per-vehicle key (``.../alive/uav/<id>``,
        ``.../ground/gains/<id>``), or None when the last chunk is not a non-negative
        integer."""
        last = FleetKeys.stream_of(key)
        if not last.isdigit():
            return None
        return int(last)
