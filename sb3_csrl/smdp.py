"""ConstructSMDP (Algorithm 2): task selection as an SMDP whose parameters come from simulation.

For a parent node (the root, or a composite task such as one room of the household), the
SMDP's states are the states reachable from the current one by running child tasks, its
actions are the child tasks applicable in each state, and its parameters are the outcomes
of simulating each child's policy on the learned root model (:func:`simulate_task`). A
child that is itself composite is simulated by following its own SMDP policy over its
children, so the construction is recursive (Multi-CSRL: a CSRL instance is one action of
its parent). A failed simulation makes the pair fictitious (``R = R_max``, ``P(s|s) = 1``:
worth ``v_max``), so the agent goes and executes that task to explore it.

Algorithm 2 is two pure steps here: :func:`construct_smdp` (the box, breadth-first, with an
expansion :class:`Budget`) and :func:`solve_smdp` (its value iteration). The learner builds the
same SMDP with :func:`construct_indexed`, a numba kernel over interned state ids
(:class:`StateIndex`) and cached rows (:class:`RowTable`). :class:`TaskSelection`
feeds them the outcomes of one :class:`OutcomeCache` (its rules are stated there), checked
against the model's epoch (:attr:`FactoredModel.epoch`); a query (``predict``) reads that
cache through a :class:`QueryOverlay` and never writes it. How a parent picks its child is
one :class:`Selector` per mode (:data:`SELECTION_MODES`), chosen once by the core.

:class:`ExecutedTaskSelection` is the SMDP-RMAX baseline: the same SMDP, its parameters
learned from real executions of the children instead of simulated.
"""

from __future__ import annotations

import operator
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple, Protocol

import numpy as np
from numba import njit

from sb3_csrl.conditions import condition_features, pseudo_reward_values, truth_table
from sb3_csrl.hierarchy import Hierarchy, Task, condition_mask
from sb3_csrl.model import FactoredModel, NodeModel, check_saved
from sb3_csrl.planning import goal_slacks
from sb3_csrl.simulation import PackedRootModel, TaskOutcome, simulate_task

State = tuple[int, ...]
Key = tuple[State, int]  # ((projected) state, child index): what an outcome is cached under

_NO_WEIGHTS = np.zeros(0)
_UNKNOWN = TaskOutcome(success=False)
_UNSET = object()  # a projection not computed yet

ALL, FAILED = "all", "failed"  # what a cache check drops (see OutcomeCache)


class Learner(Protocol):
    """What task selection reads of the learner it serves (:class:`sb3_csrl.execution.CSRLCore`):
    its model and settings, never written here."""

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
    num_sim: int
    num_steps: int
    smdp_refresh: int
    max_smdp_states: int
    max_cache: int
    base_seed: int
    learned_termination: bool
    task_order: Any
    smdp_m: int
    goal_directed: bool
    reach_unknown: float


# -- Algorithm 2, ConstructSMDP, as a pure function ---------------------------------------------

VISIT_FACTOR = 200
"""A construction visits at most this many times ``max_smdp_states`` states (simulated or
cached): enough for the full SMDP where outcomes are cached per projected state (the README
gives the sizes met on the benchmarks)."""


class Budget(NamedTuple):
    """ConstructSMDP's expansion limits (the box has none: it expands every reachable state).
    States beyond them are left unexpanded: the SMDP's frontier."""

    new_states: int  # states expanded with new simulations at most (``max_smdp_states``)
    visits: int  # states indexed at most (``VISIT_FACTOR * max_smdp_states``)


class Row(NamedTuple):
    """One (s, i) pair's SMDP parameters (Algorithm 2, lines 6-12)."""

    success: bool  # succ of SimulateTask(s, i)
    reward: float  # R(s, i): the mean discounted return (``v_max`` where the simulation failed)
    targets: list[State]  # P(.|s, i): the non-final terminating states ...
    weights: np.ndarray  # ... each weighted E[gamma^tau] (the durations folded in)
    new: bool  # a new simulation ran for it (what the budget counts)


OutcomeFn = Callable[[State, int, bool], "Row | None"]
"""``outcome_fn(s, i, simulate)``: SimulateTask(s, i) as a :class:`Row`; with ``simulate``
False, ``None`` where that would need a new simulation."""

ApplicableFn = Callable[[list[State]], "list[tuple[np.ndarray, bool]]"]
"""``applicable_fn(states)``: per state, (mask of the children that can start, the parent's goal holds)."""


class SMDP:
    """A constructed task-selection SMDP: states (``states``, in index order; ``index`` maps each
    to its position), one row per (state, child) with its mean return, sparse edges (row -> next
    state, weight ``E[gamma^tau]``), and the frontier (states left unexpanded). Rows are grouped
    by state, in state order. :func:`construct_smdp` fills lists; :func:`construct_indexed`
    arrays (and ``ids``: each state's id in the parent's :class:`StateIndex` while its
    ``generation`` holds; ``digits``: the states, whose tuples are built only when read)."""

    def __init__(self, start: State) -> None:
        self._states: list[State] | None = [start]
        self._index: dict[State, int] | None = {start: 0}
        self.ids: np.ndarray | None = None
        self.digits: np.ndarray | None = None
        self.state_index: StateIndex | None = None
        self.generation = -1
        self._sorted: tuple[np.ndarray, np.ndarray] | None = None
        self.row_state: Sequence[int] = []
        self.row_child: Sequence[int] = []
        self.row_failed: Sequence[bool] = []
        self.row_const: Sequence[float] = []
        self.edge_row: Sequence[int] = []
        self.edge_target: Sequence[int] = []
        self.edge_weight: Sequence[float] = []
        self.frontier: Sequence[int] = []

    @property
    def states(self) -> list[State]:
        """The states, in index order (built on first use from ``digits``)."""
        if self._states is None:
            self._states = list(map(tuple, self.digits.tolist()))
        return self._states

    @property
    def n_states(self) -> int:
        return len(self._states) if self._states is not None else len(self.digits)

    @property
    def index(self) -> dict[State, int]:
        """State -> its position (built on first use where the construction did not keep one)."""
        if self._index is None:
            self._index = dict(zip(self.states, range(len(self.states))))
        return self._index

    def position(self, state: State) -> int | None:
        """The position of ``state``, ``None`` if it is not a state of the SMDP (by its id while
        the index that gave the ids was not cleared, else through :attr:`index`)."""
        if self._index is None and self.state_index is not None and self.generation == self.state_index.generation:
            sid = self.state_index.find(state)
            if sid < 0:
                return None
            if self._sorted is None:
                order = np.argsort(self.ids, kind="stable")
                self._sorted = (self.ids[order], order)
            ids, order = self._sorted
            k = int(np.searchsorted(ids, sid))
            return int(order[k]) if k < len(ids) and ids[k] == sid else None
        return self.index.get(state)

    def states_at(self, positions: list[int]) -> list[State]:
        """The states at ``positions`` (without building every state's tuple)."""
        if self._states is not None:
            return [self._states[k] for k in positions]
        return list(map(tuple, self.digits[positions].tolist()))

    def ends(self) -> np.ndarray:
        """Mask over states: the SMDP ends there (no applicable child, or the parent's goal)."""
        ends = np.ones(self.n_states, dtype=bool)
        ends[np.asarray(self.frontier, dtype=np.int64)] = False
        ends[np.asarray(self.row_state, dtype=np.int64)] = False
        return ends


def construct_smdp(start: State, outcome_fn: OutcomeFn, applicable_fn: ApplicableFn, budget: Budget) -> SMDP:
    """Algorithm 2, breadth-first over the states the children's outcomes reach from ``start``.

    A state whose outcomes ``outcome_fn`` has without simulating costs nothing new (the
    caller's cache persists across calls: "if s is new"). Once ``budget.new_states`` new
    simulations ran, a state that would need another is left unexpanded, as is every state
    beyond ``budget.visits``: the frontier, valued by :func:`solve_smdp`'s start values.
    """
    smdp = SMDP(start)
    index = smdp.index  # the states met so far: line 4's "s is new" is membership, tested on enqueue
    simulated = 0  # new simulations so far, against the budget
    layer = [start]  # line 1: state_queue.enqueue(current_state)
    while layer:  # line 2: while state_queue not empty (one breadth-first layer at a time)
        next_layer: list[State] = []
        for s, (applicable, finished) in zip(layer, applicable_fn(layer)):  # line 3: s = state_queue.dequeue
            if finished or not applicable.any():
                continue  # the SMDP ends at s (worth its end value in solve_smdp)
            children = np.flatnonzero(applicable).tolist()  # line 5: for all tasks i (applicable at s)
            if len(index) > budget.visits:
                smdp.frontier.append(index[s])  # beyond the budget: left unexpanded
                continue
            may_simulate = simulated < budget.new_states
            rows = [outcome_fn(s, i, may_simulate) for i in children]  # line 6: [succ, reward, dist] = SimulateTask(s, i)
            if any(row is None for row in rows):
                smdp.frontier.append(index[s])  # its outcomes need new simulations beyond the budget: left unexpanded
                continue
            s_idx = index[s]
            for i, row in zip(children, rows):
                simulated += row.new
                r = len(smdp.row_state)
                smdp.row_state.append(s_idx)
                smdp.row_child.append(i)
                smdp.row_failed.append(not row.success)  # lines 7-9: R(s, i) <- R_max, P(s|s, i) <- 1 (worth v_max)
                smdp.row_const.append(row.reward)  # line 11: R(s, i) <- reward
                for t, w in zip(row.targets, row.weights.tolist()):  # lines 12 and 14: P(.|s, i) <- dist; for all s' in dist
                    j = index.get(t)
                    if j is None:  # s' is new (line 4, when it is dequeued)
                        j = index[t] = len(index)
                        smdp.states.append(t)
                        next_layer.append(t)  # line 15: state_queue.enqueue(s')
                    smdp.edge_row.append(r)
                    smdp.edge_target.append(j)
                    smdp.edge_weight.append(w)
        layer = next_layer
    return smdp


# -- Algorithm 2 over interned states: the learner's construction --------------------------------

_EMPTY = np.iinfo(np.int64).min  # an unused slot of a row table's key map


