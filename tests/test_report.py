"""`sah report`: the bootstrap, the pooling of seeds, the table layout from fixed rows (golden), the
mismatch flags, bad input, the paper figures file, and one config smoke run over two real simulate runs."""

from __future__ import annotations

import io
from contextlib import redirect_stdout
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

from sah_cli.cli.main import main
from sah_cli.cli.report import split_arguments
from sah_cli.reports.paper import load_paper_figures, parse_paper_figures
from sah_cli.reports.report import Settings, build_report, report_markdown, table_markdown
from sah_cli.reports.runs import collect, discover, load_run
from sah_cli.reports.stats import bootstrap_ci, cell_stats
from sah_cli.types import SahError

S = Settings(resamples=500, confidence=0.95, seed=0)
PAPER = load_paper_figures()

IDM_CFG = {"name": "idm", "target_velocity": 10.0, "headway_time": 1.5}
PDM_CFG = {"name": "pdm_closed", "num_proposals": 15}


def _run(root: Path, name: str, planner: dict, split: str, observation: str, scores: dict[str, float],
         seed: int = 0, status: dict[str, str] | None = None, **cfg) -> Path:
    """A run folder as `sah simulate` writes it: results.csv (the columns the report reads plus a few
    others) and config.yaml. ``scores``: scenario id (``<split>/<type>/<i>``) -> score."""
    d = root / name
    d.mkdir(parents=True)
    status = status or {}
    rows = [{"scenario_id": sid, "scenario_type": sid.split("/")[1], "split": split, "town": "boston",
             "planner": planner["name"], "observation": observation, "controller": "two_stage",
             "score": sc, "status": status.get(sid, "ok"), "error": "", "steps": 20} for sid, sc in scores.items()]
    pd.DataFrame(rows).to_csv(d / "results.csv", index=False)
    config = {"split": {"name": split, "per_type": 2, "limit": None}, "planner": planner,
              "observation": {"name": "auto"}, "controller": {"name": "auto"},
              "model": {"name": "d16", "feature_dim": 16}, "seed": seed, "max_steps": None, **cfg}
    (d / "config.yaml").write_text(yaml.safe_dump(config))
    return d


def _ip(values: dict[str, list[float]]) -> dict[str, float]:
    """interplan scenario scores from per-type lists."""
    return {f"interplan/{t}/{i:03d}": v for t, vs in values.items() for i, v in enumerate(vs)}


def _report(dirs, s: Settings = S, tables=(1, 2)):
    runs, notes = discover(dirs)
    parts = [p for r in runs for p in load_run(r)]
    return build_report(collect(parts, notes), PAPER, s, tables)


# ---------------------------------------------------------------------------------------------
# statistics


def test_bootstrap_known_cases():
    # all-equal scores: a zero-width interval at that score
    assert bootstrap_ci(np.full(7, 62.5), 1000, 0.95, seed=3) == (62.5, 62.5)
    # one scenario: nothing to resample
    lo, hi = bootstrap_ci(np.array([40.0]), 1000, 0.95, seed=0)
    assert np.isnan(lo) and np.isnan(hi)
    # half 0, half 100: the mean is 50 with standard error 50 / sqrt(100) = 5 -> about 50 +- 9.8
    x = np.array([0.0, 100.0] * 50)
    lo, hi = bootstrap_ci(x, 4000, 0.95, seed=0)
    assert lo == pytest.approx(50 - 1.96 * 5, abs=1.0) and hi == pytest.approx(50 + 1.96 * 5, abs=1.0)
    # a narrower coverage gives a narrower interval
    lo90, hi90 = bootstrap_ci(x, 4000, 0.90, seed=0)
    assert lo < lo90 < 50 < hi90 < hi
    # seeded: the same seed gives the same interval, another seed another one
    assert bootstrap_ci(x, 500, 0.95, seed=1) == bootstrap_ci(x, 500, 0.95, seed=1)
    assert bootstrap_ci(x, 500, 0.95, seed=1) != bootstrap_ci(x, 500, 0.95, seed=2)


