"""The launcher's progress display: in place on a terminal, plain lines elsewhere."""

from __future__ import annotations

import io
import json
from pathlib import Path

from deploy.progress import Progress, run_figures

STATUS = "[ground   12.0s] formation   | team e=0.120 | 0:form 20.0m e=0.100"
EVENT = "[ground   12.5s] ack hold #3 from 0: ok"


def _run(tmp_path: Path) -> Path:
    (tmp_path / "truth.jsonl").write_text(
        json.dumps({"type": "meta"}) + "\n" + json.dumps({"type": "state", "t": 41.25}) + "\n")
    (tmp_path / "ground.jsonl").write_text("".join(
        json.dumps({"kind": "report", "id": i, "tx_bps": 100.0 * (i + 1)}) + "\n"
        for i in range(3)) + '{"kind": "rep')  # a line being written
    return tmp_path


def test_figures_from_the_record_tails(tmp_path: Path) -> None:
    assert run_figures(_run(tmp_path)) == "sim 41.2 s, worst link 300 B/s (uav2)"
    assert run_figures(tmp_path / "nothing") == ""


def test_plain_lines_when_not_a_terminal(tmp_path: Path) -> None:
    out = io.StringIO()
    p = Progress(_run(tmp_path), out)
    assert not p.in_place
    p.line(STATUS)
    p.line(EVENT)
    assert out.getvalue() == f"{STATUS}\n{EVENT}\n"


def test_one_line_updated_in_place_on_a_terminal(tmp_path: Path) -> None:
    out = io.StringIO()
    p = Progress(_run(tmp_path), out, in_place=True)
    p.line(STATUS)
    p.line(STATUS.replace("0.120", "0.080"))
    p.line(EVENT)
    text = out.getvalue()
    assert text.count("\n") == 1  # only the event ends a line
    assert text.count("\r\x1b[2K") == 3  # two rewrites and one clear before the event
    assert "team e=0.080 | 0:form 20.0m e=0.100 | sim 41.2 s, worst link 300 B/s" in text
    assert text.endswith(EVENT + "\n")


class _ClosedPipe(io.StringIO):
    def write(self, _s: str) -> int:
        raise BrokenPipeError(32, "Broken pipe")


def test_a_stream_that_is_gone_is_dropped_not_raised(tmp_path: Path) -> None:
    """A launcher whose output pipe closed (``| head``, a lost terminal) died at its next
    line, half-way through stopping its children, and left the simulator running."""
    p = Progress(_run(tmp_path), _ClosedPipe(), in_place=True)
    p.line(STATUS)
    assert p.gone
    p.say("[launch    1.0s] interrupted: stopping every child")  # no exception
    p.line(EVENT)
    p.clear()
