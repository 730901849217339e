"""Tests of the n-object pickup-and-place environment (csrl_envs.pickup_place_n) and its factored exact model."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from csrl_envs import ExactModel, PickupPlaceEnv, PickupPlaceNEnv, pickup_place_n_dbn, pickup_place_n_hierarchy
from csrl_envs.pickup_place import LANDMARK_CELLS, MAP
from csrl_envs.pickup_place_n import (
    DIST,
    optimal_mean_return,
    optimal_return,
    optimal_discounted_return,
    optimal_return_by_orders,
    transition,
    sample_start_states,
)

NORTH, SOUTH, EAST, WEST = range(4)
SPEC_LANDMARKS = [("Y", (0, 1)), ("R", (0, 9)), ("G", (5, 9)), ("B", (4, 0)),
                  ("W", (3, 6)), ("M", (6, 5)), ("C", (8, 9)), ("P", (9, 0))]  # fmt: skip
Y, R, G, B, W, M, C, P = range(8)
WAITING, HELD, DELIVERED = range(3)


def cell(x: int, y: int) -> int:
    return y * 10 + x


def lm_cell(landmark: int) -> int:
    return cell(*SPEC_LANDMARKS[landmark][1])


def pickup(n: int, j: int) -> int:
    return 4 + (j - 1)


def putdown(n: int, j: int) -> int:
    return 4 + n + (j - 1)


def state(robot: int, *objects: tuple[int, int, int]) -> list[int]:
    """``[robot, object_1, status_1, destination_1, ...]`` from (object, status, destination) triples."""
    return [robot] + [v for triple in objects for v in triple]


def at(env: PickupPlaceNEnv, *args) -> PickupPlaceNEnv:
    env.reset(seed=0, options={"state": state(*args)})
    return env


def walk_to(env: PickupPlaceNEnv, target: int) -> tuple[int, float]:
    """Walk the robot to ``target`` along a shortest path (each move lowers DIST by one); (moves, reward)."""
    moves, total = 0, 0.0
    while env.get_state()[0] != target:
        here = int(env.get_state()[0])
        saved = env.get_state()
        for a in (NORTH, SOUTH, EAST, WEST):
            env.set_state(saved)
            obs, reward, terminated, _, _ = env.step(a)
            if DIST[obs[0], target] == DIST[here, target] - 1:
                break
        else:  # pragma: no cover
            raise AssertionError("no move gets closer")
        assert reward == -1 and not terminated
        moves, total = moves + 1, total + reward
    return moves, total


def random_states(n: int, size: int, rng: np.random.Generator) -> np.ndarray:
    """Arbitrary states (any statuses; landmarks may coincide), the robot often on one of their landmarks."""
    s = np.empty((size, 1 + 3 * n), dtype=np.int64)
    s[:, 1::3] = rng.integers(8, size=(size, n))
    s[:, 2::3] = rng.integers(3, size=(size, n))
    s[:, 3::3] = rng.integers(8, size=(size, n))
    # the robot stands on one of the state's own landmarks (an object's or a destination) half the time
    own = s[np.arange(size), 1 + rng.integers(n, size=size) * 3 + 2 * rng.integers(2, size=size)]
    own_cells = np.array([lm_cell(int(v)) for v in own])
    s[:, 0] = np.where(rng.random(size) < 0.5, own_cells, rng.integers(100, size=size))
    return s


# -- API ---------------------------------------------------------------------------------


@pytest.mark.parametrize("n", [1, 8])  # the registered 2 and 3: the shared env test (test_envs.py)
def test_check_env(n):
    env = PickupPlaceNEnv(n, render_mode="ansi")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # any checker warning fails the test, except (inserted in front):
        warnings.filterwarnings("ignore", message=".*Not able to test alternative render modes")
        check_env(env, skip_render_check=False)


def test_spaces_and_names():
    env = PickupPlaceNEnv(2)
    assert env.observation_space == gym.spaces.MultiDiscrete([100, 8, 3, 8, 8, 3, 8])
    assert env.observation_space.dtype == np.int64
    assert env.action_space == gym.spaces.Discrete(8)
    assert list(env.features) == ["robot", "object_1", "status_1", "destination_1",
                                  "object_2", "status_2", "destination_2"]  # fmt: skip
    assert env.action_names == ["north", "south", "east", "west", "pickup_1", "pickup_2", "putdown_1", "putdown_2"]
    obs, info = env.reset(seed=1)
    assert obs.dtype == np.int64 and obs.shape == (7,) and isinstance(info, dict)
    env8 = PickupPlaceNEnv(8)
    assert env8.observation_space.shape == (25,) and env8.action_space.n == 20
    assert PickupPlaceNEnv().n_objects == 2


def test_docstring():
    for row in MAP:
        assert row in PickupPlaceNEnv.__doc__
    for section in ["## Description", "## Map", "## Action Space", "## Observation Space", "## Rewards",
                    "## Starting State", "## Episode End", "## Arguments", "## Version History"]:  # fmt: skip
        assert section in PickupPlaceNEnv.__doc__


@pytest.mark.parametrize("bad", [0, 9, -1, 2.0, "2", True, None])
def test_invalid_n_objects(bad):
    with pytest.raises(ValueError, match="n_objects"):
        PickupPlaceNEnv(bad)
    with pytest.raises(ValueError, match="n_objects"):
        pickup_place_n_hierarchy(bad)
    with pytest.raises(ValueError, match="n_objects"):
        pickup_place_n_dbn(bad)


def test_invalid_action_and_state():
    env = PickupPlaceNEnv(2)
    env.reset(seed=0)
    for a in (-1, 8):
        with pytest.raises(ValueError):
            env.step(a)
    with pytest.raises(ValueError):
        env.set_state(state(0, (0, 3, 1), (0, 0, 1)))  # status 3
    with pytest.raises(ValueError):
        env.set_state(state(0, (0, 0, 1)))  # one object for a two-object env


# -- dynamics ----------------------------------------------------------------------------


def test_moves_match_one_object_env():
    one, env = PickupPlaceEnv(), PickupPlaceNEnv(3)
    one.reset(seed=0)
    for c in range(100):
        for a in (NORTH, SOUTH, EAST, WEST):
            one.set_state([c, Y, 0, R])
            expected = one.step(a)[0][0]
            at(env, c, (Y, WAITING, R), (G, HELD, B), (W, DELIVERED, M))
            obs, reward, terminated, truncated, _ = env.step(a)
            assert obs.tolist() == state(int(expected), (Y, WAITING, R), (G, HELD, B), (W, DELIVERED, M))
            assert (reward, terminated, truncated) == (-1, False, False)


def test_holding_both_then_delivering_one_then_the_other():
    n = 2
    env = PickupPlaceNEnv(n)
    # both objects wait at G; object 1 goes to W, object 2 to B
    at(env, lm_cell(G), (G, WAITING, W), (G, WAITING, B))
    start = env.get_state()
    obs, reward, terminated, _, _ = env.step(pickup(n, 1))
    assert (reward, terminated) == (-1, False) and obs.tolist() == state(lm_cell(G), (G, HELD, W), (G, WAITING, B))
    obs, reward, terminated, _, _ = env.step(pickup(n, 2))
    assert (reward, terminated) == (-1, False) and obs.tolist() == state(lm_cell(G), (G, HELD, W), (G, HELD, B))
    total = -2.0
    moves, r = walk_to(env, lm_cell(W))
    total += r
    # at W: object 2 cannot be put down here, object 1 can
    obs, reward, terminated, _, _ = env.step(putdown(n, 2))
    assert (reward, terminated) == (-10, False) and obs.tolist() == state(lm_cell(W), (G, HELD, W), (G, HELD, B))
    obs, reward, terminated, _, _ = env.step(putdown(n, 1))
    assert (reward, terminated) == (20, False)  # one object left: the episode goes on
    assert obs.tolist() == state(lm_cell(W), (G, DELIVERED, W), (G, HELD, B))
    obs, reward, terminated, _, _ = env.step(putdown(n, 1))  # delivered objects cannot be put down again
    assert (reward, terminated) == (-10, False) and obs.tolist() == state(lm_cell(W), (G, DELIVERED, W), (G, HELD, B))
    total += 20
    m2, r = walk_to(env, lm_cell(B))
    moves, total = moves + m2, total + r
    obs, reward, terminated, truncated, _ = env.step(putdown(n, 2))
    assert (reward, terminated, truncated) == (20, True, False)
    assert obs.tolist() == state(lm_cell(B), (G, DELIVERED, W), (G, DELIVERED, B))
    total += 20
    assert moves == 5 + 7 and total == 40 - 2 - moves  # G -> W 5 moves, W -> B 7 moves
    # G -> W -> B (12 moves) beats G -> B -> W (17), so this run is optimal
    assert DIST[lm_cell(G), lm_cell(B)] + DIST[lm_cell(B), lm_cell(W)] == 17
    assert optimal_return(start[None])[0] == total == 26


def test_termination_only_after_all_delivered():
    n = 3
    env = PickupPlaceNEnv(n)
    at(env, lm_cell(R), (Y, HELD, R), (W, HELD, R), (M, HELD, R))  # three held objects, all for R
    flags = []
    for j in (2, 3, 1):
        _, reward, terminated, _, _ = env.step(putdown(n, j))
        assert reward == 20
        flags.append(terminated)
    assert flags == [False, False, True]


def test_shared_landmark_pickups_are_independent():
    n = 3
    env = PickupPlaceNEnv(n)
    at(env, lm_cell(M), (M, WAITING, Y), (C, WAITING, Y), (M, WAITING, B))
    obs, reward, _, _, _ = env.step(pickup(n, 3))
    assert reward == -1 and obs.tolist() == state(lm_cell(M), (M, WAITING, Y), (C, WAITING, Y), (M, HELD, B))
    obs, reward, _, _, _ = env.step(pickup(n, 2))  # object 2 is at C, not here
    assert reward == -10 and obs.tolist() == state(lm_cell(M), (M, WAITING, Y), (C, WAITING, Y), (M, HELD, B))
    obs, reward, _, _, _ = env.step(pickup(n, 1))
    assert reward == -1 and obs.tolist() == state(lm_cell(M), (M, HELD, Y), (C, WAITING, Y), (M, HELD, B))


@pytest.mark.parametrize(
    "objects, robot, action",
    [
        (((Y, WAITING, R), (G, WAITING, B)), cell(1, 1), pickup(2, 1)),  # not at object 1
        (((Y, WAITING, R), (G, WAITING, B)), lm_cell(G), pickup(2, 1)),  # at the other object's landmark
        (((Y, HELD, R), (G, WAITING, B)), lm_cell(Y), pickup(2, 1)),  # already held
        (((Y, DELIVERED, R), (G, WAITING, B)), lm_cell(Y), pickup(2, 1)),  # already delivered
        (((Y, WAITING, R), (G, WAITING, B)), lm_cell(R), putdown(2, 1)),  # not held
        (((Y, HELD, R), (G, WAITING, B)), lm_cell(B), putdown(2, 1)),  # held, at the other's destination
        (((Y, HELD, R), (G, HELD, B)), lm_cell(R), putdown(2, 2)),  # held, at the other's destination
        (((Y, DELIVERED, R), (G, HELD, B)), lm_cell(R), putdown(2, 1)),  # already delivered
    ],
)
def test_failed_pickup_putdown(objects, robot, action):
    env = at(PickupPlaceNEnv(2), robot, *objects)
    before = env.get_state().tolist()
    obs, reward, terminated, truncated, _ = env.step(action)
    assert (reward, terminated, truncated) == (-10, False, False)
    assert obs.tolist() == before == env.get_state().tolist()


def test_object_and_destination_never_change():
    env = PickupPlaceNEnv(3)
    env.reset(seed=4)
    rng = np.random.default_rng(4)
    first = env.get_state()
    for a in rng.integers(env.action_space.n, size=3000):
        obs, _, terminated, _, _ = env.step(int(a))
        assert obs[1::3].tolist() == first[1::3].tolist() and obs[3::3].tolist() == first[3::3].tolist()
        assert terminated == bool((obs[2::3] == DELIVERED).all())
        if terminated:
            break


# -- start distribution ------------------------------------------------------------------


def test_start_distribution():
    env = PickupPlaceNEnv(2)
    env.reset(seed=123)
    starts = np.array([env.reset()[0] for _ in range(8000)])
    robot = starts[:, 0]
    assert (starts[:, 2::3] == WAITING).all()
    assert (starts[:, 1::3] != starts[:, 3::3]).all()
    assert len(np.unique(robot)) == 100 and np.bincount(robot, minlength=100).min() > 40
    for j in range(2):
        obj, dest = starts[:, 1 + 3 * j], starts[:, 3 + 3 * j]
        assert len({(int(o), int(d)) for o, d in zip(obj, dest)}) == 56  # every ordered pair of distinct landmarks
        assert np.bincount(obj, minlength=8).min() > 850  # expected 1000 each
        assert np.bincount(dest, minlength=8).min() > 850
    # independent objects: they share a landmark with probability 1/8 (expected 1000 of 8000)
    assert 850 < int((starts[:, 1] == starts[:, 4]).sum()) < 1150
    # the module sampler has the same distribution
    s = sample_start_states(3, 8000, np.random.default_rng(0))
    assert s.shape == (8000, 10) and s.dtype == np.int64
    assert (s[:, 2::3] == 0).all() and (s[:, 1::3] != s[:, 3::3]).all()
    assert np.bincount(s[:, 4], minlength=8).min() > 850


def test_seeded_reset_reproducible():
    a, b = PickupPlaceNEnv(3), PickupPlaceNEnv(3)
    first = [a.reset(seed=7)[0].tolist()] + [a.reset()[0].tolist() for _ in range(20)]
    second = [b.reset(seed=7)[0].tolist()] + [b.reset()[0].tolist() for _ in range(20)]
    assert first == second
    assert len({tuple(s) for s in first}) > 1
    assert a.reset(seed=8)[0].tolist() != first[0] or a.reset(seed=9)[0].tolist() != first[0]
    np.testing.assert_array_equal(sample_start_states(2, 50, 5), sample_start_states(2, 50, 5))


# -- factored model: DBN and hierarchy ----------------------------------------------------


@pytest.mark.parametrize("n", [1, 2, 3])
def test_dbn_consistent_with_step(n):
    """Each feature's next value depends only on its declared parents (random states, non-parents resampled)."""
    env = PickupPlaceNEnv(n)
    env.reset(seed=0)
    names = list(env.features)
    dbn = pickup_place_n_dbn(n)
    assert list(dbn) == env.action_names
    rng = np.random.default_rng(n)
    base = random_states(n, 200, rng)
    other = random_states(n, 200, rng)
    changed = {a: set() for a in env.action_names}  # features some action changed at least once
    for a, action in enumerate(env.action_names):
        assert set(dbn[action]) == set(names)
        for f, parents in dbn[action].items():
            fi, keep = names.index(f), [names.index(p) for p in parents]
            assert fi in keep  # every feature's own value is among its parents here
            for s, t in zip(base, other):
                mixed = t.copy()
                mixed[keep] = s[keep]  # same parents, every other feature resampled
                env.set_state(s)
                nxt = env.step(a)[0]
                env.set_state(mixed)
                nxt_mixed = env.step(a)[0]
                assert nxt[fi] == nxt_mixed[fi], (action, f, s.tolist(), mixed.tolist())
                if nxt[fi] != s[fi]:
                    changed[action].add(f)
    # the checks were not vacuous, and only the declared features ever change
    assert changed["north"] == {"robot"}
    for j in range(1, n + 1):
        assert changed[f"pickup_{j}"] == {f"status_{j}"} and changed[f"putdown_{j}"] == {f"status_{j}"}
    assert dbn["pickup_1"]["status_1"] == ["robot", "object_1", "status_1"]
    assert dbn["putdown_1"]["status_1"] == ["robot", "destination_1", "status_1"]


