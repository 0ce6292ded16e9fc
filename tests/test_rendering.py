"""Rendering: the onboard camera's projection agrees with K; frames are deterministic."""

import gc

import gymnasium as gym
import numpy as np
import pytest

import diverfollow  # noqa: F401
from diverfollow.camera import CameraIntrinsics
from diverfollow.geometry import opencv_camera_rotation
from diverfollow.rendering import SceneRenderer, gl_backend


@pytest.mark.gl
def test_backend_is_chosen():
    assert gl_backend() in ("egl", "osmesa")


@pytest.mark.gl
def test_projection_matches_the_rendered_image():
    import mujoco

    xml = """<mujoco><visual><global offwidth="320" offheight="240"/><quality shadowsize="0"/>
    <headlight ambient="1 1 1" diffuse="0 0 0"/></visual><worldbody>
    <camera name="cam" pos="0 0 0" xyaxes="0 -1 0 0 0 1" fovy="60"/>
    <geom name="ball" type="sphere" size="0.15" pos="3 0.6 -0.4" rgba="1 1 1 1"/></worldbody></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    renderer = SceneRenderer(model, 320, 240)
    frame = renderer.render(data, "cam")
    renderer.close()
    mask = frame.rgb.mean(axis=2) > 128
    v, u = np.nonzero(mask)
    K = CameraIntrinsics(320, 240, 60.0)
    R = opencv_camera_rotation(data.cam_xmat[0].reshape(3, 3))
    point_cam = R.T @ (model.geom_pos[0] - data.cam_xpos[0])
    expected = K.project(point_cam[None]).pixels[0]
    assert abs(u.mean() - expected[0]) < 0.3 and abs(v.mean() - expected[1]) < 0.3
    # depth along the optical axis at the ball's centre pixel
    z = frame.depth[int(round(expected[1])), int(round(expected[0]))]
    assert z == pytest.approx(point_cam[2] - 0.15, abs=0.03)
    assert np.isinf(frame.depth[0, 0])


@pytest.mark.gl
def test_onboard_render_is_seeded_and_shows_the_diver():
    def frame(seed):
        env = gym.make("diverfollow/Follow-v0", scenario="close", render_mode="rgb_array")
        env.reset(seed=seed)
        image = env.render()
        chase = env.unwrapped.render_camera("chase")
        env.close()
        return image, chase

    a, chase = frame(3)
    b, _ = frame(3)
    assert a.shape == (480, 640, 3) and a.dtype == np.uint8 and chase.shape == (480, 640, 3)
    assert np.array_equal(a, b)
    # the diver is centred at the start: the image centre differs from the water at the top corners
    centre = a[200:280, 280:360].astype(float).mean(axis=(0, 1))
    corner = a[:40, :40].astype(float).mean(axis=(0, 1))
    assert np.abs(centre - corner).max() > 10


def test_a_bad_backend_setting_is_a_clear_error(monkeypatch):
    from diverfollow.rendering import RenderingUnavailable

    monkeypatch.setenv("MUJOCO_GL", "glx-on-mars")
    with pytest.raises(RenderingUnavailable, match="MUJOCO_GL must be 'egl' or 'osmesa'"):
        gl_backend()


def test_falls_back_to_osmesa_when_egl_is_broken():
    import ctypes.util
    import os
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    env["__EGL_VENDOR_LIBRARY_FILENAMES"] = "/nonexistent/egl_vendor.json"  # glvnd finds no EGL driver
    code = (
        "from diverfollow.rendering import gl_backend\n"
        "try:\n    print(gl_backend())\nexcept Exception as e:\n    print(e)"
    )
    result = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    if ctypes.util.find_library("OSMesa"):
        assert result.stdout.strip() == "osmesa", result.stdout + result.stderr
    else:
        assert "libosmesa6" in result.stdout and "libegl1" in result.stdout, result.stdout + result.stderr


def _close_env(seed=3):
    env = gym.make("diverfollow/Follow-v0", scenario="close", render_mode="rgb_array")
    env.reset(seed=seed)
    return env


@pytest.mark.gl
@pytest.mark.parametrize("how", ["close", "garbage_collect"])
def test_freeing_one_renderer_leaves_anothers_frames_unchanged(how):
    from diverfollow.config import make_scenario
    from diverfollow.world.world import ONBOARD_CAMERA, World

    world = World(make_scenario("close"))
    world.reset(np.random.default_rng(0))
    size = (world.intrinsics.width, world.intrinsics.height)
    fresh = SceneRenderer(world.model, *size)
    expected = fresh.render(world.data, ONBOARD_CAMERA)
    fresh.close()
    kept, other = SceneRenderer(world.model, *size), SceneRenderer(world.model, *size)
    kept.render(world.data, ONBOARD_CAMERA)
    other.render(world.data, ONBOARD_CAMERA)
    kept.render(world.data, ONBOARD_CAMERA)  # the kept renderer was the last to draw when the other goes
    if how == "close":
        other.close()
    del other
    gc.collect()
    for _ in range(3):  # the damage showed on alternate renders: look at several
        frame = kept.render(world.data, ONBOARD_CAMERA)
        assert np.array_equal(frame.rgb, expected.rgb)
        assert np.array_equal(frame.depth, expected.depth)
    # a real view, not the broken one (0.05 m, the near plane, everywhere): open water and surfaces metres away
    assert np.isinf(expected.depth).mean() > 0.3 and np.min(expected.depth) > 0.5
    kept.close()
    kept.close()  # idempotent
    with pytest.raises(RuntimeError, match="closed"):
        kept.render(world.data, ONBOARD_CAMERA)


@pytest.mark.gl
@pytest.mark.parametrize("how", ["close", "garbage_collect"])
def test_closing_or_dropping_one_env_leaves_anothers_images_unchanged(how):
    reference = _close_env()
    expected = [reference.render() for _ in range(4)]
    reference.close()
    kept, other = _close_env(), _close_env()
    images = [kept.render()]
    other.render()
    images.append(kept.render())
    if how == "close":
        other.close()
    del other
    gc.collect()
    images += [kept.render() for _ in range(2)]
    kept.close()
    # same seed, same frames: the water model (which needs the depth buffer) survives
    for image, reference_image in zip(images, expected, strict=True):
        assert np.array_equal(image, reference_image)
    assert expected[-1][0].mean() > 30.0  # the top row is lit water, not the black of a lost depth buffer


_FORK_SCRIPT = """
import sys
import gymnasium as gym
import diverfollow


