"""Coordination messages: codec round trip, strict rejects on the shared envelope
``[type_code, WIRE_VERSION, sender, ...]`` (codes 10/11/12), and the swap state machine."""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest

from agent.control.gridlock import SwapCoordinator
from protocol import coord
from protocol.coord import SlotClaim, SwapBid, SwapPropose
from protocol.envelope import WIRE_VERSION, MessageType
from protocol.errors import DecodeError

BID, PROPOSE, CLAIM = MessageType.SWAP_BID, MessageType.SWAP_PROPOSE, MessageType.SLOT_CLAIM
V = WIRE_VERSION


def test_round_trip_and_size() -> None:
    bid = SwapBid(sender=3, round=12, epoch=2, slot=5,
                  entries=tuple((j, coord.f32(0.1 * j), coord.f32(j * 1.5)) for j in range(8)
                                if j != 3))
    for msg in (bid, SwapPropose(sender=1, round=4, epoch=0, partner=-1, dv=0.0),
                SwapPropose(sender=1, round=4, epoch=7, partner=2, dv=coord.f32(-0.25)),
                SlotClaim(sender=0, epoch=9, slot=8)):
        data = coord.encode(msg)
        assert coord.decode(data) == msg
        assert len(data) <= coord.MAX_MESSAGE_BYTES
    assert len(coord.encode(bid)) < 100  # small: counts against the link budget
    assert [coord.encode(m)[1] for m in (bid, SlotClaim(sender=0, epoch=9, slot=8))] == \
        [BID, CLAIM]  # the shared envelope: [type_code, version, sender, ...]


def _raw(body) -> bytes:
    return msgpack.packb(body)


@pytest.mark.parametrize(
    ("data", "reason"),
    [
        # the shared envelope names bytes that are not a message array "schema" (it peeks at
        # the type code first), and truncated msgpack behind a valid header "msgpack"
        (b"\xc1", "schema"),
        (_raw([CLAIM, V, 0, 1, 1])[:-1], "msgpack"),
        (b"x" * 600, "oversized"),
        (_raw({"a": 1}), "schema"),  # a map is not a message array
        (_raw([CLAIM, V + 1, 0, 1, 1]), "version"),
        (_raw([9, V, 0]), "wrong_type"),  # an unknown kind
        (_raw([MessageType.ACK, V, 0, 1, 1]), "wrong_type"),  # a registered non-coord code
        (_raw([CLAIM, V, 0, 1]), "schema"),
        (_raw([CLAIM, V, -1, 1, 1]), "range"),
        (_raw([CLAIM, V, 0, 1, "2"]), "schema"),
        (_raw([CLAIM, V, True, 1, 1]), "schema"),
        (_raw([PROPOSE, V, 0, 1, 1, 0, 0.0]), "schema"),  # proposes to itself
        (_raw([PROPOSE, V, 0, 1, 1, 1, float("nan")]), "nan"),
        (_raw([BID, V, 0, 1, 1, 1, [[2, 0.5]]]), "schema"),
        (_raw([BID, V, 0, 1, 1, 1, [[2, 0.5, -1.0]]]), "range"),
        (_raw([BID, V, 0, 1, 1, 1, [[2, 0.5, 1.0], [2, 0.1, 1.0]]]), "schema"),
        (_raw([BID, V, 0, 1, 1, 1, [[0, 0.5, 1.0]]]), "schema"),
        (_raw([BID, V, 0, 1, 1, 1, [[2, math.inf, 1.0]]]), "nan"),
        (_raw([BID, V, 0, 1, 1, 1, [[k + 1, 0.0, 1.0] for k in range(40)]]), "oversized"),
        # 40 entries that fit the byte limit are still too many
        (msgpack.packb([BID, V, 0, 1, 1, 1, [[k + 1, 0, 1] for k in range(40)]]), "oversized"),
    ],
)
def test_bad_messages_raise_decode_error(data: bytes, reason: str) -> None:
    with pytest.raises(DecodeError) as exc:
        coord.decode(data)
    assert exc.value.reason == reason


def test_encode_refuses_invalid_messages() -> None:
    # encoders raise ValueError (as every encoder on the shared envelope), naming the field
    with pytest.raises(ValueError, match="invalid coordination message: range: epoch"):
        coord.encode(SlotClaim(sender=0, epoch=-1, slot=0))
    with pytest.raises(TypeError):
        coord.encode("hello")  # type: ignore[arg-type]


def _exchange(coords, msgs):
    """Deliver encoded messages to every coordinator (through the codec)."""
    for m in msgs:
        decoded = coord.decode(coord.encode(m))
        for c in coords:
            c.on_message(decoded)


def test_two_agents_agree_on_a_beneficial_swap(grid9_design) -> None:
    # Agents 0 and 8 sit in each other's corners; everyone else is in place.
    shape = grid9_design.shape
    q = shape.copy()
    q[0], q[8] = shape[8] + [0.5, 0.0], shape[0] + [-0.5, 0.0]
    coords = [SwapCoordinator(agent_id=i, slots=list(range(9)), design=grid9_design, range_m=30.0)
              for i in range(9)]
    A = grid9_design.A
    u = (A @ q.reshape(-1)).reshape(9, 2)  # headings all zero: local frame = world
    bids = []
    for i, c in enumerate(coords):
        rel = {j: q[j] - q[i] for j in range(9) if j != i}
        bids.append(c.make_bid(0.0, u[i], rel))
    _exchange(coords, bids)
    props = [c.make_proposal() for c in coords]
    assert props[0].partner == 8 and props[8].partner == 0
    _exchange(coords, props)
    claims = [c.make_claim() for c in coords]
    sent = [m for m in claims if m is not None]
    assert {m.sender for m in sent} == {0, 8}
    _exchange(coords, sent)
    for c in coords:
        assert c.slots == [8, 1, 2, 3, 4, 5, 6, 7, 0]
    assert coords[0].slot == 8 and coords[0].neighbour_agents() == tuple(
        coords[0].agent_in_slot(s) for s in grid9_design.neighbours(8))
    # Nothing more to gain next round (the team is at the formation): no proposals.
    u2 = np.zeros((9, 2))
    bids = [c.make_bid(1.0, u2[i], {j: q[j] - q[i] for j in range(9) if j != i})
            for i, c in enumerate(coords)]
    _exchange(coords, bids)
    assert all(c.make_proposal().partner == -1 for c in coords)


