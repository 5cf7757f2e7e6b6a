"""The layers of the bird's-eye renders (:mod:`sah_cli.scenario.birdseye`): the palette, sizes and
z-orders, and one drawing function per layer (map with lights, log agents, simulated agents, goal,
plan and proposals, expert and driven paths, ego), each adding batched collections to an axes.

Only map elements whose bounds meet the view are drawn, which keeps one render well under a second.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
import shapely
from matplotlib.collections import LineCollection, PathCollection, PolyCollection
from matplotlib.lines import Line2D
from matplotlib.patches import FancyArrow, Patch
from matplotlib.path import Path as MplPath
from matplotlib.patheffects import Stroke
from matplotlib.patheffects import Normal as NormalEffect
from shapely.geometry.polygon import orient

from sah_cli.geometry import Array, arc_length, box_corners, interpolate_heading, interpolate_polyline
from sah_cli.scenario.scenario import Scenario
from sah_cli.types import AgentType, Behavior, LightState, StateIdx, TurnKind

# Chrysler Pacifica (nuPlan's ego): the log is rear-axle referenced.
EGO_LENGTH = 5.176  # [m]
EGO_WIDTH = 2.297  # [m]
EGO_REAR_AXLE_TO_CENTER = 1.461  # [m]

FIGSIZE = (8.0, 8.0)  # [in]
DPI = 100

# ------------------------------------------------------------------ palette
BACKGROUND = "#e9e7e1"
DRIVABLE = "#a7abb1"
KERB = "#7c8088"
INTERSECTION = "#979ba2"
LANE_LINE = "#f4f4f4"
CENTERLINE = "#ffffff"
CROSSWALK_BASE = "#8e9299"
CROSSWALK_STRIPE = "#f7f7f7"
CARPARK = "#b9b2a6"
CARPARK_HATCH = "#857d70"
GOAL_LANE = "#2ca02c"
EGO = "#1456d8"
EGO_EDGE = "#0a2a6b"
DRIVEN = "#7b1fa2"
PLAN = "#00897b"
PROPOSAL = "#5f8f8a"
COLLISION = "#e00000"
OBSTACLE = "#d00000"
GOAL = "#ffc400"
STOPPED_EDGE = "#d62728"
LIGHT_COLOURS = {
    LightState.GREEN: "#1fbf3a",
    LightState.YELLOW: "#ffd000",
    LightState.RED: "#e3261f",
    LightState.UNKNOWN: "#8a8a8a",
}
AGENT_COLOURS = {
    AgentType.VEHICLE: "#f28e2b",
    AgentType.PEDESTRIAN: "#e0239b",
    AgentType.BICYCLE: "#12b5c9",
    AgentType.TRAFFIC_CONE: "#a3201f",
    AgentType.BARRIER: "#8c5a3c",
    AgentType.CZONE_SIGN: "#8c5a3c",
    AgentType.GENERIC_OBJECT: "#6b4a36",
}
AGENT_LABELS = {
    AgentType.VEHICLE: "vehicle",
    AgentType.PEDESTRIAN: "pedestrian",
    AgentType.BICYCLE: "bicycle",
    AgentType.TRAFFIC_CONE: "cone",
    AgentType.BARRIER: "barrier",
    AgentType.CZONE_SIGN: "c-zone sign",
    AgentType.GENERIC_OBJECT: "object",
}

ARROW_SPACING = 20.0  # [m] between direction chevrons on lane centerlines
MOVING_SPEED = 0.3  # [m/s] agents faster than this get a velocity arrow
HISTORY_S = 2.0  # [s] of ego history drawn

# z-orders, bottom to top
Z_DRIVABLE, Z_INTERSECTION, Z_CARPARK, Z_CROSSWALK, Z_GOAL_LANE = 1, 2, 2.5, 3, 3.5
Z_LANE_LINES, Z_CENTERLINES, Z_LIGHTS, Z_FUTURE, Z_EXPERT, Z_DRIVEN = 4, 4.5, 5, 6, 7, 7.5
Z_AGENTS, Z_EGO, Z_MARKERS = 8, 9, 10


# ------------------------------------------------------------------ shapely -> matplotlib
def _polygons(geom) -> list:
    """The polygons of a (multi-)polygon or collection, empty ones dropped."""
    if geom is None or geom.is_empty:
        return []
    if geom.geom_type == "Polygon":
        return [geom]
    if hasattr(geom, "geoms"):
        return [p for g in geom.geoms for p in _polygons(g)]
    return []


def _poly_path(poly) -> MplPath:
    """A compound matplotlib path of a polygon with its holes (CCW shell, CW holes: nonzero fill)."""
    poly = orient(poly, sign=1.0)
    rings = [np.asarray(poly.exterior.coords)[:, :2]]
    rings += [np.asarray(r.coords)[:, :2] for r in poly.interiors]
    verts = np.concatenate(rings)
    codes = np.full(len(verts), MplPath.LINETO, dtype=MplPath.code_type)
    k = 0
    for r in rings:
        codes[k] = MplPath.MOVETO
        codes[k + len(r) - 1] = MplPath.CLOSEPOLY
        k += len(r)
    return MplPath(verts, codes)


def _add_polys(ax, geoms: Iterable, **kw) -> PathCollection | None:
    """Draw polygons (with holes) as one batched collection."""
    paths = [_poly_path(p) for g in geoms for p in _polygons(g)]
    if not paths:
        return None
    coll = PathCollection(paths, **kw)
    coll.set_transform(ax.transData)
    ax.add_collection(coll, autolim=False)
    return coll


def _hatch_colour(colour: str) -> dict:
    """``hatchcolor=`` where this matplotlib has it (3.10+); older ones hatch in rcParams' colour."""
    return {"hatchcolor": colour} if hasattr(PathCollection, "set_hatchcolor") else {}


