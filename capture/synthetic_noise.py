"""A time-of-flight sensor's imperfections, applied to clean synthetic renders.

The model follows what an Azure Kinect's depth images show (NFOV unbinned):

* random depth noise along each ray, σ ≈ 1.5 mm at 1 m growing with z² and with the
  angle of incidence (less light comes back from a slanted surface);
* mixed ("flying") pixels at depth discontinuities, whose depth lies between the
  foreground and the background they straddle, and missing pixels (0) along edges;
* missing pixels where the surface is seen at a grazing angle (probabilistic, rising
  from 0 to 1 between two angles), a sprinkle of random dropouts, and nothing outside
  the operating range (NFOV: 0.5–3.86 m);
* depth quantised to whole millimetres (uint16, 0 = no measurement);
* mild Gaussian noise on the colour image.

An active-stereo camera (RealSense D400) is the same model with its own terms switched
on (:meth:`SensorNoise.d435`, reasons in ``docs/sensors.md``): σ = z² σ_d / (f B) from a
sub-pixel disparity error σ_d, spatially correlated over the matching window
(``correlation_px``), depth quantised in disparity steps (``disparity_step_px``), and the
occlusion band left of every foreground edge that the second imager, ``baseline_m`` to the
right, cannot see. With those terms at 0 (the default) nothing else changes and no extra
random number is drawn: ToF renders stay bit-identical.

Every random draw comes from the generator the caller passes in, in a fixed order, so
the same seed gives bit-identical frames.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage, special


@dataclass(frozen=True)
class SensorNoise:
    """Parameters of the depth and colour noise; the defaults look like an Azure Kinect.

    Attributes:
        sigma_at_1m_mm: standard deviation of the depth noise along the ray at 1 m (mm),
            for a surface facing the camera.
        sigma_distance_exponent: σ grows as ``z ** exponent`` (z in metres).
        incidence_noise: σ is divided by ``cos(angle) ** incidence_noise`` (angle between
            ray and surface normal, cosine floored at 0.1): slanted surfaces return less light.
        grazing_start_deg, grazing_end_deg: the probability that a pixel is missing rises
            linearly from 0 at the first incidence angle to 1 at the second.
        edge_jump_m: a depth step between neighbouring pixels larger than this (m) is a
            discontinuity.
        edge_dropout: probability that a pixel on a discontinuity reads 0.
        flying_pixel: probability that a pixel on a discontinuity between two surfaces
            reads a depth between them (a mixed pixel).
        random_dropout: probability that any pixel reads 0.
        min_range_m, max_range_m: the operating range; measurements outside read 0.
        color_sigma: standard deviation of the colour image noise (8-bit levels).
    """

    sigma_at_1m_mm: float = 1.5
    sigma_distance_exponent: float = 2.0
    incidence_noise: float = 0.5
    grazing_start_deg: float = 70.0
    grazing_end_deg: float = 86.0
    edge_jump_m: float = 0.05
    edge_dropout: float = 0.35
    flying_pixel: float = 0.35
    random_dropout: float = 0.002
    min_range_m: float = 0.5
    max_range_m: float = 3.86
    color_sigma: float = 2.0
    baseline_m: float = 0.0
    """Stereo baseline to the second imager, +x (m); 0: no occlusion band (ToF)."""
    focal_px: float = 0.0
    """The depth camera's focal length (px) for the disparity terms."""
    disparity_step_px: float = 0.0
    """Depth quantised to this disparity step (px; D400: 1/32 sub-pixel); 0: off."""
    correlation_px: float = 0.0
    """σ (px) of the Gaussian blur that correlates the depth noise over the stereo
    matching window; 0: independent per pixel."""

    @staticmethod
    def d435(focal_px: float) -> SensorNoise:
        """An Intel RealSense D435 at 848×480 (active IR stereo, 50 mm baseline): σ_d = 0.08 px,
        so σ = z² · 0.08 / (f · 0.05 m) (≈ 3.8 mm at 1 m for f = 426 px), little dependence on
        the incidence angle, fewer mixed pixels than ToF, 0.28–10 m."""
        sigma_at_1m_mm = 1000.0 * 0.08 / (focal_px * 0.050)
        return SensorNoise(sigma_at_1m_mm=sigma_at_1m_mm, sigma_distance_exponent=2.0, incidence_noise=0.25,
                           grazing_start_deg=75.0, grazing_end_deg=88.0, edge_dropout=0.2, flying_pixel=0.1,
                           random_dropout=0.004, min_range_m=0.28, max_range_m=10.0, color_sigma=2.0,
                           baseline_m=0.050, focal_px=focal_px, disparity_step_px=1 / 32, correlation_px=1.5)

    @staticmethod
    def femto_bolt() -> SensorNoise:
        """An Orbbec Femto Bolt, NFOV unbinned: the Azure Kinect's ToF noise (the same depth
        module and specification) with its longer range, 0.25–5.46 m."""
        return SensorNoise(min_range_m=0.25, max_range_m=5.46)

    @staticmethod
    def none() -> SensorNoise:
        """A clean render: no noise, no dropouts, no flying pixels.

        The operating range stays (it is the sensor's, not noise), and depth is still
        quantised to whole millimetres because frames carry uint16 mm.
        """
        return SensorNoise(sigma_at_1m_mm=0.0, incidence_noise=0.0, grazing_start_deg=90.0,
                           grazing_end_deg=90.0, edge_dropout=0.0, flying_pixel=0.0,
                           random_dropout=0.0, color_sigma=0.0)


