"""The generated benchmark: split definitions, determinism, caching, and the expert's quality."""

from __future__ import annotations

import numpy as np
import pytest

from sah_cli.geometry import project_points
from sah_cli.scenario import splits as splits_mod
from sah_cli.scenario.io import load_scenario
from sah_cli.scenario.recipes import generate
from sah_cli.scenario.recipes.common import expert_problems
from sah_cli.scenario.scenario import HISTORY_STEPS
from sah_cli.scenario.splits import SPLITS, ensure_split, load_split, split_spec
from sah_cli.types import AgentType, DENSITY_TYPES, LONG_TAIL_TYPES, NUPLAN_TYPES, OBSTACLE_TYPES, SahError, StateIdx


def test_split_definitions():
    ip, val, test = SPLITS["interplan"].entries(), SPLITS["val14"].entries(), SPLITS["test14-random"].entries()
    assert len(ip) == 80 and len(val) == 280 and len(test) == 280
    assert {t for _, t, _ in ip} == set(LONG_TAIL_TYPES)
    assert all(sum(1 for _, t, _ in val if t == ty) == 20 for ty in NUPLAN_TYPES)
    seeds = [s for spec in SPLITS.values() for _, _, s in spec.entries()]
    assert len(seeds) == len(set(seeds)), "seeds are disjoint across splits"
    assert len(split_spec("val14", per_type=3).entries()) == 42


def test_bad_split_inputs():
    with pytest.raises(SahError, match="valid splits: interplan"):
        split_spec("val15")
    assert split_spec("test14-hard").kind == "mined"  # mined from the pool by PDM-Closed
    with pytest.raises(SahError, match="per_type must be >= 1"):
        split_spec("val14", per_type=0)
    with pytest.raises(SahError, match="valid types"):
        generate("parallel_parking", "x/y/0", 1)


def test_every_type_has_its_shape(small_interplan, small_val14):
    assert [s.type for s in small_interplan] == list(LONG_TAIL_TYPES)
    assert [s.type for s in small_val14] == list(NUPLAN_TYPES)
    for sc in small_interplan:
        assert sc.duration_s == 30.0 and sc.early_stop and sc.num_steps == 321
        assert len(sc.expert_reference) == 301
    for sc in small_val14:
        assert sc.duration_s == 15.0 and not sc.early_stop and sc.num_steps == 171
        assert np.allclose(sc.expert_reference, sc.ego[20:, :3])


@pytest.mark.parametrize("which", ["interplan", "val14"])
def test_expert_solves_the_small_splits(which, small_interplan, small_val14):
    for sc in small_interplan if which == "interplan" else small_val14:
        assert expert_problems(sc) == [], sc.id


def test_long_tail_layouts(small_interplan):
    by_type = {s.type: s for s in small_interplan}
    for t in OBSTACLE_TYPES:
        sc = by_type[t]
        assert len(sc.obstacle_points) >= 1
        if t != "jaywalker":
            # obstacles start 20-60 m ahead of the ego at t = 0 (along its heading)
            ego0 = sc.ego[20]
            d = (sc.obstacle_points - ego0[:2]) @ np.array([np.cos(ego0[2]), np.sin(ego0[2])])
            assert 15.0 <= d.min() <= 65.0, (t, d.min())
    cz = by_type["construction_zone"]
    assert (cz.agents.types == AgentType.TRAFFIC_CONE).sum() >= 3
    acc = by_type["accident_zone"]
    assert 2 <= (acc.agents.stopped() & (acc.agents.types == AgentType.VEHICLE)).sum() <= 3
    jw = by_type["jaywalker"]
    peds = jw.agents.of_type(AgentType.PEDESTRIAN)
    assert np.isfinite(jw.agents.trigger_distance[peds]).all() and np.all(jw.agents.cross_time[peds] >= 15.0 - 1e-6)
    # triggered pedestrians are absent until the ego comes within 50 m
    assert not jw.agents.valid[peds, 0].any()
    for t in DENSITY_TYPES:
        sc = by_type[t]
        start_lane = sc.map.lane_at(sc.ego[20, :2], float(sc.ego[20, StateIdx.YAW]))
        assert start_lane not in sc.goal_lanes, "the goal lane needs a lane change"
        final_lane = sc.map.lane_at(sc.ego[-1, :2], float(sc.ego[-1, StateIdx.YAW]))
        assert final_lane in sc.goal_lanes
        assert sc.meta["behavior"] in ("assertive", "mixed", "cautious")


