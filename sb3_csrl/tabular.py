"""Tabular machinery shared by the exact models, R-MAXQ and the SMDP: one state indexer, one solver.

- **The state indexer.** :class:`StateIndex` numbers the values of some of a state's discrete
  features in mixed radix, the last feature fastest: ``np.ravel_multi_index`` over the chosen
  columns, and back by ``np.unravel_index`` (or the strides). It numbers the joint
  state space of an exact model (every feature) and a MAXQ task's abstract states in R-MAXQ
  (its relevant features), and maps between a task's states and a child's (whose features lie
  inside the task's). :func:`mixed_radix` gives the strides, which the compiled kernels and the
  scalar paths use.
- **The solver.** :class:`ChoiceMDP` is a finite (S)MDP as one transition matrix whose rows are
  (state, choice) pairs, ``k`` per state (row ``s * k + j``), and whose columns are the states
  being solved, then states of fixed value (a boundary solved before), then exits worth 0.
  Discounting lives in the entries (``gamma * P(s'|s, a)``, or ``E[gamma^tau]`` for an SMDP's
  multi-step choices; 1 for undiscounted models), and probability missing from a row is the
  episode ending, worth 0. A choice that is not available is a row with reward ``-inf`` and no
  entries. :func:`value_iteration` iterates the Bellman optimality backup, :func:`greedy` picks
  the first choice within a tie margin of the best, :func:`evaluate_policy` solves the linear
  system of a policy exactly, and :func:`policy_iteration` improves it until stable.

Incremental planning, re-solving only the states a model change reaches, is
:func:`sb3_csrl.planning.propagate`'s; this module solves a model it is given (warm-started or
not). It imports nothing of the project, so the environments' exact models can use it.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Union

import numpy as np
import scipy.linalg
import scipy.sparse as sp
from scipy.linalg.lapack import dgetrf, dgetrs
from scipy.sparse.linalg import splu

#: A transition matrix: dense numpy (small models) or scipy.sparse (CSR).
Matrix = Union[np.ndarray, sp.spmatrix, sp.sparray]


# -- the state indexer ---------------------------------------------------------------------


def mixed_radix(nvec: Sequence[int] | np.ndarray, features: Sequence[int] | None = None) -> np.ndarray:
    """Strides ``int64[len(features)]`` that turn the values of ``features`` (default: every
    feature) into one index, the last feature fastest: ``index = values @ strides``."""
    nvec = np.asarray(nvec, dtype=np.int64).reshape(-1)
    radix = nvec if features is None else nvec[list(features)]
    strides = np.ones(len(radix), dtype=np.int64)
    for i in range(len(radix) - 2, -1, -1):
        strides[i] = strides[i + 1] * radix[i + 1]
    return strides


class StateIndex:
    """Flat indices of the values of ``features`` (default: all) of feature vectors whose
    feature ``f`` takes ``nvec[f]`` values: ``np.ravel_multi_index`` of those columns (mixed
    radix, last feature fastest), and back.

    :param nvec: the cardinality of every feature of a full state
    :param features: the features indexed, in order (default: all of them)
    """

    def __init__(self, nvec: Sequence[int] | np.ndarray, features: Sequence[int] | None = None) -> None:
        self.full_nvec = np.asarray(nvec, dtype=np.int64).reshape(-1)
        self.features = tuple(range(len(self.full_nvec))) if features is None else tuple(int(f) for f in features)
        self.nvec = self.full_nvec[list(self.features)]
        """``int64[len(features)]``: the cardinalities of the indexed features (the radix)."""
        self.strides = mixed_radix(self.full_nvec, self.features)
        self.size = int(np.prod(self.nvec, dtype=np.float64))
        """The number of flat indices (as a float product: it may exceed int64 for a full space)."""
        self._radix = tuple(self.nvec.tolist())
        self._columns = list(self.features)
        self._stride_of = dict(zip(self.features, self.strides.tolist()))
        self._child_strides: dict[tuple[int, ...], np.ndarray] = {}

    def index(self, states: np.ndarray) -> np.ndarray:
        """Flat indices ``int64[...]`` of full feature vectors ``[..., n_features]`` (a value out
        of its feature's range raises ``ValueError``)."""
        states = np.asarray(states, dtype=np.int64)
        if not self.features:
            return np.zeros(states.shape[:-1], dtype=np.int64)
        return np.ravel_multi_index(tuple(states[..., f] for f in self._columns), self._radix)

    def index_one(self, state: Sequence[int]) -> int:
        """The flat index of one full feature vector (not range-checked: the scalar fast path)."""
        return sum(int(state[f]) * st for f, st in self._stride_of.items())

    def values(self, flat: np.ndarray) -> np.ndarray:
        """The indexed features' values ``int64[..., len(features)]`` of flat indices
        ``int[...]`` (an index out of range raises ``ValueError``)."""
        flat = np.asarray(flat, dtype=np.int64)
        if not self.features:
            return np.zeros((*flat.shape, 0), dtype=np.int64)
        return np.stack(np.unravel_index(flat, self._radix), axis=-1).astype(np.int64, copy=False)

    def embed(self, flat: np.ndarray) -> np.ndarray:
        """Full feature vectors ``int64[N, n_features]`` of flat indices ``int[N]``, 0 in the
        features not indexed (by the strides, not range-checked: faster than :meth:`values` on
        the small batches planning asks)."""
        flat = np.asarray(flat, dtype=np.int64).reshape(-1)
        out = np.zeros((flat.shape[0], len(self.full_nvec)), dtype=np.int64)
        out[:, self._columns] = (flat[:, None] // self.strides) % self.nvec
        return out

    def _strides_in(self, child: StateIndex) -> np.ndarray:
        """These strides of the child's features (kept per child feature set)."""
        mine = self._child_strides.get(child.features)
        if mine is None:
            mine = self._child_strides[child.features] = np.array([self._stride_of[f] for f in child.features], dtype=np.int64)
        return mine

    def child_index(self, child: StateIndex, flat: np.ndarray) -> np.ndarray:
        """The flat indices in ``child`` (whose features are a subset of these) of these states:
        each child feature's value read off by these strides, then indexed by the child's."""
        flat = np.asarray(flat, dtype=np.int64).reshape(-1)
        return ((flat[:, None] // self._strides_in(child)) % child.nvec) @ child.strides

    def lift(self, child: StateIndex, flat: np.ndarray, child_flat: np.ndarray) -> np.ndarray:
        """These states ``flat`` with the child's features set to those of ``child_flat`` (the
        features outside the child's keep their values)."""
        flat = np.asarray(flat, dtype=np.int64)
        mine = self._strides_in(child)
        old = ((flat[:, None] // mine) % child.nvec) @ mine
        new = ((np.asarray(child_flat, dtype=np.int64)[:, None] // child.strides) % child.nvec) @ mine
        return flat - old + new


# -- the solver ----------------------------------------------------------------------------


def transition_matrix(
    rows: np.ndarray, cols: np.ndarray, weights: np.ndarray, shape: tuple[int, int], dense: bool = False
) -> Matrix:
    """The ``[R, C]`` matrix with ``weights`` summed at ``(rows, cols)``: dense numpy or CSR."""
    if dense:
        out = np.zeros(shape)
        np.add.at(out, (rows, cols), weights)
        return out
    return sp.csr_matrix((weights, (rows, cols)), shape=shape)


def deterministic_matrix(next_state: np.ndarray, ends: np.ndarray, discount: float = 1.0) -> sp.csr_matrix:
    """The CSR matrix ``[S * A, S]`` of a deterministic model: row ``s * A + a`` has
    ``discount`` at ``next_state[s, a]``, and nothing where ``ends[s, a]`` (the episode ends)."""
    n_states, n_actions = next_state.shape
    rows = np.flatnonzero(~np.asarray(ends, dtype=bool).reshape(-1))
    cols = np.asarray(next_state, dtype=np.int64).reshape(-1)[rows]
    return sp.csr_matrix((np.full(rows.size, float(discount)), (rows, cols)), shape=(n_states * n_actions, n_states))


@dataclass(frozen=True)
class ChoiceMDP:
    """A finite (S)MDP over ``n`` states with ``k`` choices each, as (state, choice) rows.

    Row ``s * k + j`` is choice ``j`` in state ``s``: ``Q(s, j) = reward[s * k + j] +
    transition[s * k + j] @ [V, fixed]``. Columns ``0..n-1`` are the states solved; the next
    ``len(fixed)`` columns are states of fixed value; any further columns are exits, worth 0
    (their entries matter only to exit distributions, see :func:`evaluate_policy`). A state with
    fewer choices than ``k`` (an SMDP state where not every child applies) pads its rows with
    ``-inf`` rewards and no entries. Build it with :func:`choice_mdp`.
    """

    reward: np.ndarray
    """``float64[n * k]``: the expected reward of each row (``-inf``: the choice is not available)."""
    transition: Matrix
    """``[n * k, C]``: discounted probabilities (``gamma * P``, ``E[gamma^tau]`` over durations)."""
    n_choices: int
    """``k``."""
    fixed: np.ndarray = field(default_factory=lambda: np.zeros(0))
    """``float64[n_fixed]``: the values of columns ``n .. n + n_fixed - 1``."""
    valued: Matrix | None = None
    """The columns of :attr:`transition` that carry a value (``[:, :n + n_fixed]``), when there
    are exit columns: :func:`choice_mdp` makes it once."""

    @property
    def n_states(self) -> int:
        """``n``: the number of states solved."""
        return int(self.reward.shape[0]) // self.n_choices

    @property
    def is_dense(self) -> bool:
        """Whether :attr:`transition` is a dense numpy array."""
        return isinstance(self.transition, np.ndarray)

    def with_values(self, reward: np.ndarray, fixed: np.ndarray | None = None) -> ChoiceMDP:
        """The same transitions with other rewards (and fixed values), e.g. a task's real
        rewards beside the pseudo-rewarded ones its policy is chosen on."""
        reward = np.asarray(reward, dtype=np.float64).reshape(-1)
        return replace(self, reward=reward, fixed=self.fixed if fixed is None else np.asarray(fixed, dtype=np.float64))


def choice_mdp(reward: np.ndarray, transition: Matrix, n_choices: int, fixed: np.ndarray | None = None) -> ChoiceMDP:
    """A :class:`ChoiceMDP`; exit columns (past the states solved and the fixed ones) are cut
    from the matrix the backups use once, here."""
    reward = np.asarray(reward, dtype=np.float64).reshape(-1)
    fixed = np.zeros(0) if fixed is None else np.asarray(fixed, dtype=np.float64).reshape(-1)
    n = reward.shape[0] // n_choices
    if reward.shape[0] != n * n_choices or transition.shape[0] != reward.shape[0]:
        raise ValueError(f"{reward.shape[0]} rewards and {transition.shape[0]} transition rows for {n_choices} choices per state")
    width = n + fixed.shape[0]
    if transition.shape[1] < width:
        raise ValueError(
            f"the transition matrix has {transition.shape[1]} columns, fewer than {n} states and {fixed.shape[0]} fixed values"
        )
    valued = transition
    if transition.shape[1] > width:
        valued = transition[:, :width] if isinstance(transition, np.ndarray) else sp.csr_matrix(transition)[:, :width].tocsr()
    return ChoiceMDP(reward, transition, int(n_choices), fixed, valued)


def q_values(mdp: ChoiceMDP, values: np.ndarray) -> np.ndarray:
    """The one-step backup ``float64[n, k]``: ``reward + transition @ [values, fixed]``."""
    extended = np.concatenate([values, mdp.fixed]) if mdp.fixed.size else values
    valued = mdp.transition if mdp.valued is None else mdp.valued
    return (mdp.reward + valued @ extended).reshape(mdp.n_states, mdp.n_choices)


def _best(q: np.ndarray) -> np.ndarray:
    """``q.max(axis=1)``; on many states with few choices by a loop over the choices (numpy's
    reduction over short rows is slow there), the same maxima."""
    n, k = q.shape
    if n < 1024 or k > 16:
        return q.max(axis=1)
    best = q[:, 0].copy()
    for j in range(1, k):
        np.maximum(best, q[:, j], out=best)
    return best


def value_iteration(
    mdp: ChoiceMDP, values: np.ndarray | None = None, tol: float | None = 0.0, max_sweeps: int | None = None
) -> tuple[np.ndarray, int]:
    """Bellman optimality sweeps ``V <- max_j Q(., j)`` from ``values`` (default 0) until the
    largest change is at most ``tol`` (``tol=0``: an exact fixed point, by equality, so
    infinite values may stay; ``None``: never, run ``max_sweeps``) or ``max_sweeps`` sweeps
    (``None``: no limit). Returns the last sweep's values and the number of sweeps.

    A caller stopping on a strict ``change < tol`` passes ``np.nextafter(tol, 0)``.
    """
    if tol is None and max_sweeps is None:
        raise ValueError("value_iteration needs a tolerance or a number of sweeps")
    n = mdp.n_states
    extended = np.concatenate([np.zeros(n) if values is None else np.asarray(values, dtype=np.float64), mdp.fixed])
    valued = mdp.transition if mdp.valued is None else mdp.valued
    reward, k = mdp.reward, mdp.n_choices
    current = extended[:n].copy()
    sweeps = 0
    while max_sweeps is None or sweeps < max_sweeps:
        extended[:n] = current
        q = valued @ extended
        q += reward  # in place: the same sums as reward + q
        new = _best(q.reshape(n, k))
        sweeps += 1
        if tol is None:
            current = new
            continue
        done = np.array_equal(new, current) if tol == 0 else float(abs(new - current).max()) <= tol  # methods: no numpy wrapper a sweep
        current = new
        if done:
            break
    return current, sweeps


def solve_one_state(
    c: list[float], stay: list[float], value: float, tol: float | None, max_sweeps: int | None, improve_rtol: float, tie: float
) -> tuple[int, float, int, int]:
    """:func:`value_iteration` from ``value``, then :func:`policy_iteration` and :func:`greedy`,
    of a :class:`ChoiceMDP` of one state, on Python floats (``Q_j = c[j] + stay[j] * V``: the
    choice's reward and fixed columns' values, and its discounted probability of staying; ``-inf``
    where not available; every ``stay < 1``). Returns the policy (a choice), its exact value, and
    the sweeps and evaluations, as the array functions count them."""
    k = len(c)

    def backup(v: float) -> list[float]:
        return [c[j] + stay[j] * v for j in range(k)]

    def first_best(q: list[float]) -> int:
        return q.index(max(q))

    sweeps = 0
    while max_sweeps is None or sweeps < max_sweeps:
        new = max(backup(value))
        sweeps += 1
        done = tol is not None and (new == value if tol == 0 else abs(new - value) <= tol)
        value = new
        if done:
            break
    policy, iterations = first_best(backup(value)), 0
    for _ in range(20):  # policy_iteration's limit for one state, 10 n + 10
        exact = c[policy] / (1.0 - stay[policy])
        q = backup(exact)
        iterations += 1
        current = q[policy]
        if not max(q) > current + improve_rtol * (1.0 + abs(current)):
            break
        policy = first_best(q)
    best = max(q)
    final = next(j for j in range(k) if q[j] >= (best if tie == 0 else best - tie * (1.0 + abs(best))))  # greedy: the first tied
    if final != policy:
        policy, exact = final, c[final] / (1.0 - stay[final])
    return policy, exact, sweeps, iterations


def tied(q: np.ndarray, tie: float = 0.0, relative: bool = True) -> np.ndarray:
    """``bool[n, k]``: the choices within ``tie * (1 + |best|)`` (``relative``) or ``tie`` of
    each state's best ``Q``."""
    best = q.max(axis=1)
    if tie == 0:  # exactly the best (also where every choice is -inf)
        return q >= best[:, None]
    margin = tie * (1.0 + np.abs(best)) if relative else tie
    return q >= (best - margin)[:, None]


def greedy(q: np.ndarray, tie: float = 0.0, relative: bool = True) -> np.ndarray:
    """The first of the :func:`tied` choices ``int64[n]`` of each state (``tie=0``: ``argmax``,
    ties to the lowest choice)."""
    return np.argmax(tied(q, tie, relative), axis=1)


@dataclass
class PolicyValues:
    """What :func:`evaluate_policy` found: the values, the policy's rows of the matrix and the
    factorized solver of ``(I - P_pi^NN) x = b`` (for further right-hand sides: exit distributions)."""

    values: np.ndarray
    """``float64[n]``: ``V^pi``."""
    rows: Matrix
    """``[n, C]``: the policy's rows of the transition matrix (every column, exits too)."""
    solve: Callable[[np.ndarray], np.ndarray]


def _dense_solver(a: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
    """``x = solve(b)`` of ``a x = b`` by LAPACK's LU (``dgetrf``, ``dgetrs``): what
    ``scipy.linalg.lu_factor`` and ``lu_solve`` call, without their per-call wrapping (batches,
    checks), which cost ten times the solve of the small systems R-MAXQ solves by the thousand.
    A singular or empty ``a`` goes through scipy's functions, their warning included."""
    lu, piv, info = dgetrf(a) if a.size else (None, None, -1)
    if info != 0:
        factors = scipy.linalg.lu_factor(a, check_finite=False)
        return lambda rhs: scipy.linalg.lu_solve(factors, rhs, check_finite=False)

    def solve(rhs: np.ndarray) -> np.ndarray:
        return dgetrs(lu, piv, rhs)[0]

    return solve


def evaluate_policy(mdp: ChoiceMDP, policy: np.ndarray) -> PolicyValues:
    """Exact values of a deterministic ``policy`` ``int[n]`` (a choice per state) by one LU
    solve of ``(I - P_pi^NN) V = R_pi + P_pi^NF V_F`` (``F``: the fixed columns): dense LAPACK
    for a dense matrix, SuperLU for a sparse one."""
    n, nf = mdp.n_states, mdp.fixed.shape[0]
    chosen = np.arange(n) * mdp.n_choices + np.asarray(policy, dtype=np.int64)
    rows = mdp.transition[chosen]
    b = mdp.reward[chosen] + (rows[:, n : n + nf] @ mdp.fixed if nf else 0.0)
    if mdp.is_dense:
        solve = _dense_solver(np.eye(n) - rows[:, :n])

    else:
        solve = splu((sp.identity(n, format="csc") - rows[:, :n]).tocsc()).solve
    return PolicyValues(solve(np.asarray(b, dtype=np.float64)), rows, solve)


def policy_iteration(
    mdp: ChoiceMDP, policy: np.ndarray, improve_rtol: float = 0.0, max_iterations: int | None = None
) -> tuple[np.ndarray, PolicyValues, np.ndarray, int]:
    """Howard's policy iteration from ``policy``: evaluate exactly, then switch a state to its
    (first) best choice only where that beats the current one by more than
    ``improve_rtol * (1 + |Q|)``, until no state switches (or ``max_iterations``, default
    ``10 n + 10``). Returns the policy, its :class:`PolicyValues`, the ``Q`` of its values and
    the number of evaluations."""
    n = mdp.n_states
    rows = np.arange(n)
    limit = 10 * n + 10 if max_iterations is None else max_iterations
    evaluation: Any = None
    q = np.zeros((n, mdp.n_choices))
    iterations = 0
    for _ in range(limit):
        evaluation = evaluate_policy(mdp, policy)
        q = q_values(mdp, evaluation.values)
        iterations += 1
        best = q.max(axis=1)
        current = q[rows, policy]
        better = best > current + improve_rtol * (1.0 + np.abs(current))
        if not better.any():
            break
        policy = np.where(better, q.argmax(axis=1), policy)
    return policy, evaluation, q, iterations
