"""Rendering shared by the bundled environments: render-mode handling and small numpy drawing helpers.

Every environment of :mod:`csrl_envs` supports the render modes :data:`RENDER_MODES`:

- ``"ansi"``: :meth:`render` returns the text picture (the environment's ``_render_text()``);
- ``"rgb_array"``: :meth:`render` returns an RGB picture, a ``uint8`` array ``(H, W, 3)``
  (the environment's ``_render_rgb()``), drawn with numpy only;
- ``"human"``: :meth:`render` prints the text picture to stdout and returns ``None`` (no window).

The drawing helpers work in pixel coordinates (row, column from the top left corner; bounds
half-open) on ``uint8[H, W, 3]`` images, clipping at the image border. :class:`Grid` maps the
cells ``(x, y)`` of a grid world (``x`` east, ``y`` north) to pixel boxes.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np

#: The render modes of every bundled environment, in ``metadata["render_modes"]`` order.
RENDER_MODES = ("ansi", "rgb_array", "human")

Color = tuple[int, int, int]

#: Colours shared by the pictures (RGB).
FLOOR: Color = (246, 244, 236)
GRID_LINE: Color = (214, 211, 200)
WALL: Color = (52, 54, 64)
OUTLINE: Color = (30, 30, 30)
ROBOT: Color = (250, 200, 20)  # the ansi robot is yellow ...
ROBOT_HOLDING: Color = (60, 190, 60)  # ... and green while holding something
DESTINATION: Color = (220, 0, 200)  # the ansi destination is magenta
PENDING: Color = (40, 90, 225)  # the ansi pending task / waiting object is blue
DONE: Color = (40, 165, 70)  # the ansi done task is green
#: Eight distinct saturated colours for objects (object ``j`` gets ``OBJECT_COLORS[j]``).
OBJECT_COLORS: tuple[Color, ...] = (
    (30, 80, 230),  # blue
    (215, 35, 35),  # red
    (0, 135, 60),  # green
    (255, 135, 0),  # orange
    (125, 50, 200),  # purple
    (0, 165, 175),  # teal
    (135, 80, 25),  # brown
    (25, 25, 25),  # black
)


# -- render modes ----------------------------------------------------------------------------


def check_render_mode(render_mode: Any, modes: Sequence[str] = RENDER_MODES) -> str | None:
    """``render_mode`` if it is ``None`` or one of ``modes``, else a ``ValueError`` naming the allowed modes."""
    if render_mode is not None and render_mode not in modes:
        raise ValueError(f"render_mode must be one of {list(modes)} or None, got {render_mode!r}")
    return render_mode


def _warn_no_render_mode(env: gym.Env) -> None:
    gym.logger.warn(
        "You are calling render method without specifying any render mode. "
        f'You can specify the render_mode at initialization, e.g. {type(env).__name__}(render_mode="rgb_array")'
    )


def ansi_render(env: gym.Env) -> str | None:
    """``env._render_text()``, or ``None`` with gymnasium's warning when no render mode was set."""
    if env.render_mode is None:
        _warn_no_render_mode(env)
        return None
    return env._render_text()


def render(env: gym.Env) -> str | np.ndarray | None:
    """:meth:`render` of a bundled environment, by ``env.render_mode``.

    ``"ansi"``: ``env._render_text()``; ``"rgb_array"``: ``env._render_rgb()``; ``"human"``: prints
    ``env._render_text()`` to stdout and returns ``None``; ``None``: gymnasium's warning and ``None``.
    """
    mode = env.render_mode
    if mode is None:
        _warn_no_render_mode(env)
        return None
    if mode == "ansi":
        return env._render_text()
    if mode == "rgb_array":
        return env._render_rgb()
    if mode == "human":
        print(env._render_text(), end="", flush=True)
        return None
    check_render_mode(mode)  # render_mode was changed after construction: the same clear error
    raise AssertionError("unreachable")  # pragma: no cover


def text_picture(rows: Sequence[Sequence[str]], status: str, last_action: str | None = None) -> str:
    """The ``"ansi"`` picture: the map's ``rows`` of (coloured) characters, then one status line
    that ends in ``| last action: ...`` once an action was taken (gymnasium's taxi layout)."""
    if last_action is not None:
        status += f" | last action: {last_action}"
    return "".join("".join(row) + "\n" for row in rows) + status + "\n"


# -- drawing ---------------------------------------------------------------------------------


def canvas(height: int, width: int, color: Color = FLOOR) -> np.ndarray:
    """A new ``uint8[height, width, 3]`` image filled with ``color``."""
    img = np.empty((height, width, 3), dtype=np.uint8)
    img[:] = color
    return img


def blend(color: Color, other: Color, t: float) -> Color:
    """The colour ``t`` of the way from ``color`` to ``other`` (``t`` in 0..1)."""
    return tuple(_round(a + (b - a) * t) for a, b in zip(color, other))  # type: ignore[return-value]


def _round(v: float) -> int:
    """The nearest pixel edge (halves round up, so touching boxes neither overlap nor leave gaps)."""
    return math.floor(v + 0.5)


