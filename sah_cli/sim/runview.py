"""A closed-loop run seen from above: the contacts between the ego and the agents, and a
bird's-eye PNG of the run over its scenario (from a :class:`SimRun` or a :class:`SimLog`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import shapely

from sah_cli.geometry import box_corners, boxes_overlap
from sah_cli.scenario.scenario import Scenario
from sah_cli.sim.simlog import COLLISION_RADIUS, SimLog
from sah_cli.sim.types import PACIFICA, SimRun, rear_axle_to_center
from sah_cli.types import SahError, StateIdx

__all__ = ["SimCollision", "find_collisions", "render_sim_run"]


@dataclass(frozen=True)
class SimCollision:
    """The start of a contact between the ego box and an agent box.

    Attributes:
        step: simulation step of the first overlap.
        agent_id, agent_type: the other party.
        xy: ``[2]`` centroid of the overlap of the two boxes.
        at_fault: looks like the ego's fault (a rough reading of nuPlan's rule, for choosing
            what to draw, not a metric): the ego moves and hits the agent with its front half,
            or hits an agent that stands still.
    """

    step: int
    agent_id: int
    agent_type: int
    xy: tuple[float, float]
    at_fault: bool


_MOVING = 0.05  # [m/s]


def find_collisions(run: SimRun | SimLog) -> list[SimCollision]:
    """Every contact between the simulated ego and the simulated agents, in step order."""
    ego_c = rear_axle_to_center(run.ego, PACIFICA)
    ego_box = box_corners(ego_c[:, 0], ego_c[:, 1], ego_c[:, 2], PACIFICA.length, PACIFICA.width)  # [T, 4, 2]
    ag = run.agents
    if len(ag.ids) == 0:
        return []
    st = ag.states
    boxes = box_corners(st[..., 0], st[..., 1], st[..., 2], ag.size[:, 0, None], ag.size[:, 1, None])  # [N,T,4,2]
    finite = np.isfinite(boxes).all((-1, -2)) & np.isfinite(ego_box).all((-1, -2))[None, :]
    hit = boxes_overlap(np.where(finite[..., None, None], boxes, 0.0), ego_box[None]) & ag.valid & finite
    start = hit & ~np.concatenate([np.zeros((len(ag.ids), 1), bool), hit[:, :-1]], axis=1)
    out = []
    for i, k in sorted(zip(*np.nonzero(start)), key=lambda ik: (ik[1], ik[0])):
        inter = shapely.Polygon(ego_box[k]).intersection(shapely.Polygon(boxes[i, k]))
        c = inter.centroid if not inter.is_empty else shapely.Point(*st[i, k, :2])
        xy = (float(c.x), float(c.y))
        yaw = ego_c[k, 2]
        lon = (xy[0] - ego_c[k, 0]) * math.cos(yaw) + (xy[1] - ego_c[k, 1]) * math.sin(yaw)
        ego_moving = abs(float(run.ego[k, StateIdx.VX])) > _MOVING
        agent_still = math.hypot(st[i, k, 3], st[i, k, 4]) <= _MOVING
        out.append(SimCollision(int(k), int(ag.ids[i]), int(ag.types[i]), xy,
                                bool(ego_moving and (lon > 0.0 or agent_still))))
    return out


def render_sim_run(scenario: Scenario, run_or_log, path: Path, *, step: int | None = None,
                   trajectory=None, title: str | None = None, radius: float | None = None) -> Path:
    """Write a bird's-eye PNG of a simulated run over its scenario.

    Draws the driven path over the expert's, the simulated agents, the ego box at ``step`` and
    the expert's box at the same time, the planned trajectory and proposals at ``step`` (when
    known) and a red circle where the ego box first overlaps each agent box.

    Args:
        scenario: the scenario that was run.
        run_or_log: a :class:`SimRun`, a ``(SimRun, RunInfo)`` pair as ``run_scenario`` returns
            it (the trajectories are used when kept), or a :class:`SimLog`.
        path: output PNG path.
        step: simulation step to draw (0 = t = 0). Default: the first collision that looks
            at fault, else the last step.
        trajectory: ``[K, 2+]`` poses to draw as the plan at ``step``; default: the planner's
            trajectory at ``step`` (at the last step: the last call's) when the run carries it,
            with its proposals; ``False``: none.
        title: figure title (default: scenario id, planner, the step's reason).
        radius: half-width of the view [m] (default: a 35 m close-up centred on the contact when
            ``step`` is a collision's first step, else fits the driven and expert paths).

    Returns:
        ``path``.

    Raises:
        SahError: ``step`` out of range, or the run does not belong to the scenario.
    """
    from sah_cli.scenario.birdseye import render_scenario

    info = None
    if isinstance(run_or_log, tuple):
        run_or_log, info = run_or_log
    if isinstance(run_or_log, SimLog):
        log = run_or_log
        digest = log.metadata.get("scenario", {}).get("digest")
        if digest != scenario.digest:
            raise SahError(f"render_sim_run: {log.path} is a run of scenario "
                           f"{log.metadata.get('scenario', {}).get('id')} (digest {digest}), not of {scenario.id}")
        run = log.to_run()
        trajs, props = log.trajectories, log.proposals
        planner_name = str(log.metadata.get("planner", ""))
    elif isinstance(run_or_log, SimRun):
        run = run_or_log
        kept = list(info.trajectories) if info is not None else []
        trajs = [tr.states[:, :3] for tr in kept]
        props = [None if tr.proposals is None else np.asarray(tr.proposals) for tr in kept]
        planner_name = ""
    else:
        raise SahError(f"render_sim_run: expected a SimRun or a SimLog, got {type(run_or_log).__name__}")
    T = run.num_steps
    if T + scenario.start_index > scenario.num_steps:
        raise SahError(f"render_sim_run: the run has {T} steps, scenario {scenario.id} only "
                       f"{scenario.num_steps - scenario.start_index}")
    collisions = find_collisions(run)
    reason = ""
    if step is None:
        fault = [c for c in collisions if c.at_fault]
        step = fault[0].step if fault else T - 1
        reason = "first at-fault-looking collision" if fault else "last step"
    if isinstance(step, bool) or not isinstance(step, int | np.integer) or not 0 <= int(step) < T:
        raise SahError(f"render_sim_run: step {step!r} is out of range [0, {T - 1}]")
    step = int(step)

    plan, proposals = None, None
    if trajectory is None:
        if trajs:  # the plan in force at the step (the last call's at the final step)
            call = min(step, len(trajs) - 1)
            plan = trajs[call]
            proposals = props[call] if call < len(props) else None
    elif trajectory is not False:
        plan = np.asarray(trajectory, dtype=np.float64)
        if plan.ndim != 2 or plan.shape[1] < 2:
            raise SahError(f"render_sim_run: trajectory must be a [K, 2+] array, got shape {plan.shape}")

    at_step = [c for c in collisions if c.step == step]
    if at_step:  # a close-up of the contact
        centre = np.asarray(at_step[0].xy)
        radius = COLLISION_RADIUS if radius is None else radius
    else:  # the whole run
        xy = np.concatenate([run.ego[:, :2], scenario.ego[scenario.start_index:, :2]])
        xy = xy[np.isfinite(xy).all(1)]
        lo, hi = xy.min(0), xy.max(0)
        centre = 0.5 * (lo + hi)
        if radius is None:
            radius = float(np.clip(0.5 * (hi - lo).max() + 25.0, 45.0, 150.0))
    if title is None:
        what = f"{planner_name}  ·  " if planner_name else ""
        n_hit = len(collisions)
        title = (f"{scenario.id}  ·  {what}t = {step * run.dt:.1f} s"
                 f"{' (' + reason + ')' if reason else ''}  ·  {n_hit} collision{'s' if n_hit != 1 else ''}")
    coll_xy = np.array([c.xy for c in collisions], dtype=np.float64).reshape(-1, 2)
    return render_scenario(scenario, Path(path), step=scenario.start_index + step, driven=run.ego,
                           collisions=coll_xy, title=title, radius=radius, sim_agents=run.agents,
                           sim_step=step, plan=plan, proposals=proposals, center=centre)