class StateArrays(NamedTuple):
    """A :class:`StateIndex` as the kernels read it: the states' features and an open-addressing
    map from a state to its id."""

    digits: np.ndarray  # int32 (int64 where a feature would not fit) [capacity, n_features]: the state of each id
    slots: np.ndarray  # int64 [2^k]: an id, or -1 (empty); at most half full
    count: np.ndarray  # int64 [1]: ids in use


@njit(cache=True)
def _state_slot(states, row):
    """The slot holding ``row``'s id, or the empty slot where it would go; and the id (-1: none)."""
    h = 1469598103934665603
    for v in row:
        h = (h ^ v) * 1099511628211
    mask = len(states.slots) - 1
    s = (h ^ (h >> 29)) & mask
    n = len(row)
    while True:
        sid = states.slots[s]
        if sid < 0:
            return s, -1
        same = True
        for f in range(n):
            if states.digits[sid, f] != row[f]:
                same = False
                break
        if same:
            return s, sid
        s = (s + 1) & mask


@njit(cache=True)
def _intern_state(states, row):
    """The id of ``row`` (a new one if it is new; the caller leaves room for it)."""
    s, sid = _state_slot(states, row)
    if sid < 0:
        sid = states.count[0]
        states.digits[sid] = row
        states.slots[s] = sid
        states.count[0] = sid + 1
    return sid


@njit(cache=True)
def _rehash(digits, count, slots):
    """Fill the empty map ``slots`` with the ids below ``count``."""
    states = StateArrays(digits, slots, np.array([0], dtype=np.int64))
    for sid in range(count):
        s, _ = _state_slot(states, digits[sid])
        slots[s] = sid


class StateIndex:
    """A parent's SMDP states interned as integer ids, with each id's applicability (the
    children that can start there, the parent's goal holds): a pure memo of the states, shared
    by the learner and queries, that :func:`construct_indexed`, every :class:`RowTable` and the
    learner's :class:`WarmValues` (``kept``) refer to by id. Its bound is :class:`OutcomeCache`'s
    (``generation`` counts its clearings; a clearing keeps the states ``kept`` holds, renumbered)."""

    def __init__(self, selection: TaskSelection, n_features: int, n_children: int, wide: bool = True) -> None:
        self.selection = selection  # computes the masks
        self.dtype = np.int64 if wide else np.int32  # the features' values fit int32 (the usual case)
        self.arrays = StateArrays(np.zeros((64, n_features), dtype=self.dtype), np.full(128, -1, dtype=np.int64), np.zeros(1, dtype=np.int64))
        self.kept: WarmValues | None = None  # values whose states a clearing keeps
        self.applicable = np.zeros((64, n_children), dtype=bool)
        self.finished = np.zeros(64, dtype=bool)
        self.masked = 0  # ids below this have their masks
        self.generation = 0
        self.active = 0  # constructions under way (the index is never cleared during one)
        self._positions = np.full(0, -1, dtype=np.int64)  # construct_indexed's id -> position map, -1 between constructions

    def __len__(self) -> int:
        return int(self.arrays.count[0])

    def bound(self, max_entries: int) -> None:
        """Clear the index whole (and with it, through ``generation``, every row table) if it
        holds more than ``max_entries`` states, no construction is under way and the clearing
        frees at least half of them: the states the warm-start values keep (at most
        ``max_entries``, their store's bound) would otherwise be renumbered at every construction
        once they fill the bound. So the index holds at most twice ``max_entries`` states."""
        if len(self) > max_entries and not self.active:
            a = self.arrays
            keep = np.zeros(0, dtype=np.int64) if self.kept is None else self.kept.ids(len(self))
            if 2 * len(keep) > len(self):
                return
            a.digits[: len(keep)] = a.digits[keep]
            a.slots.fill(-1)
            _rehash(a.digits, len(keep), a.slots)
            a.count[0] = len(keep)
            # the kept states keep their masks (ids in order: the first ``masked`` of them have them)
            masked = int(np.searchsorted(keep, self.masked))
            self.applicable[:masked], self.finished[:masked] = self.applicable[keep[:masked]], self.finished[keep[:masked]]
            self.masked = masked
            self.generation += 1
            if self.kept is not None:
                self.kept.renumber(keep)

    def positions(self) -> np.ndarray:
        """A map from every id to -1 for :func:`construct_indexed` to write the SMDP's positions
        into, kept between constructions (it resets only the ids it met): allocating one over
        the whole index at each construction cost more than many constructions did (the
        query of a MiniGrid layout's 300,000 states constructs an SMDP for each). A nested
        construction on the same index gets a map of its own."""
        n = len(self.arrays.digits)
        if self.active > 1 or len(self._positions) < n:
            pos = np.full(n, -1, dtype=np.int64)
            if self.active <= 1:
                self._positions = pos
            return pos
        return self._positions

    def keep_positions(self, pos: np.ndarray, met: np.ndarray) -> None:
        """Take back the map of :meth:`positions` (perhaps grown) with the ids ``met`` reset to -1."""
        pos[met] = -1
        if self.active <= 1 and len(pos) >= len(self._positions):
            self._positions = pos

    def room(self, extra: int) -> StateArrays:
        """The arrays, grown (and rehashed) to take ``extra`` more states."""
        a = self.arrays
        need = int(a.count[0]) + extra
        if need > len(a.digits) or 2 * need > len(a.slots):
            n = int(a.count[0])
            digits = a.digits
            if need > len(digits):
                digits = np.zeros((max(need, 2 * len(digits)), digits.shape[1]), dtype=digits.dtype)
                digits[:n] = a.digits[:n]
            size = len(a.slots)
            while 2 * need > size:
                size *= 2
            slots = np.full(size, -1, dtype=np.int64)
            _rehash(digits, n, slots)
            a = self.arrays = StateArrays(digits, slots, a.count)
        return a

    def intern(self, state: State) -> int:
        """The id of ``state`` (a new one if it is new; its masks come with :meth:`fill`)."""
        return int(_intern_state(self.room(1), np.asarray(state, dtype=np.int64)))

    def find(self, state: State) -> int:
        """The id of ``state``, -1 if it has none."""
        return int(_state_slot(self.arrays, np.asarray(state, dtype=np.int64))[1])

    def state(self, sid: int) -> State:
        """The state of id ``sid``."""
        return tuple(self.arrays.digits[sid].tolist())

    def fill(self) -> None:
        """Compute the masks of the ids that have none yet, in one vectorized call."""
        n = len(self)
        if self.masked == n:
            return
        if n > len(self.finished):
            size = max(n, 2 * len(self.finished))
            self.applicable = np.resize(self.applicable, (size, self.applicable.shape[1]))
            self.finished = np.resize(self.finished, size)
        arr = self.arrays.digits[self.masked : n]
        self.applicable[self.masked : n] = self.selection.applicable(arr)
        self.finished[self.masked : n] = self.selection.finished(arr)
        self.masked = n


class ChildArrays(NamedTuple):
    """How the kernel keys a child's rows in one decision: by the projected state's mixed-radix
    code where the child's outcome depends on its features alone, else by the state's id."""

    projected: np.ndarray  # bool [children]
    feat: np.ndarray  # int64 [children, n_features]: the child's features (the first ``n_feat``)
    n_feat: np.ndarray  # int64 [children]
    stride: np.ndarray  # int64 [children, n_features]: their mixed-radix strides
    codable: np.ndarray  # bool [children]: the codes fit an int64 key (else keyed by id)


class RowArrays(NamedTuple):
    """A :class:`RowTable` as the construction kernel reads it."""

    keys: np.ndarray  # int64 [2^k]: a row's key (:func:`_row_key`), or ``_EMPTY``; at most half full
    vals: np.ndarray  # int64 [2^k]: the key's row, -1 if dropped
    success: np.ndarray  # bool [rows]: succ of SimulateTask
    reward: np.ndarray  # float64 [rows]: R(s, i) (``v_max`` where the simulation failed)
    width: np.ndarray  # int64 [rows]: the child's features per target (0: all features, a full state)
    dstart: np.ndarray  # int64 [rows]: the row's first value in ``digits``
    start: np.ndarray  # int64 [rows]: the row's first target in ``weight`` ...
    length: np.ndarray  # int64 [rows]: ... and its number of targets
    digits: np.ndarray  # int64 [targets * width]: P(.|s, i)'s states (their values of ``width`` features) ...
    weight: np.ndarray  # float64 [targets]: ... each weighted E[gamma^tau]
    sizes: np.ndarray  # int64 [5]: rows, targets, digits, keys in use, live keys


@njit(cache=True)
def _row_key(sid, i, states, child):
    """The key of (state ``sid``, child ``i``): as the store keys its outcome (the projected
    state where the child is projected, else the full state, here its id)."""
    n_children = len(child.projected)
    if child.projected[i]:
        code = 0
        for f in range(child.n_feat[i]):
            code += states.digits[sid, child.feat[i, f]] * child.stride[i, f]
        return code * n_children + i
    return -(sid * n_children + i) - 1


@njit(cache=True)
def _row_slot(keys, key):
    """The slot holding ``key``, or the empty slot where it would go."""
    mask = len(keys) - 1
    h = key * 6364136223846793005
    s = (h ^ (h >> 31)) & mask
    while keys[s] != key and keys[s] != _EMPTY:
        s = (s + 1) & mask
    return s


@njit(cache=True)
def _put_row(rows, key, success, reward, width, digits, weights):
    """Add a row under ``key`` (the caller leaves room); returns it."""
    sizes = rows.sizes
    r, t, d = sizes[0], sizes[1], sizes[2]
    rows.success[r] = success
    rows.reward[r] = reward
    rows.width[r] = width
    rows.dstart[r] = d
    rows.start[r] = t
    rows.length[r] = len(weights)
    rows.digits[d : d + len(digits)] = digits
    rows.weight[t : t + len(weights)] = weights
    sizes[0], sizes[1], sizes[2] = r + 1, t + len(weights), d + len(digits)
    s = _row_slot(rows.keys, key)
    if rows.keys[s] == _EMPTY:
        rows.keys[s] = key
        sizes[3] += 1
    if rows.vals[s] < 0:
        sizes[4] += 1
    rows.vals[s] = r
    return r


