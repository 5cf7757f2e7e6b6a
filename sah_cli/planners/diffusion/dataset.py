"""Training windows for the diffusion proposal model, cut from the expert log pools.

A window is one "now" row of an expert ego log with 2 s of history before it and 8 s of future
after it. Logs are 2 s + 15 s at 0.1 s (171 rows), so "now" runs over rows 20 .. 90 at a 0.1 s
stride: 71 windows per log (mini: 224 logs, 15,904 windows).

Per window (all in the current ego frame, rear axle, SI units):

* ``hist_states`` ``[5, 7]``: x, y, yaw of the history frames at -2.0 .. 0 s (``features``
  spacing) and their *body-frame* vx, vy, ax, ay. The model features are
  ``features.frame_features(hist_states)``, the same function the planner path uses.
* ``future`` ``[16, 3]``: logged poses (x, y, yaw) at 0.5 .. 8.0 s.

Datasets (``dataset=``): ``mini``; ``mini_singapore`` (mini + singapore); ``mini_singapore_boston``.
Validation holds out whole logs: log ``i`` of each pool (pool order) is a validation log iff
``i % val_every == val_every - 1`` (every 10th log), so no window of a validation log is trained on.

Windows are cached per pool as ``<cache>/windows/<pool>__<generator>__<dataset version>.pt``,
keyed by the pool's scenario digests; a stale or unreadable cache file is rebuilt.

Augmentation (SAH's ``DumbAugmentorMA``, ``reference/sah_drive_facts.md`` §2.7): with p = 0.5 a
uniform offset (x in [0, 2] m, y in [-2, 2] m, yaw in [-0.25, 0.25] rad) is ramped in over the
history (0 at -2 s, full at now) and out over the future (full at now, 0 at 8 s), then everything
is re-centred on the perturbed current pose; body-frame velocities and accelerations are kept.
Windows whose ego barely moves (last history step < 1e-4 m) or whose logged endpoint is within
5 m are never augmented.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from sah_cli.planners.diffusion.features import (
    FUTURE_POSES,
    FUTURE_ROWS,
    FUTURE_STRIDE,
    HISTORY_FEATURES,
    HISTORY_FRAMES,
    HISTORY_ROWS,
    STATE_COLUMNS,
    history_rows,
)
from sah_cli.types import SahError

#: Version of the window format and cutting rules; a cache of another version is rebuilt.
DATASET_VERSION = "win-1"
#: The datasets and the pools each one concatenates (paper Table 5: mini, + Singapore, + Boston).
DATASETS: dict[str, tuple[str, ...]] = {
    "mini": ("mini",),
    "mini_singapore": ("mini", "singapore"),
    "mini_singapore_boston": ("mini", "singapore", "boston"),
}
#: Every n-th log of each pool is held out for validation.
VAL_EVERY = 10
#: Stride between window "now" rows [log rows].
WINDOW_STRIDE = 1
#: The SAH augmentation: probability and the upper bounds of the offset (x in [0, X], y in [-Y, Y],
#: yaw in [-YAW, YAW]).
AUG_P = 0.5
AUG_MAX_OFFSET = (2.0, 2.0, 0.25)
#: Windows are not augmented when the last history step is shorter than this [m] ...
AUG_MIN_STEP_M = 1e-4
#: ... or when the logged endpoint is closer than this to the current pose [m].
AUG_MIN_END_M = 5.0


def _wrap(a: torch.Tensor) -> torch.Tensor:
    return torch.remainder(a + torch.pi, 2.0 * torch.pi) - torch.pi


@dataclass
class WindowSet:
    """Windows of a list of logs, as tensors (float64).

    Attributes:
        hist_states: ``[N, 5, 7]`` history frames (local pose + body-frame vx, vy, ax, ay).
        future: ``[N, 16, 3]`` logged future poses in the current ego frame.
        log_index: ``[N]`` index into ``log_ids`` of each window's log.
        now_row: ``[N]`` row of "now" in its log.
        log_ids: scenario ids of the logs.
    """

    hist_states: torch.Tensor
    future: torch.Tensor
    log_index: torch.Tensor
    now_row: torch.Tensor
    log_ids: list[str]

    def __len__(self) -> int:
        return int(self.hist_states.shape[0])

    @property
    def num_logs(self) -> int:
        return len(self.log_ids)

    def select_logs(self, keep: Sequence[int]) -> WindowSet:
        """The windows of the logs with the given indices (renumbered in that order)."""
        keep = list(keep)
        remap = torch.full((max(self.num_logs, 1),), -1, dtype=torch.long)
        remap[torch.tensor(keep, dtype=torch.long)] = torch.arange(len(keep))
        mask = remap[self.log_index] >= 0 if len(self) else torch.zeros(0, dtype=torch.bool)
        return WindowSet(self.hist_states[mask], self.future[mask], remap[self.log_index[mask]],
                         self.now_row[mask], [self.log_ids[i] for i in keep])

    def subset(self, idx: torch.Tensor) -> WindowSet:
        """Windows at ``idx`` (log list unchanged)."""
        return WindowSet(self.hist_states[idx], self.future[idx], self.log_index[idx], self.now_row[idx],
                         list(self.log_ids))

    @staticmethod
    def concat(parts: Iterable[WindowSet]) -> WindowSet:
        parts = list(parts)
        if not parts:
            return WindowSet.empty()
        offsets = np.cumsum([0] + [p.num_logs for p in parts[:-1]])
        return WindowSet(torch.cat([p.hist_states for p in parts]), torch.cat([p.future for p in parts]),
                         torch.cat([p.log_index + int(o) for p, o in zip(parts, offsets)]),
                         torch.cat([p.now_row for p in parts]), [i for p in parts for i in p.log_ids])

    @staticmethod
    def empty() -> WindowSet:
        return WindowSet(torch.zeros(0, HISTORY_FRAMES, HISTORY_FEATURES, dtype=torch.float64),
                         torch.zeros(0, FUTURE_POSES, 3, dtype=torch.float64), torch.zeros(0, dtype=torch.long),
                         torch.zeros(0, dtype=torch.long), [])

    def to_payload(self) -> dict:
        return {"hist_states": self.hist_states, "future": self.future, "log_index": self.log_index,
                "now_row": self.now_row, "log_ids": list(self.log_ids)}

    @staticmethod
    def from_payload(d: dict) -> WindowSet:
        ws = WindowSet(d["hist_states"], d["future"], d["log_index"], d["now_row"], list(d["log_ids"]))
        if ws.hist_states.shape[1:] != (HISTORY_FRAMES, HISTORY_FEATURES) or ws.future.shape[1:] != (FUTURE_POSES, 3):
            raise ValueError("window tensors have the wrong shapes")
        if not (len(ws.future) == len(ws.log_index) == len(ws.now_row) == len(ws)):
            raise ValueError("window tensors have different lengths")
        return ws


def cut_windows(ego: np.ndarray, stride: int = WINDOW_STRIDE) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """All windows of one ego log ``[T, S]`` (0.1 s rows, ``StateIdx`` columns).

    Returns:
        ``hist_states [W, 5, 7]``, ``future [W, 16, 3]`` (both in the frame of each window's
        current pose) and ``now_rows [W]`` for "now" = HISTORY_ROWS - 1 .. T - 1 - FUTURE_ROWS.
    """
    ego = np.asarray(ego, dtype=np.float64)
    now = np.arange(HISTORY_ROWS - 1, ego.shape[0] - FUTURE_ROWS, stride)
    if len(now) == 0:
        return (np.zeros((0, HISTORY_FRAMES, HISTORY_FEATURES)), np.zeros((0, FUTURE_POSES, 3)),
                np.zeros(0, dtype=np.int64))
    cols = [int(c) for c in STATE_COLUMNS]
    # Shape: (W, 21, 7) -> (W, 5, 7): the same row choice as the planner path.
    hist = history_rows(np.stack([ego[n - HISTORY_ROWS + 1: n + 1][:, cols] for n in now]))
    fut = np.stack([ego[n + FUTURE_STRIDE: n + FUTURE_ROWS + 1: FUTURE_STRIDE, :3] for n in now])
    origin = ego[now, :3]
    hist_local = hist.copy()
    hist_local[..., :3] = _to_local_np(hist[..., :3], origin)
    return hist_local, _to_local_np(fut, origin), now.astype(np.int64)


def _to_local_np(poses: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Poses ``[W, K, 3]`` in the frames ``origin`` ``[W, 3]``, heading wrapped."""
    c, s = np.cos(origin[:, 2])[:, None], np.sin(origin[:, 2])[:, None]
    dx, dy = poses[..., 0] - origin[:, None, 0], poses[..., 1] - origin[:, None, 1]
    yaw = (poses[..., 2] - origin[:, None, 2] + np.pi) % (2.0 * np.pi) - np.pi
    return np.stack([c * dx + s * dy, -s * dx + c * dy, yaw], axis=-1)


