"""The coffee robot (``CSRL/Coffee-v0``): its exact model against the env and against independent
references, its hierarchy, a short learn, and the curves command. What every bundled env must
pass (check_env, render modes, the optimum the tables give, every algorithm's predict) is
``tests/test_envs.py``'s."""

from __future__ import annotations

import itertools
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import csrl_envs  # noqa: F401  (registers the environments)
from csrl_envs import coffee, coffee_curves
from csrl_envs.coffee import (
    ACTION_NAMES, FEATURES, NVEC, CoffeeRobotEnv, all_states, coffee_dbn, coffee_hierarchy, coffee_mdp, hierarchy_optimum,
    optimal_mean_return,
    optimality_gap, policy_return, transition,
)
from sb3_csrl import CSRL

GO_OFFICE, GO_SHOP, GET_UMBRELLA, BUY_COFFEE, DELIVER = range(5)
NAMES = list(FEATURES)


def state(location=0, raining=0, umbrella=0, wet=0, robot_coffee=0, user_wants=0):
    return (location, raining, umbrella, wet, robot_coffee, user_wants)


def naive_policy() -> np.ndarray:
    """To the shop, buy, to the office, offer until taken; never the umbrella."""
    s = all_states()
    return np.where(s[:, 4] == 0, np.where(s[:, 0] < 5, GO_SHOP, BUY_COFFEE), np.where(s[:, 0] > 0, GO_OFFICE, DELIVER))


# -- the exact model -----------------------------------------------------------------------------


def test_every_transition_is_a_distribution():
    for s in all_states():
        for a in range(len(ACTION_NAMES)):
            dist = transition(s, a)
            probabilities = np.array([p for p, *_ in dist])
            assert (probabilities > 0).all() and probabilities.sum() == pytest.approx(1.0, abs=1e-12), (s, a)
            assert len({nxt for _, nxt, _, _ in dist}) == len(dist), "next states must be distinct"
            assert len({(r, t) for _, _, r, t in dist}) == 1, "the reward and the end depend on the state before the step"
    mdp = coffee_mdp()
    mass = mdp.go_on.sum(axis=2)
    # the rows' mass is the chance the episode goes on: 1 except for a delivery the user takes
    ends = np.zeros_like(mass, dtype=bool)
    for i, s in enumerate(all_states()):
        ends[i, DELIVER] = s[0] == 0 and s[4] == 1 and s[5] == 1
    np.testing.assert_allclose(mass[~ends], 1.0, atol=1e-12)
    np.testing.assert_allclose(mass[ends], 0.0, atol=1e-12)
    assert mdp.initial.sum() == pytest.approx(1.0) and np.count_nonzero(mdp.initial) == 24


def test_the_dynamics_are_the_docstring_s():
    # a move slips 10% of the time; rain and wish flip 10% each, independently
    dist = {nxt: p for p, nxt, _, _ in transition(state(location=2), GO_SHOP)}
    assert dist[state(location=3)] == pytest.approx(0.9 * 0.9 * 0.9)
    assert dist[state(location=2)] == pytest.approx(0.1 * 0.9 * 0.9)
    assert dist[state(location=3, raining=1, user_wants=1)] == pytest.approx(0.9 * 0.1 * 0.1)
    # in the street in the rain without the umbrella: wet whatever happens; with it, dry
    assert all(nxt[3] == 1 for _, nxt, _, _ in transition(state(location=1, raining=1), GO_OFFICE))
    assert all(nxt[3] == 0 for _, nxt, _, _ in transition(state(location=1, raining=1, umbrella=1), GO_OFFICE))
    assert all(nxt[3] == 0 for _, nxt, _, _ in transition(state(location=0, raining=1), GO_SHOP))  # indoors
    # the delivery: taken (+40, +20 wet) ends the episode; refused costs a step; elsewhere -5
    assert {(r, t) for _, _, r, t in transition(state(robot_coffee=1, user_wants=1), DELIVER)} == {(40.0, True)}
    assert {(r, t) for _, _, r, t in transition(state(wet=1, robot_coffee=1, user_wants=1), DELIVER)} == {(20.0, True)}
    assert {(r, t) for _, _, r, t in transition(state(robot_coffee=1), DELIVER)} == {(-1.0, False)}
    assert {(r, t) for _, _, r, t in transition(state(location=1, robot_coffee=1, user_wants=1), DELIVER)} == {(-5.0, False)}
    assert {r for _, _, r, _ in transition(state(location=5), GET_UMBRELLA)} == {-5.0}
    assert all(nxt[4] == 1 for _, nxt, _, _ in transition(state(location=5), BUY_COFFEE))


