"""The counts of the factored model (Algorithm 1, lines 11-15 and 25-28), packed for compiled updates.

- :class:`TransitionCounts` holds, for one component ``C_k`` and one action (or the
  default action), a count ``n(P_{k,a}, a)`` per parent value and the empirical
  distribution of the component's next value. Only parent values that were seen take
  memory.
- :class:`RewardCounts` holds, per action and value ``u`` of the action's reward features
  (see :meth:`Hierarchy.reward_parent`), the mean reward and, per value ``u'`` of the same
  features in the next state, the probability that the episode ends.
- :class:`CountStore` holds the arrays of many tables of one kind, one row per parent value
  seen by any of them (row 0: the "never seen" sentinel every table shares), and their dense
  parent -> row indexes concatenated. A model's tables share one store, so one compiled call
  (:func:`count_step`) counts a whole step, and simulation reads the counts
  where they are, without packing them again.

Each count update is one compiled function (:func:`count_transition`, :func:`count_reward`),
called alike by a table's :meth:`add` and by the step kernel: one implementation of the rules.
"""

from __future__ import annotations

from typing import Any

import numba
import numpy as np
from numba import njit, types
from numba.experimental import structref

DENSE_INDEX_LIMIT = 1 << 22
"""Parent domains up to this size get a dense parent -> row index (4 bytes a value);
larger ones (a component only the root owns, say) a sorted index of the seen values."""

REPLAN_DELTA = 0.01
"""A known row's published model (the one planners read) is updated when the counts' has
moved more than this since (L1 for a distribution; for a mean reward, times the largest
reward seen in the row); each such update re-plans."""

NO_SLOT = -1
"""What a count function returns when the row has no free slot for a new value (nothing was
counted: the caller widens the store and counts again)."""

CHANGED, STRUCTURAL = 1, 2
"""Flags a count function returns: the row's published model changed; the row became known
(a fictitious pair is gone, rather than a known one re-weighted)."""


def check_saved(name: str, value: Any, low: float | None = None, high: float | None = None, integer: bool = False) -> np.ndarray:
    """A saved array as numpy, refused (a ValueError naming it) if it holds a non-finite
    value, a fraction where counts are whole, or a value outside ``[low, high]``."""
    array = np.asarray(value)
    if array.dtype.kind not in "iubf":
        raise ValueError(f"{name} holds {array.dtype} values, not numbers")
    if array.dtype.kind == "f" and not np.all(np.isfinite(array)):
        raise ValueError(f"{name} holds a value that is not finite (NaN or infinite)")
    if integer and array.dtype.kind == "f":
        raise ValueError(f"{name} holds fractions where counts are whole numbers")
    if array.size and low is not None and array.min() < low:
        raise ValueError(f"{name} holds {array.min()}, below {low}")
    if array.size and high is not None and array.max() > high:
        raise ValueError(f"{name} holds {array.max()}, above {high}")
    return array


# -- the compiled count updates (one per kind of table) --------------------------------------------


@njit(cache=True)
def pairwise_sum(a: np.ndarray, start: int, n: int) -> float:
    """``a[start:start + n].sum()`` as numpy sums float64 (pairwise, 8 accumulators), so that
    a compiled update publishes exactly what the array expression did."""
    if n < 8:
        res = 0.0
        for i in range(start, start + n):
            res += a[i]
        return res
    if n <= 128:
        r0, r1, r2, r3 = a[start], a[start + 1], a[start + 2], a[start + 3]
        r4, r5, r6, r7 = a[start + 4], a[start + 5], a[start + 6], a[start + 7]
        i = 8
        while i < n - (n % 8):
            r0 += a[start + i]
            r1 += a[start + i + 1]
            r2 += a[start + i + 2]
            r3 += a[start + i + 3]
            r4 += a[start + i + 4]
            r5 += a[start + i + 5]
            r6 += a[start + i + 6]
            r7 += a[start + i + 7]
            i += 8
        res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
        while i < n:
            res += a[start + i]
            i += 1
        return res
    half = n // 2
    half -= half % 8
    return pairwise_sum(a, start, half) + pairwise_sum(a, start + half, n - half)


@njit(cache=True, inline="always")
def find_slot(values, counts, row, value):
    """``(slot, used)``: the slot of ``value`` in the row (-1: not seen from it) and the slots the
    row uses (they fill in order: the first empty one ends them)."""
    slot = -1
    used = 0
    for j in range(counts.shape[1]):
        if counts[row, j] == 0:
            break
        if slot < 0 and values[row, j] == value:
            slot = j
        used += 1
    return slot, used


@njit(cache=True, inline="always")
def claim_slot(values, row, value, used, t, width):
    """Put a value first seen from the row in its first free slot ``used`` (the table ``t``'s
    width grows with it); returns the slot."""
    values[row, used] = value
    if used + 1 > width[t]:
        width[t] = used + 1
    return used


