"""Offline evaluation: future-phase metrics, joint-action metrics, Table 1, the planner and
action ablations, plots and a report (paper Sec. 3.2 baselines and metrics, Sec. 4.1 results,
Table 1, Sec. 4.3 ablations).

Usage:
    python evaluate.py [--preset tiny|default|paper] [--runs runs] [--device auto|cpu|cuda]
    python evaluate.py --reproduce [--preset tiny|default|paper] [--seeds 3]
        [--methods original,histogram,...] [--no-planner-ablations] [--sizes 10,30]
    python evaluate.py --base-data task [--reproduce]      # the task-fitted regime, <runs>/<preset>-taskbase
    python evaluate.py --study knobs                       # each extra knob swept on held-out training episodes
    python evaluate.py --study adaptation-data --sizes 10,30   # PhasePlan - Original vs adaptation episodes

The first evaluates whatever finished runs <runs>/<preset> holds, on the full windows of the
validation split of <runs>/<preset>/split.json (metrics in radians, normalizer.json's
unnormalize; --noise-draws fixed flow-noise tensors, seeds noise_seed, noise_seed + 1, ..., each
shared by every method and seed). The second first
trains what the tables need and is missing, by calling pretrain.py, train_planner.py and
train_actions.py with --resume (finished runs are reused): the dataset, the base policy (the
released one, bases/<preset>, where it applies: trainer.install_released_base), the planner
and its ablations (planner_interactive, planner_state_language, planner_histogram), the knob
sweep (knobs.json), every method x seeds 0..seeds-1 (a method with an extra knob at the sweep's
choice), then the adaptation-data study; each stage's wall time goes to timings.json.

Prints Table 1 (with the paper's numbers beside ours), the planner table (full inputs,
state + language, shuffled RGB, interactive queries; accuracy per horizon h), the action
ablations and the validation window counts; a missing run shows "—" and the command that
makes it. Writes into <runs>/<preset>/: report.md (the tables and plots), metrics.json
(everything, machine-readable; undefined values are null), accuracy_vs_horizon.png,
confusion_planner.png, examples.png (ground-truth vs predicted phase plans and joint chunks).
Into every evaluated run folder: predictions.npz (planner/ also predictions_shuffled_rgb.npz),
the run's validation predictions; metrics_from_predictions(path) recomputes its metrics.

Spreads: Table 1 and the action ablations show mean ± sample std over every (training seed s,
noise draw d) result x_{s,d} (metrics.json: actions.<method>.mean_spread_seeds_draws, from
per_draw.<s>.<noise seed>); the planner metrics (no noise) over the seeds (mean_spread, which
with per_seed also keeps the first draw's action metrics over the seeds).

predictions.npz (N full validation windows, D noise draws; all actions unnormalized, radians; a run with
ModelConfig.actions "delta" keeps the arm's dimensions of target and actions relative to s_t, which
leaves every error metric as it is):
    episode, episode_index, frame (N,)  the window: position in the dataset's episode list (as
                                        data.WindowDataset's "episode"), LeRobot episode_index, t
    phase, valid (N, H); full (N,)      ground-truth labels z, valid positions, full windows
    target (N, H, d_a)                  ground-truth actions a_gt
    fps (), hand (1,) or (0,)           frame rate; the hand dimension (none: empty)
    p (N, H, K)                         the planner's probabilities (planner runs; WITH_PLANNER methods)
    perm (N,)                           shuffled RGB: window n saw the images of window perm[n]
    actions (D, N, H, d_a), noise_seeds (D,)   predicted chunks a_pred per draw (stage-2 runs)

The metric formulas are in metrics.py.
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch

import data
import metrics
import phaseplan as pp
import pretrain
import train_actions
import train_planner
import trainer
from flags import opt
from trainer import OPERATORS, StageError, command, is_finished, run_root

# ---- Configuration ----------------------------------------------------------------------------


@dataclass
class EvalConfig(trainer.DataFlags):
    """Offline evaluation of <runs>/<preset>; with --reproduce, first the runs it needs."""

    preset: str = opt("default", "model, dataset and run-folder preset", tuple(pp.PRESETS))
    runs: str = opt("runs", "root of the run folders: <runs>/<preset>/...")
    data: str = opt("", "the LeRobot dataset ('' = <runs>/<preset>/dataset, else the one split.json names)")
    base_data: str = opt(
        "mixture",
        "the regime: runs on the mixture-pretrained base (<runs>/<preset>) or the task-fitted one (-taskbase)",
        trainer.BASE_DATA,
    )
    train_episodes: int = opt(0, "evaluate the runs adapted on the first N training episodes (<root>/train<N>)")
    operator: str = opt(
        "human", "the demonstrations' operator: the human model (<runs>/<preset>) or scripted (-scripted)", OPERATORS
    )
    device: str = opt("auto", "auto = CUDA when present", ("auto", "cpu", "cuda"))
    reproduce: bool = opt(
        False,
        "first train every missing run the tables need (resumable: the knob sweep, every method x seed, "
        "the adaptation-data study), then evaluate",
    )
    study: str = opt(
        "",
        "run one study and stop: knobs (each extra knob swept on held-out training episodes), adaptation-data "
        "(PhasePlan - Original against the number of adaptation episodes) or design (the paper's design studies)",
        ("", "knobs", "adaptation-data", "design"),
    )
    sizes: str = opt("10,30", "adaptation-data: training-episode counts, besides the whole training split")
    seeds: int = opt(3, "stage-2 seeds 0..seeds-1 that --reproduce trains and the report expects")
    methods: str = opt(",".join(pp.METHODS), "comma-separated stage-2 methods --reproduce trains")
    planner_ablations: bool = opt(
        True, "--reproduce trains planner_interactive and planner_state_language (--no-planner-ablations skips them)"
    )
    batch_size: int = opt(256, "windows per inference batch")
    noise_seed: int = opt(0, "seed of the first flow-noise tensor (N, H, d_a) that every method and seed samples from")
    noise_draws: int = opt(3, "flow-noise draws, seeds noise_seed .. noise_seed + noise_draws - 1, each shared by all")
    shuffle_seed: int = opt(0, "seed of the fixed permutation giving each window another window's images")
    examples: int = opt(4, "validation windows drawn in examples.png (all but one cross phases)")

    @property
    def method_list(self):
        return [m for m in self.methods.split(",") if m]


PRESETS = {"tiny": dict(batch_size=128), "default": dict(), "paper": dict(batch_size=64)}  # 224 px images

# Table 1: overall joint MAE (rad), cross-phase joint MAE (rad), hand accuracy (phaseplan.METHOD_TABLE)
PAPER_TABLE1 = {m.name: m.paper for m in pp.METHOD_TABLE if m.group == "table1"}
TABLE1_REFERENCES = [m.name for m in pp.METHOD_TABLE if m.group == "table1" and not m.proposed and not m.identical_to]
ABLATIONS = [m.name for m in pp.METHOD_TABLE if m.group in ("ablation", "control")]
ACTION_COLUMNS = ("joint_mae", "cross_phase_joint_mae", "hand_accuracy")
TITLE = {  # row names; a method whose plan is the ground truth says that it reads the labels
    m.name: m.title + (" (reads the ground-truth future labels)" if m.needs_ground_truth else "")
    for m in pp.METHOD_TABLE
}
PLANNERS = {  # variant -> (run folder, images of another window, the paper's numbers, train_planner flags)
    "full": ("planner", False, "acc ≈92.5%, transition type ≈89%, macro-F1 >91%", ()),
    "state_language": ("planner_state_language", False, "macro-F1 ≈43%", ("--inputs", "state_language")),
    "shuffled_rgb": ("planner", True, "macro-F1 ≈36%", ()),
    "interactive": ("planner_interactive", False, "close to full, slightly lower", ("--queries", "interactive")),
}
# stage-2 runs whose planner is also evaluated after stage 2: the ordered plan conditions the actions through p
WITH_PLANNER = [m.name for m in pp.METHOD_TABLE if m.planner == "ordered" and m.plan_input == "p"]
FROZEN_VS_UNFROZEN = {  # planner_frozen -> (how the planner is treated in stage 2, what the paper reports)
    True: ("frozen after stage 1", "better transition type and timing, slightly lower joint error"),
    False: ("trained on in stage 2", "slightly higher per-position accuracy"),
}


def parse_config(argv=None) -> EvalConfig:
    """--preset picks the preset; every field has a flag (trainer.parse_config)."""
    cfg = trainer.parse_config(EvalConfig, PRESETS, argv, __doc__.split("\n\n")[0])
    if unknown := set(cfg.method_list) - set(pp.METHODS):
        raise StageError(f"--methods: unknown {', '.join(sorted(unknown))}; choose from {', '.join(pp.METHODS)}")
    if cfg.seeds < 1 or cfg.batch_size < 1 or cfg.noise_draws < 1:
        raise StageError("--seeds, --batch-size and --noise-draws must be >= 1")
    if cfg.train_episodes < 0:
        raise StageError(f"--train-episodes must be >= 0, got {cfg.train_episodes}")
    try:
        sizes = [int(n) for n in cfg.sizes.split(",") if n]
    except ValueError:
        raise StageError(f"--sizes must be comma-separated episode counts, got {cfg.sizes!r}") from None
    if any(n < 1 for n in sizes):
        raise StageError(f"--sizes must be >= 1, got {cfg.sizes!r}")
    return cfg


# ---- Reproduction: every missing run, resumable -------------------------------------------------


def stage_flags(cfg: EvalConfig) -> list[str]:
    """The flags every stage script gets from this evaluation's config."""
    flags = ["--preset", cfg.preset, "--runs", cfg.runs, "--device", cfg.device, "--resume"]
    flags += ["--base-data", cfg.base_data, "--operator", cfg.operator]
    flags += ["--data", cfg.data] if cfg.data else []
    return flags + [
        w
        for f in trainer.DATA_KEY_FIELDS
        if getattr(cfg, f)
        for w in (f"--{f.replace('_', '-')}", str(getattr(cfg, f)))
    ]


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


