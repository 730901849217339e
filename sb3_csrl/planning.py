"""Value iteration on a node's learned model, restricted to what changed.

A node model is stored as dense per-(state, action) arrays with a small fixed branching
``B`` (the product of its components' support sizes, 1 in deterministic domains):

- ``nxt[s, a, j]`` next-state indices and ``prob[s, a, j]`` the probability of moving there
  *without the episode ending*: a row sums to ``P(not terminated | s, a)``, since a terminal
  next state is worth 0 (gymnasium's ``terminated``) and contributes nothing,
- ``reward[s, a]`` the learned mean reward,
- ``known[s, a]``: every factor of ``(s, a)`` reached the threshold m; an unknown pair moves
  to the fictitious absorbing state, so ``Q(s, a) = v_max = R_max / (1 - gamma)`` (R-MAX),
- ``terminal[s]``: goal states of the node, worth their pseudo-reward (0 unless the task
  gives one, :class:`sb3_csrl.Task`).

**Goal-directed ties** (beyond the paper). A task is planned on its local reward (recursive
optimality). Where that reward does not pull toward the goal (rewards only at the root's
goal, no step cost), every policy of the task has the same value and the greedy choice is
arbitrary. With ``goal_directed`` the choice is lexicographic: first the local value, then,
among the actions whose value is within ``slack`` of the best, the one that reaches the
task's goal soonest: ``reach[s] = max E[gamma ** T]`` over those actions, ``T`` the steps until
a goal state is reached with the episode going on (``reach = 1`` at the goal; an unknown pair
has ``reach_unknown``, 1 under R-MAX's optimism). It is the limit of a goal bonus that tends
to 0: it never trades local reward for speed, it only decides what the local reward leaves
open. ``slack`` is twice the error value iteration leaves in the values
(``tol / (1 - gamma)``): actions tied in the exact values are tied in the computed ones.

Value iteration is asynchronous (Gauss-Seidel with a work queue): when some rows of the
model change, only their states are re-evaluated, and a state whose value moved by more
than ``tol`` puts its predecessors on the queue. Starting the queue from every state is
plain value iteration; warm-starting from the previous values makes a re-plan after a
one-row change cost a few hundred Bellman backups instead of whole sweeps. The loops are
compiled with numba: a few microseconds per call, no Python loop over the state space. They
take the model as one named bundle (:class:`TaskModel`) and the predecessor lists as another
(:class:`Predecessors`). The per-pair helpers are inlined into the loops (``inline="always"``):
a compiled call that is not inlined copies the bundle by value, and that copy cost nine times
the backup itself (900 against 85 ns a backup on the household's navigation).
"""

from __future__ import annotations

from typing import NamedTuple

import numba
import numpy as np
from numba import njit, types
from numba.experimental import structref


TIE = 1e-7
"""Q values closer than this count as tied; the first such action is taken everywhere."""

TIE_REACH = 1e-9
"""Reach values (goal-directed ties) closer than this count as tied."""


class TaskModel(NamedTuple):
    """A node's learned model as the kernels read it (Theorem 1's product, assembled by
    :class:`sb3_csrl.model.NodeModel`)."""

    nxt: np.ndarray  # int32 [S, A, B] next-state indices
    prob: np.ndarray  # float64 [S, A, B] P(move there, the episode going on)
    reward: np.ndarray  # float64 [S, A] mean reward
    known: np.ndarray  # bool [S, A] every factor of the pair reached the threshold
    terminal: np.ndarray  # bool [S] the node's goal states
    gamma: float
    v_max: float  # the fictitious state's value
    goal_directed: bool = False  # break ties in the local value toward the goal (see the module docstring)
    slack: float = TIE  # local values closer than this to the best count as tied
    reach_slack: float = TIE_REACH  # reach values closer than this count as tied
    reach_unknown: float = 1.0  # reach of an unknown pair (1: R-MAX's optimism, 0: none)


def goal_slacks(tol: float, gamma: float) -> tuple[float, float]:
    """``(slack, reach_slack)`` of goal-directed ties: twice the error that :func:`propagate`
    may leave in the values (``tol / (1 - gamma)``) and in the reach values (``tol``, since
    reach is propagated to ``tol * (1 - gamma)``), never below :data:`TIE`, :data:`TIE_REACH`."""
    return max(TIE, 2.0 * tol / (1.0 - gamma)), max(TIE_REACH, 2.0 * tol)


class Predecessors(NamedTuple):
    """The incoming edges of every state: a doubly linked list per target state. Edge
    ``e = (s * A + a) * B + j`` is entry ``j`` of row ``(s, a)``."""

    head: np.ndarray  # int32 or int64 [S] first edge into the state (-1: none)
    edge_next: np.ndarray  # [S * A * B]
    edge_prev: np.ndarray  # [S * A * B]
    edge_target: np.ndarray  # [S * A * B] the edge's target while linked (-1: unlinked)


