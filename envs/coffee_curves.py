"""``python -m csrl_envs.coffee_curves``: CSRL on the coffee robot (``CSRL/Coffee-v0``), the
deployment policy's exact gap to the optimum against env steps.

For several thresholds ``m``, the flat default (one task over every feature: R-MAX) against the
env's hierarchy, with and without parent learning, over a few seeds: every tenth of a run the
deployment policy (``predict(obs, deterministic=True)``, queried inside ``learn``, which it
leaves as it was) is scored exactly on the true model (:func:`csrl_envs.coffee.policy_return`),
and the command prints, per ``m``, the median and range over the seeds of "% below the
optimum", ``100 (V* - V^pi) / |V*|`` from the start distribution. Seeded: the same arguments
print the same numbers. The docs page *Stochastic domains and choosing m* shows its output.
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

import gymnasium as gym
import numpy as np

from .coffee import REWARD_DELIVERED, all_states, hierarchy_optimum, optimal_mean_return, policy_return
#: The rows of the curves: name -> (hierarchy: the env's or the flat default, parent learning).
CONFIGS = {
    "flat": ("flat", False),
    "flat_parents": ("flat", True),
    "hierarchy": ("hierarchy", False),
    "hierarchy_parents": ("hierarchy", True),
}
DEFAULT_CONFIGS = ("flat", "hierarchy", "hierarchy_parents")
#: Step budget per m (more samples a pair need more steps); ``--steps`` sets one budget for all.
DEFAULT_BUDGETS = {1: 10_000, 2: 15_000, 5: 25_000, 10: 40_000, 20: 60_000}
DEFAULT_M = (1, 5, 20)
DEFAULT_SEEDS = 2
CHECKPOINTS = 10  # evaluations per run, evenly spaced


def make_model(config: str, m: int, seed: int, **settings: Any):
    """CSRL on ``CSRL/Coffee-v0`` for a row of :data:`CONFIGS`: the env's hierarchy or the flat
    default (one task over every feature, R-MAX), with or without parent learning."""
    from sb3_csrl import CSRL, Hierarchy

    if config not in CONFIGS:
        raise ValueError(f"unknown configuration {config!r}; the configurations are {list(CONFIGS)}")
    kind, parents = CONFIGS[config]
    env = gym.make("CSRL/Coffee-v0")
    hierarchy = Hierarchy.flat(env.observation_space, env.action_space, r_max=REWARD_DELIVERED) if kind == "flat" else None
    return CSRL(env, m=m, seed=seed, hierarchy=hierarchy, parent_learning=parents, **settings)


def gap_curve(config: str, m: int, seed: int, steps: int, checkpoints: int = CHECKPOINTS) -> dict[str, Any]:
    """One run: the deployment policy's exact % below the optimum after every ``steps //
    checkpoints`` env steps (queried inside ``learn``: ``predict`` is a pure query), and the
    learner's figures at the end."""
    from stable_baselines3.common.callbacks import BaseCallback

    optimum = optimal_mean_return()
    every = max(1, steps // checkpoints)
    states = all_states()
    curve: list[tuple[int, float]] = []

    class Evaluate(BaseCallback):
        def _on_step(self) -> bool:
            if self.num_timesteps % every == 0:
                policy = self.model.predict(states, deterministic=True)[0]
                curve.append((self.num_timesteps, 100.0 * (optimum - policy_return(policy)) / abs(optimum)))
            return True

    model = make_model(config, m, seed)
    start = time.perf_counter()
    model.learn(steps, callback=Evaluate())
    seconds = time.perf_counter() - start
    stats = model.core.stats()
    exploring = model.predict(states, deterministic=False)[0]  # the policy learn acts with (R-MAX's)
    return {"config": config, "m": m, "seed": seed, "curve": curve, "seconds": seconds,
            "exploring": 100.0 * (optimum - policy_return(exploring)) / abs(optimum),
            "known_fraction": stats["known_fraction"], "threshold_raises": stats["threshold_raises"],
            "parents_pruned": stats.get("parents_pruned", 0.0), "episodes": model._episode_num}


def _cell(values: list[float]) -> str:
    values = sorted(values)
    return f"{np.median(values):6.1f} [{values[0]:.1f}, {values[-1]:.1f}]"


def curves_table(runs: list[dict[str, Any]]) -> str:
    """Per m, the median [min, max] over seeds of % below the optimum at each checkpoint, one row
    per configuration, then at the end: the exploring policy's % below (``predict(obs,
    deterministic=False)``, what ``learn`` acts with), the known fraction, the stuck watch's
    threshold raises and the parent features pruned (medians)."""
    lines = []
    for m in sorted({r["m"] for r in runs}):
        of_m = [r for r in runs if r["m"] == m]
        steps = [s for s, _ in of_m[0]["curve"]]
        shown = steps[1::2] if len(steps) > 5 else steps
        lines.append(f"m={m}: % below the optimum, median [min, max] over {len({r['seed'] for r in of_m})} seeds")
        lines.append(f"  {'steps':18}" + "".join(f"{s:>24,}" for s in shown)
                     + f"{'explore':>9}{'known':>7}{'raises':>7}{'pruned':>7}{'s/run':>7}")
        for config in [c for c in CONFIGS if any(r["config"] == c for r in of_m)]:
            rs = [r for r in of_m if r["config"] == config]
            cells = [_cell([dict(r["curve"])[s] for r in rs]) for s in shown]
            lines.append(f"  {config:18}" + "".join(f"{c:>24}" for c in cells)
                         + f"{np.median([r['exploring'] for r in rs]):9.1f}"
                         + f"{np.median([r['known_fraction'] for r in rs]):7.2f}"
                         + f"{np.median([r['threshold_raises'] for r in rs]):7.0f}"
                         + f"{np.median([r['parents_pruned'] for r in rs]):7.0f}"
                         + f"{np.mean([r['seconds'] for r in rs]):7.1f}")
        lines.append("")
    return "\n".join(lines)


def plot_curves(runs: list[dict[str, Any]], path: str) -> None:
    """A PNG of the curves: a panel per m, the median over seeds per configuration with the
    seeds' range shaded, and the hierarchy's own cost (its best policy, :func:`~csrl_envs.coffee.hierarchy_optimum`) dotted."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FuncFormatter

    ms = sorted({r["m"] for r in runs})
    columns = min(3, len(ms))
    rows = -(-len(ms) // columns)
    fig, axes = plt.subplots(rows, columns, figsize=(4.4 * columns, 3.3 * rows), squeeze=False)
    own = hierarchy_cost()
    for ax, m in zip(axes.flat, ms):
        for config in CONFIGS:
            rs = [r for r in runs if r["m"] == m and r["config"] == config]
            if not rs:
                continue
            steps = [s for s, _ in rs[0]["curve"]]
            gaps = np.array([[g for _, g in r["curve"]] for r in rs])
            line, = ax.plot(steps, np.median(gaps, axis=0), label=config, marker="o", markersize=3)
            ax.fill_between(steps, gaps.min(axis=0), gaps.max(axis=0), color=line.get_color(), alpha=0.15)
        ax.axhline(own, color="grey", linewidth=1, linestyle=":", label="the hierarchy's best policy")
        ax.set_title(f"m = {m}")
        ax.set_xlabel("env steps")
        ax.set_yscale("symlog", linthresh=10)
        ax.set_ylim(0, None)
        ax.xaxis.set_major_formatter(FuncFormatter(lambda x, _: f"{x / 1000:g}k"))
        ax.grid(alpha=0.3)
    for ax in axes[:, 0]:
        ax.set_ylabel("% below the optimum")
    for ax in list(axes.flat)[len(ms):]:
        ax.axis("off")
    handles, labels = axes.flat[0].get_legend_handles_labels()
    (list(axes.flat)[len(ms)] if len(ms) < axes.size else axes.flat[0]).legend(handles, labels, loc="center", fontsize=9)
    fig.suptitle("CSRL/Coffee-v0: the deployment policy's exact % below the optimum (median and range over seeds)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def hierarchy_cost() -> float:
    """The % below the optimum of the best policy the env's hierarchy expresses."""
    optimum = optimal_mean_return()
    return 100.0 * (optimum - hierarchy_optimum()) / abs(optimum)


def _int_list(text: str) -> list[int]:
    try:
        values = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated whole numbers, got {text!r}") from None
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"expected whole numbers >= 1, got {text!r}")
    return values


