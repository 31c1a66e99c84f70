"""Feature extraction, spatially spread selection and descriptor compression.

Pipeline on the sender: :func:`extract` (SIFT by default, ORB selectable) -> RootSIFT
(:func:`root_sift`) -> :func:`grid_select` (spread the N sent features over the image by
response) -> :meth:`PcaBasis.quantize3` (project on the shipped PCA basis, 8 dimensions at
3 bits; ``quantize4`` / ``quantize`` give the 4-bit and int8 forms) ->
:func:`make_feature_frame` (keypoints at 1/4 px, ascending y, y Rice-coded on the wire:
~39 bits per feature in all). The receiver keeps its own *full* feature set (projected, not
quantised) to match against (:mod:`agent.vision.match`).

Conventions: keypoints are ``(N, 2)`` float64 pixel coordinates (x right, y down, integer
values at pixel centres, OpenCV's convention). Descriptors: RootSIFT ``(N, 128)`` float32
with unit L2 norm; ORB ``(N, 32)`` uint8.

The PCA basis (``agent/vision/data/rootsift_pca32.npz``) was made by
``bench/train_pca.py`` from simulator imagery of world seeds that the benchmark does
not use.
"""

from __future__ import annotations

import functools
import math
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import cv2

from protocol.feature_frame import FeatureFrame, feature_bits, frame_payload_bytes_max

DATA_DIR = Path(__file__).resolve().parent / "data"
DEFAULT_BASIS = DATA_DIR / "rootsift_pca32.npz"
#: PCA dimensions :meth:`PcaBasis.quantize` sends by default (int8 each, 16 B per feature
#: with the keypoint); at a fixed budget more, shorter codes match better than fewer long
#: ones (bench/featurelink.py)
DEFAULT_CODE_DIM = 12
#: PCA dimensions of the 4-bit form (``rootsift_pca_i4``: 4 B + 4 B keypoint per feature)
DEFAULT_I4_DIM = 8
#: the default link setting (bench/featurelink.py ``sift_pca8x3b_225_2hz``): 8 PCA dimensions
#: at 3 bits, keypoints at 1/4 px (x in 11 bits, y as Rice-coded differences in ascending y:
#: ~39 bits per feature at 320x240), 225 features per frame at 2 Hz, within 2.5 KB/s per
#: link; at the same bytes, more features with shorter codes give more correct matches
#: than the 4-bit and int8 forms (bench/featurelink.py compares them)
DEFAULT_DESCRIPTOR = "rootsift_pca_b3"
DEFAULT_B3_DIM = 8
DEFAULT_FEATURES_PER_FRAME = 225
#: 4-bit code step in standard deviations of each PCA output (+-7 levels cover +-2 sigma)
I4_STEP_SIGMA = 2.0 / 7.0
#: 3-bit code step in standard deviations: Max's (1960) optimal uniform 8-level quantiser of
#: a Gaussian; codes c in [-4, 3] stand for (c + 1/2) steps (mid-rise)
B3_STEP_SIGMA = 0.586


@dataclass(frozen=True)
class FeatureSet:
    """Features of one image.

    keypoints: ``(N, 2)`` float64 px; responses: ``(N,)`` float32 detector score;
    sizes: ``(N,)`` float32 keypoint diameter px; descriptors: ``(N, 128)`` float32 RootSIFT
    (``kind="sift"``) or ``(N, 32)`` uint8 (``kind="orb"``); image_size: (width, height).
    """

    keypoints: np.ndarray
    descriptors: np.ndarray
    responses: np.ndarray
    sizes: np.ndarray
    kind: str
    image_size: tuple[int, int]

    @property
    def n(self) -> int:
        """Number of features."""
        return int(self.keypoints.shape[0])

    def subset(self, idx: np.ndarray) -> FeatureSet:
        """The features at indices ``idx`` (in that order)."""
        return FeatureSet(self.keypoints[idx], self.descriptors[idx], self.responses[idx],
                          self.sizes[idx], self.kind, self.image_size)


