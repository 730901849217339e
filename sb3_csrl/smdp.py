"""ConstructSMDP (Algorithm 2): task selection as an SMDP whose parameters come from simulation.

For a parent node (the root, or a composite task such as one room of the household), the
SMDP's states are the states reachable from the current one by running child tasks, its
actions are the child tasks applicable in each state, and its parameters are the outcomes
of simulating each child's policy on the learned root model (:func:`simulate_task`). A
child that is itself composite is simulated by following its own SMDP policy over its
children, so the construction is recursive (Multi-CSRL: a CSRL instance is one action of
its parent). A failed simulation makes the pair fictitious (``R = R_max``, ``P(s|s) = 1``:
worth ``v_max``), so the agent goes and executes that task to explore it.

Outcomes are cached per (state, child): failed ones are redone when a pair becomes known,
all of them every ``smdp_refresh`` real steps (stochastic counts re-weight known
distributions at every step); the cache is bounded by ``max_cache`` entries.
"""

from __future__ import annotations

import zlib
from collections import deque
from typing import TYPE_CHECKING

import numpy as np

from sb3_csrl.hierarchy import Task, condition_mask
from sb3_csrl.simulation import TaskOutcome, simulate_task

if TYPE_CHECKING:
    from sb3_csrl.execution import CSRLCore


VISIT_FACTOR = 20
"""A construction visits at most this many times ``max_smdp_states`` states."""


