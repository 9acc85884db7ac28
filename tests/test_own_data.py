"""A robot's own LeRobot dataset, end to end: other feature names, non-square images, another fps,
a recorded phase column with its own ids, the official lerobot fixture, and bad input."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

import data
import evaluate
import phaseplan as pp
import simulate
import speed
import train_actions
import train_planner
import trainer
from conftest import with_mixture
from flags import make_config
from lerobot_io import DatasetError, write_lerobot_dataset
from trainer import StageError

HEAD, WRIST = "observation.images.cam_high", "observation.images.cam_right_wrist"
STATE, ACTION, SKILL = "observation.joints", "action.joint_targets", "observation.skill_id"
IDS = (10, 20, 30, 40)  # the recording's own ids for WAIT, ACT, RELEASE, RETURN_HOME
MAPPING = [
    "--image-keys",
    f"{HEAD},{WRIST}",
    "--state-key",
    STATE,
    "--action-key",
    ACTION,
    "--phase-key",
    SKILL,
    "--phase-names",
    ",".join(f"{i}:{p}" for i, p in zip(IDS, data.PHASES)),
]
FIXTURE = Path(__file__).resolve().parents[2] / "shared" / "fixtures" / "lerobot_official_image"


@pytest.fixture(scope="module")
def own(dataset, tmp_path_factory):
    """The tiny demonstrations re-recorded as another robot's dataset: cameras cam_high and
    cam_right_wrist at 48 x 64, 15 fps, state and action under other names, and a phase column of
    the recording's own ids (the labels the box rules gave)."""
    demos = data.load_demonstrations(dataset)
    root = tmp_path_factory.mktemp("own") / "robot_dataset"
    write_lerobot_dataset(root, recorded(demos), fps=15)
    return root, demos


def recorded(demos, T=None):
    """The episodes of `demos` as that robot records them (the first T frames of each; None = all)."""
    rows = np.arange(48) * 64 // 48  # 64 -> 48 rows: a non-square frame
    for ep, lab in zip(demos.episodes, demos.labels):
        n = len(ep) if T is None else T
        yield {
            "task": ep.task,
            "observation.state": np.zeros((n, 2)),
            "action": np.zeros((n, 2)),
            STATE: ep.state[:n],
            ACTION: ep.action[:n],
            SKILL: np.asarray(IDS)[lab[:n]],
            HEAD: ep.images[data.IMAGE_KEYS[0]][:n, rows],
            WRIST: ep.images[data.IMAGE_KEYS[1]][:n, rows],
        }


def flags(runs, root, *extra):
    return ["--preset", "tiny", "--runs", str(runs), "--data", str(root), "--device", "cpu", *extra]


