"""Policy execution in the conveyor world (paper Sec. 4.2): replay, as the paper checks its
policy (recorded images, simulated state), and closed loop (the rendered cameras of conveyor.py):

  * ``run_policy_episode``   closed loop: a chunk of H actions, execute EXECUTE_STEPS of them, observe, repeat
  * ``run_policy_episodes``  the same episodes on N worlds side by side, one batched policy call per step
  * ``run_replay_episode``   recorded images, simulated state; joint tracking error
  * ``TrainedPolicy``        a stage-2 run folder as a policy (images + state in, chunk out)
  * ``write_video``          head | wrist with the predicted phase plan as a strip

Usage:
    python simulate.py                                   # the PhasePlan policy, 5 episodes, a video
    python simulate.py --policy expert,original,phaseplan --episodes 50      # 50 worlds, one batched call a step
    python simulate.py --policy phaseplan --episodes 50 --num-envs 1         # one episode after another
    python simulate.py --policy phaseplan --episodes 150 --world-processes 0 # every world in this process
    python simulate.py --mode replay --run phaseplan --episodes 10
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

import conveyor
import data
import flags
import serve
import trainer
from conveyor import ACTION_WIDTH, STATE_WIDTH, ConveyorWorld, SimulationError, WorldConfig
from flags import FlagError, opt

EXPERT = "expert"  # the --policy name of the teleoperator (--operator: human or scripted)
ENSEMBLES = ("none", "arm")  # --ensemble: each chunk as predicted, or its joint targets averaged (run_policy_episode)
ENSEMBLE, ENSEMBLE_TAU = "arm", 2.0  # closed loop: temporal ensembling of the joint targets, weights exp(-age / 2)
# Closed loop: actions of each chunk executed before the policy is asked again (fewer than the paper's whole
# chunk, so the policy sees the belt move more often); replay executes whole chunks, the paper's check.
EXECUTE_STEPS = 4
MAX_ENVS = 64  # --num-envs' default: one world per episode, at most this many (memory: a model and its data per world)


@dataclass
class SimulateConfig(serve.PolicyFlags):
    """simulate.py's flags: which policies run, on which world seeds, and how each chunk is executed.
    The run folders, the noise scale and the device are serve.PolicyFlags', shared with serve.py."""

    mode: str = opt("closed_loop", "closed_loop: rendered cameras; replay: recorded images", ("closed_loop", "replay"))
    policy: str = opt("phaseplan", "comma-separated: expert, a method name, a run folder, or ws://host:port (serve.py)")
    run: str = opt("phaseplan", "replay mode: the policy to replay (method name or folder)")
    data: str = opt("", "replay mode: the LeRobot dataset ('' = the run's own, with its recorded mapping)")
    operator: str = opt("human", "the expert's operator, and whose data the runs learned from", conveyor.OPERATORS)
    policy_seed: int = opt(0, "training seed of the run to load; also its noise seed (mixed with each world seed)")
    episodes: int = opt(5, "episodes per policy")
    num_envs: int | None = opt(
        None,
        f"worlds stepped side by side, one batched policy call per step (default: one per episode, at most "
        f"{MAX_ENVS}, to bound memory; 1: one episode after another). The expert and ws:// policies run one at a time",
        type=int,
    )
    world_processes: int | None = opt(
        None,
        "processes of their own that step the --num-envs worlds while this one runs the policy (0: this process; "
        "default: one per core this process may use, 0 on one core)",
        type=int,
    )
    seed: int = opt(100_000, "episode i uses world seed seed + i (the datasets use seeds from 0: these are disjoint)")
    execute_steps: int | None = opt(None, f"actions run per chunk (closed loop {EXECUTE_STEPS}, replay H)", type=int)
    ensemble: str = opt(ENSEMBLE, "joint targets: averaged over the chunks (arm), the newest chunk's (none)", ENSEMBLES)
    ensemble_tau: float = opt(ENSEMBLE_TAU, "arm: a chunk's prediction weighs exp(-age / tau) (inf: equal)")
    video: str = opt("", "MP4 of the first policy's episodes ('' = <out>/rollout_<policy>.mp4; none: no video)")
    out: str = opt("", "folder for summary.json or replay.json ('' = <runs>/<preset>/simulate)")
    image_size: int = opt(WorldConfig.image_size, "camera side in pixels (a multiple of 16, the run's image size)")

    @property
    def folder(self) -> str:
        """The runs' folder under --runs: <preset>, or <preset>-scripted on the scripted operator's data."""
        return data.preset_folder("", self.preset, self.operator).name

    @property
    def out_dir(self) -> Path:
        """Where summary.json or replay.json is written."""
        return Path(self.out) if self.out else Path(self.runs) / self.folder / "simulate"


