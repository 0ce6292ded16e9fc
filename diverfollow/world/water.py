"""Underwater image formation: a clear-water MuJoCo render plus its depth buffer in, a camera image out.

MuJoCo's fog is one colour and linear in distance. This module instead applies the revised
underwater image formation model of Akkaynak & Treibitz ("A Revised Underwater Image
Formation Model", CVPR 2018) per colour channel c:

    I_c = J_c · exp(−β_c^D · d) + B_c^∞ · (1 − exp(−β_c^B · d))

with J the clear-water colour of the surface a pixel sees, d the range along that pixel's
ray in metres (not the z-depth), β^D and β^B the attenuation coefficients of the direct
signal and of the backscatter (1/m), and B^∞ the veiling light, the colour of water seen to
infinity. MuJoCo shades without a display gamma (no sRGB encoding), so its pixel values are taken as
proportional to radiance and the model is applied to them directly.

The water's optics (the Jerlov presets ``JERLOV_WATER_TYPES``, turbidity, the visibility
range) live in :mod:`diverfollow.world.optics`, which needs no OpenCV, and are re-exported
here; ``UnderwaterImageModel`` renders them, with turbidity, low light and camera degradations (marine snow, blur,
vignetting, sensor noise, JPEG).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, cast

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from diverfollow.camera import CameraIntrinsics, normalise_pixels
from diverfollow.world.optics import (
    JERLOV_WATER_TYPES,
    RGB,
    VISIBILITY_CONTRAST_THRESHOLD,
    WaterOptics,
    _check_number,
    jerlov_water_type,
    turbid_optics,
    visibility_range_m,
)

__all__ = [
    "JERLOV_WATER_TYPES",
    "RGB",
    "ImageDegradation",
    "UnderwaterImageModel",
    "WaterOptics",
    "image_model_for",
    "jerlov_water_type",
    "turbid_optics",
    "visibility_range_m",
]

if TYPE_CHECKING:
    from diverfollow.config import WaterConfig

# Marine snow: particles of 1–5 mm, uniformly distributed in the water 0.15–2 m from the
# camera, lit by the ambient light and rendered through the same formation model; each is a
# Gaussian spot whose σ is the particle's apparent radius, kept within 0.4–1.5 px.
_SNOW_RANGE_M = (0.15, 2.0)
_SNOW_DIAMETER_M = (1e-3, 5e-3)
_SNOW_REFLECTANCE = (0.5, 1.0)
_SNOW_SIGMA_PX = (0.4, 1.5)
_SNOW_HALF_WINDOW_PX = 3

# Range lookup tables: entries 0 … N − 2 sample ranges 0 … d_max uniformly and entry N − 1
# is "no geometry". N stays below cv2.remap's 32767-pixel limit on the source width.
_RANGE_LUT_SIZE = 32_000
# d_max is where the slowest exponential has fallen to half a grey level: exp(−β·d) = 1/510.
_SATURATED_OPTICAL_DEPTH = math.log(2 * 255)

# The sensor-noise texture is a fixed table, like the LUTs; each frame reads it at an offset
# and sign drawn from the caller's generator, so every per-frame draw comes from `rng`.
_NOISE_TEXTURE_SEED = 20180618
_NOISE_TEXTURE_FRAMES = 2


@dataclass(frozen=True)
class ImageDegradation:
    """Camera and medium effects applied after the formation model, in this order.

    Attributes:
        noise_std: additive Gaussian sensor noise, standard deviation as a fraction of full
            scale, in [0, 0.2] (0.01 ≈ 2.6 grey levels).
        blur_sigma_px: Gaussian blur of the whole image (forward scattering, defocus), σ in
            pixels, in [0, 5].
        marine_snow_density: bright backscattering particles per 1000 pixels per frame, in
            [0, 5]; particles behind the scene surface are hidden.
        vignetting: share of the natural cos⁴ fall-off of a lens applied, in [0, 1]; at 1 the
            corners of an 80°-wide image keep about a quarter of the centre's brightness.
        jpeg_quality: JPEG round trip at this quality (as a video link would compress), an
            integer in [10, 100], or None for none. Costs several milliseconds per frame.
    """

    noise_std: float = 0.01
    blur_sigma_px: float = 0.0
    marine_snow_density: float = 0.0
    vignetting: float = 0.0
    jpeg_quality: int | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "noise_std", _check_number("water.noise_std", self.noise_std, 0.0, 0.2))
        object.__setattr__(self, "blur_sigma_px", _check_number("water.blur_sigma_px", self.blur_sigma_px, 0.0, 5.0))
        object.__setattr__(
            self,
            "marine_snow_density",
            _check_number("water.marine_snow", self.marine_snow_density, 0.0, 5.0),
        )
        object.__setattr__(self, "vignetting", _check_number("water.vignetting", self.vignetting, 0.0, 1.0))
        quality = self.jpeg_quality
        if quality is not None and not (
            isinstance(quality, (int, np.integer)) and not isinstance(quality, bool) and 10 <= quality <= 100
        ):
            raise ValueError(f"water.jpeg_quality must be None or an integer in [10, 100], got {quality!r}")


@functools.lru_cache(maxsize=4)
def _ray_tables(width: int, height: int, fovy_deg: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Per-pixel tables of a camera, shape (H, W) each, read-only and cached per image size and field of view.

    The first is the range per metre of z-depth, sqrt(1 + x_n² + y_n²), with (x_n, y_n) the
    normalised image coordinates of the pixel; the second its power −4, the natural cos⁴
    fall-off of a lens.
    """
    intrinsics = CameraIntrinsics(width, height, fovy_deg)
    columns, rows = np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64)
    u, v = np.meshgrid(columns, rows)
    normalised = normalise_pixels(np.stack([u, v], axis=-1), intrinsics)
    ray_length_per_z = np.sqrt(1.0 + normalised[..., 0] ** 2 + normalised[..., 1] ** 2)
    cos4 = ray_length_per_z**-4.0
    ray_length_per_z.flags.writeable = False
    cos4.flags.writeable = False
    return ray_length_per_z, cos4


