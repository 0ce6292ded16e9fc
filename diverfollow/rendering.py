"""Headless OpenGL rendering of MuJoCo scenes: backend choice and an RGB+depth renderer.

Backend: ``MUJOCO_GL`` if the user set it; otherwise EGL when it works here, else OSMesa.
The probe runs in a child process, because a failed EGL start leaves PyOpenGL bound to
EGL for the rest of the process; the choice is then exported in ``MUJOCO_GL`` so that
worker processes (SubprocVecEnv) inherit it without probing again.

Contexts: every :class:`SceneRenderer` owns one OpenGL context and makes it current for
each of its GL calls (render, free), restoring the context that was current before, so
that closing or garbage-collecting one renderer never touches another's GL objects.

Processes: an OpenGL context, and the EGL display behind it, does not survive ``fork()``;
a forked child that renders hangs in the driver. A renderer made or used in a forked
child of a process that had started OpenGL raises :class:`RenderingUnavailable` instead,
naming the fix: start the workers with ``spawn`` or ``forkserver``.
"""

from __future__ import annotations

import os
import subprocess
import sys
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

_PROBE = "import sys; from mujoco.{0} import GLContext; c = GLContext(8, 8); c.make_current(); c.free()"
_INSTALL_HINT = (
    "No headless OpenGL backend works on this machine. Install EGL (Debian/Ubuntu: "
    "`apt-get install libegl1 libgl1-mesa-dri libegl-mesa0`) or OSMesa (`apt-get install libosmesa6`), "
    "or set MUJOCO_GL to a backend that works here."
)


class RenderingUnavailable(RuntimeError):
    """No OpenGL backend can render offscreen here (on this machine, or in this forked process)."""


#: The process in which this module started OpenGL (None until it made a context).
_gl_process: int | None = None
#: GL objects inherited through fork(): freeing them in the child would reach the parent's
#: driver state, so they are kept here, unfreed, until the child exits.
_inherited_gl_objects: list[Any] = []


def _check_same_process(started_in: int | None) -> None:
    """Raise if OpenGL was started in ``started_in`` and this process is a fork of it."""
    if started_in is not None and started_in != os.getpid():
        raise RenderingUnavailable(
            f"OpenGL was started in process {started_in} and this process ({os.getpid()}) was forked from it: "
            "a GL context does not survive fork(), and rendering here would hang. Start the worker processes "
            "with 'spawn' or 'forkserver': gymnasium.vector.AsyncVectorEnv(env_fns, context=\"spawn\"), "
            "stable_baselines3 SubprocVecEnv(env_fns, start_method=\"spawn\")."
        )


def gl_backend() -> str:
    """The OpenGL backend in use ('egl' or 'osmesa'), choosing and exporting it on first call."""
    chosen = os.environ.get("MUJOCO_GL", "").strip().lower()
    if chosen in ("egl", "osmesa"):
        return chosen
    if chosen:
        raise RenderingUnavailable(f"MUJOCO_GL must be 'egl' or 'osmesa' for offscreen rendering, got {chosen!r}")
    for backend in ("egl", "osmesa"):
        env = dict(os.environ, MUJOCO_GL=backend, PYOPENGL_PLATFORM=backend)
        probe = subprocess.run([sys.executable, "-c", _PROBE.format(backend)], env=env, capture_output=True, timeout=60)
        if probe.returncode == 0:
            os.environ["MUJOCO_GL"] = backend
            os.environ.setdefault("PYOPENGL_PLATFORM", backend)
            return backend
    raise RenderingUnavailable(_INSTALL_HINT)


def _gl_context(width: int, height: int) -> Any:
    """A new GL context of ``width``×``height`` px, checked to become current (the current one is kept)."""
    global _gl_process
    _check_same_process(_gl_process)
    backend = gl_backend()
    try:
        if backend == "egl":
            from mujoco.egl import GLContext
        else:
            from mujoco.osmesa import GLContext
        _gl_process = os.getpid()
        context = GLContext(width, height)
        with context.as_current():
            pass
    except Exception as error:  # the GL stack raises many types; all mean the same to the user
        raise RenderingUnavailable(f"{backend} rendering failed ({error}). {_INSTALL_HINT}") from error
    return context


class Frame(NamedTuple):
    """One rendered view: colour (H, W, 3) uint8 and camera z-depth (H, W) float32 in metres (inf: nothing hit)."""

    rgb: NDArray[np.uint8]
    depth: NDArray[np.float32]


