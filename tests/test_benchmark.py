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


@pytest.mark.slow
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


@pytest.mark.slow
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
    from sb3_csrl.benchmark.suites import zoo_entry

    assert {name: len(s.envs) for name, s in SUITES.items()} == {
        "fig6": 1, "fig7": 1, "fig8": 1, "sparse": 5, "scale": 8, "deep": 2, "toytext": 1, "memory": 1, "minigrid": 7}
    sparse = {(s.env, s.algorithm): s for s in SUITES["sparse"].specs(1, None, None, ["csrl", "csrl_paper"])}
    assert sparse["HouseholdSparse", "csrl"].episodes == 200 and sparse["PickupPlaceSparse", "csrl"].env_kwargs == {"sparse": True}
    assert sparse["PickupPlace", "csrl_paper"].settings == {"goal_directed": False}
    assert SUITES["fig6"].algorithms["factored_rmax"].settings == {"task_selection": "random"}  # through the tasks, as the paper ran it
    zoo = zoo_entry("ppo", "CSRL/PickupPlace-v0")
    assert zoo.n_envs == 8 and zoo.settings["policy"] == "MlpPolicy" and "n_timesteps" not in zoo.settings
    assert zoo.normalize is None and zoo.wrapper is None
    zoo = zoo_entry("dqn", "Taxi-v4")
    assert zoo.n_envs == 1 and "env_wrapper" not in zoo.settings and zoo.wrapper == "csrl_envs.taxi:TaxiHierarchy"
    assert json.dumps(zoo.settings)  # plain data: it travels to workers
    assert np.isfinite(zoo.settings["learning_rate"])


ROWS = [(suite, algo, env.label) for suite, s in SUITES.items() for algo in s.algorithms for env in s.envs]


def _row_param(suite: str, algo: str, label: str):
    """A tabular row on an env whose registry entry says its ``predict`` takes long (DoorKey-8x8
    and UnlockPickup: tasks of 0.6 and 2.5 million states, GBs built by each algorithm) runs
    under ``-m slow``; DQN and PPO build a network, whatever the env."""
    from csrl_envs.registry import BUNDLED_ENVS

    env_id = next(e.env_id for e in SUITES[suite].envs if e.label == label)
    tabular = SUITES[suite].algorithms[algo].cls not in ("DQN", "PPO")
    slow = tabular and any(e.id == env_id and e.slow_predict for e in BUNDLED_ENVS)
    return pytest.param(suite, algo, label, id=f"{suite}/{algo}/{label}", marks=[pytest.mark.slow] if slow else [])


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


@pytest.mark.parametrize("suite_name, algo, env_label", [_row_param(*row) for row in ROWS])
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



# -- the minigrid suite -------------------------------------------------------------------------


def test_minigrid_rows_run_tabular_on_the_symbolic_env_and_deep_on_minigrid_s_own(monkeypatch):
    """CSRL and flat R-MAX on ``CSRL/MiniGrid-DoorKey-5x5-v0`` for 20,000 steps; PPO and DQN on
    MiniGrid's env with rl-zoo's FlatObsWrapper, VecNormalize (its gamma) and rl-zoo's 100,000 steps."""
    specs = {a: _spec("minigrid", a, "DoorKey5x5", monkeypatch) for a in SUITES["minigrid"].default}
    for algo in ("csrl", "factored_rmax_flat"):
        spec = specs[algo]
        assert (spec.env_id, spec.wrapper, spec.normalize, spec.steps, spec.check) == ("CSRL/MiniGrid-DoorKey-5x5-v0", None, None, 20_000, "success")
    assert specs["factored_rmax_flat"].settings == {}  # no task_selection: flat over all features
    assert runs_module.make_model(specs["factored_rmax_flat"], None).planning == "global"
    for algo, n_envs in (("ppo", 8), ("dqn", 1)):
        spec = specs[algo]
        assert (spec.env_id, spec.wrapper, spec.env_kwargs) == ("minigrid:MiniGrid-DoorKey-5x5-v0", "minigrid.wrappers:FlatObsWrapper", {})
        assert (spec.normalize, spec.n_envs, spec.steps, spec.check) == ({"gamma": 0.99}, n_envs, 100_000, "success")
    assert specs["ppo"].settings["learning_rate"] == 2.5e-4 and specs["ppo"].settings["n_steps"] == 128


