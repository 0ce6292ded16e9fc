"""``python -m diverfollow.sweep``: robustness sweeps over scenario keys, perception modes and policies, on Ray.

A sweep crosses its factors, ``--grid key=v1,v2,...`` (every value) and ``--random
key=lo:hi`` (``--samples`` uniform draws seeded by ``--seed``, the same draws for every
grid point), with the ``--perception``, ``--policy`` and ``--scenario`` lists; each
combination is a cell of ``--episodes`` episodes (:mod:`diverfollow.sweep_cell`; episode
``i`` of every cell is seeded ``--seed + i``) of the ``--task`` (``follow`` or ``station``,
as ``python -m diverfollow.eval`` scores them, with its policy and perception names). Any
scenario key can be a factor, the ``faults.*`` keys included; keys and values are checked
before Ray starts, the task and each policy in a worker beside the first cells.

The cells run as Ray tasks: on a local Ray started for the sweep by default (``--workers``
at once, default the cores), or on an existing cluster with ``--address``. A Ray kept
running on this machine (``ray start --head``, then ``--address auto``) saves each sweep
Ray's own start and stop, 3.4 s here: for many small sweeps it is the faster way (the
8-cell benchmark sweep: 2 workers 1.65× faster than 1 on a kept Ray, 1.45–1.52× on a
fresh one). Each finished
cell is written to ``OUT/cells/<id>.json`` at once, so the sweep is resumable: a rerun of
the same sweep into the same folder runs only the cells without a result, an interrupted
one included; a cell that raises (or whose worker dies) is retried ``--retries`` times and
then reported as failed (in the table's ``status`` and ``error`` columns, in the manifest
and on the terminal; a rerun tries it again). The table is assembled from the cell files
in the sweep's order, so it is the same for any number of workers and however often the
sweep was interrupted.

Output: ``OUT/episodes.parquet`` and ``OUT/episodes.csv`` (one row per episode: a column
per factor named by its key, ``task``, ``perception``, ``policy``, ``scenario``, ``seed``,
``episode``, every figure of :func:`~diverfollow.scoring.episode_row`, ``cell``,
``status``, ``error``), ``OUT/manifest.json`` (the command, the sweep's definition, the
cells' state and one record per run); ``--plots`` adds degradation curves and one static
HTML page (:mod:`diverfollow.sweep_report`). Another sweep's definition is refused in a
folder that holds a sweep.
"""

from __future__ import annotations

import dataclasses
import datetime
import importlib.util
import io
import itertools
import socket
import sys
import time
import zlib
from collections import deque
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from diverfollow.cli import error_exit, option, parse_options
from diverfollow.config import (
    PRESET_NAMES,
    check_value,
    describe_keys,
    parse_scenario_names,
    parse_set_args,
)
from diverfollow.envs.perception_modes import PERCEPTION_MODES
from diverfollow.io import check_output_dir, read_json, write_atomic, write_json
from diverfollow.machine import available_cores
from diverfollow.sweep_cell import Cell, FactorValue, check_task_and_policy, run_cell

MANIFEST_FORMAT = "diverfollow.sweep/1"
CELL_FORMAT = "diverfollow.sweep_cell/1"
#: The label columns of the table, after the factors' (the figures and the status follow).
LABEL_COLUMNS: tuple[str, ...] = ("task", "perception", "policy", "scenario", "seed", "episode")
STATUS_COLUMNS: tuple[str, ...] = ("cell", "status", "error")
#: Python packages of the ``sweep`` extra (import names).
SWEEP_PACKAGES: tuple[str, ...] = ("ray", "pandas", "pyarrow")

CellRunner = Callable[[Mapping[str, Any]], dict[str, Any]]


