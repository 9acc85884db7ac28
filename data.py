"""Demonstration data for PhasePlan: recorded episodes, phase labels, preprocessing, H-step
windows (paper Sec. 2.1, 3.1).

  * generate_dataset        the teleoperator's episodes (conveyor.py; human model or scripted) as a
                            LeRobot v3.0 dataset (lerobot_io.py), with object boxes and the
                            operator's phase log (validation only) as sidecar files
  * write_dataset           recorded episodes and their sidecars as a dataset
  * construct_phase_labels  the four phases from boxes + hand state + joint state + rules
  * preprocess_actions      WAIT jitter removal and the WAIT -> ACT re-anchoring
  * load_demonstrations     any LeRobot dataset, labelled and preprocessed
  * split_episodes, QuantileNormalizer, WindowDataset   the position-aligned training windows
  * DataFlags               the dataset-key flags every script that reads a dataset shares

Usage:
    python data.py [--preset tiny|default|paper]   # build runs/<preset>/dataset if absent; summary
    python data.py --data PATH [--image-keys K1,K2 --state-key K --action-key K --phase-key K]
    python data.py --preset paper --check-labels   # labels vs the teleoperator's log
    python data.py --mixture                        # the base policy's pretraining mixture: tasks, episodes
    python data.py --operator scripted              # the scripted operator's data, in runs/<preset>-scripted
"""

from __future__ import annotations

import copy
import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from PIL import Image

from conveyor import MIXTURE, OPERATORS, PHASES, TASK, ConveyorWorld, Task, WorldConfig, run_expert_episode
from flags import FlagError, check, opt, parse_config
from lerobot_io import DatasetError, LeRobotData, LeRobotEpisode, load_lerobot_dataset, write_lerobot_dataset
from metrics import joint_dims

# ---- Index convention, phases, presets ------------------------------------------------------
"""
Index convention (used everywhere in this project): the chunk predicted at frame t is
A_t = (a_{t+1}, ..., a_{t+H}); position h = 1..H holds the action row recorded at frame t+h-1
and the phase label z_{t+h} of that same frame. Positions past the episode's end are invalid
(valid mask 0, padded with the last row). A window is *full* when all H positions lie inside
the episode (t <= T - H) and *cross-phase* when its valid ground-truth labels hold more than
one phase. Metrics use full windows.
"""

H = 16  # the chunk length: positions per window (phaseplan.ModelConfig.H is this one)
WAIT, ACT, RELEASE, RETURN_HOME = range(4)
IMAGE_KEYS = ("observation.images.head", "observation.images.wrist")
BOXES_FILE = "annotations/boxes.jsonl"  # per-frame object boxes
PHASE_LOG_FILE = "annotations/teleop_phase_log.validation_only.parquet"  # never a training input
EPISODES_FILE = "annotations/episodes.jsonl"  # seed and belt speed per episode
PAPER_COUNTS = {"episodes": 325, "frames": 40129, "val_windows": 3584, "val_cross_windows": 1613}


@dataclass
class DataConfig:
    """How the synthetic demonstration dataset is generated and split."""

    episodes: int = 100  # demonstrations to record (only successful ones are kept)
    seed: int = 0  # episode i is recorded from world seed `seed + i` (+ skips)
    image_size: int = WorldConfig.image_size  # head and wrist image size
    image_storage: str = "image"  # "image" (PNG in parquet) or "video" (AV1 mp4 per camera)
    val_fraction: float = 0.1  # episode-level validation split
    split_seed: int = 0  # fixes which episodes are validation
    workers: int = 2  # processes recording episodes in parallel
    mixture_episodes: int = 360  # episodes of the pretraining mixture (conveyor.MIXTURE), shared out by task.share
    operator: str = "human"  # who demonstrates (conveyor.OPERATORS): the human operator model, or "scripted"


PRESETS = {
    "tiny": DataConfig(episodes=6, mixture_episodes=10),  # tests: seconds (one episode per mixture task)
    "default": DataConfig(),  # the main job
    "paper": DataConfig(episodes=325, mixture_episodes=1000),  # the paper's scale: 325 episodes, ~40k frames
}
MIXTURE_SEED = 1_000_000  # mixture task k records from world seeds MIXTURE_SEED + 10,000 k + i (disjoint from all)


def mixture_plan(cfg: DataConfig) -> list[tuple[Task, int, int]]:
    """(task, episodes, first world seed) per task of the pretraining mixture."""
    share = np.array([t.share for t in MIXTURE])
    counts = np.maximum(1, np.round(cfg.mixture_episodes * share / share.sum())).astype(int)
    return [(t, int(n), MIXTURE_SEED + 10_000 * k) for k, (t, n) in enumerate(zip(MIXTURE, counts))]


def preset_folder(runs: str | Path, preset: str, operator: str = "human") -> Path:
    """Where a preset's datasets and runs live: <runs>/<preset> on the human operator's data,
    <runs>/<preset>-scripted on the scripted operator's (--operator scripted)."""
    return Path(runs) / (preset if operator == "human" else f"{preset}-{operator}")


def dataset_operator(root: str | Path) -> str | None:
    """The operator that recorded a dataset made by data.py (annotations/episodes.jsonl), else None."""
    file = Path(root) / EPISODES_FILE
    if not file.is_file():
        return None
    with open(file) as f:
        first = f.readline()
    return json.loads(first).get("operator") if first.strip() else None


# ---- Generation: the teleoperator's episodes as a LeRobot dataset ---------------------------


def _record(args) -> dict | None:
    """Worker: one teleoperated episode of `task` at world seed `seed` (None if the operator failed)."""
    seed, image_size, task, operator = args
    key = (image_size, task)
    world = _WORLDS.get(key) or _WORLDS.setdefault(key, ConveyorWorld(task.world_config(image_size)))
    r = run_expert_episode(world, seed, record=True, goal=task.goal, operator=operator)
    if not r["success"]:
        return None
    rec = r["record"]
    # who demonstrated (and in which style); the mixture's episodes also say which task they are and
    # whether a red package was ever in the basket
    meta = {"operator": operator, **({"style": r["style"]} if "style" in r else {})}
    if task != TASK:
        meta |= {"task": task.name, "red_in_basket_frames": int(rec["red_in_basket"].sum())}
    # sidecars() moves seed, belt speed, meta, boxes and phase log to the sidecar files; the rest are LeRobot columns
    ep = {"seed": seed, "belt_speed": r["belt_speed"], "meta": meta, "boxes": rec["boxes"]}
    ep["teleop_phase"] = rec["phase"]
    ep |= {"task": task.instruction, "observation.state": rec["state"], "action": rec["action"]}
    return ep | {IMAGE_KEYS[0]: rec["head"], IMAGE_KEYS[1]: rec["wrist"]}


_WORLDS: dict = {}  # one world per task and worker process


