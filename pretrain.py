"""Base-policy pretraining, the pi0.5 stand-in (paper Sec. 3.2: "All methods share the pi0.5
initialization").

The paper starts every method from one pretrained pi0.5, a generalist that never saw the
conveyor task; its weights are not public. This script trains a small base policy of the same
structure, E(o_t) -> X_t and the flow-matching action expert, with L_flow only (PhasePlanModel
stage 0, no plan); both PhasePlan stages start from its weights. By default (--base-data
mixture) it learns from the pretraining mixture, conveyor.MIXTURE: instruction-conditioned tasks
in the same world (other colours, places, belts, basket positions, hovering, holding home) that
never perform the evaluated task, recorded by the same teleoperator into <runs>/<preset>/mixture
(generated when missing). With --base-data task it learns from the task's own training split
instead, the second regime (runs in <runs>/<preset>-taskbase). Beyond the paper, the expert also
reads the belt speed measured from the boxes (phaseplan.PhasePlanModel.expert_prefix), noised as its
estimator errs (speed.py fits that estimator for stage 2). --init PATH starts from another base's
weights (E and the expert; its speed parts when it has them) instead of the seed's.

Usage:
    python pretrain.py [--preset tiny|default|paper] [--base-data mixture|task] [--steps N] [--init PATH] [--resume]
    torchrun --nproc_per_node=2 pretrain.py --preset tiny          # the same, DistributedDataParallel

Writes <runs>/<preset>/base/ (config.json, weights.pt = E + action expert, metrics.jsonl,
summary.json); with --base-data task also <runs>/<preset>-taskbase/split.json and normalizer.json.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, replace

import torch

import data
import phaseplan as pp
import trainer
from flags import opt
from trainer import Data, StageConfig, cli


@dataclass
class PretrainConfig(StageConfig):
    """Base-policy pretraining (stage 0): E + action expert, L_flow, on the mixture or the task's training split."""

    init: str = opt("", "a finished base folder to start from (E, the expert, its speed parts if any); '' = the seed's")


# default: the schedule of the released base's first 16,000 steps (bases/default: then --init, 6,000 at lr 3e-4)
PRESETS = {
    "tiny": dict(steps=8, batch_size=8, warmup=2, log_every=2, eval_every=4, ckpt_every=4),
    "default": dict(steps=16000, batch_size=32, lr=1e-3, warmup=100, eval_every=1000, ckpt_every=500),
    "paper": dict(steps=30000, batch_size=64, lr=3e-4, warmup=1000, log_every=100, eval_every=2000, ckpt_every=2000),
}


def prepare_mixture(cfg, d: trainer.Dist) -> Data:
    """The pretraining mixture (generated when missing): unlabelled, its own episode split and
    normalizer (kept in the base's config.json, as a pretrained model carries its own)."""
    dcfg = data.PRESETS[cfg.preset]
    root = trainer.mixture_dataset(cfg)
    if d.main and not (root / "meta" / "info.json").is_file():
        n, tasks = dcfg.mixture_episodes, len(data.MIXTURE)
        print(f"no pretraining mixture in {root}: generating it ({n} episodes of {tasks} tasks)")
        data.generate_dataset(root, replace(dcfg, operator=cfg.operator), overwrite=True, mixture=True)
    d.barrier()
    trainer.check_operator(cfg, root)
    # recorded by data.py: the default features, images as stored
    demos, fingerprint = trainer.load_once(root, data.DataKeys(), data.load_unlabelled)
    split = data.split_episodes(len(demos.episodes), dcfg.val_fraction, dcfg.split_seed)
    norm = data.QuantileNormalizer.fit(demos, split["train"])
    digest = hashlib.sha256(json.dumps(norm.to_json(), sort_keys=True).encode()).hexdigest()
    return Data(root, demos, split, norm, dcfg, fingerprint, digest)


INIT_PARTS = ("encoder", "expert")  # what --init's base must hold; its speed parts are taken when it has them
# ModelConfig fields that shape E and the expert (a base without the speed has no speed_* fields)
INIT_FIELDS = tuple(f for f in trainer.BASE_MODEL_FIELDS if not f.startswith("speed_"))


def initial_weights(cfg, mcfg) -> dict | None:
    """--init's weights, checked before anything is written: a finished base of E and an expert of this shape."""
    if not cfg.init:
        return None
    how = "pass a finished base folder (one holding config.json, weights.pt and summary.json)"
    return trainer.load_parent(cfg.init, "base to start from", how, mcfg, INIT_FIELDS, None, same_data=False)[1]


def run_pretraining(cfg: PretrainConfig) -> dict:
    """Pretrain (or reuse) the base policy (trainer.base_folder); returns its summary."""
    # 1. device, dataset (the mixture, or the task's), split, normalizer
    d = trainer.setup_device(cfg.device)
    if cfg.base_data == "mixture" and cfg.data:
        d.say(f"pretraining on the mixture: --data {cfg.data} is what stages 1 and 2 adapt on, not read here")
    D = prepare_mixture(cfg, d) if cfg.base_data == "mixture" else trainer.prepare_data(cfg, d)
    mcfg = trainer.model_config(cfg, D, method="original")
    record = trainer.config_record("pretrain", cfg, mcfg, D)
    init = initial_weights(cfg, mcfg)
    record |= {"parents": {"init": trainer.parent(cfg.init)}} if init else {}
    run = trainer.Run(trainer.base_folder(cfg), record, d, cfg.resume, cfg.overwrite)
    if run.finished:
        return run.reuse("base policy")
    # 2. the base policy: E and the action expert, initialised from the seed (or --init's base)
    torch.manual_seed(cfg.seed)
    model = pp.PhasePlanModel(mcfg)
    if init:
        model.load_parts(init, tuple(p for p in pp.BASE_PARTS if f"{p}.weight" in init or p in INIT_PARTS))
    model.to(d.device)
    train_w = trainer.make_windows(model, D, mcfg, 0, d, cache=False)
    val_w = trainer.make_windows(model, D, mcfg, 0, d, cache=False, full_only=True, part="val")
    n_params = sum(p.numel() for p in model.parameters())
    d.say(f"pretraining: {len(train_w)} windows, {cfg.steps} steps, {n_params:,} parameters, {d.device} x {d.world}")
    # 3. L_flow = ||v(x_tau, tau, o_t) - (eps - A)||^2, x_tau = tau eps + (1 - tau) A (pi0.5), no plan
    evaluate = lambda m: {"val_flow": trainer.flow_loss_on(m, val_w, 0, d.device)}  # noqa: E731
    result = trainer.train(run, model, 0, train_w, cfg, d, evaluate, desc="pretrain")
    # 4. weights: E + action expert, the initialization every method shares
    tasks = len({ep.task for ep in D.demos.episodes})
    summary = {"stage": "pretrain", "steps": cfg.steps, **result, "data": cfg.base_data, "tasks": tasks}
    summary |= {"train_windows": len(train_w), "val_full_windows": len(val_w)}
    run.finish(model.part_state_dict(pp.BASE_PARTS), summary)
    if d.main:  # rank 0 evaluated
        d.say(f"base policy: val L_flow {result['val']['val_flow']:.4f}; wrote {run.folder}")
    return summary


def main(argv=None):
    return run_pretraining(trainer.parse_config(PretrainConfig, PRESETS, argv, __doc__.split("\n\n")[0]))


if __name__ == "__main__":
    cli(main)
