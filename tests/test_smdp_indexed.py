"""ConstructSMDP over interned states (``construct_indexed``, its numba kernel and the row
tables of the outcome cache) against the readable reference ``construct_smdp``: the same SMDP,
state for state, row for row and edge for edge, and the same simulations in the same order, on
random small graphs with projected children, failed simulations, budgets and dropped rows."""

from __future__ import annotations

import zlib

import numpy as np
import pytest

from sb3_csrl.smdp import SMDP, Budget, Row, RowTable, StateIndex, WarmValues, _child_arrays, construct_indexed, construct_smdp

NVEC = np.array([4, 3, 4])
FEATURES = [np.array([0, 1]), np.array([2]), np.array([1, 2])]  # children 0 and 1 projected, 2 keyed by full states
PROJECTED = [True, True, False]


def _draw(*key) -> np.random.Generator:
    return np.random.default_rng(zlib.crc32(repr(key).encode()))


class Graph:
    """A random task-selection graph: which children can start where, the parent's goal, and
    each child's outcome (a function of its features' values where projected)."""

    def __init__(self, seed: int) -> None:
        self.seed = seed

    def applicable(self, states: np.ndarray) -> np.ndarray:
        return np.array([[_draw(self.seed, "app", tuple(s), i).random() < 0.7 for i in range(3)] for s in states.tolist()], dtype=bool).reshape(-1, 3)

    def finished(self, states: np.ndarray) -> np.ndarray:
        return np.array([_draw(self.seed, "goal", tuple(s)).random() < 0.1 for s in states.tolist()], dtype=bool)

    def outcome(self, key: tuple, i: int) -> Row:
        rng = _draw(self.seed, "outcome", key, i)
        if rng.random() < 0.15:
            return Row(False, 50.0, [], np.zeros(0), True)
        width = len(key)
        features = FEATURES[i] if PROJECTED[i] else np.arange(3)
        targets = list(dict.fromkeys(tuple(int(rng.integers(NVEC[f])) for f in features) for _ in range(int(rng.integers(1, 4)))))
        assert all(len(t) == width for t in targets)
        return Row(True, float(rng.normal()), targets, rng.random(len(targets)), True)


class Outcomes:
    """SimulateTask through a persistent store (what is simulated once stays), with the
    interface of both constructions (``__call__`` with full targets; ``projected`` and ``row``)."""

    def __init__(self, graph: Graph, store: dict, simulated: list) -> None:
        self.graph, self.store, self.simulated = graph, store, simulated

    def key(self, state, i):
        return tuple(state[f] for f in FEATURES[i]) if PROJECTED[i] else tuple(state)

    def row(self, state, i, simulate, expand=False):
        key = (self.key(state, i), i)
        row = self.store.get(key)
        new = row is None
        if new:
            if not simulate:
                return None
            row = self.store[key] = self.graph.outcome(key[0], i)
            self.simulated.append(key)
        targets = row.targets
        if expand and PROJECTED[i]:
            full = list(state)
            targets = []
            for t in row.targets:
                for f, v in zip(FEATURES[i].tolist(), t):
                    full[f] = v
                targets.append(tuple(full))
        return row._replace(targets=targets, new=new)

    def __call__(self, state, i, simulate=True):
        return self.row(state, i, simulate, expand=True)

    def projected(self, i):
        return PROJECTED[i]


def same(a: SMDP, b: SMDP) -> None:
    assert a.states == b.states and a.index == b.index
    assert np.array_equal(a.row_state, b.row_state) and np.array_equal(a.row_child, b.row_child)
    assert np.array_equal(a.row_failed, b.row_failed) and np.array_equal(a.row_const, b.row_const)
    assert np.array_equal(a.edge_row, b.edge_row) and np.array_equal(a.edge_target, b.edge_target)
    assert np.array_equal(a.edge_weight, b.edge_weight) and np.array_equal(a.frontier, b.frontier)


@pytest.mark.parametrize("seed", range(12))
def test_the_kernel_builds_the_reference_smdp_and_simulates_the_same(seed):
    graph = Graph(seed)
    rng = np.random.default_rng(seed)
    ref_store, ref_sims, new_store, new_sims = {}, [], {}, []
    index, table = StateIndex(graph, 3, 3), RowTable()
    children = _child_arrays(FEATURES, NVEC)

    def applicable_fn(states):
        arr = np.asarray(states, dtype=np.int64).reshape(-1, 3)
        return list(zip(graph.applicable(arr), graph.finished(arr).tolist()))

    for _ in range(8):  # constructions in a row: the table keeps the rows read before
        start = tuple(int(rng.integers(n)) for n in NVEC)
        budget = Budget(int(rng.integers(1, 25)), int(rng.integers(1, 60)))
        ref = construct_smdp(start, Outcomes(graph, ref_store, ref_sims), applicable_fn, budget)
        new = construct_indexed(start, Outcomes(graph, new_store, new_sims), index, table, children, budget)
        same(ref, new)
        assert new_sims == ref_sims
        assert [index.state(k) for k in new.ids.tolist()] == new.states
        assert (index.positions() == -1).all()  # the kept position map, reset for the next construction
        drop = rng.integers(3)  # the store drops outcomes, the table their rows
        if drop == 1:
            for store in (ref_store, new_store):
                for key in [k for k, row in store.items() if not row.success]:
                    del store[key]
            table.drop_failed()
        elif drop == 2:
            ref_store.clear()
            new_store.clear()
            table.clear()