def test_the_dbn_is_the_transition_s():
    """A feature's next value, marginally, changes with no feature outside its DBN parents."""
    dbn = coffee_dbn()
    states = all_states()
    for a, action in enumerate(ACTION_NAMES):
        for f, name in enumerate(NAMES):
            parents = [NAMES.index(p) for p in dbn[action][name]]
            marginals: dict[tuple, np.ndarray] = {}
            for s in states:
                marginal = np.zeros(NVEC[f])
                for p, nxt, _, _ in transition(s, a):
                    marginal[nxt[f]] += p
                key = tuple(s[parents])
                if key in marginals:
                    np.testing.assert_allclose(marginal, marginals[key], atol=1e-12, err_msg=f"{action}: {name} <- {dbn[action][name]}")
                marginals[key] = marginal
        reward_parents = [NAMES.index(p) for p in dbn[action]["reward"]]
        rewards = {}
        for s in states:
            r = transition(s, a)[0][2]
            assert rewards.setdefault(tuple(s[reward_parents]), r) == r, f"{action}: reward <- {dbn[action]['reward']}"


def test_step_draws_from_the_exact_distribution():
    env = CoffeeRobotEnv()
    env.reset(seed=0)
    start = state(location=2, raining=1, user_wants=0)
    counts: dict[tuple, int] = {}
    n = 20_000
    for _ in range(n):
        env.set_state(start)
        nxt, reward, terminated, truncated, info = env.step(GO_SHOP)
        assert (reward, terminated, truncated, info) == (-1.0, False, False, {})
        counts[tuple(int(v) for v in nxt)] = counts.get(tuple(int(v) for v in nxt), 0) + 1
    dist = {nxt: p for p, nxt, _, _ in transition(start, GO_SHOP)}
    assert set(counts) <= set(dist)
    for nxt, p in dist.items():
        assert abs(counts.get(nxt, 0) / n - p) < 4 * np.sqrt(p * (1 - p) / n) + 1e-3, nxt


def test_policy_return_is_the_mean_of_episodes():
    """The exact return of a policy against the mean of sampled episodes of the registered env."""
    policy = naive_policy()
    exact = policy_return(policy)
    env = gym.make("CSRL/Coffee-v0")
    returns = []
    for episode in range(3000):
        obs, _ = env.reset(seed=episode)
        total, done = 0.0, False
        while not done:
            obs, reward, terminated, truncated, _ = env.step(int(policy[np.ravel_multi_index(obs, NVEC)]))
            total += reward
            done = terminated or truncated
        returns.append(total)
    assert abs(np.mean(returns) - exact) < 4 * np.std(returns) / np.sqrt(len(returns))


