"""Reproduce the tables: train every run they need that is missing, then evaluate (paper Sec. 4.1
and Table 1; Sec. 3.2's baselines at a fair knob; Sec. 4.3's ablations and design studies).

Usage:
    python reproduce.py [--preset tiny|default|paper] [--seeds 3] [--methods original,histogram,...]
        [--no-planner-ablations] [--sizes 10,30] [--docs docs/results.md]
    python reproduce.py --base-data task               # the task-fitted regime, <runs>/<preset>-taskbase
    python reproduce.py --study knobs                  # each extra knob swept on held-out training episodes
    python reproduce.py --study heldout                # this project's Table 1 methods against PhasePlan, held out
    python reproduce.py --study adaptation-data --sizes 10,30   # PhasePlan - Original vs adaptation episodes
    python reproduce.py --study design                 # inverse-phase-frequency weighting, box supervision

Calls pretrain.py, speed.py, train_planner.py and train_actions.py with --resume, so finished runs are
reused and the same command continues an interrupted reproduction; wall times go to
<root>/timings.json. Each study writes <study>.json and <study>.md into the run root
(evaluate.STUDIES); then evaluate.evaluate_folder writes the tables (and --docs).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, fields, replace
from pathlib import Path

import numpy as np
import torch

import data
import evaluate
import metrics
import phaseplan as pp
import pretrain
import speed
import train_actions
import train_planner
import trainer
from evaluate import PLANNERS, TITLE, md_table, score_runs, spread
from flags import check, opt
from trainer import StageError, is_finished, run_root

# ---- Configuration ----------------------------------------------------------------------------


@dataclass
class ReproduceConfig(evaluate.EvalConfig):
    """The evaluation's fields (the runs' place, the noise draws, --docs), and what to train."""

    methods: str = opt(",".join(pp.METHODS), "comma-separated stage-2 methods to train, seeds 0..seeds-1 each")
    planner_ablations: bool = opt(True, "train the planner ablations planner_interactive and planner_state_language")
    sizes: str = opt("10,30", "adaptation-data study: training-episode counts, besides the whole training split")
    study: str = opt(
        "", "run one study alone (see the usage above)", ("", "knobs", "heldout", "adaptation-data", "design")
    )

    @property
    def method_list(self):
        return [m for m in self.methods.split(",") if m]


REPRODUCE_RULES = {  # field -> (test, what it must be), checked before anything is read or written
    "methods": (
        lambda v: set(v.split(",")) - {""} <= set(pp.METHODS),
        f"a comma-separated list of {', '.join(pp.METHODS)}",
    ),
    "sizes": (lambda v: all(n.isdigit() and int(n) >= 1 for n in v.split(",") if n), "comma-separated counts >= 1"),
    "train_episodes": (lambda v: v == 0, "0 (the adaptation-data study trains each of --sizes in train<N>/)"),
}


def parse_config(argv=None) -> ReproduceConfig:
    """evaluate.parse_config's flags and checks, and what to train (REPRODUCE_RULES)."""
    cfg = evaluate.parse_config(argv, ReproduceConfig, __doc__)
    check(cfg, REPRODUCE_RULES)
    if cfg.study and cfg.docs:
        raise StageError("--docs goes with the whole reproduction, which evaluates; --study runs one study alone")
    return cfg


# ---- Jobs: stage scripts called in order, finished runs reused, timed ----------------------------


# What every stage gets from this config: the preset, where the data and runs are, the dataset keys
STAGE_FIELDS = ("preset", "runs", "data", "base_data", "operator", "device", *trainer.DATA_KEY_FIELDS)


def stage_flags(cfg: ReproduceConfig) -> list[str]:
    """The STAGE_FIELDS flags every stage script gets (those set: not '' or 0), and --resume."""
    given = [(f, getattr(cfg, f)) for f in STAGE_FIELDS if getattr(cfg, f)]
    return ["--resume"] + [w for f, v in given for w in (f"--{f.replace('_', '-')}", str(v))]


