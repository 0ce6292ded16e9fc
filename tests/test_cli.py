"""Tiny-budget smoke tests of the command-line tools."""

import json
import subprocess
import sys

import pytest

from diverfollow import bench, scoring
from diverfollow import eval as evaluate

SUMMARY_KEYS = {
    "range_error_mean_m",
    "range_error_rms_m",
    "range_error_p95_m",
    "bearing_error_mean_deg",
    "vertical_error_rms_m",
    "in_view_fraction",
    "lost_track_events",
    "collisions",
    "control_effort",
}


@pytest.mark.gl
@pytest.mark.slow
def test_eval_writes_report_plots_and_video(tmp_path):
    out = tmp_path / "run"
    video = tmp_path / "onboard.mp4"
    argv = ["--episodes", "2", "--scenario", "close", "--seed", "3", "--set", "episode.duration_s=2", "--plots"]
    code = evaluate.main([*argv, "--quiet", "--out", str(out), "--video", str(video)])
    assert code == 0
    report = json.loads((out / "report.json").read_text())
    assert set(report["summary"]) >= SUMMARY_KEYS
    assert len(report["episodes"]) == 2
    assert report["episodes"][1]["seed"] == 4
    assert report["scenario"]["episode"]["duration_s"] == 2.0
    assert report["summary"]["steps"] == 40
    for name in ("paths.png", "errors.png", "pose.png"):
        assert (out / name).stat().st_size > 10_000
    assert video.stat().st_size > 1_000
    assert not list(tmp_path.glob("**/.*partial*"))
    assert not list(out.glob(".*tmp"))


def test_eval_is_deterministic(tmp_path):
    reports = []
    for name in ("a", "b"):
        evaluate.main(["--episodes", "1", "--out", str(tmp_path / name), "--set", "episode.duration_s=3", "--quiet"])
        reports.append(json.loads((tmp_path / name / "report.json").read_text())["episodes"])
    assert reports[0] == reports[1]


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--set", "diver.height_m=3"], "diver.height_m must be in [1.55, 1.95], got '3'"),
        (["--set", "nonsense"], "--set expects key=value"),
        (["--set", "diver.wings=2"], "unknown scenario key 'diver.wings'"),
        (["--episodes", "0"], "--episodes must be at least 1, got 0"),
        (["--video", "clip.avi"], "--video must name an .mp4 file, got 'clip.avi'"),
    ],
)
def test_eval_rejects_bad_settings_clearly(args, message, tmp_path):
    with pytest.raises(SystemExit) as exit_info:
        evaluate.main(args + ["--out", str(tmp_path)])
    assert message in str(exit_info.value)
    assert not (tmp_path / "report.json").exists()


