"""Rendered, exactly labelled onboard frames of the diver, for training the 2D keypoint detector.

Each frame is drawn from ``(seed, index)`` alone (:func:`frame_generator`) and the dataset's
scene limits (:class:`~diverfollow.perception.detector_scenes.SceneLimits`: a fixed water, the
suits, behaviours and body heights allowed), so shards can be
made in any order, on any number of machines, and a run resumes where it stopped. A
frame's scene (:mod:`diverfollow.perception.detector_scenes`) poses a fresh diver from the
motion library and places the onboard camera directly (``World.show_still``); it is then
rendered exactly as the env renders it: the scene's ``SceneRenderer`` without MuJoCo's fog,
then the underwater image model (``UnderwaterImageModel``) with the frame's water.

Labels (arrays of a shard, first axis the frame; see :data:`LABELS`):

- ``joints_px``: the 16 joints projected with the world's exact projection (px, OpenCV
  convention: the top-left pixel's centre is (0, 0)); NaN for a joint behind the camera.
- ``in_image``: the joint projects inside the image (the world's own flag).
- ``occluded``: something other than the AUV lies on the camera ray to the joint more than
  ``OCCLUSION_MARGIN_M`` (12 cm) nearer than the joint centre: another limb, the tank,
  the fins (``World.diver_keypoints_2d``, a MuJoCo ray cast per joint). Visible =
  ``in_image & ~occluded``; the rendered depth at a visible joint's pixel is its own
  surface, within the margin of its camera depth (a test checks this).
- ``box_px``: the tight box of the rendered diver's pixels (x_min, y_min, x_max, y_max),
  from MuJoCo's segmentation pass (``SceneRenderer.render_geom_ids``), in pixel-edge
  coordinates (a pixel (c, r) covers [c − ½, c + ½] × [r − ½, r + ½]); NaN when no diver
  pixel is in the image; ``diver_pixels`` counts them.
- ``range_m``: camera-to-Spine distance ‖t‖ (m), as the eval's range bands measure it.
- ``visibility_range_m``: the water's visibility range (``visibility_range_m()``, 2 %
  contrast of a black target), so that training can weigh frames the water hides.
- every field of the frame's :class:`SceneDraw` (categorical ones as integer codes; the
  manifest lists their names).
"""

from __future__ import annotations

import dataclasses
import io
import json
import math
import multiprocessing
import queue
import signal
import sys
import zipfile
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from diverfollow import __version__
from diverfollow.config import SUIT_COLOURS, CameraConfig, Scenario, make_scenario
from diverfollow.geometry import mat_from_euler, mat_to_quat, quat_to_mat
from diverfollow.io import write_atomic, write_json
from diverfollow.perception.detector_scenes import (
    CAMERA_CLEARANCE_M,
    CATEGORIES,
    RANDOM_WATER,
    SCENE_LIMIT_FIELDS,
    SceneDraw,
    SceneLimits,
    config_bounds,
    draw_scene,
    spine_in_camera,
)
from diverfollow.skeleton import JOINT_NAMES, SPINE
from diverfollow.world.diver import DiverAppearance, DiverBody, DiverKinematics
from diverfollow.world.motion import DiverMotion, MotionConfig
from diverfollow.world.water import image_model_for
from diverfollow.world.world import ONBOARD_CAMERA, Pose, World

MANIFEST = "manifest.json"
#: The manifest's format; a change to the labels' meaning or the drawing makes a new one.
FORMAT_VERSION = 1
#: What each label array of a shard holds (the manifest repeats it).
LABELS: dict[str, str] = {
    "frame_index": "(N,) int64: the frame's index in the dataset (its scene comes from (seed, index) alone)",
    "images": "(N, H, W, 3) uint8 RGB: the onboard camera's frame as the env renders it",
    "joints_px": "(N, 16, 2) float32 px: projected joints, OpenCV pixel convention; NaN behind the camera",
    "joints_camera_m": "(N, 16, 3) float32 m: joints in the camera frame (OpenCV axes)",
    "in_image": "(N, 16) bool: the joint projects inside the image",
    "occluded": "(N, 16) bool: something nearer than the joint (by > 0.12 m) lies on its camera ray",
    "box_px": "(N, 4) float32 px: tight box of the rendered diver pixels (x_min, y_min, x_max, y_max), "
              "pixel edges; NaN if none",
    "diver_pixels": "(N,) int32: number of rendered diver pixels",
    "range_m": "(N,) float32 m: camera-to-Spine distance",
    "visibility_range_m": "(N,) float32 m: the water's visibility range (2 % contrast of a black target)",
}  # fmt: skip