def generate_dataset(
    root: str | Path, cfg: DataConfig, overwrite: bool = False, progress: bool = True, mixture: bool = False
) -> Path:
    """Record `cfg.episodes` successful teleoperator episodes of the task (with `mixture`: the
    pretraining mixture's, mixture_plan) into a LeRobot v3.0 dataset at `root`, with the object
    boxes and the operator's phase log as sidecar files. Each task keeps the first successful
    episodes of its world seeds in order."""
    import multiprocessing as mp

    from tqdm import tqdm

    root = Path(root)
    if root.exists() and any(root.iterdir()) and not overwrite:
        raise DatasetError(f"refusing to overwrite {root}: it exists (pass --overwrite to replace it)")
    if cfg.operator not in OPERATORS:
        raise DatasetError(f"operator must be one of {OPERATORS}, got {cfg.operator!r}")
    plan = mixture_plan(cfg) if mixture else [(TASK, cfg.episodes, cfg.seed)]
    total = sum(n for _, n, _ in plan)
    boxes, phases, meta = [], [], []

    def episodes():
        # "spawn": a forked child would inherit the parent's OpenGL context and threads, and can hang.
        ctx = mp.get_context("spawn")
        bar = tqdm(total=total, desc="recording episodes", unit="ep", disable=not progress)
        with ctx.Pool(max(1, cfg.workers)) as pool:
            for task, n, seed0 in plan:
                kept, seed = 0, seed0
                while kept < n and seed < seed0 + 10 * n + 10:  # rounds of the seeds still needed, in order
                    need = n - kept
                    jobs = range(seed, seed + need)
                    args = [(s, cfg.image_size, task, cfg.operator) for s in jobs]
                    seed += need
                    for ep in pool.imap(_record, args, chunksize=1):  # ordered: same dataset every run
                        if ep is None:
                            continue
                        kept += 1
                        bar.update()
                        yield sidecars(ep, boxes, phases, meta)
                if kept < n:
                    raise DatasetError(f"the teleoperator succeeded on only {kept} of {n} episodes of {task.name}")
        bar.close()

    return write_dataset(root, episodes(), cfg.image_storage, boxes, phases, meta)


def sidecars(ep: dict, boxes: list, phases: list, meta: list) -> dict:
    """A recorded episode (as _record returns it) -> its LeRobot columns; its seed, belt speed and
    meta, boxes and operator phase log go to the sidecar lists of write_dataset."""
    e = len(meta)
    meta.append({"episode_index": e, "seed": ep.pop("seed"), "belt_speed": ep.pop("belt_speed"), **ep.pop("meta")})
    boxes.extend({"episode_index": e, "frame_index": t, "objects": objs} for t, objs in enumerate(ep.pop("boxes")))
    phases.append(ep.pop("teleop_phase"))
    return ep


def write_dataset(root: Path, episodes, storage: str, boxes: list, phases: list, meta: list) -> Path:
    """Write `episodes` (the LeRobot columns of each, streamed) as a LeRobot v3.0 dataset at `root`
    (`storage`: image or video), replacing it, with its sidecars: `boxes` (per-frame records),
    `phases` (per episode the operator's log) and `meta` (per episode), which the stream fills."""

    def annotations(folder: Path) -> None:  # once every episode is written, before the dataset is in place
        (folder / "annotations").mkdir()
        (folder / BOXES_FILE).write_text("".join(json.dumps(rec) + "\n" for rec in boxes))
        (folder / EPISODES_FILE).write_text("".join(json.dumps(m) + "\n" for m in meta))
        ep_col = np.concatenate([np.full(len(p), i) for i, p in enumerate(phases)])
        fr_col = np.concatenate([np.arange(len(p)) for p in phases])
        log = {"episode_index": ep_col, "frame_index": fr_col, "teleop_phase": np.concatenate(phases).astype(np.int64)}
        pq.write_table(pa.table(log), folder / PHASE_LOG_FILE)

    return write_lerobot_dataset(root, episodes, fps=10, image_storage=storage, overwrite=True, sidecars=annotations)


def read_boxes(root: str | Path) -> dict[tuple[int, int], list[dict]]:
    """The box sidecar: (episode_index, frame_index) -> objects [{label, id, bbox, visible}]."""
    path = Path(root) / BOXES_FILE
    if not path.is_file():
        raise DatasetError(f"{path} not found: phase labels need per-frame object boxes there (or --phase-key)")
    return _read_records(path, "box", lambda r: ((int(r["episode_index"]), int(r["frame_index"])), r["objects"]))


def read_episode_meta(root: str | Path) -> dict[int, dict]:
    """episode_index -> the episode's record in EPISODES_FILE (seed, belt speed, operator, ...);
    empty for a dataset without the file."""
    path = Path(root) / EPISODES_FILE
    return _read_records(path, "episode", lambda r: (int(r["episode_index"]), r)) if path.is_file() else {}


def _read_records(path: Path, what: str, entry) -> dict:
    """A JSON-lines sidecar as a dict of `entry(record) -> (key, value)`; a malformed line is named."""
    out = {}
    for n, line in enumerate(path.read_text().splitlines(), 1):
        try:
            key, value = entry(json.loads(line))
            out[key] = value
        except (json.JSONDecodeError, KeyError, TypeError, ValueError) as err:
            raise DatasetError(f"{path}, line {n}: malformed {what} record ({err})") from None
    return out


def read_phase_log(root: str | Path) -> dict[int, np.ndarray]:
    """The teleoperator's own phase per frame: for *validating* the label construction only."""
    path = Path(root) / PHASE_LOG_FILE
    if not path.is_file():
        raise DatasetError(f"{path} not found (only datasets generated here have a teleoperator log)")
    t = pq.read_table(path).to_pydict()
    out: dict[int, list] = {}
    for e, f, p in zip(t["episode_index"], t["frame_index"], t["teleop_phase"]):
        out.setdefault(e, []).append((f, p))
    return {e: np.array([p for _, p in sorted(v)], np.int64) for e, v in out.items()}


def episode_boxes(boxes: dict, root: str | Path, ep: LeRobotEpisode) -> list[list[dict]]:
    """The objects of every frame of `ep` in the box sidecar `boxes` (read_boxes); a missing frame is named."""
    missing = [t for t in range(len(ep)) if (ep.episode_index, t) not in boxes]
    if missing:
        raise DatasetError(f"{Path(root) / BOXES_FILE}: no boxes for episode {ep.episode_index}, frame {missing[0]}")
    return [boxes[(ep.episode_index, t)] for t in range(len(ep))]


# ---- The belt speed, from the boxes (what the expert reads beyond the paper's o_t) ---------------

PACKAGE_LABELS = ("target_package", "package")  # the boxes belt_speed follows


