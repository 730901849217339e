"""The benchmark's suites: which runs each makes, what they are measured against, its tables and figures.

=========  ==============================================================================
``fig6``   pickup and place (the paper's Fig. 6): CSRL, Factored R-MAX and Factored epsilon-greedy
           (given the DBN inside each task, as the paper ran them; ``*_flat`` over all features),
           R-MAXQ (m=5, with state abstraction; ``rmaxq_full`` without); 1000 episodes; steps
           until the greedy policy (exploring, and the deployment one) is optimal from every start
``fig7``   two objects (Fig. 7): CSRL (task selection by simulation), random task selection,
           SMDP-RMAX, Factored R-MAX Random, Factored epsilon-greedy Random; gamma 0.999; 500 episodes
``sparse`` only the goals pay (no step cost): pickup and place, two objects and the household
           with ``sparse=True`` beside the dense envs, CSRL with goal-directed ties and as the paper
           plans (``csrl_paper``); steps to optimal on the dense exact model
``fig8``   the household (Fig. 8): Multi-CSRL and Multi-FRMAX (fixed room order); 200 episodes
``scale``  1 to 8 objects: episodes and time until the last 50 episodes are within 5% of the
           optimum, peak memory (a process per run)
``deep``   CSRL beside SB3's DQN and PPO (their packaged rl-zoo hyperparameters) on pickup and
           place and on Taxi-v4 with the README's hierarchy, at equal environment-step budgets;
           ``csrl_vec``: CSRL with as many envs as PPO's rl-zoo entry (8 on pickup and place)
``toytext`` FrozenLake8x8 with the flat default: the greedy start value on the true model
``memory`` one long household run with its memory sampled every 5,000 steps
``minigrid`` MiniGrid's DoorKey 5x5, 6x6 and 8x8, Unlock, RedBlueDoors-6x6 and KeyCorridorS3R1:
           CSRL with the env's hierarchy and flat Factored R-MAX on its symbolic features, SB3's
           PPO and DQN on MiniGrid's own env with rl-zoo's FlatObsWrapper, VecNormalize and
           settings (rl-zoo's budget, e.g. 100,000 steps on DoorKey-5x5); steps until a 0.95
           success rate and a normalized 0.95, the final optimality gap, wall time, peak memory
           (a process per run). The tabular rows run a fixed budget per env (``MINIGRID``) rather
           than stop at the 0.95s: the budget gives every run its final gap at the same point
           (the steps after which CSRL, seed 0, is within 0.0005 of the optimum) and a whole curve
=========  ==============================================================================
"""

from __future__ import annotations

import copy
import os
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from sb3_csrl.benchmark.report import EnvInfo
from sb3_csrl.benchmark.runs import RunSpec


@dataclass(frozen=True)
class Algo:
    """A row of a suite: the class and its settings (``zoo_budget``: DQN or PPO run for their
    rl-zoo entry's ``n_timesteps``, not the suite's step budget; ``vec``: a tabular row run with
    the ``n_envs`` of PPO's rl-zoo entry for the env, so that both learn from as many streams)."""

    cls: str
    settings: dict[str, Any] = field(default_factory=dict)
    objects: dict[str, str] = field(default_factory=dict)
    zoo_budget: bool = False
    vec: bool = False


@dataclass(frozen=True)
class Env:
    """A column of a suite: the env, how to make it and what to check on it.

    DQN and PPO run on ``env_id`` with ``wrapper`` (CSRL's features), or, given ``deep_env_id``
    (gymnasium's ``"module:id"``, the module registering the id), on that env wrapped as their
    rl-zoo entry for the id says (``env_wrapper``): MiniGrid's own env beside its symbolic one.
    """

    label: str
    env_id: str
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    wrapper: str | None = None
    check: str | None = None
    deep_env_id: str | None = None


