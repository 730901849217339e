"""Tests of sb3_csrl.planning: asynchronous value iteration against a brute-force solver.

The brute force enumerates every deterministic policy, solves its linear system exactly
with numpy and takes the per-state maximum (the optimal value of a finite MDP).
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from sb3_csrl import planning

GAMMA = 0.9
R_MAX = 1.0
V_MAX = R_MAX / (1.0 - GAMMA)
TOL = 1e-10
NO_LIMIT = np.int64(1) << 60


def random_mdp(seed: int, S: int, A: int, B: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    nxt = rng.integers(0, S, size=(S, A, B)).astype(np.int64)
    prob = rng.dirichlet(np.ones(B), size=(S, A))
    if B > 1:  # some zero-probability entries (their nxt must be ignored)
        zero = rng.random((S, A, B)) < 0.25
        zero[..., 0] = False
        prob = np.where(zero, 0.0, prob)
        prob /= prob.sum(axis=-1, keepdims=True)
    reward = rng.uniform(-R_MAX, R_MAX, size=(S, A))
    done = np.where(rng.random((S, A)) < 0.15, 1.0, 0.0)
    done = np.where(rng.random((S, A)) < 0.1, 0.5, done)  # some stochastic termination
    # a few unknown pairs (a state with one is worth v_max: keep most states informative),
    # and one state with every action unknown
    known = np.ones((S, A), dtype=bool)
    n_unknown = max(1, S // 5)
    flat = rng.choice(np.arange(A, S * A), size=n_unknown, replace=False)  # never in state 0
    known.flat[flat] = False
    known[S - 1, :] = False
    terminal = rng.random(S) < 0.15
    terminal[0] = False
    prob = prob * (1.0 - done)[..., None]  # a row's mass is the probability of going on
    # garbage in unknown rows: they must be ignored
    prob = np.where(known[..., None], prob, 0.3)
    return dict(
        nxt=nxt,
        prob=prob,
        reward=reward,
        known=known,
        terminal=terminal,
    )


def brute_force(mdp: dict[str, np.ndarray]) -> np.ndarray:
    """max over all deterministic policies of the exact policy value (per state)."""
    nxt, prob, reward, known, terminal = (mdp[k] for k in ("nxt", "prob", "reward", "known", "terminal"))
    S, A, B = nxt.shape
    # dense transition P[s, a, s'] of known rows
    P = np.zeros((S, A, S))
    for s in range(S):
        for a in range(A):
            if known[s, a]:
                for j in range(B):
                    P[s, a, nxt[s, a, j]] += prob[s, a, j]
    policies = np.array(list(itertools.product(range(A), repeat=S)), dtype=np.int64)  # [N, S]
    n = len(policies)
    rows = np.arange(S)
    P_pi = P[rows, policies]  # [N, S, S]
    r_pi = reward[rows, policies]
    k_pi = known[rows, policies]
    M = np.eye(S)[None] - GAMMA * P_pi
    rhs = r_pi.copy()
    # unknown pair: V = v_max; terminal: V = 0 (identity rows)
    fixed = ~k_pi | terminal[None, :]
    M = np.where(fixed[..., None], np.eye(S)[None], M)
    rhs = np.where(~k_pi, V_MAX, rhs)
    rhs = np.where(terminal[None, :], 0.0, rhs)
    V = np.linalg.solve(M, rhs[..., None])[..., 0]
    assert V.shape == (n, S)
    return V.max(axis=0)


def new_links(S: int, A: int, B: int) -> planning.Predecessors:
    return planning.no_predecessors(S, S * A * B)


def task_model(mdp) -> planning.TaskModel:
    return planning.TaskModel(mdp["nxt"], mdp["prob"], mdp["reward"], mdp["known"], mdp["terminal"], GAMMA, V_MAX)


def link_all(mdp, links):
    S, A, _ = mdp["nxt"].shape
    for a in range(A):
        planning.relink(task_model(mdp), links, np.arange(S, dtype=np.int64), a)


def solve(mdp, links, values, seeds):
    reach = np.zeros_like(values)  # not goal-directed: reach is not read
    return planning.propagate(task_model(mdp), links, values, reach, np.asarray(seeds, dtype=np.int64), TOL, NO_LIMIT)


def cold_solve(mdp, init: str = "vmax", seed: int = 0) -> np.ndarray:
    S, A, B = mdp["nxt"].shape
    links = new_links(S, A, B)
    link_all(mdp, links)
    if init == "vmax":
        values = np.full(S, V_MAX)
    else:
        values = np.random.default_rng(seed).uniform(-3 * V_MAX, 3 * V_MAX, size=S)
    values[mdp["terminal"]] = 0.0
    backups = solve(mdp, links, values, np.arange(S))
    assert backups >= int((~mdp["terminal"]).sum())
    return values


def linked_edges(links, S):
    """{edge: target} read by walking every predecessor list, checking the back links."""
    head, edge_next, edge_prev, edge_target = links
    out = {}
    for t in range(S):
        e, prev = head[t], -1
        while e >= 0:
            assert e not in out, "edge in two lists"
            assert edge_target[e] == t
            assert edge_prev[e] == prev
            out[int(e)] = t
            prev, e = e, edge_next[e]
    assert out == {int(e): int(t) for e, t in enumerate(edge_target) if t >= 0}
    return out


def expected_edges(mdp):
    nxt, prob, known = mdp["nxt"], mdp["prob"], mdp["known"]
    S, A, B = nxt.shape
    return {
        (s * A + a) * B + j: int(nxt[s, a, j])
        for s in range(S)
        for a in range(A)
        for j in range(B)
        if known[s, a] and prob[s, a, j] > 0
    }


# (seed, S, A, B) with A**S policies small enough to enumerate
CASES = [
    (0, 6, 4, 1),
    (1, 8, 3, 2),
    (2, 10, 2, 3),
    (3, 12, 2, 2),
    (4, 7, 3, 3),
    (5, 9, 3, 1),
    (6, 6, 4, 3),
]


@pytest.mark.parametrize("seed,S,A,B", CASES)
def test_value_iteration_matches_brute_force(seed, S, A, B):
    mdp = random_mdp(seed, S, A, B)
    want = brute_force(mdp)
    got = cold_solve(mdp)
    np.testing.assert_allclose(got, want, atol=1e-6, rtol=0)
    assert np.all(got[mdp["terminal"]] == 0.0)
    # a state with every action unknown is worth v_max
    all_unknown = ~mdp["known"].any(axis=1) & ~mdp["terminal"]
    np.testing.assert_allclose(got[all_unknown], V_MAX)


@pytest.mark.parametrize("seed,S,A,B", CASES[:4])
def test_value_iteration_from_arbitrary_values(seed, S, A, B):
    mdp = random_mdp(seed, S, A, B)
    got = cold_solve(mdp, init="random", seed=seed + 100)
    np.testing.assert_allclose(got, brute_force(mdp), atol=1e-6, rtol=0)


@pytest.mark.parametrize("seed,S,A,B", CASES)
def test_relink_builds_predecessor_lists(seed, S, A, B):
    mdp = random_mdp(seed, S, A, B)
    links = new_links(S, A, B)
    link_all(mdp, links)
    assert linked_edges(links, S) == expected_edges(mdp)
    # relinking the same rows again changes nothing
    link_all(mdp, links)
    assert linked_edges(links, S) == expected_edges(mdp)


def mutate(mdp, rng):
    """Change a few rows of the MDP in place; return {action: states} of the changed rows."""
    S, A, B = mdp["nxt"].shape
    changed: dict[int, set[int]] = {}
    unknown = np.argwhere(~mdp["known"] & ~mdp["terminal"][:, None])
    known = np.argwhere(mdp["known"] & ~mdp["terminal"][:, None])
    if len(unknown):  # an unknown pair becomes known
        s, a = unknown[rng.integers(len(unknown))]
        mdp["known"][s, a] = True
        mdp["nxt"][s, a] = rng.integers(0, S, size=B)
        mdp["prob"][s, a] = rng.dirichlet(np.ones(B))
        mdp["reward"][s, a] = rng.uniform(-R_MAX, R_MAX)
        changed.setdefault(int(a), set()).add(int(s))
    picks = known[rng.choice(len(known), size=min(3, len(known)), replace=False)]
    s, a = picks[0]  # a reward changes (down: values must also be able to fall)
    mdp["reward"][s, a] = -R_MAX
    changed.setdefault(int(a), set()).add(int(s))
    if len(picks) > 1:  # a transition is redirected (its old edges must be unlinked)
        s, a = picks[1]
        mdp["nxt"][s, a] = rng.integers(0, S, size=B)
        mdp["prob"][s, a] = rng.dirichlet(np.ones(B))
        changed.setdefault(int(a), set()).add(int(s))
    if len(picks) > 2:  # a known pair becomes unknown again
        s, a = picks[2]
        mdp["known"][s, a] = False
        changed.setdefault(int(a), set()).add(int(s))
    return changed


@pytest.mark.parametrize("seed,S,A,B", CASES)
def test_warm_start_equals_cold_solve(seed, S, A, B):
    rng = np.random.default_rng(seed + 1000)
    mdp = random_mdp(seed, S, A, B)
    links = new_links(S, A, B)
    link_all(mdp, links)
    values = np.where(mdp["terminal"], 0.0, V_MAX)
    solve(mdp, links, values, np.arange(S))
    for _ in range(3):  # several successive re-plans on the same links and values
        changed = mutate(mdp, rng)
        seeds = []
        for a, states in changed.items():
            states = np.array(sorted(states), dtype=np.int64)
            planning.relink(task_model(mdp), links, states, a)
            seeds.extend(states.tolist())
        assert linked_edges(links, S) == expected_edges(mdp)
        solve(mdp, links, values, seeds)
        np.testing.assert_allclose(values, cold_solve(mdp), atol=1e-8, rtol=0)
        np.testing.assert_allclose(values, brute_force(mdp), atol=1e-6, rtol=0)


def test_warm_start_touches_only_what_changed():
    # A chain 0 -> 1 -> ... -> 9 (terminal). Changing the reward at state 5 re-evaluates
    # only states 5..0 (its ancestors), not 6..8.
    S = 10
    nxt = np.array([[[min(s + 1, S - 1)]] for s in range(S)], dtype=np.int64)
    mdp = dict(
        nxt=nxt,
        prob=np.ones((S, 1, 1)),
        reward=np.full((S, 1), -0.1),
        known=np.ones((S, 1), dtype=bool),
        terminal=np.arange(S) == S - 1,
    )
    links = new_links(S, 1, 1)
    link_all(mdp, links)
    values = np.where(mdp["terminal"], 0.0, V_MAX)
    solve(mdp, links, values, np.arange(S))
    mdp["reward"][5, 0] = 0.5
    planning.relink(task_model(mdp), links, np.array([5]), 0)
    backups = solve(mdp, links, values, [5])
    assert backups == 6  # states 5, 4, 3, 2, 1, 0
    np.testing.assert_allclose(values, cold_solve(mdp), atol=1e-9)
    np.testing.assert_allclose(values, brute_force(mdp), atol=1e-9)


def test_propagate_respects_max_backups():
    mdp = random_mdp(3, 12, 2, 2)
    S = 12
    links = new_links(S, 2, 2)
    link_all(mdp, links)
    values = np.where(mdp["terminal"], 0.0, V_MAX)
    n = planning.propagate(task_model(mdp), links, values, np.zeros(S), np.arange(S, dtype=np.int64), TOL, np.int64(3))
    assert n == 3


def test_propagate_in_leaves_its_buffers_as_given_and_solves_as_propagate():
    """A node's kept buffers: cut off by max_backups or not, ``queued`` comes back all False, and
    the values are those of propagate with buffers of its own."""
    mdp = random_mdp(4, 12, 2, 2)
    S = 12
    queue, queued = np.empty(S, dtype=np.int64), np.zeros(S, dtype=bool)
    for limit in (np.int64(3), NO_LIMIT):
        results = []
        for own in (False, True):
            links = new_links(S, 2, 2)
            link_all(mdp, links)
            values = np.where(mdp["terminal"], 0.0, V_MAX)
            seeds = np.arange(S, dtype=np.int64)
            if own:
                n = planning.propagate_in(task_model(mdp), links, values, np.zeros(S), seeds, TOL, limit, queue, queued)
                assert not queued.any()
            else:
                n = planning.propagate(task_model(mdp), links, values, np.zeros(S), seeds, TOL, limit)
            results.append((n, values))
        assert results[0][0] == results[1][0]
        np.testing.assert_array_equal(results[0][1], results[1][1])


# --------------------------------------------------------------------------------------
# greedy_action
# --------------------------------------------------------------------------------------


def one_state(rewards, known=None):
    A = len(rewards)
    return dict(
        nxt=np.zeros((1, A, 1), dtype=np.int64),
        prob=np.ones((1, A, 1)),
        reward=np.array([rewards], dtype=np.float64),
        known=np.ones((1, A), dtype=bool) if known is None else np.array([known], dtype=bool),
        terminal=np.zeros(1, dtype=bool),
    )


def greedy(m):
    return planning.greedy_action(task_model(m), np.zeros(1), np.zeros(1), 0)


@pytest.mark.parametrize(
    "rewards, known, expected",
    [
        ([1.0, 2.0, 2.0, 0.0], None, 1),
        ([2.0, 2.0, 2.0], None, 0),
        ([0.0, 1.0, 3.0, 3.0], None, 2),
        ([5.0, 0.0, 0.0, 1.0], [True, False, False, True], 1),  # unknown: v_max = 10, tied
        ([2.0 - 1e-9, 2.0], None, 0),  # within TIE: tied, the first wins
        ([2.0 - 1e-5, 2.0], None, 1),  # beyond TIE: the better one
        ([-1.0, -1.0 + 1e-3, -1.0 + 1e-3], None, 1),
    ],
)
def test_greedy_action_first_best(rewards, known, expected):
    assert greedy(one_state(rewards, known)) == expected


def test_greedy_action_uses_values():
    # 3 states; from 0, action 0 -> state 1 (value 5), action 1 -> state 2 (value 5),
    # action 2 -> state 2 with a higher reward
    nxt = np.array([[[1], [2], [2]], [[1], [1], [1]], [[2], [2], [2]]], dtype=np.int64)
    reward = np.array([[0.0, 0.0, 0.5], [0, 0, 0], [0, 0, 0]])
    model = planning.TaskModel(nxt, np.ones((3, 3, 1)), reward, np.ones((3, 3), dtype=bool), np.zeros(3, dtype=bool), GAMMA, V_MAX)
    reach = np.zeros(3)
    assert planning.greedy_action(model, np.array([0.0, 5.0, 5.0]), reach, 0) == 2
    assert planning.greedy_action(model, np.array([0.0, 6.0, 5.0]), reach, 0) == 0
    reward[0, 2] = 0.0
    assert planning.greedy_action(model, np.array([0.0, 5.0, 5.0]), reach, 0) == 0