def belt_speed(frames: list[list[dict]], size: tuple[int, int], fps: float) -> float:
    """One episode's belt speed in head-view widths per second from its boxes (episode_boxes): the length of
    the median frame-to-frame shift of the packages' box centres, over the packages boxed in two frames in a
    row and clear of the image's edges (an edge clips a box and slows its centre); size (width, height) of
    the image the boxes are in. 0 when no package is boxed so twice in a row (no belt seen moving)."""
    W, Hgt = size
    inside = lambda b: b[0] > 0 and b[1] > 0 and b[2] < W and b[3] < Hgt  # noqa: E731
    shifts = []  # (n, 2) pixels per frame
    for before, after in zip(frames, frames[1:]):
        seen = {o["id"]: o["bbox"] for o in before if o["label"] in PACKAGE_LABELS and o.get("bbox")}
        for o in after:
            a, b = seen.get(o["id"]), o.get("bbox") if o["label"] in PACKAGE_LABELS else None
            if a and b and inside(a) and inside(b):
                shifts.append(((b[0] + b[2] - a[0] - a[2]) / 2, (b[1] + b[3] - a[1] - a[3]) / 2))
    if not shifts:
        return 0.0
    return float(np.linalg.norm(np.median(np.array(shifts), 0)) * fps / W)


def episode_speeds(root: str | Path, data: LeRobotData, head_key: str) -> list[float]:
    """belt_speed of every episode, in the images as stored (before any resize); 0 for all without boxes."""
    if not (Path(root) / BOXES_FILE).is_file():
        return [0.0] * len(data.episodes)
    boxes = read_boxes(root)
    sizes = [ep.images[head_key].shape[2:0:-1] for ep in data.episodes]  # (width, height) of (T, h, w, 3)
    return [belt_speed(episode_boxes(boxes, root, ep), wh, data.fps) for ep, wh in zip(data.episodes, sizes)]


# ---- Phase labels (Sec. 3.1): boxes + hand state + joint state + temporal rules -------------


@dataclass(frozen=True)
class LabelRules:
    """Thresholds of the label construction (defaults fit 10 Hz joint-position data)."""

    min_wait: int = 3  # WAIT lasts at least this many frames
    onset_frames: int = 3  # R1: motion must persist this long to count as onset
    tremor_factor: float = 3.0  # R1: onset speed > this x the operator's tremor speed
    min_onset_speed: float = 0.03  # R1: ... and at least this (rad / frame)
    holding: tuple = (0.1, 0.9)  # R2: hand closure strictly inside this range = holding
    open_drop: float = 0.05  # R2: a closure drop larger than this = the hand opens
    min_release: int = 3  # R3: RELEASE lasts at least this many frames
    rest_speed: float = 1e-3  # R3: joint speed below this = the arm is at rest


def _visible_box(objects: list[dict], label: str):
    found = (o["bbox"] for o in objects if o.get("label") == label and o.get("visible") and o.get("bbox") is not None)
    return next(found, None)


def _overlap(a, b) -> bool:
    return a is not None and b is not None and min(a[2], b[2]) > max(a[0], b[0]) and min(a[3], b[3]) > max(a[1], b[1])


def construct_phase_labels(
    state: np.ndarray, boxes: list[list[dict]], rules: LabelRules = LabelRules()
) -> tuple[np.ndarray, str]:
    """Phase label per frame of one episode, from its joint state, hand state and head-camera
    boxes. Returns (labels (T,) int64, status); status is "ok" or says which rule found nothing
    (the labels then hold the phases found so far, the rest as the last phase found).

    A label at frame t names the phase of the action sent at t; that action shows in the state
    at t+1, so a change first seen in the state at t+1 starts the new phase at t.

    R1  WAIT -> ACT: find sustained motion, the first frame (after `min_wait`) from which the
        joint speed |q_{t+1} - q_t| stays above max(tremor_factor x tremor, min_onset_speed)
        for `onset_frames` frames (tremor = 95th percentile of the speed over the first 10
        frames); then walk back over the slow start of that motion: earlier steps whose
        component along the motion's direction exceeds tremor_factor x the tremor's spread
        along it (the operator accelerates; the tremor has no preferred direction).
    R2  ACT -> RELEASE: after a grasp (hand closure inside `holding` for 3 frames while the
        gripper box overlaps the target-package box), the first frame whose next closure drops
        by more than `open_drop` while the gripper box overlaps the basket box.
    R3  RELEASE -> RETURN_HOME: at least `min_release` frames into RELEASE, once the arm has come
        to rest (speed < rest_speed), the first frame whose next speed exceeds
        max(3 x the resting speed, 2e-4).
    RETURN_HOME lasts to the end of the episode.
    """
    T = len(state)
    q, c = state[:, :7].astype(np.float64), state[:, 7].astype(np.float64)  # (T, 7), (T,)
    speed = np.r_[0.0, np.linalg.norm(np.diff(q, axis=0), axis=1)]  # speed[t] = |q_t - q_{t-1}|
    labels = np.full(T, WAIT, np.int64)
    # R1: motion onset.
    tremor = np.percentile(speed[1:11], 95) if T > 11 else 0.0
    fast = speed > max(rules.tremor_factor * tremor, rules.min_onset_speed)
    n = rules.onset_frames
    t_on = next((t for t in range(rules.min_wait + 1, T - n + 1) if fast[t : t + n].all()), None)
    if t_on is None:
        return labels, "R1 found no motion onset: all WAIT"
    # ... then back to where it began: earlier steps that still move along the motion's
    # direction by more than `tremor_factor` x the tremor's spread along that direction.
    step = np.diff(q, axis=0, prepend=q[:1])  # step[t] = q_t - q_{t-1}
    u = q[min(t_on + n, T - 1)] - q[t_on - 1]
    u /= np.linalg.norm(u) + 1e-12  # (7,) motion direction
    spread = np.std(step[1:11] @ u) if T > 11 else 0.0
    while t_on - 1 > rules.min_wait and step[t_on - 1] @ u > rules.tremor_factor * spread:
        t_on -= 1
    labels[t_on - 1 :] = ACT
    # R2: grasp, then the hand opens over the basket.
    gripper = [_visible_box(b, "gripper") for b in boxes]
    target = [_visible_box(b, "target_package") for b in boxes]
    basket = [_visible_box(b, "basket") for b in boxes]
    hold = (c > rules.holding[0]) & (c < rules.holding[1])
    t_grasp = next((t for t in range(t_on, T - 2) if hold[t : t + 3].all() and _overlap(gripper[t], target[t])), None)
    if t_grasp is None:
        return labels, "R2 found no grasp of the target: WAIT then ACT"
    t_open = next(
        (t for t in range(t_grasp, T - 1) if c[t + 1] < c[t] - rules.open_drop and _overlap(gripper[t], basket[t])),
        None,
    )
    if t_open is None:
        return labels, "R2 found no release over the basket: WAIT then ACT"
    labels[t_open:] = RELEASE
    # R3: rest, then the return motion starts.
    t_rest = next((t for t in range(t_open + rules.min_release, T) if speed[t] < rules.rest_speed), None)
    if t_rest is None:
        return labels, "R3 found no rest after the release: RELEASE to the end"
    eps = max(3.0 * float(np.median(speed[t_rest : t_rest + 2])), 2e-4)
    t_move = next((t for t in range(t_rest + 1, T) if speed[t] > eps), None)
    if t_move is None:
        return labels, "R3 found no return motion: RELEASE to the end"
    labels[t_move - 1 :] = RETURN_HOME
    return labels, "ok"


