"""The gains file: what the ground station designs and every agent flies with.

The ground designs the gains offline (``ground.gains``, a semidefinite program) and hands
the whole file to every agent through its gains queryable (``protocol.messages.GainsReply``),
because a slot swap makes an agent fly another slot's row. Agents only read it: this module
is data and codec, no solver.

Layout of ``A`` (``(d n, d n)``): rows/columns ``[x0, y0, (z0), x1, y1, ...]``; blocks
``A_ij = [[a, -b], [b, a]]`` (2-D) or ``[[a, -b, 0], [b, a, 0], [0, 0, c]]`` (3-D), so the law
``u_i = sum_j A_ij q_j^i`` needs no shared heading. The file is JSON with every float as
``float.hex``: the round trip is exact.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

GAINS_FORMAT = "swarmsight-gains"
GAINS_VERSION = 1


class GainsFileError(ValueError):
    """A gains file is malformed, of another format or version, or not finite."""


@dataclass(frozen=True, eq=False)
class AgentGains:
    """What one agent in formation slot ``slot`` needs for the control law.

    ``neighbours``: slots of its sensing neighbours (sorted); ``blocks``: ``(k, d, d)`` gain
    blocks ``A_slot,j`` in that order; ``desired_dist_m``: ``(k,)`` desired distances to those
    neighbours in the units of the design's shape (for the optional fixed-scale term);
    ``diag_re``: real part of ``-A_slot,slot`` (the sum of the horizontal gains ``a``), used by
    the slot-swap cost.
    """

    slot: int
    dim: int
    neighbours: tuple[int, ...]
    blocks: np.ndarray
    desired_dist_m: np.ndarray
    diag_re: float


@dataclass(frozen=True, eq=False)
class GainDesign:
    """A designed gain set.

    ``shape``: ``(n, d)`` desired positions (metres, any world frame); ``edges``: undirected
    ``(i, j)`` with ``i < j``; ``edge_gains``: ``(m, 2)`` rows ``(a, b)`` or ``(m, 3)`` rows
    ``(a, b, c)`` of the block ``A_ij`` for ``i < j`` (``A_ji = A_ij^T``); ``A``: the full
    ``(d n, d n)`` matrix assembled from them; ``lambda_star``: normalised graph quality;
    ``eig_kernel_residual``: ``||A N|| / ||A||`` for the similarity basis ``N``;
    ``eig_max_nonkernel``: the largest eigenvalue of ``A`` outside the kernel (negative, in the
    same normalisation); ``eig_ok``: both checks passed.
    """

    dim: int
    shape: np.ndarray
    edges: tuple[tuple[int, int], ...]
    edge_gains: np.ndarray
    A: np.ndarray
    lambda_star: float
    solver: str
    solve_time_s: float
    kernel_dim: int
    eig_kernel_residual: float
    eig_max_nonkernel: float
    eig_ok: bool
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def n(self) -> int:
        return int(self.shape.shape[0])

    @property
    def adjacency(self) -> np.ndarray:
        """Symmetric boolean ``(n, n)`` adjacency of the sensing graph."""
        adj = np.zeros((self.n, self.n), dtype=bool)
        for i, j in self.edges:
            adj[i, j] = adj[j, i] = True
        return adj

    def block(self, i: int, j: int) -> np.ndarray:
        """The ``(d, d)`` block ``A_ij`` (zero for non-neighbours)."""
        d = self.dim
        return self.A[d * i:d * i + d, d * j:d * j + d].copy()

    def neighbours(self, i: int) -> tuple[int, ...]:
        return tuple(sorted({b for a, b in self.edges if a == i} | {a for a, b in self.edges
                                                                     if b == i}))

    def agent_gains(self, slot: int) -> AgentGains:
        """Gains of formation slot ``slot`` (what the agent flying that slot applies)."""
        if not 0 <= slot < self.n:
            raise IndexError(f"slot {slot} out of range 0..{self.n - 1}")
        nb = self.neighbours(slot)
        blocks = np.stack([self.block(slot, j) for j in nb]) if nb else np.zeros((0, 2, 2))
        dist = np.array([np.linalg.norm(self.shape[j] - self.shape[slot]) for j in nb])
        d = self.dim
        diag_re = float(-self.A[d * slot, d * slot])
        return AgentGains(slot=slot, dim=d, neighbours=nb, blocks=blocks, desired_dist_m=dist,
                          diag_re=diag_re)


def assemble_gain_matrix(n: int, dim: int, edges: Sequence[tuple[int, int]],
                         edge_gains: np.ndarray) -> np.ndarray:
    """The full ``(d n, d n)`` gain matrix from per-edge ``(a, b[, c])`` of ``A_ij`` (i < j).

    Deterministic summation order, so the same inputs always give bit-identical output
    (which is what makes the gains file round trip exact)."""
    d = dim
    A = np.zeros((d * n, d * n))
    g = np.asarray(edge_gains, dtype=float).reshape(len(edges), -1)
    e = np.asarray(edges, dtype=int).reshape(len(edges), 2)
    blk = np.zeros((len(edges), d, d))
    blk[:, 0, 0] = blk[:, 1, 1] = g[:, 0]
    blk[:, 0, 1] = -g[:, 1]
    blk[:, 1, 0] = g[:, 1]
    if d == 3:
        blk[:, 2, 2] = g[:, 2]
    A4 = A.reshape(n, d, n, d)  # a view: A4[i, :, j, :] is the block A_ij
    A4[e[:, 0], :, e[:, 1], :] = blk
    A4[e[:, 1], :, e[:, 0], :] = blk.transpose(0, 2, 1)
    # Diagonal: -(sum of row i's blocks in increasing j), the additions in the same order
    # as a plain loop over j, so the result is bit-identical whatever the edge order.
    rows = np.concatenate([e[:, 0], e[:, 1]])
    cols = np.concatenate([e[:, 1], e[:, 0]])
    blocks = np.concatenate([blk, blk.transpose(0, 2, 1)])
    order = np.lexsort((cols, rows))
    rows, blocks = rows[order], blocks[order]
    start = np.searchsorted(rows, np.arange(n))
    rank = np.arange(rows.size) - start[rows]
    acc = np.zeros((n, d, d))
    for r in range(int(rank.max()) + 1 if rank.size else 0):
        sel = rank == r
        acc[rows[sel]] = acc[rows[sel]] + blocks[sel]
    A4[np.arange(n), :, np.arange(n), :] = -acc
    return A


def _hex(x: float) -> str:
    return float(x).hex()


def dumps_gains(design: GainDesign) -> str:
    """The gains file (JSON text; every float as ``float.hex`` so the round trip is exact)."""
    doc = {
        "format": GAINS_FORMAT,
        "version": GAINS_VERSION,
        "dim": design.dim,
        "n": design.n,
        "shape": [[_hex(v) for v in row] for row in design.shape],
        "edges": [[i, j, *(_hex(v) for v in g)] for (i, j), g in
                  zip(design.edges, design.edge_gains, strict=True)],
        "lambda_star": _hex(design.lambda_star),
        "solver": design.solver,
        "solve_time_s": _hex(design.solve_time_s),
        "kernel_dim": design.kernel_dim,
        "eig_kernel_residual": _hex(design.eig_kernel_residual),
        "eig_max_nonkernel": _hex(design.eig_max_nonkernel),
        "eig_ok": design.eig_ok,
    }
    return json.dumps(doc, separators=(",", ":"))


def _unhex(v: object, what: str) -> float:
    if not isinstance(v, str):
        raise GainsFileError(f"gains file: {what} must be a float.hex string, got {v!r}")
    try:
        x = float.fromhex(v)
    except (ValueError, OverflowError):
        raise GainsFileError(f"gains file: {what} is not a float.hex string: {v!r}") from None
    if not math.isfinite(x):
        raise GainsFileError(f"gains file: {what} is not finite")
    return x


def loads_gains(text: str | bytes) -> GainDesign:
    """Parse a gains file written by :func:`dumps_gains`, validated: anything malformed
    raises :class:`GainsFileError` (a ValueError), never another exception. ``A`` is
    re-assembled from the edge gains; the eigen-check figures are the designer's, as
    written."""
    try:
        doc = json.loads(text)
    except (ValueError, UnicodeDecodeError) as exc:
        raise GainsFileError(f"gains file: not JSON: {exc}") from None
    except RecursionError:  # hostile nesting depth
        raise GainsFileError("gains file: nested too deeply") from None
    if not isinstance(doc, dict) or doc.get("format") != GAINS_FORMAT:
        raise GainsFileError("gains file: not a swarmsight gains file")
    if doc.get("version") != GAINS_VERSION:
        raise GainsFileError(f"gains file: unsupported version {doc.get('version')!r}")
    dim, n = doc.get("dim"), doc.get("n")
    if type(dim) is not int or dim not in (2, 3) or type(n) is not int or n < 3:
        raise GainsFileError(f"gains file: bad dim/n {dim!r}/{n!r}")
    shape_raw = doc.get("shape")
    if not isinstance(shape_raw, list) or len(shape_raw) != n:
        raise GainsFileError("gains file: shape must list n points")
    for i, row in enumerate(shape_raw):
        if not isinstance(row, list) or len(row) != dim:
            raise GainsFileError(f"gains file: shape[{i}] must list {dim} coordinates")
    shape = np.array([[_unhex(v, f"shape[{i}]") for v in row] for i, row in enumerate(shape_raw)])
    if shape.shape != (n, dim):
        raise GainsFileError(f"gains file: shape must be ({n}, {dim})")
    edges = []
    gains = []
    edges_raw = doc.get("edges") or []
    if not isinstance(edges_raw, list):
        raise GainsFileError("gains file: edges must be a list")
    for k, row in enumerate(edges_raw):
        if not isinstance(row, list) or len(row) != 2 + (2 if dim == 2 else 3):
            raise GainsFileError(f"gains file: edges[{k}] has the wrong length")
        i, j = row[0], row[1]
        if not (isinstance(i, int) and isinstance(j, int) and 0 <= i < j < n):
            raise GainsFileError(f"gains file: edges[{k}] bad agent ids {i!r}, {j!r}")
        edges.append((i, j))
        gains.append([_unhex(v, f"edges[{k}]") for v in row[2:]])
    if len(set(edges)) != len(edges) or not edges:
        raise GainsFileError("gains file: edges empty or duplicated")
    kernel_dim, eig_ok = doc.get("kernel_dim", 0), doc.get("eig_ok")
    if type(kernel_dim) is not int or type(eig_ok) is not bool:
        raise GainsFileError("gains file: kernel_dim must be an integer, eig_ok a boolean")
    eg = np.array(gains)
    A = assemble_gain_matrix(n, dim, edges, eg)
    return GainDesign(dim=dim, shape=shape, edges=tuple(edges), edge_gains=eg, A=A,
                      lambda_star=_unhex(doc.get("lambda_star"), "lambda_star"),
                      solver=str(doc.get("solver")),
                      solve_time_s=_unhex(doc.get("solve_time_s"), "solve_time_s"),
                      kernel_dim=kernel_dim,
                      eig_kernel_residual=_unhex(doc.get("eig_kernel_residual"), "residual"),
                      eig_max_nonkernel=_unhex(doc.get("eig_max_nonkernel"), "max eig"),
                      eig_ok=eig_ok)


#: a family of gain sets, one per graph of a switching sensing graph (issue 15)
FAMILY_FORMAT = "swarmsight-gains-family"


def dumps_gains_family(designs: Sequence[GainDesign]) -> str:
    """The gains file of a switching family: every graph's gains file (:func:`dumps_gains`)
    in the family's graph order, in one JSON document."""
    if len(designs) < 2:
        raise GainsFileError("a gains family needs at least 2 designs")
    doc = {"format": FAMILY_FORMAT, "version": GAINS_VERSION,
           "designs": [json.loads(dumps_gains(d)) for d in designs]}
    return json.dumps(doc, separators=(",", ":"))


