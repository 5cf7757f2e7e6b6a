"""The closed loop, the IDM / log-replay planners, the runner and `sah simulate`."""

from __future__ import annotations

import dataclasses
import gc
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from sah_cli.cli.main import main
from sah_cli.experiments.runner import Task, config_hash, read_row, run_tasks, simulate_task
from sah_cli.metrics import RESULT_KEYS
from sah_cli.planners.idm import IDMPlanner, IDMPlannerConfig, idm_step
from sah_cli.planners.log_replay import LogReplayPlanner
from sah_cli.planners.registry import build_planner, check_planner
from sah_cli.reports.tables import summary_frame
from sah_cli.scenario.scenario import HISTORY_STEPS
from sah_cli.scenario.splits import cache_file
from sah_cli.sim.controllers import build_controller
from sah_cli.sim.loop import PlannerError, run_scenario
from sah_cli.sim.observations import build_observation
from sah_cli.sim.types import AgentFrame, PlannerInput, Trajectory
from sah_cli.types import SahError, StateIdx


class _Spy:
    """Records what the loop gives the planner; drives like the expert."""

    name = "spy"

    def __init__(self, scenario):
        self.inner = LogReplayPlanner(scenario)
        self.inputs: list[PlannerInput] = []

    def initialize(self, init):
        self.init = init

    def compute_trajectory(self, inp):
        self.inputs.append(inp)
        return self.inner.compute_trajectory(inp)


def test_loop_gives_the_planner_only_the_present(small_val14):
    sc = small_val14[3]  # stopping_with_lead
    spy = _Spy(sc)
    run, info = run_scenario(sc, spy, build_observation("nonreactive"), build_controller("two_stage"), max_steps=40)
    assert len(spy.inputs) == 40 == info.planner_calls
    assert run.num_steps == 41 and run.agents.num_steps == 41
    first = spy.inputs[0]
    assert first.iteration == 0 and first.ego_history.shape == (21, 11)
    np.testing.assert_allclose(first.ego_history, sc.ego[: HISTORY_STEPS + 1])
    for inp in spy.inputs:
        c = inp.ego_state[:2]
        if len(inp.agents):
            assert np.hypot(*(inp.agents.states[:, :2] - c).T).max() <= 100.0 + 3.0
        assert not inp.ego_history.flags.writeable  # frozen: the planner cannot change the simulator
    # the simulated history grows by the controller's states, not by the log
    np.testing.assert_allclose(spy.inputs[10].ego_history[-1], run.ego[10])
    assert all(ms >= 0 for ms in info.planner_ms)


def test_long_tail_run_stops_at_the_goal(small_interplan):
    from sah_cli.geometry import project_points

    sc = small_interplan[5]  # low_traffic_density: its goal lies beyond the end of the expert's log
    assert sc.early_stop
    full_len = sc.num_steps - HISTORY_STEPS  # ego states of a full-duration run
    # put the goal where the expert is at t = 6 s (driving at ~11 m/s): log replay passes it mid-run
    k_goal = 60
    assert sc.ego[HISTORY_STEPS + k_goal, StateIdx.VX] > 5.0
    moved = dataclasses.replace(sc, goal=sc.ego[HISTORY_STEPS + k_goal, :3].copy())

    def simulate(s):
        return run_scenario(s, LogReplayPlanner(s), build_observation("interplan"), build_controller("two_stage"))

    run, info = simulate(moved)
    assert run.ended_early
    assert abs((run.num_steps - 1) - k_goal) <= 5 and info.planner_calls == run.num_steps - 1
    assert run.agents.num_steps == run.num_steps == len(run.light_states)
    # it stops at the first state whose projection on the reference passes the goal's (less 0.1 m)
    ref = sc.expert_reference[:, :2]
    s_ref = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(ref, axis=0), axis=1))])
    s_ego = project_points(ref, s_ref, run.ego[:, :2])[0]
    s_goal = project_points(ref, s_ref, moved.goal[None, :2])[0][0]
    assert s_ego[-1] >= s_goal - 0.1 and (s_ego[:-1] < s_goal - 0.1).all()
    # the same goal does not end a run without early stop (the regular types): it runs to the end
    run, _ = simulate(dataclasses.replace(moved, early_stop=False))
    assert not run.ended_early and run.num_steps == full_len


