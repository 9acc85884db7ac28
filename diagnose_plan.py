"""Why the ordered plan changes the actions so little here: six diagnostics of Table 1's runs (paper
Sec. 3.2's metrics and baselines, Sec. 4.1's result, Sec. 4.3's oracle phases).

Usage:
    python diagnose_plan.py [--preset tiny|default|paper] [--runs runs] [--seeds 3] [--shifts 1,2,4]

Reads the finished runs evaluate.py scores (planner, actions/{original,phaseplan,oracle}/seed<k>, their
predictions.npz) and the same full validation windows and flow-noise draws as Table 1; trains nothing
but linear probes. Writes <root>/diagnose_plan.json and diagnose_plan.md:

  probe      Is the plan already in what the expert reads? A multinomial logistic read-out of the H
             future phases z_{t+1..t+H} from E's prefix tokens X_t, and from Original's final
             action-expert tokens x (the last Euler step), fit on the training windows (its L2 weight
             chosen on the last training episodes), scored on the validation windows, beside the planner.
  overtrust  The planner's accuracy on the training windows stage 2 learns from, and on validation.
  split      PhasePlan - Original and Oracle - Original per window, by how right the plan was (every
             position / the transition types / wrong) and by single- or cross-phase window.
  shifted    A degraded oracle: the Oracle's expert on the true future phases with every boundary moved
             by s = +-k steps (the sign drawn per window), k in --shifts; then on the planner's plan.
  swapped    The Oracle's expert (trained on the true phases) on the planner's plan, argmax and soft;
             PhasePlan's expert (trained on the planner's plan) on the true phases.
  timing     How much of each boundary's timing the scene fixes: the operator's delay from the red
             package's cue (it reaches the actionable line, conveyor.ConveyorWorld) to the labelled
             WAIT -> ACT boundary varies per episode; the best guess given the cue and "not started
             yet" (the median of the training episodes' delays past that point) sets a floor on any
             planner's timing error, compared with the planner's own on the same windows. The same
             timer for ACT -> RELEASE and RELEASE -> RETURN_HOME, from the labelled start of the phase.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

import conveyor
import data
import evaluate
import metrics
import phaseplan as pp
import trainer
from evaluate import md_table, pct
from flags import check, opt
from trainer import StageError, run_root

# ---- Configuration ----------------------------------------------------------------------------


@dataclass
class DiagnosePlanConfig(evaluate.EvalConfig):
    """evaluate.py's fields (runs, windows, noise draws) and the diagnostics' own."""

    shifts: str = opt("1,2,4", "boundary shifts k (steps) of the degraded oracle, comma-separated")
    shift_seed: int = opt(0, "seed of the per-window sign of each shift")
    probe_iters: int = opt(100, "L-BFGS iterations of each logistic probe fit")
    probe_l2: str = opt("1e-4,1e-3,1e-2", "L2 weights a probe chooses from on the last training episodes")
    probe_holdout: int = opt(10, "training episodes held out to choose the probe's L2 weight")


PRESETS = {"tiny": dict(batch_size=128, probe_iters=10, probe_holdout=1), "default": dict(), "paper": dict()}

RULES = {
    "shifts": (lambda v: all(k.isdigit() and int(k) >= 1 for k in v.split(",")), "comma-separated steps >= 1"),
    "probe_l2": (lambda v: all(_positive(x) for x in v.split(",")), "comma-separated numbers > 0"),
    "probe_iters": trainer.POSITIVE,
    "probe_holdout": trainer.POSITIVE,
    "shift_seed": trainer.NATURAL,
}
# the methods every diagnostic compares: the reference, the paper's method, the one reading the true phases
ORIGINAL, PROPOSED = evaluate.TABLE1_REFERENCES[0], pp.PROPOSED
ORACLE = next(m.name for m in pp.METHOD_TABLE if m.needs_ground_truth)
RUNS = (ORIGINAL, PROPOSED, ORACLE)


def _positive(x):
    try:
        return float(x) > 0
    except ValueError:
        return False


def parse_config(argv=None) -> DiagnosePlanConfig:
    cfg = trainer.parse_config(DiagnosePlanConfig, PRESETS, argv, __doc__.split("\n\n")[0])
    check(cfg, evaluate.EVAL_RULES | RULES)
    return cfg


# ---- Shared pieces: windows, per-window errors, inference with a given plan ---------------------


def window_errors(actions, target, hand) -> np.ndarray:
    """Joint MAE of each window (N,) from chunks (..., N, H, d_a) in radians (full windows: every position)."""
    J = metrics.joint_dims(target.shape[-1], hand)
    return np.abs(actions[..., J] - target[..., J]).mean((-1, -2))


def transition_list(z_n) -> list:
    """The ordered (from, to, boundary) list of one window's labels (metrics.transitions, all valid)."""
    return metrics.transitions(z_n, np.ones(len(z_n), bool))


