"""What the training stages (pretrain.py, train_planner.py, train_actions.py) share: StageConfig and its
flags, devices and torchrun (setup_device), where runs live (run_root, base_folder: <runs>/<preset>
[-scripted][-taskbase][/holdout|/train<N>]), the released base (install_released_base), run folders with
checkpoints and resume (Run), the dataset, split and normalizer (prepare_data), feature caches
(make_windows), the step loop (train) and a finished run (load_run, which evaluation and serving use).

Usage:
    cfg = parse_config(MyConfig, PRESETS, argv, "description")
    d = setup_device(cfg.device)
    D = prepare_data(cfg, d)
    result = train(Run(folder, record, d), model, stage, make_windows(model, D, mcfg, stage, d, True), cfg, d)
"""

from __future__ import annotations

import fcntl
import functools
import hashlib
import json
import math
import os
import re
import shutil
import time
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
BASE_DATA = ("mixture", "task")  # what the base policy is pretrained on (--base-data)
OPERATORS = data.OPERATORS  # who demonstrated the generated data (--operator)


@dataclass
class StageConfig(data.DataFlags):
    """Fields every stage has (with data.py's dataset-key flags); each script's config adds its own."""

    preset: str = opt("default", "model, dataset and run-folder preset", tuple(pp.PRESETS))
    runs: str = opt("runs", "root of the run folders: <runs>/<preset>/...")
    data: str = opt("", "a LeRobot dataset folder ('' = <runs>/<preset>/dataset, generated when missing)")
    base_data: str = opt("mixture", "the base's pretraining data (task: runs in <runs>/<preset>-taskbase)", BASE_DATA)
    operator: str = opt("human", "who demonstrates in generated data (scripted: <runs>/<preset>-scripted)", OPERATORS)
    holdout: bool = opt(False, "validate on held-out training episodes, never the reported validation split")
    train_episodes: int = opt(0, "adapt on only the first N episodes of the training split (0 = all)")
    steps: int = opt(2000, "optimizer steps")
    batch_size: int = opt(32, "windows per step, summed over all processes")
    lr: float = opt(1e-3, "peak learning rate (AdamW)")
    warmup: int = opt(100, "linear warm-up steps, then cosine decay to lr / 10")
    weight_decay: float = opt(1e-4, "AdamW weight decay")
    grad_clip: float = opt(1.0, "gradient-norm clipping")
    seed: int = opt(0, "seed of the initialisation, the data order and the flow noise")
    log_every: int = opt(50, "steps between metrics.jsonl lines")
    eval_every: int = opt(500, "steps between validation passes")
    ckpt_every: int = opt(500, "steps between checkpoints (for --resume)")
    device: str = opt("auto", "auto = CUDA when present", ("auto", "cpu", "cuda"))
    workers: int = opt(0, "DataLoader processes preparing image batches (0 = in the training loop)")
    resume: bool = opt(False, "continue an interrupted run from its last checkpoint")
    overwrite: bool = opt(False, "retrain even if the run folder holds a finished run")


# Where a stage's data and runs are: what a stage that starts another (stage 1 pretraining a missing base) passes on
PLACE_FIELDS = ("runs", "data", "base_data", "operator", "holdout", "device", "workers")
# The dataset mapping: recorded once in split.json, compared there (as dataset.keys), not per script
DATA_KEY_FIELDS = tuple(f.name for f in fields(data.DataFlags))
# How a run executes, not what it computes: not compared when a run folder is reused or resumed
RUNTIME_FIELDS = ("runs", "data", "device", "workers", "resume", "overwrite", "cache", "log_every", "eval_every")
RUNTIME_FIELDS += ("ckpt_every", *DATA_KEY_FIELDS)


def parse_config(cls, presets, argv, description):
    """A stage's flags (flags.parse_config), checked by FLAG_RULES before anything is read, written or deleted."""
    cfg = flags.parse_config(cls, presets, argv, description)
    flags.check(cfg, FLAG_RULES)
    return cfg


