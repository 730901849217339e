"""The benchmark command end to end on a tiny grid: its data, figures and summary, a restart
that skips finished runs, a failing run among others, and Ray giving what local workers give."""

from __future__ import annotations

import json
import os

import numpy as np
import pandas as pd
import pytest

import sb3_csrl.benchmark.runs as runs_module
from sb3_csrl.benchmark.command import main
from sb3_csrl.benchmark.suites import SUITES

TINY = ["--suite", "fig6", "--seeds", "2", "--episodes", "3", "--algorithms", "csrl,factored_rmax", "--no-progress"]
SAME_ACROSS_BACKENDS = ["suite", "algorithm", "env", "seed", "episode", "return", "length", "steps"]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench")
    assert main([*TINY, "--out", str(out)]) == 0
    return out


def test_the_tables_figures_and_summary_are_written(tiny):
    episodes = pd.read_csv(tiny / "fig6_episodes.csv")
    assert list(episodes.columns) == ["suite", "algorithm", "env", "seed", "episode", "return", "length", "steps", "wall_time"]
    assert len(episodes) == 2 * 2 * 3
    assert (tiny / "fig6_PickupPlace.png").stat().st_size > 10_000
    assert any("tfevents" in f for _, _, files in os.walk(tiny / "tb") for f in files)
    runs = pd.read_csv(tiny / "fig6_runs.csv")
    assert len(runs) == 4
    for _, run in runs.iterrows():
        mine = episodes[(episodes["algorithm"] == run["algorithm"]) & (episodes["seed"] == run["seed"])]
        assert run["accumulated"] == pytest.approx(mine["return"].sum())
        assert run["steps"] == mine["steps"].iloc[-1] == mine["length"].sum()
    summary = (tiny / "fig6_summary.md").read_text()
    for algo in ("csrl", "factored_rmax"):
        accumulated = runs[runs["algorithm"] == algo]["accumulated"].mean()  # the IQM of two runs is their mean
        assert f"| {algo} | 2 | {accumulated:.0f} [" in summary


def test_a_restart_skips_the_finished_runs(tiny, monkeypatch):
    def must_not_run(*args, **kwargs):
        raise AssertionError("a finished run was run again")

    monkeypatch.setattr("sb3_csrl.benchmark.grid.execute", must_not_run)
    before = {f: os.path.getmtime(tiny / "runs" / f) for f in _stored(tiny)}
    assert main([*TINY, "--out", str(tiny)]) == 0
    assert {f: os.path.getmtime(tiny / "runs" / f) for f in _stored(tiny)} == before


def _stored(out) -> list[str]:
    return sorted(os.path.relpath(os.path.join(root, f), out / "runs") for root, _, files in os.walk(out / "runs") for f in files)


def test_a_failing_run_is_reported_and_the_others_finish(tmp_path, monkeypatch, capsys):
    make_model = runs_module.make_model

    def fails_for_seed_1(spec, tensorboard_log):
        if spec.seed == 1 and spec.algorithm == "csrl":
            raise RuntimeError("a bad run")
        return make_model(spec, tensorboard_log)

    monkeypatch.setattr(runs_module, "make_model", fails_for_seed_1)
    assert main([*TINY, "--out", str(tmp_path)]) == 1
    assert "run fig6/csrl/PickupPlace/seed1 failed" in capsys.readouterr().err
    assert "RuntimeError: a bad run" in (tmp_path / "errors" / "fig6" / "csrl" / "PickupPlace" / "seed1.txt").read_text()
    assert len(pd.read_csv(tmp_path / "fig6_runs.csv")) == 3
    monkeypatch.setattr(runs_module, "make_model", make_model)
    assert main([*TINY, "--out", str(tmp_path)]) == 0  # the restart runs only the failed one
    assert len(pd.read_csv(tmp_path / "fig6_runs.csv")) == 4
    assert not (tmp_path / "errors" / "fig6" / "csrl" / "PickupPlace" / "seed1.txt").exists()


