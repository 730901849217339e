"""MiniGrid (Farama's ``minigrid``) for CSRL: symbolic observations read off the env's state, the
actions that matter, named, ready hierarchies, and exact scoring by simulating the real env.

Needs the extra ``sb3-csrl[minigrid]``. :class:`SymbolicMiniGridEnv` reads the features from
``env.unwrapped`` (never from the image): the agent's cell and direction, each door's state,
where each object that can be carried lies (or that it is carried), and the layout features that
vary between MiniGrid's random layouts (each door's cell, which in DoorKey also places the
wall). Every step is MiniGrid's own ``step``, so the rewards are MiniGrid's:
``1 - 0.9 * step_count / max_steps`` on success, 0 otherwise (only success pays).

The envs (one class each, its docstring the card): :class:`MiniGridDoorKeyEnv` (5x5 to 16x16),
:class:`MiniGridUnlockEnv`, :class:`MiniGridUnlockPickupEnv`, :class:`MiniGridRedBlueDoorsEnv`
and :class:`MiniGridEmptyEnv` (the flat baseline). :func:`layout_model` builds one layout's
reachable symbolic states by stepping the real env; :func:`exact_optimum` and
:func:`optimality_gap` score against it.
"""

from __future__ import annotations

import functools
from collections import deque
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sb3_csrl import tabular

from .render import RENDER_MODES, _warn_no_render_mode, check_render_mode

#: MiniGrid's id of every action an env here may use, by name (``done`` is never needed).
ACTIONS = {"left": 0, "right": 1, "forward": 2, "pickup": 3, "drop": 4, "toggle": 5}
MOVES = ["left", "right", "forward"]
OPEN, CLOSED, LOCKED = 0, 1, 2  # a door's state feature
#: The rewards an env here can pay: MiniGrid's own (``1 - 0.9 * step_count / max_steps`` on
#: success, which depends on the step count no feature holds), or ``step_cost``: ``-0.9 /
#: max_steps`` every step and 1 on success, the same return on success as a function of the
#: state (a timeout then costs -0.9 instead of 0).
REWARDS = ("minigrid", "step_cost")
_CARRIABLE = ("key", "ball", "box")  # MiniGrid's object types that can be picked up


def door_state(door: Any) -> int:
    """A MiniGrid door's state feature: 0 open, 1 closed, 2 locked."""
    return OPEN if door.is_open else (LOCKED if door.is_locked else CLOSED)


def symbolic_features(
    width: int, height: int, doors: tuple[str, ...], objects: tuple[str, ...], door_rows: bool = False, lockable: bool = True,
    unseen: tuple[str, ...] = (),
) -> dict[str, int]:
    """The features of a symbolic MiniGrid state and their sizes, in order: ``cell`` (of the
    ``n = (W-2) * (H-2)`` cells inside MiniGrid's outer wall), ``dir``, each door's state (open,
    closed, and locked where doors lock), each carriable object's cell (``n`` while carried; a
    box also ``n + 1`` once toggled away, as MiniGrid replaces a toggled box by its contents;
    an object in ``unseen`` also a last value while it lies behind a locked door, see
    :attr:`SymbolicMiniGridEnv.unseen`) and each door's place: its cell, or with ``door_rows``
    (a door in a fixed column) its row inside the outer wall.
    Every feature's size multiplies the states a task plans over, hence no outer wall cells
    and a door's row where its column never varies (DoorKey-8x8's tasks: 575,424 states
    instead of 3.2 million over ``y * W + x``)."""
    n = (width - 2) * (height - 2)
    place = {f"{d}_row": height - 2 for d in doors} if door_rows else {f"{d}_cell": n for d in doors}
    return {
        "cell": n, "dir": 4, **{d: 3 if lockable else 2 for d in doors},
        **{o: n + (2 if o == "box" else 1) + (o in unseen) for o in objects}, **place,
    }


@dataclass(frozen=True)
class Layout:
    """What varies between a MiniGrid env's random layouts: the reset seed that draws it and
    where each door, carriable object and goal stands at the reset (``cells``). ``layout.door``,
    ``layout.key``, ... read ``cells``."""

    seed: int
    cells: tuple[tuple[str, tuple[int, int]], ...]

    def __getattr__(self, name: str) -> tuple[int, int]:
        if not name.startswith("__"):
            for key, xy in object.__getattribute__(self, "cells"):
                if key == name:
                    return xy
        raise AttributeError(name)


