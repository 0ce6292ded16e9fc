"""Promises of the underwater image model: the formation equation, the Jerlov presets, range
along the ray, turbidity and light, determinism, and clear errors for bad input."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from diverfollow.camera import CameraIntrinsics
from diverfollow.world.water import (
    JERLOV_WATER_TYPES,
    ImageDegradation,
    UnderwaterImageModel,
    WaterOptics,
    jerlov_water_type,
)

CAMERA = CameraIntrinsics(640, 480, 64.0)
SMALL_CAMERA = CameraIntrinsics(160, 120, 64.0)
CLEAN = ImageDegradation(noise_std=0.0)
OCEANIC = ("I", "IA", "IB", "II", "III")
COASTAL = ("1C", "3C", "5C", "7C", "9C")


def ray_length_per_z(camera: CameraIntrinsics) -> np.ndarray:
    """sqrt(1 + x_n² + y_n²) per pixel, computed here independently of the module."""
    v, u = np.mgrid[0 : camera.height, 0 : camera.width]
    return np.sqrt(1.0 + ((u - camera.cx) / camera.fx) ** 2 + ((v - camera.cy) / camera.fy) ** 2)


def flat_frame(camera: CameraIntrinsics, colour: tuple[int, int, int], z: float) -> tuple[np.ndarray, np.ndarray]:
    rgb = np.empty((camera.height, camera.width, 3), np.uint8)
    rgb[:] = colour
    return rgb, np.full((camera.height, camera.width), z, np.float32)


def formation(optics: WaterOptics, colour: np.ndarray, distance_m: float, light_level: float = 1.0) -> np.ndarray:
    """Akkaynak & Treibitz (2018) eq. 3 in grey levels, light level applied to both terms."""
    direct = colour * np.exp(-np.array(optics.beta_direct) * distance_m)
    veil = 255.0 * np.array(optics.veiling_light) * (1.0 - np.exp(-np.array(optics.beta_backscatter) * distance_m))
    return light_level * (direct + veil)


@pytest.mark.parametrize("water", ["I", "II", "3C", "9C"])
@pytest.mark.parametrize("distance_m", [0.0, 0.5, 2.0, 5.0, 11.0, 40.0])
def test_constant_object_follows_the_formation_equation(water: str, distance_m: float) -> None:
    optics = JERLOV_WATER_TYPES[water]
    model = UnderwaterImageModel(optics, CAMERA, degradation=CLEAN)
    colour = np.array([230, 140, 60])
    rgb, _ = flat_frame(CAMERA, tuple(colour), 1.0)
    depth_z = (distance_m / ray_length_per_z(CAMERA)).astype(np.float32)  # the same range at every pixel

    out = model.apply(rgb, depth_z, np.random.default_rng(0)).astype(np.float64)

    np.testing.assert_allclose(out, np.broadcast_to(formation(optics, colour, distance_m), out.shape), atol=1.5)


def test_turbidity_and_light_level_enter_the_equation_as_documented() -> None:
    optics = JERLOV_WATER_TYPES["1C"]
    turbidity, light = 0.5, 0.4
    model = UnderwaterImageModel(optics, CAMERA, turbidity=turbidity, light_level=light, degradation=CLEAN)
    gain = 1.0 + 4.0 * turbidity
    silt = np.array([0.42, 0.42, 0.34])
    expected_optics = WaterOptics(
        "1C turbid",
        tuple(gain * np.array(optics.beta_direct)),
        tuple(gain * np.array(optics.beta_backscatter)),
        tuple((1 - 0.5 * turbidity) * np.array(optics.veiling_light) + 0.5 * turbidity * silt),
    )
    colour = np.array([200, 200, 200])
    for distance_m in (1.0, 3.0, 8.0):
        rgb, _ = flat_frame(CAMERA, tuple(colour), 1.0)
        depth_z = (distance_m / ray_length_per_z(CAMERA)).astype(np.float32)
        out = model.apply(rgb, depth_z, np.random.default_rng(0)).astype(np.float64)
        expected = formation(expected_optics, colour, distance_m, light)
        np.testing.assert_allclose(out, np.broadcast_to(expected, out.shape), atol=1.5)


@pytest.mark.parametrize("light_level", [1.0, 0.3])
def test_no_geometry_shows_pure_veiling_light(light_level: float) -> None:
    optics = JERLOV_WATER_TYPES["IB"]
    model = UnderwaterImageModel(optics, CAMERA, light_level=light_level, degradation=CLEAN)
    rgb, depth_z = flat_frame(CAMERA, (255, 0, 255), math.inf)
    depth_z[:10] = np.nan  # NaN counts as no geometry

    out = model.apply(rgb, depth_z, np.random.default_rng(0))

    veil = np.rint(255.0 * light_level * np.array(optics.veiling_light)).astype(np.uint8)
    assert (out == veil).all()


def test_all_water_empty_frame_works_with_every_degradation() -> None:
    degradation = ImageDegradation(
        noise_std=0.02, blur_sigma_px=1.0, marine_snow_density=2.0, vignetting=0.5, jpeg_quality=90
    )
    model = UnderwaterImageModel(JERLOV_WATER_TYPES["5C"], SMALL_CAMERA, degradation=degradation)
    rgb, depth_z = flat_frame(SMALL_CAMERA, (0, 0, 0), math.inf)

    out = model.apply(rgb, depth_z, np.random.default_rng(0))

    assert out.shape == (120, 160, 3) and out.dtype == np.uint8


def test_presets_cover_the_jerlov_types_with_their_published_order() -> None:
    assert tuple(JERLOV_WATER_TYPES) == OCEANIC + COASTAL
    for name, optics in JERLOV_WATER_TYPES.items():
        red, green, blue = optics.beta_direct
        assert optics.name == name
        if name in OCEANIC + ("1C", "3C"):
            assert red > green and red > blue, f"{name}: red must attenuate fastest"
        if name in ("7C", "9C"):
            # Jerlov's Kd: in turbid coastal water blue goes fastest and red no faster than green.
            assert blue > green >= red, name
        assert all(0.0 < b < d for b, d in zip(optics.beta_backscatter, optics.beta_direct, strict=True)), name


def test_murkier_water_attenuates_more_in_every_channel() -> None:
    betas = np.array([optics.beta_direct for optics in JERLOV_WATER_TYPES.values()])  # clearest to murkiest
    assert (np.diff(betas, axis=0) > 0.0).all()
    visibility = [
        UnderwaterImageModel(o, SMALL_CAMERA, degradation=CLEAN).visibility_range_m()
        for o in JERLOV_WATER_TYPES.values()
    ]
    assert all(a > b for a, b in itertools.pairwise(visibility))


def test_transmission_is_one_at_zero_and_falls_monotonically() -> None:
    model = UnderwaterImageModel(JERLOV_WATER_TYPES["II"], SMALL_CAMERA, degradation=CLEAN)
    distances = np.array([0.0, 0.5, 1.0, 3.0, 10.0, 30.0, math.inf])
    t = model.transmission(distances)
    assert t.shape == (7, 3)
    np.testing.assert_array_equal(t[0], 1.0)
    np.testing.assert_array_equal(t[-1], 0.0)
    assert (np.diff(t, axis=0) < 0.0).all()
    np.testing.assert_allclose(model.transmission(2.0), np.exp(-2.0 * np.array(JERLOV_WATER_TYPES["II"].beta_direct)))
    with pytest.raises(ValueError, match="distance_m"):
        model.transmission(-1.0)


def test_visibility_range_is_duntleys_law_for_a_black_target() -> None:
    optics = JERLOV_WATER_TYPES["3C"]
    model = UnderwaterImageModel(optics, SMALL_CAMERA, degradation=CLEAN)
    assert model.visibility_range_m(0.02) == pytest.approx(math.log(50.0) / min(optics.beta_backscatter))
    assert model.visibility_range_m(0.05) < model.visibility_range_m(0.02)
    with pytest.raises(ValueError, match=r"contrast_threshold.*\(0, 1\]"):
        model.visibility_range_m(0.0)


def test_corner_pixel_is_attenuated_along_its_longer_ray() -> None:
    optics = JERLOV_WATER_TYPES["3C"]
    model = UnderwaterImageModel(optics, CAMERA, degradation=CLEAN)
    colour = np.array([255, 255, 255])
    z = 3.0
    rgb, depth_z = flat_frame(CAMERA, tuple(colour), z)

    out = model.apply(rgb, depth_z, np.random.default_rng(0)).astype(np.float64)

    corner = math.hypot(math.hypot(CAMERA.cx / CAMERA.fx, CAMERA.cy / CAMERA.fy), 1.0)
    np.testing.assert_allclose(out[0, 0], formation(optics, colour, z * corner), atol=1.5)
    centre_range = z * ray_length_per_z(CAMERA)[240, 320]
    np.testing.assert_allclose(out[240, 320], formation(optics, colour, centre_range), atol=1.5)
    assert out[0, 0, 0] < out[240, 320, 0] - 10.0  # a real difference, not rounding


def test_turbidity_increases_attenuation() -> None:
    optics = JERLOV_WATER_TYPES["IB"]
    clear = UnderwaterImageModel(optics, SMALL_CAMERA, degradation=CLEAN)
    turbid = UnderwaterImageModel(optics, SMALL_CAMERA, turbidity=0.6, degradation=CLEAN)
    assert (turbid.transmission(4.0) < clear.transmission(4.0)).all()
    assert turbid.visibility_range_m() < clear.visibility_range_m()
    # A white object at 4 m loses more of its own colour in turbid water.
    rgb, depth_z = flat_frame(SMALL_CAMERA, (255, 255, 255), 4.0)
    veil = 255.0 * np.array(turbid.effective_optics.veiling_light)
    seen_clear = clear.apply(rgb, depth_z, np.random.default_rng(0))[60, 80].astype(float)
    seen_turbid = turbid.apply(rgb, depth_z, np.random.default_rng(0))[60, 80].astype(float)
    assert np.abs(seen_turbid - veil).sum() < np.abs(seen_clear - 255.0 * np.array(optics.veiling_light)).sum()


def test_low_light_darkens_the_image_in_proportion() -> None:
    rgb, depth_z = flat_frame(CAMERA, (180, 160, 140), 2.5)
    depth_z[:100] = math.inf
    bright = UnderwaterImageModel(JERLOV_WATER_TYPES["II"], CAMERA, degradation=CLEAN).apply(
        rgb, depth_z, np.random.default_rng(0)
    )
    dim = UnderwaterImageModel(JERLOV_WATER_TYPES["II"], CAMERA, light_level=0.25, degradation=CLEAN).apply(
        rgb, depth_z, np.random.default_rng(0)
    )
    assert dim.mean() < 0.3 * bright.mean()
    np.testing.assert_allclose(dim.astype(float), 0.25 * bright.astype(float), atol=1.5)


def test_same_seed_same_image_and_different_seeds_differ() -> None:
    degradation = ImageDegradation(noise_std=0.02, blur_sigma_px=1.0, marine_snow_density=1.0, vignetting=0.3)
    model = UnderwaterImageModel(JERLOV_WATER_TYPES["3C"], CAMERA, turbidity=0.2, degradation=degradation)
    rgb, depth_z = flat_frame(CAMERA, (120, 130, 140), 6.0)

    first = model.apply(rgb, depth_z, np.random.default_rng(7))
    again = UnderwaterImageModel(JERLOV_WATER_TYPES["3C"], CAMERA, turbidity=0.2, degradation=degradation).apply(
        rgb, depth_z, np.random.default_rng(7)
    )
    other = model.apply(rgb, depth_z, np.random.default_rng(8))

    np.testing.assert_array_equal(first, again)
    assert (first != other).mean() > 0.5


def test_sensor_noise_has_the_requested_spread_and_no_bias() -> None:
    noise_std = 0.03
    rgb, depth_z = flat_frame(CAMERA, (128, 128, 128), 0.0)  # range 0: the clean image is the input itself
    model = UnderwaterImageModel(JERLOV_WATER_TYPES["I"], CAMERA, degradation=ImageDegradation(noise_std=noise_std))
    rng = np.random.default_rng(1)
    frames = [model.apply(rgb, depth_z, rng).astype(np.float64) - 128.0 for _ in range(3)]
    for noise in frames:
        assert abs(noise.mean()) < 0.05
        assert noise.std() == pytest.approx(255.0 * noise_std, rel=0.03)
    assert abs(np.corrcoef(frames[0].ravel(), frames[1].ravel())[0, 1]) < 0.01  # frames are not the same noise


def test_marine_snow_adds_bright_specks_in_front_of_the_scene_only() -> None:
    optics = JERLOV_WATER_TYPES["IB"]
    rgb, depth_z = flat_frame(CAMERA, (20, 20, 20), math.inf)
    snowy = UnderwaterImageModel(optics, CAMERA, degradation=ImageDegradation(noise_std=0.0, marine_snow_density=2.0))
    clean = UnderwaterImageModel(optics, CAMERA, degradation=CLEAN)

    background = clean.apply(rgb, depth_z, np.random.default_rng(0))
    with_snow = snowy.apply(rgb, depth_z, np.random.default_rng(0))
    brighter = (with_snow.astype(int) - background.astype(int)).sum(axis=2) > 30
    assert 100 < brighter.sum() < 0.05 * brighter.size

    wall_z = np.full_like(depth_z, 0.1)  # a surface 10 cm from the lens hides every particle
    np.testing.assert_array_equal(
        snowy.apply(rgb, wall_z, np.random.default_rng(0)), clean.apply(rgb, wall_z, np.random.default_rng(0))
    )


def test_vignetting_follows_the_cos4_law() -> None:
    strength = 0.5
    degradation = ImageDegradation(noise_std=0.0, vignetting=strength)
    model = UnderwaterImageModel(JERLOV_WATER_TYPES["I"], CAMERA, degradation=degradation)
    rgb, depth_z = flat_frame(CAMERA, (200, 200, 200), 0.0)
    out = model.apply(rgb, depth_z, np.random.default_rng(0)).astype(float)
    expected_gain = 1.0 - strength * (1.0 - ray_length_per_z(CAMERA) ** -4)
    np.testing.assert_allclose(out[..., 1], 200.0 * expected_gain, atol=1.5)


def test_jpeg_round_trip_keeps_the_image_close() -> None:
    v, u = np.mgrid[0:120, 0:160]
    rgb = np.dstack([u * 255 // 159, v * 255 // 119, 255 - u * 255 // 159]).astype(np.uint8)  # smooth gradients
    depth_z = np.zeros((120, 160), np.float32)
    degradation = ImageDegradation(noise_std=0.0, jpeg_quality=95)
    model = UnderwaterImageModel(JERLOV_WATER_TYPES["I"], SMALL_CAMERA, degradation=degradation)
    out = model.apply(rgb, depth_z, np.random.default_rng(0))
    assert out.shape == rgb.shape
    assert 0 < np.abs(out.astype(int) - rgb).mean() < 2.0


def test_output_is_a_new_array_and_inputs_are_untouched() -> None:
    degradation = ImageDegradation(marine_snow_density=1.0)
    model = UnderwaterImageModel(JERLOV_WATER_TYPES["IB"], SMALL_CAMERA, degradation=degradation)
    rgb, depth_z = flat_frame(SMALL_CAMERA, (90, 100, 110), 3.0)
    rgb_before, depth_before = rgb.copy(), depth_z.copy()
    first = model.apply(rgb, depth_z, np.random.default_rng(0))
    first_copy = first.copy()
    model.apply(rgb, depth_z, np.random.default_rng(1))
    np.testing.assert_array_equal(first, first_copy)
    np.testing.assert_array_equal(rgb, rgb_before)
    np.testing.assert_array_equal(depth_z, depth_before)


def test_non_contiguous_and_float64_inputs_are_accepted() -> None:
    model = UnderwaterImageModel(JERLOV_WATER_TYPES["IB"], SMALL_CAMERA, degradation=CLEAN)
    rgb, depth_z = flat_frame(SMALL_CAMERA, (90, 100, 110), 3.0)
    expected = model.apply(rgb, depth_z, np.random.default_rng(0))
    flipped = model.apply(rgb[::-1], depth_z.astype(np.float64)[::-1], np.random.default_rng(0))
    np.testing.assert_array_equal(flipped, expected)


# --- bad input -------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "pattern"),
    [
        ({"turbidity": 1.5}, r"water\.turbidity must be in \[0, 1\], got 1\.5"),
        ({"turbidity": -0.1}, r"water\.turbidity must be in \[0, 1\], got -0\.1"),
        ({"turbidity": math.nan}, r"water\.turbidity must be in \[0, 1\], got nan"),
        ({"turbidity": "0.2"}, r"water\.turbidity must be a number in \[0, 1\], got '0\.2'"),
        ({"light_level": 0.0}, r"water\.light_level must be in \(0, 1\], got 0\.0"),
        ({"light_level": 1.2}, r"water\.light_level must be in \(0, 1\], got 1\.2"),
    ],
)
def test_bad_model_arguments_name_the_field_value_and_range(kwargs: dict[str, object], pattern: str) -> None:
    with pytest.raises(ValueError, match=pattern):
        UnderwaterImageModel(JERLOV_WATER_TYPES["IB"], SMALL_CAMERA, **kwargs)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("kwargs", "pattern"),
    [
        ({"noise_std": 0.3}, r"water\.noise_std must be in \[0, 0\.2\], got 0\.3"),
        ({"noise_std": -0.01}, r"water\.noise_std must be in \[0, 0\.2\], got -0\.01"),
        ({"blur_sigma_px": 6.0}, r"water\.blur_sigma_px must be in \[0, 5\], got 6\.0"),
        ({"marine_snow_density": -1.0}, r"water\.marine_snow must be in \[0, 5\], got -1\.0"),
        ({"vignetting": 2.0}, r"water\.vignetting must be in \[0, 1\], got 2\.0"),
        ({"jpeg_quality": 5}, r"water\.jpeg_quality must be None or an integer in \[10, 100\], got 5"),
        ({"jpeg_quality": 80.0}, r"water\.jpeg_quality must be None or an integer in \[10, 100\], got 80\.0"),
    ],
)
def test_bad_degradations_name_the_field_value_and_range(kwargs: dict[str, object], pattern: str) -> None:
    with pytest.raises(ValueError, match=pattern):
        ImageDegradation(**kwargs)  # type: ignore[arg-type]


def test_bad_water_optics_and_unknown_types_are_refused() -> None:
    with pytest.raises(ValueError, match=r"water\.beta_direct\[1\] must be in \(0, 50\], got 0\.0"):
        WaterOptics("odd", (0.1, 0.0, 0.1), (0.1, 0.1, 0.1), (0.1, 0.1, 0.1))
    with pytest.raises(ValueError, match=r"water\.veiling_light\[2\] must be in \[0, 1\], got 1\.5"):
        WaterOptics("odd", (0.1, 0.1, 0.1), (0.1, 0.1, 0.1), (0.1, 0.1, 1.5))
    with pytest.raises(ValueError, match=r"water\.beta_backscatter must be an \(R, G, B\) triple"):
        WaterOptics("odd", (0.1, 0.1, 0.1), (0.1, 0.1), (0.1, 0.1, 0.1))  # type: ignore[arg-type]
    expected = r"water\.jerlov_type must be one of I, IA, IB, II, III, 1C, 3C, 5C, 7C, 9C, got 'IV'"
    with pytest.raises(ValueError, match=expected):
        jerlov_water_type("IV")
    assert jerlov_water_type("5C") is JERLOV_WATER_TYPES["5C"]


def test_bad_frames_are_refused_with_what_was_expected() -> None:
    model = UnderwaterImageModel(JERLOV_WATER_TYPES["IB"], SMALL_CAMERA, degradation=CLEAN)
    rgb, depth_z = flat_frame(SMALL_CAMERA, (1, 2, 3), 2.0)
    rng = np.random.default_rng(0)
    shapes = r"rgb must have shape \(120, 160, 3\) and depth_z \(120, 160\) to match the camera intrinsics, got"
    with pytest.raises(ValueError, match=shapes + r" \(160, 120, 3\) and \(120, 160\)"):
        model.apply(np.zeros((160, 120, 3), np.uint8), depth_z, rng)
    with pytest.raises(ValueError, match=shapes + r" \(120, 160, 3\) and \(120, 160, 1\)"):
        model.apply(rgb, depth_z[..., None], rng)
    with pytest.raises(ValueError, match="rgb must be uint8, got float32"):
        model.apply(rgb.astype(np.float32), depth_z, rng)
    with pytest.raises(ValueError, match="depth_z must be a float array of metres, got uint16"):
        model.apply(rgb, depth_z.astype(np.uint16), rng)
    negative = depth_z.copy()
    negative[5, 5] = -1.0
    with pytest.raises(ValueError, match="depth_z must be >= 0 metres"):
        model.apply(rgb, negative, rng)
    with pytest.raises(TypeError, match="rng must be a numpy.random.Generator"):
        model.apply(rgb, depth_z, 0)  # type: ignore[arg-type]


# SHA-256 of two images per model, saved from the image model as it was before its camera
# tables and noise texture were cached (commit 7c852e1): building a model from the caches must
# give the same bytes. Inputs: a random 96×72 frame with sky rows and NaN depth, see below.
GOLDEN_IMAGES = {
    ("II", 0): "66588338f668eeefd0dc432df2a692c85e67a611342fe92c8f33ee7671ab652c",
    ("II", 1): "8d5014da62f626e988a91172d1425abdc4411810c7debcc959f810b2d898b3ee",
    ("II", 2): "8930413cae700eb710c1e558dee30eb845956de913944bc10a0fef9c8c2d9767",
    ("9C", 2): "1a6f380ecba52db1bf92e429b7b0df03e4cf8bf324009f0666cd4c74df245754",
}


def test_models_built_from_the_cached_tables_give_the_saved_images() -> None:
    import hashlib

    camera = CameraIntrinsics(96, 72, 64.0)
    g = np.random.default_rng(1)
    rgb = g.integers(0, 256, (72, 96, 3), dtype=np.uint8)
    depth_z = g.uniform(0.2, 40.0, (72, 96)).astype(np.float32)
    depth_z[:5] = np.inf
    depth_z[-3:, :7] = np.nan
    names = list(JERLOV_WATER_TYPES)
    # Twice over, so that the second pass reads tables the first one cached (noise levels differ).
    for (name, k), expected in [*GOLDEN_IMAGES.items(), *GOLDEN_IMAGES.items()]:
        degradation = ImageDegradation(
            noise_std=[0.0, 0.01, 0.13][k], blur_sigma_px=[0.0, 1.3, 0.0][k],
            marine_snow_density=[0.0, 2.0, 0.5][k], vignetting=[0.3, 0.0, 1.0][k],
        )  # fmt: skip
        model = UnderwaterImageModel(
            JERLOV_WATER_TYPES[name], camera, turbidity=[0.0, 0.37, 1.0][k], light_level=[1.0, 0.4, 0.07][k],
            degradation=degradation,
        )  # fmt: skip
        seed = names.index(name) * 10 + k
        images = [model.apply(rgb, depth_z, np.random.default_rng(s)) for s in (seed, 99)]
        assert hashlib.sha256(b"".join(i.tobytes() for i in images)).hexdigest() == expected, (name, k)


def test_image_model_for_builds_the_scenario_water() -> None:
    from diverfollow.config import make_scenario
    from diverfollow.world.water import image_model_for

    overrides = {
        "water.jerlov_type": "5C", "water.turbidity": 0.4, "water.light_level": 0.3, "water.noise_std": 0.02,
        "water.blur_sigma_px": 1.5, "water.marine_snow": 1.0, "water.vignetting": 0.6,
    }  # fmt: skip
    water = make_scenario("default", overrides).water
    model = image_model_for(water, SMALL_CAMERA)
    assert model.optics == JERLOV_WATER_TYPES["5C"] and model.intrinsics is SMALL_CAMERA
    assert (model.turbidity, model.light_level) == (0.4, 0.3)
    assert model.degradation == ImageDegradation(
        noise_std=0.02, blur_sigma_px=1.5, marine_snow_density=1.0, vignetting=0.6
    )
