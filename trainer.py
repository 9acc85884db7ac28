"""What the training stages share: configuration and flags, devices and torchrun, run folders,
checkpoints and resume, the dataset and its normalizer, feature caches, the step loop, and
loading a finished run.

pretrain.py (the base policy), train_planner.py (stage 1) and train_actions.py (stage 2) each
read as their stage on top of this file; evaluate.py, simulate.py and serve.py load finished
runs with load_run.

    StageConfig, parse_config, make_config   fields every stage has, presets, command-line flags
    setup_device                             --device auto|cpu|cuda; torchrun -> DDP (gloo / NCCL)
    prepare_data, model_config               dataset (generated when missing), split, normalizer
    prepare_mixture                          the base policy's pretraining mixture (unlabelled)
    run_root, base_folder, split_of          where runs live: <runs>/<preset> (generalist base),
                                             <preset>-taskbase (task-fitted base), holdout/ and
                                             train<N>/ below (the knob sweep, the data study)
    Run, load_parent, load_base              run folders, checkpoints, configuration checks
    Windows, make_windows                    batches of windows; E's outputs precomputed once
    train, flow_loss_on                      the step loop; validation flow loss
    augment_views, WeightEMA                 its options: image augmentation (--augment), averaged weights (--ema)
    load_run                                 a finished run: config, model, normalizer
    cli                                      a stage's main with one-line errors

Usage:
    cfg = parse_config(MyConfig, PRESETS, argv, "description")
    d = setup_device(cfg.device); D = prepare_data(cfg, d)
    result = train(Run(folder, record, d), model, stage, make_windows(model, D, mcfg, stage, d, True), cfg, d)
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import math
import os
import re
import shutil
import time
from contextlib import contextmanager, nullcontext
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel
from tqdm import tqdm

import data
import flags
import phaseplan as pp
from flags import FlagError, opt


class StageError(RuntimeError):
    """A run cannot start or go on (bad input, a missing or mismatching run, a non-finite loss)."""


# ----------------------------------------------------------------------------- configuration


@dataclass
class DataFlags:
    """Which features of the dataset the stages read; '' = what split.json recorded, else the default."""

    image_keys: str = opt("", "head,wrist camera features (default observation.images.head,observation.images.wrist)")
    state_key: str = opt("", "robot-state feature (default observation.state)")
    action_key: str = opt("", "action feature (default action)")
    phase_key: str = opt("", "a per-frame phase column (default: labels constructed from annotations/boxes.jsonl)")
    phase_names: str = opt("", "value:PHASE pairs mapping the phase column's values, e.g. reach:ACT,drop:RELEASE")
    hand_dim: str = opt("", "action dimension of the binary hand command: last (default), none, or an index")
    image_size: int = opt(
        0, "model input side; images resized with padding (0 = as stored if square, else the preset's)"
    )


AUGMENTS = ("none", "openpi")  # --augment: none, or openpi's training augmentation (augment_views)
BASE_DATA = ("mixture", "task")  # what the base policy is pretrained on (--base-data)
OPERATORS = data.OPERATORS  # who demonstrated the generated data (--operator)


@dataclass
class StageConfig(DataFlags):
    """Fields every stage has; each script's config adds its own."""

    preset: str = opt("default", "model, dataset and run-folder preset", tuple(pp.PRESETS))
    runs: str = opt("runs", "root of the run folders: <runs>/<preset>/...")
    data: str = opt("", "a LeRobot dataset folder ('' = <runs>/<preset>/dataset, generated when missing)")
    base_data: str = opt(
        "mixture",
        "the base policy's pretraining data: the conveyor mixture, never the task (the pi0.5 stand-in; runs in "
        "<runs>/<preset>), or the task's own training split (runs in <runs>/<preset>-taskbase)",
        BASE_DATA,
    )
    operator: str = opt(
        "human",
        "who demonstrates in the generated data: the human operator model, or the scripted operator (runs in "
        "<runs>/<preset>-scripted)",
        OPERATORS,
    )
    holdout: bool = opt(
        False, "validate on held-out training episodes, never the reported validation split (the knob sweep)"
    )
    train_episodes: int = opt(
        0, "adapt on only the first N episodes of the training split (0 = all; the adaptation-data study)"
    )
    steps: int = opt(2000, "optimizer steps")
    batch_size: int = opt(32, "windows per step, summed over all processes")
    lr: float = opt(1e-3, "peak learning rate (AdamW)")
    warmup: int = opt(100, "linear warm-up steps, then cosine decay to lr / 10")
    weight_decay: float = opt(1e-4, "AdamW weight decay")
    grad_clip: float = opt(1.0, "gradient-norm clipping")
    augment: str = opt(
        "none",
        "image augmentation of every training batch (fresh draws each step): openpi's pi0 recipe -- the head "
        "view cropped to 95% at a random place, resized back and rotated by up to 5 degrees, both views "
        "colour-jittered (brightness 0.3, contrast 0.4, saturation 0.5); needs E run every step (pretraining, "
        "or --no-cache)",
        AUGMENTS,
    )
    ema: float = opt(
        0.0,
        "decay of an exponential moving average of the trained weights, validated and saved as weights.pt "
        "(0 = off, the last step's weights; openpi trains pi0 with 0.99)",
    )
    seed: int = opt(0, "seed of the initialisation, the data order and the flow noise")
    log_every: int = opt(50, "steps between metrics.jsonl lines")
    eval_every: int = opt(500, "steps between validation passes")
    ckpt_every: int = opt(500, "steps between checkpoints (for --resume)")
    device: str = opt("auto", "auto = CUDA when present", ("auto", "cpu", "cuda"))
    workers: int = opt(0, "DataLoader processes preparing image batches (0 = in the training loop)")
    resume: bool = opt(False, "continue an interrupted run from its last checkpoint")
    overwrite: bool = opt(False, "retrain even if the run folder holds a finished run")


# Where a stage's data and runs are and how it runs: what a stage that starts another one (the
# planner pretraining a missing base) passes on, so both read and write the same folders.
PLACE_FIELDS = ("runs", "data", "base_data", "operator", "holdout", "device", "workers")

# The dataset mapping: recorded once in split.json, compared there (as dataset.keys), not per script
DATA_KEY_FIELDS = ("image_keys", "state_key", "action_key", "phase_key", "phase_names", "hand_dim", "image_size")

# How a run executes, not what it computes: not compared when a run folder is reused or resumed.
RUNTIME_FIELDS = (
    "runs",
    "data",
    "device",
    "workers",
    "resume",
    "overwrite",
    "log_every",
    "eval_every",
    "ckpt_every",
    "cache",
    *DATA_KEY_FIELDS,
)


def parse_config(cls, presets, argv, description):
    """A stage's flags (flags.parse_config), checked before anything is read, written or deleted."""
    cfg = flags.parse_config(cls, presets, argv, description)
    check_flags(cfg)
    return cfg