def test_cell_stats_pool_seeds_per_scenario():
    # 3 scenarios x 2 seeds
    s = np.array([[60.0, 70.0], [80.0, 90.0], [40.0, 40.0]])
    st = cell_stats(s, 500, 0.95, seed=0)
    assert st.mean == pytest.approx(63.3333, abs=1e-4) and st.n == 3 and st.seeds == 2
    # the spread: standard deviation of the per-seed means 60 and 66.67
    assert st.sd == pytest.approx(np.std([60.0, 200 / 3], ddof=1))
    # the interval is the bootstrap of the per-scenario means (65, 85, 40)
    assert (st.lo, st.hi) == bootstrap_ci(np.array([65.0, 85.0, 40.0]), 500, 0.95, seed=0)
    one = cell_stats(np.array([[50.0], [70.0]]), 500, 0.95, seed=0)
    assert np.isnan(one.sd) and one.seeds == 1 and one.mean == 60.0


# ---------------------------------------------------------------------------------------------
# table layout (golden)


def test_table1_golden_layout(tmp_path):
    pdm = _run(tmp_path, "pdm", PDM_CFG, "interplan", "interplan",
               _ip({"construction_zone": [20.0, 20.0], "jaywalker": [50.0, 50.0]}))
    idm = _run(tmp_path, "idm", IDM_CFG, "interplan", "interplan",
               _ip({"construction_zone": [0.0, 0.0], "jaywalker": [60.0, 70.0]}),
               status={"interplan/construction_zone/001": "failed"})
    rep = _report([pdm, idm])
    t = rep.table1
    assert list(t["planner"]) == ["idm", "pdm_closed"]  # the paper's baselines first
    assert list(t.columns[:5]) == ["planner", "config", "seeds", "scenarios", "failed"]
    assert list(t.columns[5:14]) == ["overall", "overall_lo", "overall_hi", "overall_sd", "overall_n",
                                     "overall_seeds", "overall_paper", "overall_diff", "overall_mark"]
    assert [k for k, _ in rep.columns1] == ["overall", "construction_zone", "jaywalker"]
    md = table_markdown(t, rep.columns1).splitlines()
    assert md[0] == ("| Planner | Seeds | interPlan | paper | Δ | Constr. | paper | Δ | Jayw. | paper | Δ |")
    assert md[1] == "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"
    lo, hi = bootstrap_ci(np.array([0.0, 0.0, 60.0, 70.0]), S.resamples, S.confidence, S.seed)
    assert md[2] == (f"| idm | 0 | 32.5 [{lo:.1f}, {hi:.1f}] | 31 | +1.5 | 0.0 [0.0, 0.0] | 0 | +0.0 "
                     f"| 65.0 [60.0, 70.0] | 66 | -1.0 |")
    lo, hi = bootstrap_ci(np.array([20.0, 20.0, 50.0, 50.0]), S.resamples, S.confidence, S.seed)
    assert md[3] == (f"| pdm_closed | 0 | 35.0 [{lo:.1f}, {hi:.1f}] | 42 | -7.0 | 20.0 [20.0, 20.0] | 18 | +2.0 "
                     f"| 50.0 [50.0, 50.0] | 48 | +2.0 |")
    r = t.set_index("planner")
    assert r.loc["idm", "failed"] == 1 and r.loc["idm", "scenarios"] == 4  # the failed one counts 0
    assert r.loc["pdm_closed", "jaywalker_n"] == 2 and r.loc["pdm_closed", "overall_diff"] == pytest.approx(-7.0)
    assert f"idm interplan/interplan: 1 of 4 scenarios failed (scored 0) [{idm}]" in rep.collection.notes


