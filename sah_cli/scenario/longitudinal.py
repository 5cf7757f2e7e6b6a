"""The expert driver's longitudinal model: IDM acceleration (per-driver parameters) towards a
desired speed read off a curvature speed envelope, behind the nearest lead on the path (vehicles,
objects, pedestrians, stop lines, the end of the path, the ego's wait before a bypass).

:class:`Longitudinal` is a part of :class:`~sah_cli.scenario.driver.ExpertWorld` and works on
its state.
"""

from __future__ import annotations

import math

import numpy as np

from sah_cli.geometry import Array, project_points, wrap_angle
from sah_cli.scenario.actors import MERGE_YIELD_MIN_GAP, UNPOSTED_LIMIT, Occupants, Vehicle

#: [m/s^2] a driver seeking a gap in the lane it must enter (VehicleSpec.seeks_gap) falls in behind
#: the nearest car there that it can match with this deceleration
SEEK_GAP_DECEL = 2.0
#: [s] the headway it keeps to that car while it waits for the gap behind the car to be safe
SEEK_HEADWAY = 0.9
#: [1/s^2], [1/s] the spring and damper gains of its gap keeping (0.55 rad/s, damping ratio 0.7)
SEEK_KP = 0.3
SEEK_KV = 0.77


def idm_accel(v: float, v0: float, gap: float, v_lead: float, p: dict) -> float:
    """IDM acceleration (exponent 4) of one driver; ``gap`` is the bumper-to-bumper distance.

    Scalar (the driver calls it once per vehicle and step): the operations of the former numpy
    form in the same order, the powers through C ``pow`` as numpy's float64 scalars did (``r * r``
    differs from ``pow(r, 2)`` in the last bit now and then), so the expert logs are bit for bit
    the same.
    """
    v0 = max(v0, 0.1)
    s_star = p["s0"] + max(v * p["T"] + v * (v - v_lead) / (2.0 * math.sqrt(p["a"] * p["b"])), 0.0)
    free = 1.0 - (v / v0) ** 4
    inter = (s_star / max(gap, 0.1)) ** 2
    return float(p["a"] * (free - inter))