def test_regular_types_show_their_situation(small_val14):
    by_type = {s.type: s for s in small_val14}
    v = by_type["high_magnitude_speed"].ego[:, StateIdx.VX]
    assert v.max() > 13.0
    assert by_type["low_magnitude_speed"].ego[20:, StateIdx.VX].max() < 6.0
    assert by_type["stationary_in_traffic"].ego[20:60, StateIdx.VX].max() < 1.0
    lat = by_type["high_lateral_acceleration"].ego[:, StateIdx.AY]
    assert np.abs(lat).max() > 1.0
    sw = by_type["stopping_with_lead"].ego[:, StateIdx.VX]
    assert sw[20] > 3.0 and sw[-1] < 0.5
    long = by_type["behind_long_vehicle"].agents
    assert (long.size[:, 0] >= 10.0).any()
    ped = by_type["waiting_for_pedestrian_to_cross"]
    assert ped.agents.of_type(AgentType.PEDESTRIAN).any()
    # the ego yields: it slows well below its start speed for the crossing pedestrian
    assert ped.ego[20:, StateIdx.VX].min() < 0.4 * ped.ego[20, StateIdx.VX], "the ego yields to the pedestrian"
    lc = by_type["changing_lane"]
    lanes = lc.meta["ego_lanes"]
    rbs = [lc.map.lanes[x].roadblock for x in lanes if x in lc.map.lanes]
    assert len(lanes) > len(set(rbs)), "a lane change within a roadblock"
    for name in ("starting_left_turn", "starting_right_turn"):
        # it starts at the line and turns into the junction (a permissive turn may wait for a gap
        # first: gen-12's val14/starting_left_turn/000 waits 11 s and is 0.46 rad into its turn at
        # the end)
        sc = by_type[name]
        assert sc.ego[20, StateIdx.VX] < 1.0
        assert any(sc.map.lanes[x].is_connector for x in sc.meta["ego_lanes"] if x in sc.map.lanes), name
        turned = abs(np.unwrap(sc.ego[:, StateIdx.YAW])[-1] - sc.ego[20, StateIdx.YAW])
        assert turned > 0.3, name


def test_generation_is_deterministic_and_cached(tmp_path, monkeypatch):
    spec = split_spec("val14", per_type=1, types=("following_lane_with_lead", "behind_long_vehicle"))
    first = ensure_split(spec, tmp_path / "a", workers=1)
    again = ensure_split(spec, tmp_path / "a", workers=1)  # from the cache
    fresh = ensure_split(spec, tmp_path / "b", workers=2)  # regenerated in a process pool
    assert [r["digest"] for r in first] == [r["digest"] for r in again] == [r["digest"] for r in fresh]
    sc = next(load_split(spec, tmp_path / "a"))
    assert sc.digest == first[0]["digest"]
    # a new generator version invalidates the cache
    calls = []
    real = splits_mod._generate_one
    monkeypatch.setattr(splits_mod, "GENERATOR_VERSION", "test-bump")
    monkeypatch.setattr(splits_mod, "_generate_one", lambda a: calls.append(a) or real(a))
    ensure_split(spec, tmp_path / "a", workers=1)
    assert len(calls) == 2


def test_cached_file_round_trip(small_val14, cache_dir):
    sc = small_val14[0]
    again = load_scenario(splits_mod.cache_file(cache_dir, sc.id))
    assert again.digest == sc.digest
    assert np.array_equal(again.agents.states, sc.agents.states)


def test_expert_log_is_smooth_and_feasible(small_val14, small_interplan):
    for sc in small_val14 + small_interplan:
        ego = sc.ego
        assert np.abs(ego[:, StateIdx.STEER]).max() <= 0.6 + 1e-9
        step = np.linalg.norm(np.diff(ego[:, :2], axis=0), axis=1)
        v = 0.5 * (ego[1:, StateIdx.VX] + ego[:-1, StateIdx.VX])
        # the logged speed matches the logged motion (kinematic consistency)
        assert np.abs(step - v * sc.dt).max() < 0.25, sc.id
        assert np.abs(ego[:, StateIdx.AX]).max() < 6.5, sc.id


