"""The hierarchy metadata wrapper: how an environment carries its CSRL hierarchy."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sb3_csrl.hierarchy import Hierarchy, HierarchyError

METADATA_KEY = "csrl_hierarchy"
"""Key of the hierarchy in ``env.metadata`` (wrappers and VecEnvs pass metadata through)."""

DBN_METADATA_KEY = "csrl_dbn"
"""Key of the environment's true DBN in ``env.metadata`` (what Factored R-MAX is given)."""

MAXQ_METADATA_KEY = "csrl_maxq_hierarchy"
"""Key of the environment's MAXQ hierarchy in ``env.metadata`` (what R-MAXQ is given): a
:class:`sb3_csrl.MaxQHierarchy`, or a function returning one (which may raise a
:class:`HierarchyError` saying why MAXQ cannot express the environment)."""


class HierarchyWrapper(gym.ObservationWrapper):
    """Attach a CSRL :class:`Hierarchy` to any gymnasium environment.

    The hierarchy is stored in ``env.metadata["csrl_hierarchy"]``. A ``MultiDiscrete``
    observation is used as the feature vector directly. A ``Discrete`` observation needs a
    ``decoder`` mapping the integer observation to the feature vector; the wrapped env then
    observes a ``MultiDiscrete`` feature vector, so every algorithm (CSRL, DQN, PPO) sees
    the same observations.

    :param env: the environment to wrap
    :param hierarchy: its task hierarchy; features in observation order (``None``: the one
        the env already carries, as every bundled env does: ``HierarchyWrapper(PickupPlaceEnv())``)
    :param decoder: for a ``Discrete`` observation: ``obs -> sequence of feature values``
    :param dbn: optionally the environment's true DBN (action -> {feature -> parents}), for
        the Factored R-MAX baselines; stored in ``env.metadata["csrl_dbn"]``
    :param maxq_hierarchy: optionally the environment's MAXQ hierarchy (or a function
        returning it), for the R-MAXQ baseline; stored in ``env.metadata["csrl_maxq_hierarchy"]``
    """

    def __init__(
        self, env: gym.Env, hierarchy: Hierarchy | None = None, decoder: Callable[[int], Any] | None = None, dbn: Any = None,
        maxq_hierarchy: Any = None,
    ):
        super().__init__(env)
        if hierarchy is None:
            hierarchy = find_hierarchy(env)
            if hierarchy is None:
                raise HierarchyError(
                    f"{env} carries no hierarchy (env.metadata[{METADATA_KEY!r}]): pass HierarchyWrapper(env, Hierarchy(...))"
                )
        if not isinstance(hierarchy, Hierarchy):
            raise TypeError(f"hierarchy must be a sb3_csrl.Hierarchy, got {type(hierarchy).__name__}")
        self.hierarchy = hierarchy
        self.decoder = decoder
        space = env.observation_space
        if decoder is not None:
            if not isinstance(space, spaces.Discrete):
                raise HierarchyError(f"a decoder is only for Discrete observations; this env observes {space}")
            self.observation_space = spaces.MultiDiscrete(hierarchy.nvec)
            sample = np.asarray(decoder(int(space.start)), dtype=np.int64)
            if sample.shape != (len(hierarchy.features),):
                raise HierarchyError(
                    f"the decoder returned {sample.shape[0] if sample.ndim else 'a scalar'} values for "
                    f"observation {int(space.start)}; the hierarchy has {len(hierarchy.features)} features"
                )
        elif isinstance(space, spaces.Discrete) and len(hierarchy.features) != 1:
            raise HierarchyError(
                f"observation space {space} is a single integer but the hierarchy has features "
                f"{hierarchy.feature_names}: pass decoder=... to turn an observation into feature values"
            )
        hierarchy.check_observation_space(self.observation_space)
        hierarchy.check_action_space(env.action_space)
        self.metadata = {**env.metadata, **carried_metadata(hierarchy, dbn=dbn, maxq_hierarchy=maxq_hierarchy)}

    def observation(self, observation: Any) -> Any:
        """The feature vector of an observation (decoded, and checked to have one value per feature)."""
        if self.decoder is None:
            return observation
        features = np.asarray(self.decoder(int(observation)), dtype=np.int64)
        if features.shape != self.observation_space.shape:
            raise HierarchyError(
                f"the decoder returned {features.tolist()} for observation {int(observation)}: "
                f"{features.size} values, but the hierarchy has {len(self.hierarchy.features)} features {self.hierarchy.feature_names}"
            )
        return features


def carried_metadata(hierarchy: Hierarchy, dbn: Any = None, maxq_hierarchy: Any = None) -> dict[str, Any]:
    """The ``env.metadata`` entries of an env that carries ``hierarchy`` and, optionally, its
    true DBN (validated against the hierarchy) and its MAXQ hierarchy (or a function
    returning it): what :class:`HierarchyWrapper` adds, and what every bundled env sets on
    itself, so that ``CSRL(PickupPlaceEnv())`` finds its hierarchy as ``CSRL("CSRL/PickupPlace-v0")`` does."""
    if not isinstance(hierarchy, Hierarchy):
        raise TypeError(f"hierarchy must be a sb3_csrl.Hierarchy, got {type(hierarchy).__name__}")
    entries: dict[str, Any] = {METADATA_KEY: hierarchy}
    if dbn is not None:
        entries[DBN_METADATA_KEY] = hierarchy.with_dbn(dbn).dbn  # validated against the hierarchy
    if maxq_hierarchy is not None:
        entries[MAXQ_METADATA_KEY] = maxq_hierarchy
    return entries


def _find_metadata(env: Any, key: str) -> Any:
    """``env.metadata[key]``: of the env, else of ``env.unwrapped`` (under a wrapper that
    replaced the metadata but not the spaces: what the inner env carries describes those
    spaces only), else of a VecEnv's first env; ``None`` when none has it."""
    metadata = getattr(env, "metadata", None) or {}
    value = metadata.get(key)
    if value is None and isinstance(env, gym.Env) and env.unwrapped is not env:
        inner = env.unwrapped
        if inner.observation_space == env.observation_space and inner.action_space == env.action_space:
            value = (getattr(inner, "metadata", None) or {}).get(key)
    if value is None and hasattr(env, "get_attr"):  # a VecEnv whose metadata was not forwarded
        try:
            value = (env.get_attr("metadata", [0])[0] or {}).get(key)
        except (AttributeError, IndexError):
            value = None
    return value


def find_hierarchy(env: Any) -> Hierarchy | None:
    """The hierarchy an env (gymnasium env or SB3 VecEnv) carries, or ``None``."""
    return _find_metadata(env, METADATA_KEY)


def find_dbn(env: Any) -> dict | None:
    """The true DBN an env carries (see :class:`HierarchyWrapper`), or ``None``."""
    return _find_metadata(env, DBN_METADATA_KEY)


def find_maxq_hierarchy(env: Any) -> Any:
    """The MAXQ hierarchy an env carries (a function returning one is called), or ``None``."""
    found = _find_metadata(env, MAXQ_METADATA_KEY)
    return found() if callable(found) else found