def _visible(polys: Iterable, view) -> list:
    polys = list(polys)
    if not polys:
        return []
    hit = shapely.intersects(np.asarray(polys, dtype=object), view)
    return [p for p, h in zip(polys, hit) if h]


# ------------------------------------------------------------------ helpers
def _ego_center(ego: Array) -> Array:
    """Box centres ``[..., 3]`` (x, y, yaw) of rear-axle ego states ``[..., >=3]``."""
    yaw = ego[..., StateIdx.YAW]
    out = np.stack([ego[..., StateIdx.X] + EGO_REAR_AXLE_TO_CENTER * np.cos(yaw),
                    ego[..., StateIdx.Y] + EGO_REAR_AXLE_TO_CENTER * np.sin(yaw), yaw], -1)
    return out


def _chevrons(lines: list[Array], size: float) -> np.ndarray:
    """Small direction triangles ``[K, 3, 2]`` spaced ~ARROW_SPACING along each polyline."""
    tris = []
    for xy in lines:
        s = arc_length(xy)
        if s[-1] < 2.0 * size:
            continue
        n = max(1, int(round(s[-1] / ARROW_SPACING)))
        q = (np.arange(n) + 0.5) * s[-1] / n
        p = interpolate_polyline(xy, s, q)
        d = np.diff(xy, axis=0)
        h = np.concatenate([np.arctan2(d[:, 1], d[:, 0]), [np.arctan2(d[-1, 1], d[-1, 0])]])
        yaw = interpolate_heading(h, s, q)
        c, sn = np.cos(yaw), np.sin(yaw)
        lon = np.array([size * 0.6, -size * 0.4, -size * 0.4])
        lat = np.array([0.0, size * 0.45, -size * 0.45])
        x = p[:, 0, None] + c[:, None] * lon - sn[:, None] * lat
        y = p[:, 1, None] + sn[:, None] * lon + c[:, None] * lat
        tris.append(np.stack([x, y], -1))
    return np.concatenate(tris) if tris else np.zeros((0, 3, 2))


