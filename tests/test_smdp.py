"""Algorithm 2 as pure steps (``construct_smdp``, ``solve_smdp``) on hand-made SMDPs whose
values are known in closed form, and the outcome cache's rules checked one by one."""

from __future__ import annotations

import numpy as np
import pytest

from sb3_csrl.simulation import TaskOutcome
from sb3_csrl.smdp import ALL, FAILED, Budget, OutcomeCache, Row, SolveSettings, construct_smdp, solve_smdp

GAMMA = 0.9
V_MAX = 100.0
SETTINGS = SolveSettings(V_MAX, 1e-12, False, 1e-9, 1e-9, 1e-12 * (1 - GAMMA), 1.0)


def line(goal: int = 4, failing: int | None = None, cached: tuple[int, ...] = ()):
    """One child on a line of cells: a step right costs 1 and takes one step (weight gamma);
    the parent's goal is cell ``goal``; the child's simulation fails at cell ``failing``."""
    calls = []

    def outcome_fn(s, i, simulate):
        new = s[0] not in cached
        if new and not simulate:
            return None
        calls.append(s[0])
        if s[0] == failing:
            return Row(False, V_MAX, [], np.zeros(0), new)
        return Row(True, -1.0, [(s[0] + 1,)], np.array([GAMMA]), new)

    def applicable_fn(states):
        return [(np.array([True]), s[0] == goal) for s in states]

    return outcome_fn, applicable_fn, calls


def start_values(smdp, frontier_value: float = 0.0):
    values = np.zeros(len(smdp.index))
    values[smdp.frontier] = frontier_value
    return values, np.zeros(len(smdp.index))


def test_construct_smdp_expands_every_reachable_state_and_solve_smdp_gives_the_discounted_costs():
    outcome_fn, applicable_fn, calls = line()
    smdp = construct_smdp((0,), outcome_fn, applicable_fn, Budget(10, 100))
    assert list(smdp.index) == [(0,), (1,), (2,), (3,), (4,)] and smdp.frontier == []
    assert smdp.row_state == [0, 1, 2, 3] and calls == [0, 1, 2, 3]  # the goal (4) is not expanded
    assert smdp.ends().tolist() == [False, False, False, False, True]
    solved = solve_smdp(smdp, start_values(smdp), SETTINGS)
    expected = [-sum(GAMMA**t for t in range(4 - x)) for x in range(5)]
    np.testing.assert_allclose(solved.values, expected, atol=1e-9)
    assert solved.greedy_at(0) == 0 and solved.greedy_at(4) is None


def test_the_budget_leaves_a_frontier_valued_by_its_start_value():
    outcome_fn, applicable_fn, calls = line()
    smdp = construct_smdp((0,), outcome_fn, applicable_fn, Budget(2, 100))  # two new simulations
    assert calls == [0, 1] and smdp.frontier == [2] and list(smdp.index) == [(0,), (1,), (2,)]
    solved = solve_smdp(smdp, start_values(smdp, 5.0), SETTINGS)
    np.testing.assert_allclose(solved.values, [-1 + GAMMA * (-1 + GAMMA * 5.0), -1 + GAMMA * 5.0, 5.0])
    # cached outcomes cost nothing new: the budget does not stop at them
    outcome_fn, applicable_fn, calls = line(cached=(1, 2))
    smdp = construct_smdp((0,), outcome_fn, applicable_fn, Budget(1, 100))
    assert smdp.frontier == [3] and calls[-1] == 2
    # and at most ``visits`` states are indexed
    outcome_fn, applicable_fn, _ = line()
    assert construct_smdp((0,), outcome_fn, applicable_fn, Budget(10, 1)).frontier == [1]


