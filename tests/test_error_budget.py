"""``python -m diverfollow.error_budget``: the stage-by-stage error budget on one recorded trajectory."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

from diverfollow.config import make_scenario
from diverfollow.error_budget import VARIANTS, BudgetPerception, main
from diverfollow.eval import EvalOptions, evaluate
from diverfollow.perception.metrics import BANDS
from diverfollow.perception.pose_solver import with_bone_lengths
from diverfollow.skeleton import PARENTS

EPISODE = ["--scenario", "close", "--episodes", "1", "--episode-s", "2", "--seed", "3", "--quiet"]


@pytest.fixture(scope="module")
def budget(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any]]:
    out = tmp_path_factory.mktemp("budget")
    assert main([*EPISODE, "--out", str(out)]) == 0
    return out, json.loads((out / "report.json").read_text())


def test_writes_the_table_of_every_variant(budget: tuple[Path, dict[str, Any]]) -> None:
    out, report = budget
    readme = (out / "README.md").read_text()
    assert report["variants"] == list(VARIANTS)
    for name in VARIANTS:
        assert f"| {name} | {VARIANTS[name]} |" in readme
    assert "## close" in readme and "## overall" in readme and "python -m diverfollow.error_budget" in readme
    common = report["common_frames"]
    measured = {common[name]["measured_frames"] for name in VARIANTS}
    assert len(measured) == 1 and measured.pop() > 0  # every variant scored on the same frames
    for name in VARIANTS:
        for band in ("close", "overall"):
            delta = common["paper"][band]["trans_err_cm"] - common[name][band]["trans_err_cm"]
            assert report["shares"][name][band]["delta_cm"] == pytest.approx(delta)
            assert report["shares"][name][band]["share_pct"] == pytest.approx(
                100 * delta / common["paper"][band]["trans_err_cm"]
            )
    assert "## The shipped stack against its own floor" in readme
    for band in ("close", "overall"):
        ratio = common["refined"][band]["trans_err_cm"] / common["refined_true_3d"][band]["trans_err_cm"]
        assert report["floor_ratio"][band] == pytest.approx(ratio)


def test_true_3d_beats_the_lifted_shape_on_the_same_frames(budget: tuple[Path, dict[str, Any]]) -> None:
    """The true shape beats the lifted one: in the paper's stack in translation, in the refined stack in orientation.

    The refined pair's translation is a draw on this 2-s episode's ~20 frames: the refinement fits the diver's bone
    lengths and the 2D either way, and with the lifter of 2026-12-25 it came out 9.99 cm against its floor's 10.21
    (orientation 6.86° against 5.35°; the paper's pair 21.2 against 13.1 cm). The torso's orientation is what the
    lifted shape gets wrong and the true one fixes (docs/benchmarks.md, 2026-12-25, eleventh session)."""
    common = budget[1]["common_frames"]
    for band in ("close", "overall"):
        assert common["true_3d"][band]["trans_err_cm"] < common["paper"][band]["trans_err_cm"]
        assert common["refined_true_3d"][band]["orient_err_deg"] < common["refined"][band]["orient_err_deg"]


def test_paper_variant_is_the_eval_of_the_same_seeds(budget: tuple[Path, dict[str, Any]], tmp_path: Path) -> None:
    """The follower acts on the paper variant: its own frames score exactly as eval's synthetic paper-stack run."""
    options = EvalOptions(perception="synthetic", scenario="close", episodes=1, seed=3, out=str(tmp_path),
                          set=["episode.duration_s=2", "perception.shape_refinement=none",
                               "perception.bone_bias_correction=none"], quiet=True)  # fmt: skip
    perception = evaluate(options, "test")["summary"]["perception"]
    paper = budget[1]["own_frames"]["paper"]
    assert paper["measured_frames"] == perception["measured_frames"]
    for band in BANDS:
        assert paper[band] == perception[band]


def test_true_2d_stack_gets_noise_free_joints() -> None:
    scenario = make_scenario("close", {"episode.duration_s": "2"})
    perception = BudgetPerception(["paper", "true_2d"])
    env = gym.make("diverfollow/Follow-v0", perception=perception, scenario=scenario)
    try:
        env.reset(seed=0)
        world = env.unwrapped.world  # type: ignore[attr-defined]
        checked = 0
        for _ in range(8):
            _, _, _, _, info = env.step(np.zeros(4))
            noise_free = perception.stacks["true_2d"].last_detection
            if not info["camera_frame"] or noise_free is None:
                continue
            truth = world.diver_keypoints_2d()
            found = np.all(np.isfinite(noise_free), axis=1)
            np.testing.assert_array_equal(noise_free[found], truth.pixels[found])
            assert np.all(found[truth.in_image & ~truth.occluded])  # only occluded joints may go missing
            assert not np.any(found[~truth.in_image])
            noisy = perception.stacks["paper"].last_detection
            assert (
                noisy is not None and np.abs(noisy[found] - truth.pixels[found])[np.isfinite(noisy[found])].max() > 0.1
            )
            checked += 1
        assert checked >= 3
    finally:
        env.close()


def test_with_bone_lengths_takes_the_reference_lengths_and_keeps_directions() -> None:
    rng = np.random.default_rng(0)
    lifted, reference = rng.normal(size=(16, 3)), rng.normal(size=(16, 3))
    fitted = with_bone_lengths(lifted, reference)
    for child, parent in enumerate(PARENTS):
        if parent < 0:
            np.testing.assert_array_equal(fitted[child], lifted[child])
            continue
        bone, lifted_bone = fitted[child] - fitted[parent], lifted[child] - lifted[parent]
        assert np.linalg.norm(bone) == pytest.approx(np.linalg.norm(reference[child] - reference[parent]))
        np.testing.assert_allclose(bone / np.linalg.norm(bone), lifted_bone / np.linalg.norm(lifted_bone), atol=1e-12)
    with pytest.raises(ValueError, match="reference_joints"):
        with_bone_lengths(lifted, reference[:15])


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--episodes", "0"], "error: --episodes must be at least 1, got 0"),
        (["--variants", "paper,true_4d"], "error: --variants must name variants from"),
        (["--scenario", "close,deep"], "error: --scenario must be presets from"),
        (["--episode-s", "-1"], "error: --episode-s must be >= 0"),
        (["--set", "episode.duration_s"], "error: --set expects key=value"),
    ],
)
def test_bad_options_give_one_error_line(args: list[str], message: str, tmp_path: Path) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main([*args, "--out", str(tmp_path)])
    text = str(exit_info.value.code)
    assert text.startswith(message) and "\n" not in text
