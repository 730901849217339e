"""From stored runs to the benchmark's data, figures and summary.

- :func:`episode_table`: one tidy row per episode of every run (suite, algorithm, env, seed,
  episode, return, length, cumulative env steps, wall time);
- :func:`run_table`: one row per run with what the summary is made of: accumulated reward,
  regret against the optimum, the normalized score `(R - R_random) / (R* - R_random)` of the
  last 50 episodes, env steps and episodes until the 50-episode moving mean reaches a
  normalized 0.95, steps and episodes until the greedy policy is optimal (where checked),
  wall time;
- :func:`summary_markdown`: per env and algorithm, interquartile means with 95% stratified
  bootstrap intervals over the seeds (rliable, Agarwal et al., NeurIPS 2021) and medians;
- :func:`plot_episodes`, :func:`plot_steps`, :func:`plot_success`, :func:`plot_profiles`: the figures.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

WINDOW = 50
"""Episodes of the moving mean that the "to 0.95" figures and the final score use."""


@dataclass(frozen=True)
class EnvInfo:
    """What an env's results are measured against: its optimal and random mean returns."""

    label: str
    optimal: float
    random: float


def episode_table(results: list[dict[str, Any]]):
    """Every episode of every run, one row each (a pandas DataFrame)."""
    import pandas as pd

    frames = []
    for r in results:
        spec, episodes = r["spec"], r["episodes"]
        n = len(episodes["return"])
        frames.append(pd.DataFrame({
            "suite": spec["suite"], "algorithm": spec["algorithm"], "env": spec["env"], "seed": spec["seed"],
            "episode": np.arange(1, n + 1), "return": episodes["return"], "length": episodes["length"],
            "steps": episodes["steps"], "wall_time": episodes["wall"],
        }))
    columns = ["suite", "algorithm", "env", "seed", "episode", "return", "length", "steps", "wall_time"]
    return pd.concat(frames, ignore_index=True) if frames else pd.DataFrame(columns=columns)


def _first_reaching(values: np.ndarray, threshold: float) -> int | None:
    hits = np.flatnonzero(values >= threshold)
    return int(hits[0]) if len(hits) else None


def run_row(result: dict[str, Any], env: EnvInfo) -> dict[str, Any]:
    """The per-run figures of one stored result."""
    from sb3_csrl.benchmark.metrics import normalized

    spec, episodes = result["spec"], result["episodes"]
    returns = np.asarray(episodes["return"], dtype=np.float64)
    steps = np.asarray(episodes["steps"], dtype=np.int64)
    n = len(returns)
    window = min(WINDOW, max(n, 1))

    def moving_mean(per_episode: np.ndarray) -> np.ndarray:
        return np.convolve(per_episode, np.ones(window) / window, mode="valid") if n else np.zeros(0)

    def episodes_steps(reach: int | None) -> tuple[int | None, int | None]:  # of the window first reaching
        return (None, None) if reach is None else (reach + window, int(steps[reach + window - 1]))

    reach = episodes_steps(_first_reaching(normalized(moving_mean(returns), env.optimal, env.random), 0.95))
    row: dict[str, Any] = {
        "suite": spec["suite"], "algorithm": spec["algorithm"], "env": spec["env"], "seed": spec["seed"], "check": spec.get("check"),
        "n_envs": int(spec.get("n_envs", 1)), "episodes": n, "steps": result["steps"], "wall_time": result["wall"],
        "accumulated": float(returns.sum()), "regret": float(env.optimal * n - returns.sum()),
        "final_score": float(normalized(returns[-WINDOW:].mean(), env.optimal, env.random)) if n else float("nan"),
        "episodes_to_0.95": reach[0], "steps_to_0.95": reach[1],
        "peak_memory_mb": result.get("peak_memory_mb"),
    }
    if spec.get("check") == "success":  # MiniGrid: an episode succeeds when it pays (only the goal does)
        success = _first_reaching(moving_mean((returns > 0).astype(np.float64)), 0.95)
        row["episodes_to_0.95_success"], row["steps_to_0.95_success"] = episodes_steps(success)
        row["final_shortfall"] = float(env.optimal - returns[-WINDOW:].mean()) if n else float("nan")
    if "steps_to_optimal" in result:
        at = result["steps_to_optimal"]
        row["steps_to_optimal"] = at
        row["episode_optimal"] = None if at is None else int(np.searchsorted(steps, at) + 1)
        row["final_optimal"] = result["final_optimal"]
    if "steps_to_optimal_deployed" in result:
        row["steps_to_optimal_deployed"] = result["steps_to_optimal_deployed"]
    for key in ("greedy_gap", "optimal_starts", "greedy_start_value", "optimal_start_value", "converged_at", "simulations", "final_optimal_deployed",
                "optimality_gap"):
        if key in result:
            row[key] = result[key]
    for step, figures in result.get("compared", {}).items():  # both policies' exact returns at a step
        for name, value in figures.items():
            row[f"{name}@{step}"] = value
    return row


