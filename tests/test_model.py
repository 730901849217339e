"""Tests of sb3_csrl.model: the counts, the factored model and Theorem 1's node models.

The expected node models are built independently: a random *true* factored MDP whose
component factors depend only on Par(C_k, a) (so the hierarchy is a safe abstraction),
sampled transitions tallied by the test itself, and the product of the factors computed
here in plain Python over the node's features.
"""

from __future__ import annotations

import itertools
from collections import Counter
from fractions import Fraction

import numpy as np
import pytest

import sb3_csrl.counts as counts_mod
from sb3_csrl.hierarchy import Fragment, Hierarchy, Task
from sb3_csrl.model import FactoredModel, NodeModel, RewardCounts, TransitionCounts

GAMMA = 0.9
R_MAX = 1.0
V_MAX = R_MAX / (1.0 - GAMMA)

# --------------------------------------------------------------------------------------
# TransitionCounts and RewardCounts
# --------------------------------------------------------------------------------------


@pytest.fixture(params=["dense", "sorted"])
def index_mode(request, monkeypatch):
    if request.param == "sorted":
        monkeypatch.setattr(counts_mod, "DENSE_INDEX_LIMIT", 4)
    return request.param


def check_mode(table, mode):
    if mode == "dense":
        assert table.dense is not None
    else:
        assert table.dense is None


def distribution(table: TransitionCounts, parent: int) -> dict[int, float]:
    row = int(table.lookup(np.array([parent], dtype=np.int64))[0])
    out: dict[int, float] = {}
    for v, p in zip(table.values[row].tolist(), table.probs[row].tolist()):
        if p > 0:
            out[v] = out.get(v, 0.0) + p
    return out


def is_known(table, parent: int) -> bool:
    return bool(table.known[table.lookup(np.array([parent], dtype=np.int64))[0]])


def test_transition_counts_threshold(index_mode):
    t = TransitionCounts(3, 10)
    check_mode(t, index_mode)
    assert not is_known(t, 4) and distribution(t, 4) == {}
    assert t.add(4, 2) is False
    assert t.add(4, 2) is False
    assert not is_known(t, 4)
    row = int(t.lookup(np.array([4]))[0])
    assert row > 0
    assert np.all(t.probs[row] == 0.0)
    assert t.n_known == 0
    assert t.add(4, 5) is True  # reaches m: known, empirical distribution
    assert is_known(t, 4)
    assert distribution(t, 4) == pytest.approx({2: 2 / 3, 5: 1 / 3})
    assert t.n_known == 1
    assert t.add(4, 5) is True  # a known stochastic row moves with every count
    assert distribution(t, 4) == pytest.approx({2: 0.5, 5: 0.5})
    assert t.add(4, 7) is True  # a new next value in a known row
    assert distribution(t, 4) == pytest.approx({2: 0.4, 5: 0.4, 7: 0.2})
    # other parents untouched
    assert not is_known(t, 3) and distribution(t, 3) == {}
    assert t.n_known == 1


def test_transition_counts_deterministic_row(index_mode):
    t = TransitionCounts(2, 10)
    check_mode(t, index_mode)
    assert t.add(9, 1) is False
    assert t.add(9, 1) is True  # becomes known
    assert distribution(t, 9) == {1: 1.0}
    for _ in range(3):
        assert t.add(9, 1) is False  # repeated identical outcome of a deterministic row
    assert distribution(t, 9) == {1: 1.0}
    assert t.add(9, 0) is True  # a new value: the row becomes stochastic
    assert distribution(t, 9) == pytest.approx({1: 5 / 6, 0: 1 / 6})
    assert t.add(9, 1) is True  # no longer deterministic: every count moves it


def test_transition_counts_m1(index_mode):
    t = TransitionCounts(1, 10)
    check_mode(t, index_mode)
    assert t.add(0, 3) is True
    assert distribution(t, 0) == {3: 1.0}
    assert t.add(0, 3) is False
    assert t.add(0, 4) is True


def _reference_transition(rows: dict, m: int, parent: int, value: int) -> bool:
    """Reference: did the known model (None below m, else exact fractions) change?"""
    counts = rows.setdefault(parent, Counter())

    def known_model():
        total = sum(counts.values())
        return None if total < m else {v: Fraction(c, total) for v, c in counts.items()}

    before = known_model()
    counts[value] += 1
    return known_model() != before


@pytest.mark.parametrize("m", [1, 2, 4])
def test_transition_counts_against_reference(index_mode, m):
    rng = np.random.default_rng(m)
    domain = 40
    t = TransitionCounts(m, domain)
    check_mode(t, index_mode)
    ref: dict[int, Counter] = {}
    parents = rng.integers(0, domain, size=600)  # > 16 rows: the row arrays grow
    for i, parent in enumerate(parents.tolist()):
        # some parents deterministic, the others with 1-5 possible next values
        value = parent % 3 if parent % 4 == 0 else int(rng.integers(0, 1 + parent % 5))
        assert t.add(parent, value) == _reference_transition(ref, m, parent, value), i
    assert len(t) == len(ref)
    for parent in range(domain):
        counts = ref.get(parent, Counter())
        total = sum(counts.values())
        assert is_known(t, parent) == (total >= m)
        want = {v: c / total for v, c in counts.items()} if total >= m else {}
        assert distribution(t, parent) == pytest.approx(want)
    assert t.n_known == sum(1 for c in ref.values() if sum(c.values()) >= m)


