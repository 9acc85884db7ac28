"""Stage 1: the ordered future-phase planner on the frozen base policy (paper Sec. 2.2, 2.4).

H learnable phase queries u_1..u_H read the observation tokens X_t = E(o_t) of the frozen
base policy and predict the phase of each future action position (Eq. 3); the planner is
trained with the per-position phase loss L_phase (Eq. 4) while E and the action expert stay
fixed. Since E does not change, X_t is computed once for every window and the planner trains
from that cache (--no-cache runs E every step).

Usage:
    python train_planner.py [--preset tiny|default|paper] [--queries independent|interactive]
        [--inputs full|state_language] [--method phaseplan|histogram_film] [--base PATH]
        [--steps N] [--no-cache] [--device auto|cpu|cuda] [--resume] [--overwrite]
    python train_planner.py --box-weight 0.1 --name planner_box   # box-level supervision (Sec. 4.3)

When <runs>/<preset>/base has no finished weights (and --base names none) it starts from the
released base, bases/<preset> (trainer.RELEASES), copied there; else it pretrains the base first
(pretrain.py). Writes <runs>/<preset>/planner, or, for the ablations and histogram_film's
stage-1 head, planner_interactive, planner_state_language, planner_histogram.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import torch

import data
import metrics
import phaseplan as pp
import pretrain
import trainer
from flags import make_config, opt
from trainer import StageConfig, StageError, cli, command, run_root

# the train_planner.py --method of every stage-1 run some method reads (phaseplan.METHOD_TABLE)
STAGE1_METHODS = tuple(dict.fromkeys(m.planner_run[1] for m in pp.METHOD_TABLE if m.planner_run))


@dataclass
class PlannerConfig(StageConfig):
    """Stage 1: the planner (or histogram_film's window-histogram head) on the frozen base."""

    method: str = opt(
        pp.METHODS[pp.PROPOSED].planner_run[1],
        "the method whose stage-1 part is trained: phaseplan, the ordered planner (Eq. 3); histogram_film, that "
        "method's one-query window-histogram head",
        STAGE1_METHODS,
    )
    queries: str = opt(
        "independent",
        "ablation: independent queries (the paper's) or interactive (self-attention among them)",
        ("independent", "interactive"),
    )
    inputs: str = opt("full", "ablation: all of X_t, or its state and language tokens only", ("full", "state_language"))
    base: str = opt("", "base policy run folder ('' = <runs>/<preset>/base, pretrained when unfinished)")
    cache: bool = opt(True, "train from X_t = E(o_t) computed once (E is frozen); --no-cache runs E every step")
    box_weight: float = opt(
        0.0,
        "design study (Sec. 4.3): weight of box-level supervision, L_phase + w L_box on the queries' attention over "
        "the head image's tokens inside the target-package, gripper and basket boxes (0 = none)",
    )
    name: str = opt("", "run folder <runs>/<preset>/<name> ('' = planner, planner_interactive, ... by method)")


PRESETS = {
    "tiny": dict(steps=8, batch_size=8, warmup=2, log_every=2, eval_every=4, ckpt_every=4),
    "default": dict(steps=1500, batch_size=64, lr=1e-3, warmup=100, eval_every=250, ckpt_every=500),
    "paper": dict(steps=10000, batch_size=64, lr=3e-4, warmup=500, log_every=100, eval_every=1000, ckpt_every=2000),
}


def planner_folder(cfg) -> Path:
    """planner, planner_histogram, planner_interactive, planner_state_language, ... (or --name)"""
    if cfg.name:
        return run_root(cfg) / cfg.name
    name = pp.METHODS[cfg.method].planner_run[0]
    name += "_interactive" if cfg.queries == "interactive" else ""
    name += "_state_language" if cfg.inputs == "state_language" else ""
    return run_root(cfg) / name


@torch.no_grad()
def phase_accuracy(model, windows, device):
    """Per-position accuracy on full validation windows, argmax_k p_{t,h} = z_{t+h} (metrics.phase_accuracy):
    val_acc_h for h = 1..H, their mean val_acc; with box masks, val_box_share, the attention inside boxes."""
    z, z_hat, valid, share = [], [], [], []
    for batch in windows.chunks(device):
        _, logits, alpha = model.planner(*model.prefix(batch), attention=True)  # Eq. (3)  (B, H, K)
        z_hat.append(logits.argmax(-1).cpu())
        z.append(batch["phase"].cpu())
        valid.append(batch["valid"].bool().cpu())
        if "box_mask" in batch:
            box = batch["box_mask"].bool()
            share.append(pp.box_attention_share(alpha, box)[box.any(-1)].cpu())
    acc, acc_h = metrics.phase_accuracy(torch.cat(z).numpy(), torch.cat(z_hat).numpy(), torch.cat(valid).numpy())
    out = {"val_acc": acc, "val_acc_h": acc_h.tolist()}
    return out | ({"val_box_share": float(torch.cat(share).mean())} if share else {})


@torch.no_grad()
def histogram_error(model, windows, device):
    """histogram_film's head on validation windows: KL(y || y_hat) and the mean L1 distance."""
    kl, l1, n = 0.0, 0.0, 0
    for batch in windows.chunks(device):
        log_y_hat = model.hist_planner(*model.prefix(batch))[1][:, 0].log_softmax(-1)  # (B, K)
        y = pp.phase_histogram(batch["phase"], batch["valid"].bool(), model.cfg.n_phases)  # (B, K)
        kl += pp.kl_loss(y, log_y_hat).item() * len(y)
        l1 += (y - log_y_hat.exp()).abs().sum(-1).sum().item()
        n += len(y)
    return {"val_hist_kl": kl / max(n, 1), "val_hist_l1": l1 / max(n, 1)}


def accuracy_table(summary):
    """The final per-position accuracy: a heading and two lines, positions h and percentages."""
    acc_h, n = summary["val"]["val_acc_h"], summary["val_full_windows"]
    heading = f"validation per-position phase accuracy ({n} full windows), mean {100 * summary['val']['val_acc']:.1f}%:"
    positions = "h     " + " ".join(f"{h:>4d}" for h in range(1, len(acc_h) + 1))
    return "\n".join([heading, positions, "acc % " + " ".join(f"{100 * a:4.1f}" for a in acc_h)])


def base_weights(cfg, mcfg, D, d):
    """(folder, E + expert weights) of the base: --base, else the run root's, else the released one (copied
    there), else pretrained first."""
    base = Path(cfg.base) if cfg.base else trainer.base_folder(cfg)
    if not cfg.base and not trainer.is_finished(base) and not trainer.install_released_base(cfg, mcfg, d):
        d.say(f"no finished base policy in {base}: pretraining it first ({command('pretrain.py', cfg)})")
        place = {f: getattr(cfg, f) for f in trainer.PLACE_FIELDS} | {"resume": True}
        pretrain.run_pretraining(make_config(pretrain.PretrainConfig, pretrain.PRESETS, cfg.preset, **place))
    return base, trainer.load_base(base, mcfg, D, command("pretrain.py", cfg))


def main(argv=None):
    cfg = trainer.parse_config(PlannerConfig, PRESETS, argv, __doc__.split("\n\n")[0])
    if cfg.box_weight and (cfg.inputs != "full" or pp.METHODS[cfg.method].planner != "ordered"):
        raise StageError("--box-weight needs the ordered planner on the images (--method phaseplan, --inputs full)")
    # 1. device, dataset, split, normalizer
    d = trainer.setup_device(cfg.device)
    D = trainer.prepare_data(cfg, d)
    # 2. the shared base policy, its E and action expert frozen
    mcfg = trainer.model_config(cfg, D, method=cfg.method, planner_queries=cfg.queries, planner_inputs=cfg.inputs)
    base, weights = base_weights(cfg, mcfg, D, d)
    parents = {"base": trainer.parent(base)}
    record = {**trainer.config_record("planner", cfg, mcfg, D), "base": str(base), "parents": parents}
    run = trainer.Run(planner_folder(cfg), record, d, cfg.resume, cfg.overwrite)
    hist = pp.METHODS[cfg.method].planner == "window_histogram"
    if run.finished:
        summary = run.reuse("planner")
        if not hist:
            d.say(accuracy_table(summary))
        return summary
    # 3. the planner model: E and the expert from the base, fresh queries u_h and layers
    torch.manual_seed(cfg.seed)
    model = pp.PhasePlanModel(mcfg)
    model.load_parts(weights)
    model.to(d.device)
    # 4. X_t = E(o_t) of every window, once (with --box-weight, each window also carries its frame's box mask over
    #    the head image's token grid)
    if cfg.box_weight:
        D = replace(D, box_masks=data.box_token_masks(D.root, D.demos, pp.grid_side(mcfg)))
        model.box_weight = cfg.box_weight
    train_w = trainer.make_windows(model, D, mcfg, 1, d, cfg.cache)
    val_w = trainer.make_windows(model, D, mcfg, 1, d, cfg.cache, full_only=True, part="val")
    metric = histogram_error if hist else phase_accuracy
    evaluate = lambda m: metric(m, val_w, d.device)  # noqa: E731
    sizes = f"{len(train_w)} training windows, {len(val_w)} full validation windows, {cfg.steps} steps"
    d.say(f"stage 1 ({run.folder.name}): {sizes}, cache {'on' if cfg.cache else 'off'}, {d.device} x {d.world}")
    # 5. Eq. (3) Q_{t,h} = P(u_h, X_t), p_{t,h} = softmax(W_z Q_{t,h} + b_z); Eq. (4) L_phase
    #    (histogram_film: KL(y || y_hat) of the window histogram)
    result = trainer.train(run, model, 1, train_w, cfg, d, evaluate, desc=run.folder.name)
    # 6. weights: E + expert (unchanged) + the trained planner
    summary = {"stage": "planner", "method": cfg.method, "queries": cfg.queries, "inputs": cfg.inputs}
    summary |= {"steps": cfg.steps, **result, "train_windows": len(train_w), "val_full_windows": len(val_w)}
    run.finish(model.part_state_dict(pp.BASE_PARTS + model.trainable_parts(1)), summary)
    if d.main and not hist:  # rank 0 evaluated
        d.say(accuracy_table(summary))
    d.say(f"wrote {run.folder}")
    return summary


if __name__ == "__main__":
    cli(main)
