"""Parent learning (beyond the paper): which of Theorem 1's candidate parents a component needs.

Theorem 1 gives, for component ``C_k`` under action ``a``, a parent set ``P = Par(C_k, a)``
that is safe (the next value of ``C_k`` depends on nothing outside it) but often larger
than the true DBN's: on pickup and place the object's landmark under a move gets all of
Get's features (robot, object, held) while it depends on the landmark alone, so CSRL must
see 23,200 parent-action pairs where the true DBN has 3,904. The paper leaves "automated
feature learning and feature selection" to future work; this module learns, for each
factor ``(C_k, a)``, the smallest subset ``S`` of ``P`` that predicts the next value, keeping
R-MAX's rule that a prediction is used only once it is known.

**Hypotheses.** Every proper subset ``S`` of ``P`` (the smallest first, at most
``max_subsets``) is a candidate. Each keeps its own counts over the values of ``S`` (a
:class:`sb3_csrl.model.TransitionCounts` pooling every sample of the factor), so a bucket of
``S`` is known after ``m`` samples from any of the ``|D(P \\ S)|`` parent values it pools.

**The agreement test.** Evidence for ``S`` comes in *checks*: two samples of the factor from
*different* values of ``P`` that fall in the same bucket of ``S``, each sample used in at most
one check (a bucket keeps one unused reference sample; the next sample from another value
of ``P`` is checked against it and both are spent). A check agrees when the two next values
are equal. ``S`` is *accepted* once every feature it leaves out has differed between the
two samples of ``N = ceil(ln(n / error_rate) / tolerance)`` agreeing checks (``n``
candidates of the factor), and *refuted*, with every subset of it, by a single
disagreeing check, for good and also after it was accepted. A feature that never varied
in the data (the fridge is always closed when the agent turns the stove off) is never
left out: the data say nothing about it.

**The guarantee.** Say a true parent ``f`` is *detectable* when two samples that differ in
``f`` come from next-value distributions at total variation at least ``tolerance``.
Independent draws from ``p`` and ``q`` agree with probability at most
``sum(min(p, q)) = 1 - TV(p, q)`` (the coupling inequality), so a subset without a
detectable ``f`` passes its ``N`` checks that vary ``f`` with probability at most
``(1 - tolerance) ** N <= error_rate / n``: per factor, a subset that leaves out a
detectable true parent is ever accepted with probability at most ``error_rate`` (a union
bound over the candidates). One agreeing sample never accepts anything; a stochastic
component, whose checks disagree by chance, keeps its Theorem-1 parents unless it is nearly
deterministic; and a subset that is wrong only where the agent has not been mispredicts
where it then goes, where its checks disagree and refute it (R-MAX's explore-or-exploit
argument).

**The model read.** Planning and simulation read, per factor, the counts of the accepted
subset with the fewest values (:class:`FactorSource`), or of ``P`` while none is: a bucket pools at least
the samples of every parent value in it, so every pair known under ``P`` stays known.

**Sample bound.** Plain CSRL needs ``m`` samples at each of the ``|D(P)|`` parent values the
agent must know. With the true parents ``T`` accepted, ``m`` per value of ``T`` suffice, after at least
``2 N`` samples that feed the test (pickup and place: ``N = 50`` for a factor with three
candidate features, at the defaults ``error_rate=0.05``, ``tolerance=0.1``; more when the
left-out features rarely differ between the samples of a check). The test runs on
the samples exploration makes anyway; until a subset is accepted the agent is exactly as
optimistic as plain CSRL.

**Relation to the literature.** SLF-R-MAX (Strehl, Diuk & Littman, AAAI 2007) and Met-R-MAX
(Diuk, Li & Leffler, ICML 2009: the adaptive k-meteorologists) learn parents among all
features under a known bound ``K`` on the in-degree; their sample bounds grow with the
number of candidate parent sets of size ``K``, and a prediction needs every such set known.
LSE-R-MAX (Chakraborty & Stone, ICML 2011) drops the bound by testing parent sets of growing
order. Here Theorem 1 already gives a superset that is always right, which is what makes
the simpler test possible: a subset is an optional shortcut that is refuted by one
contradiction, and the Theorem-1 set is never given up.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from sb3_csrl.tabular import mixed_radix

AGREEMENT = "agreement"
METHODS = (AGREEMENT,)
TESTING, ACCEPTED, REFUTED = 0, 1, 2


@dataclass(frozen=True)
class ParentLearning:
    """Settings of parent learning (see the module docstring).

    :param method: ``"agreement"``, the only method so far
    :param error_rate: per factor, the probability of ever accepting a subset that leaves
        out a detectable true parent (see the module docstring)
    :param tolerance: the total variation at which a true parent counts as detectable: each
        left-out feature must differ in ``N = ceil(ln(n / error_rate) / tolerance)`` agreeing checks
    :param max_subsets: candidate subsets per factor at most (the smallest first)
    """

    method: str = AGREEMENT
    error_rate: float = 0.05
    tolerance: float = 0.1
    max_subsets: int = 64

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"parent_learning must be one of {list(METHODS)} (or True / None), got {self.method!r}")
        for name in ("error_rate", "tolerance"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.0 < value < 1.0:
                raise ValueError(f"parent_learning_kwargs[{name!r}] must be a probability in (0, 1), got {value!r}")
        if isinstance(self.max_subsets, bool) or not isinstance(self.max_subsets, (int, np.integer)) or self.max_subsets < 1:
            raise ValueError(f"parent_learning_kwargs['max_subsets'] must be a positive integer, got {self.max_subsets!r}")

    @classmethod
    def resolve(cls, parent_learning: bool | str | None, kwargs: Mapping[str, Any] | None = None) -> ParentLearning | None:
        """The settings for ``CSRL(parent_learning=..., parent_learning_kwargs=...)``: ``None``
        or ``False`` is off, ``True`` the recommended method, a string names one (settings
        already resolved pass through)."""
        if isinstance(parent_learning, ParentLearning) and not kwargs:
            return parent_learning
        if parent_learning is None or parent_learning is False:
            if kwargs:
                raise ValueError("parent_learning_kwargs were given but parent_learning is off: pass parent_learning=True")
            return None
        if parent_learning is True:
            parent_learning = AGREEMENT
        if not isinstance(parent_learning, str):
            raise TypeError(f"parent_learning must be None, a bool or one of {list(METHODS)}, got {parent_learning!r}")
        kwargs = dict(kwargs or {})
        unknown = sorted(set(kwargs) - {"error_rate", "tolerance", "max_subsets"})
        if unknown:
            raise ValueError(f"unknown parent_learning_kwargs {unknown}; known: ['error_rate', 'max_subsets', 'tolerance']")
        return cls(parent_learning, **kwargs)

    def checks_needed(self, n_subsets: int) -> int:
        """Agreeing checks that accept a subset: ``ceil(ln(n / error_rate) / tolerance)``."""
        return max(2, math.ceil(math.log(max(1, n_subsets) / self.error_rate) / self.tolerance))


class FactorSource(NamedTuple):
    """What planning and simulation read for one factor: the count table in use, over the
    features ``features`` (the accepted subset, or all of Theorem 1's candidates)."""

    table: Any  # sb3_csrl.model.TransitionCounts
    features: tuple[int, ...]
    candidate_strides: np.ndarray  # [len(features)] stride of each feature in the candidates' value
    strides: np.ndarray  # [len(features)] its stride in the value over ``features``
    radix: np.ndarray  # [len(features)] its number of values
    identity: bool  # features are all the candidates: values pass through

    def project(self, candidate_values: np.ndarray) -> np.ndarray:
        """Values over ``features`` of values over the candidates (vectorized)."""
        if self.identity:
            return candidate_values
        out = np.zeros(np.shape(candidate_values), dtype=np.int64)
        for pst, st, n in zip(self.candidate_strides.tolist(), self.strides.tolist(), self.radix.tolist()):
            out += (candidate_values // pst) % n * st
        return out


def factor_source(table: Any, candidates: Sequence[int], features: Sequence[int], nvec: np.ndarray) -> FactorSource:
    """The :class:`FactorSource` reading ``table`` over ``features``, a subset of ``candidates``."""
    candidates, features = tuple(candidates), tuple(features)
    cstride = dict(zip(candidates, mixed_radix(nvec, candidates).tolist()))
    return FactorSource(
        table, features,
        np.array([cstride[f] for f in features], dtype=np.int64),
        mixed_radix(nvec, features),
        np.array([nvec[f] for f in features], dtype=np.int64),
        features == candidates,
    )


class SubsetTest:
    """One candidate subset ``S`` of a factor: its counts and its agreement test."""

    __slots__ = ("features", "digits", "dropped", "counts", "reference", "agreements", "varied", "status")

    def __init__(self, features: tuple[int, ...], digits: tuple[tuple[int, int], ...], dropped: tuple[tuple[int, int], ...], counts: Any) -> None:
        self.features = features
        self.digits = digits  # (feature, stride): a state's bucket of S
        self.dropped = dropped  # (stride in the candidates' value, number of values) of each feature S leaves out
        self.counts = counts  # TransitionCounts over the values of S
        self.reference: dict[int, tuple[int, int]] = {}  # bucket -> (candidates' value, next value), unused
        self.agreements = 0
        self.varied = [0] * len(dropped)  # agreeing checks in which each left-out feature differed
        self.status = TESTING


class FactorParents:
    """Parent learning for one factor ``(C_k, a)``: its candidate subsets and the one in use."""

    def __init__(self, candidates: Sequence[int], nvec: np.ndarray, settings: ParentLearning, make_counts: Callable[[int], Any]) -> None:
        self.candidates = tuple(candidates)
        self.nvec = nvec
        subsets = [s for size in range(len(self.candidates)) for s in itertools.combinations(self.candidates, size)]
        subsets = subsets[: settings.max_subsets]
        self.required = settings.checks_needed(len(subsets))
        cstride = dict(zip(self.candidates, mixed_radix(nvec, self.candidates).tolist()))
        self.tests = [
            SubsetTest(
                s, tuple(zip(s, mixed_radix(nvec, s).tolist())),
                tuple((cstride[f], int(nvec[f])) for f in self.candidates if f not in s),
                make_counts(int(np.prod([nvec[f] for f in s], dtype=np.int64))),
            )
            for s in subsets
        ]
        self._live = list(self.tests)  # not refuted: still counted and checked
        self.selected: SubsetTest | None = None

    def observe(self, state: Sequence[int], parent: int, value: int) -> tuple[bool, bool, int]:
        """Count one sample (``parent``: the candidates' value, ``value``: the next value) in
        every live subset and run its check. Returns (the subset in use changed, the row in use
        changed, that row's bucket); with no subset in use the caller reads the candidates' table."""
        replaced = False
        row_changed, bucket = False, -1
        for test in self._live:
            if test.status == REFUTED:
                continue  # refuted earlier in this loop, with a superset
            b = 0
            for f, stride in test.digits:
                b += state[f] * stride
            changed = test.counts.add(b, value)
            if test is self.selected:
                row_changed, bucket = changed, b
            ref = test.reference.get(b)
            if ref is None:
                test.reference[b] = (parent, value)
            elif ref[0] != parent:  # a check: two unused samples from different candidate values
                del test.reference[b]
                if ref[1] == value:
                    test.agreements += 1
                    if test.status == TESTING and self._varied_enough(test, ref[0], parent):
                        test.status = ACCEPTED
                        replaced = True
                else:
                    replaced |= self._refute(test)
        if any(t.status == REFUTED for t in self._live):
            self._live = [t for t in self._live if t.status != REFUTED]
        if replaced:
            best = self._best()
            if best is not self.selected:
                self.selected = best
                return True, False, -1
        return False, row_changed, bucket

    def _varied_enough(self, test: SubsetTest, first: int, second: int) -> bool:
        """Count the left-out features in which two agreeing samples' candidate values differ;
        True once every one of them differed in ``required`` agreeing checks."""
        enough = True
        varied = test.varied
        for i, (stride, n) in enumerate(test.dropped):
            if first // stride % n != second // stride % n:
                varied[i] += 1
            enough &= varied[i] >= self.required
        return enough

    def _refute(self, test: SubsetTest) -> bool:
        """Refute ``test`` and every subset of it (they pool the same contradicting samples);
        True if one of them was accepted."""
        features = set(test.features)
        was_accepted = False
        for other in self._live:
            if other.status != REFUTED and set(other.features) <= features:
                was_accepted |= other.status == ACCEPTED
                other.status = REFUTED
                other.reference.clear()
        return was_accepted

    def _best(self) -> SubsetTest | None:
        """The accepted subset with the fewest values to learn (then the fewest features), if any."""
        accepted = [t for t in self.tests if t.status == ACCEPTED]
        return min(accepted, key=lambda t: t.counts.domain) if accepted else None

    @property
    def features(self) -> tuple[int, ...]:
        """The parent features in use: the accepted subset, else every candidate."""
        return self.candidates if self.selected is None else self.selected.features

    @property
    def testing(self) -> int:
        """Candidate subsets still under test (neither accepted nor refuted)."""
        return sum(t.status == TESTING for t in self._live)

    # -- persistence ---------------------------------------------------------------------------

    def state_dict(self) -> dict[str, np.ndarray]:
        """The tests' status, agreements, unused references and counts as named arrays."""
        out = {
            "status": np.array([t.status for t in self.tests], dtype=np.int64),
            "agreements": np.array([t.agreements for t in self.tests], dtype=np.int64),
        }
        for i, t in enumerate(self.tests):
            out[f"{i}.varied"] = np.array(t.varied, dtype=np.int64)
            out[f"{i}.reference"] = np.array([[b, p, v] for b, (p, v) in t.reference.items()], dtype=np.int64).reshape(-1, 3)
            for name, arr in t.counts.state_dict().items():
                out[f"{i}.{name}"] = arr
        return out

    def _per_test(self, state: Mapping[str, np.ndarray]) -> list[dict[str, np.ndarray]]:
        """A saved state's entries ``"i.<name>"`` per subset test ``i``, by name (one pass)."""
        status = np.asarray(state["status"])
        if len(status) != len(self.tests):
            raise ValueError(f"saved parent learning has {len(status)} candidate subsets for {self.candidates}, expected {len(self.tests)}")
        per_test: dict[str, dict[str, np.ndarray]] = {}
        for key, value in state.items():
            test, _, name = key.partition(".")
            if name:
                per_test.setdefault(test, {})[name] = value
        entries = [dict(per_test.get(str(i), {})) for i in range(len(self.tests))]
        for i, mine in enumerate(entries):
            for own in ("reference", "varied"):
                if own not in mine:
                    raise KeyError(f"{i}.{own}")
        return entries

    def check_state(self, state: Mapping[str, np.ndarray]) -> None:
        """Refuse a saved state no learner could have made, before any of it is used: the
        number of subsets, and each subset's counts (named ``i.<entry>``)."""
        if "agreements" not in state:
            raise KeyError("agreements")
        for i, (t, mine) in enumerate(zip(self.tests, self._per_test(state))):
            try:
                t.counts.check_state({k: v for k, v in mine.items() if k not in ("reference", "varied")})
            except (ValueError, KeyError) as e:
                raise ValueError(f"{i}.{str(e).strip(chr(39))}") from None

    def copy_tests(self, other: FactorParents) -> None:
        """Take the tests of the same factor of another model (their counts are copied with
        the model's other tables: :meth:`sb3_csrl.model.FactoredModel.copy_counts`)."""
        for t, theirs in zip(self.tests, other.tests):
            t.status, t.agreements = theirs.status, theirs.agreements
            t.reference, t.varied = dict(theirs.reference), list(theirs.varied)
        self._live = [t for t in self.tests if t.status != REFUTED]
        self.selected = self._best()

    def load_state_dict(self, state: Mapping[str, np.ndarray], checked: bool = False) -> None:
        """Restore :meth:`state_dict` (the factor must have the same candidates and settings;
        ``checked``: the caller checked it, :meth:`check_state`, or it is a live model's own)."""
        if not checked:
            self.check_state(state)
        status, agreements = np.asarray(state["status"]), np.asarray(state["agreements"])
        for i, (t, entries) in enumerate(zip(self.tests, self._per_test(state))):
            t.status, t.agreements = int(status[i]), int(agreements[i])
            t.reference = {int(b): (int(p), int(v)) for b, p, v in np.asarray(entries.pop("reference")).reshape(-1, 3).tolist()}
            t.varied = [int(v) for v in np.asarray(entries.pop("varied")).tolist()]
            t.counts.load_state_dict(entries, checked=True)
        self._live = [t for t in self.tests if t.status != REFUTED]
        self.selected = self._best()
