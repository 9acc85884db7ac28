"""Takeover demonstrations from the policy's own states: DAgger for the closed loop (beyond the
paper; Ross, Gordon & Bagnell 2011, with the expert taking over as in HG-DAgger, Kelly et al. 2019).

The demonstrations show only the teleoperator's own states; in closed loop the trained policy
drifts into states they never show (a hand closed ahead of the package, an arm on its way to
a white package) and has never seen what to do there. Here the trained policy drives each
episode as in simulate.py's closed loop, the teleoperator takes over at a random frame
(conveyor.Teleoperator.take_over: from the arm's actual joints) and finishes the episode; the
episodes the operator completes are added to the task's demonstrations as a new dataset. A
takeover episode keeps its policy frames, so the phase rules label it from its start like any
other, but its windows start at the takeover (data.Demonstrations.train_from): the training
targets are the operator's actions alone. Nothing the policy observes changes (o_t).

Usage:
    python dagger.py --out runs_dagger      # PhasePlan seed 0 of runs/default: 100 takeover episodes
    python train_planner.py --runs runs_dagger && python train_actions.py --runs runs_dagger
    python simulate.py --runs runs_dagger --policy phaseplan --episodes 50 --video none
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import data
import serve
import simulate
import trainer
from conveyor import OPERATORS, PHASES, ConveyorWorld, SimulationError, WorldConfig, make_operator


@dataclass
class DaggerConfig:
    """Which takeover episodes are recorded."""

    episodes: int = 100  # takeover episodes to keep (only those the operator completes)
    seed: int = 300_000  # world seeds seed, seed + 1, ...: disjoint from the datasets' (from 0), the mixture's
    #                      (1,000,000 on), the evaluation's (100,000 on) and the noise-scale choice's (200,000 on)
    takeover: tuple = (0, 40)  # the takeover comes this many frames (uniform, inclusive) after the red package
    #                            becomes actionable (the operator's cue to start): the policy's approach, descent,
    #                            first closing (the operator's is ~2 s after the cue) and what follows a miss


PRESETS = {"tiny": DaggerConfig(episodes=2), "default": DaggerConfig(), "paper": DaggerConfig(episodes=325)}
AT_TAKEOVER = ("hand open", "hand closed, empty", "holding the red package", "holding a wrong package")


def hand_state(world: ConveyorWorld) -> str:
    """What the policy left in the hand at the takeover (AT_TAKEOVER)."""
    if world.held == 0:
        return AT_TAKEOVER[2]
    if world.held > 0:
        return AT_TAKEOVER[3]
    return AT_TAKEOVER[1] if world.hand_command > 0.5 else AT_TAKEOVER[0]


def run_takeover_episode(
    world: ConveyorWorld, policy, seed: int, takeover: int, execute_steps: int, operator: str = "human"
) -> dict:
    """One episode: `policy` drives from the start, as in simulate.run_policy_episode, until
    `takeover` frames after the red package became actionable; the operator finishes it.
    Returns the outcome and the record (run_expert_episode's columns, the operator's phase -1 on
    the policy's frames) with "takeover_frame" (None: the operator never took over)."""
    obs = world.reset(seed)
    policy.reset()
    op = make_operator(world, seed, goal="basket", operator=operator)
    rec = {"state": [], "action": [], "head": [], "wrist": [], "phase": [], "boxes": []}

    def step(action, phase: int):
        rec["state"].append(obs["state"])
        rec["action"].append(np.asarray(action, np.float32))
        rec["head"].append(obs["head"])
        rec["wrist"].append(obs["wrist"])
        rec["phase"].append(phase)
        rec["boxes"].append(world.boxes())
        return world.step(action)

    took_over, at, cue = None, None, None  # cue: the frame the red package became actionable
    while world.frame < world.cfg.max_frames and took_over is None:
        chunk, _ = policy.predict(obs)
        chunk, error = simulate.check_chunk(chunk, world.frame)
        if error:
            raise SimulationError(f"world seed {seed}: {error}")
        for h in range(min(execute_steps, len(chunk))):
            if cue is None and world.package_pos(0)[1] >= world.cfg.actionable_y:
                cue = world.frame
            # take_over changes nothing in the world: what the policy left is read after it
            if cue is not None and world.frame >= cue + takeover and op.take_over():
                took_over, at = world.frame, hand_state(world)
                break
            obs = step(chunk[h], -1)
            if world.frame >= world.cfg.max_frames:
                break
        if world.task_done() or world.red_lost():
            break  # done by the policy, or the red package lost: nothing left to demonstrate
    while took_over is not None and not op.done and world.frame < world.cfg.max_frames:
        action, phase = op.act()
        obs = step(op.executed(action), PHASES.index(phase))
    out = {"success": took_over is not None and world.task_done(), "takeover_frame": took_over, "at_takeover": at}
    out.update(seed=seed, belt_speed=world.episode.belt_speed)
    if hasattr(op, "style"):
        out["style"] = op.style.name
    out["record"] = {k: (np.stack(v) if k != "boxes" else v) for k, v in rec.items()}
    return out


def _source_episodes(src: Path, boxes: list, phases: list, meta: list):
    """The task dataset's demonstrations, unchanged, with their sidecars (write_dataset's stream)."""
    raw = data.load_lerobot_dataset(src, data.IMAGE_KEYS, "observation.state", "action")
    src_boxes, src_log, src_meta = data.read_boxes(src), data.read_phase_log(src), data.read_episode_meta(src)
    for ep in raw.episodes:
        i = ep.episode_index
        m = {k: v for k, v in src_meta[i].items() if k not in ("episode_index", "seed", "belt_speed")}
        head, wrist = (ep.images[k] for k in data.IMAGE_KEYS)
        rec = {"state": ep.state, "action": ep.action, "head": head, "wrist": wrist, "phase": src_log[i]}
        rec["boxes"] = [src_boxes[(i, t)] for t in range(len(ep))]
        out = data.recorded_episode(rec, src_meta[i]["seed"], src_meta[i]["belt_speed"], m, ep.task)
        yield data.sidecars(out, boxes, phases, meta)


def main(argv=None):
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--preset", choices=sorted(PRESETS), default="default")
    p.add_argument("--runs", type=Path, default=Path("runs"), help="where the task dataset and the policy's run are")
    p.add_argument("--policy", default="phaseplan", help="the driving policy: a method name or a run folder")
    p.add_argument("--policy-seed", type=int, default=0, help="training seed of the run to load; also its noise seed")
    p.add_argument("--out", type=Path, required=True, help="runs folder of the new dataset: <out>/<preset>/dataset")
    p.add_argument("--episodes", type=int, default=None, help="takeover episodes to keep (default: the preset's)")
    p.add_argument("--seed", type=int, default=None, help="first world seed (default: the preset's)")
    p.add_argument("--noise-scale", type=float, default=serve.NOISE_SCALE, help="the policy's, as in closed loop")
    p.add_argument("--overwrite", action="store_true", help="replace an existing <out>/<preset>/dataset")
    p.add_argument("--device", default="cpu")
    args = p.parse_args(argv)
    cfg = dataclasses.replace(
        PRESETS[args.preset],
        **{k: v for k, v in (("episodes", args.episodes), ("seed", args.seed)) if v is not None},
    )
    # Every flag and file is checked before anything is recorded or written.
    if cfg.episodes < 1:
        raise SimulationError(f"--episodes must be >= 1, got {cfg.episodes}")
    src = args.runs / args.preset / "dataset"
    dst = args.out / args.preset / "dataset"
    if not (src / data.EPISODES_FILE).is_file():
        raise data.DatasetError(f"{src}: no task dataset recorded by data.py here (run python data.py first)")
    if dst.resolve() == src.resolve():
        raise SimulationError(f"--out {args.out}: the new dataset would replace its own source {src}")
    if dst.exists() and any(dst.iterdir()) and not args.overwrite:
        raise data.DatasetError(f"refusing to overwrite {dst}: it exists (pass --overwrite to replace it)")
    operator = data.dataset_operator(src)
    if operator not in OPERATORS:
        raise data.DatasetError(f"{src}: recorded by operator {operator!r}, not one of {OPERATORS}")
    try:
        serve.check_noise_scale(args.noise_scale)
    except serve.ServeError as err:
        raise SimulationError(str(err)) from None
    world_cfg = WorldConfig()
    policy = simulate.TrainedPolicy(
        serve.run_folder(args.policy, args.runs, args.preset, args.policy_seed),
        world_cfg,
        seed=args.policy_seed,
        device=args.device,
        noise_scale=args.noise_scale,
    )
    execute_steps = simulate.closed_loop_horizon(None, policy)
    world = ConveyorWorld(world_cfg)
    rng = np.random.default_rng([cfg.seed, 23])
    boxes, phases, meta, results = [], [], [], []
    t0 = time.time()

    def episodes():
        from tqdm import tqdm

        yield from _source_episodes(src, boxes, phases, meta)
        bar = tqdm(total=cfg.episodes, desc="takeover episodes", unit="ep")
        seed = cfg.seed
        while sum(r["success"] for r in results) < cfg.episodes:
            if seed >= cfg.seed + 10 * cfg.episodes + 10:
                raise SimulationError(
                    f"the operator completed only {sum(r['success'] for r in results)} of {len(results)} takeovers"
                )
            k = int(rng.integers(cfg.takeover[0], cfg.takeover[1] + 1))
            r = run_takeover_episode(world, policy, seed, k, execute_steps, operator)
            rec = r.pop("record")
            results.append(r)
            seed += 1
            if not r["success"]:
                continue
            bar.update()
            info = {
                "operator": operator,
                **({"style": r["style"]} if "style" in r else {}),
                "takeover_frame": r["takeover_frame"],
                "takeover_policy": policy.name,
            }
            ep = data.recorded_episode(rec, r["seed"], r["belt_speed"], info, world_cfg.instruction)
            yield data.sidecars(ep, boxes, phases, meta)
        bar.close()

    dst.parent.mkdir(parents=True, exist_ok=True)
    data.write_dataset(dst, episodes(), "image", boxes, phases, meta)
    kept = [r for r in results if r["success"]]
    summary = {
        "policy": policy.name,
        "noise_scale": args.noise_scale,
        "execute_steps": execute_steps,
        "config": dataclasses.asdict(cfg),
        "source_episodes": len(meta) - len(kept),
        "takeover_episodes": len(kept),
        "tried": len(results),
        "never_taken_over": sum(r["takeover_frame"] is None for r in results),
        "at_takeover": {s: sum(r["at_takeover"] == s for r in kept) for s in AT_TAKEOVER},
        "episodes": results,
        "wall_time_s": time.time() - t0,
    }
    (dst.parent / "dagger.json").write_text(json.dumps(summary, indent=2, default=float))
    print(
        f"{dst}: {summary['source_episodes']} demonstrations + {len(kept)} takeover episodes "
        f"({len(results)} tried, {summary['never_taken_over']} never taken over) from {policy.name}"
    )
    print("at the takeover: " + ", ".join(f"{s} {n}" for s, n in summary["at_takeover"].items()))
    return summary


if __name__ == "__main__":
    try:
        main()
    except (SimulationError, trainer.StageError, data.DatasetError) as err:
        sys.exit(f"error: {err}")
