"""What the bundled tabular envs share: a state that is a feature vector of the observation
space, set from ``reset(options={"state": ...})`` (checked) or drawn as a start state."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np


class FeatureVectorEnv(gym.Env):
    """A gymnasium env whose state is a vector in its ``MultiDiscrete`` observation space.

    A subclass gives :meth:`set_state` (which checks through :meth:`_checked`), :meth:`get_state`
    (the observation, a fresh array) and :meth:`_draw_start` (a start state from
    ``self.np_random``); :meth:`reset` does the rest, as every bundled env resets alike.
    """

    last_action: int | None = None

    def set_state(self, state: Any) -> None:
        raise NotImplementedError

    def get_state(self) -> np.ndarray:
        raise NotImplementedError

    def _draw_start(self, rng: np.random.Generator) -> None:
        """Set a start state drawn from ``rng`` (the env's start distribution)."""
        raise NotImplementedError

    def _checked(self, state: Any) -> np.ndarray:
        """``state`` as an int64 vector, or ValueError if it is not a point of the observation space."""
        values = np.asarray(state, dtype=np.int64).reshape(-1)
        if values.shape != self.observation_space.shape or not self.observation_space.contains(values):
            raise ValueError(f"invalid state {state!r}: must lie in {self.observation_space}")
        return values

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Draw a start state (or use ``options["state"]``) and return ``(obs, {})``."""
        super().reset(seed=seed)
        if options is not None and options.get("state") is not None:
            self.set_state(options["state"])
        else:
            self._draw_start(self.np_random)
        self.last_action = None
        return self.get_state(), {}
