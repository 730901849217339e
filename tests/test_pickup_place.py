"""Tests of the pickup-and-place environment (csrl_envs.pickup_place) and the exact-model utilities."""

from __future__ import annotations


import gymnasium as gym
import numpy as np
import pytest

import csrl_envs
from csrl_envs import ExactModel, PickupPlaceEnv, pickup_place_dbn
from csrl_envs.pickup_place import ACTION_NAMES, FEATURES, MAP

NORTH, SOUTH, EAST, WEST, PICKUP, PUTDOWN = range(6)
NVEC = (100, 8, 2, 8)

# The specification, written out independently of the module's constants.
SPEC_EAST_WALLS = (
    [(0, y) for y in range(0, 4)]
    + [(2, y) for y in range(6, 10)]
    + [(3, y) for y in range(0, 4)]
    + [(5, y) for y in range(4, 8)]
    + [(7, y) for y in range(0, 4)]
    + [(7, y) for y in range(6, 10)]
)
SPEC_LANDMARKS = [("Y", (0, 1)), ("R", (0, 9)), ("G", (5, 9)), ("B", (4, 0)),
                  ("W", (3, 6)), ("M", (6, 5)), ("C", (8, 9)), ("P", (9, 0))]  # fmt: skip
Y, R, G, B, W, M, C, P = range(8)


def cell(x: int, y: int) -> int:
    return y * 10 + x


def lm_cell(landmark: int) -> int:
    return cell(*SPEC_LANDMARKS[landmark][1])


def at(env: PickupPlaceEnv, robot: int, obj: int, held: int, dest: int) -> PickupPlaceEnv:
    env.reset(seed=0, options={"state": [robot, obj, held, dest]})
    return env


@pytest.fixture
def env():
    e = PickupPlaceEnv()
    e.reset(seed=0)
    yield e
    e.close()


@pytest.fixture(scope="module")
def model() -> ExactModel:
    return PickupPlaceEnv().exact_model()


@pytest.fixture(scope="module")
def values(model) -> np.ndarray:
    return model.optimal_values()


# -- API ---------------------------------------------------------------------------------


def test_spaces_and_constants():
    env = PickupPlaceEnv()
    assert env.observation_space == gym.spaces.MultiDiscrete([100, 8, 2, 8])
    assert env.observation_space.dtype == np.int64
    assert env.action_space == gym.spaces.Discrete(6)
    assert list(FEATURES.items()) == [("robot", 100), ("object", 8), ("held", 2), ("destination", 8)]
    assert ACTION_NAMES == ["north", "south", "east", "west", "pickup", "putdown"]
    obs, info = env.reset(seed=1)
    assert obs.dtype == np.int64 and obs.shape == (4,) and isinstance(info, dict)


def test_docstring_map_matches_dynamics():
    for row in MAP:
        assert row in PickupPlaceEnv.__doc__
    for section in ["## Description", "## Map", "## Action Space", "## Observation Space", "## Rewards",
                    "## Starting State", "## Episode End", "## Arguments", "## Version History"]:  # fmt: skip
        assert section in PickupPlaceEnv.__doc__


# -- dynamics ----------------------------------------------------------------------------


def move(env: PickupPlaceEnv, x: int, y: int, action: int) -> tuple[int, int]:
    at(env, cell(x, y), Y, 0, R)
    obs, reward, terminated, truncated, _ = env.step(action)
    assert reward == -1 and not terminated and not truncated
    assert obs[1:].tolist() == [Y, 0, R]
    return int(obs[0]) % 10, int(obs[0]) // 10


@pytest.mark.parametrize("wall", SPEC_EAST_WALLS)
def test_walls_block_both_directions(env, wall):
    x, y = wall
    assert move(env, x, y, EAST) == (x, y)
    assert move(env, x + 1, y, WEST) == (x + 1, y)


