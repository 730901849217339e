"""R-MAXQ (Jong & Stone 2008) as an SB3 algorithm: composite models, specs, learning, save/load."""


import pathlib

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv

import sb3_csrl  # noqa: F401  (registers the environments)
from csrl_envs import household, pickup_place, pickup_place_n
from csrl_envs.pickup_place import pickup_place_exact_model
from sb3_csrl import CSRL, RMAXQ, HierarchyError, MaxQHierarchy, MaxQTask, TabularPolicy
from sb3_csrl.benchmark.metrics import is_optimal
from csrl_envs.taxi import TaxiFeatures, taxi_decode, taxi_maxq_hierarchy
from sb3_csrl.rmaxq import END, RMAXQCore

from conftest import assert_same_state, learned_state

ENV_ID = "CSRL/PickupPlace-v0"
DATA = pathlib.Path(__file__).parent / "data"
GAMMA = 0.9

# -- composite models: the R-MAXQ equations on a hand-computed chain ------------------------------
#
# States x = 0..3 on a chain; task "go" (children left, right) ends at x = 3. The root has
# "go" and "left". Learned models (m = 2, two samples each):
#   right: 0 -> 1 (r -1, -1); 1 -> 2 or stays at 1 (r -1, -3: mean -2); 2 -> 3 (r 5, 5)
#   left:  x -> max(x - 1, 0), r -1
# Discount folded in: P_a(s'|s) = 0.9 * empirical probability.


def chain_hierarchy() -> MaxQHierarchy:
    return MaxQHierarchy(
        features={"x": 4},
        actions=["left", "right"],
        tasks=[MaxQTask("root", ["go", "left"]), MaxQTask("go", ["left", "right"], terminal={"x": 3})],
        r_max=1.0,
    )


def chain_core(right_at_2=((3, 5.0, False), (3, 5.0, False))) -> RMAXQCore:
    core = RMAXQCore(chain_hierarchy(), m=2, gamma=GAMMA, r_max=1.0)
    LEFT, RIGHT = 0, 1
    for s in range(3):
        for _ in range(2):
            core.observe([s], LEFT, -1.0, [max(s - 1, 0)], False)
    for _ in range(2):
        core.observe([0], RIGHT, -1.0, [1], False)
    core.observe([1], RIGHT, -1.0, [2], False)
    core.observe([1], RIGHT, -3.0, [1], False)
    for nxt, r, terminated in right_at_2:
        core.observe([2], RIGHT, r, [nxt], terminated)
    return core


def test_composite_model_of_a_chain_matches_the_hand_computation():
    core = chain_core()
    # Policy "right" everywhere (left is worse in every state, checked below). By hand:
    # R_go(2) = 5;  R_go(1) = -2 + 0.45 R_go(2) + 0.45 R_go(1) = 0.25 / 0.55
    # R_go(0) = -1 + 0.9 R_go(1)
    # P_go(3|2) = 0.9;  P_go(3|1) = 0.45 P_go(3|2) + 0.45 P_go(3|1) = 0.405 / 0.55;  P_go(3|0) = 0.9 P_go(3|1)
    r2, p2 = 5.0, 0.9
    r1, p1 = 0.25 / 0.55, 0.405 / 0.55
    r0, p0 = -1 + 0.9 * r1, 0.9 * p1
    for x, (r, p) in enumerate([(r0, p0), (r1, p1), (r2, p2)]):
        reward, exits = core.composite_model("go", [x])
        assert reward == pytest.approx(r, abs=1e-12), x
        assert exits.keys() == {(3,)}
        assert exits[(3,)] == pytest.approx(p, abs=1e-12), x
    assert (r0, r1, p0, p1) == pytest.approx((-0.5909090909, 0.4545454545, 0.6627272727, 0.7363636364))
    # The greedy child of "go" is "right" (index 1) in every non-terminal state: left is worse.
    assert [core.choice["go"][x] for x in range(3)] == [1, 1, 1]
    assert -1 + 0.9 * r0 < r1 and -1 + 0.9 * r1 < r2  # left from 1 and from 2
    with pytest.raises(ValueError, match="terminal"):
        core.composite_model("go", [3])


