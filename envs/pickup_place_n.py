"""Pickup and place with ``n`` objects (1..8) on the 10x10 map of the one-object benchmark.

The map (walls, landmarks, the robot's next-cell table) is imported from
:mod:`csrl_envs.pickup_place`. The joint state space has ``100 * 192**n`` states, so there is no
flat :class:`~csrl_envs.exact.ExactModel`; the exact model is factored instead:

- :func:`pickup_place_n_dbn`: the true dynamic Bayesian network (feature -> parent features per action);
- :func:`optimal_return`: the exact optimal return of any states, from the problem's structure
  (the best order of the remaining landmark visits, with BFS shortest-path distances ``DIST``);
- :func:`optimal_mean_return`: the optimal mean return over the start distribution (exact for
  ``n <= 2``, Monte Carlo otherwise).
"""

from __future__ import annotations

import functools

import itertools
import math
from collections import deque
from functools import lru_cache
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces, utils

from .pickup_place import (
    LANDMARK_CELLS,
    LANDMARK_LETTERS,
    LANDMARKS,
    MAP,
    MOVES,
    N_CELLS,
    NEXT_CELL,
    REWARD_DELIVER,
    REWARD_ILLEGAL,
    REWARD_STEP,
    _check_sparse,
    cell_xy,
    draw_pickup_place,
    map_position,
)
from .render import RENDER_MODES, check_render_mode, render, text_picture
from .state_env import FeatureVectorEnv

if TYPE_CHECKING:  # pragma: no cover
    from sb3_csrl.hierarchy import Hierarchy
    from sb3_csrl.maxq import MaxQHierarchy

MAX_OBJECTS = 8
N_LANDMARKS = len(LANDMARKS)
MOVE_NAMES = ["north", "south", "east", "west"]
assert MOVES == (0, 1, 2, 3)  # the move action ids (and NEXT_CELL columns) this module relies on

#: Values of a ``status_j`` feature.
WAITING, HELD, DELIVERED = 0, 1, 2

_NEXT_CELL_LIST = NEXT_CELL.tolist()  # plain lists: faster scalar look-ups in step()
_LANDMARK_CELLS_LIST = LANDMARK_CELLS.tolist()


def _check_n_objects(n_objects: Any) -> int:
    """``n_objects`` as an int, or a ValueError naming the argument."""
    if isinstance(n_objects, (bool, np.bool_)) or not isinstance(n_objects, (int, np.integer)):
        raise ValueError(f"n_objects must be an int in 1..{MAX_OBJECTS}, got {n_objects!r}")
    if not 1 <= int(n_objects) <= MAX_OBJECTS:
        raise ValueError(f"n_objects must be in 1..{MAX_OBJECTS}, got {n_objects!r}")
    return int(n_objects)


def pickup_place_n_features(n_objects: int) -> dict[str, int]:
    """Feature names and cardinalities, in observation order: robot, then object/status/destination per object."""
    n = _check_n_objects(n_objects)
    features = {"robot": N_CELLS}
    for j in range(1, n + 1):
        features.update({f"object_{j}": N_LANDMARKS, f"status_{j}": 3, f"destination_{j}": N_LANDMARKS})
    return features


def pickup_place_n_action_names(n_objects: int) -> list[str]:
    """Action names; the position is the action id: 4 moves, ``pickup_1..n``, ``putdown_1..n``."""
    n = _check_n_objects(n_objects)
    return MOVE_NAMES + [f"pickup_{j}" for j in range(1, n + 1)] + [f"putdown_{j}" for j in range(1, n + 1)]


# -- shortest paths ----------------------------------------------------------------------


def _build_dist() -> np.ndarray:
    """BFS shortest-path move counts ``int64[100, 100]`` between all cells on the walled grid."""
    dist = np.full((N_CELLS, N_CELLS), -1, dtype=np.int64)
    for source in range(N_CELLS):
        row = dist[source]
        row[source] = 0
        queue = deque([source])
        while queue:
            c = queue.popleft()
            for nxt in _NEXT_CELL_LIST[c]:
                if row[nxt] < 0:
                    row[nxt] = row[c] + 1
                    queue.append(nxt)
    assert (dist >= 0).all(), "the grid is not connected"
    return dist


#: ``DIST[a, b]``: the fewest moves from cell ``a`` to cell ``b`` (walls are two-sided, so symmetric).
DIST = _build_dist()
#: ``ROBOT_LANDMARK_DIST[cell, l]``: the fewest moves from a cell to landmark ``l``.
ROBOT_LANDMARK_DIST = DIST[:, LANDMARK_CELLS]
#: ``LANDMARK_DIST[l, m]``: the fewest moves between landmarks ``l`` and ``m``.
LANDMARK_DIST = DIST[np.ix_(LANDMARK_CELLS, LANDMARK_CELLS)]


