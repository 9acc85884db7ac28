"""Policy execution in the conveyor world (paper Sec. 4.2): replay and closed loop.

The paper checks its trained policy in MuJoCo by replay: the recorded images of a
demonstration with the simulated robot's state. This file does that, and also runs policies
closed loop, where they see the rendered cameras of conveyor.py's world:

  * ``run_policy_episode``   closed loop: chunk of H actions, execute EXECUTE_STEPS of them, observe, repeat
                             (each chunk sampled from noise times serve.NOISE_SCALE)
  * ``run_replay_episode``   recorded images, simulated state; joint tracking error
  * ``TrainedPolicy``        a stage-2 run folder as a policy (images + state in, chunk out)
  * ``follow_gain``          how far the policy's hand goes with the red package when it is moved
  * ``write_video``          head | wrist with the predicted phase plan as a strip
  * ``main``                 the command line: every policy of --policy on the same seeds

Usage:
    python simulate.py                                   # the PhasePlan policy, 5 episodes, a video
    python simulate.py --policy expert,original,phaseplan --episodes 50
    python simulate.py --mode replay --run phaseplan --episodes 10
    python simulate.py --mode follow --policy phaseplan,original --episodes 10   # does the hand follow the package?
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

import data
import serve
import trainer
from conveyor import (
    ACTION_WIDTH,
    FAILURES,
    HOME_TCP,
    HOME_TOL,
    IK,
    OPERATORS,
    PHASES,
    STATE_WIDTH,
    ConveyorWorld,
    SimulationError,
    WorldConfig,
    run_expert_episode,
)

EXPERT = "expert"  # the --policy name of the teleoperator (--operator: human or scripted)
# --ensemble: what of the earlier chunks' predictions each executed frame averages (run_policy_episode)
ENSEMBLES = ("none", "arm", "all", "home")
STARTS = ("replan", "commit")  # --start: how the closed loop executes a chunk that leaves home (run_policy_episode)
ENSEMBLE, ENSEMBLE_TAU = "arm", 4.0  # closed loop: temporal ensembling of the joint targets, weights exp(-age / 4)
#                                    (README "Hidden joints and temporal ensembling together")
EXECUTE_STEPS = 4  # closed loop: actions of each chunk executed before the policy is asked again (README
#                    "success against the execution horizon": more replanning than the paper's whole chunk
#                    helps; replay keeps the whole chunk, the paper's check)


def check_chunk(chunk, frame: int):
    """(chunk as float64 (H, ACTION_WIDTH), None) or (None, the error) for a policy's output."""
    chunk = np.asarray(chunk, dtype=np.float64)
    if chunk.ndim != 2 or chunk.shape[1] != ACTION_WIDTH or not np.all(np.isfinite(chunk)):
        return None, (
            f"policy output at frame {frame} is not a finite (H, {ACTION_WIDTH}) chunk "
            f"(shape {chunk.shape}, {int(np.sum(~np.isfinite(chunk)))} non-finite values)"
        )
    return chunk, None


def leaves_home(ik: IK, chunk: np.ndarray) -> int | None:
    """The first frame of `chunk` (H, d_a) whose joint targets put the gripper out of home
    (farther than HOME_TOL from HOME_TCP), or None: the chunk stays home."""
    for h, q in enumerate(chunk[:, :7]):
        if np.linalg.norm(ik.fk(q)[0] - HOME_TCP) > HOME_TOL:
            return h
    return None


