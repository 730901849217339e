"""What every tabular, model-based algorithm of this package shares as an SB3 ``BaseAlgorithm``.

:class:`TabularModelBased` owns the SB3 plumbing of CSRL, its baselines and R-MAXQ: the
environment checks, the learning loop over a VecEnv of any ``n_envs`` (act, step, observe, with
SB3's callbacks, progress bar and logger), ``predict`` through :class:`TabularPolicy`, the
atomic ``save`` and a ``load`` that refuses foreign or truncated zips. A subclass builds its
learner in ``_setup_model`` as ``self.core``: an object with ``act_all(states)`` (one action per
env, all from the same model), ``observe(state, action, reward, next_state, terminated,
episode_end, env)``,
``greedy_actions(states)`` (the exploring policy), ``deployed_actions(states)`` (the
deployment policy), ``stats()``, ``rng`` and ``state_dict`` / ``load_state_dict``.
"""

from __future__ import annotations

import io
import json
import math
import operator
import os
import signal
import stat
import sys
import tempfile
import threading
import time
import warnings
import zipfile
from typing import Any, ClassVar, TypeVar

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.env_util import is_wrapped
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback
from stable_baselines3.common.utils import safe_mean
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv
from stable_baselines3.common.vec_env.base_vec_env import VecEnvObs, VecEnvStepReturn
from stable_baselines3.common.vec_env.patch_gym import _patch_env

from sb3_csrl.policies import TabularPolicy, feature_rows

SelfTabular = TypeVar("SelfTabular", bound="TabularModelBased")


def check_positive_int(name: str, value: Any, minimum: int = 1) -> int:
    """``value`` as an int, or a ValueError naming the parameter."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def check_choice(name: str, value: Any, choices: tuple[str, ...]) -> str:
    """``value`` if it is one of ``choices``, or a ValueError naming the parameter and them."""
    if not isinstance(value, str) or value not in choices:
        raise ValueError(f"{name} must be one of {list(choices)}, got {value!r}")
    return value


def check_positive_float(name: str, value: Any) -> float:
    """``value`` as a finite float > 0, or a ValueError naming the parameter."""
    number = check_finite(name, value)
    if number <= 0.0:
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    return number


def check_gamma(gamma: Any) -> float:
    """The discount factor as a float in (0, 1): 1 or more has no finite values (value
    iteration would not end), 0 or less is no discounting an MDP means."""
    number = check_finite("gamma (the discount factor)", gamma)
    if not 0.0 < number < 1.0:
        raise ValueError(f"gamma (the discount factor) must lie in (0, 1), got {gamma!r}")
    return number


def check_seed(seed: Any) -> int | None:
    """A seed as SB3 takes it: ``None`` or an integer >= 0."""
    if seed is None:
        return None
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be None or an integer >= 0, got {seed!r}")
    return int(seed)


def check_verbose(verbose: Any) -> int:
    """SB3's verbosity: 0 (silent), 1 (training figures) or 2 (debug)."""
    if isinstance(verbose, bool) or not isinstance(verbose, (int, np.integer)) or verbose not in (0, 1, 2):
        raise ValueError(f"verbose must be 0 (silent), 1 (training figures) or 2 (debug), got {verbose!r}")
    return int(verbose)


def check_folder(name: str, value: Any) -> str | None:
    """``None`` or a folder path (str or os.PathLike), as a str."""
    if value is None:
        return None
    if not isinstance(value, (str, os.PathLike)) or os.fspath(value) == "":
        raise ValueError(f"{name} must be None or a folder path, got {value!r}")
    return os.fspath(value)


def check_timesteps(total_timesteps: Any) -> int:
    """``learn``'s step budget as an int >= 0 (``1e5`` is fine, ``1.5``, ``-100`` or NaN are not)."""
    try:
        steps = float(total_timesteps)
    except (TypeError, ValueError):
        raise ValueError(f"total_timesteps must be a whole number of steps >= 0, got {total_timesteps!r}") from None
    if isinstance(total_timesteps, bool) or not np.isfinite(steps) or steps < 0 or steps != int(steps):
        raise ValueError(f"total_timesteps must be a whole number of steps >= 0, got {total_timesteps!r}")
    return int(steps)


class DeferredInterrupt:
    """Hold a Ctrl-C (SIGINT) while a block runs, and raise it when the block ends.

    ``with DeferredInterrupt() as whole:`` installs the handler for the outer block (only in
    the main thread, and only over Python's default handler); ``with whole:`` marks each
    critical section. Outside them, Ctrl-C interrupts at once, as usual.
    """

    def __init__(self) -> None:
        self._previous: Any = None
        self._critical = False
        self._pending = False
        self._installed = False

    def _handler(self, signum: int, frame: Any) -> None:
        if self._critical:
            self._pending = True
        else:
            raise KeyboardInterrupt

    def __enter__(self) -> DeferredInterrupt:
        if self._installed:  # a critical section
            self._critical = True
            return self
        if threading.current_thread() is threading.main_thread() and signal.getsignal(signal.SIGINT) is signal.default_int_handler:
            self._previous = signal.signal(signal.SIGINT, self._handler)
            self._installed = True
        return _NoSection() if not self._installed else self

    def __exit__(self, *exc: Any) -> None:
        if self._critical:
            self._critical = False
            if self._pending:
                self._pending = False
                raise KeyboardInterrupt
            return
        if self._installed:
            signal.signal(signal.SIGINT, self._previous)
            self._installed = False