class SymbolicMiniGridEnv(gym.Env):
    """A MiniGrid env as a `MultiDiscrete` feature vector read off its state (the base of the
    envs here; a subclass names the MiniGrid id, its doors and objects, its actions, where the
    agent may start and its hierarchy)."""

    metadata = {"render_modes": list(RENDER_MODES), "render_fps": 4}
    doors: tuple[str, ...] = ()  # their names, from left to right (then top to bottom)
    doors_by_color = False  # or named "<color>_door" after MiniGrid's colors (RedBlueDoors)
    objects: tuple[str, ...] = ()  # the carriable objects, by MiniGrid type (one of each)
    action_names: tuple[str, ...] = tuple(MOVES)
    door_rows = False  # the doors stand in fixed columns: their rows are the layout features
    lockable = True  # the doors may be locked (a third door state)
    enumerate_layouts = True  # the scoring covers every layout (else 20 drawn, see scoring_layouts)
    #: Objects whose cell reads as unseen (their feature's last value) while a door is locked,
    #: by object and door: an object the agent cannot reach before it opens that door (as
    #: MiniGrid's own agent cannot see it), so that the tasks before the door do not plan and
    #: explore once per cell it may lie in. When the door opens, its cell appears, drawn by the
    #: layout: a stochastic outcome of the toggle, which the model learns like any other.
    unseen: dict[str, str] = {}

    def __init__(self, env_id: str, render_mode: str | None = None, reward: str = "minigrid", **env_kwargs: Any):
        if reward not in REWARDS:
            raise ValueError(f"reward must be one of {list(REWARDS)}, got {reward!r}")
        self.reward = reward
        try:
            import minigrid  # noqa: F401  (registers MiniGrid's envs)
        except ImportError as error:
            raise ImportError("csrl_envs.minigrid needs MiniGrid: pip install 'sb3-csrl[minigrid]'") from error

        self.render_mode = check_render_mode(render_mode, self.metadata["render_modes"])
        self.env_id = env_id
        self.env = gym.make(env_id, render_mode="rgb_array" if render_mode == "rgb_array" else None, **env_kwargs)
        self.base = self.env.unwrapped
        self.width, self.height = self.base.width, self.base.height
        self.n_cells = (self.width - 2) * (self.height - 2)  # the floor inside MiniGrid's outer wall
        self.carried, self.gone = self.n_cells, self.n_cells + 1  # an object's cell feature while carried / toggled away
        self.base.gen_obs = _no_image  # MiniGrid's image observation, which no feature reads: a third of its step
        self.features = symbolic_features(
            self.width, self.height, self.doors, self.objects, self.door_rows, self.lockable, tuple(self.unseen),
        )
        self._unseen = [(self.objects.index(o), self.doors.index(d), self.features[o] - 1) for o, d in self.unseen.items()]
        self.observation_space = spaces.MultiDiscrete(list(self.features.values()))
        self.action_space = spaces.Discrete(len(self.action_names))
        self._ids = [ACTIONS[a] for a in self.action_names]
        self.layout: Layout | None = None
        self.metadata = {**type(self).metadata, **self.carried_metadata()}

    @property
    def key(self) -> tuple:
        """What makes this env's layouts and dynamics (its class and arguments, the reward
        aside): the key of the per-process caches."""
        return (type(self), ())

    def carried_metadata(self) -> dict[str, Any]:
        """The hierarchy, DBN and MAXQ hierarchy the env carries (``sb3_csrl.wrappers.carried_metadata``)."""
        raise NotImplementedError

    def start_region(self) -> tuple[int, int, int, int]:
        """``(x, y, width, height)`` of the rectangle MiniGrid places the agent in."""
        return 0, 0, self.width, self.height

    def cell(self, xy: Any) -> int:
        """The cell index ``(y - 1) * (W - 2) + x - 1`` of ``(x, y)`` inside the outer wall."""
        return (int(xy[1]) - 1) * (self.width - 2) + int(xy[0]) - 1

    def xy(self, cell: int) -> tuple[int, int]:
        """The ``(x, y)`` of a cell index."""
        return int(cell) % (self.width - 2) + 1, int(cell) // (self.width - 2) + 1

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
            raise ValueError(f"invalid action {action!r}: must be in 0..{len(self._ids) - 1} ({', '.join(self.action_names)})")
        _, reward, terminated, truncated, _ = self.base.step(self._ids[a])
        if self.reward == "step_cost":  # the same return on success, as a function of the state
            reward = float(terminated and reward > 0) - 0.9 / self.base.max_steps
        return self._obs(), float(reward), bool(terminated), bool(truncated), {}

    def render(self):
        """MiniGrid's own frame (``"rgb_array"``), its text grid (``"ansi"``), or that text
        printed (``"human"``, no window); ``None`` with gymnasium's warning without a mode."""
        if self.render_mode is None:
            _warn_no_render_mode(self)
            return None
        if self.render_mode == "rgb_array":
            return self.base.render()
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
        """Reset the real env to a layout (by the reset seed that draws it) and find its doors
        and objects (one scan of the grid per layout; the steps then read them directly)."""
        seed = layout.seed if isinstance(layout, Layout) else int(layout)
        self.base.reset(seed=seed)
        grid = self.base.grid
        found, objects, cells = [], {}, []
        for y in range(self.height):
            for x in range(self.width):
                o = grid.get(x, y)
                if o is None or o.type == "wall":
                    continue
                if o.type == "door":
                    found.append(((x, y), o))
                    continue
                elif o.type in _CARRIABLE:
                    if o.type in objects:
                        raise ValueError(f"{self.env_id}: more than one {o.type} in the layout of seed {seed}; {type(self).__name__} reads one")
                    name = o.type
                    objects[name] = o
                    o.cur_pos = np.array((x, y))
                elif o.type == "goal":
                    name = "goal"
                else:
                    raise ValueError(f"{self.env_id}: a {o.type} at {(x, y)}, which {type(self).__name__} has no feature for")
                cells.append((name, (x, y)))
        found.sort(key=lambda door: door[0])  # from left to right, then top to bottom
        if self.doors_by_color:
            named = {f"{o.color}_door": (xy, o) for xy, o in found}
        else:
            named = dict(zip(self.doors, found)) if len(found) == len(self.doors) else {f"a door at {xy}": (xy, o) for xy, o in found}
        doors = {name: o for name, (_, o) in named.items()}
        cells += [(name, xy) for name, (xy, _) in named.items()]
        if sorted(doors) != sorted(self.doors) or sorted(objects) != sorted(self.objects):
            raise ValueError(f"{self.env_id}: found doors {sorted(doors)} and objects {sorted(objects)}, "
                             f"but {type(self).__name__} reads doors {list(self.doors)} and objects {list(self.objects)}")
        self._doors = [doors[d] for d in self.doors]
        self._objects = [objects[o] for o in self.objects]
        where = dict(cells)
        self._door_cells = [where[d][1] - 1 if self.door_rows else self.cell(where[d]) for d in self.doors]
        self.layout = Layout(seed, tuple(sorted(cells)))

    def _object_value(self, o: Any) -> int:
        if self.base.carrying is o or o.cur_pos[0] < 0:
            return self.carried
        x, y = int(o.cur_pos[0]), int(o.cur_pos[1])
        return (y - 1) * (self.width - 2) + x - 1 if self.base.grid.get(x, y) is o else self.gone

    def _obs(self) -> np.ndarray:
        base = self.base
        pos = base.agent_pos
        objects = [self._object_value(o) for o in self._objects]
        for o, d, value in self._unseen:
            if self._doors[d].is_locked:
                objects[o] = value
        return np.array(
            [(int(pos[1]) - 1) * (self.width - 2) + int(pos[0]) - 1, int(base.agent_dir), *(door_state(d) for d in self._doors),
             *objects, *self._door_cells],
            dtype=np.int64,
        )

    def set_state(self, state: Any) -> bool:
        """Put the real env, in the current layout, in a symbolic state; False where it cannot
        be (the agent or an object on a wall, a closed door, the goal or another object, two
        objects carried, or another layout's door cells). The doors and objects are moved, not
        made anew, so MiniGrid's own success tests (which compare objects) still hold."""
        values = [int(v) for v in np.asarray(state).reshape(-1)]
        if len(values) != len(self.features):
            return False
        n_doors, n_objects = len(self.doors), len(self.objects)
        cell, direction = values[0], values[1]
        door_values = values[2:2 + n_doors]
        object_values = values[2 + n_doors:2 + n_doors + n_objects]
        if values[2 + n_doors + n_objects:] != self._door_cells or sum(v == self.carried for v in object_values) > 1:
            return False
        for o, d, value in self._unseen:  # unseen: where the layout put it, and only so while its door is locked
            if (object_values[o] == value) != (door_values[d] == LOCKED):
                return False
            if object_values[o] == value:
                object_values[o] = self.cell(getattr(self.layout, self.objects[o]))
        base, grid = self.base, self.base.grid
        for o in self._objects:  # lift every object, then put each where the state says
            if self._object_value(o) < self.n_cells:
                grid.set(int(o.cur_pos[0]), int(o.cur_pos[1]), None)
        base.carrying = None
        ok = True
        for o, v in zip(self._objects, object_values):
            if v == self.carried:
                base.carrying, o.cur_pos = o, np.array((-1, -1))
            elif v == self.gone and o.type == "box":
                continue
            elif v < self.n_cells and grid.get(*self.xy(v)) is None:
                grid.set(*self.xy(v), o)
                o.cur_pos = np.array(self.xy(v))
            else:
                ok = False
        for d, v in zip(self._doors, door_values):
            d.is_open, d.is_locked = v == OPEN, v == LOCKED
        xy = self.xy(cell)
        there = grid.get(*xy)
        if not ok or direction > 3 or (there is not None and not (there.type == "door" and there.is_open)):
            self._rebuild(self.layout)  # leave the env in a real state
            return False
        base.agent_pos, base.agent_dir, base.step_count = xy, direction, 0
        return True

    def starts(self) -> list[np.ndarray]:
        """The layout's start states: every free cell of :meth:`start_region`, every direction,
        the doors and objects as MiniGrid placed them."""
        self._rebuild(self.layout)
        start = self._obs()
        x0, y0, w, h = self.start_region()
        grid = self.base.grid
        cells = [(x, y) for y in range(y0, y0 + h) for x in range(x0, x0 + w) if grid.get(x, y) is None]
        out = []
        for xy in cells:
            for d in range(4):
                s = start.copy()
                s[0], s[1] = self.cell(xy), d
                out.append(s)
        return out

    def scoring_layouts(self) -> tuple[Layout, ...]:
        """The layouts the exact scoring covers: every layout where there are few, else 20 drawn."""
        return env_layouts(self.key) if self.enumerate_layouts else env_layouts(self.key, n=20)


