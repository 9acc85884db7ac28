"""The LeRobot dataset format on disk: v3.0 read and write, v2.1 read, image and video features.

The format real pi0.5 fine-tuning data comes in; nothing here is specific to the paper.
data.py builds the paper's data section (labels, preprocessing, windows) on top of it.

  * write_lerobot_dataset   episodes (dicts of per-frame arrays) -> a v3.0 folder: parquet
                            data and episode tables, tasks, info, stats, PNG or MP4 cameras
  * load_lerobot_dataset    a v3.0 or v2.1 folder -> LeRobotData (episodes with state, action,
                            images, optional phase column), every file and field checked
  * DatasetError            malformed input, with the file and the episode, frame or field

Usage:
    write_lerobot_dataset("out", episodes, fps=10, image_storage="image")
    ds = load_lerobot_dataset("out", image_keys=("observation.images.head", "observation.images.wrist"))
"""

from __future__ import annotations

import io
import json
import math
import re
import shutil
import string
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping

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
VIDEO_COLUMNS = ("chunk_index", "file_index", "from_timestamp", "to_timestamp")  # of videos/{key}/ in meta/episodes
JOINT_NAMES = ["j0", "j1", "j2", "j3", "j4", "j5", "j6", "hand"]  # of an 8-wide state or action
QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}
IMAGE_ARROW_TYPE = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
BOOKKEEPING = {"timestamp": "float32"} | dict.fromkeys(("frame_index", "episode_index", "index", "task_index"), "int64")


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
    phase: np.ndarray | None = None  # (T,) the phase column as stored, when one was asked for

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
    stats = {"min": x.min(0), "max": x.max(0), "mean": xf.mean(0), "std": xf.std(0), "count": np.array([len(x)])}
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
    stats = {
        "min": values[present.argmax(1)],
        "max": values[255 - present[:, ::-1].argmax(1)],
        "mean": mean,
        "std": np.sqrt(np.maximum(hist @ values**2 / n - mean**2, 0.0)),
    }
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
            raise DatasetError(f"episode {e}: camera {key!r} must be (T, H, W, 3) uint8, got {x.dtype} {x.shape}")
        if x.ndim not in (1, 2, 4) or x.dtype.kind not in "biuf":
            raise DatasetError(
                f"episode {e}: column {key!r} must be numbers (T,), (T, d) or (T, H, W, 3), got {x.dtype} {x.shape}"
            )
        ep[key] = x if x.ndim == 4 else x.astype(np.float32 if x.dtype.kind == "f" else np.int64)
    T = len(ep["observation.state"])
    for key, x in ep.items():
        if len(x) != T:
            raise DatasetError(f"episode {e}: {key!r} has {len(x)} frames, 'observation.state' has {T}")
    return ep


def _infer_features(ep: dict[str, np.ndarray], image_storage: str) -> dict[str, dict]:
    """info.json `features` from the first episode: cameras, then numeric columns, then bookkeeping."""
    camera = lambda x: {"dtype": image_storage, "shape": list(x.shape[1:]), "names": ["height", "width", "channels"]}
    features = {k: camera(x) for k, x in ep.items() if x.ndim == 4}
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
            path = self.root / VIDEO_PATH.format(video_key=self.key, chunk_index=self.chunk, file_index=self.file)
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
            codec = s.codec_context.codec.canonical_name
            info = {"video.height": s.height, "video.width": s.width, "video.codec": codec}
            info |= {"video.pix_fmt": s.pix_fmt, "video.is_depth_map": False, "video.fps": int(self.fps)}
            return info | {"video.channels": 3, "has_audio": False}