@njit(cache=True)
def _rekey(keys, vals, new_keys, new_vals, renamed):
    """Re-insert the live keys into the empty map (``renamed``: a row's new number, -1: drop it)."""
    for s in range(len(keys)):
        if keys[s] != _EMPTY and vals[s] >= 0 and renamed[vals[s]] >= 0:
            slot = _row_slot(new_keys, keys[s])
            new_keys[slot] = keys[s]
            new_vals[slot] = renamed[vals[s]]


def _empty_rows() -> RowArrays:
    return RowArrays(
        np.full(256, _EMPTY, dtype=np.int64), np.full(256, -1, dtype=np.int64), np.zeros(64, dtype=bool), np.zeros(64),
        np.zeros(64, dtype=np.int64), np.zeros(64, dtype=np.int64), np.zeros(64, dtype=np.int64), np.zeros(64, dtype=np.int64),
        np.zeros(1024, dtype=np.int64),
        np.zeros(256), np.zeros(5, dtype=np.int64),
    )


class RowTable:
    """One store's :class:`Row` per key of ConstructSMDP's reads (the projected state and the
    child, as the store keys the outcome; a full state by its id): the store's outcome of the
    pair, its targets as the store holds them, read from the store once and then by the kernel.
    A row is a function of the store's outcome alone, so the table only ever drops rows: what it
    drops is read again from the store (:class:`OutcomeCache` says when)."""

    def __init__(self) -> None:
        self.index: StateIndex | None = None
        self.generation = -1
        self.arrays = _empty_rows()
        self.active = 0  # constructions under way (rows are then never renumbered)

    def sync(self, index: StateIndex) -> RowArrays:
        """Ready the table for a construction over ``index``: every row dropped if the index was
        cleared, the pool compacted when mostly dropped rows."""
        if self.index is not index or self.generation != index.generation:
            self.index, self.generation = index, index.generation
            self.arrays = _empty_rows()
        elif not self.active and self.arrays.sizes[0] > 2 * self.arrays.sizes[4] + 4096:
            self._compact()
        return self.arrays

    def _compact(self) -> None:
        """Keep only the live rows, renumbered in pool order."""
        a = self.arrays
        n_rows = int(a.sizes[0])
        live = a.vals[(a.keys != _EMPTY) & (a.vals >= 0)]
        keep = np.zeros(n_rows, dtype=bool)
        keep[live] = True
        kept = np.flatnonzero(keep)
        renamed = np.full(n_rows, -1, dtype=np.int64)
        renamed[kept] = np.arange(len(kept))
        lengths, widths = a.length[kept], a.width[kept]
        t_src = np.repeat(a.start[kept] - (np.cumsum(lengths) - lengths), lengths) + np.arange(int(lengths.sum()))
        spans = lengths * np.where(widths > 0, widths, self.index.arrays.digits.shape[1])
        d_new = np.cumsum(spans) - spans
        d_src = np.repeat(a.dstart[kept] - d_new, spans) + np.arange(int(spans.sum()))
        size = 256
        while 2 * len(kept) > size:
            size *= 2
        keys, vals = np.full(size, _EMPTY, dtype=np.int64), np.full(size, -1, dtype=np.int64)
        _rekey(a.keys, a.vals, keys, vals, renamed)
        n, t, d = len(kept), len(t_src), len(d_src)
        self.arrays = RowArrays(
            keys, vals, np.resize(a.success[kept], max(n, 64)), np.resize(a.reward[kept], max(n, 64)),
            np.resize(widths, max(n, 64)), np.resize(d_new, max(n, 64)), np.resize(np.cumsum(lengths) - lengths, max(n, 64)), np.resize(lengths, max(n, 64)),
            np.resize(a.digits[d_src], max(d, 1024)), np.resize(a.weight[t_src], max(t, 256)), np.array([n, t, d, n, n], dtype=np.int64),
        )

    def put(self, key: int, row: Row, width: int) -> int:
        """Add the row under ``key``, its targets' values of the child's ``width`` features (0:
        full states); returns it."""
        a = self.arrays
        digits = np.asarray(row.targets, dtype=np.int64).reshape(-1)
        r, t, d, used = a.sizes[:4].tolist()
        n = len(row.weights)
        if r >= len(a.success) or t + n > len(a.weight) or d + len(digits) > len(a.digits) or 2 * (used + 1) > len(a.keys):
            rows, pool, flat = max(2 * len(a.success), r + 1), max(2 * len(a.weight), t + n), max(2 * len(a.digits), d + len(digits))
            a = a._replace(
                success=np.resize(a.success, rows), reward=np.resize(a.reward, rows), width=np.resize(a.width, rows),
                dstart=np.resize(a.dstart, rows), start=np.resize(a.start, rows), length=np.resize(a.length, rows), digits=np.resize(a.digits, flat), weight=np.resize(a.weight, pool),
            )
            if 2 * (used + 1) > len(a.keys):
                keys, vals = np.full(2 * len(a.keys), _EMPTY, dtype=np.int64), np.full(2 * len(a.keys), -1, dtype=np.int64)
                _rekey(a.keys, a.vals, keys, vals, np.arange(max(r, 1), dtype=np.int64))
                live = int(((keys != _EMPTY) & (vals >= 0)).sum())
                a.sizes[3], a.sizes[4] = live, live
                a = a._replace(keys=keys, vals=vals)
            self.arrays = a
        return int(_put_row(a, key, row.success, row.reward, width, digits, np.asarray(row.weights, dtype=np.float64)))

    def clear(self) -> None:
        """Drop every row."""
        a = self.arrays
        a.vals.fill(-1)
        a.sizes[4] = 0

    def drop_failed(self) -> None:
        """Drop the rows of failed simulations."""
        a = self.arrays
        if a.sizes[4]:
            used = (a.keys != _EMPTY) & (a.vals >= 0)
            failed = np.zeros(len(a.vals), dtype=bool)
            failed[used] = ~a.success[a.vals[used]]
            a.vals[failed] = -1
            a.sizes[4] -= int(failed.sum())

    def drop(self, state: State, i: int) -> None:
        """Drop the row of (full ``state``, child ``i``)."""
        if self.index is None or self.generation != self.index.generation:
            return
        sid = self.index.find(state)
        if sid >= 0:
            a = self.arrays
            n_children = self.index.applicable.shape[1]
            s = int(_row_slot(a.keys, -(sid * n_children + i) - 1))
            if a.keys[s] != _EMPTY and a.vals[s] >= 0:
                a.vals[s] = -1
                a.sizes[4] -= 1


class SMDPArrays(NamedTuple):
    """Where the construction kernel writes the SMDP (the caller grows it when the kernel asks)."""

    order: np.ndarray  # int64 [states]: the state ids, in index order (the breadth-first queue)
    pos: np.ndarray  # int64 [state ids]: an id's position in ``order``, -1 if not met
    row_state: np.ndarray  # int64 [rows]
    row_child: np.ndarray  # int64 [rows]
    row_failed: np.ndarray  # bool [rows]
    row_const: np.ndarray  # float64 [rows]
    edge_row: np.ndarray  # int64 [edges]
    edge_target: np.ndarray  # int64 [edges]
    edge_weight: np.ndarray  # float64 [edges]
    frontier: np.ndarray  # int64 [states]
    sizes: np.ndarray  # int64 [4]: states, rows, edges and frontier states written


DONE, NEEDS_ROWS, NEEDS_MASKS, NEEDS_ROOM = 0, 1, 2, 3
"""What :func:`_construct` returns with the queue position it stopped at: the SMDP is complete,
the state there has a child without a row (the caller reads its outcomes), states without their
masks were met, or ``out`` (or the state index) must grow."""


@njit(cache=True)
def _construct(q, given, given_q, visits, masked, applicable, finished, states, rows, child, out):
    """Algorithm 2 from queue position ``q`` on, over state ids, exactly as :func:`construct_smdp`
    would (the queue is ``out.order``: states are dequeued in the order they were indexed, layer
    by layer). ``given`` are the rows of the state at ``given_q``, one per applicable child, read
    by the caller; every other row comes from ``rows``. Returns ``(status, q)``."""
    sizes = out.sizes
    n_children = applicable.shape[1]
    full = np.empty(states.digits.shape[1], dtype=np.int64)
    while q < sizes[0]:  # line 2: while state_queue not empty
        sid = out.order[q]  # line 3: s = state_queue.dequeue
        if sid >= masked:
            return NEEDS_MASKS, q
        n_rows = 0
        for i in range(n_children):
            n_rows += applicable[sid, i]
        if finished[sid] or n_rows == 0:
            q += 1
            continue  # the SMDP ends at s (worth its end value in solve_smdp)
        if sizes[0] > visits:
            out.frontier[sizes[3]] = q  # beyond the budget: left unexpanded
            sizes[3] += 1
            q += 1
            continue
        use_given = q == given_q
        n_edges = 0
        k = 0
        for i in range(n_children):  # line 5: for all tasks i (applicable at s)
            if applicable[sid, i]:
                if use_given:
                    r = given[k]
                else:  # line 6: [succ, reward, dist] = SimulateTask(s, i), as the store holds it
                    slot = _row_slot(rows.keys, _row_key(sid, i, states, child))
                    r = rows.vals[slot] if rows.keys[slot] != _EMPTY else -1
                    if r < 0:
                        return NEEDS_ROWS, q
                n_edges += rows.length[r]
                k += 1
        count = states.count[0]
        if (
            sizes[1] + n_rows > len(out.row_state) or sizes[2] + n_edges > len(out.edge_row) or sizes[0] + n_edges > len(out.order)
            or count + n_edges > len(states.digits) or 2 * (count + n_edges) > len(states.slots) or count + n_edges > len(out.pos)
        ):
            return NEEDS_ROOM, q
        k = 0
        for i in range(n_children):
            if not applicable[sid, i]:
                continue
            if use_given:
                r = given[k]
            else:
                r = rows.vals[_row_slot(rows.keys, _row_key(sid, i, states, child))]
            k += 1
            row = sizes[1]
            sizes[1] += 1
            out.row_state[row] = q
            out.row_child[row] = i
            out.row_failed[row] = not rows.success[r]  # lines 7-9: R(s, i) <- R_max, P(s|s, i) <- 1 (worth v_max)
            out.row_const[row] = rows.reward[r]  # line 11: R(s, i) <- reward
            width = rows.width[r]
            d = rows.dstart[r]
            for e in range(rows.length[r]):  # lines 12 and 14: P(.|s, i) <- dist; for all s' in dist
                if width == 0:  # a full state
                    full[:] = rows.digits[d : d + len(full)]
                    d += len(full)
                else:  # the child's features' values in s
                    full[:] = states.digits[sid]
                    for f in range(width):
                        full[child.feat[i, f]] = rows.digits[d + f]
                    d += width
                t = _intern_state(states, full)
                j = out.pos[t]
                if j < 0:  # s' is new (line 4, when it is dequeued)
                    j = sizes[0]
                    out.pos[t] = j
                    out.order[j] = t  # line 15: state_queue.enqueue(s')
                    sizes[0] += 1
                edge = sizes[2]
                sizes[2] += 1
                out.edge_row[edge] = row
                out.edge_target[edge] = j
                out.edge_weight[edge] = rows.weight[rows.start[r] + e]
        q += 1
    return DONE, q


