"""The expert driver's lateral decisions: MOBIL lane changes (mandatory ones for the route and the
goal lanes, optional ones for speed) with a predictive check that nobody comes near over the
manoeuvre, and the ego's bypass of stopped obstacles (laid out once they are near, taken when
the pass is clear).

:class:`LaneChanges` is a part of :class:`~sah_cli.scenario.driver.ExpertWorld` and works on
its state.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from sah_cli.geometry import Array, box_corners, boxes_overlap, project_points, smoothstep5, wrap_angle
from sah_cli.scenario.actors import CENTER_FRAC, DT, Vehicle, VehicleSpec
from sah_cli.scenario.longitudinal import idm_accel
from sah_cli.scenario.paths import LanePath, build_path, follow_route
from sah_cli.types import Behavior


#: [m/s] a driver seeking a gap (VehicleSpec.seeks_gap) starts its merge only at this speed or more
SEEK_MIN_LC_SPEED = 2.0
#: [m / m] ... and spreads it over at least this much travel (at its current speed) per metre sideways
SEEK_TRAVEL_RATIO = 6.0


class LaneChanges:
    """Lane changes and bypasses of :class:`~sah_cli.scenario.driver.ExpertWorld`."""

    # ------------------------------------------------------------------ lane changes
    def _mobil(self, i: int, veh: Vehicle, occ: list[tuple], t: float, step: int) -> None:
        """Consider a lane change to either neighbour (MOBIL, with the route as a mandatory part)."""
        spec = veh.spec
        if not spec.lane_changes or veh.changing(t) or t - veh.last_lc < 4.0:
            return
        if spec.is_ego and t < 2.0 + DT:
            return  # the ego keeps its lane during the 2 s history: the scenario starts in that lane
        if spec.seeks_gap and veh.v < SEEK_MIN_LC_SPEED:
            return  # a merge into a slow queue rolls in: not a sideways move from standstill
        lane_id = veh.path.lane_at(veh.s)
        lane = self.map.lanes[lane_id]
        if lane.is_connector:
            return
        s_in = veh.s - veh.path.lane_start[lane_id]
        need = self._changes_needed(spec, lane_id) > 0
        # no lane change right before a junction, unless the route needs it (then even from standstill)
        if s_in > lane.length - (1.0 if need else 8.0):
            return
        if not need and not (spec.params.speed_lane_changes and (spec.overtakes or not spec.is_ego)):
            return
        gap, v_lead = self._lead(i, veh, occ, t, step)
        p = self._idm_params(veh)
        a_cur = idm_accel(veh.v, self._v0(veh), gap, v_lead, p)
        best = None
        n_cur = self._changes_needed(spec, lane_id)
        for side in (lane.left, lane.right):
            if side is None:
                continue
            new_path = self._route_path(spec, side)
            if new_path is None:
                continue
            n_new = self._changes_needed(spec, side)
            # a mandatory merge (route or goal lane) accepts the shorter, still safe, gaps that
            # drivers take in dense traffic: 0.6 x the headways, firmer braking of the new follower
            mandatory = n_new < n_cur
            s_new, lat = project_points(new_path.xy, new_path.s, np.array([[veh.x, veh.y]]))
            s_new = float(s_new[0])
            # incentive: own acceleration gain, politeness towards the new follower, route urgency
            tmp = Vehicle(spec=spec, path=new_path, s=s_new, v=veh.v, index=i)
            gap_n, v_n = self._lead(i, tmp, occ, t, step)
            a_new = idm_accel(veh.v, self._v0(tmp, self._envelope(tmp)), gap_n, v_n, p)
            if mandatory:
                p_m = dict(p, T=p["T"] * 0.6)
                a_new = idm_accel(veh.v, self._v0(tmp, self._envelope(tmp)), gap_n, v_n, p_m)
            follower = self._follower(i, new_path, s_new, occ)
            safe = gap_n > 1.0 + (0.2 if mandatory else 0.3) * veh.v
            a_f_new = a_f_old = 0.0
            if follower is not None:
                f_gap, fj = follower
                vf = self.vehs[fj]
                pf = self._idm_params(vf)
                if mandatory:
                    pf = dict(pf, T=pf["T"] * 0.6)
                a_f_new = idm_accel(vf.v, self._v0(vf), f_gap, veh.v, pf)
                a_f_old = float(vf.a)
                cautious = spec.is_ego and vf.spec.behavior == Behavior.CAUTIOUS
                b_safe = 3.0 if (cautious or mandatory) else 2.0
                safe &= a_f_new > -b_safe and f_gap > 1.0 + 0.2 * vf.v
            if not safe:
                continue
            incentive = a_new - a_cur + spec.params.politeness * (a_f_new - a_f_old)
            if mandatory:
                # a mandatory change (route or goal lane): taken whenever it is safe, i.e. the new
                # lead needs no more than firm braking
                incentive = 3.0 if a_new > -spec.params.b_comf * 1.5 else -1.0
            elif n_new > n_cur:
                incentive -= 5.0
            if incentive <= spec.params.lc_threshold or (best is not None and incentive <= best[0]):
                continue
            # the costly check last: nobody comes near over the whole manoeuvre
            margin = 0.5 if mandatory else 0.8
            if self._predict_clear(i, new_path, s_new, float(lat[0]), spec.params.lc_duration, margin):
                best = (incentive, new_path, s_new, float(lat[0]))
        if best is not None:
            _, new_path, s_new, lat = best
            duration = spec.params.lc_duration
            if spec.seeks_gap:
                # slow merges take longer: at least SEEK_TRAVEL_RATIO m of travel per m sideways
                duration = max(duration, SEEK_TRAVEL_RATIO * abs(lat) / veh.v)
            self._start_change(i, veh, new_path, s_new, lat, duration, t)

    def _start_change(self, i: int, veh: Vehicle, new_path: LanePath, s_new: float, lat: float,
                      duration: float, t: float) -> None:
        """Move vehicle ``i`` onto ``new_path`` at arc length ``s_new``, its lateral offset ``lat``
        from the new path decaying over ``duration`` seconds from time ``t`` (a lane change)."""
        veh.old_path, veh.old_ds = veh.path, veh.s - s_new
        veh.path, veh.s = new_path, s_new
        veh.lc_t0, veh.lc_d0, veh.lc_T, veh.last_lc = t, lat, duration, t
        veh.committed = set()
        veh.lanes_used.append(new_path.lanes[0])
        self._env[i] = self._envelope(veh)

    def _cut_in(self, i: int, veh: Vehicle, occ: list[tuple], t: float) -> None:
        """The scripted cut-in of :attr:`VehicleSpec.cut_in`: change into its lane once the time has
        come and the follower there is ``min_gap`` behind (checked every step until ``deadline``)."""
        cut = veh.spec.cut_in
        if t < cut.time - 1e-9:
            return
        lane_id = veh.path.lane_at(veh.s)
        if t > cut.deadline or self.map.lanes[lane_id].is_connector or cut.lane not in (
                self.map.lanes[lane_id].left, self.map.lanes[lane_id].right):
            veh.cut_in_done = True  # too late, or no longer beside the lane: it stays where it is
            return
        new_path = self._route_path(veh.spec, cut.lane)
        if new_path is None:
            veh.cut_in_done = True
            return
        s_new, lat = project_points(new_path.xy, new_path.s, np.array([[veh.x, veh.y]]))
        s_new = float(s_new[0])
        follower = self._follower(i, new_path, s_new, occ)
        if follower is not None and follower[0] < cut.min_gap:
            return
        veh.cut_in_done = True
        if cut.speed_factor is not None:
            veh.slow_down = (t, veh.v, cut.slow_rate)
            veh.spec = dataclasses.replace(veh.spec, params=dataclasses.replace(veh.spec.params,
                                                                                speed_factor=cut.speed_factor))
        self._start_change(i, veh, new_path, s_new, float(lat[0]), cut.duration, t)

    def _route_path(self, spec: VehicleSpec, lane: int) -> LanePath | None:
        """The path from ``lane`` along ``spec.route`` (cached; None when the lane is off the route)."""
        key = (tuple(spec.route), lane, spec.stop_at_end)
        if key not in self._path_cache:
            try:
                lanes, kind = follow_route(self.map, lane, spec.route, 0.0)
            except ValueError:
                self._path_cache[key] = None
            else:
                if kind == "exit" and spec.stop_at_end:
                    kind = "goal"
                self._path_cache[key] = build_path(self.map, lanes, kind)
        return self._path_cache[key]

    def _changes_needed(self, spec: VehicleSpec, lane: int) -> int:
        """Lane changes from ``lane`` to a lane of the same roadblock from which the route goes on
        (and, with ``target_lanes``, reaches one of them); 0 when ``lane`` itself is fine."""
        key = ("need", tuple(spec.route), spec.target_lanes, lane)
        if key in self._path_cache:
            return self._path_cache[key]

        def good(lid: int) -> bool:
            path = self._route_path(spec, lid)
            if path is None:
                return False
            if spec.target_lanes and not any(x in spec.target_lanes for x in path.lanes):
                return False
            return path.end_kind != "blocked" or len(path.lanes) > 1
        frontier, seen, depth = [lane], {lane}, 0
        result = 9
        while frontier and depth < 6:
            if any(good(x) for x in frontier):
                result = depth
                break
            nxt = []
            for x in frontier:
                for nb in (self.map.lanes[x].left, self.map.lanes[x].right):
                    if nb is not None and nb not in seen:
                        seen.add(nb)
                        nxt.append(nb)
            frontier, depth = nxt, depth + 1
        self._path_cache[key] = result
        return result

    def _follower(self, i: int, path: LanePath, s: float, occ: list[tuple]) -> tuple[float, int] | None:
        best = None
        veh_back = self.vehs[i].back
        for lane, s_in, _v, _back, owner, kind in occ:
            if kind != "veh" or owner == i or owner < 0:
                continue
            pos = self._pos_on(path, lane, s_in)
            if pos is None or pos > s:
                continue
            gap = (s - veh_back) - (pos + self.vehs[owner].front)
            if best is None or gap < best[0]:
                best = (gap, owner)
        return best

    def _predict_clear(self, i: int, new_path: LanePath, s_new: float, d0: float, duration: float,
                       margin: float = 0.8) -> bool:
        """Constant-speed prediction of everyone over a lane change: no box comes within ``margin``."""
        veh = self.vehs[i]
        ts = np.arange(0.5, duration + 1.01, 0.5)
        s_i = s_new + veh.v * ts
        xy = new_path.point(s_i)
        h = new_path.heading_at(s_i)
        d = d0 * (1.0 - smoothstep5(np.clip(ts / duration, 0, 1)))
        xy = xy + d[:, None] * np.stack([-np.sin(h), np.cos(h)], -1)
        return self._clear_of_others(i, ts, xy, h, margin)

    def _clear_of_others(self, i: int, ts: Array, xy: Array, h: Array, margin: float) -> bool:
        """Whether the predicted rear-axle poses (``xy`` [K, 2], ``h`` [K] at times ``ts``) of vehicle
        ``i`` keep ``margin`` metres from every other road user predicted at constant speed along its
        path. Followers behind ``i`` on its own path are left out (they react to it)."""
        veh = self.vehs[i]
        c = CENTER_FRAC * veh.spec.length
        # Shape: (K, 4, 2) the inflated boxes over the prediction horizon.
        own = box_corners(xy[:, 0] + np.cos(h) * c, xy[:, 1] + np.sin(h) * c, h,
                          veh.spec.length + 2 * margin, veh.spec.width + 2 * margin)
        # only road users that can get within reach of the predicted poses over the horizon
        reach = float(np.max(np.hypot(xy[:, 0] - veh.x, xy[:, 1] - veh.y))) + 15.0
        horizon = float(ts[-1])
        boxes = []
        cands = []
        for j, vj in enumerate(self.vehs):
            if j == i or not vj.valid or math.hypot(vj.x - veh.x, vj.y - veh.y) > reach + vj.v * horizon:
                continue
            lane_j = vj.path.lane_at(vj.s)
            pos = self._pos_on(veh.path, lane_j, vj.s - vj.path.lane_start[lane_j])
            if pos is not None and pos < veh.s and not vj.changing(ts[0]):
                continue
            cands.append(j)
        # one projection of every candidate onto the path of ``i``
        s_proj = (project_points(veh.path.xy, veh.path.s, np.array([[self.vehs[j].x, self.vehs[j].y]
                                                                   for j in cands]))[0] if cands else [])
        for j, sp in zip(cands, s_proj):
            vj = self.vehs[j]
            # side-lane traffic far enough behind brakes for the manoeuvre (it sees the ego in its lane)
            heading_gap = abs(wrap_angle(vj.yaw - veh.yaw))
            if heading_gap < 0.5 and sp + vj.front + vj.v * 1.2 + 6.0 < veh.s - veh.back:
                continue
            sj = vj.s + vj.v * ts
            pj = vj.path.point(sj)
            hj = vj.path.heading_at(sj)
            cj = CENTER_FRAC * vj.spec.length
            boxes.append(box_corners(pj[:, 0] + np.cos(hj) * cj, pj[:, 1] + np.sin(hj) * cj, hj,
                                     vj.spec.length, vj.spec.width))
        bypassed = set(self.bypass.obstacles) if (veh.spec.is_ego and self.bypass is not None) else set()
        for k, st in enumerate(self.statics):
            if k not in bypassed and np.hypot(st.x - veh.x, st.y - veh.y) < reach:
                boxes.append(np.repeat(box_corners(st.x, st.y, st.yaw, st.length, st.width)[None], len(ts), 0))
        if not boxes:
            return True
        # Shape: (J, K, 4, 2) against (1, K, 4, 2).
        return not boxes_overlap(own[None], np.stack(boxes)).any()

    # ------------------------------------------------------------------ bypass
    def _plan_bypass(self, veh: Vehicle) -> None:
        """Lay out the ego's pass of its obstacles once they are within 70 m, then wait for a gap."""
        bp = self.bypass
        if self.bypass_plan is None:
            s_obs = []
            for lid, s_in, k in self.static_occ:
                if k in bp.obstacles:
                    pos = self._pos_on(veh.path, lid, s_in)
                    if pos is not None:
                        s_obs.append(pos)
            if not s_obs:
                return
            first = min(s_obs)
            if first - veh.s > 70.0:
                return
            # the far end of the obstacle group along the path
            far = first
            for k in bp.obstacles:
                st = self.statics[k]
                sp, _ = project_points(veh.path.xy, veh.path.s, box_corners(st.x, st.y, st.yaw, st.length, st.width))
                far = max(far, float(sp.max()))
            ramp = float(np.clip(veh.v * 3.0, 14.0, 35.0))
            s1 = first - veh.front - bp.margin
            s0 = s1 - ramp
            if s0 < veh.s + 2.0:
                s0 = veh.s + 2.0
                s1 = max(s0 + 10.0, s1)
            s2 = far + veh.back + bp.margin
            s3 = s2 + ramp
            self.bypass_plan = (s0, s1, s2, s3)
        if not self.bypass_accepted:
            s0, s1, s2, s3 = self.bypass_plan
            if veh.s > s0 + 0.5:
                # stopped behind the obstacle: re-plan the pull-out from here
                s0 = veh.s + 1.0
                s1 = max(s1, s0 + 10.0)
                self.bypass_plan = (s0, s1, s2, s3)
            if s0 - veh.s < 25.0 and self._bypass_clear(veh):
                self.bypass_accepted = True

    def _bypass_clear(self, veh: Vehicle) -> bool:
        """The pass is clear when nobody predicted at constant speed comes near the ego while it
        accelerates through the planned pass (plus 2 s)."""
        s0, s1, s2, s3 = self.bypass_plan
        a, v_max = veh.spec.params.a_max, max(self._v0(veh), 4.0)
        ts = np.arange(0.5, 30.01, 0.5)
        v = np.minimum(veh.v + a * ts, v_max)
        s = veh.s + np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * 0.5)]) + veh.v * 0.5
        k_end = int(np.searchsorted(s, s3)) + 4
        ts, s = ts[:k_end], s[:k_end]
        xy = veh.path.point(s)
        h = veh.path.heading_at(s)
        d = self._bypass_offset(s)
        xy = xy + d[:, None] * np.stack([-np.sin(h), np.cos(h)], -1)
        return self._clear_of_others(veh.index, ts, xy, h, margin=1.0)

    def _bypass_offset(self, s: float | Array) -> Array:
        if self.bypass_plan is None:
            return np.zeros_like(np.asarray(s, dtype=float))
        s0, s1, s2, s3 = self.bypass_plan
        up = smoothstep5((np.asarray(s) - s0) / max(s1 - s0, 1e-3))
        down = smoothstep5((np.asarray(s) - s2) / max(s3 - s2, 1e-3))
        return self.bypass.offset * (up - down)
