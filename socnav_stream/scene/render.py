"""Top-down pictures and animations of an episode, in the style of the rating videos: robot (footprint,
heading, trail), people with headings and ids, objects in their shape and angle, walls, the goal with its
threshold circle (and heading when it matters), elapsed time, and a caption with the context and, when
known, the SN26 score and model.

Needs the `render` extra (matplotlib; MP4 through imageio-ffmpeg, which ships its own ffmpeg); without it
every entry point raises `SceneError` saying what to install. GIFs are written with Pillow (a matplotlib
dependency). Drawing uses matplotlib's object API with the Agg canvas (no pyplot state: thread-safe).
"""

from __future__ import annotations

import math
import os
import textwrap
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from socnav_stream.errors import SceneError
from socnav_stream.scene.describe import Footprint, Scene

FORMATS = (".png", ".gif", ".mp4")
ROBOT, TRAIL, PERSON, OBJECT, WALL, GOAL = "#1f63d9", "#7fa7ec", "#ee7d21", "#8c6b4d", "#262626", "#21a64d"
INSTALL = "pip install 'socnav-stream[render]'"


def _matplotlib() -> Any:
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError:
        raise SceneError(f"rendering needs matplotlib: {INSTALL}") from None
    return Figure, FigureCanvasAgg


class Renderer:
    """Draws frames of one scene into RGB arrays of `size` = (width, height) pixels.

    scene: from `describe`; caption: context sentence (default: the scene's); score, model: SN26 score and
    model id for the caption, when known; title: first caption line (default: fleet/robot/episode)."""

    def __init__(self, scene: Scene, *, size: tuple[int, int] = (800, 640), caption: str | None = None,
                 score: float | None = None, model: str | None = None, title: str | None = None) -> None:
        if not scene.frames:
            raise SceneError("the episode has no frames to draw")
        figure_cls, canvas_cls = _matplotlib()
        from matplotlib import patches
        from matplotlib.collections import LineCollection

        self._patches = patches
        self.scene = scene
        self.size = size
        dpi = 100
        self.fig = figure_cls(figsize=(size[0] / dpi, size[1] / dpi), dpi=dpi, facecolor="white")
        self.canvas = canvas_cls(self.fig)
        self.ax = self.fig.add_axes((0.02, 0.13, 0.96, 0.80))
        ax = self.ax
        ax.set_aspect("equal")
        ax.set_facecolor("#f7f7f2")
        ax.set_xticks([])
        ax.set_yticks([])
        xmin, ymin, xmax, ymax = scene.bounds(margin=0.6)
        # fit the box to the axes' aspect ratio so the view never moves between frames
        ax_w, ax_h = 0.96 * size[0], 0.80 * size[1]
        w, h = xmax - xmin, ymax - ymin
        if w / h < ax_w / ax_h:
            extra = (h * ax_w / ax_h - w) / 2
            xmin, xmax = xmin - extra, xmax + extra
        else:
            extra = (w * ax_h / ax_w - h) / 2
            ymin, ymax = ymin - extra, ymax + extra
        ax.set_xlim(xmin, xmax)
        ax.set_ylim(ymin, ymax)
        self.scale = max(xmax - xmin, ymax - ymin)
        if scene.walls:
            ax.add_collection(LineCollection([((x1, y1), (x2, y2)) for x1, y1, x2, y2 in scene.walls],
                                             colors=WALL, linewidths=3.0, zorder=2))
        info = scene.info
        head = title or " / ".join(str(info[k]) for k in ("fleet", "robot", "episode") if info.get(k))
        parts = [head] if head else []
        ctx = caption if caption is not None else scene.context
        if ctx:
            parts.append(ctx)
        if score is not None:
            parts.append(f"SN26 score {score:.3f}" + (f" ({model})" if model else ""))
        text = "\n".join(textwrap.fill(p, width=max(40, size[0] // 8)) for p in parts)
        self.fig.text(0.02, 0.115, text, ha="left", va="top", fontsize=9, wrap=True)
        self.clock = self.fig.text(0.98, 0.95, "", ha="right", va="center", fontsize=11, family="monospace")
        self.status = self.fig.text(0.02, 0.95, "", ha="left", va="center", fontsize=10)
        self._dynamic: list[Any] = []

    def _shape(self, shape: Footprint, x: float, y: float, angle: float, **kw: Any) -> Any:
        if shape.kind == "circle":
            return self._patches.Circle((x, y), shape.length / 2, **kw)
        return self._patches.Polygon(shape.outline(x, y, angle), closed=True, **kw)

    def _arrow(self, x: float, y: float, angle: float, length: float, color: str, z: int) -> Any:
        return self._patches.FancyArrow(x, y, length * math.cos(angle), length * math.sin(angle),
                                        width=0.012 * self.scale / 4, head_width=0.05 * self.scale / 4,
                                        head_length=0.05 * self.scale / 4, length_includes_head=True,
                                        color=color, zorder=z)

    def draw(self, k: int) -> np.ndarray:
        """Frame `k` as an RGB uint8 array of shape (height, width, 3)."""
        f = self.scene.frames[k]
        ax = self.ax
        for artist in self._dynamic:
            artist.remove()
        dyn: list[Any] = []
        g = f.goal
        dyn.append(ax.add_patch(self._patches.Circle((g.x, g.y), max(g.pos_threshold, 0.05), facecolor=GOAL,
                                                     alpha=0.18, edgecolor=GOAL, linestyle="--", zorder=1)))
        dyn += ax.plot([g.x], [g.y], marker="x", color=GOAL, markersize=9, mew=2.5, zorder=3)
        if g.heading_matters:
            dyn.append(ax.add_patch(self._arrow(g.x, g.y, g.angle, 0.5, GOAL, 3)))
        for o in f.objects:
            dyn.append(ax.add_patch(self._shape(o.shape, o.x, o.y, o.angle, facecolor=OBJECT, alpha=0.75,
                                                edgecolor="#4d3a29", zorder=2)))
            dyn.append(ax.text(o.x, o.y, o.type, ha="center", va="center", fontsize=7, color="white", zorder=6))
        trail = self.scene.path(k)
        if len(trail) >= 2:
            xs, ys = zip(*trail, strict=True)
            dyn += ax.plot(xs, ys, color=TRAIL, linewidth=2.0, zorder=3)
        for p in f.people:
            dyn.append(ax.add_patch(self._patches.Circle((p.x, p.y), 0.22, facecolor=PERSON, edgecolor="#8a4510",
                                                         zorder=4)))
            dyn.append(ax.add_patch(self._arrow(p.x, p.y, p.angle, 0.45, "#8a4510", 5)))
            pid = str(int(p.id)) if isinstance(p.id, float) and p.id.is_integer() else str(p.id)
            dyn.append(ax.text(p.x, p.y + 0.32, pid, ha="center", va="bottom", fontsize=8, zorder=6))
        r = f.robot
        dyn.append(ax.add_patch(self._shape(r.shape, r.x, r.y, r.angle, facecolor=ROBOT, edgecolor="#0d3380",
                                            alpha=0.9, zorder=5)))
        dyn.append(ax.add_patch(self._arrow(r.x, r.y, r.angle, max(0.45, r.shape.length * 0.9), "white", 6)))
        self._dynamic = dyn
        self.clock.set_text(f"t = {f.t:6.1f} s")
        state = "goal reached" if f.at_goal else f"{r.speed:.2f} m/s, {f.goal_distance:.1f} m to goal"
        self.status.set_text(state)
        self.canvas.draw()
        rgba = np.asarray(self.canvas.buffer_rgba())
        return np.ascontiguousarray(rgba[:, :, :3])


def frame_indices(scene: Scene, fps: float) -> list[int]:
    """Frames to show at `fps` so the animation plays in episode time (the last frame always included)."""
    if fps <= 0:
        raise SceneError("--fps must be positive")
    out: list[int] = []
    nxt = 0.0
    for f in scene.frames:
        if f.t >= nxt - 1e-9:
            out.append(f.index)
            nxt = f.t + 1.0 / fps
    if out[-1] != scene.frames[-1].index:
        out.append(scene.frames[-1].index)
    return out


def _frames(r: Renderer, indices: Sequence[int]) -> Iterator[np.ndarray]:
    for k in indices:
        yield r.draw(k)


def render(scene: Scene, out: str | os.PathLike[str], *, frame: int | None = None, fps: float = 10.0,
           size: tuple[int, int] = (800, 640), **caption: Any) -> Path:
    """Write a PNG (one frame: `frame`, default the last) or a GIF/MP4 animation (every frame at `fps`).

    caption: `caption`, `score`, `model`, `title` for the `Renderer`. Returns the output path."""
    path = Path(out)
    ext = path.suffix.lower()
    if ext not in FORMATS:
        raise SceneError(f"unknown output format {ext or '(none)'!r}: use one of {', '.join(FORMATS)}")
    if ext == ".mp4" and (size[0] % 2 or size[1] % 2):
        raise SceneError("MP4 needs an even width and height")
    r = Renderer(scene, size=size, **caption)
    n = len(scene.frames)
    if ext == ".png":
        k = n - 1 if frame is None else frame
        if not -n <= k < n:
            raise SceneError(f"--frame {frame} is out of range: the episode has {n} frames")
        from PIL import Image

        Image.fromarray(r.draw(k % n)).save(path)
        return path
    indices = frame_indices(scene, fps)
    if ext == ".gif":
        from PIL import Image

        # one palette for all frames, from the first and last ones side by side: fast, and no flicker
        both = np.concatenate([r.draw(indices[0]), r.draw(indices[-1])], axis=1)
        palette = Image.fromarray(both).quantize(colors=96, method=Image.Quantize.MEDIANCUT)

        def quantized() -> Iterator[Any]:
            for a in _frames(r, indices[1:]):
                yield Image.fromarray(a).quantize(palette=palette, dither=Image.Dither.NONE)

        first = Image.fromarray(r.draw(indices[0])).quantize(palette=palette, dither=Image.Dither.NONE)
        first.save(path, save_all=True, append_images=quantized(), duration=round(1000 / fps), loop=0)
        return path
    try:
        import imageio_ffmpeg
    except ImportError:
        raise SceneError(f"MP4 output needs imageio-ffmpeg: {INSTALL}") from None
    writer = imageio_ffmpeg.write_frames(str(path), size, fps=fps, codec="libx264", pix_fmt_out="yuv420p",
                                         macro_block_size=1, quality=7)
    writer.send(None)
    try:
        for a in _frames(r, indices):
            writer.send(a)
    finally:
        writer.close()
    return path