@dataclass(frozen=True)
class ExtractorOptions:
    """Detector settings. ``max_features`` bounds the full set kept for matching.
    ``contrast_threshold`` is SIFT's (lower than OpenCV's 0.04: rendered low-texture fields
    need it); ``fast_threshold`` is ORB's.

    ``upsample`` (SIFT): the image doubled first (Lowe's octave -1; needed by a forward
    camera's distant ground), False = the same scales on the native pixel grid (~3-4x less
    CPU at 320x240, bench/extract.py). ``octaves``: octave count (None: down to ~20 px).
    ``upright``: no orientation assignment (angle 0; only where the image rotation between
    views is known: a forward camera levelled by gravity, whose views differ in roll only,
    not a downward one, whose image rotation is the unknown relative yaw).
    ``reference``: the implementation before the fast front end (OpenCV's
    ``detectAndCompute`` on the doubled image; on the native grid :func:`agent.vision.dog.
    detect` + OpenCV's descriptor), for benchmarks and tests; the default
    (:func:`agent.vision.dog.sift`) computes orientations and descriptors only for the
    ``max_features`` kept, OpenCV's arithmetic (bench/extract.py, bench/featurelink.py)."""

    method: str = "sift"
    max_features: int = 800
    contrast_threshold: float = 0.015
    edge_threshold: float = 10.0
    n_octave_layers: int = 3
    fast_threshold: int = 10
    upsample: bool = False
    octaves: int | None = None
    upright: bool = False
    reference: bool = False


#: cameras whose optical axis is at least this far below the horizon (deg) extract on the
#: native grid by default (:func:`extractor_for`): measured at 90 (downward) and 30 (oblique)
NATIVE_MIN_DEPRESSION_DEG = 30.0


def extractor_for(mount_pitch_deg: float, max_features: int = 800) -> ExtractorOptions:
    """The default extractor of a camera mounted ``mount_pitch_deg`` below the horizon.

    Cameras looking down at least :data:`NATIVE_MIN_DEPRESSION_DEG`: SIFT on the native
    grid, at equal quality with OpenCV's on the doubled image on bench/featurelink.py's
    pairs (100 per setup, same run, 95 % intervals of OpenCV's in brackets): downward at
    20 m success 0.96 vs 0.98 [0.93, 0.99], translation direction 0.19 vs 0.31 deg, relative
    position 1.02 vs 1.15 %, rotation 0.125 vs 0.094 deg [0.074, 0.115]; 30 deg down at 40 m
    success 0.71 vs 0.70 [0.60, 0.78], rotation 0.115 vs 0.102 [0.090, 0.125], direction
    0.71 vs 0.62 [0.53, 0.75] deg, position 3.26 vs 3.21 [2.62, 3.56] %. Cameras nearer the
    horizon extract on the doubled image (the distant ground needs the finest scale and its
    sub-pixel precision: forward at 40 m, native: success 0.25 vs 0.43 [0.34, 0.53]), upright
    (gravity levels them: two views differ by their roll, a few degrees; the yaw between
    them is no image rotation), and only below the horizon (:func:`horizon_top_row`).
    This front end (:func:`agent.vision.dog.sift`) against the implementation before it
    (``reference``), same 100 pairs per setup, same run (reference's 95 % intervals in
    brackets): downward and 30 deg down the same figures (the same keypoints and
    descriptors); forward success 0.44 vs 0.43 [0.34, 0.53], rotation 0.149 vs 0.145
    [0.131, 0.197] deg, direction 1.89 vs 1.79 [1.45, 2.30] deg, position 5.70 vs 5.81
    [4.55, 7.28] %; the forward one oriented on the whole doubled image: 0.46, 0.129,
    1.78, 5.46 (upright and the horizon cut cost nothing measurable)."""
    forward = float(mount_pitch_deg) < NATIVE_MIN_DEPRESSION_DEG
    return ExtractorOptions(max_features=int(max_features), upsample=forward, upright=forward)


#: rows kept above the horizon by :func:`horizon_top_row` (native px)
HORIZON_MARGIN_PX = 12.0


