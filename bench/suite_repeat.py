"""The test suite run again and again on a clean clone, with a benchmark beside it.

    python bench/suite_repeat.py --runs 20 [--beside "python bench/missions.py --quick"]
        [--clone DIR] [--rev HEAD] [--json OUT.json] [--keep-going]

What it checks: that ``make test`` (the README's test command: ruff, import-linter, mypy,
pytest) passes run after run on this machine while other work loads it, i.e. that no test
depends on timing luck. Steps:

1. a clean clone of ``--rev`` of this checkout in ``--clone`` (default a temporary folder,
   removed afterwards), ``make setup`` there once (its own ``.venv``);
2. ``--beside CMD`` (optional), started in the clone and restarted whenever it ends, for as
   long as the suite runs: the load a benchmark puts beside it (give it a ``--port-offset``
   far from the suite's, e.g. 8000; the e2e tests pick free ports but a benchmark started
   after them may not);
3. ``make test`` ``--runs`` times; stops at the first failure unless ``--keep-going``.

Prints one JSON object per run (``run``, ``rc``, ``seconds``, ``load_1min`` at start and end,
``summary``: pytest's last line, ``failed``: the failing test ids, ``log``) and then a
summary (``runs``, ``passed``, ``consecutive_passes``, ``seconds`` median / max,
``beside``: the command and how many times it ran). Each run's full output is kept in the
clone's ``suite-runs/`` (copied next to ``--json`` when the clone is temporary).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shlex
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]


class Beside:
    """Runs ``cmd`` (a shell-free argv) in ``cwd`` in a loop until :meth:`stop`; counts the
    runs and their exit codes."""

    def __init__(self, cmd: list[str], cwd: Path, log: Path) -> None:
        self.cmd, self.cwd, self.log = cmd, cwd, log
        self.runs: list[int] = []
        self._stop = threading.Event()
        self._proc: subprocess.Popen[bytes] | None = None
        self._thread = threading.Thread(target=self._loop, daemon=True)

    def start(self) -> None:
        self._thread.start()

    def _loop(self) -> None:
        with open(self.log, "ab") as fh:
            while not self._stop.is_set():
                self._proc = subprocess.Popen(self.cmd, cwd=self.cwd, stdout=fh,
                                              stderr=subprocess.STDOUT,
                                              start_new_session=True)
                rc = self._proc.wait()
                self.runs.append(rc)
                self._stop.wait(1.0)

    def stop(self) -> None:
        self._stop.set()
        p = self._proc
        if p is not None and p.poll() is None:
            try:
                os.killpg(p.pid, 15)
                p.wait(timeout=60)
            except (ProcessLookupError, subprocess.TimeoutExpired):
                try:
                    os.killpg(p.pid, 9)
                except ProcessLookupError:
                    pass
        self._thread.join(timeout=90)


def failed_tests(log_text: str) -> list[str]:
    """The test ids pytest's short summary lists as FAILED or ERROR."""
    return re.findall(r"^(?:FAILED|ERROR) (\S+)", log_text, flags=re.MULTILINE)


def summary_line(log_text: str) -> str:
    """pytest's final ``N passed ... in S`` line, or the last non-empty line."""
    lines = [ln.strip("= ").strip() for ln in log_text.splitlines() if ln.strip()]
    for ln in reversed(lines):
        if re.search(r"\b(passed|failed|error)\b", ln) and " in " in ln:
            return ln
    return lines[-1] if lines else ""


def clone(rev: str, dest: Path) -> None:
    """A clean clone of this checkout's ``rev`` in ``dest``."""
    subprocess.run(["git", "clone", "-q", "--no-hardlinks", str(ROOT), str(dest)], check=True)
    subprocess.run(["git", "checkout", "-q", rev], cwd=dest, check=True)


def main(argv: list[str] | None = None) -> int:
    """Run the suite repeatedly (module docstring); exit 0 only if every run passed."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--beside", default=None, metavar="CMD",
                    help="a benchmark command run in a loop beside the suite (in the clone)")
    ap.add_argument("--clone", type=Path, default=None,
                    help="clone into this folder (kept); default: a temporary one")
    ap.add_argument("--rev", default="HEAD", help="the revision to test")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--keep-going", action="store_true", help="do not stop at a failure")
    args = ap.parse_args(argv)
    rev = subprocess.run(["git", "rev-parse", args.rev], cwd=ROOT, check=True,
                         capture_output=True, text=True).stdout.strip()
    tmp = None
    if args.clone is None:
        tmp = Path(tempfile.mkdtemp(prefix="swarmsight-suite-"))
        where = tmp / "repo"
    else:
        where = args.clone
    if not (where / ".git").exists():
        clone(rev, where)
    logs = where / "suite-runs"
    logs.mkdir(exist_ok=True)
    setup = subprocess.run(["make", "setup"], cwd=where, capture_output=True, text=True)
    if setup.returncode != 0:
        print(json.dumps({"error": "make setup failed", "tail": setup.stdout[-2000:]
                          + setup.stderr[-2000:]}))
        return 2
    beside = None
    if args.beside:
        beside = Beside(shlex.split(args.beside), where, logs / "beside.log")
        beside.start()
    rows: list[dict[str, Any]] = []
    try:
        for k in range(1, args.runs + 1):
            log = logs / f"run-{k:02d}.log"
            load0 = os.getloadavg()[0]
            t0 = time.monotonic()
            with open(log, "w") as fh:
                rc = subprocess.run(["make", "test"], cwd=where, stdout=fh,
                                    stderr=subprocess.STDOUT).returncode
            text = log.read_text(errors="replace")
            row = {"run": k, "rc": rc, "seconds": round(time.monotonic() - t0, 1),
                   "load_1min": [round(load0, 2), round(os.getloadavg()[0], 2)],
                   "summary": summary_line(text), "failed": failed_tests(text),
                   "log": str(log)}
            rows.append(row)
            print(json.dumps(row), flush=True)
            if rc != 0 and not args.keep_going:
                break
    finally:
        if beside is not None:
            beside.stop()
    streak = 0
    for r in rows:
        streak = streak + 1 if r["rc"] == 0 else 0
    secs = [r["seconds"] for r in rows]
    out = {"rev": rev, "runs": len(rows), "passed": sum(r["rc"] == 0 for r in rows),
           "consecutive_passes": streak,
           "seconds": {"median": statistics.median(secs) if secs else None,
                       "max": max(secs) if secs else None},
           "beside": None if beside is None else {"cmd": args.beside,
                                                  "runs": len(beside.runs),
                                                  "rcs": beside.runs},
           "rows": rows}
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
        if tmp is not None:
            shutil.copytree(logs, args.json.with_suffix(".logs"), dirs_exist_ok=True)
    print(json.dumps({k: v for k, v in out.items() if k != "rows"}))
    if tmp is not None:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0 if rows and all(r["rc"] == 0 for r in rows) and len(rows) == args.runs else 1


if __name__ == "__main__":
    sys.exit(main())
