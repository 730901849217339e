"""The compiled count updates and Theorem 1's compiled product against their table-by-table
and numpy forms, on random hierarchies and random (stochastic) factored MDPs."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from factored_mdp import FactoredMDP, hierarchies
from sb3_csrl.counts import REPLAN_DELTA, TransitionCounts, pairwise_sum
from sb3_csrl.model import FactoredModel, NodeModel


@pytest.mark.parametrize("n", [1, 2, 7, 8, 9, 15, 16, 17, 100, 128, 129, 300, 1000])
def test_pairwise_sum_is_numpys_sum(n):
    rng = np.random.default_rng(n)
    for _ in range(50):
        a = rng.random(n) * rng.choice([1e-6, 1.0, 1e6], size=n)
        assert pairwise_sum(a, 0, n) == a.sum()  # bit for bit: what the array expression published


def _feed(model: FactoredModel, mdp: FactoredMDP, seed: int, steps: int) -> None:
    """``steps`` transitions sampled from the true model, from random states."""
    h = mdp.hierarchy
    rng = np.random.default_rng(seed)
    for _ in range(steps):
        state = [int(rng.integers(n)) for n in h.nvec]
        a = int(rng.integers(h.n_actions))
        outcomes = mdp.outcomes(state, a)
        i = rng.choice(len(outcomes), p=[p for _, p, _ in outcomes])
        next_state, _, end = outcomes[i]
        model.observe(state, a, mdp.reward_of(state, a), list(next_state), bool(rng.random() < end))


@settings(max_examples=25, deadline=None)
@given(hierarchies(), st.integers(0, 2**16), st.booleans(), st.integers(1, 3))
def test_compiled_step_counts_as_table_by_table(hierarchy, seed, stochastic, m):
    """One compiled call per step (count_step) leaves every count, published value, version
    counter and node mark exactly as counting each table in turn does."""
    mdp = FactoredMDP.random(hierarchy, seed, stochastic)
    compiled, tables = FactoredModel(hierarchy, m), FactoredModel(hierarchy, m)
    assert compiled._step_plan is not None
    tables._step_plan = None  # the table-by-table path
    nodes = [NodeModel(model, "root", gamma=0.9, v_max=10.0) for model in (compiled, tables)]
    _feed(compiled, mdp, seed, 150)
    _feed(tables, mdp, seed, 150)
    for node in nodes:  # a stuck task's threshold: rows reaching it become known there (RAISED)
        node.raise_threshold()
    _feed(compiled, mdp, seed + 1, 150)
    _feed(tables, mdp, seed + 1, 150)
    a, b = compiled.state_dict(), tables.state_dict()
    assert a.keys() == b.keys()
    for name in a:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)
    assert (compiled.version, compiled.structure_version, compiled.reweights) == (tables.version, tables.structure_version, tables.reweights)
    np.testing.assert_array_equal(nodes[0].pending_rows(), nodes[1].pending_rows())


def test_compiled_step_takes_states_of_any_integer_form_and_refuses_a_wrong_length():
    """count_step is called without numba's dispatcher (as compiled for int64 vectors): states
    given as lists, int32 arrays or strided views count exactly as lists do, and a state or next
    state of the wrong length, or an action out of range, is refused by name with nothing counted
    (the kernel would read the next state's values as the state's, or another action's plan)."""
    from sb3_csrl.hierarchy import Hierarchy, Task

    hierarchy = Hierarchy(
        features={"f0": 3, "f1": 3}, actions=["a0", "a1"],
        nodes=[Task("T", ["f0", "f1"], ["a0", "a1"], goal={"f0": 2})], root=["T"],
    )
    mdp = FactoredMDP.random(hierarchy, 3, True)
    lists, arrays = FactoredModel(hierarchy, 1), FactoredModel(hierarchy, 1)
    rng = np.random.default_rng(3)
    for _ in range(300):
        state = [int(rng.integers(n)) for n in hierarchy.nvec]
        a = int(rng.integers(hierarchy.n_actions))
        outcomes = mdp.outcomes(state, a)
        next_state = list(outcomes[rng.choice(len(outcomes), p=[p for _, p, _ in outcomes])][0])
        reward = mdp.reward_of(state, a)
        lists.observe(state, a, reward, next_state, False)
        strided = np.array([[v, -1] for v in next_state], dtype=np.int64)[:, 0]  # a view with stride 2
        arrays.observe(np.array(state, dtype=np.int32), np.int64(a), np.float32(reward), strided, np.bool_(False))
    a, b = lists.state_dict(), arrays.state_dict()
    assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)
    for state, next_state in (([0], [0, 1]), ([0, 1], [0, 1, 2]), ([[0, 1]], [0, 1])):
        with pytest.raises(ValueError, match=r"need 2 feature values each \(f0, f1\)"):
            lists.observe(state, 0, 0.0, next_state, False)
    for action in (-1, 2):
        with pytest.raises(ValueError, match=rf"action {action} is none of the 2 actions \['a0', 'a1'\]"):
            lists.observe([0, 1], action, 0.0, [0, 1], False)
    after = lists.state_dict()
    assert all(np.array_equal(a[k], after[k]) for k in a)


