"""Per-frame planning time of PDM-Closed and SAH-Drive (the paper's runtime analysis, Fig. 5).

Each planner x scenario pair is one closed-loop run in this process, one at a time (no other
simulation competes for the cores), timed by the loop (``sah_cli.sim.loop``: ``perf_counter``
around every ``compute_trajectory`` call). Its trace - the wall time and the rule / learning label
of every frame - is stored atomically as ``<out>/traces/<planner>__<scenario>.json`` with the hash
of what produced it, so a rerun with the same ``--out`` reuses the finished pairs.

The pure part: traces in, tables out. ``trace_frame`` is ``profile.csv`` (one row per frame),
``summary_table`` the per planner x scenario totals of ``profile.md`` (the activation rate per
split comes from ``sah_cli.reports.activation``); ``plot_profile``
draws ``profile.png``.
"""

from __future__ import annotations

import json
import math
import os
import platform
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from sah_cli.reports.activation import activation_markdown
from sah_cli.types import LONG_TAIL_TYPES, SahError

#: The baseline every total is compared against (the "SAH / PDM" ratio).
BASELINE = "pdm_closed"
#: The planner whose rule / learning stages are shaded in the plot (when it was profiled).
HYBRID = "sah_drive"
#: ``profile.csv``'s columns, in order.
CSV_COLUMNS = ("iteration", "planner", "scenario", "wall_ms", "label", "work", "proposals")
#: ``summary_table``'s columns, in order.
SUMMARY_COLUMNS = ("scenario", "planner", "frames", "total_s", "per_sim_s", "vs_pdm", "median_ms", "max_ms",
                   "max_frame", "learning_steps", "activation", "score", "load_1m")
#: The paper's figures for its two scenarios (Sec. 5.4, i7-14700KF + RTX 4080S): total planning
#: time in seconds and the learning planner's activation rate.
PAPER = {"regular": {"pdm_closed": 13.66, "sah_drive": 16.15, "activation": 0.0670},
         "long-tail": {"pdm_closed": 26.18, "sah_drive": 25.17, "activation": 0.4333}}
TRACE_DIR = "traces"
#: Part of every trace's key: a trace stored in another layout is run again, not misread.
TRACE_VERSION = 2
#: The plot's stage shading (the paper's Fig. 5: green rule, yellow learning).
RULE_COLOR, LEARNING_COLOR = "#d4ecd0", "#f9e49a"
HOW_TO_FIND = "list them with `sah scenarios --split val14 --per-type 1` (or --split interplan, test14-random, ...)"


@dataclass(frozen=True)
class Trace:
    """One planner on one scenario: what every frame cost and which stage produced it.

    ``wall_ms`` ``[T]``: the planner call's wall time; ``labels`` ``[T]``: the label of the
    trajectory it returned (``rule`` / ``learning``; PDM-Closed is always ``rule``); ``work``
    ``[T]``: what the call computed (SAH-Drive: ``reuse`` between replans, ``rule``, ``learning``;
    a planner without a per-frame record: ``plan``); ``proposals`` ``[T]``: the diffusion proposals
    sampled in the call (the regulator's N at a learning step, else 0).
    """

    planner: str
    scenario: str
    scenario_type: str
    dt: float
    wall_ms: np.ndarray
    labels: tuple[str, ...]
    work: tuple[str, ...]
    score: float
    proposals: np.ndarray | None = None  # None: no proposals anywhere (zeros)
    facts: dict = field(default_factory=dict)  # the machine when the trace ran (``machine_facts``)

    def __post_init__(self) -> None:
        n = len(self.wall_ms)
        if self.proposals is None:
            object.__setattr__(self, "proposals", np.zeros(n, dtype=np.int64))
        if len(self.labels) != n or len(self.work) != n or len(self.proposals) != n:
            raise SahError(f"trace {self.planner} / {self.scenario}: {n} times, {len(self.labels)} labels, "
                           f"{len(self.work)} work entries, {len(self.proposals)} proposal counts")

    @property
    def frames(self) -> int:
        return len(self.wall_ms)

    @property
    def activation(self) -> float:
        """Fraction of frames labelled ``learning``; nan for a planner without a per-frame record
        (``work`` all ``plan``: it has no rule / learning stages to report)."""
        if not self.frames or set(self.work) == {"plan"}:
            return float("nan")
        return sum(lab == "learning" for lab in self.labels) / self.frames

    def to_json(self) -> dict:
        return {"planner": self.planner, "scenario": self.scenario, "scenario_type": self.scenario_type,
                "dt": self.dt, "wall_ms": [float(v) for v in self.wall_ms], "labels": list(self.labels),
                "work": list(self.work), "proposals": [int(v) for v in self.proposals],
                "score": None if math.isnan(self.score) else float(self.score), "facts": self.facts}

    @classmethod
    def from_json(cls, d: dict) -> Trace:
        return cls(planner=str(d["planner"]), scenario=str(d["scenario"]), scenario_type=str(d["scenario_type"]),
                   dt=float(d["dt"]), wall_ms=np.asarray(d["wall_ms"], dtype=np.float64),
                   labels=tuple(str(v) for v in d["labels"]), work=tuple(str(v) for v in d["work"]),
                   proposals=np.asarray(d["proposals"], dtype=np.int64),
                   score=float("nan") if d.get("score") is None else float(d["score"]), facts=dict(d.get("facts", {})))


