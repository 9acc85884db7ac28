"""Closed-loop failure diagnosis: what the scene held when a learned policy committed to a package.

For every closed-loop episode of the given runs this records, at the frame the arm first leaves home
(the commitment), each package's colour and belt position, which package was nearest the actionable
line and nearest the hand, how long until the red package reached the line, which package the hand
grasped first, and the plan the policy had predicted for that frame. Then two direct questions:

  * probe: can a linear read-out (ridge) of the frozen encoder's tokens X_t, on the frames the policy
    saw, tell the red package's place along the belt and whether it has crossed the actionable line
    (the cue to leave home), as well as it tells the white packages'?
  * recolour: the same worlds with the white packages in another colour (blue: in no dataset; green: a
    target of the pretraining mixture): does the policy still grasp a distractor?
  * reword: the same worlds with the instruction naming another colour than red ("pick up the white
    package ..."): does the colour word change which package the policy takes?
  * descent: for every first closing, the hand's way down onto the red package: did the package pass
    inside the grasp tolerance before the hand closed, how far along the belt was it when the hand reached
    its height, and how fast did the hand go along the belt as it came down; per outcome, beside the human
    operator model's on the same worlds.
  * --words (offline, no closed loop): does a model read the colour word at all? Validation L_flow with
    each instruction as recorded against the same windows, tau and noise with the package's colour word
    replaced: the base on each task of the pretraining mixture, each run on the task's validation split.

Usage:
    python diagnose.py --policy phaseplan,original --policy-seed 0,1,2 --episodes 50 --seed 200000
    python diagnose.py --recolour "" --reword white,yellow --out runs/default/diagnose_reword.json
    python diagnose.py --words                  # writes runs/default/diagnose_words.json
"""

import functools
import json
import sys
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

import conveyor
import data
import flags
import phaseplan as pp
import pretrain
import serve
import simulate
import trainer
from conveyor import ConveyorWorld, WorldConfig
from flags import opt


@dataclass
class DiagnoseConfig:
    """diagnose.py's flags."""

    runs: str = opt("runs", "root of the run folders")
    preset: str = opt("default", "preset folder under --runs")
    policy: str = opt("phaseplan,original", "comma-separated stage-2 methods")
    policy_seed: str = opt("0,1,2", "comma-separated training seeds")
    episodes: int = opt(50, "episodes per run")
    seed: int = opt(200_000, "episode i uses world seed seed + i (simulate.py's selection seeds by default)")
    recolour: str = opt("blue,green", "comma-separated: the white packages' colour in each recoloured twin world")
    reword: str = opt("", "comma-separated: the colour the instruction names in each reworded twin world")
    words: bool = opt(False, "only the offline colour-word read-out (the base on the mixture, the runs on the task)")
    out: str = opt("", "the report ('' = <runs>/<preset>/diagnose.json; diagnose_words.json)")


def colour_list_rule(excluded: set) -> tuple:
    """A FLAG_RULES entry: comma-separated colours of conveyor.COLORS, none of `excluded`."""
    allowed = sorted(set(conveyor.COLORS) - excluded)
    return (lambda v: all(k in allowed for k in v.split(",") if k), f"comma-separated colours of {allowed}")


FLAG_RULES = {
    "episodes": (lambda v: v >= 2, ">= 2 (the probes train on even seeds, score on odd)"),
    "seed": serve.SEED_RULE,
    "recolour": colour_list_rule({"white", "red"}),
    "reword": colour_list_rule({"red"}),
}


def recoloured(cfg: WorldConfig, colour: str) -> WorldConfig:
    """The same world with every package but the red one in `colour`."""
    return replace(cfg, colors=("red",) + (colour,) * (len(cfg.colors) - 1))


def reworded(cfg: WorldConfig, colour: str) -> WorldConfig:
    """The same world whose instruction names `colour` instead of red (the task's words otherwise)."""
    return replace(cfg, instruction=replace(conveyor.TASK, target=colour).instruction)