def no_predecessors(n_states: int, n_edges: int) -> Predecessors:
    """Empty predecessor lists (32-bit where the edges and states allow: half the memory of a
    wide row, as a stochastic factor makes every row of a node as wide as its widest)."""
    dtype = np.int32 if max(n_states, n_edges) < 2**31 else np.int64
    return Predecessors(
        np.full(n_states, -1, dtype=dtype), np.full(n_edges, -1, dtype=dtype),
        np.full(n_edges, -1, dtype=dtype), np.full(n_edges, -1, dtype=np.int32 if n_states < 2**31 else np.int64),
    )


@njit(cache=True, inline="always")
def _expected(model, values, s, a):  # pragma: no cover - compiled
    """``sum over s' of P(s', episode goes on | s, a) * values[s']`` for a known pair."""
    total = 0.0
    for j in range(model.nxt.shape[2]):
        p = model.prob[s, a, j]
        if p > 0.0:
            total += p * values[model.nxt[s, a, j]]
    return total


@njit(cache=True, inline="always")
def q_value(model, values, s, a):  # pragma: no cover - compiled
    """Bellman backup of one state-action pair (an unknown pair is worth ``v_max``: Algorithm 1,
    lines 12-13, the fictitious state)."""
    if not model.known[s, a]:
        return model.v_max
    return model.reward[s, a] + model.gamma * _expected(model, values, s, a)


@njit(cache=True, inline="always")
def reach_value(model, reach, s, a):  # pragma: no cover - compiled
    """``E[gamma ** T]`` of reaching the goal after action ``a`` in ``s`` (goal-directed ties)."""
    if not model.known[s, a]:
        return model.reach_unknown
    return model.gamma * _expected(model, reach, s, a)


@njit(cache=True, inline="always")
def greedy_action(model, values, reach, s):  # pragma: no cover - compiled
    """The greedy action at state ``s``: ``pi_i(s)`` of Algorithm 1, line 24 (and Algorithm 3,
    line 5); first best on ties, so runs are reproducible. Goal-directed: the first action of
    the best reach among those within ``slack`` of the best value (see the module docstring)."""
    n_actions = model.nxt.shape[1]
    q = np.empty(n_actions)
    best = -np.inf
    for a in range(n_actions):
        q[a] = q_value(model, values, s, a)
        if q[a] > best:
            best = q[a]
    if not model.goal_directed:
        for a in range(n_actions):
            if q[a] >= best - TIE:
                return a
        return 0
    best_reach = -1.0
    for a in range(n_actions):
        if q[a] >= best - model.slack:
            q[a] = reach_value(model, reach, s, a)  # the slot now holds the reach of an eligible action
            if q[a] > best_reach:
                best_reach = q[a]
        else:
            q[a] = -1.0  # not eligible
    for a in range(n_actions):
        if q[a] >= best_reach - model.reach_slack:
            return a
    return 0


@njit(cache=True)
def relink(model, links, states, a):  # pragma: no cover - compiled
    """Update the predecessor lists after rows ``(states, a)`` changed (Algorithm 1, line 22:
    the task's model re-assembled): an edge is linked into its target's list while its row is
    known and its probability > 0."""
    n_actions, width = model.nxt.shape[1], model.nxt.shape[2]
    for i in range(states.shape[0]):
        s = states[i]
        for j in range(width):
            e = (s * n_actions + a) * width + j
            t = links.edge_target[e]
            if t >= 0:  # unlink the old edge
                p = links.edge_prev[e]
                n = links.edge_next[e]
                if p >= 0:
                    links.edge_next[p] = n
                else:
                    links.head[t] = n
                if n >= 0:
                    links.edge_prev[n] = p
                links.edge_target[e] = -1
            if model.known[s, a] and model.prob[s, a, j] > 0.0:
                t = model.nxt[s, a, j]
                links.edge_target[e] = t
                links.edge_prev[e] = -1
                links.edge_next[e] = links.head[t]
                if links.head[t] >= 0:
                    links.edge_prev[links.head[t]] = e
                links.head[t] = e


@njit(cache=True)
def propagate(model, links, values, reach, seeds, tol, max_backups):  # pragma: no cover - compiled
    """:func:`propagate_in` with buffers of its own (a caller that plans often keeps its own)."""
    queue, queued = np.empty(values.shape[0], dtype=np.int64), np.zeros(values.shape[0], dtype=np.bool_)
    return propagate_in(model, links, values, reach, seeds, tol, max_backups, queue, queued)


