"""Tests of the household robot environment (csrl_envs.household) and its Multi-CSRL hierarchy."""

from __future__ import annotations

from collections import deque

import gymnasium as gym
import numpy as np
import pytest

from csrl_envs.household import (
    ACTION_NAMES,
    FEATURES,
    MAP,
    HouseholdEnv,
    household_dbn,
    household_hierarchy,
    navigation_tables,
)

NVEC = (400, 4) + (2,) * 10
FORWARD, TURN_LEFT, TURN_RIGHT = 0, 1, 2
DOOR_ACTIONS = {"living_room": 13, "kitchen": 14, "bedroom": 15, "yard": 16}
N, E, S, W = range(4)
DELTA = {N: (0, 1), E: (1, 0), S: (0, -1), W: (-1, 0)}

# The specification, written out independently of the module's constants.
SPEC_ROOMS = {  # x0, x1, y0, y1 (inclusive)
    "living_room": (0, 8, 12, 19),
    "kitchen": (10, 19, 12, 19),
    "bedroom": (0, 8, 0, 7),
    "yard": (10, 19, 0, 7),
}
SPEC_CORRIDOR = (0, 19, 9, 10)
SPEC_DOORS = {"living_room": (4, 11), "kitchen": (15, 11), "bedroom": (4, 8), "yard": (15, 8)}
# flag index: (action id, spot (x, y), facing)
SPEC_TASKS = {
    0: (3, (2, 19), N),  # tv_off / turn_off_tv
    1: (4, (8, 17), E),  # light_off / turn_off_light
    2: (5, (0, 14), W),  # table_clean / clean_table
    3: (6, (12, 19), N),  # dishes_washed / wash_dishes
    4: (7, (19, 16), E),  # fridge_closed / close_fridge
    5: (8, (16, 19), N),  # stove_off / turn_off_stove
    6: (9, (0, 4), W),  # bed_made / make_bed
    7: (10, (4, 0), S),  # curtains_closed / close_curtains
    8: (11, (19, 2), E),  # mail_fetched / fetch_mail
    9: (12, (10, 5), W),  # mail_delivered / deliver_mail
}
FETCH, DELIVER = 8, 9


def cell(x: int, y: int) -> int:
    return y * 20 + x


def rect(x0, x1, y0, y1) -> set[tuple[int, int]]:
    return {(x, y) for x in range(x0, x1 + 1) for y in range(y0, y1 + 1)}


FREE = set().union(*(rect(*b) for b in SPEC_ROOMS.values()), rect(*SPEC_CORRIDOR))
FREE_PAIRS = [(x, y, o) for (x, y) in sorted(FREE) for o in range(4)]


def state(x: int, y: int, o: int, flags=(0,) * 10) -> list[int]:
    return [cell(x, y), o, *flags]


def at(env: HouseholdEnv, x: int, y: int, o: int, flags=(0,) * 10) -> HouseholdEnv:
    env.reset(seed=0, options={"state": state(x, y, o, flags)})
    return env


@pytest.fixture
def env():
    e = HouseholdEnv(slip=0.0)  # deterministic navigation for the map tests
    e.reset(seed=0)
    yield e
    e.close()


# -- API ---------------------------------------------------------------------------------


def test_spaces_and_constants():
    env = HouseholdEnv()
    assert env.observation_space == gym.spaces.MultiDiscrete(NVEC)
    assert env.observation_space.dtype == np.int64
    assert env.action_space == gym.spaces.Discrete(17)
    assert list(FEATURES) == ["cell", "orientation", "tv_off", "light_off", "table_clean", "dishes_washed",
                              "fridge_closed", "stove_off", "bed_made", "curtains_closed", "mail_fetched",
                              "mail_delivered"]  # fmt: skip
    assert ACTION_NAMES == ["forward", "turn_left", "turn_right", "turn_off_tv", "turn_off_light", "clean_table",
                            "wash_dishes", "close_fridge", "turn_off_stove", "make_bed", "close_curtains",
                            "fetch_mail", "deliver_mail", "door_living_room", "door_kitchen", "door_bedroom",
                            "door_yard"]  # fmt: skip
    assert int(np.prod(NVEC)) == 1_638_400
    obs, info = env.reset(seed=1)
    assert obs.dtype == np.int64 and obs.shape == (12,) and info == {}
    with pytest.raises(ValueError):
        HouseholdEnv(slip=1.0)