def test_the_fast_diffusion_es_is_compared_with_the_papers_diffusion_es(tmp_path):
    des = _run(tmp_path, "des", {"name": "diffusion_es_fast"}, "interplan", "interplan", _ip({"jaywalker": [10.0]}))
    rep = _report([des])
    row = rep.table1.iloc[0]
    assert row["planner"] == "diffusion_es_fast" and row["jaywalker_paper"] == 13 and row["overall_paper"] == 57
    assert "Paper figures of diffusion_es_fast: the paper's diffusion_es." in report_markdown(rep, S)


def test_table2_golden_layout(tmp_path):
    val = {f"val14/stopping_with_lead/{i:03d}": v for i, v in enumerate([90.0, 94.0])}
    dirs = [
        _run(tmp_path, "pdm_ip", PDM_CFG, "interplan", "interplan", _ip({"nudge": [70.0, 70.0]})),
        _run(tmp_path, "pdm_r", PDM_CFG, "val14", "reactive", val),
        _run(tmp_path, "pdm_nr", PDM_CFG, "val14", "nonreactive", {k: v - 10 for k, v in val.items()}),
        _run(tmp_path, "idm_r", IDM_CFG, "val14", "reactive", {k: 77.0 for k in val}),
        # a split / observation the paper's table lacks: a column after the paper's
        _run(tmp_path, "idm_av2", IDM_CFG, "av2", "nonreactive", {"av2/log_a/000": 50.0}),
    ]
    rep = _report(dirs)
    assert [k for k, _ in rep.columns2] == ["interplan", "val14_R", "val14_NR", "av2_NR"]
    md = table_markdown(rep.table2, rep.columns2).splitlines()
    assert md[0] == ("| Planner | Seeds | interPlan | paper | Δ | Val14 (R) | paper | Δ | Val14 (NR) | paper | Δ "
                     "| av2 (NR) | paper | Δ |")
    lo, hi = bootstrap_ci(np.array([90.0, 94.0]), S.resamples, S.confidence, S.seed)
    assert md[2] == ("| idm | 0 | - | 31 | - | 77.0 [77.0, 77.0] | 77 | +0.0 | - | 75 | - | 50.0 (n=1) | - | - |")
    assert md[3] == (f"| pdm_closed | 0 | 70.0 [70.0, 70.0] | 42 | +28.0 | 92.0 [{lo:.1f}, {hi:.1f}] | 92 | +0.0 "
                     f"| 82.0 [{lo - 10:.1f}, {hi - 10:.1f}] | 93 | -11.0 | - | - | - |")
    # numbers, not strings, in the CSV
    assert rep.table2["val14_R"].dtype.kind == "f" and rep.table2["val14_R_paper"].dtype.kind == "f"
    # only table 2 asked for: no interplan rows needed
    only2 = _report(dirs[1:], tables=(2,))
    assert only2.table1 is None and [k for k, _ in only2.columns2] == ["val14_R", "val14_NR", "av2_NR"]


def test_seeds_of_one_configuration_are_pooled_and_repeats_left_out(tmp_path):
    a = _run(tmp_path, "s0", PDM_CFG, "interplan", "interplan", _ip({"nudge": [60.0, 80.0]}), seed=0)
    b = _run(tmp_path, "s1", PDM_CFG, "interplan", "interplan", _ip({"nudge": [70.0, 90.0]}), seed=1)
    c = _run(tmp_path, "s1_again", PDM_CFG, "interplan", "interplan", _ip({"nudge": [0.0, 0.0]}), seed=1)
    rep = _report([a, b, c])
    t = rep.table1
    assert len(t) == 1 and t.loc[0, "seeds"] == "0;1" and t.loc[0, "overall_seeds"] == 2
    assert t.loc[0, "nudge"] == 75.0 and t.loc[0, "nudge_sd"] == pytest.approx(np.std([70.0, 80.0], ddof=1))
    lo, hi = bootstrap_ci(np.array([65.0, 85.0]), S.resamples, S.confidence, S.seed)
    row = table_markdown(t, rep.columns1).splitlines()[2]
    assert row.startswith(f"| pdm_closed | 0, 1 | 75.0 [{lo:.1f}, {hi:.1f}] ±7.1 | 42 | +33.0 |")
    [note] = [n for n in rep.collection.notes if "repeats" in n]
    assert f"{c} repeats {b}" in note and "different scores: left out" in note


