"""Wall time of diffusion proposal sampling (d = 16) on the CPU; a measurement, not a test.

Run: ``.venv/bin/python -m bench.diffusion_bench`` (2 threads, as the 2-core budget in DESIGN.md §5).
"""

from __future__ import annotations

import statistics
import time

import torch

from sah_cli.planners.diffusion.model import DiffusionProposalModel, ModelConfig
from sah_cli.planners.diffusion.sampler import sample_proposals
from sah_cli.planners.diffusion.schedule import NoiseSchedule


def bench_sampling(steps_list: list[int], n_list: list[int], reps: int = 5, feature_dim: int = 16,
                   threads: int = 2) -> list[dict]:
    """Median / min wall time [ms] of ``sample_proposals`` for each (steps, N), after one warm-up call.

    Returns one dict per (N, steps): n, steps, median_ms, min_ms, per_step_ms, threads, cpu_per_wall.
    """
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    model = DiffusionProposalModel(ModelConfig(feature_dim=feature_dim))
    schedule = NoiseSchedule()
    history, prev2 = torch.zeros(5, 7), torch.zeros(2, 3)
    rows = []
    for n in n_list:
        for steps in steps_list:
            gen = torch.Generator().manual_seed(0)
            sample_proposals(model, schedule, history, prev2, n, steps=steps, generator=gen)  # warm-up
            times, cpu = [], 0.0
            for _ in range(reps):
                t0, c0 = time.perf_counter(), time.process_time()
                sample_proposals(model, schedule, history, prev2, n, steps=steps, generator=gen)
                times.append((time.perf_counter() - t0) * 1e3)
                cpu += time.process_time() - c0
            # cpu_per_wall ~ threads when the cores were ours; much lower means the host starved us.
            rows.append({"n": n, "steps": steps, "median_ms": statistics.median(times), "min_ms": min(times),
                         "per_step_ms": statistics.median(times) / steps, "threads": threads,
                         "cpu_per_wall": cpu * 1e3 / sum(times)})
    return rows


def main() -> None:
    for row in bench_sampling([5, 10, 20], [32, 256], reps=5):
        print(f"N={row['n']:4d} steps={row['steps']:3d}  median {row['median_ms']:8.1f} ms  "
              f"min {row['min_ms']:8.1f} ms  per step {row['per_step_ms']:6.1f} ms  "
              f"cpu/wall {row['cpu_per_wall']:.2f}")


if __name__ == "__main__":
    main()
