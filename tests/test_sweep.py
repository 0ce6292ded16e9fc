"""python -m diverfollow.sweep: bad sweeps refused before Ray starts; the table the same for 1 and 2 workers;
resumable (a rerun runs nothing, a lost cell file is rerun, the table is unchanged); failed cells retried
and reported; another sweep refused in a finished sweep's folder; the report's plots and HTML page."""

from __future__ import annotations

import json
import os
import socket
import sys
from pathlib import Path

import pytest

pytest.importorskip("ray")
pytest.importorskip("pandas")
pytest.importorskip("pyarrow")

import pandas as pd
import ray

from diverfollow import sweep
from diverfollow.sweep_cell import Cell

#: Two cells of one 2-s episode each (20 control steps): the cheapest real sweep.
TINY = ["--perception", "oracle,noise", "--episodes", "1", "--set", "episode.duration_s=2", "--scenario", "close",
        "--quiet"]  # fmt: skip


@pytest.fixture(scope="module")
def local_ray():
    """One local Ray for the module's sweeps (a sweep uses the Ray its process already has)."""
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False, logging_level="WARNING")
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])  # the test runners travel to the workers
    yield
    ray.shutdown()


def _options(out: Path, *extra: str) -> sweep.SweepOptions:
    return sweep.parse_sweep_options([*TINY, "--out", str(out), *extra])


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--grid", "water.turbidty=0.1,0.5"], "--grid water.turbidty: unknown scenario key 'water.turbidty'"),
        (["--grid", "water.turbidity=0.1,1.5"], "--grid water.turbidity: water.turbidity must be in [0, 1], got '1.5'"),
        (["--grid", "water.turbidity"], "--grid expects key=v1,v2,..., got 'water.turbidity'"),
        (["--grid", "water.turbidity=0.5,0.50"], "--grid water.turbidity names a value twice"),
        (["--grid", "water.turbidity=0.1", "--random", "water.turbidity=0:1", "--samples", "2"],
         "water.turbidity is swept twice"),
        (["--grid", "water.turbidity=0.1,0.2", "--set", "water.turbidity=0.3"], "both swept and fixed by --set"),
        (["--random", "water.turbidity=0.5", "--samples", "2"],
         "--random expects key=lo:hi, got 'water.turbidity=0.5'"),
        (["--random", "water.turbidity=0.5:0.1", "--samples", "2"], "lo must be below hi"),
        (["--random", "water.jerlov_type=I:3C", "--samples", "2"], "draws need a numeric key"),
        (["--random", "water.turbidity=0:1"], "--random needs --samples N"),
        (["--samples", "3"], "--samples applies to --random factors"),
        (["--perception", "oracle,sonar"], "--perception must be from {oracle, noise, synthetic, full}, got 'sonar'"),
        (["--perception", "noise,noise"], "--perception names one twice"),
        (["--scenario", "close,deep"], "--scenario must be presets from"),
        (["--episodes", "0"], "--episodes must be at least 1, got 0"),
        (["--retries", "-1"], "--retries must be at least 0"),
        (["--grid", "diver.depth_min_m=4,15", "--grid", "diver.depth_max_m=10,20"],
         "cell noise/scripted/medium diver.depth_min_m=15.0 diver.depth_max_m=10.0: diver.depth_max_m (10) must be"),
        (["--set", "water.turbidity"], "--set expects key=value"),
        (["--grid", "faults.blackout_s=1,2"],
         "cell noise/scripted/medium faults.blackout_s=1.0: faults.blackout_s (1) and faults.blackout_every_s (0)"),
    ],
)
def test_a_bad_sweep_is_refused_in_one_line_before_ray_starts(args, message, tmp_path, monkeypatch):
    out = tmp_path / "sweep"
    monkeypatch.setattr(sweep, "_ray_session", None)  # calling it would fail the test
    with pytest.raises(SystemExit) as excinfo:
        sweep.main([*args, "--out", str(out), "--quiet"])
    assert str(excinfo.value).startswith("error: ") and message in str(excinfo.value)
    assert not out.exists()


def test_an_address_where_no_ray_cluster_answers_is_refused_at_once(tmp_path):
    with socket.socket() as probe:  # a loopback port that nothing listens on
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    with pytest.raises(SystemExit, match=f"error: --address '127.0.0.1:{port}': no Ray cluster answers there"):
        sweep.main([*TINY, "--out", str(tmp_path / "sweep"), "--address", f"127.0.0.1:{port}"])
    assert not (tmp_path / "sweep").exists()


