"""The deployment policy: ``predict(deterministic=True)`` is greedy in the model as learned,
with no R-MAX optimism, for every algorithm; learning still acts with R-MAX's policy.

References: the exact model of pickup and place (every start), and the same experience fed to
learners that differ only in ``r_max``.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import sb3_csrl  # noqa: F401  (registers the environments)
from csrl_envs.pickup_place import pickup_place_exact_model, pickup_place_hierarchy
from sb3_csrl import CSRL, RMAXQ, FactoredEpsilonGreedy, FactoredRMAX
from sb3_csrl.execution import CSRLCore
from sb3_csrl.maxq import MaxQHierarchy
from sb3_csrl.rmaxq import RMAXQCore

EXACT = pickup_place_exact_model()
STATES = EXACT.features(np.arange(EXACT.n_states))


def experience(n: int, seed: int):
    """``n`` transitions of pickup and place from random states and actions (the exact model)."""
    rng = np.random.default_rng(seed)
    for s, a in zip(rng.integers(EXACT.n_states, size=n).tolist(), rng.integers(EXACT.n_actions, size=n).tolist()):
        done = bool(EXACT.terminated[s, a])
        yield STATES[s].tolist(), a, float(EXACT.reward[s, a]), STATES[EXACT.next_state[s, a]].tolist(), done


@pytest.mark.parametrize("m", [1, 3])
@pytest.mark.parametrize("planning", ["hierarchical", "global"])
def test_the_deployment_policy_never_depends_on_r_max(m, planning):
    """Two learners fed the same experience, one believing the largest reward is 20 and the other
    2000: their exploring policies differ (optimism), their deployment policies do not."""
    cores = [CSRLCore(pickup_place_hierarchy(), m=m, gamma=0.99, r_max=r_max, planning=planning) for r_max in (20.0, 2000.0)]
    for transition in experience(20_000, seed=m):
        for core in cores:
            core.observe(*transition, transition[-1])
    deployed = [core.deployed_actions(STATES) for core in cores]
    np.testing.assert_array_equal(deployed[0], deployed[1])
    for name in cores[0].nodes:  # the optimism they explore with does differ
        cores[0].nodes[name].plan(), cores[1].nodes[name].plan()
        assert not np.allclose(cores[0].nodes[name].values, cores[1].nodes[name].values)


def test_rmaxq_deployment_never_depends_on_r_max():
    from csrl_envs.pickup_place import maxq_hierarchy

    spec = maxq_hierarchy().to_dict()
    cores = [RMAXQCore(MaxQHierarchy.from_dict({**spec, "r_max": r}), 2, 0.99, r) for r in (20.0, 2000.0)]
    for s, a, r, s2, done in experience(20_000, seed=5):
        for core in cores:
            core.observe(s, a, r, s2, done, done)
    np.testing.assert_array_equal(cores[0].deployed_actions(STATES), cores[1].deployed_actions(STATES))


def test_pairs_seen_fewer_than_m_times_use_what_was_seen():
    """With m=50 the learner knows almost nothing after 100,000 random transitions, but the
    deployment policy plans with the samples it has: it is optimal from nearly every start."""
    core = CSRLCore(pickup_place_hierarchy(), m=50, gamma=0.99, r_max=20.0)
    for transition in experience(100_000, seed=1):
        core.observe(*transition, transition[-1])
    assert core.model.known_fraction() < 0.05  # the learner knows almost nothing
    returns = EXACT.evaluate(core.deployed_actions(STATES))
    optimal = EXACT.optimal_values()[EXACT.initial_states]
    assert np.mean(np.isclose(returns, optimal)) > 0.9


@pytest.mark.parametrize(
    "cls", [CSRL, pytest.param(FactoredRMAX, marks=pytest.mark.slow), pytest.param(FactoredEpsilonGreedy, marks=pytest.mark.slow),
            pytest.param(RMAXQ, marks=pytest.mark.slow)],
    ids=lambda c: c.__name__,
)
def test_the_deployment_policy_earns_at_least_the_exploring_one(cls):
    """After 5,000 steps (the greedy policy still explores), over all 5,600 starts of the exact
    model: the deployment policy's mean return is at least the exploring one's, and so is its
    return from (nearly) every start. (R-MAXQ's falls short from 1-2% of them: where every route
    of a subtask passes a pair never seen, waiting is worth more than the pessimistic pair.)"""
    model = cls("CSRL/PickupPlace-v0", seed=0).learn(5_000)
    deployed = EXACT.evaluate(model.predict(STATES, deterministic=True)[0])
    exploring = EXACT.evaluate(model.predict(STATES, deterministic=False)[0])
    assert deployed.mean() >= exploring.mean()
    assert np.mean(deployed >= exploring) >= (0.98 if cls is RMAXQ else 1.0)


def test_learning_still_acts_with_r_max():
    """``learn`` acts with the exploring policy: its first actions are those of R-MAX's greedy
    policy (which differ from the deployment policy's), and the deployment twin is rebuilt after
    every observed step (it is never stale)."""
    model = CSRL("CSRL/PickupPlace-v0", seed=0).learn(2_000)
    core = model.core
    state = model._last_obs[0].tolist()
    assert core.act(state) == model.predict(np.asarray(state), deterministic=False)[0]
    twin = core.deployed()
    assert core.deployed() is twin  # kept while nothing is learned
    model.learn(10, reset_num_timesteps=False)
    assert core.deployed() is not twin


def test_evaluate_policy_and_eval_callback_get_the_deployment_policy():
    from stable_baselines3.common.callbacks import EvalCallback
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.monitor import Monitor

    model = CSRL("CSRL/PickupPlace-v0", seed=0).learn(6_000)
    env = Monitor(gym.make("CSRL/PickupPlace-v0"))
    env.reset(seed=0)
    deployed, _ = evaluate_policy(model, env, n_eval_episodes=20, deterministic=True)
    start = np.asarray(env.reset(seed=1)[0])
    calls = []
    original = model.core.deployed_actions

    def spy(states):
        calls.append(len(states))
        return original(states)

    model.core.deployed_actions = spy
    callback = EvalCallback(Monitor(gym.make("CSRL/PickupPlace-v0")), eval_freq=50, n_eval_episodes=2, verbose=0)
    model.learn(100, callback=callback, reset_num_timesteps=False)
    assert calls and np.isfinite(callback.last_mean_reward)
    assert np.isfinite(deployed) and model.action_space.contains(int(model.predict(start, deterministic=True)[0]))


@pytest.mark.parametrize("state_abstraction", [True, False])
def test_rmaxq_deployment_copy_follows_the_learner_like_a_fresh_copy(state_abstraction):
    """R-MAXQ keeps its deployment copy between queries and brings it up to the learner's
    counts (``RMAXQCore._follow``): at every query its actions are those of a copy loaded
    afresh, and its values agree with that copy's to the exact solves' rounding."""
    exact = pickup_place_exact_model()
    states = exact.features(np.arange(exact.n_states))
    model = RMAXQ("CSRL/PickupPlace-v0", seed=0, state_abstraction=state_abstraction)
    followed = 0
    for _ in range(5):
        model.learn(400, reset_num_timesteps=False)
        kept = model.core._deployed
        actions = model.core.deployed_actions(states)
        twin = model.core._deployed[1]
        followed += kept is not None and twin is kept[1]
        model.core._deployed = None
        assert np.array_equal(actions, model.core.deployed_actions(states))
        fresh = model.core._deployed[1]
        root = model.core.root
        assert fresh.value[root].keys() == twin.value[root].keys()
        np.testing.assert_allclose([twin.value[root][s] for s in fresh.value[root]], list(fresh.value[root].values()), rtol=1e-9, atol=1e-9)
        model.core._deployed = (model.core._deployed[0], twin)
    assert followed >= 3  # the copy was kept and followed, not rebuilt (a new lowest reward rebuilds it)


def _copy_of(core: CSRLCore, how: str) -> CSRLCore:
    """A deployment copy of ``core`` (:meth:`CSRLCore.deployed`'s settings) holding its counts, by ``how``."""
    copy = CSRLCore(
        core.hierarchy, core.settings, seed=core.base_seed, m=1, r_max=0.0, smdp_m=None, task_selection=core.selector.deployed,
        stuck_patience=None, exploration="epsilon_greedy", unknown_value=core.model.pessimistic_value(core.gamma),
    )
    if how == "copy":
        copy.model.copy_counts(core.model)
    else:
        copy.model.load_state_dict(core.model.state_dict(), trusted=True)
    return copy


@pytest.mark.parametrize("env_id, kwargs", [
    ("CSRL/PickupPlace-v0", {"m": 3}), ("CSRL/PickupPlace-v0", {"parent_learning": True}), ("CSRL/Coffee-v0", {"m": 2}),
])
def test_the_deployment_copy_copies_the_counts_as_a_load_of_them_restores(env_id, kwargs):
    """``FactoredModel.copy_counts`` (the deployment copy's load, store to store) gives the
    tables ``load_state_dict(state_dict())`` restores, every row known by the copy's ``m``, and
    the deployment copy plans as one loaded so, bit for bit; neither shares an array with the other."""
    model = CSRL(env_id, seed=2, **kwargs)
    earlier = None  # the last round's copy and its tables: the learner's steps since must not reach it
    for _ in range(3):
        model.learn(700, reset_num_timesteps=False)
        if earlier is not None:
            now = earlier[0].model.state_dict()
            assert all(np.array_equal(now[k], v) for k, v in earlier[1].items())
        core = model.core
        before = core.model.state_dict()
        copied, loaded = _copy_of(core, "copy"), _copy_of(core, "load")
        saved_copy, saved_load = copied.model.state_dict(), loaded.model.state_dict()
        after = core.model.state_dict()
        assert saved_copy.keys() == saved_load.keys() == before.keys()
        for name, value in saved_load.items():
            assert np.array_equal(saved_copy[name], value), name
            assert np.array_equal(before[name], after[name]), name
        for table in (*copied.model.transitions.values(), *copied.model.rewards):
            rows = table.rows()
            assert np.array_equal(table.store.known[rows], table.store.total[rows] >= 1)
            assert table.n_known == int(np.count_nonzero(table.store.total[rows] >= 1))
            assert np.array_equal(table.lookup(table.keys()), rows)
        earlier = (copied, saved_copy)
        assert {k: v.features for k, v in copied.model.sources.items()} == {k: v.features for k, v in loaded.model.sources.items()}
        core._deployed = None
        twin = core.deployed()  # made by copy_counts
        fresh = _copy_of(core, "load")
        fresh.model.publish_empirical()
        for name, node in twin.nodes.items():
            other = fresh.nodes[name]
            other.rebuild()
            assert np.array_equal(node.values, other.values) and np.array_equal(node.reach, other.reach), name


def test_counts_are_copied_only_between_models_of_one_hierarchy():
    """Another hierarchy's (or parent learning's) counts are refused by name, the model unchanged."""
    plain, learning = CSRL("CSRL/PickupPlace-v0", seed=0), CSRL("CSRL/PickupPlace-v0", seed=0, parent_learning=True)
    plain.learn(300)
    learning.learn(300)
    saved = plain.core.model.state_dict()
    with pytest.raises(ValueError, match="same hierarchy and parent learning"):
        plain.core.model.copy_counts(learning.core.model)
    coffee = CSRL("CSRL/Coffee-v0", seed=0)
    with pytest.raises(ValueError, match="same hierarchy"):
        plain.core.model.copy_counts(coffee.core.model)
    after = plain.core.model.state_dict()
    assert all(np.array_equal(after[k], v) for k, v in saved.items())
    # the same factors over other domains: refused before anything is copied
    from sb3_csrl import Hierarchy, Task
    from sb3_csrl.model import FactoredModel

    def model(n: int) -> FactoredModel:
        return FactoredModel(Hierarchy(features={"x": n}, actions=["a"], nodes=[Task("t", ["x"], ["a"], goal={"x": 0})], root=["t"], r_max=1.0), 1)

    small, large = model(3), model(4)
    small.observe([1], 0, -1.0, [2], False)
    large.observe([3], 0, -1.0, [2], False)
    before = small.state_dict()
    with pytest.raises(ValueError, match="same hierarchy"):
        small.copy_counts(large)
    assert all(np.array_equal(small.state_dict()[k], v) for k, v in before.items())