def test_hierarchy_structure():
    from sb3_csrl.hierarchy import Fragment, Task, condition_mask

    h = pickup_place_n_hierarchy(2)
    assert h.root == ["get_1", "put_1", "get_2", "put_2"]
    assert h.r_max == 20.0
    assert list(h.features) == list(PickupPlaceNEnv(2).features)
    assert list(h.actions) == PickupPlaceNEnv(2).action_names
    get, put, nav = h.node("get_2"), h.node("put_2"), h.node("navigate")
    assert isinstance(get, Task) and isinstance(put, Task) and isinstance(nav, Fragment)
    assert list(get.features) == ["robot", "object_2", "status_2"] and list(get.actions) == ["pickup_2"]
    assert get.input == {"status_2": 0} and get.goal == {"status_2": 1} and list(get.children) == ["navigate"]
    assert list(put.features) == ["robot", "status_2", "destination_2"] and list(put.actions) == ["putdown_2"]
    assert put.input == {"status_2": 1} and put.goal == {"status_2": 2} and list(put.children) == ["navigate"]
    assert list(nav.features) == ["robot"] and list(nav.actions) == ["north", "south", "east", "west"]
    # the root goal: every object delivered
    cols = {f: np.array([0, 0, 0]) for f in h.features}
    cols["status_1"], cols["status_2"] = np.array([2, 2, 1]), np.array([2, 1, 2])
    assert condition_mask(h.goal, cols, 3).tolist() == [True, False, False]
    assert type(h).from_json(h.to_json()).goal == h.goal


