"""The SB3 contract, the same for every algorithm here (as SB3's ``test_save_load.py`` runs
over its ``MODEL_LIST``): learn, predict one state and a batch, callbacks that stop training,
predict without side effects, SB3's evaluation, TensorBoard scalars, save/load continuation.
"""

from __future__ import annotations

import dataclasses
import inspect
import json
import os
import typing
import zipfile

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
from sb3_csrl.settings import CSRLSettings, RMAXQSettings, TaskSelectionMode
from sb3_csrl.smdp import SELECTION_MODES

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


CONTINUATIONS = [(cls, ENV_ID) if cls is not RMAXQ else pytest.param(cls, ENV_ID, marks=pytest.mark.slow) for cls in ALGORITHMS] + [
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


@pytest.mark.parametrize(("cls", "settings_class"), [(CSRL, CSRLSettings), (FactoredRMAX, CSRLSettings), (RMAXQ, RMAXQSettings)])
def test_every_setting_is_a_keyword_with_the_settings_default(cls, settings_class):
    """One default per setting (the settings class's), each settable from the algorithm, and
    the model's settings are those it was given."""
    ours = {name: p for c in reversed(cls.__mro__) if "__init__" in vars(c) and c.__module__.startswith("sb3_csrl")
            for name, p in inspect.signature(c.__init__).parameters.items() if p.kind is not p.VAR_KEYWORD}
    if cls is FactoredRMAX:  # its own defaults for these two, the rest CSRL's
        assert ours["task_selection"].default is None and ours["planning"].default is None
    for f in dataclasses.fields(settings_class):
        assert f.name in ours, f"{cls.__name__} takes no {f.name}"
        if cls is not FactoredRMAX or f.name not in ("task_selection", "planning"):
            assert ours[f.name].default == f.default, f.name
    assert "max_cache" in inspect.getdoc(CSRL)
    model = cls(ENV_ID, m=3, tol=1e-5)
    assert type(model.settings) is settings_class and (model.settings.m, model.m, model.tol) == (3, 3, 1e-5)
    assert model.settings.r_max == model.r_max == 20.0  # the hierarchy's, filled in
    with pytest.raises(AttributeError, match="fixed when the model is built"):
        model.m = 4


def test_the_core_takes_the_settings_object():
    model = CSRL(ENV_ID, max_cache=7, num_sim=2, task_selection="random")
    assert model.core.settings is model.settings
    assert (model.core.max_cache, model.core.num_sim, model.core.task_selection) == (7, 2, "random")
    assert [f.name for f in dataclasses.fields(CSRLSettings)] == list(CSRLSettings.names())
    assert inspect.signature(CSRLCore.__init__).parameters["settings"].annotation in ("CSRLSettings | None", CSRLSettings | None)


@pytest.mark.parametrize("settings", [
    CSRLSettings(),
    CSRLSettings(m=2, r_max=3.5, planning="global", task_selection="fixed_order", task_order=["b", "a"], smdp_m=4,
                 stuck_patience=None, parent_learning=True, parent_learning_kwargs={"error_rate": 0.1}, goal_directed=False),
    RMAXQSettings(max_sweeps=0, state_abstraction=False),
])
def test_settings_round_trip_through_json(settings):
    text = settings.to_json()
    assert json.loads(text) == settings.to_dict()
    again = type(settings).from_json(text)
    assert again == settings and again.to_dict() == settings.to_dict()


def test_settings_are_checked_once_made():
    with pytest.raises(ValueError, match=r"num_sim must be an integer >= 1, got 0"):
        CSRLSettings(num_sim=0)
    with pytest.raises(ValueError, match=r"unknown CSRL settings \['numsim'\]"):
        CSRLSettings.from_dict({"numsim": 3})
    assert CSRLSettings(parent_learning=True).parent_learning == "agreement" and CSRLSettings(parent_learning=False).parent_learning is None
    assert CSRLSettings(task_order=["put", "get"]).task_order == ("put", "get")
    assert typing.get_args(TaskSelectionMode) == tuple(SELECTION_MODES)  # the Literal names every mode
    with pytest.raises(dataclasses.FrozenInstanceError):
        CSRLSettings().m = 2


def test_a_callable_setting_is_saved_pickled_the_rest_as_json(tmp_path):
    from stable_baselines3.common.utils import LinearSchedule

    model = FactoredEpsilonGreedy(ENV_ID, epsilon=LinearSchedule(1.0, 0.1, 0.5), seed=0, num_sim=3)
    model.save(tmp_path / "m.zip")
    with zipfile.ZipFile(tmp_path / "m.zip") as archive:
        data = json.loads(archive.read("data"))
    assert data["csrl_format_version"] == 6 and data["csrl_settings"] == model.settings.json_dict()
    assert "epsilon" not in data["csrl_settings"] and ":serialized:" in data["epsilon"]
    assert not any(name in data for name in CSRLSettings.names() if name != "epsilon")
    assert "csrl_settings" not in vars(model) and "epsilon" not in vars(model)  # only in the file
    loaded = FactoredEpsilonGreedy.load(tmp_path / "m.zip", safe=False, num_sim=5)
    assert loaded.settings == dataclasses.replace(model.settings, num_sim=5, epsilon=loaded.epsilon) and callable(loaded.epsilon)


def test_a_model_saved_in_format_5_loads_and_continues_as_it_did():
    """``tests/data/csrl_format5_pickup_place.zip``: CSRL (seed 5, num_sim=3, stuck_patience=200,
    max_smdp_states=100, 800 steps) saved by format 5, which kept each setting under its own name;
    the expected predictions and continuation are what that version's load gave."""
    data = os.path.join(os.path.dirname(__file__), "data")
    with open(os.path.join(data, "csrl_format5_expected.json")) as f:
        expected = json.load(f)
    model = CSRL.load(os.path.join(data, "csrl_format5_pickup_place.zip"))
    assert (model.num_sim, model.stuck_patience, model.max_smdp_states, model.m) == (3, 200, 100, 1)
    states = np.stack(np.unravel_index(np.arange(0, 12_800, 37), (100, 8, 2, 8)), axis=1)
    assert model.predict(states, deterministic=True)[0].tolist() == expected["deterministic"]
    assert model.predict(states)[0].tolist() == expected["exploring"]
    assert continue_on_a_fresh_env(model, ENV_ID, 3_000)[0] == expected["continued_rewards"]
    assert model.core.steps == expected["continued_steps"]
    assert model.predict(states, deterministic=True)[0].tolist() == expected["continued_deterministic"]
