"""Property-based checks (hypothesis) on random hierarchies and random factored MDPs that
respect them, deterministic and stochastic, with an end of episode that depends on where a
step lands. Every check is against brute force over the full joint state space
(:mod:`factored_mdp`), never against the code's own internals.
"""

from __future__ import annotations

import numpy as np
import pytest
from gymnasium.wrappers import TimeLimit
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from factored_mdp import FactoredMDP, FactoredMDPEnv, all_states, hierarchies, optimal_values, policy_values
from sb3_csrl import CSRL, HierarchyWrapper
from sb3_csrl.execution import CSRLCore
from sb3_csrl.hierarchy import condition_mask
from sb3_csrl.model import FactoredModel, NodeModel, RewardCounts, TransitionCounts
from sb3_csrl.simulation import simulate_task

GAMMA = 0.9
V_MAX = 1.0 / (1.0 - GAMMA)
PROPERTY = settings(max_examples=50, deadline=None, suppress_health_check=[HealthCheck.too_slow])
seeds = st.integers(0, 2**16)


@pytest.fixture(autouse=True)
def publish_every_change(monkeypatch):
    """Known rows publish every change (no ``replan_delta`` lag): exact experience then gives
    exactly the true distributions."""
    monkeypatch.setattr(TransitionCounts, "replan_delta", 0.0)
    monkeypatch.setattr(RewardCounts, "replan_delta", 0.0)


def fed(model: FactoredModel, mdp: FactoredMDP) -> FactoredModel:
    for s, a, r, s2, end in mdp.exact_experience():
        model.observe(s, a, r, s2, end)
    return model


def leaf_tasks(h):
    return [n.name for n in h.tasks if not h.is_composite(n.name)]


# -- the derived structure (Definitions 3, 4; Algorithm 1, line 6) ---------------------------------


@PROPERTY
@given(hierarchies())
def test_components_partition_the_features(h):
    features = sorted(f for c in h.components for f in c.features)
    assert features == list(range(len(h.features)))  # every feature once
    owners = [frozenset(c.nodes) for c in h.components]
    assert len(set(owners)) == len(owners)  # one component per set of owning nodes
    for comp in h.components:
        for node in h.nodes:
            inside = set(comp.features) & set(h.node_features(node.name))
            assert inside in (set(), set(comp.features))  # F_i is a union of components
            assert (node.name in comp.nodes) == bool(inside)


@PROPERTY
@given(hierarchies())
def test_parents_lie_inside_the_nodes_where_the_action_applies(h):
    for comp in h.components:
        for a in range(h.n_actions):
            parent = set(h.parent(comp.index, a))
            applies = [n for n in comp.nodes if a in h.effective_actions(n)]
            if h.factor_action(comp.index, a) == a:
                assert applies
            else:  # a_empty: no node containing the component executes a
                assert not applies
                applies = list(comp.nodes)
            for n in applies:
                assert parent <= set(h.node_features(n))
            assert set(comp.features) <= parent or not comp.nodes
        for n in h.nodes:
            if a in h.effective_actions(n.name):
                assert set(h.reward_parent(a)) <= set(h.node_features(n.name))


# -- Theorem 1 and value iteration ----------------------------------------------------------


def projected(h, name, go_on, reward):
    """The true task model over the node's features: every full state's next-state
    distribution (episode going on) summed over the features outside the node, checked to
    be the same for every full state with the same node values (Theorem 1's premise)."""
    node_features = list(h.node_features(name))
    nvec = h.nvec
    full = all_states(nvec)
    local = all_states(nvec[node_features])
    strides = np.ones(len(node_features), dtype=np.int64)
    for i in range(len(node_features) - 2, -1, -1):
        strides[i] = strides[i + 1] * nvec[node_features[i + 1]]
    to_local = full[:, node_features] @ strides
    actions = list(h.effective_actions(name))
    P = np.zeros((len(local), len(actions), len(local)))
    R = np.zeros((len(local), len(actions)))
    for x in range(len(local)):
        rows = np.flatnonzero(to_local == x)
        for j, a in enumerate(actions):
            each = np.stack([np.bincount(to_local, weights=go_on[s, a], minlength=len(local)) for s in rows])
            np.testing.assert_allclose(each, np.broadcast_to(each[0], each.shape), atol=1e-12)
            P[x, j], R[x, j] = each[0], reward[rows[0], a]
            assert np.all(reward[rows, a] == R[x, j])
    return P, R, local, node_features