def windows_from_logs(logs: Iterable, stride: int = WINDOW_STRIDE) -> WindowSet:
    """Windows of scenario-like logs: objects with ``.ego`` ``[T, S]`` and ``.id`` (or bare arrays)."""
    hs, fs, li, nr, ids = [], [], [], [], []
    for k, log in enumerate(logs):
        ego = log.ego if hasattr(log, "ego") else np.asarray(log)
        h, f, n = cut_windows(ego, stride)
        hs.append(h)
        fs.append(f)
        nr.append(n)
        li.append(np.full(len(n), k, dtype=np.int64))
        ids.append(str(getattr(log, "id", f"log{k}")))
    if not ids:
        return WindowSet.empty()
    return WindowSet(torch.from_numpy(np.concatenate(hs)), torch.from_numpy(np.concatenate(fs)),
                     torch.from_numpy(np.concatenate(li)), torch.from_numpy(np.concatenate(nr)), ids)


def split_by_log(ws: WindowSet, val_every: int = VAL_EVERY) -> tuple[WindowSet, WindowSet]:
    """(train, validation): log i goes to validation iff ``i % val_every == val_every - 1``."""
    if val_every < 2:
        raise SahError(f"dataset.val_every must be >= 2, got {val_every}")
    val = [i for i in range(ws.num_logs) if i % val_every == val_every - 1]
    train = [i for i in range(ws.num_logs) if i % val_every != val_every - 1]
    return ws.select_logs(train), ws.select_logs(val)