@pytest.mark.parametrize("n", [1, 2, 3, 8])
def test_hierarchy_parents_contain_dbn_parents(n):
    h = pickup_place_n_hierarchy(n)
    dbn = pickup_place_n_dbn(n)
    names = list(h.features)
    for comp in h.components:
        for a, action in enumerate(h.actions):
            parents = {names[i] for i in h.parent(comp.index, a)}
            for fi in comp.features:
                assert set(dbn[action][names[fi]]) <= parents, (names[fi], action, parents)


# -- exact optimal returns ------------------------------------------------------------------


def test_optimal_return_n1_matches_one_object_exact_model():
    model = PickupPlaceEnv().exact_model()
    values = model.optimal_values()
    feats = model.features(np.arange(model.n_states))  # [robot, object, held, destination]; held 0/1 = status 0/1
    np.testing.assert_array_equal(optimal_return(feats), values)
    mean, stderr = optimal_mean_return(1)
    assert mean == pytest.approx(model.optimal_mean_return(), abs=1e-12) and stderr == 0.0
    assert mean == pytest.approx(-1.6361, abs=1e-4)
    # a delivered object (not representable in the one-object env) is worth 0
    assert optimal_return([[5, Y, DELIVERED, R]]).tolist() == [0.0]


def _outcomes(env: PickupPlaceNEnv, s: np.ndarray) -> list[tuple[np.ndarray, float, bool]]:
    """``(next state, reward, terminated)`` of every action from state ``s`` through ``env.step``."""
    outcomes = []
    for a in range(env.action_space.n):
        env.set_state(s)
        obs, reward, terminated, _, _ = env.step(a)
        outcomes.append((obs, reward, terminated))
    return outcomes


