"""A slow simulator in ``SubprocVecEnv`` workers: CSRL's wall time with 1 and with n envs.

``python -m sb3_csrl.benchmark.slow_sim [--steps 8000] [--n-envs 1,4] [--sleep-ms 2]``

Every env step of ``CSRL/PickupPlace-v0`` sleeps ``--sleep-ms`` (a stand-in for a physics
simulator such as the paper's Webots); each row trains CSRL for the same total steps with its
envs in ``SubprocVecEnv`` workers, and prints the wall time, the steps per second and the
speed-up over the first row, with the machine's CPU count. With n envs the n sleeps overlap,
while CSRL counts and plans in the main process; what is left of the speed-up is bounded by
the cores and by CSRL's own time per step.
"""

from __future__ import annotations

import argparse
import os
import time
from typing import Any

import gymnasium as gym


class SlowStep(gym.Wrapper):
    """Sleep ``seconds`` in every ``step`` (the env's dynamics unchanged)."""

    def __init__(self, env: gym.Env, seconds: float = 0.002) -> None:
        super().__init__(env)
        self.seconds = seconds

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        time.sleep(self.seconds)
        return self.env.step(action)


def wall_time(n_envs: int, steps: int, seconds: float, seed: int = 0) -> tuple[float, int]:
    """(wall seconds, steps learned) of CSRL on ``n_envs`` slow envs in ``SubprocVecEnv`` workers."""
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import SubprocVecEnv

    from sb3_csrl import CSRL

    # the module in the id: SB3's forkserver workers import nothing of ours (see the guide)
    env = make_vec_env("sb3_csrl:CSRL/PickupPlace-v0", n_envs=n_envs, seed=seed, vec_env_cls=SubprocVecEnv,
                       wrapper_class=SlowStep, wrapper_kwargs={"seconds": seconds})
    try:
        model = CSRL(env, seed=seed)
        start = time.perf_counter()
        model.learn(steps)
        return time.perf_counter() - start, model.num_timesteps
    finally:
        env.close()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sb3_csrl.benchmark.slow_sim", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=8_000, help="total env steps per row (all envs)")
    parser.add_argument("--n-envs", default="1,4", help="comma-separated numbers of envs, one row each")
    parser.add_argument("--sleep-ms", type=float, default=2.0, help="milliseconds every env step sleeps")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    counts = [int(n) for n in args.n_envs.split(",")]
    print(f"CSRL on CSRL/PickupPlace-v0, every step sleeping {args.sleep_ms:g} ms, SubprocVecEnv, {args.steps} steps per row; "
          f"{os.cpu_count()} CPUs")
    print(f"  {'n_envs':>6} {'steps':>7} {'wall s':>8} {'steps/s':>8} {'speed-up':>9}")
    first = None
    for n in counts:
        wall, steps = wall_time(n, args.steps, args.sleep_ms / 1000, args.seed)
        first = first or wall
        print(f"  {n:>6} {steps:>7} {wall:>8.2f} {steps / wall:>8.0f} {first / wall:>8.2f}x", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
