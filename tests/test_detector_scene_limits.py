"""Held-out scene limits of the detector dataset: a fixed water, restricted suits, behaviours and heights,
drawn without moving any other field, recorded in the manifest, resumable, and refused in one line; and
the follow views (the diver from behind) drawn for a share of the frames."""

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from diverfollow.camera import CameraIntrinsics
from diverfollow.config import SUIT_COLOURS, make_scenario
from diverfollow.io import write_json
from diverfollow.perception.detector_data import (
    MANIFEST,
    DatasetSpec,
    DetectorFrameRenderer,
    check_resumable,
    frame_generator,
    manifest_for,
    shard_path,
)
from diverfollow.perception.detector_scenes import (
    DRAWN_WATER_KEYS,
    FOLLOW_IMAGE_SHARE,
    FOLLOW_TILT_DEG,
    FOLLOW_YAW_DEG,
    SceneLimits,
    draw_scene,
)
from diverfollow.perception.make_detector_data import main
from diverfollow.skeleton import JOINT_NAMES
from diverfollow.world.motion import BEHAVIOURS

INTRINSICS = CameraIntrinsics(640, 480, 64.0)
SCENARIO = make_scenario("default")
LIMITED = {"suits", "behaviours", "height_range_m"}


def _draws(limits: SceneLimits, frames: int = 300, seed: int = 7) -> list:
    draws = []
    for index in range(frames):
        scene, _, _, choice = frame_generator(seed, index)
        draws.append(draw_scene(scene, INTRINSICS, (1.5, 14.0), SCENARIO, limits, choice))
    return draws


def test_the_first_three_streams_of_a_frame_are_the_ones_before_limits_existed():
    # Frame i of every existing dataset: scene, body and image streams from SeedSequence([seed, i]).spawn(3).
    for index in (0, 5):
        old = [np.random.default_rng(s) for s in np.random.SeedSequence([3, index]).spawn(3)]
        new = frame_generator(3, index)
        assert len(new) == 4
        for before, now in zip(old, new[:3], strict=True):
            np.testing.assert_array_equal(before.random(8), now.random(8))


def test_limits_restrict_their_fields_and_move_no_other():
    free = _draws(SceneLimits())
    limits = SceneLimits(water="turbid", suits=("red", "grey"), behaviours=("hover", "roll"), height_range_m=(1.6, 1.7))
    held_out = _draws(limits)
    water = make_scenario("turbid").water
    for a, b in zip(free, held_out, strict=True):
        assert b.suit_colour in ("red", "grey") and b.behaviour in ("hover", "roll") and 1.6 <= b.height_m <= 1.7
        for key in DRAWN_WATER_KEYS:
            assert getattr(b, key) == getattr(water, key)
        for field in dataclasses.fields(a):
            if field.name not in {"suit_colour", "behaviour", "height_m", *DRAWN_WATER_KEYS}:
                assert getattr(a, field.name) == getattr(b, field.name), field.name
    assert {d.suit_colour for d in held_out} == {"red", "grey"} and {d.behaviour for d in held_out} == {"hover", "roll"}
    assert np.mean([d.suit_colour == "red" for d in held_out]) == pytest.approx(0.5, abs=0.1)
    heights = np.array([d.height_m for d in held_out])
    assert heights.max() - heights.min() > 0.09  # the whole range is used
    # One restriction alone moves nothing else: the suits only.
    suits_only = _draws(SceneLimits(suits=("blue",)))
    for a, b in zip(free, suits_only, strict=True):
        assert dataclasses.replace(a, suit_colour="blue") == b
    # Nominal water is the medium preset's, which is the default scenario's.
    assert all(d.water(SCENARIO.water) == make_scenario("medium").water for d in _draws(SceneLimits("medium"), 5))


def test_bad_limits_are_refused_naming_the_flag():
    with pytest.raises(ValueError, match=r"^--water must be random or a scenario preset from \{default, .*got 'murky'"):
        SceneLimits.parse("murky", "", "", "")
    with pytest.raises(ValueError, match=r"^--suits must be names from \{black, blue, red, yellow, grey\}, got 'pink'"):
        SceneLimits.parse("random", "red,pink", "", "")
    with pytest.raises(ValueError, match=r"^--behaviours must be names from \{swim, .*got 'fly'"):
        SceneLimits.parse("random", "", "fly", "")
    with pytest.raises(ValueError, match=r"^--suits names one twice: 'red,red'"):
        SceneLimits.parse("random", "red,red", "", "")
    with pytest.raises(ValueError, match=r"^--height-range must be lo:hi in metres \(e\.g\. 1\.6:1\.8\), got '1\.7'"):
        SceneLimits.parse("random", "", "", "1.7")
    with pytest.raises(ValueError, match=r"^--height-range must be lo:hi with 1\.55 <= lo < hi <= 1\.95 m .*1\.8:1\.7"):
        SceneLimits.parse("random", "", "", "1.8:1.7")
    with pytest.raises(ValueError, match=r"need a choice_rng"):
        draw_scene(np.random.default_rng(0), INTRINSICS, (1.5, 14.0), SCENARIO, SceneLimits(suits=("red",)))