def label_agreement(labels: dict[int, np.ndarray], reference: dict[int, np.ndarray], tol: int = 1) -> dict:
    """Frame agreement and boundary accuracy (|frame difference| <= tol) of constructed labels
    against a reference (the teleoperator's log)."""
    agree = total = hit = boundaries = 0
    for e, ref in reference.items():
        lab = labels[e]
        agree += int((lab == ref).sum())
        total += len(ref)
        for k in range(1, len(PHASES)):  # the first frame of each phase after WAIT
            if (ref == k).any():
                boundaries += 1
                hit += int((lab == k).any() and abs(int(np.argmax(lab == k)) - int(np.argmax(ref == k))) <= tol)
    out = {"frame_agreement": agree / max(total, 1), "boundaries_within_tol": hit / max(boundaries, 1)}
    return out | {"tolerance_frames": tol, "frames": total, "boundaries": boundaries}


BOX_LABELS = ("target_package", "gripper", "basket")  # the regions box-level supervision attends to


def box_token_masks(root: str | Path, demos: Demonstrations, grid: int, labels=BOX_LABELS) -> list[np.ndarray]:
    """Per episode (T, grid * grid) bool: which tokens of the head image's grid x grid token map
    (row-major, as the encoder flattens it) overlap a visible box of `labels` at frame t, from the
    box sidecar (boxes in the stored image's pixels, mapped through resize_with_pad's scale and
    padding when the model reads another size). Token (i, j) covers pixels [j c, (j + 1) c) x
    [i c, (i + 1) c), c = size / grid; it is inside when it overlaps a box with positive area."""
    boxes = read_boxes(root)
    key = demos.image_keys[0]
    h, w = demos.data.info["features"][key]["shape"][:2]  # as stored
    size = demos.episodes[0].images[key].shape[1] if demos.episodes else w  # as the model reads it
    scale = size / max(h, w)
    top, left = (size - max(1, round(h * scale))) // 2, (size - max(1, round(w * scale))) // 2
    edges = np.arange(grid + 1) * size / grid  # (grid + 1,) cell borders in pixels
    out = []
    for ep in demos.episodes:
        masks = np.zeros((len(ep), grid, grid), bool)
        for t, objects in enumerate(episode_boxes(boxes, root, ep)):
            for o in objects:
                if o.get("label") in labels and o.get("visible") and o.get("bbox") is not None:
                    x1, y1, x2, y2 = (np.asarray(o["bbox"], float) * scale) + [left, top, left, top]
                    cols = (edges[1:] > x1) & (edges[:-1] < x2)  # (grid,)
                    rows = (edges[1:] > y1) & (edges[:-1] < y2)  # (grid,)
                    masks[t] |= rows[:, None] & cols[None, :]
        out.append(masks.reshape(len(ep), grid * grid))
    return out


# ---- Preprocessing (Sec. 3.1) ---------------------------------------------------------------


def preprocess_actions(action: np.ndarray, labels: np.ndarray, blend: int = 5, hand: int | None = -1) -> np.ndarray:
    """Remove the operator's tremor from stationary WAIT segments and re-anchor WAIT -> ACT.

    1. Inside each WAIT segment the joint targets are replaced by their median (the pose the
       operator was holding): the spread inside WAIT becomes 0.
    2. The ACT motion that follows started from the last *jittered* target, so it is shifted by
       delta = anchor - a_raw[last WAIT frame], with a weight that falls smoothly from 1 to 0
       over `blend` frames (raised cosine): no jump at the boundary, and the motion is unchanged
       after the blend. The hand command (dimension `hand`; None: there is none) is never changed.
    Returns the processed (T, d_a) actions; every method trains on these.
    """
    J = joint_dims(action.shape[1], hand)  # the joint-target dimensions
    out = action.astype(np.float32).copy()
    T = len(out)
    t = 0
    while t < T:
        if labels[t] != WAIT:
            t += 1
            continue
        end = t
        while end < T and labels[end] == WAIT:
            end += 1
        anchor = np.median(action[t:end, J], axis=0)  # (|J|,) joint targets
        out[t:end, J] = anchor
        if end < T and labels[end] == ACT:
            delta = anchor - action[end - 1, J]  # (|J|,)
            k = np.arange(min(blend, T - end))
            w = 0.5 * (1 + np.cos(np.pi * (k + 1) / (blend + 1)))  # (k,) from ~1 down to ~0
            out[end : end + len(k), J] += w[:, None] * delta
        t = end
    return out


# ---- Images: any size to the model's square input ---------------------------------------------


def resize_with_pad(images: np.ndarray, size: int) -> np.ndarray:
    """(..., h, w, 3) uint8 -> (..., size, size, 3) uint8, openpi's way: scale the longer side to
    `size` keeping the aspect ratio (bilinear), then pad the shorter side with black, centred.
    Images already size x size pass through unchanged."""
    images = np.asarray(images)
    if images.ndim < 3 or images.shape[-1] != 3 or images.dtype != np.uint8:
        raise ValueError(f"expected (..., h, w, 3) uint8 images, got {images.dtype} {images.shape}")
    h, w = images.shape[-3:-1]
    if (h, w) == (size, size):
        return images
    scale = size / max(h, w)
    nh, nw = max(1, round(h * scale)), max(1, round(w * scale))
    top, left = (size - nh) // 2, (size - nw) // 2
    flat = images.reshape(-1, h, w, 3)
    out = np.zeros((len(flat), size, size, 3), np.uint8)
    for n, img in enumerate(flat):
        out[n, top : top + nh, left : left + nw] = np.asarray(Image.fromarray(img).resize((nw, nh), Image.BILINEAR))
    return out.reshape(*images.shape[:-3], size, size, 3)


# ---- Demonstrations: loaded, labelled, processed --------------------------------------------


@dataclass(frozen=True)
class DataKeys:
    """Which features of a LeRobot dataset the pipeline reads, and how (the defaults are this
    project's own datasets). Every stage records them in split.json and config.json."""

    image_keys: tuple = IMAGE_KEYS  # head and wrist camera features (image or video)
    state_key: str = "observation.state"  # robot state, unnormalized
    action_key: str = "action"  # actions, unnormalized
    phase_key: str = ""  # a per-frame phase column; '' = construct labels from the box sidecar
    phase_names: str = ""  # value:PHASE pairs mapping the column's values ('' = PHASES names, or 0..K-1)
    hand_dim: int | None = -1  # the action dimension of the binary hand command; None: no hand
    image_size: int = 0  # the model's square input side (images are resized with padding); 0 = as stored

    def to_json(self) -> dict:
        return json.loads(json.dumps(dataclasses.asdict(self)))

    @classmethod
    def from_json(cls, d: dict) -> "DataKeys":
        return cls(**{**d, "image_keys": tuple(d["image_keys"])})