def test_stages_and_evaluation_run_on_another_robots_dataset(own, mixture, tmp_path):
    root, demos = own
    with_mixture(tmp_path, mixture)
    info = json.loads((root / "meta" / "info.json").read_text())
    assert info["fps"] == 15 and info["features"][HEAD]["shape"] == [48, 64, 3]
    train_planner.main(flags(tmp_path, root, *MAPPING))  # pretrains the base first
    split = json.loads((tmp_path / "tiny" / "split.json").read_text())
    assert split["keys"]["image_keys"] == [HEAD, WRIST] and split["keys"]["image_size"] == 64
    train_actions.main(flags(tmp_path, root))  # the mapping comes from split.json
    # ... and the dataset too: the command evaluate.py prints for a missing run has no --data
    train_actions.main(["--preset", "tiny", "--runs", str(tmp_path), "--device", "cpu", "--method", "original"])
    assert not (tmp_path / "tiny" / "dataset").exists()
    config = json.loads((tmp_path / "tiny" / "actions" / "phaseplan" / "seed0" / "config.json").read_text())
    assert config["dataset"]["keys"]["phase_key"] == SKILL and config["dataset"]["fps"] == 15
    assert config["model"]["image_size"] == 64  # 48 x 64 resized with padding
    res = evaluate.main(["--preset", "tiny", "--runs", str(tmp_path), "--device", "cpu"])
    assert res["planner"]["full"]["windows"] > 0 and 0 <= res["planner"]["full"]["accuracy"] <= 1
    r = res["planner"]["full"]
    steps, seconds = r["transition_timing_error"], r["transition_timing_error_s"]  # NaN when no type matched
    assert (np.isnan(steps) and np.isnan(seconds)) or seconds == pytest.approx(steps / 15)
    # the labels are the recorded column, mapped: the same phases the box rules gave the original
    loaded = trainer.prepare_data(
        make_config(trainer.StageConfig, {"tiny": {}}, "tiny", runs=str(tmp_path), data=str(root)),
        trainer.setup_device("cpu"),
    )
    assert all(np.array_equal(a, b) for a, b in zip(loaded.demos.labels, demos.labels))
    # another mapping in the same run folder is refused, naming the flag
    with pytest.raises(StageError, match="--state-key"):
        train_actions.main(flags(tmp_path, root, "--state-key", "observation.state"))
    # replay reads the run's own dataset with its recorded mapping
    out = simulate.main(
        [
            "--mode",
            "replay",
            "--preset",
            "tiny",
            "--runs",
            str(tmp_path),
            "--run",
            "phaseplan",
            "--episodes",
            "1",
            "--out",
            str(tmp_path / "sim"),
        ]
    )
    assert out["summary"]["episodes"] == 1 and np.isfinite(out["summary"]["tracking_mae_rad"])


def test_episodes_shorter_than_the_speed_history_are_named(own, tmp_path):
    """The speed estimator reads a head view `history` frames back: a recording whose episodes all end
    before that is refused by speed.py with the history named, before anything is written."""
    root, demos = own
    T = pp.ModelConfig.history - 2
    assert min(len(ep) for ep in demos.episodes) > T  # the cut below makes every episode too short
    cut = write_lerobot_dataset(tmp_path / "short", recorded(demos, T), fps=15)
    why = rf"{cut}: no episode of the training split is longer than history = {T + 2} frames"
    with pytest.raises(StageError, match=why):
        speed.main(flags(tmp_path / "runs", cut, *MAPPING))
    assert not (tmp_path / "runs" / "tiny" / "speed").exists()


def test_the_hand_dimension_is_a_flag(own):
    """The hand command is never smoothed: with --hand-dim 0, dimension 0 keeps its recorded WAIT
    tremor and dimension 7 is smoothed like a joint; with the default (last) it is the reverse."""
    root, _ = own
    names = ",".join(f"{i}:{p}" for i, p in zip(IDS, data.PHASES))
    keys = dict(image_keys=(HEAD, WRIST), state_key=STATE, action_key=ACTION, phase_key=SKILL, phase_names=names)
    last = data.load_demonstrations(root, keys=data.DataKeys(**keys))
    first = data.load_demonstrations(root, keys=data.DataKeys(**keys, hand_dim=0))
    wait = last.labels[0] == data.WAIT
    raw = last.episodes[0].action
    assert np.array_equal(first.actions[0][wait, 0], raw[wait, 0]) and not np.array_equal(
        last.actions[0][wait, 0], raw[wait, 0]
    )
    assert np.array_equal(last.actions[0][:, 7], raw[:, 7])
    with pytest.raises(DatasetError, match="--hand-dim 9 is outside the 8 dimensions"):
        data.load_demonstrations(root, keys=data.DataKeys(**keys, hand_dim=9))
    assert data.parse_hand_dim("none") is None and data.parse_hand_dim("last") == -1 and data.parse_hand_dim("2") == 2