def transition_types(z_n) -> list:
    """The ordered (from, to) list of one window's labels."""
    return [x[:2] for x in transition_list(z_n)]


def plan_category(z, z_hat) -> np.ndarray:
    """Per window: "exact" (every position), "types" (the transition types, not every position), "wrong"."""
    out = []
    for a, b in zip(z, z_hat):
        same_types = transition_types(a) == transition_types(b)
        out.append("exact" if (a == b).all() else "types" if same_types else "wrong")
    return np.array(out)


@torch.no_grad()
def chunks_with_plan(model, ds, cfg, device, noises, D, plan=None) -> np.ndarray:
    """(draws, N, H, d_a) radians: the model's chunks on every noise draw, its expert conditioned on
    `plan` (N, H, K) in place of its own (phaseplan.PhasePlanModel.sample_actions' plan_p), or its own."""
    out, ds = [], ds.with_history(model.cfg.history)  # the earlier views the run's expert reads, if any
    for eps_all in noises.values():
        A = []
        for n0, batch in evaluate.batches(ds, cfg.batch_size):
            batch = trainer.to_device(batch, device)
            B = len(batch["state"])
            p = None if plan is None else torch.as_tensor(plan[n0 : n0 + B], dtype=torch.float32, device=device)
            A.append(model.sample_actions(batch, noise=eps_all[n0 : n0 + B].to(device), plan_p=p).cpu())
        out.append(D.normalizer.unnormalize(torch.cat(A).double().numpy(), "action"))
    return np.stack(out)


def shifted_phases(labels, episode, frame, H, shift) -> np.ndarray:
    """(N, H) the true phases of each window (episode position, frame t) with every boundary moved by
    shift[n] steps (> 0 later, < 0 earlier): position h reads the episode's label at t + h - shift[n],
    held at the episode's ends, so boundaries beyond the window move in as well."""
    rows = [np.clip(t + np.arange(H) - s, 0, len(labels[i]) - 1) for i, t, s in zip(episode, frame, shift)]
    return np.stack([labels[i][r] for i, r in zip(episode, rows)])


def one_hot(z, K) -> np.ndarray:
    return np.eye(K, dtype=np.float32)[z]  # (N, H, K)


def action_row(chunks, W, hand) -> dict:
    """Overall and cross-phase joint MAE, mean and sample std over (run, draw) chunks (R, D, N, H, d_a)."""
    cross = metrics.cross_phase(W["phase"], W["valid"])  # (N,)
    e = window_errors(chunks, W["target"], hand)  # (R, D, N)
    overall = e.mean(-1).ravel()
    cp = e[..., cross].mean(-1).ravel()
    return {
        "joint_mae": list(metrics.mean_and_spread(overall)),
        "cross_phase_joint_mae": list(metrics.mean_and_spread(cp)),
    }


# ---- 1. probe: the future phases read linearly from frozen features ----------------------------