POSITIVE, NATURAL = (lambda v: v >= 1, ">= 1"), (lambda v: v >= 0, ">= 0")
FINITE_POSITIVE = (lambda v: math.isfinite(v) and v > 0, "a finite number > 0")
FINITE_NONNEGATIVE = (lambda v: math.isfinite(v) and v >= 0, "a finite number >= 0")
FLAG_RULES = {  # field -> (test, what it must be); checked before anything is read, written or deleted
    **dict.fromkeys(("steps", "batch_size", "log_every", "eval_every", "ckpt_every"), POSITIVE),
    **dict.fromkeys(("warmup", "workers", "seed", "train_episodes"), NATURAL),
    **dict.fromkeys(("lr", "grad_clip"), FINITE_POSITIVE),
    **dict.fromkeys(("weight_decay", "aux_weight", "box_weight"), FINITE_NONNEGATIVE),
    "name": (lambda v: v == "" or (re.fullmatch(r"[A-Za-z0-9_.=+-]+", v) and v.strip(".")), "a plain folder name"),
}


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
    """--device auto|cpu|cuda; under torchrun (WORLD_SIZE > 1) the process group: gloo, or NCCL one GPU a process."""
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
    """JSON (.json) or torch.save (anything else) into a temporary file, then a rename: never half a file."""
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


def file_digest(path) -> str:
    """sha256 (16 hex digits) of a file's bytes: what a run was made from."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:16]


def dataset_fingerprint(root) -> str:
    """sha256 of every file of a dataset folder, names and bytes, less data.py's summary.json (a report,
    rewritten on every summary): two datasets share a fingerprint only if they hold the same content."""
    root, h = Path(root), hashlib.sha256()
    for path in sorted(p for p in root.rglob("*") if p.is_file() and p != root / "summary.json"):
        h.update(str(path.relative_to(root)).encode() + b"\0" + file_digest(path).encode())
    return h.hexdigest()[:16]


class RunLock:
    """One process per run folder: an exclusive flock on <folder>/.lock (the kernel frees it however we exit)."""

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
            why = f"in use by another process (pid {holder}): wait for it, or stop it and --resume"
            raise StageError(f"{self.folder} is {why}") from None
        f.truncate(0)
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
    return data.preset_folder(cfg.runs, cfg.preset, cfg.operator)


def run_root(cfg) -> Path:
    """Where a config's runs live: preset_root, with -taskbase on the task-fitted base; below it the knob
    sweep's (--holdout) in holdout/, the adaptation-data study's (--train-episodes N) in train<N>/."""
    root = preset_root(cfg)
    root = root if cfg.base_data == "mixture" else root.with_name(f"{root.name}-taskbase")
    root = root / "holdout" if getattr(cfg, "holdout", False) else root
    return root / f"train{cfg.train_episodes}" if cfg.train_episodes else root


def base_folder(cfg) -> Path:
    """The base a config's stages start from: the mixture's, shared by the preset, or the run root's own."""
    return (preset_root(cfg) if cfg.base_data == "mixture" else run_root(cfg)) / "base"


# bases/<preset>/ holds a base that pretrain.py wrote (the mixture, the human operator; its config.json says how): like
# pi0.5's published weights, the stages start from it instead of pretraining; a base in <runs>/<preset>/base wins.
RELEASES = Path(__file__).resolve().parent / "bases"
RELEASED_BASE_DIGEST = {"default": "a7681baeaed5dedf"}  # file_digest of bases/<preset>/weights.pt
RELEASED_FILES = ("config.json", "weights.pt", "summary.json", "metrics.jsonl")