def reproduce(cfg: EvalConfig):
    """Train what the tables need and is missing (finished runs are reused), timing each stage:
    the base, the planners, the knob sweep, every method x seed (knob methods at the chosen
    value), then the adaptation-data study."""
    root, flags = run_root(cfg), stage_flags(cfg)
    jobs = [("base", pretrain.main, []), ("planner", train_planner.main, [])]
    if cfg.planner_ablations:
        jobs += [(PLANNERS[v][0], train_planner.main, list(PLANNERS[v][3])) for v in ("interactive", "state_language")]
    default_stage1 = pp.METHODS[pp.PROPOSED].planner_run
    runs = dict.fromkeys(pp.METHODS[m].planner_run for m in cfg.method_list if pp.METHODS[m].planner_run)
    jobs += [
        (folder, train_planner.main, ["--method", stage1])
        for folder, stage1 in runs
        if (folder, stage1) != default_stage1
    ]  # e.g. planner_histogram (histogram_film)
    stage, d = stage_config(cfg), trainer.setup_device(cfg.device)
    timings = Timings(root, str(d.device))
    # 1. the dataset (generated when missing), split.json, normalizer.json
    D = timings.run(
        "dataset", lambda: trainer.prepare_data(stage, d), (trainer.task_dataset(cfg) / "meta" / "info.json").is_file()
    )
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


# ---- Studies: the knob sweep (fair baselines) and adaptation data -------------------------------

KNOBS, STUDY, DESIGN = "knobs.json", "adaptation_data.json", "design_studies.json"  # in the run root


def stage_config(cfg: EvalConfig, **fields) -> trainer.StageConfig:
    """The stages' view of this evaluation (preset, runs, data, mapping, regime) for prepare_data and run_root."""
    keys = {f: getattr(cfg, f) for f in trainer.DATA_KEY_FIELDS}
    return trainer.StageConfig(
        preset=cfg.preset,
        runs=cfg.runs,
        data=cfg.data,
        base_data=cfg.base_data,
        operator=cfg.operator,
        device=cfg.device,
        **keys,
        **fields,
    )


def score_runs(cfg: EvalConfig, D, folders) -> dict:
    """{folder: {noise seed: action metrics}} of finished stage-2 runs on D's full validation
    windows, on the evaluation's noise draws; each run's predictions.npz goes into its folder."""
    mcfg = trainer.model_config(cfg, D)
    ds = D.windows("val", mcfg, full_only=True)
    W, noises = window_arrays(cfg, D, ds, mcfg), noise_tensors(cfg, len(ds), mcfg)
    device = trainer.setup_device(cfg.device).device
    return {str(f): predict_run(f, ds, cfg, device, W, noises, D)["actions"] for f in folders}


def predict_run(folder, ds, cfg, device, W, noises, D, phases=False) -> dict:
    """One stage-2 run on every noise draw (and its planner's p on the first, with `phases`):
    its predictions.npz written into the folder, and run_metrics of it."""
    model = trainer.load_run(folder, device).model
    outs = [infer(model, ds, cfg, device, eps, phases=phases and d == 0) for d, eps in enumerate(noises.values())]
    a = np.stack([D.normalizer.unnormalize(o["actions"], "action") for o in outs])  # (D, N, H, d_a) radians
    P = {**W, "actions": a, "noise_seeds": np.array(list(noises)), **({"p": outs[0]["p"]} if "p" in outs[0] else {})}
    write_predictions(P, predictions_file(folder))
    return {**run_metrics(P), "chunks": a}


def mean_over_draws(draws, key) -> float:
    return float(np.mean([r[key] for r in draws.values()]))


def sweep_knobs(cfg: EvalConfig) -> dict:
    """Fair baselines (--study knobs): every method of --methods with an extra knob
    (Method.knob, e.g. the histogram's hist_weight) trains at each value of pp.KNOB_VALUES,
    seed 0, on the training split less its last len(val) episodes (--holdout), and is scored on
    those held-out training episodes, never on the validation split that Table 1 reports. The
    value with the lowest overall joint MAE (mean over the noise draws) is chosen. Written to
    <root>/knobs.json, reused once it covers every such method."""
    file = run_root(cfg) / KNOBS
    methods = [m for m in cfg.method_list if pp.METHODS[m].knob]
    saved = trainer.read_json(file) if file.is_file() else {"methods": {}}
    if all(m in saved["methods"] for m in methods):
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
        rows = {
            v: {
                k: mean_over_draws(scores[str(hold / "actions" / names[m, v] / "seed0")], k)
                for k in ("joint_mae", "cross_phase_joint_mae", "hand_accuracy")
            }
            for v in pp.KNOB_VALUES
        }
        chosen = min(rows, key=lambda v: rows[v]["joint_mae"])
        result["methods"][m] = {
            "knob": pp.METHODS[m].knob,
            "scores": {repr(v): r for v, r in rows.items()},
            "chosen": chosen,
        }
    trainer.atomic_write(result, file)
    print(knob_table(result))
    return result


def knob_table(res) -> str:
    values = res["values"]
    rows = [
        [
            TITLE[m],
            f"`{r['knob']}`",
            *[f"{r['scores'][repr(v)]['joint_mae']:.6f}" for v in values],
            f"**{r['chosen']:g}**",
        ]
        for m, r in res["methods"].items()
    ]
    note = (
        f"\n\nOverall joint MAE (rad, mean over the noise draws) of seed 0 trained on the training split less "
        f"{len(res['scored_on']['episodes'])} held-out episodes, scored on those; Table 1 trains every seed at the "
        f"chosen value."
    )
    return md_table(["method", "knob", *[f"{v:g}" for v in values], "chosen"], rows) + note