FLAG_RULES = {  # field -> (test, what it must be); checked before anything is read, written or deleted
    "steps": (lambda v: v >= 1, ">= 1"),
    "batch_size": (lambda v: v >= 1, ">= 1"),
    "log_every": (lambda v: v >= 1, ">= 1"),
    "eval_every": (lambda v: v >= 1, ">= 1"),
    "ckpt_every": (lambda v: v >= 1, ">= 1"),
    "warmup": (lambda v: v >= 0, ">= 0"),
    "lr": (lambda v: math.isfinite(v) and v > 0, "a finite number > 0"),
    "weight_decay": (lambda v: math.isfinite(v) and v >= 0, "a finite number >= 0"),
    "grad_clip": (lambda v: math.isfinite(v) and v > 0, "a finite number > 0"),
    "ema": (lambda v: 0 <= v < 1, "a number in [0, 1)"),
    "workers": (lambda v: v >= 0, ">= 0"),
    "seed": (lambda v: v >= 0, ">= 0"),
    "train_episodes": (lambda v: v >= 0, ">= 0"),
    "aux_weight": (lambda v: math.isfinite(v) and v >= 0, "a finite number >= 0"),
    "box_weight": (lambda v: math.isfinite(v) and v >= 0, "a finite number >= 0"),
    "name": (lambda v: v == "" or (re.fullmatch(r"[A-Za-z0-9_.=+-]+", v) and v.strip(".")), "a plain folder name"),
}


def check_flags(cfg):
    """Refuse a flag value that cannot work, naming the flag (every stage, before it touches a file)."""
    flags.check(cfg, FLAG_RULES)
    augment = getattr(cfg, "augment", "none")  # like FLAG_RULES, only where the config has the field
    if augment != "none":
        if getattr(cfg, "cache", False):
            raise StageError(
                f"--augment {augment} needs the images at every step, but E's features are cached: add --no-cache"
            )
        if getattr(cfg, "box_weight", 0) > 0:
            raise StageError(f"--augment {augment} moves the head image off its boxes: it cannot go with --box-weight")


# ----------------------------------------------------------------------------- devices, processes


@dataclass
class Dist:
    """This process's rank among `world` processes (torchrun) and its device."""

    rank: int
    world: int
    device: torch.device

    @property
    def main(self):
        return self.rank == 0

    def barrier(self):
        if self.world > 1:
            dist.barrier()

    def say(self, msg):
        if self.main:
            tqdm.write(msg)


def setup_device(name="auto") -> Dist:
    """--device auto|cpu|cuda. Under torchrun (WORLD_SIZE > 1) joins the process group:
    gloo on CPU, NCCL on GPU, one GPU per process (LOCAL_RANK)."""
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda" and not torch.cuda.is_available():
        raise StageError("--device cuda, but torch sees no CUDA device (use --device cpu or auto)")
    rank, world = int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1))
    device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0))) if name == "cuda" else torch.device("cpu")
    if name == "cuda":
        torch.cuda.set_device(device)
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if name == "cuda" else "gloo")
    return Dist(rank, world, device)


# ----------------------------------------------------------------------------- run folders


def atomic_write(obj, path):
    """JSON (.json) or torch.save (anything else) into a temporary file, then a rename: a
    reader never sees half a file, and an interrupted write leaves the old one."""
    tmp = Path(f"{path}.tmp")
    if str(path).endswith(".json"):
        tmp.write_text(json.dumps(obj, indent=2) + "\n")
    else:
        torch.save(obj, tmp)
    os.replace(tmp, path)


def read_json(path):
    """A JSON file, or a one-line error naming it."""
    try:
        return json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise StageError(f"{path}: unreadable JSON ({err})") from None


def read_weights(path, device="cpu"):
    """A plain state dict (or checkpoint) saved by torch.save, or a one-line error naming the file."""
    try:
        return torch.load(path, map_location=device, weights_only=True)
    except (OSError, RuntimeError, EOFError, ValueError, KeyError, AttributeError) as err:
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise StageError(f"{path}: unreadable weights ({first}); retrain it (--overwrite)") from None


def file_digest(*paths) -> str:
    """sha256 (16 hex digits) of the files' bytes, in order: what a run was made from."""
    h = hashlib.sha256()
    for path in paths:
        with open(path, "rb") as f:
            while block := f.read(1 << 20):
                h.update(block)
    return h.hexdigest()[:16]


SUMMARY_FILE = "summary.json"  # data.py's report at a dataset's top: written on every summary, not content


def dataset_fingerprint(root) -> str:
    """sha256 of every file of a dataset folder (meta, data, videos, annotations), names and bytes:
    two datasets share a fingerprint only if they hold the same content. data.py's summary.json
    is left out: summarizing a dataset again must not make it another dataset."""
    root, h = Path(root), hashlib.sha256()
    for path in sorted(p for p in root.rglob("*") if p.is_file() and p != root / SUMMARY_FILE):
        h.update(str(path.relative_to(root)).encode() + b"\0" + file_digest(path).encode())
    return h.hexdigest()[:16]


class RunLock:
    """One process per run folder: an exclusive flock on <folder>/.lock. The kernel releases it
    when the holder exits, however it exits, so a killed process never leaves it stuck."""

    def __init__(self, folder):
        self.folder, self.file = Path(folder), None

    def acquire(self):
        self.folder.mkdir(parents=True, exist_ok=True)
        f = open(self.folder / ".lock", "a+")
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.seek(0)
            holder = f.read().strip() or "?"
            f.close()
            raise StageError(
                f"{self.folder} is in use by another process (pid {holder}): wait for it, or stop it and --resume"
            ) from None
        f.seek(0)
        f.truncate()
        f.write(str(os.getpid()))
        f.flush()
        self.file = f

    def release(self):
        if self.file is not None:
            fcntl.flock(self.file, fcntl.LOCK_UN)
            self.file.close()
            self.file = None


def remove_stale_tmp(folder, names=None):
    """Temporary files a killed atomic_write left behind (all *.tmp, or only `names`)."""
    for tmp in Path(folder).glob("*.tmp"):
        if names is None or tmp.name in names:
            tmp.unlink(missing_ok=True)


def preset_root(cfg) -> Path:
    """<runs>/<preset>, or <runs>/<preset>-scripted on the scripted operator's data."""
    return data.preset_folder(cfg.runs, cfg.preset, getattr(cfg, "operator", "human"))


def run_root(cfg) -> Path:
    """Where a config's runs live: preset_root on the generalist (mixture) base, with -taskbase
    appended on the task-fitted one; below either, the knob sweep's (--holdout) in holdout/ and
    the adaptation-data study's (--train-episodes N) in train<N>/."""
    root = preset_root(cfg)
    root = root if getattr(cfg, "base_data", "mixture") == "mixture" else root.with_name(f"{root.name}-taskbase")
    root = root / "holdout" if getattr(cfg, "holdout", False) else root
    return root / f"train{cfg.train_episodes}" if getattr(cfg, "train_episodes", 0) else root


def base_folder(cfg) -> Path:
    """The base policy a config's stages start from. The mixture's never saw the task, so every
    run root of a preset shares one; a task-fitted base belongs to its run root's training split."""
    if getattr(cfg, "base_data", "mixture") == "mixture":
        return preset_root(cfg) / "base"
    return run_root(cfg) / "base"