def test_seeds_of_a_sampling_planner_are_pooled(tmp_path):
    # SAH-Drive and Diffusion-ES carry the run's seed in their own config (planner.seed: ${seed})
    def sah(seed: int) -> dict:
        return {"name": "sah_drive", "seed": seed, "regulator": {"n_max": 256}}

    a = _run(tmp_path, "s0", sah(0), "interplan", "interplan", _ip({"nudge": [60.0, 80.0]}), seed=0)
    b = _run(tmp_path, "s1", sah(1), "interplan", "interplan", _ip({"nudge": [70.0, 90.0]}), seed=1)
    other = _run(tmp_path, "n128", {**sah(2), "regulator": {"n_max": 128}}, "interplan", "interplan",
                 _ip({"nudge": [10.0, 10.0]}), seed=2)
    rep = _report([a, b, other])
    t = rep.table1.set_index("planner")
    assert list(t.index) == ["sah_drive (1)", "sah_drive (2)"]
    assert t.loc["sah_drive (1)", "seeds"] == "0;1" and t.loc["sah_drive (1)", "nudge"] == 75.0
    assert t.loc["sah_drive (2)", "seeds"] == "2"
    # the flag names the key that differs, not the seed
    [flag] = [n for n in rep.collection.notes if "row of its own" in n]
    assert "planner.regulator.n_max 256 vs 128" in flag and "seed" not in flag.split("[runs:")[0]


# ---------------------------------------------------------------------------------------------
# mismatches


def test_other_scenarios_for_a_split_are_marked_not_mixed(tmp_path):
    full = _run(tmp_path, "pdm", PDM_CFG, "interplan", "interplan", _ip({"nudge": [70.0, 70.0, 70.0]}))
    part = _run(tmp_path, "idm", IDM_CFG, "interplan", "interplan", _ip({"nudge": [10.0]}))
    rep = _report([full, part])
    t = rep.table1.set_index("planner")
    assert t.loc["idm", "overall_mark"] == "†" and t.loc["pdm_closed", "overall_mark"] == ""
    [note] = rep.collection.notes[:1]
    assert note.startswith("† split interplan: 1 of 2 result sets were run on other scenarios than the 3 of "
                           "pdm_closed") and "idm (interplan): 1 scenarios, 1 shared" in note
    assert "10.0 (n=1)†" in table_markdown(rep.table1, rep.columns1)


def test_seeds_on_other_scenarios_are_not_pooled(tmp_path):
    a = _run(tmp_path, "a", PDM_CFG, "interplan", "interplan", _ip({"nudge": [60.0, 80.0]}), seed=0)
    b = _run(tmp_path, "b", PDM_CFG, "interplan", "interplan", _ip({"nudge": [70.0]}), seed=1)
    rep = _report([a, b])
    assert list(rep.table1["planner"]) == ["pdm_closed (1)", "pdm_closed (2)"]
    assert list(rep.table1["scenarios"]) == [2, 1]
    assert any(n.startswith("pdm_closed (2) is a row of its own, not pooled with pdm_closed (1): its "
                            "interplan/interplan results differ in scenario sets (2 vs 1 scenarios)") for n in
               rep.collection.notes)