@settings(max_examples=25, deadline=None)
@given(hierarchies(), st.integers(0, 2**16), st.booleans(), st.integers(1, 2))
def test_compiled_product_is_the_numpy_product(hierarchy, seed, stochastic, m):
    """assemble_rows gives every node row (next states, probabilities, reward, known) exactly
    as the numpy assembly, stochastic factors and learned termination included."""
    mdp = FactoredMDP.random(hierarchy, seed, stochastic)
    model = FactoredModel(hierarchy, m)
    _feed(model, mdp, seed, 200)
    for name in ["root", *(n.name for n in hierarchy.nodes if not hierarchy.is_composite(n.name))]:
        try:
            compiled, numpy_node = (NodeModel(model, name, gamma=0.9, v_max=10.0) for _ in range(2))
        except ValueError:
            continue  # a node whose parents leave its features (refused: not what is tested here)
        numpy_node._kernel_tables = lambda: None
        compiled.rebuild()
        numpy_node.rebuild()
        for field in ("nxt", "prob", "reward", "known", "values"):
            np.testing.assert_array_equal(getattr(compiled, field), getattr(numpy_node, field), err_msg=f"{name}.{field}")
        assert compiled.known_changes == numpy_node.known_changes


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("m", [1, 3])
def test_published_distribution_moves_only_past_replan_delta(seed, m):
    """A row publishes its empirical distribution when it becomes known (``m`` samples) and
    again only once that moved more than REPLAN_DELTA in L1 from the published one (a reference
    in plain Python, fraction by fraction)."""
    rng = np.random.default_rng(seed)
    values = rng.choice(3, size=600, p=rng.dirichlet([1, 1, 1])).tolist()
    table = TransitionCounts(m, 1)
    counts = [0, 0, 0]
    order: list[int] = []  # the slots: values in the order first seen
    published = None
    for value in values:
        table.add(0, value)
        if value not in order:
            order.append(value)
        counts[value] += 1
        n = sum(counts)
        empirical = [counts[v] / n for v in order]
        if n >= m:
            if published is None:
                published = empirical
            else:
                old = published + [0.0] * (len(empirical) - len(published))
                if sum(abs(e - p) for e, p in zip(empirical, old)) > REPLAN_DELTA:
                    published = empirical
        row = table.row_of[0]
        got = table.probs[row, : len(order)].tolist()
        assert got == (published + [0.0] * (len(order) - len(published)) if published is not None else [0.0] * len(order))


def _plan_kept_and_fresh(hierarchy, seed: int, m: int, row_by_row: bool = False) -> list[NodeModel]:
    """Two models fed the same random stochastic transitions, one keeping its compiled bundles
    between calls, one building them afresh at every call (``row_by_row``: the second instead
    re-plans action by action, as without the compiled re-plan); their root nodes planned and
    queried alike after every batch, and compared (see the tests below)."""

    class FreshModel(FactoredModel):
        def _step_arguments(self):
            self._arguments_for = ()
            return super()._step_arguments()

    class FreshNode(NodeModel):
        def _kernel(self):
            self._kernel_of = None
            return super()._kernel()

        def _assembly_arguments(self):
            self._assembly_for = None
            return super()._assembly_arguments()

    class RowsNode(NodeModel):
        def _replan_compiled(self, bundle):
            self._replan_rows()

    mdp = FactoredMDP.random(hierarchy, seed, True)
    kept, fresh = FactoredModel(hierarchy, m), (FactoredModel if row_by_row else FreshModel)(hierarchy, m)
    nodes = [NodeModel(kept, "root", gamma=0.9, v_max=10.0), (RowsNode if row_by_row else FreshNode)(fresh, "root", gamma=0.9, v_max=10.0)]
    rng = np.random.default_rng(seed)
    for steps in (2, 10, 60, 60, 60, 60):  # a few first: the nodes plan before a stochastic factor widens them
        _feed(kept, mdp, seed, steps)
        _feed(fresh, mdp, seed, steps)
        seed += 1
        state = [int(rng.integers(n)) for n in hierarchy.nvec]
        views = [node.planned() for node in nodes]  # a query's copies first: the learner's arrays stay as they were
        assert views[0].values.tolist() == views[1].values.tolist()
        assert [node.act(state) for node in nodes] == [nodes[0].act(state)] * 2
        for name in ("nxt", "prob", "reward", "known", "values", "reach"):
            np.testing.assert_array_equal(getattr(nodes[0], name), getattr(nodes[1], name), err_msg=name)
        assert (nodes[0].known_changes, nodes[0].backups) == (nodes[1].known_changes, nodes[1].backups)
    return nodes


@settings(max_examples=20, deadline=None)
@given(hierarchies(), st.integers(0, 2**16), st.integers(1, 2))
def test_kept_compiled_bundles_plan_as_fresh_ones(hierarchy, seed, m):
    """The compiled bundles a model and its nodes keep between steps (the stores' arrays for
    counting and for a node's assembly, a node's arrays for planning) are rebuilt whenever an array is replaced: a store
    growing, a stochastic factor widening a node, a planned view's copies. Planning with them
    kept gives every value, reach and row exactly as building them afresh at every call."""
    _plan_kept_and_fresh(hierarchy, seed, m)


