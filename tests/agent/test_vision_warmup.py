"""The vision warm-up reaches every compiled kernel a real job reaches: after
``start_engine`` (what the worker and the inline executor run before they report ready),
own and neighbour jobs on rendered frames of a downward and a forward camera load or
compile no kernel themselves (a cold numba cache once made a first real job compile for
minutes in flight, and the worker was killed as stuck)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def probe() -> dict[str, object]:
    """In this (fresh) process: warm an engine up, then run real jobs; what they added."""
    from agent.vision_engine import kernel_signatures, start_engine
    from agent.vision_jobs import EngineConfig, FrameJob, NeighbourJob
    from bench.featurelink import K_DEFAULT, SETUPS, make_pairs
    from protocol.camera import Frame
    from protocol.feature_frame import FeatureFrame

    out: dict[str, object] = {}
    for setup in ("down20", "fwd40"):
        cfg = SETUPS[setup]
        mount, alt = float(cfg["mount_pitch_deg"]), float(cfg["altitude_m"])
        # the agent's config in a mission of one camera mount: the warm-up covers it only
        engines = [start_engine(EngineConfig(v, tuple(K_DEFAULT.ravel()), mount, alt,
                                             mounts_deg=(mount,)))[0] for v in (1, 2)]
        before = kernel_signatures()
        fixes = 0
        for i, p in enumerate(make_pairs(setup, 4, 11)):
            views = ((p.img_own, p.own), (p.img_nbr, p.nbr))
            res = []
            for v, (eng, (img, view)) in enumerate(zip(engines, views, strict=True)):
                fr = Frame(v + 1, 0, 1_000_000 * (i + 1) + 500 * v, img, K_DEFAULT,
                           view.roll_rad, view.pitch_rad, 0.0, mount)
                res.append(eng.own_frame(FrameJob(fr, float(i), view.altitude_m, 225, i)))
            assert res[1].payload is not None
            fix = engines[0].neighbour_frame(NeighbourJob(2, FeatureFrame.decode(res[1].payload)))
            fixes += fix.fix is not None
        after = kernel_signatures()
        out[setup] = {"fixes": fixes,
                      "new": {k: [before.get(k, 0), n] for k, n in after.items()
                              if n != before.get(k, 0)}}
    return out


def test_real_jobs_compile_nothing_after_the_warm_up() -> None:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OPENBLAS_NUM_THREADS": "1"}
    r = subprocess.run([sys.executable, __file__], capture_output=True, text=True, env=env,
                       timeout=1800, cwd=ROOT, check=False)
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads(r.stdout.strip().splitlines()[-1])
    for setup, v in res.items():
        assert v["new"] == {}, f"{setup}: kernels first reached by a real job: {v['new']}"
        assert v["fixes"] >= 2, f"{setup}: the jobs did not get through to a pose ({v})"


if __name__ == "__main__":
    print(json.dumps(probe()))