def _same_lookups(a: TransitionCounts, b: TransitionCounts, domain: int) -> None:
    keys = np.arange(domain, dtype=np.int64)
    ra, rb = a.lookup(keys), b.lookup(keys)
    np.testing.assert_array_equal(ra, rb)
    np.testing.assert_array_equal(a.known[ra], b.known[rb])
    np.testing.assert_array_equal(a.total[ra], b.total[rb])
    w = max(a.values.shape[1], b.values.shape[1])

    def padded(x):
        return np.pad(x, ((0, 0), (0, w - x.shape[1])))

    np.testing.assert_array_equal(padded(a.values[ra]), padded(b.values[rb]))
    np.testing.assert_array_equal(padded(a.counts[ra]), padded(b.counts[rb]))
    np.testing.assert_allclose(padded(a.probs[ra]), padded(b.probs[rb]), rtol=0, atol=1e-15)
    assert a.n_known == b.n_known
    assert len(a) == len(b)


def test_transition_counts_state_dict_round_trip(index_mode):
    rng = np.random.default_rng(7)
    domain, m = 50, 3
    t = TransitionCounts(m, domain)
    for parent in rng.integers(0, domain, size=400).tolist():
        t.add(parent, int(rng.integers(0, 1 + parent % 4)))
    state = t.state_dict()
    assert set(state) == {"parents", "total", "values", "counts", "probs"}
    u = TransitionCounts(m, domain)
    check_mode(u, index_mode)
    u.load_state_dict(state)
    _same_lookups(t, u, domain)
    for name in state:
        np.testing.assert_array_equal(u.state_dict()[name], state[name])
    # both continue identically
    for parent in rng.integers(0, domain, size=200).tolist():
        value = int(rng.integers(0, 1 + parent % 4))
        assert t.add(parent, value) == u.add(parent, value)
    _same_lookups(t, u, domain)


def test_transition_counts_empty_round_trip(index_mode):
    t = TransitionCounts(2, 10)
    u = TransitionCounts(2, 10)
    u.load_state_dict(t.state_dict())
    _same_lookups(t, u, 10)
    assert len(u) == 0