@dataclass
class SweepOptions:
    """Options of ``python -m diverfollow.sweep``."""

    grid: list[str] = option(None, "a factor and its values, key=v1,v2,... (repeatable; any scenario key)", repeat=True)
    random: list[str] = option(
        None, "a factor drawn uniformly, key=lo:hi (repeatable; numeric keys; --samples draws)", repeat=True
    )
    samples: int = option(0, "number of draws of the --random factors (seeded by --seed)")
    task: str = option("follow", "task the cells score (as python -m diverfollow.eval --task takes it)")
    perception: str = option("noise", f"perception modes, comma-separated, from {{{', '.join(PERCEPTION_MODES)}}}")
    policy: str = option("scripted", "policies, comma-separated (any that python -m diverfollow.eval --policy takes)")
    scenario: str = option("medium", f"scenario presets, comma-separated, from {{{', '.join(PRESET_NAMES)}}}")
    episodes: int = option(2, "episodes per cell")
    seed: int = option(0, "seed of the --random draws and of the first episode of every cell (episode i: seed + i)")
    set: list[str] = option(None, "scenario override key=value for every cell (repeatable)", repeat=True)
    out: str = option("runs/sweep", "output folder: table, manifest, cell results, plots")
    workers: int = option(0, "cells run at once (0: the CPUs of the Ray cluster; a local one gets this machine's)")
    address: str = option("", "address of an existing Ray cluster (default: start a local one for the sweep)")
    retries: int = option(2, "times a failed cell is tried again before it is reported as failed")
    plots: bool = option(False, "write degradation curves (PNG) and OUT/report.html")
    quiet: bool = option(False, "no progress bar")


@dataclass(frozen=True)
class Factor:
    """A swept scenario key: its values, given (``grid``) or drawn in ``bounds`` (``random``)."""

    key: str
    kind: str
    values: tuple[FactorValue, ...]
    bounds: tuple[FactorValue, FactorValue] | None = None


@dataclass(frozen=True)
class SweepDefinition:
    """What a sweep computes (and so what a rerun into its folder must repeat exactly)."""

    task: str
    factors: tuple[Factor, ...]
    samples: int
    perceptions: tuple[str, ...]
    policies: tuple[str, ...]
    scenarios: tuple[str, ...]
    episodes: int
    seed: int
    overrides: tuple[tuple[str, FactorValue], ...]

    def to_dict(self) -> dict[str, Any]:
        return {
            "task": self.task, "grid": {f.key: list(f.values) for f in self.factors if f.kind == "grid"},
            "random": {f.key: list(f.bounds or ()) for f in self.factors if f.kind == "random"},
            "samples": self.samples, "perception": list(self.perceptions), "policy": list(self.policies),
            "scenario": list(self.scenarios), "episodes": self.episodes, "seed": self.seed,
            "set": dict(self.overrides),
        }  # fmt: skip

    @property
    def factor_keys(self) -> list[str]:
        return [f.key for f in self.factors]

    def points(self) -> list[tuple[tuple[str, FactorValue], ...]]:
        """The factor values of each cell: the grid's product, crossed with the random draws."""
        grid = [f for f in self.factors if f.kind == "grid"]
        drawn = [f for f in self.factors if f.kind == "random"]
        grid_points = list(itertools.product(*[[(f.key, v) for v in f.values] for f in grid]))
        samples = [tuple((f.key, f.values[i]) for f in drawn) for i in range(self.samples)] if drawn else [()]
        order = {key: index for index, key in enumerate(self.factor_keys)}
        return [tuple(sorted(g + s, key=lambda item: order[item[0]])) for g in grid_points for s in samples]

    def cells(self) -> list[Cell]:
        """Every cell, in the table's order: perception, policy, scenario, then the factor points."""
        return [
            Cell(self.task, scenario, perception, policy, point, self.overrides, self.episodes, self.seed)
            for perception in self.perceptions for policy in self.policies for scenario in self.scenarios
            for point in self.points()
        ]  # fmt: skip


def _canonical_value(key: str, raw: Any, flag: str) -> FactorValue:
    """``raw`` checked by the key's own validator, in the key's type (a tuple key: comma-joined).

    Only the key alone: two factors may be consistent only together (faults.blackout_s and
    faults.blackout_every_s), so each cell's whole scenario is checked once the cells exist.
    """
    try:
        value = check_value(key, raw)
    except (KeyError, ValueError) as error:
        raise ValueError(f"{flag} {key}: {error.args[0]}") from None
    return ",".join(value) if isinstance(value, tuple) else value


