"""``python -m diverfollow.reacquisition``: how long a perception mode takes to find the diver again.

Issue 9's re-acquisition target: after the diver has left the view and come back, a valid
estimate within 1 s of the diver being fully in view again. Each episode of Follow-v0
(scripted follower, ``--scenario``, seeds from ``--seed``) runs this cycle until its time
limit:

1. **follow** for ``--settle-s`` seconds with the scripted follower — on the true pose
   (``--drive truth``, the default: every mode then sees the same manoeuvres, and a mode
   that would lose the diver while following is still measured; the lost timeout is set
   to its maximum, so losing the track does not end the episode) or on the mode's own
   estimate (``--drive estimate``);
2. **look away**: the vehicle yaws at full rate until the diver's true bearing is beyond
   100° (well outside the camera's ±40°), then holds its heading, until the diver has been
   out of view (``info["in_view"]`` false) for ``--away-s`` seconds — long enough that the
   track is gone, not coasting (the filter's ``perception.filter_max_coast_s`` is 2 s);
3. **turn back** towards the diver on the TRUE bearing with the scripted follower's heading
   loop (its bearing gain damped by the vehicle's yaw rate: the turn settles on the diver
   rather than swinging him across the image; the harness drives the vehicle, the
   perception is what is measured) until the diver is *fully in view*: all 16 joints
   inside the image and the diver within the water's visibility range;
4. **re-acquire**: the vehicle keeps turning towards the diver on the true bearing (the
   follower, without an estimate yet, would search elsewhere), and the clock runs from the
   step the diver was fully in view to the first step with a fresh valid estimate (``estimate_valid`` and an
   age below one camera period: a measurement, not a held or predicted estimate). A cycle
   whose estimate does not come back within ``--timeout-s`` counts as a miss. A valid
   estimate can still be wrong (a lifter whose window mixes the diver before and after the
   gap), so the clock also runs to the first fresh estimate within :data:`ACCURATE_SHARE`
   of the true range (at least :data:`ACCURATE_MIN_M`) of the diver: the *accurate* latency.

Reports per mode: cycles, re-acquired, misses, the latency's median, p95 and maximum (s),
the share re-acquired within the target (1 s), and the same for the accurate latency;
writes ``OUT/report.json`` atomically and prints a table. Deterministic per seed like the
modes themselves.
"""

from __future__ import annotations

import dataclasses
import math
import shlex
import sys
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

import diverfollow  # noqa: F401  (registers the environments)
from diverfollow.cli import error_exit, option, parse_options
from diverfollow.config import make_scenario, parse_scenario_names, parse_set_args
from diverfollow.envs.observation import controller_view
from diverfollow.envs.perception_modes import PERCEPTION_MODES
from diverfollow.io import check_output_dir, write_json
from diverfollow.policies.scripted import FollowGains

#: The issue's target: a fresh valid estimate within this long of the diver being fully in view (s).
TARGET_S = 1.0
#: An accurate estimate: position error within this share of the true range ...
ACCURATE_SHARE = 0.1
#: ... or this many metres, whichever is larger.
ACCURATE_MIN_M = 0.3
#: Looking away, the vehicle turns until the diver's bearing is beyond this (rad); the camera
#: sees ±40° across (640×480 at 64° vertical).
_AWAY_BEARING_RAD = math.radians(100.0)


