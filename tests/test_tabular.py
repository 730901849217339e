"""Tests of sb3_csrl.tabular: the state indexer against enumeration, the solver against exact
arithmetic.

The references are independent of the module: states enumerated with ``itertools.product``
(its order is mixed radix, the last feature fastest), and optimal values found by enumerating
every deterministic policy and solving its linear system in exact fractions (the optimal value
of a finite discounted MDP is the per-state maximum over policies). An SMDP's multi-step choice
is checked against the MDP that spells its steps out as a chain of zero-reward states.
"""

from __future__ import annotations

import itertools
from fractions import Fraction

import numpy as np
import pytest
import scipy.sparse as sp

from sb3_csrl import tabular

NVEC = (3, 1, 4, 2)


def all_states(nvec) -> np.ndarray:
    return np.array(list(itertools.product(*[range(n) for n in nvec])), dtype=np.int64).reshape(-1, len(nvec))


# -- the state indexer ---------------------------------------------------------------------


@pytest.mark.parametrize("features", [None, (0, 1, 2, 3), (2, 0), (3,), (1, 3), ()])
def test_an_index_numbers_the_values_of_its_features_in_enumeration_order(features):
    index = tabular.StateIndex(NVEC, features)
    chosen = list(range(len(NVEC))) if features is None else list(features)
    states = all_states(NVEC)
    expected = {v: i for i, v in enumerate(itertools.product(*[range(NVEC[f]) for f in chosen]))}
    flat = index.index(states)
    assert flat.dtype == np.int64 or flat.dtype == np.intp
    assert flat.tolist() == [expected[tuple(s[chosen])] for s in states]
    assert [index.index_one(s) for s in states.tolist()] == flat.tolist()
    assert index.size == len(expected) == int(np.prod([NVEC[f] for f in chosen]))
    np.testing.assert_array_equal(index.strides, tabular.mixed_radix(NVEC, chosen))
    np.testing.assert_array_equal(flat, states[:, chosen] @ index.strides)
    # back: values and embed invert index on the indexed features
    values = index.values(np.arange(index.size))
    assert values.shape == (index.size, len(chosen))
    assert [tuple(v) for v in values.tolist()] == list(expected)
    embedded = index.embed(flat)
    np.testing.assert_array_equal(embedded[:, chosen], states[:, chosen])
    others = [f for f in range(len(NVEC)) if f not in chosen]
    assert not embedded[:, others].any()


def test_an_index_keeps_leading_shapes_and_checks_ranges():
    index = tabular.StateIndex(NVEC)
    states = all_states(NVEC).reshape(4, 6, len(NVEC))
    flat = index.index(states)
    assert flat.shape == (4, 6)
    np.testing.assert_array_equal(index.values(flat), states)
    assert int(index.index(np.array([2, 0, 3, 1]))) == 2 * 8 + 3 * 2 + 1
    with pytest.raises(ValueError):
        index.index(np.array([[3, 0, 0, 0]]))
    with pytest.raises(ValueError):
        index.values(np.array([index.size]))


def test_child_index_and_lift_move_between_a_task_and_a_child_as_enumeration_does():
    task = tabular.StateIndex(NVEC, (0, 2, 3))
    child = tabular.StateIndex(NVEC, (2, 0))
    states = all_states(NVEC)
    np.testing.assert_array_equal(task.child_index(child, task.index(states)), child.index(states))
    rng = np.random.default_rng(0)
    flat = task.index(states)
    child_flat = rng.integers(0, child.size, size=flat.shape[0])
    moved = states.copy()
    moved[:, list(child.features)] = child.values(child_flat)
    np.testing.assert_array_equal(task.lift(child, flat, child_flat), task.index(moved))


def test_mixed_radix_strides_are_the_products_of_the_later_radixes():
    assert tabular.mixed_radix([5, 7, 2, 3]).tolist() == [42, 6, 3, 1]
    assert tabular.mixed_radix([5, 7, 2, 3], [3, 0]).tolist() == [5, 1]
    assert tabular.mixed_radix([5, 7], []).tolist() == []