def _zebra(poly, stripe: float = 0.5, gap: float = 0.55) -> list:
    """White bars across a crosswalk: rectangles perpendicular to its long axis, clipped to it."""
    rect = np.asarray(poly.minimum_rotated_rectangle.exterior.coords)[:4]
    e0, e1 = rect[1] - rect[0], rect[2] - rect[1]
    long_axis = e0 if np.linalg.norm(e0) >= np.linalg.norm(e1) else e1
    length = float(np.linalg.norm(long_axis))
    if length < 1e-6:
        return []
    u = long_axis / length
    v = np.array([-u[1], u[0]])
    c = np.asarray(poly.centroid.coords[0])
    across = float(np.abs((rect - c) @ v).max()) + 1.0
    half = 0.5 * length + 1.0
    bars = []
    for a in np.arange(-half, half, stripe + gap):
        p0 = c + u * a
        p1 = c + u * (a + stripe)
        bars.append(shapely.Polygon([p0 - v * across, p1 - v * across, p1 + v * across, p0 + v * across]))
    clipped = shapely.intersection(np.asarray(bars, dtype=object), poly)
    return [g for g in clipped if not g.is_empty]


# ------------------------------------------------------------------ drawing
def draw_map(ax, scenario: Scenario, view, step: int, handles: dict) -> None:
    rmap = scenario.map
    xmin, ymin, xmax, ymax = view.bounds
    lane_ids = rmap.lanes_in_box(xmin, ymin, xmax, ymax)
    lanes = [rmap.lanes[i] for i in lane_ids]
    normal = [ln for ln in lanes if not ln.is_connector]
    connectors = [ln for ln in lanes if ln.is_connector]
    inters = _visible(rmap.intersections.values(), view)
    carparks = _visible(rmap.carparks, view)
    extra = _visible(rmap.extra_drivable, view)
    crosswalks = _visible(rmap.crosswalks, view)

    # drivable area: union of the visible parts (tiny mitre buffer closes slivers between lanes)
    parts = [ln.polygon for ln in lanes] + inters + carparks + extra
    if parts:
        grown = shapely.buffer(np.asarray(parts, dtype=object), 0.05, join_style="mitre")
        area = shapely.union_all(grown).buffer(-0.05, join_style="mitre")
        area = area.intersection(view.buffer(5.0))
        _add_polys(ax, [area], facecolors=DRIVABLE, edgecolors=KERB, linewidths=0.9, zorder=Z_DRIVABLE)
        handles["drivable area"] = Patch(facecolor=DRIVABLE, edgecolor=KERB, lw=0.8)
    if inters:
        _add_polys(ax, inters, facecolors=INTERSECTION, edgecolors="none", zorder=Z_INTERSECTION)
        handles["intersection"] = Patch(facecolor=INTERSECTION, edgecolor="none")
    if carparks:
        _add_polys(ax, carparks, facecolors=CARPARK, edgecolors=CARPARK_HATCH, hatch="///",
                   linewidths=0.6, **_hatch_colour(CARPARK_HATCH), zorder=Z_CARPARK)
        handles["car park / PUDO"] = Patch(facecolor=CARPARK, edgecolor=CARPARK_HATCH, hatch="///", lw=0.6)
    if crosswalks:
        _add_polys(ax, crosswalks, facecolors=CROSSWALK_BASE, edgecolors="none", zorder=Z_CROSSWALK)
        bars = [b for cw in crosswalks for b in _zebra(cw)]
        _add_polys(ax, bars, facecolors=CROSSWALK_STRIPE, edgecolors="none", alpha=0.9,
                   zorder=Z_CROSSWALK + 0.1)
        handles["crosswalk"] = Patch(facecolor=CROSSWALK_BASE, edgecolor=CROSSWALK_STRIPE, hatch="||||",
                                     lw=0)

    goal_lanes = [rmap.lanes[i] for i in scenario.goal_lanes if i in rmap.lanes]
    goal_lanes = [ln for ln in goal_lanes if ln.polygon.intersects(view)]
    if goal_lanes:
        _add_polys(ax, [ln.polygon for ln in goal_lanes], facecolors=(*_rgb(GOAL_LANE), 0.28),
                   edgecolors=GOAL_LANE, linewidths=1.0, zorder=Z_GOAL_LANE)
        handles["goal lane"] = Patch(facecolor=(*_rgb(GOAL_LANE), 0.28), edgecolor=GOAL_LANE)

    # lane boundaries (lanes only: connectors would clutter the junction)
    bounds = [b for ln in normal for b in (ln.left_boundary, ln.right_boundary)]
    if bounds:
        ax.add_collection(LineCollection(bounds, colors=LANE_LINE, linewidths=0.7, alpha=0.9,
                                         zorder=Z_LANE_LINES), autolim=False)
    # centerlines: dashed, connectors fainter, with direction chevrons
    for group, alpha in ((normal, 0.55), (connectors, 0.28)):
        if not group:
            continue
        lines = [ln.centerline for ln in group]
        ax.add_collection(LineCollection(lines, colors=CENTERLINE, linewidths=0.6, alpha=alpha,
                                         linestyles=(0, (4, 4)), zorder=Z_CENTERLINES), autolim=False)
        tris = _chevrons(lines, size=float(np.clip((xmax - xmin) / 88.0, 0.8, 4.0)))  # 1.6 m at r=70
        if len(tris):
            ax.add_collection(PolyCollection(tris, facecolors=CENTERLINE, edgecolors="none",
                                             alpha=min(1.0, alpha + 0.2), zorder=Z_CENTERLINES),
                              autolim=False)
    if normal or connectors:
        handles["lane centerline"] = Line2D([], [], color="#8c9097", lw=1.0, ls=(0, (3, 2)))

    # traffic lights: a dot at the start of each signalled connector, coloured by its state
    states = scenario.light_state_at(step)
    lit = [ln for ln in connectors if ln.light_group is not None]
    if lit:
        st = np.array([states.get(int(ln.light_group), LightState.UNKNOWN) for ln in lit])
        go = np.isin(st, [LightState.GREEN, LightState.YELLOW])  # tint the movements that may go
        if go.any():
            ax.add_collection(LineCollection([lit[k].centerline for k in np.flatnonzero(go)],
                                             colors=[LIGHT_COLOURS[LightState(int(st[k]))]
                                                     for k in np.flatnonzero(go)],
                                             linewidths=1.2, alpha=0.5, zorder=Z_CENTERLINES + 0.1),
                              autolim=False)
        pts, pcols = _light_dots(lit, st)
        ax.scatter(pts[:, 0], pts[:, 1], s=30, c=pcols, edgecolors="#222222", linewidths=0.7,
                   zorder=Z_LIGHTS)
        for value in sorted(set(int(v) for v in st)):
            name = LightState(value).name.lower()
            handles[f"light {name}"] = Line2D([], [], ls="none", marker="o", ms=6,
                                              mfc=LIGHT_COLOURS[LightState(value)], mec="#222222", mew=0.7)