def test_route_follows_the_expert(small_val14):
    for sc in small_val14:
        lanes = [x for x in sc.meta["ego_lanes"] if x in sc.map.lanes]
        rbs = {sc.map.lanes[x].roadblock for x in lanes}
        assert rbs <= set(sc.route) | {sc.map.lanes[lanes[0]].roadblock}, sc.id

        def roadblocks_at(xy, sc=sc):
            return {sc.map.lanes[x].roadblock for x in sc.map.lanes_containing(xy)}

        # geometrically: every expert pose from t = 0 on lies in a lane of the route, which it
        # visits in order (starting in route[0]; a pose may also touch overlapping junction lanes),
        # or, while it passes a blocking vehicle through the oncoming lane (gen-13), in the
        # oncoming roadblock of the route's
        oncoming_pass = sc.meta.get("hard_tail_blocking", {}).get("pass") == "oncoming"
        i = 0
        for k in range(HISTORY_STEPS, sc.num_steps):
            here = roadblocks_at(sc.ego[k, :2])
            while i + 1 < len(sc.route) and sc.route[i + 1] in here:
                i += 1
            if oncoming_pass and sc.route[i] not in here:
                onc = {sc.map.lanes[ln.oncoming].roadblock for ln in
                       (sc.map.lanes[x] for x in sc.map.roadblocks[sc.route[i]].lanes) if ln.oncoming in sc.map.lanes}
                assert here & onc, (sc.id, k, sc.route[i], here)
                continue
            assert sc.route[i] in here, (sc.id, k, sc.route[i], here)
        # the goal lies in the route roadblock the expert ends in (or beside it, in the oncoming
        # lane, when the log ends during such a pass), and the goal lanes are its lanes
        assert sc.route[i] in roadblocks_at(sc.goal[:2]) or oncoming_pass, sc.id
        assert set(sc.goal_lanes) == set(sc.map.roadblocks[sc.route[i]].lanes), sc.id


@pytest.mark.slow
@pytest.mark.parametrize("name", ["interplan", "val14"])
def test_expert_solves_every_scenario_of_the_split(name, tmp_path_factory):
    """Acceptance: the expert log of every scenario is collision-free, stays in the drivable area,
    runs no red light and reaches its goal (long-tail: passes the obstacles / reaches the goal lane)."""
    cache = tmp_path_factory.mktemp(f"full-{name}")
    count = 0
    for sc in load_split(split_spec(name), cache, workers=2):
        assert expert_problems(sc) == [], sc.id
        count += 1
    assert count == (80 if name == "interplan" else 280)


def test_mining_keeps_the_worst_per_type_deterministically():
    from sah_cli.experiments.mining import select_hardest

    rows = [{"scenario_id": f"p/{t}/{k:03d}", "scenario_type": t, "score": float(s), "status": st}
            for t, k, s, st in [("a", 0, 50, "ok"), ("a", 1, 10, "ok"), ("a", 2, 10, "ok"), ("a", 3, 90, "failed"),
                                ("b", 0, 70, "ok"), ("b", 1, 60, "ok")]]
    keep = [r["scenario_id"] for r in select_hardest(rows, keep=2)]
    # failed counts as 0 (hardest), ties by id
    assert keep == ["p/a/003", "p/a/001", "p/b/001", "p/b/000"]
    assert [r["scenario_id"] for r in select_hardest(list(reversed(rows)), keep=2)] == keep


def _tiny_mined_list(path, types=("stationary_in_traffic", "starting_left_turn"), per_type=1, **changes):
    """A hand-made test14-hard list: the first ``per_type`` pool scenarios of ``types``, with their
    real digests, stamped with the current generator and mining configuration (or ``changes``)."""
    import json

    from sah_cli.experiments import mining

    entries = [e for e in splits_mod.split_spec("test14-hard-pool", per_type=per_type, types=types).entries()]
    data = {"split": "test14-hard", "pool": "test14-hard-pool", "pool_per_type": mining.POOL_PER_TYPE,
            "keep_per_type": mining.KEEP_PER_TYPE, "types": list(types),
            "generator_version": splits_mod.GENERATOR_VERSION, "mining_version": mining.MINING_VERSION,
            "miner": {"planner": "pdm_closed"}, "miner_config_hash": mining.miner_config_hash(),
            "scenarios": [{"id": sid, "type": t, "digest": generate(t, sid, seed).digest, "score": 50.0}
                          for sid, t, seed in entries]}
    data.update(changes)
    path.write_text(json.dumps(data))
    return data


def _listing(args, capsys):
    from sah_cli.cli.main import main

    rc = main(["scenarios", "--split", "test14-hard", "--format", "csv", *args])
    out, err = capsys.readouterr()
    return rc, [line.split(",") for line in out.splitlines()[1:]], err.strip()


def test_test14_hard_reads_its_list_and_generates_only_those(tmp_path, monkeypatch, capsys):
    from sah_cli.experiments import runner

    listed = _tiny_mined_list(tmp_path / "list.json")
    monkeypatch.setattr(runner, "run_tasks", lambda *a, **k: pytest.fail("the split was mined, not read"))
    cache = tmp_path / "cache"
    rc, rows, err = _listing([f"split.list={tmp_path / 'list.json'}", f"cache_dir={cache}",
                              "split.types=[stationary_in_traffic,starting_left_turn]"], capsys)
    assert rc == 0, err
    # in the order of the types asked for, with the listed digests; nothing else generated
    assert [(r[0], r[5]) for r in rows] == [(s["id"], s["digest"]) for s in listed["scenarios"]]
    assert sorted(p.name for p in (cache / "test14-hard-pool").glob("*.mcap")) == [
        "starting_left_turn__000.mcap", "stationary_in_traffic__000.mcap"]
    # the 14 types by default: this list has two, which is a one-line error naming the command
    rc, _, err = _listing([f"split.list={tmp_path / 'list.json'}", f"cache_dir={cache}"], capsys)
    assert rc == 2 and len(err.splitlines()) == 1
    assert "list.json has no " in err and "near_multiple_vehicles" in err
    assert "sah scenarios --split test14-hard --mine" in err


