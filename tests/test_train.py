"""python -m diverfollow.train on a tiny budget, the policy file format and loader, residual actions, eval --compare."""

import json
import zipfile

import gymnasium as gym
import numpy as np
import pytest

from diverfollow import eval as evaluate
from diverfollow import train
from diverfollow.config import make_scenario
from diverfollow.policies.scripted import ScriptedFollower
from diverfollow.policies.trained import (
    METADATA_MEMBER,
    GoalObservation,
    ResidualAction,
    load_policy,
    residual_command,
    task_goal,
)

#: 3-s episodes (30 steps), 64-step PPO rollouts: a run of 128 steps takes ~2 s.
TINY = ["--scenario", "medium", "--workers", "1", "--set", "episode.duration_s=3", "--hyper", "n_steps=64",
        "--hyper", "batch_size=32", "--hyper", "n_epochs=2", "--eval-freq", "64", "--eval-episodes", "1",
        "--checkpoint-freq", "64", "--quiet"]  # fmt: skip


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory):
    out = tmp_path_factory.mktemp("train") / "run"
    assert train.main([*TINY, "--timesteps", "128", "--residual", "0.5", "--out", str(out)]) == 0
    return out


@pytest.mark.slow
def test_tiny_run_writes_policy_card_checkpoints_and_logs(trained):
    card = (trained / "policy.md").read_text()
    assert "timesteps: 128" in card and "--timesteps 128" in card and "| `n_steps` | 64 |" in card
    assert "residual on the scripted controller" in card
    evaluations = json.loads((trained / "evaluations.json").read_text())
    assert [e["timesteps"] for e in evaluations] == [64, 128]
    assert (trained / "best_policy.zip").is_file()
    assert sorted(p.name for p in (trained / "checkpoints").iterdir()) == [
        "rl_model_128_steps.zip", "rl_model_64_steps.zip",
        "rl_model_vecnormalize_128_steps.pkl", "rl_model_vecnormalize_64_steps.pkl",
    ]  # fmt: skip
    assert any((trained / "tb").rglob("events.out.tfevents.*"))
    with zipfile.ZipFile(trained / "policy.zip") as archive:
        record = json.loads(archive.read(METADATA_MEMBER))
    assert record["timesteps"] == 128 and record["observation_size"] == 25
    assert record["goal_keys"] == ["follow.standoff_m", "follow.vertical_offset_m"]


@pytest.mark.slow
def test_policy_normalisation_is_the_training_statistics(trained):
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    scenario = make_scenario("medium")
    policy = load_policy(str(trained / "policy.zip"), "follow", scenario)
    dummy = DummyVecEnv([lambda: GoalObservation(gym.make("diverfollow/Follow-v0", scenario=scenario), "follow")])
    stats = VecNormalize.load(str(trained / "checkpoints" / "rl_model_vecnormalize_128_steps.pkl"), dummy)
    np.testing.assert_allclose(policy.normalisation.mean, stats.obs_rms.mean)
    np.testing.assert_allclose(policy.normalisation.var, stats.obs_rms.var)
    observation = np.linspace(-1.0, 1.0, 25).astype(np.float32)
    np.testing.assert_allclose(policy.normalisation.apply(observation), stats.normalize_obs(observation), atol=1e-6)
    dummy.close()


@pytest.mark.slow
def test_loaded_policy_is_deterministic_and_bounded(trained):
    scenario = make_scenario("medium", {"episode.duration_s": 3})
    env = gym.make("diverfollow/Follow-v0", perception="noise", scenario=scenario)
    actions = []
    for _ in range(2):
        policy = load_policy(str(trained / "policy.zip"), "follow", scenario)
        observation, _ = env.reset(seed=5)
        policy.reset()
        run = []
        for _ in range(10):
            action = policy(observation)
            observation, *_ = env.step(action)
            run.append(action)
        actions.append(np.array(run))
    assert actions[0].dtype == np.float32 and np.all(np.abs(actions[0]) <= 1.0)
    np.testing.assert_array_equal(actions[0], actions[1])
    expected = np.array([scenario.follow.standoff_m, scenario.follow.vertical_offset_m], dtype=np.float32)
    np.testing.assert_array_equal(task_goal("follow", scenario), expected)


