"""Command freshness and replay (the agent's pure gate, on real encoded commands) and
crash-safe records (a writer killed with ``kill -9`` leaves whole lines only)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from agent.command_gate import CommandGate, GateConfig, Verdict
from ground.station import SEQ_PER_S, clock_sequence
from protocol.messages import GROUND_SENDER, Command, GroundStatus

S = 1_000_000  # µs per second


def _cmd(seq: int, stamp_us: int, name: str = "land", sender: int = GROUND_SENDER) -> Command:
    return Command.decode(Command(sender, seq, stamp_us, name).encode())


def _status(epoch: int, stamp_us: int) -> GroundStatus:
    return GroundStatus.decode(GroundStatus(epoch, 1, stamp_us, "formation", 1, (0, 1)).encode())


def test_fresh_commands_pass_once_then_repeat() -> None:
    gate = CommandGate(GateConfig(window_s=5.0))
    st = _status(7, 100 * S)
    gate.observe_ground_clock(st.epoch, st.stamp_us, 100 * S + 3000)
    c = _cmd(10, 101 * S)
    assert gate.check(c.sender, c.sequence, c.stamp_us, 101 * S + 4000) == Verdict.ACCEPT
    # the same command again (a resend): passes as a repeat, the core only re-acks
    assert gate.check(c.sender, c.sequence, c.stamp_us + S // 2, 101 * S + S // 2) \
        == Verdict.REPEAT
    assert not gate.refused


def test_replayed_and_delayed_commands_are_refused_and_counted() -> None:
    gate = CommandGate(GateConfig(window_s=5.0))
    gate.observe_ground_clock(1, 1000 * S, 1000 * S + 2000)
    new = _cmd(50, 1001 * S)
    assert gate.check(GROUND_SENDER, new.sequence, new.stamp_us, 1001 * S + 2500).passes
    old = _cmd(49, 1001 * S)  # an older number, however fresh its stamp: a replay
    assert gate.check(GROUND_SENDER, old.sequence, old.stamp_us, 1001 * S + 9000) \
        == Verdict.REPLAY
    late = _cmd(60, 1002 * S)  # held back 6 s on the way
    assert gate.check(GROUND_SENDER, late.sequence, late.stamp_us, 1008 * S + 2000) \
        == Verdict.STALE
    spoof = _cmd(70, 1009 * S, sender=3)  # not the ground's identity
    assert gate.check(spoof.sender, spoof.sequence, spoof.stamp_us, 1009 * S) == Verdict.IDENTITY
    assert gate.refused == {"replay": 1, "stale": 1, "identity": 1}


def test_land_captured_in_one_run_changes_nothing_in_another() -> None:
    # run 1: the ground numbers its commands from the clock; a land command is captured
    t_run1 = 1_797_000_000.0
    captured = _cmd(clock_sequence(t_run1), int(t_run1 * S))
    # run 2, an hour later, fresh agent processes (no last sequence number): the ground's
    # status gives the clock; the captured land is an hour old
    t_run2 = t_run1 + 3600
    gate = CommandGate(GateConfig(window_s=5.0))
    assert gate.check(GROUND_SENDER, captured.sequence, captured.stamp_us,
                      int(t_run2 * S)) == Verdict.NO_CLOCK  # before any ground status
    gate.observe_ground_clock(2, int(t_run2 * S), int(t_run2 * S) + 1500)
    assert gate.check(GROUND_SENDER, captured.sequence, captured.stamp_us,
                      int(t_run2 * S) + 2 * S) == Verdict.STALE
    # once the agent acted on a command of run 2, the captured number is also a replay
    cmd2 = _cmd(clock_sequence(t_run2), int(t_run2 * S) + 3 * S, "takeoff")
    assert gate.check(GROUND_SENDER, cmd2.sequence, cmd2.stamp_us, int(t_run2 * S) + 3 * S
                      + 2000) == Verdict.ACCEPT
    assert cmd2.sequence > captured.sequence + 3600 * SEQ_PER_S - 10
    assert gate.check(GROUND_SENDER, captured.sequence, int(t_run2 * S) + 4 * S,
                      int(t_run2 * S) + 4 * S + 2000) == Verdict.REPLAY


def test_clock_offset_between_ground_and_agent_cancels() -> None:
    # the agent's clock is 40 s ahead of the ground's (issue 19): fresh commands pass
    gate = CommandGate(GateConfig(window_s=2.0))
    for k in range(5):  # ground status every 0.5 s, 2-9 ms transit
        gate.observe_ground_clock(3, 500 * S + k * S // 2, 540 * S + k * S // 2 + 2000 + k * 1700)
    c = _cmd(5, 503 * S)
    assert gate.check(GROUND_SENDER, c.sequence, c.stamp_us, 543 * S + 5000) == Verdict.ACCEPT
    d = _cmd(6, 503 * S)  # the same stamp delivered 3 s later: stale
    assert gate.check(GROUND_SENDER, d.sequence, d.stamp_us, 546 * S + 5000) == Verdict.STALE
    # a restarted ground (new epoch) on another clock: the offset starts afresh
    gate.observe_ground_clock(4, 100 * S, 540 * S + 2000)
    e = _cmd(7, 101 * S)
    assert gate.check(GROUND_SENDER, e.sequence, e.stamp_us, 541 * S + 3000) == Verdict.ACCEPT


def test_command_numbers_increase_across_a_ground_restart() -> None:
    t = time.time()
    first_run = [clock_sequence(t) + k for k in range(20)]  # 20 commands in one second
    restart = clock_sequence(t + 10.0)  # a ground restarted 10 s later
    assert restart > max(first_run)
    assert clock_sequence(t) < 2**32


WRITER = r'''
import sys, time
sys.path.insert(0, sys.argv[2])
from protocol.records import JsonlWriter
w = JsonlWriter(sys.argv[1])
pad = "x" * 3000
k = 0
print("ready", flush=True)
while True:
    w.write({"kind": "status", "k": k, "pad": pad})
    k += 1
'''


def test_records_survive_kill_9(tmp_path: Path) -> None:
    path = tmp_path / "agent0.jsonl"
    root = str(Path(__file__).resolve().parents[2])
    proc = subprocess.Popen([sys.executable, "-c", WRITER, str(path), root],
                            stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None and proc.stdout.readline().strip() == "ready"
    deadline = time.time() + 30
    while time.time() < deadline and (not path.exists() or path.stat().st_size < 2_000_000):
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=10)
    data = path.read_bytes()
    assert data.endswith(b"\n")  # no cut line at the end
    lines = data.decode().splitlines()
    recs = [json.loads(line) for line in lines]  # every line is whole
    assert len(recs) > 100
    assert [r["k"] for r in recs] == list(range(len(recs)))
