"""An episodic coffee robot after Boutilier, Dearden & Goldszmidt (1995): a small stochastic, factored domain.

The module has the environment (:class:`CoffeeRobotEnv`, registered as ``CSRL/Coffee-v0``), its
exact model (:func:`coffee_mdp`: every transition probability, the start distribution), the
exact undiscounted return of any deterministic policy within the time limit
(:func:`policy_return`, :func:`optimality_gap`), a hierarchy a user would write for it
(:func:`coffee_hierarchy`), its true DBN and MAXQ hierarchy. ``python -m csrl_envs.coffee_curves``
(:mod:`csrl_envs.coffee_curves`) measures CSRL on it.
"""

from __future__ import annotations

import itertools
from functools import lru_cache
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces, utils

from .exact import TabularMDP
from .state_env import FeatureVectorEnv
from .render import DONE, OUTLINE, PENDING, RENDER_MODES, ROBOT, Grid, check_render_mode, draw_robot, fill_rect, render, text_picture

if TYPE_CHECKING:  # pragma: no cover
    from sb3_csrl.hierarchy import Hierarchy
    from sb3_csrl.maxq import MaxQHierarchy

N_LOCATIONS = 6
OFFICE, SHOP = 0, N_LOCATIONS - 1
STREET = tuple(range(1, N_LOCATIONS - 1))  # outdoors: rain makes an unprotected robot wet here
LOCATION_NAMES = ["office", *(f"street {i}" for i in STREET), "coffee shop"]

#: Observation features, in observation order, with their cardinalities.
FEATURES = {"location": N_LOCATIONS, "raining": 2, "umbrella": 2, "wet": 2, "robot_coffee": 2, "user_wants": 2}
NVEC = tuple(FEATURES.values())
LOCATION, RAINING, UMBRELLA, WET, ROBOT_COFFEE, USER_WANTS = range(len(FEATURES))

#: Action names; the position in the list is the action id.
ACTION_NAMES = ["go_office", "go_shop", "get_umbrella", "buy_coffee", "deliver_coffee"]
GO_OFFICE, GO_SHOP, GET_UMBRELLA, BUY_COFFEE, DELIVER_COFFEE = range(len(ACTION_NAMES))
MOVES = ("go_office", "go_shop")

REWARD_STEP = -1.0
REWARD_WRONG = -5.0
REWARD_DELIVERED = 40.0
WET_PENALTY = 20.0
MAX_EPISODE_STEPS = 200