@njit(cache=True, inline="always")
def count_transition(t, row, value, m, delta, arrays) -> int:
    """Count one transition of table ``t`` from its row ``row`` to next value ``value``
    (Algorithm 1, lines 26-27). Returns ``NO_SLOT`` (nothing counted) when the row has no
    free slot for a new value, else flags: ``CHANGED`` when the published distribution
    changed (the row became known, or moved by more than ``delta`` in L1), ``STRUCTURAL``
    when the row became known now. ``arrays``: the store's :class:`TransitionArrays`."""
    s = arrays  # a TransitionArrays: each array read where it is used
    n = s.total[row]
    slot, used = find_slot(s.values, s.counts, row, value)
    if slot < 0 and used == s.counts.shape[1]:
        return NO_SLOT
    deterministic_so_far = slot == 0 and used == 1
    flags = STRUCTURAL if n + 1 == m else 0
    if slot < 0:
        slot = claim_slot(s.values, row, value, used, t, s.width)
        used += 1
    s.counts[row, slot] += 1
    s.total[row] = n + 1
    if n + 1 < m or (deterministic_so_far and n >= m):
        return flags  # still unknown, or a known row that only ever saw this value
    for j in range(used):
        s.scratch[j] = s.counts[row, j] / (n + 1)
    if not s.known[row]:
        s.known[row] = True
        s.n_known[t] += 1
    else:
        for j in range(used):
            s.scratch[used + j] = abs(s.scratch[j] - s.probs[row, j])
        if pairwise_sum(s.scratch, used, used) <= delta:
            return flags  # the published distribution stands (within delta in L1)
    for j in range(used):
        s.probs[row, j] = s.scratch[j]
    return flags | CHANGED


@njit(cache=True, inline="always")
def count_reward(t, row, reward, terminated, outcome, m, delta, learned_termination, arrays) -> int:
    """Count one step of reward table ``t`` (an action's) from row ``row`` (a value ``u`` of the
    reward features) that paid ``reward`` and landed on ``outcome`` (their next value), ending
    the episode if ``terminated``. Returns ``NO_SLOT`` (nothing counted) when the row has no
    free slot for a new outcome, else ``CHANGED`` when the published reward or termination
    changed (``| STRUCTURAL``: the row became known now). ``arrays``: the store's :class:`RewardArrays`."""
    s = arrays  # a RewardArrays: each array read where it is used
    slot, used = find_slot(s.outcomes, s.outcome_n, row, outcome)
    if slot < 0 and used == s.outcome_n.shape[1]:
        return NO_SLOT
    n = s.total[row] + 1
    s.total[row] = n
    s.reward_sum[row] += reward
    scale = max(s.reward_scale[row], abs(reward))
    s.reward_scale[row] = scale
    s.done_sum[row] += terminated
    if slot < 0:
        slot = claim_slot(s.outcomes, row, outcome, used, t, s.width)
        used += 1
    s.outcome_n[row, slot] += 1
    s.outcome_done[row, slot] += terminated
    if n < m:
        return 0  # still unknown
    mean = s.reward_sum[row] / n
    marginal = s.done_sum[row] / n
    if s.known[row]:
        stands = abs(mean - s.mean_reward[row]) <= delta * scale
        if stands and learned_termination:  # else the end is the root goal's: its counts change no plan
            published_marginal = s.done_prob[row]
            stands = abs(marginal - published_marginal) <= delta
            for j in range(used):  # an outcome not published from the row uses the row's marginal
                in_use = s.outcome_prob[row, j] if s.outcome_published[row, j] else published_marginal
                if stands and abs(s.outcome_done[row, j] / s.outcome_n[row, j] - in_use) > delta:
                    stands = False
        if stands:
            return 0  # the published reward and termination stand
        flags = CHANGED
    else:
        s.known[row] = True
        s.n_known[t] += 1
        flags = CHANGED | STRUCTURAL
    s.mean_reward[row] = mean
    s.done_prob[row] = marginal
    for j in range(used):
        s.outcome_prob[row, j] = s.outcome_done[row, j] / s.outcome_n[row, j]
        s.outcome_published[row, j] = True
    return flags


# -- storage -------------------------------------------------------------------------------------


