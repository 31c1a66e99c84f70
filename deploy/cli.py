"""The `swarmsight` console command: one grammar for every process.

Each subcommand lives in the module that owns it and is imported lazily, so starting one
process never pays for the others' imports. A subcommand entry point is a function
``main(argv: list[str] | None) -> int``.
"""

from __future__ import annotations

import importlib
import sys

#: subcommand -> ("module", "function", one-line help)
SUBCOMMANDS: dict[str, tuple[str, str, str]] = {
    "demo": ("deploy.launch", "demo_main", "launch the default simulated mission (README)"),
    "launch": ("deploy.launch", "main", "start sim, ground, agents and profiler for a mission"),
    "sim": ("sim_bridge.cli", "main", "run the embedded simulator for a mission file"),
    "agent": ("agent.cli", "main", "run the onboard agent of one vehicle"),
    "ground": ("ground.cli", "main", "run the ground station"),
    "bandwidth": ("deploy.bandwidth", "main", "attach to a swarm and profile link usage"),
    "mission": ("deploy.mission", "main", "validate a mission file and print its summary"),
    "replay": ("deploy.replay", "main", "rebuild a run's report from its run.mcap; serve it"),
    "keys": ("deploy.keys", "main", "make a fleet's certificates, keys and Zenoh configs"),
    "router": ("deploy.router", "main", "run the fleet's Zenoh router (router topology)"),
    "deploy": ("deploy.bundle", "main", "write one installation bundle per host of a fleet"),
}


def _usage() -> str:
    lines = ["usage: swarmsight <command> [options]", "", "commands:"]
    for name, (_, _, text) in SUBCOMMANDS.items():
        lines.append(f"  {name:<10} {text}")
    lines.append("")
    lines.append("Run `swarmsight <command> --help` for a command's options.")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Dispatch ``swarmsight <command> ...`` to the owning module; returns the exit code."""
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0
    name, rest = args[0], args[1:]
    if name not in SUBCOMMANDS:
        print(f"swarmsight: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    module_name, func_name, _ = SUBCOMMANDS[name]
    try:
        module = importlib.import_module(module_name)
        func = getattr(module, func_name)
    except (ImportError, AttributeError) as exc:
        print(f"swarmsight: command {name!r} is not available: {exc}", file=sys.stderr)
        return 2
    result = func(rest)
    return int(result or 0)


if __name__ == "__main__":
    sys.exit(main())
