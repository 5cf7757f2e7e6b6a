"""``sah train``: train the diffusion proposal model on a log pool; ``--dry-run`` only sizes it."""

from __future__ import annotations

import time
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from sah_cli.types import SahError


def run_train(cfg: DictConfig) -> int:
    from rich.console import Console

    from sah_cli.planners.diffusion import dataset as ds
    from sah_cli.planners.diffusion.model import DiffusionProposalModel, count_parameters
    from sah_cli.planners.diffusion.train import parse_settings, prepare_data, train

    plain = OmegaConf.to_container(cfg, resolve=True)
    s = parse_settings(plain)
    err = Console(stderr=True)
    cache = Path(cfg.cache_dir) if cfg.cache_dir else None
    if cfg.dry_run:
        params = count_parameters(DiffusionProposalModel(s.model_config))
        data = prepare_data(s, cache, cfg.workers, err)
        print(f"parameters: {params}")
        print(f"dataset: {data.name} (pools {', '.join(data.pools)}; {ds.DATASET_VERSION})")
        print(f"train_windows: {len(data.train)} ({data.train.num_logs} logs)")
        print(f"val_windows: {len(data.val)} ({data.val.num_logs} logs)")
        return 0
    out = Path(cfg.out) if cfg.out else Path("outputs/train") / time.strftime("%Y%m%d-%H%M%S")
    if out.exists() and not out.is_dir():
        raise SahError(f"--out {out} is a file, not a folder")
    data = prepare_data(s, cache, cfg.workers, err)
    err.print(f"{s.model_name} on {data.name}: {len(data.train)} training / {len(data.val)} validation windows "
              f"-> {out}")
    metrics = train(s, out, data, console=err)
    acc = metrics.get("acceptance", {})
    err.print(f"best epoch {metrics['best_epoch']}: minADE {metrics['min_ade']:.3f} m vs cv_ADE "
              f"{metrics['cv_ade']:.3f} m; lateral>2m samples {metrics['lateral_frac_samples']:.3f} / data "
              f"{metrics['lateral_frac_data']:.3f}; acceptance {acc}; {metrics['wall_time_s']:.0f} s"
              if metrics.get("min_ade") is not None else "no epoch trained")
    if (out / "best.pt").exists():
        print(out / "best.pt")
    return 0
