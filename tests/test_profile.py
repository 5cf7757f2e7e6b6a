"""`sah profile`: the tables from fixed traces (golden layout), the activation tables from fixed
results, the config composition, bad input, and one tiny end-to-end run with its resume.

Timings are measurements: no test asserts on a measured time, only on what is computed from
given numbers and on the shape of what a real run writes."""

from __future__ import annotations

import io
import json
from contextlib import redirect_stdout
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from sah_cli.cli.main import compose, main
from sah_cli.cli.profile import compose_jobs
from sah_cli.experiments import profile as prof
from sah_cli.experiments.profile import (
    CSV_COLUMNS,
    SUMMARY_COLUMNS,
    Trace,
    paper_markdown,
    parse_scenario_id,
    summary_markdown,
    summary_table,
    trace_frame,
)
from sah_cli.reports.activation import activation_markdown, activation_table, load_runs
from sah_cli.types import SahError

A = "val14/starting_straight_traffic_light_intersection_traversal/000"
B = "interplan/overtake/000"


def _trace(planner, scenario, ms, labels, work, score=80.0, load=1.5, proposals=None):
    stype = scenario.split("/")[1]
    return Trace(planner=planner, scenario=scenario, scenario_type=stype, dt=0.1,
                 wall_ms=np.asarray(ms, dtype=float), labels=tuple(labels), work=tuple(work), score=score,
                 proposals=None if proposals is None else np.asarray(proposals),
                 facts={"load_1m": load, "cpu": "test cpu"})


def _fixed():
    """SAH-Drive and PDM-Closed on a regular and a long-tail scenario (SAH first on A: the table
    keeps the given order within a scenario)."""
    return [
        _trace("sah_drive", A, [400.0, 0.01, 0.02, 20.0], ["rule", "learning", "learning", "learning"],
               ["learning", "reuse", "reuse", "rule"], proposals=[256, 0, 0, 0]),
        _trace("pdm_closed", A, [40.0, 50.0, 60.0, 30.0], ["rule"] * 4, ["plan"] * 4, score=90.0),
        _trace("pdm_closed", B, [100.0, 100.0], ["rule"] * 2, ["plan"] * 2, score=70.0, load=2.25),
        _trace("sah_drive", B, [50.0, 50.0], ["rule", "rule"], ["rule", "reuse"], score=float("nan"), load=2.25),
    ]


def test_profile_csv_layout_from_fixed_traces():
    df = trace_frame(_fixed())
    assert tuple(df.columns) == CSV_COLUMNS == ("iteration", "planner", "scenario", "wall_ms", "label", "work",
                                                "proposals")
    assert len(df) == 12
    assert list(df["iteration"][:4]) == [0, 1, 2, 3] and list(df["iteration"][8:10]) == [0, 1]
    assert list(df["planner"][:5]) == ["sah_drive"] * 4 + ["pdm_closed"]
    assert list(df["label"][:4]) == ["rule", "learning", "learning", "learning"]
    assert list(df["work"][:4]) == ["learning", "reuse", "reuse", "rule"]
    assert df["wall_ms"].tolist()[:4] == [400.0, 0.01, 0.02, 20.0]
    assert df["proposals"].tolist()[:6] == [256, 0, 0, 0, 0, 0]
    assert trace_frame([]).columns.tolist() == list(CSV_COLUMNS)


def test_summary_numbers_and_markdown_golden():
    s = summary_table(_fixed())
    assert tuple(s.columns) == SUMMARY_COLUMNS
    assert list(zip(s["scenario"], s["planner"])) == [(A, "sah_drive"), (A, "pdm_closed"), (B, "pdm_closed"),
                                                        (B, "sah_drive")]
    r = s.iloc[0]
    assert r["frames"] == 4 and r["total_s"] == pytest.approx(0.42003)
    assert r["per_sim_s"] == pytest.approx(0.42003 / 0.4)
    assert r["vs_pdm"] == pytest.approx(0.42003 / 0.18)
    assert r["median_ms"] == pytest.approx(10.01) and r["max_ms"] == 400.0 and r["max_frame"] == 0
    assert r["learning_steps"] == 1 and r["activation"] == pytest.approx(0.75)
    assert s.iloc[1]["vs_pdm"] == pytest.approx(1.0) and np.isnan(s.iloc[1]["activation"])  # PDM: no stages
    assert s.iloc[3]["vs_pdm"] == pytest.approx(0.5) and s.iloc[3]["activation"] == 0.0
    md = summary_markdown(s).splitlines()
    assert md[0] == ("| scenario | planner | frames | total s | s per sim. s | x PDM | median ms | slowest ms (frame) "
                     "| learning steps | activation | score | load |")
    assert md[1] == "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"
    assert md[2] == f"| {A} | sah_drive | 4 | 0.42 | 1.050 | 2.33 | 10.0 | 400.0 (0) | 1 | 75.00 % | 80.0 | 1.5 |"
    assert md[3] == f"| {A} | pdm_closed | 4 | 0.18 | 0.450 | 1.00 | 45.0 | 60.0 (2) | 0 | - | 90.0 | 1.5 |"
    assert md[5] == f"| {B} | sah_drive | 2 | 0.10 | 0.500 | 0.50 | 50.0 | 50.0 (0) | 0 | 0.00 % | - | 2.2 |"
    # without a PDM-Closed trace there is no ratio
    alone = summary_table([_fixed()[0]])
    assert np.isnan(alone.iloc[0]["vs_pdm"]) and "| 1.050 | - | 10.0 |" in summary_markdown(alone)