@PROPERTY
@given(hierarchies(), seeds, st.booleans())
def test_theorem1_product_is_the_true_task_model(h, seed, stochastic):
    mdp = FactoredMDP.random(h, seed, stochastic)
    go_on, _, reward = mdp.tables()
    model = fed(FactoredModel(h, m=1), mdp)
    for name in leaf_tasks(h) + ["root"]:
        node = NodeModel(model, name, GAMMA, V_MAX, learned_termination=True)
        node.rebuild()
        assert node.known.all()
        P, R, local, node_features = projected(h, name, go_on, reward)
        got = np.zeros_like(P)
        S, A, B = node.nxt.shape
        np.add.at(got, (np.repeat(np.arange(S), A * B), np.tile(np.repeat(np.arange(A), B), S), node.nxt.ravel()), node.prob.ravel())
        np.testing.assert_allclose(got, P, atol=1e-12, err_msg=name)  # P(F_i', not ended | F_i, a)
        np.testing.assert_array_equal(node.reward, R)
        goal = h.node(name).goal if name != "root" else None
        terminal = condition_mask(goal, {h.feature_names[f]: local[:, i] for i, f in enumerate(node_features)}, len(local)) if goal else None
        np.testing.assert_allclose(node.values, optimal_values(P, R, GAMMA, terminal), atol=1e-6, err_msg=name)


@PROPERTY
@given(hierarchies(), seeds, st.booleans())
def test_greedy_policy_is_optimal_from_every_state_once_everything_is_known(h, seed, stochastic):
    mdp = FactoredMDP.random(h, seed, stochastic)
    go_on, _, reward = mdp.tables()
    core = CSRLCore(h, m=1, gamma=GAMMA, r_max=1.0, planning="global", tol=1e-12)
    fed(core.model, mdp)
    policy = core.greedy_actions(all_states(h.nvec))
    np.testing.assert_allclose(policy_values(go_on, reward, GAMMA, policy), optimal_values(go_on, reward, GAMMA), atol=1e-6)


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(hierarchies(max_values=2), seeds)
def test_learning_reaches_the_optimum_from_every_state(h, seed):
    """Deterministic dynamics, m=1, episodes from anywhere: after enough real steps the
    greedy policy's exact value equals the optimal one from every start state."""
    mdp = FactoredMDP.random(h, seed, stochastic=False)
    go_on, _, reward = mdp.tables()
    env = TimeLimit(HierarchyWrapper(FactoredMDPEnv(mdp), h), max_episode_steps=20)
    model = CSRL(env, planning="global", gamma=GAMMA, seed=seed).learn(3_000)
    policy = model.predict(all_states(h.nvec), deterministic=True)[0]
    np.testing.assert_allclose(policy_values(go_on, reward, GAMMA, policy), optimal_values(go_on, reward, GAMMA), atol=1e-6)


# -- SimulateTask (Algorithm 3) -----------------------------------------------------------------


