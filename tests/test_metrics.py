"""The benchmark's optimality check (:mod:`sb3_csrl.benchmark.metrics`): asking ``predict``
only where its rollouts go gives the verdict of the policy's whole table."""

import numpy as np
import pytest

from csrl_envs.pickup_place import pickup_place_exact_model
from sb3_csrl import CSRL
from sb3_csrl.benchmark.metrics import OptimalityCallback, greedy_table, is_optimal, short_starts


@pytest.fixture(scope="module")
def exact():
    return pickup_place_exact_model()


@pytest.fixture(scope="module")
def optimal(exact):
    return exact.optimal_values()


class TablePolicy:
    """A model whose ``predict`` reads an action table over the exact model's states, and
    remembers every state it was asked for."""

    def __init__(self, exact, table):
        self.exact, self.table, self.asked = exact, np.asarray(table), []

    def predict(self, observation, deterministic=False):
        states = self.exact.flat(np.asarray(observation))
        self.asked.extend(states.tolist())
        return self.table[states], None


def whole_table_verdict(exact, optimal, table, atol=1e-9) -> np.ndarray:
    """The starts from which the table's policy falls short, by rolling every start to its end."""
    return np.flatnonzero(exact.evaluate(table) < optimal[exact.initial_states] - atol)


def perturbed(exact, optimal, n_changed, seed):
    """The optimal policy with ``n_changed`` random states given a random action."""
    rng = np.random.default_rng(seed)
    table = exact.greedy_policy(optimal).copy()
    changed = rng.choice(exact.n_states, size=n_changed, replace=False)
    table[changed] = rng.integers(exact.n_actions, size=n_changed)
    return table


@pytest.mark.parametrize("n_changed,seed", [(0, 0), (1, 0), (1, 1), (5, 2), (40, 3), (12_800, 4)])
def test_short_starts_is_the_whole_tables_verdict(exact, optimal, n_changed, seed):
    table = perturbed(exact, optimal, n_changed, seed)
    short = whole_table_verdict(exact, optimal, table)
    model = TablePolicy(exact, table)
    found = short_starts(model, exact, optimal)
    assert (found is None) == (short.size == 0)
    if found is not None:
        assert set(found.tolist()) <= set(short.tolist())  # every start it names does fall short
    assert len(model.asked) == len(set(model.asked))  # each state asked once
    assert is_optimal(TablePolicy(exact, table), exact, optimal) == (short.size == 0)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_starting_from_the_last_checks_short_starts_keeps_the_verdict(exact, optimal, seed):
    """The callback tries first the starts that fell short last time; whether they still do
    (a policy that did not change) or not (one that did), the verdict is the whole table's."""
    before = perturbed(exact, optimal, 40, seed)
    first = short_starts(TablePolicy(exact, before), exact, optimal)
    assert first is not None
    for table in (before, perturbed(exact, optimal, 1, seed + 10), exact.greedy_policy(optimal)):
        short = whole_table_verdict(exact, optimal, table)
        model = TablePolicy(exact, table)
        found = short_starts(model, exact, optimal, first=first)
        assert (found is None) == (short.size == 0)
        if found is not None:
            assert set(found.tolist()) <= set(short.tolist())


def test_a_policy_that_falls_short_early_is_asked_for_few_states(exact, optimal):
    table = perturbed(exact, optimal, 0, 0)
    start = exact.initial_states[0]
    table[start] = (table[start] + 1) % exact.n_actions  # a wrong first step from the first start
    assert whole_table_verdict(exact, optimal, table).size  # the premise: it falls short
    model = TablePolicy(exact, table)
    first = short_starts(model, exact, optimal)
    again = TablePolicy(exact, table)
    assert short_starts(again, exact, optimal, first=first) is not None
    assert len(again.asked) < 50 < exact.n_states  # the witness's own path, not the table


def test_the_callbacks_steps_to_optimal_are_the_whole_tables(exact, optimal):
    """Checked against the whole table at every check of a real run."""
    class Both(OptimalityCallback):
        def _optimal(self, deterministic):
            verdict = super()._optimal(deterministic)
            table = greedy_table(self.model, self.exact, deterministic)
            assert verdict == (whole_table_verdict(self.exact, self.optimal, table).size == 0)
            return verdict

    check = Both(exact, check_every=500)
    CSRL("CSRL/PickupPlace-v0", seed=0).learn(12_000, callback=check)
    assert check.steps_to_optimal is not None and check.steps_to_optimal_deployed is not None
