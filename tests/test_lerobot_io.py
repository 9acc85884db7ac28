"""LeRobot v3.0 / v2.1 reading and writing: round trips, the official fixture, and every error."""

import io
import json
import shutil
import sys
from pathlib import Path

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from PIL import Image

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import lerobot_io  # noqa: E402
from lerobot_io import DatasetError, load_lerobot_dataset, write_lerobot_dataset  # noqa: E402

FIXTURES = Path(__file__).resolve().parents[1].parent / "shared" / "fixtures"
HEAD, WRIST = "observation.images.head", "observation.images.wrist"
TASK = "pick up the red package and place it in the blue basket"


def make_episode(T: int, size: int, seed: int, task: str = TASK) -> dict:
    """A synthetic episode with smooth moving images (so video codecs keep them close)."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:size, 0:size] * (255 // size)
    head = np.stack([np.stack([(xx + 5 * t) % 256, yy, np.full_like(xx, 40 + 8 * t + seed)], -1) for t in range(T)])
    return {
        "task": task,
        "observation.state": rng.standard_normal((T, 8)).astype(np.float32),
        "action": rng.standard_normal((T, 8)).astype(np.float32),
        HEAD: head.astype(np.uint8),
        WRIST: head[:, ::-1, :, ::-1].astype(np.uint8),
        "phase": rng.integers(0, 4, T),
    }


@pytest.fixture(scope="module")
def image_dataset(tmp_path_factory):
    episodes = [make_episode(T, 16, seed) for seed, T in enumerate([8, 6, 7])]
    episodes[2]["task"] = "another task"
    root = write_lerobot_dataset(tmp_path_factory.mktemp("image") / "ds", episodes, fps=10)
    return root, episodes


@pytest.fixture(scope="module")
def video_dataset(tmp_path_factory):
    episodes = [make_episode(6, 16, seed) for seed in range(2)]
    root = write_lerobot_dataset(
        tmp_path_factory.mktemp("video") / "ds", episodes, fps=10, image_storage="video", video_codec="h264"
    )
    return root, episodes


def copy_of(dataset, tmp_path) -> Path:
    return Path(shutil.copytree(dataset[0], tmp_path / "copy"))


def edit_table(path: Path, edit) -> None:
    """Rewrite a parquet file as edit(table), keeping its schema metadata."""
    table = pq.read_table(path)
    pq.write_table(edit(table).replace_schema_metadata(table.schema.metadata), path)


def edit_info(root: Path, edit) -> None:
    info = json.loads((root / "meta/info.json").read_text())
    edit(info)
    (root / "meta/info.json").write_text(json.dumps(info))


# -- round trips --


def test_image_round_trip_is_exact(image_dataset):
    root, episodes = image_dataset
    loaded = load_lerobot_dataset(root, phase_key="phase")
    assert loaded.fps == 10 and loaded.num_frames == 21 and len(loaded.episodes) == 3
    for e, (ep, ref) in enumerate(zip(loaded.episodes, episodes)):
        assert ep.episode_index == e and ep.task == ref["task"]
        assert ep.state.dtype == np.float32 and np.array_equal(ep.state, ref["observation.state"])
        assert np.array_equal(ep.action, ref["action"])
        assert ep.phase.dtype == np.int64 and np.array_equal(ep.phase, ref["phase"])
        for key in (HEAD, WRIST):
            assert ep.images[key].dtype == np.uint8 and np.array_equal(ep.images[key], ref[key])


def test_written_metadata_follows_lerobot_v30(image_dataset):
    root, episodes = image_dataset
    info = json.loads((root / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["video_path"] is None
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (3, 21, 2)
    assert info["splits"] == {"train": "0:3"}
    assert info["features"][HEAD] == {"dtype": "image", "shape": [16, 16, 3], "names": ["height", "width", "channels"]}
    assert info["features"]["observation.state"]["names"] == lerobot_io.JOINT_NAMES
    stats = json.loads((root / "meta/stats.json").read_text())
    assert list(stats[HEAD]) == ["min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"]
    assert np.shape(stats[HEAD]["mean"]) == (3, 1, 1) and stats[HEAD]["count"] == [21]
    state = np.concatenate([ep["observation.state"] for ep in episodes]).astype(np.float64)
    assert np.allclose(stats["observation.state"]["q99"], np.quantile(state, 0.99, axis=0))
    head = np.concatenate([ep[HEAD] for ep in episodes]) / 255.0
    assert np.allclose(np.ravel(stats[HEAD]["q10"]), np.quantile(head, 0.10, axis=(0, 1, 2)))
    assert np.allclose(np.ravel(stats[HEAD]["std"]), head.std(axis=(0, 1, 2)))
    tasks = pq.read_table(root / "meta/tasks.parquet")
    assert tasks.column("__index_level_0__").to_pylist() == [TASK, "another task"]
    eps = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [(r["dataset_from_index"], r["dataset_to_index"], r["tasks"]) for r in eps] == [
        (0, 8, [TASK]),
        (8, 14, [TASK]),
        (14, 21, ["another task"]),
    ]
    assert np.shape(eps[0][f"stats/{HEAD}/mean"]) == (3, 1, 1)
    frames = pq.read_table(root / "data/chunk-000/file-000.parquet")
    assert frames.schema.field(HEAD).type == lerobot_io.IMAGE_ARROW_TYPE
    assert frames.column("index").to_pylist() == list(range(21))
    assert np.allclose(frames.column("timestamp").to_numpy()[8:14], np.arange(6) / 10)


@pytest.mark.parametrize("codec", ["libsvtav1", "h264"])
def test_video_round_trip_within_codec_tolerance(tmp_path, codec):
    episodes = [make_episode(12, 32, seed) for seed in range(2)]
    root = write_lerobot_dataset(tmp_path / "ds", episodes, fps=10, image_storage="video", video_codec=codec)
    info = json.loads((root / "meta/info.json").read_text())
    assert info["video_path"] == lerobot_io.VIDEO_PATH and info["features"][HEAD]["dtype"] == "video"
    assert info["features"][HEAD]["info"]["video.codec"] == ("av1" if codec == "libsvtav1" else "h264")
    loaded = load_lerobot_dataset(root)
    for ep, ref in zip(loaded.episodes, episodes):
        assert np.array_equal(ep.state, ref["observation.state"])
        for key in (HEAD, WRIST):
            assert ep.images[key].shape == ref[key].shape
            assert np.abs(ep.images[key].astype(int) - ref[key]).mean() < 8


def test_files_roll_over_by_size_and_chunk(tmp_path):
    episodes = [make_episode(5, 16, seed) for seed in range(3)]
    root = write_lerobot_dataset(tmp_path / "ds", episodes, fps=10, chunks_size=2, data_files_size_in_mb=1e-3)
    assert sorted(p.relative_to(root).as_posix() for p in root.glob("data/*/*.parquet")) == [
        "data/chunk-000/file-000.parquet",
        "data/chunk-000/file-001.parquet",
        "data/chunk-001/file-000.parquet",
    ]
    loaded = load_lerobot_dataset(root)
    assert all(np.array_equal(ep.images[HEAD], ref[HEAD]) for ep, ref in zip(loaded.episodes, episodes))


def write_v21(root: Path, episodes: list[dict], fps: int = 10) -> None:
    """A v2.1 dataset by hand: one parquet per episode, PNG head camera, h264 wrist video."""
    state_type = pa.list_(pa.float32())  # v2.x files often hold variable-length lists
    features = {
        HEAD: {"dtype": "image", "shape": [16, 16, 3]},
        WRIST: {"dtype": "video", "shape": [16, 16, 3]},
        "observation.state": {"dtype": "float32", "shape": [8]},
        "action": {"dtype": "float32", "shape": [8]},
    }
    info = {
        "codebase_version": "v2.1",
        "fps": fps,
        "chunks_size": 1000,
        "features": features,
        "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
    }
    (root / "meta").mkdir(parents=True)
    (root / "meta/info.json").write_text(json.dumps(info))
    (root / "meta/tasks.jsonl").write_text(json.dumps({"task_index": 0, "task": TASK}) + "\n")
    lines = [
        json.dumps({"episode_index": e, "tasks": [TASK], "length": len(ep["action"])}) for e, ep in enumerate(episodes)
    ]
    (root / "meta/episodes.jsonl").write_text("\n".join(lines) + "\n")
    for e, ep in enumerate(episodes):
        T = len(ep["action"])
        pngs = []
        for frame in ep[HEAD]:
            buf = io.BytesIO()
            Image.fromarray(frame).save(buf, format="PNG")
            pngs.append({"bytes": buf.getvalue(), "path": None})
        table = pa.table(
            {
                HEAD: pa.array(pngs, lerobot_io.IMAGE_ARROW_TYPE),
                "observation.state": pa.array(ep["observation.state"].tolist(), state_type),
                "action": pa.array(ep["action"].tolist(), state_type),
                "timestamp": pa.array(np.arange(T, dtype=np.float32) / fps),
                "frame_index": pa.array(np.arange(T)),
                "episode_index": pa.array(np.full(T, e)),
            }
        )
        (root / "data/chunk-000").mkdir(parents=True, exist_ok=True)
        pq.write_table(table, root / f"data/chunk-000/episode_{e:06d}.parquet")
        video = root / f"videos/chunk-000/{WRIST}/episode_{e:06d}.mp4"
        video.parent.mkdir(parents=True, exist_ok=True)
        with av.open(str(video), "w") as container:
            stream = container.add_stream("h264", rate=fps, options={"crf": "18"})
            stream.width, stream.height, stream.pix_fmt = 16, 16, "yuv420p"
            for t, frame in enumerate(ep[WRIST]):
                video_frame = av.VideoFrame.from_ndarray(frame, format="rgb24")
                video_frame.pts = t
                for packet in stream.encode(video_frame):
                    container.mux(packet)
            for packet in stream.encode(None):
                container.mux(packet)


def test_reads_v21_layout(tmp_path):
    episodes = [make_episode(T, 16, seed) for seed, T in enumerate([7, 5])]
    write_v21(tmp_path / "v21", episodes)
    loaded = load_lerobot_dataset(tmp_path / "v21")
    assert [len(ep) for ep in loaded.episodes] == [7, 5]
    for ep, ref in zip(loaded.episodes, episodes):
        assert ep.task == TASK and np.array_equal(ep.state, ref["observation.state"])
        assert np.array_equal(ep.images[HEAD], ref[HEAD])
        assert np.abs(ep.images[WRIST].astype(int) - ref[WRIST]).mean() < 8
    assert "q01" in loaded.stats["observation.state"]  # computed: v2.1 has no stats.json


def test_reads_dataset_written_by_official_lerobot():
    root, truth = FIXTURES / "lerobot_official_image", FIXTURES / "lerobot_official_image.truth.npz"
    if not root.is_dir() or not truth.is_file():
        pytest.skip(f"official lerobot fixture not found at {root}")
    expected = np.load(truth)
    loaded = load_lerobot_dataset(root)
    assert loaded.info["codebase_version"] == "v3.0"
    joined = {
        name: np.concatenate([get(ep) for ep in loaded.episodes])
        for name, get in {
            "state": lambda ep: ep.state,
            "action": lambda ep: ep.action,
            "head": lambda ep: ep.images[HEAD],
            "wrist": lambda ep: ep.images[WRIST],
            "episode_index": lambda ep: np.full(len(ep), ep.episode_index),
        }.items()
    }
    for name, value in joined.items():
        assert np.array_equal(value, expected[name]), name


# -- errors --


def test_missing_folder(tmp_path):
    with pytest.raises(DatasetError, match="nowhere"):
        load_lerobot_dataset(tmp_path / "nowhere")


def test_missing_and_malformed_info(tmp_path):
    (tmp_path / "meta").mkdir()
    with pytest.raises(DatasetError, match="info.json not found"):
        load_lerobot_dataset(tmp_path)
    (tmp_path / "meta/info.json").write_text("{not json")
    with pytest.raises(DatasetError, match="info.json is not valid JSON"):
        load_lerobot_dataset(tmp_path)
    (tmp_path / "meta/info.json").write_text('{"codebase_version": "v3.0"}')
    with pytest.raises(DatasetError, match="info.json has no 'fps'"):
        load_lerobot_dataset(tmp_path)


def test_unsupported_version(image_dataset, tmp_path):
    root = copy_of(image_dataset, tmp_path)
    edit_info(root, lambda info: info.update(codebase_version="v1.6"))
    with pytest.raises(DatasetError, match="unsupported codebase_version 'v1.6'"):
        load_lerobot_dataset(root)


@pytest.mark.parametrize("fps", [0, -10, None, "10", float("nan"), True])
def test_fps_must_be_a_positive_number(image_dataset, tmp_path, fps):
    # fps sets every time in seconds (timestamps, the re-anchoring ramp, timing errors)
    root = copy_of(image_dataset, tmp_path)
    edit_info(root, lambda info: info.update(fps=fps))
    with pytest.raises(DatasetError, match=r"meta/info.json: fps must be a number > 0, got "):
        load_lerobot_dataset(root)


def test_missing_feature_and_column(image_dataset, tmp_path):
    root = copy_of(image_dataset, tmp_path)
    with pytest.raises(DatasetError, match="no feature 'observation.images.top'.*observation.images.head"):
        load_lerobot_dataset(root, image_keys=("observation.images.top",))
    edit_table(root / "data/chunk-000/file-000.parquet", lambda t: t.drop_columns(["action"]))
    with pytest.raises(DatasetError, match=r"file-000.parquet has no column 'action' \(columns: .*observation.state"):
        load_lerobot_dataset(root)


def test_state_width_differs_from_info(image_dataset, tmp_path):
    root = copy_of(image_dataset, tmp_path)
    edit_info(root, lambda info: info["features"]["observation.state"].update(shape=[7]))
    with pytest.raises(DatasetError, match="'observation.state' has width 8, but meta/info.json gives shape \\[7\\]"):
        load_lerobot_dataset(root)


def test_non_finite_action(image_dataset, tmp_path):
    root = copy_of(image_dataset, tmp_path)

    def poison(table):
        action = table.column("action").to_pylist()
        action[8 + 3][2] = float("nan")  # episode 1 starts at row 8
        i = table.column_names.index("action")
        return table.set_column(i, "action", pa.array(action, table.schema.field("action").type))

    edit_table(root / "data/chunk-000/file-000.parquet", poison)
    with pytest.raises(DatasetError, match="'action' is nan in episode 1, frame 3"):
        load_lerobot_dataset(root)


def test_frames_not_contiguous(image_dataset, tmp_path):
    root = copy_of(image_dataset, tmp_path)
    order = list(range(21))
    order[3], order[10] = order[10], order[3]  # a frame of episode 1 inside episode 0
    edit_table(root / "data/chunk-000/file-000.parquet", lambda t: t.take(order))
    with pytest.raises(DatasetError, match="frames of episode 0 are not contiguous"):
        load_lerobot_dataset(root)
    order = list(range(21))
    order[1], order[2] = order[2], order[1]  # frames 1 and 2 of episode 0 swapped
    shutil.copy(image_dataset[0] / "data/chunk-000/file-000.parquet", root / "data/chunk-000/file-000.parquet")
    edit_table(root / "data/chunk-000/file-000.parquet", lambda t: t.take(order))
    with pytest.raises(DatasetError, match="frames of episode 0 are not contiguous: its frame 1 has frame_index 2"):
        load_lerobot_dataset(root)


def test_missing_unreadable_and_misaligned_video(video_dataset, tmp_path):
    root = copy_of(video_dataset, tmp_path)
    mp4 = root / f"videos/{WRIST}/chunk-000/file-000.mp4"
    mp4.unlink()
    with pytest.raises(DatasetError, match=f"video file .*{WRIST}/chunk-000/file-000.mp4 not found"):
        load_lerobot_dataset(root)
    mp4.write_bytes(b"this is not an mp4")
    with pytest.raises(DatasetError, match="cannot read video file .*file-000.mp4"):
        load_lerobot_dataset(root)
    shutil.copy(video_dataset[0] / mp4.relative_to(root), mp4)
    column = f"videos/{HEAD}/from_timestamp"
    edit_table(
        root / "meta/episodes/chunk-000/file-000.parquet",
        lambda t: t.set_column(t.column_names.index(column), column, pa.array([0.0, 5.0])),
    )
    with pytest.raises(DatasetError, match=f"no frame at 5.000 s for '{HEAD}' of episode 1, frame 0"):
        load_lerobot_dataset(root)


def test_writer_refuses_to_overwrite(tmp_path):
    episodes = [make_episode(4, 8, 0)]
    root = write_lerobot_dataset(tmp_path / "ds", episodes, fps=10)
    with pytest.raises(DatasetError, match=f"refusing to overwrite {root}"):
        write_lerobot_dataset(root, episodes, fps=10)
    episodes[0]["action"] = episodes[0]["action"] + 1
    write_lerobot_dataset(root, episodes, fps=10, overwrite=True)
    assert np.array_equal(load_lerobot_dataset(root).episodes[0].action, episodes[0]["action"])
    assert [p.name for p in tmp_path.iterdir()] == ["ds"]  # no temporary folders left behind
    (tmp_path / "empty").mkdir()
    write_lerobot_dataset(tmp_path / "empty", episodes, fps=10)  # an empty folder is fine


def test_writer_rejects_bad_episodes(tmp_path):
    bad = make_episode(4, 8, 0)
    bad["observation.state"][2, 1] = np.inf
    with pytest.raises(DatasetError, match="episode 0: 'observation.state' is not finite at frame 2"):
        write_lerobot_dataset(tmp_path / "ds", [bad], fps=10)
    short = make_episode(4, 8, 1)
    short["action"] = short["action"][:3]
    with pytest.raises(DatasetError, match="episode 1: 'action' has 3 frames"):
        write_lerobot_dataset(tmp_path / "ds", [make_episode(4, 8, 0), short], fps=10)
    assert not any(tmp_path.iterdir())  # a failed write leaves nothing
