"""R-MAXQ (Jong & Stone, "Hierarchical model-based reinforcement learning: R-max + MAXQ", ICML 2008).

The baseline of the CSRL paper's pickup-and-place comparison, as a Stable-Baselines3 algorithm
with the interface of :class:`sb3_csrl.CSRL`. R-MAXQ learns an R-MAX model of every primitive
action and *computes* the model of every composite MAXQ task from its children's models:

- **State abstraction** (Dietterich, "Hierarchical reinforcement learning with the MAXQ value
  function decomposition", JAIR 2000; the CSRL paper's R-MAXQ "was given the relevant feature
  information"). Each task ``i`` is planned over its relevant features ``F_i``
  (``MaxQTask(features=...)``): its states are the values of ``F_i``. This relies on
  Dietterich's *max node irrelevance*: ``T_i``, the rewards and the transitions of ``F_i``
  under ``i``'s children do not depend on the other features, and its children leave the
  parent's other features unchanged (a child's exits are lifted into the parent's states with
  those features kept; a child's features lie inside its parent's). Each primitive action is
  learned over the features of the task that executes it (*leaf irrelevance*): a primitive
  used by parents with different features (pickup in Get, the moves in every Navigate) has one
  model per feature set, all counted from the same real transitions; parents with the same
  features share one. When a user's abstraction is not safe (a dropped feature matters), the
  counts of a pair mix the outcomes over the dropped values: the model is the empirical
  mixture, treated as if it were the dynamics, and the policy can be wrong (shown in
  ``tests/test_rmaxq.py``); nothing detects it. ``state_abstraction=False`` plans every task
  over full states (Jong & Stone's formulation without abstraction).
- **Primitive models.** Counts per (abstract state, primitive action), kept sparsely (dicts
  keyed by the flat state index; never dense over the joint state space). A pair is *known* after
  ``m`` visits and its model is then frozen (R-MAX): the mean reward ``R_a(s)`` and the
  discounted multi-time transition ``P_a(s'|s) = gamma * n(s, a, s') / n(s, a)``. An unknown
  pair is optimistic: ``R_a(s) = V_max = r_max / (1 - gamma)`` with no successor (the value of
  R-MAX's fictitious state). The end of an episode is an absorbing state worth 0 that is
  terminal in every task, so its probability mass simply drops out of ``P``.
- **Composite models.** For task ``i`` with policy ``pi_i`` over its children (a composite child
  is available where it is not *finished*: a task is finished where its termination holds or
  where no child of it is available, as when every object is delivered in
  ``CSRL/PickupPlace2-v0``, whose root has no primitive child; a finished state is a terminal
  state of the task, worth 0 like the end of the episode), for every non-terminal ``s``:
  ``R_i(s) = R_pi(s)(s) + sum_{s' non-terminal} P_pi(s)(s'|s) R_i(s')`` and, for every terminal
  ``x``, ``P_i(x|s) = P_pi(s)(x|s) + sum_{s' non-terminal} P_pi(s)(s'|s) P_i(x|s')``. ``pi_i`` is
  greedy with respect to the values of task ``i`` (terminal states worth 0, so ``V_i = R_i``):
  recursive optimality without pseudo-rewards, as in the paper.
- **Envelopes.** A task is planned only over the states reachable from where it is asked for
  (its envelope), grown as the agent moves; states solved earlier are its boundary (fixed
  values and exit distributions). Each envelope is solved jointly and vectorized:
  warm-started value-iteration sweeps over the matrix of all (state, child) rows, then policy
  iteration with LU solves of ``(I - P_pi) [R_i, P_i] = [R_pi, P_pi(exits)]`` (dense numpy for
  small envelopes, scipy.sparse for large ones; the solver of :mod:`sb3_csrl.tabular`) until
  the policy is stable, so values and exit distributions are exact and do not depend on the
  order of computation. Solved envelopes are cached per connected component; a primitive pair
  becoming known invalidates the components that used it, those that read them as boundary
  and, up the hierarchy, every component that read their models (recorded when it read them;
  old values stay as warm starts).
- **Execution.** Hierarchically greedy, re-evaluated every step (Jong & Stone plan at every
  step): from the root, take the greedy child in the current state, descend until a
  primitive action, execute it. :meth:`RMAXQCore.greedy_actions` applies the same rule to a
  batch of states, so ``predict`` and training act alike. Ties go to the first child. Where the
  root itself has no available child (the hierarchy is finished: every child task is), no action
  matters to the model (the state is worth 0 whatever is done) and a query returns
  :attr:`RMAXQCore.FINISHED_ACTION`, action 0, the first of equally good actions as ties go;
  learning raises there instead, since the episode should have ended (:meth:`RMAXQCore.act`).

R-MAXQ explores every (abstract state, primitive action) pair its hierarchy can reach ``m``
times (the README's benchmark section counts them on ``CSRL/PickupPlace-v0``, with and without
abstraction). The MAXQ hierarchy comes from ``maxq_hierarchy=`` or from
``env.metadata["csrl_maxq_hierarchy"]`` (the bundled envs and :class:`csrl_envs.taxi.TaxiFeatures`
carry theirs, with the relevant features of every task).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence
from typing import Any, ClassVar

import numpy as np
import scipy.sparse as sp
import torch as th
from gymnasium import spaces
from scipy.sparse.csgraph import connected_components
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv

from sb3_csrl.common import TabularModelBased, resolve_r_max
from sb3_csrl.conditions import pseudo_reward_values
from sb3_csrl.hierarchy import HierarchyError
from sb3_csrl.maxq import MaxQHierarchy
from sb3_csrl.model import check_saved, optimistic_value
from sb3_csrl.settings import RMAXQSettings
from sb3_csrl.tabular import (
    StateIndex, choice_mdp, evaluate_policy, greedy, policy_iteration, q_values, solve_one_state, transition_matrix, value_iteration,
)
from sb3_csrl.wrappers import find_maxq_hierarchy

END = -1
"""Flat index of the absorbing end of an episode: terminal in every task, worth 0."""

_NO_STATES: tuple[int, ...] = ()
_NO_PROBS: tuple[float, ...] = ()


class PrimitiveModels:
    """R-MAX counts per (flat state, primitive action); a pair's model is frozen once known.

    :param n_actions: number of primitive actions
    :param m: visits after which a pair is known
    :param gamma: discount, folded into the transition probabilities
    :param v_max: the optimistic value of an unknown pair
    """

    def __init__(self, n_actions: int, m: int, gamma: float, v_max: float) -> None:
        self.n_actions, self.m, self.gamma, self.v_max = n_actions, m, gamma, v_max
        self.visits: dict[int, int] = {}
        self.reward_sum: dict[int, float] = {}
        self.next_counts: dict[int, dict[int, int]] = {}
        # key -> (R_a(s), successors without END, gamma * empirical probabilities)
        self.known: dict[int, tuple[float, tuple[int, ...], tuple[float, ...]]] = {}

    def observe(self, s: int, a: int, reward: float, s_next: int) -> bool:
        """Count one transition (``s_next`` is :data:`END` when the episode terminated); True if the pair just became known."""
        key = s * self.n_actions + a
        if key in self.known:
            return False
        n = self.visits.get(key, 0) + 1
        self.visits[key] = n
        self.reward_sum[key] = self.reward_sum.get(key, 0.0) + float(reward)
        counts = self.next_counts.setdefault(key, {})
        counts[s_next] = counts.get(s_next, 0) + 1
        if n >= self.m:
            self._make_known(key)
            return True
        return False

    def _make_known(self, key: int) -> None:
        n = self.visits[key]
        items = sorted((x, c) for x, c in self.next_counts[key].items() if x != END)
        self.known[key] = (
            self.reward_sum[key] / n,
            tuple(x for x, _ in items),
            tuple(self.gamma * c / n for _, c in items),
        )

    def outcome(self, s: int, a: int) -> tuple[float, tuple[int, ...], tuple[float, ...]]:
        """``(R_a(s), successors, P_a(.|s))``; an unknown pair is ``(V_max, (), ())``."""
        return self.known.get(s * self.n_actions + a) or (self.v_max, _NO_STATES, _NO_PROBS)

    # -- persistence -------------------------------------------------------------------

    def state_dict(self) -> dict[str, np.ndarray]:
        """The counts as named arrays (what a saved model holds)."""
        keys = np.array(sorted(self.visits), dtype=np.int64)
        trans = [(k, x, c) for k in keys.tolist() for x, c in sorted(self.next_counts[k].items())]
        trans_arr = np.array(trans, dtype=np.int64).reshape(-1, 3)
        return {
            "keys": keys,
            "visits": np.array([self.visits[k] for k in keys.tolist()], dtype=np.int64),
            "reward_sum": np.array([self.reward_sum[k] for k in keys.tolist()], dtype=np.float64),
            "trans_key": trans_arr[:, 0].copy(),
            "trans_next": trans_arr[:, 1].copy(),
            "trans_count": trans_arr[:, 2].copy(),
        }

    def check_state(self, state: dict[str, np.ndarray]) -> None:
        """Refuse counts no learner could have made: whole, non-negative counts that add up,
        finite rewards, states inside the model's space."""
        keys = check_saved("keys", state["keys"], 0, integer=True)
        visits = check_saved("visits", state["visits"], 0, integer=True)
        check_saved("reward_sum", state["reward_sum"])
        trans_key = check_saved("trans_key", state["trans_key"], 0, integer=True)
        check_saved("trans_next", state["trans_next"], END, integer=True)  # END: the episode ended
        counts = check_saved("trans_count", state["trans_count"], 1, integer=True)
        if len(visits) != len(keys) or len(state["reward_sum"]) != len(keys) or len(np.unique(keys)) != len(keys):
            raise ValueError("keys, visits and reward_sum must list each state-action pair once, in the same order")
        summed = dict.fromkeys(keys.tolist(), 0)
        for k, c in zip(trans_key.tolist(), counts.tolist()):
            if k not in summed:
                raise ValueError(f"trans_key: pair {k} has transitions but no visits")
            summed[k] += c
        if any(summed[k] != v for k, v in zip(keys.tolist(), visits.tolist())):
            raise ValueError("trans_count: a pair's transition counts do not sum to its visits")

    def load_state_dict(self, state: dict[str, np.ndarray], checked: bool = False) -> None:
        """Restore the counts of :meth:`state_dict` (checked first, :meth:`check_state`, unless
        the caller ``checked`` them)."""
        if not checked:
            self.check_state(state)
        self.visits = dict(zip(state["keys"].tolist(), state["visits"].tolist()))
        self.reward_sum = dict(zip(state["keys"].tolist(), state["reward_sum"].tolist()))
        self.next_counts = {k: {} for k in self.visits}
        for k, x, c in zip(state["trans_key"].tolist(), state["trans_next"].tolist(), state["trans_count"].tolist()):
            self.next_counts[k][x] = c
        self.known = {}
        for k, n in self.visits.items():
            if n >= self.m:
                self._make_known(k)