def run_table(results: list[dict[str, Any]], envs: dict[str, EnvInfo]):
    """One row per run (a pandas DataFrame)."""
    import pandas as pd

    return pd.DataFrame([run_row(r, envs[r["spec"]["env"]]) for r in results])


def iqm(scores: np.ndarray) -> float:
    """The interquartile (25% trimmed) mean of all ``scores``: rliable's ``aggregate_iqm``
    (``scipy.stats.trim_mean(scores, 0.25, axis=None)``) computed the same way, bit for bit,
    without scipy's per-call array-API dispatch, which the bootstrap pays once per resample
    (about 0.5 ms each: 7 of a small benchmark run's 20 s)."""
    flat = np.asarray(scores, dtype=np.float64).reshape(-1)
    low = int(0.25 * flat.size)
    high = flat.size - low
    return float(np.mean(np.partition(flat, (low, high - 1))[low:high]))


def interval(values: np.ndarray, statistic: str = "iqm", reps: int = 2000) -> tuple[float, float, float]:
    """(point, low, high): rliable's interquartile mean (or mean) over runs with its 95%
    stratified bootstrap interval."""
    from rliable import library as rly
    from rliable import metrics

    values = np.asarray(values, dtype=np.float64).reshape(-1, 1)
    aggregate = iqm if statistic == "iqm" else metrics.aggregate_mean
    if len(values) < 2:
        return float(values.mean()), float("nan"), float("nan")
    point, ci = rly.get_interval_estimates({"x": values}, lambda x: np.array([aggregate(x)]), reps=reps)
    return float(point["x"][0]), float(ci["x"][0, 0]), float(ci["x"][1, 0])


def _median_range(values: list, fmt: str = ".0f") -> str:
    """``median (min-max)`` of the known values, with how many runs have one where some do not."""
    known = [v for v in values if v is not None and not (isinstance(v, float) and np.isnan(v))]
    if not known:
        return "never"
    text = f"{np.median(known):{fmt}} ({min(known):{fmt}}-{max(known):{fmt}})"
    return text if len(known) == len(values) else f"{text}, {len(known)}/{len(values)} runs"


def summary_markdown(runs, envs: dict[str, EnvInfo]) -> str:
    """Per env, one line per algorithm: IQM [95% CI] over the seeds of the accumulated reward,
    the regret and the final normalized score; medians (ranges) of the step and episode counts."""
    lines = []
    for env_label, env_runs in runs.groupby("env", sort=False):
        env = envs[env_label]
        lines.append(f"### {env_label}: optimal mean return {env.optimal:.4g}, uniformly random {env.random:.4g}\n")
        checks = set(env_runs["check"]) if "check" in env_runs else set()
        checked = "exact" in checks
        header = ["algorithm", "seeds", "accumulated reward, IQM [95% CI]", "regret, IQM", "final score, IQM [95% CI]",
                  "env steps to 0.95", "episodes to 0.95"]
        if checked:
            header += ["steps to optimal", "episode optimal"]
        deployed = bool(checks & {"exact", "gaps_optimal"})
        if deployed:
            header += ["steps to optimal, deployment policy"]
        header += ["wall s, median"]
        lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
        for algo, rows in env_runs.groupby("algorithm", sort=False):
            acc = interval(rows["accumulated"])
            regret = interval(rows["regret"])
            score = interval(rows["final_score"])
            cells = [algo, str(len(rows)), f"{acc[0]:.0f} [{acc[1]:.0f}, {acc[2]:.0f}]", f"{regret[0]:.0f}",
                     f"{score[0]:.3f} [{score[1]:.3f}, {score[2]:.3f}]",
                     _median_range(rows["steps_to_0.95"].tolist()), _median_range(rows["episodes_to_0.95"].tolist())]
            if checked:
                cells += [_median_range(rows["steps_to_optimal"].tolist()), _median_range(rows["episode_optimal"].tolist())]
            if deployed:
                cells.append(_median_range(rows["steps_to_optimal_deployed"].tolist()))
            cells.append(f"{rows['wall_time'].median():.1f}")
            lines.append("| " + " | ".join(cells) + " |")
        lines.append("")
    lines.append(
        f"Final score: `(R - R_random) / (R* - R_random)` of the last {WINDOW} episodes' mean return; \"to 0.95\": the "
        f"first time the {WINDOW}-episode moving mean reaches a normalized 0.95. IQM and intervals: rliable "
        f"(stratified bootstrap, 2000 resamples)."
    )
    return "\n".join(lines)


