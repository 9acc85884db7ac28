"""Stage 2: action adaptation with the frozen planner (paper Sec. 2.3, 2.4), for every method
and ablation of Sec. 3.2.

The action expert starts from the shared base policy; the planner trained in stage 1 is
frozen (except `unfrozen`) and, per position h, its (Q_{t,h}, p_{t,h}) become the plan feature
e_{t,h} (Eq. 5) and the modulation (gamma, beta) (Eq. 6) of action token x_{t,h} (Eq. 7).
The objective is the base policy's flow-matching loss L_flow. For a given --seed every method
sees the same windows in the same order, the same noise and tau, and the same step budget,
so differences come from the conditioning alone. E (and a frozen planner) do not change, so
X_t (and Q, p) are computed once for every window and training reads them from that cache
(--no-cache runs E and the planner every step). Beyond the paper, the expert also reads the belt
speed (speed.py): in training the speed measured from the boxes, noised as the estimator errs; the
fitted estimator is carried along frozen and gives the speed from the head views outside training.

Usage:
    python train_actions.py [--preset tiny|default|paper] [--method phaseplan|original|histogram|
        histogram_film|ours_p|phase_id|unfrozen|oracle] [--seed 0] [--steps N] [--no-cache]
        [--base PATH] [--planner PATH] [--device auto|cpu|cuda] [--resume] [--overwrite]

Needs <runs>/<preset>/base and, for the planner methods, <runs>/<preset>/planner (histogram_film:
planner_histogram); train_planner.py makes them. Fits <runs>/<preset>/speed first (speed.py) where
it is missing. Writes
<runs>/<preset>/actions/<method>/seed<k>/.
"""

from __future__ import annotations

import tempfile
import time
from dataclasses import dataclass, fields
from pathlib import Path

import torch

import data
import phaseplan as pp
import speed
import trainer
from flags import make_config, opt
from trainer import StageConfig, StageError, cli, command, run_root


@dataclass
class ActionsConfig(StageConfig):
    """Stage 2: L_flow on the expert and the plan path, E and the planner frozen."""

    method: str = opt(pp.PROPOSED, "the method or ablation (phaseplan.METHOD_TABLE)", tuple(pp.METHODS))
    base: str = opt("", "base policy run folder ('' = <runs>/<preset>/base)")
    planner: str = opt("", "stage-1 run folder ('' = <runs>/<preset>/planner; histogram_film: planner_histogram)")
    cache: bool = opt(True, "train from X_t (and the frozen Q, p) computed once; --no-cache runs E every step")
    aux_weight: float = opt(
        1.0,
        "weight of the method's auxiliary loss, its one extra knob (histogram: hist_weight, unfrozen: phase_weight)",
    )
    name: str = opt("", "run folder <runs>/<preset>/actions/<name>/seed<k> ('' = the method's name)")
    phase_weighting: str = opt(
        "none",
        "each valid position's flow loss weighted by the inverse frequency of its phase label in the training "
        "windows, mean weight 1 (inverse_frequency; the paper's design study, Sec. 4.3), or not (none)",
        ("none", "inverse_frequency"),
    )


PRESETS = {
    "tiny": dict(steps=8, batch_size=8, warmup=2, log_every=2, eval_every=4, ckpt_every=4),
    "default": dict(steps=2000, batch_size=32, lr=3e-4, warmup=100, eval_every=500, ckpt_every=500),
    "paper": dict(steps=30000, batch_size=64, lr=1e-4, warmup=1000, log_every=100, eval_every=2000, ckpt_every=2000),
}

# ModelConfig fields a stage-1 planner must share with this run
PLANNER_MODEL_FIELDS = tuple(
    f.name
    for f in fields(pp.ModelConfig)
    if f.name not in ("method", "hist_weight", "phase_weight", "num_steps", *trainer.STAGE2_MODEL_FIELDS)
)


