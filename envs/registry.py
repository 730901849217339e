"""The one registry of the bundled environments.

Everything that lists the environments reads :data:`BUNDLED_ENVS`: the gymnasium
registrations (made when :mod:`csrl_envs` is imported), the README's and the docs index's
tables (:func:`env_table`; the README's is checked by a test and rewritten by
``python -m csrl_envs --write-readme``), the cards the docs build (``docs/conf.py``),
``csrl-train --wrapper``'s shipped wrappers (:data:`GYMNASIUM_WRAPPERS`) and the shared env
test (``tests/test_envs.py``), which runs on every entry: ``check_env`` in every render mode,
the exact optimum reproduced, every algorithm's ``predict`` on every state, CSRL learning the
optimum, the card present. Adding an environment is its module, its card and one entry here.
"""

from __future__ import annotations

import argparse
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from .coffee import CoffeeRobotEnv
from .coffee import optimal_mean_return as coffee_optimum
from .coffee import optimality_gap as coffee_gap
from .exact import TabularMDP
from .household import HouseholdEnv
from .minigrid import (
    MiniGridDoorKeyEnv, MiniGridEmptyEnv, MiniGridKeyCorridorEnv, MiniGridRedBlueDoorsEnv, MiniGridUnlockEnv, MiniGridUnlockPickupEnv,
)
from .minigrid import exact_optimum as minigrid_optimum
from .minigrid import optimality_gap as minigrid_gap
from .pickup_place import PickupPlaceEnv
from .pickup_place_n import PickupPlaceNEnv, optimal_mean_return as pickup_place_n_optimal_mean, sample_start_states


@dataclass(frozen=True)
class BundledEnv:
    """One bundled environment: what gymnasium registers and what the tables, the docs and the
    shared env test read.

    :param id: the gymnasium id (``CSRL/<Name>-v<k>``); for a gymnasium env this package gives
        a hierarchy (``Taxi-v4``), that env's own id
    :param summary: the tables' one line on what it is
    :param card: its card's page under ``docs/environments/``, without ``.md``
    :param env_class: the environment class, whose docstring is its gymnasium card (the docs
        include it in the card's page); ``None`` for a gymnasium env, whose card is the page alone
    :param entry_point: ``"module:callable"`` gymnasium makes it with; ``None``: the class
        itself, which carries its hierarchy, DBN and MAXQ hierarchy in its ``metadata``
    :param kwargs: the keyword arguments it is registered (and tested) with
    :param wrappers: for a gymnasium env: ``"module:Class"`` of the wrapper giving it a CSRL
        hierarchy and its DBN, and of the one giving it a MAXQ hierarchy (for R-MAXQ)
    :param optimum: the exact optimal mean return from the start distribution (undiscounted,
        within the time limit), to the decimals the cards and tables give
    :param optimum_text: the tables' text instead of ``optimum`` (PickupPlaceN: one per ``k``)
    :param exact_optimum: ``unwrapped env -> float``: how ``optimum`` is computed; the shared
        test checks the two agree
    :param optimality_gap: ``(model, env) -> float``: the mean shortfall from the optimal return
        of ``model.predict(deterministic=True)``'s policy over the start states (exact where the
        dynamics allow: 0 means optimal from every start), in the return the model optimizes
        where the discount changes the optimal policy
    :param gap_tolerance: the shortfall the shared test accepts (0 up to rounding for a
        deterministic env; a sampled mean for a stochastic one)
    :param learn_steps: the steps after which CSRL (its defaults, seed 0) is optimal
    :param slow: learning to the optimum takes long: that test runs under ``-m slow``
    :param slow_predict: every algorithm's ``predict`` on it takes long (DoorKey-8x8: tasks of
        575,424 states, built by each algorithm): that test runs under ``-m slow``
    :param too_large_for: algorithm classes whose models of this env do not fit this machine's
        23 GB beside the test suite (UnlockPickup: Factored R-MAX and epsilon-greedy inside the
        tasks with the true DBN passed 17 GB): the shared ``predict`` test skips them, naming them
    :param slow_exact: its exact optimum takes minutes (UnlockPickup's 20 layout models): that
        test runs under ``-m slow``
    :param goal_states: terminal feature vectors, on which ``predict`` must answer too (where
        the observation space is too large for the shared test to try every vector)
    :param observation_text: the tables' observation column instead of the space itself
    :param max_episode_steps: the ``TimeLimit`` gymnasium applies
    """

    id: str
    summary: str
    card: str
    env_class: type[gym.Env] | None
    optimality_gap: Callable[[Any, gym.Env], float]
    exact_optimum: Callable[[gym.Env], float]
    optimum: float | None = None
    optimum_text: str | None = None
    entry_point: str | None = None
    kwargs: dict[str, Any] = field(default_factory=dict)
    wrappers: tuple[str, str] | None = None
    gap_tolerance: float = 1e-9
    slow_predict: bool = False
    slow_exact: bool = False
    too_large_for: tuple[str, ...] = ()
    learn_steps: int = 20_000
    slow: bool = False
    goal_states: tuple[tuple[int, ...], ...] = ()
    observation_text: str | None = None
    max_episode_steps: int = 1000

    @property
    def registered_here(self) -> bool:
        """True for the ``CSRL/`` ids this package registers; False for a gymnasium env it wraps."""
        return self.wrappers is None

    @property
    def label(self) -> str:
        """A short name for test ids and messages: the id without namespace and version."""
        return re.sub(r"^.*/|-v\d+$", "", self.id)

    def make(self, maxq: bool = False, **kwargs: Any) -> gym.Env:
        """The environment as a user makes it (``gym.make``, plus the shipped wrapper for a
        gymnasium env; ``maxq``: the one carrying its MAXQ hierarchy)."""
        if self.registered_here:
            return gym.make(self.id, **kwargs)
        wrapper = _load(self.wrappers[1 if maxq else 0])
        return wrapper(gym.make(self.id, **kwargs))

    def carried(self, maxq: bool = False) -> dict[str, Any]:
        """What the environment carries for sb3_csrl: its ``csrl_hierarchy``, ``csrl_dbn`` and
        ``csrl_maxq_hierarchy`` metadata entries (``maxq``: of the env made for R-MAXQ)."""
        env = self.make(maxq=maxq)
        carried = {key: value for key, value in env.metadata.items() if key.startswith("csrl_")}
        env.close()
        return carried

    def spaces_text(self, env: gym.Env) -> str:
        """The tables' ``observation, actions`` column: the observation space (a long
        ``MultiDiscrete`` elided), and the number of actions."""
        if self.observation_text is not None:
            return self.observation_text
        nvec = [int(v) for v in env.observation_space.nvec]
        shown = ", ".join(map(str, nvec)) if len(nvec) <= 8 else f"{nvec[0]}, {nvec[1]}, {nvec[2]}, ..., {nvec[-1]}"
        return f"`MultiDiscrete([{shown}])`, {int(env.action_space.n)}"

    def optimum_cell(self) -> str:
        """The tables' optimal-mean-return column."""
        return self.optimum_text if self.optimum_text is not None else repr(self.optimum)


