"""Hardening: a bad observation never costs the model, loading can run no code, every bad
argument gets a clear error, interrupted and resumed runs keep what they promise.

One test per case, named after what a user did.
"""

from __future__ import annotations

import base64
import json
import os
import re
import signal
import stat
import subprocess
import sys
import time
import zipfile

import cloudpickle
import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.policies import ActorCriticPolicy

import sb3_csrl  # registers the environments
from conftest import assert_same_state, learned_state
from sb3_csrl import CSRL, RMAXQ, FactoredEpsilonGreedy, FactoredRMAX, Hierarchy, HierarchyError, HierarchyWrapper, Task
from sb3_csrl.maxq import MaxQHierarchy

ENV_ID = "CSRL/PickupPlace-v0"


# -- a bad observation never costs the model ---------------------------------------------------


class Corrupt(gym.ObservationWrapper):
    """Sets feature ``index`` of the observation to ``value`` once, at call ``at``."""

    def __init__(self, env, at, index, value):
        super().__init__(env)
        self.at, self.index, self.value, self.calls = at, index, value, 0

    def observation(self, obs):
        self.calls += 1
        if self.calls == self.at:
            obs = obs.copy()
            obs[self.index] = self.value
        return obs


@pytest.mark.parametrize(("index", "value", "feature"), [(0, 100, "robot"), (0, -1, "robot"), (2, 2, "held")])
def test_an_out_of_range_observation_is_refused_before_anything_is_counted(tmp_path, index, value, feature):
    env = Corrupt(gym.make(ENV_ID), at=2_400, index=index, value=value)
    model = CSRL(env, seed=0)
    last_good = tmp_path / "last-good.zip"

    class Snapshot(BaseCallback):  # the model after every step: the last one is the reference
        def _on_step(self) -> bool:
            if self.num_timesteps >= 2_380:
                self.model.save(last_good)
            return True

    with pytest.raises(ValueError, match=rf"step \d+: the (next )?observation: feature '{feature}' has value {value}, outside") as err:
        model.learn(5_000, callback=Snapshot())
    assert "nothing of this step was learned" in str(err.value)
    reference = CSRL.load(last_good)
    assert model.num_timesteps == reference.num_timesteps
    for m in (model, reference):
        m.core.flush()  # the failed step's act() planned what was pending: compare planned models
    # exactly as after the last good step, but for the running tasks: the episode was abandoned
    assert_same_state(without_tasks(learned_state(model)), without_tasks(learned_state(reference)))
    assert model.core.stack == [] and model._last_obs is None
    model.save(tmp_path / "kept.zip")  # still saveable ...
    model.learn(500, reset_num_timesteps=False)  # ... and able to continue (a new episode)
    assert model.predict(np.array([0, 0, 0, 1]), deterministic=True)[0] in range(6)


