"""Detector dataset: scene draws cover the config's ranges, labels agree with the rendered image,
shards are deterministic and resumable, and the CLI refuses what it cannot do in one line."""

import json
from pathlib import Path

import numpy as np
import pytest

from diverfollow.config import JERLOV_TYPE_NAMES, SUIT_COLOURS, WaterConfig, make_scenario
from diverfollow.geometry import mat_from_euler
from diverfollow.perception.detector_data import (
    MANIFEST,
    DatasetSpec,
    DetectorFrameRenderer,
    generate,
    shard_path,
    tight_box,
)
from diverfollow.perception.detector_scenes import config_bounds, draw_scene, spine_in_camera
from diverfollow.perception.make_detector_data import main
from diverfollow.world.motion import BEHAVIOURS
from diverfollow.world.world import OCCLUSION_MARGIN_M, ONBOARD_CAMERA, Pose

TINY = {"width": 96, "height": 72}


def test_scene_draws_cover_every_category_and_stay_in_the_config_bounds():
    renderer_free = make_scenario("default")
    from diverfollow.camera import CameraIntrinsics

    intrinsics = CameraIntrinsics(640, 480, 64.0)
    rng = np.random.default_rng(0)
    draws = [draw_scene(rng, intrinsics, (1.5, 14.0), renderer_free) for _ in range(1500)]
    assert {d.behaviour for d in draws} == set(BEHAVIOURS)
    assert {d.suit_colour for d in draws} == set(SUIT_COLOURS)
    assert {d.jerlov_type for d in draws} == set(JERLOV_TYPE_NAMES)
    ranges = np.array([d.range_m for d in draws])
    assert ranges.min() >= 1.5 and ranges.max() <= 14.0 and ranges.min() < 1.7 and ranges.max() > 12.5
    for key in ("turbidity", "light_level", "noise_std", "blur_sigma_px", "marine_snow", "vignetting"):
        values = np.array([getattr(d, key) for d in draws])
        low, high = config_bounds(WaterConfig, key)
        assert values.min() >= low and values.max() <= high
        assert values.max() - values.min() > 0.8 * (high - low), key  # the whole allowed range is used
    outside = np.mean([not (-0.5 <= d.spine_u_px <= 639.5 and -0.5 <= d.spine_v_px <= 479.5) for d in draws])
    assert 0.15 < outside < 0.6  # a grown image: (1.3 × 1.3 − 1) / 1.69 ≈ 41 % outside
    # The Spine lands where the draw asks: range and pixel.
    d = draws[0]
    spine = spine_in_camera(d, intrinsics)
    assert np.linalg.norm(spine) == pytest.approx(d.range_m, rel=1e-12)
    pixel = intrinsics.project(spine[None]).pixels[0]
    np.testing.assert_allclose(pixel, [d.spine_u_px, d.spine_v_px], atol=1e-9)


def test_tight_box_is_in_pixel_edges():
    mask = np.zeros((5, 6), dtype=bool)
    mask[1:3, 2:5] = True
    np.testing.assert_array_equal(tight_box(mask), [1.5, 0.5, 4.5, 2.5])
    assert np.isnan(tight_box(np.zeros((5, 6), dtype=bool))).all()


@pytest.fixture(scope="module")
def renderer():
    r = DetectorFrameRenderer(DatasetSpec(seed=5, width=320, height=240, range_min_m=1.5, range_max_m=7.0))
    yield r
    r.close()


@pytest.mark.gl
def test_show_still_puts_the_camera_where_asked(renderer):
    world = renderer.world
    from diverfollow.world.diver import DiverBody, DiverKinematics

    diver = DiverKinematics(DiverBody.from_height(1.7))
    qpos = diver.home_qpos()
    qpos[2] = -10.0
    diver.set_qpos(qpos)
    R = mat_from_euler(0.1, -0.3, 2.0) @ world.camera_mount().rotation
    world.show_still(diver, Pose(R, np.array([1.0, -2.0, -8.0])))
    camera = world.camera_pose_world()
    np.testing.assert_allclose(camera.rotation, R, atol=1e-9)
    np.testing.assert_allclose(camera.translation, [1.0, -2.0, -8.0], atol=1e-9)
    np.testing.assert_allclose(world.diver_joints_world(), diver.joints_world(), atol=1e-12)


@pytest.mark.gl
def test_labels_agree_with_the_rendered_depth_and_the_diver_pixels(renderer):
    from diverfollow.rendering import SceneRenderer

    depth_renderer = SceneRenderer(renderer.world.model, 320, 240)
    agree_visible = agree_occluded = n_visible = n_occluded = 0
    try:
        for index in range(8):
            frame = renderer.render(index)
            depth = depth_renderer.render(renderer.world.data, ONBOARD_CAMERA).depth
            assert frame.image.shape == (240, 320, 3) and frame.image.dtype == np.uint8
            assert frame.range_m == pytest.approx(frame.scene.range_m, rel=1e-9)
            visible = frame.in_image & ~frame.occluded
            for j in np.flatnonzero(frame.in_image):
                col, row = np.clip(np.rint(frame.joints_px[j]).astype(int), 0, [319, 239])
                z = frame.joints_camera_m[j, 2]
                if visible[j]:
                    n_visible += 1
                    agree_visible += abs(depth[row, col] - z) < OCCLUSION_MARGIN_M + 0.05
                else:
                    n_occluded += 1
                    agree_occluded += depth[row, col] < z - 0.05
            if visible.any():
                assert frame.diver_pixels > 0
                x0, y0, x1, y1 = frame.box_px
                u, v = frame.joints_px[visible].T
                assert (u >= x0 - 1).all() and (u <= x1 + 1).all() and (v >= y0 - 1).all() and (v <= y1 + 1).all()
            if frame.diver_pixels:
                assert -0.5 <= frame.box_px[0] < frame.box_px[2] <= 319.5
                assert -0.5 <= frame.box_px[1] < frame.box_px[3] <= 239.5
    finally:
        depth_renderer.close()
    assert n_visible >= 40 and n_occluded >= 5
    assert agree_visible >= 0.95 * n_visible  # a visible joint's pixel shows its own limb
    assert agree_occluded >= 0.8 * n_occluded  # an occluded one's shows something nearer


