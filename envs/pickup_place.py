"""The robot pickup-and-place benchmark: the 10x10 taxi domain of Diuk, Cohen & Littman (2008)."""

from __future__ import annotations

import functools
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces, utils

from .exact import ExactModel
from .state_env import FeatureVectorEnv
from .render import (
    DESTINATION,
    FLOOR,
    OBJECT_COLORS,
    OUTLINE,
    RENDER_MODES,
    ROBOT,
    ROBOT_HOLDING,
    Grid,
    ansi_render,  # noqa: F401  (re-exported: csrl_envs.pickup_place.ansi_render)
    blend,
    check_render_mode,
    draw_line,
    draw_robot,
    fill_disc,
    fill_rect,
    outline_rect,
    render,
    text_picture,
)

if TYPE_CHECKING:  # pragma: no cover
    from sb3_csrl.hierarchy import Hierarchy
    from sb3_csrl.maxq import MaxQHierarchy

WIDTH = 10
HEIGHT = 10
N_CELLS = WIDTH * HEIGHT

#: Observation features, in observation order, with their cardinalities.
FEATURES = {"robot": N_CELLS, "object": 8, "held": 2, "destination": 8}
NVEC = tuple(FEATURES.values())

#: Action names; the position in the list is the environment's action id.
ACTION_NAMES = ["north", "south", "east", "west", "pickup", "putdown"]
NORTH, SOUTH, EAST, WEST, PICKUP, PUTDOWN = range(6)
MOVES = (NORTH, SOUTH, EAST, WEST)
_DELTAS = {NORTH: (0, 1), SOUTH: (0, -1), EAST: (1, 0), WEST: (-1, 0)}

#: Landmarks in index order: (letter, (x, y)).
LANDMARKS = [
    ("Y", (0, 1)),
    ("R", (0, 9)),
    ("G", (5, 9)),
    ("B", (4, 0)),
    ("W", (3, 6)),
    ("M", (6, 5)),
    ("C", (8, 9)),
    ("P", (9, 0)),
]
LANDMARK_LETTERS = [letter for letter, _ in LANDMARKS]
#: Cell index (``y * 10 + x``) of every landmark, in landmark order.
LANDMARK_CELLS = np.array([y * WIDTH + x for _, (x, y) in LANDMARKS], dtype=np.int64)

#: Cells (x, y) with a wall on their east side: it blocks (x, y) <-> (x + 1, y).
EAST_WALLS = frozenset(
    [(0, y) for y in range(0, 4)]
    + [(2, y) for y in range(6, 10)]
    + [(3, y) for y in range(0, 4)]
    + [(5, y) for y in range(4, 8)]
    + [(7, y) for y in range(0, 4)]
    + [(7, y) for y in range(6, 10)]
)

REWARD_STEP = -1.0
REWARD_DELIVER = 20.0
REWARD_ILLEGAL = -10.0


def cell_index(x: int, y: int) -> int:
    """Cell index of (x, y): ``y * 10 + x``."""
    return y * WIDTH + x


def cell_xy(cell: int) -> tuple[int, int]:
    """(x, y) of a cell index."""
    return int(cell) % WIDTH, int(cell) // WIDTH


def map_position(cell: int) -> tuple[int, int]:
    """(row, column) of a cell in the ASCII :data:`MAP`."""
    x, y = cell_xy(cell)
    return 1 + (HEIGHT - 1 - y), 1 + 2 * x


def _build_next_cell() -> np.ndarray:
    """Table ``int64[100, 4]`` of the robot's cell after each move (walls and border keep it in place)."""
    table = np.empty((N_CELLS, len(MOVES)), dtype=np.int64)
    for cell in range(N_CELLS):
        x, y = cell_xy(cell)
        for a in MOVES:
            dx, dy = _DELTAS[a]
            nx, ny = x + dx, y + dy
            blocked = not (0 <= nx < WIDTH and 0 <= ny < HEIGHT)
            blocked = blocked or (a == EAST and (x, y) in EAST_WALLS) or (a == WEST and (nx, ny) in EAST_WALLS)
            table[cell, a] = cell if blocked else cell_index(nx, ny)
    return table