def test_the_shipped_test14_hard_list_matches_the_current_generator_and_miner(tmp_path):
    # a generator or PDM-Closed change that needs a re-mine fails here, not on a user's first run
    from sah_cli.experiments import mining
    from sah_cli.types import NUPLAN_TYPES

    path = mining.default_list_path()
    data = mining.read_list(path)
    mining.check_list(data, path, mining.POOL_PER_TYPE, mining.KEEP_PER_TYPE, NUPLAN_TYPES)
    ids = [s["id"] for s in data["scenarios"]]
    assert len(ids) == len(set(ids)) == 14 * mining.KEEP_PER_TYPE
    assert all(sum(s["type"] == t for s in data["scenarios"]) == mining.KEEP_PER_TYPE for t in NUPLAN_TYPES)
    pool = {sid: (t, seed) for sid, t, seed in splits_mod.split_spec("test14-hard-pool").entries()}
    assert set(ids) <= set(pool)
    # a few of the listed scenarios regenerate with exactly the listed digest
    for s in data["scenarios"][::70]:
        t, seed = pool[s["id"]]
        assert generate(t, s["id"], seed).digest == s["digest"]


@pytest.mark.parametrize("changes, message", [
    ({"generator_version": "gen-0"}, "made with generator gen-0, the current one is " + splits_mod.GENERATOR_VERSION),
    ({"miner_config_hash": "0123456789ab"}, "made with PDM-Closed config hash 0123456789ab"),
    ({"pool_per_type": 3}, "made with pool size per type 3, the current one is 100"),
    ({"scenarios": [{"id": "test14-hard-pool/starting_left_turn/000", "type": "starting_left_turn",
                     "digest": "ffffffffffffffff"}]}, "has ffffffffffffffff (the generator changed"),
    ({"scenarios": "missing"}, "lacks"),
])
def test_a_stale_test14_hard_list_is_a_one_line_error_naming_the_remine(changes, message, tmp_path, capsys):
    import json

    path = tmp_path / "list.json"
    data = _tiny_mined_list(path, types=("starting_left_turn",), **changes)
    if data["scenarios"] == "missing":
        del data["scenarios"]
        path.write_text(json.dumps(data))
    rc, rows, err = _listing([f"split.list={path}", f"cache_dir={tmp_path / 'cache'}",
                              "split.types=[starting_left_turn]"], capsys)
    assert rc == 2 and rows == [] and len(err.splitlines()) == 1
    assert message in err
    if "lacks" not in message:
        assert f"re-mine it: sah scenarios --split test14-hard --mine split.list={path}" in err


def test_test14_hard_without_a_list_and_mine_on_another_split(tmp_path, capsys):
    rc, _, err = _listing([f"split.list={tmp_path / 'none.json'}", f"cache_dir={tmp_path}"], capsys)
    assert rc == 2 and err == (f"error: test14-hard: no mined list at {tmp_path / 'none.json'}; mine it: "
                               f"sah scenarios --split test14-hard --mine split.list={tmp_path / 'none.json'}")
    from sah_cli.cli.main import main

    assert main(["scenarios", "--split", "val14", "mine=true"]) == 2
    assert "split val14 is not mined" in capsys.readouterr().err


def test_test14_hard_pool_generation_keeps_files_written_before_a_hard_kill(tmp_path, monkeypatch):
    """Mining's pool generation killed before it wrote its index (SIGKILL): the scenario files
    already written are taken back, not generated again; a file of another seed is."""
    entries = splits_mod.split_spec("test14-hard-pool", per_type=2, types=("starting_left_turn",)).entries()
    first = splits_mod.ensure_entries("test14-hard-pool", entries, tmp_path, workers=1)
    (tmp_path / "test14-hard-pool" / "index.json").unlink()  # what a kill before the index leaves
    monkeypatch.setattr(splits_mod, "_generate_one", lambda a: pytest.fail(f"{a[0]} generated again"))
    assert splits_mod.ensure_entries("test14-hard-pool", entries, tmp_path, workers=1) == first
    (tmp_path / "test14-hard-pool" / "index.json").unlink()
    moved = [(sid, t, seed + 7) for sid, t, seed in entries[:1]]
    with pytest.raises(pytest.fail.Exception, match="starting_left_turn/000 generated again"):
        splits_mod.ensure_entries("test14-hard-pool", moved, tmp_path, workers=1)


