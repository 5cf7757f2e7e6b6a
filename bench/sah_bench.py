"""SAH-Drive's runtime budgets (DESIGN.md section 5), measured in closed loop next to PDM-Closed.

On the first ``per_type`` scenarios of every val14 and interplan type, in this process (torch with
2 threads, as the 2-core budget), each scenario is simulated with PDM-Closed and with SAH-Drive.
Reported per split: the slowest SAH-Drive call, its 99th percentile, its median replanning call,
the median learning call at N = n_max (the largest batch, what the slowest call should be), the
real-time factor (total planning time / simulated time), the same for PDM-Closed and the ratio
SAH / PDM; how close the diffusion sampling comes to the CPU's compute bound (the model's FLOPs per
sample over the measured time, against the GFLOP/s of a large matrix product on the same threads)
and the spread of that identical call repeated (median, 90th percentile, slowest: the machine's own
noise, which the slowest closed-loop call also carries); and the sampling time and page faults with
glibc's default allocator and with ``sah``'s (:mod:`sah_cli.runtime`), each in fresh processes.

Run: ``.venv/bin/python -m bench.sah_bench`` (``make bench`` calls :func:`bench_sah`).
"""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch


def _planner(name: str, seed: int = 0) -> dict:
    from omegaconf import OmegaConf

    from sah_cli.cli.main import compose

    cfg = compose("simulate", [f"planner={name}", f"seed={seed}"])
    return OmegaConf.to_container(cfg.planner, resolve=True)


def _run(sc, cfg: dict, obs: str):
    from sah_cli.planners.registry import build_planner, default_controller
    from sah_cli.sim.controllers import build_controller
    from sah_cli.sim.loop import run_scenario
    from sah_cli.sim.observations import build_observation

    planner = build_planner(cfg, sc)
    run, info = run_scenario(sc, planner, build_observation(obs), build_controller(default_controller(cfg)))
    return run, info


#: Repetitions of the identical N = 256 sampling call: its median sets the compute-bound ratio, its
#: spread (90th percentile, slowest) shows how much the machine alone varies one call.
SPREAD_REPS = 40


def denoiser_flops(feature_dim: int = 16, ffn: int = 1024, layers: int = 8, tokens: int = 21) -> float:
    """Multiply-adds x 2 of one denoiser pass for one sample (the linear layers and attention)."""
    d = feature_dim
    per_token = layers * (4 * d * d + 2 * d * ffn) + 2 * d * d  # projections + FFN, + time/decoder MLPs
    attention = layers * 2 * tokens * tokens * d
    encoders = tokens * (3 * 7 * d + 3 * d * d + 3 * d * d + d * d)
    return 2.0 * (tokens * per_token + attention + encoders)


def matmul_gflops(threads: int = 2, n: int = 1024, reps: int = 5) -> float:
    """GFLOP/s of a float32 ``n x n`` matrix product (the attainable compute rate)."""
    torch.set_num_threads(threads)
    a, b = torch.randn(n, n), torch.randn(n, n)
    a @ b
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        a @ b
        times.append(time.perf_counter() - t)
    return 2.0 * n**3 / statistics.median(times) / 1e9


def sampling_median_ms(n: int = 256, threads: int = 2, reps: int = 9) -> tuple[float, float]:
    """Median wall time [ms] of one learning step's sampling (N proposals, the checkpoint's 5 DDIM
    steps) in this process, and the minor page faults per call, with the allocator as ``sah`` sets
    it unless ``SAH_MALLOC_TUNING=0``."""
    import resource

    from sah_cli.planners.diffusion.checkpoint import load_checkpoint, propose
    from sah_cli.runtime import tune_allocator

    tune_allocator()
    torch.set_num_threads(threads)
    model, meta = load_checkpoint("builtin:d16_mini.pt")
    hist = np.zeros((21, 11))
    hist[:, 0], hist[:, 3] = np.arange(21) * 1.0, 10.0
    gen = torch.Generator().manual_seed(0)
    propose(model, meta, hist, n, generator=gen)
    times = []
    faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(reps):
        t = time.perf_counter()
        propose(model, meta, hist, n, generator=gen)
        times.append(time.perf_counter() - t)
    faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults
    return 1e3 * statistics.median(times), faults / reps


