"""Offline evaluation of finished runs: future-phase metrics, joint-action metrics, Table 1, the
planner and action ablations, plots and a report (paper Sec. 3.2 baselines and metrics, Sec. 4.1
results, Table 1, Sec. 4.3 ablations). Trains nothing: reproduce.py trains what the tables need.

Usage:
    python evaluate.py [--preset tiny|default|paper] [--runs runs] [--device auto|cpu|cuda]
        [--base-data mixture|task] [--docs docs/results.md]

Every finished run of <runs>/<preset> predicts the full validation windows of its split.json,
every method and seed from the same flow-noise tensors (--noise-draws of them). Writes into
<runs>/<preset> report.md, metrics.json (undefined values null), accuracy_vs_horizon.png,
confusion_planner.png and examples.png; each run's predictions.npz into its folder; with --docs
FILE, each table NAME into FILE's block <!-- evaluate.py:NAME --> ... <!-- /evaluate.py:NAME -->.

predictions.npz (N full validation windows, D noise draws; actions unnormalized, in radians), from
which metrics_from_predictions(path) recomputes the run's metrics (the formulas: metrics.py):
    episode, episode_index, frame (N,)  position in the dataset's episode list, LeRobot episode_index, t
    phase, valid (N, H); full (N,)      ground-truth labels z, valid positions, full windows
    target (N, H, d_a); fps (); hand (1,) or (0,)   a_gt; frame rate; the hand dimension (none: empty)
    p (N, H, K)                         the planner's probabilities (planner runs; WITH_PLANNER methods)
    perm (N,)                           shuffled RGB: window n saw the images of window perm[n]
    actions (D, N, H, d_a), noise_seeds (D,)   predicted chunks a_pred per draw (stage-2 runs)
"""

from __future__ import annotations

import json
import math
import os
import re
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch

import data
import metrics
import phaseplan as pp
import trainer
from flags import FlagError, check, opt
from trainer import BASE_DATA, OPERATORS, StageError, command, is_finished, run_root

# ---- Configuration ----------------------------------------------------------------------------


@dataclass
class EvalConfig(data.DataFlags):
    """Offline evaluation of the finished runs of <runs>/<preset>."""

    preset: str = opt("default", "model, dataset and run-folder preset", tuple(pp.PRESETS))
    runs: str = opt("runs", "root of the run folders: <runs>/<preset>/...")
    data: str = opt("", "the LeRobot dataset ('' = <runs>/<preset>/dataset, else the one split.json names)")
    base_data: str = opt("mixture", "the runs' base: mixture (<runs>/<preset>) or task (-taskbase)", BASE_DATA)
    train_episodes: int = opt(0, "evaluate the runs adapted on the first N training episodes (<root>/train<N>)")
    operator: str = opt("human", "the operator: human (<runs>/<preset>) or scripted (-scripted)", OPERATORS)
    device: str = opt("auto", "auto = CUDA when present", ("auto", "cpu", "cuda"))
    seeds: int = opt(3, "stage-2 seeds 0..seeds-1 the report expects (a missing one shows its command)")
    batch_size: int = opt(256, "windows per inference batch")
    noise_seed: int = opt(0, "seed of the first flow-noise tensor (N, H, d_a) that every method and seed samples from")
    noise_draws: int = opt(3, "flow-noise draws, seeds noise_seed .. noise_seed + noise_draws - 1, each shared by all")
    shuffle_seed: int = opt(0, "seed of the fixed permutation giving each window another window's images")
    examples: int = opt(4, "validation windows drawn in examples.png (all but one cross phases)")
    docs: str = opt("", "a Markdown file whose <!-- evaluate.py:NAME --> blocks get the tables NAME ('' = none)")


PRESETS = {"tiny": dict(batch_size=128), "default": dict(), "paper": dict(batch_size=64)}  # 224 px images

EVAL_RULES = {  # field -> (test, what it must be), checked before anything is read or written
    **dict.fromkeys(("seeds", "noise_draws"), trainer.POSITIVE),
    **dict.fromkeys(("noise_seed", "shuffle_seed"), trainer.NATURAL),  # each seeds a torch.Generator
}

# Table 1: overall joint MAE (rad), cross-phase joint MAE (rad), hand accuracy (phaseplan.METHOD_TABLE)
PAPER_TABLE1 = {m.name: m.paper for m in pp.METHOD_TABLE if m.group == "table1"}
# the paper's rows PhasePlan is compared with; a table-1 method of this project (no paper numbers) is compared with them
TABLE1_REFERENCES = [
    m.name for m in pp.METHOD_TABLE if m.group == "table1" and m.paper and not m.proposed and not m.identical_to
]
TABLE1_OWN = [m.name for m in pp.METHOD_TABLE if m.group == "table1" and not m.paper]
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
# The studies reproduce.py runs: <key>.json (its numbers, metrics.json's <key>) and <key>.md in the run root -> title
STUDIES = {
    "knobs": "Knob sweep (held-out training episodes, never the validation split)",
    "heldout": "This project's methods against PhasePlan on held-out training episodes",
    "adaptation_data": "Adaptation-data study",
    "design_studies": "Design studies",
}


