"""``swarmsight mission FILE``: validate a mission file and print its summary."""

from __future__ import annotations

import argparse
import json

from protocol.mission import EXIT_BAD_MISSION, load_mission_or_report


def main(argv: list[str] | None = None) -> int:
    """``swarmsight mission FILE``: validate and print a summary (exit 2 if invalid)."""
    ap = argparse.ArgumentParser(prog="swarmsight mission", description=main.__doc__)
    ap.add_argument("mission", help="mission file or bundled mission name")
    ap.add_argument("--json", action="store_true", help="print the normalised mission as JSON")
    args = ap.parse_args(argv)
    mission = load_mission_or_report(args.mission, "swarmsight mission")
    if mission is None:
        return EXIT_BAD_MISSION
    if args.json:
        print(json.dumps(mission.to_dict(), indent=2))
    else:
        f = mission.formation
        print(f"{mission.name}: {mission.n} vehicles, dim {f.dim}, {len(f.edges)} edges, "
              f"altitude {mission.flight.altitude_m:g} m, fleet {mission.fleet!r}")
    return 0
