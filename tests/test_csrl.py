"""CSRL as an SB3 algorithm: construction, learning, callbacks, logging, save/load, errors."""

import os
import zipfile

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3 import DQN
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import DummyVecEnv

import sb3_csrl  # noqa: F401  (registers the environments)
from conftest import trained_csrl
from csrl_envs.pickup_place import PUTDOWN, pickup_place_exact_model
from sb3_csrl import CSRL, HierarchyError, TabularPolicy
from sb3_csrl.benchmark.metrics import is_optimal

ENV_ID = "CSRL/PickupPlace-v0"


def all_states() -> np.ndarray:
    return np.stack(np.unravel_index(np.arange(12800), (100, 8, 2, 8)), axis=1)


@pytest.fixture(scope="module")
def trained():
    """A model trained for a few thousand steps (shared, not modified by the tests)."""
    return CSRL(ENV_ID, seed=1).learn(4000)


# -- construction ------------------------------------------------------------------------------


def test_constructor_forms():
    assert isinstance(CSRL(ENV_ID).policy, TabularPolicy)
    assert isinstance(CSRL("TabularPolicy", ENV_ID).policy, TabularPolicy)
    assert isinstance(CSRL(TabularPolicy, gym.make(ENV_ID)).policy, TabularPolicy)
    model = CSRL(DummyVecEnv([lambda: gym.make(ENV_ID)]), m=2, gamma=0.9)
    assert (model.m, model.gamma, model.r_max) == (2, 0.9, 20.0)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [({"m": 0}, "m "), ({"m": 1.5}, "m "), ({"gamma": 1.0}, "gamma"), ({"gamma": 0.0}, "gamma"), ({"planning": "x"}, "planning")],
)
def test_bad_parameters(kwargs, match):
    with pytest.raises(ValueError, match=match):
        CSRL(ENV_ID, **kwargs)


def test_env_without_hierarchy_gets_the_flat_default(capsys):
    model = CSRL(gym.make("FrozenLake-v1"), r_max=1.0, verbose=1)
    assert "runs until the episode ends" in capsys.readouterr().out
    h = model.hierarchy
    assert h.feature_names == ["state"] and h.root == ["flat"] and h.node("flat").goal is None
    assert h.effective_actions("flat") == (0, 1, 2, 3)
    with pytest.raises(ValueError, match="r_max"):
        CSRL(gym.make("FrozenLake-v1"))  # R-MAX needs the largest reward, which FrozenLake does not declare


def test_continuous_spaces_are_refused():
    hierarchy = gym.make(ENV_ID).metadata["csrl_hierarchy"]
    with pytest.raises(HierarchyError, match="Box"):
        CSRL(gym.make("CartPole-v1"), hierarchy=hierarchy)
    with pytest.raises(HierarchyError, match="Discrete action space"):
        CSRL(gym.make("MountainCarContinuous-v0"), hierarchy=hierarchy)


# -- learning --------------------------------------------------------------------------------


def test_reaches_the_optimal_policy_on_pickup_place():
    """The exploring policy (the shared env test checks the deployment one on the same run)."""
    exact = pickup_place_exact_model()
    assert is_optimal(trained_csrl(ENV_ID, 20_000), exact, exact.optimal_values())


def test_terminal_observation_is_the_true_last_state():
    model = CSRL(ENV_ID, seed=0)

    class StopAtFirstSuccess(BaseCallback):
        def _on_step(self):
            if self.locals["dones"][0] and self.locals["rewards"][0] == 20:
                self.seen = (self.locals["states"][0], self.locals["infos"][0]["terminal_observation"], self.locals["new_obs"][0])
                return False
            return True

    callback = StopAtFirstSuccess()
    model.learn(50_000, callback=callback)
    before, terminal, reset = callback.seen
    assert model.core.model.rewards[PUTDOWN].done_sum.sum() == 1
    # The putdown was learned as (robot, held) -> (same cell, 0): the true last state, not the reset one.
    h = model.hierarchy
    comp = next(c for c in h.components if c.features == (0, 2))  # (robot, held)
    assert model.core.model.distribution(comp.index, PUTDOWN, before) == {(int(terminal[0]), 0): 1.0}
    assert terminal[0] == before[0] and not np.array_equal(terminal, reset)


# -- save / load -------------------------------------------------------------------------------


def test_saved_state_is_arrays_and_json(tmp_path, trained):
    trained.save(tmp_path / "m.zip")
    with zipfile.ZipFile(tmp_path / "m.zip") as archive:
        import json

        data = json.loads(archive.read("data"))
    assert data["hierarchy_spec"]["root"] == ["get", "put"]  # plain JSON, not a pickle
    assert isinstance(data["_rng_state"], dict)