def test_another_planner_config_under_the_same_name_is_its_own_row(tmp_path):
    a = _run(tmp_path, "a", IDM_CFG, "interplan", "interplan", _ip({"nudge": [10.0]}))
    b = _run(tmp_path, "b", {**IDM_CFG, "headway_time": 2.0}, "interplan", "interplan", _ip({"nudge": [20.0]}),
             seed=1)
    rep = _report([a, b])
    assert list(rep.table1["planner"]) == ["idm (1)", "idm (2)"] and list(rep.table1["nudge"]) == [10.0, 20.0]
    assert any("idm (2) is a row of its own, not pooled with idm (1): its configuration differs: "
               "planner.headway_time 1.5 vs 2.0" in n for n in rep.collection.notes)
    # both are compared with the paper's IDM
    assert list(rep.table1["overall_paper"]) == [31.0, 31.0]


def test_another_generator_version_is_marked(tmp_path):
    a = _run(tmp_path, "a", PDM_CFG, "interplan", "interplan", _ip({"nudge": [70.0]}), generator_version="gen-11")
    b = _run(tmp_path, "b", IDM_CFG, "interplan", "interplan", _ip({"nudge": [10.0]}), generator_version="gen-11")
    c = _run(tmp_path, "c", IDM_CFG, "val14", "reactive", {"val14/stopping_with_lead/000": 80.0},
             generator_version="gen-10")
    rep = _report([a, b, c])
    marks = {(cell.row, cell.split): cell.mark for cell in rep.collection.cells}
    assert sorted(marks.values()) == ["", "", "‡"]
    assert rep.table2.set_index("planner").loc["idm", "val14_R_mark"] == "‡"
    assert any(n.startswith("‡ scenario generator version: most result sets have gen-11") and "gen-10" in n
               for n in rep.collection.notes)
    # a real-data split has no generator: not compared
    e = _run(tmp_path, "e", IDM_CFG, "av2", "nonreactive", {"av2/log_a/000": 50.0})
    assert all(cell.mark == "" for cell in _report([a, e]).collection.cells if cell.split == "av2")
    # none recorded anywhere: said, not hidden
    d = _report([_run(tmp_path, "d", PDM_CFG, "interplan", "interplan", _ip({"nudge": [70.0]}))])
    assert any("record no scenario generator version" in n for n in d.collection.notes)


def test_an_ablate_folder_is_expanded_into_its_variants(tmp_path):
    abl = tmp_path / "abl"
    _run(abl, "sah_drive", {"name": "sah_drive"}, "interplan", "interplan", _ip({"overtake": [70.0, 80.0]}))
    _run(abl, "sah_rule_only", {"name": "sah_rule_only"}, "interplan", "interplan", _ip({"overtake": [10.0, 8.0]}))
    (abl / "sah_learning_only").mkdir()  # a variant that did not finish
    (abl / "sah_learning_only" / "config.yaml").write_text("seed: 0\n")
    (abl / "sah_learning_only" / "simulate.log").write_text("")
    (abl / "notes").mkdir()  # not a run: ignored
    (abl / "ablation.csv").write_text("variant\n")
    idm = _run(tmp_path, "idm", IDM_CFG, "interplan", "interplan", _ip({"overtake": [0.0, 0.0]}))
    runs, notes = discover([abl, idm, abl / "sah_drive"])
    assert runs == [abl / "sah_drive", abl / "sah_rule_only", idm]
    assert notes == [f"{abl / 'sah_learning_only'}: a run without results.csv (not finished?): left out",
                     f"{abl / 'sah_drive'}: given twice: read once"]
    t = _report([abl, idm]).table1.set_index("planner")
    assert list(t.index) == ["idm", "sah_drive", "sah_rule_only"]
    # the ablation variants' paper figures come from the paper's Table 3
    assert t.loc["sah_rule_only", "overtake_paper"] == 9.0 and t.loc["sah_drive", "overtake_paper"] == 78.0


# ---------------------------------------------------------------------------------------------
# paper figures