@dataclass
class Suite:
    """A grid of runs (algorithms x envs x seeds) with its own budget, table and figures."""

    name: str
    algorithms: dict[str, Algo]
    envs: list[Env]
    default: list[str]  # the algorithms run unless --algorithms says otherwise
    seeds: int
    episodes: int | dict[str, int] | None = None  # per env label, or for every env
    steps: dict[str, int] | None = None  # env label -> step budget
    fresh: bool = False  # a process per run (its peak memory is its own)
    modules: tuple[str, ...] = ()  # optional modules its envs need (checked before the first run)
    info: Callable[[Env], EnvInfo] | None = None
    table: Callable[[Any, dict, dict], str] | None = None

    def specs(
        self, seeds: int, episodes: int | None, steps: int | None, algorithms: list[str], envs: list[str] | None = None,
        n_envs: int | None = None,
    ) -> list[RunSpec]:
        """Every run of the suite, for ``seeds`` seeds (``episodes`` / ``steps`` override the budget;
        ``envs``: only the envs of these labels; ``n_envs``: the tabular rows' parallel envs, default
        1, or PPO's in a ``vec`` row)."""
        out = []
        for env in self.envs:
            if envs is not None and env.label not in envs:
                continue
            info = self.env_info(env)
            for algo_name in algorithms:
                algo = self.algorithms[algo_name]
                run = dict(settings=dict(algo.settings), env_id=env.env_id, env_kwargs=dict(env.env_kwargs), wrapper=env.wrapper)
                budget = (self.steps or {}).get(env.label)
                if algo.cls in ("DQN", "PPO"):
                    zoo = zoo_entry(algo.cls.lower(), env.deep_env_id or env.env_id)
                    run.update(settings=zoo.settings, n_envs=zoo.n_envs, normalize=zoo.normalize)
                    if env.deep_env_id is not None:
                        run.update(env_id=env.deep_env_id, env_kwargs={}, wrapper=zoo.wrapper)
                    budget = zoo.n_timesteps if algo.zoo_budget else budget
                elif algo.vec:
                    run.update(n_envs=zoo_entry("ppo", env.deep_env_id or env.env_id).n_envs)
                elif n_envs is not None:
                    run.update(n_envs=n_envs)
                for seed in range(seeds):
                    out.append(RunSpec(
                        suite=self.name, algorithm=algo_name, env=env.label, seed=seed, cls=algo.cls, objects=dict(algo.objects),
                        episodes=episodes if episodes is not None else (
                            self.episodes.get(env.label) if isinstance(self.episodes, dict) else self.episodes),
                        steps=steps if steps is not None else budget, check=env.check, optimal=info.optimal, **copy.deepcopy(run),
                    ))
        return out

    def env_info(self, env: Env) -> EnvInfo:
        """The optimal and random mean returns of one of the suite's envs (memoized)."""
        cache = _ENV_INFO.setdefault(self.name, {})
        if env.label not in cache:
            cache[env.label] = self.info(env)
        return cache[env.label]


_ENV_INFO: dict[str, dict[str, EnvInfo]] = {}


@dataclass(frozen=True)
class ZooEntry:
    """What the packaged rl-zoo config gives a DQN or PPO run on an env id: the constructor
    settings (the keys rl-zoo itself reads left out), the parallel envs, the step budget, the env
    wrapper (``"module:Class"``) and VecNormalize's keywords (``None``: no VecNormalize)."""

    settings: dict[str, Any]
    n_envs: int
    n_timesteps: int | None
    wrapper: str | None
    normalize: dict[str, Any] | None


def zoo_entry(algo: str, env_id: str) -> ZooEntry:
    """DQN's or PPO's entry for ``env_id`` (``"module:id"``: for ``id``) in the packaged rl-zoo
    config (its ``default`` where it has none). ``normalize`` as rl-zoo's ExperimentManager reads
    it: ``true``, a dict or a Python dict string, with the entry's ``gamma`` as VecNormalize's."""
    import yaml

    from sb3_csrl.zoo import config_path

    with open(config_path(algo)) as f:
        configs = yaml.safe_load(f)
    entry = dict(configs.get(env_id.rpartition(":")[2], configs["default"]))
    n_envs, n_timesteps = int(entry.pop("n_envs", 1)), entry.pop("n_timesteps", None)
    wrapper, normalize = entry.pop("env_wrapper", None), entry.pop("normalize", False)
    if not isinstance(wrapper, (str, type(None))):
        raise ValueError(f"{config_path(algo)}, {env_id}: only one env_wrapper without keywords is supported, not {wrapper!r}")
    vec_normalize = None
    if normalize is not False:  # true, a dict, or a dict as Python text ("dict(norm_obs=False)")
        vec_normalize = eval(normalize, {"dict": dict}) if isinstance(normalize, str) else dict(normalize) if isinstance(normalize, dict) else {}
        if "gamma" in entry:  # rl-zoo: "the same discount factor as for the algorithm"
            vec_normalize["gamma"] = entry["gamma"]
    for key in ("env_kwargs", "frame_stack", "callback", "monitor_kwargs"):
        entry.pop(key, None)
    return ZooEntry(entry, n_envs, None if n_timesteps is None else int(n_timesteps),
                    None if wrapper is None else ":".join(wrapper.rsplit(".", 1)), vec_normalize)


# -- what each env is measured against ---------------------------------------------------------


def _random(env: Env) -> float:
    from sb3_csrl.benchmark.metrics import random_mean_return
    from sb3_csrl.benchmark.runs import resolve

    return random_mean_return(env.env_id, env_kwargs=env.env_kwargs, wrapper=resolve(env.wrapper) if env.wrapper else None)