# The released base policies: bases/<preset>/ holds what `python pretrain.py --preset <preset>`
# wrote (the generalist regime, the human operator's mixture), the base behind the README's
# results. Like pi0.5's published weights, the stages start from it instead of pretraining
# again; `python pretrain.py` trains one anew into <runs>/<preset>/base, which then wins.
RELEASES = Path(__file__).resolve().parent / "bases"
RELEASED_BASE_DIGEST = {"default": "6eaa183a60af57bd"}  # file_digest of bases/<preset>/weights.pt
RELEASED_FILES = ("config.json", "weights.pt", "summary.json", "metrics.jsonl")


def install_released_base(cfg, mcfg: pp.ModelConfig, d) -> bool:
    """Copy bases/<preset> into base_folder(cfg) when that folder is absent or empty and the
    release applies: the generalist regime (--base-data mixture), the human operator, a model
    whose E and action expert have the release's shape (BASE_MODEL_FIELDS). Its weights are
    checked against RELEASED_BASE_DIGEST first. True when the base folder now holds it."""
    release, folder = RELEASES / cfg.preset, base_folder(cfg)
    if cfg.preset not in RELEASED_BASE_DIGEST or getattr(cfg, "base_data", "mixture") != "mixture":
        return False
    if getattr(cfg, "operator", "human") != "human" or (folder.exists() and any(folder.iterdir())):
        return False  # another operator's mixture; a base (or an interrupted pretraining) already there
    if not all((release / name).is_file() for name in RELEASED_FILES):
        raise StageError(f"{release}: the released base lacks one of {', '.join(RELEASED_FILES)}")
    try:  # the check load_base makes, here before anything is copied
        made, now = saved_model(read_json(release / "config.json")), json.loads(json.dumps(asdict(mcfg)))
        check_fields(made, now, BASE_MODEL_FIELDS, f"the released base {release}")
    except StageError as err:
        d.say(f"{err}: pretraining instead")
        return False
    digest = file_digest(release / "weights.pt")
    if digest != RELEASED_BASE_DIGEST[cfg.preset]:
        raise StageError(
            f"{release / 'weights.pt'}: sha256 {digest}, the release is {RELEASED_BASE_DIGEST[cfg.preset]} "
            f"(a damaged copy or a Git LFS pointer): restore it, or pretrain: {command('pretrain.py', cfg)}"
        )
    d.barrier()  # every rank has decided (on the same files) before rank 0 writes
    if d.main:
        tmp = folder.with_name(folder.name + ".tmp")
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        for name in RELEASED_FILES:
            shutil.copy2(release / name, tmp / name)
        if folder.exists():
            folder.rmdir()  # empty (checked above)
        os.replace(tmp, folder)
    d.barrier()
    d.say(f"base policy: the released one ({release}, made by python pretrain.py) copied to {folder}")
    return True


def task_dataset(cfg) -> Path:
    """The task's dataset: --data, else <preset_root>/dataset (shared by every run root of the preset)."""
    return Path(cfg.data) if cfg.data else preset_root(cfg) / "dataset"


def mixture_dataset(cfg) -> Path:
    return preset_root(cfg) / "mixture"


def check_operator(cfg, root: Path):
    """Refuse a generated dataset recorded by another operator than --operator asks for."""
    made = data.dataset_operator(root)
    want = getattr(cfg, "operator", "human")
    if not cfg.data and made is not None and made != want:
        raise StageError(
            f"{root}: recorded by the {made} operator, but --operator is {want} (move it away, or pass "
            f"--operator {made})"
        )


def command(script, cfg, *extra):
    """The command line that makes a missing run, for error messages."""
    words = ["python", script, "--preset", cfg.preset, *extra]
    words += ["--runs", cfg.runs] if cfg.runs != "runs" else []
    words += ["--base-data", cfg.base_data] if getattr(cfg, "base_data", "mixture") != "mixture" else []
    words += ["--operator", cfg.operator] if getattr(cfg, "operator", "human") != "human" else []
    words += ["--holdout"] if getattr(cfg, "holdout", False) else []
    return " ".join(words + (["--data", cfg.data] if cfg.data else []))


def first_difference(saved, current, prefix=""):
    """(field, saved value, current value) of the first mismatch between two config dicts."""
    for key in sorted(set(saved) | set(current)):
        a, b, name = saved.get(key), current.get(key), prefix + key
        if isinstance(a, dict) and isinstance(b, dict):
            if found := first_difference(a, b, name + "."):
                return found
        elif a != b:
            return name, a, b
    return None


def comparable(record):
    """What two runs must share to be the same run: stage, script config, model, the dataset's
    content, the normalizer and the weights of the runs it started from."""
    try:
        script = {k: v for k, v in record["script"].items() if k not in RUNTIME_FIELDS}
        return {
            "stage": record["stage"],
            "script": script,
            "model": saved_model(record),  # a field added since the run was made reads as its default
            "dataset": {"fingerprint": record["dataset"]["fingerprint"], "keys": record["dataset"].get("keys")},
            "normalizer": record.get("normalizer"),
            "parents": {k: v.get("weights_sha256") for k, v in record.get("parents", {}).items()},
        }
    except (KeyError, TypeError, AttributeError) as err:
        raise StageError(f"a config.json lacks the field {err}: not a run of this project") from None


def is_finished(folder):
    return (Path(folder) / "summary.json").is_file() and (Path(folder) / "weights.pt").is_file()


# Script fields a --resume may change (after a non-finite loss: a lower learning rate)
RESUMABLE_FIELDS = ("lr",)