@njit(cache=True)
def propagate_in(model, links, values, reach, seeds, tol, max_backups, queue, queued):  # pragma: no cover - compiled
    """Algorithm 1, line 23 (solve the task's model): asynchronous value iteration from the
    states in ``seeds``; updates ``values`` (and, goal-directed, ``reach``) in place.

    A state whose value moves by more than ``tol`` (or its reach by more than ``tol * (1 -
    gamma)``, so that reach keeps the precision its ties need) queues its predecessors.
    Returns the number of Bellman backups (``max_backups`` bounds the work). ``queue`` (int64)
    and ``queued`` (bool, all False) are work buffers of one entry a state, left as given.
    """
    n_states = values.shape[0]
    row_edges = model.nxt.shape[1] * model.nxt.shape[2]
    tol_reach = tol * (1.0 - model.gamma)
    q = np.empty(model.nxt.shape[1])
    head_pos = 0  # queue is a ring buffer; each state at most once in it
    size = 0
    for i in range(seeds.shape[0]):
        s = seeds[i]
        if not queued[s]:
            queued[s] = True
            queue[(head_pos + size) % n_states] = s
            size += 1
    backups = 0
    while size > 0 and backups < max_backups:
        s = queue[head_pos]
        head_pos = (head_pos + 1) % n_states
        size -= 1
        queued[s] = False
        if model.terminal[s]:
            continue
        best = -np.inf
        for a in range(model.nxt.shape[1]):
            q[a] = q_value(model, values, s, a)
            if q[a] > best:
                best = q[a]
        best_reach = 0.0
        if model.goal_directed:  # the best reach among the actions within slack of the best value
            best_reach = -1.0
            for a in range(model.nxt.shape[1]):
                if q[a] >= best - model.slack:
                    r = reach_value(model, reach, s, a)
                    if r > best_reach:
                        best_reach = r
        backups += 1
        if abs(best - values[s]) > tol or (model.goal_directed and abs(best_reach - reach[s]) > tol_reach):
            values[s] = best
            reach[s] = best_reach
            e = links.head[s]
            while e >= 0:
                p = e // row_edges
                if not queued[p]:
                    queued[p] = True
                    queue[(head_pos + size) % n_states] = p
                    size += 1
                e = links.edge_next[e]
    while size > 0:  # stopped by max_backups: the buffers go back as they came
        queued[queue[head_pos]] = False
        head_pos = (head_pos + 1) % n_states
        size -= 1
    return backups


@structref.register
class NodeKernelType(types.StructRef):
    """Numba's type of :class:`NodeKernel`."""

    def preprocess_fields(self, fields):
        return tuple((name, types.unliteral(t)) for name, t in fields)


class NodeKernel(structref.StructRefProxy):
    """A node's model, predecessor lists, values and work buffers held in one compiled object
    for the learner's calls (:func:`kernel_greedy_action` every step, :func:`kernel_relink` and
    :func:`kernel_propagate` every re-plan): numba checks the type of every argument of a call
    from Python, and one such object costs a fraction of the twenty arrays inside it."""

    def __new__(cls, model: TaskModel, links: Predecessors, values: np.ndarray, reach: np.ndarray, queue: np.ndarray, queued: np.ndarray) -> NodeKernel:
        if numba.config.DISABLE_JIT:  # NUMBA_DISABLE_JIT=1: the kernels run as Python and read plain attributes
            kernel = object.__new__(cls)
            kernel.__dict__.update(model=model, links=links, values=values, reach=reach, queue=queue, queued=queued)
            return kernel
        return _new_node_kernel(model, links, values, reach, queue, queued)


structref.define_constructor(NodeKernel, NodeKernelType, ["model", "links", "values", "reach", "queue", "queued"])
structref.define_boxing(NodeKernelType, NodeKernel)


@njit(cache=True)
def _new_node_kernel(model, links, values, reach, queue, queued):  # pragma: no cover - compiled
    return NodeKernel(model, links, values, reach, queue, queued)


@njit(cache=True)
def kernel_greedy_action(kernel, s):  # pragma: no cover - compiled
    """:func:`greedy_action` at node state ``s`` (Algorithm 1, line 24)."""
    return greedy_action(kernel.model, kernel.values, kernel.reach, s)


@njit(cache=True)
def kernel_relink(kernel, states, a):  # pragma: no cover - compiled
    """:func:`relink` of the rows ``(states, a)``."""
    relink(kernel.model, kernel.links, states, a)


@njit(cache=True)
def kernel_propagate(kernel, seeds, tol, max_backups):  # pragma: no cover - compiled
    """:func:`propagate_in` from ``seeds`` in the kernel's own buffers (Algorithm 1, line 23)."""
    return propagate_in(kernel.model, kernel.links, kernel.values, kernel.reach, seeds, tol, max_backups, kernel.queue, kernel.queued)


def greedy_choice(q: np.ndarray, reach_q: np.ndarray, model: TaskModel) -> np.ndarray:
    """Vectorized :func:`greedy_action` over Q values ``q`` [N, A] and their reach values
    ``reach_q`` [N, A] (the query path): the column of the action each row takes."""
    best = q.max(axis=1, keepdims=True)
    if not model.goal_directed:
        return np.argmax(q >= best - TIE, axis=1)
    eligible = q >= best - model.slack
    reach_q = np.where(eligible, reach_q, -1.0)
    best_reach = reach_q.max(axis=1, keepdims=True)
    return np.argmax(eligible & (reach_q >= best_reach - model.reach_slack), axis=1)