def test_border_blocks_and_free_moves(env):
    walls = set(SPEC_EAST_WALLS)
    blocked = 0
    for x in range(10):
        for y in range(10):
            for action, (dx, dy) in [(NORTH, (0, 1)), (SOUTH, (0, -1)), (EAST, (1, 0)), (WEST, (-1, 0))]:
                nx, ny = x + dx, y + dy
                wall = (action == EAST and (x, y) in walls) or (action == WEST and (nx, ny) in walls)
                expected = (x, y) if wall or not (0 <= nx < 10 and 0 <= ny < 10) else (nx, ny)
                assert move(env, x, y, action) == expected, (x, y, ACTION_NAMES[action])
                blocked += expected == (x, y)
    assert blocked == 4 * 10 + 2 * len(SPEC_EAST_WALLS)


def test_landmark_cells(env):
    for index, (letter, (x, y)) in enumerate(SPEC_LANDMARKS):
        # pickup works exactly at the landmark's cell
        for c in range(100):
            at(env, c, index, 0, (index + 1) % 8)
            _, reward, _, _, _ = env.step(PICKUP)
            assert (reward == -1) == (c == cell(x, y)), (letter, c)


def test_rewards_and_success(env):
    at(env, lm_cell(G), G, 0, B)
    obs, reward, terminated, truncated, _ = env.step(PICKUP)
    assert (reward, terminated, truncated) == (-1, False, False)
    assert obs.tolist() == [lm_cell(G), G, 1, B]

    at(env, lm_cell(B), G, 1, B)
    obs, reward, terminated, truncated, _ = env.step(PUTDOWN)
    assert (reward, terminated, truncated) == (20, True, False)
    assert obs.tolist() == [lm_cell(B), G, 0, B]  # the object feature is unchanged by putdown

    for action in (NORTH, SOUTH, EAST, WEST):
        _, reward, terminated, _, _ = at(env, cell(5, 5), M, 1, C).step(action)
        assert (reward, terminated) == (-1, False)


@pytest.mark.parametrize(
    "state, action",
    [
        ((cell(1, 1), Y, 0, R), PICKUP),  # not at the object
        ((lm_cell(Y), Y, 1, R), PICKUP),  # already holding
        ((lm_cell(R), Y, 0, R), PICKUP),  # at the destination, object elsewhere
        ((lm_cell(R), Y, 0, R), PUTDOWN),  # not holding
        ((lm_cell(Y), Y, 1, R), PUTDOWN),  # holding, not at the destination
        ((lm_cell(W), Y, 1, R), PUTDOWN),  # holding, at another landmark
    ],
)
def test_failed_pickup_putdown(env, state, action):
    at(env, *state)
    obs, reward, terminated, truncated, _ = env.step(action)
    assert (reward, terminated, truncated) == (-10, False, False)
    assert obs.tolist() == list(state)
    assert env.get_state().tolist() == list(state)


def test_object_feature_never_changes(model):
    obj = np.unravel_index(np.arange(model.n_states), NVEC)[1]
    next_obj = np.unravel_index(model.next_state, NVEC)[1]
    assert (next_obj == obj[:, None]).all()


def test_set_state_validates(env):
    with pytest.raises(ValueError):
        env.set_state([100, 0, 0, 1])
    with pytest.raises(ValueError):
        env.set_state([0, 0, 0])


# -- start distribution ------------------------------------------------------------------


def test_start_distribution():
    env = PickupPlaceEnv()
    env.reset(seed=123)
    starts = np.array([env.reset()[0] for _ in range(8000)])
    robot, obj, held, dest = starts.T
    assert (held == 0).all()
    assert (obj != dest).all()
    assert set(np.unique(obj)) == set(range(8))
    pairs = {(int(o), int(d)) for o, d in zip(obj, dest)}
    assert len(pairs) == 56  # every ordered pair of distinct landmarks
    assert len(np.unique(robot)) == 100
    # roughly uniform (expected 1000 per object, 80 per cell)
    assert np.bincount(obj, minlength=8).min() > 850
    assert np.bincount(robot, minlength=100).min() > 40


