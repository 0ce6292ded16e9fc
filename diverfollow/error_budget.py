"""``python -m diverfollow.error_budget``: where the perception stack's error comes from, stage by stage.

Each variant replaces ONE stage of the shipped ``synthetic`` stack (the scenario's detector
noise, by default the shipped detector's replayed errors → VideoPose5CH lifter → scale
correction → torso frame → RANSAC PnP → Kalman) by the truth:

* ``paper`` — the paper's stack (the shipped one without the shape refinement that is now its default);
* ``true_3d`` — the pose solver gets the diver's true 3D joints (the lifted shape made perfect);
* ``true_scale`` — the lifted shape with every bone given its true length (the scale
  correction made perfect; :func:`~diverfollow.perception.pose_solver.with_bone_lengths`);
* ``true_2d`` — no detector noise: zero jitter, bias, swaps, outliers and dropouts (joints out of
  the image, and occluded joints the scenario's detector-noise model drops, stay missing);
* ``no_filter`` — the paper stack's per-frame PnP solution scored instead of the Kalman output;
* ``refined`` — not a stage made perfect but the stack beyond the paper as shipped: the
  detections moved back by the detector's bias along the bones
  (``perception.bone_bias_correction=model``), and the shape fitted to the diver's bone
  lengths and the detected 2D, posed by the fitted joints (``perception.shape_refinement=bones``,
  :mod:`~diverfollow.perception.shape_refinement`);
* ``refined_true_3d`` — the ``refined`` stack with the lifted shape made perfect: the fit
  starts from, and keeps the bone directions of, the diver's true 3D joints; what is left is
  the detector noise, the fit, the torso frame and the filter — the shipped stack's own floor.
  Against the detector's structured errors PnP on the true joints alone (``true_3d``) is no
  floor for the refined stack (it lacks the fit to the bones and the bias correction).

Every variant runs with the scenario's pose checks (``perception.pose_checks``, on by default, as
``full`` runs them), and with the shape refinement and the bias correction as named here
(``refined`` and ``refined_true_3d`` on, the others off), whatever the scenario's
``perception.*`` keys say. With ``refined`` and ``refined_true_3d`` both run, the report gives
per band the ratio of their translation errors (``floor_ratio``): how far the shipped stack is
from its own floor.

The variants are scored open-loop on one recorded trajectory: the scripted follower acts on
the ``paper`` variant's estimate (so ``paper`` is exactly ``python -m diverfollow.eval
--perception synthetic --set perception.shape_refinement=none --set perception.bone_bias_correction=none``
on the same seeds), and
every other variant's pipeline runs beside it on the same world state at every camera frame,
with the same detector-noise draws (a copy of the paper's noise generator; ``true_2d`` has
its own, noise-free model). In closed loop each variant would drive the vehicle elsewhere
and see other frames; here the differences are the stages' alone. The figures (the paper's
Table 2: translation, RTE, orientation, ADD(0.5), and X/Y/Z) are taken per band on the
camera frames on which EVERY variant has a fresh estimate, so all variants are scored on the
same frames; each variant's coverage (its own share of the in-view frames with a fresh
estimate) is reported beside them. A stage's share of the error is the paper's translation
error minus that of the variant which replaces the stage by the truth (cm, and as a
percentage of the paper's).

Writes ``OUT/report.json`` (options, per-band figures of every variant on the common
frames and on its own frames, the shares, coverage, wall time) and ``OUT/README.md`` (the
tables and the command), each atomically.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import shlex
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

import diverfollow  # noqa: F401  (registers the environments)
from diverfollow.cli import error_exit, option, parse_options
from diverfollow.config import make_scenario, parse_scenario_names, parse_set_args
from diverfollow.envs.perception_modes import DiverEstimate, SyntheticPerception, scenario_detector_noise
from diverfollow.io import check_output_dir, write_atomic, write_json
from diverfollow.perception.metrics import BANDS
from diverfollow.rollout import EpisodeLog, run_episode
from diverfollow.scoring import perception_metrics
from diverfollow.world.world import World

#: Variant → the stage it replaces by the truth (``paper``: none).
VARIANTS: dict[str, str] = {
    "paper": "— (the paper's stack)",
    "true_3d": "lifted 3D shape",
    "true_scale": "scale correction",
    "true_2d": "detector noise",
    "no_filter": "Kalman filter (removed)",
    "refined": "none: shape fitted to bones + 2D",
    "refined_true_3d": "lifted 3D shape, in the refined stack",
}
#: The variants that run a pipeline of their own, with its ``shape_3d`` (``no_filter`` reads the paper one's PnP).
PIPELINE_VARIANTS: dict[str, str] = {
    "paper": "lifter",
    "true_3d": "true",
    "true_scale": "true_scale",
    "true_2d": "lifter",
    "refined": "lifter",
    "refined_true_3d": "true",
}
#: The variants that run the stack beyond the paper (the shape refinement and the bone-bias correction on).
REFINED_VARIANTS = ("refined", "refined_true_3d")
#: The figures of the tables (keys of the Table-2 rows), with their headings.
COLUMNS: dict[str, str] = {
    "trans_err_cm": "translation (cm)",
    "x_err_cm": "X (cm)",
    "y_err_cm": "Y (cm)",
    "z_err_cm": "Z (cm)",
    "rte": "RTE (%)",
    "orient_err_deg": "orientation (°)",
    "add_0_5": "ADD(0.5) (%)",
}


@dataclass
class ErrorBudgetOptions:
    """Options of ``python -m diverfollow.error_budget``."""

    scenario: str = option("close,medium,long", "scenario presets, comma-separated")
    episodes: int = option(3, "episodes per scenario; episode i uses seed + i")
    seed: int = option(0, "seed of the first episode")
    episode_s: float = option(0.0, "episode length (s); 0: the scenarios' own")
    variants: str = option(",".join(VARIANTS), f"variants to run, comma-separated (paper always runs): "
                                                f"{', '.join(VARIANTS)}")  # fmt: skip
    lifter_weights: str = option("", "lifter weights file of every variant (default: the shipped one)")
    set: list[str] = option(None, "scenario override key=value (repeatable), applied to every scenario", repeat=True)
    out: str = option("runs/error_budget", "output folder")
    quiet: bool = option(False, "no progress lines")

    def __post_init__(self) -> None:
        if self.episodes < 1:
            raise ValueError(f"--episodes must be at least 1, got {self.episodes}")
        if not (math.isfinite(self.episode_s) and self.episode_s >= 0):
            raise ValueError(f"--episode-s must be >= 0 (0: the scenarios' own length), got {self.episode_s!r}")
        for name in self.variants.split(","):
            if name.strip() not in VARIANTS:
                raise ValueError(f"--variants must name variants from {{{', '.join(VARIANTS)}}}, got {name.strip()!r}")
        parse_scenario_names(self.scenario)
        parse_set_args(self.set)

    @property
    def variant_names(self) -> list[str]:
        """The variants to run, in :data:`VARIANTS` order, ``paper`` first."""
        asked = {name.strip() for name in self.variants.split(",")}
        return [name for name in VARIANTS if name == "paper" or name in asked]


def noise_free_detector(world: World) -> Any:
    """The scenario's detector-noise model with zero jitter, bias, swaps, outliers and dropouts.

    Joints outside the image are missing as ever, and occluded joints are still dropped as
    the scenario's model drops them (:func:`~diverfollow.envs.perception_modes.scenario_detector_noise`):
    what the detector cannot see stays unseen; only its errors go.
    """
    from diverfollow.perception.detector_error_bank import ReplayedDetectorNoise
    from diverfollow.perception.detector_noise import DetectorNoiseModel

    noise = scenario_detector_noise(world.scenario)
    model = noise.model if isinstance(noise, ReplayedDetectorNoise) else noise  # a replay's missing joints: its model's
    dropped = model.occluded_dropout_probability
    return dataclasses.replace(DetectorNoiseModel.noiseless(), occluded_dropout_probability=dropped)


class BudgetPerception:
    """The ``paper`` synthetic stack in the loop, the other variants' stacks beside it on the same frames.

    :meth:`update` returns the paper variant's estimate (what the follower acts on) and keeps
    every variant's estimate of this camera frame in :attr:`estimates`. The variants' noise
    streams start from copies of the paper's generator, so they draw the same detector noise.
    """

    name = "synthetic"
    needs_frame = False

    def __init__(self, variants: list[str], lifter_weights: str | None = None) -> None:
        self.variants = variants
        self.stacks: dict[str, SyntheticPerception] = {
            name: SyntheticPerception(weights=lifter_weights, shape_3d=PIPELINE_VARIANTS[name],
                                      shape_refinement="bones" if name in REFINED_VARIANTS else "none",
                                      bone_bias_correction="model" if name in REFINED_VARIANTS else "none")  # fmt: skip
            for name in variants
            if name in PIPELINE_VARIANTS
        }
        self.estimates: dict[str, DiverEstimate | None] = dict.fromkeys(variants)

    def reset(self, world: World, rng: np.random.Generator) -> None:
        copies = {name: copy.deepcopy(rng) for name in self.stacks if name != "paper"}
        for name, stack in self.stacks.items():
            if name == "true_2d":
                stack.detector_noise = noise_free_detector(world)
            stack.reset(world, rng if name == "paper" else copies[name])
        self.estimates = dict.fromkeys(self.variants)

    def update(self, world: World, frame: np.ndarray | None) -> DiverEstimate:
        for name, stack in self.stacks.items():
            self.estimates[name] = stack.update(world, frame)
        if "no_filter" in self.estimates:
            self.estimates["no_filter"] = _pnp_estimate(self.stacks["paper"])
        estimate = self.estimates["paper"]
        assert estimate is not None
        return estimate

    def no_frame(self, world: World) -> None:
        for stack in self.stacks.values():
            stack.no_frame(world)
        self.estimates = dict.fromkeys(self.variants)


def _pnp_estimate(stack: SyntheticPerception) -> DiverEstimate | None:
    """This frame's PnP solution of ``stack`` as an estimate (camera frame), None when it gave none."""
    step = stack.last_step
    if step is None or step.solution is None or not step.solution.pnp.valid:
        return None
    pnp = step.solution.pnp
    return DiverEstimate(pnp.translation, pnp.rotation, np.zeros(3), True, 0.0)


