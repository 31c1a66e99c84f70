"""Wire codec of the gridlock/slot-swap coordination messages (key ``FleetKeys.coord(id)``).

msgpack array ``[version, kind, sender, ...]``; floats as float32 (the sender rounds its own
copy the same way, so both ends of a swap compute bit-identical costs). Strict validation;
every problem raises :class:`protocol.errors.DecodeError`.

    SwapBid     [1, 1, sender, round, epoch, slot, [[partner, h, d2], ...]]    (<= 32 entries)
    SwapPropose [1, 2, sender, round, epoch, partner, dv]                      (partner -1: none)
    SlotClaim   [1, 3, sender, epoch, slot]

Sizes (measured): a bid with 8 entries is 106 bytes, a proposal 14, a claim 6; at one
round per second an agent sends about 130 B/s of payload (under 3% of a 5 kB/s link,
plus Zenoh framing).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import msgpack
import numpy as np

from protocol.errors import DecodeError

COORD_VERSION = 1
MAX_MESSAGE_BYTES = 512
MAX_ENTRIES = 32
MAX_AGENTS = 1024
_KIND_BID, _KIND_PROPOSE, _KIND_CLAIM = 1, 2, 3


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
        body = [COORD_VERSION, _KIND_BID, msg.sender, msg.round, msg.epoch, msg.slot,
                [[int(p), f32(h), f32(d2)] for p, h, d2 in msg.entries]]
    elif isinstance(msg, SwapPropose):
        body = [COORD_VERSION, _KIND_PROPOSE, msg.sender, msg.round, msg.epoch, msg.partner,
                f32(msg.dv)]
    elif isinstance(msg, SlotClaim):
        body = [COORD_VERSION, _KIND_CLAIM, msg.sender, msg.epoch, msg.slot]
    else:
        raise TypeError(f"not a coordination message: {type(msg).__name__}")
    data = msgpack.packb(body, use_single_float=True)
    decode(data)  # refuse to send what a receiver would reject
    return data


def _int(v: object, what: str, lo: int, hi: int) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise DecodeError("schema", f"{what} must be an integer, got {type(v).__name__}")
    if not lo <= v <= hi:
        raise DecodeError("range", f"{what} = {v} outside [{lo}, {hi}]")
    return v


def _float(v: object, what: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise DecodeError("schema", f"{what} must be a number, got {type(v).__name__}")
    x = float(v)
    if not math.isfinite(x):
        raise DecodeError("nan", f"{what} is not finite")
    return x


def decode(data: bytes) -> CoordMessage:
    """Parse and validate one message. Raises :class:`DecodeError` (reason tags:
    ``oversized``, ``msgpack``, ``schema``, ``version``, ``kind``, ``range``, ``nan``)."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise DecodeError("schema", f"payload must be bytes, got {type(data).__name__}")
    if len(data) > MAX_MESSAGE_BYTES:
        raise DecodeError("oversized", f"{len(data)} bytes > {MAX_MESSAGE_BYTES}")
    try:
        body = msgpack.unpackb(bytes(data), raw=False, strict_map_key=True,
                               max_array_len=MAX_ENTRIES + 8, max_map_len=0)
    except Exception as exc:  # msgpack raises several unrelated types
        raise DecodeError("msgpack", f"not valid msgpack: {exc}") from None
    if not isinstance(body, list) or len(body) < 3:
        raise DecodeError("schema", "expected an array [version, kind, sender, ...]")
    version = _int(body[0], "version", 0, 255)
    if version != COORD_VERSION:
        raise DecodeError("version", f"coord version {version}, expected {COORD_VERSION}")
    kind = _int(body[1], "kind", 0, 255)
    sender = _int(body[2], "sender", 0, MAX_AGENTS - 1)
    big = 2 ** 31 - 1
    if kind == _KIND_BID:
        if len(body) != 7 or not isinstance(body[6], list):
            raise DecodeError("schema", "SwapBid must be [1, 1, sender, round, epoch, slot, "
                                        "entries]")
        entries = []
        if len(body[6]) > MAX_ENTRIES:
            raise DecodeError("oversized", f"{len(body[6])} entries > {MAX_ENTRIES}")
        seen = set()
        for k, e in enumerate(body[6]):
            if not isinstance(e, list) or len(e) != 3:
                raise DecodeError("schema", f"entries[{k}] must be [partner, h, d2]")
            p = _int(e[0], f"entries[{k}].partner", 0, MAX_AGENTS - 1)
            if p == sender or p in seen:
                raise DecodeError("schema", f"entries[{k}]: partner {p} repeated or self")
            seen.add(p)
            d2 = _float(e[2], f"entries[{k}].d2")
            if d2 < 0:
                raise DecodeError("range", f"entries[{k}].d2 negative")
            entries.append((p, _float(e[1], f"entries[{k}].h"), d2))
        return SwapBid(sender=sender, round=_int(body[3], "round", 0, big),
                       epoch=_int(body[4], "epoch", 0, big),
                       slot=_int(body[5], "slot", 0, MAX_AGENTS - 1), entries=tuple(entries))
    if kind == _KIND_PROPOSE:
        if len(body) != 7:
            raise DecodeError("schema", "SwapPropose must be [1, 2, sender, round, epoch, "
                                        "partner, dv]")
        partner = _int(body[5], "partner", -1, MAX_AGENTS - 1)
        if partner == sender:
            raise DecodeError("schema", "partner is the sender")
        return SwapPropose(sender=sender, round=_int(body[3], "round", 0, big),
                           epoch=_int(body[4], "epoch", 0, big), partner=partner,
                           dv=_float(body[6], "dv"))
    if kind == _KIND_CLAIM:
        if len(body) != 5:
            raise DecodeError("schema", "SlotClaim must be [1, 3, sender, epoch, slot]")
        return SlotClaim(sender=sender, epoch=_int(body[3], "epoch", 0, big),
                         slot=_int(body[4], "slot", 0, MAX_AGENTS - 1))
    raise DecodeError("kind", f"unknown message kind {kind}")