# --- the pools on disk ---------------------------------------------------------------------------

@dataclass
class Dataset:
    """A dataset ready for training: train / validation windows and where they came from."""

    name: str
    pools: tuple[str, ...]
    train: WindowSet
    val: WindowSet
    version: str
    generator_version: str
    digest: str

    def info(self) -> dict:
        return {"name": self.name, "pools": list(self.pools), "version": self.version,
                "generator_version": self.generator_version, "digest": self.digest,
                "train_logs": self.train.num_logs, "val_logs": self.val.num_logs,
                "train_windows": len(self.train), "val_windows": len(self.val)}


def dataset_pools(name: str) -> tuple[str, ...]:
    if name not in DATASETS:
        raise SahError(f"unknown dataset '{name}'; valid: {', '.join(DATASETS)}")
    return DATASETS[name]


def window_cache_file(cache: Path, pool: str, per_type: int | None) -> Path:
    from sah_cli.scenario.recipes import GENERATOR_VERSION

    size = "" if per_type is None else f"-{int(per_type)}"
    return cache / "windows" / f"{pool}{size}__{GENERATOR_VERSION}__{DATASET_VERSION}.pt"


def _rows_digest(rows: list[dict]) -> str:
    h = hashlib.sha1()
    for r in rows:
        h.update(f"{r['id']}:{r['digest']};".encode())
    return h.hexdigest()[:16]


def pool_windows(pool: str, cache_dir: Path | None = None, per_type: int | None = None,
                 workers: int | None = None, progress: Callable[[str, int, int], None] | None = None,
                 rebuild: bool = False) -> tuple[WindowSet, str]:
    """All windows of a training pool (generating its logs first if needed), cached on disk.

    Returns:
        (windows in pool order, digest of the pool's scenarios).
    """
    from sah_cli.scenario.io import load_scenario
    from sah_cli.scenario.recipes import GENERATOR_VERSION
    from sah_cli.scenario.splits import cache_file, default_cache_dir, ensure_split, split_spec

    cache = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    spec = split_spec(pool, per_type=per_type)
    if spec.kind != "training":
        raise SahError(f"'{pool}' is a benchmark split, not a training pool")
    rows = ensure_split(spec, cache, workers=workers,
                        progress=(lambda d, t: progress(f"generating {pool}", d, t)) if progress else None)
    digest = _rows_digest(rows)
    path = window_cache_file(cache, pool, per_type)
    if path.exists() and not rebuild:
        try:
            payload = torch.load(path, weights_only=True)
            if (payload.get("dataset_version") == DATASET_VERSION and payload.get("digest") == digest
                    and payload.get("generator_version") == GENERATOR_VERSION):
                return WindowSet.from_payload(payload["windows"]), digest
        except Exception:  # noqa: BLE001 - any unreadable cache is rebuilt below
            pass

    def logs():
        for k, r in enumerate(rows):
            if progress:
                progress(f"cutting {pool} windows", k, len(rows))
            yield load_scenario(cache_file(cache, r["id"]))

    ws = windows_from_logs(logs())
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".tmp{os.getpid()}")
    torch.save({"dataset_version": DATASET_VERSION, "generator_version": GENERATOR_VERSION, "digest": digest,
                "pool": pool, "windows": ws.to_payload()}, tmp)
    os.replace(tmp, path)
    for old in path.parent.glob(f"{path.name.split('__')[0]}__*.pt"):
        if old != path:  # windows of an older generator / dataset version of this pool
            old.unlink(missing_ok=True)
    return ws, digest


