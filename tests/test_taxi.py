"""A user attaches a Get/Put hierarchy to gymnasium's own Taxi-v4 and CSRL solves it."""

import gymnasium as gym
import numpy as np
import pytest

from conftest import trained_csrl
from sb3_csrl import Fragment, Hierarchy, HierarchyError, HierarchyWrapper, Task

# --- user code, as in the README --------------------------------------------------------


def decode_taxi(obs: int) -> tuple[int, int, int, int]:
    """Taxi-v4's integer state -> (taxi cell, passenger landmark, in taxi, destination)."""
    taxi, passenger, destination = obs // 20, (obs // 4) % 5, obs % 4
    in_taxi = int(passenger == 4)
    return taxi, 0 if in_taxi else passenger, in_taxi, destination


TAXI_HIERARCHY = Hierarchy(
    features={"taxi": 25, "passenger": 4, "in_taxi": 2, "destination": 4},
    actions=["south", "north", "east", "west", "pickup", "dropoff"],
    nodes=[
        Task("get", ["taxi", "passenger", "in_taxi"], ["pickup"], input={"in_taxi": 0}, goal={"in_taxi": 1}, children=["navigate"]),
        Task("put", ["taxi", "in_taxi", "destination"], ["dropoff"], input={"in_taxi": 1}, goal={"in_taxi": 0}, children=["navigate"]),
        Fragment("navigate", ["taxi", "in_taxi"], ["south", "north", "east", "west"]),
    ],
    root=["get", "put"],
    r_max=20.0,
)


def make_taxi() -> gym.Env:
    return HierarchyWrapper(gym.make("Taxi-v4"), TAXI_HIERARCHY, decoder=decode_taxi)


# ------------------------------------------------------------------------------------------


def taxi_tables():
    """Taxi-v4's exact model as next-state, reward and termination tables over its 500 states."""
    P = gym.make("Taxi-v4").unwrapped.P
    nxt = np.zeros((500, 6), dtype=np.int64)
    rew = np.zeros((500, 6))
    term = np.zeros((500, 6), dtype=bool)
    for s in range(500):
        for a in range(6):
            ((_, s2, r, t),) = P[s][a]
            nxt[s, a], rew[s, a], term[s, a] = s2, r, t
    return nxt, rew, term


def rollout_returns(policy: np.ndarray, nxt, rew, term, starts, horizon=200) -> np.ndarray:
    returns = np.zeros(len(starts))
    states, alive = starts.copy(), np.arange(len(starts))
    for _ in range(horizon):
        a = policy[states]
        returns[alive] += rew[states, a]
        keep = ~term[states, a]
        states, alive = nxt[states, a][keep], alive[keep]
        if len(alive) == 0:
            break
    return returns


def test_wrapper_turns_the_discrete_observation_into_features():
    env = make_taxi()
    assert isinstance(env.observation_space, gym.spaces.MultiDiscrete)
    assert env.metadata["csrl_hierarchy"] is TAXI_HIERARCHY
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs)


def test_discrete_taxi_without_decoder_is_refused():
    with pytest.raises(HierarchyError, match="decoder"):
        HierarchyWrapper(gym.make("Taxi-v4"), TAXI_HIERARCHY)


def test_csrl_learns_the_optimal_taxi_policy():
    """The exploring policy from every start; the run (the packaged wrapper, which is this
    hierarchy: test below) is shared with the tests that check the deployment policy."""
    model = trained_csrl("Taxi-v4", 15_000)
    nxt, rew, term = taxi_tables()
    starts = np.flatnonzero(gym.make("Taxi-v4").unwrapped.initial_state_distrib > 0)
    features = np.array([decode_taxi(s) for s in range(500)])
    greedy = model.predict(features)[0]
    # The optimal values of Taxi-v4 by value iteration on its exact model (undiscounted).
    values = np.zeros(500)
    for _ in range(200):
        values = (rew + np.where(term, 0.0, values[nxt])).max(axis=1)
    achieved = rollout_returns(greedy, nxt, rew, term, starts)
    np.testing.assert_allclose(achieved, values[starts])


def test_the_packaged_taxi_hierarchy_is_the_readme_s():
    """``csrl_envs.taxi.TaxiHierarchy`` (what the rl-zoo configs use) wraps Taxi as above."""
    from csrl_envs.taxi import TaxiHierarchy, taxi_hierarchy

    assert taxi_hierarchy().to_dict() == TAXI_HIERARCHY.to_dict()
    packaged, ours = TaxiHierarchy(gym.make("Taxi-v4")), make_taxi()
    for seed in range(5):
        np.testing.assert_array_equal(packaged.reset(seed=seed)[0], ours.reset(seed=seed)[0])