class _VariantRecorder:
    """A :class:`~diverfollow.rollout.FrameSink` that logs every variant's estimate of each in-view camera frame."""

    def __init__(self, perception: BudgetPerception, logs: dict[str, EpisodeLog]) -> None:
        self.perception, self.logs, self._reset_seen = perception, logs, False

    def add(self, env: Any, info: dict[str, Any]) -> None:
        if not self._reset_seen:  # the reset's frame: run_episode's own log leaves it out too
            self._reset_seen = True
            return
        if not (info["camera_frame"] and info["in_view"]):
            return
        world = env.unwrapped.world
        for name, log in self.logs.items():
            estimate = self.perception.estimates.get(name)
            if name == "paper" or estimate is None:
                # The paper variant's record is the env's own (as eval records it); a variant
                # without an estimate this frame counts as unmeasured.
                record = info if name == "paper" else {**info, "estimate_valid": False}
            else:
                record = {**info, "estimate_valid": bool(estimate.valid), "estimate_rotation_camera": estimate.rotation,
                          "estimate_position_camera": estimate.position,
                          "estimate_velocity_camera": estimate.velocity}  # fmt: skip
            log.add_camera_frame(record, world)


def _common_frames(logs: dict[str, EpisodeLog]) -> dict[str, EpisodeLog]:
    """Each log with ``frame_measured`` cut down to the frames that every variant measured."""
    common = np.logical_and.reduce([np.asarray(log.frame_measured, dtype=bool) for log in logs.values()])
    return {name: dataclasses.replace(log, frame_measured=common.tolist()) for name, log in logs.items()}