def test_the_optimum_beats_simple_policies_and_is_attained():
    optimum = optimal_mean_return()
    assert optimum == pytest.approx(14.1773, abs=1e-4)
    s = all_states()
    naive = naive_policy()
    umbrella_first = np.where((s[:, 2] == 0) & (s[:, 4] == 0), np.where(s[:, 0] > 0, GO_OFFICE, GET_UMBRELLA), naive)
    never_served = np.full(len(s), GO_OFFICE)
    for policy in (naive, umbrella_first, never_served):
        assert policy_return(policy) < optimum - 1.0
    assert policy_return(never_served) == pytest.approx(-200.0)  # the 200-step limit truncates it
    # the stationary greedy policy of the optimal values attains the optimum (the limit hardly binds)
    mdp = coffee_mdp()
    values = mdp.finite_horizon_values(200)
    greedy = (mdp.reward + mdp.go_on @ values).argmax(axis=1)
    assert policy_return(greedy) == pytest.approx(optimum, abs=1e-6)
    # and an independent solve: discounted value iteration by plain numpy, gamma -> 1
    v = np.zeros(len(s))
    for _ in range(5000):
        v = (mdp.reward + mdp.go_on @ v).max(axis=1)
    assert mdp.initial @ v == pytest.approx(optimum, abs=1e-6)


def test_the_hierarchy_s_best_policy_lies_between():
    """The best policy the hierarchy expresses: no better than the optimum, no worse than the two
    simple policies it can express (coffee then serve; umbrella, coffee, serve)."""
    best = hierarchy_optimum()
    s = all_states()
    naive = naive_policy()
    umbrella_first = np.where((s[:, 2] == 0) & (s[:, 4] == 0), np.where(s[:, 0] > 0, GO_OFFICE, GET_UMBRELLA), naive)
    assert max(policy_return(naive), policy_return(umbrella_first)) < best < optimal_mean_return()
    assert best == pytest.approx(14.0199, abs=1e-4)
    certain = CoffeeRobotEnv(slip=0.0, rain_change=0.0, wish_change=0.0)  # nothing changes by itself: no cost
    assert hierarchy_optimum(certain) == pytest.approx(optimal_mean_return(certain))


def test_the_rain_decides_the_optimal_policy():
    """In the street without the umbrella the robot turns back for it in dry weather (rain may
    come) but walks on in the rain (it is wet already); with coffee at the shop it waits out the rain."""
    mdp = coffee_mdp()
    greedy = (mdp.reward + mdp.go_on @ mdp.finite_horizon_values(200)).argmax(axis=1)

    def act(**features):
        return greedy[np.ravel_multi_index(state(**features), NVEC)]

    assert [act(location=2, raining=r) for r in (0, 1)] == [GO_OFFICE, GO_SHOP]
    assert [act(location=5, robot_coffee=1, raining=r) for r in (0, 1)] == [GO_OFFICE, GO_SHOP]  # go_shop at the shop: wait
    assert act(location=0) == GET_UMBRELLA


# -- gymnasium semantics and bad input ------------------------------------------------------------


def test_check_env_and_time_limit():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(gym.make("CSRL/Coffee-v0", render_mode="rgb_array").unwrapped, skip_render_check=False)
    env = gym.make("CSRL/Coffee-v0")
    env.reset(seed=0, options={"state": state(location=3)})
    for t in range(200):
        _, _, terminated, truncated, _ = env.step(GO_OFFICE)
        assert not terminated and truncated == (t == 199)


def test_a_taken_delivery_terminates():
    env = gym.make("CSRL/Coffee-v0")
    obs, _ = env.reset(options={"state": state(robot_coffee=1, user_wants=1)})
    obs, reward, terminated, truncated, _ = env.step(DELIVER)
    assert (reward, terminated, truncated, int(obs[4])) == (40.0, True, False, 0)


@pytest.mark.parametrize("kwargs, message", [
    ({"slip": 1.0}, r"slip must be in \[0, 1\)"), ({"slip": -0.1}, "slip must be in"), ({"rain_change": 1.5}, "rain_change must be in"),
    ({"wish_change": "0.1"}, "wish_change must be a number"), ({"slip": True}, "slip must be a number"),
    ({"render_mode": "video"}, "render_mode must be one of"),
])
def test_bad_arguments_are_refused(kwargs, message):
    with pytest.raises(ValueError, match=message):
        CoffeeRobotEnv(**kwargs)