def test_docstring_map_and_sections():
    for row in MAP:
        assert row in HouseholdEnv.__doc__
    for section in ["## Description", "## Map", "## Action Space", "## Observation Space", "## Rewards",
                    "## Starting State", "## Episode End", "## Arguments", "## Version History"]:  # fmt: skip
        assert section in HouseholdEnv.__doc__
    # the map's free cells are exactly the specification's
    drawn = {(x, 19 - r) for r, row in enumerate(MAP[1:-1]) for x, ch in enumerate(row[1:-1]) if ch == "."}
    assert drawn == FREE and len(FREE) == 344
    doors = {(x, 19 - r) for r, row in enumerate(MAP[1:-1]) for x, ch in enumerate(row[1:-1]) if ch == "="}
    assert doors == set(SPEC_DOORS.values())


def test_set_state_validates(env):
    with pytest.raises(ValueError):
        env.set_state(state(9, 15, N))  # a wall cell
    with pytest.raises(ValueError):
        env.set_state(state(4, 11, N))  # a door cell
    with pytest.raises(ValueError):
        env.set_state([0, 0, 0])
    with pytest.raises(ValueError):
        env.set_state([0, 4] + [0] * 10)


# -- map ---------------------------------------------------------------------------------


def test_forward_walls_and_border(env):
    """Deterministic forward from every free pair: moves exactly when the cell ahead is free."""
    for x, y, o in FREE_PAIRS:
        obs, reward, terminated, truncated, _ = at(env, x, y, o).step(FORWARD)
        assert (reward, terminated, truncated) == (-1, False, False)
        dx, dy = DELTA[o]
        expected = (x + dx, y + dy) if (x + dx, y + dy) in FREE else (x, y)
        assert obs.tolist() == state(*expected, o), (x, y, o)


def test_turns(env):
    for x, y, o in FREE_PAIRS[::7]:
        assert at(env, x, y, o).step(TURN_LEFT)[0].tolist() == state(x, y, (o + 3) % 4)
        assert at(env, x, y, o).step(TURN_RIGHT)[0].tolist() == state(x, y, (o + 1) % 4)


def door_result(x: int, y: int, o: int, room: str) -> tuple[int, int]:
    dx, dy = DELTA[o]
    if (x + dx, y + dy) == SPEC_DOORS[room]:
        return x + 2 * dx, y + 2 * dy
    return x, y


def test_doors_exhaustive(env):
    """Every door action from every free pair: passes only from the right cell and facing."""
    passes = 0
    for x, y, o in FREE_PAIRS:
        for room, action in DOOR_ACTIONS.items():
            obs, reward, terminated, _, _ = at(env, x, y, o).step(action)
            assert (reward, terminated) == (-1, False)
            expected = door_result(x, y, o, room)
            assert obs.tolist() == state(*expected, o), (x, y, o, room)
            passes += expected != (x, y)
    assert passes == 8  # four doors, both directions


@pytest.mark.parametrize("room", list(SPEC_DOORS))
def test_door_both_directions(env, room):
    dx, dy = SPEC_DOORS[room]
    north_of, south_of = (dx, dy + 1), (dx, dy - 1)
    for (x, y), o, (tx, ty) in [(south_of, N, north_of), (north_of, S, south_of)]:
        assert at(env, x, y, o).step(DOOR_ACTIONS[room])[0].tolist() == state(tx, ty, o)
        assert at(env, x, y, o).step(FORWARD)[0].tolist() == state(x, y, o)  # a door blocks forward
        for other, action in DOOR_ACTIONS.items():
            if other != room:
                assert at(env, x, y, o).step(action)[0].tolist() == state(x, y, o)
        for wrong in (E, W, (o + 2) % 4):
            assert at(env, x, y, wrong).step(DOOR_ACTIONS[room])[0].tolist() == state(x, y, wrong)