class Run:
    """A run folder: config.json, checkpoint.pt (while unfinished), weights.pt, metrics.jsonl,
    summary.json (written last: a run is finished when it exists), .lock. Only rank 0 writes.

    Opening a run only reads and checks: it takes the folder's lock (refused while another process
    holds it) and removes stale *.tmp files. Nothing is written or deleted before begin(), which
    train() calls once every input has been checked; --overwrite empties the folder there."""

    def __init__(self, folder, record, d: Dist, resume=False, overwrite=False):
        self.folder, self.d, self.record = Path(folder), d, json.loads(json.dumps(record))
        self.ckpt, self.metrics = self.folder / "checkpoint.pt", self.folder / "metrics.jsonl"
        self.overwrite, self.lock, self.changed = overwrite, RunLock(self.folder), {}
        config = self.folder / "config.json"
        saved = read_json(config) if config.is_file() and not overwrite else None
        if d.main:
            try:
                self.lock.acquire()
            except StageError:
                if not (saved is not None and is_finished(self.folder) and not diff_of(saved, self.record)):
                    raise
                self.lock = None  # a finished run is only read
            else:
                remove_stale_tmp(self.folder)
        d.barrier()
        if saved is not None:
            finished = is_finished(self.folder)
            diff = diff_of(saved, self.record, ignore=RESUMABLE_FIELDS if resume and not finished else ())
            if diff:
                self.release()
                raise StageError(mismatch_message(self.folder, diff))
            if not finished and not resume:
                self.release()
                raise StageError(
                    f"{self.folder} holds an unfinished run: pass --resume to continue it or --overwrite to start over"
                )
            self.changed = {
                k: (saved["script"].get(k), self.record["script"].get(k))
                for k in RESUMABLE_FIELDS
                if saved["script"].get(k) != self.record["script"].get(k)
            }
            self.record = {**self.record, "resumed": saved.get("resumed", [])} if not finished else saved

    @property
    def finished(self):
        return not self.overwrite and is_finished(self.folder)

    def begin(self):
        """The first write: empty the folder (--overwrite), then write config.json."""
        if self.d.main:
            if self.overwrite:
                for path in self.folder.iterdir():
                    if path.name != ".lock":
                        shutil.rmtree(path) if path.is_dir() else path.unlink()
                self.overwrite = False
            if not (self.folder / "config.json").is_file():
                atomic_write(self.record, self.folder / "config.json")
        self.d.barrier()

    def release(self):
        if self.lock is not None:
            self.lock.release()

    def summary(self):
        return read_json(self.folder / "summary.json")

    def log(self, line):
        if self.d.main:
            with open(self.metrics, "a") as f:
                f.write(json.dumps(line) + "\n")

    def save_checkpoint(self, step, model, optimizer, ema=None):
        if self.d.main:
            state = {"step": step, "model": model.state_dict(), "optimizer": optimizer.state_dict()}
            if ema is not None:
                state["ema"] = ema.shadow
            atomic_write(state, self.ckpt)

    def restore(self, model, optimizer, ema=None):
        """Load the last checkpoint, if any; drop metrics logged after it. Returns its step.
        A resume with another learning rate is noted in config.json's "resumed" list."""
        step = 0
        if self.ckpt.is_file():
            ckpt = read_weights(self.ckpt, self.d.device)
            try:
                model.load_state_dict(ckpt["model"])
                optimizer.load_state_dict(ckpt["optimizer"])
                step = int(ckpt["step"])
                if ema is not None:
                    ema.load(ckpt["ema"])
            except (KeyError, RuntimeError, ValueError, TypeError) as err:
                raise StageError(
                    f"{self.ckpt}: not a checkpoint of this run ({str(err).splitlines()[0]}); "
                    f"start over with --overwrite"
                ) from None
            self.d.say(f"resuming {self.folder} from step {step}")
        self.d.barrier()  # all have read it
        if self.changed and self.d.main:
            note = {"step": step, **{k: {"from": a, "to": b} for k, (a, b) in self.changed.items()}}
            self.record = {**self.record, "resumed": [*self.record.get("resumed", []), note]}
            atomic_write(self.record, self.folder / "config.json")
            self.changed = {}
        if self.d.main and self.metrics.is_file():
            kept = [ln for ln in self.metrics.read_text().splitlines() if json.loads(ln)["step"] <= step]
            self.metrics.write_text("".join(ln + "\n" for ln in kept))
        return step

    def finish(self, weights, summary):
        """weights.pt (a plain state dict), then summary.json; the checkpoint is no longer needed."""
        if self.d.main:
            atomic_write(weights, self.folder / "weights.pt")
            atomic_write(summary, self.folder / "summary.json")
            self.ckpt.unlink(missing_ok=True)
        self.d.barrier()
        self.release()


# Script fields added after runs were made, with the value that makes what such a run made: a saved
# run without the field is the same run as one with it at this value.
ADDED_FIELDS = {"phase_weighting": "none", "box_weight": 0.0, "name": "", "ema": 0.0, "augment": "none"}


def diff_of(saved, current, ignore=()):
    """The first difference (field, saved, current) between what two runs were made from, or None."""
    a, b = comparable(saved), comparable(current)
    for k, v in ADDED_FIELDS.items():
        if k not in a["script"] and b["script"].get(k) == v:
            a["script"][k] = v
    for k in ignore:
        a["script"].pop(k, None)
        b["script"].pop(k, None)
    return first_difference(a, b)


def mismatch_message(folder, diff):
    field, was, now = diff
    if field.startswith("parents."):
        return (
            f"{folder} was made from the {field.split('.')[1]} run's weights.pt with sha256 {was}, which has "
            f"changed (now {now}): retrain it with --overwrite"
        )
    return (
        f"{folder} holds a run with {field} = {was!r}, this run has {field} = {now!r}: pass --overwrite to replace it"
    )


def saved_model(record: dict) -> dict:
    """A config.json's ModelConfig fields as JSON values; a field the record lacks (the run was made before
    the field existed) reads as its default, which is what such a run was made with."""
    return {**json.loads(json.dumps(asdict(pp.ModelConfig()))), **record["model"]}


def check_fields(saved, current, names, source):
    """Refuse a run made with other values of the fields `names`, naming the first."""
    if diff := first_difference({k: saved.get(k) for k in names}, {k: current.get(k) for k in names}):
        raise StageError(f"{source} was made with {diff[0]} = {diff[1]!r}, this run has {diff[0]} = {diff[2]!r}")


def load_parent(folder, what, make_it, mcfg, model_fields, D, same_data=True):
    """(config record, state dict) of the finished run a stage starts from; refused when it
    was made with other values of `model_fields` or (same_data) from another dataset."""
    folder = Path(folder)
    if not is_finished(folder):
        raise StageError(f"no finished {what} in {folder}: run: {make_it}")
    record = read_json(folder / "config.json")
    check_fields(saved_model(record), json.loads(json.dumps(asdict(mcfg))), model_fields, f"{what} {folder}")
    if not same_data:
        return record, read_weights(folder / "weights.pt")
    made = {"dataset.fingerprint": record["dataset"]["fingerprint"], "normalizer": record.get("normalizer")}
    now = {"dataset.fingerprint": D.fingerprint, "normalizer": D.normalizer_sha256}
    check_fields(made, now, tuple(made), f"{what} {folder}")
    return record, read_weights(folder / "weights.pt")


def parent(folder) -> dict:
    """How a config.json names a run it started from: the folder and its weights' digest."""
    return {"folder": str(folder), "weights_sha256": file_digest(Path(folder) / "weights.pt")}


# ModelConfig fields that shape E and the action expert (the others belong to the plan path)
BASE_MODEL_FIELDS = tuple(
    f.name
    for f in fields(pp.ModelConfig)
    if f.name
    not in ("method", "planner_queries", "planner_inputs", "planner_layers", "hist_weight", "phase_weight", "num_steps")
)


def load_base(folder, mcfg, D, make_it):
    """E + action-expert weights of a finished base policy that fits mcfg; a task-fitted base must
    also come from this dataset and normalizer (a mixture base never saw the task's data)."""
    record = read_json(Path(folder) / "config.json") if is_finished(folder) else {}
    mixture = record.get("script", {}).get("base_data") == "mixture"
    try:
        return load_parent(folder, "base policy", make_it, mcfg, BASE_MODEL_FIELDS, D, same_data=not mixture)[1]
    except StageError as err:
        if not mixture:
            raise
        raise StageError(
            f"{err} (the mixture base fits the conveyor world's data; on yours pass --base-data task)"
        ) from None


