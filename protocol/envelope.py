"""The envelope every swarmsight message shares, its one registry of type codes, and the
strict field checks every decoder uses.

Every message is one msgpack array ``[type_code, version, field, ...]``. Arrays (not maps)
keep the per-message overhead to a few bytes, which matters on a 5 KB/s link. Floats are
packed as float32 (``use_single_float``), times as integer microseconds, arrays as raw
little-endian bytes with their shape carried in explicit count fields, never pickles.

Decoders raise exactly one error type, :class:`protocol.errors.DecodeError`, for anything
malformed: too large, wrong version, wrong type code, wrong field count or type,
out-of-range, NaN/inf, or internally inconsistent. :func:`guarded` turns any other
exception of a decoder into a ``DecodeError`` (reason ``internal``).
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable
from enum import IntEnum
from typing import Any, TypeVar, cast

import msgpack

from protocol.errors import DecodeError

F = TypeVar("F", bound=Callable[..., Any])

WIRE_VERSION = 1

#: hard ceiling for any single message on an inter-agent stream (bytes of payload)
MAX_MESSAGE_BYTES = 16 * 1024

U16_MAX = 0xFFFF
F32_MAX = 3.4028234663852886e38  # largest finite float32
_F32 = struct.Struct("<f")
U32_MAX = 0xFFFF_FFFF
I64_MAX = 2**63 - 1


class MessageType(IntEnum):
    """The one registry of type codes (first array element of every message). 0 is never
    used, so an all-zero buffer is rejected; 2 was a retired status message: never reuse a
    code, a peer of another build must not mistake one message for another."""

    FEATURES = 1  # protocol.feature_frame.FeatureFrame, uav/<id>/features
    COMMAND = 3  # protocol.messages.Command, ground/cmd
    ACK = 4  # protocol.messages.Ack, uav/<id>/ack
    STEER = 5  # protocol.messages.Steer, ground/steer (operator -> leader)
    LEAD_VELOCITY = 6  # protocol.messages.LeadVelocity, uav/<id>/lead
    FEATURE_DELTA = 7  # protocol.feature_delta.DeltaFrame, uav/<id>/features
    SWAP_BID = 10  # protocol.coord.SwapBid, uav/<id>/coord
    SWAP_PROPOSE = 11  # protocol.coord.SwapPropose
    SLOT_CLAIM = 12  # protocol.coord.SlotClaim
    AGENT_REPORT = 20  # protocol.messages.AgentReport, uav/<id>/status
    GROUND_STATUS = 21  # protocol.messages.GroundStatus, ground/status
    GAINS_REPLY = 22  # protocol.messages.GainsReply, ground/gains/<id> (query reply)


# ------------------------------------------------------------------ generic codec helpers


def pack_message(type_code: int, fields: list[Any]) -> bytes:
    """``[type_code, WIRE_VERSION, *fields]`` as msgpack, float32 floats, bin for bytes."""
    return msgpack.packb([type_code, WIRE_VERSION, *fields], use_bin_type=True,
                         use_single_float=True)


def unpack_envelope(data: Any, type_code: int, n_fields: int,
                    max_bytes: int = MAX_MESSAGE_BYTES, optional: int = 0) -> list[Any]:
    """Check size, msgpack well-formedness, type code, version and field count.

    Returns the fields after the ``[type_code, version]`` header: ``n_fields`` of them, or
    up to ``optional`` more (trailing fields added later; a decoder reads what came).
    Raises :class:`DecodeError` (reasons: ``type``, ``oversized``, ``msgpack``,
    ``schema``, ``version``, ``wrong_type``).
    """
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise DecodeError("type", f"payload must be bytes, got {type(data).__name__}")
    if len(data) > max_bytes:
        raise DecodeError("oversized", f"{len(data)} bytes > limit {max_bytes}")
    if len(data) == 0:
        raise DecodeError("msgpack", "empty payload")
    try:
        obj = msgpack.unpackb(
            bytes(data), raw=False, use_list=True, strict_map_key=True,
            max_bin_len=max_bytes, max_str_len=4096,
            max_array_len=4096, max_map_len=256, max_ext_len=0, timestamp=0,
        )
    except Exception as exc:  # msgpack raises several types (ExtraData, ValueError, ...)
        raise DecodeError("msgpack", f"not a single msgpack object: {type(exc).__name__}") from None
    if not isinstance(obj, list) or len(obj) < 2:
        raise DecodeError("schema", "message must be an array [type, version, ...]")
    code, version = obj[0], obj[1]
    if type(code) is not int or type(version) is not int:
        raise DecodeError("schema", "type code and version must be integers")
    if version != WIRE_VERSION:
        raise DecodeError("version", f"wire version {version}, this build reads {WIRE_VERSION}")
    if code != type_code:
        raise DecodeError("wrong_type", f"type code {code}, expected {type_code}")
    if not 2 + n_fields <= len(obj) <= 2 + n_fields + optional:
        raise DecodeError("schema", f"{len(obj) - 2} fields, expected {n_fields}"
                          + (f" to {n_fields + optional}" if optional else ""))
    return obj[2:]


def check_int(v: Any, name: str, lo: int, hi: int) -> int:
    """``v`` must be an int (not bool) in ``[lo, hi]``."""
    if type(v) is not int:
        raise DecodeError("schema", f"{name} must be an integer, got {type(v).__name__}")
    if not lo <= v <= hi:
        raise DecodeError("range", f"{name}={v} outside [{lo}, {hi}]")
    return v


def check_float(v: Any, name: str, lo: float, hi: float) -> float:
    """``v`` must be a finite float/int in ``[lo, hi]`` (NaN/inf -> reason ``nan``).

    The wire carries float32 (:func:`pack_message`); a sender may still pack an int or a
    float64, so the value is rounded to the nearest float32 before the range check: what a
    receiver accepts is exactly what it would send on again."""
    if type(v) is not float and type(v) is not int:
        raise DecodeError("schema", f"{name} must be a number, got {type(v).__name__}")
    if type(v) is int and not -F32_MAX <= v <= F32_MAX:
        raise DecodeError("range", f"{name}={v} outside the float32 range")
    x = float(v)
    if not math.isfinite(x):
        raise DecodeError("nan", f"{name} is not finite")
    x = _F32.unpack(_F32.pack(x))[0] if abs(x) <= F32_MAX else math.inf
    if not math.isfinite(x):
        raise DecodeError("range", f"{name}={v!r} outside the float32 range")
    if not lo <= x <= hi:
        raise DecodeError("range", f"{name}={x:g} outside [{lo:g}, {hi:g}]")
    return x


def check_bytes(v: Any, name: str, length: int | None = None, max_len: int = MAX_MESSAGE_BYTES
                ) -> bytes:
    """``v`` must be msgpack bin of exactly ``length`` bytes (or at most ``max_len``)."""
    if type(v) is not bytes:
        raise DecodeError("schema", f"{name} must be bytes, got {type(v).__name__}")
    if length is not None and len(v) != length:
        raise DecodeError("inconsistent", f"{name} has {len(v)} bytes, expected {length}")
    if len(v) > max_len:
        raise DecodeError("range", f"{name} has {len(v)} bytes > {max_len}")
    return v


def check_str(v: Any, name: str, max_len: int = 64, choices: tuple[str, ...] | None = None
              ) -> str:
    """``v`` must be a str of at most ``max_len`` characters (and in ``choices``)."""
    if type(v) is not str:
        raise DecodeError("schema", f"{name} must be a string, got {type(v).__name__}")
    if len(v) > max_len:
        raise DecodeError("range", f"{name} longer than {max_len}")
    if choices is not None and v not in choices:
        raise DecodeError("range", f"{name}={v!r} not one of {', '.join(choices)}")
    return v


def check_bool(v: Any, name: str) -> bool:
    """``v`` must be a msgpack boolean."""
    if type(v) is not bool:
        raise DecodeError("schema", f"{name} must be a boolean, got {type(v).__name__}")
    return v


def guarded(decoder: F) -> F:
    """Wrap a decoder so that anything but :class:`DecodeError` becomes one (``internal``)."""

    def wrapper(*args: Any) -> Any:
        try:
            return decoder(*args)
        except DecodeError:
            raise
        except Exception as exc:
            raise DecodeError("internal", f"{type(exc).__name__}: {exc}") from None

    wrapper.__doc__ = decoder.__doc__
    wrapper.__name__ = decoder.__name__
    return cast(F, wrapper)


def finite_f32(x: float, name: str) -> float:
    """``x`` as a float, or ValueError naming ``name`` when it is NaN or infinite (encoders:
    a message is never sent with a value its decoder would reject)."""
    if not math.isfinite(float(x)):
        raise ValueError(f"{name} must be finite, got {x!r}")
    return float(x)


def peek_type(data: Any) -> int:
    """The type code of a message without full decoding (DecodeError if unreadable)."""
    if not isinstance(data, (bytes, bytearray, memoryview)) or len(data) < 2:
        raise DecodeError("schema", "too short")
    b0, b1 = data[0], data[1]
    if not 0x91 <= b0 <= 0x9F and b0 not in (0xDC, 0xDD):
        raise DecodeError("schema", "not a msgpack array")
    if b0 == 0xDC:
        b1 = data[3] if len(data) > 3 else -1
    elif b0 == 0xDD:
        b1 = data[5] if len(data) > 5 else -1
    if not 0 <= b1 <= 0x7F:
        raise DecodeError("schema", "type code is not a small integer")
    return int(b1)
