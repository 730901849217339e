"""Training and evaluating through rl_zoo3 itself, with the launcher ``python -m sb3_csrl.zoo``."""

from __future__ import annotations

import glob
import os

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.callbacks import LogEveryNTimesteps

import sb3_csrl  # noqa: F401  (registers the environments)
from sb3_csrl import ALGORITHMS, CSRL
from sb3_csrl.zoo import config_path, main

pytest.importorskip("rl_zoo3")
ENV_ID = "CSRL/PickupPlace-v0"


def scalars(folder: str) -> set[str]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    (events,) = glob.glob(os.path.join(folder, "**", "events.out.tfevents.*"), recursive=True)
    accumulator = EventAccumulator(events)
    accumulator.Reload()
    return set(accumulator.Tags()["scalars"])


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """CSRL trained through the launcher with evaluation, checkpoints and TensorBoard."""
    folder = tmp_path_factory.mktemp("zoo")
    main(["train", "--algo", "csrl", "--env", ENV_ID, "-n", "3000", "--eval-freq", "1000", "--eval-episodes", "2",
          "--save-freq", "1000", "-tb", str(folder / "tb"), "-f", str(folder / "logs"), "--seed", "0"])
    return folder


def test_every_algorithm_has_a_packaged_config():
    for algo in [*ALGORITHMS, "dqn", "ppo"]:
        assert config_path(algo) is not None, algo


def test_training_through_rl_zoo_saves_a_model_that_loads(trained):
    run = trained / "logs" / "csrl" / "CSRL-PickupPlace-v0_1"
    model = CSRL.load(run / "CSRL-PickupPlace-v0.zip", env=gym.make(ENV_ID))
    assert model.num_timesteps == 3000
    assert model.predict(np.array([0, 0, 0, 1]), deterministic=True)[0] in range(6)
    assert sorted(p.name for p in run.glob("rl_model_*_steps.zip")) == [f"rl_model_{n}_steps.zip" for n in (1000, 2000, 3000)]
    assert (run / "evaluations.npz").exists()


def test_the_event_file_has_training_evaluation_and_csrl_scalars(trained):
    tags = scalars(str(trained / "tb"))
    for tag in ["rollout/ep_rew_mean", "eval/mean_reward", "csrl/known_fraction", "csrl/replans", "csrl/planning_time",
                "csrl/simulations", "csrl/threshold_raises"]:
        assert tag in tags, tag


@pytest.mark.parametrize("vec_env", ["dummy", pytest.param("subproc", marks=pytest.mark.slow)])
def test_training_with_four_envs(tmp_path, vec_env):
    """rl-zoo's ``n_envs: 4`` (from ``-params``): one model learns from the four envs' steps, with
    rl-zoo's evaluation and checkpoints (their frequencies divided by ``n_envs``, as rl-zoo does)."""
    main(["train", "--algo", "csrl", "--env", ENV_ID, "-n", "2000", "-f", str(tmp_path), "--eval-freq", "1000",
          "--eval-episodes", "1", "--save-freq", "1000", "--seed", "0", "--vec-env", vec_env, "-params", "n_envs:4"])
    run = tmp_path / "csrl" / "CSRL-PickupPlace-v0_1"
    model = CSRL.load(run / "CSRL-PickupPlace-v0.zip")
    assert model.num_timesteps == 2000 and model.core.steps == 2000 and model.n_envs == 4
    assert sorted(p.name for p in run.glob("rl_model_*_steps.zip")) == [f"rl_model_{n}_steps.zip" for n in (1000, 2000)]
    assert (run / "evaluations.npz").exists()


def test_training_continues_a_trained_agent_with_rl_zoo_options(trained, tmp_path):
    """``-i`` (continue), ``-P`` (progress bar), ``--vec-env subproc`` and ``-params``."""
    start = trained / "logs" / "csrl" / "CSRL-PickupPlace-v0_1" / "CSRL-PickupPlace-v0.zip"
    main(["train", "--algo", "csrl", "--env", ENV_ID, "-n", "500", "-i", str(start), "-f", str(tmp_path), "--eval-freq", "-1",
          "-P", "--vec-env", "subproc", "-params", "num_sim:3"])
    model = CSRL.load(tmp_path / "csrl" / "CSRL-PickupPlace-v0_1" / "CSRL-PickupPlace-v0.zip")
    before = CSRL.load(start)
    assert model.num_sim == 3 and model.num_timesteps == 500  # rl-zoo counts the new run's steps anew ...
    assert model.core.steps == before.core.steps + 500  # ... on the model it continued
    assert model.core.model.known_fraction() >= before.core.model.known_fraction()