@dataclass
class ReacquisitionOptions:
    """Options of ``python -m diverfollow.reacquisition``."""

    perception: str = option("full", f"perception modes, comma-separated ({', '.join(PERCEPTION_MODES)})")
    scenario: str = option("medium", "scenario presets, comma-separated")
    episodes: int = option(3, "episodes per scenario; episode i uses seed + i")
    seed: int = option(0, "seed of the first episode")
    settle_s: float = option(6.0, "seconds of following before each look-away")
    away_s: float = option(3.0, "seconds the diver stays out of view in each look-away")
    timeout_s: float = option(5.0, "seconds after the diver is fully in view again before a cycle is a miss")
    drive: str = option("truth", "what the follower acts on: the true pose (the same manoeuvres for every mode) or "
                        "the mode's own estimate", choices=("truth", "estimate"))  # fmt: skip
    set: list[str] = option(None, "scenario override key=value (repeatable)", repeat=True)
    out: str = option("runs/reacquisition", "output folder")
    quiet: bool = option(False, "no per-episode lines")

    def __post_init__(self) -> None:
        for name in ("settle_s", "away_s", "timeout_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"--{name.replace('_', '-')} must be a positive number of seconds, got {value!r}")
        if self.episodes < 1:
            raise ValueError(f"--episodes must be at least 1, got {self.episodes}")
        for name in self.modes:
            if name not in PERCEPTION_MODES:
                raise ValueError(f"--perception must name modes from {{{', '.join(PERCEPTION_MODES)}}}, "
                                 f"got {name!r}")  # fmt: skip
        parse_scenario_names(self.scenario)
        parse_set_args(self.set)

    @property
    def modes(self) -> list[str]:
        return [name.strip() for name in self.perception.split(",") if name.strip()]


def _fully_in_view(world: Any) -> bool:
    return bool(np.all(world.diver_projection().in_image)) and world.diver_within_visibility()


def _elapsed(start_s: float, now_s: float) -> float:
    """Seconds from ``start_s`` to ``now_s``, to the microsecond: the env's clock adds up 0.1 s steps, and ten
    of them must read 1.0 s, not 1.0000000000000142 (which would miss the 1 s target)."""
    return round(now_s - start_s, 6)


def _turn_towards(bearing_rad: float, observation: np.ndarray, gains: FollowGains) -> float:
    """Normalised yaw towards the diver's true bearing: the scripted follower's PD heading loop (its bearing
    gain, damped by the vehicle's own yaw rate), so that the turn back settles on the diver instead of
    swinging it across the image."""
    yaw_rate = controller_view(np.asarray(observation, dtype=np.float64)).yaw_rate
    return float(np.clip(gains.bearing_gain * bearing_rad - gains.yaw_rate_damping * yaw_rate, -1.0, 1.0))


def run_cycles(env: gym.Env, policy: Any, seed: int, options: ReacquisitionOptions) -> list[dict[str, Any]]:
    """One episode of follow / look away / turn back / re-acquire cycles (module docstring); one record per cycle.

    The turn back uses ``policy.gains`` (a :class:`~diverfollow.policies.scripted.ScriptedFollower`'s) where it
    has them, else the scripted follower's default gains."""
    from diverfollow.envs.perception_modes import OraclePerception

    gains = getattr(policy, "gains", None) or FollowGains()

    observation, info = env.reset(seed=seed)
    policy.reset()
    world = env.unwrapped.world  # type: ignore[attr-defined]
    truth = OraclePerception()
    truth.reset(world, np.random.default_rng(0))
    period = 1.0 / world.scenario.camera.rate_hz
    phase, since, back_at = "follow", info["time_s"], 0.0
    cycle: dict[str, Any] = {}  # the latencies of the cycle being re-acquired
    cycles: list[dict[str, Any]] = []
    while True:
        if phase == "follow":
            if options.drive == "truth":
                observation = env.unwrapped.observation_for(truth.update(world, None))  # type: ignore[attr-defined]
            action = policy(observation)
        elif phase == "away":  # turn until the diver is well behind the camera's field of view, then hold
            turn = 1.0 if abs(info["bearing_rad"]) < _AWAY_BEARING_RAD else 0.0
            action = np.array([0.0, 0.0, 0.0, turn], dtype=np.float32)
        else:  # "back" and "reacquire": the follower's heading loop on the true bearing
            action = np.array([0.0, 0.0, 0.0, _turn_towards(info["bearing_rad"], observation, gains)], dtype=np.float32)
        observation, _, terminated, truncated, info = env.step(action)
        now = info["time_s"]
        if phase == "follow" and now - since >= options.settle_s and _fully_in_view(world):
            phase, since = "away", math.inf
        elif phase == "away":
            since = min(since, now) if not info["in_view"] else math.inf
            if now - since >= options.away_s:
                phase = "back"
        elif phase == "back" and _fully_in_view(world):
            phase, back_at, cycle = "reacquire", now, {}
        if phase == "reacquire":
            fresh = info["estimate_valid"] and info["estimate_age_s"] < period - 1e-9
            if fresh and cycle.get("latency_s") is None:
                cycle["latency_s"] = _elapsed(back_at, now)
            limit = max(ACCURATE_MIN_M, ACCURATE_SHARE * float(np.linalg.norm(info["true_diver_position_camera"])))
            if fresh and info["estimate_position_error_m"] <= limit:
                cycle["accurate_latency_s"] = _elapsed(back_at, now)
            if "accurate_latency_s" in cycle or now - back_at > options.timeout_s:
                cycles.append({"seed": seed, "fully_in_view_s": back_at, "latency_s": cycle.get("latency_s"),
                               "accurate_latency_s": cycle.get("accurate_latency_s")})  # fmt: skip
                phase, since, cycle = "follow", now, {}
        if terminated or truncated:
            if phase == "reacquire":  # the episode ended before the estimate came back or the timeout ran out
                cycles.append({"seed": seed, "fully_in_view_s": back_at, "latency_s": cycle.get("latency_s"),
                               "accurate_latency_s": None, "cut_short": True})  # fmt: skip
            return cycles


def _latency_figures(cycles: list[dict[str, Any]], key: str) -> dict[str, Any]:
    latencies = np.array([c[key] for c in cycles if c[key] is not None], dtype=np.float64)
    figures: dict[str, Any] = {"reacquired": int(latencies.size), "misses": len(cycles) - int(latencies.size),
                               "median_s": None, "p95_s": None, "max_s": None,
                               "within_target": float(np.sum(latencies <= TARGET_S) / len(cycles)) if cycles else None}
    if latencies.size:
        figures.update(median_s=float(np.median(latencies)), p95_s=float(np.percentile(latencies, 95)),
                       max_s=float(latencies.max()))  # fmt: skip
    return figures


def summarise(cycles: list[dict[str, Any]]) -> dict[str, Any]:
    """Counts and latency figures of one mode's cycles: to a valid and to an accurate fresh estimate."""
    return {"cycles": len(cycles), "valid": _latency_figures(cycles, "latency_s"),
            "accurate": _latency_figures(cycles, "accurate_latency_s")}


def run(options: ReacquisitionOptions) -> dict[str, Any]:
    """Every mode's cycles over the scenarios' episodes, and their summaries."""
    from diverfollow.eval import EvalOptions, make_perception_mode
    from diverfollow.policies.scripted import ScriptedFollower

    overrides = dict(parse_set_args(options.set))
    if options.drive == "truth":
        overrides.setdefault("follow.lost_timeout_s", "120")  # the mode's lost track must not end the episode
    results: dict[str, Any] = {}
    for mode in options.modes:
        cycles: list[dict[str, Any]] = []
        for scenario_name in parse_scenario_names(options.scenario):
            scenario = make_scenario(scenario_name, overrides)
            perception = make_perception_mode(EvalOptions(perception=mode))
            env = gym.make("diverfollow/Follow-v0", perception=perception, scenario=scenario,
                           max_episode_steps=scenario.max_episode_steps)  # fmt: skip
            try:
                policy = ScriptedFollower.from_scenario(scenario)
                for index in range(options.episodes):
                    found = run_cycles(env, policy, options.seed + index, options)
                    cycles += [{"scenario": scenario_name, **c} for c in found]
                    if not options.quiet:
                        latencies = ", ".join(
                            "miss" if c["latency_s"] is None else f"{c['latency_s']:.1f} s"
                            + ("" if c["accurate_latency_s"] is None else f" ({c['accurate_latency_s']:.1f} s)")
                            for c in found
                        )
                        print(f"{mode} {scenario_name} seed {options.seed + index}: {latencies or 'no cycle'}",
                              flush=True)  # fmt: skip
            finally:
                env.close()
        results[mode] = {"summary": summarise(cycles), "cycles": cycles}
    return results


def table(results: dict[str, Any]) -> str:
    """The summaries as a Markdown table: one row per mode and kind of latency."""
    columns = ["mode", "latency to", "cycles", "re-acquired", "misses", "median (s)", "p95 (s)", "max (s)",
               f"within {TARGET_S:g} s"]  # fmt: skip
    lines = ["| " + " | ".join(columns) + " |", "|" + " --- |" * len(columns)]

    def cell(value: float | None) -> str:
        return "—" if value is None else f"{value:.2f}"

    for mode, result in results.items():
        summary = result["summary"]
        for kind in ("valid", "accurate"):
            s = summary[kind]
            within = "—" if s["within_target"] is None else f"{100 * s['within_target']:.0f} %"
            figures = " | ".join(cell(s[key]) for key in ("median_s", "p95_s", "max_s"))
            lines.append(f"| {mode} | {kind} estimate | {summary['cycles']} | {s['reacquired']} | {s['misses']} | "
                         f"{figures} | {within} |")  # fmt: skip
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else list(argv)
    try:
        options = parse_options(ReacquisitionOptions, args, __doc__.splitlines()[0])
        out = check_output_dir(options.out, "--out")
    except ValueError as error:
        raise error_exit(error) from None
    command = " ".join(shlex.quote(a) for a in ["python", "-m", "diverfollow.reacquisition", *args])
    try:
        results = run(options)
    except (KeyError, ValueError, OSError) as error:  # a bad --set key or value, weights that do not load
        raise error_exit(error) from None
    write_json(out / "report.json", {"command": command, "options": dataclasses.asdict(options),
                                     "target_s": TARGET_S, "modes": results})  # fmt: skip
    print(table(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
