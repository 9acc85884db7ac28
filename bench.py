"""Speed benchmarks (timings live here, never in the tests).

    world    control frames/s of the conveyor world (physics + both cameras) replaying a recorded
             teleoperator episode, physics alone, and the teleoperator driving it (IK + world)
    data     recording + writing a LeRobot dataset (data.generate_dataset, every core) and loading it
    infer    chunk latency at batch 1 (10 Euler steps), `original` and `phaseplan`, cached prefix vs naive
    train    stage-2 steps/s of the real training loop (default preset, phaseplan), feature cache vs none
    control  closed-loop control steps/s of a trained policy (--policy-run) as simulate.py runs it
    eval     wall time of --eval-episodes closed-loop episodes, one world after another (--num-envs 1) and
             side by side (one batched policy call per step), their ratio and how many outcomes differ
    serve    p50 / p99 of a chunk request in process and as a websocket round trip over loopback
    paper    seconds per base-pretraining step of the paper preset (batch 64, 64x64 images; not in "all")

Usage:
    python bench.py [--only all|world|data|infer|train|control|eval|serve|paper] [--cores 1] [--policy-run RUN]
"""

from __future__ import annotations

import json
import os
import platform
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

import conveyor
import data
import flags
import phaseplan as pp
import serve
import simulate
import train_actions
from flags import FlagError, opt

EVAL_SEED = 200_000  # the control and eval benchmarks' first world seed
BENCHES = (
    "data",
    "world",
    "infer",
    "train",
    "control",
    "eval",
    "serve",
    "paper",
)  # --only; "all": in this order, but paper


@dataclass
class BenchConfig:
    """bench.py's flags: which benchmarks run, on how many cores, and how long each one measures."""

    only: str = opt("all", "one benchmark (all: every one but paper; data first, on every core)", ("all", *BENCHES))
    train_steps: int = opt(60, "steps timed per variant in the train benchmark")
    policy_run: str = opt("runs/default/actions/phaseplan/seed0", "trained stage-2 run for control, eval and serve")
    eval_episodes: int = opt(50, f"episodes per variant in the eval benchmark (world seeds from {EVAL_SEED})")
    requests: int = opt(1000, "requests timed per path in the serve benchmark")
    model_preset: str = opt("default", "phaseplan.py preset for the inference benchmark")
    repeats: int = opt(30, "chunks timed per method and path in the inference benchmark")
    episodes: int = opt(20, "episodes for the data benchmark")
    image_size: int = opt(64, "camera side (px) in the world benchmark")
    frames: int = opt(600, "control frames timed per variant in the world benchmark")
    cores: int = opt(1, "pin the process to this many cores (the data benchmark uses all)")
    out: str = opt("runs/bench.json", "where the results are written")


FLAG_RULES = {  # field -> (test, what it must be): flags.check, before any benchmark runs
    **{
        f: (lambda v: v >= 1, ">= 1")
        for f in ("train_steps", "requests", "repeats", "episodes", "eval_episodes", "frames", "cores")
    },
    "image_size": (lambda v: v >= 16 and v % 16 == 0, "a multiple of 16"),
}


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    if os.path.exists("/proc/cpuinfo"):  # Linux: the model name
        cpu = next((ln.split(":", 1)[1].strip() for ln in open("/proc/cpuinfo") if ln.startswith("model name")), cpu)
    return f"{cpu}, {os.cpu_count()} logical cores, Python {platform.python_version()}"


def cores() -> list[int]:
    """The cores this process may run on (main pins it to the first --cores of them)."""
    return sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else list(range(os.cpu_count()))


def threads() -> int:
    """Torch computes on every core the process may run on."""
    torch.set_num_threads(len(cores()))
    return torch.get_num_threads()


def times_ms(call, repeats: int, warmup: int, *args, **kwargs) -> np.ndarray:
    """Wall time (ms) of `repeats` calls call(*args, **kwargs), after `warmup` untimed ones."""
    for _ in range(warmup):
        call(*args, **kwargs)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        call(*args, **kwargs)
        times.append(1000 * (time.perf_counter() - t0))
    return np.array(times)


def replay_fps(world, actions, frames: int) -> float:
    """Control frames per second of world.step over `actions`, episode after episode."""
    n, t0 = 0, time.perf_counter()
    while n < frames:
        world.reset(0)
        for a in actions:
            world.step(a)
            n += 1
    return n / (time.perf_counter() - t0)