def find_planner(cfg):
    """(folder, the command that makes it, its ablation settings) of the finished stage-1 run
    the method reads; (None, None, {}) for original and histogram."""
    if pp.METHODS[cfg.method].planner_run is None:
        return None, None, {}
    name, stage1_method = pp.METHODS[cfg.method].planner_run
    folder = Path(cfg.planner) if cfg.planner else run_root(cfg) / name
    default = stage1_method == pp.METHODS[pp.PROPOSED].planner_run[1]  # train_planner.py's --method default
    make_it = command("train_planner.py", cfg, *([] if default else ["--method", stage1_method]))
    if not trainer.is_finished(folder):
        raise StageError(f"no finished planner in {folder} (--method {cfg.method} needs one): run: {make_it}")
    record = trainer.read_json(folder / "config.json")
    if record["script"]["method"] != stage1_method:
        made = f"method = {record['script']['method']!r}, --method {cfg.method} needs method = {stage1_method!r}"
        raise StageError(f"planner {folder} was made with {made}: run: {make_it}")
    return folder, make_it, {k: record["model"][k] for k in ("planner_queries", "planner_inputs")}


def speed_estimator(cfg, mcfg, D, d):
    """(folder, weights) of the run root's speed estimator, fitted first (speed.py) where it is missing."""
    folder, make_it = speed.speed_folder(cfg), command("speed.py", cfg)
    if not trainer.is_finished(folder):
        d.say(f"no finished speed estimator in {folder}: fitting it first ({make_it})")
        place = {f: getattr(cfg, f) for f in (*trainer.PLACE_FIELDS, "train_episodes")} | {"resume": True}
        speed.fit_speed(make_config(speed.SpeedConfig, speed.PRESETS, cfg.preset, **place))
    return folder, trainer.load_parent(folder, "speed estimator", make_it, mcfg, speed.SPEED_MODEL_FIELDS, D)[1]


def build_model(cfg, mcfg, base_weights, planner_weights, device, speed_weights):
    """The method's model: E + expert from the base, the stage-1 planner, the speed estimator, method parts seeded."""
    torch.manual_seed(cfg.seed)
    model = pp.PhasePlanModel(mcfg)
    model.load_parts(base_weights)  # the shared pi0.5 initialization
    model.load_parts(speed_weights, pp.SPEED_PARTS)
    if planner_weights is not None:
        model.load_parts(planner_weights, ("planner",) if model.planner is not None else ("hist_planner",))
    return model.to(device)


