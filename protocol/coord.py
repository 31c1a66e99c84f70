"""Wire codec of the gridlock/slot-swap coordination messages (key ``FleetKeys.coord(id)``).

The shared envelope (``protocol.envelope``): ``[type_code, version, sender, ...]`` with type
codes ``SWAP_BID``, ``SWAP_PROPOSE``, ``SLOT_CLAIM``; floats as float32 (the sender rounds its
own copy the same way, so both ends of a swap compute bit-identical costs). Strict
validation; every problem raises :class:`protocol.errors.DecodeError`.

    SwapBid     [10, 1, sender, round, epoch, slot, [[partner, h, d2], ...]]  (<= 32 entries)
    SwapPropose [11, 1, sender, round, epoch, partner, dv]                    (partner -1: none)
    SlotClaim   [12, 1, sender, epoch, slot]

At one round per second an agent sends a few hundred bytes per second of these (a bid is
about 100 bytes with 8 entries): a small share of a 5 KB/s link.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from protocol.envelope import (
    MessageType,
    check_float,
    check_int,
    guarded,
    pack_message,
    peek_type,
    unpack_envelope,
)
from protocol.errors import DecodeError

MAX_MESSAGE_BYTES = 512
MAX_ENTRIES = 32
MAX_AGENTS = 1024
_BIG = 2**31 - 1


def f32(x: float) -> float:
    """Round to the nearest float32 (what the wire carries)."""
    return float(np.float32(x))


@dataclass(frozen=True)
class SwapBid:
    """Round ``round`` bid of ``sender`` flying ``slot``; ``entries``: ``(partner, h, d2)``
    with ``h = -u . q_partner`` (m^2/s-scaled gain units) and ``d2 = |q_partner|^2`` (m^2),
    both in the sender's own frame."""

    sender: int
    round: int
    epoch: int
    slot: int
    entries: tuple[tuple[int, float, float], ...]


@dataclass(frozen=True)
class SwapPropose:
    """``sender`` proposes to swap with ``partner`` (-1: no proposal) at cost ``dv``."""

    sender: int
    round: int
    epoch: int
    partner: int
    dv: float


@dataclass(frozen=True)
class SlotClaim:
    """``sender`` now flies ``slot``; ``epoch`` orders claims (higher wins)."""

    sender: int
    epoch: int
    slot: int


CoordMessage = SwapBid | SwapPropose | SlotClaim


def encode(msg: CoordMessage) -> bytes:
    """Serialise a coordination message (validated the same way as on decode)."""
    if isinstance(msg, SwapBid):
        data = pack_message(MessageType.SWAP_BID, [
            msg.sender, msg.round, msg.epoch, msg.slot,
            [[int(p), f32(h), f32(d2)] for p, h, d2 in msg.entries]])
    elif isinstance(msg, SwapPropose):
        data = pack_message(MessageType.SWAP_PROPOSE, [
            msg.sender, msg.round, msg.epoch, msg.partner, f32(msg.dv)])
    elif isinstance(msg, SlotClaim):
        data = pack_message(MessageType.SLOT_CLAIM, [msg.sender, msg.epoch, msg.slot])
    else:
        raise TypeError(f"not a coordination message: {type(msg).__name__}")
    try:
        decode(data)  # refuse to send what a receiver would reject
    except DecodeError as exc:
        raise ValueError(f"invalid coordination message: {exc}") from None
    return data


def _number(v: Any, what: str) -> float:
    return check_float(v, what, -3.4e38, 3.4e38)


@guarded
def decode(data: Any) -> CoordMessage:
    """Parse and validate one message. Raises :class:`DecodeError` (reason tags:
    ``oversized``, ``msgpack``, ``schema``, ``version``, ``wrong_type``, ``range``, ``nan``)."""
    if isinstance(data, (bytes, bytearray, memoryview)) and len(data) > MAX_MESSAGE_BYTES:
        raise DecodeError("oversized", f"{len(data)} bytes > {MAX_MESSAGE_BYTES}")
    code = peek_type(data)
    if code == MessageType.SWAP_BID:
        f = unpack_envelope(data, code, 5, MAX_MESSAGE_BYTES)
        sender = check_int(f[0], "sender", 0, MAX_AGENTS - 1)
        if type(f[4]) is not list:
            raise DecodeError("schema", "SwapBid entries must be a list")
        if len(f[4]) > MAX_ENTRIES:
            raise DecodeError("oversized", f"{len(f[4])} entries > {MAX_ENTRIES}")
        entries = []
        seen = set()
        for k, e in enumerate(f[4]):
            if type(e) is not list or len(e) != 3:
                raise DecodeError("schema", f"entries[{k}] must be [partner, h, d2]")
            p = check_int(e[0], f"entries[{k}].partner", 0, MAX_AGENTS - 1)
            if p == sender or p in seen:
                raise DecodeError("schema", f"entries[{k}]: partner {p} repeated or self")
            seen.add(p)
            d2 = _number(e[2], f"entries[{k}].d2")
            if d2 < 0:
                raise DecodeError("range", f"entries[{k}].d2 negative")
            entries.append((p, _number(e[1], f"entries[{k}].h"), d2))
        return SwapBid(sender=sender, round=check_int(f[1], "round", 0, _BIG),
                       epoch=check_int(f[2], "epoch", 0, _BIG),
                       slot=check_int(f[3], "slot", 0, MAX_AGENTS - 1), entries=tuple(entries))
    if code == MessageType.SWAP_PROPOSE:
        f = unpack_envelope(data, code, 5, MAX_MESSAGE_BYTES)
        sender = check_int(f[0], "sender", 0, MAX_AGENTS - 1)
        partner = check_int(f[3], "partner", -1, MAX_AGENTS - 1)
        if partner == sender:
            raise DecodeError("schema", "partner is the sender")
        return SwapPropose(sender=sender, round=check_int(f[1], "round", 0, _BIG),
                           epoch=check_int(f[2], "epoch", 0, _BIG), partner=partner,
                           dv=_number(f[4], "dv"))
    if code == MessageType.SLOT_CLAIM:
        f = unpack_envelope(data, code, 3, MAX_MESSAGE_BYTES)
        return SlotClaim(sender=check_int(f[0], "sender", 0, MAX_AGENTS - 1),
                         epoch=check_int(f[1], "epoch", 0, _BIG),
                         slot=check_int(f[2], "slot", 0, MAX_AGENTS - 1))
    raise DecodeError("wrong_type", f"type code {code} is not a coordination message")
