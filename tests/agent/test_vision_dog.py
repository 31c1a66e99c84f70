"""The native-grid SIFT detector (agent.vision.dog): sub-pixel position and scale of a
known blob, orientation that follows the image's rotation, descriptors that match across a
rotation, both front ends on a rendered view; the fast front end (dog.sift): the reference
detector's keypoints, OpenCV's descriptors on them, nothing above the horizon row."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from agent.vision import dog
from agent.vision.features import ExtractorOptions, extract, extractor_for, horizon_top_row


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


def _texture(seed: int = 3) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = np.zeros((240, 320), np.float32)
    for s in (1.5, 3.0, 6.0):
        img += cv2.GaussianBlur(rng.normal(0, 1, (240, 320)).astype(np.float32), (0, 0), s) * s
    return (255 * (img - img.min()) / np.ptp(img)).astype(np.uint8)


def test_orientation_follows_the_image_rotation_and_descriptors_match() -> None:
    img = _texture()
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


@pytest.mark.parametrize("seed", [3, 4])
def test_fast_front_end_has_the_reference_keypoints_and_opencvs_descriptors(seed: int) -> None:
    img = _texture(seed)
    kp, desc = dog.sift(img, 400)
    ref = dog.best(dog.detect(img), 400)
    # the same keypoints (orientations only for the kept ones change no row); angles to
    # float32 rounding (gradient magnitudes computed once per layer in float32)
    assert kp.shape == ref.shape and len(kp) == 400
    np.testing.assert_array_equal(kp[:, [0, 1, 2, 4, 5]], ref[:, [0, 1, 2, 4, 5]])
    np.testing.assert_allclose(kp[:, 3], ref[:, 3], rtol=0, atol=1e-4)
    # OpenCV's descriptor on the same keypoints (its own pyramid of the same image):
    # whole numbers 0..255, equal but for a rounding step here and there
    cv = dog.describe(img, kp)
    assert np.all(desc == np.round(desc)) and desc.min() >= 0 and desc.max() <= 255
    diff = np.abs(cv - desc)
    assert diff.max() <= 1.0 and np.mean(diff > 0) < 1e-3
    # upright: the same positions, angle 0, one row per position
    ku, du = dog.sift(img, 400, upright=True)
    assert np.all(ku[:, 3] == 0.0) and len(np.unique(np.round(ku[:, :2], 6), axis=0)) == len(ku)
    np.testing.assert_allclose(du, dog.describe(img, ku), atol=1.0)


def test_doubled_image_front_end_matches_opencvs_descriptor_and_keeps_below_top_row() -> None:
    img = _texture(5)
    kp, desc = dog.sift(img, 300, sigma=0.8, upsample=True, upright=True)
    assert len(kp) == 300
    # OpenCV's descriptor on the doubled image (its octave -1) at the same keypoints
    sift = cv2.SIFT_create(sigma=1.6)  # type: ignore[attr-defined]
    cvk = [cv2.KeyPoint(float(r[0]), float(r[1]), float(r[2]), 0.0, float(r[4]),
                        (int(r[5]) & ~255) | ((int(r[5]) - 1) & 255)) for r in kp]
    out_k, cv = sift.compute(img, cvk)
    assert len(out_k) == len(kp)
    assert np.mean(np.abs(cv - desc) > 1.0) < 0.02  # bilinear doubling: a few bins differ
    top = 100
    kt, dt = dog.sift(img, 300, sigma=0.8, upsample=True, upright=True, top_row=top)
    assert len(kt) > 100 and kt[:, 1].min() >= top
    # away from the cut the keypoints are those of the whole image
    far = kp[kp[:, 1] > top + 20]
    near = kt[kt[:, 1] > top + 20]
    common = {tuple(np.round(r[:3], 3)) for r in far} & {tuple(np.round(r[:3], 3)) for r in near}
    assert len(common) > 0.9 * min(len(far), len(near))


def test_horizon_row_of_a_forward_camera() -> None:
    K = np.array([[160.0, 0, 160], [0, 160, 120], [0, 0, 1]])
    # level: the horizon through the principal point, minus the margin
    assert horizon_top_row(K, (320, 240), 0.0, 0.0, 0.0, margin_px=12) == 108
    # nose up 5 deg: the horizon moves down by fy tan(5 deg)
    up = horizon_top_row(K, (320, 240), 0.0, 0.0, math.radians(5), margin_px=0)
    assert up == math.floor(120 + 160 * math.tan(math.radians(5)))
    # rolled: the horizon's high end at the image edge
    r = horizon_top_row(K, (320, 240), 0.0, math.radians(3), 0.0, margin_px=0)
    assert r == math.floor(120 - 160 * math.tan(math.radians(3)))
    # looking down 45 deg or more, or the horizon above the image: every row
    assert horizon_top_row(K, (320, 240), 90.0, 0.0, 0.0) == 0
    assert horizon_top_row(K, (320, 240), 40.0, 0.0, 0.0) == 0
    assert horizon_top_row(K, (320, 240), 30.0, 0.0, 0.0) == math.floor(
        120 - 160 * math.tan(math.radians(30)) - 12)
    assert extractor_for(0.0).upright and not extractor_for(30.0).upright