def test_the_root_uses_the_composite_model_and_descends_to_a_primitive():
    core = chain_core()
    v_max = 1.0 / (1 - GAMMA)
    # x = 3: "go" is terminal, and "left" was never tried there: optimistic, worth V_max.
    assert core.composite_model("root", [3]) == (pytest.approx(v_max), {})
    # x = 0: the root's "go" earns R_go(0) and reaches x = 3 with P_go(3|0) (discount folded in).
    r_go, exits = core.composite_model("go", [0])
    root_value, root_exits = core.composite_model("root", [0])
    assert root_value == pytest.approx(r_go + exits[(3,)] * v_max, abs=1e-12)
    assert root_exits == {}  # the root ends with the episode only
    # Hierarchically greedy: root -> go -> right in 0..2, root -> left in 3.
    np.testing.assert_array_equal(core.greedy_actions(np.array([[0], [1], [2], [3]])), [1, 1, 1, 0])


def test_unknown_pairs_are_optimistic_and_the_episode_end_is_worth_nothing():
    core = RMAXQCore(chain_hierarchy(), m=2, gamma=GAMMA, r_max=1.0)
    assert core.composite_model("go", [2]) == (pytest.approx(10.0), {})  # R_max / (1 - gamma), no exit
    # One sample of right at 2 ends the episode, the other reaches 3: the END half drops out of P.
    core = chain_core(right_at_2=((3, 5.0, False), (3, 7.0, True)))
    reward, exits = core.composite_model("go", [2])
    assert reward == pytest.approx(6.0) and exits == {(3,): pytest.approx(0.45)}
    # One sample only (m = 2): right at 2 is unknown, so 2 is worth V_max and right is taken there.
    core = chain_core(right_at_2=((3, 5.0, False),))
    assert core.composite_model("go", [2]) == (pytest.approx(10.0), {})
    r1, exits1 = core.composite_model("go", [1])
    # R_go(1) = -2 + 0.45 * 10 + 0.45 R_go(1); the optimistic pair is no exit.
    assert r1 == pytest.approx(2.5 / 0.55) and exits1 == {}


def test_incremental_models_equal_models_recomputed_from_the_counts():
    """Invalidation is complete: during learning, a core rebuilt from the counts alone agrees."""
    model = RMAXQ(TaxiFeatures(gym.make("Taxi-v4")), seed=0)
    states = np.array([taxi_decode(s) for s in range(500)])
    for chunk in range(6):
        model.learn(500, reset_num_timesteps=chunk == 0)
        fresh = RMAXQCore(model.maxq_hierarchy, model.m, model.gamma, model.r_max)
        fresh.load_state_dict(model.core.state_dict())
        np.testing.assert_array_equal(fresh.greedy_actions(states), model.core.greedy_actions(states))
        for task in model.core.order:
            assert model.core.value[task].keys() == fresh.value[task].keys(), task
            for s, v in model.core.value[task].items():
                assert fresh.value[task][s] == pytest.approx(v, rel=1e-9, abs=1e-9), (chunk, task, s)
    stats = model.core.stats()
    assert stats["invalidated_blocks"] > 0 and sum(map(len, model.core.dependents.values())) > 0



def _shaped_maxq():
    """Pickup and place's MAXQ hierarchy with a pseudo-reward of 1 on every navigate_t and on get."""
    from csrl_envs.pickup_place import maxq_hierarchy

    spec = maxq_hierarchy().to_dict()
    for task in spec["tasks"]:
        if task["name"].startswith("navigate_") or task["name"] == "get":
            task["pseudo_reward"] = 1.0
    return MaxQHierarchy.from_dict(spec)