class CountStore:
    """The arrays of the tables of one kind (transitions, or rewards) that a model owns.

    Rows are allocated on first sight of a parent value of any table; row 0 is the sentinel
    ("never seen": no counts, unknown) every table's index points to by default. Per-row
    arrays (``row_fields``) are 1-D, per-slot ones (``slot_fields``: one slot per next value
    or outcome seen from the row) 2-D with a width shared by all tables; each table's own
    width (the most slots one of its rows uses) is ``width[t]``, what it saves. Tables with a
    dense index hold a slice of :attr:`index`. Arrays are replaced (never resized in place)
    when they grow, so a table reads them through the store.
    """

    def __init__(self, row_fields: dict[str, Any], slot_fields: dict[str, Any], index_size: int = 0) -> None:
        self.row_fields = {"total": np.int64, "known": np.bool_, **row_fields}
        self.slot_fields = dict(slot_fields)
        self.used = np.ones(1, dtype=np.int64)  # rows in use (row 0: the sentinel); an array, so the step kernel can allocate
        for name, dtype in self.row_fields.items():
            setattr(self, name, np.zeros(16, dtype=dtype))
        for name, dtype in self.slot_fields.items():
            setattr(self, name, np.zeros((16, 1), dtype=dtype))
        # the dense indexes of the tables, concatenated; ``index_size``: their total domain, when
        # known, so that the index is allocated once (it can be most of a model's memory)
        self.index = np.zeros(index_size, dtype=np.int32)
        self._index_used = 0
        self.n_tables = 0
        self.n_known = np.zeros(4, dtype=np.int64)  # per table
        self.width = np.ones(4, dtype=np.int64)  # per table
        self.generation = 0  # bumped whenever an array is replaced (a packing of them is stale)
        self.scratch = np.zeros(2, dtype=np.float64)  # the transition update's two rows of floats
        self._compiled: tuple[int, type, Any] | None = None  # (generation, class, the arrays as one compiled object)

    def add_table(self, domain: int, dense: bool) -> tuple[int, int]:
        """A new table: its id and the start of its dense index (-1 without one)."""
        t = self.n_tables
        self.n_tables += 1
        if t >= len(self.n_known):
            self.n_known = np.concatenate([self.n_known, np.zeros(len(self.n_known), dtype=np.int64)])
            self.width = np.concatenate([self.width, np.ones(len(self.width), dtype=np.int64)])
            self.generation += 1
        if not dense:
            return t, -1
        start = self._index_used
        if start + domain > len(self.index):
            grown = np.zeros(max(start + domain, 2 * len(self.index)), dtype=np.int32)
            grown[:start] = self.index[:start]
            self.index = grown
            self.generation += 1
        self._index_used = start + domain
        return t, start

    def compiled(self, kind: type) -> Any:
        """The store's arrays as one compiled object of class ``kind`` (:class:`TransitionArrays`
        or :class:`RewardArrays`), built again when an array was replaced."""
        held = self._compiled
        if held is None or held[0] != self.generation or held[1] is not kind:
            held = self._compiled = (self.generation, kind, kind(*(getattr(self, name) for name in kind.fields)))
        return held[2]

    def __getstate__(self) -> dict[str, Any]:
        """A copy or a pickle leaves the compiled object out (numba's objects neither pickle nor copy)."""
        state = self.__dict__.copy()
        state["_compiled"] = None
        return state

    @property
    def n_rows(self) -> int:
        """Rows allocated, the sentinel included."""
        return int(self.used[0])

    def new_row(self) -> int:
        """Allocate a row (all zeros), growing the arrays by doubling."""
        self.reserve(1)
        row = int(self.used[0])
        self.used[0] = row + 1
        return row

    def new_rows(self, n: int) -> np.ndarray:
        """Allocate ``n`` consecutive rows (all zeros) at once: the rows ``n`` calls of
        :meth:`new_row` would give."""
        self.reserve(n)
        start = int(self.used[0])
        self.used[0] = start + n
        return np.arange(start, start + n, dtype=np.int64)

    def reserve(self, rows: int) -> None:
        """Room for ``rows`` more rows (the arrays double until they fit)."""
        needed = int(self.used[0]) + rows
        if needed > len(self.total):
            size = len(self.total)
            while size < needed:
                size *= 2
            for name in (*self.row_fields, *self.slot_fields):
                array = getattr(self, name)
                grown = np.zeros((size,) + array.shape[1:], dtype=array.dtype)
                grown[: array.shape[0]] = array
                setattr(self, name, grown)
            self.generation += 1

    def widen(self, width: int) -> None:
        """Give every row at least ``width`` slots (a table's row saw one more value)."""
        pad = width - getattr(self, next(iter(self.slot_fields))).shape[1]
        if pad > 0:
            for name in self.slot_fields:
                setattr(self, name, np.pad(getattr(self, name), ((0, 0), (0, pad))))
            self.scratch = np.zeros(2 * width, dtype=np.float64)
            self.generation += 1

    @property
    def slots(self) -> int:
        """The slots of every row (the widest table's width, or more)."""
        return getattr(self, next(iter(self.slot_fields))).shape[1]

    @property
    def layout(self) -> tuple[Any, ...]:
        """What two stores must share for one to copy the other's rows: their tables and fields."""
        return self.n_tables, self._index_used, tuple(self.row_fields), tuple(self.slot_fields)

    def copy_rows(self, other: CountStore) -> None:
        """Take another store's rows, arrays copied (a deployment copy's counts, see
        :meth:`sb3_csrl.model.FactoredModel.copy_counts`, which checks that the two have one
        :attr:`layout`). The dense index is left to the tables (:meth:`_Rows.copy_rows`): only
        its entries in use."""
        for name in (*self.row_fields, *self.slot_fields):
            setattr(self, name, getattr(other, name).copy())
        self.used = other.used.copy()
        self.n_known, self.width = other.n_known.copy(), other.width.copy()
        self.scratch = np.zeros_like(other.scratch)
        self.generation += 1