def _pickup_place_info(env: Env) -> EnvInfo:
    import sb3_csrl  # noqa: F401  (registers the environments)
    from csrl_envs.pickup_place import pickup_place_exact_model

    return EnvInfo(env.label, pickup_place_exact_model(env.env_kwargs.get("sparse", False)).optimal_mean_return(), _random(env))


def _objects_info(env: Env) -> EnvInfo:
    import sb3_csrl  # noqa: F401
    from csrl_envs.pickup_place import REWARD_DELIVER
    from csrl_envs.pickup_place_n import optimal_mean_return

    n = env.env_kwargs.get("n_objects", 2)
    if env.env_kwargs.get("sparse", False):
        return EnvInfo(env.label, REWARD_DELIVER * n, _random(env))  # every delivery within the cap is optimal
    optimal, _ = optimal_mean_return(n, n_samples=None if n <= 2 else 10_000)
    return EnvInfo(env.label, optimal, _random(env))


def _household_info(env: Env) -> EnvInfo:
    import sb3_csrl  # noqa: F401
    from csrl_envs.household import HouseholdEnv

    return EnvInfo(env.label, HouseholdEnv(sparse=env.env_kwargs.get("sparse", False)).optimal_mean_return(), _random(env))


def _toy_text_info(env: Env) -> EnvInfo:
    """Undiscounted optimum of a toy-text env over its start distribution (finite horizon: the
    env's time limit)."""
    import gymnasium as gym

    import sb3_csrl  # noqa: F401
    from csrl_envs.exact import TabularMDP

    made = gym.make(env.env_id)
    mdp = TabularMDP.from_toy_text(made)
    return EnvInfo(env.label, mdp.start_value(mdp.finite_horizon_values(made.spec.max_episode_steps or 1000)), _random(env))


def _registry_info(env: Env) -> EnvInfo:
    """A bundled env's optimum as the registry computes it (``exact_optimum``; MiniGrid: over
    every start of every layout) and a uniformly random policy's mean return on it."""
    import gymnasium as gym

    import sb3_csrl  # noqa: F401
    from csrl_envs.registry import bundled_env

    made = gym.make(env.env_id, **env.env_kwargs)
    return EnvInfo(env.label, bundled_env(env.env_id).exact_optimum(made.unwrapped), _random(env))


def _by_env(env: Env) -> EnvInfo:
    if env.env_id == "CSRL/PickupPlace-v0":
        return _pickup_place_info(env)
    if env.env_id.startswith("CSRL/PickupPlace"):
        return _objects_info(env)
    if env.env_id == "CSRL/Household-v0":
        return _household_info(env)
    return _toy_text_info(env)


# -- the legacy tables (what the commands printed before they became suites) ------------------------


def _fig6_table(runs, results, envs) -> str:
    info = envs["PickupPlace"]
    episodes = int(runs["episodes"].max())
    def median_range(values) -> tuple[str, int]:
        reached = [int(v) for v in values if v is not None and not np.isnan(v)]
        return (f"{int(np.median(reached))} ({min(reached)}-{max(reached)})" if reached else "never"), len(reached)

    lines = [f"{'algorithm':<30} {'steps to optimal: median (min-max)':>36} {'optimal runs':>13} {'deployment policy':>22} "
             f"{'accumulated reward':>19} {'wall s (median)':>16}"]
    for algo, rows in runs.groupby("algorithm", sort=False):
        steps, n = median_range(rows["steps_to_optimal"])
        deployed, _ = median_range(rows["steps_to_optimal_deployed"]) if "steps_to_optimal_deployed" in rows else ("-", 0)
        lines.append(f"{algo:<30} {steps:>36} {n:>6}/{len(rows):<6} {deployed:>22} {rows['accumulated'].mean():>19.0f} {rows['wall_time'].median():>16.2f}")
    lines.append(f"\nexact optimum: accumulated {episodes * info.optimal:.0f} ({episodes} x optimal mean return {info.optimal:.4f}); "
                 "steps to optimal (the exploring greedy policy, predict(deterministic=False); the deployment policy, "
                 "deterministic=True) at a resolution of 100 steps (1,000 after 20,000), the check's time not counted")
    return "\n".join(lines)


