"""``python -m diverfollow.eval --compare A,B``: several policies × perception modes on the same seeds.

Every (policy, perception mode) cell is one ordinary evaluation (:func:`diverfollow.eval.evaluate`)
written to ``OUT/<policy>-<mode>/report.json``; every cell runs the same scenarios and the
same episode seeds, so the episodes pair up. ``OUT/report.json`` holds the comparison:
per scenario and cell, each per-episode figure's mean and standard deviation over the
episodes (the spread between episodes) and the per-episode values; and, for the task's
primary figure (follow: ``range_error_rms_m``), the paired difference of every policy
against the first one under the same mode — mean and standard deviation over the seeds
and on how many seeds it is lower. The same table is printed.
"""

from __future__ import annotations

import dataclasses
import math
import re
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from diverfollow.io import write_atomic, write_json
from diverfollow.scoring import PRIMARY_METRIC  # the figure the paired comparison ranks policies by (lower is better)

if TYPE_CHECKING:
    from diverfollow.eval import EvalOptions

#: Per-episode report keys that are labels or counts of steps, not figures to compare.
_NOT_FIGURES = ("scenario", "episode", "seed", "steps", "ending")


def parse_list(text: str, flag: str) -> list[str]:
    """A comma-separated list of distinct non-empty names (ValueError naming ``flag``)."""
    names = [name.strip() for name in text.split(",")]
    if not text.strip() or any(not name for name in names):
        raise ValueError(f"{flag} must be comma-separated names without empty entries, got {text!r}")
    duplicates = sorted({name for name in names if names.count(name) > 1})
    if duplicates:
        raise ValueError(f"{flag} names {', '.join(duplicates)} more than once")
    return names


def cell_folder(policy: str, mode: str) -> str:
    """The sub-folder name of a cell: the policy's name (a path's file stem), then the mode."""
    stem = Path(policy).stem if policy.endswith(".zip") else policy
    return f"{re.sub(r'[^A-Za-z0-9_.-]+', '_', stem)}-{mode}"