# ----------------------------------------------------------------------------- data


@dataclass
class Data:
    """The demonstrations, their episode split and the normalizer, shared by every stage."""

    root: Path
    demos: data.Demonstrations
    split: dict  # {"train": [...], "val": [...]}: positions into demos.episodes
    normalizer: data.QuantileNormalizer
    config: data.DataConfig
    fingerprint: str  # identifies the dataset's content (dataset_fingerprint)
    normalizer_sha256: str  # digest of normalizer.json
    box_masks: list | None = None  # per episode (T, N_v) head tokens inside boxes (box-level supervision)

    def windows(self, part, mcfg, full_only=False):
        words = {}  # instruction -> token ids, once

        def tokenize(text):
            if text not in words:
                words[text] = tuple(x[0] for x in pp.tokenize(text, mcfg.vocab, mcfg.max_tokens))
            return words[text]

        return data.WindowDataset(
            self.demos, self.split[part], self.normalizer, mcfg.H, tokenize, full_only, self.box_masks
        )


_DEMOS = {}  # (dataset folder, mapping) -> (demonstrations, fingerprint): stages in one process load once


def shared_json(path, make, d: Dist):
    """A file all stages share (split, normalizer): rank 0 writes it the first time."""
    if not path.is_file() and d.main:
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write(make(), path)
    d.barrier()
    return read_json(path)


def prepare_data(cfg, d: Dist) -> Data:
    """The dataset (the preset's one generated when missing), split.json, normalizer.json."""
    dcfg = data.PRESETS[cfg.preset]
    root = task_dataset(cfg)
    made = run_root(cfg) / "split.json"
    if not cfg.data and not (root / "meta" / "info.json").is_file() and made.is_file():
        root = Path(read_json(made)["dataset"])  # the dataset this run root was made from (e.g. your own)
    if d.main and not cfg.data and not (root / "meta" / "info.json").is_file():
        print(f"no dataset in {root}: generating the {cfg.preset} dataset ({dcfg.episodes} episodes)")
        data.generate_dataset(root, replace(dcfg, operator=cfg.operator), overwrite=True)
    d.barrier()  # rank 0 decided, the others wait
    if not (root / "meta" / "info.json").is_file():
        raise StageError(f"--data {root}: no LeRobot dataset there (meta/info.json is missing)")
    check_operator(cfg, root)
    split_file = run_root(cfg) / "split.json"
    keys = data_keys(cfg, root, split_file)
    key = (str(root.resolve()), keys)
    if key not in _DEMOS:  # the dataset's content (every file) hashed once with its loading
        _DEMOS[key] = data.load_demonstrations(root, keys=keys), dataset_fingerprint(root)
    (demos, fingerprint), n = _DEMOS[key], len(_DEMOS[key][0].episodes)
    if d.main and run_root(cfg).is_dir():
        remove_stale_tmp(run_root(cfg), ("split.json.tmp", "normalizer.json.tmp"))
    split = shared_json(
        split_file,
        lambda: {
            "dataset": str(root),
            "fingerprint": fingerprint,
            "episodes": n,
            "val_fraction": dcfg.val_fraction,
            "split_seed": dcfg.split_seed,
            "keys": keys.to_json(),
            **split_of(n, dcfg, getattr(cfg, "holdout", False), getattr(cfg, "train_episodes", 0)),
        },
        d,
    )
    if split["fingerprint"] != fingerprint or split["episodes"] != n:
        raise StageError(
            f"{split_file} was made from dataset {split['dataset']} ({split['episodes']} episodes, "
            f"fingerprint {split['fingerprint']}), not from {root} ({n} episodes, fingerprint "
            f"{fingerprint}): use another --runs folder"
        )
    norm_file = run_root(cfg) / "normalizer.json"
    delta = delta_dims(cfg, demos)
    fitted = json.loads(json.dumps(data.QuantileNormalizer.fit(demos, split["train"], delta).to_json()))
    norm = shared_json(norm_file, lambda: fitted, d)
    if diff := first_difference(norm, fitted):  # edited, or made from other data
        raise StageError(
            f"{norm_file} has {diff[0]} = {diff[1]}, the training split gives {diff[2]}: it was edited "
            f"or made from other data (move it away to recompute it, or use another --runs folder)"
        )
    return Data(
        root,
        demos,
        {k: split[k] for k in ("train", "val")},
        data.QuantileNormalizer.from_json(norm),
        dcfg,
        fingerprint,
        file_digest(norm_file),
    )


def delta_dims(cfg, demos: data.Demonstrations) -> tuple:
    """The action dimensions the preset's model predicts relative to the state (ModelConfig.actions
    "delta"): every one but the hand command's that the state has too (the same index); () for absolute."""
    if pp.make_config(cfg.preset).actions != "delta":
        return ()
    d_a, d_s, hand = demos.actions[0].shape[1], demos.episodes[0].state.shape[1], demos.keys.hand_dim
    return tuple(j for j in range(min(d_a, d_s)) if hand is None or j != hand % d_a)


def split_of(n, dcfg, holdout=False, train_episodes=0) -> dict:
    """The episode split; with `holdout`, the training split less its last len(val) episodes,
    which become the validation part (the reported validation episodes are not used at all);
    with `train_episodes` N, only the first N training episodes (the same validation part)."""
    split = data.split_episodes(n, dcfg.val_fraction, dcfg.split_seed)
    if holdout:
        k = len(split["val"])
        if len(split["train"]) <= k:
            raise StageError(f"--holdout needs more than {2 * k} episodes, the dataset has {n}")
        split = {"train": split["train"][:-k], "val": split["train"][-k:], "unused_val": split["val"]}
    if train_episodes:
        if train_episodes > len(split["train"]):
            raise StageError(f"--train-episodes {train_episodes}: the training split has {len(split['train'])}")
        split = {**split, "train": split["train"][:train_episodes], "unused_train": split["train"][train_episodes:]}
    return split


def prepare_mixture(cfg, d: Dist) -> Data:
    """The pretraining mixture (generated when missing): unlabelled, its own episode split and
    normalizer (kept in the base's config.json, as a pretrained model carries its own)."""
    dcfg = data.PRESETS[cfg.preset]
    root = mixture_dataset(cfg)
    if d.main and not (root / "meta" / "info.json").is_file():
        n, tasks = dcfg.mixture_episodes, len(data.MIXTURE)
        print(f"no pretraining mixture in {root}: generating it ({n} episodes of {tasks} tasks)")
        data.generate_dataset(root, replace(dcfg, operator=cfg.operator), overwrite=True, mixture=True)
    d.barrier()
    check_operator(cfg, root)
    keys = data.DataKeys()  # recorded by data.py: the default features, images as stored
    key = (str(root.resolve()), keys)
    if key not in _DEMOS:
        _DEMOS[key] = data.load_unlabelled(root, keys), dataset_fingerprint(root)
    demos, fingerprint = _DEMOS[key]
    split = data.split_episodes(len(demos.episodes), dcfg.val_fraction, dcfg.split_seed)
    norm = data.QuantileNormalizer.fit(demos, split["train"], delta_dims(cfg, demos))
    digest = hashlib.sha256(json.dumps(norm.to_json(), sort_keys=True).encode()).hexdigest()
    return Data(root, demos, split, norm, dcfg, fingerprint, digest)