SINGLE_STATE_CASES = {
    "pickup_place": lambda: (RMAXQ(ENV_ID, m=5, seed=0), 4000),
    "full_states": lambda: (RMAXQ(ENV_ID, m=2, seed=1, state_abstraction=False), 1200),
    "pseudo_rewards": lambda: (RMAXQ(gym.make(ENV_ID, sparse=True), m=1, maxq_hierarchy=_shaped_maxq(), seed=0), 3000),
    "slippery": lambda: (RMAXQ(gym.make("FrozenLake-v1", is_slippery=True), m=3, seed=0, maxq_hierarchy=MaxQHierarchy(
        {"cell": 16}, ["left", "down", "right", "up"], [MaxQTask("root", ["left", "down", "right", "up"])], r_max=1.0)), 3000),
}


@pytest.mark.parametrize("case", list(SINGLE_STATE_CASES))
def test_one_state_envelopes_solve_as_the_general_solver_does(case, monkeypatch):
    """``RMAXQCore._solve_one`` (an envelope of one state, in plain Python) caches what
    ``_solve_envelope`` caches for it: learning with and without it gives the same values (to
    rounding), choices, exit distributions, value-iteration sweeps and policies, on the learner
    and its deployment copy; with pseudo-rewards and stochastic outcomes too."""
    runs, taken = [], []
    real = RMAXQCore._solve_one

    def counted(self, *args):
        done = real(self, *args)
        taken.append(done)
        return done

    for fast in (True, False):
        monkeypatch.setattr(RMAXQCore, "_solve_one", counted if fast else (lambda self, *args: False))
        model, steps = SINGLE_STATE_CASES[case]()
        model.learn(steps)
        states = np.stack(np.meshgrid(*[np.arange(n) for n in model.core.nvec], indexing="ij"), -1).reshape(-1, len(model.core.nvec))
        states = states[np.random.default_rng(0).permutation(len(states))[:1500]]  # queried: solved where learning did not
        deploy = model.predict(states, deterministic=True)[0]
        runs.append((model.core, model.core._deployed[1], model.predict(states)[0], deploy))
    assert sum(taken) >= 10  # the one-state path was taken
    (fast, fast_twin, fast_explore, fast_deploy), (general, general_twin, explore, deploy) = runs
    np.testing.assert_array_equal(fast_explore, explore)
    np.testing.assert_array_equal(fast_deploy, deploy)
    for mine, theirs in ((fast, general), (fast_twin, general_twin)):
        assert (mine.solves, mine.sweeps, mine.policy_iterations) == (theirs.solves, theirs.sweeps, theirs.policy_iterations)
        for task in theirs.order:
            assert mine.value[task].keys() == theirs.value[task].keys(), task
            assert mine.choice[task] == theirs.choice[task], task
            for s, v in theirs.value[task].items():
                assert mine.value[task][s] == pytest.approx(v, rel=1e-12, abs=1e-12), (task, s)
                (xs, ps), (ys, qs) = mine.exits[task][s], theirs.exits[task][s]
                assert xs == ys and np.allclose(ps, qs, rtol=1e-12, atol=1e-15), (task, s)
            for s, v in theirs.pvalue.get(task, {}).items():
                assert mine.pvalue[task][s] == pytest.approx(v, rel=1e-12, abs=1e-12), (task, s)
        assert mine.dependents == theirs.dependents


# -- MAXQ specs ------------------------------------------------------------------------------


def test_bundled_specs_match_their_envs_and_round_trip_through_json():
    specs = [
        (pickup_place.maxq_hierarchy(), gym.make(ENV_ID)),
        (pickup_place_n.maxq_hierarchy(2), gym.make("CSRL/PickupPlace2-v0")),
        (taxi_maxq_hierarchy(), TaxiFeatures(gym.make("Taxi-v4"))),
    ]
    for spec, env in specs:
        spec.check_observation_space(env.observation_space)
        spec.check_action_space(env.action_space)
        assert MaxQHierarchy.from_json(spec.to_json()).to_dict() == spec.to_dict()
        assert spec.task_names[0] == "root"
    h = pickup_place.maxq_hierarchy()
    assert h.task("get").children == ["pickup", *(f"navigate_{t}" for t in "YRGBWMCP")]
    assert h.task("navigate_P").terminal == {"robot": 9}  # P is cell (9, 0)
    assert h.parents("navigate_Y") == ["get", "put"]