class _Rows:
    """A table of rows allocated on first sight of a parent value, in a :class:`CountStore`
    (its own unless given one), with a vectorized value -> row look-up.

    Row 0 is the store's sentinel for "never seen" (unknown, no counts); the rows of a table
    are its store's rows, in the order its parent values were first seen (:meth:`rows`).
    """

    _row_fields: dict[str, Any] = {}
    _slot_fields: dict[str, Any] = {}

    def __init__(self, m: int, domain: int, store: CountStore | None = None) -> None:
        self.m = m
        self.domain = domain
        self.store = store if store is not None else CountStore(self._row_fields, self._slot_fields)
        self.t, self.index_start = self.store.add_table(domain, domain <= DENSE_INDEX_LIMIT)
        self._clear()

    def _clear(self) -> None:
        self.row_of: dict[int, int] = {}
        self._rows: list[int] = []
        self._rows_array = np.empty(0, dtype=np.int64)
        self._keys_array = np.empty(0, dtype=np.int64)
        self.sorted_keys = np.empty(0, dtype=np.int64)
        self.sorted_rows = np.empty(0, dtype=np.int64)
        self.store.n_known[self.t] = 0
        self.store.width[self.t] = 1

    def __getattr__(self, name: str) -> np.ndarray:
        """The store's arrays (``total``, ``known``, the per-row and per-slot fields)."""
        if name in type(self)._row_fields or name in type(self)._slot_fields or name in ("total", "known"):
            return getattr(self.store, name)
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    @property
    def dense(self) -> np.ndarray | None:
        """The dense parent value -> row index (``None`` for a domain above ``DENSE_INDEX_LIMIT``)."""
        if self.index_start < 0:
            return None
        return self.store.index[self.index_start : self.index_start + self.domain]

    @property
    def n_known(self) -> int:
        """Rows that are known (seen at least ``m`` times)."""
        return int(self.store.n_known[self.t])

    @property
    def width(self) -> int:
        """The most slots a row of this table uses (at least 1)."""
        return int(self.store.width[self.t])

    def __len__(self) -> int:
        return len(self.row_of)

    def rows(self) -> np.ndarray:
        """The table's rows in the store, in the order their parent values were first seen."""
        if len(self._rows_array) != len(self._rows):
            self._rows_array = np.array(self._rows, dtype=np.int64)
        return self._rows_array

    def keys(self) -> np.ndarray:
        """The parent values seen, in the order of :meth:`rows`."""
        if len(self._keys_array) != len(self.row_of):
            self._keys_array = np.fromiter(self.row_of, dtype=np.int64, count=len(self.row_of))
        return self._keys_array

    def _row(self, key: int) -> int:
        row = self.row_of.get(key)
        if row is not None:
            return row
        row = self.store.new_row()
        self.row_of[key] = row
        self._rows.append(row)
        if self.index_start >= 0:
            self.store.index[self.index_start + key] = row
        else:
            pos = np.searchsorted(self.sorted_keys, key)
            self.sorted_keys = np.insert(self.sorted_keys, pos, key)
            self.sorted_rows = np.insert(self.sorted_rows, pos, row)
        return row

    def _add_rows(self, keys: np.ndarray) -> None:
        """Rows for parent values never seen before, distinct, in their order: what
        :meth:`_row` does one value at a time (restoring saved counts row by row was most of a
        deployment twin's cost)."""
        rows = self.store.new_rows(len(keys))
        self.row_of.update(zip(keys.tolist(), rows.tolist()))
        self._rows.extend(rows.tolist())
        if self.index_start >= 0:
            self.store.index[self.index_start + keys] = rows
        else:
            all_keys = np.concatenate([self.sorted_keys, keys])
            all_rows = np.concatenate([self.sorted_rows, rows])
            order = np.argsort(all_keys, kind="stable")
            self.sorted_keys, self.sorted_rows = all_keys[order], all_rows[order]

    def record_row(self, key: int, row: int) -> None:
        """Record the row that :func:`count_step` gave a parent value seen for the first time
        (it wrote the dense index)."""
        self.row_of[key] = row
        self._rows.append(row)

    def lookup(self, keys: np.ndarray) -> np.ndarray:
        """Row of every parent value, 0 (the sentinel) where it was never seen."""
        if self.index_start >= 0:
            return self.dense[keys]
        if len(self.sorted_keys) == 0:
            return np.zeros(keys.shape, dtype=np.int64)
        pos = np.minimum(np.searchsorted(self.sorted_keys, keys), len(self.sorted_keys) - 1)
        return np.where(self.sorted_keys[pos] == keys, self.sorted_rows[pos], 0)

    def state_dict(self) -> dict[str, np.ndarray]:
        rows = self.rows()
        out = {"parents": self.keys()}
        for name in ("total", *self._counts):
            array = getattr(self.store, name)
            out[name] = array[rows, : self.width].copy() if array.ndim == 2 else array[rows].copy()
        return out

    def check_state(self, state: dict[str, np.ndarray]) -> None:
        """Refuse saved counts no learner could have made (before any is used): parent values
        outside the domain or repeated, negative or non-integral counts, non-finite values."""
        keys = check_saved("parents", state["parents"], 0, self.domain - 1, integer=True)
        if len(np.unique(keys)) != len(keys):
            raise ValueError("parents: a parent value is listed twice")
        for name in ("total", *self._counts):
            if name not in state:
                raise ValueError(f"{name} is missing")
            if len(state[name]) != len(keys):
                raise ValueError(f"{name} has {len(state[name])} rows for {len(keys)} parent values")
        check_saved("total", state["total"], 0, integer=True)

    def load_state_dict(self, state: dict[str, np.ndarray], checked: bool = False) -> None:
        """Restore :meth:`state_dict`'s counts (checked first, unless the caller ``checked``
        them); the table's earlier rows are forgotten (their store rows stay allocated, unused)."""
        if not checked:
            self.check_state(state)
        for row in self._rows:
            for name in (*self.store.row_fields, *self.store.slot_fields):
                getattr(self.store, name)[row] = 0
        if self.index_start >= 0:  # only the entries in use: the rest of the index was never touched (nor paged in)
            self.store.index[self.index_start + self.keys()] = 0
        self._clear()
        self._add_rows(np.asarray(state["parents"], dtype=np.int64))
        rows = self.rows()
        for name in ("total", *self._counts):
            saved = np.asarray(state[name])
            if saved.ndim == 2:
                self.store.widen(saved.shape[1])
                self.store.width[self.t] = max(1, saved.shape[1])
                getattr(self.store, name)[rows, : saved.shape[1]] = saved
            else:
                getattr(self.store, name)[rows] = saved
        self._refresh_all()

    def copy_rows(self, other: _Rows) -> None:
        """Take the rows of the same table of another model, whose store this table's store
        has just copied (:meth:`CountStore.copy_rows`): what :meth:`load_state_dict` of its
        :meth:`state_dict` restores, without the arrays in between; ``known`` by this table's ``m``."""
        if self.index_start >= 0:
            self.store.index[self.index_start + self.keys()] = 0  # this table's earlier entries
        self.row_of, self._rows = dict(other.row_of), list(other._rows)
        self._rows_array, self._keys_array = np.empty(0, dtype=np.int64), np.empty(0, dtype=np.int64)
        self.sorted_keys, self.sorted_rows = other.sorted_keys.copy(), other.sorted_rows.copy()
        if self.index_start >= 0:
            self.store.index[self.index_start + self.keys()] = self.rows()
        self._refresh_all()

    def _refresh_all(self) -> None:
        rows = self.rows()
        self.store.known[rows] = self.store.total[rows] >= self.m
        self.store.n_known[self.t] = int(np.count_nonzero(self.store.known[rows]))


