"""Speed benchmarks (timings live here, never in the tests).

    world   control frames per second of the conveyor world (physics + both cameras), on one
            core, replaying a recorded teleoperator episode; and the teleoperator's own rate
            (IK + world).
    data    demonstration recording + LeRobot writing (data.generate_dataset), frames per
            second with all the process's cores, and reading it back (load_demonstrations).
    infer   chunk inference latency at batch 1 (10 Euler steps) for `original` and
            `phaseplan`, cached prefix vs naive path, on --cores cores.
    train   stage-2 optimizer steps per second of the real training loop (default preset,
            phaseplan) with the feature cache (E and the frozen planner run once) and without.
    control policy + physics + rendering: closed-loop control steps per second of a trained
            policy (--policy-run), against the world's own 10 Hz.
    serve   serve.py's protocol overhead: p50 / p99 of --requests chunk requests at batch 1,
            in process (ServedPolicy.infer) and as websocket round trips over loopback to a
            server thread of the same process (--policy-run), and their ratio.
    paper   seconds per base-pretraining step of the paper-preset model (batch 64, 64x64
            images), to size a paper-scale run on this machine (not part of the default run).

Usage:
    python bench.py [--only all|world|data|infer|train|control|serve|paper] [--model-preset default] [--cores 1]
                    [--policy-run runs/default/actions/phaseplan/seed0] [--out runs/bench.json]
"""

from __future__ import annotations

import json
import os
import platform
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import flags
from flags import FlagError, opt

BENCHES = ("data", "world", "infer", "train", "control", "serve", "paper")  # --only; "all" runs every one but paper


@dataclass
class BenchConfig:
    """bench.py's flags: which benchmarks run, on how many cores, and how long each one measures."""

    only: str = opt("all", "one benchmark (all: every one but paper)", ("all", *BENCHES))
    train_steps: int = opt(60, "steps timed per variant in the train benchmark")
    policy_run: str = opt(
        "runs/default/actions/phaseplan/seed0", "trained stage-2 run for the control and serve benchmarks"
    )
    requests: int = opt(1000, "requests timed per path in the serve benchmark")
    model_preset: str = opt("default", "phaseplan.py preset for the inference benchmark")
    repeats: int = opt(30, "chunks timed per method and path in the inference benchmark")
    episodes: int = opt(20, "episodes for the data benchmark")
    image_size: int = opt(64, "camera side (px) in the world benchmark")
    frames: int = opt(600, "control frames timed per variant in the world benchmark")
    cores: int = opt(1, "pin the process to this many cores (the data benchmark uses all)")
    out: str = opt("runs/bench.json", "where the results are written")


FLAG_RULES = {  # field -> (test, what it must be): flags.check, before any benchmark runs
    **{name: (lambda v: v >= 1, ">= 1") for name in ("train_steps", "requests", "repeats", "episodes", "frames")},
    "cores": (lambda v: v >= 1, ">= 1"),
    "image_size": (lambda v: v >= 16 and v % 16 == 0, "a multiple of 16"),
}


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{cpu}, {os.cpu_count()} logical cores, Python {platform.python_version()}"


def _replay_fps(world, actions, frames: int) -> float:
    """Control frames per second of world.step over `actions`, episode after episode."""
    n, t0 = 0, time.perf_counter()
    while n < frames:
        world.reset(0)
        for a in actions:
            world.step(a)
            n += 1
    return n / (time.perf_counter() - t0)


