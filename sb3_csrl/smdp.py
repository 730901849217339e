"""ConstructSMDP (Algorithm 2): task selection as an SMDP whose parameters come from simulation.

For a parent node (the root, or a composite task such as one room of the household), the
SMDP's states are the states reachable from the current one by running child tasks, its
actions are the child tasks applicable in each state, and its parameters are the outcomes
of simulating each child's policy on the learned root model (:func:`simulate_task`). A
child that is itself composite is simulated by following its own SMDP policy over its
children, so the construction is recursive (Multi-CSRL: a CSRL instance is one action of
its parent). A failed simulation makes the pair fictitious (``R = R_max``, ``P(s|s) = 1``:
worth ``v_max``), so the agent goes and executes that task to explore it.

Outcomes are cached per (state, child), or per value of the child's own features when its
rollouts cannot change any other feature (:meth:`TaskSelection.projection`): failed ones are
redone when a pair becomes known, all of them every ``smdp_refresh`` real steps (stochastic
counts re-weight known distributions at every step); the cache is bounded by ``max_cache``
entries. A complete solved SMDP is reused while no cached outcome was dropped.

:class:`ExecutedTaskSelection` is the SMDP-RMAX baseline: the same SMDP, its parameters
learned from real executions of the children instead of simulated.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass, field
from collections.abc import Callable
from typing import Any, NamedTuple, Protocol

import numpy as np

from sb3_csrl.conditions import pseudo_reward_values
from sb3_csrl.hierarchy import Hierarchy, Task, condition_mask
from sb3_csrl.model import FactoredModel, NodeModel, check_saved
from sb3_csrl.planning import goal_slacks
from sb3_csrl.simulation import PackedRootModel, TaskOutcome, simulate_task

_NO_WEIGHTS = np.zeros(0)
_UNKNOWN = TaskOutcome(success=False)


class Learner(Protocol):
    """What task selection reads of the learner it serves (:class:`sb3_csrl.execution.CSRLCore`):
    its model and settings, never written here except through its own caches."""

    hierarchy: Hierarchy
    model: FactoredModel
    nodes: dict[str, NodeModel]
    packed: PackedRootModel
    selections: dict[str, TaskSelection]
    rng: np.random.Generator
    gamma: float
    v_max: float
    tol: float
    steps: int
    threshold_raises: int
    num_sim: int
    num_steps: int
    smdp_refresh: int
    max_smdp_states: int
    max_cache: int
    base_seed: int
    learned_termination: bool
    task_selection: str
    task_order: Any
    smdp_m: int
    goal_directed: bool
    reach_unknown: float


VISIT_FACTOR = 200
"""A construction visits at most this many times ``max_smdp_states`` states (simulated or
cached): enough for the full SMDP where outcomes are cached per projected state (the README
gives the sizes met on the benchmarks)."""


class SMDP:
    """A constructed task-selection SMDP: states (``index``), one row per (state, child)
    with its mean return, sparse edges (row -> next state, weight ``E[gamma^tau]``), and
    the frontier (states left unexpanded). Rows are grouped by state, in state order."""

    def __init__(self, start: tuple[int, ...]) -> None:
        self.index: dict[tuple[int, ...], int] = {start: 0}
        self.row_state: list[int] = []
        self.row_child: list[int] = []
        self.row_failed: list[bool] = []
        self.row_const: list[float] = []
        self.edge_row: list[int] = []
        self.edge_target: list[int] = []
        self.edge_weight: list[float] = []
        self.frontier: list[int] = []
        self.q = np.zeros(0)  # per row, set by TaskSelection.solve
        self.top = np.zeros(0, dtype=bool)  # per row: a greedy choice of its state (set by solve)

    def greedy_at(self, s_idx: int) -> int | None:
        """The greedy child at state ``s_idx`` (first best on ties; goal-directed ties: see
        :meth:`TaskSelection.solve`)."""
        row_state = np.asarray(self.row_state)
        rows = np.flatnonzero((row_state == s_idx) & self.top)
        if len(rows) == 0:
            return None
        return self.row_child[int(rows[0])]

    def greedy(self) -> dict[int, int]:
        """State index -> greedy child, for every expanded state."""
        policy: dict[int, int] = {}
        for row in np.flatnonzero(self.top).tolist():
            policy.setdefault(self.row_state[row], self.row_child[row])
        return policy


class OutcomeCache:
    """The learner's simulated outcomes, keyed by ((projected) state, child), and which failed."""

    def __init__(self) -> None:
        self.entries: dict[tuple[tuple[int, ...], int], TaskOutcome] = {}
        self.failed: set[tuple[tuple[int, ...], int]] = set()  # redone when a pair becomes known

    def __len__(self) -> int:
        return len(self.entries)

    def get(self, key: tuple[tuple[int, ...], int]) -> TaskOutcome | None:
        """The cached outcome of a key, or ``None``."""
        return self.entries.get(key)

    def put(self, key: tuple[tuple[int, ...], int], result: TaskOutcome) -> None:
        """Cache an outcome (a failed one is remembered as such, to be redone)."""
        self.entries[key] = result
        if not result.success:
            self.failed.add(key)

    def clear(self) -> None:
        """Forget every outcome."""
        self.entries.clear()
        self.failed.clear()

    def drop_failed(self) -> bool:
        """Forget the failed outcomes; True if there were any."""
        dropped = bool(self.failed)
        for key in self.failed:
            self.entries.pop(key, None)
        self.failed.clear()
        return dropped