def test_kept_compiled_bundles_plan_as_fresh_ones_across_a_widening():
    """The same on a node that a stochastic factor widens (its arrays replaced mid-run)."""
    from sb3_csrl.hierarchy import Hierarchy, Task

    hierarchy = Hierarchy(
        features={"f0": 3, "f1": 3}, actions=["a0", "a1"],
        nodes=[Task("T", ["f0", "f1"], ["a0", "a1"], goal={"f0": 2})], root=["T"],
    )
    nodes = _plan_kept_and_fresh(hierarchy, 0, 1)
    assert nodes[0].nxt.shape[2] > 1, "the stochastic factors widened the node"


def _one_task_of_two_features():
    from sb3_csrl.hierarchy import Hierarchy, Task

    return Hierarchy(
        features={"f0": 3, "f1": 2}, actions=["a0", "a1"], nodes=[Task("task0", ["f0", "f1"], ["a0"], goal={"f0": 0})], root=["task0"],
    )


@settings(max_examples=50, deadline=None)
@given(hierarchies(), st.integers(0, 2**16), st.integers(1, 2))
@example(_one_task_of_two_features(), 96, 1)  # a widening mid-re-plan: calling again from the first action relinked rows twice
def test_the_compiled_re_plan_plans_as_action_by_action(hierarchy, seed, m):
    """A node's re-plan in one compiled call (the marked values' states gathered, each action's
    rows assembled and relinked, then one value iteration) gives every row, value and reach,
    the count of rows that switched between known and unknown and the backups exactly as
    re-planning action by action in Python."""
    _plan_kept_and_fresh(hierarchy, seed, m, row_by_row=True)


def test_the_compiled_re_plan_plans_as_action_by_action_across_a_widening():
    """The same where a stochastic factor widens the node in the middle of a re-plan (the
    call returns, the node widens and calls again; the actions assembled before count their
    known changes once)."""
    from sb3_csrl.hierarchy import Hierarchy, Task

    hierarchy = Hierarchy(
        features={"f0": 3, "f1": 3}, actions=["a0", "a1"],
        nodes=[Task("T", ["f0", "f1"], ["a0", "a1"], goal={"f0": 2})], root=["T"],
    )
    nodes = _plan_kept_and_fresh(hierarchy, 0, 1, row_by_row=True)
    assert nodes[0].nxt.shape[2] > 1, "the stochastic factors widened the node"


def test_a_count_kernel_that_never_sees_the_stores_grow_fails_loudly_and_counts_nothing():
    """A bundle that is never rebuilt (the bug its generation stamp prevents) asks for room
    for good: observe raises after a few attempts instead of looping, the step uncounted."""
    from sb3_csrl.hierarchy import Hierarchy, Task

    class StaleModel(FactoredModel):
        def _step_arguments(self):
            if not hasattr(self, "_stale"):
                self._stale = super()._step_arguments()
            return self._stale

    hierarchy = Hierarchy(
        features={"f0": 3, "f1": 3}, actions=["a0", "a1"],
        nodes=[Task("T", ["f0", "f1"], ["a0", "a1"], goal={"f0": 2})], root=["T"],
    )
    mdp = FactoredMDP.random(hierarchy, 0, True)
    model = StaleModel(hierarchy, 1)
    with pytest.raises(RuntimeError, match="no room in the count stores after 8 attempts") as failed:
        for step in range(10_000):
            before = model.state_dict()
            _feed(model, mdp, step, 1)
    after = model.state_dict()
    assert before.keys() == after.keys() and all(np.array_equal(before[k], after[k]) for k in before)
    assert "action" in str(failed.value)


def test_numba_disabled_learns_what_the_compiled_kernels_learn():
    """Under ``NUMBA_DISABLE_JIT=1`` (numba's debugging switch) the kernels run as Python and
    their bundles are plain objects: the same learning, count for count."""
    import hashlib
    import os
    import subprocess
    import sys

    script = (
        "import hashlib, numpy as np\n"
        "from sb3_csrl import CSRL\n"
        "m = CSRL('CSRL/PickupPlace-v0', seed=3).learn(1500)\n"
        "h = hashlib.sha256()\n"
        "for k, v in sorted(m.core.model.state_dict().items()):\n"
        "    h.update(k.encode()); h.update(np.ascontiguousarray(v).tobytes())\n"
        "print(h.hexdigest(), m._episode_num)\n"
    )
    env = {**os.environ, "NUMBA_DISABLE_JIT": "1"}
    done = subprocess.run([sys.executable, "-W", "ignore", "-c", script], env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    from sb3_csrl import CSRL

    model = CSRL("CSRL/PickupPlace-v0", seed=3).learn(1500)
    h = hashlib.sha256()
    for k, v in sorted(model.core.model.state_dict().items()):
        h.update(k.encode())
        h.update(np.ascontiguousarray(v).tobytes())
    assert done.stdout.split() == [h.hexdigest(), str(model._episode_num)]