@torch.no_grad()
def features(model, ds, cfg, device, what, noise=None) -> torch.Tensor:
    """(N, F) frozen features of each window: "prefix" E's X_t (padding tokens zeroed), flattened;
    "expert" the final action-expert tokens x (B, H, D) of the last Euler step, flattened."""
    out, captured, ds = [], {}, ds.with_history(model.cfg.history)
    hook = model.expert.register_forward_hook(lambda m, i, o: captured.__setitem__("x", o[1]))
    try:
        for n0, batch in evaluate.batches(ds, cfg.batch_size):
            batch = trainer.to_device(batch, device)
            if what == "prefix":
                X_t, X_mask = model.encoder(batch)  # (B, N, D), (B, N)
                out.append((X_t * X_mask[..., None]).flatten(1).cpu())
            else:
                B = len(batch["state"])
                model.sample_actions(batch, noise=noise[n0 : n0 + B].to(device))
                out.append(captured["x"].flatten(1).cpu())  # the last call: the final Euler step's tokens
    finally:
        hook.remove()
    return torch.cat(out)


def fit_probe(X, z, l2, iters) -> tuple[torch.Tensor, torch.Tensor]:
    """Multinomial logistic regression of z (N, H) on X (N, F), standardized: W (F, H*K), b; L-BFGS on
    mean cross-entropy over the H positions + l2 * |W|^2."""
    K, H = len(data.PHASES), z.shape[1]
    W = torch.zeros(X.shape[1], H * K, requires_grad=True)
    b = torch.zeros(H * K, requires_grad=True)
    opt_ = torch.optim.LBFGS([W, b], max_iter=iters, line_search_fn="strong_wolfe", history_size=20)

    def closure():
        opt_.zero_grad()
        logits = (X @ W + b).view(len(X), H, K)
        loss = F.cross_entropy(logits.reshape(-1, K), z.reshape(-1)) + l2 * (W * W).sum()
        loss.backward()
        return loss

    opt_.step(closure)
    return W.detach(), b.detach()


def probe(X_train, z_train, ep_train, X_val, cfg) -> tuple[np.ndarray, float]:
    """The probe's p (N_val, H, K) on validation, its L2 weight chosen on the last --probe-holdout
    training episodes (accuracy there), then refit on every training window."""
    mu, sd = X_train.mean(0), X_train.std(0).clamp_min(1e-6)
    Xs, Xv = (X_train - mu) / sd, (X_val - mu) / sd
    held = torch.as_tensor(np.isin(ep_train, np.unique(ep_train)[-cfg.probe_holdout :]))
    K, H = len(data.PHASES), z_train.shape[1]
    scores = {}
    for l2 in (float(x) for x in cfg.probe_l2.split(",")):
        W, b = fit_probe(Xs[~held], z_train[~held], l2, cfg.probe_iters)
        scores[l2] = float(((Xs[held] @ W + b).view(-1, H, K).argmax(-1) == z_train[held]).float().mean())
    l2 = max(scores, key=scores.get)
    W, b = fit_probe(Xs, z_train, l2, cfg.probe_iters)
    return (Xv @ W + b).view(-1, H, K).softmax(-1).double().numpy(), l2


def phase_row(z, p, valid) -> dict:
    """Per-position accuracy, macro-F1 and transition type (cross-phase windows) of p on z."""
    m = metrics.phase_metrics(z, p, valid, len(data.PHASES))
    return {k: m[k] for k in ("accuracy", "macro_f1", "transition_type_accuracy")}


# ---- 6. timing: the WAIT -> ACT boundary given the scene ------------------------------------------


def cue_frames(D) -> dict:
    """Episode position i -> (cue frame, labelled WAIT -> ACT boundary frame) from replaying each
    episode's world seed with its operator (the cue is a fact of the world, not of the operator's log);
    an episode whose replay does not match the recording's length is left out."""
    meta = data.read_episode_meta(D.root)
    worlds, out = {}, {}
    for i, ep in enumerate(D.demos.episodes):
        m = meta.get(ep.episode_index)
        act = np.flatnonzero(D.demos.labels[i] == data.ACT)
        if m is None or not len(act) or m.get("task", conveyor.TASK.name) != conveyor.TASK.name:
            continue
        size = ep.images[D.demos.image_keys[0]].shape[1]
        world = worlds.get(size) or worlds.setdefault(size, conveyor.ConveyorWorld(conveyor.TASK.world_config(size)))
        r = conveyor.run_expert_episode(world, int(m["seed"]), operator=m.get("operator", "human"))
        if r["frames"] == len(ep) and r["cue_frame"] is not None:
            out[i] = (int(r["cue_frame"]), int(act[0]))
    return out


