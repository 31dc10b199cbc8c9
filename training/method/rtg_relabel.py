"""Which returns-to-go plan search runs on, for delayed or sparse rewards (paper §4.4; docs/design.md,
"Sparse and delayed rewards"): the return-decomposition critic's (``rtg_source="critic"``) or G spread
evenly (``"uniform"``). Part of the plan-coding stage (training/method/trainer.py), on stage 1's seed.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from training.config import TrainConfig
from training.data.dataset import OfflineDataset
from training.data.loading import load_dataset
from training.method.loop import Logger
from training.method.sequence_data import PreparedData


def _base_dataset_rtg(cfg: TrainConfig, ds: OfflineDataset) -> np.ndarray | None:
    """The dense RTG of a delayed dataset's base, when that file is at hand (for diagnostics only)."""
    base = ds.metadata.get("base_dataset_id")
    if not base:
        return None
    try:
        dense = load_dataset(str(base), cfg.data_dir)
    except Exception:  # not generated here: no diagnostic, nothing else depends on it
        return None
    if dense.n_steps != ds.n_steps or not np.array_equal(dense.observations, ds.observations):
        return None
    return dense.returns_to_go()


def load_critic(cfg: TrainConfig, run_dir: Path, obs_dim: int, act_dim: int,
                device: torch.device | str | None = None):
    """The run's trained critic (``critic.pt``), in eval mode; None when it has none or its training
    stopped part way (the checkpoint says ``done``; one from before the critic's checkpoints is a
    finished critic's weights alone)."""
    from training.method.models.return_critic import CriticConfig, ReturnDecompositionDT

    path = Path(run_dir) / "critic.pt"
    if not path.is_file():
        return None
    ck = torch.load(path, weights_only=False, map_location=device or "cpu")
    if not ck.get("done", True):
        return None
    model = ReturnDecompositionDT(obs_dim, act_dim, CriticConfig.from_train_config(cfg)).to(device or "cpu")
    model.load_state_dict(ck["model"])
    return model.eval()


def relabel_rtg(cfg: TrainConfig, ds: OfflineDataset, data: PreparedData, run_dir: Path,
                log: Logger, device: torch.device | None = None) -> tuple[np.ndarray, dict[str, Any], Any]:
    """RTG for plan search from the critic (or the uniform spread), how close it is to the truth, and
    the critic (None for ``"uniform"``)."""
    from training.method.models.return_critic import CriticConfig, predict_rtg, train_critic, uniform_rtg

    starts, ends = ds.episode_bounds()
    returns = ds.episode_returns()
    model = None
    if cfg.rtg_source == "uniform":
        out = uniform_rtg(starts, ends, returns)
    else:
        path = run_dir / "critic.pt"
        model = load_critic(cfg, run_dir, ds.obs_dim, ds.act_dim, device)
        if model is not None:
            log.line(f"[critic] loaded {path}")
        else:
            # the critic is part of stage 1 (plan search runs on its RTG): it takes stage 1's seed
            s1 = cfg.seed if cfg.stage1_seed < 0 else cfg.stage1_seed
            model = train_critic(data.states, data.actions, starts, ends, returns, cfg.rtg_scale,
                                 CriticConfig.from_train_config(cfg), s1, log=log, log_every=cfg.log_every,
                                 device=device, bf16=cfg.critic_bf16(bool(cfg.bf16)), ckpt_path=path,
                                 checkpoint_every=cfg.checkpoint_every).eval()
        out = predict_rtg(model, data.states, data.actions, starts, ends, returns, cfg.rtg_scale)
    diag: dict[str, Any] = {"rtg_source": cfg.rtg_source}
    truth = _base_dataset_rtg(cfg, ds)
    if truth is not None:
        flat = np.repeat(returns, ends - starts)  # what the delayed data itself says: G everywhere
        for name, est in (("relabelled", out), ("uniform", uniform_rtg(starts, ends, returns)), ("delayed", flat)):
            err = est - truth
            diag[f"rtg_rmse_{name}"] = float(np.sqrt(np.mean(err**2)))
            diag[f"rtg_corr_{name}"] = float(np.corrcoef(est, truth)[0, 1]) if np.std(est) > 0 else 0.0
        log.line("[critic] RTG vs the dense truth: RMSE relabelled {rtg_rmse_relabelled:.1f}, uniform "
                 "{rtg_rmse_uniform:.1f}, delayed {rtg_rmse_delayed:.1f}; corr {rtg_corr_relabelled:.3f} / "
                 "{rtg_corr_uniform:.3f}".format(**diag))
    return out, diag, model
