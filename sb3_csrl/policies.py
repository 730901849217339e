"""The policy object SB3 expects: greedy actions of CSRL's hierarchical model."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy


def feature_rows(observation: Any, hierarchy: Any, space: spaces.Space, what: str = "observation") -> tuple[np.ndarray, bool]:
    """One observation or a batch as feature rows ``int64[N, n_features]``, and whether one
    was given; a ValueError names the feature and the value that the space does not hold.

    ``hierarchy`` names the features (``feature_names``) and their cardinalities (``nvec``);
    an int stands for a one-feature ``Discrete`` observation.
    """
    obs = np.asarray(observation)
    nvec = hierarchy.nvec
    n = len(nvec)
    if isinstance(space, spaces.Discrete):
        single = obs.ndim == 0
        obs = obs.reshape(-1, 1)
    else:
        if obs.ndim not in (1, 2) or obs.shape[-1] != n:
            raise ValueError(f"expected {what} of shape ({n},) or (N, {n}) for {space}, got shape {obs.shape}")
        single = obs.ndim == 1
        obs = obs.reshape(-1, n)
    if not np.issubdtype(obs.dtype, np.integer):
        if not np.issubdtype(obs.dtype, np.number) or not np.all(np.isfinite(obs)) or not np.all(np.equal(np.mod(obs, 1), 0)):
            raise ValueError(f"the {what} must hold integer feature values, got {obs.tolist() if obs.size <= 16 else obs.dtype}")
        obs = obs.astype(np.int64)
    bad = (obs < 0) | (obs >= nvec)
    if bad.any():
        row, col = np.argwhere(bad)[0]
        name = hierarchy.feature_names[col]
        raise ValueError(f"{what}: feature {name!r} has value {obs[row, col]}, outside 0..{nvec[col] - 1} of {space}")
    return obs.astype(np.int64), single


class TabularPolicy(BasePolicy):
    """Greedy actions of a tabular model-based core; holds no trainable parameters.

    ``predict`` takes one feature vector or a batch ``[N, n_features]`` (an int for a
    one-feature ``Discrete`` space). With ``deterministic=True`` (what ``evaluate_policy``,
    ``EvalCallback`` and rl-zoo's ``enjoy`` ask for) it returns the *deployment policy*: greedy
    in the model as learned, pairs never seen pessimistic, no R-MAX optimism
    (``core.deployed_actions``), as SB3's DQN returns its greedy, non-exploring policy there.
    With ``deterministic=False`` it returns the policy ``learn`` acts with, R-MAX's optimistic
    greedy one (``core.greedy_actions``, without epsilon-greedy's random draws: a query draws
    nothing).
    """

    def __init__(self, observation_space: spaces.Space, action_space: spaces.Space, core: Any) -> None:
        super().__init__(observation_space, action_space)
        self.core = core

    def _features(self, observation: Any) -> tuple[np.ndarray, bool]:
        return feature_rows(observation, self.core.hierarchy, self.observation_space)

    def predict(self, observation: Any, state: Any = None, episode_start: Any = None, deterministic: bool = False) -> tuple[np.ndarray, Any]:
        """Action(s) for one observation or a batch: the deployment policy if ``deterministic``,
        else the exploring one (see the class docstring)."""
        states, single = self._features(observation)
        actions = self._actions(states, deterministic)
        return (actions[0] if single else actions), state

    def _actions(self, states: np.ndarray, deterministic: bool) -> np.ndarray:
        return self.core.deployed_actions(states) if deterministic else self.core.greedy_actions(states)

    def _predict(self, observation: th.Tensor, deterministic: bool = False) -> th.Tensor:
        states, _ = self._features(observation.cpu().numpy())
        return th.as_tensor(self._actions(states, deterministic))

    def _get_constructor_parameters(self) -> dict[str, Any]:
        return {"observation_space": self.observation_space, "action_space": self.action_space}