def parse_config(argv=None, cls=EvalConfig, doc=__doc__) -> EvalConfig:
    """The flags of cls (EvalConfig or a subclass); a flag that cannot work, or a --docs file
    without well-formed blocks, is refused naming it before any file is touched."""
    cfg = trainer.parse_config(cls, PRESETS, argv, doc.split("\n\n")[0])
    check(cfg, EVAL_RULES)
    if cfg.docs:
        docs_blocks(cfg.docs)
    return cfg


# ---- Inputs: the validation split's full windows, run folders, models ---------------------------


def load_runs(cfg, d) -> tuple[trainer.Data, pp.ModelConfig]:
    """The dataset, split and normalizer the runs were made with (nothing is generated here), and
    their model config. Refused: no finished run, a missing dataset, a run folder made for another
    preset, dataset or model shape than the others."""
    root = run_root(cfg)
    runs = [root / "base", *sorted(root.glob("planner*")), *sorted(root.glob("actions/*/seed*"))]
    if not (root / "split.json").is_file() or not any(is_finished(f) for f in runs[1:]):
        raise StageError(
            f"nothing to evaluate in {root}: run {command('reproduce.py', cfg)}  "
            f"(or {command('train_planner.py', cfg)}, then {command('train_actions.py', cfg)})"
        )
    split = json.loads((root / "split.json").read_text())
    own = root / "dataset"
    folder = cfg.data or (str(own) if (own / "meta" / "info.json").is_file() else split["dataset"])
    if not (Path(folder) / "meta" / "info.json").is_file():
        raise StageError(f"{root / 'split.json'} names the dataset {folder}, which is missing: pass --data")
    D = trainer.prepare_data(replace(cfg, data=folder), d)
    mcfg = trainer.model_config(cfg, D)
    model = json.loads(json.dumps(asdict(mcfg)))
    want = {"script.preset": cfg.preset, "dataset.fingerprint": D.fingerprint}
    want |= {f"model.{k}": model[k] for k in trainer.BASE_MODEL_FIELDS}
    for folder in (f for f in runs if (f / "config.json").is_file()):
        r = json.loads((folder / "config.json").read_text())
        mixture = r["stage"] == "pretrain" and r["script"].get("base_data") == "mixture"  # never saw this data
        have = {"script.preset": r["script"].get("preset")}
        have["dataset.fingerprint"] = D.fingerprint if mixture else r["dataset"]["fingerprint"]
        have |= {f"model.{k}": r["model"].get(k) for k in trainer.BASE_MODEL_FIELDS}
        for key in (k for k in want if have[k] != want[k]):
            raise StageError(
                f"{folder} was made with {key} = {have[key]!r}, but {root / 'split.json'} and the "
                f"{cfg.preset} preset have {key} = {want[key]!r}: one configuration per --runs folder "
                f"(move that run away, or retrain it with --overwrite)"
            )
    return D, mcfg


VIEWS = ("head", "wrist", "head_past")  # the images of a window (the head view `history` frames earlier too)


def batches(ds, size, perm=None):
    """(first window, batch) in order; with perm (N,), window n gets window perm[n]'s images (shuffled RGB)."""
    for n0 in range(0, len(ds), size):
        idx = range(n0, min(n0 + size, len(ds)))
        batch = trainer.collate([ds[n] for n in idx], ("actions_raw",))
        if perm is not None:
            other = [ds[int(perm[n])] for n in idx]  # only their views are taken
            batch |= {v: torch.stack([it[v] for it in other]) for v in VIEWS if v in batch}
        yield n0, batch


@torch.no_grad()
def infer(model, ds, cfg, device, noise=None, phases=False, perm=None):
    """One pass: chunks (N, H, d_a) normalized, sampled from `noise`, and/or the planner's p (N, H, K)."""
    out = {"actions": [], "p": []}
    ds = ds.with_history(model.cfg.history)  # the earlier views the run's expert reads, if any
    for n0, batch in batches(ds, cfg.batch_size, perm):
        batch = trainer.to_device(batch, device)
        if noise is not None:
            eps = noise[n0 : n0 + len(batch["state"])].to(device)  # (B, H, d_a), fixed per window
            out["actions"].append(model.sample_actions(batch, noise=eps).cpu())
        if phases:
            out["p"].append(model.predict_phases(batch).cpu())
    return {k: torch.cat(v).double().numpy() for k, v in out.items() if v}


