"""Scenarios x planner -> results: the experiment runner behind ``sah simulate``.

Each scenario is one task: load it from the scenario cache, build a fresh planner, observation
and controller, run the closed loop, score it. A task never raises: a scenario that crashes is a
row with ``status=failed`` and its error. Rows are written atomically, one JSON file per scenario
under ``<out>/rows/``, so an interrupted run loses nothing; a re-run with the same ``--out`` and
the same configuration skips the scenarios already there.

Workers: ``sequential`` (in this process), ``process`` (a process pool, one torch thread per
worker), ``ray`` (optional). Results do not depend on the worker: every task is deterministic
given its scenario and the configuration.
"""

from __future__ import annotations

import hashlib
import json
import os
import socket
import time
import traceback
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sah_cli.runtime import tune_allocator
from sah_cli.types import LONG_TAIL_TYPES, SahError

ROW_DIR = "rows"
BASE_COLUMNS = ("scenario_id", "scenario_type", "split", "town", "planner", "observation", "controller",
                "score", "status", "error")
TIMING_COLUMNS = ("planner_ms_mean", "planner_ms_median", "planner_ms_max", "planner_calls",
                  "sim_overhead_ms", "learning_activation", "learning_steps", "dropped_samples", "rule_fallbacks",
                  "emergency_brakes",
                  "steps", "ended_early", "wall_s")


@dataclass(frozen=True)
class Task:
    """One scenario to simulate (plain values only: it crosses process boundaries)."""

    scenario_id: str
    scenario_type: str
    scenario_file: str
    split: str
    planner: dict
    observation: dict
    controller: str
    config_hash: str
    logs_dir: str | None = None
    viz_dir: str | None = None
    max_steps: int | None = None
    seed: int = 0


def config_hash(cfg: dict) -> str:
    """Hash of everything that changes a result row (planner, observation, controller, seed...)."""
    return hashlib.sha256(json.dumps(cfg, sort_keys=True, default=str).encode()).hexdigest()[:12]


def resolve_observation(name: str, scenario_type: str) -> str:
    """``auto``: interPlan agents for long-tail types (interPlan's default), log replay otherwise."""
    if name == "auto":
        return "interplan" if scenario_type in LONG_TAIL_TYPES else "nonreactive"
    return name


def benchmark_for(scenario_type: str) -> str:
    return "interplan" if scenario_type in LONG_TAIL_TYPES else "nuplan"


def result_columns() -> tuple[str, ...]:
    from sah_cli.metrics import RESULT_KEYS

    return BASE_COLUMNS + tuple(k for k in RESULT_KEYS if k != "score") + TIMING_COLUMNS


def _failed_row(task: Task, error: str, observation: str, town: str = "", wall: float = 0.0) -> dict:
    row = {c: float("nan") for c in result_columns()}
    row.update(scenario_id=task.scenario_id, scenario_type=task.scenario_type, split=task.split, town=town,
               planner=task.planner.get("name"), observation=observation, controller=task.controller,
               status="failed", error=error, planner_calls=0, steps=0, ended_early=False, wall_s=wall)
    return row


def observation_params(obs_name: str, observation_cfg: dict) -> dict:
    """The constructor parameters of world ``obs_name`` from the observation config: the
    non-reactive world takes none (the observation group's keys are those of the reactive worlds)."""
    return {} if obs_name == "nonreactive" else {k: v for k, v in observation_cfg.items() if k != "name"}


def check_observation(observation_cfg: dict) -> None:
    """Build the world(s) a run can use once, so that a bad observation value is a one-line error
    before any scenario runs (``auto``: the interPlan and log-replay worlds).

    Raises:
        SahError: a value the world rejects.
    """
    from sah_cli.sim.observations import build_observation

    name = observation_cfg.get("name", "auto")
    for world in (("interplan", "nonreactive") if name == "auto" else (name,)):
        try:
            build_observation(world, **observation_params(world, observation_cfg))
        except (TypeError, ValueError) as exc:
            raise SahError(f"observation {world}: {exc}") from None


def build_episode(planner_cfg: dict, observation_cfg: dict, controller: str, sc) -> tuple:
    """What one closed-loop run of scenario ``sc`` needs: (planner, observation name, observation,
    controller). The observation ``auto`` resolves by scenario type (:func:`observation_params`)."""
    from sah_cli.planners.registry import build_planner
    from sah_cli.sim.controllers import build_controller
    from sah_cli.sim.observations import build_observation

    obs_name = resolve_observation(observation_cfg.get("name", "auto"), sc.type)
    observation = build_observation(obs_name, **observation_params(obs_name, observation_cfg))
    return build_planner(planner_cfg, sc), obs_name, observation, build_controller(controller)