def stage_config(cfg: ReproduceConfig, **fields) -> trainer.StageConfig:
    """The stages' view of this config (STAGE_FIELDS and `fields`), for prepare_data and run_root."""
    return trainer.StageConfig(**{f: getattr(cfg, f) for f in STAGE_FIELDS}, **fields)


def planner_job(planner_run, flags) -> dict:
    """{folder: job} of a Method.planner_run (folder, stage-1 method); PhasePlan's planner is the default."""
    folder, stage1 = planner_run
    extra = [] if stage1 == pp.METHODS[pp.PROPOSED].planner_run[1] else ["--method", stage1]
    return {folder: (train_planner.main, flags + extra)}


def base_job(stage, flags) -> dict:
    """{"base": job} where the base is missing or unfinished; a finished one (the released base, made by
    two pretrainings, or a pretraining of this root) is reused as it is: the stages check its weights."""
    return {} if is_finished(trainer.base_folder(stage)) else {"base": (pretrain.main, flags)}


def actions_jobs(name, flags, seeds, *extra) -> dict:
    """{actions/<name>/seed<s>: job} of the stage-2 runs with `flags` and `extra`, one per seed s."""
    return {f"actions/{name}/seed{s}": (train_actions.main, [*flags, *extra, "--seed", str(s)]) for s in seeds}


def timed(root, name, device, reused, fn, *args):
    """fn(*args), its wall time recorded in <root>/timings.json under name (a reused run keeps its first)."""
    t0, file = time.perf_counter(), Path(root) / "timings.json"
    out = fn(*args)
    timings = json.loads(file.read_text()) if file.is_file() else {}
    if not reused or name not in timings:
        timings[name] = {"seconds": round(time.perf_counter() - t0, 2), "reused": reused, "device": device}
        trainer.atomic_write(timings, file)
    return out


def run_jobs(folder, jobs, device, root=None):
    """The jobs {run folder under folder: (stage main, argv)} in order, finished runs reused; their wall
    times in <root or folder>/timings.json, each under its path there."""
    root = root or folder
    for i, (name, (main, argv)) in enumerate(jobs.items(), 1):
        reused = is_finished(folder / name)
        print(f"[{i}/{len(jobs)}] {folder / name}: {'finished, reused' if reused else 'training'}", flush=True)
        timed(root, str((folder / name).relative_to(root)), device, reused, main, argv)


def write_study(root, key, result, table):
    """A study's numbers and table into the run root (<key>.json, <key>.md: evaluate.STUDIES); the table printed."""
    trainer.atomic_write(result, root / f"{key}.json")
    (root / f"{key}.md").write_text(table + "\n")
    print(table)


def pooled(per_run, key) -> list[float]:
    """[mean, sample std] of a metric over every (run, noise draw): per_run a list of {noise seed: metrics}."""
    return list(metrics.mean_and_spread([x[key] for draws in per_run for x in draws.values()]))


# ---- The reproduction -------------------------------------------------------------------------