def window_arrays(cfg, D, ds, mcfg) -> dict:
    """The windows' arrays of every predictions.npz: ids, labels, masks, targets (radians)."""
    parts = [(b["actions_raw"], b["phase"], b["valid"]) for _, b in batches(ds, cfg.batch_size)]
    target, z, valid = (torch.cat(x) for x in zip(*parts))
    hand = D.demos.keys.hand_dim
    return {
        "episode": ds.index[:, 0],
        "episode_index": np.array([D.demos.episodes[i].episode_index for i in ds.index[:, 0]], np.int64),
        "frame": ds.index[:, 1],
        "full": ds.index[:, 2].astype(bool),
        "phase": z.numpy(),  # (N, H)
        "valid": valid.numpy(),  # (N, H)
        "target": target.double().numpy(),  # (N, H, d_a) radians
        "fps": np.float64(D.demos.fps),
        "hand": np.array([] if hand is None else [hand % mcfg.d_a], np.int64),
    }


def noise_tensors(cfg, n, mcfg) -> dict:
    """noise seed -> (n, H, d_a) flow noise, the same tensor for every method and seed."""
    return {
        s: torch.randn((n, mcfg.H, mcfg.d_a), generator=torch.Generator().manual_seed(s))
        for s in range(cfg.noise_seed, cfg.noise_seed + cfg.noise_draws)
    }


# ---- Evaluation -------------------------------------------------------------------------------


def predictions_file(folder, shuffled=False):
    """A run folder's predictions.npz (the module docstring lists its arrays); shuffled RGB's own file."""
    return Path(folder) / ("predictions_shuffled_rgb.npz" if shuffled else "predictions.npz")


def write_predictions(P, path):
    """The arrays P into path (.npz) through a temporary file and a rename, like trainer.atomic_write."""
    tmp = Path(f"{path}.tmp")
    with open(tmp, "wb") as f:
        np.savez(f, **P)
    os.replace(tmp, path)


def run_metrics(P) -> dict:
    """The metrics of a predictions.npz's arrays P on its full windows: "phase" (with the timing error
    in seconds) when P holds p; "actions" {noise seed: action metrics, with the hand accuracy at the
    RELEASE positions} when P holds actions."""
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
    """Recompute a run's metrics from its predictions.npz with metrics.py alone (run_metrics): the
    numbers metrics.json holds for that run (planner.<variant>; actions.<method>.per_draw.<seed>)."""
    with np.load(path) as f:
        return run_metrics({k: f[k] for k in f.files})


def score_runs(cfg: EvalConfig, D, folders) -> dict:
    """{folder: {noise seed: action metrics}} of stage-2 runs on D's full validation windows (the studies)."""
    mcfg = trainer.model_config(cfg, D)
    ds = D.windows("val", mcfg, full_only=True)
    W, noises = window_arrays(cfg, D, ds, mcfg), noise_tensors(cfg, len(ds), mcfg)
    device = trainer.setup_device(cfg.device).device
    return {str(f): predict_run(f, ds, cfg, device, W, noises, D)["actions"] for f in folders}


def predict_run(folder, ds, cfg, device, W, noises, D, phases=False) -> dict:
    """A stage-2 run on every noise draw (its planner's p too, with `phases`) into its predictions.npz:
    run_metrics of it and the chunks (D, N, H, d_a)."""
    model = trainer.load_run(folder, device).model
    outs = [infer(model, ds, cfg, device, eps, phases=phases and d == 0) for d, eps in enumerate(noises.values())]
    a = np.stack([D.normalizer.unnormalize(o["actions"], "action") for o in outs])  # (D, N, H, d_a) radians
    P = {**W, "actions": a, "noise_seeds": np.array(list(noises)), **({"p": outs[0]["p"]} if "p" in outs[0] else {})}
    write_predictions(P, predictions_file(folder))
    return {**run_metrics(P), "chunks": a}


def evaluate_planners(root, cfg, ds, W, device):
    """Phase metrics of every planner variant present, and the full planner's p (N, H, K)."""
    order = torch.randperm(len(ds), generator=torch.Generator().manual_seed(cfg.shuffle_seed))
    perm = torch.empty_like(order)
    perm[order] = order.roll(1)  # shuffled RGB: one cycle through a random order, no window keeps its images
    results, p_full = {}, None
    for name, (folder, shuffled, _, _) in PLANNERS.items():
        if not is_finished(root / folder):
            continue
        model = trainer.load_run(root / folder, device, ("encoder", "planner")).model
        p = infer(model, ds, cfg, device, phases=True, perm=perm if shuffled else None)["p"]
        P = {**W, "p": p, **({"perm": perm.numpy()} if shuffled else {})}
        write_predictions(P, predictions_file(root / folder, shuffled))
        r = results[name] = {"run": folder, "shuffled_rgb": shuffled, **run_metrics(P)["phase"]}
        p_full = p if name == "full" else p_full
        print(f"planner {name}: accuracy {pct(r['accuracy'])}, macro-F1 {pct(r['macro_f1'])}", flush=True)
    return results, p_full


# the phase metrics a stage-2 run with a planner reports as planner_<key>
PLANNER_KEYS = ("accuracy", "transition_type_accuracy", "transition_type_accuracy_all", "transition_timing_error")
PLANNER_KEYS += ("timing_coverage", "macro_f1")


