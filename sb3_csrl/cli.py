"""``csrl-train``: train CSRL (or a baseline) on a registered environment and show the result.

Trains, then prints the evaluated mean return next to the optimal one (exactly, over
every start state, when the environment exposes ``exact_model()``; otherwise with SB3's
``evaluate_policy``), writes a TensorBoard log and a learning-curve PNG, and saves the
model.

Example: ``csrl-train --env CSRL/PickupPlace-v0 --timesteps 50000`` (``--algo factored_rmax``,
``factored_epsilon_greedy`` or ``rmaxq`` for the baselines: the ids of ``sb3_csrl.ALGORITHMS``).
An env that carries no hierarchy takes one from ``--wrapper module:callable`` (e.g.
``--env Taxi-v4 --wrapper csrl_envs.taxi:TaxiHierarchy``) or ``--hierarchy module:object``,
or runs the flat default (R-MAX) given ``--r-max``.
"""

from __future__ import annotations

import argparse
import importlib
import os
import time
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor

import sb3_csrl
from sb3_csrl.factored_rmax import FactoredRMAX
from sb3_csrl.hierarchy import Hierarchy, HierarchyError
from sb3_csrl.maxq import MaxQHierarchy
from sb3_csrl.rmaxq import RMAXQ
from sb3_csrl.wrappers import find_dbn, find_hierarchy, find_maxq_hierarchy



def moving_mean(values: np.ndarray, window: int) -> np.ndarray:
    """Trailing mean of the last ``window`` values at each index from ``window - 1`` on."""
    values = np.asarray(values, dtype=np.float64)
    if window < 1 or len(values) < window:
        return np.empty(0)
    csum = np.cumsum(np.insert(values, 0, 0.0))
    return (csum[window:] - csum[:-window]) / window