def main(argv: list[str] | None = None) -> None:
    """``python -m csrl_envs.coffee_curves``: curves of the deployment policy's exact % below the optimum."""
    parser = argparse.ArgumentParser(
        prog="python -m csrl_envs.coffee_curves",
        description="CSRL on CSRL/Coffee-v0: the deployment policy's (predict, deterministic=True) exact % below the "
                    "optimum against env steps, for several m, flat against the hierarchy, with and without parent learning.")
    parser.add_argument("--m", type=_int_list, default=list(DEFAULT_M), help=f"thresholds m (default {','.join(map(str, DEFAULT_M))})")
    parser.add_argument("--seeds", type=int, default=DEFAULT_SEEDS, help=f"seeds 0..N-1 (default {DEFAULT_SEEDS})")
    parser.add_argument("--configs", default=",".join(DEFAULT_CONFIGS), help=f"comma-separated, of {list(CONFIGS)}")
    parser.add_argument("--steps", type=int, default=None,
                        help=f"env steps per run for every m (default per m: {DEFAULT_BUDGETS}, else 3000 m)")
    parser.add_argument("--plot", default=None, metavar="PNG", help="also draw the curves into this file")
    parser.add_argument("--json", default=None, metavar="PATH", help="also write every run's curve and figures as JSON")
    args = parser.parse_args(argv)
    configs = [c.strip() for c in args.configs.split(",") if c.strip()]
    unknown = [c for c in configs if c not in CONFIGS]
    if unknown or not configs:
        parser.error(f"unknown configurations {unknown}; choose from {list(CONFIGS)}")
    if args.seeds < 1:
        parser.error(f"--seeds must be at least 1, got {args.seeds}")
    if args.steps is not None and args.steps < CHECKPOINTS:
        parser.error(f"--steps must be at least {CHECKPOINTS}, got {args.steps}")
    optimum = optimal_mean_return()
    print(f"CSRL/Coffee-v0: optimal mean return {optimum:.4f} (exact, 200-step limit); the deployment policy's exact "
          f"return from the 24 starts, every {CHECKPOINTS}th of each run; the hierarchy's best policy "
          f"{hierarchy_optimum():.4f} ({hierarchy_cost():.1f}% below)", flush=True)
    runs = []
    start = time.perf_counter()
    for m in args.m:
        steps = args.steps or DEFAULT_BUDGETS.get(m, 3000 * m)
        for config in configs:
            for seed in range(args.seeds):
                run = gap_curve(config, m, seed, steps)
                runs.append(run)
                print(f"  m={m:<3} {config:18} seed {seed}: {run['curve'][-1][1]:7.1f}% below after {steps:,} steps "
                      f"({run['seconds']:.1f} s)", flush=True)
    print(f"\n{len(runs)} runs in {time.perf_counter() - start:.0f} s\n")
    print(curves_table(runs))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(runs, f, indent=1)
        print(f"runs: {args.json}")
    if args.plot:
        plot_curves(runs, args.plot)
        print(f"figure: {args.plot}")


if __name__ == "__main__":
    main()
