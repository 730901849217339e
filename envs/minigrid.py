"""MiniGrid (Farama's ``minigrid``) for CSRL: symbolic observations read off the env's state, the
actions that matter, named, ready hierarchies, and exact scoring by simulating the real env.

Needs the extra ``sb3-csrl[minigrid]``. The features are read from ``env.unwrapped`` (never from
the image): the agent's cell and direction, each door's state, where each key lies (or that it is
carried), and the layout features that vary between MiniGrid's random layouts (each door's cell,
which in DoorKey also places the wall). Every step is MiniGrid's own ``step``, so the rewards are
MiniGrid's: ``1 - 0.9 * step_count / max_steps`` at the goal, 0 otherwise (only the goal pays).
"""

from __future__ import annotations

import functools
from collections import deque
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from .render import RENDER_MODES, _warn_no_render_mode, check_render_mode

#: The MiniGrid actions the hierarchies use, by name, and MiniGrid's id of each. ``drop`` and
#: ``done`` are left out: without drop a key lies where MiniGrid put it or is carried.
ACTIONS = {"left": 0, "right": 1, "forward": 2, "pickup": 3, "toggle": 5}
OPEN, CLOSED, LOCKED = 0, 1, 2  # a door's state feature


def door_state(door: Any) -> int:
    """A MiniGrid door's state feature: 0 open, 1 closed, 2 locked."""
    return OPEN if door.is_open else (LOCKED if door.is_locked else CLOSED)


@dataclass(frozen=True)
class Layout:
    """What varies between a MiniGrid env's random layouts, and what a symbolic state needs to
    be rebuilt: the reset seed that draws it, the door's and the key's cells, the goal's."""

    seed: int
    door: tuple[int, int]
    key: tuple[int, int]
    goal: tuple[int, int]
    door_color: str
    key_color: str