def zoom_limits(returns: np.ndarray, optimal: float | None, smooth: np.ndarray | None = None) -> tuple[float, float]:
    """The y-range of the zoomed panel: where the episode returns of the run's second half
    lie (5th to 95th percentile), widened to hold the optimum and the moving mean there."""
    returns = np.asarray(returns, dtype=np.float64)
    late = returns[len(returns) // 2 :]
    points = [np.percentile(late, 5), np.percentile(late, 95)] if len(late) else []
    if smooth is not None and len(smooth):
        late_smooth = smooth[len(smooth) // 2 :]
        points += [float(late_smooth.min()), float(late_smooth.max())]
    if optimal is not None:
        points.append(optimal)
    if not points:
        return -1.0, 1.0
    lo, hi = float(min(points)), float(max(points))
    pad = max(0.08 * (hi - lo), 1.0)
    return lo - pad, hi + pad


def plot_learning_curve(
    returns: np.ndarray,
    path: str,
    title: str,
    optimal: float | None = None,
    window: int = 20,
    lengths: np.ndarray | None = None,
) -> None:
    """Episode returns and their moving mean on a linear axis, with the optimal mean return
    (dashed) if known.

    Two panels share the x axis: the top one shows every return (the early, exploring
    episodes are far below the optimum), the bottom one zooms on the converged part: the
    y-range where the returns of the run's second half lie (5th to 95th percentile), with
    the optimum. Both draw the moving mean over ``window`` episodes and over ``5 * window``
    (the per-episode returns vary with the start state, so the longer mean is the one that
    settles on the optimum). The x axis is env steps when ``lengths`` (each episode's
    length) is given, else episodes: in steps the few long exploring episodes take the room
    their experience deserves.

    :param returns: each episode's return, in order
    :param path: the PNG to write
    :param title: the figure's title
    :param optimal: the optimal mean return (e.g. over every start state), or ``None``
    :param window: episodes in the moving mean
    :param lengths: each episode's length in env steps (``None``: x in episodes)
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    returns = np.asarray(returns, dtype=np.float64)
    if lengths is not None and len(lengths) == len(returns):
        x = np.cumsum(np.asarray(lengths, dtype=np.int64))
        xlabel = "env steps"
    else:
        x = np.arange(1, len(returns) + 1)
        xlabel = "episode"
    smooth = moving_mean(returns, window)

    long_window = 5 * window
    long_smooth = moving_mean(returns, long_window)
    fig, (top, zoom) = plt.subplots(2, 1, figsize=(7.5, 6.4), sharex=True, gridspec_kw={"height_ratios": [1, 1.15]})
    lo, hi = zoom_limits(returns, optimal, long_smooth if len(long_smooth) else smooth)
    top.plot(x, returns, color="0.65", linewidth=0.6, marker=".", markersize=3, label="episode return")
    zoom.plot(x, returns, color="0.6", linestyle="none", marker=".", markersize=2.5, alpha=0.45)
    for ax in (top, zoom):
        if len(smooth):
            ax.plot(x[window - 1 :], smooth, color="C0", linewidth=1.0, alpha=0.8, label=f"mean of the last {window} episodes")
        if len(long_smooth):
            ax.plot(x[long_window - 1 :], long_smooth, color="C1", linewidth=2.2, label=f"mean of the last {long_window} episodes")
        if optimal is not None:
            ax.axhline(optimal, color="C3", linestyle="--", linewidth=1.5, label=f"optimal mean return ({optimal:.2f})")
        ax.grid(alpha=0.3)
        ax.set_ylabel("return")
    if len(returns):
        full_lo = min(float(returns.min()), lo)
        full_hi = max(float(returns.max()), hi)
        pad = 0.04 * (full_hi - full_lo)
        top.set_ylim(full_lo - pad, full_hi + pad)
        top.set_xlim(0, float(x[-1]) * 1.01)
    top.set_title("every episode", fontsize=10)
    top.legend(loc="lower right", fontsize=8)
    zoom.set_ylim(lo, hi)
    zoom.set_title(f"zoom: where the second half's returns lie ({lo:.0f} to {hi:.0f}), the converged part", fontsize=10)
    zoom.set_xlabel(xlabel)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def import_object(spec: str) -> Any:
    """The object ``module:name`` (or rl-zoo's ``module.name``) names, for ``--wrapper`` and
    ``--hierarchy``; an ``argparse`` error (exit code 2) saying what could not be imported."""
    module_name, sep, name = spec.partition(":")
    if not sep:
        module_name, _, name = spec.rpartition(".")
    if not module_name or not name:
        raise argparse.ArgumentTypeError(f"{spec!r} is not module:name (e.g. csrl_envs.taxi:TaxiHierarchy)")
    try:
        obj: Any = importlib.import_module(module_name)
    except ImportError as e:
        raise argparse.ArgumentTypeError(f"{spec!r}: cannot import module {module_name!r} ({e})") from None
    for part in name.split("."):
        if not hasattr(obj, part):
            raise argparse.ArgumentTypeError(f"{spec!r}: module {module_name!r} has no attribute {name!r}")
        obj = getattr(obj, part)
    return obj


def _callable_object(spec: str) -> Callable[..., Any]:
    """``--wrapper``: an imported callable (the wrapper class or function)."""
    obj = import_object(spec)
    if not callable(obj):
        raise argparse.ArgumentTypeError(f"{spec!r} is a {type(obj).__name__}, not a callable env -> wrapped env")
    return obj


def _hierarchy_object(spec: str) -> Hierarchy | MaxQHierarchy:
    """``--hierarchy``: an imported Hierarchy or MaxQHierarchy, or what an imported callable returns."""
    obj = import_object(spec)
    if callable(obj) and not isinstance(obj, (Hierarchy, MaxQHierarchy)):
        obj = obj()
    if not isinstance(obj, (Hierarchy, MaxQHierarchy)):
        raise argparse.ArgumentTypeError(
            f"{spec!r} gave a {type(obj).__name__}; it must be a sb3_csrl.Hierarchy (csrl, factored_*) or a "
            f"sb3_csrl.MaxQHierarchy (rmaxq), or a callable returning one"
        )
    return obj


def _wrapper_hint(env_id: str, maxq: bool) -> str:
    """The ``--wrapper`` this package ships for a gymnasium id, as a hint, or ``''``."""
    import csrl_envs

    shipped = csrl_envs.GYMNASIUM_WRAPPERS.get(env_id)
    return f" (for {env_id}: --wrapper {shipped[1 if maxq else 0]})" if shipped else ""


def make_env(env_id: str, wrapper: Callable[[gym.Env], gym.Env] | None) -> gym.Env:
    """``gym.make(env_id)``, through ``wrapper`` if given (the training and the evaluation env alike)."""
    env = gym.make(env_id)
    if wrapper is not None:
        env = wrapper(env)
        if not isinstance(env, gym.Env):
            raise HierarchyError(f"--wrapper returned a {type(env).__name__}, not a gymnasium env")
    return env


def algorithm_kwargs(
    algo: type, env: gym.Env, env_id: str, hierarchy: Hierarchy | MaxQHierarchy | None, r_max: float | None
) -> dict[str, Any]:
    """The keyword arguments ``hierarchy``/``maxq_hierarchy`` and ``r_max`` of ``algo`` on ``env``,
    checked first so that what is missing (a hierarchy, a DBN, r_max) is said in the command's
    own terms (``--hierarchy``, ``--wrapper``, ``--r-max``) instead of in the constructor's."""
    name = algo.__name__
    kwargs: dict[str, Any] = {} if r_max is None else {"r_max": r_max}
    if issubclass(algo, RMAXQ):
        if hierarchy is not None and not isinstance(hierarchy, MaxQHierarchy):
            raise HierarchyError(f"--hierarchy gave a {type(hierarchy).__name__}; {name} needs a sb3_csrl.MaxQHierarchy")
        maxq = hierarchy if hierarchy is not None else find_maxq_hierarchy(env)  # may say why there is none
        if maxq is None:
            raise HierarchyError(
                f"{env_id} carries no MAXQ hierarchy (env.metadata['csrl_maxq_hierarchy']), which {name} needs: give "
                f"--hierarchy module:object (a MaxQHierarchy) or --wrapper module:callable{_wrapper_hint(env_id, True)}"
            )
        if hierarchy is not None:
            kwargs["maxq_hierarchy"] = hierarchy
        if r_max is None and maxq.r_max is None:
            raise HierarchyError("the MAXQ hierarchy has no r_max (the largest one-step reward): give --r-max R")
        return kwargs
    if hierarchy is not None and not isinstance(hierarchy, Hierarchy):
        raise HierarchyError(f"--hierarchy gave a {type(hierarchy).__name__}; {name} needs a sb3_csrl.Hierarchy")
    carried = hierarchy if hierarchy is not None else find_hierarchy(env)
    if hierarchy is not None:
        kwargs["hierarchy"] = hierarchy
    if issubclass(algo, FactoredRMAX) and (carried is None or carried.dbn is None) and find_dbn(env) is None:
        raise HierarchyError(
            f"{env_id} carries no DBN (env.metadata['csrl_dbn']), which {name} needs: give --wrapper module:callable "
            f"returning HierarchyWrapper(env, hierarchy, dbn=...){_wrapper_hint(env_id, False)}, or --hierarchy "
            f"module:object with Hierarchy(..., dbn=...)"
        )
    if r_max is None and carried is None:
        raise HierarchyError(
            f"no hierarchy found: {env_id} carries none (env.metadata['csrl_hierarchy']), so {name} would run the flat "
            f"default (one task over every feature), and r_max (the largest one-step reward) is unknown: give --r-max R "
            f"for the flat default, or a hierarchy with --wrapper module:callable{_wrapper_hint(env_id, False)} or "
            f"--hierarchy module:object"
        )
    if r_max is None and carried.r_max is None:
        raise HierarchyError("the hierarchy has no r_max (the largest one-step reward): give --r-max R")
    return kwargs


def stats_line(stats: dict[str, float]) -> str | None:
    """The learning figures of a model's ``core.stats()`` worth a line: CSRL's known parent-action
    pairs and re-plans, R-MAXQ's known (state, action) pairs and solves; ``None`` for others."""
    if "known_fraction" in stats:
        return (
            f"  known parent-action pairs {stats['known_fraction']:.1%}, {int(stats['replans'])} re-plans "
            f"({stats['planning_time']:.2f} s planning)"
        )
    if "known_pairs" in stats:
        return (
            f"  known (state, action) pairs {int(stats['known_pairs'])} of {int(stats['visited_pairs'])} visited, "
            f"{int(stats['solves'])} solves ({stats['planning_time']:.2f} s planning)"
        )
    return None


def train_main(argv: list[str] | None = None) -> None:
    """The ``csrl-train`` command: train, print the result next to the optimum, save (see the module docstring)."""
    parser = argparse.ArgumentParser(prog="csrl-train", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="CSRL/PickupPlace-v0", help="registered gymnasium id")
    parser.add_argument("--algo", default="csrl", choices=list(sb3_csrl.ALGORITHMS))
    parser.add_argument("--timesteps", type=int, default=50_000)
    parser.add_argument("--m", type=int, default=1, help="exploration threshold")
    parser.add_argument("--gamma", type=float, default=0.99)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--r-max", type=float, default=None,
                        help="the largest one-step reward (default: the hierarchy's; needed for an env without one)")
    parser.add_argument("--hierarchy", type=_hierarchy_object, default=None, metavar="MODULE:OBJECT",
                        help="a sb3_csrl.Hierarchy (rmaxq: a MaxQHierarchy), or a callable returning one")
    parser.add_argument("--wrapper", type=_callable_object, default=None, metavar="MODULE:CALLABLE",
                        help="called with the gym env, returns the env to train and evaluate on "
                             "(e.g. csrl_envs.taxi:TaxiHierarchy for Taxi-v4)")
    parser.add_argument("--tensorboard-log", default="runs", help="TensorBoard folder ('' for none)")
    parser.add_argument("--out", default="results", help="folder for the learning curve and the saved model")
    parser.add_argument("--eval-episodes", type=int, default=100)
    parser.add_argument("--progress-bar", action="store_true")
    args = parser.parse_args(argv)

    algo = sb3_csrl.ALGORITHMS[args.algo]
    try:  # what the env and the options lack is a usage error: one line, exit code 2
        env = make_env(args.env, args.wrapper)
        kwargs = algorithm_kwargs(algo, env, args.env, args.hierarchy, args.r_max)
        model = algo(env, m=args.m, gamma=args.gamma, seed=args.seed, tensorboard_log=args.tensorboard_log or None, verbose=0, **kwargs)
    except (gym.error.Error, ValueError) as e:  # HierarchyError is a ValueError
        parser.error(f"{algo.__name__} on {args.env}: {e}")
    os.makedirs(args.out, exist_ok=True)
    print(f"Training {algo.__name__} on {args.env} for {args.timesteps} steps (m={args.m}, gamma={args.gamma}, seed={args.seed})")
    start = time.perf_counter()
    model.learn(total_timesteps=args.timesteps, progress_bar=args.progress_bar)
    wall = time.perf_counter() - start
    returns = np.asarray(model.env.env_method("get_episode_rewards")[0], dtype=np.float64)
    lengths = np.asarray(model.env.env_method("get_episode_lengths")[0], dtype=np.int64)
    print(f"  {model.num_timesteps} steps, {len(returns)} episodes in {wall:.1f} s")
    core = getattr(model, "core", None)
    line = stats_line(core.stats()) if core is not None else None
    if line is not None:
        print(line)

    optimal = None
    exact_model = getattr(env.unwrapped, "exact_model", None)
    if exact_model is not None and env.observation_space == env.unwrapped.observation_space:  # not under a decoder
        exact = exact_model()
        optimal = exact.optimal_mean_return()
        for name, deterministic in (("Deployment policy", True), ("Exploring policy ", False)):
            achieved = float(exact.evaluate(lambda features: model.predict(features, deterministic=deterministic)[0]).mean())
            print(f"{name} (predict deterministic={deterministic}), exact mean return over all "
                  f"{len(exact.initial_states)} start states: {achieved:.4f}   (optimal {optimal:.4f})")
    eval_env = Monitor(make_env(args.env, args.wrapper))
    eval_env.reset(seed=args.seed)  # the same evaluation starts on every run with this seed
    mean, std = evaluate_policy(model, eval_env, n_eval_episodes=args.eval_episodes, deterministic=True)
    print(f"evaluate_policy over {args.eval_episodes} episodes: {mean:.2f} +/- {std:.2f}"
          + (f"   (optimal mean {optimal:.2f})" if optimal is not None else ""))

    name = args.env.replace("/", "_")
    png = os.path.join(args.out, f"{name}_learning_curve.png" if args.algo == "csrl" else f"{name}_{args.algo}_learning_curve.png")
    plot_learning_curve(returns, png, f"{algo.__name__} on {args.env} (m={args.m}, seed {args.seed})", optimal, lengths=lengths)
    model_path = os.path.join(args.out, f"{args.algo}_{name}.zip")
    model.save(model_path)
    print(f"Learning curve: {png}")
    print(f"Saved model:    {model_path}")
    if args.tensorboard_log:
        print(f"TensorBoard:    tensorboard --logdir {args.tensorboard_log}")


if __name__ == "__main__":
    train_main()
