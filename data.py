"""Demonstration datasets: LeRobot v3.0 on disk, phase labels, preprocessing, H-step windows
(paper Sec. 2.1, 3.1).

  * generate_dataset        the scripted teleoperator's episodes (simulate.py) written as a
                            LeRobot v3.0 dataset, with object boxes and the operator's phase log
                            (validation only) as sidecar files
  * write_/load_lerobot_dataset   any LeRobot v3.0 dataset (image or video features) or v2.1
  * construct_phase_labels  the four phases from boxes + hand state + joint state + rules
  * preprocess_actions      WAIT jitter removal and the WAIT -> ACT re-anchoring
  * split_episodes, QuantileNormalizer, WindowDataset   the position-aligned training windows

Usage:
    python data.py [--preset tiny|default|paper]   # build runs/<preset>/dataset if absent; summary
    python data.py --data PATH [--image-keys K1,K2 --state-key K --action-key K --phase-key K]
    python data.py --preset paper --check-labels   # labels vs the teleoperator's log
"""

from __future__ import annotations

import dataclasses
import io
import time
import json
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping

import av
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
from PIL import Image


# ---- LeRobot v3.0 / v2.1 on disk ----------------------------------------------------------
"""
A LeRobot v3.0 dataset is a folder:

    meta/info.json              codebase_version "v3.0", fps, counts, path templates, and
                                `features`: dtype, shape and names of every column
    meta/stats.json             per feature: min, max, mean, std, count, q01, q10, q50, q90, q99
    meta/tasks.parquet          task strings (the pandas index) and their task_index
    meta/episodes/chunk-000/file-000.parquet
                                one row per episode: episode_index, tasks, length,
                                data/chunk_index, data/file_index, dataset_from_index,
                                dataset_to_index, videos/{key}/{chunk_index, file_index,
                                from_timestamp, to_timestamp}, stats/{key}/{stat}
    data/chunk-000/file-000.parquet
                                one row per frame, episodes back to back, one row group each;
                                file-001 starts once a file holds data_files_size_in_mb,
                                chunk-001 after chunks_size files
    videos/{key}/chunk-000/file-000.mp4
                                "video" features only: one stream per camera, episodes back to
                                back; frame t of an episode is shown at from_timestamp + t / fps

Per-frame columns: `observation.state` and `action` (fixed-size float32 lists), cameras of
dtype "image" (a struct {bytes: PNG, path} per frame: the Hugging Face `Image` feature),
`timestamp` (float32, frame_index / fps), `frame_index`, `episode_index`, `index` (global frame
number) and `task_index` (int64). Image statistics are per channel, shape (3, 1, 1), on [0, 1].

The older v2.1 layout keeps one parquet and one mp4 per episode,
data/chunk-{c:03d}/episode_{e:06d}.parquet and videos/chunk-{c:03d}/{key}/episode_{e:06d}.mp4
with c = e // chunks_size, and the episode and task tables as JSON lines in meta/episodes.jsonl
and meta/tasks.jsonl. The reader takes both layouts; the writer writes v3.0.
"""

DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
JOINT_NAMES = ["j0", "j1", "j2", "j3", "j4", "j5", "j6", "hand"]  # of an 8-wide state or action
QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}
IMAGE_ARROW_TYPE = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
BOOKKEEPING = {"timestamp": "float32", "frame_index": "int64", "episode_index": "int64",
               "index": "int64", "task_index": "int64"}


class DatasetError(ValueError):
    """A dataset on disk, or handed to the writer, is missing, malformed or inconsistent."""


@dataclass
class LeRobotEpisode:
    """One episode as numpy arrays."""

    episode_index: int
    task: str
    state: np.ndarray  # (T, d_s) float32
    action: np.ndarray  # (T, d_a) float32
    images: dict[str, np.ndarray]  # camera key -> (T, H, W, 3) uint8
    phase: np.ndarray | None = None  # (T,) int64, when a phase column was asked for

    def __len__(self) -> int:
        return len(self.state)


@dataclass
class LeRobotData:
    """A loaded dataset: its episodes in episode_index order and the metadata they came with."""

    root: Path
    fps: float
    info: dict  # meta/info.json
    stats: dict  # meta/stats.json: feature -> stat -> nested lists
    episodes: list[LeRobotEpisode] = field(default_factory=list)

    @property
    def num_frames(self) -> int:
        return sum(len(ep) for ep in self.episodes)


# -- statistics --

def _numeric_stats(x: np.ndarray) -> dict[str, np.ndarray]:
    """Statistics over the N frames of a (N, d) column, each of shape (d,)."""
    xf = x.astype(np.float64)
    stats = {"min": x.min(0), "max": x.max(0), "mean": xf.mean(0), "std": xf.std(0),
             "count": np.array([len(x)])}
    return stats | {name: np.quantile(xf, q, axis=0) for name, q in QUANTILES.items()}


def _image_histogram(images: np.ndarray) -> np.ndarray:
    """How often each uint8 value occurs per channel: (T, H, W, 3) -> (3, 256)."""
    return np.stack([np.bincount(images[..., c].ravel(), minlength=256) for c in range(3)])


def _histogram_stats(hist: np.ndarray, num_frames: int) -> dict[str, np.ndarray]:
    """Exact per-channel image statistics on [0, 1] from value counts (3, 256); each (3, 1, 1)."""
    values = np.arange(256) / 255.0  # (256,)
    n = hist.sum(1)  # (3,) pixels per channel
    mean = hist @ values / n
    present = hist > 0
    stats = {"min": values[present.argmax(1)], "max": values[255 - present[:, ::-1].argmax(1)],
             "mean": mean, "std": np.sqrt(np.maximum(hist @ values**2 / n - mean**2, 0.0))}
    cum = hist.cumsum(1)  # (3, 256): the k-th smallest pixel (from 0) is the first value with cum > k
    for name, q in QUANTILES.items():
        pos = q * (n - 1)  # numpy's "linear" quantile: interpolate between two order statistics
        lo, hi = np.floor(pos).astype(int), np.ceil(pos).astype(int)
        v_lo = values[[np.searchsorted(cum[c], lo[c], side="right") for c in range(3)]]
        v_hi = values[[np.searchsorted(cum[c], hi[c], side="right") for c in range(3)]]
        stats[name] = v_lo + (v_hi - v_lo) * (pos - lo)
    stats = {k: v.reshape(3, 1, 1) for k, v in stats.items()}
    stats["count"] = np.array([num_frames])
    return {k: stats[k] for k in ("min", "max", "mean", "std", "count", *QUANTILES)}  # LeRobot's order


def _as_lists(stats: dict[str, np.ndarray]) -> dict[str, list]:
    return {name: np.asarray(v).tolist() for name, v in stats.items()}


# -- writer --

def _arrow_type(spec: dict) -> pa.DataType:
    """Parquet column type of a feature: PNG struct, scalar, or fixed-size list."""
    if spec["dtype"] == "image":
        return IMAGE_ARROW_TYPE
    scalar = pa.from_numpy_dtype(np.dtype(spec["dtype"]))
    return scalar if spec["shape"] == [1] else pa.list_(scalar, spec["shape"][0])


def _hf_feature(spec: dict) -> dict:
    """The Hugging Face `datasets` description of a feature, kept in the parquet schema metadata."""
    if spec["dtype"] == "image":
        return {"_type": "Image"}
    value = {"dtype": spec["dtype"], "_type": "Value"}
    return value if spec["shape"] == [1] else {"feature": value, "length": spec["shape"][0], "_type": "List"}


def _arrow_column(values: np.ndarray, spec: dict) -> pa.Array:
    """(T,) or (T, d) numbers, or (T, H, W, 3) uint8 frames as PNG, -> a column of `spec`'s type."""
    if spec["dtype"] == "image":
        pngs = []
        for t, frame in enumerate(values):
            buf = io.BytesIO()
            Image.fromarray(frame).save(buf, format="PNG")
            pngs.append({"bytes": buf.getvalue(), "path": f"frame-{t:06d}.png"})
        return pa.array(pngs, type=IMAGE_ARROW_TYPE)
    flat = pa.array(values.reshape(-1).astype(spec["dtype"]))
    return flat if spec["shape"] == [1] else pa.FixedSizeListArray.from_arrays(flat, spec["shape"][0])