_TURN_ORDER = {TurnKind.LEFT: 0, TurnKind.UTURN: 1, TurnKind.STRAIGHT: 2, TurnKind.NONE: 2, TurnKind.RIGHT: 3}


def _light_dots(lit: list, st: np.ndarray) -> tuple[np.ndarray, list]:
    """Dot positions and colours: one dot per connector start; where connectors sharing a start
    show different states, their dots are spread across the lane (left turn leftmost) like a signal head."""
    groups: dict[tuple[int, int], list[int]] = {}
    for k, ln in enumerate(lit):
        key = tuple(np.round(ln.centerline[0] / 0.5).astype(int))
        groups.setdefault(key, []).append(k)
    pts, cols = [], []
    for members in groups.values():
        if len({int(st[k]) for k in members}) == 1:
            pts.append(lit[members[0]].centerline[0])
            cols.append(int(st[members[0]]))
            continue
        members = sorted(members, key=lambda k: (_TURN_ORDER.get(TurnKind(int(lit[k].turn)), 2), lit[k].id))
        start = np.mean([lit[k].centerline[0] for k in members], axis=0)
        d = lit[members[0]].centerline[1] - lit[members[0]].centerline[0]
        normal = np.array([-d[1], d[0]]) / max(np.linalg.norm(d), 1e-9)
        width = float(np.mean([lit[k].width for k in members]))
        offsets = np.linspace(0.32, -0.32, len(members)) * width
        for k, off in zip(members, offsets):
            pts.append(start + off * normal)
            cols.append(int(st[k]))
    order = np.argsort(-np.asarray(cols), kind="stable")  # red first, green on top
    return np.asarray(pts)[order], [LIGHT_COLOURS[LightState(cols[k])] for k in order]