@pytest.mark.slow
@pytest.mark.slow
def test_eval_help_as_a_user_runs_it_lists_scenario_keys():
    result = subprocess.run([sys.executable, "-m", "diverfollow.eval", "--help"], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert result.stdout.startswith("usage: python -m diverfollow.eval ")
    assert "follow.standoff_m" in result.stdout


@pytest.mark.gl
@pytest.mark.slow
def test_bench_prints_and_writes_figures(tmp_path, capsys):
    out = tmp_path / "bench.json"
    argv = ["--steps", "25", "--rounds", "2", "--render-steps", "3", "--repeats", "1", "--cores", "0"]
    assert bench.main([*argv, "--lifter-frames", "3", "--out", str(out)]) == 0
    figures = json.loads(out.read_text())
    full = set() if "full_unavailable" in figures else {"full"}  # the full mode needs shipped detector weights
    assert set(figures["env_steps_per_s"]) == {"oracle", "oracle_render", "synthetic", "noise"} | full
    assert figures["render_fps"] > 0
    assert figures["env_steps_per_s"]["oracle"] > 0
    assert set(figures["env_steps_per_s_cpu"]) == {"oracle", "noise", "synthetic"}  # the interleaved modes
    assert set(figures["ratio_to_oracle"]) == {"noise", "synthetic"}
    for ratio in figures["ratio_to_oracle"].values():
        assert set(ratio) == {"wall", "cpu"}
        assert all(0 < value < float("inf") for value in ratio.values())
    assert all(len(clocks["cpu"]) == 2 for clocks in figures["round_steps_per_s"].values())
    assert len(figures["machine"]["load_average"]["start"]) == 3
    assert set(figures["lifter_ms_per_frame"]) == {"stream", "window"}
    assert "render_fps" in capsys.readouterr().out


def test_lost_track_events_count_gaps_longer_than_the_threshold_once():
    import numpy as np

    t = np.arange(60) * 0.1  # 10 Hz
    fresh = np.ones(60, dtype=bool)
    fresh[:5] = False  # before the first fix: not a loss
    fresh[[10, 20, 21, 30, 31, 32]] = False  # short gaps the filter bridges (≤ 0.5 s)
    assert scoring.lost_track_events(fresh, t) == 0
    fresh[40:52] = False  # 1.2 s without a fresh estimate: one loss, not several
    assert scoring.lost_track_events(fresh, t) == 1
    fresh[54:] = False  # lost again until the end (0.6 s)
    assert scoring.lost_track_events(fresh, t) == 2
    with pytest.raises(ValueError, match="one shape"):
        scoring.lost_track_events(fresh, t[:10])


def test_a_slower_camera_is_not_counted_as_lost_track(tmp_path):
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # also: held estimates must not share objects between infos
        argv = ["--episodes", "1", "--set", "episode.duration_s=5", "--set", "camera.rate_hz=5", "--quiet"]
        evaluate.main([*argv, "--out", str(tmp_path)])
    summary = json.loads((tmp_path / "report.json").read_text())["summary"]
    assert summary["lost_track_events"] == 0
    assert summary["in_view_fraction"] == 1.0


@pytest.mark.slow
def test_eval_scores_synthetic_perception_per_band_and_fits_the_noise_model(tmp_path):
    from diverfollow.perception.error_model import PerceptionErrorModel

    model = tmp_path / "error_model.json"
    code = evaluate.main(["--perception", "synthetic", "--scenario", "close,medium", "--episodes", "1", "--quiet",
                          "--set", "episode.duration_s=15", "--out", str(tmp_path / "run"),
                          "--fit-error-model", str(model)])  # fmt: skip
    assert code == 0
    report = json.loads((tmp_path / "run" / "report.json").read_text())
    perception = report["summary"]["perception"]
    assert set(perception) >= {"close", "medium", "long", "overall", "coverage", "frames", "measured_frames"}
    assert perception["long"]["trans_err_cm"] is None  # no frames in that band: null, not NaN
    assert perception["overall"]["trans_err_cm"] > 0
    assert 0 < perception["coverage"] <= 1
    assert set(report["summary"]["by_scenario"]) == {"close", "medium"}
    assert [row["scenario"] for row in report["episodes"]] == ["close", "medium"]
    fitted = PerceptionErrorModel.load(model)
    assert fitted.source["scenarios"] == ["close", "medium"]
    assert "python -m diverfollow.eval" in model.with_suffix(".md").read_text()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--fit-error-model", "m.json"], "--fit-error-model needs --perception synthetic"),
        (["--perception", "synthetic", "--fit-error-model", "m.txt"], "must name a .json file"),
        (["--lifter-weights", "w.pt"], "--lifter-weights applies to --perception synthetic or full only"),
        (["--shape-3d", "true"], "--shape-3d applies to --perception synthetic only"),
        (["--perception", "noise", "--pnp-2d", "detector"], "--pnp-2d applies to --perception synthetic only"),
        (["--scenario", "close,atlantis"], "--scenario must be presets from"),
        (["--perception", "full", "--detector-weights", "missing.pt"], "missing.pt"),
        (["--detector-onnx", "d.onnx"], "--detector-onnx applies to --perception full only"),
        (["--perception", "synthetic", "--lifter-weights", "missing.pt"], "missing.pt"),
    ],
)
def test_eval_rejects_bad_perception_settings_clearly(args, message, tmp_path):
    with pytest.raises(SystemExit) as exit_info:
        evaluate.main(args + ["--out", str(tmp_path), "--episodes", "1", "--quiet"])
    assert message in str(exit_info.value)
    assert not (tmp_path / "report.json").exists()


# ---------------------------------------------------------------- output paths, weights, help


