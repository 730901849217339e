"""Hardening, round two: every documented ``csrl-train`` path works, the bundled env classes
carry their hierarchy however they are made, a missing ``r_max`` says why, and a deep
hierarchy builds without ``RecursionError``."""

from __future__ import annotations

import re
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces

pytest.importorskip("matplotlib")  # csrl-train draws the learning curve

import csrl_envs
import csrl_envs.exact
import sb3_csrl
from csrl_envs import HouseholdEnv, PickupPlaceEnv, PickupPlaceNEnv
from csrl_envs.household import MAXQ_CANNOT_EXPRESS
from sb3_csrl import CSRL, RMAXQ, FactoredRMAX, Hierarchy, HierarchyError, HierarchyWrapper, Task
from sb3_csrl.cli import train_main
from sb3_csrl.wrappers import find_dbn, find_hierarchy, find_maxq_hierarchy

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def short_exact_evaluation(monkeypatch):
    """The exact evaluation over every start state 20 steps deep instead of 1,000: after a
    few hundred steps the policy rarely ends an episode, and 5,600 starts x 1,000 steps take
    many seconds. The command's path is otherwise the one a user runs."""
    evaluate = csrl_envs.exact.ExactModel.evaluate
    monkeypatch.setattr(csrl_envs.exact.ExactModel, "evaluate", lambda self, policy, horizon=1000: evaluate(self, policy, horizon=20))


def train(tmp_path, *args: str, timesteps: int = 100) -> None:
    """``csrl-train`` with a short run: no TensorBoard, one evaluation episode, outputs in tmp_path."""
    train_main([*args, "--timesteps", str(timesteps), "--eval-episodes", "1", "--tensorboard-log", "", "--out", str(tmp_path)])


def usage_error(capsys, *args: str) -> str:
    """The one error line of a ``csrl-train`` that must stop as a usage error (exit code 2, no traceback)."""
    with pytest.raises(SystemExit) as stop:
        train_main([*args, "--timesteps", "100", "--tensorboard-log", "", "--out", "unused"])
    assert stop.value.code == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert err.splitlines()[-1].startswith("csrl-train: error: ")
    return err.splitlines()[-1]


# -- 1. every algorithm of sb3_csrl.ALGORITHMS runs to the end ---------------------------------


@pytest.mark.parametrize("algo", list(sb3_csrl.ALGORITHMS))
def test_csrl_train_runs_every_algorithm_to_the_end(tmp_path, capsys, short_exact_evaluation, algo):
    """R-MAXQ's core has other figures than CSRL's (no known_fraction): the command printed
    CSRL's and crashed before evaluating and saving."""
    train(tmp_path, "--algo", algo)
    out = capsys.readouterr().out
    assert "exact mean return over all 5600 start states" in out and "evaluate_policy over 1 episodes" in out
    suffix = "" if algo == "csrl" else f"_{algo}"
    assert (tmp_path / f"CSRL_PickupPlace-v0{suffix}_learning_curve.png").exists()
    model = sb3_csrl.ALGORITHMS[algo].load(tmp_path / f"{algo}_CSRL_PickupPlace-v0.zip")
    assert model.num_timesteps == 100


# -- 2. every id of the README's env table trains; what an env lacks is a usage error ----------


def readme_env_rows() -> list[tuple[str, str | None]]:
    """(id, wrapper or None) of each row of the README's environment table."""
    section = ROOT.joinpath("README.md").read_text().split("## Environments", 1)[1].split("\n## ", 1)[0]
    rows = re.findall(r"^\| \[`([^`]+)`\]\([^)]*\)(?: with `([^`]+)`)?", section, flags=re.MULTILINE)
    assert len(rows) >= 5, "the README's environment table moved: update this parser"
    return [(env_id, wrapper or None) for env_id, wrapper in rows]


def _marked(rows):
    """The rows, those of envs whose model takes long to build (the registry's ``slow_predict``) marked slow."""
    from csrl_envs.registry import BUNDLED_ENVS

    slow = {e.id for e in BUNDLED_ENVS if e.slow_predict}
    return [pytest.param(*row, marks=pytest.mark.slow) if row[0] in slow else row for row in rows]


@pytest.mark.parametrize(("env_id", "wrapper"), _marked(readme_env_rows()))
def test_every_id_of_the_readme_env_table_trains(tmp_path, capsys, short_exact_evaluation, env_id, wrapper):
    """The README's ``Taxi-v4`` row names its wrapper in rl-zoo's dotted spelling; ``--wrapper`` takes it."""
    train(tmp_path, "--env", env_id, *(["--wrapper", wrapper] if wrapper else []), timesteps=50)
    assert (tmp_path / f"csrl_{env_id.replace('/', '_')}.zip").exists()
    assert "Saved model:" in capsys.readouterr().out