class TracedWorld(ConveyorWorld):
    """A ConveyorWorld that keeps, per episode (in traces[seed]), every package's (x, y) and the TCP at each
    observed frame, the grasps, and the plan the policy predicted for each frame (PlanRecorder)."""

    def __init__(self, cfg: WorldConfig, traces: dict, share_renderer=None):
        super().__init__(cfg, share_renderer=share_renderer)
        self.traces = traces

    def reset(self, seed: int) -> dict:
        self.trace = self.traces[seed] = {"packages": [], "tcp": [], "over": [], "plans": {}, "probe": []}
        obs = super().reset(seed)
        self.trace["grasps"] = self.events["grasps"]  # the episode's own list: (frame, package) per grasp
        return obs

    def observe(self) -> dict:
        tr = self.trace
        tr["packages"].append(np.array([self.package_pos(k)[:2] for k in range(self.n_packages)]))  # (n, 2)
        tr["tcp"].append(self.tcp()[0][:2])
        tr["over"].append(self.red_offset()[1])  # (3,) the red package from the hand over the grasp tolerance
        return super().observe() | {"trace": tr, "frame": self.frame}


class PlanRecorder:
    """A TrainedPolicy that writes each chunk's plan into the trace of the observation it answers, and
    with `probe`, E's flattened tokens X_t (N * D,) of the observation."""

    def __init__(self, policy, probe: bool):
        self.policy, self.probe = policy, probe
        self.name, self.H, self.metadata = policy.name, policy.H, policy.metadata
        self.history = policy.history  # PolicyEpisode then hands over the earlier views

    def new_generator(self, episode=None):
        return self.policy.new_generator(episode)

    def predict_many(self, observations, generators):
        replies = self.policy.predict_many(observations, generators)
        if self.probe:
            served = self.policy.served
            with torch.inference_mode():
                X_t, _ = served.model.encoder(served.batch([serve.to_request(o) for o in observations]))
            for obs, x in zip(observations, X_t.flatten(1).float().cpu().numpy()):
                obs["trace"]["probe"].append((obs["frame"], x))
        for obs, (_, plan) in zip(observations, replies):
            for h, z in enumerate([] if plan is None else plan):
                obs["trace"]["plans"][obs["frame"] + h] = int(z)
        return replies


def commitment(trace: dict, outcome: dict, cfg: WorldConfig) -> dict | None:
    """The scene at the frame the arm first left home (None: it never left)."""
    s, speed = outcome["start_frame"], outcome["belt_speed"]
    if s is None:
        return None
    pos = trace["packages"][s]  # (n, 2) x, y
    kind = lambda k: "red" if k == 0 else "distractor"  # noqa: E731
    to_line = cfg.actionable_y - pos[:, 1]  # metres still to go to the line; negative: past it
    on_belt = np.abs(pos[:, 0] - cfg.belt_x) < cfg.belt_half_width
    hand = np.linalg.norm(pos - trace["tcp"][s], axis=1)
    first = trace["grasps"][0][1] if trace["grasps"] else None
    past = [k for k in range(len(pos)) if on_belt[k] and -0.15 < to_line[k] <= 0.0]  # within 0.15 m past the line
    return {
        "start_frame": s,
        "start_delay_s": outcome["start_delay_s"],
        "red_to_line_s": float(to_line[0] / speed),  # > 0: the red package had not reached the line
        "nearest_line": kind(int(np.argmin(np.where(on_belt, np.abs(to_line), np.inf)))),
        "nearest_hand": kind(int(np.argmin(hand))),
        "distractor_just_past_line": any(k != 0 for k in past),
        "first_grasp": None if first is None else kind(first),
        "first_grasp_to_line_s": None if first is None else float(to_line[first] / speed),
        "plan_at_start": conveyor.PHASES[trace["plans"][s]] if s in trace["plans"] else None,
    }


