"""`softnerf train`."""

from __future__ import annotations

from pathlib import Path
from typing import Literal


def train(
    data: Path,
    out: Path,
    preset: Literal["paper", "fast", "tiny"] = "fast",
    method: Literal["softnerf", "trbst"] = "softnerf",
    iters: int | None = None,
    device: str = "auto",
    error_guide: bool = True,
    resume: bool = False,
    eikonal: Literal["analytic", "finite_difference"] | None = None,
    seed: int = 0,
    threads: int = 0,
    color_loss_in_mask_only: bool = False,
    hash_backend: Literal["torch", "tcnn"] = "torch",
    progress: bool = True,
) -> None:
    """Train a self-model on a dataset written by `softnerf simulate` or `softnerf import-video`.

    Args:
        data: dataset folder (transforms.json, images/, masks/).
        out: run folder: config.json, log.csv, checkpoints/last.pt, model.pt, summary.json.
        preset: paper (the paper's numbers, for a GPU), fast (about 30 min on a 2-core CPU), tiny (tests).
        method: softnerf (kinematic-aware SDF hash grid) or trbst (the baseline).
        iters: number of iterations (default: the preset's).
        device: auto (CUDA when available), cpu or cuda.
        error_guide: error-guided adaptive pixel sampling; --no-error-guide is the paper's ablation.
        resume: continue the run in --out from its last checkpoint (same options required).
        eikonal: Eikonal gradients: analytic double-backward or finite differences (default: the preset's).
        seed: seed of the initialisation and the data order.
        threads: CPU threads (0 = all cores; on a busy machine 1 is much faster).
        color_loss_in_mask_only: colour loss only inside the masks (real data with a textured background).
        hash_backend: torch (pure PyTorch, CPU or CUDA) or tcnn (tinycudann, CUDA only, if installed; a
            tcnn-trained model loads only where tinycudann does).
        progress: show a progress bar.
    """
    from softnerf.config import preset as make_preset
    from softnerf.train.trainer import train_run

    cfg = make_preset(preset)
    cfg.method = method
    if iters is not None:
        cfg.train.iters = iters
    cfg.train.error_guide = error_guide
    if eikonal is not None:
        cfg.train.eikonal = eikonal
    cfg.train.seed = seed
    cfg.train.threads = threads
    cfg.train.color_loss_in_mask_only = color_loss_in_mask_only
    cfg.field.hash_grid.backend = hash_backend
    model = train_run(data, out, cfg, device=device, resume=resume, progress=progress)
    err = model.meta.get("train_error", {})
    print(
        f"trained {model.method} for {model.meta.get('iterations')} iterations in "
        f"{model.meta.get('train_seconds', 0):.0f} s; mask MSE on training views (1/N res): "
        f"{err.get('mask_mse_down', float('nan')):.4f}; model: {Path(out) / 'model.pt'}"
    )
