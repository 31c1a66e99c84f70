"""Onboard camera rendering of a :class:`~sim_bridge.world.World`.

Two backends share one pinhole model (OpenCV convention: pixel ``(u, v)`` with integer
coordinates at pixel centres, ``[u, v, 1]^T ~ K @ p_cam``, camera axes x right, y down,
z forward) and one shading model (albedo x (ambient + diffuse x max(0, n . sun)), then
exponential haze with distance):

- ``"gl"``: moderngl on headless EGL (Mesa llvmpipe works): relief, 3-D trees, trilinear
  anisotropic texture filtering. The default.
- ``"cv"``: pure numpy/OpenCV ray casting of the textured terrain (no trees), with
  per-pixel mip level selection. The fallback where EGL is unavailable.

``create_renderer(world, backend="auto")`` picks gl and falls back to cv.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

import cv2
import numpy as np

from protocol.geometry import euler_to_rotation, mount_rotation
from sim_bridge.world import AMBIENT, DIFFUSE, FOG_DISTANCE_M, HAZE, SUN_DIR, World

if TYPE_CHECKING:  # the GL backend imports moderngl only when it is created
    import moderngl

#: ENU <-> NED axis swap (its own inverse): v_enu = R_ENU_NED @ v_ned
R_ENU_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])

NEAR_M = 0.1
FAR_M = 12000.0
MAX_ANISO = 4  # texture taps along the pixel footprint's major axis (both backends)
TREE_RADIUS_M = 400.0  # trees are drawn up to this distance from the camera
TREE_LOD_M = 120.0  # beyond this, trees use a low-poly mesh


def camera_pose_from_vehicle(pos_enu: np.ndarray, roll_rad: float, pitch_rad: float,
                             yaw_ned_rad: float, mount_pitch_deg: float
                             ) -> tuple[np.ndarray, np.ndarray]:
    """Camera pose in the ENU world from a vehicle pose.

    ``pos_enu``: (3,) vehicle position, ENU metres (the camera sits at the body origin).
    ``roll_rad, pitch_rad, yaw_ned_rad``: body FRD attitude w.r.t. NED (ZYX Euler,
    yaw measured from north towards east), as in :func:`protocol.geometry.euler_to_rotation`.
    ``mount_pitch_deg``: optical axis below body forward
    (:func:`protocol.geometry.mount_rotation`).
    Returns ``(cam_pos_world (3,), R_world_cam (3, 3))``; the columns of ``R_world_cam``
    are the OpenCV camera axes expressed in ENU.
    """
    R_ned_body = euler_to_rotation(roll_rad, pitch_rad, yaw_ned_rad)
    R_world_cam = R_ENU_NED @ R_ned_body @ mount_rotation(mount_pitch_deg)
    return np.asarray(pos_enu, dtype=np.float64).reshape(3).copy(), R_world_cam


class Renderer(Protocol):
    """Renders grayscale pinhole images of a world."""

    backend: str

    def render(self, cam_pos_world: np.ndarray, R_world_cam: np.ndarray, K: np.ndarray,
               width: int, height: int) -> np.ndarray:
        """``(height, width)`` uint8 image from a camera at ``cam_pos_world`` (ENU, m) with
        orientation ``R_world_cam`` (columns = OpenCV camera axes in ENU), intrinsics K."""
        ...

    def close(self) -> None:
        """Release the renderer's resources (GL context, caches)."""
        ...


def anisotropic_taps(R_world_cam: np.ndarray) -> int:
    """Texture taps per pixel for a camera orientation (the same rule in both backends):
    1 for cameras within 35 deg of straight down (footprints nearly round), else
    :data:`MAX_ANISO`."""
    down = -float(np.asarray(R_world_cam)[2, 2])  # cos of the optical axis' angle to nadir
    return 1 if down > math.cos(math.radians(35.0)) else MAX_ANISO