def _no_image() -> None:
    return None


def _make(key: tuple) -> SymbolicMiniGridEnv:
    cls, kwargs = key
    return cls(**dict(kwargs))


# -- the envs ---------------------------------------------------------------------------------


class MiniGridDoorKeyEnv(SymbolicMiniGridEnv):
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

    `MultiDiscrete([n, 4, 3, n + 1, n])` with `n = (N-2)**2`, the cells inside MiniGrid's outer
    wall, read off `env.unwrapped`: `cell` (the agent's `(y-1) * (N-2) + x - 1`), `dir`
    (MiniGrid's `agent_dir`, 0 east, 1 south, 2 west, 3 north), `door` (0 open, 1 closed, 2
    locked), `key` (the key's cell, or `n` while carried) and the layout feature `door_cell`
    (the door's cell, which also places the wall). The goal is always the bottom right corner,
    so it is no feature.

    What the models condition on: moving forward is blocked by the wall, the door unless it is
    open, and the key while it lies ahead, so the navigation fragment reads every feature, and
    with it every task: `describe()` shows one component of all five features, whose parents
    under every action are all five. That is 5 x 9,720 = 48,600 parent-action pairs at 5x5,
    261,120 at 6x6 and 2,877,120 at 8x8; the counts grow with the pairs visited.
    With 5x5 layouts that is 2 door cells, 3 key cells and 3 left-room cells; every new layout
    is new parent values, explored afresh (nothing carries over from one wall column to another
    in a tabular model), so the steps needed grow with the number of layouts: 6 at 5x5, about
    36 at 6x6 and several hundred at 8x8.

    ## Rewards

    MiniGrid's: `1 - 0.9 * step_count / max_steps` on reaching the goal, 0 otherwise. Only the
    goal pays, so CSRL's goal-directed tasks (the default) matter here. The reward depends on
    the step count, which no feature holds: a learner's reward estimate at the goal is the mean
    of what it was paid there, not a function of the state (see the exact optimum below).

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
    - `reward`: `"minigrid"` (MiniGrid's own, the default) or `"step_cost"`: `-0.9 / max_steps`
      a step and 1 at the goal, the same return on success as a function of the state (a
      timeout costs -0.9 instead of 0).

    ## Exact Optimum

    :func:`layout_model` builds, for one layout, every symbolic state reachable from its starts
    by stepping the real env, and :func:`exact_optimum` solves it: the fewest steps to the goal
    from every start, hence MiniGrid's optimal return. Over the six 5x5 layouts and their 48
    starts the optimal mean return is 0.9646 (9.8 steps on average, of MiniGrid's 250).
    :func:`optimality_gap` scores a trained model's deployment policy from every start of
    every layout the same way (6x6: all its layouts; 8x8 and 16x16: 20 drawn).

    ## What CSRL can do with it

    Measured with seed 0 (5x5 and 6x6 by `python -m pytest tests/test_envs.py -m slow -k DoorKey`):
    5x5 is optimal from every start of every layout after 1,000 steps; 6x6
    (registered as `CSRL/MiniGrid-DoorKey-6x6-v0`) after 30,000 steps within 0.0003 (one
    layout's starts take a step more: the step-count reward above). `MiniGridDoorKeyEnv(8)`
    reaches a 0.95 success rate over 50 episodes after 20,454 steps, but after 60,000 its
    deployment policy is still 0.48 short on 20 drawn layouts (every new layout is explored
    afresh), in 4.1 GB: its tasks have 3.2 million states each. 16x16 has 202 million per
    task, which CSRL's dense planning refuses; it is not registered.
    """

    doors = ("door",)
    objects = ("key",)
    action_names = ("left", "right", "forward", "pickup", "toggle")

    def __init__(self, size: int = 5, render_mode: str | None = None, reward: str = "minigrid"):
        if size not in (5, 6, 8, 16):
            raise ValueError(f"size must be 5, 6, 8 or 16 (MiniGrid's DoorKey sizes), got {size!r}")
        self.size = size
        self.enumerate_layouts = size <= 6
        super().__init__(f"MiniGrid-DoorKey-{size}x{size}-v0", render_mode, reward)

    @property
    def key(self) -> tuple:
        return (type(self), (("size", self.size),))

    def carried_metadata(self) -> dict[str, Any]:
        return doorkey_metadata(self.size)

    def start_region(self) -> tuple[int, int, int, int]:
        return 0, 0, self.layout.door[0], self.height  # left of the wall


class MiniGridUnlockEnv(SymbolicMiniGridEnv):
    """
    MiniGrid's Unlock as a symbolic `MultiDiscrete` feature vector, with a get key / open door
    hierarchy.

    ## Description

    MiniGrid's `Unlock-v0`: two 6x6 rooms side by side, joined by a locked door in the wall
    between them; the agent starts in the left room with the door's key lying there and must
    open the door. Each reset draws a new layout: the door's row, the key's cell, the agent's
    cell and direction (and the colors, which no feature needs).

    The hierarchy: `get_key` (navigation and `pickup`, ends once the key is carried) and
    `open_door` (navigation and `toggle`, ends once the door is open, which ends the episode),
    sharing one navigation fragment.

    ## Action Space

    `Discrete(5)`: 0 `left`, 1 `right`, 2 `forward`, 3 `pickup`, 4 `toggle` (MiniGrid's 0, 1, 2,
    3 and 5).

    ## Observation Space

    `MultiDiscrete([36, 4, 3, 37, 4])`: `cell` (of the 9x4 cells inside the 11x6 grid's outer
    wall), `dir`, `door` (0 open, 1 closed, 2 locked), `key` (its cell, 36 while carried) and
    the layout feature `door_row` (the door's row inside the outer wall; its column is fixed).
    Forward is blocked by the walls, the locked door and the key, so the navigation reads every
    feature; there are 4 door rows and 16 key cells, 64 layouts.

    ## Rewards

    MiniGrid's: `1 - 0.9 * step_count / max_steps` on opening the door, 0 otherwise.

    ## Starting State

    MiniGrid's: a random layout, the agent on a free cell of the left room facing a random way,
    the key on the floor, the door locked. `reset(options={"layout", "state"})` as DoorKey's.

    ## Episode End

    Terminated once the door is open; truncated at MiniGrid's `max_steps` (288).

    ## Arguments

    - `render_mode`, `reward`: as DoorKey's.

    ## Exact Optimum

    Over its 64 layouts and their starts (by :func:`layout_model`): the optimal mean return is 0.9710.
    """

    doors = ("door",)
    objects = ("key",)
    action_names = ("left", "right", "forward", "pickup", "toggle")
    door_rows = True

    def __init__(self, render_mode: str | None = None, reward: str = "minigrid"):
        super().__init__("MiniGrid-Unlock-v0", render_mode, reward)

    def carried_metadata(self) -> dict[str, Any]:
        return unlock_metadata()

    def start_region(self) -> tuple[int, int, int, int]:
        return 0, 0, 6, 6  # the left room


class MiniGridUnlockPickupEnv(SymbolicMiniGridEnv):
    """
    MiniGrid's UnlockPickup as a symbolic `MultiDiscrete` feature vector, with a get key / open
    door / put the key down / get box hierarchy.

    ## Description

    MiniGrid's `UnlockPickup-v0`: Unlock's two rooms with a box in the right one; the agent must
    fetch the key, open the door, put the key down (it can carry one object) and pick up the
    box. Each reset draws the door's row, the key's and the box's cells and the agent's start.

    The hierarchy: `get_key` (navigation and `pickup`, ends once the key is carried),
    `open_door` (navigation and `toggle`, ends once the door is open), `drop_key` (with the door
    open: `left`, `right` and `drop`, no step forward, ends once the key is down) and `get_box`
    (navigation and `pickup`, ends once the box is carried, which ends the episode, or once the
    key is carried again: `drop_key` then puts it back). `drop_key` turns where `open_door`
    ended, before the door, and puts the key beside it in the left room, out of the box's way.

    ## Action Space

    `Discrete(6)`: 0 `left`, 1 `right`, 2 `forward`, 3 `pickup`, 4 `drop`, 5 `toggle` (MiniGrid's
    0-5).

    ## Observation Space

    `MultiDiscrete([36, 4, 3, 37, 39, 4])`: `cell`, `dir`, `door`, `key` (36 while carried),
    `box` (36 while carried, 37 once toggled: MiniGrid replaces a toggled box by its contents,
    here nothing, and the episode can then only time out; 38 while the door is locked) and
    `door_row`. Each task plans over 2.5 million states; `describe()` counts 15.0 million
    parent-action pairs. Two choices keep what CSRL must visit small:

    - **The box is unseen behind the locked door** (`unseen = {"box": "door"}`), as MiniGrid's
      own agent cannot see through it. Seen, its 16 cells would multiply the layouts of
      `get_key` and `open_door` by 16 (1,024 instead of 64), each explored afresh, since the
      navigation reads every feature. Unseen, opening the door reveals it: a toggle with 16
      outcomes, learned like any stochastic one (it widens the rows of `open_door`'s model to
      16 outcomes, most of this env's memory).
    - **The key goes down beside the door.** With the navigation in `drop_key`, the key could
      lie on any cell, each a new parent value of the navigation afterwards: with seed 0,
      60,000 steps then gave 2% successes in the last 50 episodes. Beside the door it lies on
      one of two cells per door row. This is the hierarchy's own cost: an agent free to walk
      could put the key down on its way, a step or two sooner.

    ## Rewards

    MiniGrid's: `1 - 0.9 * step_count / max_steps` on picking up the box, 0 otherwise.

    ## Starting State

    MiniGrid's: as Unlock's, with the box on the floor of the right room.

    ## Episode End

    Terminated once the box is picked up; truncated at MiniGrid's `max_steps` (288).

    ## Arguments

    - `render_mode`, `reward`: as DoorKey's.

    ## Exact Optimum

    Over 20 drawn layouts and all their starts (by :func:`layout_model`, 4 minutes): 0.9498.

    ## What CSRL can do with it

    Learn it: over 5 seeds the 50-episode success rate reaches 0.95 after 52,684 steps (median;
    49,380-55,154), in about 6 GB (`docs/RESULTS.md`, "MiniGrid"). After 100,000 steps (seed 0)
    the deployment policy is 0.0113 short of MiniGrid's optimal return over every start of the
    20 scored layouts, of which 0.0041 (1.3 steps a start) is the hierarchy's own cost: the
    fewest steps with each task's actions are 17.38 a start, against 16.08 for an agent free to
    put the key down on its way. The rest is MiniGrid's step-count reward, which no feature
    holds (R-MAX's reward on picking up the box is the mean of what it was paid there): with
    `reward="step_cost"` the same run takes 17.43 steps a start, 0.0042 short in all.

    The baselines: flat R-MAX (`FactoredRMAX(env)`, 6.6 GB) and R-MAXQ run on it; Factored
    R-MAX and epsilon-greedy inside the tasks with the true DBN (`task_selection="random"`)
    need more than 17 GB for their models here.
    """

    doors = ("door",)
    objects = ("key", "box")
    action_names = ("left", "right", "forward", "pickup", "drop", "toggle")
    door_rows = True
    enumerate_layouts = False
    unseen = {"box": "door"}

    def __init__(self, render_mode: str | None = None, reward: str = "minigrid"):
        super().__init__("MiniGrid-UnlockPickup-v0", render_mode, reward)

    def carried_metadata(self) -> dict[str, Any]:
        return unlockpickup_metadata()

    def start_region(self) -> tuple[int, int, int, int]:
        return 0, 0, 6, 6  # the left room


class MiniGridRedBlueDoorsEnv(SymbolicMiniGridEnv):
    """
    MiniGrid's RedBlueDoors as a symbolic `MultiDiscrete` feature vector, with an open red /
    open blue hierarchy.

    ## Description

    MiniGrid's `RedBlueDoors-6x6-v0`: a room with a red door in its left wall and a blue door in
    its right wall, each in a random row; the agent must open the red door, then the blue one.
    Opening the blue door first ends the episode unpaid. Each reset draws both rows and the
    agent's start in the room.

    The hierarchy: `open_red` (navigation and `toggle`, ends once the red door is open) and
    `open_blue` (only once the red one is open; ends the episode), sharing one navigation
    fragment.

    ## Action Space

    `Discrete(4)`: 0 `left`, 1 `right`, 2 `forward`, 3 `toggle` (MiniGrid's 0, 1, 2 and 5).

    ## Observation Space

    `MultiDiscrete([40, 4, 2, 2, 4, 4])`: `cell` (of the 10x4 cells inside the 12x6 grid's
    outer wall: the room, its doorways and the corridors beyond them), `dir`, `red_door`,
    `blue_door` (0 open, 1 closed), `red_door_row`, `blue_door_row` (4 rows each: 16 layouts).

    ## Rewards

    MiniGrid's: `1 - 0.9 * step_count / max_steps` on opening the blue door after the red one,
    0 otherwise.

    ## Starting State

    MiniGrid's: a random layout, the agent on a free cell of the room, facing a random way, both
    doors closed.

    ## Episode End

    Terminated once the blue door is opened (paid or not), or the red one after the blue one;
    truncated at MiniGrid's `max_steps` (720).

    ## Arguments

    - `render_mode`, `reward`: as DoorKey's.

    ## Exact Optimum

    Over its 16 layouts and their starts (by :func:`layout_model`): the optimal mean return is 0.9841.
    """

    doors = ("red_door", "blue_door")
    doors_by_color = True
    action_names = ("left", "right", "forward", "toggle")
    door_rows, lockable = True, False

    def __init__(self, render_mode: str | None = None, reward: str = "minigrid"):
        super().__init__("MiniGrid-RedBlueDoors-6x6-v0", render_mode, reward)

    def carried_metadata(self) -> dict[str, Any]:
        return redbluedoors_metadata()

    def start_region(self) -> tuple[int, int, int, int]:
        return 3, 0, 6, 6  # the room between the doors


class MiniGridKeyCorridorEnv(SymbolicMiniGridEnv):
    """
    MiniGrid's KeyCorridorS3R1 as a symbolic `MultiDiscrete` feature vector, with an open door /
    get key / unlock / drop key / get ball hierarchy.

    ## Description

    MiniGrid's `KeyCorridorS3R1-v0`: a row of three one-cell rooms, the agent in the middle
    one; the key lies behind a closed door on the left, the ball behind a locked door on the
    right, and the agent must pick up the ball (carrying one object at a time, so the key must
    be put down first). The layouts differ only in their colors and the agent's direction, so
    the symbolic state space is one layout's: 156 reachable states. (S3R2 and S3R3 add rooms
    whose doors vary in number between layouts; a fixed feature vector cannot hold them.)

    The hierarchy: `open_door` (toggle, while the left door is closed), `get_key` (pickup),
    `unlock` (toggle, with the key), `drop_key` (drop, once the right door is open) and
    `get_ball` (pickup, which ends the episode), over one navigation fragment.

    ## Action Space

    `Discrete(6)`: 0 `left`, 1 `right`, 2 `forward`, 3 `pickup`, 4 `drop`, 5 `toggle`.

    ## Observation Space

    `MultiDiscrete([5, 4, 3, 3, 6, 6, 1, 1])`: `cell` (of the 5x1 cells inside the outer
    wall), `dir`, `left_door`, `right_door` (0 open, 1 closed, 2 locked), `key`, `ball` (their
    cells, 5 while carried) and the doors' rows (always 0: the one row inside the outer wall).

    ## Rewards

    MiniGrid's: `1 - 0.9 * step_count / max_steps` on picking up the ball, 0 otherwise.

    ## Starting State

    The agent in the middle cell facing a random way, the left door closed, the right one
    locked, the key and the ball in their rooms.

    ## Episode End

    Terminated once the ball is picked up; truncated at MiniGrid's `max_steps` (270).

    ## Arguments

    - `render_mode`, `reward`: as DoorKey's.

    ## Exact Optimum

    Over its 4 starts (by :func:`layout_model`): the optimal mean return is 0.9500 (14 to 16
    steps).

    ## What CSRL can do with it

    With seed 0, CSRL's deployment policy is as good as this hierarchy allows after 2,000
    steps: 2 steps a start more than the optimum (0.0067 short), the same with
    `reward="step_cost"`, while flat R-MAX reaches the optimum. The hierarchy is recursively
    optimal, not hierarchically optimal (Dietterich's terms): `drop_key` starts only once
    the right door is open and puts the key down as soon as it can, and the optimal route
    puts it down elsewhere.
    """

    doors = ("left_door", "right_door")
    objects = ("key", "ball")
    action_names = ("left", "right", "forward", "pickup", "drop", "toggle")
    door_rows = True

    def __init__(self, render_mode: str | None = None, reward: str = "minigrid"):
        super().__init__("MiniGrid-KeyCorridorS3R1-v0", render_mode, reward)

    def carried_metadata(self) -> dict[str, Any]:
        return keycorridor_metadata()

    def start_region(self) -> tuple[int, int, int, int]:
        return 2, 0, 3, 3  # the middle room


class MiniGridEmptyEnv(SymbolicMiniGridEnv):
    """
    MiniGrid's Empty-Random as a symbolic `MultiDiscrete` feature vector: the flat baseline.

    ## Description

    MiniGrid's `Empty-Random-5x5-v0`: an empty room, the goal in the bottom right corner, the
    agent starting on a random cell facing a random way. No hierarchy helps here: the env
    carries the flat default (one task over both features and the three moves, R-MAX), so it
    shows what CSRL costs where there is nothing to decompose.

    ## Action Space

    `Discrete(3)`: 0 `left`, 1 `right`, 2 `forward`.

    ## Observation Space

    `MultiDiscrete([9, 4])`: `cell` (of the 3x3 floor) and `dir`.

    ## Rewards

    MiniGrid's: `1 - 0.9 * step_count / max_steps` on reaching the goal, 0 otherwise.

    ## Starting State

    A random free cell and direction.

    ## Episode End

    Terminated on the goal; truncated at MiniGrid's `max_steps` (100).

    ## Arguments

    - `render_mode`, `reward`: as DoorKey's.

    ## Exact Optimum

    Over its 32 starts (by :func:`layout_model`): the optimal mean return is 0.9685.
    """

    def __init__(self, render_mode: str | None = None, reward: str = "minigrid"):
        super().__init__("MiniGrid-Empty-Random-5x5-v0", render_mode, reward)

    def carried_metadata(self) -> dict[str, Any]:
        return empty_metadata()


# -- exact scoring ----------------------------------------------------------------------------


@dataclass
class LayoutModel:
    """The symbolic states of one layout reachable from its starts, and the real env's
    deterministic transitions between them (an unreachable or impossible state is never listed)."""

    layout: Layout
    states: np.ndarray  # int64[K, F]: the feature vectors
    next_index: np.ndarray  # int64[K, A]: the index of the successor (itself where terminated)
    terminated: np.ndarray  # bool[K, A]
    success: np.ndarray  # bool[K, A]: terminated and paid (RedBlueDoors also ends unpaid)
    starts: np.ndarray  # int64[S]: indices of the start states

    def steps_to_goal(self) -> np.ndarray:
        """``float64[K]``: the fewest steps to success from each state (``inf`` where there is
        no way), by value iteration on the step count: every step pays -1, an unpaid end
        ``-inf``, values start at ``-inf`` (no way known), and the steps are minus the values."""
        cost = np.where(self.terminated & ~self.success, -np.inf, -1.0).reshape(-1)
        mdp = tabular.choice_mdp(cost, tabular.deterministic_matrix(self.next_index, self.terminated), self.next_index.shape[1])
        values, _ = tabular.value_iteration(mdp, np.full(len(self.states), -np.inf), tol=0.0, max_sweeps=len(self.states) + 1)
        return 0.0 - values

    def policy_steps(self, actions: np.ndarray, horizon: int) -> np.ndarray:
        """``float64[S]``: the steps a deterministic policy (an action per state) takes from each
        start to success, ``inf`` where it does not succeed within ``horizon``."""
        index = self.starts.copy()
        steps = np.full(len(index), np.inf)
        alive = np.arange(len(index))
        for t in range(1, horizon + 1):
            a = actions[index]
            done, paid = self.terminated[index, a], self.success[index, a]
            steps[alive[done & paid]] = t
            index, alive = self.next_index[index, a][~done], alive[~done]
            if not alive.size:
                break
        return steps


def layout_model(env: SymbolicMiniGridEnv, layout: int | Layout) -> LayoutModel:
    """Every symbolic state of one layout reachable from its starts, found breadth first by
    stepping the real env (:meth:`SymbolicMiniGridEnv.set_state`, then MiniGrid's ``step``)."""
    env._rebuild(layout)
    layout = env.layout
    starts = env.starts()
    index = {tuple(int(v) for v in s): i for i, s in enumerate(starts)}
    states = list(index)
    n_actions = len(env.action_names)
    nxt, term, paid = [], [], []
    queue = deque(range(len(states)))
    while queue:
        i = queue.popleft()
        row_n, row_t, row_p = [], [], []
        for a in range(n_actions):
            if not env.set_state(states[i]):
                raise RuntimeError(f"{states[i]} was reached in {layout} but cannot be set")
            obs, reward, terminated, _, _ = env.step(a)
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
            row_p.append(terminated and reward > 0)
        while len(nxt) <= i:
            nxt.append(None)
            term.append(None)
            paid.append(None)
        nxt[i], term[i], paid[i] = row_n, row_t, row_p
    return LayoutModel(
        layout, np.array(states, dtype=np.int64), np.array(nxt, dtype=np.int64), np.array(term, dtype=bool),
        np.array(paid, dtype=bool), np.arange(len(starts)),
    )


@functools.lru_cache(maxsize=32)
def env_layouts(key: tuple, n: int | None = None, seed: int = 0) -> tuple[Layout, ...]:
    """Distinct layouts of the env ``key`` makes (:attr:`SymbolicMiniGridEnv.key`): all of them
    (found by drawing reset seeds until no new one appears in 500 draws), or ``n`` drawn from
    seeds ``seed, seed + 1, ...``."""
    env = _make(key)
    found: dict[tuple, Layout] = {}
    misses, s = 0, seed
    while (n is None and misses < 500) or (n is not None and len(found) < n):
        env._rebuild(s)
        if env.layout.cells in found:  # two seeds drawing the same cells are one layout
            misses += 1
        else:
            found[env.layout.cells], misses = env.layout, 0
        s += 1
    return tuple(found.values())


def doorkey_layouts(size: int, n: int | None = None, seed: int = 0) -> tuple[Layout, ...]:
    """Distinct layouts of ``MiniGrid-DoorKey-{size}x{size}-v0`` (:func:`env_layouts`)."""
    return env_layouts((MiniGridDoorKeyEnv, (("size", size),)), n, seed)


@functools.lru_cache(maxsize=256)
def cached_layout_model(key: tuple, layout: Layout) -> LayoutModel:
    """:func:`layout_model` of a layout of the env ``key`` makes, built once per process (the
    scoring queries the same layouts again and again while a model learns)."""
    return layout_model(_make(key), layout)


def minigrid_return(steps: np.ndarray, max_steps: int) -> np.ndarray:
    """MiniGrid's return for succeeding after ``steps`` steps (0 where ``inf``: never)."""
    return np.where(np.isfinite(steps), 1.0 - 0.9 * steps / max_steps, 0.0)


def exact_optimum(env: SymbolicMiniGridEnv, layouts: tuple[Layout, ...] | None = None) -> float:
    """MiniGrid's optimal mean return over the starts of ``layouts`` (default: the env's
    :meth:`~SymbolicMiniGridEnv.scoring_layouts`), each start weighted alike."""
    returns = []
    for layout in layouts if layouts is not None else env.scoring_layouts():
        model = cached_layout_model(env.key, layout)
        returns.append(minigrid_return(model.steps_to_goal()[model.starts], env.base.max_steps))
    return float(np.mean(np.concatenate(returns)))


def optimality_gap(model, env: gym.Env, layouts: tuple[Layout, ...] | None = None) -> float:
    """The mean shortfall from MiniGrid's optimal return of ``model.predict(deterministic=True)``'s
    policy over every start of ``layouts`` (default: the env's scoring layouts), exact: each
    layout's reachable states queried in one batched ``predict`` and rolled out."""
    base = env.unwrapped
    max_steps = base.base.max_steps
    gaps = []
    for layout in layouts if layouts is not None else base.scoring_layouts():
        lm = cached_layout_model(base.key, layout)
        actions = model.predict(lm.states, deterministic=True)[0]
        gaps.append(minigrid_return(lm.steps_to_goal()[lm.starts], max_steps) - minigrid_return(lm.policy_steps(actions, max_steps), max_steps))
    return float(np.mean(np.concatenate(gaps)))


# -- hierarchies, DBNs and MAXQ hierarchies ----------------------------------------------------


def doorkey_features(size: int) -> dict[str, int]:
    """The features of DoorKey-``size``: cell, dir, door, key (``(size - 2)**2`` while carried), door_cell."""
    return symbolic_features(size, size, ("door",), ("key",))


def _goal_cell(size: int) -> int:
    return (size - 3) * (size - 2) + (size - 3)  # MiniGrid's DoorKey goal: the bottom right corner (size - 2, size - 2)


def _key_and_door_tasks(features: dict[str, int]) -> list:
    """``get_key`` (pickup, ends once the key is carried) and ``open_door`` (toggle, ends once
    the door is open), each starting only where it can succeed, over the ``navigate`` fragment."""
    from sb3_csrl.hierarchy import Task

    everything, carried = list(features), features["cell"]
    return [
        Task("get_key", everything, ["pickup"], input={"not": {"key": carried}}, goal={"key": carried}, children=["navigate"]),
        Task(
            "open_door", everything, ["toggle"], input={"any": [{"door": CLOSED}, {"door": LOCKED, "key": carried}]},
            goal={"door": OPEN}, children=["navigate"],
        ),
    ]


def doorkey_hierarchy(size: int):
    """Get the key, open the door, reach the goal: three tasks sharing one navigation fragment;
    each may start only where it can succeed."""
    from sb3_csrl.hierarchy import Fragment, Hierarchy, Task

    features = doorkey_features(size)
    return Hierarchy(
        features=features,
        actions=list(MiniGridDoorKeyEnv.action_names),
        nodes=[
            *_key_and_door_tasks(features),
            Task("reach_goal", list(features), [], input={"door": OPEN}, goal={"cell": _goal_cell(size)}, children=["navigate"]),
            Fragment("navigate", list(features), MOVES),
        ],
        root=["get_key", "open_door", "reach_goal"],
        r_max=1.0,
    )


def doorkey_maxq(size: int):
    """The MAXQ hierarchy for R-MAXQ: root -> get_key, open_door, reach_goal, each over the
    moves and its own action, ending where the CSRL task's goal holds."""
    from sb3_csrl.maxq import MaxQHierarchy, MaxQTask

    return MaxQHierarchy(
        features=doorkey_features(size), actions=list(MiniGridDoorKeyEnv.action_names),
        tasks=[
            MaxQTask("root", ["get_key", "open_door", "reach_goal"]),
            MaxQTask("get_key", [*MOVES, "pickup"], terminal={"key": doorkey_features(size)["cell"]}),
            MaxQTask("open_door", [*MOVES, "toggle"], terminal={"door": OPEN}),
            MaxQTask("reach_goal", MOVES, terminal={"cell": _goal_cell(size)}),
        ],
        r_max=1.0,
    )


def _dbn(features: dict[str, int], actions: tuple[str, ...], paid: dict[str, list[str]]) -> dict[str, dict[str, list[str]]]:
    """The true DBN of a symbolic MiniGrid env: a turn changes the direction alone; forward's cell
    reads every feature (walls, doors, objects ahead); pickup changes the objects by cell,
    direction and the objects; drop the objects by every feature (the cell ahead must be
    free); toggle the doors by every feature (a door ahead, the key carried, a box ahead too).
    ``paid``: each action's reward parents (where only that action can succeed)."""
    names = list(features)
    objects = [f for f in names if f in _CARRIABLE]
    doors = [f for f in names if f.endswith("door")]
    own = {f: [f] for f in names}
    out = {}
    for a in actions:
        parents = dict(own)
        if a in ("left", "right"):
            parents["dir"] = ["dir"]
        elif a == "forward":
            parents["cell"] = names
        elif a == "pickup":
            parents.update({o: ["cell", "dir", *objects] for o in objects})
        elif a == "drop":
            parents.update({o: names for o in objects})
        elif a == "toggle":
            parents.update({d: names for d in doors})
            parents.update({o: names for o in objects if o == "box"})
        parents["reward"] = paid.get(a, ["cell"])
        out[a] = parents
    return out


def doorkey_dbn(size: int) -> dict[str, dict[str, list[str]]]:
    """The true DBN (see :func:`_dbn`): only forward pays (the goal), reading every feature."""
    features = doorkey_features(size)
    return _dbn(features, MiniGridDoorKeyEnv.action_names, {"forward": list(features)})


def doorkey_metadata(size: int) -> dict[str, Any]:
    """What a :class:`MiniGridDoorKeyEnv` carries for sb3_csrl: the hierarchy, the DBN and the
    MAXQ hierarchy (a picklable function of the size)."""
    from sb3_csrl.wrappers import carried_metadata

    return carried_metadata(doorkey_hierarchy(size), dbn=doorkey_dbn(size), maxq_hierarchy=functools.partial(doorkey_maxq, size))


def unlock_features() -> dict[str, int]:
    """The features of Unlock: cell, dir, door, key, door_row on the 11x6 grid."""
    return symbolic_features(11, 6, ("door",), ("key",), door_rows=True)


def unlock_hierarchy():
    """Get the key, open the door (which ends the episode), over one navigation fragment."""
    from sb3_csrl.hierarchy import Fragment, Hierarchy

    features = unlock_features()
    return Hierarchy(
        features=features, actions=list(MiniGridUnlockEnv.action_names),
        nodes=[*_key_and_door_tasks(features), Fragment("navigate", list(features), MOVES)],
        root=["get_key", "open_door"], r_max=1.0,
    )


def unlock_maxq():
    """root -> get_key, open_door for R-MAXQ."""
    from sb3_csrl.maxq import MaxQHierarchy, MaxQTask

    features = unlock_features()
    return MaxQHierarchy(
        features=features, actions=list(MiniGridUnlockEnv.action_names),
        tasks=[
            MaxQTask("root", ["get_key", "open_door"]),
            MaxQTask("get_key", [*MOVES, "pickup"], terminal={"key": features["cell"]}),
            MaxQTask("open_door", [*MOVES, "toggle"], terminal={"door": OPEN}),
        ],
        r_max=1.0,
    )


def unlock_metadata() -> dict[str, Any]:
    """The hierarchy, the DBN (only toggle pays) and the MAXQ hierarchy of :class:`MiniGridUnlockEnv`."""
    from sb3_csrl.wrappers import carried_metadata

    features = unlock_features()
    dbn = _dbn(features, MiniGridUnlockEnv.action_names, {"forward": ["cell"], "toggle": list(features)})
    return carried_metadata(unlock_hierarchy(), dbn=dbn, maxq_hierarchy=unlock_maxq)


def unlockpickup_features() -> dict[str, int]:
    """The features of UnlockPickup: cell, dir, door, key, box, door_row on the 11x6 grid."""
    return symbolic_features(11, 6, ("door",), ("key", "box"), door_rows=True, unseen=("box",))


def unlockpickup_hierarchy():
    """Get the key, open the door, put the key down, pick up the box (which ends the episode)."""
    from sb3_csrl.hierarchy import Fragment, Hierarchy, Task

    features = unlockpickup_features()
    everything, carried = list(features), features["cell"]
    down = {"not": {"key": carried}}
    box_or_key = {"any": [{"box": carried}, {"key": carried}]}  # picking the key up again ends get_box unpaid
    return Hierarchy(
        features=features, actions=list(MiniGridUnlockPickupEnv.action_names),
        nodes=[
            *_key_and_door_tasks(features),
            Task("drop_key", everything, ["left", "right", "drop"], input={"door": OPEN, "key": carried}, goal=down),
            Task("get_box", everything, ["pickup"], input={"door": OPEN, **down}, goal=box_or_key, children=["navigate"]),
            Fragment("navigate", everything, MOVES),
        ],
        root=["get_key", "open_door", "drop_key", "get_box"], r_max=1.0,
    )


def unlockpickup_maxq():
    """root -> get_key, open_door, drop_key, get_box for R-MAXQ."""
    from sb3_csrl.maxq import MaxQHierarchy, MaxQTask

    features = unlockpickup_features()
    carried = features["cell"]
    return MaxQHierarchy(
        features=features, actions=list(MiniGridUnlockPickupEnv.action_names),
        tasks=[
            MaxQTask("root", ["get_key", "open_door", "drop_key", "get_box"]),
            MaxQTask("get_key", [*MOVES, "pickup"], terminal={"key": carried}),
            MaxQTask("open_door", [*MOVES, "toggle"], terminal={"door": OPEN}),
            MaxQTask("drop_key", ["left", "right", "drop"], terminal={"not": {"key": carried}}),
            MaxQTask("get_box", [*MOVES, "pickup"], terminal={"any": [{"box": carried}, {"key": carried}]}),
        ],
        r_max=1.0,
    )


def unlockpickup_metadata() -> dict[str, Any]:
    """The hierarchy, the DBN (only pickup pays) and the MAXQ hierarchy of :class:`MiniGridUnlockPickupEnv`."""
    from sb3_csrl.wrappers import carried_metadata

    features = unlockpickup_features()
    dbn = _dbn(features, MiniGridUnlockPickupEnv.action_names, {"pickup": list(features)})
    return carried_metadata(unlockpickup_hierarchy(), dbn=dbn, maxq_hierarchy=unlockpickup_maxq)


def redbluedoors_features() -> dict[str, int]:
    """The features of RedBlueDoors-6x6: cell, dir, red_door, blue_door and their rows on the 12x6 grid."""
    return symbolic_features(12, 6, ("red_door", "blue_door"), (), door_rows=True, lockable=False)


def redbluedoors_hierarchy():
    """Open the red door, then the blue one (which ends the episode), over one navigation fragment."""
    from sb3_csrl.hierarchy import Fragment, Hierarchy, Task

    features = redbluedoors_features()
    everything = list(features)
    return Hierarchy(
        features=features, actions=list(MiniGridRedBlueDoorsEnv.action_names),
        nodes=[
            Task("open_red", everything, ["toggle"], input={"red_door": CLOSED}, goal={"red_door": OPEN}, children=["navigate"]),
            Task("open_blue", everything, ["toggle"], input={"red_door": OPEN}, goal={"blue_door": OPEN}, children=["navigate"]),
            Fragment("navigate", everything, MOVES),
        ],
        root=["open_red", "open_blue"], r_max=1.0,
    )


def redbluedoors_maxq():
    """root -> open_red, open_blue for R-MAXQ."""
    from sb3_csrl.maxq import MaxQHierarchy, MaxQTask

    return MaxQHierarchy(
        features=redbluedoors_features(), actions=list(MiniGridRedBlueDoorsEnv.action_names),
        tasks=[
            MaxQTask("root", ["open_red", "open_blue"]),
            MaxQTask("open_red", [*MOVES, "toggle"], terminal={"red_door": OPEN}),
            MaxQTask("open_blue", [*MOVES, "toggle"], terminal={"blue_door": OPEN}),
        ],
        r_max=1.0,
    )


def redbluedoors_metadata() -> dict[str, Any]:
    """The hierarchy, the DBN (only toggle pays) and the MAXQ hierarchy of :class:`MiniGridRedBlueDoorsEnv`."""
    from sb3_csrl.wrappers import carried_metadata

    features = redbluedoors_features()
    dbn = _dbn(features, MiniGridRedBlueDoorsEnv.action_names, {"forward": ["cell"], "toggle": list(features)})
    return carried_metadata(redbluedoors_hierarchy(), dbn=dbn, maxq_hierarchy=redbluedoors_maxq)


def keycorridor_features() -> dict[str, int]:
    """The features of KeyCorridorS3R1: cell, dir, the two doors, key, ball and the doors' rows on the 7x3 grid."""
    return symbolic_features(7, 3, ("left_door", "right_door"), ("key", "ball"), door_rows=True)


def keycorridor_hierarchy():
    """Open the left door, get the key, unlock the right door, put the key down, pick up the ball."""
    from sb3_csrl.hierarchy import Fragment, Hierarchy, Task

    features = keycorridor_features()
    everything, carried = list(features), features["cell"]
    down = {"not": {"key": carried}}
    return Hierarchy(
        features=features, actions=list(MiniGridKeyCorridorEnv.action_names),
        nodes=[
            Task("open_door", everything, ["toggle"], input={"left_door": CLOSED}, goal={"left_door": OPEN}, children=["navigate"]),
            Task("get_key", everything, ["pickup"], input={"left_door": OPEN, "right_door": LOCKED, **down}, goal={"key": carried}, children=["navigate"]),
            Task(
                "unlock", everything, ["toggle"], input={"any": [{"right_door": CLOSED}, {"right_door": LOCKED, "key": carried}]},
                goal={"right_door": OPEN}, children=["navigate"],
            ),
            Task("drop_key", everything, ["drop"], input={"right_door": OPEN, "key": carried}, goal=down, children=["navigate"]),
            Task("get_ball", everything, ["pickup"], input={"right_door": OPEN, **down}, goal={"ball": carried}, children=["navigate"]),
            Fragment("navigate", everything, MOVES),
        ],
        root=["open_door", "get_key", "unlock", "drop_key", "get_ball"], r_max=1.0,
    )


def keycorridor_maxq():
    """root -> open_door, get_key, unlock, drop_key, get_ball for R-MAXQ."""
    from sb3_csrl.maxq import MaxQHierarchy, MaxQTask

    features = keycorridor_features()
    carried = features["cell"]
    return MaxQHierarchy(
        features=features, actions=list(MiniGridKeyCorridorEnv.action_names),
        tasks=[
            MaxQTask("root", ["open_door", "get_key", "unlock", "drop_key", "get_ball"]),
            MaxQTask("open_door", [*MOVES, "toggle"], terminal={"left_door": OPEN}),
            MaxQTask("get_key", [*MOVES, "pickup"], terminal={"key": carried}),
            MaxQTask("unlock", [*MOVES, "toggle"], terminal={"right_door": OPEN}),
            MaxQTask("drop_key", [*MOVES, "drop"], terminal={"not": {"key": carried}}),
            MaxQTask("get_ball", [*MOVES, "pickup"], terminal={"ball": carried}),
        ],
        r_max=1.0,
    )


def keycorridor_metadata() -> dict[str, Any]:
    """The hierarchy, the DBN (only pickup pays) and the MAXQ hierarchy of :class:`MiniGridKeyCorridorEnv`."""
    from sb3_csrl.wrappers import carried_metadata

    features = keycorridor_features()
    dbn = _dbn(features, MiniGridKeyCorridorEnv.action_names, {"pickup": list(features)})
    return carried_metadata(keycorridor_hierarchy(), dbn=dbn, maxq_hierarchy=keycorridor_maxq)


def empty_metadata() -> dict[str, Any]:
    """The flat default over Empty-Random-5x5's two features, with its DBN and a one-task MAXQ hierarchy."""
    from sb3_csrl.hierarchy import Hierarchy, Task
    from sb3_csrl.maxq import MaxQHierarchy, MaxQTask
    from sb3_csrl.wrappers import carried_metadata

    features = symbolic_features(5, 5, (), ())
    hierarchy = Hierarchy(features=features, actions=MOVES, nodes=[Task("reach_goal", list(features), MOVES)], root=["reach_goal"], r_max=1.0)
    maxq = MaxQHierarchy(features=features, actions=MOVES, tasks=[MaxQTask("root", MOVES)], r_max=1.0)
    dbn = {"left": {"cell": ["cell"], "dir": ["dir"], "reward": ["cell"]}, "right": {"cell": ["cell"], "dir": ["dir"], "reward": ["cell"]},
           "forward": {"cell": ["cell", "dir"], "dir": ["dir"], "reward": ["cell", "dir"]}}
    return carried_metadata(hierarchy, dbn=dbn, maxq_hierarchy=maxq)