def simulate_task(task: Task) -> dict:
    """Run one scenario and return its result row (never raises for a scenario's own failure)."""
    from sah_cli.metrics import evaluate
    from sah_cli.scenario.io import load_scenario
    from sah_cli.sim.loop import run_scenario

    t0 = time.perf_counter()
    obs_name = resolve_observation(task.observation.get("name", "auto"), task.scenario_type)
    town = ""
    try:
        sc = load_scenario(Path(task.scenario_file))
        town = sc.town
        planner, obs_name, observation, controller = build_episode(task.planner, task.observation,
                                                                   task.controller, sc)
        run, info = run_scenario(sc, planner, observation, controller, max_steps=task.max_steps,
                                 keep_trajectories=task.logs_dir is not None or task.viz_dir is not None)
        metrics = evaluate(sc, run, benchmark=benchmark_for(sc.type))
        if task.logs_dir is not None:
            _write_log(task, sc, run, info, obs_name, metrics)
        if task.viz_dir is not None:
            from sah_cli.sim.runview import render_sim_run

            name = task.scenario_id.replace("/", "__")
            render_sim_run(sc, (run, info), Path(task.viz_dir) / f"{name}.png",
                           title=f"{sc.id}  {task.planner.get('name')} / {obs_name}  "
                                 f"score {100 * metrics['score']:.1f}")
    except SahError as exc:
        return _failed_row(task, str(exc), obs_name, town, time.perf_counter() - t0)
    except Exception as exc:  # a bug in a planner/metric must not stop the other scenarios
        where = traceback.extract_tb(exc.__traceback__)[-1]
        return _failed_row(task, f"{type(exc).__name__}: {exc} ({Path(where.filename).name}:{where.lineno})",
                           obs_name, town, time.perf_counter() - t0)
    ms = np.asarray(info.planner_ms) if info.planner_ms else np.array([np.nan])
    row = {c: float("nan") for c in result_columns()}
    row.update({k: (float(v) if isinstance(v, (int, float, np.floating, np.integer)) else v)
                for k, v in metrics.items()})
    row.update(
        scenario_id=sc.id, scenario_type=sc.type, split=task.split, town=sc.town, planner=task.planner.get("name"),
        observation=obs_name, controller=task.controller, score=100.0 * float(metrics["score"]), status="ok",
        error="", planner_ms_mean=float(ms.mean()), planner_ms_median=float(np.median(ms)),
        planner_ms_max=float(ms.max()), planner_calls=info.planner_calls,
        sim_overhead_ms=float(np.median(info.overhead_ms)) if info.overhead_ms else float("nan"),
        learning_activation=info.mode_fraction("learning"), steps=run.num_steps - 1,
        ended_early=bool(run.ended_early), wall_s=time.perf_counter() - t0,
    )
    stats = getattr(planner, "stats", None)  # SAH-Drive's counters; nan for planners without them
    if stats is not None:
        row.update(learning_steps=stats.learning_steps, dropped_samples=stats.dropped_samples,
                   rule_fallbacks=stats.rule_fallbacks, emergency_brakes=stats.emergency_brakes)
    return row


def _write_log(task: Task, sc, run, info, obs_name: str, metrics: dict) -> None:
    try:
        from sah_cli.sim.simlog import write_sim_log
    except ImportError:
        raise SahError("logs=true: simulation logs are not implemented yet") from None
    path = Path(task.logs_dir) / f"{task.scenario_id.replace('/', '__')}.mcap"
    write_sim_log(path, sc, run, info, planner=str(task.planner.get("name")), observation=obs_name, metrics=metrics)


# ---------------------------------------------------------------------------- results store
def row_path(out: Path, scenario_id: str) -> Path:
    return out / ROW_DIR / f"{scenario_id.replace('/', '__')}.json"


def write_row(out: Path, row: dict, cfg_hash: str) -> None:
    """Atomically write one row (``cfg_hash`` ties it to the configuration that produced it)."""
    path = row_path(out, row["scenario_id"])
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")

    def clean(v):
        if isinstance(v, (np.floating, np.integer)):
            v = v.item()
        if isinstance(v, float) and not np.isfinite(v):
            return None if np.isnan(v) else ("inf" if v > 0 else "-inf")
        return v

    tmp.write_text(json.dumps({"config_hash": cfg_hash, "row": {k: clean(v) for k, v in row.items()}}))
    os.replace(tmp, path)


