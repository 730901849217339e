"""SimulateTask (Algorithm 3): roll a task's greedy policy out on the learned root model.

The root model is the product of every component's factor (Theorem 1 over all
components), so a simulated step samples each component's next value from its learned
distribution given its parent values, without ever enumerating the joint state space.
A simulation fails when a rollout reaches a fictitious state *in the task* (a
parent-action pair of one of the task's components below the task's threshold, or an
unknown reward) or exceeds ``num_steps`` steps; a component outside the task's features whose pair
is not known yet keeps its value (the task's abstraction says it is irrelevant). Otherwise it
returns the mean discounted reward and the distribution of terminating states and
durations, which are the task-selection SMDP's parameters (Algorithm 2). A rollout ends
at the task's goal or when the sampled step ends the episode (its probability learned per
landing value, see :class:`sb3_csrl.model.RewardCounts`). A task without a goal runs until
the episode ends: a rollout that reaches ``num_steps`` is cut there and counts as ended
(what is left is discounted by ``gamma ** num_steps``).

The factor tables are packed into flat arrays (:class:`PackedRootModel`, rebuilt when the
counts changed) and the rollouts run in numba kernels that take them as named bundles
(:class:`RootArrays`, :class:`NodeArrays`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numba import njit

from sb3_csrl.model import DENSE_INDEX_LIMIT, FactoredModel, NodeModel
from sb3_csrl.planning import TaskModel, greedy_action
from sb3_csrl.tabular import mixed_radix

# Outcomes of one call of the kernel.
SIM_OK, SIM_STEP_LIMIT, SIM_FICTITIOUS = 0, 1, 2


class RootArrays(NamedTuple):
    """The learned root model as flat arrays: what SampleRootTransition reads.

    Factor ``fi = factor_id[a, k]`` (component k under action a) reads its parent value from
    ``parent_feat[a, k, :parent_n[a, k]]`` with ``parent_stride``; its row for parent value
    ``pv`` is ``row_offset[fi] + index[index_offset[fi] + pv]`` (0: never seen) with
    ``total`` samples, next values ``values`` and published ``probs``. Rewards: the same per
    action over its reward features, with the termination per landing value (``r_outcomes``).
    """

    factor_id: np.ndarray  # [A, K]
    parent_n: np.ndarray  # [A, K]
    parent_feat: np.ndarray  # [A, K, max_parents]
    parent_stride: np.ndarray  # [A, K, max_parents]
    comp_n: np.ndarray  # [K] features per component
    comp_feat: np.ndarray  # [K, max_component_features]
    comp_stride: np.ndarray  # [K, max_component_features]
    nvec: np.ndarray  # [F]
    index_offset: np.ndarray  # [factors]
    index: np.ndarray  # [sum of parent domains] parent value -> row within the factor
    row_offset: np.ndarray  # [factors]
    total: np.ndarray  # [rows] samples of the row
    values: np.ndarray  # [rows, width] next values seen
    probs: np.ndarray  # [rows, width] their published probabilities
    reward_n: np.ndarray  # [A]
    reward_feat: np.ndarray  # [A, max_reward_features]
    reward_stride: np.ndarray  # [A, max_reward_features]
    r_index_offset: np.ndarray  # [A]
    r_index: np.ndarray  # [sum of reward domains]
    r_row_offset: np.ndarray  # [A]
    r_total: np.ndarray  # [reward rows]
    r_mean: np.ndarray  # [reward rows] published mean reward
    r_done: np.ndarray  # [reward rows] published marginal probability of ending
    r_outcomes: np.ndarray  # [reward rows, width] landing values seen
    r_outcome_published: np.ndarray  # [reward rows, width] the slot's probability is published
    r_outcome_prob: np.ndarray  # [reward rows, width] their published probability of ending


class NodeArrays(NamedTuple):
    """The simulated task's planned model: its greedy policy (line 5) and its goal (line 11)."""

    features: np.ndarray  # [F_i] feature indices of the node
    strides: np.ndarray  # [F_i] mixed-radix strides of the node's state index
    actions: np.ndarray  # [A_i] the node's primitive actions
    model: TaskModel  # the node's learned model, goal states terminal
    values: np.ndarray  # [S_i] its planned values
    reach: np.ndarray  # [S_i] their reach of the goal (goal-directed ties)
    in_task: np.ndarray  # [K] components inside the task's features