#: ``NEXT_CELL[cell, move]``: the robot's cell after a move action (0..3).
NEXT_CELL = _build_next_cell()
_NEXT_CELL_LIST = NEXT_CELL.tolist()  # plain lists: faster scalar look-ups in step()
_LANDMARK_CELLS_LIST = LANDMARK_CELLS.tolist()


def _build_map() -> list[str]:
    """ASCII map rows, north (y=9) at the top: ``|`` is a wall, ``:`` a free passage."""
    letters = {xy: letter for letter, xy in LANDMARKS}
    border = "+" + "-" * (2 * WIDTH - 1) + "+"
    rows = [border]
    for y in range(HEIGHT - 1, -1, -1):
        row = "|"
        for x in range(WIDTH):
            row += letters.get((x, y), " ")
            if x < WIDTH - 1:
                row += "|" if (x, y) in EAST_WALLS else ":"
        rows.append(row + "|")
    rows.append(border)
    return rows


MAP = _build_map()


# -- RGB picture (shared with the n-object variant) ------------------------------------------

#: Pixels per cell of the RGB picture, and the margin holding the outer border wall.
CELL_PIXELS = 32
BORDER_PIXELS = 4
#: Light fill of each landmark's cell, in landmark order (Y yellow, R red, G green, B blue,
#: W white-grey, M magenta, C cyan, P peach).
LANDMARK_COLORS = [
    (255, 234, 130),
    (250, 165, 160),
    (165, 225, 160),
    (160, 195, 250),
    (212, 212, 212),
    (240, 175, 235),
    (155, 230, 230),
    (250, 200, 150),
]
#: Status values of an object in :func:`draw_pickup_place` (those of ``status_j`` in the n-object env).
_WAITING, _HELD, _DELIVERED = 0, 1, 2
#: Offsets (row, column), in cells, of object ``j``'s marker in a cell when there are several
#: objects: the eight places around the centre (the centre is left to the robot).
_SLOTS = [(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)]


def _pickup_grid(strip: bool) -> Grid:
    return Grid(WIDTH, HEIGHT, CELL_PIXELS, pad=BORDER_PIXELS, extra_bottom=CELL_PIXELS if strip else 0)


@functools.lru_cache(maxsize=2)
def _pickup_background(strip: bool) -> np.ndarray:
    """The static part of the picture: floor, grid lines, landmark cells, walls and border."""
    grid = _pickup_grid(strip)
    img = grid.canvas(FLOOR)
    grid.grid_lines(img)
    for (_, (x, y)), color in zip(LANDMARKS, LANDMARK_COLORS):
        grid.fill_cell(img, x, y, color, inset=1)
    for x, y in sorted(EAST_WALLS):
        grid.wall_east(img, x, y, thickness=BORDER_PIXELS)
    grid.border(img)
    img.flags.writeable = False
    return img


