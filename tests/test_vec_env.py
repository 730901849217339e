"""Several environments at once: every algorithm learns one model from a VecEnv of any
``n_envs`` (DummyVecEnv, SubprocVecEnv, ``make_vec_env``), each env with its own place in the
hierarchy, SB3's counting and rounding, and saves that resume with another number of envs.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.callbacks import BaseCallback, StopTrainingOnMaxEpisodes
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

import sb3_csrl
from conftest import assert_same_state, learned_state
from sb3_csrl import CSRL

ENV_ID = "CSRL/PickupPlace-v0"
ALGORITHMS = list(sb3_csrl.ALGORITHMS.values())


def vec(n_envs: int, seed: int = 0):
    return make_vec_env(ENV_ID, n_envs=n_envs, seed=seed)


class Transitions(BaseCallback):
    """Every env's transition of every VecEnv step, in env index order, as ``learn`` counted it."""

    def __init__(self) -> None:
        super().__init__()
        self.seen: list[tuple] = []
        self.n_envs: list[int] = []

    def _on_step(self) -> bool:
        self.n_envs.append(self.locals["n_envs"])
        for i, done in enumerate(self.locals["dones"]):
            info = self.locals["infos"][i]
            terminated = bool(done) and not info.get("TimeLimit.truncated", False)
            self.seen.append((self.locals["states"][i], int(self.locals["actions"][i]), float(self.locals["rewards"][i]),
                              self.locals["next_states"][i], terminated, bool(done)))
        return True


@pytest.mark.parametrize("n_envs", [1, 2, 4])
@pytest.mark.parametrize("cls", ALGORITHMS, ids=lambda cls: cls.__name__)
def test_learn_predict_save_load_continue(cls, n_envs, tmp_path):
    """The SB3 contract with ``n_envs`` envs: SB3's rounding of the budget, every env's episodes in
    ``ep_info_buffer``, a batch ``predict`` per env, a save that loads and continues exactly."""
    model = cls(vec(n_envs), seed=0).learn(2_001)
    assert model.n_envs == n_envs and model.num_timesteps == -(-2_001 // n_envs) * n_envs  # a multiple of n_envs
    assert model.core.steps == model.num_timesteps
    assert len(model.ep_info_buffer) == min(model._episode_num, 100)  # every env's Monitor episodes
    obs = model.get_env().reset()
    actions, _ = model.predict(obs, deterministic=True)
    assert actions.shape == (n_envs,) and all(model.action_space.contains(int(a)) for a in actions)
    model.save(tmp_path / "model.zip")
    loaded = cls.load(tmp_path / "model.zip", env=vec(n_envs, seed=5))
    assert_same_state(learned_state(loaded), learned_state(model))
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], actions)
    for m in (model, loaded):
        m.set_env(vec(n_envs, seed=5))
        m.learn(500, reset_num_timesteps=False)
    assert loaded.num_timesteps == model.num_timesteps
    assert_same_state(learned_state(loaded), learned_state(model))


@pytest.mark.parametrize("cls", ALGORITHMS, ids=lambda cls: cls.__name__)
def test_two_envs_learn_what_one_learner_counts_from_the_same_transitions(cls):
    """The model two envs learn is the one a single-env learner's model counts from their
    transitions, fed one by one in env index order: one shared model, no per-env counts."""
    recorder = Transitions()
    model = cls(vec(2), seed=0).learn(3_000, callback=recorder)
    assert set(recorder.n_envs) == {2} and len(recorder.seen) == 3_000
    single = cls(ENV_ID, seed=0)
    core = single.core
    for state, action, reward, next_state, terminated, done in recorder.seen:
        if isinstance(core, sb3_csrl.execution.CSRLCore):
            core.model.observe(state, action, reward, next_state, terminated)
        else:
            core.observe(state, action, reward, next_state, terminated, done)
    ours = {k: v for k, v in learned_state(model).items() if k.startswith("model")}
    theirs = {k: v for k, v in learned_state(single).items() if k.startswith("model")}
    assert ours and sorted(ours) == sorted(theirs)
    assert_same_state(ours, theirs)


