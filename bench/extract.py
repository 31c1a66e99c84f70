"""Extraction benchmark: CPU ms per 320x240 frame of the front-end variants, same images,
interleaved in one run (so the ratio holds on a shared, loaded machine).

Variants: ``opencv`` (OpenCV SIFT as it is: image doubled first, the extractor before
issue 11), ``native`` (the default: :mod:`agent.vision.dog`, the same scales on the native
grid), ``native_upright`` (no orientation assignment; for reference only: the swarm's
relative yaw is unknown). Images: the rendered views of bench/featurelink.py (downward
camera at 20 m and forward camera at 40 m, bench world seeds). Process CPU time, one
OpenCV thread, median over frames of the per-frame mean over ``--repeats``.

    .venv/bin/python bench/extract.py [--frames 24] [--repeats 3] [--max-features 500]
"""

from __future__ import annotations

import argparse
import json
import os
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import cv2
import numpy as np

from agent.vision.features import ExtractorOptions, extract
from bench.featurelink import make_pairs

VARIANTS: dict[str, tuple[bool, bool]] = {  # name: (upsample, upright)
    "opencv": (True, False),
    "native": (False, False),
    "native_upright": (False, True),
}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=24, help="images (half down, half fwd)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--max-features", type=int, default=500,
                    help="features kept per frame (the agent keeps 500)")
    ap.add_argument("--seed", type=int, default=7)
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)
    half = max(1, args.frames // 4)
    imgs: list[np.ndarray] = []
    for setup, seed in (("down20", args.seed), ("fwd40", args.seed + 1000)):
        for p in make_pairs(setup, half, seed):
            imgs += [p.img_own, p.img_nbr]
    opts = {k: ExtractorOptions(max_features=args.max_features, upsample=up, upright=upr)
            for k, (up, upr) in VARIANTS.items()}
    for o in opts.values():  # kernels compiled / loaded outside the timings
        extract(imgs[0], o)
    ms: dict[str, list[float]] = {k: [] for k in opts}
    counts: dict[str, list[int]] = {k: [] for k in opts}
    for img in imgs:
        for k, o in opts.items():
            t0 = time.process_time()
            for _ in range(args.repeats):
                fs = extract(img, o)
            ms[k].append((time.process_time() - t0) * 1e3 / args.repeats)
            counts[k].append(fs.n)
    med = {k: float(np.median(v)) for k, v in ms.items()}
    out = {
        "frames": len(imgs), "repeats": args.repeats, "max_features": args.max_features,
        "extract_ms_median": {k: round(v, 2) for k, v in med.items()},
        "extract_ms_mean": {k: round(float(np.mean(v)), 2) for k, v in ms.items()},
        "ratio_to_opencv": {k: round(v / med["opencv"], 3) for k, v in med.items()},
        "features_median": {k: int(np.median(v)) for k, v in counts.items()},
        "load_avg_1min": round(os.getloadavg()[0], 2),
    }
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