# The boundaries of the task's phase order and the event each is timed from: the WAIT -> ACT boundary
# from the cue (a fact of the world), each later one from the labelled start of the phase it ends
BOUNDARIES = {
    (data.WAIT, data.ACT): "the cue (the red package at the actionable line)",
    (data.ACT, data.RELEASE): "the labelled start of ACT",
    (data.RELEASE, data.RETURN_HOME): "the labelled start of RELEASE",
}


def boundary_frames(D) -> dict:
    """(a, b) of BOUNDARIES -> {episode position i: (reference event frame, labelled boundary frame)}."""
    out = {(data.WAIT, data.ACT): cue_frames(D)}
    for a, b in list(BOUNDARIES)[1:]:
        out[a, b] = {}
        for i, z in enumerate(D.demos.labels):
            start, end = np.flatnonzero(z == a), np.flatnonzero(z == b)
            if len(start) and len(end):
                out[a, b][i] = (int(start[0]), int(end[0]))
    return out


def timer_error(frames, train, W, z_hat, boundary) -> dict:
    """The error of a timer that knows the reference event and that the boundary has not come yet
    by the window's frame t (its guess: the median of the training episodes' delays still possible),
    against the planner's, on the validation windows whose only true transition is `boundary` (the
    planner's where its transition types match)."""
    delays = np.array([b - r for i, (r, b) in frames.items() if i in train])  # the training episodes' delays
    rows = []
    for n, (i, t) in enumerate(zip(W["episode"], W["frame"]) if len(delays) else []):
        if transition_types(W["phase"][n]) != [boundary] or int(i) not in frames:
            continue
        ref, b = frames[int(i)]
        later = delays[delays >= t + 1 - ref]  # the delays still possible: no boundary by frame t
        guess = ref + (np.median(later) if len(later) else delays.max())
        h = transition_list(W["phase"][n])[0][2]  # the boundary's position in the window, and the planner's
        h_hat = transition_list(z_hat[n])[0][2] if transition_types(z_hat[n]) == [boundary] else None
        rows.append((abs(guess - b), None if h_hat is None else abs(h_hat - h)))
    matched = [(f, e) for f, e in rows if e is not None]
    mean = lambda x: float(np.mean(x)) if len(x) else float("nan")  # noqa: E731
    spread = [np.median(delays), delays.std(ddof=1), delays.min(), delays.max()] if len(delays) > 1 else [np.nan] * 4
    return {
        "episodes": len(delays),  # the training episodes whose reference event and boundary were found
        "delay_frames": dict(zip(("median", "std", "min", "max"), map(float, spread))),
        "windows": len(rows),
        "floor_all": mean([f for f, _ in rows]),
        "planner_type_accuracy": len(matched) / max(len(rows), 1),
        "floor_matched": mean([f for f, _ in matched]),
        "planner_matched": mean([e for _, e in matched]),
    }


def timing_floor(D, W, p) -> dict:
    """timer_error of each boundary of BOUNDARIES ("A -> B"), the planner's argmax plan beside it."""
    frames, train, z_hat = boundary_frames(D), set(D.split["train"]), p.argmax(-1)
    return {
        f"{data.PHASES[a]} -> {data.PHASES[b]}": timer_error(frames[a, b], train, W, z_hat, (a, b))
        for a, b in BOUNDARIES
    }


def gain_split(P, seeds, W, hand, z_hat) -> list:
    """PhasePlan - Original and Oracle - Original (% of Original's joint MAE, per-window errors averaged
    over seeds x draws) per single- / cross-phase window and plan_category of the planner's plan."""
    z = W["phase"]
    e = {ms: window_errors(x["actions"], W["target"], hand) for ms, x in P.items()}  # (D, N)
    gain = {m: np.mean([e[m, s] - e[ORIGINAL, s] for s in seeds], axis=(0, 1)) for m in (PROPOSED, ORACLE)}
    base = np.mean([e[ORIGINAL, s] for s in seeds], axis=(0, 1))  # (N,)
    cat, cross = plan_category(z, z_hat), metrics.cross_phase(z, W["valid"])
    rows = []
    for part, keep in (("single-phase", ~cross), ("cross-phase", cross)):
        for c in ("exact", "types", "wrong", "all"):
            k = keep & ((cat == c) if c != "all" else True)
            if k.any():
                rel = {m: float(100 * gain[m][k].sum() / base[k].sum()) for m in gain}
                rows.append({"windows": part, "plan": c, "n": int(k.sum()), **rel})
    return rows