def _write_tasks(path: Path, tasks: list[str]) -> None:
    """meta/tasks.parquet as pandas writes a frame indexed by task string with a task_index column."""
    text, int64 = {"pandas_type": "unicode", "numpy_type": "object"}, {"pandas_type": "int64", "numpy_type": "int64"}
    column_indexes = [{"name": None, "field_name": None, **text, "metadata": {"encoding": "UTF-8"}}]
    columns = [{"name": "task_index", "field_name": "task_index", **int64, "metadata": None}]
    columns.append({"name": None, "field_name": "__index_level_0__", **text, "metadata": None})  # the index
    pandas_meta = {"index_columns": ["__index_level_0__"], "column_indexes": column_indexes, "columns": columns}
    pandas_meta |= {"attributes": {}, "creator": {"library": "pyarrow", "version": pa.__version__}}
    index = pa.array(tasks, pa.large_string())
    table = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()), "__index_level_0__": index})
    pq.write_table(table.replace_schema_metadata({"pandas": json.dumps(pandas_meta)}), path)


def write_lerobot_dataset(
    root: str | Path,
    episodes: Iterable[Mapping[str, Any]],
    fps: int,
    robot_type: str = "conveyor_arm",
    image_storage: str = "image",
    video_codec: str = "libsvtav1",
    overwrite: bool = False,
    chunks_size: int = 1000,
    data_files_size_in_mb: float = 100,
    video_files_size_in_mb: float = 200,
    sidecars: Callable[[Path], None] | None = None,
) -> Path:
    """Write episodes as a LeRobot v3.0 dataset at `root`; return `root`.

    Each episode is a dict: "task" (str), "observation.state" (T, d_s), "action" (T, d_a), cameras
    (T, H, W, 3) uint8 under any key (e.g. "observation.images.head"), and optional extra per-frame
    numeric columns (T,) or (T, d). `image_storage` is "image" (PNG in the parquet) or "video" (one
    mp4 stream per camera, encoded with `video_codec`: "libsvtav1", "h264" or "hevc"). Episodes are
    streamed, one held at a time. The dataset is built in a temporary folder beside `root` and
    renamed into place when complete (after `sidecars(folder)` has added its own files, e.g. data.py's
    annotations/); an existing non-empty `root` is replaced only with overwrite=True.
    """
    root = Path(root)
    if image_storage not in ("image", "video"):
        raise DatasetError(f"image_storage must be 'image' or 'video', got {image_storage!r}")
    if root.exists() and (not root.is_dir() or (any(root.iterdir()) and not overwrite)):
        raise DatasetError(
            f"refusing to overwrite {root}: it is not an empty folder (pass overwrite=True to replace it)"
        )
    root.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{root.name}.tmp-", dir=root.parent))
    try:
        writer = _DatasetWriter(
            tmp, fps, image_storage, video_codec, chunks_size, data_files_size_in_mb, video_files_size_in_mb
        )
        for raw in episodes:
            writer.add(raw)
        writer.finish(robot_type)
        if sidecars is not None:
            sidecars(tmp)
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

    def __init__(
        self, root: Path, fps: int, storage: str, codec: str, chunks_size: int, data_mb: float, video_mb: float
    ):
        self.root, self.fps, self.image_storage, self.video_codec = root, fps, storage, codec
        self.chunks_size, self.data_mb, self.video_mb = chunks_size, data_mb, video_mb
        self.features: dict[str, dict] = {}  # info.json features, fixed by the first episode
        self.tasks: dict[str, int] = {}  # task string -> task_index, in order of first appearance
        self.rows: list[dict] = []  # meta/episodes rows
        self.numeric: dict[str, list[np.ndarray]] = {}  # feature -> per-episode (T, d), for global stats
        self.hists: dict[str, np.ndarray] = {}  # camera -> (3, 256) value counts, for global stats
        self.total = 0  # frames written so far

    def _start(self, ep: dict[str, np.ndarray]) -> None:
        self.features = _infer_features(ep, self.image_storage)
        self.columns = {k: f for k, f in self.features.items() if f["dtype"] != "video"}  # in the parquet
        hf = json.dumps({"info": {"features": {k: _hf_feature(f) for k, f in self.columns.items()}}})
        self.schema = pa.schema([(k, _arrow_type(f)) for k, f in self.columns.items()], metadata={"huggingface": hf})
        self.data_files = _DataFiles(self.root, self.schema, self.data_mb, self.chunks_size)
        self.videos = {
            k: _VideoFiles(self.root, k, self.fps, self.video_codec, self.video_mb, self.chunks_size)
            for k, f in self.features.items()
            if f["dtype"] == "video"
        }

    def add(self, raw: Mapping[str, Any]) -> None:
        e = len(self.rows)
        ep = _check_episode(raw, e)
        if not self.features:
            self._start(ep)
        expected = sorted(set(self.features) - set(BOOKKEEPING))
        if sorted(ep) != expected:
            raise DatasetError(f"episode {e}: columns {sorted(ep)} differ from episode 0's {expected}")
        for key, x in ep.items():
            if (shape := list(x.shape[1:]) or [1]) != self.features[key]["shape"]:
                raise DatasetError(
                    f"episode {e}: {key!r} has shape {shape} per frame, the dataset has {self.features[key]['shape']}"
                )
        T, t = len(ep["observation.state"]), np.arange(len(ep["observation.state"]))
        task_index = self.tasks.setdefault(raw["task"], len(self.tasks))
        ep |= {"timestamp": t / self.fps, "frame_index": t, "episode_index": np.full(T, e), "index": self.total + t}
        ep["task_index"] = np.full(T, task_index)
        table = pa.table({k: _arrow_column(ep[k], f) for k, f in self.columns.items()}, schema=self.schema)
        chunk, file = self.data_files.write(table)
        row = {"episode_index": e, "tasks": [raw["task"]], "length": T, "data/chunk_index": chunk}
        row |= {"data/file_index": file, "dataset_from_index": self.total, "dataset_to_index": self.total + T}
        for key, video in self.videos.items():
            written = video.write(ep[key])  # chunk_index, file_index, from_timestamp, to_timestamp
            row |= {f"videos/{key}/{name}": v for name, v in zip(VIDEO_COLUMNS, written)}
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
        stats = {k: _histogram_stats(hist, self.total) for k, hist in self.hists.items()}
        stats |= {k: _numeric_stats(np.concatenate(xs)) for k, xs in self.numeric.items()}
        stats = {k: stats[k] for k in self.features}  # in the features' order
        meta = self.root / "meta"
        (meta / "episodes/chunk-000").mkdir(parents=True)
        pq.write_table(pa.Table.from_pylist(self.rows), meta / "episodes/chunk-000/file-000.parquet")
        _write_tasks(meta / "tasks.parquet", list(self.tasks))
        n = len(self.rows)
        info = {"codebase_version": "v3.0", "robot_type": robot_type, "total_episodes": n, "total_frames": self.total}
        info |= {"total_tasks": len(self.tasks), "chunks_size": self.chunks_size, "data_files_size_in_mb": self.data_mb}
        info |= {"video_files_size_in_mb": self.video_mb, "fps": self.fps, "splits": {"train": f"0:{n}"}}
        info |= {"data_path": DATA_PATH, "video_path": VIDEO_PATH if self.videos else None, "features": self.features}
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
    fps = info["fps"]  # every time in seconds derives from it: a JSON number > 0, not a bool or a string
    if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not fps > 0 or not math.isfinite(fps):
        raise DatasetError(f"{path}: fps must be a number > 0, got {json.dumps(fps)}")
    if (version := info["codebase_version"]) not in ("v3.0", "v2.1", "v2.0"):
        raise DatasetError(f"{path}: unsupported codebase_version {version!r} (readable: v3.0, v2.1, v2.0)")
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