class TransitionCounts(_Rows):
    """``n(P_{k,a}, a)`` and the next-value counts of one component for one action.

    The planner reads ``values[row]`` (next values seen) with ``probs[row]`` (their
    empirical probabilities, zero until the row is known, Algorithm 1 lines 12-15; in a
    stochastic domain re-published once they moved by ``replan_delta``).
    """

    _slot_fields = {"values": np.int64, "counts": np.int64, "probs": np.float64}
    _counts = ("values", "counts", "probs")  # probs: the published distributions, saved as they are
    replan_delta = REPLAN_DELTA
    """A known row's published distribution (the one planners read) is updated when the
    empirical one has moved more than this in L1 since; each such update re-plans."""

    def add(self, parent: int, value: int) -> bool:
        """Count one transition; True if the known model of this row changed (Alg. 1, l. 26-27)."""
        row = self._row(parent)
        while True:
            s = self.store
            flags = count_transition(self.t, row, value, self.m, self.replan_delta, s.compiled(TransitionArrays))
            if flags != NO_SLOT:
                break
            s.widen(s.slots + 1)
        self.structural = bool(flags & STRUCTURAL)  # the row became known (a fictitious pair is gone)
        return bool(flags & CHANGED)

    def check_state(self, state: dict[str, np.ndarray]) -> None:
        """Also: the counts sum to the row's total, and a published distribution is one."""
        super().check_state(state)
        counts = check_saved("counts", state["counts"], 0, integer=True)
        check_saved("values", state["values"], 0, integer=True)
        if counts.size and not np.array_equal(counts.reshape(len(counts), -1).sum(axis=1), np.asarray(state["total"])):
            raise ValueError("counts: a row's counts do not sum to its total")
        probs = check_saved("probs", state["probs"], 0.0, 1.0)
        sums = probs.reshape(len(probs), -1).sum(axis=1) if probs.size else np.zeros(0)
        if not np.all((sums == 0.0) | (np.abs(sums - 1.0) <= 1e-6)):
            raise ValueError("probs: a published distribution does not sum to 1")

    def _refresh_all(self) -> None:
        super()._refresh_all()
        rows, s = self.rows(), self.store
        s.probs[rows] = np.where(s.known[rows, None], s.probs[rows], 0.0)

    def republish(self) -> None:
        """Publish every known row's empirical distribution as it stands (the deployment
        model, :meth:`FactoredModel.snapshot`: no ``replan_delta`` lag)."""
        self._refresh_all()
        rows, s = self.rows(), self.store
        total = np.maximum(s.total[rows], 1)[:, None]
        s.probs[rows] = np.where(s.known[rows, None], s.counts[rows] / total, 0.0)


