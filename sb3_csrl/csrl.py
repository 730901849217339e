"""CSRL as a Stable-Baselines3 algorithm (Li, Narayan & Leong, AAAI 2017, Algorithm 1)."""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable, Mapping, Sequence
from typing import Any, ClassVar

import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, Schedule
from stable_baselines3.common.utils import ConstantSchedule

from sb3_csrl.common import TabularModelBased, resolve_r_max
from sb3_csrl.execution import CSRLCore
from sb3_csrl.hierarchy import Hierarchy, HierarchyError
from sb3_csrl.settings import (  # noqa: F401  (check_epsilon, check_task_order: also reached through here)
    CompositePlanning,
    CSRLSettings,
    Exploration,
    Planning,
    TaskSelectionMode,
    check_epsilon,
    check_task_order,
)
from sb3_csrl.wrappers import find_hierarchy


class CSRL(TabularModelBased):
    """Context-sensitive reinforcement learning: factored, model-based, hierarchical.

    CSRL learns, for every component of the state features and every action, a transition
    model conditioned on the action-dependent parent features derived from the task
    hierarchy (Theorem 1); unknown parent-action pairs lead to a fictitious state worth
    ``r_max / (1 - gamma)`` (R-MAX exploration). Each task's model is solved by value
    iteration and its greedy policy acts until the task's goal holds.

    ``CSRL(env)`` and ``CSRL("TabularPolicy", env)`` are the same; ``env`` may be a
    gymnasium id. The hierarchy comes from ``env.metadata["csrl_hierarchy"]`` (see
    :class:`sb3_csrl.HierarchyWrapper`) or from ``hierarchy=``; an environment without one
    gets the flat default (:meth:`Hierarchy.flat`: one task over all features that runs until
    the episode ends, so CSRL is R-MAX, or Factored R-MAX given ``dbn=``).

    :param policy: the policy class or alias (``"TabularPolicy"``), or the env when ``env`` is omitted
    :param env: the environment (gymnasium env, VecEnv with any number of envs, or registered id)
    :param m: exploration threshold: transitions seen before a parent-action pair is known
    :param gamma: discount factor, in (0, 1)
    :param r_max: largest one-step reward (default: the hierarchy's ``r_max``)
    :param planning: ``"hierarchical"`` (a model per root task, Theorem 1) or ``"global"``
        (one model over all components: the paper's improved Factored R-MAX)
    :param task_selection: how a parent selects its next task (:data:`sb3_csrl.smdp.SELECTION_MODES`):
        ``"simulation"``: the task-selection SMDP of Algorithms 2 and 3, its parameters
        simulated on the learned task models (a unique applicable task is taken directly);
        ``"smdp_rmax"``: that SMDP learned from real task executions (SMDP-RMAX);
        ``"random"``: uniform among the applicable tasks; ``"fixed_order"``: the first
        applicable task in ``task_order``; ``"input_sets"``: the one task whose input set
        holds (overlapping input sets are refused)
    :param num_sim: rollouts per simulated task (NUM_SIM; one suffices where the learned
        model is deterministic, and is all that is run then)
    :param num_steps: step limit of a simulated task (NUM_STEPS); beyond it the simulation fails
    :param smdp_refresh: real steps after which cached simulations are redone (they are
        also redone whenever a pair becomes known)
    :param max_smdp_states: states one task-selection SMDP expands at most
    :param max_cache: entries one parent node caches at most (simulated outcomes, values per
        state); a cache that grows beyond it is emptied and refilled. The states whose applicable
        tasks it memoizes are cleared beyond it too, keeping those with values, once that frees
        half of them (so at most twice as many)
    :param stuck_patience: steps a running task may go without learning anything before its
        threshold m is raised by one for that task (``None``: never; see
        :meth:`CSRLCore._watch_progress`)
    :param tol: value-iteration tolerance (a change below it is not propagated further)
    :param exploration: ``"rmax"`` (R-MAX optimism) or ``"epsilon_greedy"`` (no optimism:
        unknown pairs are worth ``unknown_value``; a random action of the running task with
        probability ``epsilon``)
    :param epsilon: the exploration rate under ``"epsilon_greedy"``: a float, or an SB3
        schedule (a callable of the remaining progress, 1 -> 0)
    :param unknown_value: the value of an unknown pair under ``"epsilon_greedy"``
    :param composite_planning: ``"smdp"`` (composite tasks select among their children) or
        ``"flat"`` (each root child planned as one task over its features: Multi-FRMAX)
    :param task_order: for ``task_selection="fixed_order"``: root children names in order,
        or a callable ``state dict -> name``
    :param smdp_m: for ``task_selection="smdp_rmax"``: executions before a (state, task)
        pair is known (default: ``m``)
    :param dbn: a DBN (action -> {feature -> parents}) replacing the components and parents
        derived from the hierarchy (Factored R-MAX's given structure; see :class:`Hierarchy`)
    :param hierarchy: a :class:`Hierarchy` overriding the one the env carries
    :param parent_learning: beyond the paper, off by default: ``True`` (or ``"agreement"``)
        learns which of Theorem 1's parents each component needs, a subset being used only
        once a test at ``error_rate`` accepted it (:mod:`sb3_csrl.parents`; see :meth:`describe`)
    :param parent_learning_kwargs: ``error_rate`` (0.05), ``tolerance`` (0.1), ``max_subsets`` (64)
    :param goal_directed: beyond the paper, on by default: among a task's policies of equal
        local value, take the one that reaches its goal soonest, so that subtasks reach their
        goals where only the root's goal pays (``False``: the paper's first-best choice, with
        which a task whose local reward is 0 everywhere acts arbitrarily)
    :param allow_callables: accept pickled callables in a ``hierarchy`` given as a description
        (a dict, e.g. read from JSON): unpickling runs code, so only for a trusted source
    :param stats_window_size: episodes averaged for ``rollout/ep_rew_mean``
    :param tensorboard_log: folder for TensorBoard logs (``None``: no logging)
    :param verbose: 0 silent, 1 training figures, 2 debug
    :param seed: seed for the environment and CSRL's random generator
    :param device: accepted for SB3 compatibility; CSRL runs on the CPU
    :param learning_rate: accepted for SB3 and rl-zoo compatibility (rl-zoo passes one); a tabular model has none
    :param _init_setup_model: build the model at construction (SB3's ``load`` passes False)

    The settings (``m`` to ``goal_directed`` above, without ``dbn``, ``hierarchy`` and
    ``allow_callables``) become one frozen :class:`sb3_csrl.settings.CSRLSettings`, checked
    once, where each has its default: ``model.settings``, each also read as ``model.<name>``.
    It is saved as JSON in the zip's data; a callable ``epsilon`` or ``task_order`` has no
    JSON form and is pickled as SB3 saves objects (``load(safe=True)`` then needs it given).
    """

    # saved as ``csrl_format_version``; 2: termination learned per landing value, 3: parent learning,
    # 4: goal-directed reach, 5: running tasks per env, 6: the settings as one JSON object
    # (``csrl_settings``; formats 2-5 saved each under its own name, and load as before)
    format_version = 6
    min_format_version = 2
    settings_class: ClassVar[type[CSRLSettings]] = CSRLSettings
    settings: CSRLSettings

    def __init__(
        self,
        policy: str | type[BasePolicy] | GymEnv = "TabularPolicy",
        env: GymEnv | str | None = None,
        m: int = CSRLSettings.m,
        gamma: float = CSRLSettings.gamma,
        r_max: float | None = CSRLSettings.r_max,
        planning: Planning = CSRLSettings.planning,
        task_selection: TaskSelectionMode = CSRLSettings.task_selection,
        num_sim: int = CSRLSettings.num_sim,
        num_steps: int = CSRLSettings.num_steps,
        smdp_refresh: int = CSRLSettings.smdp_refresh,
        max_smdp_states: int = CSRLSettings.max_smdp_states,
        stuck_patience: int | None = CSRLSettings.stuck_patience,
        tol: float = CSRLSettings.tol,
        exploration: Exploration = CSRLSettings.exploration,
        epsilon: float | Schedule = CSRLSettings.epsilon,
        unknown_value: float = CSRLSettings.unknown_value,
        composite_planning: CompositePlanning = CSRLSettings.composite_planning,
        task_order: Sequence[str] | Callable[[dict[str, int]], str] | None = CSRLSettings.task_order,
        smdp_m: int | None = CSRLSettings.smdp_m,
        dbn: Mapping[str, Mapping[str, Sequence[str]]] | None = None,
        hierarchy: Hierarchy | None = None,
        parent_learning: bool | str | None = CSRLSettings.parent_learning,
        parent_learning_kwargs: dict[str, Any] | None = CSRLSettings.parent_learning_kwargs,
        goal_directed: bool = CSRLSettings.goal_directed,
        allow_callables: bool = False,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "cpu",
        learning_rate: float = 0.0,
        max_cache: int = CSRLSettings.max_cache,
        _init_setup_model: bool = True,
    ) -> None:
        settings = CSRLSettings(  # checked here, once (a loaded model's: in _setup_model)
            m=m, gamma=gamma, r_max=r_max, tol=tol, planning=planning, task_selection=task_selection, num_sim=num_sim,
            num_steps=num_steps, smdp_refresh=smdp_refresh, max_smdp_states=max_smdp_states, max_cache=max_cache,
            stuck_patience=stuck_patience, exploration=exploration, epsilon=epsilon, unknown_value=unknown_value,
            composite_planning=composite_planning, task_order=task_order, smdp_m=smdp_m, parent_learning=parent_learning,
            parent_learning_kwargs=parent_learning_kwargs, goal_directed=goal_directed,
        )
        if hierarchy is not None and not isinstance(hierarchy, Hierarchy):
            if not isinstance(hierarchy, Mapping):
                raise TypeError(f"hierarchy must be a sb3_csrl.Hierarchy (or its to_dict() description), got {type(hierarchy).__name__}")
            hierarchy = Hierarchy.from_dict(hierarchy, allow_callables=allow_callables)
        super().__init__(policy, env, settings, stats_window_size, tensorboard_log, verbose, seed, device, learning_rate)
        self._check_env_given(_init_setup_model)
        fell_back = False
        if self.env is not None:
            hierarchy = hierarchy if hierarchy is not None else find_hierarchy(self.env)
            if hierarchy is None:
                fell_back = True
                hierarchy = Hierarchy.flat(self.observation_space, self.action_space, r_max)
                if self.verbose >= 1:
                    print(
                        f"{type(self).__name__}: the environment carries no hierarchy: one task over all features "
                        f"{hierarchy.feature_names} runs until the episode ends ("
                        + ("Factored R-MAX over the given DBN)" if dbn is not None else "R-MAX over the factored state)")
                    )
        if hierarchy is not None:
            if dbn is not None:
                hierarchy = hierarchy.with_dbn(dbn)
            self._check_spaces(hierarchy)
            self.hierarchy_spec = hierarchy.to_dict()
        resolved = resolve_r_max(settings.r_max, hierarchy, type(self).__name__, "Hierarchy", flat_default=fell_back)
        if resolved != settings.r_max:
            self.settings = dataclasses.replace(settings, r_max=resolved)
        if _init_setup_model:
            self._setup_model()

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
        self._check_settings()
        epsilon = self.settings.epsilon
        self.exploration_schedule = epsilon if callable(epsilon) else ConstantSchedule(float(epsilon))
        self.hierarchy = Hierarchy.from_dict(self.hierarchy_spec, allow_callables=self._allow_callables)
        self._check_spaces(self.hierarchy)
        self.set_random_seed(self._env_seed())
        self.core = CSRLCore(self.hierarchy, self.settings, seed=self.seed)
        self._restore_rng()
        self.policy = self.policy_class(self.observation_space, self.action_space, self.core)

    def describe(self) -> str:
        """The derived components and parents (:meth:`Hierarchy.describe`) and, with parent
        learning, the parents each factor uses beside Theorem 1's candidates."""
        text = self.hierarchy.describe()
        directed = [name for name, node in self.core.nodes.items() if node.goal_directed]
        directed += [name for name, sel in self.core.selections.items() if sel.goal_directed]
        text += "\nGoal-directed ties (among equal local values, the soonest to the goal): " + (", ".join(directed) or "none")
        if self.core.parent_learning is not None:
            text += "\n" + self.core.describe_parents()
        return text

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "hierarchy", "core", "exploration_schedule"]

    @classmethod
    def _saved_features(cls, raw: dict[str, Any]) -> tuple[dict[str, int], int]:
        spec = raw["hierarchy_spec"]
        return dict(spec["features"]), len(spec["actions"])

    @classmethod
    def _check_saved_structure(cls, raw: dict[str, Any], env: GymEnv | None, kwargs: dict[str, Any]) -> None:
        """Refuse an env that carries another hierarchy than the file's: the counts are for the
        saved one (``hierarchy="saved"`` runs the saved one on this env anyway)."""
        choice = kwargs.get("hierarchy")
        if choice not in (None, "saved"):
            raise ValueError(f"load(hierarchy=...) takes 'saved' (keep the saved hierarchy whatever the env carries), got {choice!r}")
        carried = find_hierarchy(env) if env is not None and choice is None else None
        if carried is None:
            return
        saved = {k: v for k, v in raw["hierarchy_spec"].items() if k != "dbn"}
        ours = {k: v for k, v in carried.to_dict().items() if k != "dbn"}
        if json.dumps(saved, sort_keys=True) != json.dumps(ours, sort_keys=True):
            differ = [k for k in sorted(set(saved) | set(ours)) if json.dumps(saved.get(k), sort_keys=True) != json.dumps(ours.get(k), sort_keys=True)]
            raise HierarchyError(
                f"the environment carries a hierarchy that differs from the saved model's (in {differ}); the model's "
                f"counts are for the saved one: pass hierarchy='saved' to load to run the saved hierarchy on this env"
            )

    def _before_step(self) -> None:
        if self.exploration == "epsilon_greedy":
            self.core.epsilon = float(self.exploration_schedule(self._current_progress_remaining))

    def _record_extra_logs(self) -> None:
        if self.exploration == "epsilon_greedy":
            self.logger.record("rollout/exploration_rate", self.core.epsilon)
