"""Hierarchical execution: which task runs, and the learner state CSRL saves.

Algorithm 1, lines 18-24: when no task is running or the current task reached its goal, a
new task is selected; the selected task's model is (re)solved and its greedy policy acts.

The running tasks form a stack from a root child down to a leaf task (a task without
child tasks, planned by its :class:`NodeModel`). A parent (the root or a composite task)
selects its next child as its task-selection mode's :class:`sb3_csrl.smdp.Selector` says
(:data:`sb3_csrl.smdp.SELECTION_MODES`: the task-selection SMDP of Algorithms 2 and 3,
SMDP-RMAX, uniformly at random, a fixed order, or the one child whose input set holds),
chosen once when the core is built.

With several environments (a VecEnv of ``n_envs``), each has its own :class:`Execution`
(running tasks, their returns so far, the stuck watch of its leaf) and all share one model:
:meth:`CSRLCore.act_all` chooses every env's action from the same model version, and
:meth:`CSRLCore.observe` counts the envs' transitions in env index order.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch as th

from sb3_csrl.hierarchy import Hierarchy
from sb3_csrl.model import FactoredModel, NodeModel, check_saved, optimistic_value
from sb3_csrl.settings import (  # noqa: F401  (the modes: also reached through here)
    COMPOSITE_PLANNING,
    EXPLORATIONS,
    PLANNINGS,
    TASK_SELECTIONS,
    CSRLSettings,
)
from sb3_csrl.simulation import PackedRootModel
from sb3_csrl.smdp import SELECTION_MODES

MAX_THRESHOLD_RAISES = 4
NO_TASK_ACTION = 0
"""What ``predict`` returns in a state where no root task can start (the root's goal holds,
e.g. every chore done, or no input set covers the state): the hierarchy prescribes nothing
there, and SB3's ``predict`` always returns an action."""


@dataclass
class TaskRun:
    """A running task's execution so far: where it started, its discounted return, the
    discount of the next reward and its duration (what SMDP-RMAX records when it ends)."""

    start: tuple[int, ...]
    ret: float = 0.0
    discount: float = 1.0
    duration: int = 0


@dataclass
class Execution:
    """One environment's place in the hierarchy: the running tasks (a root child down to a
    leaf task), one :class:`TaskRun` each, and the stuck watch of its leaf task (which leaf,
    at which of this env's steps it last learned something, how many known changes the
    leaf's node had then). The model is shared; this is all an env keeps of its own."""

    stack: list[str] = field(default_factory=list)
    runs: list[TaskRun] = field(default_factory=list)
    watch_leaf: str | None = None
    watch_step: int = 0
    watch_changes: int = 0
    touched: bool = False  # this env's transitions changed rows of its leaf task since the last watch
    steps: int = 0  # this env's transitions, the stuck watch's clock
    # (state, task, the state's index in the task's node or None): the task's goal was found not to
    # hold in the state (the last observe's next state, which the next act starts from: neither its
    # check nor the index is computed twice)
    goal_checked: tuple[Sequence[int], str, int | None] | None = None

    def clear(self) -> None:
        """Forget the running tasks (a new episode starts elsewhere); the watch's clock goes on."""
        self.stack.clear()
        self.runs.clear()