class PickupPlaceNEnv(FeatureVectorEnv):
    """
    A robot moves on a 10x10 grid to carry ``n`` objects, each from its landmark to its own destination.

    ## Description
    The multi-object generalisation of :class:`csrl_envs.PickupPlaceEnv` (the 10x10 taxi domain of
    Diuk, Cohen & Littman, 2008 [<a href="#ppn_ref1">1</a>], the robot pickup-and-place benchmark of
    CSRL, Li, Narayan & Leong, 2017 [<a href="#ppn_ref2">2</a>]) on the same map. Each of the
    ``n_objects`` objects (1..8) starts at one of the eight landmarks and must be delivered to its
    destination, another landmark. The robot starts in a random cell and may hold any number of
    objects at once; it picks up and puts down each object with that object's own action. The
    episode ends when every object has been delivered.

    All dynamics are deterministic. The state is factored into ``1 + 3n`` discrete features whose
    true dynamic Bayesian network is given by :func:`pickup_place_n_dbn`. The joint state space
    (``100 * 192**n`` states) is never enumerated: :func:`optimal_return` computes exact optimal
    returns from the problem's structure and :meth:`exact_optimal_return` gives the optimum from
    the current state.

    Every instance carries the CSRL hierarchy, true DBN and MAXQ hierarchy of its ``n_objects`` in
    ``env.metadata`` (``"csrl_hierarchy"``, ``"csrl_dbn"``, ``"csrl_maxq_hierarchy"``), however
    it is made: ``CSRL(PickupPlaceNEnv(3))`` finds them as the registered id does.

    ## Map

        +-------------------+
        |R: : | : :G: : |C: |      y = 9
        | : : | : : : : | : |
        | : : | : : | : | : |
        | : : |W: : | : | : |
        | : : : : : |M: : : |
        | : : : : : | : : : |
        | | : : | : : : | : |
        | | : : | : : : | : |
        |Y| : : | : : : | : |
        | | : : |B: : : | :P|      y = 0
        +-------------------+
        x = 0 ............. 9

    The map of :class:`csrl_envs.PickupPlaceEnv`: cells are ``(x, y)`` with ``x`` from west (0) to
    east (9) and ``y`` from south (0) to north (9); the cell index is ``y * 10 + x``. A ``|`` is a
    wall blocking both directions, ``:`` a free passage; the outer border blocks too.

    Landmarks (index: letter (x, y)): 0: Y (0, 1), 1: R (0, 9), 2: G (5, 9), 3: B (4, 0),
    4: W (3, 6), 5: M (6, 5), 6: C (8, 9), 7: P (9, 0).

    ## Action Space
    The action space is `Discrete(4 + 2n)`:

    - 0: north (y + 1)
    - 1: south (y - 1)
    - 2: east (x + 1)
    - 3: west (x - 1)
    - 4 .. 3 + n: ``pickup_j``, pick up object ``j`` (j = 1..n)
    - 4 + n .. 3 + 2n: ``putdown_j``, put down object ``j``

    The names are in ``env.action_names`` (:func:`pickup_place_n_action_names`). Moving into a
    wall or the border leaves the robot in place.

    ## Observation Space
    The observation is a `MultiDiscrete([100, 8, 3, 8, 8, 3, 8, ...])` int64 vector of ``1 + 3n``
    features (names and cardinalities in ``env.features``), in this order:

    - ``robot``: the robot's cell index ``y * 10 + x`` (0..99)
    - then for each object ``j = 1..n``:
      - ``object_j``: the landmark where object ``j`` starts (0..7); it never changes
      - ``status_j``: 0 waiting at its landmark, 1 held by the robot, 2 delivered
      - ``destination_j``: the landmark where object ``j`` must be put down (0..7)

    ## Rewards
    - -1 for every move (also one blocked by a wall) and for a successful pickup.
    - +20 for a successful putdown (object ``j`` held and the robot at ``destination_j``).
    - -10 for a ``pickup_j`` or ``putdown_j`` in a wrong state (``pickup_j`` unless object ``j``
      is waiting and the robot is at ``object_j``; ``putdown_j`` unless object ``j`` is held and
      the robot is at ``destination_j``). The state is then unchanged.

    The optimal return from a start is therefore ``19 n`` minus the fewest moves that visit every
    object's landmark and then its destination (:func:`optimal_return`).

    With ``sparse=True`` only the deliveries pay: +20 each, 0 for everything else (no step cost,
    no penalty). Every policy that delivers all objects within the cap then earns the optimal
    undiscounted return ``20 n``; the shortest deliveries are still those of :func:`optimal_return`.

    ## Starting State
    The robot starts in a uniformly random cell (100). Each object independently starts at a
    uniformly random landmark (8), waiting, with its destination uniform among the 7 other
    landmarks; several objects may share a landmark or a destination. There are
    ``100 * 56**n`` equally likely start states (:func:`sample_start_states`).

    ## Episode End
    - Termination: every object has been delivered (status 2).
    - Truncation: after 1000 steps when made with ``gymnasium.make("CSRL/PickupPlace2-v0")`` or
      ``gymnasium.make("CSRL/PickupPlaceN-v0", n_objects=k)`` (a `TimeLimit` applied at
      registration; the bare class has no step cap).

    ## Information
    ``reset`` and ``step`` return an empty info dict (kept cheap for fast benchmarks).

    ## Arguments

    ```python
    import gymnasium as gym
    import csrl_envs  # registers the environments
    env = gym.make("CSRL/PickupPlace2-v0", render_mode="ansi")  # two objects
    env = gym.make("CSRL/PickupPlaceN-v0", n_objects=4)  # any n in 1..8 (default 3)
    ```

    `n_objects=2`: the number of objects, an int in 1..8 (else ``ValueError``).

    `sparse=False`: ``True`` pays only the deliveries (see Rewards).

    `render_mode=None`: one of ``metadata["render_modes"]``, ``["ansi", "rgb_array", "human"]``,
    or ``None`` (no rendering); any other value raises ``ValueError``.

    - ansi: :meth:`render` returns a text picture of the grid: the robot's cell is highlighted
      (yellow, green while holding an object), the landmarks of waiting objects are blue and
      bold, the destinations of undelivered objects magenta, followed by a status line per object.
    - rgb_array: :meth:`render` returns an RGB picture, a `uint8` array of shape `(360, 328, 3)`
      drawn with numpy: the map of :class:`csrl_envs.PickupPlaceEnv` (32 pixels per cell,
      coloured landmarks, dark walls) and a status strip below it. Object ``j`` has its own
      colour (``csrl_envs.render.OBJECT_COLORS[j - 1]``: blue, red, green, orange, purple, teal,
      brown, black) and its own place around the centre of a cell: a filled square at its
      landmark while waiting, a small disc on the robot while held, and a hollow square at its
      destination, whose cell is framed in magenta, until it is delivered; delivered objects are
      left off the map. The robot is a yellow disc, green while holding an object. The strip
      shows object ``j`` in column ``j``: a filled square (waiting), a disc (held) or a hollow
      square with a check mark (delivered).
    - human: prints the text picture (the ansi one) to stdout; :meth:`render` returns ``None``.
      No window is opened.

    ``reset(options={"state": [robot, object_1, status_1, destination_1, ...]})`` starts from a
    given state instead of a random one (for tests and evaluations).

    ## References
    <a id="ppn_ref1"></a>[1] C. Diuk, A. Cohen and M. L. Littman, "An Object-Oriented Representation
    for Efficient Reinforcement Learning," ICML 2008, doi: 10.1145/1390156.1390187.

    <a id="ppn_ref2"></a>[2] Z. Li, A. Narayan and T.-Y. Leong, "An Efficient Approach to Model-Based
    Hierarchical Reinforcement Learning," AAAI 2017.

    ## Version History
    * v0: Initial version release; the ``"rgb_array"`` and ``"human"`` render modes and the
      ``sparse`` argument were added later (the default dynamics, observations and rewards
      unchanged, so still v0)
    """

    metadata = {"render_modes": list(RENDER_MODES), "render_fps": 4}

    def __init__(self, n_objects: int = 2, render_mode: str | None = None, sparse: bool = False):
        self.n_objects = _check_n_objects(n_objects)
        self.render_mode = check_render_mode(render_mode, self.metadata["render_modes"])
        self.sparse = _check_sparse(sparse)
        self._step_reward, self._illegal_reward = (0.0, 0.0) if self.sparse else (REWARD_STEP, REWARD_ILLEGAL)
        self.features = pickup_place_n_features(self.n_objects)
        self.action_names = pickup_place_n_action_names(self.n_objects)
        self.observation_space = spaces.MultiDiscrete(list(self.features.values()), dtype=np.int64)
        self.action_space = spaces.Discrete(len(self.action_names))
        # The state as a plain list [robot, object_1, status_1, destination_1, ...] (fast scalar updates).
        self._state = [0] + [0, WAITING, 1] * self.n_objects
        self._undelivered = self.n_objects
        self.last_action: int | None = None
        self.metadata = {**type(self).metadata, **pickup_place_n_metadata(self.n_objects)}

    # -- state access --------------------------------------------------------------------

    def _obs(self) -> np.ndarray:
        """The current observation (a fresh array)."""
        return np.array(self._state, dtype=np.int64)

    def get_state(self) -> np.ndarray:
        """The current state as a feature vector (same as the observation)."""
        return self._obs()

    def set_state(self, state: Any) -> None:
        """Set the state from a feature vector ``[robot, object_1, status_1, destination_1, ...]`` (checked)."""
        self._state = [int(v) for v in self._checked(state)]
        self._undelivered = sum(s != DELIVERED for s in self._state[2::3])

    def _draw_start(self, rng: np.random.Generator) -> None:
        """One of :func:`sample_start_states` (no object delivered)."""
        self._state = sample_start_states(self.n_objects, 1, rng)[0].tolist()
        self._undelivered = self.n_objects

    # -- gymnasium API (reset: FeatureVectorEnv's) -----------------------------------------

    def step(self, action):
        """Apply one action; returns ``(obs, reward, terminated, truncated=False, {})``."""
        a = int(action)
        n = self.n_objects
        s = self._state
        if 0 <= a < 4:
            s[0] = _NEXT_CELL_LIST[s[0]][a]
            reward = self._step_reward
        elif 4 <= a < 4 + n:  # pickup_j
            i = 3 * (a - 4) + 1  # index of object_j; status_j follows, then destination_j
            if s[i + 1] == WAITING and s[0] == _LANDMARK_CELLS_LIST[s[i]]:
                s[i + 1] = HELD
                reward = self._step_reward
            else:
                reward = self._illegal_reward
        elif 4 + n <= a < 4 + 2 * n:  # putdown_j
            i = 3 * (a - 4 - n) + 1
            if s[i + 1] == HELD and s[0] == _LANDMARK_CELLS_LIST[s[i + 2]]:
                s[i + 1] = DELIVERED
                self._undelivered -= 1
                reward = REWARD_DELIVER
            else:
                reward = self._illegal_reward
        else:
            raise ValueError(f"invalid action {action!r}: must be in 0..{3 + 2 * n}")
        self.last_action = a
        return self._obs(), reward, self._undelivered == 0, False, {}

    def render(self):
        """The picture of the grid for ``render_mode``: the text (``"ansi"``), an RGB array
        (``"rgb_array"``), or ``None`` after printing the text (``"human"``); ``None`` with a
        warning when ``render_mode`` is None."""
        return render(self)

    def _render_rgb(self) -> np.ndarray:
        """RGB picture ``uint8[360, 328, 3]``: the map and a status strip (see
        :func:`csrl_envs.pickup_place.draw_pickup_place`)."""
        s = self._state
        return draw_pickup_place(s[0], [(s[i], s[i + 1], s[i + 2]) for i in range(1, len(s), 3)], strip=True)

    def _render_text(self) -> str:
        """Text picture: map with the robot, waiting objects and destinations highlighted, plus a status line."""
        out = [list(row) for row in MAP]
        pos = map_position

        s = self._state
        objects = [(s[i], s[i + 1], s[i + 2]) for i in range(1, len(s), 3)]
        styles: dict[tuple[int, int], dict[str, Any]] = {}
        for obj, status, dest in objects:  # destinations first: a waiting object's landmark wins
            if status != DELIVERED:
                styles[pos(_LANDMARK_CELLS_LIST[dest])] = {"color": "magenta"}
        for obj, status, dest in objects:
            if status == WAITING:
                styles[pos(_LANDMARK_CELLS_LIST[obj])] = {"color": "blue", "bold": True}
        for (i, j), style in styles.items():
            out[i][j] = utils.colorize(out[i][j], **style)
        holding = any(status == HELD for _, status, _ in objects)
        ri, rj = pos(s[0])
        plain = MAP[ri][rj]
        marker = plain if plain != " " else ("#" if holding else "@")
        out[ri][rj] = utils.colorize(marker, "green" if holding else "yellow", highlight=True)

        x, y = cell_xy(s[0])
        parts = [f"robot ({x}, {y})"]
        for j, (obj, status, dest) in enumerate(objects, start=1):
            where = ("waiting", "held", "delivered")[status]
            parts.append(f"{j}: {LANDMARK_LETTERS[obj]}->{LANDMARK_LETTERS[dest]} {where}")
        last = None if self.last_action is None else self.action_names[self.last_action]
        return text_picture(out, " | ".join(parts), last)

    # -- exact values ----------------------------------------------------------------------

    def exact_optimal_return(self) -> float:
        """The optimal undiscounted return from the current state (see :func:`optimal_return`)."""
        return float(optimal_return(self._obs()[None])[0])


