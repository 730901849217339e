"""A third-party key-door-goal gridworld: MiniGrid's DoorKey through a symbolic-state wrapper
(:mod:`minigrid_doorkey`), rewards only at the goal. CSRL with a get key / open door / reach
goal hierarchy against flat R-MAX on the same env, both scored on the exact model from every
start; and the deployment policy against the exploring one.
"""

from __future__ import annotations

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from stable_baselines3.common.callbacks import BaseCallback

from minigrid_doorkey import DoorKeyFeatures, doorkey_hierarchy
from sb3_csrl import CSRL, HierarchyWrapper

ENV_ID = "MiniGrid-DoorKey-6x6-v0"


@pytest.fixture(scope="module")
def exact():
    return DoorKeyFeatures(ENV_ID).exact_model()


class OptimalFromEveryStart(BaseCallback):
    """The first step (every ``every``) at which each policy is optimal from every start; stops
    learning once both are."""

    def __init__(self, exact, every: int = 50) -> None:
        super().__init__()
        self.exact, self.every, self.at = exact, every, {}
        self.optimal = exact.optimal_values()[exact.initial_states]
        self.states = exact.features(np.arange(exact.n_states))

    def _on_step(self) -> bool:
        if self.num_timesteps % self.every == 0:
            for name, deterministic in (("deployed", True), ("exploring", False)):
                if name not in self.at and np.allclose(self.exact.evaluate(self.model.predict(self.states, deterministic=deterministic)[0]), self.optimal):
                    self.at[name] = self.num_timesteps
        return len(self.at) < 2


def learn(mode: str, seed: int, steps: int, exact, every: int = 50) -> dict[str, int]:
    env = DoorKeyFeatures(ENV_ID)
    if mode == "flat":
        model = CSRL(env, r_max=1.0, seed=seed)  # no hierarchy: R-MAX over the same features
    else:
        model = CSRL(HierarchyWrapper(env, doorkey_hierarchy(env)), seed=seed, goal_directed=mode == "csrl")
    check = OptimalFromEveryStart(exact, every)
    model.learn(steps, callback=check)
    return check.at


def test_the_wrapper_is_a_gymnasium_env(exact):
    env = DoorKeyFeatures(ENV_ID)
    check_env(env, skip_render_check=True)
    assert len(exact.initial_states) == 4 * len(env.starts)
    assert exact.optimal_values()[exact.initial_states].max() < 0  # the goal is reachable from every start
    HierarchyWrapper(env, doorkey_hierarchy(env))  # the hierarchy agrees with the spaces


@pytest.mark.slow
def test_the_hierarchy_solves_doorkey_from_every_start(exact):
    """CSRL with the hierarchy: the deployment and the exploring policy are optimal from every
    start within 3,000 steps (both about 550 on seeds 0-2); without goal-directed ties (the
    paper's planning), get_key acts arbitrarily and neither is in 3,000 steps."""
    at = learn("csrl", seed=0, steps=3_000, exact=exact, every=100)
    assert at.get("deployed", np.inf) <= 3_000 and at.get("exploring", np.inf) <= 3_000
    assert learn("paper", seed=0, steps=3_000, exact=exact, every=100) == {}


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_hierarchy_needs_fewer_steps_than_flat_rmax(seed, exact):
    """Steps until optimal from every start (at a resolution of 50): CSRL with the hierarchy
    against flat R-MAX on the same features, for each policy; flat R-MAX's exploring policy
    may not be optimal within the budget at all (it still explores, e.g. closing the door
    behind it)."""
    budget = 20_000
    csrl, flat = learn("csrl", seed, budget, exact), learn("flat", seed, budget, exact)
    print(f"seed {seed}: CSRL {csrl}, flat R-MAX {flat}")
    for name in ("deployed", "exploring"):
        assert csrl[name] < flat.get(name, budget + 1)


def test_the_deployment_policy_earns_at_least_what_flat_rmax_explores_with(exact):
    """Flat R-MAX after 600 steps, while it still explores: over every start the deployment
    policy returns at least as much as the exploring one."""
    env = DoorKeyFeatures(ENV_ID)
    model = CSRL(env, r_max=1.0, seed=0).learn(600)
    states = exact.features(np.arange(exact.n_states))
    deployed = exact.evaluate(model.predict(states, deterministic=True)[0])
    exploring = exact.evaluate(model.predict(states, deterministic=False)[0])
    assert np.all(deployed >= exploring) and deployed.mean() > exploring.mean()