class QueryOutcomes:
    """The query path's outcomes: the learner's, read as its next cache check will leave them
    (``pending``, see :meth:`TaskSelection._pending`), and the query's own simulations beside
    them. Nothing is written to the learner's cache."""

    def __init__(self, learner: OutcomeCache, pending: str | None) -> None:
        self.learner = learner
        self.pending = pending
        self.entries: dict[tuple[tuple[int, ...], int], TaskOutcome] = {}

    def get(self, key: tuple[tuple[int, ...], int]) -> TaskOutcome | None:
        """The query's own outcome of a key, else the learner's where its next check keeps it."""
        hit = self.entries.get(key)
        if hit is None and self.pending != "all":
            hit = self.learner.get(key)
            if hit is not None and self.pending == "failed" and key in self.learner.failed:
                return None
        return hit

    def put(self, key: tuple[tuple[int, ...], int], result: TaskOutcome) -> None:
        """Keep an outcome the query simulated (never in the learner's cache)."""
        self.entries[key] = result


@dataclass
class SolvedSMDP:
    """A solved SMDP and the stamp of the cached outcomes it was built from (see
    :meth:`TaskSelection._stamp`): reused while the stamp holds."""

    stamp: tuple[int, ...]
    smdp: SMDP


@dataclass
class QueryCache:
    """The query path's own outcomes and solved SMDPs (by start state), valid for ``key``
    (see :meth:`TaskSelection._query_key`)."""

    key: tuple
    outcomes: QueryOutcomes
    solved: dict[tuple[int, ...], SMDP] = field(default_factory=dict)


@dataclass(frozen=True)
class CacheStamp:
    """What the cached outcomes were last checked against (see :meth:`TaskSelection._pending`)."""

    period: int = -1  # core.steps // smdp_refresh
    reweights: int = -1  # model.reweights: known distributions re-weighted
    raises: int = 0  # core.threshold_raises
    structure: int = -1  # model.structure_version: pairs that became known
    parents: int = 0  # model.sources_version: a factor switched parent subsets (parent learning)


