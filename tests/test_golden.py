"""Golden numbers for the end-to-end path: pinned scenario digests and closed-loop scores.

Everything here runs through the real CLI entry point (``sah scenarios`` / ``sah simulate``) on a
small fixed subset and compares against ``tests/golden.json``:

- the digests of ``sah scenarios --split val14|interplan split.per_type=1 --format csv`` (id and
  digest columns, in order);
- per scenario, the score (x100) and the ego's progress [m] of IDM and PDM-Closed on the first four
  val14 scenarios (``split.per_type=1 split.limit=4 max_steps=80``) with ``observation=nonreactive``
  and ``observation=reactive``, and of PDM-Closed on one interplan scenario of every long-tail type
  (``split.per_type=1 max_steps=80``) with its default observation (``auto``: interPlan agents).
  The runs are deterministic (the process worker gives the sequential one's numbers bit for bit),
  so the pins hold to 1e-6. The progress pins move with any change of the driven path, also where
  a truncated run scores 0 (interplan's progress is measured against the expert's whole route);
- one of those runs (IDM, non-reactive) is made with ``logs=true viz=true`` (which must not change
  its pins): one MCAP log and one PNG per scenario; each log reads back
  (``sah_cli.sim.simlog.read_sim_log``) with the run's number of steps, and rescores to the pins.

The digests change only when the scenario generator changes; the scores also when the simulation,
a planner, a controller, the agents or the metrics change. An intended change that moves them
(a generator change included) updates the pins in the same commit, whose message gives the reason:
``.venv/bin/python tests/test_golden.py --update`` reruns every case (in a fresh scenario cache)
and rewrites ``tests/golden.json``; review its diff.
"""

from __future__ import annotations

import csv
import io
import json
import sys
from contextlib import redirect_stdout
from pathlib import Path

import pandas as pd
import pytest

from sah_cli.cli.main import main

GOLDEN_FILE = Path(__file__).with_name("golden.json")
TOL = 1e-6  # the runs are deterministic; this only absorbs float formatting

LISTING_ARGS = ["split.per_type=1"]
# IDM is cheap: one process; PDM-Closed's runs share the scenarios out over two worker processes
VAL14 = ["--split", "val14", "split.per_type=1", "split.limit=4", "max_steps=80"]  # 4 junction / lead types, 8 s
INTERPLAN = ["--split", "interplan", "split.per_type=1", "max_steps=80"]  # every long-tail type once, 8 s
SEQUENTIAL = ["worker=sequential"]
PROCESS = ["worker=process", "worker.workers=2"]
RUNS: dict[str, list[str]] = {
    "val14-idm-nonreactive": [*VAL14, "planner=idm", "observation=nonreactive", *SEQUENTIAL],
    "val14-idm-reactive": [*VAL14, "planner=idm", "observation=reactive", *SEQUENTIAL],
    "val14-pdm_closed-nonreactive": [*VAL14, "planner=pdm_closed", "observation=nonreactive", *PROCESS],
    "val14-pdm_closed-reactive": [*VAL14, "planner=pdm_closed", "observation=reactive", *PROCESS],
    "interplan-pdm_closed": [*INTERPLAN, "planner=pdm_closed", *PROCESS],  # observation=auto: interPlan agents
}
LOGGED = "val14-idm-nonreactive"  # this run also writes logs/ and viz/ (they must not change its scores)
PINNED_COLUMNS = ("score", "ego_progress_m")
ABOUT = ("pins of tests/test_golden.py; rewrite with `.venv/bin/python tests/test_golden.py --update` only in a "
         "commit that changes them on purpose, and say why in its message")


def _load_golden() -> dict:
    return json.loads(GOLDEN_FILE.read_text())


def _listing(split: str, cache_dir) -> dict[str, str]:
    """``sah scenarios --split SPLIT split.per_type=1 --format csv`` as {id: digest}, in listing order."""
    buf = io.StringIO()
    with redirect_stdout(buf):
        rc = main(["scenarios", "--split", split, *LISTING_ARGS, f"cache_dir={cache_dir}", "--format", "csv"])
    assert rc == 0
    rows = list(csv.DictReader(io.StringIO(buf.getvalue())))
    assert rows and list(rows[0]) == ["id", "type", "town", "duration_s", "num_agents", "digest"]
    return {r["id"]: r["digest"] for r in rows}


def _simulate(case: str, cache_dir, out: Path) -> Path:
    extra = ["logs=true", "viz=true"] if case == LOGGED else []
    args = ["simulate", *RUNS[case], *extra, f"cache_dir={cache_dir}", "--out", str(out)]
    with redirect_stdout(io.StringIO()):
        rc = main(args)
    assert rc == 0, f"sah {' '.join(args)} exited {rc}"
    return out


def _pins(out: Path) -> dict:
    """What a run folder gives for golden.json: per scenario (in order) the planner, the
    observation and the pinned columns (from results.parquet: full float precision)."""
    df = pd.read_parquet(out / "results.parquet")
    return {"planner": "/".join(sorted(set(df["planner"]))), "observation": "/".join(sorted(set(df["observation"]))),
            "scenarios": {r.scenario_id: {c: float(getattr(r, c)) for c in PINNED_COLUMNS}
                          for r in df.itertuples()}}


