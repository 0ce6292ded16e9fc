"""``python -m diverfollow.ablation``: the paper's ablations, trained and scored here.

Each arm trains a lifter with :func:`~diverfollow.perception.train_lifter.train` (the same
data, seed, size and epoch budget for every arm; by default on terrestrial motions only, as
the paper trains on Human3.6M), then scores it closed-loop on divers with
:func:`diverfollow.eval.evaluate` — scripted follower, ``synthetic`` perception with the
paper's stack (no bias correction of the 2D, no shape refinement), the ``close``, ``medium`` and ``long`` scenarios
— and the pose errors of the camera frames with an estimate are tabulated beside the paper's:

* ``--table 7`` (2D input and lifter): ``refined2d_videopose5ch`` (VideoPose5CH, PnP on
  its refined 2D) against ``detector2d_videopose3d`` (the 3D-only VideoPose3D, PnP on the
  detector's 2D); both trained with the paper's depth + angle augmentation;
* ``--table 9`` (training augmentation): VideoPose5CH trained with ``none``, ``depth`` and
  ``depth_angle``.

A reduced model (``--channels``) keeps the arms affordable on a CPU; the table says which.
Writes ``OUT/report.json`` (every arm: training figures, eval summary, Table-2 pose errors
per band) and ``OUT/README.md`` (the table, the command, the wall time), each atomically;
every arm's weights, model card and eval report stay under ``OUT/<arm>/``.
"""

from __future__ import annotations

import dataclasses
import math
import shlex
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from diverfollow.cli import error_exit, option, parse_options
from diverfollow.eval import EvalOptions, evaluate
from diverfollow.io import check_output_dir, write_atomic, write_json
from diverfollow.perception.metrics import format_table
from diverfollow.perception.paper_results import TABLE7_ABLATION_OVERALL, TABLE9_AUGMENTATION_OVERALL
from diverfollow.perception.train_lifter import TrainLifterOptions, train

#: arm name → (architecture, augmentation, 2D joints for PnP), per table.
ARMS: dict[int, dict[str, tuple[str, str, str]]] = {
    7: {
        "detector2d_videopose3d": ("videopose3d", "depth_angle", "detector"),
        "refined2d_videopose5ch": ("videopose5ch", "depth_angle", "refined"),
    },
    9: {
        "none": ("videopose5ch", "none", "refined"),
        "depth": ("videopose5ch", "depth", "refined"),
        "depth_angle": ("videopose5ch", "depth_angle", "refined"),
    },
}
PAPER = {7: TABLE7_ABLATION_OVERALL, 9: TABLE9_AUGMENTATION_OVERALL}
#: every arm is scored with the paper's stack (no bias correction of the 2D, no shape refinement, no pose checks),
#: so that the lifter alone differs
PAPER_STACK = ("perception.shape_refinement=none", "perception.bone_bias_correction=none", "perception.pose_checks=off")


@dataclass
class AblationOptions:
    """Options of ``python -m diverfollow.ablation``."""

    table: int = option(9, "which ablation: 7 (2D input and lifter) or 9 (training augmentation)", choices=(7, 9))
    channels: int = option(128, "lifter width C of every arm (reduced from the paper's 1024)")
    filter_widths: str = option("3,3,3,3,3", "kernel widths of every arm (receptive field = their product)")
    minutes_per_arm: float = option(10.0, "training wall-time budget of each arm (min)")
    epochs: int = option(40, "epoch limit of each arm (the time budget usually ends training first)")
    train_sequences: int = option(400, "generated training motions per arm")
    terrestrial_fraction: float = option(
        1.0, "share of the training motions that are terrestrial (1: the paper's terrestrial-only training)"
    )
    frames: int = option(300, "frames per generated sequence")
    samples_per_epoch: int = option(20000, "windows per epoch")
    batch_size: int = option(256, "windows per optimisation step")
    lr: float = option(0.001, "Adam learning rate")
    lr_decay: float = option(0.95, "learning-rate factor per epoch")
    beta: float = option(0.002, "β of the refined-2D smooth-L1 term (see the shipped model card)")
    episodes: int = option(3, "eval episodes per scenario (close, medium, long) per arm")
    episode_s: float = option(0.0, "eval episode length (s); 0: the scenarios' own")
    seed: int = option(0, "seed of the data, the training and the eval episodes")
    threads: int = option(0, "torch CPU threads for training; 0: torch's default")
    out: str = option("runs/ablation", "output folder")
    quiet: bool = option(False, "no progress bars")

    def __post_init__(self) -> None:
        if not (math.isfinite(self.minutes_per_arm) and self.minutes_per_arm > 0):
            raise ValueError(f"--minutes-per-arm must be > 0, got {self.minutes_per_arm!r}")
        if self.episodes < 1:
            raise ValueError(f"--episodes must be at least 1, got {self.episodes}")