def test_taxi_features_decode_like_taxi():
    env = TaxiFeatures(gym.make("Taxi-v4"))
    obs, _ = env.reset(seed=4)
    assert tuple(obs) == tuple(env.unwrapped.decode(env.unwrapped.s))
    for s in (0, 123, 499):
        assert taxi_decode(s) == tuple(env.unwrapped.decode(s))


def spec(tasks, features=None, actions=("a", "b")):
    return MaxQHierarchy(features or {"x": 3, "y": 2}, list(actions), tasks)


@pytest.mark.parametrize(
    ("tasks", "match"),
    [
        ([MaxQTask("root", ["t"]), MaxQTask("t", ["a"], terminal={"z": 1})], "task 't' terminal: unknown feature 'z'"),
        ([MaxQTask("root", ["t"]), MaxQTask("t", ["a"], terminal={"x": 3})], "task 't' terminal: value 3 of feature 'x'"),
        ([MaxQTask("root", ["t", "c"]), MaxQTask("t", ["a"], terminal={"x": 1})], "task 'root': unknown child 'c'"),
        ([MaxQTask("root", ["t"]), MaxQTask("t", ["u"], terminal={"x": 1}), MaxQTask("u", ["t"], terminal={"y": 1})], "cycle: t -> u -> t"),
        ([MaxQTask("root", ["a"], terminal={"x": 1})], "root task 'root' has a terminal condition"),
        ([MaxQTask("root", ["t"]), MaxQTask("t", ["a"])], "task 't' has no terminal condition"),
        ([MaxQTask("root", ["a"]), MaxQTask("a", ["b"], terminal={"x": 1})], "task 'a' has the name of a primitive action"),
        ([MaxQTask("root", ["a"]), MaxQTask("lost", ["b"], terminal={"x": 1})], r"tasks \['lost'\] are not reachable"),
        ([MaxQTask("main", ["a"])], "root task 'root' is not among the tasks"),
        ([MaxQTask("root", [])], "task 'root' has no children"),
        ([MaxQTask("root", ["t"]), MaxQTask("t", ["a"], terminal={"x": 1}, features=["x", "w"])], r"task 't': features \['x', 'w'\] name unknown"),
        ([MaxQTask("root", ["t"]), MaxQTask("t", ["a"], terminal={"x": 1}, features=["y"])], "task 't' terminal: feature 'x' is not among the relevant features"),
        ([MaxQTask("root", ["t"], features=["x"]), MaxQTask("t", ["a"], terminal={"x": 1}, features=["x", "y"])],
         r"task 't' is a child of 'root' but has features \['y'\] that 'root' does not have"),
    ],
)
def test_bad_specs_name_the_culprit(tasks, match):
    with pytest.raises(HierarchyError, match=match):
        spec(tasks)


def test_spec_disagreeing_with_the_env_is_refused():
    bad = pickup_place.maxq_hierarchy().to_dict()
    bad["features"]["robot"] = 99
    with pytest.raises(HierarchyError, match="'robot' has 99 values"):
        RMAXQ(ENV_ID, maxq_hierarchy=bad)
    with pytest.raises(HierarchyError, match="no MAXQ hierarchy"):
        RMAXQ(gym.make("FrozenLake-v1"))


def test_household_cannot_be_expressed_in_maxq():
    with pytest.raises(HierarchyError, match="MAXQ cannot express the household's indoor navigation"):
        household.maxq_hierarchy()
    with pytest.raises(HierarchyError, match="fragment with no terminating states"):
        RMAXQ("CSRL/Household-v0")


def test_raw_taxi_asks_for_its_features():
    with pytest.raises(HierarchyError, match="TaxiFeatures"):
        RMAXQ("Taxi-v4")


# -- learning ----------------------------------------------------------------------------------


def taxi_tables():
    P = gym.make("Taxi-v4").unwrapped.P
    nxt, rew, term = np.zeros((500, 6), dtype=np.int64), np.zeros((500, 6)), np.zeros((500, 6), dtype=bool)
    for s in range(500):
        for a in range(6):
            ((_, s2, r, t),) = P[s][a]
            nxt[s, a], rew[s, a], term[s, a] = s2, r, t
    return nxt, rew, term