def _reachable_tables(env: PickupPlaceNEnv, start: np.ndarray):
    """Every state reachable from ``start`` (BFS over ``env.step``) and its transition table."""
    index = {tuple(start.tolist()): 0}
    frontier, rows = [start], {}
    while frontier:
        s = frontier.pop()
        row = []
        for obs, reward, terminated in _outcomes(env, s):
            key = tuple(obs.tolist())
            if key not in index:
                index[key] = len(index)
                frontier.append(obs)
            row.append((index[key], reward, terminated))
        rows[index[tuple(s.tolist())]] = row
    nxt = np.array([[j for j, _, _ in rows[i]] for i in range(len(index))])
    reward = np.array([[r for _, r, _ in rows[i]] for i in range(len(index))])
    ended = np.array([[t for _, _, t in rows[i]] for i in range(len(index))])
    return np.array(list(index), dtype=np.int64), nxt, reward, ended


def _reachable_values(env: PickupPlaceNEnv, start: np.ndarray) -> dict[tuple[int, ...], float]:
    """Optimal values of every state reachable from ``start``, by a lazy BFS over ``env.step`` and value iteration."""
    keys, next_state, reward, terminated = _reachable_tables(env, start)
    # a state where everything is delivered ends the episode: its value is 0
    done = (keys[:, 2::3] == DELIVERED).all(axis=1)
    reward[done], terminated[done] = 0.0, True
    values = ExactModel((len(keys),), next_state, reward, terminated, [0]).optimal_values()
    return {tuple(key): float(values[i]) for i, key in enumerate(keys.tolist())}