def data_keys(cfg, root, split_file) -> data.DataKeys:
    """The dataset mapping of this run root: the flags given, else what split.json recorded, else
    the defaults; a flag that disagrees with split.json is refused (one mapping per run root).
    image_size 0 becomes the stored side when the cameras are square, else the preset's."""
    given = {f: getattr(cfg, f, "") for f in DATA_KEY_FIELDS}
    given = {f: v for f, v in given.items() if v}  # the flags set, as DataKeys values
    if "image_keys" in given:
        given["image_keys"] = tuple(given["image_keys"].split(","))
    if "hand_dim" in given:
        given["hand_dim"] = data.parse_hand_dim(given["hand_dim"])
    saved = read_json(split_file).get("keys") if split_file.is_file() else None
    if saved is not None:
        keys = data.DataKeys.from_json(saved)
        for f, value in given.items():
            if value != getattr(keys, f):
                raise StageError(
                    f"{split_file} maps the dataset with --{f.replace('_', '-')} {getattr(keys, f)!r}, "
                    f"this run has {value!r}: one mapping per --runs folder"
                )
        return keys
    keys = data.DataKeys(**given)
    if len(keys.image_keys) != 2 or not all(keys.image_keys):
        raise StageError(f"--image-keys must name two cameras, head,wrist; got {cfg.image_keys!r}")
    if keys.image_size < 0 or keys.image_size % 16:
        raise StageError(f"--image-size must be a multiple of 16 (0 = as stored), got {keys.image_size}")
    if not keys.image_size:
        feature = read_json(Path(root) / "meta" / "info.json").get("features", {}).get(keys.image_keys[0], {})
        shape = list(feature.get("shape", []))
        hw = shape[1:] if (feature.get("names") or [""])[0].startswith("channel") else shape[:2]
        square = len(hw) == 2 and hw[0] == hw[1] and hw[0] % 16 == 0
        keys = replace(keys, image_size=0 if square else pp.make_config(cfg.preset).image_size)
    return keys


def model_config(cfg, D: Data, **overrides) -> pp.ModelConfig:
    """The preset's ModelConfig with image size, state and action widths taken from the data."""
    ep = D.demos.episodes[0]
    image = ep.images[D.demos.image_keys[0]]  # (T, S, S, 3)
    return pp.make_config(
        cfg.preset,
        image_size=image.shape[1],
        d_s=ep.state.shape[1],
        d_a=D.demos.actions[0].shape[1],
        n_phases=len(data.PHASES),
        **overrides,
    )


def config_record(stage, cfg, mcfg, D: Data):
    """config.json: the script config, the ModelConfig, the dataset and how it was generated."""
    return {
        "stage": stage,
        "script": asdict(cfg),
        "model": asdict(mcfg),
        "dataset": {
            "root": str(D.root),
            "fingerprint": D.fingerprint,
            "config": asdict(D.config),
            "keys": D.demos.keys.to_json(),
            "fps": D.demos.fps,
        },
        "normalizer": D.normalizer_sha256,
    }


# ----------------------------------------------------------------------------- batches, feature cache

MODEL_KEYS = ("head", "wrist", "state", "tokens", "token_mask", "actions", "phase", "valid")


class Windows:
    """Windows as batches: collated WindowDataset items (images; E runs every step), or rows
    of a feature cache when E is frozen (make_windows)."""

    def __init__(self, dataset, cache=None):
        self.dataset, self.cache = dataset, cache

    def __len__(self):
        return len(self.dataset)

    def batch(self, idx):
        if self.cache is not None:
            return {k: v[torch.as_tensor(idx, device=v.device)] for k, v in self.cache.items()}
        items = [self.dataset[int(i)] for i in idx]
        keys = MODEL_KEYS + (("box_mask",) if "box_mask" in items[0] else ())
        return {k: torch.stack([it[k] for it in items]) for k in keys}

    def chunks(self, device, size=256):
        """Every window once, in order, as batches on `device` (caches, validation)."""
        for start in range(0, len(self), size):
            yield to_device(self.batch(list(range(start, min(start + size, len(self))))), device)


def to_device(batch, device):
    return {k: v.to(device, non_blocking=True) for k, v in batch.items()}


@torch.no_grad()
def make_windows(model, D, mcfg, stage, d, cache, full_only=False, part="train"):
    """Windows of a split (one per frame t). With `cache`, what stays frozen in `stage` is
    computed once (PhasePlanModel.frozen_features): X_t (N, N_x, D), X_mask (N, N_x) and, for
    stage-2 methods with a frozen plan, Q (N, n, D) and logits (N, n, K); kept with the
    targets actions (N, H, d_a), phase (N, H), valid (N, H)."""
    windows = Windows(D.windows(part, mcfg, full_only))
    if not cache:
        return windows
    parts = {}
    for batch in windows.chunks(d.device):
        targets = ("actions", "phase", "valid") + (("box_mask",) if "box_mask" in batch else ())
        out = {**model.frozen_features(batch, stage), **{k: batch[k] for k in targets}}
        for k, v in out.items():
            parts.setdefault(k, []).append(v)
    return Windows(windows.dataset, {k: torch.cat(v) for k, v in parts.items()})


# ----------------------------------------------------------------------------- the step loop


class StageLoss(torch.nn.Module):
    """compute_loss as a forward pass, so DistributedDataParallel can wrap it."""

    def __init__(self, model, stage):
        super().__init__()
        self.model, self.stage = model, stage

    def forward(self, batch, generator=None):
        # stage 0: L_flow; stage 1: L_phase, Eq. (4); stage 2: L_flow (+ the method's auxiliary loss)
        return self.model.compute_loss(batch, self.stage, generator)


def mix_seed(*keys) -> int:
    """One 32-bit generator seed from several integers (torch's CPU generator keeps 32 bits of
    a seed, so arithmetic like seed * 2**40 + step would lose the seed)."""
    return int(np.random.SeedSequence([int(k) for k in keys]).generate_state(1)[0])


def lr_at(step, cfg):
    """Linear warm-up to cfg.lr, then cosine decay to cfg.lr / 10 at the last step."""
    if step < cfg.warmup:
        return cfg.lr * (step + 1) / cfg.warmup
    progress = (step - cfg.warmup) / max(1, cfg.steps - cfg.warmup)
    return cfg.lr * (0.1 + 0.45 * (1 + math.cos(math.pi * progress)))