def taxi_greedy_is_optimal(model: RMAXQ) -> bool:
    """The greedy policy's return from every start state equals value iteration's on Taxi's own P."""
    nxt, rew, term = taxi_tables()
    starts = np.flatnonzero(gym.make("Taxi-v4").unwrapped.initial_state_distrib > 0)
    values = np.zeros(500)
    for _ in range(200):
        values = (rew + np.where(term, 0.0, values[nxt])).max(axis=1)
    policy = model.predict(np.array([taxi_decode(s) for s in range(500)]))[0]
    returns, states, alive = np.zeros(len(starts)), starts.copy(), np.arange(len(starts))
    for _ in range(200):
        a = policy[states]
        returns[alive] += rew[states, a]
        keep = ~term[states, a]
        states, alive = nxt[states, a][keep], alive[keep]
    return len(alive) == 0 and np.allclose(returns, values[starts])


@pytest.mark.parametrize(("state_abstraction", "early", "late"), [
    (True, 1_000, 4_000), pytest.param(False, 4_000, 15_000, marks=pytest.mark.slow),  # over full states: 11 s
])  # fmt: skip
def test_learns_the_optimal_taxi_policy(state_abstraction, early, late):
    """With Dietterich's abstraction (the default) R-MAXQ is optimal sooner: it learns the moves
    once for every passenger and destination."""
    model = RMAXQ(TaxiFeatures(gym.make("Taxi-v4")), seed=0, state_abstraction=state_abstraction)  # m = 5
    model.learn(early)
    assert not taxi_greedy_is_optimal(model)  # still exploring: the check can fail
    model.learn(late - early, reset_num_timesteps=False)
    assert taxi_greedy_is_optimal(model)


@pytest.mark.slow  # 23 s; by default R-MAXQ reaching the pickup-and-place optimum is test_goal_directed.py's (m=1, pseudo-rewards)
def test_learns_the_optimal_pickup_place_policy_with_state_abstraction():
    """The paper's R-MAXQ: each task over its relevant features (about 2,000 parent-action pairs
    to explore m = 5 times instead of 56,000)."""
    exact = pickup_place_exact_model()
    stop = StopWhenOptimal(exact, check_every=2000)
    model = RMAXQ(ENV_ID, seed=1).learn(200_000, callback=stop)
    assert stop.optimal_at is not None and is_optimal(model, exact, stop.optimal)
    assert model.core.stats()["known_pairs"] <= 2_000


def test_an_abstraction_that_drops_a_needed_feature_learns_a_mixture():
    """Put without the destination among its features: a dropoff's model (over the cell and the
    passenger) is then the empirical mixture over the destinations it was tried with, as the
    docstring says (not refused: the spec is consistent, only unsafe), and the policy cannot be
    optimal: it cannot tell where to drop."""
    spec = taxi_maxq_hierarchy().to_dict()
    for task in spec["tasks"]:
        if task["name"] == "put":
            task["features"] = ["row", "col", "passenger"]
    unsafe = MaxQHierarchy.from_dict(spec)
    model = RMAXQ(TaxiFeatures(gym.make("Taxi-v4")), maxq_hierarchy=unsafe, seed=0).learn(15_000)
    put = model.core.space["put"]
    dropoff = unsafe.action_index("dropoff")
    mixed = [
        key for key, counts in model.core.models[put.features].next_counts.items()
        if key % unsafe.n_actions == dropoff and END in counts and len(counts) > 1
    ]
    assert mixed  # somewhere a dropoff both ended the episode and did not: the destination decided
    assert not taxi_greedy_is_optimal(model)


def test_a_loaded_model_saved_before_state_abstraction_predicts_as_it_did():
    model = RMAXQ.load(DATA / "rmaxq_format1_pickup_place.zip")
    assert not model.state_abstraction
    states, actions = np.load(DATA / "rmaxq_format1_states.npy"), np.load(DATA / "rmaxq_format1_actions.npy")
    np.testing.assert_array_equal(model.predict(states)[0], actions)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [1, 2])