TEMPLATE_FIELDS = {"chunk_index", "file_index", "video_key", "episode_chunk", "episode_index"}


def _dataset_path(root: Path, info: dict, name: str, **values) -> Path:
    """A file path from the info.json template `name` (data_path, video_path), kept inside the dataset:
    only the known fields with a plain format spec (e.g. {file_index:03d}), no attribute or index
    access, and the formatted path may not be absolute or climb out of `root`."""
    template = info[name]
    where = f"{root / 'meta/info.json'}: {name} {template!r}"
    if not isinstance(template, str):
        raise DatasetError(f"{where} is not a string")
    try:
        parts = list(string.Formatter().parse(template))
    except ValueError as err:
        raise DatasetError(f"{where} is not a valid path template ({err})") from None
    for _, name_, spec, conversion in parts:
        if name_ is None:
            continue
        if name_ not in TEMPLATE_FIELDS or conversion or not re.fullmatch(r"0?\d*d?", spec or ""):
            field_ = name_ + ("!" + conversion if conversion else "") + (":" + spec if spec else "")
            fields = ", ".join(sorted(TEMPLATE_FIELDS))
            raise DatasetError(f"{where}: field {{{field_}}} is not allowed (fields: {fields}, format like :03d)")
    try:
        rel = template.format(**values)
    except (KeyError, ValueError) as err:
        raise DatasetError(f"{where} cannot be filled ({err})") from None
    path = (root / rel).resolve()
    if Path(rel).is_absolute() or not path.is_relative_to(root.resolve()):
        raise DatasetError(f"{where} points outside the dataset ({rel})")
    return root / rel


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
        columns += [f"videos/{k}/{c}" for k in video_keys for c in VIDEO_COLUMNS[:3]]
        file = lambda row, prefix: {name: row[f"{prefix}/{name}"] for name in ("chunk_index", "file_index")}
        for row in (r for path in files for r in _read_table(path, columns).to_pylist()):
            data = _dataset_path(root, info, "data_path", **file(row, "data"))
            videos = {}
            for k in video_keys:
                mp4 = _dataset_path(root, info, "video_path", video_key=k, **file(row, f"videos/{k}"))
                videos[k] = mp4, row[f"videos/{k}/from_timestamp"]
            task = (row["tasks"] or [""])[0]
            e, length = row["episode_index"], row["length"]
            refs.append(dict(episode_index=e, task=task, length=length, data=data, videos=videos))
    else:  # v2.x: one parquet and one mp4 per episode, each starting at time 0
        for row in _read_json(root / "meta" / "episodes.jsonl", lines=True):
            e = row["episode_index"]
            where = dict(episode_chunk=e // info.get("chunks_size", 1000), episode_index=e)
            data = _dataset_path(root, info, "data_path", **where)
            videos = {k: (_dataset_path(root, info, "video_path", video_key=k, **where), 0.0) for k in video_keys}
            task = (row.get("tasks") or [""])[0]
            refs.append(dict(episode_index=e, task=task, length=row.get("length"), data=data, videos=videos))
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
    broken = f"{path}: frames of episode {e} are not contiguous"
    if len(gaps := np.flatnonzero(np.diff(rows) != 1)):
        raise DatasetError(f"{broken}: rows {rows[gaps[0]]} and {rows[gaps[0] + 1]} are apart")
    if len(wrong := np.flatnonzero(frame_col[rows] != np.arange(len(rows)))):
        raise DatasetError(f"{broken}: its frame {wrong[0]} has frame_index {frame_col[rows[wrong[0]]]}")
    if ref["length"] is not None and len(rows) != ref["length"]:
        raise DatasetError(f"{path}: episode {e} has {len(rows)} frames, its episode metadata says {ref['length']}")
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
            raise DatasetError(
                f"{path}: {key!r} of episode {e}, frame {t} is {frame.shape}, meta/info.json says {tuple(shape)}"
            )
        out[t] = frame
    return out


def _decode_video(path: Path, key: str, e: int, feature: dict) -> tuple[np.ndarray, np.ndarray]:
    """Every frame of an mp4 (AV1, H.264, ...): frames (N, H, W, 3) uint8 and times (N,) in seconds. The
    frames must have the shape meta/info.json declares for the feature ([h, w, 3], or [3, h, w] where its
    names say channels come first)."""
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
    shape, names = list(feature.get("shape", [])), list(feature.get("names") or [])
    if len(shape) == 3 and names[:1] in (["channels"], ["channel"], ["c"]):
        shape = shape[1:] + shape[:1]
    if list(frames[0].shape) != shape:
        raise DatasetError(
            f"video file {path} ({key!r}, episode {e}) decodes to frames of shape "
            f"{frames[0].shape}, meta/info.json declares {tuple(feature.get('shape', []))}"
        )
    return np.stack(frames), np.asarray(times)


def _frames_at(video: tuple[np.ndarray, np.ndarray], query: np.ndarray, fps: float, path: Path, key: str, e: int):
    """For each query time (T,), the nearest decoded frame, which must lie within 1 / (2 fps)."""
    frames, times = video
    after = np.searchsorted(times, query).clip(0, len(times) - 1)  # (T,) first frame at or after
    before = (after - 1).clip(0)
    j = np.where(np.abs(times[before] - query) <= np.abs(times[after] - query), before, after)
    far = np.flatnonzero(np.abs(times[j] - query) > 0.5 / fps)
    if len(far):
        t = far[0]
        raise DatasetError(
            f"video file {path} has no frame at {query[t]:.3f} s for {key!r} of episode {e}, "
            f"frame {t} (nearest: {times[j[t]]:.3f} s)"
        )
    if len(j) and np.all(np.diff(j) == 1):  # the usual case: a run of frames, returned as a view
        return frames[j[0] : j[-1] + 1]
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
    as stored (ints or strings; data.py maps them to phase indices) when given. A video frame
    is matched by time: frame t of an episode is the decoded frame nearest to from_timestamp +
    timestamp[t], within half a frame period. Stats come from meta/stats.json; where it lacks state
    or action (v2.1 keeps per-episode stats only), theirs are computed from the loaded arrays.
    Anything malformed raises DatasetError naming the file and the episode, frame or field.
    """
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"dataset folder {root} not found")
    info = _read_info(root)
    features, fps = info["features"], float(info["fps"])
    extra = [phase_key] if phase_key else []
    where = root / "meta/info.json"
    if phase_key in BOOKKEEPING:
        raise DatasetError(f"--phase-key {phase_key!r} is a bookkeeping column ({', '.join(BOOKKEEPING)}), not a phase")
    for key in (state_key, action_key, *image_keys, *extra):
        if key not in features:
            raise DatasetError(f"{where}: no feature {key!r} (features: {', '.join(features)})")
    cameras = [k for k, f in features.items() if f.get("dtype") in ("image", "video")]
    for key in (k for k in image_keys if k not in cameras):
        dtype = features[key].get("dtype")
        raise DatasetError(f"{where}: {key!r} is not a camera (dtype {dtype!r}; cameras: {', '.join(cameras)})")
    png_keys = [k for k in image_keys if features[k]["dtype"] == "image"]
    refs = _episode_refs(root, info, [k for k in image_keys if features[k]["dtype"] == "video"])
    by_file: dict[Path, list[dict]] = {}
    for ref in refs:
        by_file.setdefault(ref["data"], []).append(ref)

    videos: dict[Path, tuple[np.ndarray, np.ndarray]] = {}  # decoded mp4 files, shared by their episodes
    episodes = []
    for path, file_refs in by_file.items():
        columns = list(dict.fromkeys([state_key, action_key, "episode_index", "frame_index", *png_keys, *extra]))
        table = _read_table(path, columns, optional=("timestamp",))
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
                    videos[video_path] = _decode_video(video_path, key, e, features[key])
                query = from_ts + times[rows].astype(np.float64)  # (T,) seconds into the mp4
                images[key] = _frames_at(videos[video_path], query, fps, video_path, key, e)
            phase = table[phase_key].to_numpy(zero_copy_only=False)[rows] if phase_key else None  # raw values
            episodes.append(LeRobotEpisode(e, ref["task"], ep_state, ep_action, images, phase))
    return LeRobotData(root, fps, info, _read_stats(root, episodes, state_key, action_key), episodes)


def _read_stats(root: Path, episodes: list[LeRobotEpisode], state_key: str, action_key: str) -> dict:
    path = root / "meta" / "stats.json"
    stats = _read_json(path) if path.is_file() else {}
    for key, attr in ((state_key, "state"), (action_key, "action")):
        if key not in stats and episodes:
            stats[key] = _as_lists(_numeric_stats(np.concatenate([getattr(ep, attr) for ep in episodes])))
    return stats