def _names(text: str, flag: str, allowed: tuple[str, ...] | None = None) -> tuple[str, ...]:
    names = tuple(name.strip() for name in text.split(","))
    if not all(names):
        raise ValueError(f"{flag} expects comma-separated names, got {text!r}")
    if allowed is not None:
        for name in names:
            if name not in allowed:
                raise ValueError(f"{flag} must be from {{{', '.join(allowed)}}}, got {name!r}")
    if len(set(names)) != len(names):
        raise ValueError(f"{flag} names one twice: {text!r}")
    return names


def _split_factor(text: str, flag: str, form: str) -> tuple[str, str]:
    key, sep, values = text.partition("=")
    if not sep or not key.strip() or not values.strip():
        raise ValueError(f"{flag} expects {form}, got {text!r}")
    return key.strip(), values.strip()


def _grid_factor(text: str) -> Factor:
    key, values = _split_factor(text, "--grid", "key=v1,v2,...")
    parsed = tuple(_canonical_value(key, raw.strip(), "--grid") for raw in values.split(","))
    if len(set(parsed)) != len(parsed):
        raise ValueError(f"--grid {key} names a value twice: {values!r}")
    return Factor(key, "grid", parsed)


def _random_factor(text: str, samples: int, seed: int) -> Factor:
    key, bounds = _split_factor(text, "--random", "key=lo:hi")
    lo_text, sep, hi_text = bounds.partition(":")
    if not sep:
        raise ValueError(f"--random expects key=lo:hi, got {text!r}")
    lo, hi = (_canonical_value(key, raw.strip(), "--random") for raw in (lo_text, hi_text))
    if isinstance(lo, str) or isinstance(hi, str):
        raise ValueError(f"--random {key}: draws need a numeric key, {key} takes names (sweep it with --grid)")
    if not lo < hi:
        raise ValueError(f"--random {key}: lo must be below hi, got {bounds!r}")
    # Each key draws from its own stream of --seed: adding a factor leaves the others' draws as they were.
    rng = np.random.default_rng([seed, zlib.crc32(key.encode())])
    if isinstance(lo, int) and isinstance(hi, int):
        values: tuple[FactorValue, ...] = tuple(int(v) for v in rng.integers(lo, hi, samples, endpoint=True))
    else:
        values = tuple(float(v) for v in rng.uniform(lo, hi, samples))
    return Factor(key, "random", values, (lo, hi))


def build_definition(options: SweepOptions) -> SweepDefinition:
    """The sweep of ``options``, every cell's scenario checked; ValueError/KeyError naming the option."""
    if options.episodes < 1:
        raise ValueError(f"--episodes must be at least 1, got {options.episodes}")
    if options.workers < 0:
        raise ValueError(f"--workers must be at least 1 (or 0: every CPU of the cluster), got {options.workers}")
    if options.retries < 0:
        raise ValueError(f"--retries must be at least 0, got {options.retries}")
    if options.samples < 0:
        raise ValueError(f"--samples must be at least 0, got {options.samples}")
    if options.random and options.samples == 0:
        raise ValueError("--random needs --samples N (the number of draws), N at least 1")
    if options.samples and not options.random:
        raise ValueError("--samples applies to --random factors, and none is given")
    scenarios = tuple(parse_scenario_names(options.scenario))
    perceptions = _names(options.perception, "--perception", PERCEPTION_MODES)
    policies = _names(options.policy, "--policy")
    raw_overrides = parse_set_args(options.set)
    overrides = {key: _canonical_value(key, value, "--set") for key, value in raw_overrides.items()}
    factors = [_grid_factor(text) for text in options.grid]
    factors += [_random_factor(text, options.samples, options.seed) for text in options.random]
    keys = [f.key for f in factors]
    for key in keys:
        if keys.count(key) > 1:
            raise ValueError(f"{key} is swept twice (--grid/--random): give each factor once")
        if key in overrides:
            raise ValueError(f"{key} is both swept and fixed by --set: give it one way")
    definition = SweepDefinition(
        options.task, tuple(factors), options.samples, perceptions, policies, scenarios, options.episodes, options.seed,
        tuple(overrides.items()),
    )  # fmt: skip
    for cell in definition.cells():  # values valid one by one can still clash (e.g. depth range and seafloor)
        try:
            cell.make_scenario()
        except (KeyError, ValueError) as error:
            raise ValueError(f"cell {cell.describe()}: {error.args[0]}") from None
    return definition