def bench_world(c: BenchConfig) -> dict:
    """ConveyorWorld.step (physics substeps + head and wrist renders), physics alone, the teleoperator."""
    cfg = conveyor.WorldConfig(image_size=c.image_size)
    world = conveyor.ConveyorWorld(cfg)
    actions = conveyor.run_expert_episode(world, 0, record=True)["record"]["action"]  # (T, 8)
    r = {"image_size": c.image_size, "world_fps": replay_fps(world, actions, c.frames)}
    r["physics_only_fps"] = replay_fps(conveyor.ConveyorWorld(cfg, render=False), actions, c.frames)  # no renders
    n, seed, t0 = 0, 0, time.perf_counter()
    while n < c.frames:  # the scripted teleoperator driving the rendered world (IK every frame)
        n += conveyor.run_expert_episode(world, seed)["frames"]
        seed += 1
    r.update(expert_fps=n / (time.perf_counter() - t0), real_time_factor=r["world_fps"] / cfg.control_hz)
    print(f"world   {c.image_size}x{c.image_size}, both cameras, {c.cores} core(s)")
    print(f"  world step + render : {r['world_fps']:8.1f} frames/s (goal 200; {r['real_time_factor']:.0f}x real time)")
    print(f"  physics only        : {r['physics_only_fps']:8.1f} frames/s")
    print(f"  teleoperator + world: {r['expert_fps']:8.1f} frames/s")
    return r


def bench_data(c: BenchConfig) -> dict:
    """Recording + writing a small dataset with one worker process per core, and loading it back."""
    workers = len(cores())
    with tempfile.TemporaryDirectory() as tmp:
        root, t0 = Path(tmp) / "dataset", time.perf_counter()
        data.generate_dataset(root, data.DataConfig(episodes=c.episodes, workers=workers), progress=False)
        t1 = time.perf_counter()
        demos = data.load_demonstrations(root)
        t2 = time.perf_counter()
    frames = sum(len(ep) for ep in demos.episodes)
    r = {"episodes": c.episodes, "frames": frames, "workers": workers}
    r.update(generate_frames_per_s=frames / (t1 - t0), load_frames_per_s=frames / (t2 - t1))
    print(f"data    {c.episodes} episodes, {frames} frames, {workers} worker processes")
    print(f"  record + write      : {r['generate_frames_per_s']:8.1f} frames/s")
    print(f"  load + label        : {r['load_frames_per_s']:8.1f} frames/s")
    return r


def bench_infer(c: BenchConfig) -> dict:
    """Median latency of one chunk at batch 1: prefix keys/values and plan once per chunk, or every step."""
    r = {"preset": c.model_preset, "threads": threads()}
    print(f"infer   {c.model_preset} model, batch 1, 10 Euler steps, {r['threads']} thread(s)")
    for method in ("original", "phaseplan"):
        torch.manual_seed(0)
        model = pp.PhasePlanModel(pp.make_config(c.model_preset, method=method)).eval()
        batch = pp.random_batch(model.cfg, 1, torch.Generator().manual_seed(0))
        noise = torch.randn(1, model.cfg.H, model.cfg.d_a)
        for path, cached in (("cached", True), ("naive", False)):
            with torch.inference_mode():
                ms = times_ms(model.sample_actions, c.repeats, 3, batch, noise=noise, cached=cached)
            r[f"{method}_{path}_ms"] = float(np.median(ms))
        print(f"  {method:<10} cached {r[method + '_cached_ms']:7.2f} ms   naive {r[method + '_naive_ms']:7.2f} ms")
    r["planner_overhead_ratio"] = r["phaseplan_cached_ms"] / r["original_cached_ms"]
    r["naive_over_cached_ratio"] = r["phaseplan_naive_ms"] / r["phaseplan_cached_ms"]
    print(f"  planner overhead (phaseplan / original, cached): {r['planner_overhead_ratio']:.3f}x (target <= 1.10x)")
    print(f"  naive / cached (phaseplan): {r['naive_over_cached_ratio']:.2f}x")
    return r


