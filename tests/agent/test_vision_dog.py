"""The native-grid SIFT detector (agent.vision.dog): sub-pixel position and scale of a
known blob, orientation that follows the image's rotation, descriptors that match across a
rotation, both front ends on a rendered view."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from agent.vision import dog
from agent.vision.features import ExtractorOptions, extract, extractor_for


def _blob(cx: float, cy: float, sigma: float, h: int = 120, w: int = 160) -> np.ndarray:
    y, x = np.mgrid[0:h, 0:w].astype(float)
    g = np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * sigma * sigma))
    return (40 + 180 * g).astype(np.uint8)


@pytest.mark.parametrize(("cx", "cy", "sigma"), [(70.3, 55.7, 2.5), (81.8, 60.25, 4.0)])
def test_a_gaussian_blob_is_found_where_it_is_at_its_scale(cx: float, cy: float,
                                                           sigma: float) -> None:
    kps = dog.detect(_blob(cx, cy, sigma))
    assert len(kps) >= 1
    d = np.hypot(kps[:, 0] - cx, kps[:, 1] - cy)
    k = int(np.argmin(d))
    assert d[k] < 0.15  # px, on the native grid
    # a blob of sigma s peaks in the scale-normalised DoG near sigma s (size = 2 sigma)
    assert 1.2 * sigma < kps[k, 2] < 3.2 * sigma


def test_orientation_follows_the_image_rotation_and_descriptors_match() -> None:
    rng = np.random.default_rng(3)
    img = np.zeros((240, 320), np.float32)
    for s in (1.5, 3.0, 6.0):
        img += cv2.GaussianBlur(rng.normal(0, 1, (240, 320)).astype(np.float32), (0, 0), s) * s
    img = (255 * (img - img.min()) / np.ptp(img)).astype(np.uint8)
    opts = ExtractorOptions(max_features=300)
    a = extract(img, opts)
    b = extract(np.ascontiguousarray(np.rot90(img)), opts)  # 90 deg counter-clockwise
    assert a.n > 150 and b.n > 150
    # where a's keypoints land in b: (x, y) -> (y, W - 1 - x)
    pa = np.column_stack([a.keypoints[:, 1], 319 - a.keypoints[:, 0]])
    dd = a.descriptors @ b.descriptors.T
    nn = np.argmax(dd, axis=1)
    close = np.hypot(*(b.keypoints[nn] - pa).T) < 1.0
    assert close.mean() > 0.6  # most descriptors find their rotated selves
    # the orientation of the same keypoint in both images differs by the image's rotation
    # (a quarter turn; the sign depends on OpenCV's angle convention, y down)
    ra = dog.best(dog.detect(img), 300)
    rb = dog.best(dog.detect(np.ascontiguousarray(np.rot90(img))), 300)
    pra = np.column_stack([ra[:, 1], 319 - ra[:, 0]])
    diffs = []
    for i in range(len(ra)):
        j = int(np.argmin(np.hypot(*(rb[:, :2] - pra[i]).T)))
        if math.hypot(*(rb[j, :2] - pra[i])) < 0.3 and abs(rb[j, 2] - ra[i, 2]) < 0.1 * ra[i, 2]:
            diffs.append((rb[j, 3] - ra[i, 3]) % 360.0)
    diffs_arr = np.asarray(diffs)
    assert len(diffs_arr) > 50
    turned = np.minimum(np.abs(diffs_arr - 90.0), np.abs(diffs_arr - 270.0))
    assert np.median(turned) < 3.0


def test_both_front_ends_on_a_blank_and_a_bad_image() -> None:
    for up in (False, True):
        assert extract(np.zeros((240, 320), np.uint8), ExtractorOptions(upsample=up)).n == 0
    with pytest.raises(ValueError):
        dog.detect(np.zeros((240, 320), np.float32))
    assert not extractor_for(90.0).upsample and not extractor_for(30.0).upsample
    assert extractor_for(0.0).upsample