def experts_on_plans(cfg, D, ds, W, noises, folders, P, p_val, device) -> dict:
    """{"experts": {method:plan: plan accuracy, action_row}, "oracle_true_matches_predictions"}: the
    Oracle's expert on the true, shifted (--shifts) and planner's plans, PhasePlan's on the true plan,
    each method on its own (its predictions); every run loaded once."""
    K, z, H, seeds = len(data.PHASES), W["phase"], ds.H, range(cfg.seeds)
    signs = np.random.default_rng(cfg.shift_seed).choice([-1, 1], len(ds))
    plans, accuracy = {"true": one_hot(z, K)}, {"true": 1.0}
    for k in (int(x) for x in cfg.shifts.split(",")):
        zs = shifted_phases(D.demos.labels, W["episode"], W["frame"], H, signs * k)  # (N, H)
        plans[f"shift{k}"], accuracy[f"shift{k}"] = one_hot(zs, K), float((zs == z).mean())
    z_hat = p_val.argmax(-1)
    plans["planner_argmax"], plans["planner_soft"] = one_hot(z_hat, K), p_val.astype(np.float32)
    accuracy["planner_argmax"] = accuracy["planner_soft"] = float((z_hat == z).mean())
    experts = {ORACLE: list(plans), PROPOSED: ["true"]}
    chunks, out = {}, {}
    for m, names in experts.items():
        for s in seeds:
            model = trainer.load_run(folders[m, s], device).model
            for name in names:
                chunks[m, name, s] = chunks_with_plan(model, ds, cfg, device, noises, D, plans[name])
    # the oracle's own plan through plan_p: its predictions, to the bit
    out["oracle_true_matches_predictions"] = float(np.abs(chunks[ORACLE, "true", 0] - P[ORACLE, 0]["actions"]).max())
    out["experts"] = {}
    for m, names in experts.items():
        for name in names:
            row = action_row(np.stack([chunks[m, name, s] for s in seeds]), W, W_hand(W))
            out["experts"][f"{m}:{name}"] = {"plan_accuracy": accuracy[name], **row}
            print(f"{m} expert on {name}:", json.dumps(out["experts"][f"{m}:{name}"]), flush=True)
    for m in RUNS:  # the methods as trained and run, from their predictions
        out["experts"][f"{m}:own"] = action_row(np.stack([P[m, s]["actions"] for s in seeds]), W, W_hand(W))
    return out


def W_hand(W):
    """The hand's action dimension of window_arrays' W, or None."""
    return int(W["hand"][0]) if len(W["hand"]) else None


# ---- The diagnostics ---------------------------------------------------------------------------