def test_each_env_keeps_its_own_tasks_and_an_episode_end_clears_only_its_own():
    model = CSRL(vec(2), seed=0)
    core = model.core
    core.reset_tasks(2)
    start = [[0, 0, 0, 3], [99, 3, 0, 7]]  # env 0 next to the object, env 1 elsewhere
    core.act_all(start)
    stacks = [list(ex.stack) for ex in core.executions]
    assert all(stacks) and core.executions[0] is not core.executions[1]
    core.observe(start[0], 0, -1.0, start[0], True, True, 0)  # env 0's episode ends
    assert core.executions[0].stack == [] and core.executions[0].runs == []
    assert core.executions[1].stack == stacks[1] and core.executions[1].runs[0].duration == 0


def test_callbacks_see_n_envs_and_sb3s_episode_stop_counts_every_env():
    model = CSRL(vec(4), seed=0)
    stop = StopTrainingOnMaxEpisodes(max_episodes=2)  # SB3: 2 episodes per env, 8 in all
    recorder = Transitions()
    model.learn(100_000, callback=[recorder, stop])
    assert set(recorder.n_envs) == {4}
    assert model._episode_num >= 8 and model.num_timesteps < 100_000
    assert len(model.ep_info_buffer) == model._episode_num


def test_the_same_seed_and_n_envs_give_the_same_run_and_another_n_envs_another():
    def run(n_envs):
        model = CSRL(vec(n_envs, seed=3), seed=3).learn(4_000)
        return [(e["r"], e["l"]) for e in model.ep_info_buffer], learned_state(model)

    first, second, other = run(4), run(4), run(2)
    assert first[0] == second[0]
    assert_same_state(first[1], second[1])
    assert first[0] != other[0]


@pytest.mark.parametrize("cls", ALGORITHMS, ids=lambda cls: cls.__name__)
def test_resume_with_another_number_of_envs(cls, tmp_path):
    """Saved with 2 envs, continued with 4, then 1 (load and set_env): the counts carry on and the
    executions are rebuilt for the envs learning now."""
    model = cls(vec(2), seed=0).learn(1_000)
    model.save(tmp_path / "two.zip")
    counted = model.core.steps
    loaded = cls.load(tmp_path / "two.zip", env=vec(4, seed=1))
    assert loaded.n_envs == 4
    loaded.learn(400, reset_num_timesteps=False)
    assert loaded.num_timesteps == 1_400 and loaded.core.steps == counted + 400
    if hasattr(loaded.core, "executions"):
        assert len(loaded.core.executions) == 4
    loaded.set_env(gym.make(ENV_ID))  # SB3's set_env asserts the same count; ours takes any
    assert loaded.n_envs == 1 and loaded._last_obs is None
    loaded.learn(300, reset_num_timesteps=False)
    assert loaded.num_timesteps == 1_700
    if hasattr(loaded.core, "executions"):
        assert len(loaded.core.executions) == 1


def test_a_save_keeps_every_envs_running_tasks(tmp_path):
    model = CSRL(vec(3), seed=0).learn(1_500)
    stacks = [list(ex.stack) for ex in model.core.executions]
    model.save(tmp_path / "three.zip")
    loaded = CSRL.load(tmp_path / "three.zip", env=vec(3), force_reset=False, safe=False)
    assert [list(ex.stack) for ex in loaded.core.executions] == stacks
    assert [[r.start for r in ex.runs] for ex in loaded.core.executions] == [[r.start for r in ex.runs] for ex in model.core.executions]


