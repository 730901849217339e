"""The household robot of CSRL (Li, Narayan & Leong, 2017): a grid version of the paper's Webots experiment."""

from __future__ import annotations

import functools
from typing import TYPE_CHECKING, Any, NamedTuple

import gymnasium as gym
import numpy as np
from gymnasium import spaces, utils

from sb3_csrl import tabular

from .render import (
    DONE,
    OUTLINE,
    PENDING,
    RENDER_MODES,
    ROBOT,
    WALL,
    Grid,
    blend,
    check_render_mode,
    draw_robot,
    fill_rect,
    render,
    text_picture,
)
from .state_env import FeatureVectorEnv

if TYPE_CHECKING:  # pragma: no cover
    from sb3_csrl.hierarchy import Hierarchy
    from sb3_csrl.maxq import MaxQHierarchy

WIDTH = 20
HEIGHT = 20
N_CELLS = WIDTH * HEIGHT
N_ORIENTATIONS = 4
N_PAIRS = N_CELLS * N_ORIENTATIONS  # (cell, orientation) pairs, index ``cell * 4 + orientation``

#: Orientations: 0 north (y + 1), 1 east (x + 1), 2 south (y - 1), 3 west (x - 1).
ORIENTATION_NAMES = ["north", "east", "south", "west"]
NORTH, EAST, SOUTH, WEST = range(4)
_DELTAS = {NORTH: (0, 1), EAST: (1, 0), SOUTH: (0, -1), WEST: (-1, 0)}
ARROWS = "^>v<"

#: The ten task flags, in observation order.
TASK_FLAGS = [
    "tv_off",
    "light_off",
    "table_clean",
    "dishes_washed",
    "fridge_closed",
    "stove_off",
    "bed_made",
    "curtains_closed",
    "mail_fetched",
    "mail_delivered",
]
N_TASKS = len(TASK_FLAGS)
FETCH, DELIVER = TASK_FLAGS.index("mail_fetched"), TASK_FLAGS.index("mail_delivered")

#: Observation features, in observation order, with their cardinalities.
FEATURES = {"cell": N_CELLS, "orientation": N_ORIENTATIONS, **{flag: 2 for flag in TASK_FLAGS}}
NVEC = tuple(FEATURES.values())

ROOMS = ["living_room", "kitchen", "bedroom", "yard"]
TASK_ACTION_NAMES = [
    "turn_off_tv",
    "turn_off_light",
    "clean_table",
    "wash_dishes",
    "close_fridge",
    "turn_off_stove",
    "make_bed",
    "close_curtains",
    "fetch_mail",
    "deliver_mail",
]
DOOR_ACTION_NAMES = [f"door_{room}" for room in ROOMS]

#: Action names; the position in the list is the environment's action id.
ACTION_NAMES = ["forward", "turn_left", "turn_right", *TASK_ACTION_NAMES, *DOOR_ACTION_NAMES]
FORWARD, TURN_LEFT, TURN_RIGHT = range(3)
FIRST_TASK_ACTION = 3  # task action of flag i: 3 + i
FIRST_DOOR_ACTION = FIRST_TASK_ACTION + N_TASKS  # door action of room r: 13 + r
#: The actions that only change (cell, orientation): the three moves and the four door actions.
NAVIGATION_ACTIONS = (FORWARD, TURN_LEFT, TURN_RIGHT, *range(FIRST_DOOR_ACTION, FIRST_DOOR_ACTION + len(ROOMS)))

#: Free rectangles (x0, x1, y0, y1), bounds included.
ROOM_BOUNDS = {
    "living_room": (0, 8, 12, 19),
    "kitchen": (10, 19, 12, 19),
    "bedroom": (0, 8, 0, 7),
    "yard": (10, 19, 0, 7),
}
CORRIDOR_BOUNDS = (0, 19, 9, 10)
#: Each room's door: a cell of the wall between the room and the corridor.
DOORS = {"living_room": (4, 11), "kitchen": (15, 11), "bedroom": (4, 8), "yard": (15, 8)}

#: Task spots in flag order: (object letter, robot cell (x, y), robot orientation, room). The
#: object is the wall or border cell in front of the robot.
TASK_SPOTS = [
    ("V", (2, 19), NORTH, "living_room"),  # television on the north wall
    ("L", (8, 17), EAST, "living_room"),  # light switch on the wall to the kitchen
    ("T", (0, 14), WEST, "living_room"),  # table against the west wall
    ("D", (12, 19), NORTH, "kitchen"),  # sink with the dishes
    ("F", (19, 16), EAST, "kitchen"),  # fridge
    ("S", (16, 19), NORTH, "kitchen"),  # stove
    ("B", (0, 4), WEST, "bedroom"),  # bed
    ("C", (4, 0), SOUTH, "bedroom"),  # window curtains
    ("M", (19, 2), EAST, "yard"),  # mailbox at the gate
    ("P", (10, 5), WEST, "yard"),  # porch: where the mail is delivered
]
TASK_ROOMS = [room for _, _, _, room in TASK_SPOTS]
TASK_NODE_NAMES = ["tv", "light", "table", "dishes", "fridge", "stove", "bed", "curtains", "fetch_mail", "deliver_mail"]

REWARD_STEP = -1.0
REWARD_TASK = 40.0
REWARD_WRONG = -5.0


def cell_index(x: int, y: int) -> int:
    """Cell index of (x, y): ``y * 20 + x``."""
    return y * WIDTH + x


