"""A key-door-goal gridworld from a third-party suite, as a new user would give it to CSRL:
MiniGrid's DoorKey (Farama's ``minigrid``) through a symbolic-state wrapper written from the
README, with a hierarchy (get the key, open the door, reach the goal) and the exact model
that scores a policy from every start.

Nothing here is CSRL's: the features are read off MiniGrid's own state (``env.unwrapped``:
``agent_pos``, ``agent_dir``, ``carrying``, the door's ``is_open`` / ``is_locked``) and every
step is MiniGrid's own ``step``. One layout is kept (MiniGrid draws a new one every reset):
each reset rebuilds the layout of ``layout_seed`` and puts the agent on a random cell of the
left room, facing a random way, so that the tabular state is the agent's place and heading,
whether it carries the key and the door's state. The reward is MiniGrid's:
``1 - 0.9 * step_count / max_steps`` on reaching the goal, 0 otherwise.
"""

from __future__ import annotations

import gymnasium as gym
import minigrid  # noqa: F401  (registers the MiniGrid envs)
import numpy as np
from gymnasium import spaces
from minigrid.core.world_object import Key

from csrl_envs.exact import ExactModel
from sb3_csrl import Fragment, Hierarchy, Task

#: The actions that matter here, by name, and MiniGrid's id of each (drop and done are left out:
#: without drop the key is either where it lies or carried).
ACTIONS = {"left": 0, "right": 1, "forward": 2, "pickup": 3, "toggle": 5}
OPEN, CLOSED, LOCKED = 0, 1, 2  # MiniGrid's door states


class DoorKeyFeatures(gym.Env):
    """MiniGrid's DoorKey as a ``MultiDiscrete([W * H, 4, 2, 3])`` feature vector: the agent's
    cell ``y * W + x``, its direction, whether it carries the key, the door's state."""

    metadata = {"render_modes": []}

    def __init__(self, env_id: str = "MiniGrid-DoorKey-6x6-v0", layout_seed: int = 3) -> None:
        self.env = gym.make(env_id)
        self.base = self.env.unwrapped
        self.layout_seed = layout_seed
        self.env.reset(seed=layout_seed)
        grid, W, H = self.base.grid, self.base.width, self.base.height
        self.width, self.height = W, H
        cells = [(x, y) for x in range(W) for y in range(H)]
        kinds = {xy: (grid.get(*xy).type if grid.get(*xy) is not None else "empty") for xy in cells}
        (self.door,) = [xy for xy in cells if kinds[xy] == "door"]
        (self.key,) = [xy for xy in cells if kinds[xy] == "key"]
        (self.goal,) = [xy for xy in cells if kinds[xy] == "goal"]
        self.starts = [(x, y) for (x, y) in cells if kinds[(x, y)] == "empty" and x < self.door[0]]
        self.features = {"cell": W * H, "dir": 4, "carrying": 2, "door": 3}
        self.observation_space = spaces.MultiDiscrete(list(self.features.values()))
        self.action_space = spaces.Discrete(len(ACTIONS))
        self._ids = list(ACTIONS.values())

    def cell(self, xy: tuple[int, int]) -> int:
        """The cell index of (x, y)."""
        return int(xy[1]) * self.width + int(xy[0])

    def _features(self) -> np.ndarray:
        base = self.base
        door = base.grid.get(*self.door)
        state = OPEN if door.is_open else (LOCKED if door.is_locked else CLOSED)
        return np.array([self.cell(base.agent_pos), int(base.agent_dir), int(base.carrying is not None), state], dtype=np.int64)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.env.reset(seed=self.layout_seed)  # the same layout every episode
        x, y = self.starts[int(self.np_random.integers(len(self.starts)))]
        self.base.agent_pos = (x, y)
        self.base.agent_dir = int(self.np_random.integers(4))
        return self._features(), {}

    def step(self, action):
        _, reward, terminated, truncated, info = self.env.step(self._ids[int(action)])
        return self._features(), float(reward), terminated, truncated, {}

    # -- the exact model, by stepping MiniGrid from every symbolic state ----------------------

    def set_symbolic(self, cell: int, direction: int, carrying: int, door: int) -> bool:
        """Put MiniGrid in a symbolic state; False where no such state exists (the agent on a
        wall, on the key, or in a door that is not open)."""
        base = self.base
        self.env.reset(seed=self.layout_seed)
        xy = (cell % self.width, cell // self.width)
        base.grid.set(*self.key, None if carrying else Key("yellow"))
        base.carrying = Key("yellow") if carrying else None
        d = base.grid.get(*self.door)
        d.is_open, d.is_locked = door == OPEN, door == LOCKED
        there = base.grid.get(*xy)
        if there is not None and not (there.type == "goal" or (there.type == "door" and door == OPEN)):
            return False
        if xy == self.goal:
            return False  # the goal ends the episode: never a state to act from
        base.agent_pos, base.agent_dir = xy, direction
        return True

    def exact_model(self) -> ExactModel:
        """The true deterministic model over every feature vector, scored by steps: -1 a step,
        the episode ending at the goal, so the optimal return is minus the fewest steps to it.
        Start states: every cell of the left room but the key's, every direction, the key on the
        floor and the door locked."""
        nvec = tuple(self.features.values())
        S, A = int(np.prod(nvec)), len(ACTIONS)
        next_state = np.tile(np.arange(S, dtype=np.int64)[:, None], (1, A))
        reward = np.full((S, A), -1.0)
        terminated = np.zeros((S, A), dtype=bool)
        for s in range(S):
            values = np.unravel_index(s, nvec)
            for a in range(A):
                if not self.set_symbolic(*(int(v) for v in values)):
                    break
                _, _, done, _, _ = self.env.step(self._ids[a])
                terminated[s, a] = done
                next_state[s, a] = np.ravel_multi_index(tuple(self._features()), nvec)
        initial = [np.ravel_multi_index((self.cell(xy), d, 0, LOCKED), nvec) for xy in self.starts for d in range(4)]
        return ExactModel(nvec, next_state, reward, terminated, np.array(initial))


def doorkey_hierarchy(env: DoorKeyFeatures) -> Hierarchy:
    """Get the key, open the door, reach the goal, as written from the README: one navigation
    fragment (turns and forward: forward is blocked by the key while it lies there and by the
    door unless it is open, so navigation reads every feature); each task may start only where
    it can succeed."""
    everything = list(env.features)
    return Hierarchy(
        features=env.features,
        actions=list(ACTIONS),
        nodes=[
            Task("get_key", everything, ["pickup"], input={"carrying": 0}, goal={"carrying": 1}, children=["navigate"]),
            Task(
                "open_door", everything, ["toggle"], input={"any": [{"door": CLOSED}, {"door": LOCKED, "carrying": 1}]},
                goal={"door": OPEN}, children=["navigate"],
            ),
            Task("reach_goal", everything, [], input={"door": OPEN}, goal={"cell": env.cell(env.goal)}, children=["navigate"]),
            Fragment("navigate", everything, ["left", "right", "forward"]),
        ],
        root=["get_key", "open_door", "reach_goal"],
        r_max=1.0,
    )