def draw_pickup_place(robot: int, objects: list[tuple[int, int, int]], strip: bool = False) -> np.ndarray:
    """The RGB picture ``uint8[H, W, 3]`` of the pickup-and-place map.

    :param robot: the robot's cell index
    :param objects: ``(landmark, status, destination)`` of each object, status 0 waiting, 1 held,
        2 delivered; object ``j`` is drawn in ``OBJECT_COLORS[j]``
    :param strip: add a status strip below the map with one marker per object

    The grid has light cells, the landmarks are filled with their :data:`LANDMARK_COLORS` and the
    walls and border are dark bars. The destination of every undelivered object is framed in
    magenta and holds a hollow square of the object's colour; a waiting object is a filled square
    at its landmark; the robot is a yellow disc (green while holding an object) and a held object
    is a small disc on it. Delivered objects are left off the map. With one object its marker is
    centred in the cell; with several, object ``j`` has its own place around the centre.
    In the strip, object ``j`` is a filled square (waiting), a filled disc (held) or a hollow
    square with a check mark (delivered).
    """
    grid = _pickup_grid(strip)
    img = _pickup_background(strip).copy()
    c = CELL_PIXELS
    single = len(objects) == 1

    def offset(j: int, scale: float) -> tuple[float, float]:
        if single:
            return 0.0, 0.0
        dr, dc = _SLOTS[j]
        return dr * scale * c, dc * scale * c

    half = 0.22 * c if single else 0.11 * c  # half the side of an object's square
    for _, status, dest in objects:
        if status != _DELIVERED:
            x, y = LANDMARKS[dest][1]
            grid.outline_cell(img, x, y, DESTINATION, thickness=2, inset=BORDER_PIXELS / 2)
    holding = any(status == _HELD for _, status, _ in objects)
    rx, ry = cell_xy(robot)
    draw_robot(img, grid, rx, ry, ROBOT_HOLDING if holding else ROBOT, radius=0.38)
    for j, (obj, status, dest) in enumerate(objects):
        color = OBJECT_COLORS[j % len(OBJECT_COLORS)]
        if status == _DELIVERED:
            continue
        x, y = LANDMARKS[dest][1]
        grid.square(img, x, y, half, color, offset(j, 0.25), thickness=2)
        if status == _WAITING:
            x, y = LANDMARKS[obj][1]
            grid.square(img, x, y, half, color, offset(j, 0.25))
        else:  # held: on the robot
            grid.disc(img, rx, ry, 0.19 * c if single else 0.1 * c, color, offset(j, 0.2))
    if strip:
        top = 2 * BORDER_PIXELS + HEIGHT * c
        cy = top + c / 2
        for j, (_, status, _) in enumerate(objects):
            color = OBJECT_COLORS[j % len(OBJECT_COLORS)]
            cx = BORDER_PIXELS + j * c + c / 2
            h = 0.3 * c
            if status == _WAITING:
                fill_rect(img, cy - h, cx - h, cy + h, cx + h, color)
            elif status == _HELD:
                fill_disc(img, cy, cx, h + 1, ROBOT_HOLDING)
                fill_disc(img, cy, cx, h - 1, color)
            else:
                outline_rect(img, cy - h, cx - h, cy + h, cx + h, blend(color, FLOOR, 0.4), 2)
                draw_line(img, (cy, cx - h * 0.6), (cy + h * 0.5, cx - h * 0.1), OUTLINE, 3)
                draw_line(img, (cy + h * 0.5, cx - h * 0.1), (cy - h * 0.6, cx + h * 0.7), OUTLINE, 3)
    return img


