"""``csrl-benchmark --suite NAME``: the paper's Figures 6-8 and CSRL beside DQN and PPO (on MiniGrid too), as data.

Usage: ``csrl-benchmark --suite fig6 [--seeds N] [--episodes E] [--steps S] [--workers W]
[--out DIR] [--ray-address ADDR] [--algorithms a,b] [--envs e,f]`` (suites: :mod:`sb3_csrl.benchmark.suites`).

Under ``--out`` (default ``benchmark-results/``): ``<suite>_episodes.csv`` (one row per episode of every
run: suite, algorithm, env, seed, episode, return, length, cumulative env steps, wall time),
``<suite>_runs.csv`` (one row per run), ``<suite>_summary.md``, the suite's PNGs, TensorBoard logs under
``tb/`` and every run's stored result under ``runs/`` (a restart skips the runs found there with
the same settings, and runs again those whose settings, ``--episodes`` or ``--steps`` among
them, changed; a run that raised or whose worker process died is reported from ``errors/``
and the others go on). The command also prints
the suite's table, as the former ``csrl-benchmark`` and ``csrl-benchmark-hierarchical`` did.
Runs go to ``--workers`` local processes, or to Ray with ``--ray-address`` (``auto``, an
address, or ``local`` to start a local instance; ``pip install 'sb3-csrl[ray]'``). The tables
and figures need ``pip install 'sb3-csrl[benchmark]'``; a missing package is named before any run.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import platform
import sys

from sb3_csrl.benchmark.grid import load_results, run_grid
from sb3_csrl.benchmark.report import EnvInfo, episode_table, run_table, summary_markdown
from sb3_csrl.benchmark.suites import SUITES, figures, optional_modules

EXTRAS = {"pandas": ("pandas", "benchmark"), "rliable": ("rliable", "benchmark"), "arch": ("arch", "benchmark"),
          "matplotlib": ("matplotlib", "benchmark"), "yaml": ("pyyaml", "benchmark"), "ray": ("ray", "ray"),
          "minigrid": ("minigrid", "minigrid")}
"""Optional module -> (its pip package, the extra of pyproject.toml that installs it)."""


def missing_packages(modules: list[str]) -> list[str]:
    """The modules of ``modules`` that cannot be imported (looked up, not imported)."""
    missing = []
    for module in modules:
        try:
            found = importlib.util.find_spec(module) is not None
        except ValueError:  # in sys.modules without a spec: imported, so there
            found = True
        if not found:
            missing.append(module)
    return missing


def env_infos(suite, out: str) -> dict[str, EnvInfo]:
    """The suite's envs' optimal and random mean returns, kept in ``out`` (each computed once; an
    env the file lacks, one added to the suite since, say, is computed and added)."""
    path = os.path.join(out, f"{suite.name}_envs.json")
    infos: dict[str, EnvInfo] = {}
    if os.path.exists(path):
        with open(path) as f:
            infos = {k: EnvInfo(**v) for k, v in json.load(f).items()}
    missing = [env for env in suite.envs if env.label not in infos]
    if missing or not os.path.exists(path):
        infos.update({env.label: suite.env_info(env) for env in missing})
        os.makedirs(out, exist_ok=True)
        with open(path, "w") as f:
            json.dump({k: vars(v) for k, v in infos.items()}, f, indent=1)
    return infos


def main(argv: list[str] | None = None) -> int:
    """The ``csrl-benchmark`` command (see the module docstring); returns the exit status."""
    parser = argparse.ArgumentParser(prog="csrl-benchmark", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--suite", required=True, choices=list(SUITES))
    parser.add_argument("--seeds", type=int, default=None, help="seeds 0..N-1 (default: the suite's)")
    parser.add_argument("--episodes", type=int, default=None, help="episodes per run (default: the suite's)")
    parser.add_argument("--steps", type=int, default=None, help="env steps per run, for suites with a step budget")
    parser.add_argument("--workers", type=int, default=1, help="runs in parallel on this machine")
    parser.add_argument("--ray-address", default=None, help="run on Ray: 'auto', an address, or 'local'")
    parser.add_argument("--out", default="benchmark-results", help="folder for the data, figures and summary")
    parser.add_argument("--algorithms", default=None, help="comma-separated rows of the suite (default: the paper's set)")
    parser.add_argument("--envs", default=None, help="comma-separated env labels of the suite (default: all of them)")
    parser.add_argument("--n-envs", type=int, default=None,
                        help="parallel envs of the tabular rows (CSRL, its baselines, R-MAXQ): one model learns from all of them")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = parser.parse_args(argv)
    if args.n_envs is not None and args.n_envs < 1:
        parser.error(f"--n-envs must be at least 1, got {args.n_envs}")
    suite = SUITES[args.suite]
    algorithms = suite.default if args.algorithms is None else [a.strip() for a in args.algorithms.split(",")]
    unknown = [a for a in algorithms if a not in suite.algorithms]
    if unknown:
        parser.error(f"suite {suite.name} has no {unknown}; its rows: {list(suite.algorithms)}")
    labels = [e.label for e in suite.envs]
    envs = labels if args.envs is None else [e.strip() for e in args.envs.split(",")]
    unknown = [e for e in envs if e not in labels]
    if unknown:
        parser.error(f"suite {suite.name} has no env {unknown}; its envs: {labels}")
    missing = missing_packages(optional_modules(suite, algorithms) + (["ray"] if args.ray_address is not None else []))
    if missing:  # before any run: the tables and figures come after the last one
        extras = ",".join(sorted({EXTRAS[m][1] for m in missing}))
        parser.error(f"suite {suite.name} needs {', '.join(EXTRAS[m][0] for m in missing)}, not installed: "
                     f"pip install 'sb3-csrl[{extras}]' (from a checkout: pip install -e '.[{extras}]')")
    infos = env_infos(suite, args.out)
    specs = suite.specs(args.seeds or suite.seeds, args.episodes, args.steps, algorithms, envs, n_envs=args.n_envs)
    print(f"{suite.name}: {len(specs)} runs ({', '.join(algorithms)} on {', '.join(envs)}), output in {args.out}",
          flush=True)
    errors = run_grid(specs, args.out, workers=args.workers, ray_address=args.ray_address, progress=not args.no_progress, fresh=suite.fresh)
    results = load_results(args.out, specs)
    for key, message in errors.items():
        print(f"\nrun {key} failed:\n{message}", file=sys.stderr)
    if not results:
        print("no run finished", file=sys.stderr)
        return 1
    episodes, runs = episode_table(results), run_table(results, infos)
    episodes.to_csv(os.path.join(args.out, f"{suite.name}_episodes.csv"), index=False)
    runs.to_csv(os.path.join(args.out, f"{suite.name}_runs.csv"), index=False)
    pngs = figures(suite, episodes, runs, infos, args.out)
    summary = summary_markdown(runs, infos)
    table = suite.table(runs, results, infos)
    with open(os.path.join(args.out, f"{suite.name}_summary.md"), "w") as f:
        f.write(f"## {suite.name}\n\n`csrl-benchmark {' '.join(argv if argv is not None else sys.argv[1:])}` on "
                f"{platform.node() or 'this machine'} ({os.cpu_count()} cores, Python {platform.python_version()}), "
                f"{len(results)} of {len(specs)} runs\n\n{summary}\n\n```\n{table}\n```\n")
        for png in pngs:
            f.write(f"\n![{os.path.basename(png)}]({os.path.basename(png)})\n")
    print()
    print(table)
    print(f"\n{len(results)}/{len(specs)} runs; per-episode data {suite.name}_episodes.csv, per-run {suite.name}_runs.csv, "
          f"summary {suite.name}_summary.md, figures {', '.join(os.path.basename(p) for p in pngs) or 'none'}, TensorBoard tb/")
    return 1 if errors else 0


def entry_point() -> None:
    """``csrl-benchmark`` as a console script."""
    raise SystemExit(main())


if __name__ == "__main__":
    entry_point()