def run_budget(options: ErrorBudgetOptions) -> dict[str, Any]:
    """Run every scenario's episodes with all variants; return the per-band figures (see the module docstring)."""
    from diverfollow.policies.scripted import ScriptedFollower

    variants = options.variant_names
    overrides: dict[str, Any] = dict(parse_set_args(options.set))
    if options.episode_s > 0:
        overrides["episode.duration_s"] = f"{options.episode_s:g}"
    scenarios = {name: make_scenario(name, overrides) for name in parse_scenario_names(options.scenario)}
    perception = BudgetPerception(variants, options.lifter_weights or None)
    logs = {name: EpisodeLog() for name in variants}
    endings: list[dict[str, Any]] = []
    for scenario_name, scenario in scenarios.items():
        env = gym.make("diverfollow/Follow-v0", perception=perception, scenario=scenario,
                       max_episode_steps=scenario.max_episode_steps)  # fmt: skip
        try:
            policy = ScriptedFollower.from_scenario(scenario)
            for index in range(options.episodes):
                seed = options.seed + index
                episode_logs = {name: EpisodeLog() for name in variants}
                episode = run_episode(env, policy, seed, _VariantRecorder(perception, episode_logs))
                for name, log in episode_logs.items():
                    logs[name].extend(log)
                endings.append({"scenario": scenario_name, "seed": seed, "steps": episode.steps,
                                "ending": episode.ending})  # fmt: skip
                if not options.quiet:
                    print(f"{scenario_name} seed {seed}: {episode.steps} steps, {episode.ending}", flush=True)
        finally:
            env.close()
    common = {name: perception_metrics(log) for name, log in _common_frames(logs).items()}
    own = {name: perception_metrics(log) for name, log in logs.items()}
    return {"variants": variants, "episodes": endings, "common_frames": common, "own_frames": own,
            "shares": _shares(common), "floor_ratio": _floor_ratio(common)}  # fmt: skip