def test_learning_steps_golden():
    traces = _fixed()
    traces.append(_trace("sah_drive", "interplan/nudge/000", [900.0, 1.0, 300.0, 1.0, 800.0],
                         ["learning"] * 5, ["learning", "reuse", "learning", "reuse", "learning"],
                         proposals=[256, 0, 128, 0, 64]))
    md = prof.learning_markdown(traces).splitlines()
    assert md[0] == ("| scenario | planner | learning steps | median ms | slowest ms | proposals (min-max) "
                     "| share of total |")
    assert md[2] == f"| {A} | sah_drive | 1 | 400.0 | 400.0 | 256-256 | 95.2 % |"
    assert md[3] == "| interplan/nudge/000 | sah_drive | 3 | 800.0 | 900.0 | 64-256 | 99.9 % |"
    assert len(md) == 4  # the traces without a learning step have no row
    assert prof.learning_markdown(traces[1:4]) == ""


def test_paper_comparison_golden():
    traces = _fixed()
    md = paper_markdown(summary_table(traces), {t.scenario: t.scenario_type for t in traces}).splitlines()
    assert md[0] == "| scenario | kind | PDM s | paper | SAH s | paper | SAH / PDM | paper | activation | paper |"
    assert md[2] == f"| {A} | regular | 0.18 | 13.66 | 0.42 | 16.15 | 2.33 | 1.18 | 75.00 % | 6.70 % |"
    assert md[3] == f"| {B} | long-tail | 0.20 | 26.18 | 0.10 | 25.17 | 0.50 | 0.96 | 0.00 % | 43.33 % |"
    # a scenario profiled with one planner only has no row; none at all: no table
    assert paper_markdown(summary_table(traces[:1]), {A: traces[0].scenario_type}) == ""


def test_trace_round_trip_and_consistency():
    t = _fixed()[0]
    back = Trace.from_json(json.loads(json.dumps(t.to_json())))
    assert back.labels == t.labels and back.work == t.work and np.array_equal(back.wall_ms, t.wall_ms)
    assert back.proposals.tolist() == [256, 0, 0, 0]
    assert back.score == t.score and back.facts == t.facts
    nan_score = Trace.from_json(json.loads(json.dumps(_fixed()[3].to_json())))
    assert np.isnan(nan_score.score)
    with pytest.raises(SahError, match="4 times, 3 labels, 4 work entries, 4 proposal counts"):
        _trace("sah_drive", A, [1, 2, 3, 4], ["rule"] * 3, ["rule"] * 4)
    assert prof._spans(["rule", "rule", "learning", "rule"]) == [("rule", 0, 2), ("learning", 2, 3), ("rule", 3, 4)]


def _results(rows, observation="nonreactive"):
    cols = ("scenario_type", "status", "learning_activation")
    df = pd.DataFrame([dict(zip(cols, r)) for r in rows])
    split = "interplan" if df["scenario_type"].iloc[0] in ("nudge", "overtake") else "val14"
    return df.assign(split=split, planner="sah_drive", observation=observation)


