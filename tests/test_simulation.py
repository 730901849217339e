"""SimulateTask (Algorithm 3) and ConstructSMDP (Algorithm 2) on known models."""

import numpy as np
import pytest

from csrl_envs.pickup_place import LANDMARK_CELLS, NEXT_CELL, pickup_place_exact_model, pickup_place_hierarchy
from sb3_csrl import Hierarchy, Task
from sb3_csrl.execution import CSRLCore

GAMMA = 0.95


def feed_exact_pickup_place(core: CSRLCore) -> None:
    """Every (state, action) of the exact PickupPlace model once: the learned model is exact."""
    exact = pickup_place_exact_model()
    feats = exact.features(np.arange(exact.n_states))
    for a in range(exact.n_actions):
        nxt = exact.features(exact.next_state[:, a])
        for s in range(exact.n_states):
            core.model.observe(feats[s].tolist(), a, exact.reward[s, a], nxt[s].tolist(), bool(exact.terminated[s, a]))


@pytest.fixture(scope="module")
def exact_core():
    core = CSRLCore(pickup_place_hierarchy(), m=1, gamma=GAMMA, r_max=20.0, seed=0)
    feed_exact_pickup_place(core)
    core.flush()
    return core


def shortest_moves(start: int, goal: int) -> int:
    dist = {start: 0}
    frontier = [start]
    while goal not in dist:
        frontier = [n for c in frontier for n in NEXT_CELL[c, :4].tolist() if n not in dist and not dist.setdefault(n, dist[c] + 1) is None]
    return dist[goal]


def test_simulate_task_on_the_exact_model(exact_core):
    core = exact_core
    selection = core.selections["root"]
    state = (23, 5, 0, 2)  # robot in cell 23, object at landmark 5 (M), destination 2 (G)
    get = selection.outcome(state, selection.names.index("get"))
    assert get.success and len(get.returns) == 1  # deterministic: one rollout is exact
    moves = shortest_moves(23, int(LANDMARK_CELLS[5]))
    np.testing.assert_array_equal(get.states[0], [LANDMARK_CELLS[5], 5, 1, 2])
    assert get.durations[0] == moves + 1 and not get.ended[0]
    np.testing.assert_allclose(get.returns[0], -sum(GAMMA**t for t in range(moves + 1)))
    put = selection.outcome(tuple(get.states[0].tolist()), selection.names.index("put"))
    moves2 = shortest_moves(int(LANDMARK_CELLS[5]), int(LANDMARK_CELLS[2]))
    assert put.success and put.ended[0] and put.durations[0] == moves2 + 1
    np.testing.assert_allclose(put.returns[0], -sum(GAMMA**t for t in range(moves2)) + 20 * GAMMA**moves2)


def test_a_fictitious_state_fails_the_simulation_and_is_chosen():
    core = CSRLCore(pickup_place_hierarchy(), m=1, gamma=GAMMA, r_max=20.0, seed=0)
    selection = core.selections["root"]
    outcome = selection.outcome((23, 5, 0, 2), 0)
    assert not outcome.success  # nothing is known: the first step reaches a fictitious state
    values = selection.solved((23, 5, 0, 2)).values
    assert values[0] == pytest.approx(core.v_max)  # R = Rmax with P(s|s) = 1: worth v_max


def two_task_hierarchy():
    """A line of 6 cells; task `left` ends at cell 0 (reward 5 there), task `right` at cell 5
    (reward 1): from cell 2 the SMDP must prefer `left` despite the longer walk for `right`."""
    return Hierarchy(
        features={"x": 6, "done": 2},
        actions=["west", "east", "finish"],
        nodes=[
            Task("left", ["x", "done"], ["west", "finish"], input={"done": 0}, goal={"done": 1}),
            Task("right", ["x", "done"], ["east", "finish"], input={"done": 0}, goal={"done": 1}),
        ],
        root=["left", "right"],
        r_max=5.0,
        goal={"done": 1},
    )


def line_step(x, done, a):
    if done:
        return x, done, 0.0
    if a == 0:
        return max(0, x - 1), 0, -1.0
    if a == 1:
        return min(5, x + 1), 0, -1.0
    if x == 0:
        return x, 1, 5.0
    if x == 5:
        return x, 1, 1.0
    return x, 0, -2.0


