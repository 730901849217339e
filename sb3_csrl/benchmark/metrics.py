"""What the benchmark measures on a trained model, against each environment's exact optimum.

- :func:`is_optimal`: the greedy policy earns the optimal return from every start state of an
  :class:`~csrl_envs.exact.ExactModel` (pickup and place), for the exploring policy
  (``predict(deterministic=False)``, R-MAX's) or the deployment one (``deterministic=True``);
  :func:`short_starts` the starts from which it falls short, asking ``predict`` only where
  the rollouts go (the benchmark's check: the same verdict as the policy's whole table);
- :func:`greedy_gaps`: optimal minus achieved return from given starts of a multi-object pickup
  and place, the learner acting greedily with its task stack; :func:`policy_gaps` the same for
  ``predict``'s policy, rolled out on the exact dynamics without touching the learner;
- :func:`normalized`: ``(R - R_random) / (R* - R_random)``, the score that puts every env on one
  scale (0: a uniformly random policy, 1: the optimum);
- :func:`random_mean_return`: ``R_random`` of an env, by running a uniformly random policy.
"""

from __future__ import annotations

import time

import gymnasium as gym
import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

from csrl_envs.exact import ExactModel


def crossed(callback: BaseCallback, every: int) -> bool:
    """Whether the last VecEnv step crossed a multiple of ``every`` env steps (with ``n_envs``
    envs a step adds ``n_envs``: checks land on the first count at or after each multiple)."""
    now = callback.num_timesteps
    return now // every != (now - callback.model.n_envs) // every


def greedy_table(model, exact: ExactModel, deterministic: bool = False) -> np.ndarray:
    """The model's action in every state of the exact model (one batched ``predict``): the
    exploring policy, or with ``deterministic`` the deployment one."""
    return model.predict(exact.features(np.arange(exact.n_states)), deterministic=deterministic)[0]


def is_optimal(model, exact: ExactModel, optimal: np.ndarray, horizon: int = 1000, atol: float = 1e-9, deterministic: bool = False) -> bool:
    """True if following the greedy policy (the exploring one, or with ``deterministic`` the
    deployment one) earns the optimal return from every start state (see :func:`short_starts`)."""
    return short_starts(model, exact, optimal, horizon, atol, deterministic) is None


def short_starts(
    model, exact: ExactModel, optimal: np.ndarray, horizon: int = 1000, atol: float = 1e-9, deterministic: bool = False,
    first: np.ndarray | None = None,
) -> np.ndarray | None:
    """The start states (positions in ``exact.initial_states``) from which the greedy policy falls
    short of the optimal return, as found by the first batch of starts that has any, or ``None``
    where it is optimal from every start.

    The starts ``first`` (those that fell short at the last check, say) are rolled out first, then
    the others, all of a batch at once on the exact model; a batch stops at the first step where
    a start's return so far plus the optimal value of where it stands falls short of its optimal
    value (it can no longer be optimal). ``predict`` is asked only for the states the rollouts
    reach, each once: the answer is that of a whole table of the policy (:func:`greedy_table`),
    since ``predict`` answers every state on its own, at a fraction of the cost where the
    policy falls short early or keeps to few states.
    """
    table = np.full(exact.n_states, -1, dtype=np.int64)  # the policy's action per state, -1: not asked yet
    batches = [np.arange(len(exact.initial_states))]
    if first is not None and len(first):
        rest = np.ones(len(exact.initial_states), dtype=bool)
        rest[first] = False
        batches = [np.asarray(first, dtype=np.int64), np.flatnonzero(rest)]
    for starts in batches:
        short = _rollout_short(model, exact, optimal, starts, table, horizon, atol, deterministic)
        if short is not None:
            return short
    return None