class PickupPlaceEnv(FeatureVectorEnv):
    """
    A robot moves on a 10x10 grid to pick up an object at one landmark and put it down at another.

    ## Description
    This is the 10x10 taxi domain of Diuk, Cohen & Littman (2008) [<a href="#pp_ref1">1</a>],
    used as the robot pickup-and-place benchmark of CSRL (Li, Narayan & Leong, 2017)
    [<a href="#pp_ref2">2</a>]. There are eight landmarks (Y, R, G, B, W, M, C, P). The object
    starts at one landmark and must be delivered to another one, the destination. The robot starts
    in a random cell, must move to the object, pick it up, carry it to the destination and put it
    down there. The episode ends when the object is put down at the destination.

    All dynamics are deterministic. The state is factored into four discrete features (robot cell,
    object landmark, held flag, destination landmark) whose true dynamic Bayesian network is given
    by :func:`pickup_place_dbn` (:func:`diuk_dbn` is the looser one Diuk et al. gave Factored
    R-MAX, for comparisons with their numbers), and :meth:`exact_model` returns the full
    transition table.

    Every instance carries its CSRL hierarchy, its true DBN and its MAXQ hierarchy in
    ``env.metadata`` (``"csrl_hierarchy"``, ``"csrl_dbn"``, ``"csrl_maxq_hierarchy"``), however
    it is made: ``CSRL(PickupPlaceEnv())`` finds them as the registered id does.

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

    Cells are ``(x, y)`` with ``x`` from west (0) to east (9) and ``y`` from south (0) to north (9);
    the cell index is ``y * 10 + x``. A ``|`` is a wall: it blocks moving between the two cells it
    separates in both directions; ``:`` is a free passage. Walls are on the east side of the cells
    ``x=0, y=0..3``; ``x=2, y=6..9``; ``x=3, y=0..3``; ``x=5, y=4..7``; ``x=7, y=0..3`` and
    ``x=7, y=6..9``. The outer border blocks too.

    Landmarks (index: letter (x, y)): 0: Y (0, 1), 1: R (0, 9), 2: G (5, 9), 3: B (4, 0),
    4: W (3, 6), 5: M (6, 5), 6: C (8, 9), 7: P (9, 0).

    ## Action Space
    The action space is `Discrete(6)`:

    - 0: north (y + 1)
    - 1: south (y - 1)
    - 2: east (x + 1)
    - 3: west (x - 1)
    - 4: pickup the object
    - 5: putdown the object

    The names are in ``ACTION_NAMES``. Moving into a wall or the border leaves the robot in place.

    ## Observation Space
    The observation is a `MultiDiscrete([100, 8, 2, 8])` int64 vector of four features (names and
    cardinalities in ``FEATURES``), in this order:

    - ``robot``: the robot's cell index ``y * 10 + x`` (0..99)
    - ``object``: the landmark where the object lies, or where it was picked up while it is held (0..7)
    - ``held``: 1 if the robot holds the object, else 0
    - ``destination``: the landmark where the object must be put down (0..7)

    The ``object`` feature never changes during an episode (picking up sets ``held`` only, putting
    down clears it), so it never depends on the destination. The flat index of a state, used by
    :meth:`exact_model`, is ``np.ravel_multi_index(obs, (100, 8, 2, 8))`` (12,800 states).

    ## Rewards
    - -1 for every move (also one blocked by a wall) and for a successful pickup.
    - +20 for putting the object down at the destination (which ends the episode).
    - -10 for a pickup or putdown in a wrong state (pickup while holding or away from the object;
      putdown while not holding or away from the destination). The state is then unchanged.

    With ``sparse=True`` only the delivery pays: +20 for it, 0 for everything else (no step
    cost, no penalty), the reward structure where only the goal pays.

    ## Starting State
    The robot starts in a uniformly random cell (100), the object at a uniformly random landmark
    (8), not held, and the destination uniformly among the 7 other landmarks: 5,600 start states.

    ## Episode End
    - Termination: the object is put down at the destination.
    - Truncation: after 1000 steps when made with ``gymnasium.make("CSRL/PickupPlace-v0")``
      (a `TimeLimit` applied at registration; the bare class has no step cap).

    ## Information
    ``reset`` and ``step`` return an empty info dict (kept cheap for fast benchmarks).

    ## Arguments

    ```python
    import gymnasium as gym
    import csrl_envs  # registers the environment
    env = gym.make("CSRL/PickupPlace-v0", render_mode="ansi")
    env = gym.make("CSRL/PickupPlace-v0", render_mode="rgb_array")  # frames, e.g. for RecordVideo
    ```

    `sparse=False`: ``True`` pays only the delivery (see Rewards); :meth:`exact_model` follows it.

    `render_mode=None`: one of ``metadata["render_modes"]``, ``["ansi", "rgb_array", "human"]``,
    or ``None`` (no rendering); any other value raises ``ValueError``.

    - ansi: :meth:`render` returns a text picture of the grid: the robot's cell is highlighted
      (yellow, green while holding the object), the object's landmark is blue and bold while not
      held, the destination magenta, followed by a status line.
    - rgb_array: :meth:`render` returns an RGB picture, a `uint8` array of shape `(328, 328, 3)`
      (32 pixels per cell) drawn with numpy: light cells, the eight landmark cells filled with
      distinct colours, the walls and the border as dark bars, the destination framed in magenta
      with a hollow blue square, the object a filled blue square at its landmark, and the robot a
      yellow disc (green while holding the object, which is then a blue disc on it).
    - human: prints the text picture (the ansi one) to stdout; :meth:`render` returns ``None``.
      No window is opened.

    ``reset(options={"state": [robot, object, held, destination]})`` starts from a given state
    instead of a random one (for tests and evaluations).

    ## References
    <a id="pp_ref1"></a>[1] C. Diuk, A. Cohen and M. L. Littman, "An Object-Oriented Representation
    for Efficient Reinforcement Learning," ICML 2008, doi: 10.1145/1390156.1390187.

    <a id="pp_ref2"></a>[2] Z. Li, A. Narayan and T.-Y. Leong, "An Efficient Approach to Model-Based
    Hierarchical Reinforcement Learning," AAAI 2017.

    ## Version History
    * v0: Initial version release; the ``"rgb_array"`` and ``"human"`` render modes and the
      ``sparse`` argument were added later (the default dynamics, observations and rewards
      unchanged, so still v0)
    """

    metadata = {"render_modes": list(RENDER_MODES), "render_fps": 4}

    def __init__(self, render_mode: str | None = None, sparse: bool = False):
        self.render_mode = check_render_mode(render_mode, self.metadata["render_modes"])
        self.sparse = _check_sparse(sparse)
        self._step_reward, self._illegal_reward = (0.0, 0.0) if self.sparse else (REWARD_STEP, REWARD_ILLEGAL)
        self.observation_space = spaces.MultiDiscrete(NVEC, dtype=np.int64)
        self.action_space = spaces.Discrete(len(ACTION_NAMES))
        self.robot = 0
        self.object = 0
        self.held = 0
        self.destination = 1
        self.last_action: int | None = None
        self.metadata = {**type(self).metadata, **pickup_place_metadata()}

    # -- state access --------------------------------------------------------------------

    def _obs(self) -> np.ndarray:
        """The current observation (a fresh array)."""
        return np.array((self.robot, self.object, self.held, self.destination), dtype=np.int64)

    def get_state(self) -> np.ndarray:
        """The current state as a feature vector (same as the observation)."""
        return self._obs()

    def set_state(self, state: Any) -> None:
        """Set the state from a feature vector ``[robot, object, held, destination]`` (checked against the space)."""
        self.robot, self.object, self.held, self.destination = (int(v) for v in self._checked(state))

    def _draw_start(self, rng: np.random.Generator) -> None:
        """A uniform cell, object landmark and destination (another landmark); nothing held."""
        self.robot = int(rng.integers(N_CELLS))
        self.object = int(rng.integers(len(LANDMARKS)))
        dest = int(rng.integers(len(LANDMARKS) - 1))
        self.destination = dest + (dest >= self.object)  # uniform over the other 7 landmarks
        self.held = 0

    # -- gymnasium API (reset: FeatureVectorEnv's) -----------------------------------------

    def step(self, action):
        """Apply one action; returns ``(obs, reward, terminated, truncated=False, {})``."""
        a = int(action)
        terminated = False
        if a < 4:
            self.robot = _NEXT_CELL_LIST[self.robot][a]
            reward = self._step_reward
        elif a == PICKUP:
            if self.held == 0 and self.robot == _LANDMARK_CELLS_LIST[self.object]:
                self.held = 1
                reward = self._step_reward
            else:
                reward = self._illegal_reward
        elif a == PUTDOWN:
            if self.held == 1 and self.robot == _LANDMARK_CELLS_LIST[self.destination]:
                self.held = 0  # the object feature stays where it was picked up
                reward = REWARD_DELIVER
                terminated = True
            else:
                reward = self._illegal_reward
        else:
            raise ValueError(f"invalid action {action!r}: must be in 0..5")
        self.last_action = a
        return self._obs(), reward, terminated, False, {}

    def render(self):
        """The picture of the grid for ``render_mode``: the text (``"ansi"``), an RGB array
        (``"rgb_array"``), or ``None`` after printing the text (``"human"``); ``None`` with a
        warning when ``render_mode`` is None."""
        return render(self)

    def _render_rgb(self) -> np.ndarray:
        """RGB picture ``uint8[328, 328, 3]`` (see :func:`draw_pickup_place`)."""
        return draw_pickup_place(self.robot, [(self.object, self.held, self.destination)])

    def _render_text(self) -> str:
        """Text picture: map with the robot, object and destination highlighted, plus a status line."""
        out = [list(row) for row in MAP]
        pos = map_position

        di, dj = pos(_LANDMARK_CELLS_LIST[self.destination])
        out[di][dj] = utils.colorize(out[di][dj], "magenta")
        if not self.held:
            oi, oj = pos(_LANDMARK_CELLS_LIST[self.object])
            out[oi][oj] = utils.colorize(out[oi][oj], "blue", bold=True)
        ri, rj = pos(self.robot)
        plain = MAP[ri][rj]
        marker = plain if plain != " " else ("#" if self.held else "@")
        out[ri][rj] = utils.colorize(marker, "green" if self.held else "yellow", highlight=True)

        x, y = cell_xy(self.robot)
        where = "held" if self.held else f"at {LANDMARK_LETTERS[self.object]}"
        status = (
            f"robot ({x}, {y}) | object {where} (from {LANDMARK_LETTERS[self.object]}) | "
            f"destination {LANDMARK_LETTERS[self.destination]}"
        )
        last = None if self.last_action is None else ACTION_NAMES[self.last_action]
        return text_picture(out, status, last)

    # -- exact model ---------------------------------------------------------------------

    def exact_model(self) -> ExactModel:
        """The true transition table over all 12,800 feature vectors (vectorized; independent of the current state)."""
        return pickup_place_exact_model(self.sparse)