def test_the_smdp_picks_the_task_with_the_better_simulated_value():
    core = CSRLCore(two_task_hierarchy(), m=1, gamma=0.9, r_max=5.0, seed=0)
    for x in range(6):
        for a in range(3):
            x2, d2, r = line_step(x, 0, a)
            core.model.observe([x, 0], a, r, [x2, d2], d2 == 1)
    core.flush()
    selection = core.selections["root"]
    left = selection.outcome((3, 0), 0)
    right = selection.outcome((3, 0), 1)
    assert left.success and right.success
    # left: 3 moves then +5; right: 2 moves then +1
    np.testing.assert_allclose(left.returns[0], -1 - 0.9 - 0.81 + 5 * 0.9**3)
    np.testing.assert_allclose(right.returns[0], -1 - 0.9 + 1 * 0.9**2)
    assert core.act([3, 0]) == 0 and core.current == "left"
    # from cell 4: left is -1 -.9 -.81 -.729 + 5 * .9**4 = -0.158, right is -1 + .9 = -0.1
    core.reset_tasks()
    assert selection.choose((4, 0)) == "right"


def test_stochastic_outcomes_give_the_empirical_distribution():
    """A slippery east move (0.5 moves, 0.5 stays): durations follow the learned distribution."""
    h = Hierarchy(
        features={"x": 3, "done": 2},
        actions=["east", "finish"],
        nodes=[Task("go", ["x", "done"], ["east", "finish"], input={"done": 0}, goal={"done": 1})],
        root=["go"],
        r_max=1.0,
        goal={"done": 1},
    )
    core = CSRLCore(h, m=1, gamma=0.9, r_max=1.0, num_sim=4000, seed=1)
    for x in range(3):
        core.model.observe([x, 0], 0, -1.0, [min(2, x + 1), 0], False)
        core.model.observe([x, 0], 0, -1.0, [x, 0], False)
        core.model.observe([x, 0], 1, 1.0 if x == 2 else -1.0, [x, int(x == 2)], x == 2)
    core.flush()
    outcome = core.selections["root"].outcome((0, 0), 0)
    assert outcome.success and len(outcome.returns) == 4000
    # two successful moves (geometric, p = 0.5 each) and the finish: mean 2 * 2 + 1 = 5 steps
    assert abs(outcome.durations.mean() - 5.0) < 0.15
    assert set(map(tuple, outcome.states.tolist())) == {(2, 1)}


def test_simulation_cache_is_bounded_and_invalidated():
    core = CSRLCore(pickup_place_hierarchy(), m=1, gamma=GAMMA, r_max=20.0, seed=0, max_cache=50)
    feed_exact_pickup_place(core)
    selection = core.selections["root"]
    rng = np.random.default_rng(0)
    for _ in range(400):
        state = (int(rng.integers(100)), int(rng.integers(8)), 0, int(rng.integers(8)))
        selection.outcome(state, 0)
        assert len(selection.cache) <= 51
    version, cached = core.model.structure_version, len(selection.cache)
    north = int(NEXT_CELL[0, 0])
    core.model.observe([0, 0, 0, 0], 0, -1.0, [north, 0, 0, 0], False)  # the same outcome again: no change
    assert core.model.structure_version == version
    selection.outcome((0, 0, 0, 0), 0)
    assert len(selection.cache) == cached + 1  # the cache survived
    core.model.observe([0, 0, 0, 0], 0, -1.0, [0, 0, 0, 0], False)  # a new outcome only re-weights
    assert core.model.structure_version == version
    core.steps += core.smdp_refresh  # ... which the periodic refresh catches
    selection.outcome((0, 0, 0, 0), 0)
    assert len(selection.cache) == 1  # stale simulations were dropped
    fresh = CSRLCore(pickup_place_hierarchy(), m=1, gamma=GAMMA, r_max=20.0, seed=0)
    before = fresh.model.structure_version
    fresh.model.observe([0, 0, 0, 0], 0, -1.0, [north, 0, 0, 0], False)  # pairs became known
    assert fresh.model.structure_version > before
