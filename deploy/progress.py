"""The launcher's progress display: one line updated in place on a terminal, plain lines
otherwise (logs, CI).

The ground station prints a status line every 2 s (``[ground   t] phase | team e=... |
0:form 20.0m e=...``) and event lines. On a terminal :class:`Progress` keeps the latest
status on one line, rewritten in place, extended with the simulated time (last line of
``truth.jsonl``) and the worst link (the highest ``tx_bps`` an agent reported to the ground,
``ground.jsonl``), and prints events above it; elsewhere every line is printed as it is.
"""

from __future__ import annotations

import contextlib
import json
import os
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
        self.gone = False  # the stream failed once: nothing more is written

    def _write(self, text: str) -> None:
        """Write and flush; a stream that is gone (a closed pipe, a lost terminal) is
        dropped for good: the run goes on without output (its records do not depend on
        it), rather than dying half-way with its children left running."""
        if self.gone:
            return
        try:
            self.stream.write(text)
            self.stream.flush()
        except (OSError, ValueError):  # EPIPE, EIO; ValueError: the stream was closed
            self.gone = True
            if self.stream is sys.stdout:  # and what is left in its buffer: flushed at exit,
                with contextlib.suppress(OSError, ValueError):  # it would fail again (rc 120)
                    os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())

    def say(self, text: str) -> None:
        """One line of the launcher's own (after ending an in-place line)."""
        self.clear()
        self._write(text + "\n")

    def line(self, text: str) -> None:
        """One line of the ground's output."""
        if not self.in_place:
            self._write(text + "\n")
            return
        if _STATUS.match(text):
            extra = run_figures(self.run_dir)
            full = text + (f" | {extra}" if extra else "")
            self._write("\r\x1b[2K" + full)
            self._shown = True
            return
        self.say(text)

    def clear(self) -> None:
        """End the in-place line (before other output)."""
        if self._shown:
            self._write("\r\x1b[2K")
            self._shown = False