def test_seeded_reset_reproducible():
    a, b = PickupPlaceEnv(), PickupPlaceEnv()
    first = [a.reset(seed=7)[0].tolist()] + [a.reset()[0].tolist() for _ in range(20)]
    second = [b.reset(seed=7)[0].tolist()] + [b.reset()[0].tolist() for _ in range(20)]
    assert first == second
    assert len({tuple(s) for s in first}) > 1
    assert a.reset(seed=8)[0].tolist() != first[0] or a.reset(seed=9)[0].tolist() != first[0]


# -- exact model -------------------------------------------------------------------------


def test_exact_model_shapes(model):
    assert model.nvec == NVEC
    assert model.next_state.shape == (12800, 6) and model.next_state.dtype == np.int64
    assert model.reward.shape == (12800, 6) and model.reward.dtype == np.float64
    assert model.terminated.shape == (12800, 6) and model.terminated.dtype == bool
    assert model.initial_states.shape == (5600,)
    feats = model.features(model.initial_states)
    assert (feats[:, 2] == 0).all() and (feats[:, 1] != feats[:, 3]).all()
    assert len(np.unique(model.initial_states)) == 5600
    assert (model.flat(feats) == model.initial_states).all()


def test_exact_model_agrees_with_step(env, model):
    rng = np.random.default_rng(0)
    for s, a in zip(rng.integers(model.n_states, size=500), rng.integers(6, size=500)):
        state = np.unravel_index(s, NVEC)
        env.set_state(state)
        obs, reward, terminated, _, _ = env.step(int(a))
        assert np.ravel_multi_index(tuple(obs), NVEC) == model.next_state[s, a]
        assert reward == model.reward[s, a]
        assert terminated == model.terminated[s, a]


def test_dbn_matches_exact_model(model):
    """Each feature's next value is a function of its declared DBN parents only."""
    dbn = pickup_place_dbn()
    names = list(FEATURES)
    assert set(dbn) == set(ACTION_NAMES)
    cur = np.stack(np.unravel_index(np.arange(model.n_states), NVEC), axis=1)
    for a, action in enumerate(ACTION_NAMES):
        assert set(dbn[action]) == set(names)
        nxt = np.stack(np.unravel_index(model.next_state[:, a], NVEC), axis=1)
        for f, parents in dbn[action].items():
            ix = [names.index(p) for p in parents]
            key = np.ravel_multi_index(tuple(cur[:, ix].T), tuple(NVEC[i] for i in ix))
            value = nxt[:, names.index(f)]
            table = np.full(int(key.max()) + 1, -1)
            table[key] = value
            assert (table[key] == value).all(), (action, f, parents)
    assert dbn["pickup"]["held"] == ["robot", "object", "held"]
    assert dbn["putdown"]["held"] == ["robot", "destination", "held"]
    assert dbn["north"]["robot"] == ["robot"]


def flat(robot: int, obj: int, held: int, dest: int) -> int:
    return int(np.ravel_multi_index((robot, obj, held, dest), NVEC))


def test_optimal_values_hand_computed(values):
    # holding the object one step south of the destination: north (-1), putdown (+20)
    assert values[flat(cell(0, 8), Y, 1, R)] == 19
    # at the destination, holding: putdown
    assert values[flat(lm_cell(R), Y, 1, R)] == 20
    # on the object at Y (0,1), destination R (0,9): pickup (-1), 8 moves north (no wall), putdown
    assert values[flat(lm_cell(Y), Y, 0, R)] == 20 - 1 - 8
    # robot at (2,5), object at W (3,6), destination M (6,5): 2 moves, pickup, then W->M is blocked
    # by the wall east of x=5 (y=4..7): (3,6)->(3,8) 2, ->(6,8) 3, ->(6,5) 3, so 8 moves.
    assert values[flat(cell(2, 5), W, 0, M)] == 20 - 2 - 1 - 8
    # Y (0,1) -> B (4,0): walls east of x=0 and x=3 for y=0..3 force a detour via y=4:
    # (0,1)->(0,4) 3, ->(4,4) 4, ->(4,0) 4 = 11 moves (the Manhattan distance is 5).
    assert values[flat(lm_cell(Y), Y, 0, B)] == 20 - 1 - 11