def _check_sparse(sparse: Any) -> bool:
    if not isinstance(sparse, (bool, np.bool_)):
        raise ValueError(f"sparse must be True or False, got {sparse!r}")
    return bool(sparse)


def pickup_place_exact_model(sparse: bool = False) -> ExactModel:
    """Build the :class:`ExactModel` of the pickup-and-place domain with numpy (one pass per
    action); ``sparse=True``: the rewards of ``PickupPlaceEnv(sparse=True)`` (only the delivery pays)."""
    step_reward, illegal_reward = (0.0, 0.0) if _check_sparse(sparse) else (REWARD_STEP, REWARD_ILLEGAL)
    n_states = int(np.prod(NVEC))
    robot, obj, held, dest = np.unravel_index(np.arange(n_states, dtype=np.int64), NVEC)
    n_actions = len(ACTION_NAMES)
    next_state = np.empty((n_states, n_actions), dtype=np.int64)
    reward = np.empty((n_states, n_actions), dtype=np.float64)
    terminated = np.zeros((n_states, n_actions), dtype=bool)
    for a in range(n_actions):
        new_robot, new_held = robot, held
        if a in MOVES:
            new_robot = NEXT_CELL[robot, a]
            reward[:, a] = step_reward
        elif a == PICKUP:
            ok = (held == 0) & (robot == LANDMARK_CELLS[obj])
            new_held = np.where(ok, 1, held)
            reward[:, a] = np.where(ok, step_reward, illegal_reward)
        else:  # PUTDOWN
            ok = (held == 1) & (robot == LANDMARK_CELLS[dest])
            new_held = np.where(ok, 0, held)
            reward[:, a] = np.where(ok, REWARD_DELIVER, illegal_reward)
            terminated[:, a] = ok
        next_state[:, a] = np.ravel_multi_index((new_robot, obj, new_held, dest), NVEC)
    # Start states: held = 0 and object != destination, any robot cell.
    initial = np.flatnonzero((held == 0) & (obj != dest))
    return ExactModel(NVEC, next_state, reward, terminated, initial)