class PackedRootModel:
    """The learned factors and rewards of a :class:`FactoredModel` as flat arrays for numba
    (:attr:`arrays`, a :class:`RootArrays` re-packed by :meth:`refresh` when the counts changed)."""

    def __init__(self, model: FactoredModel) -> None:
        self.model = model
        h = model.hierarchy
        nvec = h.nvec
        A, K = h.n_actions, len(h.components)
        self.keys = h.factor_keys()
        fid = {key: i for i, key in enumerate(self.keys)}
        max_parents = max(1, max(len(h.parent(k, a)) for k in range(K) for a in range(A)))
        max_comp = max(len(c.features) for c in h.components)
        self.factor_id = np.zeros((A, K), dtype=np.int64)
        parent_n = np.zeros((A, K), dtype=np.int64)
        parent_feat = np.zeros((A, K, max_parents), dtype=np.int64)
        parent_stride = np.zeros((A, K, max_parents), dtype=np.int64)
        for a in range(A):
            for k in range(K):
                self.factor_id[a, k] = fid[(k, h.factor_action(k, a))]
        self.n_components = K
        comp_n = np.array([len(c.features) for c in h.components], dtype=np.int64)
        comp_feat = np.zeros((K, max_comp), dtype=np.int64)
        comp_stride = np.zeros((K, max_comp), dtype=np.int64)
        for c in h.components:
            comp_feat[c.index, : len(c.features)] = c.features
            comp_stride[c.index, : len(c.features)] = mixed_radix(nvec, c.features)
        max_reward = max(1, max(len(h.reward_parent(a)) for a in range(A)))
        reward_n = np.zeros(A, dtype=np.int64)
        reward_feat = np.zeros((A, max_reward), dtype=np.int64)
        reward_stride = np.zeros((A, max_reward), dtype=np.int64)
        for a in range(A):
            par = h.reward_parent(a)
            reward_n[a] = len(par)
            reward_feat[a, : len(par)] = par
            reward_stride[a, : len(par)] = mixed_radix(nvec, par)
        for key in self.keys:
            if model.transitions[key].dense is None:
                k, a = key
                raise ValueError(
                    f"component {[h.feature_names[f] for f in h.components[k].features]} has a parent domain of "
                    f"{model.transitions[key].domain:,} values under action {a}, more than the "
                    f"{DENSE_INDEX_LIMIT:,} simulation indexes densely: make its features relevant to some node"
                )
        self._structure = dict(
            factor_id=self.factor_id, parent_n=parent_n, parent_feat=parent_feat, parent_stride=parent_stride,
            comp_n=comp_n, comp_feat=comp_feat, comp_stride=comp_stride, nvec=nvec,
            reward_n=reward_n, reward_feat=reward_feat, reward_stride=reward_stride,
        )
        self.nvec = nvec
        self.version = -1
        self._static_version = -1
        self._static = np.ones(len(self.keys), dtype=bool)
        self._static_for: list[tuple[int, int] | None] = [None] * len(self.keys)  # per factor: what it was checked at
        self._sources_version = -1
        self.refresh()

    def _read_parents(self) -> None:
        """Each factor's parent features in use (Theorem 1's, or an accepted subset's)."""
        parent_feat, parent_stride, parent_n = (np.zeros_like(self._structure[k]) for k in ("parent_feat", "parent_stride", "parent_n"))
        for a in range(self.factor_id.shape[0]):
            for k in range(self.n_components):
                par = self.model.sources[self.keys[self.factor_id[a, k]]].features
                parent_n[a, k] = len(par)
                parent_feat[a, k, : len(par)] = par
                parent_stride[a, k, : len(par)] = mixed_radix(self.nvec, par)
        self._structure.update(parent_feat=parent_feat, parent_stride=parent_stride, parent_n=parent_n)  # new arrays: packings in use stay whole
        self._sources_version = self.model.sources_version

    def refresh(self) -> RootArrays:
        """The model's count stores as the kernels read them: the arrays themselves (no copy),
        re-bundled when the parents in use changed or a store replaced an array (it grew)."""
        if self._sources_version != self.model.sources_version:
            self._read_parents()
        stores = (self.model.transition_store, self.model.reward_store)
        stamp = (self._sources_version, *(store.generation for store in stores))
        if self.version == stamp:
            return self.arrays
        ts, rs = stores
        tables = [self.model.sources[key].table for key in self.keys]
        self.arrays = RootArrays(
            **self._structure,
            index_offset=np.array([t.index_start for t in tables], dtype=np.int64),
            index=ts.index,
            row_offset=np.zeros(len(tables), dtype=np.int64),  # rows are the store's
            total=ts.total, values=ts.values, probs=ts.probs,
            r_index_offset=np.array([r.index_start for r in self.model.rewards], dtype=np.int64),
            r_index=rs.index,
            r_row_offset=np.zeros(len(self.model.rewards), dtype=np.int64),
            r_total=rs.total, r_mean=rs.mean_reward, r_done=rs.done_prob,
            r_outcomes=rs.outcomes, r_outcome_published=rs.outcome_published, r_outcome_prob=rs.outcome_prob,
        )
        self.version = stamp
        return self.arrays

    def static_factors(self) -> np.ndarray:
        """Per factor (``factor_id``): its component keeps its value under every known row.

        A rollout leaves such a component unchanged (an unknown row keeps the value too), so
        a task whose actions only have static factors outside its features has outcomes
        that depend on its own features alone (see :meth:`sb3_csrl.smdp.SimulatedOutcomes.projection`).
        """
        if self._static_version == self.model.version:
            return self._static
        h = self.model.hierarchy
        nvec = self.nvec
        static = self._static.copy()  # a new array when anything changed: an earlier answer stays as it was
        for fi, key in enumerate(self.keys):
            table = self.model.sources[key].table
            stamp = (self.model.changes[key], id(table))  # a factor is checked again only after a row of it changed
            if self._static_for[fi] == stamp:
                continue
            self._static_for[fi] = stamp
            static[fi] = True
            n = len(table)
            if table.n_known == 0:
                continue
            comp = h.components[key[0]].features
            parents = self.model.sources[key].features
            if not set(comp) <= set(parents):
                static[fi] = False  # the next value does not depend on the current one
                continue
            keys, rows = table.keys(), table.rows()  # the parent value of each row
            pstride = dict(zip(parents, mixed_radix(nvec, parents).tolist()))
            current = np.zeros(n, dtype=np.int64)
            for f, st in zip(comp, mixed_radix(nvec, comp).tolist()):
                current += ((keys // pstride[f]) % nvec[f]) * st
            probs = table.probs[rows]
            best = probs.argmax(axis=1)
            same = (probs[np.arange(n), best] >= 1.0 - 1e-12) & (table.values[rows, best] == current)
            static[fi] = bool(np.all(same | ~table.known[rows]))
        self._static, self._static_version = static, self.model.version
        return static


@dataclass
class TaskOutcome:
    """SMDP parameters of one (state, task) pair: the rollouts of SimulateTask.

    Each rollout ``n`` ends in ``states[n]`` after ``durations[n]`` steps with discounted
    return ``returns[n]``; ``ended[n]`` says the episode ended there. The SMDP backup is the
    mean over rollouts of ``returns + gamma ** durations * V(states)`` (Algorithm 2,
    lines 11-12: the mean reward and the distribution of terminating states and durations).
    A failed simulation (``success=False``) makes the pair fictitious: worth ``v_max``.
    """

    success: bool
    states: np.ndarray | None = None  # int64 [n, n_features]
    durations: np.ndarray | None = None  # int64 [n]
    returns: np.ndarray | None = None  # float64 [n]
    ended: np.ndarray | None = None  # bool [n]

    @property
    def mean_return(self) -> float:
        """Mean discounted return over the rollouts (NaN for a failed simulation)."""
        return float(self.returns.mean()) if self.success else float("nan")

    def backup_terms(self, gamma: float) -> tuple[float, list[tuple[int, ...]], np.ndarray]:
        """Mean return, and the distinct non-final next states with their weights
        ``sum over rollouts ending there of gamma ** duration / n`` (computed once)."""
        cached = getattr(self, "_terms", None)
        if cached is None or cached[0] != gamma:
            keep = ~self.ended
            weights: dict[tuple[int, ...], float] = {}
            w = gamma ** self.durations[keep].astype(np.float64) / len(self.returns)
            for state, weight in zip(map(tuple, self.states[keep].tolist()), w.tolist()):
                weights[state] = weights.get(state, 0.0) + weight
            cached = (gamma, float(self.returns.mean()), list(weights), np.fromiter(weights.values(), dtype=np.float64, count=len(weights)))
            self._terms = cached
        return cached[1], cached[2], cached[3]


class Rollouts(NamedTuple):
    """Where the kernel writes each rollout's end: state, duration, discounted return, episode ended."""

    states: np.ndarray  # int64 [num_sim, n_features]
    durations: np.ndarray  # int64 [num_sim]
    returns: np.ndarray  # float64 [num_sim]
    ended: np.ndarray  # bool [num_sim]


def simulate_task(
    packed: PackedRootModel, node: NodeModel, state: np.ndarray, *, num_sim: int, num_steps: int, gamma: float,
    seed: int, learned_termination: bool,
) -> TaskOutcome:
    """Algorithm 3 for one state and one (leaf) task; ``node`` must be planned (the learner's
    node after :meth:`NodeModel.plan`, or a query's :meth:`NodeModel.planned` copy).

    The task's own components are known from ``node.m_local`` samples on (its threshold,
    raised when the task was stuck); the other components, which the task's abstraction
    ignores, from the model's ``m``.
    """
    root = packed.refresh()
    F = len(packed.nvec)
    out = Rollouts(
        np.zeros((num_sim, F), dtype=np.int64), np.zeros(num_sim, dtype=np.int64),
        np.zeros(num_sim, dtype=np.float64), np.zeros(num_sim, dtype=np.bool_),
    )
    in_task = np.zeros(packed.n_components, dtype=np.bool_)
    in_task[[c.index for c in node.components]] = True
    arrays = NodeArrays(np.array(node.features, dtype=np.int64), node.strides, node.actions, node.task_model(), node.values, node.reach, in_task)
    status, n_done = _simulate(
        np.asarray(state, dtype=np.int64), num_sim, num_steps, gamma, seed, learned_termination,
        not node.has_goal, node.m_local, packed.model.m, root, arrays, out,
    )
    if status != SIM_OK:
        return TaskOutcome(success=False)
    return TaskOutcome(True, out.states[:n_done], out.durations[:n_done], out.returns[:n_done], out.ended[:n_done])


@njit(cache=True)
def _node_state(node, s):  # pragma: no cover - compiled
    """Index of the full state ``s`` in the node's state space (for lines 5 and 11)."""
    ns = 0
    for g in range(node.features.shape[0]):
        ns += s[node.features[g]] * node.strides[g]
    return ns


@njit(cache=True)
def _reward_row(root, a, s):  # pragma: no cover - compiled
    """Line 5, ``R_i(s, a)``: the packed reward row of action ``a`` at ``s`` (-1: never seen)."""
    pv = 0
    for i in range(root.reward_n[a]):
        pv += s[root.reward_feat[a, i]] * root.reward_stride[a, i]
    row = root.r_index[root.r_index_offset[a] + pv]
    return -1 if row == 0 else root.r_row_offset[a] + row


@njit(cache=True)
def _sample_components(root, a, s, s2, in_task, m_task, m_outside):  # pragma: no cover - compiled
    """Line 6, SampleRootTransition: every component's next value into ``s2``, drawn from its
    factor given its parent values. Returns (fictitious, stochastic): a component of the task
    whose pair has fewer than ``m_task`` samples is fictitious (line 8); one outside the task
    with fewer than ``m_outside`` keeps its value."""
    stochastic = False
    for f in range(s.shape[0]):
        s2[f] = s[f]
    for k in range(root.comp_n.shape[0]):
        fi = root.factor_id[a, k]
        pv = 0
        for i in range(root.parent_n[a, k]):
            pv += s[root.parent_feat[a, k, i]] * root.parent_stride[a, k, i]
        row = root.index[root.index_offset[fi] + pv]
        r_i = root.row_offset[fi] + row
        if row == 0 or root.total[r_i] < (m_task if in_task[k] else m_outside):
            if in_task[k]:
                return True, stochastic
            continue
        u = np.random.random()
        acc = 0.0
        value = root.values[r_i, 0]
        for b in range(root.values.shape[1]):
            p = root.probs[r_i, b]
            if p <= 0.0:
                continue
            if p < 1.0:
                stochastic = True
            acc += p
            value = root.values[r_i, b]
            if u < acc:
                break
        for i in range(root.comp_n[k]):
            f = root.comp_feat[k, i]
            s2[f] = (value // root.comp_stride[k, i]) % root.nvec[f]
    return False, stochastic


@njit(cache=True)
def _termination(root, a, r_row, s2):  # pragma: no cover - compiled
    """Line 6, the end of the episode: the probability that the step of reward row ``r_row``
    that landed on ``s2`` ends it (learned per landing value, :class:`sb3_csrl.model.RewardCounts`)."""
    landed = 0
    for i in range(root.reward_n[a]):
        landed += s2[root.reward_feat[a, i]] * root.reward_stride[a, i]
    for b in range(root.r_outcomes.shape[1]):
        if root.r_outcome_published[r_row, b] and root.r_outcomes[r_row, b] == landed:
            return root.r_outcome_prob[r_row, b]
    return root.r_done[r_row]


@njit(cache=True)
def _simulate(start, num_sim, num_steps, gamma, seed, learned_termination, until_episode_end, m_task, m_outside, root, node, out):  # pragma: no cover - compiled
    """Lines 2-18: roll out ``num_sim`` episodes of the node's greedy policy; returns (status, rollouts).

    A rollout that never drew from a non-degenerate distribution is exact: the remaining
    rollouts would repeat it, so it is returned alone (a deterministic model needs one).
    """
    np.random.seed(seed)
    F = start.shape[0]
    s = np.empty(F, dtype=np.int64)
    s2 = np.empty(F, dtype=np.int64)
    for sim in range(num_sim):
        for f in range(F):
            s[f] = start[f]
        ret = 0.0
        disc = 1.0
        stochastic = False
        steps = 0
        ended = False
        finished = False
        while steps < num_steps:
            # line 5: the task's greedy action (first best on ties, as everywhere) and its reward
            j = greedy_action(node.model, node.values, node.reach, _node_state(node, s))
            a = node.actions[j]
            r_row = _reward_row(root, a, s)
            if r_row < 0 or root.r_total[r_row] < m_task:
                return SIM_FICTITIOUS, 0  # an unknown reward is fictitious too
            fictitious, drew = _sample_components(root, a, s, s2, node.in_task, m_task, m_outside)  # line 6
            if fictitious:
                return SIM_FICTITIOUS, 0  # line 8
            stochastic |= drew
            ret += disc * root.r_mean[r_row]
            disc *= gamma
            steps += 1
            if learned_termination:  # the episode ends with the probability learned for where it landed
                p_end = _termination(root, a, r_row, s2)
                if 0.0 < p_end < 1.0:
                    stochastic = True
                    ended = np.random.random() < p_end
                else:
                    ended = p_end >= 1.0
            for f in range(F):
                s[f] = s2[f]
            if ended or node.model.terminal[_node_state(node, s)]:  # line 11: the goal (or the episode's end)
                finished = True
                break
        if not finished:
            if not until_episode_end:
                return SIM_STEP_LIMIT, 0  # line 8
            ended = True  # a task without a goal: the rollout is cut at num_steps
        for f in range(F):  # lines 12-14
            out.states[sim, f] = s[f]
        out.durations[sim] = steps
        out.returns[sim] = ret
        out.ended[sim] = ended
        if not stochastic and sim == 0:
            return SIM_OK, 1
    return SIM_OK, num_sim