def noisy_depth_mm(z_m: np.ndarray, cos_incidence: np.ndarray, ray_length: np.ndarray,
                   noise: SensorNoise, rng: np.random.Generator) -> np.ndarray:
    """Clean z-depth → what the sensor reports, as uint16 millimetres.

    Args:
        z_m: ``(h, w)`` clean depth along the optical axis in metres, ``inf`` where the
            ray hits nothing.
        cos_incidence: ``(h, w)`` |cos| of the angle between ray and surface normal.
        ray_length: ``(h, w)`` length of the ray direction ``(x/z, y/z, 1)``, i.e.
            distance along the ray per metre of z.
        noise: the noise parameters.
        rng: the random generator of this frame.

    Returns:
        ``(h, w)`` uint16 depth in mm, 0 where there is no measurement.
    """
    hit = np.isfinite(z_m)
    discontinuity, near, far = _discontinuities(np.where(hit, z_m, np.inf), noise.edge_jump_m)
    pixels = np.flatnonzero(hit)
    z, cos = z_m.ravel()[pixels], cos_incidence.ravel()[pixels]
    edge, near, far = discontinuity.ravel()[pixels], near.ravel()[pixels], far.ravel()[pixels]
    # One draw of each kind per hit pixel, in a fixed order: same scene and seed, same frame.
    count = len(pixels)
    edge_draw, mix = rng.random(count), rng.uniform(0.15, 0.85, count)
    gaussian, grazing_draw, dropout_draw = rng.standard_normal(count), rng.random(count), rng.random(count)

    flying = edge & np.isfinite(far) & (edge_draw >= noise.edge_dropout) & (
        edge_draw < noise.edge_dropout + noise.flying_pixel)
    z[flying] = near[flying] + mix[flying] * (far[flying] - near[flying])
    if noise.correlation_px > 0:
        gaussian = _correlated_normal(z_m.shape, noise.correlation_px, rng).ravel()[pixels]
    z += _sigma_m(z, cos, noise) * gaussian / ray_length.ravel()[pixels]
    if noise.disparity_step_px > 0 and noise.focal_px > 0 and noise.baseline_m > 0:
        z = _disparity_quantised(z, noise)

    missing = edge & (edge_draw < noise.edge_dropout)
    if noise.baseline_m > 0 and noise.focal_px > 0:
        missing |= _stereo_occluded(z_m, noise).ravel()[pixels]
    missing |= grazing_draw < _grazing_dropout_probability(cos, noise)
    missing |= dropout_draw < noise.random_dropout
    missing |= (z < noise.min_range_m) | (z > noise.max_range_m)
    depth_mm = np.zeros(z_m.size, np.uint16)
    depth_mm[pixels[~missing]] = np.rint(z[~missing] * 1000.0)  # within range, so within uint16
    return depth_mm.reshape(z_m.shape)


def _correlated_normal(shape: tuple[int, int], sigma_px: float, rng: np.random.Generator) -> np.ndarray:
    """``shape`` standard normal noise correlated over ``sigma_px`` pixels (unit variance kept:
    the blurred field is divided by the blur kernel's L2 norm)."""
    field = ndimage.gaussian_filter(rng.standard_normal(shape), sigma_px, mode="nearest")
    radius = int(4 * sigma_px + 0.5)
    kernel = np.exp(-0.5 * (np.arange(-radius, radius + 1) / sigma_px) ** 2)
    kernel /= kernel.sum()
    return field / np.sum(kernel**2)  # 2-D kernel norm = (1-D norm)², so this is the 2-D std