def test_learns_the_optimal_taxi_policy_other_seeds(seed):
    model = RMAXQ(TaxiFeatures(gym.make("Taxi-v4")), seed=seed).learn(25_000)
    assert taxi_greedy_is_optimal(model)


class StopWhenOptimal(BaseCallback):
    """Stop training at the first check (every ``check_every`` steps) where the greedy policy is optimal."""

    def __init__(self, exact, check_every):
        super().__init__()
        self.exact, self.optimal, self.check_every = exact, exact.optimal_values(), check_every
        self.optimal_at = None

    def _on_step(self):
        if self.num_timesteps % self.check_every == 0 and is_optimal(self.model, self.exact, self.optimal):
            self.optimal_at = self.num_timesteps
            return False
        return True


@pytest.mark.slow
def test_learns_the_optimal_pickup_place_policy_over_full_states():
    """Full-state R-MAX models: every reachable (state, action) pair (56,000) is explored m = 5
    times, about 305,000 steps (some 4 minutes)."""
    exact = pickup_place_exact_model()
    stop = StopWhenOptimal(exact, check_every=5000)
    model = RMAXQ(ENV_ID, seed=0, state_abstraction=False).learn(400_000, callback=stop)
    assert stop.optimal_at is not None and is_optimal(model, exact, stop.optimal)
    assert model.core.stats()["known_pairs"] <= 56_000


def test_pickup_place_policy_is_not_optimal_early():
    exact = pickup_place_exact_model()
    model = RMAXQ(ENV_ID, seed=0).learn(500)
    assert not is_optimal(model, exact, exact.optimal_values())
    assert model.core.greedy_actions(exact.features(np.arange(exact.n_states))).shape == (exact.n_states,)


def test_a_one_level_hierarchy_is_flat_rmax_on_a_discrete_observation():
    flat = MaxQHierarchy({"cell": 16}, ["left", "down", "right", "up"], [MaxQTask("root", ["left", "down", "right", "up"])], r_max=1.0)
    env = gym.make("FrozenLake-v1", is_slippery=False)
    model = RMAXQ(env, maxq_hierarchy=flat, m=1, seed=0).learn(2000)
    mean, _ = evaluate_policy(model, Monitor(gym.make("FrozenLake-v1", is_slippery=False)), n_eval_episodes=2)
    assert mean == 1.0
    assert np.ndim(model.predict(0)[0]) == 0 and model.predict(np.arange(16))[0].shape == (16,)


def test_two_objects_run():
    model = RMAXQ("CSRL/PickupPlace2-v0", seed=0).learn(600)
    assert model.core.stats()["visited_pairs"] > 0
    assert model.maxq_hierarchy.task("get_2").children[0] == "pickup_2"


# -- finished states: where the root has no available child ---------------------------------------
#
# A root with composite children only is finished where every child is: there it has nothing to
# choose (every object delivered in CSRL/PickupPlace2-v0). Such a state is an exit of the root,
# worth 0 like the end of the episode; a query returns RMAXQCore.FINISHED_ACTION (0) there.


def finishing_hierarchy() -> MaxQHierarchy:
    """x = 0..3; "up" (right) ends at 3, "down" (left) at 0 and 3: at x = 3 both are finished."""
    return MaxQHierarchy(
        features={"x": 4},
        actions=["left", "right"],
        tasks=[
            MaxQTask("root", ["up", "down"]),
            MaxQTask("up", ["right"], terminal={"x": 3}),
            MaxQTask("down", ["left"], terminal={"x": [0, 3]}),
        ],
        r_max=1.0,
    )


def finishing_core() -> RMAXQCore:
    """Every pair known (m = 1): left x -> x - 1 (r -1), right x -> x + 1 (r -1; 5 from 2 to 3);
    reaching 3 does not end the episode in the counts (an env that fails to, or a mixture)."""
    core = RMAXQCore(finishing_hierarchy(), m=1, gamma=GAMMA, r_max=1.0)
    for x in range(1, 4):
        core.observe([x], 0, -1.0, [x - 1], False)
    for x in range(3):
        core.observe([x], 1, 5.0 if x == 2 else -1.0, [x + 1], False)
    return core