class SweepFolder:
    """A sweep's output folder: the manifest, the cell results and the table."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.cells_dir = path / "cells"
        self.manifest_path = path / "manifest.json"

    def claim(self, definition: SweepDefinition, command: str) -> dict[str, Any]:
        """The folder's manifest, created for ``definition``; ValueError if the folder holds something else."""
        if self.manifest_path.exists():
            manifest = read_json(self.manifest_path, "sweep manifest", MANIFEST_FORMAT)
            if manifest.get("definition") != definition.to_dict():
                theirs = manifest.get("definition") or {}
                differ = [k for k in definition.to_dict() if theirs.get(k) != definition.to_dict()[k]]
                raise ValueError(
                    f"--out {str(self.path)!r} holds another sweep (it differs in {', '.join(differ) or 'its format'}; "
                    f"made by: {manifest.get('command', '?')}); rerun that sweep, or choose another --out"
                )
            return manifest
        if self.path.is_dir() and any(self.path.iterdir()):
            raise ValueError(f"--out {str(self.path)!r} is a folder with files but no sweep in it (no manifest.json): "
                             "choose an empty or new folder")  # fmt: skip
        manifest = {"format": MANIFEST_FORMAT, "command": command, "definition": definition.to_dict(), "runs": []}
        write_json(self.manifest_path, manifest)
        return manifest

    def cell_path(self, cell: Cell) -> Path:
        return self.cells_dir / f"{cell.id}.json"

    def read_result(self, cell: Cell) -> dict[str, Any] | None:
        """The stored result of ``cell``, or None where it has none (or one that is not this cell's)."""
        path = self.cell_path(cell)
        if not path.exists():
            return None
        try:
            result = read_json(path, "sweep cell file", CELL_FORMAT)
        except ValueError:
            return None  # unreadable: the cell runs again and its file is replaced
        return result if result.get("cell") == cell.spec() else None

    def write_result(self, cell: Cell, result: dict[str, Any]) -> None:
        write_json(self.cell_path(cell), {"format": CELL_FORMAT, "id": cell.id, "cell": cell.spec(), **result})


def _error_text(error: BaseException) -> tuple[str, str]:
    """(one line, full text) of a failed Ray task: the cell's own exception where there is one."""
    cause = getattr(error, "cause", None)
    if isinstance(cause, BaseException):
        return f"{type(cause).__name__}: {cause}".splitlines()[0], str(error)
    text = str(error) or type(error).__name__
    return f"{type(error).__name__}: {text.splitlines()[0]}", text


def check_ray_address(address: str, timeout_s: float = 5.0) -> None:
    """ValueError naming ``--address`` if nothing listens at a ``host:port`` address (Ray itself waits minutes).

    Other forms Ray takes (``auto``, ``ray://host:port``) are left to Ray.
    """
    host, sep, port = address.rpartition(":")
    if not sep or "://" in address or not port.isdigit():
        return
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s):
            pass
    except OSError as error:
        reason = error.strerror or type(error).__name__
        raise ValueError(f"--address {address!r}: no Ray cluster answers there ({reason}); start one with "
                         "'ray start --head' or leave --address out for a local one") from None  # fmt: skip


