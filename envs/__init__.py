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
- ``CSRL/Coffee-v0``: Boutilier et al.'s coffee robot, episodic and stochastic (rain and the
  user's wish change by themselves, moves slip; :class:`~csrl_envs.coffee.CoffeeRobotEnv`), with
  its exact model in :mod:`csrl_envs.coffee`, capped at 200 steps.

The environment classes carry the same hierarchy, DBN and MAXQ hierarchy in their
``metadata`` when made directly (``CSRL(PickupPlaceEnv())``). For gymnasium's own
``Taxi-v4``, :mod:`csrl_envs.taxi` has the wrappers (:data:`GYMNASIUM_WRAPPERS`).
All of them are entries of one registry, :data:`BUNDLED_ENVS` (:mod:`csrl_envs.registry`).
"""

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
from .registry import BUNDLED_ENVS, GYMNASIUM_WRAPPERS, BundledEnv, bundled_env, register_envs

__all__ = [
    "ACTION_NAMES",
    "BUNDLED_ENVS",
    "BundledEnv",
    "bundled_env",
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

register_envs()