class MiniGridDoorKeyEnv(gym.Env):
    """
    MiniGrid's DoorKey as a symbolic `MultiDiscrete` feature vector, with a get key / open door /
    reach goal hierarchy.

    ## Description

    MiniGrid's `DoorKey-NxN` (Farama's `minigrid`): a room split by a wall with a locked door;
    the agent starts left of the wall, must pick up the key lying there, open the door with it
    and walk to the green goal in the bottom right corner. Each reset draws a new layout
    (MiniGrid's default): the wall's column, the door's row and the key's cell vary, as do
    the agent's cell and direction. Every step is MiniGrid's own `step` on the real env.

    The hierarchy has three tasks sharing one navigation fragment (turn left, turn right,
    forward): `get_key` (ends once the key is carried; `pickup`), `open_door` (ends once the
    door is open; `toggle`) and `reach_goal` (ends on the goal cell). Each may start only where
    it can succeed (get_key while the key lies on the floor, open_door with the key or at a
    closed door, reach_goal through an open door), so the root's task selection is Algorithm 2's
    SMDP over these three.

    ## Action Space

    `Discrete(5)`: 0 `left`, 1 `right`, 2 `forward`, 3 `pickup`, 4 `toggle` (MiniGrid's 0, 1, 2,
    3 and 5; `drop` and `done` are left out, so a key is where it lay or carried).

    ## Observation Space

    `MultiDiscrete([W*H, 4, 3, W*H + 1, W*H])`, read off `env.unwrapped`: `cell` (the agent's
    `y * W + x`), `dir` (MiniGrid's `agent_dir`, 0 east, 1 south, 2 west, 3 north), `door`
    (0 open, 1 closed, 2 locked), `key` (the key's cell, or `W*H` while carried) and the layout
    feature `door_cell` (the door's cell, which also places the wall). The goal is always the
    bottom right corner, so it is no feature.

    What the models condition on: moving forward is blocked by the wall, the door unless it is
    open, and the key while it lies ahead, so the navigation fragment reads every feature; the
    counts grow with the values seen (`describe()` lists each task's components and parents).
    With 5x5 layouts that is 2 door cells, 3 key cells and 3 left-room cells.

    ## Rewards

    MiniGrid's: `1 - 0.9 * step_count / max_steps` on reaching the goal, 0 otherwise. Only the
    goal pays, so CSRL's goal-directed tasks (the default) matter here.

    ## Starting State

    MiniGrid's: a random layout (seeded by `reset(seed=...)`), the agent on a random free cell
    left of the wall, facing a random way; the key on the floor, the door locked.
    `reset(options={"layout": layout, "state": features})` starts from a given symbolic state of
    a given layout instead (as the exact scoring does).

    ## Episode End

    Terminated on reaching the goal; truncated at MiniGrid's `max_steps` (`10 * N * N`).

    ## Arguments

    - `size`: 5, 6, 8 or 16 (`MiniGrid-DoorKey-{size}x{size}-v0`).
    - `render_mode`: `"rgb_array"` gives MiniGrid's own frames, `"ansi"` its text grid,
      `"human"` prints that text (no window).

    ## Exact Optimum

    :func:`layout_model` builds, for one layout, every symbolic state reachable from its starts
    by stepping the real env, and :func:`exact_optimum` solves it: the fewest steps to the goal
    from every start, hence MiniGrid's optimal return. Over the six 5x5 layouts and their 48
    starts the optimal mean return is 0.9646 (9.8 steps on average, of MiniGrid's 250).
    :func:`optimality_gap` scores a trained model's deployment policy from every start of
    every layout the same way.
    """

    metadata = {"render_modes": list(RENDER_MODES), "render_fps": 4}

    def __init__(self, size: int = 5, render_mode: str | None = None):
        if size not in (5, 6, 8, 16):
            raise ValueError(f"size must be 5, 6, 8 or 16 (MiniGrid's DoorKey sizes), got {size!r}")
        try:
            import minigrid  # noqa: F401  (registers MiniGrid's envs)
        except ImportError as error:
            raise ImportError("csrl_envs.minigrid needs MiniGrid: pip install 'sb3-csrl[minigrid]'") from error

        self.render_mode = check_render_mode(render_mode, self.metadata["render_modes"])
        self.size = size
        self.env_id = f"MiniGrid-DoorKey-{size}x{size}-v0"
        self.env = gym.make(self.env_id, render_mode="rgb_array" if render_mode == "rgb_array" else None)
        self.base = self.env.unwrapped
        self.width = self.height = size
        self.n_cells = size * size
        self.carried = self.n_cells  # the key feature's value while the key is carried
        self.features = doorkey_features(size)
        self.observation_space = spaces.MultiDiscrete(list(self.features.values()))
        self.action_space = spaces.Discrete(len(ACTIONS))
        self.action_names = list(ACTIONS)
        self._ids = list(ACTIONS.values())
        self.layout: Layout | None = None
        self.metadata = {**type(self).metadata, **doorkey_metadata(size)}

    def cell(self, xy: Any) -> int:
        """The cell index ``y * W + x`` of ``(x, y)``."""
        return int(xy[1]) * self.width + int(xy[0])

    def xy(self, cell: int) -> tuple[int, int]:
        """The ``(x, y)`` of a cell index."""
        return int(cell) % self.width, int(cell) // self.width

    # -- gymnasium API ----------------------------------------------------------------------

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """A new random layout (MiniGrid's; ``seed`` seeds the sequence of layouts), or with
        ``options={"layout": ..., "state": ...}`` the given layout in the given symbolic state."""
        super().reset(seed=seed)
        options = options or {}
        if options.get("layout") is not None:
            layout = options["layout"]
            self._rebuild(layout)
            if options.get("state") is not None and not self.set_state(options["state"]):
                raise ValueError(f"{options['state']!r} is no state of layout {layout}")
        else:
            self._rebuild(int(self.np_random.integers(2**31 - 1)))
        return self._obs(), {}

    def step(self, action):
        """MiniGrid's ``step`` with the named action's MiniGrid id; ``(obs, reward, terminated, truncated, {})``."""
        a = int(action)
        if not 0 <= a < len(self._ids):
            raise ValueError(f"invalid action {action!r}: must be in 0..{len(self._ids) - 1} ({', '.join(ACTIONS)})")
        _, reward, terminated, truncated, _ = self.env.step(self._ids[a])
        return self._obs(), float(reward), bool(terminated), bool(truncated), {}

    def render(self):
        """MiniGrid's own frame (``"rgb_array"``), its text grid (``"ansi"``), or that text
        printed (``"human"``, no window); ``None`` with gymnasium's warning without a mode."""
        if self.render_mode is None:
            _warn_no_render_mode(self)
            return None
        if self.render_mode == "rgb_array":
            return self.env.render()
        text = self.base.pprint_grid() + "\n"
        if self.render_mode == "ansi":
            return text
        print(text, end="", flush=True)
        return None

    def close(self):
        """Close the MiniGrid env inside."""
        self.env.close()

    # -- symbolic states --------------------------------------------------------------------

    def _rebuild(self, layout: int | Layout) -> None:
        """Reset the real env to a layout: by the reset seed that draws it."""
        seed = layout.seed if isinstance(layout, Layout) else int(layout)
        self.env.reset(seed=seed)
        grid = self.base.grid
        found = {o.type: ((x, y), o) for x in range(self.width) for y in range(self.height) if (o := grid.get(x, y)) is not None and o.type != "wall"}
        (door_xy, door), (key_xy, key), (goal_xy, _) = found["door"], found["key"], found["goal"]
        self.layout = Layout(seed, door_xy, key_xy, goal_xy, door.color, key.color)

    def _obs(self) -> np.ndarray:
        base, layout = self.base, self.layout
        door = base.grid.get(*layout.door)
        key = self.carried if base.carrying is not None else self.cell(layout.key)  # without drop it lies where it was put
        return np.array([self.cell(base.agent_pos), int(base.agent_dir), door_state(door), key, self.cell(layout.door)], dtype=np.int64)

    def set_state(self, state: Any) -> bool:
        """Put the real env, in the current layout, in a symbolic state; False where it cannot
        be (a wall, the key's own cell, a door that is not open, the goal, a key elsewhere than
        where it lay or another layout's door)."""
        from minigrid.core.world_object import Key

        cell, direction, door, key, door_cell = (int(v) for v in np.asarray(state).reshape(-1))
        layout = self.layout
        if door_cell != self.cell(layout.door) or key not in (self.carried, self.cell(layout.key)):
            return False
        self._rebuild(layout)
        base = self.base
        if key == self.carried:
            base.grid.set(*layout.key, None)
            base.carrying = Key(layout.key_color)
        d = base.grid.get(*layout.door)
        d.is_open, d.is_locked = door == OPEN, door == LOCKED
        xy = self.xy(cell)
        there = base.grid.get(*xy)
        if xy == layout.goal or (there is not None and not (there.type == "door" and door == OPEN)):
            return False
        base.agent_pos, base.agent_dir = xy, direction
        return True

    def starts(self) -> list[np.ndarray]:
        """The layout's start states: every free cell left of the wall but the key's, every
        direction, the key on the floor and the door locked."""
        layout = self.layout
        cells = [(x, y) for x in range(1, layout.door[0]) for y in range(1, self.height - 1) if (x, y) != layout.key]
        door_cell, key = self.cell(layout.door), self.cell(layout.key)
        return [np.array([self.cell(xy), d, LOCKED, key, door_cell]) for xy in cells for d in range(4)]