def is_gains_family(text: str | bytes) -> bool:
    """Whether ``text`` claims to be a gains family (cheap check; parse with
    :func:`loads_gains_family`)."""
    head = text[:64] if isinstance(text, str) else text[:64].decode("utf-8", "replace")
    return FAMILY_FORMAT in head


def loads_gains_family(text: str | bytes) -> tuple[GainDesign, ...]:
    """Parse :func:`dumps_gains_family`'s document, validated like :func:`loads_gains`
    (every design; all of the same team, dimension and shape); raises
    :class:`GainsFileError` on anything malformed."""
    try:
        doc = json.loads(text)
    except (ValueError, UnicodeDecodeError) as exc:
        raise GainsFileError(f"gains family: not JSON: {exc}") from None
    except RecursionError:
        raise GainsFileError("gains family: nested too deeply") from None
    if not isinstance(doc, dict) or doc.get("format") != FAMILY_FORMAT:
        raise GainsFileError("gains family: not a swarmsight gains family")
    if doc.get("version") != GAINS_VERSION:
        raise GainsFileError(f"gains family: unsupported version {doc.get('version')!r}")
    raw = doc.get("designs")
    if not isinstance(raw, list) or not 2 <= len(raw) <= 64:
        raise GainsFileError("gains family: designs must list 2..64 gain sets")
    out = tuple(loads_gains(json.dumps(d)) for d in raw)
    first = out[0]
    for k, d in enumerate(out[1:], 1):
        if d.n != first.n or d.dim != first.dim or not np.array_equal(d.shape, first.shape):
            raise GainsFileError(f"gains family: design {k} is for another team or shape")
    return out