def _grown(out: SMDPArrays, n_ids: int, grow: bool) -> SMDPArrays:
    """``out`` with ``pos`` covering ``n_ids`` ids and, if ``grow``, twice the room."""
    fields = out._asdict()
    if len(out.pos) < n_ids:
        pos = np.full(max(n_ids, 2 * len(out.pos)), -1, dtype=np.int64)
        pos[: len(out.pos)] = out.pos
        fields["pos"] = pos
    if grow:
        for name in ("order", "frontier", "row_state", "row_child", "row_failed", "row_const", "edge_row", "edge_target", "edge_weight"):
            fields[name] = np.resize(fields[name], 2 * len(fields[name]))
    return SMDPArrays(**fields)


class IndexedOutcomes(Protocol):
    """What :func:`construct_indexed` reads of SimulateTask: per child, whether its outcome is
    keyed by its own features (``projected``), and (``row``) the :class:`Row` of (s, i) with its
    targets as the store holds them (the child's features' values where projected), or ``None``
    where that would need a new simulation and ``simulate`` is False."""

    def projected(self, i: int) -> bool: ...

    def row(self, state: State, i: int, simulate: bool) -> Row | None: ...


def _child_arrays(child_features: list[np.ndarray], nvec: np.ndarray) -> ChildArrays:
    """The :class:`ChildArrays` of a parent's children (``projected`` set per decision); a child
    whose projected states' codes would not fit an int64 key is ``codable`` False (keyed by id)."""
    n, F = len(child_features), len(nvec)
    feat, stride = np.zeros((n, F), dtype=np.int64), np.zeros((n, F), dtype=np.int64)
    n_feat, codable = np.zeros(n, dtype=np.int64), np.zeros(n, dtype=bool)
    for i, features in enumerate(child_features):
        k = len(features)
        feat[i, :k], n_feat[i] = features, k
        size = 1
        for j in range(k - 1, -1, -1):
            stride[i, j] = size
            size *= int(nvec[features[j]])
        codable[i] = size * max(n, 1) < 2**62
    return ChildArrays(np.zeros(n, dtype=bool), feat, n_feat, stride, codable)


