"""Diuk, Cohen & Littman's (2008) DBN for pickup and place (``csrl_envs.pickup_place.diuk_dbn``):
the like-for-like set-up for their Factored R-MAX number (19,866 steps on the 10x10 taxi)."""

import numpy as np
import pytest
from csrl_envs.pickup_place import (
    ACTION_NAMES,
    DIUK_DBN_PAIRS,
    DIUK_ENCODING_PAIRS,
    FEATURES,
    diuk_dbn,
    pickup_place_dbn,
    pickup_place_exact_model,
)
from stable_baselines3.common.callbacks import BaseCallback, CallbackList

from sb3_csrl import FactoredRMAX, Hierarchy
from sb3_csrl.benchmark.metrics import OptimalityCallback
from sb3_csrl.hierarchy import Fragment, Task

ENV_ID = "CSRL/PickupPlace-v0"


def test_the_dbn_names_only_the_envs_features_and_actions():
    dbn = diuk_dbn()
    assert list(dbn) == ACTION_NAMES
    for action, entry in dbn.items():
        assert set(entry) == {*FEATURES, "reward"}, action  # every feature and the reward, explicitly
        for feature, parents in entry.items():
            assert parents and set(parents) <= set(FEATURES), (action, feature)
            assert len(set(parents)) == len(parents), (action, feature)
    assert set(dbn["putdown"]["held"]) == set(dbn["putdown"]["object"]) == set(dbn["putdown"]["reward"]) == set(FEATURES)
    assert diuk_dbn() == dbn and diuk_dbn() is not dbn  # a fresh copy each call


def test_factored_rmax_accepts_it_on_pickup_place():
    model = FactoredRMAX(ENV_ID, dbn=diuk_dbn(), seed=0)
    h = model.hierarchy
    index = {name: i for i, name in enumerate(FEATURES)}
    for a, action in enumerate(ACTION_NAMES):
        for feature, parents in diuk_dbn()[action].items():
            expected = tuple(sorted(index[p] for p in parents))
            got = h.reward_parent(a) if feature == "reward" else h.parent(index[feature], a)
            assert got == expected, (action, feature)
    assert model.planning == "global"


def test_its_parent_action_pairs_are_the_documented_ones():
    assert FactoredRMAX(ENV_ID, dbn=diuk_dbn(), seed=0).hierarchy.n_parent_action_pairs() == DIUK_DBN_PAIRS == 29_488
    assert FactoredRMAX(ENV_ID, seed=0).hierarchy.n_parent_action_pairs() == 3_904  # the default DBN, for comparison
    for name in ("29,488", "8,484", "3,904", "19,866"):
        assert name in diuk_dbn.__doc__


def test_diuks_own_count_over_diuks_encoding_is_8484():
    """Diuk's DBN over their encoding (taxi x, y, 9 passenger positions, 8 destinations), counted
    by the same :meth:`Hierarchy.n_parent_action_pairs`: the docstring's 8,484."""
    moves = ["north", "south", "east", "west"]
    features = {"x": 10, "y": 10, "passenger": 9, "destination": 8}
    hierarchy = Hierarchy(
        features=features,
        actions=[*moves, "pickup", "dropoff"],
        nodes=[
            Task("get", ["x", "y", "passenger"], ["pickup"], input={"passenger": list(range(8))}, goal={"passenger": 8}, children=["nav"]),
            Task("put", list(features), ["dropoff"], input={"passenger": 8}, goal={"passenger": list(range(8))}, children=["nav"]),
            Fragment("nav", ["x", "y", "passenger"], moves),
        ],
        root=["get", "put"],
        r_max=20.0,
    )
    dbn = {
        "north": {"x": ["x"], "y": ["y"]},
        "south": {"x": ["x"], "y": ["y"]},
        "east": {"x": ["x", "y"], "y": ["y"]},  # the walls are vertical: east/west read the row
        "west": {"x": ["x", "y"], "y": ["y"]},
        "pickup": {"passenger": ["x", "y", "passenger"]},
        "dropoff": {"passenger": list(features)},
    }
    assert hierarchy.with_dbn(dbn).n_parent_action_pairs() == DIUK_ENCODING_PAIRS == 8_484


def test_it_is_a_true_dbn_of_the_env_and_looser_than_the_default():
    """Every feature's next value, and every reward and termination, is a function of its
    parents under the action (checked on the exact model), and each parent set contains the
    default DBN's."""
    exact = pickup_place_exact_model()
    states = exact.features(np.arange(exact.n_states))
    names = list(FEATURES)
    default = pickup_place_dbn()
    for a, action in enumerate(ACTION_NAMES):
        after = exact.features(exact.next_state[:, a])
        for feature, parents in diuk_dbn()[action].items():
            if feature != "reward":
                assert set(default[action].get(feature, [feature])) <= set(parents), (action, feature)
            cols = [names.index(p) for p in parents]
            key = np.ravel_multi_index(states[:, cols].T, [FEATURES[p] for p in parents])
            outputs = (
                [exact.reward[:, a], exact.terminated[:, a].astype(float)] if feature == "reward" else [after[:, names.index(feature)]]
            )
            for out in outputs:
                order = np.lexsort((out, key))
                k, o = key[order], out[order]
                same = k[1:] == k[:-1]
                assert np.all(o[1:][same] == o[:-1][same]), (action, feature)


class _StopWhenOptimal(BaseCallback):
    def __init__(self, optimality: OptimalityCallback) -> None:
        super().__init__()
        self.optimality = optimality

    def _on_step(self) -> bool:
        return self.optimality.steps_to_optimal is None


def _steps_to_optimal(dbn, seed: int, budget: int) -> tuple[int | None, FactoredRMAX]:
    exact = pickup_place_exact_model()
    model = FactoredRMAX(ENV_ID, dbn=dbn, seed=seed)  # m=1: the defaults
    optimality = OptimalityCallback(exact, compare_at=(), deployed=False)  # the exploring policy's steps
    model.learn(budget, callback=CallbackList([optimality, _StopWhenOptimal(optimality)]))
    return optimality.steps_to_optimal, model


def test_factored_rmax_with_it_learns_the_optimal_policy():
    """Two runs, stopped once the exploring policy is optimal (the deployment policy's check,
    which the benchmark also makes, would cost most of the time)."""
    steps, model = _steps_to_optimal(diuk_dbn(), seed=0, budget=60_000)
    assert steps is not None
    exact = model.env.envs[0].unwrapped.exact_model()
    table = model.predict(exact.features(np.arange(exact.n_states)), deterministic=True)[0]
    assert exact.evaluate(table).mean() == pytest.approx(exact.optimal_mean_return(), abs=1e-9)
    # The looser DBN costs steps: putdown must be tried in every reachable (robot, object,
    # held, destination), not every (robot, held, destination). Seed 0: 33,700 against 7,600.
    default_steps, _ = _steps_to_optimal(None, seed=0, budget=20_000)
    assert default_steps is not None and 3 * default_steps < steps


def test_the_docstring_counts_the_reachable_putdown_contexts():
    """11,200 of the 12,800 feature vectors are reachable (object != destination), the contexts
    in which Factored R-MAX with this DBN must try putdown."""
    exact = pickup_place_exact_model()
    reach = np.zeros(exact.n_states, dtype=bool)
    reach[exact.initial_states] = True
    while True:
        grown = reach.copy()
        grown[exact.next_state[reach].ravel()] = True
        if (grown == reach).all():
            break
        reach = grown
    states = exact.features(np.flatnonzero(reach))
    assert len(states) == 11_200 and np.all(states[:, 1] != states[:, 3])
    assert "11,200" in diuk_dbn.__doc__