@dataclass
class LayoutModel:
    """The symbolic states of one layout reachable from its starts, and the real env's
    deterministic transitions between them (an unreachable or impossible state is never listed)."""

    layout: Layout
    states: np.ndarray  # int64[K, 5]: the feature vectors
    next_index: np.ndarray  # int64[K, A]: the index of the successor (itself where terminated)
    terminated: np.ndarray  # bool[K, A]
    starts: np.ndarray  # int64[S]: indices of the start states

    def steps_to_goal(self) -> np.ndarray:
        """``float64[K]``: the fewest steps to the goal from each state (``inf`` where there is
        no way), by value iteration on the step count."""
        steps = np.full(len(self.states), np.inf)
        for _ in range(len(self.states) + 1):
            new = np.min(np.where(self.terminated, 1.0, 1.0 + steps[self.next_index]), axis=1)
            if np.array_equal(new, steps):
                break
            steps = new
        return steps

    def policy_steps(self, actions: np.ndarray, horizon: int) -> np.ndarray:
        """``float64[S]``: the steps a deterministic policy (an action per state) takes from each
        start to the goal, ``inf`` where it does not get there within ``horizon``."""
        index = self.starts.copy()
        steps = np.full(len(index), np.inf)
        alive = np.arange(len(index))
        for t in range(1, horizon + 1):
            a = actions[index]
            done = self.terminated[index, a]
            steps[alive[done]] = t
            index, alive = self.next_index[index, a][~done], alive[~done]
            if not alive.size:
                break
        return steps


