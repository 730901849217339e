"""Benchmark: CSRL on the robot pickup-and-place problem, measured against the exact optimum.

For each seed, CSRL trains for 1000 episodes; the command prints

- steps until the greedy policy is optimal from every start state (checked against the
  environment's exact model every ``--check-every`` steps; the check's own time is not
  counted in the wall time),
- accumulated reward over the 1000 episodes against 1000 times the optimal mean return,
- wall time per run (SB3's loop included).

Usage: ``csrl-benchmark --seeds 10`` (or ``python -m sb3_csrl.benchmark.pickup_place``).
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, StopTrainingOnMaxEpisodes

from csrl_envs.pickup_place import pickup_place_exact_model
from csrl_envs.exact import ExactModel
from sb3_csrl import CSRL


def greedy_table(model: CSRL, exact: ExactModel) -> np.ndarray:
    """The model's greedy action in every state of the exact model (vectorized)."""
    return model.core.greedy_actions(exact.features(np.arange(exact.n_states)))


def is_optimal(model: CSRL, exact: ExactModel, optimal: np.ndarray, horizon: int = 1000, atol: float = 1e-9) -> bool:
    """True if following the greedy policy earns the optimal return from every start state.

    All starts are rolled out at once on the exact model; the check stops at the first
    start whose return so far plus the optimal value of where it stands falls short of
    its optimal value (it can no longer be optimal).
    """
    table = greedy_table(model, exact)
    target = optimal[exact.initial_states]
    states = exact.initial_states.copy()
    returns = np.zeros(len(states))
    for _ in range(horizon):
        actions = table[states]
        returns += exact.reward[states, actions]
        ended = exact.terminated[states, actions]
        states = exact.next_state[states, actions]
        bound = returns + np.where(ended, 0.0, optimal[states])
        if np.any(bound < target - atol):
            return False
        keep = ~ended
        if not keep.any():
            return True
        states, returns, target = states[keep], returns[keep], target[keep]
    return False


class OptimalityCallback(BaseCallback):
    """Record the first step at which the greedy policy is optimal from every start state."""

    def __init__(self, exact: ExactModel, check_every: int = 100) -> None:
        super().__init__()
        self.exact = exact
        self.optimal = exact.optimal_values()
        self.check_every = check_every
        self.steps_to_optimal: int | None = None
        self.check_time = 0.0

    def _on_step(self) -> bool:
        if self.steps_to_optimal is None and self.num_timesteps % self.check_every == 0:
            start = time.perf_counter()
            if is_optimal(self.model, self.exact, self.optimal):
                self.steps_to_optimal = self.num_timesteps
            self.check_time += time.perf_counter() - start
        return True


@dataclass
class RunResult:
    seed: int
    steps_to_optimal: int | None
    accumulated_reward: float
    episodes: int
    steps: int
    wall_time: float
    final_optimal: bool


def run(seed: int, episodes: int = 1000, m: int = 1, check_every: int = 100, **csrl_kwargs) -> RunResult:
    """Train CSRL on CSRL/PickupPlace-v0 for ``episodes`` episodes with one seed."""
    exact = pickup_place_exact_model()
    env = gym.make("CSRL/PickupPlace-v0")
    optimality = OptimalityCallback(exact, check_every)
    start = time.perf_counter()
    model = CSRL(env, m=m, seed=seed, **csrl_kwargs)
    model.learn(
        total_timesteps=10_000_000,
        callback=CallbackList([optimality, StopTrainingOnMaxEpisodes(episodes)]),
        log_interval=None,
    )
    wall = time.perf_counter() - start - optimality.check_time
    rewards = model.env.env_method("get_episode_rewards")[0]
    return RunResult(
        seed=seed,
        steps_to_optimal=optimality.steps_to_optimal,
        accumulated_reward=float(np.sum(rewards[:episodes])),
        episodes=len(rewards),
        steps=model.num_timesteps,
        wall_time=wall,
        final_optimal=is_optimal(model, exact, optimality.optimal),
    )


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, default=10, help="number of seeds (0..N-1)")
    parser.add_argument("--episodes", type=int, default=1000)
    parser.add_argument("--m", type=int, default=1, help="exploration threshold")
    parser.add_argument("--check-every", type=int, default=100, help="steps between optimality checks")
    args = parser.parse_args(argv)

    exact = pickup_place_exact_model()
    optimal_mean = exact.optimal_mean_return()
    # Warm numba's compiled planner so the first seed is not charged for compilation.
    CSRL(gym.make("CSRL/PickupPlace-v0"), seed=0).learn(200)

    print(f"CSRL on CSRL/PickupPlace-v0, m={args.m}, {args.seeds} seeds, {args.episodes} episodes")
    print(f"{'seed':>4} {'steps to optimal':>17} {'accumulated reward':>19} {'steps':>7} {'wall s':>7} {'optimal at end':>15}")
    results = []
    for seed in range(args.seeds):
        r = run(seed, args.episodes, args.m, args.check_every)
        results.append(r)
        print(
            f"{r.seed:>4} {r.steps_to_optimal if r.steps_to_optimal is not None else 'never':>17} "
            f"{r.accumulated_reward:>19.0f} {r.steps:>7} {r.wall_time:>7.2f} {str(r.final_optimal):>15}"
        )
    reached = [r.steps_to_optimal for r in results if r.steps_to_optimal is not None]
    acc = np.array([r.accumulated_reward for r in results])
    wall = np.array([r.wall_time for r in results])
    print()
    if reached:
        print(
            f"steps to optimal (resolution {args.check_every}): median {int(np.median(reached))}, "
            f"min {min(reached)}, max {max(reached)}  ({len(reached)}/{len(results)} runs optimal)"
        )
    else:
        print("steps to optimal: no run reached the optimal policy")
    print(
        f"accumulated reward over {args.episodes} episodes: mean {acc.mean():.0f} (min {acc.min():.0f}, max {acc.max():.0f}); "
        f"exact optimum {args.episodes * optimal_mean:.0f} ({args.episodes} x optimal mean return {optimal_mean:.4f})"
    )
    print(f"wall time per run: median {np.median(wall):.2f} s, min {wall.min():.2f} s, max {wall.max():.2f} s")


if __name__ == "__main__":
    main()