def _rollout_short(model, exact, optimal, starts, table, horizon, atol, deterministic) -> np.ndarray | None:
    """:func:`short_starts` for one batch of starts, filling ``table`` as ``predict`` is asked."""
    target = optimal[exact.initial_states[starts]]
    states = exact.initial_states[starts]
    returns = np.zeros(len(states))
    for _ in range(horizon):
        if not len(states):
            return None
        new = np.unique(states[table[states] < 0])
        if new.size:
            table[new] = model.predict(exact.features(new), deterministic=deterministic)[0]
        actions = table[states]
        returns += exact.reward[states, actions]
        ended = exact.terminated[states, actions]
        states = exact.next_state[states, actions]
        short = returns + np.where(ended, 0.0, optimal[states]) < target - atol
        if short.any():
            return starts[short]
        keep = ~ended
        states, returns, target, starts = states[keep], returns[keep], target[keep], starts[keep]
    return starts if len(starts) else None


class OptimalityCallback(BaseCallback):
    """Record the first step at which the exploring greedy policy (``steps_to_optimal``) and the
    deployment policy (``steps_to_optimal_deployed``) are optimal from every start state
    (checked every ``check_every`` steps, every ``10 * check_every`` after ``200 * check_every``;
    the checks' own time is kept in ``check_time``), and both policies' exact returns at the
    steps ``compare_at``. ``deployed=False`` checks the exploring policy alone (the deployment
    policy's check rebuilds its planner each time: most of the checks' cost)."""

    def __init__(
        self, exact: ExactModel, check_every: int = 100, compare_at: tuple[int, ...] = (5_000,), deployed: bool = True
    ) -> None:
        super().__init__()
        self.exact = exact
        self.deployed = deployed
        self.optimal = exact.optimal_values()
        self.check_every = check_every
        self.compare_at = compare_at
        self.steps_to_optimal: int | None = None
        self.steps_to_optimal_deployed: int | None = None
        self.compared: dict[int, dict[str, float]] = {}  # step -> the two policies' exact returns (see compare)
        self.check_time = 0.0
        self._short: dict[bool, np.ndarray | None] = {False: None, True: None}  # per policy: starts short at the last check

    def compare(self) -> dict[str, float]:
        """The exploring and the deployment policy now: exact mean return over every start, and
        the starts from which the deployment policy earns at least as much."""
        explore = self.exact.evaluate(greedy_table(self.model, self.exact))
        deploy = self.exact.evaluate(greedy_table(self.model, self.exact, deterministic=True))
        return {
            "exploring": float(explore.mean()), "deployed": float(deploy.mean()),
            "deployed_at_least": float(np.mean(deploy >= explore - 1e-9)), "starts": float(len(deploy)),
        }

    def _optimal(self, deterministic: bool) -> bool:
        """:func:`is_optimal` of one policy, trying first the starts from which it fell short at its last check."""
        short = short_starts(self.model, self.exact, self.optimal, deterministic=deterministic, first=self._short[deterministic])
        self._short[deterministic] = short
        return short is None

    def _on_step(self) -> bool:
        for at in self.compare_at:
            if self.num_timesteps - self.model.n_envs < at <= self.num_timesteps:
                start = time.perf_counter()
                self.compared[at] = self.compare()
                self.check_time += time.perf_counter() - start
        every = self.check_every if self.num_timesteps <= 200 * self.check_every else 10 * self.check_every  # coarser late
        wanted = (self.steps_to_optimal, self.steps_to_optimal_deployed) if self.deployed else (self.steps_to_optimal,)
        if crossed(self, every) and None in wanted:
            start = time.perf_counter()
            if self.steps_to_optimal is None and self._optimal(deterministic=False):
                self.steps_to_optimal = self.num_timesteps
            if self.deployed and self.steps_to_optimal_deployed is None and self._optimal(deterministic=True):
                self.steps_to_optimal_deployed = self.num_timesteps
            self.check_time += time.perf_counter() - start
        return True