STUDY_METRICS = ("joint_mae", "cross_phase_joint_mae", "hand_accuracy")


def study_adaptation_data(cfg: EvalConfig) -> dict:
    """When does the plan help (--study adaptation-data): Original and PhasePlan adapted on the
    first N training episodes, N in --sizes and the whole training split (Table 1's runs), each
    with its own stage-1 planner, the same base, budget, validation windows and noise draws,
    seeds 0..seeds-1. The gap PhasePlan - Original is taken per (seed, noise draw) pair (the same
    training order and noise) and reported as mean ± sample std. Writes <root>/adaptation_data.json,
    adaptation_data.md and adaptation_data.png; runs in <root>/train<N>/."""
    root, flags, d = run_root(cfg), stage_flags(cfg), trainer.setup_device(cfg.device)
    full = len(trainer.prepare_data(stage_config(cfg), d).split["train"])
    sizes = sorted({int(n) for n in cfg.sizes.split(",") if n and int(n) < full}) + [full]
    methods = ("original", pp.PROPOSED)
    timings = Timings(root, str(d.device))
    for n in sizes:
        sub = [] if n == full else ["--train-episodes", str(n)]
        r = root if n == full else root / f"train{n}"
        jobs = [("planner", train_planner.main, flags + sub)]
        jobs += [
            (f"actions/{m}/seed{s}", train_actions.main, flags + sub + ["--method", m, "--seed", str(s)])
            for m in methods
            for s in range(cfg.seeds)
        ]
        run_jobs(r, jobs, timings, prefix="" if n == full else f"train{n}/")
    rows = []
    for n in sizes:
        r = root if n == full else root / f"train{n}"
        D = trainer.prepare_data(stage_config(cfg, train_episodes=0 if n == full else n), d)
        folders = {(m, s): r / "actions" / m / f"seed{s}" for m in methods for s in range(cfg.seeds)}
        scores = score_runs(cfg, D, folders.values())
        per = {ms: scores[str(f)] for ms, f in folders.items()}  # (method, seed) -> {noise seed: metrics}
        row = {"episodes": n, "windows": int(next(iter(per.values()))[cfg.noise_seed]["windows"])}
        for k in STUDY_METRICS:
            for m in methods:
                row[f"{m}.{k}"] = list(
                    metrics.mean_and_spread([x[k] for s in range(cfg.seeds) for x in per[m, s].values()])
                )
            gap = [
                per[pp.PROPOSED, s][z][k] - per["original", s][z][k]
                for s in range(cfg.seeds)
                for z in per["original", s]
            ]
            row[f"gap.{k}"] = list(metrics.mean_and_spread(gap))
        rows.append(row)
    result = {
        "sizes": sizes,
        "seeds": cfg.seeds,
        "noise_draws": cfg.noise_draws,
        "methods": list(methods),
        "rows": rows,
    }
    trainer.atomic_write(result, root / STUDY)
    (root / "adaptation_data.md").write_text(adaptation_table(result) + "\n")
    plot_adaptation(root / "adaptation_data.png", result)
    print(adaptation_table(result))
    print(f"wrote {root / STUDY}, {root / 'adaptation_data.md'}, {root / 'adaptation_data.png'}")
    return result


def adaptation_table(res) -> str:
    def ms(x, scale=1.0, digits=6):
        return f"{scale * x[0]:.{digits}f} ± {scale * x[1]:.{digits}f}" if finite(x[0]) else "—"

    rows = []
    for r in res["rows"]:
        rel = 100 * r["gap.joint_mae"][0] / r["original.joint_mae"][0]
        rows.append(
            [
                r["episodes"],
                ms(r["original.joint_mae"]),
                ms(r[f"{pp.PROPOSED}.joint_mae"]),
                f"{ms(r['gap.joint_mae'])} ({rel:+.1f}%)",
                ms(r["gap.cross_phase_joint_mae"]),
                ms(r["gap.hand_accuracy"], 100, 2) + " pt",
            ]
        )
    header = [
        "adaptation episodes",
        "Original joint MAE",
        "PhasePlan joint MAE",
        "gap: joint MAE",
        "gap: cross-phase MAE",
        "gap: hand accuracy",
    ]
    note = (
        f"\n\nGap = PhasePlan - Original per (training seed, noise draw) pair, mean ± sample std over "
        f"{res['seeds']} seeds x {res['noise_draws']} draws; negative joint MAE = PhasePlan better. The same "
        f"validation windows for every row."
    )
    return md_table(header, rows) + note


def plot_adaptation(path, res):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = [r["episodes"] for r in res["rows"]]
    fig, axes = plt.subplots(1, 3, figsize=(11, 3.2))
    for ax, (k, label, scale) in zip(
        axes,
        (
            ("joint_mae", "overall joint MAE gap (rad)", 1),
            ("cross_phase_joint_mae", "cross-phase joint MAE gap (rad)", 1),
            ("hand_accuracy", "hand accuracy gap (points)", 100),
        ),
    ):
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
    plt.close(fig)


DESIGN_METRICS = ("release_hand_accuracy", "joint_mae", "cross_phase_joint_mae")


BOX_WEIGHT = 1.0  # λ_box of the design study: L_phase and L_box are both negative log-likelihoods (not tuned)


def box_planners(seeds) -> dict:
    """(variant, seed) -> the planner folder of the box-supervision study: without (Table 1's
    planner for seed 0) and with --box-weight BOX_WEIGHT."""
    out = {("without", s): "planner" if s == 0 else f"planner-seed{s}" for s in seeds}
    return out | {("with", s): f"planner-box-seed{s}" for s in seeds}