def test_optimal_return_n2_matches_brute_force():
    env = PickupPlaceNEnv(2)
    env.reset(seed=0)
    rng = np.random.default_rng(2)
    starts = random_states(2, 24, rng)
    starts[:4, 2::3] = WAITING  # a few genuine start-like states, with shared landmarks/destinations
    starts[0, [1, 3, 4, 6]] = [G, B, G, B]
    starts[1, [1, 3, 4, 6]] = [Y, R, R, Y]
    checked = 0
    for s in starts:
        truth = _reachable_values(env, s)
        keys = np.array(list(truth), dtype=np.int64)
        np.testing.assert_array_equal(optimal_return(keys), np.array(list(truth.values())), err_msg=str(s))
        assert optimal_return(s[None])[0] == truth[tuple(s.tolist())]
        checked += len(keys)
    assert checked > 24 * 100  # every reachable state of each start was compared, not just the start


@pytest.mark.parametrize("sparse", [True, False])
def test_discounted_optimum_matches_value_iteration(sparse):
    """Two objects, gamma 0.999: the dynamic program against value iteration over every state
    reachable from random starts, for the sparse and the dense rewards."""
    env = PickupPlaceNEnv(2, sparse=sparse)
    gamma = 0.999
    for start in sample_start_states(2, 4, np.random.default_rng(3)):
        keys, nxt, reward, ended = _reachable_tables(env, start)
        done = (keys[:, 2::3] == DELIVERED).all(axis=1)
        values = np.zeros(len(keys))
        while True:
            new = (reward + gamma * np.where(ended, 0.0, values[nxt])).max(axis=1)
            new[done] = 0.0
            if np.max(np.abs(new - values)) < 1e-12:
                break
            values = new
        np.testing.assert_allclose(optimal_discounted_return(keys, gamma, sparse), values, atol=1e-9)


