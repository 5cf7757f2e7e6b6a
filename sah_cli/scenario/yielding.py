"""The expert driver's junction and give-way rules: red lights with a yellow dilemma zone, "don't
block the box", permissive offside turns that give way to oncoming traffic (gap acceptance),
interPlan's behaviours towards a merging ego, and what blocks a lane (stopped objects,
pedestrians on their walk) or only nudges traffic inside it.

:class:`Yielding` is a part of :class:`~sah_cli.scenario.driver.ExpertWorld` and works on its
state (the map, the vehicles, the statics and pedestrians, the light states).
"""

from __future__ import annotations

import numpy as np
import shapely

from sah_cli.geometry import Array, box_corners, project_points, smoothstep5
from sah_cli.scenario.actors import (
    BLOCKING_LATERAL,
    GIVE_WAY_COMMIT,
    GIVE_WAY_GAP,
    NUDGE_CLEARANCE,
    NUDGE_MIN_EDGE,
    Vehicle,
    lane_limit,
)
from sah_cli.types import Behavior, LightState, TurnKind

# the light states as plain ints: the stop-line check compares them for every vehicle and step, and
# an IntEnum member lookup goes through EnumType.__getattr__ (Python 3.11)
_GREEN, _YELLOW, _RED = int(LightState.GREEN), int(LightState.YELLOW), int(LightState.RED)


