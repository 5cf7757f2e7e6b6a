"""The expert driver: a human-like traffic simulation that writes the scenario logs.

Every vehicle (the ego included) follows a :class:`LanePath` with IDM longitudinal control
(per-driver parameters), a curvature speed envelope (lateral acceleration below
``lat_acc_max``), red lights with a yellow dilemma-zone rule, "don't block the box", permissive
offside turns that give way to oncoming traffic (gap acceptance), yielding to pedestrians and
stopped obstacles, nudges inside the lane past kerbside objects that leave room, MOBIL lane
changes (mandatory ones for the route, optional ones for speed) executed as smooth 3-5 s lateral
transitions, and, for the ego, bypasses of
stopped obstacles (a nudge inside the lane, or a pass through the neighbour or oncoming lane
once a predictive check finds the gap clear). The reference it produces is tracked by a
kinematic bicycle, so every logged trajectory is physically feasible.

All vehicles are stepped together at 10 Hz; the per-step work is vectorised over vehicles where
it matters (lead search, envelopes, the bicycle).
"""

from __future__ import annotations

import math

import numpy as np

from sah_cli.geometry import Array, project_points
from sah_cli.map.model import RoadMap
from sah_cli.scenario.actors import (
    CENTER_FRAC,
    DT,
    EGO_DECEL_MAX,
    PACIFICA,
    BypassSpec,
    Occupants,
    PedestrianSpec,
    StaticSpec,
    Vehicle,
    VehicleSpec,
    WorldLog,
)
from sah_cli.scenario.lane_changes import LaneChanges
from sah_cli.scenario.longitudinal import Longitudinal, idm_accel
from sah_cli.scenario.paths import LanePath, build_path, follow_route
from sah_cli.scenario.yielding import Yielding
from sah_cli.types import EGO_STATE_DIM, StateIdx


#: [m/s^3] how fast the acceleration of a driver seeking a gap (VehicleSpec.seeks_gap) may change
#: (nuPlan's comfort bound on the longitudinal jerk is 4.13)
SEEK_JERK = 3.0