def test_every_free_pair_reachable(env):
    """The graph of (cell, orientation) pairs under the navigation and door actions is strongly connected."""
    actions = [FORWARD, TURN_LEFT, TURN_RIGHT, *DOOR_ACTIONS.values()]
    succ: dict[tuple, set] = {}
    for x, y, o in FREE_PAIRS:
        succ[x, y, o] = set()
        for a in actions:
            c, o2 = at(env, x, y, o).step(a)[0][:2].tolist()
            succ[x, y, o].add((c % 20, c // 20, o2))
    pred: dict[tuple, set] = {p: set() for p in succ}
    for p, ns in succ.items():
        for n in ns:
            pred[n].add(p)

    def reach(graph, start):
        seen, queue = {start}, deque([start])
        while queue:
            for n in graph[queue.popleft()]:
                if n not in seen:
                    seen.add(n)
                    queue.append(n)
        return seen

    start = (0, 0, N)
    assert reach(succ, start) == set(succ) and reach(pred, start) == set(succ)
    assert len(succ) == 1376


# -- tasks -------------------------------------------------------------------------------


@pytest.mark.parametrize("flag", range(10))
def test_task_at_spot_and_elsewhere(env, flag):
    action, (x, y), o = SPEC_TASKS[flag]
    flags = [0] * 10
    if flag == DELIVER:
        flags[FETCH] = 1
    obs, reward, terminated, _, _ = at(env, x, y, o, flags).step(action)
    expected = list(flags)
    expected[flag] = 1
    assert (reward, terminated) == (40, False)
    assert obs.tolist() == state(x, y, o, expected)
    # a second time: already done
    obs, reward, _, _, _ = env.step(action)
    assert reward == -5 and obs.tolist() == state(x, y, o, expected)
    # every other (cell, orientation): -5, nothing changes
    for px, py, po in FREE_PAIRS:
        if (px, py, po) != (x, y, o):
            obs, reward, terminated, _, _ = at(env, px, py, po, flags).step(action)
            assert (reward, terminated) == (-5, False)
            assert obs.tolist() == state(px, py, po, flags)


def test_deliver_before_fetch_fails(env):
    action, (x, y), o = SPEC_TASKS[DELIVER]
    obs, reward, _, _, _ = at(env, x, y, o).step(action)
    assert reward == -5 and obs.tolist() == state(x, y, o)
    fetch, (fx, fy), fo = SPEC_TASKS[FETCH]
    assert at(env, fx, fy, fo).step(fetch)[1] == 40
    assert env.get_state()[2 + FETCH] == 1


@pytest.mark.parametrize("last", [0, 5, DELIVER])
def test_termination_on_last_flag(env, last):
    action, (x, y), o = SPEC_TASKS[last]
    flags = [1] * 10
    flags[last] = 0
    for a in (FORWARD, TURN_LEFT, 13):
        assert not at(env, x, y, o, flags).step(a)[2]
    assert not at(env, x, y, (o + 1) % 4, flags).step(action)[2]
    obs, reward, terminated, truncated, _ = at(env, x, y, o, flags).step(action)
    assert (reward, terminated, truncated) == (40, True, False)
    assert obs[2:].tolist() == [1] * 10


# -- stochasticity and seeding -----------------------------------------------------------


@pytest.mark.parametrize("slip", [0.1, 0.3])
def test_slip_frequencies(slip):
    env = HouseholdEnv(slip=slip)
    env.reset(seed=12345)
    n = 10_000
    tol = 5 * np.sqrt(slip * (1 - slip) / n)
    for action, expected in [(FORWARD, state(5, 9, E)), (TURN_LEFT, state(5, 9, N)), (TURN_RIGHT, state(5, 9, S))]:
        hits = 0
        for _ in range(n):
            env.set_state(state(4, 9, E) if action == FORWARD else state(5, 9, E))
            obs = env.step(action)[0].tolist()
            assert obs in (expected, state(4, 9, E) if action == FORWARD else state(5, 9, E))
            hits += obs == expected
        assert abs(hits / n - (1 - slip)) < tol, (ACTION_NAMES[action], hits / n)
    # door actions and task actions are deterministic
    for _ in range(200):
        env.set_state(state(4, 10, N))
        assert env.step(13)[0].tolist() == state(4, 12, N)


def rollout(seed: int, n: int = 400) -> list:
    env = HouseholdEnv()
    obs, _ = env.reset(seed=seed)
    actions = np.random.default_rng(seed).integers(17, size=n)
    out = [obs.tolist()]
    for a in actions:
        obs, reward, terminated, _, _ = env.step(int(a))
        out.append((obs.tolist(), reward, terminated))
    return out


def test_seeded_reproducibility():
    assert rollout(3) == rollout(3)
    assert rollout(3) != rollout(4)
    a, b = HouseholdEnv(), HouseholdEnv()
    first = [a.reset(seed=7)[0].tolist()] + [a.reset()[0].tolist() for _ in range(20)]
    second = [b.reset(seed=7)[0].tolist()] + [b.reset()[0].tolist() for _ in range(20)]
    assert first == second and len({tuple(s) for s in first}) > 1


def test_start_distribution():
    env = HouseholdEnv()
    env.reset(seed=5)
    starts = np.array([env.reset()[0] for _ in range(6000)])
    assert (starts[:, 2:] == 0).all()
    xy = {(int(c) % 20, int(c) // 20) for c in starts[:, 0]}
    assert xy <= FREE and len(xy) > 330
    for bounds in [*SPEC_ROOMS.values(), SPEC_CORRIDOR]:
        assert xy & rect(*bounds)
    counts = np.bincount(starts[:, 1], minlength=4)
    assert counts.min() > 1350  # 1500 expected per orientation


# -- factored exact model ----------------------------------------------------------------


def random_states(rng: np.random.Generator, n: int) -> list[list[int]]:
    """Random states, half of them on task spots or in front of doors (where actions act)."""
    special = [(*xy, o) for _, xy, o in SPEC_TASKS.values()]
    for (dx, dy) in SPEC_DOORS.values():
        special += [(dx, dy - 1, N), (dx, dy + 1, S)]
    out = []
    for k in range(n):
        x, y, o = special[rng.integers(len(special))] if k % 2 else FREE_PAIRS[rng.integers(len(FREE_PAIRS))]
        out.append(state(x, y, o, rng.integers(2, size=10).tolist()))
    return out


def test_transition_distribution_agrees_with_step():
    env = HouseholdEnv(slip=0.25)
    env.reset(seed=0)
    rng = np.random.default_rng(1)
    for s in random_states(rng, 120):
        for a in range(17):
            dist = env.transition_distribution(s, a)
            assert abs(sum(p for p, *_ in dist) - 1) < 1e-12 and all(p > 0 for p, *_ in dist)
            assert len({ns for _, ns, _, _ in dist}) == len(dist)
            outcomes = {ns: (r, t) for _, ns, r, t in dist}
            for _ in range(4 if len(dist) > 1 else 1):
                env.set_state(s)
                obs, reward, terminated, _, _ = env.step(a)
                assert tuple(obs.tolist()) in outcomes
                assert outcomes[tuple(obs.tolist())] == (reward, terminated)
    # probabilities: forward on an open cell
    dist = env.transition_distribution(state(4, 9, E), FORWARD)
    assert sorted((p, ns[0]) for p, ns, _, _ in dist) == [(0.25, cell(4, 9)), (0.75, cell(5, 9))]


def test_dbn_matches_transition_distribution():
    """The next value of each feature depends only on its declared parents (its marginal
    distribution is unchanged when every other feature is resampled)."""
    env = HouseholdEnv()
    dbn = household_dbn()
    names = list(FEATURES)
    assert set(dbn) == set(ACTION_NAMES)
    rng = np.random.default_rng(2)

    def marginal(s, a, fi):
        out: dict[int, float] = {}
        for p, ns, _, _ in env.transition_distribution(s, a):
            out[ns[fi]] = out.get(ns[fi], 0.0) + p
        return {v: round(p, 12) for v, p in out.items()}

    states = random_states(rng, 60)
    others = random_states(rng, 200)
    for a, action in enumerate(ACTION_NAMES):
        assert set(dbn[action]) == set(names)
        for s in states:
            for f, parents in dbn[action].items():
                fi = names.index(f)
                keep = [names.index(p) for p in parents]
                expected = marginal(s, a, fi)
                for k in rng.integers(len(others), size=2):
                    mixed = list(others[k])  # every feature resampled except the parents
                    for i in keep:
                        mixed[i] = s[i]
                    assert marginal(mixed, a, fi) == expected, (action, f, s, mixed)
    assert dbn["forward"]["cell"] == ["cell", "orientation"]
    assert dbn["turn_left"]["orientation"] == ["orientation"]
    assert dbn["deliver_mail"]["mail_delivered"] == ["cell", "orientation", "mail_delivered", "mail_fetched"]
    assert dbn["door_yard"]["cell"] == ["cell", "orientation"]


def test_navigation_tables_agree_with_transition_distribution():
    env = HouseholdEnv(slip=0.1)
    tables = navigation_tables(0.1)
    assert tables.actions == (0, 1, 2, 13, 14, 15, 16)
    assert tables.next_pair.shape == (7, 1600) and tables.success.shape == (7, 1600)
    for x, y, o in FREE_PAIRS:
        i = cell(x, y) * 4 + o
        for j, a in enumerate(tables.actions):
            dist = env.transition_distribution(state(x, y, o), a)
            moved = [(p, ns) for p, ns, _, _ in dist if ns[:2] != (cell(x, y), o)]
            if tables.success[j, i] == 0:
                assert not moved and tables.next_pair[j, i] == i
            else:
                (p, ns), = moved
                assert p == pytest.approx(tables.success[j, i])
                assert tables.next_pair[j, i] == ns[0] * 4 + ns[1]
    assert set(np.unique(tables.success)) == {0.0, 0.9, 1.0}


def exact_values_remaining(slip: float, remaining: list[int]) -> np.ndarray:
    """Exact value iteration on the sub-MDP where only the tasks ``remaining`` are not done:
    ``V[mask of done among remaining, pair]`` (independent of the DP in the module)."""
    tables = navigation_tables(slip)
    k = len(remaining)
    v = np.zeros((2**k, 1600))
    full = 2**k - 1
    for _ in range(3000):
        new = np.full_like(v, -np.inf)
        for m in range(full):
            nav = -1 + tables.success * v[m, tables.next_pair] + (1 - tables.success) * v[m][None, :]
            best = nav.max(axis=0)
            for j, t in enumerate(remaining):
                done_fetch = FETCH not in remaining or m >> remaining.index(FETCH) & 1
                if not m >> j & 1 and (t != DELIVER or done_fetch):
                    _, (x, y), o = SPEC_TASKS[t]
                    i = cell(x, y) * 4 + o
                    best[i] = max(best[i], 40 + v[m | 1 << j, i])
            new[m] = best
        new[full] = 0.0
        if np.allclose(new[:, FREE_IDX], v[:, FREE_IDX], atol=1e-10, rtol=0):
            return new
        v = new
    raise AssertionError("value iteration did not converge")


FREE_IDX = np.array(sorted(cell(x, y) * 4 + o for x, y, o in FREE_PAIRS))


@pytest.mark.parametrize("remaining", [[0], [2, 7], [FETCH, DELIVER], [4, DELIVER]])
def test_optimal_value_matches_value_iteration(remaining):
    slip = 0.2
    env = HouseholdEnv(slip=slip)
    v = exact_values_remaining(slip, remaining)
    rng = np.random.default_rng(0)
    for idx in rng.choice(FREE_IDX, size=80, replace=False):
        flags = [0 if t in remaining else 1 for t in range(10)]
        if DELIVER in remaining and FETCH not in remaining:
            flags[FETCH] = 1
        value = env.optimal_value([idx // 4, idx % 4, *flags])
        assert value == pytest.approx(v[0, idx], abs=1e-6), (idx, remaining)


def test_optimal_values_hand_computed():
    env = HouseholdEnv(slip=0.1)
    done = [1] * 10
    tv = [0] + [1] * 9
    assert env.optimal_value(state(2, 19, N, tv)) == 40  # on the spot: one action
    assert env.optimal_value(state(2, 18, N, tv)) == pytest.approx(40 - 1 / 0.9)  # one forward first
    assert env.optimal_value(state(2, 19, E, tv)) == pytest.approx(40 - 1 / 0.9)  # one left turn
    assert env.optimal_value(state(2, 19, S, tv)) == pytest.approx(40 - 2 / 0.9)
    assert env.optimal_value(state(5, 5, N, done)) == 0
    # from the corridor cell below the living-room door, facing it: door (1) + 7 forward + turn
    # left (west) + 2 forward + turn right (north) = 1 door action + 11 moves
    assert env.optimal_value(state(4, 10, N, tv)) == pytest.approx(40 - 1 - 11 / 0.9)
    mean = env.optimal_mean_return()
    assert 200 < mean < 400 and mean == pytest.approx(env.optimal_start_values().mean())
    assert env.optimal_start_values().shape == (1376,)
    assert HouseholdEnv(slip=0.0).optimal_mean_return() > mean


# -- rendering ---------------------------------------------------------------------------


def test_ansi_render():
    env = HouseholdEnv(render_mode="ansi", slip=0.0)
    at(env, 2, 19, N)
    text = env.render()
    assert isinstance(text, str) and "^" in text
    for letter in "VLTDFSBCMP":
        assert letter in text
    env.step(3)
    text = env.render()
    assert "v" in text.split("\n")[0] and "turn_off_tv" in text and "tv_off" in text
    env.step(TURN_RIGHT)
    assert ">" in env.render() and "living room" in env.render()


# -- registration and hierarchy ----------------------------------------------------------


def test_make_passes_its_arguments_and_caps_at_1000_steps():
    from sb3_csrl.hierarchy import Hierarchy

    env = gym.make("CSRL/Household-v0", slip=0.2)
    assert isinstance(env.metadata["csrl_hierarchy"], Hierarchy)
    assert isinstance(env.unwrapped, HouseholdEnv) and env.unwrapped.slip == 0.2
    env.reset(seed=0)
    for t in range(1000):
        _, _, terminated, truncated, _ = env.step(TURN_LEFT)
        assert not terminated and truncated == (t == 999)
    env.close()


def test_hierarchy_structure_and_parents():
    pytest.importorskip("sb3_csrl.hierarchy")
    from sb3_csrl.hierarchy import Fragment, Task

    h = household_hierarchy()
    assert h.root == ["living_room", "kitchen", "bedroom", "yard",
                      "goto_living_room", "goto_kitchen", "goto_bedroom", "goto_yard"]  # fmt: skip
    assert len(h.root) == 8 and h.r_max == 40.0
    assert isinstance(h.node("navigate"), Fragment)
    assert set(h.node("navigate").actions) == {"forward", "turn_left", "turn_right"}
    deliver = h.node("deliver_mail")
    assert isinstance(deliver, Task) and "mail_fetched" in deliver.features
    assert deliver.input == {"mail_fetched": 1, "mail_delivered": 0}
    assert set(h.node("goto_yard").actions) == set(DOOR_ACTIONS_NAMES)
    # Theorem 1's parents hold the true DBN's: tests/test_envs.py, for every bundled env
    text = h.describe()
    assert "Parent-action pairs" in text
    assert h.n_parent_action_pairs() > 0
    # the room inputs and goals select the right states
    from sb3_csrl.hierarchy import condition_mask

    cols = {f: np.zeros(3, dtype=np.int64) for f in FEATURES}
    cols["cell"] = np.array([cell(2, 15), cell(2, 15), cell(2, 9)])
    cols["light_off"] = np.array([0, 1, 0])
    cols["tv_off"] = np.array([1, 1, 0])
    cols["table_clean"] = np.array([1, 1, 0])
    assert condition_mask(h.node("living_room").input, cols, 3).tolist() == [True, False, False]
    assert condition_mask(h.node("goto_living_room").input, cols, 3).tolist() == [False, False, True]
    assert condition_mask(h.goal, cols, 3).tolist() == [False, False, False]


DOOR_ACTIONS_NAMES = ["door_living_room", "door_kitchen", "door_bedroom", "door_yard"]


def test_hierarchy_serializes():
    pytest.importorskip("sb3_csrl.hierarchy")
    from sb3_csrl.hierarchy import Hierarchy

    h = household_hierarchy()
    again = Hierarchy.from_json(h.to_json())
    assert again.root == h.root and again.n_parent_action_pairs() == h.n_parent_action_pairs()
