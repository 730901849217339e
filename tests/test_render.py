"""What the bundled environments' pictures show ("rgb_array" against the "ansi" map) and the
SB3 and gymnasium wrappers that use them; every env's render modes and ``check_env`` are in the
shared env test (``test_envs.py``)."""

from __future__ import annotations


import gymnasium as gym
import numpy as np
import pytest

import sb3_csrl  # noqa: F401  (imported first, as users do: it registers the environments)
from csrl_envs import HouseholdEnv, PickupPlaceEnv, PickupPlaceNEnv
from csrl_envs import household as hh
from csrl_envs import pickup_place as pp
from csrl_envs.render import DESTINATION, DONE, OBJECT_COLORS, OUTLINE, PENDING, ROBOT, ROBOT_HOLDING, WALL


def make(name: str, render_mode: str | None):
    """One of the bundled envs, made directly (the shared env test, ``test_envs.py``, runs the
    checks every env must pass; these are what the pictures show)."""
    if name == "PickupPlace":
        return PickupPlaceEnv(render_mode=render_mode)
    if name == "PickupPlaceN":
        return PickupPlaceNEnv(n_objects=3, render_mode=render_mode)
    return HouseholdEnv(render_mode=render_mode, slip=0.0)


HOUSEHOLD_STATE = [10 * 20 + 4, 1] + [0] * 10
ENV_SHAPES = {"CSRL/PickupPlace-v0": (328, 328, 3), "CSRL/Household-v0": (528, 528, 3)}


def pp_centre(x: int, y: int) -> tuple[int, int]:
    """Pixel (row, column) of the centre of pickup-and-place cell (x, y)."""
    c, pad = pp.CELL_PIXELS, pp.BORDER_PIXELS
    return pad + (9 - y) * c + c // 2, pad + x * c + c // 2


def px(frame: np.ndarray, rc: tuple[int, int]) -> tuple[int, ...]:
    return tuple(int(v) for v in frame[rc])


def colors_in(frame: np.ndarray) -> set[tuple[int, ...]]:
    """The set of colours of a picture."""
    packed = np.unique(frame.reshape(-1, 3).astype(np.int32) @ np.array([1 << 16, 1 << 8, 1], dtype=np.int32))
    return {(int(v) >> 16, (int(v) >> 8) & 255, int(v) & 255) for v in packed}


# -- what the pickup-and-place pictures show --------------------------------------------