def _check_pose(cam_pos_world: np.ndarray, R_world_cam: np.ndarray, K: np.ndarray,
                width: int, height: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    c = np.asarray(cam_pos_world, dtype=np.float64).reshape(3)
    R = np.asarray(R_world_cam, dtype=np.float64).reshape(3, 3)
    Km = np.asarray(K, dtype=np.float64).reshape(3, 3)
    if not (np.all(np.isfinite(c)) and np.all(np.isfinite(R)) and np.all(np.isfinite(Km))):
        raise ValueError("camera pose and intrinsics must be finite")
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-4:
        raise ValueError("R_world_cam must be a rotation matrix")
    if not (16 <= int(width) <= 4096 and 16 <= int(height) <= 4096):
        raise ValueError(f"image size {width}x{height} out of range")
    return c, R, Km


# ----------------------------------------------------------------------------- CV backend


def _remap_points(img: np.ndarray, col: np.ndarray, row: np.ndarray) -> np.ndarray:
    """Bilinear samples of a periodic image at flat float pixel coordinates (OpenCV pixel
    centres); float32 result. cv2.remap needs 2-D maps below 32767 columns: pad and fold."""
    cnt = col.size
    cols = 1024
    pad = (-cnt) % cols
    # BORDER_WRAP wraps any integer pixel index, so no modulo is needed here
    mu = np.zeros(cnt + pad, np.float32)
    mv = np.zeros(cnt + pad, np.float32)
    mu[:cnt] = col
    mv[:cnt] = row
    val = cv2.remap(img, mu.reshape(-1, cols), mv.reshape(-1, cols), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_WRAP)
    return val.reshape(-1)[:cnt].astype(np.float32)


class CVRenderer:
    """Pure numpy/OpenCV terrain ray caster (no trees), deterministic: the fallback where no
    EGL context can be created."""

    backend = "cv"

    def __init__(self, world: World) -> None:
        self.world = world
        levels = [world.albedo]
        while levels[-1].shape[0] > 1:
            a = levels[-1]
            levels.append(cv2.resize(a, (a.shape[1] // 2, a.shape[0] // 2),
                                     interpolation=cv2.INTER_AREA))
        self._mips = levels
        self._rays: dict[tuple[float, ...], np.ndarray] = {}

    def _camera_rays(self, K: np.ndarray, width: int, height: int) -> np.ndarray:
        key = (width, height, *np.round(K.ravel(), 9))
        if key not in self._rays:
            u, v = np.meshgrid(np.arange(width, dtype=np.float64),
                               np.arange(height, dtype=np.float64))
            pix = np.stack([u, v, np.ones_like(u)], axis=-1)
            self._rays[key] = pix @ np.linalg.inv(K).T  # (H, W, 3), z = 1
        return self._rays[key]

    def _sample(self, u: np.ndarray, v: np.ndarray,
                groups: list[tuple[int, np.ndarray, np.ndarray]]) -> np.ndarray:
        """Trilinear samples of the albedo pyramid at level-0 texel coords (u=col, v=row);
        ``groups``: (mip level, pixel indices, fraction towards the next level)."""
        out = np.zeros(u.shape, np.float32)
        top = len(self._mips) - 1
        for lev, idx, frac in groups:
            ui, vi = u[idx], v[idx]
            s0 = float(2 ** lev)
            acc = (1.0 - frac) * _remap_points(self._mips[lev], (ui + 0.5) / s0 - 0.5,
                                               (vi + 0.5) / s0 - 0.5)
            if lev < top:
                s1 = 2.0 * s0
                acc += frac * _remap_points(self._mips[lev + 1], (ui + 0.5) / s1 - 0.5,
                                            (vi + 0.5) / s1 - 0.5)
            out[idx] = acc
        return out

    @staticmethod
    def _level_groups(level: np.ndarray) -> list[tuple[int, np.ndarray, np.ndarray]]:
        lo = np.floor(level).astype(np.int32)
        order = np.argsort(lo, kind="stable")
        levels, starts = np.unique(lo[order], return_index=True)
        ends = np.append(starts[1:], len(order))
        frac = (level - lo).astype(np.float32)
        return [(int(lv), order[a:b], frac[order[a:b]])
                for lv, a, b in zip(levels, starts, ends, strict=True)]

    def _height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Bilinear terrain height at world x, y (flat arrays), as the GL height texture."""
        s = self.world.height_spacing_m
        return _remap_points(self.world.heights, x / s - 0.5, y / s - 0.5)

    def render(self, cam_pos_world: np.ndarray, R_world_cam: np.ndarray, K: np.ndarray,
               width: int, height: int) -> np.ndarray:
        """See :meth:`Renderer.render`."""
        c, R, Km = _check_pose(cam_pos_world, R_world_cam, K, width, height)
        w = self.world
        H, W = int(height), int(width)
        d = self._camera_rays(Km, W, H).reshape(-1, 3) @ R.T  # (H*W, 3) world rays
        gi = np.nonzero(d[:, 2] < -1e-6)[0]
        dg = d[gi]
        dz = -dg[:, 2]
        x0, y0 = np.mod(c[0], w.tile_m), np.mod(c[1], w.tile_m)  # the world is periodic
        # fixed-point iteration on the terrain height along each downward ray
        z = np.zeros(len(gi))
        for _ in range(4 if w.relief_m > 0 else 1):
            t = np.minimum((c[2] - z) / dz, FAR_M)
            x = x0 + t * dg[:, 0]
            y = y0 + t * dg[:, 1]
            if w.relief_m > 0:
                z = self._height(x, y).astype(np.float64)
        t = np.minimum((c[2] - z) / dz, FAR_M)
        x = x0 + t * dg[:, 0]
        y = y0 + t * dg[:, 1]
        keep = t < FAR_M
        gi, x, y, t, dg = gi[keep], x[keep], y[keep], t[keep], dg[keep]
        u_flat = np.full(H * W, np.nan)
        v_flat = np.full(H * W, np.nan)
        u_flat[gi] = x / w.texel_m - 0.5
        v_flat[gi] = y / w.texel_m - 0.5
        u, v = u_flat.reshape(H, W), v_flat.reshape(H, W)
        # mip level and footprint axis from screen-space derivatives, as the GPU does
        # np.gradient along one axis returns one array (numpy's stubs say a tuple may come)
        dux, dvx = np.asarray(np.gradient(u, axis=1)), np.asarray(np.gradient(v, axis=1))
        duy, dvy = np.asarray(np.gradient(u, axis=0)), np.asarray(np.gradient(v, axis=0))
        lx = np.hypot(dux, dvx).ravel()[gi]
        ly = np.hypot(duy, dvy).ravel()[gi]
        xmaj = lx > ly
        major_u = np.where(xmaj, dux.ravel()[gi], duy.ravel()[gi])
        major_v = np.where(xmaj, dvx.ravel()[gi], dvy.ravel()[gi])
        major = np.maximum(lx, ly)
        minor = np.minimum(lx, ly)
        ntaps = anisotropic_taps(R)
        rho = np.maximum(major / ntaps, minor)
        top = len(self._mips) - 1.001
        level = np.clip(np.log2(np.maximum(rho, 1e-9)), 0.0, top)
        bad = ~np.isfinite(level)  # the last rows before the horizon
        level[bad] = top
        major_u[bad] = major_v[bad] = 0.0
        ug, vg = u.ravel()[gi], v.ravel()[gi]
        alb = np.zeros(len(gi), np.float32)
        groups = self._level_groups(level)
        for k in range(ntaps):
            f = (k + 0.5) / ntaps - 0.5
            alb += self._sample(ug + major_u * f, vg + major_v * f, groups)
        alb /= ntaps
        if w.relief_m > 0:
            e = 1.0
            dzdx = (self._height(x + e, y) - self._height(x - e, y)) / (2 * e)
            dzdy = (self._height(x, y + e) - self._height(x, y - e)) / (2 * e)
            nrm = np.column_stack([-dzdx, -dzdy, np.ones_like(dzdx)])
            nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
            lam = np.maximum(nrm @ SUN_DIR, 0.0)
        else:
            lam = np.full(alb.shape, max(SUN_DIR[2], 0.0))
        col = alb * (AMBIENT + DIFFUSE * lam).astype(np.float32)
        dist = t * np.linalg.norm(dg, axis=1)
        fog = (1.0 - np.exp(-dist / FOG_DISTANCE_M)).astype(np.float32)
        img = np.full(H * W, HAZE, np.float32)
        img[gi] = col * (1.0 - fog) + HAZE * fog
        return np.clip(np.round(img), 0, 255).astype(np.uint8).reshape(H, W)

    def close(self) -> None:
        """Drop the cached camera rays."""
        self._rays.clear()


# ----------------------------------------------------------------------------- GL backend

_COMMON = f"""
#version 330
uniform mat3 R_cam_world;   // world (ENU) -> OpenCV camera
uniform vec4 kvec;          // fx, fy, cx, cy
uniform vec2 size;          // width, height in pixels
const float NEAR = {NEAR_M:.3f};
const float FAR = {FAR_M:.1f};
vec4 project(vec3 p_rel) {{
    vec3 pc = R_cam_world * p_rel;
    float z = pc.z;
    float xn = 2.0 * (kvec.x * pc.x + (kvec.z + 0.5) * z) / size.x - z;
    float yn = -(2.0 * (kvec.y * pc.y + (kvec.w + 0.5) * z) / size.y - z);
    float zc = z * (FAR + NEAR) / (FAR - NEAR) - 2.0 * FAR * NEAR / (FAR - NEAR);
    return vec4(xn, yn, zc, z);
}}
"""

_SHADE = f"""
#version 330
const vec3 SUN = vec3({SUN_DIR[0]:.8f}, {SUN_DIR[1]:.8f}, {SUN_DIR[2]:.8f});
const float AMB = {AMBIENT:.6f};
const float DIF = {DIFFUSE:.6f};
const float HAZE = {HAZE / 255.0:.8f};
const float FOG = {FOG_DISTANCE_M:.3f};
const float MAX_ANISO = {MAX_ANISO:.1f};
float shade(float albedo, vec3 n, float dist) {{
    float c = albedo * (AMB + DIF * max(dot(normalize(n), SUN), 0.0));
    float f = 1.0 - exp(-dist / FOG);
    return mix(c, HAZE, f);
}}
"""

_TERRAIN_VS = _COMMON + """
uniform sampler2D heights;
uniform vec2 cam_xy_mod;     // camera x, y modulo the tile (metres)
uniform float cam_z;
uniform float tile_m;
uniform float hspacing_m;
uniform float hpx;
in vec2 local_xy;            // offset from the camera, metres
out vec2 wxy;                // wrapped world x, y (metres)
out vec3 rel;
float hgt(vec2 xy) { return texture(heights, xy / tile_m).r; }
void main() {
    wxy = cam_xy_mod + local_xy;
    float z = hgt(wxy);
    rel = vec3(local_xy, z - cam_z);
    gl_Position = project(rel);
}
"""

_TERRAIN_FS = _SHADE + """
uniform sampler2D albedo;
uniform sampler2D heights;
uniform float tile_m;
uniform float tex_px;
uniform int relief;
in vec2 wxy;
in vec3 rel;
out vec4 color;
float hgt(vec2 xy) { return texture(heights, xy / tile_m).r; }
void main() {
    // manual anisotropic filtering (llvmpipe's built-in one is far slower): up to
    // MAX_ANISO trilinear taps along the footprint's major axis
    vec2 t = wxy / tile_m;
    vec2 gx = dFdx(t);
    vec2 gy = dFdy(t);
    float lx = length(gx) * tex_px;
    float ly = length(gy) * tex_px;
    vec2 major_uv = lx > ly ? gx : gy;
    float major = max(lx, ly);
    float minor = max(min(lx, ly), 1e-6);
    // TAPS is a compile-time constant (one program per tap count): llvmpipe runs any
    // data-dependent or uniform-bounded loop to its maximum
    float ntaps = float(TAPS);
    float lod = log2(max(max(major / ntaps, minor), 1e-6));
    float a = 0.0;
    for (int k = 0; k < TAPS; k++) {
        a += textureLod(albedo, t + major_uv * ((float(k) + 0.5) / ntaps - 0.5), lod).r;
    }
    a /= ntaps;
    vec3 n = vec3(0.0, 0.0, 1.0);
    if (relief != 0) {
        float dx = (hgt(wxy + vec2(1.0, 0.0)) - hgt(wxy - vec2(1.0, 0.0))) * 0.5;
        float dy = (hgt(wxy + vec2(0.0, 1.0)) - hgt(wxy - vec2(0.0, 1.0))) * 0.5;
        n = vec3(-dx, -dy, 1.0);
    }
    color = vec4(shade(a, n, length(rel)), 0.0, 0.0, 1.0);
}
"""

_TREE_VS = _COMMON + """
in vec3 vpos;        // unit mesh: xy scaled by radius, z by height
in vec3 vnorm;
in float vpart;      // 0 trunk, 1 crown
in vec3 ioff;        // instance base relative to the camera (metres)
in vec3 iparam;      // height, crown radius, albedo
out vec3 n;
out vec3 rel;
out float alb;
void main() {
    float h = iparam.x;
    float r = mix(0.03 * h + 0.08, iparam.y, vpart);
    vec3 s = vec3(r, r, h);
    rel = ioff + vpos * s;
    n = vnorm / s;
    alb = mix(0.33, iparam.z, vpart);
    gl_Position = project(rel);
}
"""

_TREE_FS = _SHADE + """
in vec3 n;
in vec3 rel;
in float alb;
out vec4 color;
void main() {
    color = vec4(shade(alb, n, length(rel)), 0.0, 0.0, 1.0);
}
"""


RINGS, SEGMENTS = 170, 200


def _polar_grid(rings: int = RINGS, segments: int = SEGMENTS) -> tuple[np.ndarray, np.ndarray]:
    """Camera-centred terrain mesh: ``(V, 2)`` float32 offsets (m) and ``(F, 3)`` indices.
    Ring radii grow geometrically from 0.4 m to beyond the far plane's useful range."""
    r = np.concatenate([[0.0], 0.4 * 1.058 ** np.arange(rings)])
    a = np.linspace(0, 2 * math.pi, segments, endpoint=False)
    xy = np.stack([np.outer(r, np.cos(a)), np.outer(r, np.sin(a))], axis=-1).reshape(-1, 2)
    idx = []
    for i in range(len(r) - 1):
        for j in range(segments):
            j1 = (j + 1) % segments
            p00, p01 = i * segments + j, i * segments + j1
            p10, p11 = (i + 1) * segments + j, (i + 1) * segments + j1
            idx.append((p00, p10, p11))
            idx.append((p00, p11, p01))
    return xy.astype(np.float32), np.array(idx, dtype=np.int32)


def _flat_mesh(tris: list[tuple[np.ndarray, np.ndarray, np.ndarray]], part: float) -> np.ndarray:
    """Non-indexed flat-shaded mesh rows ``(pos3, normal3, part)`` from triangles."""
    rows = []
    for a, b, c in tris:
        nrm = np.cross(b - a, c - a)
        nrm = nrm / (np.linalg.norm(nrm) + 1e-12)
        for p in (a, b, c):
            rows.append([*p, *nrm, part])
    return np.array(rows, dtype=np.float32)


def _prism(z0: float, z1: float, sides: int, part: float) -> np.ndarray:
    ang = np.linspace(0, 2 * math.pi, sides, endpoint=False)
    ring = np.stack([np.cos(ang), np.sin(ang)], axis=-1)
    tris = []
    for k in range(sides):
        p, q = ring[k], ring[(k + 1) % sides]
        a0, b0 = np.array([*p, z0]), np.array([*q, z0])
        a1, b1 = np.array([*p, z1]), np.array([*q, z1])
        tris += [(a0, b0, b1), (a0, b1, a1)]
    return _flat_mesh(tris, part)


def _cone(z0: float, z1: float, radius: float, sides: int, part: float) -> np.ndarray:
    ang = np.linspace(0, 2 * math.pi, sides, endpoint=False) + 0.3
    ring = np.stack([np.cos(ang), np.sin(ang)], axis=-1) * radius
    apex = np.array([0.0, 0.0, z1])
    tris = []
    for k in range(sides):
        p, q = ring[k], ring[(k + 1) % sides]
        tris.append((np.array([*p, z0]), np.array([*q, z0]), apex))
        tris.append((np.array([*q, z0]), np.array([*p, z0]), np.array([0.0, 0.0, z0])))
    return _flat_mesh(tris, part)


def _blob(zc: float, rz: float) -> np.ndarray:
    """Low-poly crown: an icosahedron subdivided once, squashed to half-height ``rz``."""
    t = (1 + 5 ** 0.5) / 2
    v = [(-1, t, 0), (1, t, 0), (-1, -t, 0), (1, -t, 0), (0, -1, t), (0, 1, t), (0, -1, -t),
         (0, 1, -t), (t, 0, -1), (t, 0, 1), (-t, 0, -1), (-t, 0, 1)]
    verts = [np.array(p, float) / np.linalg.norm(p) for p in v]
    faces = [(0, 11, 5), (0, 5, 1), (0, 1, 7), (0, 7, 10), (0, 10, 11), (1, 5, 9), (5, 11, 4),
             (11, 10, 2), (10, 7, 6), (7, 1, 8), (3, 9, 4), (3, 4, 2), (3, 2, 6), (3, 6, 8),
             (3, 8, 9), (4, 9, 5), (2, 4, 11), (6, 2, 10), (8, 6, 7), (9, 8, 1)]
    tris = []
    for a, b, c in faces:
        pa, pb, pc = verts[a], verts[b], verts[c]
        ab, bc, ca = [(x + y) / np.linalg.norm(x + y) for x, y in ((pa, pb), (pb, pc), (pc, pa))]
        tris += [(pa, ab, ca), (pb, bc, ab), (pc, ca, bc), (ab, bc, ca)]
    scale = np.array([1.0, 1.0, rz])
    off = np.array([0.0, 0.0, zc])
    return _flat_mesh([(a * scale + off, b * scale + off, c * scale + off) for a, b, c in tris],
                      1.0)


@dataclass(frozen=True)
class _TreeMesh:
    """One tree mesh on the GPU: its vertex buffer, a growable per-instance buffer and the
    vertex array drawing ``n_vertices`` vertices per instance."""

    vertices: moderngl.Buffer
    instances: moderngl.Buffer
    vao: moderngl.VertexArray
    n_vertices: int


class GLRenderer:
    """moderngl renderer on a headless EGL context (relief + instanced 3-D trees).

    Raises on creation where no EGL context can be made (:func:`create_renderer` then falls
    back to :class:`CVRenderer`).
    """

    backend = "gl"

    def __init__(self, world: World) -> None:
        import moderngl  # optional at run time: only the GL backend needs it

        self.world = world
        # the stubs type **settings as dicts; moderngl takes backend="egl" as a keyword
        settings: dict[str, Any] = {"backend": "egl"}
        ctx = moderngl.create_context(standalone=True, **settings)
        self._ctx: moderngl.Context | None = ctx
        n = world.texture_px
        self._albedo = ctx.texture((n, n), 1, np.ascontiguousarray(world.albedo).tobytes())
        self._albedo.build_mipmaps()
        self._albedo.filter = (moderngl.LINEAR_MIPMAP_LINEAR, moderngl.LINEAR)
        self._albedo.repeat_x = self._albedo.repeat_y = True
        m = world.height_px
        self._heights = ctx.texture((m, m), 1, np.ascontiguousarray(world.heights, np.float32)
                                    .tobytes(), dtype="f4")
        self._heights.filter = (moderngl.LINEAR, moderngl.LINEAR)
        self._heights.repeat_x = self._heights.repeat_y = True

        xy, idx = _polar_grid(RINGS, SEGMENTS)
        self._ring_r = np.concatenate([[0.0], 0.4 * 1.058 ** np.arange(RINGS)])
        self._zmin = float(world.heights.min())
        self._tvbo = ctx.buffer(xy.tobytes())
        self._tibo = ctx.buffer(idx.tobytes())
        self._tprogs: dict[int, moderngl.Program] = {}
        self._tvaos: dict[int, moderngl.VertexArray] = {}
        for taps in sorted({1, MAX_ANISO}):
            fs = _TERRAIN_FS.replace("#version 330", f"#version 330\nconst int TAPS = {taps};", 1)
            prog = ctx.program(vertex_shader=_TERRAIN_VS, fragment_shader=fs)
            prog["albedo"] = 0
            prog["heights"] = 1
            prog["tile_m"] = world.tile_m
            prog["tex_px"] = float(n)
            prog["relief"] = int(world.relief_m > 0)
            self._tprogs[taps] = prog
            self._tvaos[taps] = ctx.vertex_array(prog, [(self._tvbo, "2f", "local_xy")],
                                                 index_buffer=self._tibo, index_element_size=4)

        self._rprog = ctx.program(vertex_shader=_TREE_VS, fragment_shader=_TREE_FS)
        conifer = np.concatenate([_prism(0.0, 0.3, 5, 0.0), _cone(0.2, 0.62, 1.0, 7, 1.0),
                                  _cone(0.5, 1.0, 0.7, 7, 1.0)])
        broad = np.concatenate([_prism(0.0, 0.5, 5, 0.0), _blob(0.68, 0.32 / 1.0)])
        # far level of detail (beyond TREE_LOD_M): a few faces, no trunk
        conifer_far = _cone(0.2, 1.0, 1.0, 4, 1.0)
        broad_far = np.concatenate([_cone(0.68, 1.0, 1.0, 4, 1.0), _cone(0.68, 0.36, 1.0, 4,
                                                                          1.0)])
        self._meshes: list[_TreeMesh] = []
        for mesh in (conifer, broad, conifer_far, broad_far):
            vbo = ctx.buffer(mesh.tobytes())
            ibuf = ctx.buffer(reserve=16, dynamic=True)
            vao = ctx.vertex_array(self._rprog, [
                (vbo, "3f 3f 1f", "vpos", "vnorm", "vpart"),
                (ibuf, "3f 3f/i", "ioff", "iparam"),
            ])
            self._meshes.append(_TreeMesh(vbo, ibuf, vao, len(mesh)))
        t = world.trees
        rng = np.random.default_rng(world.seed + 12345)
        self._tree_alb = (rng.uniform(0.14, 0.32, len(t)) if len(t) else np.zeros(0))
        self._rep: tuple[np.ndarray, np.ndarray] | None = None
        if len(t):
            k = int(math.ceil(TREE_RADIUS_M / world.tile_m)) + 1
            offs = np.array([(i, j) for i in range(-k, k + 1) for j in range(-k, k + 1)],
                            float) * world.tile_m
            rep_xy = (t[None, :, :2].astype(np.float64) + offs[:, None, :]).reshape(-1, 2)
            attr = np.column_stack([t[:, 2], t[:, 3], t[:, 4], t[:, 5], self._tree_alb])
            self._rep = (rep_xy, np.tile(attr, (len(offs), 1)))
        self._fbo: moderngl.Framebuffer | None = None
        self._fbo_size = (0, 0)

    def _context(self) -> moderngl.Context:
        if self._ctx is None:
            raise RuntimeError("the GL renderer is closed")
        return self._ctx

    def _framebuffer(self, width: int, height: int) -> moderngl.Framebuffer:
        """The one-channel framebuffer of this size (re-created when the size changes)."""
        if self._fbo is None or self._fbo_size != (width, height):
            if self._fbo is not None:
                self._fbo.release()
            self._fbo = self._context().simple_framebuffer((width, height), components=1)
            self._fbo_size = (width, height)
        return self._fbo

    def _terrain_indices(self, c: np.ndarray, R: np.ndarray, K: np.ndarray, width: int,
                         height: int) -> int:
        """Index count of the rings that can be in view: all of them if the view reaches the
        horizon, else up to the farthest image corner's ground point (on the lowest terrain,
        so never too few), with a margin. Rings are stored innermost first."""
        total = RINGS * SEGMENTS * 6
        corners = np.array([[0, 0, 1], [width, 0, 1], [0, height, 1], [width, height, 1]], float)
        d = corners @ np.linalg.inv(K).T @ R.T
        if np.any(d[:, 2] > -0.05):
            return total
        drop = c[2] - self._zmin
        if drop <= 0:
            return total
        reach = float(np.max(drop / -d[:, 2] * np.hypot(d[:, 0], d[:, 1])))
        k = int(np.searchsorted(self._ring_r, 1.2 * reach + 5.0)) + 1
        return min(total, k * SEGMENTS * 6)

    def _visible_trees(self, c: np.ndarray, R: np.ndarray, K: np.ndarray, width: int,
                       height: int) -> list[np.ndarray]:
        """``(I, 6)`` float32 instance rows (offset xyz, h, r, albedo) for (conifer, broadleaf)
        near, then (conifer, broadleaf) far."""
        if self._rep is None:
            return [np.zeros((0, 6), np.float32)] * 4
        rep_xy, rep_attr = self._rep  # tile copies around the camera's tile (static)
        tile = self.world.tile_m
        base = np.floor(c[:2] / tile) * tile
        xy = rep_xy + (base - c[:2])
        d2 = xy[:, 0] ** 2 + xy[:, 1] ** 2
        sel = np.nonzero(d2 < TREE_RADIUS_M ** 2)[0]
        xy, d2, attr = xy[sel], d2[sel], rep_attr[sel]
        z = attr[:, 0] - c[2]
        h, r, kind, alb = attr[:, 1], attr[:, 2], attr[:, 3], attr[:, 4]
        # frustum cull on the tree's bounding sphere (centre at half height)
        centre = np.column_stack([xy, z + 0.5 * h]) @ R  # camera coords
        rad = 0.6 * h + r
        zc = centre[:, 2]
        half_w = math.atan2(max(K[0, 2], width - K[0, 2]), K[0, 0])
        half_h = math.atan2(max(K[1, 2], height - K[1, 2]), K[1, 1])
        keep = (zc > -rad) \
            & (np.abs(centre[:, 0]) * math.cos(half_w) - zc * math.sin(half_w) < rad) \
            & (np.abs(centre[:, 1]) * math.cos(half_h) - zc * math.sin(half_h) < rad)
        rows = np.column_stack([xy, z, h, r, alb]).astype(np.float32)
        near = d2 < TREE_LOD_M ** 2
        out = []
        for lod in (near, ~near):
            for q in (0, 1):
                out.append(np.ascontiguousarray(rows[keep & lod & (kind == q)]))
        return out

    def render(self, cam_pos_world: np.ndarray, R_world_cam: np.ndarray, K: np.ndarray,
               width: int, height: int) -> np.ndarray:
        """See :meth:`Renderer.render`."""
        import moderngl  # already loaded by __init__; only the GL backend needs it

        c, R, Km = _check_pose(cam_pos_world, R_world_cam, K, width, height)
        width, height = int(width), int(height)
        ctx = self._context()
        fbo = self._framebuffer(width, height)
        fbo.use()
        ctx.enable(moderngl.DEPTH_TEST)
        ctx.disable(moderngl.CULL_FACE)
        fbo.clear(HAZE / 255.0, 0.0, 0.0, 1.0, depth=1.0)
        Rcw = R.T.astype(np.float32)
        kvec = (float(Km[0, 0]), float(Km[1, 1]), float(Km[0, 2]), float(Km[1, 2]))
        tile = self.world.tile_m
        taps = anisotropic_taps(R)
        tprog = self._tprogs[taps]
        for prog in (tprog, self._rprog):
            rot = prog["R_cam_world"]
            if not isinstance(rot, moderngl.Uniform):
                raise TypeError("R_cam_world is not a uniform of the shader program")
            # GLSL mat3 is column-major: pass the transpose's bytes
            rot.write(np.ascontiguousarray(Rcw.T).tobytes())
            prog["kvec"] = kvec
            prog["size"] = (float(width), float(height))
        tprog["cam_xy_mod"] = (float(np.mod(c[0], tile)), float(np.mod(c[1], tile)))
        tprog["cam_z"] = float(c[2])
        self._albedo.use(0)
        self._heights.use(1)
        self._tvaos[taps].render(moderngl.TRIANGLES, vertices=self._terrain_indices(c, R, Km,
                                                                               width, height))
        for q, inst in enumerate(self._visible_trees(c, R, Km, width, height)):
            if len(inst) == 0:
                continue
            mesh = self._meshes[q]
            data = inst.tobytes()
            if mesh.instances.size < len(data):
                mesh.instances.orphan(len(data))
            mesh.instances.write(data)
            mesh.vao.render(moderngl.TRIANGLES, vertices=mesh.n_vertices, instances=len(inst))
        raw = fbo.read(components=1, alignment=1)
        img = np.frombuffer(raw, np.uint8).reshape(height, width)
        return np.ascontiguousarray(img[::-1])

    def close(self) -> None:
        """Release the GL context (idempotent)."""
        if self._ctx is not None:
            self._ctx.release()
            self._ctx = None


def create_renderer(world: World, backend: str = "auto") -> Renderer:
    """A renderer for ``world``: ``"gl"`` (moderngl/EGL), ``"cv"`` (OpenCV), or ``"auto"``
    (gl if an EGL context can be created, else cv). ``renderer.backend`` names the choice."""
    if backend not in ("auto", "gl", "cv"):
        raise ValueError(f"backend must be auto, gl or cv, got {backend!r}")
    if backend == "cv":
        return CVRenderer(world)
    try:
        return GLRenderer(world)
    except Exception:
        if backend == "gl":
            raise
        return CVRenderer(world)