def bench_world(image_size: int, frames: int) -> dict:
    """Frames/s of ConveyorWorld.step (20 physics substeps + head and wrist renders)."""
    import conveyor

    world = conveyor.ConveyorWorld(conveyor.WorldConfig(image_size=image_size))
    rec = conveyor.run_expert_episode(world, 0, record=True)["record"]["action"]  # (T, 8)
    # 1. The world alone: replay the recorded actions, rendering both cameras every frame.
    world_fps = _replay_fps(world, rec, frames)
    # 2. Physics only (no rendering), to show where the time goes.
    blind = conveyor.ConveyorWorld(conveyor.WorldConfig(image_size=image_size), render=False)
    physics_fps = _replay_fps(blind, rec, frames)
    # 3. The scripted teleoperator driving the rendered world (IK every frame).
    n, t0 = 0, time.perf_counter()
    seed = 0
    while n < frames:
        n += conveyor.run_expert_episode(world, seed)["frames"]
        seed += 1
    expert_fps = n / (time.perf_counter() - t0)
    return {
        "image_size": image_size,
        "world_fps": world_fps,
        "physics_only_fps": physics_fps,
        "expert_fps": expert_fps,
        "real_time_factor": world_fps / world.cfg.control_hz,
        "target_world_fps": 200.0,
    }


def bench_data(episodes: int) -> dict:
    """Recording + writing and loading rates of a small synthetic dataset."""
    import tempfile

    import data

    workers = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "dataset"
        t0 = time.perf_counter()
        data.generate_dataset(root, data.DataConfig(episodes=episodes, workers=workers), progress=False)
        t_write = time.perf_counter() - t0
        t0 = time.perf_counter()
        demos = data.load_demonstrations(root)
        t_read = time.perf_counter() - t0
    frames = sum(len(ep) for ep in demos.episodes)
    return {
        "episodes": episodes,
        "frames": frames,
        "workers": workers,
        "generate_frames_per_s": frames / t_write,
        "load_frames_per_s": frames / t_read,
    }


def bench_inference(preset: str, repeats: int) -> dict:
    """Median wall time of one chunk (10 Euler steps) at batch 1."""
    import statistics

    import torch

    import phaseplan

    torch.set_num_threads(len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else 1)
    out = {"preset": preset, "threads": torch.get_num_threads()}
    for method in ("original", "phaseplan"):
        torch.manual_seed(0)
        model = phaseplan.PhasePlanModel(phaseplan.make_config(preset, method=method)).eval()
        batch = phaseplan.random_batch(model.cfg, 1, torch.Generator().manual_seed(0))
        noise = torch.randn(1, model.cfg.H, model.cfg.d_a)
        for cached in (True, False):
            with torch.inference_mode():
                for _ in range(3):  # warm-up
                    model.sample_actions(batch, noise=noise, cached=cached)
                times = []
                for _ in range(repeats):
                    t0 = time.perf_counter()
                    model.sample_actions(batch, noise=noise, cached=cached)
                    times.append(time.perf_counter() - t0)
            out[f"{method}_{'cached' if cached else 'naive'}_ms"] = 1000 * statistics.median(times)
    out["planner_overhead_ratio"] = out["phaseplan_cached_ms"] / out["original_cached_ms"]
    out["naive_over_cached_ratio"] = out["phaseplan_naive_ms"] / out["phaseplan_cached_ms"]
    return out


def bench_train(steps: int) -> dict:
    """Stage-2 steps/s with and without the feature cache (train_actions.measure_steps_per_second)."""
    import torch

    import train_actions

    torch.set_num_threads(len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else 1)
    cached = train_actions.measure_steps_per_second("default", cached=True, steps=steps)
    naive = train_actions.measure_steps_per_second("default", cached=False, steps=steps)
    return {
        "steps": steps,
        "threads": torch.get_num_threads(),
        "cached_steps_per_s": cached,
        "no_cache_steps_per_s": naive,
        "speedup": cached / naive,
    }


