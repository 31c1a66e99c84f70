"""World and renderers: determinism, frame conventions, CV vs GL agreement, matchability."""

from __future__ import annotations

import math
import os

import cv2
import numpy as np
import pytest

import sim_bridge.render as render_mod
from protocol.geometry import euler_to_rotation, mount_rotation
from protocol.mission import CameraConfig, load_mission
from sim_bridge.render import R_ENU_NED, Renderer, camera_pose_from_vehicle, create_renderer
from sim_bridge.simulator import SimOptions, Simulator, find_free_port_base
from sim_bridge.world import World

K = CameraConfig().intrinsics()


def _gl(world: World, reason: str | None) -> Renderer:
    """The GL renderer; skips (naming the capability) only where no GL context exists
    (``reason``: the ``gl_reason`` fixture)."""
    if reason is not None:
        pytest.skip(f"capability missing: {reason}")
    return create_renderer(world, "gl")


def _auto(world: World, reason: str | None) -> Renderer:
    """The "auto" renderer, which must be GL wherever a GL context can be made (a silent
    fallback to the CV renderer would hide the GL path from every test)."""
    r = create_renderer(world, "auto")
    assert r.backend == ("gl" if reason is None else "cv"), reason
    print(f"renderer backend: {r.backend}")
    return r


@pytest.fixture(scope="module")
def world() -> World:
    return World(1)


@pytest.fixture(scope="module")
def flat() -> World:
    return World(3, relief_m=0.0, trees=False)


def test_world_is_deterministic_and_periodic(world: World) -> None:
    again = World(1)
    assert np.array_equal(world.albedo, again.albedo)
    assert np.array_equal(world.trees, again.trees)
    other = World(5, texture_px=512)
    assert other.albedo.shape == (512, 512)
    x = np.array([3.3, 100.0, -50.2])
    y = np.array([7.1, -20.0, 33.3])
    h = world.ground_height(x, y)
    assert np.allclose(h, world.ground_height(x + world.tile_m, y - 2 * world.tile_m), atol=1e-4)
    assert isinstance(world.ground_height(1.0, 2.0), float)
    assert 2.0 < float(world.heights.max() - world.heights.min()) < 20.0  # real relief
    assert len(world.trees) > 100 and np.all(world.trees[:, 3] > 3.0)
    assert np.allclose(world.trees[:, 2], world.ground_height(world.trees[:, 0],
                                                              world.trees[:, 1]), atol=1e-4)


def test_camera_pose_conventions() -> None:
    # level, heading north, downward camera: optical axis down, image top towards north
    c, R = camera_pose_from_vehicle(np.array([1.0, 2.0, 20.0]), 0.0, 0.0, 0.0, 90.0)
    assert np.allclose(c, [1, 2, 20])
    assert np.allclose(R[:, 2], [0, 0, -1], atol=1e-12)  # z forward = down
    assert np.allclose(-R[:, 1], [0, 1, 0], atol=1e-12)  # -y (image up) = north
    assert np.allclose(R[:, 0], [1, 0, 0], atol=1e-12)  # x right = east
    # forward camera heading east (yaw 90 deg NED): looks along +x ENU
    _, R = camera_pose_from_vehicle(np.zeros(3), 0.0, 0.0, math.pi / 2, 0.0)
    assert np.allclose(R[:, 2], [1, 0, 0], atol=1e-12)
    assert np.allclose(R[:, 0], [0, -1, 0], atol=1e-12)  # right of east-facing is south
    # nose-up pitch raises a forward camera's axis; right roll lowers the right side
    _, R = camera_pose_from_vehicle(np.zeros(3), 0.0, 0.2, 0.0, 0.0)
    assert R[2, 2] == pytest.approx(math.sin(0.2))
    _, R = camera_pose_from_vehicle(np.zeros(3), 0.2, 0.0, 0.0, 0.0)
    assert R[2, 0] == pytest.approx(-math.sin(0.2))
    # composition matches the camera seam's own helpers
    Rb = euler_to_rotation(0.1, -0.2, 0.7) @ mount_rotation(30.0)
    _, R = camera_pose_from_vehicle(np.zeros(3), 0.1, -0.2, 0.7, 30.0)
    assert np.allclose(R, R_ENU_NED @ Rb)
    assert np.allclose(R.T @ R, np.eye(3))


