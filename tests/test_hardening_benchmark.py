"""``csrl-benchmark`` as a user hits it: a rerun under other settings, a worker process killed
mid-sweep, an optional package missing (issue "Hardening, round two")."""

from __future__ import annotations

import dataclasses
import os
import shutil
import signal
import sys
from pathlib import Path

import pandas as pd
import pytest

import sb3_csrl.benchmark.runs as runs_module
from sb3_csrl.benchmark.command import main
from sb3_csrl.benchmark.suites import SUITES

TINY = ["--suite", "fig6", "--seeds", "2", "--episodes", "3", "--algorithms", "csrl,factored_rmax", "--no-progress"]


def must_not_run(*args, **kwargs):
    raise AssertionError("a run was run")


def test_a_rerun_with_other_episodes_runs_again_and_the_table_follows(tmp_path, monkeypatch):
    """``--episodes 3`` into the ``--out`` of an ``--episodes 2`` sweep: 3-episode runs, not the
    stored 2-episode ones; the old results stay and ``--episodes 2`` finds them again."""
    one = ["--suite", "fig6", "--seeds", "1", "--algorithms", "csrl", "--no-progress", "--out", str(tmp_path)]
    assert main([*one, "--episodes", "2"]) == 0
    for stored in (tmp_path / "runs" / "fig6" / "csrl" / "PickupPlace").glob("seed0-*.json"):
        shutil.copy(stored, stored.parent / "seed0.json")  # as the command stored it before settings were part of the name
    assert main([*one, "--episodes", "3"]) == 0
    assert len(pd.read_csv(tmp_path / "fig6_episodes.csv")) == 3
    assert list(pd.read_csv(tmp_path / "fig6_runs.csv")["episodes"]) == [3]
    assert "3 x optimal mean return" in (tmp_path / "fig6_summary.md").read_text()

    monkeypatch.setattr("sb3_csrl.benchmark.grid.execute", must_not_run)
    assert main([*one, "--episodes", "2"]) == 0  # the 2-episode result is still there, under its settings
    assert list(pd.read_csv(tmp_path / "fig6_runs.csv")["episodes"]) == [2]


@pytest.mark.parametrize("change", [
    {"episodes": 40}, {"steps": 1000}, {"settings": {"m": 5}}, {"objects": {"dbn": "csrl_envs.pickup_place:diuk_dbn()"}},
    {"env_kwargs": {"sparse": True}}, {"check": None}, {"cls": "FactoredRMAX"}, {"wrapper": "csrl_envs.taxi:TaxiHierarchy"},
    {"env_id": "CSRL/MiniGrid-DoorKey-5x5-v0"}, {"normalize": {"gamma": 0.99}},
])
def test_every_setting_that_changes_a_result_changes_where_it_is_stored(change):
    (spec,) = SUITES["fig6"].specs(1, 25, None, ["csrl"])
    assert dataclasses.replace(spec, **change).digest != spec.digest
    assert dataclasses.replace(spec, optimal=spec.optimal + 1e-15).digest == spec.digest  # derived from the env


def test_a_killed_worker_is_reported_and_the_other_runs_finish(tmp_path, monkeypatch, capsys):
    """kill -9 of the worker running csrl seed 1 (2 workers, fork): that run is in errors/ with the
    signal, the three others (the one the broken pool stopped beside it too) finish."""
    parent = os.getpid()
    make_model = runs_module.make_model

    def killed_for_seed_1(spec, tensorboard_log):
        if spec.seed == 1 and spec.algorithm == "csrl":
            if os.getpid() == parent:
                raise AssertionError("the run was not in a worker process")
            os.kill(os.getpid(), signal.SIGKILL)
        return make_model(spec, tensorboard_log)

    monkeypatch.setattr(runs_module, "make_model", killed_for_seed_1)
    assert main([*TINY, "--workers", "2", "--out", str(tmp_path)]) == 1
    assert "run fig6/csrl/PickupPlace/seed1 failed" in capsys.readouterr().err
    error = (tmp_path / "errors" / "fig6" / "csrl" / "PickupPlace" / "seed1.txt").read_text()
    assert "worker process" in error and "died" in error and "signal 9 (SIGKILL" in error
    assert sorted(os.listdir(tmp_path / "errors" / "fig6" / "csrl" / "PickupPlace")) == ["seed1.txt"]
    runs = pd.read_csv(tmp_path / "fig6_runs.csv")
    assert sorted(zip(runs["algorithm"], runs["seed"])) == [("csrl", 0), ("factored_rmax", 0), ("factored_rmax", 1)]
    assert set(runs["episodes"]) == {3}

    monkeypatch.setattr(runs_module, "make_model", make_model)
    assert main([*TINY, "--workers", "2", "--out", str(tmp_path)]) == 0  # the restart runs only the killed one
    assert len(pd.read_csv(tmp_path / "fig6_runs.csv")) == 4
    assert not (tmp_path / "errors" / "fig6" / "csrl" / "PickupPlace" / "seed1.txt").exists()


def test_a_missing_optional_package_is_named_before_any_run(tmp_path, monkeypatch, capsys):
    """As after ``pip install -e '.[ray]'`` without matplotlib: an argparse error naming the package
    and the extra, before any run (the figures come after the last run)."""
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib fails
    monkeypatch.setattr("sb3_csrl.benchmark.grid.execute", must_not_run)
    with pytest.raises(SystemExit) as exit:
        main([*TINY, "--out", str(tmp_path)])
    assert exit.value.code == 2
    err = capsys.readouterr().err
    assert "suite fig6 needs matplotlib, not installed: pip install 'sb3-csrl[benchmark]'" in err
    assert not (tmp_path / "runs").exists() and not (tmp_path / "errors").exists()

    monkeypatch.setitem(sys.modules, "ray", None)
    with pytest.raises(SystemExit):
        main([*TINY, "--out", str(tmp_path), "--ray-address", "local"])
    assert "needs matplotlib, ray, not installed: pip install 'sb3-csrl[benchmark,ray]'" in capsys.readouterr().err


def test_the_ray_extra_brings_what_the_benchmark_needs():
    tomllib = pytest.importorskip("tomllib")  # Python 3.11+
    extras = tomllib.loads((Path(__file__).parents[1] / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    assert "sb3-csrl[benchmark]" in extras["ray"] and "ray>=2.9" in extras["ray"]
    from sb3_csrl.benchmark.suites import optional_modules

    assert "matplotlib" not in optional_modules(SUITES["toytext"], ["csrl"])  # no figures
    assert "yaml" in optional_modules(SUITES["deep"], ["csrl", "dqn"])  # DQN's rl-zoo settings