class _Broken:
    name = "broken"

    def __init__(self, kind):
        self.kind = kind

    def initialize(self, init):
        pass

    def compute_trajectory(self, inp):
        if self.kind == "raise":
            raise ZeroDivisionError("boom")
        st = np.tile(inp.ego_state, (10, 1))
        st[5, 0] = np.nan
        return Trajectory(states=st)


@pytest.mark.parametrize("kind, text", [("raise", "ZeroDivisionError"), ("nan", "non-finite")])
def test_planner_failures_are_errors_not_crashes(small_val14, kind, text):
    with pytest.raises(PlannerError, match=text):
        run_scenario(small_val14[0], _Broken(kind), build_observation("nonreactive"), build_controller("two_stage"))
    assert gc.get_freeze_count() == 0  # a failed run unfreezes too


def test_collector_is_frozen_during_the_run_only(small_val14):
    """The objects alive when the run starts are exempt from the cyclic collector while it runs
    (its full collections fell inside planner calls) and handed back afterwards."""

    class _Peek(_Spy):
        def compute_trajectory(self, inp):
            self.frozen = gc.get_freeze_count()
            return super().compute_trajectory(inp)

    sc = small_val14[0]
    peek = _Peek(sc)
    assert gc.get_freeze_count() == 0
    run_scenario(sc, peek, build_observation("nonreactive"), build_controller("two_stage"), max_steps=3)
    assert peek.frozen > 1000  # the scenario, the map, the planner, the test session
    assert gc.get_freeze_count() == 0


# ---------------------------------------------------------------------------- IDM planner
def test_idm_formula_free_road_and_close_lead():
    cfg = IDMPlannerConfig()
    assert idm_step(0.0, 10.0, 1e9, 0.0, cfg) == pytest.approx(1.0)  # accel_max from standstill
    assert idm_step(10.0, 10.0, 1e9, 10.0, cfg) == pytest.approx(0.0, abs=1e-9)  # at the target speed
    assert idm_step(10.0, 10.0, 2.0, 0.0, cfg) == -3.0  # clipped to decel_max
    # nuPlan's IDMPolicy: the gap is floored at min_gap (1 m), s* is not clamped at zero
    assert idm_step(2.0, 10.0, 0.2, 2.0, cfg) == idm_step(2.0, 10.0, 1.0, 2.0, cfg)
    s_star = 1.0 + 5.0 * 1.5 + 5.0 * (5.0 - 30.0) / (2.0 * np.sqrt(3.0))  # -26.6 m: a much faster lead
    assert idm_step(5.0, 10.0, 40.0, 30.0, cfg) == pytest.approx(1.0 - 0.5**4 - (s_star / 40.0) ** 2)
    with pytest.raises(ValueError):
        IDMPlannerConfig(headway_time=-1.0)


def _idm_input(sc, agents=None, lights=None):
    return PlannerInput(iteration=0, time_s=0.0, ego_history=sc.ego[: HISTORY_STEPS + 1],
                        agents=agents if agents is not None else AgentFrame.empty(),
                        light_states=lights if lights is not None else {}, map=sc.map, route=sc.route, goal=sc.goal)