@PROPERTY
@given(hierarchies(), seeds, st.booleans(), st.data())
def test_simulated_end_states_converge_to_the_true_distribution(h, seed, stochastic, data):
    mdp = FactoredMDP.random(h, seed, stochastic)
    go_on, ends, reward = mdp.tables()
    core = CSRLCore(h, m=1, gamma=GAMMA, r_max=1.0, tol=1e-12)
    fed(core.model, mdp)
    name = data.draw(st.sampled_from(leaf_tasks(h)))
    node = core.nodes[name]
    node.plan()
    states = all_states(h.nvec)
    goal = condition_mask(h.node(name).goal, h.columns(states), len(states))
    start = data.draw(st.sampled_from(np.flatnonzero(~goal).tolist()))
    # the true chain of the task's greedy policy over full states, until its goal or the end
    policy = node.greedy_actions(states)
    rows = np.arange(len(states))
    moves, stops = go_on[rows, policy], ends[rows, policy]
    Q = np.where(goal[None, :], 0.0, moves)
    Q[goal] = 0.0
    unfinished = np.linalg.matrix_power(Q, 1000)[start].sum()
    if unfinished > 0.999:
        assert not simulate_task(core.packed, node, states[start], num_sim=10, num_steps=1000, gamma=GAMMA, seed=seed, learned_termination=True).success
        return
    assume(unfinished < 1e-9)
    occupancy, discounted, at = np.zeros(len(states)), np.zeros(len(states)), np.eye(len(states))[start]
    for t in range(1000):  # the chain from start (it finishes within 1000 steps, see above)
        occupancy += at
        discounted += GAMMA**t * at
        at = at @ Q
    reach_goal = occupancy @ np.where(goal[None, :], moves, 0.0)  # arrive at a goal state, the episode going on
    end_there = occupancy @ stops  # the step ending the episode lands there
    n = 20_000
    result = simulate_task(core.packed, node, states[start], num_sim=n, num_steps=1000, gamma=GAMMA, seed=seed, learned_termination=True)
    assert result.success
    index = result.states @ np.array([int(np.prod(h.nvec[i + 1 :])) for i in range(len(h.nvec))])
    counts_goal = np.bincount(index[~result.ended], minlength=len(states)) / len(index)
    counts_end = np.bincount(index[result.ended], minlength=len(states)) / len(index)
    if len(index) == 1:  # one rollout: the model on its path is deterministic, so exactly the truth
        np.testing.assert_allclose(counts_goal + counts_end, reach_goal + end_there, atol=1e-12)
        return
    tv = 0.5 * (np.abs(counts_goal - reach_goal).sum() + np.abs(counts_end - end_there).sum())
    assert tv < 0.04
    expected = discounted @ reward[rows, policy]
    assert abs(result.returns.mean() - expected) < 5 * result.returns.std() / np.sqrt(n) + 1e-9


# -- only the goal pays (goal-directed ties) ----------------------------------------------------


def goal_only(mdp: FactoredMDP, seed: int) -> FactoredMDP:
    """The MDP with every reward 0 but one: a random action, from a random value of its reward
    features, pays 1 and ends the episode (a goal; every other step ends it as before)."""
    h = mdp.hierarchy
    rng = np.random.default_rng(seed)
    a = int(rng.integers(h.n_actions))
    reward = [{u: 0.0 for u in table} for table in mdp.reward]
    u = list(reward[a])[int(rng.integers(len(reward[a])))]
    reward[a][u] = 1.0
    end = [dict(table) for table in mdp.end]
    for (u0, v) in end[a]:
        if u0 == u:
            end[a][(u0, v)] = 1.0
    return FactoredMDP(h, mdp.factors, reward, end)


def true_task_chain(h, name, go_on, ends, reward, policy):
    """Over full states, for a task run with ``policy``: its goal mask, and per state the
    (exact) discounted reward, reach of the goal and, in a deterministic MDP, where it ends."""
    states = all_states(h.nvec)
    goal = condition_mask(h.node(name).goal, h.columns(states), len(states))
    rows = np.arange(len(states))
    P = go_on[rows, policy] * ~goal[None, :]  # moving on inside the task
    M = np.eye(len(states)) - GAMMA * P
    value = np.linalg.solve(M, reward[rows, policy])
    reach = np.linalg.solve(M, GAMMA * go_on[rows, policy][:, goal].sum(axis=1))
    return goal, value, reach


def best_lexicographic(h, name, go_on, reward):
    """Value iteration for a task over full states (its actions only, its goal terminal): the
    best local value, then the best reach of its goal among the actions that attain it."""
    states = all_states(h.nvec)
    goal = condition_mask(h.node(name).goal, h.columns(states), len(states))
    actions = list(h.effective_actions(name))
    G, R = go_on[:, actions], reward[:, actions]
    values = np.zeros(len(states))
    while True:
        new = np.where(goal, 0.0, (R + GAMMA * G @ values).max(axis=1))
        if np.max(np.abs(new - values)) < 1e-13:
            break
        values = new
    q = R + GAMMA * G @ values
    eligible = q >= q.max(axis=1, keepdims=True) - 1e-9
    reach = np.zeros(len(states))
    while True:
        q_reach = GAMMA * (G * ~goal[None, None, :]) @ reach + GAMMA * G[:, :, goal].sum(axis=2)
        new = np.where(goal, 1.0, np.where(eligible, q_reach, -1.0).max(axis=1))
        if np.max(np.abs(new - reach)) < 1e-13:
            return goal, values, new
        reach = new