def horizon_top_row(K: np.ndarray, image_size: tuple[int, int], mount_pitch_deg: float,
                    roll_rad: float, pitch_rad: float,
                    margin_px: float = HORIZON_MARGIN_PX) -> int:
    """The first image row (px) at or below which ground can be seen: the highest point of
    the horizon line over the image width, minus ``margin_px``; 0 when the horizon is not
    in view or the camera looks down at least 45 deg. Above it a camera at altitude sees sky
    (nothing on the ground rises above the horizon of a vehicle flying over it).
    ``K`` (3, 3) px; ``image_size`` (w, h) px; mount deg below the horizon; roll/pitch FRD
    (rad, nose-up positive pitch). The horizon of a pinhole camera rolled by ``roll`` is the
    line through ``(cx, cy - fy tan(depression))`` tilted by ``roll``: its highest point is
    at an image edge."""
    depression = math.radians(mount_pitch_deg) - pitch_rad
    if math.degrees(depression) >= 45.0 or abs(roll_rad) >= math.radians(30.0):
        return 0
    Km = np.asarray(K, dtype=np.float64)
    w, h = image_size
    v_c = Km[1, 2] - Km[1, 1] * math.tan(depression)
    reach = max(Km[0, 2], w - Km[0, 2]) * (Km[1, 1] / Km[0, 0]) * abs(math.tan(roll_rad))
    return int(np.clip(math.floor(v_c - reach - margin_px), 0, h))


@functools.lru_cache(maxsize=8)
def _detector(opts: ExtractorOptions) -> cv2.Feature2D:
    """The OpenCV detector of ``opts`` (cached: creating SIFT costs more than a frame)."""
    # OpenCV loads where features are extracted, not where feature frames are only
    # budgeted (the agent process that pumps frames to its vision worker)
    import cv2  # noqa: PLC0415

    if opts.method == "sift":
        return cv2.SIFT_create(  # type: ignore[attr-defined]
            nfeatures=opts.max_features, nOctaveLayers=opts.n_octave_layers,
            contrastThreshold=opts.contrast_threshold, edgeThreshold=opts.edge_threshold)
    if opts.method == "orb":
        return cv2.ORB_create(  # type: ignore[attr-defined]
            nfeatures=opts.max_features, fastThreshold=opts.fast_threshold)
    raise ValueError(f"unknown feature method {opts.method!r} (sift | orb)")


def root_sift(desc: np.ndarray) -> np.ndarray:
    """RootSIFT (Arandjelovic & Zisserman 2012): L1-normalise, square root -> unit L2.
    ``(N, 128)`` any non-negative numbers -> ``(N, 128)`` float32."""
    d = np.asarray(desc, dtype=np.float32)
    d = d / np.maximum(d.sum(axis=1, keepdims=True), 1e-12)
    return np.sqrt(d)


def extract(image: np.ndarray, options: ExtractorOptions | None = None,
            top_row: int = 0) -> FeatureSet:
    """Detect and describe features in an ``(H, W)`` uint8 gray (or BGR) image.

    SIFT descriptors come back as RootSIFT. Features are ordered by decreasing response.
    ``top_row`` (px): no features above this row (the fast SIFT front end only; e.g.
    :func:`horizon_top_row`, the sky above a forward camera's horizon).
    """
    opts = options or ExtractorOptions()
    img = np.asarray(image)
    if img.ndim == 3:
        import cv2  # noqa: PLC0415 - see _detector

        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    if img.dtype != np.uint8 or img.ndim != 2:
        raise ValueError(f"image must be (H, W) uint8, got {img.shape} {img.dtype}")
    h, w = img.shape
    if opts.method == "sift" and not opts.reference:
        return _extract_fast(img, opts, top_row)
    if opts.method == "sift" and not opts.upsample:
        return _extract_native(img, opts)
    kps, desc = _detector(opts).detectAndCompute(img, None)
    dim = 128 if opts.method == "sift" else 32
    if desc is None or len(kps) == 0:
        empty = np.zeros((0, dim), np.float32 if opts.method == "sift" else np.uint8)
        return FeatureSet(np.zeros((0, 2)), empty, np.zeros(0, np.float32),
                          np.zeros(0, np.float32), opts.method, (w, h))
    pts = np.array([k.pt for k in kps], dtype=np.float64)
    resp = np.array([k.response for k in kps], dtype=np.float32)
    size = np.array([k.size for k in kps], dtype=np.float32)
    order = np.argsort(-resp, kind="stable")
    d = root_sift(desc) if opts.method == "sift" else np.asarray(desc, np.uint8)
    return FeatureSet(pts[order], d[order], resp[order], size[order], opts.method, (w, h))