def test_idm_drives_on_and_stops_for_a_car_ahead(small_val14):
    sc = small_val14[5]  # high_magnitude_speed: a free road
    planner = IDMPlanner()
    from sah_cli.sim.types import PlannerInitialization

    planner.initialize(PlannerInitialization(sc.map, sc.route, sc.goal))
    free = planner.compute_trajectory(_idm_input(sc))
    assert free.states.shape == (17, 11) and free.dt == 0.5
    # on a free road it heads for the starting lane's limit, at least the ego speed (nuPlan v1.x)
    v_start = float(sc.ego[HISTORY_STEPS, StateIdx.VX])
    limit = float(sc.map.lanes[planner.path.lanes[0]].speed_limit)
    assert planner.target == pytest.approx(max(limit, v_start))
    assert abs(planner.target - 10.0) > 1.0  # the test is only meaningful off devkit v0.2's 10 m/s
    v_end = free.states[-1, StateIdx.VX]
    assert planner.target - 1.5 < v_end <= planner.target  # 8 s of IDM's a = 1 m/s^2 towards it
    assert np.hypot(*(free.states[-1, :2] - free.states[0, :2])) > 8.0 * 0.8 * min(v_start, planner.target)
    # use_speed_limit=false: devkit v0.2, whose target setter never stored the limit: always 10 m/s
    v02 = IDMPlanner(IDMPlannerConfig(use_speed_limit=False))
    v02.initialize(PlannerInitialization(sc.map, sc.route, sc.goal))
    fixed = v02.compute_trajectory(_idm_input(sc))
    assert v02.target == 10.0 and abs(fixed.states[-1, StateIdx.VX] - 10.0) < 0.5
    # a stopped car 35 m ahead on the path: the plan ends behind it, nearly stopped; at 70 m it is
    # beyond nuPlan's 40 m occupancy radius and not seen yet
    path = planner.path
    ego = sc.ego[HISTORY_STEPS]
    from sah_cli.geometry import project_points

    s_ego = float(project_points(path.xy, path.s, ego[None, :2])[0][0])

    def car_at(d: float) -> AgentFrame:
        xy = path.point(s_ego + d)
        yaw = float(path.heading_at(s_ego + d))
        return AgentFrame(np.array([99]), np.array([0]), np.array([[4.5, 2.0, 1.5]]),
                          np.array([[xy[0], xy[1], yaw, 0.0, 0.0]]))

    far = planner.compute_trajectory(_idm_input(sc, agents=car_at(70.0)))
    assert np.allclose(far.states, free.states)
    slow = _idm_input(sc, agents=car_at(35.0))  # at 8 m/s, so that 3 m/s^2 can stop it in time
    hist = slow.ego_history.copy()
    hist[-1, StateIdx.VX] = 8.0
    blocked = planner.compute_trajectory(dataclasses.replace(slow, ego_history=hist))
    end = blocked.states[-1]
    s_end = float(project_points(path.xy, path.s, end[None, :2])[0][0])
    assert s_end < s_ego + 35.0 - 2.25 - 4.049  # the front bumper stays behind the car's rear
    assert s_end - s_ego > 10.0  # it drove towards it
    assert blocked.states[-1, StateIdx.VX] < 3.0


def test_idm_brakes_for_an_object_touching_its_footprint(small_val14):
    """nuPlan unites the corridor with the ego's footprint: a car overlapping the ego's rear is the
    lead at distance 0 (hard braking); one a metre behind the rear bumper is not seen."""
    from sah_cli.sim.types import PACIFICA, PlannerInitialization

    sc = next(s for s in small_val14 if s.type == "high_magnitude_speed")
    planner = IDMPlanner()
    planner.initialize(PlannerInitialization(sc.map, sc.route, sc.goal))

    def plan(agents=None) -> np.ndarray:
        inp = _idm_input(sc, agents=agents)
        hist = inp.ego_history.copy()
        hist[-1, StateIdx.VX] = 8.0  # below the target (the lane's limit): free road means accelerating
        return planner.compute_trajectory(dataclasses.replace(inp, ego_history=hist)).states

    ego = sc.ego[HISTORY_STEPS]
    yaw = float(ego[StateIdx.YAW])
    back = np.array([np.cos(yaw), np.sin(yaw)])

    def follower(gap: float) -> AgentFrame:
        # a 4.5 m car whose front bumper is ``gap`` behind the ego's rear bumper (negative: overlap)
        c = ego[:2] - back * (PACIFICA.rear_length + gap + 2.25)
        return AgentFrame(np.array([7]), np.array([0]), np.array([[4.5, 2.0, 1.5]]),
                          np.array([[c[0], c[1], yaw, 11.0, 0.0]]))

    free = plan()
    assert free[1, StateIdx.VX] > 8.0
    assert np.allclose(plan(follower(1.0)), free)
    assert plan(follower(-0.5))[1, StateIdx.VX] == pytest.approx(8.0 - 3.0 * 0.5)  # decel_max


