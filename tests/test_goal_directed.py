"""Goal-directed ties and pseudo-rewards: subtasks reach their goals where only the goal pays.

Every check is against an independent reference: brute force over all deterministic policies
(lexicographic: the best local value, then the best reach of the goal among the policies
that attain it), the exact dense model of pickup and place, and pseudo-rewards written by hand.
"""

from __future__ import annotations

import itertools
import json

import gymnasium as gym
import numpy as np
import pytest

import sb3_csrl  # noqa: F401  (registers the environments)
from csrl_envs.pickup_place import PickupPlaceEnv, pickup_place_exact_model, pickup_place_hierarchy
from sb3_csrl import CSRL, Fragment, Hierarchy, HierarchyError, Task
from sb3_csrl.execution import CSRLCore
from sb3_csrl import planning

GAMMA = 0.9
TOL = 1e-10
NO_LIMIT = np.int64(1) << 60


# -- the kernels against brute force ---------------------------------------------------------------


def zero_reward_mdp(seed: int, S: int, A: int, B: int) -> dict[str, np.ndarray]:
    """A random task model where the local reward is 0 everywhere and some states are goals:
    every policy has value 0, only the reach of the goal tells them apart."""
    rng = np.random.default_rng(seed)
    nxt = rng.integers(0, S, size=(S, A, B)).astype(np.int64)
    prob = rng.dirichlet(np.ones(B), size=(S, A))
    terminal = np.zeros(S, dtype=bool)
    terminal[rng.choice(np.arange(1, S), size=max(1, S // 5), replace=False)] = True
    reward = np.zeros((S, A))
    if seed % 2:  # some episode ends, where the mass of the row drops (worth 0, no reach)
        prob = prob * np.where(rng.random((S, A)) < 0.2, 0.5, 1.0)[..., None]
    return dict(nxt=nxt, prob=prob, reward=reward, known=np.ones((S, A), dtype=bool), terminal=terminal)


def task_model(mdp, goal_directed=True, reach_unknown=1.0):
    slack, reach_slack = planning.goal_slacks(TOL, GAMMA)
    return planning.TaskModel(
        mdp["nxt"], mdp["prob"], mdp["reward"], mdp["known"], mdp["terminal"], GAMMA, 1.0 / (1 - GAMMA),
        goal_directed, slack, reach_slack, reach_unknown,
    )


def solve(mdp, goal_value=None):
    S, A, B = mdp["nxt"].shape
    model = task_model(mdp)
    links = planning.no_predecessors(S, S * A * B)
    for a in range(A):
        planning.relink(model, links, np.arange(S, dtype=np.int64), a)
    terminal = mdp["terminal"]
    values = np.where(terminal, 0.0 if goal_value is None else goal_value, 1.0 / (1 - GAMMA))
    reach = np.where(terminal, 1.0, 1.0)
    planning.propagate(model, links, values, reach, np.arange(S, dtype=np.int64), TOL, NO_LIMIT)
    return model, values, reach


def dense_transitions(mdp):
    S, A, B = mdp["nxt"].shape
    P = np.zeros((S, A, S))
    for s, a, j in itertools.product(range(S), range(A), range(B)):
        P[s, a, mdp["nxt"][s, a, j]] += mdp["prob"][s, a, j]
    return P


def policy_value(mdp, policy, terminal_value):
    """Exact (value, reach) of a deterministic policy: terminal states worth ``terminal_value``
    (and reach 1), the chain solved linearly."""
    S = len(policy)
    P = dense_transitions(mdp)[np.arange(S), policy]
    go = ~mdp["terminal"]
    M = np.eye(S) - GAMMA * P * go[None, :]
    r = mdp["reward"][np.arange(S), policy] + GAMMA * P[:, ~go] @ terminal_value[~go]
    reach = GAMMA * P[:, ~go].sum(axis=1)
    value, reach = np.linalg.solve(M, r), np.linalg.solve(M, reach)
    return np.where(go, value, terminal_value), np.where(go, reach, 1.0)


def brute_force_lexicographic(mdp, terminal_value):
    """Per state: the best value over all policies, then the best reach among the policies
    whose value there is (within 1e-9) that best."""
    S, A, _ = mdp["nxt"].shape
    results = [policy_value(mdp, np.array(p), terminal_value) for p in itertools.product(range(A), repeat=S)]
    values = np.array([v for v, _ in results])
    reaches = np.array([r for _, r in results])
    best = values.max(axis=0)
    best_reach = np.where(values >= best - 1e-9, reaches, -1.0).max(axis=0)
    return best, best_reach


@pytest.mark.parametrize("seed,S,A,B", [(0, 6, 3, 1), (1, 7, 2, 2), (2, 8, 2, 1), (3, 6, 3, 2), (4, 7, 3, 1)])
def test_reach_is_the_best_among_the_best_valued_policies(seed, S, A, B):
    mdp = zero_reward_mdp(seed, S, A, B)
    model, values, reach = solve(mdp)
    want_value, want_reach = brute_force_lexicographic(mdp, np.zeros(S))
    np.testing.assert_allclose(values, want_value, atol=1e-8)
    np.testing.assert_allclose(reach, want_reach, atol=1e-8)
    # the greedy policy attains it: its exact reach is the best one from every state
    policy = np.array([planning.greedy_action(model, values, reach, s) for s in range(S)])
    _, got_reach = policy_value(mdp, policy, np.zeros(S))
    np.testing.assert_allclose(got_reach, want_reach, atol=1e-8)


@pytest.mark.parametrize("seed", range(4))
def test_the_local_value_comes_first(seed):
    """With rewards, reach only decides among the actions of the best value: the value is the
    plain optimum, and the greedy policy's value is optimal."""
    mdp = zero_reward_mdp(seed, 7, 2, 2)
    mdp["reward"] = np.random.default_rng(seed).choice([-1.0, 0.0, 0.0, 1.0], size=(7, 2))
    goal_value = np.where(mdp["terminal"], np.random.default_rng(seed + 1).uniform(-1, 2, 7), 0.0)  # a pseudo-reward
    model, values, reach = solve(mdp, goal_value)
    want_value, want_reach = brute_force_lexicographic(mdp, goal_value)
    np.testing.assert_allclose(values, want_value, atol=1e-8)
    np.testing.assert_allclose(reach, want_reach, atol=1e-8)
    policy = np.array([planning.greedy_action(model, values, reach, s) for s in range(7)])
    np.testing.assert_allclose(policy_value(mdp, policy, goal_value)[0], want_value, atol=1e-8)


def test_ties_without_goal_direction_go_to_the_first_action():
    # state 0: action 0 loops (value 0), action 1 reaches the goal (value 0): both tied
    nxt = np.array([[[0], [1]], [[1], [1]]], dtype=np.int64)
    mdp = dict(nxt=nxt, prob=np.ones((2, 2, 1)), reward=np.zeros((2, 2)), known=np.ones((2, 2), dtype=bool), terminal=np.array([False, True]))
    values, reach = np.zeros(2), np.array([0.0, 1.0])
    reach[0] = GAMMA  # as propagate leaves it
    assert planning.greedy_action(task_model(mdp, goal_directed=False), values, reach, 0) == 0  # the paper's first best
    assert planning.greedy_action(task_model(mdp), values, reach, 0) == 1
    # an unknown pair reaches the goal at once under R-MAX's optimism, never without it
    mdp["known"][0, 1] = False
    v_max = 1.0 / (1 - GAMMA)
    assert planning.greedy_action(task_model(mdp), np.array([v_max, 0.0]), reach, 0) == 1
    q = np.array([[v_max, v_max]])
    assert planning.greedy_choice(q, np.array([[0.5, 0.0]]), task_model(mdp, reach_unknown=0.0))[0] == 0


# -- where only the goal pays: pickup and place with sparse rewards ----------------------------------


def feed_every_pair(core: CSRLCore, exact) -> None:
    """Every state-action pair of the exact model, once (m=1: the whole model is known)."""
    states = exact.features(np.arange(exact.n_states))
    nxt = exact.features(exact.next_state)
    for s in range(exact.n_states):
        for a in range(exact.n_actions):
            core.observe(states[s].tolist(), a, float(exact.reward[s, a]), nxt[s, a].tolist(), bool(exact.terminated[s, a]), bool(exact.terminated[s, a]))


@pytest.mark.parametrize("goal_directed", [True, False])
def test_sparse_pickup_place_is_solved_only_with_goal_directed_ties(goal_directed):
    """Only the delivery pays (+20, nothing else): once the model is known, the hierarchy's
    policy is the set of shortest deliveries (exactly optimal on the dense model) with
    goal-directed ties, and never delivers from most starts without them (Get, whose local
    reward is 0 everywhere, acts arbitrarily)."""
    sparse, dense = pickup_place_exact_model(sparse=True), pickup_place_exact_model()
    core = CSRLCore(pickup_place_hierarchy(), m=1, gamma=0.99, r_max=20.0, goal_directed=goal_directed)
    feed_every_pair(core, sparse)
    states = dense.features(np.arange(dense.n_states))
    for policy in (core.greedy_actions(states), core.deployed_actions(states)):
        returns = dense.evaluate(policy)
        if goal_directed:
            np.testing.assert_allclose(returns, dense.optimal_values()[dense.initial_states])
        else:
            assert np.mean(returns <= -1000 + 1e-9) > 0.5  # most starts: stuck until the cap


@pytest.mark.parametrize(
    "settings",
    [{"task_selection": "random"}, {"task_selection": "smdp_rmax"}, {"task_selection": "random", "dbn": True}, {"planning": "global", "dbn": True}],
    ids=["random_selection", "smdp_rmax", "factored_rmax_tasks", "factored_rmax_flat"],
)
def test_sparse_pickup_place_with_every_task_selection_and_a_dbn(settings):
    """The same for random and SMDP-RMAX task selection and for Factored R-MAX's DBN, through the
    tasks (each task's model from the DBN) or flat (no tasks: the goal is the root's, nothing to
    tie-break, and the delivery's reward decides)."""
    from csrl_envs.pickup_place import pickup_place_dbn

    settings = dict(settings)
    hierarchy = pickup_place_hierarchy().with_dbn(pickup_place_dbn()) if settings.pop("dbn", False) else pickup_place_hierarchy()
    sparse, dense = pickup_place_exact_model(sparse=True), pickup_place_exact_model()
    core = CSRLCore(hierarchy, m=1, gamma=0.99, r_max=20.0, **settings)
    feed_every_pair(core, sparse)
    states = dense.features(np.arange(dense.n_states))
    for policy in (core.greedy_actions(states), core.deployed_actions(states)):
        np.testing.assert_allclose(dense.evaluate(policy), dense.optimal_values()[dense.initial_states])


@pytest.mark.slow
@pytest.mark.parametrize("algorithm", ["multi_csrl", "multi_frmax"])
def test_sparse_household_is_done_with_composite_tasks_and_a_fixed_room_order(algorithm):
    """Only the chores pay (+40 each): Multi-CSRL (rooms are composite tasks, their SMDPs
    goal-directed toward their all-chores-done goal) and Multi-FRMAX (Factored R-MAX per room,
    rooms in the paper's fixed order, GoTo(room) tasks with no reward at all) both do all ten
    chores in the last 20 of 120 episodes (400 each: the optimum)."""
    from csrl_envs.household import fixed_room_order
    from sb3_csrl import FactoredRMAX
    from sb3_csrl.benchmark.runs import EpisodeRecorder

    env = gym.make("CSRL/Household-v0", sparse=True)
    if algorithm == "multi_csrl":
        model = CSRL(env, seed=0)
    else:
        model = FactoredRMAX(env, task_selection="fixed_order", composite_planning="flat", task_order=fixed_room_order, seed=0)
    recorder = EpisodeRecorder(120)
    model.learn(10**7, callback=recorder)
    assert np.mean(recorder.returns[-20:]) >= 400 * 0.95


@pytest.mark.slow
def test_sparse_pickup_place_learns_the_shortest_deliveries():
    """Learning on the sparse env (m=1): the greedy policy is exactly optimal on the dense exact
    model after 20,000 steps (the dense env needs about 11,000; the benchmark's sparse suite
    measures both)."""
    model = CSRL(gym.make("CSRL/PickupPlace-v0", sparse=True), seed=0).learn(20_000)
    dense = pickup_place_exact_model()
    states = dense.features(np.arange(dense.n_states))
    for deterministic in (True, False):
        returns = dense.evaluate(model.predict(states, deterministic=deterministic)[0])
        np.testing.assert_allclose(returns, dense.optimal_values()[dense.initial_states])


def test_sparse_envs_pay_only_the_goals():
    env = PickupPlaceEnv(sparse=True)
    env.reset(seed=0, options={"state": [0, 0, 0, 1]})
    assert env.step(4)[1] == 0.0  # a pickup away from the object: no penalty
    assert env.step(0)[1] == 0.0  # a move: no step cost
    sparse, dense = pickup_place_exact_model(sparse=True), pickup_place_exact_model()
    np.testing.assert_array_equal(sparse.next_state, dense.next_state)
    np.testing.assert_array_equal(sparse.reward, np.where(dense.reward > 0, dense.reward, 0.0))
    with pytest.raises(ValueError, match="sparse must be True or False"):
        PickupPlaceEnv(sparse="yes")


def test_sparse_household_oracle():
    from csrl_envs.household import HouseholdEnv

    env = HouseholdEnv(sparse=True)
    assert env.optimal_mean_return() == 400.0
    state = env.reset(seed=0)[0]
    state[2:5] = 1
    assert env.optimal_value(state) == 40.0 * 7
    for p, _, reward, _ in env.transition_distribution(state, 0) + env.transition_distribution(state, 3):
        assert reward == 0.0  # a move, and a chore already done: nothing
    assert HouseholdEnv().optimal_mean_return() < 400.0  # the dense one pays for the steps


# -- pseudo-rewards ---------------------------------------------------------------------------------


def shaped_hierarchy(pseudo) -> Hierarchy:
    h = pickup_place_hierarchy()
    d = h.to_dict()
    get = next(n for n in d["nodes"] if n["name"] == "get")
    get["pseudo_reward"] = pseudo
    return Hierarchy.from_dict(d)


@pytest.mark.parametrize("pseudo", [5.0, [[{"robot": [0, 1, 2]}, 3.0], [None, 1.0]]])
def test_pseudo_reward_round_trip_and_describe(pseudo, tmp_path):
    h = shaped_hierarchy(pseudo)
    again = Hierarchy.from_json(h.to_json())
    assert again.to_dict() == h.to_dict()
    assert json.loads(h.to_json())["nodes"][0]["pseudo_reward"] == pseudo
    text = h.describe()
    assert "Pseudo-rewards" in text and "get" in text.split("Pseudo-rewards")[1]
    # saved and loaded with a model, safe or not
    env = gym.make("CSRL/PickupPlace-v0")
    model = CSRL(env, hierarchy=h, seed=0).learn(300)
    model.save(tmp_path / "shaped")
    for safe in (False, True):
        loaded = CSRL.load(tmp_path / "shaped", env=env, hierarchy="saved", safe=safe)
        assert loaded.hierarchy.to_dict() == h.to_dict()
        assert "Pseudo-rewards" in loaded.describe()
        states = np.array([[0, 0, 0, 1], [55, 3, 1, 6]])
        for det in (True, False):
            np.testing.assert_array_equal(loaded.predict(states, deterministic=det)[0], model.predict(states, deterministic=det)[0])
    # without one, the description is as before (older saved models stay equal to it)
    assert "pseudo_reward" not in json.dumps(pickup_place_hierarchy().to_dict())


def _leave_row(pseudo) -> CSRLCore:
    """A one-task hierarchy on pickup and place's map: leave the bottom row (cells 0..9) by any
    of the cells 10..19, every pair known, no reward anywhere."""
    from csrl_envs.pickup_place import NEXT_CELL

    h = Hierarchy(
        features={"robot": 100}, actions=["north", "south", "east", "west"],
        nodes=[Task("leave", ["robot"], ["north", "south", "east", "west"], goal={"not": {"robot": list(range(10))}},
                    input={"robot": list(range(10))}, pseudo_reward=pseudo)],
        root=["leave"], r_max=1.0,
    )
    core = CSRLCore(h, m=1, gamma=0.9, r_max=1.0)
    for cell in range(100):
        for a in range(4):
            core.observe([cell], a, 0.0, [int(NEXT_CELL[cell, a])], False, False)
    return core


def test_a_pseudo_reward_shapes_the_task_not_what_the_parent_sees():
    """From cell 8 (x=8, y=0) the nearest exit is north (cell 18); a pseudo-reward paid only at
    cell 19 sends the task east first, then north. The rewards the parent sees stay 0."""
    shaped, plain = _leave_row([[{"robot": 19}, 1.0]]), _leave_row(None)
    assert plain.greedy_actions(np.array([[8]]))[0] == 0  # north: the nearest exit
    assert shaped.greedy_actions(np.array([[8]]))[0] == 2  # east, to leave by the paid cell
    node = shaped.nodes["leave"]
    assert node.values[node.state_index([19])] == 1.0 and node.values[node.state_index([18])] == 0.0
    outcome = shaped.selections["root"].outcome((8,), 0)  # what the root's SMDP sees of the task
    assert outcome.success and outcome.states[0].tolist() == [19] and outcome.returns[0] == 0.0


@pytest.mark.parametrize(
    "pseudo, message",
    [
        ("lots", "must be a number or a list"),
        (float("nan"), "must be finite"),
        ([[{"battery": 1}, 1.0]], "unknown feature 'battery'"),
        ([[{"destination": 1}, 1.0]], "not among the relevant features"),
        ([[{"held": 1}, "one"]], "must give a finite number"),
        ([{"held": 1}], "must be a .condition, value. pair"),
        (True, "must be a number or a list"),
    ],
)
def test_bad_pseudo_rewards_are_refused_with_the_task_named(pseudo, message):
    with pytest.raises(HierarchyError, match=message) as info:
        Hierarchy(
            features={"robot": 100, "object": 8, "held": 2, "destination": 8}, actions=["a", "b"],
            nodes=[Task("get", ["robot", "object", "held"], ["a"], goal={"held": 1}, pseudo_reward=pseudo), Fragment("f", ["robot"], ["b"])],
            root=["get"],
        )
    assert "task 'get'" in str(info.value)


def test_a_pseudo_reward_needs_a_goal():
    with pytest.raises(HierarchyError, match="no goal"):
        Hierarchy(features={"x": 3}, actions=["a"], nodes=[Task("t", ["x"], ["a"], pseudo_reward=1.0)], root=["t"])


# -- R-MAXQ: Dietterich's pseudo-reward ---------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("shaped", [True, False])
def test_rmaxq_needs_a_pseudo_reward_where_only_the_delivery_pays(shaped):
    """Sparse pickup and place, m=1: with a pseudo-reward of 1 on each navigate_t and on get,
    R-MAXQ's deployment policy is exactly optimal on the dense model after 6,000 steps (3,000 on
    seed 0); without one (R-MAXQ as published) its navigation subtasks never end."""
    from csrl_envs.pickup_place import maxq_hierarchy
    from sb3_csrl import RMAXQ
    from sb3_csrl.maxq import MaxQHierarchy

    spec = maxq_hierarchy().to_dict()
    if shaped:
        for task in spec["tasks"]:
            if task["name"].startswith("navigate_") or task["name"] == "get":
                task["pseudo_reward"] = 1.0
    hierarchy = MaxQHierarchy.from_dict(spec)
    assert ("pseudo-reward: 1 at every goal state" in hierarchy.describe()) == shaped
    model = RMAXQ(gym.make("CSRL/PickupPlace-v0", sparse=True), m=1, maxq_hierarchy=hierarchy, seed=0).learn(6_000)
    dense = pickup_place_exact_model()
    returns = dense.evaluate(model.predict(dense.features(np.arange(dense.n_states)), deterministic=True)[0])
    optimal = np.allclose(returns, dense.optimal_values()[dense.initial_states])
    assert optimal == shaped