def reproduce(cfg: ReproduceConfig) -> dict:
    """Train what the tables need and is missing, in dependency order, timing each stage: the
    dataset, the base, the planners, the knob sweep, every method x seed (a knob at the sweep's
    choice), the adaptation-data study (with --sizes), the design studies (the mixture base); then evaluate."""
    root, flags = run_root(cfg), stage_flags(cfg)
    stage, d = stage_config(cfg), trainer.setup_device(cfg.device)
    # 1. the dataset (generated when missing), split.json, normalizer.json
    have = (trainer.task_dataset(cfg) / "meta" / "info.json").is_file()
    D = timed(root, "dataset", str(d.device), have, trainer.prepare_data, stage, d)
    # 2. the base (the mixture regime's is shared; where none is there, the released one), the planners
    trainer.install_released_base(stage, trainer.model_config(stage, D, method="original"), d)
    jobs = base_job(stage, flags) | {"speed": (speed.main, flags), "planner": (train_planner.main, flags)}
    ablations = [PLANNERS[v] for v in ("interactive", "state_language")] if cfg.planner_ablations else []
    jobs |= {folder: (train_planner.main, flags + list(extra)) for folder, _, _, extra in ablations}
    for m in (m for m in cfg.method_list if pp.METHODS[m].planner_run):
        jobs |= planner_job(pp.METHODS[m].planner_run, flags)  # the stage-1 run of another method's planner
    run_jobs(root, jobs, str(d.device))
    # 3. the knob sweep on held-out training episodes, then every method x seed
    chosen = {m: r["chosen"] for m, r in sweep_knobs(cfg)["methods"].items()}
    if any(m in evaluate.TABLE1_OWN for m in cfg.method_list):
        study_heldout(cfg)
    jobs = {}
    for m in cfg.method_list:
        knob = ["--aux-weight", repr(chosen[m])] if m in chosen else []
        jobs |= actions_jobs(m, flags, range(cfg.seeds), "--method", m, *knob)
    run_jobs(root, jobs, str(d.device))
    # 4. the adaptation-data study (its runs in train<N>/; the whole split's are the ones above), the design studies
    for study in closing_studies(cfg):
        study(cfg)
    evaluation = {f.name: getattr(cfg, f.name) for f in fields(evaluate.EvalConfig)}
    return evaluate.evaluate_folder(evaluate.EvalConfig(**evaluation))


def closing_studies(cfg: ReproduceConfig) -> list:
    """The studies a whole reproduction ends with: the adaptation-data study where --sizes names a
    size, the design studies on the mixture base (they are defined on the default base)."""
    return [study_adaptation_data] * bool(cfg.sizes) + [study_design] * (cfg.base_data == "mixture")


# ---- Knob sweep: each baseline's extra knob chosen on held-out training episodes -----------------


def sweep_knobs(cfg: ReproduceConfig) -> dict:
    """Fair baselines (--study knobs): every method of --methods with an extra knob (Method.knob)
    trains at each value of pp.KNOB_VALUES, seed 0, on the training split less its last len(val)
    episodes (--holdout), scored on those held-out training episodes, never on the validation split
    that Table 1 reports; the value with the lowest joint MAE (mean over the noise draws) is chosen.
    Written to <root>/knobs.json, reused once it covers every such method."""
    root = run_root(cfg)
    file = root / "knobs.json"
    methods = [m for m in cfg.method_list if pp.METHODS[m].knob]
    if not methods:  # nothing to sweep: no table, nothing written
        return {"methods": {}}
    saved = trainer.read_json(file) if file.is_file() else {"methods": {}}
    if all(m in saved["methods"] for m in methods):
        write_study(root, "knobs", saved, knob_table(saved))
        return saved
    hcfg = stage_config(cfg, holdout=True)
    hold, flags = run_root(hcfg), stage_flags(cfg) + ["--holdout"]
    jobs, folders = {"speed": (speed.main, flags)}, {}  # the speed estimator of the held-in episodes
    for m in methods:
        M = pp.METHODS[m]
        if M.planner_run:  # the planner it reads, trained on the held-in episodes too
            jobs |= planner_job(M.planner_run, flags)
        for v in pp.KNOB_VALUES:
            name = f"{m}-{M.knob}-{v:g}"
            jobs |= actions_jobs(name, flags, [0], "--method", m, "--aux-weight", repr(v), "--name", name)
            folders[m, v] = hold / "actions" / name / "seed0"
    print(f"knob sweep: {len(folders)} runs in {hold}, scored on held-out training episodes", flush=True)
    run_jobs(hold, jobs, cfg.device)
    D = trainer.prepare_data(hcfg, trainer.setup_device(cfg.device))
    scores = score_runs(cfg, D, folders.values())
    result = {
        "scored_on": {"episodes": D.split["val"], "what": "held-out training episodes (--holdout)"},
        "values": list(pp.KNOB_VALUES),
        "methods": {},
    }
    for m in methods:
        draws = {v: scores[str(folders[m, v])] for v in pp.KNOB_VALUES}
        rows = {
            v: {k: float(np.mean([r[k] for r in x.values()])) for k in evaluate.ACTION_COLUMNS}
            for v, x in draws.items()
        }
        chosen = min(rows, key=lambda v: rows[v]["joint_mae"])
        scored = {repr(v): r for v, r in rows.items()}
        result["methods"][m] = {"knob": pp.METHODS[m].knob, "scores": scored, "chosen": chosen}
    write_study(root, "knobs", result, knob_table(result))
    return result