def test_minigrid_ppo_entries_are_rl_zoo_s_as_shipped_and_dqn_has_their_budgets():
    import yaml

    from sb3_csrl.zoo import config_path

    rl_zoo3 = pytest.importorskip("rl_zoo3")
    with open(os.path.join(os.path.dirname(rl_zoo3.__file__), "hyperparams", "ppo.yml")) as f:
        theirs = {k: v for k, v in yaml.safe_load(f).items() if k.startswith("MiniGrid-")}
    ours = {}
    for algo in ("ppo", "dqn"):
        with open(config_path(algo)) as f:
            ours[algo] = {k: v for k, v in yaml.safe_load(f).items() if k.startswith("MiniGrid-")}
    assert "MiniGrid-DoorKey-5x5-v0" in theirs and all(ours["ppo"][k] == v for k, v in theirs.items())
    assert set(ours["ppo"]) - set(theirs) == {"MiniGrid-DoorKey-6x6-v0", "MiniGrid-DoorKey-8x8-v0", "MiniGrid-UnlockPickup-v0"}
    assert {k: v["n_timesteps"] for k, v in ours["dqn"].items()} == {k: ours["ppo"][k]["n_timesteps"] for k in ours["dqn"]}
    columns = {env.deep_env_id.partition(":")[2] for env in SUITES["minigrid"].envs}
    assert set(ours["dqn"]) == columns | {"MiniGrid-UnlockPickup-v0"}


def test_minigrid_fields_change_the_digest_and_leave_the_old_specs_digests(monkeypatch):
    from dataclasses import replace

    spec = _spec("minigrid", "ppo", "DoorKey5x5", monkeypatch)
    for change in ({"normalize": None}, {"normalize": {"gamma": 0.9}}, {"env_id": "minigrid:MiniGrid-DoorKey-8x8-v0"}, {"wrapper": None}):
        assert replace(spec, **change).digest != spec.digest
    # deep/ppo/Taxi/seed0 as stored before normalize was a field (a RECORD_FORMAT bump changes it)
    assert _spec("deep", "ppo", "Taxi", monkeypatch).digest == "2da636cf58"


def test_vecnormalize_leaves_the_recorded_minigrid_returns_minigrid_s_own(monkeypatch):
    """PPO's VecNormalize (rl-zoo's ``normalize: true``) scales the rewards the learner sees, while
    Monitor, inside it, reports MiniGrid's own returns: ``1 - 0.9 * length / 250`` at the goal, 0 otherwise."""
    from stable_baselines3.common.vec_env import VecNormalize

    env = runs_module.make_model(_spec("minigrid", "ppo", "DoorKey5x5", monkeypatch), None).get_env()
    assert isinstance(env, VecNormalize) and env.gamma == 0.99 and env.norm_obs and env.norm_reward
    rng, successes = np.random.default_rng(0), 0
    env.reset()
    while successes < 2:  # a random policy reaches the goal in about 3% of its episodes
        _, scaled, dones, infos = env.step(rng.integers(7, size=env.num_envs))
        for k in np.flatnonzero(dones):
            r, length = infos[k]["episode"]["r"], infos[k]["episode"]["l"]
            assert r == pytest.approx(1 - 0.9 * length / 250 if r > 0 else 0.0)
            assert env.get_original_reward()[k] == pytest.approx(r)
            if r > 0:
                successes += 1
                assert scaled[k] != pytest.approx(r)
    env.close()


def _minigrid_result(algo: str, seed: int, episodes: list[tuple[float, int]], steps: int, gap: float | None = None) -> dict:
    """A stored result of a ``minigrid`` run with these (return, length) episodes."""
    lengths = [length for _, length in episodes]
    result = {"spec": {"suite": "minigrid", "algorithm": algo, "env": "DoorKey5x5", "seed": seed, "check": "success"},
              "episodes": {"return": [r for r, _ in episodes], "length": lengths, "steps": np.cumsum(lengths).tolist(),
                           "wall": [0.0] * len(episodes)}, "steps": steps, "wall": 1.5, "peak_memory_mb": 300.0}
    return result if gap is None else {**result, "optimality_gap": gap}


