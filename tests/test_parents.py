"""Parent learning (sb3_csrl.parents): which of Theorem 1's candidate parents each factor needs.

Checked against the truth of environments built here: random factored MDPs whose true
parents are a strict subset of the candidates, a stochastic component whose true parent a
wrong subset leaves out, and pickup and place, whose true DBN the env carries.
"""

from __future__ import annotations

import itertools
import os

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from gymnasium.wrappers import TimeLimit

import sb3_csrl  # noqa: F401  (registers the environments)
from conftest import assert_same_state, continue_on_a_fresh_env, learned_state
from csrl_envs.pickup_place import pickup_place_dbn, pickup_place_exact_model
from factored_mdp import all_states, optimal_values, policy_values
from sb3_csrl import CSRL, Hierarchy, HierarchyWrapper
from sb3_csrl.hierarchy import mixed_radix
from sb3_csrl.model import FactoredModel, TransitionCounts
from sb3_csrl.parents import FactorParents, ParentLearning

PICKUP = "CSRL/PickupPlace-v0"


# -- random factored MDPs: candidates a strict superset of the true parents ----------------------


class SumMDP(gym.Env):
    """Deterministic factored dynamics ``x_f' = (sum of x over true[a][f] + a + f) mod n_f``:
    every true parent changes the next value (a step of 1 in any of them shifts the sum).
    Reward 1 for reaching all zeros; episodes start anywhere and never end by themselves."""

    def __init__(self, nvec, true, seed=0):
        self.nvec = np.asarray(nvec)
        self.true = true  # action -> feature -> true parent features
        self.observation_space = spaces.MultiDiscrete(self.nvec)
        self.action_space = spaces.Discrete(len(true))

    def next_state(self, s, a):
        return np.array([(sum(int(s[p]) for p in self.true[a][f]) + a + f) % n for f, n in enumerate(self.nvec)])

    def reward(self, s, a):
        return float(not self.next_state(s, a).any())

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.state = np.array([self.np_random.integers(n) for n in self.nvec])
        return self.state.copy(), {}

    def step(self, a):
        r = self.reward(self.state, int(a))
        self.state = self.next_state(self.state, int(a))
        return self.state.copy(), r, False, False, {}

    def tables(self):
        """Dense ``go_on[S, A, S]`` and ``reward[S, A]`` over every state (mixed-radix order)."""
        states = all_states(self.nvec)
        strides = mixed_radix(self.nvec, list(range(len(self.nvec))))
        S, A = len(states), self.action_space.n
        go_on, reward = np.zeros((S, A, S)), np.zeros((S, A))
        for i, s in enumerate(states):
            for a in range(A):
                go_on[i, a, int(self.next_state(s, a) @ strides)] = 1.0
                reward[i, a] = self.reward(s, a)
        return go_on, reward


def random_structure(seed: int, nvec, n_actions: int):
    """True parents (1-2 features per factor) and candidates (a strict superset of them)."""
    rng = np.random.default_rng(seed)
    F = len(nvec)
    true, candidates = [], []
    for _ in range(n_actions):
        t, c = {}, {}
        for f in range(F):
            parents = sorted(rng.choice(F, size=int(rng.integers(1, 3)), replace=False).tolist())
            extra = sorted(set(rng.choice(F, size=2, replace=False).tolist()) - set(parents))
            if not extra:
                extra = [next(g for g in range(F) if g not in parents)]
            t[f], c[f] = parents, sorted(set(parents) | set(extra))
        true.append(t)
        candidates.append(c)
    return true, candidates


def dbn_of(candidates, nvec) -> dict:
    return {f"a{a}": {f"x{f}": [f"x{p}" for p in c[f]] for f in range(len(nvec))} for a, c in enumerate(candidates)}


@pytest.mark.parametrize("seed", range(6))
def test_learned_parents_are_the_true_ones_on_random_factored_mdps(seed):
    nvec = [3, 2, 3, 2]
    true, candidates = random_structure(seed, nvec, n_actions=2)
    env = SumMDP(nvec, true)
    h = Hierarchy.flat(env.observation_space, env.action_space, r_max=1.0).with_dbn(dbn_of(candidates, nvec))
    model = FactoredModel(h, m=1, parent_learning=ParentLearning())
    rng = np.random.default_rng(seed)
    for _ in range(4_000):
        s = np.array([rng.integers(n) for n in nvec])
        a = int(rng.integers(2))
        model.observe(s.tolist(), a, env.reward(s, a), env.next_state(s, a).tolist(), False)
    for (f, a), learner in model.parents.items():
        assert learner.candidates == tuple(candidates[a][f]) and set(true[a][f]) < set(learner.candidates)
        assert learner.features == tuple(true[a][f]), (f, a)
        assert model.sources[(f, a)].table is learner.selected.counts
    assert model.parents_pruned() == sum(len(candidates[a][f]) - len(true[a][f]) for a in range(2) for f in range(len(nvec)))