def main(argv=None):
    cfg = trainer.parse_config(ActionsConfig, PRESETS, argv, __doc__.split("\n\n")[0])
    knob = pp.METHODS[cfg.method].knob
    if knob is None and cfg.aux_weight != 1.0:
        raise StageError(f"--aux-weight: --method {cfg.method} has no auxiliary loss to weight")
    # 1. device, dataset, split, normalizer
    d = trainer.setup_device(cfg.device)
    D = trainer.prepare_data(cfg, d)
    # 2. the frozen stage-1 planner the method reads (its ablation settings carry over), the base
    planner_dir, make_planner, ablation = find_planner(cfg)
    extra = {knob: cfg.aux_weight} if knob else {}
    mcfg = trainer.model_config(cfg, D, method=cfg.method, **ablation, **extra)
    planner_weights = None
    if planner_dir:
        planner_weights = trainer.load_parent(planner_dir, "planner", make_planner, mcfg, PLANNER_MODEL_FIELDS, D)[1]
    base = Path(cfg.base) if cfg.base else trainer.base_folder(cfg)
    make_base = command("train_planner.py", cfg) + " (it copies the released base or pretrains one)"
    base_weights = trainer.load_base(base, mcfg, D, make_base)
    speed_dir, speed_weights = speed_estimator(cfg, mcfg, D, d)
    parents = {"base": trainer.parent(base), "speed": trainer.parent(speed_dir)}
    parents |= {"planner": trainer.parent(planner_dir)} if planner_dir else {}
    record = {**trainer.config_record("actions", cfg, mcfg, D), "base": str(base), "planner": str(planner_dir)}
    folder = run_root(cfg) / "actions" / (cfg.name or cfg.method) / f"seed{cfg.seed}"
    run = trainer.Run(folder, record | {"parents": parents}, d, cfg.resume, cfg.overwrite)
    if run.finished:
        return run.reuse("run")
    model = build_model(cfg, mcfg, base_weights, planner_weights, d.device, speed_weights)
    if cfg.phase_weighting == "inverse_frequency":
        counts = data.phase_position_counts(D.demos, D.split["train"], mcfg.H, mcfg.n_phases)
        model.phase_weights = pp.inverse_frequency_weights(counts)  # (K,), sum_k f_k w_k = 1
        d.say(f"phase weights (inverse frequency) {model.phase_weights.tolist()} from the counts {counts.tolist()}")
    # 3. X_t = E(o_t) and the frozen plan (Q_{t,h}, p_{t,h}) of every window, once
    t0 = time.perf_counter()
    train_w = trainer.make_windows(model, D, mcfg, 2, d, cfg.cache)
    val_w = trainer.make_windows(model, D, mcfg, 2, d, cfg.cache, full_only=True, part="val")
    cache_s = time.perf_counter() - t0
    what = f"{len(train_w)} training windows, {cfg.steps} steps, trains {', '.join(model.trainable_parts(2))}"
    cache = f"cache {'on' if cfg.cache else 'off'} ({cache_s:.1f}s), {d.device} x {d.world}"
    d.say(f"stage 2 ({cfg.method}, seed {cfg.seed}): {what}, {cache}")
    # 4. L_flow on x_tau = tau eps + (1 - tau) A (pi0.5's convention), the expert conditioned per
    #    position by Eq. (5)-(7); + KL(y || p_hat) for histogram, + L_phase, Eq. (4), for unfrozen
    evaluate = lambda mdl: {"val_flow": trainer.flow_loss_on(mdl, val_w, 2, d.device)}  # noqa: E731
    result = trainer.train(run, model, 2, train_w, cfg, d, evaluate, desc=f"{cfg.method} seed{cfg.seed}")
    # 5. weights: the whole model of the method (E, expert, plan path, planner)
    phase_weights = None if model.phase_weights is None else model.phase_weights.tolist()
    summary = {"stage": "actions", "method": cfg.method, "seed": cfg.seed, "steps": cfg.steps, **result}
    summary |= {"cache": cfg.cache, "cache_s": cache_s, "phase_weights": phase_weights}
    summary |= {"train_windows": len(train_w), "val_full_windows": len(val_w)}
    run.finish(model.state_dict(), summary)
    if d.main:  # rank 0 evaluated
        val, rate = result["val"]["val_flow"], result["steps_per_s"]
        losses = f"val L_flow {val:.4f}, train L_flow {result['train']['flow']:.4f}, {rate:.1f} steps/s"
        d.say(f"{cfg.method} seed {cfg.seed}: {losses}; wrote {run.folder}")
    return summary


def measure_steps_per_second(preset="default", cached=True, steps=30):
    """Stage-2 optimizer steps per second of the real training loop on the CPU, on the preset's dataset
    (runs/<preset>/dataset, generated when missing), from the feature cache or running E every step. The
    model is freshly initialised; the cache construction is not counted; nothing is written but a temporary
    folder."""
    root = Path("runs") / preset / "dataset"
    if not (root / "meta" / "info.json").is_file():
        data.generate_dataset(root, data.PRESETS[preset], overwrite=True)
    with tempfile.TemporaryDirectory() as tmp:
        every = dict.fromkeys(("steps", "log_every", "eval_every", "ckpt_every"), steps)
        cfg = make_config(ActionsConfig, PRESETS, preset, runs=tmp, data=str(root), device="cpu", cache=cached, **every)
        d = trainer.setup_device("cpu")
        D = trainer.prepare_data(cfg, d)
        mcfg = trainer.model_config(cfg, D, method=cfg.method)
        torch.manual_seed(0)
        model = pp.PhasePlanModel(mcfg).to(d.device)
        windows = trainer.make_windows(model, D, mcfg, 2, d, cached)
        run = trainer.Run(Path(tmp) / "bench", trainer.config_record("bench", cfg, mcfg, D), d)
        return trainer.train(run, model, 2, windows, cfg, d)["steps_per_s"]


if __name__ == "__main__":
    cli(main)
