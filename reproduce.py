"""Reproduce the tables: train every run they need that is missing, then evaluate (paper Sec. 4.1
and Table 1; Sec. 3.2's baselines at a fair knob; Sec. 4.3's ablations and design studies).

Usage:
    python reproduce.py [--preset tiny|default|paper] [--seeds 3] [--methods original,histogram,...]
        [--no-planner-ablations] [--sizes 10,30] [--docs docs/results.md]
    python reproduce.py --base-data task               # the task-fitted regime, <runs>/<preset>-taskbase
    python reproduce.py --study knobs                  # each extra knob swept on held-out training episodes
    python reproduce.py --study adaptation-data --sizes 10,30   # PhasePlan - Original vs adaptation episodes
    python reproduce.py --study design                 # inverse-phase-frequency weighting, box supervision

Calls pretrain.py, train_planner.py and train_actions.py with --resume (finished runs are
reused: the same command continues an interrupted reproduction), in this order: the dataset,
the base (the released bases/<preset> where it applies: trainer.install_released_base), the
planner and its ablations, the knob sweep, every method x seeds 0..seeds-1 (a knob at the
sweep's choice), the adaptation-data study, the design studies; wall times go to
<root>/timings.json. Then evaluate.evaluate_folder writes the tables (and --docs). Each study
scores its runs with evaluate.score_runs and writes <study>.json (its numbers, in metrics.json)
and <study>.md (its table, in the report) into the run root (evaluate.STUDIES).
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
import train_actions
import train_planner
import trainer
from evaluate import PLANNERS, STUDIES, TITLE, md_table, score_runs, spread
from flags import FlagError, check, opt
from trainer import StageError, is_finished, run_root

# ---- Configuration ----------------------------------------------------------------------------


@dataclass
class ReproduceConfig(evaluate.EvalConfig):
    """The evaluation's fields (the runs' place, the noise draws, --docs), and what to train."""

    methods: str = opt(",".join(pp.METHODS), "comma-separated stage-2 methods to train, seeds 0..seeds-1 each")
    planner_ablations: bool = opt(True, "train the planner ablations planner_interactive and planner_state_language")
    sizes: str = opt("10,30", "adaptation-data study: training-episode counts, besides the whole training split")
    study: str = opt(
        "",
        "run one study and stop: knobs (each extra knob swept on held-out training episodes), adaptation-data "
        "(PhasePlan - Original against the number of adaptation episodes) or design (the paper's design studies)",
        ("", "knobs", "adaptation-data", "design"),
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
    """--preset picks the preset (evaluate.PRESETS); every field has a flag, checked before anything is written."""
    cfg = trainer.parse_config(ReproduceConfig, evaluate.PRESETS, argv, __doc__.split("\n\n")[0])
    evaluate.check_config(cfg)
    check(cfg, REPRODUCE_RULES)
    if cfg.study and cfg.docs:
        raise StageError("--docs goes with the whole reproduction, which evaluates; --study runs one study alone")
    return cfg


def evaluate_config(cfg: ReproduceConfig) -> evaluate.EvalConfig:
    """The evaluation part of the config, for evaluate.evaluate_folder."""
    return evaluate.EvalConfig(**{f.name: getattr(cfg, f.name) for f in fields(evaluate.EvalConfig)})


# ---- Jobs: stage scripts called in order, finished runs reused, timed ----------------------------


def stage_flags(cfg: ReproduceConfig) -> list[str]:
    """The flags every stage script gets from this config."""
    flags = ["--preset", cfg.preset, "--runs", cfg.runs, "--device", cfg.device, "--resume"]
    flags += ["--base-data", cfg.base_data, "--operator", cfg.operator]
    flags += ["--data", cfg.data] if cfg.data else []
    keys = [f for f in trainer.DATA_KEY_FIELDS if getattr(cfg, f)]
    return flags + [w for f in keys for w in (f"--{f.replace('_', '-')}", str(getattr(cfg, f)))]


def stage_config(cfg: ReproduceConfig, **fields) -> trainer.StageConfig:
    """The stages' view of this config (preset, runs, data, mapping, regime) for prepare_data and run_root."""
    keys = {f: getattr(cfg, f) for f in trainer.DATA_KEY_FIELDS}
    place = dict(preset=cfg.preset, runs=cfg.runs, data=cfg.data, base_data=cfg.base_data, operator=cfg.operator)
    return trainer.StageConfig(**place, device=cfg.device, **keys, **fields)