@pytest.mark.gl
def test_a_frame_depends_on_seed_and_index_only(renderer):
    first = renderer.render(3)
    renderer.render(0)
    again = renderer.render(3)
    np.testing.assert_array_equal(first.image, again.image)
    np.testing.assert_array_equal(first.joints_px, again.joints_px)
    assert first.scene == again.scene


@pytest.mark.gl
def test_shards_are_deterministic_resumable_and_refuse_other_options(tmp_path: Path):
    spec = DatasetSpec(seed=3, frames=3, shard_size=2, **TINY)
    assert generate(spec, tmp_path / "a", progress=False) == [0, 1]
    assert generate(spec, tmp_path / "b", progress=False) == [0, 1]
    for shard in (0, 1):
        assert shard_path(tmp_path / "a", shard).read_bytes() == shard_path(tmp_path / "b", shard).read_bytes()
    with np.load(shard_path(tmp_path / "a", 1)) as shard:
        assert shard["images"].shape == (1, 72, 96, 3) and shard["joints_px"].shape == (1, 16, 2)
        np.testing.assert_array_equal(shard["frame_index"], [2])

    assert generate(spec, tmp_path / "a", progress=False) == []  # complete: nothing to do
    before = shard_path(tmp_path / "a", 0).read_bytes()
    shard_path(tmp_path / "a", 0).unlink()
    assert generate(spec, tmp_path / "a", progress=False) == [0]  # shards in any order, same bytes
    assert shard_path(tmp_path / "a", 0).read_bytes() == before

    with pytest.raises(ValueError, match=r"different options \(seed 4 here, 3 there\)"):
        generate(DatasetSpec(seed=4, frames=3, shard_size=2, **TINY), tmp_path / "a", progress=False)


@pytest.mark.gl
def test_cli_tiny_run_and_one_line_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    out = tmp_path / "data"
    args = ["--out", str(out), "--frames", "1", "--shard-size", "1", "--width", "96", "--height", "72"]
    assert main([*args, "--no-progress"]) == [0]
    manifest = json.loads((out / MANIFEST).read_text())
    assert manifest["options"] == DatasetSpec(seed=0, frames=1, shard_size=1, **TINY).to_dict()
    assert manifest["command"].startswith("python -m diverfollow.perception.make_detector_data --out")
    assert manifest["categories"]["suit_colour"] == list(SUIT_COLOURS)
    with np.load(shard_path(out, 0)) as shard:
        assert set(manifest["labels"]) | set(manifest["scene_fields"]) == set(shard.files)

    with pytest.raises(SystemExit, match=r"^error: --out .* different options \(frames 2 here, 1 there\)"):
        main(["--out", str(out), "--frames", "2", "--shard-size", "1", "--width", "96", "--height", "72"])
    with pytest.raises(SystemExit, match=r"^error: --frames must be >= 1, got 0$"):
        main(["--out", str(tmp_path / "x"), "--frames", "0"])
    with pytest.raises(SystemExit, match=r"^error: --width must be in \[64, 1920\] px"):
        main(["--out", str(tmp_path / "x"), "--width", "10"])
    with pytest.raises(SystemExit, match=r"^error: --out is required"):
        main([])
    (tmp_path / "file").write_text("")
    with pytest.raises(SystemExit, match=r"^error: --out must be a folder"):
        main(["--out", str(tmp_path / "file")])
    assert not (tmp_path / "x").exists()  # refused before anything is written


@pytest.mark.gl
@pytest.mark.slow
def test_worker_processes_write_the_same_shards_and_name_a_failing_one(tmp_path: Path):
    from diverfollow.perception.detector_data import GenerationError

    spec = DatasetSpec(seed=3, frames=4, shard_size=1, **TINY)
    assert generate(spec, tmp_path / "one", progress=False) == [0, 1, 2, 3]
    assert generate(spec, tmp_path / "two", progress=False, workers=2) == [0, 1, 2, 3]
    for shard in range(4):
        assert shard_path(tmp_path / "one", shard).read_bytes() == shard_path(tmp_path / "two", shard).read_bytes()

    # A folder where shard 2 should go: its worker cannot write it.
    shard_path(tmp_path / "two", 2).unlink()
    shard_path(tmp_path / "two", 2).mkdir()
    with pytest.raises(GenerationError, match=r"^shard 2 \(frames 2-2\) failed: IsADirectoryError: "):
        generate(spec, tmp_path / "two", progress=False, workers=2)
    assert not list((tmp_path / "two").glob(".shard_*"))  # no temporary file left behind
    with pytest.raises(ValueError, match=r"^--workers must be an integer >= 1, got 0$"):
        generate(spec, tmp_path / "two", progress=False, workers=0)
