"""gymnasium's Taxi-v4 (Dietterich's taxi, the MAXQ paper's own example), ready for CSRL and its baselines.

- :class:`TaxiHierarchy` gives Taxi the README's Get/Put hierarchy (features taxi cell,
  passenger landmark, in taxi, destination), its true DBN (for Factored R-MAX) and, through
  the same features, nothing for R-MAXQ: use it with ``CSRL``, ``FactoredRMAX``,
  ``FactoredEpsilonGreedy``, DQN and PPO (rl-zoo: ``env_wrapper: csrl_envs.taxi.TaxiHierarchy``).
- :class:`TaxiFeatures` factors Taxi's ``Discrete(500)`` observation into the features of
  ``TaxiEnv.encode`` and carries Dietterich's MAXQ hierarchy (:func:`taxi_maxq_hierarchy`) in
  ``env.metadata["csrl_maxq_hierarchy"]``, where :class:`sb3_csrl.RMAXQ` finds it.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sb3_csrl.errors import HierarchyError
from sb3_csrl.hierarchy import Fragment, Hierarchy, Task
from sb3_csrl.maxq import MaxQHierarchy, MaxQTask
from sb3_csrl.wrappers import MAXQ_METADATA_KEY, HierarchyWrapper

#: Taxi-v4's landmarks in its index order: letter and (row, col).
TAXI_LANDMARKS = [("R", (0, 0)), ("G", (0, 4)), ("Y", (4, 0)), ("B", (4, 3))]
TAXI_FEATURES = {"row": 5, "col": 5, "passenger": 5, "destination": 4}  # passenger 4: in the taxi
TAXI_ACTIONS = ["south", "north", "east", "west", "pickup", "dropoff"]


class TaxiFeatures(gym.ObservationWrapper, gym.utils.RecordConstructorArgs):
    """Taxi-v4 with its ``Discrete(500)`` state decoded into ``MultiDiscrete([5, 5, 5, 4])``,
    carrying its MAXQ hierarchy.

    Features: taxi row, taxi column, passenger location (0..3 a landmark, 4 in the taxi),
    destination (0..3), the factors of ``TaxiEnv.encode``.
    """

    def __init__(self, env: gym.Env) -> None:
        gym.utils.RecordConstructorArgs.__init__(self)  # env.spec can re-make it (check_env, gym.make(env.spec))
        gym.ObservationWrapper.__init__(self, env)
        if not (isinstance(env.observation_space, spaces.Discrete) and int(env.observation_space.n) == 500):
            raise HierarchyError(f"TaxiFeatures wraps Taxi-v4 (Discrete(500)); this env observes {env.observation_space}")
        self.observation_space = spaces.MultiDiscrete(list(TAXI_FEATURES.values()), dtype=np.int64)
        self.metadata = {**env.metadata, MAXQ_METADATA_KEY: taxi_maxq_hierarchy}

    def observation(self, observation: Any) -> np.ndarray:
        """Taxi's integer state as its four features."""
        return np.asarray(taxi_decode(int(observation)), dtype=np.int64)


def taxi_decode(state: int) -> tuple[int, int, int, int]:
    """Taxi-v4's integer state -> (row, col, passenger, destination), as ``TaxiEnv.decode``."""
    return state // 100, (state // 20) % 5, (state // 4) % 5, state % 4


def taxi_maxq_hierarchy() -> MaxQHierarchy:
    """Dietterich's taxi hierarchy: root -> get, put; get -> pickup, navigate_t; put -> dropoff,
    navigate_t; with his state abstraction (navigate_t: the taxi's cell; get: also the
    passenger; put: also the destination)."""
    navigate = [
        MaxQTask(f"navigate_{letter}", ["south", "north", "east", "west"], terminal={"row": r, "col": c}, features=["row", "col"])
        for letter, (r, c) in TAXI_LANDMARKS
    ]
    names = [t.name for t in navigate]
    return MaxQHierarchy(
        features=TAXI_FEATURES,
        actions=TAXI_ACTIONS,
        tasks=[
            MaxQTask("root", ["get", "put"]),
            MaxQTask("get", ["pickup", *names], terminal={"passenger": 4}, features=["row", "col", "passenger"]),
            MaxQTask("put", ["dropoff", *names], terminal={"passenger": [0, 1, 2, 3]}, features=["row", "col", "passenger", "destination"]),
            *navigate,
        ],
        r_max=20.0,
    )


# -- the README's hierarchy ------------------------------------------------------------------

MOVES = ["south", "north", "east", "west"]


def decode_taxi(obs: int) -> tuple[int, int, int, int]:
    """Taxi-v4's state -> (taxi cell, passenger landmark, in taxi, destination)."""
    taxi, passenger, destination = obs // 20, (obs // 4) % 5, obs % 4
    in_taxi = int(passenger == 4)
    return taxi, 0 if in_taxi else passenger, in_taxi, destination


def taxi_hierarchy() -> Hierarchy:
    """Get (pickup) and Put (dropoff) sharing one navigation fragment, as in the README."""
    return Hierarchy(
        features={"taxi": 25, "passenger": 4, "in_taxi": 2, "destination": 4},
        actions=[*MOVES, "pickup", "dropoff"],
        nodes=[
            Task("get", ["taxi", "passenger", "in_taxi"], ["pickup"], input={"in_taxi": 0}, goal={"in_taxi": 1}, children=["navigate"]),
            Task("put", ["taxi", "in_taxi", "destination"], ["dropoff"], input={"in_taxi": 1}, goal={"in_taxi": 0}, children=["navigate"]),
            Fragment("navigate", ["taxi", "in_taxi"], MOVES),
        ],
        root=["get", "put"],
        r_max=20.0,
    )


def taxi_dbn() -> dict[str, dict[str, list[str]]]:
    """Taxi's true DBN over :func:`taxi_hierarchy`'s features (what Factored R-MAX is given)."""
    return {
        **{move: {"taxi": ["taxi"]} for move in MOVES},
        "pickup": {"passenger": ["taxi", "passenger", "in_taxi"], "in_taxi": ["taxi", "passenger", "in_taxi"]},
        "dropoff": {"in_taxi": ["taxi", "in_taxi", "destination"], "passenger": ["taxi", "in_taxi", "destination", "passenger"]},
    }


class TaxiHierarchy(HierarchyWrapper, gym.utils.RecordConstructorArgs):
    """Taxi-v4 observed as :func:`taxi_hierarchy`'s features, carrying that hierarchy and its DBN."""

    def __init__(self, env: gym.Env) -> None:
        gym.utils.RecordConstructorArgs.__init__(self)  # env.spec can re-make it (check_env, gym.make(env.spec))
        HierarchyWrapper.__init__(self, env, taxi_hierarchy(), decoder=decode_taxi, dbn=taxi_dbn())