def test_rows_read_once_are_not_read_again_and_a_cleared_index_drops_them():
    graph = Graph(3)
    store, sims = {}, []
    reads = []

    class Counting(Outcomes):
        def row(self, state, i, simulate, expand=False):
            reads.append((state, i))
            return super().row(state, i, simulate, expand)

    index, table = StateIndex(graph, 3, 3), RowTable()
    children = _child_arrays(FEATURES, NVEC)
    budget = Budget(1000, 1000)
    start = next((a, b, c) for a in range(4) for b in range(3) for c in range(4)
                 if graph.applicable(np.array([[a, b, c]])).any() and not graph.finished(np.array([[a, b, c]]))[0])
    first = construct_indexed(start, Counting(graph, store, sims), index, table, children, budget)
    assert reads
    reads.clear()
    again = construct_indexed(start, Counting(graph, store, sims), index, table, children, budget)
    same(first, again)
    assert reads == []  # every row came from the table
    index.bound(0)  # the index is cleared: the table's rows go with it
    construct_indexed(start, Counting(graph, store, sims), index, table, children, budget)
    assert reads


def _filled_index(graph: Graph, n_states: int) -> StateIndex:
    index = StateIndex(graph, 3, 3)
    for s in [(a, b, c) for a in range(4) for b in range(3) for c in range(4)][:n_states]:
        index.intern(s)
    index.fill()
    return index


def test_a_cleared_index_keeps_the_masks_of_the_states_it_keeps():
    graph = Graph(5)
    index = _filled_index(graph, 40)
    index.kept = WarmValues()
    ids = np.array([3, 7, 8, 20, 31])
    index.kept.put(ids, np.arange(5.0), np.zeros(5))
    states = [index.state(int(i)) for i in ids]
    index.bound(10)  # 40 states over the bound, 5 kept: cleared
    assert (len(index), index.generation, index.masked) == (5, 1, 5)
    assert [index.state(i) for i in range(5)] == states  # renumbered in order
    want = graph.applicable(np.array(states))
    np.testing.assert_array_equal(index.applicable[:5], want)  # the masks moved with their states
    np.testing.assert_array_equal(index.finished[:5], graph.finished(np.array(states)))
    assert [index.find(s) for s in states] == [0, 1, 2, 3, 4]


def test_an_index_is_not_cleared_for_less_than_half_of_its_states():
    graph = Graph(6)
    index = _filled_index(graph, 40)
    index.kept = WarmValues()
    index.kept.put(np.arange(21), np.zeros(21), np.zeros(21))
    index.bound(10)  # 21 of 40 kept: a clearing would free less than half
    assert (len(index), index.generation) == (40, 0)
    index.kept = WarmValues()
    index.kept.put(np.arange(20), np.zeros(20), np.zeros(20))
    index.bound(10)  # 20 of 40: cleared
    assert (len(index), index.generation) == (20, 1)
    index.bound(10)  # the kept 20 alone are over the bound, but all of them are kept
    assert (len(index), index.generation) == (20, 1)


def _numpy_sweep(start, owners, starts, const, failed, fail_value, eligible, edge_row, edge_target, edge_weight, tol):
    """The sweep as numpy array expressions (what the kernel replaced), for the comparison below."""
    values = start
    for _ in range(10_000):
        rows = const + np.bincount(edge_row, weights=edge_weight * values[edge_target], minlength=len(const))
        rows[failed] = fail_value
        if len(eligible):
            rows = np.where(eligible, rows, -1.0)
        new = values.copy()
        new[owners] = np.maximum.reduceat(rows, starts)
        converged = np.max(np.abs(new - values)) < tol
        values = new
        if converged:
            break
    return values, rows


@pytest.mark.parametrize("seed", range(6))
def test_the_compiled_sweep_computes_what_the_array_expressions_did(seed):
    from sb3_csrl.smdp import _sweep

    rng = np.random.default_rng(seed)
    n_states, per_state = 40, rng.integers(1, 4, 40)
    row_state = np.repeat(np.arange(n_states), per_state)
    starts = np.flatnonzero(np.r_[True, row_state[1:] != row_state[:-1]])
    n_rows = len(row_state)
    edge_row = np.sort(rng.integers(0, n_rows, 5 * n_rows))
    edge_target = rng.integers(0, n_states + 5, len(edge_row))  # beyond the states: the frontier's values
    edge_weight = rng.random(len(edge_row)) * 0.9 / 5
    const, failed = rng.normal(size=n_rows), rng.random(n_rows) < 0.1
    eligible = rng.random(n_rows) < 0.8 if seed % 2 else np.zeros(0, dtype=bool)
    start = rng.normal(size=n_states + 5)
    args = (start, np.arange(n_states), starts, const, failed, 7.5, eligible, edge_row, edge_target, edge_weight, 1e-9)
    kept = start.copy()
    values, rows = _sweep(*args)
    want_values, want_rows = _numpy_sweep(*args)
    np.testing.assert_array_equal(values, want_values)  # bit for bit
    np.testing.assert_array_equal(rows, want_rows)
    np.testing.assert_array_equal(start, kept)  # the start is not changed