def _translation(figures: dict[str, dict[str, Any]], name: str, band: str) -> float | None:
    """Variant ``name``'s translation error (cm) in ``band``, None where it has no figure there."""
    return (figures[name].get(band) or {}).get("trans_err_cm")


def _shares(figures: dict[str, dict[str, Any]]) -> dict[str, dict[str, dict[str, float | None]]]:
    """Per variant and band: paper's translation error minus the variant's (cm), and its share (%) of the paper's."""
    shares: dict[str, dict[str, dict[str, float | None]]] = {}
    for name in figures:
        shares[name] = {}
        for band in BANDS:
            full, variant = _translation(figures, "paper", band), _translation(figures, name, band)
            if full is None or variant is None:
                shares[name][band] = {"delta_cm": None, "share_pct": None}
                continue
            shares[name][band] = {"delta_cm": full - variant, "share_pct": 100.0 * (full - variant) / full}
    return shares


def _floor_ratio(figures: dict[str, dict[str, Any]]) -> dict[str, float | None] | None:
    """Per band: the shipped stack's translation error over its own floor's (``refined`` / ``refined_true_3d``).

    None when either variant did not run; a band's None where either has no figure there.
    """
    if "refined" not in figures or "refined_true_3d" not in figures:
        return None
    ratios: dict[str, float | None] = {}
    for band in BANDS:
        shipped, floor = _translation(figures, "refined", band), _translation(figures, "refined_true_3d", band)
        ratios[band] = shipped / floor if shipped is not None and floor else None
    return ratios


def _cell(key: str, value: float | None) -> str:
    if value is None:
        return "—"
    return f"{100.0 * value:.1f}" if key in ("rte", "add_0_5") else f"{value:.1f}"


