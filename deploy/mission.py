"""``swarmsight mission FILE``: validate a mission file and print its summary;
``swarmsight mission --schema``: print the mission file's JSON Schema (draft 2020-12).

Editors pick the schema up from the first line of a mission file
(``# yaml-language-server: $schema=mission.schema.json``, read by the YAML language server
of VS Code, Neovim, Helix...); the bundled missions carry it and the schema is shipped next
to them (``deploy/missions/mission.schema.json``, kept equal to ``--schema`` by a test).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from protocol.mission import (
    EXIT_BAD_MISSION,
    MISSIONS_DIR,
    load_mission_or_report,
    mission_json_schema,
)

#: the schema shipped next to the bundled missions
SCHEMA_FILE = MISSIONS_DIR / "mission.schema.json"
#: the first line of a mission file that points editors at the schema
SCHEMA_MODELINE = "# yaml-language-server: $schema=mission.schema.json"


def schema_text() -> str:
    """The mission JSON Schema as the text of :data:`SCHEMA_FILE` (indented, newline)."""
    return json.dumps(mission_json_schema(), indent=2) + "\n"


def main(argv: list[str] | None = None) -> int:
    """``swarmsight mission FILE``: validate and print a summary (exit 2 if invalid)."""
    ap = argparse.ArgumentParser(prog="swarmsight mission", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("mission", nargs="?", help="mission file or bundled mission name")
    ap.add_argument("--json", action="store_true", help="print the normalised mission as JSON")
    ap.add_argument("--schema", action="store_true",
                    help="print the mission file's JSON Schema and exit")
    ap.add_argument("--write-schema", metavar="FILE", default=None,
                    help="write the JSON Schema to FILE (e.g. next to your mission files)")
    args = ap.parse_args(argv)
    if args.schema or args.write_schema:
        if args.write_schema:
            Path(args.write_schema).write_text(schema_text())
        else:
            print(schema_text(), end="")
        return 0
    if args.mission is None:
        ap.error("a mission file (or --schema) is required")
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