def test_optimal_values_horizon(model):
    v = model.optimal_values(horizon=2)
    assert v[flat(cell(0, 8), Y, 1, R)] == 19
    assert v[flat(cell(0, 7), Y, 1, R)] == -2  # cannot reach R in 2 steps: the best is two moves
    assert (model.optimal_values(horizon=0) == 0).all()


def test_evaluate_greedy_equals_optimal(model, values):
    q = model.reward + np.where(model.terminated, 0.0, values[model.next_state])
    greedy = q.argmax(axis=1)
    returns = model.evaluate(greedy)
    assert returns.shape == (5600,)
    np.testing.assert_array_equal(returns, values[model.initial_states])
    assert model.optimal_mean_return() == pytest.approx(values[model.initial_states].mean())
    # the same policy as a callable on feature arrays
    as_callable = model.evaluate(lambda feats: greedy[np.ravel_multi_index(tuple(feats.T), NVEC)])
    np.testing.assert_array_equal(as_callable, returns)


def test_evaluate_horizon_cap(model):
    always_north = np.zeros(model.n_states, dtype=np.int64)
    np.testing.assert_array_equal(model.evaluate(always_north, horizon=50), -50.0)


# -- rendering ---------------------------------------------------------------------------


def test_ansi_render():
    env = PickupPlaceEnv(render_mode="ansi")
    env.reset(seed=3)
    text = env.render()
    assert isinstance(text, str)
    for letter, _ in SPEC_LANDMARKS:
        assert letter in text
    env.step(NORTH)
    assert "north" in env.render()
    at(env, lm_cell(G), G, 1, B)
    assert "held" in env.render()


# -- registration and hierarchy ----------------------------------------------------------


def test_make_carries_hierarchy():
    pytest.importorskip("sb3_csrl.wrappers", reason="sb3_csrl.wrappers (HierarchyWrapper) not written yet")
    from sb3_csrl.hierarchy import Hierarchy

    env = gym.make("CSRL/PickupPlace-v0")
    hierarchy = env.metadata["csrl_hierarchy"]
    assert isinstance(hierarchy, Hierarchy)
    assert list(hierarchy.features) == list(FEATURES)
    assert list(hierarchy.actions) == ACTION_NAMES
    assert isinstance(env.unwrapped, PickupPlaceEnv)
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    # the 1000-step cap: walking north forever truncates at step 1000
    for t in range(1000):
        _, _, terminated, truncated, _ = env.step(NORTH)
        assert not terminated
        assert truncated == (t == 999)
    env.close()


def test_hierarchy_structure():
    pytest.importorskip("sb3_csrl.hierarchy", reason="sb3_csrl.hierarchy not written yet")
    from sb3_csrl.hierarchy import Fragment, Task

    h = csrl_envs.pickup_place_hierarchy()
    assert h.root == ["get", "put"]
    assert h.r_max == 20.0
    get, put, nav = h.node("get"), h.node("put"), h.node("navigate")
    assert isinstance(get, Task) and isinstance(put, Task) and isinstance(nav, Fragment)
    assert set(get.features) == {"robot", "object", "held"} and list(get.children) == ["navigate"]
    assert set(put.features) == {"robot", "held", "destination"} and list(put.children) == ["navigate"]
    assert set(nav.actions) == {"north", "south", "east", "west"}
    # Theorem 1's parents hold the true DBN's: tests/test_envs.py, for every bundled env