def allocator_effect(n: int = 256, threads: tuple[int, ...] = (1, 2)) -> dict:
    """:func:`sampling_median_ms` in fresh processes with glibc's default allocator thresholds and
    with ``sah``'s (:mod:`sah_cli.runtime`), alternately, twice per thread count: the medians, the
    ratio, and the page faults per call (a count, which the machine's load does not blur)."""
    out: dict = {}
    for th in threads:
        code = f"from bench.sah_bench import sampling_median_ms; print(*sampling_median_ms({n}, {th}))"
        ms: dict[str, list[float]] = {"0": [], "1": []}
        faults: dict[str, list[float]] = {"0": [], "1": []}
        for _ in range(2):
            for flag in ("0", "1"):
                env = {**os.environ, "SAH_MALLOC_TUNING": flag}
                res = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                                     check=True, cwd=Path(__file__).resolve().parent.parent)
                wall, flt = res.stdout.split()[-2:]
                ms[flag].append(float(wall))
                faults[flag].append(float(flt))
        default, tuned = statistics.median(ms["0"]), statistics.median(ms["1"])
        out.update({f"diffusion_n{n}_{th}thr_sampling_ms_default_malloc": round(default, 1),
                    f"diffusion_n{n}_{th}thr_sampling_ms_sah_malloc": round(tuned, 1),
                    f"malloc_tuning_speedup_{th}thr": round(default / tuned, 2),
                    f"diffusion_n{n}_{th}thr_page_faults_per_call_default_malloc":
                        round(statistics.median(faults["0"])),
                    f"diffusion_n{n}_{th}thr_page_faults_per_call_sah_malloc": round(statistics.median(faults["1"]))})
    return out