class ExpertWorld(Longitudinal, LaneChanges, Yielding):
    """Simulates vehicles, static objects and pedestrians on a map; see the module docstring.

    The longitudinal model is :class:`~sah_cli.scenario.longitudinal.Longitudinal`, the lane
    changes and bypasses :class:`~sah_cli.scenario.lane_changes.LaneChanges`, the junction rules
    and lane blockers :class:`~sah_cli.scenario.yielding.Yielding`; this class holds the state,
    the occupants and the lateral reference, steps everything and tracks the reference.
    """

    def __init__(self, road_map: RoadMap, vehicles: list[VehicleSpec], statics: list[StaticSpec],
                 pedestrians: list[PedestrianSpec], num_steps: int, light_states: np.ndarray,
                 rng: np.random.Generator, bypass: BypassSpec | None = None) -> None:
        self.map = road_map
        self.rng = rng
        self.T = num_steps
        self.statics = statics
        self.peds = pedestrians
        self.bypass = bypass
        self.bypass_plan: tuple[float, float, float, float] | None = None  # s0, s1, s2, s3 of the pass
        self.bypass_accepted = False
        self.lights = light_states
        self.group_col = {g: k for k, g in enumerate(road_map.light_groups)}
        self.lane_index = {lid: k for k, lid in enumerate(sorted(road_map.lanes))}
        self.conflicts = self._connector_conflicts()
        self.give_way = self._give_way_table()
        self.vehs: list[Vehicle] = []
        self._env_cache: dict = {}
        self._path_cache: dict = {}
        self._ped_tables: dict = {}  # pedestrian -> its walk sampled against the lanes it crosses
        for spec in vehicles:
            lanes, kind = follow_route(road_map, spec.lane, spec.route, 0.0)
            if kind == "exit" and spec.stop_at_end:
                kind = "goal"
            path = build_path(road_map, lanes, kind)
            s0 = path.lane_start[spec.lane] + spec.s
            veh = Vehicle(spec=spec, path=path, s=float(s0), v=float(spec.speed), index=len(self.vehs))
            xy = path.point(s0)
            veh.yaw = float(path.heading_at(s0))
            veh.x = float(xy[0]) - math.sin(veh.yaw) * spec.lateral
            veh.y = float(xy[1]) + math.cos(veh.yaw) * spec.lateral
            veh.lanes_used.append(spec.lane)
            self.vehs.append(veh)
        self._env = [self._envelope(v) for v in self.vehs]
        self.nudges: dict[int, list[tuple[float, float, float, float, float]]] = {}
        self._nudge_cache: dict = {}
        self.static_occ = self._static_occupancy()
        self._courteous = any(v.spec.yields_to_merge for v in self.vehs)

    # ------------------------------------------------------------------ helpers
    def _pos_on(self, path: LanePath, lane: int, s_in: float) -> float | None:
        off = path.lane_start.get(lane)
        return None if off is None else off + s_in

    def _occupants(self, t: float, step: int, ped_xy: Array, ped_on: np.ndarray) -> list[tuple]:
        """Everything that can be a lead: (lane, s_in_lane, speed, back_len, owner, kind)."""
        occ = []
        for j, vj in enumerate(self.vehs):
            if not vj.valid:
                continue
            lane = vj.path.lane_at(vj.s)
            s_in = vj.s - vj.path.lane_start[lane]
            occ.append((lane, s_in, vj.v, vj.back, j, "veh"))
            if vj.old_path is not None and vj.changing(t) and abs(vj.lc_offset(t)) > 0.6:
                so = vj.s + vj.old_ds
                lo = vj.old_path.lane_at(so)
                occ.append((lo, so - vj.old_path.lane_start[lo], vj.v, vj.back, j, "veh"))
            if vj.spec.is_ego and self.bypass is not None and self.bypass_accepted:
                d = self._bypass_offset(vj.s)
                if abs(d) > 1.0:
                    for sl in self.bypass.side_lanes:
                        sl_lane = self.map.lanes[sl]
                        s_side, _ = project_points(sl_lane.centerline, sl_lane.s, np.array([[vj.x, vj.y]]))
                        occ.append((sl, float(s_side[0]) - 3.0, 0.0, 0.0, j, "veh"))
        occ += self._merge_signal(t)
        for lid, s_in, k in self.static_occ:
            occ.append((lid, s_in, 0.0, 0.0, -1 - k, "static"))
        for m in np.flatnonzero(ped_on):
            occ += self._ped_occupancy(int(m), ped_xy[m])
        return Occupants(occ)

    def _merge_signal(self, t: float) -> list[tuple]:
        """The ego's wish to merge, seen by courteous drivers (:attr:`VehicleSpec.yields_to_merge`):
        while the ego needs a lane change for its route and is not yet changing, its position
        projected onto each neighbour lane that brings it closer to the route, as an occupant of
        kind ``"merge"`` (only courteous drivers follow it, see ``Longitudinal._lead``)."""
        if not self._courteous:
            return []
        ego = next((v for v in self.vehs if v.spec.is_ego), None)
        if ego is None:
            return []
        return [(side, s_side, ego.v, ego.back, ego.index, "merge") for side, s_side in self._merge_sides(ego, t)]

    def _merge_sides(self, veh: Vehicle, t: float) -> list[tuple[int, float]]:
        """(neighbour lane, the vehicle's rear axle projected onto its centreline) for each
        neighbour lane that brings ``veh`` closer to its route, while it needs a lane change and is
        not changing yet (and not in its 2 s of history); empty otherwise."""
        if not veh.valid or veh.changing(t) or t < 2.0:
            return []
        lane_id = veh.path.lane_at(veh.s)
        lane = self.map.lanes[lane_id]
        if lane.is_connector:
            return []
        n_cur = self._changes_needed(veh.spec, lane_id)
        if n_cur == 0:
            return []
        out = []
        for side in (lane.left, lane.right):
            if side is None or self._changes_needed(veh.spec, side) >= n_cur:
                continue
            sl = self.map.lanes[side]
            s_side, _ = project_points(sl.centerline, sl.s, np.array([[veh.x, veh.y]]))
            out.append((side, float(s_side[0])))
        return out

    def _lateral(self, veh: Vehicle, t: float, s: float) -> float:
        d = veh.lc_offset(t) + veh.spec.lateral
        if self.nudges:
            d += self._nudge_offset(veh, s)
        if veh.spec.is_ego and self.bypass_accepted:
            d += float(self._bypass_offset(s))
        return d

    def _reference(self, veh: Vehicle, t: float, s: float) -> tuple[float, float, float]:
        x, y, h = veh.path.point1(s)
        d = self._lateral(veh, t, s)
        return x - math.sin(h) * d, y + math.cos(h) * d, h

    # ------------------------------------------------------------------ main loop
    def run(self) -> WorldLog:
        T, n = self.T, len(self.vehs)
        npeds = len(self.peds)
        rec = np.zeros((n, T, 7))  # x, y, yaw, v, a, steer, valid
        ped_states = np.zeros((npeds, T, 5))
        ped_valid = np.zeros((npeds, T), bool)
        ped_started = np.full(npeds, -1.0)
        ego_i = next((k for k, v in enumerate(self.vehs) if v.spec.is_ego), None)
        ego_lane = np.zeros(T, np.int64)
        ego_s = np.zeros(T)
        trigger_s: dict = {}  # (id(path), pedestrian) -> (path, arc length of its start on the path)
        # each pedestrian's walk: its length and heading (constant over the run)
        walk_length = [float(np.linalg.norm(ped.end - ped.start)) for ped in self.peds]
        walk_heading = [float(np.arctan2(*(ped.end - ped.start)[::-1])) for ped in self.peds]
        for step in range(T):
            t = step * DT
            # pedestrians
            ped_xy = np.zeros((npeds, 2))
            ped_on = np.zeros(npeds, bool)
            for m, ped in enumerate(self.peds):
                if ped_started[m] < 0:
                    if ped.trigger_distance is not None and ego_i is not None:
                        ev = self.vehs[ego_i]
                        key = (id(ev.path), m)
                        if key not in trigger_s:
                            trigger_s[key] = (ev.path, float(project_points(ev.path.xy, ev.path.s,
                                                                            ped.start[None])[0][0]))
                        if trigger_s[key][1] - ev.s < ped.trigger_distance:
                            ped_started[m] = t
                    elif ped.trigger_distance is None and t >= ped.start_time:
                        ped_started[m] = t
                length, heading = walk_length[m], walk_heading[m]
                if ped_started[m] >= 0:
                    walked = min(ped.speed * (t - ped_started[m]), length)
                    ped_xy[m] = ped.start + (ped.end - ped.start) * (walked / max(length, 1e-6))
                    moving = walked < length
                    speed = ped.speed if moving else 0.0
                    ped_states[m, step] = [*ped_xy[m], heading, speed * np.cos(heading), speed * np.sin(heading)]
                    ped_valid[m, step] = True
                    ped_on[m] = True
                else:
                    ped_xy[m] = ped.start
                    if ped.trigger_distance is None:
                        ped_states[m, step] = [*ped.start, heading, 0, 0]
                        ped_valid[m, step] = True
                        ped_on[m] = True
            occ = self._occupants(t, step, ped_xy, ped_on)
            if ego_i is not None and self.bypass is not None and self.vehs[ego_i].valid:
                self._plan_bypass(self.vehs[ego_i])
            # decisions
            for i, veh in enumerate(self.vehs):
                # the ego reconsiders every 0.5 s, traffic every 1 s (staggered)
                period = 5 if veh.spec.is_ego else 10
                if veh.valid and veh.spec.cut_in is not None and not veh.cut_in_done:
                    self._cut_in(i, veh, occ, t)
                elif veh.valid and (step + i) % period == 0 and not (veh.spec.is_ego and self.bypass_plan):
                    self._mobil(i, veh, occ, t, step)
            acc = np.zeros(n)
            for i, veh in enumerate(self.vehs):
                if not veh.valid:
                    continue
                gap, v_lead = self._lead(i, veh, occ, t, step)
                v0 = self._v0(veh)
                if veh.slow_down is not None:  # a cut-in car slowing down gently after its change
                    t0, v_start, rate = veh.slow_down
                    v0 = max(v0, v_start - rate * (t - t0))
                a = idm_accel(veh.v, v0, gap, v_lead, self._idm_params(veh))
                if veh.spec.seeks_gap:
                    # it keeps a place in the other lane's gaps, and drives smoothly doing so: its
                    # acceleration changes by at most SEEK_JERK (before, during and after the merge)
                    a = min(a, self._seek_accel(i, veh, occ, t))
                    a = min(max(a, veh.a - SEEK_JERK * DT), veh.a + SEEK_JERK * DT)
                # the ego brakes like a careful driver (its log is scored for comfort); traffic can
                # brake harder
                acc[i] = min(max(a, -EGO_DECEL_MAX if veh.spec.is_ego else -6.0), veh.spec.params.a_max)
            # record, then integrate the reference and track it with the bicycle
            for i, veh in enumerate(self.vehs):
                rec[i, step] = [veh.x, veh.y, veh.yaw, veh.v, veh.a, veh.steer, float(veh.valid)]
                if i == ego_i:
                    ego_lane[step] = veh.path.lane_at(veh.s)
                    ego_s[step] = veh.s
                if not veh.valid:
                    continue
                v_new = max(0.0, veh.v + acc[i] * DT)
                veh.a = (v_new - veh.v) / DT
                s_new = veh.s + 0.5 * (veh.v + v_new) * DT
                veh.v = v_new
                veh.s = s_new
                lane_now = veh.path.lane_at(veh.s)
                if lane_now not in veh.lanes_used:
                    veh.lanes_used.append(lane_now)
                self._track(veh, t + DT)
                if veh.path.end_kind == "exit" and veh.s > veh.path.length - 0.5:
                    veh.valid = False
        # assemble
        ego = np.zeros((T, EGO_STATE_DIM))
        if ego_i is not None:
            r = rec[ego_i]
            L = PACIFICA["wheelbase"]
            ego[:, StateIdx.X], ego[:, StateIdx.Y], ego[:, StateIdx.YAW] = r[:, 0], r[:, 1], r[:, 2]
            ego[:, StateIdx.VX] = r[:, 3]
            ego[:, StateIdx.AX] = r[:, 4]
            ego[:, StateIdx.STEER] = r[:, 5]
            ego[:, StateIdx.STEER_RATE] = np.gradient(r[:, 5], DT)
            yaw_rate = r[:, 3] * np.tan(r[:, 5]) / L
            ego[:, StateIdx.YAW_RATE] = yaw_rate
            ego[:, StateIdx.YAW_ACC] = np.gradient(yaw_rate, DT)
            ego[:, StateIdx.AY] = r[:, 3] * yaw_rate
        others = [k for k in range(n) if k != ego_i]
        veh = np.zeros((len(others), T, 5))
        vvalid = np.zeros((len(others), T), bool)
        for m, k in enumerate(others):
            r = rec[k]
            c = CENTER_FRAC * self.vehs[k].spec.length
            veh[m, :, 0] = r[:, 0] + np.cos(r[:, 2]) * c
            veh[m, :, 1] = r[:, 1] + np.sin(r[:, 2]) * c
            veh[m, :, 2] = r[:, 2]
            veh[m, :, 3] = r[:, 3] * np.cos(r[:, 2])
            veh[m, :, 4] = r[:, 3] * np.sin(r[:, 2])
            vvalid[m] = r[:, 6] > 0.5
        return WorldLog(
            ego=ego, vehicles=veh, vehicle_valid=vvalid,
            vehicle_lanes=[tuple(self.vehs[k].lanes_used) for k in others],
            pedestrians=ped_states, pedestrian_valid=ped_valid,
            ego_lanes=tuple(self.vehs[ego_i].lanes_used) if ego_i is not None else (),
            ego_lane_per_step=ego_lane, ego_path_s=ego_s,
        )

    def _track(self, veh: Vehicle, t: float) -> None:
        """One bicycle step towards the reference pose at arc length ``veh.s`` (time ``t``)."""
        L = veh.spec.length * 0.6 if not veh.spec.is_ego else PACIFICA["wheelbase"]
        xr, yr, hr = self._reference(veh, t, veh.s)
        # heading of the reference includes the lateral manoeuvre
        xa, ya, _ = self._reference(veh, t + DT, veh.s + max(veh.v * DT, 0.05))
        moving_ref = math.hypot(xa - xr, ya - yr) > 0.02
        if moving_ref:
            hr = math.atan2(ya - yr, xa - xr)
        k_ref = veh.path.curvature1(veh.s)
        # steering law kappa = kappa_ref - k1 e_lat - k2 e_head, speed corrected by the along-track error
        dx, dy = veh.x - xr, veh.y - yr
        sh, ch = math.sin(hr), math.cos(hr)
        e_lat = -sh * dx + ch * dy
        e_lon = ch * dx + sh * dy
        e_head = math.remainder(veh.yaw - hr, math.tau)
        kappa = k_ref - 0.25 * e_lat - 1.2 * e_head
        steer = min(max(math.atan(L * kappa), -0.6), 0.6)
        v = max(veh.v - 0.8 * e_lon, 0.0)
        yaw_rate = v * math.tan(steer) / L
        h_mid = veh.yaw + 0.5 * yaw_rate * DT
        veh.x += v * math.cos(h_mid) * DT
        veh.y += v * math.sin(h_mid) * DT
        veh.yaw = math.remainder(veh.yaw + yaw_rate * DT, math.tau)
        veh.steer = steer
        if v < 0.05:
            # at standstill snap to the reference (no creeping error)
            veh.x, veh.y = xr, yr
            if moving_ref:
                veh.yaw = hr


def simulate(road_map: RoadMap, vehicles: list[VehicleSpec], statics: list[StaticSpec],
             pedestrians: list[PedestrianSpec], num_steps: int, light_states: np.ndarray,
             rng: np.random.Generator, bypass: BypassSpec | None = None) -> WorldLog:
    """Run the expert traffic simulation for ``num_steps`` steps of 0.1 s (see :class:`ExpertWorld`)."""
    return ExpertWorld(road_map, vehicles, statics, pedestrians, num_steps, light_states, rng, bypass).run()