FLAG_RULES = {  # field -> (test, what it must be), besides serve.POLICY_RULES; checked before anything runs
    "seed": serve.SEED_RULE,
    "policy_seed": serve.SEED_RULE,
    "episodes": (lambda v: v >= 1, ">= 1"),
    "num_envs": (lambda v: v is None or v >= 1, ">= 1"),
    "world_processes": (lambda v: v is None or v >= 0, ">= 0"),
    "ensemble_tau": (lambda v: v > 0, "a number of frames > 0 (inf: equal weights)"),  # nan fails too
    "image_size": (lambda v: v >= 16 and v % 16 == 0, "a multiple of 16"),
}


def check_chunk(chunk, frame: int):
    """(chunk as float64 (H, ACTION_WIDTH), None) or (None, the error) for a policy's output."""
    chunk = np.asarray(chunk, dtype=np.float64)
    if chunk.ndim != 2 or chunk.shape[1] != ACTION_WIDTH or not np.all(np.isfinite(chunk)):
        return None, (
            f"policy output at frame {frame} is not a finite (H, {ACTION_WIDTH}) chunk "
            f"(shape {chunk.shape}, {int(np.sum(~np.isfinite(chunk)))} non-finite values)"
        )
    return chunk, None


def _start(world: ConveyorWorld, policy, seed: int, execute_steps: int | None) -> dict:
    """An episode's first observation, with the policy reset (its noise stream of this world seed)."""
    if execute_steps is not None and execute_steps < 1:
        raise SimulationError(f"execute_steps must be >= 1, got {execute_steps}")
    obs = world.reset(seed)
    if hasattr(policy, "reset"):
        policy.reset(seed)
    return obs


class PolicyEpisode:
    """One closed-loop episode advanced a chunk at a time (run_policy_episode's loop body), so that many
    worlds can share one policy call per step (run_policy_episodes). `obs`: what the policy sees next;
    `done`: the episode has ended; outcome(): its result."""

    def __init__(self, world, seed, execute_steps=None, frames=None, ensemble="none", ensemble_tau=None, history=0):
        if ensemble not in ENSEMBLES:
            raise SimulationError(f"ensemble must be one of {ENSEMBLES}, got {ensemble!r}")
        self.world, self.seed, self.execute_steps, self.frames = world, seed, execute_steps, frames
        self.ensemble, self.ensemble_tau, self.history = ensemble, ensemble_tau, history
        self.views = deque(maxlen=history + 1)  # the head views of the last history + 1 frames
        self.obs = self._seen(_start(world, None, seed, execute_steps))
        self.chunks = []  # (first frame, chunk) of the chunks that still predict a frame to come (ensemble)
        self.error, self.done = None, world.frame >= world.cfg.max_frames

    def act(self, chunk, plan):
        """Execute the first execute_steps actions of the policy's chunk (H, d_a) for self.obs (None: all H)."""
        world = self.world
        chunk, self.error = check_chunk(chunk, world.frame)
        if self.error:
            self.done = True
            return
        t = world.frame
        if self.ensemble == "arm":
            self.chunks = [(s, c) for s, c in self.chunks if s + len(c) > t] + [(t, chunk)]
        k = len(chunk) if self.execute_steps is None else min(self.execute_steps, len(chunk))
        for h in range(k):
            if self.frames is not None:
                text = "" if plan is None else conveyor.PHASES[int(plan[h])]
                obs = self.obs
                self.frames.append({"head": obs["head"], "wrist": obs["wrist"], "plan": plan, "h": h, "text": text})
            f = t + h
            action = chunk[h]
            if self.ensemble == "arm":
                live = [(f - s, c[f - s]) for s, c in self.chunks if f - s < len(c)]  # (age, prediction for f)
                tau = self.ensemble_tau
                w = [1.0 if tau is None else np.exp(-age / tau) for age, _ in live]
                mean = np.average([a for _, a in live], axis=0, weights=w)  # (d_a,)
                action = np.append(mean[:-1], chunk[h, -1])  # the hand command: the newest chunk's
            self.obs = self._seen(world.step(action))
            if world.frame >= world.cfg.max_frames:
                break
        self.done = world.task_done() or world.red_lost() or world.frame >= world.cfg.max_frames

    def _seen(self, obs) -> dict:
        """obs with, for a policy with history k, the head view of k frames earlier (the first frame's before it)."""
        if not self.history:
            return obs
        self.views.append(obs["head"])
        return {**obs, "head_past": self.views[0]}  # k frames back, or the episode's first

    def outcome(self) -> dict:
        out = self.world.outcome()
        out.update(seed=self.seed, belt_speed=self.world.episode.belt_speed, error=self.error)
        if self.error:
            out["success"], out["failure"] = False, "policy error"
        return out