def test_a_finished_state_is_an_exit_of_the_root_worth_nothing():
    core = finishing_core()
    # By hand: R_up(2) = 5, P_up(3|2) = 0.9; R_up(0) = -1 + 0.9 (-1 + 0.9 * 5) = 2.15.
    # R_down(2) = -1 + 0.9 * -1 = -1.9, P_down(0|2) = 0.81. The root at 2: up earns 5 and exits
    # at 3 (finished: worth 0); down earns -1.9 + 0.81 * V_root(0), V_root(0) = R_up(0) = 2.15.
    assert -1.9 + 0.81 * 2.15 < 5.0
    reward, exits = core.composite_model("root", [2])
    assert reward == pytest.approx(5.0, abs=1e-12) and exits == {(3,): pytest.approx(0.9, abs=1e-12)}
    assert core.composite_model("root", [0]) == (pytest.approx(2.15, abs=1e-12), {(3,): pytest.approx(0.729, abs=1e-12)})
    with pytest.raises(ValueError, match="no child of it is available"):
        core.composite_model("root", [3])


def test_queries_are_total_where_the_root_has_no_available_child():
    core = finishing_core()
    before = {k: v.numpy().copy() for k, v in core.state_dict().items()}
    states = np.array([[3], [0], [1], [2], [3]])
    np.testing.assert_array_equal(core.greedy_actions(states), [RMAXQCore.FINISHED_ACTION, 1, 1, 1, RMAXQCore.FINISHED_ACTION])
    np.testing.assert_array_equal(core.deployed_actions(states), [RMAXQCore.FINISHED_ACTION, 1, 1, 1, RMAXQCore.FINISHED_ACTION])
    np.testing.assert_array_equal(core.greedy_actions(np.array([[3], [3]])), [0, 0])  # no state left to plan
    assert_same_state(before, {k: v.numpy().copy() for k, v in core.state_dict().items()})
    # Learning never acts there: the env should have ended the episode.
    with pytest.raises(HierarchyError, match=r"no available child in state \{'x': 3\}.*the episode did not end"):
        core.act([3])
    assert core.act([2]) == 1