@contextmanager
def _ray_session(options: SweepOptions) -> Iterator[tuple[int, bool]]:
    """A Ray to run on (this process's if it has one; else a local one, or ``--address``'s).

    Yields the window (cells at once) and whether the Ray was started here and ends with the sweep.
    """
    import logging

    import ray

    started_here = not ray.is_initialized()
    if started_here:
        settings: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False,
                                    "logging_level": logging.WARNING}  # fmt: skip
        try:
            if options.address:
                ray.init(address=options.address, **settings)
            else:
                # "local": a new Ray for this sweep, never one that `ray start` left running here.
                ray.init(address="local", num_cpus=options.workers or available_cores(), **settings)
        except (ConnectionError, RuntimeError, ValueError) as error:
            where = f"--address {options.address!r}" if options.address else "a local Ray"
            raise ValueError(f"{where}: Ray did not start ({str(error).splitlines()[0]})") from None
    try:
        yield options.workers or max(1, int(ray.cluster_resources().get("CPU", 1))), started_here
    finally:
        if started_here:
            ray.shutdown()


@dataclass
class RunCounters:
    """What one run of a sweep did (a record of the manifest's ``runs``)."""

    cells_run: int = 0
    cells_reused: int = 0
    attempts: int = 0
    retried: int = 0
    failed: int = 0
    interrupted: bool = False


def _run_cells(
    definition: SweepDefinition, pending: list[Cell], window: int, retries: int, runner: CellRunner,
    folder: SweepFolder, counters: RunCounters, progress: tqdm, ray_ends_with_sweep: bool,
) -> None:  # fmt: skip
    """Run ``pending`` as Ray tasks, at most ``window`` at once, retrying failures; write each result.

    The task is checked and each policy built once in a worker first, beside the first cells (a
    worker imports the policy stack for its cells anyway): one that cannot be built stops the
    sweep with ValueError naming it, before the cells' retries could repeat the error.
    """
    import ray

    task = ray.remote(num_cpus=1, max_retries=0)(runner)  # retried here, so that every attempt is counted
    probe = ray.remote(num_cpus=1, max_retries=0)(check_task_and_policy)
    probes = {probe.remote(pending[0].spec(), policy): policy for policy in definition.policies}
    queue: deque[Cell] = deque(pending)
    in_flight: dict[Any, Cell] = {}
    attempts: dict[str, int] = {}
    try:
        while queue or in_flight or probes:
            while queue and len(in_flight) < window:
                cell = queue.popleft()
                attempts[cell.id] = attempts.get(cell.id, 0) + 1
                counters.attempts += 1
                in_flight[task.remote(cell.spec())] = cell
            done, _ = ray.wait([*probes, *in_flight], num_returns=1)
            for ref in done:
                if ref in probes:
                    probes.pop(ref)
                    try:
                        ray.get(ref)
                    except ray.exceptions.RayError as error:
                        cause = getattr(error, "cause", None)
                        told = cause.args[0] if isinstance(cause, ValueError) else _error_text(error)[0]
                        raise ValueError(told) from None
                    continue
                cell = in_flight.pop(ref)
                try:
                    outcome = ray.get(ref)
                except ray.exceptions.RayError as error:
                    if isinstance(getattr(error, "cause", None), KeyboardInterrupt):
                        raise KeyboardInterrupt from None  # Ctrl-C reached the worker first: not the cell's failure
                    if attempts[cell.id] <= retries:
                        counters.retried += 1
                        queue.append(cell)
                        continue
                    line, text = _error_text(error)
                    folder.write_result(cell, {"status": "failed", "attempts": attempts[cell.id], "error": line,
                                               "traceback": text})  # fmt: skip
                    counters.failed += 1
                    progress.write(f"cell {cell.describe()} failed after {attempts[cell.id]} attempts: {line}")
                else:
                    result = {"status": "ok", "attempts": attempts[cell.id], **outcome}
                    folder.write_result(cell, result)
                counters.cells_run += 1
                progress.update(1)
                progress.set_postfix(failed=counters.failed, retried=counters.retried)
    except BaseException as stop:
        # A local Ray started for the sweep ends its tasks as it shuts down; ray.cancel there can
        # race a task that is just finishing and abort the driver (Ray 2.60), so only a cluster
        # that outlives the sweep is asked to cancel its tasks.
        if not ray_ends_with_sweep:
            for ref in [*probes, *in_flight]:
                ray.cancel(ref)
        counters.interrupted = isinstance(stop, KeyboardInterrupt)
        raise


