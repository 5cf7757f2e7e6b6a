"""`make bench`: measure the budgets of DESIGN.md section 5 that exist so far.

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


def bench_generation() -> dict:
    """Wall time to generate interplan + val14 from scratch (the 2-minute budget), 2 processes."""
    from sah_cli.scenario.splits import ensure_split, split_spec

    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        total = 0.0
        for name in ("interplan", "val14"):
            t = time.perf_counter()
            rows = ensure_split(split_spec(name), Path(tmp), workers=2)
            dt = time.perf_counter() - t
            total += dt
            out[f"generate_{name}_s"] = round(dt, 1)
            out[f"generate_{name}_scenarios"] = len(rows)
        out["generate_interplan_plus_val14_s"] = round(total, 1)
        out["generate_budget_s"] = 120.0
    return out


def main() -> None:
    results = {"cpu_count": os.cpu_count()}
    results.update(bench_towns())
    results.update(bench_generation())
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
