"""The CSRL task hierarchy: tasks, fragments, components and action-dependent parents.

Paper, "Overview" and "Learning Task Transition Functions":

- A **task** ``<I, G, F, A>`` has an input set ``I`` (where it may start), a goal set ``G``
  (where it terminates), relevant features ``F`` and applicable primitive actions ``A``.
- A **fragment** ``<F, A>`` has no goal and no local reward; it exists so that several tasks
  share the transition experience of its actions (all navigation in one fragment).
- A node's features are a subset of its parent's; a node can execute its own actions and
  those of its descendants (its *effective* actions).
- **Components** (Definitions 3 and 4) group the features by the set of non-root nodes
  whose ``F`` contains them; they partition the features.
- The **parent** of component ``C_k`` for action ``a`` (Algorithm 1, line 6) is the
  intersection of ``F_i`` over the nodes that contain ``C_k`` and where ``a`` applies.
  Where no such node exists, ``C_k`` is predicted under the shared *default action*
  ``a_empty`` from the intersection of the features of the nodes that contain it.

Input and goal sets are *conditions* on feature values, so a hierarchy is plain data that
serializes to JSON and travels inside a saved model (see :func:`condition_mask`).
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Union

import numpy as np

from sb3_csrl.conditions import (  # noqa: F401  (condition_features, condition_mask: also reached through here)
    Condition,
    check_condition,
    condition_features,
    condition_from_json,
    condition_mask,
    condition_satisfiable,
    condition_to_json,
    PseudoReward,
    TruthTable,
    check_pseudo_reward,
    describe_pseudo_reward,
    pseudo_reward_from_json,
    pseudo_reward_to_json,
    truth_table,
)
from sb3_csrl.errors import HierarchyError
from sb3_csrl.tabular import mixed_radix  # noqa: F401  (the strides of a task's states: model.py, parents.py use them from here)

DEFAULT_ACTION = -1
"""Key of the shared default-action model ``a_empty`` (Algorithm 1, for actions that no
node containing the component can execute)."""


# --------------------------------------------------------------------------------------
# Nodes
# --------------------------------------------------------------------------------------


@dataclass
class Task:
    """A unit of execution ``<I, G, F, A>``: a small factored MDP with its own goal.

    ``goal=None`` is allowed for a task at the root only: it runs until the episode ends
    (the flat default, :meth:`Hierarchy.flat`, is one such task).

    ``pseudo_reward`` (MAXQ's R~, Dietterich 2000) shapes the task's own policy: it is what
    ending in a goal state is worth to the task (a number, or ``[(condition, value), ...]``
    rules on the task's features, the first that holds). It never enters the rewards the
    parent sees. Without one, a task is still goal-directed: among its policies of equal
    local value it takes the one that reaches its goal soonest (see ``docs/algorithm.md``).
    """

    name: str
    features: Sequence[str]
    actions: Sequence[str] = ()
    goal: Condition = None
    input: Condition = None
    children: Sequence[str] = ()
    pseudo_reward: PseudoReward = None

    kind = "task"

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able description (see :meth:`Hierarchy.to_dict`)."""
        out = {**_node_dict(self), "goal": condition_to_json(self.goal), "input": condition_to_json(self.input)}
        if self.pseudo_reward is not None:  # absent otherwise: older descriptions stay equal
            out["pseudo_reward"] = pseudo_reward_to_json(self.pseudo_reward)
        return out


@dataclass
class Fragment:
    """Shared transition knowledge ``<F, A>``: no goal, no local reward, not executable."""

    name: str
    features: Sequence[str]
    actions: Sequence[str] = ()
    children: Sequence[str] = ()
    goal: Condition = None  # only so that giving one raises a clear HierarchyError

    kind = "fragment"

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able description (see :meth:`Hierarchy.to_dict`)."""
        return _node_dict(self)


def _node_dict(node: Task | Fragment) -> dict[str, Any]:
    """The JSON fields every node has."""
    return {
        "kind": node.kind,
        "name": node.name,
        "features": list(node.features),
        "actions": list(node.actions),
        "children": list(node.children),
    }


Node = Union[Task, Fragment]


@dataclass(frozen=True)
class Component:
    """A group of features owned by the same set of non-root nodes (Definition 4)."""

    index: int
    features: tuple[int, ...]  # feature indices, in observation order
    nodes: tuple[str, ...]  # the non-root nodes whose F contains these features


class NamedSpaces:
    """Named discrete features (``features``: name -> number of values, in observation
    order) and named actions (``actions``: a name per action id), as both kinds of
    hierarchy (CSRL's and MAXQ's) hold them."""

    features: dict[str, int]
    actions: list[str]

    @property
    def feature_names(self) -> list[str]:
        """Feature names, in observation order."""
        return list(self.features)

    @property
    def nvec(self) -> np.ndarray:
        """Cardinality of every feature, in observation order."""
        return np.array(list(self.features.values()), dtype=np.int64)

    @property
    def n_actions(self) -> int:
        """Number of primitive actions."""
        return len(self.actions)


@dataclass
class Hierarchy(NamedSpaces):
    """A CSRL task hierarchy over named discrete features and named primitive actions.

    :param features: ordered mapping feature name -> number of values, in observation order
    :param actions: action names; the position of a name is the environment's action id
    :param nodes: every non-root :class:`Task` and :class:`Fragment`, children named by name
    :param root: names of the root's children (the tasks the root selects among)
    :param r_max: the largest one-step reward, used for R-MAX optimism (``None``: unknown,
        then the algorithm must be given ``r_max``)
    :param goal: the root's goal, a condition on all features (the episode's end, e.g. every
        object delivered). ``None``: the end of an episode is learned from the environment
        like a reward
    :param dbn: a given dynamic Bayesian network replacing Theorem 1's derived structure
        (Factored R-MAX): action name -> {feature name -> parent feature names}. Every
        feature is then its own component; a feature an action's entry omits depends on
        itself only. An optional ``"reward"`` entry gives the action's reward parents
        (default: the hierarchy's rule, :meth:`reward_parent`)
    """

    features: Mapping[str, int]
    actions: Sequence[str]
    nodes: Sequence[Node]
    root: Sequence[str]
    r_max: float | None = None
    goal: Condition = None
    dbn: Mapping[str, Mapping[str, Sequence[str]]] | None = None
    # Derived in __post_init__ (not part of the spec):
    components: list[Component] = field(init=False, repr=False)
    _parents: dict[tuple[int, int], tuple[int, ...]] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.features = dict(self.features)
        self.actions = list(self.actions)
        self.nodes = list(self.nodes)
        self.root = list(self.root)
        self._validate()
        self._derive()

    # -- basic look-ups ----------------------------------------------------------------

    def node(self, name: str) -> Node:
        """The task or fragment of that name."""
        return self._by_name[name]

    def feature_index(self, name: str) -> int:
        """Position of a feature in the observation."""
        return self._feature_index[name]

    def action_index(self, name: str | int) -> int:
        """Action id of an action name (an id is returned as it is)."""
        if isinstance(name, (int, np.integer)):
            return int(name)
        return self._action_index[name]

    def node_features(self, name: str) -> tuple[int, ...]:
        """Feature indices of a node (the root: every feature), in observation order."""
        if name == "root":
            return tuple(range(len(self.features)))
        return self._node_features[name]

    def effective_actions(self, name: str) -> tuple[int, ...]:
        """Action ids a node can execute: its own and its descendants' (the root: all)."""
        if name == "root":
            return tuple(range(len(self.actions)))
        return self._effective_actions[name]

    @property
    def tasks(self) -> list[Task]:
        """Every task (fragments left out)."""
        return [n for n in self.nodes if isinstance(n, Task)]

    def columns(self, states: np.ndarray) -> dict[str, np.ndarray]:
        """Feature name -> column of feature vectors [N, n_features], for :func:`condition_mask`."""
        return {name: states[:, i] for i, name in enumerate(self.features)}

    def can_start(self, tasks: Sequence[Task], states: np.ndarray) -> np.ndarray:
        """Mask [N, len(tasks)]: the task's input set holds, its goal does not and, for a
        composite task, one of its children can start (else it would end at once).

        A task whose conditions read few features is looked up in its :class:`TruthTable`
        (:meth:`start_table`); the others are evaluated on ``states`` as int64 columns."""
        n = states.shape[0]
        out = np.empty((n, len(tasks)), dtype=bool)
        cols = None
        for i, task in enumerate(tasks):
            table = self.start_table(task.name)
            if table is not None:
                out[:, i] = table(states)
                continue
            if cols is None:
                cols = self.columns(np.asarray(states, dtype=np.int64))
            out[:, i] = self._can_start(task, cols, n)
        return out

    def start_table(self, name: str) -> TruthTable | None:
        """:meth:`can_start` of task ``name`` as a :class:`TruthTable` over the features its
        conditions and its child tasks' read, built once (``_can_start`` asked of every value
        of those features, so the same truth); ``None`` where a condition is a callable or the
        features have too many values."""
        if name not in self._start_tables:
            read, task = self._start_features(name), self._by_name[name]
            self._start_tables[name] = None if read is None else truth_table(
                lambda cols, n: self._can_start(task, cols, n), list(self.features), self.nvec, [self._feature_index[f] for f in read]
            )
        return self._start_tables[name]

    def _start_features(self, name: str) -> set[str] | None:
        """The features :meth:`can_start` of ``name`` reads: the input and goal features of it
        and of every task below it; ``None`` if one of those conditions is a callable."""
        read: set[str] = set()
        stack, seen = [name], set()
        while stack:
            node = self._by_name[stack.pop()]
            if node.name in seen or not isinstance(node, Task):
                continue
            seen.add(node.name)
            for cond in (node.input, node.goal):
                features = condition_features(cond)
                if features is None:
                    return None
                read |= features
            stack.extend(node.children)
        return read

    def _can_start(self, task: Task, cols: Mapping[str, np.ndarray], n: int) -> np.ndarray:
        """:meth:`can_start` for one task, bottom-up over its child tasks with an explicit
        stack (no recursion: a chain of tasks of any depth); a task whose own input and goal
        already exclude every state does not look at its children."""
        own: dict[str, np.ndarray] = {}
        done: dict[str, np.ndarray] = {}
        stack = [task.name]
        while stack:
            name = stack[-1]
            if name in done:  # a child shared by two tasks, pushed twice
                stack.pop()
                continue
            node = self._by_name[name]
            if name not in own:
                mask = condition_mask(node.input, cols, n)
                if node.goal is not None:
                    mask &= ~condition_mask(node.goal, cols, n)
                own[name] = mask
            children = [c for c in node.children if isinstance(self._by_name[c], Task)]
            if not children or not own[name].any():
                done[name] = own[name]
                stack.pop()
                continue
            pending = [c for c in children if c not in done]
            if pending:
                stack.extend(reversed(pending))  # acyclic (validated), so this ends
                continue
            done[name] = own[name] & np.logical_or.reduce([done[c] for c in children])
            stack.pop()
        return done[task.name]

    def is_composite(self, name: str) -> bool:
        """A task with child tasks: it runs by selecting among them (its own SMDP)."""
        return any(isinstance(self._by_name[c], Task) for c in self._by_name[name].children)

    def executable_tasks(self) -> list[str]:
        """Tasks reachable from the root through tasks (fragments are not executed)."""
        seen: list[str] = []
        stack = list(reversed(self.root))
        while stack:
            name = stack.pop()
            if name in seen or not isinstance(self._by_name[name], Task):
                continue
            seen.append(name)
            stack.extend(reversed([c for c in self._by_name[name].children]))
        return seen

    # -- validation ----------------------------------------------------------------------

    def _validate(self) -> None:
        if not self.features:
            raise HierarchyError("the hierarchy has no features")
        for name, n in self.features.items():
            if not isinstance(n, (int, np.integer)) or int(n) < 1:
                raise HierarchyError(f"feature {name!r} must have a positive integer cardinality, got {n!r}")
        if not self.actions:
            raise HierarchyError("the hierarchy has no actions")
        if len(set(self.actions)) != len(self.actions):
            raise HierarchyError(f"duplicate action names in {self.actions}")
        if not self.nodes:
            raise HierarchyError("the hierarchy is empty: give at least one Task")
        if not self.root:
            raise HierarchyError("the root has no children: name at least one Task in `root`")
        self._feature_index = {f: i for i, f in enumerate(self.features)}
        self._action_index = {a: i for i, a in enumerate(self.actions)}
        self._by_name: dict[str, Node] = {}
        for node in self.nodes:
            if not isinstance(node, (Task, Fragment)):
                raise HierarchyError(f"nodes must be Task or Fragment, got {node!r}")
            if node.name == "root":
                raise HierarchyError("'root' is reserved for the hierarchy's root; rename the node")
            if node.name in self._by_name:
                raise HierarchyError(f"two nodes are named {node.name!r}")
            self._by_name[node.name] = node
        for node in self.nodes:
            where = f"{node.kind} {node.name!r}"
            if isinstance(node, Fragment) and (getattr(node, "goal", None) is not None):
                raise HierarchyError(f"{where}: a fragment has no goal states")
            if not node.features:
                raise HierarchyError(f"{where}: no relevant features")
            for f in node.features:
                if f not in self.features:
                    raise HierarchyError(f"{where}: unknown feature {f!r} (features: {list(self.features)})")
            for a in node.actions:
                if a not in self._action_index:
                    raise HierarchyError(f"{where}: unknown action {a!r} (actions: {self.actions})")
            for c in node.children:
                if c not in self._by_name:
                    raise HierarchyError(f"{where}: unknown child {c!r}")
                child = self._by_name[c]
                extra = set(child.features) - set(node.features)
                if extra:
                    raise HierarchyError(
                        f"{child.kind} {c!r} is a child of {node.name!r} but has features {sorted(extra)} "
                        f"that its parent does not have (a node's features must be a subset of its parent's)"
                    )
            if isinstance(node, Task):
                check_condition(node.goal, f"{where} goal", self.features, list(node.features))
                check_condition(node.input, f"{where} input", self.features, list(self.features))
                for cond, what in ((node.goal, "goal"), (node.input, "input set")):
                    if cond is not None and condition_satisfiable(cond, self.features) is False:
                        raise HierarchyError(f"{where}: its {what} {cond!r} holds in no state")
                node.pseudo_reward = check_pseudo_reward(node.pseudo_reward, where, self.features, list(node.features))
                if node.pseudo_reward is not None and node.goal is None:
                    raise HierarchyError(f"{where}: a pseudo-reward is paid on the task's goal states, but it has no goal")
        for node in self.nodes:
            if isinstance(node, Task) and node.goal is None and node.name not in self.root:
                raise HierarchyError(
                    f"task {node.name!r} has no goal: only a root task may run until the episode ends (goal=None); "
                    f"give it a goal (terminating) condition, or make it a Fragment to share experience only"
                )
        for name in self.root:
            if name not in self._by_name:
                raise HierarchyError(f"root: unknown child {name!r}")
            if not isinstance(self._by_name[name], Task):
                raise HierarchyError(f"root: child {name!r} is a fragment; the root selects among tasks")
        self._check_acyclic()
        reachable = self._reachable(self.root)
        unreachable = [n.name for n in self.nodes if n.name not in reachable]
        if unreachable:
            raise HierarchyError(f"nodes {unreachable} are not reachable from the root")
        check_condition(self.goal, "root goal", self.features, list(self.features))
        if self.goal is not None and condition_satisfiable(self.goal, self.features) is False:
            raise HierarchyError(f"the root's goal {self.goal!r} holds in no state")
        if self.dbn is not None:
            self._validate_dbn()
        if self.r_max is not None and not np.isfinite(float(self.r_max)):
            raise HierarchyError(f"r_max must be finite, got {self.r_max!r}")

    def _validate_dbn(self) -> None:
        if not isinstance(self.dbn, Mapping):
            raise HierarchyError(f"dbn must map action names to {{feature: parents}}, got {type(self.dbn).__name__}")
        self.dbn = {str(a): {str(f): [str(p) for p in ps] for f, ps in entry.items()} for a, entry in self.dbn.items()}
        for a, entry in self.dbn.items():
            if a not in self._action_index:
                raise HierarchyError(f"dbn: unknown action {a!r} (actions: {self.actions})")
            for f, parents in entry.items():
                if f != "reward" and f not in self.features:
                    raise HierarchyError(f"dbn, action {a!r}: unknown feature {f!r} (features: {list(self.features)})")
                for p in parents:
                    if p not in self.features:
                        raise HierarchyError(f"dbn, action {a!r}, feature {f!r}: unknown parent feature {p!r} (features: {list(self.features)})")
        missing = [a for a in self.actions if a not in self.dbn]
        if missing:
            raise HierarchyError(f"dbn: no entry for actions {missing}; give each action its parents (an empty dict: every feature depends on itself)")

    def _check_acyclic(self) -> None:
        """Refuse a cycle of children, naming it; a depth-first walk with an explicit stack
        (no recursion: a chain of any depth)."""
        done: set[str] = set()
        for node in self.nodes:
            if node.name in done:
                continue
            path = [node.name]  # the current path from node.name, each with its children left
            on_path = {node.name}
            children = [iter(node.children)]
            while path:
                child = next(children[-1], None)
                if child is None:
                    on_path.discard(path[-1])
                    done.add(path.pop())
                    children.pop()
                elif child in on_path:
                    cycle = path[path.index(child) :] + [child]
                    raise HierarchyError(f"the hierarchy has a cycle: {' -> '.join(cycle)}")
                elif child not in done:
                    path.append(child)
                    on_path.add(child)
                    children.append(iter(self._by_name[child].children))

    def _reachable(self, names: Sequence[str]) -> set[str]:
        seen: set[str] = set()
        stack = list(names)
        while stack:
            n = stack.pop()
            if n not in seen:
                seen.add(n)
                stack.extend(self._by_name[n].children)
        return seen

    def check_observation_space(self, space: Any) -> None:
        """Raise if the hierarchy's features disagree with a gymnasium observation space."""
        check_observation_space(
            self.features, space, "the hierarchy", "CSRL needs MultiDiscrete (attach a decoder with "
            "HierarchyWrapper(env, hierarchy, decoder=...) for Discrete)",
        )

    def check_action_space(self, space: Any) -> None:
        """Raise if the hierarchy's actions disagree with a gymnasium action space."""
        check_action_space(self.actions, space, "the hierarchy", "CSRL")

    # -- components and parents (Definitions 3, 4; Algorithm 1 lines 3-9) ---------------

    def _derive(self) -> None:
        self._start_tables: dict[str, TruthTable | None] = {}  # can_start's, built when first asked
        self._node_features = {
            n.name: tuple(sorted(self._feature_index[f] for f in set(n.features))) for n in self.nodes
        }
        # Effective actions, children before parents (an explicit stack, no recursion).
        effective: dict[str, set[int]] = {}
        for start in self.nodes:
            stack = [start.name]
            while stack:
                name = stack[-1]
                if name in effective:
                    stack.pop()
                    continue
                node = self._by_name[name]
                pending = [c for c in node.children if c not in effective]
                if pending:
                    stack.extend(pending)  # acyclic (validated before), so this ends
                    continue
                effective[name] = {self._action_index[a] for a in node.actions}.union(*(effective[c] for c in node.children))
                stack.pop()
        self._effective_actions = {n.name: tuple(sorted(effective[n.name])) for n in self.nodes}
        for n in self.nodes:
            if not self._effective_actions[n.name]:
                raise HierarchyError(f"{n.kind} {n.name!r} has no applicable actions (own or its children's)")

        if self.dbn is not None:
            self._derive_from_dbn()
            return
        # Components: features grouped by the set of nodes that contain them.
        owners: dict[tuple[str, ...], list[int]] = {}
        for fi in range(len(self.features)):
            key = tuple(n.name for n in self.nodes if fi in self._node_features[n.name])
            owners.setdefault(key, []).append(fi)
        self.components = [
            Component(k, tuple(fs), nodes) for k, (nodes, fs) in enumerate(sorted(owners.items(), key=lambda x: x[1][0]))
        ]
        # Parents: P_{k,a} = intersection of F_i over nodes containing C_k where a applies.
        self._parents = {}
        all_features = tuple(range(len(self.features)))
        for comp in self.components:
            for a in range(len(self.actions)):
                nodes = [n for n in comp.nodes if a in self._effective_actions[n]]
                if nodes:
                    self._parents[comp.index, a] = _intersect(self._node_features[n] for n in nodes)
            # default action a_empty: from the nodes that contain the component (the root
            # for features no node uses).
            self._parents[comp.index, DEFAULT_ACTION] = (
                _intersect(self._node_features[n] for n in comp.nodes) if comp.nodes else all_features
            )

    def _derive_from_dbn(self) -> None:
        """Factored R-MAX's structure: one component per feature, parents from the DBN."""
        self.components = [
            Component(f, (f,), tuple(n.name for n in self.nodes if f in self._node_features[n.name])) for f in range(len(self.features))
        ]
        self._parents = {}
        for a, aname in enumerate(self.actions):
            entry = self.dbn[aname]
            for f, fname in enumerate(self.features):
                self._parents[f, a] = tuple(sorted(self._feature_index[p] for p in entry.get(fname, [fname])))

    def factor_action(self, k: int, a: int) -> int:
        """The model key of component ``k`` under action ``a``: ``a`` itself, or the default
        action when no node containing the component can execute ``a``."""
        return a if (k, a) in self._parents else DEFAULT_ACTION

    def parent(self, k: int, a: int) -> tuple[int, ...]:
        """Feature indices of ``Par(C_k, a)`` (Algorithm 1, line 6)."""
        return self._parents[k, self.factor_action(k, a)]

    def reward_parent(self, a: int) -> tuple[int, ...]:
        """Features the reward and termination of action ``a`` are learned from.

        Every node where ``a`` applies is a safe abstraction, so the reward of ``a`` is a
        function of each such ``F_i`` and hence of their intersection (the same rule as
        Algorithm 1, line 6). An action no node executes is learned from all features.
        """
        if self.dbn is not None and "reward" in self.dbn[self.actions[a]]:
            return tuple(sorted(self._feature_index[p] for p in self.dbn[self.actions[a]]["reward"]))
        nodes = [n.name for n in self.nodes if a in self._effective_actions[n.name]]
        if not nodes:
            return tuple(range(len(self.features)))
        return _intersect(self._node_features[n] for n in nodes)

    def node_components(self, name: str) -> list[Component]:
        """Components inside a node's features (Theorem 1: F_i is a union of components)."""
        fs = set(self.node_features(name))
        return [c for c in self.components if set(c.features) <= fs]

    def factor_keys(self) -> list[tuple[int, int]]:
        """Every (component, action-or-default) pair that has a learned model."""
        return sorted(self._parents)

    def domain_size(self, feature_indices: Sequence[int]) -> int:
        """Number of joint values of the given features (1 for none)."""
        nvec = self.nvec
        return int(np.prod([nvec[i] for i in feature_indices], dtype=np.float64)) if feature_indices else 1

    def n_parent_action_pairs(self) -> int:
        """Sum over (component, action) models of ``|D(Par(C_k, a))|``: the term the paper's
        sample-complexity bound grows with (the default model counted once)."""
        used = set()
        for k in range(len(self.components)):
            for a in range(len(self.actions)):
                used.add((k, self.factor_action(k, a)))
        return sum(self.domain_size(self._parents[key]) for key in used)

    def describe(self) -> str:
        """Readable summary of the derived components and parents, to check what was derived."""
        names = self.feature_names

        def fs(ix: Sequence[int]) -> str:
            return "{" + ", ".join(names[i] for i in ix) + "}"

        lines = ["Components:"]
        for c in self.components:
            owner = ", ".join(c.nodes) if c.nodes else "root only"
            lines.append(f"  C{c.index} ({', '.join(names[i] for i in c.features)})  owned by: {owner}")
        lines.append("Parents Par(C_k, a):")
        for c in self.components:
            for a, aname in enumerate(self.actions):
                key = self.factor_action(c.index, a)
                tag = "" if key == a else "   [default action a_empty]"
                lines.append(f"  C{c.index} | {aname:<12} <- {fs(self._parents[c.index, key])}{tag}")
        lines.append("Rewards and termination, per action:")
        for a, aname in enumerate(self.actions):
            lines.append(f"  {aname:<12} <- {fs(self.reward_parent(a))}")
        lines.append(f"Parent-action pairs (sum of |D(Par(C_k, a))|): {self.n_parent_action_pairs()}")
        shaped = [t for t in self.tasks if t.pseudo_reward is not None]
        if shaped:
            lines.append("Pseudo-rewards (what ending in a goal state is worth to the task itself):")
            lines.extend(f"  {t.name:<12} {describe_pseudo_reward(t.pseudo_reward)}" for t in shaped)
        return "\n".join(lines)

    def merge_fragments(self) -> Hierarchy:
        """A copy in which tasks with the same features and actions share one fragment.

        The paper: "Fragments can be automatically generated by combining tasks with the
        same relevant features and actions" (MAXQ's Navigate(t), one per destination, become
        one navigation fragment). Each group of two or more such tasks gets a fragment
        ``shared_<first task>`` holding the common actions; the tasks keep their goals and
        input sets and take the fragment as a child. Components and parents do not change
        (they depend on features, not on names), so every task of a group learns from the
        others' experience exactly as before, and the derived structure shows it.
        """
        groups: dict[tuple[frozenset, frozenset], list[Task]] = {}
        for node in self.nodes:
            if isinstance(node, Task) and node.actions:
                groups.setdefault((frozenset(node.features), frozenset(node.actions)), []).append(node)
        nodes: list[Node] = []
        fragment_of: dict[str, str] = {}
        for (features, actions), tasks in groups.items():
            if len(tasks) > 1:
                name = f"shared_{tasks[0].name}"
                nodes.append(Fragment(name, [f for f in self.features if f in features], [a for a in self.actions if a in actions]))
                for t in tasks:
                    fragment_of[t.name] = name
        merged = []
        for node in self.nodes:
            if node.name in fragment_of:
                merged.append(Task(node.name, node.features, [], goal=node.goal, input=node.input, children=[*node.children, fragment_of[node.name]], pseudo_reward=node.pseudo_reward))
            else:
                merged.append(node)
        return Hierarchy(self.features, self.actions, merged + nodes, self.root, self.r_max, self.goal, self.dbn)

    def with_dbn(self, dbn: Mapping[str, Mapping[str, Sequence[str]]] | None) -> Hierarchy:
        """A copy whose factored structure is the given DBN (Factored R-MAX) instead of
        Theorem 1's components and parents (``None``: back to Theorem 1)."""
        return Hierarchy(self.features, self.actions, self.nodes, self.root, self.r_max, self.goal, dbn)

    @classmethod
    def flat(cls, observation_space: Any, action_space: Any, r_max: float | None = None) -> Hierarchy:
        """The hierarchy of an environment that carries none: one task over every feature
        with every action, without a goal, so it runs until the episode ends. CSRL is then
        R-MAX over the factored state (Factored R-MAX when given a DBN).

        Features are named ``state`` for a ``Discrete`` observation and ``x0, x1, ...`` for a
        ``MultiDiscrete`` one; actions ``a0, a1, ...``.
        """
        from gymnasium import spaces

        if isinstance(observation_space, spaces.Discrete):
            features = {"state": int(observation_space.n)}
        elif isinstance(observation_space, spaces.MultiDiscrete):
            features = {f"x{i}": int(n) for i, n in enumerate(np.asarray(observation_space.nvec).ravel())}
        else:
            raise HierarchyError(
                f"observation space {observation_space} is not Discrete or MultiDiscrete: CSRL needs discrete, "
                f"factored observations (wrap the env to discretize them)"
            )
        if not isinstance(action_space, spaces.Discrete):
            raise HierarchyError(f"action space {action_space} is not Discrete; CSRL needs discrete primitive actions")
        actions = [f"a{i}" for i in range(int(action_space.n))]
        hierarchy = cls(features, actions, [Task("flat", list(features), actions)], root=["flat"], r_max=r_max)
        hierarchy.check_observation_space(observation_space)
        hierarchy.check_action_space(action_space)
        return hierarchy

    # -- serialization -------------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able description (callable conditions are cloudpickled)."""
        return {
            "features": {name: int(n) for name, n in self.features.items()},
            "actions": [str(a) for a in self.actions],
            "nodes": [n.to_dict() for n in self.nodes],
            "root": list(self.root),
            "r_max": None if self.r_max is None else float(self.r_max),
            "goal": condition_to_json(self.goal),
            "dbn": None if self.dbn is None else {a: {f: list(p) for f, p in e.items()} for a, e in self.dbn.items()},
        }

    def to_json(self) -> str:
        """The :meth:`to_dict` description as JSON text."""
        return json.dumps(self.to_dict())

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], allow_callables: bool = False) -> Hierarchy:
        """The hierarchy a :meth:`to_dict` description gives. Callable conditions (saved
        pickled) are refused unless ``allow_callables=True``: unpickling runs code."""
        if not isinstance(data, Mapping):
            raise HierarchyError(f"a hierarchy description must be a dict (see Hierarchy.to_dict), got {type(data).__name__}")
        _require(data, ("features", "actions", "nodes", "root"), "the hierarchy description")
        nodes: list[Node] = []
        for i, d in enumerate(data["nodes"]):
            where = f"node {i} of the hierarchy description"
            if not isinstance(d, Mapping):
                raise HierarchyError(f"{where} must be a dict, got {type(d).__name__}")
            _require(d, ("kind", "name", "features", "actions", "children"), where)
            where = f"{d['kind']} {d['name']!r}"
            if d["kind"] == "task":
                _require(d, ("goal", "input"), where)
                nodes.append(
                    Task(
                        d["name"],
                        d["features"],
                        d["actions"],
                        goal=condition_from_json(d["goal"], allow_callables, f"the goal of {where}"),
                        input=condition_from_json(d["input"], allow_callables, f"the input set of {where}"),
                        children=d["children"],
                        pseudo_reward=pseudo_reward_from_json(d.get("pseudo_reward"), allow_callables, f"the pseudo-reward of {where}"),
                    )
                )
            elif d["kind"] == "fragment":
                nodes.append(Fragment(d["name"], d["features"], d["actions"], children=d["children"]))
            else:
                raise HierarchyError(f"{where}: unknown node kind {d['kind']!r} (expected 'task' or 'fragment')")
        goal = condition_from_json(data.get("goal"), allow_callables, "the root's goal")
        return cls(data["features"], data["actions"], nodes, data["root"], data.get("r_max"), goal, data.get("dbn"))

    @classmethod
    def from_json(cls, text: str, allow_callables: bool = False) -> Hierarchy:
        """The hierarchy of a :meth:`to_json` text (see :meth:`from_dict`)."""
        return cls.from_dict(read_json(text, "hierarchy description"), allow_callables=allow_callables)