def construct_indexed(
    start: State, outcomes: IndexedOutcomes, index: StateIndex, table: RowTable, children: ChildArrays, budget: Budget,
) -> SMDP:
    """:func:`construct_smdp` over the states' ids: the same SMDP (states, rows and edges in the
    same order), built by the :func:`_construct` kernel from ``table``'s rows; a state with a
    child the table has no row for is read through ``outcomes`` (each row then kept in the
    table), as :func:`construct_smdp` reads every state."""
    index.active += 1
    table.active += 1
    out = None
    try:
        rows = table.sync(index)
        child = children._replace(projected=np.array([outcomes.projected(i) for i in range(len(children.projected))], dtype=bool))
        sid = index.intern(start)
        n = 1024
        out = SMDPArrays(
            np.zeros(n, dtype=np.int64), index.positions(), np.zeros(n, dtype=np.int64),
            np.zeros(n, dtype=np.int64), np.zeros(n, dtype=bool), np.zeros(n), np.zeros(n, dtype=np.int64),
            np.zeros(n, dtype=np.int64), np.zeros(n), np.zeros(n, dtype=np.int64), np.zeros(4, dtype=np.int64),
        )
        out.order[0] = sid
        out.pos[sid] = 0
        out.sizes[0] = 1
        simulated = 0  # new simulations so far, against the budget
        q, given, given_q = 0, np.zeros(0, dtype=np.int64), -1
        while True:
            status, q = _construct(q, given, given_q, budget.visits, index.masked, index.applicable, index.finished, index.arrays, rows, child, out)
            if status == DONE:
                break
            if status == NEEDS_MASKS:
                index.fill()
            elif status == NEEDS_ROOM:
                index.room(max(1024, len(index) // 2))
                out = _grown(out, len(index.arrays.digits), True)
            else:  # NEEDS_ROWS: the state's outcomes, read (or simulated) as construct_smdp reads them
                s_id = int(out.order[q])
                s = index.state(s_id)
                may_simulate = simulated < budget.new_states
                kept, new, complete = [], 0, True
                for i in np.flatnonzero(index.applicable[s_id]).tolist():
                    row = outcomes.row(s, i, may_simulate)
                    if row is None:
                        complete = False
                        continue
                    width = int(child.n_feat[i]) if child.projected[i] else 0
                    kept.append(table.put(int(_row_key(s_id, i, index.arrays, child)), row, width))  # at once: a store clearing later drops it
                    new += row.new
                rows = table.arrays
                if complete:
                    simulated += new
                    given, given_q = np.asarray(kept, dtype=np.int64), q
                else:
                    out.frontier[out.sizes[3]] = q  # its outcomes need new simulations beyond the budget: left unexpanded
                    out.sizes[3] += 1
                    q += 1
    finally:
        if out is not None:
            index.keep_positions(out.pos, out.order[: out.sizes[0]])
        index.active -= 1
        table.active -= 1
    n_states, n_rows, n_edges, n_frontier = out.sizes.tolist()
    smdp = SMDP(start)
    smdp.ids = out.order[:n_states].copy()
    smdp.digits = index.arrays.digits[smdp.ids]
    smdp._states, smdp._index = None, None
    smdp.state_index, smdp.generation = index, index.generation
    smdp.row_state, smdp.row_child = out.row_state[:n_rows].copy(), out.row_child[:n_rows].copy()
    smdp.row_failed, smdp.row_const = out.row_failed[:n_rows].copy(), out.row_const[:n_rows].copy()
    smdp.edge_row, smdp.edge_target = out.edge_row[:n_edges].copy(), out.edge_target[:n_edges].copy()
    smdp.edge_weight, smdp.frontier = out.edge_weight[:n_edges].copy(), out.frontier[:n_frontier].copy()
    return smdp


# -- the SMDP's solution, as a pure function ------------------------------------------------------


class SolveSettings(NamedTuple):
    """What :func:`solve_smdp` needs besides the SMDP: the learner's settings, fixed per parent."""

    v_max: float  # the value of a failed (fictitious) pair
    tol: float  # value-iteration tolerance
    goal_directed: bool  # goal-directed ties (sb3_csrl.planning): the reach decides within ``slack``
    slack: float
    reach_slack: float
    tol_reach: float  # the reach's tolerance, ``tol * (1 - gamma)``
    reach_unknown: float  # the reach of a failed pair


class StartValues(NamedTuple):
    """Per SMDP state: the value and reach value iteration starts from (a warm start), which
    stay fixed on the frontier and where the SMDP ends (there: 0, or the parent's pseudo-reward
    at its goal, and a reach of 1 at the goal)."""

    values: np.ndarray
    reach: np.ndarray


@dataclass
class SolvedSMDP:
    """An SMDP with its solution: state values and reach, Q per row, and the greedy rows
    (``top``: a greedy choice of its state; first best on ties, goal-directed ties as
    :func:`solve_smdp` says)."""

    smdp: SMDP
    values: np.ndarray
    reach: np.ndarray
    q: np.ndarray
    top: np.ndarray

    def greedy_at(self, s_idx: int) -> int | None:
        """The greedy child at state ``s_idx`` (``None``: the SMDP ends there)."""
        row_state = np.asarray(self.smdp.row_state)
        rows = np.flatnonzero((row_state == s_idx) & self.top)
        if len(rows) == 0:
            return None
        return int(self.smdp.row_child[int(rows[0])])

    def greedy(self) -> dict[int, int]:
        """State index -> greedy child, for every expanded state."""
        rows = np.flatnonzero(self.top)
        owner = np.asarray(self.smdp.row_state, dtype=np.int64)[rows]
        first = np.r_[True, owner[1:] != owner[:-1]] if len(rows) else np.zeros(0, dtype=bool)  # rows are grouped by state
        return dict(zip(owner[first].tolist(), np.asarray(self.smdp.row_child, dtype=np.int64)[rows[first]].tolist()))


@njit(cache=True)
def _sweep(start, owners, starts, const, failed, fail_value, eligible, edge_row, edge_target, edge_weight, tol):
    """Iterate ``V(s) = max over the rows of s of Q(V)`` from ``start`` (not changed) until no
    value moves by ``tol`` (at most 10,000 sweeps); returns the values and the last sweep's rows.
    ``Q(V)[row] = const[row] + sum over the row's edges of weight * V[target]`` (in edge order,
    as ``np.bincount`` sums), ``fail_value`` on a failed row, -1 on a row not ``eligible`` (an
    empty ``eligible``: every row is)."""
    n_rows, n_owners = const.shape[0], owners.shape[0]
    values = start.copy()
    rows = np.empty(n_rows)
    for _ in range(10_000):
        rows[:] = 0.0
        for e in range(edge_row.shape[0]):
            rows[edge_row[e]] += edge_weight[e] * values[edge_target[e]]
        for r in range(n_rows):
            rows[r] = fail_value if failed[r] else const[r] + rows[r]
            if eligible.shape[0] and not eligible[r]:
                rows[r] = -1.0
        moved = 0.0
        for i in range(n_owners):
            end = starts[i + 1] if i + 1 < n_owners else n_rows
            best = rows[starts[i]]
            for r in range(starts[i] + 1, end):
                if rows[r] > best:
                    best = rows[r]
            moved = max(moved, abs(best - values[owners[i]]))
            values[owners[i]] = best
        if moved < tol:
            break
    return values, rows


def solve_smdp(smdp: SMDP, v0: StartValues, settings: SolveSettings) -> SolvedSMDP:
    """SMDP value iteration from ``v0``: Q(s, i) = R(s, i) + E[gamma^tau V(s')], V(s) = max_i Q(s, i)
    over the expanded states; a failed pair is worth ``v_max``; the frontier and the states where
    the SMDP ends keep their ``v0``. Goal-directed ties as in :mod:`sb3_csrl.planning`: the reach
    of the parent's goal, ``E[gamma^tau reach(s')]``, decides among the children within ``slack``
    of the best Q. ``v0`` is not changed."""
    values, reach = v0
    row_state = np.asarray(smdp.row_state, dtype=np.int64)
    if len(row_state) == 0:  # nothing expanded: the start is an end or the frontier
        return SolvedSMDP(smdp, values, reach, np.zeros(0), np.zeros(0, dtype=bool))
    row_const = np.asarray(smdp.row_const)
    failed = np.asarray(smdp.row_failed, dtype=bool)
    edge_row = np.asarray(smdp.edge_row, dtype=np.int64)
    edge_target = np.asarray(smdp.edge_target, dtype=np.int64)
    edge_weight = np.asarray(smdp.edge_weight)
    # rows are grouped by state, in state order: a state's value is a reduceat over its rows
    starts = np.flatnonzero(np.r_[True, row_state[1:] != row_state[:-1]])
    owners = row_state[starts]
    counts = np.diff(np.r_[starts, len(row_state)])

    # Q(s, i) = R(s, i) + sum over s' of E[gamma^tau; s'] V(s') (Algorithm 2's R and P); a failed
    # pair: R(s, i) = R_max with P(s|s, i) = 1, worth v_max
    every = np.zeros(0, dtype=bool)
    values, q = _sweep(values, owners, starts, row_const, failed, settings.v_max, every, edge_row, edge_target, edge_weight, settings.tol)
    best = np.repeat(np.maximum.reduceat(q, starts), counts)
    if settings.goal_directed:  # then the reach, among the children within slack of the best Q
        eligible = q >= best - settings.slack

        no_reward = np.zeros(len(row_state))
        reach, masked = _sweep(
            reach, owners, starts, no_reward, failed, settings.reach_unknown, eligible, edge_row, edge_target, edge_weight, settings.tol_reach,
        )
        top = eligible & (masked >= np.repeat(np.maximum.reduceat(masked, starts), counts) - settings.reach_slack)
    else:
        top = q >= best - 1e-9
    return SolvedSMDP(smdp, values, reach, q, top)


# -- the outcome cache and a query's overlay of it ------------------------------------------------


class WarmValues:
    """The (value, reach) last solved per SMDP state, by the state's id in the parent's
    :class:`StateIndex` (which keeps these states, renumbered, when it is cleared): the next
    solution's warm start and its frontier's values. ``dict(values)`` gives id -> (value, reach)."""

    def __init__(self) -> None:
        self.value = np.zeros(64)
        self.reach = np.zeros(64)
        self.known = np.zeros(64, dtype=bool)
        self.count = 0

    def __len__(self) -> int:
        return self.count

    def keys(self) -> list[int]:
        return np.flatnonzero(self.known).tolist()

    def __getitem__(self, sid: int) -> tuple[float, float]:
        if not (0 <= sid < len(self.known) and self.known[sid]):
            raise KeyError(sid)
        return float(self.value[sid]), float(self.reach[sid])

    def clear(self) -> None:
        self.known[:] = False
        self.count = 0

    def ids(self, n: int) -> np.ndarray:
        """The ids (below ``n``) that have values, in order."""
        return np.flatnonzero(self.known[:n])

    def renumber(self, kept: np.ndarray) -> None:
        """The index kept the states ``kept`` (ids in order) as ids ``0..len(kept)-1``."""
        k = len(kept)
        self.value[:k], self.reach[:k] = self.value[kept], self.reach[kept]
        self.known[:] = False
        self.known[:k] = True

    def get(self, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(values, reach) of the states ``ids`` (0 where none was solved), new arrays."""
        inside = ids < len(self.known)
        hit = np.zeros(len(ids), dtype=bool)
        hit[inside] = self.known[ids[inside]]
        values, reach = np.zeros(len(ids)), np.zeros(len(ids))
        values[hit], reach[hit] = self.value[ids[hit]], self.reach[ids[hit]]
        return values, reach

    def put(self, ids: np.ndarray, values: np.ndarray, reach: np.ndarray) -> None:
        """Keep the (value, reach) of the distinct states ``ids``."""
        if len(ids) == 0:
            return
        top = int(ids.max()) + 1
        if top > len(self.known):
            size = max(top, 2 * len(self.known))
            for name in ("value", "reach", "known"):
                old = getattr(self, name)
                new = np.zeros(size, dtype=old.dtype)
                new[: len(old)] = old
                setattr(self, name, new)
        self.count += int(len(ids) - self.known[ids].sum())
        self.value[ids], self.reach[ids], self.known[ids] = values, reach, True


def _bounded_put(store: dict, key: Any, value: Any, max_entries: int) -> bool:
    """Put ``key``, first clearing ``store`` whole if it holds more than ``max_entries`` (the
    cache bound, see :class:`OutcomeCache`); True if it was cleared."""
    cleared = len(store) > max_entries
    if cleared:
        store.clear()
    store[key] = value
    return cleared


class OutcomeCache:
    """The learner's simulated outcomes of one parent's children ((projected) state, child ->
    :class:`TaskOutcome`), the SMDP values solved from them (the next solution's warm start and
    its frontier's values), and its last solved SMDP. The one place the cache rules live:

    - **Validity.** Algorithm 2 simulates only new states; these rules say when a cached outcome
      is no longer what a new simulation would give. :meth:`check` compares the model's epoch
      (:attr:`FactoredModel.epoch`) and the refresh period (real steps // ``smdp_refresh``)
      with what it last saw. A pair that became known can only turn an optimistic value into a
      real one, so a successful simulation (its path used known pairs only) stays valid and
      only the failed ones are dropped. Everything (outcomes and values) is dropped when a
      task's threshold was raised, when a factor switched to another parent subset (known pairs
      can become unknown), and, once a new period began, when known distributions were
      re-weighted since the last full drop (stochastic domains).
    - **Reuse.** The last solved SMDP is reused while it is complete (no frontier), contains the
      state and no outcome was dropped since (``drops``).
    - **Rows.** ConstructSMDP reads the outcomes as rows from a :class:`RowTable` (one per store:
      the learner's ``rows`` here, a query's in its overlay), each row read from the store once.
      A row is a function of its outcome alone, so whatever drops outcomes drops their rows (all
      of them, the failed ones, one); a dropped row is read from the store again.
    - **Bound.** Each store (outcomes, values) is cleared whole when it holds more than
      ``max_cache`` entries, before its next entry. This changes behaviour only on overflow (the
      benchmarks never reach it). The applicability memo (:class:`StateIndex`, pure) is cleared
      whole beyond ``max_cache`` states, but only between constructions and where that frees
      half of them, and every row table with it; that changes nothing but what is read again.

    With ``refresh`` False (SMDP-RMAX: outcomes are functions of frozen executions) the model
    epoch does not apply: outcomes change only by :meth:`forget`.
    """

    def __init__(self, max_entries: int, refresh: bool = True) -> None:
        self.max_entries = max_entries
        self.refresh = refresh
        self.entries: dict[Key, TaskOutcome] = {}
        self.failed: set[Key] = set()  # redone when a pair becomes known
        self.values = WarmValues()  # state id -> (value, reach) last solved
        self.last: tuple[int, SolvedSMDP] | None = None  # (drops when solved, the SMDP)
        self.drops = 0  # bumped whenever cached outcomes are dropped
        self.simulations = 0
        self.constructions = 0
        self._full: tuple[int, int, int, int] | None = None  # (period, reweights, parents, thresholds) at the last full drop
        self._known = -1  # the model's known-rows count at the last check
        self._overlay: QueryOverlay | None = None  # the query path's (never read by the learner)
        self.rows = RowTable()  # the outcomes as ConstructSMDP's rows, per (state id, child)

    def __len__(self) -> int:
        """How many outcomes are cached."""
        return len(self.entries)

    def outcome(self, key: Key) -> TaskOutcome | None:
        """The cached outcome of ``key``, or ``None``."""
        return self.entries.get(key)

    get = outcome

    def put(self, key: Key, result: TaskOutcome) -> None:
        """Cache an outcome (a failed one is remembered as such, to be redone)."""
        if _bounded_put(self.entries, key, result, self.max_entries):
            self.failed.clear()
            self.rows.clear()
            self.drops += 1
        if not result.success:
            self.failed.add(key)

    def pending(self, epoch: tuple[int, int, int, int], period: int) -> str | None:
        """What :meth:`check` would drop now: ``ALL``, the ``FAILED`` outcomes, or nothing (``None``)."""
        if not self.refresh:
            return None
        if self._full is None:
            return ALL
        known, reweights, parents, thresholds = epoch
        full_period, full_reweights, full_parents, full_thresholds = self._full
        if (period != full_period and reweights != full_reweights) or parents != full_parents or thresholds != full_thresholds:
            return ALL
        return FAILED if known != self._known else None

    def check(self, epoch: tuple[int, int, int, int], period: int) -> OutcomeCache:
        """Drop what the model's change since the last check can have made stale (the rules
        above); returns the cache."""
        drop = self.pending(epoch, period)
        if drop is ALL:
            self.entries.clear()
            self.failed.clear()
            self.values.clear()
            self.rows.clear()
            self.drops += 1
            self._full = (period, epoch[1], epoch[2], epoch[3])
        elif drop is FAILED:
            if self.failed:
                for key in self.failed:
                    self.entries.pop(key, None)
                self.failed.clear()
                self.rows.drop_failed()
                self.drops += 1
        if drop is not None:
            self._known = epoch[0]
        return self

    def forget(self, key: Key | None = None) -> None:
        """Drop one outcome (``None``: every outcome; the values stay): SMDP-RMAX's records changed
        (its keys are full states, so one row goes with the outcome)."""
        if key is None:
            self.entries.clear()
            self.failed.clear()
            self.rows.clear()
        else:
            self.entries.pop(key, None)
            self.rows.drop(*key)
        self.drops += 1

    def overlay(self, epoch: tuple[int, int, int, int], period: int) -> QueryOverlay:
        """A query's view of this cache as the next check will leave it (kept while neither
        the model nor the cache moved on)."""
        reads = self.pending(epoch, period)
        key = (epoch, self.drops, reads) if self.refresh else (self.drops,)
        if self._overlay is None or self._overlay.key != key:
            self._overlay = QueryOverlay(self, reads, key)
        return self._overlay

    # -- what a construction reads and keeps (the query overlay answers the same) --------------

    def of(self, selection: TaskSelection) -> OutcomeCache:
        """Another parent's store of this kind (a composite child simulated for this parent): its learner's cache, checked."""
        return selection.learner_store()

    def plan(self, node: NodeModel) -> NodeModel:
        """The leaf task's node to simulate: planned in place (the learner's path)."""
        node.plan()
        return node

    def reuse(self, state: State) -> SolvedSMDP | None:
        """The last solved SMDP, if it serves ``state`` (complete, contains it, nothing dropped since)."""
        last = self.last
        if last is not None and last[0] == self.drops and len(last[1].smdp.frontier) == 0 and last[1].smdp.position(state) is not None:
            return last[1]
        return None

    def keep(self, state: State, solved: SolvedSMDP) -> None:
        """Keep a new solution: its SMDP for reuse, its values for the next warm start."""
        self.last = (self.drops, solved)
        if len(solved.q) == 0:
            return  # nothing was solved: no values to keep
        if len(self.values) > self.max_entries:
            self.values.clear()
        smdp = solved.smdp
        kept = np.ones(smdp.n_states, dtype=bool)
        kept[np.asarray(smdp.frontier, dtype=np.int64)] = False
        self.values.put(smdp.ids[kept], solved.values[kept], solved.reach[kept])


class QueryOverlay:
    """A query's copy-on-write view of an :class:`OutcomeCache`: it reads the learner's
    outcomes that the learner's next check keeps (``reads``: ``None`` all, ``FAILED`` all but
    the failed, ``ALL`` none), the learner's values (warm start) and its last SMDP where the
    learner would reuse it; the query's own simulations and solutions go to the overlay only."""

    def __init__(self, cache: OutcomeCache, reads: str | None, key: tuple) -> None:
        self.cache = cache
        self.reads = reads
        self.key = key
        self.entries: dict[Key, TaskOutcome] = {}
        self.values = cache.values  # read, never written
        self.solved: dict[State, SolvedSMDP] = {}
        self.simulations = 0  # the query's own, apart (never in the learner's figures)
        self.constructions = 0
        self.rows = RowTable()  # rows of what this overlay reads (never the learner's table)

    def get(self, key: Key) -> TaskOutcome | None:
        """The query's own outcome of ``key``, else the learner's where its next check keeps it."""
        hit = self.entries.get(key)
        if hit is None and self.reads is not ALL:
            hit = self.cache.entries.get(key)
            if hit is not None and self.reads is FAILED and key in self.cache.failed:
                return None
        return hit

    def put(self, key: Key, result: TaskOutcome) -> None:
        """Keep an outcome the query simulated (never in the learner's cache)."""
        self.entries[key] = result

    def of(self, selection: TaskSelection) -> QueryOverlay:
        """Another parent's store of this kind (a composite child simulated for this parent): its query overlay."""
        return selection.query_store()

    def plan(self, node: NodeModel) -> NodeModel:
        """The leaf task's node to simulate: a planned copy where re-plans are pending (see
        :meth:`NodeModel.planned`), so the learner plans only when it acts."""
        return node.planned()

    def reuse(self, state: State) -> SolvedSMDP | None:
        """The query's own solution from ``state``, else the learner's last where it serves."""
        solved = self.solved.get(state)
        if solved is None and self.reads is None:
            solved = self.cache.reuse(state)
        return solved

    def keep(self, state: State, solved: SolvedSMDP) -> None:
        """Keep the query's solution: for every state of a complete SMDP, else for ``state``."""
        if len(solved.smdp.frontier) == 0:
            self.solved.update(dict.fromkeys(solved.smdp.states, solved))
        else:
            self.solved[state] = solved