#: first scale of the doubled-image front end (native px): OpenCV's 1.6 on the doubled grid
UPSAMPLED_SIGMA = 0.8


def _extract_fast(img: np.ndarray, opts: ExtractorOptions, top_row: int) -> FeatureSet:
    """SIFT by :func:`agent.vision.dog.sift` (orientations and descriptors only for the
    ``max_features`` kept): RootSIFT descriptors, strongest first."""
    from agent.vision import dog, dog_kernels  # noqa: PLC0415 - see _detector

    h, w = img.shape
    rows, desc = dog.sift(img, opts.max_features, opts.n_octave_layers,
                          opts.contrast_threshold, opts.edge_threshold, opts.octaves,
                          opts.upright, UPSAMPLED_SIGMA if opts.upsample else dog.NATIVE_SIGMA,
                          opts.upsample, top_row)
    if len(rows) == 0:
        return FeatureSet(np.zeros((0, 2)), np.zeros((0, 128), np.float32),
                          np.zeros(0, np.float32), np.zeros(0, np.float32), "sift", (w, h))
    return FeatureSet(rows[:, :2].copy(), root_sift(desc),
                      rows[:, dog_kernels.KP_RESPONSE].astype(np.float32),
                      rows[:, dog_kernels.KP_SIZE].astype(np.float32), "sift", (w, h))


def _extract_native(img: np.ndarray, opts: ExtractorOptions) -> FeatureSet:
    """The reference native-grid SIFT (:func:`agent.vision.dog.detect`, then OpenCV's
    descriptor on the kept keypoints): the ``max_features`` strongest keypoints, RootSIFT
    descriptors, strongest first."""
    # compiled kernels load where features are extracted (see _detector)
    from agent.vision import dog, dog_kernels  # noqa: PLC0415

    h, w = img.shape
    rows = dog.best(dog.detect(img, opts.n_octave_layers, opts.contrast_threshold,
                               opts.edge_threshold, opts.octaves, opts.upright),
                    opts.max_features)
    if len(rows) == 0:
        return FeatureSet(np.zeros((0, 2)), np.zeros((0, 128), np.float32),
                          np.zeros(0, np.float32), np.zeros(0, np.float32), "sift", (w, h))
    desc = dog.describe(img, rows, opts.n_octave_layers)
    return FeatureSet(rows[:, :2].copy(), root_sift(desc),
                      rows[:, dog_kernels.KP_RESPONSE].astype(np.float32),
                      rows[:, dog_kernels.KP_SIZE].astype(np.float32), "sift", (w, h))


def close_pairs(points: np.ndarray, sep: float) -> np.ndarray:
    """Index pairs ``(M, 2)`` int64 (``i < j``; an unordered set) of the points ``(N, 2)``
    closer than ``sep`` to each other (Euclidean): sort along x, then a compiled sweep
    (``agent.vision.spread_kernels``). No SciPy: importing ``scipy.spatial`` cost the vision
    worker about a CPU-second at every start."""
    from agent.vision.spread_kernels import sweep_pairs  # noqa: PLC0415 - see _detector

    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    if len(p) < 2:
        return np.zeros((0, 2), dtype=np.int64)
    o = np.argsort(p[:, 0], kind="stable")
    ij = o[sweep_pairs(np.ascontiguousarray(p[o, 0]), np.ascontiguousarray(p[o, 1]),
                       float(sep))]
    return np.sort(ij, axis=1)