def evaluate_actions(root, cfg, ds, W, noises, D, device):
    """Every finished method x seed on every noise draw: {method: {seed: {noise seed: action metrics}}},
    {method: {seed: planner metrics}} (WITH_PLANNER methods), the chunks {(method, seed): (D, N, H, d_a)}."""
    draws, planner, chunks = {}, {}, {}
    for m in pp.METHODS:
        folders = sorted((root / "actions" / m).glob("seed*"), key=lambda f: int(f.name[4:]))
        for folder in filter(is_finished, folders):
            s = int(folder.name[4:])
            r = predict_run(folder, ds, cfg, device, W, noises, D, phases=m in WITH_PLANNER)
            draws.setdefault(m, {})[s] = r["actions"]
            chunks[m, s] = r["chunks"]
            if "phase" in r:
                planner.setdefault(m, {})[s] = {f"planner_{k}": r["phase"][k] for k in PLANNER_KEYS}
            mae = ", ".join(f"{x['joint_mae']:.6f}" for x in r["actions"].values())
            hand = ", ".join(f"{100 * x['hand_accuracy']:.2f}" for x in r["actions"].values())
            draws_of = ", ".join(map(str, noises))
            print(f"{m} {folder.name}: joint MAE {mae} rad, hand {hand}% (noise draws {draws_of})", flush=True)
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
    resume = lambda folder: ["--resume"] if (root / folder / "config.json").is_file() else []
    missing = {}
    for name, (folder, _, _, extra) in PLANNERS.items():
        if name not in planners:
            missing[f"planner {name}"] = command("train_planner.py", cfg, *extra, *resume(folder))
    for m in pp.METHODS:
        for s in (s for s in range(cfg.seeds) if s not in actions.get(m, {})):
            again = resume(f"actions/{m}/seed{s}")
            missing[f"{m} seed{s}"] = command("train_actions.py", cfg, "--method", m, "--seed", str(s), *again)
    return missing


def window_counts(D, H) -> dict:
    """The validation split's episodes, windows, full and full cross-phase windows, and the paper's."""
    idx = data.window_index(D.demos, D.split["val"], H)  # (N_all, 4): episode, t, full, cross
    paper = {"full": data.PAPER_COUNTS["val_windows"], "full_cross_phase": data.PAPER_COUNTS["val_cross_windows"]}
    return {
        "episodes": len(D.split["val"]),
        "all": len(idx),
        "full": int(idx[:, 2].sum()),
        "full_cross_phase": int((idx[:, 2] & idx[:, 3]).sum()),
        "paper": paper,
    }


def identical_runs(draws, chunks) -> dict:
    """For every method that must reproduce another (Method.identical_to): the seeds both have, the
    max |difference| of their chunks over every draw, and whether it is 0."""
    identical = {}
    for m in (m for m in pp.METHOD_TABLE if m.identical_to):
        shared = sorted(set(draws.get(m.identical_to, {})) & set(draws.get(m.name, {})))
        same = [float(np.abs(chunks[m.name, s] - chunks[m.identical_to, s]).max()) for s in shared]  # every draw
        identical[f"{m.name}_equals_{m.identical_to}"] = {
            "seeds": shared,
            "max_abs_difference": same,
            "equal": all(x == 0 for x in same) if same else None,
        }
    return identical