def descent(trace: dict, outcome: dict, cfg: WorldConfig) -> dict | None:
    """The hand's way down onto the red package up to its first closing (None: it never closed): how many
    frames before it had the package inside the grasp tolerance on every axis (a closing then would have
    grasped it), the package's along-belt offset from the hand (> 0: downstream) when the hand first came
    within the height tolerance, and the hand's speed along the belt over the belt's while it came down the
    last three tolerances of height (1: it goes with the package; 0: it comes straight down)."""
    if not outcome["closings"]:
        return None
    F = outcome["closings"][0]["frame"]
    over = np.array(trace["over"][: F + 1])  # (F + 1, 3) across, along, height over the tolerance
    y_hand = np.array(trace["tcp"][: F + 1])[:, 1]  # (F + 1,) the hand's place along the belt (world y, m)
    y_red = np.array(trace["packages"][: F + 1])[:, 0, 1]  # (F + 1,) the red package's
    low = np.flatnonzero(over[:, 2] < 1)
    at = int(low[0]) if len(low) else F  # the first frame within the height tolerance (else the closing's)
    high = np.flatnonzero(over[:at, 2] >= 3)
    top = int(high[-1]) if len(high) else 0  # the last frame three tolerances or more above it
    pace = (y_hand[at] - y_hand[top]) / max(at - top, 1) * cfg.control_hz / outcome["belt_speed"]
    return {
        "window_frames": int((over[:F] < 1).all(1).sum()),
        "along_at_height_m": round(float(y_red[at] - y_hand[at]), 4),
        "descent_frames": at - top,
        "hand_pace": round(float(pace), 3),
    }


def closed_loop(folder: Path, cfg: WorldConfig, seeds: list, policy_seed: int, probe=False) -> tuple[list, dict]:
    """Every seed's episode, simulate.py's closed loop on TracedWorlds side by side, with the noise stream
    simulate.py gives training seed `policy_seed`'s run: (results, traces)."""
    policy, traces = PlanRecorder(simulate.TrainedPolicy(folder, cfg, seed=policy_seed), probe), {}
    worlds = [TracedWorld(cfg, traces)]
    worlds += [TracedWorld(cfg, traces, worlds[0]) for _ in range(min(len(seeds), simulate.MAX_ENVS) - 1)]
    ensemble = (simulate.ENSEMBLE, simulate.ENSEMBLE_TAU)
    groups = [simulate.LocalWorlds(worlds)]  # in this process: the traces stay here
    results = simulate.run_policy_episodes(groups, policy, seeds, simulate.EXECUTE_STEPS, None, *ensemble)
    for r in results:
        annotate(r, traces[r["seed"]], cfg)
        del r["closings"]
    return results, traces


def annotate(result: dict, trace: dict, cfg: WorldConfig) -> dict:
    """An episode's outcome with what its trace tells: the commitment and the hand's way down (descent)."""
    result["commit"], result["descent"] = commitment(trace, result, cfg), descent(trace, result, cfg)
    return result


def _share(rows, test):
    return None if not rows else round(sum(bool(test(c)) for c in rows) / len(rows), 3)


def describe(rows: list[dict]) -> dict:
    """What the commitments of `rows` looked like: shares and medians."""
    delays = [c["start_delay_s"] for c in rows if c["start_delay_s"] is not None]
    return {
        "n": len(rows),
        "left_before_red_reached_line": _share(rows, lambda c: c["red_to_line_s"] > 0),
        "distractor_within_0.15m_past_line": _share(rows, lambda c: c["distractor_just_past_line"]),
        "nearest_line_is_distractor": _share(rows, lambda c: c["nearest_line"] == "distractor"),
        "nearest_hand_is_distractor": _share(rows, lambda c: c["nearest_hand"] == "distractor"),
        "first_grasp_is_distractor": _share(rows, lambda c: c["first_grasp"] == "distractor"),
        "plan_said_ACT_at_start": _share(rows, lambda c: c["plan_at_start"] == "ACT"),
        "red_to_line_s_median": None if not rows else round(float(np.median([c["red_to_line_s"] for c in rows])), 2),
        "start_delay_s_median": None if not delays else round(float(np.median(delays)), 2),
    }