def layout_model(env: MiniGridDoorKeyEnv, layout: int | Layout) -> LayoutModel:
    """Every symbolic state of one layout reachable from its starts, found breadth first by
    stepping the real env (:meth:`MiniGridDoorKeyEnv.set_state`, then MiniGrid's ``step``)."""
    env._rebuild(layout)
    layout = env.layout
    starts = env.starts()
    index = {tuple(s): i for i, s in enumerate(starts)}
    states, nxt, term = [tuple(s) for s in starts], [], []
    queue = deque(range(len(states)))
    while queue:
        i = queue.popleft()
        row_n, row_t = [], []
        for a in range(len(ACTIONS)):
            assert env.set_state(states[i])
            obs, _, terminated, _, _ = env.step(a)
            key = tuple(int(v) for v in obs)
            if terminated:
                row_n.append(i)
            else:
                if key not in index:
                    index[key] = len(states)
                    states.append(key)
                    queue.append(index[key])
                row_n.append(index[key])
            row_t.append(terminated)
        while len(nxt) <= i:
            nxt.append(None)
            term.append(None)
        nxt[i], term[i] = row_n, row_t
    return LayoutModel(
        layout, np.array(states, dtype=np.int64), np.array(nxt, dtype=np.int64), np.array(term, dtype=bool),
        np.arange(len(starts)),
    )


@functools.lru_cache(maxsize=16)
def doorkey_layouts(size: int, n: int | None = None, seed: int = 0) -> tuple[Layout, ...]:
    """Distinct layouts of ``MiniGrid-DoorKey-{size}x{size}-v0``: all of them for 5x5 and 6x6
    (found by drawing reset seeds until no new one appears in 500 draws), else ``n`` drawn
    from seeds ``seed, seed + 1, ...``."""
    env = MiniGridDoorKeyEnv(size)
    found: dict[tuple, Layout] = {}
    misses, s = 0, seed
    while (n is None and misses < 500) or (n is not None and len(found) < n):
        env._rebuild(s)
        key = (env.layout.door, env.layout.key)
        if key in found:
            misses += 1
        else:
            found[key], misses = env.layout, 0
        s += 1
    return tuple(found.values())


@functools.lru_cache(maxsize=256)
def cached_layout_model(size: int, layout: Layout) -> LayoutModel:
    """:func:`layout_model` of a DoorKey-``size`` layout, built once per process (the scoring
    queries the same layouts again and again while a model learns)."""
    return layout_model(MiniGridDoorKeyEnv(size), layout)


def exact_optimum(size: int = 5, layouts: tuple[Layout, ...] | None = None) -> float:
    """MiniGrid's optimal mean return over the starts of ``layouts`` (default: every 5x5 or 6x6
    layout), each start weighted alike: ``1 - 0.9 * steps / max_steps`` for its fewest steps."""
    max_steps = 10 * size * size  # MiniGrid's DoorKey
    returns = []
    for layout in layouts if layouts is not None else doorkey_layouts(size):
        model = cached_layout_model(size, layout)
        returns.append(1.0 - 0.9 * model.steps_to_goal()[model.starts] / max_steps)
    return float(np.mean(np.concatenate(returns)))