def test_pickup_place_walls_match_the_ansi_map():
    """Between two cells of a row there is a wall bar exactly where the ansi map has ``|``."""
    env = make("PickupPlace", "rgb_array")
    env.reset(seed=0, options={"state": [0, 0, 0, 1]})
    frame = env.render()
    walls = 0
    for row in range(1, 11):
        y = 10 - row
        for x in range(9):
            r, c = pp_centre(x, y)
            edge = (r + 8, c + pp.CELL_PIXELS // 2)  # off the centre line: clear of the markers
            is_wall = px(frame, edge) == WALL
            assert is_wall == (pp.MAP[row][2 + 2 * x] == "|"), (x, y)
            walls += is_wall
    assert walls == 24
    # the outer border is a wall all round
    assert px(frame, (1, 1)) == WALL and px(frame, (frame.shape[0] - 2, frame.shape[1] - 2)) == WALL


def test_pickup_place_landmarks_have_distinct_colours():
    env = make("PickupPlace", "rgb_array")
    env.reset(seed=0, options={"state": [cell_of(4, 4), 0, 0, 1]})
    frame = env.render()
    landmarks, floors = [], set()
    for row in range(1, 11):
        for x in range(10):
            letter = pp.MAP[row][1 + 2 * x]
            r, c = pp_centre(x, 10 - row)
            corner = px(frame, (r - 10, c - 10))  # inside the cell, clear of the frame and markers
            if letter == " ":
                floors.add(corner)
            else:
                landmarks.append(corner)
    assert len(floors) == 1
    assert len(landmarks) == len(set(landmarks) - floors) == 8


def cell_of(x: int, y: int) -> int:
    return y * 10 + x


def test_pickup_place_robot_object_destination():
    env = make("PickupPlace", "rgb_array")
    blue = OBJECT_COLORS[0]
    # robot on an empty cell, object waiting at G (5, 9), destination B (4, 0)
    env.reset(seed=0, options={"state": [cell_of(4, 4), 2, 0, 3]})
    frame = env.render()
    assert px(frame, pp_centre(4, 4)) == ROBOT
    assert px(frame, pp_centre(5, 9)) == blue  # the object's square at its landmark
    r, c = pp_centre(4, 0)
    assert px(frame, (r - 13, c)) == DESTINATION  # the destination's frame
    assert px(frame, (r - 7, c)) == blue  # and the hollow square of the object that goes there
    assert px(frame, (r, c)) != blue
    # held: the object is a disc on the (green) robot and no longer at its landmark
    env.set_state([cell_of(4, 4), 2, 1, 3])
    held = env.render()
    r, c = pp_centre(4, 4)
    assert px(held, (r, c)) == blue
    assert px(held, (r, c + 9)) == ROBOT_HOLDING
    assert px(held, pp_centre(5, 9)) != blue
    assert not (held[: pp_centre(0, 5)[0] - 16] == blue).all(axis=-1).any()  # nothing blue in the north half


def test_pickup_place_n_objects_colours_and_delivered_ones_are_left_off():
    env = make("PickupPlaceN", "rgb_array")
    # objects: 1 waiting at R -> G, 2 held (from Y) -> B, 3 waiting at R -> C
    env.reset(seed=0, options={"state": [cell_of(4, 4), 1, 0, 2, 0, 1, 3, 1, 0, 6]})
    frame = env.render()
    map_area = frame[: 2 * pp.BORDER_PIXELS + 10 * pp.CELL_PIXELS]
    for color in OBJECT_COLORS[:3]:
        assert color in colors_in(map_area)
    for color in OBJECT_COLORS[3:]:
        assert color not in colors_in(frame)
    # the two objects waiting at R are drawn in different places of the cell
    r_cell = frame[slice(*np.add(pp_centre(0, 9)[0], (-16, 16))), slice(*np.add(pp_centre(0, 9)[1], (-16, 16)))]
    assert OBJECT_COLORS[0] in colors_in(r_cell) and OBJECT_COLORS[2] in colors_in(r_cell)
    # the robot holds object 2: green, with object 2's colour on it
    r, c = pp_centre(4, 4)
    robot_cell = frame[r - 16 : r + 16, c - 16 : c + 16]
    assert ROBOT_HOLDING in colors_in(robot_cell) and OBJECT_COLORS[1] in colors_in(robot_cell)
    # deliver object 2: its colour leaves the map, and its destination B is no longer framed
    env.set_state([cell_of(4, 4), 1, 0, 2, 0, 2, 3, 1, 0, 6])
    delivered = env.render()
    map_area = delivered[: 2 * pp.BORDER_PIXELS + 10 * pp.CELL_PIXELS]
    assert OBJECT_COLORS[1] not in colors_in(map_area)
    assert ROBOT in colors_in(map_area) and ROBOT_HOLDING not in colors_in(map_area)
    r, c = pp_centre(4, 0)
    assert px(delivered, (r - 13, c)) != DESTINATION
    assert px(frame, (r - 13, c)) == DESTINATION
    # the status strip differs (object 2: held -> delivered)
    strip = slice(2 * pp.BORDER_PIXELS + 10 * pp.CELL_PIXELS, None)
    assert not np.array_equal(frame[strip], delivered[strip])


# -- what the household picture shows ----------------------------------------------------


def hh_centre(row: int, col: int) -> tuple[int, int]:
    """Pixel centre of the cell at (row, column) of the ansi map (which includes the border)."""
    c = hh.CELL_PIXELS
    return row * c + c // 2, col * c + c // 2


def test_household_picture_matches_the_ansi_map():
    env = make("Household", "rgb_array")
    env.reset(seed=0, options={"state": HOUSEHOLD_STATE})
    frame = env.render()
    x, y = hh.cell_xy(env.cell)
    robot_rc = (20 - y, x + 1)
    tints = set()
    for row, line in enumerate(hh.MAP):
        for col, char in enumerate(line):
            centre = px(frame, hh_centre(row, col))
            if (row, col) == robot_rc:
                continue
            if char == "#":
                assert centre == WALL, (row, col)
            elif char == "=":
                assert centre == hh.DOOR_PANEL, (row, col)
            elif char == ".":
                region = hh.REGION[hh.cell_index(col - 1, 20 - row)]
                assert centre == hh.REGION_COLORS[region], (row, col)
                tints.add(centre)
            else:  # a task object's letter: pending
                assert centre == PENDING, (row, col, char)
    assert len(tints) == 5  # four rooms and the corridor, each its own tint
    assert len({hh.DOOR_PANEL, WALL, PENDING, DONE, *tints}) == 9


def test_household_done_chores_turn_green():
    env = make("Household", "rgb_array")
    flags = [1, 0, 0, 0, 0, 0, 0, 0, 1, 0]  # tv off, mail fetched
    env.reset(seed=0, options={"state": [10 * 20 + 4, 0, *flags]})
    frame = env.render()
    for i, (_, (x, y), o, _) in enumerate(hh.TASK_SPOTS):
        dx, dy = hh._DELTAS[o]
        centre = px(frame, hh_centre(20 - (y + dy), x + dx + 1))
        assert centre == (DONE if flags[i] else PENDING), hh.TASK_FLAGS[i]


@pytest.mark.parametrize("orientation", range(4))
def test_household_robot_shows_its_orientation(orientation):
    env = make("Household", "rgb_array")
    x, y = 4, 10
    env.reset(seed=0, options={"state": [y * 20 + x, orientation] + [0] * 10})
    frame = env.render()
    r, c = hh_centre(20 - y, x + 1)
    dx, dy = [(0, 1), (1, 0), (0, -1), (-1, 0)][orientation]
    ahead = (r - 6 * dy, c + 6 * dx)  # rows grow southwards
    behind = (r + 6 * dy, c - 6 * dx)
    assert px(frame, ahead) == OUTLINE  # the arrowhead points where the robot faces
    assert px(frame, behind) == ROBOT
    others = []
    for o in range(4):
        env.set_state([y * 20 + x, o] + [0] * 10)
        others.append(env.render())
    assert all(not np.array_equal(a, b) for i, a in enumerate(others) for b in others[i + 1 :])


# -- Stable-Baselines3 and gymnasium wrappers --------------------------------------------


def test_make_vec_env_from_the_id():
    from stable_baselines3.common.env_util import make_vec_env

    venv = make_vec_env("CSRL/PickupPlace-v0", n_envs=2)
    assert venv.render_mode == "rgb_array"  # SB3 asked for it and the env accepted
    venv.reset()
    images = venv.get_images()
    assert len(images) == 2 and all(img.shape == (328, 328, 3) and img.dtype == np.uint8 for img in images)
    venv.close()


def test_dqn_from_the_id():
    from stable_baselines3 import DQN

    model = DQN("MlpPolicy", "CSRL/PickupPlace-v0")
    assert model.get_env().render_mode == "rgb_array"
    model.get_env().close()


@pytest.mark.parametrize("env_id", ["CSRL/PickupPlace-v0", "CSRL/Household-v0"])
def test_record_video_writes_an_mp4(env_id, tmp_path):
    moviepy = pytest.importorskip("moviepy")
    folder = tmp_path / "videos"
    env = gym.make(env_id, render_mode="rgb_array", max_episode_steps=5)
    height, width, _ = ENV_SHAPES[env_id]
    env = gym.wrappers.RecordVideo(env, str(folder), episode_trigger=lambda episode: episode == 0, disable_logger=True)
    env.reset(seed=0)
    env.action_space.seed(0)
    truncated = terminated = False
    steps = 0
    while not (terminated or truncated):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        steps += 1
    assert steps <= 5
    env.close()
    videos = list(folder.glob("*.mp4"))
    assert len(videos) == 1 and videos[0].stat().st_size > 0
    clip = moviepy.VideoFileClip(str(videos[0]))
    try:
        assert tuple(clip.size) == (width, height)
        assert clip.duration == pytest.approx((steps + 1) / 4, abs=0.3)  # reset + steps frames at render_fps 4
    finally:
        clip.close()