def _rgb(colour: str) -> tuple[float, float, float]:
    colour = colour.lstrip("#")
    return tuple(int(colour[k:k + 2], 16) / 255.0 for k in (0, 2, 4))  # type: ignore[return-value]


def _darker(colour: str, f: float = 0.6) -> tuple[float, float, float]:
    return tuple(c * f for c in _rgb(colour))  # type: ignore[return-value]


def draw_agents(ax, scenario: Scenario, step: int, view, handles: dict) -> None:
    ag = scenario.agents
    if ag.num_agents == 0:
        return
    xmin, ymin, xmax, ymax = view.bounds
    margin = 10.0
    st = ag.states[:, step]
    valid = ag.valid[:, step].copy()
    inside = (st[:, 0] > xmin - margin) & (st[:, 0] < xmax + margin) & \
             (st[:, 1] > ymin - margin) & (st[:, 1] < ymax + margin)
    valid &= inside
    types = ag.types

    # future paths (from step on) as faint lines
    segs, seg_cols = [], []
    for i in range(ag.num_agents):
        if int(types[i]) not in (AgentType.VEHICLE, AgentType.PEDESTRIAN, AgentType.BICYCLE):
            continue
        mask = ag.valid[i, step:]
        if mask.sum() < 2:
            continue
        xy = ag.states[i, step:, :2][mask]
        if np.ptp(xy, axis=0).max() < 0.5:
            continue
        segs.append(xy)
        seg_cols.append(AGENT_COLOURS[AgentType(int(types[i]))])
    if segs:
        ax.add_collection(LineCollection(segs, colors=seg_cols, linewidths=0.9, alpha=0.45,
                                         zorder=Z_FUTURE), autolim=False)
        handles["agent future"] = Line2D([], [], color=AGENT_COLOURS[AgentType.VEHICLE], lw=0.9, alpha=0.6)

    # faint outline at the first valid position of agents that appear later (triggered pedestrians)
    later = ~ag.valid[:, step] & ag.valid[:, step:].any(axis=1)
    if later.any():
        idx = np.flatnonzero(later)
        first = step + np.argmax(ag.valid[idx, step:], axis=1)
        s0 = ag.states[idx, first]
        corners = box_corners(s0[:, 0], s0[:, 1], s0[:, 2], ag.size[idx, 0], ag.size[idx, 1])
        cols = [AGENT_COLOURS[AgentType(int(types[i]))] for i in idx]
        ax.add_collection(PolyCollection(corners, facecolors="none", edgecolors=cols, linewidths=1.1,
                                         linestyles=(0, (2, 1.5)), alpha=0.8, zorder=Z_AGENTS),
                          autolim=False)
        vru = np.isin(types[idx], [AgentType.PEDESTRIAN, AgentType.BICYCLE])
        if vru.any():
            ax.scatter(s0[vru, 0], s0[vru, 1], s=28, facecolors="none", edgecolors=np.array(cols)[vru],
                       linewidths=1.0, alpha=0.8, zorder=Z_AGENTS)
        handles["appears later"] = Patch(facecolor="none", edgecolor="#555555", ls=(0, (2, 1.5)), lw=1.0)

    if not valid.any():
        return
    idx = np.flatnonzero(valid)
    s = st[idx]
    corners = box_corners(s[:, 0], s[:, 1], s[:, 2], ag.size[idx, 0], ag.size[idx, 1])
    cols = [AGENT_COLOURS[AgentType(int(types[i]))] for i in idx]
    stopped = (ag.behavior[idx] == Behavior.STOPPED) & (types[idx] == AgentType.VEHICLE)
    edge = [_darker(c) for c in cols]
    normal = ~stopped
    if normal.any():
        ax.add_collection(PolyCollection(corners[normal], facecolors=np.array(cols)[normal],
                                         edgecolors=np.array(edge)[normal], linewidths=0.8,
                                         zorder=Z_AGENTS), autolim=False)
    if stopped.any():
        ax.add_collection(PolyCollection(corners[stopped], facecolors=np.array(cols)[stopped],
                                         edgecolors=STOPPED_EDGE, hatch="////", linewidths=1.6,
                                         **_hatch_colour(STOPPED_EDGE), zorder=Z_AGENTS), autolim=False)
        handles["stopped vehicle"] = Patch(facecolor=AGENT_COLOURS[AgentType.VEHICLE], edgecolor=STOPPED_EDGE,
                                           hatch="////", lw=1.4)
    # VRUs are tiny at this scale: add a dot so they stay visible
    vru = np.isin(types[idx], [AgentType.PEDESTRIAN, AgentType.BICYCLE])
    if vru.any():
        ax.scatter(s[vru, 0], s[vru, 1], s=22, c=np.array(cols)[vru], edgecolors=np.array(edge)[vru],
                   linewidths=0.6, zorder=Z_AGENTS + 0.1)
    # static objects too: a marker keeps a 0.4 m cone visible at 140 m across
    for at, marker in _STATIC_MARKERS.items():
        sel = types[idx] == at
        if sel.any():
            ax.scatter(s[sel, 0], s[sel, 1], s=24, marker=marker, c=AGENT_COLOURS[at],
                       edgecolors=_darker(AGENT_COLOURS[at], 0.5), linewidths=0.6, zorder=Z_AGENTS + 0.1)
    # velocity arrows (1 s ahead) for moving agents
    speed = np.hypot(s[:, 3], s[:, 4])
    moving = speed > MOVING_SPEED
    if moving.any():
        ax.quiver(s[moving, 0], s[moving, 1], s[moving, 3], s[moving, 4], angles="xy", scale_units="xy",
                  scale=1.0, color=np.array(edge)[moving], width=0.0028, headwidth=4.0, headlength=4.5,
                  headaxislength=4.0, zorder=Z_AGENTS + 0.2)
    for t in sorted(set(int(v) for v in types[idx])):
        at = AgentType(t)
        handles[AGENT_LABELS[at]] = Patch(facecolor=AGENT_COLOURS[at], edgecolor=_darker(AGENT_COLOURS[at]))


