"""The factored model CSRL learns (Algorithm 1, lines 11-28) and the node models built from it (Theorem 1).

- :class:`TransitionCounts` holds, for one component ``C_k`` and one action (or the
  default action), a count ``n(P_{k,a}, a)`` per parent value and the empirical
  distribution of the component's next value. Only parent values that were seen take
  memory.
- :class:`RewardCounts` holds, per action and value ``u`` of the action's reward features
  (see :meth:`Hierarchy.reward_parent`), the mean reward and, per value ``u'`` of the same
  features in the next state, the probability that the episode ends.
- :class:`FactoredModel` owns all of them and updates them from one transition.
- :class:`NodeModel` is the model of one node over its own features ``F_i``: the product
  of its components' factors (Theorem 1), unknown pairs sent to the fictitious state, goal
  states terminal. It re-assembles only the rows that a changed count touches and re-plans
  with :func:`sb3_csrl.planning.propagate`.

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
import time
from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np

from sb3_csrl import planning
from sb3_csrl.conditions import pseudo_reward_values
from sb3_csrl.hierarchy import Hierarchy, condition_mask, mixed_radix
from sb3_csrl.parents import FactorParents, FactorSource, ParentLearning, factor_source


def optimistic_value(r_max: float, gamma: float) -> float:
    """R-MAX's value of the fictitious state: an upper bound on every value. It is
    ``r_max / (1 - gamma)``, and never below 0, the value of a terminal state (with
    rewards that are all negative, ending the episode at once is the best conceivable)."""
    return max(float(r_max), 0.0) / (1.0 - gamma)


MAX_NODE_STATES = 20_000_000
"""Largest node state space planned over densely (the household root is 1.6 million)."""


DENSE_INDEX_LIMIT = 1 << 22
"""Parent domains up to this size get a dense parent -> row index (4 bytes a value);
larger ones (a component only the root owns, say) a sorted index of the seen values."""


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


class _Rows:
    """Rows allocated on first sight of a parent value, with a vectorized value -> row look-up.

    Row 0 is a sentinel for "never seen" (unknown, no counts); the counts grow only with
    the parent values seen. Subclasses keep, per row, the known model the planner reads,
    refreshed in ``add`` only when it changes.
    """

    _arrays: tuple[str, ...] = ()

    def __init__(self, m: int, domain: int) -> None:
        self.m = m
        self.domain = domain
        self.row_of: dict[int, int] = {}
        self.dense = np.zeros(domain, dtype=np.int32) if domain <= DENSE_INDEX_LIMIT else None
        self.sorted_keys = np.empty(0, dtype=np.int64)
        self.sorted_rows = np.empty(0, dtype=np.int64)
        self.total = np.zeros(16, dtype=np.int64)
        self.known = np.zeros(16, dtype=bool)
        self.n_known = 0

    def __len__(self) -> int:
        return len(self.row_of)

    def _row(self, key: int) -> int:
        row = self.row_of.get(key)
        if row is not None:
            return row
        row = len(self.row_of) + 1
        self.row_of[key] = row
        if self.dense is not None:
            self.dense[key] = row
        else:
            pos = np.searchsorted(self.sorted_keys, key)
            self.sorted_keys = np.insert(self.sorted_keys, pos, key)
            self.sorted_rows = np.insert(self.sorted_rows, pos, row)
        if row >= self.total.shape[0]:
            for name in ("total", "known", *self._arrays):
                array = getattr(self, name)
                grown = np.zeros((2 * array.shape[0],) + array.shape[1:], dtype=array.dtype)
                grown[: array.shape[0]] = array
                setattr(self, name, grown)
        return row

    def lookup(self, keys: np.ndarray) -> np.ndarray:
        """Row of every parent value, 0 (the sentinel) where it was never seen."""
        if self.dense is not None:
            return self.dense[keys]
        if len(self.sorted_keys) == 0:
            return np.zeros(keys.shape, dtype=np.int64)
        pos = np.minimum(np.searchsorted(self.sorted_keys, keys), len(self.sorted_keys) - 1)
        return np.where(self.sorted_keys[pos] == keys, self.sorted_rows[pos], 0)

    def state_dict(self) -> dict[str, np.ndarray]:
        n = len(self.row_of) + 1
        out = {"parents": np.fromiter(self.row_of, dtype=np.int64, count=n - 1)}
        for name in ("total", *self._counts):
            out[name] = getattr(self, name)[1:n].copy()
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

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        self.check_state(state)
        self.__init__(self.m, self.domain)
        for key in np.asarray(state["parents"], dtype=np.int64).tolist():
            self._row(key)
        n = len(self.row_of) + 1
        for name in ("total", *self._counts):
            saved = np.asarray(state[name])
            array = getattr(self, name)
            if array.ndim == 2 and saved.ndim == 2 and saved.shape[1] > array.shape[1]:
                array = np.zeros((array.shape[0], saved.shape[1]), dtype=array.dtype)
                setattr(self, name, array)
            if saved.ndim == 2:
                array[1:n, : saved.shape[1]] = saved
            else:
                array[1:n] = saved
        self._refresh_all()


class TransitionCounts(_Rows):
    """``n(P_{k,a}, a)`` and the next-value counts of one component for one action.

    The planner reads ``values[row]`` (next values seen) with ``probs[row]`` (their
    empirical probabilities, zero until the row is known, Algorithm 1 lines 12-15; in a
    stochastic domain re-published once they moved by ``replan_delta``).
    """

    _arrays = ("values", "counts", "probs")
    _counts = ("values", "counts", "probs")  # probs: the published distributions, saved as they are
    replan_delta = 0.01
    """A known row's published distribution (the one planners read) is updated when the
    empirical one has moved more than this in L1 since; each such update re-plans."""

    def __init__(self, m: int, domain: int) -> None:
        super().__init__(m, domain)
        self.values = np.zeros((16, 1), dtype=np.int64)
        self.counts = np.zeros((16, 1), dtype=np.int64)
        self.probs = np.zeros((16, 1), dtype=np.float64)

    def add(self, parent: int, value: int) -> bool:
        """Count one transition; True if the known model of this row changed (Alg. 1, l. 26-27)."""
        row = self._row(parent)
        n = int(self.total[row])
        counts = self.counts[row].tolist()  # one row as Python ints: a step reads a few of them
        values = self.values[row].tolist()
        slot = -1
        used = 0
        for j, count in enumerate(counts):
            if count == 0:
                break
            used += 1
            if values[j] == value:
                slot = j
        deterministic_so_far = slot == 0 and used == 1
        # structural: the row became known (a fictitious pair is gone); later samples only
        # re-weight its distribution
        self.structural = n + 1 == self.m
        if slot < 0:
            if used == len(counts):
                for name in ("values", "counts", "probs"):
                    setattr(self, name, np.pad(getattr(self, name), ((0, 0), (0, 1))))
            slot = used
            used += 1
            self.values[row, slot] = value
        self.counts[row, slot] += 1
        self.total[row] = n + 1
        if n + 1 < self.m or (deterministic_so_far and n >= self.m):
            return False  # still unknown, or a known row that only ever saw this value
        new = self.counts[row, :used] / (n + 1)
        if not self.known[row]:
            self.known[row] = True
            self.n_known += 1
        elif np.abs(new - self.probs[row, :used]).sum() <= self.replan_delta:
            return False  # the published distribution stands (within replan_delta in L1)
        self.probs[row, :used] = new
        return True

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
        self.known[:] = self.total >= self.m
        self.known[0] = False
        self.n_known = int(self.known.sum())
        self.probs = np.where(self.known[:, None], self.probs, 0.0)

    def republish(self) -> None:
        """Publish every known row's empirical distribution as it stands (the deployment
        model, :meth:`FactoredModel.snapshot`: no ``replan_delta`` lag)."""
        self._refresh_all()
        total = np.maximum(self.total, 1)[:, None]
        self.probs = np.where(self.known[:, None], self.counts / total, 0.0)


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

    _arrays = (
        "reward_sum", "reward_scale", "done_sum", "mean_reward", "done_prob",
        "outcomes", "outcome_n", "outcome_done", "outcome_prob", "outcome_published",
    )
    _counts = _arrays  # the published values (mean_reward, done_prob, outcome_prob) are saved as they are
    replan_delta = TransitionCounts.replan_delta

    def __init__(self, m: int, domain: int, learned_termination: bool = True) -> None:
        super().__init__(m, domain)
        self.learned_termination = learned_termination  # False: the end is the root goal's, not learned
        self.reward_sum = np.zeros(16, dtype=np.float64)
        self.reward_scale = np.zeros(16, dtype=np.float64)  # largest |reward| seen in the row
        self.done_sum = np.zeros(16, dtype=np.int64)
        self.mean_reward = np.zeros(16, dtype=np.float64)
        self.done_prob = np.zeros(16, dtype=np.float64)
        self.outcomes = np.zeros((16, 1), dtype=np.int64)
        self.outcome_n = np.zeros((16, 1), dtype=np.int64)
        self.outcome_done = np.zeros((16, 1), dtype=np.int64)
        self.outcome_prob = np.zeros((16, 1), dtype=np.float64)
        self.outcome_published = np.zeros((16, 1), dtype=bool)  # else the marginal stands for it

    def add(self, parent: int, reward: float, terminated: bool, outcome: int) -> bool:
        """Count one step from reward-feature value ``parent`` that gave ``reward`` and landed
        on reward-feature value ``outcome`` (ending the episode if ``terminated``); True if
        the row's published reward or termination changed (it became known, or moved)."""
        row = self._row(parent)
        n = int(self.total[row]) + 1
        self.total[row] = n
        # the row's scalars as Python numbers (numpy scalar operations cost a step more than the
        # arithmetic); the same float64 arithmetic, so the same values as array operations
        reward_sum = float(self.reward_sum[row]) + reward
        self.reward_sum[row] = reward_sum
        scale = max(float(self.reward_scale[row]), abs(reward))
        self.reward_scale[row] = scale
        done_sum = int(self.done_sum[row]) + terminated
        self.done_sum[row] = done_sum
        seen = self.outcome_n[row].tolist()
        used = len(seen) - seen.count(0)
        landed = self.outcomes[row, :used].tolist()
        if outcome in landed:
            slot = landed.index(outcome)
        else:
            if used == len(seen):
                for name in ("outcomes", "outcome_n", "outcome_done", "outcome_prob", "outcome_published"):
                    setattr(self, name, np.pad(getattr(self, name), ((0, 0), (0, 1))))
            slot, used = used, used + 1
            self.outcomes[row, slot] = outcome
        self.outcome_n[row, slot] += 1
        self.outcome_done[row, slot] += terminated
        if n < self.m:
            return False  # still unknown
        mean = reward_sum / n
        marginal = done_sum / n
        ends = [d / c for d, c in zip(self.outcome_done[row, :used].tolist(), self.outcome_n[row, :used].tolist())]
        if self.known[row]:
            if abs(mean - float(self.mean_reward[row])) <= self.replan_delta * scale and (
                not self.learned_termination  # the end is the root goal's: its counts change no plan
                or self._termination_stands(row, used, marginal, ends)
            ):
                return False  # the published reward and termination stand
        else:
            self.known[row] = True
            self.n_known += 1
        self.mean_reward[row] = mean
        self.done_prob[row] = marginal
        self.outcome_prob[row, :used] = ends
        self.outcome_published[row, :used] = True
        return True

    def _termination_stands(self, row: int, used: int, marginal: float, ends: list[float]) -> bool:
        """Whether the row's published probabilities of ending are within ``replan_delta`` of the
        counts' (an outcome not published from the row uses the row's marginal)."""
        done_prob = float(self.done_prob[row])
        if abs(marginal - done_prob) > self.replan_delta:
            return False
        published, probs = self.outcome_published[row, :used].tolist(), self.outcome_prob[row, :used].tolist()
        in_use = [p if shown else done_prob for p, shown in zip(probs, published)]
        return max(abs(e - p) for e, p in zip(ends, in_use)) <= self.replan_delta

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

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        learned_termination = self.learned_termination
        super().load_state_dict(state)  # re-initializes the rows (and the flag)
        self.learned_termination = learned_termination

    def termination(self, rows: np.ndarray, outcomes: np.ndarray) -> np.ndarray:
        """Published probability that a step from ``rows`` [N] landing on reward-feature values
        ``outcomes`` [N, B] ends the episode (the row's marginal for an outcome it never saw)."""
        match = (self.outcomes[rows][:, None, :] == outcomes[:, :, None]) & self.outcome_published[rows][:, None, :]
        per_outcome = (match * self.outcome_prob[rows][:, None, :]).sum(axis=2)
        return np.where(match.any(axis=2), per_outcome, self.done_prob[rows][:, None])

    def _refresh_all(self) -> None:
        self.known[:] = self.total >= self.m
        self.known[0] = False
        self.n_known = int(self.known.sum())

    def republish(self) -> None:
        """Publish every known row's empirical reward and termination as they stand (see
        :meth:`TransitionCounts.republish`)."""
        self._refresh_all()
        total = np.maximum(self.total, 1)
        self.mean_reward = np.where(self.known, self.reward_sum / total, 0.0)
        self.done_prob = np.where(self.known, self.done_sum / total, 0.0)
        seen = self.outcome_n > 0
        self.outcome_published = seen & self.known[:, None]
        self.outcome_prob = np.where(self.outcome_published, self.outcome_done / np.maximum(self.outcome_n, 1), 0.0)

    def lowest_mean(self) -> float | None:
        """The lowest mean reward of a row seen at least once (``None``: none seen)."""
        seen = self.total[1 : len(self.row_of) + 1]
        if not len(seen):
            return None
        return float((self.reward_sum[1 : len(self.row_of) + 1] / seen).min())


