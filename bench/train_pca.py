"""Train the RootSIFT PCA basis shipped in ``agent/vision/data/rootsift_pca32.npz``.

Imagery is rendered from the simulator's procedural world with seeds that neither the
missions (seed 1) nor the benchmarks (``bench/featurelink.py``: 2000+) use: by default
seeds 9001-9004, downward, forward and pitched cameras at 10-50 m, random yaw and tilt.

    .venv/bin/python -m bench.train_pca [--dim 32] [--images 160] [--out PATH]

The quantisation step per output dimension is ``clip_sigma * std / 127``: int8 codes then
cover +-``clip_sigma`` standard deviations of the training projections.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np

from agent.vision.features import DEFAULT_BASIS, ExtractorOptions, PcaBasis, extract
from sim_bridge.render import camera_pose_from_vehicle, create_renderer
from sim_bridge.world import World

TRAIN_SEEDS = (9001, 9002, 9003, 9004)


def training_descriptors(seeds: tuple[int, ...], images: int, rng_seed: int = 0,
                         backend: str = "auto") -> np.ndarray:
    """``(M, 128)`` float32 RootSIFT descriptors from ``images`` renders spread over
    ``seeds`` (320x240, hfov 90 deg)."""
    rng = np.random.default_rng(rng_seed)
    K = np.array([[160.0, 0.0, 160.0], [0.0, 160.0, 120.0], [0.0, 0.0, 1.0]])
    out = []
    per_seed = math.ceil(images / len(seeds))
    for seed in seeds:
        world = World(seed)
        renderer = create_renderer(world, backend)
        try:
            for _ in range(per_seed):
                x, y = rng.uniform(0, world.tile_m, 2)
                mount = float(rng.choice([90.0, 90.0, 0.0, 30.0, 60.0]))
                alt = float(rng.uniform(10, 50))
                pos = np.array([x, y, float(world.ground_height(x, y)) + alt])
                roll, pitch = rng.normal(0, math.radians(5), 2)
                yaw = rng.uniform(-math.pi, math.pi)
                c, R = camera_pose_from_vehicle(pos, roll, pitch, yaw, mount)
                img = renderer.render(c, R, K, 320, 240)
                fs = extract(img, ExtractorOptions(max_features=800))
                out.append(fs.descriptors)
        finally:
            renderer.close()
    return np.concatenate(out).astype(np.float32)


def fit_basis(desc: np.ndarray, dim: int = 32, clip_sigma: float = 4.0
              ) -> tuple[PcaBasis, float]:
    """PCA of ``(M, 128)`` descriptors -> (:class:`PcaBasis` with ``dim`` components,
    fraction of variance explained)."""
    mean = desc.mean(axis=0)
    x = desc - mean
    cov = (x.T @ x) / len(x)
    evals, evecs = np.linalg.eigh(cov.astype(np.float64))
    order = np.argsort(evals)[::-1][:dim]
    comps = evecs[:, order].T
    comps *= np.sign(comps[:, :1] + 1e-12)  # deterministic signs
    proj = x @ comps.T
    steps = clip_sigma * proj.std(axis=0) / 127.0
    return PcaBasis.make(mean, comps, steps), float(evals[order].sum() / evals.sum())


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dim", type=int, default=32)
    ap.add_argument("--images", type=int, default=160)
    ap.add_argument("--seeds", type=int, nargs="+", default=list(TRAIN_SEEDS))
    ap.add_argument("--out", type=Path, default=DEFAULT_BASIS)
    args = ap.parse_args(argv)
    t0 = time.time()
    desc = training_descriptors(tuple(args.seeds), args.images)
    basis, explained = fit_basis(desc, args.dim)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    basis.save(args.out)
    again = PcaBasis.load(args.out)
    info = {"descriptors": int(len(desc)), "dim": args.dim, "seeds": args.seeds,
            "images": args.images, "explained_variance": round(explained, 4),
            "basis_id": again.basis_id, "bytes": args.out.stat().st_size,
            "seconds": round(time.time() - t0, 1)}
    args.out.with_suffix(".json").write_text(json.dumps(info, indent=2) + "\n")
    print(json.dumps(info))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