@pytest.mark.slow
def test_resume_continues_from_the_newest_checkpoint_and_refuses_other_options(trained, tmp_path):
    import shutil

    out = tmp_path / "run"
    shutil.copytree(trained, out)
    (out / "checkpoints" / "rl_model_128_steps.zip").unlink()  # the newest complete pair is then 64 steps
    argv = [*TINY, "--residual", "0.5", "--out", str(out), "--resume"]
    with pytest.raises(SystemExit, match=r"error: --resume: options differ .* --seed 0 -> 1"):
        train.main([*argv, "--timesteps", "192", "--seed", "1"])
    assert train.main([*argv, "--timesteps", "192"]) == 0
    evaluations = json.loads((out / "evaluations.json").read_text())
    assert [e["timesteps"] for e in evaluations] == [64, 128, 128, 192]  # the history, then the resumed run's
    with zipfile.ZipFile(out / "policy.zip") as archive:
        assert json.loads(archive.read(METADATA_MEMBER))["timesteps"] == 192


def test_residual_action_with_zero_action_is_the_scripted_controller():
    scenario = make_scenario("medium", {"episode.duration_s": 2})
    residual = ResidualAction(gym.make("diverfollow/Follow-v0", scenario=scenario), "follow", 0.5)
    plain = gym.make("diverfollow/Follow-v0", scenario=scenario)
    scripted = ScriptedFollower.from_scenario(scenario)
    a, _ = residual.reset(seed=3)
    b, _ = plain.reset(seed=3)
    scripted.reset()
    for _ in range(20):
        a, *_ = residual.step(np.zeros(4, dtype=np.float32))
        b, *_ = plain.step(scripted(b))
        np.testing.assert_array_equal(a, b)
    command = residual_command(np.array([0.9, -0.2, 0.0, -1.0]), np.array([0.5, 1.0, -1.0, -1.0]), 0.5)
    np.testing.assert_allclose(command, [1.0, 0.3, -0.5, -1.0])


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--scenario", "medium,long", "--workers", "3"], r"--workers must be 0 \(the cores\) or a positive multiple"),
        (["--hyper", "bogus=1"], "--hyper 'bogus' is not a ppo hyperparameter"),
        (["--hyper", "n_steps=many"], r"--hyper n_steps \(ppo\) must be an integer, got 'many'"),
        (["--hyper", "learning_rate=-1"], "must be a positive finite number"),
        (["--timesteps", "0"], "--timesteps must be at least 1, got 0"),
        (["--residual", "-1"], "--residual must be a number >= 0"),
        (["--set", "follow.standoff_m=99"], "follow.standoff_m"),
        (["--error-model", "x.json", "--perception", "oracle"], "--error-model applies to --perception noise"),
    ],
)
def test_train_refuses_bad_options_in_one_line(tmp_path, argv, message):
    with pytest.raises(SystemExit, match=message) as raised:
        train.main([*argv, "--out", str(tmp_path / "run"), "--quiet"])
    assert str(raised.value).startswith("error: ") and "\n" not in str(raised.value)
    assert not (tmp_path / "run").exists()


def test_train_refuses_a_task_whose_env_is_not_registered(tmp_path, monkeypatch):
    from diverfollow.policies import sb3_training

    monkeypatch.setitem(sb3_training.TASK_ENV_IDS, "follow", "diverfollow/NotThere-v0")
    with pytest.raises(SystemExit, match="needs diverfollow/NotThere-v0, which this installation does not register"):
        train.main(["--out", str(tmp_path / "run")])


def test_load_policy_refuses_missing_corrupt_and_foreign_files(tmp_path):
    scenario = make_scenario("medium")
    with pytest.raises(ValueError, match="no such file"):
        load_policy(str(tmp_path / "absent.zip"), "follow", scenario)
    junk = tmp_path / "junk.zip"
    junk.write_bytes(b"not a zip at all")
    with pytest.raises(ValueError, match="not a readable policy zip"):
        load_policy(str(junk), "follow", scenario)
    foreign = tmp_path / "foreign.zip"
    with zipfile.ZipFile(foreign, "w") as archive:
        archive.writestr("data", "{}")
    with pytest.raises(ValueError, match=f"has no {METADATA_MEMBER}: not a diverfollow policy"):
        load_policy(str(foreign), "follow", scenario)