@dataclass
class DataFlags:
    """The dataset-key flags of every script that reads a dataset: which features it reads, and how.
    '' (0) = the default, DataKeys'; a stage takes what its split.json recorded before the default."""

    image_keys: str = opt("", "head,wrist camera features (default observation.images.head,observation.images.wrist)")
    state_key: str = opt("", "robot-state feature (default observation.state)")
    action_key: str = opt("", "action feature (default action)")
    phase_key: str = opt("", "a per-frame phase column (default: labels constructed from annotations/boxes.jsonl)")
    phase_names: str = opt("", "value:PHASE pairs mapping the phase column's values, e.g. reach:ACT,drop:RELEASE")
    hand_dim: str = opt("", "action dimension of the binary hand command: last (default), none, or an index")
    image_size: int = opt(0, "model input side, images resized with padding (0 = as stored if square, else preset's)")


def given_keys(cfg) -> dict:
    """The DataFlags fields that `cfg` sets (not '' or 0), as DataKeys values: the image keys split at
    the commas, the hand dimension parsed (parse_hand_dim)."""
    given = {f.name: getattr(cfg, f.name) for f in dataclasses.fields(DataFlags)}
    given = {f: v for f, v in given.items() if v}
    if "image_keys" in given:
        given["image_keys"] = tuple(given["image_keys"].split(","))
    if "hand_dim" in given:
        given["hand_dim"] = parse_hand_dim(given["hand_dim"])
    return given


def parse_hand_dim(text: str) -> int | None:
    """--hand-dim: 'last' (the default), 'none', or an action dimension (negative counts from the end)."""
    if text in ("last", ""):
        return -1
    if text == "none":
        return None
    try:
        return int(text)
    except ValueError:
        raise DatasetError(f"--hand-dim must be 'last', 'none' or an integer, got {text!r}") from None


def phase_index_map(values, phase_names: str) -> dict:
    """The value -> phase index map of a phase column: from `phase_names` ("value:PHASE,..." with
    PHASE a name of PHASES or an index), else by PHASES name (strings, any case) or as indices."""
    if phase_names:
        out = {}
        for pair in phase_names.split(","):
            value, _, phase = pair.rpartition(":")
            key = phase.strip().upper()
            index = PHASES.index(key) if key in PHASES else int(phase) if phase.strip().isdigit() else None
            if not value or index is None or not 0 <= index < len(PHASES):
                raise DatasetError(f"--phase-names: {pair!r} is not value:PHASE with PHASE one of {', '.join(PHASES)}")
            out[value.strip()] = index
        return out
    if np.asarray(values).dtype.kind in "OSU":  # a column of strings
        return {name: k for k, name in enumerate(PHASES)} | {name.lower(): k for k, name in enumerate(PHASES)}
    return {k: k for k in range(len(PHASES))}


def map_phases(column: np.ndarray, mapping: dict, where: str, episode: int, phase_key: str) -> np.ndarray:
    """(T,) stored phase values -> (T,) int64 indices; a value outside the map names its frame.
    Each distinct value is looked up once (a column holds a handful of them)."""
    values, inverse = np.unique(np.asarray(column), return_inverse=True)  # (V,), (T,)
    index = np.empty(len(values), np.int64)
    for j, v in enumerate(values):
        key = v.decode() if isinstance(v, bytes) else v.item() if isinstance(v, np.generic) else v
        if isinstance(key, float) and key.is_integer():
            key = int(key)
        if key not in mapping and str(key) not in mapping:
            known = ", ".join(map(str, dict.fromkeys(mapping)))
            raise DatasetError(
                f"{where}: episode {episode}, frame {int(np.argmax(inverse == j))}: {phase_key} = {key!r} is not "
                f"a phase (known: {known}; map other values with --phase-names value:PHASE,...)"
            )
        index[j] = mapping[key] if key in mapping else mapping[str(key)]
    return index[inverse.reshape(-1)]


@dataclass
class Demonstrations:
    """A dataset ready for windows: per episode, images, state, processed actions and labels."""

    data: LeRobotData
    labels: list[np.ndarray]  # per episode (T,) int64 phase labels
    actions: list[np.ndarray]  # per episode (T, d_a) processed actions
    label_status: list[str]  # per episode: "ok", a rule's note, or the phase column used
    image_keys: tuple
    keys: DataKeys = DataKeys()
    speed: list[float] | None = None  # per episode the belt speed from the boxes (belt_speed), or zeros

    @property
    def episodes(self) -> list[LeRobotEpisode]:
        return self.data.episodes

    @property
    def fps(self) -> float:
        return self.data.fps


NO_LABELS = f"phase labels need a per-frame phase column (--phase-key) or boxes in {BOXES_FILE} (docs/own_data.md)"


def resize_cameras(data: LeRobotData, size: int) -> LeRobotData:
    """Every camera of every episode resized with padding to size x size (resize_with_pad); 0: as stored."""
    for ep in data.episodes if size else []:
        for k in ep.images:
            ep.images[k] = resize_with_pad(ep.images[k], size)  # (T, S, S, 3)
    return data


def load_demonstrations(
    root: str | Path, keys: DataKeys = DataKeys(), rules: LabelRules = LabelRules(), n_phases: int = len(PHASES)
) -> Demonstrations:
    """Load any LeRobot dataset and attach phase labels and processed actions. Labels come from
    the `keys.phase_key` column when given (mapped by `keys.phase_names`), otherwise from the box
    sidecar (construct_phase_labels). With `keys.image_size`, every camera is resized with
    padding to that square side. The re-anchoring blend lasts 0.5 s at the dataset's fps."""
    data = load_lerobot_dataset(root, tuple(keys.image_keys), keys.state_key, keys.action_key, keys.phase_key or None)
    d_a = {ep.action.shape[1] for ep in data.episodes}
    if keys.hand_dim is not None and d_a and not -min(d_a) <= keys.hand_dim < min(d_a):
        raise DatasetError(f"--hand-dim {keys.hand_dim} is outside the {min(d_a)} dimensions of {keys.action_key}")
    for ep in data.episodes:
        if ep.state.shape[1] < 8 and not keys.phase_key:
            raise DatasetError(
                f"{root}: episode {ep.episode_index}: {keys.state_key} has width {ep.state.shape[1]}; "
                f"label construction needs 7 joints + hand state (or pass --phase-key)"
            )
    speed = episode_speeds(root, data, keys.image_keys[0])
    resize_cameras(data, keys.image_size)
    labels, status = [], []
    if keys.phase_key:
        mapping = phase_index_map(data.episodes[0].phase if data.episodes else [], keys.phase_names)
        for ep in data.episodes:
            lab = map_phases(ep.phase, mapping, str(Path(root)), ep.episode_index, keys.phase_key)
            if (lab >= n_phases).any():
                raise DatasetError(
                    f"{root}: episode {ep.episode_index}: {keys.phase_key} maps to phase "
                    f"{int(lab.max())}, outside 0..{n_phases - 1}"
                )
            labels.append(lab)
            status.append(f"column {keys.phase_key}")
    else:
        if not (Path(root) / BOXES_FILE).is_file():
            raise DatasetError(f"{root}: {NO_LABELS}")
        boxes = read_boxes(root)
        for ep in data.episodes:
            lab, st = construct_phase_labels(ep.state, episode_boxes(boxes, root, ep), rules)
            labels.append(lab)
            status.append(st)
    blend = max(1, round(0.5 * data.fps))  # 5 frames at 10 Hz
    actions = [preprocess_actions(ep.action, lab, blend, keys.hand_dim) for ep, lab in zip(data.episodes, labels)]
    return Demonstrations(data, labels, actions, status, tuple(keys.image_keys), keys, speed)


