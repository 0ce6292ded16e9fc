"""Render a labelled dataset for the 2D diver keypoint detector (see ``diverfollow.perception.detector_data``).

    python -m diverfollow.perception.make_detector_data --out runs/detector_data --frames 20000 --seed 0

Writes ``OUT/manifest.json`` and ``OUT/shard_00000.npz``…; a rerun with the same options
skips the complete shards, so an interrupted run continues where it stopped. Frame i
depends on (seed, scene limits, i) alone: held-out sets are other seeds. ``--workers N`` renders
whole shards in N spawned processes, one OpenGL context each.

Scene limits, for held-out sets (recorded in the manifest; by default everything is drawn):
``--water medium`` fixes every frame's water to a preset's (``medium`` is nominal water,
``turbid`` the murky preset); ``--suits``, ``--behaviours`` and ``--height-range lo:hi``
restrict the draws, so that a training set can leave out what a held-out set shows; ``--follow-share``
draws that share of the frames as a following vehicle sees the diver (from behind)::

    python -m diverfollow.perception.make_detector_data --out runs/det_heldout_nominal --frames 4000 \\
        --seed 2000 --water medium
"""

from __future__ import annotations

import sys
from dataclasses import dataclass

from diverfollow.cli import command_name, error_exit, option, parse_options
from diverfollow.io import OutputPathError, check_output_dir


@dataclass
class MakeDetectorDataOptions:
    """Options of ``python -m diverfollow.perception.make_detector_data``."""

    out: str = option("", "output folder (created if missing; a rerun with the same options resumes it)")
    frames: int = option(1000, "number of frames")
    seed: int = option(0, "dataset seed: frame i is drawn from (seed, i) alone")
    shard_size: int = option(100, "frames per shard file (about 0.9 MB per 640x480 frame)")
    width: int = option(640, "image width (px); the vertical field of view stays the scenario's 64 deg")
    height: int = option(480, "image height (px)")
    range_min_m: float = option(1.5, "nearest camera-to-diver range (m)")
    range_max_m: float = option(14.0, "farthest camera-to-diver range (m)")
    water: str = option(
        "random",
        "random (every water type and degradation) or a scenario preset's water: medium (nominal), turbid, ...",
    )
    suits: str = option("", "comma-separated suit colours to draw from; empty: all")
    behaviours: str = option("", "comma-separated diver behaviours to draw from; empty: all")
    height_range: str = option("", "lo:hi body heights to draw from (m); empty: the scenario's bounds")
    follow_share: float = option(0.0, "share of frames drawn as follow views (the diver from behind, near the centre)")
    workers: int = option(1, "worker processes, each rendering whole shards (the shards do not depend on it)")
    progress: bool = option(True, "show a progress bar")


def main(argv: list[str] | None = None) -> list[int]:
    """Run the command; returns the shards written (one ``error: ...`` line and exit status 1 on bad options)."""
    options = parse_options(MakeDetectorDataOptions, argv, __doc__ or "")
    from diverfollow.perception.detector_data import DatasetSpec, GenerationError, generate
    from diverfollow.perception.detector_scenes import SceneLimits
    from diverfollow.rendering import RenderingUnavailable

    try:
        if not options.out:
            raise ValueError("--out is required: the folder to write the shards to")
        limits = SceneLimits.parse(
            options.water, options.suits, options.behaviours, options.height_range, options.follow_share
        )
        spec = DatasetSpec(
            seed=options.seed, frames=options.frames, shard_size=options.shard_size, width=options.width,
            height=options.height, range_min_m=options.range_min_m, range_max_m=options.range_max_m,
            water=limits.water, suits=limits.suits, behaviours=limits.behaviours, height_range_m=limits.height_range_m,
            follow_share=limits.follow_share,
        )  # fmt: skip
        out = check_output_dir(options.out, "--out")
        arguments = sys.argv[1:] if argv is None else argv
        command = " ".join([command_name(MakeDetectorDataOptions), *arguments])
        return generate(spec, out, command=command, progress=options.progress, workers=options.workers)
    except (ValueError, OutputPathError, OSError, RenderingUnavailable, GenerationError) as error:
        raise error_exit(error) from None
    except KeyboardInterrupt:
        raise SystemExit("error: interrupted: the complete shards are kept, rerun the same command to resume") from None


if __name__ == "__main__":
    main()
