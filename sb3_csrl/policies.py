"""The policy object SB3 expects: greedy actions of CSRL's hierarchical model."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy


class TabularPolicy(BasePolicy):
    """Greedy actions of a tabular CSRL core; holds no trainable parameters.

    ``predict`` takes one feature vector or a batch ``[N, n_features]`` (an int for a
    one-feature ``Discrete`` space) and returns the greedy action of the task that the
    hierarchy selects in each state.
    """

    def __init__(self, observation_space: spaces.Space, action_space: spaces.Space, core: Any) -> None:
        super().__init__(observation_space, action_space)
        self.core = core

    def _features(self, observation: Any) -> tuple[np.ndarray, bool]:
        obs = np.asarray(observation)
        nvec = self.core.hierarchy.nvec
        n = len(nvec)
        if isinstance(self.observation_space, spaces.Discrete):
            obs = obs.reshape(-1, 1)
            single = np.asarray(observation).ndim == 0
        else:
            if obs.ndim not in (1, 2) or obs.shape[-1] != n:
                raise ValueError(
                    f"expected an observation of shape ({n},) or (N, {n}) for {self.observation_space}, got {obs.shape}"
                )
            single = obs.ndim == 1
            obs = obs.reshape(-1, n)
        if not np.issubdtype(obs.dtype, np.integer):
            if not np.all(np.equal(np.mod(obs, 1), 0)):
                raise ValueError("observations must hold integer feature values")
            obs = obs.astype(np.int64)
        bad = (obs < 0) | (obs >= nvec)
        if bad.any():
            row, col = np.argwhere(bad)[0]
            name = self.core.hierarchy.feature_names[col]
            raise ValueError(f"feature {name!r} has value {obs[row, col]} outside 0..{nvec[col] - 1}")
        return obs.astype(np.int64), single

    def predict(self, observation: Any, state: Any = None, episode_start: Any = None, deterministic: bool = False) -> tuple[np.ndarray, Any]:
        states, single = self._features(observation)
        actions = self.core.greedy_actions(states)
        return (actions[0] if single else actions), state

    def _predict(self, observation: th.Tensor, deterministic: bool = False) -> th.Tensor:
        states, _ = self._features(observation.cpu().numpy())
        return th.as_tensor(self.core.greedy_actions(states))

    def _get_constructor_parameters(self) -> dict[str, Any]:
        return {"observation_space": self.observation_space, "action_space": self.action_space}