def grid_select(keypoints: np.ndarray, responses: np.ndarray, n: int,
                image_size: tuple[int, int], grid: tuple[int, int] = (4, 3),
                min_sep_px: float = 4.0,
                roi: tuple[float, float, float, float] = (0.0, 0.0, 1.0, 1.0)) -> np.ndarray:
    """Indices of up to ``n`` features spread over a ``grid`` = (cols, rows) of cells.

    Round-robin over cells: round k takes the k-th strongest feature of every cell, cells
    in the order of that feature's response. Features closer than ``min_sep_px`` to a
    stronger kept one are dropped first (duplicate detections at other scales or
    orientations; greedy in response order). The returned order is the sending priority:
    a budget cut keeps the prefix, which stays spread.
    ``roi`` = (x0, y0, x1, y1) as fractions of the image: the grid covers that region and
    features outside it come only after every feature inside, strongest first (for a
    forward camera: ground below the horizon first, :func:`default_roi`).
    ``keypoints`` (N, 2) px, ``responses`` (N,): vectorised, O(N log N).
    """
    kp = np.asarray(keypoints, dtype=np.float64).reshape(-1, 2)
    r = np.asarray(responses, dtype=np.float64).reshape(-1)
    if len(kp) == 0 or n <= 0:
        return np.zeros(0, dtype=np.int64)
    w, h = image_size
    gx, gy = grid
    x0, y0, x1, y1 = roi
    by_resp = np.argsort(-r, kind="stable")
    rank = np.empty(len(r), dtype=np.int64)
    rank[by_resp] = np.arange(len(r))
    keep = np.ones(len(r), dtype=bool)
    if min_sep_px > 0 and len(kp) > 1:
        pairs = close_pairs(kp, min_sep_px)
        if len(pairs):
            swap = rank[pairs[:, 0]] > rank[pairs[:, 1]]
            strong = np.where(swap, pairs[:, 1], pairs[:, 0])
            weak = np.where(swap, pairs[:, 0], pairs[:, 1])
            order = np.argsort(rank[strong], kind="stable")
            strong, weak = strong[order], weak[order]
            starts = np.flatnonzero(np.r_[True, strong[1:] != strong[:-1]])
            ends = np.r_[starts[1:], len(strong)]
            for a, b in zip(starts.tolist(), ends.tolist(), strict=True):  # strongest first
                if keep[strong[a]]:
                    keep[weak[a:b]] = False
    fx = (kp[:, 0] / w - x0) / max(x1 - x0, 1e-9)
    fy = (kp[:, 1] / h - y0) / max(y1 - y0, 1e-9)
    inside = (fx >= 0) & (fx < 1) & (fy >= 0) & (fy < 1)
    cx = np.clip((fx * gx).astype(int), 0, gx - 1)
    cy = np.clip((fy * gy).astype(int), 0, gy - 1)
    cell = np.where(inside, cy * gx + cx, gx * gy)  # outside the roi: one last cell
    cand = by_resp[keep[by_resp]]  # kept features, strongest first
    c = cell[cand]
    o = np.argsort(c, kind="stable")  # grouped by cell, strongest first within a cell
    first = np.flatnonzero(np.r_[True, c[o][1:] != c[o][:-1]])
    k_in_cell = np.arange(len(o)) - np.repeat(first, np.diff(np.r_[first, len(o)]))
    k = np.empty(len(cand), dtype=np.int64)
    k[o] = k_in_cell
    outside = c == gx * gy
    k[outside] = 0
    prio = np.lexsort((rank[cand], k, outside))
    return cand[prio[:n]].astype(np.int64)