# -- the solver: exact references ----------------------------------------------------------


def random_rows(seed: int, n: int, k: int, n_fixed: int, n_exits: int, gamma: Fraction):
    """A random model with rational entries: ``(reward[n*k], P[n*k][C], fixed[n_fixed])`` as
    Fractions, discount folded in; some mass is lost (the episode ends), some goes to exits."""
    rng = np.random.default_rng(seed)
    width = n + n_fixed + n_exits
    reward = [Fraction(int(rng.integers(-9, 10)), int(rng.integers(1, 5))) for _ in range(n * k)]
    P = []
    for _ in range(n * k):
        weights = rng.integers(0, 4, size=width + 1)  # the last: the episode ends
        weights[rng.integers(0, width)] += 1
        total = int(weights.sum())
        P.append([gamma * Fraction(int(w), total) for w in weights[:width]])
    fixed = [Fraction(int(rng.integers(-20, 21)), 3) for _ in range(n_fixed)]
    return reward, P, fixed


def exact_policy_values(reward, P, fixed, n, k, policy) -> list[Fraction]:
    """``V^pi`` by Gauss-Jordan elimination in fractions."""
    rows = [[(Fraction(1) if i == j else Fraction(0)) - P[i * k + policy[i]][j] for j in range(n)] for i in range(n)]
    b = [reward[i * k + policy[i]] + sum(P[i * k + policy[i]][n + f] * fixed[f] for f in range(len(fixed))) for i in range(n)]
    for c in range(n):
        pivot = next(r for r in range(c, n) if rows[r][c] != 0)
        rows[c], rows[pivot], b[c], b[pivot] = rows[pivot], rows[c], b[pivot], b[c]
        for r in range(n):
            if r != c and rows[r][c] != 0:
                f = rows[r][c] / rows[c][c]
                rows[r] = [x - f * y for x, y in zip(rows[r], rows[c])]
                b[r] -= f * b[c]
    return [b[i] / rows[i][i] for i in range(n)]


def exact_optimum(reward, P, fixed, n, k):
    """The optimal values and every optimal policy, by enumerating deterministic policies."""
    table = {pi: exact_policy_values(reward, P, fixed, n, k, pi) for pi in itertools.product(range(k), repeat=n)}
    best = [max(v[i] for v in table.values()) for i in range(n)]
    return best, [pi for pi, v in table.items() if v == best]


def as_mdp(reward, P, fixed, k, dense: bool) -> tabular.ChoiceMDP:
    matrix = np.array([[float(p) for p in row] for row in P])
    rewards, values = np.array([float(r) for r in reward]), np.array([float(f) for f in fixed])
    return tabular.choice_mdp(rewards, matrix if dense else sp.csr_matrix(matrix), k, values)


@pytest.mark.parametrize("dense", [True, False])
@pytest.mark.parametrize("seed", range(6))
def test_value_and_policy_iteration_find_the_exact_optimum(seed, dense):
    n, k = 4, 3
    reward, P, fixed = random_rows(seed, n, k, n_fixed=2, n_exits=2, gamma=Fraction(9, 10))
    best, optimal = exact_optimum(reward, P, fixed, n, k)
    mdp = as_mdp(reward, P, fixed, k, dense)
    values, sweeps = tabular.value_iteration(mdp, tol=1e-13, max_sweeps=10_000)
    np.testing.assert_allclose(values, [float(v) for v in best], rtol=0, atol=1e-11)
    assert 1 < sweeps < 10_000
    policy, evaluation, q, iterations = tabular.policy_iteration(mdp, np.zeros(n, dtype=np.int64))
    assert tuple(policy.tolist()) in optimal
    assert iterations >= 1
    np.testing.assert_allclose(evaluation.values, [float(v) for v in best], rtol=0, atol=1e-12)
    np.testing.assert_allclose(q, tabular.q_values(mdp, evaluation.values))
    assert tuple(tabular.greedy(q).tolist()) in optimal


