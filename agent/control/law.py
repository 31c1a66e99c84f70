"""The distributed formation control law, in the agent's own frame (pure).

``u_i = k * sum_j A_ij q_j^i  (+ k_s * sum_j (|q_j^i| - s d_ij) q_j^i / |q_j^i|)``, saturated.

``q_j^i`` is neighbour j's position in agent i's frame (body-horizontal axes; any heading;
estimated up to an unknown positive scale). Because every gain block commutes with rotations
about "up", the law needs no shared heading. The optional fixed-scale term (gradient of
``1/2 sum_edges (|q_ij| - s d_ij)^2``) is for when metric distances are known; it keeps the
law a gradient flow of ``V + W`` (``V = -1/2 q^T A q``), so the +-90 degree rotation argument
of the avoidance still holds. Saturation is a positive scaling, which also keeps it.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from protocol.gains_file import AgentGains


def _as_neighbour_array(q_local: Mapping[int, np.ndarray] | np.ndarray, gains: AgentGains
                        ) -> tuple[np.ndarray, np.ndarray]:
    """(k, d) measurements in ``gains.neighbours`` order and a (k,) mask of available ones."""
    k, d = len(gains.neighbours), gains.dim
    if isinstance(q_local, Mapping):
        arr = np.zeros((k, d))
        have = np.zeros(k, dtype=bool)
        for idx, j in enumerate(gains.neighbours):
            if j in q_local:
                v = np.asarray(q_local[j], dtype=float).reshape(-1)
                if v.shape != (d,):
                    raise ValueError(f"q_local[{j}] must have shape ({d},), got {v.shape}")
                arr[idx] = v
                have[idx] = True
        unknown = set(q_local) - set(gains.neighbours)
        if unknown:
            raise ValueError(f"q_local has non-neighbours {sorted(unknown)} of slot "
                             f"{gains.slot} (neighbours {list(gains.neighbours)})")
    else:
        arr = np.asarray(q_local, dtype=float)
        if arr.shape != (k, d):
            raise ValueError(f"q_local must be ({k}, {d}) for slot {gains.slot}, got {arr.shape}")
        have = np.ones(k, dtype=bool)
    finite = np.all(np.isfinite(arr), axis=1)
    return np.where(finite[:, None], arr, 0.0), have & finite


def formation_control(q_local: Mapping[int, np.ndarray] | np.ndarray, gains: AgentGains, *,
                      gain: float = 1.0, v_max: float | None = None, scale_gain: float = 0.0,
                      formation_scale: float = 1.0) -> np.ndarray:
    """Velocity command ``(d,)`` in the agent's own frame (m/s when measurements are metres).

    ``q_local``: neighbour positions in this agent's frame, either ``{slot: (d,)}`` (missing
    or non-finite neighbours are left out of the sum) or a ``(k, d)`` array in
    ``gains.neighbours`` order. ``gain``: positive multiplier on the designed gains.
    ``v_max``: saturation of the command norm (None: none). ``scale_gain``: weight of the
    fixed-scale term (0: scale-free law); ``formation_scale``: metres per unit of the designed
    shape for that term.
    """
    q, have = _as_neighbour_array(q_local, gains)
    if not gain > 0:
        raise ValueError(f"gain must be > 0, got {gain}")
    blocks = gains.blocks[have]
    qh = q[have]
    u = gain * np.einsum("kab,kb->a", blocks, qh) if qh.size else np.zeros(gains.dim)
    if scale_gain > 0 and qh.size:
        dist = np.linalg.norm(qh, axis=1)
        ok = dist > 1e-9
        want = formation_scale * gains.desired_dist_m[have][ok]
        u = u + scale_gain * np.sum(((dist[ok] - want) / dist[ok])[:, None] * qh[ok], axis=0)
    return saturate(u, v_max)


def saturate(u: np.ndarray, v_max: float | None) -> np.ndarray:
    """Scale ``u`` (..., d) down to norm ``v_max`` (a positive scaling: direction kept)."""
    if v_max is None:
        return u
    norm = np.linalg.norm(u, axis=-1, keepdims=True)
    return u * np.minimum(1.0, v_max / np.maximum(norm, 1e-300))