def _band(per_seed: np.ndarray, reps: int = 500) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean over seeds (rows) of every column, with a 95% bootstrap band (rliable)."""
    from rliable import library as rly
    from rliable import metrics

    if per_seed.shape[0] < 2:
        return per_seed[0], per_seed[0], per_seed[0]
    scores = {f"c{j}": per_seed[:, j : j + 1] for j in range(per_seed.shape[1])}
    point, ci = rly.get_interval_estimates(scores, lambda x: np.array([metrics.aggregate_mean(x)]), reps=reps)
    keys = list(scores)
    return (np.array([point[k][0] for k in keys]), np.array([ci[k][0, 0] for k in keys]), np.array([ci[k][1, 0] for k in keys]))


def plot_episodes(episodes, env: EnvInfo, path: str, title: str, bin_size: int = 10) -> None:
    """As the paper's Figures 6-8: (a) mean return per episode over the seeds, in bins of
    ``bin_size`` episodes, with a 95% band; (b) accumulated reward; dashed: the optimum."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(12, 4.2))
    lowest = env.optimal
    for k, (algo, rows) in enumerate(episodes.groupby("algorithm", sort=False)):
        table = rows.pivot(index="seed", columns="episode", values="return").to_numpy(dtype=np.float64)
        table = table[:, : int(np.min(np.sum(~np.isnan(table), axis=1)))]  # the episodes every seed has
        size = bin_size if table.shape[1] >= bin_size else 1
        n_bins = table.shape[1] // size
        binned = table[:, : n_bins * size].reshape(table.shape[0], n_bins, size).mean(axis=2)
        x = (np.arange(n_bins) + 0.5) * size
        mean, low, high = _band(binned)
        ax1.plot(x, mean, color=f"C{k}", label=algo)
        ax1.fill_between(x, low, high, color=f"C{k}", alpha=0.2)
        lowest = min(lowest, float(np.percentile(mean, 10)))
        accumulated = np.cumsum(table, axis=1)
        mean, low, high = _band(accumulated[:, :: max(1, table.shape[1] // 100)])
        xa = np.arange(1, table.shape[1] + 1)[:: max(1, table.shape[1] // 100)]
        ax2.plot(xa, mean, color=f"C{k}", label=algo)
        ax2.fill_between(xa, low, high, color=f"C{k}", alpha=0.2)
    ax1.axhline(env.optimal, color="k", linestyle="--", linewidth=1, label="optimum")
    episodes_max = int(episodes["episode"].max())
    ax2.plot([1, episodes_max], [env.optimal, env.optimal * episodes_max], color="k", linestyle="--", linewidth=1, label="optimum")
    margin = 0.05 * (env.optimal - lowest) + 1.0
    ax1.set_ylim(lowest - margin, env.optimal + margin)
    ax1.set(xlabel="episode", ylabel=f"mean return (bins of {bin_size} episodes, 95% band)", title=f"{title}: reward per episode")
    ax2.set(xlabel="episode", ylabel="accumulated reward (95% band)", title=f"{title}: accumulated reward")
    for ax in (ax1, ax2):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_steps(episodes, env: EnvInfo, path: str, title: str, budget: int, bins: int = 100) -> None:
    """Return against environment steps: each run's episode returns averaged in ``bins`` equal
    step intervals (carried forward where a run finished no episode), mean over the seeds with
    a 95% band; dashed: the optimum."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    edges = np.linspace(0, budget, bins + 1)
    fig, ax = plt.subplots(figsize=(7, 4.2))
    for k, (algo, rows) in enumerate(episodes.groupby("algorithm", sort=False)):
        per_seed = []
        for _, run in rows.groupby("seed"):
            which = np.clip(np.searchsorted(edges, run["steps"].to_numpy(), side="left") - 1, 0, bins - 1)
            sums = np.bincount(which, weights=run["return"].to_numpy(), minlength=bins)
            counts = np.bincount(which, minlength=bins)
            curve = np.full(bins, np.nan)
            curve[counts > 0] = sums[counts > 0] / counts[counts > 0]
            for j in range(1, bins):  # carry the last mean forward
                if np.isnan(curve[j]):
                    curve[j] = curve[j - 1]
            curve[np.isnan(curve)] = env.random
            per_seed.append(curve)
        _plot_band(ax, (edges[:-1] + edges[1:]) / 2, np.asarray(per_seed), k, algo)
    ax.axhline(env.optimal, color="k", linestyle="--", linewidth=1, label="optimum")
    ax.set(xlabel="environment steps", ylabel="mean episode return (95% band)", title=title)
    _save(fig, ax, path)


def _plot_band(ax, x: np.ndarray, per_seed: np.ndarray, k: int, label: str) -> None:
    """The mean over seeds (rows of ``per_seed``) against ``x`` in colour ``k``, with its 95% band."""
    mean, low, high = _band(per_seed)
    ax.plot(x, mean, color=f"C{k}", label=label)
    ax.fill_between(x, low, high, color=f"C{k}", alpha=0.2)


def _save(fig, ax, path: str) -> None:
    """Grid, legend, and the figure written to ``path``."""
    import matplotlib.pyplot as plt

    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_success(episodes, path: str, title: str, points: int = 100) -> None:
    """The :data:`WINDOW`-episode moving success rate (an episode succeeds when its return is
    positive: MiniGrid pays only at the goal) against environment steps, log scale: each run's
    rate over its last finished episodes, as the table's steps to 0.95 reads it, at ``points``
    steps from the first by which every seed finished a window to the row's shortest run; mean
    over the seeds with a 95% band; dotted: 0.95."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.2))
    for k, (algo, rows) in enumerate(episodes.groupby("algorithm", sort=False)):
        runs = [run for _, run in rows.groupby("seed")]
        window = min(WINDOW, *(len(run) for run in runs))  # as run_row: fewer episodes, all of them
        start = max(int(run["steps"].iloc[window - 1]) for run in runs)
        grid = np.geomspace(start, max(start, min(int(run["steps"].max()) for run in runs)), points)
        per_seed = []
        for run in runs:
            done = np.concatenate([[0.0], np.cumsum(run["return"].to_numpy() > 0)])
            last = np.searchsorted(run["steps"].to_numpy(), grid, side="right")  # episodes finished by each step
            per_seed.append((done[last] - done[last - window]) / window)
        _plot_band(ax, grid, np.asarray(per_seed), k, algo)
    ax.axhline(0.95, color="k", linestyle=":", linewidth=1, label="0.95")
    ax.set_xscale("log")
    ax.set(xlabel="environment steps (log scale)", ylabel=f"{WINDOW}-episode success rate (95% band)", title=title, ylim=(-0.02, 1.02))
    _save(fig, ax, path)


def plot_profiles(runs, path: str, title: str) -> None:
    """rliable's performance profiles of the final normalized scores, one curve per algorithm
    over every env of ``runs`` (the fraction of runs scoring above each threshold)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from rliable import library as rly
    from rliable import plot_utils

    envs = list(dict.fromkeys(runs["env"]))
    scores = {}
    for algo, rows in runs.groupby("algorithm", sort=False):
        per_env = [rows[rows["env"] == e]["final_score"].to_numpy() for e in envs]
        n = min(len(v) for v in per_env)
        scores[algo] = np.stack([v[:n] for v in per_env], axis=1)
    thresholds = np.linspace(0.0, 1.05, 106)
    profiles, cis = rly.create_performance_profile(scores, thresholds, reps=500)
    fig, ax = plt.subplots(figsize=(7, 4.2))
    plot_utils.plot_performance_profiles(profiles, thresholds, performance_profile_cis=cis,
                                         colors={a: f"C{k}" for k, a in enumerate(scores)}, xlabel=r"normalized score $\tau$", ax=ax)
    ax.set_title(title)
    ax.legend(list(scores), fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