@functools.lru_cache(maxsize=2)
def _unit_noise_texture(size: int) -> NDArray[np.float64]:
    """``size`` standard normal draws from the fixed texture seed, read-only, cached per size.

    The draws do not depend on the noise level, so models of any ``noise_std`` share them
    (1.8 million draws, 15 MB, for a 640×480 camera).
    """
    texture = np.random.default_rng(_NOISE_TEXTURE_SEED).standard_normal(size)
    texture.flags.writeable = False
    return texture


def _noise_textures(size: int, noise_std: float) -> tuple[NDArray[np.uint8], NDArray[np.uint8]]:
    """The sensor-noise texture at ``noise_std`` (fraction of full scale) split by sign, in grey levels.

    Grey levels rint(255 · noise_std · z) of the cached unit texture z; the first array holds
    the positive levels (0 elsewhere), the second the magnitudes of the negative ones, each
    clipped to 255, so ``image + up − down`` with saturation adds the noise.
    """
    levels = np.multiply(_unit_noise_texture(size), 255.0 * noise_std)
    np.rint(levels, out=levels)
    np.clip(levels, -255.0, 255.0, out=levels)
    signed = levels.astype(np.int16)
    up = np.maximum(signed, 0).astype(np.uint8)
    np.negative(signed, out=signed)
    down = np.maximum(signed, 0).astype(np.uint8)
    return up, down


