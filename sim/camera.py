"""Intel RealSense D435 depth camera model: MuJoCo depth rendering plus the D400 error model.

What this module does, in the order a frame goes through it:

1. `DepthRenderer` poses a private copy of the scene state (`MjData`) from the sim's `qpos`, renders MuJoCo's
   depth buffer offscreen from a named `<camera>` and converts it to metres along the optical axis
   (`render_true_depth`).
2. `apply_d435_model` turns that ideal depth into what a D435 publishes: seeded Gaussian noise with the datasheet's
   RMS model, 1 mm quantization (uint16, 0 = invalid), and invalid pixels where a real D435 has none: at depth
   discontinuities, in the stereo shadow of the second imager, in the left band the second imager cannot see,
   outside the [Min-Z, max range] interval, and at a small random dropout fraction.
3. `depth_to_points` back-projects a uint16 depth image to an (N, 3) point cloud in the optical frame.

Frames and conventions (DESIGN.md rule 7):

* Optical frame ("camera_optical"): origin at the reference (left) imager's centre of projection,
  +z forward along the optical axis, +x right in the image, +y down in the image. Depth is the z coordinate
  (distance along the optical axis, *not* the Euclidean range), as a RealSense publishes it.
* MuJoCo camera frame: looks along its -z with +y up and +x right. Hence
  ``T_world_camera_optical = T_world_camera_mujoco @ diag(1, -1, -1, 1)`` (a rotation of pi about x).
* Pixel coordinates: (u, v) = (column, row), with the centre of pixel (0, 0) at (0.0, 0.0) (OpenCV / ROS
  convention). A point (x, y, z) in the optical frame projects to u = fx x/z + cx, v = fy y/z + cy.
* Quaternions are (w, x, y, z), as in MuJoCo.
* Units: metres, radians, seconds; depth images are uint16 in units of `D435Params.depth_unit_m` (1 mm).

Intrinsics: MuJoCo's `fovy` camera renders square pixels, and a real D435's rectified depth stream has square
pixels too (fx == fy to within calibration error). We therefore take the datasheet's vertical depth FOV
(58 deg) as the camera's `fovy` and derive fx = fy = (H/2) / tan(fov_v/2), cx = (W-1)/2, cy = (H-1)/2. The
horizontal FOV then follows from the aspect ratio: 2 atan((W/2)/fx) = 88.8 deg for both 848x480 and 424x240,
inside the datasheet's 87 +/- 3 deg. (MuJoCo 4 also renders non-square pixels from `<camera focalpixel=...
sensorsize=... resolution=...>`; we checked, and chose not to use it, because no D435 has fx/fy = 1.03, which an
exact 87 x 58 deg pinhole at 848x480 would need.) `DepthRenderer` refuses a camera whose `fovy` differs from
`D435Params.fov_v_rad`, so the published intrinsics are always those the image was rendered with.

Performance: all per-pixel work is vectorized numpy (float32, preallocated buffers, in-place ops); the stereo
shadow test needs no second render because the stereo pair is rectified (see `D435DepthModel`).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from functools import lru_cache

import mujoco
import numpy as np

__all__ = [
    "D435Mode",
    "D435Params",
    "D435DepthModel",
    "apply_d435_model",
    "DepthRenderer",
    "depth_to_points",
    "calibration_scene_xml",
    "T_CAMERA_MUJOCO_CAMERA_OPTICAL",
]

# Rotation (as a 4x4 transform) from the optical frame (z fwd, x right, y down) to MuJoCo's camera frame
# (-z fwd, x right, y up): p_mujoco_camera = T @ p_optical.
T_CAMERA_MUJOCO_CAMERA_OPTICAL = np.diag([1.0, -1.0, -1.0, 1.0])


# ----------------------------------------------------------------------------------------------------------------
# Parameters
# ----------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class D435Mode:
    """One depth stream resolution of the D435.

    name: "WxH", e.g. "848x480". width, height: pixels. min_z_m: the datasheet's minimum depth (Min-Z, m) at this
    resolution with the default disparity shift of 0: closer surfaces give no depth (the disparity search range of
    the ASIC is exhausted), so the model marks them invalid.
    """

    name: str
    width: int
    height: int
    min_z_m: float


@dataclass(frozen=True)
class D435Params:
    """D435 depth stream parameters (Intel RealSense D400 Series datasheet, doc. 337029), SI units.

    Datasheet values (D430 depth module used by the D435/D435i):
      modes: depth 848x480 (recommended resolution for best depth quality) and 424x240; Min-Z from the
        datasheet's "Minimum-Z Depth" table: 195 mm at 848x480, 105 mm at 424x240.
      frame_rate_hz: 30 Hz (both modes also stream at 6/15/60/90 Hz on the real device) [1/s].
      fov_h_datasheet_rad / fov_v_rad: depth FOV 87 deg x 58 deg (+/-3 deg, +/-1 deg) [rad]. Only fov_v_rad drives
        rendering and intrinsics (see the module docstring); fov_h_datasheet_rad is kept for reference and checks.
      baseline_m: 50 mm between the left (reference) and right imager [m]; the right imager sits at +x of the
        optical frame.
      subpixel_rms_px: 0.08 px, the datasheet's typical subpixel RMS used in its depth RMS error formula
        RMS(z) = z^2 * subpixel / (f_px * baseline) [px].
      max_range_m: 10 m, the datasheet's approximate maximum range [m].
      depth_unit_m: 1 mm, the default depth unit (uint16) [m].

    Model parameters (not in the datasheet; chosen to look like a D435 frame, and documented as such):
      edge_rel_jump: a pixel is invalid when, in its (2 edge_radius_px + 1)^2 neighbourhood, the farthest depth
        exceeds the nearest by more than this fraction of the nearest (stereo matching fails and "flying pixels"
        appear across depth discontinuities; the D400 ASIC and librealsense filters remove them) [1].
      edge_radius_px: neighbourhood radius of that test [px].
      dropout_fraction: fraction of pixels dropped at random (low texture, speckle) [1].
      stereo_occlusion: if True, pixels the right imager cannot see (occluded by nearer surfaces, or outside its
        field of view: the invalid band at the left of every D400 depth image) are invalid.
    """

    modes: tuple[D435Mode, ...] = (
        D435Mode("848x480", 848, 480, 0.195),
        D435Mode("424x240", 424, 240, 0.105),
    )
    frame_rate_hz: float = 30.0
    fov_h_datasheet_rad: float = math.radians(87.0)
    fov_v_rad: float = math.radians(58.0)
    baseline_m: float = 0.050
    subpixel_rms_px: float = 0.08
    max_range_m: float = 10.0
    depth_unit_m: float = 0.001
    edge_rel_jump: float = 0.03
    edge_radius_px: int = 1
    dropout_fraction: float = 0.002
    stereo_occlusion: bool = True

    def __post_init__(self) -> None:
        if not self.modes:
            raise ValueError("D435Params.modes must not be empty")
        names = [m.name for m in self.modes]
        if len(set(names)) != len(names):
            raise ValueError(f"duplicate mode names in {names}")
        for m in self.modes:
            if m.width <= 0 or m.height <= 0 or not (0.0 < m.min_z_m < self.max_range_m):
                raise ValueError(f"bad mode {m}: need positive size and 0 < min_z_m < max_range_m")
        if not (0.0 < self.fov_v_rad < math.pi and 0.0 < self.fov_h_datasheet_rad < math.pi):
            raise ValueError("fields of view must be in (0, pi) rad")
        for name in ("baseline_m", "subpixel_rms_px", "depth_unit_m", "frame_rate_hz"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"{name} must be > 0")
        if self.max_range_m / self.depth_unit_m >= 65535.0:
            raise ValueError("max_range_m / depth_unit_m must fit in uint16 (< 65535)")
        if not self.edge_rel_jump > 0.0 or self.edge_radius_px < 0:
            raise ValueError("edge_rel_jump must be > 0 and edge_radius_px >= 0")
        if not 0.0 <= self.dropout_fraction < 1.0:
            raise ValueError("dropout_fraction must be in [0, 1)")

    # -- lookups ----------------------------------------------------------------------------------------------
    def mode(self, name: str) -> D435Mode:
        """The mode called `name` ("848x480", "424x240"); ValueError for an unknown one."""
        for m in self.modes:
            if m.name == name:
                return m
        raise ValueError(f"unknown D435 mode {name!r}; known: {[m.name for m in self.modes]}")

    @property
    def mjcf_fovy_deg(self) -> float:
        """The value for the cell's `<camera fovy="...">` attribute [deg] (MuJoCo takes degrees)."""
        return math.degrees(self.fov_v_rad)

    def intrinsics(self, mode: str = "848x480") -> tuple[float, float, float, float, int, int]:
        """Pinhole intrinsics (fx, fy, cx, cy, width, height) of `mode`: fx, fy, cx, cy in pixels.

        fx = fy = (height/2) / tan(fov_v/2) (square pixels, as MuJoCo renders them); (cx, cy) = ((W-1)/2, (H-1)/2)
        with pixel centres at integer coordinates. No lens distortion (the D435 depth stream is rectified).
        """
        m = self.mode(mode)
        f = 0.5 * m.height / math.tan(0.5 * self.fov_v_rad)
        return (f, f, 0.5 * (m.width - 1), 0.5 * (m.height - 1), m.width, m.height)

    def fov_h_rad(self, mode: str = "848x480") -> float:
        """Horizontal FOV the square-pixel intrinsics of `mode` give [rad] (88.8 deg for the defaults)."""
        fx, _, _, _, w, _ = self.intrinsics(mode)
        return 2.0 * math.atan(0.5 * w / fx)

    def sigma_z_m(self, z_m, mode: str = "848x480"):
        """Datasheet depth RMS error at depth z: z^2 * subpixel / (f_px * baseline) [m] (scalar or array)."""
        fx = self.intrinsics(mode)[0]
        return np.asarray(z_m) ** 2 * (self.subpixel_rms_px / (fx * self.baseline_m))