def test_vectorized_transition_matches_step():
    rng = np.random.default_rng(0)
    for sparse in (False, True):
        env = PickupPlaceNEnv(2, sparse=sparse)
        states = random_states(2, 400, rng)
        actions = rng.integers(0, 8, size=len(states))
        nxt, reward, terminated = transition(states, actions, sparse)
        for s, a, n2, r, t in zip(states, actions, nxt, reward, terminated):
            env.set_state(s)
            obs, r_env, t_env, _, _ = env.step(int(a))
            assert obs.tolist() == n2.tolist() and r_env == r and t_env == t


@pytest.mark.parametrize("n, size", [(2, 300), (3, 400), (4, 40)])
def test_dynamic_program_matches_order_enumeration(n, size):
    states = random_states(n, size, np.random.default_rng(n))
    np.testing.assert_array_equal(optimal_return(states), optimal_return_by_orders(states))


@pytest.mark.parametrize("n, seed", [(3, 0), (3, 1), (5, 2)])
def test_optimal_return_is_achieved_by_lookahead(n, seed):
    """Following the one-step lookahead on optimal_return through the real env earns exactly the prediction."""
    env = PickupPlaceNEnv(n)
    env.reset(seed=seed)
    start = env.get_state()
    predicted = env.exact_optimal_return()
    total, steps = 0.0, 0
    while True:
        s = env.get_state()
        outcomes = _outcomes(env, s)
        succ = np.array([o for o, _, _ in outcomes])
        q = np.array([r for _, r, _ in outcomes]) + np.where([t for _, _, t in outcomes], 0.0, optimal_return(succ))
        assert q.max() == optimal_return(s[None])[0]  # Bellman optimality at every visited state
        a = int(q.argmax())
        env.set_state(s)
        _, reward, terminated, _, _ = env.step(a)
        total, steps = total + reward, steps + 1
        if terminated:
            break
        assert steps < 500
    assert total == predicted == optimal_return(start[None])[0]


def test_optimal_return_n8_bellman():
    """At n=8 (beyond any enumeration) the values satisfy Bellman optimality through the real env on a few states."""
    env = PickupPlaceNEnv(8)
    env.reset(seed=0)
    states = np.concatenate([sample_start_states(8, 2, 0), random_states(8, 2, np.random.default_rng(8))])
    for s in states:
        outcomes = _outcomes(env, s)
        succ = np.array([o[0] for o in outcomes])
        q = np.array([o[1] for o in outcomes]) + np.where([o[2] for o in outcomes], 0.0, optimal_return(succ))
        assert q.max() == optimal_return(s[None])[0]
    start = states[0]
    undelivered = 8
    assert optimal_return(start[None])[0] <= 19 * undelivered - DIST[start[0], LANDMARK_CELLS[start[1::3]]].min()


