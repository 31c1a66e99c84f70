"""Shared pieces of the tests that fly a small team of real agent cores in closed loop
(leader, switching, 3-D): the telemetry a core reads and the ground's takeoff + start."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

from agent.types import AgentInputs, Command, Telemetry


def telemetry(v_ned: tuple[float, float, float], yaw_rad: float, altitude_m: float,
              air: bool = True) -> Telemetry:
    """A healthy autopilot's telemetry: velocity NED (m/s), yaw in the vehicle's own frame
    (rad), altitude above ground (m); on the ground (disarmed, altitude 0) unless ``air``."""
    return Telemetry(connected=True, healthy=True, armed=air, in_air=air,
                     altitude_m=altitude_m if air else 0.0,
                     velocity_ned_mps=(float(v_ned[0]), float(v_ned[1]), float(v_ned[2])),
                     yaw_rad=float(yaw_rad))


def take_off_and_start(cores: Sequence[Any], tel: Callable[[int, bool], Telemetry]) -> None:
    """Step every core on the ground at t = 0 s, then at 0.05 s with the ground's takeoff and
    start commands (epoch 1, sequences 1 and 2)."""
    for i, c in enumerate(cores):
        c.step(AgentInputs(t_s=0.0, telemetry=tel(i, False), ground_alive=True))
        c.step(AgentInputs(t_s=0.05, telemetry=tel(i, False), ground_alive=True,
                           commands=(Command(1, 1, "takeoff"), Command(1, 2, "start"))))