def pickup_place_dbn() -> dict[str, dict[str, list[str]]]:
    """The true DBN: for each action name, feature -> the features its next value depends on.

    The tightest one: ``putdown`` reads (robot, held, destination), 3,904 parent-action pairs
    (:meth:`sb3_csrl.Hierarchy.n_parent_action_pairs`). This is the DBN the registered env
    carries (``env.metadata["csrl_dbn"]``) and :class:`sb3_csrl.FactoredRMAX` uses by default;
    :func:`diuk_dbn` is the looser one of Diuk, Cohen & Littman (2008), for comparisons with
    their published numbers.
    """
    own = {f: [f] for f in FEATURES}
    dbn = {name: dict(own) for name in ACTION_NAMES[:4]}
    dbn["pickup"] = {**own, "held": ["robot", "object", "held"]}
    dbn["putdown"] = {**own, "held": ["robot", "destination", "held"]}
    return {a: {f: list(p) for f, p in d.items()} for a, d in dbn.items()}


#: Parent-action pairs of :func:`diuk_dbn` over this env's features (sum over the four features
#: and six actions of the number of joint values of the parents), and of Diuk et al.'s own DBN
#: over their encoding (taxi x, taxi y, 9 passenger positions, 8 destinations).
DIUK_DBN_PAIRS = 29_488
DIUK_ENCODING_PAIRS = 8_484