def read_json(text: str, what: str) -> Any:
    """Parsed JSON, or a HierarchyError saying what was expected."""
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise HierarchyError(f"not a JSON {what}: {e}") from None


def _require(data: Mapping[str, Any], keys: Sequence[str], where: str) -> None:
    missing = [k for k in keys if k not in data]
    if missing:
        raise HierarchyError(f"{where} lacks {missing} (it has {sorted(data)})")


def check_observation_space(features: Mapping[str, int], space: Any, owner: str, hint: str) -> None:
    """Raise a :class:`HierarchyError` naming the feature if ``features`` (name -> number of
    values, in observation order) disagree with a gymnasium observation space."""
    from gymnasium import spaces

    if isinstance(space, spaces.Discrete) and len(features) == 1:
        nvec, start = np.array([space.n]), np.array([space.start])
    elif isinstance(space, spaces.MultiDiscrete):
        if np.asarray(space.nvec).ndim != 1:
            raise HierarchyError(f"observation space {space} has shape {space.shape}; {owner} needs a 1-D MultiDiscrete (flatten it)")
        nvec, start = np.asarray(space.nvec), np.asarray(getattr(space, "start", np.zeros_like(space.nvec)))
    else:
        raise HierarchyError(f"observation space {space} is not a factored discrete space; {hint}")
    if np.any(start != 0):
        name = list(features)[int(np.flatnonzero(start != 0)[0])]
        raise HierarchyError(
            f"observation space {space} starts feature {name!r} at {int(start[list(features).index(name)])}; "
            f"feature values must run from 0 (wrap the env to shift its observations)"
        )
    if len(nvec) != len(features):
        raise HierarchyError(f"{owner} has {len(features)} features {list(features)} but the observation space {space} has {len(nvec)}")
    for (name, n), m in zip(features.items(), nvec):
        if int(n) != int(m):
            raise HierarchyError(f"feature {name!r} has {n} values in {owner} but {int(m)} in the observation space {space}")


def check_action_space(actions: Sequence[str], space: Any, owner: str, algorithm: str) -> None:
    """Raise a :class:`HierarchyError` if the named actions disagree with a gymnasium action space."""
    from gymnasium import spaces

    if not isinstance(space, spaces.Discrete):
        raise HierarchyError(f"action space {space} is not Discrete; {algorithm} needs discrete primitive actions")
    if int(space.start) != 0:
        raise HierarchyError(f"action space {space} starts at {int(space.start)}; {algorithm} needs actions numbered from 0")
    if int(space.n) != len(actions):
        raise HierarchyError(f"{owner} names {len(actions)} actions {list(actions)} but the action space {space} has {int(space.n)}")


def _intersect(feature_sets: Any) -> tuple[int, ...]:
    sets = [set(s) for s in feature_sets]
    return tuple(sorted(set.intersection(*sets))) if sets else ()