def optimality_gap(model, env: gym.Env, layouts: tuple[Layout, ...] | None = None) -> float:
    """The mean shortfall from MiniGrid's optimal return of ``model.predict(deterministic=True)``'s
    policy over every start of ``layouts`` (default: every 5x5 or 6x6 layout; else 20 drawn),
    exact: each layout's reachable states queried in one batched ``predict`` and rolled out."""
    base = env.unwrapped
    size = base.size
    if layouts is None:
        layouts = doorkey_layouts(size) if size <= 6 else doorkey_layouts(size, n=20)
    max_steps = base.base.max_steps

    def minigrid_return(steps: np.ndarray) -> np.ndarray:
        return np.where(np.isfinite(steps), 1.0 - 0.9 * steps / max_steps, 0.0)

    gaps = []
    for layout in layouts:
        lm = cached_layout_model(size, layout)
        actions = model.predict(lm.states, deterministic=True)[0]
        gaps.append(minigrid_return(lm.steps_to_goal()[lm.starts]) - minigrid_return(lm.policy_steps(actions, max_steps)))
    return float(np.mean(np.concatenate(gaps)))


def doorkey_features(size: int) -> dict[str, int]:
    """The features of DoorKey-``size``: cell, dir, door, key (``size**2`` while carried), door_cell."""
    n = size * size
    return {"cell": n, "dir": 4, "door": 3, "key": n + 1, "door_cell": n}


def _goal_cell(size: int) -> int:
    return (size - 2) * size + (size - 2)  # MiniGrid's DoorKey goal: the bottom right corner


def doorkey_hierarchy(size: int):
    """Get the key, open the door, reach the goal: three tasks sharing one navigation fragment;
    each may start only where it can succeed."""
    from sb3_csrl.hierarchy import Fragment, Hierarchy, Task

    features = doorkey_features(size)
    everything, carried = list(features), size * size
    return Hierarchy(
        features=features,
        actions=list(ACTIONS),
        nodes=[
            Task("get_key", everything, ["pickup"], input={"not": {"key": carried}}, goal={"key": carried}, children=["navigate"]),
            Task(
                "open_door", everything, ["toggle"], input={"any": [{"door": CLOSED}, {"door": LOCKED, "key": carried}]},
                goal={"door": OPEN}, children=["navigate"],
            ),
            Task("reach_goal", everything, [], input={"door": OPEN}, goal={"cell": _goal_cell(size)}, children=["navigate"]),
            Fragment("navigate", everything, ["left", "right", "forward"]),
        ],
        root=["get_key", "open_door", "reach_goal"],
        r_max=1.0,
    )


def doorkey_maxq(size: int):
    """The MAXQ hierarchy for R-MAXQ: root -> get_key, open_door, reach_goal, each over the
    moves and its own action, ending where the CSRL task's goal holds."""
    from sb3_csrl.maxq import MaxQHierarchy, MaxQTask

    moves = ["left", "right", "forward"]
    return MaxQHierarchy(
        features=doorkey_features(size), actions=list(ACTIONS),
        tasks=[
            MaxQTask("root", ["get_key", "open_door", "reach_goal"]),
            MaxQTask("get_key", [*moves, "pickup"], terminal={"key": size * size}),
            MaxQTask("open_door", [*moves, "toggle"], terminal={"door": OPEN}),
            MaxQTask("reach_goal", moves, terminal={"cell": _goal_cell(size)}),
        ],
        r_max=1.0,
    )


def doorkey_dbn(size: int) -> dict[str, dict[str, list[str]]]:
    """The true DBN: a turn changes the direction alone; forward's cell reads every feature
    (the wall, the door, the key ahead); pickup changes the key by cell, direction and key;
    toggle the door by cell, direction, door, key and the door's cell; only forward pays (the
    goal)."""
    names = list(doorkey_features(size))
    own = {f: [f] for f in names}
    turn = {**own, "reward": ["cell"]}
    return {
        "left": turn, "right": turn,
        "forward": {**own, "cell": names, "reward": names},
        "pickup": {**own, "key": ["cell", "dir", "key"], "reward": ["cell"]},
        "toggle": {**own, "door": ["cell", "dir", "door", "key", "door_cell"], "reward": ["cell"]},
    }


def doorkey_metadata(size: int) -> dict[str, Any]:
    """What a :class:`MiniGridDoorKeyEnv` carries for sb3_csrl: the hierarchy, the DBN and the
    MAXQ hierarchy (a picklable function of the size)."""
    import functools

    from sb3_csrl.wrappers import carried_metadata

    return carried_metadata(doorkey_hierarchy(size), dbn=doorkey_dbn(size), maxq_hierarchy=functools.partial(doorkey_maxq, size))