def bench_train(c: BenchConfig) -> dict:
    """Stage-2 steps/s with the feature cache (E and the frozen planner run once) and without."""
    r = {"steps": c.train_steps, "threads": threads()}
    for key, cached in (("cached_steps_per_s", True), ("no_cache_steps_per_s", False)):
        r[key] = train_actions.measure_steps_per_second("default", cached=cached, steps=c.train_steps)
    r["speedup"] = r["cached_steps_per_s"] / r["no_cache_steps_per_s"]
    print(f"train   stage 2 (phaseplan, default preset), {c.train_steps} steps, {r['threads']} thread(s)")
    print(f"  with the feature cache   : {r['cached_steps_per_s']:6.1f} steps/s")
    print(f"  E + planner every step   : {r['no_cache_steps_per_s']:6.1f} steps/s   ({r['speedup']:.2f}x)")
    return r


def bench_control(c: BenchConfig) -> dict:
    """Closed-loop control steps/s as simulate.py runs it: inference once per EXECUTE_STEPS frames,
    temporal ensembling, physics + both renders, over three whole episodes."""
    threads()
    world = conveyor.ConveyorWorld()
    policy = simulate.TrainedPolicy(Path(c.policy_run), world.cfg)
    ensemble = dict(ensemble=simulate.ENSEMBLE, ensemble_tau=simulate.ENSEMBLE_TAU)
    n, t0 = 0, time.perf_counter()
    for seed in range(EVAL_SEED, EVAL_SEED + 3):
        n += simulate.run_policy_episode(world, policy, seed, simulate.EXECUTE_STEPS, **ensemble)["frames"]
    fps, hz = n / (time.perf_counter() - t0), world.cfg.control_hz
    print(f"control {c.policy_run}: {fps:.1f} control steps/s ({fps / hz:.1f}x the world's {hz:g} Hz)")
    return {"run": c.policy_run, "frames": n, "control_steps_per_s": fps, "real_time_factor": fps / hz}


def bench_eval(c: BenchConfig) -> dict:
    """simulate.run_policy_episodes over the same seeds as simulate.py runs them: one world (--num-envs 1,
    batch 1, torch on every core), one world per episode (at most simulate.MAX_ENVS, one batched policy
    call per step) in this process, and the same worlds in simulate.world_processes' default processes
    of their own (this process's torch on one thread): wall times, the ratios to one world, and the
    episodes whose outcome differs from one world's. The processes inherit --cores' pinning."""
    r = {"run": c.policy_run, "episodes": c.eval_episodes, "cores": threads()}
    cfg = conveyor.WorldConfig()
    policy = simulate.TrainedPolicy(Path(c.policy_run), cfg)
    seeds = list(range(EVAL_SEED, EVAL_SEED + c.eval_episodes))
    n = min(len(seeds), simulate.MAX_ENVS)
    ensemble = (simulate.ENSEMBLE, simulate.ENSEMBLE_TAU)
    print(f"eval    {c.policy_run}: {c.eval_episodes} episodes (seeds {seeds[0]}..), {r['cores']} core(s)")
    variants = {"sequential": (1, 0), "batched": (n, 0), "batched_processes": (n, simulate.world_processes(n))}
    if variants["batched_processes"][1] == 0:  # one core: no process of its own would help
        del variants["batched_processes"]
    outcomes = {}
    for key, (n_envs, processes) in variants.items():
        torch.set_num_threads(1 if processes else r["cores"])
        groups = simulate.world_groups(cfg, n_envs, processes)
        try:
            t0 = time.perf_counter()
            outcomes[key] = simulate.run_policy_episodes(groups, policy, seeds, simulate.EXECUTE_STEPS, None, *ensemble)
            r[f"{key}_s"] = time.perf_counter() - t0
        finally:
            simulate.close_groups(groups)
        r[f"{key}_successes"] = sum(o["success"] for o in outcomes[key])
        r[f"{key}_speedup"] = r["sequential_s"] / r[f"{key}_s"]
        differ = sum(a["failure"] != b["failure"] for a, b in zip(outcomes["sequential"], outcomes[key]))
        r[f"{key}_outcomes_differ"] = differ
        what = f"--num-envs {n_envs} --world-processes {processes}"
        print(
            f"  {what:<34}: {r[f'{key}_s']:7.1f} s  {r[f'{key}_speedup']:5.2f}x  "
            f"{r[f'{key}_successes']} successes, {differ} outcome(s) differ from --num-envs 1"
        )
    r["num_envs"] = n
    return r