def test_a_failed_vec_step_counts_nothing_of_any_env():
    class Breaks(gym.Wrapper):
        def __init__(self, env, at):
            super().__init__(env)
            self.at, self.steps = at, 0

        def step(self, action):
            self.steps += 1
            if self.steps == self.at:
                raise RuntimeError("the simulator crashed")
            return self.env.step(action)

    venv = DummyVecEnv([lambda: gym.make(ENV_ID), lambda: Breaks(gym.make(ENV_ID), 300)])
    model = CSRL(venv, seed=0)
    with pytest.raises(RuntimeError, match="crashed"):
        model.learn(2_000)
    assert model.num_timesteps == 2 * 299 and model.core.steps == 2 * 299  # env 0's step of that VecEnv step is not counted
    assert all(ex.stack == [] for ex in model.core.executions) and model._last_obs is None


def test_subproc_vec_env():
    """The id with its module (``sb3_csrl:``): SB3 starts the workers with forkserver, which
    imports nothing of ours, so the bare ``CSRL/...`` id is unknown there."""
    venv = make_vec_env(f"sb3_csrl:{ENV_ID}", n_envs=2, seed=0, vec_env_cls=SubprocVecEnv)
    try:
        model = CSRL(venv, seed=0).learn(1_000)
        assert model.num_timesteps == 1_000 and len(model.core.executions) == 2
    finally:
        venv.close()


def test_an_observation_outside_the_space_names_its_env():
    class Wrong(gym.ObservationWrapper):
        def observation(self, observation):
            observation = observation.copy()
            observation[1] = 9
            return observation

    venv = DummyVecEnv([lambda: gym.make(ENV_ID), lambda: Wrong(gym.make(ENV_ID))])
    venv.observation_space = gym.make(ENV_ID).observation_space
    model = CSRL(venv, seed=0)
    with pytest.raises(ValueError, match="observation of env 1: feature 'object' has value 9"):
        model.learn(100)
    assert model.core.steps == 0


RUN = """
import json, sys
from stable_baselines3.common.env_util import make_vec_env
import sb3_csrl
cls = sb3_csrl.ALGORITHMS[sys.argv[1]]
model = cls(make_vec_env("CSRL/PickupPlace-v0", n_envs=3, seed=4), seed=4).learn(1_500)
print(json.dumps([[e["r"], e["l"]] for e in model.ep_info_buffer] + [model.core.steps]))
"""


@pytest.mark.parametrize("algo", list(sb3_csrl.ALGORITHMS))
def test_the_same_seed_and_n_envs_give_the_same_run_in_another_process(algo):
    cls = sb3_csrl.ALGORITHMS[algo]
    model = cls(make_vec_env(ENV_ID, n_envs=3, seed=4), seed=4).learn(1_500)
    here = [[e["r"], e["l"]] for e in model.ep_info_buffer] + [model.core.steps]
    out = subprocess.run([sys.executable, "-c", RUN, algo], capture_output=True, text=True, check=True, env={**os.environ, "PYTHONHASHSEED": "123"})
    assert json.loads(out.stdout.strip().splitlines()[-1]) == json.loads(json.dumps(here))