@pytest.mark.parametrize("dense", [True, False])
def test_a_policy_is_evaluated_exactly_and_its_solver_takes_further_right_hand_sides(dense):
    n, k = 5, 2
    reward, P, fixed = random_rows(11, n, k, n_fixed=1, n_exits=3, gamma=Fraction(1))  # undiscounted: the ends keep it finite
    policy = [1, 0, 1, 1, 0]
    mdp = as_mdp(reward, P, fixed, k, dense)
    evaluation = tabular.evaluate_policy(mdp, np.array(policy))
    exact = exact_policy_values(reward, P, fixed, n, k, policy)
    np.testing.assert_allclose(evaluation.values, [float(v) for v in exact], atol=1e-12)
    rows = evaluation.rows if dense else evaluation.rows.toarray()
    np.testing.assert_allclose(rows, [[float(p) for p in P[i * k + policy[i]]] for i in range(n)])
    # the exit distribution (I - P^NN) E = P^NX: exits reached before the episode ends
    exits = evaluation.solve(rows[:, n + 1 :])
    np.testing.assert_allclose(exits, np.linalg.solve(np.eye(n) - rows[:, :n], rows[:, n + 1 :]), atol=1e-12)


def test_an_smdp_choice_discounts_by_its_duration_as_the_steps_spelled_out_do():
    """Choice j from state s takes tau steps (reward r at its first): one row with entry
    gamma^tau at s'. Spelled out, it is a chain of tau - 1 states with one zero-reward choice."""
    gamma = Fraction(4, 5)
    rng = np.random.default_rng(3)
    n, k = 3, 2
    rewards = [Fraction(int(rng.integers(-5, 6))) for _ in range(n * k)]
    target = rng.integers(0, n + 1, size=n * k)  # n: the episode ends
    tau = rng.integers(1, 5, size=n * k)
    smdp_P = [[Fraction(0)] * n for _ in range(n * k)]
    for row in range(n * k):
        if target[row] < n:
            smdp_P[row][target[row]] = gamma ** int(tau[row])
    # spelled out: chain states after the n real ones, each with k identical zero-reward rows
    m = n + int((tau - 1).sum())
    big_R = [Fraction(0)] * (m * k)
    big_P = [[Fraction(0)] * m for _ in range(m * k)]
    chain = n
    for row in range(n * k):
        big_R[row] = rewards[row]
        rows = [row]  # the rows that take the current step
        for _ in range(int(tau[row]) - 1):
            for r in rows:
                big_P[r][chain] = gamma
            rows = [chain * k + j for j in range(k)]
            chain += 1
        if target[row] < n:
            for r in rows:
                big_P[r][int(target[row])] = gamma
    best_big, _ = exact_optimum(big_R, big_P, [], m, k)
    best, _ = exact_optimum(rewards, smdp_P, [], n, k)
    assert best == best_big[:n]  # the reference: durations as gamma^tau equal the steps spelled out
    mdp = as_mdp(rewards, smdp_P, [], k, dense=False)
    values, _ = tabular.value_iteration(mdp, tol=1e-14, max_sweeps=100_000)
    np.testing.assert_allclose(values, [float(v) for v in best], atol=1e-11)


def test_unavailable_choices_are_never_greedy_and_a_stuck_state_is_minus_infinity():
    reward = np.array([-np.inf, 2.0, -np.inf, -np.inf])
    mdp = tabular.choice_mdp(reward, sp.csr_matrix((4, 2)), 2)
    values, _ = tabular.value_iteration(mdp, tol=0.0, max_sweeps=5)
    assert values.tolist() == [2.0, -np.inf]
    assert tabular.greedy(tabular.q_values(mdp, values)).tolist() == [1, 0]


