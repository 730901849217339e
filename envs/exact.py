"""Exact-model utilities for small environments over flat state indices.

An :class:`ExactModel` holds the full transition table of a deterministic environment, and a
:class:`TabularMDP` the dense tables of a small stochastic one, so that tests and benchmarks can
compute ground truth (optimal values, the exact return of a policy) instead of sampling
episodes. Both index and solve with :mod:`sb3_csrl.tabular` (the indexer and the value
iteration R-MAXQ uses).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Callable, Union

import numpy as np

from sb3_csrl import tabular

#: A policy is either a table ``int[S]`` (action per flat state) or a callable mapping an
#: ``int64[N, n_features]`` feature array to ``N`` actions.
Policy = Union[np.ndarray, Callable[[np.ndarray], np.ndarray]]


@dataclass
class ExactModel:
    """The true model of a deterministic environment over flat state indices."""

    nvec: tuple[int, ...]
    """Feature cardinalities; flat index = ``np.ravel_multi_index(features, nvec)``."""
    next_state: np.ndarray
    """``int64[S, A]``: flat successor of taking action ``a`` in flat state ``s``."""
    reward: np.ndarray
    """``float64[S, A]``: reward of taking action ``a`` in flat state ``s``."""
    terminated: np.ndarray
    """``bool[S, A]``: whether taking action ``a`` in ``s`` ends the episode (successor is then ignored)."""
    initial_states: np.ndarray
    """``int64[K]``: flat start states, weighted uniformly."""

    def __post_init__(self) -> None:
        """Normalise dtypes and check that the table shapes agree with ``nvec``."""
        self.nvec = tuple(int(n) for n in self.nvec)
        self.next_state = np.asarray(self.next_state, dtype=np.int64)
        self.reward = np.asarray(self.reward, dtype=np.float64)
        self.terminated = np.asarray(self.terminated, dtype=bool)
        self.initial_states = np.asarray(self.initial_states, dtype=np.int64).reshape(-1)
        n_states = int(np.prod(self.nvec))
        shape = self.next_state.shape
        if len(shape) != 2 or shape[0] != n_states:
            raise ValueError(f"next_state must have shape [{n_states}, A], got {shape}")
        if self.reward.shape != shape or self.terminated.shape != shape:
            raise ValueError(
                f"reward {self.reward.shape} and terminated {self.terminated.shape} must match next_state {shape}"
            )

    @property
    def n_states(self) -> int:
        """Number of flat states ``S`` (product of ``nvec``)."""
        return self.next_state.shape[0]

    @property
    def n_actions(self) -> int:
        """Number of actions ``A``."""
        return self.next_state.shape[1]

    @cached_property
    def index(self) -> tabular.StateIndex:
        """The flat indexer of the feature vectors (every feature, mixed radix, last fastest)."""
        return tabular.StateIndex(self.nvec)

    @cached_property
    def choice_mdp(self) -> tabular.ChoiceMDP:
        """The model as (state, action) rows: undiscounted, the episode ending where terminated
        (built once, on first use: the tables are not to change after that)."""
        moves = tabular.deterministic_matrix(self.next_state, self.terminated)
        return tabular.choice_mdp(self.reward.reshape(-1), moves, self.n_actions)

    def features(self, states: np.ndarray) -> np.ndarray:
        """Feature vectors ``int64[N, n_features]`` of flat ``states`` (the observation the env would emit)."""
        return self.index.values(states)

    def flat(self, features: np.ndarray) -> np.ndarray:
        """Flat indices of feature vectors ``[..., n_features]`` (inverse of :meth:`features`)."""
        return self.index.index(features)

    def q_values(self, values: np.ndarray) -> np.ndarray:
        """One-step lookahead ``float64[S, A]``: reward plus ``values`` of the successor unless terminated."""
        return tabular.q_values(self.choice_mdp, np.asarray(values, dtype=np.float64))

    def optimal_values(self, horizon: int = 1000) -> np.ndarray:
        """Optimal undiscounted return ``float64[S]`` within ``horizon`` steps, by finite-horizon value iteration.

        Iteration stops early once the values reach a fixed point (every further backup would return
        the same values, so the result equals the full-horizon one).
        """
        return tabular.value_iteration(self.choice_mdp, tol=0.0, max_sweeps=int(horizon))[0]

    def greedy_policy(self, values: np.ndarray | None = None, horizon: int = 1000) -> np.ndarray:
        """Action table ``int64[S]`` greedy w.r.t. ``values`` (default: the optimal values), ties to the lowest action."""
        if values is None:
            values = self.optimal_values(horizon)
        return tabular.greedy(self.q_values(values)).astype(np.int64)

    def evaluate(self, policy: Policy, horizon: int = 1000) -> np.ndarray:
        """Undiscounted return ``float64[K]`` of following ``policy`` for at most ``horizon`` steps from each initial state.

        All starts are rolled out at once; only still-running episodes are advanced (and passed to a
        callable policy), and the loop stops as soon as every episode has terminated.
        """
        table = None
        if not callable(policy):
            table = np.asarray(policy, dtype=np.int64).reshape(-1)
            if table.shape[0] != self.n_states:
                raise ValueError(f"policy table must have {self.n_states} entries, got {table.shape[0]}")
        returns = np.zeros(self.initial_states.shape[0], dtype=np.float64)
        alive = np.arange(self.initial_states.shape[0])  # episode ids still running
        states = self.initial_states.copy()  # their current flat states
        for _ in range(int(horizon)):
            if alive.size == 0:
                break
            if table is not None:
                actions = table[states]
            else:
                actions = np.asarray(policy(self.features(states)), dtype=np.int64).reshape(-1)
                if actions.shape[0] != states.shape[0]:
                    raise ValueError(f"policy returned {actions.shape[0]} actions for {states.shape[0]} states")
            returns[alive] += self.reward[states, actions]
            running = ~self.terminated[states, actions]
            states = self.next_state[states, actions][running]
            alive = alive[running]
        return returns

    def optimal_mean_return(self, horizon: int = 1000) -> float:
        """Mean optimal return over ``initial_states`` (the best achievable mean episode return)."""
        return float(self.optimal_values(horizon)[self.initial_states].mean())


@dataclass
class TabularMDP:
    """A small stochastic MDP as dense tables, for ground truth on gymnasium's toy-text
    environments (``env.unwrapped.P``) and other enumerable ones.

    Follows gymnasium's semantics: a transition with ``terminated`` set goes to a terminal
    state worth 0, so ``go_on[s, a, s']`` holds only the probability of moving to ``s'``
    *without* the episode ending.
    """

    go_on: np.ndarray
    """``float64[S, A, S]``: probability of reaching ``s'`` with the episode going on."""
    reward: np.ndarray
    """``float64[S, A]``: expected reward."""
    initial: np.ndarray
    """``float64[S]``: the start distribution."""

    @classmethod
    def from_toy_text(cls, env) -> "TabularMDP":
        """The tables of a toy-text env (its ``P[s][a] = [(p, s', r, terminated), ...]``;
        the start distribution ``initial_state_distrib`` where the env has one, else its
        ``reset`` state must be unique and is found by resetting)."""
        base = env.unwrapped
        S, A = base.observation_space.n, base.action_space.n
        go_on = np.zeros((S, A, S))
        reward = np.zeros((S, A))
        for s in range(S):
            for a in range(A):
                for p, s2, r, terminated in base.P[s][a]:
                    reward[s, a] += p * r
                    if not terminated:
                        go_on[s, a, s2] += p
        initial = getattr(base, "initial_state_distrib", None)
        if initial is None:
            initial = np.zeros(S)
            initial[int(env.reset(seed=0)[0])] = 1.0
        return cls(go_on, reward, np.asarray(initial, dtype=np.float64) / np.sum(initial))

    def choice_mdp(self, gamma: float = 1.0, policy: np.ndarray | None = None) -> tabular.ChoiceMDP:
        """The tables as (state, action) rows with ``gamma`` in the entries (a dense matrix), or
        with one row per state, the action of a deterministic ``policy`` ``int[S]``."""
        S, A, _ = self.go_on.shape
        go_on = self.go_on if gamma == 1.0 else gamma * self.go_on
        if policy is None:
            return tabular.choice_mdp(self.reward.reshape(-1), go_on.reshape(S * A, S), A)
        rows, policy = np.arange(S), np.asarray(policy, dtype=np.int64)
        return tabular.choice_mdp(self.reward[rows, policy], go_on[rows, policy], 1)

    def optimal_values(self, gamma: float, tol: float = 1e-12) -> np.ndarray:
        """``V*`` by value iteration until a sweep changes no value by ``tol`` or more."""
        return tabular.value_iteration(self.choice_mdp(gamma), tol=float(np.nextafter(tol, 0.0)))[0]

    def policy_values(self, policy: np.ndarray, gamma: float) -> np.ndarray:
        """``V^pi`` of a deterministic policy ``int[S]``, by one linear solve."""
        return tabular.evaluate_policy(self.choice_mdp(gamma), np.asarray(policy, dtype=np.int64)).values

    def finite_horizon_values(self, horizon: int, policy: np.ndarray | None = None) -> np.ndarray:
        """Undiscounted ``horizon``-step values ``float64[S]``: optimal, or of a deterministic
        ``policy`` ``int[S]`` (a toy-text env's time limit as the horizon)."""
        return tabular.value_iteration(self.choice_mdp(1.0, policy), tol=None, max_sweeps=int(horizon))[0]

    def start_value(self, values: np.ndarray) -> float:
        """The expected value of ``values`` under the start distribution."""
        return float(self.initial @ values)