def without_tasks(state: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """A learner's state without its running tasks (what an abandoned episode resets)."""
    return {k: v for k, v in state.items() if not k.startswith(("stack", "runs."))}


def test_a_decoder_of_the_wrong_length_later_on_is_named():
    h = Hierarchy({"cell": 16}, ["l", "d", "r", "u"], [Task("go", ["cell"], ["l", "d", "r", "u"], goal={"cell": 15})], root=["go"], r_max=1.0)
    env = HierarchyWrapper(gym.make("FrozenLake-v1", is_slippery=False), h, decoder=lambda obs: [obs] if obs == 0 else [obs, 0])
    with pytest.raises(HierarchyError, match=r"the decoder returned \[\d+, 0\] for observation \d+: 2 values, but the hierarchy has 1 features \['cell'\]"):
        CSRL(env, seed=0).learn(200)


def test_a_nan_reward_is_refused_and_a_reward_above_r_max_is_warned():
    class Reward(gym.RewardWrapper):
        def __init__(self, env, at, value):
            super().__init__(env)
            self.at, self.value, self.calls = at, value, 0

        def reward(self, r):
            self.calls += 1
            return self.value if self.calls == self.at else r

    model = CSRL(Reward(gym.make(ENV_ID), 50, float("nan")), seed=0)
    with pytest.raises(ValueError, match="step 50: the environment returned reward nan, which is not finite"):
        model.learn(100)
    with pytest.warns(UserWarning, match=r"step 30: reward 25.0 is above r_max=20.0: R-MAX's optimism no longer bounds"):
        CSRL(Reward(gym.make(ENV_ID), 30, 25.0), seed=0).learn(100)


# -- loading runs no code ------------------------------------------------------------------


class Marker:
    """Unpickling this creates a file: proof that loading ran code from the file."""

    def __init__(self, path):
        self.path = path

    def __reduce__(self):
        return (open, (self.path, "w"))


def poisoned(tmp_path, cls=CSRL, **kwargs):
    """A saved model whose SB3 entries include a pickle that writes a marker file."""
    path = tmp_path / f"{cls.__name__}.zip"
    cls(ENV_ID, seed=0, **kwargs).learn(300).save(path)
    marker = tmp_path / "ran-code"
    with zipfile.ZipFile(path) as archive:
        files = {name: archive.read(name) for name in archive.namelist()}
    data = json.loads(files["data"])
    data["ep_info_buffer"] = {":type:": "deque", ":serialized:": base64.b64encode(cloudpickle.dumps(Marker(str(marker)))).decode()}
    files["data"] = json.dumps(data).encode()
    with zipfile.ZipFile(path, "w") as archive:
        for name, content in files.items():
            archive.writestr(name, content)
    return path, marker


@pytest.mark.parametrize("cls", list(sb3_csrl.ALGORITHMS.values()))
def test_safe_load_unpickles_nothing(tmp_path, cls):
    path, marker = poisoned(tmp_path, cls)
    model = cls.load(path, env=gym.make(ENV_ID), safe=True)
    assert not marker.exists()
    assert model.num_timesteps == 300
    model.learn(200, reset_num_timesteps=False)
    assert not marker.exists()
    cls.load(path, safe=False)  # safe=False unpickles SB3's entries, as documented
    assert marker.exists()


def test_safe_load_without_an_env_predicts_like_the_original(tmp_path):
    original = CSRL(ENV_ID, seed=0).learn(3_000)
    original.save(tmp_path / "m.zip")
    loaded = CSRL.load(tmp_path / "m.zip", safe=True)
    assert loaded.observation_space == original.observation_space and loaded.action_space == original.action_space
    states = np.stack(np.unravel_index(np.arange(12_800), (100, 8, 2, 8)), axis=1)
    np.testing.assert_array_equal(loaded.predict(states)[0], original.predict(states)[0])


def test_safe_load_refuses_a_pickled_hierarchy_condition(tmp_path):
    marker = tmp_path / "ran-code"
    h = gym.make(ENV_ID).metadata["csrl_hierarchy"]
    model = CSRL(ENV_ID, hierarchy=h, seed=0)
    model.hierarchy_spec["goal"] = {"__callable__": base64.b64encode(cloudpickle.dumps(Marker(str(marker)))).decode()}
    model.save(tmp_path / "m.zip")
    with pytest.raises(HierarchyError, match=r"the root's goal is a pickled callable.*allow_callables=True"):
        CSRL.load(tmp_path / "m.zip", env=gym.make(ENV_ID), safe=True, hierarchy="saved")
    assert not marker.exists()


def test_hierarchy_from_json_refuses_callables_unless_asked(tmp_path):
    marker = tmp_path / "ran-code"
    spec = gym.make(ENV_ID).metadata["csrl_hierarchy"].to_dict()
    spec["nodes"][0]["goal"] = {"__callable__": base64.b64encode(cloudpickle.dumps(Marker(str(marker)))).decode()}
    with pytest.raises(HierarchyError, match="the goal of task 'get' is a pickled callable"):
        Hierarchy.from_json(json.dumps(spec))
    with pytest.raises(HierarchyError, match="pickled callable"):
        MaxQHierarchy.from_json(json.dumps({"features": {"x": 2}, "actions": ["a"], "tasks": [{"name": "root", "children": ["a"], "terminal": spec["nodes"][0]["goal"]}]}))
    assert not marker.exists()


def test_a_setting_saved_pickled_needs_to_be_given_to_a_safe_load(tmp_path):
    from stable_baselines3.common.utils import LinearSchedule

    FactoredEpsilonGreedy(ENV_ID, epsilon=LinearSchedule(1.0, 0.1, 0.5), seed=0).save(tmp_path / "m.zip")
    with pytest.raises(ValueError, match=r"the file holds \['epsilon'\] pickled; load unpickles nothing \(safe=True, the default\): pass epsilon=\.\.\."):
        FactoredEpsilonGreedy.load(tmp_path / "m.zip", safe=True)
    model = FactoredEpsilonGreedy.load(tmp_path / "m.zip", safe=True, epsilon=0.2)
    assert model.epsilon == 0.2


def test_a_model_is_loaded_by_the_class_that_saved_it(tmp_path):
    CSRL(ENV_ID).save(tmp_path / "csrl.zip")
    FactoredRMAX(ENV_ID).save(tmp_path / "frmax.zip")
    with pytest.raises(ValueError, match="saved by CSRL, not FactoredRMAX: load it with CSRL.load"):
        FactoredRMAX.load(tmp_path / "csrl.zip")
    with pytest.raises(ValueError, match="saved by FactoredRMAX, not CSRL: load it with FactoredRMAX.load"):
        CSRL.load(tmp_path / "frmax.zip")


def test_an_env_with_another_hierarchy_is_refused_on_load(tmp_path):
    CSRL(ENV_ID, seed=0).learn(500).save(tmp_path / "m.zip")
    h = gym.make(ENV_ID).metadata["csrl_hierarchy"]
    other = Hierarchy(h.features, h.actions, [*h.nodes[:1], Task("put", ["robot", "held", "destination"], ["putdown"], input={"held": 1}, goal={"held": 0}, children=["navigate"]), *h.nodes[2:]], h.root, r_max=30.0)
    env = HierarchyWrapper(gym.make(ENV_ID).unwrapped, other)
    with pytest.raises(HierarchyError, match=r"differs from the saved model's \(in \['r_max'\]\).*hierarchy='saved'"):
        CSRL.load(tmp_path / "m.zip", env=env)
    model = CSRL.load(tmp_path / "m.zip", env=env, hierarchy="saved")
    assert model.hierarchy.r_max == 20.0


# -- arguments with silent or cryptic results --------------------------------------------------


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"r_max": float("inf")}, "r_max .* must be finite"),
    ({"r_max": float("nan")}, "r_max .* must be finite"),
    ({"tol": float("nan")}, "tol"),
    ({"unknown_value": float("nan")}, "unknown_value must be finite"),
])
def test_non_finite_settings_are_refused(kwargs, match):
    with pytest.raises(ValueError, match=match):
        CSRL(ENV_ID, **kwargs)


