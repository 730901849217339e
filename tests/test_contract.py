"""The SB3 contract, the same for every algorithm here (as SB3's ``test_save_load.py`` runs
over its ``MODEL_LIST``): learn, predict one state and a batch, callbacks that stop training,
predict without side effects, SB3's evaluation, TensorBoard scalars, save/load continuation.
"""

from __future__ import annotations

import inspect
import os

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor

import sb3_csrl  # registers the environments
from conftest import StopAfter, assert_same_state, continue_on_a_fresh_env, learned_state
from csrl_envs.pickup_place import pickup_place_exact_model
from sb3_csrl import CSRL, RMAXQ, FactoredEpsilonGreedy, FactoredRMAX
from sb3_csrl.execution import CSRLCore

ENV_ID = "CSRL/PickupPlace-v0"
ALGORITHMS = list(sb3_csrl.ALGORITHMS.values())  # a new baseline entered there is covered here
CSRL_SCALARS = ["csrl/known_fraction", "csrl/replans", "csrl/planning_time", "csrl/simulations", "csrl/threshold_raises"]
OWN_SCALARS = {CSRL: CSRL_SCALARS, FactoredRMAX: CSRL_SCALARS, FactoredEpsilonGreedy: CSRL_SCALARS, RMAXQ: ["rmaxq/known_pairs", "rmaxq/planning_time", "rmaxq/solves"]}


def all_states() -> np.ndarray:
    exact = pickup_place_exact_model()
    return exact.features(np.arange(exact.n_states))


@pytest.fixture(scope="module", params=ALGORITHMS, ids=lambda cls: cls.__name__)
def trained(request):
    """A model of each algorithm trained for a few thousand steps (shared, not modified)."""
    return request.param(ENV_ID, seed=1).learn(3_000)


@pytest.mark.parametrize("deterministic", [True, False], ids=["deployed", "exploring"])
def test_predict_one_state_and_a_batch(trained, deterministic):
    states = all_states()
    batch, state = trained.predict(states[:50], deterministic=deterministic)
    assert batch.shape == (50,) and state is None and trained.action_space.contains(int(batch[0]))
    single, _ = trained.predict(states[7], deterministic=deterministic)
    assert np.ndim(single) == 0 and single == batch[7]
    if deterministic:
        np.testing.assert_array_equal(batch, trained.deployed_actions(states[:50]))
    else:
        np.testing.assert_array_equal(batch, trained.greedy_actions(states[:50]))
    with pytest.raises(ValueError, match="shape"):
        trained.predict(np.zeros(3, dtype=np.int64))
    with pytest.raises(ValueError, match="'object'"):
        trained.predict(np.array([0, 8, 0, 0]))


def test_predict_changes_nothing_the_learner_keeps(trained):
    before = learned_state(trained)
    rng = trained.rng.bit_generator.state
    trained.predict(all_states(), deterministic=True)
    trained.predict(all_states(), deterministic=False)
    assert_same_state(learned_state(trained), before)
    assert trained.rng.bit_generator.state == rng


def test_sb3_evaluation_works(trained):
    mean, _ = evaluate_policy(trained, Monitor(gym.make(ENV_ID)), n_eval_episodes=3)
    assert np.isfinite(mean)


@pytest.mark.parametrize("cls", ALGORITHMS, ids=lambda cls: cls.__name__)
def test_a_callback_gets_every_step_and_stops_training(cls):
    callback = StopAfter(25)
    model = cls(ENV_ID, seed=0).learn(1_000, callback=callback)
    assert callback.calls == 25 and model.num_timesteps == 25


@pytest.mark.parametrize("cls", ALGORITHMS, ids=lambda cls: cls.__name__)
def test_the_progress_bar_runs(cls):
    assert cls(ENV_ID, seed=0).learn(200, progress_bar=True).num_timesteps == 200


@pytest.mark.parametrize("cls", ALGORITHMS, ids=lambda cls: cls.__name__)
def test_tensorboard_scalars(cls, tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    cls(ENV_ID, seed=0, tensorboard_log=str(tmp_path)).learn(2_000, log_interval=1)
    (run,) = os.listdir(tmp_path)
    assert run.startswith(cls.__name__)
    events = EventAccumulator(str(tmp_path / run))
    events.Reload()
    tags = set(events.Tags()["scalars"])
    own = OWN_SCALARS[cls]
    for tag in ["rollout/ep_rew_mean", "rollout/ep_len_mean", "time/fps", "time/total_timesteps", *own]:
        assert tag in tags, tag
    known = [e.value for e in events.Scalars(own[0])]
    assert known == sorted(known) and known[-1] > 0


def test_save_load_round_trip(trained, tmp_path):
    trained.save(tmp_path / "model")  # ".zip" is added
    loaded = type(trained).load(tmp_path / "model.zip", env=gym.make(ENV_ID))
    assert type(loaded) is type(trained)
    assert (loaded.m, loaded.gamma, loaded.r_max, loaded.num_timesteps) == (trained.m, trained.gamma, trained.r_max, trained.num_timesteps)
    assert loaded.rng.bit_generator.state == trained.rng.bit_generator.state
    assert_same_state(learned_state(loaded), learned_state(trained))
    states = all_states()
    np.testing.assert_array_equal(loaded.predict(states)[0], trained.predict(states)[0])


CONTINUATIONS = [(cls, ENV_ID) for cls in ALGORITHMS] + [
    (CSRL, "CSRL/PickupPlace2-v0"),  # task selection by simulation: a loaded model's cache starts empty
    (CSRL, "CSRL/Household-v0"),  # Multi-CSRL
]


@pytest.mark.parametrize(("cls", "env_id"), CONTINUATIONS, ids=lambda x: getattr(x, "__name__", x))
def test_a_loaded_model_continues_exactly_like_the_original(cls, env_id, tmp_path):
    original = cls(env_id, seed=5).learn(1_500)
    original.save(tmp_path / "m.zip")
    loaded = cls.load(tmp_path / "m.zip")
    rewards = [continue_on_a_fresh_env(model, env_id, 1_500) for model in (original, loaded)]
    assert loaded.num_timesteps == original.num_timesteps == 3_000
    assert rewards[0] == rewards[1]
    assert_same_state(learned_state(loaded), learned_state(original))


@pytest.mark.parametrize("cls", ALGORITHMS, ids=lambda cls: cls.__name__)
def test_seeded_runs_are_reproducible(cls):
    a, b = (cls(ENV_ID, seed=3).learn(2_000) for _ in range(2))
    assert a.env.env_method("get_episode_rewards") == b.env.env_method("get_episode_rewards")
    assert_same_state(learned_state(a), learned_state(b))


def test_csrl_and_its_core_share_their_defaults():
    """One default per setting: CSRL's signature and its core's agree."""
    ours = inspect.signature(CSRL.__init__).parameters
    core = inspect.signature(CSRLCore.__init__).parameters
    shared = [name for name in core if name in ours and core[name].default is not inspect.Parameter.empty]
    assert len(shared) >= 14
    for name in shared:
        assert ours[name].default == core[name].default, name
