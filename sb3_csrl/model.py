"""The factored model CSRL learns (Algorithm 1, lines 11-28) and the node models built from it (Theorem 1).

- :class:`FactoredModel` owns the counts of every factor and reward
  (:mod:`sb3_csrl.counts`) and updates them from one transition: one compiled call a step
  (:func:`sb3_csrl.counts.count_step`), whose events (the rows whose published model changed)
  it forwards to the nodes reading them.
- :class:`NodeModel` is the model of one node over its own features ``F_i``: the product
  of its components' factors (Theorem 1, compiled in :func:`assemble_rows`), unknown pairs
  sent to the fictitious state, goal states terminal. It re-assembles only the rows that a
  changed count touches and re-plans with :func:`sb3_csrl.planning.propagate`.

**Termination.** gymnasium's ``terminated`` says that the *next* state is terminal, worth 0.
A node's row therefore holds ``P(s', episode goes on | s, a) = prod_k P(C_k' | Par(C_k, a), a)
* (1 - P(end | u, a, u'))``, with ``u'`` read off ``s'``: its mass is the probability that the
episode goes on. A next state observed as terminal contributes no value and no optimism
(it was never acted from, so it is unknown: weighted by the full next-state distribution it
would be worth ``v_max`` and draw the agent to it, a slip into a hole); the probability of
ending may depend on where a stochastic step lands; and deterministic termination is known
from the same ``m`` samples as the reward (from each ``u`` one ``u'``). The reward features
lie inside every node where the action applies, so every such node can fold the end in. A
landing value not yet seen from ``u`` takes the row's marginal probability of ending.
"""

from __future__ import annotations

import copy
import operator
import time
from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import numba
import numpy as np
from numba import njit

from sb3_csrl import planning
from sb3_csrl.counts import (  # noqa: F401  (read through this module too; the types: numba's caches name them here)
    CHANGED, DENSE_INDEX_LIMIT, NEEDS_ROOM, NEEDS_SLOT, RAISED, STRUCTURAL, AssemblyArguments, AssemblyArgumentsType, CountArguments,
    CountStore, NodeSortsType, RewardArrays, RewardCounts, TransitionArrays, TransitionCounts, check_saved, count_step,
)
from sb3_csrl.conditions import pseudo_reward_values
from sb3_csrl.hierarchy import Hierarchy, condition_mask, mixed_radix
from sb3_csrl.marks import RowMarks
from sb3_csrl.parents import FactorParents, FactorSource, ParentLearning, factor_source


def optimistic_value(r_max: float, gamma: float) -> float:
    """R-MAX's value of the fictitious state: an upper bound on every value. It is
    ``r_max / (1 - gamma)``, and never below 0, the value of a terminal state (with
    rewards that are all negative, ending the episode at once is the best conceivable)."""
    return max(float(r_max), 0.0) / (1.0 - gamma)


MAX_NODE_STATES = 20_000_000
"""Largest node state space planned over densely (the household root is 1.6 million)."""


_NO_RAISED = (np.zeros((1, 1), dtype=np.int64), np.zeros(1, dtype=np.int64))
_ALL_BACKUPS = np.int64(1) << 60  # value iteration's budget of backups: no limit


def compiled_entry(dispatcher: Any, *args: Any) -> Any:
    """``dispatcher``'s compiled function for the numba types of ``args`` (compiled, or loaded
    from numba's cache, if need be), to be called without the dispatcher. The dispatcher types
    every argument of every call, and typing a compiled object (a bundle) costs more than the
    learner's small kernels do; the compiled function itself checks nothing, so its caller
    gives arguments of exactly these types on every call (ints, floats, bools, C-contiguous
    arrays of the same dtype and dimensions, the same kind of bundle). Under
    ``NUMBA_DISABLE_JIT=1`` (no compiled functions) it is the Python function itself."""
    if not hasattr(dispatcher, "overloads"):
        return dispatcher
    signature = tuple(numba.typeof(a) for a in args)
    if signature not in dispatcher.overloads:
        dispatcher.compile(signature)
    return dispatcher.overloads[signature].entry_point


_INT64 = np.dtype(np.int64)


def index_vector(values: np.ndarray) -> np.ndarray:
    """``values`` as a C-contiguous int64 vector (itself when it is one already): the state
    arrays the kernels called through :func:`compiled_entry` are compiled for."""
    if values.dtype is _INT64 and values.ndim == 1 and values.flags.c_contiguous:
        return values
    return np.ascontiguousarray(values, dtype=np.int64).reshape(-1)


class FactorUpdate(NamedTuple):
    """What one step updates for one component: its factor's key, and the (feature, stride)
    pairs that turn the state into the parent value and the next state into the value."""

    key: tuple[int, int]
    parent_digits: tuple[tuple[int, int], ...]
    value_digits: tuple[tuple[int, int], ...]


def _digits(nvec: np.ndarray, features: Sequence[int]) -> tuple[tuple[int, int], ...]:
    return tuple(zip(features, mixed_radix(nvec, features).tolist()))


@njit(cache=True)
def assemble_rows(states, j, m_local, a, nxt, prob, reward, known):
    """Theorem 1's product for rows ``(states, j)`` of a node, as :meth:`NodeModel._assemble_arrays`
    computes it: per state, the outer product of its components' next values (the component
    order of the node, one slot of each table in turn) with the product of their published
    probabilities, times the probability that the episode goes on where it lands; then the
    non-zero entries first (in that order) and the branching cut to the most any state needs.
    Returns the rows that switched between known and unknown, or ``-width`` (nothing
    written) when the node's branching must first grow to ``width``. ``a``: the node's
    :class:`AssemblyArguments`, each field read where it is used (see
    :func:`sb3_csrl.counts.named_bundle`); ``nxt`` to ``known``: the node's model, written."""
    n, K = states.shape[0], a.uses.shape[1]
    reward_use, r_start = a.reward_use[j], a.r_start[j]
    combos = 1
    for c in range(K):
        combos *= a.t_width[a.table_t[j, c]]
    cn = np.zeros((n, combos), dtype=np.int64)
    cp = np.zeros((n, combos), dtype=np.float64)
    tn = np.empty(combos, dtype=np.int64)
    tp = np.empty(combos, dtype=np.float64)
    row_known = np.empty(n, dtype=np.bool_)
    r_rows = np.empty(n, dtype=np.int64)
    most = 1
    for i in range(n):
        s = states[i]
        r_row = a.r_index[r_start + a.stack[reward_use, s]]
        r_rows[i] = r_row
        ok = a.r_total[r_row] >= m_local
        cur = 1
        cn[i, 0] = 0
        cp[i, 0] = 1.0
        for c in range(K):
            t = a.table_t[j, c]
            row = a.t_index[a.table_start[j, c] + a.stack[a.uses[j, c], s]]
            ok = ok and a.t_total[row] >= m_local
            w = a.t_width[t]
            base = a.offset_start[c]
            if w == 1:
                v = a.offsets[base + a.t_values[row, 0]]
                p = a.t_probs[row, 0]
                for q in range(cur):
                    cn[i, q] += v
                    cp[i, q] *= p
            else:
                for q in range(cur):
                    tn[q] = cn[i, q]
                    tp[q] = cp[i, q]
                for q in range(cur):
                    for b in range(w):
                        cn[i, q * w + b] = tn[q] + a.offsets[base + a.t_values[row, b]]
                        cp[i, q * w + b] = tp[q] * a.t_probs[row, b]
                cur *= w
        row_known[i] = ok
        if a.learned_termination:  # a next state that ends the episode is worth 0: drop its mass
            for q in range(combos):
                landed = a.stack[reward_use, cn[i, q]]
                end = a.r_done[r_row]
                for b in range(a.r_outcomes.shape[1]):
                    if a.r_published[r_row, b] and a.r_outcomes[r_row, b] == landed:
                        end = a.r_outcome_prob[r_row, b]
                        break
                cp[i, q] = cp[i, q] * (1.0 - end)
        nonzero = 0
        for q in range(combos):
            if cp[i, q] > 0.0:
                nonzero += 1
        most = max(most, nonzero)
    width = most if most < combos else combos
    if width > nxt.shape[2]:
        return -width
    changes = 0
    for i in range(n):
        s = states[i]
        b = 0
        if width < combos:  # keep the branching small: non-zero entries first, then cut
            for q in range(combos):
                if cp[i, q] > 0.0 and b < width:
                    nxt[s, j, b] = cn[i, q]
                    prob[s, j, b] = cp[i, q]
                    b += 1
            for q in range(combos):
                if not cp[i, q] > 0.0 and b < width:
                    nxt[s, j, b] = cn[i, q]
                    prob[s, j, b] = cp[i, q]
                    b += 1
        else:
            for q in range(combos):
                nxt[s, j, q] = cn[i, q]
                prob[s, j, q] = cp[i, q]
            b = combos
        for q in range(b, nxt.shape[2]):
            nxt[s, j, q] = 0
            prob[s, j, q] = 0.0
        reward[s, j] = a.r_mean[r_rows[i]]
        if known[s, j] != row_known[i]:
            changes += 1
        known[s, j] = row_known[i]
    return changes