def test_idm_red_light_ahead_and_behind(small_val14):
    """nuPlan's IDM stops before a red connector ahead, and stops where it is when the connector
    its footprint overlaps turns red (the red polygon is at distance 0)."""
    from sah_cli.sim.types import PlannerInitialization
    from sah_cli.types import LightState

    sc = next(s for s in small_val14 if s.type == "starting_straight_traffic_light_intersection_traversal")
    planner = IDMPlanner()
    planner.initialize(PlannerInitialization(sc.map, sc.route, sc.goal))
    planner.compute_trajectory(_idm_input(sc))
    path = planner.path
    conn = next(lid for lid in path.lanes if sc.map.lanes[lid].is_connector)
    group = sc.map.lanes[conn].light_group
    start = path.lane_start[conn]

    def plan_from(s: float, light: int) -> np.ndarray:
        ego = sc.ego[: HISTORY_STEPS + 1].copy()
        xy, yaw = path.point(s), float(path.heading_at(s))
        ego[-1, StateIdx.X], ego[-1, StateIdx.Y], ego[-1, StateIdx.YAW] = xy[0], xy[1], yaw
        ego[-1, StateIdx.VX] = 8.0
        inp = PlannerInput(iteration=1, time_s=0.1, ego_history=ego, agents=AgentFrame.empty(),
                           light_states={group: light}, map=sc.map, route=sc.route, goal=sc.goal)
        states = planner.compute_trajectory(inp).states
        from sah_cli.geometry import project_points
        return project_points(path.xy, path.s, states[:, :2])[0], states[:, StateIdx.VX]

    # 40 m before the junction, red: it stops with its front bumper before the connector
    s_end, v = plan_from(start - 40.0, LightState.RED)
    assert s_end[-1] + 4.049 <= start + 0.5 and v[-1] < 0.5
    # inside the connector when it turns red: it brakes to a stop right there (8 m/s, 3 m/s^2)
    s_end, v = plan_from(start + 3.0, LightState.RED)
    assert v[-1] == 0.0 and s_end[-1] - (start + 3.0) < 8.0**2 / (2 * 3.0) + 4.0
    # the same place on green: it drives on
    s_end, v = plan_from(start + 3.0, LightState.GREEN)
    assert s_end[-1] - (start + 3.0) > 50.0


# ---------------------------------------------------------------------------- runner
def _tasks(rows_scenarios, cache, planner, observation="auto"):
    cfg = {"planner": planner, "observation": {"name": observation}}
    h = config_hash(cfg)
    return [Task(scenario_id=sc.id, scenario_type=sc.type, scenario_file=str(cache_file(cache, sc.id)),
                 split=sc.id.split("/")[0], planner=planner, observation={"name": observation},
                 controller="two_stage", config_hash=h, max_steps=30) for sc in rows_scenarios]


def test_failed_scenario_is_a_row(cache_dir, small_val14, tmp_path):
    task = _tasks(small_val14[:1], cache_dir, {"name": "idm", "headway_time": -1.0})[0]
    row = simulate_task(task)
    assert row["status"] == "failed" and "headway_time" in row["error"]
    missing = Task(**{**task.__dict__, "scenario_file": str(tmp_path / "nope.mcap"),
                      "planner": {"name": "idm"}})
    row = simulate_task(missing)
    assert row["status"] == "failed" and "nope.mcap" in row["error"]


def test_sequential_and_process_workers_agree_and_resume(cache_dir, small_val14, tmp_path):
    scs = small_val14[:4]
    tasks = _tasks(scs, cache_dir, {"name": "idm"})
    seq = run_tasks(tasks, tmp_path / "seq", {"name": "sequential"})
    par = run_tasks(tasks, tmp_path / "par", {"name": "process", "workers": 2})
    assert [r["scenario_id"] for r in seq] == [t.scenario_id for t in tasks]
    assert [r["score"] for r in seq] == [r["score"] for r in par]
    assert all(r["status"] == "ok" for r in seq)
    # interrupted run: only the first two finished; the re-run does the other two only
    out = tmp_path / "resume"
    run_tasks(tasks[:2], out, {"name": "sequential"})
    stamps = {t.scenario_id: os.stat(out / "rows" / f"{t.scenario_id.replace('/', '__')}.json").st_mtime_ns
              for t in tasks[:2]}
    calls = []
    again = run_tasks(tasks, out, {"name": "sequential"}, progress=lambda row, d, n: calls.append(row))
    assert sum(r is not None for r in calls) == 2  # two new rows, two kept
    assert [r["score"] for r in again] == [r["score"] for r in seq]
    for sid, st in stamps.items():
        assert os.stat(out / "rows" / f"{sid.replace('/', '__')}.json").st_mtime_ns == st
    # another configuration does not reuse the rows
    assert read_row(out, tasks[0].scenario_id, "other") is None