class Longitudinal:
    """Speed envelope, IDM parameters and lead search of :class:`~sah_cli.scenario.driver.ExpertWorld`."""

    def _envelope(self, veh: Vehicle) -> Array:
        """Speed envelope [M] along the path: limit x factor, curvature, braking ahead (cached)."""
        key = (veh.path, veh.spec.params)  # the key holds the path, so its identity is never reused
        if key not in self._env_cache:
            self._env_cache[key] = self._compute_envelope(veh)
        return self._env_cache[key]

    def _compute_envelope(self, veh: Vehicle) -> Array:
        p = veh.path
        limit = np.where(np.isfinite(p.speed_limit), p.speed_limit, UNPOSTED_LIMIT) * veh.spec.params.speed_factor
        curve = np.sqrt(veh.spec.params.lat_acc_max / np.maximum(np.abs(p.curvature), 1e-4))
        allowed = np.minimum(limit, curve)
        b = 0.8 * veh.spec.params.b_comf
        # braking ahead: v_k^2 = min over j >= k of (allowed_j^2 + 2 b (s_j - s_k)), a reverse
        # cumulative minimum
        q = allowed**2 + 2.0 * b * p.s
        return np.sqrt(np.maximum(np.minimum.accumulate(q[::-1])[::-1] - 2.0 * b * p.s, 0.0))

    def _idm_params(self, veh: Vehicle) -> dict:
        p = veh.spec.params
        return {"s0": p.s0, "T": p.headway, "a": p.a_max, "b": p.b_comf}

    def _v0(self, veh: Vehicle, env: Array | None = None) -> float:
        """Desired speed: the speed envelope 1 s ahead (``env`` defaults to the vehicle's own)."""
        if env is None:
            env = self._env[veh.index]
        return float(np.interp(veh.s + veh.v * 1.0, veh.path.s, env))

    def _seek_accel(self, i: int, veh: Vehicle, occ: list[tuple], t: float) -> float:
        """The acceleration of a driver who must merge into a slower lane (``VehicleSpec.seeks_gap``),
        +inf when nothing there concerns it.

        It aims at the gap behind a car of that lane: the one beside it if there is one (it drops
        back behind it; a courteous follower of that car then widens the gap), else the nearest one
        ahead that it can match with SEEK_GAP_DECEL (it passes the nearer ones). A spring-damper on
        the distance to its place in that gap (its front SEEK_HEADWAY x its speed + 2 m behind the
        car's rear) and on the speed difference, floored at -SEEK_GAP_DECEL: it slows to that
        lane's speed gently, and MOBIL takes the gap once it is safe.
        """
        by_lane = occ.by_lane if isinstance(occ, Occupants) else Occupants(occ).by_lane
        best_s, best_gap, best_v = math.inf, math.inf, 0.0
        for side, s_side in self._merge_sides(veh, t):
            for _lane, s_in, v, back, owner, kind in by_lane.get(side, ()):
                if owner == i or kind != "veh" or owner < 0:
                    continue
                if s_in + self.vehs[owner].front <= s_side - veh.back:
                    continue  # wholly behind it
                gap = s_in - back - (s_side + veh.front)
                closing = max(veh.v - v, 0.0)
                if (gap <= 0.0 or closing * closing < 2.0 * SEEK_GAP_DECEL * gap) and s_in < best_s:
                    best_s, best_gap, best_v = s_in, gap, v
        if not math.isfinite(best_s):
            return math.inf
        error = best_gap - (2.0 + SEEK_HEADWAY * veh.v)
        return max(SEEK_KP * error + SEEK_KV * (best_v - veh.v), -SEEK_GAP_DECEL)

    def _lead(self, i: int, veh: Vehicle, occ: list[tuple], t: float, step: int) -> tuple[float, float]:
        """(gap, lead speed) of the nearest thing ahead on the path of vehicle ``i``."""
        best_gap, best_v = 1e9, 0.0
        s_front = veh.s + veh.front
        horizon = veh.s + max(80.0, veh.v * 6.0)
        bypassed = set()
        if veh.spec.is_ego and self.bypass is not None and self.bypass_accepted:
            bypassed = {-1 - k for k in self.bypass.obstacles} | {-1000 - m for m in self.bypass.pedestrians}
        by_lane = occ.by_lane if isinstance(occ, Occupants) else Occupants(occ).by_lane
        s_ego = veh.s
        for lane, off in veh.path.lane_start.items():
            if off > horizon:
                continue
            for _lane, s_in, v, back, owner, kind in by_lane.get(lane, ()):
                pos = off + s_in
                if owner == i or owner in bypassed:
                    continue
                if pos <= s_ego or pos > horizon:
                    continue
                gap = pos - back - s_front
                if kind == "merge":
                    # a courteous driver lets the waiting ego in, if it is still far enough behind
                    if veh.spec.yields_to_merge and MERGE_YIELD_MIN_GAP < gap < best_gap:
                        best_gap, best_v = gap, v
                elif kind == "veh" and owner >= 0:
                    vj = self.vehs[owner]
                    # a vehicle merging into this lane from the side counts once it is mostly in it
                    if gap < best_gap and not self._yield_ignores(veh, vj, t):
                        best_gap, best_v = gap, v
                elif gap < best_gap:
                    best_gap, best_v = gap, 0.0
        if bypassed and abs(self._bypass_offset(veh.s + veh.v)) > 0.3:
            # while passing through a same-direction side lane, also follow its traffic
            for sl in self.bypass.side_lanes:
                side = self.map.lanes[sl]
                if abs(wrap_angle(side.headings[0] - self.map.lanes[veh.path.lanes[0]].headings[0])) > 1.5:
                    continue
                s_side, _ = project_points(side.centerline, side.s, np.array([[veh.x, veh.y]]))
                for _lane, s_in, v, back, owner, kind in by_lane.get(sl, ()):
                    if owner == i or kind != "veh" or s_in <= s_side[0]:
                        continue
                    gap = s_in - back - (s_side[0] + veh.front)
                    if gap < best_gap:
                        best_gap, best_v = gap, v
        # traffic lights, blocked junction exits, conflicting traffic in the junction
        stop = self._stop_line(i, veh, step)
        if stop is not None and stop - s_front < best_gap:
            best_gap, best_v = stop - s_front, 0.0
        if veh.path.end_kind in ("blocked", "goal"):
            end_gap = veh.path.length - s_front
            if end_gap < best_gap:
                best_gap, best_v = end_gap, 0.0
        if veh.spec.is_ego and self.bypass is not None and not self.bypass_accepted and self.bypass_plan:
            # wait behind the obstacles (leaving room to pull out) until the pass is clear
            wait = self.bypass_plan[0] - 1.0 - veh.s
            if wait < best_gap:
                best_gap, best_v = max(wait, 0.0), 0.0
        return best_gap, best_v