@njit(cache=True)
def assemble_and_relink(kernel, bundle, states, j, m_local):
    """Algorithm 1, line 22, for the rows ``(states, j)`` of a node in one compiled call:
    :func:`assemble_rows` with the node's fixed arguments ``bundle`` (its
    :class:`AssemblyArguments`, see :meth:`NodeModel._assembly_arguments`) into the arrays of
    ``kernel`` (its :class:`~sb3_csrl.planning.NodeKernel`), then the rows' predecessor links
    (:func:`sb3_csrl.planning.relink`). Returns what ``assemble_rows`` returns (below 0:
    nothing written, nor relinked)."""
    model = kernel.model
    changes = assemble_rows(states, j, m_local, bundle, model.nxt, model.prob, model.reward, model.known)
    if changes >= 0:
        planning.relink(model, kernel.links, states, j)
    return changes


@njit(cache=True)
def replan_rows(kernel, bundle, sorts, marked, first, m_local, tol, max_backups):
    """Algorithm 1, lines 22-23, for one node in one compiled call: the states of every marked
    ``(local action j, parent row u, value)`` triple in ``marked`` (those whose parent values
    in row ``u`` of the node's stack are ``value``: ``sorts``, a :class:`~sb3_csrl.counts.NodeSorts`), per
    action ascending and each once, re-assembled and relinked (:func:`assemble_and_relink`;
    the actions before ``first`` were already), then value iteration from them all, action by
    action (:func:`sb3_csrl.planning.propagate_in`). Returns ``(known changes, backups, -1)``, or
    ``(-width, known changes so far, j)`` when action ``j``'s rows need the branching grown to
    ``width`` first (nothing solved; the caller widens and calls again from ``j``)."""
    model = kernel.model
    seen = kernel.queued  # all False, and left so
    n_total = 0
    for i in range(marked.shape[0]):
        at = sorts.starts_at[marked[i, 1]] + marked[i, 2]
        n_total += sorts.starts[at + 1] - sorts.starts[at]
    gathered = np.empty(n_total, dtype=np.int64)
    seeds = np.empty(n_total, dtype=np.int64)
    n_seeds = 0
    changes = 0
    for j in range(model.nxt.shape[1]):
        n = 0
        for i in range(marked.shape[0]):
            if marked[i, 0] != j:
                continue
            u = marked[i, 1]
            at = sorts.starts_at[u] + marked[i, 2]
            for r in range(sorts.starts[at], sorts.starts[at + 1]):
                s = sorts.order[u, r]
                if not seen[s]:
                    seen[s] = True
                    gathered[n] = s
                    n += 1
        if n == 0:
            continue
        states = np.sort(gathered[:n])
        for i in range(n):
            seen[states[i]] = False
        if j >= first:
            c = assemble_and_relink(kernel, bundle, states, j, m_local)
            if c < 0:
                return c, changes, j
            changes += c
        seeds[n_seeds : n_seeds + n] = states
        n_seeds += n
    backups = planning.propagate_in(
        model, kernel.links, kernel.values, kernel.reach, seeds[:n_seeds], tol, max_backups, kernel.queue, kernel.queued,
    )
    return changes, backups, -1