def knob_table(res) -> str:
    """A row per method with a knob: the held-out joint MAE at each value, the chosen one."""
    values = res["values"]
    rows = [
        [TITLE[m], f"`{r['knob']}`", *(f"{r['scores'][repr(v)]['joint_mae']:.6f}" for v in values)]
        + [f"**{r['chosen']:g}**"]
        for m, r in res["methods"].items()
    ]
    note = (
        f"\n\nOverall joint MAE (rad, mean over the noise draws) of seed 0 trained on the training split less "
        f"{len(res['scored_on']['episodes'])} held-out episodes, scored on those; Table 1 trains every seed at the "
        f"chosen value."
    )
    return md_table(["method", "knob", *[f"{v:g}" for v in values], "chosen"], rows) + note


# ---- Held-out choice: a method of this project kept only if it beats PhasePlan on held-out episodes --


def study_heldout(cfg: ReproduceConfig) -> dict:
    """The knob sweep's protocol for a method of this project (--study heldout; evaluate.TABLE1_OWN):
    PhasePlan and each such method of --methods, seed 0, trained on the training split less its last
    len(val) episodes (--holdout) and scored on those held-out training episodes, never on the
    validation split; Table 1 reports such a method only where it beats PhasePlan there (lower joint
    MAE, mean over the noise draws). Writes <root>/heldout.json and heldout.md."""
    root = run_root(cfg)
    hcfg = stage_config(cfg, holdout=True)
    hold, flags = run_root(hcfg), stage_flags(cfg) + ["--holdout"]
    methods = [pp.PROPOSED, *(m for m in cfg.method_list if m in evaluate.TABLE1_OWN)]
    jobs = {"speed": (speed.main, flags), **planner_job(pp.METHODS[pp.PROPOSED].planner_run, flags)}
    for m in methods:
        jobs |= actions_jobs(m, flags, [0], "--method", m)
    print(f"held-out choice: {len(methods)} runs in {hold}, scored on held-out training episodes", flush=True)
    run_jobs(hold, jobs, cfg.device)
    D = trainer.prepare_data(hcfg, trainer.setup_device(cfg.device))
    folders = {m: hold / "actions" / m / "seed0" for m in methods}
    scores = score_runs(cfg, D, folders.values())
    rows = {m: {k: pooled([scores[str(f)]], k) for k in DESIGN_METRICS} for m, f in folders.items()}
    ref = rows[pp.PROPOSED]["joint_mae"][0]
    result = {
        "scored_on": {"episodes": D.split["val"], "what": "held-out training episodes (--holdout)"},
        "rows": rows,
        "kept": [m for m in methods[1:] if rows[m]["joint_mae"][0] < ref],
    }
    write_study(root, "heldout", result, heldout_table(result))
    return result


def heldout_table(res) -> str:
    """A row per method: its held-out joint MAE, cross-phase MAE, against PhasePlan's; kept or not."""
    ref = res["rows"][pp.PROPOSED]["joint_mae"][0]
    rows = [
        [TITLE[m], spread(r["joint_mae"]), f"{100 * (r['joint_mae'][0] / ref - 1):+.1f}%"]
        + [spread(r["cross_phase_joint_mae"]), "reference" if m == pp.PROPOSED else "yes" if m in res["kept"] else "no"]
        for m, r in res["rows"].items()
    ]
    note = (
        f"\n\nSeed 0 trained on the training split less {len(res['scored_on']['episodes'])} held-out episodes, "
        f"scored on those (mean ± sample std over the noise draws); a method is kept where its joint MAE is below "
        f"{TITLE[pp.PROPOSED]}'s."
    )
    header = ["method", "held-out joint MAE", f"vs {TITLE[pp.PROPOSED]}", "held-out cross-phase MAE", "kept"]
    return md_table(header, rows) + note