def cell_xy(cell: int) -> tuple[int, int]:
    """(x, y) of a cell index."""
    return int(cell) % WIDTH, int(cell) // WIDTH


def pair_index(cell: int, orientation: int) -> int:
    """Index of a (cell, orientation) pair: ``cell * 4 + orientation``."""
    return int(cell) * N_ORIENTATIONS + int(orientation)


def _rect_cells(x0: int, x1: int, y0: int, y1: int) -> list[int]:
    return [cell_index(x, y) for y in range(y0, y1 + 1) for x in range(x0, x1 + 1)]


#: The free cells of each room, sorted.
ROOM_CELLS = {room: _rect_cells(*bounds) for room, bounds in ROOM_BOUNDS.items()}
CORRIDOR_CELLS = _rect_cells(*CORRIDOR_BOUNDS)
#: ``REGION[cell]``: the room index 0..3, 4 for the corridor, -1 for a wall or door cell.
REGION = np.full(N_CELLS, -1, dtype=np.int64)
for _r, _room in enumerate(ROOMS):
    REGION[ROOM_CELLS[_room]] = _r
REGION[CORRIDOR_CELLS] = len(ROOMS)
REGION_NAMES = [*ROOMS, "corridor"]
#: ``BLOCKED[cell]``: a wall or door cell (never occupied).
BLOCKED = REGION < 0
FREE_CELLS = np.flatnonzero(~BLOCKED)
DOOR_CELLS = np.array([cell_index(*DOORS[room]) for room in ROOMS], dtype=np.int64)
#: ``SPOT_PAIRS[i]``: the (cell, orientation) pair index where task ``i``'s action works.
SPOT_PAIRS = np.array([pair_index(cell_index(*xy), o) for _, xy, o, _ in TASK_SPOTS], dtype=np.int64)


def _ahead(cell: int, orientation: int) -> int | None:
    """The cell in front of ``cell`` (``None`` beyond the border)."""
    x, y = cell_xy(cell)
    dx, dy = _DELTAS[orientation]
    nx, ny = x + dx, y + dy
    return cell_index(nx, ny) if 0 <= nx < WIDTH and 0 <= ny < HEIGHT else None


def _build_tables() -> tuple[np.ndarray, np.ndarray]:
    """``FORWARD_CELL[cell, o]`` and ``DOOR_PAIR[room, pair]`` (no effect: the same cell / pair)."""
    forward = np.tile(np.arange(N_CELLS, dtype=np.int64)[:, None], (1, N_ORIENTATIONS))
    door = np.tile(np.arange(N_PAIRS, dtype=np.int64), (len(ROOMS), 1))
    door_room = {int(c): r for r, c in enumerate(DOOR_CELLS)}
    for cell in FREE_CELLS.tolist():
        for o in range(N_ORIENTATIONS):
            ahead = _ahead(cell, o)
            if ahead is None:
                continue
            if not BLOCKED[ahead]:
                forward[cell, o] = ahead
            elif ahead in door_room:
                beyond = _ahead(ahead, o)
                if beyond is not None and not BLOCKED[beyond]:
                    door[door_room[ahead], pair_index(cell, o)] = pair_index(beyond, o)
    return forward, door