@dataclass(frozen=True)
class PcaBasis:
    """Linear compression of RootSIFT: ``y = components @ (d - mean)``, quantised per
    dimension with step ``steps`` to int8.

    mean: ``(128,)`` float32; components: ``(D, 128)`` float32 orthonormal rows;
    steps: ``(D,)`` float32 quantisation step per output dimension; basis_id: CRC32 of the
    arrays (sent in each FeatureFrame so mismatched bases are detected); code_dim: how many
    leading dimensions :meth:`quantize` sends by default (``code_dim`` bytes per feature).
    """

    mean: np.ndarray
    components: np.ndarray
    steps: np.ndarray
    basis_id: int
    code_dim: int = DEFAULT_CODE_DIM

    @property
    def dim(self) -> int:
        """D: number of PCA components (the longest code)."""
        return int(self.components.shape[0])

    @staticmethod
    def make(mean: np.ndarray, components: np.ndarray, steps: np.ndarray) -> PcaBasis:
        """A basis from its arrays (cast to float32), with its CRC32 ``basis_id``."""
        m = np.asarray(mean, np.float32)
        c = np.asarray(components, np.float32)
        s = np.asarray(steps, np.float32)
        bid = zlib.crc32(m.tobytes() + c.tobytes() + s.tobytes())
        return PcaBasis(m, c, s, bid)

    def project(self, desc: np.ndarray, dim: int | None = None) -> np.ndarray:
        """``(N, 128)`` RootSIFT -> ``(N, dim)`` float32 (not quantised). PCA components are
        nested: the first ``dim`` (<= D) outputs are a valid lower-dimensional code."""
        c = self.components if dim is None else self.components[:dim]
        return ((np.asarray(desc, np.float32) - self.mean) @ c.T).astype(np.float32)

    def quantize(self, desc: np.ndarray, dim: int | None = None) -> np.ndarray:
        """``(N, 128)`` RootSIFT -> ``(N, dim)`` int8 codes (default: ``code_dim``)."""
        d = self.code_dim if dim is None else int(dim)
        if not 1 <= d <= self.dim:
            raise ValueError(f"dim must be in [1, {self.dim}], got {dim}")
        q = np.rint(self.project(desc, d) / self.steps[:d])
        return np.clip(q, -127, 127).astype(np.int8)

    def steps4(self, dim: int) -> np.ndarray:
        """4-bit quantisation steps of the first ``dim`` outputs."""
        sigma = self.steps[:dim] * 127.0 / 4.0  # steps were 4 sigma / 127 (train_pca.py)
        return (sigma * I4_STEP_SIGMA).astype(np.float32)

    def quantize4(self, desc: np.ndarray, dim: int = DEFAULT_I4_DIM) -> np.ndarray:
        """``(N, 128)`` RootSIFT -> ``(N, dim)`` int8 codes in [-7, 7] (4-bit, even dim)."""
        if not 1 <= dim <= self.dim or dim % 2:
            raise ValueError(f"dim must be even and in [2, {self.dim}], got {dim}")
        q = np.rint(self.project(desc, dim) / self.steps4(dim))
        return np.clip(q, -7, 7).astype(np.int8)

    def steps3(self, dim: int) -> np.ndarray:
        """3-bit quantisation steps of the first ``dim`` outputs."""
        sigma = self.steps[:dim] * 127.0 / 4.0
        return (sigma * B3_STEP_SIGMA).astype(np.float32)

    def quantize3(self, desc: np.ndarray, dim: int = DEFAULT_B3_DIM) -> np.ndarray:
        """``(N, 128)`` RootSIFT -> ``(N, dim)`` int8 mid-rise codes in [-4, 3] (3-bit)."""
        if not 1 <= dim <= self.dim:
            raise ValueError(f"dim must be in [1, {self.dim}], got {dim}")
        q = np.floor(self.project(desc, dim) / self.steps3(dim))
        return np.clip(q, -4, 3).astype(np.int8)

    def dequantize3(self, codes: np.ndarray) -> np.ndarray:
        """``(N, d)`` 3-bit codes -> ``(N, d)`` float32 cell centres in the projected space."""
        c = np.asarray(codes, np.float32)
        if c.ndim != 2 or c.shape[1] > self.dim:
            raise ValueError(f"codes must be (N, <= {self.dim}), got {c.shape}")
        return (c + 0.5) * self.steps3(c.shape[1])

    def dequantize4(self, codes: np.ndarray) -> np.ndarray:
        """``(N, d)`` 4-bit codes -> ``(N, d)`` float32 in the projected space."""
        c = np.asarray(codes, np.float32)
        if c.ndim != 2 or c.shape[1] > self.dim:
            raise ValueError(f"codes must be (N, <= {self.dim}), got {c.shape}")
        return c * self.steps4(c.shape[1])

    def dequantize(self, codes: np.ndarray) -> np.ndarray:
        """``(N, d)`` int8 codes (d <= D leading dimensions) -> ``(N, d)`` float32 in the
        projected space."""
        c = np.asarray(codes, np.float32)
        if c.ndim != 2 or c.shape[1] > self.dim:
            raise ValueError(f"codes must be (N, <= {self.dim}), got {c.shape}")
        return c * self.steps[: c.shape[1]]

    def save(self, path: Path) -> None:
        """Write the ``.npz`` file :meth:`load` reads (components stored as float16)."""
        np.savez_compressed(path, mean=self.mean, components=self.components.astype(np.float16),
                            steps=self.steps)

    @staticmethod
    def load(path: Path) -> PcaBasis:
        """Read a basis written by :meth:`save`."""
        with np.load(path) as z:
            return PcaBasis.make(z["mean"], z["components"].astype(np.float32), z["steps"])