def test_partner_claim_arriving_first_is_the_swap_not_a_second_one(grid9_design) -> None:
    """Agent 0 claims first and its claim reaches everyone, agent 8 included, before agent 8
    makes its own claim (control ticks are not aligned): agent 8 must take that as the swap
    made, not swap once more (which undid it, and its claim undid it for the whole team:
    a swap attempted and reverted every round in the full swarm)."""
    shape = grid9_design.shape
    q = shape.copy()
    q[0], q[8] = shape[8] + [0.5, 0.0], shape[0] + [-0.5, 0.0]
    coords = [SwapCoordinator(agent_id=i, slots=list(range(9)), design=grid9_design, range_m=30.0)
              for i in range(9)]
    u = (grid9_design.A @ q.reshape(-1)).reshape(9, 2)
    _exchange(coords, [c.make_bid(0.0, u[i], {j: q[j] - q[i] for j in range(9) if j != i})
                       for i, c in enumerate(coords)])
    _exchange(coords, [c.make_proposal() for c in coords])
    first = coords[0].make_claim()
    assert first is not None and first.slot == 8
    _exchange(coords, [first])  # reaches agent 8 before its claim step
    assert coords[8].slot == 0
    second = coords[8].make_claim()
    assert second is not None and second.slot == 0 and second.epoch == first.epoch
    _exchange(coords, [second])
    swapped = [8, 1, 2, 3, 4, 5, 6, 7, 0]
    assert all(c.slots == swapped for c in coords)
    assert coords[0].swaps == coords[8].swaps == 1
    # An agent that missed agent 0's claim gets the swap from agent 8's alone.
    late = SwapCoordinator(agent_id=4, slots=list(range(9)), design=grid9_design)
    late.on_message(coord.decode(coord.encode(second)))
    assert late.slots == swapped


def test_no_claim_when_another_claim_moved_the_pair(grid9_design) -> None:
    """Between the proposals and the claim, a claim of another pair displaced the partner:
    the proposed swap is stale and is not made."""
    shape = grid9_design.shape
    q = shape.copy()
    q[0], q[8] = shape[8] + [0.5, 0.0], shape[0] + [-0.5, 0.0]
    coords = [SwapCoordinator(agent_id=i, slots=list(range(9)), design=grid9_design, range_m=30.0)
              for i in range(9)]
    u = (grid9_design.A @ q.reshape(-1)).reshape(9, 2)
    _exchange(coords, [c.make_bid(0.0, u[i], {j: q[j] - q[i] for j in range(9) if j != i})
                       for i, c in enumerate(coords)])
    _exchange(coords, [c.make_proposal() for c in coords])
    coords[0].on_message(SlotClaim(sender=4, epoch=5, slot=8))  # agent 8 now holds slot 4
    assert coords[0].slots[8] == 4
    assert coords[0].make_claim() is None
    assert coords[0].slot == 0


def test_rounds_are_numbered_from_the_shared_clock(grid9_design) -> None:
    a = SwapCoordinator(agent_id=0, slots=list(range(9)), design=grid9_design)
    b = SwapCoordinator(agent_id=8, slots=list(range(9)), design=grid9_design)
    bid_a = a.make_bid(10.05, np.zeros(2), {8: np.array([1.0, 0.0])})
    bid_b = b.make_bid(10.31, np.zeros(2), {0: np.array([-1.0, 0.0])})  # joined later
    assert bid_a.round == bid_b.round == 10
    assert a.make_bid(10.9, np.zeros(2), {}) is None  # one bid per round
    assert a.make_bid(11.0, np.zeros(2), {}).round == 11


def test_coordinator_ignores_stale_and_foreign_messages(grid9_design) -> None:
    c = SwapCoordinator(agent_id=0, slots=list(range(9)), design=grid9_design)
    c.on_message(SlotClaim(sender=3, epoch=2, slot=5))
    assert c.slots[3] == 5 and c.slots[5] == 3
    c.on_message(SlotClaim(sender=3, epoch=1, slot=7))  # older epoch: ignored
    assert c.slots[3] == 5
    c.on_message(SlotClaim(sender=30, epoch=9, slot=1))  # unknown agent: ignored
    c.on_message(SlotClaim(sender=2, epoch=9, slot=99))  # bad slot: ignored
    assert sorted(c.slots) == list(range(9))
    # No bid of ours yet -> no proposal; a proposal without a mutual answer -> no claim.
    assert c.make_proposal() is None
    assert c.make_claim() is None
    with pytest.raises(ValueError, match="permutation"):
        SwapCoordinator(agent_id=0, slots=[0, 0, 1, 2, 3, 4, 5, 6, 7], design=grid9_design)