def load_unlabelled(root: str | Path, keys: DataKeys = DataKeys()) -> Demonstrations:
    """A dataset without phases (the pretraining mixture, or one with neither boxes nor a phase
    column): the recorded actions as they are (the task's preprocessing needs phases) and label
    -1 on every frame. Enough for the base policy's L_flow, which reads no phase."""
    raw = load_lerobot_dataset(root, tuple(keys.image_keys), keys.state_key, keys.action_key)
    speed = episode_speeds(root, raw, keys.image_keys[0])
    resize_cameras(raw, keys.image_size)
    labels = [np.full(len(ep), -1, np.int64) for ep in raw.episodes]  # -1: no phase
    actions, status = [ep.action for ep in raw.episodes], ["no labels"] * len(labels)
    return Demonstrations(raw, labels, actions, status, tuple(keys.image_keys), keys, speed)


def phase_position_counts(demos: Demonstrations, episodes: list[int], H: int, K: int) -> np.ndarray:
    """(K,) how many valid positions of the training windows carry each phase label: frame j of an
    episode is position h of the windows t = j - h + 1 >= 0, so it counts min(j, H - 1) + 1 times."""
    counts = np.zeros(K, np.int64)
    for i in episodes:
        lab = demos.labels[i]
        np.add.at(counts, lab, np.minimum(np.arange(len(lab)), H - 1) + 1)
    return counts


def split_episodes(n_episodes: int, val_fraction: float = 0.1, seed: int = 0) -> dict[str, list[int]]:
    """Episode-level split fixed by `seed`: about `val_fraction` of the episodes (at least one
    when there are two or more) go to validation. Returns positions into the episode list."""
    order = np.random.default_rng(seed).permutation(n_episodes)
    n_val = min(max(int(round(val_fraction * n_episodes)), 1 if n_episodes > 1 else 0), n_episodes - 1)
    return {"train": sorted(int(i) for i in order[n_val:]), "val": sorted(int(i) for i in order[:n_val])}


# ---- Windows, normalization and the torch Dataset (Sec. 2.1) --------------------------------


@dataclass
class QuantileNormalizer:
    """pi0.5's quantile normalization of state and actions, per dimension:
    x -> (x - q01) / (q99 - q01 + 1e-6) * 2 - 1, the quantiles over the training episodes' frames."""

    q01: dict[str, np.ndarray]
    q99: dict[str, np.ndarray]

    @classmethod
    def fit(cls, demos: Demonstrations, episodes: list[int]) -> "QuantileNormalizer":
        state = np.concatenate([demos.episodes[i].state for i in episodes])  # (N, d_s)
        action = np.concatenate([demos.actions[i] for i in episodes])  # (N, d_a)
        q = lambda p: {"state": np.quantile(state, p, 0), "action": np.quantile(action, p, 0)}
        return cls(q(0.01), q(0.99))

    def normalize(self, x, key: str):
        return (x - self.q01[key]) / (self.q99[key] - self.q01[key] + 1e-6) * 2 - 1

    def unnormalize(self, x, key: str):
        return (x + 1) / 2 * (self.q99[key] - self.q01[key] + 1e-6) + self.q01[key]

    def to_json(self) -> dict:
        return {name: {k: v.tolist() for k, v in q.items()} for name, q in (("q01", self.q01), ("q99", self.q99))}

    @classmethod
    def from_json(cls, d: dict) -> "QuantileNormalizer":
        q = lambda name: {k: np.asarray(v, np.float32) for k, v in d[name].items()}
        return cls(q("q01"), q("q99"))


def window_index(demos: Demonstrations, episodes: list[int], H: int) -> np.ndarray:
    """(N, 4) int64 rows (episode position, t, full, cross) for every frame t of `episodes`."""
    rows = []
    for i in episodes:
        lab = demos.labels[i]
        T = len(lab)
        for t in range(T):
            z = lab[t : t + H]  # valid positions' labels
            rows.append((i, t, int(t + H <= T), int(len(np.unique(z)) > 1)))
    return np.asarray(rows, np.int64).reshape(-1, 4)


class WindowDataset:
    """Every frame t of the chosen episodes as one training sample (a torch-style Dataset):

    head, wrist   (3, S, S) float32 in [-1, 1]
    state         (d_s,) normalized
    actions       (H, d_a) normalized processed actions a_{t+1..t+H} (rows t..t+H-1)
    actions_raw   (H, d_a) the same, unnormalized (radians; for metrics)
    phase         (H,) int64 labels z_{t+h}; valid (H,) bool; full, cross () bool
    episode, frame, task_index
    tokens, token_mask   when a `tokenize(text) -> (ids, mask)` function is given
    box_mask      (N_v,) bool when `box_masks` are given (box-level supervision)
    head_past     (3, S, S) the head view `history` frames earlier (the first frame's before it)
    speed         () float32 the episode's belt speed from the boxes (Demonstrations.speed; 0 without)
    """

    def __init__(
        self,
        demos: Demonstrations,
        episodes: list[int],
        normalizer: QuantileNormalizer,
        H: int = H,
        tokenize=None,
        full_only: bool = False,
        box_masks: list[np.ndarray] | None = None,
        history: int = 20,
    ):
        self.demos, self.norm, self.H, self.tokenize = demos, normalizer, H, tokenize
        self.history = history
        self.box_masks = box_masks  # per episode (T, N_v) bool (box_token_masks), or None
        self.index = window_index(demos, episodes, H)
        if full_only:
            self.index = self.index[self.index[:, 2] == 1]
        tasks = sorted({ep.task for ep in demos.episodes})
        self.task_index = {t: k for k, t in enumerate(tasks)}

    def __len__(self) -> int:
        return len(self.index)

    def with_history(self, k: int) -> WindowDataset:
        """The same windows, with the head view k frames earlier: what a model of ModelConfig.history k reads."""
        if k == self.history:
            return self
        other = copy.copy(self)  # the index, the episodes and the normalizer are shared, not copied
        other.history = k
        return other

    def __getitem__(self, n: int) -> dict:
        import torch

        i, t, full, cross = (int(v) for v in self.index[n])
        ep, H = self.demos.episodes[i], self.H
        T = len(ep)
        rows = np.minimum(np.arange(t, t + H), T - 1)  # (H,) frames t .. t+H-1, padded
        valid = np.arange(t, t + H) < T  # (H,)
        raw = self.demos.actions[i][rows]  # (H, d_a) as recorded
        item = {
            "state": torch.from_numpy(self.norm.normalize(ep.state[t], "state").astype(np.float32)),
            "actions": torch.from_numpy(self.norm.normalize(raw, "action").astype(np.float32)),
            "actions_raw": torch.from_numpy(raw.astype(np.float32)),
            "phase": torch.from_numpy(self.demos.labels[i][rows]),
            "valid": torch.from_numpy(valid),
            "full": torch.tensor(bool(full)),
            "cross": torch.tensor(bool(cross)),
            "episode": torch.tensor(i),
            "frame": torch.tensor(t),
            "task_index": torch.tensor(self.task_index[ep.task]),
        }
        for key, name in zip(self.demos.image_keys, ("head", "wrist")):
            img = torch.from_numpy(ep.images[key][t]).permute(2, 0, 1)  # (3, S, S) uint8
            item[name] = img.float() / 127.5 - 1.0
        past = ep.images[self.demos.image_keys[0]][max(t - self.history, 0)]  # (S, S, 3) uint8
        item["head_past"] = torch.from_numpy(past).permute(2, 0, 1).float() / 127.5 - 1.0
        item["speed"] = torch.tensor(self.demos.speed[i] if self.demos.speed else 0.0, dtype=torch.float32)
        if self.box_masks is not None:
            item["box_mask"] = torch.from_numpy(self.box_masks[i][t])  # (N_v,) head tokens inside boxes at t
        if self.tokenize is not None:
            ids, mask = self.tokenize(ep.task)
            item["tokens"], item["token_mask"] = torch.as_tensor(ids), torch.as_tensor(mask)
        return item