class RewardCounts(_Rows):
    """Reward and termination of one action, per value ``u`` of its reward features.

    The mean reward is learned per ``u`` (Algorithm 1 learns transitions; rewards the same
    way). Termination is learned per ``(u, u')``, with ``u'`` the value of the same features
    in the *next* state: gymnasium's ``terminated`` says that the next state is terminal, so
    whether a stochastic step ends the episode depends on where it lands (a slip into a
    hole). ``outcomes[row]`` holds the ``u'`` seen from the row, ``outcome_prob[row]`` their
    published probability of ending; ``done_prob[row]`` is the row's marginal, used for an
    outcome not published from ``u``. A known row re-publishes when its mean reward moved by
    more than ``replan_delta`` times the largest reward seen in the row, or a probability of
    ending in use by more than ``replan_delta`` (deterministic rows never do). Deterministic
    termination is thus known from the same ``m`` samples as the reward.
    """

    _row_fields = {
        "reward_sum": np.float64, "reward_scale": np.float64, "done_sum": np.int64, "mean_reward": np.float64, "done_prob": np.float64,
    }
    _slot_fields = {
        "outcomes": np.int64, "outcome_n": np.int64, "outcome_done": np.int64, "outcome_prob": np.float64, "outcome_published": np.bool_,
    }
    _counts = (*_row_fields, *_slot_fields)  # the published values (mean_reward, done_prob, outcome_prob) are saved as they are
    replan_delta = REPLAN_DELTA

    def __init__(self, m: int, domain: int, learned_termination: bool = True, store: CountStore | None = None) -> None:
        super().__init__(m, domain, store)
        self.learned_termination = learned_termination  # False: the end is the root goal's, not learned

    def add(self, parent: int, reward: float, terminated: bool, outcome: int) -> bool:
        """Count one step from reward-feature value ``parent`` that gave ``reward`` and landed
        on reward-feature value ``outcome`` (ending the episode if ``terminated``); True if
        the row's published reward or termination changed (it became known, or moved)."""
        row = self._row(parent)
        while True:
            s = self.store
            flags = count_reward(
                self.t, row, reward, terminated, outcome, self.m, self.replan_delta, self.learned_termination, s.compiled(RewardArrays),
            )
            if flags != NO_SLOT:
                return bool(flags & CHANGED)
            s.widen(s.slots + 1)

    def check_state(self, state: dict[str, np.ndarray]) -> None:
        """Also: finite rewards, probabilities in [0, 1], outcome counts that add up."""
        super().check_state(state)
        for name in ("reward_sum", "mean_reward"):
            check_saved(name, state[name])
        check_saved("reward_scale", state["reward_scale"], 0.0)
        for name in ("done_prob", "outcome_prob"):
            check_saved(name, state[name], 0.0, 1.0)
        total = np.asarray(state["total"])
        if np.any(check_saved("done_sum", state["done_sum"], 0, integer=True) > total):
            raise ValueError("done_sum: more episode ends than steps in a row")
        n = check_saved("outcome_n", state["outcome_n"], 0, integer=True)
        if n.size and not np.array_equal(n.reshape(len(total), -1).sum(axis=1), total):
            raise ValueError("outcome_n: a row's outcome counts do not sum to its total")
        if np.any(check_saved("outcome_done", state["outcome_done"], 0, integer=True) > n):
            raise ValueError("outcome_done: more episode ends than landings on an outcome")

    def termination(self, rows: np.ndarray, outcomes: np.ndarray) -> np.ndarray:
        """Published probability that a step from ``rows`` [N] landing on reward-feature values
        ``outcomes`` [N, B] ends the episode (the row's marginal for an outcome it never saw)."""
        s = self.store
        match = (s.outcomes[rows][:, None, :] == outcomes[:, :, None]) & s.outcome_published[rows][:, None, :]
        per_outcome = (match * s.outcome_prob[rows][:, None, :]).sum(axis=2)
        return np.where(match.any(axis=2), per_outcome, s.done_prob[rows][:, None])

    def republish(self) -> None:
        """Publish every known row's empirical reward and termination as they stand (see
        :meth:`TransitionCounts.republish`)."""
        self._refresh_all()
        rows, s = self.rows(), self.store
        known = s.known[rows]
        total = np.maximum(s.total[rows], 1)
        s.mean_reward[rows] = np.where(known, s.reward_sum[rows] / total, 0.0)
        s.done_prob[rows] = np.where(known, s.done_sum[rows] / total, 0.0)
        published = (s.outcome_n[rows] > 0) & known[:, None]
        s.outcome_published[rows] = published
        s.outcome_prob[rows] = np.where(published, s.outcome_done[rows] / np.maximum(s.outcome_n[rows], 1), 0.0)

    def lowest_mean(self) -> float | None:
        """The lowest mean reward of a row seen at least once (``None``: none seen)."""
        rows = self.rows()
        if not len(rows):
            return None
        return float((self.store.reward_sum[rows] / self.store.total[rows]).min())


# -- one step of the model (Algorithm 1, lines 25-28) ------------------------------------------------

RAISED = 4
"""Event flag: the row just reached the raised threshold of a node reading it (the pair became
known there, see :meth:`sb3_csrl.model.NodeModel.raise_threshold`)."""


@njit(cache=True, inline="always")
def _parent_value(state, feat, stride, n):
    value = 0
    for i in range(n):
        value += state[feat[i]] * stride[i]
    return value


@njit(cache=True, inline="always")
def _has_slot(values, counts, row, value):
    """The row saw ``value`` already, or has a free slot for it."""
    slot, used = find_slot(values, counts, row, value)
    return slot >= 0 or used < counts.shape[1]


NEEDS_ROOM, NEEDS_SLOT, NEEDS_REWARD_SLOT = -1, -2, -3
"""What :func:`count_step` returns when it counted nothing: a store must first grow (rows for
the parent values the step sees first), or a transition (reward) row must get one more slot
(a value, an outcome, it never saw)."""


