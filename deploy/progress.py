"""The launcher's progress display: one line updated in place on a terminal, plain lines
otherwise (logs, CI).

The ground station prints a status line every 2 s (``[ground   t] phase | team e=... |
0:form 20.0m e=...``) and event lines. On a terminal :class:`Progress` keeps the latest
status on one line, rewritten in place, extended with the simulated time (last line of
``truth.jsonl``) and the worst link (the highest ``tx_bps`` an agent reported to the ground,
``ground.jsonl``), and prints events above it; elsewhere every line is printed as it is.
"""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path
from typing import Any, TextIO

_STATUS = re.compile(r"^\[ground\s+[\d.]+s\] \S+\s*\|")


def tail_records(path: Path, nbytes: int = 32768) -> list[dict[str, Any]]:
    """The complete JSON records among the last ``nbytes`` bytes of a JSON-lines file
    (oldest first; [] when the file is missing): for following growing run records cheaply
    (a line cut at the start of the window, or by a killed writer, is skipped)."""
    try:
        with open(path, "rb") as fh:
            fh.seek(0, 2)
            size = fh.tell()
            fh.seek(max(0, size - nbytes))
            data = fh.read()
    except OSError:
        return []
    out = []
    for ln in data.split(b"\n")[1:] if size > nbytes else data.split(b"\n"):
        try:
            rec = json.loads(ln)
        except ValueError:
            continue
        if isinstance(rec, dict):
            out.append(rec)
    return out


def run_figures(run_dir: Path) -> str:
    """``sim 42.1 s, worst link 812 B/s (uav2)`` from the run folder's record tails ('' when
    there is nothing yet)."""
    parts = []
    truth = [r for r in tail_records(run_dir / "truth.jsonl", 4096) if r.get("type") == "state"]
    if truth:
        parts.append(f"sim {float(truth[-1]['t']):.1f} s")  # type: ignore[arg-type]
    tx: dict[object, float] = {}
    for r in tail_records(run_dir / "ground.jsonl", 16384):
        if r.get("kind") == "report" and isinstance(r.get("tx_bps"), int | float):
            tx[r.get("id")] = float(r["tx_bps"])  # type: ignore[arg-type]
    if tx:
        worst = max(tx, key=lambda k: tx[k])
        parts.append(f"worst link {tx[worst]:.0f} B/s (uav{worst})")
    return ", ".join(parts)


class Progress:
    """Prints the ground's lines for the launcher (module docstring). ``stream`` defaults
    to stdout; ``in_place`` defaults to whether it is a terminal."""

    def __init__(self, run_dir: Path, stream: TextIO | None = None,
                 in_place: bool | None = None) -> None:
        self.run_dir = Path(run_dir)
        self.stream = stream or sys.stdout
        self.in_place = self.stream.isatty() if in_place is None else in_place
        self._shown = False

    def line(self, text: str) -> None:
        """One line of the ground's output."""
        if not self.in_place:
            print(text, file=self.stream, flush=True)
            return
        if _STATUS.match(text):
            extra = run_figures(self.run_dir)
            full = text + (f" | {extra}" if extra else "")
            self.stream.write("\r\x1b[2K" + full)
            self.stream.flush()
            self._shown = True
            return
        self.clear()
        print(text, file=self.stream, flush=True)

    def clear(self) -> None:
        """End the in-place line (before other output)."""
        if self._shown:
            self.stream.write("\r\x1b[2K")
            self.stream.flush()
            self._shown = False