def _fig7_table(runs, results, envs) -> str:
    width = max(15, *(len(a) for a in runs["algorithm"]))
    lines = [f"{'task selection':>{width}} {'accumulated':>12} {'last-50 mean':>13} {'greedy gap':>11} {'optimal starts':>15} {'wall s':>7}"]
    last50 = {r["spec"]["algorithm"] + str(r["spec"]["seed"]): np.mean(r["episodes"]["return"][-50:]) for r in results}
    for algo, rows in runs.groupby("algorithm", sort=False):
        l50 = np.mean([last50[algo + str(s)] for s in rows["seed"]])
        lines.append(f"{algo:>{width}} {rows['accumulated'].mean():>12.0f} {l50:>13.3f} {rows['greedy_gap'].mean():>11.3f} "
                     f"{rows['optimal_starts'].mean():>15.1%} {rows['wall_time'].median():>7.1f}")
    if {"csrl", "random_selection"} <= set(runs["algorithm"]):
        sim = runs[runs["algorithm"] == "csrl"].set_index("seed")["accumulated"]
        rnd = runs[runs["algorithm"] == "random_selection"].set_index("seed")["accumulated"]
        common = sim.index.intersection(rnd.index)
        lines.append(f"csrl beats random_selection in accumulated reward on {int((sim[common] > rnd[common]).sum())}/{len(common)} seeds; "
                     "greedy gap = mean (optimal - achieved) return over 200 fixed starts, learning off")
    return "\n".join(lines)


def _fig8_table(runs, results, envs) -> str:
    lines = []
    for algo in dict.fromkeys(runs["algorithm"]):
        mine = [r for r in results if r["spec"]["algorithm"] == algo]
        n = min(len(r["episodes"]["return"]) for r in mine)
        mean = np.mean([r["episodes"]["return"][:n] for r in mine], axis=0)
        walls = [r["episodes"]["wall"][min(99, n - 1)] for r in mine]
        above = np.flatnonzero(mean > 100)
        lines.append(f"{algo}, {len(mine)} seeds, {n} episodes: mean return per episode (blocks of 10 episodes):")
        for start in range(0, n, 10):
            lines.append(f"  episodes {start + 1:>3}-{start + 10:<3} " + " ".join(f"{v:7.0f}" for v in mean[start:start + 10]))
        lines.append(f"first episode whose mean return exceeds +100: {above[0] + 1 if len(above) else 'never'}")
        lines.append(f"mean return of the last 50 episodes: {mean[-50:].mean():.1f}")
        lines.append(f"wall time for 100 episodes: median {np.median(walls):.1f} s (min {min(walls):.1f}, max {max(walls):.1f})\n")
    return "\n".join(lines)


def _scale_table(runs, results, envs) -> str:
    lines = [f"{'objects':>7} {'optimal mean':>12} {'converged':>10} {'episodes':>9} {'steps':>9} {'wall s':>8} {'peak MB':>8} {'simulations':>12}"]
    for r in sorted(results, key=lambda r: (r["spec"]["env_kwargs"]["n_objects"], r["spec"]["seed"])):
        n = r["spec"]["env_kwargs"]["n_objects"]
        done = r.get("converged_at")
        lines.append(f"{n:>7} {envs[r['spec']['env']].optimal:>12.2f} {'yes' if done else 'no':>10} {len(r['episodes']['return']):>9} "
                     f"{r['steps']:>9} {r['wall']:>8.0f} {r['peak_memory_mb']:>8.0f} {r.get('simulations', 0):>12.0f}")
    lines.append("converged: the mean return of the last 50 episodes within 5% of the optimal mean return")
    return "\n".join(lines)


def _sparse_table(runs, results, envs) -> str:
    """Per env and algorithm: steps until optimal on the dense exact model (pickup and place: from
    every start, the exploring and the deployment policy; two objects: the deployment policy from
    200 fixed starts), the ratio to the dense env, and the household's last-50 mean."""
    checks = {r["spec"]["env"]: r["spec"]["check"] for r in results}
    columns = {"exact": (("steps_to_optimal", "exploring"), ("steps_to_optimal_deployed", "deployed")), "gaps_optimal": (("steps_to_optimal_deployed", "deployed"),)}
    lines = []
    medians: dict[tuple[str, str], float | None] = {}
    for env_label, env_runs in runs.groupby("env", sort=False):
        info = envs[env_label]
        lines.append(f"{env_label} (optimal mean return {info.optimal:.4g}):")
        for algo, rows in env_runs.groupby("algorithm", sort=False):
            cells = [f"  {algo:<12}"]
            for column, label in columns.get(checks[env_label], ()):
                reached = [int(v) for v in rows[column] if v is not None and not np.isnan(v)]
                medians[(env_label, f"{algo}:{label}")] = float(np.median(reached)) if len(reached) == len(rows) else None
                text = f"{int(np.median(reached))} ({min(reached)}-{max(reached)})" if reached else "never"
                cells.append(f"{label} optimal at {text} steps, {len(reached)}/{len(rows)} runs")
            if checks[env_label] == "gaps_optimal":
                cells.append(f"final greedy gap {rows['greedy_gap'].mean():.3f}, optimal from {rows['optimal_starts'].mean():.1%} of the starts")
            if checks[env_label] == "exact" and "exploring@5000" in rows:
                cells.append(f"at 5,000 steps deployed {rows['deployed@5000'].mean():.3f} vs exploring {rows['exploring@5000'].mean():.3f} "
                             f"(at least as much from {rows['deployed_at_least@5000'].mean():.1%} of the starts)")
            if checks[env_label] is None:
                last = np.mean([np.mean(r["episodes"]["return"][-50:]) for r in results
                                if r["spec"]["algorithm"] == algo and r["spec"]["env"] == env_label])
                cells.append(f"last-50 mean {last:.1f} ({last / info.optimal:.1%} of the optimum), mean accumulated {rows['accumulated'].mean():.0f}")
            lines.append("; ".join(cells))
        lines.append("")
    for sparse, dense in (("PickupPlaceSparse", "PickupPlace"), ("PickupPlace2Sparse", "PickupPlace2")):
        for key in ("csrl:exploring", "csrl:deployed"):
            a, b = medians.get((sparse, key)), medians.get((dense, key))
            if a and b:
                lines.append(f"{sparse} / {dense}, median steps to optimal ({key.split(':')[1]} policy): {a / b:.2f}x")
    lines.append("optimal: pickup and place, on the dense exact model (the shortest deliveries) whatever the env paid, from "
                 "all 5,600 starts; two objects, from 200 fixed starts, the discounted optimum of what the env pays (sparse: "
                 "an early first delivery can beat a shorter tour; the final greedy gap is on the dense rewards). Steps at a resolution of 100 "
                 "(1,000 after 20,000) and 2,000; the checks' time not counted")
    return "\n".join(lines)