@pytest.mark.slow
def test_load_policy_refuses_damaged_weights_and_another_task(trained, tmp_path):
    scenario = make_scenario("medium")
    damaged = tmp_path / "damaged.zip"
    with zipfile.ZipFile(trained / "policy.zip") as source, zipfile.ZipFile(damaged, "w") as target:
        for item in source.namelist():
            data = source.read(item)
            target.writestr(item, data[: len(data) // 2] if item == "policy.pth" else data)
    with pytest.raises(ValueError, match="the network's weights do not load"):
        load_policy(str(damaged), "follow", scenario)
    with pytest.raises(ValueError, match="was trained for --task follow, not station"):
        load_policy(str(trained / "policy.zip"), "station", scenario)


@pytest.mark.slow
def test_eval_compare_pairs_policies_on_the_same_seeds(trained, tmp_path):
    out = tmp_path / "compare"
    argv = ["--compare", f"scripted,{trained / 'policy.zip'}", "--perception", "oracle,noise",
            "--scenario", "medium", "--episodes", "2", "--seed", "4", "--set", "episode.duration_s=2", "--quiet",
            "--out", str(out)]  # fmt: skip
    assert evaluate.main(argv) == 0
    comparison = json.loads((out / "report.json").read_text())["compare"]
    assert [(c["policy"].rsplit("/", 1)[-1], c["perception"]) for c in comparison["cells"]] == [
        ("scripted", "oracle"), ("scripted", "noise"), ("policy.zip", "oracle"), ("policy.zip", "noise"),
    ]  # fmt: skip
    scripted_noise = json.loads((out / "scripted-noise" / "report.json").read_text())
    assert [row["seed"] for row in scripted_noise["episodes"]] == [4, 5]
    pair = next(p for p in comparison["paired"] if p["perception"] == "noise")
    per_episode = [c["scenarios"]["medium"]["range_error_rms_m"]["per_episode"] for c in comparison["cells"]
                   if c["perception"] == "noise"]  # fmt: skip
    difference = np.subtract(per_episode[1], per_episode[0])
    assert pair["mean_difference"] == pytest.approx(difference.mean())
    assert pair["lower_on"] == int((difference < 0).sum())
    assert "range_error_rms_m" in comparison["table"] and (out / "compare.md").is_file()


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--compare", "scripted,scripted"], "--compare names scripted more than once"),
        (["--compare", "scripted", "--perception", "oracle"], "--compare needs two cells or more"),
        (["--compare", "scripted", "--perception", "oracle,psychic"], "--perception must be modes from"),
        (["--perception", "oracle,noise"], "several modes need --compare"),
        (["--policy", "rl-nothing.zip"], "policy 'rl-nothing.zip': no such file"),
    ],
)
def test_eval_refuses_bad_policy_and_compare_options(tmp_path, argv, message):
    with pytest.raises(SystemExit, match=message) as raised:
        evaluate.main([*argv, "--episodes", "1", "--quiet", "--out", str(tmp_path / "e")])
    assert str(raised.value).startswith("error: ") and "\n" not in str(raised.value)


def test_a_shipped_name_without_its_file_is_one_clear_error(tmp_path, monkeypatch):
    from diverfollow.policies import trained

    monkeypatch.setattr(trained, "TRAINED_DIR", tmp_path)
    with pytest.raises(ValueError, match=r"policy 'rl-follow' is not shipped in this installation \(.*rl-follow.zip is "
                                         r"missing\)"):  # fmt: skip
        load_policy("rl-follow", "follow", make_scenario("medium"))


@pytest.mark.parametrize(
    ("name", "task", "env_id", "preset"),
    [("rl-follow", "follow", "diverfollow/Follow-v0", "long"),
     ("rl-station", "station", "diverfollow/StationKeep-v0", "current")],
)  # fmt: skip
def test_the_shipped_policy_loads_by_name_and_acts_within_bounds(name, task, env_id, preset):
    from diverfollow.policies.trained import SHIPPED_POLICIES, TRAINED_DIR

    assert (TRAINED_DIR / SHIPPED_POLICIES[name]).with_suffix(".md").is_file()  # every shipped policy has its card
    scenario = make_scenario(preset, {"episode.duration_s": 2})
    policy = load_policy(name, task, scenario)
    assert policy.record["format"] == "diverfollow.policy/1" and policy.base is not None
    env = gym.make(env_id, perception="noise", scenario=scenario)
    observation, _ = env.reset(seed=0)
    policy.reset()
    for _ in range(20):
        action = policy(observation)
        assert action.shape == (4,) and np.all(np.abs(action) <= 1.0)
        observation, _, terminated, _, _ = env.step(action)
        assert not terminated


@pytest.mark.parametrize(
    ("vec_env", "cores", "n_envs", "expected"),
    [("auto", 2, 2, False), ("auto", 8, 4, True), ("auto", 8, 1, False), ("subprocess", 2, 2, True),
     ("subprocess", 8, 1, False), ("in-process", 8, 4, False)],
)  # fmt: skip
def test_vec_env_auto_keeps_the_envs_in_process_on_two_cores(vec_env, cores, n_envs, expected, monkeypatch):
    from diverfollow.policies import sb3_training

    monkeypatch.setattr(sb3_training.os, "cpu_count", lambda: cores)
    options = sb3_training.TrainOptions(vec_env=vec_env)
    assert sb3_training.steps_in_subprocesses(options, n_envs) is expected


def test_a_vec_env_that_is_not_a_choice_is_refused():
    with pytest.raises(SystemExit):
        train.main([*TINY, "--vec-env", "threads", "--out", "unused"])