def _column_type(values: list[Any]) -> str:
    present = [v for v in values if v is not None]
    if any(isinstance(v, str) for v in present):
        return "string"
    if present and all(isinstance(v, bool) for v in present):
        return "boolean"
    if present and all(isinstance(v, int) and not isinstance(v, bool) for v in present):
        return "Int64"
    return "Float64"


def assemble_table(definition: SweepDefinition, results: Mapping[str, dict[str, Any]]) -> Any:
    """The per-episode table (a pandas DataFrame, nullable dtypes) from the cells' results, in the sweep's order.

    A failed cell gives one row per episode with its labels, ``status`` ``failed``, its
    ``error`` and empty figures; a cell without a result, ``status`` ``missing``.
    """
    import pandas as pd

    rows: list[dict[str, Any]] = []
    figures: list[str] = []
    for cell in definition.cells():
        result = results.get(cell.id)
        labels = {**dict(cell.factors), "task": cell.task, "perception": cell.perception, "policy": cell.policy,
                  "scenario": cell.scenario}  # fmt: skip
        if result is not None and result["status"] == "ok":
            for row in result["rows"]:
                figures += [key for key in row if key not in figures and key not in ("seed", "episode")]
                rows.append({**labels, **row, "cell": cell.id, "status": "ok", "error": ""})
        else:
            status, error = ("failed", result["error"]) if result is not None else ("missing", "")
            for index, seed in enumerate(cell.episode_seeds):
                rows.append({**labels, "seed": seed, "episode": index, "cell": cell.id, "status": status,
                             "error": error})  # fmt: skip
    columns = [*definition.factor_keys, *LABEL_COLUMNS, *figures, *STATUS_COLUMNS]
    table = pd.DataFrame(rows, columns=columns)
    return table.astype({column: _column_type([row.get(column) for row in rows]) for column in columns})


def write_table(table: Any, folder: Path) -> tuple[Path, Path]:
    """``episodes.parquet`` and ``episodes.csv`` in ``folder``, each written atomically."""
    parquet, csv = folder / "episodes.parquet", folder / "episodes.csv"
    buffer = io.BytesIO()
    table.to_parquet(buffer, index=False)
    write_atomic(parquet, buffer.getvalue())
    write_atomic(csv, table.to_csv(index=False).encode())
    return parquet, csv


def _cells_state(definition: SweepDefinition, results: Mapping[str, dict[str, Any]]) -> dict[str, Any]:
    cells = definition.cells()
    failed = [{"id": c.id, "cell": c.describe(), "attempts": results[c.id]["attempts"], "error": results[c.id]["error"]}
              for c in cells if c.id in results and results[c.id]["status"] == "failed"]  # fmt: skip
    done = sum(1 for c in cells if c.id in results and results[c.id]["status"] == "ok")
    return {"total": len(cells), "ok": done, "failed": failed, "missing": len(cells) - done - len(failed)}


def _check_sweep_packages() -> None:
    missing = [name for name in SWEEP_PACKAGES if importlib.util.find_spec(name) is None]
    if missing:
        raise ImportError(
            f"python -m diverfollow.sweep needs {', '.join(missing)}: install the sweep extra "
            "(pip install -e '.[sweep]')"
        )