def diuk_dbn() -> dict[str, dict[str, list[str]]]:
    """The DBN Diuk, Cohen & Littman (ICML 2008) gave Factored R-MAX on this map, over this env's features.

    Use it for a like-for-like comparison with their Factored R-MAX result (19,866 steps on
    the 10x10 taxi): ``FactoredRMAX("CSRL/PickupPlace-v0", dbn=diuk_dbn())``.

    Their DBN, translated to this env's features (``robot``, ``object``, ``held``,
    ``destination``; Diuk's passenger location is the pair (object, held): a landmark, or in
    the taxi):

    - moves: ``robot`` <- robot; the other features keep their value;
    - ``pickup``: ``object`` and ``held`` <- (robot, object, held), the passenger's location
      read from the taxi's position and its own;
    - ``putdown`` (Diuk's dropoff): ``object`` and ``held`` <- every feature; ``robot`` and
      ``destination`` keep their value.

    Each action's reward and termination (the optional ``"reward"`` entry) are read from the
    parents of the passenger's location under that action: every feature for ``putdown``,
    (robot, object, held) for ``pickup``, the robot's cell for the moves. These reward parents
    are this package's reading of Diuk's structure (the parent-action pairs below count
    transitions only, as theirs do).

    **What differs from the default DBN** (:func:`pickup_place_dbn`, the tightest true one):
    there ``putdown`` changes ``held`` only, read from (robot, held, destination), and
    ``pickup`` changes ``held`` only; the ``object`` feature never depends on anything but
    itself (it never changes); the rewards follow the hierarchy's rule (moves read (robot,
    held), pickup (robot, object, held), putdown (robot, held, destination)). Both DBNs are
    true for this env: this one only adds parents, so Factored R-MAX learns the same optimal
    policy, but must try ``putdown`` in every reachable (robot, object, held, destination)
    instead of every (robot, held, destination).

    **Parent-action pairs** (:meth:`sb3_csrl.Hierarchy.n_parent_action_pairs`, transitions
    only): :data:`DIUK_DBN_PAIRS` = 29,488 here (moves 4 x (100 + 8 + 2 + 8) = 472, pickup
    100 + 2 x 1,600 + 8 = 3,308, putdown 100 + 2 x 12,800 + 8 = 25,708), against 3,904 for
    the default DBN. Diuk's own count over their encoding is :data:`DIUK_ENCODING_PAIRS` =
    8,484: taxi x (10) and y (10), passenger (9), destination (8); north/south x <- x,
    y <- y (2 x 37), east/west x <- (x, y) (vertical walls), y <- y (2 x 127), pickup
    passenger <- (x, y, passenger) (928 in all), dropoff passenger <- (x, y, passenger,
    destination) = 7,200 (7,228 in all). The difference is the encoding, not the structure:
    the robot's cell is one 100-valued feature here (100 parent values per move instead of
    10 or 100 + 10), and Diuk's 9 passenger positions are two features here (object x held,
    16 joint values, 2 factors), so dropoff's 7,200 become 2 x 12,800 (1,600 of the 12,800
    joint values, object = destination, are never reached).

    **What differs from Diuk et al.'s set-up**: the MDP is the same (the same map, rewards and
    start distribution; checked on all 76,800 state-action pairs against an independent
    reimplementation of their taxi), but (1) the encoding (12,800 feature vectors, of which
    11,200 are reachable, against their 7,200 states), and (2) the metric: this package's
    benchmark counts the env steps until the greedy policy is optimal from *every* one of the
    5,600 start states (:class:`~sb3_csrl.benchmark.metrics.OptimalityCallback`), Diuk et al.
    the steps until it is optimal from six probe states.
    Their 19,866 therefore sits beside this DBN's number, not the default DBN's, and even then
    the encoding weighs: here the ``object`` feature keeps the landmark a held object came
    from, so ``putdown`` must be tried in 11,200 reachable contexts (5,600 holding: robot x
    origin x destination, 5,600 not) where Diuk's encoding has 6,400 (800 with the passenger
    in the taxi). The steps each DBN needs are measured in ``docs/RESULTS.md`` (Figure 6).
    """
    everything = list(FEATURES)
    passenger = ["robot", "object", "held"]
    own = {f: [f] for f in FEATURES}
    dbn: dict[str, dict[str, list[str]]] = {name: {**own, "reward": ["robot"]} for name in ACTION_NAMES[:4]}
    dbn["pickup"] = {**own, "object": passenger, "held": passenger, "reward": passenger}
    dbn["putdown"] = {**own, "object": everything, "held": everything, "reward": everything}
    return {a: {f: list(p) for f, p in d.items()} for a, d in dbn.items()}