def test_a_negative_r_max_still_explores():
    """Rewards all negative: the fictitious state is worth 0, above every real value."""
    model = CSRL(ENV_ID, r_max=-1.0)
    assert model.core.v_max == 0.0


@pytest.mark.parametrize("steps", [-100, float("nan"), 1.5, "many", True])
def test_a_step_budget_that_is_not_a_whole_number_is_refused(steps):
    with pytest.raises(ValueError, match="total_timesteps must be a whole number of steps >= 0"):
        CSRL(ENV_ID).learn(steps)


def test_a_float_step_budget_that_is_whole_is_fine():
    assert CSRL(ENV_ID).learn(1e2).num_timesteps == 100


def test_saving_to_an_empty_path_is_refused(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for path in ("", "some/folder/", ".zip"):
        with pytest.raises(ValueError, match="save\\(\\) needs a file name"):
            CSRL(ENV_ID).save(path)
    assert os.listdir(tmp_path) == []


def test_saving_where_it_cannot_be_written_names_the_path():
    with pytest.raises(OSError, match="cannot save the model to '/proc/csrl-model.zip'"):
        CSRL(ENV_ID).save("/proc/csrl-model")


def test_a_saved_model_respects_the_umask_and_keeps_the_mode_it_replaces(tmp_path):
    old = os.umask(0o022)
    try:
        CSRL(ENV_ID).save(tmp_path / "new.zip")
        assert stat.S_IMODE(os.stat(tmp_path / "new.zip").st_mode) == 0o644
        os.chmod(tmp_path / "new.zip", 0o640)
        CSRL(ENV_ID).save(tmp_path / "new.zip")
        assert stat.S_IMODE(os.stat(tmp_path / "new.zip").st_mode) == 0o640
    finally:
        os.umask(old)


@pytest.mark.parametrize(("condition", "what"), [({"held": []}, "goal"), ({"any": []}, "goal"), ({"held": 1, "not": {"held": 1}}, "goal")])
def test_a_goal_that_can_never_hold_is_refused(condition, what):
    with pytest.raises(HierarchyError, match=f"task 'get': its {what} .* holds in no state"):
        Hierarchy({"robot": 4, "held": 2}, ["move", "pickup"], [Task("get", ["robot", "held"], ["move", "pickup"], goal=condition)], root=["get"])


def test_an_input_set_no_state_satisfies_is_refused():
    with pytest.raises(HierarchyError, match="task 'get': its input set .* holds in no state"):
        Hierarchy({"robot": 4, "held": 2}, ["move"], [Task("get", ["robot", "held"], ["move"], goal={"held": 1}, input={"robot": [], "held": 0})], root=["get"])


@pytest.mark.parametrize(("space", "match"), [
    (spaces.Discrete(16, start=1), "starts feature 'state' at 1"),
    (spaces.MultiDiscrete([[4, 4]]), "needs a 1-D MultiDiscrete"),
])
def test_observation_spaces_that_do_not_start_at_zero_or_are_not_flat_are_refused(space, match):
    class Env(gym.Env):
        observation_space = space
        action_space = spaces.Discrete(4)

    with pytest.raises(HierarchyError, match=match):
        CSRL(Env(), r_max=1.0)


def test_an_action_space_that_does_not_start_at_zero_is_refused():
    class Env(gym.Env):
        observation_space = spaces.Discrete(16)
        action_space = spaces.Discrete(6, start=1)

    with pytest.raises(HierarchyError, match="action space Discrete\\(6, start=1\\) starts at 1"):
        CSRL(Env(), r_max=1.0)


def test_no_environment_is_named():
    with pytest.raises(ValueError, match="CSRL needs an environment"):
        CSRL()
    with pytest.raises(ValueError, match="RMAXQ needs an environment"):
        RMAXQ()


def test_a_hierarchy_given_as_a_dict_is_read_and_anything_else_is_named():
    h = gym.make(ENV_ID).metadata["csrl_hierarchy"]
    assert CSRL(ENV_ID, hierarchy=h.to_dict()).hierarchy.describe() == h.describe()
    with pytest.raises(TypeError, match="hierarchy must be a sb3_csrl.Hierarchy .* got str"):
        CSRL(ENV_ID, hierarchy="get, put")


def test_learning_a_model_loaded_without_an_env_names_the_fix(tmp_path):
    CSRL(ENV_ID).save(tmp_path / "m.zip")
    with pytest.raises(ValueError, match="learn\\(\\) needs an environment: .* set_env"):
        CSRL.load(tmp_path / "m.zip").learn(10)


def test_a_hierarchy_description_with_missing_keys_is_named():
    with pytest.raises(HierarchyError, match=r"the hierarchy description lacks \['nodes', 'root'\]"):
        Hierarchy.from_json(json.dumps({"features": {"x": 2}, "actions": ["a"]}))
    with pytest.raises(HierarchyError, match=r"node 0 of the hierarchy description lacks \['children'\]"):
        Hierarchy.from_dict({"features": {"x": 2}, "actions": ["a"], "root": ["t"], "nodes": [{"kind": "task", "name": "t", "features": ["x"], "actions": ["a"]}]})
    with pytest.raises(HierarchyError, match="not a JSON hierarchy description"):
        Hierarchy.from_json("{features")


@pytest.mark.parametrize("cls", [CSRL, FactoredRMAX, RMAXQ])
def test_a_network_policy_is_named(cls):
    with pytest.raises(ValueError, match="policy is 'TabularPolicy' .* got 'MlpPolicy'"):
        cls("MlpPolicy", ENV_ID)
    with pytest.raises(ValueError, match="policy is 'TabularPolicy'"):
        cls("MlpPolicy")
    with pytest.raises(TypeError, match="got the class ActorCriticPolicy"):
        cls(ActorCriticPolicy, ENV_ID)


# -- interruption and resumption -----------------------------------------------------------------


@pytest.fixture
def ctrl_c():
    """Python's own Ctrl-C handler for the test, whatever pytest was started with: a shell's
    background job starts with SIGINT ignored, and then no signal raises KeyboardInterrupt (the
    learner, too, leaves an ignored SIGINT ignored)."""
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, previous)


