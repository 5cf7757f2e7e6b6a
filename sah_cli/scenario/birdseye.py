"""Bird's-eye PNG renders of a scenario: map, lights, expert ego, agents, goal, and a simulated run.

Everything goes through matplotlib's object-oriented API on an Agg canvas (no pyplot, no global
backend switch, never a window), so rendering is safe in workers and tests. The layers and the
palette are in :mod:`sah_cli.scenario.render`; this module lays out the view, stacks the layers
and adds the title, scale bar and legend.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import numpy as np
import shapely
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from mpl_toolkits.axes_grid1.anchored_artists import AnchoredSizeBar

from sah_cli.geometry import Array, arc_length, interpolate_polyline
from sah_cli.scenario.render import (BACKGROUND, DPI, FIGSIZE, OBSTACLE, Z_AGENTS, draw_agents, draw_ego,
                                     draw_goal, draw_map, draw_plan, draw_run, draw_sim_agents)
from sah_cli.scenario.scenario import Scenario
from sah_cli.types import Behavior, SahError

__all__ = ["render_many", "render_scenario", "scenario_figure"]


def _view_center(scenario: Scenario) -> Array:
    """Midpoint between the ego start and the point 40 % along the expert path."""
    path = scenario.ego[scenario.start_index:, :2]
    start = path[0]
    if len(path) < 2:
        return start.copy()
    s = arc_length(path)
    ahead = interpolate_polyline(path, s, 0.4 * s[-1])
    return 0.5 * (start + ahead)


def _check_inputs(scenario: Scenario, step: int | None, driven, collisions):
    t = scenario.num_steps
    if step is None:
        step = scenario.start_index
    if isinstance(step, bool) or not isinstance(step, int | np.integer):
        raise SahError(f"render: step must be an integer, got {step!r}")
    step = int(step)
    if not 0 <= step < t:
        raise SahError(f"render: step {step} is out of range [0, {t - 1}] for scenario {scenario.id}")
    if driven is not None:
        driven = np.asarray(driven, dtype=np.float64)
        if driven.ndim != 2 or driven.shape[1] < 2:
            raise SahError(f"render: driven must be a [K, 2+] array, got shape {driven.shape}")
    if collisions is not None:
        collisions = np.asarray(collisions, dtype=np.float64).reshape(-1, 2)
    return step, driven, collisions


_LEGEND_ORDER = (
    "ego (expert)", "expert path (1 s marks)", "ego history (2 s)", "ego (simulated)", "driven (simulated)",
    "plan at step (1 s marks)", "proposals", "collision",
    "goal", "goal lane", "obstacle point",
    "vehicle", "stopped vehicle", "pedestrian", "bicycle", "cone", "barrier", "c-zone sign", "object",
    "appears later", "agent future", "agent trail (2 s)", "light green", "light yellow", "light red", "light unknown",
    "drivable area", "intersection", "crosswalk", "car park / PUDO", "lane centerline",
)


def _wrap_title(title: str, width: int) -> list[str]:
    """Split a title at its '  ·  ' separators (then spaces) into lines of at most ~width chars."""
    sep = "  ·  "
    parts = title.split(sep)
    lines: list[str] = []
    for part in parts:
        if lines and len(lines[-1]) + len(sep) + len(part) <= width:
            lines[-1] += sep + part
        else:
            lines.append(part)
    return lines[:3]


def scenario_figure(
    scenario: Scenario,
    *,
    step: int | None = None,
    driven: np.ndarray | None = None,
    collisions: np.ndarray | None = None,
    title: str | None = None,
    radius: float = 70.0,
    sim_agents=None,
    sim_step: int | None = None,
    plan: np.ndarray | None = None,
    proposals: np.ndarray | None = None,
    center: np.ndarray | None = None,
) -> Figure:
    """Build the render of :func:`render_scenario` as a matplotlib ``Figure`` (Agg canvas, not saved).

    Raises:
        SahError: when ``step`` is outside the log or ``driven`` is not a ``[K, 2+]`` array.
    """
    if sim_agents is not None and sim_step is None:
        sim_step = max(0, (scenario.start_index if step is None else int(step)) - scenario.start_index)
    if sim_step is not None:
        n_sim = len(driven) if driven is not None else (
            sim_agents.states.shape[1] if sim_agents is not None else int(sim_step) + 1)
        if not 0 <= int(sim_step) < n_sim:
            raise SahError(f"render: sim_step {sim_step} is out of range [0, {n_sim - 1}]")
        sim_step = int(sim_step)
    plan = None if plan is None else np.asarray(plan, dtype=np.float64).reshape(-1, np.shape(plan)[-1])
    step, driven, collisions = _check_inputs(scenario, step, driven, collisions)
    if not radius > 0:
        raise SahError(f"render: radius must be positive, got {radius}")

    fig = Figure(figsize=FIGSIZE, dpi=DPI, facecolor="white")
    FigureCanvasAgg(fig)
    ax = fig.add_axes((0.085, 0.15, 0.89, 0.75))
    ax.set_facecolor(BACKGROUND)
    centre = _view_center(scenario) if center is None else np.asarray(center, dtype=np.float64)[:2]
    xmin, xmax = centre[0] - radius, centre[0] + radius
    ymin, ymax = centre[1] - radius, centre[1] + radius
    view = shapely.box(xmin, ymin, xmax, ymax)

    handles: dict = {}
    draw_map(ax, scenario, view, step, handles)
    if sim_agents is not None:
        draw_sim_agents(ax, sim_agents, sim_step, view, handles, dt=scenario.dt)
    else:
        draw_agents(ax, scenario, step, view, handles)
    if len(scenario.obstacle_points):
        pts = scenario.obstacle_points
        ax.scatter(pts[:, 0], pts[:, 1], marker="x", s=80, c=OBSTACLE, linewidths=1.8, alpha=0.9,
                   zorder=Z_AGENTS - 0.5)
        handles["obstacle point"] = Line2D([], [], ls="none", marker="x", ms=8, mec=OBSTACLE, mew=2.0)
    draw_goal(ax, scenario, view, handles)
    draw_plan(ax, plan, proposals, handles)
    draw_run(ax, driven, collisions, handles, box_row=sim_step)
    draw_ego(ax, scenario, step, handles)

    ax.set_xlim(xmin, xmax)
    ax.set_ylim(ymin, ymax)
    ax.set_aspect("equal", adjustable="box")
    ax.ticklabel_format(useOffset=False, style="plain")
    ax.tick_params(labelsize=7.5, length=3, color="#777777")
    for spine in ax.spines.values():
        spine.set_edgecolor("#777777")
    ax.set_xlabel("x [m]", fontsize=8.5)
    ax.set_ylabel("y [m]", fontsize=8.5)

    if title is None:
        title = f"{scenario.id}  ·  {scenario.type}  ·  {scenario.town}"
    t_rel = (step - scenario.start_index) * scenario.dt
    n_vis = int(scenario.agents.valid[:, step].sum()) if scenario.agents.num_agents else 0
    if sim_agents is not None:
        n_vis = int(sim_agents.valid[:, sim_step].sum()) if len(sim_agents.ids) else 0
    sub = (f"t = {t_rel:+.1f} s (step {step}/{scenario.num_steps - 1})  ·  {n_vis} agents  ·  "
           f"map {scenario.map.name}  ·  behaviour {Behavior(int(scenario.agent_behavior)).name.lower()}")
    lines = _wrap_title(title, 88)
    fig.text(0.5, 0.988, "\n".join(lines), ha="center", va="top", fontsize=11.5, weight="bold",
             linespacing=1.25)
    fig.text(0.5, 0.988 - 0.027 * len(lines) - 0.004, sub, ha="center", va="top", fontsize=8.5,
             color="#444444")

    bar = max(5.0, float(round(radius * 2.0 / 7.0 / 10.0) * 10.0))  # ~1/7 of the view, 20 m at r=70
    ax.add_artist(AnchoredSizeBar(ax.transData, bar, f"{bar:g} m", "lower left", pad=0.5, borderpad=0.6,
                                  sep=3, frameon=True, size_vertical=radius / 140.0, color="#222222",
                                  fontproperties={"size": 8}))
    if handles:
        rank = {k: i for i, k in enumerate(_LEGEND_ORDER)}
        keys = sorted(handles, key=lambda k: rank.get(k, len(rank)))
        fig.legend([handles[k] for k in keys], keys, loc="lower center",
                   bbox_to_anchor=(0.53, 0.0), ncol=5, fontsize=7.5, frameon=False, handlelength=2.2,
                   columnspacing=1.2, handletextpad=0.5, borderaxespad=0.4)
    return fig


def render_scenario(
    scenario: Scenario,
    path: Path,
    *,
    step: int | None = None,
    driven: np.ndarray | None = None,
    collisions: np.ndarray | None = None,
    title: str | None = None,
    radius: float = 70.0,
    sim_agents=None,
    sim_step: int | None = None,
    plan: np.ndarray | None = None,
    proposals: np.ndarray | None = None,
    center: np.ndarray | None = None,
) -> Path:
    """Write a bird's-eye PNG of ``scenario`` at log index ``step`` (default: the start, t = 0).

    Args:
        scenario: the scenario to draw.
        path: output PNG path (parent folders are created).
        step: log index of the agents, lights and ego box (``0 .. num_steps - 1``).
        driven: optional ``[K, 2+]`` simulated ego rear-axle path (x, y[, yaw, ...]) drawn over the
            expert path; with a yaw column its last pose is drawn as an outlined box.
        collisions: optional ``[M, 2]`` collision points, drawn as big red circles.
        title: figure title (default: id, type and town).
        radius: half-width of the square view [m].
        sim_agents: optional simulated agents (``AgentHistory``), drawn at ``sim_step`` instead
            of the log's agents; ``sim_step`` (a row of ``driven``, default ``step - 20``) also
            places the simulated ego box.
        plan, proposals: optional ``[K, 2+]`` planned poses and ``[P, K', 2+]`` proposals.
        center: optional ``[2]`` view centre (default: between the ego start and 40 % of its path).
    Returns:
        ``path``.
    Raises:
        SahError: when ``step`` is out of range or an option is malformed.
    """
    fig = scenario_figure(scenario, step=step, driven=driven, collisions=collisions, title=title,
                          radius=radius, sim_agents=sim_agents, sim_step=sim_step, plan=plan,
                          proposals=proposals, center=center)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png", dpi=DPI, facecolor=fig.get_facecolor())
    return path


def render_many(scenarios: Iterable[Scenario], out_dir: Path, **kwargs) -> list[Path]:
    """Render each scenario to ``<out_dir>/<id with '/' replaced by '__'>.png``; returns the paths."""
    out_dir = Path(out_dir)
    return [render_scenario(sc, out_dir / f"{sc.id.replace('/', '__')}.png", **kwargs) for sc in scenarios]