def _load(entry: str) -> Any:
    from gymnasium.envs.registration import load_env_creator

    return load_env_creator(entry)


# -- how each bundled environment's optimum is computed and checked ------------------------


def exact_model_optimum(env: gym.Env) -> float:
    """The optimal mean return of an env with an ``exact_model()`` (an :class:`~csrl_envs.ExactModel`)."""
    return env.exact_model().optimal_mean_return()


def exact_model_gap(model, env: gym.Env) -> float:
    """For an env with an ``exact_model()``: exact, from every start state, on that model (all
    states queried in one batched ``predict``)."""
    exact = env.unwrapped.exact_model()
    table = model.predict(exact.features(np.arange(exact.n_states)), deterministic=True)[0]
    return float(np.mean(exact.optimal_values()[exact.initial_states] - exact.evaluate(table)))


def _pickup_place_n_gap(model, env: gym.Env) -> float:
    """Exact, from 500 sampled starts, on the exact dynamics (:func:`~csrl_envs.pickup_place_n.transition`),
    in the model's own objective: its ``gamma``-discounted return. (With two or more objects
    the discount can prefer another tour: at gamma 0.99, 7.6% of two-object starts and 16% of
    three-object ones have a discounted optimum that is not the shortest tour.)"""
    from sb3_csrl.benchmark.metrics import policy_gaps

    starts = sample_start_states(env.unwrapped.n_objects, 500, rng=0)
    return float(np.mean(policy_gaps(model, starts, gamma=model.gamma)))