def bench_serve(c: BenchConfig) -> dict:
    """One chunk request at batch 1, in process vs a websocket round trip over loopback to a server
    thread of this process (msgpack, the socket, the server's checks), same run and observation."""
    r = {"run": c.policy_run, "requests": c.requests, "threads": threads()}
    policy = serve.ServedPolicy.load(Path(c.policy_run))
    obs = conveyor.ConveyorWorld(conveyor.WorldConfig(image_size=policy.cfg.image_size)).reset(0)
    if policy.past_keys:  # the belt speed's earlier head view: the first frame's, as at an episode's start
        obs |= {"head_past": obs["head"]}
    request = serve.to_request(obs)
    paths = {"in_process": times_ms(policy.infer, c.requests, 10, request, policy.new_generator())}
    url, stop = serve.serve_in_thread(policy)
    try:
        client = serve.WebsocketPolicy(url)
        paths["websocket"] = times_ms(client.infer, c.requests, 10, request)
        r.update(request_bytes=len(serve.pack(request)), reply_bytes=len(serve.pack(client.infer(request))))
        client.close()
    finally:
        stop()
    print(f"serve   {c.policy_run}: {c.requests} requests, batch 1, {r['threads']} thread(s)")
    for path, ms in paths.items():
        r[path] = {"p50_ms": float(np.percentile(ms, 50)), "p99_ms": float(np.percentile(ms, 99))}
        print(f"  {path:<20}: p50 {r[path]['p50_ms']:7.2f} ms   p99 {r[path]['p99_ms']:7.2f} ms")
    for p in ("p50", "p99"):
        r[f"{p}_ratio"] = r["websocket"][f"{p}_ms"] / r["in_process"][f"{p}_ms"]
    kib = f"request {r['request_bytes'] / 1024:.1f} KiB, reply {r['reply_bytes'] / 1024:.1f} KiB"
    print(f"  protocol overhead   : p50 {r['p50_ratio']:.2f}x   p99 {r['p99_ratio']:.2f}x   ({kib})")
    return r


def bench_paper(c: BenchConfig) -> dict:
    """Wall time of one stage-0 optimizer step (forward + backward + AdamW) of the paper preset, batch 64."""
    r = {"threads": threads()}
    cfg = pp.make_config("paper", image_size=64)
    model = pp.PhasePlanModel(cfg)
    optimizer = torch.optim.AdamW(model.set_stage(0), lr=1e-4)
    batch = pp.random_batch(cfg, 64, torch.Generator().manual_seed(0))

    def step():
        loss = model.compute_loss(batch, 0)["loss"]
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()

    r["seconds_per_step"] = float(np.mean(times_ms(step, 3, 1))) / 1000  # 3 steps after a warm-up
    r["parameters"] = sum(p.numel() for p in model.parameters())
    what = f"preset model ({r['parameters']:,} parameters), stage 0, batch 64, {r['threads']} thread(s)"
    print(f"paper   {what}: {r['seconds_per_step']:.2f} s/step")
    return r


BENCH = dict(data=bench_data, world=bench_world, infer=bench_infer, train=bench_train, control=bench_control)
BENCH.update(eval=bench_eval, serve=bench_serve, paper=bench_paper)  # --only name -> its benchmark


def main(argv=None):
    c = flags.parse_config(BenchConfig, None, argv, __doc__.split("\n\n")[0])
    flags.check(c, FLAG_RULES)
    all_cores, results = cores(), {"machine": machine(), "cores": c.cores}
    for name in BENCHES[:-1] if c.only == "all" else [c.only]:
        if name in ("control", "eval", "serve") and not (Path(c.policy_run) / "weights.pt").is_file():
            print(f"{name} skipped: no trained policy in {c.policy_run} (train_planner.py, then train_actions.py)")
            continue
        if name != "data" and hasattr(os, "sched_setaffinity"):  # every benchmark but data's on --cores cores
            os.sched_setaffinity(0, set(all_cores[: c.cores]))
        results[name] = BENCH[name](c)
    print(f"machine: {results['machine']}")
    out = Path(c.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    try:
        main()
    except FlagError as err:
        sys.exit(f"error: {err}")
