"""The report's figures. Plotting functions take results (and an optional ``ax``) and return the figure;
the page functions lay several of them out on one landscape page. No pyplot: every figure is a plain
``matplotlib.figure.Figure`` (Agg canvas), so nothing here touches a GUI backend or global state.

Big fields (imshow) and long trajectories are rasterized, so the PDF stays small whatever K is.
"""
from __future__ import annotations

import math
import textwrap

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import Normalize
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Ellipse, Patch

from .geo import FLIGHT_HEADER, flight_rows, time_label, time_values, zone_shape_patches
from .runs import RunResult, downsample

PAGE = (11.0, 8.5)            # inches, landscape letter
FIELD_CMAP = "RdBu_r"         # φ < 0 (deficit) blue, φ > 0 (excess) red
AGENT_COLOURS = ("#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2", "#17becf", "#bcbd22")
HOLE_COLOURS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f",
                "#bcbd22", "#17becf")
METHOD_STYLES = ("-", "--", "-.", ":", (0, (5, 1)), (0, (3, 1, 1, 1, 1, 1)))
#: Rows of the Theorem 1 table per page.
ROWS_PER_PAGE = 40


def new_figure(figsize=PAGE) -> Figure:
    fig = Figure(figsize=figsize)
    FigureCanvasAgg(fig)
    return fig


def _axes(ax, figsize=(6, 4)):
    if ax is None:
        fig = new_figure(figsize)
        ax = fig.add_subplot()
    return ax, ax.figure


def page_heading(fig: Figure, title: str, subtitle: str = "") -> None:
    fig.text(0.04, 0.955, title, fontsize=15, weight="bold", va="top")
    for n, line in enumerate(wrap(subtitle, 165)[:3] if subtitle else []):
        fig.text(0.04, 0.915 - 0.02 * n, line, fontsize=8.5, va="top", color="0.3")


def page_footer(fig: Figure, text: str) -> None:
    fig.text(0.5, 0.015, text, fontsize=7, ha="center", color="0.45")


_CHARMAPS: dict[str, frozenset[int]] = {}   # font file → the code points it draws


def _charmap(font_file: str) -> frozenset[int]:
    if font_file not in _CHARMAPS:
        from matplotlib.ft2font import FT2Font
        _CHARMAPS[font_file] = frozenset(FT2Font(font_file).get_charmap())
    return _CHARMAPS[font_file]


def spell_missing_glyphs(fig: Figure) -> None:
    """Every text of ``fig`` with each character its font cannot draw written as ``U+XXXX`` (an emoji in
    a problem's name or path, say): the page says what was there instead of an empty box, and matplotlib
    has no missing-glyph warning to print. Mathtext (``$…$``) is left to matplotlib."""
    from matplotlib.font_manager import findfont
    from matplotlib.text import Text

    for text in fig.findobj(Text):
        s = text.get_text()
        if not s or "$" in s:
            continue
        drawn = _charmap(findfont(text.get_fontproperties()))
        spelled = "".join(c if ord(c) in drawn or c.isspace() else f"U+{ord(c):04X}" for c in s)
        if spelled != s:
            text.set_text(spelled)


def fmt(x, digits: int) -> str:
    return "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{x:.{digits}f}"


# ---------------------------------------------------------------------------------------------
# Fig. 3: −ρ* and ρ_k − ρ* snapshots
# ---------------------------------------------------------------------------------------------
def field_image(ax, grid, field, vlim: float, max_cells: int = 400):
    """``field`` (nx, ny) on the domain, colour range ±vlim (mass/area), block-averaged to at most
    ``max_cells`` per axis and rasterized in the PDF."""
    f, block = downsample(np.asarray(field), max_cells)
    x0, y0 = grid.lower
    x1 = x0 + f.shape[0] * block * grid.resolution
    y1 = y0 + f.shape[1] * block * grid.resolution
    im = ax.imshow(f.T, origin="lower", extent=(x0, x1, y0, y1), cmap=FIELD_CMAP,
                   norm=Normalize(-vlim, vlim), interpolation="nearest", rasterized=True)
    ax.set_xlim(grid.lower[0], grid.upper[0])
    ax.set_ylim(grid.lower[1], grid.upper[1])
    ax.set_aspect("equal")
    ax.tick_params(labelsize=7)
    return im


def hole_outlines(ax, grid, numbers: bool = False, frame=None) -> None:
    """The holes X_i as dashed outlines (and their numbers), and the no-go zones filled grey: a
    mixture's holes as their Mahalanobis ellipses of radius r, a map's as the contour of their cells.
    ``frame`` (a ``geo.MapFrame``): the zones drawn as planned, one patch per zone."""
    zone_patches(ax, grid, None if frame is None else frame.zones)
    if getattr(grid, "hole_kind", "ellipse") == "mask":
        _mask_outlines(ax, grid, numbers)
        return
    for i in range(grid.n_holes):
        cov = np.linalg.inv(grid.hole_inv_cov[i])
        w, v = np.linalg.eigh(cov)
        angle = math.degrees(math.atan2(v[1, 1], v[0, 1]))
        r = grid.radius
        ax.add_patch(Ellipse(grid.means[i], 2 * r * math.sqrt(w[1]), 2 * r * math.sqrt(w[0]), angle=angle,
                             fill=False, lw=0.6, ls="--", ec="0.2"))
        if numbers:
            off = 0.75 * r * math.sqrt(w.max()) + 0.01 * float(grid.upper[0] - grid.lower[0])
            ax.text(grid.means[i][0] + off, grid.means[i][1] + off, str(i + 1), fontsize=11,
                    weight="bold", color="k")