def _household_gap(model, env: gym.Env, episodes: int = 200) -> float:
    """Sampled (the moves slip): the optimum minus the mean return of ``episodes`` episodes
    from seeded starts."""
    from stable_baselines3.common.evaluation import evaluate_policy

    env.reset(seed=0)
    mean, _ = evaluate_policy(model, env, n_eval_episodes=episodes, deterministic=True)
    return env.unwrapped.optimal_mean_return() - mean


def _taxi_mdp(env: gym.Env) -> tuple[TabularMDP, np.ndarray]:
    from .taxi import decode_taxi

    mdp = TabularMDP.from_toy_text(env)
    return mdp, np.array([decode_taxi(s) for s in range(env.unwrapped.observation_space.n)])


def _taxi_optimum(env: gym.Env) -> float:
    mdp, _ = _taxi_mdp(env)
    return mdp.start_value(mdp.finite_horizon_values(200))


def _taxi_gap(model, env: gym.Env) -> float:
    """Exact, from the start distribution, on Taxi's true model (``env.unwrapped.P``)."""
    mdp, features = _taxi_mdp(env)
    policy = model.predict(features, deterministic=True)[0]
    return mdp.start_value(mdp.finite_horizon_values(200)) - mdp.start_value(mdp.finite_horizon_values(200, policy))