class _NoSection:
    """What :class:`DeferredInterrupt` gives where it cannot install its handler: plain blocks."""

    def __enter__(self) -> _NoSection:
        return self

    def __exit__(self, *exc: Any) -> None:
        return None


def resolve_r_max(r_max: float | None, spec: Any, algorithm: str, spec_class: str, flat_default: bool = False) -> float | None:
    """The largest one-step reward: given, else the hierarchy's (``spec.r_max``); a clear
    error when neither says (``None`` only while no hierarchy is known yet: ``load``).

    :param flat_default: ``spec`` is the flat default of an env that carries no hierarchy,
        which the error then says
    """
    r_max = r_max if r_max is not None else (spec.r_max if spec is not None else None)
    if spec is not None and r_max is None:
        if flat_default:
            raise ValueError(
                f"r_max (the largest one-step reward, for R-MAX optimism) is unknown: no hierarchy found on the "
                f"environment (env.metadata['csrl_hierarchy']), so {algorithm} runs the flat default (one task over "
                f"every feature), which cannot know it: give {algorithm}(..., r_max=...), or a hierarchy with its r_max "
                f"(HierarchyWrapper(env, Hierarchy(..., r_max=...)), or {algorithm}(..., hierarchy=...))"
            )
        raise ValueError(f"r_max (the largest one-step reward, for R-MAX optimism) is unknown: give {algorithm}(..., r_max=...) or {spec_class}(..., r_max=...)")
    if r_max is not None:
        r_max = check_finite("r_max (the largest one-step reward)", r_max)
    return r_max


def check_finite(name: str, value: Any) -> float:
    """``value`` as a finite float, or a ValueError naming the parameter."""
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if not np.isfinite(number):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return number


SB3_POLICY_NAMES = ("MlpPolicy", "CnnPolicy", "MultiInputPolicy")


def split_policy_env(cls: type, policy: Any, env: Any) -> tuple[Any, Any]:
    """(policy, env) of ``Algorithm(env)`` or ``Algorithm(policy, env)``; a clear error for a
    network policy (these algorithms are tabular: their one policy is ``TabularPolicy``)."""
    aliases = getattr(cls, "policy_aliases", {})
    name = getattr(cls, "display_name", cls.__name__)
    if isinstance(policy, str) and (policy in SB3_POLICY_NAMES or (env is not None and policy not in aliases)):
        raise ValueError(f"{name}'s policy is 'TabularPolicy' (a tabular model, no network), got {policy!r}: use {cls.__name__}(env)")
    if isinstance(policy, type) and not issubclass(policy, TabularPolicy):
        raise TypeError(f"{name}'s policy is 'TabularPolicy' (a tabular model, no network), got the class {policy.__name__}")
    if env is None and not (isinstance(policy, type) or (isinstance(policy, str) and policy in aliases)):
        policy, env = "TabularPolicy", policy  # Algorithm(env)
    return policy, env


class ObservationError(ValueError):
    """An observation that is not a vector of whole, finite numbers (refused before any cast)."""


class _CheckObservations(gym.Wrapper):
    """Refuse a fractional, NaN or infinite observation before ``DummyVecEnv`` casts it into its
    integer buffer (which would learn ``2.5`` as 2 and NaN as a huge negative number)."""

    def _checked(self, observation: Any) -> Any:
        if type(observation) is int or (isinstance(observation, np.ndarray) and observation.dtype.kind in "iub"):
            return observation  # the common case: already whole numbers
        values = np.asarray(observation)
        if values.dtype.kind == "f":
            bad = ~np.isfinite(values) | (values != np.round(values))
            if bad.any():
                i = int(np.flatnonzero(bad.ravel())[0])
                raise ObservationError(
                    f"the environment returned observation {values.tolist()}: value {float(values.ravel()[i])!r} at index {i} "
                    f"is not a whole finite number, so it is no value of {self.observation_space}"
                )
        elif values.dtype.kind not in "iub":
            raise ObservationError(f"the environment returned observation {observation!r}, not numbers of {self.observation_space}")
        return observation

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        observation, info = self.env.reset(**kwargs)
        return self._checked(observation), info

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        observation, reward, terminated, truncated, info = self.env.step(action)
        return self._checked(observation), reward, terminated, truncated, info


class LeanDummyVecEnv(DummyVecEnv):
    """SB3's ``DummyVecEnv`` that copies its step's results one level deep instead of
    ``deepcopy``: the observations, each info dict and the arrays in it (the terminal
    observation). What ``step`` returns is as independent of the envs' later steps as SB3's,
    unless an env keeps and mutates a nested object of an info it returned; ``deepcopy`` of
    every info was a third of the step's cost in the learning loop. The wrapping of a plain
    env (``CSRL(env)``) uses it; a VecEnv the user gives is used as it is."""

    def step_wait(self) -> VecEnvStepReturn:
        for env_idx in range(self.num_envs):  # SB3's DummyVecEnv.step_wait, but for the copies
            obs, self.buf_rews[env_idx], terminated, truncated, self.buf_infos[env_idx] = self.envs[env_idx].step(self.actions[env_idx])
            self.buf_dones[env_idx] = terminated or truncated
            self.buf_infos[env_idx]["TimeLimit.truncated"] = truncated and not terminated
            if self.buf_dones[env_idx]:
                self.buf_infos[env_idx]["terminal_observation"] = obs
                obs, self.reset_infos[env_idx] = self.envs[env_idx].reset()
            self._save_obs(env_idx, obs)
        infos = [{k: v.copy() if isinstance(v, np.ndarray) else v for k, v in info.items()} for info in self.buf_infos]
        return self._obs_from_buf(), np.copy(self.buf_rews), np.copy(self.buf_dones), infos

    def _obs_from_buf(self) -> VecEnvObs:
        if self.keys == [None]:  # one array (Discrete, MultiDiscrete): its copy is its deepcopy
            return self.buf_obs[None].copy()
        return super()._obs_from_buf()


