"""MAXQ task hierarchies (Dietterich 2000) as plain data, for the R-MAXQ baseline.

A MAXQ hierarchy is a DAG of *composite tasks* over *primitive actions* (its leaves). Each
composite task ``i`` has children (tasks or primitive actions) and a termination predicate
``T_i`` over states: the task ends as soon as ``T_i`` holds (its goal or an exit), or when
the episode ends. Parameterised tasks such as ``Navigate(t)`` are separate tasks
``navigate_t``. The root task ends with the episode only.

Termination predicates are *conditions* in the JSON format of :mod:`sb3_csrl.conditions`
(``{"held": 1}``, ``{"robot": [3, 4]}``, ``{"any": [...]}``, ``{"not": ...}``, or a
callable), so a hierarchy serializes and travels inside a saved R-MAXQ model. An
environment carries its MAXQ hierarchy in ``env.metadata["csrl_maxq_hierarchy"]`` (see
:class:`sb3_csrl.HierarchyWrapper`; the bundled envs and :class:`csrl_envs.taxi.TaxiFeatures`
do).
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from sb3_csrl.conditions import (
    Condition,
    PseudoReward,
    check_condition,
    check_pseudo_reward,
    condition_from_json,
    condition_mask,
    condition_to_json,
    describe_pseudo_reward,
    pseudo_reward_from_json,
    pseudo_reward_to_json,
)
from sb3_csrl.errors import HierarchyError
from sb3_csrl.hierarchy import NamedSpaces, check_action_space, check_observation_space, read_json


@dataclass
class MaxQTask:
    """A composite MAXQ task: its children (task or action names) and termination ``T_i``.

    :param name: the task's name (distinct from every action name)
    :param children: names of child tasks and primitive actions, in tie-breaking order
    :param terminal: the termination predicate ``T_i`` (a condition on the features);
        ``None`` only for the root, which ends with the episode
    :param features: the task's relevant features (Dietterich's state abstraction: its value,
        its model and the models of its primitive children are over these only); ``None``:
        every feature. A child task's features must lie inside its parents', and ``T_i``
        must read only the task's own.
    :param pseudo_reward: Dietterich's pseudo-reward ``R~`` on the task's terminal states (a
        number, or ``[(condition, value), ...]`` rules on its features, the first that holds):
        the task's policy maximizes its rewards plus ``R~`` where it exits, while the model it
        hands its parent holds the real rewards only. ``None`` (R-MAXQ as Jong & Stone and the
        CSRL paper ran it): the task is planned on the real rewards alone (recursive
        optimality), so where they are 0 everywhere all its policies tie, the first child wins
        and the task may never end; give such subtasks a pseudo-reward.
    """

    name: str
    children: Sequence[str]
    terminal: Condition = None
    features: Sequence[str] | None = None
    pseudo_reward: PseudoReward = None

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able description (see :meth:`MaxQHierarchy.to_dict`)."""
        out = {
            "name": self.name, "children": list(self.children), "terminal": condition_to_json(self.terminal),
            "features": None if self.features is None else list(self.features),
        }
        if self.pseudo_reward is not None:  # absent otherwise: older descriptions stay equal
            out["pseudo_reward"] = pseudo_reward_to_json(self.pseudo_reward)
        return out