def test_cells_are_the_product_of_the_factors_and_random_draws_follow_the_seed():
    options = sweep.parse_sweep_options(
        ["--grid", "water.turbidity=0.1,0.6", "--grid", "camera.width=320,640", "--random",
         "follow.standoff_m=3:6", "--samples", "3", "--perception", "noise,synthetic", "--seed", "4"]
    )  # fmt: skip
    definition = sweep.build_definition(options)
    cells = definition.cells()
    assert len(cells) == 2 * 2 * 2 * 3 and len({c.id for c in cells}) == len(cells)
    assert {type(dict(c.factors)["camera.width"]) for c in cells} == {int}
    draws = [dict(c.factors)["follow.standoff_m"] for c in cells[:3]]
    assert all(3.0 <= d <= 6.0 for d in draws) and len(set(draws)) == 3
    again = sweep.build_definition(options).cells()
    assert [c.spec() for c in again] == [c.spec() for c in cells]
    other_seed = sweep.build_definition(sweep.parse_sweep_options([*_argv_of(options), "--seed", "5"]))
    assert [dict(c.factors)["follow.standoff_m"] for c in other_seed.cells()[:3]] != draws
    # A cell's identity is its content: the same cell from a spec read back hashes the same.
    assert Cell.from_spec(json.loads(json.dumps(cells[5].spec()))).id == cells[5].id


def test_keys_consistent_only_together_can_be_swept_together():
    # Each value alone is checked by its key; the blackout length and spacing only make sense as a pair.
    options = sweep.parse_sweep_options(["--grid", "faults.blackout_every_s=15", "--grid", "faults.blackout_s=0.5,3"])
    cells = sweep.build_definition(options).cells()
    assert [dict(c.factors) for c in cells] == [
        {"faults.blackout_every_s": 15.0, "faults.blackout_s": 0.5},
        {"faults.blackout_every_s": 15.0, "faults.blackout_s": 3.0},
    ]
    assert cells[1].make_scenario().faults.blackout_s == 3.0


def _argv_of(options: sweep.SweepOptions) -> list[str]:
    argv = [arg for text in options.grid for arg in ("--grid", text)]
    argv += [arg for text in options.random for arg in ("--random", text)]
    return [*argv, "--samples", str(options.samples), "--perception", options.perception]


def _table(out: Path) -> pd.DataFrame:
    return pd.read_parquet(out / "episodes.parquet")


@pytest.mark.slow
def test_a_sweep_gives_one_table_for_any_worker_count_and_resumes(local_ray, tmp_path):
    one, two = tmp_path / "one", tmp_path / "two"
    sweep.run_sweep(_options(two, "--workers", "2"), "test")  # first: both workers load the stack at once
    first = sweep.run_sweep(_options(one, "--workers", "1"), "test")
    table = _table(one)
    assert first["runs"][-1]["cells_run"] == 2 and first["runs"][-1]["workers"] == 1
    assert list(table["perception"]) == ["oracle", "noise"] and set(table["status"]) == {"ok"}
    assert list(table.columns[:6]) == ["task", "perception", "policy", "scenario", "seed", "episode"]
    assert (table["steps"] == 20).all() and table["range_error_rms_m"].notna().all()
    assert (two / "episodes.csv").read_bytes() == (one / "episodes.csv").read_bytes()
    pd.testing.assert_frame_equal(_table(two), table)

    rerun = sweep.run_sweep(_options(one, "--workers", "1"), "test")
    assert rerun["runs"][-1]["cells_run"] == 0 and rerun["runs"][-1]["cells_reused"] == 2
    assert rerun["runs"][-1]["workers"] is None  # no cell to run: Ray was not asked
    pd.testing.assert_frame_equal(_table(one), table)

    lost = next((two / "cells").glob("*.json"))
    lost.unlink()
    resumed = sweep.run_sweep(_options(two, "--workers", "2"), "test")
    assert resumed["runs"][-1]["cells_run"] == 1 and len(resumed["runs"]) == 2
    assert (two / "episodes.csv").read_bytes() == (one / "episodes.csv").read_bytes()

    with pytest.raises(SystemExit, match="holds another sweep \\(it differs in episodes; made by: test\\)"):
        sweep.run_sweep(_options(one, "--episodes", "2"), "test")