def test_greedy_takes_the_first_choice_within_the_tie_margin():
    q = np.array([[1.0, 3.0, 3.0], [2.0, 2.0 - 1e-10, 1.0], [5.0, 5.0 + 4e-9, 0.0], [-4.0, -4.0 + 4e-9, -1.0]])
    assert tabular.greedy(q).tolist() == [1, 0, 1, 2]
    assert tabular.greedy(q, 1e-9).tolist() == [1, 0, 0, 2]  # margin 1e-9 * (1 + |best|)
    assert tabular.greedy(q, 1e-9, relative=False).tolist() == [1, 0, 1, 2]
    assert tabular.tied(q, 1e-9).tolist() == [[False, True, True], [True, True, False], [True, True, False], [False, False, True]]


def test_an_exact_fixed_point_allows_infinite_values_shortest_paths():
    """tol=0 stops on equality: fewest steps to a goal on a random digraph, as BFS finds them."""
    rng = np.random.default_rng(5)
    n, k, goal = 30, 3, 0
    nxt = rng.integers(0, n, size=(n, k))
    nxt[-3:] = rng.integers(n - 3, n, size=(3, k))  # a trap: no way to the goal from there
    ends = np.zeros((n, k), dtype=bool)
    ends[goal] = True
    reward = np.where(ends, 0.0, -1.0)
    mdp = tabular.choice_mdp(reward.reshape(-1), tabular.deterministic_matrix(nxt, ends), k)
    start = np.full(n, -np.inf)
    start[goal] = 0.0
    values, sweeps = tabular.value_iteration(mdp, start, tol=0.0, max_sweeps=n + 1)
    dist = np.full(n, np.inf)
    dist[goal] = 0
    for _ in range(n):  # Bellman-Ford on the reversed edges, as plain loops
        for s in range(n):
            for a in range(k):
                if s != goal:
                    dist[s] = min(dist[s], 1 + dist[nxt[s, a]])
    np.testing.assert_array_equal(-values, dist)
    assert np.isinf(dist).any() and sweeps <= n + 1


def test_no_tolerance_runs_the_horizon_finite_horizon_values():
    rng = np.random.default_rng(8)
    n, k, horizon = 4, 2, 7
    nxt = rng.integers(0, n, size=(n, k))
    ends = rng.random((n, k)) < 0.3
    reward = rng.integers(-3, 4, size=(n, k)).astype(np.float64)
    mdp = tabular.choice_mdp(reward.reshape(-1), tabular.deterministic_matrix(nxt, ends), k)
    values, sweeps = tabular.value_iteration(mdp, tol=None, max_sweeps=horizon)
    assert sweeps == horizon

    def best(s, t):  # the best return within t steps, by recursion
        if t == 0:
            return 0.0
        return max(reward[s, a] + (0.0 if ends[s, a] else best(nxt[s, a], t - 1)) for a in range(k))

    assert values.tolist() == [best(s, horizon) for s in range(n)]


def test_exit_columns_carry_no_value_and_fixed_columns_their_own():
    # one state, one choice: reward 1, half to itself, a quarter to a fixed state worth 8, a quarter to an exit
    matrix = np.array([[0.5, 0.25, 0.25]])
    mdp = tabular.choice_mdp(np.array([1.0]), matrix, 1, np.array([8.0]))
    assert mdp.valued.shape == (1, 2)
    values, _ = tabular.value_iteration(mdp, tol=1e-15, max_sweeps=1000)
    assert values[0] == pytest.approx((1.0 + 0.25 * 8.0) / 0.5)
    assert tabular.evaluate_policy(mdp, np.array([0])).values[0] == pytest.approx(6.0)
    twin = mdp.with_values(np.array([0.0]), np.array([4.0]))
    assert tabular.evaluate_policy(twin, np.array([0])).values[0] == pytest.approx(2.0)
    with pytest.raises(ValueError):
        tabular.choice_mdp(np.array([1.0, 2.0, 3.0]), matrix, 2)


def test_value_iteration_needs_a_way_to_stop():
    mdp = tabular.choice_mdp(np.array([1.0]), np.array([[0.5]]), 1)
    with pytest.raises(ValueError):
        tabular.value_iteration(mdp, tol=None, max_sweeps=None)
    assert tabular.value_iteration(mdp, tol=None, max_sweeps=3) == (pytest.approx(np.array([1.75])), 3)