def _mask_outlines(ax, grid, numbers: bool) -> None:
    """Each hole's cells outlined by the 0.5 contour of its mask (block-averaged to ≤ 400 per axis)."""
    xs, ys = grid.centres()
    for i in range(1, grid.n_holes + 1):
        m, block = downsample(grid.hole_mask_2d(i).astype(float), 400)
        cx = xs[0] + (np.arange(m.shape[0]) * block + (block - 1) / 2) * grid.resolution
        cy = ys[0] + (np.arange(m.shape[1]) * block + (block - 1) / 2) * grid.resolution
        ax.contour(cx, cy, m.T, levels=[0.5], colors="0.2", linewidths=0.6, linestyles="--")
        if numbers:
            off = 0.01 * float(grid.upper[0] - grid.lower[0])
            ax.text(grid.means[i - 1][0] + off, grid.means[i - 1][1] + off, str(i), fontsize=11,
                    weight="bold", color="k")


def zone_patches(ax, grid, shapes=None) -> None:
    """The no-go zones: polygons filled grey (hatched), raster-mask cells as a grey overlay. ``shapes``
    (``geo.MapFrame.zones``): each polygon zone's own outline instead of the grid's simple pieces."""
    zones = getattr(grid, "zones", None)
    if zones is None:
        return
    from matplotlib.patches import Polygon
    if shapes:
        zone_shape_patches(ax, shapes)
    elif zones.nogo is not None:
        for poly in zones.nogo.polygons:
            ax.add_patch(Polygon(poly, closed=True, fc="0.55", ec="k", lw=0.6, hatch="//", alpha=0.9, zorder=3))
    if zones.raster_blocked is not None and zones.raster_blocked.any():
        m, block = downsample(zones.raster_blocked.astype(float), 400)
        x0, y0 = grid.lower
        extent = (x0, x0 + m.shape[0] * block * grid.resolution, y0, y0 + m.shape[1] * block * grid.resolution)
        ax.imshow(np.ma.masked_less(m.T, 0.5), origin="lower", extent=extent, cmap="Greys", vmin=0, vmax=1.6,
                  interpolation="nearest", rasterized=True, zorder=3)


def plot_reference(grid, starts: np.ndarray, extra_starts: np.ndarray | None = None, ax=None,
                   vlim: float | None = None, frame=None):
    """Fig. 3(a): −ρ* with the team's starts (red triangles), the hole outlines and hole numbers;
    ``frame`` (``geo.MapFrame``): axes in metres of the frame, a scale bar, the zones as planned."""
    ax, fig = _axes(ax)
    vlim = float(grid.rho_star.max()) if vlim is None else vlim
    field_image(ax, grid, -grid.rho_star, vlim)
    hole_outlines(ax, grid, numbers=True, frame=frame)
    ax.plot(starts[:, 0], starts[:, 1], "^", color="red", ms=7, mec="k", mew=0.5, label="team starts")
    if extra_starts is not None and len(extra_starts):
        ax.plot(extra_starts[:, 0], extra_starts[:, 1], "^", mfc="none", mec="0.3", ms=6, mew=0.8,
                label="extra starts (Fig. 4)")
    handles = ax.get_legend_handles_labels()[0]
    if frame is not None and frame.zones:
        buffers = sorted({b for b in frame.buffers if b > 0})
        handles.append(Patch(fc="0.55", ec="k", lw=0.6, hatch="//", label="no-go zone" + (
            f" (buffer {', '.join(f'{b:g}' for b in buffers)} m)" if buffers else "")))
    ax.legend(handles=handles, loc="lower left", fontsize=6, framealpha=0.8)
    ax.set_title("(a) -ρ*, starts and hole numbers", fontsize=9)
    if frame is not None:
        frame.decorate(ax)
    return fig


def plot_snapshot(grid, phi: np.ndarray, trail: np.ndarray, k: int, ax=None, vlim: float | None = None,
                  letter: str = "", frame=None, step_s: float | None = None):
    """Fig. 3(b-f): φ_k = ρ_k − ρ* with each agent's trajectory up to step k (``trail`` = positions[:k+1]);
    ``frame``: as ``plot_reference``; ``step_s``: seconds per step (the title gives the time too)."""
    ax, fig = _axes(ax)
    vlim = float(grid.rho_star.max()) if vlim is None else vlim
    field_image(ax, grid, phi, vlim)
    hole_outlines(ax, grid, frame=frame)
    for j in range(trail.shape[1]):
        c = AGENT_COLOURS[j % len(AGENT_COLOURS)]
        ax.plot(trail[:, j, 0], trail[:, j, 1], "-", color=c, lw=0.3, alpha=0.55, rasterized=True)
        ax.plot(trail[-1, j, 0], trail[-1, j, 1], "o", color=c, ms=3.5, mec="k", mew=0.4)
    when = "" if step_s is None else f", t = {float(time_values(k, step_s)):.1f} min"
    ax.set_title(f"{letter}k = {k}{when}", fontsize=9)
    if frame is not None:
        frame.decorate(ax)
    return fig