class SettingView:
    """``model.<name>``: the setting of ``model.settings`` (read-only: settings are fixed when the
    model is built; give another value to the constructor or to ``load(path, name=value)``)."""

    def __init__(self, name: str) -> None:
        self.name = name

    def __get__(self, obj: Any, owner: Any = None) -> Any:
        if obj is None:
            return self
        return getattr(obj.settings, self.name)

    def __set__(self, obj: Any, value: Any) -> None:
        raise AttributeError(
            f"{self.name} is a setting of {type(obj).__name__}.settings, fixed when the model is built: pass "
            f"{self.name}=... to {type(obj).__name__}(...) or to {type(obj).__name__}.load(path, {self.name}=...)"
        )


class TabularModelBased(BaseAlgorithm):
    """Base of the tabular model-based algorithms: a ``core`` learner fed by every env, exact saves.

    The learner's settings are one frozen object, ``self.settings`` (of ``settings_class``, a
    :class:`sb3_csrl.settings.TabularSettings`), each also read as ``self.<name>``. ``save`` writes
    it into the zip's data as JSON under ``<log_prefix>_settings`` (its callables pickled under
    their own names, as SB3 saves objects); ``load`` builds it again from there, from the
    separate keys of older formats and from ``load(**kwargs)``, checked once.

    :param policy: the policy alias (``"TabularPolicy"``), or the env when ``env`` is omitted
    :param env: the environment (gymnasium env, VecEnv with any number of envs, or registered id)
    :param settings: the learner's settings, checked (``r_max`` may still be ``None``)
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"TabularPolicy": TabularPolicy}
    policy: TabularPolicy
    format_version: ClassVar[int] = 1
    """Version of the saved state, stored in the zip's data as ``<log_prefix>_format_version``."""
    min_format_version: ClassVar[int] = 1
    """Oldest saved state this version reads (older ones learned a different model)."""
    log_prefix: ClassVar[str] = "csrl"
    """Prefix of the algorithm's own logger keys (``csrl/known_fraction``, ...)."""
    display_name: ClassVar[str] = "CSRL"
    display_article: ClassVar[str] = "a"  # "a CSRL model", "an R-MAXQ model"
    settings_class: ClassVar[type]  # a sb3_csrl.settings.TabularSettings; its fields are read as self.<name>

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        settings_class = cls.__dict__.get("settings_class")
        if settings_class is not None:
            for name in settings_class.names():
                setattr(cls, name, SettingView(name))

    def __init__(
        self,
        policy: str | type[BasePolicy] | GymEnv,
        env: GymEnv | str | None,
        settings: Any,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "cpu",
        learning_rate: float = 0.0,
    ) -> None:
        policy, env = split_policy_env(type(self), policy, env)
        self.settings = settings
        seed, verbose = check_seed(seed), check_verbose(verbose)
        stats_window_size = check_positive_int("stats_window_size", stats_window_size)
        tensorboard_log = check_folder("tensorboard_log", tensorboard_log)
        if isinstance(env, str):
            env = gym.make(env)  # no render mode: learning never renders (SB3 would ask for "rgb_array")
        super().__init__(
            policy,
            env,
            learning_rate=learning_rate,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            device=device,
            support_multi_env=True,  # one model learns from every env's transitions
            seed=seed,
        )
        self._rng_state: dict[str, Any] | None = None
        self._warned_r_max = False
        self._allow_callables = True  # the hierarchy spec is the caller's own; load(safe=True) sets False

    def _check_settings(self) -> None:
        """One validation of every setting, wherever it came from (the constructor, a saved
        file's data, ``load(**kwargs)``): run first thing in ``_setup_model``, before anything
        is built from them. Subclasses check their own settings on top."""
        self._take_settings()
        self.seed = check_seed(self.seed)
        self.verbose = check_verbose(self.verbose)
        self.tensorboard_log = check_folder("tensorboard_log", self.tensorboard_log)
        self._stats_window_size = check_positive_int("stats_window_size", self._stats_window_size)

    def _take_settings(self) -> None:
        """Fold the settings that ``load`` put in ``__dict__`` into one new ``self.settings``,
        checked once: the file's ``<log_prefix>_settings`` (formats that save it; older ones
        saved every setting under its own name, as do callable settings), then any setting
        under its own name (those keys, ``load(**kwargs)``). A new model has none of them."""
        saved = self.__dict__.pop(self._settings_key(), None)
        given = {name: self.__dict__.pop(name) for name in self.settings_class.names() if name in self.__dict__}
        if saved is None and not given:
            return
        if saved is not None and not isinstance(saved, dict):
            raise ValueError(f"{self._settings_key()} must be a JSON object of setting -> value, got {saved!r}")
        base = self.settings.to_dict() if saved is None else saved  # older formats: the constructor's defaults
        self.settings = self.settings_class.from_dict({**base, **given})

    @staticmethod
    def _wrap_env(env: GymEnv, verbose: int = 0, monitor_wrapper: bool = True) -> VecEnv:
        """SB3's wrapping (Monitor, then a :class:`LeanDummyVecEnv`) with the observations checked
        first: a user's own VecEnv casts them itself, so there only ``predict``'s and the step's
        checks apply."""
        if not isinstance(env, VecEnv):
            env = _CheckObservations(_patch_env(env))
            if monitor_wrapper and not is_wrapped(env, Monitor):
                env = Monitor(env)
            env = LeanDummyVecEnv([lambda: env])
        return BaseAlgorithm._wrap_env(env, verbose, monitor_wrapper)

    def set_env(self, env: GymEnv, force_reset: bool = True) -> None:
        """SB3's ``set_env``, with any number of envs: the model does not depend on how many
        streams feed it. With another number than before, every env starts a new episode
        (the running tasks were the old envs'), whatever ``force_reset`` says."""
        env = self._wrap_env(env, self.verbose)
        if env.num_envs != self.n_envs:
            self.n_envs = env.num_envs  # SB3 asserts the count is unchanged
            force_reset = True
        super().set_env(env, force_reset)
        if force_reset:
            self._reset_executions()

    def _check_env_given(self, setting_up: bool) -> None:
        """A new model needs an environment (one without comes from ``load``)."""
        if setting_up and self.env is None:
            raise ValueError(
                f"{type(self).__name__} needs an environment: {type(self).__name__}(env) with a gymnasium env, a VecEnv "
                f"or a registered id (a model without an env comes from {type(self).__name__}.load)"
            )

    def _env_seed(self) -> int | None:
        """The seed ``_setup_model`` gives the env: the model's own for a new model; for a
        loaded one that had learned (``num_timesteps > 0``), ``seed + num_timesteps``, so a
        resumed run starts new episodes instead of replaying those of the first steps."""
        if self.seed is None or self.num_timesteps == 0:
            return self.seed
        return int(self.seed) + int(self.num_timesteps)

    def _restore_rng(self) -> None:
        """After ``_setup_model``: put back the random generator's saved state (``load``)."""
        if self._rng_state is not None:
            self.core.rng.bit_generator.state = self._rng_state

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return ["policy", "core"], []

    @property
    def rng(self) -> np.random.Generator:
        """The learner's random generator; saved and restored with the model."""
        return self.core.rng

    # -- learning -------------------------------------------------------------------------------

    def _before_step(self) -> None:
        """Hook run before every action (CSRL sets its exploration rate here)."""

    def _abandon_step(self, before: Any) -> None:
        """A step failed (an exception or Ctrl-C inside ``act``, ``env.step`` or the checks):
        put the learner's generator and counters back as they were before its action was
        chosen, and have the next ``learn`` reset the env (the episode in flight, and a
        ``Monitor`` that may need a reset, are abandoned)."""
        self.core.restore_acting_state(before)
        self._reset_executions()
        self._last_obs = None

    def _step_failed(self, message: str) -> ValueError:
        """The error for an observed step that cannot be learned: nothing of it was counted,
        and the episode in flight is abandoned (the next ``learn`` resets the environment)."""
        self._last_obs = None
        return ValueError(
            f"step {self.num_timesteps + 1}: {message}; nothing of this step was learned (the model is as it was "
            f"before it, and can be saved or trained further: the next learn() resets the environment)"
        )

    def _observed(self, observation: Any, what: str, ranges: tuple[range, ...]) -> list[int]:
        """An observation as feature values, checked against the observation space (each
        feature's values, ``ranges``) before anything is counted (an out-of-range value would be
        learned into a wrong row)."""
        if type(observation) is np.ndarray and observation.ndim == 1 and observation.dtype.kind in "iu":
            values = observation.tolist()  # the common case (a VecEnv's row of whole numbers), checked without numpy
            if len(values) == len(ranges) and all(map(operator.contains, ranges, values)):
                return values
        else:
            values = np.atleast_1d(observation).tolist()
            if len(values) == len(ranges) and all(type(v) is int and v in r for v, r in zip(values, ranges)):
                return values
        try:
            rows, _ = feature_rows(observation, self.core.hierarchy, self.observation_space, what)
        except ValueError as e:
            raise self._step_failed(str(e)) from None
        return rows[0].tolist()

    def _observed_reward(self, reward: Any, r_max: float | None) -> float:
        """A reward, checked: not finite is an error; above ``r_max`` (:meth:`_optimistic_r_max`,
        read once per ``learn``) a warning (once), since R-MAX's optimism then no longer bounds
        the values."""
        value = float(reward)
        if not math.isfinite(value):
            raise self._step_failed(f"the environment returned reward {value}, which is not finite")
        if r_max is not None and value > r_max + 1e-9 * max(1.0, abs(r_max)) and not self._warned_r_max:
            self._warned_r_max = True
            warnings.warn(
                f"step {self.num_timesteps + 1}: reward {value} is above r_max={r_max}: R-MAX's optimism no longer "
                f"bounds the values, and exploration may stop early; give {type(self).__name__}(..., r_max=...) "
                f"at least the largest one-step reward",
                stacklevel=3,
            )
        return value

    def _optimistic_r_max(self) -> float | None:
        """The ``r_max`` that R-MAX's optimism relies on (``None``: no optimism to protect)."""
        return getattr(self, "r_max", None)

    def learn(
        self: SelfTabular,
        total_timesteps: int = 50_000,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str | None = None,
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfTabular:
        """Act, observe and re-plan for ``total_timesteps`` environment steps.

        :param total_timesteps: environment steps (the default solves the bundled PickupPlace)
        :param callback: SB3 callback(s); ``on_step`` runs after every step and may stop training
        :param log_interval: episodes between logger dumps
        :param tb_log_name: name of the TensorBoard run (default: the class name)
        :param reset_num_timesteps: start counting anew (False continues a loaded model)
        :param progress_bar: show SB3's progress bar (tqdm, rich)
        """
        total_timesteps = check_timesteps(total_timesteps)
        if self.env is None:
            raise ValueError(
                f"{type(self).__name__}.learn() needs an environment: pass env= to {type(self).__name__}(...) or load(...), "
                f"or call set_env(env)"
            )
        if self._last_obs is not None and len(self._last_obs) != self.n_envs:
            self._last_obs = None  # the episodes in flight were another number of envs': start new ones
        if reset_num_timesteps or self._last_obs is None:
            self._reset_executions()  # the envs are about to be reset: no task is running
        tb_log_name = tb_log_name or type(self).__name__
        total_timesteps, callback = self._setup_learn(total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar)
        callback.on_training_start(locals(), globals())
        env, core = self.env, self.core
        n_envs = env.num_envs
        envs = range(n_envs)
        what = [self._what("the observation", i, n_envs) for i in envs]  # how an error names each env's observations
        what_next = [self._what("the next observation", i, n_envs) for i in envs]
        ranges = tuple(range(n) for n in core.hierarchy.features.values())  # what _observed checks each observation against
        r_max = self._optimistic_r_max()  # what _observed_reward warns above (a setting: fixed)
        obs = self._last_obs
        checked_next: list[Any] = [None] * n_envs  # the last step's next states, where no episode ended
        last_dump = self._episode_num
        with DeferredInterrupt() as whole:
            while self.num_timesteps < total_timesteps:
                # one VecEnv step: every env acts on the same model, then the n_envs transitions
                # are checked and counted in env index order (the next act_all re-plans once)
                states = [self._observed(obs[i], what[i], ranges) if checked_next[i] is None else checked_next[i] for i in envs]
                self._before_step()
                before = core.acting_state()
                try:  # from "actions chosen" to "transitions checked": a failure records nothing
                    actions = core.act_all(states)
                    new_obs, rewards, dones, infos = env.step(np.array(actions))
                    next_states = [
                        self._observed(infos[i]["terminal_observation"] if dones[i] else new_obs[i], what_next[i], ranges) for i in envs
                    ]
                    checked = [self._observed_reward(rewards[i], r_max) for i in envs]
                except ObservationError as e:
                    self._abandon_step(before)
                    raise self._step_failed(str(e)) from None
                except BaseException:
                    self._abandon_step(before)
                    raise
                with whole:  # the step's bookkeeping is done whole: a Ctrl-C waits for its end
                    for i in envs:
                        done = bool(dones[i])
                        terminated = done and not infos[i].get("TimeLimit.truncated", False)
                        core.observe(states[i], actions[i], checked[i], next_states[i], terminated, done, i)
                    self.num_timesteps += n_envs
                    self._last_obs = obs = new_obs
                    self._update_info_buffer(infos, dones)
                    self._update_current_progress_remaining(self.num_timesteps, self._total_timesteps)
                    episodes_before = self._episode_num
                    self._episode_num += int(np.count_nonzero(dones))
                    # checked once: a next state is the next step's state, but where the episode
                    # ended (the env was reset: its new observation is checked on the next step)
                    checked_next = [None if dones[i] else next_states[i] for i in envs]
                callback.update_locals(locals())
                if not callback.on_step():
                    break
                if log_interval is not None and self._episode_num // log_interval != episodes_before // log_interval:
                    self.dump_logs()
                    last_dump = self._episode_num
        if self._episode_num != last_dump or self._episode_num == 0:
            self.dump_logs()
        callback.on_training_end()
        return self

    @staticmethod
    def _what(what: str, i: int, n_envs: int) -> str:
        """How an error names an observation: ``"the observation"``, or of which env."""
        return what if n_envs == 1 else f"{what} of env {i}"

    def _reset_executions(self) -> None:
        """Every env starts a new episode: forget the running tasks, one execution per env."""
        if hasattr(self.core, "reset_tasks"):
            self.core.reset_tasks(self.n_envs)

    def dump_logs(self) -> None:
        """Write the logger's figures (SB3's public hook; rl-zoo's LogEveryNTimesteps calls it)."""
        time_elapsed = max((time.time_ns() - self.start_time) / 1e9, sys.float_info.epsilon)
        fps = int((self.num_timesteps - self._num_timesteps_at_start) / time_elapsed)
        self.logger.record("time/episodes", self._episode_num, exclude="tensorboard")
        if self.ep_info_buffer:
            self.logger.record("rollout/ep_rew_mean", safe_mean([ep["r"] for ep in self.ep_info_buffer]))
            self.logger.record("rollout/ep_len_mean", safe_mean([ep["l"] for ep in self.ep_info_buffer]))
        self.logger.record("time/fps", fps)
        self.logger.record("time/time_elapsed", int(time_elapsed), exclude="tensorboard")
        self.logger.record("time/total_timesteps", self.num_timesteps)
        self._record_extra_logs()
        for key, value in self.core.stats().items():
            self.logger.record(f"{self.log_prefix}/{key}", value)
        self.logger.dump(step=self.num_timesteps)

    def _record_extra_logs(self) -> None:
        """Hook for algorithm-specific logger records (CSRL: the exploration rate)."""

    # -- predict, save, load -------------------------------------------------------------------------

    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """Action(s) for one observation or a batch: with ``deterministic=True`` the deployment
        policy (greedy in the model as learned, pairs never seen pessimistic: what
        ``evaluate_policy`` and ``EvalCallback`` evaluate), otherwise the policy ``learn`` acts
        with (R-MAX's optimistic greedy policy). Both are pure queries: they change nothing
        the learner keeps (see :class:`~sb3_csrl.policies.TabularPolicy`)."""
        return self.policy.predict(observation, state, episode_start, deterministic)

    def greedy_actions(self, states: np.ndarray) -> np.ndarray:
        """The exploring greedy actions for feature vectors [N, n_features] (``predict(..., deterministic=False)``)."""
        return self.core.greedy_actions(np.asarray(states, dtype=np.int64))

    def deployed_actions(self, states: np.ndarray) -> np.ndarray:
        """The deployment policy's actions for feature vectors [N, n_features] (``predict(..., deterministic=True)``)."""
        return self.core.deployed_actions(np.asarray(states, dtype=np.int64))

    @classmethod
    def _format_key(cls) -> str:
        return f"{cls.log_prefix}_format_version"

    @classmethod
    def _algorithm_key(cls) -> str:
        return f"{cls.log_prefix}_algorithm"

    @classmethod
    def _settings_key(cls) -> str:
        return f"{cls.log_prefix}_settings"

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "_allow_callables", "_loading", "settings"]

    def save(self, path: str | os.PathLike | Any, exclude: Any = None, include: Any = None) -> None:
        """Save atomically: the zip is written beside ``path`` (through a symlink: beside its
        target), flushed to disk and moved over it when complete, so a crash at any point
        leaves the previous file whole. An existing file keeps its mode and, where permitted,
        its owner; a new one gets the umask's mode. A crashed save's temporary file is removed
        by the next save to the same path. (A hard link to the old file keeps the old model:
        replacing a file atomically gives it a new inode.)

        The settings go into the zip's data as JSON (``<log_prefix>_settings``); a callable
        setting (an ``epsilon`` schedule, a callable ``task_order``) is pickled under its own
        name, as SB3 saves any object, and ``load(safe=True)`` needs it given."""
        self._rng_state = self.rng.bit_generator.state
        setattr(self, self._format_key(), self.format_version)
        setattr(self, self._algorithm_key(), type(self).__name__)
        entries = {self._settings_key(): self.settings.json_dict(), **self.settings.callables()}
        self.__dict__.update(entries)  # SB3's save writes __dict__; they leave it again below
        try:
            self._save_atomically(path, exclude, include)
        finally:
            for key in entries:
                self.__dict__.pop(key, None)

    def _save_atomically(self, path: str | os.PathLike | Any, exclude: Any, include: Any) -> None:
        if not isinstance(path, (str, os.PathLike)):
            super().save(path, exclude, include)
            return
        path = os.fspath(path)
        if os.path.basename(path) in ("", ".zip"):
            raise ValueError(f"save() needs a file name, got {path!r}")
        if not path.endswith(".zip"):
            path += ".zip"
        target = os.path.realpath(path)  # a symlink is followed: its target gets the new model
        folder, base = os.path.split(target)
        prefix = f".{base}.saving-"
        tmp = None
        try:
            os.makedirs(folder, exist_ok=True)
            _remove_stale_saves(folder, prefix)
            fd, tmp = tempfile.mkstemp(prefix=f"{prefix}{os.getpid()}-", suffix=".zip", dir=folder)
            os.close(fd)
            super().save(tmp, exclude, include)
            old = os.stat(target) if os.path.exists(target) else None
            os.chmod(tmp, stat.S_IMODE(old.st_mode) if old is not None else 0o666 & ~_umask())
            if old is not None and (old.st_uid, old.st_gid) != (os.getuid(), os.getgid()):
                try:
                    os.chown(tmp, old.st_uid, old.st_gid)
                except PermissionError:
                    pass  # only the owner's privileges can keep another owner
            with open(tmp, "rb") as f:
                os.fsync(f.fileno())
            os.replace(tmp, target)
            tmp = None
            _fsync_folder(folder)
        except OSError as e:
            message = f"cannot save the model to {path!r}: {e.strerror or e}"
            raise (type(e)(e.errno, message) if e.errno is not None else type(e)(message)) from e
        finally:
            if tmp is not None and os.path.exists(tmp):
                os.remove(tmp)

    @classmethod
    def load(  # noqa: C901
        cls: type[SelfTabular],
        path: str | os.PathLike | Any,
        env: GymEnv | None = None,
        device: th.device | str = "cpu",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        safe: bool = True,
        env_from_file: bool = False,
        **kwargs: Any,
    ) -> SelfTabular:
        """Load a saved model. A truncated, foreign or another algorithm's zip, a setting out of
        range (in the file's data or in ``kwargs``) or counts that cannot be (``core.pth``)
        raise a ValueError naming the file and the key, before anything is unpickled.

        :param safe: (default) unpickle nothing: our part of the file (counts, hierarchy,
            learner state) is plain arrays and JSON, and SB3's pickled entries are rebuilt
            instead (the spaces from ``env`` or the hierarchy, the policy class) or dropped (the
            last observation and the episode statistics: the next ``learn`` starts a new
            episode; the file's ``tensorboard_log``: give it here to log). A hierarchy with
            callable conditions, or a setting saved pickled (a callable ``epsilon`` or
            ``task_order``), is refused unless given as a keyword argument here.
            ``safe=False`` unpickles them: only for files you trust (unpickling runs code).
        :param env_from_file: without ``env``, build the environment the file names (only a
            registered gymnasium id without a module prefix: ``"module:Id"`` would import code)
        :param kwargs: settings to replace on the loaded model (SB3's ``load``), checked as
            the constructor checks them
        """
        raw, source, name = cls._read_saved(path)
        if env is None and env_from_file:
            env = cls._env_from_file(raw, name)
        if env is not None:
            cls._check_saved_spaces(raw, env, name)
        cls._check_saved_structure(raw, env, kwargs)
        kwargs.pop("hierarchy", None)
        objects: dict[str, Any] = {}
        if "env" in raw:  # never saved by us; SB3 would hand it to gym.make, and keep it over ours
            env = objects["env"] = None if env is None else cls._wrap_env(env)
        if safe:
            objects.update(cls._safe_objects(raw, env, kwargs))
            objects.setdefault("tensorboard_log", kwargs.get("tensorboard_log"))
        custom_objects = {**objects, **(custom_objects or {})}
        try:
            model = super().load(
                source, env=env, device=device, custom_objects=custom_objects, print_system_info=print_system_info,
                force_reset=force_reset, _allow_callables=not safe, _loading=True, **kwargs,
            )
            model._loading = False
            return model
        except _BadSavedState as e:
            raise ValueError(f"{name}: core.pth: {e.__cause__}") from e.__cause__
        except ValueError as e:
            if str(e).startswith(name):
                raise
            origin = "the load() keywords" if any(k in str(e) for k in kwargs) else "the file's data"
            raise type(e)(f"{name}: {e} (from {origin})") from e

    @classmethod
    def _env_from_file(cls, raw: dict[str, Any], name: str) -> Any:
        """The env a file names, built if it is a registered gymnasium id without a module prefix."""
        env_id = raw.get("env")
        if env_id is None:
            return None
        if not isinstance(env_id, str) or ":" in env_id or env_id not in gym.registry:
            raise ValueError(
                f"{name} names the environment {env_id!r}; load(env_from_file=True) builds only a registered "
                f"gymnasium id without a module prefix (a prefix imports a module): pass env= instead"
            )
        return gym.make(env_id)

    def set_parameters(self, load_path_or_dict: Any, exact_match: bool = True, device: th.device | str = "auto") -> None:
        """SB3's ``set_parameters``, with the saved counts checked (:meth:`core.load_state_dict`
        refuses what no learner could have counted) before any is used."""
        try:
            super().set_parameters(load_path_or_dict, exact_match=exact_match, device=device)
        except ValueError as e:
            if not getattr(self, "_loading", False):
                raise
            raise _BadSavedState(str(e)) from e  # SB3's load would hide a ValueError behind a KeyError

    @classmethod
    def _read_saved(cls, path: str | os.PathLike | Any) -> tuple[dict[str, Any], Any, str]:
        """The zip's ``data`` as plain JSON (nothing unpickled), checked to be this algorithm's
        in a version this code reads, what to hand to SB3's ``load`` and the file's name."""
        if isinstance(path, (str, os.PathLike)):
            path = os.fspath(path)
            if not os.path.exists(path) and os.path.exists(path + ".zip"):
                path += ".zip"
            if not os.path.exists(path):
                raise FileNotFoundError(f"no saved model at {path!r}")
            source, name = path, path
        else:
            source, name = io.BytesIO(path.read()), "the given file"
        try:
            with zipfile.ZipFile(source) as archive:
                names = archive.namelist()
                raw = json.loads(archive.read("data").decode()) if "data" in names else None
        except (zipfile.BadZipFile, EOFError, KeyError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise ValueError(f"{name} is not a readable saved model (not a zip file, or a truncated one: {e})") from e
        if isinstance(source, io.BytesIO):
            source.seek(0)
        key = cls._format_key()
        if not isinstance(raw, dict) or raw.get(key) is None or "core.pth" not in names:
            saved_by = (raw or {}).get("policy_class", {}) if isinstance(raw, dict) else {}
            saved_by = saved_by.get(":type:", saved_by) if isinstance(saved_by, dict) else saved_by
            raise ValueError(
                f"{name} is not {cls.display_article} {cls.display_name} model (policy class {saved_by!r}, no "
                f"{cls.display_name} state); load it with the algorithm that saved it"
            )
        saved_class = raw.get(cls._algorithm_key())
        if saved_class != cls.__name__:
            raise ValueError(f"{name} was saved by {saved_class}, not {cls.__name__}: load it with {saved_class}.load")
        version = raw[key]
        if isinstance(version, bool) or not isinstance(version, int):
            raise ValueError(f"{name}: {key} must be an integer format version, got {version!r}")
        cls._check_saved_kind(raw, name)
        if raw[key] > cls.format_version:
            raise ValueError(f"{name} was saved by a newer sb3-csrl (format {raw[key]} > {cls.format_version})")
        if raw[key] < cls.min_format_version:
            raise ValueError(
                f"{name} was saved by an older sb3-csrl (format {raw[key]}, this version reads {cls.min_format_version} "
                f"and later): its model learned termination differently and cannot be continued; train it again"
            )
        return raw, source, name

    @classmethod
    def _check_saved_kind(cls, raw: dict[str, Any], name: str) -> None:
        """Hook: refuse a file whose content is another algorithm's whatever its label says."""

    @classmethod
    def _check_saved_spaces(cls, raw: dict[str, Any], env: GymEnv, name: str) -> None:
        """Refuse an env whose observations or actions cannot be the file's features and actions
        (before the env is used for anything: its own defaults would give a misleading error)."""
        try:
            features, n_actions = cls._saved_features(raw)
        except (KeyError, TypeError, AttributeError) as e:
            raise ValueError(f"{name} has no readable feature description ({e!r}): it is not a model this version saved") from None
        obs, act = env.observation_space, env.action_space
        nvec = [int(obs.n)] if isinstance(obs, gym.spaces.Discrete) else (
            [int(n) for n in np.ravel(obs.nvec)] if isinstance(obs, gym.spaces.MultiDiscrete) else None)
        if nvec != list(features.values()) or not isinstance(act, gym.spaces.Discrete) or int(act.n) != n_actions:
            raise ValueError(
                f"{name} is a model of features {features} and {n_actions} actions; the environment observes "
                f"{obs} and acts in {act}: load it with the environment it was trained on"
            )

    @classmethod
    def _check_saved_structure(cls, raw: dict[str, Any], env: GymEnv | None, kwargs: dict[str, Any]) -> None:
        """Hook: refuse an env whose structure (CSRL: its hierarchy) disagrees with the file's."""

    @classmethod
    def _saved_features(cls, raw: dict[str, Any]) -> tuple[dict[str, int], int]:
        """(feature name -> number of values, number of actions) from the file's plain JSON."""
        raise NotImplementedError

    @classmethod
    def _safe_objects(cls, raw: dict[str, Any], env: GymEnv | None, kwargs: dict[str, Any]) -> dict[str, Any]:
        """What ``load(safe=True)`` puts in place of each pickled entry of the file."""
        objects: dict[str, Any] = {}
        unresolved = []
        for key, value in raw.items():
            if not (isinstance(value, dict) and ":serialized:" in value):
                continue
            if key in kwargs:
                objects[key] = kwargs[key]
            elif key in _DROPPED_ON_SAFE_LOAD:
                objects[key] = None
            elif key == "policy_class":
                objects[key] = TabularPolicy
            elif key in ("observation_space", "action_space"):
                objects[key] = cls._safe_space(key, value, raw, env)
            else:
                unresolved.append(key)
        if unresolved:
            raise ValueError(
                f"the file holds {unresolved} pickled; load unpickles nothing (safe=True, the default): pass "
                f"{', '.join(f'{k}=...' for k in unresolved)} to load, or load with safe=False if you trust the file"
            )
        return objects

    @classmethod
    def _safe_space(cls, key: str, saved: dict[str, Any], raw: dict[str, Any], env: GymEnv | None) -> gym.Space:
        if env is not None:
            return getattr(env, key)
        features, n_actions = cls._saved_features(raw)
        if key == "action_space":
            return gym.spaces.Discrete(n_actions)
        if "Discrete'" in str(saved.get(":type:", "")) and "MultiDiscrete" not in str(saved.get(":type:", "")):
            return gym.spaces.Discrete(next(iter(features.values())))
        return gym.spaces.MultiDiscrete(list(features.values()))


class _BadSavedState(RuntimeError):
    """A ``core.pth`` refused while loading (SB3's ``load`` lets a RuntimeError through as it is)."""


_DROPPED_ON_SAFE_LOAD = ("_last_obs", "_last_original_obs", "_last_episode_starts", "ep_info_buffer", "ep_success_buffer")
"""SB3's pickled entries that ``load(safe=True)`` leaves out: the next ``learn`` resets the
environment and starts its episode statistics anew."""


def _remove_stale_saves(folder: str, prefix: str) -> None:
    """Remove the temporary files of saves to this path whose process is gone (a kill -9
    during a save; a save running in another process is left alone)."""
    for name in os.listdir(folder):
        if not name.startswith(prefix):
            continue
        pid = name[len(prefix):].split("-", 1)[0]
        if pid.isdigit() and _process_alive(int(pid)):
            continue
        try:
            os.remove(os.path.join(folder, name))
        except FileNotFoundError:
            pass


def _process_alive(pid: int) -> bool:
    if pid == os.getpid():
        return False  # this process saves one file at a time: an earlier temp of its own is stale
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _fsync_folder(folder: str) -> None:
    """Flush the folder's entry of the replaced file (where the OS allows opening folders)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _umask() -> int:
    current = os.umask(0)
    os.umask(current)
    return current