class TaskSelection:
    """The task-selection SMDP of one parent node.

    The learner's path (:meth:`choose`) caches outcomes, keeps the SMDP's values across
    calls and reuses its last solution; the query path (:meth:`query_choice`, for
    ``predict``) reads all of that and writes none of it: its own simulations go to a
    separate :class:`QueryOutcomes`, so queries never change what is learned. Both share
    the memos of pure functions (applicability masks, projections), whose entries do not
    depend on who computed them.

    :param core: the learner (model, node models, parameters, random generator)
    :param parent: the parent node's name (``"root"`` or a composite task)
    """

    def __init__(self, core: Learner, parent: str) -> None:
        self.core = core
        h = core.hierarchy
        self.parent = parent
        self.level = 0 if parent == "root" else 1 + [n.name for n in h.nodes].index(parent)
        self.children: list[Task] = [h.node(c) for c in (h.root if parent == "root" else h.node(parent).children) if isinstance(h.node(c), Task)]
        self.names = [c.name for c in self.children]
        self.goal = h.goal if parent == "root" else h.node(parent).goal
        self._outcomes = OutcomeCache()
        self._masks: dict[tuple[int, ...], tuple[np.ndarray, bool]] = {}  # state -> (applicable, finished)
        self._values: dict[tuple[int, ...], float] = {}  # the SMDP's values, kept across calls
        self._reach: dict[tuple[int, ...], float] = {}  # and their reach of the parent's goal
        # goal-directed ties (sb3_csrl.planning) where the parent has a goal to reach
        self.goal_directed = bool(core.goal_directed and self.goal is not None)
        self.slack, self.reach_slack = goal_slacks(core.tol, core.gamma) if self.goal_directed else (1e-9, 1e-9)
        self.pseudo_reward = None if parent == "root" else h.node(parent).pseudo_reward
        self._stamp_checked = CacheStamp()
        self._epoch = 0  # bumped whenever cached outcomes are dropped
        self._features = [np.array(h.node_features(c.name), dtype=np.int64) for c in self.children]
        self._outside: dict[int, np.ndarray] = {}  # child -> factor ids outside its features
        self._projections: tuple[int, dict[int, np.ndarray | None]] = (-1, {})  # per model version
        self._last: SolvedSMDP | None = None  # the learner's last solved SMDP
        self._query: QueryCache | None = None  # the query path's outcomes and SMDPs
        self.constructions = 0
        self.simulations = 0
        self.query_simulations = 0  # the query path's, apart (never in the learner's figures)

    # -- applicability ----------------------------------------------------------------------

    def applicable(self, states: np.ndarray) -> np.ndarray:
        """Mask [N, n_children]: the child can start (see :meth:`Hierarchy.can_start`)."""
        return self.core.hierarchy.can_start(self.children, states)

    def finished(self, states: np.ndarray) -> np.ndarray:
        """Mask [N]: the parent's goal holds (its SMDP ends there)."""
        if self.goal is None:
            return np.zeros(states.shape[0], dtype=bool)
        return condition_mask(self.goal, self.core.hierarchy.columns(states), states.shape[0])

    def masks(self, state: tuple[int, ...]) -> tuple[np.ndarray, bool]:
        """(applicable children, parent goal holds) at one state; the conditions never change,
        so this is memoized (bounded like the simulations)."""
        hit = self._masks.get(state)
        if hit is None:
            if len(self._masks) > self.core.max_cache:
                self._masks.clear()
            arr = np.asarray([state], dtype=np.int64)
            hit = self._masks[state] = (self.applicable(arr)[0], bool(self.finished(arr)[0]))
        return hit

    # -- outcomes (Algorithm 3, with recursion for composite children) -------------------------

    def _pending(self) -> tuple[str | None, CacheStamp]:
        """What the learner's next cache check drops, without dropping it: ``"all"``, the
        ``"failed"`` outcomes or nothing (``None``), and the stamp it checks against then.
        Algorithm 2 simulates only states that are new; these rules say when a cached
        outcome is no longer the one a new simulation would give.

        A pair becoming known can only turn an optimistic value into a real one, so a
        simulation that succeeded (its path used known pairs only, and no optimistic detour
        was preferred on it) stays valid; only failed simulations are redone. Everything is
        redone every ``smdp_refresh`` steps if known distributions were re-weighted since
        (stochastic domains), when a task's threshold was raised and when a factor switched
        to another parent subset (an accepted subset refuted: known pairs can become unknown).
        """
        core, last = self.core, self._stamp_checked
        model = core.model
        now = CacheStamp(core.steps // core.smdp_refresh, model.reweights, core.threshold_raises, model.structure_version, model.sources_version)
        stale = now.period != last.period and now.reweights != last.reweights  # stochastic drift
        if stale or now.raises != last.raises or now.parents != last.parents or len(self._outcomes) > core.max_cache:
            return "all", now
        if now.structure != last.structure:
            return "failed", CacheStamp(last.period, last.reweights, last.raises, now.structure, last.parents)
        return None, last

    def _check_cache(self) -> None:
        """The learner's cache check: drop what a model change can affect (Algorithm 2's
        parameters are re-simulated), see :meth:`_pending`."""
        pending, stamp = self._pending()
        if pending == "all":
            self._epoch += 1
            self._outcomes.clear()
            self._values.clear()
            self._reach.clear()
        elif pending == "failed":
            self._epoch += self._outcomes.drop_failed()
        self._stamp_checked = stamp

    def _store(self, query: bool) -> OutcomeCache | QueryOutcomes:
        """Where outcomes are read and written: the learner's cache, or the query's (renewed
        when the model or the learner's cache moved on)."""
        if not query:
            self._check_cache()
            return self._outcomes
        pending, _ = self._pending()
        key = self._query_key(pending)
        if self._query is None or self._query.key != key:
            self._query = QueryCache(key, QueryOutcomes(self._outcomes, pending))
        return self._query.outcomes

    def _query_key(self, pending: str | None) -> tuple:
        """What the query's own outcomes depend on: the model and the learner's cache."""
        return (self.core.model.version, self.core.threshold_raises, self._epoch, pending)

    def projection(self, i: int) -> np.ndarray | None:
        """Features the outcome of child ``i`` depends on, or ``None`` (all of them).

        A leaf task's policy, rewards, termination and in-task factors read its own features
        only (Theorem 1: parents lie inside ``F_i``). If moreover every component outside the
        task keeps its value under the task's actions (see
        :meth:`PackedRootModel.static_factors`), the outcome is a function of the projected
        state: one simulation serves every state with the same values of ``F_i`` (eight
        objects: a delivery's route does not depend on where the other objects are).
        Memoized per model version (a function of the model alone).
        """
        version = self.core.model.version
        if self._projections[0] != version:  # static factors change only with the model
            self._projections = (version, {})
        hit = self._projections[1].get(i, False)
        if hit is not False:
            return hit
        result = self._projections[1][i] = self._projection(i)
        return result

    def _projection(self, i: int) -> np.ndarray | None:
        node = self.core.nodes.get(self.children[i].name)
        if node is None:
            return None  # a composite child: its SMDP reads every feature
        static = self.core.packed.static_factors()
        outside = self._outside.get(i)
        if outside is None:
            packed = self.core.packed
            in_task = {c.index for c in node.components}
            outside = self._outside[i] = np.unique(
                [packed.factor_id[a, k] for a in node.actions.tolist() for k in range(packed.n_components) if k not in in_task]
            ).astype(np.int64)
        return self._features[i] if static[outside].all() else None

    def outcome(self, state: tuple[int, ...], i: int, query: bool = False) -> TaskOutcome:
        """Simulated outcome of running child ``i`` from ``state``, with full final states."""
        result, features = self._simulated(state, i, query)
        if features is None or not result.success:
            return result
        states = np.repeat(np.asarray([state], dtype=np.int64), len(result.returns), axis=0)
        states[:, features] = result.states
        return TaskOutcome(True, states, result.durations, result.returns, result.ended)

    def _key(self, state: tuple[int, ...], i: int) -> tuple[tuple[tuple[int, ...], int], np.ndarray | None]:
        """The cache key of (state, child ``i``) and the features it keeps (``None``: all)."""
        features = self.projection(i)
        return ((state if features is None else tuple(state[f] for f in features)), i), features

    def _simulated(self, state: tuple[int, ...], i: int, query: bool = False) -> tuple[TaskOutcome, np.ndarray | None]:
        """Simulated outcome of running child ``i`` from ``state`` (cached), and the
        features its states hold (``None``: all; else :meth:`projection`)."""
        store = self._store(query)
        key, features = self._key(state, i)
        hit = store.get(key)
        if hit is not None:
            return hit, features
        core = self.core
        child = self.children[i]
        # The rollouts' seed is a function of what is simulated and of the learning history,
        # not a draw from the generator: a cache hit then consumes nothing, so a loaded model
        # (whose cache starts empty) and a query simulate exactly like the learner.
        seed_key = np.array([*key[0], i, self.level, core.model.version, core.base_seed], dtype=np.int64)
        seed = zlib.crc32(seed_key.tobytes()) & 0x7FFFFFFF
        if child.name in core.nodes:
            node = core.nodes[child.name]
            if query:
                node = node.planned()
            else:
                node.plan()
            result = simulate_task(
                core.packed, node, np.asarray(state), num_sim=core.num_sim, num_steps=core.num_steps,
                gamma=core.gamma, seed=seed, learned_termination=core.learned_termination,
            )
            if features is not None and result.success:
                result.states = result.states[:, features]
        else:
            result = core.selections[child.name].simulate(state, seed, query)
        store.put(key, result)
        if query:
            self.query_simulations += 1
        else:
            self.simulations += 1
        return result, features

    def successors(self, state: tuple[int, ...], i: int, query: bool = False) -> tuple[TaskOutcome, float, list[tuple[int, ...]], np.ndarray]:
        """The outcome of child ``i`` from ``state`` and its SMDP backup terms with full
        next states: (outcome, mean return, non-final next states, their weights)."""
        result, features = self._simulated(state, i, query)
        if not result.success:
            return result, self.core.v_max, [], _NO_WEIGHTS
        mean, targets, weights = result.backup_terms(self.core.gamma)
        if features is not None:
            full = list(state)
            expanded = []
            for target in targets:
                for f, v in zip(features, target):
                    full[f] = v
                expanded.append(tuple(full))
            targets = expanded
        return result, mean, targets, weights

    def _full_state(self, state: tuple[int, ...], i: int, result: TaskOutcome, k: int) -> tuple[int, ...]:
        """Rollout ``k``'s final state as a full state."""
        values = result.states[k].tolist()
        if len(values) == len(state):
            return tuple(values)
        full = list(state)
        for f, v in zip(self._features[i], values):
            full[f] = v
        return tuple(full)

    def simulate(self, state: tuple[int, ...], seed: int, query: bool = False) -> TaskOutcome:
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
                    policy.update(self.policy_from(s, query))
                i = policy.get(s)
                if i is None:
                    break  # no child can start: the composite task ends here
                result, _ = self._simulated(s, i, query)
                if not result.success:
                    return TaskOutcome(success=False)
                k = int(rng.integers(len(result.returns))) if len(result.returns) > 1 else 0
                deterministic &= len(result.returns) == 1
                ret += disc * result.returns[k]
                disc *= core.gamma ** int(result.durations[k])
                steps += int(result.durations[k])
                ended = bool(result.ended[k])
                s = self._full_state(s, i, result, k)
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

    def _prefetch_masks(self, states: list[tuple[int, ...]]) -> list[tuple[np.ndarray, bool]]:
        """:meth:`masks` of many states, the missing ones computed in one vectorized call."""
        missing = [st for st in states if st not in self._masks]
        if missing:
            if len(self._masks) + len(missing) > self.core.max_cache:
                self._masks.clear()
                missing = list(dict.fromkeys(states))
            arr = np.asarray(missing, dtype=np.int64)
            for st, app, fin in zip(missing, self.applicable(arr), self.finished(arr).tolist()):
                self._masks[st] = (app, fin)
        return [self._masks[st] for st in states]

    def construct(self, state: tuple[int, ...], query: bool = False) -> SMDP:
        """Breadth-first over the states the children's outcomes reach (Algorithm 2).

        A state whose outcomes are all cached costs no simulation ("if s is new": the
        outcomes persist across calls); at most ``max_smdp_states`` states are newly
        simulated per call and ``VISIT_FACTOR`` times as many visited. States left
        unexpanded form the frontier, valued by what an earlier solution found for them
        (0 if none).
        """
        store = self._store(query)
        if not query:
            self.constructions += 1
        core = self.core
        smdp = SMDP(state)
        index = smdp.index
        simulations = (lambda: self.query_simulations) if query else (lambda: self.simulations)
        budget = simulations() + core.max_smdp_states
        limit = VISIT_FACTOR * core.max_smdp_states
        layer = [state]
        while layer:
            next_layer: list[tuple[int, ...]] = []
            for s, (applicable, finished) in zip(layer, self._prefetch_masks(layer)):
                if finished or not applicable.any():
                    continue  # the SMDP ends here (worth 0)
                children = np.flatnonzero(applicable).tolist()
                if len(index) > limit or (simulations() >= budget and not all(self._is_cached(store, s, i) for i in children)):
                    smdp.frontier.append(index[s])
                    continue
                s_idx = index[s]
                for i in children:
                    result, mean, targets, weights = self.successors(s, i, query)
                    row = len(smdp.row_state)
                    smdp.row_state.append(s_idx)
                    smdp.row_child.append(i)
                    smdp.row_failed.append(not result.success)
                    smdp.row_const.append(mean)
                    for t, w in zip(targets, weights.tolist()):
                        j = index.get(t)
                        if j is None:
                            j = index[t] = len(index)
                            next_layer.append(t)
                        smdp.edge_row.append(row)
                        smdp.edge_target.append(j)
                        smdp.edge_weight.append(w)
            layer = next_layer
        return smdp

    def _is_cached(self, store: OutcomeCache | QueryOutcomes, state: tuple[int, ...], i: int) -> bool:
        return store.get(self._key(state, i)[0]) is not None

    def is_cached(self, state: tuple[int, ...], i: int) -> bool:
        """The learner has the outcome of child ``i`` from ``state`` (no simulation needed)."""
        return self._is_cached(self._outcomes, state, i)

    def solve(self, smdp: SMDP, query: bool = False) -> np.ndarray:
        """SMDP value iteration: Q(s, i) = R(s, i) + E[gamma^tau V(s')]; failed pairs are worth
        v_max, states without rows (the SMDP ends there) 0 (the parent's pseudo-reward at its
        goal), frontier states keep the value an earlier solution gave them. Goal-directed
        ties as in :mod:`sb3_csrl.planning`: the reach of the parent's goal,
        ``E[gamma^tau reach(s')]`` (1 at the goal, 0 where the SMDP ends elsewhere or the episode
        ends), decides among the children within ``slack`` of the best Q. Sets ``smdp.q`` and
        ``smdp.top`` (the greedy rows) and returns the state values; the learner keeps them
        (and the reach) as the next solution's warm start, a query does not."""
        core = self.core
        order = list(smdp.index)
        n = len(order)
        values = np.zeros(n)
        reach = np.zeros(n)
        fixed = np.zeros(n, dtype=bool)
        fixed[smdp.frontier] = True
        for k, st in enumerate(order):
            v = self._values.get(st)
            if v is not None:
                values[k] = v  # warm start (and the frontier's value)
                reach[k] = self._reach.get(st, 0.0)
        row_state = np.asarray(smdp.row_state, dtype=np.int64)
        ends = ~fixed
        ends[row_state] = False
        values[ends] = 0.0  # no applicable child, or the parent's goal: the SMDP ends there
        reach[ends] = 0.0
        if self.goal_directed or self.pseudo_reward is not None:
            end_states = [order[k] for k in np.flatnonzero(ends).tolist()]
            at_goal = np.zeros(n, dtype=bool)
            at_goal[np.flatnonzero(ends)] = [m[1] for m in self._prefetch_masks(end_states)]
            reach[at_goal] = 1.0
            if self.pseudo_reward is not None and at_goal.any():
                states = np.asarray([order[k] for k in np.flatnonzero(at_goal).tolist()], dtype=np.int64)
                h = core.hierarchy
                values[at_goal] = pseudo_reward_values(self.pseudo_reward, h.columns(states), len(states))
        if len(row_state) == 0:
            smdp.q = np.zeros(0)
            smdp.top = np.zeros(0, dtype=bool)
            return values
        row_const = np.asarray(smdp.row_const)
        failed = np.asarray(smdp.row_failed, dtype=bool)
        edge_row = np.asarray(smdp.edge_row, dtype=np.int64)
        edge_target = np.asarray(smdp.edge_target, dtype=np.int64)
        edge_weight = np.asarray(smdp.edge_weight)
        # rows are grouped by state, in state order: a state's value is a reduceat over its rows
        starts = np.flatnonzero(np.r_[True, row_state[1:] != row_state[:-1]])
        owners = row_state[starts]
        counts = np.diff(np.r_[starts, len(row_state)])
        tol_reach = core.tol * (1.0 - core.gamma)
        reach_unknown = core.reach_unknown
        q = row_const.copy()
        for _ in range(10_000):
            q = row_const + np.bincount(edge_row, weights=edge_weight * values[edge_target], minlength=len(row_state))
            q[failed] = core.v_max
            new = values.copy()
            new[owners] = np.maximum.reduceat(q, starts)
            if np.max(np.abs(new - values)) < core.tol:
                values = new
                break
            values = new
        smdp.q = q
        best = np.repeat(np.maximum.reduceat(q, starts), counts)
        if self.goal_directed:  # then the reach, among the children within slack of the best Q
            eligible = q >= best - self.slack
            for _ in range(10_000):
                q_reach = np.bincount(edge_row, weights=edge_weight * reach[edge_target], minlength=len(row_state))
                q_reach[failed] = reach_unknown
                masked = np.where(eligible, q_reach, -1.0)
                new = reach.copy()
                new[owners] = np.maximum.reduceat(masked, starts)
                if np.max(np.abs(new - reach)) < tol_reach:
                    reach = new
                    break
                reach = new
            smdp.top = eligible & (masked >= np.repeat(np.maximum.reduceat(masked, starts), counts) - self.reach_slack)
        else:
            smdp.top = q >= best - 1e-9
        if not query:
            if len(self._values) > core.max_cache:
                self._values.clear()
                self._reach.clear()
            for k in np.flatnonzero(~fixed).tolist():
                self._values[order[k]] = float(values[k])
                self._reach[order[k]] = float(reach[k])
        return values

    def _stamp(self) -> tuple[int, ...]:
        """What a solved SMDP depends on: the cached outcomes (a model change that drops none
        leaves every outcome, and so the SMDP, as it was)."""
        return (self.core.threshold_raises, self._stamp_checked.period, self._stamp_checked.reweights, self._epoch)

    def _solved(self, state: tuple[int, ...], query: bool = False) -> SMDP:
        """The solved SMDP to act on from ``state``: the last one if it is complete (no
        frontier), nothing changed since and it contains ``state``; else a new one. A query
        reuses the learner's last SMDP where the learner would, and keeps its own apart."""
        if query:
            store = self._store(True)
            smdp = self._query.solved.get(state)
            if smdp is None and store.pending is None and self._reusable(state):
                smdp = self._last.smdp
            if smdp is None:
                smdp = self.construct(state, True)
                self.solve(smdp, True)
                if not smdp.frontier:
                    self._query.solved.update(dict.fromkeys(smdp.index, smdp))
                else:
                    self._query.solved[state] = smdp
            return smdp
        self._check_cache()
        if self._reusable(state):
            return self._last.smdp
        smdp = self.construct(state)
        self.solve(smdp)
        self._last = SolvedSMDP(self._stamp(), smdp)
        return smdp

    def _reusable(self, state: tuple[int, ...]) -> bool:
        last = self._last
        return last is not None and last.stamp == self._stamp() and not last.smdp.frontier and state in last.smdp.index

    def policy_from(self, state: tuple[int, ...], query: bool = False) -> dict[tuple[int, ...], int]:
        """Greedy child in every expanded state of the SMDP constructed from ``state``."""
        smdp = self._solved(state, query)
        order = list(smdp.index)
        return {order[s_idx]: child for s_idx, child in smdp.greedy().items()}

    def best_child(self, state: tuple[int, ...], query: bool = False) -> int | None:
        """Index of the child to run from ``state``: a unique applicable child directly,
        otherwise the greedy action of the SMDP constructed from ``state``."""
        candidates = np.flatnonzero(self.masks(state)[0])
        if len(candidates) == 0:
            return None
        if len(candidates) == 1:
            return int(candidates[0])
        smdp = self._solved(state, query)
        return smdp.greedy_at(smdp.index[state])

    def choose(self, state: tuple[int, ...]) -> str | None:
        """The child task to run next from the real ``state`` (``None``: none can start), as
        the learner's mode says (:data:`SELECTION_MODES`)."""
        i = SELECTION_MODES[self.core.task_selection].choose(self, state)
        return None if i is None else self.names[i]

    def query_choice(self, state: tuple[int, ...]) -> str | None:
        """The child :meth:`choose` would run from ``state`` as the model stands, without
        changing the learner (``predict``): the mode's query, which draws nothing."""
        i = SELECTION_MODES[self.core.task_selection].query(self, state)
        return None if i is None else self.names[i]

    def applicable_children(self, state: tuple[int, ...]) -> np.ndarray:
        """Indices of the children that can start in ``state``."""
        return np.flatnonzero(self.masks(state)[0])

    def random_child(self, state: tuple[int, ...]) -> int | None:
        """``"random"``: uniform among the applicable children (the learner's generator)."""
        candidates = self.applicable_children(state)
        return None if len(candidates) == 0 else int(self.core.rng.choice(candidates))

    def first_applicable(self, state: tuple[int, ...]) -> int | None:
        """The first applicable child: ``"random"``'s answer to a query, which draws nothing."""
        candidates = self.applicable_children(state)
        return None if len(candidates) == 0 else int(candidates[0])

    def only_applicable(self, state: tuple[int, ...]) -> int | None:
        """``"input_sets"``: the one child whose input set holds (and goal does not); two are an error."""
        candidates = self.applicable_children(state)
        if len(candidates) > 1:
            names = self.core.hierarchy.feature_names
            raise ValueError(
                f"tasks {[self.names[i] for i in candidates]} can all start in state {dict(zip(names, state))}; "
                f"selection by input sets needs exactly one (make the input sets disjoint)"
            )
        return None if len(candidates) == 0 else int(candidates[0])

    def ordered_child(self, state: tuple[int, ...]) -> int | None:
        """``"fixed_order"``: :meth:`first_in_order` as an index."""
        name = self.first_in_order(state)
        return None if name is None else self.names.index(name)

    def first_in_order(self, state: tuple[int, ...]) -> str | None:
        """``"fixed_order"``: the first applicable child in the root's ``task_order`` (a list
        of names, or a callable ``state dict -> name``); composite tasks use their children's order."""
        applicable = self.masks(state)[0]
        order = self.core.task_order if self.parent == "root" else None
        if callable(order):
            features = self.core.hierarchy.feature_names
            name = order(dict(zip(features, state)))
            if name is None:
                return None
            if name not in self.names or not applicable[self.names.index(name)]:
                raise ValueError(
                    f"task_order chose {name!r} in state {dict(zip(features, state))}, but it is not an applicable "
                    f"child of {self.parent!r} there (applicable: {[n for n, ok in zip(self.names, applicable) if ok]})"
                )
            return name
        for name in order if order is not None else self.names:
            if name not in self.names:
                raise ValueError(f"task_order names {name!r}, which is not a child of {self.parent!r} ({self.names})")
            if applicable[self.names.index(name)]:
                return name
        return None


class SelectionMode(NamedTuple):
    """One task-selection mode (``CSRL(task_selection=...)``): how a parent picks its child
    while learning and in a query, and what else depends on the mode. A new mode is one
    entry of :data:`SELECTION_MODES` (its functions take the parent's :class:`TaskSelection`
    and a state, and return a child index or ``None``)."""

    doc: str  # what the mode does, one line (the docs' list is checked against these)
    choose: Callable[[TaskSelection, tuple[int, ...]], int | None]  # while learning (Alg. 1, line 19)
    query: Callable[[TaskSelection, tuple[int, ...]], int | None]  # predict: draws nothing, changes nothing
    deployed: str  # the mode of the deployment policy (predict(deterministic=True))
    selection: type[TaskSelection]  # the parent's selection class
    draws: bool = False  # acting draws from the learner's generator
    needs_leaf_roots: bool = False  # the root's children must be leaf tasks


class ExecutedTaskSelection(TaskSelection):
    """SMDP-RMAX task selection (Brunskill & Li 2014): the SMDP learned from real executions.

    The task models are CSRL's (Theorem 1); only the task-selection SMDP differs. A (state,
    child) pair is known after ``smdp_m`` real executions of the child from that state;
    its parameters are then the executions' mean discounted reward and the empirical
    distribution of terminating states and durations. Unknown pairs are worth ``v_max``
    (R-MAX), so the agent goes and runs them. Like R-MAX, a known pair's model is frozen:
    later executions are not counted, which also bounds the memory per pair.
    """

    def __init__(self, core: Learner, parent: str) -> None:
        super().__init__(core, parent)
        self._records: dict[tuple[tuple[int, ...], int], list[tuple[tuple[int, ...], int, float, bool]]] = {}
        self._executed: dict[tuple[tuple[int, ...], int], TaskOutcome] = {}  # outcomes of known pairs
        self.executions = 0
        self.record_version = 0

    def record(self, state: tuple[int, ...], child: str, ret: float, duration: int, end: tuple[int, ...], ended: bool) -> None:
        """Count one real execution of ``child`` from ``state``."""
        i = self.names.index(child)
        runs = self._records.setdefault((state, i), [])
        self.executions += 1
        if len(runs) >= self.core.smdp_m:
            return  # known: frozen
        runs.append((end, int(duration), float(ret), bool(ended)))
        self.record_version += 1
        self._executed.pop((state, i), None)

    def projection(self, i: int) -> None:
        """Executions are recorded on full states: no projection."""
        return None  # executions are recorded on full states

    def _is_cached(self, store: OutcomeCache | QueryOutcomes, state: tuple[int, ...], i: int) -> bool:
        return True  # nothing to simulate

    def _pending(self) -> tuple[str | None, CacheStamp]:
        return None, self._stamp_checked  # outcomes change only when an execution is recorded

    def _query_key(self, pending: str | None) -> tuple:
        return (self.record_version,)

    def _stamp(self) -> tuple[int, ...]:
        return (self.record_version,)

    def _simulated(self, state: tuple[int, ...], i: int, query: bool = False) -> tuple[TaskOutcome, None]:
        """The executions' outcome of child ``i`` from ``state`` (unknown below ``smdp_m``)."""
        hit = self._executed.get((state, i))
        if hit is not None:
            return hit, None
        runs = self._records.get((state, i), [])
        if len(runs) < self.core.smdp_m:
            return _UNKNOWN, None
        result = TaskOutcome(
            True,
            np.asarray([r[0] for r in runs], dtype=np.int64),
            np.asarray([r[1] for r in runs], dtype=np.int64),
            np.asarray([r[2] for r in runs], dtype=np.float64),
            np.asarray([r[3] for r in runs], dtype=bool),
        )
        self._executed[(state, i)] = result  # a function of the frozen records alone
        return result, None

    def simulate(self, state: tuple[int, ...], seed: int, query: bool = False) -> TaskOutcome:
        """Never called: a composite child's outcome is recorded from executions, not simulated."""
        raise NotImplementedError  # never called: a composite child's outcome is recorded, not simulated

    def state_arrays(self) -> dict[str, np.ndarray]:
        """The recorded executions as arrays (saved with the model)."""
        F = len(self.core.hierarchy.features)
        rows = [(s, i, *run) for (s, i), runs in self._records.items() for run in runs]
        return {
            "start": np.asarray([r[0] for r in rows], dtype=np.int64).reshape(-1, F),
            "child": np.asarray([r[1] for r in rows], dtype=np.int64),
            "end": np.asarray([r[2] for r in rows], dtype=np.int64).reshape(-1, F),
            "duration": np.asarray([r[3] for r in rows], dtype=np.int64),
            "ret": np.asarray([r[4] for r in rows], dtype=np.float64),
            "ended": np.asarray([r[5] for r in rows], dtype=bool),
            "executions": np.asarray(self.executions, dtype=np.int64),
        }

    def load_arrays(self, arrays: dict[str, np.ndarray]) -> None:
        """Restore the executions of :meth:`state_arrays` (checked first: whole durations and
        counts, finite returns, children of this parent)."""
        for key in ("duration", "executions"):
            check_saved(f"smdp.{self.parent}.{key}", arrays[key], 0, integer=True)
        check_saved(f"smdp.{self.parent}.ret", arrays["ret"])
        check_saved(f"smdp.{self.parent}.child", arrays["child"], 0, len(self.names) - 1, integer=True)
        self._records.clear()
        self._executed.clear()
        for start, i, end, dur, ret, ended in zip(
            arrays["start"].tolist(), arrays["child"].tolist(), arrays["end"].tolist(),
            arrays["duration"].tolist(), arrays["ret"].tolist(), arrays["ended"].tolist(),
        ):
            self._records.setdefault((tuple(start), i), []).append((tuple(end), dur, ret, bool(ended)))
        self.executions = int(np.asarray(arrays["executions"]).reshape(-1)[0])
        self.record_version += 1


SELECTION_MODES: dict[str, SelectionMode] = {
    "simulation": SelectionMode(
        "the task-selection SMDP of Algorithms 2 and 3, its parameters simulated on the learned task models "
        "(a unique applicable task is taken directly)",
        lambda sel, s: sel.best_child(s), lambda sel, s: sel.best_child(s, query=True), "simulation", TaskSelection,
    ),
    "smdp_rmax": SelectionMode(
        "SMDP-RMAX: the task-selection SMDP learned from real task executions (Brunskill & Li 2014)",
        lambda sel, s: sel.best_child(s), lambda sel, s: sel.best_child(s, query=True), "simulation", ExecutedTaskSelection,
    ),
    "random": SelectionMode(
        "uniform among the applicable tasks (the paper's Random baselines)",
        TaskSelection.random_child, TaskSelection.first_applicable, "simulation", TaskSelection, draws=True,
    ),
    "fixed_order": SelectionMode(
        "the first applicable task in task_order (a list of root tasks, or a callable state dict -> name)",
        TaskSelection.ordered_child, TaskSelection.ordered_child, "fixed_order", TaskSelection,
    ),
    "input_sets": SelectionMode(
        "the one task whose input set holds (overlapping input sets are refused)",
        TaskSelection.only_applicable, TaskSelection.only_applicable, "input_sets", TaskSelection, needs_leaf_roots=True,
    ),
}
"""Every task-selection mode, by name: the one place a mode is defined (``TASK_SELECTIONS``,
the deployment policy's modes and the acting generator's use are read from it)."""