# ---- Adaptation data: PhasePlan - Original against the number of adaptation episodes -------------


def study_adaptation_data(cfg: ReproduceConfig) -> dict:
    """When does the plan help (--study adaptation-data): Original and PhasePlan adapted on the
    first N training episodes, N in --sizes and the whole training split (Table 1's runs), each
    with its own stage-1 planner, the same base, budget, validation windows and noise draws,
    seeds 0..seeds-1. The gap PhasePlan - Original is taken per (seed, noise draw) pair (the same
    training order and noise), mean ± sample std. Writes <root>/adaptation_data.json, .md and
    .png; runs in <root>/train<N>/."""
    root, flags, d = run_root(cfg), stage_flags(cfg), trainer.setup_device(cfg.device)
    full = len(trainer.prepare_data(stage_config(cfg), d).split["train"])
    sizes = sorted({int(n) for n in cfg.sizes.split(",") if n and int(n) < full}) + [full]
    methods, seeds = ("original", pp.PROPOSED), range(cfg.seeds)
    rows = []
    for n in sizes:
        r, sub = (root, []) if n == full else (root / f"train{n}", ["--train-episodes", str(n)])
        jobs = {"speed": (speed.main, flags + sub), "planner": (train_planner.main, flags + sub)}
        for m in methods:
            jobs |= actions_jobs(m, flags + sub, seeds, "--method", m)
        run_jobs(r, jobs, str(d.device), root)
        D = trainer.prepare_data(stage_config(cfg, train_episodes=0 if n == full else n), d)
        folders = {(m, s): r / "actions" / m / f"seed{s}" for m in methods for s in seeds}
        scores = score_runs(cfg, D, folders.values())
        per = {ms: scores[str(f)] for ms, f in folders.items()}  # (method, seed) -> {noise seed: metrics}
        row = {"episodes": n, "windows": int(next(iter(per.values()))[cfg.noise_seed]["windows"])}
        for k in evaluate.ACTION_COLUMNS:
            for m in methods:
                row[f"{m}.{k}"] = pooled([per[m, s] for s in seeds], k)
            gap = [per[pp.PROPOSED, s][z][k] - per["original", s][z][k] for s in seeds for z in per["original", s]]
            row[f"gap.{k}"] = list(metrics.mean_and_spread(gap))
        rows.append(row)
    result = {"sizes": sizes, "seeds": cfg.seeds, "noise_draws": cfg.noise_draws, "methods": list(methods)}
    result["rows"] = rows
    write_study(root, "adaptation_data", result, adaptation_table(result))
    plot_adaptation(root / "adaptation_data.png", result)
    return result


def adaptation_table(res) -> str:
    """A row per adaptation-data size: Original's and PhasePlan's joint MAE, the gaps."""
    ms = lambda x, scale=1.0, digits=6: spread(x, scale, digits) if evaluate.finite(x[0]) else "—"
    rows = []
    for r in res["rows"]:
        rel = 100 * r["gap.joint_mae"][0] / r["original.joint_mae"][0]
        gap = [f"{ms(r['gap.joint_mae'])} ({rel:+.1f}%)", ms(r["gap.cross_phase_joint_mae"])]
        gap.append(ms(r["gap.hand_accuracy"], 100, 2) + " pt")
        rows.append([r["episodes"], ms(r["original.joint_mae"]), ms(r[f"{pp.PROPOSED}.joint_mae"]), *gap])
    header = ["adaptation episodes", "Original joint MAE", "PhasePlan joint MAE", "gap: joint MAE"]
    header += ["gap: cross-phase MAE", "gap: hand accuracy"]
    note = (
        f"\n\nGap = PhasePlan - Original per (training seed, noise draw) pair, mean ± sample std over "
        f"{res['seeds']} seeds x {res['noise_draws']} draws; negative joint MAE = PhasePlan better. The same "
        f"validation windows for every row."
    )
    return md_table(header, rows) + note