def run_policy_episode(
    world: ConveyorWorld,
    policy,
    seed: int,
    execute_steps: int | None = None,
    frames=None,
    ensemble: str = "none",
    ensemble_tau: float | None = None,
    start: str = "replan",
) -> dict:
    """Closed loop (Sec. 4.2, beyond the paper's replay): the policy sees the rendered cameras
    and the simulated state, predicts a chunk of H actions, and the world executes the first
    `execute_steps` of them (None: all H, as in the paper; the command line's closed loop runs
    EXECUTE_STEPS), then the policy is asked again.

    `ensemble` (ENSEMBLES; temporal ensembling, Zhao et al. 2023, ACT): "all" executes each frame
    as the mean of what every chunk predicted so far for that frame (with 4 of H = 16 executed, up
    to 4 chunks), so a new chunk no longer replaces the commitments of the earlier ones and a start
    that one chunk put a few frames ahead is not put off again by the next; "arm" averages the
    joint targets only and takes the hand command from the newest chunk; "none" executes the
    newest chunk as it is; "home" averages everything while the arm is at home (its joint state
    within HOME_TOL of the home pose: where a start is put off) and executes the newest chunk
    once it has left. `ensemble_tau` (frames) weights each chunk's prediction by
    exp(-age / tau), its age the frames since the chunk's observation (None: the plain mean).

    `start` (STARTS): "replan" asks again after `execute_steps` at home as everywhere; "commit"
    executes a chunk sampled at home that leaves home (leaves_home: frame s) through frame
    s + execute_steps - 1 before asking again, so a start one chunk plans a few frames ahead is
    carried out rather than re-sampled (README "committing to the start").

    `policy.predict(obs) -> (chunk (H, 8) joint targets + hand, plan (H,) phase ids or None)`.
    The episode ends when the task is done (ConveyorWorld.task_done: the red package in the
    basket and the arm home, the one success rule), when the red package is lost (off the belt's end or on the floor),
    after `world.cfg.max_frames` frames, or when the policy outputs a non-finite action (a
    failure with a message, not an exception)."""
    if execute_steps is not None and execute_steps < 1:
        raise SimulationError(f"execute_steps must be >= 1, got {execute_steps}")
    if ensemble not in ENSEMBLES:
        raise SimulationError(f"ensemble must be one of {ENSEMBLES}, got {ensemble!r}")
    if start not in STARTS:
        raise SimulationError(f"start must be one of {STARTS}, got {start!r}")
    obs = world.reset(seed)
    if hasattr(policy, "reset"):
        policy.reset()
    error = None
    chunks = []  # (first frame, chunk) of the chunks that still predict a frame to come (ensemble)
    ik = IK(world.model) if start == "commit" else None
    while world.frame < world.cfg.max_frames:
        chunk, plan = policy.predict(obs)
        chunk, error = check_chunk(chunk, world.frame)
        if error:
            break
        t = world.frame
        if ensemble != "none":
            chunks = [(s, c) for s, c in chunks if s + len(c) > t] + [(t, chunk)]
        k = len(chunk) if execute_steps is None else min(execute_steps, len(chunk))
        if ik is not None and world.arm_home():
            leave = leaves_home(ik, chunk)
            if leave is not None:  # a start this chunk plans is executed, not re-sampled away
                k = max(k, min(len(chunk), leave + k))
        for h in range(k):
            if frames is not None:
                frames.append((obs["head"], obs["wrist"], plan, h))
            f = t + h
            action = chunk[h]
            if ensemble != "none" and (ensemble != "home" or world.arm_home()):
                live = [(f - s, c[f - s]) for s, c in chunks if f - s < len(c)]  # (age, prediction for f)
                w = [1.0 if ensemble_tau is None else np.exp(-age / ensemble_tau) for age, _ in live]
                mean = np.average([a for _, a in live], axis=0, weights=w)  # (d_a,)
                action = np.append(mean[:-1], chunk[h, -1]) if ensemble == "arm" else mean
            obs = world.step(action)
            if world.frame >= world.cfg.max_frames:
                break
        if world.task_done() or world.red_lost():
            break
    out = world.outcome()
    out.update(seed=seed, belt_speed=world.episode.belt_speed, error=error)
    if error:
        out["success"], out["failure"] = False, "policy error"
    return out


def run_replay_episode(
    world: ConveyorWorld,
    policy,
    seed: int,
    head: np.ndarray,
    wrist: np.ndarray,
    demo_state: np.ndarray,
    execute_steps: int | None = None,
) -> dict:
    """The paper's MuJoCo check (Sec. 4.2): the policy sees the *recorded* head and wrist images
    of a demonstration (head, wrist: (T, S, S, 3)) with the *simulated* robot's joint and hand
    state, predicts a chunk, the simulated robot executes it, and so on to the recording's end.
    Returns the joint tracking error against the demonstration's state (rad) and the phase
    plan over time (the plan's entry for each executed frame)."""
    if execute_steps is not None and execute_steps < 1:
        raise SimulationError(f"execute_steps must be >= 1, got {execute_steps}")
    obs = world.reset(seed)
    if hasattr(policy, "reset"):
        policy.reset()
    T = len(demo_state)
    q_sim = np.zeros((T, ACTION_WIDTH), np.float32)
    plan_at = np.full(T, -1, np.int64)
    t, error = 0, None
    while t < T:
        chunk, plan = policy.predict(
            {"head": head[t], "wrist": wrist[t], "state": obs["state"], "instruction": obs["instruction"]}
        )
        chunk, error = check_chunk(chunk, t)
        if error:
            break
        k = len(chunk) if execute_steps is None else min(execute_steps, len(chunk))
        for h in range(min(k, T - t)):
            q_sim[t] = obs["state"]
            if plan is not None:
                plan_at[t] = int(plan[h])
            obs = world.step(chunk[h])
            t += 1
    done = t
    err = np.abs(q_sim[:done, :7] - demo_state[:done, :7])  # (T, 7) radians
    return {
        "seed": seed,
        "frames": int(done),
        "error": error,
        "tracking_mae_rad": float(err.mean()) if done else float("nan"),
        "tracking_max_rad": float(err.max()) if done else float("nan"),
        "hand_state_mae": float(np.abs(q_sim[:done, 7] - demo_state[:done, 7]).mean()) if done else float("nan"),
        "plan": plan_at.tolist(),
        "sim_state": q_sim[:done].tolist(),
    }