def test_truncated_and_foreign_zips_are_refused(tmp_path, trained):
    good = tmp_path / "good.zip"
    trained.save(good)
    truncated = tmp_path / "truncated.zip"
    truncated.write_bytes(good.read_bytes()[: os.path.getsize(good) // 2])
    with pytest.raises(ValueError, match="not a saved model|not a readable"):
        CSRL.load(truncated)
    junk = tmp_path / "junk.zip"
    junk.write_bytes(b"this is not a zip file")
    with pytest.raises(ValueError, match="not a readable saved model"):
        CSRL.load(junk)
    foreign = tmp_path / "dqn.zip"
    DQN("MlpPolicy", "CartPole-v1", learning_starts=0, buffer_size=100).save(foreign)
    with pytest.raises(ValueError, match="not a CSRL model"):
        CSRL.load(foreign)


def test_failed_save_keeps_the_existing_file(tmp_path, trained, monkeypatch):
    path = tmp_path / "m.zip"
    trained.save(path)
    before = path.read_bytes()

    def broken(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr("stable_baselines3.common.base_class.save_to_zip_file", broken)
    with pytest.raises(OSError, match="disk full"):
        trained.save(path)
    assert path.read_bytes() == before
    assert os.listdir(tmp_path) == ["m.zip"]


def test_global_model_variant_reaches_the_optimal_policy():
    """planning="global": one model over all components (the paper's improved Factored R-MAX)."""
    exact = pickup_place_exact_model()
    model = CSRL(ENV_ID, planning="global", seed=0).learn(25_000)
    assert list(model.core.nodes) == ["root"]
    assert is_optimal(model, exact, exact.optimal_values())


@pytest.mark.slow
@pytest.mark.parametrize("planning", ["hierarchical", "global"])
def test_optimal_within_20000_steps_for_several_seeds(planning):
    exact = pickup_place_exact_model()
    optimal = exact.optimal_values()
    for seed in range(3):
        model = CSRL(ENV_ID, planning=planning, seed=seed).learn(20_000 if planning == "hierarchical" else 25_000)
        assert is_optimal(model, exact, optimal), seed


@pytest.mark.parametrize("tol", [0.0, -1e-6, float("nan"), float("inf"), "small"])
def test_a_tolerance_that_could_not_stop_is_refused(tol):
    with pytest.raises(ValueError, match="tol"):
        CSRL(ENV_ID, tol=tol)


def test_one_feature_discrete_observation_learns():
    """A Discrete observation is one feature, with or without a decoder returning one value."""
    from sb3_csrl import Hierarchy, HierarchyWrapper, Task

    hierarchy = Hierarchy({"cell": 16}, ["left", "down", "right", "up"], [Task("go", ["cell"], ["left", "down", "right", "up"], goal={"cell": 15})], root=["go"], r_max=1.0)
    for decoder in (None, lambda obs: [obs]):
        env = HierarchyWrapper(gym.make("FrozenLake-v1", is_slippery=False), hierarchy, decoder=decoder)
        model = CSRL(env, seed=0).learn(2_000)
        assert model.predict(env.reset(seed=0)[0], deterministic=True)[0] in range(4)
        assert model.num_timesteps == 2_000


@pytest.mark.parametrize("copier", ["deepcopy", "pickle"])
def test_a_learning_model_copies_and_the_copy_learns_as_the_original(copier):
    """``copy.deepcopy`` and pickle of a model in the middle of learning work (the compiled
    bundles the learner keeps are left out and rebuilt), and the copy goes on learning exactly
    as the original does: the same counts, values and running tasks."""
    import copy
    import pickle

    model = CSRL("CSRL/PickupPlace-v0", seed=3).learn(1500)
    twin = copy.deepcopy(model) if copier == "deepcopy" else pickle.loads(pickle.dumps(model))
    for m in (model, twin):
        m.learn(1500, reset_num_timesteps=False)
    a, b = model.core.state_dict(), twin.core.state_dict()
    assert a.keys() == b.keys()
    for name in a:
        np.testing.assert_array_equal(a[name].numpy(), b[name].numpy(), err_msg=name)


def test_act_reuses_the_goal_checks_index_only_for_its_own_state_and_task():
    """observe checks the running leaf's goal on the next state and keeps that state's index in
    the leaf's node for the next act. An act in that state gives the action a fresh look-up
    gives; an act in any other state (a reset, a caller's own state) looks it up afresh."""
    import copy

    core = CSRL("CSRL/PickupPlace-v0", seed=3).learn(3_000).core
    ex = core.executions[0]
    assert ex.goal_checked is not None and ex.goal_checked[2] is not None, "a leaf task runs, its goal checked"
    rng = np.random.default_rng(0)
    nvec = list(core.hierarchy.features.values())
    states = [list(ex.goal_checked[0])] + [[int(rng.integers(n)) for n in nvec] for _ in range(60)]
    for state in states:
        kept, fresh = copy.deepcopy(core), copy.deepcopy(core)
        fresh.executions[0].goal_checked = None  # no check kept: the goal is checked and the state indexed anew
        assert kept.act_all([state]) == fresh.act_all([state]), state
        assert kept.executions[0].stack == fresh.executions[0].stack