def bench_control(run: str, episodes: int) -> dict:
    """Closed-loop control steps per second as simulate.py runs it: policy inference (once per
    EXECUTE_STEPS frames), temporal ensembling, physics + both renders, over whole episodes."""
    import torch

    import conveyor
    import simulate as sim

    torch.set_num_threads(len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else 1)
    world = conveyor.ConveyorWorld()
    policy = sim.TrainedPolicy(Path(run), world.cfg)
    n, t0 = 0, time.perf_counter()
    for seed in range(episodes):
        r = sim.run_policy_episode(
            world, policy, 200_000 + seed, sim.EXECUTE_STEPS, ensemble=sim.ENSEMBLE, ensemble_tau=sim.ENSEMBLE_TAU
        )
        n += r["frames"]
    fps = n / (time.perf_counter() - t0)
    return {"run": run, "frames": n, "control_steps_per_s": fps, "real_time_factor": fps / world.cfg.control_hz}


def bench_serve(run: str, requests: int) -> dict:
    """Latency of one chunk request, batch 1: in process vs a websocket round trip over loopback
    (msgpack encoding, the socket, the server's checks, decoding), on the same run and observation."""
    import numpy as np
    import torch

    import conveyor
    import serve

    torch.set_num_threads(len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else 1)
    policy = serve.ServedPolicy.load(Path(run))
    world = conveyor.ConveyorWorld(conveyor.WorldConfig(image_size=policy.cfg.image_size))
    request = serve.to_request(world.reset(0))

    def percentiles(call) -> dict:
        for _ in range(10):  # warm-up
            call()
        times = []
        for _ in range(requests):
            t0 = time.perf_counter()
            call()
            times.append(1000 * (time.perf_counter() - t0))
        return {"p50_ms": float(np.percentile(times, 50)), "p99_ms": float(np.percentile(times, 99))}

    generator = policy.new_generator()
    local = percentiles(lambda: policy.infer(request, generator))
    url, stop = serve.serve_in_thread(policy)
    try:
        client = serve.WebsocketPolicy(url)
        remote = percentiles(lambda: client.infer(request))
        reply = serve.pack(client.infer(request))
        client.close()
    finally:
        stop()
    return {
        "run": run,
        "requests": requests,
        "threads": torch.get_num_threads(),
        "request_bytes": len(serve.pack(request)),
        "reply_bytes": len(reply),
        "in_process": local,
        "websocket": remote,
        "p50_ratio": remote["p50_ms"] / local["p50_ms"],
        "p99_ratio": remote["p99_ms"] / local["p99_ms"],
    }


def bench_paper_step(steps: int = 3) -> dict:
    """Wall time of one stage-0 optimizer step (forward + backward + AdamW) of the paper preset."""
    import torch

    import phaseplan as pp

    torch.set_num_threads(len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else 1)
    cfg = pp.make_config("paper", image_size=64)
    model = pp.PhasePlanModel(cfg)
    opt = torch.optim.AdamW(model.set_stage(0), lr=1e-4)
    batch = pp.random_batch(cfg, 64, torch.Generator().manual_seed(0))
    for i in range(steps + 1):  # the first step is a warm-up
        if i == 1:
            t0 = time.perf_counter()
        loss = model.compute_loss(batch, 0)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    return {
        "seconds_per_step": (time.perf_counter() - t0) / steps,
        "threads": torch.get_num_threads(),
        "parameters": sum(p.numel() for p in model.parameters()),
    }


def report_data(c: BenchConfig) -> dict:
    r = bench_data(c.episodes)
    print(f"data    {r['episodes']} episodes, {r['frames']} frames, {r['workers']} worker processes")
    print(f"  record + write      : {r['generate_frames_per_s']:8.1f} frames/s")
    print(f"  load + label        : {r['load_frames_per_s']:8.1f} frames/s")
    return r


def report_world(c: BenchConfig) -> dict:
    r = bench_world(c.image_size, c.frames)
    print(f"world   {r['image_size']}x{r['image_size']}, both cameras, {c.cores} core(s)")
    print(
        f"  world step + render : {r['world_fps']:8.1f} frames/s  (target >= 200; "
        f"{r['real_time_factor']:.0f}x real time at 10 Hz)"
    )
    print(f"  physics only        : {r['physics_only_fps']:8.1f} frames/s")
    print(f"  teleoperator + world: {r['expert_fps']:8.1f} frames/s")
    return r


