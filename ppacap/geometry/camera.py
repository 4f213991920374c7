"""The camera model: pinhole intrinsics from an image size and field of view, the calibration
message, per-pixel rays, the active-stereo depth noise model and the presets (D435, the paper's).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum
from statistics import NormalDist

import numpy as np

from ppacap.errors import PpacapError
from ppacap.messages.foxglove import CameraCalibration, Time


@dataclass(frozen=True)
class StereoDepthNoise:
    """Active-stereo depth error: RMS sigma_z = z^2 * subpixel / (f_px * baseline_m), in disparity.

    Defaults are the Intel RealSense D435's: 50 mm baseline and a subpixel RMS of 0.08, the
    figure Intel gives for a well-textured scene ("Best-Known-Methods for Tuning Intel RealSense
    D400 Depth Cameras", depth RMS error formula). A stereo matcher finds each pixel's disparity
    from a window of its neighbours, so neighbouring errors are correlated: the disparity error
    is a Gaussian random field with that RMS and a Gaussian correlation of ``correlation_px``.
    Disparity is then rounded to ``disparity_step_px`` (librealsense's 1/32 px fixed point).
    Readings beyond ``max_range_m`` or closer than ``min_range_m`` are dropped, and ``dropout``
    of the remaining pixels in blobs of about the same size (where matching failed on a patch).
    """

    baseline_m: float = 0.050
    subpixel: float = 0.08
    min_range_m: float = 0.2
    max_range_m: float = 10.0
    dropout: float = 0.01
    correlation_px: float = 2.0
    disparity_step_px: float = 1.0 / 32.0

    def sigma_m(self, depth_m: np.ndarray, focal_px: float) -> np.ndarray:
        """RMS depth error (m) at each depth: the disparity RMS carried through z = f b / d."""
        return depth_m * depth_m * np.float32(self.subpixel / (focal_px * self.baseline_m))

    def box_average_factor(self, size_px: int) -> float:
        """What a size x size mean of neighbouring readings leaves of the RMS error: 1 / size for
        independent pixels, more for correlated ones. Exact for the separable Gaussian
        correlation: the mean of the row-wise correlations over all pixel pairs of one row."""
        offsets = np.arange(size_px)
        lags = offsets[:, None] - offsets[None, :]
        correlation = np.exp(-(lags**2) / (4 * self.correlation_px**2)) if self.correlation_px > 0 else (lags == 0).astype(float)
        return float(correlation.sum() / size_px**2)

    def apply(self, depth_m: np.ndarray, focal_px: float, normal: np.ndarray, holes: np.ndarray) -> np.ndarray:
        """Noisy depth (H, W) float32, 0 = dropped, from two unit-variance fields shaped like it
        (``correlated_normal``): ``normal`` moves each disparity, ``holes`` below its ``dropout``
        quantile drops the pixel."""
        depth = np.asarray(depth_m, dtype=np.float32)
        keep = (depth >= self.min_range_m) & (depth <= self.max_range_m) & (holes >= np.float32(_normal_quantile(self.dropout)))
        fb = np.float32(focal_px * self.baseline_m)
        step = np.float32(self.disparity_step_px)
        disparity_px = fb / np.where(keep, depth, np.float32(1.0)) + normal * np.float32(self.subpixel)
        if step > 0:
            disparity_px = np.round(disparity_px / step) * step
        keep &= disparity_px > 0
        return np.where(keep, fb / np.where(keep, disparity_px, np.float32(1.0)), np.float32(0.0))

    def sample(self, depth_m: np.ndarray, focal_px: float, rng: np.random.Generator) -> np.ndarray:
        """Noisy depth (H, W) with fresh fields drawn from ``rng``."""
        shape = np.shape(depth_m)
        fields = [correlated_normal(shape, self.correlation_px, rng) for _ in range(2)]
        return self.apply(depth_m, focal_px, *fields)


def correlated_normal(shape: tuple[int, ...], correlation_px: float, rng: np.random.Generator) -> np.ndarray:
    """A (H, W) float32 Gaussian random field with unit variance at every pixel and Gaussian
    correlation of ``correlation_px`` (standard deviation of the smoothing kernel; 0: independent).

    White noise on a margin-padded grid, smoothed with a separable Gaussian kernel, cropped and
    scaled by the kernel's exact norm, so borders have the same variance as the middle.
    """
    height, width = shape
    if correlation_px <= 0:
        return rng.standard_normal(shape, dtype=np.float32)
    import cv2

    margin = math.ceil(3 * correlation_px)
    kernel = cv2.getGaussianKernel(2 * margin + 1, correlation_px, cv2.CV_32F)
    white = rng.standard_normal((height + 2 * margin, width + 2 * margin), dtype=np.float32)
    smooth = cv2.sepFilter2D(white, cv2.CV_32F, kernel, kernel, borderType=cv2.BORDER_CONSTANT)
    return smooth[margin : margin + height, margin : margin + width] / np.float32(np.sum(kernel**2))


def _normal_quantile(p: float) -> float:
    """The standard normal's quantile at p (-inf at 0: nothing is dropped)."""
    return -math.inf if p <= 0.0 else NormalDist().inv_cdf(min(p, 1.0 - 1e-12))


@dataclass(frozen=True)
class CameraSpec:
    """A pinhole camera: image size, horizontal field of view (square pixels) and frame rate."""

    width_px: int
    height_px: int
    hfov_rad: float
    rate_hz: float
    noise: StereoDepthNoise | None = None

    @property
    def focal_px(self) -> float:
        return (self.width_px / 2) / math.tan(self.hfov_rad / 2)

    @property
    def vfov_rad(self) -> float:
        return 2 * math.atan((self.height_px / 2) / self.focal_px)

    @property
    def intrinsics(self) -> np.ndarray:
        """K (3, 3); the principal point is the image centre."""
        f = self.focal_px
        return np.array([[f, 0.0, self.width_px / 2], [0.0, f, self.height_px / 2], [0.0, 0.0, 1.0]])

    def calibration(self, stamp_ns: int, frame_id: str = "camera") -> CameraCalibration:
        k = self.intrinsics
        return CameraCalibration(
            timestamp=Time.from_ns(stamp_ns),
            frame_id=frame_id,
            width=self.width_px,
            height=self.height_px,
            D=[0.0] * 5,
            K=k.ravel().tolist(),
            P=np.hstack([k, np.zeros((3, 1))]).ravel().tolist(),
        )

    def rays_camera(self) -> np.ndarray:
        """Unit ray directions (3, H, W), float32, in the optical frame through every pixel centre.

        Component-major, so each of x, y, z is one contiguous image for vectorized arithmetic.
        """
        u, v = np.meshgrid(np.arange(self.width_px) + 0.5, np.arange(self.height_px) + 0.5)
        k = self.intrinsics
        rays = np.stack([(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1], np.ones_like(u)])
        return np.ascontiguousarray(rays / np.linalg.norm(rays, axis=0), dtype=np.float32)


class CameraPreset(str, Enum):
    D435 = "d435"
    """RealSense D435 at 640x480, 15 Hz (the paper's onboard setting), stereo depth noise."""
    D435_424 = "d435-424x240"
    """The D435's 424x240 mode: same optics and noise, a quarter of the pixels."""
    PAPER = "paper"
    """The paper's simulator: 1920x1080, 90 degree field of view, exact depth."""

    def spec(self) -> CameraSpec:
        # 69.4 degrees is the D435 color sensor's horizontal field of view; at 4:3 with square
        # pixels the vertical one is about 54.9 degrees (42.5 is the 16:9 modes').
        if self is CameraPreset.D435:
            return CameraSpec(640, 480, math.radians(69.4), 15.0, noise=StereoDepthNoise())
        if self is CameraPreset.D435_424:
            return CameraSpec(424, 240, math.radians(69.4), 15.0, noise=StereoDepthNoise())
        return CameraSpec(1920, 1080, math.radians(90.0), 15.0, noise=None)


def intrinsics(calibration: CameraCalibration) -> np.ndarray:
    """K (3, 3) of a recorded calibration (its row-major K field); refused when it has no focal lengths."""
    k = np.asarray(calibration.K, dtype=float).reshape(3, 3)
    if not (k[0, 0] > 0 and k[1, 1] > 0):
        raise PpacapError(
            f"camera calibration {calibration.frame_id!r} at {calibration.timestamp.to_ns()} ns has no focal lengths (K is {calibration.K})"
        )
    return k