class FactorUpdate(NamedTuple):
    """What one step updates for one component: its factor's key, and the (feature, stride)
    pairs that turn the state into the parent value and the next state into the value."""

    key: tuple[int, int]
    parent_digits: tuple[tuple[int, int], ...]
    value_digits: tuple[tuple[int, int], ...]


def _digits(nvec: np.ndarray, features: Sequence[int]) -> tuple[tuple[int, int], ...]:
    return tuple(zip(features, mixed_radix(nvec, features).tolist()))


class FactoredModel:
    """All transition and reward counts of a hierarchy, updated from real transitions.

    A change to a row (it became known, or its known distribution moved) is forwarded to
    every :class:`NodeModel` that uses that row, which re-assembles just those states.
    With ``parent_learning`` each factor also tests subsets of its Theorem-1 parents
    (:mod:`sb3_csrl.parents`); :attr:`sources` says which counts planning reads per factor.
    """

    def __init__(self, hierarchy: Hierarchy, m: int, parent_learning: ParentLearning | None = None) -> None:
        self.hierarchy = hierarchy
        self.m = m
        self.parent_learning = parent_learning
        self._readers: dict[tuple[int, int], list[NodeModel]] = {}  # factor key -> nodes reading it
        nvec = hierarchy.nvec
        self.transitions: dict[tuple[int, int], TransitionCounts] = {
            key: TransitionCounts(m, hierarchy.domain_size(hierarchy.parent(key[0], key[1])))
            for key in hierarchy.factor_keys()
        }
        learned_termination = hierarchy.goal is None  # else the root goal says when episodes end
        self.rewards = [
            RewardCounts(m, hierarchy.domain_size(hierarchy.reward_parent(a)), learned_termination) for a in range(hierarchy.n_actions)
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
                    self.parents[key] = FactorParents(candidates, nvec, parent_learning, lambda domain: TransitionCounts(m, domain))
        self.sources: dict[tuple[int, int], FactorSource] = {key: self._source(key) for key in self.transitions}
        self.sources_version = 0  # bumped when a factor switched to another parent subset
        self.subscribers: list[NodeModel] = []
        self.max_threshold = m  # the highest per-node threshold (NodeModel.raise_threshold)
        self.version = 0  # bumped whenever a known row changed
        self.structure_version = 0  # bumped when a row became known
        self.reweights = 0  # bumped when a known row's published distribution moved

    def observe(self, state: Sequence[int], action: int, reward: float, next_state: Sequence[int], terminated: bool) -> None:
        """Count one real transition (Algorithm 1, lines 25-28)."""
        for key, parent_digits, value_digits in self._plan[action]:
            parent = 0
            for f, stride in parent_digits:
                parent += state[f] * stride
            value = 0
            for f, stride in value_digits:
                value += next_state[f] * stride
            table = self.transitions[key]
            changed = table.add(parent, value)
            if self.parents:
                learner = self.parents.get(key)
                if learner is not None:
                    replaced, changed_in_use, bucket = learner.observe(state, parent, value)
                    if replaced:
                        self._use_subset(key, learner)
                        continue
                    if learner.selected is not None:  # planning reads the accepted subset's counts
                        table, changed, parent = learner.selected.counts, changed_in_use, bucket
            raised = self._known_in_raised_node(table.total[table.row_of[parent]], self._readers.get(key, ()))
            if changed or raised:
                self.version += 1
                self.structure_version += table.structural or raised
                self.reweights += changed and not table.structural
                for node in self._readers.get(key, ()):
                    node.factor_changed(key, parent)
        parent = outcome = 0
        for f, stride in self._reward_plan[action]:
            parent += state[f] * stride
            outcome += next_state[f] * stride
        rewards = self.rewards[action]
        known_before = rewards.n_known
        changed = rewards.add(parent, float(reward), bool(terminated), outcome)
        raised = self._known_in_raised_node(rewards.total[rewards.row_of[parent]], self.subscribers)
        if changed or raised:
            self.version += 1
            self.structure_version += rewards.n_known != known_before or raised
            self.reweights += changed and rewards.n_known == known_before
            for node in self.subscribers:
                node.reward_changed(action, parent)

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

    def unsubscribe(self, node: NodeModel) -> None:
        """Stop forwarding count changes to ``node``."""
        self.subscribers.remove(node)
        for readers in self._readers.values():
            if node in readers:
                readers.remove(node)

    def known_fraction(self) -> float:
        """Fraction of parent-action pairs (the sample-complexity term) that are known (a
        known bucket of an accepted parent subset counts for every parent value it pools)."""
        known = sum(s.table.n_known * (self.transitions[key].domain // s.table.domain) for key, s in self.sources.items())
        return known / max(1, self.hierarchy.n_parent_action_pairs())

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

    def publish_empirical(self) -> None:
        """Publish every row's empirical distribution, reward and termination as they stand,
        every row seen ``m`` times being known (no ``replan_delta`` lag). The deployment model
        (:meth:`sb3_csrl.execution.CSRLCore.deployed`) is a copy of the counts with ``m=1``
        published so: every pair seen at least once is known with what it was seen to do."""
        for table in [*self.transitions.values(), *self.rewards, *(t.counts for p in self.parents.values() for t in p.tests)]:
            table.republish()
        self.version += 1

    def pessimistic_value(self, gamma: float) -> float:
        """What a pair never seen is worth to the deployment policy: ``min(0, r) / (1 - gamma)``
        with ``r`` the lowest mean reward seen (an absorbing state that pays the worst the data
        show; 0 where no reward below 0 was seen). It never depends on ``r_max``."""
        lows = [low for low in (table.lowest_mean() for table in self.rewards) if low is not None]
        return min([0.0, *lows]) / (1.0 - gamma)

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        """Restore the counts of :meth:`state_dict`; every node must then be rebuilt."""
        saved_learning = any(n.startswith("parents.") for n in state)
        if saved_learning and not self.parents:
            raise ValueError("the saved counts were learned with parent_learning: load them with parent_learning on")
        if self.parents and not saved_learning:
            raise ValueError("the saved counts were learned without parent_learning: it cannot be turned on for them")
        self.version += 1
        self.structure_version += 1
        tables = [(f"transition.{k}.{a}.", table) for (k, a), table in self.transitions.items()]
        tables += [(f"reward.{a}.", table) for a, table in enumerate(self.rewards)]
        for prefix, table in tables:  # every table checked before any is restored
            try:
                table.check_state({n[len(prefix) :]: v for n, v in state.items() if n.startswith(prefix)})
            except (ValueError, KeyError) as e:
                raise ValueError(f"model.{prefix}{str(e).strip(chr(39))}") from None
        for prefix, table in tables:
            table.load_state_dict({n[len(prefix) :]: v for n, v in state.items() if n.startswith(prefix)})
        for (k, a), learner in self.parents.items():
            prefix = f"parents.{k}.{a}."
            learner.load_state_dict({n[len(prefix) :]: v for n, v in state.items() if n.startswith(prefix)})
        self.sources = {key: self._source(key) for key in self.transitions}
        self.sources_version += 1

    @property
    def epoch(self) -> tuple[int, int, int, int]:
        """What simulated outcomes of this model depend on: the one stamp task selection's cache
        checks (:class:`sb3_csrl.smdp.OutcomeCache` says what each change drops). Counts of
        rows that became known, of known rows re-weighted, of parent-subset switches, and the
        nodes' thresholds summed (one more per raise)."""
        return (self.structure_version, self.reweights, self.sources_version, sum(node.m_local for node in self.subscribers))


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
        self.marks = 0  # count changes that reached this node's rows (the stuck watch tells whose they were)
        self.model = model
        self.name = name
        self.gamma = gamma
        self.v_max = v_max
        self.tol = tol
        self.features = h.node_features(name)
        self.actions = np.array(h.effective_actions(name), dtype=np.int64)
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
        digits = self._digits(np.arange(self.n_states, dtype=np.int64))  # feature -> values column
        self.components = h.node_components(name)
        shared: dict[tuple[int, ...], np.ndarray] = {}  # one array per parent set: MiniGrid's are all alike

        def index_over(features: Sequence[int]) -> np.ndarray:
            key = tuple(features)
            if key not in shared:
                shared[key] = self._index(digits, features)
            return shared[key]

        # For each local action and component: factor key, parent value of every state.
        self.parent_index: list[list[tuple[tuple[int, int], np.ndarray]]] = []
        for a in self.actions:
            per_comp = []
            for comp in self.components:
                outside = set(h.parent(comp.index, int(a))) - set(self.features)
                if outside:
                    raise ValueError(
                        f"under action {h.actions[a]!r}, feature(s) {[h.feature_names[f] for f in comp.features]} of node "
                        f"{name!r} depend on {sorted(h.feature_names[f] for f in outside)}, which the node does not have: "
                        f"the DBN's parents must lie inside each planned task's features (or plan globally)"
                    )
                key = (comp.index, h.factor_action(comp.index, int(a)))
                per_comp.append((key, index_over(h.parent(comp.index, int(a)))))
            self.parent_index.append(per_comp)
        for a in self.actions:
            outside = set(h.reward_parent(int(a))) - set(self.features)
            if outside:
                raise ValueError(
                    f"the reward of action {h.actions[a]!r} depends on {sorted(h.feature_names[f] for f in outside)}, "
                    f"which node {name!r} does not have"
                )
        self.reward_index = [index_over(h.reward_parent(int(a))) for a in self.actions]
        # Contribution of each component value to the node state index.
        self.component_offset = []
        for comp in self.components:
            comp_strides = mixed_radix(nvec, comp.features)
            values = np.arange(h.domain_size(comp.features), dtype=np.int64)
            offset = np.zeros_like(values)
            for f, st in zip(comp.features, comp_strides):
                offset += ((values // st) % nvec[f]) * self._stride_of[f]
            self.component_offset.append(offset)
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
        del digits, shared
        S, A = self.n_states, len(self.actions)
        self.nxt = np.zeros((S, A, 1), dtype=np.int32)  # state indices: below MAX_NODE_STATES
        self.prob = np.zeros((S, A, 1), dtype=np.float64)
        self.reward = np.zeros((S, A), dtype=np.float64)
        self.known = np.zeros((S, A), dtype=bool)
        self.values = np.where(self.terminal, self.goal_value, v_max)
        self.reach = np.where(self.terminal, 1.0, self.reach_unknown)  # E[gamma^T] of reaching the goal
        self._pending: list[list[np.ndarray]] = [[] for _ in self.actions]  # per local action: rows to re-assemble
        self._has_dirty = False
        # (factor key or "reward", local action) -> (source, states sorted by parent value, those values)
        self._inverse: dict[tuple[Any, int], tuple[Any, np.ndarray, np.ndarray]] = {}
        # id of a parent-value array read as it is -> (it, its sorting): the uses that read one
        # array (every action of a node whose parents are all its features) share one sort
        self._sorted: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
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
        model.subscribers.append(self)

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
        idx = 0
        for f, st in self._stride_of.items():
            idx += int(state[f]) * st
        return idx

    def state_indices(self, states: np.ndarray) -> np.ndarray:
        """Vectorized :meth:`state_index` for feature vectors [N, n_features]."""
        return states[:, list(self.features)].astype(np.int64) @ self.strides

    # -- change notifications --------------------------------------------------------------

    def factor_changed(self, key: tuple[int, int], parent: int) -> None:
        """A count row in use changed (``parent``: its value over the features in use): mark
        the node rows that read it (the default-action model is shared: several actions)."""
        source = self.model.sources[key]
        for j, index in self._uses.get(key, ()):
            self._mark(j, self._rows_reading((key, j), source, index, parent))

    def factor_replaced(self, key: tuple[int, int]) -> None:
        """Planning reads another parent subset for ``key``: mark every row that reads it."""
        for j, _ in self._uses.get(key, ()):
            self._mark(j, np.arange(self.n_states, dtype=np.int64))

    def reward_changed(self, action: int, parent: int) -> None:
        """A reward row changed: mark the node rows of that action that read it."""
        j = self.action_slot.get(action)
        if j is not None:
            self._mark(j, self._rows_reading(("reward", j), None, self.reward_index[j], parent))

    def _rows_reading(self, use: tuple[Any, int], source: Any, index: np.ndarray, parent: int) -> np.ndarray:
        """The node states (ascending) whose parent value, ``index`` as ``source`` projects it, is
        ``parent``: an inverted index sorted once per source, so marking costs the rows marked,
        not a scan of every state (MiniGrid's nodes have millions)."""
        entry = self._inverse.get(use)
        if entry is None or entry[0] is not source:
            values = index if source is None else source.project(index)
            known = self._sorted.get(id(values))
            if known is not None and known[0] is values:
                order, ordered = known[1], known[2]
            else:
                order = np.argsort(values, kind="stable")
                ordered = values[order]
                if values is index:  # a projection is a new array each time: only the index itself is shared
                    self._sorted[id(index)] = (index, order, ordered)
            entry = self._inverse[use] = (source, order, ordered)
        lo, hi = entry[2].searchsorted((parent, parent + 1))  # integer values: == parent is [parent, parent + 1)
        return entry[1][lo:hi]

    def _mark(self, j: int, states: np.ndarray) -> None:
        if len(states):
            self.marks += 1
            rows = self._pending[j]
            rows.append(states)
            if len(rows) > 64:  # a node not planned for long: keep its marks one array, at most its states
                self._pending[j] = [np.unique(np.concatenate(rows))]
            self._has_dirty = True

    def _pending_states(self, j: int) -> np.ndarray:
        """The states marked for local action ``j``, ascending, each once."""
        rows = self._pending[j]
        return rows[0] if len(rows) == 1 else np.unique(np.concatenate(rows)) if rows else np.empty(0, dtype=np.int64)

    @property
    def dirty(self) -> bool:
        """Some rows wait for re-assembly (the next :meth:`plan`)."""
        return self._has_dirty

    def pending_rows(self) -> np.ndarray:
        """(local action, state) pairs [n, 2] marked for re-assembly at the next plan."""
        out = [np.column_stack([np.full(len(st), j, dtype=np.int64), st]) for j in range(len(self.actions)) if len(st := self._pending_states(j))]
        return np.concatenate(out).astype(np.int64) if out else np.empty((0, 2), dtype=np.int64)

    def mark_pending(self, rows: np.ndarray) -> None:
        """Mark (local action, state) pairs [n, 2] for re-assembly (a loaded node continues
        with the pending changes of the saved one)."""
        rows = np.asarray(rows, dtype=np.int64).reshape(-1, 2)
        for j in np.unique(rows[:, 0]).tolist():
            self._mark(j, np.unique(rows[rows[:, 0] == j, 1]))

    # -- assembly (Theorem 1) and planning -----------------------------------------------------

    def _assemble(self, j: int, states: np.ndarray) -> None:
        """Recompute the rows (states, action j) from the counts: Theorem 1's product."""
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
            values, probs = offset[table.values[rows]], table.probs[rows]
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
        planning.relink(self.task_model(), self.links, states, j)

    def _widen(self, width: int) -> None:
        """Grow the branching B of the stored model (a stochastic factor was seen)."""
        pad = width - self.nxt.shape[2]
        self.nxt = np.pad(self.nxt, ((0, 0), (0, 0), (0, pad)))
        self.prob = np.pad(self.prob, ((0, 0), (0, 0), (0, pad)))
        self._reset_links()
        for j in range(len(self.actions)):
            planning.relink(self.task_model(), self.links, np.arange(self.n_states), j)

    def task_model(self) -> planning.TaskModel:
        """This node's arrays as the planning and simulation kernels read them."""
        return planning.TaskModel(
            self.nxt, self.prob, self.reward, self.known, self.terminal, self.gamma, self.v_max,
            self.goal_directed, self.slack, self.reach_slack, self.reach_unknown,
        )

    def _reset_links(self) -> None:
        """Empty predecessor lists (one linked list of incoming edges per state)."""
        self.links = planning.no_predecessors(self.n_states, self.nxt.size)

    def plan(self) -> None:
        """Bring the values up to date with the counts, re-planning only what changed."""
        if not self._has_dirty:
            return
        start = time.perf_counter()
        seeds = []
        for j in range(len(self.actions)):
            states = self._pending_states(j)
            if len(states):
                self._assemble(j, states)
                seeds.append(states)
        self._pending = [[] for _ in self.actions]
        self._has_dirty = False
        self._planned_copy = None
        if seeds:
            self._solve(np.concatenate(seeds))
        self.replans += 1
        self.version += 1
        self.planning_time += time.perf_counter() - start

    def rebuild(self) -> None:
        """Assemble every row from the counts and solve from scratch (after loading)."""
        everything = np.arange(self.n_states, dtype=np.int64)
        for j in range(len(self.actions)):
            self._assemble(j, everything)
        self._pending = [[] for _ in self.actions]
        self._has_dirty = False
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
        self.backups += planning.propagate(
            self.task_model(), self.links, self.values, self.reach, seeds, self.tol, np.int64(1) << 60,
        )

    def act(self, state: Sequence[int]) -> int:
        """Greedy primitive action of this node at a full feature vector, planning first
        (Algorithm 1, lines 22-24: the learner's path)."""
        if self._has_dirty:
            self.plan()
        s = self.state_index(state)
        j = planning.greedy_action(self.task_model(), self.values, self.reach, s)
        return int(self.actions[j])

    def planned(self) -> NodeModel:
        """This node with its values up to date with the counts, without re-planning it:
        itself when nothing is pending, else a planned copy (kept until the model or the node
        changes). The query path (``predict``, evaluation) reads this, so that the learner
        plans only when it acts, as it would without queries."""
        if not self._has_dirty:
            return self
        key = (self.model.version, self.version)
        if self._planned_copy is not None and self._planned_copy[0] == key:
            return self._planned_copy[1]
        view = copy.copy(self)
        for name in ("nxt", "prob", "reward", "known", "values", "reach"):
            setattr(view, name, getattr(self, name).copy())
        view._pending = [list(rows) for rows in self._pending]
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
