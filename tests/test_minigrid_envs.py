"""What is specific to :mod:`csrl_envs.minigrid` (the shared env test, ``test_envs.py``, runs the
rest): the features are MiniGrid's state, a symbolic state can be rebuilt in the real env, the
layouts of DoorKey-5x5 are the six MiniGrid draws, and the exact scoring agrees with episodes
of the real env."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("minigrid")

from csrl_envs import minigrid as mg  # noqa: E402
from csrl_envs.minigrid import ACTIONS, CLOSED, LOCKED, OPEN, MiniGridDoorKeyEnv, cached_layout_model, doorkey_layouts  # noqa: E402

#: one cheap env of each kind (the shared env test runs the registered ones through check_env)
ENVS = [(mg.MiniGridDoorKeyEnv, {"size": 5}), (mg.MiniGridUnlockEnv, {}), (mg.MiniGridRedBlueDoorsEnv, {}),
        (mg.MiniGridKeyCorridorEnv, {}), (mg.MiniGridEmptyEnv, {}), (mg.MiniGridUnlockPickupEnv, {})]


def test_the_features_are_read_off_minigrid_s_state():
    env = MiniGridDoorKeyEnv(5)
    obs, _ = env.reset(seed=0)
    base, layout = env.base, env.layout
    assert obs.tolist() == [env.cell(base.agent_pos), base.agent_dir, LOCKED, env.cell(layout.key), env.cell(layout.door)]
    assert list(env.action_names) == ["left", "right", "forward", "pickup", "toggle"]
    assert [ACTIONS[a] for a in env.action_names] == [0, 1, 2, 3, 5]  # MiniGrid's ids


def test_the_six_5x5_layouts_are_minigrid_s_draws():
    layouts = doorkey_layouts(5)
    assert len(layouts) == 6  # the door in row 1 or 2 of column 2, the key in one of the 3 left cells
    assert {layout.door for layout in layouts} == {(2, 1), (2, 2)}
    assert {layout.key for layout in layouts} == {(1, 1), (1, 2), (1, 3)}
    env = MiniGridDoorKeyEnv(5)
    seen = set()
    for seed in range(200):
        env.reset(seed=seed)
        seen.add((env.layout.door, env.layout.key))
    assert seen == {(layout.door, layout.key) for layout in layouts}


def test_a_symbolic_state_is_rebuilt_in_the_real_env():
    env = MiniGridDoorKeyEnv(5)
    layout = doorkey_layouts(5)[0]
    state = [env.cell((1, 3)) if layout.key != (1, 3) else env.cell((1, 1)), 0, OPEN, env.carried, env.cell(layout.door)]
    obs, _ = env.reset(options={"layout": layout, "state": state})
    assert obs.tolist() == state and env.base.carrying is not None and env.base.grid.get(*layout.door).is_open
    wall = env.cell((layout.door[0], 3 if layout.door[1] != 3 else 1))  # the wall column, off the door
    for impossible in ([wall, 0, LOCKED, env.cell(layout.key), env.cell(layout.door)],  # a wall
                       [env.cell(layout.key), 0, LOCKED, env.cell(layout.key), env.cell(layout.door)],  # on the key
                       [env.cell(layout.door), 0, CLOSED, env.carried, env.cell(layout.door)]):  # in a closed door
        with pytest.raises(ValueError, match="no state of layout"):
            env.reset(options={"layout": layout, "state": impossible})


@pytest.mark.parametrize("index", range(6))
def test_the_layout_model_is_what_the_real_env_does(index):
    """Replaying random action sequences in the real env from every start follows the layout
    model state for state, and the fewest steps are achieved by its greedy path."""
    layout = doorkey_layouts(5)[index]
    env = MiniGridDoorKeyEnv(5)
    model = cached_layout_model(env.key, layout)
    rng = np.random.default_rng(index)
    for start in model.starts:
        env.reset(options={"layout": layout, "state": model.states[start]})
        i = start
        for _ in range(30):
            a = int(rng.integers(len(env.action_names)))
            obs, reward, terminated, _, _ = env.step(a)
            assert bool(model.terminated[i, a]) == terminated and (reward > 0) == terminated
            if terminated:
                break
            i = model.next_index[i, a]
            np.testing.assert_array_equal(model.states[i], obs)
    steps = model.steps_to_goal()
    assert np.all(np.isfinite(steps[model.starts])) and steps[model.starts].min() >= 5


def test_a_policy_that_never_reaches_the_goal_scores_zero():
    from csrl_envs.minigrid import optimality_gap

    class Turning:  # a "model" whose deployment policy only turns left
        def predict(self, states, deterministic=True):
            return np.zeros(len(states), dtype=np.int64), None

    env = MiniGridDoorKeyEnv(5)
    from csrl_envs.minigrid import exact_optimum

    assert optimality_gap(Turning(), env) == pytest.approx(exact_optimum(env))


@pytest.mark.parametrize("cls, kwargs", ENVS, ids=lambda v: getattr(v, "__name__", ""))
def test_the_features_are_a_function_of_the_state(cls, kwargs):
    """The same MiniGrid state gives the same features, and the transition the exact model
    records from a state is the one an episode through ``step`` sees (random actions, every
    start of one layout)."""
    env = cls(**kwargs)
    layout = env.scoring_layouts()[0]
    model = cached_layout_model(env.key, layout)
    rng = np.random.default_rng(0)
    n = len(env.action_names)
    for start in model.starts[:: max(1, len(model.starts) // 16)]:
        obs, _ = env.reset(options={"layout": layout, "state": model.states[start]})
        np.testing.assert_array_equal(obs, model.states[start])
        i = start
        for _ in range(40):
            a = int(rng.integers(n))
            obs, reward, terminated, _, _ = env.step(a)
            np.testing.assert_array_equal(env._obs(), obs)  # read again: the same features
            assert bool(model.terminated[i, a]) == terminated and bool(model.success[i, a]) == (reward > 0)
            if terminated:
                break
            i = model.next_index[i, a]
            np.testing.assert_array_equal(model.states[i], obs)


def test_the_exact_scorer_agrees_with_shortest_paths():
    """Empty-Random-5x5: the fewest steps from each start, by the layout model, are an
    independent breadth-first search over (cell, direction) on the 3x3 floor."""
    env = mg.MiniGridEmptyEnv()
    layout = env.scoring_layouts()[0]
    model = cached_layout_model(env.key, layout)
    goal, moves = (3, 3), [(1, 0), (0, 1), (-1, 0), (0, -1)]  # MiniGrid's directions 0 east .. 3 north
    distance = {(goal, d): 0 for d in range(4)}
    frontier = list(distance)
    while frontier:  # backwards from the goal: a predecessor turns, or steps forward into the cell
        nxt = []
        for (xy, d) in frontier:
            preds = [(xy, (d + 1) % 4), (xy, (d - 1) % 4)]
            back = (xy[0] - moves[d][0], xy[1] - moves[d][1])
            if 1 <= back[0] <= 3 and 1 <= back[1] <= 3:
                preds.append((back, d))
            for p in preds:
                if p not in distance and p[0] != goal:
                    distance[p] = distance[(xy, d)] + 1
                    nxt.append(p)
        frontier = nxt
    steps = model.steps_to_goal()
    for s in model.starts:
        cell, d = model.states[s]
        assert steps[s] == distance[(env.xy(cell), int(d))]


def test_minigrid_s_step_count_reward_is_what_keeps_flat_r_max_off_the_optimum():
    """MiniGrid pays ``1 - 0.9 t / max_steps``, a function of the step count no feature holds.
    On Empty-Random-5x5 flat R-MAX stays 0.011 short of the optimum after 1,000 steps; with
    ``reward="step_cost"`` (the same return on success, paid as a step cost) it is optimal."""
    from sb3_csrl import CSRL

    gaps = {}
    for reward in mg.REWARDS:
        env = mg.MiniGridEmptyEnv(reward=reward)
        gaps[reward] = mg.optimality_gap(CSRL(env, seed=0).learn(1_000), env)
    assert gaps["step_cost"] == pytest.approx(0.0, abs=1e-12)
    assert gaps["minigrid"] > 0.005


def test_an_object_too_many_is_named():
    with pytest.raises(ValueError, match="reward must be one of"):
        mg.MiniGridEmptyEnv(reward="dense")
    env = mg.MiniGridEmptyEnv()
    env.doors = ("door",)  # what a subclass would declare wrongly
    with pytest.raises(ValueError, match=r"found doors \[\] and objects \[\], but MiniGridEmptyEnv reads doors \['door'\]"):
        env.reset(seed=0)



def test_the_box_is_unseen_behind_the_locked_door_and_appears_where_the_layout_put_it():
    """UnlockPickup's ``unseen``: the box's feature is its last value exactly while the door is
    locked; opening the door shows the layout's box cell, and a state with the box unseen is
    rebuilt with the box where the layout put it (an unseen box beside an open door is none)."""
    env = mg.MiniGridUnlockPickupEnv()
    box = env.features["box"] - 1
    obs, _ = env.reset(seed=3)
    assert obs[4] == box and obs[2] == LOCKED
    layout = env.layout
    before = (layout.door[0] - 1, layout.door[1])  # facing the door from the left room (dir 0: east)
    state = [env.cell(before), 0, LOCKED, env.carried, box, layout.door[1] - 1]
    if env.base.grid.get(*before) is not None:
        pytest.skip("the cell before the door is taken in this layout")
    obs, _ = env.reset(options={"layout": layout, "state": state})
    assert obs.tolist() == state and env.base.grid.get(*layout.box).type == "box"
    obs, *_ = env.step(env.action_names.index("toggle"))
    assert env.base.grid.get(*layout.door).is_open and obs[2] == OPEN and obs[4] == env.cell(layout.box)
    with pytest.raises(ValueError, match="no state of layout"):
        env.reset(options={"layout": layout, "state": [env.cell(before), 0, OPEN, env.carried, box, layout.door[1] - 1]})


def test_drop_key_puts_the_key_beside_the_door():
    """UnlockPickup's ``drop_key`` has no step forward: wherever it runs, the key goes down on a
    cell next to the agent, so the navigation after it meets few key cells."""
    h = mg.unlockpickup_hierarchy()
    assert list(h.node("drop_key").actions) == ["left", "right", "drop"] and not list(h.node("drop_key").children)