def install_released_base(cfg, mcfg: pp.ModelConfig, d) -> bool:
    """Copy bases/<preset> into an absent or empty base_folder(cfg) when the release applies (the mixture, the
    human operator, E and expert of its shape) and matches RELEASED_BASE_DIGEST; True when it was copied."""
    release, folder = RELEASES / cfg.preset, base_folder(cfg)
    if cfg.preset not in RELEASED_BASE_DIGEST or cfg.base_data != "mixture" or cfg.operator != "human":
        return False  # no release of the preset; the task-fitted regime; another operator's mixture
    if folder.exists() and any(folder.iterdir()):
        return False  # a base (or an interrupted pretraining) already there
    if not all((release / name).is_file() for name in RELEASED_FILES):
        raise StageError(f"{release}: the released base lacks one of {', '.join(RELEASED_FILES)}")
    try:  # the check load_base makes, here before anything is copied
        made, now = read_json(release / "config.json")["model"], json.loads(json.dumps(asdict(mcfg)))
        check_fields(made, now, BASE_MODEL_FIELDS, f"the released base {release}")
    except StageError as err:
        d.say(f"{err}: pretraining instead")
        return False
    digest, pinned = file_digest(release / "weights.pt"), RELEASED_BASE_DIGEST[cfg.preset]
    if digest != pinned:
        why = f"sha256 {digest}, the release is {pinned} (a damaged copy or a Git LFS pointer)"
        raise StageError(f"{release / 'weights.pt'}: {why}: restore it, or pretrain: {command('pretrain.py', cfg)}")
    d.barrier()  # every rank has decided (on the same files) before rank 0 writes
    if d.main:  # copied beside the folder, then renamed into place: never half a base
        tmp = folder.with_name(folder.name + ".tmp")
        shutil.rmtree(tmp, ignore_errors=True)
        shutil.copytree(release, tmp, ignore=lambda _, names: [n for n in names if n not in RELEASED_FILES])
        os.replace(tmp, folder)  # onto an absent or empty folder (checked above)
    d.barrier()
    d.say(f"base policy: the released one ({release}, made by pretrain.py) copied to {folder}")
    return True


def task_dataset(cfg) -> Path:
    """The task's dataset: --data, else <preset_root>/dataset (shared by every run root of the preset)."""
    return Path(cfg.data) if cfg.data else preset_root(cfg) / "dataset"


def mixture_dataset(cfg) -> Path:
    return preset_root(cfg) / "mixture"


def check_operator(cfg, root: Path):
    """Refuse a generated dataset recorded by another operator than --operator asks for."""
    made = data.dataset_operator(root)
    if not cfg.data and made is not None and made != cfg.operator:
        how = f"move it away, or pass --operator {made}"
        raise StageError(f"{root}: recorded by the {made} operator, but --operator is {cfg.operator} ({how})")


def command(script, cfg, *extra):
    """The command line that makes a missing run, for error messages."""
    words = ["python", script, "--preset", cfg.preset, *extra]
    words += ["--runs", cfg.runs] if cfg.runs != "runs" else []
    words += ["--base-data", cfg.base_data] if cfg.base_data != "mixture" else []
    words += ["--operator", cfg.operator] if cfg.operator != "human" else []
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


def comparable(record, ignore=()):
    """What two runs must share to be the same run: stage, script config (less RUNTIME_FIELDS, `ignore`), model
    (a base's or a planner's less STAGE2_MODEL_FIELDS, which a run made before them lacks), the dataset's
    content, the normalizer and the weights of the runs it started from."""
    try:
        script = {k: v for k, v in record["script"].items() if k not in RUNTIME_FIELDS + tuple(ignore)}
        dataset = {"fingerprint": record["dataset"]["fingerprint"], "keys": record["dataset"]["keys"]}
        parents = {k: v["weights_sha256"] for k, v in record.get("parents", {}).items()}  # a base has none
        model = record["model"]
        if record["stage"] != "actions":  # a base or a planner: stage 2's own fields shape nothing of it
            model = {k: v for k, v in model.items() if k not in STAGE2_MODEL_FIELDS}
        made = {"stage": record["stage"], "script": script, "model": model, "dataset": dataset}
        return made | {"normalizer": record["normalizer"], "parents": parents}
    except (KeyError, TypeError, AttributeError) as err:
        raise StageError(f"a config.json lacks the field {err}: not a run of this project") from None


def is_finished(folder):
    return (Path(folder) / "summary.json").is_file() and (Path(folder) / "weights.pt").is_file()