@njit(cache=True)
def count_step(action, step, reward, terminated, bundle):
    """Count one real transition in every factor of ``action`` and in its reward (Algorithm 1,
    lines 25-28), as :meth:`TransitionCounts.add` and :meth:`RewardCounts.add` would one by one.

    A parent value seen for the first time gets the store's next row, written to ``new_rows``
    as ``(component, parent value, row)`` (component -1: the reward), for the tables to record.
    Writes one event ``(component, parent value, flags)`` per row whose published model changed
    into ``events`` and returns ``(events, new rows)``. Counts nothing and returns
    ``(NEEDS_ROOM, 0)`` when a store has no room for the new rows, ``(NEEDS_SLOT, 0)``
    (``NEEDS_REWARD_SLOT``) when a row has no free slot for the value: the caller grows the
    store and calls again.

    ``step`` holds the state's feature values, then the next state's; ``bundle`` (a
    :class:`CountArguments`) the plan, the thresholds and the stores' arrays, each field read
    where it is used, and the helpers above are inlined: numba acquires and releases every
    array a variable or an argument holds (see :func:`named_bundle`)."""
    b = bundle  # its fields read where they are used (see CountArguments)
    half = step.shape[0] // 2
    state, next_state = step[:half], step[half:]
    K = b.table_of.shape[1]
    r_parent = _parent_value(state, b.r_feat[action], b.r_stride[action], b.r_n[action])
    r_outcome = _parent_value(next_state, b.r_feat[action], b.r_stride[action], b.r_n[action])
    r_row = b.r_index[b.r_index_start[action] + r_parent]
    if r_row == 0 and b.r_used[0] >= b.rewards.total.shape[0]:
        return NEEDS_ROOM, 0
    if r_row != 0 and not _has_slot(b.rewards.outcomes, b.rewards.outcome_n, r_row, r_outcome):
        return NEEDS_REWARD_SLOT, 0
    fresh = 0
    for k in range(K):  # check first: a step is counted whole or not at all
        t = b.table_of[action, k]
        row = b.index[b.index_start[t] + _parent_value(state, b.parent_feat[action, k], b.parent_stride[action, k], b.parent_n[action, k])]
        if row == 0:
            fresh += 1
            continue
        value = _parent_value(next_state, b.value_feat[k], b.value_stride[k], b.value_n[k])
        if not _has_slot(b.transitions.values, b.transitions.counts, row, value):
            return NEEDS_SLOT, 0
    if b.used[0] + fresh > b.transitions.total.shape[0]:
        return NEEDS_ROOM, 0
    n_events = 0
    n_new = 0
    for k in range(K):
        t = b.table_of[action, k]
        parent = _parent_value(state, b.parent_feat[action, k], b.parent_stride[action, k], b.parent_n[action, k])
        row = b.index[b.index_start[t] + parent]
        if row == 0:  # first sight of this parent value: the next row
            row = b.used[0]
            b.used[0] += 1
            b.index[b.index_start[t] + parent] = row
            b.new_rows[n_new, 0] = k
            b.new_rows[n_new, 1] = parent
            b.new_rows[n_new, 2] = row
            n_new += 1
        value = _parent_value(next_state, b.value_feat[k], b.value_stride[k], b.value_n[k])
        flags = count_transition(t, row, value, b.m, b.delta, b.transitions)
        if b.any_raised:
            for j in range(b.raised.shape[1]):
                if b.raised[t, j] == b.transitions.total[row]:
                    flags |= RAISED
        if flags & (CHANGED | RAISED):
            b.events[n_events, 0] = k
            b.events[n_events, 1] = parent
            b.events[n_events, 2] = flags
            n_events += 1
    if r_row == 0:
        r_row = b.r_used[0]
        b.r_used[0] += 1
        b.r_index[b.r_index_start[action] + r_parent] = r_row
        b.new_rows[n_new, 0] = -1
        b.new_rows[n_new, 1] = r_parent
        b.new_rows[n_new, 2] = r_row
        n_new += 1
    flags = count_reward(action, r_row, reward, terminated, r_outcome, b.m, b.delta, b.learned_termination, b.rewards)
    if b.any_raised:
        for j in range(b.r_raised.shape[0]):
            if b.r_raised[j] == b.rewards.total[r_row]:
                flags |= RAISED
    if flags & (CHANGED | RAISED):
        b.events[n_events, 0] = -1
        b.events[n_events, 1] = r_parent
        b.events[n_events, 2] = flags
        n_events += 1
    return n_events, n_new


# -- a compiled call's arguments, bundled once: a call's cost grows with its arguments --------------


class StepArgumentsType(types.StructRef):
    """The numba type of the tuple bundles that :class:`CountArguments` and
    :class:`~sb3_csrl.model.AssemblyArguments` replaced, kept only so that numba caches written
    before still load: numba unpickles a cache index, which names the types of its compiled
    signatures, before it checks whether the index is stale. Without the class, a stale index
    raises AttributeError instead of being compiled anew."""


def _unliteral_fields(self, fields):
    return tuple((name, types.unliteral(t)) for name, t in fields)