def evaluate_folder(cfg: EvalConfig) -> dict:
    """Evaluate <runs>/<preset>: print the tables, write report.md, metrics.json, the plots and,
    with --docs, the tables into that file."""
    root, d = run_root(cfg), trainer.setup_device(cfg.device)
    # 1. data, split and normalizer of the runs; every run folder and the docs file checked first
    D, mcfg = load_runs(cfg, d)
    prefix = DOCS_PREFIX[cfg.base_data]  # the docs blocks of this regime
    if cfg.docs:
        docs_blocks(cfg.docs, root, prefix)
    # 2. the full validation windows: targets in radians, per noise draw one flow noise per window
    ds = D.windows("val", mcfg, full_only=True)
    W, noises = window_arrays(cfg, D, ds, mcfg), noise_tensors(cfg, len(ds), mcfg)
    print(f"evaluating {root}: {len(ds)} full validation windows, device {d.device}", flush=True)
    # 3. planner variants, then every method x seed on the same noise draws
    planners, p_full = evaluate_planners(root, cfg, ds, W, d.device)
    draws, planner_after, chunks = evaluate_actions(root, cfg, ds, W, noises, D, d.device)
    results = {
        "preset": cfg.preset,
        "root": str(root),
        "dataset": {"root": str(D.root), "fingerprint": D.fingerprint},
        "eval_config": asdict(cfg),
        "windows": window_counts(D, mcfg.H),
        "planner": planners,
        "actions": {m: action_results(r, planner_after.get(m, {}), cfg.noise_seed) for m, r in draws.items()},
        **identical_runs(draws, chunks),
        "missing": missing_runs(root, cfg, planners, draws),
        "paper_table1": PAPER_TABLE1,
        **{k: trainer.read_json(root / f"{k}.json") if (root / f"{k}.json").is_file() else None for k in STUDIES},
        "timings": trainer.read_json(root / "timings.json") if (root / "timings.json").is_file() else {},
    }
    # 4. tables (stdout, report.md, --docs), plots, metrics.json
    sections = report_sections(results, cfg, root)
    plots = [plot_horizon(root / "accuracy_vs_horizon.png", planners)] if planners else []
    if "full" in planners:
        plots.append(plot_confusion(root / "confusion_planner.png", np.asarray(planners["full"]["confusion"])))
    if chunks or p_full is not None:
        plots.append(plot_examples(root / "examples.png", W, chunks, p_full, ds, cfg.examples))
    for _, title, body in sections:
        print(f"\n## {title}\n\n{body}")
    md = [
        f"# PhasePlan offline evaluation: `{root}`\n",
        f"Dataset `{D.root}` (fingerprint {D.fingerprint}); {len(ds)} full validation windows; {cfg.noise_draws} "
        f"flow-noise draws (seeds {', '.join(map(str, noises))}), each the same for every method and seed. Table 1 "
        f"and the action ablations: mean ± sample std over every (training seed, noise draw) result; planner "
        f"metrics: over the training seeds.\n",
        *(f"## {title}\n\n{body}\n" for _, title, body in sections),
        *(f"![{name}]({name})\n" for name in plots),
    ]
    (root / "report.md").write_text("\n".join(md))
    (root / "metrics.json").write_text(json.dumps(jsonable(results), indent=1) + "\n")
    written = [root / "report.md", root / "metrics.json", *(root / p for p in plots)]
    if cfg.docs:
        written.append(write_docs(cfg.docs, {prefix + name: body for name, _, body in sections}))
    print("\nwrote " + ", ".join(map(str, written)))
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
    line = lambda r: "| " + " | ".join(c.ljust(n) for c, n in zip(r, w)) + " |"
    return "\n".join([line(rows[0]), "|" + "|".join("-" * (n + 2) for n in w) + "|", *map(line, rows[1:])])


def finite(x):
    return x is not None and math.isfinite(x)


def spread(x, scale=1.0, digits=6, unit=""):
    """'mean ± spread' of x = [mean, spread], scaled."""
    return f"{scale * x[0]:.{digits}f} ± {scale * x[1]:.{digits}f}{unit}"


def cell(ms, key, pct=False, digits=6):
    """'mean ± spread' of a metric over seeds; '—' when missing or undefined."""
    if not ms or key not in ms or not finite(ms[key][0]):
        return "—"
    return spread(ms[key], 100, 2, "%") if pct else spread(ms[key], 1, digits)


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
    noise draw) result (mean_spread_seeds_draws), the planner metrics over the seeds (mean_spread)."""
    return {m: {**A[m]["mean_spread"], **A[m]["mean_spread_seeds_draws"]} for m in A}


def table1(res):
    """Table 1: our mean ± spread beside the paper's number per metric, and how PhasePlan compares."""
    ms, us = table_spreads(res["actions"]), pp.PROPOSED
    rows = []
    for m, P in PAPER_TABLE1.items():
        ours = [cell(ms.get(m), k, pct=k == "hand_accuracy") for k in ACTION_COLUMNS]
        paper = [f"{P[0]:.6f}", f"{P[1]:.6f}", f"{100 * P[2]:.3f}%"] if P else ["not in the paper", "—", "—"]
        rows.append([TITLE[m], *(c for pair in zip(ours, paper) for c in pair), seeds_cell(res, m)])
    draws = res["eval_config"]["noise_draws"]
    notes = [
        f"mean ± spread (sample std) over the seeds present × {draws} flow-noise draws (every method on the same "
        f"draws); joint MAE in radians over the 7 joints; {res['windows']['full']} full validation windows, "
        f"{res['windows']['full_cross_phase']} cross-phase"
    ]
    for m, ref in ((m, ref) for m in (us, *TABLE1_OWN) for ref in TABLE1_REFERENCES if m in ms and ref in ms):
        ours = [100 * (ms[m][k][0] - ms[ref][k][0]) / ms[ref][k][0] for k in ACTION_COLUMNS[:2]]
        paper = [100 * (PAPER_TABLE1[us][i] - PAPER_TABLE1[ref][i]) / PAPER_TABLE1[ref][i] for i in (0, 1)]
        notes.append(
            f"{TITLE[m]} vs {TITLE[ref]}: overall joint MAE {ours[0]:+.1f}% (paper, PhasePlan: {paper[0]:+.1f}%), "
            f"cross-phase {ours[1]:+.1f}% (paper {paper[1]:+.1f}%)"
        )
    for m in (m for m in pp.METHOD_TABLE if m.identical_to):
        eq = res[f"{m.name}_equals_{m.identical_to}"]
        if eq["equal"] is None:
            verdict = "not checked (needs both with a common seed)"
        elif eq["equal"]:
            verdict = f"yes, bit-identical chunks (seeds {', '.join(map(str, eq['seeds']))})"
        else:
            verdict = f"NO, max |difference| {max(eq['max_abs_difference']):.3g} rad"
        notes.append(f"{m.title} equals {TITLE[m.identical_to]} exactly: {verdict}")
    header = ["Method", "overall joint MAE", "paper", "cross-phase joint MAE", "paper", "hand accuracy", "paper"]
    return md_table(header + ["seeds"], rows) + "\n\n" + "\n".join(f"- {n}" for n in notes)