def run_policy_episode(
    world, policy, seed, execute_steps=None, frames=None, ensemble="none", ensemble_tau=None
) -> dict:
    """Closed loop (Sec. 4.2, beyond the paper's replay): the policy sees the rendered cameras and
    the simulated state, predicts a chunk of H actions (`policy.predict(obs) -> (chunk (H, 8) joint
    targets + hand, plan (H,) phase ids or None)`), the world executes the first `execute_steps` of
    them (None: all H, as in the paper), and the policy is asked again. `frames`: a list that gets
    each executed frame for write_video.

    `ensemble` "arm" (temporal ensembling, Zhao et al. 2023, ACT) executes each frame's joint targets
    as the mean of what every chunk so far predicted for that frame, weighted by exp(-age / ensemble_tau)
    (age: frames since the chunk's observation; None: equal weights), so a new chunk does not replace
    the earlier ones' commitments, and the newest chunk's hand command; "none" executes the newest
    chunk as it is. The episode ends when the task is done (ConveyorWorld.task_done, the one success
    rule), when the red package is lost, after max_frames, or at a non-finite action (a failure with a
    message, not an exception)."""
    episode = PolicyEpisode(world, seed, execute_steps, frames, ensemble, ensemble_tau, getattr(policy, "history", 0))
    if hasattr(policy, "reset"):
        policy.reset(seed)
    while not episode.done:
        episode.act(*policy.predict(episode.obs))
    return episode.outcome()


class LocalWorlds:
    """Worlds of run_policy_episodes stepped in this process. submit(requests) runs each request at once:
    (slot, None, PolicyEpisode's arguments but the world) starts an episode in world `slot`, (slot, (chunk,
    plan), None) executes a chunk there; collect() returns their replies."""

    def __init__(self, worlds: list):
        self.worlds, self.episodes, self.replies = worlds, {}, []

    def __len__(self):
        return len(self.worlds)

    def submit(self, requests: list):
        self.replies = _serve_requests(self.worlds, self.episodes, requests)

    def collect(self) -> list:
        replies, self.replies = self.replies, []
        return replies


def _serve_requests(worlds, episodes, requests) -> list:
    """Per request: (slot, the next obs, done, the outcome or None, the frames or None)."""
    replies = []
    for slot, act, start in requests:
        if start is not None:
            episodes[slot] = PolicyEpisode(worlds[slot], *start)
        else:
            episodes[slot].act(*act)
        e = episodes[slot]
        replies.append((slot, e.obs, e.done, e.outcome() if e.done else None, e.frames if e.done else None))
    return replies


def _world_process(conn, cfg: WorldConfig, n: int):
    """WorldProcess's loop: n worlds of its own (a renderer cannot move between processes)."""
    try:
        worlds, episodes = make_worlds(cfg, n), {}
    except Exception as err:  # no renderer here: the caller raises it
        conn.send(err)
        return
    conn.send(len(worlds))  # ready
    while (requests := conn.recv()) is not None:
        try:
            conn.send(_serve_requests(worlds, episodes, requests))
        except Exception as err:  # the world's own errors (SimulationError, ...) go back to the caller
            conn.send(err)