# Script fields a --resume may change (after a non-finite loss: a lower learning rate)
RESUMABLE_FIELDS = ("lr",)


class Run:
    """A run folder: config.json, checkpoint.pt (while unfinished), weights.pt, metrics.jsonl, summary.json
    (written last: a run is finished when it exists), .lock. Only rank 0 writes. Opening one takes the lock
    and checks; nothing is written or deleted before begin() (train() calls it once every input is checked)."""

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
        if saved is None:
            return
        finished = is_finished(self.folder)
        diff = diff_of(saved, self.record, ignore=RESUMABLE_FIELDS if resume and not finished else ())
        if diff or not (finished or resume):
            self.release()
            unfinished = "holds an unfinished run: pass --resume to continue it or --overwrite to start over"
            raise StageError(mismatch_message(self.folder, diff) if diff else f"{self.folder} {unfinished}")
        was, now = saved["script"], self.record["script"]
        self.changed = {k: (was.get(k), now.get(k)) for k in RESUMABLE_FIELDS if was.get(k) != now.get(k)}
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

    def reuse(self, what) -> dict:
        """The summary of the finished run in the folder, which is only read."""
        self.release()
        self.d.say(f"{self.folder} holds a finished {what}: reusing it (--overwrite retrains)")
        return read_json(self.folder / "summary.json")

    def log(self, line):
        if self.d.main:
            with open(self.metrics, "a") as f:
                f.write(json.dumps(line) + "\n")

    def save_checkpoint(self, step, model, optimizer):
        if self.d.main:
            atomic_write({"step": step, "model": model.state_dict(), "optimizer": optimizer.state_dict()}, self.ckpt)

    def restore(self, model, optimizer):
        """Load the last checkpoint, if any, drop metrics logged after it, note a changed --lr; returns its step."""
        step = 0
        if self.ckpt.is_file():
            ckpt = read_weights(self.ckpt, self.d.device)
            try:
                model.load_state_dict(ckpt["model"])
                optimizer.load_state_dict(ckpt["optimizer"])
                step = int(ckpt["step"])
            except (KeyError, RuntimeError, ValueError, TypeError) as err:
                why = f"not a checkpoint of this run ({str(err).splitlines()[0]})"
                raise StageError(f"{self.ckpt}: {why}; start over with --overwrite") from None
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


def diff_of(saved, current, ignore=()):
    """The first difference (field, saved, current) between what two runs were made from, or None."""
    return first_difference(comparable(saved, ignore), comparable(current, ignore))


def mismatch_message(folder, diff):
    field, was, now = diff
    if field.startswith("parents."):  # a run it started from was retrained since
        what = f"the {field.split('.')[1]} run's weights.pt with sha256 {was}, which has changed (now {now})"
        return f"{folder} was made from {what}: retrain it with --overwrite"
    return f"{folder} was made with {field} = {was!r}, this run has {field} = {now!r}: pass --overwrite to replace it"


def check_fields(saved, current, names, source):
    """Refuse a run made with other values of the fields `names`, naming the first."""
    if diff := first_difference({k: saved.get(k) for k in names}, {k: current.get(k) for k in names}):
        raise StageError(f"{source} was made with {diff[0]} = {diff[1]!r}, this run has {diff[0]} = {diff[2]!r}")


def load_parent(folder, what, make_it, mcfg, model_fields, D, same_data=True):
    """(config record, state dict) of the finished run a stage starts from, if made with these `model_fields`
    (and, same_data, from this dataset and normalizer)."""
    folder = Path(folder)
    if not is_finished(folder):
        raise StageError(f"no finished {what} in {folder}: run: {make_it}")
    record = read_json(folder / "config.json")
    check_fields(record["model"], json.loads(json.dumps(asdict(mcfg))), model_fields, f"{what} {folder}")
    if same_data:
        made = {"dataset.fingerprint": record["dataset"]["fingerprint"], "normalizer": record["normalizer"]}
        now = {"dataset.fingerprint": D.fingerprint, "normalizer": D.normalizer_sha256}
        check_fields(made, now, tuple(made), f"{what} {folder}")
    return record, read_weights(folder / "weights.pt")