def _check_episode(raw: Mapping[str, Any], e: int) -> dict[str, Any]:
    """One input episode as arrays: state/action (T, d) float32, cameras (T, H, W, 3) uint8, extras."""
    if not isinstance(raw.get("task"), str):
        raise DatasetError(f"episode {e}: 'task' must be a string")
    ep: dict[str, Any] = {}
    for key in ("observation.state", "action"):
        if key not in raw:
            raise DatasetError(f"episode {e}: no {key!r} (keys: {sorted(raw)})")
        ep[key] = x = np.asarray(raw[key], dtype=np.float32)
        if x.ndim != 2 or len(x) == 0:
            raise DatasetError(f"episode {e}: {key!r} must be (T, d) with T > 0, got shape {x.shape}")
        bad = np.argwhere(~np.isfinite(x))
        if len(bad):
            raise DatasetError(f"episode {e}: {key!r} is not finite at frame {bad[0][0]}")
    for key, value in raw.items():
        if key in ep or key == "task":
            continue
        x = np.asarray(value)
        if x.ndim == 4 and (x.dtype != np.uint8 or x.shape[-1] != 3):
            raise DatasetError(f"episode {e}: camera {key!r} must be (T, H, W, 3) uint8, "
                               f"got {x.dtype} {x.shape}")
        if x.ndim not in (1, 2, 4) or x.dtype.kind not in "biuf":
            raise DatasetError(f"episode {e}: column {key!r} must be numbers (T,), (T, d) or "
                               f"(T, H, W, 3), got {x.dtype} {x.shape}")
        ep[key] = x if x.ndim == 4 else x.astype(np.float32 if x.dtype.kind == "f" else np.int64)
    T = len(ep["observation.state"])
    for key, x in ep.items():
        if len(x) != T:
            raise DatasetError(f"episode {e}: {key!r} has {len(x)} frames, 'observation.state' has {T}")
    return ep


def _infer_features(ep: dict[str, np.ndarray], image_storage: str) -> dict[str, dict]:
    """info.json `features` from the first episode: cameras, then numeric columns, then bookkeeping."""
    image_names = ["height", "width", "channels"]
    features = {k: {"dtype": image_storage, "shape": list(x.shape[1:]), "names": image_names}
                for k, x in ep.items() if x.ndim == 4}
    for key, x in ep.items():
        if x.ndim < 4:
            width = 1 if x.ndim == 1 else x.shape[1]
            joints = key in ("observation.state", "action") and width == len(JOINT_NAMES)
            features[key] = {"dtype": str(x.dtype), "shape": [width], "names": JOINT_NAMES if joints else None}
    return features | {k: {"dtype": d, "shape": [1], "names": None} for k, d in BOOKKEEPING.items()}


def _next_file(chunk: int, file: int, chunks_size: int) -> tuple[int, int]:
    """The (chunk_index, file_index) after this one: files 0..chunks_size-1 fill a chunk."""
    return (chunk + 1, 0) if file + 1 == chunks_size else (chunk, file + 1)


class _DataFiles:
    """Appends each episode as a row group to data/chunk-CCC/file-FFF.parquet, up to a size per file."""

    def __init__(self, root: Path, schema: pa.Schema, max_mb: float, chunks_size: int):
        self.root, self.schema, self.max_bytes, self.chunks_size = root, schema, max_mb * 2**20, chunks_size
        self.chunk = self.file = self.size = 0
        self.writer: pq.ParquetWriter | None = None

    def write(self, table: pa.Table) -> tuple[int, int]:
        if self.writer is not None and self.size + table.nbytes >= self.max_bytes:
            self.close()
            self.chunk, self.file = _next_file(self.chunk, self.file, self.chunks_size)
        if self.writer is None:
            path = self.root / DATA_PATH.format(chunk_index=self.chunk, file_index=self.file)
            path.parent.mkdir(parents=True, exist_ok=True)
            self.writer, self.size = pq.ParquetWriter(path, self.schema), 0
        self.writer.write_table(table)
        self.size += table.nbytes  # PNG bytes do not compress further: close to the size on disk
        return self.chunk, self.file

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None


class _VideoFiles:
    """Encodes one camera's episodes back to back into videos/{key}/chunk-CCC/file-FFF.mp4."""

    def __init__(self, root: Path, key: str, fps: int, codec: str, max_mb: float, chunks_size: int):
        self.root, self.key, self.fps, self.codec = root, key, fps, codec
        self.max_bytes, self.chunks_size = max_mb * 2**20, chunks_size
        self.chunk = self.file = self.size = self.n = 0
        self.container = self.stream = self.first_path = None

    def write(self, frames: np.ndarray) -> tuple[int, int, float, float]:
        """Encode (T, H, W, 3) uint8 frames; return chunk, file, from_timestamp, to_timestamp."""
        if self.container is not None and self.size >= self.max_bytes:
            self.close()
            self.chunk, self.file = _next_file(self.chunk, self.file, self.chunks_size)
        if self.container is None:
            path = self.root / VIDEO_PATH.format(video_key=self.key, chunk_index=self.chunk,
                                                 file_index=self.file)
            path.parent.mkdir(parents=True, exist_ok=True)
            self.first_path = self.first_path or path
            self.container = av.open(str(path), "w", options={"movflags": "faststart"})
            # LeRobot's encoder settings: a key frame every 2 frames, constant quality 30, yuv420p.
            options = {"g": "2", "crf": "30"}
            self.stream = self.container.add_stream(self.codec, rate=self.fps, options=options)
            self.stream.height, self.stream.width, self.stream.pix_fmt = *frames.shape[1:3], "yuv420p"
            self.size = self.n = 0
        from_ts = self.n / self.fps
        for frame in frames:
            video_frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="rgb24")
            video_frame.pts = self.n  # frame n of the file is shown at n / fps seconds
            self.n += 1
            self._mux(self.stream.encode(video_frame))
        return self.chunk, self.file, from_ts, self.n / self.fps

    def _mux(self, packets: list[av.Packet]) -> None:
        for packet in packets:
            self.container.mux(packet)
            self.size += packet.size

    def close(self) -> None:
        if self.container is not None:
            self._mux(self.stream.encode(None))  # flush the frames the encoder still holds
            self.container.close()
            self.container = None

    def info(self) -> dict:
        """The `info` block of a LeRobot video feature, read back from the first file."""
        with av.open(str(self.first_path)) as container:
            s = container.streams.video[0]
            return {"video.height": s.height, "video.width": s.width,
                    "video.codec": s.codec_context.codec.canonical_name, "video.pix_fmt": s.pix_fmt,
                    "video.is_depth_map": False, "video.fps": int(self.fps), "video.channels": 3,
                    "has_audio": False}


def _write_tasks(path: Path, tasks: list[str]) -> None:
    """meta/tasks.parquet as pandas writes a frame indexed by task string with a task_index column."""
    text = {"pandas_type": "unicode", "numpy_type": "object"}
    pandas_meta = {
        "index_columns": ["__index_level_0__"],
        "column_indexes": [{"name": None, "field_name": None, **text, "metadata": {"encoding": "UTF-8"}}],
        "columns": [{"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
                     "numpy_type": "int64", "metadata": None},
                    {"name": None, "field_name": "__index_level_0__", **text, "metadata": None}],
        "attributes": {}, "creator": {"library": "pyarrow", "version": pa.__version__}}
    table = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()),
                      "__index_level_0__": pa.array(tasks, pa.large_string())})
    pq.write_table(table.replace_schema_metadata({"pandas": json.dumps(pandas_meta)}), path)