FORWARD_CELL, DOOR_PAIR = _build_tables()
_PAIRS = np.arange(N_PAIRS, dtype=np.int64)
#: Successful move of each (cell, orientation) pair: forward, turn_left, turn_right.
_MOVE_PAIR = np.stack(
    [
        FORWARD_CELL[_PAIRS // 4, _PAIRS % 4] * 4 + _PAIRS % 4,
        _PAIRS // 4 * 4 + (_PAIRS % 4 + 3) % 4,
        _PAIRS // 4 * 4 + (_PAIRS % 4 + 1) % 4,
    ]
)
_MOVE_PAIR[:, np.repeat(BLOCKED, 4)] = _PAIRS[np.repeat(BLOCKED, 4)]  # wall cells: no effect
_FORWARD_LIST = _MOVE_PAIR[0].tolist()  # plain lists: faster scalar look-ups in step()
_DOOR_LIST = DOOR_PAIR.tolist()
_SPOT_LIST = SPOT_PAIRS.tolist()
_BLOCKED_LIST = BLOCKED.tolist()


def _build_map() -> list[str]:
    """ASCII map rows, north (y=19) at the top, framed by the border (y=20 and y=-1, x=-1 and x=20).

    ``#`` wall, ``=`` door, ``.`` free cell; task objects are letters on the wall cell in front of
    their spot.
    """
    grid = {}
    for y in range(-1, HEIGHT + 1):
        for x in range(-1, WIDTH + 1):
            inside = 0 <= x < WIDTH and 0 <= y < HEIGHT
            grid[x, y] = "." if inside and not BLOCKED[cell_index(x, y)] else "#"
    for x, y in DOORS.values():
        grid[x, y] = "="
    for letter, (x, y), o, _ in TASK_SPOTS:
        dx, dy = _DELTAS[o]
        grid[x + dx, y + dy] = letter
    return ["".join(grid[x, y] for x in range(-1, WIDTH + 1)) for y in range(HEIGHT, -2, -1)]


MAP = _build_map()

#: Pixels per cell of the RGB picture (22 x 22 cells with the border: 528 x 528 pixels).
CELL_PIXELS = 24
#: Tint of each region's floor, in ``REGION_NAMES`` order (the four rooms, then the corridor).
REGION_COLORS = [
    (252, 226, 190),  # living room: sand
    (196, 226, 250),  # kitchen: light blue
    (226, 208, 248),  # bedroom: lavender
    (196, 238, 186),  # yard: light green
    (228, 228, 224),  # corridor: light grey
]
DOOR = (165, 100, 40)
DOOR_PANEL = (215, 160, 95)
_GRID = Grid(WIDTH + 2, HEIGHT + 2, CELL_PIXELS, x_min=-1, y_min=-1)


@functools.lru_cache(maxsize=1)
def _house_background() -> np.ndarray:
    """The static part of the picture: tinted room floors with cell lines, walls and doors."""
    grid = _GRID
    img = grid.canvas(WALL)
    for cell in FREE_CELLS.tolist():
        x, y = cell_xy(cell)
        color = REGION_COLORS[REGION[cell]]
        grid.fill_cell(img, x, y, blend(color, OUTLINE, 0.08))
        grid.fill_cell(img, x, y, color, inset=0.5)  # a faint line around every free cell
    for x, y in DOORS.values():
        grid.fill_cell(img, x, y, DOOR)
        grid.fill_cell(img, x, y, DOOR_PANEL, inset=CELL_PIXELS / 6)
    img.flags.writeable = False
    return img


def draw_household(cell: int, orientation: int, flags: list[int]) -> np.ndarray:
    """The RGB picture ``uint8[528, 528, 3]`` of the house.

    The rooms' floors are tinted (living room sand, kitchen light blue, bedroom lavender, yard
    light green, corridor grey), walls and the border are dark, doors brown with a light panel.
    Each chore's object is a square on the wall cell in front of its spot and a bar on the spot's
    edge facing it: blue while pending, green once done (as the ansi letters). The robot is a
    yellow disc with a dark arrowhead pointing the way it faces.
    """
    grid = _GRID
    img = _house_background().copy()
    c = CELL_PIXELS
    for (_, (x, y), o, _), done in zip(TASK_SPOTS, flags):
        color = DONE if done else PENDING
        dx, dy = _DELTAS[o]
        grid.fill_cell(img, x + dx, y + dy, color, inset=c / 8)
        top, left, bottom, right = grid.box(x, y)
        bar = c / 6
        bounds = {
            NORTH: (top, left + bar, top + bar, right - bar),
            SOUTH: (bottom - bar, left + bar, bottom, right - bar),
            EAST: (top + bar, right - bar, bottom - bar, right),
            WEST: (top + bar, left, bottom - bar, left + bar),
        }[o]
        fill_rect(img, *bounds, color)
    x, y = cell_xy(cell)
    draw_robot(img, grid, x, y, ROBOT, facing=_DELTAS[orientation])
    return img


class NavigationTables(NamedTuple):
    """Exact dynamics of the navigation and door actions over the 1600 (cell, orientation) pairs.

    Action ``actions[j]`` taken in pair ``i`` leads to pair ``next_pair[j, i]`` with probability
    ``success[j, i]`` and leaves the pair unchanged otherwise. Where the action has no effect (a
    blocked forward, a door action away from its door, any action on a wall cell)
    ``next_pair[j, i] == i`` and ``success[j, i] == 0``. The flags never change.
    """

    actions: tuple[int, ...]
    next_pair: np.ndarray  # int64[7, 1600]
    success: np.ndarray  # float64[7, 1600]


def navigation_tables(slip: float = 0.1) -> NavigationTables:
    """The :class:`NavigationTables` for a slip probability (vectorized, no state enumeration)."""
    next_pair = np.concatenate([_MOVE_PAIR, DOOR_PAIR])
    moves = next_pair != _PAIRS[None, :]
    success = np.where(moves, 1.0, 0.0)
    success[:3] *= 1.0 - slip
    return NavigationTables(NAVIGATION_ACTIONS, next_pair, success)


def spot_distances(slip: float = 0.1) -> np.ndarray:
    """``float64[10, 1600]``: the least expected number of steps from each (cell, orientation)
    pair to the spot of each task (``inf`` from wall cells).

    Every navigation action either reaches its intended pair (probability ``P``) or changes
    nothing, so the Bellman equation ``V(i) = max_a [-1 + P V(n) + (1 - P) V(i)]`` is equivalent to
    ``V(i) = max_a [V(n) - 1 / P]``: a deterministic shortest path with edge costs ``1 / P``
    (``1 / (1 - slip)`` for forward and turns, 1 for the door actions), solved here exactly for
    all ten targets at once by value iteration from ``-inf`` (Bellman-Ford: a sweep extends the
    paths by one step).
    """
    tables = navigation_tables(slip)
    valid = tables.success > 0
    cost = np.where(valid, 1.0 / np.where(valid, tables.success, 1.0), np.inf)
    # One MDP over (task, pair) states, flat index task * N_PAIRS + pair: a row (state, action)
    # pays minus the action's cost, and the task's spot is terminal, worth 0.
    at_spot = np.zeros((N_TASKS, N_PAIRS), dtype=bool)
    at_spot[np.arange(N_TASKS), SPOT_PAIRS] = True
    ends = ~valid.T[None, :, :] | at_spot[:, :, None]
    reward = np.where(at_spot[:, :, None], 0.0, np.where(valid, -cost, -np.inf).T[None, :, :])
    nxt = np.arange(N_TASKS)[:, None, None] * N_PAIRS + tables.next_pair.T[None, :, :]
    n_actions = len(tables.actions)
    moves = tabular.deterministic_matrix(nxt.reshape(-1, n_actions), ends.reshape(-1, n_actions))
    mdp = tabular.choice_mdp(reward.reshape(-1), moves, n_actions)
    start = np.where(at_spot, 0.0, -np.inf).reshape(-1)
    return (0.0 - tabular.value_iteration(mdp, start, tol=0.0, max_sweeps=N_PAIRS)[0]).reshape(N_TASKS, N_PAIRS)


def _eligible(mask: int, task: int) -> bool:
    """Whether task ``task`` can be completed next from the flag bitmask ``mask``."""
    return not (mask >> task) & 1 and (task != DELIVER or (mask >> FETCH) & 1)


def _spot_values(dist: np.ndarray) -> np.ndarray:
    """``W[mask, s]``: the optimal value standing on task ``s``'s spot with flags ``mask``
    (bit ``i`` = flag ``i``). A DP over subsets, from the full mask down."""
    full = (1 << N_TASKS) - 1
    between = dist[:, SPOT_PAIRS].T  # between[s, t]: expected steps from spot s to spot t
    w = np.full((full + 1, N_TASKS), -np.inf)
    w[full] = 0.0
    for mask in range(full - 1, -1, -1):
        for t in range(N_TASKS):
            if _eligible(mask, t):
                np.maximum(w[mask], REWARD_TASK - between[:, t] + w[mask | (1 << t), t], out=w[mask])
    return w


class HouseholdEnv(FeatureVectorEnv):
    """
    A household robot navigates a four-room house to do ten chores.

    ## Description
    This is a grid version of the household robot experiment of CSRL (Li, Narayan & Leong,
    2017) [<a href="#hh_ref1">1</a>], which the paper ran in the Webots simulator. The robot
    lives on a 20x20 grid with four rooms (living room, kitchen, bedroom, yard) around a
    corridor. Each room has one door onto the corridor that opens only with that room's door
    action. In the rooms there are ten chores, each done by one action at a fixed cell and
    facing (the object is in front of the robot): in the living room turn off the television,
    turn off the light and clean the table; in the kitchen wash the dishes, close the fridge and
    turn off the stove; in the bedroom make the bed and close the curtains; in the yard fetch the
    mail from the mailbox, then deliver it to the porch. The episode ends when all ten are done.

    Navigation is stochastic (a move or turn fails with probability ``slip`` and then changes
    nothing); door and task actions are deterministic. The state space has 400 * 4 * 2**10 =
    1,638,400 states. Its exact model is given in factored form: the true dynamic Bayesian
    network (:func:`household_dbn`), the distribution of one transition
    (:meth:`transition_distribution`), vectorized navigation tables over the 1600
    (cell, orientation) pairs (:func:`navigation_tables`) and the exact optimal mean return
    (:meth:`optimal_mean_return`).

    Every instance carries its Multi-CSRL hierarchy, its true DBN and its MAXQ hierarchy's
    function (which says why MAXQ cannot express the domain) in ``env.metadata``
    (``"csrl_hierarchy"``, ``"csrl_dbn"``, ``"csrl_maxq_hierarchy"``), however it is made:
    ``CSRL(HouseholdEnv())`` finds them as the registered id does.

    ## Map

        ###V#########D###S####      y = 20 (border)
        #.........#..........#      y = 19
        #.........#..........#
        #.........L..........#
        #.........#..........F
        #.........#..........#
        T.........#..........#
        #.........#..........#
        #.........#..........#      y = 12
        #####=##########=#####      y = 11: walls, living room and kitchen doors
        #....................#      y = 10: corridor
        #....................#      y = 9:  corridor
        #####=##########=#####      y = 8:  walls, bedroom and yard doors
        #.........#..........#      y = 7
        #.........#..........#
        #.........P..........#
        B.........#..........#
        #.........#..........#
        #.........#..........M
        #.........#..........#
        #.........#..........#      y = 0
        #####C################      y = -1 (border)
        x = -1 ............. 20

    Cells are ``(x, y)`` with ``x`` from west (0) to east (19) and ``y`` from south (0) to north
    (19); the cell index is ``y * 20 + x``. ``.`` is a free cell, ``#`` a wall (or the border),
    ``=`` a door; wall and door cells are never occupied, and 344 cells are free:

    - living room ``x = 0..8, y = 12..19``, door ``(4, 11)``;
    - kitchen ``x = 10..19, y = 12..19``, door ``(15, 11)``;
    - bedroom ``x = 0..8, y = 0..7``, door ``(4, 8)``;
    - yard ``x = 10..19, y = 0..7``, door ``(15, 8)``;
    - corridor ``x = 0..19, y = 9..10``.

    The walls are the rows ``y = 11`` and ``y = 8`` and the column ``x = 9`` (for ``y = 0..7``
    and ``y = 12..19``). The letters are the task objects, on the wall cell in front of the
    robot's spot (task: spot (x, y), facing): V television (2, 19) north, L light switch (8, 17)
    east, T table (0, 14) west, D dishes (12, 19) north, F fridge (19, 16) east, S stove
    (16, 19) north, B bed (0, 4) west, C curtains (4, 0) south, M mailbox (19, 2) east (fetch
    the mail), P porch (10, 5) west (deliver the mail). In the ansi render a done task's letter
    is lowercase and the robot is an arrow ``^ > v <`` showing its orientation.

    ## Action Space
    The action space is `Discrete(17)` (names in ``ACTION_NAMES``):

    - 0: forward, 1: turn_left, 2: turn_right
    - 3: turn_off_tv, 4: turn_off_light, 5: clean_table, 6: wash_dishes, 7: close_fridge,
      8: turn_off_stove, 9: make_bed, 10: close_curtains, 11: fetch_mail, 12: deliver_mail
    - 13: door_living_room, 14: door_kitchen, 15: door_bedroom, 16: door_yard

    ``forward`` moves one cell in the facing direction with probability ``1 - slip`` and
    otherwise stays; with a wall, a door or the border ahead it always stays. A turn changes the
    orientation by a quarter turn with probability ``1 - slip`` and otherwise changes nothing. A
    door is not passable by ``forward``: a room's door action, taken on the cell directly in
    front of that room's door (on either side) while facing the door, moves the robot through
    the door to the cell on the other side, keeping its orientation (deterministic). Elsewhere,
    or with another room's door action, it does nothing. A task action sets its flag when the
    robot is on the task's spot with the task's orientation and the flag is 0;
    ``deliver_mail`` also needs ``mail_fetched == 1``. Otherwise it does nothing.

    ## Observation Space
    The observation is a `MultiDiscrete([400, 4, 2, 2, 2, 2, 2, 2, 2, 2, 2, 2])` int64 vector of
    twelve features (names and cardinalities in ``FEATURES``), in this order:

    - ``cell``: the robot's cell index ``y * 20 + x`` (0..399, never a wall or door cell)
    - ``orientation``: 0 north, 1 east, 2 south, 3 west
    - the ten task flags (1 = done): ``tv_off``, ``light_off``, ``table_clean``,
      ``dishes_washed``, ``fridge_closed``, ``stove_off``, ``bed_made``, ``curtains_closed``,
      ``mail_fetched``, ``mail_delivered``

    ## Rewards
    - -1 for every navigation action (forward, turn_left, turn_right) and door action, whether
      or not it has an effect.
    - +40 for a task action that completes its task.
    - -5 for a task action in a wrong place, facing or state (task already done, or delivering
      the mail before fetching it). The state is then unchanged.

    With ``sparse=True`` only the chores pay: +40 for a task action that completes its task,
    0 for everything else (no step cost, no penalty).

    ## Starting State
    The robot starts on a uniformly random free cell (any room or the corridor: 344 cells) with a
    uniformly random orientation, all ten flags 0.

    ## Episode End
    - Termination: the action that sets the last of the ten flags.
    - Truncation: after 1000 steps when made with ``gymnasium.make("CSRL/Household-v0")``
      (a `TimeLimit` applied at registration; the bare class has no step cap).

    ## Information
    ``reset`` and ``step`` return an empty info dict (kept cheap for fast benchmarks).

    ## Arguments

    ```python
    import gymnasium as gym
    import csrl_envs  # registers the environment
    env = gym.make("CSRL/Household-v0", render_mode="ansi", slip=0.1)
    ```

    `render_mode=None`: one of ``metadata["render_modes"]``, ``["ansi", "rgb_array", "human"]``,
    or ``None`` (no rendering); any other value raises ``ValueError``.

    - ansi: :meth:`render` returns a text picture of the house with the robot as a highlighted
      arrow, pending task objects as capital letters and done ones in lowercase, followed by a
      status line.
    - rgb_array: :meth:`render` returns an RGB picture, a `uint8` array of shape `(528, 528, 3)`
      (the 22 x 22 cells of the map with its border, 24 pixels per cell) drawn with numpy: the
      rooms' floors tinted (living room sand, kitchen light blue, bedroom lavender, yard light
      green, corridor grey), walls and border dark, doors brown with a light panel; each task
      object is a square on its wall cell with a bar on the facing edge of its spot, blue while
      pending and green once done; the robot is a yellow disc with a dark arrowhead pointing the
      way it faces.
    - human: prints the text picture (the ansi one) to stdout; :meth:`render` returns ``None``.
      No window is opened.

    `slip=0.1`: the probability that a forward or turn action fails (``0 <= slip < 1``).

    `sparse=False`: ``True`` pays only the completed chores (see Rewards), the reward structure
    where only the goals pay; :meth:`optimal_value` and :meth:`optimal_mean_return` follow it.

    ``reset(options={"state": [cell, orientation, *flags]})`` starts from a given state instead
    of a random one (for tests and evaluations).

    ## References
    <a id="hh_ref1"></a>[1] Z. Li, A. Narayan and T.-Y. Leong, "An Efficient Approach to
    Model-Based Hierarchical Reinforcement Learning," AAAI 2017.

    ## Version History
    * v0: Initial version release; the ``"rgb_array"`` and ``"human"`` render modes and the
      ``sparse`` argument were added later (the default dynamics, observations and rewards
      unchanged, so still v0)
    """

    metadata = {"render_modes": list(RENDER_MODES), "render_fps": 4}

    def __init__(self, render_mode: str | None = None, slip: float = 0.1, sparse: bool = False):
        check_render_mode(render_mode, self.metadata["render_modes"])
        if not 0.0 <= float(slip) < 1.0:
            raise ValueError(f"slip must be in [0, 1), got {slip!r}")
        if not isinstance(sparse, (bool, np.bool_)):
            raise ValueError(f"sparse must be True or False, got {sparse!r}")
        self.render_mode = render_mode
        self.slip = float(slip)
        self.sparse = bool(sparse)
        # (navigation and door actions, a completed chore, a task action in a wrong state)
        self._step_reward, self._wrong_reward = (0.0, 0.0) if self.sparse else (REWARD_STEP, REWARD_WRONG)
        self.observation_space = spaces.MultiDiscrete(NVEC, dtype=np.int64)
        self.action_space = spaces.Discrete(len(ACTION_NAMES))
        self._pair = pair_index(int(FREE_CELLS[0]), NORTH)
        self._flags = [0] * N_TASKS
        self._n_done = 0
        self._state = np.zeros(len(NVEC), dtype=np.int64)
        self.last_action: int | None = None
        self._values: np.ndarray | None = None  # cached DP tables of optimal_value()
        self._dist: np.ndarray | None = None
        self._tables: NavigationTables | None = None
        self.metadata = {**type(self).metadata, **household_metadata()}

    # -- state access --------------------------------------------------------------------

    @property
    def cell(self) -> int:
        """The robot's cell index (``y * 20 + x``)."""
        return self._pair >> 2

    @property
    def orientation(self) -> int:
        """The robot's orientation (0 north, 1 east, 2 south, 3 west)."""
        return self._pair & 3

    def get_state(self) -> np.ndarray:
        """The current state as a feature vector (same as the observation; a fresh array)."""
        return self._state.copy()

    def set_state(self, state: Any) -> None:
        """Set the state from a feature vector ``[cell, orientation, *flags]`` (checked: in the
        space, and the cell is free)."""
        values = self._checked(state)
        if BLOCKED[values[0]]:
            raise ValueError(f"invalid state {state!r}: cell {cell_xy(values[0])} is a wall or door")
        self._pair = pair_index(values[0], values[1])
        self._flags = values[2:].tolist()
        self._n_done = sum(self._flags)
        self._state[:] = values

    def _draw_start(self, rng: np.random.Generator) -> None:
        """A uniform free cell and orientation, no chore done."""
        cell = int(FREE_CELLS[rng.integers(len(FREE_CELLS))])
        self.set_state([cell, int(rng.integers(N_ORIENTATIONS))] + [0] * N_TASKS)

    # -- gymnasium API (reset: FeatureVectorEnv's) -----------------------------------------

    def step(self, action):
        """Apply one action; returns ``(obs, reward, terminated, truncated=False, {})``."""
        a = int(action)
        terminated = False
        pair = self._pair
        if a == FORWARD:
            reward = self._step_reward
            nxt = _FORWARD_LIST[pair]
            if nxt != pair and self.np_random.random() >= self.slip:
                self._pair = nxt
                self._state[0] = nxt >> 2
        elif a == TURN_LEFT or a == TURN_RIGHT:
            reward = self._step_reward
            if not _BLOCKED_LIST[pair >> 2] and self.np_random.random() >= self.slip:
                o = ((pair & 3) + (3 if a == TURN_LEFT else 1)) & 3
                self._pair = (pair & ~3) | o
                self._state[1] = o
        elif FIRST_TASK_ACTION <= a < FIRST_DOOR_ACTION:
            i = a - FIRST_TASK_ACTION
            flags = self._flags
            if pair == _SPOT_LIST[i] and not flags[i] and (i != DELIVER or flags[FETCH]):
                flags[i] = 1
                self._state[2 + i] = 1
                self._n_done += 1
                reward = REWARD_TASK
                terminated = self._n_done == N_TASKS
            else:
                reward = self._wrong_reward
        elif FIRST_DOOR_ACTION <= a < len(ACTION_NAMES):
            reward = self._step_reward
            nxt = _DOOR_LIST[a - FIRST_DOOR_ACTION][pair]
            if nxt != pair:
                self._pair = nxt
                self._state[0] = nxt >> 2
        else:
            raise ValueError(f"invalid action {action!r}: must be in 0..{len(ACTION_NAMES) - 1}")
        self.last_action = a
        return self._state.copy(), reward, terminated, False, {}

    def render(self):
        """The picture of the house for ``render_mode``: the text (``"ansi"``), an RGB array
        (``"rgb_array"``), or ``None`` after printing the text (``"human"``); ``None`` with a
        warning when ``render_mode`` is None."""
        return render(self)

    def _render_rgb(self) -> np.ndarray:
        """RGB picture ``uint8[528, 528, 3]`` (see :func:`draw_household`)."""
        return draw_household(self.cell, self.orientation, self._flags)

    def _render_text(self) -> str:
        """Text picture: the map with the robot's arrow and the task letters, plus a status line."""
        out = [list(row) for row in MAP]

        def pos(x: int, y: int) -> tuple[int, int]:
            return HEIGHT - y, x + 1

        for i, (letter, (x, y), o, _) in enumerate(TASK_SPOTS):
            dx, dy = _DELTAS[o]
            r, c = pos(x + dx, y + dy)
            if self._flags[i]:
                out[r][c] = utils.colorize(letter.lower(), "green")
            else:
                out[r][c] = utils.colorize(letter, "blue", bold=True)
        x, y = cell_xy(self.cell)
        r, c = pos(x, y)
        out[r][c] = utils.colorize(ARROWS[self.orientation], "yellow", highlight=True)

        done = [flag for flag, value in zip(TASK_FLAGS, self._flags) if value]
        status = (
            f"robot ({x}, {y}) facing {ORIENTATION_NAMES[self.orientation]} in the "
            f"{REGION_NAMES[REGION[self.cell]].replace('_', ' ')} | done {len(done)}/{N_TASKS}: "
            f"{', '.join(done) if done else '-'}"
        )
        last = None if self.last_action is None else ACTION_NAMES[self.last_action]
        return text_picture(out, status, last)

    # -- exact model (factored) ----------------------------------------------------------

    def transition_distribution(self, state: Any, action: int) -> list[tuple[float, tuple[int, ...], float, bool]]:
        """The exact distribution of one step from ``state`` (independent of the current state).

        :return: ``[(probability, next_state, reward, terminated), ...]`` with distinct next
            states (tuples of the twelve feature values) and positive probabilities summing to 1
        """
        s = tuple(int(v) for v in np.asarray(state, dtype=np.int64).reshape(-1))
        if len(s) != len(NVEC) or not self.observation_space.contains(np.array(s, dtype=np.int64)):
            raise ValueError(f"invalid state {state!r}: must lie in {self.observation_space}")
        a = int(action)
        if not 0 <= a < len(ACTION_NAMES):
            raise ValueError(f"invalid action {action!r}: must be in 0..{len(ACTION_NAMES) - 1}")
        pair = pair_index(s[0], s[1])
        flags = s[2:]
        if a in NAVIGATION_ACTIONS:
            tables = self.navigation_tables()
            j = NAVIGATION_ACTIONS.index(a)
            nxt, p = int(tables.next_pair[j, pair]), float(tables.success[j, pair])
            moved = (nxt >> 2, nxt & 3, *flags)
            step = self._step_reward
            if p >= 1.0:
                return [(1.0, moved, step, False)]
            if p <= 0.0:
                return [(1.0, s, step, False)]
            return [(p, moved, step, False), (1.0 - p, s, step, False)]
        i = a - FIRST_TASK_ACTION
        if pair == SPOT_PAIRS[i] and flags[i] == 0 and (i != DELIVER or flags[FETCH] == 1):
            new_flags = list(flags)
            new_flags[i] = 1
            return [(1.0, (s[0], s[1], *new_flags), REWARD_TASK, all(new_flags))]
        return [(1.0, s, self._wrong_reward, False)]

    def navigation_tables(self) -> NavigationTables:
        """The :class:`NavigationTables` of this environment's slip probability (cached)."""
        if self._tables is None:
            self._tables = navigation_tables(self.slip)
        return self._tables

    def optimal_value(self, state: Any) -> float:
        """The exact optimal expected (undiscounted, untruncated) return from ``state``.

        Flags never change while navigating and a failed move leaves the state unchanged, so
        the optimal policy completes the remaining tasks in some order, walking each leg along a
        least-expected-cost path (:func:`spot_distances`); the best order, respecting
        fetch-before-deliver, is found by a DP over flag subsets x current task spot.
        """
        s = np.asarray(state, dtype=np.int64).reshape(-1)
        if s.shape != (len(NVEC),) or not self.observation_space.contains(s) or BLOCKED[s[0]]:
            raise ValueError(f"invalid state {state!r}")
        mask = int(sum(int(v) << i for i, v in enumerate(s[2:])))
        if self.sparse:  # no step costs: every chore left can be done, each paying REWARD_TASK
            return REWARD_TASK * (N_TASKS - bin(mask).count("1"))
        dist, w = self._optimal_tables()
        if mask == (1 << N_TASKS) - 1:
            return 0.0
        pair = pair_index(s[0], s[1])
        return float(
            max(REWARD_TASK - dist[t, pair] + w[mask | (1 << t), t] for t in range(N_TASKS) if _eligible(mask, t))
        )

    def optimal_start_values(self) -> np.ndarray:
        """``float64[344 * 4]``: :meth:`optimal_value` of every start state (free cell-major,
        orientation-minor, all flags 0)."""
        pairs = (FREE_CELLS[:, None] * N_ORIENTATIONS + np.arange(N_ORIENTATIONS)[None, :]).reshape(-1)
        if self.sparse:
            return np.full(len(pairs), REWARD_TASK * N_TASKS)
        dist, w = self._optimal_tables()
        first = [t for t in range(N_TASKS) if _eligible(0, t)]
        return np.max([REWARD_TASK - dist[t, pairs] + w[1 << t, t] for t in first], axis=0)

    def optimal_mean_return(self) -> float:
        """The exact optimal expected return from the start distribution.

        The mean of :meth:`optimal_value` over the 1376 equally likely start states (free cell,
        orientation, no flag set), i.e. ``400 -`` the least expected number of navigation and
        door steps to do all ten tasks. It ignores the 1000-step cap, which the optimal policy
        exceeds with negligible probability. With ``sparse=True`` nothing but the chores pays,
        so it is 400: every policy that does all ten within the cap is optimal.
        """
        return float(self.optimal_start_values().mean())

    def _optimal_tables(self) -> tuple[np.ndarray, np.ndarray]:
        if self._values is None or self._dist is None:
            self._dist = spot_distances(self.slip)
            self._values = _spot_values(self._dist)
        return self._dist, self._values


def household_dbn() -> dict[str, dict[str, list[str]]]:
    """The true DBN: for each action name, feature -> the features its next value depends on."""
    own = {f: [f] for f in FEATURES}
    dbn = {
        "forward": {**own, "cell": ["cell", "orientation"]},
        "turn_left": dict(own),
        "turn_right": dict(own),
    }
    for i, (action, flag) in enumerate(zip(TASK_ACTION_NAMES, TASK_FLAGS)):
        parents = ["cell", "orientation", flag] + (["mail_fetched"] if i == DELIVER else [])
        dbn[action] = {**own, flag: parents}
    for action in DOOR_ACTION_NAMES:
        dbn[action] = {**own, "cell": ["cell", "orientation"]}
    return {a: {f: list(p) for f, p in dbn[a].items()} for a in ACTION_NAMES}


def household_hierarchy() -> Hierarchy:
    """The Multi-CSRL hierarchy (paper, Fig. 2): the root selects among the four rooms and the
    four GoTo(room) tasks; each room selects among its chores; all share the navigate fragment."""
    from sb3_csrl.hierarchy import Fragment, Hierarchy, Task

    nodes: list[Task | Fragment] = [
        Fragment("navigate", features=["cell", "orientation"], actions=["forward", "turn_left", "turn_right"])
    ]
    for i, (name, action, flag) in enumerate(zip(TASK_NODE_NAMES, TASK_ACTION_NAMES, TASK_FLAGS)):
        if i == DELIVER:
            nodes.append(
                Task(
                    name,
                    features=["cell", "orientation", "mail_fetched", flag],
                    actions=[action],
                    input={"mail_fetched": 1, flag: 0},
                    goal={flag: 1},
                    children=["navigate"],
                )
            )
        else:
            nodes.append(
                Task(
                    name,
                    features=["cell", "orientation", flag],
                    actions=[action],
                    input={flag: 0},
                    goal={flag: 1},
                    children=["navigate"],
                )
            )
    for room in ROOMS:
        tasks = [i for i in range(N_TASKS) if TASK_ROOMS[i] == room]
        flags = [TASK_FLAGS[i] for i in tasks]
        nodes.append(
            Task(
                room,
                features=["cell", "orientation", *flags],
                actions=[],
                input={"cell": list(ROOM_CELLS[room]), "any": [{f: 0} for f in flags]},
                goal={f: 1 for f in flags},
                children=[TASK_NODE_NAMES[i] for i in tasks],
            )
        )
    for room in ROOMS:
        nodes.append(
            Task(
                f"goto_{room}",
                features=["cell", "orientation"],
                actions=list(DOOR_ACTION_NAMES),
                input={"not": {"cell": list(ROOM_CELLS[room])}},
                goal={"cell": list(ROOM_CELLS[room])},
                children=["navigate"],
            )
        )
    return Hierarchy(
        features=FEATURES,
        actions=ACTION_NAMES,
        nodes=nodes,
        root=[*ROOMS, *(f"goto_{room}" for room in ROOMS)],
        r_max=REWARD_TASK,
        goal={flag: 1 for flag in TASK_FLAGS},
    )


def fixed_room_order(state: dict[str, int]) -> str | None:
    """Multi-FRMAX's task order (paper, Fig. 8): the rooms in the order living room, kitchen,
    bedroom, yard; a robot inside a room with chores left finishes that room first.

    ``state`` maps feature names to values; the result is a root child of
    :func:`household_hierarchy` (a room, or ``goto_<room>`` from elsewhere), ``None`` when
    every chore is done. Use as ``FactoredRMAX(env, task_selection="fixed_order",
    composite_planning="flat", task_order=fixed_room_order)``.
    """
    left = [room for room in ROOMS if any(state[TASK_FLAGS[i]] == 0 for i in range(N_TASKS) if TASK_ROOMS[i] == room)]
    if not left:
        return None
    region = int(REGION[state["cell"]])
    here = ROOMS[region] if region < len(ROOMS) else None
    if here in left:
        return here
    return f"goto_{left[0]}"


def household_metadata() -> dict[str, Any]:
    """What a :class:`HouseholdEnv` carries in its ``metadata`` for sb3_csrl, under the keys of
    :mod:`sb3_csrl.wrappers`: the Multi-CSRL hierarchy, the true DBN and the MAXQ hierarchy's
    function (:func:`maxq_hierarchy`, which says why there is none). ``slip`` and ``sparse``
    change none of them."""
    from sb3_csrl.wrappers import carried_metadata

    return carried_metadata(household_hierarchy(), dbn=household_dbn(), maxq_hierarchy=maxq_hierarchy)


def make_household(**kwargs: Any) -> gym.Env:
    """The registered entry point: :class:`HouseholdEnv` in a :class:`~sb3_csrl.HierarchyWrapper`
    of the hierarchy it carries (:func:`household_metadata`)."""
    from sb3_csrl.wrappers import HierarchyWrapper

    return HierarchyWrapper(HouseholdEnv(**kwargs))


MAXQ_CANNOT_EXPRESS = (
    "MAXQ cannot express the household's indoor navigation: it is a fragment with no terminating "
    "states (where a room's navigation should end is not known beforehand; the paper, 'Household "
    "robot'), and every MAXQ subtask needs terminal states. R-MAXQ cannot run on CSRL/Household-v0; "
    "use CSRL (Multi-CSRL) instead"
)


def maxq_hierarchy() -> MaxQHierarchy:
    """Always raises :class:`~sb3_csrl.hierarchy.HierarchyError`: MAXQ cannot express this domain."""
    from sb3_csrl.hierarchy import HierarchyError

    raise HierarchyError(MAXQ_CANNOT_EXPRESS)