def fill_rect(img: np.ndarray, top: float, left: float, bottom: float, right: float, color: Color) -> None:
    """Fill the pixels of rows ``top..bottom-1`` and columns ``left..right-1`` (clipped)."""
    h, w = img.shape[:2]
    t, l = max(_round(top), 0), max(_round(left), 0)
    b, r = min(_round(bottom), h), min(_round(right), w)
    if t < b and l < r:
        img[t:b, l:r] = color


def outline_rect(
    img: np.ndarray, top: float, left: float, bottom: float, right: float, color: Color, thickness: int = 2
) -> None:
    """Draw the frame of a rectangle, ``thickness`` pixels wide, inside its bounds."""
    k = thickness
    fill_rect(img, top, left, top + k, right, color)
    fill_rect(img, bottom - k, left, bottom, right, color)
    fill_rect(img, top, left, bottom, left + k, color)
    fill_rect(img, top, right - k, bottom, right, color)


def _window(img: np.ndarray, top: float, left: float, bottom: float, right: float):
    """Clipped integer bounds and the pixel-centre coordinates of a box (``None`` if empty)."""
    h, w = img.shape[:2]
    t, l = max(math.floor(top), 0), max(math.floor(left), 0)
    b, r = min(math.ceil(bottom), h), min(math.ceil(right), w)
    if t >= b or l >= r:
        return None
    rows = np.arange(t, b, dtype=np.float64)[:, None] + 0.5
    cols = np.arange(l, r, dtype=np.float64)[None, :] + 0.5
    return t, l, b, r, rows, cols


def fill_disc(img: np.ndarray, cy: float, cx: float, radius: float, color: Color) -> None:
    """Fill the disc of centre ``(cy, cx)`` (pixel row, column) and ``radius`` pixels."""
    win = _window(img, cy - radius, cx - radius, cy + radius, cx + radius)
    if win is None:
        return
    t, l, b, r, rows, cols = win
    mask = (rows - cy) ** 2 + (cols - cx) ** 2 <= radius * radius
    img[t:b, l:r][mask] = color


def fill_polygon(img: np.ndarray, points: Sequence[tuple[float, float]], color: Color) -> None:
    """Fill a convex polygon given by its corners ``(row, column)`` in order (either direction)."""
    ys = [p[0] for p in points]
    xs = [p[1] for p in points]
    win = _window(img, min(ys), min(xs), max(ys), max(xs))
    if win is None:
        return
    t, l, b, r, rows, cols = win
    positive = np.ones((b - t, r - l), dtype=bool)
    negative = np.ones((b - t, r - l), dtype=bool)
    for (y0, x0), (y1, x1) in zip(points, [*points[1:], points[0]]):
        cross = (x1 - x0) * (rows - y0) - (y1 - y0) * (cols - x0)
        positive &= cross >= 0
        negative &= cross <= 0
    img[t:b, l:r][positive | negative] = color


def draw_line(
    img: np.ndarray, p0: tuple[float, float], p1: tuple[float, float], color: Color, thickness: float = 2.0
) -> None:
    """Draw a straight line from ``p0`` to ``p1`` (``(row, column)``), ``thickness`` pixels wide."""
    (y0, x0), (y1, x1) = p0, p1
    length = math.hypot(y1 - y0, x1 - x0)
    if length == 0:
        fill_disc(img, y0, x0, thickness / 2, color)
        return
    ny, nx = -(x1 - x0) / length * thickness / 2, (y1 - y0) / length * thickness / 2
    fill_polygon(img, [(y0 + ny, x0 + nx), (y1 + ny, x1 + nx), (y1 - ny, x1 - nx), (y0 - ny, x0 - nx)], color)


