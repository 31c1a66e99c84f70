"""The 25-vehicle mission: it loads, its sensing graph is the 5x5 lattice plus one
diagonal per cell, and the SDP designs gains for it (SCS, as the ground station's cvxpy
path), with the eigen-solver's design agreeing."""

from __future__ import annotations

import numpy as np

from ground.gains import design_gains
from protocol.mission import load_mission


def test_grid25_loads_and_the_sdp_designs_its_gains() -> None:
    m = load_mission("grid25")
    assert m.n == 25
    A = m.formation.adjacency()
    degrees = A.sum(axis=1)
    assert A.sum() // 2 == 56 and degrees.min() == 2 and degrees.max() == 6
    shape = np.asarray(m.formation.shape, float)
    sdp = design_gains(shape, A, solver="scs")
    eig = design_gains(shape, A, solver="eig")
    assert sdp.lambda_star > 1e-3
    assert abs(sdp.lambda_star - eig.lambda_star) < 0.01 * eig.lambda_star