def bench_sah(cache: Path | None = None, per_type: int = 1, threads: int = 2) -> dict:
    from sah_cli.planners.diffusion.checkpoint import load_checkpoint, propose
    from sah_cli.runtime import tune_allocator
    from sah_cli.scenario.splits import load_split, split_spec

    tune_allocator()  # as the sah CLI does (sah_cli/runtime.py)
    torch.set_num_threads(threads)
    out: dict = {"sah_bench_scenarios_per_type": per_type, "sah_bench_threads": threads}
    pdm, sah = _planner("pdm_closed"), _planner("sah_drive")
    n_max = int(sah["regulator"]["n_max"])
    for split, obs in (("val14", "nonreactive"), ("interplan", "interplan")):
        t_sim = {"pdm": 0.0, "sah": 0.0}
        plan_ms = {"pdm": [], "sah": []}
        learning = []
        by_n: dict[int, list[float]] = {}  # learning calls per N (where the planning time goes)
        rule_calls: list[float] = []  # rule step only
        reuse_calls: list[float] = []  # frames that return the previous trajectory
        load_before = os.getloadavg()[0]
        t_wall = time.perf_counter()
        for sc in load_split(split_spec(split), cache, per_type_limit=per_type, workers=2):
            for key, cfg in (("pdm", pdm), ("sah", sah)):
                run, info = _run(sc, cfg, obs)
                t_sim[key] += (run.num_steps - 1) * run.dt
                plan_ms[key].extend(info.planner_ms)
                if key == "sah":
                    learning.append(info.mode_fraction("learning"))
                    for ms, fr in zip(info.planner_ms, info.frames):
                        if fr.get("learning_step"):
                            by_n.setdefault(int(fr["n_proposals"]), []).append(ms)
                        elif fr.get("rule_step"):
                            rule_calls.append(ms)
                        else:
                            reuse_calls.append(ms)
        rtf = {k: sum(v) / 1e3 / t_sim[k] for k, v in plan_ms.items()}
        n_max_calls = by_n.get(n_max, [])  # learning calls with N = n_max (the regulator's largest batch)
        calls = np.array(plan_ms["sah"])
        out.update({
            f"sah_{split}_slowest_call_ms": round(float(calls.max()), 1),
            f"sah_{split}_replan_call_median_ms": round(float(np.median(calls[calls > 0.5])), 1),
            f"sah_{split}_call_p99_ms": round(float(np.percentile(calls, 99)), 1),
            f"sah_{split}_n{n_max}_learning_call_median_ms": round(float(np.median(n_max_calls)), 1),
            f"sah_{split}_realtime_factor": round(rtf["sah"], 3),
            f"pdm_closed_{split}_realtime_factor": round(rtf["pdm"], 3),
            f"sah_over_pdm_{split}_planning_time_ratio": round(rtf["sah"] / rtf["pdm"], 2),
            f"sah_{split}_learning_activation": round(float(np.mean(learning)), 3),
            # per N: [learning calls, median ms, total s]
            f"sah_{split}_learning_calls_by_n": {n: [len(v), round(float(np.median(v)), 1), round(sum(v) / 1e3, 1)]
                                                 for n, v in sorted(by_n.items())},
            # rule-step-only calls and reused-trajectory frames: [calls, median ms, total s]
            f"sah_{split}_rule_calls": [len(rule_calls), round(float(np.median(rule_calls)), 1),
                                        round(sum(rule_calls) / 1e3, 1)],
            f"sah_{split}_reuse_frames": [len(reuse_calls), round(float(np.median(reuse_calls)), 2),
                                          round(sum(reuse_calls) / 1e3, 1)],
            f"sah_{split}_simulated_s": round(t_sim["sah"], 1),
            f"sah_{split}_wall_s": round(time.perf_counter() - t_wall, 1),
            f"sah_{split}_load_average": [round(load_before, 1), round(os.getloadavg()[0], 1)],
        })
    out["sah_budget_slowest_call_ms"] = 500.0
    out["sah_budget_realtime_factor_val14"] = 0.5
    out["sah_budget_realtime_factor_interplan"] = 0.8
    # the compute bound of the sampling: achieved GFLOP/s of N = 256 x 5 DDIM steps vs a large matmul
    model, meta = load_checkpoint("builtin:d16_mini.pt")
    hist = np.zeros((21, 11))
    hist[:, 0], hist[:, 3] = np.arange(21) * 1.0, 10.0
    gen = torch.Generator().manual_seed(0)
    propose(model, meta, hist, 256, generator=gen)
    times = []
    for _ in range(SPREAD_REPS):
        t = time.perf_counter()
        propose(model, meta, hist, 256, generator=gen)
        times.append(time.perf_counter() - t)
    ms = 1e3 * np.array(times)
    median_ms = float(np.median(ms))
    achieved = denoiser_flops() * 256 * meta.sample_steps / (median_ms / 1e3) / 1e9
    peak = matmul_gflops(threads)
    out.update({"diffusion_n256_sampling_gflops": round(achieved, 1), "matmul_1024_gflops": round(peak, 1),
                "diffusion_fraction_of_matmul_rate": round(achieved / peak, 2)})
    # The same call repeated: how much this machine alone spreads one call (the slowest call's noise).
    out.update({"diffusion_n256_sampling_repeats": SPREAD_REPS,
                "diffusion_n256_sampling_ms_median_p90_max": [round(median_ms, 1),
                                                              round(float(np.percentile(ms, 90)), 1),
                                                              round(float(ms.max()), 1)],
                "diffusion_n256_sampling_max_over_median": round(float(ms.max()) / median_ms, 2)})
    out.update(allocator_effect(256, (1, threads)))
    return out


def main() -> None:
    for k, v in bench_sah().items():
        print(f"{k:<48} {v}")


if __name__ == "__main__":
    main()