def test_bad_actions_and_states_are_refused():
    env = CoffeeRobotEnv()
    env.reset(seed=0)
    for bad in (5, -1, 1.5, "go"):
        with pytest.raises(ValueError, match="invalid action"):
            env.step(bad)
    env.step(np.int64(1))
    env.step(np.array(1))
    with pytest.raises(ValueError, match="invalid state"):
        env.reset(options={"state": [6, 0, 0, 0, 0, 0]})
    with pytest.raises(ValueError, match="invalid state"):
        transition([0, 0, 0], 0)
    with pytest.raises(ValueError, match="a policy is 192 actions"):
        policy_return(np.zeros(10, dtype=int))
    with pytest.raises(TypeError, match="needs a CoffeeRobotEnv"):
        coffee_mdp(gym.make("CSRL/PickupPlace-v0"))


def test_the_model_follows_the_env_s_arguments():
    certain = coffee_mdp(CoffeeRobotEnv(slip=0.0, rain_change=0.0, wish_change=0.0))
    assert set(np.unique(certain.go_on)) == {0.0, 1.0}
    assert optimal_mean_return(CoffeeRobotEnv(slip=0.0, rain_change=0.0, wish_change=0.0)) != optimal_mean_return()


# -- the hierarchy, a short learn, the curves command ---------------------------------------------


def test_the_hierarchy_validates_and_its_components():
    env = gym.make("CSRL/Coffee-v0")
    hierarchy = env.metadata["csrl_hierarchy"]
    assert hierarchy.to_dict() == coffee_hierarchy().to_dict()
    hierarchy.check_observation_space(env.observation_space)
    hierarchy.check_action_space(env.action_space)
    text = hierarchy.describe()
    assert "C1 (raining, wet, user_wants)  owned by: serve" in text
    assert hierarchy.n_parent_action_pairs() == 1476


def test_a_short_learn_works_and_is_scored_exactly():
    model = CSRL("CSRL/Coffee-v0", seed=0).learn(2_000)
    gap = optimality_gap(model)
    assert np.isfinite(gap) and gap >= -1e-9
    assert optimality_gap(model, relative=True) == pytest.approx(gap / optimal_mean_return())
    actions = model.predict(all_states(), deterministic=True)[0]
    assert actions.shape == (192,) and set(actions.tolist()) <= set(range(5))
    assert optimality_gap(model) == gap  # a pure query


def test_the_curves_are_seeded_and_printed(capsys):
    first = coffee_curves.gap_curve("hierarchy", 1, 0, 600, checkpoints=3)
    again = coffee_curves.gap_curve("hierarchy", 1, 0, 600, checkpoints=3)
    assert first["curve"] == again["curve"] and [s for s, _ in first["curve"]] == [200, 400, 600]
    coffee_curves.main(["--m", "1", "--seeds", "1", "--configs", "flat,hierarchy", "--steps", "300"])
    out = capsys.readouterr().out
    assert "optimal mean return 14.1773" in out and "m=1: % below the optimum" in out
    assert "\n  flat " in out and "\n  hierarchy " in out


@pytest.mark.parametrize("argv, message", [
    (["--m", "0"], "whole numbers >= 1"), (["--m", "x"], "comma-separated whole numbers"),
    (["--configs", "deep"], "unknown configurations"), (["--seeds", "0"], "--seeds must be at least 1"),
    (["--steps", "5"], "--steps must be at least"),
])
def test_the_curves_command_refuses_bad_arguments(argv, message, capsys):
    with pytest.raises(SystemExit):
        coffee_curves.main(argv)
    assert message in capsys.readouterr().err


def test_make_model_names_the_configurations():
    with pytest.raises(ValueError, match="unknown configuration 'deep'"):
        coffee_curves.make_model("deep", 1, 0)
    flat = coffee_curves.make_model("flat", 1, 0)
    assert [n.name for n in flat.core.hierarchy.nodes] == ["flat"]
    assert coffee_curves.make_model("hierarchy_parents", 1, 0).parent_learning