def pickup_place_hierarchy() -> Hierarchy:
    """The CSRL hierarchy of the paper (Fig. 4): root -> {get, put}, both sharing the navigate fragment."""
    from sb3_csrl.hierarchy import Fragment, Hierarchy, Task

    return Hierarchy(
        features=FEATURES,
        actions=ACTION_NAMES,
        nodes=[
            Task(
                "get",
                features=["robot", "object", "held"],
                actions=["pickup"],
                input={"held": 0},
                goal={"held": 1},
                children=["navigate"],
            ),
            Task(
                "put",
                features=["robot", "held", "destination"],
                actions=["putdown"],
                input={"held": 1},
                goal={"held": 0},
                children=["navigate"],
            ),
            Fragment("navigate", features=["robot", "held"], actions=["north", "south", "east", "west"]),
        ],
        root=["get", "put"],
        r_max=REWARD_DELIVER,
    )


def pickup_place_metadata() -> dict[str, Any]:
    """What a :class:`PickupPlaceEnv` carries in its ``metadata`` for sb3_csrl, under the keys
    of :mod:`sb3_csrl.wrappers`: the CSRL hierarchy, the true DBN and the MAXQ hierarchy (a
    function, built when R-MAXQ asks for it). The rewards (``sparse``) change none of them."""
    from sb3_csrl.wrappers import carried_metadata

    return carried_metadata(pickup_place_hierarchy(), dbn=pickup_place_dbn(), maxq_hierarchy=maxq_hierarchy)


def make_pickup_place(**kwargs: Any) -> gym.Env:
    """The registered entry point: :class:`PickupPlaceEnv` in a :class:`~sb3_csrl.HierarchyWrapper`
    of the hierarchy it carries (:func:`pickup_place_metadata`)."""
    from sb3_csrl.wrappers import HierarchyWrapper

    return HierarchyWrapper(PickupPlaceEnv(**kwargs))


def maxq_hierarchy() -> MaxQHierarchy:
    """The MAXQ hierarchy for R-MAXQ: root -> get, put; get -> pickup, navigate_t; put -> putdown, navigate_t.

    ``navigate_t`` (one per landmark letter ``t``) moves with the four move actions and ends when
    the robot stands on landmark ``t``; ``get`` ends once the object is held, ``put`` once it is not.
    Each task names its relevant features (Dietterich's abstraction, which R-MAXQ uses by
    default): ``navigate_t`` the robot's cell, ``get`` also the object and whether it is held,
    ``put`` the cell, held and the destination.
    """
    from sb3_csrl.maxq import MaxQHierarchy, MaxQTask

    navigate = [
        MaxQTask(f"navigate_{letter}", ACTION_NAMES[:4], terminal={"robot": int(LANDMARK_CELLS[i])}, features=["robot"])
        for i, letter in enumerate(LANDMARK_LETTERS)
    ]
    names = [t.name for t in navigate]
    return MaxQHierarchy(
        features=FEATURES,
        actions=ACTION_NAMES,
        tasks=[
            MaxQTask("root", ["get", "put"]),
            MaxQTask("get", ["pickup", *names], terminal={"held": 1}, features=["robot", "object", "held"]),
            MaxQTask("put", ["putdown", *names], terminal={"held": 0}, features=["robot", "held", "destination"]),
            *navigate,
        ],
        r_max=REWARD_DELIVER,
    )