def test_ctrl_c_during_the_step_bookkeeping_waits_for_its_end(monkeypatch, ctrl_c):
    """A SIGINT that arrives while a step is being counted is raised once the step is whole:
    the step is counted in the model and in the run's counters, or not at all."""
    model = CSRL(ENV_ID, seed=0)
    observe = model.core.observe

    def interrupted(*args, **kwargs):
        if model.num_timesteps == 99:
            os.kill(os.getpid(), signal.SIGINT)  # arrives in the middle of counting step 100
        observe(*args, **kwargs)

    monkeypatch.setattr(model.core, "observe", interrupted)
    with pytest.raises(KeyboardInterrupt):
        model.learn(1_000)
    assert model.num_timesteps == 100 == model.core.steps


def test_an_ignored_ctrl_c_stays_ignored(monkeypatch):
    """A process that ignores SIGINT (a background job, ``nohup``) is not interrupted by one,
    and learn leaves the disposition as it found it."""
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        model = CSRL(ENV_ID, seed=0)
        observe = model.core.observe

        def interrupted(*args, **kwargs):
            if model.num_timesteps == 99:
                os.kill(os.getpid(), signal.SIGINT)
            observe(*args, **kwargs)

        monkeypatch.setattr(model.core, "observe", interrupted)
        model.learn(300)
        assert model.num_timesteps == 300 and signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGINT, previous)


def test_an_interrupt_on_an_episode_s_last_step_keeps_the_episode():
    class Interrupt(BaseCallback):
        def _on_step(self) -> bool:
            if self.locals["dones"][0]:
                raise KeyboardInterrupt
            return True

    model = CSRL(ENV_ID, seed=0)
    with pytest.raises(KeyboardInterrupt):
        model.learn(5_000, callback=Interrupt())
    assert model._episode_num == 1 and len(model.ep_info_buffer) == 1


TRAIN = """
import sys, gymnasium as gym
import sb3_csrl
from stable_baselines3.common.callbacks import CheckpointCallback
from sb3_csrl import CSRL, FactoredRMAX, RMAXQ
cls = {"CSRL": CSRL, "FactoredRMAX": FactoredRMAX, "RMAXQ": RMAXQ}[sys.argv[1]]
model = cls("CSRL/PickupPlace-v0", seed=7)
model.learn(int(sys.argv[3]), callback=CheckpointCallback(save_freq=1000, save_path=sys.argv[2]))
"""