LATE_START_S = 2.0  # s: leaving home later than this after the red package's cue (or never) is a late start
SPEED_BINS = 3  # the belt-speed range is cut into this many equal parts for the breakdown


def by_belt_speed(results: list[dict], speeds=WorldConfig.belt_speed) -> list[dict]:
    """Success and the timing misses per equal part of the belt-speed range: a policy that times
    its closing for one belt speed closes too early on slower belts and too late on faster ones
    (the belt's speed is not in a single observation o_t)."""
    edges = np.linspace(speeds[0], speeds[1], SPEED_BINS + 1)
    part = np.searchsorted(edges[1:-1], [r["belt_speed"] for r in results], side="right")  # the range's top: last
    rows = []
    for i, (lo, hi) in enumerate(zip(edges[:-1], edges[1:])):
        inside = [r for r, k in zip(results, part) if k == i]
        rows.append(
            {
                "belt_speed_m_s": [round(float(lo), 4), round(float(hi), 4)],
                "episodes": len(inside),
                "successes": sum(bool(r["success"]) for r in inside),
                "closed_too_early": sum(r.get("failure") == "missed: closed too early" for r in inside),
                "closed_too_late": sum(r.get("failure") == "missed: closed too late" for r in inside),
                "mean_offset_along_m": _mean([along for r in inside if (along := offset_along(r)) is not None]),
            }
        )
    return rows


NEAR_M = 0.10  # m: a first closing this close to the red package along the belt was an attempt at it


def offset_along(result: dict) -> float | None:
    """Where the red package was along the belt at the episode's first closing, in the hand frame
    (m, + downstream: the hand closed behind it), if that closing was an attempt at it (within
    NEAR_M; not a late chase, not a wrong package); else None."""
    if not result.get("closings"):
        return None
    along = float(result["closings"][0]["hand_offset_m"][0])
    return along if abs(along) <= NEAR_M else None


def along_per_speed(results: list[dict]) -> float | None:
    """The least-squares slope (s) of offset_along against the episode's belt speed: how far a
    hand that moves as for one belt speed ends up from the package per m/s of speed it does not
    know (the operator, who reads the speed: about 0.1 s)."""
    pairs = [(r["belt_speed"], a) for r in results if (a := offset_along(r)) is not None]
    if len(pairs) < 3 or np.ptp([v for v, _ in pairs]) == 0:
        return None
    return float(np.polyfit(*np.array(pairs).T, 1)[0])


def _mean(values: list) -> float | None:
    return float(np.mean(values)) if values else None


def summarize(results: list[dict]) -> dict:
    ok = [r for r in results if r["success"]]
    grasp = [r["time_to_first_grasp_s"] for r in results if r["time_to_first_grasp_s"] is not None]
    # from the red package's cue to the arm leaving home (the operator: 0-1.2 s); later, or never, is a late start
    delays = [r["start_delay_s"] for r in results if r.get("start_delay_s") is not None]
    never = sum(r.get("cue_frame") is not None and r.get("start_frame") is None for r in results)
    return {
        "episodes": len(results),
        "success_rate": len(ok) / max(len(results), 1),
        "wrong_picks": sum(r["wrong_picks"] for r in results),
        "drops": sum(r["drops"] for r in results),
        "mean_cycle_time_s": float(np.mean([r["cycle_time_s"] for r in ok])) if ok else None,
        "mean_time_to_first_grasp_s": float(np.mean(grasp)) if grasp else None,
        "failures": {f: n for f in FAILURES[1:] if (n := sum(r.get("failure") == f for r in results))},
        "median_start_delay_s": float(np.median(delays)) if delays else None,
        "late_starts": sum(d > LATE_START_S for d in delays) + never,
        "by_belt_speed": by_belt_speed(results),
        "offset_along_per_speed_s": along_per_speed(results),
    }


PHASE_COLORS = ((150, 150, 150), (240, 150, 40), (60, 190, 80), (70, 130, 230))  # per phase id