def test_enjoy_runs_on_the_trained_model(trained, capsys):
    main(["enjoy", "--algo", "csrl", "--env", ENV_ID, "-f", str(trained / "logs"), "-n", "50"])
    assert "Loading" in capsys.readouterr().out


def test_record_video_writes_a_file(trained, tmp_path):
    main(["record_video", "--algo", "csrl", "--env", ENV_ID, "-f", str(trained / "logs"), "-n", "20", "-o", str(tmp_path)])
    assert glob.glob(str(tmp_path / "*.mp4"))


def test_hyperparameter_search_with_two_trials_completes(tmp_path):
    main(["train", "--algo", "csrl", "--env", ENV_ID, "-n", "1000", "-optimize", "--n-trials", "2", "--n-jobs", "1",
          "-f", str(tmp_path), "--eval-episodes", "1"])
    assert glob.glob(str(tmp_path / "csrl" / "report_*.csv"))


def test_a_config_with_an_unknown_key_is_refused_by_name(tmp_path):
    config = tmp_path / "bad.yml"
    config.write_text(f"{ENV_ID}:\n  n_timesteps: 100\n  policy: TabularPolicy\n  fooo: 3\n")
    with pytest.raises(SystemExit, match=r"CSRL takes no \['fooo'\]; it takes \[.*'m'.*\]"):
        main(["train", "--algo", "csrl", "--env", ENV_ID, "--conf-file", str(config), "-f", str(tmp_path)])
    with pytest.raises(SystemExit, match=r"CSRL takes no \['mm'\]"):
        main(["train", "--algo", "csrl", "--env", ENV_ID, "-f", str(tmp_path), "-params", "mm:2"])


def test_dqn_trains_beside_csrl_in_one_tensorboard_folder(trained, tmp_path):
    main(["train", "--algo", "dqn", "--env", ENV_ID, "-n", "600", "-tb", str(tmp_path / "tb"), "-f", str(tmp_path), "--eval-freq", "-1"])
    main(["train", "--algo", "csrl", "--env", ENV_ID, "-n", "600", "-tb", str(tmp_path / "tb"), "-f", str(tmp_path), "--eval-freq", "-1"])
    runs = sorted(os.listdir(tmp_path / "tb" / "CSRL-PickupPlace-v0"))
    assert runs == ["CSRL_1", "DQN_1"]


def test_rl_zoo_s_log_every_n_timesteps_callback_works():
    model = CSRL(ENV_ID, seed=0)
    model.learn(300, callback=LogEveryNTimesteps(n_steps=100))
    assert model.num_timesteps == 300


def test_the_core_never_imports_rl_zoo3():
    import subprocess
    import sys

    code = "import sys, sb3_csrl, csrl_envs; from sb3_csrl import CSRL; CSRL('CSRL/PickupPlace-v0'); assert 'rl_zoo3' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)


def test_the_launcher_trains_csrl_on_minigrid_with_the_packaged_config(tmp_path):
    """``python -m sb3_csrl.zoo train --algo csrl --env CSRL/MiniGrid-DoorKey-5x5-v0`` reads the
    packaged budget (2,000 steps) and saves a model optimal from every start of every layout."""
    pytest.importorskip("minigrid")
    from csrl_envs.minigrid import optimality_gap

    env_id = "CSRL/MiniGrid-DoorKey-5x5-v0"
    main(["train", "--algo", "csrl", "--env", env_id, "-f", str(tmp_path), "--seed", "0", "--eval-freq", "-1"])
    (saved,) = (tmp_path / "csrl").glob("*/CSRL-MiniGrid-DoorKey-5x5-v0.zip")
    env = gym.make(env_id)
    model = CSRL.load(saved, env=env)
    assert model.num_timesteps == 2000
    assert optimality_gap(model, env) == pytest.approx(0.0, abs=1e-12)