class FactoredModel:
    """All transition and reward counts of a hierarchy, updated from real transitions.

    A change to a row (it became known, or its known distribution moved) is forwarded to
    every :class:`NodeModel` that uses that row, which re-assembles just those states.
    With ``parent_learning`` each factor also tests subsets of its Theorem-1 parents
    (:mod:`sb3_csrl.parents`); :attr:`sources` says which counts planning reads per factor.
    """

    #: Calls of the count kernel for one step at most: it asks for room (rows, a transition
    #: slot, a reward slot) a few times at most, as each answer grows a store once.
    MAX_STEP_ATTEMPTS = 8

    def __init__(self, hierarchy: Hierarchy, m: int, parent_learning: ParentLearning | None = None) -> None:
        self.hierarchy = hierarchy
        self.m = m
        self.parent_learning = parent_learning
        self._readers: dict[tuple[int, int], list[NodeModel]] = {}  # factor key -> nodes reading it
        nvec = hierarchy.nvec
        # every table of the model in two stores, so that one compiled call counts a step
        dense = lambda domains: sum(d for d in domains if d <= DENSE_INDEX_LIMIT)  # noqa: E731  (the index's size)
        transition_domains = [hierarchy.domain_size(hierarchy.parent(k, a)) for k, a in hierarchy.factor_keys()]
        reward_domains = [hierarchy.domain_size(hierarchy.reward_parent(a)) for a in range(hierarchy.n_actions)]
        self.transition_store = CountStore({}, TransitionCounts._slot_fields, dense(transition_domains))
        self.reward_store = CountStore(RewardCounts._row_fields, RewardCounts._slot_fields, dense(reward_domains))
        self.transitions: dict[tuple[int, int], TransitionCounts] = {
            key: TransitionCounts(m, hierarchy.domain_size(hierarchy.parent(key[0], key[1])), self.transition_store)
            for key in hierarchy.factor_keys()
        }
        learned_termination = hierarchy.goal is None  # else the root goal says when episodes end
        self.learned_termination = learned_termination
        self.rewards = [
            RewardCounts(m, hierarchy.domain_size(hierarchy.reward_parent(a)), learned_termination, self.reward_store)
            for a in range(hierarchy.n_actions)
        ]
        # Per action, per component: what one step updates, as plain Python tuples (cheap).
        self._plan: list[list[FactorUpdate]] = [
            [
                FactorUpdate(
                    (comp.index, hierarchy.factor_action(comp.index, a)),
                    _digits(nvec, hierarchy.parent(comp.index, a)),
                    _digits(nvec, comp.features),
                )
                for comp in hierarchy.components
            ]
            for a in range(hierarchy.n_actions)
        ]
        self._reward_plan = [_digits(nvec, hierarchy.reward_parent(a)) for a in range(hierarchy.n_actions)]
        # parent learning: per factor with candidates, its subset tests (none when off)
        self.parents: dict[tuple[int, int], FactorParents] = {}
        if parent_learning is not None:
            for key in self.transitions:
                candidates = hierarchy.parent(*key)
                if candidates:
                    self.parents[key] = FactorParents(
                        candidates, nvec, parent_learning, lambda domain: TransitionCounts(m, domain, self.transition_store),
                    )
        self.sources: dict[tuple[int, int], FactorSource] = {key: self._source(key) for key in self.transitions}
        self.sources_version = 0  # bumped when a factor switched to another parent subset
        self.subscribers: list[NodeModel] = []
        self._reward_readers: list[list[NodeModel]] | None = None  # per action: the subscribers that have it
        self._mark_table: tuple[int, list[Any]] | None = None  # (sources_version, what a step's changes mark: see _marks)
        self.max_threshold = m  # the highest per-node threshold (NodeModel.raise_threshold)
        self.version = 0  # bumped whenever a known row changed
        self.structure_version = 0  # bumped when a row became known
        self.reweights = 0  # bumped when a known row's published distribution moved
        self.changes = dict.fromkeys(self.transitions, 0)  # per factor: bumped when a row of it in use changed
        self.n_features = len(hierarchy.features)
        self._parent_action_pairs = max(1, hierarchy.n_parent_action_pairs())  # known_fraction's denominator (the logger's, every few episodes)
        self._step = np.zeros(2 * self.n_features, dtype=np.int64)  # a state and a next state, as count_step takes them
        self._n_actions = hierarchy.n_actions
        self._step_plan = self._compiled_plan()
        self._events = np.zeros((len(hierarchy.components) + 1, 3), dtype=np.int64)  # count_step's: (component, parent, flags)
        self._new_rows = np.zeros((len(hierarchy.components) + 1, 3), dtype=np.int64)  # and (component, parent, row)
        self._raised_for: tuple[int, ...] = ()  # the node thresholds the raised arrays were built for
        self._arguments_for: tuple[Any, ...] = ()  # what count_step's bundled arguments were built for
        self._count: Any = None  # count_step as compiled for the bundle _count_for (see compiled_entry)
        self._count_for: CountArguments | None = None

    def _compiled_plan(self) -> tuple[np.ndarray, ...] | None:
        """:func:`count_step`'s plan arrays (per action and component: the factor's table and
        parent digits; per component its value digits), ``None`` where a step must be counted
        table by table: parent learning (its tests count in Python) or a table without a dense
        index."""
        h = self.hierarchy
        if self.parents or any(t.index_start < 0 for t in (*self.transitions.values(), *self.rewards)):
            return None
        A, K = h.n_actions, len(h.components)

        def digits(rows: list[tuple[tuple[int, int], ...]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
            width = max(1, max(len(r) for r in rows))
            feat, stride = np.zeros((len(rows), width), dtype=np.int64), np.zeros((len(rows), width), dtype=np.int64)
            for i, r in enumerate(rows):
                feat[i, : len(r)] = [f for f, _ in r]
                stride[i, : len(r)] = [st for _, st in r]
            return feat, stride, np.array([len(r) for r in rows], dtype=np.int64)

        table_of = np.array([[self.transitions[u.key].t for u in per_action] for per_action in self._plan], dtype=np.int64).reshape(A, K)
        pf, ps, pn = digits([u.parent_digits for per_action in self._plan for u in per_action])
        vf, vs, vn = digits([u.value_digits for u in self._plan[0]] if A else [()])
        rf, rs, rn = digits(self._reward_plan)
        index_start = np.array([t.index_start for t in self.transitions.values()], dtype=np.int64)
        order = np.argsort([t.t for t in self.transitions.values()])
        r_index_start = np.array([r.index_start for r in self.rewards], dtype=np.int64)
        return (
            table_of, pf.reshape(A, K, -1), ps.reshape(A, K, -1), pn.reshape(A, K), vf, vs, vn,
            index_start[order], rf, rs, rn, r_index_start,
        )

    def _raised_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """Per transition table, the raised thresholds (above ``m``) of the nodes reading it, and
        those of every node for the rewards: a row reaching one became known in that node."""
        thresholds = tuple(node.m_local for node in self.subscribers)
        if thresholds != self._raised_for or not hasattr(self, "_raised"):
            above = lambda nodes: sorted({n.m_local for n in nodes if n.m_local > self.m})  # noqa: E731
            per_table = {self.transitions[key].t: above(nodes) for key, nodes in self._readers.items()}
            width = max([1, *(len(v) for v in per_table.values())])
            raised = np.zeros((self.transition_store.n_tables, width), dtype=np.int64)
            for t, values in per_table.items():
                raised[t, : len(values)] = values
            self._raised = (raised, np.array(above(self.subscribers) or [0], dtype=np.int64))
            self._raised_for = thresholds
        return self._raised

    def observe(self, state: Sequence[int], action: int, reward: float, next_state: Sequence[int], terminated: bool) -> None:
        """Count one real transition (Algorithm 1, lines 25-28): one compiled call a step
        (:func:`~sb3_csrl.counts.count_step`), else, with parent learning or a table without a dense index,
        table by table."""
        if self._step_plan is None:
            self._observe_tables(state, action, reward, next_state, terminated)
            return
        step, n = self._step, self.n_features  # count_step reads the first half as the state
        try:
            if len(state) != n or len(next_state) != n:
                raise ValueError
            step[:] = state + next_state if type(state) is list and type(next_state) is list else [*state, *next_state]
        except (TypeError, ValueError, OverflowError):  # not whole numbers, nested, or of another length
            raise ValueError(
                f"a transition's state and next state need {self.n_features} feature values each "
                f"({', '.join(self.hierarchy.feature_names)}), got {state!r} and {next_state!r}"
            ) from None
        action, reward, terminated = int(action), float(reward), bool(terminated)
        if not 0 <= action < self._n_actions:  # count_step indexes its plan by it, unchecked
            raise ValueError(f"action {action} is none of the {self.hierarchy.n_actions} actions {self.hierarchy.actions}")
        for _ in range(self.MAX_STEP_ATTEMPTS):
            bundle = self._step_arguments()
            if self._count_for is not bundle:  # count_step compiled for this bundle's type, called as it is
                self._count = compiled_entry(count_step, action, step, reward, terminated, bundle)
                self._count_for = bundle
            n, n_new = self._count(action, step, reward, terminated, bundle)
            if n >= 0:
                break
            if n == NEEDS_ROOM:  # the step sees more new parent values than the stores have rows
                self.transition_store.reserve(len(self._plan[action]))
                self.reward_store.reserve(1)
            else:  # a row saw one more value (outcome) than its slots
                store = self.transition_store if n == NEEDS_SLOT else self.reward_store
                store.widen(store.slots + 1)
        else:  # each answer above grows a store once: more means the kernel does not see the stores grow
            raise RuntimeError(
                f"internal error: counting action {action} still found no room in the count stores after "
                f"{self.MAX_STEP_ATTEMPTS} attempts (last answer {n}); nothing of the step was counted"
            )
        if n_new:
            for k, parent, row in self._new_rows[:n_new].tolist():
                (self.transitions[self._plan[action][k].key] if k >= 0 else self.rewards[action]).record_row(parent, row)
        if n:
            marks = self._marks()[action]
            for k, parent, flags in self._events[:n].tolist():
                self._count_change(self._plan[action][k].key if k >= 0 else None, flags)
                for marked, pairs, use, occupied in marks[k]:  # k = -1: the reward's, last (RowMarks.mark_value, inlined)
                    if parent < len(occupied) and occupied[parent]:
                        marked.count += 1
                        pairs.add((use, parent))
                        marked.dirty = True

    def __getstate__(self) -> dict[str, Any]:
        """A copy or a pickle leaves the compiled bundle out (numba's objects neither pickle nor
        copy); the copy bundles its arrays again at its first step."""
        state = self.__dict__.copy()
        state.pop("_arguments", None)
        state["_arguments_for"] = ()
        state["_count"] = state["_count_for"] = state["_mark_table"] = None
        return state

    def _step_arguments(self) -> CountArguments:
        """:func:`count_step`'s arguments after the step's own: the plan, the raised thresholds
        and the stores' arrays, in one compiled bundle (built again when a store replaced one or
        a threshold was raised)."""
        ts, rs = self.transition_store, self.reward_store
        any_raised = self.max_threshold > self.m
        stamp = (ts.generation, rs.generation, any_raised and tuple(node.m_local for node in self.subscribers))
        if stamp != self._arguments_for:
            raised, r_raised = self._raised_arrays() if any_raised else _NO_RAISED
            plan = self._step_plan
            self._arguments = CountArguments(  # in the order of CountArguments.fields
                self.m, TransitionCounts.replan_delta, self.learned_termination, any_raised, self._events, self._new_rows,
                *plan[:7], raised, plan[7], ts.index, ts.used, ts.compiled(TransitionArrays),
                *plan[8:12], r_raised, rs.index, rs.used, rs.compiled(RewardArrays),
            )
            self._arguments_for = stamp
        return self._arguments

    def _changed(self, key: tuple[int, int] | None, action: int, parent: int, flags: int) -> None:
        """A row's published model changed (or it reached a node's raised threshold): the
        version counters move and every node reading the row marks it (``key`` None: the reward
        row of ``action``)."""
        self._count_change(key, flags)
        if key is None:
            for node in self._reward_readers_of(action):
                node.reward_changed(action, parent)
        else:
            for node in self._readers.get(key, ()):
                node.factor_changed(key, parent)

    def _count_change(self, key: tuple[int, int] | None, flags: int) -> None:
        """The version counters of a row's change (:meth:`_changed`)."""
        structural, raised = bool(flags & STRUCTURAL), bool(flags & RAISED)
        self.version += 1
        self.structure_version += structural or raised
        self.reweights += bool(flags & CHANGED) and not structural
        if key is not None:
            self.changes[key] += 1

    def _marks(self) -> list[list[tuple[tuple[Any, ...], ...]]]:
        """Per action, per component and then for the reward: the marks a change of the row
        the step counted makes, as ``(node's RowMarks, its marked pairs of the local action,
        use, which parent values occur)``: what :meth:`_changed` reaches through the readers,
        :meth:`NodeModel.factor_changed` (:meth:`~NodeModel.reward_changed`) and
        :meth:`~sb3_csrl.marks.RowMarks.mark_value`, found once per set of readers and sources,
        not per change (the marks empty their sets of pairs in place)."""
        held = self._mark_table
        if held is None or held[0] != self.sources_version:
            table = []
            for a, updates in enumerate(self._plan):
                per_row = [
                    tuple(
                        _mark_of(node, j, (u.key, j), self.sources[u.key], index)
                        for node in self._readers.get(u.key, ()) for j, index in node._uses.get(u.key, ())
                    )
                    for u in updates
                ]
                per_row.append(tuple(
                    _mark_of(node, j, ("reward", j), None, node.reward_index[j])
                    for node in self._reward_readers_of(a) for j in (node.action_slot[a],)
                ))
                table.append(per_row)
            held = self._mark_table = (self.sources_version, table)
        return held[1]

    def _observe_tables(self, state: Sequence[int], action: int, reward: float, next_state: Sequence[int], terminated: bool) -> None:
        """:meth:`observe` table by table (new rows, parent learning's tests)."""
        for key, parent_digits, value_digits in self._plan[action]:
            parent = 0
            for f, stride in parent_digits:
                parent += state[f] * stride
            value = 0
            for f, stride in value_digits:
                value += next_state[f] * stride
            table = self.transitions[key]
            changed = table.add(parent, value)
            structural = table.structural
            if self.parents:
                learner = self.parents.get(key)
                if learner is not None:
                    replaced, changed_in_use, bucket = learner.observe(state, parent, value)
                    if replaced:
                        self._use_subset(key, learner)
                        continue
                    if learner.selected is not None:  # planning reads the accepted subset's counts
                        table, changed, parent = learner.selected.counts, changed_in_use, bucket
                        structural = table.structural
            raised = self._known_in_raised_node(table.total[table.row_of[parent]], self._readers.get(key, ()))
            if changed or raised:
                self._changed(key, action, parent, CHANGED * changed | STRUCTURAL * structural | RAISED * raised)
        parent = outcome = 0
        for f, stride in self._reward_plan[action]:
            parent += state[f] * stride
            outcome += next_state[f] * stride
        rewards = self.rewards[action]
        known_before = rewards.n_known
        changed = rewards.add(parent, float(reward), bool(terminated), outcome)
        raised = self._known_in_raised_node(rewards.total[rewards.row_of[parent]], self.subscribers)
        if changed or raised:
            self._changed(None, action, parent, CHANGED * changed | STRUCTURAL * (rewards.n_known != known_before) | RAISED * raised)

    def _source(self, key: tuple[int, int]) -> FactorSource:
        """What planning reads for ``key``: the accepted parent subset's counts, else Theorem 1's."""
        candidates = self.hierarchy.parent(*key)
        learner = self.parents.get(key)
        if learner is None or learner.selected is None:
            return factor_source(self.transitions[key], candidates, candidates, self.hierarchy.nvec)
        return factor_source(learner.selected.counts, candidates, learner.features, self.hierarchy.nvec)

    def _use_subset(self, key: tuple[int, int], learner: FactorParents) -> None:
        """Planning reads another parent subset for ``key``: every row reading it is re-assembled."""
        self.sources[key] = self._source(key)
        self.changes[key] += 1
        self.version += 1
        self.structure_version += 1
        self.sources_version += 1
        for node in self._readers.get(key, ()):
            node.factor_replaced(key)

    def distribution(self, k: int, action: int, state: Sequence[int]) -> dict[tuple[int, ...], float]:
        """What the counts in use say of component ``k``'s next value after ``action`` in
        ``state``: the component's feature values -> empirical probability (empty: never seen)."""
        update = self._plan[action][k]
        source = self.sources[update.key]
        table = source.table
        parent = sum(int(state[f]) * stride for f, stride in update.parent_digits)
        row = table.row_of.get(int(source.project(np.int64(parent))))
        if row is None:
            return {}
        nvec = self.hierarchy.nvec
        used = int(np.count_nonzero(table.counts[row]))
        return {
            tuple(int(value // stride % nvec[f]) for f, stride in update.value_digits): count / table.total[row]
            for value, count in zip(table.values[row, :used].tolist(), table.counts[row, :used].tolist())
        }

    def _known_in_raised_node(self, count: int, nodes: Sequence[NodeModel]) -> bool:
        """A row just reached the raised threshold of one of ``nodes`` (see
        :meth:`NodeModel.raise_threshold`): the pair became known there."""
        return self.max_threshold > self.m and any(node.m_local == count for node in nodes)

    def subscribe(self, node: NodeModel) -> None:
        """Forward reward changes to ``node`` (its factors' readers it adds itself)."""
        self.subscribers.append(node)
        self._reward_readers = self._mark_table = None

    def unsubscribe(self, node: NodeModel) -> None:
        """Stop forwarding count changes to ``node``."""
        self.subscribers.remove(node)
        self._reward_readers = self._mark_table = None
        for readers in self._readers.values():
            if node in readers:
                readers.remove(node)

    def _reward_readers_of(self, action: int) -> list[NodeModel]:
        """The nodes that have ``action`` (a change of its reward row reaches only them)."""
        if self._reward_readers is None:
            self._reward_readers = [[n for n in self.subscribers if a in n.action_slot] for a in range(self.hierarchy.n_actions)]
        return self._reward_readers[action]

    def known_fraction(self) -> float:
        """Fraction of parent-action pairs (the sample-complexity term) that are known (a
        known bucket of an accepted parent subset counts for every parent value it pools)."""
        known = sum(s.table.n_known * (self.transitions[key].domain // s.table.domain) for key, s in self.sources.items())
        return known / self._parent_action_pairs

    def parents_pruned(self) -> int:
        """Candidate parent features (Theorem 1's) that the accepted subsets leave out, summed over factors."""
        return sum(len(p.candidates) - len(p.features) for p in self.parents.values())

    def state_dict(self) -> dict[str, np.ndarray]:
        """Every count table as named arrays (what a saved model holds)."""
        out: dict[str, np.ndarray] = {}
        for (k, a), table in self.transitions.items():
            for name, arr in table.state_dict().items():
                out[f"transition.{k}.{a}.{name}"] = arr
        for a, table in enumerate(self.rewards):
            for name, arr in table.state_dict().items():
                out[f"reward.{a}.{name}"] = arr
        for (k, a), learner in self.parents.items():
            for name, arr in learner.state_dict().items():
                out[f"parents.{k}.{a}.{name}"] = arr
        return out

    def _count_tables(self) -> list[Any]:
        """Every count table: the transitions', the rewards', parent learning's subsets'."""
        return [*self.transitions.values(), *self.rewards, *(t.counts for p in self.parents.values() for t in p.tests)]

    def publish_empirical(self) -> None:
        """Publish every row's empirical distribution, reward and termination as they stand,
        every row seen ``m`` times being known (no ``replan_delta`` lag). The deployment model
        (:meth:`sb3_csrl.execution.CSRLCore.deployed`) is a copy of the counts with ``m=1``
        published so: every pair seen at least once is known with what it was seen to do."""
        for table in self._count_tables():
            table.republish()
        self.version += 1
        self.changes = {key: n + 1 for key, n in self.changes.items()}

    def pessimistic_value(self, gamma: float) -> float:
        """What a pair never seen is worth to the deployment policy: ``min(0, r) / (1 - gamma)``
        with ``r`` the lowest mean reward seen (an absorbing state that pays the worst the data
        show; 0 where no reward below 0 was seen). It never depends on ``r_max``."""
        lows = [low for low in (table.lowest_mean() for table in self.rewards) if low is not None]
        return min([0.0, *lows]) / (1.0 - gamma)

    def load_state_dict(self, state: dict[str, np.ndarray], trusted: bool = False) -> None:
        """Restore the counts of :meth:`state_dict`, every table checked before any is restored
        (``trusted``: not checked, the state dict of a live model, as a deployment copy's);
        every node must then be rebuilt."""
        saved_learning = any(n.startswith("parents.") for n in state)
        if saved_learning and not self.parents:
            raise ValueError("the saved counts were learned with parent_learning: load them with parent_learning on")
        if self.parents and not saved_learning:
            raise ValueError("the saved counts were learned without parent_learning: it cannot be turned on for them")
        self.version += 1
        self.structure_version += 1
        tables = [(f"transition.{k}.{a}.", table) for (k, a), table in self.transitions.items()]
        tables += [(f"reward.{a}.", table) for a, table in enumerate(self.rewards)]
        groups = _by_table(state)
        learners = [(f"parents.{k}.{a}.", learner) for (k, a), learner in self.parents.items()]
        for prefix, table in [*tables, *learners] if not trusted else ():  # every table checked before any is restored
            try:
                table.check_state(groups.get(prefix, {}))
            except (ValueError, KeyError) as e:
                raise ValueError(f"model.{prefix}{str(e).strip(chr(39))}") from None
        for prefix, table in [*tables, *learners]:
            table.load_state_dict(groups.get(prefix, {}), checked=True)
        self.sources = {key: self._source(key) for key in self.transitions}
        self.sources_version += 1
        self.changes = {key: n + 1 for key, n in self.changes.items()}

    def copy_counts(self, other: FactoredModel) -> None:
        """Take a live model's counts: what ``load_state_dict(other.state_dict(), trusted=True)``
        restores, copied store to store (a deployment copy is made at every check of a
        benchmark; the state dict's arrays were most of its cost). ``other`` must be a model of
        the same hierarchy and parent learning; a row is known by this model's ``m``."""
        mine, theirs = self._count_tables(), other._count_tables()
        if (
            (self.transitions.keys(), self.parents.keys()) != (other.transitions.keys(), other.parents.keys())
            or [t.domain for t in mine] != [t.domain for t in theirs]
            or (self.transition_store.layout, self.reward_store.layout) != (other.transition_store.layout, other.reward_store.layout)
        ):  # checked before anything is copied
            raise ValueError("counts can be copied only between models of the same hierarchy and parent learning")
        self.version += 1
        self.structure_version += 1
        self.transition_store.copy_rows(other.transition_store)
        self.reward_store.copy_rows(other.reward_store)
        for table, source in zip(mine, theirs):
            table.copy_rows(source)
        for key, learner in self.parents.items():
            learner.copy_tests(other.parents[key])
        self.sources = {key: self._source(key) for key in self.transitions}
        self.sources_version += 1
        self.changes = {key: n + 1 for key, n in self.changes.items()}

    @property
    def epoch(self) -> tuple[int, int, int, int]:
        """What simulated outcomes of this model depend on: the one stamp task selection's cache
        checks (:class:`sb3_csrl.smdp.OutcomeCache` says what each change drops). Counts of
        rows that became known, of known rows re-weighted, of parent-subset switches, and the
        nodes' thresholds summed (one more per raise)."""
        return (self.structure_version, self.reweights, self.sources_version, sum(node.m_local for node in self.subscribers))


def _mark_of(node: NodeModel, j: int, use: tuple[Any, int], source: Any, index: np.ndarray) -> tuple[Any, ...]:
    """One entry of :meth:`FactoredModel._marks`: what :meth:`RowMarks.mark_value` reads."""
    marked = node.marked
    return marked, marked.values[j], use, marked.inverse_of(use, source, index)[3]


def _by_table(state: Mapping[str, Any]) -> dict[str, dict[str, Any]]:
    """The entries of a :meth:`FactoredModel.state_dict` by table, in one pass: ``"transition.K.A."``,
    ``"reward.A."`` or ``"parents.K.A."`` -> {the entry's name after it: array}."""
    groups: dict[str, dict[str, Any]] = {}
    for name, arr in state.items():
        parts = name.split(".", 3 if name.startswith(("transition.", "parents.")) else 2)
        groups.setdefault(".".join(parts[:-1]) + ".", {})[parts[-1]] = arr
    return groups


class NodeModel:
    """The learned model of one node over its features, and its value function.

    Theorem 1: ``P(F_i' | F_i, a)`` is the product over the components inside ``F_i`` of
    ``P(C_k' | Par(C_k, a), a)``. Any factor below the threshold sends ``(s, a)`` to the
    fictitious absorbing state worth ``v_max``. Goal states are terminal (worth the task's
    pseudo-reward, 0 without one), and a learned end of the episode takes its probability
    out of the row (see the module docstring). ``name="root"`` gives the global model.
    ``goal_directed`` breaks ties in the local value toward the goal (:mod:`sb3_csrl.planning`),
    an unknown pair reaching it with ``reach_unknown``.
    """

    def __init__(
        self, model: FactoredModel, name: str, gamma: float, v_max: float, tol: float = 1e-10, learned_termination: bool = True,
        goal_directed: bool = False, reach_unknown: float = 1.0,
    ) -> None:
        h = model.hierarchy
        self.learned_termination = learned_termination  # False: the root goal says when episodes end
        self.m_local = model.m  # this node's threshold; raised when the node is stuck (see raise_threshold)
        self.known_changes = 0  # rows that switched between known and unknown, ever
        self.model = model
        self.name = name
        self.gamma = gamma
        self.v_max = v_max
        self.tol = tol
        self.features = h.node_features(name)
        self.actions = np.array(h.effective_actions(name), dtype=np.int64)
        self._action_ids = self.actions.tolist()  # what act returns: Python ints, read without numpy
        self.action_slot = {int(a): j for j, a in enumerate(self.actions)}
        nvec = h.nvec
        self.n_states = h.domain_size(self.features)
        if self.n_states > MAX_NODE_STATES:
            raise ValueError(
                f"node {name!r} has {self.n_states:,} states over features "
                f"{[h.feature_names[f] for f in self.features]}; planning densely over more than "
                f"{MAX_NODE_STATES:,} is refused: split it into smaller tasks"
            )
        self.strides = mixed_radix(nvec, self.features)
        self._stride_of = dict(zip(self.features, self.strides.tolist()))
        self._stride_list = self.strides.tolist()
        # the node's features of a full vector, as a tuple (what state_index weighs by the strides)
        self._node_digits = operator.itemgetter(*self.features) if len(self.features) > 1 else (
            (lambda state, f=self.features[0]: (state[f],)) if self.features else (lambda state: ())
        )
        digits = self._digits(np.arange(self.n_states, dtype=np.int64))  # feature -> values column
        self.components = h.node_components(name)
        self._parent_indexes(h, digits)
        self._component_offsets(h)
        # goal states are terminal: the root's goal (if the hierarchy gives one) or the task's
        goal = h.goal if name == "root" else getattr(h.node(name), "goal", None)
        self.has_goal = goal is not None  # a task without one runs until the episode ends
        columns = {h.feature_names[f]: digits[f] for f in self.features}
        self.terminal = condition_mask(goal, columns, self.n_states) if goal is not None else np.zeros(self.n_states, dtype=bool)
        # what a goal state is worth to the task: its pseudo-reward (MAXQ's R~), 0 without one
        pseudo = None if name == "root" else getattr(h.node(name), "pseudo_reward", None)
        self.goal_value = np.where(self.terminal, pseudo_reward_values(pseudo, columns, self.n_states), 0.0)
        # goal-directed ties (planning module docstring): only a task with a goal has one to reach
        self.goal_directed = bool(goal_directed and self.has_goal)
        self.slack, self.reach_slack = planning.goal_slacks(tol, gamma) if self.goal_directed else (planning.TIE, planning.TIE_REACH)
        self.reach_unknown = float(reach_unknown)
        self._tables_for = -1  # the model's sources_version the kernel's table arrays were read for
        self._work: tuple[np.ndarray, np.ndarray] | None = None  # value iteration's buffers, kept (see _kernel)
        self._kernel_of: tuple[Any, ...] | None = None  # the arrays the compiled kernel holds, and it (see _kernel)
        self._assembly: AssemblyArguments | None = None  # assemble_and_relink's fixed arguments (see _assembly_arguments)
        self._assembly_for: tuple[int, int, int] | None = None
        self._assembler: tuple[Any, ...] | None = None  # (kernel, bundle, assemble_and_relink compiled for them)
        del digits
        S, A = self.n_states, len(self.actions)
        self.nxt = np.zeros((S, A, 1), dtype=np.int32)  # state indices: below MAX_NODE_STATES
        self.prob = np.zeros((S, A, 1), dtype=np.float64)
        self.reward = np.zeros((S, A), dtype=np.float64)
        self.known = np.zeros((S, A), dtype=bool)
        self.values = np.where(self.terminal, self.goal_value, v_max)
        self.reach = np.where(self.terminal, 1.0, self.reach_unknown)  # E[gamma^T] of reaching the goal
        self._replanner: tuple[Any, ...] | None = None  # (kernel, bundle, sorts, replan_rows compiled for them)
        self.version = 0  # bumped by every re-plan, so caches of this node's policy can tell
        self._planned_copy: tuple[tuple[int, int], NodeModel] | None = None  # see planned()
        self._reset_links()
        self.replans = 0
        self.backups = 0
        self.planning_time = 0.0
        # factor key -> the (local action, parent value of every state) pairs that read it
        self._uses: dict[tuple[int, int], list[tuple[int, np.ndarray]]] = {}
        for j, per_comp in enumerate(self.parent_index):
            for key, index in per_comp:
                self._uses.setdefault(key, []).append((j, index))
        for key in self._uses:
            model._readers.setdefault(key, []).append(self)
        model.subscribe(self)

    def _parent_indexes(self, h: Hierarchy, digits: dict[int, np.ndarray]) -> None:
        """For each local action and component the factor key and the parent value of every node
        state (:attr:`parent_index`), and for each action that of its reward features
        (:attr:`reward_index`). The distinct parent sets are the rows of one array (:attr:`_stack`,
        what :func:`assemble_rows` reads; MiniGrid's are all alike), each use reading its row
        through one view, so that the uses of one set share one sort (:meth:`_inverse_of`)."""
        names = h.feature_names
        sets: dict[tuple[int, ...], int] = {}  # parent set -> its row
        uses = []
        for a in self.actions:
            per_comp = []
            for comp in self.components:
                outside = set(h.parent(comp.index, int(a))) - set(self.features)
                if outside:
                    raise ValueError(
                        f"under action {h.actions[a]!r}, feature(s) {[names[f] for f in comp.features]} of node "
                        f"{self.name!r} depend on {sorted(names[f] for f in outside)}, which the node does not have: "
                        f"the DBN's parents must lie inside each planned task's features (or plan globally)"
                    )
                key = (comp.index, h.factor_action(comp.index, int(a)))
                per_comp.append((key, sets.setdefault(tuple(h.parent(comp.index, int(a))), len(sets))))
            uses.append(per_comp)
        for a in self.actions:
            outside = set(h.reward_parent(int(a))) - set(self.features)
            if outside:
                raise ValueError(
                    f"the reward of action {h.actions[a]!r} depends on {sorted(names[f] for f in outside)}, "
                    f"which node {self.name!r} does not have"
                )
        reward_rows = [sets.setdefault(tuple(h.reward_parent(int(a))), len(sets)) for a in self.actions]
        self._stack = np.empty((len(sets), self.n_states), dtype=np.int64)
        for features, u in sets.items():
            self._stack[u] = self._index(digits, features)
        views = list(self._stack)
        self.parent_index: list[list[tuple[tuple[int, int], np.ndarray]]] = [[(key, views[u]) for key, u in per] for per in uses]
        self._stack_use = np.array([[u for _, u in per] for per in uses], dtype=np.int64).reshape(len(self.actions), len(self.components))
        self.reward_index = [views[u] for u in reward_rows]
        self._reward_use = np.array(reward_rows, dtype=np.int64)
        set_of_use = {(key, j): u for j, per in enumerate(uses) for key, u in per}  # a use -> its row
        set_of_use.update({("reward", j): u for j, u in enumerate(reward_rows)})
        self.marked = RowMarks(self._stack, views, set_of_use, len(self.actions))  # the rows waiting for re-assembly

    def _component_offsets(self, h: Hierarchy) -> None:
        """What each value of each component adds to the node state index (its features'
        digits times the node's strides), per component and as one array (:attr:`_offsets`,
        component ``c``'s from ``_offset_start[c]``)."""
        nvec = h.nvec
        self.component_offset = []
        for comp in self.components:
            values = np.arange(h.domain_size(comp.features), dtype=np.int64)
            offset = np.zeros_like(values)
            for f, st in zip(comp.features, mixed_radix(nvec, comp.features)):
                offset += ((values // st) % nvec[f]) * self._stride_of[f]
            self.component_offset.append(offset)
        self._offsets = np.concatenate(self.component_offset) if self.component_offset else np.zeros(0, dtype=np.int64)
        self._offset_start = np.cumsum([0] + [len(o) for o in self.component_offset[:-1]]).astype(np.int64)

    # -- indexing ------------------------------------------------------------------------

    def _digits(self, index: np.ndarray) -> dict[int, np.ndarray]:
        nvec = self.model.hierarchy.nvec
        return {f: (index // st) % nvec[f] for f, st in zip(self.features, self.strides)}

    def _index(self, digits: dict[int, np.ndarray], features: Sequence[int]) -> np.ndarray:
        strides = mixed_radix(self.model.hierarchy.nvec, features)
        out = np.zeros(self.n_states, dtype=np.int64)
        for f, st in zip(features, strides):
            out += digits[f] * st
        return out

    def state_index(self, state: Sequence[int]) -> int:
        """Index of a full feature vector in this node's state space."""
        return int(sum(map(operator.mul, self._node_digits(state), self._stride_list)))

    def state_indices(self, states: np.ndarray) -> np.ndarray:
        """Vectorized :meth:`state_index` for feature vectors [N, n_features]."""
        return states[:, list(self.features)].astype(np.int64) @ self.strides

    # -- change notifications (sb3_csrl.marks) ------------------------------------------------

    def factor_changed(self, key: tuple[int, int], parent: int) -> None:
        """A count row in use changed (``parent``: its value over the features in use): mark
        the node rows that read it (the default-action model is shared: several actions)."""
        source = self.model.sources[key]
        for j, index in self._uses.get(key, ()):
            self.marked.mark_value(j, (key, j), source, index, parent)

    def factor_replaced(self, key: tuple[int, int]) -> None:
        """Planning reads another parent subset for ``key``: mark every row that reads it."""
        for j, _ in self._uses.get(key, ()):
            self.marked.mark_states(j, np.arange(self.n_states, dtype=np.int64))

    def reward_changed(self, action: int, parent: int) -> None:
        """A reward row changed: mark the node rows of that action that read it."""
        j = self.action_slot.get(action)
        if j is not None:
            self.marked.mark_value(j, ("reward", j), None, self.reward_index[j], parent)

    @property
    def dirty(self) -> bool:
        """Some rows wait for re-assembly (the next :meth:`plan`)."""
        return self.marked.dirty

    def pending_rows(self) -> np.ndarray:
        """(local action, state) pairs [n, 2] marked for re-assembly at the next plan."""
        return self.marked.rows()

    def mark_pending(self, rows: np.ndarray) -> None:
        """Mark (local action, state) pairs [n, 2] for re-assembly (a loaded node continues
        with the pending changes of the saved one)."""
        self.marked.mark_rows(rows)

    # -- assembly (Theorem 1) and planning -----------------------------------------------------

    def _kernel_tables(self) -> tuple[np.ndarray, np.ndarray] | None:
        """Per (local action, component): the store table id and index start of the counts in
        use, for :func:`assemble_rows`; ``None`` where a factor reads a parent subset (its values
        are projected) or a table has no dense index (then :meth:`_assemble_arrays` assembles)."""
        if self._tables_for != self.model.sources_version:
            sources = [[self.model.sources[key] for key, _ in per_comp] for per_comp in self.parent_index]
            plain = all(src.identity and src.table.index_start >= 0 for per in sources for src in per)
            plain = plain and all(r.index_start >= 0 for r in self.model.rewards)
            shape = (len(self.actions), len(self.components))
            self._tables = (
                np.array([[src.table.t for src in per] for per in sources], dtype=np.int64).reshape(shape),
                np.array([[src.table.index_start for src in per] for per in sources], dtype=np.int64).reshape(shape),
            ) if plain else None
            self._tables_for = self.model.sources_version
        return self._tables

    def _assembly_arguments(self) -> AssemblyArguments | None:
        """:func:`assemble_and_relink`'s fixed arguments (the node's parent indexes and offsets,
        the tables in use, the stores' arrays), in one compiled bundle, built again when a
        store replaced an array or planning reads other tables; ``None`` where
        :meth:`_kernel_tables` is (the numpy assembly)."""
        ts, rs = self.model.transition_store, self.model.reward_store
        stamp = (ts.generation, rs.generation, self.model.sources_version)
        if stamp != self._assembly_for:
            tables = self._kernel_tables()
            self._assembly = None if tables is None else AssemblyArguments(  # in the order of AssemblyArguments.fields
                self.learned_termination, self._stack_use, self._stack, self._offsets, self._offset_start, tables[0], tables[1],
                ts.index, ts.total, ts.values, ts.probs, ts.width, self._reward_use,
                np.array([self.model.rewards[a].index_start for a in self._action_ids], dtype=np.int64),
                rs.index, rs.total, rs.mean_reward, rs.outcomes, rs.outcome_published, rs.outcome_prob, rs.done_prob,
            )
            self._assembly_for = stamp
        return self._assembly

    def _assemble(self, j: int, states: np.ndarray) -> None:
        """Recompute the rows (states, action j) from the counts: Theorem 1's product (compiled,
        :func:`assemble_rows`, where every factor reads its own table), then relink them."""
        bundle = self._assembly_arguments()
        if bundle is None:
            self._assemble_arrays(j, states)
            planning.kernel_relink(self._kernel(), states, j)
            return
        states = index_vector(states)
        while True:
            kernel = self._kernel()
            held = self._assembler
            if held is None or held[0] is not kernel or held[1] is not bundle:  # compiled for these objects' types, called as it is
                self._assembler = (kernel, bundle, compiled_entry(assemble_and_relink, kernel, bundle, states, j, self.m_local))
            changes = self._assembler[2](kernel, bundle, states, j, self.m_local)
            if changes >= 0:
                break
            self._widen(-changes)
        self.known_changes += changes

    def _assemble_arrays(self, j: int, states: np.ndarray) -> None:
        """:meth:`_assemble` in numpy, for any source of counts (a parent subset's too)."""
        a = int(self.actions[j])
        rewards = self.model.rewards[a]
        reward_rows = rewards.lookup(self.reward_index[j][states])
        known = rewards.total[reward_rows] >= self.m_local
        reward = rewards.mean_reward[reward_rows]
        nxt = np.zeros((len(states), 1), dtype=np.int64)
        prob = np.ones((len(states), 1), dtype=np.float64)
        for (key, index), offset in zip(self.parent_index[j], self.component_offset):
            source = self.model.sources[key]  # the Theorem-1 parents' counts, or an accepted subset's
            table = source.table
            rows = table.lookup(source.project(index[states]))
            known &= table.total[rows] >= self.m_local
            width = table.width  # the table's own slots (its store's rows may have more, all empty)
            values, probs = offset[table.values[rows, :width]], table.probs[rows, :width]
            if values.shape[1] == 1:
                nxt = nxt + values
                prob = prob * probs
            else:  # outer product of the supports
                n = len(states)
                nxt = (nxt[:, :, None] + values[:, None, :]).reshape(n, -1)
                prob = (prob[:, :, None] * probs[:, None, :]).reshape(n, -1)
        if self.learned_termination:  # a next state that ends the episode is worth 0: drop its mass
            prob = prob * (1.0 - rewards.termination(reward_rows, self.reward_index[j][nxt]))
        if nxt.shape[1] > 1:  # keep the branching small: non-zero entries first, then cut
            width = max(1, int((prob > 0).sum(axis=1).max()))
            if width < nxt.shape[1]:
                order = np.argsort(prob <= 0, axis=1, kind="stable")[:, :width]
                nxt = np.take_along_axis(nxt, order, axis=1)
                prob = np.take_along_axis(prob, order, axis=1)
        width = nxt.shape[1]
        if width > self.nxt.shape[2]:
            self._widen(width)
        self.nxt[states, j, :width] = nxt
        self.prob[states, j, :width] = prob
        if width < self.nxt.shape[2]:
            self.nxt[states, j, width:] = 0
            self.prob[states, j, width:] = 0.0
        self.reward[states, j] = reward
        self.known_changes += int(np.count_nonzero(self.known[states, j] != known))
        self.known[states, j] = known

    def _widen(self, width: int) -> None:
        """Grow the branching B of the stored model (a stochastic factor was seen)."""
        pad = width - self.nxt.shape[2]
        self.nxt = np.pad(self.nxt, ((0, 0), (0, 0), (0, pad)))
        self.prob = np.pad(self.prob, ((0, 0), (0, 0), (0, pad)))
        self._reset_links()
        kernel = self._kernel()
        for j in range(len(self.actions)):
            planning.kernel_relink(kernel, np.arange(self.n_states), j)

    def task_model(self) -> planning.TaskModel:
        """This node's arrays as the planning and simulation kernels read them."""
        return planning.TaskModel(
            self.nxt, self.prob, self.reward, self.known, self.terminal, self.gamma, self.v_max,
            self.goal_directed, self.slack, self.reach_slack, self.reach_unknown,
        )

    def _kernel(self) -> planning.NodeKernel:
        """The node's arrays as one compiled object (:class:`~sb3_csrl.planning.NodeKernel`),
        built again whenever one of them was replaced (the model widened, a planned view's
        copies). Its value iteration buffers are kept: a node re-plans thousands of times."""
        k = self._kernel_of
        if (
            k is None or k[0] is not self.nxt or k[1] is not self.prob or k[2] is not self.reward or k[3] is not self.known
            or k[4] is not self.values or k[5] is not self.reach or k[6] is not self.links
        ):
            if self._work is None:
                self._work = (np.empty(self.n_states, dtype=np.int64), np.zeros(self.n_states, dtype=np.bool_))
            kernel = planning.NodeKernel(self.task_model(), self.links, self.values, self.reach, *self._work)
            greedy = compiled_entry(planning.kernel_greedy_action, kernel, 0)  # act's call: a kernel and an int
            propagate = compiled_entry(planning.kernel_propagate, kernel, self._work[0], self.tol, _ALL_BACKUPS)  # _solve's
            k = self._kernel_of = (
                self.nxt, self.prob, self.reward, self.known, self.values, self.reach, self.links, kernel, greedy, propagate,
            )
        return k[7]

    def __getstate__(self) -> dict[str, Any]:
        """A copy or a pickle leaves the compiled kernel out (numba's objects neither pickle nor
        copy); the copy builds its own at its first plan."""
        state = self.__dict__.copy()
        state["_kernel_of"] = state["_assembly"] = state["_assembly_for"] = state["_assembler"] = state["_replanner"] = None
        return state

    def _reset_links(self) -> None:
        """Empty predecessor lists (one linked list of incoming edges per state)."""
        self.links = planning.no_predecessors(self.n_states, self.nxt.size)

    def plan(self) -> None:
        """Bring the values up to date with the counts, re-planning only what changed."""
        marked = self.marked
        if not marked.dirty:
            return
        start = time.perf_counter()
        bundle = self._assembly_arguments()
        if bundle is not None and not any(marked.states):  # only marked values: one compiled call
            self._replan_compiled(bundle)
        else:
            self._replan_rows()
        marked.dirty = False
        self._planned_copy = None
        self.replans += 1
        self.version += 1
        self.planning_time += time.perf_counter() - start

    def _replan_rows(self) -> None:
        """:meth:`plan`'s re-assembly and value iteration, action by action (the numpy
        assembly, or states marked one by one: after loading, a parent subset switched)."""
        seeds, marked = [], self.marked
        for j in range(len(self.actions)):
            if not (marked.states[j] or marked.values[j]):
                continue  # no marks for this action (most actions of most plans)
            states = marked.take_states(j)
            if len(states):
                self._assemble(j, states)
                seeds.append(states)
        if seeds:
            self._solve(seeds[0] if len(seeds) == 1 else np.concatenate(seeds))

    def _replan_compiled(self, bundle: AssemblyArguments) -> None:
        """:meth:`_replan_rows` in one compiled call (:func:`replan_rows`): the marked
        ``(local action, parent row, value)`` triples in, the rows re-assembled, relinked and
        solved; where an action's rows need a wider branching, the node widens and the call
        goes on from that action, as :meth:`_assemble` would (relinking a row again would
        reorder the predecessor lists, and with them value iteration's queue)."""
        triples = self.marked.take_values()
        sorts = self.marked.compiled_sorts()
        first = 0
        while True:
            kernel = self._kernel()
            held = self._replanner
            if held is None or held[0] is not kernel or held[1] is not bundle or held[2] is not sorts:  # compiled for their types
                call = compiled_entry(replan_rows, kernel, bundle, sorts, triples, first, self.m_local, self.tol, _ALL_BACKUPS)
                held = self._replanner = (kernel, bundle, sorts, call)
            changes, backups, first = held[3](kernel, bundle, sorts, triples, first, self.m_local, self.tol, _ALL_BACKUPS)
            if changes >= 0:
                break
            self.known_changes += backups  # what the actions assembled before the one that needs room changed
            self._widen(-changes)
        self.known_changes += changes
        self.backups += backups

    def rebuild(self) -> None:
        """Assemble every row from the counts and solve from scratch (after loading)."""
        everything = np.arange(self.n_states, dtype=np.int64)
        for j in range(len(self.actions)):
            self._assemble(j, everything)
        self.marked.clear()
        self._planned_copy = None
        self._solve(everything)
        self.version += 1

    def raise_threshold(self) -> None:
        """Require one more sample before a pair counts as known in this node, and re-plan.

        With m=1 in a stochastic domain one unlucky sample (a slip) can make a pair look
        like a no-op for good; if that cuts every path to the goal, the node is stuck with
        nothing left to explore. The pairs seen fewest times become optimistic again.
        """
        self.m_local += 1
        self.model.max_threshold = max(self.model.max_threshold, self.m_local)
        self.rebuild()

    def _solve(self, seeds: np.ndarray) -> None:
        kernel = self._kernel()
        self.backups += self._kernel_of[9](kernel, index_vector(seeds), self.tol, _ALL_BACKUPS)  # kernel_propagate

    def act(self, state: Sequence[int], index: int | None = None) -> int:
        """Greedy primitive action of this node at a full feature vector (``index``: its
        :meth:`state_index`, if the caller has it), planning first (Algorithm 1, lines 22-24:
        the learner's path)."""
        if self.marked.dirty:
            self.plan()
        kernel = self._kernel()
        if index is None:
            index = self.state_index(state)
        return self._action_ids[self._kernel_of[8](kernel, index)]  # kernel_greedy_action, compiled for the kernel

    def planned(self) -> NodeModel:
        """This node with its values up to date with the counts, without re-planning it:
        itself when nothing is pending, else a planned copy (kept until the model or the node
        changes). The query path (``predict``, evaluation) reads this, so that the learner
        plans only when it acts, as it would without queries."""
        if not self.marked.dirty:
            return self
        key = (self.model.version, self.version)
        if self._planned_copy is not None and self._planned_copy[0] == key:
            return self._planned_copy[1]
        view = copy.copy(self)
        for name in ("nxt", "prob", "reward", "known", "values", "reach"):
            setattr(view, name, getattr(self, name).copy())
        view.marked = self.marked.copy()
        view.links = planning.Predecessors(*(array.copy() for array in self.links))
        view._planned_copy = None
        view.plan()
        self._planned_copy = (key, view)
        return view

    def q_values(self, s: np.ndarray) -> np.ndarray:
        """Q values [N, A] at node state indices (vectorized; a query: see :meth:`planned`)."""
        node = self.planned()
        future = (node.prob[s] * node.values[node.nxt[s]]).sum(axis=-1)
        return np.where(node.known[s], node.reward[s] + self.gamma * future, self.v_max)

    def reach_values(self, s: np.ndarray) -> np.ndarray:
        """``E[gamma^T]`` of reaching the goal after each action [N, A] (goal-directed ties; a query)."""
        node = self.planned()
        future = (node.prob[s] * node.reach[node.nxt[s]]).sum(axis=-1)
        return np.where(node.known[s], self.gamma * future, self.reach_unknown)

    def greedy_actions(self, states: np.ndarray) -> np.ndarray:
        """Greedy primitive actions for feature vectors [N, n_features] (first best on ties,
        goal-directed ties as :func:`sb3_csrl.planning.greedy_action`)."""
        s = self.state_indices(states)
        reach = self.reach_values(s) if self.goal_directed else np.zeros((len(s), len(self.actions)))
        return self.actions[planning.greedy_choice(self.q_values(s), reach, self.task_model())]

    def is_terminal(self, state: Sequence[int]) -> bool:
        """Whether a full feature vector is one of the node's goal states."""
        return bool(self.terminal[self.state_index(state)])