_STATIC_MARKERS = {AgentType.TRAFFIC_CONE: "^", AgentType.BARRIER: "s", AgentType.CZONE_SIGN: "p",
                   AgentType.GENERIC_OBJECT: "D"}


def draw_ego(ax, scenario: Scenario, step: int, handles: dict) -> None:
    ego = scenario.ego
    start = scenario.start_index
    # expert path from t = 0 to the end, dashed, with a marker every second
    path = ego[start:, :2]
    ax.plot(path[:, 0], path[:, 1], color=EGO, lw=1.6, ls=(0, (5, 3)), alpha=0.85, zorder=Z_EXPERT,
            solid_capstyle="round")
    every = max(1, int(round(1.0 / scenario.dt)))
    marks = path[every::every]
    if len(marks):
        ax.scatter(marks[:, 0], marks[:, 1], s=14, c="white", edgecolors=EGO, linewidths=1.1,
                   zorder=Z_EXPERT + 0.1)
    handles["expert path (1 s marks)"] = Line2D([], [], color=EGO, lw=1.6, ls=(0, (4, 2)), marker="o",
                                                ms=4, mfc="white", mec=EGO)
    # 2 s of history up to step
    h0 = max(0, step - int(round(HISTORY_S / scenario.dt)))
    hist = ego[h0:step + 1, :2]
    if len(hist) >= 2:
        ax.plot(hist[:, 0], hist[:, 1], color=EGO, lw=1.0, alpha=0.55, zorder=Z_EXPERT,
                solid_capstyle="round")
        handles["ego history (2 s)"] = Line2D([], [], color=EGO, lw=1.0, alpha=0.55)
    # the box and a heading tick from its centre to the front bumper
    cx, cy, yaw = _ego_center(ego[step])
    corners = box_corners(cx, cy, yaw, EGO_LENGTH, EGO_WIDTH)
    ax.add_collection(PolyCollection([corners], facecolors=EGO, edgecolors=EGO_EDGE, linewidths=1.2,
                                     zorder=Z_EGO), autolim=False)
    front = np.array([cx, cy]) + 0.5 * EGO_LENGTH * np.array([np.cos(yaw), np.sin(yaw)])
    ax.plot([cx, front[0]], [cy, front[1]], color="white", lw=1.6, zorder=Z_EGO + 0.1,
            solid_capstyle="butt")
    handles["ego (expert)"] = Patch(facecolor=EGO, edgecolor=EGO_EDGE)