# -- start distribution ------------------------------------------------------------------


def sample_start_states(n_objects: int, size: int, rng: np.random.Generator | int | None = None) -> np.ndarray:
    """``size`` start states ``int64[size, 1 + 3n]`` drawn from the start distribution.

    The robot is uniform over the 100 cells; each object independently lies at a uniform
    landmark, waiting, with its destination uniform among the 7 other landmarks.
    ``rng`` is a numpy ``Generator`` or a seed.
    """
    n = _check_n_objects(n_objects)
    rng = np.random.default_rng(rng) if not isinstance(rng, np.random.Generator) else rng
    states = np.zeros((int(size), 1 + 3 * n), dtype=np.int64)
    states[:, 0] = rng.integers(N_CELLS, size=size)
    obj = rng.integers(N_LANDMARKS, size=(size, n))
    dest = rng.integers(N_LANDMARKS - 1, size=(size, n))
    states[:, 1::3] = obj
    states[:, 3::3] = dest + (dest >= obj)  # uniform over the other 7 landmarks
    return states


#: Alias of :func:`sample_start_states`.
initial_state_sampler = sample_start_states


# -- factored exact model ------------------------------------------------------------------


def pickup_place_n_dbn(n_objects: int) -> dict[str, dict[str, list[str]]]:
    """The true DBN: for each action name, feature -> the features its next value depends on.

    Moves change ``robot`` only (from ``robot``); ``pickup_j`` changes ``status_j`` from
    ``robot, object_j, status_j``; ``putdown_j`` changes ``status_j`` from ``robot,
    destination_j, status_j``; every other feature keeps its value.
    """
    n = _check_n_objects(n_objects)
    features = pickup_place_n_features(n)
    own = {f: [f] for f in features}
    dbn = {name: {f: list(p) for f, p in own.items()} for name in MOVE_NAMES}
    for j in range(1, n + 1):
        dbn[f"pickup_{j}"] = {
            **{f: list(p) for f, p in own.items()},
            f"status_{j}": ["robot", f"object_{j}", f"status_{j}"],
        }
    for j in range(1, n + 1):
        dbn[f"putdown_{j}"] = {
            **{f: list(p) for f, p in own.items()},
            f"status_{j}": ["robot", f"destination_{j}", f"status_{j}"],
        }
    return dbn