@pytest.fixture(scope="module")
def golden() -> dict:
    return _load_golden()


@pytest.fixture(scope="module")
def run_folder(cache_dir, small_val14, small_interplan, tmp_path_factory):
    """Each case simulated once per test session (the scenarios come from the session cache)."""
    done: dict[str, Path] = {}

    def get(case: str) -> Path:
        if case not in done:
            done[case] = _simulate(case, cache_dir, tmp_path_factory.mktemp(case) / "run")
        return done[case]

    return get


@pytest.mark.parametrize("split", ["val14", "interplan"])
def test_listing_digests_are_pinned(split, golden, cache_dir, small_val14, small_interplan):
    got, pin = _listing(split, cache_dir), golden["listings"][split]
    moved = [sid for sid in pin if got.get(sid) != pin[sid]]
    assert not moved, f"scenario digests changed (the generator changed?): {moved}"
    assert list(got.items()) == list(pin.items())  # the same scenarios, in the same order


@pytest.mark.parametrize("case", list(RUNS))
def test_closed_loop_scores_are_pinned(case, golden, run_folder):
    out = run_folder(case)
    pin = golden["runs"][case]
    df = pd.read_parquet(out / "results.parquet")
    assert (df["status"] == "ok").all(), df.loc[df["status"] != "ok", ["scenario_id", "error"]].to_string()
    max_steps = int(next(a for a in RUNS[case] if a.startswith("max_steps=")).split("=")[1])
    assert (df["steps"] == max_steps).all()
    got = _pins(out)
    assert got["planner"] == pin["planner"] and got["observation"] == pin["observation"]
    assert list(got["scenarios"]) == list(pin["scenarios"])  # the same scenarios, in the same order
    moved = [f"{sid} {col}: {got['scenarios'][sid][col]!r}, pinned {want[col]!r}"
             for sid, want in pin["scenarios"].items() for col in PINNED_COLUMNS
             if got["scenarios"][sid][col] != pytest.approx(want[col], abs=TOL)]
    assert not moved, f"{case}: {len(moved)} pinned values changed:\n" + "\n".join(moved)
    # the summary's overall is the mean of the pinned scores (2 decimals in summary.csv)
    summary = {r["scenario_type"]: r for r in csv.DictReader((out / "summary.csv").open())}
    mean = sum(v["score"] for v in pin["scenarios"].values()) / len(pin["scenarios"])
    assert float(summary["overall"]["score"]) == pytest.approx(mean, abs=0.0051)
    assert int(summary["overall"]["failed"]) == 0


def test_logs_and_viz_for_every_scenario(golden, run_folder, small_val14):
    from sah_cli.experiments.runner import benchmark_for
    from sah_cli.metrics import evaluate
    from sah_cli.sim.simlog import read_sim_log

    scenarios = {sc.id: sc for sc in small_val14}
    pins = golden["runs"][LOGGED]["scenarios"]
    out = run_folder(LOGGED)
    df = pd.read_parquet(out / "results.parquet")
    names = [sid.replace("/", "__") for sid in df["scenario_id"]]
    assert sorted(p.stem for p in (out / "logs").glob("*.mcap")) == sorted(names)
    assert sorted(p.stem for p in (out / "viz").glob("*.png")) == sorted(names)
    for row, name in zip(df.itertuples(), names):
        png = out / "viz" / f"{name}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
        log = read_sim_log(out / "logs" / f"{name}.mcap")
        meta = log.metadata
        assert meta["scenario"]["id"] == row.scenario_id
        assert meta["scenario"]["digest"] == golden["listings"]["val14"][row.scenario_id]
        assert log.num_steps == meta["num_steps"] == row.steps + 1  # the initial state, then one per step
        assert len(log.planner_ms) == row.planner_calls == row.steps
        assert 100.0 * meta["metrics"]["score"] == pytest.approx(row.score, abs=TOL)
        assert meta["metrics"]["ego_progress_m"] == pytest.approx(row.ego_progress_m, abs=TOL)
        # the run read back from the log scores as the pinned run
        sc = scenarios[row.scenario_id]
        rescored = evaluate(sc, log.to_run(), benchmark=benchmark_for(sc.type))
        assert 100.0 * rescored["score"] == pytest.approx(pins[sc.id]["score"], abs=TOL)
        assert rescored["ego_progress_m"] == pytest.approx(pins[sc.id]["ego_progress_m"], abs=TOL)


def _update() -> None:
    """Recompute every pin from the code as it is (fresh scenario cache) and rewrite golden.json."""
    import tempfile

    with tempfile.TemporaryDirectory(prefix="sah-golden-") as tmp:
        cache = Path(tmp) / "cache"
        golden = {"about": ABOUT, "listings": {s: _listing(s, cache) for s in ("val14", "interplan")}, "runs": {}}
        for case in RUNS:
            golden["runs"][case] = _pins(_simulate(case, cache, Path(tmp) / case))
            print(case, {k: round(v["score"], 4) for k, v in golden["runs"][case]["scenarios"].items()})
    GOLDEN_FILE.write_text(json.dumps(golden, indent=1) + "\n")
    print(f"wrote {GOLDEN_FILE}")


if __name__ == "__main__":
    if sys.argv[1:] != ["--update"]:
        sys.exit("usage: python tests/test_golden.py --update")
    _update()