def test_the_slow_simulator_benchmark_prints_its_rows(capsys):
    from sb3_csrl.benchmark.slow_sim import main

    assert main(["--steps", "200", "--n-envs", "1,2", "--sleep-ms", "1"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert "CPUs" in lines[0] and [line.split()[:2] for line in lines[2:]] == [["1", "200"], ["2", "200"]]


def test_evaluation_during_learning_with_several_envs_changes_nothing_learned():
    from stable_baselines3.common.callbacks import EvalCallback
    from stable_baselines3.common.monitor import Monitor

    plain = CSRL(vec(2), seed=0).learn(3_000)
    evaluated = CSRL(vec(2), seed=0)
    evaluated.learn(3_000, callback=EvalCallback(Monitor(gym.make(ENV_ID)), eval_freq=250, n_eval_episodes=1, verbose=0))
    assert [e["r"] for e in plain.ep_info_buffer] == [e["r"] for e in evaluated.ep_info_buffer]
    assert_same_state(learned_state(plain), learned_state(evaluated))


def test_one_envs_learning_does_not_hide_another_envs_stuck_task():
    """The stuck watch counts each env's own progress: env 0 keeps learning new pairs of the
    corridor task, while env 1 has learned that both moves leave cell 0 where it is (a slip
    sampled once), so its model sees no way to the goal nor to an unknown pair. Env 1's
    threshold is raised after ``stuck_patience`` of its own steps, as if it ran alone."""
    from sb3_csrl import Hierarchy, Task
    from sb3_csrl.execution import CSRLCore

    h = Hierarchy({"cell": 32}, ["left", "right"], [Task("go", ["cell"], ["left", "right"], goal={"cell": 31})], root=["go"], r_max=1.0)
    core = CSRLCore(h, m=1, gamma=0.95, r_max=1.0, stuck_patience=5)
    core.reset_tasks(2)
    raised_at = None
    for t in range(20):
        core.act_all([[t + 1], [0]])
        core.observe([t + 1], 1, -1.0, [t + 2], False, False, 0)  # env 0: a new cell every step
        core.observe([0], t % 2, -1.0, [0], False, False, 1)  # env 1: both moves stay at cell 0
        if raised_at is None and core.threshold_raises:
            raised_at = t
    assert raised_at is not None and raised_at <= 8


def test_another_env_reaching_the_frontier_first_is_not_being_stuck():
    """Env 1 walks the corridor's known cells towards its frontier while env 0 makes every new
    pair known first: env 1's own steps learn nothing, but its model sees a way on, so no
    threshold is raised."""
    from sb3_csrl import Hierarchy, Task
    from sb3_csrl.execution import CSRLCore

    h = Hierarchy({"cell": 64}, ["left", "right"], [Task("go", ["cell"], ["left", "right"], goal={"cell": 63})], root=["go"], r_max=1.0)
    core = CSRLCore(h, m=1, gamma=0.95, r_max=1.0, stuck_patience=5)
    core.reset_tasks(2)
    for t in range(30):
        core.act_all([[t + 2], [t]])
        core.observe([t + 2], 1, -1.0, [t + 3], False, False, 0)  # env 0: ahead, a new pair every step
        core.observe([t], 1, -1.0, [t + 1], False, False, 1)  # env 1: pairs env 0 made known already
    assert core.threshold_raises == 0


def test_the_lean_dummy_vec_env_returns_what_sb3s_returns_as_copies():
    """A plain env is wrapped in ``LeanDummyVecEnv``: the same steps as SB3's DummyVecEnv, its
    results copied one level deep (observations, info dicts, the terminal observation)."""
    from stable_baselines3.common.monitor import Monitor

    from sb3_csrl.common import LeanDummyVecEnv

    assert isinstance(CSRL(ENV_ID).get_env(), LeanDummyVecEnv)
    ours, sb3 = (cls([lambda: Monitor(gym.make(ENV_ID))]) for cls in (LeanDummyVecEnv, DummyVecEnv))
    for env in (ours, sb3):
        env.seed(3)
    first = [env.reset() for env in (ours, sb3)]
    np.testing.assert_array_equal(*first)
    actions = np.random.default_rng(0).integers(6, size=(3_000, 1))
    ended = 0
    for action in actions:
        (o1, r1, d1, i1), (o2, r2, d2, i2) = ours.step(action), sb3.step(action)
        np.testing.assert_array_equal(o1, o2)
        assert r1 == r2 and d1 == d2 and i1[0].keys() == i2[0].keys()
        assert o1 is not ours.buf_obs[None] and i1[0] is not ours.buf_infos[0]
        if d1[0]:
            assert i1[0]["terminal_observation"] is not ours.buf_infos[0]["terminal_observation"]
            np.testing.assert_array_equal(i1[0]["terminal_observation"], i2[0]["terminal_observation"])
            ended += 1
    assert ended  # episodes ended, and their terminal observations agreed