def run_sweep(options: SweepOptions, command: str, runner: CellRunner | None = None) -> dict[str, Any]:
    """Run the sweep of ``options`` into ``--out`` (the missing cells only); return the manifest written.

    ``runner`` runs one cell spec on a worker (default :func:`~diverfollow.sweep_cell.run_cell`).
    A Ray this process has already started is used as it is (and left running).
    Raises SystemExit with one line for options that cannot run; KeyboardInterrupt after
    recording the interrupted run (the finished cells are kept).
    """
    try:
        _check_sweep_packages()
        definition = build_definition(options)
        if options.address:
            check_ray_address(options.address)
        folder = SweepFolder(check_output_dir(options.out, "--out"))
        manifest = folder.claim(definition, command)
    except (KeyError, ValueError, ImportError) as error:
        raise error_exit(error) from None
    cells = definition.cells()
    results = {cell.id: result for cell in cells if (result := folder.read_result(cell)) is not None}
    pending = [cell for cell in cells if results.get(cell.id, {}).get("status") != "ok"]
    counters = RunCounters(cells_reused=len(cells) - len(pending))
    record: dict[str, Any] = {"command": command, "started_utc": datetime.datetime.now(datetime.UTC).isoformat(
        timespec="seconds"), "ray": options.address or "local", "workers": None}  # fmt: skip
    started = time.perf_counter()
    progress = tqdm(total=len(cells), initial=counters.cells_reused, desc="sweep", unit="cell", disable=options.quiet)
    try:
        if pending:
            with _ray_session(options) as (window, started_here):
                record["workers"] = window
                _run_cells(
                    definition, pending, window, options.retries, runner or run_cell, folder, counters, progress,
                    ray_ends_with_sweep=started_here and not options.address,
                )  # fmt: skip
    except ValueError as error:  # a Ray that did not start, a task or policy that cannot be built
        raise error_exit(error) from None
    finally:
        progress.close()
        results = {cell.id: result for cell in cells if (result := folder.read_result(cell)) is not None}
        record.update(dataclasses.asdict(counters), wall_time_s=time.perf_counter() - started)
        manifest["runs"] = [*manifest.get("runs", []), record]
        manifest["cells"] = _cells_state(definition, results)
        write_json(folder.manifest_path, manifest)
    table = assemble_table(definition, results)
    parquet, csv = write_table(table, folder.path)
    manifest["table"] = {"parquet": parquet.name, "csv": csv.name, "rows": len(table)}
    if options.plots:
        from diverfollow.sweep_report import write_report

        manifest["report"] = write_report(folder.path, table, manifest).name
    write_json(folder.manifest_path, manifest)
    return manifest


def parse_sweep_options(argv: list[str] | None) -> SweepOptions:
    """The options of ``argv`` (``sys.argv[1:]`` if None); argparse's exit for a bad flag."""
    return parse_options(
        SweepOptions, argv, __doc__.splitlines()[0],
        epilog="scenario keys for --grid, --random and --set:\n" + describe_keys(),
    )  # fmt: skip


def failure_message(manifest: dict[str, Any]) -> str | None:
    """The one-line error of a sweep with failed cells (the first three named), None if none failed."""
    cells = manifest["cells"]
    if not cells["failed"]:
        return None
    listed = "; ".join(f"{f['cell']}: {f['error']}" for f in cells["failed"][:3])
    return (f"error: {len(cells['failed'])} of {cells['total']} cells failed after their retries ({listed}); "
            "rerun the same command to try them again")  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    options = parse_sweep_options(argv)
    command = "python -m diverfollow.sweep " + " ".join(sys.argv[1:] if argv is None else argv)
    try:
        manifest = run_sweep(options, command)
    except KeyboardInterrupt:
        try:
            cells = read_json(Path(options.out) / "manifest.json", "sweep manifest", MANIFEST_FORMAT)["cells"]
            done = f"{cells['ok']} of {cells['total']} cells are done and kept in {options.out}"
        except (ValueError, KeyError):  # interrupted before the sweep had a folder
            done = "no cell had run"
        print(f"\ninterrupted: {done}; rerun the same command to run the rest", file=sys.stderr)
        return 130
    run, cells = manifest["runs"][-1], manifest["cells"]
    print(f"\n{cells['ok']} of {cells['total']} cells done ({run['cells_run']} run now, {run['cells_reused']} from "
          f"earlier runs) in {run['wall_time_s']:.1f} s; table: {Path(options.out) / manifest['table']['parquet']} "
          f"({manifest['table']['rows']} episodes)")  # fmt: skip
    if "report" in manifest:
        print(f"report: {Path(options.out) / manifest['report']}")
    failure = failure_message(manifest)
    if failure is not None:
        raise SystemExit(failure)
    return 0


if __name__ == "__main__":
    sys.exit(main())