PLANNER_LABELS = {
    "full": "full inputs (independent queries)",
    "state_language": "state + language only",
    "shuffled_rgb": "shuffled RGB (full planner)",
    "interactive": "interactive queries",
}
PLANNER_HEADER = ["Planner", "per-position acc", "transition type (cross-phase)", "transition type (all windows)"]
PLANNER_HEADER += ["timing error (steps)", "timing coverage", "macro-F1", "paper", "run"]


def planner_tables(res):
    """The planner table (a row per variant; a missing run shows its command) and accuracy per h."""
    P, rows, per_h = res["planner"], [], []
    for name, (folder, _, paper, _) in PLANNERS.items():
        if (r := P.get(name)) is None:
            rows.append([PLANNER_LABELS[name], *"——————", paper, f"— run: {res['missing']['planner ' + name]}"])
            continue
        timing = "—"
        if finite(r["transition_timing_error"]):
            timing = f"{r['transition_timing_error']:.2f} ({r['transition_timing_error_s']:.2f} s)"
        accuracies = [pct(r[k]) for k in ("accuracy", "transition_type_accuracy", "transition_type_accuracy_all")]
        rows.append([PLANNER_LABELS[name], *accuracies, timing, pct(r["timing_coverage"]), pct(r["macro_f1"])])
        rows[-1] += [paper, folder]
        per_h.append([PLANNER_LABELS[name]] + [f"{100 * a:.1f}" for a in r["accuracy_per_h"]])
    main = md_table(PLANNER_HEADER, rows)
    if r := P.get("full"):
        main += (
            f"\n\n- transition type (cross-phase) over the {r['transition_windows']} windows whose ground truth "
            f"crosses a boundary; (all windows) over all {r['transition_windows_all']}, where a window in one phase "
            f"must be predicted without a boundary; timing over the {r['timing_windows']} cross-phase windows whose "
            f"predicted transition types match (timing coverage = their share); shuffled RGB: every window gets "
            f"the head and wrist images of another validation window (a fixed permutation)"
        )
    if not per_h:
        return main, "—"
    H = len(per_h[0]) - 1
    return main, md_table(["Planner (accuracy %)"] + [f"h={h}" for h in range(1, H + 1)], per_h)


def ablation_tables(res):
    """The action ablations against PhasePlan, and the frozen vs unfrozen planner after stage 2."""
    ms = table_spreads(res["actions"])
    keys = ("joint_mae", "cross_phase_joint_mae", "hand_accuracy", "release_hand_accuracy")
    rows = [
        [TITLE[m], *(cell(ms.get(m), k, pct="hand" in k) for k in keys)]
        + ["(reference)" if m == pp.PROPOSED else pp.METHODS[m].paper, seeds_cell(res, m)]
        for m in (pp.PROPOSED, *ABLATIONS)
    ]
    header = ["Method", "overall joint MAE", "cross-phase joint MAE", "hand accuracy", "hand accuracy at RELEASE"]
    actions = md_table(header + [f"paper, vs {TITLE[pp.PROPOSED]}", "seeds"], rows)
    rows = []
    for m in WITH_PLANNER:
        how, paper = FROZEN_VS_UNFROZEN[pp.METHODS[m].planner_frozen]
        accuracies = [cell(ms.get(m), k, pct=True) for k in ("planner_accuracy", "planner_transition_type_accuracy")]
        timing = cell(ms.get(m), "planner_transition_timing_error", digits=2)
        rows.append([TITLE[m], how, *accuracies, timing, cell(ms.get(m), "joint_mae"), paper])
    header = ["Method", "planner", "per-position acc", "transition type (cross-phase)", "timing error (steps)"]
    return actions, md_table(header + ["overall joint MAE", "paper"], rows)


