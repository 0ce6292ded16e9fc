"""Optical properties of water: the Jerlov water types, turbidity and the visibility range.

The coefficients of the revised underwater image formation model (Akkaynak & Treibitz,
CVPR 2018) per colour channel, and what follows from them without rendering: how far a
diver can be seen (:func:`visibility_range_m`). Light on purpose (numpy only, no OpenCV),
so that the world and the oracle env use the same physics as the image model
(:mod:`diverfollow.world.water`) without loading it.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from diverfollow.config import WaterConfig

RGB = tuple[float, float, float]

#: The apparent contrast below which a target counts as not seen: the classic threshold of human vision.
VISIBILITY_CONTRAST_THRESHOLD = 0.02

# Direct-signal attenuation β^D per (R, G, B) channel in 1/m: the downward irradiance
# attenuation coefficient Kd of each Jerlov water type at 600, 525 and 475 nm, typical
# centre wavelengths of a camera's red, green and blue channels. Source: N. G. Jerlov,
# "Marine Optics", 2nd ed., Elsevier Oceanography Series 14, 1976, Table XXVII (p. 135).
# How such spectra become camera-RGB coefficients, and how much that depends on the camera,
# is worked out by Akkaynak et al., "What is the space of attenuation coefficients in
# underwater computer vision?", CVPR 2017; sampling three wavelengths is the simple route.
# Approximations, stated plainly: (1) Kd stands in for the beam attenuation coefficient
# c = a + b that truly governs the direct signal; c is larger than Kd, much larger in
# turbid water where scattering dominates, so these presets give clearer images than real
# water of the same type (raise `turbidity` for murkier ones). (2) A camera channel is a
# band, not one wavelength; the effective broadband coefficient also depends on range and
# reflectance (Akkaynak & Treibitz 2018), which a per-channel constant ignores.
# The data say that red attenuates fastest in the oceanic types and in coastal 1C and 3C;
# from 5C on, dissolved organic matter makes blue the fastest, and in 7C and 9C red
# attenuates no faster than green (the yellow-green window of turbid coastal water).
_JERLOV_KD_R600_G525_B475: dict[str, RGB] = {
    "I": (0.235, 0.043, 0.018),
    "IA": (0.240, 0.048, 0.025),
    "IB": (0.245, 0.054, 0.033),
    "II": (0.260, 0.076, 0.062),
    "III": (0.295, 0.116, 0.116),
    "1C": (0.30, 0.13, 0.17),
    "3C": (0.33, 0.20, 0.29),
    "5C": (0.40, 0.31, 0.43),
    "7C": (0.48, 0.49, 0.71),
    "9C": (0.60, 0.78, 1.23),
}

# β^B / β^D per (R, G, B) channel. No published per-type table of β^B exists; Akkaynak &
# Treibitz (2018) show that β^B is the beam attenuation weighted by the veiling
# light's spectrum over the channel's band, and the veiling light is concentrated where the
# water attenuates least, which puts β^B below β^D, most in the broad, steep red band.
# These ratios are illustrative, not measured.
_BACKSCATTER_TO_DIRECT: RGB = (0.80, 0.90, 0.95)

# Veiling light B^∞ per (R, G, B) channel, display units in [0, 1]. Chosen by eye to match
# the hue of underwater photographs of each class (deep blue open ocean, through blue-green
# and green coastal water, to the yellow-green of turbid coastal water); not measurements.
_VEILING_LIGHT: dict[str, RGB] = {
    "I": (0.03, 0.26, 0.52),
    "IA": (0.03, 0.28, 0.52),
    "IB": (0.04, 0.30, 0.52),
    "II": (0.05, 0.34, 0.50),
    "III": (0.07, 0.38, 0.46),
    "1C": (0.09, 0.40, 0.40),
    "3C": (0.12, 0.41, 0.34),
    "5C": (0.16, 0.40, 0.27),
    "7C": (0.22, 0.38, 0.19),
    "9C": (0.28, 0.34, 0.13),
}

# Turbidity t ∈ [0, 1] (suspended sediment on top of the water type): both β's scale by
# (1 + 4·t), and the veiling light moves half-way (at t = 1) towards a grey-khaki silt
# colour, since mineral particles scatter nearly independently of wavelength. Illustrative.
_TURBIDITY_ATTENUATION_GAIN = 4.0
_TURBIDITY_VEIL_MIX = 0.5
_SILT_VEILING_LIGHT: RGB = (0.42, 0.42, 0.34)


def _rgb(values: Iterable[float]) -> RGB:
    """Three numbers as an (R, G, B) float tuple."""
    r, g, b = values
    return (float(r), float(g), float(b))


def _check_number(field: str, value: object, low: float, high: float, *, low_open: bool = False) -> float:
    """``value`` as a float, or ValueError naming ``field``, the value and the range."""
    interval = f"{'(' if low_open else '['}{low:g}, {high:g}]"
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{field} must be a number in {interval}, got {value!r}")
    number = float(value)
    if not ((low < number if low_open else low <= number) and number <= high):  # NaN fails too
        raise ValueError(f"{field} must be in {interval}, got {value!r}")
    return number


def _check_rgb(field: str, value: object, low: float, high: float, *, low_open: bool = False) -> RGB:
    """``value`` as an (R, G, B) float tuple with every entry in range, or ValueError."""
    if not (isinstance(value, (tuple, list, np.ndarray)) and len(value) == 3):
        raise ValueError(f"{field} must be an (R, G, B) triple, got {value!r}")
    r, g, b = (_check_number(f"{field}[{i}]", v, low, high, low_open=low_open) for i, v in enumerate(value))
    return (r, g, b)


@dataclass(frozen=True)
class WaterOptics:
    """Optical properties of a water body in the revised formation model, per (R, G, B) channel.

    Attributes:
        name: label, e.g. the Jerlov type ("IB", "3C").
        beta_direct: β^D, attenuation of the direct signal, 1/m, in (0, 50].
        beta_backscatter: β^B, attenuation coefficient of the backscatter, 1/m, in (0, 50].
        veiling_light: B^∞, colour of the water seen to infinity, display units in [0, 1].
    """

    name: str
    beta_direct: RGB
    beta_backscatter: RGB
    veiling_light: RGB

    def __post_init__(self) -> None:
        if not (isinstance(self.name, str) and self.name):
            raise ValueError(f"water.optics.name must be a non-empty string, got {self.name!r}")
        object.__setattr__(
            self, "beta_direct", _check_rgb("water.beta_direct", self.beta_direct, 0.0, 50.0, low_open=True)
        )
        object.__setattr__(
            self,
            "beta_backscatter",
            _check_rgb("water.beta_backscatter", self.beta_backscatter, 0.0, 50.0, low_open=True),
        )
        object.__setattr__(self, "veiling_light", _check_rgb("water.veiling_light", self.veiling_light, 0.0, 1.0))


JERLOV_WATER_TYPES: dict[str, WaterOptics] = {
    name: WaterOptics(
        name=name,
        beta_direct=kd,
        beta_backscatter=_rgb(k * ratio for k, ratio in zip(kd, _BACKSCATTER_TO_DIRECT, strict=True)),
        veiling_light=_VEILING_LIGHT[name],
    )
    for name, kd in _JERLOV_KD_R600_G525_B475.items()
}
"""Presets, clearest to murkiest: oceanic I, IA, IB, II, III, then coastal 1C, 3C, 5C, 7C, 9C."""


def jerlov_water_type(name: str) -> WaterOptics:
    """The preset of Jerlov type ``name`` (scenario field ``water.jerlov_type``), or ValueError listing them."""
    try:
        return JERLOV_WATER_TYPES[name]
    except (KeyError, TypeError):
        raise ValueError(f"water.jerlov_type must be one of {', '.join(JERLOV_WATER_TYPES)}, got {name!r}") from None


def turbid_optics(optics: WaterOptics, turbidity: float) -> WaterOptics:
    """``optics`` with ``turbidity`` ∈ [0, 1] of suspended sediment added.

    β^D and β^B scale by (1 + 4·turbidity); the veiling light becomes
    (1 − 0.5·turbidity)·B^∞ + 0.5·turbidity·(0.42, 0.42, 0.34), a grey-khaki silt colour.
    """
    t = _check_number("water.turbidity", turbidity, 0.0, 1.0)
    if t == 0.0:
        return optics
    gain = 1.0 + _TURBIDITY_ATTENUATION_GAIN * t
    mix = _TURBIDITY_VEIL_MIX * t
    return WaterOptics(
        name=f"{optics.name}, turbidity {t:g}",
        beta_direct=_rgb(gain * b for b in optics.beta_direct),
        beta_backscatter=_rgb(gain * b for b in optics.beta_backscatter),
        veiling_light=_rgb(
            (1.0 - mix) * v + mix * s for v, s in zip(optics.veiling_light, _SILT_VEILING_LIGHT, strict=True)
        ),
    )


def visibility_range_m(
    water: WaterOptics | WaterConfig, contrast_threshold: float = VISIBILITY_CONTRAST_THRESHOLD
) -> float:
    """Range (m) beyond which a dark diver's contrast against the water falls below ``contrast_threshold``.

    A black target at range d has apparent contrast exp(−β_c^B · d) against the veiling
    light (Duntley's law in the revised model), so the range is
    max_c ln(1 / threshold) / β_c^B, the best channel deciding. Sensor noise and light
    level are not part of it.

    Args:
        water: the optics as they are (turbidity included, e.g. an image model's
            ``effective_optics``), or the scenario keys ``water.*``, whose
            ``jerlov_type`` and ``turbidity`` are used.
        contrast_threshold: in (0, 1]; 0.02 by default.
    """
    eps = _check_number("contrast_threshold", contrast_threshold, 0.0, 1.0, low_open=True)
    if isinstance(water, WaterOptics):
        optics = water
    else:
        optics = turbid_optics(jerlov_water_type(water.jerlov_type), water.turbidity)
    return math.log(1.0 / eps) / min(optics.beta_backscatter)
