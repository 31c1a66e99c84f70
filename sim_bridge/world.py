"""A procedural natural world, deterministic from a seed.

World frame: ENU (x east, y north, z up), metres. The world is one square tile of
``tile_m`` metres repeated without seams in both directions (every field is periodic), so
it extends to the horizon in every direction; tiling repeats only every ``tile_m`` metres.

Contents of a tile:
- terrain heights: periodic fBm (spectral synthesis), ``relief_m`` peak-to-peak scale,
  stored as a ``(M, M)`` float32 grid of ``height_spacing_m`` spacing, bilinearly
  interpolated (the same interpolation the GL renderer's height texture uses);
- a ``(N, N)`` uint8 albedo texture draped on the terrain: crop fields with rows at
  different orientations and pitches, meadows, ploughed soil, roads with dashed centre
  lines, dirt tracks, rocks, bushes, and the shadows of the trees;
- 3-D trees: ``(T, 5)`` float32 rows ``(x, y, height_m, crown_radius_m, kind)``
  (``kind`` 0 = conifer, 1 = broadleaf), standing on the terrain.

Texture convention (shared by both renderers): texel ``[row, col]`` covers the world
point ``x = (col + 0.5) * texel_m``, ``y = (row + 0.5) * texel_m`` (row index grows north).
"""

from __future__ import annotations

import functools
import math
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import cv2
import numba as nb
import numpy as np

#: bump when the generator changes (invalidates the on-disk tile cache)
WORLD_VERSION = 1

#: Direction *towards* the sun (ENU, unit), used for shading and painted tree shadows.
SUN_DIR = np.array([0.35, -0.45, 0.82]) / np.linalg.norm([0.35, -0.45, 0.82])
AMBIENT = 0.45
DIFFUSE = 0.55
HAZE = 205.0  # grey level of the sky and the far haze
FOG_DISTANCE_M = 2500.0  # intensity -> haze as 1 - exp(-d / FOG_DISTANCE_M)


@dataclass(frozen=True)
class _Tile:
    heights: np.ndarray  # (M, M) float32 metres
    albedo: np.ndarray  # (N, N) uint8
    trees: np.ndarray  # (T, 5) float32


def _periodic_fbm(rng: np.random.Generator, n: int, beta: float, cutoff: float) -> np.ndarray:
    """Zero-mean, unit-std periodic noise ``(n, n)`` with power spectrum ~ 1/f^beta for
    spatial frequency f above ``cutoff`` cycles per tile (lower frequencies suppressed)."""
    white = rng.standard_normal((n, n))
    f = np.fft.fftfreq(n) * n
    fr = np.hypot(f[:, None], f[None, :])
    amp = np.where(fr >= cutoff, 1.0 / np.maximum(fr, 1e-9) ** (beta / 2.0), 0.0)
    field = np.real(np.fft.ifft2(np.fft.fft2(white) * amp))
    field -= field.mean()
    return field / (field.std() + 1e-12)


def _wrapped_offsets(n: int) -> list[tuple[int, int]]:
    return [(dx, dy) for dx in (-n, 0, n) for dy in (-n, 0, n)]


class _Painter:
    """Draws on a periodic canvas: every primitive is drawn with its 8 wrapped copies."""

    SHIFT = 4  # cv2 sub-pixel bits

    def __init__(self, canvas: np.ndarray) -> None:
        self.img = canvas
        self.n = canvas.shape[0]

    def _fix(self, pts: np.ndarray) -> np.ndarray:
        return np.round(pts * (1 << self.SHIFT)).astype(np.int32)

    def polygon(self, pts_px: np.ndarray, value: int) -> None:
        for dx, dy in _wrapped_offsets(self.n):
            p = pts_px + (dx, dy)
            if p[:, 0].max() < 0 or p[:, 1].max() < 0 or p[:, 0].min() > self.n or \
                    p[:, 1].min() > self.n:
                continue
            cv2.fillPoly(self.img, [self._fix(p)], int(value), cv2.LINE_AA, self.SHIFT)

    def polyline(self, pts_px: np.ndarray, value: int, width_px: float) -> None:
        w = max(1, int(round(width_px)))
        for dx, dy in _wrapped_offsets(self.n):
            p = pts_px + (dx, dy)
            cv2.polylines(self.img, [self._fix(p)], False, int(value), w, cv2.LINE_AA,
                          self.SHIFT)

    def ellipse(self, c_px: tuple[float, float], axes_px: tuple[float, float], angle_deg: float,
                value: int) -> None:
        r = max(axes_px)
        cx, cy = c_px
        for dx, dy in _wrapped_offsets(self.n):
            x, y = cx + dx, cy + dy
            if x < -r or y < -r or x > self.n + r or y > self.n + r:
                continue
            s = 1 << self.SHIFT
            cv2.ellipse(self.img, (int(x * s), int(y * s)),
                        (max(1, int(axes_px[0] * s)), max(1, int(axes_px[1] * s))),
                        angle_deg, 0, 360, int(value), -1, cv2.LINE_AA, self.SHIFT)


