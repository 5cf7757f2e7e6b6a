"""`make bench`: measure the budgets of DESIGN.md section 5 (SAH-Drive's in :mod:`bench.sah_bench`,
Diffusion-ES's cost per call next to PDM-Closed and SAH-Drive in :mod:`bench.des_bench`).

Writes ``outputs/bench/bench.json`` and prints a table. Each figure is a median (or a single wall
time where noted) measured in this run, on this machine.
"""

from __future__ import annotations

import json
import os
import statistics
import tempfile
import time
from pathlib import Path


def _timed(fn, reps: int = 5) -> float:
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def bench_towns() -> dict:
    from sah_cli.map.towns import build_town
    from sah_cli.types import TOWNS

    out = {}
    for town in TOWNS:
        out[f"build_town_{town}_ms"] = round(1e3 * _timed(lambda t=town: build_town(t, 0), reps=3), 1)
    return out


def bench_generation(cache: Path) -> dict:
    """Wall time to generate interplan + val14 from scratch (the 2-minute budget), 2 processes."""
    from sah_cli.scenario.splits import ensure_split, split_spec

    out = {}
    total = 0.0
    for name in ("interplan", "val14"):
        t = time.perf_counter()
        rows = ensure_split(split_spec(name), cache, workers=2)
        dt = time.perf_counter() - t
        total += dt
        out[f"generate_{name}_s"] = round(dt, 1)
        out[f"generate_{name}_scenarios"] = len(rows)
    out["generate_interplan_plus_val14_s"] = round(total, 1)
    out["generate_budget_s"] = 120.0
    return out


def bench_simulation(cache: Path) -> dict:
    """Simulation overhead per step without the planner (observation + controller + loop
    bookkeeping, and the metrics spread over the steps), on the first 3 scenarios of each val14 and
    interplan type, with the log-replay planner (whose own call is excluded from the overhead)."""
    from sah_cli.metrics import evaluate
    from sah_cli.planners.log_replay import LogReplayPlanner
    from sah_cli.scenario.splits import load_split, split_spec
    from sah_cli.sim.controllers import build_controller
    from sah_cli.sim.loop import run_scenario
    from sah_cli.sim.observations import build_observation

    out = {}
    for split, obs in (("val14", "nonreactive"), ("val14", "reactive"), ("interplan", "interplan")):
        per_step, metric_ms = [], []
        for sc in load_split(split_spec(split), cache, per_type_limit=3, workers=2):
            run, info = run_scenario(sc, LogReplayPlanner(sc), build_observation(obs), build_controller("two_stage"))
            t = time.perf_counter()
            evaluate(sc, run, benchmark="interplan" if sc.early_stop else "nuplan")
            m = (time.perf_counter() - t) * 1e3
            metric_ms.append(m)
            per_step.append(statistics.median(info.overhead_ms) + m / max(info.planner_calls, 1))
        out[f"sim_overhead_{split}_{obs}_ms_per_step_median"] = round(statistics.median(per_step), 3)
        out[f"metrics_{split}_{obs}_ms_per_scenario_median"] = round(statistics.median(metric_ms), 1)
    out["sim_overhead_budget_ms_per_step"] = 2.0
    return out


def bench_render(cache: Path) -> dict:
    """One `sah scenarios --render` PNG (the first interplan scenario, with its logged ego path
    drawn as the driven path), after one warm-up render (font cache etc.)."""
    from sah_cli.scenario.birdseye import render_scenario
    from sah_cli.scenario.splits import load_split, split_spec

    sc = next(iter(load_split(split_spec("interplan"), cache, limit=1, workers=2)))
    with tempfile.TemporaryDirectory() as tmp:
        render_scenario(sc, Path(tmp) / "warm.png")
        ms = 1e3 * _timed(lambda: render_scenario(sc, Path(tmp) / "timed.png", driven=sc.ego[20:, :3]), reps=5)
    return {"render_scenario_ms_median": round(ms, 1)}


def bench_simulate_cli(cache: Path) -> dict:
    """Wall time of `sah simulate --split interplan planner=idm` (scenarios already cached)."""
    import subprocess
    import sys

    with tempfile.TemporaryDirectory() as tmp:
        env = dict(os.environ, SAH_CACHE_DIR=str(cache))
        t = time.perf_counter()
        subprocess.run([sys.executable, "-m", "sah_cli.cli.main", "simulate", "--split", "interplan", "planner=idm",
                        "--out", str(Path(tmp) / "run")], check=True, env=env, capture_output=True)
        return {"simulate_interplan_idm_wall_s": round(time.perf_counter() - t, 1)}


class BenchResults(dict):
    """The figures of one run; a key set twice is an error (two benches naming one figure would
    silently report the later one: until 2026-12-23 the Diffusion-ES bench's 6-step SAH-Drive runs
    overwrote the SAH-Drive bench's interplan slowest call, replanning median and real-time factor)."""

    def update(self, other: dict) -> None:  # type: ignore[override]
        for key, value in other.items():
            self[key] = value

    def __setitem__(self, key, value) -> None:
        if key in self:
            raise KeyError(f"bench figure reported twice: {key}")
        super().__setitem__(key, value)


def main() -> None:
    results = BenchResults(cpu_count=os.cpu_count())
    results.update(bench_towns())
    with tempfile.TemporaryDirectory() as tmp:
        results.update(bench_generation(Path(tmp)))
        results.update(bench_simulation(Path(tmp)))
        results.update(bench_render(Path(tmp)))
        results.update(bench_simulate_cli(Path(tmp)))
        from bench.sah_bench import bench_sah

        results.update(bench_sah(Path(tmp)))
        from bench.des_bench import bench_des

        results.update(bench_des(Path(tmp)))
    try:
        from sah_cli.planners.pdm.bench import bench_pdm
    except ImportError:
        results["pdm_closed"] = "not implemented yet"
    else:
        results.update(bench_pdm())
    from bench.diffusion_bench import bench_sampling
    from sah_cli.planners.diffusion.sampler import DEFAULT_STEPS

    for row in bench_sampling([DEFAULT_STEPS], [32, 256], reps=5):
        results[f"diffusion_sample_n{row['n']}_steps{row['steps']}_median_ms"] = round(row["median_ms"], 1)
    out = Path("outputs/bench")
    out.mkdir(parents=True, exist_ok=True)
    (out / "bench.json").write_text(json.dumps(results, indent=2))
    width = max(len(k) for k in results)
    for k, v in results.items():
        print(f"{k:<{width}}  {v}")
    print(f"wrote {out / 'bench.json'}")


if __name__ == "__main__":
    main()