Store = OutcomeCache | QueryOverlay


# -- one parent's task selection ---------------------------------------------------------------------


class SimulatedOutcomes:
    """SimulateTask (Algorithm 3) of a parent's children as ConstructSMDP reads it (line 6),
    through one store (the learner's cache or a query's overlay), for one decision (the model
    does not change during it: each child's projection is computed once)."""

    def __init__(self, selection: TaskSelection, store: Store) -> None:
        self.selection = selection
        self.store = store
        self.features: list[Any] = [_UNSET] * len(selection.children)

    def __call__(self, state: State, i: int, simulate: bool = True, expand: bool = True) -> Row | None:
        """The :class:`Row` of (``state``, child ``i``), with full next states (see :data:`OutcomeFn`;
        ``expand`` False: as the store holds them, see :meth:`row`)."""
        result, features, new = self.outcome(state, i, simulate)
        if result is None:
            return None
        if not result.success:
            return Row(False, self.selection.core.v_max, [], _NO_WEIGHTS, new)
        mean, targets, weights = result.backup_terms(self.selection.core.gamma)
        if features is not None and expand:
            positions = self.selection.child_positions[i]  # the features as Python ints (fast list indexing)
            full = list(state)
            expanded = []
            for target in targets:
                for f, v in zip(positions, target):
                    full[f] = v
                expanded.append(tuple(full))
            targets = expanded
        return Row(True, mean, targets, weights, new)

    def projected(self, i: int) -> bool:
        """The outcome of child ``i`` is keyed by its features' values (see :meth:`projection`)
        and the construction kernel can key it so (:class:`ChildArrays`)."""
        return self.projection(i) is not None and bool(self.selection.child_arrays.codable[i])

    def row(self, state: State, i: int, simulate: bool) -> Row | None:
        """The :class:`Row` of (``state``, child ``i``), its targets the child's features' values
        where :meth:`projected`, else full states (``None`` as for :data:`OutcomeFn`)."""
        return self(state, i, simulate, expand=not self.projected(i))

    def projection(self, i: int) -> np.ndarray | None:
        """Features the outcome of child ``i`` depends on, or ``None`` (all of them).

        A leaf task's policy, rewards, termination and in-task factors read its own features
        only (Theorem 1: parents lie inside ``F_i``). If moreover every component outside the
        task keeps its value under the task's actions (see
        :meth:`PackedRootModel.static_factors`), the outcome is a function of the projected
        state: one simulation serves every state with the same values of ``F_i`` (eight
        objects: a delivery's route does not depend on where the other objects are).
        """
        features = self.features[i]
        if features is _UNSET:
            sel = self.selection
            outside = sel.outside.get(i)
            static = outside is not None and sel.core.packed.static_factors()[outside].all()
            features = self.features[i] = sel.child_features[i] if static else None
        return features

    def outcome(self, state: State, i: int, simulate: bool) -> tuple[TaskOutcome | None, np.ndarray | None, bool]:
        """(outcome of child ``i`` from ``state`` (``None``: not cached and not ``simulate``),
        the features its states hold (``None``: all), whether it was newly simulated)."""
        features = self.projection(i)
        key = ((state if features is None else self.selection.child_digits[i](state)), i)
        store = self.store
        hit = store.get(key)
        if hit is not None:
            return hit, features, False
        if not simulate:
            return None, features, False
        sel = self.selection
        core = sel.core
        child = sel.children[i]
        # The rollouts' seed is a function of what is simulated and of the learning history,
        # not a draw from the generator: a cache hit then consumes nothing, so a loaded model
        # (whose cache starts empty) and a query simulate exactly like the learner.
        seed_key = np.array([*key[0], i, sel.level, core.model.version, core.base_seed], dtype=np.int64)
        seed = zlib.crc32(seed_key.tobytes()) & 0x7FFFFFFF
        node = core.nodes.get(child.name)
        if node is not None:
            result = simulate_task(
                core.packed, store.plan(node), np.asarray(state), num_sim=core.num_sim, num_steps=core.num_steps,
                gamma=core.gamma, seed=seed, learned_termination=core.learned_termination,
            )
            if features is not None and result.success:
                result.states = result.states[:, features]
        else:  # a composite child: its own SMDP policy, through its store of the same kind
            composite = core.selections[child.name]
            result = composite.simulate(state, seed, store.of(composite))
        store.put(key, result)
        store.simulations += 1
        return result, features, True


