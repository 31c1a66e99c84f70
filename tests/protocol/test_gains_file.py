"""The gains file (``protocol.gains_file``): exact round trip, the per-slot view the agent
flies with, and GainsFileError (never another exception) for a corrupted file. No solver:
the designs here are assembled by hand."""

from __future__ import annotations

import copy
import json
import math
from typing import Any

import numpy as np
import pytest

from protocol.gains_file import (
    GAINS_FORMAT,
    GainDesign,
    GainsFileError,
    assemble_gain_matrix,
    dumps_gains,
    loads_gains,
)


def make_design(dim: int = 2) -> GainDesign:
    """A triangle with complete sensing graph; gains chosen with awkward binary fractions so
    an inexact float round trip would show."""
    shape = np.array([[0.0, 0.0], [10.0, 0.0], [5.0, 8.660254037844386]])
    if dim == 3:
        shape = np.column_stack([shape, [0.0, 1.5, -0.7]])
    edges = ((0, 1), (0, 2), (1, 2))
    rows = [[1.0 / 3.0, -0.1], [0.7071067811865476, 0.2], [math.pi / 7, -1e-17]]
    if dim == 3:
        rows = [r + [0.05 * (k + 1)] for k, r in enumerate(rows)]
    gains = np.array(rows)
    A = assemble_gain_matrix(3, dim, edges, gains)
    return GainDesign(dim=dim, shape=shape, edges=edges, edge_gains=gains, A=A,
                      lambda_star=0.123456789, solver="hand", solve_time_s=1e-3, kernel_dim=4,
                      eig_kernel_residual=2.5e-16, eig_max_nonkernel=-0.3, eig_ok=True)


@pytest.mark.parametrize("dim", [2, 3])
def test_gains_file_round_trips_exactly(dim: int) -> None:
    d = make_design(dim)
    text = dumps_gains(d)
    assert json.loads(text)["format"] == GAINS_FORMAT
    back = loads_gains(text)
    assert back.dim == dim and back.n == 3 and back.edges == d.edges
    for name in ("shape", "edge_gains", "A"):
        assert np.array_equal(getattr(back, name), getattr(d, name)), name  # bit-exact
    for name in ("lambda_star", "solver", "solve_time_s", "kernel_dim", "eig_kernel_residual",
                 "eig_max_nonkernel", "eig_ok"):
        assert getattr(back, name) == getattr(d, name), name
    assert dumps_gains(back) == text
    assert np.array_equal(loads_gains(text.encode()).A, d.A)  # bytes as the wire carries


def test_assembled_matrix_has_the_complex_block_form() -> None:
    d = make_design(2)
    a, b = d.edge_gains[0]
    np.testing.assert_array_equal(d.block(0, 1), [[a, -b], [b, a]])
    np.testing.assert_array_equal(d.block(1, 0), d.block(0, 1).T)
    np.testing.assert_allclose(d.A.reshape(3, 2, 3, 2).sum(axis=2), 0.0, atol=1e-15)  # rows
    g = d.agent_gains(1)
    assert g.slot == 1 and g.neighbours == (0, 2) and g.dim == 2
    np.testing.assert_array_equal(g.blocks[0], d.block(1, 0))
    np.testing.assert_allclose(g.desired_dist_m, [10.0, 10.0])
    assert g.diag_re == -d.A[2, 2]
    assert d.adjacency.sum() == 6 and not d.adjacency.diagonal().any()
    with pytest.raises(IndexError):
        d.agent_gains(3)


def _corrupt(mutate: Any) -> str:
    doc = json.loads(dumps_gains(make_design(2)))
    doc = copy.deepcopy(doc)
    out = mutate(doc)
    return json.dumps(doc if out is None else out)


@pytest.mark.parametrize("mutate", [
    lambda d: d.update(format="other"),
    lambda d: d.update(version=2),
    lambda d: d.update(dim=4),
    lambda d: d.update(dim=2.0),
    lambda d: d.update(n=2),
    lambda d: d.update(n="3"),
    lambda d: d.update(shape=d["shape"][:2]),
    lambda d: d.update(shape=[1, 2, 3]),  # points that are not lists
    lambda d: d.update(shape=[d["shape"][0], d["shape"][1], d["shape"][2][:1]]),  # ragged
    lambda d: d["shape"][1].__setitem__(0, 10.0),  # a float, not float.hex
    lambda d: d["shape"][1].__setitem__(0, "0x1.8p+zz"),
    lambda d: d["shape"][1].__setitem__(0, float("inf").hex()),
    lambda d: d["shape"][1].__setitem__(0, float("nan").hex()),
    lambda d: d.update(edges=[]),
    lambda d: d.update(edges=5),
    lambda d: d.update(edges=[d["edges"][0], d["edges"][0]]),  # duplicated
    lambda d: d["edges"].append([1, 0, "0x1p+0", "0x1p+0"]),  # i > j
    lambda d: d["edges"].append([0, 3, "0x1p+0", "0x1p+0"]),  # no agent 3
    lambda d: d["edges"][0].pop(),  # too few gains
    lambda d: d.update(lambda_star=None),
    lambda d: d.update(kernel_dim="four"),
    lambda d: d.update(kernel_dim=[4]),
    lambda d: d.update(eig_ok="false"),  # must be a JSON boolean, not a truthy string
    lambda d: [d],  # not an object
])
def test_corrupted_gains_files_raise_gains_file_error(mutate: Any) -> None:
    with pytest.raises(GainsFileError):
        loads_gains(_corrupt(mutate))


@pytest.mark.parametrize("text", ["", "{", "null", "[]", b"\xff\x00", "{\"format\": 1}"])
def test_non_gains_text_raises_gains_file_error(text: str | bytes) -> None:
    with pytest.raises(GainsFileError):
        loads_gains(text)
    assert issubclass(GainsFileError, ValueError)  # callers catching ValueError still do


def test_truncated_and_bit_flipped_files_never_escape_gains_file_error() -> None:
    text = dumps_gains(make_design(3))
    rng = np.random.default_rng(5)
    accepted = 0
    for k in range(2000):
        b = bytearray(text.encode())
        if k % 3 == 0:
            b = b[:int(rng.integers(0, len(b)))]
        else:
            for _ in range(int(rng.integers(1, 4))):
                b[int(rng.integers(0, len(b)))] = int(rng.integers(32, 127))
        try:
            d = loads_gains(bytes(b))
        except GainsFileError:
            continue
        accepted += 1  # a flip inside a value may still be a valid file: it must be sane
        assert d.A.shape == (3 * d.dim, 3 * d.dim) and np.all(np.isfinite(d.A))
    assert accepted < 2000