def _deep_table(runs, results, envs) -> str:
    lines = []
    for env_label, rows in runs.groupby("env", sort=False):
        lines.append(f"{env_label}: env steps until the 50-episode moving mean reaches a normalized 0.95 (median over seeds)")
        medians = {}
        for algo, mine in rows.groupby("algorithm", sort=False):
            reached = [v for v in mine["steps_to_0.95"] if v is not None and not np.isnan(v)]
            medians[algo] = float(np.median(reached)) if len(reached) == len(mine) else None
            budget = int(mine["steps"].max())
            label = f"{algo} ({int(mine['n_envs'].iloc[0])} envs)" if int(mine["n_envs"].iloc[0]) > 1 else algo
            lines.append(f"  {label:<18} {('%d' % medians[algo]) if medians[algo] is not None else f'not within {budget} ({len(reached)}/{len(mine)} runs)':>30}"
                         f"   final score {mine['final_score'].mean():.3f}")
        deep = [medians.get(a) for a in ("dqn", "ppo") if a in medians]
        if medians.get("csrl_vec") and "ppo" in medians:  # the vec row: as many envs as PPO
            if medians["ppo"] is not None:
                lines.append(f"  PPO / CSRL with as many envs: {medians['ppo'] / medians['csrl_vec']:.0f}x the steps")
            else:
                budget = int(rows[rows["algorithm"] == "ppo"]["steps"].max())
                lines.append(f"  PPO not within {budget} steps: at least {budget / medians['csrl_vec']:.0f}x the steps of CSRL with as many envs")
        if medians.get("csrl") and deep:
            known = [d for d in deep if d is not None]
            if known:
                lines.append(f"  better deep agent / CSRL: {min(known) / medians['csrl']:.0f}x the steps")
            else:
                budget = int(rows["steps"].max())
                lines.append(f"  neither deep agent within {budget} steps: at least {budget / medians['csrl']:.0f}x CSRL's steps")
    return "\n".join(lines)


def _median_steps(values) -> float:
    """The median over seeds with a run that never got there counted as infinitely many steps."""
    return float(np.median([np.inf if v is None or np.isnan(v) else v for v in values]))