def _figures(rows: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    keys = [key for key, value in rows[0].items()
            if key not in _NOT_FIGURES and (isinstance(value, (int, float)) or value is None)]  # fmt: skip
    figures: dict[str, dict[str, Any]] = {}
    for key in keys:
        values = [row[key] for row in rows]
        finite = np.array([v for v in values if v is not None and math.isfinite(v)], dtype=np.float64)
        figures[key] = {
            "mean": float(finite.mean()) if finite.size else None,
            "std": float(finite.std()) if finite.size else None,
            "per_episode": values,
        }
    figures["lost_episodes"] = {"count": sum(row["ending"] == "lost" for row in rows)}
    figures["collisions"] = {"count": sum(str(row["ending"]).startswith("collision") for row in rows)}
    return figures


def _paired(cells: list[dict[str, Any]], policies: list[str], modes: list[str], scenarios: list[str],
            metric: str) -> list[dict[str, Any]]:  # fmt: skip
    def values(policy: str, mode: str, scenario: str) -> np.ndarray:
        cell = next(c for c in cells if (c["policy"], c["perception"]) == (policy, mode))
        return np.array(cell["scenarios"][scenario][metric]["per_episode"], dtype=np.float64)

    pairs = []
    for mode in modes:
        for policy in policies[1:]:
            for scenario in scenarios:
                difference = values(policy, mode, scenario) - values(policies[0], mode, scenario)
                pairs.append({
                    "policy": policy, "baseline": policies[0], "perception": mode, "scenario": scenario,
                    "metric": metric, "mean_difference": float(difference.mean()),
                    "std_difference": float(difference.std()), "lower_on": int((difference < 0).sum()),
                    "episodes": int(difference.size),
                })  # fmt: skip
    return pairs


def format_comparison(comparison: dict[str, Any]) -> str:
    """The side-by-side table: per scenario, a row per figure, a column per (policy, mode); then the pairs."""
    cells = comparison["cells"]
    headers = [f"{c['policy']} / {c['perception']}" for c in cells]
    width = max(12, *(len(h) for h in headers))
    lines = []
    for scenario in comparison["scenarios"]:
        lines.append(f"\nscenario {scenario}: {comparison['episodes']} episodes, seeds {comparison['seeds'][0]}–"
                     f"{comparison['seeds'][-1]} (each episode's own figure, mean ± std over the episodes; a lone "
                     "eval pools the steps of every episode, so its RMS differs)")  # fmt: skip
        keys = list(cells[0]["scenarios"][scenario])
        name_width = max(len(k) for k in keys)
        lines.append(f"{'':<{name_width}} | " + " | ".join(f"{h:>{width}}" for h in headers))
        lines.append("-" * (name_width + 3 + len(headers) * (width + 3)))
        for key in keys:
            texts = []
            for cell in cells:
                figure = cell["scenarios"][scenario][key]
                if "count" in figure:
                    texts.append(str(figure["count"]))
                elif figure["mean"] is None:
                    texts.append("—")
                else:
                    texts.append(f"{figure['mean']:.3f} ± {figure['std']:.3f}")
            lines.append(f"{key:<{name_width}} | " + " | ".join(f"{t:>{width}}" for t in texts))
    if comparison["paired"]:
        lines.append(f"\npaired on the same seeds ({comparison['paired'][0]['metric']}, policy − baseline):")
        for pair in comparison["paired"]:
            lines.append(f"  {pair['scenario']:<8} {pair['perception']:<9} {pair['policy']} − {pair['baseline']}: "
                         f"{pair['mean_difference']:+.3f} ± {pair['std_difference']:.3f}, lower on "
                         f"{pair['lower_on']} of {pair['episodes']}")  # fmt: skip
    return "\n".join(lines)


def compare(options: EvalOptions, command: str) -> dict[str, Any]:
    """Run every policy of ``options.compare`` under every mode of ``options.perception``; write and return the report.

    Raises SystemExit with one line for a bad list (before any episode) or a cell that cannot run.
    """
    from diverfollow.cli import error_exit
    from diverfollow.envs.perception_modes import PERCEPTION_MODES
    from diverfollow.eval import evaluate

    try:
        policies = parse_list(options.compare, "--compare")
        modes = parse_list(options.perception, "--perception")
        bad = [mode for mode in modes if mode not in PERCEPTION_MODES]
        if bad:
            raise ValueError(f"--perception must be modes from {{{', '.join(PERCEPTION_MODES)}}}, got {bad[0]!r}")
        if len(policies) * len(modes) < 2:
            raise ValueError(f"--compare needs two cells or more (policies × modes), got {options.compare!r} × "
                             f"{options.perception!r}")  # fmt: skip
        if options.video or options.fit_error_model:
            raise ValueError("--video and --fit-error-model apply to one evaluation, not to --compare")
    except ValueError as error:
        raise error_exit(error) from None
    out = Path(options.out)
    cells = []
    for policy in policies:
        for mode in modes:
            cell_options = dataclasses.replace(options, policy=policy, perception=mode, compare="",
                                               out=str(out / cell_folder(policy, mode)))  # fmt: skip
            report = evaluate(cell_options, f"{command}  # cell {policy} × {mode}")
            by_scenario: dict[str, list[dict[str, Any]]] = {}
            for row in report["episodes"]:
                by_scenario.setdefault(row["scenario"], []).append(row)
            cells.append({"policy": policy, "perception": mode, "report": str(Path(cell_options.out) / "report.json"),
                          "scenarios": {name: _figures(rows) for name, rows in by_scenario.items()}})  # fmt: skip
    scenarios = list(cells[0]["scenarios"])
    metric = PRIMARY_METRIC.get(options.task, "range_error_rms_m")
    comparison = {
        "policies": policies, "perception": modes, "scenarios": scenarios, "episodes": options.episodes,
        "seeds": [options.seed + i for i in range(options.episodes)], "cells": cells,
        "paired": _paired(cells, policies, modes, scenarios, metric) if len(policies) > 1 else [],
    }  # fmt: skip
    table = format_comparison(comparison)
    comparison["table"] = table
    write_json(out / "report.json", {"command": command, "options": dataclasses.asdict(options),
                                     "compare": comparison})  # fmt: skip
    write_atomic(out / "compare.md", f"```\n{command}\n{table}\n```\n".encode())
    return comparison