def _quick_rows(spec):
    return {"rows": [{"seed": s, "episode": i, "steps": 1, "ending": "time_limit", "range_error_rms_m": 0.1 * s}
                     for i, s in enumerate(Cell.from_spec(spec).episode_seeds)], "wall_time_s": 0.0}  # fmt: skip


@pytest.mark.slow
def test_a_failing_cell_is_retried_then_reported_and_a_killed_worker_is_retried(local_ray, tmp_path, monkeypatch):
    marks = tmp_path / "marks"
    marks.mkdir()

    def runner(spec):
        attempt = len(list(marks.glob(f"{spec['perception']}-*"))) + 1
        (marks / f"{spec['perception']}-{attempt}").touch()
        if spec["perception"] == "noise":
            raise RuntimeError("the water boiled")
        if spec["perception"] == "oracle" and attempt == 1:
            os._exit(3)  # a worker that dies: no exception reaches the driver
        return _quick_rows(spec)

    out = tmp_path / "sweep"
    manifest = sweep.run_sweep(_options(out, "--retries", "1", "--workers", "2"), "test", runner=runner)
    run = manifest["runs"][-1]
    assert sorted(p.name for p in marks.iterdir()) == ["noise-1", "noise-2", "oracle-1", "oracle-2"]
    assert run["attempts"] == 4 and run["retried"] == 2 and run["failed"] == 1
    failed = manifest["cells"]["failed"]
    assert len(failed) == 1 and failed[0]["attempts"] == 2
    assert failed[0]["error"] == "RuntimeError: the water boiled"
    table = _table(out)
    assert list(table["status"]) == ["ok", "failed"]
    assert table["error"].iloc[1] == "RuntimeError: the water boiled" and pd.isna(table["range_error_rms_m"].iloc[1])

    monkeypatch.setattr(sweep, "run_cell", runner)
    with pytest.raises(SystemExit) as excinfo:  # a rerun tries the failed cell (only) again
        sweep.main([*TINY, "--out", str(out), "--retries", "0"])
    assert str(excinfo.value) == ("error: 1 of 2 cells failed after their retries (noise/scripted/close: RuntimeError: "
                                  "the water boiled); rerun the same command to try them again")
    assert sorted(p.name for p in marks.iterdir()) == ["noise-1", "noise-2", "noise-3", "oracle-1", "oracle-2"]


@pytest.mark.slow
def test_the_report_plots_each_factor_and_is_one_html_page(tmp_path):
    rows = [{"water.turbidity": t, "task": "follow", "perception": p, "policy": "scripted", "scenario": "close",
             "seed": s, "episode": s, "steps": 20, "ending": "time_limit",
             "range_error_rms_m": t + s / 10 + (p == "noise"), "cell": f"{p}{t}", "status": "ok", "error": ""}
            for t in (0.1, 0.6) for p in ("oracle", "noise") for s in range(3)]  # fmt: skip
    manifest = {"command": "python -m diverfollow.sweep <test>", "definition": {
        "grid": {"water.turbidity": [0.1, 0.6]}, "random": {}, "scenario": ["close"]},
        "cells": {"total": 4, "ok": 4, "failed": [], "missing": 0},
        "table": {"csv": "episodes.csv", "parquet": "episodes.parquet"}}  # fmt: skip
    page = sweep_report_write(tmp_path, pd.DataFrame(rows), manifest)
    text = page.read_text()
    assert (tmp_path / "plots" / "water.turbidity.png").read_bytes()[:4] == b"\x89PNG"
    assert text.count("data:image/png;base64,") == 1 and "http" not in text.replace("http-equiv", "")
    assert "<table" in text and "range_error_rms_m" in text and "&lt;test&gt;" in text
    assert "<h2>Episodes</h2><details><summary>12 of 12 rows" in text


def sweep_report_write(folder: Path, table: pd.DataFrame, manifest: dict) -> Path:
    from diverfollow.sweep_report import write_report

    return write_report(folder, table, manifest)


@pytest.mark.slow
@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--policy", "scripted,nosuch"], "error: --policy 'nosuch': ValueError: "),
        (["--task", "swim"], "error: --task must be one of {follow, station}, got 'swim'"),
    ],
)
def test_a_task_or_policy_that_cannot_be_built_stops_the_sweep_naming_it(args, message, local_ray, tmp_path):
    with pytest.raises(SystemExit) as excinfo:
        sweep.main([*TINY, "--out", str(tmp_path / "sweep"), *args])
    assert str(excinfo.value).startswith(message)