def parent(folder) -> dict:
    """How a config.json names a run it started from: the folder and its weights' digest."""
    return {"folder": str(folder), "weights_sha256": file_digest(Path(folder) / "weights.pt")}


# ModelConfig fields that shape E and the action expert (the others belong to the plan path or to stage 2 alone)
PLAN_MODEL_FIELDS = ("method", "planner_queries", "planner_inputs", "planner_layers", "hist_weight", "phase_weight")
STAGE2_MODEL_FIELDS = ("history",)
BASE_MODEL_FIELDS = tuple(
    f.name for f in fields(pp.ModelConfig) if f.name not in (*PLAN_MODEL_FIELDS, *STAGE2_MODEL_FIELDS, "num_steps")
)


def load_base(folder, mcfg, D, make_it):
    """E + action-expert weights of a finished base that fits mcfg (a task-fitted one: from this very data)."""
    record = read_json(Path(folder) / "config.json") if is_finished(folder) else {}
    mixture = record.get("script", {}).get("base_data") == "mixture"
    try:
        return load_parent(folder, "base policy", make_it, mcfg, BASE_MODEL_FIELDS, D, same_data=not mixture)[1]
    except StageError as err:
        hint = " (the mixture base fits the conveyor world's data; on yours pass --base-data task)" if mixture else ""
        raise StageError(f"{err}{hint}") from None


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
        ids = instruction_ids(mcfg)
        return data.WindowDataset(
            self.demos, self.split[part], self.normalizer, mcfg.H, ids, full_only, self.box_masks, mcfg.history
        )


def instruction_ids(mcfg, say=lambda text: text):
    """A window's instruction -> its (max_tokens,) word ids and mask, of what `say` makes of it; each distinct
    instruction tokenized once (an episode has one), not once per window."""
    return functools.cache(lambda text: tuple(x[0] for x in pp.tokenize(say(text), mcfg.vocab, mcfg.max_tokens)))


_DEMOS = {}  # (dataset folder, mapping) -> (demonstrations, fingerprint): stages in one process load once


def load_once(root, keys, load):
    """(load(root, keys), dataset_fingerprint(root)), made once per process."""
    key = (str(Path(root).resolve()), keys)
    if key not in _DEMOS:
        _DEMOS[key] = load(root, keys), dataset_fingerprint(root)
    return _DEMOS[key]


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
    root, split_file = task_dataset(cfg), run_root(cfg) / "split.json"
    if not cfg.data and not (root / "meta" / "info.json").is_file() and split_file.is_file():
        root = Path(read_json(split_file)["dataset"])  # the dataset this run root was made from (e.g. your own)
    if d.main and not cfg.data and not (root / "meta" / "info.json").is_file():
        print(f"no dataset in {root}: generating the {cfg.preset} dataset ({dcfg.episodes} episodes)")
        data.generate_dataset(root, replace(dcfg, operator=cfg.operator), overwrite=True)
    d.barrier()  # rank 0 decided, the others wait
    if not (root / "meta" / "info.json").is_file():
        raise StageError(f"--data {root}: no LeRobot dataset there (meta/info.json is missing)")
    check_operator(cfg, root)
    keys = data_keys(cfg, root, split_file)
    demos, fingerprint = load_once(root, keys, lambda root, keys: data.load_demonstrations(root, keys=keys))
    n = len(demos.episodes)
    if d.main and run_root(cfg).is_dir():
        remove_stale_tmp(run_root(cfg), ("split.json.tmp", "normalizer.json.tmp"))

    def new_split():  # what the first stage of this run root writes (evaluate.py's config has no holdout)
        made = {"dataset": str(root), "fingerprint": fingerprint, "episodes": n, "val_fraction": dcfg.val_fraction}
        made |= {"split_seed": dcfg.split_seed, "keys": keys.to_json()}
        return made | split_of(n, dcfg, getattr(cfg, "holdout", False), cfg.train_episodes)

    split = shared_json(split_file, new_split, d)
    if split["fingerprint"] != fingerprint or split["episodes"] != n:
        made = f"dataset {split['dataset']} ({split['episodes']} episodes, fingerprint {split['fingerprint']})"
        now = f"{root} ({n} episodes, fingerprint {fingerprint})"
        raise StageError(f"{split_file} was made from {made}, not from {now}: use another --runs folder")
    norm_file = run_root(cfg) / "normalizer.json"
    fitted = json.loads(json.dumps(data.QuantileNormalizer.fit(demos, split["train"]).to_json()))
    norm = shared_json(norm_file, lambda: fitted, d)
    if diff := first_difference(norm, fitted):  # edited, or made from other data
        how = "it was edited or made from other data (move it away, or use another --runs folder)"
        raise StageError(f"{norm_file} has {diff[0]} = {diff[1]}, the training split gives {diff[2]}: {how}")
    parts, normalizer = {k: split[k] for k in ("train", "val")}, data.QuantileNormalizer.from_json(norm)
    return Data(root, demos, parts, normalizer, dcfg, fingerprint, file_digest(norm_file))