class Timings:
    """<root>/timings.json: the wall time of every stage run (a reused run keeps its first timing)."""

    def __init__(self, root, device):
        self.file, self.device = Path(root) / "timings.json", device
        self.t = json.loads(self.file.read_text()) if self.file.is_file() else {}

    def run(self, name, fn, reused):
        t0 = time.perf_counter()
        out = fn()
        if not reused or name not in self.t:
            self.t[name] = {"seconds": round(time.perf_counter() - t0, 2), "reused": reused, "device": self.device}
            trainer.atomic_write(self.t, self.file)
        return out


def run_jobs(root, jobs, timings, prefix=""):
    """(name, main, argv) in order; finished runs are reused (the scripts say so)."""
    for i, (name, main, argv) in enumerate(jobs, 1):
        reused = is_finished(root / name)
        print(f"[{i}/{len(jobs)}] {root / name}: {'finished, reused' if reused else 'training'}", flush=True)
        timings.run(prefix + name, lambda main=main, argv=argv: main(argv), reused)


def write_study(root, key, result, table):
    """A study's numbers and table into the run root (STUDIES[key]'s files); the table printed."""
    numbers, md, _ = STUDIES[key]
    trainer.atomic_write(result, root / numbers)
    (root / md).write_text(table + "\n")
    print(table)


def pooled(per_run, key) -> list[float]:
    """[mean, sample std] of a metric over every (run, noise draw): per_run a list of {noise seed: metrics}."""
    return list(metrics.mean_and_spread([x[key] for draws in per_run for x in draws.values()]))


# ---- The reproduction -------------------------------------------------------------------------


def reproduce(cfg: ReproduceConfig):
    """Train what the tables need and is missing (finished runs are reused), timing each stage:
    the base, the planners, the knob sweep, every method x seed (knob methods at the chosen
    value), then the adaptation-data study and the design studies."""
    root, flags = run_root(cfg), stage_flags(cfg)
    jobs = [("base", pretrain.main, []), ("planner", train_planner.main, [])]
    if cfg.planner_ablations:
        jobs += [(PLANNERS[v][0], train_planner.main, list(PLANNERS[v][3])) for v in ("interactive", "state_language")]
    default_stage1 = pp.METHODS[pp.PROPOSED].planner_run
    runs = dict.fromkeys(pp.METHODS[m].planner_run for m in cfg.method_list if pp.METHODS[m].planner_run)
    runs = [(folder, stage1) for folder, stage1 in runs if (folder, stage1) != default_stage1]  # planner_histogram
    jobs += [(folder, train_planner.main, ["--method", stage1]) for folder, stage1 in runs]
    stage, d = stage_config(cfg), trainer.setup_device(cfg.device)
    timings = Timings(root, str(d.device))
    # 1. the dataset (generated when missing), split.json, normalizer.json
    have = (trainer.task_dataset(cfg) / "meta" / "info.json").is_file()
    D = timings.run("dataset", lambda: trainer.prepare_data(stage, d), have)
    # 2. base, planners, in dependency order; the base of the mixture regime is shared (trainer.base_folder)
    #    and, where none is there, the released one (trainer.install_released_base)
    trainer.install_released_base(stage, trainer.model_config(stage, D, method="original"), d)
    run_jobs(root, [(name, main, flags + extra) for name, main, extra in jobs], timings)
    # 3. the knob sweep on held-out training episodes, then every method x seed
    chosen = {m: r["chosen"] for m, r in sweep_knobs(cfg)["methods"].items()}
    method_jobs = [
        (f"actions/{m}/seed{s}", train_actions.main, flags + ["--method", m, "--seed", str(s)] + knob_flag(m, chosen))
        for m in cfg.method_list
        for s in range(cfg.seeds)
    ]
    run_jobs(root, method_jobs, timings)
    # 4. the adaptation-data study (its runs in train<N>/; the whole split's are the ones above), the design studies
    study_adaptation_data(cfg)
    study_design(cfg)


def knob_flag(method, chosen) -> list[str]:
    """--aux-weight of a method with an extra knob, at the sweep's choice."""
    return ["--aux-weight", repr(chosen[method])] if method in chosen else []


# ---- Knob sweep: each baseline's extra knob chosen on held-out training episodes -----------------


