"""Environments for sb3-csrl (installed as ``csrl_envs``); importing this package registers them.

- ``CSRL/PickupPlace-v0``: the robot pickup-and-place (10x10 taxi) benchmark, wrapped with its
  CSRL hierarchy (``env.metadata["csrl_hierarchy"]``) and capped at 1000 steps.
- ``CSRL/PickupPlace2-v0``: the same map with two objects (:class:`PickupPlaceNEnv`), wrapped
  with its hierarchy and capped at 1000 steps.
- ``CSRL/PickupPlaceN-v0``: ``n`` objects, ``gymnasium.make("CSRL/PickupPlaceN-v0", n_objects=k)``
  with ``k`` in 1..8 (default 3), wrapped and capped likewise. The exact optimal returns are in
  :mod:`csrl_envs.pickup_place_n` (``optimal_return``, ``optimal_mean_return``).
- ``CSRL/Household-v0``: the household robot (20x20 house, four rooms, ten chores,
  :class:`HouseholdEnv`), wrapped with its Multi-CSRL hierarchy and capped at 1000 steps.

The environment classes carry the same hierarchy, DBN and MAXQ hierarchy in their
``metadata`` when made directly (``CSRL(PickupPlaceEnv())``). For gymnasium's own
``Taxi-v4``, :mod:`csrl_envs.taxi` has the wrappers (:data:`GYMNASIUM_WRAPPERS`).
"""

import gymnasium

from .exact import ExactModel, TabularMDP
from .household import HouseholdEnv, household_dbn, household_hierarchy, make_household
from .pickup_place import (
    ACTION_NAMES,
    FEATURES,
    PickupPlaceEnv,
    make_pickup_place,
    pickup_place_dbn,
    pickup_place_hierarchy,
)
from .pickup_place_n import (
    PickupPlaceNEnv,
    make_pickup_place_2,
    make_pickup_place_n,
    pickup_place_n_action_names,
    pickup_place_n_dbn,
    pickup_place_n_features,
    pickup_place_n_hierarchy,
)

__all__ = [
    "ACTION_NAMES",
    "GYMNASIUM_WRAPPERS",
    "FEATURES",
    "ExactModel",
    "TabularMDP",
    "HouseholdEnv",
    "household_dbn",
    "household_hierarchy",
    "make_household",
    "PickupPlaceEnv",
    "PickupPlaceNEnv",
    "make_pickup_place",
    "make_pickup_place_2",
    "make_pickup_place_n",
    "pickup_place_dbn",
    "pickup_place_hierarchy",
    "pickup_place_n_action_names",
    "pickup_place_n_dbn",
    "pickup_place_n_features",
    "pickup_place_n_hierarchy",
]

GYMNASIUM_WRAPPERS = {"Taxi-v4": ("csrl_envs.taxi:TaxiHierarchy", "csrl_envs.taxi:TaxiFeatures")}
"""gymnasium id -> the wrappers this package ships for it, ``module:callable``: the one giving it
a CSRL hierarchy and its DBN (CSRL, Factored R-MAX), and the one giving it a MAXQ hierarchy
(R-MAXQ); ``csrl-train --wrapper`` names them when such an env lacks what the algorithm needs."""

_REGISTRATIONS = {
    "CSRL/Household-v0": "csrl_envs.household:make_household",
    "CSRL/PickupPlace-v0": "csrl_envs.pickup_place:make_pickup_place",
    "CSRL/PickupPlace2-v0": "csrl_envs.pickup_place_n:make_pickup_place_2",
    "CSRL/PickupPlaceN-v0": "csrl_envs.pickup_place_n:make_pickup_place_n",
}
for _env_id, _entry_point in _REGISTRATIONS.items():
    if _env_id not in gymnasium.registry:
        gymnasium.register(id=_env_id, entry_point=_entry_point, max_episode_steps=1000)
