"""``gate``: test support for interruption tests - a planner that holds chosen scenarios at a gate.

An interrupt test must know that the run is still working when its signal lands; a race against
the clock ("the scenarios are probably not done yet") fails on a fast or a loaded machine. This
planner wraps another one (``inner``: its name; every other key of the config is the inner
planner's) and, at the first call of a scenario
that is not listed in ``free``, writes ``<gate_dir>/<scenario id>.held`` and waits until the file
``<gate_dir>/open`` exists. The test waits for the ``.held`` markers (so it knows which workers
are inside a scenario), then signals; to let a run finish it creates ``open`` first. Once past the
gate the inner planner's results are unchanged, so a gated run scores exactly as the inner one.

It is not listed among the planners a user picks; it is composed over the planner it wraps:
``planner=idm planner.name=gate +planner.inner=idm +planner.gate_dir=DIR '+planner.free=[ID,...]'``.
"""

from __future__ import annotations

import time
from pathlib import Path

from sah_cli.sim.types import PlannerInitialization, PlannerInput, Trajectory
from sah_cli.types import SahError

#: The gate gives up after this long, so that a forgotten test process cannot run forever.
MAX_WAIT_S = 900.0
POLL_S = 0.02


class GatePlanner:
    """Holds a scenario at its first call until ``gate_dir/open`` exists (module docstring)."""

    def __init__(self, inner, scenario_id: str, gate_dir: Path, held: bool) -> None:
        self.inner = inner
        self.name = getattr(inner, "name", "gate")
        self.scenario_id = scenario_id
        self.gate_dir = Path(gate_dir)
        self._must_wait = held

    def initialize(self, init: PlannerInitialization) -> None:
        self.inner.initialize(init)

    def compute_trajectory(self, inp: PlannerInput) -> Trajectory:
        if self._must_wait:
            self._must_wait = False
            marker = self.gate_dir / f"{self.scenario_id.replace('/', '__')}.held"
            marker.write_text(str(inp.iteration))
            start = time.monotonic()
            while not (self.gate_dir / "open").exists():
                if time.monotonic() - start > MAX_WAIT_S:
                    raise SahError(f"gate planner: {self.gate_dir / 'open'} did not appear in {MAX_WAIT_S:.0f} s")
                time.sleep(POLL_S)
        return self.inner.compute_trajectory(inp)


GATE_KEYS = ("name", "inner", "gate_dir", "free")


def inner_config(cfg: dict) -> dict:
    """The wrapped planner's config: every key but the gate's, named ``inner``.

    Raises:
        SahError: no usable ``inner`` name or ``gate_dir``.
    """
    inner = cfg.get("inner")
    if not isinstance(inner, str) or inner in ("", "gate"):
        raise SahError(f"planner gate: 'inner' must name another planner (e.g. idm), got {inner!r}")
    if not cfg.get("gate_dir") or not Path(cfg["gate_dir"]).is_dir():
        raise SahError(f"planner gate: gate_dir {cfg.get('gate_dir')!r} is not an existing folder")
    return {**{k: v for k, v in cfg.items() if k not in GATE_KEYS}, "name": inner}