def _minigrid_table(runs, results, envs) -> str:
    """Per env and row, median (min-max) over the seeds: env steps until the 50-episode moving
    success rate and normalized return reach 0.95, the final gap, wall time and peak memory; then
    PPO's, DQN's and flat R-MAX's steps over CSRL's."""
    from sb3_csrl.benchmark.report import WINDOW, _median_range

    columns = (("steps_to_0.95_success", "steps to 0.95 success", ".0f"), ("steps_to_0.95", "steps to 0.95 normalized", ".0f"),
               ("final_gap", "final gap", ".3f"), ("wall_time", "wall s", ".1f"), ("peak_memory_mb", "peak MB", ".0f"))
    lines = []
    for env_label, env_runs in runs.groupby("env", sort=False):
        info = envs[env_label]
        lines.append(f"{env_label}: optimal mean return {info.optimal:.4f}, uniformly random {info.random:.4f}; median (min-max) over the seeds")
        table, medians = [["algorithm", "seeds", "budget", *(title for _, title, _ in columns)]], {}
        for algo, rows in env_runs.groupby("algorithm", sort=False):
            exact = "optimality_gap" in rows and rows["optimality_gap"].notna().all()
            rows = rows.assign(final_gap=rows["optimality_gap"] if exact else rows["final_shortfall"])
            cells = [_median_range(rows[column].tolist(), fmt) for column, _, fmt in columns]
            cells[2] += "" if exact else " *"
            table.append([algo, str(len(rows)), str(int(rows["steps"].max())), *cells])
            medians[algo] = [(_median_steps(rows[c]), int(rows["steps"].max())) for c, _, _ in columns[:2]]
        widths = [max(len(row[j]) for row in table) for j in range(len(table[0]))]
        lines += ["  " + "  ".join(cell.ljust(w) if j == 0 else cell.rjust(w) for j, (cell, w) in enumerate(zip(row, widths))) for row in table]
        for algo in ("ppo", "dqn", "factored_rmax_flat"):
            if algo in medians and "csrl" in medians:
                ratios = []
                for (mine, budget), (csrl, _) in zip(medians[algo], medians["csrl"]):
                    if np.isinf(csrl):
                        ratios.append("- (CSRL not within its budget)")
                    else:
                        ratios.append(f"{mine / csrl:.1f}x" if np.isfinite(mine) else f"over {budget / csrl:.0f}x (not within {budget})")
                lines.append(f"  {algo} / csrl, median steps: {ratios[0]} to 0.95 success, {ratios[1]} to 0.95 normalized")
        lines.append("")
    lines.append(f"success: an episode's return > 0 (MiniGrid pays only at the goal); 0.95: of the {WINDOW}-episode moving "
                 "success rate, and of the moving mean return normalized, (R - R_random) / (R* - R_random); a median counts a "
                 "run that never got there as infinitely many steps. Final gap: the exact mean shortfall from the optimum of "
                 "the deployment policy (predict(deterministic=True)) over every start of every layout; * on MiniGrid's "
                 f"flat-observation env, which has no exact model: the optimum minus the last {WINDOW} training episodes' mean "
                 "return. Wall s: training alone; peak MB: the run's own process")
    return "\n".join(lines)


def _toytext_table(runs, results, envs) -> str:
    lines = ["seed  greedy start value  optimal  fraction  wall s"]
    fractions = []
    for r in sorted(results, key=lambda r: r["spec"]["seed"]):
        fraction = r["greedy_start_value"] / r["optimal_start_value"]
        fractions.append(fraction)
        lines.append(f"{r['spec']['seed']:>4}  {r['greedy_start_value']:>18.4f}  {r['optimal_start_value']:>7.4f}  {fraction:>8.3f}  {r['wall']:>6.1f}")
    lines.append(f"median fraction of the optimal start value: {np.median(fractions):.3f} (min {min(fractions):.3f}, max {max(fractions):.3f})")
    return "\n".join(lines)