def figure3_page(grid, starts, extra_starts, phis: dict[int, np.ndarray], positions: np.ndarray,
                 label: str, replay_check: str, frame=None, step_s: float | None = None) -> Figure:
    """Fig. 3's six panels; ``frame`` (``geo.MapFrame``): map axes in metres of the frame, a scale bar,
    the zones as planned; ``step_s``: seconds per step (each snapshot's time in minutes)."""
    fig = new_figure()
    where = "" if frame is None else (f" Axes: km from the origin named, in metres of {frame.crs_text}; "
                                      "hatched: the no-go zones as planned.")
    page_heading(fig, "Fig. 3 - snapshots of the exploration",
                 f"{label}. Colour: ρ_k - ρ* (blue: deficit, red: excess); lines: each agent's trajectory "
                 f"so far; dashed: the holes X_i.{where} {replay_check}")
    vlim = float(grid.rho_star.max())
    box = {"left": 0.05, "right": 0.9, "bottom": 0.05, "top": 0.84, "wspace": 0.18, "hspace": 0.22}
    if frame is not None:   # room for the two-line axis labels
        box.update(left=0.07, bottom=0.09, top=0.83, wspace=0.3, hspace=0.42)
    axes = fig.subplots(2, 3, gridspec_kw=box)
    axes = axes.ravel()
    plot_reference(grid, starts, extra_starts, ax=axes[0], vlim=vlim, frame=frame)
    im = axes[0].images[0]   # the colour scale is shared by every panel
    for n, (k, phi) in enumerate(sorted(phis.items())):
        plot_snapshot(grid, phi, positions[:k + 1], k, ax=axes[n + 1], vlim=vlim,
                      letter=f"({'bcdef'[n]}) " if n < 5 else "", frame=frame, step_s=step_s)
    for ax in axes[len(phis) + 1:]:
        ax.set_visible(False)
    cax = fig.add_axes((0.92, 0.2, 0.012, 0.55))
    cb = fig.colorbar(im, cax=cax)
    cb.set_label("ρ_k - ρ*  (mass / area)", fontsize=8)
    cb.ax.tick_params(labelsize=7)
    return fig


# ---------------------------------------------------------------------------------------------
# Fig. 4 and V_k comparisons
# ---------------------------------------------------------------------------------------------
def plot_V(results: list[RunResult], ax=None, title: str = "V_k", cumulative: bool = False,
           styles: bool = False, step_s: float | None = None):
    """V_k on a log scale (eq. 6), or Σ_{i≤k} V_i when ``cumulative``; runs that failed are skipped.
    ``step_s``: seconds per step, the x axis in minutes (steps without)."""
    ax, fig = _axes(ax)
    for n, r in enumerate(results):
        if not r.ok:
            continue
        y = np.cumsum(r.V) if cumulative else r.V
        k = time_values(np.arange(len(y)), step_s)
        ls = METHOD_STYLES[n % len(METHOD_STYLES)] if styles else "-"
        ax.plot(k, y, lw=0.9, ls=ls, label=r.label, rasterized=len(y) > 2000)
    if not cumulative:
        ax.set_yscale("log")
    ax.set_xlabel(time_label(step_s), fontsize=8)
    ax.set_ylabel("Σ_{i≤k} V_i" if cumulative else "V_k", fontsize=8)
    ax.set_title(title, fontsize=10)
    ax.grid(True, which="both", lw=0.3, alpha=0.5)
    ax.tick_params(labelsize=7)
    _legend_or_none(ax)
    return fig


def _legend_or_none(ax) -> None:
    """The legend, or, when every run of the panel is not available (over its budget, say), a word
    saying so instead of matplotlib's warning about an empty legend."""
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7)
    else:
        ax.text(0.5, 0.5, "no run available", transform=ax.transAxes, ha="center", va="center", fontsize=9,
                color="0.4")


def figure4_page(results: list[RunResult], skipped, note: str = "", step_s: float | None = None) -> Figure:
    fig = new_figure()
    lines = ["Greedy Algorithm 1, paper laws; N = 1 with nearest only and with nearest + grad, "
             "N = 3, 5, 8 with nearest + grad."]
    for r in results:
        if not r.ok:
            lines.append(f"{r.label}: not available: {r.error}")
    reasons: dict[str, list[str]] = {}
    for label, reason in skipped:
        reasons.setdefault(reason, []).append(label.split(",")[0])
    for reason, labels in reasons.items():
        lines.append(f"{'; '.join(labels)}: not run: {reason}.")
    if note:
        lines.append(note)
    page_heading(fig, "Fig. 4 - the ergodic function V_k", "  ".join(lines))
    ax1, ax2 = fig.subplots(1, 2, gridspec_kw={"left": 0.09, "right": 0.97, "bottom": 0.1, "top": 0.82,
                                              "wspace": 0.22})
    plot_V(results, ax=ax1, title="(a) V_k, log scale", step_s=step_s)
    plot_V(results, ax=ax2, title="(b) Σ_{i≤k} V_i", cumulative=True, step_s=step_s)
    return fig


# ---------------------------------------------------------------------------------------------
# tables drawn as text (extractable, predictable layout)
# ---------------------------------------------------------------------------------------------
def draw_table(fig: Figure, top: float, header: list[str], rows: list, col_x: list[float],
               fontsize: float = 8, row_h: float | None = None, align: list[str] | None = None) -> float:
    """Draw a table in figure coordinates from ``top`` down; rows are lists of cells, or a str for a
    full-width section line. Returns the y below the last row."""
    row_h = row_h or fontsize * 1.75 / 72 / fig.get_figheight()
    align = align or ["left"] * len(header)
    y = top
    for x, h, a in zip(col_x, header, align):
        fig.text(x, y, h, fontsize=fontsize, weight="bold", va="top", ha=a)
    y -= row_h
    fig.add_artist(_hline(fig, y + row_h * 0.2, col_x[0]))
    for row in rows:
        if isinstance(row, str):
            fig.text(col_x[0], y, row, fontsize=fontsize, weight="bold", va="top", color="0.15")
        else:
            for x, cell, a in zip(col_x, row, align):
                fig.text(x, y, cell, fontsize=fontsize, va="top", ha=a)
        y -= row_h
    return y


def _hline(fig, y, x0, x1=0.97):
    return Line2D([x0, x1], [y, y], transform=fig.transFigure, lw=0.5, color="0.5")


def wrap(text: str, width: int) -> list[str]:
    return textwrap.wrap(text, width) or [""]