class TaskSelection:
    """The task-selection SMDP of one parent node.

    :param core: the learner (model, node models, parameters, random generator)
    :param parent: the parent node's name (``"root"`` or a composite task)
    """

    def __init__(self, core: CSRLCore, parent: str) -> None:
        self.core = core
        h = core.hierarchy
        self.parent = parent
        self.level = 0 if parent == "root" else 1 + [n.name for n in h.nodes].index(parent)
        self.children: list[Task] = [h.node(c) for c in (h.root if parent == "root" else h.node(parent).children) if isinstance(h.node(c), Task)]
        self.names = [c.name for c in self.children]
        self.goal = h.goal if parent == "root" else h.node(parent).goal
        self._cache: dict[tuple[tuple[int, ...], int], TaskOutcome] = {}
        self._masks: dict[tuple[int, ...], tuple[np.ndarray, bool]] = {}  # state -> (applicable, finished)
        self._values: dict[tuple[int, ...], float] = {}  # the SMDP's values, kept across calls
        self._failed: set[tuple[tuple[int, ...], int]] = set()  # cached failures, redone when a pair becomes known
        self._period, self._reweights, self._raises, self._structure = -1, -1, 0, -1
        self.constructions = 0
        self.simulations = 0

    # -- applicability ----------------------------------------------------------------------

    def applicable(self, states: np.ndarray) -> np.ndarray:
        """Mask [N, n_children]: the child's input set holds and its goal does not."""
        return self.core.hierarchy.can_start(self.children, states)

    def finished(self, states: np.ndarray) -> np.ndarray:
        """Mask [N]: the parent's goal holds (its SMDP ends there)."""
        if self.goal is None:
            return np.zeros(states.shape[0], dtype=bool)
        return condition_mask(self.goal, self.core.hierarchy.columns(states), states.shape[0])

    def masks(self, state: tuple[int, ...]) -> tuple[np.ndarray, bool]:
        """(applicable children, parent goal holds) at one state; the conditions never change,
        so this is cached (bounded like the simulations)."""
        hit = self._masks.get(state)
        if hit is None:
            if len(self._masks) > self.core.max_cache:
                self._masks.clear()
            arr = np.asarray([state], dtype=np.int64)
            hit = self._masks[state] = (self.applicable(arr)[0], bool(self.finished(arr)[0]))
        return hit

    # -- outcomes (Algorithm 3, with recursion for composite children) -------------------------

    def _check_cache(self) -> None:
        """Drop what a model change can affect (Algorithm 2's parameters are re-simulated).

        A pair becoming known can only turn an optimistic value into a real one, so a
        simulation that succeeded (its path used known pairs only, and no optimistic detour
        was preferred on it) stays valid; only failed simulations are redone. Everything is
        redone every ``smdp_refresh`` steps if known distributions were re-weighted since
        (stochastic domains) and when a task's threshold was raised.
        """
        core = self.core
        period = core.steps // core.smdp_refresh
        stale = period != self._period and core.model.reweights != self._reweights  # stochastic drift
        if stale or core.threshold_raises != self._raises or len(self._cache) > core.max_cache:
            self._cache.clear()
            self._failed.clear()
            self._values.clear()
            self._period, self._reweights, self._raises = period, core.model.reweights, core.threshold_raises
            self._structure = core.model.structure_version
        elif core.model.structure_version != self._structure:
            for key in self._failed:
                self._cache.pop(key, None)
            self._failed.clear()
            self._structure = core.model.structure_version

    def outcome(self, state: tuple[int, ...], i: int) -> TaskOutcome:
        """Simulated outcome of running child ``i`` from ``state`` (cached)."""
        self._check_cache()
        hit = self._cache.get((state, i))
        if hit is not None:
            return hit
        core = self.core
        child = self.children[i]
        # The rollouts' seed is a function of what is simulated and of the learning history,
        # not a draw from the generator: a cache hit then consumes nothing, so a loaded model
        # (whose cache starts empty) simulates exactly like the original.
        key = np.array([*state, i, self.level, core.model.version, core.base_seed], dtype=np.int64)
        seed = zlib.crc32(key.tobytes()) & 0x7FFFFFFF
        if child.name in core.nodes:
            result = simulate_task(
                core.packed, core.nodes[child.name], np.asarray(state), core.num_sim, core.num_steps,
                core.gamma, seed, core.learned_termination,
            )
        else:
            result = core.selections[child.name].simulate(state, seed)
        self._cache[(state, i)] = result
        if not result.success:
            self._failed.add((state, i))
        self.simulations += 1
        return result

    def simulate(self, state: tuple[int, ...], seed: int) -> TaskOutcome:
        """Roll out this node's own SMDP policy (a composite child at the level above)."""
        core = self.core
        rng = np.random.default_rng(seed)
        n_sim = core.num_sim
        F = len(state)
        out_states = np.zeros((n_sim, F), dtype=np.int64)
        out_dur = np.zeros(n_sim, dtype=np.int64)
        out_ret = np.zeros(n_sim)
        out_ended = np.zeros(n_sim, dtype=bool)
        deterministic = True
        policy: dict[tuple[int, ...], int] = {}
        for n in range(n_sim):
            s, ret, disc, steps, ended = state, 0.0, 1.0, 0, False
            while not (ended or self.masks(s)[1]):
                if s not in policy:
                    if not self.masks(s)[0].any():
                        break  # no child can start: the composite task ends here
                    policy.update(self.policy_from(s))
                i = policy.get(s)
                if i is None:
                    break  # no child can start: the composite task ends here
                result = self.outcome(s, i)
                if not result.success:
                    return TaskOutcome(success=False)
                k = int(rng.integers(len(result.returns))) if len(result.returns) > 1 else 0
                deterministic &= len(result.returns) == 1
                ret += disc * result.returns[k]
                disc *= core.gamma ** int(result.durations[k])
                steps += int(result.durations[k])
                ended = bool(result.ended[k])
                s = tuple(result.states[k].tolist())
                if steps > core.num_steps:
                    return TaskOutcome(success=False)
            if steps == 0 and not ended:
                return TaskOutcome(success=False)  # nothing to do: not a meaningful option here
            out_states[n], out_dur[n], out_ret[n], out_ended[n] = s, steps, ret, ended
            if deterministic:
                n_sim = 1
                break
        return TaskOutcome(True, out_states[:n_sim], out_dur[:n_sim], out_ret[:n_sim], out_ended[:n_sim])

    # -- the SMDP (Algorithm 2) and its solution ------------------------------------------------

    def construct(self, state: tuple[int, ...]) -> tuple[dict[tuple[int, ...], int], list]:
        """Breadth-first over the states the children's outcomes reach (Algorithm 2).

        A state whose outcomes are all cached costs no simulation ("if s is new": the SMDP
        persists across calls); at most ``max_smdp_states`` states are newly simulated per
        call and ``VISIT_FACTOR`` times as many visited. States left unexpanded form the
        frontier, valued by what an earlier solution found for them (0 if none).
        Returns the state index and, per state, the list of (child, outcome) pairs (empty
        at the frontier and where the SMDP ends).
        """
        self.constructions += 1
        self._check_cache()
        core = self.core
        index: dict[tuple[int, ...], int] = {state: 0}
        options: list[list[tuple[int, TaskOutcome]]] = []
        self._frontier: list[int] = []
        queue = deque([state])
        new_states = 0
        while queue:
            s = queue.popleft()
            applicable, finished = self.masks(s)
            children = np.flatnonzero(applicable).tolist()
            opts: list[tuple[int, TaskOutcome]] = []
            if not finished and children:
                known = all((s, i) in self._cache for i in children)
                if len(index) > VISIT_FACTOR * core.max_smdp_states or (not known and new_states >= core.max_smdp_states):
                    self._frontier.append(len(options))
                else:
                    new_states += not known
                    for i in children:
                        result = self.outcome(s, i)
                        opts.append((i, result))
                        if result.success:
                            for s2, ended in zip(map(tuple, result.states.tolist()), result.ended.tolist()):
                                if not ended and s2 not in index:
                                    index[s2] = len(index)
                                    queue.append(s2)
            options.append(opts)
        return index, options

    def solve(self, index: dict, options: list) -> np.ndarray:
        """SMDP value iteration: Q(s, i) = R(s, i) + E[gamma^tau V(s')]; failed pairs are worth v_max."""
        core = self.core
        n = len(index)
        row_state, row_const, failed, edge_row, edge_target, edge_weight = [], [], [], [], [], []
        for s_idx, opts in enumerate(options):
            for i, result in opts:
                r = len(row_state)
                row_state.append(s_idx)
                failed.append(not result.success)
                if not result.success:
                    row_const.append(core.v_max)
                    continue
                mean, targets, weights = result.backup_terms(core.gamma)
                row_const.append(mean)
                edge_row.extend([r] * len(targets))
                edge_target.extend(index[t] for t in targets)
                edge_weight.extend(weights.tolist())
        order = list(index)
        fixed = np.zeros(n, dtype=bool)  # frontier states keep the value an earlier solution gave them
        values = np.zeros(n)
        for f in getattr(self, "_frontier", []):
            fixed[f] = True
            values[f] = self._values.get(order[f], 0.0)
        for k, st in enumerate(order):
            if not fixed[k] and st in self._values:
                values[k] = self._values[st]  # warm start
        if not row_state:
            return values
        row_state = np.asarray(row_state)
        row_const = np.asarray(row_const)
        edge_row, edge_target, edge_weight = np.asarray(edge_row, dtype=np.int64), np.asarray(edge_target, dtype=np.int64), np.asarray(edge_weight)
        failed = np.asarray(failed)
        for _ in range(10_000):
            q = row_const + np.bincount(edge_row, weights=edge_weight * values[edge_target], minlength=len(row_state))
            q[failed] = core.v_max
            new = np.full(n, -np.inf)
            np.maximum.at(new, row_state, q)
            new[~np.isfinite(new)] = 0.0  # no applicable child: the SMDP ends there
            new[fixed] = values[fixed]
            if np.max(np.abs(new - values)) < core.tol:
                values = new
                break
            values = new
        self._q = (row_state, q)
        if len(self._values) > self.core.max_cache:
            self._values.clear()
        for k, st in enumerate(order):
            if not fixed[k]:
                self._values[st] = float(values[k])
        return values

    def policy_from(self, state: tuple[int, ...]) -> dict[tuple[int, ...], int]:
        """Greedy child in every state of the SMDP constructed from ``state``."""
        index, options = self.construct(state)
        self.solve(index, options)
        row_state, q = self._q
        policy = {}
        order = list(index)
        for s_idx in np.unique(row_state).tolist():
            rows = np.flatnonzero(row_state == s_idx)
            children = [i for i, _ in options[s_idx]]
            best = q[rows].max()
            policy[order[s_idx]] = children[int(np.flatnonzero(q[rows] >= best - 1e-9)[0])]
        return policy

    def best_child(self, state: tuple[int, ...]) -> int | None:
        """Index of the child to run from ``state``: a unique applicable child directly,
        otherwise the greedy action of the SMDP constructed from ``state``."""
        candidates = np.flatnonzero(self.masks(state)[0])
        if len(candidates) == 0:
            return None
        if len(candidates) == 1:
            return int(candidates[0])
        index, options = self.construct(state)
        self.solve(index, options)
        row_state, q = self._q
        rows = np.flatnonzero(row_state == 0)
        children = [i for i, _ in options[0]]
        best = q[rows].max()
        return children[int(np.flatnonzero(q[rows] >= best - 1e-9)[0])]

    def choose(self, state: tuple[int, ...]) -> str | None:
        """The child task to run next from the real ``state`` (``None``: none can start)."""
        if self.core.task_selection == "random":
            candidates = np.flatnonzero(self.masks(state)[0])
            return None if len(candidates) == 0 else self.names[int(self.core.rng.choice(candidates))]
        i = self.best_child(state)
        return None if i is None else self.names[i]