DESCENT_CLASSES = ("success", "missed: closed too late", "missed: closed too early")


def describe_descent(results: list[dict]) -> dict:
    """What the hand's way down (descent) looked like in `results`: the share that passed a grasp window
    before closing, medians, and the least-squares slope of the along-belt offset at the grasp height on
    the belt speed (s; over the descents within simulate.NEAR_M along the belt, as simulate's slope)."""
    rows = [r for r in results if r.get("descent")]
    if not rows:
        return {"n": 0}
    med = lambda k: round(float(np.median([r["descent"][k] for r in rows])), 3)  # noqa: E731
    offsets = [(r["belt_speed"], r["descent"]["along_at_height_m"]) for r in rows]
    slope = simulate.slope_on_speed([(v, a) for v, a in offsets if abs(a) <= simulate.NEAR_M])
    return {
        "n": len(rows),
        "window_before_closing": _share(rows, lambda r: r["descent"]["window_frames"] > 0),
        "along_at_height_m_median": med("along_at_height_m"),
        "hand_pace_median": med("hand_pace"),
        "descent_frames_median": med("descent_frames"),
        "along_at_height_per_speed_s": None if slope is None else round(slope, 3),
    }


def tally(results: list[dict]) -> dict:
    """Failures, the commitments of the wrong-package episodes beside those of the successes, and the
    hand's way down onto the package (descent) over all first closings and per outcome."""
    failures = {}
    for r in results:
        failures[r["failure"]] = failures.get(r["failure"], 0) + 1
    pick = lambda test: [r["commit"] for r in results if test(r) and r["commit"] is not None]  # noqa: E731
    return {
        "episodes": len(results),
        "successes": sum(r["success"] for r in results),
        "failures": failures,
        "wrong_package": describe(pick(lambda r: r["failure"] == "wrong package")),
        "success": describe(pick(lambda r: r["success"])),
        "descent": {k: describe_descent([r for r in results if r["failure"] == k]) for k in DESCENT_CLASSES}
        | {"all": describe_descent(results)},
    }


def operator_loop(cfg: WorldConfig, seeds: list, operator: str) -> list:
    """The teleoperator on TracedWorlds, one seed after another: each episode's outcome with its descent."""
    traces, results = {}, []
    world = TracedWorld(cfg, traces)
    for seed in seeds:
        results.append(annotate(conveyor.run_expert_episode(world, seed, operator=operator), traces[seed], cfg))
    return results


# ------------------------------------------------------------------------------------------ probes of E
def ridge(X_train, Y_train, X_test, lams: list) -> list:
    """Ridge regression on standardized features (bias unpenalized), every column of Y_train (n, k) at once:
    per weight of `lams`, the predictions for X_test (m, k). The Gram matrix is formed once."""
    mu, sd, y0 = X_train.mean(0), X_train.std(0) + 1e-6, Y_train.mean(0)
    A, B = (X_train - mu) / sd, (X_test - mu) / sd
    G, R = A.T @ A, A.T @ (Y_train - y0)  # (F, F), (F, k)
    return [B @ np.linalg.solve(G + lam * np.eye(len(G)), R) + y0 for lam in lams]