@functools.lru_cache(maxsize=4)
def load_basis(path: str | None = None) -> PcaBasis:
    """The shipped PCA basis (or the one at ``path``), cached."""
    return PcaBasis.load(Path(path) if path else DEFAULT_BASIS)


def default_roi(K: np.ndarray, image_size: tuple[int, int], mount_pitch_deg: float,
                pitch_rad: float, max_axis_deg: float = 45.0
                ) -> tuple[float, float, float, float]:
    """Selection priority region (fractions x0, y0, x1, y1) for a camera.

    A camera whose optical axis is less than ``max_axis_deg`` below the horizon (forward
    camera) gets the image below the horizon row ``cy - fy tan(axis depression)`` first:
    those ground points are the nearest, their parallax fixes the translation direction
    and scale, while features near the horizon only constrain rotation (bench/featurelink
    measures the forward relative-position error with and without). Others: whole image.
    ``K`` (3, 3) px; ``image_size`` (w, h) px; pitch: FRD nose-up positive (rad)."""
    depression = math.radians(mount_pitch_deg) - pitch_rad
    if math.degrees(depression) >= max_axis_deg:
        return (0.0, 0.0, 1.0, 1.0)
    Km = np.asarray(K, dtype=np.float64)
    v_h = Km[1, 2] - Km[1, 1] * math.tan(depression)
    return (0.0, float(np.clip(v_h / image_size[1], 0.0, 0.9)), 1.0, 1.0)


def make_feature_frame(fs: FeatureSet, n: int, *, sender: int, sequence: int, stamp_us: int,
                       K: np.ndarray, mount_pitch_deg: float, altitude_m: float,
                       roll_rad: float, pitch_rad: float, camera_id: int = 0,
                       descriptor: str = DEFAULT_DESCRIPTOR, dim: int | None = None,
                       basis: PcaBasis | None = None,
                       roi: tuple[float, float, float, float] | None = None,
                       packed_keypoints: bool | None = None,
                       delta_y: bool | None = None, keyframe_id: int = 0) -> FeatureFrame:
    """:func:`feature_frame_and_order`'s frame (the arguments are the same)."""
    return feature_frame_and_order(
        fs, n, sender=sender, sequence=sequence, stamp_us=stamp_us, K=K,
        mount_pitch_deg=mount_pitch_deg, altitude_m=altitude_m, roll_rad=roll_rad,
        pitch_rad=pitch_rad, camera_id=camera_id, descriptor=descriptor, dim=dim, basis=basis,
        roi=roi, packed_keypoints=packed_keypoints, delta_y=delta_y,
        keyframe_id=keyframe_id)[0]


def descriptor_codes(descriptors: np.ndarray, descriptor: str, dim: int,
                     basis: PcaBasis | None = None) -> tuple[np.ndarray, int]:
    """Wire codes of ``(N, 128)`` RootSIFT (or ``(N, 32)`` ORB) descriptors in the form
    ``descriptor`` with ``dim`` PCA dimensions, and the basis id they refer to (0: none)."""
    if descriptor in ("rootsift_pca_i4", "rootsift_pca_i8", "rootsift_pca_b3"):
        b = basis or load_basis()
        desc = b.quantize4(descriptors, dim) if descriptor.endswith("i4") else \
            b.quantize3(descriptors, dim) if descriptor.endswith("b3") else \
            b.quantize(descriptors, dim)
        return desc, b.basis_id
    if descriptor == "sift_u8":
        return np.clip(np.rint(descriptors * 255.0), 0, 255).astype(np.uint8), 0
    if descriptor == "orb":
        return descriptors, 0
    raise ValueError(f"unknown descriptor {descriptor!r}")