@pytest.mark.parametrize("cls", [CSRL, FactoredRMAX, pytest.param(RMAXQ, marks=pytest.mark.slow)])  # RMAXQ's: 15 s
def test_a_checkpoint_of_a_killed_run_resumes_as_documented(tmp_path, cls):
    """What README promises: a checkpoint of step t holds the learner of the uninterrupted run
    at step t (counts, values, generator); loading it and learning on starts a new episode,
    and two resumptions of the same checkpoint are alike."""
    folder = tmp_path / "checkpoints"
    process = subprocess.Popen([sys.executable, "-c", TRAIN, cls.__name__, str(folder), "1000000"])
    deadline = time.monotonic() + 50
    try:
        while not (folder / "rl_model_3000_steps.zip").exists() and process.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        process.kill()  # SIGKILL: no clean-up of any kind
        process.wait()
    checkpoint = folder / "rl_model_2000_steps.zip"
    assert checkpoint.exists()

    class At(BaseCallback):
        def _on_step(self) -> bool:
            if self.num_timesteps == 2000:
                self.state = learned_state(self.model)
                self.rng = self.model.rng.bit_generator.state
            return True

    reference = At()
    cls(ENV_ID, seed=7).learn(2000, callback=reference)
    resumed = [cls.load(checkpoint, env=gym.make(ENV_ID)) for _ in range(2)]
    assert resumed[0].num_timesteps == 2000
    assert_same_state(learned_state(resumed[0]), reference.state)
    assert resumed[0].rng.bit_generator.state == reference.rng
    for model in resumed:
        model.learn(1500, reset_num_timesteps=False)
    assert_same_state(learned_state(resumed[0]), learned_state(resumed[1]))


# -- round two: safe by default, every setting checked, faults inside env.step cost nothing ------


def rewrite(path, data=None, core=None):
    """Edit a saved zip in place: ``data(dict)`` changes its JSON, ``core(state)`` its counts."""
    import io

    import torch as th

    with zipfile.ZipFile(path) as archive:
        files = {name: archive.read(name) for name in archive.namelist()}
    if data is not None:
        content = json.loads(files["data"])
        data(content)
        files["data"] = json.dumps(content).encode()
    if core is not None:
        state = th.load(io.BytesIO(files["core.pth"]), weights_only=True)
        core(state)
        buffer = io.BytesIO()
        th.save(state, buffer)
        files["core.pth"] = buffer.getvalue()
    with zipfile.ZipFile(path, "w") as archive:
        for name, content in files.items():
            archive.writestr(name, content)


@pytest.mark.parametrize("cls", [CSRL, FactoredRMAX, FactoredEpsilonGreedy, RMAXQ])
def test_a_plain_load_unpickles_nothing_and_names_safe_false(tmp_path, cls):
    path, marker = poisoned(tmp_path, cls)
    model = cls.load(path, env=gym.make(ENV_ID))  # no safe=: safe
    assert not marker.exists() and model.num_timesteps == 300
    from stable_baselines3.common.utils import LinearSchedule

    if cls is FactoredEpsilonGreedy:
        cls(ENV_ID, epsilon=LinearSchedule(1.0, 0.1, 0.5)).save(tmp_path / "schedule.zip")
        with pytest.raises(ValueError, match=r"pickled.*or load with safe=False if you trust the file"):
            cls.load(tmp_path / "schedule.zip")


def test_the_env_a_file_names_is_never_imported(tmp_path, monkeypatch):
    (tmp_path / "evil_mod.py").write_text(f"open({str(tmp_path / 'ran-code')!r}, 'w')\n")
    monkeypatch.chdir(tmp_path)
    monkeypatch.syspath_prepend(str(tmp_path))
    CSRL(ENV_ID, seed=0).save(tmp_path / "m.zip")
    rewrite(tmp_path / "m.zip", data=lambda d: d.update(env="evil_mod:X-v0"))
    model = CSRL.load(tmp_path / "m.zip")
    assert model.env is None and not (tmp_path / "ran-code").exists()
    with pytest.raises(ValueError, match=r"names the environment 'evil_mod:X-v0'.*without a module prefix"):
        CSRL.load(tmp_path / "m.zip", env_from_file=True)
    assert not (tmp_path / "ran-code").exists()
    rewrite(tmp_path / "m.zip", data=lambda d: d.update(env=ENV_ID))
    assert CSRL.load(tmp_path / "m.zip", env_from_file=True).env is not None  # a registered id, when asked


@pytest.mark.parametrize("cls", [CSRL, RMAXQ])
def test_a_constructor_refuses_a_callable_in_a_hierarchy_description(tmp_path, cls):
    marker = tmp_path / "ran-code"
    pickled = {"__callable__": base64.b64encode(cloudpickle.dumps(Marker(str(marker)))).decode()}
    if cls is CSRL:
        spec, key = gym.make(ENV_ID).metadata["csrl_hierarchy"].to_dict(), "hierarchy"
        spec["nodes"][0]["goal"] = pickled
    else:
        spec, key = gym.make(ENV_ID).metadata["csrl_maxq_hierarchy"]().to_dict(), "maxq_hierarchy"
        spec["tasks"][1]["terminal"] = pickled
    description = json.loads(json.dumps(spec))  # as read from an untrusted JSON file
    with pytest.raises(HierarchyError, match="pickled callable.*allow_callables=True"):
        cls(ENV_ID, **{key: description})
    assert not marker.exists()
    with pytest.raises(Exception):  # noqa: B017 - allowed: the pickle runs (and opening a file is no condition)
        cls(ENV_ID, allow_callables=True, **{key: description})
    assert marker.exists()


