"""Which rows of a node's model wait for re-assembly (Algorithm 1, line 22: the task's model
re-assembled where its counts changed, nothing else).

A count row that changed (it became known, or its published distribution moved) is marked in
every node that reads it, as the pair ``(use, parent value)``: ``use`` names the factor (or the
reward) and the node's local action, the value is the row's. The pair stands for the node states
whose parents have that value, and is resolved into them at the node's next plan, so that a row
changing again and again before it costs nothing more. Resolving reads each parent row's sort
(the node states ordered by their value there), built once per node: marking and resolving cost
the rows marked, never a scan of the node's states (MiniGrid's nodes have millions).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from sb3_csrl.counts import NodeSorts


def sorted_union(arrays: list[np.ndarray]) -> np.ndarray:
    """``np.unique(np.concatenate(arrays))`` without its overhead (a plan merges a few short
    runs of marked states thousands of times): the values ascending, each once."""
    merged = np.concatenate(arrays)
    merged.sort()
    if len(merged) > 1:
        first = np.empty(len(merged), dtype=bool)
        first[0] = True
        np.not_equal(merged[1:], merged[:-1], out=first[1:])
        merged = merged[first]
    return merged


def sort_by_value(values: np.ndarray, order: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, bytes]:
    """``(order, starts, occupied)`` of parent values over the node states: the states sorted
    by value (stable, so ascending within a value), where each value's run starts, and per
    value whether any state has it (one byte: what marking reads)."""
    if order is None:
        order = np.argsort(values, kind="stable")
    starts = np.searchsorted(values[order], np.arange(int(values.max(initial=-1)) + 2))
    return order, starts, (np.diff(starts) > 0).astype(np.uint8).tobytes()


class RowMarks:
    """The marks of one node: per local action, the ``(use, parent value)`` pairs of the count
    rows that changed, and states marked as they are (after loading, or when planning reads
    other parents for a factor); :attr:`count` marks ever made, :attr:`dirty` whether any wait.

    :param stack: the node's rows of parent values [parent sets, S] (each node state's value
        per parent set)
    :param views: its rows, the very arrays the node's uses read
    :param set_of_use: each use's row
    :param n_actions: the node's local actions
    """

    def __init__(self, stack: np.ndarray, views: list[np.ndarray], set_of_use: dict[tuple[Any, int], int], n_actions: int) -> None:
        self.count = 0  # marks made, ever (the stuck watch tells whose they were)
        self.dirty = False
        self.states: list[list[np.ndarray]] = [[] for _ in range(n_actions)]  # per local action: state arrays
        self.values: list[set[tuple[Any, int]]] = [set() for _ in range(n_actions)]  # and pairs; emptied in place
        self._stack = stack
        self._set_of_view = {id(view): (u, view) for u, view in enumerate(views)}
        self._set_of_use = set_of_use
        # use -> (source, states sorted by parent value, where each value's run starts, which values occur)
        self._inverse: dict[tuple[Any, int], tuple[Any, np.ndarray, np.ndarray, bytes]] = {}
        self._sorts: tuple[Any, ...] | None = None
        self._compiled: Any = None

    def __getstate__(self) -> dict[str, Any]:
        """A copy or a pickle leaves the compiled sorts out (numba's objects neither pickle nor copy)."""
        state = self.__dict__.copy()
        state["_compiled"] = None
        return state

    def copy(self) -> RowMarks:
        """The same marks in new lists and sets (a planned view plans them, the node keeps its own)."""
        other = object.__new__(RowMarks)
        other.__dict__.update(self.__dict__)
        other.states = [list(rows) for rows in self.states]
        other.values = [set(pairs) for pairs in self.values]
        return other

    # -- marking ---------------------------------------------------------------------------

    def mark_value(self, j: int, use: tuple[Any, int], source: Any, index: np.ndarray, parent: int) -> None:
        """Mark the states (local action ``j``) whose parent value under ``use`` is ``parent``
        (``index`` as ``source`` projects it), if any state has it."""
        entry = self._inverse.get(use)
        if entry is None or entry[0] is not source:
            entry = self.inverse_of(use, source, index)
        occupied = entry[3]
        if parent < len(occupied) and occupied[parent]:
            self.count += 1
            self.values[j].add((use, parent))
            self.dirty = True

    def mark_states(self, j: int, states: np.ndarray) -> None:
        """Mark states of local action ``j`` as they are."""
        if len(states):
            self.count += 1
            rows = self.states[j]
            rows.append(states)
            if len(rows) > 64:  # a node not planned for long: keep its marks one array, at most its states
                self.states[j] = [sorted_union(rows)]
            self.dirty = True

    def mark_rows(self, rows: np.ndarray) -> None:
        """Mark (local action, state) pairs [n, 2] (a loaded node continues with the saved one's)."""
        rows = np.asarray(rows, dtype=np.int64).reshape(-1, 2)
        for j in np.unique(rows[:, 0]).tolist():
            self.mark_states(j, np.unique(rows[rows[:, 0] == j, 1]))

    def inverse_of(self, use: tuple[Any, int], source: Any, index: np.ndarray) -> tuple[Any, np.ndarray, np.ndarray, bytes]:
        """``(source, order, starts, occupied)`` of ``use`` (:func:`sort_by_value` of ``index``
        as ``source`` projects it): a row of the node's parent values read as it is shares its
        sort (:meth:`sort_table`); another source first turns the pairs marked under the old one
        into states."""
        entry = self._inverse.get(use)
        if entry is None or entry[0] is not source:
            if entry is not None:  # another source (parent learning changed the parents): its marks first
                self._resolve(use, entry)
            values = index if source is None else source.project(index)
            held = self._set_of_view.get(id(values))
            if held is not None and held[1] is values:
                table = self.sort_table()
                order, starts, occupied = table[0][held[0]], table[1][held[0]], table[2][held[0]]
            else:  # a projection (an accepted parent subset's values): a new array each time
                order, starts, occupied = sort_by_value(values)
            entry = self._inverse[use] = (source, order, starts, occupied)
        return entry

    def _resolve(self, use: tuple[Any, int], entry: tuple[Any, np.ndarray, np.ndarray, bytes]) -> None:
        """Turn the pending pairs of ``use`` into states while ``entry`` (the sort they were
        marked under) still says which states a value means."""
        j = use[1]
        pairs = [pair for pair in self.values[j] if pair[0] == use]
        _, order, starts, _ = entry
        for pair in pairs:
            self.values[j].discard(pair)
            self.mark_states(j, order[starts[pair[1]] : starts[pair[1] + 1]])

    def sort_table(self) -> tuple[np.ndarray, list[np.ndarray], list[bytes], np.ndarray, np.ndarray]:
        """Per row of parent values, what :meth:`inverse_of` gives: the states sorted by value
        [rows, S], each value's run starts and which values occur; then the starts of all rows
        as one array and where each row's begin in it. Built at once at the first mark (the
        compiled re-plan reads them all)."""
        if self._sorts is None:
            order = np.argsort(self._stack, axis=1, kind="stable")
            starts, occupied = [], []
            for values, row_order in zip(self._stack, order):
                _, row_starts, row_occupied = sort_by_value(values, row_order)
                starts.append(row_starts.astype(np.int64, copy=False))
                occupied.append(row_occupied)
            starts_at = np.cumsum([0] + [len(st) for st in starts]).astype(np.int64)
            flat = np.concatenate(starts) if starts else np.zeros(0, dtype=np.int64)
            starts = [flat[starts_at[u] : starts_at[u + 1]] for u in range(len(starts))]  # views: one copy of each
            self._sorts = (order, starts, occupied, flat, starts_at)
        return self._sorts

    def compiled_sorts(self) -> NodeSorts:
        """:meth:`sort_table` as :func:`sb3_csrl.model.replan_rows` reads it."""
        if self._compiled is None:
            order, _, _, flat, starts_at = self.sort_table()
            self._compiled = NodeSorts(order, flat, starts_at)
        return self._compiled

    # -- what a plan takes ---------------------------------------------------------------------

    def pending_states(self, j: int) -> np.ndarray:
        """The states marked for local action ``j``, ascending, each once."""
        rows = list(self.states[j])
        pairs = self.values[j]
        if len(pairs) <= 8:  # the common case: a few runs, sliced
            for use, parent in pairs:
                _, order, starts, _ = self._inverse[use]
                rows.append(order[starts[parent] : starts[parent + 1]])
        else:  # per use, the runs of all its marked values gathered at once
            parents_of: dict[tuple[Any, int], list[int]] = {}
            for use, parent in pairs:
                parents_of.setdefault(use, []).append(parent)
            for use, parents in parents_of.items():
                _, order, starts, _ = self._inverse[use]
                values = np.array(parents, dtype=np.int64)
                first, length = starts[values], starts[values + 1] - starts[values]
                ends = np.cumsum(length)
                rows.append(order[np.repeat(first - ends + length, length) + np.arange(ends[-1])])
            if len(rows) == 1:
                return np.sort(rows[0])  # one use's runs: disjoint (a state has one parent value), so only sorted
        return rows[0] if len(rows) == 1 else sorted_union(rows) if rows else np.empty(0, dtype=np.int64)

    def take_states(self, j: int) -> np.ndarray:
        """:meth:`pending_states` of ``j``, its marks then cleared."""
        states = self.pending_states(j)
        self.states[j] = []
        self.values[j].clear()
        return states

    def take_values(self) -> np.ndarray:
        """Every marked pair as ``(local action, parent row, value)`` [n, 3] (what
        :func:`sb3_csrl.model.replan_rows` reads), the pairs then cleared; only where no
        states are marked as they are."""
        set_of_use, flat = self._set_of_use, []
        for j, pairs in enumerate(self.values):
            if pairs:
                for use, parent in pairs:
                    flat += (j, set_of_use[use], parent)
                pairs.clear()  # in place: the model's mark table holds the sets
        return np.array(flat, dtype=np.int64).reshape(-1, 3)

    def clear(self) -> None:
        """Forget every mark (the node was assembled whole)."""
        self.states = [[] for _ in self.states]
        for pairs in self.values:
            pairs.clear()
        self.dirty = False

    def rows(self) -> np.ndarray:
        """(local action, state) pairs [n, 2] marked."""
        out = [np.column_stack([np.full(len(st), j, dtype=np.int64), st]) for j in range(len(self.values)) if len(st := self.pending_states(j))]
        return np.concatenate(out).astype(np.int64) if out else np.empty((0, 2), dtype=np.int64)