BUNDLED_ENVS: tuple[BundledEnv, ...] = (
    BundledEnv(
        "CSRL/PickupPlace-v0", "the robot pickup and place (10x10 taxi) of the paper's Fig. 6", "pickup_place",
        PickupPlaceEnv, entry_point="csrl_envs.pickup_place:make_pickup_place",
        optimum=-1.6361, exact_optimum=exact_model_optimum,
        optimality_gap=exact_model_gap, learn_steps=20_000,
    ),
    BundledEnv(
        "CSRL/PickupPlace2-v0", "two objects, the robot may hold both (Fig. 7)", "pickup_place_2",
        PickupPlaceNEnv, entry_point="csrl_envs.pickup_place_n:make_pickup_place_2",
        optimum=3.9121, exact_optimum=lambda env: pickup_place_n_optimal_mean(2)[0],
        optimality_gap=_pickup_place_n_gap, learn_steps=20_000, slow=True,
        goal_states=((41, 0, 2, 1, 2, 2, 3),),
    ),
    BundledEnv(
        "CSRL/PickupPlaceN-v0", "`n_objects=k` objects, k in 1..8 (default 3)", "pickup_place_n",
        PickupPlaceNEnv, entry_point="csrl_envs.pickup_place_n:make_pickup_place_n",
        optimum=13.51, optimum_text="exact per state; its mean sampled for k > 2",
        exact_optimum=lambda env: pickup_place_n_optimal_mean(env.n_objects)[0],  # k = 3: 10,000 samples
        optimality_gap=_pickup_place_n_gap, learn_steps=50_000, slow=True,
        goal_states=((41, 0, 2, 1, 2, 2, 3, 4, 2, 5),), observation_text="`1 + 3k` features, `4 + 2k`",
    ),
    BundledEnv(
        "CSRL/Household-v0", "a household robot: four rooms, ten chores, doors, slippery moves (Fig. 8)", "household",
        HouseholdEnv, entry_point="csrl_envs.household:make_household",
        optimum=238.53, exact_optimum=lambda env: env.optimal_mean_return(),
        optimality_gap=_household_gap, gap_tolerance=0.05 * 238.53, learn_steps=60_000, slow=True,
        goal_states=((204, 1, *[1] * 10),),
    ),
    BundledEnv(
        "CSRL/MiniGrid-DoorKey-5x5-v0",
        "MiniGrid's DoorKey, a new layout every reset, as symbolic features: get the key, open the door, reach the goal",
        "minigrid_doorkey", MiniGridDoorKeyEnv, kwargs={"size": 5}, max_episode_steps=250,
        optimum=0.9646, exact_optimum=minigrid_optimum,
        optimality_gap=minigrid_gap, learn_steps=1_000, goal_states=((8, 1, 0, 9, 1),),
    ),
    BundledEnv(
        "CSRL/MiniGrid-DoorKey-6x6-v0", "DoorKey-6x6: 36 layouts", "minigrid_doorkey_6x6",
        MiniGridDoorKeyEnv, kwargs={"size": 6}, max_episode_steps=360, optimum=0.9692, exact_optimum=minigrid_optimum,
        optimality_gap=minigrid_gap, learn_steps=30_000, slow=True, goal_states=((15, 1, 0, 16, 2),),
        gap_tolerance=0.0005,  # one layout's starts take a step more: MiniGrid's step-count reward (Empty-Random's entry)
    ),
    BundledEnv(
        "CSRL/MiniGrid-DoorKey-8x8-v0", "DoorKey-8x8: several hundred layouts (scored on 20 drawn)", "minigrid_doorkey_8x8",
        MiniGridDoorKeyEnv, kwargs={"size": 8}, max_episode_steps=640, optimum=0.9776, exact_optimum=minigrid_optimum,
        optimality_gap=minigrid_gap, learn_steps=300_000, slow=True, slow_predict=True, goal_states=((35, 1, 0, 36, 10),),
        gap_tolerance=0.0005,  # MiniGrid's step-count reward, as DoorKey-6x6's
    ),
    BundledEnv(
        "CSRL/MiniGrid-Unlock-v0", "MiniGrid's Unlock: get the key, open the door (64 layouts)", "minigrid_unlock",
        MiniGridUnlockEnv, max_episode_steps=288, optimum=0.9710, exact_optimum=minigrid_optimum,
        optimality_gap=minigrid_gap, learn_steps=40_000, slow=True, goal_states=((30, 0, 0, 36, 3),),
        gap_tolerance=0.0005,  # MiniGrid's step-count reward, as DoorKey-6x6's
    ),
    BundledEnv(
        "CSRL/MiniGrid-UnlockPickup-v0", "MiniGrid's UnlockPickup: get the key, open the door, put the key down, get the box",
        "minigrid_unlockpickup", MiniGridUnlockPickupEnv, max_episode_steps=288, optimum=0.9498, exact_optimum=minigrid_optimum,
        optimality_gap=minigrid_gap, learn_steps=100_000, slow=True, slow_predict=True, slow_exact=True,
        too_large_for=("FactoredRMAX", "FactoredEpsilonGreedy"),
        goal_states=((14, 0, 0, 3, 36, 2),),
        # the hierarchy's own cost, 0.0041 (the key put down beside the door), and MiniGrid's step-count
        # reward (with reward="step_cost", 0.0042 in all): the card
        gap_tolerance=0.012,
    ),
    BundledEnv(
        "CSRL/MiniGrid-RedBlueDoors-6x6-v0", "MiniGrid's RedBlueDoors: open the red door, then the blue one (16 layouts)",
        "minigrid_redbluedoors", MiniGridRedBlueDoorsEnv, max_episode_steps=720, optimum=0.9841, exact_optimum=minigrid_optimum,
        optimality_gap=minigrid_gap, learn_steps=20_000, slow=True, goal_states=((6, 0, 0, 0, 0, 0),),
    ),
    BundledEnv(
        "CSRL/MiniGrid-KeyCorridorS3R1-v0", "MiniGrid's KeyCorridorS3R1: a key behind a door, a ball behind a locked one",
        "minigrid_keycorridor", MiniGridKeyCorridorEnv, max_episode_steps=270, optimum=0.95, exact_optimum=minigrid_optimum,
        optimality_gap=minigrid_gap, learn_steps=2_000, goal_states=((3, 0, 0, 0, 2, 5, 0, 0),),
        gap_tolerance=0.0067,  # the hierarchy's own cost, 2 steps a start (recursively optimal; the card)
    ),
    BundledEnv(
        "CSRL/MiniGrid-Empty-Random-5x5-v0", "MiniGrid's Empty-Random-5x5: no hierarchy, the flat default (R-MAX)", "minigrid_empty",
        MiniGridEmptyEnv, max_episode_steps=100, optimum=0.9685, exact_optimum=minigrid_optimum,
        optimality_gap=minigrid_gap, learn_steps=1_000,
        # MiniGrid pays by the step count, which no feature holds: R-MAX's reward at the goal is
        # the mean of what it was paid there, and the flat task (no goal to reach soonest) then
        # takes longer paths from some starts; with reward="step_cost" the gap is 0
        gap_tolerance=0.0113,
    ),
    BundledEnv(
        "CSRL/Coffee-v0", "Boutilier et al.'s coffee robot, episodic: rain and the user's wish change by themselves, moves slip",
        "coffee", CoffeeRobotEnv, entry_point="csrl_envs.coffee:make_coffee", max_episode_steps=200,
        optimum=14.18, exact_optimum=coffee_optimum, optimality_gap=coffee_gap,
        # m=1 in a stochastic domain learns each pair from one sample, so CSRL's defaults are not optimal
        # here: seed 0 ends 1.54 (10.9%) below after 10,000 steps; how m trades samples against model
        # error: docs/stochastic.md (python -m csrl_envs.coffee_curves)
        learn_steps=10_000, gap_tolerance=0.15 * 14.18,
    ),
    BundledEnv(
        "Taxi-v4", "gymnasium's taxi with the README's Get/Put hierarchy and its DBN (`csrl_envs.taxi.TaxiFeatures` for R-MAXQ)", "taxi",
        None, wrappers=("csrl_envs.taxi:TaxiHierarchy", "csrl_envs.taxi:TaxiFeatures"), max_episode_steps=200,
        optimum=7.93, exact_optimum=_taxi_optimum, optimality_gap=_taxi_gap, learn_steps=15_000,
    ),
)
"""Every bundled environment, in the order the tables list them."""