def test_mine_on_a_tiny_pool_writes_the_list_the_split_then_uses(tmp_path, capsys):
    """--mine: PDM-Closed on a 2-scenario pool, the worse kept; the split then reads that list."""
    import json

    from sah_cli.experiments import mining
    from sah_cli.experiments.runner import read_row

    path, cache = tmp_path / "mined.json", tmp_path / "cache"
    tiny = [f"split.list={path}", f"cache_dir={cache}", "split.pool_per_type=2", "split.keep_per_type=1",
            "split.types=[stationary_in_traffic]"]
    rc, rows, err = _listing(["--mine", "workers=2", *tiny], capsys)
    assert rc == 0, err
    data = json.loads(path.read_text())
    assert (data["pool_per_type"], data["keep_per_type"], data["generator_version"]) == (2, 1,
                                                                                        splits_mod.GENERATOR_VERSION)
    assert data["miner_config_hash"] == mining.miner_config_hash()
    # the kept scenario is the one PDM-Closed scored worst, by the mining rows stored in the cache
    hr = mining.mining_rows_hash()
    mined = []
    for sid, _, _ in splits_mod.split_spec("test14-hard-pool", per_type=2, types=("stationary_in_traffic",)).entries():
        digest = load_scenario(splits_mod.cache_file(cache, sid)).digest
        mined.append(read_row(mining.mining_rows_dir(cache), sid, mining.config_key(hr, digest)))
    worst = min(mined, key=lambda r: (r["score"] if r["status"] == "ok" else 0.0, r["scenario_id"]))
    assert [s["id"] for s in data["scenarios"]] == [worst["scenario_id"]]
    assert data["scenarios"][0]["score"] == worst["score"]
    assert [r[0] for r in rows] == [worst["scenario_id"]]
    # the split reads the list it wrote (no mining: the rows are there, the list is read)
    rc, again, err = _listing(tiny, capsys)
    assert rc == 0 and again == rows
    # and a list mined on another pool size is not silently used for the full-size split
    rc, _, err = _listing(tiny[:2] + ["split.types=[stationary_in_traffic]"], capsys)
    assert rc == 2 and "pool size per type 2, the current one is 100" in err


def test_a_remine_after_a_generator_change_simulates_only_changed_scenarios(tmp_path, monkeypatch):
    """Mining rows are keyed by the scenario digest, not the generator version: after a version bump
    that leaves a scenario's content alone, re-mining takes its stored row back (no simulation),
    while the list records the new version; a scenario whose content changed is simulated again."""
    import json

    from sah_cli.experiments import mining, runner

    path, cache = tmp_path / "mined.json", tmp_path / "cache"
    kw = dict(list_path=path, types=("stationary_in_traffic",), pool_per_type=2, keep_per_type=1, workers=1)
    first = mining.mine(cache, **kw)
    real_execute = runner.execute
    simulated: list[str] = []

    def counting_execute(todo, *args):
        simulated.extend(t.scenario_id for t in todo)
        return real_execute(todo, *args)

    monkeypatch.setattr(runner, "execute", counting_execute)
    monkeypatch.setattr(mining, "GENERATOR_VERSION", "gen-test")
    monkeypatch.setattr(splits_mod, "GENERATOR_VERSION", "gen-test")
    again = mining.mine(cache, **kw)
    assert simulated == []
    assert again["generator_version"] == "gen-test" and json.loads(path.read_text()) == again
    assert again["scenarios"] == first["scenarios"] and again["miner_config_hash"] != first["miner_config_hash"]
    # a pool scenario whose row key (its digest) no longer matches is simulated again
    sid = first["scenarios"][0]["id"]
    digest = load_scenario(splits_mod.cache_file(cache, sid)).digest
    row = runner.row_path(mining.mining_rows_dir(cache), sid)
    stored = json.loads(row.read_text())
    assert stored["config_hash"] == mining.config_key(mining.mining_rows_hash(), digest)
    row.write_text(json.dumps({**stored, "config_hash": mining.config_key(mining.mining_rows_hash(), "0" * 16)}))
    mining.mine(cache, **kw)
    assert simulated == [sid]


def _straight_two_lane_plan(seed: int, speed: float = 9.0):
    """A plan with only the ego, on a long straight Las Vegas lane that has a same-direction lane on
    its left (offside)."""
    from sah_cli.scenario.recipes.common import Plan, ego_spec, lanes_where, route_from, town_map

    m = town_map("las_vegas", 0)
    lanes = lanes_where(m, lambda ln: not ln.is_connector and ln.left is not None and ln.length > 200
                        and np.ptp(np.unwrap(ln.headings)) < 0.02)
    lane = lanes[0]
    rng = np.random.default_rng(seed)
    plan = Plan(town="las_vegas", map=m, duration_s=15.0,
                vehicles=[ego_spec(m, lane, 5.0, speed, route_from(m, lane, 400.0, rng), rng)])
    return plan, m.lanes[lane], rng