# ---------------------------------------------------------------------------------------------
# planned vs greedy
# ---------------------------------------------------------------------------------------------
def comparison_rows(results: list[RunResult], greedy: RunResult) -> list[list[str]]:
    """Method, N, K, V_final, V_integral, ratio to greedy, wall (s), status — from each summary."""
    base = greedy.summary["V_integral"] if greedy.ok else None
    rows = []
    for r in results:
        s = r.spec
        if r.ok:
            ratio = r.summary["V_integral"] / base if base else None
            rows.append([r.label, str(s.agents), str(s.steps), fmt(r.summary["V_final"], 4),
                         fmt(r.summary["V_integral"], 1), fmt(ratio, 3), fmt(r.summary["wall_seconds"], 1),
                         "ok"])
        else:
            rows.append([r.label, str(s.agents), str(s.steps), "-", "-", "-", "-", "not available"])
    return rows


def mode_notes(results: list[RunResult]) -> list[str]:
    """A line for each motion whose executed planned (free) run ends above planned (theorem1): each run
    chooses its own departures on its own run (the look-ahead with the paper laws, the re-solved plan
    with MPC), so lifting Theorem 1 need not lower the executed V_integral — on the plan model it does."""
    planned = {(r.spec.motion, r.spec.mode): r for r in results if r.ok and r.spec.schedule == "planned"}
    notes = []
    for (motion, mode), free in planned.items():
        th1 = planned.get((motion, "theorem1"))
        if mode != "free" or th1 is None:
            continue
        f, t = free.summary["V_integral"], th1.summary["V_integral"]
        if f > t:
            how = "a look-ahead over simulated candidates" if motion == "paper" else "the re-solved plan's dwell times"
            notes.append(f"{free.label} ends above {th1.label} ({f:.1f} vs {t:.1f}): each chooses its departures "
                         f"by {how} on its own run, so lifting Theorem 1 need not lower the executed V_integral; "
                         f"on the plan model free is never above theorem1 (plan_model_V_integral in each summary.json).")
    return notes


def compare_page(results: list[RunResult], greedy: RunResult, step_s: float | None = None) -> Figure:
    fig = new_figure()
    page_heading(fig, "Planned vs greedy - V_k of every method on the same ledger",
                 "Same problem, team and horizon; ratio = V_integral / greedy's V_integral (lower is better). "
                 "V_integral = Σ_{k=0..K} V_k, wall = the run's own wall time.")
    ax = fig.add_axes((0.09, 0.42, 0.58, 0.41))
    plot_V(results, ax=ax, title="V_k, log scale", styles=True, step_s=step_s)
    header = ["method", "N", "K", "V_final", "V_integral", "ratio to greedy", "wall (s)", "status"]
    col_x = [0.05, 0.26, 0.33, 0.43, 0.53, 0.64, 0.73, 0.78]
    align = ["left", "right", "right", "right", "right", "right", "right", "left"]
    y = draw_table(fig, 0.34, header, comparison_rows(results, greedy), col_x, fontsize=9, align=align)
    notes = [f"{r.label}: not available: {r.error}" for r in results if not r.ok] + mode_notes(results)
    for line in notes:
        for part in wrap(line, 150):
            fig.text(0.05, y, part, fontsize=7, va="top", color="0.3")
            y -= 0.018
    # a small key figure at the right: V_integral bars
    ax2 = fig.add_axes((0.81, 0.42, 0.16, 0.41))
    ok = [r for r in results if r.ok]
    ax2.barh(range(len(ok)), [r.summary["V_integral"] for r in ok], color="0.6")
    ax2.set_yticks(range(len(ok)), [r.label for r in ok], fontsize=7)
    ax2.invert_yaxis()
    ax2.set_title("V_integral (lower is better)", fontsize=9)
    ax2.tick_params(labelsize=7)
    ax2.grid(True, axis="x", lw=0.3)
    return fig


# ---------------------------------------------------------------------------------------------
# the search: POS(t) beside Stone's bound
# ---------------------------------------------------------------------------------------------
def plot_POS(results: list[RunResult], ax=None, step_s: float | None = None):
    """Each run's POS_k (solid) and Stone's bound for its own swept area (dashed, the same colour) against
    k (or minutes, ``step_s`` seconds a step) on a log axis; runs that failed or kept no search are skipped."""
    ax, fig = _axes(ax)
    span = []
    for r in results:
        if not r.ok or r.POS is None or len(r.POS) < 2:
            continue
        k = time_values(np.arange(1, len(r.POS)), step_s)
        span += [k[0], k[-1]]
        line, = ax.plot(k, r.POS[1:], lw=1.0, label=r.label, rasterized=len(k) > 2000)
        if r.POS_bound is not None:
            ax.plot(k, r.POS_bound[1:], lw=0.8, ls="--", color=line.get_color(), rasterized=len(k) > 2000)
    for level in (0.5, 0.8):
        ax.axhline(level, color="0.6", lw=0.5, ls=":")
    ax.set_xscale("log")
    if span and max(span) > min(span):
        ax.set_xlim(min(span), max(span))
    ax.set_ylim(0.0, 1.02)
    ax.set_xlabel(time_label(step_s), fontsize=8)
    ax.set_ylabel("POS_k", fontsize=8)
    ax.set_title("POS_k (solid) and Stone's bound for the same swept area (dashed)", fontsize=10)
    ax.grid(True, which="both", lw=0.3, alpha=0.5)
    ax.tick_params(labelsize=7)
    _legend_or_none(ax)
    return fig


def search_rows(results: list[RunResult], step_s: float | None = None) -> list[list[str]]:
    """Method, V_integral, ergodic metric at K, POS at K, bound at K, the time to POS 0.5 and 0.8 (steps, or
    minutes with ``step_s``) — from each summary."""
    def when(k):
        return "never" if k is None else str(k) if step_s is None else f"{k * step_s / 60.0:.1f}"

    rows = []
    for r in results:
        if not r.ok:
            rows.append([r.label] + ["-"] * 6)
            continue
        s = r.summary
        reach = s.get("steps_to_POS") or {}
        rows.append([r.label, fmt(s["V_integral"], 1), "-" if s.get("ergodic_metric_final") is None
                     else f"{s['ergodic_metric_final']:.3e}", fmt(s.get("POS_final"), 4),
                     fmt(s.get("POS_bound_final"), 4)]
                    + [when(reach.get(p)) for p in ("0.5", "0.8")])
    return rows


