"""Hierarchical execution: which task runs, and the learner state CSRL saves.

Algorithm 1, lines 18-24: when no task is running or the current task reached its goal, a
new task is selected; the selected task's model is (re)solved and its greedy policy acts.

Task selection here is by input sets (:class:`InputSetSelection`): the root's tasks whose
input set holds and whose goal does not. This is exact for hierarchies where the input
sets determine the next task (pickup and place: Get while the object is not held, then
Put). The task-selection SMDP built by simulation (Algorithms 2 and 3) plugs in as another
selector with the same ``select``/``select_many`` interface.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch as th

from sb3_csrl.hierarchy import Hierarchy, condition_mask
from sb3_csrl.model import FactoredModel, NodeModel


class InputSetSelection:
    """Select the one root task whose input set holds and whose goal does not."""

    def __init__(self, hierarchy: Hierarchy) -> None:
        self.hierarchy = hierarchy
        self.tasks = [hierarchy.node(name) for name in hierarchy.root]

    def _applicable(self, states: np.ndarray) -> np.ndarray:
        """Mask [N, n_tasks] of the tasks that may start in each state."""
        names = self.hierarchy.feature_names
        columns = {name: states[:, i] for i, name in enumerate(names)}
        n = states.shape[0]
        return np.stack(
            [condition_mask(t.input, columns, n) & ~condition_mask(t.goal, columns, n) for t in self.tasks], axis=1
        )

    def select_many(self, states: np.ndarray) -> np.ndarray:
        """Index (into ``hierarchy.root``) of the task to run in each state [N, n_features]."""
        applicable = self._applicable(states)
        count = applicable.sum(axis=1)
        if np.any(count != 1):
            i = int(np.flatnonzero(count != 1)[0])
            state = dict(zip(self.hierarchy.feature_names, states[i].tolist()))
            which = [t.name for t, ok in zip(self.tasks, applicable[i]) if ok]
            if not which:
                raise ValueError(
                    f"no root task can start in state {state}: every task's input set excludes it or its goal "
                    f"already holds; the input sets of {self.hierarchy.root} must cover the states the agent visits"
                )
            raise ValueError(
                f"tasks {which} can all start in state {state}; selection by input sets needs exactly one "
                f"(make the input sets disjoint)"
            )
        return np.argmax(applicable, axis=1)

    def select(self, state: Sequence[int]) -> str:
        return self.hierarchy.root[int(self.select_many(np.asarray([state], dtype=np.int64))[0])]


class CSRLCore:
    """Everything CSRL learns: the factored counts, the node models and the running task.

    :param hierarchy: the task hierarchy
    :param m: exploration threshold (visits before a parent-action pair is known)
    :param gamma: discount factor
    :param r_max: largest one-step reward (R-MAX optimism: unknown pairs are worth
        ``r_max / (1 - gamma)``)
    :param planning: ``"hierarchical"`` plans each root task over its own features
        (Theorem 1); ``"global"`` plans over all components (the paper's improved Factored
        R-MAX), with termination learned from the environment
    """

    def __init__(self, hierarchy: Hierarchy, m: int, gamma: float, r_max: float, planning: str = "hierarchical", tol: float = 1e-10) -> None:
        if planning not in ("hierarchical", "global"):
            raise ValueError(f"planning must be 'hierarchical' or 'global', got {planning!r}")
        self.hierarchy = hierarchy
        self.planning = planning
        self.model = FactoredModel(hierarchy, m)
        v_max = r_max / (1.0 - gamma)
        names = ["root"] if planning == "global" else list(hierarchy.root)
        self.nodes = {name: NodeModel(self.model, name, gamma, v_max, tol) for name in names}
        self.selector = None if planning == "global" else InputSetSelection(hierarchy)
        self.current: str | None = None

    # -- acting and learning -----------------------------------------------------------------

    def act(self, state: Sequence[int]) -> int:
        """Action for the real current state (selects a task first if none is running)."""
        if self.selector is None:
            return self.nodes["root"].act(state)
        if self.current is None:
            self.current = self.selector.select(state)
        return self.nodes[self.current].act(state)

    def observe(self, state: Sequence[int], action: int, reward: float, next_state: Sequence[int], terminated: bool, episode_end: bool) -> None:
        """Learn from one real transition and end the task if its goal was reached."""
        self.model.observe(state, action, reward, next_state, terminated)
        if episode_end or (self.current is not None and self.nodes[self.current].is_terminal(next_state)):
            self.current = None

    def greedy_actions(self, states: np.ndarray) -> np.ndarray:
        """Greedy actions for feature vectors [N, n_features], each in its own selected task."""
        if self.selector is None:
            return self.nodes["root"].greedy_actions(states)
        task = self.selector.select_many(states)
        actions = np.empty(states.shape[0], dtype=np.int64)
        for i, name in enumerate(self.hierarchy.root):
            rows = task == i
            if rows.any():
                actions[rows] = self.nodes[name].greedy_actions(states[rows])
        return actions

    def flush(self) -> None:
        """Plan every node that has pending model changes."""
        for node in self.nodes.values():
            node.plan()

    # -- figures for the logger ----------------------------------------------------------------

    def stats(self) -> dict[str, float]:
        return {
            "known_fraction": self.model.known_fraction(),
            "replans": float(sum(n.replans for n in self.nodes.values())),
            "backups": float(sum(n.backups for n in self.nodes.values())),
            "planning_time": float(sum(n.planning_time for n in self.nodes.values())),
        }

    # -- persistence (SB3 saves objects with state_dict / load_state_dict) -----------------------

    def state_dict(self) -> dict[str, th.Tensor]:
        """Counts and values as tensors; the values make loaded predictions identical."""
        self.flush()
        out = {f"model.{k}": th.from_numpy(np.ascontiguousarray(v)) for k, v in self.model.state_dict().items()}
        for name, node in self.nodes.items():
            out[f"values.{name}"] = th.from_numpy(node.values.copy())
        out["current"] = th.tensor(-1 if self.current is None else list(self.nodes).index(self.current))
        return out

    def load_state_dict(self, state: dict[str, Any], strict: bool = True) -> None:
        expected = {f"values.{name}" for name in self.nodes}
        missing = expected - set(state)
        if strict and missing:
            raise ValueError(f"the saved CSRL state lacks {sorted(missing)}: it was saved with another hierarchy")
        arrays = {k[len("model.") :]: v.numpy() for k, v in state.items() if k.startswith("model.")}
        self.model.load_state_dict(arrays)
        for name, node in self.nodes.items():
            node.rebuild()
            saved = state[f"values.{name}"].numpy()
            if saved.shape != node.values.shape:
                raise ValueError(f"saved values of node {name!r} have shape {saved.shape}, expected {node.values.shape}")
            node.values[:] = saved
        current = int(state["current"])
        self.current = None if current < 0 else list(self.nodes)[current]
