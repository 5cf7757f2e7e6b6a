"""`sah ablate`: the Table 3 builder on constructed summaries, bad input, one tiny end-to-end run."""

from __future__ import annotations

import io
from contextlib import redirect_stdout

import numpy as np
import pandas as pd
import pytest

from sah_cli.cli.main import main
from sah_cli.experiments.ablate import (
    VARIANT_NAMES,
    ablation_markdown,
    ablation_table,
    check_variants,
    paired_difference,
    pct_change,
    scenario_scores,
)
from sah_cli.types import SahError


def _summary(scores: dict[str, float], failed: int = 0) -> pd.DataFrame:
    """A summary frame as ``summary_frame`` writes it (types, then the overall row)."""
    rows = [{"scenario_type": t, "scenarios": 10, "failed": 0, "score": s} for t, s in scores.items()]
    overall = float(np.mean(list(scores.values())))
    rows.append({"scenario_type": "overall", "scenarios": 10 * len(scores), "failed": failed, "score": overall})
    return pd.DataFrame(rows)


# the paper's Table 3 (interPlan), two types: overall = their mean
PAPER = {
    "sah_drive": {"accident_zone": 44.0, "overtake": 78.0},
    "sah_learning_only": {"accident_zone": 44.0, "overtake": 74.0},
    "sah_rule_only": {"accident_zone": 0.0, "overtake": 9.0},
    "sah_score_rule": {"accident_zone": 26.0, "overtake": 67.0},
    "sah_scenario_rule": {"accident_zone": 5.0, "overtake": 24.0},
    "sah_neuron_only": {"accident_zone": 53.0, "overtake": 68.0},
}


def test_table_rows_columns_and_percent_changes():
    # given in another order than the paper's rows, types in the summaries' (paper's) order
    summaries = {v: _summary(PAPER[v], failed=1 if v == "sah_rule_only" else 0) for v in reversed(list(PAPER))}
    t = ablation_table(summaries, "interplan")
    assert list(t["name"]) == ["Original", "Learning-Based", "Rule-Based", "Score Rule", "Scenario Rule",
                               "Decision Neuron"]
    assert list(t.columns) == ["variant", "name", "scenarios", "failed", "interPlan", "interPlan_pct",
                               "accident_zone", "accident_zone_pct", "overtake", "overtake_pct"]
    r = t.set_index("variant")
    assert r.loc["sah_rule_only", "accident_zone_pct"] == pytest.approx(-100.0)
    assert r.loc["sah_rule_only", "overtake_pct"] == pytest.approx((9 - 78) / 78 * 100)  # -88.46 %
    assert r.loc["sah_learning_only", "overtake_pct"] == pytest.approx(-5.128, abs=1e-3)
    assert r.loc["sah_neuron_only", "accident_zone_pct"] == pytest.approx(20.4545, abs=1e-3)
    assert r.loc["sah_learning_only", "accident_zone_pct"] == 0.0
    assert r.loc["sah_rule_only", "interPlan"] == pytest.approx(4.5)
    assert r.loc["sah_rule_only", "interPlan_pct"] == pytest.approx((4.5 - 61) / 61 * 100)
    assert (r.loc["sah_drive", [c for c in t.columns if c.endswith("_pct")]] == 0).all()
    assert r.loc["sah_rule_only", "failed"] == 1 and r.loc["sah_drive", "scenarios"] == 20
    md = ablation_markdown(t).splitlines()
    assert md[0] == "| Variant | interPlan | accident_zone | overtake |"
    assert md[2] == "| Original | 61.0 | 44.0 | 78.0 |"
    assert md[4] == "| Rule-Based | 4.5 (-92.62%) | 0.0 (-100.00%) | 9.0 (-88.46%) |"
    assert md[7] == "| Decision Neuron | 60.5 (-0.82%) | 53.0 (20.45%) | 68.0 (-12.82%) |"


def _results(scores: dict[str, float], failed: tuple[str, ...] = ()) -> pd.DataFrame:
    """A results frame (scores x100 as results.csv holds them); ``failed`` ids have status failed."""
    return pd.DataFrame({"scenario_id": list(scores), "scenario_type": [k.split("/")[1] for k in scores],
                         "score": [float("nan") if k in failed else v for k, v in scores.items()],
                         "status": ["failed" if k in failed else "ok" for k in scores]})