def _check_probability(name: str, value: Any, upper_open: bool = False) -> float:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name} must be a number in [0, 1{')' if upper_open else ']'}, got {value!r}")
    value = float(value)
    if not (0.0 <= value < 1.0 if upper_open else 0.0 <= value <= 1.0):
        raise ValueError(f"{name} must be in [0, 1{')' if upper_open else ']'}, got {value!r}")
    return value


def transition(state: Any, action: int, slip: float = 0.1, rain_change: float = 0.1,
               wish_change: float = 0.1) -> list[tuple[float, tuple[int, ...], float, bool]]:  # fmt: skip
    """The exact distribution of one step: ``[(probability, next state, reward, terminated), ...]``
    with distinct next states and positive probabilities summing to 1.

    Every factor follows the DBN (:func:`coffee_dbn`): the location (a move that does not slip),
    the umbrella, the robot's coffee (the action's effect), the rain and the user's wish (each
    flips by itself with its probability), wet (set when the robot starts the step in the street,
    in the rain, without an umbrella) change independently given the state before the step.
    """
    s = tuple(int(v) for v in np.asarray(state, dtype=np.int64).reshape(-1))
    if len(s) != len(NVEC) or any(not 0 <= v < n for v, n in zip(s, NVEC)):
        raise ValueError(f"invalid state {state!r}: must be {len(NVEC)} values in MultiDiscrete({list(NVEC)})")
    a = int(action)
    if not 0 <= a < len(ACTION_NAMES):
        raise ValueError(f"invalid action {action!r}: must be in 0..{len(ACTION_NAMES) - 1}")
    location, raining, umbrella, wet, coffee, wants = s
    reward, terminated = REWARD_STEP, False
    moved = [(1.0, location)]
    new_umbrella, new_coffee = umbrella, coffee
    if a in (GO_OFFICE, GO_SHOP):
        target = min(max(location + (1 if a == GO_SHOP else -1), OFFICE), SHOP)
        if target != location:
            moved = [(1.0 - slip, target), (slip, location)]
    elif a == GET_UMBRELLA:
        if location == OFFICE and not umbrella:
            new_umbrella = 1
        else:
            reward = REWARD_WRONG
    elif a == BUY_COFFEE:
        if location == SHOP and not coffee:
            new_coffee = 1
        else:
            reward = REWARD_WRONG
    else:  # deliver_coffee
        if location == OFFICE and coffee and wants:
            new_coffee, terminated = 0, True
            reward = REWARD_DELIVERED - (WET_PENALTY if wet else 0.0)
        elif not (location == OFFICE and coffee):
            reward = REWARD_WRONG
        # at the office with coffee the user does not want yet: refused, a step's cost
    new_wet = 1 if wet or (location in STREET and raining and not umbrella) else 0
    rain = [(1.0 - rain_change, raining), (rain_change, 1 - raining)]
    wish = [(1.0 - wish_change, wants), (wish_change, 1 - wants)]
    out: dict[tuple[int, ...], float] = {}
    for (p_l, l2), (p_r, r2), (p_w, w2) in itertools.product(moved, rain, wish):
        p = p_l * p_r * p_w
        if p > 0.0:
            key = (l2, r2, new_umbrella, new_wet, new_coffee, w2)
            out[key] = out.get(key, 0.0) + p
    return [(p, nxt, reward, terminated) for nxt, p in out.items()]


class CoffeeRobotEnv(FeatureVectorEnv):
    """
    A robot fetches coffee from the shop down the street for a user whose wish comes and goes, in
    weather that changes by itself.

    ## Description
    An episodic version of the coffee robot of Boutilier, Dearden & Goldszmidt [<a
    href="#coffee_ref1">1</a>] and Boutilier, Dean & Hanks [<a href="#coffee_ref2">2</a>], the
    standard example of a factored MDP: six locations in a row, the office (0), four street cells
    (1 to 4) and the coffee shop (5). The robot buys coffee at the shop and delivers it at the
    office to a user who wants it; the umbrella is at the office. Three things are stochastic:
    a move slips (the robot stays where it is) with probability ``slip``; the rain starts or stops
    by itself, and the user starts or stops wanting coffee by themselves, each with its probability
    every step, whatever the robot does. A robot that spends a step in the street while it rains,
    without the umbrella, gets wet (and stays wet), which costs at the delivery. The state space
    has 6 * 2**5 = 192 states.

    Its exact model is :func:`coffee_mdp` (every transition probability, from :func:`transition`);
    :func:`policy_return` is the exact return of a deterministic policy within the time limit,
    and :func:`optimality_gap` a learned model's exact shortfall from the optimum.

    Every instance carries a hierarchy (:func:`coffee_hierarchy`, written from the README's format
    as a user would), its true DBN (:func:`coffee_dbn`) and its MAXQ hierarchy
    (:func:`coffee_maxq_hierarchy`) in ``env.metadata`` (``"csrl_hierarchy"``, ``"csrl_dbn"``,
    ``"csrl_maxq_hierarchy"``).

    ## Action Space
    The action space is `Discrete(5)` (names in ``ACTION_NAMES``):

    - 0: go_office, one cell toward the office; 1: go_shop, one cell toward the shop. Each slips
      with probability ``slip`` (the robot stays); at the end of the row the robot stays.
    - 2: get_umbrella: at the office without the umbrella, the robot takes it.
    - 3: buy_coffee: at the shop without coffee, the robot buys a cup.
    - 4: deliver_coffee: at the office with coffee, the robot offers it: a user who wants coffee
      takes it (the episode ends); one who does not refuses it, and the robot keeps it.

    Whatever the action: the rain flips (starts or stops) with probability ``rain_change``, the
    user's wish flips with probability ``wish_change``, and the robot gets wet if it was in the
    street, in the rain, without the umbrella when it acted. These changes depend only on the
    state before the step and are independent of each other and of the move's slip.

    ## Observation Space
    The observation is a `MultiDiscrete([6, 2, 2, 2, 2, 2])` int64 vector of six features (names
    and cardinalities in ``FEATURES``), in this order:

    - ``location``: 0 office, 1..4 the street, 5 the coffee shop
    - ``raining``: 1 while it rains
    - ``umbrella``: 1 once the robot has the umbrella
    - ``wet``: 1 once the robot got wet
    - ``robot_coffee``: 1 while the robot holds a cup of coffee
    - ``user_wants``: 1 while the user wants coffee

    ## Rewards
    - -1 for every step (a move, whether or not it slips; an umbrella taken; a coffee bought; an
      offer refused).
    - +40 for a delivery the user takes, +20 instead if the robot is wet (a penalty of 20).
    - -5 for an action that cannot be done where it is taken (get_umbrella away from the office
      or with the umbrella, buy_coffee away from the shop or with coffee, deliver_coffee away
      from the office or without coffee). The state changes only by itself (rain, wish, wet).

    ## Starting State
    The robot is at a uniformly random location, dry, with neither umbrella nor coffee; it rains
    with probability 1/2 and the user wants coffee with probability 1/2: 24 equally likely start
    states.

    ## Episode End
    - Termination: the user takes the coffee (the next observation has ``robot_coffee`` 0).
    - Truncation: after 200 steps when made with ``gymnasium.make("CSRL/Coffee-v0")`` (a
      `TimeLimit` applied at registration; the bare class has no step cap).

    ## Information
    ``reset`` and ``step`` return an empty info dict.

    ## Arguments

    ```python
    import gymnasium as gym
    import csrl_envs  # registers the environment
    env = gym.make("CSRL/Coffee-v0", render_mode="ansi", slip=0.1, rain_change=0.1, wish_change=0.1)
    ```

    `render_mode=None`: one of ``metadata["render_modes"]``, ``["ansi", "rgb_array", "human"]``,
    or ``None``; any other value raises ``ValueError``. ansi: a line of the six locations with the
    robot, then a status line; rgb_array: a `uint8` picture `(112, 576, 3)` (the row of cells, rain
    drawn on the street, the robot with what it carries, the user's wish at the office); human:
    prints the ansi text.

    `slip=0.1`: the probability that a move fails (``0 <= slip < 1``). `rain_change=0.1` and
    `wish_change=0.1`: the probabilities that the rain and the user's wish flip in a step (in
    ``[0, 1]``).

    ``reset(options={"state": [location, raining, umbrella, wet, robot_coffee, user_wants]})``
    starts from a given state instead of a drawn one.

    ## Departures from the paper
    - Boutilier et al.'s domain is infinite-horizon and discounted, with two locations, a reward
      for the user having coffee (0.9) and for the robot being dry (0.1) every step, and a
      deterministic rain and wish. Here it is episodic (the delivery ends it), the way is six
      cells long, every step costs 1, being wet costs once at the delivery, the rain and the
      user's wish change by themselves and moves slip: the stochastic version of the issue.
    - There is no ``user_has_coffee`` feature: the delivery ends the episode, so it would be 0
      in every state the robot acts in. An offer the user refuses keeps the coffee.

    ## References
    <a id="coffee_ref1"></a>[1] C. Boutilier, R. Dearden and M. Goldszmidt, "Exploiting
    Structure in Policy Construction," IJCAI 1995.
    <a id="coffee_ref2"></a>[2] C. Boutilier, T. Dean and S. Hanks, "Decision-Theoretic
    Planning: Structural Assumptions and Computational Leverage," JAIR 11, 1999.

    ## Version History
    * v0: Initial version release
    """

    metadata = {"render_modes": list(RENDER_MODES), "render_fps": 4}

    def __init__(self, render_mode: str | None = None, slip: float = 0.1, rain_change: float = 0.1, wish_change: float = 0.1):
        check_render_mode(render_mode, self.metadata["render_modes"])
        self.slip = _check_probability("slip", slip, upper_open=True)
        self.rain_change = _check_probability("rain_change", rain_change)
        self.wish_change = _check_probability("wish_change", wish_change)
        self.render_mode = render_mode
        self.observation_space = spaces.MultiDiscrete(NVEC, dtype=np.int64)
        self.action_space = spaces.Discrete(len(ACTION_NAMES))
        self._state = np.zeros(len(NVEC), dtype=np.int64)
        self.last_action: int | None = None
        self.last_reward: float | None = None
        self.metadata = {**type(self).metadata, **coffee_metadata()}

    def get_state(self) -> np.ndarray:
        """The current state as a feature vector (a fresh array)."""
        return self._state.copy()

    def set_state(self, state: Any) -> None:
        """Set the state from a feature vector (checked against the observation space)."""
        self._state[:] = self._checked(state)

    def _draw_start(self, rng: np.random.Generator) -> None:
        """A uniform location, rain and wish; no umbrella, dry, no coffee."""
        self.set_state([int(rng.integers(N_LOCATIONS)), int(rng.integers(2)), 0, 0, 0, int(rng.integers(2))])

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Draw a start state (or use ``options["state"]``) and return ``(obs, {})``."""
        self.last_reward = None
        return super().reset(seed=seed, options=options)

    def step(self, action):
        """One step, drawn from :func:`transition`; returns ``(obs, reward, terminated, False, {})``."""
        if isinstance(action, (bool, np.bool_)) or not isinstance(action, (int, np.integer)) and not (
            isinstance(action, np.ndarray) and action.shape == () and np.issubdtype(action.dtype, np.integer)
        ):
            raise ValueError(f"invalid action {action!r}: must be an integer in 0..{len(ACTION_NAMES) - 1}")
        outcomes = transition(self._state, int(action), self.slip, self.rain_change, self.wish_change)
        u = self.np_random.random()
        k = 0
        while k < len(outcomes) - 1 and u >= outcomes[k][0]:
            u -= outcomes[k][0]
            k += 1
        _, nxt, reward, terminated = outcomes[k]
        self._state[:] = nxt
        self.last_action, self.last_reward = int(action), reward
        return self._state.copy(), float(reward), bool(terminated), False, {}

    def render(self):
        """The picture for ``render_mode``: text (``"ansi"``), an RGB array (``"rgb_array"``), or
        ``None`` after printing the text (``"human"``)."""
        return render(self)

    def _render_text(self) -> str:
        location, raining, umbrella, wet, coffee, wants = (int(v) for v in self._state)
        cells = []
        for i in range(N_LOCATIONS):
            label = "O" if i == OFFICE else "S" if i == SHOP else ("," if raining else ".")
            cells.append(utils.colorize("R", "yellow", highlight=True) if i == location else label)
        line = "[" + "|".join(cells) + "]"
        status = (
            f"robot at the {LOCATION_NAMES[location]} | {'raining' if raining else 'dry weather'} | "
            f"umbrella {'yes' if umbrella else 'no'} | {'wet' if wet else 'dry'} | coffee {'yes' if coffee else 'no'} | "
            f"user {'wants' if wants else 'does not want'} coffee"
        )
        last = None if self.last_action is None else f"{ACTION_NAMES[self.last_action]} ({self.last_reward:+g})"
        return text_picture([line], status, last)

    def _render_rgb(self) -> np.ndarray:
        location, raining, umbrella, wet, coffee, wants = (int(v) for v in self._state)
        grid = Grid(N_LOCATIONS, 1, 96, pad=8, extra_bottom=0)
        img = grid.canvas()
        for i in range(N_LOCATIONS):
            color = (222, 206, 170) if i == OFFICE else (200, 170, 140) if i == SHOP else ((150, 165, 190) if raining else (205, 210, 200))
            grid.fill_cell(img, i, 0, color, inset=2)
            if raining and i in STREET:  # rain drops
                top, left, _, _ = grid.box(i, 0)
                for dy, dx in ((10, 14), (30, 60), (54, 24), (70, 74), (20, 40), (80, 10)):
                    fill_rect(img, top + dy, left + dx, top + dy + 8, left + dx + 2, (40, 70, 160))
        grid.square(img, OFFICE, 0, 9, DONE if wants else OUTLINE, offset=(-34, 34))  # the user's wish
        draw_robot(img, grid, location, 0, color=(90, 140, 230) if wet else ROBOT, radius=0.3)
        if umbrella:
            grid.square(img, location, 0, 7, PENDING, offset=(-30, -30))
        if coffee:
            grid.square(img, location, 0, 7, (120, 70, 30), offset=(30, 30))
        grid.border(img, OUTLINE, 4)
        return img


# -- exact model -----------------------------------------------------------------------------


@lru_cache(maxsize=8)
def _mdp(slip: float, rain_change: float, wish_change: float) -> TabularMDP:
    n_states = int(np.prod(NVEC))
    states = np.stack(np.unravel_index(np.arange(n_states), NVEC), axis=1)
    go_on = np.zeros((n_states, len(ACTION_NAMES), n_states))
    reward = np.zeros((n_states, len(ACTION_NAMES)))
    for s, values in enumerate(states):
        for a in range(len(ACTION_NAMES)):
            for p, nxt, r, terminated in transition(values, a, slip, rain_change, wish_change):
                reward[s, a] += p * r
                if not terminated:
                    go_on[s, a, np.ravel_multi_index(nxt, NVEC)] += p
    initial = np.zeros(n_states)
    for location, raining, wants in itertools.product(range(N_LOCATIONS), range(2), range(2)):
        initial[np.ravel_multi_index((location, raining, 0, 0, 0, wants), NVEC)] = 1.0
    go_on.flags.writeable = reward.flags.writeable = False
    return TabularMDP(go_on, reward, initial / initial.sum())


def coffee_mdp(env: CoffeeRobotEnv | gym.Env | None = None) -> TabularMDP:
    """The exact model (:class:`~csrl_envs.TabularMDP`: ``go_on[s, a, s']``, the expected reward,
    the start distribution) of ``env``'s dynamics (default: the registered ones), over flat states
    ``np.ravel_multi_index(features, (6, 2, 2, 2, 2, 2))``."""
    base = CoffeeRobotEnv() if env is None else env.unwrapped
    if not isinstance(base, CoffeeRobotEnv):
        raise TypeError(f"coffee_mdp needs a CoffeeRobotEnv, got {type(base).__name__}")
    return _mdp(base.slip, base.rain_change, base.wish_change)


def all_states() -> np.ndarray:
    """Every feature vector ``int64[192, 6]``, in flat order."""
    return np.stack(np.unravel_index(np.arange(int(np.prod(NVEC))), NVEC), axis=1).astype(np.int64)


def optimal_mean_return(env: gym.Env | None = None, horizon: int = MAX_EPISODE_STEPS) -> float:
    """The exact optimal expected return from the start distribution within ``horizon`` steps
    (undiscounted, finite-horizon value iteration on :func:`coffee_mdp`: the optimum of the
    registered env with its 200-step limit)."""
    mdp = coffee_mdp(env)
    return mdp.start_value(mdp.finite_horizon_values(horizon))


def policy_return(policy: np.ndarray, env: gym.Env | None = None, horizon: int = MAX_EPISODE_STEPS) -> float:
    """The exact expected return from the start distribution of the deterministic policy
    ``int[192]`` (an action per flat state) within ``horizon`` steps: what the mean return of
    infinitely many episodes of ``gym.make("CSRL/Coffee-v0")`` would be."""
    policy = np.asarray(policy, dtype=np.int64).reshape(-1)
    n_states = int(np.prod(NVEC))
    if policy.shape != (n_states,) or policy.min() < 0 or policy.max() >= len(ACTION_NAMES):
        raise ValueError(f"a policy is {n_states} actions in 0..{len(ACTION_NAMES) - 1}, got shape {policy.shape}")
    mdp = coffee_mdp(env)
    return mdp.start_value(mdp.finite_horizon_values(horizon, policy))


def optimality_gap(model: Any, env: gym.Env | None = None, relative: bool = False) -> float:
    """Exact: the optimum minus the expected return of ``model.predict(deterministic=True)``'s
    policy (queried on every state), from the start distribution within the time limit;
    ``relative``: as a fraction of the optimum's magnitude (0.1 is "10% below the optimum")."""
    policy = model.predict(all_states(), deterministic=True)[0]
    optimum = optimal_mean_return(env)
    gap = optimum - policy_return(policy, env)
    return gap / abs(optimum) if relative else gap


#: The policies of :func:`coffee_hierarchy`'s tasks (each recursively optimal on its own features:
#: to the office or the shop, then its action; ``serve`` offers the coffee until it is taken).
TASK_POLICIES = {
    "fetch_umbrella": lambda s: GO_OFFICE if s[LOCATION] > OFFICE else GET_UMBRELLA,
    "fetch_coffee": lambda s: GO_SHOP if s[LOCATION] < SHOP else BUY_COFFEE,
    "serve": lambda s: GO_OFFICE if s[LOCATION] > OFFICE else DELIVER_COFFEE,
}
_TASK_INPUT = {"fetch_umbrella": (UMBRELLA, 0), "fetch_coffee": (ROBOT_COFFEE, 0), "serve": (ROBOT_COFFEE, 1)}


def hierarchy_optimum(env: gym.Env | None = None, horizon: int = MAX_EPISODE_STEPS) -> float:
    """The best expected return from the start distribution (within ``horizon`` steps) of a
    policy that :func:`coffee_hierarchy` can express: the root picks a task where none runs
    (among those whose input holds), the task acts by its own policy (:data:`TASK_POLICIES`)
    until its goal holds. What the hierarchy costs by itself (the root decides only when a task
    ends, and a task sees only its own features), computed exactly by finite-horizon value
    iteration over (state, running task) on :func:`coffee_mdp`."""
    from sb3_csrl import tabular

    mdp = coffee_mdp(env)
    states = all_states()
    n, tasks = len(states), list(TASK_POLICIES)
    slots = [None, *tasks]  # the running task; None: the root decides
    size = n * len(slots)
    rows, cols, weights = [], [], []
    reward = np.full(size * len(tasks), -np.inf)
    for s, values in enumerate(states):
        for k, running in enumerate(slots):
            for j, task in enumerate(tasks):
                feature, value = _TASK_INPUT[task]
                if (running is None and values[feature] != value) or (running is not None and task != running):
                    continue  # not applicable, or another task is running: the row stays -inf
                row = (k * n + s) * len(tasks) + j
                action = TASK_POLICIES[task](values)
                reward[row] = mdp.reward[s, action]
                for s2 in np.flatnonzero(mdp.go_on[s, action]):
                    done = states[s2][_TASK_INPUT[task][0]] != _TASK_INPUT[task][1]  # the task's goal holds
                    rows.append(row)
                    cols.append((0 if done else 1 + j) * n + s2)
                    weights.append(mdp.go_on[s, action, s2])
    matrix = tabular.transition_matrix(np.array(rows), np.array(cols), np.array(weights), (size * len(tasks), size))
    values = tabular.value_iteration(tabular.choice_mdp(reward, matrix, len(tasks)), tol=None, max_sweeps=int(horizon))[0]
    return float(mdp.initial @ values[:n])


# -- what the env carries ----------------------------------------------------------------------


def coffee_hierarchy() -> Hierarchy:
    """A hierarchy as a user writes it from the README's format: fetch the umbrella, fetch coffee,
    serve it, sharing one navigation fragment over the location.

    Each task has the features its actions' effects and rewards read: the umbrella task the
    location and the umbrella, the coffee task the location and the cup; serving pays by the wish
    and wetness, and wetness follows the rain, the umbrella and the location, so ``serve`` has
    every feature. The root selects by simulation (Algorithms 2 and 3): whether to fetch the
    umbrella first is its choice.
    """
    from sb3_csrl.hierarchy import Fragment, Hierarchy, Task

    return Hierarchy(
        features=FEATURES,
        actions=ACTION_NAMES,
        nodes=[
            Task("fetch_umbrella", ["location", "umbrella"], ["get_umbrella"], input={"umbrella": 0}, goal={"umbrella": 1},
                 children=["navigate"]),
            Task("fetch_coffee", ["location", "robot_coffee"], ["buy_coffee"], input={"robot_coffee": 0},
                 goal={"robot_coffee": 1}, children=["navigate"]),
            Task("serve", list(FEATURES), ["deliver_coffee"], input={"robot_coffee": 1}, goal={"robot_coffee": 0},
                 children=["navigate"]),
            Fragment("navigate", ["location"], list(MOVES)),
        ],
        root=["fetch_umbrella", "fetch_coffee", "serve"],
        r_max=REWARD_DELIVERED,
    )


def coffee_dbn() -> dict[str, dict[str, list[str]]]:
    """The true DBN: for each action, feature -> the features its next value depends on (and the
    reward's parents under ``"reward"``)."""
    own = {f: [f] for f in FEATURES}
    exogenous = {"wet": ["location", "raining", "umbrella", "wet"]}
    dbn = {move: {**own, **exogenous, "location": ["location"], "reward": []} for move in MOVES}
    dbn["get_umbrella"] = {**own, **exogenous, "umbrella": ["location", "umbrella"], "reward": ["location", "umbrella"]}
    dbn["buy_coffee"] = {**own, **exogenous, "robot_coffee": ["location", "robot_coffee"],
                         "reward": ["location", "robot_coffee"]}
    dbn["deliver_coffee"] = {**own, **exogenous, "robot_coffee": ["location", "robot_coffee", "user_wants"],
                             "reward": ["location", "wet", "robot_coffee", "user_wants"]}
    return {a: {f: list(p) for f, p in dbn[a].items()} for a in ACTION_NAMES}


def coffee_maxq_hierarchy() -> MaxQHierarchy:
    """Dietterich-style MAXQ: root -> umbrella, coffee, serve; each with its primitive and a
    navigation to the office or the shop (for R-MAXQ)."""
    from sb3_csrl.maxq import MaxQHierarchy, MaxQTask

    return MaxQHierarchy(
        features=FEATURES,
        actions=ACTION_NAMES,
        tasks=[
            MaxQTask("root", ["umbrella", "coffee", "serve"]),
            MaxQTask("umbrella", ["get_umbrella", "to_office"], terminal={"umbrella": 1}, features=["location", "umbrella"]),
            MaxQTask("coffee", ["buy_coffee", "to_shop"], terminal={"robot_coffee": 1}, features=["location", "robot_coffee"]),
            MaxQTask("serve", ["deliver_coffee", "to_office"], terminal={"robot_coffee": 0}),
            MaxQTask("to_office", list(MOVES), terminal={"location": OFFICE}, features=["location"]),
            MaxQTask("to_shop", list(MOVES), terminal={"location": SHOP}, features=["location"]),
        ],
        r_max=REWARD_DELIVERED,
    )


def coffee_metadata() -> dict[str, Any]:
    """What a :class:`CoffeeRobotEnv` carries in its ``metadata`` for sb3_csrl: the hierarchy, the
    true DBN and the MAXQ hierarchy."""
    from sb3_csrl.wrappers import carried_metadata

    return carried_metadata(coffee_hierarchy(), dbn=coffee_dbn(), maxq_hierarchy=coffee_maxq_hierarchy())


def make_coffee(**kwargs: Any) -> gym.Env:
    """The registered entry point: :class:`CoffeeRobotEnv` in a :class:`~sb3_csrl.HierarchyWrapper`
    of the hierarchy it carries."""
    from sb3_csrl.wrappers import HierarchyWrapper

    return HierarchyWrapper(CoffeeRobotEnv(**kwargs))