def plot_adaptation(path, res):
    """The three gaps against the number of adaptation episodes, with their spread."""
    n = [r["episodes"] for r in res["rows"]]
    fig, axes = evaluate.pyplot().subplots(1, 3, figsize=(11, 3.2))
    panels = (
        ("joint_mae", "overall joint MAE gap (rad)", 1),
        ("cross_phase_joint_mae", "cross-phase joint MAE gap (rad)", 1),
        ("hand_accuracy", "hand accuracy gap (points)", 100),
    )
    for ax, (k, label, scale) in zip(axes, panels):
        mean = [scale * r[f"gap.{k}"][0] for r in res["rows"]]
        std = [scale * r[f"gap.{k}"][1] for r in res["rows"]]
        ax.errorbar(n, mean, yerr=std, marker="o", capsize=3)
        ax.axhline(0, color="0.5", lw=0.8)
        ax.set_xscale("log")
        ax.set_xticks(n, [str(x) for x in n])
        ax.set_xlabel("adaptation episodes")
        ax.set_title(label, fontsize=9)
    fig.suptitle("PhasePlan - Original (mean ± std over seeds x noise draws)", fontsize=10)
    evaluate.save(fig, path, dpi=120)


# ---- Design studies: inverse-phase-frequency weighting, box-level attention supervision ----------

DESIGN_METRICS = ("release_hand_accuracy", "joint_mae", "cross_phase_joint_mae")
BOX_WEIGHT = 1.0  # λ_box of the design study: L_phase and L_box are both negative log-likelihoods (not tuned)
BOX_KEYS = ("attention_share", "accuracy", "macro_f1")


def study_design(cfg: ReproduceConfig) -> dict:
    """The paper's design studies (Sec. 4.3), on the default base, Table 1's windows, noise draws
    and budget, seeds 0..seeds-1. Inverse-phase-frequency weighting: PhasePlan trained with
    --phase-weighting inverse_frequency (actions/phaseplan-ipf/) against Table 1's PhasePlan,
    mean ± sample std over seeds x draws. Box-level supervision: planners of seeds 0..seeds-1
    without and with --box-weight (their attention share inside the boxes and phase metrics, over
    planner seeds), and PhasePlan's stage 2 on the seed-0 box planner (actions/phaseplan-box/)
    against Table 1's PhasePlan, which uses the seed-0 planner. Writes <root>/design_studies.json,
    design_studies.md and attention_maps.png."""
    root, d, seeds, flags = run_root(cfg), trainer.setup_device(cfg.device), range(cfg.seeds), stage_flags(cfg)
    planners = {("without", s): "planner" if s == 0 else f"planner-seed{s}" for s in seeds}  # seed 0: Table 1's
    planners |= {("with", s): f"planner-box-seed{s}" for s in seeds}
    variants = {"without": pp.PROPOSED, "with": f"{pp.PROPOSED}-ipf", "box": f"{pp.PROPOSED}-box"}
    # the planners without and with --box-weight, then PhasePlan: plain, inverse-frequency weighted, on the box planner
    jobs = {"planner": (train_planner.main, flags)}
    for (v, s), folder in planners.items():
        box = ["--box-weight", repr(BOX_WEIGHT)] if v == "with" else []
        if folder != "planner":  # seed 0 without boxes is the job above
            jobs[folder] = (train_planner.main, flags + ["--seed", str(s), "--name", folder, *box])
    extra = {
        "without": [],
        "with": ["--phase-weighting", "inverse_frequency", "--name", variants["with"]],
        "box": ["--name", variants["box"], "--planner", str(root / planners["with", 0])],
    }
    for v, folder in variants.items():
        jobs |= actions_jobs(folder, flags, seeds, "--method", pp.PROPOSED, *extra[v])
    run_jobs(root, jobs, str(d.device))
    D = trainer.prepare_data(stage_config(cfg), d)
    folders = {(v, s): root / "actions" / f / f"seed{s}" for v, f in variants.items() for s in seeds}
    scores = score_runs(cfg, D, folders.values())
    rows = {v: {k: pooled([scores[str(folders[v, s])] for s in seeds], k) for k in DESIGN_METRICS} for v in variants}
    weights = trainer.read_json(folders["with", 0] / "summary.json")["phase_weights"]
    runs = {"seeds": list(seeds), "noise_draws": cfg.noise_draws}
    result = {
        "inverse_frequency": {"rows": {v: rows[v] for v in ("without", "with")}, "phase_weights": weights, **runs},
        "box_supervision": {
            "box_weight": BOX_WEIGHT,
            "labels": list(data.BOX_LABELS),
            "planners": box_attention(cfg, D, {k: root / f for k, f in planners.items()}, d.device, root),
            "actions": {"without": rows["without"], "with": rows["box"]},
            **runs,
        },
    }
    write_study(root, "design_studies", result, design_table(result))
    return result


