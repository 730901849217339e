"""The learners' settings: one frozen object each, checked once, saved as JSON.

:class:`CSRLSettings` holds every setting of CSRL's core (:class:`sb3_csrl.execution.CSRLCore`)
and is shared by :class:`sb3_csrl.CSRL` and its baselines (:class:`sb3_csrl.FactoredRMAX`,
:class:`sb3_csrl.FactoredEpsilonGreedy`); :class:`RMAXQSettings` is R-MAXQ's. Both extend
:class:`TabularSettings`, the settings every tabular learner here has (``m``, ``gamma``,
``r_max``, ``tol``). Each setting has its one default here: the algorithms' signatures read
them from these classes (``CSRL(m=CSRLSettings.m, ...)``), and the core takes the object.

A settings object is checked in ``__post_init__``, when it is made (by the constructor, by
``load`` from the file's data and ``load(**kwargs)``, or by :func:`dataclasses.replace`), with
the errors that name the setting, the rule and the value; the values are then plain ints,
floats, strings and tuples. The modes are ``Literal`` types.

:meth:`TabularSettings.to_dict` / :meth:`TabularSettings.from_dict` (and ``to_json`` /
``from_json``) round-trip it. A callable setting (an SB3 schedule as ``epsilon``, a callable
``task_order``) has no JSON form: :meth:`TabularSettings.json_dict` leaves it out, and an
algorithm's ``save`` stores it as SB3 stores any object, pickled under its own name in the
zip's data (which ``load(safe=True)`` refuses unless the setting is given to ``load``).
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, fields
from typing import Any, ClassVar, Literal, get_args

import numpy as np

from sb3_csrl.common import check_choice, check_finite, check_gamma, check_positive_float, check_positive_int
from sb3_csrl.parents import ParentLearning
from sb3_csrl.smdp import SELECTION_MODES

Planning = Literal["hierarchical", "global"]
TaskSelectionMode = Literal["simulation", "smdp_rmax", "random", "fixed_order", "input_sets"]
"""The names of :data:`sb3_csrl.smdp.SELECTION_MODES`, where each mode is defined (checked against it)."""
Exploration = Literal["rmax", "epsilon_greedy"]
CompositePlanning = Literal["smdp", "flat"]
ParentLearningMethod = Literal["agreement"]

PLANNINGS: tuple[str, ...] = get_args(Planning)
TASK_SELECTIONS: tuple[str, ...] = tuple(SELECTION_MODES)  # the modes' one definition: sb3_csrl.smdp.SELECTION_MODES
EXPLORATIONS: tuple[str, ...] = get_args(Exploration)
COMPOSITE_PLANNING: tuple[str, ...] = get_args(CompositePlanning)


def check_epsilon(epsilon: Any) -> float | Callable[[float], float]:
    """An exploration rate: a probability in [0, 1], or an SB3 schedule (a callable)."""
    if callable(epsilon):
        return epsilon
    number = check_finite("epsilon (the exploration rate)", epsilon)
    if not 0.0 <= number <= 1.0:
        raise ValueError(f"epsilon (the exploration rate) must be a probability in [0, 1] or a schedule, got {epsilon!r}")
    return number


def check_task_order(task_order: Any) -> tuple[str, ...] | Callable[[dict[str, int]], str] | None:
    """``task_order`` as a tuple of task names (or the callable, or ``None``); a single string is
    refused rather than read as its letters."""
    if task_order is None or callable(task_order):
        return task_order
    if isinstance(task_order, (str, bytes)) or not isinstance(task_order, Sequence):
        raise ValueError(f"task_order must be a list of root task names (or a callable state dict -> name), got {task_order!r}")
    if not all(isinstance(name, str) for name in task_order):
        raise ValueError(f"task_order must be a list of root task names, got {list(task_order)!r}")
    return tuple(task_order)


def check_bool(name: str, value: Any) -> bool:
    """``value`` as a bool (numpy's too), or a ValueError naming the setting."""
    if not isinstance(value, (bool, np.bool_)):
        raise ValueError(f"{name} must be True or False, got {value!r}")
    return bool(value)


@dataclass(frozen=True)
class TabularSettings:
    """What every tabular learner of this package is set with.

    :param m: exploration threshold: samples before a pair is known
    :param gamma: discount factor, in (0, 1)
    :param r_max: largest one-step reward (``None``: the hierarchy's, filled in by the
        algorithm before its core is built)
    :param tol: value-iteration tolerance (a change below it is not propagated further), > 0
    """

    m: int = 1
    gamma: float = 0.99
    r_max: float | None = None
    tol: float = 1e-6

    kind: ClassVar[str] = "settings"

    def __post_init__(self) -> None:
        self._set("m", check_positive_int("m (the exploration threshold)", self.m))
        self._set("gamma", check_gamma(self.gamma))
        if self.r_max is not None:
            self._set("r_max", check_finite("r_max (the largest one-step reward)", self.r_max))
        self._set("tol", check_positive_float("tol (the value-iteration tolerance)", self.tol))

    def _set(self, name: str, value: Any) -> None:
        """Store a checked value (the dataclass is frozen: only ``__post_init__`` writes)."""
        object.__setattr__(self, name, value)

    @classmethod
    def names(cls) -> tuple[str, ...]:
        """The settings' names, in order."""
        return tuple(f.name for f in fields(cls))

    def to_dict(self) -> dict[str, Any]:
        """Every setting by name (callables included as they are; tuples as lists)."""
        return {name: _plain(getattr(self, name)) for name in self.names()}

    def json_dict(self) -> dict[str, Any]:
        """:meth:`to_dict` without the callable settings, which have no JSON form."""
        return {name: value for name, value in self.to_dict().items() if not callable(value)}

    def callables(self) -> dict[str, Any]:
        """The callable settings by name (what :meth:`json_dict` leaves out)."""
        return {name: value for name, value in self.to_dict().items() if callable(value)}

    def to_json(self) -> str:
        """The settings as a JSON object; a callable setting is an error (it has no JSON form)."""
        if self.callables():
            raise ValueError(f"the settings {sorted(self.callables())} are callables, which have no JSON form (json_dict() leaves them out)")
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]):  # noqa: ANN206 - the subclass
        """Settings from a :meth:`to_dict` (missing names take their defaults), checked."""
        if not isinstance(values, Mapping):
            raise ValueError(f"the {cls.kind} must be a JSON object of setting -> value, got {values!r}")
        unknown = sorted(set(values) - set(cls.names()))
        if unknown:
            raise ValueError(f"unknown {cls.kind} {unknown}; known: {sorted(cls.names())}")
        return cls(**values)

    @classmethod
    def from_json(cls, text: str):  # noqa: ANN206 - the subclass
        """Settings from :meth:`to_json`'s text."""
        return cls.from_dict(json.loads(text))