class CSRLCore:
    """Everything CSRL learns: the factored counts, the node models and the running tasks.

    Its settings are one :class:`sb3_csrl.settings.CSRLSettings` (checked when it was made;
    :class:`sb3_csrl.CSRL` builds it from its keywords), read as ``core.settings`` and, where the
    core and its task selections run, as the attributes :attr:`SETTING_ATTRIBUTES` names.
    ``CSRLCore(hierarchy, m=1, gamma=0.9, r_max=1.0)`` is short for ``CSRLCore(hierarchy,
    CSRLSettings(m=1, gamma=0.9, r_max=1.0))``; keywords beside a settings object replace its
    values. A parent selects its next task as ``task_selection`` says (``"simulation"``,
    ``"smdp_rmax"``, ``"random"``, ``"fixed_order"`` or ``"input_sets"``: the modes of
    :data:`sb3_csrl.smdp.SELECTION_MODES`).

    :param hierarchy: the task hierarchy
    :param settings: the settings, each documented on :class:`sb3_csrl.settings.CSRLSettings`
        (``r_max`` must be given: the core cannot look it up)
    :param seed: seed of the learner's random generator (exploration draws, random task
        selection) and of the simulations' seeds
    :param overrides: settings by name: a new settings object (without ``settings``) or
        these values replaced in it
    """

    #: The settings read as ``core.<name>`` (smdp.py and the hot path read them so).
    SETTING_ATTRIBUTES = (
        "planning", "task_selection", "gamma", "tol", "num_sim", "num_steps", "smdp_refresh", "max_smdp_states",
        "max_cache", "stuck_patience", "exploration", "unknown_value", "composite_planning", "task_order", "goal_directed",
    )

    def __init__(self, hierarchy: Hierarchy, settings: CSRLSettings | None = None, *, seed: int | None = None, **overrides: Any) -> None:
        if settings is None:
            settings = CSRLSettings(**overrides)
        elif overrides:
            settings = dataclasses.replace(settings, **overrides)
        if settings.r_max is None:
            raise ValueError("r_max (the largest one-step reward, for R-MAX optimism) is unknown: CSRLCore needs r_max=...")
        self.settings = settings
        for name in self.SETTING_ATTRIBUTES:
            setattr(self, name, getattr(settings, name))
        task_selection, exploration, planning = settings.task_selection, settings.exploration, settings.planning
        m, gamma, tol = settings.m, settings.gamma, settings.tol
        self.smdp_m = m if settings.smdp_m is None else settings.smdp_m
        self.epsilon = 0.0  # set by the algorithm before every step under epsilon-greedy
        self.hierarchy = hierarchy
        self.learned_termination = hierarchy.goal is None
        self.rng = np.random.default_rng(seed)
        self.base_seed = 0 if seed is None else int(seed)
        self.steps = 0
        self.parent_learning = settings.resolved_parent_learning()
        self.model = FactoredModel(hierarchy, m, self.parent_learning)
        # the fictitious state's value: R-MAX optimism, or none under epsilon-greedy
        self.v_max = optimistic_value(settings.r_max, gamma) if exploration == "rmax" else float(settings.unknown_value)
        if planning == "global":
            names = ["root"]
        elif settings.composite_planning == "flat":
            names = list(hierarchy.root)
        else:
            names = [name for name in hierarchy.executable_tasks() if not hierarchy.is_composite(name)]
        # an unknown pair may reach a task's goal at once under R-MAX's optimism, not without it
        self.reach_unknown = 1.0 if exploration == "rmax" else 0.0
        self.nodes = {
            name: NodeModel(self.model, name, gamma, self.v_max, tol, self.learned_termination, self.goal_directed, self.reach_unknown)
            for name in names
        }
        self.selections: dict[str, Any] = {}
        self.selector = SELECTION_MODES[task_selection]  # the mode, chosen once
        self.draws = exploration == "epsilon_greedy" or self.selector.draws  # acting draws from rng
        if planning == "hierarchical":
            if self.selector.needs_leaf_roots and any(hierarchy.is_composite(n) for n in hierarchy.root):
                raise ValueError(f"task_selection={task_selection!r} needs leaf tasks at the root; composite tasks need 'simulation'")
            self.packed = PackedRootModel(self.model)
            composites = [n for n in hierarchy.executable_tasks() if hierarchy.is_composite(n) and n not in self.nodes]
            for name in ["root", *composites]:
                self.selections[name] = self.selector.selection(self, name, self.selector)
        self._deployed: tuple[tuple[int, ...], CSRLCore] | None = None  # see deployed()
        self._loads = 0  # bumped by load_state_dict
        self.executions = [Execution()]  # one per environment: see reset_tasks(n_envs)
        self.threshold_raises = 0

    @property
    def stack(self) -> list[str]:
        """The first environment's running tasks, from a root child down to a leaf task."""
        return self.executions[0].stack

    @property
    def current(self) -> str | None:
        """The leaf task running now in the first environment (``None`` between tasks)."""
        return self.stack[-1] if self.stack else None

    # -- acting and learning -----------------------------------------------------------------

    def _goal_holds(self, name: str, state: Sequence[int]) -> bool:
        node = self.nodes.get(name)
        if node is not None:
            return node.is_terminal(state)
        return self.selections[name].masks(tuple(int(v) for v in state))[1]

    def _select(self, parent: str, state: Sequence[int]) -> str | None:
        return self.selections[parent].choose(tuple(int(v) for v in state))

    def act(self, state: Sequence[int], env: int = 0) -> int:
        """Action for environment ``env``'s real current state (Algorithm 1, lines 18-24)."""
        return self.act_all([state], [env])[0]

    def act_all(self, states: Sequence[Sequence[int]], envs: Sequence[int] | None = None) -> list[int]:
        """Actions for several environments' states (``envs``: their indices, default 0, 1, ...),
        all from the same model version: every env's tasks are selected first, then the stuck
        watch may raise a leaf's threshold, then every env's action is chosen. With one env
        that is :meth:`act`'s order, select, watch, act (Algorithm 1, lines 18-24)."""
        if self.planning == "global":
            node = self.nodes["root"]
            return [self._explore_or_act(node, state) for state in states]
        if len(states) == 1:  # one env: the same steps without the lists
            state, ex = states[0], self.executions[0 if envs is None else envs[0]]
            leaf, index = self._start_tasks(state, ex)
            return [self._explore_or_act(self._planned_leaf(ex, leaf, state), state, index)]
        executions = [self.executions[i] for i in (range(len(states)) if envs is None else envs)]
        leaves = [self._start_tasks(state, ex) for state, ex in zip(states, executions)]
        nodes = [self._planned_leaf(ex, leaf, state) for ex, (leaf, _), state in zip(executions, leaves, states)]
        return [self._explore_or_act(node, state, index) for node, (_, index), state in zip(nodes, leaves, states)]

    def _planned_leaf(self, ex: Execution, leaf: str, state: Sequence[int]) -> NodeModel:
        """The leaf task's node, planned (Algorithm 1, line 22), after its stuck watch in ``ex``."""
        node = self.nodes[leaf]
        node.plan()
        self._watch_progress(ex, leaf, node, state)
        return node

    def _start_tasks(self, state: Sequence[int], ex: Execution) -> tuple[str, int | None]:
        """End the tasks whose goal holds and select new ones down to a leaf task (Algorithm 1,
        lines 18-21): the leaf task that acts in ``state``, and the state's index in its node
        where the last observe computed it (else ``None``)."""
        checked = ex.goal_checked
        if checked is not None and ex.stack and checked[1] == ex.stack[-1] and checked[0] == state:
            if checked[2] is not None:  # the running leaf task goes on: observe found its goal not reached here
                return checked[1], checked[2]
        else:
            while ex.stack and self._goal_holds(ex.stack[-1], state):
                self._end_task(ex, state)  # the task reached its goal: its parent selects again
        while not ex.stack or ex.stack[-1] not in self.nodes:
            parent = ex.stack[-1] if ex.stack else "root"
            child = self._select(parent, state)
            if child is None:
                if not ex.stack:
                    names = self.hierarchy.feature_names
                    raise ValueError(
                        f"no root task can start in state {dict(zip(names, [int(v) for v in state]))}: for each of "
                        f"{self.hierarchy.root}, its input set excludes the state, its goal holds there or none of its "
                        f"children can start; the root tasks must cover the states an episode visits"
                    )
                self._end_task(ex, state)  # no child of this composite task can start: it is over
                continue
            ex.stack.append(child)
            ex.runs.append(TaskRun(tuple(int(v) for v in state)))
        return ex.stack[-1], None

    def _explore_or_act(self, node: NodeModel, state: Sequence[int], index: int | None = None) -> int:
        """The node's greedy action (``index``: the state's in the node, if known); under
        epsilon-greedy a random one of its actions with probability ``epsilon``."""
        if self.exploration == "epsilon_greedy" and self.epsilon > 0.0 and self.rng.random() < self.epsilon:
            return int(self.rng.choice(node.actions))
        return node.act(state, index)

    def acting_state(self) -> tuple[Any, ...]:
        """What :meth:`act_all` may change besides the running tasks: the generator's state
        (only where acting draws: epsilon-greedy exploration, random task selection) and every
        env's stuck watch. :meth:`restore_acting_state` puts them back after a failed step."""
        watches = [(ex.watch_leaf, ex.watch_step, ex.watch_changes, ex.touched) for ex in self.executions]
        return (self.rng.bit_generator.state if self.draws else None, watches)

    def restore_acting_state(self, saved: tuple[Any, ...]) -> None:
        """Undo :meth:`act_all`'s draws and watch counters (a step that failed records nothing; a
        threshold raised by :meth:`_watch_progress` stands: the steps before it earned it)."""
        rng_state, watches = saved
        for ex, watch in zip(self.executions, watches):
            ex.watch_leaf, ex.watch_step, ex.watch_changes, ex.touched = watch
        if rng_state is not None:
            self.rng.bit_generator.state = rng_state

    def reset_tasks(self, n_envs: int | None = None) -> None:
        """Forget every env's running tasks (new episodes start elsewhere); with ``n_envs``
        other than the current number of envs, start that many new executions."""
        if n_envs is not None and n_envs != len(self.executions):
            self.executions = [Execution() for _ in range(n_envs)]
        for ex in self.executions:
            ex.clear()

    def _end_task(self, ex: Execution, state: Sequence[int], ended: bool = False) -> None:
        """Pop the innermost running task of ``ex``; SMDP-RMAX counts the execution (start,
        discounted return, duration, end) for the parent that selected it."""
        child = ex.stack.pop()
        run = ex.runs.pop()
        if run.duration > 0:
            parent = ex.stack[-1] if ex.stack else "root"
            self.selector.task_ended(self.selections[parent], run.start, child, run.ret, run.duration, state, ended)

    def _watch_progress(self, ex: Execution, leaf: str, node: NodeModel, state: Sequence[int]) -> None:
        """Raise a leaf's threshold when it runs ``stuck_patience`` of its env's steps without
        progress (below).

        A running task whose model stops changing while its goal is not reached believes the
        goal unreachable (every reachable pair known, none leading there): with m=1 in a
        stochastic domain, a pair sampled once can look wrong for good. Requiring one more
        sample of such pairs (at most ``MAX_THRESHOLD_RAISES`` times) lets R-MAX optimism
        send the agent back to them. ``stuck_patience=None`` keeps the paper's fixed m.
        """
        if self.stuck_patience is None:
            return
        # Progress: the leaf's known pairs changed through this env's own transitions (with one
        # env, every change). With several envs the others' learning elsewhere in the task must
        # not hide that this env is stuck, and their reaching its frontier first must not make it
        # look stuck: a goal-directed leaf's model still seeing a way from this env's state to
        # the goal or to an unknown pair (reach > 0) is progress too.
        own = ex.touched and node.known_changes != ex.watch_changes
        if len(self.executions) > 1 and node.goal_directed and not own:
            own = node.reach[node.state_index(state)] > node.reach_slack
        ex.touched = False
        if leaf != ex.watch_leaf or own:
            ex.watch_leaf, ex.watch_step, ex.watch_changes = leaf, ex.steps, node.known_changes
            return
        ex.watch_changes = node.known_changes
        if ex.steps - ex.watch_step > self.stuck_patience and node.m_local < self.model.m + MAX_THRESHOLD_RAISES:
            self.raise_threshold(leaf)
            ex.watch_step, ex.watch_changes = ex.steps, node.known_changes

    def raise_threshold(self, leaf: str) -> None:
        """One more sample before a pair is known in task ``leaf`` (:meth:`NodeModel.raise_threshold`);
        every simulated outcome is redone (the task's policy and what fails in it change)."""
        self.nodes[leaf].raise_threshold()
        self.threshold_raises += 1

    def observe(
        self, state: Sequence[int], action: int, reward: float, next_state: Sequence[int], terminated: bool, episode_end: bool,
        env: int = 0,
    ) -> None:
        """Learn from one real transition of environment ``env`` (Algorithm 1, lines 25-28)."""
        ex = self.executions[env]
        leaf = self.nodes.get(ex.stack[-1]) if ex.stack else None
        marks = leaf.marked.count if leaf is not None else 0
        self.model.observe(state, action, reward, next_state, terminated)
        if leaf is not None and leaf.marked.count != marks:
            ex.touched = True  # for the stuck watch: this env's own experience reached its task
        self.steps += 1
        ex.steps += 1
        for run in ex.runs:  # each running task's discounted return and duration
            run.ret += run.discount * reward
            run.discount *= self.gamma
            run.duration += 1
        if episode_end:
            while ex.stack:
                if terminated:
                    self._end_task(ex, next_state, ended=True)  # the episode ended inside the task
                else:
                    ex.stack.pop()  # cut off by a time limit: not a completed execution
                    ex.runs.pop()
            ex.watch_leaf = None
        elif self.planning != "global":
            # tasks whose goal the step reached end here, with the transition that reached it
            # (not on the next act: a step that then fails must leave the executions as they were)
            index = None
            while ex.stack:
                name = ex.stack[-1]
                node = self.nodes.get(name)
                if node is not None:  # a leaf task (or one planned as a node): its goal states are terminal there
                    index = node.state_index(next_state)
                    if not node.terminal[index]:
                        break
                elif not self._goal_holds(name, next_state):
                    index = None
                    break
                self._end_task(ex, next_state)
            ex.goal_checked = (next_state, ex.stack[-1], index) if ex.stack else None

    # -- the query path (predict): reads the learner, changes nothing it keeps ------------------

    def greedy_actions(self, states: np.ndarray) -> np.ndarray:
        """Greedy actions for feature vectors [N, n_features], each task selected afresh.

        A query: no counter, cache, value or watch of the learner changes (node models are
        read through :meth:`NodeModel.planned`, task-selection SMDPs through
        :meth:`TaskSelection.query_choice`), so evaluating during ``learn`` leaves learning as
        it was. Where no root task can start, the action is ``NO_TASK_ACTION``.
        """
        if self.planning == "global":
            return self.nodes["root"].greedy_actions(states)
        names = list(self.nodes)
        root = self.selections["root"]
        applicable = root.applicable(states)
        count = applicable.sum(axis=1)
        task = np.full(states.shape[0], -1, dtype=np.int64)
        # where exactly one leaf task can start, it is every mode's choice: no SMDP needed
        leaf_slot = np.array([names.index(c) if c in self.nodes else -1 for c in root.names], dtype=np.int64)
        unique = count == 1
        task[unique] = leaf_slot[np.argmax(applicable[unique], axis=1)]
        for i in np.flatnonzero((task < 0) & (count > 0)).tolist():
            leaf = self.leaf_for(states[i].tolist())
            task[i] = -1 if leaf is None else names.index(leaf)
        actions = np.full(states.shape[0], NO_TASK_ACTION, dtype=np.int64)
        for i, name in enumerate(names):
            rows = task == i
            if rows.any():
                actions[rows] = self.nodes[name].greedy_actions(states[rows])
        return actions

    # -- the deployment policy (predict(deterministic=True)): the model as learned, no optimism ----


    def deployed(self) -> CSRLCore:
        """The learner as it would plan without exploring: a frozen copy of the counts in
        which every pair seen at least once is known with its empirical model (fewer than
        ``m`` samples included) and a pair never seen leads to an absorbing state worth
        :meth:`FactoredModel.pessimistic_value` (0 unless rewards below 0 were seen), so
        that nothing depends on ``r_max``. Its greedy policy is the deployment policy; tasks
        are selected by each mode's ``deployed`` mode (:attr:`sb3_csrl.smdp.Selector.deployed`: by
        simulation on the learned model whatever explored, except the orders a user gives,
        ``fixed_order`` and ``input_sets``). Built on first use and kept until
        the learner observes again; the learner is not changed."""
        key = (self.steps, self.model.version, self._loads)
        if self._deployed is not None and self._deployed[0] == key:
            return self._deployed[1]
        twin = CSRLCore(
            self.hierarchy, self.settings, seed=self.base_seed, m=1, r_max=0.0, smdp_m=None,
            task_selection=self.selector.deployed, stuck_patience=None,
            exploration="epsilon_greedy", unknown_value=self.model.pessimistic_value(self.gamma),
        )
        twin.model.copy_counts(self.model)  # the learner's own counts, copied store to store
        twin.model.publish_empirical()
        for node in twin.nodes.values():
            node.rebuild()
        twin.steps = self.steps
        self._deployed = (key, twin)
        return twin

    def deployed_actions(self, states: np.ndarray) -> np.ndarray:
        """The deployment policy's actions for feature vectors [N, n_features] (a query: see :meth:`deployed`)."""
        return self.deployed().greedy_actions(states)

    def leaf_for(self, state: Sequence[int]) -> str | None:
        """The leaf task that task selection picks in ``state`` as the model stands, descending
        from the root (a query; ``None`` where no root task can start)."""
        s = tuple(int(v) for v in state)
        parent = "root"
        while True:
            child = self.selections[parent].query_choice(s)
            if child is None or child in self.nodes:
                return child
            parent = child

    def flush(self) -> None:
        """Plan every node that has pending model changes."""
        for node in self.nodes.values():
            node.plan()

    # -- figures for the logger ----------------------------------------------------------------

    def stats(self) -> dict[str, float]:
        """Figures for the logger (``csrl/...`` in TensorBoard)."""
        extra = {}
        if self.parent_learning is not None:
            parents = self.model.parents.values()
            extra = {
                "parents_pruned": float(self.model.parents_pruned()),  # candidate features left out, over factors
                "factors_pruned": float(sum(p.selected is not None for p in parents)),
                "parent_subsets_testing": float(sum(p.testing for p in parents)),
            }
        return extra | {
            "known_fraction": self.model.known_fraction(),
            "replans": float(sum(n.replans for n in self.nodes.values())),
            "backups": float(sum(n.backups for n in self.nodes.values())),
            "planning_time": float(sum(n.planning_time for n in self.nodes.values())),
            "smdp_constructions": float(sum(t.constructions for t in self.selections.values())),
            "simulations": float(sum(t.simulations for t in self.selections.values())),
            "threshold_raises": float(self.threshold_raises),
        }

    def describe_parents(self) -> str:
        """Per factor, the parents planning reads beside Theorem 1's candidates (parent learning)."""
        h = self.hierarchy
        names = h.feature_names

        def fs(ix) -> str:
            return "{" + ", ".join(names[i] for i in ix) + "}"

        lines = [f"Learned parents (parent learning, error rate {self.parent_learning.error_rate} per factor):"]
        for (k, a), learner in sorted(self.model.parents.items()):
            action = h.actions[a] if 0 <= a < len(h.actions) else "a_empty (default)"
            if learner.selected is not None:
                note = f"accepted: each left-out feature differed in >= {learner.required} agreeing checks"
            else:
                note = f"Theorem 1's; {learner.testing} subsets under test"
            lines.append(f"  C{k} | {action:<12} <- {fs(learner.features)}  candidates {fs(learner.candidates)}  ({note})")
        lines.append(f"Candidate features pruned: {self.model.parents_pruned()}")
        return "\n".join(lines)

    # -- persistence (SB3 saves objects with state_dict / load_state_dict) -----------------------

    def state_dict(self) -> dict[str, th.Tensor]:
        """Counts, values and the rows still to re-plan as tensors: a loaded model predicts and
        continues exactly like this one (saving plans nothing: it must not change learning)."""
        out = {f"model.{k}": th.from_numpy(np.ascontiguousarray(v)) for k, v in self.model.state_dict().items()}
        for name, node in self.nodes.items():
            out[f"values.{name}"] = th.from_numpy(node.values.copy())
            out[f"reach.{name}"] = th.from_numpy(node.reach.copy())
            out[f"threshold.{name}"] = th.tensor(node.m_local)
            out[f"pending.{name}"] = th.from_numpy(node.pending_rows())
        names = self._stack_names()
        # every env's running tasks, one after the other (stack.depths: how many each)
        out["stack"] = th.tensor([names.index(n) for ex in self.executions for n in ex.stack], dtype=th.int64)
        out["stack.depths"] = th.tensor([len(ex.stack) for ex in self.executions], dtype=th.int64)
        F = len(self.hierarchy.features)
        runs = [r for ex in self.executions for r in ex.runs]
        out["runs.start"] = th.tensor([list(r.start) for r in runs], dtype=th.int64).reshape(-1, F)
        out["runs.progress"] = th.tensor([[r.ret, r.discount, float(r.duration)] for r in runs], dtype=th.float64).reshape(-1, 3)
        for parent, selection in self.selections.items():
            if hasattr(selection, "state_arrays"):
                for key, value in selection.state_arrays().items():
                    out[f"smdp.{parent}.{key}"] = th.from_numpy(np.ascontiguousarray(value))
        out["steps"] = th.tensor(self.steps)
        return out

    def _check_state(self, state: dict[str, Any]) -> None:
        """Refuse a saved state no learner could have made, before any of it is used: what
        :meth:`state_dict` does not write, non-finite values, a reach outside [0, 1], a
        threshold below ``m``, a running task that is not one, negative step counts."""
        known = {f"{kind}.{name}" for kind in ("values", "reach", "threshold", "pending") for name in self.nodes}
        known |= {"stack", "stack.depths", "runs.start", "runs.progress", "steps"}  # what state_dict writes besides model.* and smdp.*
        for key in state:
            if key not in known and not key.startswith(("model.", "smdp.")):
                raise ValueError(f"{key}: not part of a {self.hierarchy.root} CSRL state (saved with another hierarchy or algorithm)")
        for name in self.nodes:
            for key, low, high in ((f"values.{name}", None, None), (f"reach.{name}", 0.0, 1.0)):
                if key in state:
                    check_saved(key, state[key].numpy(), low, high)
            if f"threshold.{name}" in state:
                check_saved(f"threshold.{name}", state[f"threshold.{name}"].numpy(), self.model.m, integer=True)
        check_saved("stack", state["stack"].numpy(), 0, len(self._stack_names()) - 1, integer=True)
        if "stack.depths" in state:
            depths = check_saved("stack.depths", state["stack.depths"].numpy(), 0, integer=True)
            if depths.ndim != 1 or depths.size == 0 or int(depths.sum()) != state["stack"].numel():
                raise ValueError(f"stack.depths: {depths.tolist()} does not split the {state['stack'].numel()} running tasks saved in 'stack'")
        check_saved("steps", state["steps"].numpy(), 0, integer=True)
        if "runs.progress" in state:
            progress = check_saved("runs.progress", state["runs.progress"].numpy())
            start = check_saved("runs.start", state["runs.start"].numpy(), 0, integer=True)
            running, F = state["stack"].numel(), len(self.hierarchy.features)
            if progress.shape != (running, 3) or start.shape != (running, F):
                raise ValueError(
                    f"runs.progress and runs.start have shapes {progress.shape} and {start.shape}, expected "
                    f"{(running, 3)} and {(running, F)} for the {running} running tasks saved in 'stack'"
                )
        for name, node in self.nodes.items():  # what the nodes restore: their arrays' shapes, pending rows inside them
            for kind, array in (("values", node.values), ("reach", node.reach)):
                if f"{kind}.{name}" in state and tuple(state[f"{kind}.{name}"].shape) != array.shape:
                    raise ValueError(f"saved {kind} of node {name!r} have shape {tuple(state[f'{kind}.{name}'].shape)}, expected {array.shape}")
            if f"pending.{name}" in state:
                pending = check_saved(f"pending.{name}", state[f"pending.{name}"].numpy(), 0, integer=True)
                if pending.ndim != 2 or pending.shape[1] != 2:
                    raise ValueError(f"pending.{name} has shape {pending.shape}, expected (rows, 2): (local action, state) pairs")
                if pending.size and (pending[:, 0].max() >= len(node.actions) or pending[:, 1].max() >= node.n_states):
                    raise ValueError(f"pending.{name}: a row outside the node's {len(node.actions)} actions and {node.n_states} states")
        for parent, selection in self.selections.items():
            arrays = self._smdp_arrays(state, parent)
            if arrays and hasattr(selection, "check_arrays"):
                selection.check_arrays(arrays)

    @staticmethod
    def _smdp_arrays(state: dict[str, Any], parent: str) -> dict[str, np.ndarray]:
        """A parent's saved SMDP-RMAX executions (``smdp.<parent>.*``) by name."""
        prefix = f"smdp.{parent}."
        return {k[len(prefix):]: v.numpy() for k, v in state.items() if k.startswith(prefix)}

    def _stack_names(self) -> list[str]:
        return ["root", *[n.name for n in self.hierarchy.nodes]]

    def load_state_dict(self, state: dict[str, Any], strict: bool = True) -> None:
        """Restore what :meth:`state_dict` saved (``strict``: refuse a state saved with another hierarchy)."""
        expected = {f"values.{name}" for name in self.nodes}
        missing = expected - set(state)
        if strict and missing:
            raise ValueError(f"the saved CSRL state lacks {sorted(missing)}: it was saved with another hierarchy")
        self._check_state(state)
        arrays = {k[len("model.") :]: v.numpy() for k, v in state.items() if k.startswith("model.")}
        self.model.load_state_dict(arrays)
        for name, node in self.nodes.items():
            node.m_local = int(state.get(f"threshold.{name}", th.tensor(node.m_local)))
            self.model.max_threshold = max(self.model.max_threshold, node.m_local)
            node.rebuild()
            node.values[:] = state[f"values.{name}"].numpy()  # its shape checked above
            if f"reach.{name}" in state:  # saved before goal-directed ties: rebuild's values stand
                node.reach[:] = state[f"reach.{name}"].numpy()
            if f"pending.{name}" in state:
                node.mark_pending(state[f"pending.{name}"].numpy())
        self._loads += 1
        names = self._stack_names()
        stack = [names[i] for i in state["stack"].tolist()]
        if "runs.start" in state:
            runs = [TaskRun(tuple(s), p[0], p[1], int(p[2])) for s, p in zip(state["runs.start"].tolist(), state["runs.progress"].tolist())]
        else:
            runs = [TaskRun(()) for _ in stack]
        depths = state["stack.depths"].tolist() if "stack.depths" in state else [len(stack)]  # saved before n_envs: one env
        self.executions, at = [], 0
        for depth in depths:
            self.executions.append(Execution(stack[at:at + depth], runs[at:at + depth]))
            at += depth
        for parent, selection in self.selections.items():
            arrays = self._smdp_arrays(state, parent)
            if arrays and hasattr(selection, "load_arrays"):
                selection.load_arrays(arrays, checked=True)
        self.steps = int(state["steps"])
