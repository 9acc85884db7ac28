"""The belt-speed estimator: what the action expert reads beyond the paper's o_t (phaseplan.SpeedEstimator).

One frame o_t shows where the packages are, not how fast the belt carries them, and when the hand must
close depends on that speed. The expert therefore reads one more input, the belt speed s (a prefix token
and a term per action token, PhasePlanModel.expert_prefix). In training s is the speed measured from the
dataset's package boxes (data.belt_speed), as the phase labels are; in the closed loop nothing measures
it, so this stage fits a small CNN to it from the head views at t and t - history, E and the policy
untouched. Stage 2 carries the fitted estimator, frozen, and the closed loop reads s_hat from the views.

Usage:
    python speed.py [--preset tiny|default|paper] [--steps N] [--device auto|cpu|cuda] [--resume] [--overwrite]

Writes <runs>/<preset>/speed/ (config.json, weights.pt = the estimator, metrics.jsonl, summary.json with
the validation R^2 and error); train_actions.py reads it, and runs this stage first where it is missing.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

import data
import phaseplan as pp
import trainer
from trainer import StageConfig, StageError, cli, run_root


@dataclass
class SpeedConfig(StageConfig):
    """The belt-speed estimator alone, on the task's training split: squared error against the boxes' speed."""


PRESETS = {
    "tiny": dict(steps=8, batch_size=8, warmup=2, log_every=2, eval_every=4, ckpt_every=4),
    "default": dict(steps=2000, batch_size=64, lr=1e-3, warmup=100, eval_every=500, ckpt_every=500),
    "paper": dict(steps=6000, batch_size=64, lr=3e-4, warmup=500, log_every=100, eval_every=1000, ckpt_every=2000),
}

# ModelConfig fields the estimator's shape and its targets depend on: a stage-2 run must share them
SPEED_MODEL_FIELDS = ("image_size", "cnn_channels", "history", "speed_mean", "speed_std")


def speed_folder(cfg):
    return run_root(cfg) / "speed"


class SpeedWindows:
    """The frames of a split at least `history` into their episode (before, the earlier view is the first
    frame's) as trainer.train's windows: head views at t and t - history, the episode's belt speed."""

    cache = None  # batches are made from the images

    def __init__(self, D, part, mcfg):
        index = data.window_index(D.demos, D.split[part], mcfg.H)[:, :2]  # (N, 2) episode, frame
        self.index, self.demos, self.k = index[index[:, 1] >= mcfg.history], D.demos, mcfg.history

    def __len__(self):
        return len(self.index)

    def batch(self, idx):
        rows, key = self.index[np.asarray(idx, np.int64)], self.demos.image_keys[0]
        views = lambda dt: np.stack([self.demos.episodes[i].images[key][t - dt] for i, t in rows])  # noqa: E731
        image = lambda x: torch.from_numpy(x).permute(0, 3, 1, 2).float() / 127.5 - 1.0  # noqa: E731
        speed = torch.tensor([self.demos.speed[i] for i in rows[:, 0]], dtype=torch.float32)
        return {"head": image(views(0)), "head_past": image(views(self.k)), "speed": speed}  # (B, 3, S, S), (B,)

    chunks = trainer.Windows.chunks  # every window once, in order (validation)


@torch.no_grad()
def speed_error(model, windows, device):
    """On the validation frames: R^2 of s_hat against the boxes' speed, and the error's root mean square,
    normalized (val_rmse, as speed_noise) and in widths per second."""
    cfg, s_hat, s = model.cfg, [], []
    for batch in windows.chunks(device):
        s_hat.append(model.speed_est(batch["head"], batch["head_past"]).cpu())
        s.append(((batch["speed"] - cfg.speed_mean) / cfg.speed_std).cpu())
    s_hat, s = torch.cat(s_hat), torch.cat(s)
    mse = float(((s_hat - s) ** 2).mean())
    var = float(s.var(unbiased=False))  # 0 where every validation episode has one speed: no R^2
    out = {"val_rmse": mse**0.5, "val_rmse_widths_per_s": mse**0.5 * cfg.speed_std}
    return out | ({"val_r2": 1 - mse / var} if var > 1e-9 else {})


def fit_speed(cfg: SpeedConfig) -> dict:
    """Fit (or reuse) the estimator of speed_folder(cfg); returns its summary."""
    # 1. device, dataset, split, normalizer
    d = trainer.setup_device(cfg.device)
    D = trainer.prepare_data(cfg, d)
    mcfg = trainer.model_config(cfg, D)
    train_w, val_w = SpeedWindows(D, "train", mcfg), SpeedWindows(D, "val", mcfg)
    for part, w in (("training", train_w), ("validation", val_w)):
        if not len(w):  # every episode of the split ends before the earlier view exists
            why = f"no episode of the {part} split is longer than history = {mcfg.history} frames"
            raise StageError(f"{D.root}: {why}, the earlier head view the speed estimator reads")
    run = trainer.Run(speed_folder(cfg), trainer.config_record("speed", cfg, mcfg, D), d, cfg.resume, cfg.overwrite)
    if run.finished:
        return run.reuse("speed estimator")
    # 2. the estimator, initialised from the seed (the rest of the model is not trained or saved)
    torch.manual_seed(cfg.seed)
    model = pp.PhasePlanModel(mcfg).to(d.device)
    n_params = sum(p.numel() for p in model.speed_est.parameters())
    d.say(f"speed estimator: {len(train_w)} windows, {cfg.steps} steps, {n_params:,} parameters, {d.device}")
    # 3. (s_hat(I_head,t, I_head,t-k) - s)^2, s the boxes' belt speed normalized
    evaluate = lambda m: speed_error(m, val_w, d.device)  # noqa: E731
    result = trainer.train(run, model, pp.SPEED_STAGE, train_w, cfg, d, evaluate, desc="speed")
    summary = {"stage": "speed", "steps": cfg.steps, **result, "train_windows": len(train_w)}
    run.finish(model.part_state_dict(pp.SPEED_PARTS), summary)
    if d.main:  # rank 0 evaluated
        v = result["val"]
        r2 = f"R^2 {v['val_r2']:.3f}, " if "val_r2" in v else ""
        fit = f"validation {r2}error {v['val_rmse']:.3f} (normalized)"
        d.say(f"speed estimator: {fit}; wrote {run.folder}")
    return summary


def main(argv=None):
    return fit_speed(trainer.parse_config(SpeedConfig, PRESETS, argv, __doc__.split("\n\n")[0]))


if __name__ == "__main__":
    cli(main)
