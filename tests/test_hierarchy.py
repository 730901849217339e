"""Tests of sb3_csrl.hierarchy: components, action-dependent parents, validation, JSON, conditions.

The expected components and parents are the paper's taxi example (DESIGN.md section 3),
written out by hand, not derived with the module's own helpers.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from gymnasium import spaces

from sb3_csrl.hierarchy import (
    DEFAULT_ACTION,
    Fragment,
    Hierarchy,
    HierarchyError,
    Task,
    condition_mask,
)

TAXI_FEATURES = {"p": 4, "t": 25, "in": 2, "d": 4}
MOVES = ["north", "south", "east", "west"]
TAXI_ACTIONS = MOVES + ["pickup", "putdown"]
P, T, IN, D = range(4)  # feature indices in observation order


def taxi(with_fragment: bool = True, **overrides) -> Hierarchy:
    if with_fragment:
        nodes = [
            Task("get", ["p", "t", "in"], ["pickup"], goal={"in": 1}, input={"in": 0}, children=["nav"]),
            Task("put", ["d", "t", "in"], ["putdown"], goal={"in": 0}, input={"in": 1}, children=["nav"]),
            Fragment("nav", ["t", "in"], MOVES),
        ]
    else:
        nodes = [
            Task("get", ["p", "t", "in"], MOVES + ["pickup"], goal={"in": 1}, input={"in": 0}),
            Task("put", ["d", "t", "in"], MOVES + ["putdown"], goal={"in": 0}, input={"in": 1}),
        ]
    kwargs = dict(features=TAXI_FEATURES, actions=TAXI_ACTIONS, nodes=nodes, root=["get", "put"], r_max=20.0)
    kwargs.update(overrides)
    return Hierarchy(**kwargs)


def component_index(h: Hierarchy, features: tuple[int, ...]) -> int:
    matches = [c.index for c in h.components if c.features == features]
    assert len(matches) == 1, f"no single component {features} in {h.components}"
    return matches[0]


# Expected parents, by hand (DESIGN.md section 3): component -> action -> (parent set, is default).
GET_F = (P, T, IN)
PUT_F = (T, IN, D)
NAV_F = (T, IN)
EXPECTED_PARENTS = {
    (T, IN): {**{m: (NAV_F, False) for m in MOVES}, "pickup": (GET_F, False), "putdown": (PUT_F, False)},
    (P,): {**{m: (GET_F, False) for m in MOVES}, "pickup": (GET_F, False), "putdown": (GET_F, True)},
    (D,): {**{m: (PUT_F, False) for m in MOVES}, "pickup": (PUT_F, True), "putdown": (PUT_F, False)},
}


# --------------------------------------------------------------------------------------
# Components and parents
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("with_fragment", [True, False])
def test_taxi_components(with_fragment):
    h = taxi(with_fragment)
    assert sorted(c.features for c in h.components) == [(P,), (T, IN), (D,)]
    assert len(h.components) == 3
    # components partition the features
    flat = sorted(f for c in h.components for f in c.features)
    assert flat == [P, T, IN, D]
    # indices are positions in the list
    assert [c.index for c in h.components] == list(range(3))
    owners = {c.features: set(c.nodes) for c in h.components}
    if with_fragment:
        assert owners == {(P,): {"get"}, (D,): {"put"}, (T, IN): {"get", "put", "nav"}}
    else:
        assert owners == {(P,): {"get"}, (D,): {"put"}, (T, IN): {"get", "put"}}


@pytest.mark.parametrize("with_fragment", [True, False])
def test_taxi_parents(with_fragment):
    h = taxi(with_fragment)
    for comp_features, per_action in EXPECTED_PARENTS.items():
        k = component_index(h, comp_features)
        for aname, (parent, is_default) in per_action.items():
            a = h.action_index(aname)
            assert h.parent(k, a) == parent, (comp_features, aname)
            expected_key = DEFAULT_ACTION if is_default else a
            assert h.factor_action(k, a) == expected_key, (comp_features, aname)


def test_taxi_with_and_without_fragment_agree():
    a, b = taxi(True), taxi(False)
    assert [c.features for c in a.components] == [c.features for c in b.components]
    for k in range(len(a.components)):
        for act in range(a.n_actions):
            assert a.parent(k, act) == b.parent(k, act)
            assert a.factor_action(k, act) == b.factor_action(k, act)
    assert a.factor_keys() == b.factor_keys()
    assert a.n_parent_action_pairs() == b.n_parent_action_pairs()


def test_taxi_effective_actions():
    h = taxi()
    ids = {name: h.action_index(name) for name in TAXI_ACTIONS}
    assert set(h.effective_actions("nav")) == {ids[m] for m in MOVES}
    assert set(h.effective_actions("get")) == {ids[m] for m in MOVES} | {ids["pickup"]}
    assert set(h.effective_actions("put")) == {ids[m] for m in MOVES} | {ids["putdown"]}
    assert h.effective_actions("root") == tuple(range(6))
    assert h.node_features("root") == (0, 1, 2, 3)
    assert h.node_features("get") == GET_F
    assert h.node_features("put") == PUT_F


def test_taxi_reward_parents():
    h = taxi()
    for m in MOVES:
        assert h.reward_parent(h.action_index(m)) == NAV_F
    assert h.reward_parent(h.action_index("pickup")) == GET_F
    assert h.reward_parent(h.action_index("putdown")) == PUT_F


def test_taxi_parent_action_pairs_by_hand():
    # |D({t,in})| = 50, |D({p,t,in})| = |D({d,t,in})| = 200.
    moves = 4 * (50 + 200 + 200)  # (t,in) from {t,in}; (p) from {p,t,in}; (d) from {d,t,in}
    pickup = 200 + 200  # (t,in) and (p) from {p,t,in}
    putdown = 200 + 200  # (t,in) and (d) from {d,t,in}
    defaults = 200 + 200  # (d) under a_empty for pickup, (p) under a_empty for putdown, counted once each
    expected = moves + pickup + putdown + defaults
    assert expected == 3000
    assert taxi().n_parent_action_pairs() == expected
    assert taxi(False).n_parent_action_pairs() == expected


def test_default_model_counted_once():
    # Two actions that only `get` has: (d) is predicted under a_empty for both, one model.
    h = Hierarchy(
        TAXI_FEATURES,
        TAXI_ACTIONS + ["look"],
        [
            Task("get", ["p", "t", "in"], ["pickup", "look"], goal={"in": 1}, children=["nav"]),
            Task("put", ["d", "t", "in"], ["putdown"], goal={"in": 0}, children=["nav"]),
            Fragment("nav", ["t", "in"], MOVES),
        ],
        root=["get", "put"],
    )
    d = component_index(h, (D,))
    assert h.factor_action(d, h.action_index("look")) == DEFAULT_ACTION
    assert h.factor_action(d, h.action_index("pickup")) == DEFAULT_ACTION
    # 3000 + look: (t,in) and (p) from {p,t,in}, (d) the shared default (already counted)
    assert h.n_parent_action_pairs() == 3000 + 400


def test_unused_feature_is_a_root_only_component():
    h = Hierarchy(
        {"a": 2, "b": 3, "c": 5},
        ["go", "stop"],
        [Task("t1", ["a", "b"], ["go", "stop"], goal={"a": 1})],
        root=["t1"],
    )
    feats = {c.features: c for c in h.components}
    assert set(feats) == {(0, 1), (2,)}
    c = feats[(2,)]
    assert c.nodes == ()
    for a in range(2):
        assert h.factor_action(c.index, a) == DEFAULT_ACTION
        assert h.parent(c.index, a) == (0, 1, 2)
    # (a,b) under go and stop from {a,b}: 2 * 6; (c) default from everything: 30
    assert h.n_parent_action_pairs() == 12 + 30


def test_describe_mentions_components_and_pairs():
    h = taxi()
    text = h.describe()
    assert "(p)" in text
    assert "(d)" in text
    assert "(t, in)" in text
    assert "3000" in text
    assert "a_empty" in text  # the default-action parents are flagged
    for name in TAXI_ACTIONS:
        assert name in text


def test_pickup_place_pairs():
    from csrl_envs.pickup_place import pickup_place_hierarchy

    h = pickup_place_hierarchy()
    assert h.n_parent_action_pairs() == 23_200
    assert "23200" in h.describe()
    assert sorted(c.features for c in h.components) == [(0, 2), (1,), (3,)]


# --------------------------------------------------------------------------------------
# Validation
# --------------------------------------------------------------------------------------


def _raises(match: str, **overrides):
    with pytest.raises(HierarchyError, match=match) as info:
        taxi(**overrides)
    assert isinstance(info.value, ValueError)
    return info.value


def test_hierarchy_error_is_value_error():
    assert issubclass(HierarchyError, ValueError)


def test_unknown_feature_in_node():
    _raises(
        "'speed'",
        nodes=[Task("get", ["p", "t", "speed"], ["pickup"], goal={"p": 0})],
        root=["get"],
    )


def test_unknown_action():
    err = _raises(
        "'fly'",
        nodes=[Task("get", ["p", "t", "in"], ["pickup", "fly"], goal={"in": 1})],
        root=["get"],
    )
    assert "action" in str(err)


def test_child_not_subset_of_parent():
    err = _raises(
        "'nav'",
        nodes=[
            Task("get", ["p", "t", "in"], ["pickup"], goal={"in": 1}, children=["nav"]),
            Fragment("nav", ["t", "in", "d"], MOVES),
        ],
        root=["get"],
    )
    assert "'d'" in str(err)
    assert "subset" in str(err)


def test_fragment_with_goal():
    err = _raises(
        "'nav'",
        nodes=[
            Task("get", ["p", "t", "in"], ["pickup"], goal={"in": 1}, children=["nav"]),
            Fragment("nav", ["t", "in"], MOVES, goal={"in": 1}),
        ],
        root=["get"],
    )
    assert "goal" in str(err)


def test_cycle():
    err = _raises(
        "cycle",
        nodes=[
            Task("a", ["t", "in"], MOVES, goal={"in": 1}, children=["b"]),
            Task("b", ["t", "in"], ["pickup"], goal={"in": 0}, children=["a"]),
        ],
        root=["a"],
    )
    assert "a -> b -> a" in str(err)


def test_self_cycle():
    _raises(
        "cycle",
        nodes=[Task("a", ["t", "in"], MOVES, goal={"in": 1}, children=["a"])],
        root=["a"],
    )


def test_empty_hierarchy():
    _raises("empty", nodes=[], root=["get"])


def test_no_features():
    with pytest.raises(HierarchyError, match="no features"):
        Hierarchy({}, ["go"], [Task("t", ["a"], ["go"], goal={"a": 0})], root=["t"])


def test_root_unknown_node():
    _raises("'nowhere'", root=["get", "nowhere"])


def test_root_names_fragment():
    err = _raises("'nav'", root=["get", "put", "nav"])
    assert "fragment" in str(err)


def test_task_without_goal_below_the_root():
    err = _raises(
        "'nav'",
        nodes=[Task("get", ["p", "t", "in"], ["pickup"], goal={"in": 1}, children=["nav"]), Task("nav", ["t", "in"], MOVES)],
        root=["get"],
    )
    assert "only a root task may run until the episode ends" in str(err)


def test_root_task_without_goal_runs_until_the_episode_ends():
    h = Hierarchy(TAXI_FEATURES, TAXI_ACTIONS, [Task("get", ["p", "t", "in"], MOVES + ["pickup"])], root=["get"])
    assert h.node("get").goal is None
    assert h.can_start([h.node("get")], np.zeros((1, len(TAXI_FEATURES)), dtype=np.int64)).all()


def test_goal_feature_outside_task():
    err = _raises(
        "'d'",
        nodes=[Task("get", ["p", "t", "in"], MOVES + ["pickup"], goal={"d": 1})],
        root=["get"],
    )
    assert "'get'" in str(err)


def test_goal_feature_outside_task_nested():
    _raises(
        "'d'",
        nodes=[Task("get", ["p", "t", "in"], MOVES + ["pickup"], goal={"any": [{"in": 1}, {"not": {"d": 1}}]})],
        root=["get"],
    )


def test_goal_unknown_feature():
    _raises(
        "'speed'",
        nodes=[Task("get", ["p", "t", "in"], MOVES + ["pickup"], goal={"speed": 1})],
        root=["get"],
    )


@pytest.mark.parametrize(
    "goal, bad",
    [({"in": 2}, "2"), ({"p": [0, 4]}, "4"), ({"t": -1}, "-1"), ({"any": [{"in": 0}, {"p": 7}]}, "7")],
)
def test_condition_value_out_of_range(goal, bad):
    err = _raises(
        "outside",
        nodes=[Task("get", ["p", "t", "in"], MOVES + ["pickup"], goal=goal)],
        root=["get"],
    )
    assert bad in str(err)


def test_input_value_out_of_range():
    # input sets may read any feature, but the values must be in range
    err = _raises(
        "'d'",
        nodes=[Task("get", ["p", "t", "in"], MOVES + ["pickup"], goal={"in": 1}, input={"d": 9})],
        root=["get"],
    )
    assert "outside" in str(err)


def test_input_may_read_features_outside_task():
    h = taxi(nodes=[Task("get", ["p", "t", "in"], MOVES + ["pickup"], goal={"in": 1}, input={"d": 3})], root=["get"])
    assert h.node("get").input == {"d": 3}


def test_duplicate_node_names():
    _raises(
        "'get'",
        nodes=[
            Task("get", ["p", "t", "in"], MOVES + ["pickup"], goal={"in": 1}),
            Task("get", ["d", "t", "in"], MOVES + ["putdown"], goal={"in": 0}),
        ],
        root=["get"],
    )


def test_unreachable_node():
    _raises(
        "'orphan'",
        nodes=[
            Task("get", ["p", "t", "in"], MOVES + ["pickup"], goal={"in": 1}),
            Task("orphan", ["d", "t", "in"], MOVES + ["putdown"], goal={"in": 0}),
        ],
        root=["get"],
    )


def test_reserved_root_name():
    _raises("'root'", nodes=[Task("root", ["p", "t", "in"], MOVES, goal={"in": 1})], root=["root"])


def test_node_without_actions():
    _raises(
        "'nav'",
        nodes=[
            Task("get", ["p", "t", "in"], ["pickup"], goal={"in": 1}, children=["nav"]),
            Fragment("nav", ["t", "in"], []),
        ],
        root=["get"],
    )


def test_no_actions_and_duplicate_actions():
    with pytest.raises(HierarchyError, match="no actions"):
        taxi(actions=[])
    with pytest.raises(HierarchyError, match="duplicate"):
        taxi(actions=TAXI_ACTIONS + ["north"])


@pytest.mark.parametrize("n", [0, -1, 2.5])
def test_bad_cardinality(n):
    _raises("'t'", features={"p": 4, "t": n, "in": 2, "d": 4})


def test_check_observation_space():
    h = taxi()
    h.check_observation_space(spaces.MultiDiscrete([4, 25, 2, 4]))  # agrees: no error
    with pytest.raises(HierarchyError, match="'t'") as info:
        h.check_observation_space(spaces.MultiDiscrete([4, 24, 2, 4]))
    assert "24" in str(info.value)
    with pytest.raises(HierarchyError, match="4 features"):
        h.check_observation_space(spaces.MultiDiscrete([4, 25, 2]))
    with pytest.raises(HierarchyError, match="MultiDiscrete"):
        h.check_observation_space(spaces.Discrete(800))


def test_check_action_space():
    h = taxi()
    h.check_action_space(spaces.Discrete(6))
    with pytest.raises(HierarchyError, match="6 actions") as info:
        h.check_action_space(spaces.Discrete(5))
    assert "5" in str(info.value)
    with pytest.raises(HierarchyError, match="Discrete"):
        h.check_action_space(spaces.MultiDiscrete([6]))


# --------------------------------------------------------------------------------------
# JSON round trip
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("with_fragment", [True, False])
def test_json_round_trip(with_fragment):
    h = taxi(with_fragment)
    text = h.to_json()
    json.loads(text)  # plain JSON
    back = Hierarchy.from_json(text)
    assert back.describe() == h.describe()
    assert back.to_dict() == h.to_dict()
    assert back.feature_names == h.feature_names
    assert back.r_max == 20.0
    assert [type(n) for n in back.nodes] == [type(n) for n in h.nodes]
    assert back.n_parent_action_pairs() == h.n_parent_action_pairs()


def test_json_round_trip_no_r_max():
    h = taxi(r_max=None)
    back = Hierarchy.from_json(h.to_json())
    assert back.r_max is None
    assert back.to_dict() == h.to_dict()


def test_json_round_trip_numpy_integers():
    """Numpy integers (features=dict(zip(names, space.nvec))) serialize as plain ints."""
    space = spaces.MultiDiscrete([4, 25, 2, 4])
    h = taxi(
        features=dict(zip(TAXI_FEATURES, space.nvec)),  # numpy int64 cardinalities
        nodes=[
            Task("get", ["p", "t", "in"], MOVES + ["pickup"], goal={"in": np.int64(1)}, input={"p": [np.int64(0), 2]}),
        ],
        root=["get"],
    )
    h.check_observation_space(space)
    back = Hierarchy.from_json(h.to_json())
    assert back.describe() == h.describe()
    assert json.loads(back.to_json()) == json.loads(h.to_json())


def test_callable_condition_round_trip():
    def goal(columns):
        return (columns["in"] == 1) & (columns["p"] % 2 == 0)

    h = taxi(
        nodes=[
            Task("get", ["p", "t", "in"], ["pickup"], goal=goal, input=lambda c: c["d"] != 3, children=["nav"]),
            Task("put", ["d", "t", "in"], ["putdown"], goal={"in": 0}, children=["nav"]),
            Fragment("nav", ["t", "in"], MOVES),
        ]
    )
    with pytest.raises(HierarchyError, match="the goal of task 'get' is a pickled callable.*allow_callables=True"):
        Hierarchy.from_json(h.to_json())  # unpickling runs code: only when asked
    back = Hierarchy.from_json(h.to_json(), allow_callables=True)
    assert back.describe() == h.describe()
    assert back.to_dict() == h.to_dict()
    new_goal = back.node("get").goal
    new_input = back.node("get").input
    assert callable(new_goal) and callable(new_input)
    grid = np.array(np.meshgrid(*[np.arange(n) for n in TAXI_FEATURES.values()], indexing="ij")).reshape(4, -1)
    columns = {name: grid[i] for i, name in enumerate(TAXI_FEATURES)}
    size = grid.shape[1]
    want = (columns["in"] == 1) & (columns["p"] % 2 == 0)
    np.testing.assert_array_equal(condition_mask(new_goal, columns, size), want)
    np.testing.assert_array_equal(condition_mask(goal, columns, size), want)
    np.testing.assert_array_equal(condition_mask(new_input, columns, size), columns["d"] != 3)
    # the declarative condition of "put" is untouched
    assert back.node("put").goal == {"in": 0}


# --------------------------------------------------------------------------------------
# condition_mask semantics
# --------------------------------------------------------------------------------------

COLS = {"a": np.array([0, 1, 2, 3, 0, 1]), "b": np.array([1, 1, 0, 0, 1, 0])}


@pytest.mark.parametrize(
    "cond, expected",
    [
        (None, [1, 1, 1, 1, 1, 1]),
        ({}, [1, 1, 1, 1, 1, 1]),
        ({"a": 1}, [0, 1, 0, 0, 0, 1]),
        ({"a": np.int64(3)}, [0, 0, 0, 1, 0, 0]),
        ({"a": [0, 2]}, [1, 0, 1, 0, 1, 0]),
        ({"a": (3,)}, [0, 0, 0, 1, 0, 0]),
        ({"a": []}, [0, 0, 0, 0, 0, 0]),
        ({"a": 0, "b": 1}, [1, 0, 0, 0, 1, 0]),  # AND
        ({"any": [{"a": 3}, {"b": 1}]}, [1, 1, 0, 1, 1, 0]),  # OR
        ({"any": []}, [0, 0, 0, 0, 0, 0]),
        ({"not": {"a": [0, 1]}}, [0, 0, 1, 1, 0, 0]),
        ({"not": None}, [0, 0, 0, 0, 0, 0]),
        ({"b": 0, "not": {"a": 2}}, [0, 0, 0, 1, 0, 1]),
        ({"any": [{"not": {"b": 1}}, {"a": 0}]}, [1, 0, 1, 1, 1, 1]),
    ],
)
def test_condition_mask(cond, expected):
    out = condition_mask(cond, COLS, 6)
    assert out.dtype == bool
    assert out.shape == (6,)
    np.testing.assert_array_equal(out, np.array(expected, dtype=bool))


def test_condition_mask_callable_broadcasts_scalar():
    out = condition_mask(lambda c: True, COLS, 6)
    np.testing.assert_array_equal(out, np.ones(6, dtype=bool))
    out[0] = False  # a writable copy, not a broadcast view
    np.testing.assert_array_equal(condition_mask(lambda c: c["a"] > 1, COLS, 6), [0, 0, 1, 1, 0, 0])


def test_merge_fragments_shares_experience_between_same_shaped_tasks():
    """MAXQ-style Navigate(t) tasks (same features and actions, different goals) become one
    fragment; experience from one task makes the other's pairs known."""
    from sb3_csrl.model import FactoredModel, NodeModel

    h = Hierarchy(
        features={"x": 5, "done": 2},
        actions=["left", "right"],
        nodes=[
            Task("to_0", ["x"], ["left", "right"], goal={"x": 0}),
            Task("to_4", ["x"], ["left", "right"], goal={"x": 4}),
            Task("finish", ["x", "done"], [], goal={"done": 1}, children=["to_0", "to_4"]),
        ],
        root=["finish"],
    )
    merged = h.merge_fragments()
    fragment = merged.node("shared_to_0")
    assert isinstance(fragment, Fragment) and list(fragment.actions) == ["left", "right"]
    assert list(merged.node("to_4").children) == ["shared_to_0"] and list(merged.node("to_4").actions) == []
    assert merged.effective_actions("to_4") == h.effective_actions("to_4")
    assert [c.features for c in merged.components] == [c.features for c in h.components]
    assert all(merged.parent(k, a) == h.parent(k, a) for k in range(len(h.components)) for a in range(2))
    model = FactoredModel(merged, m=1)
    to_0, to_4 = NodeModel(model, "to_0", 0.9, 10.0), NodeModel(model, "to_4", 0.9, 10.0)
    for x in range(1, 5):  # experience gathered while running to_0 only
        model.observe([x, 0], 0, -1.0, [x - 1, 0], False)
    to_0.plan()
    to_4.plan()
    np.testing.assert_array_equal(to_4.known[1:, 0], True)  # to_4 knows every `left` it never took