def run_arm(options: AblationOptions, name: str, command: str) -> dict[str, Any]:
    """Train one arm and score it; returns its row of the report."""
    architecture, augment, points_2d = ARMS[options.table][name]
    arm_dir = Path(options.out) / name
    train_options = TrainLifterOptions(
        architecture=architecture, channels=options.channels, filter_widths=options.filter_widths,
        epochs=options.epochs, batch_size=options.batch_size, lr=options.lr, lr_decay=options.lr_decay,
        beta=options.beta, train_sequences=options.train_sequences, frames=options.frames,
        terrestrial_fraction=options.terrestrial_fraction, augment=augment,
        samples_per_epoch=options.samples_per_epoch, seed=options.seed,
        out=str(arm_dir), checkpoint_dir=str(arm_dir / "checkpoints"), max_minutes=options.minutes_per_arm,
        threads=options.threads, quiet=options.quiet,
    )  # fmt: skip
    trained = train(train_options, f"{command}  # arm {name}")
    best = trained.history[trained.best_epoch - 1]
    eval_options = EvalOptions(
        perception="synthetic", scenario="close,medium,long", episodes=options.episodes, seed=options.seed,
        out=str(arm_dir / "eval"), lifter_weights=str(trained.weights_path), pnp_2d=points_2d, quiet=options.quiet,
        set=[*PAPER_STACK, *([f"episode.duration_s={options.episode_s:g}"] if options.episode_s > 0 else [])],
    )  # fmt: skip
    report = evaluate(eval_options, f"{command}  # eval of arm {name}")
    summary = report["summary"]
    return {
        "arm": name,
        "architecture": architecture,
        "augment": augment,
        "pnp_2d": points_2d,
        "weights": str(trained.weights_path),
        "training": {
            "best_epoch": trained.best_epoch,
            "epochs": len(trained.history),
            "val_mpjpe_mm": best.val.mpjpe_mm,
            "val_refined_2d_px": best.val.refined_2d_px if math.isfinite(best.val.refined_2d_px) else None,
            "wall_s": trained.wall_seconds,
        },
        "follow": {k: summary[k] for k in ("range_error_rms_m", "in_view_fraction", "lost_episodes", "collisions")},
        "perception": summary["perception"],
    }


def _readme(options: AblationOptions, command: str, rows: list[dict[str, Any]], wall_s: float) -> str:
    ours = {row["arm"]: row["perception"].get("overall", {}) for row in rows}
    table = format_table(ours, PAPER[options.table], title=f"Table {options.table}: ours | paper (overall)")
    lines = [
        f"# Ablation — the paper's Table {options.table}, trained and scored here",
        "",
        "Written by `python -m diverfollow.ablation`; do not edit by hand.",
        "",
        f"Every arm: C = {options.channels} channels, filter widths {options.filter_widths}, "
        f"at most {options.epochs} epochs of {options.samples_per_epoch} windows or {options.minutes_per_arm:g} min "
        f"of training, whichever ends first, on {options.train_sequences} training motions × {options.frames} "
        f"frames ({options.terrestrial_fraction:.0%} terrestrial), seed {options.seed}; scored closed-loop with the "
        f"scripted follower and `synthetic` perception with the paper's stack (`{' '.join(PAPER_STACK)}`) on close, "
        f"medium and long, {options.episodes} episodes each. The paper's arms are 1024-channel models trained to "
        "convergence, so compare the ordering, not the values.",
        "",
        "```",
        table,
        "```",
        "",
        "| arm | lifter | augmentation | PnP 2D | val MPJPE (mm) | epochs | coverage "
        "| follow RMS range error (m) | lost episodes |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for row in rows:
        lines.append(
            f"| {row['arm']} | {row['architecture']} | {row['augment']} | {row['pnp_2d']} | "
            f"{row['training']['val_mpjpe_mm']:.1f} | {row['training']['epochs']} | "
            f"{row['perception']['coverage']:.3f} | {row['follow']['range_error_rms_m']:.3f} | "
            f"{row['follow']['lost_episodes']} |"
        )
    lines += ["", "## Command", "", "```", command, "```", "", f"Wall time {wall_s / 60:.1f} min.", ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else list(argv)
    try:
        options = parse_options(AblationOptions, args, __doc__.splitlines()[0])
        out = check_output_dir(options.out, "--out")
    except ValueError as error:  # a setting __post_init__ refuses, an unwritable --out
        raise error_exit(error) from None
    command = " ".join(shlex.quote(a) for a in ["python", "-m", "diverfollow.ablation", *args])
    started = time.monotonic()
    try:
        rows = [run_arm(options, name, command) for name in ARMS[options.table]]
    except (ValueError, OSError) as error:  # a training setting that cannot run, weights that do not load
        raise error_exit(error) from None
    wall = time.monotonic() - started
    write_json(out / "report.json", {"command": command, "options": dataclasses.asdict(options), "arms": rows,
                                     "wall_s": wall})  # fmt: skip
    readme = _readme(options, command, rows, wall)
    write_atomic(out / "README.md", readme.encode())
    print(readme)
    return 0


if __name__ == "__main__":
    sys.exit(main())