def test_activation_table_golden():
    ip = _results([("overtake", "ok", 0.5), ("overtake", "ok", 0.0), ("nudge", "ok", 0.2),
                   ("nudge", "failed", float("nan"))], observation="interplan")
    v14 = _results([("stopping_with_lead", "ok", 0.1), ("starting_left_turn", "ok", 0.3)])
    t = activation_table([("sah_drive", ip), ("sah_drive", v14)])
    assert list(t.columns) == ["split", "run", "path", "planner", "scenario_type", "scenarios", "failed",
                               "activation", "activated"]
    # the paper's type order (nudge before overtake; left turn before stopping), then overall
    assert list(t["scenario_type"]) == ["nudge", "overtake", "overall", "starting_left_turn", "stopping_with_lead",
                                        "overall"]
    o = t[(t["split"] == "interplan") & (t["scenario_type"] == "overall")].iloc[0]
    assert (o["scenarios"], o["failed"], o["activated"]) == (3, 1, 2)
    assert o["activation"] == pytest.approx(0.7 / 3)
    md = activation_markdown(t).splitlines()
    assert md[:4] == ["### interplan", "", "| scenario type | sah_drive |", "|---|---:|"]
    assert md[4:7] == ["| nudge | 20.00 % (1/1) |", "| overtake | 25.00 % (1/2) |", "| **overall** | 23.33 % (2/3) |"]
    assert "sah_drive: 1 failed scenario(s) left out." in md
    assert "### val14" in md and "| **overall** | 20.00 % (2/2) |" in md


def _run_folder(path: Path, df: pd.DataFrame) -> Path:
    path.mkdir(parents=True)
    df.to_csv(path / "results.csv", index=False)
    return path


def test_load_runs_labels_and_folders_of_runs(tmp_path):
    nr = _run_folder(tmp_path / "v14_nr", _results([("stopping_with_lead", "ok", 0.1)]))
    r = _run_folder(tmp_path / "v14_r", _results([("stopping_with_lead", "ok", 0.4)], observation="reactive"))
    ip = _run_folder(tmp_path / "abl" / "sah_drive", _results([("overtake", "ok", 0.5)], observation="interplan"))
    runs = load_runs([nr, r, tmp_path / "abl"])  # an ablate-style folder of run folders counts as its runs
    assert [label for label, _ in runs] == ["sah_drive / nonreactive", "sah_drive / reactive", "sah_drive"]
    assert runs[2][1].attrs["path"] == str(ip)
    same = _run_folder(tmp_path / "again", _results([("stopping_with_lead", "ok", 0.2)]))
    assert [label for label, _ in load_runs([nr, same])] == ["sah_drive / nonreactive (v14_nr)",
                                                             "sah_drive / nonreactive (again)"]


@pytest.mark.parametrize("make, text", [
    (lambda p: p / "missing", "is not a folder"),
    (lambda p: (p / "empty").mkdir() or p / "empty", "has no results.csv"),
    (lambda p: _run_folder(p / "old", _results([("nudge", "ok", 0.2)]).rename(
        columns={"learning_activation": "learning_rate"})), "has learning_rate"),
    (lambda p: _run_folder(p / "pdm", _results([("nudge", "ok", float("nan"))]).assign(planner="pdm_closed")),
     "planner pdm_closed has no rule / learning stages"),
    (lambda p: _run_folder(p / "other", pd.DataFrame({"x": [1]})), "not a sah results table"),
])
def test_bad_run_folders(make, text, tmp_path):
    with pytest.raises(SahError, match=text):
        load_runs([make(tmp_path)])


def test_scenario_ids():
    assert parse_scenario_id(A).type == "starting_straight_traffic_light_intersection_traversal"
    assert parse_scenario_id("interplan/overtake/007").split == "interplan"
    assert parse_scenario_id("test14-hard-pool/changing_lane/042").split == "test14-hard-pool"
    for bad in ("overtake", "interplan/overtake/0", "interplan/overtak/000", "val14/overtake/000", "nope/x/000",
                "interplan/overtake/000/1"):
        with pytest.raises(SahError, match="sah scenarios --split val14 --per-type 1"):
            parse_scenario_id(bad)
    assert parse_scenario_id("av2/adcf7d18").split == "av2"  # real logs: <split>/<log id>, checked on loading
    with pytest.raises(SahError, match="pool ids"):
        parse_scenario_id("test14-hard/changing_lane/000")
    with pytest.raises(SahError, match="training log pool"):
        parse_scenario_id("mini/changing_lane/000")


