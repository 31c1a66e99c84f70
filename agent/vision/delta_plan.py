"""The delta wire form's planning model: what its keyframes and deltas cost, for
``protocol.budget.DeltaRatePlanner`` (keyframe and delta sizes planned together).

The sender (``agent.vision.tracking.DeltaEncoder``) fills every delta to the planned byte
cap with its real encoding, so the model below only chooses the sizes; the bytes on the link
are the cap's whatever the tracking gives. Pure: no OpenCV (the agent's pump plans).
"""

from __future__ import annotations

import numpy as np

from agent.vision.features import DEFAULT_B3_DIM, DEFAULT_DESCRIPTOR, link_frame_bytes
from protocol.budget import DeltaRatePlanner, FeatureRatePlanner
from protocol.feature_delta import DeltaFrame
from protocol.feature_frame import frame_payload_bytes_max

#: frames from one keyframe to the next (the encoder's default period)
KEYFRAME_EVERY = 4
#: the planning model's bits per track (two Rice-coded 1/4-px residuals; on rendered views
#: k = 0..1 and 3-5 bits; the planner's model only: every delta is filled to its byte cap
#: with its real encoding)
TRACK_BITS = 6.0
#: bytes a keyframe's 32-bit keyframe id adds to a zero-id feature frame (msgpack uint32)
KEYFRAME_ID_BYTES = 4


def empty_delta_bytes(width: int = 320, height: int = 240, dim: int = DEFAULT_B3_DIM) -> int:
    """Encoded size (bytes) of a delta with no keyframe features, no tracks and no new
    features, its integer and float fields at their largest encodings."""
    d = DeltaFrame(sender=65535, sequence=2**32 - 1, stamp_us=2**62, camera_id=255,
                   keyframe_id=2**32 - 1, previous_sequence=2**32 - 1, width=width,
                   height=height, descriptor_kind=DEFAULT_DESCRIPTOR, basis_id=2**32 - 1,
                   dim=dim, altitude_m=40.0, roll_rad=0.01, pitch_rad=0.01,
                   motion=(1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0),
                   tracked=np.zeros(0, bool), residual_k=15,
                   residuals_q4=np.zeros((0, 2), np.int64),
                   new_keypoints_q=np.zeros((0, 2), np.uint16),
                   new_descriptors=np.zeros((0, dim), np.int8))
    return len(d.encode())


def delta_bytes_model(empty_bytes: int, n_keyframe: int, tracks: int, new: int,
                      width: int = 320, height: int = 240, dim: int = DEFAULT_B3_DIM) -> int:
    """The planner's model of a delta's payload bytes (``protocol.budget.DeltaRatePlanner``):
    ``empty_bytes`` (:func:`empty_delta_bytes`), the keyframe bitmap (one bit per keyframe
    feature), :data:`TRACK_BITS` per track and the upper bound of ``new`` new features of
    the default form (keypoints Rice-coded as in keyframes); msgpack length growth of the
    three blobs and the counts covered by 3 bytes each."""
    bitmap = (int(n_keyframe) + 7) // 8
    res = int(np.ceil(int(tracks) * TRACK_BITS / 8.0))
    newb = frame_payload_bytes_max(0, int(new), DEFAULT_DESCRIPTOR, dim, width, height, True,
                                   delta_y=True)
    return int(empty_bytes) + bitmap + res + newb + 6


#: the feature stream's target on a vehicle link (issue 16: within 2.5 KB/s per link), mean
#: and worst 1 s window; the full form's plan when that is less
TARGET_BYTES_PER_S = 2500.0
#: most features a planned keyframe (and a delta) may carry
MAX_DELTA_FEATURES = 400


def delta_planner(base: FeatureRatePlanner, width: int, height: int,
                  keyframe_every: int = KEYFRAME_EVERY, max_features: int = MAX_DELTA_FEATURES,
                  target_bytes_per_s: float = TARGET_BYTES_PER_S) -> DeltaRatePlanner:
    """The delta form's planner over ``base``, the full form's planner of the same stream
    (its ``header_bytes``: the zero-feature frame of the default form): keyframes as
    default-form frames with a keyframe id, deltas by :func:`delta_bytes_model`, the
    encoder's keyframe period (``agent.vision.tracking.DeltaOptions.keyframe_every``),
    within ``target_bytes_per_s`` (and the full form's plan)."""
    empty = empty_delta_bytes(width, height)
    return DeltaRatePlanner(
        base, keyframe_bytes=lambda n: link_frame_bytes(base.header_bytes, n, width, height)
        + KEYFRAME_ID_BYTES,
        delta_bytes=lambda k, t, m: delta_bytes_model(empty, k, t, m, width, height),
        keyframe_every=keyframe_every, max_features=max_features,
        target_bytes_per_s=target_bytes_per_s)