def draw_goal(ax, scenario: Scenario, view, handles: dict) -> None:
    gx, gy, gyaw = (float(v) for v in scenario.goal)
    if not np.isfinite([gx, gy, gyaw]).all() or not view.buffer(5.0).contains(shapely.Point(gx, gy)):
        return
    ax.add_patch(FancyArrow(gx, gy, 5.0 * np.cos(gyaw), 5.0 * np.sin(gyaw), width=0.35, head_width=1.6,
                            head_length=1.6, length_includes_head=True, color="#1b1b1b",
                            zorder=Z_MARKERS))
    ax.scatter([gx], [gy], marker="*", s=260, c=GOAL, edgecolors="#1b1b1b", linewidths=1.0,
               zorder=Z_MARKERS + 0.1)
    handles["goal"] = Line2D([], [], ls="none", marker="*", ms=12, mfc=GOAL, mec="#1b1b1b")


def draw_run(ax, driven, collisions, handles: dict, box_row: int | None = None) -> None:
    if driven is not None and len(driven):
        halo = [Stroke(linewidth=4.6, foreground="white", alpha=0.85), NormalEffect()]
        ax.plot(driven[:, 0], driven[:, 1], color=DRIVEN, lw=2.6, zorder=Z_DRIVEN, solid_capstyle="round",
                solid_joinstyle="round", path_effects=halo)
        handles["driven (simulated)"] = Line2D([], [], color=DRIVEN, lw=2.6)
        if driven.shape[1] >= 3:
            c = _ego_center(driven[-1 if box_row is None else box_row])
            corners = box_corners(c[0], c[1], c[2], EGO_LENGTH, EGO_WIDTH)
            ax.add_collection(PolyCollection([corners], facecolors=(*_rgb(DRIVEN), 0.25), edgecolors=DRIVEN,
                                             linewidths=1.6, zorder=Z_DRIVEN + 0.1), autolim=False)
            if box_row is not None:  # a simulated run: heading tick and legend entry
                front = c[:2] + 0.5 * EGO_LENGTH * np.array([np.cos(c[2]), np.sin(c[2])])
                ax.plot([c[0], front[0]], [c[1], front[1]], color=DRIVEN, lw=1.6, zorder=Z_DRIVEN + 0.15,
                        solid_capstyle="butt")
                handles["ego (simulated)"] = Patch(facecolor=(*_rgb(DRIVEN), 0.25), edgecolor=DRIVEN, lw=1.4)
    if collisions is not None and len(collisions):
        ax.scatter(collisions[:, 0], collisions[:, 1], s=420, facecolors="none", edgecolors=COLLISION,
                   linewidths=2.6, zorder=Z_MARKERS + 0.5)
        ax.scatter(collisions[:, 0], collisions[:, 1], s=18, c=COLLISION, zorder=Z_MARKERS + 0.5)
        handles["collision"] = Line2D([], [], ls="none", marker="o", ms=11, mfc="none", mec=COLLISION,
                                      mew=2.2)