def split_of(n, dcfg, holdout=False, train_episodes=0) -> dict:
    """The episode split; `holdout`: the training split's last len(val) episodes validate instead (the reported
    validation split unused); `train_episodes` N: only the first N training episodes."""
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


def data_keys(cfg, root, split_file) -> data.DataKeys:
    """The run root's dataset mapping: what split.json recorded (a flag that disagrees is refused), else the
    flags and defaults; image_size 0 becomes the stored side when the cameras are square, else the preset's."""
    given = data.given_keys(cfg)  # the flags set, as DataKeys values
    saved = read_json(split_file).get("keys") if split_file.is_file() else None
    if saved is not None:
        keys = data.DataKeys.from_json(saved)
        for f, value in given.items():
            if value != getattr(keys, f):
                flag = f"--{f.replace('_', '-')} {getattr(keys, f)!r}, this run has {value!r}"
                raise StageError(f"{split_file} maps the dataset with {flag}: one mapping per --runs folder")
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
    S = ep.images[D.demos.image_keys[0]].shape[1]  # images (T, S, S, 3)
    widths = dict(d_s=ep.state.shape[1], d_a=D.demos.actions[0].shape[1], n_phases=len(data.PHASES))
    return pp.make_config(cfg.preset, image_size=S, **widths, **overrides)


def config_record(stage, cfg, mcfg, D: Data):
    """config.json: the script config, the ModelConfig, the dataset and how it was generated."""
    dataset = {"root": str(D.root), "fingerprint": D.fingerprint, "config": asdict(D.config)}
    dataset |= {"keys": D.demos.keys.to_json(), "fps": D.demos.fps}
    record = {"stage": stage, "script": asdict(cfg), "model": asdict(mcfg), "dataset": dataset}
    return {**record, "normalizer": D.normalizer_sha256}


# ----------------------------------------------------------------------------- batches, feature cache
MODEL_KEYS = ("head", "wrist", "state", "tokens", "token_mask", "actions", "phase", "valid")


class Windows:
    """Windows as batches: collated WindowDataset items (E runs every step), or rows of a feature cache."""

    def __init__(self, dataset, cache=None, extra=()):
        self.dataset, self.cache, self.extra = dataset, cache, extra  # extra: item keys beyond collate's

    def __len__(self):
        return len(self.dataset)

    def batch(self, idx):
        if self.cache is not None:
            return {k: v[torch.as_tensor(idx, device=v.device)] for k, v in self.cache.items()}
        return collate([self.dataset[int(i)] for i in idx], self.extra)

    def chunks(self, device, size=256):
        """Every window once, in order, as batches on `device` (caches, validation)."""
        for start in range(0, len(self), size):
            yield to_device(self.batch(list(range(start, min(start + size, len(self))))), device)