class Yielding:
    """Junction rules and lane blockers of :class:`~sah_cli.scenario.driver.ExpertWorld`."""

    # ------------------------------------------------------------------ precomputation
    def _connector_conflicts(self) -> dict[int, set[int]]:
        """Connector -> connectors whose polygons cross it, coming from another lane."""
        conns = [lane for lane in self.map.lanes.values() if lane.is_connector]
        out: dict[int, set[int]] = {c.id: set() for c in conns}
        if not conns:
            return out
        polys = [c.centerline for c in conns]
        lines = [shapely.LineString(c) for c in polys]
        tree = shapely.STRtree(lines)
        pairs = tree.query(lines, predicate="intersects")
        for a, b in zip(*pairs):
            if a == b:
                continue
            ca, cb = conns[a], conns[b]
            if set(ca.predecessors) & set(cb.predecessors):
                continue  # diverging from the same lane
            if set(ca.successors) & set(cb.successors):
                out[ca.id].add(cb.id)  # merging into the same lane
                continue
            out[ca.id].add(cb.id)
        return out

    def _give_way_table(self) -> dict[int, tuple[frozenset, frozenset]]:
        """Offside-turn connector -> (the connectors it gives way to, their approach lanes).

        An offside turn (left, or right where traffic drives on the left) on a signalised junction
        gives way to the straight and nearside-turn traffic of the other approaches whose paths it
        crosses or merges with; the signal plan makes these the oncoming ones."""
        offside = TurnKind.RIGHT if self.map.left_hand else TurnKind.LEFT
        out = {}
        for cid, others in self.conflicts.items():
            conn = self.map.lanes[cid]
            if conn.turn != offside or conn.light_group is None:
                continue
            prio = frozenset(o for o in others if self.map.lanes[o].turn != offside
                             and not set(self.map.lanes[o].predecessors) & set(conn.predecessors))
            if prio:
                approach = frozenset(p for o in prio for p in self.map.lanes[o].predecessors)
                out[cid] = (prio, approach)
        return out

    def _oncoming_near(self, i: int, conn: int, step: int) -> bool:
        """Whether oncoming priority traffic is in, or about to reach, the paths ``conn`` crosses."""
        prio, approach = self.give_way[conn]
        for j, vj in enumerate(self.vehs):
            if j == i or not vj.valid:
                continue
            lane = vj.path.lane_at(vj.s)
            if lane in prio:
                return True  # crossing the junction on a priority path right now
            if lane not in approach:
                continue
            k = vj.path.lanes.index(lane)
            nxt = vj.path.lanes[k + 1] if k + 1 < len(vj.path.lanes) else None
            if nxt not in prio:
                continue
            group = self.map.lanes[nxt].light_group
            state = self.lights[step, self.group_col[group]] if group is not None else _GREEN
            if state == _RED and nxt not in vj.committed:
                continue  # it will stop at its line
            dist = vj.path.lane_start[nxt] - (vj.s + vj.front)
            if dist > 90.0:
                continue
            if vj.v < 1.0:
                if state == _GREEN and dist < 8.0:
                    return True  # queued at the line on green: it goes first
                continue
            if dist / vj.v < GIVE_WAY_GAP:
                return True
        return False

    # ------------------------------------------------------------------ stop lines
    def _stop_line(self, i: int, veh: Vehicle, step: int) -> float | None:
        """Arc length on the path where vehicle ``i`` must stop, if any (front bumper)."""
        s_front = veh.s + veh.front
        for lid in veh.path.lanes:
            start = veh.path.lane_start[lid]
            if start > s_front + 60.0:
                break
            lane = self.map.lanes[lid]
            if not lane.is_connector or start + lane.length < veh.s:
                continue
            dist = start - s_front
            if dist < -0.5:
                continue  # already in the junction
            if lane.light_group is not None:
                state = self.lights[step, self.group_col[lane.light_group]]
                if lid not in veh.committed:
                    if state == _YELLOW:
                        if dist < veh.v**2 / (2 * 3.5) + 0.5:
                            veh.committed.add(lid)
                        else:
                            return start - 0.5
                    elif state == _RED:
                        return start - 0.5
            # conflicting traffic inside the junction, or no room behind the junction exit
            if dist < 15.0 and self._box_blocked(i, veh, lid):
                return start - 0.5
            # a permissive offside turn gives way to oncoming traffic, then commits
            if lid in self.give_way and lid not in veh.committed and dist < 15.0:
                if self._oncoming_near(i, lid, step):
                    return start - 0.5
                if dist < GIVE_WAY_COMMIT:
                    veh.committed.add(lid)
        return None

    def _box_blocked(self, i: int, veh: Vehicle, conn: int) -> bool:
        others = self.conflicts.get(conn, set())
        for j, vj in enumerate(self.vehs):
            if j == i or not vj.valid:
                continue
            if vj.path.lane_at(vj.s) in others:
                return True
            # a stopped queue right behind the exit
        exit_lanes = self.map.lanes[conn].successors
        for j, vj in enumerate(self.vehs):
            if j == i or not vj.valid or vj.v > 2.0:
                continue
            lane = vj.path.lane_at(vj.s)
            if lane in exit_lanes and vj.s - vj.path.lane_start[lane] - vj.back < veh.spec.length + 2.0:
                return True
        return False

    def _yield_ignores(self, veh: Vehicle, other: Vehicle, t: float) -> bool:
        """Whether ``veh`` ignores ``other`` as a lead: interPlan behaviours towards a merging ego."""
        if not other.spec.is_ego or not other.changing(t):
            return False
        b = veh.spec.behavior
        if b == Behavior.ASSERTIVE:
            return abs(other.lc_offset(t)) > 1.5
        if b == Behavior.MIXED:
            return abs(other.lc_offset(t)) > 1.5 and self.rng.random() < 0.5
        return False

    # ------------------------------------------------------------------ blockers
    def _static_occupancy(self) -> list[tuple[int, float, int]]:
        """(lane id, arc length of the object's nearest edge on that lane, static index) triples.

        Nudgeable objects that leave room in the lane go to ``self.nudges`` instead: lane id ->
        (first s, last s, edge distance from the centreline, side +1 left / -1 right, ramp length)."""
        occ = []
        for k, st in enumerate(self.statics):
            corners = box_corners(st.x, st.y, st.yaw, st.length, st.width)
            poly = shapely.Polygon(corners).buffer(0.3)
            for lid in self.map.lanes_in_box(*poly.bounds):
                lane = self.map.lanes[lid]
                if not lane.polygon.intersects(poly):
                    continue
                s, lat = project_points(lane.centerline, lane.s, corners)
                # an object blocks a lane when a car cannot squeeze past it inside the lane
                one_side = np.sign(lat).min() == np.sign(lat).max()
                edge = float(np.min(np.abs(lat)))
                if st.nudge and one_side and edge >= NUDGE_MIN_EDGE:
                    limit = lane_limit(lane)
                    self.nudges.setdefault(lid, []).append(
                        (float(s.min()), float(s.max()), edge, float(np.sign(lat[0])), max(12.0, 2.5 * limit)))
                    continue
                if edge > BLOCKING_LATERAL and one_side:
                    continue
                occ.append((lid, float(s.min()), k))
        return occ

    def _nudge_offset(self, veh: Vehicle, s: float) -> float:
        """Lateral offset [m] (positive left) that keeps ``veh`` clear of nudgeable objects on its
        path at rear-axle arc length ``s``: full from 1 m before its front reaches an object to 1 m
        after its rear has passed it, with quintic ramps before and after."""
        entries = self._nudge_cache.get(veh.path)
        if entries is None:
            entries = []
            for lid, items in self.nudges.items():
                off = veh.path.lane_start.get(lid)
                if off is None:
                    continue
                for s_lo, s_hi, edge, side, ramp in items:
                    entries.append((off + s_lo - veh.front - 1.0, off + s_hi + veh.back + 1.0, edge, side, ramp))
            self._nudge_cache[veh.path] = entries
        d = 0.0
        for lo, hi, edge, side, ramp in entries:
            amount = veh.spec.width / 2.0 + NUDGE_CLEARANCE - edge
            if amount <= 0.0 or s < lo - ramp or s > hi + ramp:
                continue
            u = float(smoothstep5((s - lo + ramp) / ramp)) - float(smoothstep5((s - hi) / ramp))
            d -= side * amount * u
        return d

    def _ped_table(self, m: int) -> tuple[Array, Array, list[tuple[int, Array]]]:
        """Pedestrian ``m``'s walk, sampled once: along-walk positions ``[K]`` of the samples, the
        walking direction, and for every lane the walk crosses the samples' arc lengths ``[K, 3]``
        on it (centre and +-0.9 m across) with ``inf`` where a sample lies outside the lane."""
        if m not in self._ped_tables:
            ped = self.peds[m]
            d = ped.end - ped.start
            length = float(np.linalg.norm(d))
            u = d / length if length > 1e-6 else np.array([1.0, 0.0])
            nrm = np.array([-u[1], u[0]])
            ws = np.arange(-1.4, length + 3.4 + 1e-9, 0.25)
            pts = ped.start[None, None] + ws[:, None, None] * u + np.array([-0.9, 0.0, 0.9])[None, :, None] * nrm
            walk = shapely.LineString([ped.start - 1.4 * u, ped.start + (length + 3.4) * u]).buffer(0.9)
            table = []
            for lid in self.map.lanes_in_box(*walk.bounds):
                lane = self.map.lanes[lid]
                if not lane.polygon.intersects(walk):
                    continue
                s, lat = project_points(lane.centerline, lane.s, pts.reshape(-1, 2))
                inside = (np.abs(lat) <= lane.width / 2) & (s >= 0.0) & (s <= lane.length)
                table.append((lid, np.where(inside, s, np.inf).reshape(-1, 3)))
            self._ped_tables[m] = (ws, u, table)
        return self._ped_tables[m]

    def _ped_occupancy(self, m: int, xy: Array) -> list[tuple]:
        """The lanes pedestrian ``m`` at ``xy`` blocks: the stretch from 0.5 m behind to 2.5 m ahead
        of it along its walk (about 2 s of walking), 0.9 m wide either side."""
        ws, u, table = self._ped_table(m)
        w = float(np.dot(xy - self.peds[m].start, u))
        win = (ws >= w - 1.4) & (ws <= w + 3.4)
        out = []
        for lid, s in table:
            s_win = s[win]
            if np.isfinite(s_win).any():
                out.append((lid, float(max(s_win.min(), 0.0)), 0.0, 0.0, -1000 - m, "ped"))
        return out
