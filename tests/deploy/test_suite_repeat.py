"""bench/suite_repeat.py's reading of a ``make test`` log (the run loop itself is the
benchmark: it runs the whole suite, far too long for the suite)."""

from __future__ import annotations

from bench.suite_repeat import failed_tests, summary_line

LOG = """\
.venv/bin/ruff check .
All checks passed!
........................................................................ [ 10%]
..F.....E
=========================== short test summary info ============================
FAILED tests/deploy/test_swarm_lead.py::test_leader_follower_end_to_end - AssertionError
ERROR tests/agent/test_x.py::test_y[1] - RuntimeError: boom
=================== 1 failed, 659 passed, 1 error in 1391.16s (0:23:11) ===================
make: *** [Makefile:43: test] Error 1
"""


def test_failed_and_errored_tests_are_listed_by_id() -> None:
    assert failed_tests(LOG) == ["tests/deploy/test_swarm_lead.py::test_leader_follower_end_to_end",
                                 "tests/agent/test_x.py::test_y[1]"]
    assert failed_tests("661 passed in 3.0s\n") == []


def test_summary_is_pytests_last_line_not_makes() -> None:
    assert summary_line(LOG) == "1 failed, 659 passed, 1 error in 1391.16s (0:23:11)"
    assert summary_line("mypy\nFound 4 errors in 1 file (checked 108 source files)\n"
                        "make: *** [Makefile:43: test] Error 1\n") == \
        "make: *** [Makefile:43: test] Error 1"