def collate(items, extra=()) -> dict:
    """WindowDataset items -> one batch of the model's keys, `extra` and the optional ones the items hold (not
    "speed", the boxes' belt speed: a batch holds it where a stage trains on it, else the estimator reads it)."""
    keys = MODEL_KEYS + tuple(extra) + tuple(k for k in ("box_mask", "head_past") if k in items[0])
    return {k: torch.stack([it[k] for it in items]) for k in keys}


def to_device(batch, device):
    return {k: v.to(device, non_blocking=True) for k, v in batch.items()}


@torch.no_grad()
def make_windows(model, D, mcfg, stage, d, cache, full_only=False, part="train"):
    """Windows of a split (one per frame t), with the boxes' belt speed. With `cache`, what stays frozen in
    `stage` once (frozen_features): X_t (N, N_x, D), X_mask (N, N_x) [, speed_hat (N,), Q (N, n, D), logits
    (N, n, K)], with actions, phase, valid and speed."""
    windows = Windows(D.windows(part, mcfg, full_only), extra=("speed",))
    if not cache:
        return windows
    parts = {}
    for batch in windows.chunks(d.device):
        targets = ("actions", "phase", "valid", "speed") + (("box_mask",) if "box_mask" in batch else ())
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
    """One 32-bit generator seed from several integers (torch's CPU generator keeps 32 bits of a seed)."""
    return int(np.random.SeedSequence([int(k) for k in keys]).generate_state(1)[0])


def lr_at(step, cfg):
    """Linear warm-up to cfg.lr, then cosine decay to cfg.lr / 10 at the last step."""
    if step < cfg.warmup:
        return cfg.lr * (step + 1) / cfg.warmup
    progress = (step - cfg.warmup) / max(1, cfg.steps - cfg.warmup)
    return cfg.lr * (0.1 + 0.45 * (1 + math.cos(math.pi * progress)))