class Grid:
    """Pixel geometry of a grid world: cell ``(x, y)``, ``x`` east and ``y`` north, as a square box.

    The cells ``x = x_min .. x_min + width - 1`` and ``y = y_min .. y_min + height - 1`` are drawn
    ``cell`` pixels wide, north at the top, inside a margin of ``pad`` pixels (where the outer
    border walls go); ``extra_bottom`` pixels are added below (e.g. for a status strip).
    """

    def __init__(self, width: int, height: int, cell: int, pad: int = 0, x_min: int = 0, y_min: int = 0,
                 extra_bottom: int = 0):  # fmt: skip
        self.width, self.height, self.cell, self.pad = width, height, cell, pad
        self.x_min, self.y_min, self.extra_bottom = x_min, y_min, extra_bottom

    @property
    def shape(self) -> tuple[int, int, int]:
        """The image shape ``(H, W, 3)``."""
        return (2 * self.pad + self.height * self.cell + self.extra_bottom, 2 * self.pad + self.width * self.cell, 3)

    def canvas(self, color: Color = FLOOR) -> np.ndarray:
        """A new image of :attr:`shape` filled with ``color``."""
        return canvas(self.shape[0], self.shape[1], color)

    def box(self, x: int, y: int, inset: float = 0) -> tuple[float, float, float, float]:
        """``(top, left, bottom, right)`` pixel bounds of cell ``(x, y)``, shrunk by ``inset`` on each side."""
        top = self.pad + (self.y_min + self.height - 1 - y) * self.cell
        left = self.pad + (x - self.x_min) * self.cell
        return top + inset, left + inset, top + self.cell - inset, left + self.cell - inset

    def centre(self, x: int, y: int) -> tuple[float, float]:
        """``(row, column)`` pixel centre of cell ``(x, y)``."""
        top, left, _, _ = self.box(x, y)
        return top + self.cell / 2, left + self.cell / 2

    def fill_cell(self, img: np.ndarray, x: int, y: int, color: Color, inset: float = 0) -> None:
        """Fill cell ``(x, y)`` (shrunk by ``inset`` pixels on each side)."""
        fill_rect(img, *self.box(x, y, inset), color)

    def outline_cell(self, img: np.ndarray, x: int, y: int, color: Color, thickness: int = 2, inset: float = 0) -> None:
        """Frame cell ``(x, y)``, ``thickness`` pixels wide, ``inset`` pixels inside its edge."""
        outline_rect(img, *self.box(x, y, inset), color, thickness)

    def disc(self, img: np.ndarray, x: int, y: int, radius: float, color: Color,
             offset: tuple[float, float] = (0.0, 0.0)) -> None:  # fmt: skip
        """A disc of ``radius`` pixels at the centre of cell ``(x, y)`` (moved by ``offset`` = (row, column) pixels)."""
        cy, cx = self.centre(x, y)
        fill_disc(img, cy + offset[0], cx + offset[1], radius, color)

    def square(self, img: np.ndarray, x: int, y: int, half: float, color: Color,
               offset: tuple[float, float] = (0.0, 0.0), thickness: int | None = None) -> None:  # fmt: skip
        """A square ``2 * half`` pixels wide centred in cell ``(x, y)`` (moved by ``offset``): filled,
        or only its frame when ``thickness`` is given."""
        cy, cx = self.centre(x, y)
        cy, cx = cy + offset[0], cx + offset[1]
        bounds = (cy - half, cx - half, cy + half, cx + half)
        if thickness is None:
            fill_rect(img, *bounds, color)
        else:
            outline_rect(img, *bounds, color, thickness)

    def grid_lines(self, img: np.ndarray, color: Color = GRID_LINE) -> None:
        """One-pixel lines between the cells (over the whole grid area)."""
        top, left = self.pad, self.pad
        bottom, right = top + self.height * self.cell, left + self.width * self.cell
        for k in range(1, self.width):
            fill_rect(img, top, left + k * self.cell, bottom, left + k * self.cell + 1, color)
        for k in range(1, self.height):
            fill_rect(img, top + k * self.cell, left, top + k * self.cell + 1, right, color)

    def wall_east(self, img: np.ndarray, x: int, y: int, color: Color = WALL, thickness: int = 4) -> None:
        """The wall segment on the east edge of cell ``(x, y)`` (between ``(x, y)`` and ``(x + 1, y)``),
        centred on the edge and lengthened by half its thickness at both ends so segments join."""
        top, _, bottom, right = self.box(x, y)
        h = thickness / 2
        fill_rect(img, top - h, right - h, bottom + h, right + h, color)

    def wall_north(self, img: np.ndarray, x: int, y: int, color: Color = WALL, thickness: int = 4) -> None:
        """The wall segment on the north edge of cell ``(x, y)`` (between ``(x, y)`` and ``(x, y + 1)``)."""
        top, left, _, right = self.box(x, y)
        h = thickness / 2
        fill_rect(img, top - h, left - h, top + h, right + h, color)

    def border(self, img: np.ndarray, color: Color = WALL, thickness: int | None = None) -> None:
        """The outer border around the grid, in the ``pad`` margin (``thickness`` defaults to ``pad``)."""
        k = self.pad if thickness is None else thickness
        top, left = self.pad - k, self.pad - k
        bottom = self.pad + self.height * self.cell + k
        right = self.pad + self.width * self.cell + k
        outline_rect(img, top, left, bottom, right, color, k)


def draw_robot(
    img: np.ndarray, grid: Grid, x: int, y: int, color: Color = ROBOT, facing: tuple[int, int] | None = None,
    radius: float = 0.42,
) -> None:
    """The robot: a disc with a dark rim in cell ``(x, y)``, ``radius`` cells wide; with ``facing =
    (dx, dy)`` (a unit grid direction, ``dy`` north) a dark arrowhead points to the side it faces."""
    radius = radius * grid.cell
    grid.disc(img, x, y, radius, OUTLINE)
    grid.disc(img, x, y, radius - max(1.5, grid.cell / 16), color)
    if facing is not None:
        cy, cx = grid.centre(x, y)
        fy, fx = -facing[1], facing[0]  # image rows grow southwards
        sy, sx = fx, -fy
        tip = (cy + fy * radius * 0.92, cx + fx * radius * 0.92)
        back = (cy - fy * radius * 0.25, cx - fx * radius * 0.25)
        side = radius * 0.6
        fill_polygon(
            img, [tip, (back[0] + sy * side, back[1] + sx * side), (back[0] - sy * side, back[1] - sx * side)], OUTLINE
        )

