"""Procedural towns in the styles of nuPlan's four cities, deterministic from (town, seed).

A town is a jittered grid of junction nodes joined by two-way roads. Every street (grid row or
column) has a lane count and speed limit of its own; roads may bend (Pittsburgh) and some grid
links are missing, which makes T-junctions. Junctions where three or more roads meet are
signalised; opposing approaches share a phase (their offside turns are permissive: they give way
to the oncoming traffic, as at most junctions of nuPlan's cities), an approach with no opposite
has a phase of its own. Two-road nodes are unsignalised bends. Singapore drives on the left. Las
Vegas has pick-up/drop-off bays beside the nearside lane. Several roads carry a mid-block
crosswalk.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely
from shapely.geometry import MultiPoint, Polygon

from sah_cli.geometry import (
    Array,
    offset_polyline,
    polyline_headings,
    resample_polyline,
    wrap_angle,
)
from sah_cli.map.model import Lane, LightProgram, RoadMap, Roadblock
from sah_cli.types import TOWNS, SahError, TurnKind

TOWN_GENERATOR_VERSION = "towns-5"
SHOULDER = 0.7  # [m] paved gutter/shoulder beyond the outer lane boundaries (drivable)
JUNCTION_MARGIN = 8.0  # [m] junction mouth set back beyond the widest crossing road


@dataclass(frozen=True)
class TownStyle:
    """Parameters of one city style."""

    nx: int  # grid nodes along x
    ny: int
    spacing: tuple[float, float]  # [m] range of block lengths
    lanes: tuple[int, ...]  # lanes per direction, drawn per street
    speed: tuple[float, float]  # [m/s] speed-limit range, drawn per street
    lane_width: float  # [m]
    bend_amplitude: tuple[float, float]  # [m] lateral bend of a road (0 = straight)
    bend_prob: float
    drop_link_prob: float  # grid links removed (T-junctions)
    jitter: float  # [m] node position jitter
    left_hand: bool = False
    pudo_prob: float = 0.0
    midblock_crosswalk_prob: float = 0.3


STYLES: dict[str, TownStyle] = {
    "boston": TownStyle(5, 5, (120.0, 150.0), (1, 2), (11.0, 13.0), 3.3, (0.0, 0.0), 0.0, 0.08, 6.0),
    "pittsburgh": TownStyle(4, 4, (170.0, 220.0), (1, 2), (11.0, 15.0), 3.5, (18.0, 32.0), 0.6, 0.2, 10.0),
    "las_vegas": TownStyle(4, 3, (280.0, 360.0), (3, 4), (15.0, 20.0), 3.7, (0.0, 0.0), 0.0, 0.0, 0.0,
                           pudo_prob=0.5),
    "singapore": TownStyle(4, 4, (180.0, 230.0), (2, 3), (13.0, 17.0), 3.4, (8.0, 16.0), 0.3, 0.1, 6.0,
                           left_hand=True),
}

LANE_SPACING = 0.5  # [m] centerline sampling


def _bezier(p0: Array, h0: float, p3: Array, h3: float) -> Array:
    """Cubic Bezier from pose (p0, h0) to (p3, h3), resampled at LANE_SPACING."""
    dist = float(np.linalg.norm(p3 - p0))
    turn = abs(wrap_angle(h3 - h0))
    k = dist * (0.36 if turn < 0.3 else 0.5)
    p1 = p0 + k * np.array([np.cos(h0), np.sin(h0)])
    p2 = p3 - k * np.array([np.cos(h3), np.sin(h3)])
    u = np.linspace(0.0, 1.0, max(int(dist * 4), 8))[:, None]
    pts = (1 - u) ** 3 * p0 + 3 * (1 - u) ** 2 * u * p1 + 3 * (1 - u) * u**2 * p2 + u**3 * p3
    return resample_polyline(pts, LANE_SPACING)


class _Builder:
    """Accumulates lanes, roadblocks and polygons with running integer ids."""

    def __init__(self) -> None:
        self.lanes: dict[int, dict] = {}
        self.roadblocks: dict[int, Roadblock] = {}
        self.next_lane = 1
        self.next_rb = 10_000

    def add_lane(self, **kw) -> int:
        lid = self.next_lane
        self.next_lane += 1
        kw.setdefault("predecessors", [])
        kw.setdefault("successors", [])
        self.lanes[lid] = dict(id=lid, **kw)
        return lid

    def new_rb(self) -> int:
        rb = self.next_rb
        self.next_rb += 1
        return rb


def _street_params(rng: np.random.Generator, style: TownStyle, n: int) -> tuple[list[int], list[float]]:
    lanes = [int(rng.choice(style.lanes)) for _ in range(n)]
    speeds = [float(np.round(rng.uniform(*style.speed) * 2) / 2) for _ in range(n)]
    return lanes, speeds


def build_town(town: str, seed: int = 0) -> RoadMap:
    """Build the town ``town`` from ``seed`` (deterministic).

    Raises:
        SahError: unknown town.
    """
    if town not in STYLES:
        raise SahError(f"unknown town '{town}'; valid towns: {', '.join(TOWNS)}")
    style = STYLES[town]
    rng = np.random.default_rng([TOWNS.index(town), seed, 7])

    # 1. Nodes on a jittered grid.
    xs = np.concatenate([[0.0], np.cumsum(rng.uniform(*style.spacing, style.nx - 1))])
    ys = np.concatenate([[0.0], np.cumsum(rng.uniform(*style.spacing, style.ny - 1))])
    nodes = {}
    for i in range(style.nx):
        for j in range(style.ny):
            nodes[(i, j)] = np.array([xs[i], ys[j]]) + rng.uniform(-style.jitter, style.jitter, 2)
    col_lanes, col_speed = _street_params(rng, style, style.nx)  # vertical streets
    row_lanes, row_speed = _street_params(rng, style, style.ny)  # horizontal streets

    # 2. Links (drop some for T-junctions, keeping every node at degree >= 2).
    links = []
    for i in range(style.nx):
        for j in range(style.ny):
            if i + 1 < style.nx:
                links.append(((i, j), (i + 1, j), row_lanes[j], row_speed[j]))
            if j + 1 < style.ny:
                links.append(((i, j), (i, j + 1), col_lanes[i], col_speed[i]))
    degree = {n: 0 for n in nodes}
    for a, b, *_ in links:
        degree[a] += 1
        degree[b] += 1
    kept = []
    order = rng.permutation(len(links))
    drop = set()
    for k in order:
        a, b, *_ = links[k]
        if rng.random() < style.drop_link_prob and degree[a] > 2 and degree[b] > 2:
            # never drop a link on the outer ring (keeps the town connected and loop-shaped)
            on_ring = (a[0] == b[0] and a[0] in (0, style.nx - 1)) or (a[1] == b[1] and a[1] in (0, style.ny - 1))
            if not on_ring:
                drop.add(k)
                degree[a] -= 1
                degree[b] -= 1
    kept = [links[k] for k in range(len(links)) if k not in drop]

    w = style.lane_width
    bld = _Builder()
    # incident road ends per node: list of dicts (heading away from node, lanes in, lanes out, ...)
    ends: dict[tuple[int, int], list[dict]] = {n: [] for n in nodes}

    # junction radius per node: half of the widest crossing road plus a corner margin (8 m gives
    # right turns from the kerb lane a radius of about 10 m, as urban corners)
    half_width = {n: 0.0 for n in nodes}
    for a, b, nl, _ in kept:
        half_width[a] = max(half_width[a], nl * w)
        half_width[b] = max(half_width[b], nl * w)
    radius = {n: half_width[n] + JUNCTION_MARGIN for n in nodes}

    crosswalks: list[Polygon] = []
    carparks: list[Polygon] = []

    # 3. Roads: a reference line between junction mouths, lanes offset on either side.
    for a, b, nl, speed in kept:
        pa, pb = nodes[a], nodes[b]
        d = pb - pa
        length = float(np.linalg.norm(d))
        u_dir = d / length
        start = pa + u_dir * radius[a]
        end = pb - u_dir * radius[b]
        road_len = float(np.linalg.norm(end - start))
        uu = np.linspace(0.0, 1.0, max(int(road_len / LANE_SPACING), 2) + 1)
        ref = start[None] + uu[:, None] * (end - start)[None]
        if style.bend_prob > 0 and rng.random() < style.bend_prob:
            amp = rng.uniform(*style.bend_amplitude) * rng.choice([-1.0, 1.0])
            normal = np.array([-u_dir[1], u_dir[0]])
            ref = ref + (amp * np.sin(np.pi * uu) ** 2)[:, None] * normal[None]
        ref = resample_polyline(ref, LANE_SPACING)
        road_rbs = {}
        for direction in (+1, -1):
            line = ref if direction > 0 else ref[::-1]
            rb = bld.new_rb()
            ids = []
            # k = 0 is the lane next to the road centre (the offside lane)
            for k in range(nl):
                side = 1.0 if style.left_hand else -1.0  # lanes sit left (LHT) / right (RHT) of the centre
                c = offset_polyline(line, side * (k + 0.5) * w)
                inner = offset_polyline(line, side * k * w)
                outer = offset_polyline(line, side * (k + 1) * w)
                left_b, right_b = (outer, inner) if style.left_hand else (inner, outer)
                lid = bld.add_lane(centerline=c, left_boundary=left_b, right_boundary=right_b, width=w,
                                   speed_limit=speed, roadblock=rb, offside_rank=k)
                ids.append(lid)
            # order the roadblock's lanes from left of travel to right
            ordered = ids[::-1] if style.left_hand else ids
            bld.roadblocks[rb] = Roadblock(rb, tuple(ordered))
            for m, lid in enumerate(ordered):
                bld.lanes[lid]["left"] = ordered[m - 1] if m > 0 else None
                bld.lanes[lid]["right"] = ordered[m + 1] if m + 1 < len(ordered) else None
            road_rbs[direction] = (rb, ids)
        # oncoming lane of each offside lane
        off_f = road_rbs[+1][1][0]
        off_b = road_rbs[-1][1][0]
        bld.lanes[off_f]["oncoming"] = off_b
        bld.lanes[off_b]["oncoming"] = off_f
        # ends: at node a the -1 direction arrives, +1 leaves
        ends[a].append(dict(node_other=b, heading_out=float(polyline_headings(ref)[0]), arriving=road_rbs[-1],
                            leaving=road_rbs[+1], speed=speed, nl=nl))
        ends[b].append(dict(node_other=a, heading_out=float(polyline_headings(ref[::-1])[0]),
                            arriving=road_rbs[+1], leaving=road_rbs[-1], speed=speed, nl=nl))
        # mid-block crosswalk / pick-up-drop-off bay
        if road_len > 90 and rng.random() < style.midblock_crosswalk_prob:
            sm = road_len * rng.uniform(0.4, 0.6)
            crosswalks.append(_strip(ref, sm - 2.0, sm + 2.0, -nl * w - 0.5, nl * w + 0.5))
        if road_len > 150 and rng.random() < style.pudo_prob:
            sm = road_len * 0.5
            sgn = 1.0 if style.left_hand else -1.0
            lo, hi = sorted([sgn * nl * w, sgn * (nl * w + 3.0)])
            carparks.append(_strip(ref, sm - 35.0, sm + 35.0, lo, hi))

    # 4. Junctions: connectors for every approach x exit pair, lights on nodes of degree >= 3.
    intersections: dict[int, Polygon] = {}
    programs: dict[int, LightProgram] = {}
    next_group = 1
    for jn, (_node, node_ends) in enumerate(sorted(ends.items())):
        if len(node_ends) < 2:
            continue
        junction_id = jn + 1
        mouth_pts = []
        for e in node_ends:
            for lid in (*e["arriving"][1], *e["leaving"][1]):
                ln = bld.lanes[lid]
                mouth_pts += [ln["left_boundary"][-1] if lid in e["arriving"][1] else ln["left_boundary"][0],
                              ln["right_boundary"][-1] if lid in e["arriving"][1] else ln["right_boundary"][0]]
        poly = MultiPoint(np.array(mouth_pts)).convex_hull
        intersections[junction_id] = poly
        signalised = len(node_ends) >= 3
        groups, group_heading = [], {}
        has_straight, turn_count = {}, {}
        for e_in in node_ends:
            h_end = e_in["heading_out"] + np.pi  # arriving heading
            deltas = [float(wrap_angle(e_out["heading_out"] - h_end)) for e_out in node_ends if e_out is not e_in]
            has_straight[id(e_in)] = any(abs(dl) < np.radians(35) for dl in deltas)
            turn_count[id(e_in)] = sum(abs(dl) >= np.radians(35) for dl in deltas)
        for e_in in node_ends:
            group = None
            if signalised:
                group = next_group
                next_group += 1
                groups.append(group)
            in_rb, in_ids = e_in["arriving"]
            h_in = float(np.arctan2(*(np.array(bld.lanes[in_ids[0]]["centerline"][-1]) -
                                      np.array(bld.lanes[in_ids[0]]["centerline"][-3]))[::-1]))
            if group is not None:
                group_heading[group] = h_in
            for e_out in node_ends:
                if e_out is e_in:
                    continue
                out_rb, out_ids = e_out["leaving"]
                delta = float(wrap_angle(e_out["heading_out"] - h_in))
                if abs(delta) < np.radians(35):
                    turn = TurnKind.STRAIGHT
                elif delta > 0:
                    turn = TurnKind.LEFT
                else:
                    turn = TurnKind.RIGHT
                nearside_turn = TurnKind.LEFT if style.left_hand else TurnKind.RIGHT
                # in_ids / out_ids are ordered offside (k=0) -> nearside
                n_in, n_out = len(in_ids), len(out_ids)
                if turn == TurnKind.STRAIGHT:
                    pairs = [(in_ids[n_in - 1 - k], out_ids[n_out - 1 - k]) for k in range(min(n_in, n_out))]
                elif has_straight[id(e_in)]:
                    # one turning lane on each side; the others go straight
                    pairs = [(in_ids[-1], out_ids[-1])] if turn == nearside_turn else [(in_ids[0], out_ids[0])]
                else:
                    # no straight exit: share the lanes between the turns without crossing paths
                    n_turns = turn_count[id(e_in)]
                    n_use = n_in if n_turns == 1 else max(1, n_in // 2) if turn == nearside_turn else \
                        max(1, n_in - n_in // 2)
                    n_use = min(n_use, n_out) if n_turns == 1 else n_use
                    if turn == nearside_turn:
                        pairs = [(in_ids[n_in - 1 - k], out_ids[max(n_out - 1 - k, 0)]) for k in range(n_use)]
                    else:
                        pairs = [(in_ids[k], out_ids[min(k, n_out - 1)]) for k in range(n_use)]
                rb = bld.new_rb()
                conn_ids = []
                for li, lo in pairs:
                    a_ln, b_ln = bld.lanes[li], bld.lanes[lo]
                    p0, p3 = a_ln["centerline"][-1], b_ln["centerline"][0]
                    h0 = float(polyline_headings(a_ln["centerline"])[-1])
                    h3 = float(polyline_headings(b_ln["centerline"])[0])
                    c = _bezier(p0, h0, p3, h3)
                    cid = bld.add_lane(centerline=c, left_boundary=offset_polyline(c, w / 2),
                                       right_boundary=offset_polyline(c, -w / 2), width=w,
                                       speed_limit=min(a_ln["speed_limit"], b_ln["speed_limit"]), roadblock=rb,
                                       is_connector=True, turn=turn, light_group=group,
                                       intersection=junction_id, offside_rank=0)
                    a_ln["successors"].append(cid)
                    bld.lanes[cid]["predecessors"].append(li)
                    bld.lanes[cid]["successors"].append(lo)
                    b_ln["predecessors"].append(cid)
                    conn_ids.append(cid)
                bld.roadblocks[rb] = Roadblock(rb, tuple(conn_ids), is_connector=True, intersection=junction_id)
            if signalised:
                # crosswalk across the arriving and leaving lanes at the junction mouth
                ln0 = bld.lanes[in_ids[0]]
                p_end = np.asarray(ln0["centerline"][-1])
                h = h_in
                fwd = np.array([np.cos(h), np.sin(h)])
                lat = np.array([-fwd[1], fwd[0]])
                half = e_in["nl"] * w + 0.5
                centre_ref = p_end + lat * (0.5 * w) * (-1.0 if style.left_hand else 1.0)
                c0 = centre_ref + fwd * 0.8
                crosswalks.append(Polygon([c0 - lat * half, c0 + lat * half, c0 + lat * half + fwd * 3.5,
                                           c0 - lat * half + fwd * 3.5]))
        if signalised:
            phases = _opposing_phases(groups, group_heading)
            greens = tuple(float(rng.uniform(14.0, 22.0)) for _ in phases)
            prog = LightProgram(junction=junction_id, phases=phases, green_s=greens)
            programs[junction_id] = LightProgram(junction_id, prog.phases, greens,
                                                 offset_s=float(rng.uniform(0, prog.cycle_s)))

    lanes = {}
    for lid, kw in bld.lanes.items():
        kw = dict(kw)
        kw.pop("offside_rank", None)
        kw["predecessors"] = tuple(kw["predecessors"])
        kw["successors"] = tuple(kw["successors"])
        lanes[lid] = Lane(**kw)
    # the paved gutter/shoulder along each carriageway (nuPlan's road segments reach the kerb,
    # beyond the outer lane boundaries)
    shoulders = tuple(
        shapely.union_all([lanes[lid].polygon for lid in rb.lanes]).buffer(SHOULDER, join_style="mitre")
        for rb in bld.roadblocks.values() if not rb.is_connector)
    return RoadMap(name=f"{town}/{seed}", lanes=lanes, roadblocks=bld.roadblocks, intersections=intersections,
                   crosswalks=tuple(crosswalks), carparks=tuple(carparks), light_programs=programs,
                   left_hand=style.left_hand, extra_drivable=shoulders)


def _opposing_phases(groups: list[int], heading: dict[int, float]) -> tuple[tuple[int, ...], ...]:
    """Signal phases: approaches arriving from opposite directions (within 35 degrees) share one."""
    phases, used = [], set()
    for g in groups:
        if g in used:
            continue
        partner = next((o for o in groups if o != g and o not in used
                        and abs(float(wrap_angle(heading[o] - heading[g] - np.pi))) < np.radians(35)), None)
        phase = (g,) if partner is None else (g, partner)
        used.update(phase)
        phases.append(phase)
    return tuple(phases)


def _strip(ref: Array, s0: float, s1: float, lat0: float, lat1: float) -> Polygon:
    """Polygon covering arc lengths [s0, s1] and lateral offsets [lat0, lat1] of the line ``ref``."""
    from sah_cli.geometry import arc_length

    s = arc_length(ref)
    m = (s >= s0) & (s <= s1)
    seg = ref[m]
    if len(seg) < 2:
        seg = ref[:2]
    a = offset_polyline(seg, lat0)
    b = offset_polyline(seg, lat1)
    poly = Polygon(np.concatenate([a, b[::-1]]))
    return poly if poly.is_valid else shapely.make_valid(poly)