@dataclass
class MaxQHierarchy(NamedSpaces):
    """A MAXQ hierarchy over named discrete features and named primitive actions.

    :param features: ordered mapping feature name -> number of values, in observation order
    :param actions: primitive action names; the position of a name is the env's action id
    :param tasks: every composite :class:`MaxQTask` (the root among them)
    :param root: name of the root task
    :param r_max: the largest one-step reward, for R-MAX optimism (``None``: unknown)
    """

    features: Mapping[str, int]
    actions: Sequence[str]
    tasks: Sequence[MaxQTask]
    root: str = "root"
    r_max: float | None = None

    def __post_init__(self) -> None:
        self.features = dict(self.features)
        self.actions = list(self.actions)
        self.tasks = list(self.tasks)
        self._validate()

    # -- look-ups ----------------------------------------------------------------------

    @property
    def task_names(self) -> list[str]:
        """Task names in a topological order: every task before its child tasks (root first)."""
        return list(self._order)

    def task(self, name: str) -> MaxQTask:
        """The composite task of that name."""
        return self._by_name[name]

    def is_task(self, name: str) -> bool:
        """Whether ``name`` is a composite task (else a primitive action)."""
        return name in self._by_name

    def action_index(self, name: str) -> int:
        """Action id of a primitive action name."""
        return self._action_index[name]

    def task_features(self, name: str) -> list[str]:
        """The relevant features of a task, in observation order (all of them if it names none)."""
        named = self._by_name[name].features
        return list(self.features) if named is None else [f for f in self.features if f in set(named)]

    def parents(self, name: str) -> list[str]:
        """Tasks that have ``name`` (a task or an action) among their children."""
        return [t.name for t in self.tasks if name in t.children]

    def columns(self, states: np.ndarray) -> dict[str, np.ndarray]:
        """Feature name -> column of feature vectors [N, n_features], for :func:`condition_mask`."""
        return {name: states[:, i] for i, name in enumerate(self.features)}

    def terminal_mask(self, name: str, states: np.ndarray) -> np.ndarray:
        """Where ``T_name`` holds, for feature vectors [N, n_features] (the root: nowhere)."""
        cond = self._by_name[name].terminal
        if cond is None:
            return np.zeros(states.shape[0], dtype=bool)
        return condition_mask(cond, self.columns(states), states.shape[0])

    # -- validation ----------------------------------------------------------------------

    def _validate(self) -> None:
        if not self.features:
            raise HierarchyError("the MAXQ hierarchy has no features")
        for name, n in self.features.items():
            if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or int(n) < 1:
                raise HierarchyError(f"feature {name!r} must have a positive integer cardinality, got {n!r}")
        if not self.actions:
            raise HierarchyError("the MAXQ hierarchy has no primitive actions")
        if len(set(self.actions)) != len(self.actions):
            raise HierarchyError(f"duplicate action names in {self.actions}")
        self._action_index = {a: i for i, a in enumerate(self.actions)}
        self._by_name: dict[str, MaxQTask] = {}
        for task in self.tasks:
            if not isinstance(task, MaxQTask):
                raise HierarchyError(f"tasks must be MaxQTask, got {task!r}")
            if task.name in self._by_name:
                raise HierarchyError(f"two tasks are named {task.name!r}")
            if task.name in self._action_index:
                raise HierarchyError(f"task {task.name!r} has the name of a primitive action; rename it")
            self._by_name[task.name] = task
        if self.root not in self._by_name:
            raise HierarchyError(f"root task {self.root!r} is not among the tasks {list(self._by_name)}")
        for task in self.tasks:
            where = f"task {task.name!r}"
            if not task.children:
                raise HierarchyError(f"{where} has no children (give it child tasks or primitive actions)")
            if len(set(task.children)) != len(task.children):
                raise HierarchyError(f"{where} names a child twice: {list(task.children)}")
            for child in task.children:
                if child not in self._by_name and child not in self._action_index:
                    raise HierarchyError(
                        f"{where}: unknown child {child!r} (neither a task {list(self._by_name)} "
                        f"nor a primitive action {self.actions})"
                    )
            if task.name == self.root:
                if task.terminal is not None:
                    raise HierarchyError(
                        f"root task {task.name!r} has a terminal condition; the MAXQ root ends with the episode"
                    )
            elif task.terminal is None:
                raise HierarchyError(
                    f"{where} has no terminal condition: every MAXQ subtask needs terminating states "
                    f"(R-MAXQ's model of a task is a distribution over them)"
                )
            if task.features is not None:
                if isinstance(task.features, str) or not task.features:
                    raise HierarchyError(f"{where}: features must be a non-empty list of feature names, got {task.features!r}")
                unknown = [f for f in task.features if f not in self.features]
                if unknown or len(set(task.features)) != len(task.features):
                    raise HierarchyError(
                        f"{where}: features {list(task.features)} name unknown or repeated features {unknown} "
                        f"(features: {list(self.features)})"
                    )
            check_condition(task.terminal, f"{where} terminal", self.features, self.task_features(task.name))
            task.pseudo_reward = check_pseudo_reward(task.pseudo_reward, where, self.features, self.task_features(task.name))
            if task.pseudo_reward is not None and task.terminal is None:
                raise HierarchyError(f"{where}: a pseudo-reward is paid on the task's terminal states, but it has none (the root ends with the episode)")
        for task in self.tasks:
            for child in task.children:
                if child in self._by_name:
                    outside = sorted(set(self.task_features(child)) - set(self.task_features(task.name)))
                    if outside:
                        raise HierarchyError(
                            f"task {child!r} is a child of {task.name!r} but has features {outside} that {task.name!r} "
                            f"does not have (a child's features must lie inside its parent's)"
                        )
        self._check_acyclic()
        reachable = self._reachable()
        unreachable = [t.name for t in self.tasks if t.name not in reachable]
        if unreachable:
            raise HierarchyError(f"tasks {unreachable} are not reachable from the root task {self.root!r}")
        if self.r_max is not None and not np.isfinite(float(self.r_max)):
            raise HierarchyError(f"r_max must be finite, got {self.r_max!r}")

    def _check_acyclic(self) -> None:
        """Raise on a cycle; also fix a topological order (depth-first post-order, reversed)."""
        state: dict[str, int] = {}  # 1 = on the current path, 2 = done
        post: list[str] = []

        def visit(name: str, path: list[str]) -> None:
            if state.get(name) == 1:
                cycle = path[path.index(name) :] + [name]
                raise HierarchyError(f"the MAXQ hierarchy has a cycle: {' -> '.join(cycle)}")
            if state.get(name) == 2:
                return
            state[name] = 1
            for child in self._by_name[name].children:
                if child in self._by_name:
                    visit(child, path + [name])
            state[name] = 2
            post.append(name)

        visit(self.root, [])
        for task in self.tasks:
            visit(task.name, [])
        self._order = list(reversed(post))  # the root first once every task is reachable from it

    def _reachable(self) -> set[str]:
        seen: set[str] = set()
        stack = [self.root]
        while stack:
            name = stack.pop()
            if name not in seen:
                seen.add(name)
                stack.extend(c for c in self._by_name[name].children if c in self._by_name)
        return seen

    def check_observation_space(self, space: Any) -> None:
        """Raise if the features disagree with a gymnasium observation space."""
        check_observation_space(
            self.features, space, "the MAXQ hierarchy",
            "R-MAXQ needs MultiDiscrete features (for Taxi-v4 wrap the env with csrl_envs.taxi.TaxiFeatures)",
        )

    def check_action_space(self, space: Any) -> None:
        """Raise if the primitive actions disagree with a gymnasium action space."""
        check_action_space(self.actions, space, "the MAXQ hierarchy", "R-MAXQ")

    def describe(self) -> str:
        """Readable summary: each task (root first) with its features, children, termination
        and pseudo-reward."""
        lines = ["MAXQ tasks (root first):"]
        for name in self._order:
            task = self._by_name[name]
            lines.append(f"  {name}  features {{{', '.join(self.task_features(name))}}}  children {list(task.children)}")
            if task.terminal is not None:
                lines.append(f"    terminal: {'<callable>' if callable(task.terminal) else condition_to_json(task.terminal)}")
            if task.pseudo_reward is not None:
                lines.append(f"    pseudo-reward: {describe_pseudo_reward(task.pseudo_reward)}")
        return "\n".join(lines)

    # -- serialization -------------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able description (callable conditions are cloudpickled)."""
        return {
            "features": {name: int(n) for name, n in self.features.items()},
            "actions": [str(a) for a in self.actions],
            "tasks": [t.to_dict() for t in self.tasks],
            "root": self.root,
            "r_max": None if self.r_max is None else float(self.r_max),
        }

    def to_json(self) -> str:
        """The :meth:`to_dict` description as JSON text."""
        return json.dumps(self.to_dict())

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], allow_callables: bool = False) -> MaxQHierarchy:
        """The hierarchy a :meth:`to_dict` description gives; pickled callable terminations
        are refused unless ``allow_callables=True`` (unpickling runs code)."""
        if not isinstance(data, Mapping):
            raise HierarchyError(f"a MAXQ hierarchy description must be a dict (see MaxQHierarchy.to_dict), got {type(data).__name__}")
        missing = [k for k in ("features", "actions", "tasks") if k not in data]
        if missing:
            raise HierarchyError(f"the MAXQ hierarchy description lacks {missing} (it has {sorted(data)})")
        tasks = []
        for i, d in enumerate(data["tasks"]):
            if not isinstance(d, Mapping) or "name" not in d or "children" not in d:
                raise HierarchyError(f"task {i} of the MAXQ hierarchy description needs 'name' and 'children', got {d!r}")
            terminal = condition_from_json(d.get("terminal"), allow_callables, f"the termination of task {d['name']!r}")
            pseudo = pseudo_reward_from_json(d.get("pseudo_reward"), allow_callables, f"the pseudo-reward of task {d['name']!r}")
            tasks.append(MaxQTask(d["name"], d["children"], terminal, d.get("features"), pseudo))
        return cls(data["features"], data["actions"], tasks, data.get("root", "root"), data.get("r_max"))

    @classmethod
    def from_json(cls, text: str, allow_callables: bool = False) -> MaxQHierarchy:
        """The hierarchy of a :meth:`to_json` text (see :meth:`from_dict`)."""
        return cls.from_dict(read_json(text, "MAXQ hierarchy description"), allow_callables=allow_callables)