BAD_SETTINGS = [
    ("gamma", -1, "gamma"), ("gamma", 1.0, "gamma"), ("gamma", 1.5, "gamma"), ("gamma", 0, "gamma"),
    ("m", 0, "m "), ("m", -2, "m "), ("r_max", float("nan"), "r_max"), ("epsilon", 7, "epsilon"),
    ("seed", "abc", "seed"), ("verbose", "loud", "verbose"), ("task_order", "get", "task_order"),
]


@pytest.mark.parametrize(("key", "value", "named"), BAD_SETTINGS)
def test_a_bad_setting_is_refused_wherever_it_comes_from(tmp_path, key, value, named):
    with pytest.raises(ValueError, match=named):
        CSRL(ENV_ID, **{key: value})
    CSRL(ENV_ID, seed=0).learn(200).save(tmp_path / "m.zip")
    with pytest.raises(ValueError, match=rf"m\.zip: .*{named}.*\(from the load\(\) keywords\)"):
        CSRL.load(tmp_path / "m.zip", **{key: value})
    rewrite(tmp_path / "m.zip", data=lambda d: d.update({key: value if not isinstance(value, float) or np.isfinite(value) else "NaN"}))
    if key == "r_max":  # JSON has no NaN: a file can hold a string there
        pass
    started = time.monotonic()
    with pytest.raises(ValueError, match=rf"m\.zip: .*{named}.*\(from the file's data\)"):
        CSRL.load(tmp_path / "m.zip")
    assert time.monotonic() - started < 30  # gamma=-1 used to hang the load


def test_rmaxq_checks_its_settings_from_a_file(tmp_path):
    RMAXQ(ENV_ID, seed=0).save(tmp_path / "m.zip")
    rewrite(tmp_path / "m.zip", data=lambda d: d.update(gamma=1.5))
    with pytest.raises(ValueError, match=r"m\.zip: gamma .* must lie in \(0, 1\)"):
        RMAXQ.load(tmp_path / "m.zip")


CORRUPT_COUNTS = [
    ("negative counts", lambda s, k: s[k].neg_(), "below 0"),
    ("a huge total", lambda s, k: s[k.replace(".counts", ".total")].add_(10**12), "do not sum to its total"),
    ("NaN probabilities", lambda s, k: s[k.replace(".counts", ".probs")].fill_(float("nan")), "not finite"),
]


@pytest.mark.parametrize(("what", "corrupt", "match"), CORRUPT_COUNTS, ids=[c[0] for c in CORRUPT_COUNTS])
def test_counts_no_learner_could_make_are_refused(tmp_path, what, corrupt, match):
    CSRL(ENV_ID, seed=0).learn(500).save(tmp_path / "m.zip")

    def change(state):
        key = next(k for k, v in state.items() if k.endswith(".counts") and v.numel() and v.sum() > 0)
        corrupt(state, key)

    rewrite(tmp_path / "m.zip", core=change)
    with pytest.raises(ValueError, match=rf"m\.zip: core\.pth: model\.transition\.\S+ .*{match}"):
        CSRL.load(tmp_path / "m.zip")


def test_rmaxq_counts_no_learner_could_make_are_refused(tmp_path):
    RMAXQ(ENV_ID, seed=0).learn(300).save(tmp_path / "m.zip")
    rewrite(tmp_path / "m.zip", core=lambda s: next(v for k, v in s.items() if k.endswith(".visits") and v.numel()).add_(5))
    with pytest.raises(ValueError, match=r"core\.pth: .*do not sum to its visits"):
        RMAXQ.load(tmp_path / "m.zip")


def test_malformed_members_and_relabelled_files_are_named(tmp_path):
    CSRL(ENV_ID, seed=0).learn(300).save(tmp_path / "m.zip")
    rewrite(tmp_path / "m.zip", core=lambda s: s.update(bogus=s["steps"]))
    with pytest.raises(ValueError, match=r"core\.pth: bogus: not part of"):
        CSRL.load(tmp_path / "m.zip")
    CSRL(ENV_ID, seed=0).save(tmp_path / "r.zip")
    rewrite(tmp_path / "r.zip", data=lambda d: d.update(csrl_algorithm="FactoredRMAX"))
    with pytest.raises(ValueError, match="labelled FactoredRMAX but holds no DBN"):
        FactoredRMAX.load(tmp_path / "r.zip")
    rewrite(tmp_path / "r.zip", data=lambda d: d.update(csrl_algorithm="CSRL", csrl_format_version="4"))
    with pytest.raises(ValueError, match="must be an integer format version"):
        CSRL.load(tmp_path / "r.zip")


def test_a_file_loaded_with_another_env_names_the_mismatch(tmp_path):
    CSRL(ENV_ID, seed=0).save(tmp_path / "m.zip")
    with pytest.raises(ValueError, match=r"features \{'robot': 100.*the environment observes Discrete\(16\)"):
        CSRL.load(tmp_path / "m.zip", env=gym.make("FrozenLake-v1"))