def search_page(results: list[RunResult], step_s: float | None = None) -> Figure:
    """The search page: every method's POS(t) beside its Stone bound, and V, the spectral metric and the
    times to POS 0.5 and 0.8 side by side."""
    fig = new_figure()
    page_heading(fig, "The search - probability of success of every method",
                 "POS_k = Σ_c ρ*_c·dA·(1 − exp(−z_c)), z_c the area swept over cell c (W·|Δp| spread by the deposit "
                 "kernel); Stone's bound: the most any allocation of the same swept area finds. k(POS ≥ p): the "
                 f"first {'step' if step_s is None else 'time'} reaching p ({'steps' if step_s is None else 'minutes'})."
                 " Ergodic: Mathew & Mezić's spectral metric (the SMC's basis).")
    plot_POS(results, ax=fig.add_axes((0.09, 0.42, 0.86, 0.41)), step_s=step_s)
    when = "k" if step_s is None else "t"
    header = ["method", "V_integral", "ergodic metric", "POS_K", "bound at K", f"{when}(POS ≥ 0.5)", f"{when}(POS ≥ 0.8)"]
    col_x = [0.05, 0.34, 0.45, 0.57, 0.66, 0.77, 0.88]
    align = ["left"] + ["right"] * 6
    draw_table(fig, 0.34, header, search_rows(results, step_s), col_x, fontsize=9, align=align)
    return fig


def schedule_segments(target: np.ndarray, phase: np.ndarray) -> list[tuple[int, int, int, int]]:
    """Maximal runs of constant (target, phase): (k_start, length, hole, phase), steps."""
    t, p = np.asarray(target), np.asarray(phase)
    change = np.flatnonzero((np.diff(t) != 0) | (np.diff(p) != 0)) + 1
    starts = np.concatenate([[0], change])
    ends = np.concatenate([change, [len(t)]])
    return [(int(a), int(b - a), int(t[a]), int(p[a])) for a, b in zip(starts, ends)]


def time_shares(target: np.ndarray, phase: np.ndarray, n_holes: int) -> tuple[np.ndarray, float]:
    """Fraction of steps 0..K with the whole team in each hole, and in transit."""
    t, p = np.asarray(target), np.asarray(phase)
    shares = np.array([np.mean((t == i) & (p == 1)) for i in range(1, n_holes + 1)])
    return shares, float(np.mean(p == 0))


def plot_timeline(result: RunResult, n_holes: int, ax=None, weights=None, step_s: float | None = None):
    """Which hole, when, for how long: a bar per dwell (team in the hole, solid) and per transit
    (light), coloured by the target hole; dwell bars wide enough carry their length in steps (in
    minutes, and the time axis too, with ``step_s`` seconds per step)."""
    ax, fig = _axes(ax, (8, 1.2))
    ax.set_yticks([])
    ax.tick_params(labelsize=7)
    ax.set_ylim(0, 1)
    if not result.ok:
        ax.set_xticks([])
        ax.text(0.01, 0.5, f"{result.label}: not available: {result.error}"[:160], fontsize=7,
                va="center", transform=ax.transAxes)
        return fig
    K = len(result.target) - 1
    ax.set_xlim(0, float(time_values(K + 1, step_s)))
    if not np.any(result.target):
        ax.text(0.01, 0.5, f"{result.label}: no schedule (no target hole; covers ρ* as a whole)", fontsize=8,
                va="center", transform=ax.transAxes)
        ax.set_title(result.label, fontsize=8, loc="left")
        return fig
    for k0, n, hole, ph in schedule_segments(result.target, result.phase):
        c = HOLE_COLOURS[(hole - 1) % len(HOLE_COLOURS)]
        t0, dt = float(time_values(k0, step_s)), float(time_values(n, step_s))
        if ph:
            ax.broken_barh([(t0, dt)], (0.1, 0.8), facecolors=c)
            if n > 0.035 * K:
                length = str(n) if step_s is None else f"{dt:.1f} min"
                ax.text(t0 + dt / 2, 0.5, f"{hole}: {length}", fontsize=6, ha="center", va="center", color="w")
        else:
            ax.broken_barh([(t0, dt)], (0.3, 0.4), facecolors=c, alpha=0.3)
    shares, transit = time_shares(result.target, result.phase, n_holes)
    parts = [f"hole {i + 1} {100 * s:.0f}%" + (f" (α {weights[i]:g})" if weights is not None else "")
             for i, s in enumerate(shares)]
    ax.set_title(f"{result.label}: time with the team in " + ", ".join(parts) + f"; in transit {100 * transit:.0f}%",
                 fontsize=8, loc="left")
    return fig


def timelines_page(results: list[RunResult], n_holes: int, weights, step_s: float | None = None) -> Figure:
    fig = new_figure()
    unit = "steps" if step_s is None else "minutes"
    page_heading(fig, "Schedules - which hole, when, for how long",
                 f"Solid: the whole team inside the target hole (dwell; label hole: {unit}); light: transit "
                 "toward it (some agents still outside). From each trace's target and phase arrays.")
    n = max(len(results), 1)
    top, bottom = 0.86, 0.08
    h = (top - bottom) / n
    for i, r in enumerate(results):
        ax = fig.add_axes((0.05, top - (i + 1) * h + 0.035, 0.92, h - 0.06))
        plot_timeline(r, n_holes, ax=ax, weights=weights, step_s=step_s)
        if i == n - 1:
            ax.set_xlabel(time_label(step_s), fontsize=8)
    handles = [Patch(color=HOLE_COLOURS[i % len(HOLE_COLOURS)], label=f"hole {i + 1}") for i in range(n_holes)]
    fig.legend(handles=handles, loc="upper right", ncol=n_holes, fontsize=8, bbox_to_anchor=(0.97, 0.975),
               frameon=False)
    return fig