def test_ray_worker_without_ray_is_a_clear_error(cache_dir, small_val14, tmp_path):
    try:
        import ray  # noqa: F401
    except ImportError:
        with pytest.raises(SahError, match="pip install"):
            run_tasks(_tasks(small_val14[:2], cache_dir, {"name": "idm"}), tmp_path, {"name": "ray"})
    else:  # pragma: no cover - Ray installed
        pytest.skip("Ray is installed")


def test_summary_counts_failures_as_zero():
    df = pd.DataFrame([
        {"scenario_type": "stopping_with_lead", "score": 80.0, "status": "ok"},
        {"scenario_type": "stopping_with_lead", "score": float("nan"), "status": "failed"},
        {"scenario_type": "nudge", "score": 50.0, "status": "ok"},
    ])
    s = summary_frame(df).set_index("scenario_type")
    assert s.loc["stopping_with_lead", "score"] == 40.0 and s.loc["stopping_with_lead", "failed"] == 1
    assert s.loc["overall", "score"] == pytest.approx(130.0 / 3)
    assert list(s.index) == ["stopping_with_lead", "nudge", "overall"]  # the paper's type order


def test_registry_errors(small_val14):
    with pytest.raises(SahError, match="valid"):
        build_planner({"name": "nope"}, small_val14[0])
    with pytest.raises(SahError, match="planner.search.population"):
        build_planner({"name": "diffusion_es", "search": {"population": 3}}, small_val14[0])
    with pytest.raises(SahError, match="planner.regulator: must be a mapping"):
        build_planner({"name": "sah_drive", "regulator": 3}, small_val14[0])
    with pytest.raises(SahError, match="unknown key.*bogus"):
        build_planner({"name": "idm", "bogus": 1}, small_val14[0])
    with pytest.raises(SahError, match="planner.use_speed_limit: must be true or false"):
        build_planner({"name": "idm", "use_speed_limit": "maybe"}, small_val14[0])
    with pytest.raises(SahError, match="target_velocity must be positive"):
        build_planner({"name": "idm", "target_velocity": -3}, small_val14[0])
    with pytest.raises(SahError, match="planner.horizon_s: must be a positive number, got 'abc'"):
        build_planner({"name": "log_replay", "horizon_s": "abc"}, small_val14[0])
    with pytest.raises(SahError, match="unknown key.*bogus"):
        check_planner({"name": "log_replay", "horizon_s": 8.0, "bogus": 1})


# ---------------------------------------------------------------------------- CLI
def test_sah_simulate_writes_the_run_folder(cache_dir, small_val14, tmp_path, capsys):
    out = tmp_path / "run"
    rc = main(["simulate", "--split", "val14", "split.per_type=1", "split.limit=3", "planner=log_replay",
               "observation=nonreactive", "worker=sequential", f"cache_dir={cache_dir}", "max_steps=40",
               "--out", str(out)])
    assert rc == 0
    for name in ("config.yaml", "simulate.log", "results.csv", "results.parquet", "summary.csv", "summary.md"):
        assert (out / name).exists(), name
    from sah_cli.scenario.recipes import GENERATOR_VERSION

    assert f"generator_version: {GENERATOR_VERSION}" in (out / "config.yaml").read_text()  # sah report checks it
    df = pd.read_csv(out / "results.csv")
    assert len(df) == 3 and (df["status"] == "ok").all()
    need = {"scenario_id", "scenario_type", "split", "planner", "observation", "score", "status", "error",
            "planner_ms_mean", "planner_ms_median", "planner_ms_max", "planner_calls"}
    assert need <= set(df.columns) and set(k for k in RESULT_KEYS) - {"score"} <= set(df.columns)
    assert (df["planner_calls"] == 40).all()
    pq = pd.read_parquet(out / "results.parquet")
    assert list(pq["scenario_id"]) == list(df["scenario_id"])
    assert "overall" in (out / "summary.md").read_text()
    assert "| overall |" in capsys.readouterr().out