def _readme(options: ErrorBudgetOptions, command: str, result: dict[str, Any], wall_s: float) -> str:
    common, own, shares = result["common_frames"], result["own_frames"], result["shares"]
    first = parse_scenario_names(options.scenario)[0]
    noise = make_scenario(first, dict(parse_set_args(options.set))).perception.detector_noise
    lines = [
        "# Error budget — which stage of the perception stack the error comes from",
        "",
        "Written by `python -m diverfollow.error_budget`; do not edit by hand.",
        "",
        f"Scripted follower, `synthetic` perception (detector noise `perception.detector_noise={noise}`), scenarios "
        f"{options.scenario}, {options.episodes} episodes each from seed {options.seed}. Open loop on one "
        "trajectory: the follower acts on the `paper` variant; every other variant runs beside it on the same "
        "frames with the same detector noise. Figures per band on the camera frames on which every variant has a "
        f"fresh estimate ({common['paper']['measured_frames']} of {common['paper']['frames']} in-view frames); "
        "Δ = paper's translation error − the variant's: the part of the error that the replaced stage accounts for "
        "(negative: the stage reduces the error). The Δs do not add up: `true_3d`'s includes `true_scale`'s (the "
        "true shape has the true bone lengths too; the rest, `true_scale` − `true_3d`, is the lifted joint angles'), "
        "and the stages interact. No variant makes PnP itself perfect: `true_3d` leaves detector noise, PnP and the "
        "filter, the floor the rest of the stack sets. `refined` adds a stage instead of perfecting one (the shape "
        "fitted to the diver's bone lengths and the detected 2D, beyond the paper): its Δ is what that stage gains.",
        "",
    ]
    header = "| variant | stage made perfect | " + " | ".join(COLUMNS.values()) + " | Δ translation (cm) | share (%) |"
    for band in BANDS:
        if common["paper"].get(band) is None or common["paper"][band].get("trans_err_cm") is None:
            continue
        lines += [f"## {band}", "", header, "|" + " --- |" * (len(COLUMNS) + 4)]
        for name in result["variants"]:
            row = common[name][band]
            share = shares[name][band]
            cells = " | ".join(_cell(key, row.get(key)) for key in COLUMNS)
            lines.append(f"| {name} | {VARIANTS[name]} | {cells} | {_cell('', share['delta_cm'])} | "
                         f"{_cell('', share['share_pct'])} |")  # fmt: skip
        lines.append("")
    if result.get("floor_ratio"):
        lines += [
            "## The shipped stack against its own floor",
            "",
            "Translation error of `refined` (the stack as shipped) over that of `refined_true_3d` (the same stack "
            "with the lifter's shape made perfect), per band, on the common frames.",
            "",
            "| " + " | ".join(BANDS) + " |",
            "|" + " --- |" * len(BANDS),
            "| " + " | ".join("—" if r is None else f"{r:.2f}×" for r in result["floor_ratio"].values()) + " |",
            "",
        ]
    lines += [
        "## Coverage",
        "",
        "Each variant's own share of the in-view camera frames with a fresh estimate, and its overall translation "
        "error on those frames (`report.json` has every figure on its own frames too).",
        "",
        "| variant | coverage | frames | translation on its own frames (cm) |",
        "| --- | --- | --- | --- |",
    ]
    for name in result["variants"]:
        mine = own[name]
        lines.append(f"| {name} | {mine['coverage']:.3f} | {mine['measured_frames']} | "
                     f"{_cell('', (mine.get('overall') or {}).get('trans_err_cm'))} |")  # fmt: skip
    lines += ["", "## Command", "", "```", command, "```", "", f"Wall time {wall_s / 60:.1f} min.", ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else list(argv)
    try:
        options = parse_options(ErrorBudgetOptions, args, __doc__.splitlines()[0])
        out = check_output_dir(options.out, "--out")
    except ValueError as error:  # a setting __post_init__ refuses, an unwritable --out
        raise error_exit(error) from None
    command = " ".join(shlex.quote(a) for a in ["python", "-m", "diverfollow.error_budget", *args])
    started = time.monotonic()
    try:
        result = run_budget(options)
    except (KeyError, ValueError, OSError) as error:  # a bad --set key or value, weights that do not load
        raise error_exit(error) from None
    wall = time.monotonic() - started
    write_json(out / "report.json", {"command": command, "options": dataclasses.asdict(options), **result,
                                     "wall_s": wall})  # fmt: skip
    readme = _readme(options, command, result, wall)
    write_atomic(Path(out) / "README.md", readme.encode())
    print(readme)
    return 0


if __name__ == "__main__":
    sys.exit(main())
