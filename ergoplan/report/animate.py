"""``ergoplan animate``: an animated GIF of ρ_k − ρ* and the agents over a run (matplotlib, pillow writer).

The run is one ``simulate`` call; each frame's field is recomputed by replaying the trace's positions
through a fresh DensityLedger. The frame stride is computed from K and the frame size so that the
GIF stays under ``MAX_GIF_BYTES`` (a GIF frame costs at most about one byte per pixel); the file is
written under a temporary name and renamed, so a failed run leaves nothing behind.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from ..density import DensityLedger, Grid
from ..io import atomic_path, check_file_out, progress_bar
from ..options import RunSpec
from ..problem import Problem
from ..resources import MAX_CELLS
from ..sim import run
from ..trace import Trace
from . import figures as F
from .geo import MapFrame, step_seconds, time_values
from .runs import downsample, trace_deposits

#: The GIF must stay under this size (bytes).
MAX_GIF_BYTES = 20_000_000
#: At most this many frames (keeps it quick: ~0.05 s a frame).
MAX_FRAMES = 120
FIGSIZE, DPI, FPS = (5.6, 4.8), 80, 12
#: Field cells per axis at most (the frame is ~450 px wide).
FIELD_CELLS = 240
#: Trail length behind each agent (steps).
TRAIL = 150


def frame_stride(steps: int, width_px: int, height_px: int, *, max_bytes: int = MAX_GIF_BYTES,
                 max_frames: int = MAX_FRAMES) -> int:
    """Steps between frames so that frames (k = 0, s, 2s, …, and K) fit in ``max_bytes``, counting
    1.25 bytes per pixel per frame (LZW's worst case on a 256-colour frame, plus headers)."""
    per_frame = 1.25 * width_px * height_px + 2048
    frames = int(max(2, min(max_frames, (0.9 * max_bytes) // per_frame)))
    return max(1, math.ceil(steps / (frames - 1)))


def frame_steps(steps: int, stride: int) -> list[int]:
    ks = list(range(0, steps + 1, stride))
    if ks[-1] != steps:
        ks.append(steps)
    return ks


def _blit_writer():
    """matplotlib's PillowWriter, fed from a blitted canvas instead of a full ``savefig`` per frame
    (the axes, ticks and colour bar are drawn once; only the field, agents and title change)."""
    from matplotlib.animation import PillowWriter
    from PIL import Image

    class BlitPillowWriter(PillowWriter):
        def grab_canvas(self, canvas) -> None:
            w, h = canvas.get_width_height()
            im = Image.frombuffer("RGBA", (w, h), bytes(canvas.buffer_rgba()), "raw", "RGBA", 0, 1)
            self._frames.append(im.convert("RGB"))

    return BlitPillowWriter(fps=FPS)


def render_gif(grid: Grid, trace, out: Path, stride: int, progress: bool | None = None, frame=None,
               step_s: float | None = None) -> int:
    """Write the GIF of ``trace`` to ``out`` (temp file, then rename); returns the frame count. ``frame``
    (``geo.MapFrame``, a problem in real units or a CRS): axes in km of the frame, a scale bar, the zones
    as planned; ``step_s``: seconds per step (each frame's title gives the minutes too)."""
    import matplotlib

    K, N = trace.steps, trace.agents
    ks = frame_steps(K, stride)
    with matplotlib.rc_context({"font.family": "DejaVu Sans"}):
        fig = F.new_figure(FIGSIZE)
        fig.set_dpi(DPI)
        ax = fig.add_axes((0.09, 0.08, 0.72, 0.82))
        vlim = float(grid.rho_star.max())
        im = F.field_image(ax, grid, -grid.rho_star, vlim, FIELD_CELLS)
        im.set_rasterized(False)
        F.hole_outlines(ax, grid, numbers=True, frame=frame)
        if frame is not None:
            frame.decorate(ax)
        cax = fig.add_axes((0.84, 0.15, 0.025, 0.68))
        fig.colorbar(im, cax=cax).ax.tick_params(labelsize=6)
        cax.set_title("ρ_k - ρ*", fontsize=7)
        colours = [F.AGENT_COLOURS[j % len(F.AGENT_COLOURS)] for j in range(N)]
        trails = [ax.plot([], [], "-", color=c, lw=0.6, alpha=0.7)[0] for c in colours]
        dots = ax.scatter(trace.positions[0, :, 0], trace.positions[0, :, 1], s=18, c=colours,
                          edgecolors="k", linewidths=0.4, zorder=5)
        title = ax.set_title("", fontsize=9)
        label = f"{trace.schedule}/{trace.motion}/{trace.law or '-'}, N = {N}"
        # what changes per frame, in drawing order (the outlines and numbers sit on the field)
        moving = [im, *ax.patches, *ax.texts, *trails, dots, *ax.spines.values()]
        for artist in moving + [title]:
            artist.set_animated(True)
        canvas = fig.canvas
        canvas.draw()
        background = canvas.copy_from_bbox(fig.bbox)

        bar = progress_bar(len(ks), progress, unit="frame")
        try:
            with atomic_path(out, suffix=".part.gif") as tmp:
                writer = _blit_writer()
                ledger = DensityLedger(grid, N, max_steps=K)
                deposit = trace_deposits(ledger, trace.positions, trace.agent_phase)
                done = -1
                with writer.saving(fig, str(tmp), DPI):
                    for k in ks:
                        for i in range(done + 1, k + 1):
                            deposit(i)
                        done = k
                        im.set_data(downsample(ledger.phi(), FIELD_CELLS)[0].T)
                        lo = max(0, k - TRAIL)
                        for j, line in enumerate(trails):
                            line.set_data(trace.positions[lo:k + 1, j, 0], trace.positions[lo:k + 1, j, 1])
                        dots.set_offsets(trace.positions[k])
                        when = "" if step_s is None else f" ({float(time_values(k, step_s)):.1f} min)"
                        title.set_text(f"{label}: k = {k}{when}, V_k = {ledger.V:.3f}")
                        canvas.restore_region(background)
                        for artist in moving:
                            ax.draw_artist(artist)
                        fig.draw_artist(title)
                        writer.grab_canvas(canvas)
                        if bar is not None:
                            bar.update(1)
        finally:
            if bar is not None:
                bar.close()
    return len(ks)


@dataclass(frozen=True)
class Animation:
    path: Path
    frames: int
    stride: int      # steps between frames
    bytes: int


def animate(problem: Problem, spec: RunSpec, out: str | Path, progress: bool | None = None,
            max_cells: int = MAX_CELLS) -> tuple[Animation, "Trace"]:
    """Simulate ``spec`` (the flags of ``ergoplan run``) and write its GIF to ``out``."""
    check_file_out(out, ".gif")
    out = Path(out)
    trace = run(problem, spec, progress=progress, max_cells=max_cells)
    grid = Grid.from_problem(problem)
    width, height = int(FIGSIZE[0] * DPI), int(FIGSIZE[1] * DPI)
    stride = frame_stride(trace.steps, width, height)
    frames = render_gif(grid, trace, out, stride, progress, MapFrame.from_problem(problem, grid),
                        step_seconds(problem))
    return Animation(out, frames, stride, out.stat().st_size), trace
