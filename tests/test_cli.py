"""Tiny-budget smoke tests of the command-line tools."""

import json
import subprocess
import sys

import pytest

from diverfollow import bench, eval as evaluate

SUMMARY_KEYS = {"range_error_mean_m", "range_error_rms_m", "range_error_p95_m", "bearing_error_mean_deg",
                "vertical_error_rms_m", "in_view_fraction", "lost_track_events", "collisions", "control_effort"}


def test_eval_writes_report_plots_and_video(tmp_path):
    out = tmp_path / "run"
    video = tmp_path / "onboard.mp4"
    code = evaluate.main(["--episodes", "2", "--scenario", "close", "--seed", "3", "--out", str(out),
                          "--set", "episode.duration_s=2", "--plots", "--video", str(video), "--quiet"])
    assert code == 0
    report = json.loads((out / "report.json").read_text())
    assert SUMMARY_KEYS <= set(report["summary"])
    assert len(report["episodes"]) == 2 and report["episodes"][1]["seed"] == 4
    assert report["scenario"]["episode"]["duration_s"] == 2.0
    assert report["summary"]["steps"] == 40
    for name in ("paths.png", "errors.png", "pose.png"):
        assert (out / name).stat().st_size > 10_000
    assert video.stat().st_size > 1_000
    assert not list(tmp_path.glob("**/.*partial*")) and not list(out.glob(".*tmp"))


def test_eval_is_deterministic(tmp_path):
    reports = []
    for name in ("a", "b"):
        evaluate.main(["--episodes", "1", "--out", str(tmp_path / name), "--set", "episode.duration_s=3", "--quiet"])
        reports.append(json.loads((tmp_path / name / "report.json").read_text())["episodes"])
    assert reports[0] == reports[1]


@pytest.mark.parametrize("args, message", [
    (["--set", "diver.height_m=3"], "diver.height_m must be in [1.55, 1.95], got '3'"),
    (["--set", "nonsense"], "--set expects key=value"),
    (["--set", "diver.wings=2"], "unknown scenario key 'diver.wings'"),
    (["--episodes", "0"], "--episodes must be at least 1, got 0"),
    (["--video", "clip.avi"], "--video must name an .mp4 file, got 'clip.avi'"),
])
def test_eval_rejects_bad_settings_clearly(args, message, tmp_path):
    with pytest.raises(SystemExit) as exit_info:
        evaluate.main(args + ["--out", str(tmp_path)])
    assert message in str(exit_info.value)
    assert not (tmp_path / "report.json").exists()


def test_eval_help_lists_scenario_keys():
    result = subprocess.run([sys.executable, "-m", "diverfollow.eval", "--help"], capture_output=True, text=True)
    assert result.returncode == 0 and "follow.standoff_m" in result.stdout


def test_bench_prints_and_writes_figures(tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert bench.main(["--steps", "50", "--render-steps", "3", "--repeats", "1", "--cores", "0", "--lifter-frames", "3",
                       "--out", str(out)]) == 0
    figures = json.loads(out.read_text())
    assert set(figures["env_steps_per_s"]) == {"oracle", "oracle_render", "synthetic", "noise"}
    assert figures["render_fps"] > 0 and figures["env_steps_per_s"]["oracle"] > 0
    assert set(figures["lifter_ms_per_frame"]) == {"stream", "window"}
    assert "render_fps" in capsys.readouterr().out


def test_lost_track_events_count_gaps_longer_than_the_threshold_once():
    import numpy as np

    t = np.arange(60) * 0.1  # 10 Hz
    fresh = np.ones(60, dtype=bool)
    fresh[:5] = False  # before the first fix: not a loss
    fresh[[10, 20, 21, 30, 31, 32]] = False  # short gaps the filter bridges (≤ 0.5 s)
    assert evaluate.lost_track_events(fresh, t) == 0
    fresh[40:52] = False  # 1.2 s without a fresh estimate: one loss, not several
    assert evaluate.lost_track_events(fresh, t) == 1
    fresh[54:] = False  # lost again until the end (0.6 s)
    assert evaluate.lost_track_events(fresh, t) == 2
    with pytest.raises(ValueError, match="one shape"):
        evaluate.lost_track_events(fresh, t[:10])


def test_a_slower_camera_is_not_counted_as_lost_track(tmp_path):
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # also: held estimates must not share objects between infos
        evaluate.main(["--episodes", "1", "--out", str(tmp_path), "--set", "episode.duration_s=5",
                       "--set", "camera.rate_hz=5", "--quiet"])
    summary = json.loads((tmp_path / "report.json").read_text())["summary"]
    assert summary["lost_track_events"] == 0 and summary["in_view_fraction"] == 1.0


def test_eval_scores_synthetic_perception_per_band_and_fits_the_noise_model(tmp_path):
    from diverfollow.perception.error_model import PerceptionErrorModel

    model = tmp_path / "error_model.json"
    code = evaluate.main(["--perception", "synthetic", "--scenario", "close,medium", "--episodes", "1", "--quiet",
                          "--set", "episode.duration_s=8", "--out", str(tmp_path / "run"),
                          "--fit-error-model", str(model)])  # fmt: skip
    assert code == 0
    report = json.loads((tmp_path / "run" / "report.json").read_text())
    perception = report["summary"]["perception"]
    assert set(perception) >= {"close", "medium", "long", "overall", "coverage", "frames", "measured_frames"}
    assert perception["long"]["trans_err_cm"] is None  # no frames in that band: null, not NaN
    assert perception["overall"]["trans_err_cm"] > 0 and 0 < perception["coverage"] <= 1
    assert set(report["summary"]["by_scenario"]) == {"close", "medium"}
    assert [row["scenario"] for row in report["episodes"]] == ["close", "medium"]
    fitted = PerceptionErrorModel.load(model)
    assert fitted.source["scenarios"] == ["close", "medium"]
    assert "python -m diverfollow.eval" in model.with_suffix(".md").read_text()


@pytest.mark.parametrize("args, message", [
    (["--fit-error-model", "m.json"], "--fit-error-model needs --perception synthetic"),
    (["--perception", "synthetic", "--fit-error-model", "m.txt"], "must name a .json file"),
    (["--lifter-weights", "w.pt"], "--lifter-weights applies to --perception synthetic only"),
    (["--shape-3d", "true"], "--shape-3d applies to --perception synthetic only"),
    (["--perception", "noise", "--pnp-2d", "detector"], "--pnp-2d applies to --perception synthetic only"),
    (["--scenario", "close,atlantis"], "--scenario must be presets from"),
    (["--perception", "full"], "not available yet"),
    (["--perception", "synthetic", "--lifter-weights", "missing.pt"], "missing.pt"),
])
def test_eval_rejects_bad_perception_settings_clearly(args, message, tmp_path):
    with pytest.raises(SystemExit) as exit_info:
        evaluate.main(args + ["--out", str(tmp_path), "--episodes", "1", "--quiet"])
    assert message in str(exit_info.value)
    assert not (tmp_path / "report.json").exists()