def feature_frame_and_order(fs: FeatureSet, n: int, *, sender: int, sequence: int,
                            stamp_us: int, K: np.ndarray, mount_pitch_deg: float,
                            altitude_m: float, roll_rad: float, pitch_rad: float,
                            camera_id: int = 0, descriptor: str = DEFAULT_DESCRIPTOR,
                            dim: int | None = None, basis: PcaBasis | None = None,
                            roi: tuple[float, float, float, float] | None = None,
                            packed_keypoints: bool | None = None,
                            delta_y: bool | None = None, keyframe_id: int = 0
                            ) -> tuple[FeatureFrame, np.ndarray]:
    """The sender's side of the link: pick ``n`` spread features of ``fs`` and build a
    :class:`protocol.feature_frame.FeatureFrame` (default: the benchmark's default setting,
    8 PCA dimensions at 3 bits with bit-packed 1/4-px keypoints). ``K`` (3, 3) px;
    attitude/altitude as in the frame. ``dim``: PCA dimensions sent (None = 8).
    ``roi`` (see :func:`grid_select`); None = :func:`default_roi` (ground below the
    horizon first for a forward camera, the whole image for a downward one).
    ``packed_keypoints`` None = True for ``rootsift_pca_b3`` only; ``delta_y`` None = the
    same as packed_keypoints (features then go in ascending y, Rice-coded y differences).
    ``keyframe_id`` >= 1 makes it a keyframe of the delta wire form
    (``agent.vision.tracking``). Returns the frame and ``(n,)`` the indices into ``fs`` of
    its features in wire order."""
    d = DEFAULT_B3_DIM if dim is None else int(dim)
    if roi is None:
        roi = default_roi(K, fs.image_size, mount_pitch_deg, pitch_rad)
    idx = grid_select(fs.keypoints, fs.responses, n, fs.image_size, roi=roi)
    desc, basis_id = descriptor_codes(fs.descriptors[idx], descriptor, d, basis)
    packed = descriptor == "rootsift_pca_b3" if packed_keypoints is None else packed_keypoints
    dy = packed if delta_y is None else bool(delta_y)
    kq = FeatureFrame.quantize_keypoints(fs.keypoints[idx], 4 if packed else 8)
    if dy:
        order = np.argsort(kq[:, 1], kind="stable")
        kq, desc, idx = kq[order], desc[order], idx[order]
    Km = np.asarray(K, dtype=np.float64)
    return FeatureFrame(
        sender=int(sender), sequence=int(sequence), stamp_us=int(stamp_us),
        camera_id=int(camera_id), intrinsics=(Km[0, 0], Km[1, 1], Km[0, 2], Km[1, 2]),
        width=fs.image_size[0], height=fs.image_size[1], mount_pitch_deg=float(mount_pitch_deg),
        altitude_m=float(altitude_m), roll_rad=float(roll_rad), pitch_rad=float(pitch_rad),
        descriptor_kind=descriptor, basis_id=basis_id,
        keypoints_q=kq, descriptors=desc, packed_keypoints=packed, delta_y=dy,
        keyframe_id=int(keyframe_id)), idx


def link_feature_bytes(width: int, height: int, descriptor: str = DEFAULT_DESCRIPTOR,
                       dim: int | None = None, packed_keypoints: bool | None = None) -> float:
    """Bytes (fractional for bit-packed forms) one feature adds to a frame of
    :func:`make_feature_frame` with these arguments: the planner's per-feature cost.
    (Each bit-packed blob pads to a whole byte: budget 2 B of slack per frame.)"""
    packed = descriptor == "rootsift_pca_b3" if packed_keypoints is None else packed_keypoints
    d = DEFAULT_B3_DIM if dim is None else int(dim)
    return feature_bits(descriptor, d, width, height, packed) / 8.0


def link_frame_bytes(header_bytes: int, n: int, width: int, height: int,
                     descriptor: str = DEFAULT_DESCRIPTOR, dim: int | None = None) -> int:
    """Upper bound of the encoded size (payload bytes) of a :func:`make_feature_frame` frame
    with ``n`` features and default keypoint coding, given the zero-feature size
    ``header_bytes``: the planner's ``frame_bytes`` (exact for fixed-width forms; for the
    default Rice-coded y, a bound somewhat above typical frames)."""
    packed = descriptor == "rootsift_pca_b3"
    d = DEFAULT_B3_DIM if dim is None else int(dim)
    return frame_payload_bytes_max(header_bytes, n, descriptor, d, width, height, packed,
                                   delta_y=packed)
