"""``python -m diverfollow.reacquisition``: the look-away cycles and the re-acquisition latency."""

import json

import pytest

from diverfollow.reacquisition import main, summarise


def test_oracle_reacquires_at_once_and_the_report_has_every_cycle(tmp_path, capsys):
    out = tmp_path / "reacq"
    assert main(["--perception", "oracle", "--episodes", "1", "--settle-s", "2", "--away-s", "1.5",
                 "--set", "episode.duration_s=16", "--out", str(out), "--quiet"]) == 0  # fmt: skip
    report = json.loads((out / "report.json").read_text())
    cycles = report["modes"]["oracle"]["cycles"]
    assert len(cycles) >= 2  # 16 s holds two follow / look-away / turn-back cycles at least
    for cycle in cycles:
        assert cycle["latency_s"] == pytest.approx(0.0, abs=1e-9)  # the oracle measures the frame it sees the diver
        assert cycle["accurate_latency_s"] == pytest.approx(0.0, abs=1e-9)
    summary = report["modes"]["oracle"]["summary"]
    assert summary["valid"]["within_target"] == 1.0 and summary["valid"]["misses"] == 0
    assert "| oracle | valid estimate |" in capsys.readouterr().out


def test_summary_counts_misses_and_latencies():
    cycles = [{"latency_s": 0.2, "accurate_latency_s": 1.5}, {"latency_s": None, "accurate_latency_s": None},
              {"latency_s": 0.6, "accurate_latency_s": 0.6}]  # fmt: skip
    summary = summarise(cycles)
    assert summary["cycles"] == 3
    assert summary["valid"]["reacquired"] == 2 and summary["valid"]["misses"] == 1
    assert summary["valid"]["median_s"] == pytest.approx(0.4) and summary["valid"]["max_s"] == pytest.approx(0.6)
    assert summary["valid"]["within_target"] == pytest.approx(2 / 3)
    assert summary["accurate"]["within_target"] == pytest.approx(1 / 3)
    assert summarise([])["valid"]["within_target"] is None


def test_an_unknown_drive_is_refused_by_the_parser(tmp_path, capsys):
    with pytest.raises(SystemExit):
        main(["--drive", "autopilot", "--out", str(tmp_path / "x")])
    assert "invalid choice: 'autopilot'" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--perception", "psychic"], "error: --perception must name modes from"),
        (["--away-s", "0"], "error: --away-s must be a positive number of seconds"),
        (["--episodes", "0"], "error: --episodes must be at least 1"),
        (["--set", "water.turbidity=9"], "error: water.turbidity"),
    ],
)
def test_bad_options_are_refused_with_one_line(tmp_path, args, message):
    with pytest.raises(SystemExit) as exit_info:
        main([*args, "--out", str(tmp_path / "x")])
    text = str(exit_info.value.code)
    assert text.startswith(message) and "\n" not in text, text


def test_the_turn_back_settles_on_the_diver_instead_of_swinging_him_across_the_image():
    import gymnasium as gym
    import numpy as np

    from diverfollow.config import make_scenario
    from diverfollow.policies.scripted import FollowGains
    from diverfollow.reacquisition import _turn_towards

    env = gym.make("diverfollow/Follow-v0", perception="oracle", scenario=make_scenario("medium", {}))
    try:
        observation, info = env.reset(seed=2)
        while abs(info["bearing_rad"]) < np.radians(35.0):  # look away until the diver is at the image's edge
            observation, *_, info = env.step(np.array([0.0, 0.0, 0.0, 1.0], dtype=np.float32))
        start = np.sign(info["bearing_rad"])
        bearings = []
        for _ in range(30):  # 3 s of the harness's turn back
            turn = _turn_towards(info["bearing_rad"], observation, FollowGains())
            observation, *_, info = env.step(np.array([0.0, 0.0, 0.0, turn], dtype=np.float32))
            bearings.append(np.degrees(info["bearing_rad"]) * start)
    finally:
        env.close()
    bearings = np.array(bearings)
    # A P-only loop (full rate beyond 0.3 rad) swung the diver between -17 and +17 deg, 18 deg a frame.
    assert bearings.min() > -5.0, bearings  # no overshoot past the centre
    assert np.abs(np.diff(bearings[10:])).max() < 4.0, bearings  # after 1 s the image holds still
    assert np.abs(bearings[10:]).max() < 20.0, bearings  # with the diver well inside the +-40 deg view


def test_ten_camera_frames_read_one_second_and_meet_the_target():
    from diverfollow.reacquisition import TARGET_S, _elapsed

    clock = []
    time_s = 0.0
    for _ in range(362):  # the env's clock adds up its 0.1 s steps
        time_s += 0.1
        clock.append(time_s)
    start, now = clock[351], clock[361]  # 35.20000000000023 and ten frames later
    assert now - start > TARGET_S  # the raw difference would miss the target by 1e-14
    assert _elapsed(start, now) == TARGET_S
    assert summarise([{"latency_s": _elapsed(start, now), "accurate_latency_s": None}])["valid"]["within_target"] == 1.0