class TaskSelection:
    """The task-selection SMDP of one parent node (Algorithm 2 over Algorithm 3's outcomes).

    The learner's path (:meth:`choose`) reads and writes its :class:`OutcomeCache`; the query
    path (:meth:`query_choice`, for ``predict``) reads it through a :class:`QueryOverlay` and
    writes none of it, so queries never change what is learned. Both share the applicability
    memo (a pure function of the state).

    :param core: the learner (model, node models, parameters, random generator)
    :param parent: the parent node's name (``"root"`` or a composite task)
    :param selector: how this parent picks its child (its mode's :class:`Selector`)
    """

    outcomes_class: type = SimulatedOutcomes  # SimulateTask through a store
    refresh = True  # the model epoch's cache rules apply (see OutcomeCache)

    def __init__(self, core: Learner, parent: str, selector: Selector | None = None) -> None:
        self.core = core
        h = core.hierarchy
        self.parent = parent
        self.selector = selector if selector is not None else SELECTION_MODES["simulation"]
        self.level = 0 if parent == "root" else 1 + [n.name for n in h.nodes].index(parent)
        self.children: list[Task] = [h.node(c) for c in (h.root if parent == "root" else h.node(parent).children) if isinstance(h.node(c), Task)]
        self.names = [c.name for c in self.children]
        self.goal = h.goal if parent == "root" else h.node(parent).goal
        # goal-directed ties (sb3_csrl.planning) where the parent has a goal to reach
        self.goal_directed = bool(core.goal_directed and self.goal is not None)
        self.slack, self.reach_slack = goal_slacks(core.tol, core.gamma) if self.goal_directed else (1e-9, 1e-9)
        self.pseudo_reward = None if parent == "root" else h.node(parent).pseudo_reward
        goal_features = condition_features(self.goal)
        self.goal_table = None if goal_features is None else truth_table(  # finished's, where the goal reads few features
            lambda cols, n: condition_mask(self.goal, cols, n), list(h.features), h.nvec, [h.feature_index(f) for f in goal_features]
        )
        self.cache = OutcomeCache(core.max_cache, self.refresh)
        # pure memo: state -> id, its (applicable, finished); a clearing keeps the warm-start values' states
        self.states = StateIndex(self, len(h.features), len(self.children), wide=int(np.max(h.nvec, initial=0)) > 2**31 - 1)
        self.states.kept = self.cache.values
        self.child_features = [np.array(h.node_features(c.name), dtype=np.int64) for c in self.children]
        self.child_positions = [features.tolist() for features in self.child_features]
        # a state's values of each child's features, as a tuple (a projected outcome's key)
        self.child_digits = [
            operator.itemgetter(*f) if len(f) > 1 else (lambda state, f=tuple(f): tuple(state[g] for g in f)) for f in self.child_positions
        ]
        self.child_arrays = _child_arrays(self.child_features, np.asarray(h.nvec, dtype=np.int64))
        self.outside: dict[int, np.ndarray] = {}  # leaf child -> factor ids outside its features (structure)
        if self.refresh:
            packed = core.packed
            for i, child in enumerate(self.children):
                node = core.nodes.get(child.name)
                if node is not None:
                    in_task = {c.index for c in node.components}
                    self.outside[i] = np.unique(
                        [packed.factor_id[a, k] for a in node.actions.tolist() for k in range(packed.n_components) if k not in in_task]
                    ).astype(np.int64)

    @property
    def simulations(self) -> int:
        """The learner's simulations (queries' are not counted)."""
        return self.cache.simulations

    @property
    def constructions(self) -> int:
        """The learner's SMDP constructions."""
        return self.cache.constructions

    # -- applicability ----------------------------------------------------------------------

    def applicable(self, states: np.ndarray) -> np.ndarray:
        """Mask [N, n_children]: the child can start (see :meth:`Hierarchy.can_start`)."""
        return self.core.hierarchy.can_start(self.children, states)

    def finished(self, states: np.ndarray) -> np.ndarray:
        """Mask [N]: the parent's goal holds (its SMDP ends there)."""
        if self.goal is None:
            return np.zeros(states.shape[0], dtype=bool)
        if self.goal_table is not None:
            return self.goal_table(states)
        return condition_mask(self.goal, self.core.hierarchy.columns(np.asarray(states, dtype=np.int64)), states.shape[0])

    def masks(self, state: State) -> tuple[np.ndarray, bool]:
        """(applicable children, parent goal holds) at one state; the conditions never change,
        so this is memoized (bounded like the cache)."""
        index = self.states
        index.bound(self.core.max_cache)
        sid = index.intern(state)
        index.fill()
        return index.applicable[sid], bool(index.finished[sid])

    def masks_of(self, states: list[State]) -> list[tuple[np.ndarray, bool]]:
        """:meth:`masks` of many states, the missing ones computed in one vectorized call
        (ConstructSMDP's ``applicable_fn``)."""
        index = self.states
        index.bound(self.core.max_cache)
        ids = [index.intern(st) for st in states]
        index.fill()
        finished = index.finished[ids].tolist()
        return [(index.applicable[sid], fin) for sid, fin in zip(ids, finished)]

    def applicable_children(self, state: State) -> np.ndarray:
        """Indices of the children that can start in ``state``."""
        return np.flatnonzero(self.masks(state)[0])

    # -- the stores: the learner's cache, checked, or a query's overlay of it ---------------------

    def learner_store(self) -> OutcomeCache:
        """The learner's cache, checked against the model as it stands (see :class:`OutcomeCache`)."""
        core = self.core
        return self.cache.check(core.model.epoch, core.steps // core.smdp_refresh)

    def query_store(self) -> QueryOverlay:
        """A query's overlay of the learner's cache (see :class:`QueryOverlay`)."""
        core = self.core
        return self.cache.overlay(core.model.epoch, core.steps // core.smdp_refresh)


    # -- outcomes (Algorithm 3, with recursion for composite children) -------------------------

    def outcome(self, state: State, i: int) -> TaskOutcome:
        """The learner's outcome of running child ``i`` from ``state``, with full final states
        (simulated if not cached)."""
        result, features, _ = self.outcomes_class(self, self.learner_store()).outcome(state, i, True)
        if features is None or not result.success:
            return result
        states = np.repeat(np.asarray([state], dtype=np.int64), len(result.returns), axis=0)
        states[:, features] = result.states
        return TaskOutcome(True, states, result.durations, result.returns, result.ended)

    def _full_state(self, state: State, i: int, result: TaskOutcome, k: int) -> State:
        """Rollout ``k``'s final state as a full state."""
        values = result.states[k].tolist()
        if len(values) == len(state):
            return tuple(values)
        full = list(state)
        for f, v in zip(self.child_features[i], values):
            full[f] = v
        return tuple(full)

    def simulate(self, state: State, seed: int, store: Store) -> TaskOutcome:
        """Roll out this node's own SMDP policy (a composite child at the level above), reading
        and writing ``store`` (this node's)."""
        core = self.core
        outcomes = self.outcomes_class(self, store)
        rng = np.random.default_rng(seed)
        n_sim = core.num_sim
        F = len(state)
        out_states = np.zeros((n_sim, F), dtype=np.int64)
        out_dur = np.zeros(n_sim, dtype=np.int64)
        out_ret = np.zeros(n_sim)
        out_ended = np.zeros(n_sim, dtype=bool)
        deterministic = True
        policy: dict[State, int] = {}
        for n in range(n_sim):
            s, ret, disc, steps, ended = state, 0.0, 1.0, 0, False
            while not (ended or self.masks(s)[1]):
                if s not in policy:
                    if not self.masks(s)[0].any():
                        break  # no child can start: the composite task ends here
                    policy.update(self.policy_from(s, store))
                i = policy.get(s)
                if i is None:
                    break  # no child can start: the composite task ends here
                result, _, _ = outcomes.outcome(s, i, True)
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

    def solve_settings(self) -> SolveSettings:
        """:func:`solve_smdp`'s settings for this parent."""
        core = self.core
        return SolveSettings(
            core.v_max, core.tol, self.goal_directed, self.slack, self.reach_slack, core.tol * (1.0 - core.gamma), core.reach_unknown,
        )

    def start_values(self, smdp: SMDP, warm: WarmValues) -> StartValues:
        """:func:`solve_smdp`'s start for an SMDP just built by :func:`construct_indexed`: the
        values ``warm`` holds (earlier solutions; 0 if none), and where the SMDP ends 0 (the
        parent's pseudo-reward at its goal), with a reach of 1 at the parent's goal and 0 elsewhere."""
        n = smdp.n_states
        values, reach = warm.get(smdp.ids)  # warm start (and the frontier's value)
        ends = smdp.ends()
        values[ends] = 0.0  # no applicable child, or the parent's goal: the SMDP ends there
        reach[ends] = 0.0
        if self.goal_directed or self.pseudo_reward is not None:
            end_idx = np.flatnonzero(ends)
            at_goal = np.zeros(n, dtype=bool)
            at_goal[end_idx] = self.states.finished[smdp.ids[end_idx]]  # every state of the SMDP has its masks
            reach[at_goal] = 1.0
            if self.pseudo_reward is not None and at_goal.any():
                states = smdp.digits[at_goal].astype(np.int64)
                values[at_goal] = pseudo_reward_values(self.pseudo_reward, self.core.hierarchy.columns(states), len(states))
        return StartValues(values, reach)

    def solved(self, state: State, store: Store | None = None) -> SolvedSMDP:
        """The solved SMDP to act on from ``state`` (Algorithm 2, then its solution), through
        ``store`` (default: the learner's cache): the store's reusable one, else a new one."""
        store = self.learner_store() if store is None else store
        solved = store.reuse(state)
        if solved is None:
            store.constructions += 1
            core = self.core
            budget = Budget(core.max_smdp_states, VISIT_FACTOR * core.max_smdp_states)
            self.states.bound(core.max_cache)
            smdp = construct_indexed(state, self.outcomes_class(self, store), self.states, store.rows, self.child_arrays, budget)
            solved = solve_smdp(smdp, self.start_values(smdp, store.values), self.solve_settings())
            store.keep(state, solved)
        return solved

    def policy_from(self, state: State, store: Store) -> dict[State, int]:
        """Greedy child in every expanded state of the SMDP constructed from ``state``."""
        solved = self.solved(state, store)
        greedy = solved.greedy()
        return dict(zip(solved.smdp.states_at(list(greedy)), greedy.values()))

    def best_child(self, state: State, store: Callable[[], Store]) -> int | None:
        """Index of the child to run from ``state``: a unique applicable child directly,
        otherwise the greedy action of the SMDP constructed from ``state`` through ``store()``
        (obtained only then)."""
        candidates = np.flatnonzero(self.masks(state)[0])
        if len(candidates) == 0:
            return None
        if len(candidates) == 1:
            return int(candidates[0])
        solved = self.solved(state, store())
        return solved.greedy_at(solved.smdp.position(state))

    def choose(self, state: State) -> str | None:
        """The child task to run next from the real ``state`` (``None``: none can start), as
        this parent's selector says (Algorithm 1, line 19)."""
        i = self.selector.choose(self, state)
        return None if i is None else self.names[i]

    def query_choice(self, state: State) -> str | None:
        """The child :meth:`choose` would run from ``state`` as the model stands, without
        changing the learner (``predict``): the selector's query, which draws nothing."""
        i = self.selector.query(self, state)
        return None if i is None else self.names[i]


class ExecutedOutcomes:
    """SMDP-RMAX's outcomes as ConstructSMDP reads them: each (state, child) pair's real
    executions, unknown (worth ``v_max``) below ``smdp_m`` of them. Nothing is simulated."""

    def __init__(self, selection: ExecutedTaskSelection, store: Store) -> None:
        self.selection = selection
        self.store = store

    def __call__(self, state: State, i: int, simulate: bool = True) -> Row:
        """The :class:`Row` of (``state``, child ``i``) (always available: nothing to simulate)."""
        result, _, _ = self.outcome(state, i, simulate)
        if not result.success:
            return Row(False, self.selection.core.v_max, [], _NO_WEIGHTS, False)
        mean, targets, weights = result.backup_terms(self.selection.core.gamma)
        return Row(True, mean, targets, weights, False)

    def projected(self, i: int) -> bool:
        """Never: the executions are kept per full state."""
        return False

    def row(self, state: State, i: int, simulate: bool) -> Row:
        """The :class:`Row` of (``state``, child ``i``), full states (see :meth:`__call__`)."""
        return self(state, i, simulate)

    def outcome(self, state: State, i: int, simulate: bool) -> tuple[TaskOutcome, None, bool]:
        """(the executions' outcome of child ``i`` from ``state``, ``None``: full states, False)."""
        key = (state, i)
        hit = self.store.get(key)
        if hit is not None:
            return hit, None, False
        runs = self.selection._records.get(key, [])
        if len(runs) < self.selection.core.smdp_m:
            return _UNKNOWN, None, False
        result = TaskOutcome(
            True,
            np.asarray([r[0] for r in runs], dtype=np.int64),
            np.asarray([r[1] for r in runs], dtype=np.int64),
            np.asarray([r[2] for r in runs], dtype=np.float64),
            np.asarray([r[3] for r in runs], dtype=bool),
        )
        self.store.put(key, result)  # a function of the frozen records alone
        return result, None, False


class ExecutedTaskSelection(TaskSelection):
    """SMDP-RMAX task selection (Brunskill & Li 2014): the SMDP learned from real executions.

    The task models are CSRL's (Theorem 1); only the task-selection SMDP differs. A (state,
    child) pair is known after ``smdp_m`` real executions of the child from that state;
    its parameters are then the executions' mean discounted reward and the empirical
    distribution of terminating states and durations. Unknown pairs are worth ``v_max``
    (R-MAX), so the agent goes and runs them. Like R-MAX, a known pair's model is frozen:
    later executions are not counted, which also bounds the memory per pair.
    """

    outcomes_class = ExecutedOutcomes
    refresh = False  # outcomes change only when an execution is recorded

    def __init__(self, core: Learner, parent: str, selector: Selector | None = None) -> None:
        super().__init__(core, parent, selector)
        self._records: dict[Key, list[tuple[State, int, float, bool]]] = {}
        self.executions = 0

    def record(self, state: State, child: str, ret: float, duration: int, end: State, ended: bool) -> None:
        """Count one real execution of ``child`` from ``state``."""
        i = self.names.index(child)
        runs = self._records.setdefault((state, i), [])
        self.executions += 1
        if len(runs) >= self.core.smdp_m:
            return  # known: frozen
        runs.append((end, int(duration), float(ret), bool(ended)))
        self.cache.forget((state, i))

    def simulate(self, state: State, seed: int, store: Store) -> TaskOutcome:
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

    def check_arrays(self, arrays: dict[str, np.ndarray]) -> None:
        """Refuse executions no learner could have recorded: whole durations and counts, finite
        returns, children of this parent, one start and end state of every feature per execution."""
        for key in ("start", "child", "end", "duration", "ret", "ended", "executions"):
            if key not in arrays:
                raise ValueError(f"smdp.{self.parent}.{key} is missing")
        for key in ("duration", "executions"):
            check_saved(f"smdp.{self.parent}.{key}", arrays[key], 0, integer=True)
        check_saved(f"smdp.{self.parent}.ret", arrays["ret"])
        child = check_saved(f"smdp.{self.parent}.child", arrays["child"], 0, len(self.names) - 1, integer=True)
        n, F = len(child), len(self.core.hierarchy.features)
        for key in ("start", "end"):
            if np.shape(arrays[key]) != (n, F):
                raise ValueError(f"smdp.{self.parent}.{key} has shape {np.shape(arrays[key])}, expected {(n, F)}")
        for key in ("duration", "ret", "ended"):
            if np.shape(arrays[key]) != (n,):
                raise ValueError(f"smdp.{self.parent}.{key} has shape {np.shape(arrays[key])}, expected ({n},): one entry per execution")

    def load_arrays(self, arrays: dict[str, np.ndarray], checked: bool = False) -> None:
        """Restore the executions of :meth:`state_arrays` (checked first, :meth:`check_arrays`,
        unless the caller ``checked`` them)."""
        if not checked:
            self.check_arrays(arrays)
        self._records.clear()
        for start, i, end, dur, ret, ended in zip(
            arrays["start"].tolist(), arrays["child"].tolist(), arrays["end"].tolist(),
            arrays["duration"].tolist(), arrays["ret"].tolist(), arrays["ended"].tolist(),
        ):
            self._records.setdefault((tuple(start), i), []).append((tuple(end), dur, ret, bool(ended)))
        self.executions = int(np.asarray(arrays["executions"]).reshape(-1)[0])
        self.cache.forget()


# -- one selector per task-selection mode ----------------------------------------------------------


class Selector:
    """One task-selection mode (``CSRL(task_selection=...)``): how a parent picks its child
    while learning (:meth:`choose`, Algorithm 1 line 19) and in a query (:meth:`query`, for
    ``predict``: draws nothing, changes nothing), and what else depends on the mode. The core
    builds its parents' selections with the mode's ``selection`` class, once."""

    doc = ""  # what the mode does, one line (the docs' list is checked against these)
    deployed = "simulation"  # the mode of the deployment policy (predict(deterministic=True))
    selection: type[TaskSelection] = TaskSelection  # the parent's selection class
    draws = False  # acting draws from the learner's generator
    needs_leaf_roots = False  # the root's children must be leaf tasks

    def choose(self, sel: TaskSelection, state: State) -> int | None:
        """The child index to run from the real ``state`` (``None``: none can start)."""
        raise NotImplementedError

    def query(self, sel: TaskSelection, state: State) -> int | None:
        """The child index :meth:`choose` would pick, as a pure query (default: the same)."""
        return self.choose(sel, state)

    def task_ended(self, sel: TaskSelection, start: State, child: str, ret: float, duration: int, end: Sequence[int], ended: bool) -> None:
        """A real execution of ``child`` from ``start`` ended in ``end`` (only SMDP-RMAX learns from it)."""


class SimulatedSelector(Selector):
    """The greedy child of the task-selection SMDP (a unique applicable child directly)."""

    doc = (
        "the task-selection SMDP of Algorithms 2 and 3, its parameters simulated on the learned task models "
        "(a unique applicable task is taken directly)"
    )

    def choose(self, sel: TaskSelection, state: State) -> int | None:
        return sel.best_child(state, sel.learner_store)

    def query(self, sel: TaskSelection, state: State) -> int | None:
        return sel.best_child(state, sel.query_store)


class ExecutedSelector(SimulatedSelector):
    """SMDP-RMAX: the same greedy choice, the SMDP learned from the executions it records."""

    doc = "SMDP-RMAX: the task-selection SMDP learned from real task executions (Brunskill & Li 2014)"
    selection = ExecutedTaskSelection

    def task_ended(self, sel: TaskSelection, start: State, child: str, ret: float, duration: int, end: Sequence[int], ended: bool) -> None:
        sel.record(start, child, ret, duration, tuple(int(v) for v in end), ended)


class RandomSelector(Selector):
    """Uniform among the applicable children (the learner's generator); a query takes the first."""

    doc = "uniform among the applicable tasks (the paper's Random baselines)"
    draws = True

    def choose(self, sel: TaskSelection, state: State) -> int | None:
        candidates = sel.applicable_children(state)
        return None if len(candidates) == 0 else int(sel.core.rng.choice(candidates))

    def query(self, sel: TaskSelection, state: State) -> int | None:
        candidates = sel.applicable_children(state)
        return None if len(candidates) == 0 else int(candidates[0])


class FixedOrderSelector(Selector):
    """The first applicable child in the root's ``task_order`` (a list of names, or a callable
    ``state dict -> name``); composite tasks use their children's order."""

    doc = "the first applicable task in task_order (a list of root tasks, or a callable state dict -> name)"
    deployed = "fixed_order"

    def choose(self, sel: TaskSelection, state: State) -> int | None:
        applicable = sel.masks(state)[0]
        order = sel.core.task_order if sel.parent == "root" else None
        if callable(order):
            features = sel.core.hierarchy.feature_names
            name = order(dict(zip(features, state)))
            if name is None:
                return None
            if name not in sel.names or not applicable[sel.names.index(name)]:
                raise ValueError(
                    f"task_order chose {name!r} in state {dict(zip(features, state))}, but it is not an applicable "
                    f"child of {sel.parent!r} there (applicable: {[n for n, ok in zip(sel.names, applicable) if ok]})"
                )
            return sel.names.index(name)
        for name in order if order is not None else sel.names:
            if name not in sel.names:
                raise ValueError(f"task_order names {name!r}, which is not a child of {sel.parent!r} ({sel.names})")
            if applicable[sel.names.index(name)]:
                return sel.names.index(name)
        return None


class InputSetsSelector(Selector):
    """The one child whose input set holds (and goal does not); two are an error."""

    doc = "the one task whose input set holds (overlapping input sets are refused)"
    deployed = "input_sets"
    needs_leaf_roots = True

    def choose(self, sel: TaskSelection, state: State) -> int | None:
        candidates = sel.applicable_children(state)
        if len(candidates) > 1:
            names = sel.core.hierarchy.feature_names
            raise ValueError(
                f"tasks {[sel.names[i] for i in candidates]} can all start in state {dict(zip(names, state))}; "
                f"selection by input sets needs exactly one (make the input sets disjoint)"
            )
        return None if len(candidates) == 0 else int(candidates[0])


SELECTION_MODES: dict[str, Selector] = {
    "simulation": SimulatedSelector(),
    "smdp_rmax": ExecutedSelector(),
    "random": RandomSelector(),
    "fixed_order": FixedOrderSelector(),
    "input_sets": InputSetsSelector(),
}
"""Every task-selection mode, by name: the one place a mode is defined (``TASK_SELECTIONS``,
the deployment policy's modes and the acting generator's use are read from it)."""
