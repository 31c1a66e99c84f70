"""Extraction benchmark: CPU ms per 320x240 frame of the front-end variants, same images,
interleaved in one run (so the ratio holds on a shared, loaded machine).

Variants (``ExtractorOptions``): ``opencv`` (OpenCV SIFT as it is: image doubled first, the
extractor before issue 11), ``native_reference`` (:func:`agent.vision.dog.detect` on the
native grid + OpenCV's descriptor: the downward default before the fast front end),
``native`` (the downward default: :func:`agent.vision.dog.sift`, the same keypoints and
descriptors, orientations and descriptors only for the features kept), ``native_upright``
(no orientation assignment; for reference only: a downward camera's image rotation is the
unknown relative yaw), ``doubled`` (the fast front end on the doubled image, oriented),
``forward`` (the forward default: doubled image, gravity-upright, only below the horizon of
the view's IMU attitude, ``horizon_top_row``). Images: the rendered views of
bench/featurelink.py (downward camera at 20 m and forward camera at 40 m, bench world
seeds). Process CPU time, one OpenCV thread, median over frames of the per-frame mean over
``--repeats``; per camera (``by_camera``) as well: the agent's default for a camera is
``native`` (down) and ``forward`` (fwd).

    .venv/bin/python bench/extract.py [--frames 24] [--repeats 3] [--max-features 500]
"""

from __future__ import annotations

import argparse
import json
import os
import time
from typing import Any

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import cv2
import numpy as np

from agent.vision.features import ExtractorOptions, extract, horizon_top_row
from bench.featurelink import make_pairs

VARIANTS: dict[str, dict[str, Any]] = {
    "opencv": {"upsample": True, "reference": True},
    "native_reference": {"reference": True},
    "native": {},
    "native_upright": {"upright": True},
    "doubled": {"upsample": True},
    "forward": {"upsample": True, "upright": True},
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
    imgs: list[tuple[str, np.ndarray, int]] = []  # camera, image, top row of its horizon
    for setup, seed in (("down20", args.seed), ("fwd40", args.seed + 1000)):
        for p in make_pairs(setup, half, seed):
            for img, v in ((p.img_own, p.own), (p.img_nbr, p.nbr)):
                top = horizon_top_row(v.K, (img.shape[1], img.shape[0]), v.mount_pitch_deg,
                                      v.roll_rad, v.pitch_rad)
                imgs.append((setup, img, top))
    opts = {k: ExtractorOptions(max_features=args.max_features, **kw)
            for k, kw in VARIANTS.items()}

    def top_of(k: str, top: int) -> int:
        return top if k == "forward" else 0

    for o in opts.values():  # kernels compiled / loaded outside the timings
        extract(imgs[0][1], o)
        extract(imgs[-1][1], o, imgs[-1][2])
    ms: dict[str, list[float]] = {k: [] for k in opts}
    counts: dict[str, list[int]] = {k: [] for k in opts}
    for _, img, top in imgs:
        for k, o in opts.items():
            t0 = time.process_time()
            for _ in range(args.repeats):
                fs = extract(img, o, top_of(k, top))
            ms[k].append((time.process_time() - t0) * 1e3 / args.repeats)
            counts[k].append(fs.n)
    med = {k: float(np.median(v)) for k, v in ms.items()}
    cams = sorted({c for c, _, _ in imgs})
    by_camera = {c: {k: round(float(np.median([m for (cc, _, _), m in zip(imgs, v, strict=True)
                                                if cc == c])), 2) for k, v in ms.items()}
                 for c in cams}
    out = {
        "frames": len(imgs), "repeats": args.repeats, "max_features": args.max_features,
        "extract_ms_median": {k: round(v, 2) for k, v in med.items()},
        "extract_ms_mean": {k: round(float(np.mean(v)), 2) for k, v in ms.items()},
        "ratio_to_opencv": {k: round(v / med["opencv"], 3) for k, v in med.items()},
        "by_camera_ms_median": by_camera,
        "agent_default_ms_median": {"down20": by_camera["down20"]["native"],
                                    "fwd40": by_camera["fwd40"]["forward"]},
        "features_median": {k: int(np.median(v)) for k, v in counts.items()},
        "load_avg_1min": round(os.getloadavg()[0], 2),
    }
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
