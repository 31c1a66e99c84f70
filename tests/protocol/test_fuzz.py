"""Every decoder a process runs on bytes from the network or the simulator, fuzzed with
>= 10^5 cases each (``bench/fuzz.py`` is the harness; its ``main`` runs 10^6 per decoder).

A decoder fails when anything but its one decode error escapes, when the decode guard had
to catch an unanticipated exception (reason ``internal``), or when an accepted payload is
not self-consistent (its re-encoding decodes to another value)."""

from __future__ import annotations

import random

import pytest

from bench.fuzz import FuzzTarget, mutate, run_target, targets
from protocol.envelope import check_float
from protocol.errors import DecodeError
from protocol.gains_file import GainsFileError, loads_gains

CASES = 100_000
TARGETS = {t.name: t for t in targets()}


def test_every_network_and_simulator_decoder_is_a_target() -> None:
    assert set(TARGETS) == {
        "messages.decode", "FeatureFrame", "DeltaFrame", "features.reassemble", "Command",
        "Ack", "AgentReport", "GroundStatus", "GainsReply", "coord", "Steer", "LeadVelocity",
        "camera.decode_frame",
        "camera.decode_clock", "camera.decode_vehicle_clock", "gains_file.loads_gains"}
    for t in TARGETS.values():  # every seed is valid, so mutations start from real payloads
        for seed in t.seeds:
            t.check(t.decode(seed), seed)


@pytest.mark.parametrize("name", sorted(TARGETS))
def test_fuzz_decoder(name: str) -> None:
    target = TARGETS[name]
    res = run_target(target, CASES, random.Random(name))
    assert res.cases >= CASES
    assert res.n_escaped == 0, res.escaped
    assert res.internal == 0, res.escaped
    assert res.n_inconsistent == 0, res.inconsistent
    # the cases reach past the envelope: both accepts and several distinct reject reasons
    assert 0.01 * CASES < res.accepted < 0.5 * CASES
    if target.error is DecodeError:
        assert len(res.reasons) >= 3, res.reasons


def test_harness_catches_an_escaping_exception_and_an_inconsistent_accept() -> None:
    """The harness has teeth: a decoder leaking KeyError, and one accepting a value its own
    encoder changes, are both reported."""
    seeds = TARGETS["Command"].seeds

    def leaky(data: bytes) -> bytes:
        if len(data) % 7 == 0:
            raise KeyError("leak")
        return data

    def drifting(value: bytes, _data: bytes) -> None:
        if len(value) % 5 == 0:
            raise AssertionError("re-encoded value differs")

    res = run_target(FuzzTarget("leaky", leaky, seeds, drifting), 2_000, random.Random(1))
    assert res.n_escaped > 0 and res.n_inconsistent > 0 and not res.ok


def test_deep_nesting_is_a_decode_error() -> None:
    """Found by the fuzz harness: deeply nested JSON made ``loads_gains`` raise RecursionError."""
    with pytest.raises(GainsFileError, match="nested"):
        loads_gains(b"[" * 100_000)
    rng = random.Random(3)
    deep = [mutate([b"\x91\x01"], rng) for _ in range(2_000)]
    assert any(len(d) > 1_000 for d in deep)


def test_check_float_canonicalises_to_the_wire_float32() -> None:
    """Found by the fuzz harness: a float64 or int on the wire was accepted as is, so the
    value a receiver held differed from what it would send on (the wire carries float32)."""
    assert check_float(0.1, "x", -1.0, 1.0) == pytest.approx(0.1, abs=1e-8)
    assert check_float(0.1, "x", -1.0, 1.0) != 0.1  # rounded to float32
    assert check_float(16_777_217, "x", 0.0, 1e9) == 16_777_216.0
    with pytest.raises(DecodeError) as exc:
        check_float(2**200, "x", -1e300, 1e300)
    assert exc.value.reason == "range"
    with pytest.raises(DecodeError) as exc:
        check_float(1e300, "x", -1e301, 1e301)
    assert exc.value.reason == "range"
