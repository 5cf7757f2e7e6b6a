"""Diffusion-ES's planning cost per call, next to PDM-Closed and SAH-Drive, measured in one run.

On the first ``limit`` (2) of the first ``per_type`` scenarios of every interplan type,
each simulated for ``max_steps`` (6: replans at iterations 0 and 5) iterations in this
process (torch with 2 threads, as the 2-core budget), with PDM-Closed, SAH-Drive,
Diffusion-ES at the faithful budget (``conf/planner/diffusion_es.yaml``: 128 members, 20
generations, 100 initial DDIM steps) and the fast one (``diffusion_es_fast.yaml``). Reported
per planner: the median and the slowest replanning call (PDM-Closed plans at every call; the
others replan every 5th and return the previous trajectory in between, which is not counted),
and the real-time factor (all planning time / simulated time). The machine's 1-minute load
average before and after is reported with them: on a shared machine the wall times scale with it.

Run: ``.venv/bin/python -m bench.des_bench [--per-type N] [--max-steps N] [--limit N]
[--threads N]`` (``make bench`` calls :func:`bench_des` with the defaults).
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np
import torch

#: result-key prefix -> planner config name
PLANNERS = {"pdm_closed": "pdm_closed", "sah": "sah_drive", "des": "diffusion_es", "des_fast": "diffusion_es_fast"}


def planner_config(name: str, seed: int = 0) -> dict:
    """The composed ``conf/planner/<name>.yaml`` as a plain dict (as ``sah simulate`` builds it)."""
    from omegaconf import OmegaConf

    from sah_cli.cli.main import compose

    return OmegaConf.to_container(compose("simulate", [f"planner={name}", f"seed={seed}"]).planner, resolve=True)


def _replan_ms(info) -> np.ndarray:
    """``[C]`` wall times of the calls that planned (all calls for a planner without a trace)."""
    ms = np.asarray(info.planner_ms, dtype=np.float64)
    if not info.frames:
        return ms
    return ms[np.array([bool(f.get("replan", True)) for f in info.frames])]


def bench_des(cache: Path | None = None, per_type: int = 1, max_steps: int = 6, threads: int = 2,
              limit: int | None = 2) -> dict:
    from sah_cli.scenario.splits import load_split, split_spec

    torch.set_num_threads(threads)
    cfgs = {key: planner_config(name) for key, name in PLANNERS.items()}
    calls: dict[str, list[float]] = {key: [] for key in cfgs}
    total = {key: 0.0 for key in cfgs}
    sim_s = {key: 0.0 for key in cfgs}
    scenarios = list(load_split(split_spec("interplan"), cache, per_type_limit=per_type, workers=2))[:limit]
    load_before = os.getloadavg()[0]
    for sc in scenarios:
        for key, cfg in cfgs.items():
            run, info = _run_steps(sc, cfg, max_steps)
            calls[key].extend(_replan_ms(info).tolist())
            total[key] += float(np.sum(info.planner_ms))
            sim_s[key] += (run.num_steps - 1) * run.dt
    out: dict = {"des_bench_scenarios": len(scenarios), "des_bench_max_steps": max_steps, "des_bench_threads": threads,
                 "des_bench_load_average": [round(load_before, 1), round(os.getloadavg()[0], 1)]}
    for key in cfgs:
        c = np.asarray(calls[key])
        out[f"des_bench_{key}_interplan_replan_call_median_ms"] = round(float(np.median(c)), 1)
        out[f"des_bench_{key}_interplan_slowest_call_ms"] = round(float(c.max()), 1)
        out[f"des_bench_{key}_interplan_replan_calls"] = int(len(c))
        out[f"des_bench_{key}_interplan_realtime_factor"] = round(total[key] / 1e3 / sim_s[key], 3)
    return out


def _run_steps(sc, cfg: dict, max_steps: int | None):
    from sah_cli.planners.registry import build_planner, default_controller
    from sah_cli.sim.controllers import build_controller
    from sah_cli.sim.loop import run_scenario
    from sah_cli.sim.observations import build_observation

    planner = build_planner(cfg, sc)
    return run_scenario(sc, planner, build_observation("interplan"), build_controller(default_controller(cfg)),
                        max_steps=max_steps)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--per-type", type=int, default=1)
    ap.add_argument("--max-steps", type=int, default=6)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--limit", type=int, default=2, help="only the first N scenarios (0: all)")
    args = ap.parse_args()
    for k, v in bench_des(per_type=args.per_type, max_steps=args.max_steps, threads=args.threads,
                          limit=args.limit or None).items():
        print(f"{k:<48} {v}")


if __name__ == "__main__":
    main()