@torch.no_grad()
def attention_share(model, ds, cfg, device) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The planner's box attention share per window with a box (phaseplan.box_attention_share,
    mean over h), its p (N, H, K) and its attention over the head image, mean over h (N, N_v)."""
    shares, ps, maps = [], [], []
    for _, batch in evaluate.batches(ds, cfg.batch_size):
        batch = trainer.to_device(batch, device)
        _, logits, alpha = model.planner(*model.encoder(batch), attention=True)  # alpha (B, H, N)
        box = batch["box_mask"].bool()  # (B, N_v)
        shares.append(pp.box_attention_share(alpha, box).mean(-1)[box.any(-1)].cpu())
        ps.append(logits.softmax(-1).cpu())
        maps.append(alpha[..., : box.shape[1]].mean(1).cpu())
    return torch.cat(shares).double().numpy(), torch.cat(ps).double().numpy(), torch.cat(maps).numpy()


def box_attention(cfg, D, planners, device, root) -> dict:
    """Attention share inside the boxes, accuracy and macro-F1 of each planner on the full
    validation windows; mean ± sample std over seeds per variant; the maps' picture."""
    mcfg = trainer.model_config(cfg, D)
    grid = pp.grid_side(mcfg)
    ds = replace(D, box_masks=data.box_token_masks(D.root, D.demos, grid)).windows("val", mcfg, full_only=True)
    W = evaluate.window_arrays(cfg, D, ds, mcfg)
    per, maps = {}, {}
    for (v, s), folder in planners.items():
        model = trainer.load_run(folder, device, ("encoder", "planner")).model
        share, p, maps[v, s] = attention_share(model, ds, cfg, device)
        ph = evaluate.run_metrics({**W, "p": p})["phase"]
        per.setdefault(v, []).append({"attention_share": float(share.mean()), **{k: ph[k] for k in BOX_KEYS[1:]}})
    plot_attention(root / "attention_maps.png", ds, maps[("without", 0)], maps[("with", 0)], grid)
    return {
        v: {k: list(metrics.mean_and_spread([r[k] for r in runs])) for k in BOX_KEYS} | {"per_seed": runs}
        for v, runs in per.items()
    }


def plot_attention(path, ds, without, with_box, grid, n=3):
    """Head images of n validation windows in ACT with a box, the planner's attention over the head
    image's tokens (mean over h) without and with box-level supervision, the annotated boxes on top."""
    from matplotlib.patches import Rectangle

    boxes = data.read_boxes(ds.demos.data.root)
    pick = [n_ for n_ in range(len(ds)) if int(ds[n_]["phase"][0]) == data.ACT and ds[n_]["box_mask"].any()]
    pick = [pick[int(k)] for k in np.linspace(0, len(pick) - 1, n).round()] if pick else []
    fig, axes = evaluate.pyplot().subplots(2, max(len(pick), 1), figsize=(3 * max(len(pick), 1), 6.2), squeeze=False)
    for col, w in enumerate(pick):
        item = ds[w]
        img = ((item["head"].permute(1, 2, 0).numpy() + 1) * 127.5).clip(0, 255).astype(np.uint8)
        S = img.shape[0]
        i, t = (int(x) for x in ds.index[w][:2])
        objects = boxes[(ds.demos.episodes[i].episode_index, t)]
        for row, (name, maps) in enumerate((("without", without), ("with box supervision", with_box))):
            ax = axes[row, col]
            ax.imshow(img)
            ax.imshow(maps[w].reshape(grid, grid), cmap="magma", alpha=0.55, extent=(0, S, S, 0))
            for o in objects:
                if o["label"] in data.BOX_LABELS and o["visible"] and o["bbox"]:
                    x1, y1, x2, y2 = o["bbox"]
                    ax.add_patch(Rectangle((x1, y1), x2 - x1, y2 - y1, fill=False, color="cyan", lw=1))
            ax.set_title(f"{name}\nepisode {ds.demos.episodes[i].episode_index}, frame {t}", fontsize=8)
            ax.axis("off")
    evaluate.save(fig, path)