# ---- Command line ---------------------------------------------------------------------------


def summarize(demos: Demonstrations, H: int = H, val_fraction: float = 0.1, split_seed: int = 0) -> dict:
    """Counts a person checks first: episodes, frames, features, phases, windows per split."""
    data = demos.data
    lab = np.concatenate(demos.labels) if demos.labels else np.zeros(0, np.int64)
    split = split_episodes(len(data.episodes), val_fraction, split_seed)
    windows = {}
    for name, eps in split.items():
        idx = window_index(demos, eps, H)
        windows[name] = {"episodes": len(eps), "windows": len(idx), "full_windows": int(idx[:, 2].sum())}
        windows[name]["full_cross_phase_windows"] = int((idx[:, 2] & idx[:, 3]).sum())
    lengths = [len(ep) for ep in data.episodes]
    full, cross = (sum(w[k] for w in windows.values()) for k in ("full_windows", "full_cross_phase_windows"))
    return {
        "root": str(data.root),
        "codebase_version": data.info.get("codebase_version"),
        "episodes": len(data.episodes),
        "frames": data.num_frames,
        "fps": data.fps,
        "episode_length": {
            "min": min(lengths, default=0),
            "mean": float(np.mean(lengths)) if lengths else 0.0,
            "max": max(lengths, default=0),
            "shorter_than_H": sum(n < H for n in lengths),
        },
        "features": {k: {"dtype": v.get("dtype"), "shape": v.get("shape")} for k, v in data.info["features"].items()},
        "phase_frames": {p: int((lab == k).sum()) for k, p in enumerate(PHASES)},
        "label_status": {s: demos.label_status.count(s) for s in sorted(set(demos.label_status))},
        "H": H,
        "split": windows,
        "cross_phase_share": cross / max(full, 1),
        "trajectory_spread": trajectory_spread(demos) if demos.labels else {},
    }


def trajectory_spread(demos: Demonstrations, points=(0.1, 0.3, 0.5, 0.7, 0.9)) -> dict:
    """How varied the demonstrations are, per phase: the spread (std across episodes, rad) of the
    joint configuration at the same progress u through the phase (frame start + u (length - 1)),
    averaged over the 7 joints and the progress points. A stereotyped operator gives ~0 for phases
    that do not depend on the package."""
    out = {}
    for k, p in enumerate(PHASES):
        q = []  # (episodes, points, 7)
        for ep, lab in zip(demos.data.episodes, demos.labels):
            where = np.flatnonzero(lab == k)
            if len(where) >= 2:
                t = where[0] + np.round(np.asarray(points) * (len(where) - 1)).astype(int)
                q.append(np.asarray(ep.state, np.float64)[t, :7])
        out[p] = float(np.std(np.stack(q), axis=0).mean()) if len(q) >= 2 else float("nan")
    return out


def _print_summary(s: dict, paper: bool):
    print(f"dataset      {s['root']}  (LeRobot {s['codebase_version']})")
    ref = PAPER_COUNTS if paper else {}
    col = lambda k: f"   (paper: {ref[k]:,})" if k in ref else ""
    print(f"episodes     {s['episodes']:,}{col('episodes')}")
    print(
        f"frames       {s['frames']:,}{col('frames')}   fps {s['fps']:g}   "
        f"length {s['episode_length']['min']}-{s['episode_length']['max']} (mean {s['episode_length']['mean']:.1f})"
    )
    print("features     " + ", ".join(f"{k} {v['dtype']}{v['shape']}" for k, v in s["features"].items()))
    total = max(s["frames"], 1)
    print("phases       " + "  ".join(f"{p} {n:,} ({100 * n / total:.1f}%)" for p, n in s["phase_frames"].items()))
    print("labels       " + ", ".join(f"{k}: {v}" for k, v in s["label_status"].items()))
    for name, w in s["split"].items():
        print(f"{name:<12} {w['episodes']} episodes, {w['windows']:,} windows (H={s['H']}),", end=" ")
        print(f"{w['full_windows']:,} full, of which {w['full_cross_phase_windows']:,} cross phases")
    print(f"cross-phase  {100 * s['cross_phase_share']:.1f}% of the full windows (paper: 45%)")
    if s["trajectory_spread"]:
        spread = "  ".join(f"{p} {v:.3f}" for p, v in s["trajectory_spread"].items())
        print(f"spread       joint configuration at the same phase progress, std across episodes (rad): {spread}")
    if paper:
        v, p = s["split"]["val"], PAPER_COUNTS
        print(f"paper        validation: {p['val_windows']:,} windows, {p['val_cross_windows']:,}", end=" ")
        print(f"cross phases; ours: {v['full_windows']:,} and {v['full_cross_phase_windows']:,}")


def preprocessing_report(demos: Demonstrations) -> dict:
    """Effect of preprocess_actions: joint-target spread inside WAIT and the step sizes at the
    WAIT -> ACT boundary, raw vs processed, against the typical (median) ACT step."""
    out = {"raw": {"wait_spread": [], "boundary_step": []}, "processed": {"wait_spread": [], "boundary_step": []}}
    act_steps = []
    for ep, proc, lab in zip(demos.episodes, demos.actions, demos.labels):
        for name, a in (("raw", ep.action), ("processed", proc)):
            wait = a[lab == WAIT, :7]
            if len(wait) > 1:
                out[name]["wait_spread"].append(float(wait.std(0).max()))
            for t in np.flatnonzero((lab[:-1] == WAIT) & (lab[1:] == ACT)) + 1:  # first ACT frame
                out[name]["boundary_step"].append(float(np.abs(a[t, :7] - a[t - 1, :7]).max()))
        act = ep.action[lab == ACT, :7]
        if len(act) > 1:
            act_steps.append(float(np.median(np.abs(np.diff(act, axis=0)).max(1))))
    report = {f"wait_spread_{name}": float(np.mean(v["wait_spread"] or [0])) for name, v in out.items()}
    report |= {f"boundary_step_{name}_max": float(np.max(v["boundary_step"] or [0])) for name, v in out.items()}
    return report | {"typical_act_step": float(np.median(act_steps or [0]))}