def report_sections(res, cfg, root):
    """(name, title, Markdown body) of every table, in the order printed and written; the names
    are DOC_TABLES'. A study's table is its <study>.md in the run root, where reproduce.py made it."""
    planner, horizon = planner_tables(res)
    actions, frozen = ablation_tables(res)
    w = res["windows"]
    windows = md_table(
        ["", "validation episodes", "all windows", "full windows (evaluated)", "full cross-phase"],
        [
            ["ours", w["episodes"], f"{w['all']:,}", f"{w['full']:,}", f"{w['full_cross_phase']:,}"],
            ["paper", "—", "—", f"{w['paper']['full']:,}", f"{w['paper']['full_cross_phase']:,}"],
        ],
    )
    sections = [
        ("table1", "Table 1: offline action prediction (validation split)", table1(res)),
        ("planner", "Planner: future-phase prediction", planner),
        ("planner_per_h", "Planner accuracy per horizon h", horizon),
        ("ablations", "Action ablations", actions),
        ("frozen_planner", "Frozen vs unfrozen planner, after stage 2", frozen),
        ("windows", "Validation windows", windows),
    ]
    studies = [(k, title, root / f"{k}.md") for k, title in STUDIES.items()]
    sections += [(k, title, md.read_text().strip()) for k, title, md in studies if md.is_file()]
    if T := res["timings"]:
        rows = [[k, f"{v['seconds']:.1f}", v.get("device", ""), "reused" if v["reused"] else ""] for k, v in T.items()]
        total = sum(v["seconds"] for v in T.values())
        body = md_table(["stage", "seconds", "device", ""], rows) + f"\n\n- total {total:.0f} s ({total / 60:.1f} min)"
        sections.append(("wall_time", "Reproduction wall time", body))
    if res["missing"]:
        lines = [f"- {k}: `{v}`" for k, v in res["missing"].items()]
        lines.append(f"- all at once: `{command('reproduce.py', cfg)}`")
        sections.append(("missing", "Missing runs", "\n".join(lines)))
    return sections


# ---- Docs: the tables written into a Markdown file, between markers ------------------------------

# NAME of <!-- evaluate.py:NAME --> -> what the run root must hold for report_sections to make it
DOC_TABLES = {
    **dict.fromkeys(("table1", "planner", "planner_per_h", "ablations", "frozen_planner", "windows"), None),
    **{name: f"{name}.md" for name in STUDIES},
    "wall_time": "timings.json",
}
# A block of the task-fitted regime's table (--base-data task) is named with this prefix, so that one docs
# file holds both regimes' tables and each regime's evaluation rewrites only its own blocks
DOCS_PREFIX = {"mixture": "", "task": "taskbase_"}
MARKER = re.compile(r"<!-- (/?)evaluate\.py:(\w+) -->")
BLOCK = re.compile(r"(<!-- evaluate\.py:(\w+) -->).*?(<!-- /evaluate\.py:\2 -->)", re.S)


def docs_blocks(path, root=None, prefix="") -> list[str]:
    """The table names of a docs file's blocks, in order. Refused (StageError naming the file): no
    such file, no block, a marker without its pair or inside another block, a name not in DOC_TABLES
    (with a DOCS_PREFIX); with the run root, a block of its regime (prefix) whose table it cannot
    give (a study not run)."""
    path = Path(path)
    if not path.is_file():
        raise StageError(f"--docs {path}: no such file")
    marks = [(m.group(1) == "/", m.group(2)) for m in MARKER.finditer(path.read_text())]
    names = [name for _, name in marks[::2]]
    if not marks or marks != [x for name in names for x in ((False, name), (True, name))]:
        raise StageError(
            f"{path}: needs blocks <!-- evaluate.py:NAME --> ... <!-- /evaluate.py:NAME -->, each closed before "
            f"the next opens (NAME one of {', '.join(DOC_TABLES)})"
        )
    known = {p + t for p in DOCS_PREFIX.values() for t in DOC_TABLES}
    if unknown := sorted(set(names) - known):
        raise StageError(f"{path}: no table {', '.join(unknown)}; evaluate.py makes {', '.join(DOC_TABLES)}")
    own = [(n, DOC_TABLES.get(n[len(prefix) :])) for n in names if n.startswith(prefix)] if root is not None else []
    for name, need in ((n, f) for n, f in own if f and not (root / f).is_file()):
        raise StageError(f"{path}: the block {name} needs {root / need}, which is missing (reproduce.py)")
    return names


def write_docs(path, tables) -> Path:
    """Replace each block of the docs file named in tables {name: table} with its freshly made
    table; the rest (another regime's blocks too) stays as it is."""
    path = Path(path)
    fresh = lambda m: f"{m.group(1)}\n{tables[m.group(2)]}\n{m.group(3)}" if m.group(2) in tables else m.group(0)
    text = BLOCK.sub(fresh, path.read_text())
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)
    return path


# ---- Plots --------------------------------------------------------------------------------------