def load_dataset(name: str, cache_dir: Path | None = None, per_type: int | None = None,
                 val_every: int = VAL_EVERY, workers: int | None = None,
                 progress: Callable[[str, int, int], None] | None = None) -> Dataset:
    """Train / validation windows of a named dataset (each pool split by log, then concatenated)."""
    from sah_cli.scenario.recipes import GENERATOR_VERSION

    pools = dataset_pools(name)
    trains, vals, digests = [], [], []
    for pool in pools:
        ws, digest = pool_windows(pool, cache_dir, per_type, workers, progress)
        tr, va = split_by_log(ws, val_every)
        trains.append(tr)
        vals.append(va)
        digests.append(digest)
    digest = hashlib.sha1(";".join(digests).encode()).hexdigest()[:16]
    return Dataset(name, pools, WindowSet.concat(trains), WindowSet.concat(vals), DATASET_VERSION,
                   GENERATOR_VERSION, digest)


# --- augmentation ----------------------------------------------------------------------------------

def augment(hist_states: torch.Tensor, future: torch.Tensor, generator: torch.Generator | None = None,
            p: float = AUG_P, max_offset: Sequence[float] = AUG_MAX_OFFSET
            ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The SAH ramped pose-offset augmentation of a batch (see the module docstring).

    Args:
        hist_states: ``[B, 5, 7]`` windows' history frames (current frame = the origin).
        future: ``[B, 16, 3]`` logged future poses.
        generator: source of randomness (CPU).
    Returns:
        (hist_states', future', offset ``[B, 3]``): the perturbed windows re-centred on the perturbed
        current pose (again the origin), and the offset applied (zeros where not augmented), which
        is the perturbed current pose in the original frame.
    """
    b = hist_states.shape[0]
    dtype = hist_states.dtype
    u = torch.rand(b, 4, generator=generator, dtype=torch.float64).to(dtype)
    lo = torch.tensor([0.0, -max_offset[1], -max_offset[2]], dtype=dtype)
    hi = torch.tensor([max_offset[0], max_offset[1], max_offset[2]], dtype=dtype)
    offset = lo + (hi - lo) * u[:, 1:]
    step = (hist_states[:, -1, :2] - hist_states[:, -2, :2]).norm(dim=-1)
    end = future[:, -1, :2].norm(dim=-1)
    apply = (u[:, 0] < p) & (step >= AUG_MIN_STEP_M) & (end >= AUG_MIN_END_M)
    offset = offset * apply[:, None].to(dtype)
    # Ramps: history 0 -> 1 (oldest -> now), future 1 -> 0 (now -> 8 s), linear in time.
    w_hist = torch.linspace(0.0, 1.0, hist_states.shape[1], dtype=dtype)
    w_fut = 1.0 - torch.arange(1, future.shape[1] + 1, dtype=dtype) / future.shape[1]
    h = hist_states.clone()
    h[..., :3] = _recentre(h[..., :3] + w_hist[None, :, None] * offset[:, None], offset)
    f = _recentre(future + w_fut[None, :, None] * offset[:, None], offset)
    return h, f, offset


def _recentre(poses: torch.Tensor, origin: torch.Tensor) -> torch.Tensor:
    """Poses ``[B, K, 3]`` in the frames ``origin`` ``[B, 3]`` (heading wrapped)."""
    c, s = torch.cos(origin[:, 2])[:, None], torch.sin(origin[:, 2])[:, None]
    dx, dy = poses[..., 0] - origin[:, None, 0], poses[..., 1] - origin[:, None, 1]
    return torch.stack([c * dx + s * dy, -s * dx + c * dy, _wrap(poses[..., 2] - origin[:, None, 2])], dim=-1)
