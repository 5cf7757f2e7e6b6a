"""worker=ray against a real local Ray instance (``make test-ray`` installs the ``ray`` extra and
runs these; without Ray they are skipped, and the address check still runs)."""

from __future__ import annotations

import socket

import pandas as pd
import pytest

from sah_cli.cli.main import main
from sah_cli.experiments.runner import Task, config_hash, run_tasks, simulate_task
from sah_cli.scenario.splits import cache_file

try:
    import ray
except ImportError:  # the clean environment: Ray is the optional extra
    ray = None

needs_ray = pytest.mark.skipif(ray is None, reason="Ray is not installed (pip install '.[ray]' or make test-ray)")
#: columns that depend on the machine's speed, not on the simulation
TIMING = ("planner_ms_mean", "planner_ms_median", "planner_ms_max", "sim_overhead_ms", "wall_s")


@pytest.fixture(scope="module")
def local_ray():
    """One local Ray for the module, 2 CPUs, no dashboard; the runner uses it as it is."""
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


def _closed_port() -> int:
    """A local TCP port where nothing listens (bound, then released)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.ray
@needs_ray
def test_ray_worker_gives_the_sequential_rows(local_ray, small_interplan, cache_dir, tmp_path, capsys):
    common = ["simulate", "--split", "interplan", "split.per_type=1", "split.limit=3", "planner=idm",
              "max_steps=40", f"cache_dir={cache_dir}"]
    assert main([*common, "worker=sequential", "--out", str(tmp_path / "seq")]) == 0
    assert main([*common, "worker=ray", "--out", str(tmp_path / "ray")]) == 0
    seq = pd.read_csv(tmp_path / "seq" / "results.csv").drop(columns=list(TIMING))
    by_ray = pd.read_csv(tmp_path / "ray" / "results.csv").drop(columns=list(TIMING))
    assert len(seq) == 3 and (seq["status"] == "ok").all()
    pd.testing.assert_frame_equal(seq, by_ray)


@pytest.mark.ray
@needs_ray
def test_a_task_that_raises_on_ray_is_a_failed_row(local_ray, small_val14, cache_dir, tmp_path):
    planner = {"name": "idm"}
    tasks = [Task(scenario_id=sc.id, scenario_type=sc.type, scenario_file=str(cache_file(cache_dir, sc.id)),
                  split="val14", planner=planner, observation={"name": "nonreactive"}, controller="two_stage",
                  config_hash=config_hash(planner), max_steps=20) for sc in small_val14[:3]]
    doomed = tasks[1].scenario_id

    def task_fn(task):  # defined here, so that Ray ships it by value to its workers
        if task.scenario_id == doomed:
            raise RuntimeError("planner blew up")
        return simulate_task(task)

    rows = run_tasks(tasks, tmp_path, {"name": "ray"}, task_fn=task_fn)
    assert [r["scenario_id"] for r in rows] == [t.scenario_id for t in tasks]
    assert [r["status"] for r in rows] == ["ok", "failed", "ok"]
    assert rows[1]["error"] == "ray task failed: RuntimeError: planner blew up"
    assert rows[1]["scenario_type"] == tasks[1].scenario_type and rows[1]["planner"] == "idm"
    # the failed row is stored like any other, and the others equal a sequential run
    seq = run_tasks(tasks, tmp_path / "seq", {"name": "sequential"})
    assert [r["score"] for r in (rows[0], rows[2])] == [seq[0]["score"], seq[2]["score"]]


@pytest.mark.parametrize("address", ["127.0.0.1:{port}", "ray://127.0.0.1:{port}"])
def test_unreachable_ray_address_is_a_one_line_error(address, small_interplan, cache_dir, tmp_path, capsys):
    """Runs with or without Ray: the address is checked before Ray is imported or started."""
    addr = address.format(port=_closed_port())
    rc = main(["simulate", "--split", "interplan", "split.per_type=1", "split.limit=1", f"cache_dir={cache_dir}",
               "worker=ray", f"worker.address={addr}", "worker.connect_timeout_s=5", "--out", str(tmp_path)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    # one error line, the last (above it at most the progress bar, which shows no scenario done)
    assert [line for line in err if line.startswith("error")] == [err[-1]]
    assert err[-1].startswith(f"error: worker=ray: nothing answers at {addr} within 5 s")
    assert not any("Traceback" in line for line in err)
    assert not (tmp_path / "rows").exists()


@pytest.mark.parametrize("override, message", [
    ("worker.address=localhost", "expected ray://HOST:PORT, HOST:PORT or auto"),
    ("worker.connect_timeout_s=0", "worker.connect_timeout_s must be a number > 0"),
])
def test_bad_ray_worker_settings_are_one_line_errors(override, message, small_interplan, cache_dir, tmp_path, capsys):
    rc = main(["simulate", "--split", "interplan", "split.per_type=1", "split.limit=1", f"cache_dir={cache_dir}",
               "worker=ray", override, "--out", str(tmp_path)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and [line for line in err if line.startswith("error")] == [err[-1]] and message in err[-1]