#: One 1-s episode on the close preset, no progress bar.
_SHORT_CLOSE_RUN = ["--episodes", "1", "--scenario", "close", "--set", "episode.duration_s=1", "--quiet"]


def _no_episode(*args, **kwargs):
    raise AssertionError("an episode ran before the output paths were checked")


@pytest.mark.parametrize(("args", "message"), [
    (["--out", "{file}"], "--out must be a folder, got '{file}', which is an existing file"),
    (["--out", "{file}/run"], "--out '{file}/run' cannot be created: '{file}' is a file, not a folder"),
    (["--out", "/proc/diverfollow-run"], "--out '/proc/diverfollow-run' is not writable"),
    (["--video", "/proc/onboard.mp4"], "--video '/proc/onboard.mp4' is not writable"),
    (["--video", "{dir}.mp4"], "--video must be a file path, got '{dir}.mp4', which is a folder"),
    (["--perception", "synthetic", "--fit-error-model", "/proc/model.json"],
     "--fit-error-model '/proc/model.json' is not writable"),
])  # fmt: skip
def test_eval_refuses_bad_output_paths_before_the_first_episode(args, message, tmp_path, monkeypatch):
    monkeypatch.setattr(evaluate, "run_episode", _no_episode)
    existing = tmp_path / "existing.txt"
    existing.write_text("keep me")
    (tmp_path / "folder.mp4").mkdir()
    fill = {"file": str(existing), "dir": str(tmp_path / "folder")}
    argv = [a.format(**fill) for a in args]
    if "--out" not in argv:
        argv += ["--out", str(tmp_path / "run")]
    with pytest.raises(SystemExit) as exit_info:
        evaluate.main(argv + ["--episodes", "1", "--quiet"])
    text = str(exit_info.value)
    assert text.startswith("error: ")
    assert message.format(**fill) in text
    assert "\n" not in text
    assert existing.read_text() == "keep me"
    assert not list(tmp_path.glob("**/.write-probe-*"))


def test_bench_and_ablation_refuse_bad_output_paths_before_any_work(tmp_path, monkeypatch):
    from diverfollow import ablation

    existing = tmp_path / "existing.txt"
    existing.write_text("keep me")
    monkeypatch.setattr(bench, "run", _no_episode)
    with pytest.raises(SystemExit, match=r"error: --out '/proc/bench.json' is not writable"):
        bench.main(["--out", "/proc/bench.json"])
    monkeypatch.setattr(ablation, "run_arm", _no_episode)
    with pytest.raises(SystemExit, match="error: --out must be a folder, got .*existing.txt'"):
        ablation.main(["--out", str(existing)])


@pytest.mark.gl
def test_files_a_run_writes_get_the_umask_mode(tmp_path):
    import os
    import stat

    previous = os.umask(0o027)  # neither mkstemp's 0600 nor a hard-coded 0644
    try:
        argv = [*_SHORT_CLOSE_RUN, "--plots", "--out", str(tmp_path / "run"), "--video", str(tmp_path / "v.mp4")]
        assert evaluate.main(argv) == 0
    finally:
        os.umask(previous)
    for path in [tmp_path / "run" / name for name in ("report.json", "paths.png", "errors.png", "pose.png")] + [
        tmp_path / "v.mp4"
    ]:
        assert stat.S_IMODE(path.stat().st_mode) == 0o640, path


@pytest.mark.gl
def test_a_failed_run_leaves_no_partial_video(tmp_path, monkeypatch):
    from diverfollow.policies.scripted import ScriptedFollower

    class FailingPolicy:
        def __init__(self, scenario):
            self.inner, self.steps = ScriptedFollower.from_scenario(scenario), 0

        def reset(self):
            self.inner.reset()

        def __call__(self, observation):
            self.steps += 1
            if self.steps > 5:
                raise ValueError("policy gave up")
            return self.inner(observation)

    monkeypatch.setattr(evaluate, "make_policy", lambda options, scenario: FailingPolicy(scenario))
    with pytest.raises(SystemExit, match="error: policy gave up"):
        evaluate.main([*_SHORT_CLOSE_RUN, "--out", str(tmp_path / "run"), "--video", str(tmp_path / "v.mp4")])
    assert not [path for path in tmp_path.rglob("*") if path.suffix == ".mp4"]  # neither the video nor its partial
    assert not (tmp_path / "run" / "report.json").exists()