def write_lerobot_dataset(
    root: str | Path,
    episodes: Iterable[Mapping[str, Any]],
    fps: int,
    robot_type: str = "conveyor_arm",
    image_storage: str = "image",
    video_codec: str = "libsvtav1",
    overwrite: bool = False,
    extra_features: dict[str, dict] | None = None,
    chunks_size: int = 1000,
    data_files_size_in_mb: float = 100,
    video_files_size_in_mb: float = 200,
) -> Path:
    """Write episodes as a LeRobot v3.0 dataset at `root`; return `root`.

    Each episode is a dict: "task" (str), "observation.state" (T, d_s), "action" (T, d_a), cameras
    (T, H, W, 3) uint8 under any key (e.g. "observation.images.head"), and optional extra per-frame
    numeric columns (T,) or (T, d). `image_storage` is "image" (PNG in the parquet) or "video" (one
    mp4 stream per camera, encoded with `video_codec`: "libsvtav1", "h264" or "hevc").
    `extra_features` overrides inferred feature specs ({"dtype", "shape", "names"}) by key.
    Episodes are streamed, one held at a time. The dataset is built in a temporary folder beside
    `root` and renamed into place when complete; an existing non-empty `root` is replaced only
    with overwrite=True.
    """
    root = Path(root)
    if image_storage not in ("image", "video"):
        raise DatasetError(f"image_storage must be 'image' or 'video', got {image_storage!r}")
    if root.exists() and (not root.is_dir() or (any(root.iterdir()) and not overwrite)):
        raise DatasetError(f"refusing to overwrite {root}: it exists and is not an empty folder "
                           f"(pass overwrite=True to replace it)")
    root.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{root.name}.tmp-", dir=root.parent))
    try:
        writer = _DatasetWriter(tmp, fps, image_storage, video_codec, extra_features or {}, chunks_size,
                                data_files_size_in_mb, video_files_size_in_mb)
        for raw in episodes:
            writer.add(raw)
        writer.finish(robot_type)
        if root.exists():
            old = tmp.with_name(tmp.name.replace(".tmp-", ".old-"))
            root.rename(old)
            tmp.rename(root)
            shutil.rmtree(old)
        else:
            tmp.rename(root)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return root