@pytest.mark.parametrize("seed", range(3))
def test_csrl_with_parent_learning_reaches_the_optimum_from_every_state(seed):
    """Through CSRL as a user runs it: a DBN of candidate supersets, parent learning on,
    and the greedy policy's exact value against value iteration on the true model."""
    nvec = [3, 2, 3]
    true, candidates = random_structure(seed, nvec, n_actions=3)
    gamma = 0.9
    base = SumMDP(nvec, true)
    h = Hierarchy.flat(base.observation_space, base.action_space, r_max=1.0)
    env = TimeLimit(HierarchyWrapper(base, h), max_episode_steps=20)
    model = CSRL(env, dbn=dbn_of(candidates, nvec), gamma=gamma, seed=seed, parent_learning=True).learn(4_000)
    assert model.core.model.parents_pruned() > 0
    go_on, reward = base.tables()
    policy = model.predict(all_states(nvec), deterministic=True)[0]
    np.testing.assert_allclose(policy_values(go_on, reward, gamma, policy), optimal_values(go_on, reward, gamma), atol=1e-6)


# -- the test's error rate on a stochastic component ----------------------------------------------


def stochastic_stream(rng, n: int, keep_if_j: float):
    """Binary features (c, j, k); c' = c, except that with j = 1 it flips with probability
    1 - keep_if_j. True parents {c, j}; k is irrelevant."""
    for _ in range(n):
        c, j, k = (int(v) for v in rng.integers(2, size=3))
        flip = j == 1 and rng.random() >= keep_if_j
        yield (c, j, k), c ^ flip


def run_factor(seed: int, settings: ParentLearning, keep_if_j: float, n: int = 2_000) -> FactorParents:
    nvec = np.array([2, 2, 2])
    learner = FactorParents((0, 1, 2), nvec, settings, lambda domain: TransitionCounts(1, domain))
    strides = mixed_radix(nvec, [0, 1, 2])
    for state, value in stochastic_stream(np.random.default_rng(seed), n, keep_if_j):
        learner.observe(state, int(np.dot(state, strides)), value)
    return learner


def test_a_stochastic_component_is_pruned_to_a_wrong_subset_at_most_at_the_error_rate():
    """Features (c, j): c' = c, flipped with probability 0.2 when j = 1. The wrong subset {c}
    pools j = 0 with j = 1, so each of its checks disagrees with probability 0.2, exactly the
    tolerance: the test's bound is tight there. Counted: runs in which a subset without j
    was ever in use."""
    settings = ParentLearning(error_rate=0.2, tolerance=0.2)  # N = ceil(ln(3 / 0.2) / 0.2) = 14 checks
    nvec = np.array([2, 2])
    runs, wrong = 400, 0
    for seed in range(runs):
        rng = np.random.default_rng(seed)
        learner = FactorParents((0, 1), nvec, settings, lambda domain: TransitionCounts(1, domain))
        ever = False
        for _ in range(500):
            c, j = (int(v) for v in rng.integers(2, size=2))
            learner.observe((c, j), 2 * c + j, c ^ (j == 1 and rng.random() < 0.2))
            ever |= 1 not in learner.features
        wrong += ever
    assert learner.required == 14
    assert wrong / runs <= settings.error_rate


def test_one_agreeing_check_accepts_nothing():
    settings = ParentLearning()
    assert settings.checks_needed(1) >= 2
    learner = run_factor(0, settings, keep_if_j=1.0, n=4)  # c' = c: {c} is right, but 4 samples prove little
    assert learner.selected is None and learner.features == (0, 1, 2)


def test_a_deterministic_component_is_pruned_to_its_true_parent():
    learner = run_factor(0, ParentLearning(), keep_if_j=1.0)  # c' = c
    assert learner.features == (0,)
    assert learner.selected.agreements >= learner.required


def test_a_feature_that_never_varied_is_never_left_out():
    """The fridge is always closed when the stove is turned off: the data say nothing about
    whether the fridge matters then, so no subset without it is accepted."""
    nvec = np.array([2, 3, 2])  # (fridge, cell, stove); fridge' = fridge, always seen closed (1)
    learner = FactorParents((0, 1, 2), nvec, ParentLearning(), lambda domain: TransitionCounts(1, domain))
    strides = mixed_radix(nvec, [0, 1, 2])
    rng = np.random.default_rng(0)
    for _ in range(3_000):
        s = (1, int(rng.integers(3)), int(rng.integers(2)))
        learner.observe(s, int(np.dot(s, strides)), 1)
    assert learner.features == (0,)  # cell and stove varied and were left out; the fridge stays


def test_an_accepted_subset_is_refuted_by_a_contradiction():
    nvec = np.array([2, 2])
    learner = FactorParents((0, 1), nvec, ParentLearning(), lambda domain: TransitionCounts(1, domain))
    strides = mixed_radix(nvec, [0, 1])
    rng = np.random.default_rng(0)
    for _ in range(1_000):  # first x0' = x0 whatever x1: {x0} is accepted
        s = (int(rng.integers(2)), int(rng.integers(2)))
        learner.observe(s, int(np.dot(s, strides)), s[0])
    assert learner.features == (0,)
    changed = []
    for s in [(0, 1), (0, 0)] * 2:  # now x1 matters: with x1 = 1, x0' = 1 - x0
        changed.append(learner.observe(s, int(np.dot(s, strides)), s[0] ^ s[1])[0])
    assert any(changed) and learner.selected is None and learner.features == (0, 1)


