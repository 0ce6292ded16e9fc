"""Make the README's two figures: the data-flow diagram and one onboard camera frame.

Run from the repository root: ``python docs/make_figures.py`` (writes ``docs/dataflow.png``
and ``docs/onboard.png``; the frame is seeded, so a rerun gives the same picture up to the
renderer's rounding).
"""

from __future__ import annotations

import io
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
from matplotlib.patches import FancyArrowPatch, FancyBboxPatch

from diverfollow.io import write_atomic

DOCS = Path(__file__).resolve().parent

#: (label, room) of each stage, in data-flow order.
STAGES: tuple[tuple[str, str], ...] = (
    ("MuJoCo world\nAUV · diver · water", "diverfollow.world"),
    ("onboard frame\n640×480, 10 Hz", "diverfollow.world"),
    ("2D keypoints\n16 joints", "perception"),
    ("VideoPose5CH\ncausal lifter, 243 f", "perception"),
    ("limb scale ·\ntorso frame · PnP", "perception"),
    ("Kalman filter\nworld frame", "perception"),
    ("observation\n23 floats", "envs"),
    ("policy\nscripted / SB3", "policies"),
    ("eval\nclosed-loop score", "diverfollow.eval"),
)
ROOM_COLOURS = {
    "diverfollow.world": "#cfe3f5",
    "perception": "#fde2c4",
    "envs": "#d7f0d2",
    "policies": "#eadcf5",
    "diverfollow.eval": "#f3f3f3",
}


def _save(figure: plt.Figure, path: Path) -> None:
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=100)
    plt.close(figure)
    write_atomic(path, buffer.getvalue())


def dataflow_figure(path: Path) -> None:
    """Boxes for the stages, coloured by the room (package) that holds them; arrows for the flow."""
    figure, axes = plt.subplots(figsize=(10.0, 2.6))
    axes.set_xlim(0, len(STAGES))
    axes.set_ylim(-0.1, 2.6)
    axes.axis("off")
    width, height, y = 0.86, 1.1, 1.0
    for i, (label, room) in enumerate(STAGES):
        x = i + (1 - width) / 2
        axes.add_patch(FancyBboxPatch((x, y), width, height, boxstyle="round,pad=0.02",
                                      facecolor=ROOM_COLOURS[room], edgecolor="#555555"))
        axes.text(x + width / 2, y + height / 2, label, ha="center", va="center", fontsize=7.5)
        if i + 1 < len(STAGES):
            axes.add_patch(FancyArrowPatch((x + width, y + height / 2), (x + 1, y + height / 2),
                                           arrowstyle="-|>", mutation_scale=9, color="#333333"))
    # the action closes the loop from the policy back to the world
    axes.add_patch(FancyArrowPatch((7.5, y), (0.5, y), connectionstyle="arc3,rad=-0.12",
                                   arrowstyle="-|>", mutation_scale=9, color="#333333"))
    axes.text(4.0, 0.3, "thrust command (surge, sway, heave, yaw)", ha="center", fontsize=7.5)
    for j, (room, colour) in enumerate(ROOM_COLOURS.items()):
        axes.add_patch(FancyBboxPatch((0.1 + 1.8 * j, 2.25), 0.25, 0.2, boxstyle="square,pad=0",
                                      facecolor=colour, edgecolor="#555555"))
        axes.text(0.42 + 1.8 * j, 2.35, room, va="center", fontsize=7.5)
    figure.tight_layout()
    _save(figure, path)


def onboard_figure(path: Path, seed: int = 0, steps: int = 30) -> None:
    """One onboard frame of ``Follow-v0`` on ``close`` after ``steps`` steps of the scripted follower."""
    import gymnasium as gym

    import diverfollow  # noqa: F401  (registers the env)
    from diverfollow.policies.scripted import ScriptedFollower

    env = gym.make("diverfollow/Follow-v0", scenario="close", render_mode="rgb_array")
    policy = ScriptedFollower.from_scenario(env.unwrapped.scenario)
    obs, _ = env.reset(seed=seed)
    for _ in range(steps):
        obs, *_ = env.step(policy.act(obs))
    frame = env.render()
    env.close()
    figure = plt.figure(figsize=(frame.shape[1] / 200, frame.shape[0] / 200))
    figure.figimage(frame[::2, ::2], resize=True)
    _save(figure, path)


def main() -> None:
    dataflow_figure(DOCS / "dataflow.png")
    onboard_figure(DOCS / "onboard.png")


if __name__ == "__main__":
    main()