def _split_states(states: Any) -> tuple[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Check ``int[N, 1 + 3n]`` states and return ``(n, robot, object, status, destination)``."""
    states = np.asarray(states, dtype=np.int64)
    if states.ndim == 1:
        states = states[None]
    if states.ndim != 2 or (states.shape[1] - 1) % 3 != 0 or states.shape[1] < 4:
        raise ValueError(f"states must have shape [N, 1 + 3n], got {states.shape}")
    n = _check_n_objects((states.shape[1] - 1) // 3)
    robot, obj, status, dest = states[:, 0], states[:, 1::3], states[:, 2::3], states[:, 3::3]
    if states.size and (
        robot.min() < 0 or robot.max() >= N_CELLS or min(obj.min(), dest.min()) < 0
        or max(obj.max(), dest.max()) >= N_LANDMARKS or status.min() < 0 or status.max() > 2
    ):  # fmt: skip
        raise ValueError("states has a feature value outside its range (robot 0..99, landmarks 0..7, status 0..2)")
    return n, robot, obj, status, dest


def transition(states: Any, actions: Any, sparse: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The exact step of many states at once: ``(next states, rewards, terminated)`` for states
    ``int64[N, 1 + 3n]`` and actions ``int[N]``, as :meth:`PickupPlaceNEnv.step` would give them
    (vectorized; for evaluations that roll a policy out from many starts)."""
    n, robot, obj, status, dest = _split_states(states)
    actions = np.asarray(actions, dtype=np.int64).reshape(-1)
    if actions.shape[0] != robot.shape[0] or actions.min(initial=0) < 0 or actions.max(initial=0) >= 4 + 2 * n:
        raise ValueError(f"actions must be {robot.shape[0]} ids in 0..{3 + 2 * n}")
    step_reward, illegal_reward = (0.0, 0.0) if _check_sparse(sparse) else (REWARD_STEP, REWARD_ILLEGAL)
    nxt = np.array(states, dtype=np.int64).reshape(robot.shape[0], -1)
    rows = np.arange(robot.shape[0])
    reward = np.full(robot.shape[0], step_reward)
    move = actions < 4
    nxt[move, 0] = NEXT_CELL[robot[move], actions[move]]
    j = np.where(move, 0, (actions - 4) % n)  # the object a pickup or putdown acts on
    pickup, putdown = (actions >= 4) & (actions < 4 + n), actions >= 4 + n
    at = robot == np.where(pickup, LANDMARK_CELLS[obj[rows, j]], LANDMARK_CELLS[dest[rows, j]])
    ok_pick = pickup & (status[rows, j] == WAITING) & at
    ok_put = putdown & (status[rows, j] == HELD) & at
    nxt[ok_pick, 2 + 3 * j[ok_pick]] = HELD
    nxt[ok_put, 2 + 3 * j[ok_put]] = DELIVERED
    reward[(pickup | putdown) & ~(ok_pick | ok_put)] = illegal_reward
    reward[ok_put] = REWARD_DELIVER
    terminated = (nxt[:, 2::3] == DELIVERED).all(axis=1)
    return nxt, reward, terminated


def _reward_without_travel(status: np.ndarray) -> np.ndarray:
    """``+20`` per undelivered object and ``-1`` per waiting one (its pickup): the return before moves."""
    return REWARD_DELIVER * (status != DELIVERED).sum(axis=1) + REWARD_STEP * (status == WAITING).sum(axis=1)


@lru_cache(maxsize=None)
def _progress_table(n: int) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
    """All ``3**n`` status vectors (base-3 digits, object ``j`` at digit ``j``), the powers of 3,
    and the vectors' flat indices grouped by level (sum of digits), highest level first."""
    powers = 3 ** np.arange(n, dtype=np.int64)
    digits = (np.arange(3**n, dtype=np.int64)[:, None] // powers) % 3
    level = digits.sum(axis=1)
    levels = [np.flatnonzero(level == k) for k in range(2 * n, -1, -1)]
    return digits, powers, levels


_BIG = np.int32(1 << 20)  # far larger than any tour (at most 16 visits * 21 moves)


def _backward_values(obj: np.ndarray, dest: np.ndarray) -> np.ndarray:
    """Dynamic program over (statuses, current visit point) for ``N`` object configurations.

    ``V[p, l, i]``: the fewest moves to finish every remaining visit of configuration ``i``
    when the statuses are the base-3 vector ``p`` and the robot stands at visit point ``l``
    (``2j``: object ``j``'s landmark, ``2j + 1``: its destination). Returns ``int32[3**n, 2n, N]``.
    The program never enumerates the joint state space: ``3**n * 2n`` entries per configuration.
    """
    n_conf, n = obj.shape
    digits, powers, levels = _progress_table(n)
    points = np.empty((n_conf, 2 * n), dtype=np.int64)  # landmark of each visit point
    points[:, 0::2], points[:, 1::2] = obj, dest
    # hop[l, m, i]: moves from visit point l to visit point m in configuration i
    hop = LANDMARK_DIST[points[:, :, None], points[:, None, :]].transpose(1, 2, 0)
    hop = np.ascontiguousarray(hop).astype(np.int32)
    values = np.zeros((3**n, 2 * n, n_conf), dtype=np.int32)
    for idx in levels[1:]:  # the top level (everything delivered) stays 0
        best = np.full((idx.size, 2 * n, n_conf), _BIG, dtype=np.int32)
        for j in range(n):
            pj = digits[idx, j]
            sel = np.flatnonzero(pj < DELIVERED)
            if sel.size == 0:
                continue
            nxt_point = 2 * j + pj[sel]  # the next visit of object j: its landmark (waiting) or destination (held)
            succ = idx[sel] + powers[j]
            cand = hop[:, nxt_point, :].transpose(1, 0, 2) + values[succ, nxt_point, :][:, None, :]
            best[sel] = np.minimum(best[sel], cand)
        values[idx] = best
    return values


def _min_travel(robot: np.ndarray, obj: np.ndarray, dest: np.ndarray, status: np.ndarray) -> np.ndarray:
    """Fewest moves ``int64[N]`` that complete every remaining visit, from each state's robot cell."""
    n_states, n = obj.shape
    out = np.zeros(n_states, dtype=np.int64)
    chunk = max(1, (1 << 22) // (3**n * 2 * n))
    powers = 3 ** np.arange(n, dtype=np.int64)
    for lo in range(0, n_states, chunk):
        sl = slice(lo, min(lo + chunk, n_states))
        o, d, st, r = obj[sl], dest[sl], status[sl], robot[sl]
        values = _backward_values(o, d)
        cols = np.arange(o.shape[0])
        p = st @ powers
        best = np.full(o.shape[0], _BIG, dtype=np.int64)
        for j in range(n):
            ok = st[:, j] < DELIVERED
            point = 2 * j + np.minimum(st[:, j], HELD)
            landmark = np.where(st[:, j] == WAITING, o[:, j], d[:, j])
            succ = np.where(ok, p + powers[j], p)
            cand = ROBOT_LANDMARK_DIST[r, landmark] + values[succ, point, cols]
            best = np.where(ok, np.minimum(best, cand), best)
        out[sl] = np.where((st == DELIVERED).all(axis=1), 0, best)
    return out


def optimal_return(states: Any) -> np.ndarray:
    """The exact optimal undiscounted return ``float64[N]`` from each state ``int64[N, 1 + 3n]``.

    Every remaining putdown earns +20 and every remaining pickup costs -1 whatever the order, so
    the optimum is ``20 * undelivered - waiting - moves``, where ``moves`` is the fewest moves that
    make the remaining visits (each waiting object: its landmark, then its destination; each held
    object: its destination) in the best order, with BFS shortest paths ``DIST`` between cells. The
    best order is found by a dynamic program over (statuses, current visit point), i.e.
    ``3**n * 2n`` entries per object configuration (exact for every ``n`` up to 8). A state where
    every object is delivered has return 0. ``n`` is read from the number of columns.
    """
    _, robot, obj, status, dest = _split_states(states)
    return (_reward_without_travel(status) - _min_travel(robot, obj, dest, status)).astype(np.float64)


def optimal_discounted_return(states: Any, gamma: float, sparse: bool = False) -> np.ndarray:
    """The exact optimal discounted return ``float64[N]`` from each state (rewards of
    ``PickupPlaceNEnv(sparse=sparse)``, the first step undiscounted).

    Between two visits the robot walks a shortest path (every move pays the same, and the
    visit's reward comes sooner), so the optimum is a dynamic program over (statuses, visit
    point) as in :func:`optimal_return`, with a visit after ``h`` moves worth
    ``r_step (1 - gamma^h) / (1 - gamma) + gamma^h r_visit + gamma^(h + 1) V(after)``. With
    several objects the discounted optimum need not be the shortest total tour: with
    ``sparse=True`` an early first delivery can be worth more than a shorter whole.
    """
    _, robot, obj, status, dest = _split_states(states)
    step, pick = (0.0, 0.0) if _check_sparse(sparse) else (REWARD_STEP, REWARD_STEP)
    n_states, n = obj.shape
    digits, powers, levels = _progress_table(n)
    points = np.empty((n_states, 2 * n), dtype=np.int64)
    points[:, 0::2], points[:, 1::2] = obj, dest
    hop = LANDMARK_DIST[points[:, :, None], points[:, None, :]]  # [N, 2n, 2n]

    def leg(h: np.ndarray, reward: float, after: np.ndarray) -> np.ndarray:
        g = gamma ** h.astype(np.float64)
        return step * (1.0 - g) / (1.0 - gamma) + g * reward + g * gamma * after

    values = np.zeros((3**n, 2 * n, n_states))  # V[statuses, at visit point, state]
    for idx in levels[1:]:
        best = np.full((idx.size, 2 * n, n_states), -np.inf)
        for j in range(n):
            pj = digits[idx, j]
            sel = np.flatnonzero(pj < DELIVERED)
            if sel.size == 0:
                continue
            nxt = 2 * j + pj[sel]  # object j's landmark (waiting) or destination (held)
            reward = np.where(pj[sel] == WAITING, pick, REWARD_DELIVER)[:, None, None]
            h = hop[:, :, nxt].transpose(2, 1, 0)  # [sel, from point, state]
            g = gamma ** h.astype(np.float64)
            cand = step * (1.0 - g) / (1.0 - gamma) + g * reward + g * gamma * values[idx[sel] + powers[j], nxt, :][:, None, :]
            best[sel] = np.maximum(best[sel], cand)
        values[idx] = best
    rows = np.arange(n_states)
    p = status @ powers
    out = np.full(n_states, -np.inf)
    for j in range(n):
        ok = status[:, j] < DELIVERED
        point = 2 * j + np.minimum(status[:, j], HELD)
        landmark = np.where(status[:, j] == WAITING, obj[:, j], dest[:, j])
        reward = np.where(status[:, j] == WAITING, pick, REWARD_DELIVER)
        cand = leg(ROBOT_LANDMARK_DIST[robot, landmark], 0.0, values[np.where(ok, p + powers[j], p), point, rows])
        cand += gamma ** ROBOT_LANDMARK_DIST[robot, landmark].astype(np.float64) * reward
        out = np.where(ok, np.maximum(out, cand), out)
    return np.where((status == DELIVERED).all(axis=1), 0.0, out)


def optimal_return_by_orders(states: Any) -> np.ndarray:
    """:func:`optimal_return` by enumerating every precedence-respecting visit order (a reference).

    There are ``(2n)! / 2**n`` orders (6 for n=2, 90 for n=3, 2520 for n=4), so this is for
    ``n <= 4`` (larger ``n`` raises ``ValueError``); it checks the dynamic program.
    """
    n, robot, obj, status, dest = _split_states(states)
    if n > 4:
        raise ValueError(f"enumerating visit orders is only for n <= 4, got n = {n}")
    cells = np.stack([LANDMARK_CELLS[obj], LANDMARK_CELLS[dest]], axis=-1)  # [N, n, 2]
    rows = np.arange(robot.shape[0])
    best = np.full(robot.shape[0], np.iinfo(np.int64).max, dtype=np.int64)
    # An order is a sequence with every object twice: its first occurrence visits its landmark,
    # the second its destination. Visits already done (status > occurrence) are skipped.
    for order in set(itertools.permutations([j for j in range(n) for _ in range(2)])):
        cur, cost, seen = robot.copy(), np.zeros_like(robot), [0] * n
        for j in order:
            k = seen[j]
            seen[j] += 1
            todo = status[:, j] <= k
            target = cells[rows, j, k]
            cost = cost + np.where(todo, DIST[cur, target], 0)
            cur = np.where(todo, target, cur)
        best = np.minimum(best, cost)
    return (_reward_without_travel(status) - best).astype(np.float64)


def _mean_over_robot(obj: np.ndarray, dest: np.ndarray) -> np.ndarray:
    """Optimal return ``float64[N]`` of start configurations (all waiting), averaged over the 100 robot cells.

    The robot's cell matters only through the first leg, so one DP per configuration serves all
    100 cells: ``moves(r) = min_j DIST(r, object_j) + V[after picking j, at object_j]``.
    """
    n_conf, n = obj.shape
    out = np.empty(n_conf, dtype=np.float64)
    chunk = max(1, (1 << 22) // (3**n * 2 * n + N_CELLS * n))
    powers = 3 ** np.arange(n, dtype=np.int64)
    for lo in range(0, n_conf, chunk):
        o, d = obj[lo : lo + chunk], dest[lo : lo + chunk]
        values = _backward_values(o, d)
        # moves[r, i] over every robot cell r
        moves = np.full((N_CELLS, o.shape[0]), _BIG, dtype=np.int64)
        for j in range(n):
            after = values[powers[j], 2 * j, :]  # picked up object j, standing at its landmark
            moves = np.minimum(moves, ROBOT_LANDMARK_DIST[:, o[:, j]] + after[None, :])
        out[lo : lo + chunk] = (REWARD_DELIVER + REWARD_STEP) * n - moves.mean(axis=0)
    return out


def optimal_mean_return(n_objects: int, n_samples: int | None = None, seed: int = 0) -> tuple[float, float]:
    """The optimal mean return over the start distribution, as ``(mean, standard_error)``.

    For ``n_objects <= 2`` and ``n_samples=None`` the mean is exact: every one of the
    ``100 * 56**n`` equally likely start states is counted (5,600 for n=1, 313,600 for n=2) and the
    standard error is 0.0. Otherwise it is a Monte Carlo estimate over ``n_samples`` object
    configurations (default 10,000) drawn with ``numpy.random.default_rng(seed)``, each averaged
    exactly over the 100 robot cells; the standard error is that of the mean of those
    ``n_samples`` values. Giving ``n_samples`` for ``n <= 2`` forces the Monte Carlo estimate.
    A sample's cost grows with ``n`` (a dynamic program over the remaining visits).
    """
    n = _check_n_objects(n_objects)
    if n_samples is None and n <= 2:
        pairs = np.array([(o, d) for o in range(N_LANDMARKS) for d in range(N_LANDMARKS) if d != o], dtype=np.int64)
        combos = np.array(list(itertools.product(range(len(pairs)), repeat=n)), dtype=np.int64)  # [56**n, n]
        obj, dest = pairs[combos, 0], pairs[combos, 1]
        return float(_mean_over_robot(obj, dest).mean()), 0.0
    n_samples = 10_000 if n_samples is None else int(n_samples)
    if n_samples < 2:
        raise ValueError(f"n_samples must be at least 2 for a standard error, got {n_samples}")
    starts = sample_start_states(n, n_samples, np.random.default_rng(seed))
    per_config = _mean_over_robot(starts[:, 1::3], starts[:, 3::3])
    return float(per_config.mean()), float(per_config.std(ddof=1) / math.sqrt(n_samples))


# -- hierarchy and registration ------------------------------------------------------------


def pickup_place_n_hierarchy(n_objects: int) -> Hierarchy:
    """The CSRL hierarchy: root -> {get_j, put_j for every object j}, all sharing the navigate fragment.

    ``get_j`` (features robot, object_j, status_j; action pickup_j) runs while object ``j`` is
    waiting and ends once it is held; ``put_j`` (robot, status_j, destination_j; putdown_j) runs
    while it is held and ends once it is delivered. The root's goal is every object delivered.
    """
    from sb3_csrl.hierarchy import Fragment, Hierarchy, Task

    n = _check_n_objects(n_objects)
    nodes: list[Task | Fragment] = []
    for j in range(1, n + 1):
        # (name, features, action, the status it runs in, the status it ends in)
        for name, features, action, start, end in (
            (f"get_{j}", ["robot", f"object_{j}", f"status_{j}"], f"pickup_{j}", WAITING, HELD),
            (f"put_{j}", ["robot", f"status_{j}", f"destination_{j}"], f"putdown_{j}", HELD, DELIVERED),
        ):
            status = f"status_{j}"
            nodes.append(Task(name, features, [action], goal={status: end}, input={status: start}, children=["navigate"]))
    nodes.append(Fragment("navigate", features=["robot"], actions=list(MOVE_NAMES)))
    return Hierarchy(
        features=pickup_place_n_features(n),
        actions=pickup_place_n_action_names(n),
        nodes=nodes,
        root=[node.name for node in nodes if isinstance(node, Task)],
        r_max=REWARD_DELIVER,
        goal={f"status_{j}": DELIVERED for j in range(1, n + 1)},
    )


def pickup_place_n_metadata(n_objects: int) -> dict[str, Any]:
    """What a :class:`PickupPlaceNEnv` of ``n_objects`` objects carries in its ``metadata`` for
    sb3_csrl, under the keys of :mod:`sb3_csrl.wrappers`: the CSRL hierarchy, the true DBN and
    the MAXQ hierarchy (a function, built when R-MAXQ asks for it), all for that many objects.
    The rewards (``sparse``) change none of them."""
    from sb3_csrl.wrappers import carried_metadata

    n = _check_n_objects(n_objects)
    return carried_metadata(
        pickup_place_n_hierarchy(n), dbn=pickup_place_n_dbn(n),
        maxq_hierarchy=functools.partial(maxq_hierarchy, n),  # picklable, for SubprocVecEnv
    )


def make_pickup_place_n(n_objects: int = 3, **kwargs: Any) -> gym.Env:
    """The entry point of ``CSRL/PickupPlaceN-v0``: :class:`PickupPlaceNEnv` in a
    :class:`~sb3_csrl.HierarchyWrapper` of the hierarchy it carries (:func:`pickup_place_n_metadata`)."""
    from sb3_csrl.wrappers import HierarchyWrapper

    return HierarchyWrapper(PickupPlaceNEnv(n_objects=_check_n_objects(n_objects), **kwargs))


def make_pickup_place_2(**kwargs: Any) -> gym.Env:
    """The entry point of ``CSRL/PickupPlace2-v0``: two objects, wrapped with the CSRL hierarchy."""
    return make_pickup_place_n(n_objects=2, **kwargs)


def maxq_hierarchy(n_objects: int = 2) -> MaxQHierarchy:
    """The MAXQ hierarchy for R-MAXQ: root -> get_j, put_j for every object j; each -> its action and navigate_t.

    ``get_j`` (children pickup_j and every navigate_t) ends once object ``j`` is no longer waiting;
    ``put_j`` (putdown_j and every navigate_t) once it is no longer held; ``navigate_t`` ends when the
    robot stands on landmark ``t``. The navigate tasks are shared by all get_j and put_j. Each task
    names its relevant features: ``navigate_t`` the robot's cell, ``get_j`` also object ``j``'s
    landmark and status, ``put_j`` the cell, its status and its destination.
    """
    from sb3_csrl.maxq import MaxQHierarchy, MaxQTask

    n = _check_n_objects(n_objects)
    navigate = [
        MaxQTask(f"navigate_{letter}", list(MOVE_NAMES), terminal={"robot": int(LANDMARK_CELLS[i])}, features=["robot"])
        for i, letter in enumerate(LANDMARK_LETTERS)
    ]
    names = [t.name for t in navigate]
    tasks = [MaxQTask("root", [f"{kind}_{j}" for j in range(1, n + 1) for kind in ("get", "put")])]
    for j in range(1, n + 1):
        tasks.append(MaxQTask(f"get_{j}", [f"pickup_{j}", *names], terminal={f"status_{j}": [HELD, DELIVERED]},
                              features=["robot", f"object_{j}", f"status_{j}"]))
        tasks.append(MaxQTask(f"put_{j}", [f"putdown_{j}", *names], terminal={f"status_{j}": [WAITING, DELIVERED]},
                              features=["robot", f"status_{j}", f"destination_{j}"]))
    return MaxQHierarchy(
        features=pickup_place_n_features(n),
        actions=pickup_place_n_action_names(n),
        tasks=[*tasks, *navigate],
        r_max=REWARD_DELIVER,
    )