GYMNASIUM_WRAPPERS: dict[str, tuple[str, str]] = {e.id: e.wrappers for e in BUNDLED_ENVS if e.wrappers}
"""gymnasium id -> the wrappers this package ships for it, ``module:callable``: the one giving it
a CSRL hierarchy and its DBN (CSRL, Factored R-MAX), and the one giving it a MAXQ hierarchy
(R-MAXQ); ``csrl-train --wrapper`` names them when such an env lacks what the algorithm needs."""


def bundled_env(env_id: str) -> BundledEnv:
    """The registry entry of ``env_id``; a ``KeyError`` listing the bundled ids otherwise."""
    for entry in BUNDLED_ENVS:
        if entry.id == env_id:
            return entry
    raise KeyError(f"{env_id!r} is not a bundled environment; they are {[e.id for e in BUNDLED_ENVS]}")


def register_envs() -> None:
    """Register every ``CSRL/`` entry with gymnasium (once: re-importing does not re-register)."""
    for entry in BUNDLED_ENVS:
        if entry.registered_here and entry.id not in gym.registry:
            cls = entry.env_class
            gym.register(
                id=entry.id, entry_point=entry.entry_point or f"{cls.__module__}:{cls.__qualname__}",
                max_episode_steps=entry.max_episode_steps, kwargs=dict(entry.kwargs),
            )


def env_table(link_prefix: str = "") -> str:
    """The Markdown table of the bundled environments (id linked to its card, what it is,
    observation and actions, optimal mean return), as the README and the docs index show it."""
    lines = ["| id | what | observation, actions | optimal mean return |", "|---|---|---|---|"]
    for entry in BUNDLED_ENVS:
        env = entry.make()
        name = f"[`{entry.id}`]({link_prefix}{entry.card}.md)"
        if not entry.registered_here:
            name += f" with `{entry.wrappers[0].replace(':', '.')}`"
        lines.append(f"| {name} | {entry.summary} | {entry.spaces_text(env)} | {entry.optimum_cell()} |")
        env.close()
    return "\n".join(lines) + "\n"


README_BEGIN, README_END = "<!-- bundled environments: begin -->", "<!-- bundled environments: end -->"
README_LINKS = "docs/environments/"


def readme_table(readme: str) -> str | None:
    """The README's table, between its two markers (``None`` when they are missing)."""
    match = re.search(re.escape(README_BEGIN) + r"\n(.*?)" + re.escape(README_END), readme, re.S)
    return match.group(1) if match else None


def main(argv: list[str] | None = None) -> None:
    """``python -m csrl_envs``: print the table of the bundled environments, or rewrite the README's with it."""
    parser = argparse.ArgumentParser(prog="python -m csrl_envs", description="Print the table of the bundled environments.")
    parser.add_argument("--write-readme", metavar="PATH", nargs="?", const="README.md", help="rewrite the table in PATH")
    args = parser.parse_args(argv)
    table = env_table(README_LINKS)
    if args.write_readme is None:
        print(table, end="")
        return
    path = Path(args.write_readme)
    text = path.read_text()
    if readme_table(text) is None:
        raise SystemExit(f"{path} has no {README_BEGIN} ... {README_END} markers around its table")
    start, end = text.index(README_BEGIN) + len(README_BEGIN) + 1, text.index(README_END)
    path.write_text(text[:start] + table + text[end:])
    print(f"{path}: the table of {len(BUNDLED_ENVS)} bundled environments written")