def sweep_knobs(cfg: ReproduceConfig) -> dict:
    """Fair baselines (--study knobs): every method of --methods with an extra knob
    (Method.knob, e.g. the histogram's hist_weight) trains at each value of pp.KNOB_VALUES,
    seed 0, on the training split less its last len(val) episodes (--holdout), and is scored on
    those held-out training episodes, never on the validation split that Table 1 reports. The
    value with the lowest overall joint MAE (mean over the noise draws) is chosen. Written to
    <root>/knobs.json, reused once it covers every such method."""
    root = run_root(cfg)
    file = root / STUDIES["knobs"][0]
    methods = [m for m in cfg.method_list if pp.METHODS[m].knob]
    saved = trainer.read_json(file) if file.is_file() else {"methods": {}}
    if all(m in saved["methods"] for m in methods):
        write_study(root, "knobs", saved, knob_table(saved))
        return saved
    hcfg = stage_config(cfg, holdout=True)
    hold, flags = run_root(hcfg), stage_flags(cfg) + ["--holdout"]
    default_stage1 = pp.METHODS[pp.PROPOSED].planner_run[1]
    jobs, names = {}, {}
    for m in methods:
        M = pp.METHODS[m]
        if M.planner_run:  # the planner it reads, trained on the held-in episodes too
            folder, stage1 = M.planner_run
            jobs[folder] = (train_planner.main, flags + ([] if stage1 == default_stage1 else ["--method", stage1]))
        for v in pp.KNOB_VALUES:
            names[m, v] = name = f"{m}-{M.knob}-{v:g}"
            argv = ["--method", m, "--aux-weight", repr(v), "--name", name, "--seed", "0"]
            jobs[f"actions/{name}/seed0"] = (train_actions.main, flags + argv)
    print(f"knob sweep: {len(names)} runs in {hold}, scored on held-out training episodes", flush=True)
    run_jobs(hold, [(k, main, argv) for k, (main, argv) in jobs.items()], Timings(hold, cfg.device))
    D = trainer.prepare_data(hcfg, trainer.setup_device(cfg.device))
    scores = score_runs(cfg, D, [hold / "actions" / name / "seed0" for name in names.values()])
    result = {
        "scored_on": {"episodes": D.split["val"], "what": "held-out training episodes (--holdout)"},
        "values": list(pp.KNOB_VALUES),
        "methods": {},
    }
    for m in methods:
        draws = {v: scores[str(hold / "actions" / names[m, v] / "seed0")] for v in pp.KNOB_VALUES}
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


# ---- Adaptation data: PhasePlan - Original against the number of adaptation episodes -------------


def study_adaptation_data(cfg: ReproduceConfig) -> dict:
    """When does the plan help (--study adaptation-data): Original and PhasePlan adapted on the
    first N training episodes, N in --sizes and the whole training split (Table 1's runs), each
    with its own stage-1 planner, the same base, budget, validation windows and noise draws,
    seeds 0..seeds-1. The gap PhasePlan - Original is taken per (seed, noise draw) pair (the same
    training order and noise) and reported as mean ± sample std. Writes <root>/adaptation_data.json,
    adaptation_data.md and adaptation_data.png; runs in <root>/train<N>/."""
    root, flags, d = run_root(cfg), stage_flags(cfg), trainer.setup_device(cfg.device)
    full = len(trainer.prepare_data(stage_config(cfg), d).split["train"])
    sizes = sorted({int(n) for n in cfg.sizes.split(",") if n and int(n) < full}) + [full]
    methods, seeds = ("original", pp.PROPOSED), range(cfg.seeds)
    timings = Timings(root, str(d.device))
    for n in sizes:
        sub = [] if n == full else ["--train-episodes", str(n)]
        jobs = [("planner", train_planner.main, flags + sub)]
        jobs += [
            (f"actions/{m}/seed{s}", train_actions.main, flags + sub + ["--method", m, "--seed", str(s)])
            for m in methods
            for s in seeds
        ]
        run_jobs(root if n == full else root / f"train{n}", jobs, timings, prefix="" if n == full else f"train{n}/")
    rows = []
    for n in sizes:
        r = root if n == full else root / f"train{n}"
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
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    evaluate.pyplot().close(fig)


# ---- Design studies: inverse-phase-frequency weighting, box-level attention supervision ----------

DESIGN_METRICS = ("release_hand_accuracy", "joint_mae", "cross_phase_joint_mae")
BOX_WEIGHT = 1.0  # λ_box of the design study: L_phase and L_box are both negative log-likelihoods (not tuned)
BOX_KEYS = ("attention_share", "accuracy", "macro_f1")


def box_planners(seeds) -> dict:
    """(variant, seed) -> the planner folder of the box-supervision study: without (Table 1's
    planner for seed 0) and with --box-weight BOX_WEIGHT."""
    out = {("without", s): "planner" if s == 0 else f"planner-seed{s}" for s in seeds}
    return out | {("with", s): f"planner-box-seed{s}" for s in seeds}