def draw_sim_agents(ax, agents, k: int, view, handles: dict, dt: float = 0.1) -> None:
    """Simulated agents (an ``AgentHistory``: ids, types, size, states [N, T, 5], valid [N, T]) at
    step ``k``, with their last 2 s as faint trails."""
    if len(agents.ids) == 0:
        return
    xmin, ymin, xmax, ymax = view.bounds
    margin = 10.0
    st = agents.states[:, k]
    types = agents.types
    inside = (st[:, 0] > xmin - margin) & (st[:, 0] < xmax + margin) & \
             (st[:, 1] > ymin - margin) & (st[:, 1] < ymax + margin)
    valid = agents.valid[:, k] & inside
    h0 = max(0, k - int(round(HISTORY_S / dt)))
    segs, seg_cols = [], []
    for i in np.flatnonzero(valid):
        if int(types[i]) not in (AgentType.VEHICLE, AgentType.PEDESTRIAN, AgentType.BICYCLE):
            continue
        xy = agents.states[i, h0:k + 1, :2][agents.valid[i, h0:k + 1]]
        if len(xy) >= 2 and np.ptp(xy, axis=0).max() >= 0.3:
            segs.append(xy)
            seg_cols.append(AGENT_COLOURS[AgentType(int(types[i]))])
    if segs:
        ax.add_collection(LineCollection(segs, colors=seg_cols, linewidths=1.4, alpha=0.55,
                                         zorder=Z_FUTURE), autolim=False)
        handles["agent trail (2 s)"] = Line2D([], [], color=AGENT_COLOURS[AgentType.VEHICLE], lw=1.4, alpha=0.6)
    if not valid.any():
        return
    idx = np.flatnonzero(valid)
    s = st[idx]
    corners = box_corners(s[:, 0], s[:, 1], s[:, 2], agents.size[idx, 0], agents.size[idx, 1])
    cols = [AGENT_COLOURS[AgentType(int(types[i]))] for i in idx]
    edge = [_darker(c) for c in cols]
    ax.add_collection(PolyCollection(corners, facecolors=cols, edgecolors=edge, linewidths=0.8,
                                     zorder=Z_AGENTS), autolim=False)
    vru = np.isin(types[idx], [AgentType.PEDESTRIAN, AgentType.BICYCLE])
    if vru.any():
        ax.scatter(s[vru, 0], s[vru, 1], s=22, c=np.array(cols)[vru], edgecolors=np.array(edge)[vru],
                   linewidths=0.6, zorder=Z_AGENTS + 0.1)
    for at, marker in _STATIC_MARKERS.items():
        sel = types[idx] == at
        if sel.any():
            ax.scatter(s[sel, 0], s[sel, 1], s=24, marker=marker, c=AGENT_COLOURS[at],
                       edgecolors=_darker(AGENT_COLOURS[at], 0.5), linewidths=0.6, zorder=Z_AGENTS + 0.1)
    moving = np.hypot(s[:, 3], s[:, 4]) > MOVING_SPEED
    if moving.any():
        ax.quiver(s[moving, 0], s[moving, 1], s[moving, 3], s[moving, 4], angles="xy", scale_units="xy",
                  scale=1.0, color=np.array(edge)[moving], width=0.0028, headwidth=4.0, headlength=4.5,
                  headaxislength=4.0, zorder=Z_AGENTS + 0.2)
    for t in sorted(set(int(v) for v in types[idx])):
        at = AgentType(t)
        handles[AGENT_LABELS[at]] = Patch(facecolor=AGENT_COLOURS[at], edgecolor=_darker(AGENT_COLOURS[at]))


def draw_plan(ax, plan, proposals, handles: dict) -> None:
    """A planned trajectory ``[K, 2+]`` (dots every second) and proposals ``[P, K', 2+]``."""
    if proposals is not None and len(proposals):
        segs = [np.asarray(p)[:, :2] for p in proposals if len(p) >= 2]
        if segs:
            ax.add_collection(LineCollection(segs, colors=PROPOSAL, linewidths=0.9, alpha=0.55,
                                             zorder=Z_DRIVEN - 0.2), autolim=False)
            handles["proposals"] = Line2D([], [], color=PROPOSAL, lw=0.9, alpha=0.7)
    if plan is not None and len(plan) >= 2:
        halo = [Stroke(linewidth=3.6, foreground="white", alpha=0.8), NormalEffect()]
        ax.plot(plan[:, 0], plan[:, 1], color=PLAN, lw=1.8, zorder=Z_DRIVEN + 0.3, path_effects=halo,
                solid_capstyle="round")
        ax.scatter(plan[10::10, 0], plan[10::10, 1], s=12, c=PLAN, edgecolors="white", linewidths=0.6,
                   zorder=Z_DRIVEN + 0.35)
        handles["plan at step (1 s marks)"] = Line2D([], [], color=PLAN, lw=1.8, marker="o", ms=3.5,
                                                     mec="white")