class SceneRenderer:
    """Renders named cameras of one MuJoCo model offscreen, colour and depth from a single pass.

    The renderer owns its GL context and makes it current around each of its GL calls,
    restoring whichever context was current before; several renderers (several envs) can
    live in one process and be closed or dropped in any order.
    """

    def __init__(self, model: Any, width: int, height: int, fog: bool = False, skybox: bool = False,
                 max_geoms: int = 2000) -> None:
        """``fog`` and ``skybox`` switch MuJoCo's own fog and sky: off for a camera whose image
        goes through the water model (it needs the clear-water colours and depth), on for
        third-person views."""
        import mujoco

        if width > model.vis.global_.offwidth or height > model.vis.global_.offheight:
            raise ValueError(
                f"render size {width}×{height} exceeds the model's offscreen buffer "
                f"{model.vis.global_.offwidth}×{model.vis.global_.offheight}"
            )
        self._mujoco = mujoco
        self.model = model
        self.width, self.height = width, height
        self._gl: Any = None
        self._pid = os.getpid()
        self._gl = _gl_context(width, height)
        self._scene = mujoco.MjvScene(model, maxgeom=max_geoms)
        self._scene.flags[mujoco.mjtRndFlag.mjRND_FOG] = int(fog)
        self._scene.flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = int(skybox)
        with self._gl.as_current():
            self._context = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
            mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._context)
        self._option = mujoco.MjvOption()
        self._perturb = mujoco.MjvPerturb()
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._viewport = mujoco.MjrRect(0, 0, width, height)
        self._rgb = np.empty((height, width, 3), dtype=np.uint8)
        self._depth_buffer = np.empty((height, width), dtype=np.float32)
        extent = model.stat.extent
        self._near = float(model.vis.map.znear * extent)
        self._far = float(model.vis.map.zfar * extent)

    def _update_scene(self, data: Any, camera: str | int) -> None:
        """Check that this renderer can draw, then build the scene of ``camera`` for the state in ``data``."""
        mujoco = self._mujoco
        if isinstance(camera, int):
            cam_id = camera
        else:
            cam_id = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        if cam_id < 0:
            raise ValueError(f"the scene has no camera named {camera!r}")
        _check_same_process(self._pid)
        if self._gl is None:
            raise RuntimeError("this SceneRenderer is closed; make a new one to render")
        self._camera.fixedcamid = cam_id
        mujoco.mjv_updateScene(
            self.model, data, self._option, self._perturb, self._camera, mujoco.mjtCatBit.mjCAT_ALL, self._scene
        )

    def render_geom_ids(self, data: Any, camera: str | int) -> NDArray[np.int32]:
        """Which geom each pixel of ``camera`` shows: (H, W) int32 geom ids of the model, −1 for none.

        MuJoCo's segmentation pass (each scene object drawn in a flat colour that encodes it,
        no lighting, fog or blending), read back and decoded as ``mujoco.Renderer`` does; the
        same rasterisation as :meth:`render`, so the ids line up with its pixels. Rows top
        to bottom, as :meth:`render`.
        """
        mujoco = self._mujoco
        self._update_scene(data, camera)
        flags = self._scene.flags
        saved = (flags[mujoco.mjtRndFlag.mjRND_SEGMENT], flags[mujoco.mjtRndFlag.mjRND_IDCOLOR])
        flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = 1
        try:
            with self._gl.as_current():
                mujoco.mjr_render(self._viewport, self._scene, self._context)
                mujoco.mjr_readPixels(self._rgb, None, self._viewport, self._context)
        finally:
            flags[mujoco.mjtRndFlag.mjRND_SEGMENT], flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = saved
        colour = np.flipud(self._rgb).astype(np.int32)
        segment = colour[:, :, 0] + (colour[:, :, 1] << 8) + (colour[:, :, 2] << 16)  # 0: background
        geoms = self._scene.geoms[: self._scene.ngeom]
        table = np.full(self._scene.ngeom + 2, -1, dtype=np.int32)  # the last entry: any undecodable colour
        for geom in geoms:
            if geom.segid >= 0 and geom.objtype == mujoco.mjtObj.mjOBJ_GEOM:
                table[geom.segid + 1] = geom.objid
        return table[np.minimum(segment, self._scene.ngeom + 1)]

    def render(self, data: Any, camera: str | int, with_depth: bool = True) -> Frame:
        """Render ``camera`` for the state in ``data`` (kinematics must be current)."""
        mujoco = self._mujoco
        self._update_scene(data, camera)
        with self._gl.as_current():
            mujoco.mjr_render(self._viewport, self._scene, self._context)
            mujoco.mjr_readPixels(self._rgb, self._depth_buffer if with_depth else None, self._viewport, self._context)
        rgb = np.flipud(self._rgb).copy()
        if not with_depth:
            return Frame(rgb, np.full((self.height, self.width), np.inf, dtype=np.float32))
        # OpenGL's depth buffer is hyperbolic in z; invert it (same formula as mujoco.Renderer).
        buffer = np.flipud(self._depth_buffer)
        near, far = self._near, self._far
        depth = near / (1.0 - buffer * (1.0 - near / far))
        depth[buffer >= 1.0 - 1e-7] = np.inf
        return Frame(rgb, depth.astype(np.float32, copy=False))

    def close(self) -> None:
        """Free the GL objects in this renderer's own context, then the context (idempotent).

        In a process forked from the one that made the renderer, nothing is freed: those
        GL objects belong to the parent's driver state, and are kept until the child exits.
        """
        if self._gl is None:
            return
        if self._pid != os.getpid():
            _inherited_gl_objects.append((self._gl, self._context))
        else:
            with self._gl.as_current():  # MjrContext.free deletes GL names of whatever context is current
                self._context.free()
            self._gl.free()
        self._gl = None

    def __del__(self) -> None:
        # Not contextlib.suppress: at interpreter shutdown this module's globals (contextlib among them) may
        # already be None, and a renderer still alive then raised AttributeError from here.
        try:  # noqa: SIM105
            self.close()
        except Exception:  # the GL modules may be gone too
            pass