class StepBatches(torch.utils.data.Dataset):
    """Item s = this process's share of step s's batch; one permutation per epoch seeded by (seed, epoch), so
    every method sees the same windows at the same step and --resume needs no saved state."""

    def __init__(self, windows, batch_size, seed, d: Dist):
        self.windows, self.B, self.seed, self.d, self.epoch = windows, batch_size, seed, d, None

    def __getitem__(self, step):
        epoch, k = divmod(step, len(self.windows) // self.B)
        if epoch != self.epoch:
            g = torch.Generator().manual_seed(mix_seed(self.seed, epoch))
            self.epoch, self.order = epoch, torch.randperm(len(self.windows), generator=g)
        return self.windows.batch(self.order[k * self.B : (k + 1) * self.B][self.d.rank :: self.d.world])


def show(metrics):
    """A compact line: per-position lists as percentages, the rest with 4 digits."""
    return " | ".join(
        f"{k}[h=1..{len(v)}] " + " ".join(f"{100 * x:.0f}" for x in v) if isinstance(v, list) else f"{k} {v:.4g}"
        for k, v in metrics.items()
    )


def train(run, model, stage, windows, cfg, d: Dist, evaluate=None, desc=""):
    """The optimisation loop of every stage over model.set_stage(stage)'s parameters; evaluate(model) -> dict
    runs on rank 0 every eval_every steps and at the end. Returns {"train", "val", "steps_per_s", "train_s"}."""
    try:
        return _train(run, model, stage, windows, cfg, d, evaluate, desc)
    except BaseException:
        run.release()  # another process may now resume it
        raise


def _train(run, model, stage, windows, cfg, d, evaluate, desc):
    params = model.set_stage(stage)
    if cfg.batch_size > len(windows) or cfg.batch_size % d.world:
        many = f"at most the {len(windows)} training windows and a multiple of the {d.world} processes"
        raise StageError(f"--batch-size {cfg.batch_size} must be {many}")
    run.begin()  # every input checked: the first write (--overwrite empties the folder here)
    optimizer = torch.optim.AdamW(params, lr=cfg.lr, betas=(0.9, 0.95), weight_decay=cfg.weight_decay, fused=True)
    start = run.restore(model, optimizer)
    net = StageLoss(model, stage)
    if d.world > 1:
        net = DistributedDataParallel(net, device_ids=[d.device.index] if d.device.type == "cuda" else None)
    batches, steps = StepBatches(windows, cfg.batch_size, cfg.seed, d), range(start, cfg.steps)
    stream = (batches[s] for s in steps)  # made in this process; image batches with --workers: in worker processes
    if windows.cache is None and cfg.workers > 0:
        kw = dict(sampler=steps, num_workers=cfg.workers, pin_memory=d.device.type == "cuda")
        stream = iter(torch.utils.data.DataLoader(batches, None, **kw))
    noise = torch.Generator(d.device)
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
        losses = net(batch, noise)
        # 3. the terms averaged over the processes (every rank decides alike); stop on a non-finite loss
        terms = torch.stack([v.detach() for v in losses.values()]).float()
        if d.world > 1:
            dist.all_reduce(terms)
            terms /= d.world
        values = dict(zip(losses, terms.tolist()))
        if not math.isfinite(values["loss"]):
            raise StageError(f"loss is {values['loss']} at step {step + 1}: stopped; {kept(run)}")
        # 4. backward (DDP averages the gradients over the processes), clip, update
        optimizer.zero_grad(set_to_none=True)
        losses["loss"].backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
        if not torch.isfinite(grad_norm):
            raise StageError(f"gradient norm is {grad_norm.item()} at step {step + 1}: stopped; {kept(run)}")
        optimizer.step()
        bar.update()
        # 5. log the interval's mean losses; evaluate
        sums, n_sum, done, line = {k: sums.get(k, 0.0) + v for k, v in values.items()}, n_sum + 1, step + 1, {}
        if done % cfg.log_every == 0 or done == cfg.steps:
            logged, sums, n_sum = {k: v / n_sum for k, v in sums.items()}, {}, 0
            speed = (done - start) / (time.perf_counter() - t0 - eval_s)
            line = {"step": done, "lr": lr_at(step, cfg), **logged, "steps_per_s": speed}
            bar.set_postfix(loss=f"{logged['loss']:.4f}")
        if evaluate is not None and d.main and (done % cfg.eval_every == 0 or done == cfg.steps):
            t_eval = time.perf_counter()
            val = evaluate(model)
            eval_s += time.perf_counter() - t_eval
            line = {"step": done, **line, **val}
            d.say(f"step {done}: {show(val)}")
        if line:
            run.log(line)
        # 6. checkpoint (model, optimizer, step: the data order and noise follow from the step)
        if done % cfg.ckpt_every == 0 and done < cfg.steps:
            run.save_checkpoint(done, model, optimizer)
    bar.close()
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
    """Validation L_flow over all valid positions, tau and noise from a fixed seed (comparable across runs)."""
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
    """The one way to load a trained run: config.json's ModelConfig, weights.pt (all, or only `parts`, e.g.
    ("encoder", "planner")) and its run root's normalizer."""
    folder = Path(folder)
    if not is_finished(folder):
        how = "train it with train_planner.py / train_actions.py (--preset, --method, --seed to match the folder)"
        raise StageError(f"no finished run in {folder} (config.json, weights.pt and summary.json): {how}")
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
    if record.get("normalizer") != file_digest(norm_file):
        digests = f"sha256 {record['normalizer']}, the file has {file_digest(norm_file)}"
        raise StageError(f"{norm_file} is not the normalizer {folder} was trained with ({digests}): edited or replaced")
    normalizer = data.QuantileNormalizer.from_json(read_json(norm_file))
    return LoadedRun(folder, record, model.method, model.to(device).eval(), normalizer)


def cli(main):
    """Run a stage's main: errors as one line, Ctrl-C with the way to continue."""
    try:
        main()
    except (StageError, FlagError, data.DatasetError) as err:
        raise SystemExit(f"error: {err}") from None
    except KeyboardInterrupt:
        raise SystemExit("interrupted: the same command with --resume continues from the last checkpoint") from None
    finally:
        if dist.is_initialized():
            dist.destroy_process_group()