@dataclass(frozen=True)
class CSRLSettings(TabularSettings):
    """Every setting of CSRL's core (:class:`sb3_csrl.execution.CSRLCore`), with its default.

    :class:`sb3_csrl.CSRL` takes each as a keyword (and documents it there for users); the
    baselines (:class:`sb3_csrl.FactoredRMAX`, :class:`sb3_csrl.FactoredEpsilonGreedy`) use
    the same settings, with their own defaults for ``planning`` and ``exploration``.

    :param m: exploration threshold (samples before a parent-action pair is known)
    :param gamma: discount factor, in (0, 1)
    :param r_max: largest one-step reward (R-MAX optimism: unknown pairs are worth
        ``r_max / (1 - gamma)``); ``None`` until the algorithm fills in the hierarchy's
    :param tol: value-iteration tolerance (a change below it is not propagated further), > 0
    :param planning: ``"hierarchical"`` plans each leaf task over its own features
        (Theorem 1) and selects tasks; ``"global"`` plans over all components (the paper's
        improved Factored R-MAX), with termination from the root goal or learned
    :param task_selection: a mode of :data:`sb3_csrl.smdp.SELECTION_MODES`: ``"simulation"``
        (Algorithms 2 and 3), ``"smdp_rmax"``, ``"random"``, ``"fixed_order"`` or ``"input_sets"``
    :param num_sim: rollouts per SimulateTask (NUM_SIM; one suffices where the model is deterministic)
    :param num_steps: step limit of a simulated task (NUM_STEPS; beyond it the simulation fails)
    :param smdp_refresh: real steps after which cached simulations are redone
    :param max_smdp_states: states one ConstructSMDP expands at most
    :param max_cache: entries one parent node caches at most (simulated outcomes, values per
        state); a cache that grows beyond it is emptied and refilled. The states whose applicable
        tasks it memoizes are cleared beyond it too, keeping those with values, once that frees
        half of them (so at most twice as many)
    :param stuck_patience: steps a running task may go without any change to its known
        pairs before its threshold is raised (``None``: never, the paper's fixed m)
    :param exploration: ``"rmax"`` (unknown pairs lead to the fictitious state worth
        ``r_max / (1 - gamma)``) or ``"epsilon_greedy"`` (no optimism: unknown pairs are worth
        ``unknown_value``, and a random action of the running task is taken with probability
        ``epsilon``)
    :param epsilon: the exploration rate under ``"epsilon_greedy"``: a probability, or an SB3
        schedule (a callable of the remaining progress; the algorithm sets the core's
        current rate before every step)
    :param unknown_value: the value of an unknown pair under ``"epsilon_greedy"``
    :param composite_planning: ``"smdp"`` (a composite task selects among its children) or
        ``"flat"`` (every root child is planned over its own features as one task:
        Multi-FRMAX's Factored R-MAX per room)
    :param task_order: for ``"fixed_order"``: root children names in order (a tuple), or a
        callable ``state -> name`` (state as a feature-name -> value dict)
    :param smdp_m: executions before a (state, task) pair is known under ``"smdp_rmax"``
        (``None``: ``m``)
    :param parent_learning: ``None`` (Theorem 1's parents) or the method, ``"agreement"``:
        learn which of them each factor needs (:mod:`sb3_csrl.parents`); ``True`` and
        ``False`` are read as ``"agreement"`` and ``None``
    :param parent_learning_kwargs: its settings (:class:`sb3_csrl.parents.ParentLearning`)
    :param goal_directed: among a task's policies of equal local value, take the one that
        reaches its goal soonest (at every level: leaf tasks and task-selection SMDPs);
        ``False`` keeps the paper's first-best choice (see :mod:`sb3_csrl.planning`)
    """

    planning: Planning = "hierarchical"
    task_selection: TaskSelectionMode = "simulation"
    num_sim: int = 10
    num_steps: int = 1000
    smdp_refresh: int = 1000
    max_smdp_states: int = 500
    max_cache: int = 200_000
    stuck_patience: int | None = 300
    exploration: Exploration = "rmax"
    epsilon: float | Callable[[float], float] = 0.1
    unknown_value: float = 0.0
    composite_planning: CompositePlanning = "smdp"
    task_order: tuple[str, ...] | Callable[[dict[str, int]], str] | None = None
    smdp_m: int | None = None
    parent_learning: ParentLearningMethod | None = None
    parent_learning_kwargs: dict[str, Any] | None = None
    goal_directed: bool = True

    kind: ClassVar[str] = "CSRL settings"

    def __post_init__(self) -> None:
        super().__post_init__()
        check_choice("planning", self.planning, PLANNINGS)
        self._set("goal_directed", check_bool("goal_directed", self.goal_directed))
        check_choice("task_selection", self.task_selection, TASK_SELECTIONS)
        check_choice("exploration", self.exploration, EXPLORATIONS)
        check_choice("composite_planning", self.composite_planning, COMPOSITE_PLANNING)
        for name in ("num_sim", "num_steps", "smdp_refresh", "max_smdp_states", "max_cache"):
            self._set(name, check_positive_int(name, getattr(self, name)))
        self._set("unknown_value", check_finite("unknown_value", self.unknown_value))
        if self.smdp_m is not None:
            self._set("smdp_m", check_positive_int("smdp_m", self.smdp_m))
        if self.stuck_patience is not None:
            self._set("stuck_patience", check_positive_int("stuck_patience", self.stuck_patience))
        self._set("epsilon", check_epsilon(self.epsilon))
        self._set("task_order", check_task_order(self.task_order))
        kwargs = self.parent_learning_kwargs
        if kwargs is not None and not isinstance(kwargs, Mapping):
            raise ValueError(f"parent_learning_kwargs must be None or a dict of error_rate, tolerance, max_subsets, got {kwargs!r}")
        method = self.parent_learning
        if isinstance(method, ParentLearning):  # resolved settings: their method and values
            values = {"error_rate": method.error_rate, "tolerance": method.tolerance, "max_subsets": method.max_subsets}
            method, kwargs = method.method, {**values, **(kwargs or {})}
        resolved = ParentLearning.resolve(method, kwargs)  # checks both, with their errors
        self._set("parent_learning", None if resolved is None else resolved.method)
        self._set("parent_learning_kwargs", None if kwargs is None else dict(kwargs))

    def resolved_parent_learning(self) -> ParentLearning | None:
        """Parent learning's settings as the model uses them (``None``: off)."""
        return ParentLearning.resolve(self.parent_learning, self.parent_learning_kwargs)


@dataclass(frozen=True)
class RMAXQSettings(TabularSettings):
    """R-MAXQ's settings (:class:`sb3_csrl.RMAXQ` documents each).

    :param m: visits after which a (state, primitive action) pair is known (5, as in the paper's comparison)
    :param max_sweeps: value-iteration sweeps at most per envelope before policy iteration (>= 0)
    :param state_abstraction: plan each task over its relevant features (``False``: full states)
    """

    m: int = 5
    max_sweeps: int = 100
    state_abstraction: bool = True

    kind: ClassVar[str] = "R-MAXQ settings"

    def __post_init__(self) -> None:
        super().__post_init__()
        self._set("max_sweeps", check_positive_int("max_sweeps", self.max_sweeps, minimum=0))
        self._set("state_abstraction", bool(self.state_abstraction))


def _plain(value: Any) -> Any:
    """A setting's value for :meth:`TabularSettings.to_dict`: tuples as lists, dicts copied."""
    if isinstance(value, tuple):
        return list(value)
    if isinstance(value, dict):
        return dict(value)
    return value