def test_follow_views_redraw_heading_tilt_and_pixel_of_their_share_and_nothing_else():
    free = _draws(SceneLimits())
    mixed = _draws(SceneLimits(follow_share=0.4))
    follow = [d for d in mixed if d.follow_view]
    assert len(follow) / len(mixed) == pytest.approx(0.4, abs=0.08)
    redrawn = {"follow_view", "extra_yaw_deg", "extra_pitch_deg", "extra_roll_deg", "spine_u_px", "spine_v_px"}
    margin = 0.5 * (1.0 - FOLLOW_IMAGE_SHARE)
    for a, b in zip(free, mixed, strict=True):
        if not b.follow_view:
            assert a == b
            continue
        for field in dataclasses.fields(a):
            if field.name not in redrawn:
                assert getattr(a, field.name) == getattr(b, field.name), field.name
        assert abs(b.extra_yaw_deg) <= FOLLOW_YAW_DEG
        assert max(abs(b.extra_pitch_deg), abs(b.extra_roll_deg)) <= FOLLOW_TILT_DEG
        assert margin * 640 - 0.5 <= b.spine_u_px <= (1 - margin) * 640 - 0.5
        assert margin * 480 - 0.5 <= b.spine_v_px <= (1 - margin) * 480 - 0.5
    yaws = np.array([d.extra_yaw_deg for d in follow])
    assert yaws.max() - yaws.min() > FOLLOW_YAW_DEG  # the whole range is used
    assert all(d.follow_view for d in _draws(SceneLimits(follow_share=1.0), 20))
    for bad in (-0.1, 1.5, float("nan")):
        with pytest.raises(ValueError, match=r"^--follow-share must be a number in \[0, 1\], got"):
            SceneLimits(follow_share=bad)
    with pytest.raises(ValueError, match=r"follow views need a choice_rng"):
        draw_scene(np.random.default_rng(0), INTRINSICS, (1.5, 14.0), SCENARIO, SceneLimits(follow_share=0.5))


@pytest.mark.gl
def test_a_follow_view_shows_the_swimmer_from_behind():
    # Seen from behind, the diver's left hip is left of its right one in the image (camera x to the right);
    # uniform yaw shows the front about half the time.
    left, right = JOINT_NAMES.index("LHip"), JOINT_NAMES.index("RHip")

    def from_behind(follow_share: float) -> list[bool]:
        spec = DatasetSpec(seed=2, width=96, height=72, behaviours=("swim",), follow_share=follow_share)
        renderer = DetectorFrameRenderer(spec)
        try:
            frames = [renderer.render(i) for i in range(12)]
        finally:
            renderer.close()
        assert all(f.scene.follow_view == (follow_share == 1.0) for f in frames)
        return [bool(f.joints_camera_m[left, 0] < f.joints_camera_m[right, 0]) for f in frames]

    assert all(from_behind(1.0))
    assert 2 <= sum(from_behind(0.0)) <= 10


def test_a_manifest_from_before_the_limits_still_resumes_and_others_are_refused(tmp_path: Path):
    spec = DatasetSpec(seed=1, frames=2, shard_size=1, width=96, height=72)
    manifest = manifest_for(spec, "made before the limits")
    for key in ("water", "suits", "behaviours", "height_range_m", "follow_share"):
        del manifest["options"][key]
    write_json(tmp_path / MANIFEST, manifest)
    check_resumable(tmp_path, spec)  # the defaults are what it drew
    with pytest.raises(ValueError, match=r"different options \(water 'medium' here, 'random' there\)"):
        check_resumable(tmp_path, dataclasses.replace(spec, water="medium"))
    with pytest.raises(ValueError, match=r"different options \(suits \['red'\] here, \[\] there\)"):
        check_resumable(tmp_path, dataclasses.replace(spec, suits=("red",)))


@pytest.mark.gl
def test_cli_records_the_limits_and_the_frames_show_them(tmp_path: Path):
    out = tmp_path / "held_out"
    args = ["--out", str(out), "--frames", "2", "--shard-size", "2", "--width", "96", "--height", "72", "--water",
            "turbid", "--suits", "yellow", "--behaviours", "upright", "--height-range", "1.6:1.65", "--follow-share",
            "0.5", "--no-progress"]
    assert main(args) == [0]
    options = json.loads((out / MANIFEST).read_text())["options"]
    assert options["water"] == "turbid" and options["suits"] == ["yellow"] and options["behaviours"] == ["upright"]
    assert options["height_range_m"] == [1.6, 1.65] and options["follow_share"] == 0.5
    assert main(args) == []  # the same options resume (nothing left to do)
    with np.load(shard_path(out, 0)) as shard:
        assert (shard["scene_suit_colour"] == list(SUIT_COLOURS).index("yellow")).all()
        assert (shard["scene_behaviour"] == BEHAVIOURS.index("upright")).all()
        assert (shard["scene_turbidity"] == make_scenario("turbid").water.turbidity).all()
        assert ((shard["scene_height_m"] >= 1.6) & (shard["scene_height_m"] <= 1.65)).all()
    with pytest.raises(SystemExit, match=r"^error: --suits must be names from .*got 'pink'$"):
        main(["--out", str(tmp_path / "x"), "--suits", "pink"])
    with pytest.raises(SystemExit, match=r"^error: --water must be random or a scenario preset"):
        main(["--out", str(tmp_path / "x"), "--water", "murky"])
    assert not (tmp_path / "x").exists()