# ---------------------------------------------------------------------------- tables (pure)
def trace_frame(traces: Sequence[Trace]) -> pd.DataFrame:
    """``profile.csv``: one row per frame, traces in the given order (:data:`CSV_COLUMNS`)."""
    parts = [pd.DataFrame({"iteration": np.arange(t.frames), "planner": t.planner, "scenario": t.scenario,
                           "wall_ms": t.wall_ms, "label": list(t.labels), "work": list(t.work),
                           "proposals": t.proposals})
             for t in traces]
    if not parts:
        return pd.DataFrame(columns=list(CSV_COLUMNS))
    return pd.concat(parts, ignore_index=True)[list(CSV_COLUMNS)]


def summary_table(traces: Sequence[Trace]) -> pd.DataFrame:
    """Per scenario (in order of first appearance) and planner: frames, total planning time
    ``total_s``, planning seconds per simulated second ``per_sim_s``, the total against
    PDM-Closed's on the same scenario ``vs_pdm`` (nan without a PDM-Closed trace), the median and
    slowest call with the slowest call's frame, the learning steps, the activation rate, the score
    (x100) and the 1-minute load average when the trace started (:data:`SUMMARY_COLUMNS`)."""
    base = {t.scenario: float(t.wall_ms.sum()) / 1e3 for t in traces if t.planner == BASELINE}
    order = list(dict.fromkeys(t.scenario for t in traces))
    rows = []
    for t in sorted(traces, key=lambda t: order.index(t.scenario)):
        total = float(t.wall_ms.sum()) / 1e3
        ref = base.get(t.scenario, float("nan"))
        rows.append({"scenario": t.scenario, "planner": t.planner, "frames": t.frames, "total_s": total,
                     "per_sim_s": total / (t.frames * t.dt) if t.frames else float("nan"),
                     "vs_pdm": total / ref if ref and math.isfinite(ref) else float("nan"),
                     "median_ms": float(np.median(t.wall_ms)) if t.frames else float("nan"),
                     "max_ms": float(t.wall_ms.max()) if t.frames else float("nan"),
                     "max_frame": int(np.argmax(t.wall_ms)) if t.frames else -1,
                     "learning_steps": sum(w == "learning" for w in t.work),
                     "activation": t.activation, "score": t.score,
                     "load_1m": float(t.facts.get("load_1m", float("nan")))})
    return pd.DataFrame(rows, columns=list(SUMMARY_COLUMNS))


def _fmt(v, spec: str, dash: str = "-") -> str:
    return dash if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, spec)