# ----------------------------------------------------------------------------------------------------------------
# Error model
# ----------------------------------------------------------------------------------------------------------------


class D435DepthModel:
    """The D435 error model for one mode, with its precomputed tables and scratch buffers.

    Call it as ``model(depth_true_m, rng, out=None) -> uint16 (H, W)``. The steps, all vectorized or compiled:

    * disparity d = fx * baseline / z [px] (z = +inf, no surface, gives d = 0).
    * Stereo occlusion, exact for the rectified pair: a left pixel at column u appears in the right image at
      r(u) = u - d(u) in the same row. It is hidden from the right imager iff some pixel to its right maps at or
      left of it, min_{u' > u} r(u') <= r(u) (the nearer surface at u' lies on its right ray; this is the z-buffer
      test of the right view with the depth map treated as a continuous surface along the row, so it leaves no
      splatting holes). One pass finds where r fails to increase along a row; only around those places a
      sliding-window minimum runs, built by doubling over bands of rows small enough to stay in the CPU cache.
      Pixels with r(u) < -0.5 fall outside the right image (the left invalid band of a D400 frame). The
      projector is not modelled: the D435 also measures without its pattern, so its shadow is not an invalid
      region of its own.
    * Depth discontinuities: invalid if max(z)/min(z) - 1 > edge_rel_jump in the (2r+1)^2 neighbourhood, computed
      as max(d) max(z) > (1 + edge_rel_jump) fb (min(d) = fb / max(z)); both maxima are Open3D's compiled
      morphological dilation (`open3d.t.geometry.Image.dilate`, exact, border pixels use the pixels present).
    * Range: invalid if z < Min-Z of the mode or z > max_range_m (also every pixel without a surface).
    * Noise: z + sigma_z(z) g, sigma_z(z) = z^2 subpixel / (fx baseline), then rounded to the depth unit. g is a
      window of H*W consecutive values, at a random offset and with a random sign, of a table of independent
      N(0, 1) float32 samples drawn once (4 H*W long, shared by every model of that size): within a frame the
      g are independent standard normals, and a pixel's g in two frames are different table entries, so the
      statistics are those of fresh draws (per-pixel RMS, mean, independence across pixels and over time at a
      pixel) at the cost of one random integer instead of H*W normals. What differs from fresh draws: the noise
      field of one frame is, up to sign, a shifted copy of another's (scaled by each pixel's sigma_z). Per-pixel
      independent like the datasheet's RMS (the real error is spatially correlated over the matching window).
    * Dropout: Binomial(N, dropout_fraction) pixel indices drawn uniformly with replacement.

    The random draws are, in order: the table offset and the sign (two integers), one binomial, that many
    integers; so a seeded `np.random.Generator` gives the same frame for the same input.
    """

    #: Rows per band of the stereo test (keeps its scratch buffers in the L2 cache).
    STEREO_BAND_ROWS = 48

    def __init__(self, params: D435Params = D435Params(), mode: str = "848x480") -> None:
        self.params = params
        self.mode = params.mode(mode)
        fx, _, _, _, w, h = params.intrinsics(mode)
        self.shape = (h, w)
        self._fb = np.float32(fx * params.baseline_m)  # disparity = fb / z [px m]
        self._k_sigma = np.float32(params.subpixel_rms_px / (fx * params.baseline_m))  # sigma = k z^2 [1/m]
        self._inv_unit = np.float32(1.0 / params.depth_unit_m)
        self._min_z = np.float32(self.mode.min_z_m)
        self._max_z = np.float32(params.max_range_m)
        self._jump = np.float32(1.0 + params.edge_rel_jump)
        self._u = np.arange(w, dtype=np.float32)  # column coordinate of each pixel centre
        f32 = lambda: np.empty((h, w), np.float32)  # noqa: E731
        b8 = lambda: np.empty((h, w), np.bool_)  # noqa: E731
        self._disp, self._a, self._b, self._c = f32(), f32(), f32(), f32()
        self._invalid, self._tmpb = b8(), b8()
        self._n = h * w
        self._table = _normal_table(4 * self._n)

    # -- the pieces (each writes into `self._invalid` or returns a view of a scratch buffer) ------------------
    def _stereo_invalid(self, disp: np.ndarray, invalid: np.ndarray) -> None:
        r = np.subtract(self._u, disp, out=self._a)  # right-image column of every left pixel
        h, w = r.shape
        occl = self._tmpb
        occl[:, -1] = False
        # The window of one column: u is hidden by u + 1. Where r increases strictly along a row from u to the
        # row's end, nothing right of u maps at or left of r(u), so every hidden pixel lies at or left of a
        # column s with r(s + 1) <= r(s) (a "step"); bands of rows without steps are done after this one pass.
        steps = np.less_equal(r[:, 1:], r[:, :-1], out=occl[:, :-1])
        band = self.STEREO_BAND_ROWS
        for v0 in range(0, h, band):
            sb = steps[v0 : v0 + band]
            cols = np.flatnonzero(sb.any(axis=0))
            if cols.size == 0:
                continue
            # Only u' with u' - u <= d(u') - d(u) <= max(d) - min(d) can satisfy r(u') <= r(u), so a window
            # minimum over the next L >= max(d) - min(d) columns is exact (+1 px covers float rounding). Hidden
            # pixels u satisfy s - L <= u <= s for a step s, so only columns [s_min - L, s_max + L] are needed.
            db = disp[v0 : v0 + band]
            L = min(int(math.ceil(float(db.max()) - float(db.min()) + 1.0)), w)
            lo, hi = max(0, int(cols[0]) - L), int(cols[-1]) + 1  # the pixels to decide: [lo, hi)
            end = min(w, hi + L)
            rb = r[v0 : v0 + band, lo:end]
            spare = (self._b[v0 : v0 + band, lo:end], self._c[v0 : v0 + band, lo:end])
            # Window minimum by doubling (log2 L vectorized passes over a band that stays in the cache), rather
            # than a sequential running minimum (np.minimum.accumulate is ~3x slower, scipy's minimum_filter1d ~4x).
            cur, nxt = rb, spare[0]
            k = 1
            while k < L:  # invariant: cur[:, u] = min(r[:, u:u+k]) within the block
                np.minimum(cur[:, :-k], cur[:, k:], out=nxt[:, :-k])
                nxt[:, -k:] = cur[:, -k:]
                cur, nxt = nxt, (spare[1] if nxt is spare[0] else spare[0])
                k *= 2
            n = min(hi, w - 1) - lo  # the last column of a row has nothing to its right
            np.less_equal(cur[:, 1 : n + 1], rb[:, :n], out=occl[v0 : v0 + band, lo : lo + n])
        np.logical_or(invalid, occl, out=invalid)
        np.less(r, np.float32(-0.5), out=occl)
        np.logical_or(invalid, occl, out=invalid)

    def _edge_invalid(self, z: np.ndarray, disp: np.ndarray, invalid: np.ndarray) -> None:
        rad = self.params.edge_radius_px
        if rad == 0:
            return
        # max(d) > jump min(d) with min(d) = fb / max(z)  <=>  max(d) max(z) > jump fb. No surface anywhere in
        # the window (max(d) = 0, max(z) = inf) gives NaN, which compares False, as 0 > 0 did.
        prod = _dilate(disp, rad)
        with np.errstate(invalid="ignore"):
            np.multiply(prod, _dilate(z, rad), out=prod)
        np.greater(prod, self._jump * self._fb, out=self._tmpb)
        np.logical_or(invalid, self._tmpb, out=invalid)

    def invalid_mask(self, depth_true_m: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
        """Boolean (H, W) mask of the pixels the model invalidates (True = invalid); a view of a scratch buffer.

        With `rng`, the random dropout drawn from it is included (not the pixels __call__ would drop for the same
        generator state, since __call__ draws the noise first).
        """
        z = self._check(depth_true_m)
        self._deterministic_invalid(z)
        if rng is not None:
            self._dropout(rng)
        return self._invalid

    # -- internals ---------------------------------------------------------------------------------------------
    def _check(self, depth_true_m: np.ndarray) -> np.ndarray:
        z = np.asarray(depth_true_m)
        if z.shape != self.shape:
            raise ValueError(f"depth image shape {z.shape} != {self.shape} of mode {self.mode.name}")
        if z.dtype != np.float32 or not z.flags.c_contiguous:
            z = np.ascontiguousarray(z, dtype=np.float32)
        if not z.min() > 0.0:  # also rejects NaN
            raise ValueError("true depth must be > 0 everywhere (use +inf for no surface), and not NaN")
        return z

    def _deterministic_invalid(self, z: np.ndarray) -> None:
        invalid = self._invalid
        np.less(z, self._min_z, out=invalid)
        np.greater(z, self._max_z, out=self._tmpb)
        np.logical_or(invalid, self._tmpb, out=invalid)
        disp = np.divide(self._fb, z, out=self._disp)
        if self.params.stereo_occlusion:
            self._stereo_invalid(disp, invalid)
        self._edge_invalid(z, disp, invalid)

    def _standard_normal(self, rng: np.random.Generator) -> tuple[np.ndarray, float]:
        """(g, sign): an (H, W) read-only view of H*W independent N(0, 1) float32 table values and a sign +-1."""
        off = int(rng.integers(0, self._table.size - self._n + 1))
        sign = 1.0 if int(rng.integers(0, 2)) else -1.0
        return self._table[off : off + self._n].reshape(self.shape), sign

    def _dropout(self, rng: np.random.Generator) -> None:
        n = self._invalid.size
        k = int(rng.binomial(n, self.params.dropout_fraction)) if self.params.dropout_fraction > 0 else 0
        if k:
            self._invalid.reshape(-1)[rng.integers(0, n, size=k)] = True

    def __call__(
        self, depth_true_m: np.ndarray, rng: np.random.Generator, out: np.ndarray | None = None
    ) -> np.ndarray:
        """uint16 (H, W) depth in units of depth_unit_m (0 = invalid) from true depth [m] (float, +inf = none)."""
        z = self._check(depth_true_m)
        if out is None:
            out = np.empty(self.shape, np.uint16)
        elif out.shape != self.shape or out.dtype != np.uint16:
            raise ValueError(f"out must be uint16 {self.shape}")
        self._deterministic_invalid(z)
        g, sign = self._standard_normal(rng)  # draws 1 and 2
        # counts = (z + k z^2 g) / unit = ((sign k / unit) z g + 1 / unit) z, in four in-place passes.
        noisy = np.multiply(g, np.float32(sign * self._k_sigma * self._inv_unit), out=self._a)
        with np.errstate(invalid="ignore"):  # +inf (no surface) pixels give inf/NaN here; they are invalid anyway
            noisy *= z
            noisy += self._inv_unit
            noisy *= z
        self._dropout(rng)  # draws 3 and 4
        # Invalid pixels (including +inf) become 0 before the cast; valid ones are in [Min-Z, max range].
        np.copyto(noisy, np.float32(0.0), where=self._invalid)
        np.rint(noisy, out=noisy)
        np.copyto(out, noisy, casting="unsafe")
        return out


@lru_cache(maxsize=4)
def _normal_table(n: int) -> np.ndarray:
    """n independent N(0, 1) float32 samples from a fixed seed (read-only, shared by models of the same size)."""
    t = np.random.default_rng(0x0D435).standard_normal(n, dtype=np.float32)
    t.flags.writeable = False
    return t


def _dilate(img: np.ndarray, radius: int) -> np.ndarray:
    """Max over the (2 radius + 1)^2 neighbourhood of each pixel of a float32 (H, W) image (Open3D, compiled).

    Exact: border pixels take the maximum of the neighbours present (as with edge padding). A new array.
    """
    import open3d as o3d  # imported here: the renderer's process pays for it only when the edge test runs

    t = o3d.core.Tensor.from_numpy(np.ascontiguousarray(img, dtype=np.float32))
    return o3d.t.geometry.Image(t).dilate(2 * radius + 1).as_tensor().numpy().reshape(img.shape)


def apply_d435_model(
    depth_true_m: np.ndarray,
    params: D435Params = D435Params(),
    mode: str = "848x480",
    rng: np.random.Generator | None = None,
) -> np.ndarray:
    """D435 depth frame (uint16, units of params.depth_unit_m, 0 = invalid) from true depth [m] along the axis.

    `depth_true_m`: (H, W) float array matching `mode`, > 0 everywhere, +inf (or anything beyond max range) where
    there is no surface. `rng` is required for reproducibility (a seeded np.random.Generator); see D435DepthModel
    for the model. For repeated frames keep a D435DepthModel (it reuses its tables and buffers).
    """
    if rng is None:
        raise ValueError("apply_d435_model needs a seeded np.random.Generator (rng=np.random.default_rng(seed))")
    return D435DepthModel(params, mode)(depth_true_m, rng)


# ----------------------------------------------------------------------------------------------------------------
# Point cloud
# ----------------------------------------------------------------------------------------------------------------


@lru_cache(maxsize=16)
def _ray_table(intrinsics: tuple, stride: int) -> np.ndarray:
    """(x/z, y/z, 1) of every pixel centre of the strided grid, row-major, as one read-only float32 (n, 3) array
    viewed as n 12-byte records (so one boolean gather picks whole rays)."""
    fx, fy, cx, cy, w, h = intrinsics
    xs = ((np.arange(0, int(w), stride, dtype=np.float64) - cx) / fx).astype(np.float32)
    ys = ((np.arange(0, int(h), stride, dtype=np.float64) - cy) / fy).astype(np.float32)
    rays = np.empty((ys.size, xs.size, 3), np.float32)
    rays[..., 0] = xs[None, :]
    rays[..., 1] = ys[:, None]
    rays[..., 2] = 1.0
    records = rays.reshape(-1, 3).view(np.dtype((np.void, 12))).reshape(-1)
    records.flags.writeable = False
    return records


def depth_to_points(
    depth_u16: np.ndarray, intrinsics: tuple, stride: int = 1, depth_unit: float = 0.001
) -> np.ndarray:
    """Back-project a depth image to float32 (N, 3) points [m] in the optical frame, dropping 0 (invalid) pixels.

    intrinsics: (fx, fy, cx, cy, width, height) as from D435Params.intrinsics. stride: use every stride-th row and
    column (pixel (0, 0) always included). depth_unit: metres per depth count. Points come in row-major pixel
    order.
    """
    fx, fy, cx, cy, w, h = intrinsics
    if depth_u16.shape != (int(h), int(w)):
        raise ValueError(f"depth shape {depth_u16.shape} != intrinsics' ({int(h)}, {int(w)})")
    if stride < 1:
        raise ValueError("stride must be >= 1")
    key = (float(fx), float(fy), float(cx), float(cy), int(w), int(h))
    rays = _ray_table(key, int(stride))
    d = depth_u16[::stride, ::stride] if stride > 1 else depth_u16
    valid = (d != 0).reshape(-1)
    z = np.multiply(d.reshape(-1)[valid], np.float32(depth_unit), dtype=np.float32)
    # One gather of whole (x/z, y/z, 1) records beats three per-coordinate gathers (and a (N, 3) x (N, 1)
    # broadcast multiply, whose inner loop is 3 long) by 1.3-4x here.
    pts = rays[valid].view(np.float32).reshape(-1, 3)
    pts[:, 0] *= z
    pts[:, 1] *= z
    pts[:, 2] = z
    return pts


# ----------------------------------------------------------------------------------------------------------------
# Renderer
# ----------------------------------------------------------------------------------------------------------------


def _new_gl_context(width: int, height: int):
    """A current offscreen OpenGL context: the MUJOCO_GL backend if one is set, else EGL, else OSMesa.

    mujoco binds `mujoco.GLContext` when it is first imported (GLFW when MUJOCO_GL is unset, which needs a display),
    so with MUJOCO_GL unset the headless backends are imported directly. The PyOpenGL platform is fixed per
    process by the first backend that loads, so the OSMesa fallback only helps when EGL fails to import.
    """
    backend = os.environ.get("MUJOCO_GL", "").strip().lower()
    candidates = ["egl", "osmesa"] if backend in ("", "egl") else [backend]
    errors = []
    for name in candidates:
        try:
            if name == "egl":
                from mujoco.egl import GLContext
            elif name == "osmesa":
                from mujoco.osmesa import GLContext
            else:
                GLContext = mujoco.GLContext
            ctx = GLContext(width, height)
            ctx.make_current()
            return ctx
        except Exception as exc:  # noqa: BLE001 - reported below with every backend tried
            errors.append(f"{name}: {exc!r}")
    raise RuntimeError(
        "cannot create an offscreen OpenGL context (" + "; ".join(errors) + "). Set MUJOCO_GL=egl or "
        "MUJOCO_GL=osmesa in the environment before mujoco is first imported."
    )


class DepthRenderer:
    """Renders D435 depth frames of a MuJoCo model from the camera named `camera`.

    Owns its own MjData (posed by `set_qpos`, never stepped) and an offscreen OpenGL context; not thread-safe, use
    it from the thread that created it. The model is only read (its visual/quality offsamples is set to 0 for
    the moment the GL context is made, then restored).

    Requirements on the model (checked here, with a message naming the attribute to change):
      * `<camera name=camera fovy="58">` (params.mjcf_fovy_deg), perspective, not the sensorsize/focal form;
      * `<visual><global offwidth=W offheight=H/>` at least the mode's size (MuJoCo's default is 640x480);
      * the near clip plane `visual/map/znear * statistic/extent` below the mode's Min-Z, or nearer objects
        would be clipped away instead of occluding.
    The depth image shows what MuJoCo's default visual option shows (geom groups 0-2), without sites or decor,
    rendered without multisampling (the model's visual/quality offsamples is ignored).
    Surfaces beyond the far clip plane (`visual/map/zfar * extent`) are not seen. The true depth's resolution is
    the depth buffer's: about z^2 / near * 6e-8 for a 24-bit buffer (6 um at 1 m with a 1 cm near plane).
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        camera: str,
        mode: str = "848x480",
        params: D435Params = D435Params(),
        max_geom: int = 10000,
    ) -> None:
        self._ctx = None
        self._gl = None
        self.model = model
        self.params = params
        self.mode = params.mode(mode)
        self.intrinsics = params.intrinsics(mode)
        w, h = self.mode.width, self.mode.height
        cam_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        if cam_id < 0:
            names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(model.ncam)]
            raise ValueError(f"camera {camera!r} not in the model (cameras: {names})")
        self.camera_id = cam_id
        self.camera = camera
        self._check_model(model, cam_id, w, h)

        self.data = mujoco.MjData(model)
        self._opt = mujoco.MjvOption()
        self._opt.sitegroup[:] = 0  # sites are markers, not surfaces
        self._cam = mujoco.MjvCamera()
        self._cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._cam.fixedcamid = cam_id
        self._scene = mujoco.MjvScene(model, maxgeom=max_geom)
        self._catmask = int(mujoco.mjtCatBit.mjCAT_STATIC) | int(mujoco.mjtCatBit.mjCAT_DYNAMIC)
        self._rect = mujoco.MjrRect(0, 0, w, h)
        self._gl = _new_gl_context(w, h)
        # No multisampling: a depth pixel is the surface at the pixel centre, as in the intrinsics (MSAA would also
        # triple the render time on the CPU). offsamples is only read while the context is made, so the caller's
        # model is restored at once.
        offsamples = int(model.vis.quality.offsamples)
        model.vis.quality.offsamples = 0
        try:
            self._ctx = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_100)
        except Exception:
            self.close()
            raise
        finally:
            model.vis.quality.offsamples = offsamples
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._ctx)
        self._ctx.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR  # reversed Z: 0 at the far plane
        flags = self._scene.flags
        for flag, on in (
            (mujoco.mjtRndFlag.mjRND_SEGMENT, True),  # flat colours: no lighting work, depth unchanged
            (mujoco.mjtRndFlag.mjRND_IDCOLOR, True),
            (mujoco.mjtRndFlag.mjRND_SHADOW, False),
            (mujoco.mjtRndFlag.mjRND_REFLECTION, False),
            (mujoco.mjtRndFlag.mjRND_SKYBOX, False),
            (mujoco.mjtRndFlag.mjRND_FOG, False),
            (mujoco.mjtRndFlag.mjRND_HAZE, False),
            (mujoco.mjtRndFlag.mjRND_POST_PROCESSING, False),
        ):
            flags[flag] = on

        # Window depth b (reversed Z, [0, 1]) to metres: z = far near / ((far - near) b + near), in float32.
        near = float(model.vis.map.znear * model.stat.extent)
        far = float(model.vis.map.zfar * model.stat.extent)
        self.clip_near_m, self.clip_far_m = near, far
        self._c = np.float32(near / (far - near))
        self._d = np.float32(far * near / (far - near))
        self._no_surface = np.float32(far * (1.0 - 1e-4))  # at/after the far plane: nothing was hit
        self._raw = np.empty((h, w), np.float32)
        self._depth = np.empty((h, w), np.float32)
        self._noise = D435DepthModel(params, mode)
        self._out = np.empty((h, w), np.uint16)

        self.set_qpos(self.data.qpos)  # model's qpos0
        self._check_frustum()

    # -- checks ------------------------------------------------------------------------------------------------
    def _check_model(self, model: mujoco.MjModel, cam_id: int, w: int, h: int) -> None:
        ow, oh = int(model.vis.global_.offwidth), int(model.vis.global_.offheight)
        if ow < w or oh < h:
            raise ValueError(
                f"the model's offscreen buffer is {ow}x{oh}, smaller than the {self.mode.name} depth mode: set "
                f'<visual><global offwidth="{max(ow, w)}" offheight="{max(oh, h)}"/></visual> in the MJCF'
            )
        if int(model.cam_projection[cam_id]) != int(mujoco.mjtProjection.mjPROJ_PERSPECTIVE):
            raise ValueError(f"camera {self.camera!r} must be perspective (not orthographic)")
        if np.any(model.cam_sensorsize[cam_id] != 0):
            raise ValueError(
                f"camera {self.camera!r} uses sensorsize/focal intrinsics; give it "
                f'fovy="{self.params.mjcf_fovy_deg:g}" instead (D435 square-pixel intrinsics)'
            )
        fovy = float(model.cam_fovy[cam_id])
        if abs(fovy - self.params.mjcf_fovy_deg) > 1e-6:
            raise ValueError(
                f'camera {self.camera!r} has fovy="{fovy:g}" deg; the D435 model needs '
                f'fovy="{self.params.mjcf_fovy_deg:g}" (vertical depth FOV) so the image matches its intrinsics'
            )
        near = float(model.vis.map.znear * model.stat.extent)
        if near >= self.mode.min_z_m:
            raise ValueError(
                f"near clip plane {near:.3f} m (visual/map znear x statistic extent) is not below the D435 Min-Z "
                f"{self.mode.min_z_m} m: lower <visual><map znear=.../></visual>"
            )

    def _check_frustum(self) -> None:
        """The frustum MuJoCo actually renders must be the published intrinsics' (guards against API changes)."""
        mujoco.mjv_updateScene(self.model, self.data, self._opt, None, self._cam, self._catmask, self._scene)
        gl = self._scene.camera[0]
        fy_render = 0.5 * self.mode.height * gl.frustum_near / gl.frustum_top
        fy = self.intrinsics[1]
        if abs(fy_render - fy) > 1e-3 * fy or abs(gl.frustum_top + gl.frustum_bottom) > 1e-6 or gl.frustum_center:
            raise RuntimeError(
                f"MuJoCo's frustum (top {gl.frustum_top}, bottom {gl.frustum_bottom}, center {gl.frustum_center}, "
                f"near {gl.frustum_near}) does not match fy={fy:.3f} px centred"
            )

    # -- API ---------------------------------------------------------------------------------------------------
    def set_qpos(self, qpos: np.ndarray) -> None:
        """Pose the scene from generalized positions (model.nq,) (free-joint quaternions (w, x, y, z))."""
        q = np.asarray(qpos, dtype=np.float64)
        if q.shape != (self.model.nq,):
            raise ValueError(f"qpos shape {q.shape} != ({self.model.nq},)")
        if not np.all(np.isfinite(q)):
            raise ValueError("qpos must be finite")
        self.data.qpos[:] = q
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_comPos(self.model, self.data)  # subtree CoMs, for tracking camera modes
        mujoco.mj_camlight(self.model, self.data)

    def _render_into(self, depth: np.ndarray) -> np.ndarray:
        if self._ctx is None:
            raise RuntimeError("DepthRenderer is closed")
        self._gl.make_current()
        mujoco.mjv_updateScene(self.model, self.data, self._opt, None, self._cam, self._catmask, self._scene)
        mujoco.mjr_render(self._rect, self._scene, self._ctx)
        mujoco.mjr_readPixels(None, self._raw, self._rect, self._ctx)
        # OpenGL rows are bottom-up: the flip is a view, folded into the conversion.
        np.add(self._raw[::-1], self._c, out=depth)
        np.divide(self._d, depth, out=depth)
        np.copyto(depth, np.float32(np.inf), where=depth >= self._no_surface)
        return depth

    def render_true_depth(self) -> np.ndarray:
        """float32 (H, W) depth [m] along the optical axis, +inf where no surface is hit (a new array)."""
        return self._render_into(np.empty_like(self._depth))

    def render(self, rng: np.random.Generator) -> np.ndarray:
        """uint16 (H, W) D435 depth [depth_unit_m counts, 0 = invalid] of the current pose (a new array)."""
        return self._noise(self._render_into(self._depth), rng, out=np.empty_like(self._out))

    def camera_pose(self) -> np.ndarray:
        """T_world_camera_optical: 4x4 homogeneous transform of the optical frame (z fwd, x right, y down)."""
        T = np.eye(4)
        T[:3, :3] = self.data.cam_xmat[self.camera_id].reshape(3, 3)
        T[:3, 3] = self.data.cam_xpos[self.camera_id]
        return T @ T_CAMERA_MUJOCO_CAMERA_OPTICAL

    def camera_pose_pos_quat(self) -> tuple[np.ndarray, np.ndarray]:
        """The optical frame's position [m] and orientation as a unit quaternion (w, x, y, z), in the world."""
        T = self.camera_pose()
        quat = np.empty(4)
        mujoco.mju_mat2Quat(quat, T[:3, :3].reshape(-1))
        return T[:3, 3].copy(), quat

    def close(self) -> None:
        """Free the OpenGL resources (idempotent)."""
        if self._ctx is not None:
            if self._gl is not None:
                self._gl.make_current()
            self._ctx.free()
            self._ctx = None
        if self._gl is not None:
            self._gl.free()
            self._gl = None

    def __enter__(self) -> "DepthRenderer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:
            pass


# ----------------------------------------------------------------------------------------------------------------
# Calibration scene (the camera tests and sim.bench use it)
# ----------------------------------------------------------------------------------------------------------------


def calibration_scene_xml(
    params: D435Params = D435Params(),
    box_center_xy_m: tuple[float, float] = (0.0, 0.0),
    box_half_size_m: tuple[float, float, float] = (0.05, 0.05, 0.05),
    wall_half_size_m: float = 20.0,
    camera_name: str = "d435",
) -> str:
    """A self-contained MJCF scene for checking the camera model; qpos = [wall_distance_m, box_distance_m].

    The camera sits at the world origin looking along world -z (MuJoCo's camera convention, so the optical frame
    is x = world x, y = -world y, z = -world z). A large flat box ("wall") faces it, its front face at depth
    qpos[0]; a smaller box whose front face is at depth qpos[1] and whose centre is at optical (x, y) =
    box_center_xy_m can be put in front of it (put it behind the wall, e.g. qpos[1] = qpos[0] + 1, to hide it).
    Clip planes: near 10 mm, far 40 m. The offscreen buffer fits the largest mode.
    """
    w = max(m.width for m in params.modes)
    h = max(m.height for m in params.modes)
    bx, by = box_center_xy_m
    sx, sy, sz = box_half_size_m
    t = 0.05  # wall half-thickness [m]
    return f"""<mujoco model="d435_calibration">
  <statistic extent="1" center="0 0 0"/>
  <visual><global offwidth="{w}" offheight="{h}"/><map znear="0.01" zfar="40"/></visual>
  <worldbody>
    <camera name="{camera_name}" pos="0 0 0" fovy="{params.mjcf_fovy_deg:.12g}"/>
    <body name="wall">
      <joint name="wall_distance" type="slide" axis="0 0 -1"/>
      <geom type="box" size="{wall_half_size_m} {wall_half_size_m} {t}" pos="0 0 {-t}" contype="0" conaffinity="0"/>
    </body>
    <body name="box">
      <joint name="box_distance" type="slide" axis="0 0 -1"/>
      <geom type="box" size="{sx} {sy} {sz}" pos="{bx} {-by} {-sz}" contype="0" conaffinity="0"/>
    </body>
  </worldbody>
</mujoco>"""