class DetectorFrame(NamedTuple):
    """One labelled frame (see the module docstring for each label's meaning)."""

    image: NDArray[np.uint8]
    joints_px: NDArray[np.float64]
    joints_camera_m: NDArray[np.float64]
    in_image: NDArray[np.bool_]
    occluded: NDArray[np.bool_]
    box_px: NDArray[np.float64]
    diver_pixels: int
    range_m: float
    visibility_range_m: float
    scene: SceneDraw


@dataclass(frozen=True)
class DatasetSpec:
    """What a dataset is: the same spec gives the same frames, bit for bit, on the same software.

    Attributes:
        seed: the dataset's seed; frame i is drawn from ``SeedSequence([seed, i])``.
        frames: number of frames.
        shard_size: frames per shard file (the last shard may hold fewer).
        width, height: image size (px); the vertical field of view stays the scenario's.
        range_min_m, range_max_m: camera-to-Spine range (m), drawn log-uniformly between them.
        water, suits, behaviours, height_range_m: the scene limits (:class:`SceneLimits`, which
            validates them): ``"random"`` or a preset's water; the suit colours and behaviours
            drawn from (empty: all); the body heights (m; ``None``: the config's bounds).
        follow_share: the share of frames drawn as follow views, the diver seen from behind
            (:class:`SceneLimits`; 0: none, every frame drawn as before the option existed).
    """

    seed: int = 0
    frames: int = 1000
    shard_size: int = 100
    width: int = 640
    height: int = 480
    range_min_m: float = 1.5
    range_max_m: float = 14.0
    water: str = RANDOM_WATER
    suits: tuple[str, ...] = ()
    behaviours: tuple[str, ...] = ()
    height_range_m: tuple[float, float] | None = None
    follow_share: float = 0.0

    def __post_init__(self) -> None:
        for name in ("seed", "frames", "shard_size", "width", "height"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
                raise ValueError(f"--{name.replace('_', '-')} must be an integer, got {value!r}")
        if self.seed < 0:
            raise ValueError(f"--seed must be >= 0, got {self.seed}")
        if self.frames < 1:
            raise ValueError(f"--frames must be >= 1, got {self.frames}")
        if self.shard_size < 1:
            raise ValueError(f"--shard-size must be >= 1, got {self.shard_size}")
        for name in ("width", "height"):
            low, high = config_bounds(CameraConfig, name)
            if not low <= getattr(self, name) <= high:
                raise ValueError(
                    f"--{name} must be in [{low:g}, {high:g}] px (camera.{name}), got {getattr(self, name)}"
                )
        near, far = self.range_min_m, self.range_max_m
        if not (math.isfinite(near) and math.isfinite(far) and 1.0 <= near < far <= 50.0):
            raise ValueError(
                f"--range-min-m and --range-max-m must satisfy 1 <= min < max <= 50 m, got {near!r} and {far!r}"
            )
        _ = self.limits

    @property
    def limits(self) -> SceneLimits:
        """The scene limits of this dataset (validated)."""
        heights = (
            None if self.height_range_m is None else (float(self.height_range_m[0]), float(self.height_range_m[1]))
        )
        return SceneLimits(self.water, tuple(self.suits), tuple(self.behaviours), heights, self.follow_share)

    @property
    def shards(self) -> int:
        return -(-self.frames // self.shard_size)

    def shard_frames(self, shard: int) -> range:
        """The frame indices of shard ``shard``."""
        return range(shard * self.shard_size, min((shard + 1) * self.shard_size, self.frames))

    def to_dict(self) -> dict[str, Any]:
        """The spec as plain JSON values (tuples as lists), as the manifest's ``options`` holds it."""
        return {
            key: list(value) if isinstance(value, tuple) else value for key, value in dataclasses.asdict(self).items()
        }


def shard_path(out: Path, shard: int) -> Path:
    return out / f"shard_{shard:05d}.npz"


def frame_generator(seed: int, index: int) -> tuple[np.random.Generator, ...]:
    """The four independent streams of frame ``index`` of dataset ``seed``: scene, body and motion, image, and
    the restricted categories' choices (:class:`SceneLimits`; the first three are as before it existed)."""
    return tuple(np.random.default_rng(child) for child in np.random.SeedSequence([seed, index]).spawn(4))


def tight_box(mask: NDArray[np.bool_]) -> NDArray[np.float64]:
    """Tight box (x_min, y_min, x_max, y_max) in pixel-edge coordinates of the true pixels of ``mask``; NaN if none."""
    rows = np.flatnonzero(mask.any(axis=1))
    if rows.size == 0:
        return np.full(4, np.nan)
    cols = np.flatnonzero(mask.any(axis=0))
    return np.array([cols[0] - 0.5, rows[0] - 0.5, cols[-1] + 0.5, rows[-1] + 0.5])


class DetectorFrameRenderer:
    """Renders the frames of one :class:`DatasetSpec` (one world and one GL context, reused).

    ``render(index)`` gives frame ``index``; the result depends on ``(spec.seed, index)``
    only, not on which frames were rendered before.
    """

    def __init__(self, spec: DatasetSpec) -> None:
        from diverfollow.rendering import SceneRenderer

        self.spec = spec
        self._limits = spec.limits
        self.scenario: Scenario = make_scenario("default", {"camera.width": spec.width, "camera.height": spec.height})
        self.world = World(self.scenario)
        self.intrinsics = self.world.intrinsics
        self._renderer = SceneRenderer(self.world.model, spec.width, spec.height)
        self._diver_geoms = self.world.diver_geom_ids

    def close(self) -> None:
        self._renderer.close()

    def _posed_diver(self, draw: SceneDraw, rng: np.random.Generator) -> tuple[DiverKinematics, Pose]:
        """The diver, posed in the world as ``draw`` says, and the camera pose that sees it so."""
        s = self.scenario
        body = DiverBody.from_height(draw.height_m, rng=rng, variation=draw.height_variation)
        diver = DiverKinematics(body, DiverAppearance(suit_rgba=SUIT_COLOURS[draw.suit_colour]))
        config = MotionConfig(
            speed_mps=draw.speed_mps, behaviours=(draw.behaviour,),
            mean_behaviour_duration_s=s.diver.behaviour_duration_s,
            depth_range_m=(s.diver.depth_min_m, s.diver.depth_max_m),
        )  # fmt: skip
        motion = DiverMotion(diver, config, rng)
        qpos = motion.reset(np.array([0.0, 0.0, -0.5 * (s.diver.depth_min_m + s.diver.depth_max_m)]), 0.0)
        dt = 1.0 / s.episode.control_hz
        for _ in range(int(round(draw.motion_time_s / dt))):
            qpos = motion.step(dt)
        diver.set_qpos(qpos)
        spine = diver.joints_world()[SPINE].copy()

        R_world_body = mat_from_euler(*np.radians([draw.auv_roll_deg, draw.auv_pitch_deg, draw.auv_yaw_deg]))
        R_world_cam = R_world_body @ self.world.camera_mount().rotation
        to_spine = R_world_cam @ spine_in_camera(draw, self.intrinsics)
        camera_depth = draw.diver_depth_m + to_spine[2]
        camera_depth = min(max(camera_depth, CAMERA_CLEARANCE_M), s.water.seafloor_depth_m - CAMERA_CLEARANCE_M)
        camera_position = np.array([0.0, 0.0, -camera_depth])

        yaw_deg = draw.extra_yaw_deg
        if draw.follow_view:  # the yaw is the heading relative to the line of sight: turn the diver to it
            sight_deg = math.degrees(math.atan2(to_spine[1], to_spine[0]))
            yaw_deg = sight_deg - math.degrees(motion.heading_rad) + draw.extra_yaw_deg
        R_extra = mat_from_euler(*np.radians([draw.extra_roll_deg, draw.extra_pitch_deg, yaw_deg]))
        target = camera_position + to_spine
        qpos = qpos.copy()
        qpos[0:3] = target + R_extra @ (qpos[0:3] - spine)
        qpos[3:7] = mat_to_quat(R_extra @ quat_to_mat(qpos[3:7]))
        diver.set_qpos(qpos)
        return diver, Pose(R_world_cam, camera_position)

    def render(self, index: int) -> DetectorFrame:
        """Frame ``index`` of the dataset with its labels."""
        scene_rng, body_rng, image_rng, choice_rng = frame_generator(self.spec.seed, index)
        spec = self.spec
        draw = draw_scene(scene_rng, self.intrinsics, (spec.range_min_m, spec.range_max_m), self.scenario,
                          self._limits, choice_rng)  # fmt: skip
        diver, camera = self._posed_diver(draw, body_rng)
        self.world.show_still(diver, camera)

        frame = self._renderer.render(self.world.data, ONBOARD_CAMERA)
        mask = np.isin(self._renderer.render_geom_ids(self.world.data, ONBOARD_CAMERA), self._diver_geoms)
        model = image_model_for(draw.water(self.scenario.water), self.intrinsics)
        image = model.apply(frame.rgb, frame.depth, image_rng)
        keypoints = self.world.diver_keypoints_2d()
        joints_camera = self.world.diver_joints_camera()
        return DetectorFrame(
            image=image, joints_px=keypoints.pixels.copy(), joints_camera_m=joints_camera.copy(),
            in_image=keypoints.in_image.copy(), occluded=keypoints.occluded.copy(), box_px=tight_box(mask),
            diver_pixels=int(mask.sum()), range_m=float(np.linalg.norm(joints_camera[SPINE])),
            visibility_range_m=float(model.visibility_range_m()), scene=draw,
        )  # fmt: skip


def _shard_arrays(frames: list[DetectorFrame], indices: range) -> dict[str, np.ndarray]:
    arrays: dict[str, np.ndarray] = {
        "frame_index": np.array(indices, dtype=np.int64),
        "images": np.stack([f.image for f in frames]),
        "joints_px": np.stack([f.joints_px for f in frames]).astype(np.float32),
        "joints_camera_m": np.stack([f.joints_camera_m for f in frames]).astype(np.float32),
        "in_image": np.stack([f.in_image for f in frames]).astype(bool),
        "occluded": np.stack([f.occluded for f in frames]).astype(bool),
        "box_px": np.stack([f.box_px for f in frames]).astype(np.float32),
        "diver_pixels": np.array([f.diver_pixels for f in frames], dtype=np.int32),
        "range_m": np.array([f.range_m for f in frames], dtype=np.float32),
        "visibility_range_m": np.array([f.visibility_range_m for f in frames], dtype=np.float32),
    }
    for name in (f.name for f in dataclasses.fields(SceneDraw)):
        codes = [f.scene.codes()[name] for f in frames]
        arrays[f"scene_{name}"] = np.array(codes, dtype=np.int16 if name in CATEGORIES else np.float64)
    return arrays


def npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    """An uncompressed ``.npz`` of ``arrays`` whose bytes depend on the arrays only (fixed zip timestamps)."""
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as archive:
        for name, array in arrays.items():
            member = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            with archive.open(member, "w", force_zip64=True) as handle:
                np.lib.format.write_array(handle, np.ascontiguousarray(array), allow_pickle=False)
    return buffer.getvalue()


def shard_is_complete(path: Path, indices: range) -> bool:
    """Whether ``path`` is a readable shard holding exactly the frames ``indices``."""
    try:
        with np.load(path, allow_pickle=False) as shard:
            return bool(np.array_equal(shard["frame_index"], np.array(indices, dtype=np.int64)))
    except (OSError, ValueError, KeyError, zipfile.BadZipFile, EOFError):
        return False


def manifest_for(spec: DatasetSpec, command: str) -> dict[str, Any]:
    """The manifest of a dataset of ``spec`` made by ``command``."""
    return {
        "format_version": FORMAT_VERSION,
        "options": spec.to_dict(),
        "frames_per_shard": spec.shard_size,
        "shards": spec.shards,
        "command": command,
        "package_version": __version__,
        "joint_names": list(JOINT_NAMES),
        "categories": {name: list(values) for name, values in CATEGORIES.items()},
        "labels": LABELS,
        "scene_fields": {
            f"scene_{f.name}": "(N,) int16 code into categories" if f.name in CATEGORIES else "(N,) float64: SceneDraw"
            for f in dataclasses.fields(SceneDraw)
        },
    }




def check_resumable(out: Path, spec: DatasetSpec) -> None:
    """Raise ``ValueError`` if ``out`` holds a dataset made with other options, or shards without a manifest."""
    manifest_path = out / MANIFEST
    if not manifest_path.exists():
        if any(out.glob("shard_*.npz")):
            raise ValueError(f"--out {str(out)!r} holds shard files but no {MANIFEST}: use an empty or new folder")
        return
    try:
        manifest = json.loads(manifest_path.read_text())
        theirs = manifest["options"]
        version = manifest["format_version"]
    except (OSError, ValueError, KeyError, TypeError) as error:
        raise ValueError(f"--out {str(out)!r}: {MANIFEST} is unreadable ({error}); use a new folder") from None
    ours = spec.to_dict()
    # A manifest written before the scene limits existed has none: the defaults are what it drew.
    defaults = DatasetSpec().to_dict()
    theirs = {**{key: defaults[key] for key in SCENE_LIMIT_FIELDS}, **theirs}  # older manifests lack the limits
    differences = [
        f"{key} {ours[key]!r} here, {theirs.get(key)!r} there" for key in ours if theirs.get(key) != ours[key]
    ]
    if version != FORMAT_VERSION:
        differences.insert(0, f"format_version {FORMAT_VERSION} here, {version!r} there")
    if differences:
        raise ValueError(
            f"--out {str(out)!r} was made with different options ({'; '.join(differences)}): "
            "rerun with the same options to resume it, or use a new --out"
        )


class GenerationError(RuntimeError):
    """A worker process failed to render or write a shard (its message says which and why)."""


class _Stopped(Exception):
    """Raised in a worker that was told to stop between two frames."""


def _render_shard(
    renderer: DetectorFrameRenderer, out: Path, shard: int, *, on_frame: Callable[[], None],
    should_stop: Callable[[], bool] = lambda: False,
) -> None:  # fmt: skip
    """Render shard ``shard`` of ``renderer.spec`` and write it atomically into ``out``.

    ``on_frame`` is called after each frame; ``should_stop`` is asked before each, and a true
    answer raises ``_Stopped`` before anything is written.
    """
    indices = renderer.spec.shard_frames(shard)
    frames = []
    for index in indices:
        if should_stop():
            raise _Stopped
        frames.append(renderer.render(index))
        on_frame()
    write_atomic(shard_path(out, shard), npz_bytes(_shard_arrays(frames, indices)))


class _ShardWorker:
    """The state of one worker process: its renderer (made on the first shard), progress queue and stop flag."""

    def __init__(self, spec: DatasetSpec, progress: Any, stop: Any) -> None:
        self.spec = spec
        self.progress = progress
        self.stop = stop
        self.renderer: DetectorFrameRenderer | None = None

    def render_shard(self, out: Path, shard: int) -> int:
        if self.renderer is None:
            self.renderer = DetectorFrameRenderer(self.spec)
        _render_shard(self.renderer, out, shard, on_frame=lambda: self.progress.put(1), should_stop=self.stop.is_set)
        return shard


#: The worker of this process, when it is one of ``generate``'s worker processes.
_worker: _ShardWorker | None = None


def _start_worker(spec: DatasetSpec, progress: Any, stop: Any) -> None:
    """Initialiser of a worker process. Ctrl-C is the parent's to handle: it sets ``stop``."""
    global _worker
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _worker = _ShardWorker(spec, progress, stop)


def _worker_render_shard(out: Path, shard: int) -> int:
    if _worker is None:
        raise RuntimeError("_worker_render_shard runs in a worker process started by generate() only")
    return _worker.render_shard(out, shard)


def _drain(progress: Any, bar: Any) -> None:
    """Move every frame count waiting in the ``progress`` queue onto the tqdm ``bar``."""
    while True:
        try:
            bar.update(progress.get_nowait())
        except queue.Empty:
            return


def _generate_in_workers(spec: DatasetSpec, out: Path, todo: list[int], workers: int, bar: Any) -> list[int]:
    """Render shards ``todo`` in ``workers`` spawned processes, each writing whole shards; returns those written.

    A failing shard stops the others between two frames (so nothing is half-written: a shard
    is written atomically once its frames are all rendered) and raises ``GenerationError``;
    so does Ctrl-C in the parent, which re-raises ``KeyboardInterrupt`` once the workers stopped.
    """
    context = multiprocessing.get_context("spawn")  # forked GL contexts hang: see RenderingUnavailable
    progress, stop = context.Queue(), context.Event()
    written: list[int] = []
    with ProcessPoolExecutor(
        max_workers=min(workers, len(todo)), mp_context=context, initializer=_start_worker,
        initargs=(spec, progress, stop),
    ) as pool:  # fmt: skip
        futures = {pool.submit(_worker_render_shard, out, shard): shard for shard in todo}
        pending = set(futures)
        try:
            while pending:
                done, pending = wait(pending, timeout=0.2, return_when=FIRST_COMPLETED)
                _drain(progress, bar)
                for future in sorted(done, key=futures.__getitem__):
                    shard = futures[future]
                    error = future.exception()
                    if error is not None:
                        frames = spec.shard_frames(shard)
                        where = f"shard {shard} (frames {frames.start}-{frames.stop - 1})"
                        if isinstance(error, BrokenProcessPool):
                            raise GenerationError(f"a worker process died while rendering {where}: {error}") from error
                        raise GenerationError(f"{where} failed: {type(error).__name__}: {error}") from error
                    written.append(shard)
        except BaseException:
            stop.set()
            for future in pending:
                future.cancel()
            raise
        finally:
            _drain(progress, bar)
    return sorted(written)


def generate(
    spec: DatasetSpec, out: Path | str, *, command: str = "", progress: bool = True, workers: int = 1
) -> list[int]:
    """Render the dataset ``spec`` into ``out``, skipping complete shards; returns the shards it wrote.

    ``out`` gets ``manifest.json`` first, then ``shard_00000.npz``…, each written
    atomically: an interrupted run leaves complete shards only, and a rerun with the same
    spec continues. A folder made with another spec is refused (``ValueError``).
    ``workers`` > 1 renders whole shards in that many spawned processes (one GL context
    each); the shards are byte-identical whatever the number. A worker's failure raises
    ``GenerationError`` naming the shard.
    """
    from tqdm import tqdm

    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"--workers must be an integer >= 1, got {workers!r}")
    out = Path(out)
    check_resumable(out, spec)
    command = command or " ".join(sys.argv)
    if not (out / MANIFEST).exists():
        write_json(out / MANIFEST, manifest_for(spec, command))
    todo = [s for s in range(spec.shards) if not shard_is_complete(shard_path(out, s), spec.shard_frames(s))]
    done_frames = spec.frames - sum(len(spec.shard_frames(s)) for s in todo)
    if not todo:
        return []
    with tqdm(total=spec.frames, initial=done_frames, unit="frame", disable=not progress) as bar:
        if workers > 1:
            return _generate_in_workers(spec, out, todo, workers, bar)
        written: list[int] = []
        renderer = DetectorFrameRenderer(spec)
        try:
            for shard in todo:
                _render_shard(renderer, out, shard, on_frame=lambda: bar.update(1))
                written.append(shard)
        finally:
            renderer.close()
        return written