def test_paired_difference_pairs_by_scenario_and_resamples_the_scenarios():
    full = scenario_scores(_results({"ip/nudge/0": 80.0, "ip/nudge/1": 60.0, "ip/nudge/2": 90.0, "ip/nudge/3": 0.0}))
    # another order, one scenario failed (counts 0), one the full planner did not run
    var = scenario_scores(_results({"ip/nudge/3": 70.0, "ip/nudge/1": 50.0, "ip/nudge/0": 80.0, "ip/nudge/2": 1.0,
                                    "ip/nudge/9": 99.0}, failed=("ip/nudge/2",)))
    d = paired_difference(full, var, resamples=4000, confidence=0.9, seed=3)
    # differences 0, -10, -90, +70 over the 4 common scenarios
    assert d.n == 4 and d.mean == pytest.approx(-7.5)
    rng = np.random.default_rng(3)
    means = np.array([0.0, -10.0, -90.0, 70.0])[rng.integers(0, 4, size=(4000, 4))].mean(axis=1)
    assert (d.lo, d.hi) == pytest.approx(tuple(np.quantile(means, [0.05, 0.95])))
    assert d.lo < d.mean < d.hi
    same = paired_difference(full, full)
    assert (same.mean, same.lo, same.hi) == (0.0, 0.0, 0.0)
    one = paired_difference(full.iloc[:1], var)
    assert one.n == 1 and one.mean == 0.0 and np.isnan(one.lo)
    none = paired_difference(full.iloc[:0], var)
    assert none.n == 0 and np.isnan(none.mean)


def test_table_with_results_ends_with_the_paired_difference():
    ids = [f"interplan/nudge/{i}" for i in range(3)]
    res = {"sah_drive": _results(dict(zip(ids, [80.0, 60.0, 100.0]))),
           "sah_neuron_only": _results(dict(zip(ids, [80.0, 90.0, 100.0]))),
           "sah_rule_only": _results(dict(zip(ids, [0.0, 60.0, 40.0])))}
    from sah_cli.reports.tables import summary_frame

    summaries = {v: summary_frame(r) for v, r in res.items()}
    t = ablation_table(summaries, "interplan", res, resamples=500, seed=0)
    assert list(t.columns)[-4:] == ["diff", "diff_lo", "diff_hi", "paired"]
    r = t.set_index("variant")
    assert r.loc["sah_neuron_only", "diff"] == pytest.approx(10.0)  # (0 + 30 + 0) / 3
    assert r.loc["sah_rule_only", "diff"] == pytest.approx(-140.0 / 3)  # (-80 + 0 - 60) / 3
    assert r.loc["sah_rule_only", "diff"] == pytest.approx(r.loc["sah_rule_only", "interPlan"]
                                                           - r.loc["sah_drive", "interPlan"])
    assert r.loc["sah_drive", ["diff", "diff_lo", "diff_hi"]].tolist() == [0.0, 0.0, 0.0]
    assert (r["paired"] == 3).all()
    lo, hi = r.loc["sah_neuron_only", ["diff_lo", "diff_hi"]]
    assert 0.0 <= lo <= 10.0 <= hi <= 30.0
    md = ablation_markdown(t).splitlines()
    assert md[0] == "| Variant | interPlan | nudge | Δ vs Original [CI] |"
    assert md[2] == "| Original | 80.0 | 80.0 | - |"
    assert md[4].startswith("| Decision Neuron | 90.0 (12.50%) | 90.0 (12.50%) | +10.0 [+")
    with pytest.raises(SahError, match="no per-scenario results for sah_rule_only"):
        ablation_table(summaries, "interplan", {k: v for k, v in res.items() if k != "sah_rule_only"})


def test_type_order_follows_the_summaries_and_other_splits_name_the_overall_column():
    full = _summary({"starting_left_turn": 80.0, "stopping_with_lead": 90.0})
    # a variant whose types come in another order, one missing and a type the full planner lacks
    other = _summary({"nudge": 50.0, "starting_left_turn": 40.0})
    t = ablation_table({"sah_drive": full, "sah_score_rule": other}, "val14")
    assert list(t.columns)[4:] == ["val14", "val14_pct", "starting_left_turn", "starting_left_turn_pct",
                                   "stopping_with_lead", "stopping_with_lead_pct", "nudge", "nudge_pct"]
    r = t.set_index("variant")
    assert r.loc["sah_score_rule", "starting_left_turn_pct"] == pytest.approx(-50.0)
    assert np.isnan(r.loc["sah_score_rule", "stopping_with_lead"])
    assert np.isnan(r.loc["sah_drive", "nudge"]) and np.isnan(r.loc["sah_score_rule", "nudge_pct"])
    md = ablation_markdown(t)
    assert "| Score Rule | 45.0 (-47.06%) | 40.0 (-50.00%) | - | 50.0 (n/a) |" in md


def test_a_missing_variant_is_left_out_and_the_full_planner_is_required():
    t = ablation_table({"sah_drive": _summary({"nudge": 80.0}), "sah_rule_only": _summary({"nudge": 60.0})},
                       "interplan")
    assert list(t["variant"]) == ["sah_drive", "sah_rule_only"]
    assert t.set_index("variant").loc["sah_rule_only", "nudge_pct"] == pytest.approx(-25.0)
    with pytest.raises(SahError, match="sah_drive"):
        ablation_table({"sah_rule_only": _summary({"nudge": 60.0})}, "interplan")