# -- the dense solver ----------------------------------------------------------------------


@pytest.mark.parametrize("n", [1, 2, 5, 40])
def test_the_dense_solver_is_scipys_lu_bit_for_bit(n):
    """LAPACK called directly gives what scipy's lu_factor and lu_solve give, for one and for
    several right-hand sides (the values, the exit distributions)."""
    import scipy.linalg

    rng = np.random.default_rng(n)
    for _ in range(20):
        a = np.eye(n) - 0.9 * rng.dirichlet(np.ones(n + 1), size=n)[:, :n]
        factors = scipy.linalg.lu_factor(a, check_finite=False)
        solve = tabular._dense_solver(a)
        for rhs in (rng.normal(size=n), rng.normal(size=(n, 3))):
            assert np.array_equal(solve(rhs), scipy.linalg.lu_solve(factors, rhs, check_finite=False))


def test_a_singular_dense_system_warns_as_scipy_does():
    import scipy.linalg

    with pytest.warns(scipy.linalg.LinAlgWarning, match="Singular matrix"):
        solve = tabular._dense_solver(np.zeros((2, 2)))
    with np.errstate(all="ignore"):
        assert not np.isfinite(solve(np.ones(2))).all()


def _one_state_case(seed: int) -> bool:
    """One random case of the test below; True if policy iteration improved the first choice."""
    rng = np.random.default_rng(seed)
    k = int(rng.integers(1, 6))
    gamma = 0.95
    stay = (gamma * rng.uniform(0, 1, k) * (rng.random(k) < 0.6)).tolist()
    fixed = rng.normal(size=3)
    to_fixed = gamma * rng.dirichlet(np.ones(3), size=k) * (1 - np.array(stay)[:, None] / gamma)
    reward = rng.normal(size=k)
    if k > 1 and seed % 3 == 0:  # an exact tie between two choices
        reward[1], stay[1], to_fixed[1] = reward[0], stay[0], to_fixed[0]
    if k > 2 and seed % 4 == 1:  # a choice not available
        reward[2] = -np.inf
    M = np.concatenate([np.array(stay)[:, None], to_fixed], axis=1)
    mdp = tabular.choice_mdp(reward, M, k, fixed)
    tol, improve, tie = 1e-6, 1e-11, 1e-9
    sweeps_cap = 100 if seed % 2 else 1  # one sweep from far off: policy iteration has to improve the choice
    start = float(rng.normal(scale=1 if seed % 2 else 50))
    V, sweeps = tabular.value_iteration(mdp, np.array([start]), tol, sweeps_cap)
    policy, evaluation, Q, iterations = tabular.policy_iteration(mdp, tabular.q_values(mdp, V).argmax(axis=1), improve)
    final = tabular.greedy(Q, tie)
    if not np.array_equal(final, policy):
        policy, evaluation = final, tabular.evaluate_policy(mdp, final)
    c = [float(r + to_fixed[j] @ fixed) for j, r in enumerate(reward)]
    choice, value, my_sweeps, my_iterations = tabular.solve_one_state(c, stay, start, tol, sweeps_cap, improve, tie)
    assert (choice, my_sweeps, my_iterations) == (int(policy[0]), sweeps, iterations)
    assert value == pytest.approx(float(evaluation.values[0]), rel=1e-12, abs=1e-12)
    return iterations > 1


def test_one_state_solver_agrees_with_the_array_solvers():
    """``solve_one_state`` (R-MAXQ's envelopes of one state) gives what value iteration, policy
    iteration and the first tied choice give on the one-state ``ChoiceMDP``: the same choice,
    sweeps and evaluations, the value to rounding; ties, unavailable choices and improvements
    included (40 random cases)."""
    improved = [_one_state_case(seed) for seed in range(40)]
    assert sum(improved) >= 3  # policy iteration's improvement step is reached
