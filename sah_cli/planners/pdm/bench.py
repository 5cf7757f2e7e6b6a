"""Benchmark of PDM-Closed and its scorers on real benchmark scenarios (called by ``make bench``).

Planner inputs are built from each scenario's expert log (ego history, agents and lights at log
index ``HISTORY_STEPS + k``), so the timings do not depend on a simulation loop. The scorer is
timed on the 15 PDM proposals of one call and on those plus 256 perturbed copies (the hybrid
planner's 15 + 256), with the PDM and the SAH scorer.
"""

from __future__ import annotations

import os
import statistics
import time

import numpy as np

from sah_cli.planners.pdm.config import PDMScorerConfig, SAHScorerConfig
from sah_cli.planners.pdm.planner import PDMClosedPlanner
from sah_cli.planners.pdm.sah_scorer import SAHScorer
from sah_cli.planners.pdm.scorer import PDMScorer
from sah_cli.scenario.scenario import HISTORY_STEPS, Scenario
from sah_cli.sim.lqr import simulate_proposals
from sah_cli.sim.types import AgentFrame, PlannerInitialization, PlannerInput


def log_input(scenario: Scenario, index: int, radius: float = 100.0) -> PlannerInput:
    """The planner input at log index ``index`` (>= HISTORY_STEPS) of the expert log."""
    ag = scenario.agents
    valid = ag.valid[:, index]
    frame = AgentFrame(ag.ids[valid], ag.types[valid], ag.size[valid], ag.states[valid, index])
    return PlannerInput(
        iteration=index - HISTORY_STEPS, time_s=(index - HISTORY_STEPS) * scenario.dt,
        ego_history=scenario.ego[index - HISTORY_STEPS:index + 1], agents=frame.within(scenario.ego[index, :2], radius),
        light_states=scenario.light_state_at(index), map=scenario.map, route=scenario.route, goal=scenario.goal,
        dt=scenario.dt)


def perturbed_proposals(poses: np.ndarray, count: int, rng: np.random.Generator) -> np.ndarray:
    """``[count, T, 3]`` variations of proposals ``[P, T, 3]``: a lateral shift ramped in and a
    time scaling of the progress (a stand-in for diffusion samples)."""
    p, t = poses.shape[:2]
    base = poses[rng.integers(0, p, count)]
    ramp = np.minimum(np.arange(t) / (t - 1) * 2.0, 1.0)
    shift = rng.uniform(-2.5, 2.5, count)[:, None] * ramp[None]
    scale = rng.uniform(0.5, 1.3, count)
    out = np.empty_like(base)
    grid = np.arange(t, dtype=np.float64)
    for i in range(count):
        q = np.minimum(grid * scale[i], t - 1)
        for c in range(3):
            out[i, :, c] = np.interp(q, grid, np.unwrap(base[i, :, c]) if c == 2 else base[i, :, c])
    out[..., 0] -= shift * np.sin(out[..., 2])
    out[..., 1] += shift * np.cos(out[..., 2])
    return out


def _median_ms(values: list[float]) -> float:
    return round(1e3 * statistics.median(values), 2)


def bench_pdm(scenarios: list[Scenario] | None = None, calls: int = 20, scorer_reps: int = 5,
              extra_proposals: int = 256, seed: int = 0) -> dict:
    """Median planner-call and scorer times [ms] (wall clock and process CPU time).

    Args:
        scenarios: defaults to one val14 scenario per type (generated and cached on first use,
            in ``$SAH_CACHE_DIR`` or ``~/.cache/sah``).
        calls: timed planner calls per scenario (log indices 21 .. 20 + calls; the first call at
            index 20 builds the centerline and is reported separately).
        scorer_reps: repetitions of each scorer timing per scenario.
        extra_proposals: perturbed proposals added to the 15 for the large scorer batch.
    Returns:
        ``planner_call_ms`` / ``planner_call_cpu_ms`` (medians over every timed call),
        ``planner_first_call_ms``, ``scorer_<pdm|sah>_n<N>_ms`` / ``..._cpu_ms``, the scenario
        count and the 1-minute load average before and after.
    """
    if scenarios is None:
        from sah_cli.scenario.splits import load_split, split_spec

        scenarios = list(load_split(split_spec("val14", per_type=1)))
    rng = np.random.default_rng(seed)
    load_before = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    wall, cpu, first = [], [], []
    scorer_times: dict[str, list[float]] = {}
    scorers = {"pdm": PDMScorer(PDMScorerConfig()), "sah": SAHScorer(SAHScorerConfig())}
    for sc in scenarios:
        planner = PDMClosedPlanner()
        planner.initialize(PlannerInitialization(sc.map, sc.route, sc.goal, sc.dt))
        last = min(HISTORY_STEPS + calls, sc.num_steps - 1)
        inputs = [log_input(sc, k) for k in range(HISTORY_STEPS, last + 1)]
        t0 = time.perf_counter()
        planner.compute_trajectory(inputs[0])
        first.append(time.perf_counter() - t0)
        for inp in inputs[1:]:
            t0, c0 = time.perf_counter(), time.process_time()
            planner.compute_trajectory(inp)
            wall.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
        step = planner.propose(inputs[len(inputs) // 2])
        if step is None:
            continue
        extra = perturbed_proposals(step.proposals, extra_proposals, rng)
        big = np.concatenate([step.states, simulate_proposals(step.context.ego_state, extra, sc.dt)])
        for name, scorer in scorers.items():
            for label, states in ((f"n{len(step.states)}", step.states), (f"n{len(big)}", big)):
                for _ in range(scorer_reps):
                    t0, c0 = time.perf_counter(), time.process_time()
                    scorer.score(states, step.context)
                    scorer_times.setdefault(f"scorer_{name}_{label}_ms", []).append(time.perf_counter() - t0)
                    scorer_times.setdefault(f"scorer_{name}_{label}_cpu_ms", []).append(time.process_time() - c0)
    out = {"scenarios": len(scenarios), "planner_call_ms": _median_ms(wall), "planner_call_cpu_ms": _median_ms(cpu),
           "planner_first_call_ms": _median_ms(first)}
    out.update({k: _median_ms(v) for k, v in sorted(scorer_times.items())})
    out["load_avg_before"] = round(load_before, 2)
    out["load_avg_after"] = round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg") else float("nan")
    return out


if __name__ == "__main__":  # python -m sah_cli.planners.pdm.bench
    import json

    result = bench_pdm()
    print(json.dumps(result, indent=2))