# ---------------------------------------------------------------------------- config
def test_default_config_composes_both_planners_on_the_papers_scenarios():
    base, jobs, runs, notes = compose_jobs([], compose)
    assert [(j.name, j.scenario.id) for j in jobs] == [("pdm_closed", A), ("sah_drive", A), ("pdm_closed", B),
                                                       ("sah_drive", B)]
    assert {j.threads for j in jobs} == {1} and runs == [] and notes == []
    ctrl = {j.name: j.controller for j in jobs}
    assert ctrl == {"pdm_closed": "two_stage", "sah_drive": "command_replay"}
    assert jobs[1].planner["model"]["name"] == "d16"
    # the key of a trace: the same job and scenario digest give the same key; any change another
    assert jobs[1].key("d1") == jobs[1].key("d1") != jobs[1].key("d2") != jobs[0].key("d2")


def test_config_overrides_scenario_threads_and_planner_keys():
    _, jobs, _, notes = compose_jobs(["scenario=interplan/nudge/002", "threads=2", "max_steps=7",
                                      "planner.regulator.n_init=32", "planner.proposals.lateral_offsets=[-1.0]"],
                                     compose)
    assert [j.scenario.id for j in jobs] == ["interplan/nudge/002"] * 2
    assert {j.threads for j in jobs} == {2} and {j.max_steps for j in jobs} == {7}
    by = {j.name: j.planner for j in jobs}
    assert by["sah_drive"]["regulator"]["n_init"] == 32 and "regulator" not in by["pdm_closed"]
    assert by["pdm_closed"]["proposals"]["lateral_offsets"] == [-1.0]
    assert "`planner.regulator.n_init=32` applied to sah_drive" in notes
    _, jobs, _, _ = compose_jobs([f"profile.scenarios=[{B}]", "profile.planners=[sah_drive,sah_rule_only]"], compose)
    assert [j.name for j in jobs] == ["sah_drive", "sah_rule_only"]