@pytest.mark.parametrize(("env_id", "hint"), [("Taxi-v4", "--wrapper csrl_envs.taxi:TaxiHierarchy"), ("FrozenLake8x8-v1", "")])
def test_an_env_without_hierarchy_or_r_max_is_a_usage_error_naming_the_options(capsys, env_id, hint):
    """It was a traceback from inside CSRL's constructor naming ``r_max=`` only."""
    line = usage_error(capsys, "--env", env_id)
    for part in ("no hierarchy found", "--r-max", "--wrapper", "--hierarchy", hint):
        assert part in line


@pytest.mark.parametrize(("args", "parts"), [
    (["--env", "Taxi-v4", "--algo", "rmaxq"], ["no MAXQ hierarchy", "--hierarchy", "--wrapper csrl_envs.taxi:TaxiFeatures"]),
    (["--env", "FrozenLake8x8-v1", "--algo", "factored_rmax", "--r-max", "1"], ["no DBN", "--wrapper", "--hierarchy"]),
    (["--env", "CSRL/Household-v0", "--algo", "rmaxq"], [MAXQ_CANNOT_EXPRESS]),
    (["--wrapper", "no_such_module:wrap"], ["--wrapper", "cannot import module 'no_such_module'"]),
    (["--hierarchy", "csrl_envs.taxi:TAXI_ACTIONS"], ["--hierarchy", "gave a list", "sb3_csrl.Hierarchy"]),
    (["--env", "CSRL/PickupPlace-v0", "--algo", "rmaxq", "--hierarchy", "csrl_envs.pickup_place:pickup_place_hierarchy"], ["needs a sb3_csrl.MaxQHierarchy"]),
])
def test_what_the_env_or_the_options_lack_is_one_line_naming_it(capsys, args, parts):
    line = usage_error(capsys, *args)
    for part in parts:
        assert part in line


OPTION_OBJECTS = '''
import gymnasium as gym
from sb3_csrl import Hierarchy, HierarchyWrapper

def frozen_lake_hierarchy():
    """The flat default of FrozenLake8x8-v1, with its r_max."""
    env = gym.make("FrozenLake8x8-v1")
    return Hierarchy.flat(env.observation_space, env.action_space, r_max=1.0)

def frozen_lake_wrapper(env):
    return HierarchyWrapper(env, frozen_lake_hierarchy())
'''


@pytest.mark.parametrize("option", [["--r-max", "1"], ["--hierarchy", "csrl_cli_objects:frozen_lake_hierarchy"],
                                    ["--wrapper", "csrl_cli_objects:frozen_lake_wrapper"]])
def test_r_max_hierarchy_and_wrapper_options_reach_the_algorithm(tmp_path, monkeypatch, capsys, option):
    """Each option alone supplies what FrozenLake lacks (without it: the usage error above)."""
    (tmp_path / "csrl_cli_objects.py").write_text(OPTION_OBJECTS)
    monkeypatch.syspath_prepend(str(tmp_path))
    train(tmp_path, "--env", "FrozenLake8x8-v1", *option, timesteps=50)
    assert CSRL.load(tmp_path / "csrl_FrozenLake8x8-v1.zip").r_max == 1.0


# -- 3. the bundled env classes carry their hierarchy however they are made --------------------


BUNDLED = [  # (class, its kwargs, registered id, gym.make's kwargs)
    (PickupPlaceEnv, {}, "CSRL/PickupPlace-v0", {}),
    (PickupPlaceEnv, {"sparse": True}, "CSRL/PickupPlace-v0", {"sparse": True}),
    (PickupPlaceNEnv, {"n_objects": 2}, "CSRL/PickupPlace2-v0", {}),
    (PickupPlaceNEnv, {"n_objects": 4}, "CSRL/PickupPlaceN-v0", {"n_objects": 4}),
    (HouseholdEnv, {"slip": 0.2}, "CSRL/Household-v0", {"slip": 0.2}),
]


@pytest.mark.parametrize(("cls", "kwargs", "env_id", "make_kwargs"), BUNDLED)
def test_a_bundled_env_made_directly_carries_what_its_registered_id_does(cls, kwargs, env_id, make_kwargs):
    """``PickupPlaceEnv()`` or ``gym.make(id).unwrapped`` lost the hierarchy: CSRL fell back to
    the flat default and asked for ``r_max``. The per-instance hierarchy follows ``n_objects``."""
    registered = gym.make(env_id, **make_kwargs)
    expected = find_hierarchy(registered).to_dict()
    for env in (cls(**kwargs), registered.unwrapped):
        assert find_hierarchy(env).to_dict() == expected
        assert find_dbn(env) == find_dbn(registered)
        assert CSRL(env).hierarchy.to_dict() == expected
        assert isinstance(FactoredRMAX(env, task_selection="random").hierarchy.dbn, dict)  # planned per task: fast
    if cls is HouseholdEnv:
        with pytest.raises(HierarchyError, match=re.escape(MAXQ_CANNOT_EXPRESS)):
            RMAXQ(cls(**kwargs))
    else:
        assert RMAXQ(cls(**kwargs)).maxq_hierarchy.to_dict() == find_maxq_hierarchy(registered).to_dict()