def test_sorted_index_large_domain():
    # a parent domain above DENSE_INDEX_LIMIT (the default) uses the sorted index
    domain = counts_mod.DENSE_INDEX_LIMIT * 4
    t = TransitionCounts(1, domain)
    assert t.dense is None
    keys = [domain - 1, 0, 12345, domain // 2, 7]
    for i, k in enumerate(keys):
        assert t.add(k, i) is True
    rows = t.lookup(np.array(keys + [1, domain - 2, 12346], dtype=np.int64))
    assert rows[:5].tolist() == [1, 2, 3, 4, 5]
    assert rows[5:].tolist() == [0, 0, 0]
    for i, k in enumerate(keys):
        assert distribution(t, k) == {i: 1.0}
    u = TransitionCounts(1, domain)
    u.load_state_dict(t.state_dict())
    np.testing.assert_array_equal(u.lookup(np.array(keys, dtype=np.int64)), rows[:5])


def test_a_loaded_table_finds_its_rows_and_takes_new_ones(index_mode):
    """Restoring saved rows at once gives the rows, order and look-ups that counting them one
    by one gave, and the table goes on counting new parent values (both indexes)."""
    domain = 64
    t = TransitionCounts(2, domain)
    check_mode(t, index_mode)
    rng = np.random.default_rng(0)
    keys = rng.permutation(domain)[:20].tolist()
    for k in keys:
        t.add(k, k % 3)
    u = TransitionCounts(2, domain)
    u.add(5, 1)  # a row before the load, forgotten by it
    u.load_state_dict(t.state_dict())
    assert u.keys().tolist() == t.keys().tolist() == keys
    probe = np.arange(domain, dtype=np.int64)
    np.testing.assert_array_equal(u.lookup(probe) > 0, t.lookup(probe) > 0)
    fresh = next(k for k in range(domain) if k not in keys)
    for table in (t, u):
        table.add(fresh, 2), table.add(fresh, 2)
        assert distribution(table, fresh) == {2: 1.0}
        assert all(distribution(table, k) == {} for k in keys)  # seen once, m = 2: unknown
    np.testing.assert_array_equal(u.lookup(probe) > 0, t.lookup(probe) > 0)


def _reward_row(table: RewardCounts, parent: int):
    row = int(table.lookup(np.array([parent], dtype=np.int64))[0])
    return bool(table.known[row]), float(table.mean_reward[row]), float(table.done_prob[row])


def _termination(table: RewardCounts, parent: int, outcomes) -> list[float]:
    rows = table.lookup(np.array([parent], dtype=np.int64))
    return table.termination(rows, np.array([outcomes], dtype=np.int64))[0].tolist()


def test_reward_counts_threshold(index_mode):
    r = RewardCounts(3, 10)
    check_mode(r, index_mode)
    assert r.add(2, 1.0, False, 5) is False
    assert r.add(2, -1.0, True, 6) is False
    assert _reward_row(r, 2) == (False, 0.0, 0.0)
    assert r.add(2, 3.0, False, 5) is True
    known, mean, done = _reward_row(r, 2)
    assert known and mean == pytest.approx(1.0) and done == pytest.approx(1 / 3)
    # termination per landing value: 6 ended, 5 did not; 7 was never seen: the row's marginal
    assert _termination(r, 2, [5, 6, 7]) == pytest.approx([0.0, 1.0, 1 / 3])
    assert r.add(2, 1.0, False, 5) is True  # the mean stays 1, landing on 5 still never ends, the marginal moves
    assert _termination(r, 2, [5, 7]) == pytest.approx([0.0, 1 / 4])
    assert r.add(2, 1.0, True, 5) is True  # now it does, 1 time in 4
    assert _termination(r, 2, [5, 6]) == pytest.approx([1 / 4, 1.0])
    assert r.add(2, 1.0, False, 7) is True  # a new landing value: it never ended, the marginal says 2/6
    assert _termination(r, 2, [7]) == [0.0]
    assert _reward_row(r, 5) == (False, 0.0, 0.0)


def test_reward_counts_deterministic(index_mode):
    r = RewardCounts(2, 10)
    check_mode(r, index_mode)
    assert r.add(1, -1.0, False, 0) is False
    assert r.add(1, -1.0, False, 0) is True
    assert r.add(1, -1.0, False, 0) is False  # identical outcome, nothing changed
    assert r.add(1, -1.0, True, 0) is True  # landing on 0 ends the episode 1 time in 4
    assert r.add(1, 0.5, False, 0) is True  # the mean reward moved
    m1 = RewardCounts(1, 10)
    assert m1.add(0, 20.0, True, 3) is True
    assert m1.add(0, 20.0, True, 3) is False
    assert _reward_row(m1, 0) == (True, 20.0, 1.0)
    assert _termination(m1, 0, [3]) == [1.0]


@pytest.mark.parametrize("m", [1, 3])
def test_reward_counts_publish_what_they_count(index_mode, m):
    """Against the test's own tally: a row is known from m samples on; what it publishes is
    within replan_delta of the empirical mean reward and per-landing termination; ``add``
    says True exactly when what it publishes changed; deterministic rows publish once."""
    rng = np.random.default_rng(10 + m)
    domain = 30
    r = RewardCounts(m, domain)
    check_mode(r, index_mode)
    delta = RewardCounts.replan_delta
    tally: dict[int, list] = {}

    def published(parent):
        row = int(r.lookup(np.array([parent], dtype=np.int64))[0])
        return (bool(r.known[row]), float(r.mean_reward[row]), float(r.done_prob[row]), tuple(_termination(r, parent, [0, 1, 2, 3])))

    publications = Counter()
    for i in range(1500):
        parent = int(rng.integers(0, domain))
        if parent % 3 == 0:  # deterministic outcome
            reward, done, outcome = float(parent % 5 - 2), parent % 2 == 0, parent % 4
        else:
            outcome = int(rng.integers(0, 3))
            reward, done = float(rng.integers(-2, 3)), bool(rng.random() < 0.3 * outcome)
        before = published(parent)
        tally.setdefault(parent, []).append((reward, done, outcome))
        changed = r.add(parent, reward, done, outcome)
        assert changed == (published(parent) != before), i
        publications[parent] += changed
    for parent in range(domain):
        samples = tally.get(parent, [])
        known, mean, marginal = _reward_row(r, parent)
        assert known == (len(samples) >= m)
        if not known:
            continue
        scale = max(abs(x[0]) for x in samples)
        assert abs(mean - np.mean([x[0] for x in samples])) <= delta * scale + 1e-12
        assert abs(marginal - np.mean([x[1] for x in samples])) <= delta + 1e-12
        for outcome in set(x[2] for x in samples):
            ends = [x[1] for x in samples if x[2] == outcome]
            assert abs(_termination(r, parent, [outcome])[0] - np.mean(ends)) <= delta + 1e-12
        if parent % 3 == 0:
            assert publications[parent] == 1
    u = RewardCounts(m, domain)
    u.load_state_dict(r.state_dict())
    keys = np.arange(domain, dtype=np.int64)
    np.testing.assert_array_equal(u.lookup(keys), r.lookup(keys))
    for parent in range(domain):
        assert _reward_row(u, parent) == pytest.approx(_reward_row(r, parent))
        assert _termination(u, parent, [0, 1, 2, 3]) == _termination(r, parent, [0, 1, 2, 3])
    assert u.n_known == r.n_known


# --------------------------------------------------------------------------------------
# A random factored MDP that the hierarchy abstracts safely
# --------------------------------------------------------------------------------------

FEATURES = {"x": 3, "y": 3, "z": 2, "w": 2}
X, Y, Z, W = range(4)
NVEC = list(FEATURES.values())


def make_hierarchy(shared_default: bool) -> Hierarchy:
    """Taxi-like: A over {x,y,z}, B over {y,z,w}, navigation fragment N over {y,z}.

    With ``shared_default`` A has two own actions a1, a2, so component (w) is predicted
    under the one default model for both of them.
    """
    a_actions = ["a1", "a2"] if shared_default else ["a1"]
    actions = ["m1", "m2"] + a_actions + ["b1"]
    return Hierarchy(
        FEATURES,
        actions,
        [
            Task("A", ["x", "y", "z"], a_actions, goal={"x": 2}, children=["N"]),
            Task("B", ["y", "z", "w"], ["b1"], goal={"w": 1}, children=["N"]),
            Fragment("N", ["y", "z"], ["m1", "m2"]),
        ],
        root=["A", "B"],
        r_max=R_MAX,
    )


def all_states(features):
    return list(itertools.product(*[range(NVEC[f]) for f in features]))


class TrueMDP:
    """True component factors P(C_k' | Par(C_k, a)), rewards and terminations per reward parent."""

    def __init__(self, h: Hierarchy, seed: int, stochastic: bool) -> None:
        self.h = h
        rng = np.random.default_rng(seed)
        self.rng = np.random.default_rng(seed + 1)
        self.factors: dict[tuple[int, int], dict[tuple, dict[tuple, float]]] = {}
        for comp in h.components:
            values = all_states(comp.features)
            for a in range(h.n_actions):
                key = (comp.index, h.factor_action(comp.index, a))
                if key in self.factors:  # the default model is one, shared
                    continue
                table = {}
                for pv in all_states(h.parent(comp.index, a)):
                    if stochastic:
                        support = rng.choice(len(values), size=min(2, len(values)), replace=False)
                        probs = rng.dirichlet(np.ones(len(support))) * 0.8 + 0.2 / len(support)
                        table[pv] = {values[i]: float(p) for i, p in zip(support, probs)}
                    else:
                        table[pv] = {values[int(rng.integers(len(values)))]: 1.0}
                self.factors[key] = table
        self.reward = []
        self.done = []
        for a in range(h.n_actions):
            rp = all_states(h.reward_parent(a))
            self.reward.append({pv: float(rng.integers(-1, 2)) for pv in rp})
            self.done.append({pv: bool(rng.random() < 0.1) for pv in rp})

    def key(self, k: int, a: int) -> tuple[int, int]:
        return (k, self.h.factor_action(k, a))

    def sample(self, state: tuple, a: int):
        nxt = list(state)
        for comp in self.h.components:
            pv = tuple(state[f] for f in self.h.parent(comp.index, a))
            dist = self.factors[self.key(comp.index, a)][pv]
            vals = list(dist)
            choice = vals[int(self.rng.choice(len(vals), p=np.array(list(dist.values()))))]
            for f, v in zip(comp.features, choice):
                nxt[f] = v
        rp = tuple(state[f] for f in self.h.reward_parent(a))
        return self.reward[a][rp], tuple(nxt), self.done[a][rp]


class Tally:
    """The test's own counts of what was fed to the model (keyed like the model's factors)."""

    def __init__(self, h: Hierarchy) -> None:
        self.h = h
        self.factor: dict[tuple[int, int], dict[tuple, Counter]] = {}
        self.reward: dict[int, dict[tuple, list]] = {}

    def add(self, s, a, r, s2, done):
        h = self.h
        for comp in h.components:
            pv = tuple(s[f] for f in h.parent(comp.index, a))
            key = (comp.index, h.factor_action(comp.index, a))
            self.factor.setdefault(key, {}).setdefault(pv, Counter())[tuple(s2[f] for f in comp.features)] += 1
        rp = tuple(s[f] for f in h.reward_parent(a))
        self.reward.setdefault(a, {}).setdefault(rp, []).append((r, done))

    def empirical(self):
        return {
            key: {pv: {v: c / sum(cnt.values()) for v, c in cnt.items()} for pv, cnt in table.items()}
            for key, table in self.factor.items()
        }

    def factor_count(self, key, pv) -> int:
        return sum(self.factor.get(key, {}).get(pv, Counter()).values())

    def reward_count(self, a, rp) -> int:
        return len(self.reward.get(a, {}).get(rp, []))


def feed(fm: FactoredModel, mdp: TrueMDP, tally: Tally, repeats: int, skip=lambda s, a: False):
    h = fm.hierarchy
    for s in all_states(range(4)):
        for a in range(h.n_actions):
            if skip(s, a):
                continue
            for _ in range(repeats):
                r, s2, done = mdp.sample(s, a)
                fm.observe(s, a, r, s2, done)
                tally.add(s, a, r, s2, done)


def node_feature_list(h: Hierarchy, name: str) -> list[int]:
    return {"A": [X, Y, Z], "B": [Y, Z, W], "root": [X, Y, Z, W]}[name]


def node_states(node: NodeModel, h: Hierarchy, name: str):
    """The node's states as value tuples over its features, in the node's index order."""
    feats = node_feature_list(h, name)
    assert tuple(feats) == node.features
    states = all_states(feats)
    assert node.n_states == len(states)
    for i, st in enumerate(states):
        full = [0, 0, 0, 0]
        for f, v in zip(feats, st):
            full[f] = v
        assert node.state_index(full) == i
    return feats, states


def expected_distribution(h, factors, feats, st, a) -> dict[int, float]:
    """Theorem 1 by hand: product of the factors of the components inside the node."""
    value = dict(zip(feats, st))
    comps = [c for c in h.components if set(c.features) <= set(feats)]
    assert sorted(f for c in comps for f in c.features) == sorted(feats)  # F_i is a union of components
    dist = {(): 1.0}
    assign_feats: list[int] = []
    for comp in comps:
        parent = h.parent(comp.index, a)
        assert set(parent) <= set(feats)
        pv = tuple(value[f] for f in parent)
        factor = factors[(comp.index, h.factor_action(comp.index, a))][pv]
        dist = {old + new: p * q for old, p in dist.items() for new, q in factor.items()}
        assign_feats += list(comp.features)
    strides = {f: int(np.prod([NVEC[g] for g in feats[i + 1 :]])) for i, f in enumerate(feats)}
    out: dict[int, float] = {}
    for assign, p in dist.items():
        idx = sum(v * strides[f] for f, v in zip(assign_feats, assign))
        out[idx] = out.get(idx, 0.0) + p
    return out


def assembled(node: NodeModel, i: int, j: int) -> dict[int, float]:
    out: dict[int, float] = {}
    for t, p in zip(node.nxt[i, j].tolist(), node.prob[i, j].tolist()):
        if p > 0:
            out[t] = out.get(t, 0.0) + p
    return out


def dense(dist: dict[int, float], n: int) -> np.ndarray:
    v = np.zeros(n)
    for t, p in dist.items():
        v[t] += p
    return v


def value_iteration(P, R, C, known, terminal):
    """Plain synchronous value iteration on dense arrays (the reference)."""
    V = np.where(terminal, 0.0, V_MAX)
    for _ in range(800):
        Q = np.where(known, R + C * (P @ V), V_MAX)
        V = np.where(terminal, 0.0, Q.max(axis=1))
    return V


def check_node_against(node, h, name, factors, mdp, atol):
    """node.nxt/prob against the product of ``factors`` times the probability of going on
    (the true one: termination here depends on the reward features only); reward against the truth."""
    feats, states = node_states(node, h, name)
    S, A = node.n_states, len(node.actions)
    P = np.zeros((S, A, S))
    R = np.zeros((S, A))
    C = np.zeros((S, A))
    for i, st in enumerate(states):
        value = dict(zip(feats, st))
        for j, a in enumerate(node.actions.tolist()):
            rp = tuple(value[f] for f in h.reward_parent(a))
            go_on = 1.0 - mdp.done[a][rp]
            want = dense(expected_distribution(h, factors, feats, st, a), S) * go_on
            got = dense(assembled(node, i, j), S)
            np.testing.assert_allclose(got, want, atol=atol, rtol=0, err_msg=f"{name} state {st} action {a}")
            assert got.sum() == pytest.approx(go_on)  # a terminal next state contributes nothing
            assert node.reward[i, j] == mdp.reward[a][rp]
            P[i, j] = want
            R[i, j] = mdp.reward[a][rp]
            C[i, j] = GAMMA
    return P, R, C


def check_bellman(node: NodeModel) -> None:
    """The node's values are a fixed point of its own assembled model."""
    q = node.q_values(np.arange(node.n_states))
    want = np.where(node.terminal, 0.0, q.max(axis=1))
    np.testing.assert_allclose(node.values, want, atol=1e-8, rtol=0)


def goal_mask(name, feats, states):
    if name == "root":
        return np.zeros(len(states), dtype=bool)
    f, v = {"A": (X, 2), "B": (W, 1)}[name]
    return np.array([dict(zip(feats, st))[f] == v for st in states])


# --------------------------------------------------------------------------------------
# Theorem 1
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("shared_default", [False, True])
@pytest.mark.parametrize("m", [1, 3])
def test_theorem1_deterministic_exact(shared_default, m):
    h = make_hierarchy(shared_default)
    mdp = TrueMDP(h, seed=m + 10 * shared_default, stochastic=False)
    fm = FactoredModel(h, m)
    tally = Tally(h)
    feed(fm, mdp, tally, repeats=m)
    for name in ["A", "B", "root"]:
        node = NodeModel(fm, name, GAMMA, V_MAX)
        node.rebuild()
        assert node.known.all(), name
        assert not node.dirty
        P, R, C = check_node_against(node, h, name, mdp.factors, mdp, atol=1e-12)
        feats, states = node_states(node, h, name)
        terminal = goal_mask(name, feats, states)
        np.testing.assert_array_equal(node.terminal, terminal)
        np.testing.assert_allclose(node.values, value_iteration(P, R, C, node.known, terminal), atol=1e-7)
        check_bellman(node)
    # every parent-action pair known
    assert fm.known_fraction() == pytest.approx(1.0)


@pytest.mark.parametrize("shared_default", [False, True])
def test_theorem1_stochastic(shared_default, monkeypatch):
    monkeypatch.setattr(TransitionCounts, "replan_delta", 0.0)  # publish every change: exact
    h = make_hierarchy(shared_default)
    mdp = TrueMDP(h, seed=5 + shared_default, stochastic=True)
    m = 5
    fm = FactoredModel(h, m)
    tally = Tally(h)
    feed(fm, mdp, tally, repeats=120)
    empirical = tally.empirical()
    for name in ["A", "B", "root"]:
        node = NodeModel(fm, name, GAMMA, V_MAX)
        node.rebuild()
        assert node.known.all(), name
        # exactly the product of the empirical factors ...
        P, R, C = check_node_against(node, h, name, empirical, mdp, atol=1e-12)
        feats, states = node_states(node, h, name)
        terminal = goal_mask(name, feats, states)
        np.testing.assert_allclose(node.values, value_iteration(P, R, C, node.known, terminal), atol=1e-7)
        check_bellman(node)
        # ... and close to the product of the true ones
        check_node_against(node, h, name, mdp.factors, mdp, atol=0.1)
        assert node.nxt.shape[2] >= 2  # a stochastic model has branching


@pytest.mark.parametrize("shared_default", [False, True])
def test_unseen_pairs_are_unknown(shared_default):
    h = make_hierarchy(shared_default)
    a1 = h.action_index("a1")
    m = 2
    mdp = TrueMDP(h, seed=3, stochastic=False)
    fm = FactoredModel(h, m)
    tally = Tally(h)

    def hole(s):  # (y, z) = (2, 1): nothing was ever tried there
        return s[Y] == 2 and s[Z] == 1

    def skip(s, a):
        return hole(s) or (a == a1 and s[X] == 0)

    feed(fm, mdp, tally, repeats=m, skip=skip)
    # one pair inside the hole seen m - 1 times: still unknown
    s = (1, 2, 1, 0)
    for _ in range(m - 1):
        r, s2, done = mdp.sample(s, h.action_index("m1"))
        fm.observe(s, h.action_index("m1"), r, s2, done)
        tally.add(s, h.action_index("m1"), r, s2, done)
    for name in ["A", "B", "root"]:
        node = NodeModel(fm, name, GAMMA, V_MAX)
        node.rebuild()
        feats, states = node_states(node, h, name)
        want = np.zeros_like(node.known)
        by_hand = np.zeros_like(node.known)
        for i, st in enumerate(states):
            value = dict(zip(feats, st))
            for j, a in enumerate(node.actions.tolist()):
                ok = tally.reward_count(a, tuple(value[f] for f in h.reward_parent(a))) >= m
                for comp in h.components:
                    if set(comp.features) <= set(feats):
                        pv = tuple(value[f] for f in h.parent(comp.index, a))
                        ok &= tally.factor_count((comp.index, h.factor_action(comp.index, a)), pv) >= m
                want[i, j] = ok
                in_hole = value[Y] == 2 and value[Z] == 1
                by_hand[i, j] = not (in_hole or (a == a1 and value.get(X) == 0))
        np.testing.assert_array_equal(node.known, want, err_msg=name)
        np.testing.assert_array_equal(node.known, by_hand, err_msg=name)
        assert not node.known.all() and node.known.any()
        # known rows still follow Theorem 1
        for i, st in enumerate(states):
            for j, a in enumerate(node.actions.tolist()):
                if node.known[i, j]:
                    go_on = 1.0 - mdp.done[a][tuple(dict(zip(feats, st))[f] for f in h.reward_parent(a))]
                    want = {t: p * go_on for t, p in expected_distribution(h, mdp.factors, feats, st, a).items()}
                    assert assembled(node, i, j) == pytest.approx({t: p for t, p in want.items() if p > 0})
        # states where every action is unknown are worth v_max (R-MAX), goals 0
        terminal = goal_mask(name, feats, states)
        all_unknown = ~node.known.any(axis=1)
        assert (all_unknown & ~terminal).any()
        np.testing.assert_allclose(node.values[all_unknown & ~terminal], V_MAX, rtol=0, atol=1e-12)
        assert np.all(node.values[terminal] == 0.0)
        assert np.all(node.values <= V_MAX + 1e-9)
        check_bellman(node)
        # a known state next to unknown ones is optimistic but below v_max
        q = node.q_values(np.arange(node.n_states))
        np.testing.assert_array_equal(q[~node.known], V_MAX)


# --------------------------------------------------------------------------------------
# Change notifications and incremental re-planning
# --------------------------------------------------------------------------------------


def same_model(a: NodeModel, b: NodeModel, atol=1e-7) -> None:
    """Two node models agree: known mask, and on known rows reward and distribution; values."""
    np.testing.assert_array_equal(a.known, b.known)
    np.testing.assert_array_equal(a.terminal, b.terminal)
    S, A = a.known.shape
    for i in range(S):
        for j in range(A):
            if a.known[i, j]:
                assert a.reward[i, j] == b.reward[i, j], (i, j)
                da, db = assembled(a, i, j), assembled(b, i, j)
                assert set(da) == set(db), (i, j, da, db)
                for t in da:
                    assert da[t] == pytest.approx(db[t], abs=1e-12), (i, j)
    np.testing.assert_allclose(a.values, b.values, atol=atol, rtol=0)


def matching_states(node: NodeModel, h, name, state, features) -> frozenset:
    feats, states = node_feature_list(h, name), all_states(node_feature_list(h, name))
    return frozenset(
        i for i, st in enumerate(states) if all(dict(zip(feats, st))[f] == state[f] for f in features)
    )


@pytest.mark.parametrize(
    "shared_default, action", [(False, "m1"), (False, "a1"), (False, "b1"), (True, "a1"), (True, "a2"), (True, "m2")]
)
def test_notification_marks_matching_states(shared_default, action):
    h = make_hierarchy(shared_default)
    a = h.action_index(action)
    m = 2
    fm = FactoredModel(h, m)
    nodes = {name: NodeModel(fm, name, GAMMA, V_MAX) for name in ["A", "B", "root"]}
    for node in nodes.values():
        node.rebuild()
        assert not node.dirty
    s, s2 = (1, 2, 0, 1), (1, 1, 1, 1)
    fm.observe(s, a, -1.0, s2, False)  # below m: nothing known changed
    assert not any(node.dirty for node in nodes.values())
    fm.observe(s, a, -1.0, s2, False)  # reaches m: every factor of (s, a) becomes known
    for name, node in nodes.items():
        feats = node_feature_list(h, name)
        if a not in h.effective_actions(name):
            assert not node.dirty, name
            continue
        assert node.dirty, name
        j = node.action_slot[a]
        # the rows marked for re-assembly, per local action
        rows = node.pending_rows()
        pending = {jj: frozenset(rows[rows[:, 0] == jj, 1].tolist()) for jj in range(len(node.actions))}
        pending = {jj: st for jj, st in pending.items() if st}
        # every factor (k, factor_action(k, a)) of (s, a) changed; the node rows that read one
        # are (b, states agreeing with s on Par(C_k, b)) for every local action b using that
        # factor (several b for a shared default model), plus the reward rows of a
        changed_keys = {(c.index, h.factor_action(c.index, a)) for c in h.components}
        expected = Counter()
        own = []
        for jb, b in enumerate(node.actions.tolist()):
            for comp in h.components:
                key = (comp.index, h.factor_action(comp.index, b))
                if set(comp.features) <= set(feats) and key in changed_keys:
                    states = matching_states(node, h, name, s, h.parent(comp.index, b))
                    expected[(jb, states)] += 1
                    if jb == j:
                        own.append(states)
        reward_states = matching_states(node, h, name, s, h.reward_parent(a))
        expected[(j, reward_states)] += 1
        own.append(reward_states)
        union: dict[int, frozenset] = {}
        for (jb, states) in expected:
            union[jb] = union.get(jb, frozenset()) | states
        assert pending == union, name
        if shared_default and action in ("a1", "a2") and name == "root":
            assert set(pending) == {node.action_slot[h.action_index(x)] for x in ("a1", "a2")}
        node.plan()
        assert not node.dirty
        # the rows that became known are exactly those matching every parent
        rows = frozenset.intersection(*own)
        assert set(np.flatnonzero(node.known[:, j]).tolist()) == set(rows)
        assert not np.delete(node.known, j, axis=1).any()
        fresh = NodeModel(fm, name, GAMMA, V_MAX)
        fresh.rebuild()
        same_model(node, fresh)
    # an identical outcome of a now-known deterministic row changes nothing
    fm.observe(s, a, -1.0, s2, False)
    assert not any(node.dirty for node in nodes.values())


def _stream(h, mdp, fm, nodes, n, rng, plan_every=1):
    states = all_states(range(4))
    s = states[int(rng.integers(len(states)))]
    for step in range(n):
        a = int(rng.integers(h.n_actions))
        r, s2, done = mdp.sample(s, a)
        fm.observe(s, a, r, s2, done)
        if step % plan_every == 0:
            for node in nodes.values():
                node.plan()
        s = states[int(rng.integers(len(states)))] if (done or rng.random() < 0.2) else s2


def _check_incremental(shared_default: bool, stochastic: bool):
    h = make_hierarchy(shared_default)
    mdp = TrueMDP(h, seed=21, stochastic=stochastic)
    fm = FactoredModel(h, 2)
    nodes = {name: NodeModel(fm, name, GAMMA, V_MAX) for name in ["A", "B", "root"]}
    for node in nodes.values():
        node.rebuild()
    rng = np.random.default_rng(4)
    for _ in range(4):
        _stream(h, mdp, fm, nodes, 150, rng, plan_every=3)
        for name, node in nodes.items():
            node.plan()
            fresh = NodeModel(fm, name, GAMMA, V_MAX)
            fresh.rebuild()
            same_model(node, fresh)
    assert any(node.known.any() for node in nodes.values())


@pytest.mark.parametrize("stochastic", [False, True])
def test_incremental_plan_equals_rebuild(stochastic):
    _check_incremental(False, stochastic)


def test_incremental_plan_equals_rebuild_shared_default_deterministic():
    # deterministic: the shared default model never changes once known, so no stale rows
    _check_incremental(True, False)


def test_incremental_plan_equals_rebuild_shared_default_stochastic():
    # regression: a change to the shared default model must refresh every action using it
    _check_incremental(True, True)


def test_shared_default_change_reaches_every_action():
    # regression: observing a1 moves the default (w) model that a2 also reads
    h = make_hierarchy(True)
    a1, a2 = h.action_index("a1"), h.action_index("a2")
    w = [c.index for c in h.components if c.features == (W,)][0]
    assert h.factor_action(w, a1) == h.factor_action(w, a2) == -1  # one shared model
    fm = FactoredModel(h, 1)
    root = NodeModel(fm, "root", GAMMA, V_MAX)
    root.rebuild()
    s = (0, 0, 0, 0)
    fm.observe(s, a2, 0.0, (0, 0, 0, 0), False)  # a2 rows known; default (w) row: w' = 0
    root.plan()
    fm.observe(s, a1, 0.0, (0, 0, 0, 1), False)  # default (w) row now w' in {0, 1}: a2 changes too
    root.plan()
    i, j = root.state_index(s), root.action_slot[a2]
    assert root.known[i, j]
    # P(w' = 1 | s, a2) = 1/2 under the shared default model
    assert assembled(root, i, j) == pytest.approx({0: 0.5, 1: 0.5})


def test_factored_model_state_dict_round_trip():
    h = make_hierarchy(True)
    mdp = TrueMDP(h, seed=8, stochastic=True)
    fm = FactoredModel(h, 3)
    rng = np.random.default_rng(0)
    _stream(h, mdp, fm, {}, 600, rng)
    state = fm.state_dict()
    other = FactoredModel(h, 3)
    other.load_state_dict(state)
    assert set(other.state_dict()) == set(state)
    for k in state:
        np.testing.assert_array_equal(other.state_dict()[k], state[k])
    assert other.known_fraction() == fm.known_fraction() > 0
    for name in ["A", "B", "root"]:
        x, y = NodeModel(fm, name, GAMMA, V_MAX), NodeModel(other, name, GAMMA, V_MAX)
        x.rebuild()
        y.rebuild()
        same_model(x, y, atol=0)


def test_actions_with_the_same_parents_share_one_parent_index_and_one_sort():
    """A node keeps one parent-value array per parent set (MiniGrid's navigation reads every
    feature under every action: one array, not two per action), and the rows marked through it
    are the states that agree on those parents, whichever action's use asks."""
    h = Hierarchy(
        features={"x": 3, "y": 2}, actions=["a", "b"],
        nodes=[Task("T", ["x", "y"], ["a", "b"], goal={"x": 2})], root=["T"],
    )
    node = NodeModel(FactoredModel(h, 1), "T", GAMMA, V_MAX)
    arrays = [index for per_comp in node.parent_index for _, index in per_comp] + list(node.reward_index)
    assert all(index is arrays[0] for index in arrays), "one array for the one parent set {x, y}"
    for a in range(len(node.actions)):
        node.reward_changed(a, 4)  # the reward row of parent value 4 changed
    rows = node.pending_rows()
    assert rows.tolist() == [[0, 4], [1, 4]]  # the one state whose parents {x, y} read 4, for each action
    order = node.marked.sort_table()[0]
    assert len(order) == 1 and len(node.marked._inverse) == 2  # one sort, of the one parent set, served both actions' uses
    assert all(np.shares_memory(entry[1], order) for entry in node.marked._inverse.values())


def test_marks_made_under_one_parent_subset_survive_a_switch_to_another():
    """Parent learning can change the parents a factor is planned with while a node holds
    marks made under the old ones (a task not planned for long, as in the household): the
    marked states stay those the old parent value meant, and a value the new subset does not
    have raises nothing (it raised IndexError before)."""

    class Projection:  # a source that reads the node's parent values through a map
        def __init__(self, table):
            self.table = np.asarray(table)

        def project(self, index):
            return self.table[index]

    h = Hierarchy(
        features={"x": 3, "y": 2}, actions=["a"], nodes=[Task("T", ["x", "y"], ["a"], goal={"x": 2})], root=["T"],
    )
    node = NodeModel(FactoredModel(h, 1), "T", GAMMA, V_MAX)
    node.rebuild()
    (key, index), *_ = node.parent_index[0]
    full, coarse = Projection(np.arange(6)), Projection(np.arange(6) % 2)  # parent value 5, then 2 values
    node.marked.mark_value(0, (key, 0), full, index, 5)  # marked under the full parents: the state with value 5
    node.marked.mark_value(0, (key, 0), coarse, index, 0)  # the parents changed: value 0 of the new subset
    expected = np.flatnonzero(index == 5).tolist() + np.flatnonzero(index % 2 == 0).tolist()
    assert node.pending_rows()[:, 1].tolist() == sorted(set(expected))


@pytest.mark.parametrize("n_marked, one_use", [(1, False), (3, False), (8, False), (9, False), (40, False), (12, True)])
def test_pending_states_are_the_states_of_the_marked_values_ascending_each_once(n_marked, one_use):
    """However many parent values are marked (a few are sliced one by one, many gathered per
    use at once), a plan re-assembles exactly the states that read one of them, ascending and
    each once, whichever uses (an action's factors and its reward) marked them."""
    h = Hierarchy(
        features={"x": 6, "y": 5, "z": 4}, actions=["a", "b"],
        nodes=[Task("T", ["x", "y", "z"], ["a", "b"], goal={"x": 5})], root=["T"],
    )
    node = NodeModel(FactoredModel(h, 1), "T", GAMMA, V_MAX)
    rng = np.random.default_rng(n_marked)
    expected: dict[int, set[int]] = {}
    for _ in range(n_marked):
        j = 0 if one_use else int(rng.integers(len(node.actions)))
        if one_use:
            index, use, source = node.reward_index[0], ("reward", 0), None
        elif rng.random() < 0.5:
            key, index = node.parent_index[j][int(rng.integers(len(node.parent_index[j])))]
            use, source = (key, j), node.model.sources[key]
        else:
            index, use, source = node.reward_index[j], ("reward", j), None
        parent = int(rng.choice(index))
        node.marked.mark_value(j, use, source, index, parent)  # (marked in no particular order)
        expected.setdefault(j, set()).update(np.flatnonzero(index == parent).tolist())
    for j in range(len(node.actions)):
        states = node.marked.pending_states(j)
        assert states.dtype == np.int64
        assert states.tolist() == sorted(expected.get(j, ())), j