class RMAXQCore:
    """Everything R-MAXQ learns and plans: primitive counts and cached composite-task models.

    :param hierarchy: the MAXQ hierarchy
    :param m: visits after which a (state, primitive action) pair is known
    :param gamma: discount factor
    :param r_max: largest one-step reward (unknown pairs are worth ``r_max / (1 - gamma)``,
        never less than 0: see :func:`sb3_csrl.model.optimistic_value`)
    :param tol: value-iteration tolerance before the exact policy-iteration steps
    :param max_sweeps: value-iteration sweeps at most before policy iteration takes over
    :param seed: seed of :attr:`rng` (R-MAXQ itself is deterministic)
    """

    #: Relative margin by which a child must beat the current one to change the policy.
    IMPROVE = 1e-11
    #: Relative margin within which children tie (the first one wins).
    TIE = 1e-9
    #: What a query returns where the root has no available child (the hierarchy is finished):
    #: there every action is worth the same to the model (the state is an exit worth 0), and ties
    #: go to the first, action 0.
    FINISHED_ACTION = 0
    #: Envelopes of at most this many states (and matrix entries) are solved with dense numpy;
    #: larger ones with scipy.sparse (dense BLAS on big blocks also oversubscribes threads).
    DENSE_STATES = 128
    DENSE_ENTRIES = 100_000

    def __init__(
        self, hierarchy: MaxQHierarchy, m: int, gamma: float, r_max: float, tol: float = 1e-6, max_sweeps: int = 100,
        seed: int | None = None, state_abstraction: bool = True, unknown_value: float | None = None,
    ) -> None:
        self.hierarchy = hierarchy
        self.r_max = r_max
        self.state_abstraction = state_abstraction
        self.nvec = hierarchy.nvec
        n_states = 1
        for n in self.nvec.tolist():
            n_states *= int(n)
        if n_states >= 2**62:
            raise HierarchyError(
                f"the joint state space has {n_states} states: R-MAXQ indexes full states by an int64 flat index "
                f"and cannot address more than 2**62"
            )
        self.n_states = n_states
        self._nvec_list = [int(n) for n in self.nvec.tolist()]
        self.gamma, self.m, self.tol, self.max_sweeps = gamma, m, tol, max_sweeps
        # an unknown pair's value: R-MAX's optimism, or what the deployment copy gives it (see deployed())
        self.v_max = optimistic_value(r_max, gamma) if unknown_value is None else float(unknown_value)
        self.order = hierarchy.task_names  # root first; every task before its child tasks
        # Each task's states: its relevant features (all of them without state abstraction).
        names = hierarchy.feature_names
        self.full = StateIndex(self.nvec)
        self.space = {
            t: StateIndex(self.nvec, [names.index(f) for f in (hierarchy.task_features(t) if state_abstraction else names)])
            for t in self.order
        }
        # A primitive action's model is learned over the features of the task that executes it
        # (leaf irrelevance); tasks with the same features share the counts.
        self.models: dict[tuple[int, ...], PrimitiveModels] = {}
        for t in self.order:
            self.models.setdefault(self.space[t].features, PrimitiveModels(hierarchy.n_actions, m, gamma, self.v_max))
        self.root = hierarchy.root
        self.children = {t: list(hierarchy.task(t).children) for t in self.order}
        # child_action[t][j]: the action id of child j, or -1 for a composite child
        self.child_action = {
            t: [-1 if hierarchy.is_task(c) else hierarchy.action_index(c) for c in self.children[t]] for t in self.order
        }
        self.users = {a: [t for t in self.order if a in self.child_action[t]] for a in range(hierarchy.n_actions)}
        # Only a task without a primitive child can run out of available children.
        self._can_idle = {t: all(a < 0 for a in self.child_action[t]) for t in self.order}
        # Per task: whether each state seen is finished (a function of the state alone: the
        # hierarchy's conditions, never the counts), so planning tests each state once.
        self._finished_at: dict[str, dict[int, bool]] = {t: {} for t in self.order}
        # Per task: cached models of the solved states (V_i = R_i, greedy child, exit distribution).
        self.value: dict[str, dict[int, float]] = {t: {} for t in self.order}
        self.choice: dict[str, dict[int, int]] = {t: {} for t in self.order}
        self.exits: dict[str, dict[int, tuple[tuple[int, ...], tuple[float, ...]]]] = {t: {} for t in self.order}
        self.block_of: dict[str, dict[int, int]] = {t: {} for t in self.order}
        self.warm: dict[str, dict[int, float]] = {t: {} for t in self.order}
        # Dietterich's pseudo-rewards: a task with one is planned on its rewards plus R~ at its
        # exits, and keeps those values (pvalue) apart from the model it hands its parents (value)
        self.pseudo = {t: hierarchy.task(t).pseudo_reward for t in self.order if hierarchy.task(t).pseudo_reward is not None}
        self.pvalue: dict[str, dict[int, float]] = {t: {} for t in self.pseudo}
        self._deployed: tuple[tuple[int, int], RMAXQCore] | None = None
        self._loads = 0
        self.blocks: dict[int, tuple[str, list[int]]] = {}
        self.dependents: dict[int, set[int]] = {}  # block -> the blocks whose models read it
        self._next_block = 0
        self.rng = np.random.default_rng(seed)
        self.steps = 0
        # figures for the logger
        self.solves = 0
        self.sweeps = 0
        self.policy_iterations = 0
        self.invalidated = 0
        self.planning_time = 0.0

    # -- states ------------------------------------------------------------------------

    def flat(self, states: np.ndarray) -> np.ndarray:
        """Flat indices int64[N] of feature vectors [N, n_features]."""
        return self.full.index(np.asarray(states, dtype=np.int64).reshape(-1, len(self.nvec)))

    def features(self, flat: np.ndarray) -> np.ndarray:
        """Feature vectors [N, n_features] of flat indices."""
        return self.full.values(flat)

    def _terminal(self, task: str, flat: np.ndarray) -> np.ndarray:
        """Where ``T_task`` holds, for states of the task's space (``T_task`` reads only its features)."""
        if flat.size == 0:
            return np.zeros(0, dtype=bool)
        return self.hierarchy.terminal_mask(task, self.space[task].embed(flat))

    def _idle(self, task: str, flat: np.ndarray) -> np.ndarray:
        """Where no child of ``task`` is available, for states of the task's space: every child is
        a task finished there (never for a task with a primitive child)."""
        flat = np.asarray(flat, dtype=np.int64)
        if not self._can_idle[task] or flat.size == 0:
            return np.zeros(flat.shape[0], dtype=bool)
        idle = np.ones(flat.shape[0], dtype=bool)
        for child in self.children[task]:
            idle &= self._finished(child, self.space[task].child_index(self.space[child], flat))
        return idle

    def _finished(self, task: str, flat: np.ndarray) -> np.ndarray:
        """Where ``task`` is over, for states of its space: ``T_task`` holds or no child is
        available (:meth:`_idle`). Finished states are the task's exits: a parent cannot invoke
        it there, and its planning treats them as terminal, worth 0. Remembered per state."""
        known = self._finished_at[task]
        states = flat.tolist()
        done = [known.get(s) for s in states]
        if None in done:
            new = [i for i, d in enumerate(done) if d is None]
            found = self._finished_now(task, flat[new]).tolist()
            for i, d in zip(new, found):
                done[i] = known[states[i]] = d
        return np.array(done, dtype=bool)

    def _finished_now(self, task: str, flat: np.ndarray) -> np.ndarray:
        """:meth:`_finished`, computed from the hierarchy's conditions."""
        done = self._terminal(task, flat)
        if self._can_idle[task] and not done.all():
            done[~done] = self._idle(task, flat[~done])
        return done

    # -- acting and learning -------------------------------------------------------------

    def flat_one(self, state: Sequence[int]) -> int:
        """Flat index of one feature vector (checked against the feature ranges)."""
        # a list (learn's checked observations) as it is; a Discrete observation is one integer
        values = state if type(state) is list else np.atleast_1d(np.asarray(state)).tolist()
        if len(values) != len(self._nvec_list):
            raise ValueError(f"state {values} has {len(values)} features, expected {len(self._nvec_list)}")
        s = 0
        for v, n in zip(values, self._nvec_list):
            if not 0 <= v < n:
                raise ValueError(f"state {values} lies outside the features' ranges {self._nvec_list}")
            s = s * n + int(v)
        return s

    def acting_state(self) -> None:
        """Nothing :meth:`act` changes needs undoing after a failed step (it draws nothing; its
        solves are caches of the counts)."""
        return None

    def restore_acting_state(self, saved: None) -> None:
        """See :meth:`acting_state`."""

    def act_all(self, states: Sequence[Sequence[int]], envs: Sequence[int] | None = None) -> list[int]:
        """Actions for several environments' states. R-MAXQ keeps nothing per env (every step
        descends from the root), and acting only caches solves of the counts: every env's
        action comes from the same model."""
        return [self.act(state) for state in states]

    def act(self, state: Sequence[int]) -> int:
        """The hierarchically greedy primitive action in ``state``: from the root, descend greedy children.

        Learning never acts where the root has no available child (the hierarchy is finished:
        every objective is done, and the env should have ended the episode): that raises a
        :class:`HierarchyError` rather than learning from steps the hierarchy cannot use
        (a query returns :attr:`FINISHED_ACTION` there, see :meth:`greedy_actions`).
        """
        start = time.perf_counter()
        self.flat_one(state)  # checks the state
        task = self.root
        while True:
            s = self.space[task].index_one(state)
            if s not in self.value[task]:  # a cached state is never finished: checked on a miss only
                if task == self.root and self._can_idle[task] and self._idle(task, np.array([s], dtype=np.int64))[0]:
                    self._refuse_finished(state)
                self._solve(task, [s])
            j = self.choice[task][s]
            a = self.child_action[task][j]
            if a >= 0:
                break
            task = self.children[task][j]
        self.planning_time += time.perf_counter() - start
        return a

    def _refuse_finished(self, state: Sequence[int]) -> None:
        """Raise: :meth:`act` was asked to act where the root has no available child."""
        named = dict(zip(self.hierarchy.feature_names, np.atleast_1d(np.asarray(state)).tolist()))
        raise HierarchyError(
            f"the root {self.root!r} has no available child in state {named}: every child task is finished there "
            f"(terminal, or with no available child), so the hierarchy has nothing left to do, but the episode "
            f"did not end. End the episode where every child of the root is finished (terminated=True), or give "
            f"the root a child that applies there (a primitive action, or a task not terminal there)"
        )

    def observe(
        self, state: Sequence[int], action: int, reward: float, next_state: Sequence[int], terminated: bool, episode_end: bool = False,
        env: int = 0,
    ) -> None:
        """Count one real transition (of any env: nothing is kept per env) in every model of the
        action (one per feature set of the tasks that execute it); a pair that becomes known
        invalidates the models that used it."""
        self.flat_one(state)
        if not terminated:
            self.flat_one(next_state)
        self.steps += 1
        a = int(action)
        counted: dict[tuple[int, ...], bool] = {}
        for task in self.users[a]:
            space = self.space[task]
            if space.features not in counted:
                s_next = END if terminated else space.index_one(next_state)
                counted[space.features] = self.models[space.features].observe(space.index_one(state), a, reward, s_next)
            if counted[space.features]:
                block = self.block_of[task].get(space.index_one(state))
                if block is not None:
                    self._invalidate(block)

    def greedy_actions(self, states: np.ndarray) -> np.ndarray:
        """Hierarchically greedy actions for feature vectors [N, n_features] (the root's choice, descended).

        Total: where the root has no available child (the hierarchy is finished, e.g. every
        object delivered in ``CSRL/PickupPlace2-v0``, a state where the episode has ended) the
        action is :attr:`FINISHED_ACTION` (0): the model values every action there alike (the
        state is an exit worth 0) and ties go to the first. A composite task reached on the way
        down always has an available child (it was chosen because it is not finished).
        """
        start = time.perf_counter()
        flat = self.flat(states)
        out = np.empty(flat.shape[0], dtype=np.int64)
        rows = np.arange(flat.shape[0])
        if self._can_idle[self.root]:
            idle = self._idle(self.root, self.space[self.root].index(np.asarray(states, dtype=np.int64).reshape(-1, len(self.nvec))))
            out[idle] = self.FINISHED_ACTION
            rows = rows[~idle]
        pending: dict[str, list[np.ndarray]] = {self.root: [rows]} if rows.size else {}
        for task in self.order:  # parents before children: every task's states arrive before it runs
            if task not in pending:
                continue
            rows = np.concatenate(pending.pop(task))
            here = self.space[task].index(np.asarray(states, dtype=np.int64)[rows])
            self.ensure(task, np.unique(here))
            choice = self.choice[task]
            picked = np.fromiter((choice[s] for s in here.tolist()), dtype=np.int64, count=here.shape[0])
            for j in np.unique(picked).tolist():
                sel = rows[picked == j]
                a = self.child_action[task][j]
                if a >= 0:
                    out[sel] = a
                else:
                    pending.setdefault(self.children[task][j], []).append(sel)
        self.planning_time += time.perf_counter() - start
        return out

    def deployed(self) -> RMAXQCore:
        """The deployment policy's core: a copy of the counts in which every pair seen at least
        once is known with its empirical model and a pair never seen is worth
        ``min(0, lowest mean reward seen) / (1 - gamma)`` instead of ``V_max`` (no optimism,
        nothing depends on ``r_max``). Kept between queries: after the learner observes, the
        next query brings it up to the counts (:meth:`_follow`), unless the lowest mean reward
        moved (then it is loaded afresh); the learner is not changed."""
        key = (self.steps, self._loads)
        if self._deployed is not None and self._deployed[0] == key:
            return self._deployed[1]
        means = [models.reward_sum[k] / n for models in self.models.values() for k, n in models.visits.items()]
        unknown_value = min([0.0, *means]) / (1.0 - self.gamma)
        if self._deployed is not None and self._deployed[0][1] == self._loads and self._deployed[1].v_max == unknown_value:
            twin = self._deployed[1]
            twin._follow(self)
        else:
            twin = RMAXQCore(
                self.hierarchy, 1, self.gamma, self.r_max, self.tol, self.max_sweeps, state_abstraction=self.state_abstraction,
                unknown_value=unknown_value,
            )
            twin.load_state_dict(self.state_dict())
        self._deployed = (key, twin)
        return twin

    def _follow(self, learner: RMAXQCore) -> None:
        """Bring this deployment copy (:meth:`deployed`) up to the learner's counts: each pair
        whose counts changed since is made known with them, and the cached models that read it
        are dropped, as :meth:`observe` drops them when a pair becomes known. The models left
        cached read only pairs that did not change, so this equals a copy loaded afresh; the
        dropped ones are solved again warm-started (values equal to the tolerance of the exact
        solves)."""
        for features, models in learner.models.items():
            mine = self.models[features]
            changed = [k for k, n in models.visits.items() if mine.visits.get(k) != n]
            for k in changed:
                mine.visits[k] = models.visits[k]
                mine.reward_sum[k] = models.reward_sum[k]
                mine.next_counts[k] = dict(models.next_counts[k])
                mine._make_known(k)
            for k in changed:
                s, a = divmod(k, mine.n_actions)
                for task in self.users[a]:
                    if self.space[task].features == features:
                        block = self.block_of[task].get(s)
                        if block is not None:
                            self._invalidate(block)
        self.steps = learner.steps

    def deployed_actions(self, states: np.ndarray) -> np.ndarray:
        """The deployment policy's actions for feature vectors [N, n_features] (a query: see :meth:`deployed`)."""
        return self.deployed().greedy_actions(states)

    # -- composite models ----------------------------------------------------------------

    def ensure(self, task: str, flat: np.ndarray) -> None:
        """Make sure ``task``'s model is cached at the given non-terminal flat states (repeats
        allowed: each missing state is a source once)."""
        cached = self.value[task]
        missing = [s for s in dict.fromkeys(flat.tolist()) if s not in cached]
        if missing:
            self._solve(task, missing)

    def composite_model(self, task: str, state: Sequence[int]) -> tuple[float, dict[tuple[int, ...], float]]:
        """``(R_i(s), {x: P_i(x|s)})`` of a task in a non-terminal full state; exits as tuples of
        the values of the task's features (all features without state abstraction)."""
        space = self.space[task]
        s = space.index(np.asarray(state, dtype=np.int64).reshape(1, -1))
        if self._finished(task, s)[0]:
            raise ValueError(
                f"task {task!r} is terminal in state {list(state)} (its termination holds or no child of it is "
                f"available): it has no model there"
            )
        self.ensure(task, s)
        s0 = int(s[0])
        states, probs = self.exits[task][s0]
        feats = space.embed(np.array(states, dtype=np.int64))[:, list(space.features)]
        return self.value[task][s0], {tuple(f): p for f, p in zip(feats.tolist(), probs)}

    def _child_outcomes(self, task: str, frontier: np.ndarray, index_of: dict[int, int], rec: dict[str, list]) -> None:
        """Record ``R_c(u)`` and ``P_c(.|u)`` of every available child ``c`` at the frontier states.

        Rows are ``u * k + j`` for envelope state ``u`` and child ``j``; an unknown primitive
        pair is a row with reward ``V_max`` and no successor. A composite child's model is read
        at the child's own state (the frontier state on the child's features) and its exits are
        lifted back into this task's states, the task's other features unchanged;
        ``rec["uses"]`` keeps which child states were read, so that their invalidation reaches
        this task's models.
        """
        k = len(self.children[task])
        space = self.space[task]
        states = frontier.tolist()
        first_rows = [index_of[u] * k for u in states]  # each state's row of child 0
        rows_of = None  # as an array, for the composite children
        r_row, r_val, t_row, t_next, t_p = rec["r_row"], rec["r"], rec["t_row"], rec["t_next"], rec["t_p"]
        known, n_actions, v_max = self.models[space.features].known.get, self.hierarchy.n_actions, self.v_max
        for j, child in enumerate(self.children[task]):
            a = self.child_action[task][j]
            if a >= 0:
                for first, u in zip(first_rows, states):
                    row = first + j
                    r_row.append(row)
                    model = known(u * n_actions + a)
                    if model is None:
                        r_val.append(v_max)
                        continue
                    r_val.append(model[0])
                    t_row.extend([row] * len(model[1]))
                    t_next.extend(model[1])
                    t_p.extend(model[2])
                continue
            child_space = self.space[child]
            if rows_of is None:
                rows_of = np.asarray(first_rows, dtype=np.int64)
            at = space.child_index(child_space, frontier)
            available = ~self._finished(child, at)
            if not available.any():
                continue
            at, rows, parents = at[available], rows_of[available] + j, frontier[available]
            self.ensure(child, at)
            values, exits = self.value[child], self.exits[child]
            at_states, row_list = at.tolist(), rows.tolist()
            outcomes = [exits[c] for c in at_states]
            r_row.extend(row_list)
            r_val.extend([values[c] for c in at_states])
            rec["uses"].extend(zip(row_list, [child] * len(at_states), at_states))
            counts = [len(e[0]) for e in outcomes]
            total = sum(counts)
            if total == 0:
                continue
            lengths = np.array(counts, dtype=np.int64)
            child_exits = np.fromiter((x for e in outcomes for x in e[0]), dtype=np.int64, count=total)
            lifted = child_exits if child_space.features == space.features else space.lift(child_space, np.repeat(parents, lengths), child_exits)
            t_row.extend(np.repeat(rows, lengths).tolist())
            t_next.extend(lifted.tolist())
            t_p.extend(p for e in outcomes for p in e[1])

    def _solve(self, task: str, sources: list[int]) -> None:
        """Grow the envelope of ``task`` from ``sources``, solve it exactly and cache it by component."""
        kids = self.children[task]
        k = len(kids)
        cached = self.value[task]
        index_of: dict[int, int] = {}
        states: list[int] = []
        boundary: dict[int, int] = {}  # solved states of this task reached from the envelope
        exit_of: dict[int, int] = {}  # states where T_task holds
        rec: dict[str, list] = {"r_row": [], "r": [], "t_row": [], "t_next": [], "t_p": [], "uses": []}
        frontier = np.unique(np.asarray(sources, dtype=np.int64))
        for u in frontier.tolist():
            index_of[u] = len(states)
            states.append(u)
        seen = 0
        while frontier.size:
            self._child_outcomes(task, frontier, index_of, rec)
            fresh = [x for x in dict.fromkeys(rec["t_next"][seen:]) if x not in index_of and x not in boundary and x not in exit_of]
            seen = len(rec["t_next"])
            nxt = []
            if fresh:
                arr = np.asarray(fresh, dtype=np.int64)
                for x, terminal in zip(fresh, self._finished(task, arr).tolist()):
                    if terminal:
                        exit_of[x] = len(exit_of)
                    elif x in cached:
                        boundary[x] = len(boundary)
                    else:
                        index_of[x] = len(states)
                        states.append(x)
                        nxt.append(x)
            frontier = np.asarray(nxt, dtype=np.int64)
        if len(states) > 1 or not self._solve_one(task, k, states[0], boundary, exit_of, rec):
            self._solve_envelope(task, k, states, boundary, exit_of, rec, len(sources))

    def _solve_one(self, task: str, k: int, s: int, boundary: dict[int, int], exit_of: dict[int, int], rec: dict[str, list]) -> bool:
        """:meth:`_solve_envelope` of an envelope of one state, in plain Python: the same value
        iteration and policy iteration (:func:`sb3_csrl.tabular.solve_one_state`), exit
        distribution and cache block, on scalars (two thirds of the envelopes of a
        pickup-and-place run are one state, and numpy's calls cost ten times their arithmetic
        there). Each choice ``j`` is ``Q_j = c_j + a_j V``, ``a_j`` its discounted probability of
        staying. The sums run in another order than BLAS's: values agree to rounding. False, with
        nothing done, where the general path must solve it (no child available: its error; a
        choice that stays for sure: a singular system)."""
        R = [-np.inf] * k
        for row, r in zip(rec["r_row"], rec["r"]):
            R[row] = r
        stay = [0.0] * k  # a_j
        into: list[dict[int, float]] = [{} for _ in range(k)]  # per choice: boundary column -> weight
        out: list[dict[int, float]] = [{} for _ in range(k)]  # per choice: exit column -> weight
        for j, x, p in zip(rec["t_row"], rec["t_next"], rec["t_p"]):  # summed in order, as np.add.at sums them
            if x == s:
                stay[j] += p
            elif x in boundary:
                b = boundary[x]
                into[j][b] = into[j].get(b, 0.0) + p
            else:
                e = exit_of[x]
                out[j][e] = out[j].get(e, 0.0) + p
        available = [j for j in range(k) if R[j] != -np.inf]
        if not available or any(stay[j] >= 1.0 for j in available):
            return False
        value = self.value[task]
        bstates = list(boundary)
        V_B = [value[x] for x in bstates]
        plan_R, fixed = R, V_B
        if task in self.pseudo:  # chosen on R + R~ at the exits, from the boundary's pseudo-values
            space = self.space[task]
            bonus = pseudo_reward_values(
                self.pseudo[task], self.hierarchy.columns(space.embed(np.fromiter(exit_of, dtype=np.int64, count=len(exit_of)))), len(exit_of)
            ).tolist()
            plan_R = [R[j] + sum(p * bonus[e] for e, p in out[j].items()) for j in range(k)]
            fixed = [self.pvalue[task][x] for x in bstates]

        def constant(rewards: list[float], values: list[float], j: int) -> float:  # c_j
            return rewards[j] + sum(p * values[b] for b, p in into[j].items())

        c = [constant(plan_R, fixed, j) for j in range(k)]
        policy, v_pi, sweeps, iterations = solve_one_state(
            c, stay, self.warm[task].get(s, 0.0), self.tol, self.max_sweeps, self.IMPROVE, self.TIE
        )
        self.sweeps += sweeps
        self.policy_iterations += iterations
        if task in self.pseudo:  # the value handed up: the chosen policy on the real rewards
            self.pvalue[task][s] = v_pi
            v_pi = constant(R, V_B, policy) / (1.0 - stay[policy])
        # the exit distribution, over _exit_columns' order
        exit_states, col = self._exit_columns(task, list(exit_of), bstates)
        exits = self.exits[task]
        rhs = [out[policy].get(e, 0.0) for e in range(len(exit_of))] + [0.0] * (len(exit_states) - len(exit_of))
        for b, w in into[policy].items():
            for e, p in zip(*exits[bstates[b]]):
                rhs[col[e]] += w * p
        leave = 1.0 - stay[policy]
        kept = [(x, r / leave) for x, r in zip(exit_states, rhs) if r / leave > 1e-14]
        value[s] = v_pi
        self.choice[task][s] = policy
        exits[s] = (tuple(x for x, _ in kept), tuple(p for _, p in kept)) if kept else (_NO_STATES, _NO_PROBS)
        bid = self._next_block
        self._next_block += 1
        self.block_of[task][s] = bid
        self.blocks[bid] = (task, [s])
        for b in {b for row in into for b in row}:  # the block reads its boundary states' blocks ...
            self.dependents.setdefault(self.block_of[task][bstates[b]], set()).add(bid)
        for _, child, x in rec["uses"]:  # ... and those of the child models it read
            self.dependents.setdefault(self.block_of[child][x], set()).add(bid)
        self.solves += 1
        return True

    def _solve_envelope(self, task: str, k: int, states: list[int], boundary: dict[int, int], exit_of: dict[int, int], rec: dict[str, list], n_sources: int) -> None:
        """Value iteration then exact policy iteration on one envelope; cache values, choices and exits.

        Columns of the (state, child) transition matrix ``M``: the envelope's ``n`` states, its
        ``nb`` boundary states (solved before: fixed values and exits), its terminal states.
        Small envelopes use dense numpy, large ones scipy.sparse.
        """
        n, nb, nt = len(states), len(boundary), len(exit_of)
        width = n + nb + nt
        bstates = list(boundary)
        index_of = {s: i for i, s in enumerate(states)}
        successors, inverse = np.unique(np.asarray(rec["t_next"], dtype=np.int64), return_inverse=True)
        col_of = [
            index_of[x] if x in index_of else (n + boundary[x] if x in boundary else n + nb + exit_of[x])
            for x in successors.tolist()
        ]
        cols = np.asarray(col_of, dtype=np.int64)[inverse.reshape(-1)] if col_of else np.zeros(0, dtype=np.int64)
        t_row = np.asarray(rec["t_row"], dtype=np.int64)
        t_p = np.asarray(rec["t_p"], dtype=np.float64)
        R = np.full(n * k, -np.inf)
        R[np.asarray(rec["r_row"], dtype=np.int64)] = rec["r"]
        stuck = np.flatnonzero(np.isneginf(R.reshape(n, k).max(axis=1)))
        if stuck.size:  # only a source can be finished (grown states are exits there): a caller's error
            space = self.space[task]
            values = space.embed(np.array([states[stuck[0]]]))[0, list(space.features)].tolist()
            state = dict(zip([self.hierarchy.feature_names[f] for f in space.features], values))
            raise HierarchyError(
                f"task {task!r} has no available child in state {state}: every child task is finished there, so the "
                f"task is finished and has no model there; ask for its model only where it is not finished"
            )
        dense = n <= self.DENSE_STATES and n * k * width <= self.DENSE_ENTRIES
        M = transition_matrix(t_row, cols, t_p, (n * k, width), dense)
        V_B = np.array([self.value[task][x] for x in bstates], dtype=np.float64)
        model = plan = choice_mdp(R, M, k, V_B)  # the model handed up; the one the policy is chosen on
        if task in self.pseudo:  # the policy is chosen on R + R~ at the exits, from the boundary's pseudo-values
            exits_flat = np.fromiter(exit_of, dtype=np.int64, count=nt)  # in column order
            space = self.space[task]
            bonus = pseudo_reward_values(self.pseudo[task], self.hierarchy.columns(space.embed(exits_flat)), nt)
            plan = model.with_values(R + np.asarray(M[:, n + nb :] @ bonus).reshape(-1), [self.pvalue[task][x] for x in bstates])
        warm = self.warm[task]
        V = np.array([warm.get(s, 0.0) for s in states], dtype=np.float64)
        # Value iteration (warm-started), then policy iteration with exact evaluations.
        V, sweeps = value_iteration(plan, V, self.tol, self.max_sweeps)
        self.sweeps += sweeps
        policy, evaluation, Q, iterations = policy_iteration(plan, q_values(plan, V).argmax(axis=1), self.IMPROVE)
        self.policy_iterations += iterations
        final = greedy(Q, self.TIE)  # the first tied child
        if not np.array_equal(final, policy):
            policy = final
            evaluation = evaluate_policy(plan, policy)
        pseudo_values = None
        if plan is not model:  # the values handed up: the chosen policy on the real rewards
            pseudo_values = evaluation.values
            evaluation = evaluate_policy(model, policy)
        exit_rows = self._exit_distributions(task, evaluation.solve, evaluation.rows, n, nb, bstates, list(exit_of), dense)
        uses = [(row // k, c, x) for row, c, x in rec["uses"]]
        self._cache(task, states, evaluation.values, policy, exit_rows, t_row // k, cols, n, nb, bstates, n_sources, uses)
        if pseudo_values is not None:
            self.pvalue[task].update(zip(states, pseudo_values.tolist()))
        self.solves += 1

    def _exit_columns(self, task: str, terminal: list[int], bstates: list[int]) -> tuple[list[int], dict[int, int]]:
        """An envelope's exit states in column order, and each one's column: its terminal
        states, then those reached only through its boundary states (as their exits list them)."""
        exit_states = list(terminal)
        col = {x: j for j, x in enumerate(terminal)}
        exits = self.exits[task]
        for x in bstates:
            for e in exits[x][0]:
                if e not in col:
                    col[e] = len(exit_states)
                    exit_states.append(e)
        return exit_states, col

    def _exit_distributions(self, task: str, solve: Any, P_pi: Any, n: int, nb: int, bstates: list[int], terminal: list[int], dense: bool) -> list[tuple[tuple[int, ...], tuple[float, ...]]]:
        """``P_i(x|s)`` per envelope state: ``(I - P_pi^NN) E = P_pi^NX + P_pi^NB E_B`` (in column chunks)."""
        exit_states, exit_col = self._exit_columns(task, terminal, bstates)
        b_rows, b_cols, b_vals = [], [], []
        for i, x in enumerate(bstates):
            ex, pr = self.exits[task][x]
            b_rows.extend([i] * len(ex))
            b_cols.extend(exit_col[e] for e in ex)
            b_vals.extend(pr)
        nx, nt = len(exit_states), len(terminal)
        if nx == 0:
            return [(_NO_STATES, _NO_PROBS)] * n
        direct = P_pi[:, n + nb :]
        through = P_pi[:, n : n + nb]
        E_B = None  # the boundary's exit distributions: dense beside a dense envelope (no sparse build a solve)
        if nb and dense:
            E_B = np.zeros((nb, nx))
            np.add.at(E_B, (np.asarray(b_rows, dtype=np.int64), np.asarray(b_cols, dtype=np.int64)), b_vals)
        elif nb:
            E_B = sp.csr_matrix((b_vals, (b_rows, b_cols)), shape=(nb, nx))
        per_row: list[list[tuple[int, float]]] = [[] for _ in range(n)]
        width = max(1, 4_000_000 // max(n, 1))  # exit columns solved at once
        for lo in range(0, nx, width):
            hi = min(nx, lo + width)
            rhs = np.zeros((n, hi - lo))
            if lo < nt:
                part = direct[:, lo : min(hi, nt)]
                rhs[:, : part.shape[1]] = part if dense else part.toarray()
            if E_B is not None:
                rhs += through @ (E_B[:, lo:hi] if dense else E_B[:, lo:hi].toarray())
            if not rhs.any():
                continue
            E = solve(rhs)
            r, c = np.nonzero(E > 1e-14)
            for i, j, p in zip(r.tolist(), c.tolist(), E[r, c].tolist()):
                per_row[i].append((exit_states[lo + j], p))
        return [(tuple(x for x, _ in row), tuple(p for _, p in row)) if row else (_NO_STATES, _NO_PROBS) for row in per_row]

    def _cache(
        self, task: str, states: list[int], V: np.ndarray, policy: np.ndarray, exit_rows: list, t_u: np.ndarray, cols: np.ndarray,
        n: int, nb: int, bstates: list[int], n_sources: int, uses: list[tuple[int, str, int]],
    ) -> None:
        """Store the solved states, one cache block per connected component of the envelope.

        An envelope grown from one state is connected; one grown from several is split so that a
        change invalidates only the component that used it. A component depends on the blocks of
        the solved states it read: this task's boundary states and its children's states
        (``uses``: envelope state, child, child state).
        """
        inner = cols < n
        if n_sources > 1 and n > 1:
            graph = sp.csr_matrix((np.ones(int(inner.sum())), (t_u[inner], cols[inner])), shape=(n, n))
            n_comp, labels = connected_components(graph, directed=True, connection="weak")
        else:
            n_comp, labels = 1, np.zeros(n, dtype=np.int64)
        first = self._next_block
        ids = list(range(first, first + n_comp))
        self._next_block += n_comp
        value, choice, exits, block_of = self.value[task], self.choice[task], self.exits[task], self.block_of[task]
        value.update(zip(states, V.tolist()))
        choice.update(zip(states, policy.tolist()))
        exits.update(zip(states, exit_rows))
        if n_comp == 1:
            block_of.update(dict.fromkeys(states, first))
            self.blocks[first] = (task, list(states))
        else:
            labs = labels.tolist()
            block_of.update(zip(states, [first + lab for lab in labs]))
            members: list[list[int]] = [[] for _ in range(n_comp)]
            for s, lab in zip(states, labs):
                members[lab].append(s)
            self.blocks.update(zip(ids, [(task, m) for m in members]))
        if nb:  # a component that reads solved states depends on their blocks
            into = (cols >= n) & (cols < n + nb)
            pairs = set(zip(labels[t_u[into]].tolist(), (cols[into] - n).tolist()))
            for lab, b in pairs:
                self.dependents.setdefault(block_of[bstates[b]], set()).add(ids[lab])
        for u, child, x in set(uses):  # ... and on the blocks of the child models it read
            self.dependents.setdefault(self.block_of[child][x], set()).add(ids[labels[u]])

    def _invalidate(self, block: int) -> None:
        """Drop a cached block and, transitively, every block whose models read it (its
        boundary readers in the same task and, up the hierarchy, the parents that used it)."""
        stack = [block]
        while stack:
            bid = stack.pop()
            if bid not in self.blocks:
                continue
            task, members = self.blocks.pop(bid)
            self.invalidated += 1
            value, choice, exits, block_of, warm = (
                self.value[task], self.choice[task], self.exits[task], self.block_of[task], self.warm[task]
            )
            pvalue = self.pvalue.get(task)
            for s in members:
                warm[s] = value.pop(s) if pvalue is None else pvalue.pop(s)  # what value iteration iterates
                if pvalue is not None:
                    value.pop(s)
                del choice[s], exits[s], block_of[s]
            stack.extend(self.dependents.pop(bid, ()))

    # -- figures for the logger -----------------------------------------------------------

    def stats(self) -> dict[str, float]:
        """Figures for the logger (``rmaxq/...`` in TensorBoard)."""
        return {
            "known_pairs": float(sum(len(m.known) for m in self.models.values())),
            "visited_pairs": float(sum(len(m.visits) for m in self.models.values())),
            "cached_states": float(sum(len(v) for v in self.value.values())),
            "solves": float(self.solves),
            "sweeps": float(self.sweeps),
            "policy_iterations": float(self.policy_iterations),
            "invalidated_blocks": float(self.invalidated),
            "planning_time": float(self.planning_time),
        }

    # -- persistence (SB3 saves objects with state_dict / load_state_dict) -----------------

    def _model_prefix(self, features: tuple[int, ...]) -> str:
        """The saved name of a model set: ``models.`` over all features (as before state
        abstraction), ``models[robot,held].`` over some."""
        if len(features) == len(self.nvec):
            return "models."
        return "models[" + ",".join(self.hierarchy.feature_names[f] for f in features) + "]."

    def state_dict(self) -> dict[str, th.Tensor]:
        """The primitive counts as tensors (composite models are recomputed exactly on demand)."""
        out = {}
        for features, models in self.models.items():
            prefix = self._model_prefix(features)
            out.update({prefix + k: th.from_numpy(np.ascontiguousarray(v)) for k, v in models.state_dict().items()})
        out["steps"] = th.tensor(self.steps)
        return out

    def load_state_dict(self, state: dict[str, Any], strict: bool = True) -> None:
        """Restore what :meth:`state_dict` saved, every model's counts checked before any is restored."""
        saved = []
        for features, models in self.models.items():
            prefix = self._model_prefix(features)
            arrays = {k[len(prefix):]: v.numpy() for k, v in state.items() if k.startswith(prefix)}
            missing = {"keys", "visits", "reward_sum", "trans_key", "trans_next", "trans_count"} - set(arrays)
            if strict and missing:
                raise ValueError(
                    f"the saved R-MAXQ state lacks the counts {prefix}{sorted(missing)}: it was saved with "
                    f"{'another' if self.state_abstraction else 'no'} state abstraction or another MAXQ hierarchy"
                )
            try:
                models.check_state(arrays)
            except (ValueError, KeyError) as e:
                raise ValueError(f"{prefix}{str(e).strip(chr(39))}") from None
            saved.append((models, arrays))
        steps = int(check_saved("steps", state["steps"].numpy(), 0, integer=True))
        for models, arrays in saved:
            models.load_state_dict(arrays, checked=True)
        self.steps = steps
        for task in self.order:
            self.value[task].clear(), self.choice[task].clear(), self.exits[task].clear()
            self.block_of[task].clear(), self.warm[task].clear()
            if task in self.pvalue:
                self.pvalue[task].clear()
        self._loads += 1
        self.blocks.clear()
        self.dependents.clear()


class RMAXQ(TabularModelBased):
    """R-MAXQ (Jong & Stone 2008): R-MAX primitive models, composite models computed through a MAXQ hierarchy.

    ``RMAXQ(env)`` and ``RMAXQ("TabularPolicy", env)`` are the same; ``env`` may be a gymnasium
    id. The MAXQ hierarchy comes from ``maxq_hierarchy=`` or from the env's
    ``metadata["csrl_maxq_hierarchy"]`` (the bundled envs and Taxi-v4 wrapped in
    :class:`csrl_envs.taxi.TaxiFeatures` carry theirs). See the module docstring for the algorithm;
    the policy is hierarchically greedy and re-evaluated at every step. ``predict`` is total: where
    the hierarchy is finished (the root has no available child, e.g. every object delivered in
    ``CSRL/PickupPlace2-v0``) it returns action 0 (:attr:`RMAXQCore.FINISHED_ACTION`), while
    ``learn`` refuses to act there (the env should have ended the episode).

    :param policy: the policy class or alias (``"TabularPolicy"``), or the env when ``env`` is omitted
    :param env: the environment (gymnasium env, VecEnv with any number of envs, or registered id)
    :param m: visits after which a (state, primitive action) pair is known (5, as in the paper's comparison)
    :param gamma: discount factor, in (0, 1)
    :param r_max: largest one-step reward (default: the hierarchy's ``r_max``)
    :param maxq_hierarchy: a :class:`MaxQHierarchy` (or its ``to_dict()``) overriding the bundled one
    :param state_abstraction: plan each task over its relevant features (``MaxQTask(features=...)``)
        and learn each primitive over the features of the task that executes it, as the CSRL
        paper's R-MAXQ (Dietterich's abstraction); ``False``: every model over full states
    :param tol: value-iteration tolerance before the exact policy-iteration steps
    :param max_sweeps: value-iteration sweeps at most per envelope before policy iteration
    :param allow_callables: accept pickled callables in a ``maxq_hierarchy`` given as a
        description (a dict): unpickling runs code, so only for a trusted source
    :param stats_window_size: episodes averaged for ``rollout/ep_rew_mean``
    :param tensorboard_log: folder for TensorBoard logs (``None``: no logging)
    :param verbose: 0 silent, 1 training figures, 2 debug
    :param seed: seed for the environment and :attr:`rng`
    :param device: accepted for SB3 compatibility; R-MAXQ runs on the CPU
    :param learning_rate: accepted for SB3 and rl-zoo compatibility (rl-zoo passes one); a tabular model has none
    :param _init_setup_model: build the model at construction (SB3's ``load`` passes False)

    The settings (``m``, ``gamma``, ``r_max``, ``state_abstraction``, ``tol``, ``max_sweeps``) are
    one frozen :class:`sb3_csrl.settings.RMAXQSettings`, checked once, where each has its
    default: ``model.settings``, each also read as ``model.<name>``, saved as JSON.
    """

    # saved as ``rmaxq_format_version``; 2: state abstraction (1: full states only), 3: the settings
    # as one JSON object (``rmaxq_settings``; formats 1-2 saved each under its own name, and load as before)
    format_version = 3
    min_format_version = 1
    settings_class: ClassVar[type[RMAXQSettings]] = RMAXQSettings
    settings: RMAXQSettings
    log_prefix = "rmaxq"
    display_name = "R-MAXQ"
    display_article = "an"

    def __init__(
        self,
        policy: str | type[BasePolicy] | GymEnv = "TabularPolicy",
        env: GymEnv | str | None = None,
        m: int = RMAXQSettings.m,
        gamma: float = RMAXQSettings.gamma,
        r_max: float | None = RMAXQSettings.r_max,
        maxq_hierarchy: MaxQHierarchy | dict[str, Any] | None = None,
        state_abstraction: bool = RMAXQSettings.state_abstraction,
        tol: float = RMAXQSettings.tol,
        max_sweeps: int = RMAXQSettings.max_sweeps,
        allow_callables: bool = False,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "cpu",
        learning_rate: float = 0.0,
        _init_setup_model: bool = True,
    ) -> None:
        settings = RMAXQSettings(m=m, gamma=gamma, r_max=r_max, tol=tol, max_sweeps=max_sweeps, state_abstraction=state_abstraction)
        super().__init__(policy, env, settings, stats_window_size, tensorboard_log, verbose, seed, device, learning_rate)
        self._check_env_given(_init_setup_model)
        if isinstance(maxq_hierarchy, dict):
            maxq_hierarchy = MaxQHierarchy.from_dict(maxq_hierarchy, allow_callables=allow_callables)
        if maxq_hierarchy is not None and not isinstance(maxq_hierarchy, MaxQHierarchy):
            raise TypeError(f"maxq_hierarchy must be a sb3_csrl.MaxQHierarchy, got {type(maxq_hierarchy).__name__}")
        if self.env is not None:
            if maxq_hierarchy is None:
                maxq_hierarchy = find_maxq_hierarchy(self.env)
            if maxq_hierarchy is None:
                raise HierarchyError(
                    "the environment carries no MAXQ hierarchy (env.metadata['csrl_maxq_hierarchy']): pass "
                    "RMAXQ(env, maxq_hierarchy=MaxQHierarchy(...)); for gymnasium's Taxi-v4, wrap it with "
                    "csrl_envs.taxi.TaxiFeatures"
                )
        if maxq_hierarchy is not None:
            self._check_spaces(maxq_hierarchy)
            self.maxq_spec = maxq_hierarchy.to_dict()
        resolved = resolve_r_max(settings.r_max, maxq_hierarchy, "RMAXQ", "MaxQHierarchy")
        if resolved != settings.r_max:
            self.settings = dataclasses.replace(settings, r_max=resolved)
        if _init_setup_model:
            self._setup_model()

    def _check_spaces(self, hierarchy: MaxQHierarchy) -> None:
        if not isinstance(self.action_space, spaces.Discrete):
            raise HierarchyError(f"R-MAXQ needs a Discrete action space, got {self.action_space}")
        hierarchy.check_observation_space(self.observation_space)
        hierarchy.check_action_space(self.action_space)

    # -- SB3 hooks -----------------------------------------------------------------------------------

    def _setup_model(self) -> None:
        self._check_settings()
        self.maxq_hierarchy = MaxQHierarchy.from_dict(self.maxq_spec, allow_callables=self._allow_callables)
        self._check_spaces(self.maxq_hierarchy)
        self.set_random_seed(self._env_seed())
        if getattr(self, self._format_key(), self.format_version) < 2:  # saved before state abstraction: its counts are over full states
            self.settings = dataclasses.replace(self.settings, state_abstraction=False)
        s = self.settings
        self.core = RMAXQCore(
            self.maxq_hierarchy, s.m, s.gamma, s.r_max, s.tol, s.max_sweeps, seed=self.seed, state_abstraction=s.state_abstraction,
        )
        self._restore_rng()
        self.policy = self.policy_class(self.observation_space, self.action_space, self.core)

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "maxq_hierarchy", "core"]

    @classmethod
    def _saved_features(cls, raw: dict[str, Any]) -> tuple[dict[str, int], int]:
        spec = raw["maxq_spec"]
        return dict(spec["features"]), len(spec["actions"])