def test_the_registered_wrapper_and_the_class_share_one_hierarchy_source():
    """The entry point wraps the hierarchy the env carries, not a second copy it builds."""
    env = gym.make("CSRL/PickupPlaceN-v0", n_objects=3)
    assert env.get_wrapper_attr("hierarchy") is env.unwrapped.metadata["csrl_hierarchy"]
    assert len(PickupPlaceNEnv(3).metadata["csrl_hierarchy"].features) == 10
    assert "csrl_hierarchy" not in PickupPlaceEnv.metadata  # per instance, not shared by the class


def test_a_wrapper_that_replaces_the_metadata_keeps_the_inner_hierarchy_in_reach():
    class OwnMetadata(gym.Wrapper):
        def __init__(self, env):
            super().__init__(env)
            self.metadata = {"render_modes": []}

    assert find_hierarchy(OwnMetadata(PickupPlaceEnv())) is not None
    resized = gym.wrappers.TransformObservation(OwnMetadata(PickupPlaceEnv()), lambda obs: obs[:2], spaces.MultiDiscrete([100, 8]))
    assert find_hierarchy(resized) is None  # another observation: the inner hierarchy does not describe it


# -- 4. a missing r_max says that no hierarchy was found ---------------------------------------


def test_a_missing_r_max_says_no_hierarchy_was_found():
    with pytest.raises(ValueError, match=r"no hierarchy found .*flat default.*r_max=") as error:
        CSRL(gym.make("FrozenLake8x8-v1"))
    assert "\n" not in str(error.value)
    h = find_hierarchy(gym.make("CSRL/PickupPlace-v0"))
    no_r_max = Hierarchy(h.features, h.actions, h.nodes, h.root)
    with pytest.raises(ValueError, match=r"r_max .* is unknown: give CSRL\(\.\.\., r_max=\.\.\.\) or Hierarchy") as error:
        CSRL(HierarchyWrapper(PickupPlaceEnv(), no_r_max))
    assert "no hierarchy found" not in str(error.value)  # it has one, without r_max


# -- 5. deep hierarchies: no RecursionError ----------------------------------------------------


def chain(depth: int, cycle: bool = False) -> Hierarchy:
    """Tasks t0 -> t1 -> ... -> t{depth-1}, the last one acting (``cycle``: and back to t0)."""
    last = depth - 1
    nodes = [
        Task(f"t{i}", ["x"], ["act"] if i == last else [], goal={"x": 1},
             children=[f"t{i + 1}"] if i < last else (["t0"] if cycle else []))
        for i in range(depth)
    ]
    return Hierarchy(features={"x": 2}, actions=["wait", "act"], nodes=nodes, root=["t0"], r_max=1.0)


class OneSwitch(gym.Env):
    """``act`` sets x to 1 (reward 1, the end); ``wait`` does nothing."""

    observation_space = spaces.MultiDiscrete([2])
    action_space = spaces.Discrete(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.steps = 0
        return np.array([0]), {}

    def step(self, action):
        self.steps += 1
        done = int(action) == 1
        return np.array([int(done)]), float(done), done, self.steps >= 20, {}


def test_a_1000_deep_chain_of_tasks_builds_without_recursion_error():
    """Validation, effective actions and can_start walked the chain recursively (Python's
    default limit is 1,000 frames); they now keep their own stack."""
    h = chain(1000)
    assert h.effective_actions("t0") == (1,)
    assert h.can_start([h.node("t0")], np.array([[0], [1]])).tolist() == [[True], [False]]
    assert h.executable_tasks()[-1] == "t999"
    CSRL(HierarchyWrapper(OneSwitch(), h), seed=0)
    with pytest.raises(HierarchyError, match=r"the hierarchy has a cycle: t0 -> t1 -> .* -> t999 -> t0$"):
        chain(1000, cycle=True)


def test_a_100_deep_chain_of_tasks_learns_and_acts():
    """Planning and simulation descend the chain too: at depth 100 they learn the one switch."""
    model = CSRL(HierarchyWrapper(OneSwitch(), chain(100)), seed=0).learn(100)
    assert int(model.predict(np.array([0]), deterministic=True)[0]) == 1