def test_paper_figures_file():
    f = PAPER.table1
    assert f[("pdm_closed", "overall")].value == 42 and f[("pdm_closed", "jaywalker")].value == 48
    assert f[("diffusion_es", "jaywalker")].value == 13 and f[("diffusion_es", "overall")].value == 57
    assert f[("idm", "jaywalker")].value == 66 and f[("sah_drive", "overtake")].value == 78
    assert f[("sah_neuron_only", "accident_zone")].value == 53
    assert f[("sah_neuron_only", "accident_zone")].source == "Table 3, row 'Decision Neuron'"
    assert f[("idm", "overall")].source == "Table 1, row 'IDM (Phys. Rev. E)'"
    # every mapped planner of table 1 has the overall score and the 8 types
    for planner in ("pdm_closed", "diffusion_es", "sah_drive", "idm", "sah_learning_only", "sah_rule_only",
                    "sah_score_rule", "sah_scenario_rule", "sah_neuron_only"):
        assert len([k for k in f if k[0] == planner]) == 9, planner
    g = PAPER.table2
    assert g[("sah_drive", "test14-hard", "nonreactive")].value == 78
    assert g[("pdm_closed", "val14", "nonreactive")].value == 93 and g[("idm", "test14-random", "reactive")].value == 74
    # "/" in the paper: no figure
    assert ("diffusion_es", "val14", "nonreactive") not in g
    assert g[("diffusion_es", "test14-hard", "reactive")].value == 77
    with pytest.raises(SahError, match="missing column"):
        parse_paper_figures("table,planner,value\n1,idm,3\n")
    head = "table,planner,paper_row,split,column,value,source\n"
    with pytest.raises(SahError, match="not a number"):
        parse_paper_figures(head + "1,idm,IDM,interplan,overall,x,Table 1\n")
    with pytest.raises(SahError, match="second"):
        parse_paper_figures(head + "1,idm,IDM,interplan,overall,3,T\n1,idm,IDM,interplan,overall,4,T\n")


# ---------------------------------------------------------------------------------------------
# command line: bad input, arguments, smoke run


def test_arguments_are_split_into_run_folders_and_overrides(tmp_path):
    odd = tmp_path / "a=b"
    odd.mkdir()
    runs, ovs = split_arguments([str(tmp_path), "seed=3", str(odd), "report.tables=[2]"])
    assert runs == [tmp_path, odd] and ovs == ["seed=3", "report.tables=[2]"]