# ---------------------------------------------------------------------------------------------
# Theorem 1
# ---------------------------------------------------------------------------------------------
THEOREM1_HEADER = ["#", "hole", "cycle", "start", "arrive", "depart", "h", "h'", "a", "a/(1-a)·h", "held",
                   "V start", "V depart", "V fell"]


def theorem1_visit_rows(result: RunResult, step_s: float | None = None) -> list[list[str]]:
    """One row per visit; with ``step_s`` every time (start, arrive, depart, h, h', the bound) in minutes."""
    def when(k):
        return str(k) if step_s is None else fmt(float(time_values(k, step_s)), 2)

    def span(steps):
        return fmt(steps, 1) if step_s is None or steps is None else fmt(float(time_values(steps, step_s)), 2)

    def bound(steps):   # past 10^7 (a → 1 at a run's start) in two digits, so that it keeps to its column
        t = steps if step_s is None or steps is None else float(time_values(steps, step_s))
        return f"{t:.2g}" if t is not None and math.isfinite(t) and abs(t) >= 1e7 else span(steps)

    rows = []
    V = result.V
    hole_visits = [v for v in result.summary["visits"] if v.get("kind", "hole") == "hole"]   # returns: no Theorem 1
    for n, v in enumerate(hole_visits, start=1):
        if v["complete"]:
            held = "yes" if v["theorem1_ok"] else "no"
            vd = V[v["depart"]]
            fell = "yes" if vd < V[v["start"]] else "no"
            depart = when(v["depart"])
        else:
            held, vd, fell, depart = "cut by K", None, "-", "-"
        if v.get("capped"):
            held += " (capped)"
        rows.append([str(n), str(v["hole"]), str(v["cycle"]), when(v["start"]),
                     "-" if v["arrive"] is None else when(v["arrive"]), depart, span(v["transit_steps"]),
                     span(v["dwell_steps"]), fmt(v["a"], 4), bound(v["theorem1_bound"]), held,
                     fmt(float(V[v["start"]]), 4), fmt(None if vd is None else float(vd), 4), fell])
    return rows


def theorem1_row_list(results: list[RunResult], step_s: float | None = None) -> list:
    """Every line of the Theorem 1 table: a section line per schedule, then one row per visit."""
    out = []
    for r in results:
        if not r.ok or not r.summary["visits"]:
            continue
        s = r.summary
        out.append(f"{r.label} (N = {r.spec.agents}): bound held at {s['theorem1_held']} of "
                   f"{s['theorem1_checked']} complete visits, {s['capped_visits']} capped")
        out.extend(theorem1_visit_rows(r, step_s))
    return out


def theorem1_pages(results: list[RunResult], rows_per_page: int = ROWS_PER_PAGE,
                   step_s: float | None = None) -> list[Figure]:
    rows = theorem1_row_list(results, step_s)
    if not rows:
        rows = ["no run with a schedule is available"]
    n_pages = math.ceil(len(rows) / rows_per_page)
    col_x = [0.04, 0.08, 0.12, 0.17, 0.23, 0.29, 0.36, 0.42, 0.48, 0.55, 0.63, 0.74, 0.82, 0.9]
    figs = []
    for p in range(n_pages):
        fig = new_figure()
        what = "steps" if step_s is None else \
            (f"times in minutes (every time of the table is minutes from the run's start: a step is {step_s:g} s)")
        page_heading(fig, f"Theorem 1 (eq. 9) per visit - page {p + 1} of {n_pages}",
                     f"h, h' = team-mean transit and dwell {what}; a = ∫_Ω2 ρ_k at the start of the transit; "
                     "held: h' > a/(1-a)·h. V fell: V at departure < V at the start of the transit "
                     "(the contraction Theorem 1 promises).")
        draw_table(fig, 0.86, THEOREM1_HEADER, rows[p * rows_per_page:(p + 1) * rows_per_page], col_x,
                   fontsize=7.5, row_h=0.0198)
        figs.append(fig)
    return figs


# ---------------------------------------------------------------------------------------------
# title and claims pages
# ---------------------------------------------------------------------------------------------
def text_page(title: str, blocks: list[tuple[str, list[str]]], fontsize: float = 8.5,
              subtitle: str = "") -> Figure:
    """A page of headed text blocks in two columns (monospace lines)."""
    fig = new_figure()
    page_heading(fig, title, subtitle)
    line_h = fontsize * 1.45 / 72 / PAGE[1]
    x, y = 0.04, 0.86
    for head, lines in blocks:
        need = (len(lines) + 1.6) * line_h
        if y - need < 0.04 and x < 0.5:
            x, y = 0.52, 0.86
        fig.text(x, y, head, fontsize=fontsize + 1, weight="bold", va="top")
        y -= line_h * 1.3
        for line in lines:
            fig.text(x + 0.01, y, line, fontsize=fontsize, va="top", family="DejaVu Sans Mono")
            y -= line_h
        y -= line_h * 0.6
    return fig