def design_jobs(cfg, root, planners, variants, box_actions) -> list:
    """The design studies' runs in order: the planners without and with --box-weight, PhasePlan
    without and with inverse-frequency weighting, PhasePlan on the seed-0 box planner."""
    flags, seeds = stage_flags(cfg), range(cfg.seeds)
    phaseplan = lambda s: flags + ["--method", pp.PROPOSED, "--seed", str(s)]  # stage 2 of PhasePlan, seed s
    jobs = [("planner", train_planner.main, flags)]
    for (v, s), folder in planners.items():
        box = ["--box-weight", repr(BOX_WEIGHT)] if v == "with" else []
        if folder != "planner":
            jobs.append((folder, train_planner.main, flags + ["--seed", str(s), "--name", folder, *box]))
    for variant, folder in variants.items():
        extra = ["--phase-weighting", "inverse_frequency", "--name", folder] if variant == "with" else []
        jobs += [(f"actions/{folder}/seed{s}", train_actions.main, phaseplan(s) + extra) for s in seeds]
    box = ["--name", box_actions, "--planner", str(root / planners["with", 0])]
    return jobs + [(f"actions/{box_actions}/seed{s}", train_actions.main, phaseplan(s) + box) for s in seeds]


def study_design(cfg: ReproduceConfig) -> dict:
    """The paper's design studies (Sec. 4.3), on the default base, Table 1's windows, noise draws
    and budget, seeds 0..seeds-1. Inverse-phase-frequency weighting: PhasePlan trained with
    --phase-weighting inverse_frequency (actions/phaseplan-ipf/) against Table 1's PhasePlan;
    hand accuracy at the RELEASE positions, overall and cross-phase joint MAE, mean ± sample std
    over seeds x draws. Box-level supervision: planners of seeds 0..seeds-1 without and with
    --box-weight (their attention share inside the boxes and phase metrics, over planner seeds),
    and PhasePlan's stage 2 (seeds 0..seeds-1) on the seed-0 box planner (actions/phaseplan-box/)
    against Table 1's PhasePlan, which uses the seed-0 planner. Writes <root>/design_studies.json,
    design_studies.md and attention_maps.png."""
    root, d, seeds = run_root(cfg), trainer.setup_device(cfg.device), range(cfg.seeds)
    planners, box_actions = box_planners(seeds), f"{pp.PROPOSED}-box"
    variants = {"without": pp.PROPOSED, "with": f"{pp.PROPOSED}-ipf"}
    run_jobs(root, design_jobs(cfg, root, planners, variants, box_actions), Timings(root, str(d.device)))
    D = trainer.prepare_data(stage_config(cfg), d)
    folders = {(v, s): root / "actions" / f / f"seed{s}" for v, f in variants.items() for s in seeds}
    folders |= {("box", s): root / "actions" / box_actions / f"seed{s}" for s in seeds}
    scores = score_runs(cfg, D, folders.values())

    def rows_of(names):
        return {
            v: {k: pooled([scores[str(folders[n, s])] for s in seeds], k) for k in DESIGN_METRICS}
            for v, n in names.items()
        }

    weights = trainer.read_json(folders["with", 0] / "summary.json")["phase_weights"]
    result = {"inverse_frequency": {"rows": rows_of({"without": "without", "with": "with"}), "phase_weights": weights}}
    result["inverse_frequency"] |= {"seeds": list(seeds), "noise_draws": cfg.noise_draws}
    result["box_supervision"] = {
        "box_weight": BOX_WEIGHT,
        "labels": list(data.BOX_LABELS),
        "planners": box_attention(cfg, D, {k: root / f for k, f in planners.items()}, d.device, root),
        "actions": rows_of({"without": "without", "with": "box"}),
        "seeds": list(seeds),
        "noise_draws": cfg.noise_draws,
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
    """Head images of n validation windows (in ACT, boxes visible) with the planner's attention
    over the head image's tokens (mean over h), without and with box-level supervision; the
    annotated boxes drawn on top."""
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

STUDY_RUNS = {"knobs": sweep_knobs, "adaptation-data": study_adaptation_data, "design": study_design}


def main(argv=None):
    """A study alone (--study), else the whole reproduction and then the evaluation. Bad input (a
    bad flag, a damaged dataset, a failing stage) ends as one line, not a traceback."""
    try:
        cfg = parse_config(argv)
        if cfg.study:
            return STUDY_RUNS[cfg.study](cfg)
        reproduce(cfg)
        return evaluate.evaluate_folder(evaluate_config(cfg))
    except (StageError, FlagError, data.DatasetError) as err:
        raise SystemExit(f"error: {err}") from None
    except KeyboardInterrupt:
        raise SystemExit("interrupted: run the same command again to continue (finished runs are reused)") from None


if __name__ == "__main__":
    main()