def make():
    return gym.make("diverfollow/Follow-v0", scenario="close", render_mode="rgb_array")


if __name__ == "__main__":
    parent = make()
    parent.reset(seed=0)
    parent.render()  # OpenGL is now started in this process
    for context in ("fork", "spawn"):
        envs = gym.vector.AsyncVectorEnv([make], context=context)
        envs.reset(seed=0)
        try:
            frames = envs.render()
            print(context, "rendered", frames[0].shape)
        except Exception as error:
            print(context, "error", type(error).__name__, error)
        envs.close(terminate=True)
"""


@pytest.mark.gl
@pytest.mark.slow
def test_forked_workers_after_the_parent_rendered_fail_clearly_and_spawn_works(tmp_path):
    import subprocess
    import sys

    script = tmp_path / "fork_after_render.py"
    script.write_text(_FORK_SCRIPT)
    # Without the guard a forked worker hangs in the GL driver: the timeout keeps this test from hanging.
    result = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=240)
    lines = dict(line.split(" ", 1) for line in result.stdout.splitlines() if line.startswith(("fork ", "spawn ")))
    assert lines.get("fork", "").startswith("error RenderingUnavailable"), result.stdout + result.stderr
    assert "forked" in lines["fork"] and 'context="spawn"' in lines["fork"] and "forkserver" in lines["fork"]
    assert lines.get("spawn") == "rendered (480, 640, 3)", result.stdout + result.stderr