def read_row(out: Path, scenario_id: str, cfg_hash: str) -> dict | None:
    """The stored row of a scenario, or None when missing, unreadable or from another config."""
    path = row_path(out, scenario_id)
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    if data.get("config_hash") != cfg_hash:
        return None
    row = data["row"]
    for k, v in row.items():
        if v is None:
            row[k] = float("nan")
        elif v in ("inf", "-inf"):
            row[k] = float(v)
    return row


# ---------------------------------------------------------------------------- execution
def _init_worker() -> None:
    os.environ["OMP_NUM_THREADS"] = "1"
    tune_allocator()  # inherited from the CLI by forked workers; a spawned or Ray worker sets it here
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:  # pragma: no cover - torch is a dependency
        pass


def execute(tasks: list[Task], worker: dict, on_row: Callable[[dict], None],
            task_fn: Callable[[Task], dict] = simulate_task) -> None:
    """Run ``tasks`` with the configured worker, calling ``on_row`` as each finishes.

    ``task_fn`` runs one task (default :func:`simulate_task`, which never raises); a task that
    raises anyway, or whose worker dies, becomes a failed row.
    """
    name = worker.get("name", "process")
    if name == "sequential" or len(tasks) <= 1 and name != "ray":
        _execute_here(tasks, int(worker.get("threads") or 1), on_row, task_fn)
        return
    if name == "process":
        from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

        n = worker.get("workers") or (len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
                                      else (os.cpu_count() or 1))
        n = max(1, min(int(n), len(tasks)))
        pool = ProcessPoolExecutor(max_workers=n, initializer=_init_worker)
        try:
            pending = {pool.submit(task_fn, t): t for t in tasks}
            while pending:
                done, _ = wait(pending, return_when=FIRST_COMPLETED)
                for fut in done:
                    task = pending.pop(fut)
                    try:
                        row = fut.result()
                    except Exception as exc:  # the worker process died (memory, signal)
                        row = _failed_row(task, f"worker crashed: {type(exc).__name__}: {exc}",
                                          task.observation.get("name", "auto"))
                    on_row(row)
        except BaseException:  # Ctrl-C (or a failing on_row): stop now, do not finish the queued tasks
            _terminate(pool)
            raise
        pool.shutdown(wait=True)
        return
    if name == "ray":
        _execute_ray(tasks, worker, on_row, task_fn)
        return
    raise SahError(f"unknown worker '{name}'; valid: sequential, process, ray")


