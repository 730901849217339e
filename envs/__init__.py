"""Environments for sb3-csrl (installed as ``csrl_envs``); importing this package registers them.

- ``CSRL/PickupPlace-v0``: the robot pickup-and-place (10x10 taxi) benchmark, wrapped with its
  CSRL hierarchy (``env.metadata["csrl_hierarchy"]``) and capped at 1000 steps.
"""

import gymnasium

from .exact import ExactModel
from .pickup_place import (
    ACTION_NAMES,
    FEATURES,
    PickupPlaceEnv,
    make_pickup_place,
    pickup_place_dbn,
    pickup_place_hierarchy,
)

__all__ = [
    "ACTION_NAMES",
    "FEATURES",
    "ExactModel",
    "PickupPlaceEnv",
    "make_pickup_place",
    "pickup_place_dbn",
    "pickup_place_hierarchy",
]

if "CSRL/PickupPlace-v0" not in gymnasium.registry:
    gymnasium.register(
        id="CSRL/PickupPlace-v0",
        entry_point="csrl_envs.pickup_place:make_pickup_place",
        max_episode_steps=1000,
    )