def test_minigrid_table_gives_the_steps_to_0_95_their_ratios_and_the_gaps(tmp_path):
    """CSRL succeeds from its first episode (0.95 after 50 episodes, 500 steps); PPO after 50
    failures of 250 steps (0.95 with 48 of the last 50: 12,980 steps, 26x); flat R-MAX never."""
    from sb3_csrl.benchmark.report import EnvInfo, episode_table, plot_success, run_table
    from sb3_csrl.benchmark.suites import _minigrid_table

    win = (1 - 0.9 * 10 / 250, 10)
    results = [r for seed in (0, 1) for r in (
        _minigrid_result("csrl", seed, [win] * 100, 20_000, gap=0.0),
        _minigrid_result("factored_rmax_flat", seed, [(0.0, 200)] * 100, 20_000, gap=0.5),
        _minigrid_result("ppo", seed, [(0.0, 250)] * 50 + [win] * 100, 100_000),
    )]
    envs = {"DoorKey5x5": EnvInfo("DoorKey5x5", 0.9646, 0.09)}
    runs = run_table(results, envs)
    assert runs[runs["algorithm"] == "ppo"]["steps_to_0.95_success"].tolist() == [12_980, 12_980]
    table = _minigrid_table(runs, results, envs)
    assert "ppo / csrl, median steps: 26.0x to 0.95 success, 26.0x to 0.95 normalized" in table
    assert "factored_rmax_flat / csrl, median steps: over 40x (not within 20000) to 0.95 success" in table
    ppo_line = next(line for line in table.splitlines() if line.strip().startswith("ppo "))
    assert "12980 (12980-12980)" in ppo_line and "0.001 (0.001-0.001) *" in ppo_line  # 0.9646 - 0.964, not exact
    assert "0.000 (0.000-0.000)" in next(line for line in table.splitlines() if line.strip().startswith("csrl "))
    plot_success(episode_table(results), str(tmp_path / "success.png"), "DoorKey5x5", points=10)  # the suite's: 100 points, 10 s
    assert (tmp_path / "success.png").stat().st_size > 10_000


def test_minigrid_missing_is_named_with_its_extra(tmp_path, monkeypatch, capsys):
    import sys

    monkeypatch.setitem(sys.modules, "minigrid", None)  # import minigrid fails
    with pytest.raises(SystemExit):
        main(["--suite", "minigrid", "--out", str(tmp_path)])
    assert "suite minigrid needs minigrid, not installed: pip install 'sb3-csrl[minigrid]'" in capsys.readouterr().err
    assert not (tmp_path / "runs").exists()


@pytest.mark.slow
def test_the_minigrid_suite_end_to_end(tmp_path, capsys):
    """One seed of every row on DoorKey 5x5 at 3,000 steps, each run in a process of its own: CSRL
    and flat R-MAX succeed and are optimal from every start; DQN's gap is its shortfall, marked.
    (The suite's larger envs need more steps than 3,000: their own budgets, in the suite.)"""
    assert main(["--suite", "minigrid", "--envs", "DoorKey5x5", "--seeds", "1", "--steps", "3000", "--no-progress",
                 "--out", str(tmp_path)]) == 0
    runs = pd.read_csv(tmp_path / "minigrid_runs.csv").set_index("algorithm")
    for algo in ("csrl", "factored_rmax_flat"):
        assert runs.loc[algo, "steps_to_0.95_success"] < 3000 and runs.loc[algo, "optimality_gap"] == 0.0
    assert np.isnan(runs.loc["ppo", "optimality_gap"]) and set(runs["steps"]) == {3000, 3072}  # PPO: whole rollouts of 8 x 128
    assert " *" in capsys.readouterr().out and (tmp_path / "minigrid_DoorKey5x5.png").exists()


def test_env_infos_adds_an_env_the_stored_file_lacks(tmp_path):
    """A suite that gained an env after its ``<suite>_envs.json`` was written: the new env's
    optimum is computed and added, the stored ones are read, not recomputed."""
    import json
    from types import SimpleNamespace

    from sb3_csrl.benchmark.command import env_infos
    from sb3_csrl.benchmark.report import EnvInfo

    (tmp_path / "toy_envs.json").write_text(json.dumps({"Old": {"label": "Old", "optimal": 1.0, "random": 0.0}}))
    asked = []
    suite = SimpleNamespace(name="toy", envs=[SimpleNamespace(label="Old"), SimpleNamespace(label="New")],
                            env_info=lambda env: asked.append(env.label) or EnvInfo("New", 2.0, 0.5))
    infos = env_infos(suite, str(tmp_path))
    assert asked == ["New"] and infos["New"].optimal == 2.0 and infos["Old"].optimal == 1.0
    assert set(json.loads((tmp_path / "toy_envs.json").read_text())) == {"Old", "New"}