# -- CSRL with parent learning on pickup and place --------------------------------------------------


@pytest.fixture(scope="module")
def pickup_learned():
    return CSRL(PICKUP, seed=0, parent_learning=True).learn(5_000)


def test_pickup_prunes_candidates_but_never_a_true_dbn_parent(pickup_learned):
    h = pickup_learned.hierarchy
    dbn = pickup_place_dbn()
    pruned = 0
    for (k, a), learner in pickup_learned.core.model.parents.items():
        if learner.selected is None:
            continue
        actions = [a] if a >= 0 else [b for b in range(h.n_actions) if h.factor_action(k, b) == a]
        truth = {h.feature_index(p) for b in actions for f in h.components[k].features for p in dbn[h.actions[b]][h.feature_names[f]]}
        assert truth <= set(learner.features) < set(learner.candidates), (k, a)
        pruned += 1
    assert pruned >= 8  # the landmarks of object and destination under the moves, at least
    text = pickup_learned.describe()
    assert "candidates {robot, object, held}  (accepted:" in text
    assert "Candidate features pruned:" in text and pickup_learned.core.stats()["parents_pruned"] > 0


def test_predict_changes_nothing_with_parent_learning(pickup_learned):
    before = learned_state(pickup_learned)
    exact = pickup_place_exact_model()
    pickup_learned.predict(exact.features(np.arange(exact.n_states)), deterministic=True)
    assert_same_state(learned_state(pickup_learned), before)


def test_off_is_plain_csrl():
    plain, off = CSRL(PICKUP, seed=2).learn(2_000), CSRL(PICKUP, seed=2, parent_learning=False).learn(2_000)
    assert plain.env.env_method("get_episode_rewards") == off.env.env_method("get_episode_rewards")
    assert_same_state(learned_state(plain), learned_state(off))
    assert not any(key.startswith("model.parents.") for key in learned_state(off))
    assert "parents_pruned" not in off.core.stats()


@pytest.mark.parametrize("env_id", [PICKUP, "CSRL/Household-v0"])
def test_a_loaded_model_with_parent_learning_continues_exactly_like_the_original(env_id, tmp_path):
    original = CSRL(env_id, seed=4, parent_learning=True, parent_learning_kwargs={"error_rate": 0.1}).learn(1_500)
    original.save(tmp_path / "m.zip")
    loaded = CSRL.load(tmp_path / "m.zip")
    assert loaded.parent_learning == "agreement" and loaded.parent_learning_kwargs == {"error_rate": 0.1}  # True is the method's name
    rewards = [continue_on_a_fresh_env(model, env_id, 1_500) for model in (original, loaded)]
    assert rewards[0] == rewards[1]
    assert_same_state(learned_state(loaded), learned_state(original))


def test_tensorboard_logs_the_pruned_candidates(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    CSRL(PICKUP, seed=0, parent_learning=True, tensorboard_log=str(tmp_path)).learn(3_000, log_interval=1)
    (run,) = os.listdir(tmp_path)
    events = EventAccumulator(str(tmp_path / run))
    events.Reload()
    pruned = [e.value for e in events.Scalars("csrl/parents_pruned")]
    assert pruned[-1] > 0
    assert "csrl/parent_subsets_testing" in events.Tags()["scalars"]


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"parent_learning": "lasso"}, r"parent_learning must be one of \['agreement'\]"),
        ({"parent_learning": 3}, "parent_learning must be None, a bool"),
        ({"parent_learning": True, "parent_learning_kwargs": {"error_rate": 1.5}}, r"parent_learning_kwargs\['error_rate'\] must be a probability"),
        ({"parent_learning": True, "parent_learning_kwargs": {"tolerance": 0}}, r"parent_learning_kwargs\['tolerance'\]"),
        ({"parent_learning": True, "parent_learning_kwargs": {"max_subsets": 0}}, "max_subsets"),
        ({"parent_learning": True, "parent_learning_kwargs": {"alpha": 0.1}}, r"unknown parent_learning_kwargs \['alpha'\]"),
        ({"parent_learning_kwargs": {"error_rate": 0.1}}, "parent_learning is off"),
    ],
)
def test_bad_parent_learning_settings_are_refused_by_name(kwargs, message):
    with pytest.raises((ValueError, TypeError), match=message):
        CSRL(PICKUP, **kwargs)


def test_subsets_are_tested_smallest_first_and_capped():
    nvec = np.array([2] * 5)
    learner = FactorParents(tuple(range(5)), nvec, ParentLearning(max_subsets=10), lambda d: TransitionCounts(1, d))
    sizes = [len(t.features) for t in learner.tests]
    assert len(sizes) == 10 and sizes == sorted(sizes) and sizes[0] == 0
    assert all(len(set(t.features)) == len(t.features) for t in learner.tests)
    assert [t.features for t in learner.tests][:6] == [(), *((f,) for f in range(5))]
    assert list(itertools.chain.from_iterable(t.features for t in learner.tests[6:])) == [0, 1, 0, 2, 0, 3, 0, 4]