def test_phase_columns_of_strings_and_their_errors():
    names = np.array(["WAIT", "act", "RELEASE", "return_home"], dtype=object)
    mapping = data.phase_index_map(names, "")
    assert data.map_phases(names, mapping, "ds", 0, "skill").tolist() == [0, 1, 2, 3]
    skills = np.array(["idle", "reach", "grasp", "drop", "home"], dtype=object)
    mapping = data.phase_index_map(skills, "idle:WAIT,reach:ACT,grasp:ACT,drop:RELEASE,home:RETURN_HOME")
    assert data.map_phases(skills, mapping, "ds", 0, "skill").tolist() == [0, 1, 1, 2, 3]
    with pytest.raises(DatasetError, match=r"ds: episode 4, frame 1: skill = 'wave' is not a phase"):
        data.map_phases(np.array(["idle", "wave"], dtype=object), mapping, "ds", 4, "skill")
    with pytest.raises(DatasetError, match=r"episode 0, frame 2: skill = 7 is not a phase"):
        data.map_phases(np.array([0, 1, 7]), data.phase_index_map(np.array([0, 1, 7]), ""), "ds", 0, "skill")
    with pytest.raises(DatasetError, match="--phase-names: 'reach:GRAB'"):
        data.phase_index_map(skills, "reach:GRAB")


@pytest.mark.parametrize("key", ["frame_index", "episode_index", "timestamp", "index", "task_index"])
def test_bookkeeping_columns_are_not_phase_keys(own, key):
    with pytest.raises(DatasetError, match=rf"--phase-key '{key}' is a bookkeeping column"):
        data.load_demonstrations(own[0], keys=data.DataKeys((HEAD, WRIST), STATE, ACTION, key))


def test_bad_mappings_are_named(own):
    root, _ = own
    with pytest.raises(DatasetError, match=r"no feature 'observation.images.top'"):
        data.load_demonstrations(root, keys=data.DataKeys(("observation.images.top", WRIST), STATE, ACTION, SKILL))
    with pytest.raises(DatasetError, match=rf"'{STATE}' is not a camera \(dtype 'float32'"):
        data.load_demonstrations(root, keys=data.DataKeys((STATE, WRIST), STATE, ACTION, SKILL))
    with pytest.raises(DatasetError, match="phase labels need a per-frame phase column"):
        data.load_demonstrations(root, keys=data.DataKeys((HEAD, WRIST), STATE, ACTION))


def video_dataset(tmp_path, T, seed):
    """One random episode of T frames with 32 x 32 H.264 cameras."""
    rng = np.random.default_rng(seed)
    cams = {k: rng.integers(0, 255, (T, 32, 32, 3), dtype=np.uint8) for k in data.IMAGE_KEYS}
    ep = {"task": "t", "observation.state": rng.random((T, 8)), "action": rng.random((T, 8)), **cams}
    return write_lerobot_dataset(tmp_path / "v", [ep], fps=10, image_storage="video", video_codec="h264")


def test_a_video_whose_frames_disagree_with_info_json_is_refused(tmp_path):
    root = video_dataset(tmp_path, 6, 0)
    info = json.loads((root / "meta" / "info.json").read_text())
    info["features"]["observation.images.head"]["shape"] = [48, 32, 3]
    (root / "meta" / "info.json").write_text(json.dumps(info))
    with pytest.raises(DatasetError, match=r"decodes to frames of shape \(32, 32, 3\), meta/info.json declares"):
        data.load_lerobot_dataset(root)


def test_an_unreadable_video_is_named(tmp_path):
    root = video_dataset(tmp_path, 4, 1)
    video = next((root / "videos").rglob("*.mp4"))
    video.write_bytes(b"not an mp4")
    with pytest.raises(DatasetError, match=rf"cannot read video file {video}"):
        data.load_lerobot_dataset(root)


@pytest.mark.skipif(not FIXTURE.is_dir(), reason="the official lerobot fixture is beside the project only")
def test_the_official_lerobot_dataset_summarizes_without_labels(tmp_path, capsys):
    copy = tmp_path / "official"
    shutil.copytree(FIXTURE, copy)
    s = data.main(["--data", str(copy)])
    out = capsys.readouterr().out
    assert s["episodes"] == 3 and s["frames"] == 100 and s["fps"] == 10
    assert "need phase labels" in out and "train_planner.py" in out