def _shift_px(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    (dx, dy), _ = cv2.phaseCorrelate(a.astype(np.float64), b.astype(np.float64))
    return dx, dy


@pytest.mark.parametrize("backend", ["cv", "gl"])
def test_pinhole_geometry_on_flat_ground(flat: World, backend: str, gl_reason: str | None
                                        ) -> None:
    """Moving a downward camera 1 m east at 20 m shifts the image fx/20 px to the left."""
    r = create_renderer(flat, "cv") if backend == "cv" else _gl(flat, gl_reason)
    try:
        c, R = camera_pose_from_vehicle(np.array([10.0, 10.0, 20.0]), 0, 0, 0, 90)
        a = r.render(c, R, K, 320, 240)
        b = r.render(c + [1.0, 0.0, 0.0], R, K, 320, 240)
        n = r.render(c + [0.0, 1.0, 0.0], R, K, 320, 240)
    finally:
        r.close()
    assert a.shape == (240, 320) and a.dtype == np.uint8
    dx, dy = _shift_px(a, b)
    assert dx == pytest.approx(-K[0, 0] / 20.0, abs=0.15) and abs(dy) < 0.15
    dx, dy = _shift_px(a, n)  # north is image up: content moves down
    assert dy == pytest.approx(K[1, 1] / 20.0, abs=0.15) and abs(dx) < 0.15


def test_cv_and_gl_agree_on_flat_ground(flat: World, gl_reason: str | None) -> None:
    gl = _gl(flat, gl_reason)
    cv = create_renderer(flat, "cv")
    assert (gl.backend, cv.backend) == ("gl", "cv")
    poses = [((10, 20, 20), 0.0, 0.0, 0.0, 90.0), ((10, 20, 20), 0.1, -0.15, 1.0, 90.0),
             ((-300, 1000, 40), 0.05, 0.0, 2.0, 30.0), ((5, 5, 40), 0.0, 0.0, 0.5, 0.0)]
    try:
        for pos, roll, pitch, yaw, mount in poses:
            c, R = camera_pose_from_vehicle(np.array(pos, float), roll, pitch, yaw, mount)
            a = gl.render(c, R, K, 320, 240).astype(float)
            b = cv.render(c, R, K, 320, 240).astype(float)
            assert np.abs(a - b).mean() < 2.0, pos
            assert np.corrcoef(a.ravel(), b.ravel())[0, 1] > 0.995, pos
    finally:
        gl.close()
        cv.close()


def test_bad_pose_is_refused(flat: World) -> None:
    r = create_renderer(flat, "cv")
    with pytest.raises(ValueError):
        r.render(np.array([0, 0, np.nan]), np.eye(3), K, 320, 240)
    with pytest.raises(ValueError):
        r.render(np.zeros(3), 2 * np.eye(3), K, 320, 240)
    with pytest.raises(ValueError):
        create_renderer(flat, "vulkan")


def test_world_is_matchable_down_and_forward(world: World, gl_reason: str | None) -> None:
    """300+ SIFT features per 320x240 view, downward from 20 m and forward from 40 m."""
    r = _auto(world, gl_reason)
    sift = cv2.SIFT_create()
    try:
        for alt, mount in ((20.0, 90.0), (40.0, 0.0)):
            for x, y, yaw in ((37.0, 55.0, 0.3), (-410.0, 230.0, 2.5)):
                pos = np.array([x, y, world.ground_height(x, y) + alt])
                c, R = camera_pose_from_vehicle(pos, 0.0, 0.0, yaw, mount)
                img = r.render(c, R, K, 320, 240)
                assert len(sift.detect(img)) >= 300, (r.backend, alt, mount, x, y)
    finally:
        r.close()


def _relative_pose_errors(r, c1, R1, c2, R2) -> tuple[int, float, float]:
    """SIFT + ratio test + 5-point MAGSAC between two renders; (inliers, rot err deg,
    translation direction err deg) against the known poses."""
    sift = cv2.SIFT_create()
    a = r.render(c1, R1, K, 320, 240)
    b = r.render(c2, R2, K, 320, 240)
    k1, d1 = sift.detectAndCompute(a, None)
    k2, d2 = sift.detectAndCompute(b, None)
    good = [m for m, n in cv2.BFMatcher().knnMatch(d1, d2, k=2) if m.distance < 0.8 * n.distance]
    x1 = np.float64([k1[g.queryIdx].pt for g in good])
    x2 = np.float64([k2[g.trainIdx].pt for g in good])
    E, mask = cv2.findEssentialMat(x1, x2, K, cv2.USAC_MAGSAC, 0.999, 1.0)
    _, R, t, _ = cv2.recoverPose(E, x1, x2, K, mask=mask)
    R21 = R2.T @ R1  # camera 1 -> camera 2 (OpenCV frames)
    t21 = R2.T @ (c1 - c2)
    t21 /= np.linalg.norm(t21)
    rot = math.degrees(math.acos(np.clip((np.trace(R.T @ R21) - 1) / 2, -1, 1)))
    tdir = math.degrees(math.acos(np.clip(float(t.ravel() @ t21), -1, 1)))
    return int(mask.sum()), rot, tdir


def test_rendered_pairs_give_correct_essential_matrix_poses(world: World,
                                                          gl_reason: str | None) -> None:
    """Relief and trees make the 5-point method work on rendered pairs (6-10 m baselines)."""
    r = _auto(world, gl_reason)
    try:
        for x, y in ((37.0, 55.0), (-410.0, 230.0)):
            g = world.ground_height(x, y)
            for alt, mount, off in ((20.0, 90.0, (6.0, 2.0)), (40.0, 30.0, (6.0, 8.0))):
                c1, R1 = camera_pose_from_vehicle(np.array([x, y, g + alt]), 0, 0, 0.3, mount)
                c2, R2 = camera_pose_from_vehicle(
                    np.array([x + off[0], y + off[1], g + alt + 0.5]), 0.03, 0.05, 0.4, mount)
                inliers, rot, tdir = _relative_pose_errors(r, c1, R1, c2, R2)
                assert inliers >= 100, (x, y, mount)
                assert rot < 1.0 and tdir < 3.0, (x, y, mount, rot, tdir)
    finally:
        r.close()


def test_gl_is_covered_where_required(gl_reason: str | None) -> None:
    """CI sets ``SWARMSIGHT_REQUIRE_GL=1`` after installing Mesa: there a missing GL context is
    a failure, not a skip, so the GL renderer cannot drop out of coverage unnoticed."""
    if os.environ.get("SWARMSIGHT_REQUIRE_GL") == "1":
        assert gl_reason is None, f"GL required but unavailable: {gl_reason}"
    elif gl_reason is not None:
        pytest.skip(f"capability missing: {gl_reason}")


def test_auto_falls_back_to_cv_without_egl(flat: World, monkeypatch) -> None:
    def no_egl(world):
        raise RuntimeError("EGL: no display, no device")

    monkeypatch.setattr(render_mod, "GLRenderer", no_egl)
    r = render_mod.create_renderer(flat, "auto")
    assert r.backend == "cv"
    with pytest.raises(RuntimeError):
        render_mod.create_renderer(flat, "gl")  # an explicit request is not silently changed


def test_simulator_frames_with_the_cv_fallback() -> None:
    frames: list = []
    opts = SimOptions(render="inline", render_backend="cv", port_base=find_free_port_base(3),
                      frame_sinks=[frames.append])
    with Simulator(load_mission("triangle3"), opts) as sim:
        assert sim.render_backend == "cv"
        sim.advance(1.05)
    assert sorted({f.vehicle_id for f in frames}) == [0, 1, 2]
    assert all(f.image.shape == (240, 320) for f in frames)
    assert [f.sequence for f in frames if f.vehicle_id == 0] == [0, 1]