def _execute_here(tasks: list[Task], threads: int, on_row: Callable[[dict], None],
                  task_fn: Callable[[Task], dict]) -> None:
    """Run ``tasks`` in this process with ``threads`` torch threads (restored afterwards): torch's
    default, one thread per core, is several times slower than one thread on a busy machine."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        for t in tasks:
            try:
                row = task_fn(t)
            except Exception as exc:
                row = _failed_row(t, f"task raised {type(exc).__name__}: {exc}", t.observation.get("name", "auto"))
            on_row(row)
    finally:
        torch.set_num_threads(before)


def _terminate(pool) -> None:
    """Cancel what has not started and end the worker processes (a Ctrl-C must not wait for the
    scenarios already handed to the workers: with a slow planner that is minutes). Their rows are
    lost; the finished ones are on disk already."""
    procs = list((getattr(pool, "_processes", None) or {}).values())  # no public API before Python 3.14
    pool.shutdown(wait=False, cancel_futures=True)
    for proc in procs:
        if proc.is_alive():
            proc.terminate()
    for proc in procs:
        proc.join(timeout=30)


def check_ray_address(address: str, timeout_s: float) -> None:
    """Fail fast, in one line, when nothing answers at a Ray ``address`` (``ray://HOST:PORT`` for
    a Ray Client server, ``HOST:PORT`` for a cluster's GCS; ``auto`` / ``local`` are Ray's own).

    A TCP connect with ``timeout_s`` (``worker.connect_timeout_s``): ``ray.init`` itself retries
    an unreachable address for a long time.
    """
    if address in ("auto", "local"):
        return
    host, sep, port = address.removeprefix("ray://").rpartition(":")
    if not sep or not host or not port.isdigit():
        raise SahError(f"worker.address '{address}': expected ray://HOST:PORT, HOST:PORT or auto")
    try:
        socket.create_connection((host, int(port)), timeout=timeout_s).close()
    except OSError as exc:
        raise SahError(f"worker=ray: nothing answers at {address} within {timeout_s:g} s "
                       f"({exc.strerror or type(exc).__name__}); is the cluster up (ray start --head)?") from None


def check_worker(worker: dict) -> None:
    """Reject a worker config that cannot run, in one line, before any scenario is touched: an
    unknown worker, a bad ``connect_timeout_s``, a Ray ``address`` where nothing answers."""
    name = worker.get("name", "process")
    if name not in ("sequential", "process", "ray"):
        raise SahError(f"unknown worker '{name}'; valid: sequential, process, ray")
    threads = worker.get("threads", 1)
    if threads is not None and (not isinstance(threads, int) or isinstance(threads, bool) or threads < 1):
        raise SahError(f"worker.threads must be an integer >= 1, got {threads!r}")
    if name != "ray":
        return
    timeout = worker.get("connect_timeout_s", 10)
    if not isinstance(timeout, (int, float)) or isinstance(timeout, bool) or timeout <= 0:
        raise SahError(f"worker.connect_timeout_s must be a number > 0, got {timeout!r}")
    if worker.get("address"):
        check_ray_address(str(worker["address"]), float(timeout))


def _execute_ray(tasks: list[Task], worker: dict, on_row: Callable[[dict], None],
                 task_fn: Callable[[Task], dict] = simulate_task) -> None:
    address = worker.get("address")
    check_worker(worker)
    try:
        import ray
    except ImportError:
        raise SahError("worker=ray needs Ray, which is not installed: pip install '.[ray]'") from None
    if not ray.is_initialized():
        # no address: a fresh local instance ("local"), never whichever cluster this machine ran last
        kwargs = {"address": address} if address else {"address": "local",
                                                       "include_dashboard": bool(worker.get("dashboard", False))}
        if worker.get("num_cpus") and not address:
            kwargs["num_cpus"] = int(worker["num_cpus"])
        try:
            ray.init(ignore_reinit_error=True, log_to_driver=False, **kwargs)
        except Exception as exc:
            msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise SahError(f"worker=ray: cannot start or reach Ray ({msg})") from None

    @ray.remote(num_cpus=1)
    def _remote(task: Task) -> dict:
        _init_worker()
        return task_fn(task)

    refs = {_remote.remote(t): t for t in tasks}
    try:
        while refs:
            done, _ = ray.wait(list(refs), num_returns=1)
            for ref in done:
                task = refs.pop(ref)
                try:
                    row = ray.get(ref)
                except Exception as exc:  # the task raised (RayTaskError) or its worker died
                    cause = getattr(exc, "cause", None) or exc
                    text = str(cause).strip().splitlines()
                    row = _failed_row(task, f"ray task failed: {type(cause).__name__}: {text[0] if text else ''}",
                                      task.observation.get("name", "auto"))
                on_row(row)
    except BaseException:  # Ctrl-C: do not leave the queued tasks running on the cluster
        for ref in refs:
            ray.cancel(ref, force=True)
        raise


def run_tasks(tasks: list[Task], out: Path, worker: dict, *, resume: bool = True,
              progress: Callable[[dict | None, int, int], None] | None = None,
              task_fn: Callable[[Task], dict] = simulate_task) -> list[dict]:
    """Run every task not already finished in ``out``; return all rows in task order.

    ``progress(row, done, total)`` is called once at the start (row None) and after each row;
    ``task_fn``: see :func:`execute`.
    """
    rows: dict[str, dict] = {}
    todo = []
    for t in tasks:
        old = read_row(out, t.scenario_id, t.config_hash) if resume else None
        if old is not None:
            rows[t.scenario_id] = old
        else:
            todo.append(t)
    hashes = {t.scenario_id: t.config_hash for t in tasks}
    if progress:
        progress(None, len(rows), len(tasks))

    def on_row(row: dict) -> None:
        write_row(out, row, hashes[row["scenario_id"]])
        rows[row["scenario_id"]] = row
        if progress:
            progress(row, len(rows), len(tasks))

    execute(todo, worker, on_row, task_fn)
    return [rows[t.scenario_id] for t in tasks if t.scenario_id in rows]


def collect_rows(out: Path, tasks: Iterable[Task]) -> list[dict]:
    """The rows already stored in ``out`` for ``tasks`` (after an interruption)."""
    found = []
    for t in tasks:
        r = read_row(out, t.scenario_id, t.config_hash)
        if r is not None:
            found.append(r)
    return found