def study_design(cfg: EvalConfig) -> dict:
    """The paper's design studies (Sec. 4.3), on the default base, Table 1's windows, noise draws
    and budget, seeds 0..seeds-1. Inverse-phase-frequency weighting: PhasePlan trained with
    --phase-weighting inverse_frequency (actions/phaseplan-ipf/) against Table 1's PhasePlan;
    hand accuracy at the RELEASE positions, overall and cross-phase joint MAE, mean ± sample std
    over seeds x draws. Box-level supervision: planners of seeds 0..seeds-1 without and with
    --box-weight (their attention share inside the boxes and phase metrics, over planner seeds),
    and PhasePlan's stage 2 (seeds 0..seeds-1) on the seed-0 box planner (actions/phaseplan-box/)
    against Table 1's PhasePlan, which uses the seed-0 planner. Writes <root>/design_studies.json,
    design_studies.md and attention_maps.png."""
    root, flags, d = run_root(cfg), stage_flags(cfg), trainer.setup_device(cfg.device)
    name, seeds = f"{pp.PROPOSED}-ipf", range(cfg.seeds)
    planners = box_planners(seeds)
    variants = {"without": pp.PROPOSED, "with": name}
    jobs = [("planner", train_planner.main, flags)]
    for (v, s), folder in planners.items():
        box = ["--box-weight", repr(BOX_WEIGHT)] if v == "with" else []
        if folder != "planner":
            jobs.append((folder, train_planner.main, flags + ["--seed", str(s), "--name", folder, *box]))
    for variant, folder in variants.items():
        extra = ["--phase-weighting", "inverse_frequency", "--name", name] if variant == "with" else []
        jobs += [
            (
                f"actions/{folder}/seed{s}",
                train_actions.main,
                flags + ["--method", pp.PROPOSED, "--seed", str(s), *extra],
            )
            for s in seeds
        ]
    box_actions = f"{pp.PROPOSED}-box"
    jobs += [
        (
            f"actions/{box_actions}/seed{s}",
            train_actions.main,
            flags
            + ["--method", pp.PROPOSED, "--seed", str(s), "--name", box_actions]
            + ["--planner", str(root / planners["with", 0])],
        )
        for s in seeds
    ]
    run_jobs(root, jobs, Timings(root, str(d.device)))
    D = trainer.prepare_data(stage_config(cfg), d)
    folders = {(v, s): root / "actions" / f / f"seed{s}" for v, f in variants.items() for s in seeds}
    folders |= {("box", s): root / "actions" / box_actions / f"seed{s}" for s in seeds}
    scores = score_runs(cfg, D, folders.values())

    def rows_of(names):
        return {
            v: {
                k: list(metrics.mean_and_spread([x[k] for s in seeds for x in scores[str(folders[n, s])].values()]))
                for k in DESIGN_METRICS
            }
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
    trainer.atomic_write(result, root / DESIGN)
    (root / "design_studies.md").write_text(design_table(result) + "\n")
    print(design_table(result))
    return result


@torch.no_grad()
def attention_share(model, ds, cfg, device) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The planner's box attention share per window with a box (phaseplan.box_attention_share,
    mean over h), its p (N, H, K) and its attention over the head image, mean over h (N, N_v)."""
    shares, ps, maps = [], [], []
    for _, batch in batches(ds, cfg.batch_size):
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
    W = window_arrays(cfg, D, ds, mcfg)
    per, maps = {}, {}
    for (v, s), folder in planners.items():
        model = trainer.load_run(folder, device, ("encoder", "planner")).model
        share, p, maps[v, s] = attention_share(model, ds, cfg, device)
        ph = run_metrics({**W, "p": p})["phase"]
        per.setdefault(v, []).append({"attention_share": float(share.mean()), **{k: ph[k] for k in BOX_KEYS[1:]}})
    plot_attention(root / "attention_maps.png", ds, maps[("without", 0)], maps[("with", 0)], grid)
    return {
        v: {k: list(metrics.mean_and_spread([r[k] for r in runs])) for k in BOX_KEYS} | {"per_seed": runs}
        for v, runs in per.items()
    }


BOX_KEYS = ("attention_share", "accuracy", "macro_f1")


def plot_attention(path, ds, without, with_box, grid, n=3):
    """Head images of n validation windows (in ACT, boxes visible) with the planner's attention
    over the head image's tokens (mean over h), without and with box-level supervision; the
    annotated boxes drawn on top."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    boxes = data.read_boxes(ds.demos.data.root)
    pick = [n_ for n_ in range(len(ds)) if int(ds[n_]["phase"][0]) == data.ACT and ds[n_]["box_mask"].any()]
    pick = [pick[int(k)] for k in np.linspace(0, len(pick) - 1, n).round()] if pick else []
    fig, axes = plt.subplots(2, max(len(pick), 1), figsize=(3 * max(len(pick), 1), 6.2), squeeze=False)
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
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def design_table(res) -> str:
    r = res["inverse_frequency"]["rows"]
    rel = 100 * (r["with"]["joint_mae"][0] / r["without"]["joint_mae"][0] - 1)

    def ms(x, scale=1.0, digits=6, unit=""):
        return f"{scale * x[0]:.{digits}f} ± {scale * x[1]:.{digits}f}{unit}"

    rows = [
        [
            f"inverse-phase-frequency weighting, {v}",
            ms(r[v]["release_hand_accuracy"], 100, 2, "%"),
            ms(r[v]["joint_mae"]),
            ms(r[v]["cross_phase_joint_mae"]),
            paper,
        ]
        for v, paper in (("without", "82.6% RELEASE hand"), ("with", "84.3% RELEASE hand, joint MAE +1.3%"))
    ]
    w = ", ".join(f"{p} {x:.2f}" for p, x in zip(data.PHASES, res["inverse_frequency"]["phase_weights"]))
    note = (
        f"\n\nPhasePlan with each valid position's flow loss weighted by its phase's inverse frequency in the "
        f"training windows (weights {w}; mean 1) vs without; overall joint MAE {rel:+.1f}%. Mean ± sample std over "
        f"{len(res['inverse_frequency']['seeds'])} seeds x {res['inverse_frequency']['noise_draws']} noise draws."
    )
    header = ["design study", "hand accuracy at RELEASE", "overall joint MAE", "cross-phase joint MAE", "paper"]
    out = md_table(header, rows) + note
    b = res.get("box_supervision")
    if not b:
        return out + " Box-level attention supervision: not run (evaluate.py --study design)."
    P, A = b["planners"], b["actions"]
    rows = [
        [
            f"box-level supervision, {v}",
            ms(P[v]["attention_share"], 100, 1, "%"),
            ms(P[v]["accuracy"], 100, 1, "%"),
            ms(P[v]["macro_f1"], 100, 1, "%"),
            ms(A[v]["joint_mae"]),
            ms(A[v]["cross_phase_joint_mae"]),
            paper,
        ]
        for v, paper in (("without", "≈8.5% of attention inside"), ("with", "≈81.2% inside; action metrics comparable"))
    ]
    header = ["design study", "attention inside boxes", "planner accuracy", "macro-F1", "joint MAE", "cross-phase MAE"]
    note = (
        f"\n\nThe planner queries' cross-attention over the head image's tokens (mean over layers, heads and h), "
        f"share on tokens inside the {', '.join(b['labels'])} boxes, on the full validation windows with a box; "
        f"L_phase + {b['box_weight']:g} L_box in stage 1. Planner columns: mean ± sample std over planner seeds "
        f"{b['seeds']}; action columns: PhasePlan's stage 2, seeds {b['seeds']} x {b['noise_draws']} noise draws, on "
        f"the seed-0 planner of each row. Picture: attention_maps.png."
    )
    return out + "\n\n" + md_table(header + ["paper"], rows) + note


# ---- Inputs: the validation split's full windows, run folders, models ---------------------------


def run_folders(root):
    return [root / "base", *sorted(root.glob("planner*")), *sorted(root.glob("actions/*/seed*"))]


def load_data(cfg, d) -> trainer.Data:
    """The dataset, split and normalizer the runs were made with; nothing is generated here."""
    root = run_root(cfg)
    if not (root / "split.json").is_file() or not any(is_finished(f) for f in run_folders(root)[1:]):
        raise StageError(
            f"nothing to evaluate in {root}: run {command('evaluate.py', cfg, '--reproduce')}  "
            f"(or {command('train_planner.py', cfg)}, then {command('train_actions.py', cfg)})"
        )
    split = json.loads((root / "split.json").read_text())
    own = root / "dataset"
    folder = cfg.data or (str(own) if (own / "meta" / "info.json").is_file() else split["dataset"])
    if not (Path(folder) / "meta" / "info.json").is_file():
        raise StageError(f"{root / 'split.json'} names the dataset {folder}, which is missing: pass --data")
    return trainer.prepare_data(replace(cfg, data=folder), d)


def check_runs(cfg, D, mcfg):
    """Refuse run folders made for another preset, dataset or model shape than this folder's."""
    split_file = run_root(cfg) / "split.json"
    model = json.loads(json.dumps(asdict(mcfg)))
    want = {
        "script.preset": cfg.preset,
        "dataset.fingerprint": D.fingerprint,
        **{f"model.{k}": model[k] for k in trainer.BASE_MODEL_FIELDS},
    }
    for folder in run_folders(run_root(cfg)):
        if not (folder / "config.json").is_file():
            continue
        r = json.loads((folder / "config.json").read_text())
        mixture = r["stage"] == "pretrain" and r["script"].get("base_data") == "mixture"  # never saw this data
        have = {
            "script.preset": r["script"].get("preset"),
            "dataset.fingerprint": D.fingerprint if mixture else r["dataset"]["fingerprint"],
            **{f"model.{k}": trainer.saved_model(r).get(k) for k in trainer.BASE_MODEL_FIELDS},
        }
        for key, value in want.items():
            if have[key] != value:
                raise StageError(
                    f"{folder} was made with {key} = {have[key]!r}, but {split_file} and the "
                    f"{cfg.preset} preset have {key} = {value!r}: one configuration per --runs "
                    f"folder (move that run away, or retrain it with --overwrite)"
                )


