"""Gain design at scale: plain, leader-free-row and switching designs, timed, vs cvxpy.

    python bench/gains_scale.py [--json OUT.json] [--quick] [--no-large] [--full-large]

Prints one JSON object per line: ``case``, ``n``, ``graph`` (kind, edges, mean degree,
number of graphs), ``solver``, ``effort``, ``seconds`` (wall), ``cpu_seconds`` (this process),
``lambda_star``, ``cvxpy_lambda_star`` and ``ratio`` (eig / cvxpy) where cvxpy ran in the
same run, ``eig_ok``, and the machine's 1-minute load average (the timings are only
comparable at similar load). Shapes: random points at least 2.5 m apart in a square of side
``4 sqrt(n)`` m (``bench.formation``); graphs: symmetrised k-nearest-neighbour graphs.
Switching families: the base graph and variants that each drop a few edges (keeping every
agent at 3 or more neighbours). Targets (issue 15): leader and switching at n = 100 under
2 s, plain at n = 1000 (about 6 neighbours each) under 10 s, lambda* within 1 % of cvxpy.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from bench.formation import _random_shape
from ground.gains import design_gains, design_switching_gains, knn_graph


def _family(adj: np.ndarray, count: int, drop: int, seed: int) -> list[np.ndarray]:
    """``count`` graphs: ``adj`` and variants with ``drop`` edges removed (degrees >= 3)."""
    rng = np.random.default_rng(seed)
    out = [adj]
    edges = np.argwhere(np.triu(adj, 1))
    while len(out) < count:
        a = adj.copy()
        removed = 0
        for e in rng.permutation(len(edges)):
            i, j = edges[e]
            if a[i].sum() > 3 and a[j].sum() > 3:
                a[i, j] = a[j, i] = False
                removed += 1
                if removed == drop:
                    break
        out.append(a)
    return out


def _graph_info(adjs: list[np.ndarray], kind: str) -> dict[str, Any]:
    return {"kind": kind, "graphs": len(adjs), "edges": int(np.triu(adjs[0], 1).sum()),
            "mean_degree": round(float(adjs[0].sum(axis=1).mean()), 2)}


def _timed(fn: Callable[[], Any]) -> tuple[Any, float, float]:
    t0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - t0, time.process_time() - c0


def run_case(case: str, n: int, k: int, with_cvxpy: bool, graphs: int = 3,
             seed: int = 1, effort: str = "auto") -> dict[str, Any]:
    """One case: ``plain``, ``leader`` (slot 0 leads) or ``switching`` (``graphs`` graphs);
    ``effort`` is passed to ``design_gains`` (plain and leader)."""
    shape = _random_shape(n, 1000 + n + seed)
    adj = knn_graph(shape, k)
    adjs = _family(adj, graphs, max(2, n // 20), seed) if case == "switching" else [adj]

    def solve(solver: str) -> Any:
        if case == "switching":
            return design_switching_gains(shape, adjs, solver=solver)
        return design_gains(shape, adj, solver=solver, leader=0 if case == "leader" else None,
                            effort=effort)

    res, wall, cpu = _timed(lambda: solve("eig"))
    designs = res.designs if case == "switching" else (res,)
    row: dict[str, Any] = {
        "case": case, "n": n, "graph": _graph_info(adjs, f"knn{k}"), "solver": "eig",
        "effort": effort,
        "seconds": round(wall, 3), "cpu_seconds": round(cpu, 3),
        "lambda_star": res.lambda_star, "eig_ok": all(d.eig_ok for d in designs),
        "cvxpy_lambda_star": None, "ratio": None, "cvxpy_seconds": None,
        "load_1min": round(os.getloadavg()[0], 2),
    }
    if with_cvxpy:
        ref, rwall, _ = _timed(lambda: solve("cvxpy"))
        row.update(cvxpy_lambda_star=ref.lambda_star, cvxpy_seconds=round(rwall, 3),
                   ratio=res.lambda_star / ref.lambda_star)
    return row


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", help="also write all rows to this file")
    ap.add_argument("--quick", action="store_true", help="small cases only")
    ap.add_argument("--no-large", action="store_true", help="skip n = 1000")
    ap.add_argument("--full-large", action="store_true",
                    help="also n = 1000 with effort='full' (about a minute or more)")
    args = ap.parse_args(argv)
    plan: list[tuple[str, int, int, bool, str]] = [
        ("plain", 12, 5, True, "auto"), ("leader", 12, 5, True, "auto"),
        ("switching", 12, 5, True, "auto"), ("plain", 25, 6, True, "auto"),
        ("leader", 25, 6, True, "auto"),
    ]
    if not args.quick:
        plan += [("plain", 100, 6, False, "auto"), ("leader", 100, 6, False, "auto"),
                 ("switching", 100, 6, False, "auto")]
        if not args.no_large:
            plan += [("plain", 1000, 5, False, "auto")]
            if args.full_large:
                plan += [("plain", 1000, 5, False, "full")]
    rows = []
    for case, n, k, ref, effort in plan:
        row = run_case(case, n, k, ref, effort=effort)
        rows.append(row)
        print(json.dumps(row), flush=True)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