def summary_markdown(summary: pd.DataFrame) -> str:
    """The per planner x scenario table of ``profile.md`` (GitHub Markdown)."""
    head = ("| scenario | planner | frames | total s | s per sim. s | x PDM | median ms | slowest ms (frame) "
            "| learning steps | activation | score | load |")
    lines = [head, "|---|---|" + "|".join("---:" for _ in range(10)) + "|"]
    for _, r in summary.iterrows():
        act = r["activation"]
        cells = [r["scenario"], r["planner"], str(int(r["frames"])), f"{r['total_s']:.2f}", _fmt(r["per_sim_s"], ".3f"),
                 _fmt(r["vs_pdm"], ".2f"), _fmt(r["median_ms"], ".1f"),
                 f"{_fmt(r['max_ms'], '.1f')} ({int(r['max_frame'])})", str(int(r["learning_steps"])),
                 "-" if math.isnan(act) else f"{100 * act:.2f} %", _fmt(r["score"], ".1f"), _fmt(r["load_1m"], ".1f")]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def learning_markdown(traces: Sequence[Trace]) -> str:
    """SAH-Drive's learning steps (the frames where the diffusion model ran) per trace that has
    any: how many, their median and slowest time, the proposals sampled (the regulator's N) and
    their share of the trace's total planning time; empty when no trace has one."""
    lines = ["| scenario | planner | learning steps | median ms | slowest ms | proposals (min-max) | share of total |",
             "|---|---|---:|---:|---:|---:|---:|"]
    for t in traces:
        learn = np.array([w == "learning" for w in t.work], dtype=bool)
        if not learn.any():
            continue
        ms, n = t.wall_ms[learn], t.proposals[learn]
        total = float(t.wall_ms.sum())
        share = f"{100 * ms.sum() / total:.1f} %" if total > 0 else "-"
        lines.append(f"| {t.scenario} | {t.planner} | {int(learn.sum())} | {np.median(ms):.1f} | {ms.max():.1f} | "
                     f"{int(n.min())}-{int(n.max())} | {share} |")
    return "\n".join(lines) + "\n" if len(lines) > 2 else ""


