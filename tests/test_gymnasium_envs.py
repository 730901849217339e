"""Conformance on gymnasium's own discrete environments, with hierarchies a user writes from
the README: the greedy policy's exact value from the start distribution, computed on the
environment's true model (``env.unwrapped.P``), against the optimum by value iteration.

Taxi-v4 with the README's hierarchy (more in ``test_taxi.py``), CliffWalking-v1 (rewards all negative:
R-MAX's optimism must still hold), a slippery grid of our own whose slips can end the
episode in a hole (termination that depends on the outcome), and the flat default.
"""

import gymnasium as gym
import numpy as np
import pytest

from conftest import trained_csrl
from csrl_envs import TabularMDP
from sb3_csrl import CSRL, Hierarchy, HierarchyWrapper, Task

GAMMA = 0.99
MOVES = ["left", "down", "right", "up"]  # FrozenLake's action order


def greedy_start_value(model: CSRL, env: gym.Env, decode) -> tuple[float, float]:
    """(greedy policy's exact start value, optimal start value) on the env's true model."""
    mdp = TabularMDP.from_toy_text(env)
    n = env.unwrapped.observation_space.n
    policy = model.predict(np.array([decode(s) for s in range(n)]), deterministic=True)[0]
    return mdp.start_value(mdp.policy_values(policy, GAMMA)), mdp.start_value(mdp.optimal_values(GAMMA))


# -- Taxi-v4, with the README's hierarchy ------------------------------------------------------


def test_taxi_start_value_is_optimal():
    from test_taxi import decode_taxi, make_taxi

    env = make_taxi()
    model = trained_csrl("Taxi-v4", 15_000)  # gamma 0.99, the default; the packaged wrapper is this hierarchy (test_taxi.py)
    assert model.gamma == GAMMA
    achieved, optimal = greedy_start_value(model, env, decode_taxi)
    assert achieved == pytest.approx(optimal, abs=1e-6)


# -- CliffWalking-v1 ---------------------------------------------------------------------------


def decode_cliff(obs: int) -> tuple[int, int]:
    return divmod(int(obs), 12)  # (row, col)


CLIFF_HIERARCHY = Hierarchy(
    features={"row": 4, "col": 12},
    actions=["up", "right", "down", "left"],
    nodes=[Task("cross", ["row", "col"], ["up", "right", "down", "left"], goal={"row": 3, "col": 11})],
    root=["cross"],
    r_max=-1.0,  # every step costs 1 (100 off the cliff): the largest reward is negative
)


def test_cliff_walking_is_solved_with_negative_rewards():
    env = HierarchyWrapper(gym.make("CliffWalking-v1"), CLIFF_HIERARCHY, decoder=decode_cliff)
    model = CSRL(env, gamma=GAMMA, seed=0).learn(3_000)
    achieved, optimal = greedy_start_value(model, env, decode_cliff)
    assert achieved == pytest.approx(optimal, abs=1e-6)


# -- a slippery grid whose slips can end the episode ---------------------------------------------

GRID = ["SFFH", "FFFF", "HFHF", "FFFG"]  # H: a hole (the episode ends there, reward 0); G: +1


def decode_grid(obs: int) -> tuple[int, int]:
    return divmod(int(obs), 4)


GRID_HIERARCHY = Hierarchy(
    features={"row": 4, "col": 4},
    actions=MOVES,
    nodes=[Task("reach", ["row", "col"], MOVES, goal={"row": 3, "col": 3})],
    root=["reach"],
    r_max=1.0,
)


def make_grid() -> gym.Env:
    return HierarchyWrapper(gym.make("FrozenLake-v1", desc=GRID, is_slippery=True), GRID_HIERARCHY, decoder=decode_grid)


@pytest.mark.parametrize("seed", [0, 1])
def test_slippery_grid_with_holes_is_solved(seed):
    env = make_grid()
    model = CSRL(env, m=10, gamma=GAMMA, seed=seed).learn(20_000)
    achieved, optimal = greedy_start_value(model, env, decode_grid)
    assert achieved == pytest.approx(optimal, rel=1e-6)
    # a hole ends the episode: no value flows from it (it was never acted from, so it would
    # be the fictitious state's v_max), on any known pair, though slips into holes were seen
    node = model.core.nodes["reach"]
    holes = [r * 4 + c for r, row in enumerate(GRID) for c, cell in enumerate(row) if cell == "H"]
    assert np.all(node.values[holes] == node.v_max)
    into_holes = np.isin(node.nxt, holes) & node.known[:, :, None]
    assert np.all(node.prob[into_holes] == 0.0)
    going_on = node.prob.sum(axis=2)[node.known]  # a known pair's mass is P(the episode goes on)
    assert going_on.min() < 0.9 and going_on.max() == pytest.approx(1.0)


def test_flat_default_on_frozen_lake():
    """No hierarchy at all: ``CSRL(env, r_max=...)`` is R-MAX over the one feature."""
    env = gym.make("FrozenLake-v1", desc=GRID, is_slippery=True)
    model = CSRL(env, m=10, gamma=GAMMA, r_max=1.0, seed=0).learn(20_000)
    mdp = TabularMDP.from_toy_text(env)
    policy = model.predict(np.arange(16), deterministic=True)[0]
    assert mdp.start_value(mdp.policy_values(policy, GAMMA)) == pytest.approx(mdp.start_value(mdp.optimal_values(GAMMA)), rel=1e-6)


@pytest.mark.slow
def test_frozen_lake_8x8_within_ten_percent():
    """The issue's target on one seed (``csrl-benchmark-toytext`` runs five): m=20, 200,000 steps."""
    env = gym.make("FrozenLake8x8-v1")
    model = CSRL(env, m=20, gamma=GAMMA, r_max=1.0, seed=0).learn(200_000)
    mdp = TabularMDP.from_toy_text(env)
    policy = model.predict(np.arange(64), deterministic=True)[0]
    assert mdp.start_value(mdp.policy_values(policy, GAMMA)) >= 0.9 * mdp.start_value(mdp.optimal_values(GAMMA))