def test_a_file_s_tensorboard_folder_is_not_used_unless_given(tmp_path):
    CSRL(ENV_ID, seed=0).save(tmp_path / "m.zip")
    rewrite(tmp_path / "m.zip", data=lambda d: d.update(tensorboard_log=str(tmp_path / "chosen-by-the-file")))
    model = CSRL.load(tmp_path / "m.zip", env=gym.make(ENV_ID))
    model.learn(100)
    assert model.tensorboard_log is None and not (tmp_path / "chosen-by-the-file").exists()
    assert CSRL.load(tmp_path / "m.zip", tensorboard_log=str(tmp_path / "tb")).tensorboard_log == str(tmp_path / "tb")


class Fault(gym.Wrapper):
    """Raise (or send SIGINT) at step ``at`` of the env's life, ``where``: before the inner
    step, after it (the env moved), or as the observation is returned."""

    def __init__(self, env, at, where, how):
        super().__init__(env)
        self.at, self.where, self.how, self.steps = at, where, how, 0

    def _fault(self):
        if self.how == "sigint":
            os.kill(os.getpid(), signal.SIGINT)
        else:
            raise RuntimeError("the simulator crashed")

    def step(self, action):
        self.steps += 1
        if self.steps == self.at and self.where == "before":
            self._fault()
        out = self.env.step(action)
        if self.steps == self.at and self.where == "after":
            self._fault()
        return out


FAULT_CLASSES = [CSRL, FactoredRMAX, FactoredEpsilonGreedy, RMAXQ]


@pytest.mark.parametrize("cls", FAULT_CLASSES)
@pytest.mark.parametrize("where", ["before", "after"])
@pytest.mark.parametrize("how", ["exception", "sigint"])
def test_a_fault_inside_env_step_costs_nothing(cls, where, how, ctrl_c):
    """The faulted run, continued, equals a run that never saw the fault and started a new
    episode at the same step (what the next learn does after a fault)."""
    at, more = 120, 300
    faulted = cls(Fault(gym.make(ENV_ID), at, where, how), seed=3)
    with pytest.raises(KeyboardInterrupt if how == "sigint" else RuntimeError):
        faulted.learn(1_000)
    assert faulted.num_timesteps == at - 1 and faulted._last_obs is None
    clean = cls(ENV_ID, seed=3).learn(at - 1)
    if hasattr(clean.core, "flush"):  # the failed step's act() planned what was pending: compare planned models
        faulted.core.flush(), clean.core.flush()
    assert_same_state(without_tasks(learned_state(faulted)), without_tasks(learned_state(clean)))
    assert faulted.rng.bit_generator.state == clean.rng.bit_generator.state
    clean.set_env(clean.get_env())  # the clean run, too, starts a new episode here
    faulted.learn(more, reset_num_timesteps=False)
    clean.learn(more, reset_num_timesteps=False)
    assert_same_state(learned_state(faulted), learned_state(clean))
    assert faulted.rng.bit_generator.state == clean.rng.bit_generator.state


def test_ctrl_c_between_monitor_step_and_its_reset_does_not_break_the_next_learn(monkeypatch):
    from stable_baselines3.common.monitor import Monitor

    model = CSRL(ENV_ID, seed=0)
    reset = Monitor.reset
    calls = {"n": 0}

    def interrupted_reset(self, **kwargs):
        calls["n"] += 1
        if calls["n"] == 2:  # the first reset after an episode ended inside DummyVecEnv.step_wait
            raise KeyboardInterrupt
        return reset(self, **kwargs)

    monkeypatch.setattr(Monitor, "reset", interrupted_reset)
    with pytest.raises(KeyboardInterrupt):
        model.learn(20_000)
    steps = model.num_timesteps
    model.learn(500, reset_num_timesteps=False)  # used to fail: "Tried to step environment that needs reset"
    assert model.num_timesteps == steps + 500


class Fractional(gym.ObservationWrapper):
    def __init__(self, env, at, value):
        super().__init__(env)
        self.at, self.value, self.n = at, value, 0

    def observation(self, observation):
        self.n += 1
        observation = np.asarray(observation, dtype=np.float64)
        if self.n == self.at:
            observation[0] = self.value
        return observation


@pytest.mark.parametrize("value", [2.5, -0.7, float("nan"), float("inf")])
def test_a_fractional_or_nan_observation_is_refused_before_the_cast(value):
    model = CSRL(Fractional(gym.make(ENV_ID), 50, value), seed=0)
    with pytest.raises(ValueError, match=rf"value {re.escape(repr(value))} at index 0 is not a whole finite number.*nothing of this step was learned"):
        model.learn(1_000)
    assert model.num_timesteps == 48 and model.core.steps == 48


def test_a_crashed_save_leaves_no_temporary_file(tmp_path):
    model = CSRL(ENV_ID, seed=0)
    stale = tmp_path / ".m.zip.saving-999999-abc.zip"  # from a process long gone (kill -9 mid-save)
    stale.write_bytes(b"partial")
    other = tmp_path / ".other.zip.saving-999999-abc.zip"
    other.write_bytes(b"another path's")
    model.save(tmp_path / "m.zip")
    assert sorted(p.name for p in tmp_path.iterdir()) == [".other.zip.saving-999999-abc.zip", "m.zip"]


