"""``predict`` is a pure query: it always returns an action and never changes what is learned.

The same seed gives the same learning with or without evaluation (SB3's ``EvalCallback``),
with or without checkpoints (``CheckpointCallback``), and with a callback that queries
``predict`` on states of its own, for every algorithm.
"""

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.callbacks import BaseCallback, CheckpointCallback, EvalCallback
from stable_baselines3.common.monitor import Monitor

import sb3_csrl  # noqa: F401  (registers the environments)
from conftest import learned_state
from sb3_csrl import CSRL, RMAXQ, FactoredEpsilonGreedy, FactoredRMAX


class Trace(BaseCallback):
    """Every step's action and reward, as learning produced them."""

    def __init__(self) -> None:
        super().__init__()
        self.steps: list[tuple[int, float]] = []

    def _on_step(self) -> bool:
        self.steps.append((int(self.locals["actions"][0]), float(self.locals["rewards"][0])))
        return True


class Query(BaseCallback):
    """Calls ``predict`` on a batch of states every ``every`` steps (what evaluation does)."""

    def __init__(self, states: np.ndarray, every: int) -> None:
        super().__init__()
        self.states, self.every = states, every
        self.answers: list[np.ndarray] = []

    def _on_step(self) -> bool:
        if self.n_calls % self.every == 0:  # the deployment policy, and the exploring one
            self.answers.append(self.model.predict(self.states, deterministic=(self.n_calls // self.every) % 2 == 0)[0])
        return True


def sample_states(env_id: str, n: int, seed: int = 0) -> np.ndarray:
    env = gym.make(env_id)
    return np.stack([env.reset(seed=seed + i)[0] for i in range(n)])


def evaluation(env_id: str, every: int, tmp_path) -> list[BaseCallback]:
    eval_env = Monitor(gym.wrappers.TimeLimit(gym.make(env_id).unwrapped, max_episode_steps=60))
    return [
        EvalCallback(eval_env, eval_freq=every, n_eval_episodes=2, deterministic=True, verbose=0),
        CheckpointCallback(save_freq=every, save_path=str(tmp_path)),
        Query(sample_states(env_id, 10), every // 3),
    ]


CASES = {
    "csrl_two_objects": (CSRL, "CSRL/PickupPlace2-v0", {"gamma": 0.999}, 6_000, 1_000),
    "csrl_household": (CSRL, "CSRL/Household-v0", {}, 4_000, 1_000),
    "csrl_random_selection": (CSRL, "CSRL/PickupPlace2-v0", {"task_selection": "random"}, 4_000, 1_000),
    "smdp_rmax": (CSRL, "CSRL/PickupPlace2-v0", {"task_selection": "smdp_rmax"}, 4_000, 1_000),
    "factored_rmax": (FactoredRMAX, "CSRL/PickupPlace-v0", {}, 4_000, 1_000),
    "factored_epsilon_greedy": (FactoredEpsilonGreedy, "CSRL/PickupPlace-v0", {}, 4_000, 1_000),
    "multi_frmax": (FactoredRMAX, "CSRL/Household-v0", {"task_selection": "fixed_order", "composite_planning": "flat"}, 2_000, 1_000),
    "rmaxq": (RMAXQ, "CSRL/PickupPlace-v0", {}, 2_000, 1_000),
    "csrl_parent_learning": (CSRL, "CSRL/PickupPlace-v0", {"parent_learning": True}, 8_000, 1_000),
    "csrl_parent_learning_household": (CSRL, "CSRL/Household-v0", {"parent_learning": True}, 8_000, 2_000),
}


SLOW_CASES = {"csrl_parent_learning_household"}  # 33 s; parent learning by default on PickupPlace, the household by csrl_household


@pytest.mark.parametrize("case", [pytest.param(c, marks=[pytest.mark.slow] if c in SLOW_CASES else []) for c in CASES])
def test_evaluation_does_not_change_learning(case, tmp_path):
    cls, env_id, kwargs, steps, every = CASES[case]
    if case == "multi_frmax":
        from csrl_envs.household import fixed_room_order

        kwargs = {**kwargs, "task_order": fixed_room_order}
    runs = []
    callbacks = evaluation(env_id, every, tmp_path)
    for extra in ([], callbacks):
        trace = Trace()
        model = cls(env_id, seed=3, **kwargs).learn(steps, callback=[trace, *extra])
        runs.append((trace.steps, learned_state(model)))
    (plain, plain_state), (evaluated, evaluated_state) = runs
    assert np.isfinite(callbacks[0].last_mean_reward) and callbacks[2].answers  # the queries did run
    assert len(plain) == len(evaluated) == steps
    assert plain == evaluated  # every action and reward alike
    assert plain_state.keys() == evaluated_state.keys()
    for key in plain_state:
        np.testing.assert_array_equal(plain_state[key], evaluated_state[key], err_msg=key)


def test_queries_leave_the_learner_as_it_was():
    """Many predictions in the middle of learning (pending re-plans, cached SMDPs, a running
    task) leave every learned array, the task stack and the watch exactly as they were."""
    model = CSRL("CSRL/PickupPlace2-v0", seed=0, gamma=0.999).learn(3_000)
    core = model.core
    before = learned_state(model)
    watch = [(ex.watch_leaf, ex.watch_step, ex.watch_changes, list(ex.stack)) for ex in core.executions]
    rng_state = core.rng.bit_generator.state
    cached = {name: (sel.simulations, sel.constructions, len(sel.cache), dict(sel.cache.values), sel.cache.drops) for name, sel in core.selections.items()}
    pending = {name: node.dirty for name, node in core.nodes.items()}
    figures = core.stats()  # what TensorBoard shows as training work (csrl/...)
    for deterministic in (True, False):
        actions = model.predict(sample_states("CSRL/PickupPlace2-v0", 50), deterministic=deterministic)[0]
        assert actions.shape == (50,)
    for key, value in learned_state(model).items():
        np.testing.assert_array_equal(value, before[key], err_msg=key)
    assert [(ex.watch_leaf, ex.watch_step, ex.watch_changes, list(ex.stack)) for ex in core.executions] == watch
    assert core.rng.bit_generator.state == rng_state
    assert {name: (sel.simulations, sel.constructions, len(sel.cache), dict(sel.cache.values), sel.cache.drops) for name, sel in core.selections.items()} == cached
    assert {name: node.dirty for name, node in core.nodes.items()} == pending
    assert core.stats() == figures  # evaluation is not counted as training work


def test_predict_answers_where_no_task_can_start():
    """Every chore done: no root task can start. ``predict`` returns the documented default
    for that row and the greedy action for the others in the same batch."""
    env = gym.make("CSRL/Household-v0")
    model = CSRL(env, seed=0)
    start = env.reset(seed=0)[0]
    done = start.copy()
    flags = [i for i, name in enumerate(model.hierarchy.feature_names) if name not in ("cell", "orientation")]
    done[flags] = 1
    from sb3_csrl.execution import NO_TASK_ACTION

    actions = model.predict(np.stack([start, done, start]), deterministic=True)[0]
    assert actions[1] == NO_TASK_ACTION
    assert actions[0] == actions[2] == model.predict(start, deterministic=True)[0]
    assert model.predict(done, deterministic=True)[0] == NO_TASK_ACTION


def _learner_tables(core) -> dict:
    """Copies of every parent's learner-side tables built over the state index: the row table
    (keys, rows, sizes, the index generation it was built on), the warm-start values by id,
    and the index's ids and masks as they stand."""
    out = {}
    for name, sel in core.selections.items():
        rows, index, values = sel.cache.rows, sel.states, sel.cache.values
        n = len(index)
        out[name] = {
            **{f"rows.{k}": np.array(v, copy=True) for k, v in rows.arrays._asdict().items()},
            "rows.generation": rows.generation, "rows.index": rows.index is index,
            "values": dict(values), "index.generation": index.generation,
            "index.digits": index.arrays.digits[:n].copy(), "index.masked": index.masked,
            "index.applicable": index.applicable[: index.masked].copy(), "index.finished": index.finished[: index.masked].copy(),
        }
    return out


@pytest.mark.parametrize("env_id, steps", [("CSRL/PickupPlace2-v0", 3_000), ("CSRL/Household-v0", 4_000)])
def test_queries_leave_the_learners_row_tables_and_state_ids_as_they_were(env_id, steps):
    """``predict`` builds its SMDPs through its overlay's own row table: the learner's row table,
    its warm-start values and the ids and masks the state index had already given stay exactly
    as they were (the index may only grow: queries share it as a pure memo)."""
    model = CSRL(env_id, seed=0).learn(steps)
    core = model.core
    before = _learner_tables(core)
    assert any(len(t["values"]) for t in before.values())  # the learner has solved SMDPs
    for deterministic in (True, False):
        model.predict(sample_states(env_id, 50, seed=100), deterministic=deterministic)
    assert any(len(sel.cache._overlay.rows.arrays.sizes) and sel.cache._overlay.rows.arrays.sizes[0] > 0
               for sel in core.selections.values() if sel.cache._overlay is not None)  # the queries did read rows
    after = _learner_tables(core)
    for name, tables in before.items():
        for key, value in tables.items():
            got = after[name][key]
            if key in ("index.digits", "index.applicable", "index.finished"):
                got = got[: len(value)]  # what the index had; it may have grown
            elif key == "index.masked":
                assert got >= value, key
                continue
            if isinstance(value, np.ndarray):
                np.testing.assert_array_equal(got, value, err_msg=f"{name}: {key}")
            else:
                assert got == value, f"{name}: {key}"