def design_table(res) -> str:
    """The design studies' two tables: inverse-phase-frequency weighting, box-level supervision."""
    r = res["inverse_frequency"]["rows"]
    rel = 100 * (r["with"]["joint_mae"][0] / r["without"]["joint_mae"][0] - 1)
    rows = [
        [f"inverse-phase-frequency weighting, {v}", spread(r[v]["release_hand_accuracy"], 100, 2, "%")]
        + [spread(r[v]["joint_mae"]), spread(r[v]["cross_phase_joint_mae"]), paper]
        for v, paper in (("without", "82.6% RELEASE hand"), ("with", "84.3% RELEASE hand, joint MAE +1.3%"))
    ]
    w = ", ".join(f"{p} {x:.2f}" for p, x in zip(data.PHASES, res["inverse_frequency"]["phase_weights"]))
    note = (
        f"\n\nPhasePlan with each valid position's flow loss weighted by its phase's inverse frequency in the "
        f"training windows (weights {w}; mean 1) vs without; overall joint MAE {rel:+.1f}%. Mean ± sample std over "
        f"{len(res['inverse_frequency']['seeds'])} seeds x {res['inverse_frequency']['noise_draws']} noise draws."
    )
    header = ["design study", "hand accuracy at RELEASE", "overall joint MAE", "cross-phase joint MAE", "paper"]
    P, A, b = res["box_supervision"]["planners"], res["box_supervision"]["actions"], res["box_supervision"]
    box_rows = [
        [f"box-level supervision, {v}", *(spread(P[v][k], 100, 1, "%") for k in BOX_KEYS)]
        + [spread(A[v]["joint_mae"]), spread(A[v]["cross_phase_joint_mae"]), paper]
        for v, paper in (("without", "≈8.5% of attention inside"), ("with", "≈81.2% inside; action metrics comparable"))
    ]
    box_header = ["design study", "attention inside boxes", "planner accuracy", "macro-F1", "joint MAE"]
    box_header += ["cross-phase MAE", "paper"]
    box_note = (
        f"\n\nThe planner queries' cross-attention over the head image's tokens (mean over layers, heads and h), "
        f"share on tokens inside the {', '.join(b['labels'])} boxes, on the full validation windows with a box; "
        f"L_phase + {b['box_weight']:g} L_box in stage 1. Planner columns: mean ± sample std over planner seeds "
        f"{b['seeds']}; action columns: PhasePlan's stage 2, seeds {b['seeds']} x {b['noise_draws']} noise draws, on "
        f"the seed-0 planner of each row. Picture: attention_maps.png."
    )
    return md_table(header, rows) + note + "\n\n" + md_table(box_header, box_rows) + box_note


# ---- Command line -------------------------------------------------------------------------------

STUDY_RUNS = {
    "knobs": sweep_knobs,
    "heldout": study_heldout,
    "adaptation-data": study_adaptation_data,
    "design": study_design,
}


def main(argv=None):
    """A study alone (--study), else the whole reproduction and then the evaluation; bad input (a
    bad flag, a damaged dataset, a failing stage) ends as one line (evaluate.one_line_errors)."""

    def run():
        cfg = parse_config(argv)
        return STUDY_RUNS[cfg.study](cfg) if cfg.study else reproduce(cfg)

    return evaluate.one_line_errors(run, "run the same command again to continue (finished runs are reused)")


if __name__ == "__main__":
    main()