def claims_pages(claims, note: str = "") -> list[Figure]:
    """The claims, each with its measurement and verdict, on as many pages as they need (a claim is never
    split over two pages)."""
    def page(first: bool) -> Figure:
        fig = new_figure()
        page_heading(fig, "The paper's claims, and what this run measured" + ("" if first else " (continued)"),
                     "Every measurement comes from this report's own runs (the traces in the runs folder). "
                     + note)
        return fig

    figs = [page(True)]
    y = 0.85
    for n, c in enumerate(claims, start=1):
        claim, measured = wrap(c.claim, 120), wrap("measured: " + c.measured, 150)
        verdict = wrap("verdict: " + c.verdict, 140)
        height = 0.026 * len(claim) + 0.022 * len(measured) + 0.024 * len(verdict)
        if y - height < 0.06 and y < 0.85:   # below the footer's band: the next page
            figs.append(page(False))
            y = 0.85
        fig = figs[-1]
        good = c.verdict.startswith("reproduced")
        colour = "#1a7f37" if good else ("#9a6700" if c.verdict.startswith(("partly", "not measured"))
                                         else "#cf222e")
        fig.text(0.04, y, f"{n}.", fontsize=10, weight="bold", va="top")
        for line in claim:
            fig.text(0.065, y, line, fontsize=10, weight="bold", va="top")
            y -= 0.026
        for line in measured:
            fig.text(0.065, y, line, fontsize=8.5, va="top")
            y -= 0.022
        for line in verdict:
            fig.text(0.065, y, line, fontsize=9.5, weight="bold", va="top", color=colour)
            y -= 0.024
        y -= 0.02
    return figs


# ---------------------------------------------------------------------------------------------
# split teams
# ---------------------------------------------------------------------------------------------
def plot_sum_vs_team(series: list[tuple[str, list[RunResult]]], teams, ax=None):
    """Σ_k V_k against the team size N, one line per series (whole team vs split); missing runs skipped."""
    ax, fig = _axes(ax)
    for n, (label, results) in enumerate(series):
        pts = [(N, r.summary["V_integral"]) for N, r in zip(teams, results) if r.ok]
        if pts:
            ax.plot(*zip(*pts), marker="o", lw=1.0, ls=METHOD_STYLES[n % len(METHOD_STYLES)], label=label)
    ax.set_xticks(list(teams))
    ax.set_xlabel("team size N", fontsize=8)
    ax.set_ylabel("Σ_k V_k", fontsize=8)
    ax.set_title("(c) Σ V_k against N: the whole team vs split teams", fontsize=10)
    ax.grid(True, lw=0.3, alpha=0.5)
    ax.tick_params(labelsize=7)
    _legend_or_none(ax)
    return fig


def split_page(series: list[tuple[str, list[RunResult]]], teams, step_s: float | None = None) -> Figure:
    """Fig. 4 with split teams: Σ V against N for each series, and V_k of the split + MPC runs."""
    fig = new_figure()
    lines = ["Split teams (--split on): each agent its own hole schedule, Theorem 1 per agent. "
             "Same K and starts as Fig. 4; the whole team is Fig. 4's greedy runs."]
    for _, results in series:
        lines += [f"{r.label}: not available: {r.error}" for r in results if not r.ok]
    page_heading(fig, "Fig. 4 (continued) - split teams", "  ".join(lines))
    ax1, ax2 = fig.subplots(1, 2, gridspec_kw={"left": 0.09, "right": 0.97, "bottom": 0.1, "top": 0.82,
                                              "wspace": 0.22})
    plot_sum_vs_team(series, teams, ax=ax1)
    mpc = [r for label, results in series if "MPC" in label for r in results]
    plot_V(mpc, ax=ax2, title="(d) V_k of the split teams with the MPC, log scale", styles=True, step_s=step_s)
    return fig


def agent_timelines_page(result: RunResult, n_holes: int, step_s: float | None = None) -> Figure:
    """One timeline per agent of a split run: its own dwells (solid) and transits (light) by hole."""
    fig = new_figure()
    unit = "steps" if step_s is None else "minutes"
    page_heading(fig, f"Schedule per agent - {result.label}",
                 "Each agent's own target hole over the run (split team): solid while it is inside that hole, "
                 f"light in transit; dwell bars wide enough carry hole: {unit}.")
    if not result.ok or result.agent_target is None:
        fig.text(0.05, 0.8, f"{result.label}: not available: {result.error}", fontsize=8)
        return fig
    N = result.agent_target.shape[1]
    axes = fig.subplots(N, 1, gridspec_kw={"left": 0.06, "right": 0.97, "bottom": 0.08, "top": 0.84, "hspace": 0.9})
    for j, ax in enumerate(np.atleast_1d(axes)):
        agent = RunResult(result.spec, summary=result.summary, target=result.agent_target[:, j],
                          phase=result.agent_phase[:, j], V=result.V)
        plot_timeline(agent, n_holes, ax=ax, step_s=step_s)
        if j == N - 1 and step_s is not None:
            ax.set_xlabel(time_label(step_s), fontsize=8)
        ax.set_title(f"agent {j}: " + ax.get_title().split(": ", 1)[-1].replace("the team", "it"),
                     fontsize=8, loc="left")
    return fig


# ---------------------------------------------------------------------------------------------
# each agent's flight (a problem in real units)
# ---------------------------------------------------------------------------------------------
def flight_pages(results: list[RunResult], step_s: float | None, speeds=None,
                 rows_per_page: int = ROWS_PER_PAGE) -> list[Figure]:
    """Per run, each agent's flown distance and flight time (``geo.flight_rows``), as many pages as needed."""
    rows = flight_rows(results, step_s, speeds) or ["no run is available"]
    n_pages = math.ceil(len(rows) / rows_per_page)
    col_x = [0.05, 0.2, 0.32, 0.45, 0.59, 0.73]
    align = ["left"] + ["right"] * (len(col_x) - 1)
    step = "" if step_s is None else f" × {step_s:g} s"
    figs = []
    for p in range(n_pages):
        fig = new_figure()
        page_heading(fig, "Flights - each agent's flown distance and time" + (
            f" - page {p + 1} of {n_pages}" if n_pages > 1 else ""),
            "flown = Σ_k |p_(k+1) - p_k| over the agent's trace positions; airborne steps = the steps 1..K the "
            f"agent ends off the ground (its phase not 3, on the ground); flight time = airborne steps{step}; "
            "mean speed = flown / flight time.")
        draw_table(fig, 0.86, FLIGHT_HEADER, rows[p * rows_per_page:(p + 1) * rows_per_page], col_x,
                   fontsize=8.5, align=align)
        figs.append(fig)
    return figs