class WorldProcess:
    """n worlds of run_policy_episodes stepped in a process of their own, so that they use another
    core while this process runs the policy on the other worlds' observations (LocalWorlds' submit and
    collect, over a pipe); close() ends it. multiprocessing's spawn: a script that starts one needs
    the `if __name__ == "__main__":` guard."""

    def __init__(self, cfg: WorldConfig, n: int):
        import multiprocessing

        ctx = multiprocessing.get_context("spawn")  # a fresh interpreter: no renderer or torch threads inherited
        self.conn, child = ctx.Pipe()
        self.n, self.process = n, ctx.Process(target=_world_process, args=(child, cfg, n), daemon=True)
        self.process.start()
        child.close()  # the process's end: a process that dies closes the pipe
        self.collect()  # its worlds are built

    def __len__(self):
        return self.n

    def submit(self, requests: list):
        self.conn.send(requests)

    def collect(self) -> list:
        try:
            replies = self.conn.recv()
        except EOFError:
            raise SimulationError(f"a world process ended (exit code {self.process.exitcode})") from None
        if isinstance(replies, Exception):
            raise replies
        return replies

    def close(self):
        if self.process.is_alive():
            self.conn.send(None)
            self.process.join(30)


def run_policy_episodes(
    groups, policy, seeds, execute_steps=None, frames=None, ensemble="none", ensemble_tau=None, report=None
) -> list[dict]:
    """run_policy_episode for every seed of `seeds`, on the worlds of `groups` (LocalWorlds, WorldProcess)
    side by side. In turn per group: the observations of its worlds that need a new chunk go through one
    call policy.predict_many(observations, generators), and the group executes the chunks while the
    next group's are predicted; an ended episode's world starts the next seed. Each episode draws its
    flow noise from its own generator (policy.new_generator(world seed), the one run_policy_episode's
    reset starts), so the episodes are the same as one after another, up to the float rounding of batched
    matrix products. `frames`: None, or a list per seed that gets its episode's frames; report(i,
    result) as episode i ends. Returns the results in the order of `seeds`."""
    results, queue = [None] * len(seeds), iter(range(len(seeds)))
    running = [{} for _ in groups]  # per group: slot -> (episode i, its noise generator)

    def start(g, slot) -> list:
        i = next(queue, None)
        if i is None:
            return []
        running[g][slot] = i, policy.new_generator(seeds[i])
        grab = None if frames is None else []
        return [(slot, None, (seeds[i], execute_steps, grab, ensemble, ensemble_tau, getattr(policy, "history", 0)))]

    for g, group in enumerate(groups):
        requests = [r for slot in range(len(group)) for r in start(g, slot)]
        if requests:
            group.submit(requests)
    while any(running):
        for g, group in enumerate(groups):
            if not running[g]:
                continue
            ready, requests = [], []
            for slot, obs, done, outcome, episode_frames in group.collect():
                if not done:
                    ready.append((slot, obs))
                    continue
                i, _ = running[g].pop(slot)
                results[i] = outcome
                if frames is not None:
                    frames[i][:] = episode_frames
                if report is not None:
                    report(i, outcome)
                requests += start(g, slot)
            if ready:
                generators = [running[g][slot][1] for slot, _ in ready]
                replies = policy.predict_many([obs for _, obs in ready], generators)
                requests = [(slot, reply, None) for (slot, _), reply in zip(ready, replies)] + requests
            if requests:  # none: the group has no episode left to run
                group.submit(requests)
    return results