# --------------------------------------------------------------------------------------
# can_start through truth tables
# --------------------------------------------------------------------------------------


def _columns_can_start(h: Hierarchy, states: np.ndarray) -> np.ndarray:
    cols = h.columns(states.astype(np.int64))
    return np.stack([h._can_start(t, cols, len(states)) for t in h.tasks], axis=1)


def _random_states(h: Hierarchy, n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.stack([rng.integers(0, k, n) for k in h.nvec], axis=1).astype(np.int32)


def test_can_start_looks_up_the_same_truth_as_the_conditions():
    features = {"a": 3, "b": 4, "c": 5, "big": 70_000}
    nodes = [
        Task("outer", ["a", "b", "c"], ["x"], goal={"any": [{"a": 2}, {"not": {"b": [0, 1]}}]}, children=["inner", "other"]),
        Task("inner", ["a", "c"], ["y"], goal={"c": 4}, input={"a": [0, 1]}),
        Task("other", ["b", "c"], ["z"], goal={"b": 3}, input={"not": {"c": 0}}),
        Task("wide", ["big", "a"], ["x"], goal={"big": 5}),  # 210,000 values: no table
        Task("coded", ["a", "b"], ["y"], goal=lambda cols: cols["a"] + cols["b"] == 3),  # a callable: no table
    ]
    h = Hierarchy(features, ["x", "y", "z"], nodes, root=["outer", "wide", "coded"])
    assert h.start_table("outer").table.size == 60  # a, b, c: its own goal and its children's conditions
    assert h.start_table("inner").table.size == 15  # a, c
    assert h.start_table("wide") is None and h.start_table("coded") is None
    states = _random_states(h, 5000)
    states[:100, 3] = 5  # some where wide's goal holds
    got = h.can_start(h.tasks, states)
    assert got.any(axis=0).all() and not got.all(axis=0).any()  # every column has both truths
    np.testing.assert_array_equal(got, _columns_can_start(h, states))
    np.testing.assert_array_equal(h.can_start(h.tasks, states.astype(np.int64)), got)


def test_bundled_hierarchies_look_up_the_same_truth_as_the_conditions():
    from csrl_envs.household import household_hierarchy
    from csrl_envs.pickup_place_n import pickup_place_n_hierarchy

    for h in (taxi(), taxi(with_fragment=False), household_hierarchy(), pickup_place_n_hierarchy(3)):
        assert all(h.start_table(t.name) is not None for t in h.tasks)
        states = _random_states(h, 3000, seed=1)
        np.testing.assert_array_equal(h.can_start(h.tasks, states), _columns_can_start(h, states))