def _heights(rng: np.random.Generator, height_px: int, relief_m: float) -> np.ndarray:
    """Periodic fBm terrain heights ``(M, M)`` float32 m, peak-to-peak about ``relief_m``
    (the first draw from the world's random stream)."""
    h = _periodic_fbm(rng, height_px, beta=3.6, cutoff=1.0)
    if relief_m > 0:
        return (h * relief_m / 4.0).astype(np.float32)
    return np.zeros((height_px, height_px), np.float32)


@functools.lru_cache(maxsize=8)
def _cached_heights(seed: int, height_px: int, relief_m: float) -> np.ndarray:
    return _heights(np.random.default_rng(seed), height_px, relief_m)


def _build_tile(seed: int, tile_m: float, texture_px: int, height_px: int, relief_m: float,
                tree_count: int) -> _Tile:
    rng = np.random.default_rng(seed)
    n = texture_px
    texel = tile_m / n

    heights = _heights(rng, height_px, relief_m)

    # ---- base ground: large-scale soil/grass variation + mid-scale mottling
    coarse = cv2.resize(_periodic_fbm(rng, 256, beta=2.6, cutoff=2.0).astype(np.float32),
                        (n, n), interpolation=cv2.INTER_CUBIC)
    mid = cv2.resize(_periodic_fbm(rng, 1024, beta=1.6, cutoff=8.0).astype(np.float32),
                     (n, n), interpolation=cv2.INTER_LINEAR)
    base = 118.0 + 22.0 * coarse + 14.0 * mid
    img = np.clip(base, 0, 255).astype(np.float32)

    # ---- fields: jittered grid of quadrilaterals, each with its own crop pattern
    yy, xx = np.mgrid[0:n, 0:n].astype(np.float32)
    cells = int(rng.integers(5, 8))
    cell_px = n / cells
    jitter = rng.uniform(-0.22, 0.22, (cells, cells, 2)) * cell_px
    corners = np.zeros((cells + 1, cells + 1, 2))
    for i in range(cells + 1):
        for j in range(cells + 1):
            corners[i, j] = (j * cell_px, i * cell_px) + jitter[i % cells, j % cells]
    label = np.zeros((n, n), np.uint8)
    k = 0
    for i in range(cells):
        for j in range(cells):
            quad = np.array([corners[i, j], corners[i, j + 1], corners[i + 1, j + 1],
                             corners[i + 1, j]])
            k += 1
            for dx, dy in _wrapped_offsets(n):
                quad_px = np.round(quad + (dx, dy)).astype(np.int32)
                cv2.fillPoly(label, [quad_px], k, cv2.LINE_8)
    field_id = label.astype(np.int32) - 1
    field_id[field_id < 0] = 0
    kinds = rng.choice(4, size=k, p=[0.45, 0.25, 0.15, 0.15])
    level = rng.uniform(-30, 30, k).astype(np.float32)
    row_angle = rng.uniform(0, math.pi, k)
    pitch_m = np.where(kinds == 0, rng.uniform(0.6, 2.2, k), 0.4)
    contrast = np.select([kinds == 0, kinds == 2], [rng.uniform(18, 34, k), 16.0], 0.0)
    shift = np.select([kinds == 2, kinds == 3], [-20.0, 25.0], 0.0)
    cos_f = (np.cos(row_angle) * texel / pitch_m).astype(np.float32)[field_id]
    sin_f = (np.sin(row_angle) * texel / pitch_m).astype(np.float32)[field_id]
    wave = np.sin(np.float32(2 * math.pi) * (xx * cos_f + yy * sin_f))
    del cos_f, sin_f
    rows = np.where((kinds == 0)[field_id], np.tanh(2.0 * wave), wave)
    img += (level + shift.astype(np.float32))[field_id] + \
        contrast.astype(np.float32)[field_id] * rows
    del wave, rows
    # field boundaries: thin darker margins
    edges = cv2.morphologyEx(label, cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8)) > 0
    img[edges] -= 25
    del xx, yy, field_id, label

    canvas = np.clip(img, 0, 255).astype(np.uint8)
    paint = _Painter(canvas)

    # ---- roads (paved with dashed centre line) and dirt tracks, periodic polylines
    for r in range(int(rng.integers(2, 4))):
        horizontal = r % 2 == 0
        m = 9
        t = np.linspace(0, n, m)
        off = rng.uniform(0, n)
        wob = np.cumsum(rng.uniform(-0.04, 0.04, m)) * n
        wob -= np.linspace(0, wob[-1], m)  # close the loop so the road is periodic
        pts = np.column_stack([t, off + wob]) if horizontal else np.column_stack([off + wob, t])
        width_m = rng.uniform(4.0, 6.0)
        paint.polyline(pts, 70, width_m / texel)
        paint.polyline(pts, 45, 0.25 / texel)  # asphalt edge tint
        # dashes: short segments along the road
        dense = np.concatenate([np.linspace(pts[q], pts[q + 1], 40, endpoint=False)
                                for q in range(m - 1)])
        step = max(1, int(3.0 / texel / (n / (40 * (m - 1)))))
        for q in range(0, len(dense) - 1, 2 * step):
            paint.polyline(dense[q:q + step + 1], 230, 0.2 / texel)
    for _ in range(int(rng.integers(3, 6))):
        a = rng.uniform(0, n, 2)
        pts = a + np.cumsum(rng.uniform(-0.08, 0.08, (7, 2)) * n, axis=0)
        paint.polyline(pts, int(rng.uniform(150, 185)), rng.uniform(1.5, 2.5) / texel)

    # ---- trees: woodlands (clusters), hedgerows and scattered singles
    trees = []
    n_cluster = int(0.5 * tree_count)
    centres = rng.uniform(0, tile_m, (max(1, tree_count // 60), 2))
    for _ in range(n_cluster):
        c = centres[rng.integers(len(centres))]
        trees.append(c + rng.normal(0, 9.0, 2))
    for _ in range(int(0.25 * tree_count)):
        i, j = rng.integers(0, cells, 2)
        a, b = corners[i, j], corners[i, j + 1] if rng.random() < 0.5 else corners[i + 1, j]
        trees.append((a + rng.random() * (b - a)) * texel + rng.normal(0, 1.0, 2))
    while len(trees) < tree_count:
        trees.append(rng.uniform(0, tile_m, 2))
    tp = np.mod(np.array(trees[:tree_count], dtype=np.float64), tile_m)
    kind = (rng.random(len(tp)) < 0.5).astype(np.float64)
    height = rng.uniform(5.0, 13.0, len(tp))
    crown = height * np.where(kind > 0, rng.uniform(0.28, 0.4, len(tp)),
                              rng.uniform(0.18, 0.26, len(tp)))
    tree_arr = np.column_stack([tp, height, crown, kind]).astype(np.float32)

    # painted shadows (shadow extends away from the sun), darkening what is underneath
    shade = np.full((n, n), 255, np.uint8)
    spaint = _Painter(shade)
    sdir = -SUN_DIR[:2] / SUN_DIR[2]
    shadow_deg = math.degrees(math.atan2(sdir[1], sdir[0]))
    for x, y, hgt, cr, _k in tree_arr:
        length = 0.5 * hgt * float(np.linalg.norm(sdir))
        c = (np.array([x, y]) + 0.6 * length * sdir / np.linalg.norm(sdir)) / texel - 0.5
        spaint.ellipse((float(c[0]), float(c[1])), ((0.8 * cr + 0.4 * length) / texel,
                                                     0.8 * cr / texel), shadow_deg, 140)

    # ---- bushes (dark, 0.4-1.6 m) and rocks (bright, 0.15-0.7 m): many small blobs, the
    # features that survive from 20-40 m
    n_bush = int(22.0 * tile_m * tile_m / 1000.0)
    n_rock = int(18.0 * tile_m * tile_m / 1000.0)
    pos = rng.uniform(0, n, (n_bush + n_rock, 2))
    size_m = np.concatenate([rng.uniform(0.4, 1.6, n_bush), rng.uniform(0.15, 0.7, n_rock)])
    val = np.concatenate([rng.uniform(15, 70, n_bush), rng.uniform(180, 250, n_rock)])
    rot = rng.uniform(0, 180, n_bush + n_rock)
    ecc = rng.uniform(0.45, 1.0, n_bush + n_rock)
    for p, sz, v, a, e in zip(pos, size_m, val, rot, ecc, strict=True):
        r = sz / texel
        paint.ellipse((float(p[0]), float(p[1])), (r, r * e), float(a), int(v))
    canvas = (canvas.astype(np.uint16) * shade // 255).astype(np.uint8)
    del shade

    # fine grain (sensor-scale texture that mipmapping averages out at altitude)
    grain = rng.normal(0, 6.0, (n, n)).astype(np.float32)
    albedo = np.clip(canvas.astype(np.float32) + grain, 0, 255).astype(np.uint8)
    return _Tile(heights=heights, albedo=albedo, trees=tree_arr)


def _cache_dir() -> Path | None:
    root = os.environ.get("SWARMSIGHT_CACHE", str(Path.home() / ".cache" / "swarmsight"))
    if root in ("", "0", "off"):
        return None
    return Path(root)


@functools.lru_cache(maxsize=4)
def _cached_tile(seed: int, tile_m: float, texture_px: int, height_px: int, relief_m: float,
                 tree_count: int) -> _Tile:
    """Build a tile, or load it from the on-disk cache (``$SWARMSIGHT_CACHE``, default
    ``~/.cache/swarmsight``; ``off`` disables). Files are keyed by every generation input
    and :data:`WORLD_VERSION`, written atomically."""
    root = _cache_dir()
    name = f"world_v{WORLD_VERSION}_{seed}_{tile_m:g}_{texture_px}_{height_px}_{relief_m:g}" \
           f"_{tree_count}.npz"
    if root is not None:
        try:
            with np.load(root / name) as z:
                return _Tile(heights=z["heights"], albedo=z["albedo"], trees=z["trees"])
        except (OSError, KeyError, ValueError):
            pass
    tile = _build_tile(seed, tile_m, texture_px, height_px, relief_m, tree_count)
    if root is not None:
        try:
            root.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(dir=root, suffix=".tmp")
            with os.fdopen(fd, "wb") as f:
                np.savez(f, heights=tile.heights, albedo=tile.albedo, trees=tile.trees)
            os.replace(tmp, root / name)
        except OSError:
            pass
    return tile


class World:
    """Deterministic procedural world (ENU, metres), periodic with period ``tile_m``.

    ``World(seed)`` gives the default natural world (relief and trees). ``relief_m=0`` and
    ``trees=False`` give a flat textured plane at z = 0 (used to compare renderers).
    Heights are built at once; the albedo texture and trees on first use (seconds; cached
    per process and on disk), so physics-only users never pay for them.
    """

    def __init__(self, seed: int, *, tile_m: float = 256.0, texture_px: int = 4096,
                 relief_m: float = 6.0, trees: bool = True, tree_count: int = 700) -> None:
        if tile_m <= 0 or texture_px < 64:
            raise ValueError("tile_m must be > 0 and texture_px >= 64")
        self.seed = int(seed)
        self.tile_m = float(tile_m)
        self.texture_px = int(texture_px)
        self.relief_m = float(relief_m)
        self.height_px = max(16, int(round(tile_m / 1.0)))
        self._tree_count = int(tree_count)
        self._with_trees = bool(trees)
        #: ``(M, M)`` float32 terrain heights (m), see :meth:`ground_height`
        self.heights: np.ndarray = _cached_heights(self.seed, self.height_px, self.relief_m)
        self._albedo: np.ndarray | None = None
        self._trees: np.ndarray | None = None

    def _tile(self) -> _Tile:
        return _cached_tile(self.seed, self.tile_m, self.texture_px, self.height_px,
                            self.relief_m, self._tree_count)

    @property
    def albedo(self) -> np.ndarray:
        """``(N, N)`` uint8 ground albedo texture (built on first use, then cached)."""
        if self._albedo is None:
            self._albedo = self._tile().albedo
        return self._albedo

    @property
    def trees(self) -> np.ndarray:
        """``(T, 6)`` float32 rows ``(x, y, z_base, height_m, crown_radius_m, kind)``."""
        if self._trees is None:
            t = self._tile().trees if self._with_trees else np.zeros((0, 5), np.float32)
            if len(t):
                z = np.asarray(self.ground_height(t[:, 0], t[:, 1]), np.float32).reshape(-1)
                self._trees = np.column_stack([t[:, :2], z, t[:, 2:]]).astype(np.float32)
            else:
                self._trees = np.zeros((0, 6), np.float32)
        return self._trees

    @property
    def texel_m(self) -> float:
        """Albedo texel size in metres."""
        return self.tile_m / self.texture_px

    @property
    def height_spacing_m(self) -> float:
        """Height grid spacing in metres."""
        return self.tile_m / self.height_px

    def ground_height(self, x: float | np.ndarray, y: float | np.ndarray) -> float | np.ndarray:
        """Terrain height z (metres, ENU) at world ``x, y`` (metres); scalars or arrays of any
        matching shape. Bilinear in the periodic height grid (grid point ``[r, c]`` at
        ``((c + 0.5) * s, (r + 0.5) * s)``)."""
        scalar = np.isscalar(x) and np.isscalar(y)
        xa, ya = np.broadcast_arrays(np.asarray(x, dtype=np.float64),
                                     np.asarray(y, dtype=np.float64))
        h = self.heights
        if not h.flags.c_contiguous:
            h = np.ascontiguousarray(h)
        z = _bilinear_periodic(h, float(self.height_spacing_m),
                               np.ascontiguousarray(xa).ravel(),
                               np.ascontiguousarray(ya).ravel()).reshape(xa.shape)
        return float(z) if scalar else z

    def ground_normal(self, x: np.ndarray, y: np.ndarray, eps_m: float = 1.0) -> np.ndarray:
        """Unit terrain normals ``(..., 3)`` ENU by central differences of ``eps_m``."""
        dzdx = (self.ground_height(x + eps_m, y) - self.ground_height(x - eps_m, y)) / (2 * eps_m)
        dzdy = (self.ground_height(x, y + eps_m) - self.ground_height(x, y - eps_m)) / (2 * eps_m)
        nrm = np.stack([-np.asarray(dzdx), -np.asarray(dzdy), np.ones_like(dzdx)], axis=-1)
        return nrm / np.linalg.norm(nrm, axis=-1, keepdims=True)


@nb.njit(cache=True)
def _bilinear_periodic(h: np.ndarray, spacing_m: float, x: np.ndarray,
                       y: np.ndarray) -> np.ndarray:  # pragma: no cover - compiled
    """Bilinear samples of the periodic ``(m, m)`` grid ``h`` (point ``[r, c]`` at
    ``((c + 0.5) * s, (r + 0.5) * s)``) at flat ``x, y`` metres (compiled: called at the
    physics rate, where numpy's per-call overhead dominated)."""
    m = h.shape[0]
    out = np.empty(x.shape[0])
    for k in range(x.shape[0]):
        u = x[k] / spacing_m - 0.5
        v = y[k] / spacing_m - 0.5
        c0f = np.floor(u)
        r0f = np.floor(v)
        fu = u - c0f
        fv = v - r0f
        c0 = int(c0f) % m
        r0 = int(r0f) % m
        c1 = (c0 + 1) % m
        r1 = (r0 + 1) % m
        out[k] = ((h[r0, c0] * (1 - fu) + h[r0, c1] * fu) * (1 - fv)
                  + (h[r1, c0] * (1 - fu) + h[r1, c1] * fu) * fv)
    return out
