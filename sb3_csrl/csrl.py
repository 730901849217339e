"""CSRL as a Stable-Baselines3 algorithm (Li, Narayan & Leong, AAAI 2017, Algorithm 1)."""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, Schedule
from stable_baselines3.common.utils import ConstantSchedule

from sb3_csrl.common import TabularModelBased, check_finite, resolve_r_max
from sb3_csrl.execution import CSRLCore
from sb3_csrl.hierarchy import Hierarchy, HierarchyError
from sb3_csrl.wrappers import find_hierarchy


def check_epsilon(epsilon: Any) -> float | Schedule:
    """An exploration rate: a probability in [0, 1], or an SB3 schedule (a callable)."""
    if callable(epsilon):
        return epsilon
    number = check_finite("epsilon (the exploration rate)", epsilon)
    if not 0.0 <= number <= 1.0:
        raise ValueError(f"epsilon (the exploration rate) must be a probability in [0, 1] or a schedule, got {epsilon!r}")
    return number


def check_task_order(task_order: Any) -> list[str] | Callable[[dict[str, int]], str] | None:
    """``task_order`` as a list of task names (or the callable, or ``None``); a single string is
    refused rather than read as its letters."""
    if task_order is None or callable(task_order):
        return task_order
    if isinstance(task_order, (str, bytes)) or not isinstance(task_order, Sequence):
        raise ValueError(f"task_order must be a list of root task names (or a callable state dict -> name), got {task_order!r}")
    if not all(isinstance(name, str) for name in task_order):
        raise ValueError(f"task_order must be a list of root task names, got {list(task_order)!r}")
    return list(task_order)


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
    :param _init_setup_model: build the model at construction (SB3's ``load`` passes False)
    """

    format_version = 5  # saved as ``csrl_format_version``; 2: termination learned per landing value, 3: parent learning, 4: goal-directed reach, 5: running tasks per env
    min_format_version = 2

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
        exploration: str = "rmax",
        epsilon: float | Schedule = 0.1,
        unknown_value: float = 0.0,
        composite_planning: str = "smdp",
        task_order: Sequence[str] | Callable[[dict[str, int]], str] | None = None,
        smdp_m: int | None = None,
        dbn: Mapping[str, Mapping[str, Sequence[str]]] | None = None,
        hierarchy: Hierarchy | None = None,
        parent_learning: bool | str | None = None,
        parent_learning_kwargs: dict[str, Any] | None = None,
        goal_directed: bool = True,
        allow_callables: bool = False,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "cpu",
        learning_rate: float = 0.0,
        _init_setup_model: bool = True,
    ) -> None:
        # Every setting is checked by _check_settings when _setup_model runs (for a loaded
        # model too); the core's own (planning ... smdp_m) where the core uses them.
        epsilon, task_order = check_epsilon(epsilon), check_task_order(task_order)
        if hierarchy is not None and not isinstance(hierarchy, Hierarchy):
            if not isinstance(hierarchy, Mapping):
                raise TypeError(f"hierarchy must be a sb3_csrl.Hierarchy (or its to_dict() description), got {type(hierarchy).__name__}")
            hierarchy = Hierarchy.from_dict(hierarchy, allow_callables=allow_callables)
        super().__init__(policy, env, m, gamma, stats_window_size, tensorboard_log, verbose, seed, device, learning_rate)
        self._check_env_given(_init_setup_model)
        self.planning = planning
        self.task_selection = task_selection
        self.num_sim, self.num_steps = num_sim, num_steps
        self.smdp_refresh, self.max_smdp_states = smdp_refresh, max_smdp_states
        self.stuck_patience = stuck_patience
        self.tol = tol
        self.exploration = exploration
        self.epsilon = epsilon
        self.unknown_value = unknown_value
        self.composite_planning = composite_planning
        self.task_order = task_order
        self.smdp_m = smdp_m
        self.parent_learning = parent_learning
        self.parent_learning_kwargs = None if parent_learning_kwargs is None else dict(parent_learning_kwargs)
        self.goal_directed = goal_directed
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
        self.r_max = resolve_r_max(r_max, hierarchy, type(self).__name__, "Hierarchy", flat_default=fell_back)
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

    def _check_settings(self) -> None:
        super()._check_settings()
        self.epsilon = check_epsilon(self.epsilon)
        self.task_order = check_task_order(self.task_order)

    def _setup_model(self) -> None:
        self._check_settings()
        self.exploration_schedule = self.epsilon if callable(self.epsilon) else ConstantSchedule(float(self.epsilon))
        self.hierarchy = Hierarchy.from_dict(self.hierarchy_spec, allow_callables=self._allow_callables)
        self._check_spaces(self.hierarchy)
        self.set_random_seed(self._env_seed())
        self.core = CSRLCore(
            self.hierarchy, m=self.m, gamma=self.gamma, r_max=self.r_max, planning=self.planning, tol=self.tol,
            task_selection=self.task_selection, num_sim=self.num_sim, num_steps=self.num_steps,
            smdp_refresh=self.smdp_refresh, max_smdp_states=self.max_smdp_states, stuck_patience=self.stuck_patience,
            seed=self.seed, exploration=self.exploration, unknown_value=self.unknown_value,
            composite_planning=self.composite_planning, task_order=self.task_order, smdp_m=self.smdp_m,
            parent_learning=getattr(self, "parent_learning", None), parent_learning_kwargs=getattr(self, "parent_learning_kwargs", None),
            goal_directed=getattr(self, "goal_directed", True),
        )
        for name in ("num_sim", "num_steps", "smdp_refresh", "max_smdp_states", "stuck_patience", "tol", "unknown_value"):
            setattr(self, name, getattr(self.core, name))  # as the core checked them: plain ints and floats (saved as JSON)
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