def diagnose(cfg: DiagnosePlanConfig) -> dict:
    root, d = run_root(cfg), trainer.setup_device(cfg.device)
    D, mcfg = evaluate.load_runs(cfg, d)
    seeds = range(cfg.seeds)
    folders = {(m, s): root / "actions" / m / f"seed{s}" for m in RUNS for s in seeds}
    missing = [f for f in [root / "planner", *folders.values()] if not trainer.is_finished(f)]
    missing += [f for f in folders.values() if not evaluate.predictions_file(f).is_file()]
    if missing:
        raise StageError(f"{missing[0]} is not a finished, evaluated run: train it, then run evaluate.py")
    ds = D.windows("val", mcfg, full_only=True)
    W, noises = evaluate.window_arrays(cfg, D, ds, mcfg), evaluate.noise_tensors(cfg, len(ds), mcfg)
    hand, z = W_hand(W), W["phase"]
    P = {ms: dict(np.load(evaluate.predictions_file(f))) for ms, f in folders.items()}
    for ms, x in P.items():
        if len(x["frame"]) != len(ds) or (x["frame"] != W["frame"]).any() or len(x["actions"]) != cfg.noise_draws:
            raise StageError(f"{folders[ms]}'s predictions.npz is of other windows or draws: run evaluate.py again")
    planner = trainer.load_run(root / "planner", d.device, ("encoder", "planner")).model
    p_val = evaluate.infer(planner, ds, cfg, d.device, phases=True)["p"]  # (N, H, K)
    z_hat = p_val.argmax(-1)
    res = {
        "windows": len(ds),
        "seeds": list(seeds),
        "noise_draws": cfg.noise_draws,
        "planner": phase_row(z, p_val, W["valid"]),
    }
    print(f"{len(ds)} validation windows; planner per position {res['planner']['accuracy']:.1%}", flush=True)

    # 2. overtrust: the planner on the training windows stage 2 trains on
    train_ds = D.windows("train", mcfg, full_only=True)
    Wt = evaluate.window_arrays(cfg, D, train_ds, mcfg)
    p_train = evaluate.infer(planner, train_ds, cfg, d.device, phases=True)["p"]
    res["overtrust"] = {
        "train": phase_row(Wt["phase"], p_train, Wt["valid"]),
        "val": res["planner"],
        "train_windows": len(train_ds),
    }
    print("overtrust:", json.dumps(res["overtrust"]), flush=True)

    # 1. probe: from X_t (E, shared by every method) and from Original's final expert tokens
    original = trainer.load_run(folders[ORIGINAL, 0], d.device).model
    zt = torch.as_tensor(Wt["phase"])
    train_noise = torch.randn(
        (len(train_ds), mcfg.H, mcfg.d_a), generator=torch.Generator().manual_seed(cfg.noise_seed)
    )
    res["probe"] = {}
    for what in ("prefix", "expert"):
        Xtr = features(original, train_ds, cfg, d.device, what, train_noise)
        Xv = features(original, ds, cfg, d.device, what, noises[cfg.noise_seed])
        p_probe, l2 = probe(Xtr, zt, Wt["episode"], Xv, cfg)
        res["probe"][what] = {**phase_row(z, p_probe, W["valid"]), "features": int(Xtr.shape[1]), "l2": l2}
        print(f"probe {what}:", json.dumps(res["probe"][what]), flush=True)

    # 3. split: the per-window gain by how right the plan was and by single / cross phase
    res["split"] = gain_split(P, seeds, W, hand, z_hat)
    print("split:", json.dumps(res["split"]), flush=True)

    # 4.-5. the experts on other plans: shifted true phases, the planner's plan, the true phases
    res |= experts_on_plans(cfg, D, ds, W, noises, folders, P, p_val, d.device)
    # 6. timing: what a timer from each boundary's reference event gets, against the planner
    res["timing"] = timing_floor(D, W, p_val)
    print("timing:", json.dumps(res["timing"]), flush=True)
    return res


# ---- Report ------------------------------------------------------------------------------------


def phase_cells(r) -> list:
    """Per position, macro-F1 and transition type of a phase_row, as percentages."""
    return [pct(r[k]) for k in ("accuracy", "macro_f1", "transition_type_accuracy")]


def probe_tables(res) -> list:
    """The probe and overtrust sections."""
    rows = [["the planner (stage 1, nonlinear)", *phase_cells(res["planner"])]]
    for what, title in (("prefix", "E's prefix tokens X_t"), ("expert", "Original's final action-expert tokens x")):
        r = res["probe"][what]
        rows.append([f"linear probe of {title} ({r['features']} features, L2 {r['l2']:g})", *phase_cells(r)])
    o = res["overtrust"]
    return [
        "### Is the plan already in what the expert reads? (probe)\n",
        md_table(["read-out of z_{t+1..t+H}", "per position", "macro-F1", "transition type (cross-phase)"], rows),
        "\n### Does stage 2 see a better plan than it meets? (overtrust)\n",
        md_table(
            ["planner on", "windows", "per position", "macro-F1", "transition type"],
            [
                ["training windows (stage 2's)", o["train_windows"], *phase_cells(o["train"])],
                ["validation windows", res["windows"], *phase_cells(o["val"])],
            ],
        ),
    ]