def build_if_absent(root: Path, cfg: DataConfig, what: str, overwrite: bool, mixture: bool = False) -> None:
    """Record the task's dataset (`mixture`: the pretraining mixture) at `root` unless it is there."""
    if overwrite or not (root / "meta" / "info.json").is_file():
        print(f"building {what} ({cfg.mixture_episodes if mixture else cfg.episodes} episodes) in {root}")
        t0 = time.time()
        generate_dataset(root, cfg, overwrite=overwrite, mixture=mixture)
        print(f"built in {time.time() - t0:.1f}s")


def mixture_summary(root: Path, cfg: DataConfig, overwrite: bool = False) -> dict:
    """Build the pretraining mixture if absent; print and return episodes and frames per task."""
    build_if_absent(root, cfg, "the pretraining mixture", overwrite, mixture=True)
    raw = load_lerobot_dataset(root, IMAGE_KEYS, "observation.state", "action")
    rows = {t.instruction: {"task": t.name, "goal": t.goal, "episodes": 0, "frames": 0} for t in MIXTURE}
    for ep in raw.episodes:
        rows[ep.task]["episodes"] += 1
        rows[ep.task]["frames"] += len(ep)
    print(f"{'task':<36} {'episodes':>8} {'frames':>7}  instruction")
    for text, r in rows.items():
        print(f"{r['task']:<36} {r['episodes']:>8} {r['frames']:>7}  {text}")
    print(f"{'total':<36} {len(raw.episodes):>8} {raw.num_frames:>7}")
    return {"root": str(root), "episodes": len(raw.episodes), "frames": raw.num_frames, "tasks": rows}


@dataclass
class DataCommand(DataFlags):
    """data.py's command line: build a preset's dataset (or pretraining mixture) if absent and summarize
    it, or summarize any LeRobot dataset (--data). The dataset-key flags are DataFlags'."""

    preset: str = opt("default", "dataset preset: the episode counts of PRESETS", tuple(PRESETS))
    data: str = opt("", "a LeRobot dataset folder to summarize ('' = <runs>/<preset>/dataset, built if absent)")
    runs: str = opt("runs", "the dataset goes to <runs>/<preset>/dataset")
    episodes: int = opt(DataConfig.episodes, "demonstrations of the task to record")
    mixture_episodes: int = opt(DataConfig.mixture_episodes, "episodes of the pretraining mixture (with --mixture)")
    seed: int = opt(DataConfig.seed, "episode i is recorded from world seed seed + i (+ skips)")
    workers: int = opt(DataConfig.workers, "processes recording episodes")
    mixture: bool = opt(False, "build (if absent) and summarize the pretraining mixture, <runs>/<preset>/mixture")
    operator: str = opt("human", "who demonstrates (scripted: its data in <runs>/<preset>-scripted)", OPERATORS)
    video: bool = opt(False, "store cameras as AV1 video instead of PNG")
    overwrite: bool = opt(False, "rebuild the dataset even if it exists")
    check_labels: bool = opt(False, "compare the constructed labels with the teleoperator's log, report preprocessing")


COUNTS = ("episodes", "mixture_episodes", "seed", "workers")  # what --preset sets of DataCommand
COMMAND_RULES = {f: (lambda v: v >= 1, ">= 1") for f in ("episodes", "mixture_episodes", "workers")}
COMMAND_RULES |= {f: (lambda v: v >= 0, ">= 0") for f in ("seed", "image_size")}


def main(argv=None) -> dict:
    """data.py (DataCommand): every flag is checked before anything is written; returns the summary."""
    presets = {name: {f: getattr(c, f) for f in COUNTS} for name, c in PRESETS.items()}
    cfg = parse_config(DataCommand, presets, argv, "Build a preset's demonstrations if absent, or summarize a dataset.")
    check(cfg, COMMAND_RULES)
    keys = DataKeys(**given_keys(cfg))
    dcfg = dataclasses.replace(PRESETS[cfg.preset], operator=cfg.operator, **{f: getattr(cfg, f) for f in COUNTS})
    dcfg = dataclasses.replace(dcfg, image_storage="video" if cfg.video else "image")
    folder = preset_folder(cfg.runs, cfg.preset, cfg.operator)
    if cfg.mixture:
        return mixture_summary(folder / "mixture", dcfg, cfg.overwrite)
    root = Path(cfg.data) if cfg.data else folder / "dataset"
    if not cfg.data:
        build_if_absent(root, dcfg, f"the {cfg.preset} dataset", cfg.overwrite)
    try:
        demos, labelled = load_demonstrations(root, keys=keys), True
    except DatasetError as err:
        if NO_LABELS not in str(err):
            raise
        demos, labelled = load_unlabelled(root, keys), False
    s = summarize(demos, H, dcfg.val_fraction, dcfg.split_seed)
    _print_summary(s, paper=cfg.preset == "paper" and not cfg.data)
    if not labelled:
        stages = "pretrain.py, train_planner.py, train_actions.py and evaluate.py"
        print(f"no phase labels: {stages} need phase labels ({NO_LABELS})")
        return s
    if cfg.check_labels:
        s |= check_labels(root, demos)
    if not cfg.data:
        out = root / "summary.json"
        out.write_text(json.dumps(s, indent=2))
        print(f"wrote {out}")
    return s


def check_labels(root: Path, demos: Demonstrations) -> dict:
    """--check-labels: the constructed labels against the teleoperator's log (label_agreement) and
    what the preprocessing did (preprocessing_report), printed and returned."""
    log = read_phase_log(root)
    agreement = label_agreement({ep.episode_index: lab for ep, lab in zip(demos.episodes, demos.labels)}, log)
    pre = preprocessing_report(demos)
    print(
        f"labels vs teleoperator log: frame agreement {100 * agreement['frame_agreement']:.2f}%, "
        f"boundaries within ±{agreement['tolerance_frames']} frame {100 * agreement['boundaries_within_tol']:.2f}% "
        f"({agreement['boundaries']} boundaries, {agreement['frames']:,} frames)"
    )
    print(
        f"preprocessing: WAIT joint-target spread {pre['wait_spread_raw']:.4f} -> {pre['wait_spread_processed']:.4f} "
        f"rad; largest WAIT->ACT step {pre['boundary_step_raw_max']:.4f} -> {pre['boundary_step_processed_max']:.4f} "
        f"rad (typical ACT step {pre['typical_act_step']:.4f} rad)"
    )
    return {"label_agreement": agreement, "preprocessing": pre}


if __name__ == "__main__":
    try:
        main()
    except (DatasetError, FlagError) as err:
        raise SystemExit(f"error: {err}") from None