@pytest.mark.parametrize("args, text", [
    (["planner=nope"], "unknown planner 'nope'; valid"),
    (["planner=diffusion_es", "planner.search.population=3"], "planner.search.population"),
    (["max_steps=0"], "max_steps"),
    (["worker=nope"], "unknown worker 'nope'; valid"),
    (["worker=sequential", "worker.threads=0"], "worker.threads must be an integer >= 1"),
    (["planner=idm", "controller=command_replay"], "planner idm stores none"),
    (["controller=nope"], "unknown controller 'nope'"),
    (["observation=interplan", "observation.default_behavior=polite"],
     "observation interplan: observation.default_behavior must be one of"),
])
def test_sah_simulate_bad_input(cache_dir, tmp_path, capsys, args, text):
    rc = main(["simulate", "--split", "val14", "split.per_type=1", "split.limit=1", f"cache_dir={cache_dir}",
               *args, "--out", str(tmp_path / "x")])
    assert rc == 2
    err = capsys.readouterr().err
    assert text in err and err.strip().count("\n") == 0


def test_row_files_are_valid_json(cache_dir, small_val14, tmp_path):
    tasks = _tasks(small_val14[:1], cache_dir, {"name": "idm"})
    run_tasks(tasks, tmp_path, {"name": "sequential"})
    data = json.loads(next((tmp_path / "rows").glob("*.json")).read_text())
    assert data["config_hash"] == tasks[0].config_hash and data["row"]["status"] == "ok"
    assert isinstance(data["row"]["score"], float) and Path(tasks[0].scenario_file).exists()


def test_av2_split_runs_real_logs_and_reports_a_broken_folder(tmp_path, capsys):
    import shutil

    from sah_cli.scenario.splits import default_av2_root

    root = tmp_path / "logs"
    sample = next(p for p in default_av2_root().iterdir() if p.is_dir())
    shutil.copytree(sample, root / sample.name)
    broken = root / "broken-log"
    shutil.copytree(sample, broken)
    (broken / "city_SE3_egovehicle.feather").unlink()
    out = tmp_path / "run"
    rc = main(["simulate", "--split", "av2", f"split.root={root}", "planner=log_replay", "observation=nonreactive",
               "worker=sequential", f"cache_dir={tmp_path / 'cache'}", "--out", str(out)])
    assert rc == 0
    df = pd.read_csv(out / "results.csv").set_index("scenario_id")
    assert df.loc[f"av2/{sample.name}", "status"] == "ok" and df.loc[f"av2/{sample.name}", "score"] >= 95
    bad = df.loc["av2/broken-log"]
    assert bad["status"] == "failed" and "city_SE3_egovehicle.feather" in bad["error"]
    assert "\n" not in bad["error"]