def probe(traces: dict, cfg: WorldConfig) -> dict:
    """Linear read-outs from X_t on the frames the policy saw (even seeds train, odd seeds score; the ridge
    weight chosen per read-out on a held-out quarter of the training episodes): R^2 of a package's belt
    position for the red package and for the white package nearest the line, and accuracy of "past the
    line" for each (the share of the commonest answer beside it)."""
    rows = []  # (seed, features, red y, white y)
    for seed, tr in traces.items():
        for frame, x in tr["probe"]:
            pos = tr["packages"][frame]
            white = 1 + int(np.argmin(np.abs(cfg.actionable_y - pos[1:, 1])))  # the white package nearest the line
            rows.append((seed, x, pos[0, 1], pos[white, 1]))
    seeds = np.array([r[0] for r in rows])
    X = np.stack([r[1] for r in rows]).astype(np.float64)
    y = {"red": np.array([r[2] for r in rows]), "white": np.array([r[3] for r in rows])}
    columns = [(n, w) for n in y for w in ("belt_y_r2", "past_line_accuracy")]  # the read-outs, in T's order
    T = np.stack([y[n] if w == "belt_y_r2" else (y[n] >= cfg.actionable_y).astype(np.float64) for n, w in columns], 1)
    train, test = seeds % 2 == 0, seeds % 2 == 1
    fit, held = train & (seeds % 8 != 6), train & (seeds % 8 == 6)
    lams = [10.0**k for k in range(-1, 5)]
    errs = np.array([((P - T[held]) ** 2).mean(0) for P in ridge(X[fit], T[fit], X[held], lams)])  # (lams, k)
    best = sorted({lams[i] for i in errs.argmin(0)})
    preds = dict(zip(best, ridge(X[train], T[train], X[test], best)))
    out = {"frames_train": int(train.sum()), "frames_test": int(test.sum()), "features": int(X.shape[1])}
    for j, (name, what) in enumerate(columns):
        pred, t = preds[lams[errs[:, j].argmin()]][:, j], T[test, j]
        if what == "belt_y_r2":
            score = 1 - np.mean((pred - t) ** 2) / np.var(t)
        else:
            score = np.mean((pred > 0.5) == (t > 0.5))
            out[f"{name}_past_line_majority"] = round(float(max(t.mean(), 1 - t.mean())), 3)
        out[f"{name}_{what}"] = round(float(score), 3)
    return out


# ------------------------------------------------------------------------------------------ the colour word
WORD_COLOURS = ("red", "green", "yellow", "white")  # the package colours the datasets' instructions name


def with_colour(instruction: str, colour: str) -> str:
    """`instruction` with the package's colour word replaced by `colour` (no package named: unchanged)."""
    for k in WORD_COLOURS:
        instruction = instruction.replace(f"the {k} package", f"the {colour} package")
    return instruction


def word_losses(model, demos, episodes, normalizer, stage) -> dict:
    """Validation L_flow (full windows of `episodes`) with the instructions as recorded and with each colour of
    WORD_COLOURS named instead; trainer.flow_loss_on's fixed tau and noise, so every entry sees the same draws."""
    out = {}
    for colour in ("as_recorded",) + WORD_COLOURS:
        say = (lambda text: text) if colour == "as_recorded" else functools.partial(with_colour, colour=colour)
        ids = trainer.instruction_ids(model.cfg, say)
        windows = data.WindowDataset(
            demos, episodes, normalizer, model.cfg.H, ids, full_only=True, history=model.cfg.history
        )
        told = trainer.Windows(windows, extra=("speed",))  # the boxes' belt speed, as in training's validation
        out[colour] = round(trainer.flow_loss_on(model, told, stage, "cpu"), 5)
    return out