def _pdm_final_s(sc, lane):
    from omegaconf import OmegaConf

    from sah_cli.confdir import conf_dir
    from sah_cli.planners.registry import build_planner
    from sah_cli.sim.controllers import build_controller
    from sah_cli.sim.loop import run_scenario
    from sah_cli.sim.observations import build_observation

    cfg = OmegaConf.to_container(OmegaConf.load(conf_dir() / "planner" / "pdm_closed.yaml"), resolve=True)
    run, _ = run_scenario(sc, build_planner(cfg, sc), build_observation("nonreactive"), build_controller("two_stage"))
    return float(project_points(lane.centerline, lane.s, run.ego[-1:, :2])[0][0])


def test_a_lane_blocking_vehicle_is_passed_by_the_expert_through_the_next_lane_and_stops_pdm_closed():
    """The hard tail's double-parked vehicle: across the centreline, at least a gentle stop ahead;
    the expert pulls out into the free lane and back, PDM-Closed (no lane change) waits behind."""
    from sah_cli.geometry import box_corners
    from sah_cli.scenario.recipes.common import realise
    from sah_cli.scenario.recipes.hard_tail import BLOCKING_GAP, blocking_vehicle

    plan, ln, rng = _straight_two_lane_plan(11)
    keep_clear = blocking_vehicle(plan, rng)
    assert len(plan.statics) == 1 and plan.bypass is not None and plan.bypass.side_lanes == (ln.left,)
    st = plan.statics[0]
    assert not st.nudge and keep_clear and all(b.shape == (4, 2) for b in keep_clear)
    _, lat = project_points(ln.centerline, ln.s, box_corners(st.x, st.y, st.yaw, st.length, st.width))
    assert lat.min() < -0.5 and lat.max() > 0.5, "it covers the centreline"
    v = plan.vehicles[0].speed
    gap = plan.meta["hard_tail_blocking"]["ahead_m"]
    assert max(BLOCKING_GAP[0], v * v / 4 + v) <= gap <= max(BLOCKING_GAP[0], v * v / 4 + v) + 40.0
    # the pass (on the left, into the next lane) clears the vehicle's offside edge with the ego's width
    assert lat.max() + 2.297 / 2 + 0.5 < plan.bypass.offset < ln.width + 1.0
    sc, log = realise(plan, "val14/high_magnitude_speed/999", "high_magnitude_speed", 0, rng)
    assert expert_problems(sc, log) == []
    s_obs = float(project_points(ln.centerline, ln.s, np.array([[st.x, st.y]]))[0][0])
    s_ego, lat_ego = project_points(ln.centerline, ln.s, sc.ego[:, :2])
    assert s_ego[-1] > s_obs + st.length and lat_ego.max() > 2.0, "the expert gets past in the next lane"
    assert _pdm_final_s(sc, ln) < s_obs - st.length / 2 - 1.0, "PDM-Closed stops behind it"


def test_on_a_street_with_one_lane_each_way_the_blocking_vehicle_is_passed_through_the_oncoming_lane():
    """gen-13: where the ego's lane has no same-direction neighbour the expert's pass of the
    blocking vehicle goes through the oncoming lane once the gap there is clear; PDM-Closed waits."""
    from sah_cli.scenario.recipes.common import Plan, ego_spec, lanes_where, realise, route_from, town_map
    from sah_cli.scenario.recipes.hard_tail import blocking_vehicle

    m = town_map("pittsburgh", 0)
    lanes = lanes_where(m, lambda ln: not ln.is_connector and ln.left is None and ln.right is None
                        and ln.oncoming is not None and ln.length > 150 and np.ptp(np.unwrap(ln.headings)) < 0.02)
    lane = lanes[0]
    ln = m.lanes[lane]
    rng = np.random.default_rng(1)
    plan = Plan(town="pittsburgh", map=m, duration_s=15.0,
                vehicles=[ego_spec(m, lane, 5.0, 9.0, route_from(m, lane, 400.0, rng), rng)])
    assert blocking_vehicle(plan, rng)
    assert plan.bypass.side_lanes == (ln.oncoming,) and plan.meta["hard_tail_blocking"]["pass"] == "oncoming"
    st = plan.statics[0]
    sc, log = realise(plan, "val14/high_magnitude_speed/995", "high_magnitude_speed", 0, rng)
    assert expert_problems(sc, log) == []
    s_obs = float(project_points(ln.centerline, ln.s, np.array([[st.x, st.y]]))[0][0])
    s_ego, lat_ego = project_points(ln.centerline, ln.s, sc.ego[:, :2])
    past = s_ego > s_obs + st.length
    assert past.any() and lat_ego[s_ego < s_obs + st.length].max() > 2.0, "past it, over the centre line"
    assert _pdm_final_s(sc, ln) < s_obs - st.length / 2 - 1.0, "PDM-Closed stops behind it"