# ---------------------------------------------------------------------------------------------
# sorties (agents.endurance)
# ---------------------------------------------------------------------------------------------
#: agent_phase codes and their colours on the sortie timelines (0 transit, 1 in its hole, 2 returning, 3 ground)
PHASE_STYLE = ((0, "#9ecae1", "to a hole"), (1, "#2171b5", "in its hole"), (2, "#fd8d3c", "returning"),
               (3, "0.8", "on the ground"))
SORTIE_HEADER = ["run", "agent", "sortie", "takeoff", "land", "airborne", "reserve left", "within"]


def sortie_runs(results: list[RunResult]) -> list[RunResult]:
    """The runs that flew sorties (summary.json ``sorties``)."""
    return [r for r in results if r.ok and r.summary and r.summary.get("sorties")]


def sortie_rows(results: list[RunResult], step_s: float, budget_minutes=None) -> list:
    """One row per sortie of each run (summary.json ``sorties``): takeoff and landing in minutes, the
    airborne minutes, the reserve left at landing, and whether it flew within endurance − reserve
    (``budget_minutes``, per agent; the sortie's own airborne + reserve otherwise)."""
    rows = []
    for r in sortie_runs(results):
        rows.append(r.label)
        for s in r.summary["sorties"]:
            j = int(s["agent"])
            budget = None if budget_minutes is None else float(budget_minutes[j])
            within = "—" if budget is None else ("yes" if s["airborne_minutes"] <= budget + 1e-9 else "NO")
            rows.append(["", str(j), str(s["sortie"]), fmt(float(time_values(s["takeoff"], step_s)), 1),
                         fmt(float(time_values(s["land"], step_s)), 1), fmt(s["airborne_minutes"], 2),
                         fmt(s["reserve_minutes"], 2), within])
    return rows


def plot_sortie_lanes(result: RunResult, ax, step_s: float) -> None:
    """One lane per agent of ``result``: its phase at every step from the trace's agent_phase."""
    phase = np.asarray(result.agent_phase)
    minutes = time_values(np.arange(phase.shape[0] + 1), step_s)
    for j in range(phase.shape[1]):
        for code, colour, _ in PHASE_STYLE:
            on = np.concatenate(([False], phase[:, j] == code, [False]))
            starts = np.flatnonzero(on[1:] & ~on[:-1])
            ends = np.flatnonzero(~on[1:] & on[:-1])
            ax.broken_barh([(minutes[a], minutes[b] - minutes[a]) for a, b in zip(starts, ends)],
                           (j - 0.4, 0.8), color=colour, lw=0)
    ax.set_yticks(range(phase.shape[1]), [f"agent {j}" for j in range(phase.shape[1])], fontsize=7)
    ax.set_ylim(phase.shape[1] - 0.5, -0.5)
    ax.set_xlim(0, minutes[-1])
    ax.tick_params(labelsize=7)
    n = len(result.summary["sorties"])
    ground = np.sum(phase[1:] == 3, axis=0) * step_s / 60.0
    ax.set_title(f"{result.label}: {n} sorties; on the ground " + ", ".join(f"{g:.1f}" for g in ground) + " min",
                 fontsize=8, loc="left")


def sortie_pages(results: list[RunResult], step_s: float, budget_minutes=None,
                 rows_per_page: int = ROWS_PER_PAGE) -> list[Figure]:
    """The sorties of each run: every agent's phase over the mission (one lane each), then a table of each
    sortie's takeoff, landing, airborne minutes and reserve left (summary.json ``sorties``)."""
    runs = sortie_runs(results)
    if not runs:
        return []
    fig = new_figure()
    page_heading(fig, "Sorties - who flies when",
                 "Each agent's phase at every step (trace.npz agent_phase): to a hole, in its hole, returning to "
                 "land, on the ground; the title gives each agent's minutes on the ground.")
    top, bottom = 0.86, 0.1
    h = (top - bottom) / len(runs)
    for i, r in enumerate(runs):
        ax = fig.add_axes((0.1, top - (i + 1) * h + 0.04, 0.87, h - 0.07))
        plot_sortie_lanes(r, ax, step_s)
        if i == len(runs) - 1:
            ax.set_xlabel("minutes", fontsize=8)
    fig.legend(handles=[Patch(color=c, label=label) for _, c, label in PHASE_STYLE], loc="upper right", ncol=4,
               fontsize=8, bbox_to_anchor=(0.97, 0.975), frameon=False)
    figs = [fig]
    rows = sortie_rows(results, step_s, budget_minutes)
    n_pages = math.ceil(len(rows) / rows_per_page)
    col_x = [0.05, 0.36, 0.44, 0.54, 0.63, 0.73, 0.84, 0.93]
    align = ["left"] + ["right"] * (len(col_x) - 1)
    for p in range(n_pages):
        fig = new_figure()
        page_heading(fig, "Sorties - airborne time and reserve" + (
            f" - page {p + 1} of {n_pages}" if n_pages > 1 else ""),
            "Minutes from the mission's start (summary.json sorties). airborne = landing − takeoff; reserve left = "
            "endurance − airborne; within: airborne ≤ endurance − reserve.")
        draw_table(fig, 0.86, SORTIE_HEADER, rows[p * rows_per_page:(p + 1) * rows_per_page], col_x,
                   fontsize=8.5, align=align)
        figs.append(fig)
    return figs