@pytest.mark.parametrize("args, text", [
    (["scenario=interplan/overtak/000"], "unknown scenario 'interplan/overtak/000'; ids look like"),
    (["profile.scenarios=[]"], "no scenario to profile"),
    (["profile.planners=[]"], "profile.planners is empty"),
    (["profile.planners=[pdm_closed,nope]"], "unknown planner 'nope'; valid:"),
    (["planner=idm"], "profile.planners"),
    (["threads=0"], "threads must be >= 1"),
    (["threads=two"], "threads must be an integer, got two"),
    (["max_steps=0"], "max_steps must be >= 1"),
    (["planner.regulator.nope=1"], "no profiled planner"),
    (["profile.typo=1"], "profile.typo"),
    (["profile.runs=[/nonexistent/run]"], "profile.runs: /nonexistent/run is not a folder"),
    (["notakey"], "not an override"),
])
def test_bad_input_is_one_line_exit_2_before_any_work(args, text, tmp_path, capsys):
    cache = tmp_path / "cache"
    cache.mkdir()
    out = tmp_path / "prof"
    assert main(["profile", *args, f"cache_dir={cache}", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert text in err and err.startswith("error: ") and err.count("\n") == 1, err
    assert not out.exists() and list(cache.iterdir()) == []


def test_an_unknown_real_log_is_one_line_and_leaves_no_run_folder(tmp_path, capsys):
    out = tmp_path / "prof"
    assert main(["profile", "scenario=av2/no-such-log", f"cache_dir={tmp_path / 'cache'}", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "error: unknown scenario 'av2/no-such-log'; list them with `sah scenarios --split av2`" in err
    assert err.count("\n") == 1 and not out.exists()


def test_out_that_is_a_file_is_one_line(tmp_path, capsys):
    file = tmp_path / "taken"
    file.write_text("x")
    assert main(["profile", f"cache_dir={tmp_path}", "--out", str(file)]) == 2
    err = capsys.readouterr().err
    assert "is a file, not a folder" in err and err.count("\n") == 1


# ---------------------------------------------------------------------------- end to end
# cheap SAH-Drive: 6 frames (a learning step at 0, a rule step at 5), 32 diffusion proposals
TINY = ["max_steps=6", "planner.regulator.n_init=32", "planner.regulator.n_max=32"]


def _scores(paths) -> dict[str, float]:
    return {p.name: json.loads(p.read_text())["trace"]["score"] for p in paths}


def test_profile_end_to_end_and_resume(cache_dir, tmp_path):
    import torch

    run = _run_folder(tmp_path / "ip_run", _results([("overtake", "ok", 0.5), ("nudge", "ok", 0.1)],
                                                    observation="interplan"))
    out = tmp_path / "prof"
    args = ["profile", *TINY, f"cache_dir={cache_dir}", f"profile.runs=[{run}]", "--out", str(out)]
    threads = torch.get_num_threads()
    buf = io.StringIO()
    with redirect_stdout(buf):
        assert main(args) == 0
    assert torch.get_num_threads() == threads  # the profile's thread setting does not leak
    df = pd.read_csv(out / "profile.csv")
    assert tuple(df.columns) == CSV_COLUMNS and len(df) == 4 * 6
    assert set(zip(df["planner"], df["scenario"])) == {(p, s) for p in ("pdm_closed", "sah_drive") for s in (A, B)}
    sah = df[df["planner"] == "sah_drive"]
    assert (sah["work"][sah["iteration"] == 0] == "learning").all()
    assert (sah["work"][sah["iteration"] == 5] == "rule").all()
    assert set(sah["work"][~sah["iteration"].isin([0, 5])]) == {"reuse"}
    assert set(df[df["planner"] == "pdm_closed"]["work"]) == {"plan"}
    assert (sah["proposals"][sah["iteration"] == 0] == 32).all() and (df["proposals"][df["iteration"] != 0] == 0).all()
    assert set(df["label"]) <= {"rule", "learning"} and (df["wall_ms"] > 0).all()
    md = (out / "profile.md").read_text()
    assert buf.getvalue() == md
    for needle in (f"| {A} | pdm_closed | 6 |", f"| {A} | sah_drive | 6 |", f"| {B} | sah_drive | 6 |",
                   "## Learning steps", f"| {B} | sah_drive | 1 |",
                   "## Against the paper", "## Machine", "1 intra-op thread(s)", "### interplan",
                   "| overtake | 50.00 % (1/1) |", "max_steps=6", "applied to sah_drive"):
        assert needle in md, needle
    png = (out / "profile.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    assert (out / "activation.csv").exists() and (out / "config.yaml").exists()
    assert "regulator" in (out / "config.yaml").read_text()

    # a rerun simulates nothing: every trace file is the one written the first time, the tables the same
    traces = sorted((out / "traces").glob("*.json"))
    assert len(traces) == 4
    first_scores = _scores(traces)
    assert len(first_scores) == 4 and all(isinstance(v, float) for v in first_scores.values())
    stamps = {p: p.stat().st_mtime_ns for p in traces}
    with redirect_stdout(io.StringIO()) as again:
        assert main(args) == 0
    assert {p: p.stat().st_mtime_ns for p in sorted((out / "traces").glob("*.json"))} == stamps
    assert again.getvalue().split("## Machine")[0] == md.split("## Machine")[0]
    assert pd.read_csv(out / "profile.csv").equals(df)

    # a lost trace is the only one run again
    lost = out / "traces" / f"sah_drive__{B.replace('/', '__')}.json"
    lost.unlink()
    with redirect_stdout(io.StringIO()):
        assert main(args) == 0
    assert lost.exists()
    assert {p: p.stat().st_mtime_ns for p in traces if p != lost} == {p: s for p, s in stamps.items() if p != lost}

    # resume=false runs every trace again; what the planners did (labels, steps, scores) is the same,
    # only the measured times differ
    with redirect_stdout(io.StringIO()):
        assert main(["profile", "resume=false", *args[1:]]) == 0
    assert all(p.stat().st_mtime_ns != stamps[p] for p in traces)
    fresh = pd.read_csv(out / "profile.csv")
    cols = ["iteration", "planner", "scenario", "label", "work"]
    assert fresh[cols].equals(df[cols])
    assert _scores(traces) == first_scores


def test_an_interrupted_profile_keeps_its_finished_traces(cache_dir, tmp_path, monkeypatch, capsys):
    real = prof.run_trace
    calls = []

    def interrupt_second(job, sc, on_frame=None):
        calls.append(job.name)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(job, sc, on_frame)

    monkeypatch.setattr(prof, "run_trace", interrupt_second)
    out = tmp_path / "prof"
    args = ["profile", *TINY, f"scenario={B}", f"cache_dir={cache_dir}", "--out", str(out)]
    assert main(args) == 130
    assert "interrupted: 1 of 2 traces kept" in capsys.readouterr().err
    kept = list((out / "traces").glob("*.json"))
    assert [p.name for p in kept] == [f"pdm_closed__{B.replace('/', '__')}.json"]
    assert not (out / "profile.md").exists()
    stamp = kept[0].stat().st_mtime_ns
    with redirect_stdout(io.StringIO()):
        assert main(args) == 0
    assert calls == ["pdm_closed", "sah_drive", "sah_drive"]  # the finished PDM trace was not run again
    assert kept[0].stat().st_mtime_ns == stamp and (out / "profile.md").exists()