def test_ray_gives_the_table_local_workers_give(tiny, tmp_path):
    """Two of the tiny grid's runs on Ray (each in a fresh Ray worker: a worker's start, with
    torch, is most of the test's time) against the same runs run locally."""
    pytest.importorskip("ray")
    assert main([*TINY, "--out", str(tmp_path), "--ray-address", "local", "--algorithms", "csrl"]) == 0
    local = pd.read_csv(tiny / "fig6_episodes.csv")
    local = local[local["algorithm"] == "csrl"][SAME_ACROSS_BACKENDS].sort_values(SAME_ACROSS_BACKENDS[:5]).reset_index(drop=True)
    ray = pd.read_csv(tmp_path / "fig6_episodes.csv")[SAME_ACROSS_BACKENDS].sort_values(SAME_ACROSS_BACKENDS[:5]).reset_index(drop=True)
    assert len(ray) == 2 * 3  # two seeds, three episodes
    pd.testing.assert_frame_equal(local, ray)


def test_two_local_workers_give_the_table_one_gives(tiny, tmp_path):
    assert main([*TINY, "--out", str(tmp_path), "--workers", "2"]) == 0
    one = pd.read_csv(tiny / "fig6_episodes.csv")[SAME_ACROSS_BACKENDS].sort_values(SAME_ACROSS_BACKENDS[:5]).reset_index(drop=True)
    two = pd.read_csv(tmp_path / "fig6_episodes.csv")[SAME_ACROSS_BACKENDS].sort_values(SAME_ACROSS_BACKENDS[:5]).reset_index(drop=True)
    pd.testing.assert_frame_equal(one, two)


def test_an_unknown_row_is_refused_by_name(tmp_path, capsys):
    with pytest.raises(SystemExit):
        main(["--suite", "fig6", "--algorithms", "csrl,dqn", "--out", str(tmp_path)])
    assert "suite fig6 has no ['dqn']" in capsys.readouterr().err


def test_an_unknown_env_is_refused_by_name(tmp_path, capsys):
    with pytest.raises(SystemExit):
        main(["--suite", "deep", "--envs", "Taxi,CartPole", "--out", str(tmp_path)])
    assert "suite deep has no env ['CartPole']" in capsys.readouterr().err


def test_envs_selects_the_suites_columns():
    suite = SUITES["deep"]
    specs = suite.specs(1, None, 1000, ["csrl"], ["PickupPlace"])
    assert [(s.env, s.steps) for s in specs] == [("PickupPlace", 1000)]
    assert {s.env for s in suite.specs(1, None, None, ["csrl"])} == {"PickupPlace", "Taxi"}


def test_every_suite_makes_its_specs():
    """Every suite's grid can be built (without running it), with the budgets it documents."""
    from sb3_csrl.benchmark.suites import zoo_settings

    assert {name: len(s.envs) for name, s in SUITES.items()} == {"fig6": 1, "fig7": 1, "fig8": 1, "sparse": 5, "scale": 8, "deep": 2, "toytext": 1, "memory": 1}
    sparse = {(s.env, s.algorithm): s for s in SUITES["sparse"].specs(1, None, None, ["csrl", "csrl_paper"])}
    assert sparse["HouseholdSparse", "csrl"].episodes == 200 and sparse["PickupPlaceSparse", "csrl"].env_kwargs == {"sparse": True}
    assert sparse["PickupPlace", "csrl_paper"].settings == {"goal_directed": False}
    assert SUITES["fig6"].algorithms["factored_rmax"].settings == {"task_selection": "random"}  # through the tasks, as the paper ran it
    settings, n_envs = zoo_settings("ppo", "CSRL/PickupPlace-v0")
    assert n_envs == 8 and settings["policy"] == "MlpPolicy" and "n_timesteps" not in settings
    settings, n_envs = zoo_settings("dqn", "Taxi-v4")
    assert n_envs == 1 and "env_wrapper" not in settings
    assert json.dumps(settings)  # plain data: it travels to workers
    assert np.isfinite(settings["learning_rate"])