def test_optimal_mean_return_n2_exact():
    mean, stderr = optimal_mean_return(2)
    assert stderr == 0.0
    # the same mean from optimal_return on every one of the 100 * 56 * 56 start states
    pairs = np.array([(o, d) for o in range(8) for d in range(8) if d != o])
    i1, i2, robot = np.meshgrid(np.arange(56), np.arange(56), np.arange(100), indexing="ij")
    i1, i2, robot = i1.ravel(), i2.ravel(), robot.ravel()
    starts = np.stack([robot, pairs[i1, 0], 0 * robot, pairs[i1, 1], pairs[i2, 0], 0 * robot, pairs[i2, 1]], axis=1)
    assert starts.shape == (313_600, 7)
    assert mean == pytest.approx(optimal_return(starts).mean(), abs=1e-9)
    # the Monte Carlo estimate agrees
    mc, se = optimal_mean_return(2, n_samples=4000, seed=1)
    assert se > 0 and abs(mc - mean) < 4 * se


def test_optimal_mean_return_monte_carlo():
    mean, se = optimal_mean_return(3, n_samples=2000, seed=0)
    assert 0 < se < 0.5 and 10 < mean < 17
    assert optimal_mean_return(3, n_samples=2000, seed=0) == (mean, se)
    # close to a plain average of optimal_return over sampled starts (robot sampled too)
    starts = sample_start_states(3, 4000, np.random.default_rng(9))
    direct = optimal_return(starts)
    assert abs(direct.mean() - mean) < 4 * np.hypot(se, direct.std() / np.sqrt(len(direct)))


def test_dist_table():
    assert DIST.shape == (100, 100) and (DIST == DIST.T).all() and (np.diag(DIST) == 0).all()
    # Y (0,1) -> B (4,0): the walls force a detour via y=4 (11 moves; Manhattan distance 5)
    assert DIST[lm_cell(Y), lm_cell(B)] == 11
    assert DIST[lm_cell(Y), lm_cell(R)] == 8


# -- rendering ---------------------------------------------------------------------------


def test_ansi_render():
    env = PickupPlaceNEnv(3, render_mode="ansi")
    env.reset(seed=3)
    text = env.render()
    assert isinstance(text, str)
    for letter, _ in SPEC_LANDMARKS:
        assert letter in text
    env.step(NORTH)
    assert "north" in env.render()
    at(env, lm_cell(G), (G, HELD, B), (Y, DELIVERED, R), (W, WAITING, M))
    text = env.render()
    assert "1: G->B held" in text and "2: Y->R delivered" in text and "3: W->M waiting" in text


# -- registration ------------------------------------------------------------------------


@pytest.mark.parametrize("env_id, kwargs, n", [
    ("CSRL/PickupPlace2-v0", {}, 2),
    ("CSRL/PickupPlaceN-v0", {}, 3),
    ("CSRL/PickupPlaceN-v0", {"n_objects": 5}, 5),
    ("CSRL/PickupPlaceN-v0", {"n_objects": 1, "render_mode": "ansi"}, 1),
])  # fmt: skip
def test_make_carries_hierarchy(env_id, kwargs, n):
    from sb3_csrl.hierarchy import Hierarchy

    env = gym.make(env_id, **kwargs)
    hierarchy = env.metadata["csrl_hierarchy"]
    assert isinstance(hierarchy, Hierarchy)
    assert isinstance(env.unwrapped, PickupPlaceNEnv) and env.unwrapped.n_objects == n
    assert list(hierarchy.features) == list(env.unwrapped.features)
    assert list(hierarchy.actions) == env.unwrapped.action_names
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs) and obs.shape == (1 + 3 * n,)
    for t in range(1000):  # the 1000-step cap
        _, _, terminated, truncated, _ = env.step(NORTH)
        assert not terminated
        assert truncated == (t == 999)
    env.close()


def test_make_rejects_bad_n_objects():
    for bad in (0, 9):
        with pytest.raises(ValueError, match="n_objects"):
            gym.make("CSRL/PickupPlaceN-v0", n_objects=bad)