def write_video(path: Path, frames: list, fps: float, scale: int = 4):
    """MP4 of head | wrist side by side (upscaled), a text line on top, and, where a frame
    carries a phase plan, the predicted plan as a strip of H coloured cells below (the cell of
    the action being executed outlined). `frames`: dicts with head, wrist, text and optionally
    plan (H phase ids) and h (position being executed)."""
    import av
    from PIL import Image, ImageDraw

    path.parent.mkdir(parents=True, exist_ok=True)
    S = frames[0]["head"].shape[0] * scale
    top, strip = 24, 22
    with av.open(str(path), "w") as container:
        stream = container.add_stream("libx264", rate=int(fps))
        stream.width, stream.height, stream.pix_fmt = 2 * S, top + S + strip, "yuv420p"
        for f in frames:
            canvas = np.zeros((top + S + strip, 2 * S, 3), np.uint8)
            canvas[top : top + S, :S] = f["head"].repeat(scale, 0).repeat(scale, 1)
            canvas[top : top + S, S:] = f["wrist"].repeat(scale, 0).repeat(scale, 1)
            img = Image.fromarray(canvas)
            draw = ImageDraw.Draw(img)
            draw.text((6, 5), f["text"], fill=(255, 255, 255))
            plan = f.get("plan")
            if plan is not None:
                w = 2 * S / len(plan)
                for j, z in enumerate(plan):
                    box = (j * w + 1, top + S + 3, (j + 1) * w - 1, top + S + strip - 3)
                    outline = (255, 255, 255) if j == f.get("h") else None
                    draw.rectangle(box, fill=PHASE_COLORS[int(z) % len(PHASE_COLORS)], outline=outline, width=2)
            for packet in stream.encode(av.VideoFrame.from_ndarray(np.asarray(img), format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


class TrainedPolicy:
    """A stage-2 run folder (<runs>/<preset>/actions/<method>/seed<k>, from train_actions.py) as
    a policy for this world: images and state in, an unnormalized (H, d_a) chunk and the
    planner's phase plan out, from one pass of E and the planner per chunk (10 Euler steps).
    The same code answers over the socket (serve.ServedPolicy), so in process and served the
    policy is one and the same."""

    def __init__(
        self, folder: Path, world_cfg: WorldConfig, seed: int = 0, device: str = "cpu", noise_scale=serve.NOISE_SCALE
    ):
        try:
            run = trainer.load_run(folder, device)
        except trainer.StageError as err:
            raise SimulationError(str(err)) from None
        self.cfg, self.method, self.folder, self.record = run.model.cfg, run.method, run.folder, run.record
        if self.method.needs_ground_truth:
            raise SimulationError(
                f"{folder}: {self.method.title} reads ground-truth future phases and cannot drive the robot"
            )
        for name, ours, theirs, fix in (
            ("camera size", world_cfg.image_size, self.cfg.image_size, f"set --image-size {self.cfg.image_size} or "),
            ("action width", ACTION_WIDTH, self.cfg.d_a, ""),
            ("state width", STATE_WIDTH, self.cfg.d_s, ""),
        ):
            if ours != theirs:
                raise SimulationError(
                    f"{folder} was trained for {name} {theirs}, this world has {name} {ours} "
                    f"({fix}use a run of this world)"
                )
        self.served = serve.ServedPolicy(run, seed, device, noise_scale)  # noise on the CPU: any device, same stream
        self.metadata = self.served.metadata  # as a served policy's: noise_scale, noise_seed, ...
        self.name, self.H = f"{self.cfg.method}/{Path(folder).name}", self.cfg.H
        self.reset()

    def reset(self):
        self.generator = self.served.new_generator()  # the same noise every episode

    def predict(self, obs):
        reply = self.served.infer(serve.to_request(obs), self.generator)
        return reply["actions"], reply.get("phase_plan")  # (H, d_a) unnormalized, (H,) or None


FOLLOW_SHIFT = 0.03  # --mode follow: how far (m) the red package is moved, each way, along and across the belt


class _Probed:
    """`policy` as run_policy_episode drives it, with follow_gain's probe before every chunk it samples
    on the way to the first closing (the arm off home, the hand open, the red package past its cue)."""

    def __init__(self, world: ConveyorWorld, policy, execute_steps: int):
        self.world, self.policy, self.k, self.ik, self.probes = world, policy, execute_steps, IK(world.model), []

    def reset(self):
        self.policy.reset()

    def predict(self, obs):
        w, g = self.world, self.policy.generator
        noise = g.get_state()
        if not w.events["closings"] and not w.arm_home() and w.held < 0 and w.package_pos(0)[1] >= w.cfg.actionable_y:
            gain = {}
            for name, axis in (("across", 0), ("along", 1)):  # world x: across the belt; y: along it
                hands = []
                for sign in (-1.0, 1.0):
                    g.set_state(noise)
                    chunk, _ = self.policy.predict(w.observe_moved(0, sign * FOLLOW_SHIFT * np.eye(3)[axis]))
                    hands.append(self.ik.fk(np.asarray(chunk, np.float64)[self.k - 1, :7])[0][axis])
                gain[name] = float((hands[1] - hands[0]) / (2 * FOLLOW_SHIFT))
            self.probes.append({"frame": w.frame, **gain})
            g.set_state(noise)
        return self.policy.predict(obs)


def follow_gain(world: ConveyorWorld, policy, seed: int, execute_steps: int = EXECUTE_STEPS) -> list[dict]:
    """How far a policy's hand goes with the red package: closed loop on episode `seed`
    (run_policy_episode); every chunk sampled before the first hand closing with the arm off home, the
    hand open and the red package past its cue is sampled again, from the same noise, with the package
    moved FOLLOW_SHIFT each way along and across the belt, and the commanded gripper position at the
    chunk's last executed frame (forward kinematics of its joint targets) compared: d(hand) / d(package)
    per axis. A hand that servos to the package reads about 1 (the operators track it); one that ignores
    where the package is reads 0. Returns one {"frame", "along", "across"} per probe. `policy` is a
    TrainedPolicy (its noise stream is rewound for each of the three samples)."""
    probed = _Probed(world, policy, execute_steps)
    run_policy_episode(world, probed, seed, execute_steps)
    return probed.probes


def check_execute_steps(execute_steps, policies):
    """--execute-steps must lie in 1..H of every policy (None: all H)."""
    for policy in policies:
        H = policy.H
        if execute_steps is not None and not 1 <= execute_steps <= H:
            raise SimulationError(
                f"--execute-steps must be between 1 and the policy's chunk length H = {H}, "
                f"got {execute_steps} ({policy.name})"
            )


def closed_loop_horizon(execute_steps, policy) -> int:
    """Actions executed per chunk in closed loop: --execute-steps, else EXECUTE_STEPS (at most H)."""
    return execute_steps if execute_steps is not None else min(EXECUTE_STEPS, policy.H)


def noise_scale(args) -> float:
    """--noise-scale, else the closed loop's serve.NOISE_SCALE and replay's 1 (the paper's sampler)."""
    if args.noise_scale is not None:
        return args.noise_scale
    return 1.0 if args.mode == "replay" else serve.NOISE_SCALE


def make_policy(name: str, args, cfg: WorldConfig):
    """--policy entry -> None (the teleoperator), a served policy (ws://host:port, serve.py) or a run."""
    if name == EXPERT:
        return None
    if name.startswith(("ws://", "wss://")):
        try:
            policy = serve.WebsocketPolicy(name)
        except serve.ServeError as err:
            raise SimulationError(str(err)) from None
        theirs = policy.metadata.get("noise_scale")
        if args.noise_scale is not None and theirs is not None and float(theirs) != args.noise_scale:
            raise SimulationError(
                f"--noise-scale {args.noise_scale:g}: the server at {name} samples with noise scale {theirs:g} "
                f"(set it with serve.py --noise-scale)"
            )
        return policy
    return TrainedPolicy(
        serve.run_folder(name, args.runs, args.folder, args.policy_seed),
        cfg,
        seed=args.policy_seed,
        device=args.device,
        noise_scale=noise_scale(args),
    )


def _print_table(summaries: dict):
    """One column per policy."""
    rows = [
        ("episodes", lambda s: str(s["episodes"])),
        ("success rate", lambda s: f"{100 * s['success_rate']:.1f}%"),
        ("wrong picks", lambda s: str(s["wrong_picks"])),
        ("drops", lambda s: str(s["drops"])),
        ("mean cycle time (s)", lambda s: _fmt(s["mean_cycle_time_s"])),
        ("mean time to first grasp (s)", lambda s: _fmt(s["mean_time_to_first_grasp_s"])),
        ("median start after the red package's cue (s)", lambda s: _fmt(s.get("median_start_delay_s"))),
        (f"late starts (> {LATE_START_S:g} s after the cue, or never)", lambda s: str(s.get("late_starts", "-"))),
    ]
    if any("policy_errors" in s for s in summaries.values()):
        rows.append(("episodes ended by a policy error", lambda s: str(s.get("policy_errors", "-"))))
    seen = [f for f in FAILURES[1:] if any(f in s["failures"] for s in summaries.values())]  # the taxonomy
    rows += [(f"failure: {f}", lambda s, f=f: str(s["failures"].get(f, 0))) for f in seen]
    for i, (lo, hi) in enumerate(s["belt_speed_m_s"] for s in next(iter(summaries.values()))["by_belt_speed"]):
        rows.append(
            (
                f"belt {lo:.3f}-{hi:.3f} m/s: success / early / late",
                lambda s, i=i: "{successes}/{episodes} / {closed_too_early} / {closed_too_late}".format(
                    **s["by_belt_speed"][i]
                ),
            )
        )
    rows.append(
        (
            "first closing: package along the hand per belt speed (s)",
            lambda s: _fmt(s.get("offset_along_per_speed_s")),
        )
    )
    width = max(len(r[0]) for r in rows)
    cols = [max(len(n), 8) for n in summaries]
    print("-" * (width + 2 + sum(c + 2 for c in cols)))
    print(f"{'policy':<{width}}  " + "  ".join(f"{n:>{c}}" for n, c in zip(summaries, cols)))
    for label, fn in rows:
        print(f"{label:<{width}}  " + "  ".join(f"{fn(s):>{c}}" for s, c in zip(summaries.values(), cols)))
    print("-" * (width + 2 + sum(c + 2 for c in cols)))


def _fmt(x):
    return "-" if x is None else f"{x:.2f}"


def _closed_loop(args, cfg: WorldConfig) -> dict:
    """Every policy of --policy on the same seeds; one table; one video of the first policy."""
    world = ConveyorWorld(cfg)
    names = [n for n in args.policy.split(",") if n]
    policies = {n: make_policy(n, args, cfg) for n in names}
    check_execute_steps(args.execute_steps, [p for p in policies.values() if p is not None])
    horizon = {n: closed_loop_horizon(args.execute_steps, p) for n, p in policies.items() if p is not None}
    video = args.video if args.video is not None else args.out / f"rollout_{Path(names[0]).name}.mp4"
    frames, results = [], {}
    for n, policy in policies.items():
        results[n] = []
        for i in range(args.episodes):
            seed = args.seed + i
            grab = [] if n == names[0] and args.video != Path("none") else None
            if policy is None:
                r = run_expert_episode(world, seed, frames=grab, operator=args.operator)
                grab = [{"head": h, "wrist": w, "text": ph} for h, w, ph in (grab or [])]
            else:
                r = run_policy_episode(
                    world,
                    policy,
                    seed,
                    horizon[n],
                    frames=grab,
                    ensemble=args.ensemble,
                    ensemble_tau=args.ensemble_tau,
                    start=args.start,
                )
                grab = [
                    {"head": h, "wrist": w, "plan": plan, "h": k, "text": "" if plan is None else PHASES[int(plan[k])]}
                    for h, w, plan, k in (grab or [])
                ]
            tag = "success" if r["success"] else "failure"
            frames += [dict(f, text=f"{n} seed {seed}  {f['text']}  [{tag}]") for f in grab]
            results[n].append(r)
            note = f"  error: {r['error']}" if r.get("error") else ""
            print(
                f"{n:<12} episode {i:3d}  seed {seed:6d}  success={int(r['success'])}  wrong_picks={r['wrong_picks']}  "
                f"drops={r['drops']}  frames={r['frames']:3d}  grasp={_fmt(r['time_to_first_grasp_s'])}s{note}",
                flush=True,
            )
    summaries = {}
    for n, rs in results.items():
        summaries[n] = summarize(rs)
        if policies[n] is not None:
            summaries[n]["policy_errors"] = sum(1 for r in rs if r.get("error"))
    _print_table(summaries)
    if frames:
        write_video(video, frames, cfg.control_hz)
        print(f"wrote {video}")
    return {
        "mode": "closed_loop",
        "policies": names,
        "execute_steps": horizon,  # per learned policy: actions executed per chunk
        "ensemble": args.ensemble,
        "ensemble_tau": args.ensemble_tau,
        "start": args.start,
        "noise_scale": {n: p.metadata.get("noise_scale") for n, p in policies.items() if p is not None},
        "summary": summaries,
        "episodes": results,
    }


def _replay(args, cfg: WorldConfig) -> dict:
    """Validation episodes of the run's dataset: recorded images, simulated state (Sec. 4.2)."""
    folder = serve.run_folder(args.run, args.runs, args.folder, args.policy_seed)
    record = trainer.read_json(Path(folder) / "config.json") if (Path(folder) / "config.json").is_file() else {}
    # the policy sees the dataset's images (resized as in training), so the world renders at any size
    cfg = dataclasses.replace(cfg, image_size=record.get("model", {}).get("image_size", cfg.image_size))
    policy = TrainedPolicy(folder, cfg, seed=args.policy_seed, device=args.device, noise_scale=noise_scale(args))
    check_execute_steps(args.execute_steps, [policy])
    root = Path(args.data) if args.data else Path(policy.record["dataset"]["root"])
    split = trainer.read_json(trainer.run_root_of(folder) / "split.json")
    saved = policy.record["dataset"].get("keys")  # the run's dataset mapping
    keys = data.DataKeys.from_json(saved) if saved else data.DataKeys()
    demos = data.load_demonstrations(root, keys=keys)
    seeds = {i: m["seed"] for i, m in data.read_episode_meta(root).items()}  # world seed per episode, where recorded
    world, results = ConveyorWorld(cfg), []
    for i in split["val"][: args.episodes]:
        ep = demos.episodes[i]
        r = run_replay_episode(
            world,
            policy,
            seeds.get(ep.episode_index, ep.episode_index),
            ep.images[keys.image_keys[0]],
            ep.images[keys.image_keys[1]],
            ep.state,
            args.execute_steps,
        )
        plan, lab = np.asarray(r["plan"][: r["frames"]]), demos.labels[i][: r["frames"]]
        r["plan_accuracy"] = float((plan == lab).mean()) if plan.min() >= 0 else None
        r["episode_index"] = ep.episode_index
        results.append(r)
        acc = "-" if r["plan_accuracy"] is None else f"{100 * r['plan_accuracy']:.1f}%"
        print(
            f"episode {ep.episode_index:4d}  frames {r['frames']:3d}  "
            f"joint tracking MAE {r['tracking_mae_rad']:.4f} rad  "
            f"(max {r['tracking_max_rad']:.3f})  executed-plan phase accuracy {acc}",
            flush=True,
        )
    summary = {
        "episodes": len(results),
        "tracking_mae_rad": float(np.mean([r["tracking_mae_rad"] for r in results])) if results else None,
        "plan_accuracy": (
            float(np.mean([r["plan_accuracy"] for r in results]))
            if results and all(r["plan_accuracy"] is not None for r in results)
            else None
        ),
    }
    print(
        f"replay {policy.name}: {summary['episodes']} validation episodes, mean joint tracking MAE "
        f"{_fmt(summary['tracking_mae_rad'])} rad, executed-plan accuracy {_fmt(summary['plan_accuracy'])}"
    )
    return {
        "mode": "replay",
        "run": str(folder),
        "noise_scale": policy.metadata["noise_scale"],
        "summary": summary,
        "episodes": [{k: v for k, v in r.items() if k != "sim_state"} for r in results],
    }


def _follow(args, cfg: WorldConfig) -> dict:
    """--mode follow: follow_gain for every policy of --policy on the same seeds; one line each."""
    world = ConveyorWorld(cfg)
    out = {}
    for name in [n for n in args.policy.split(",") if n]:
        policy = make_policy(name, args, cfg)
        if not isinstance(policy, TrainedPolicy):
            raise SimulationError(f"--mode follow probes a run's policy (it rewinds the noise), not {name}")
        check_execute_steps(args.execute_steps, [policy])
        k = closed_loop_horizon(args.execute_steps, policy)
        probes = [p for i in range(args.episodes) for p in follow_gain(world, policy, args.seed + i, k)]
        mean = {axis: _mean([p[axis] for p in probes]) for axis in ("along", "across")}
        out[name] = {"execute_steps": k, "probes": len(probes), **{f"mean_{a}": m for a, m in mean.items()}}
        print(
            f"{name}: the hand {k} frames on per metre the red package is moved: along the belt "
            f"{_fmt(mean['along'])}, across it {_fmt(mean['across'])} ({len(probes)} chunks, {args.episodes} episodes)"
        )
    return {"mode": "follow", "shift_m": FOLLOW_SHIFT, "noise_scale": noise_scale(args), "summary": out}


MODES = {  # --mode: what runs, and the file it writes under --out
    "closed_loop": (_closed_loop, "summary.json"),
    "replay": (_replay, "replay.json"),
    "follow": (_follow, "follow.json"),
}


def main(argv=None):
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument(
        "--mode",
        choices=list(MODES),
        default="closed_loop",
        help="closed_loop: the policy sees the rendered cameras; replay: recorded validation images; follow: "
        "closed loop to the first closing, each chunk sampled again with the red package moved (follow_gain)",
    )
    p.add_argument(
        "--policy",
        default="phaseplan",
        help="comma-separated: expert (the teleoperator), a method name (<runs>/<preset>/actions/<name>/"
        "seed<policy-seed>), a run folder, or a served policy ws://host:port (serve.py)",
    )
    p.add_argument("--run", default="phaseplan", help="replay mode: the policy to replay (method name or folder)")
    p.add_argument(
        "--data",
        default="",
        help="replay mode: the LeRobot dataset (default: the one the run was trained on, "
        "read with its recorded feature mapping)",
    )
    p.add_argument("--preset", default="default")
    p.add_argument(
        "--operator",
        choices=OPERATORS,
        default="human",
        help="the expert's operator, and whose data the runs were trained on (scripted: <runs>/<preset>-scripted)",
    )
    p.add_argument("--runs", type=Path, default=Path("runs"))
    p.add_argument("--policy-seed", type=int, default=0, help="training seed of the run to load; also its noise seed")
    p.add_argument("--episodes", type=int, default=5)
    p.add_argument(
        "--seed",
        type=int,
        default=100_000,
        help="episode i uses world seed seed + i (the datasets use seeds from 0: these are disjoint)",
    )
    p.add_argument(
        "--execute-steps",
        type=int,
        default=None,
        help=f"actions executed per predicted chunk (default: closed loop {EXECUTE_STEPS}, replay all H, the paper's)",
    )
    p.add_argument(
        "--ensemble",
        choices=ENSEMBLES,
        default=None,
        help="closed loop, temporal ensembling: each frame executes the mean of every chunk's prediction for it "
        "(all), of the joint targets only, the hand from the newest chunk (arm), the mean while the arm is at home "
        f"and the newest chunk after (home), or the newest chunk (none); default {ENSEMBLE} (replay: none)",
    )
    p.add_argument(
        "--ensemble-tau",
        type=float,
        default=ENSEMBLE_TAU,
        help="temporal ensembling: weight each chunk's prediction by exp(-age / tau), age in frames "
        f"(default {ENSEMBLE_TAU:g}; inf: equal weights)",
    )
    p.add_argument(
        "--start",
        choices=STARTS,
        default="replan",
        help="closed loop, at home: replan after --execute-steps as elsewhere (replan), or execute a chunk that "
        "leaves home through its start and --execute-steps - 1 frames more (commit)",
    )
    p.add_argument(
        "--noise-scale",
        type=float,
        default=None,
        help=f"each chunk's flow starts from N(0, I) noise times this (default: closed loop {serve.NOISE_SCALE}, "
        "replay 1, the paper's sampler; 0: deterministic; a served policy uses serve.py's)",
    )
    p.add_argument("--video", type=Path, default=None, help="MP4 of the first policy's episodes ('none': no video)")
    p.add_argument("--out", type=Path, default=None, help="folder for summary.json (default <runs>/<preset>/simulate)")
    p.add_argument("--image-size", type=int, default=WorldConfig.image_size)
    p.add_argument("--device", default="cpu")
    args = p.parse_args(argv)
    args.folder = data.preset_folder("", args.preset, args.operator).name  # the runs' folder under --runs
    args.out = args.out or args.runs / args.folder / "simulate"
    if args.episodes < 1:
        raise SimulationError(f"--episodes must be >= 1, got {args.episodes}")
    if args.image_size < 16 or args.image_size % 16:
        raise SimulationError(f"--image-size must be a multiple of 16, got {args.image_size}")
    if not args.ensemble_tau > 0:  # nan fails too
        raise SimulationError(
            f"--ensemble-tau must be a number of frames > 0 (inf: equal weights), got {args.ensemble_tau}"
        )
    if args.ensemble not in (None, "none") and args.mode != "closed_loop":
        raise SimulationError(f"--ensemble is for the closed loop, not --mode {args.mode}")
    if args.ensemble is None:
        args.ensemble = ENSEMBLE if args.mode == "closed_loop" else "none"
    args.ensemble_tau = None if np.isinf(args.ensemble_tau) else args.ensemble_tau  # None: the plain mean
    if args.start != "replan" and args.mode != "closed_loop":
        raise SimulationError(f"--start is for the closed loop, not --mode {args.mode}")
    if args.noise_scale is not None:
        try:
            serve.check_noise_scale(args.noise_scale)
        except serve.ServeError as err:
            raise SimulationError(str(err)) from None

    cfg = WorldConfig(image_size=args.image_size)
    t0 = time.time()
    run, name = MODES[args.mode]
    payload = run(args, cfg)
    payload.update(world=dataclasses.asdict(cfg), seed=args.seed, wall_time_s=time.time() - t0)
    args.out.mkdir(parents=True, exist_ok=True)
    out = args.out / name
    out.write_text(json.dumps(payload, indent=2, default=float))
    print(f"wrote {out}")
    return payload


if __name__ == "__main__":
    try:
        main()
    except (SimulationError, trainer.StageError, data.DatasetError) as err:
        sys.exit(f"error: {err}")