def report_infer(c: BenchConfig) -> dict:
    r = bench_inference(c.model_preset, c.repeats)
    print(f"infer   {r['preset']} model, batch 1, 10 Euler steps, {r['threads']} thread(s)")
    for method in ("original", "phaseplan"):
        print(f"  {method:<10} cached {r[method + '_cached_ms']:7.2f} ms   naive {r[method + '_naive_ms']:7.2f} ms")
    print(f"  planner overhead (phaseplan / original, cached): {r['planner_overhead_ratio']:.3f}x (target <= 1.15x)")
    print(f"  naive / cached (phaseplan): {r['naive_over_cached_ratio']:.2f}x")
    return r


def report_train(c: BenchConfig) -> dict:
    r = bench_train(c.train_steps)
    print(f"train   stage 2 (phaseplan, default preset), {r['steps']} steps, {r['threads']} thread(s)")
    print(f"  with the feature cache   : {r['cached_steps_per_s']:6.1f} steps/s")
    print(f"  E + planner every step   : {r['no_cache_steps_per_s']:6.1f} steps/s   ({r['speedup']:.2f}x)")
    return r


def report_control(c: BenchConfig) -> dict | None:
    if not (Path(c.policy_run) / "weights.pt").is_file():
        print(
            f"control skipped: no trained policy in {c.policy_run} (python train_planner.py && python train_actions.py)"
        )
        return None
    r = bench_control(c.policy_run, 3)
    print(
        f"control {r['run']}: {r['control_steps_per_s']:.1f} control steps/s "
        f"({r['real_time_factor']:.1f}x the world's 10 Hz)"
    )
    return r


def report_serve(c: BenchConfig) -> dict | None:
    if not (Path(c.policy_run) / "weights.pt").is_file():
        print(f"serve skipped: no trained policy in {c.policy_run} (python train_actions.py)")
        return None
    r = bench_serve(c.policy_run, c.requests)
    print(f"serve   {r['run']}: {r['requests']} requests, batch 1, {r['threads']} thread(s)")
    for label, key in (("in process", "in_process"), ("websocket, loopback", "websocket")):
        print(f"  {label:<20}: p50 {r[key]['p50_ms']:7.2f} ms   p99 {r[key]['p99_ms']:7.2f} ms")
    print(
        f"  protocol overhead   : p50 {r['p50_ratio']:.2f}x   p99 {r['p99_ratio']:.2f}x   "
        f"(request {r['request_bytes'] / 1024:.1f} KiB, reply {r['reply_bytes'] / 1024:.1f} KiB)"
    )
    return r


def report_paper(c: BenchConfig) -> dict:
    r = bench_paper_step()
    print(
        f"paper   preset model ({r['parameters']:,} parameters), stage 0, batch 64, {r['threads']} thread(s): "
        f"{r['seconds_per_step']:.2f} s/step"
    )
    return r


REPORTS = {  # --only -> the benchmark and its printout, in the order "all" runs them (data first: every core)
    "data": report_data,
    "world": report_world,
    "infer": report_infer,
    "train": report_train,
    "control": report_control,
    "serve": report_serve,
    "paper": report_paper,
}


def parse_config(argv=None) -> BenchConfig:
    """The flags (BenchConfig), each refused with one line naming it before any benchmark runs."""
    c = flags.parse_config(BenchConfig, None, argv, __doc__.split("\n\n")[0])
    flags.check(c, FLAG_RULES)
    return c


def main(argv=None):
    c = parse_config(argv)
    all_cores = set(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None
    results = {"machine": machine(), "cores": c.cores}
    for name in [n for n in REPORTS if n != "paper"] if c.only == "all" else [c.only]:
        if name != "data" and all_cores is not None:  # every benchmark but data's on --cores cores
            os.sched_setaffinity(0, set(sorted(all_cores)[: c.cores]))
        r = REPORTS[name](c)
        if r is not None:
            results[name] = r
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