def paper_markdown(summary: pd.DataFrame, types: Mapping[str, str]) -> str:
    """Our totals and activation beside the paper's (its regular and long-tail scenario), one row
    per profiled scenario that has both a PDM-Closed and a SAH-Drive trace (``types``: scenario id
    -> its type, which decides the paper row it is compared with); empty when there is none."""
    lines = ["| scenario | kind | PDM s | paper | SAH s | paper | SAH / PDM | paper | activation | paper |",
             "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    by = {(r["scenario"], r["planner"]): r for _, r in summary.iterrows()}
    for sc in dict.fromkeys(summary["scenario"]):
        if (sc, BASELINE) not in by or (sc, HYBRID) not in by:
            continue
        pdm, sah = by[(sc, BASELINE)], by[(sc, HYBRID)]
        kind = "long-tail" if types.get(sc) in LONG_TAIL_TYPES else "regular"
        p = PAPER[kind]
        lines.append(f"| {sc} | {kind} | {pdm['total_s']:.2f} | {p['pdm_closed']:.2f} | {sah['total_s']:.2f} | "
                     f"{p['sah_drive']:.2f} | {_fmt(sah['vs_pdm'], '.2f')} | {p['sah_drive'] / p['pdm_closed']:.2f} | "
                     f"{_fmt(100 * sah['activation'], '.2f')} % | {100 * p['activation']:.2f} % |")
    return "\n".join(lines) + "\n" if len(lines) > 2 else ""


# ---------------------------------------------------------------------------- machine facts
def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_facts() -> dict:
    """What makes these timings what they are: the CPU, the cores this process may use, torch's
    thread count, the BLAS thread setting, the niceness and the load when asked."""
    import torch

    usable = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return {"cpu": cpu_model(), "logical_cores": os.cpu_count() or 1, "usable_cores": usable,
            "torch_threads": torch.get_num_threads(), "torch": torch.__version__.split("+")[0],
            "omp_num_threads": os.environ.get("OMP_NUM_THREADS", "unset"), "nice": os.nice(0),
            "load_1m": round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg") else float("nan"),
            "python": platform.python_version(), "cuda": bool(torch.cuda.is_available())}


def machine_markdown(facts: dict, traces: Sequence[Trace]) -> str:
    """The machine section of ``profile.md``: what matters for the numbers, and where the reused
    traces came from another setting."""
    lines = [f"- CPU: {facts['cpu']}; {facts['usable_cores']} usable of {facts['logical_cores']} logical cores; "
             f"GPU used: no (CPU only{', CUDA present but unused' if facts.get('cuda') else ''}).",
             f"- torch {facts['torch']} with {facts['torch_threads']} intra-op thread(s) (`threads`); "
             f"OMP_NUM_THREADS={facts['omp_num_threads']}; Python {facts['python']}; niceness {facts['nice']}.",
             f"- Load average (1 min) at the start: {facts['load_1m']}; per trace in the `load` column. On a shared "
             "machine the other processes' load inflates every time; compare planners within one run."]
    cpus = {t.facts.get("cpu") for t in traces if t.facts} - {facts["cpu"]}
    if cpus:
        lines.append(f"- Reused traces ran on another CPU as well: {', '.join(sorted(map(str, cpus)))}.")
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------- the plot
def _spans(labels: Sequence[str]) -> list[tuple[str, int, int]]:
    """Runs of equal labels as (label, first frame, last frame + 1)."""
    spans: list[tuple[str, int, int]] = []
    for i, lab in enumerate(labels):
        if spans and spans[-1][0] == lab:
            spans[-1] = (lab, spans[-1][1], i + 1)
        else:
            spans.append((lab, i, i + 1))
    return spans


def plot_profile(traces: Sequence[Trace], path: Path) -> None:
    """``profile.png``: per scenario one panel of the time per frame (log scale) of every planner
    (open markers; filled: the frames where the diffusion model ran), the frames where SAH-Drive's
    trajectory came from the rule / learning planner shaded green / yellow (the paper's Fig. 5)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    scenarios = list(dict.fromkeys(t.scenario for t in traces))
    if not scenarios:
        raise SahError("no traces to plot")
    style = {BASELINE: dict(color="tab:blue", marker="^", label="PDM-Closed"),
             HYBRID: dict(color="tab:red", marker="o", label="SAH-Drive")}
    fig, axes = plt.subplots(len(scenarios), 1, figsize=(13, 3.8 * len(scenarios)), squeeze=False)
    for ax, sc in zip(axes[:, 0], scenarios):
        group = [t for t in traces if t.scenario == sc]
        shade = next((t for t in group if t.planner == HYBRID), None) or next(
            (t for t in group if "learning" in t.labels), None)
        if shade is not None:
            for lab, a, b in _spans(shade.labels):
                if lab in ("rule", "learning"):
                    ax.axvspan(a - 0.5, b - 0.5, color=RULE_COLOR if lab == "rule" else LEARNING_COLOR, alpha=0.8,
                               lw=0, zorder=0)
        for t in group:
            st = style.get(t.planner, dict(color=None, marker="s", label=t.planner))
            x = np.arange(t.frames)
            ms = np.maximum(t.wall_ms, 1e-3)  # a log axis: a call below 1 us is drawn at 1 us
            line, = ax.plot(x, ms, ls="none", marker=st["marker"], ms=4, markerfacecolor="none", alpha=0.9,
                            color=st["color"], label=f"{st['label']} (total {t.wall_ms.sum() / 1e3:.2f} s)")
            learn = np.array([w == "learning" for w in t.work])
            if learn.any():  # the frames where the diffusion model ran: filled
                ax.plot(x[learn], ms[learn], ls="none", marker=st["marker"], ms=5, color=line.get_color(),
                        label=f"{st['label']}: learning step ({int(learn.sum())})")
        ax.set_yscale("log")
        ax.set_xlim(-1, max(t.frames for t in group))
        ax.set_ylabel("planning time [ms]")
        ax.set_xlabel("frame (0.1 s)")
        title = sc
        if shade is not None and not math.isnan(shade.activation):
            title += f"  -  {shade.planner}: learning planner active in {100 * shade.activation:.1f} % of the frames"
        ax.set_title(title, fontsize=10)
        ax.grid(True, which="major", axis="y", alpha=0.3)
        handles, _ = ax.get_legend_handles_labels()
        if shade is not None:
            handles += [Patch(color=RULE_COLOR, label=f"{shade.planner}: rule stage"),
                        Patch(color=LEARNING_COLOR, label=f"{shade.planner}: learning stage")]
        ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, frameon=False)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, path)


# ---------------------------------------------------------------------------- scenarios
@dataclass(frozen=True)
class ScenarioRef:
    """A scenario to profile: its id, type and split (parsed, not yet generated)."""

    id: str
    type: str
    split: str


def parse_scenario_id(sid: str) -> ScenarioRef:
    """Check a scenario id against the splits (``<split>/<type>/<NNN>``, or ``av2/<log>``);
    SahError naming how to list ids for an unknown one."""
    from sah_cli.scenario.splits import MINED, REAL, SPLITS

    sid = str(sid).strip()
    parts = sid.split("/")
    if len(parts) == 2 and parts[0] in REAL and parts[1]:
        return ScenarioRef(sid, "", parts[0])
    bad = f"unknown scenario '{sid}'; ids look like val14/<type>/000: {HOW_TO_FIND}"
    if len(parts) != 3:
        raise SahError(bad)
    split, stype, idx = parts
    if split in MINED:
        raise SahError(f"scenario '{sid}': {split} scenarios keep their pool ids ({split}-pool/<type>/<NNN>); "
                       f"{HOW_TO_FIND}")
    spec = SPLITS.get(split)
    if spec is None or stype not in spec.types or not idx.isdigit() or idx != f"{int(idx):03d}":
        raise SahError(bad)
    if spec.kind == "training":
        raise SahError(f"scenario '{sid}': {split} is a training log pool; profile a benchmark scenario "
                       f"({HOW_TO_FIND})")
    return ScenarioRef(sid, stype, split)


def scenario_file(ref: ScenarioRef, cache: Path) -> Path:
    """The cached scenario file of ``ref``, generating it (alone: the split's other scenarios are
    not made) when it is missing or stale."""
    from sah_cli.scenario.splits import SPLITS, SplitSpec, cache_file, ensure_split, real_split_rows

    if ref.split in ("av2",):
        rows, _errors = real_split_rows(ref.split, None, cache)
        if ref.id not in {r["id"] for r in rows}:
            raise SahError(f"unknown scenario '{ref.id}'; {HOW_TO_FIND.replace('val14 --per-type 1', 'av2')}")
        return cache_file(cache, ref.id)
    base = SPLITS[ref.split]
    k = int(ref.id.rsplit("/", 1)[1])
    spec = SplitSpec(base.name, (ref.type,), k + 1, base.seed_base, base.town, base.kind)
    ensure_split(spec, cache, workers=1)
    return cache_file(cache, ref.id)


# ---------------------------------------------------------------------------- running
@dataclass(frozen=True)
class TraceJob:
    """One planner on one scenario, with everything that changes its trace (plain values)."""

    planner: dict
    observation: dict
    controller: str
    scenario: ScenarioRef
    max_steps: int | None
    seed: int
    threads: int

    @property
    def name(self) -> str:
        return str(self.planner.get("name"))

    def key(self, digest: str) -> str:
        from sah_cli.experiments.runner import config_hash
        from sah_cli.sim.observations import AGENTS_VERSION

        weights = {}
        if isinstance(self.planner.get("model"), dict):
            from sah_cli.planners.diffusion.checkpoint import weights_key

            weights = weights_key(self.planner)
        return config_hash({"planner": self.planner, "observation": self.observation, "controller": self.controller,
                            "max_steps": self.max_steps, "seed": self.seed, "threads": self.threads,
                            "scenario": self.scenario.id, "digest": digest, "version": TRACE_VERSION,
                            "agents": AGENTS_VERSION, **weights})


def trace_path(out: Path, planner: str, scenario: str) -> Path:
    return out / TRACE_DIR / f"{planner}__{scenario.replace('/', '__')}.json"


def read_trace(path: Path, key: str) -> Trace | None:
    """The stored trace, or None when missing, unreadable or made by another configuration."""
    try:
        data = json.loads(path.read_text())
        if data.get("config_hash") != key:
            return None
        return Trace.from_json(data["trace"])
    except (OSError, ValueError, KeyError, TypeError, SahError):
        return None


def write_trace(path: Path, trace: Trace, key: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps({"config_hash": key, "trace": trace.to_json()}))
    os.replace(tmp, path)


def _work(rec: dict | None) -> str:
    if rec is None:
        return "plan"
    if rec.get("learning_step"):
        return "learning"
    return "rule" if rec.get("rule_step") else "reuse"


def run_trace(job: TraceJob, sc, on_frame: Callable[[int], None] | None = None) -> Trace:
    """Simulate ``sc`` (a loaded Scenario) with the job's planner in this process and return the trace."""
    from sah_cli.experiments.runner import benchmark_for, build_episode
    from sah_cli.metrics import evaluate
    from sah_cli.sim.loop import run_scenario

    facts = machine_facts()
    planner, _, observation, controller = build_episode(job.planner, job.observation, job.controller, sc)
    step = None if on_frame is None else (lambda k, *_: on_frame(k + 1))
    try:
        run, info = run_scenario(sc, planner, observation, controller, max_steps=job.max_steps, on_step=step)
    except SahError as exc:
        raise SahError(f"{job.name} on {sc.id}: {exc}") from None
    metrics = evaluate(sc, run, benchmark=benchmark_for(sc.type))
    records = info.frames if len(info.frames) == info.planner_calls else [None] * info.planner_calls
    labels = tuple(str((rec or {}).get("label") or mode or "") for rec, mode in zip(records, info.modes))
    return Trace(planner=job.name, scenario=sc.id, scenario_type=sc.type, dt=float(sc.dt),
                 wall_ms=np.asarray(info.planner_ms, dtype=np.float64), labels=labels,
                 work=tuple(_work(rec) for rec in records),
                 proposals=np.asarray([int((rec or {}).get("n_proposals") or 0) for rec in records], dtype=np.int64),
                 score=100.0 * float(metrics["score"]), facts=facts)


def write_profile(out: Path, traces: Sequence[Trace], facts: dict, activation: pd.DataFrame | None,
                  notes: Sequence[str] = ()) -> str:
    """Write ``profile.csv``, ``profile.md`` and ``profile.png``; return the Markdown."""
    from sah_cli.reports.tables import write_atomic

    frame = trace_frame(traces)
    summary = summary_table(traces)
    write_atomic(out / "profile.csv", lambda p: frame.to_csv(p, index=False, float_format="%.4f"))
    plot_profile(traces, out / "profile.png")
    paper = paper_markdown(summary, {t.scenario: t.scenario_type for t in traces})
    text = ["# Planning time per frame: PDM-Closed vs SAH-Drive", "",
            "Each planner call timed by the simulation loop (`perf_counter` around `compute_trajectory`); the "
            "planners ran one after the other in one process, so no other simulation of this run competed for the "
            "cores. `total s`: the sum over the frames; `x PDM`: the total against PDM-Closed's on the same "
            "scenario; `activation`: the share of frames whose trajectory came from the learning planner; "
            "`learning steps`: frames where SAH-Drive ran the diffusion model. Per-frame times in `profile.csv`, "
            "the plot in `profile.png`.", "", summary_markdown(summary)]
    learning = learning_markdown(traces)
    if learning:
        text += ["## Learning steps", "", "The calls that ran the diffusion model (with a rule step: SAH-Drive "
                 "scores both), the proposals the regulator asked for, and their part of the planning time:", "",
                 learning]
    if paper:
        text += ["## Against the paper", "",
                 "The paper's figures (Sec. 5.4, an i7-14700KF with an RTX 4080S GPU; its scenarios are nuPlan / "
                 "interPlan logs, ours are generated ones of the same type and length):", "", paper]
    text += ["## Machine", "", "What matters for these numbers: the cores the process may use and torch's thread "
             "count (the diffusion model's matrix products run on torch's intra-op threads; PDM-Closed is numpy "
             "on one core), and how busy the machine was.", "", machine_markdown(facts, traces)]
    text += ["## Learning-planner activation over whole splits", ""]
    if activation is None or activation.empty:
        text += ["No run folders given: add `profile.runs=[DIR,...]` (folders of `sah simulate ... "
                 "planner=sah_drive`, or a `sah ablate` folder) for a table per split.", ""]
    else:
        sources = dict(zip(activation["run"], activation["path"])) if "path" in activation.columns else {}
        text += ["From the given run folders' `results.csv` (`learning_activation`, per scenario the share of "
                 "frames on the learning planner): the mean over the finished scenarios of each type, in brackets "
                 "the scenarios with any learning frame.", "",
                 *[f"- {run}: `{path}`" for run, path in sources.items()], "", activation_markdown(activation)]
    if notes:
        text += ["## Notes", "", *[f"- {n}" for n in notes], ""]
    md = "\n".join(text).rstrip("\n") + "\n"
    write_atomic(out / "profile.md", lambda p: p.write_text(md))
    if activation is not None and not activation.empty:
        write_atomic(out / "activation.csv", lambda p: activation.to_csv(p, index=False, float_format="%.4f"))
    return md


def run_profile(jobs: Sequence[TraceJob], out: Path, cache: Path, *, resume: bool = True,
                activation: pd.DataFrame | None = None, notes: Sequence[str] = (), config_text: str | None = None,
                say: Callable[[str], None] = print, console=None) -> str:
    """Run (or reuse) every job's trace in order, then write the three files into ``out``.

    The scenarios are found (generated when missing) before ``out`` is made, so that an unknown
    one leaves nothing behind; ``config_text`` becomes ``out/config.yaml``. Interrupted, the
    finished traces stay under ``out/traces`` for the rerun. Returns the Markdown.
    """
    import torch
    from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn,
                               TimeRemainingColumn)

    from sah_cli.scenario.io import load_scenario, read_metadata

    threads = {j.threads for j in jobs}
    if len(threads) != 1:
        raise SahError("every profiled planner must run with the same thread count")
    before = torch.get_num_threads()
    torch.set_num_threads(threads.pop())
    try:
        facts = machine_facts()
        # a missing scenario is generated alone (seconds): no bar, so an unknown one prints its error only
        files = {ref.id: scenario_file(ref, cache) for ref in dict.fromkeys(j.scenario for j in jobs)}
        digests = {sid: str(read_metadata(p).get("digest")) for sid, p in files.items()}
        out.mkdir(parents=True, exist_ok=True)
        if config_text is not None:
            (out / "config.yaml").write_text(config_text)
        with Progress(TextColumn("[bold]profile[/] {task.description}"), BarColumn(), MofNCompleteColumn(),
                      TimeElapsedColumn(), TextColumn("left"), TimeRemainingColumn(), console=console,
                      refresh_per_second=2) as bar:
            traces: list[Trace] = []
            overall = bar.add_task("traces", total=len(jobs))
            for i, job in enumerate(jobs):
                key = job.key(digests[job.scenario.id])
                path = trace_path(out, job.name, job.scenario.id)
                old = read_trace(path, key) if resume else None
                if old is not None:
                    traces.append(old)
                    bar.update(overall, advance=1)
                    say(f"[bold]profile[/] {i + 1}/{len(jobs)} {job.name} on {job.scenario.id}: reused "
                        f"({old.wall_ms.sum() / 1e3:.2f} s over {old.frames} frames)")
                    continue
                sc = load_scenario(files[job.scenario.id])
                n = int(round(sc.duration_s / sc.dt))
                n = n if job.max_steps is None else min(n, int(job.max_steps))
                frames = bar.add_task(f"{job.name} on {job.scenario.id}", total=n)
                try:
                    trace = run_trace(job, sc, on_frame=lambda k, f=frames: bar.update(f, completed=k))
                except KeyboardInterrupt:
                    say(f"interrupted: {len(traces)} of {len(jobs)} traces kept in {out / TRACE_DIR} "
                        "(re-run with the same --out to finish)")
                    raise
                bar.update(frames, completed=trace.frames)
                bar.remove_task(frames)
                write_trace(path, trace, key)
                traces.append(trace)
                bar.update(overall, advance=1)
                say(f"[bold]profile[/] {i + 1}/{len(jobs)} {job.name} on {job.scenario.id}: "
                    f"{trace.wall_ms.sum() / 1e3:.2f} s over {trace.frames} frames, slowest "
                    f"{trace.wall_ms.max():.0f} ms")
    finally:
        torch.set_num_threads(before)
    return write_profile(out, traces, facts, activation, notes)