def test_a_failed_simulation_is_worth_v_max_and_ends_nothing():
    outcome_fn, applicable_fn, _ = line(failing=2)
    smdp = construct_smdp((0,), outcome_fn, applicable_fn, Budget(10, 100))
    assert list(smdp.index) == [(0,), (1,), (2,)] and smdp.row_failed == [False, False, True]
    solved = solve_smdp(smdp, start_values(smdp), SETTINGS)
    np.testing.assert_allclose(solved.values, [-1 + GAMMA * (-1 + GAMMA * V_MAX), -1 + GAMMA * V_MAX, V_MAX])


def test_solve_smdp_does_not_change_its_start_values():
    outcome_fn, applicable_fn, _ = line()
    smdp = construct_smdp((0,), outcome_fn, applicable_fn, Budget(10, 100))
    v0 = start_values(smdp)
    copy = (v0[0].copy(), v0[1].copy())
    solve_smdp(smdp, v0, SETTINGS)
    np.testing.assert_array_equal(v0[0], copy[0])
    np.testing.assert_array_equal(v0[1], copy[1])


OK = TaskOutcome(True, np.zeros((1, 1), dtype=np.int64), np.ones(1, dtype=np.int64), np.zeros(1), np.zeros(1, dtype=bool))
FAIL = TaskOutcome(False)


def filled(epoch, period=0) -> OutcomeCache:
    cache = OutcomeCache(100).check(epoch, period)
    cache.put(((0,), 0), OK)
    cache.put(((1,), 0), FAIL)
    cache.values.put(np.array([0]), np.array([1.0]), np.array([0.5]))  # state id 0
    return cache


def test_a_pair_becoming_known_drops_only_the_failed_outcomes():
    cache = filled((0, 0, 0, 4))
    assert cache.pending((1, 0, 0, 4), 0) == FAILED
    drops = cache.drops
    cache.check((1, 0, 0, 4), 0)
    assert cache.outcome(((0,), 0)) is OK and cache.outcome(((1,), 0)) is None and len(cache) == 1
    assert dict(cache.values) == {0: (1.0, 0.5)} and cache.drops == drops + 1
    assert cache.pending((1, 0, 0, 4), 0) is None


@pytest.mark.parametrize("epoch, period", [((0, 0, 0, 5), 0), ((0, 0, 1, 4), 0), ((0, 1, 0, 4), 1)])
def test_raised_thresholds_switched_parents_and_periodic_reweights_drop_everything(epoch, period):
    cache = filled((0, 0, 0, 4))
    assert cache.pending(epoch, period) == ALL
    cache.check(epoch, period)
    assert len(cache) == 0 and dict(cache.values) == {}


def test_reweights_wait_for_the_next_period():
    cache = filled((0, 0, 0, 4))
    assert cache.pending((0, 1, 0, 4), 0) is None  # re-weighted, same period: kept
    assert cache.pending((0, 0, 0, 4), 1) is None  # new period, nothing re-weighted: kept
    assert cache.pending((0, 1, 0, 4), 1) == ALL


def test_a_query_overlay_reads_the_valid_entries_and_writes_only_its_own():
    cache = filled((0, 0, 0, 4))
    overlay = cache.overlay((1, 0, 0, 4), 0)  # a pair became known: the learner's failed outcome is stale
    assert overlay.get(((0,), 0)) is OK and overlay.get(((1,), 0)) is None
    overlay.put(((2,), 0), OK)
    assert overlay.get(((2,), 0)) is OK and cache.outcome(((2,), 0)) is None
    assert len(cache) == 2 and cache.outcome(((1,), 0)) is FAIL  # the learner's cache as it was
    assert cache.overlay((1, 0, 0, 4), 0) is overlay  # kept while nothing moved on
    assert cache.overlay((1, 0, 0, 5), 0).get(((0,), 0)) is None  # a raised threshold: nothing of the learner's


def test_the_cache_is_cleared_whole_beyond_its_bound():
    cache = OutcomeCache(3).check((0, 0, 0, 0), 0)
    for x in range(4):
        cache.put(((x,), 0), OK)
    assert len(cache) == 4
    cache.put(((9,), 0), OK)
    assert len(cache) == 1 and cache.outcome(((9,), 0)) is OK