@PROPERTY
@given(hierarchies(), seeds, st.booleans())
def test_where_only_the_goal_pays_every_task_reaches_its_goal_optimally(h, seed, stochastic):
    """Rewards 0 but at one goal transition: every leaf task's greedy policy (all pairs known)
    has the best local value and, among the policies that have it, the best reach of its goal
    (value iteration over full states), from every state."""
    mdp = goal_only(FactoredMDP.random(h, seed, stochastic), seed)
    go_on, ends, reward = mdp.tables()
    core = CSRLCore(h, m=1, gamma=GAMMA, r_max=1.0, tol=1e-12)
    fed(core.model, mdp)
    states = all_states(h.nvec)
    for name in leaf_tasks(h):
        policy = core.nodes[name].greedy_actions(states)
        goal, value, reach = true_task_chain(h, name, go_on, ends, reward, policy)
        _, best_value, best_reach = best_lexicographic(h, name, go_on, reward)
        np.testing.assert_allclose(value[~goal], best_value[~goal], atol=1e-7, err_msg=name)
        np.testing.assert_allclose(reach[~goal], best_reach[~goal], atol=1e-7, err_msg=name)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
@given(hierarchies(), seeds)
def test_where_only_the_goal_pays_task_selection_is_optimal(h, seed):
    """Deterministic dynamics, rewards 0 but at one goal transition, every pair known: the root's
    choice of task (Algorithms 2 and 3) is optimal against value iteration on the true SMDP of
    its tasks (each run with its greedy policy until its goal or the episode's end), from every
    state where a task can start. (Instances where a task admitted somewhere can never reach its
    goal from there are left out: the paper's rule makes such a pair fictitious for good.)"""
    mdp = goal_only(FactoredMDP.random(h, seed, stochastic=False), seed)
    go_on, ends, reward = mdp.tables()
    core = CSRLCore(h, m=1, gamma=GAMMA, r_max=1.0, tol=1e-12)
    fed(core.model, mdp)
    states = all_states(h.nvec)
    S = len(states)
    tasks = [h.node(n) for n in h.root]
    applicable = h.can_start(tasks, states)
    # each task's option from every state: (discounted reward, discount, next state or -1 if the episode ended)
    options = []
    for task in tasks:
        policy = core.nodes[task.name].greedy_actions(states)
        goal = condition_mask(task.goal, h.columns(states), S)
        out = []
        for s in range(S):
            ret, disc, at, ended = 0.0, 1.0, s, False
            for _ in range(4 * S):
                a = policy[at]
                ret += disc * reward[at, a]
                disc *= GAMMA
                nxt = np.flatnonzero(go_on[at, a] > 0)
                if not len(nxt):
                    ended = True
                    break
                at = int(nxt[0])
                if goal[at]:
                    break
            else:
                assume(not applicable[s, tasks.index(task)])  # loops forever where it may start
            out.append((ret, disc, -1 if ended else at))
        options.append(out)
    values = np.zeros(S)
    for _ in range(10_000):
        q = np.full((S, len(tasks)), -np.inf)
        for i in range(len(tasks)):
            for s in np.flatnonzero(applicable[:, i]):
                ret, disc, at = options[i][s]
                q[s, i] = ret + (disc * values[at] if at >= 0 else 0.0)
        new = np.where(applicable.any(axis=1), q.max(axis=1), 0.0)
        if np.max(np.abs(new - values)) < 1e-13:
            break
        values = new
    for s in np.flatnonzero(applicable.any(axis=1)):
        chosen = core.leaf_for(states[s].tolist())
        assert q[s, [t.name for t in tasks].index(chosen)] >= values[s] - 1e-7, (s, chosen)
