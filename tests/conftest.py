"""Helpers shared by the test modules."""

from __future__ import annotations

import functools
import gc
import os

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv


def _resident_bytes() -> int:
    """This process's resident memory (Linux's /proc; 0 elsewhere)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except OSError:
        return 0


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Run the slow learning tests first (each group in its collected order). With xdist
    handing out one test at a time (``--maxschedchunk 1``, the Makefile's), the two workers
    then share the long tests and finish together on short ones; in collection order, a
    five-minute test that started late was the whole suite's tail."""
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)


@pytest.fixture(autouse=True)
def _free_cyclic_models():
    """After a test that left its worker large, free the models it built. A model is a reference
    cycle (SB3's algorithms are too: model, env, logger, callbacks), so its arrays wait for
    Python's cycle collector, which counts objects, not bytes: a few tests of the big MiniGrid
    envs in a row grew one pytest worker to 17 GB and the kernel killed it."""
    yield
    if _resident_bytes() > 2 * 1024**3:
        gc.collect()


class StopAfter(BaseCallback):
    """Counts its calls and stops training at the ``n``-th."""

    def __init__(self, n: int) -> None:
        super().__init__()
        self.n, self.calls = n, 0

    def _on_step(self) -> bool:
        self.calls += 1
        return self.calls < self.n


def learned_state(model) -> dict[str, np.ndarray]:
    """Everything the model's learner saves, as numpy arrays (a snapshot)."""
    return {k: v.numpy().copy() for k, v in model.core.state_dict().items()}


def assert_same_state(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> None:
    assert a.keys() == b.keys()
    for key in a:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)


def continue_on_a_fresh_env(model, env_id: str, steps: int, seed: int = 11):
    """Give ``model`` a new seeded env and learn ``steps`` more steps; the episode rewards."""
    venv = DummyVecEnv([lambda: Monitor(gym.make(env_id))])
    venv.seed(seed)
    model.set_env(venv)
    model.learn(steps, reset_num_timesteps=False)
    return venv.env_method("get_episode_rewards")


@functools.lru_cache(maxsize=None)
def trained_csrl(env_id: str, steps: int, seed: int = 0):
    """CSRL with its defaults trained ``steps`` steps on a bundled env, made as its registry
    entry makes it (``Taxi-v4``: with the README's hierarchy). Memoized per test process, so
    tests that only query the model (``predict`` is pure) share one run; a test that trains
    further or changes the model must train its own."""
    from csrl_envs import bundled_env
    from sb3_csrl import CSRL

    return CSRL(bundled_env(env_id).make(), seed=seed).learn(steps)