def named_bundle(name: str, fields: tuple[str, ...], doc: str) -> tuple[type, type]:
    """A compiled object with the named ``fields`` (a numba structref's proxy class) and its
    numba type class, both named in this module (numba's cache finds a type by its class's
    name: assign them here under these names). Kernels read each field where they use it:
    arrays unpacked at a kernel's top stay referenced across its loops and early returns, and
    numba then keeps their reference counting (two atomic operations per array and call: about
    half of :func:`count_step`'s time when it read a tuple). ``name(*values)`` builds one, in
    the order of ``fields``; with ``NUMBA_DISABLE_JIT=1`` a plain object (the kernels run as
    Python and read attributes)."""
    type_class = type(f"{name}Type", (types.StructRef,), {
        "__module__": __name__, "__qualname__": f"{name}Type", "__doc__": f"Numba's type of :class:`{name}`.",
        "preprocess_fields": _unliteral_fields,
    })
    structref.register(type_class)

    def __new__(cls, *values: Any) -> Any:
        if numba.config.DISABLE_JIT:
            bundle = object.__new__(cls)
            bundle.__dict__.update(zip(fields, values, strict=True))
            return bundle
        return cls.construct(values)

    proxy = type(name, (structref.StructRefProxy,), {
        "__module__": __name__, "__qualname__": name, "__doc__": doc, "__new__": __new__, "fields": fields,
    })
    structref.define_constructor(proxy, type_class, list(fields))
    structref.define_boxing(type_class, proxy)
    return type_class, proxy


TransitionArraysType, TransitionArrays = named_bundle(
    "TransitionArrays", ("total", "values", "counts", "probs", "known", "n_known", "width", "scratch"),
    """A transition store's arrays, as :func:`count_transition` reads them (:meth:`CountStore.compiled`).""",
)
RewardArraysType, RewardArrays = named_bundle(
    "RewardArrays", (
        "total", "known", "n_known", "width", "reward_sum", "reward_scale", "done_sum", "mean_reward", "done_prob", "outcomes",
        "outcome_n", "outcome_done", "outcome_prob", "outcome_published",
    ),
    """A reward store's arrays, as :func:`count_reward` reads them (:meth:`CountStore.compiled`).""",
)
CountArgumentsType, CountArguments = named_bundle(
    "CountArguments", (
        "m", "delta", "learned_termination", "any_raised", "events", "new_rows",
        # the step's plan: per action and component the factor's table and parent digits, per
        # component its value digits, the raised thresholds per table
        "table_of", "parent_feat", "parent_stride", "parent_n", "value_feat", "value_stride", "value_n", "raised",
        "index_start", "index", "used", "transitions",  # the transition store: its dense index, rows in use, a TransitionArrays
        "r_feat", "r_stride", "r_n", "r_index_start", "r_raised", "r_index", "r_used", "rewards",  # the same for the rewards
    ),
    """:func:`count_step`'s arguments after the step's own four: the plan, the thresholds and
    the stores' arrays (:meth:`sb3_csrl.model.FactoredModel._step_arguments`), built again
    whenever one of its arrays is replaced (a store grew) or a threshold is raised.""",
)
AssemblyArgumentsType, AssemblyArguments = named_bundle(
    "AssemblyArguments", (
        "learned_termination",
        # per local action and component the row of the node's parent values (stack) it reads, the components' offsets
        "uses", "stack", "offsets", "offset_start",
        # per local action and component the table in use and its index's start; the transition store's arrays
        "table_t", "table_start", "t_index", "t_total", "t_values", "t_probs", "t_width",
        # per local action the row of its reward features' values and its reward table's index start; the reward store's arrays
        "reward_use", "r_start", "r_index", "r_total", "r_mean", "r_outcomes", "r_published", "r_outcome_prob", "r_done",
    ),
    """:func:`sb3_csrl.model.assemble_and_relink`'s fixed arguments for one node
    (:meth:`sb3_csrl.model.NodeModel._assembly_arguments`).""",
)
NodeSortsType, NodeSorts = named_bundle(
    "NodeSorts", ("order", "starts", "starts_at"),
    """Per row ``u`` of a node's parent values, its states sorted by value (``order[u]``) and where
    each value's run starts (``starts`` from ``starts_at[u]``), as
    :func:`sb3_csrl.model.replan_rows` reads them (:meth:`sb3_csrl.marks.RowMarks.compiled_sorts`).""",
)


@njit(cache=True)
def _new_transition_arrays(values):
    return TransitionArrays(*values)


@njit(cache=True)
def _new_reward_arrays(values):
    return RewardArrays(*values)


@njit(cache=True)
def _new_count_arguments(values):
    return CountArguments(*values)


@njit(cache=True)
def _new_assembly_arguments(values):
    return AssemblyArguments(*values)


@njit(cache=True)
def _new_node_sorts(values):
    return NodeSorts(*values)


TransitionArrays.construct = staticmethod(_new_transition_arrays)  # compiled once per checkout (numba's cache)
RewardArrays.construct = staticmethod(_new_reward_arrays)
CountArguments.construct = staticmethod(_new_count_arguments)
AssemblyArguments.construct = staticmethod(_new_assembly_arguments)
NodeSorts.construct = staticmethod(_new_node_sorts)