def _disparity_quantised(z: np.ndarray, noise: SensorNoise) -> np.ndarray:
    """Depth ``z`` (m) rounded to the nearest whole disparity step: z = f B / d."""
    fb = noise.focal_px * noise.baseline_m
    steps = np.maximum(np.rint(fb / np.maximum(z, 1e-6) / noise.disparity_step_px), 1.0)
    return fb / (steps * noise.disparity_step_px)


def _stereo_occluded(z_m: np.ndarray, noise: SensorNoise) -> np.ndarray:
    """Pixels the second imager (``baseline_m`` along +x) cannot see: ``(h, w)`` bool.

    A point at column u and depth z lands at ``u − f B / z`` in the second image; when a pixel
    further right lands at or left of it, that nearer surface hides it. This is the band of
    missing depth left of every foreground edge of a D400 (width f B (1/z_near − 1/z_far) px).
    """
    u = np.arange(z_m.shape[1], dtype=np.float64)[None, :]
    with np.errstate(divide="ignore"):
        x_right = u - noise.focal_px * noise.baseline_m / np.where(np.isfinite(z_m), z_m, np.inf)
    after = np.minimum.accumulate(x_right[:, ::-1], axis=1)[:, ::-1]  # min over columns ≥ u
    right_of = np.concatenate([after[:, 1:], np.full((z_m.shape[0], 1), np.inf)], axis=1)
    return np.isfinite(z_m) & (right_of < x_right - 0.25)


def _discontinuities(z: np.ndarray, jump_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixels on a depth discontinuity in their 3×3 neighbourhood.

    ``z``: ``(h, w)`` depth (m), ``inf`` where there is no return. Returns the mask (a hit
    pixel whose neighbourhood spans more than ``jump_m`` or touches a pixel without a
    return) and the nearest and farthest depths of the neighbourhood (``far`` is ``inf``
    where it touches a pixel without a return: no surface there to mix with).
    """
    near = ndimage.minimum_filter(z, size=3, mode="nearest")
    far = ndimage.maximum_filter(z, size=3, mode="nearest")
    with np.errstate(invalid="ignore"):  # inf − inf inside regions without any return
        discontinuity = np.isfinite(z) & ((far - near) > jump_m)
    return discontinuity, near, far


def _sigma_m(z: np.ndarray, cos_incidence: np.ndarray, noise: SensorNoise) -> np.ndarray:
    """Standard deviation of the noise along the ray, in metres, per pixel."""
    cos = np.maximum(cos_incidence, 0.1)
    return noise.sigma_at_1m_mm * 1e-3 * z**noise.sigma_distance_exponent / cos**noise.incidence_noise


def _grazing_dropout_probability(cos_incidence: np.ndarray, noise: SensorNoise) -> np.ndarray:
    """Probability of a missing pixel from the incidence angle (0 below the start angle)."""
    angle = np.degrees(np.arccos(np.clip(cos_incidence, 0.0, 1.0)))
    span = max(noise.grazing_end_deg - noise.grazing_start_deg, 1e-6)
    return np.clip((angle - noise.grazing_start_deg) / span, 0.0, 1.0)


def noisy_color(levels: np.ndarray, noise: SensorNoise, rng: np.random.Generator) -> np.ndarray:
    """Shaded ``(H, W, 3)`` int16 colour levels (0..255) → uint8 RGB with Gaussian image noise.

    The noise of each channel value is one random byte looked up in a table of the
    Gaussian's 256 equally likely quantiles (σ = ``noise.color_sigma``, rounded to whole
    levels): the distribution of Gaussian noise on an 8-bit image at a tenth of the cost
    of drawing normal floats for a 720p frame.
    """
    if noise.color_sigma > 0:
        table = _gaussian_levels(noise.color_sigma)
        draws = np.frombuffer(rng.bytes(levels.size), np.uint8).reshape(levels.shape)
        levels = levels + table[draws]
    return np.clip(levels, 0, 255).astype(np.uint8)


def _gaussian_levels(sigma: float) -> np.ndarray:
    """``(256,)`` int16: the Gaussian's quantiles at (k + ½)/256, times σ, in whole levels."""
    quantiles = special.ndtri((np.arange(256) + 0.5) / 256.0)
    return np.rint(sigma * quantiles).astype(np.int16)