def test_a_stepping_out_pedestrian_crosses_ahead_of_the_expert_with_its_real_velocity():
    """The hard tail's mid-block pedestrian: from the kerb between two parked cars, timed on the
    expert's approach, logged (not scripted: its velocity is reported), and the expert lets it pass."""
    from sah_cli.scenario.recipes.common import realise
    from sah_cli.scenario.recipes.hard_tail import STEP_OUT_SPEED, stepping_out_pedestrian
    from sah_cli.sim.observations import scripted_pedestrians

    plan, ln, rng = _straight_two_lane_plan(5)
    keep_clear = stepping_out_pedestrian(plan, rng)
    assert len(plan.pedestrians) == 1 and len(plan.statics) == 2 and len(keep_clear) == 3
    ped = plan.pedestrians[0]
    assert ped.trigger_distance is None and STEP_OUT_SPEED[0] <= ped.speed <= STEP_OUT_SPEED[1]
    _, lat = project_points(ln.centerline, ln.s, np.stack([ped.start, ped.end]))
    assert lat[0] < -ln.width / 2 - 0.5 and lat[1] > ln.width / 2 + 3.0, "from the nearside kerb across the road"
    sc, log = realise(plan, "val14/high_magnitude_speed/998", "high_magnitude_speed", 0, rng)
    assert expert_problems(sc, log) == []
    k = int(np.flatnonzero(sc.agents.types == AgentType.PEDESTRIAN)[0])
    assert not scripted_pedestrians(sc.agents)[k]
    speed = np.hypot(sc.agents.states[k, :, 3], sc.agents.states[k, :, 4])
    assert abs(speed.max() - ped.speed) < 1e-6
    # it steps out after the scenario start and the expert slows down for it by more than 3 m/s
    walking = np.flatnonzero(speed > 0)
    assert walking[0] > HISTORY_STEPS
    v = sc.ego[walking[0]:, StateIdx.VX]
    assert v.min() < v[0] - 3.0


def test_the_hard_tail_cut_in_is_a_scripted_change_into_the_ego_lane():
    from sah_cli.scenario.recipes.common import realise
    from sah_cli.scenario.recipes.hard_tail import CUT_IN_GAP, cut_in

    # (seed 2 draws a gap that the cutter never gets before its deadline: it stays in its lane)
    plan, ln, rng = _straight_two_lane_plan(3)
    ego_lane = plan.vehicles[0].lane
    keep_clear = cut_in(plan, rng)
    assert len(plan.vehicles) == 2 and keep_clear
    car = plan.vehicles[1]
    assert car.lane == ln.left and car.cut_in.lane == ego_lane and not car.lane_changes
    assert CUT_IN_GAP[0] <= car.cut_in.min_gap <= CUT_IN_GAP[1] and car.speed > plan.vehicles[0].speed
    sc, log = realise(plan, "val14/high_magnitude_speed/997", "high_magnitude_speed", 0, rng)
    assert expert_problems(sc, log) == []
    assert log.vehicle_lanes[0][:2] == (ln.left, ego_lane), "it ends up in the ego's lane"