def word_readout(c, folders: dict) -> dict:
    """--words: the base's L_flow per mixture task, each run's on the task, under each colour word."""
    cfg = flags.make_config(pretrain.PretrainConfig, pretrain.PRESETS, c.preset, runs=c.runs, device="cpu")
    if not (trainer.mixture_dataset(cfg) / "meta" / "info.json").is_file():
        make = f"python data.py --mixture --runs {c.runs} --preset {c.preset}"
        raise trainer.StageError(f"no pretraining mixture in {trainer.mixture_dataset(cfg)}: run: {make}")
    base_dir = trainer.base_folder(cfg)
    if not trainer.is_finished(base_dir):
        raise trainer.StageError(f"no finished base in {base_dir}: run: python train_planner.py")
    d = trainer.setup_device("cpu")
    M = pretrain.prepare_mixture(cfg, d)  # its own split and normalizer, as the base was pretrained
    made = trainer.read_json(base_dir / "config.json")["dataset"]["fingerprint"]
    base = pp.PhasePlanModel(trainer.model_config(cfg, M, method="original"))
    base.load_parts(trainer.read_weights(base_dir / "weights.pt"))
    base.eval()
    report = {"mixture_is_the_bases": made == M.fingerprint, "base": {}, "runs": {}}
    for task in sorted({M.demos.episodes[i].task for i in M.split["val"]}):
        episodes = [i for i in M.split["val"] if M.demos.episodes[i].task == task]
        report["base"][task] = {"episodes": len(episodes), **word_losses(base, M.demos, episodes, M.normalizer, 0)}
        print(f"base, {task!r}: {report['base'][task]}", flush=True)
    D = trainer.prepare_data(cfg, d)
    for (m, k), folder in folders.items():
        run = trainer.load_run(folder, "cpu")
        report["runs"][f"{m}/seed{k}"] = word_losses(run.model, D.demos, D.split["val"], run.normalizer, 2)
        print(f"{m} seed {k}, the task: {report['runs'][f'{m}/seed{k}']}", flush=True)
    return report


def main(argv=None) -> dict:
    c = flags.parse_config(DiagnoseConfig, None, argv, __doc__)
    flags.check(c, FLAG_RULES)
    methods = [m for m in c.policy.split(",") if m]
    try:
        training_seeds = [int(k) for k in c.policy_seed.split(",") if k]
    except ValueError:
        raise flags.FlagError(f"--policy-seed must be comma-separated integers, got {c.policy_seed!r}") from None
    root = Path(c.runs) / c.preset
    folders = {(m, k): serve.run_folder(m, Path(c.runs), c.preset, k) for m in methods for k in training_seeds}
    for folder in folders.values():  # every run exists before anything runs
        trainer.load_run(folder, "cpu")
    what = "words" if c.words else ""
    out_path = Path(c.out) if c.out else root / f"diagnose{'_' * bool(what)}{what}.json"
    if c.words:
        return write_report(word_readout(c, folders), out_path)
    cfg = WorldConfig()
    twins = {f"white_as_{k}": recoloured(cfg, k) for k in c.recolour.split(",") if k}  # the same worlds, changed
    twins |= {f"instruction_says_{k}": reworded(cfg, k) for k in c.reword.split(",") if k}
    seeds = [c.seed + i for i in range(c.episodes)]
    report = {"seeds": [seeds[0], seeds[-1]], "recolour": c.recolour, "reword": c.reword, "runs": {}}
    all_results = {m: [] for m in methods}
    for (m, k), folder in folders.items():
        results, traces = closed_loop(folder, cfg, seeds, k, probe=(m, k) == next(iter(folders)))
        if traces[seeds[0]]["probe"]:
            report["probe"] = {"run": str(folder), **probe(traces, cfg)}
            print(f"probe of E on {folder}: {report['probe']}", flush=True)
        all_results[m] += results
        episodes = [
            {"seed": r["seed"], "failure": r["failure"], **(r["commit"] or {}), "descent": r["descent"]}
            for r in results
        ]
        report["runs"][f"{m}/seed{k}"] = {"world": tally(results), "episodes": episodes}
        for name, twin in twins.items():
            report["runs"][f"{m}/seed{k}"][name] = tally(closed_loop(folder, twin, seeds, k)[0])
        tallies = {w: t for w, t in report["runs"][f"{m}/seed{k}"].items() if w != "episodes"}
        print(f"{m} seed {k}: {json.dumps(tallies)}", flush=True)
    report["pooled"] = {m: tally(rs) for m, rs in all_results.items()}
    report["pooled"]["expert"] = tally(operator_loop(cfg, seeds, "human"))  # the human operator model's
    return write_report(report, out_path)


def write_report(report: dict, path: Path) -> dict:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(report, indent=1))
    print(f"wrote {path}")
    return report


if __name__ == "__main__":
    try:
        main()
    except (flags.FlagError, simulate.SimulationError, trainer.StageError, serve.ServeError) as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(1)