class NoEnd(gym.Env):
    """x = 0..3, left / right, never terminates (not even at 3, where the hierarchy is finished)."""

    observation_space = gym.spaces.Discrete(4)
    action_space = gym.spaces.Discrete(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x = 2
        return self.x, {}

    def step(self, action):
        self.x = min(3, self.x + 1) if action == 1 else max(0, self.x - 1)
        return self.x, -1.0, False, False, {}


def test_learning_where_the_env_does_not_end_a_finished_hierarchy_says_so():
    model = RMAXQ(NoEnd(), maxq_hierarchy=finishing_hierarchy(), m=1, seed=0)
    with pytest.raises(HierarchyError, match="the episode did not end"):
        model.learn(50)
    assert model.num_timesteps == 1  # 2 -> 3 by the optimistic right; the step at 3 is refused
    assert model.predict(3)[0] == RMAXQCore.FINISHED_ACTION


def pickup_place_n_states() -> np.ndarray:
    """Every robot cell and status pair of CSRL/PickupPlace2-v0 for a few object and destination
    landmarks (shared ones too), so every finished state (both delivered) of those landmarks."""
    landmarks = [(0, 1, 2, 3), (4, 5, 4, 6), (7, 0, 7, 0), (3, 2, 1, 2)]  # object_1, destination_1, object_2, destination_2
    return np.array([
        [robot, o1, s1, d1, o2, s2, d2]
        for o1, d1, o2, d2 in landmarks for robot in range(100) for s1 in range(3) for s2 in range(3)
    ])


def pickup_place_states() -> np.ndarray:
    exact = pickup_place_exact_model()
    return exact.features(np.arange(exact.n_states))


def nowhere(states: np.ndarray) -> np.ndarray:
    return np.zeros(len(states), dtype=bool)


def both_delivered(states: np.ndarray) -> np.ndarray:
    return (states[:, 2] == pickup_place_n.DELIVERED) & (states[:, 5] == pickup_place_n.DELIVERED)


# env, its states, where its root is finished (independently of the code), steps to learn
TOTAL_CASES = {
    "pickup_place": (lambda: gym.make(ENV_ID), pickup_place_states, nowhere, 1_000),
    "taxi": (lambda: TaxiFeatures(gym.make("Taxi-v4")), lambda: np.array([taxi_decode(s) for s in range(500)]), nowhere, 2_000),
    "pickup_place_2": (lambda: gym.make("CSRL/PickupPlaceN-v0", n_objects=2), pickup_place_n_states, both_delivered, 1_000),
}


@pytest.mark.parametrize("case", list(TOTAL_CASES))
def test_predict_is_total_and_pure_on_every_state(case):
    """Every state of every bundled env R-MAXQ can run (a sample of CSRL/PickupPlace2-v0's 3.7
    million, with every status pair), goal and terminal states included, before and after some
    learning: an action of the action space, both modes, and the learner unchanged.
    (CSRL/Household-v0 has no MAXQ hierarchy: ``test_household_cannot_be_expressed_in_maxq``.)"""
    make_env, make_states, where_finished, steps = TOTAL_CASES[case]
    model = RMAXQ(make_env(), seed=0)
    states = make_states()
    finished = where_finished(states)
    for learn in (0, steps):
        if learn:
            model.learn(learn, reset_num_timesteps=False)
        before, timesteps = learned_state(model), model.num_timesteps
        for deterministic in (True, False):
            actions, _ = model.predict(states, deterministic=deterministic)
            assert actions.shape == (len(states),) and actions.dtype.kind == "i"
            assert all(model.action_space.contains(int(a)) for a in np.unique(actions))
            assert (actions[finished] == 0).all()  # the documented action where the hierarchy is finished
            for state in states[finished][:3]:  # one observation at a time too
                assert model.predict(state, deterministic=deterministic)[0] == 0
        assert_same_state(before, learned_state(model))
        assert model.num_timesteps == timesteps


# -- the SB3 interface -------------------------------------------------------------------------


@pytest.fixture(scope="module")
def trained():
    """A Taxi model trained for a few thousand steps (shared, not modified by the tests)."""
    return RMAXQ(TaxiFeatures(gym.make("Taxi-v4")), seed=1).learn(3000)


def taxi_states() -> np.ndarray:
    return np.array([taxi_decode(s) for s in range(500)])


def test_constructor_forms():
    assert isinstance(RMAXQ(ENV_ID).policy, TabularPolicy)
    assert isinstance(RMAXQ("TabularPolicy", ENV_ID).policy, TabularPolicy)
    model = RMAXQ(TabularPolicy, DummyVecEnv([lambda: gym.make(ENV_ID)]), m=2, gamma=0.9)
    assert (model.m, model.gamma, model.r_max) == (2, 0.9, 20.0)
    assert model.core.v_max == pytest.approx(200.0)


@pytest.mark.parametrize(("kwargs", "match"), [({"m": 0}, "m "), ({"m": 2.5}, "m "), ({"gamma": 1.0}, "gamma")])
def test_bad_parameters(kwargs, match):
    with pytest.raises(ValueError, match=match):
        RMAXQ(ENV_ID, **kwargs)


def test_foreign_zips_are_refused(tmp_path, trained):
    trained.save(tmp_path / "rmaxq.zip")
    with pytest.raises(ValueError, match="not a CSRL model"):
        CSRL.load(tmp_path / "rmaxq.zip")
    CSRL(ENV_ID).save(tmp_path / "csrl.zip")
    with pytest.raises(ValueError, match="not an R-MAXQ model"):
        RMAXQ.load(tmp_path / "csrl.zip")
    junk = tmp_path / "junk.zip"
    junk.write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="not a readable saved model"):
        RMAXQ.load(junk)
