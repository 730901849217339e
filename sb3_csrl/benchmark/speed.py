"""CSRL's own cost per step, against the cost of stepping the env: ``make bench-speed``.

``python -m sb3_csrl.benchmark.speed [--steps 30000] [--seeds 1,2,3] [--env CSRL/PickupPlace-v0] [--max-ratio R]``

For each seed, in one process, alternating: the CPU time of ``steps`` random actions through
SB3's ``make_vec_env`` (the floor: what any SB3 algorithm pays to step the env) and of
``CSRL(env, seed).learn(steps)``. Prints microseconds per step and their ratio. The ratio
is the figure to compare across commits and machines; absolute times vary with the load.
Beside them, the same ``learn`` loop around a learner that learns nothing and takes a fixed
draw of actions (``loop``: random ones; ``loop*``: CSRL's own, recorded in an untimed run of
the same seed, so with CSRL's many more episodes and their resets): SB3's loop, the VecEnv and
the checks of each observation and reward, without CSRL. ``own`` is CSRL's ``learn`` less
``loop*``: the cost of acting, counting and planning, and what interleaving them with the
env's steps costs the loop.
A short run first compiles the kernels (numba caches them per checkout), so that no row
pays for compiling. With ``--max-ratio`` the command fails (exit 1) when the median ratio is
above it: CI's guard against a slowdown nobody measured (``make bench-speed-check``).
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def floor_per_step(env_id: str, steps: int, seed: int) -> float:
    """CPU seconds per step of random actions through ``make_vec_env`` (one env)."""
    from stable_baselines3.common.env_util import make_vec_env

    import sb3_csrl  # noqa: F401  (registers the environments)

    env = make_vec_env(env_id, n_envs=1, seed=seed)
    env.reset()
    actions = np.random.default_rng(seed).integers(env.action_space.n, size=(steps, 1))
    start = time.process_time()
    for action in actions:
        env.step(action)
    env.close()
    return (time.process_time() - start) / steps


def learn_per_step(env_id: str, steps: int, seed: int) -> tuple[float, int]:
    """(CPU seconds per step of CSRL's ``learn``, episodes it finished)."""
    from sb3_csrl import CSRL

    model = CSRL(env_id, seed=seed)
    start = time.process_time()
    model.learn(steps)
    return (time.process_time() - start) / steps, model._episode_num


def csrl_actions(env_id: str, steps: int, seed: int) -> list[int]:
    """The actions ``CSRL(env_id, seed).learn(steps)`` takes (an untimed run)."""
    from sb3_csrl import CSRL

    model = CSRL(env_id, seed=seed)
    taken: list[int] = []
    act_all = model.core.act_all

    def recorded(states, envs=None):
        actions = act_all(states, envs)
        taken.extend(actions)
        return actions

    model.core.act_all = recorded  # on this instance alone
    model.learn(steps)
    return taken


def loop_per_step(env_id: str, steps: int, seed: int, actions: list[int] | None = None) -> tuple[float, int]:
    """(CPU seconds per step of CSRL's ``learn`` loop around a learner that learns nothing and
    takes ``actions`` (default: a random draw), episodes it finished): what the loop costs
    without CSRL."""
    from sb3_csrl import CSRL

    model = CSRL(env_id, seed=seed)
    if actions is None:
        actions = np.random.default_rng(seed).integers(model.action_space.n, size=steps).tolist()
    actions = iter([*actions, 0])
    core = model.core  # its acting and learning replaced on this instance alone
    core.act_all = lambda states, envs=None: [next(actions) for _ in states]
    core.observe = lambda *args, **kwargs: None
    core.acting_state = lambda: None
    start = time.process_time()
    model.learn(steps)
    return (time.process_time() - start) / steps, model._episode_num


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sb3_csrl.benchmark.speed", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=30_000)
    parser.add_argument("--seeds", default="1,2,3", help="comma-separated seeds, one row each")
    parser.add_argument("--env", default="CSRL/PickupPlace-v0")
    parser.add_argument("--max-ratio", type=float, default=None, help="fail (exit 1) when the median ratio is above this")
    args = parser.parse_args(argv)
    learn_per_step(args.env, 2_000, 0)  # compile the kernels (cached per checkout) before anything is timed
    print(f"{args.env}, {args.steps} steps per row, CPU time")
    print(
        f"  {'seed':>4} {'floor us/step':>14} {'loop us/step':>13} {'loop* us/step':>14} {'CSRL us/step':>13} {'ratio':>6} "
        f"{'own us/step':>12} {'episodes':>9}"
    )
    ratios = []
    for seed in (int(s) for s in args.seeds.split(",")):
        taken = csrl_actions(args.env, args.steps, seed)
        floor = floor_per_step(args.env, args.steps, seed)
        loop = loop_per_step(args.env, args.steps, seed)[0]
        loop_csrl = loop_per_step(args.env, args.steps, seed, taken)[0]
        learn, episodes = learn_per_step(args.env, args.steps, seed)
        ratios.append(learn / floor)
        print(
            f"  {seed:>4} {floor * 1e6:>14.1f} {loop * 1e6:>13.1f} {loop_csrl * 1e6:>14.1f} {learn * 1e6:>13.1f} {learn / floor:>6.2f} "
            f"{(learn - loop_csrl) * 1e6:>12.1f} {episodes:>9}", flush=True,
        )
    median = float(np.median(ratios))
    print(f"  median ratio {median:.2f}")
    if args.max_ratio is not None and median > args.max_ratio:
        print(f"  the median ratio {median:.2f} is above --max-ratio {args.max_ratio}: CSRL's learn got slower against the env's own cost")
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