ROWS = [(suite, algo, env.label) for suite, s in SUITES.items() for algo in s.algorithms for env in s.envs]


def _spec(suite_name: str, algo: str, env_label: str, monkeypatch):
    """The run :meth:`Suite.specs` makes for one row on one env (seed 0). Its ``info`` (optimal
    and random mean returns, 20 s for ``N8``) only sets ``spec.optimal``, which the model never
    reads: a placeholder stands in, in a cache of this test's own."""
    import sb3_csrl.benchmark.suites as suites_module
    from sb3_csrl.benchmark.report import EnvInfo

    suite = SUITES[suite_name]
    monkeypatch.setattr(suites_module, "_ENV_INFO", {})
    monkeypatch.setattr(suite, "info", lambda env: EnvInfo(env.label, 0.0, 0.0))
    (spec,) = suite.specs(1, None, None, [algo], [env_label])
    return spec


@pytest.mark.parametrize("suite_name, algo, env_label", ROWS, ids=["/".join(row) for row in ROWS])
def test_every_row_builds_its_model_on_every_env(suite_name, algo, env_label, monkeypatch):
    """Every row of every suite constructs its model on its env as a run does (``make_model``:
    settings, objects resolved, env made with its kwargs and wrapper; DQN and PPO with their rl-zoo
    settings), and predicts an action for each of the env's reset observations, without learning:
    a typo in a row fails here, not hours into the benchmark."""
    spec = _spec(suite_name, algo, env_label, monkeypatch)
    model = runs_module.make_model(spec, None)
    env = model.get_env()
    try:
        actions, _ = model.predict(env.reset(), deterministic=True)
        assert len(actions) == env.num_envs == spec.n_envs
        assert all(model.action_space.contains(a) for a in actions)
        assert model.num_timesteps == 0
    finally:
        env.close()


@pytest.mark.parametrize("field, typo, error, named", [
    ("settings", {"task_selecton": "random"}, TypeError, "task_selecton"),
    ("objects", {"task_order": "csrl_envs.household:fixed_room_ordr"}, AttributeError, "fixed_room_ordr"),
    ("env_kwargs", {"sparce": True}, TypeError, "sparce"),
])
def test_a_typo_in_a_row_fails_the_build_by_name(field, typo, error, named, monkeypatch):
    """What the test above catches: a row with a misspelled setting, ``objects`` reference or env
    keyword does not build, and the error names the misspelling."""
    from dataclasses import replace

    spec = _spec("fig8", "multi_frmax", "Household", monkeypatch)
    with pytest.raises(error, match=named):
        runs_module.make_model(replace(spec, **{field: {**getattr(spec, field), **typo}}), None)


def test_the_readme_lists_every_suite():
    """The README's table of suites has one row per suite of ``SUITES``, and no other."""
    from pathlib import Path

    readme = (Path(__file__).resolve().parent.parent / "README.md").read_text()
    table = readme[readme.index("| suite | what it runs |"):]
    table = table[: table.index("\n\n")]
    listed = [line.split("`")[1] for line in table.splitlines()[2:]]
    assert sorted(listed) == sorted(SUITES), "README.md's table of suites and sb3_csrl.benchmark.suites.SUITES differ"


@pytest.mark.parametrize("n", [1, 2, 3, 4, 5, 8, 10, 17])
def test_the_iqm_is_rliable_s_bit_for_bit(n):
    from rliable import metrics

    from sb3_csrl.benchmark.report import iqm

    scores = np.random.default_rng(n).normal(size=(n, 1)) * 1000
    scores[0] = scores[-1]  # ties too
    assert iqm(scores) == metrics.aggregate_iqm(scores)