def test_n_envs_runs_the_tabular_rows_on_that_many_envs(tmp_path):
    """``--n-envs 4``: the CSRL row learns from 4 envs (its steps a multiple of 4, its episodes
    from every env) and its optimality check lands on the first count at or after each 100."""
    assert main(["--suite", "fig6", "--seeds", "1", "--episodes", "6", "--algorithms", "csrl", "--n-envs", "4", "--no-progress",
                 "--out", str(tmp_path)]) == 0
    runs = pd.read_csv(tmp_path / "fig6_runs.csv")
    assert list(runs["n_envs"]) == [4] and runs["steps"].iloc[0] % 4 == 0
    (stored,) = [json.load(open(os.path.join(root, f))) for root, _, files in os.walk(tmp_path / "runs") for f in files if f.endswith(".json")]
    assert stored["spec"]["n_envs"] == 4 and len(stored["episodes"]["return"]) >= 6  # the last step may end several
    with pytest.raises(SystemExit):
        main(["--suite", "fig6", "--n-envs", "0", "--out", str(tmp_path)])


def test_the_vec_row_runs_csrl_with_ppos_envs_and_n_envs_leaves_dqn_and_ppo_alone(monkeypatch):
    specs = {s.algorithm: s for s in _deep_specs(monkeypatch, n_envs=2) if s.env == "PickupPlace"}
    assert specs["csrl_vec"].n_envs == specs["ppo"].n_envs == 8  # rl-zoo's PPO entry: 8 envs
    assert specs["csrl"].n_envs == 2 and specs["dqn"].n_envs == 1


def _deep_specs(monkeypatch, n_envs):
    import sb3_csrl.benchmark.suites as suites_module
    from sb3_csrl.benchmark.report import EnvInfo

    suite = SUITES["deep"]
    monkeypatch.setattr(suites_module, "_ENV_INFO", {})
    monkeypatch.setattr(suite, "info", lambda env: EnvInfo(env.label, 0.0, 0.0))
    return suite.specs(1, None, None, list(suite.algorithms), n_envs=n_envs)


def test_speed_command_prints_the_ratio_and_fails_above_max_ratio(capsys):
    """``python -m sb3_csrl.benchmark.speed``: a row per seed with the floor, CSRL's cost and
    their ratio; ``--max-ratio`` turns the median into CI's pass or fail."""
    from sb3_csrl.benchmark import speed

    assert speed.main(["--steps", "400", "--seeds", "1", "--max-ratio", "1000"]) == 0
    out = capsys.readouterr().out
    assert "median ratio" in out and "floor us/step" in out and "loop us/step" in out and "loop* us/step" in out and "own us/step" in out
    assert speed.main(["--steps", "400", "--seeds", "1", "--max-ratio", "0.001"]) == 1  # no learner is that fast
    assert "above --max-ratio" in capsys.readouterr().out


def test_speed_command_s_loop_star_replays_csrl_s_own_episodes():
    """``loop*`` takes the actions CSRL took (recorded in an untimed run of the same seed): the
    learner that learns nothing walks the same episodes, so ``own`` leaves their resets out."""
    from sb3_csrl import CSRL
    from sb3_csrl.benchmark import speed

    taken = speed.csrl_actions("CSRL/PickupPlace-v0", 10_000, 1)
    model = CSRL("CSRL/PickupPlace-v0", seed=1).learn(10_000)
    assert len(taken) == 10_000
    random_episodes = speed.loop_per_step("CSRL/PickupPlace-v0", 10_000, 1)[1]
    assert speed.loop_per_step("CSRL/PickupPlace-v0", 10_000, 1, taken)[1] == model._episode_num > 2 * random_episodes


def test_a_run_freezes_only_what_outlives_the_runs_before_it(monkeypatch):
    """``execute`` keeps the process's objects out of the collector's full passes
    (``gc.freeze``) after collecting what earlier runs left: an earlier run's model, cyclic
    garbage once the run is over, is freed, not frozen for good."""
    import gc
    import weakref

    made = []
    real = runs_module.make_model

    def spy(spec, tensorboard_log):
        model = real(spec, tensorboard_log)
        made.append(weakref.ref(model.core))
        return model

    monkeypatch.setattr(runs_module, "make_model", spy)
    spec = runs_module.RunSpec("fig6", "csrl", "PickupPlace", 0, "CSRL", episodes=2)
    try:
        runs_module.execute(spec)
        runs_module.execute(spec)
        assert made[0]() is None  # the first run's core: collected before the second run froze the rest
        assert gc.get_freeze_count() > 0
    finally:
        gc.unfreeze()