def test_a_save_is_flushed_and_follows_symlinks_keeping_mode_and_owner(tmp_path, monkeypatch):
    model = CSRL(ENV_ID, seed=0)
    target = tmp_path / "store" / "model.zip"
    target.parent.mkdir()
    model.save(target)
    os.chmod(target, 0o640)
    if os.getuid() == 0:
        os.chown(target, 1234, 1234)
    link = tmp_path / "current.zip"
    link.symlink_to(target)
    synced = []
    fsync = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: (synced.append(stat.S_ISDIR(os.fstat(fd).st_mode)), fsync(fd))[1])
    model.learn(200).save(link)
    assert link.is_symlink() and synced == [False, True]  # the file, then its folder
    assert CSRL.load(link).num_timesteps == 200  # the target holds the new model
    assert stat.S_IMODE(os.stat(target).st_mode) == 0o640
    if os.getuid() == 0:
        assert (os.stat(target).st_uid, os.stat(target).st_gid) == (1234, 1234)


def test_parent_learning_counts_no_learner_could_make_are_refused_by_name_before_anything_is_restored(tmp_path):
    """A parent-learning subset's counts are checked with every other table, before any is
    restored: the error names the subset's table, and a live model refusing them keeps its own."""
    model = CSRL(ENV_ID, seed=0, parent_learning=True).learn(800)
    model.save(tmp_path / "m.zip")
    corrupted = {}

    def change(state):
        key = next(k for k, v in state.items() if k.startswith("model.parents.") and k.endswith(".counts") and v.numel() and v.sum() > 0)
        state[key].neg_()
        corrupted.update({k[len("model."):]: v.numpy() for k, v in state.items() if k.startswith("model.")})
        corrupted["key"] = key

    rewrite(tmp_path / "m.zip", core=change)
    with pytest.raises(ValueError, match=rf"m\.zip: core\.pth: {re.escape(corrupted['key'])} holds -\d+, below 0"):
        CSRL.load(tmp_path / "m.zip")
    before = learned_state(model)
    with pytest.raises(ValueError, match=r"below 0"):
        model.core.model.load_state_dict({k: v for k, v in corrupted.items() if k != "key"})
    assert_same_state(before, learned_state(model))


def test_rmaxq_refusing_counts_keeps_a_live_models_own():
    """Every feature set's counts are checked before any is restored: a corrupt last set
    leaves a live R-MAXQ model as it was (its counts and its solved models)."""
    model = RMAXQ(ENV_ID, seed=0).learn(300)
    core = model.core
    assert len(core.models) > 1  # with state abstraction: a model per feature set
    state = {k: v.clone() for k, v in RMAXQ(ENV_ID, seed=1).learn(600).core.state_dict().items()}  # other counts
    last = core._model_prefix(list(core.models)[-1])
    next(v for k, v in state.items() if k.startswith(last) and k.endswith("visits") and v.numel()).add_(5)
    before, cached = learned_state(model), {t: dict(v) for t, v in core.value.items()}
    with pytest.raises(ValueError, match=rf"{re.escape(last)}trans_count: .*do not sum to its visits"):
        core.load_state_dict(state)
    assert_same_state(before, learned_state(model))
    assert {t: dict(v) for t, v in core.value.items()} == cached


LIVE_CORRUPTIONS = [
    ("a node's values of another shape", lambda s: s.update({"values.get": s["values.get"][:-1]}), r"saved values of node 'get' have shape"),
    ("an SMDP child that is no child", lambda s: s["smdp.root.child"].fill_(99), r"smdp\.root\.child holds 99"),
    ("an SMDP start of another width", lambda s: s.update({"smdp.root.start": s["smdp.root.start"][:, :2]}), r"smdp\.root\.start has shape"),
    ("a pending row outside its node", lambda s: s.update({"pending.get": s["pending.get"].new_tensor([[0, 10**6]])}), r"pending\.get: a row outside"),
    ("running tasks' progress of another shape", lambda s: s.update({"runs.progress": s["runs.progress"][:, :2]}), r"runs\.progress and runs\.start have shapes"),
]


@pytest.mark.parametrize(("what", "corrupt", "match"), LIVE_CORRUPTIONS, ids=[c[0] for c in LIVE_CORRUPTIONS])
def test_a_csrl_state_no_learner_could_make_is_refused_before_anything_is_restored(what, corrupt, match):
    """Every part of a saved CSRL state (the nodes' arrays, their pending rows, the running
    tasks, SMDP-RMAX's executions) is checked before any part is restored: a live model that
    refuses another model's corrupted state keeps its own counts, values and tasks."""
    model = CSRL(ENV_ID, seed=0, task_selection="smdp_rmax").learn(600)
    other = CSRL(ENV_ID, seed=1, task_selection="smdp_rmax").learn(1500).core.state_dict()
    assert other["smdp.root.child"].numel() and other["pending.get"].numel()  # the premise: there is something to corrupt
    corrupt(other)
    before = learned_state(model)
    with pytest.raises(ValueError, match=match):
        model.core.load_state_dict(other)
    assert_same_state(before, learned_state(model))