def pyplot():
    """matplotlib.pyplot on the file-only Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save(fig, path, rect=(0, 0, 1, 1), dpi=110):
    fig.tight_layout(rect=rect)
    fig.savefig(path, dpi=dpi)
    pyplot().close(fig)


def plot_horizon(path, P):
    """Every planner variant's accuracy per future position h."""
    fig, ax = pyplot().subplots(figsize=(6.5, 3.8))
    for name, r in P.items():
        acc = 100 * np.asarray(r["accuracy_per_h"])  # (H,)
        ax.plot(np.arange(1, len(acc) + 1), acc, marker="o", ms=3, label=PLANNER_LABELS[name])
    ax.set(xlabel="future position h", ylabel="phase accuracy (%)", ylim=(0, 100))
    ax.set_title("planner accuracy per horizon (full validation windows)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    save(fig, path)
    return path.name


def plot_confusion(path, cm):
    """The full planner's confusion matrix cm (K, K), row = truth, as rates and counts."""
    rate = cm / np.maximum(cm.sum(1, keepdims=True), 1)
    fig, ax = pyplot().subplots(figsize=(5, 4.4))
    ax.imshow(rate, cmap="Blues", vmin=0, vmax=1)
    for i, j in np.ndindex(cm.shape):
        color = "white" if rate[i, j] > 0.5 else "black"
        ax.text(j, i, f"{100 * rate[i, j]:.0f}%\n{cm[i, j]}", ha="center", va="center", fontsize=8, color=color)
    ax.set_xticks(range(len(data.PHASES)), data.PHASES, rotation=20)
    ax.set_yticks(range(len(data.PHASES)), data.PHASES)
    ax.set(xlabel="predicted", ylabel="ground truth", title="full planner: phase confusion (rows = 100%)")
    save(fig, path)
    return path.name


def plot_examples(path, W, chunks, p_full, ds, n):
    """Ground-truth vs predicted plan strip of n windows, and the chunks of the 3 most moving joints."""
    from matplotlib.colors import ListedColormap
    from matplotlib.patches import Patch

    z, a_gt, (_, H, d_a) = W["phase"], W["target"], W["target"].shape
    # n - 1 cross-phase windows spread over the split and one single-phase one (others where too few)
    cross = metrics.cross_phase(z, W["valid"])  # (N,)
    c, s = np.flatnonzero(cross), np.flatnonzero(~cross)
    picks = list(c[np.linspace(0, len(c) - 1, n + 1)[1:-1].round().astype(int)]) if len(c) else []
    picks += [s[len(s) // 2]] if len(s) else []
    picks += [k for k in range(len(cross)) if k not in picks][: max(0, n - len(picks))]
    picks = sorted({int(k) for k in picks})[:n]
    J = np.arange(d_a)[metrics.joint_dims(d_a)]  # joint dimensions
    joints = J[np.argsort(-a_gt[..., J].reshape(-1, len(J)).std(0))[:3]]
    first = {m: chunks[m, s][0] for m, s in sorted(chunks, key=lambda ms: -ms[1])}  # method -> lowest seed, draw 0
    colors = ListedColormap(["#9e9e9e", "#d62728", "#1f77b4", "#2ca02c"])  # WAIT, ACT, RELEASE, RETURN_HOME
    fig, axes = pyplot().subplots(
        1 + len(joints), len(picks), figsize=(3.4 * len(picks), 1.6 + 2.1 * len(joints)), squeeze=False, sharex=True
    )
    h = np.arange(1, H + 1)
    strip = dict(cmap=colors, vmin=0, vmax=len(data.PHASES) - 1, aspect="auto", interpolation="nearest")  # plan
    for c, w in enumerate(picks):
        strips = np.stack([z[w]] + ([p_full[w].argmax(-1)] if p_full is not None else []))  # (1|2, H)
        ax = axes[0, c]
        ax.imshow(strips, extent=(0.5, H + 0.5, len(strips) - 0.5, -0.5), **strip)
        ax.set_yticks(range(len(strips)), ["truth", "planner"][: len(strips)])
        ep, t0 = (int(v) for v in ds.index[w][:2])
        kind = "cross-phase" if len(metrics.transitions(z[w], W["valid"][w])) else "one phase"
        ax.set_title(f"episode #{ep}, t = {t0} ({kind})", fontsize=9)
        for r, j in enumerate(joints, 1):
            ax = axes[r, c]
            ax.plot(h, a_gt[w, :, j], color="black", lw=2.5, label="ground truth")
            for i, (m, a) in enumerate(first.items()):
                ax.plot(h, a[w, :, j], lw=1.2, ls=("-", "--", ":", "-.")[i % 4], label=TITLE[m])
            ax.set_ylabel(f"joint {j} (rad)" if c == 0 else "")
            ax.grid(alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("position h")
    handles, labels = axes[-1, 0].get_legend_handles_labels()
    handles += [Patch(color=colors(k), label=name) for k, name in enumerate(data.PHASES)]
    fig.legend(handles=handles, loc="lower center", ncol=min(len(handles), 7), fontsize=8)
    save(fig, path, rect=(0, 0.1, 1, 1))
    return path.name


# ---- Command line -------------------------------------------------------------------------------


def one_line_errors(run, interrupted="run the same command again to continue"):
    """run(): bad input (a bad flag or file, no runs, mixed configurations, a failing stage) ends as
    one line, not a traceback; Ctrl-C says how to continue."""
    try:
        return run()
    except (StageError, FlagError, data.DatasetError) as err:
        raise SystemExit(f"error: {err}") from None
    except KeyboardInterrupt:
        raise SystemExit(f"interrupted: {interrupted}") from None


def main(argv=None):
    return one_line_errors(lambda: evaluate_folder(parse_config(argv)))


if __name__ == "__main__":
    main()