def _sah_process(args: list[str], cache_dir) -> subprocess.Popen:

    env = dict(os.environ, SAH_CACHE_DIR=str(cache_dir))
    # Ctrl-C as in a terminal: a test suite started in the background (nohup, `cmd &` in a script)
    # inherits SIGINT ignored, and Python then installs no KeyboardInterrupt handler of its own
    code = ("import signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
            "from sah_cli.cli.main import main; sys.exit(main())")
    return subprocess.Popen([sys.executable, "-c", code, *args], env=env, start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def _wait_for(condition, proc: subprocess.Popen, what: str, hang_guard_s: float = 600.0) -> None:
    """Wait until ``condition()`` holds. Nothing races here: the gate planner holds the run until
    the test opens the gate, so the condition is bound to come; the guard only stops a hung test."""
    import time

    start = time.monotonic()
    while not condition():
        assert proc.poll() is None, f"the run ended while waiting for {what}: {proc.communicate()[1]}"
        assert time.monotonic() - start < hang_guard_s, f"no {what} after {hang_guard_s:.0f} s"
        time.sleep(0.05)


@pytest.fixture(scope="module")
def gated_interplan(cache_dir, small_interplan, tmp_path_factory):
    """The arguments of a gated 8-scenario interplan run (IDM behind the gate planner: the first two
    scenarios run free, every other one waits at its first call until ``gate/open`` exists), and the
    results of the same run finished without interruption."""
    gate = tmp_path_factory.mktemp("gate")
    free = [s.id for s in small_interplan[:2]]
    args = ["simulate", "--split", "interplan", "split.per_type=1", "planner=idm", "planner.name=gate",
            "+planner.inner=idm", f"+planner.gate_dir={gate}", f"+planner.free=[{','.join(free)}]",
            "max_steps=60", "worker=process", "worker.workers=2"]
    clean_out = tmp_path_factory.mktemp("clean")
    (gate / "open").touch()
    clean = _sah_process([*args, "--out", str(clean_out)], cache_dir)
    _, err = clean.communicate(timeout=600)
    assert clean.returncode == 0, err
    (gate / "open").unlink()
    clean_rows = pd.read_csv(clean_out / "results.csv").sort_values("scenario_id").reset_index(drop=True)
    assert len(clean_rows) == 8 and (clean_rows["status"] == "ok").all()
    return {"args": args, "gate": gate, "free": free, "clean": clean_rows}


def _interrupt(gated, cache_dir, out: Path, sig: int) -> tuple[int, str]:
    """Run until both workers are held at the gate (the two free scenarios done), then send ``sig``
    to the whole process group; check that exactly the free scenarios' rows are on disk, whole."""
    gate = gated["gate"]
    for marker in gate.glob("*.held"):
        marker.unlink()
    (gate / "open").unlink(missing_ok=True)
    proc = _sah_process([*gated["args"], "--out", str(out)], cache_dir)
    rows = out / "rows"
    try:
        _wait_for(lambda: len(list(rows.glob("*.json"))) >= 2 and len(list(gate.glob("*.held"))) >= 2, proc,
                  "two finished rows and two scenarios held at the gate")
        os.killpg(proc.pid, sig)
        _, err = proc.communicate(timeout=300)
    finally:  # a failed check must not leave the run behind, held at the gate for the next test
        if proc.poll() is None:
            os.killpg(proc.pid, 9)
            proc.wait()
    names = sorted(p.name for p in rows.glob("*.json"))
    assert names == sorted(f"{sid.replace('/', '__')}.json" for sid in gated["free"])
    for path in rows.glob("*.json"):  # every row file on disk is whole
        assert json.loads(path.read_text())["row"]["status"] == "ok"
    return proc.returncode, err


def _rerun_equals_clean(gated, cache_dir, out: Path) -> None:
    """Open the gate and rerun into ``out``: the kept rows are not redone, results.csv is rebuilt
    with all 8 scenarios and its scores equal the uninterrupted run's."""
    kept = {p.name: p.stat().st_mtime_ns for p in (out / "rows").glob("*.json")}
    (gated["gate"] / "open").touch()
    rerun = _sah_process([*gated["args"], "--out", str(out)], cache_dir)
    _, err = rerun.communicate(timeout=600)
    assert rerun.returncode == 0, err
    assert {p.name: p.stat().st_mtime_ns for p in (out / "rows").glob("*.json") if p.name in kept} == kept
    a = pd.read_csv(out / "results.csv").sort_values("scenario_id").reset_index(drop=True)
    b = gated["clean"]
    assert len(a) == 8 and list(a["scenario_id"]) == list(b["scenario_id"])
    assert np.array_equal(a["score"].to_numpy(), b["score"].to_numpy())


def test_ctrl_c_then_rerun_finishes_without_redoing_rows(gated_interplan, cache_dir, tmp_path):
    """A real SIGINT to the whole `sah simulate` process group (as Ctrl-C in a terminal) while both
    workers are provably inside a scenario: exit 130 without waiting for them, the finished rows
    and a valid partial results file kept; the rerun skips the kept rows and equals a clean run."""
    import signal

    out = tmp_path / "interrupted"
    rc, err = _interrupt(gated_interplan, cache_dir, out, signal.SIGINT)
    assert rc == 130, err
    assert "interrupted" in err
    partial = pd.read_csv(out / "results.csv")
    assert len(partial) == 2 and (partial["status"] == "ok").all()
    _rerun_equals_clean(gated_interplan, cache_dir, out)


def test_hard_kill_then_rerun_rebuilds_the_results(gated_interplan, cache_dir, tmp_path):
    """SIGKILL of the whole process group (no handler runs): the row files on disk are whole, and
    the rerun rebuilds results.csv with scores equal to a clean run."""
    import signal

    out = tmp_path / "killed"
    rc, _ = _interrupt(gated_interplan, cache_dir, out, signal.SIGKILL)
    assert rc == -signal.SIGKILL
    assert not (out / "results.csv").exists()  # nothing got to write it
    _rerun_equals_clean(gated_interplan, cache_dir, out)


def test_resume_key_holds_the_scenario_digest(tmp_path):
    """A row simulated on a scenario whose content has changed since (another generator version,
    same id) must not be reused: the scenario digest is part of each task's key."""
    from omegaconf import OmegaConf

    from sah_cli.cli.simulate import build_tasks

    cfg = OmegaConf.create({"planner": {"name": "idm"}, "observation": {"name": "auto"},
                            "controller": {"name": "two_stage"}, "max_steps": None, "seed": 0, "logs": False,
                            "viz": False, "out": str(tmp_path), "split": {"name": "val14"}})
    row = {"id": "val14/stopping_with_lead/000", "type": "stopping_with_lead", "digest": "aaaa"}
    same = build_tasks(cfg, [row, dict(row)], tmp_path)
    changed = build_tasks(cfg, [dict(row, digest="bbbb")], tmp_path)
    assert same[0].config_hash == same[1].config_hash != changed[0].config_hash
    other_planner = build_tasks(OmegaConf.merge(cfg, {"planner": {"name": "log_replay"}}), [row], tmp_path)
    assert other_planner[0].config_hash != same[0].config_hash


def test_resume_key_holds_the_checkpoint_content(tmp_path):
    """A row simulated with a checkpoint that was retrained in place (same path, new weights) must
    not be reused: the checkpoint file's digest is part of each task's key."""
    from omegaconf import OmegaConf

    from sah_cli.cli.simulate import build_tasks

    ckpt = tmp_path / "model.pt"
    ckpt.write_bytes(b"weights, first training")
    cfg = OmegaConf.create({"planner": {"name": "sah_drive", "model": {"name": "d16", "checkpoint": str(ckpt)}},
                            "observation": {"name": "nonreactive"}, "controller": {"name": "command_replay"},
                            "max_steps": None, "seed": 0, "logs": False, "viz": False, "out": str(tmp_path),
                            "split": {"name": "val14"}})
    row = {"id": "val14/stopping_with_lead/000", "type": "stopping_with_lead", "digest": "aaaa"}
    first = build_tasks(cfg, [row], tmp_path)[0].config_hash
    assert build_tasks(cfg, [row], tmp_path)[0].config_hash == first
    ckpt.write_bytes(b"weights, second training")
    assert build_tasks(cfg, [row], tmp_path)[0].config_hash != first


@pytest.mark.parametrize("worker, expected", [({"name": "sequential", "threads": 3}, 3),
                                              ({"name": "sequential"}, 1),
                                              ({"name": "process"}, 1)])  # one task: runs in this process
def test_in_process_tasks_run_with_the_configured_torch_threads(worker, expected):
    """In this process the runner sets torch's thread count explicitly (torch's default, one per
    core, is much slower on a busy machine) and gives the caller's back afterwards."""
    import torch

    from sah_cli.experiments.runner import execute

    seen: list[int] = []
    original = torch.get_num_threads()
    torch.set_num_threads(2)  # the caller's setting, which the run must give back
    task = Task(scenario_id="val14/x/000", scenario_type="x", scenario_file="none", split="val14", planner={},
                observation={"name": "nonreactive"}, controller="two_stage", config_hash="h", logs_dir=None,
                viz_dir=None, max_steps=None, seed=0)
    try:
        execute([task], worker, on_row=lambda row: None, task_fn=lambda t: seen.append(torch.get_num_threads()) or {})
        assert seen == [expected] and torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(original)