def _memory_table(runs, results, envs) -> str:
    lines = []
    for r in results:
        lines.append(f"{r['spec']['env_id']}, seed {r['spec']['seed']}, {r['steps']} steps in {r['wall']:.0f} s; memory every 5000 steps")
        lines.append(f"{'steps':>8} {'episodes':>9} {'known pairs':>12} {'resident MB':>12} {'cached outcomes':>16}")
        for step, episodes, known, rss, cached in r["memory"]:
            lines.append(f"{int(step):>8} {int(episodes):>9} {known:>12.1%} {rss:>12.0f} {int(cached):>16}")
        half = [row[3] for row in r["memory"][len(r["memory"]) // 2:]]
        lines.append(f"peak memory {r['peak_memory_mb']:.0f} MB; resident memory over the second half of the run: {min(half):.0f}-{max(half):.0f} MB")
    return "\n".join(lines)


# -- the suites ---------------------------------------------------------------------------------

TASKS = {"task_selection": "random"}


def minigrid_env(label: str, name: str) -> Env:
    """The ``minigrid`` suite's column for MiniGrid's ``MiniGrid-<name>-v0``: the tabular rows on
    its symbolic ``CSRL/MiniGrid-<name>-v0``, DQN and PPO on MiniGrid's own env."""
    return Env(label, f"CSRL/MiniGrid-{name}-v0", check="success", deep_env_id=f"minigrid:MiniGrid-{name}-v0")


MINIGRID = {
    "DoorKey5x5": ("DoorKey-5x5", 20_000), "DoorKey6x6": ("DoorKey-6x6", 40_000), "DoorKey8x8": ("DoorKey-8x8", 300_000),
    "Unlock": ("Unlock", 40_000), "UnlockPickup": ("UnlockPickup", 100_000), "RedBlueDoors": ("RedBlueDoors-6x6", 30_000),
    "KeyCorridorS3R1": ("KeyCorridorS3R1", 10_000),
}
"""The ``minigrid`` suite's columns: label -> (MiniGrid's name, the tabular rows' step budget); DQN
and PPO take the ``n_timesteps`` of their entry for ``MiniGrid-<name>-v0`` in ``zoo_configs/``."""

SUITES: dict[str, Suite] = {
    "fig6": Suite(
        "fig6",
        algorithms={
            "csrl": Algo("CSRL"),
            # "given the task DBN structures for both Get and Put" (the paper): the DBN inside the hierarchy's tasks
            "factored_rmax": Algo("FactoredRMAX", TASKS), "factored_epsilon_greedy": Algo("FactoredEpsilonGreedy", TASKS),
            "rmaxq": Algo("RMAXQ", {"m": 5}),  # with Dietterich's state abstraction, as the paper ran it
            "rmaxq_full": Algo("RMAXQ", {"m": 5, "state_abstraction": False}),  # every model over full states
            # flat: one model over all features, no tasks
            "factored_rmax_flat": Algo("FactoredRMAX"), "factored_epsilon_greedy_flat": Algo("FactoredEpsilonGreedy"),
            # Diuk, Cohen & Littman's (2008) looser DBN, for comparisons with their numbers
            "factored_rmax_diuk": Algo("FactoredRMAX", {}, {"dbn": "csrl_envs.pickup_place:diuk_dbn()"}),
            "smdp_rmax": Algo("CSRL", {"task_selection": "smdp_rmax"}),
            "csrl_parent_learning": Algo("CSRL", {"parent_learning": True}),  # beyond the paper
        },
        envs=[Env("PickupPlace", "CSRL/PickupPlace-v0", check="exact")],
        default=["csrl", "factored_rmax", "factored_epsilon_greedy", "rmaxq", "csrl_parent_learning"],
        seeds=10, episodes=1000, info=_by_env, table=_fig6_table,
    ),
    "fig7": Suite(
        "fig7",
        algorithms={
            "csrl": Algo("CSRL", {"gamma": 0.999}),
            "random_selection": Algo("CSRL", {"gamma": 0.999, "task_selection": "random"}),
            "smdp_rmax": Algo("CSRL", {"gamma": 0.999, "task_selection": "smdp_rmax"}),
            "factored_rmax_random": Algo("FactoredRMAX", {"gamma": 0.999, "task_selection": "random"}),
            "factored_epsilon_greedy_random": Algo("FactoredEpsilonGreedy", {"gamma": 0.999, "task_selection": "random"}),
            "csrl_parent_learning": Algo("CSRL", {"gamma": 0.999, "parent_learning": True}),  # beyond the paper
        },
        envs=[Env("PickupPlace2", "CSRL/PickupPlace2-v0", check="gaps")],
        default=["csrl", "random_selection", "smdp_rmax", "factored_rmax_random", "factored_epsilon_greedy_random", "csrl_parent_learning"],
        seeds=10, episodes=500, info=_by_env, table=_fig7_table,
    ),
    "fig8": Suite(
        "fig8",
        algorithms={
            "multi_csrl": Algo("CSRL"),
            "multi_frmax": Algo("FactoredRMAX", {"task_selection": "fixed_order", "composite_planning": "flat"},
                                {"task_order": "csrl_envs.household:fixed_room_order"}),
            "multi_csrl_parent_learning": Algo("CSRL", {"parent_learning": True}),  # beyond the paper
        },
        envs=[Env("Household", "CSRL/Household-v0")],
        default=["multi_csrl", "multi_frmax", "multi_csrl_parent_learning"],
        seeds=10, episodes=200, info=_by_env, table=_fig8_table,
    ),
    "sparse": Suite(
        "sparse",
        algorithms={
            "csrl": Algo("CSRL"),
            "csrl_paper": Algo("CSRL", {"goal_directed": False}),  # tasks planned on their local reward alone
        },
        envs=[
            Env("PickupPlace", "CSRL/PickupPlace-v0", check="exact"),
            Env("PickupPlaceSparse", "CSRL/PickupPlace-v0", {"sparse": True}, check="exact"),
            Env("PickupPlace2", "CSRL/PickupPlace2-v0", check="gaps_optimal"),
            Env("PickupPlace2Sparse", "CSRL/PickupPlace2-v0", {"sparse": True}, check="gaps_optimal"),
            Env("HouseholdSparse", "CSRL/Household-v0", {"sparse": True}),
        ],
        default=["csrl", "csrl_paper"], seeds=10,
        episodes={"PickupPlace": 300, "PickupPlaceSparse": 300, "PickupPlace2": 300, "PickupPlace2Sparse": 300, "HouseholdSparse": 200},
        steps={"PickupPlace": 40_000, "PickupPlaceSparse": 40_000, "PickupPlace2": 60_000, "PickupPlace2Sparse": 60_000, "HouseholdSparse": 200_000},
        info=_by_env, table=_sparse_table,
    ),
    "scale": Suite(
        "scale",
        algorithms={"csrl": Algo("CSRL")},
        envs=[Env(f"N{n}", "CSRL/PickupPlaceN-v0", {"n_objects": n}, check="converge") for n in range(1, 9)],
        default=["csrl"], seeds=1, episodes=300, fresh=True, info=_by_env, table=_scale_table,
    ),
    "deep": Suite(
        "deep",
        algorithms={"csrl": Algo("CSRL"), "csrl_vec": Algo("CSRL", vec=True), "dqn": Algo("DQN"), "ppo": Algo("PPO")},
        envs=[Env("PickupPlace", "CSRL/PickupPlace-v0"), Env("Taxi", "Taxi-v4", wrapper="csrl_envs.taxi:TaxiHierarchy")],
        default=["csrl", "csrl_vec", "dqn", "ppo"], seeds=3, steps={"PickupPlace": 300_000, "Taxi": 100_000}, info=_by_env, table=_deep_table,
    ),
    "toytext": Suite(
        "toytext",
        algorithms={"csrl": Algo("CSRL", {"m": 20, "r_max": 1.0})},
        envs=[Env("FrozenLake8x8", "FrozenLake8x8-v1", check="toy_text")],
        default=["csrl"], seeds=5, steps={"FrozenLake8x8": 200_000}, info=_by_env, table=_toytext_table,
    ),
    # the budgets: MINIGRID's for the tabular rows (why fixed: the module docstring), rl-zoo's for DQN and PPO
    "minigrid": Suite(
        "minigrid",
        algorithms={"csrl": Algo("CSRL"), "factored_rmax_flat": Algo("FactoredRMAX"),  # flat: one model over all features
                    "ppo": Algo("PPO", zoo_budget=True), "dqn": Algo("DQN", zoo_budget=True)},
        envs=[minigrid_env(label, name) for label, (name, _) in MINIGRID.items()],
        default=["csrl", "factored_rmax_flat", "ppo", "dqn"], seeds=5,
        steps={label: steps for label, (_, steps) in MINIGRID.items()}, fresh=True, modules=("minigrid",),
        info=_registry_info, table=_minigrid_table,
    ),
    "memory": Suite(
        "memory",
        algorithms={"csrl": Algo("CSRL")},
        envs=[Env("Household", "CSRL/Household-v0", check="memory")],
        default=["csrl"], seeds=1, steps={"Household": 100_000}, fresh=True, info=_by_env, table=_memory_table,
    ),
}


FIGURES = ("fig6", "fig7", "fig8", "deep", "minigrid")
"""The suites :func:`figures` draws PNGs for."""


def optional_modules(suite: Suite, algorithms: list[str]) -> list[str]:
    """The modules of optional extras that ``suite`` with these rows imports: pandas and rliable
    (with arch) for its tables and summary, matplotlib for its figures, pyyaml for DQN's and
    PPO's rl-zoo settings, and the suite's own (``minigrid``) (what ``csrl-benchmark`` checks
    before the first run)."""
    modules = ["pandas", "rliable", "arch", *suite.modules]
    if suite.name in FIGURES:
        modules.append("matplotlib")
    if any(suite.algorithms[a].cls in ("DQN", "PPO") for a in algorithms):
        modules.append("yaml")
    return modules


def figures(suite: Suite, episodes, runs, envs: dict[str, EnvInfo], out: str) -> list[str]:
    """The suite's PNGs under ``out`` (episodic suites: reward per episode and accumulated
    reward as the paper's figures; ``deep``: return against environment steps and the
    performance profiles of the final scores; ``minigrid``: success rate against environment steps)."""
    from sb3_csrl.benchmark import report

    paths = []
    for env in suite.envs:
        rows = episodes[episodes["env"] == env.label]
        if rows.empty:
            continue
        path = os.path.join(out, f"{suite.name}_{env.label}.png")
        if suite.name == "deep":
            budget = int(runs[runs["env"] == env.label]["steps"].max())
            report.plot_steps(rows, envs[env.label], path, f"{env.label}: CSRL, DQN and PPO", budget)
        elif suite.name == "minigrid":
            report.plot_success(rows, path, f"{env.label}: {report.WINDOW}-episode moving success rate")
        elif suite.name in FIGURES:
            report.plot_episodes(rows, envs[env.label], path, f"{suite.name}, {env.label}", bin_size={"fig6": 10, "fig7": 5, "fig8": 2}[suite.name])
        else:
            continue
        paths.append(path)
    if suite.name == "deep" and not runs.empty:
        path = os.path.join(out, "deep_profiles.png")
        report.plot_profiles(runs, path, "deep: final normalized scores, all envs")
        paths.append(path)
    return paths