def test_a_kerb_lane_cyclist_is_overtaken_by_the_expert_and_followed_by_pdm_closed():
    """The hard tail's cyclist (gen-13): a logged bicycle riding near the kerb of the ego's lane;
    the expert overtakes it through the offside lane, PDM-Closed (no lane change, and no
    lateral-offset proposal clear of it at 0.39 m from the centreline) follows it."""
    from sah_cli.scenario.recipes.common import Plan, ego_spec, lanes_where, realise, route_from, town_map
    from sah_cli.scenario.recipes.hard_tail import CYCLIST_KERB, CYCLIST_SPEED, kerb_lane_cyclist
    from sah_cli.sim.observations import build_observation

    m = town_map("singapore", 0)  # left-hand traffic: the kerb is on the left
    lanes = lanes_where(m, lambda ln: not ln.is_connector and ln.left is None and ln.right is not None
                        and ln.length > 200 and np.ptp(np.unwrap(ln.headings)) < 0.02)
    lane = lanes[0]
    ln = m.lanes[lane]
    rng = np.random.default_rng(0)
    plan = Plan(town="singapore", map=m, duration_s=15.0,
                vehicles=[ego_spec(m, lane, 5.0, 10.0, route_from(m, lane, 400.0, rng), rng)])
    keep_clear = kerb_lane_cyclist(plan, rng)
    assert keep_clear and len(plan.vehicles) == 2 and plan.vehicles[0].overtakes
    bike = plan.vehicles[1]
    assert bike.agent_type == AgentType.BICYCLE and bike.lane == lane and not bike.lane_changes
    assert CYCLIST_SPEED[0] <= bike.speed <= CYCLIST_SPEED[1]
    assert ln.width / 2 - CYCLIST_KERB[1] <= bike.lateral <= ln.width / 2 - CYCLIST_KERB[0], "towards the kerb (left)"
    sc, log = realise(plan, "val14/high_magnitude_speed/996", "high_magnitude_speed", 0, rng)
    assert expert_problems(sc, log) == []
    k = int(np.flatnonzero(sc.agents.types == AgentType.BICYCLE)[0])
    s_b, lat_b = project_points(ln.centerline, ln.s, sc.agents.states[k, :, :2])
    assert np.allclose(lat_b[sc.agents.valid[k]], bike.lateral, atol=0.02), "it keeps its kerb position from the start"
    s_e, lat_e = project_points(ln.centerline, ln.s, sc.ego[:, :2])
    assert lat_e.min() < -ln.width + 0.2 and s_e[-1] > s_b[-1] + 10.0, "the expert overtakes on the offside (right)"
    # a logged bicycle is replayed in the reactive world too (nuPlan's IDM agents are vehicles only)
    obs = build_observation("reactive")
    obs.initialize(sc)
    frame = obs.observe()
    assert AgentType.BICYCLE in set(int(t) for t in frame.types)
    assert _pdm_final_s(sc, ln) < s_b[-1] + 2.0, "PDM-Closed stays behind it"


def test_kerbside_obstacle_is_nudged_by_the_expert_and_stops_idm():
    """A car sticking into the kerb lane: the expert log passes it with a nudge, nuPlan's IDM
    planner stops behind it, PDM-Closed passes it on a lateral-offset proposal."""
    from sah_cli.planners.registry import build_planner
    from sah_cli.scenario.recipes.common import (
        KERB_OBSTACLE_EDGE, Plan, ego_spec, kerbside_obstacle, lanes_where, realise, route_from, town_map)
    from sah_cli.sim.controllers import build_controller
    from sah_cli.sim.loop import run_scenario
    from sah_cli.sim.observations import build_observation

    m = town_map("pittsburgh", 0)
    straight = lanes_where(m, lambda ln: not ln.is_connector and ln.right is None and ln.length > 150
                           and np.ptp(np.unwrap(ln.headings)) < 0.02)
    lane = straight[0]
    rng = np.random.default_rng(7)
    plan = Plan(town="pittsburgh", map=m, duration_s=15.0,
                vehicles=[ego_spec(m, lane, 5.0, 9.0, route_from(m, lane, 400.0, rng), rng)])
    keep_clear = kerbside_obstacle(plan, rng, chance=1.0)
    assert len(plan.statics) == 1 and plan.statics[0].nudge
    st = plan.statics[0]
    ln = m.lanes[lane]
    from sah_cli.geometry import box_corners
    _, lat = project_points(ln.centerline, ln.s, box_corners(st.x, st.y, st.yaw, st.length, st.width))
    assert np.all(lat < 0), "on the nearside (right) of the lane"
    assert KERB_OBSTACLE_EDGE[0] - 0.05 < np.abs(lat).min() < KERB_OBSTACLE_EDGE[1] + 0.05
    # keep-clear boxes every 5 m from the ego to the object
    ahead = plan.meta["kerb_obstacle"]["ahead_m"]
    assert len(keep_clear) == int(np.ceil(ahead / 5.0)) and all(b.shape == (4, 2) for b in keep_clear)
    sc, log = realise(plan, "val14/near_multiple_vehicles/999", "near_multiple_vehicles", 0, rng)
    assert expert_problems(sc, log) == []
    s_obs, _ = project_points(ln.centerline, ln.s, np.array([[st.x, st.y]]))
    s_ego, lat_ego = project_points(ln.centerline, ln.s, sc.ego[:, :2])
    assert s_ego[-1] > s_obs[0] + 10.0, "the expert gets past"
    assert lat_ego.max() > 0.3, "with a nudge away from the kerb"

    def drive(name):
        from omegaconf import OmegaConf

        from sah_cli.confdir import conf_dir
        cfg = OmegaConf.to_container(OmegaConf.load(conf_dir() / "planner" / f"{name}.yaml"), resolve=True)
        run, _ = run_scenario(sc, build_planner(cfg, sc), build_observation("nonreactive"),
                              build_controller("two_stage"))
        return project_points(ln.centerline, ln.s, run.ego[-1:, :2])[0][0]

    back = s_obs[0] - st.length / 2
    assert drive("idm") < back - 2.0, "IDM stops behind it"
    assert drive("pdm_closed") > s_obs[0] + 10.0, "PDM-Closed passes it"
