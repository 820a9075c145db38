"""Top-down rendering of a scenario with pygame-ce (imported lazily, on the first frame).

:class:`Renderer` draws, in world coordinates mapped onto the scenario's ``view`` window:
the obstacle (if any), the goals, each agent's collision set (the collision polygon translated
to the agent: the positions where another agent would collide with it), short trails, velocity
arrows and the agents themselves (red while in a collision).

Later layers (the shield wrapper, a notebook) add their own drawings in two ways:

* :meth:`Renderer.set_overlay` replaces a static overlay: translucent polygons given by their
  world-coordinate vertices ``(k, 2)`` and an RGBA colour, and agent pairs ``(i, j)`` to
  highlight with a line and rings::

      env.renderer.set_overlay(
          polygons=[(rbpoa.vertices + p_i, (255, 160, 0, 90))],
          highlighted_pairs=[(0, 1)],
      )

* :attr:`Renderer.overlays` is a list of callables ``overlay(canvas: Canvas) -> None`` called
  on every frame after the scene and the static overlay; :class:`Canvas` offers ``polygon``,
  ``line``, ``circle`` and ``text`` in world coordinates plus the current frame's ``state``.

Coordinates of agents far outside the view are clamped before drawing, so nothing crashes.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rebar_env.files import atomic_write
from rebar_env.scenarios import Scenario

__all__ = ["Canvas", "Renderer", "Color", "save_gif"]

Color = tuple[int, int, int] | tuple[int, int, int, int]

BACKGROUND = (250, 250, 247)
GRID = (228, 228, 222)
DOMAIN = (190, 190, 180)
OBSTACLE = (120, 120, 120)
COLLIDED = (220, 40, 40)
HIGHLIGHT = (255, 120, 0)
_PALETTE = [
    (31, 119, 180),
    (44, 160, 44),
    (148, 103, 189),
    (23, 190, 207),
    (188, 189, 34),
    (140, 86, 75),
    (227, 119, 194),
    (255, 127, 14),
    (127, 127, 127),
]
_CLAMP = 1.0e4  # screen coordinates are clamped to +- this many pixels


def agent_color(i: int) -> tuple[int, int, int]:
    """The colour of agent ``i`` (a cycling palette)."""
    return _PALETTE[i % len(_PALETTE)]


class Canvas:
    """World-coordinate drawing on the current frame, handed to overlay callables.

    :param renderer: the renderer that owns the frame.
    :param surface: the pygame surface being drawn.
    :param state: the true joint state ``(N, 4)`` of this frame.
    """

    def __init__(self, renderer: Renderer, surface: Any, state: NDArray[np.float64]) -> None:
        self.renderer = renderer
        self.surface = surface
        self.state = state

    def to_screen(self, points: ArrayLike) -> NDArray[np.float64]:
        """World points ``(..., 2)`` to (clamped) pixel coordinates."""
        return self.renderer.to_screen(points)

    def polygon(self, vertices: ArrayLike, color: Color, width: int = 0) -> None:
        """A polygon from world vertices ``(k, 2)``; a 4-tuple colour is drawn translucent."""
        pts = self.to_screen(vertices)
        if pts.shape[0] < 3 or not np.all(np.isfinite(pts)):
            return
        pygame = self.renderer.pygame
        if len(color) == 4 and color[3] < 255:
            layer = pygame.Surface(self.surface.get_size(), pygame.SRCALPHA)
            pygame.draw.polygon(layer, color, pts.tolist(), width)
            self.surface.blit(layer, (0, 0))
        else:
            pygame.draw.polygon(self.surface, color[:3], pts.tolist(), width)

    def line(self, start: ArrayLike, end: ArrayLike, color: Color, width: int = 2) -> None:
        """A line segment between two world points."""
        pts = self.to_screen(np.stack([np.asarray(start, float), np.asarray(end, float)]))
        if np.all(np.isfinite(pts)):
            self.renderer.pygame.draw.line(self.surface, color[:3], pts[0], pts[1], width)

    def circle(self, center: ArrayLike, radius: float, color: Color, width: int = 0) -> None:
        """A circle of world radius ``radius`` (at least 2 pixels)."""
        c = self.to_screen(center)
        if np.all(np.isfinite(c)):
            r = max(2, int(round(radius * self.renderer.scale)))
            self.renderer.pygame.draw.circle(self.surface, color[:3], c, r, width)

    def text(self, position: ArrayLike, text: str, color: Color = (20, 20, 20)) -> None:
        """A short label at a world position (skipped if no font module is available)."""
        font = self.renderer.font
        if font is None:
            return
        p = self.to_screen(position)
        if np.all(np.isfinite(p)):
            self.surface.blit(font.render(text, True, color[:3]), (int(p[0]), int(p[1])))


class Renderer:
    """Draws frames of a scenario; pygame is imported on the first frame only.

    :param scenario: the scenario (its ``view``, goals, collision set and obstacle are used).
    :param render_mode: ``"human"`` (a window, frames paced at ``render_fps``) or
        ``"rgb_array"`` (``render`` returns ``uint8`` arrays of shape ``(size, size, 3)``).
    :param size: the frame is ``size x size`` pixels.
    :param trail_length: number of past positions kept for each agent's trail.
    :param render_fps: frames per second in human mode.
    """

    def __init__(
        self,
        scenario: Scenario,
        render_mode: str = "rgb_array",
        *,
        size: int = 512,
        trail_length: int = 20,
        render_fps: int = 10,
    ) -> None:
        if render_mode not in ("human", "rgb_array"):
            raise ValueError(f"render_mode: expected 'human' or 'rgb_array', got {render_mode!r}")
        if isinstance(size, bool) or int(size) != size or size < 16:
            raise ValueError(f"size: need a whole number of pixels >= 16, got {size!r}")
        if isinstance(trail_length, bool) or int(trail_length) != trail_length or trail_length < 0:
            raise ValueError(f"trail_length: need a whole number >= 0, got {trail_length!r}")
        self.scenario = scenario
        self.render_mode = render_mode
        self.size = int(size)
        self.trail_length = int(trail_length)
        self.render_fps = int(render_fps)
        xmin, xmax, ymin, ymax = (float(v) for v in scenario.view)
        span = max(xmax - xmin, ymax - ymin)
        self.scale = self.size / span  # pixels per world unit
        self._origin = np.array([xmin, ymax])
        self.overlays: list[Callable[[Canvas], None]] = []
        self.polygons: list[tuple[NDArray[np.float64], Color]] = []
        self.highlighted_pairs: list[tuple[int, int]] = []
        self._trail: list[NDArray[np.float64]] = []
        self.pygame: Any = None
        self.font: Any = None
        self._window: Any = None
        self._clock: Any = None
        self._collision_vertices = scenario.system.collision.vertices

    # -- overlay hook -------------------------------------------------------------------------
    def set_overlay(
        self,
        polygons: Sequence[tuple[ArrayLike, Color]] = (),
        highlighted_pairs: Sequence[tuple[int, int]] = (),
    ) -> None:
        """Replace the static overlay.

        :param polygons: ``(vertices_world (k, 2), rgba)`` pairs drawn on every frame.
        :param highlighted_pairs: agent pairs ``(i, j)`` joined by a highlighted line.
        :raises ValueError: bad vertices, colour or agent index.
        """
        n = self.scenario.n_agents
        polys = []
        for k, (verts, color) in enumerate(polygons):
            v = np.asarray(verts, dtype=np.float64)
            if v.ndim != 2 or v.shape[1] != 2 or v.shape[0] < 3:
                raise ValueError(
                    f"polygons[{k}]: vertices must have shape (k>=3, 2), got {v.shape}"
                )
            if len(color) not in (3, 4) or not all(0 <= int(c) <= 255 for c in color):
                raise ValueError(
                    f"polygons[{k}]: colour must be RGB or RGBA in 0..255, got {color}"
                )
            polys.append((v, tuple(int(c) for c in color)))
        pairs = []
        for i, j in highlighted_pairs:
            if not (0 <= int(i) < n and 0 <= int(j) < n) or int(i) == int(j):
                raise ValueError(f"highlighted_pairs: bad agent pair {(i, j)!r} for {n} agents")
            pairs.append((int(i), int(j)))
        self.polygons = polys
        self.highlighted_pairs = pairs

    def clear_overlay(self) -> None:
        """Remove the static overlay (callables in :attr:`overlays` stay)."""
        self.polygons, self.highlighted_pairs = [], []

    # -- state bookkeeping --------------------------------------------------------------------
    def reset_trails(self) -> None:
        """Forget the trails (called by the environment on reset)."""
        self._trail = []

    def record(self, state: ArrayLike) -> None:
        """Remember the positions of a joint state ``(N, 4)`` for the trails."""
        if self.trail_length == 0:
            return
        self._trail.append(np.array(np.asarray(state)[:, :2], dtype=np.float64))
        if len(self._trail) > self.trail_length:
            del self._trail[0]

    # -- coordinates --------------------------------------------------------------------------
    def to_screen(self, points: ArrayLike) -> NDArray[np.float64]:
        """World points ``(..., 2)`` to pixel coordinates, clamped to a sane range."""
        p = np.asarray(points, dtype=np.float64)
        out = np.empty_like(p)
        out[..., 0] = (p[..., 0] - self._origin[0]) * self.scale
        out[..., 1] = (self._origin[1] - p[..., 1]) * self.scale
        return np.clip(out, -_CLAMP, _CLAMP)

    # -- drawing ------------------------------------------------------------------------------
    def _init_pygame(self) -> None:
        if self.pygame is not None:
            return
        os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
        import pygame  # lazy: only rendering needs it

        self.pygame = pygame
        if self.render_mode == "human":
            pygame.display.init()
            pygame.display.set_caption(f"rebar-env: {self.scenario.name}")
            self._window = pygame.display.set_mode((self.size, self.size))
            self._clock = pygame.time.Clock()
        try:
            pygame.font.init()
            self.font = pygame.font.Font(None, 16)
        except Exception:  # pragma: no cover - fonts are optional
            self.font = None

    def render(
        self,
        state: ArrayLike,
        pair_collided: ArrayLike | None = None,
        step: int | None = None,
    ) -> NDArray[np.uint8] | None:
        """Draw one frame.

        :param state: the true joint state ``(N, 4)``.
        :param pair_collided: optional ``(P,)`` bools; agents of colliding pairs are drawn red.
        :param step: optional step counter shown in the corner.
        :return: an ``(size, size, 3)`` ``uint8`` array in ``rgb_array`` mode, ``None`` in
            ``human`` mode.
        """
        self._init_pygame()
        pygame = self.pygame
        x = np.asarray(state, dtype=np.float64)
        n = self.scenario.n_agents
        if x.shape != (n, 4):
            raise ValueError(f"state: expected shape ({n}, 4), got {x.shape}")
        surface = pygame.Surface((self.size, self.size))
        surface.fill(BACKGROUND)
        canvas = Canvas(self, surface, x)
        self._draw_scene(canvas, x, pair_collided)
        for verts, color in self.polygons:
            canvas.polygon(verts, color)
        for i, j in self.highlighted_pairs:
            canvas.line(x[i, :2], x[j, :2], HIGHLIGHT, 3)
            for k in (i, j):
                canvas.circle(x[k, :2], 0.35, HIGHLIGHT, 2)
        for overlay in self.overlays:
            overlay(canvas)
        if step is not None:
            canvas.text((self.scenario.view[0] + 0.2, self.scenario.view[3] - 0.1), f"step {step}")
        if self.render_mode == "human":
            self._window.blit(surface, (0, 0))
            pygame.event.pump()
            pygame.display.flip()
            self._clock.tick(self.render_fps)
            return None
        return np.ascontiguousarray(
            np.transpose(pygame.surfarray.pixels3d(surface), (1, 0, 2)), dtype=np.uint8
        )

    def _draw_scene(
        self, canvas: Canvas, x: NDArray[np.float64], pair_collided: ArrayLike | None
    ) -> None:
        sc = self.scenario
        sys_ = sc.system
        n = sc.n_agents
        # The position domain and a unit grid.
        lo, hi = sys_.x_low[:, :2].min(axis=0), sys_.x_high[:, :2].max(axis=0)
        xmin, xmax, ymin, ymax = sc.view
        for gx in np.arange(np.ceil(xmin), np.floor(xmax) + 1):
            canvas.line((gx, ymin), (gx, ymax), GRID, 1)
        for gy in np.arange(np.ceil(ymin), np.floor(ymax) + 1):
            canvas.line((xmin, gy), (xmax, gy), GRID, 1)
        canvas.polygon(
            np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]]), DOMAIN, 2
        )
        if sc.obstacle is not None:
            canvas.circle(sc.obstacle, 1.0, OBSTACLE)
        collided = np.zeros(n, dtype=bool)
        if pair_collided is not None:
            pc = np.asarray(pair_collided, dtype=bool)
            i_idx, j_idx = sys_.pair_index
            collided[i_idx[pc]] = True
            collided[j_idx[pc]] = True
        finite = np.all(np.isfinite(x), axis=1)
        for i in range(n):
            color = agent_color(i)
            g = sc.goals[i]
            canvas.polygon(g + 0.25 * np.array([[0, 1], [1, 0], [0, -1], [-1, 0]]), color, 2)
            if finite[i]:
                fill = COLLIDED if collided[i] else color
                canvas.polygon(self._collision_vertices + x[i, :2], (*fill, 40))
                canvas.polygon(self._collision_vertices + x[i, :2], fill, 1)
        if len(self._trail) >= 2:
            trail = np.stack(self._trail)  # (T, N, 2)
            for i in range(n):
                pts = self.to_screen(trail[:, i])
                if np.all(np.isfinite(pts)):
                    canvas.renderer.pygame.draw.lines(
                        canvas.surface, agent_color(i), False, pts.tolist(), 2
                    )
        for i in range(n):
            if not finite[i]:
                continue
            p, v = x[i, :2], x[i, 2:]
            fill = COLLIDED if collided[i] else agent_color(i)
            canvas.circle(p, 0.2, fill)
            if np.any(v != 0):
                canvas.line(p, p + v, (30, 30, 30), 2)
                canvas.circle(p + v, 0.06, (30, 30, 30))

    def close(self) -> None:
        """Close the window (human mode) and release pygame's display."""
        if self.pygame is not None and self._window is not None:
            self.pygame.display.quit()
            self._window = None


def save_gif(frames: Sequence[ArrayLike], path: str | os.PathLike, fps: int = 10) -> Path:
    """Write ``rgb_array`` frames (``H x W x 3`` uint8) as a looping GIF, atomically.

    :param frames: the frames, e.g. from ``env.render()`` at every step (``None``s are skipped).
    :param path: the target file.
    :param fps: frames per second.
    :raises ValueError: no frames.
    """
    from PIL import Image

    images = [Image.fromarray(np.asarray(f, dtype=np.uint8)) for f in frames if f is not None]
    if not images:
        raise ValueError(f"{path}: no frames to write")
    duration = int(1000 / max(1, int(fps)))

    def write(tmp: str) -> None:
        images[0].save(tmp, save_all=True, append_images=images[1:], duration=duration, loop=0)

    return atomic_write(path, write, suffix=".gif")