class _DatasetWriter:
    """Streams episodes into a v3.0 folder: frames and videos as they come, the metadata at the end."""

    def __init__(self, root: Path, fps: int, image_storage: str, video_codec: str,
                 extra_features: dict[str, dict], chunks_size: int, data_mb: float, video_mb: float):
        self.root, self.fps, self.image_storage, self.video_codec = root, fps, image_storage, video_codec
        self.extra_features, self.chunks_size, self.data_mb, self.video_mb = (
            extra_features, chunks_size, data_mb, video_mb)
        self.features: dict[str, dict] = {}  # info.json features, fixed by the first episode
        self.tasks: dict[str, int] = {}  # task string -> task_index, in order of first appearance
        self.rows: list[dict] = []  # meta/episodes rows
        self.numeric: dict[str, list[np.ndarray]] = {}  # feature -> per-episode (T, d), for global stats
        self.hists: dict[str, np.ndarray] = {}  # camera -> (3, 256) value counts, for global stats
        self.total = 0  # frames written so far

    def _start(self, ep: dict[str, np.ndarray]) -> None:
        self.features = _infer_features(ep, self.image_storage) | {
            k: dict(v) for k, v in self.extra_features.items()}
        self.columns = {k: f for k, f in self.features.items() if f["dtype"] != "video"}  # in the parquet
        hf = json.dumps({"info": {"features": {k: _hf_feature(f) for k, f in self.columns.items()}}})
        self.schema = pa.schema([(k, _arrow_type(f)) for k, f in self.columns.items()],
                                metadata={"huggingface": hf})
        self.data_files = _DataFiles(self.root, self.schema, self.data_mb, self.chunks_size)
        self.videos = {k: _VideoFiles(self.root, k, self.fps, self.video_codec, self.video_mb,
                                      self.chunks_size)
                       for k, f in self.features.items() if f["dtype"] == "video"}

    def add(self, raw: Mapping[str, Any]) -> None:
        e = len(self.rows)
        ep = _check_episode(raw, e)
        if not self.features:
            self._start(ep)
        expected = sorted(set(self.features) - set(BOOKKEEPING))
        if sorted(ep) != expected:
            raise DatasetError(f"episode {e}: columns {sorted(ep)} differ from episode 0's {expected}")
        for key, x in ep.items():
            if (list(x.shape[1:]) or [1]) != self.features[key]["shape"]:
                raise DatasetError(f"episode {e}: {key!r} has shape {list(x.shape[1:])} per frame, "
                                   f"the dataset has {self.features[key]['shape']}")
        T, t = len(ep["observation.state"]), np.arange(len(ep["observation.state"]))
        task_index = self.tasks.setdefault(raw["task"], len(self.tasks))
        ep |= {"timestamp": t / self.fps, "frame_index": t, "episode_index": np.full(T, e),
               "index": self.total + t, "task_index": np.full(T, task_index)}

        table = pa.table({k: _arrow_column(ep[k], f) for k, f in self.columns.items()}, schema=self.schema)
        chunk, file = self.data_files.write(table)
        row = {"episode_index": e, "tasks": [raw["task"]], "length": T, "data/chunk_index": chunk,
               "data/file_index": file, "dataset_from_index": self.total, "dataset_to_index": self.total + T}
        for key, video in self.videos.items():
            v_chunk, v_file, from_ts, to_ts = video.write(ep[key])
            row |= {f"videos/{key}/chunk_index": v_chunk, f"videos/{key}/file_index": v_file,
                    f"videos/{key}/from_timestamp": from_ts, f"videos/{key}/to_timestamp": to_ts}
        for key, stats in self._episode_stats(ep, T).items():
            row |= {f"stats/{key}/{name}": v for name, v in _as_lists(stats).items()}
        self.rows.append(row | {"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0})
        self.total += T

    def _episode_stats(self, ep: dict[str, np.ndarray], T: int) -> dict[str, dict[str, np.ndarray]]:
        """This episode's stats per feature; also keeps what the dataset-wide stats need."""
        stats = {}
        for key, f in self.features.items():
            if f["dtype"] in ("image", "video"):
                hist = _image_histogram(ep[key])  # (3, 256)
                self.hists[key] = self.hists.get(key, 0) + hist
                stats[key] = _histogram_stats(hist, T)
            else:
                x = ep[key].astype(f["dtype"]).reshape(T, -1)  # (T, d), as stored
                self.numeric.setdefault(key, []).append(x)
                stats[key] = _numeric_stats(x)
        return stats

    def finish(self, robot_type: str) -> None:
        if not self.rows:
            raise DatasetError("no episodes to write")
        self.data_files.close()
        for key, video in self.videos.items():
            video.close()
            self.features[key]["info"] = video.info()
        stats = {k: _histogram_stats(self.hists[k], self.total) if k in self.hists
                 else _numeric_stats(np.concatenate(self.numeric[k])) for k in self.features}
        meta = self.root / "meta"
        (meta / "episodes/chunk-000").mkdir(parents=True)
        pq.write_table(pa.Table.from_pylist(self.rows), meta / "episodes/chunk-000/file-000.parquet")
        _write_tasks(meta / "tasks.parquet", list(self.tasks))
        n = len(self.rows)
        info = {"codebase_version": "v3.0", "robot_type": robot_type, "total_episodes": n,
                "total_frames": self.total, "total_tasks": len(self.tasks), "chunks_size": self.chunks_size,
                "data_files_size_in_mb": self.data_mb, "video_files_size_in_mb": self.video_mb,
                "fps": self.fps, "splits": {"train": f"0:{n}"}, "data_path": DATA_PATH,
                "video_path": VIDEO_PATH if self.videos else None, "features": self.features}
        (meta / "info.json").write_text(json.dumps(info, indent=4))
        (meta / "stats.json").write_text(json.dumps({k: _as_lists(s) for k, s in stats.items()}, indent=4))


# -- reader --

def _read_json(path: Path, lines: bool = False) -> Any:
    """A JSON file, or with lines=True a JSON-lines file as a list."""
    if not path.is_file():
        raise DatasetError(f"{path} not found")
    try:
        text = path.read_text()
        return [json.loads(line) for line in text.splitlines() if line.strip()] if lines else json.loads(text)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise DatasetError(f"{path} is not valid JSON: {err}") from None


def _read_info(root: Path) -> dict:
    path = root / "meta" / "info.json"
    if not path.is_file():
        raise DatasetError(f"{path} not found: {root} is not a LeRobot dataset")
    info = _read_json(path)
    for key in ("codebase_version", "fps", "features", "data_path"):
        if not isinstance(info, dict) or key not in info:
            raise DatasetError(f"{path} has no {key!r} entry")
    if info["codebase_version"] not in ("v3.0", "v2.1", "v2.0"):
        raise DatasetError(f"{path}: unsupported codebase_version {info['codebase_version']!r} "
                           f"(readable: v3.0, v2.1, v2.0)")
    return info


def _read_table(path: Path, columns: list[str], optional: tuple[str, ...] = ()) -> pa.Table:
    """The named columns of a parquet file, plus those of `optional` it has."""
    if not path.is_file():
        raise DatasetError(f"{path} not found")
    try:
        names = pq.read_schema(path).names
        missing = [c for c in columns if c not in names]
        if missing:
            raise DatasetError(f"{path} has no column {missing[0]!r} (columns: {', '.join(names)})")
        return pq.read_table(path, columns=columns + [c for c in optional if c in names])
    except (OSError, pa.ArrowException) as err:
        raise DatasetError(f"cannot read {path}: {err}") from None


def _episode_refs(root: Path, info: dict, video_keys: list[str]) -> list[dict]:
    """Where each episode lives: index, task, length, data file, and per camera (mp4 path, from_timestamp)."""
    if video_keys and not info.get("video_path"):
        raise DatasetError(f"{root / 'meta/info.json'}: video features {video_keys} but no 'video_path'")
    refs = []
    if info["codebase_version"] == "v3.0":
        files = sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
        if not files:
            raise DatasetError(f"no episode table meta/episodes/chunk-*/file-*.parquet in {root}")
        columns = ["episode_index", "tasks", "length", "data/chunk_index", "data/file_index"]
        columns += [f"videos/{k}/{c}" for k in video_keys
                    for c in ("chunk_index", "file_index", "from_timestamp")]
        for row in (r for path in files for r in _read_table(path, columns).to_pylist()):
            data = info["data_path"].format(chunk_index=row["data/chunk_index"],
                                            file_index=row["data/file_index"])
            videos = {k: (root / info["video_path"].format(video_key=k,
                                                           chunk_index=row[f"videos/{k}/chunk_index"],
                                                           file_index=row[f"videos/{k}/file_index"]),
                          row[f"videos/{k}/from_timestamp"]) for k in video_keys}
            refs.append({"episode_index": row["episode_index"], "task": (row["tasks"] or [""])[0],
                         "length": row["length"], "data": root / data, "videos": videos})
    else:  # v2.x: one parquet and one mp4 per episode, each starting at time 0
        for row in _read_json(root / "meta" / "episodes.jsonl", lines=True):
            e = row["episode_index"]
            chunk = e // info.get("chunks_size", 1000)
            data = info["data_path"].format(episode_chunk=chunk, episode_index=e)
            videos = {k: (root / info["video_path"].format(episode_chunk=chunk, video_key=k, episode_index=e),
                          0.0) for k in video_keys}
            refs.append({"episode_index": e, "task": (row.get("tasks") or [""])[0],
                         "length": row.get("length"), "data": root / data, "videos": videos})
    return sorted(refs, key=lambda r: r["episode_index"])


def _matrix(table: pa.Table, key: str, width: int, path: Path) -> np.ndarray:
    """A numeric column as (N, d), checking d against the width info.json gives."""
    col = table.column(key).combine_chunks()
    is_list = pa.types.is_list(col.type) or pa.types.is_large_list(col.type)
    if pa.types.is_fixed_size_list(col.type):
        d = col.type.list_size
    elif is_list:
        lengths = np.unique(pc.list_value_length(col).to_numpy(zero_copy_only=False))
        if len(lengths) > 1:
            raise DatasetError(f"{path}: rows of column {key!r} have different widths {lengths.tolist()}")
        d = int(lengths[0]) if len(lengths) else width
    else:
        d = 1
    if d != width:
        raise DatasetError(f"{path}: column {key!r} has width {d}, but meta/info.json gives shape [{width}]")
    values = col.flatten() if is_list or pa.types.is_fixed_size_list(col.type) else col
    return values.to_numpy(zero_copy_only=False).reshape(-1, d)


def _episode_rows(episode_col: np.ndarray, frame_col: np.ndarray, ref: dict, path: Path) -> slice:
    """The rows of one episode in its data file: contiguous, with frame_index 0, 1, ..., T-1."""
    e = ref["episode_index"]
    rows = np.flatnonzero(episode_col == e)
    if len(rows) == 0:
        raise DatasetError(f"{path}: no frames of episode {e}")
    gaps = np.flatnonzero(np.diff(rows) != 1)
    if len(gaps):
        raise DatasetError(f"{path}: frames of episode {e} are not contiguous: "
                           f"rows {rows[gaps[0]]} and {rows[gaps[0] + 1]} are apart")
    wrong = np.flatnonzero(frame_col[rows] != np.arange(len(rows)))
    if len(wrong):
        raise DatasetError(f"{path}: frames of episode {e} are not contiguous: its frame {wrong[0]} "
                           f"has frame_index {frame_col[rows[wrong[0]]]}")
    if ref["length"] is not None and len(rows) != ref["length"]:
        raise DatasetError(f"{path}: episode {e} has {len(rows)} frames, "
                           f"its episode metadata says {ref['length']}")
    return slice(int(rows[0]), int(rows[-1]) + 1)


def _check_finite(x: np.ndarray, key: str, e: int, path: Path) -> None:
    bad = np.argwhere(~np.isfinite(x))
    if len(bad):
        frame, dim = bad[0]
        raise DatasetError(f"{path}: {key!r} is {x[frame, dim]} in episode {e}, frame {frame} (dim {dim})")


def _decode_pngs(column: pa.ChunkedArray, key: str, shape: list[int], e: int, path: Path) -> np.ndarray:
    """One episode's image column (struct {bytes, path}) -> (T, H, W, 3) uint8."""
    blobs = column.combine_chunks().flatten()[column.type.get_field_index("bytes")].to_pylist()
    out = np.empty((len(blobs), *shape), np.uint8)  # (T, H, W, 3)
    for t, blob in enumerate(blobs):
        try:
            frame = np.asarray(Image.open(io.BytesIO(blob or b"")).convert("RGB"))  # (H, W, 3)
        except (OSError, ValueError) as err:
            raise DatasetError(f"{path}: cannot decode {key!r} of episode {e}, frame {t}: {err}") from None
        if frame.shape != out.shape[1:]:
            raise DatasetError(f"{path}: {key!r} of episode {e}, frame {t} is {frame.shape}, "
                               f"meta/info.json says {tuple(shape)}")
        out[t] = frame
    return out


def _decode_video(path: Path, key: str, e: int) -> tuple[np.ndarray, np.ndarray]:
    """Every frame of an mp4 (AV1, H.264, ...): frames (N, H, W, 3) uint8 and times (N,) in seconds."""
    if not path.is_file():
        raise DatasetError(f"video file {path} not found ({key!r}, episode {e})")
    frames, times = [], []
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            stream.thread_type = "AUTO"
            for frame in container.decode(stream):
                frames.append(frame.to_ndarray(format="rgb24"))
                times.append(float(frame.time))
    except (av.FFmpegError, IndexError, OSError) as err:
        raise DatasetError(f"cannot read video file {path} ({key!r}, episode {e}): {err}") from None
    if not frames:
        raise DatasetError(f"video file {path} has no frames ({key!r}, episode {e})")
    return np.stack(frames), np.asarray(times)


def _frames_at(video: tuple[np.ndarray, np.ndarray], query: np.ndarray, fps: float, path: Path, key: str,
               e: int) -> np.ndarray:
    """For each query time (T,), the nearest decoded frame, which must lie within 1 / (2 fps)."""
    frames, times = video
    after = np.searchsorted(times, query).clip(0, len(times) - 1)  # (T,) first frame at or after
    before = (after - 1).clip(0)
    j = np.where(np.abs(times[before] - query) <= np.abs(times[after] - query), before, after)
    far = np.flatnonzero(np.abs(times[j] - query) > 0.5 / fps)
    if len(far):
        t = far[0]
        raise DatasetError(f"video file {path} has no frame at {query[t]:.3f} s for {key!r} of episode {e}, "
                           f"frame {t} (nearest: {times[j[t]]:.3f} s)")
    if len(j) and np.all(np.diff(j) == 1):  # the usual case: a run of frames, returned as a view
        return frames[j[0]:j[-1] + 1]
    return frames[j]


def load_lerobot_dataset(
    root: str | Path,
    image_keys: tuple[str, ...] = ("observation.images.head", "observation.images.wrist"),
    state_key: str = "observation.state",
    action_key: str = "action",
    phase_key: str | None = None,
) -> LeRobotData:
    """Load a LeRobot dataset (v3.0 with image or video features, or v2.1) into numpy arrays.

    Each episode comes back whole: state (T, d_s) and action (T, d_a) float32, one (T, H, W, 3)
    uint8 array per camera in `image_keys`, its task string, and the `phase_key` column (T,)
    int64 when given. A video frame is matched by time: frame t of an episode is the decoded frame
    nearest to from_timestamp + timestamp[t], within half a frame period. Stats come from
    meta/stats.json; where it lacks state or action (v2.1 keeps per-episode stats only), theirs
    are computed from the loaded arrays. Anything malformed raises DatasetError naming the file
    and the episode, frame or field.
    """
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"dataset folder {root} not found")
    info = _read_info(root)
    features, fps = info["features"], float(info["fps"])
    extra = [phase_key] if phase_key else []
    for key in (state_key, action_key, *image_keys, *extra):
        if key not in features:
            raise DatasetError(f"{root / 'meta/info.json'}: no feature {key!r} "
                               f"(features: {', '.join(features)})")
    png_keys = [k for k in image_keys if features[k]["dtype"] == "image"]
    refs = _episode_refs(root, info, [k for k in image_keys if features[k]["dtype"] == "video"])
    by_file: dict[Path, list[dict]] = {}
    for ref in refs:
        by_file.setdefault(ref["data"], []).append(ref)

    videos: dict[Path, tuple[np.ndarray, np.ndarray]] = {}  # decoded mp4 files, shared by their episodes
    episodes = []
    for path, file_refs in by_file.items():
        table = _read_table(path, [state_key, action_key, "episode_index", "frame_index", *png_keys, *extra],
                            optional=("timestamp",))
        state = _matrix(table, state_key, features[state_key]["shape"][0], path)  # (N, d_s)
        action = _matrix(table, action_key, features[action_key]["shape"][0], path)  # (N, d_a)
        episode_col, frame_col = table["episode_index"].to_numpy(), table["frame_index"].to_numpy()  # (N,)
        has_time = "timestamp" in table.column_names
        times = table["timestamp"].to_numpy() if has_time else frame_col / fps  # (N,) seconds
        for ref in file_refs:
            e = ref["episode_index"]
            rows = _episode_rows(episode_col, frame_col, ref, path)
            ep_state, ep_action = state[rows].astype(np.float32), action[rows].astype(np.float32)
            _check_finite(ep_state, state_key, e, path)
            _check_finite(ep_action, action_key, e, path)
            images = {}
            for key in image_keys:
                if key in png_keys:
                    images[key] = _decode_pngs(table[key][rows], key, features[key]["shape"], e, path)
                    continue
                video_path, from_ts = ref["videos"][key]
                if video_path not in videos:
                    videos[video_path] = _decode_video(video_path, key, e)
                query = from_ts + times[rows].astype(np.float64)  # (T,) seconds into the mp4
                images[key] = _frames_at(videos[video_path], query, fps, video_path, key, e)
            phase = table[phase_key].to_numpy()[rows].astype(np.int64) if phase_key else None
            episodes.append(LeRobotEpisode(e, ref["task"], ep_state, ep_action, images, phase))
    return LeRobotData(root, fps, info, _read_stats(root, episodes, state_key, action_key), episodes)


def _read_stats(root: Path, episodes: list[LeRobotEpisode], state_key: str, action_key: str) -> dict:
    path = root / "meta" / "stats.json"
    stats = _read_json(path) if path.is_file() else {}
    for key, attr in ((state_key, "state"), (action_key, "action")):
        if key not in stats and episodes:
            stats[key] = _as_lists(_numeric_stats(np.concatenate([getattr(ep, attr) for ep in episodes])))
    return stats


# ---- Index convention, phases, presets ------------------------------------------------------
"""
Index convention (used everywhere in this project): the chunk predicted at frame t is
A_t = (a_{t+1}, ..., a_{t+H}); position h = 1..H holds the action row recorded at frame t+h-1
and the phase label z_{t+h} of that same frame. Positions past the episode's end are invalid
(valid mask 0, padded with the last row). A window is *full* when all H positions lie inside
the episode (t <= T - H) and *cross-phase* when its valid ground-truth labels hold more than
one phase. Metrics use full windows.
"""

PHASES = ("WAIT", "ACT", "RELEASE", "RETURN_HOME")
WAIT, ACT, RELEASE, RETURN_HOME = range(4)
IMAGE_KEYS = ("observation.images.head", "observation.images.wrist")
BOXES_FILE = "annotations/boxes.jsonl"                               # per-frame object boxes
PHASE_LOG_FILE = "annotations/teleop_phase_log.validation_only.parquet"  # never a training input
EPISODES_FILE = "annotations/episodes.jsonl"                         # seed and belt speed per episode
PAPER_COUNTS = {"episodes": 325, "frames": 40129, "val_windows": 3584, "val_cross_windows": 1613}


@dataclass
class DataConfig:
    """How the synthetic demonstration dataset is generated and cut into windows."""

    episodes: int = 100            # demonstrations to record (only successful ones are kept)
    seed: int = 0                  # episode i is recorded from world seed `seed + i` (+ skips)
    image_size: int = 64           # head and wrist image size
    image_storage: str = "image"   # "image" (PNG in parquet) or "video" (AV1 mp4 per camera)
    H: int = 16                    # chunk length: future positions per window
    val_fraction: float = 0.1      # episode-level validation split
    split_seed: int = 0            # fixes which episodes are validation
    workers: int = 2               # processes recording episodes in parallel


PRESETS = {
    "tiny": DataConfig(episodes=6),        # tests: seconds
    "default": DataConfig(episodes=100),   # the README's main job on a 2-core CPU
    "paper": DataConfig(episodes=325),     # the paper's scale: 325 episodes, ~40k frames
}


# ---- Generation: the scripted teleoperator's episodes as a LeRobot dataset -----------------

def _record(args) -> dict | None:
    """Worker: one teleoperated episode at world seed `seed` (None if the operator failed)."""
    seed, image_size = args
    import simulate

    world = _WORLDS.get(image_size) or _WORLDS.setdefault(
        image_size, simulate.ConveyorWorld(simulate.WorldConfig(image_size=image_size)))
    r = simulate.run_expert_episode(world, seed, record=True)
    if not r["success"]:
        return None
    rec = r["record"]
    return {"seed": seed, "belt_speed": r["belt_speed"], "task": simulate.INSTRUCTION,
            "observation.state": rec["state"], "action": rec["action"],
            "observation.images.head": rec["head"], "observation.images.wrist": rec["wrist"],
            "boxes": rec["boxes"], "teleop_phase": rec["phase"]}


_WORLDS: dict = {}  # one world per worker process


def generate_dataset(root: str | Path, cfg: DataConfig, overwrite: bool = False, progress: bool = True) -> Path:
    """Record `cfg.episodes` successful teleoperator episodes into a LeRobot v3.0 dataset at
    `root`, with the object boxes and the operator's phase log as sidecar files."""
    import multiprocessing as mp

    from tqdm import tqdm

    root = Path(root)
    if root.exists() and any(root.iterdir()) and not overwrite:
        raise DatasetError(f"refusing to overwrite {root}: it exists (pass --overwrite to replace it)")
    boxes, phases, meta = [], [], []

    def episodes():
        # "spawn": a forked child would inherit the parent's OpenGL context and threads, and can hang.
        ctx = mp.get_context("spawn")
        bar = tqdm(total=cfg.episodes, desc="recording episodes", unit="ep", disable=not progress)
        seeds = ((cfg.seed + i, cfg.image_size) for i in range(10 * cfg.episodes + 10))
        with ctx.Pool(max(1, cfg.workers)) as pool:
            for ep in pool.imap(_record, seeds, chunksize=1):   # ordered: same dataset every run
                if ep is None:
                    continue
                e = len(meta)
                meta.append({"episode_index": e, "seed": ep.pop("seed"), "belt_speed": ep.pop("belt_speed")})
                boxes.extend({"episode_index": e, "frame_index": t, "objects": objs}
                             for t, objs in enumerate(ep.pop("boxes")))
                phases.append(ep.pop("teleop_phase"))
                bar.update()
                yield ep
                if len(meta) == cfg.episodes:
                    break
        bar.close()

    staging = root.with_name(f".{root.name}.staging")
    shutil.rmtree(staging, ignore_errors=True)
    write_lerobot_dataset(staging, episodes(), fps=10, image_storage=cfg.image_storage)
    if len(meta) < cfg.episodes:
        shutil.rmtree(staging, ignore_errors=True)
        raise DatasetError(f"the teleoperator succeeded on only {len(meta)} of the seeds tried")
    ann = staging / "annotations"
    ann.mkdir()
    with open(staging / BOXES_FILE, "w") as f:
        for rec in boxes:
            f.write(json.dumps(rec) + "\n")
    (staging / EPISODES_FILE).write_text("".join(json.dumps(m) + "\n" for m in meta))
    ep_col = np.concatenate([np.full(len(p), i) for i, p in enumerate(phases)])
    fr_col = np.concatenate([np.arange(len(p)) for p in phases])
    pq.write_table(pa.table({"episode_index": ep_col, "frame_index": fr_col,
                             "teleop_phase": np.concatenate(phases).astype(np.int64)}), staging / PHASE_LOG_FILE)
    if root.exists():
        shutil.rmtree(root)
    staging.rename(root)
    return root


def read_boxes(root: str | Path) -> dict[tuple[int, int], list[dict]]:
    """The box sidecar: (episode_index, frame_index) -> objects [{label, id, bbox, visible}]."""
    path = Path(root) / BOXES_FILE
    if not path.is_file():
        raise DatasetError(f"{path} not found: phase labels need per-frame object boxes there "
                           f"(or pass --phase-key with a per-frame phase column)")
    out = {}
    with open(path) as f:
        for n, line in enumerate(f, 1):
            try:
                rec = json.loads(line)
                out[(int(rec["episode_index"]), int(rec["frame_index"]))] = rec["objects"]
            except (json.JSONDecodeError, KeyError, TypeError, ValueError) as err:
                raise DatasetError(f"{path}, line {n}: malformed box record ({err})") from None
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


# ---- Phase labels (Sec. 3.1): boxes + hand state + joint state + temporal rules -------------

@dataclass
class LabelRules:
    """Thresholds of the label construction (defaults fit 10 Hz joint-position data)."""

    min_wait: int = 3              # WAIT lasts at least this many frames
    onset_frames: int = 3          # R1: motion must persist this long to count as onset
    tremor_factor: float = 3.0     # R1: onset speed > this x the operator's tremor speed
    min_onset_speed: float = 0.03  # R1: ... and at least this (rad / frame)
    holding: tuple = (0.1, 0.9)    # R2: hand closure strictly inside this range = holding
    open_drop: float = 0.05        # R2: a closure drop larger than this = the hand opens
    min_release: int = 3           # R3: RELEASE lasts at least this many frames
    rest_speed: float = 1e-3       # R3: joint speed below this = the arm is at rest


def _visible_box(objects: list[dict], label: str):
    for o in objects:
        if o.get("label") == label and o.get("visible") and o.get("bbox") is not None:
            return o["bbox"]
    return None


def _overlap(a, b) -> bool:
    return a is not None and b is not None and min(a[2], b[2]) > max(a[0], b[0]) and min(a[3], b[3]) > max(a[1], b[1])


def construct_phase_labels(state: np.ndarray, boxes: list[list[dict]], rules: LabelRules = LabelRules()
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
    q, c = state[:, :7].astype(np.float64), state[:, 7].astype(np.float64)       # (T, 7), (T,)
    speed = np.r_[0.0, np.linalg.norm(np.diff(q, axis=0), axis=1)]              # speed[t] = |q_t - q_{t-1}|
    labels = np.full(T, WAIT, np.int64)
    # R1: motion onset.
    tremor = np.percentile(speed[1:11], 95) if T > 11 else 0.0
    fast = speed > max(rules.tremor_factor * tremor, rules.min_onset_speed)
    n = rules.onset_frames
    t_on = next((t for t in range(rules.min_wait + 1, T - n + 1) if fast[t:t + n].all()), None)
    if t_on is None:
        return labels, "R1 found no motion onset: all WAIT"
    # ... then back to where it began: earlier steps that still move along the motion's
    # direction by more than `tremor_factor` x the tremor's spread along that direction.
    step = np.diff(q, axis=0, prepend=q[:1])                                     # step[t] = q_t - q_{t-1}
    u = q[min(t_on + n, T - 1)] - q[t_on - 1]
    u /= np.linalg.norm(u) + 1e-12                                               # (7,) motion direction
    spread = np.std(step[1:11] @ u) if T > 11 else 0.0
    while t_on - 1 > rules.min_wait and step[t_on - 1] @ u > rules.tremor_factor * spread:
        t_on -= 1
    labels[t_on - 1:] = ACT
    # R2: grasp, then the hand opens over the basket.
    gripper = [_visible_box(b, "gripper") for b in boxes]
    target = [_visible_box(b, "target_package") for b in boxes]
    basket = [_visible_box(b, "basket") for b in boxes]
    hold = (c > rules.holding[0]) & (c < rules.holding[1])
    t_grasp = next((t for t in range(t_on, T - 2) if hold[t:t + 3].all() and _overlap(gripper[t], target[t])), None)
    if t_grasp is None:
        return labels, "R2 found no grasp of the target: WAIT then ACT"
    t_open = next((t for t in range(t_grasp, T - 1)
                   if c[t + 1] < c[t] - rules.open_drop and _overlap(gripper[t], basket[t])), None)
    if t_open is None:
        return labels, "R2 found no release over the basket: WAIT then ACT"
    labels[t_open:] = RELEASE
    # R3: rest, then the return motion starts.
    t_rest = next((t for t in range(t_open + rules.min_release, T) if speed[t] < rules.rest_speed), None)
    if t_rest is None:
        return labels, "R3 found no rest after the release: RELEASE to the end"
    eps = max(3.0 * float(np.median(speed[t_rest:t_rest + 2])), 2e-4)
    t_move = next((t for t in range(t_rest + 1, T) if speed[t] > eps), None)
    if t_move is None:
        return labels, "R3 found no return motion: RELEASE to the end"
    labels[t_move - 1:] = RETURN_HOME
    return labels, "ok"


def label_agreement(labels: dict[int, np.ndarray], reference: dict[int, np.ndarray], tol: int = 1) -> dict:
    """Frame agreement and boundary accuracy (|frame difference| <= tol) of constructed labels
    against a reference (the teleoperator's log)."""
    agree = total = hit = boundaries = 0
    for e, ref in reference.items():
        lab = labels[e]
        agree += int((lab == ref).sum())
        total += len(ref)
        for k in range(1, len(PHASES)):          # the first frame of each phase after WAIT
            if (ref == k).any():
                boundaries += 1
                hit += int((lab == k).any() and abs(int(np.argmax(lab == k)) - int(np.argmax(ref == k))) <= tol)
    return {"frame_agreement": agree / max(total, 1), "boundaries_within_tol": hit / max(boundaries, 1),
            "tolerance_frames": tol, "frames": total, "boundaries": boundaries}


# ---- Preprocessing (Sec. 3.1) ---------------------------------------------------------------

def preprocess_actions(action: np.ndarray, labels: np.ndarray, blend: int = 5) -> np.ndarray:
    """Remove the operator's tremor from stationary WAIT segments and re-anchor WAIT -> ACT.

    1. Inside each WAIT segment the joint targets are replaced by their median (the pose the
       operator was holding): the spread inside WAIT becomes 0.
    2. The ACT motion that follows started from the last *jittered* target, so it is shifted by
       delta = anchor - a_raw[last WAIT frame], with a weight that falls smoothly from 1 to 0
       over `blend` frames (raised cosine): no jump at the boundary, and the motion is unchanged
       after the blend. The hand command is never changed.
    Returns the processed (T, d_a) actions; every method trains on these.
    """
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
        anchor = np.median(action[t:end, :7], axis=0)                    # (7,)
        out[t:end, :7] = anchor
        if end < T and labels[end] == ACT:
            delta = anchor - action[end - 1, :7]                         # (7,)
            k = np.arange(min(blend, T - end))
            w = 0.5 * (1 + np.cos(np.pi * (k + 1) / (blend + 1)))        # (k,) from ~1 down to ~0
            out[end:end + len(k), :7] += w[:, None] * delta
        t = end
    return out


# ---- Demonstrations: loaded, labelled, processed --------------------------------------------

@dataclass
class Demonstrations:
    """A dataset ready for windows: per episode, images, state, processed actions and labels."""

    data: LeRobotData
    labels: list[np.ndarray]          # per episode (T,) int64 phase labels
    actions: list[np.ndarray]         # per episode (T, d_a) processed actions
    label_status: list[str]           # per episode: "ok", a rule's note, or the phase column used
    image_keys: tuple

    @property
    def episodes(self) -> list[LeRobotEpisode]:
        return self.data.episodes


def load_demonstrations(root: str | Path, image_keys=IMAGE_KEYS, state_key="observation.state",
                        action_key="action", phase_key: str | None = None, rules: LabelRules = LabelRules(),
                        n_phases: int = len(PHASES)) -> Demonstrations:
    """Load any LeRobot dataset and attach phase labels and processed actions. Labels come from
    the `phase_key` column when given, otherwise from the box sidecar (construct_phase_labels)."""
    data = load_lerobot_dataset(root, tuple(image_keys), state_key, action_key, phase_key)
    for ep in data.episodes:
        if ep.state.shape[1] < 8 and phase_key is None:
            raise DatasetError(f"{root}: episode {ep.episode_index}: {state_key} has width {ep.state.shape[1]}; "
                               f"label construction needs 7 joints + hand state (or pass --phase-key)")
    labels, status = [], []
    if phase_key:
        for ep in data.episodes:
            bad = (ep.phase < 0) | (ep.phase >= n_phases)
            if bad.any():
                raise DatasetError(f"{root}: episode {ep.episode_index}, frame {int(np.argmax(bad))}: "
                                   f"{phase_key} = {int(ep.phase[bad][0])} is outside 0..{n_phases - 1}")
            labels.append(ep.phase.astype(np.int64))
            status.append(f"column {phase_key}")
    else:
        boxes = read_boxes(root)
        for ep in data.episodes:
            frames = []
            for t in range(len(ep)):
                if (ep.episode_index, t) not in boxes:
                    raise DatasetError(f"{Path(root) / BOXES_FILE}: no boxes for episode {ep.episode_index}, frame {t}")
                frames.append(boxes[(ep.episode_index, t)])
            lab, st = construct_phase_labels(ep.state, frames, rules)
            labels.append(lab)
            status.append(st)
    actions = [preprocess_actions(ep.action, lab) for ep, lab in zip(data.episodes, labels)]
    return Demonstrations(data, labels, actions, status, tuple(image_keys))


def split_episodes(n_episodes: int, val_fraction: float = 0.1, seed: int = 0) -> dict[str, list[int]]:
    """Episode-level split fixed by `seed`: about `val_fraction` of the episodes (at least one
    when there are two or more) go to validation. Returns positions into the episode list."""
    order = np.random.default_rng(seed).permutation(n_episodes)
    n_val = min(max(int(round(val_fraction * n_episodes)), 1 if n_episodes > 1 else 0), n_episodes - 1)
    return {"train": sorted(int(i) for i in order[n_val:]), "val": sorted(int(i) for i in order[:n_val])}


# ---- Windows, normalization and the torch Dataset (Sec. 2.1) --------------------------------

@dataclass
class QuantileNormalizer:
    """pi0.5's quantile normalization: x -> (x - q01) / (q99 - q01 + 1e-6) * 2 - 1."""

    q01: dict[str, np.ndarray]
    q99: dict[str, np.ndarray]

    @classmethod
    def fit(cls, demos: Demonstrations, episodes: list[int]) -> "QuantileNormalizer":
        state = np.concatenate([demos.episodes[i].state for i in episodes])     # (N, d_s)
        action = np.concatenate([demos.actions[i] for i in episodes])           # (N, d_a)
        return cls({"state": np.quantile(state, 0.01, 0), "action": np.quantile(action, 0.01, 0)},
                   {"state": np.quantile(state, 0.99, 0), "action": np.quantile(action, 0.99, 0)})

    def normalize(self, x, key: str):
        return (x - self.q01[key]) / (self.q99[key] - self.q01[key] + 1e-6) * 2 - 1

    def unnormalize(self, x, key: str):
        return (x + 1) / 2 * (self.q99[key] - self.q01[key] + 1e-6) + self.q01[key]

    def to_json(self) -> dict:
        return {"q01": {k: v.tolist() for k, v in self.q01.items()}, "q99": {k: v.tolist() for k, v in self.q99.items()}}

    @classmethod
    def from_json(cls, d: dict) -> "QuantileNormalizer":
        return cls({k: np.asarray(v, np.float32) for k, v in d["q01"].items()},
                   {k: np.asarray(v, np.float32) for k, v in d["q99"].items()})


def window_index(demos: Demonstrations, episodes: list[int], H: int) -> np.ndarray:
    """(N, 4) int64 rows (episode position, t, full, cross) for every frame t of `episodes`."""
    rows = []
    for i in episodes:
        lab = demos.labels[i]
        T = len(lab)
        for t in range(T):
            z = lab[t:t + H]                                        # valid positions' labels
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
    """

    def __init__(self, demos: Demonstrations, episodes: list[int], normalizer: QuantileNormalizer,
                 H: int = 16, tokenize=None, full_only: bool = False):
        self.demos, self.norm, self.H, self.tokenize = demos, normalizer, H, tokenize
        self.index = window_index(demos, episodes, H)
        if full_only:
            self.index = self.index[self.index[:, 2] == 1]
        tasks = sorted({ep.task for ep in demos.episodes})
        self.task_index = {t: k for k, t in enumerate(tasks)}

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, n: int) -> dict:
        import torch

        i, t, full, cross = (int(v) for v in self.index[n])
        ep, H = self.demos.episodes[i], self.H
        T = len(ep)
        rows = np.minimum(np.arange(t, t + H), T - 1)               # (H,) frames t .. t+H-1, padded
        valid = np.arange(t, t + H) < T                             # (H,)
        raw = self.demos.actions[i][rows]                           # (H, d_a)
        item = {
            "state": torch.from_numpy(self.norm.normalize(ep.state[t], "state").astype(np.float32)),
            "actions": torch.from_numpy(self.norm.normalize(raw, "action").astype(np.float32)),
            "actions_raw": torch.from_numpy(raw.astype(np.float32)),
            "phase": torch.from_numpy(self.demos.labels[i][rows]),
            "valid": torch.from_numpy(valid),
            "full": torch.tensor(bool(full)), "cross": torch.tensor(bool(cross)),
            "episode": torch.tensor(i), "frame": torch.tensor(t),
            "task_index": torch.tensor(self.task_index[ep.task]),
        }
        for key, name in zip(self.demos.image_keys, ("head", "wrist")):
            img = torch.from_numpy(ep.images[key][t]).permute(2, 0, 1)   # (3, S, S) uint8
            item[name] = img.float() / 127.5 - 1.0
        if self.tokenize is not None:
            ids, mask = self.tokenize(ep.task)
            item["tokens"], item["token_mask"] = torch.as_tensor(ids), torch.as_tensor(mask)
        return item


# ---- Command line ---------------------------------------------------------------------------

def summarize(demos: Demonstrations, H: int = 16, val_fraction: float = 0.1, split_seed: int = 0) -> dict:
    """Counts a person checks first: episodes, frames, features, phases, windows per split."""
    data = demos.data
    lab = np.concatenate(demos.labels) if demos.labels else np.zeros(0, np.int64)
    split = split_episodes(len(data.episodes), val_fraction, split_seed)
    windows = {}
    for name, eps in split.items():
        idx = window_index(demos, eps, H)
        windows[name] = {"episodes": len(eps), "windows": len(idx), "full_windows": int(idx[:, 2].sum()),
                         "full_cross_phase_windows": int((idx[:, 2] & idx[:, 3]).sum())}
    lengths = [len(ep) for ep in data.episodes]
    return {
        "root": str(data.root), "codebase_version": data.info.get("codebase_version"),
        "episodes": len(data.episodes), "frames": data.num_frames, "fps": data.fps,
        "episode_length": {"min": min(lengths, default=0), "mean": float(np.mean(lengths)) if lengths else 0.0,
                           "max": max(lengths, default=0), "shorter_than_H": sum(n < H for n in lengths)},
        "features": {k: {"dtype": v.get("dtype"), "shape": v.get("shape")} for k, v in data.info["features"].items()},
        "phase_frames": {p: int((lab == k).sum()) for k, p in enumerate(PHASES)},
        "label_status": {s: demos.label_status.count(s) for s in sorted(set(demos.label_status))},
        "H": H, "split": windows,
    }


def _print_summary(s: dict, paper: bool):
    print(f"dataset      {s['root']}  (LeRobot {s['codebase_version']})")
    ref = PAPER_COUNTS if paper else {}
    col = lambda k: f"   (paper: {ref[k]:,})" if k in ref else ""
    print(f"episodes     {s['episodes']:,}{col('episodes')}")
    print(f"frames       {s['frames']:,}{col('frames')}   fps {s['fps']:g}   "
          f"length {s['episode_length']['min']}-{s['episode_length']['max']} (mean {s['episode_length']['mean']:.1f})")
    print("features     " + ", ".join(f"{k} {v['dtype']}{v['shape']}" for k, v in s["features"].items()))
    total = max(s["frames"], 1)
    print("phases       " + "  ".join(f"{p} {n:,} ({100 * n / total:.1f}%)" for p, n in s["phase_frames"].items()))
    print("labels       " + ", ".join(f"{k}: {v}" for k, v in s["label_status"].items()))
    for name, w in s["split"].items():
        print(f"{name:<12} {w['episodes']} episodes, {w['windows']:,} windows (H={s['H']}), "
              f"{w['full_windows']:,} full, of which {w['full_cross_phase_windows']:,} cross phases")
    if paper:
        v = s["split"]["val"]
        print(f"paper        validation: {PAPER_COUNTS['val_windows']:,} windows, "
              f"{PAPER_COUNTS['val_cross_windows']:,} cross phases; ours: {v['full_windows']:,} and "
              f"{v['full_cross_phase_windows']:,}")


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
            for t in np.flatnonzero((lab[:-1] == WAIT) & (lab[1:] == ACT)) + 1:   # first ACT frame
                out[name]["boundary_step"].append(float(np.abs(a[t, :7] - a[t - 1, :7]).max()))
        act = ep.action[lab == ACT, :7]
        if len(act) > 1:
            act_steps.append(float(np.median(np.abs(np.diff(act, axis=0)).max(1))))
    return {
        "wait_spread_raw": float(np.mean(out["raw"]["wait_spread"] or [0])),
        "wait_spread_processed": float(np.mean(out["processed"]["wait_spread"] or [0])),
        "boundary_step_raw_max": float(np.max(out["raw"]["boundary_step"] or [0])),
        "boundary_step_processed_max": float(np.max(out["processed"]["boundary_step"] or [0])),
        "typical_act_step": float(np.median(act_steps or [0])),
    }


def main(argv=None):
    import argparse

    p = argparse.ArgumentParser(description="Build the synthetic demonstration dataset, or summarize any LeRobot dataset.")
    p.add_argument("--preset", choices=sorted(PRESETS), default="default")
    p.add_argument("--data", type=Path, default=None,
                   help="a LeRobot dataset folder to summarize (default: runs/<preset>/dataset, built if absent)")
    p.add_argument("--episodes", type=int, default=None, help="override the preset's episode count")
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--workers", type=int, default=None)
    p.add_argument("--video", action="store_true", help="store cameras as AV1 video instead of PNG")
    p.add_argument("--overwrite", action="store_true", help="rebuild the dataset even if it exists")
    p.add_argument("--image-keys", default=",".join(IMAGE_KEYS), help="comma-separated head,wrist camera features")
    p.add_argument("--state-key", default="observation.state")
    p.add_argument("--action-key", default="action")
    p.add_argument("--phase-key", default=None, help="use this per-frame phase column instead of constructing labels")
    p.add_argument("--check-labels", action="store_true",
                   help="compare the constructed labels with the teleoperator's log and report preprocessing")
    args = p.parse_args(argv)

    cfg = dataclasses.replace(PRESETS[args.preset], **{k: v for k, v in (
        ("episodes", args.episodes), ("seed", args.seed), ("workers", args.workers)) if v is not None})
    if args.video:
        cfg = dataclasses.replace(cfg, image_storage="video")
    root = args.data or Path("runs") / args.preset / "dataset"
    if args.data is None and (args.overwrite or not (root / "meta" / "info.json").is_file()):
        print(f"building the {args.preset} dataset ({cfg.episodes} episodes) in {root}")
        t0 = time.time()
        generate_dataset(root, cfg, overwrite=args.overwrite)
        print(f"built in {time.time() - t0:.1f}s")
    demos = load_demonstrations(root, tuple(args.image_keys.split(",")), args.state_key, args.action_key, args.phase_key)
    s = summarize(demos, cfg.H, cfg.val_fraction, cfg.split_seed)
    _print_summary(s, paper=args.preset == "paper" and args.data is None)
    if args.check_labels:
        log = read_phase_log(root)
        agreement = label_agreement({ep.episode_index: lab for ep, lab in zip(demos.episodes, demos.labels)}, log)
        s["label_agreement"] = agreement
        s["preprocessing"] = pre = preprocessing_report(demos)
        print(f"labels vs teleoperator log: frame agreement {100 * agreement['frame_agreement']:.2f}%, "
              f"boundaries within ±{agreement['tolerance_frames']} frame {100 * agreement['boundaries_within_tol']:.2f}% "
              f"({agreement['boundaries']} boundaries, {agreement['frames']:,} frames)")
        print(f"preprocessing: WAIT joint-target spread {pre['wait_spread_raw']:.4f} -> {pre['wait_spread_processed']:.4f} rad; "
              f"largest WAIT->ACT step {pre['boundary_step_raw_max']:.4f} -> {pre['boundary_step_processed_max']:.4f} rad "
              f"(typical ACT step {pre['typical_act_step']:.4f} rad)")
    out = Path(root) / "summary.json" if args.data is None else None
    if out is not None:
        out.write_text(json.dumps(s, indent=2))
        print(f"wrote {out}")
    return s


if __name__ == "__main__":
    try:
        main()
    except DatasetError as err:
        raise SystemExit(f"error: {err}")