def augment_views(batch, generator):
    """openpi's training augmentation of the two views, one fresh draw per window; batch["head"],
    batch["wrist"] (B, 3, S, S) in [-1, 1] -> augmented copies, the other entries as they are.
    Head: a 95% crop at a random place resized back to S x S, rotated by U(-5, 5) degrees (one
    affine resampling; the corners a rotation leaves empty are black). Both views: brightness
    x U(0.7, 1.3), contrast about the image's mean grey x U(0.6, 1.4), saturation about each pixel's
    grey x U(0.5, 1.5), clipped to [0, 1]. The wrist view keeps its geometry: where the package
    sits between the fingers is what the grasp reads."""
    out = dict(batch)
    B, dev = batch["head"].shape[0], batch["head"].device

    def u(lo, hi):  # (B,) uniform draws from the step's generator
        return lo + (hi - lo) * torch.rand(B, generator=generator, device=generator.device).to(dev)

    rgb_to_grey = torch.tensor([0.299, 0.587, 0.114], device=dev).view(1, 3, 1, 1)  # ITU-R 601 luma

    def grey(x):  # (B, 3, S, S) -> (B, 1, S, S)
        return (x * rgb_to_grey).sum(1, keepdim=True)

    for view in ("head", "wrist"):
        x = (batch[view] + 1) / 2  # (B, 3, S, S) in [0, 1]
        if view == "head":
            scale, angle = 0.95, torch.deg2rad(u(-5.0, 5.0))  # crop side / S; rotation
            shift = torch.stack([u(-1 + scale, 1 - scale), u(-1 + scale, 1 - scale)], 1)  # (B, 2) crop centre
            cos, sin = scale * torch.cos(angle), scale * torch.sin(angle)
            theta = torch.stack([torch.stack([cos, -sin, shift[:, 0]], 1), torch.stack([sin, cos, shift[:, 1]], 1)], 1)
            grid = torch.nn.functional.affine_grid(theta, list(x.shape), align_corners=False)  # (B, S, S, 2)
            x = torch.nn.functional.grid_sample(x, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        x = x * u(0.7, 1.3).view(B, 1, 1, 1)  # brightness
        mean = grey(x).mean((2, 3), keepdim=True)  # (B, 1, 1, 1)
        x = (mean + u(0.6, 1.4).view(B, 1, 1, 1) * (x - mean)).clamp(0, 1)  # contrast
        g = grey(x)
        x = (g + u(0.5, 1.5).view(B, 1, 1, 1) * (x - g)).clamp(0, 1)  # saturation
        out[view] = x * 2 - 1
    return out


class WeightEMA:
    """An exponential moving average of the trained parameters: after update n,
    theta_ema <- d theta_ema + (1 - d) theta with d = min(decay, (1 + n) / (10 + n)), so the first
    steps' weights fade fast (the warm-up of timm's and diffusers' EMA). Validation and weights.pt
    use theta_ema; the optimizer keeps stepping the trained weights."""

    def __init__(self, params, decay):
        self.params, self.decay = list(params), decay
        self.shadow = {"updates": 0, "params": [p.detach().clone() for p in self.params]}

    @torch.no_grad()
    def update(self):
        n = self.shadow["updates"]
        d = min(self.decay, (1 + n) / (10 + n))
        for avg, p in zip(self.shadow["params"], self.params):
            avg.lerp_(p, 1 - d)  # avg + (1 - d) (p - avg)
        self.shadow["updates"] = n + 1

    def load(self, shadow):
        """A checkpoint's shadow (checked against the stage's parameters)."""
        saved = shadow["params"]
        if len(saved) != len(self.params) or any(a.shape != p.shape for a, p in zip(saved, self.params)):
            raise ValueError("its EMA does not fit the parameters this stage trains")
        on_device = [a.to(p.device) for a, p in zip(saved, self.params)]
        self.shadow = {"updates": int(shadow["updates"]), "params": on_device}

    @contextmanager
    def applied(self):
        """theta_ema in the model for the block (validation), the trained weights back after it."""
        trained = [p.detach().clone() for p in self.params]
        self.copy_to_model()
        try:
            yield
        finally:
            with torch.no_grad():
                for p, w in zip(self.params, trained):
                    p.copy_(w)

    @torch.no_grad()
    def copy_to_model(self):
        for p, avg in zip(self.params, self.shadow["params"]):
            p.copy_(avg)


class StepBatches(torch.utils.data.Dataset):
    """Item s = this process's share of step s's batch. The data order is one permutation per
    epoch from a generator seeded by (seed, epoch): it depends on the seed alone, so every
    method sees the same windows at the same step, and --resume needs no saved state."""

    def __init__(self, windows, batch_size, seed, d: Dist):
        self.windows, self.B, self.seed, self.d, self.epoch = windows, batch_size, seed, d, None

    def __getitem__(self, step):
        epoch, k = divmod(step, len(self.windows) // self.B)
        if epoch != self.epoch:
            g = torch.Generator().manual_seed(mix_seed(self.seed, epoch))
            self.epoch, self.order = epoch, torch.randperm(len(self.windows), generator=g)
        return self.windows.batch(self.order[k * self.B : (k + 1) * self.B][self.d.rank :: self.d.world])


def mean_over_ranks(losses, d: Dist):
    """The loss terms averaged over the processes: every rank logs and decides alike."""
    values = torch.stack([v.detach() for v in losses.values()]).float()
    if d.world > 1:
        dist.all_reduce(values)
        values /= d.world
    return dict(zip(losses, values.tolist()))


def show(metrics):
    """A compact line: per-position lists as percentages, the rest with 4 digits."""
    return " | ".join(
        f"{k}[h=1..{len(v)}] " + " ".join(f"{100 * x:.0f}" for x in v) if isinstance(v, list) else f"{k} {v:.4g}"
        for k, v in metrics.items()
    )


def train(run, model, stage, windows, cfg, d: Dist, evaluate=None, desc=""):
    """The optimisation loop of every stage, over model.set_stage(stage)'s parameters.
    evaluate(model) -> dict runs on rank 0 every eval_every steps and at the end.
    Returns {"train": last logged losses, "val": last evaluation, "steps_per_s", "train_s"}."""
    params = model.set_stage(stage)
    if cfg.batch_size > len(windows) or cfg.batch_size % d.world:
        run.release()
        raise StageError(
            f"--batch-size {cfg.batch_size} must be at most the {len(windows)} training windows "
            f"and a multiple of the {d.world} processes"
        )
    try:
        return _train(run, model, stage, windows, cfg, d, params, evaluate, desc)
    except BaseException:
        run.release()  # another process may now resume it
        raise


def _train(run, model, stage, windows, cfg, d, params, evaluate, desc):
    run.begin()  # every input checked: the first write (--overwrite empties the folder here)
    optimizer = torch.optim.AdamW(params, lr=cfg.lr, betas=(0.9, 0.95), weight_decay=cfg.weight_decay, fused=True)
    ema = WeightEMA(params, cfg.ema) if cfg.ema > 0 else None
    start = run.restore(model, optimizer, ema)
    net = StageLoss(model, stage)
    if d.world > 1:
        net = DistributedDataParallel(net, device_ids=[d.device.index] if d.device.type == "cuda" else None)
    batches = StepBatches(windows, cfg.batch_size, cfg.seed, d)
    stream = (
        iter(
            torch.utils.data.DataLoader(
                batches,
                batch_size=None,
                sampler=range(start, cfg.steps),
                num_workers=cfg.workers,
                pin_memory=d.device.type == "cuda",
            )
        )
        if windows.cache is None and cfg.workers > 0
        else (batches[s] for s in range(start, cfg.steps))
    )
    noise = torch.Generator(d.device)
    augment = torch.Generator(d.device) if cfg.augment != "none" else None  # check_flags: no feature cache
    sums, n_sum, logged, val, eval_s = {}, 0, {}, {}, 0.0
    bar = tqdm(total=cfg.steps, initial=start, desc=desc, unit="step", disable=not d.main, dynamic_ncols=True)
    t0 = time.perf_counter()
    for step in range(start, cfg.steps):
        # 1. the step's windows (the same for every method) and learning rate
        batch = to_device(next(stream), d.device)
        for group in optimizer.param_groups:
            group["lr"] = lr_at(step, cfg)
        # 2. the stage's loss; tau and eps drawn from a generator seeded by (seed, step, rank)
        noise.manual_seed(mix_seed(cfg.seed, step, d.rank))
        if augment is not None:  # its own generator, so tau and eps are the same draws with or without it
            batch = augment_views(batch, augment.manual_seed(mix_seed(cfg.seed, step, d.rank, 1)))
        losses = net(batch, noise)
        # 3. stop on a non-finite loss before it reaches the weights; the last checkpoint stays
        values = mean_over_ranks(losses, d)
        if not math.isfinite(values["loss"]):
            raise StageError(f"loss is {values['loss']} at step {step + 1}: stopped; {kept(run)}")
        # 4. backward (DDP averages the gradients over the processes), clip, update
        optimizer.zero_grad(set_to_none=True)
        losses["loss"].backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
        if not torch.isfinite(grad_norm):
            raise StageError(f"gradient norm is {grad_norm.item()} at step {step + 1}: stopped; {kept(run)}")
        optimizer.step()
        if ema is not None:
            ema.update()
        bar.update()
        # 5. log the interval's mean losses; evaluate
        sums, n_sum, done, line = {k: sums.get(k, 0.0) + v for k, v in values.items()}, n_sum + 1, step + 1, {}
        if done % cfg.log_every == 0 or done == cfg.steps:
            logged, sums, n_sum = {k: v / n_sum for k, v in sums.items()}, {}, 0
            line = {
                "step": done,
                "lr": lr_at(step, cfg),
                **logged,
                "steps_per_s": (done - start) / (time.perf_counter() - t0 - eval_s),
            }
            bar.set_postfix(loss=f"{logged['loss']:.4f}")
        if evaluate is not None and d.main and (done % cfg.eval_every == 0 or done == cfg.steps):
            t_eval = time.perf_counter()
            with ema.applied() if ema is not None else nullcontext():
                val = evaluate(model)
            eval_s += time.perf_counter() - t_eval
            line = {"step": done, **line, **val}
            d.say(f"step {done}: {show(val)}")
        if line:
            run.log(line)
        # 6. checkpoint (model, optimizer, step: the data order and noise follow from the step)
        if done % cfg.ckpt_every == 0 and done < cfg.steps:
            run.save_checkpoint(done, model, optimizer, ema)
    bar.close()
    if ema is not None:
        ema.copy_to_model()  # what the stage saves and every later stage loads
    train_s = time.perf_counter() - t0 - eval_s
    if evaluate is not None and d.main and not val:  # resumed with no step left
        val = evaluate(model)
    return {"train": logged, "val": val, "steps_per_s": (cfg.steps - start) / max(train_s, 1e-9), "train_s": train_s}


def kept(run):
    """What a stopped run keeps and how to go on."""
    if run.ckpt.is_file():
        return f"the last good checkpoint {run.ckpt} is kept (lower --lr, then --resume)"
    return "no checkpoint was saved yet: rerun with a lower --lr and --resume (it starts from step 0)"


@torch.no_grad()
def flow_loss_on(model, windows, stage, device, seed=12345):
    """Validation L_flow, noise and tau from a fixed seed (comparable across methods and
    steps): the mean over all valid positions."""
    g, total, count = torch.Generator(device).manual_seed(seed), 0.0, 0
    for batch in windows.chunks(device):
        n = int(batch["valid"].sum())
        total, count = total + model.compute_loss(batch, stage, g)["flow"].item() * n, count + n
    return total / max(count, 1)


# ----------------------------------------------------------------------------- a finished run


@dataclass
class LoadedRun:
    """A finished run folder, ready to predict: what evaluation, execution and serving load."""

    folder: Path
    record: dict  # its config.json
    method: pp.Method  # its entry of phaseplan.METHOD_TABLE
    model: pp.PhasePlanModel  # config.json's ModelConfig, weights.pt, eval mode, on the device
    normalizer: data.QuantileNormalizer  # normalizer.json of the run root it belongs to


def run_root_of(folder) -> Path:
    """The <runs>/<preset> folder a run folder belongs to: the nearest one up holding normalizer.json."""
    for parent in [Path(folder), *Path(folder).resolve().parents]:
        if (parent / "normalizer.json").is_file():
            return parent
    raise StageError(f"{folder}: no normalizer.json in it or any folder above it (is it a run folder?)")


def load_run(folder, device="cpu", parts=None) -> LoadedRun:
    """The one way to load a trained run: its config.json's ModelConfig, weights.pt (all of
    them, or only `parts`, e.g. ("encoder", "planner")) and the normalizer of its run root."""
    folder = Path(folder)
    if not is_finished(folder):
        raise StageError(
            f"no finished run in {folder} (config.json, weights.pt and summary.json): train it with "
            f"train_planner.py / train_actions.py (--preset, --method, --seed to match the folder)"
        )
    config, weights = folder / "config.json", folder / "weights.pt"
    record, state = read_json(config), read_weights(weights)
    read_json(folder / "summary.json")
    try:
        mcfg = pp.ModelConfig(**{**record["model"], "vocab": tuple(record["model"]["vocab"])})
        model = pp.PhasePlanModel(mcfg)
        model.load_parts(state, parts) if parts else model.load_state_dict(state)
    except (KeyError, TypeError, ValueError, AssertionError, RuntimeError) as err:
        first = (str(err).strip() or type(err).__name__).splitlines()[0]
        raise StageError(f"{weights} does not fit {config} ({first})") from None
    norm_file = run_root_of(folder) / "normalizer.json"
    if record.get("normalizer") not in (None, file_digest(norm_file)):
        raise StageError(
            f"{norm_file} is not the normalizer {folder} was trained with (sha256 {record['normalizer']}, "
            f"the file has {file_digest(norm_file)}): it was edited or replaced"
        )
    normalizer = data.QuantileNormalizer.from_json(read_json(norm_file))
    return LoadedRun(folder, record, model.method, model.to(device).eval(), normalizer)


def cli(main):
    """Run a stage's main: errors as one line, Ctrl-C with the way to continue."""
    try:
        main()
    except (StageError, FlagError, data.DatasetError) as err:
        raise SystemExit(f"error: {err}") from None
    except KeyboardInterrupt:
        raise SystemExit(
            "interrupted: run the same command with --resume to continue from the last checkpoint"
        ) from None
    finally:
        if dist.is_initialized():
            dist.destroy_process_group()