def test_percent_change_edges_and_variant_checks():
    assert pct_change(0.0, 0.0) == 0.0 and np.isnan(pct_change(5.0, 0.0))
    assert np.isnan(pct_change(float("nan"), 3.0))
    assert check_variants(None) == ["sah_drive", "sah_rule_only", "sah_learning_only", "sah_score_rule",
                                    "sah_scenario_rule", "sah_neuron_only"]
    assert set(check_variants(None)) == set(VARIANT_NAMES)
    assert check_variants("sah_drive") == ["sah_drive"]
    assert check_variants(["sah_rule_only", "sah_drive", "sah_rule_only"]) == ["sah_rule_only", "sah_drive"]
    with pytest.raises(SahError, match="unknown ablation variant 'nope'; valid: sah_drive, sah_rule_only"):
        check_variants(["sah_drive", "nope"])
    with pytest.raises(SahError, match="must include sah_drive"):
        check_variants(["sah_rule_only"])


@pytest.mark.parametrize("args, text", [
    (["ablate.variants=[sah_drive,sah_rule_onyl]"], "unknown ablation variant 'sah_rule_onyl'; valid: sah_drive"),
    (["ablate.variants=[sah_rule_only,sah_score_rule]"], "must include sah_drive"),
    (["planner=idm"], "ablate.variants"),
    (["--split", "mini"], "training log pool"),
    (["max_steps=0"], "max_steps"),
    (["ablate.bootstrap.confidence=1.5"], "ablate.bootstrap.confidence must be in (0, 1), got 1.5"),
    (["ablate.bootstrap.resamples=0"], "ablate.bootstrap.resamples must be >= 1"),
])
def test_bad_input_is_one_line_exit_2_before_any_work(args, text, tmp_path, capsys):
    cache = tmp_path / "cache"
    cache.mkdir()
    out = tmp_path / "abl"
    assert main(["ablate", *args, f"cache_dir={cache}", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert text in err and err.startswith("error: ") and err.count("\n") == 1
    assert not out.exists() and list(cache.iterdir()) == []


def test_out_that_is_a_file_is_one_line(tmp_path, capsys):
    file = tmp_path / "taken"
    file.write_text("x")
    assert main(["ablate", f"cache_dir={tmp_path}", "--out", str(file)]) == 2
    err = capsys.readouterr().err
    assert "is a file, not a folder" in err and err.count("\n") == 1


# cheap SAH-Drive: few steps, 32 diffusion proposals per learning step
TINY = ["--split", "interplan", "split.per_type=1", "split.limit=2", "max_steps=3", "worker=sequential",
        "ablate.variants=[sah_drive,sah_rule_only]", "planner.regulator.n_init=32", "planner.regulator.n_max=32"]


@pytest.fixture
def one_torch_thread():
    """One torch thread while the test runs (as the process worker gives each worker): on a busy
    2-core machine the default two threads make a diffusion call about 20x slower."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def test_ablate_end_to_end_and_resume(small_interplan, cache_dir, tmp_path, one_torch_thread):
    out = tmp_path / "abl"
    args = ["ablate", *TINY, f"cache_dir={cache_dir}", "--out", str(out)]
    buf = io.StringIO()
    with redirect_stdout(buf):
        assert main(args) == 0
    for v in ("sah_drive", "sah_rule_only"):
        for name in ("config.yaml", "results.csv", "results.parquet", "summary.csv", "summary.md"):
            assert (out / v / name).exists(), f"{v}/{name}"
        res = pd.read_parquet(out / v / "results.parquet")
        assert len(res) == 2 and set(res["planner"]) == {v} and (res["status"] == "ok").all()
        assert (res["steps"] == 3).all()
    assert not (out / "sah_learning_only").exists()
    t = pd.read_csv(out / "ablation.csv")
    assert list(t["name"]) == ["Original", "Rule-Based"] and list(t["scenarios"]) == [2, 2]
    assert list(t.columns)[4:] == ["interPlan", "interPlan_pct", "construction_zone", "construction_zone_pct",
                                   "accident_zone", "accident_zone_pct", "diff", "diff_lo", "diff_hi", "paired"]
    assert list(t["paired"]) == [2, 2]
    # numeric, not "62.0 (-3.13%)" strings
    assert all(t[c].dtype.kind == "f" for c in t.columns[4:-1]) and t["paired"].dtype.kind == "i"
    md = (out / "ablation.md").read_text()
    # stdout carries the ablation table alone (each variant's own summary went to stderr)
    assert buf.getvalue() in md and buf.getvalue().startswith("| Variant | interPlan |")
    assert "| Rule-Based |" in buf.getvalue() and "scenario_type" not in buf.getvalue()
    assert "Δ vs Original [CI]" in buf.getvalue() and "percentile bootstrap interval" in md

    # a rerun simulates nothing again: every row file is the one written the first time
    rows = sorted((out).glob("*/rows/*.json"))
    assert len(rows) == 4
    stamps = {p: p.stat().st_mtime_ns for p in rows}
    with redirect_stdout(io.StringIO()) as again:
        assert main(args) == 0
    assert {p: p.stat().st_mtime_ns for p in sorted(out.glob("*/rows/*.json"))} == stamps
    assert again.getvalue() == buf.getvalue()