def batches(ds, size, perm=None):
    """(first window, batch) over the windows in order; with perm (N,), window n gets the head
    and wrist images of window perm[n] (shuffled RGB)."""
    keys = trainer.MODEL_KEYS + ("actions_raw",) + (("box_mask",) if ds.box_masks is not None else ())
    for n0 in range(0, len(ds), size):
        idx = range(n0, min(n0 + size, len(ds)))
        items = [ds[n] for n in idx]
        batch = {k: torch.stack([it[k] for it in items]) for k in keys}
        if perm is not None:
            other = [ds[int(perm[n])] for n in idx]
            batch["head"], batch["wrist"] = (torch.stack([it[v] for it in other]) for v in ("head", "wrist"))
        yield n0, batch


def derangement(n, seed):
    """A fixed permutation without fixed points: one cycle through a random order."""
    order = torch.randperm(n, generator=torch.Generator().manual_seed(seed))
    perm = torch.empty_like(order)
    perm[order] = order.roll(1)  # order[i] -> order[i - 1]
    return perm


@torch.no_grad()
def infer(model, ds, cfg, device, noise=None, phases=False, perm=None):
    """One pass: chunks (N, H, d_a) normalized, sampled from `noise`, and/or the planner's p (N, H, K)."""
    out = {"actions": [], "p": []}
    for n0, batch in batches(ds, cfg.batch_size, perm):
        batch = trainer.to_device(batch, device)
        if noise is not None:
            eps = noise[n0 : n0 + len(batch["state"])].to(device)  # (B, H, d_a), fixed per window
            out["actions"].append(model.sample_actions(batch, noise=eps).cpu())
        if phases:
            out["p"].append(model.predict_phases(batch).cpu())
    return {k: torch.cat(v).double().numpy() for k, v in out.items() if v}


# ---- Evaluation -------------------------------------------------------------------------------


PREDICTIONS = "predictions.npz"  # in every evaluated run folder (the module docstring lists its arrays)


def predictions_file(folder, shuffled=False):
    return Path(folder) / (PREDICTIONS.replace(".npz", "_shuffled_rgb.npz") if shuffled else PREDICTIONS)


def write_predictions(P, path):
    """The arrays P into path (.npz) through a temporary file and a rename, like trainer.atomic_write."""
    tmp = Path(f"{path}.tmp")
    with open(tmp, "wb") as f:
        np.savez(f, **P)
    os.replace(tmp, path)


def run_metrics(P) -> dict:
    """The metrics of one run's predictions (the arrays of a predictions.npz), full windows only:
    "phase": metrics.phase_metrics of p (with the timing error in seconds too) when P holds p;
    "actions": {noise seed: metrics.action_metrics of that draw's chunks, and the hand accuracy
    on the positions whose ground truth is RELEASE} when P holds actions."""
    keep = np.asarray(P["full"], bool)  # (N,)
    z, valid, a_gt = P["phase"][keep], P["valid"][keep], P["target"][keep]
    hand = int(P["hand"][0]) if len(P["hand"]) else None
    out = {}
    if "p" in P:
        out["phase"] = metrics.phase_metrics(z, P["p"][keep], valid, P["p"].shape[-1])
        out["phase"]["transition_timing_error_s"] = out["phase"]["transition_timing_error"] / float(P["fps"])
    if "actions" in P:
        release = valid & (z == data.RELEASE)  # (N, H)
        out["actions"] = {
            int(seed): {
                **metrics.action_metrics(a[keep], a_gt, z, valid, hand=hand),
                "release_hand_accuracy": metrics.hand_accuracy(a[keep], a_gt, release, hand),
            }
            for seed, a in zip(P["noise_seeds"], P["actions"])
        }
    return out


def metrics_from_predictions(path) -> dict:
    """Recompute a run's metrics from its predictions.npz with metrics.py alone (run_metrics):
    {"phase": ..., "actions": {noise seed: ...}}, the numbers metrics.json holds for that run
    (planner.<variant>; actions.<method>.per_draw.<seed> and per_seed's planner_* keys)."""
    with np.load(path) as f:
        return run_metrics({k: f[k] for k in f.files})


def evaluate_planners(root, cfg, ds, W, device):
    """Phase metrics of every planner variant present, and the full planner's p (N, H, K);
    the transition timing error also in seconds at the dataset's fps. W: the windows' arrays
    of predictions.npz, which each variant's file gets with its p."""
    perm, results, p_full = derangement(len(ds), cfg.shuffle_seed), {}, None
    for name, (folder, shuffled, _, _) in PLANNERS.items():
        if is_finished(root / folder):
            model = trainer.load_run(root / folder, device, ("encoder", "planner")).model
            p = infer(model, ds, cfg, device, phases=True, perm=perm if shuffled else None)["p"]
            P = {**W, "p": p, **({"perm": perm.numpy()} if shuffled else {})}
            write_predictions(P, predictions_file(root / folder, shuffled))
            results[name] = {"run": folder, "shuffled_rgb": shuffled, **run_metrics(P)["phase"]}
            p_full = p if name == "full" else p_full
            print(
                f"planner {name}: accuracy {100 * results[name]['accuracy']:.1f}%, macro-F1 "
                f"{100 * results[name]['macro_f1']:.1f}%",
                flush=True,
            )
    return results, p_full


PLANNER_KEYS = (  # the phase metrics a stage-2 run with a planner reports as planner_<key>
    "accuracy",
    "transition_type_accuracy",
    "transition_type_accuracy_all",
    "transition_timing_error",
    "timing_coverage",
    "macro_f1",
)


def evaluate_actions(root, cfg, ds, W, noises, D, device):
    """Every finished method x seed on every noise draw: {method: {seed: {noise seed: action
    metrics (radians)}}}, {method: {seed: planner metrics}} (WITH_PLANNER methods) and the chunks
    {(method, seed): (D, N, H, d_a)}; each run's predictions.npz goes into its folder."""
    draws, planner, chunks = {}, {}, {}
    for m in pp.METHODS:
        for folder in sorted((root / "actions" / m).glob("seed*"), key=lambda f: int(f.name[4:])):
            if not is_finished(folder):
                continue
            s = int(folder.name[4:])
            r = predict_run(folder, ds, cfg, device, W, noises, D, phases=m in WITH_PLANNER)
            a = r["chunks"]
            draws.setdefault(m, {})[s] = r["actions"]
            if "phase" in r:
                planner.setdefault(m, {})[s] = {f"planner_{k}": r["phase"][k] for k in PLANNER_KEYS}
            chunks[m, s] = a
            mae = ", ".join(f"{x['joint_mae']:.6f}" for x in r["actions"].values())
            hand = ", ".join(f"{100 * x['hand_accuracy']:.2f}" for x in r["actions"].values())
            print(
                f"{m} {folder.name}: joint MAE {mae} rad, hand {hand}% (noise draws {', '.join(map(str, noises))})",
                flush=True,
            )
    return draws, planner, chunks


def over_seeds(per_seed):
    """{metric: [mean, spread]} over the seeds of every scalar metric."""
    keys = [k for k, v in next(iter(per_seed.values())).items() if np.isscalar(v)]
    return {k: list(metrics.mean_and_spread([r[k] for r in per_seed.values()])) for k in keys}