def _one_line_error(args, capsys) -> str:
    assert main(["report", *args]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1, err
    return err


def test_bad_input_is_one_line_exit_2(tmp_path, capsys):
    out = tmp_path / "out"
    assert "no run folders given" in _one_line_error(["--out", str(out)], capsys)
    assert "no such folder" in _one_line_error([str(tmp_path / "nope"), "--out", str(out)], capsys)
    (tmp_path / "empty").mkdir()
    assert "empty folder" in _one_line_error([str(tmp_path / "empty"), "--out", str(out)], capsys)
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("x")
    assert "no results.csv" in _one_line_error([str(tmp_path / "other"), "--out", str(out)], capsys)
    blank = tmp_path / "blank"
    blank.mkdir()
    (blank / "results.csv").write_text("")
    assert "empty file" in _one_line_error([str(blank), "--out", str(out)], capsys)
    header = _run(tmp_path, "header", IDM_CFG, "val14", "reactive", {})
    assert "no result rows" in _one_line_error([str(header), "--out", str(out)], capsys)
    val = _run(tmp_path, "val", IDM_CFG, "val14", "reactive", {"val14/stopping_with_lead/000": 80.0})
    err = _one_line_error([str(val), "--out", str(out)], capsys)
    assert "table 1 needs interplan results" in err and "val14/reactive" in err and "report.tables=[2]" in err
    assert "bootstrap.resamples must be >= 1" in _one_line_error(
        [str(val), "report.tables=[2]", "report.bootstrap.resamples=0", "--out", str(out)], capsys)
    assert "report.tables must list 1 and/or 2" in _one_line_error(
        [str(val), "report.tables=[3]", "--out", str(out)], capsys)
    assert "resampels" in _one_line_error([str(val), "report.bootstrap.resampels=5", "--out", str(out)], capsys)
    assert "confidence" in _one_line_error([str(val), "report.bootstrap.confidence=1.5", "--out", str(out)], capsys)
    noconf = _run(tmp_path, "noconf", IDM_CFG, "val14", "reactive", {"val14/stopping_with_lead/000": 80.0})
    (noconf / "config.yaml").unlink()
    assert "no config.yaml" in _one_line_error([str(noconf), "--out", str(out)], capsys)
    assert not out.exists()


def test_report_over_two_tiny_simulate_runs(small_interplan, cache_dir, tmp_path, capsys):
    """The config smoke run: two real `sah simulate` runs (IDM, PDM-Closed; 2 scenarios, 3 steps),
    then `sah report` over both writes every file; stdout is report.md."""
    tiny = ["--split", "interplan", "split.per_type=1", "split.limit=2", "max_steps=3", "worker=sequential",
            f"cache_dir={cache_dir}"]
    runs = []
    for planner in ("idm", "pdm_closed"):
        runs.append(tmp_path / planner)
        with redirect_stdout(io.StringIO()):
            assert main(["simulate", *tiny, f"planner={planner}", "--out", str(runs[-1])]) == 0
    out = tmp_path / "rep"
    capsys.readouterr()
    assert main(["report", *map(str, runs), "report.bootstrap.resamples=200", "--out", str(out)]) == 0
    got = capsys.readouterr()
    for name in ("report.md", "table1.csv", "table2.csv", "table1.png", "table2.png", "runs.csv", "config.yaml"):
        assert (out / name).is_file(), name
    md = (out / "report.md").read_text()
    assert got.out == md and "## Table 1: interPlan per scenario type" in md and "## Table 2" in md
    t1 = pd.read_csv(out / "table1.csv")
    assert list(t1["planner"]) == ["idm", "pdm_closed"] and list(t1["scenarios"]) == [2, 2]
    assert list(t1["overall_paper"]) == [31.0, 42.0]
    results = {p: pd.read_csv(r / "results.csv") for p, r in zip(("idm", "pdm_closed"), runs)}
    for p, df in results.items():
        row = t1.set_index("planner").loc[p]
        assert row["overall"] == pytest.approx(df["score"].where(df["status"] == "ok", 0.0).mean(), abs=1e-3)
        assert row["overall_lo"] <= row["overall"] <= row["overall_hi"]
    assert yaml.safe_load((out / "config.yaml").read_text())["report"]["bootstrap"]["resamples"] == 200
    import matplotlib.image

    assert matplotlib.image.imread(out / "table1.png").shape[2] in (3, 4)
    # rerun with the same seed: the same tables
    with redirect_stdout(io.StringIO()):
        assert main(["report", *map(str, runs), "report.bootstrap.resamples=200", "--out", str(tmp_path / "r2")]) == 0
    assert (tmp_path / "r2" / "table1.csv").read_text() == (out / "table1.csv").read_text()


def test_a_seed_column_in_the_results_wins_over_the_config(tmp_path):
    a = _run(tmp_path, "a", PDM_CFG, "interplan", "interplan", _ip({"nudge": [60.0]}), seed=0)
    b = _run(tmp_path, "b", PDM_CFG, "interplan", "interplan", _ip({"nudge": [80.0]}), seed=0)
    df = pd.read_csv(b / "results.csv").assign(seed=4)
    df.to_csv(b / "results.csv", index=False)
    t = _report([a, b]).table1
    assert len(t) == 1 and t.loc[0, "seeds"] == "0;4" and t.loc[0, "nudge"] == 70.0
    two = pd.concat([df, df]).assign(scenario_id=["interplan/nudge/000", "interplan/nudge/001"], seed=[1, 2])
    two.to_csv(b / "results.csv", index=False)
    with pytest.raises(SahError, match="several seeds"):
        load_run(b)