def policy_gaps(model, starts: np.ndarray, deterministic: bool = True, horizon: int = 1000, gamma: float | None = None, sparse: bool = False) -> np.ndarray:
    """Optimal minus achieved return of ``predict``'s policy from each start state of a
    multi-object pickup and place, all starts rolled out at once on the exact dynamics
    (:func:`csrl_envs.pickup_place_n.transition`); a pure query: the learner is not touched.

    ``gamma=None``: the undiscounted return of the dense rewards (the shortest tours);
    otherwise the ``gamma``-discounted return of the env's rewards (``sparse``: only the
    deliveries pay), against :func:`~csrl_envs.pickup_place_n.optimal_discounted_return`.
    """
    from csrl_envs.pickup_place_n import optimal_discounted_return, optimal_return, transition

    states = np.asarray(starts, dtype=np.int64).copy()
    alive = np.arange(len(states))
    returns = np.zeros(len(states))
    discount = 1.0
    for _ in range(horizon):
        if alive.size == 0:
            break
        actions = model.predict(states, deterministic=deterministic)[0]
        states, reward, terminated = transition(states, actions, sparse=sparse and gamma is not None)
        returns[alive] += discount * reward
        discount *= 1.0 if gamma is None else gamma
        states, alive = states[~terminated], alive[~terminated]
    optimal = optimal_return(starts) if gamma is None else optimal_discounted_return(starts, gamma, sparse)
    return optimal - returns


class GapCallback(BaseCallback):
    """Record the first step at which the deployment policy is optimal from every one of
    ``starts`` (multi-object pickup and place; :func:`policy_gaps` with ``gamma`` and ``sparse``
    every ``check_every`` steps, its time kept in ``check_time``)."""

    def __init__(self, starts: np.ndarray, check_every: int = 2000, gamma: float | None = None, sparse: bool = False) -> None:
        super().__init__()
        self.starts, self.gamma, self.sparse = starts, gamma, sparse
        self.check_every = check_every
        self.steps_to_optimal_deployed: int | None = None
        self.check_time = 0.0

    def _on_step(self) -> bool:
        if self.steps_to_optimal_deployed is None and crossed(self, self.check_every):
            start = time.perf_counter()
            if np.all(policy_gaps(self.model, self.starts, gamma=self.gamma, sparse=self.sparse) <= 1e-9):
                self.steps_to_optimal_deployed = self.num_timesteps
            self.check_time += time.perf_counter() - start
        return True


def greedy_gaps(model, starts: np.ndarray, horizon: int = 1000) -> np.ndarray:
    """Optimal minus achieved return of the model's policy from each start state of a
    multi-object pickup and place, learning off (the model must not be trained further)."""
    from csrl_envs.pickup_place_n import PickupPlaceNEnv, optimal_return

    env = PickupPlaceNEnv(n_objects=(starts.shape[1] - 1) // 3)
    gaps = np.empty(len(starts))
    model.core.epsilon = 0.0  # the greedy policy: no epsilon-greedy exploration
    for k, start in enumerate(starts):
        obs, _ = env.reset(seed=0, options={"state": start.tolist()})
        model.core.reset_tasks()
        total = 0.0
        for _ in range(horizon):
            obs, r, term, _, _ = env.step(model.core.act(obs.tolist()))
            total += r
            if term:
                break
        gaps[k] = optimal_return(start[None])[0] - total
    return gaps


def normalized(returns: np.ndarray | float, optimal: float, random: float) -> np.ndarray:
    """``(R - R_random) / (R* - R_random)``: 0 for a uniformly random policy, 1 at the optimum."""
    return (np.asarray(returns, dtype=np.float64) - random) / (optimal - random)


def random_mean_return(env_id: str, episodes: int = 30, seed: int = 0, env_kwargs: dict | None = None, wrapper=None) -> float:
    """Mean return of a uniformly random policy over ``episodes`` episodes (seeded)."""
    env = gym.make(env_id, **(env_kwargs or {}))
    if wrapper is not None:
        env = wrapper(env)
    rng = np.random.default_rng(seed)
    total = 0.0
    for episode in range(episodes):
        env.reset(seed=seed + episode)
        done = False
        while not done:
            _, reward, terminated, truncated, _ = env.step(int(rng.integers(env.action_space.n)))
            total += float(reward)
            done = terminated or truncated
    return total / episodes