def action_results(draws, planner, first):
    """metrics.json's entry of one method from {seed: {noise seed: action metrics}} and {seed:
    planner metrics}: per_seed (the first draw's action metrics and the planner's) with
    mean_spread over the seeds, per_draw, and mean_spread_seeds_draws over every (seed, draw)."""
    per_seed = {s: {**draws[s][first], **planner.get(s, {})} for s in sorted(draws)}
    pooled = {f"{s}/{d}": r for s in sorted(draws) for d, r in draws[s].items()}  # S x D results
    return {
        "seeds": sorted(draws),
        "noise_seeds": list(draws[min(draws)]),
        "per_seed": per_seed,
        "mean_spread": over_seeds(per_seed),
        "per_draw": draws,
        "mean_spread_seeds_draws": over_seeds(pooled),
    }


def missing_runs(root, cfg, planners, actions):
    """{row: command} of every run the tables expect and do not find finished."""
    missing = {}
    for name, (folder, _, _, extra) in PLANNERS.items():
        if name not in planners:
            resume = ["--resume"] if (root / folder / "config.json").is_file() else []
            missing[f"planner {name}"] = command("train_planner.py", cfg, *extra, *resume)
    for m in pp.METHODS:
        for s in range(cfg.seeds):
            if s not in actions.get(m, {}):
                resume = ["--resume"] if (root / "actions" / m / f"seed{s}" / "config.json").is_file() else []
                missing[f"{m} seed{s}"] = command("train_actions.py", cfg, "--method", m, "--seed", str(s), *resume)
    return missing


def window_arrays(cfg, D, ds, mcfg) -> dict:
    """The windows' arrays of every predictions.npz: ids, labels, masks, targets (radians)."""
    cat = {k: [] for k in ("actions_raw", "phase", "valid")}
    for _, batch in batches(ds, cfg.batch_size):
        for k in cat:
            cat[k].append(batch[k])
    hand = D.demos.keys.hand_dim
    return {
        "episode": ds.index[:, 0],
        "episode_index": np.array([D.demos.episodes[i].episode_index for i in ds.index[:, 0]], np.int64),
        "frame": ds.index[:, 1],
        "full": ds.index[:, 2].astype(bool),
        "phase": torch.cat(cat["phase"]).numpy(),  # (N, H)
        "valid": torch.cat(cat["valid"]).numpy(),  # (N, H)
        "target": torch.cat(cat["actions_raw"]).double().numpy(),  # (N, H, d_a) radians
        "fps": np.float64(D.demos.fps),
        "hand": np.array([] if hand is None else [hand % mcfg.d_a], np.int64),
    }


def noise_tensors(cfg, n, mcfg) -> dict:
    """noise seed -> (n, H, d_a) flow noise, the same tensor for every method and seed."""
    return {
        s: torch.randn((n, mcfg.H, mcfg.d_a), generator=torch.Generator().manual_seed(s))
        for s in range(cfg.noise_seed, cfg.noise_seed + cfg.noise_draws)
    }


def evaluate_folder(cfg: EvalConfig) -> dict:
    """Evaluate <runs>/<preset>: print the tables, write report.md, metrics.json and the plots."""
    root = run_root(cfg)
    # 1. data, split and normalizer of the runs; every run folder checked against them
    d = trainer.setup_device(cfg.device)
    D = load_data(cfg, d)
    mcfg = trainer.model_config(cfg, D)
    check_runs(cfg, D, mcfg)
    # 2. the full validation windows: targets in radians, per noise draw one flow noise per window
    ds = D.windows("val", mcfg, full_only=True)
    W = window_arrays(cfg, D, ds, mcfg)
    t = {"actions": W["target"], "phase": W["phase"], "valid": W["valid"]}  # (N, H, d_a) radians; (N, H)
    noises = noise_tensors(cfg, len(ds), mcfg)
    idx = data.window_index(D.demos, D.split["val"], mcfg.H)  # (N_all, 4): episode, t, full, cross
    paper = {"full": data.PAPER_COUNTS["val_windows"], "full_cross_phase": data.PAPER_COUNTS["val_cross_windows"]}
    windows = {
        "episodes": len(D.split["val"]),
        "all": len(idx),
        "full": int(idx[:, 2].sum()),
        "full_cross_phase": int((idx[:, 2] & idx[:, 3]).sum()),
        "paper": paper,
    }
    print(f"evaluating {root}: {len(ds)} full validation windows, device {d.device}", flush=True)
    # 3. planner variants, then every method x seed on the same noise draws
    planners, p_full = evaluate_planners(root, cfg, ds, W, d.device)
    draws, planner_after, chunks = evaluate_actions(root, cfg, ds, W, noises, D, d.device)
    actions = {m: action_results(r, planner_after.get(m, {}), cfg.noise_seed) for m, r in draws.items()}
    identical = {}  # e.g. Ours-P must reproduce Original
    for m in (m for m in pp.METHOD_TABLE if m.identical_to):
        shared = sorted(set(draws.get(m.identical_to, {})) & set(draws.get(m.name, {})))
        same = [float(np.abs(chunks[m.name, s] - chunks[m.identical_to, s]).max()) for s in shared]  # every draw
        identical[f"{m.name}_equals_{m.identical_to}"] = {
            "seeds": shared,
            "max_abs_difference": same,
            "equal": all(x == 0 for x in same) if same else None,
        }
    timings_file = root / "timings.json"
    results = {
        "preset": cfg.preset,
        "root": str(root),
        "dataset": {"root": str(D.root), "fingerprint": D.fingerprint},
        "eval_config": asdict(cfg),
        "windows": windows,
        "planner": planners,
        "actions": actions,
        **identical,
        "missing": missing_runs(root, cfg, planners, draws),
        "paper_table1": PAPER_TABLE1,
        "knobs": trainer.read_json(root / KNOBS) if (root / KNOBS).is_file() else None,
        "adaptation_data": trainer.read_json(root / STUDY) if (root / STUDY).is_file() else None,
        "design_studies": trainer.read_json(root / DESIGN) if (root / DESIGN).is_file() else None,
        "timings": json.loads(timings_file.read_text()) if timings_file.is_file() else {},
    }
    # 4. tables (stdout, report.md), metrics.json, plots
    sections = report_sections(results, cfg)
    plots = make_plots(root, results, t, chunks, p_full, ds, cfg)
    for title, body in sections:
        print(f"\n## {title}\n\n{body}")
    md = [
        f"# PhasePlan offline evaluation: `{root}`\n",
        f"Dataset `{D.root}` (fingerprint {D.fingerprint}); "
        f"{len(ds)} full validation windows; {cfg.noise_draws} flow-noise draws (seeds "
        f"{', '.join(map(str, noises))}), each the same for every method and seed. Table 1 and the action "
        f"ablations: mean ± sample std over every (training seed, noise draw) result; planner metrics: over "
        f"the training seeds.\n",
    ]
    md += [f"## {title}\n\n{body}\n" for title, body in sections]
    md += [f"![{name}]({name})\n" for name in plots]
    (root / "report.md").write_text("\n".join(md))
    (root / "metrics.json").write_text(json.dumps(jsonable(results), indent=1) + "\n")
    print(f"\nwrote {root / 'report.md'}, {root / 'metrics.json'}, " + ", ".join(str(root / p) for p in plots))
    return results