def world_processes(n_envs: int, wanted: int | None = None) -> int:
    """--world-processes for n_envs worlds: `wanted`, or one per core this process may use (0 on one
    core: the policy needs it), at most one per world and none for a single world."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    wanted = (cores if cores > 1 else 0) if wanted is None else wanted
    return min(wanted, n_envs) if n_envs > 1 else 0


def make_worlds(cfg: WorldConfig, n: int) -> list:
    """n worlds drawing with one renderer (one GL context: switching between many costs more than drawing)."""
    first = ConveyorWorld(cfg)
    return [first] + [ConveyorWorld(cfg, share_renderer=first) for _ in range(n - 1)]


def world_groups(cfg: WorldConfig, n_envs: int, processes: int = 0) -> list:
    """n_envs worlds for run_policy_episodes: in this process (processes 0), or split evenly over
    `processes` WorldProcess'es (at most one per world)."""
    if processes == 0:
        return [LocalWorlds(make_worlds(cfg, n_envs))]
    k = min(processes, n_envs)
    return [WorldProcess(cfg, n_envs // k + (j < n_envs % k)) for j in range(k)]


def close_groups(groups: list):
    for group in groups:
        if hasattr(group, "close"):
            group.close()


def run_replay_episode(world, policy, seed, head, wrist, demo_state, execute_steps=None) -> dict:
    """The paper's MuJoCo check (Sec. 4.2): the policy sees a demonstration's *recorded* images
    (head, wrist: (T, S, S, 3)) with the *simulated* robot's state, and the simulated robot executes
    its chunks to the recording's end. Returns the joint tracking error against the demonstration's
    state (rad) and the plan's phase for each executed frame."""
    obs, T = _start(world, policy, seed, execute_steps), len(demo_state)
    q_sim = np.zeros((T, ACTION_WIDTH), np.float32)
    plan_at = np.full(T, -1, np.int64)
    t, error, k_past = 0, None, getattr(policy, "history", 0)
    while t < T:
        views = {"head": head[t], "wrist": wrist[t]}
        if k_past:  # the recording's head view k frames earlier (its first frame's before frame k)
            views |= {"head_past": head[max(t - k_past, 0)]}
        chunk, plan = policy.predict(views | {"state": obs["state"], "instruction": obs["instruction"]})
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
    err = np.abs(q_sim[:t, :7] - demo_state[:t, :7])  # (t, 7) radians
    return {
        "seed": seed,
        "frames": t,
        "error": error,
        "tracking_mae_rad": float(err.mean()) if t else float("nan"),
        "tracking_max_rad": float(err.max()) if t else float("nan"),
        "hand_state_mae": float(np.abs(q_sim[:t, 7] - demo_state[:t, 7]).mean()) if t else float("nan"),
        "plan": plan_at.tolist(),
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
    """Where the red package was along the belt at the first closing, in the hand frame (m, +
    downstream: the hand closed behind it), if that closing was an attempt at it (within NEAR_M)."""
    if not result.get("closings"):
        return None
    along = float(result["closings"][0]["hand_offset_m"][0])
    return along if abs(along) <= NEAR_M else None


def along_per_speed(results: list[dict]) -> float | None:
    """The least-squares slope (s) of offset_along against the belt speed: how far a hand that moves as
    for one belt speed ends up from the package per m/s it does not know (near 0 for the operators)."""
    return slope_on_speed([(r["belt_speed"], a) for r in results if (a := offset_along(r)) is not None])


def slope_on_speed(pairs: list) -> float | None:
    """The least-squares slope (s) of (belt speed m/s, along-belt offset m) pairs; None under 3 or one speed."""
    if len(pairs) < 3 or np.ptp([v for v, _ in pairs]) == 0:
        return None
    return float(np.polyfit(*np.array(pairs).T, 1)[0])


def _mean(values: list) -> float | None:
    return float(np.mean(values)) if values else None


def summarize(results: list[dict]) -> dict:
    ok = [r for r in results if r["success"]]
    grasp = [r["time_to_first_grasp_s"] for r in results if r["time_to_first_grasp_s"] is not None]
    # from the red package's cue to the arm leaving home; later than LATE_START_S, or never, is a late start
    delays = [r["start_delay_s"] for r in results if r.get("start_delay_s") is not None]
    never = sum(r.get("cue_frame") is not None and r.get("start_frame") is None for r in results)
    return {
        "episodes": len(results),
        "success_rate": len(ok) / max(len(results), 1),
        "wrong_picks": sum(r["wrong_picks"] for r in results),
        "drops": sum(r["drops"] for r in results),
        "mean_cycle_time_s": float(np.mean([r["cycle_time_s"] for r in ok])) if ok else None,
        "mean_time_to_first_grasp_s": float(np.mean(grasp)) if grasp else None,
        "failures": {f: n for f in conveyor.FAILURES[1:] if (n := sum(r.get("failure") == f for r in results))},
        "median_start_delay_s": float(np.median(delays)) if delays else None,
        "late_starts": sum(d > LATE_START_S for d in delays) + never,
        "by_belt_speed": by_belt_speed(results),
        "offset_along_per_speed_s": along_per_speed(results),
    }


PHASE_COLORS = ((150, 150, 150), (240, 150, 40), (60, 190, 80), (70, 130, 230))  # per phase id


def write_video(path: Path, frames: list, fps: float, scale: int = 4):
    """MP4 of head | wrist side by side (upscaled), a text line on top and, where a frame carries a
    plan (H phase ids), the plan as a strip of H coloured cells below, the executed one (h) outlined."""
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
    """A stage-2 run folder (<runs>/<preset>/actions/<method>/seed<k>) as a policy for this world:
    images and state in, an unnormalized (H, d_a) chunk and the phase plan out. The same code answers
    over the socket (serve.ServedPolicy), so in process and served the policy is one and the same."""

    def __init__(self, folder: Path, world_cfg: WorldConfig, seed=0, device="cpu", noise_scale=serve.NOISE_SCALE):
        try:  # the noise is drawn on the CPU: any device, the same stream
            self.served = serve.ServedPolicy(trainer.load_run(folder, device), seed, device, noise_scale)
        except (trainer.StageError, serve.ServeError) as err:
            raise SimulationError(str(err)) from None
        self.cfg, self.record = self.served.cfg, self.served.run.record
        self.metadata = self.served.metadata  # as a served policy's: noise_scale, noise_seed, ...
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
        self.name, self.H, self.history = f"{self.cfg.method}/{Path(folder).name}", self.cfg.H, self.cfg.history
        self.reset()

    def new_generator(self, episode: int | None = None):
        """The noise generator of the episode on world seed `episode` (serve.noise_seed: its own stream
        per world seed; run_policy_episodes makes one per episode, reset the one predict draws from)."""
        return self.served.new_generator(episode)

    def reset(self, episode: int | None = None):
        self.generator = self.new_generator(episode)

    def predict(self, obs):
        return self.predict_many([obs], [self.generator])[0]  # (H, d_a) unnormalized, (H,) or None

    def predict_many(self, observations: list, generators: list) -> list:
        """One batched call: observation b's noise from generators[b]; per observation (chunk, plan or None)."""
        replies = self.served.infer_many([serve.to_request(obs) for obs in observations], generators)
        return [(reply["actions"], reply.get("phase_plan")) for reply in replies]


def check_execute_steps(execute_steps, policies):
    """--execute-steps must lie in 1..H of every policy (None: all H)."""
    for policy in policies:
        if execute_steps is not None and not 1 <= execute_steps <= policy.H:
            raise SimulationError(
                f"--execute-steps must be between 1 and the policy's chunk length H = {policy.H}, "
                f"got {execute_steps} ({policy.name})"
            )


def closed_loop_horizon(execute_steps, policy) -> int:
    """Actions executed per chunk in closed loop: --execute-steps, else EXECUTE_STEPS (at most H)."""
    return execute_steps if execute_steps is not None else min(EXECUTE_STEPS, policy.H)


def make_policy(name: str, c: SimulateConfig, cfg: WorldConfig):
    """--policy entry -> None (the teleoperator), a served policy (ws://host:port, serve.py) or a run."""
    if name == EXPERT:
        return None
    if name.startswith(("ws://", "wss://")):
        try:
            policy = serve.WebsocketPolicy(name)
        except serve.ServeError as err:
            raise SimulationError(str(err)) from None
        theirs = policy.metadata.get("noise_scale")
        if theirs is not None and float(theirs) != c.noise_scale:
            raise SimulationError(
                f"--noise-scale {c.noise_scale:g}: the server at {name} samples with noise scale {theirs:g} "
                f"(set the same on both: serve.py --noise-scale, simulate.py --noise-scale)"
            )
        return policy
    folder = serve.run_folder(name, Path(c.runs), c.folder, c.policy_seed)
    return TrainedPolicy(folder, cfg, seed=c.policy_seed, device=c.device, noise_scale=c.noise_scale)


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
    seen = [f for f in conveyor.FAILURES[1:] if any(f in s["failures"] for s in summaries.values())]  # the taxonomy
    rows += [(f"failure: {f}", lambda s, f=f: str(s["failures"].get(f, 0))) for f in seen]
    cell = "{successes}/{episodes} / {closed_too_early} / {closed_too_late}"
    for i, row in enumerate(next(iter(summaries.values()))["by_belt_speed"]):
        lo, hi = row["belt_speed_m_s"]
        label = f"belt {lo:.3f}-{hi:.3f} m/s: success / early / late"
        rows.append((label, lambda s, i=i: cell.format(**s["by_belt_speed"][i])))
    along = "first closing: package along the hand per belt speed (s)"
    rows.append((along, lambda s: _fmt(s.get("offset_along_per_speed_s"))))
    width = max(len(r[0]) for r in rows)
    cols = [max(len(n), 8) for n in summaries]
    print("-" * (width + 2 + sum(c + 2 for c in cols)))
    print(f"{'policy':<{width}}  " + "  ".join(f"{n:>{c}}" for n, c in zip(summaries, cols)))
    for label, fn in rows:
        print(f"{label:<{width}}  " + "  ".join(f"{fn(s):>{c}}" for s, c in zip(summaries.values(), cols)))
    print("-" * (width + 2 + sum(c + 2 for c in cols)))


def _fmt(x):
    return "-" if x is None else f"{x:.2f}"


def _episodes(c: SimulateConfig, n: str, policy, world, groups: list, grab: bool, tau) -> tuple[list, list]:
    """Policy `n`'s episodes on the seeds seed, seed + 1, ...: (results, frames per episode or None).
    A learned policy in process runs on the worlds side by side; the expert and a served policy one at a time."""
    seeds = [c.seed + i for i in range(c.episodes)]
    frames = [[] if grab else None for _ in seeds]

    def report(i, r):
        note = f"  error: {r['error']}" if r.get("error") else ""
        print(
            f"{n:<12} episode {i:3d}  seed {seeds[i]:6d}  success={int(r['success'])}  wrong_picks={r['wrong_picks']}  "
            f"drops={r['drops']}  frames={r['frames']:3d}  grasp={_fmt(r['time_to_first_grasp_s'])}s{note}",
            flush=True,
        )

    horizon = None if policy is None else closed_loop_horizon(c.execute_steps, policy)
    if hasattr(policy, "predict_many"):
        results = run_policy_episodes(groups, policy, seeds, horizon, frames if grab else None, c.ensemble, tau, report)
        return results, frames
    results = []
    for i, seed in enumerate(seeds):
        if policy is None:
            r = conveyor.run_expert_episode(world, seed, frames=frames[i], operator=c.operator)
            frames[i] = [{"head": h, "wrist": w, "text": ph} for h, w, ph in (frames[i] or [])] if grab else None
        else:
            r = run_policy_episode(world, policy, seed, horizon, frames[i], ensemble=c.ensemble, ensemble_tau=tau)
        results.append(r)
        report(i, r)
    return results, frames


def _closed_loop(c: SimulateConfig, cfg: WorldConfig) -> dict:
    """Every policy of --policy on the same seeds; one table; one video of the first policy."""
    names = [n for n in c.policy.split(",") if n]
    policies = {n: make_policy(n, c, cfg) for n in names}
    check_execute_steps(c.execute_steps, [p for p in policies.values() if p is not None])
    horizon = {n: closed_loop_horizon(c.execute_steps, p) for n, p in policies.items() if p is not None}
    video = Path(c.video) if c.video else c.out_dir / f"rollout_{Path(names[0]).name}.mp4"
    tau = None if np.isinf(c.ensemble_tau) else c.ensemble_tau  # None: the plain mean
    batched = any(hasattr(p, "predict_many") for p in policies.values())
    n_envs = min(c.episodes, MAX_ENVS if c.num_envs is None else c.num_envs) if batched else 1
    processes = world_processes(n_envs, c.world_processes) if batched else 0
    world, groups = ConveyorWorld(cfg), world_groups(cfg, n_envs, processes) if batched else []
    frames, results, threads = [], {}, torch.get_num_threads()
    if processes:  # the worlds have the other cores: the policy's threads would only contend with them
        torch.set_num_threads(1)
    try:
        for n, policy in policies.items():
            grab = n == names[0] and c.video != "none"
            results[n], grabbed = _episodes(c, n, policy, world, groups, grab, tau)
            for i, (r, episode_frames) in enumerate(zip(results[n], grabbed)):
                tag, seed = "success" if r["success"] else "failure", c.seed + i
                frames += [dict(f, text=f"{n} seed {seed}  {f['text']}  [{tag}]") for f in episode_frames or []]
    finally:
        close_groups(groups)
        torch.set_num_threads(threads)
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
        "ensemble": c.ensemble,
        "ensemble_tau": tau,
        "num_envs": n_envs,  # worlds side by side for the learned policies in process
        "world_processes": processes,
        "noise_scale": {n: p.metadata.get("noise_scale") for n, p in policies.items() if p is not None},
        "summary": summaries,
        "episodes": results,
    }


def _replay(c: SimulateConfig, cfg: WorldConfig) -> dict:
    """Validation episodes of the run's dataset: recorded images, simulated state (Sec. 4.2)."""
    folder = serve.run_folder(c.run, Path(c.runs), c.folder, c.policy_seed)
    record = trainer.read_json(Path(folder) / "config.json") if (Path(folder) / "config.json").is_file() else {}
    # the policy sees the dataset's images (resized as in training), so the world renders at any size
    cfg = dataclasses.replace(cfg, image_size=record.get("model", {}).get("image_size", cfg.image_size))
    policy = TrainedPolicy(folder, cfg, seed=c.policy_seed, device=c.device, noise_scale=c.noise_scale)
    check_execute_steps(c.execute_steps, [policy])
    root = Path(c.data) if c.data else Path(policy.record["dataset"]["root"])
    split = trainer.read_json(trainer.run_root_of(folder) / "split.json")
    saved = policy.record["dataset"].get("keys")  # the run's dataset mapping
    keys = data.DataKeys.from_json(saved) if saved else data.DataKeys()
    demos = data.load_demonstrations(root, keys=keys)
    seeds = {i: m["seed"] for i, m in data.read_episode_meta(root).items()}  # world seed per episode, where recorded
    world, results = ConveyorWorld(cfg), []
    for i in split["val"][: c.episodes]:
        ep = demos.episodes[i]
        head, wrist = (ep.images[key] for key in keys.image_keys[:2])
        seed = seeds.get(ep.episode_index, ep.episode_index)
        r = run_replay_episode(world, policy, seed, head, wrist, ep.state, c.execute_steps)
        plan, lab = np.asarray(r["plan"][: r["frames"]]), demos.labels[i][: r["frames"]]
        r["plan_accuracy"] = float((plan == lab).mean()) if plan.min() >= 0 else None
        r["episode_index"] = ep.episode_index
        results.append(r)
        acc = "-" if r["plan_accuracy"] is None else f"{100 * r['plan_accuracy']:.1f}%"
        where = f"episode {ep.episode_index:4d}  frames {r['frames']:3d}"
        mae = f"joint tracking MAE {r['tracking_mae_rad']:.4f} rad  (max {r['tracking_max_rad']:.3f})"
        print(f"{where}  {mae}  executed-plan phase accuracy {acc}", flush=True)
    accuracies = [r["plan_accuracy"] for r in results]
    summary = {
        "episodes": len(results),
        "tracking_mae_rad": _mean([r["tracking_mae_rad"] for r in results]),
        "plan_accuracy": _mean(accuracies) if None not in accuracies else None,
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
        "episodes": results,
    }


RUNS = {"closed_loop": (_closed_loop, "summary.json"), "replay": (_replay, "replay.json")}  # --mode: its run, its file


def parse_config(argv=None) -> SimulateConfig:
    """The flags (SimulateConfig), each refused with one line naming it before anything runs."""
    c = flags.parse_config(SimulateConfig, None, argv, __doc__.split("\n\n")[0])
    try:
        flags.check(c, {**serve.POLICY_RULES, **FLAG_RULES})
    except FlagError as err:
        raise SimulationError(str(err)) from None
    return c


def main(argv=None):
    c = parse_config(argv)
    cfg = WorldConfig(image_size=c.image_size)
    t0 = time.time()
    run, name = RUNS[c.mode]
    payload = run(c, cfg)
    payload.update(world=dataclasses.asdict(cfg), seed=c.seed, wall_time_s=time.time() - t0)
    c.out_dir.mkdir(parents=True, exist_ok=True)
    out = c.out_dir / name
    out.write_text(json.dumps(payload, indent=2, default=float))
    print(f"wrote {out}")
    return payload


if __name__ == "__main__":
    try:
        main()
    except (SimulationError, trainer.StageError, data.DatasetError) as err:
        sys.exit(f"error: {err}")