@pytest.fixture
def bad_weights(tmp_path):
    from diverfollow.perception.pipeline import DEFAULT_LIFTER_WEIGHTS

    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a torch file\n")
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(DEFAULT_LIFTER_WEIGHTS.read_bytes()[:4096])
    return {"garbage": garbage, "truncated": truncated, "missing": tmp_path / "missing.pt"}


@pytest.mark.parametrize("kind", ["garbage", "truncated", "missing"])
def test_eval_tells_a_bad_weights_file_in_one_line(kind, bad_weights, tmp_path):
    path = bad_weights[kind]
    with pytest.raises(SystemExit) as exit_info:
        evaluate.main(
            [
                "--perception",
                "synthetic",
                "--lifter-weights",
                str(path),
                "--episodes",
                "1",
                "--quiet",
                "--out",
                str(tmp_path / "run"),
                "--set",
                "episode.duration_s=1",
            ]
        )
    text = str(exit_info.value)
    assert text.startswith("error: ")
    assert str(path) in text
    assert "\n" not in text
    assert "weights_only" not in text  # torch's hint is not for the user
    assert not (tmp_path / "run" / "report.json").exists()


@pytest.mark.gl
def test_bench_tells_a_bad_shipped_weights_file_in_one_line(bad_weights, monkeypatch):
    import diverfollow.perception.pipeline as pipeline

    monkeypatch.setattr(pipeline, "DEFAULT_LIFTER_WEIGHTS", bad_weights["garbage"])
    with pytest.raises(SystemExit) as exit_info:
        bench.main(["--steps", "5", "--render-steps", "1", "--repeats", "1", "--cores", "0", "--lifter-frames", "1"])
    text = str(exit_info.value)
    assert text.startswith("error: ")
    assert str(bad_weights["garbage"]) in text
    assert "\n" not in text


def test_ablation_tells_a_bad_weights_file_in_one_line(bad_weights, tmp_path, monkeypatch):
    from types import SimpleNamespace

    from diverfollow import ablation

    def train_writes_garbage(options, command):
        record = SimpleNamespace(val=SimpleNamespace(mpjpe_mm=1.0, refined_2d_px=1.0))
        return SimpleNamespace(weights_path=bad_weights["truncated"], history=[record], best_epoch=1, wall_seconds=0.0)

    monkeypatch.setattr(ablation, "train", train_writes_garbage)
    with pytest.raises(SystemExit) as exit_info:
        ablation.main(["--table", "9", "--episodes", "1", "--episode-s", "1", "--quiet", "--out", str(tmp_path / "a")])
    text = str(exit_info.value)
    assert text.startswith("error: ")
    assert str(bad_weights["truncated"]) in text
    assert "\n" not in text


@pytest.mark.parametrize(
    "module", ["diverfollow.eval", "diverfollow.bench", "diverfollow.ablation", "diverfollow.calibrate_detector"]
)
def test_help_reads_as_a_user_meets_it(module, capsys):
    import importlib

    with pytest.raises(SystemExit) as exited:
        importlib.import_module(module).main(["--help"])
    assert exited.value.code == 0
    text = capsys.readouterr().out
    assert text.startswith(f"usage: python -m {module} ")
    assert "(default: )" not in text
    assert "``" not in text
    if module == "diverfollow.eval":
        from diverfollow.config import PRESET_NAMES

        scenario_help = text.split("\n  --scenario SCENARIO", 1)[1].split("\n  --", 1)[0]
        assert all(name in scenario_help for name in PRESET_NAMES)


def test_a_boolean_option_that_defaults_to_true_can_be_switched_off():
    from dataclasses import dataclass

    from diverfollow.cli import option, parse_options

    @dataclass
    class Options:
        shade: bool = option(True, "shade the frames")
        quiet: bool = option(False, "no progress bar")
        name: str = option("", "run name")

    assert parse_options(Options, [], "test") == Options(True, False, "")
    assert parse_options(Options, ["--no-shade", "--quiet"], "test") == Options(False, True, "")
    assert parse_options(Options, ["--shade"], "test").shade is True
    with pytest.raises(SystemExit):
        parse_options(Options, ["--no-quiet"], "test")  # a flag that is off by default has no --no- form