def jsonable(x):
    """numpy -> Python; NaN and inf -> None (strict JSON)."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple, np.ndarray)):
        return [jsonable(v) for v in x]
    x = x.item() if isinstance(x, np.generic) else x
    return None if isinstance(x, float) and not math.isfinite(x) else x


# ---- Tables (stdout and report.md) -------------------------------------------------------------


def md_table(header, rows):
    """A Markdown table, padded so that it also reads as plain text."""
    rows = [[str(c) for c in r] for r in [header, *rows]]
    w = [max(len(r[i]) for r in rows) for i in range(len(header))]
    line = lambda r: "| " + " | ".join(c.ljust(n) for c, n in zip(r, w)) + " |"  # noqa: E731
    return "\n".join([line(rows[0]), "|" + "|".join("-" * (n + 2) for n in w) + "|", *map(line, rows[1:])])


def finite(x):
    return x is not None and math.isfinite(x)


def cell(ms, key, pct=False, digits=6):
    """'mean ± spread' of a metric over seeds; '—' when missing or undefined."""
    if not ms or key not in ms or not finite(ms[key][0]):
        return "—"
    m, s = ms[key]
    return f"{100 * m:.2f} ± {100 * s:.2f}%" if pct else f"{m:.{digits}f} ± {s:.{digits}f}"


def pct(x):
    return f"{100 * x:.1f}%" if finite(x) else "—"


def seeds_cell(res, m):
    """How many seeds (which), or the command that makes the missing run."""
    if m in res["actions"]:
        seeds = res["actions"][m]["seeds"]
        return f"{len(seeds)} ({', '.join(map(str, seeds))})"
    return f"— run: {res['missing'][f'{m} seed0']}"


def table_spreads(A):
    """{method: {metric: [mean, spread]}} the tables show: the action metrics over every (seed,
    noise draw), the planner metrics (no noise) over the seeds."""
    return {m: {**A[m]["mean_spread"], **A[m]["mean_spread_seeds_draws"]} for m in A}


def table1(res):
    ms = table_spreads(res["actions"])
    rows = [
        [
            TITLE[m],
            cell(ms.get(m), "joint_mae"),
            f"{P[0]:.6f}",
            cell(ms.get(m), "cross_phase_joint_mae"),
            f"{P[1]:.6f}",
            cell(ms.get(m), "hand_accuracy", pct=True),
            f"{100 * P[2]:.3f}%",
            seeds_cell(res, m),
        ]
        for m, P in PAPER_TABLE1.items()
    ]
    draws = res["eval_config"]["noise_draws"]
    notes = [
        f"mean ± spread (sample std) over the seeds present × {draws} flow-noise draws (every method on the same "
        f"draws); joint MAE in radians over the 7 joints; {res['windows']['full']} full validation windows, "
        f"{res['windows']['full_cross_phase']} cross-phase"
    ]
    us = pp.PROPOSED
    for ref in TABLE1_REFERENCES:
        if us in ms and ref in ms:
            ours = [100 * (ms[us][k][0] - ms[ref][k][0]) / ms[ref][k][0] for k in ACTION_COLUMNS[:2]]
            paper = [100 * (PAPER_TABLE1[us][i] - PAPER_TABLE1[ref][i]) / PAPER_TABLE1[ref][i] for i in (0, 1)]
            notes.append(
                f"{TITLE[us]} vs {TITLE[ref]}: overall joint MAE {ours[0]:+.1f}% (paper {paper[0]:+.1f}%), "
                f"cross-phase {ours[1]:+.1f}% (paper {paper[1]:+.1f}%)"
            )
    for m in (m for m in pp.METHOD_TABLE if m.identical_to):
        eq = res[f"{m.name}_equals_{m.identical_to}"]
        notes.append(
            f"{m.title} equals {TITLE[m.identical_to]} exactly: "
            + (
                "not checked (needs both with a common seed)"
                if eq["equal"] is None
                else f"yes, bit-identical chunks (seeds {', '.join(map(str, eq['seeds']))})"
                if eq["equal"]
                else f"NO, max |difference| {max(eq['max_abs_difference']):.3g} rad"
            )
        )
    header = [
        "Method",
        "overall joint MAE",
        "paper",
        "cross-phase joint MAE",
        "paper",
        "hand accuracy",
        "paper",
        "seeds",
    ]
    return md_table(header, rows) + "\n\n" + "\n".join(f"- {n}" for n in notes)


PLANNER_LABELS = {
    "full": "full inputs (independent queries)",
    "state_language": "state + language only",
    "shuffled_rgb": "shuffled RGB (full planner)",
    "interactive": "interactive queries",
}


def planner_tables(res):
    P, rows, per_h = res["planner"], [], []
    for name, (folder, _, paper, _) in PLANNERS.items():
        r = P.get(name)
        if r is None:
            rows.append([PLANNER_LABELS[name], *"——————", paper, f"— run: {res['missing']['planner ' + name]}"])
            continue
        timing = (
            f"{r['transition_timing_error']:.2f} ({r['transition_timing_error_s']:.2f} s)"
            if finite(r["transition_timing_error"])
            else "—"
        )
        rows.append(
            [
                PLANNER_LABELS[name],
                pct(r["accuracy"]),
                pct(r["transition_type_accuracy"]),
                pct(r["transition_type_accuracy_all"]),
                timing,
                pct(r["timing_coverage"]),
                pct(r["macro_f1"]),
                paper,
                folder,
            ]
        )
        per_h.append([PLANNER_LABELS[name]] + [f"{100 * a:.1f}" for a in r["accuracy_per_h"]])
    header = [
        "Planner",
        "per-position acc",
        "transition type (cross-phase)",
        "transition type (all windows)",
        "timing error (steps)",
        "timing coverage",
        "macro-F1",
        "paper",
        "run",
    ]
    main = md_table(header, rows)
    if r := P.get("full"):
        main += (
            f"\n\n- transition type (cross-phase) over the {r['transition_windows']} windows whose ground truth "
            f"crosses a boundary; (all windows) over all {r['transition_windows_all']}, where a window in one phase "
            f"must be predicted without a boundary; timing over the {r['timing_windows']} cross-phase windows whose "
            f"predicted transition types match (timing coverage = their share); shuffled RGB: every window gets "
            f"the head and wrist images of another validation window (a fixed permutation)"
        )
    H = len(next(iter(P.values()))["accuracy_per_h"]) if P else 0
    horizon = md_table(["Planner (accuracy %)"] + [f"h={h}" for h in range(1, H + 1)], per_h) if per_h else "—"
    return main, horizon


def ablation_tables(res):
    ms = table_spreads(res["actions"])
    rows = [
        [
            TITLE[m],
            cell(ms.get(m), "joint_mae"),
            cell(ms.get(m), "cross_phase_joint_mae"),
            cell(ms.get(m), "hand_accuracy", pct=True),
            cell(ms.get(m), "release_hand_accuracy", pct=True),
            "(reference)" if m == pp.PROPOSED else pp.METHODS[m].paper,
            seeds_cell(res, m),
        ]
        for m in (pp.PROPOSED, *ABLATIONS)
    ]
    actions = md_table(
        [
            "Method",
            "overall joint MAE",
            "cross-phase joint MAE",
            "hand accuracy",
            "hand accuracy at RELEASE",
            f"paper, vs {TITLE[pp.PROPOSED]}",
            "seeds",
        ],
        rows,
    )
    rows = [
        [
            TITLE[m],
            *FROZEN_VS_UNFROZEN[pp.METHODS[m].planner_frozen][:1],
            cell(ms.get(m), "planner_accuracy", pct=True),
            cell(ms.get(m), "planner_transition_type_accuracy", pct=True),
            cell(ms.get(m), "planner_transition_timing_error", digits=2),
            cell(ms.get(m), "joint_mae"),
            FROZEN_VS_UNFROZEN[pp.METHODS[m].planner_frozen][1],
        ]
        for m in WITH_PLANNER
    ]
    planner = md_table(
        [
            "Method",
            "planner",
            "per-position acc",
            "transition type (cross-phase)",
            "timing error (steps)",
            "overall joint MAE",
            "paper",
        ],
        rows,
    )
    return actions, planner


def report_sections(res, cfg):
    """(title, Markdown body) of every table, in the order printed and written."""
    w = res["windows"]
    counts = md_table(
        ["", "validation episodes", "all windows", "full windows (evaluated)", "full cross-phase"],
        [
            ["ours", w["episodes"], f"{w['all']:,}", f"{w['full']:,}", f"{w['full_cross_phase']:,}"],
            ["paper", "—", "—", f"{w['paper']['full']:,}", f"{w['paper']['full_cross_phase']:,}"],
        ],
    )
    planner, horizon = planner_tables(res)
    actions, frozen = ablation_tables(res)
    sections = [
        ("Table 1: offline action prediction (validation split)", table1(res)),
        ("Planner: future-phase prediction", planner),
        ("Planner accuracy per horizon h", horizon),
        ("Action ablations", actions),
        ("Frozen vs unfrozen planner, after stage 2", frozen),
        ("Validation windows", counts),
    ]
    if res.get("knobs"):
        sections.append(
            ("Knob sweep (held-out training episodes, never the validation split)", knob_table(res["knobs"]))
        )
    if res.get("adaptation_data"):
        sections.append(("Adaptation-data study", adaptation_table(res["adaptation_data"])))
    if res.get("design_studies"):
        sections.append(("Design studies", design_table(res["design_studies"])))
    if res["timings"]:
        rows = [
            [k, f"{v['seconds']:.1f}", v.get("device", ""), "reused" if v["reused"] else ""]
            for k, v in res["timings"].items()
        ]
        total = sum(v["seconds"] for v in res["timings"].values())
        sections.append(
            (
                "Reproduction wall time",
                md_table(["stage", "seconds", "device", ""], rows)
                + f"\n\n- total {total:.0f} s ({total / 60:.1f} min)",
            )
        )
    if res["missing"]:
        lines = [f"- {k}: `{v}`" for k, v in res["missing"].items()]
        lines.append(f"- all at once: `{command('evaluate.py', cfg, '--reproduce')}`")
        sections.append(("Missing runs", "\n".join(lines)))
    return sections


# ---- Plots --------------------------------------------------------------------------------------


def example_windows(t, n):
    """Up to n windows: n - 1 cross-phase ones spread over the split, and one single-phase one."""
    cross = metrics.cross_phase(t["phase"], t["valid"])  # (N,)
    c, s = np.flatnonzero(cross), np.flatnonzero(~cross)
    picks = list(c[np.linspace(0, len(c) - 1, n + 1)[1:-1].round().astype(int)]) if len(c) else []
    picks += [s[len(s) // 2]] if len(s) else []
    picks += [k for k in range(len(cross)) if k not in picks][: max(0, n - len(picks))]
    return sorted({int(k) for k in picks})[:n]


def make_plots(root, res, t, chunks, p_full, ds, cfg):
    """PNGs into root (names returned): accuracy vs horizon, the full planner's confusion, examples."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import ListedColormap
    from matplotlib.patches import Patch

    files, P = [], res["planner"]

    def save(fig, name, rect=(0, 0, 1, 1)):
        fig.tight_layout(rect=rect)
        fig.savefig(root / name, dpi=110)
        plt.close(fig)
        files.append(name)

    if P:
        fig, ax = plt.subplots(figsize=(6.5, 3.8))
        for name, r in P.items():
            acc = 100 * np.asarray(r["accuracy_per_h"])  # (H,)
            ax.plot(np.arange(1, len(acc) + 1), acc, marker="o", ms=3, label=PLANNER_LABELS[name])
        ax.set(
            xlabel="future position h",
            ylabel="phase accuracy (%)",
            ylim=(0, 100),
            title="planner accuracy per horizon (full validation windows)",
        )
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        save(fig, "accuracy_vs_horizon.png")
    if "full" in P:
        cm = np.asarray(P["full"]["confusion"])  # (K, K) row = truth
        rate = cm / np.maximum(cm.sum(1, keepdims=True), 1)
        fig, ax = plt.subplots(figsize=(5, 4.4))
        ax.imshow(rate, cmap="Blues", vmin=0, vmax=1)
        for i, j in np.ndindex(cm.shape):
            ax.text(
                j,
                i,
                f"{100 * rate[i, j]:.0f}%\n{cm[i, j]}",
                ha="center",
                va="center",
                fontsize=8,
                color="white" if rate[i, j] > 0.5 else "black",
            )
        ax.set_xticks(range(len(data.PHASES)), data.PHASES, rotation=20)
        ax.set_yticks(range(len(data.PHASES)), data.PHASES)
        ax.set(xlabel="predicted", ylabel="ground truth", title="full planner: phase confusion (rows = 100%)")
        save(fig, "confusion_planner.png")
    if not chunks and p_full is None:
        return files
    # examples: ground-truth vs predicted plan strip, and the chunks of the 3 most moving joints
    picks, H = example_windows(t, cfg.examples), t["phase"].shape[1]
    J = np.arange(t["actions"].shape[-1])[metrics.joint_dims(t["actions"].shape[-1])]  # joint dimensions
    joints = J[np.argsort(-t["actions"][..., J].reshape(-1, len(J)).std(0))[:3]]
    first = {m: chunks[m, s][0] for m, s in sorted(chunks, key=lambda ms: -ms[1])}  # method -> lowest seed, draw 0
    colors = ListedColormap(["#9e9e9e", "#d62728", "#1f77b4", "#2ca02c"])  # WAIT, ACT, RELEASE, RETURN_HOME
    fig, axes = plt.subplots(
        1 + len(joints), len(picks), figsize=(3.4 * len(picks), 1.6 + 2.1 * len(joints)), squeeze=False, sharex=True
    )
    h = np.arange(1, H + 1)
    for c, n in enumerate(picks):
        strips = np.stack([t["phase"][n]] + ([p_full[n].argmax(-1)] if p_full is not None else []))  # (1|2, H)
        ax = axes[0, c]
        ax.imshow(
            strips,
            cmap=colors,
            vmin=0,
            vmax=len(data.PHASES) - 1,
            aspect="auto",
            interpolation="nearest",
            extent=(0.5, H + 0.5, len(strips) - 0.5, -0.5),
        )
        ax.set_yticks(range(len(strips)), ["truth", "planner"][: len(strips)])
        ep, t0 = (int(v) for v in ds.index[n][:2])
        kind = "cross-phase" if len(metrics.transitions(t["phase"][n], t["valid"][n])) else "one phase"
        ax.set_title(f"episode #{ep}, t = {t0} ({kind})", fontsize=9)
        for r, j in enumerate(joints, 1):
            ax = axes[r, c]
            ax.plot(h, t["actions"][n, :, j], color="black", lw=2.5, label="ground truth")
            for i, (m, a) in enumerate(first.items()):
                ax.plot(h, a[n, :, j], lw=1.2, ls=("-", "--", ":", "-.")[i % 4], label=TITLE[m])
            ax.set_ylabel(f"joint {j} (rad)" if c == 0 else "")
            ax.grid(alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("position h")
    handles, labels = axes[-1, 0].get_legend_handles_labels()
    handles += [Patch(color=colors(k), label=name) for k, name in enumerate(data.PHASES)]
    fig.legend(handles=handles, loc="lower center", ncol=min(len(handles), 7), fontsize=8)
    save(fig, "examples.png", rect=(0, 0.1, 1, 1))
    return files


# ---- Command line -------------------------------------------------------------------------------


def main(argv=None):
    """Bad input (no runs, mixed configurations, a failing stage) ends as one line, not a traceback."""
    try:
        cfg = parse_config(argv)
        # a study alone; else 1. --reproduce: train what is missing, resumable; 2. evaluate what exists
        if cfg.study == "knobs":
            return sweep_knobs(cfg)
        if cfg.study == "adaptation-data":
            return study_adaptation_data(cfg)
        if cfg.study == "design":
            return study_design(cfg)
        if cfg.reproduce:
            reproduce(cfg)
        return evaluate_folder(cfg)
    except (StageError, data.DatasetError) as err:
        raise SystemExit(f"error: {err}") from None
    except KeyboardInterrupt:
        raise SystemExit("interrupted: run the same command again to continue (finished runs are reused)") from None


if __name__ == "__main__":
    main()
