"""The bench's interleaved timing of perception modes (``diverfollow.bench.interleaved_steps_per_s``)."""

from __future__ import annotations

import math
import statistics

import pytest

from diverfollow import bench


def test_modes_are_timed_in_alternating_rounds_and_ratios_are_medians_of_per_round_ratios(monkeypatch):
    order: list[str] = []
    advance = bench._Rollout.advance

    def recorded(self, steps, stage_ms=None):
        order.append(self.env.unwrapped.perception.name)
        return advance(self, steps, stage_ms)

    monkeypatch.setattr(bench._Rollout, "advance", recorded)
    figures = bench.interleaved_steps_per_s("medium", ("oracle", "noise"), rounds=3, steps=15, seed=4)

    # One untimed warm-up per mode, then the rounds: forward, reversed, forward.
    assert order == ["oracle", "noise"] + ["oracle", "noise", "noise", "oracle", "oracle", "noise"]
    per_round = figures["round_steps_per_s"]
    assert set(per_round) == {"oracle", "noise"}
    for mode, clocks in per_round.items():
        assert set(clocks) == {"wall", "cpu"}
        for clock, series in clocks.items():
            assert len(series) == 3
            assert all(math.isfinite(value) and value > 0 for value in series), (mode, clock, series)
        assert figures["env_steps_per_s"][mode] == statistics.median(clocks["wall"])
        assert figures["env_steps_per_s_cpu"][mode] == statistics.median(clocks["cpu"])
    assert set(figures["ratio_to_oracle"]) == {"noise"}  # the oracle is not compared with itself
    for clock in ("wall", "cpu"):
        ratios = [n / o for n, o in zip(per_round["noise"][clock], per_round["oracle"][clock], strict=True)]
        assert figures["ratio_to_oracle"]["noise"][clock] == pytest.approx(statistics.median(ratios), rel=1e-12)


def test_a_load_swing_cancels_within_a_round(monkeypatch):
    # Fake clocks: the machine's load multiplies both modes' times in a round alike
    # (1, 3, 1.5), while noise costs 1.25, 1.0 and 2.0 times the oracle. The ratio is the
    # median of the per-round ratios (0.8, 1.0, 0.5) -> 0.8; the ratio of the two medians
    # of steps/s would be 0.5.
    load = [1.0, 3.0, 1.5]
    cost = {"oracle": [1.0, 1.0, 1.0], "noise": [1.25, 1.0, 2.0]}
    calls = {"oracle": -1, "noise": -1}  # the first call of each is the warm-up

    def fake(self, steps, stage_ms=None):
        mode = self.env.unwrapped.perception.name
        r = calls[mode]
        calls[mode] += 1
        seconds = steps * (1.0 if r < 0 else load[r] * cost[mode][r])
        return seconds, seconds / 2  # CPU time: half the wall time

    monkeypatch.setattr(bench._Rollout, "advance", fake)
    figures = bench.interleaved_steps_per_s("medium", ("oracle", "noise"), rounds=3, steps=5)
    assert figures["ratio_to_oracle"]["noise"] == pytest.approx({"wall": 0.8, "cpu": 0.8}, rel=1e-12)
    assert figures["env_steps_per_s"] == pytest.approx({"oracle": 1 / 1.5, "noise": 1 / 3.0}, rel=1e-12)
    assert figures["env_steps_per_s_cpu"] == pytest.approx({"oracle": 2 / 1.5, "noise": 2 / 3.0}, rel=1e-12)


@pytest.mark.parametrize(
    ("modes", "rounds", "steps", "message"),
    [
        (("noise", "synthetic"), 1, 1, "including 'oracle'"),
        (("oracle", "oracle"), 1, 1, "distinct"),
        (("oracle", "noise"), 0, 1, "rounds must be at least 1, got 0"),
        (("oracle", "noise"), 1, 0, "steps must be at least 1, got 0"),
    ],
)
def test_interleaved_timing_refuses_bad_arguments_by_name(modes, rounds, steps, message):
    with pytest.raises(ValueError, match=message):
        bench.interleaved_steps_per_s("medium", modes, rounds=rounds, steps=steps)


def test_bench_cli_refuses_zero_rounds_in_one_line():
    with pytest.raises(SystemExit, match=r"^error: --rounds must be at least 1, got 0$"):
        bench.main(["--rounds", "0"])


def test_detector_engines_are_timed_alternately_and_both_reported():
    figures = bench.detector_ms_by_engine(calls=3)
    assert set(figures) == {"onnxruntime", "torch"}
    assert all(math.isfinite(ms) and ms > 0 for ms in figures.values())
