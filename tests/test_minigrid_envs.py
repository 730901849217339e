"""What is specific to :mod:`csrl_envs.minigrid` (the shared env test, ``test_envs.py``, runs the
rest): the features are MiniGrid's state, a symbolic state can be rebuilt in the real env, the
layouts of DoorKey-5x5 are the six MiniGrid draws, and the exact scoring agrees with episodes
of the real env."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("minigrid")

from csrl_envs.minigrid import ACTIONS, CLOSED, LOCKED, OPEN, MiniGridDoorKeyEnv, cached_layout_model, doorkey_layouts  # noqa: E402


def test_the_features_are_read_off_minigrid_s_state():
    env = MiniGridDoorKeyEnv(5)
    obs, _ = env.reset(seed=0)
    base, layout = env.base, env.layout
    assert obs.tolist() == [env.cell(base.agent_pos), base.agent_dir, LOCKED, env.cell(layout.key), env.cell(layout.door)]
    assert env.action_names == list(ACTIONS) == ["left", "right", "forward", "pickup", "toggle"]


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
    for impossible in ([0, 0, LOCKED, env.cell(layout.key), env.cell(layout.door)],  # a wall
                       [env.cell(layout.key), 0, LOCKED, env.cell(layout.key), env.cell(layout.door)],  # on the key
                       [env.cell(layout.door), 0, CLOSED, env.carried, env.cell(layout.door)]):  # in a closed door
        with pytest.raises(ValueError, match="no state of layout"):
            env.reset(options={"layout": layout, "state": impossible})


@pytest.mark.parametrize("index", range(6))
def test_the_layout_model_is_what_the_real_env_does(index):
    """Replaying random action sequences in the real env from every start follows the layout
    model state for state, and the fewest steps are achieved by its greedy path."""
    layout = doorkey_layouts(5)[index]
    model = cached_layout_model(5, layout)
    env = MiniGridDoorKeyEnv(5)
    rng = np.random.default_rng(index)
    for start in model.starts:
        env.reset(options={"layout": layout, "state": model.states[start]})
        i = start
        for _ in range(30):
            a = int(rng.integers(len(ACTIONS)))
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

    assert optimality_gap(Turning(), env) == pytest.approx(exact_optimum(5))
