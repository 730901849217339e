"""CSRL as a Stable-Baselines3 algorithm (Li, Narayan & Leong, AAAI 2017, Algorithm 1)."""

from __future__ import annotations

import os
import sys
import tempfile
import time
import zipfile
from typing import Any, ClassVar, TypeVar

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.save_util import load_from_zip_file
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback
from stable_baselines3.common.utils import safe_mean
from stable_baselines3.common.vec_env import VecEnv

from sb3_csrl.execution import TASK_SELECTIONS, CSRLCore
from sb3_csrl.hierarchy import Hierarchy, HierarchyError
from sb3_csrl.policies import TabularPolicy
from sb3_csrl.wrappers import find_hierarchy

SelfCSRL = TypeVar("SelfCSRL", bound="CSRL")

FORMAT_VERSION = 1
"""Version of CSRL's saved state (``csrl_format_version`` in the zip's data)."""


class CSRL(BaseAlgorithm):
    """Context-sensitive reinforcement learning: factored, model-based, hierarchical.

    CSRL learns, for every component of the state features and every action, a transition
    model conditioned on the action-dependent parent features derived from the task
    hierarchy (Theorem 1); unknown parent-action pairs lead to a fictitious state worth
    ``r_max / (1 - gamma)`` (R-MAX exploration). Each task's model is solved by value
    iteration and its greedy policy acts until the task's goal holds.

    ``CSRL(env)`` and ``CSRL("TabularPolicy", env)`` are the same; ``env`` may be a
    gymnasium id. The hierarchy comes from ``env.metadata["csrl_hierarchy"]`` (see
    :class:`sb3_csrl.HierarchyWrapper`) or from ``hierarchy=``.

    :param policy: the policy class or alias (``"TabularPolicy"``), or the env when ``env`` is omitted
    :param env: the environment (gymnasium env, VecEnv with one env, or registered id)
    :param m: exploration threshold: transitions seen before a parent-action pair is known
    :param gamma: discount factor, in (0, 1)
    :param r_max: largest one-step reward (default: the hierarchy's ``r_max``)
    :param planning: ``"hierarchical"`` (a model per root task, Theorem 1) or ``"global"``
        (one model over all components: the paper's improved Factored R-MAX)
    :param task_selection: ``"simulation"``: the task-selection SMDP of Algorithms 2 and 3
        (a unique applicable task is taken directly); ``"random"``: uniform among the
        applicable tasks; ``"input_sets"``: the one task whose input set holds (overlapping
        input sets are refused)
    :param num_sim: rollouts per simulated task (NUM_SIM; one suffices where the learned
        model is deterministic, and is all that is run then)
    :param num_steps: step limit of a simulated task (NUM_STEPS); beyond it the simulation fails
    :param smdp_refresh: real steps after which cached simulations are redone (they are
        also redone whenever a pair becomes known)
    :param max_smdp_states: states one task-selection SMDP expands at most
    :param stuck_patience: steps a running task may go without learning anything before its
        threshold m is raised by one for that task (``None``: never; see
        :meth:`CSRLCore._watch_progress`)
    :param tol: value-iteration tolerance (a change below it is not propagated further)
    :param hierarchy: a :class:`Hierarchy` overriding the one the env carries
    :param stats_window_size: episodes averaged for ``rollout/ep_rew_mean``
    :param tensorboard_log: folder for TensorBoard logs (``None``: no logging)
    :param verbose: 0 silent, 1 training figures, 2 debug
    :param seed: seed for the environment and CSRL's random generator
    :param device: accepted for SB3 compatibility; CSRL runs on the CPU
    :param _init_setup_model: build the model at construction (SB3's ``load`` passes False)
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"TabularPolicy": TabularPolicy}
    policy: TabularPolicy

    def __init__(
        self,
        policy: str | type[BasePolicy] | GymEnv = "TabularPolicy",
        env: GymEnv | str | None = None,
        m: int = 1,
        gamma: float = 0.99,
        r_max: float | None = None,
        planning: str = "hierarchical",
        task_selection: str = "simulation",
        num_sim: int = 10,
        num_steps: int = 1000,
        smdp_refresh: int = 1000,
        max_smdp_states: int = 500,
        stuck_patience: int | None = 300,
        tol: float = 1e-6,
        hierarchy: Hierarchy | None = None,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "cpu",
        learning_rate: float = 0.0,
        _init_setup_model: bool = True,
    ) -> None:
        if env is None and not (isinstance(policy, type) or (isinstance(policy, str) and policy in self.policy_aliases)):
            policy, env = "TabularPolicy", policy  # CSRL(env)
        if isinstance(m, bool) or not isinstance(m, (int, np.integer)) or m < 1:
            raise ValueError(f"m (the exploration threshold) must be an integer >= 1, got {m!r}")
        if not (0.0 < float(gamma) < 1.0):
            raise ValueError(f"gamma must lie in (0, 1), got {gamma!r}")
        if planning not in ("hierarchical", "global"):
            raise ValueError(f"planning must be 'hierarchical' or 'global', got {planning!r}")
        if task_selection not in TASK_SELECTIONS:
            raise ValueError(f"task_selection must be one of {TASK_SELECTIONS}, got {task_selection!r}")
        for name, value in (("num_sim", num_sim), ("num_steps", num_steps), ("smdp_refresh", smdp_refresh), ("max_smdp_states", max_smdp_states)):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        if isinstance(env, str):
            env = gym.make(env)  # SB3 would ask for render_mode="rgb_array", which tabular envs lack
        if isinstance(env, VecEnv) and env.num_envs > 1:
            raise ValueError(self._multi_env_message(env.num_envs))
        super().__init__(
            policy,
            env,
            learning_rate=learning_rate,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            device=device,
            support_multi_env=True,  # checked below, with a clearer message
            seed=seed,
        )
        self.m = int(m)
        self.gamma = float(gamma)
        self.planning = planning
        self.task_selection = task_selection
        self.num_sim, self.num_steps = int(num_sim), int(num_steps)
        self.smdp_refresh, self.max_smdp_states = int(smdp_refresh), int(max_smdp_states)
        if stuck_patience is not None and (isinstance(stuck_patience, bool) or not isinstance(stuck_patience, (int, np.integer)) or stuck_patience < 1):
            raise ValueError(f"stuck_patience must be None or an integer >= 1, got {stuck_patience!r}")
        self.stuck_patience = stuck_patience
        self.tol = float(tol)
        if self.env is not None:
            if self.n_envs > 1:
                raise ValueError(self._multi_env_message(self.n_envs))
            hierarchy = hierarchy if hierarchy is not None else find_hierarchy(self.env)
            if hierarchy is None:
                raise HierarchyError(
                    "the environment carries no CSRL hierarchy: wrap it with "
                    "sb3_csrl.HierarchyWrapper(env, hierarchy) or pass hierarchy=... to CSRL"
                )
        if hierarchy is not None:
            self._check_spaces(hierarchy)
            self.hierarchy_spec = hierarchy.to_dict()
        r_max = r_max if r_max is not None else (hierarchy.r_max if hierarchy is not None else None)
        if hierarchy is not None and r_max is None:
            raise ValueError("r_max is unknown: give CSRL(..., r_max=...) or Hierarchy(..., r_max=...)")
        self.r_max = None if r_max is None else float(r_max)
        self._rng_state: dict[str, Any] | None = None
        if _init_setup_model:
            self._setup_model()

    @staticmethod
    def _multi_env_message(n: int) -> str:
        return (
            f"CSRL learns one tabular model from a single stream of experience, but got a VecEnv with {n} "
            f"environments; pass a single env (or a VecEnv with num_envs=1)"
        )

    def _check_spaces(self, hierarchy: Hierarchy) -> None:
        obs_space, act_space = self.observation_space, self.action_space
        if not isinstance(act_space, spaces.Discrete):
            raise HierarchyError(f"CSRL needs a Discrete action space, got {act_space}")
        if not isinstance(obs_space, (spaces.Discrete, spaces.MultiDiscrete)):
            raise HierarchyError(
                f"CSRL needs a discrete, factored observation space (MultiDiscrete), got {obs_space}"
            )
        hierarchy.check_observation_space(obs_space)
        hierarchy.check_action_space(act_space)

    # -- SB3 hooks -----------------------------------------------------------------------------------

    def _setup_model(self) -> None:
        self.hierarchy = Hierarchy.from_dict(self.hierarchy_spec)
        self._check_spaces(self.hierarchy)
        self.set_random_seed(self.seed)
        self.core = CSRLCore(
            self.hierarchy, self.m, self.gamma, self.r_max, self.planning, self.tol, self.task_selection,
            self.num_sim, self.num_steps, self.smdp_refresh, self.max_smdp_states,
            stuck_patience=self.stuck_patience, seed=self.seed,
        )
        if self._rng_state is not None:
            self.core.rng.bit_generator.state = self._rng_state
        self.policy = self.policy_class(self.observation_space, self.action_space, self.core)

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return ["policy", "core"], []

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "hierarchy", "core"]

    @property
    def rng(self) -> np.random.Generator:
        """CSRL's random generator (simulations); saved and restored with the model."""
        return self.core.rng

    # -- learning (Algorithm 1, lines 10-30) -------------------------------------------------------------

    def learn(
        self: SelfCSRL,
        total_timesteps: int = 50_000,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "CSRL",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfCSRL:
        """Act, observe and re-plan for ``total_timesteps`` environment steps.

        :param total_timesteps: environment steps (the default solves the bundled PickupPlace)
        :param callback: SB3 callback(s); ``on_step`` runs after every step and may stop training
        :param log_interval: episodes between logger dumps
        :param tb_log_name: name of the TensorBoard run
        :param reset_num_timesteps: start counting anew (False continues a loaded model)
        :param progress_bar: show SB3's progress bar (tqdm, rich)
        """
        if reset_num_timesteps or self._last_obs is None:
            self.core.stack.clear()  # the env is about to be reset: no task is running
        total_timesteps, callback = self._setup_learn(total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar)
        callback.on_training_start(locals(), globals())
        assert self.env is not None, "learn() needs an environment: pass env= or use set_env()"
        env, core = self.env, self.core
        obs = self._last_obs
        last_dump = self._episode_num
        while self.num_timesteps < total_timesteps:
            state = obs[0].tolist()
            action = core.act(state)
            new_obs, rewards, dones, infos = env.step(np.array([action]))
            self.num_timesteps += 1
            done = bool(dones[0])
            info = infos[0]
            next_state = info["terminal_observation"].tolist() if done else new_obs[0].tolist()
            terminated = done and not info.get("TimeLimit.truncated", False)
            core.observe(state, action, float(rewards[0]), next_state, terminated, done)
            self._last_obs = obs = new_obs
            callback.update_locals(locals())
            if not callback.on_step():
                break
            self._update_info_buffer(infos, dones)
            self._update_current_progress_remaining(self.num_timesteps, self._total_timesteps)
            if done:
                self._episode_num += 1
                if log_interval is not None and self._episode_num % log_interval == 0:
                    self._dump_logs()
                    last_dump = self._episode_num
        if self._episode_num != last_dump or self._episode_num == 0:
            self._dump_logs()
        callback.on_training_end()
        return self

    def _dump_logs(self) -> None:
        time_elapsed = max((time.time_ns() - self.start_time) / 1e9, sys.float_info.epsilon)
        fps = int((self.num_timesteps - self._num_timesteps_at_start) / time_elapsed)
        self.logger.record("time/episodes", self._episode_num, exclude="tensorboard")
        if self.ep_info_buffer:
            self.logger.record("rollout/ep_rew_mean", safe_mean([ep["r"] for ep in self.ep_info_buffer]))
            self.logger.record("rollout/ep_len_mean", safe_mean([ep["l"] for ep in self.ep_info_buffer]))
        self.logger.record("time/fps", fps)
        self.logger.record("time/time_elapsed", int(time_elapsed), exclude="tensorboard")
        self.logger.record("time/total_timesteps", self.num_timesteps)
        for key, value in self.core.stats().items():
            self.logger.record(f"csrl/{key}", value)
        self.logger.dump(step=self.num_timesteps)

    # -- predict, save, load -------------------------------------------------------------------------

    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """Greedy action(s) for one observation or a batch (CSRL's policy is deterministic)."""
        return self.policy.predict(observation, state, episode_start, deterministic)

    def save(self, path: str | os.PathLike | Any, exclude: Any = None, include: Any = None) -> None:
        """Save atomically: the zip is written beside ``path`` and moved over it when complete."""
        self._rng_state = self.rng.bit_generator.state
        self.csrl_format_version = FORMAT_VERSION
        if not isinstance(path, (str, os.PathLike)):
            super().save(path, exclude, include)
            return
        path = str(path)
        if not path.endswith(".zip"):
            path += ".zip"
        folder = os.path.dirname(os.path.abspath(path))
        os.makedirs(folder, exist_ok=True)
        fd, tmp = tempfile.mkstemp(suffix=".zip", dir=folder)
        os.close(fd)
        try:
            super().save(tmp, exclude, include)
            os.replace(tmp, path)
        finally:
            if os.path.exists(tmp):
                os.remove(tmp)

    @classmethod
    def load(cls: type[SelfCSRL], path: str | os.PathLike | Any, env: GymEnv | None = None, device: th.device | str = "cpu", custom_objects: dict[str, Any] | None = None, print_system_info: bool = False, force_reset: bool = True, **kwargs: Any) -> SelfCSRL:
        """Load a CSRL model; a truncated, foreign or non-CSRL zip raises a clear ValueError."""
        if isinstance(path, (str, os.PathLike)):
            path = str(path)
            if not os.path.exists(path) and os.path.exists(path + ".zip"):
                path += ".zip"
            if os.path.exists(path) and not zipfile.is_zipfile(path):
                raise ValueError(f"{path} is not a saved model (not a zip file, or a truncated one)")
            try:
                data, params, _ = load_from_zip_file(path, device="cpu", custom_objects=custom_objects)
            except (zipfile.BadZipFile, EOFError, RuntimeError, KeyError) as e:
                raise ValueError(f"{path} is not a readable saved model ({type(e).__name__}: {e})") from e
            if not data or data.get("csrl_format_version") is None or "core" not in (params or {}):
                saved_by = (data or {}).get("policy_class")
                raise ValueError(
                    f"{path} is not a CSRL model (policy class {saved_by!r}, no CSRL state); load it with the "
                    f"algorithm that saved it"
                )
            if data["csrl_format_version"] > FORMAT_VERSION:
                raise ValueError(
                    f"{path} was saved by a newer sb3-csrl (format {data['csrl_format_version']} > {FORMAT_VERSION})"
                )
        return super().load(path, env=env, device=device, custom_objects=custom_objects, print_system_info=print_system_info, force_reset=force_reset, **kwargs)