class UnderwaterImageModel:
    """Turns a clear-water render and its z-depth buffer into an underwater camera image.

    Per frame, in this order:

    1. range along each pixel's ray, d = z · sqrt(1 + x_n² + y_n²), with (x_n, y_n) the
       normalised image coordinates of the pixel; z = +inf or NaN means no geometry;
    2. formation model (Akkaynak & Treibitz 2018) with the light level L:
       I_c = L · [J_c · exp(−β_c^D d) + B_c^∞ · (1 − exp(−β_c^B d))]; no geometry gives L·B^∞;
    3. marine snow, 4. blur, 5. vignetting, 6. sensor noise, 7. JPEG (see ``ImageDegradation``).

    Both exponentials come from lookup tables over range computed here once (32 000 bins up
    to the range where the slowest exponential falls to half a grey level), read per pixel
    with ``cv2.remap`` as a vectorised table lookup; the table error stays well under one
    grey level. Images are uint8 RGB in MuJoCo's linear display units.

    Args:
        optics: the water, e.g. ``JERLOV_WATER_TYPES["IB"]``.
        intrinsics: the camera whose frames ``apply`` receives; fixes the image size.
        turbidity: suspended sediment in [0, 1]; see ``turbid_optics`` for the mapping.
        light_level: ambient light in (0, 1], 1 for daylight near the surface; it scales the
            direct signal and the veiling light alike (and so the marine snow), so low light
            darkens the image while the sensor noise, in full-scale units, stays the same.
        degradation: camera and medium effects applied after the formation model.

    One instance serves one camera stream: ``apply`` reuses internal buffers, so share an
    instance between threads only with a lock.
    """

    def __init__(
        self,
        optics: WaterOptics,
        intrinsics: CameraIntrinsics,
        turbidity: float = 0.0,
        light_level: float = 1.0,
        degradation: ImageDegradation = ImageDegradation(),
    ) -> None:
        if not isinstance(optics, WaterOptics):
            raise TypeError(f"optics must be a WaterOptics, got {type(optics).__name__}")
        if not isinstance(intrinsics, CameraIntrinsics):
            raise TypeError(f"intrinsics must be a CameraIntrinsics, got {type(intrinsics).__name__}")
        if not isinstance(degradation, ImageDegradation):
            raise TypeError(f"degradation must be an ImageDegradation, got {type(degradation).__name__}")
        self._optics = optics
        self._intrinsics = intrinsics
        self._turbidity = _check_number("water.turbidity", turbidity, 0.0, 1.0)
        self._light_level = _check_number("water.light_level", light_level, 0.0, 1.0, low_open=True)
        self._degradation = degradation
        self._effective = turbid_optics(optics, self._turbidity)

        height, width = intrinsics.height, intrinsics.width
        self._frame_shape = (height, width, 3)
        beta_direct = np.array(self._effective.beta_direct)
        beta_backscatter = np.array(self._effective.beta_backscatter)
        veiling = self._light_level * np.array(self._effective.veiling_light)

        slowest = min(beta_direct.min(), beta_backscatter.min())
        self._bin_m = _SATURATED_OPTICAL_DEPTH / slowest / (_RANGE_LUT_SIZE - 2)
        self._no_geometry_index = float(_RANGE_LUT_SIZE - 1)
        ray_length_per_z, cos4 = _ray_tables(intrinsics.width, intrinsics.height, intrinsics.fovy_deg)
        self._index_per_z = (ray_length_per_z / self._bin_m).astype(np.float32)

        ranges = np.arange(_RANGE_LUT_SIZE - 1)[:, None] * self._bin_m
        direct = self._light_level * np.exp(-beta_direct * ranges)
        backscatter = veiling * (1.0 - np.exp(-beta_backscatter * ranges))
        direct = np.vstack([direct, np.zeros(3)])
        backscatter = np.vstack([backscatter, veiling])
        self._direct_lut = np.rint(255.0 * direct).astype(np.uint8).reshape(1, -1, 3)
        self._backscatter_lut = np.rint(255.0 * backscatter).astype(np.uint8).reshape(1, -1, 3)
        self._lut_row = np.zeros((height, width), np.float32)

        self._range_index = np.empty((height, width), np.float32)
        self._direct = np.empty(self._frame_shape, np.uint8)
        self._backscatter = np.empty(self._frame_shape, np.uint8)

        self._vignette: NDArray[np.uint8] | None = None
        if degradation.vignetting > 0.0:
            gain = 1.0 - degradation.vignetting * (1.0 - cos4)
            self._vignette = np.repeat(np.rint(255.0 * gain).astype(np.uint8)[:, :, None], 3, axis=2)

        self._noise_up: NDArray[np.uint8] | None = None
        self._noise_down: NDArray[np.uint8] | None = None
        if degradation.noise_std > 0.0:
            self._noise_up, self._noise_down = _noise_textures(
                _NOISE_TEXTURE_FRAMES * height * width * 3, degradation.noise_std
            )

    @property
    def optics(self) -> WaterOptics:
        """The water as given, before turbidity."""
        return self._optics

    @property
    def effective_optics(self) -> WaterOptics:
        """The water with turbidity applied: the coefficients the images are made with."""
        return self._effective

    @property
    def intrinsics(self) -> CameraIntrinsics:
        return self._intrinsics

    @property
    def turbidity(self) -> float:
        return self._turbidity

    @property
    def light_level(self) -> float:
        return self._light_level

    @property
    def degradation(self) -> ImageDegradation:
        return self._degradation

    def transmission(self, distance_m: float | ArrayLike) -> NDArray[np.float64]:
        """Direct-signal transmission exp(−β^D · d) per (R, G, B) channel at range ``d`` (m).

        A scalar gives shape (3,), an array of shape S gives S + (3,). Ranges must be ≥ 0;
        +inf gives 0. Turbidity is included, the light level is not.
        """
        d = np.asarray(distance_m, dtype=np.float64)
        if np.isnan(d).any() or (d < 0.0).any():
            raise ValueError(f"distance_m must be >= 0 metres (inf allowed), got {distance_m!r}")
        return np.exp(-np.multiply.outer(d, np.array(self._effective.beta_direct)))

    def visibility_range_m(self, contrast_threshold: float = VISIBILITY_CONTRAST_THRESHOLD) -> float:
        """Range (m) beyond which a dark diver's contrast against this water falls below the threshold.

        :func:`diverfollow.world.optics.visibility_range_m` of the optics with turbidity
        (Duntley's law for a black target, the best channel deciding); 0.02 is the classic
        threshold of human vision. Sensor noise and light level are not part of it.
        """
        return visibility_range_m(self._effective, contrast_threshold)

    def apply(
        self, rgb: NDArray[np.uint8], depth_z: NDArray[np.floating], rng: np.random.Generator
    ) -> NDArray[np.uint8]:
        """Underwater image of a clear-water frame.

        Args:
            rgb: (H, W, 3) uint8 clear-water render, RGB order.
            depth_z: (H, W) camera z-depth in metres (float32; other float types are
                converted); +inf or NaN where no geometry was hit.
            rng: source of every random draw (noise, marine snow): same state, same image.

        Returns:
            A new (H, W, 3) uint8 RGB image.
        """
        rgb, depth_z = self._checked_frame(rgb, depth_z, rng)
        # OpenCV's stubs type every result as MatLike; the dtypes here are those of the inputs
        # (float32 range index, uint8 image), which the casts state.
        index = cast(NDArray[np.float32], cv2.multiply(depth_z, self._index_per_z, dst=self._range_index))
        cv2.patchNaNs(index, self._no_geometry_index)
        if index.min() < 0.0:
            raise ValueError("depth_z must be >= 0 metres (inf or NaN where no geometry), got negative values")
        cv2.min(index, self._no_geometry_index, dst=index)
        remap_args = (index, self._lut_row, cv2.INTER_NEAREST)
        cv2.remap(self._direct_lut, *remap_args, dst=self._direct, borderMode=cv2.BORDER_REPLICATE)
        cv2.remap(self._backscatter_lut, *remap_args, dst=self._backscatter, borderMode=cv2.BORDER_REPLICATE)
        image = cast(NDArray[np.uint8], cv2.multiply(rgb, self._direct, scale=1.0 / 255.0))
        cv2.add(image, self._backscatter, dst=image)

        degradation = self._degradation
        if degradation.marine_snow_density > 0.0:
            self._add_marine_snow(image, index, rng)
        if degradation.blur_sigma_px > 0.0:
            image = cast(NDArray[np.uint8], cv2.GaussianBlur(image, (0, 0), degradation.blur_sigma_px))
        if self._vignette is not None:
            cv2.multiply(image, self._vignette, dst=image, scale=1.0 / 255.0)
        if self._noise_up is not None and self._noise_down is not None:
            self._add_sensor_noise(image, self._noise_up, self._noise_down, rng)
        if degradation.jpeg_quality is not None:
            image = self._jpeg_round_trip(image, degradation.jpeg_quality)
        return image

    def _checked_frame(
        self, rgb: object, depth_z: object, rng: object
    ) -> tuple[NDArray[np.uint8], NDArray[np.float32]]:
        """The frame as C-contiguous uint8 / float32 arrays, or ValueError saying what is wrong."""
        if not isinstance(rng, np.random.Generator):
            raise TypeError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
        if not isinstance(rgb, np.ndarray) or not isinstance(depth_z, np.ndarray):
            raise ValueError(
                f"rgb and depth_z must be numpy arrays, got {type(rgb).__name__} and {type(depth_z).__name__}"
            )
        if rgb.shape != self._frame_shape or depth_z.shape != self._frame_shape[:2]:
            raise ValueError(
                f"rgb must have shape {self._frame_shape} and depth_z {self._frame_shape[:2]} to match the camera "
                f"intrinsics, got {rgb.shape} and {depth_z.shape}"
            )
        if rgb.dtype != np.uint8:
            raise ValueError(f"rgb must be uint8, got {rgb.dtype}")
        if not np.issubdtype(depth_z.dtype, np.floating):
            raise ValueError(f"depth_z must be a float array of metres, got {depth_z.dtype}")
        return np.ascontiguousarray(rgb), np.ascontiguousarray(depth_z, dtype=np.float32)

    def _add_marine_snow(
        self, image: NDArray[np.uint8], range_index: NDArray[np.float32], rng: np.random.Generator
    ) -> None:
        """Draw marine snow into ``image`` in place: particles in front of the scene only."""
        height, width, _ = image.shape
        count = int(rng.poisson(self._degradation.marine_snow_density * height * width / 1000.0))
        x = rng.uniform(-0.5, width - 0.5, count)
        y = rng.uniform(-0.5, height - 0.5, count)
        near, far = _SNOW_RANGE_M
        distance = np.cbrt(rng.uniform(near**3, far**3, count))  # uniform in volume
        diameter = rng.uniform(*_SNOW_DIAMETER_M, count)
        reflectance = rng.uniform(*_SNOW_REFLECTANCE, count)

        col = np.clip(np.rint(x).astype(np.intp), 0, width - 1)
        row = np.clip(np.rint(y).astype(np.intp), 0, height - 1)
        scene_index = range_index[row, col]
        visible = (scene_index == self._no_geometry_index) | (scene_index * self._bin_m > distance)
        x, y, col, row = x[visible], y[visible], col[visible], row[visible]
        distance, diameter, reflectance = distance[visible], diameter[visible], reflectance[visible]

        d = distance[:, None]
        beta_direct = np.array(self._effective.beta_direct)
        beta_backscatter = np.array(self._effective.beta_backscatter)
        veiling = np.array(self._effective.veiling_light)
        colour = 255.0 * self._light_level * (
            reflectance[:, None] * np.exp(-beta_direct * d) + veiling * (1.0 - np.exp(-beta_backscatter * d))
        )
        sigma = np.clip(0.5 * self._intrinsics.fx * diameter / distance, *_SNOW_SIGMA_PX)

        offsets = np.arange(-_SNOW_HALF_WINDOW_PX, _SNOW_HALF_WINDOW_PX + 1)
        cols = col[:, None] + offsets  # (n, k): the window around each particle
        rows = row[:, None] + offsets
        two_var = 2.0 * sigma[:, None] ** 2
        weight_y = np.exp(-((rows - y[:, None]) ** 2) / two_var)
        weight_x = np.exp(-((cols - x[:, None]) ** 2) / two_var)
        alpha = weight_y[:, :, None] * weight_x[:, None, :]  # (n, k, k), separable Gaussian
        inside = ((rows >= 0) & (rows < height))[:, :, None] & ((cols >= 0) & (cols < width))[:, None, :]
        # Only pixels that change by at least half a grey level are blended.
        who, i, j = np.nonzero(inside & (alpha > 0.5 / 255.0))
        a = alpha[who, i, j][:, None]
        channel_index = (rows[who, i] * width + cols[who, j])[:, None] * 3 + np.arange(3)
        flat = image.reshape(-1)
        flat[channel_index] = np.rint(flat[channel_index] * (1.0 - a) + colour[who] * a)

    @staticmethod
    def _add_sensor_noise(
        image: NDArray[np.uint8], noise_up: NDArray[np.uint8], noise_down: NDArray[np.uint8], rng: np.random.Generator
    ) -> None:
        """Add Gaussian noise to ``image`` in place from the texture, at a random offset and sign."""
        n = image.size
        offset = int(rng.integers(0, noise_up.size - n + 1))
        if rng.random() < 0.5:
            noise_up, noise_down = noise_down, noise_up
        cv2.add(image, noise_up[offset : offset + n].reshape(image.shape), dst=image)
        cv2.subtract(image, noise_down[offset : offset + n].reshape(image.shape), dst=image)

    @staticmethod
    def _jpeg_round_trip(image: NDArray[np.uint8], quality: int) -> NDArray[np.uint8]:
        """``image`` compressed to JPEG at ``quality`` and decoded again (RGB in, RGB out)."""
        bgr = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
        ok, encoded = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
        if not ok:
            raise RuntimeError("OpenCV failed to encode the frame as JPEG")
        decoded = cv2.imdecode(encoded, cv2.IMREAD_COLOR)
        if decoded is None:
            raise RuntimeError("OpenCV failed to decode the frame it had just encoded as JPEG")
        return cast(NDArray[np.uint8], cv2.cvtColor(decoded, cv2.COLOR_BGR2RGB))

    def __repr__(self) -> str:
        return (
            f"UnderwaterImageModel(optics={self._optics.name!r}, turbidity={self._turbidity:g}, "
            f"light_level={self._light_level:g}, {self._intrinsics!r}, {self._degradation!r})"
        )


def image_model_for(water: WaterConfig, intrinsics: CameraIntrinsics) -> UnderwaterImageModel:
    """The underwater image model of the scenario keys ``water.*`` for camera ``intrinsics``.

    The one construction of the env's onboard images and the detector dataset's. Cheap to
    call per frame: the tables that depend on the camera only (ray lengths, the unit
    noise texture) are cached, so a new set of water parameters costs only the range
    lookup tables and the noise texture's scaling (a few milliseconds at 640×480).
    """
    return UnderwaterImageModel(
        jerlov_water_type(water.jerlov_type),
        intrinsics,
        turbidity=water.turbidity,
        light_level=water.light_level,
        degradation=ImageDegradation(
            noise_std=water.noise_std,
            blur_sigma_px=water.blur_sigma_px,
            marine_snow_density=water.marine_snow,
            vignetting=water.vignetting,
        ),
    )