PLAN_CATEGORIES = {
    "exact": "every position right",
    "types": "transition types right, not every position",
    "wrong": "transition types wrong",
    "all": "all",
}
PLAN_NAMES = {
    "true": "the true future phases",
    "planner_argmax": "the planner's plan (argmax, one-hot)",
    "planner_soft": "the planner's plan (p, soft)",
    "own": "its own (as in Table 1)",
}


def action_tables(res) -> list:
    """The split and the shifted / swapped sections, against Original's own joint MAE."""
    split = [
        [r["windows"], PLAN_CATEGORIES[r["plan"]], r["n"], f"{r[PROPOSED]:+.1f}%", f"{r[ORACLE]:+.1f}%"]
        for r in res["split"]
    ]
    ref = res["experts"][f"{ORIGINAL}:own"]
    rel = lambda r, k: f"{100 * (r[k][0] / ref[k][0] - 1):+.1f}%"  # noqa: E731
    rows = []
    for key, r in res["experts"].items():
        m, name = key.split(":")
        label = PLAN_NAMES.get(name) or f"the true phases, every boundary moved ±{name[5:]} steps (sign per window)"
        acc = pct(r["plan_accuracy"]) if "plan_accuracy" in r else "—"
        rows.append([evaluate.TITLE[m].split(" (")[0], label, acc, evaluate.spread(r["joint_mae"])])
        rows[-1] += [rel(r, "joint_mae"), evaluate.spread(r["cross_phase_joint_mae"]), rel(r, "cross_phase_joint_mae")]
    header = ["expert (trained as)", "conditioned on", "plan per position", "joint MAE", "vs Original"]
    return [
        "\n### Where does the gain sit? (split; joint MAE against Original's on the same windows)\n",
        md_table(["windows", "the planner's plan", "windows (n)", "PhasePlan - Original", "Oracle - Original"], split),
        "\n### How much is plan accuracy worth? Does the expert use a right plan? (shifted, swapped)\n",
        md_table(header + ["cross-phase MAE", "vs Original"], rows),
    ]


def timing_table(res) -> list:
    """The timing section: a row per boundary."""
    rows = []
    for (name, t), event in zip(res["timing"].items(), BOUNDARIES.values()):
        dl = t["delay_frames"]
        delay = f"{dl['median']:g} ({dl['std']:.2f}, {dl['min']:g}–{dl['max']:g})" if t["episodes"] > 1 else "—"
        rows.append([name, event, f"{t['episodes']}", delay, t["windows"], f"{t['floor_all']:.2f}"])
        rows[-1] += [pct(t["planner_type_accuracy"]), f"{t['floor_matched']:.2f}", f"{t['planner_matched']:.2f}"]
    header = ["boundary", "timed from", "training episodes", "delay (frames): median (std, range)"]
    header += ["validation windows", "timer's error", "planner types it right", "timer's error there", "planner's"]
    note = (
        "\n\nA window counts where its only true transition is the boundary; the timer knows the event and that "
        "the boundary has not come by the window's frame, and guesses the median of the training episodes' delays "
        "still possible. Errors in steps; the last two columns on the windows whose transition the planner types right."
    )
    return ["\n### How predictable is the timing at all? (timing)\n", md_table(header, rows) + note]


def report(res) -> str:
    """The diagnostics' tables as Markdown."""
    return "\n".join(probe_tables(res) + action_tables(res) + timing_table(res)) + "\n"


def main(argv=None):
    def run():
        cfg = parse_config(argv)
        res = diagnose(cfg)
        root = run_root(cfg)
        trainer.atomic_write(evaluate.jsonable(res), root / "diagnose_plan.json")
        md = report(res)
        (root / "diagnose_plan.md").write_text(md)
        print("\n" + md + f"\nwrote {root / 'diagnose_plan.json'}, {root / 'diagnose_plan.md'}")
        return res

    return evaluate.one_line_errors(run)


if __name__ == "__main__":
    main()
