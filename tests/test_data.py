"""Synthetic demonstrations (data.py): generation, phase labels, preprocessing, windows."""

import json
from types import SimpleNamespace

import numpy as np
import pytest
import torch

import data
import lerobot_io
from flags import FlagError


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("tiny") / "dataset"
    cfg = data.DataConfig(episodes=4, workers=2)
    data.generate_dataset(root, cfg, progress=False)
    return root


def test_generated_dataset_layout_and_sidecars(tiny):
    info = json.loads((tiny / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["total_episodes"] == 4 and info["fps"] == 10
    for rel in (
        "meta/stats.json",
        "meta/tasks.parquet",
        "meta/episodes/chunk-000/file-000.parquet",
        "data/chunk-000/file-000.parquet",
        data.BOXES_FILE,
        data.PHASE_LOG_FILE,
        data.EPISODES_FILE,
    ):
        assert (tiny / rel).is_file(), rel
    boxes = data.read_boxes(tiny)
    assert len(boxes) == info["total_frames"]
    objs = boxes[(0, 0)]
    assert {"label", "id", "bbox", "visible"} <= set(objs[0])
    # the teleoperator's log is not a dataset column: nothing that loads the data can train on it
    assert not any("phase" in k for k in info["features"])


def test_generation_is_deterministic_and_refuses_to_overwrite(tiny, tmp_path):
    again = tmp_path / "again"
    data.generate_dataset(again, data.DataConfig(episodes=4, workers=1), progress=False)
    a, b = data.load_lerobot_dataset(tiny), data.load_lerobot_dataset(again)
    for ea, eb in zip(a.episodes, b.episodes):
        assert np.array_equal(ea.action, eb.action) and np.array_equal(
            ea.images["observation.images.head"], eb.images["observation.images.head"]
        )
    with pytest.raises(data.DatasetError, match="refusing to overwrite"):
        data.generate_dataset(again, data.DataConfig(episodes=1), progress=False)


def test_constructed_labels_agree_with_the_teleoperator_log(tiny):
    demos = data.load_demonstrations(tiny)
    assert demos.label_status == ["ok"] * 4
    log = data.read_phase_log(tiny)
    agree = data.label_agreement({ep.episode_index: lab for ep, lab in zip(demos.episodes, demos.labels)}, log)
    assert agree["frame_agreement"] >= 0.98 and agree["boundaries_within_tol"] >= 0.95


def test_label_rules_on_a_hand_made_episode():
    """A synthetic trace: still (tremor) -> moving -> grasp -> open over basket -> rest -> return."""
    T = 60
    rng = np.random.default_rng(0)
    q = np.zeros((T, 7)) + rng.normal(0, 0.003, (T, 7))
    q[20:40] += np.linspace(0.05, 1, 20)[:, None] * np.linspace(1, 2, 7)  # moved at frame 20
    q[40:] = q[39]
    q[48:] += np.linspace(-0.02, -1, 12)[:, None]  # moved again at 48
    c = np.zeros(T)
    c[30:42] = 0.25  # holding, opens at 42
    state = np.concatenate([q, c[:, None]], 1)
    box = lambda x: {"visible": True, "bbox": [x, 0, x + 5, 5]}
    frames = []
    for t in range(T):
        g = box(10 if t < 35 else 40)
        frames.append([dict(g, label="gripper"), dict(box(10), label="target_package"), dict(box(40), label="basket")])
    lab, status = data.construct_phase_labels(state, frames)
    assert status == "ok"
    assert int(np.argmax(lab == data.ACT)) == 19  # the state moves at 20 -> the action at 19
    assert int(np.argmax(lab == data.RELEASE)) == 41  # the closure drops at 42
    assert int(np.argmax(lab == data.RETURN_HOME)) == 47  # the arm moves again at 48
    # no opening over the basket: the rule says so and stops at ACT
    far = [[f[0] | {"bbox": [100, 100, 105, 105]}, f[1], f[2]] for f in frames]
    lab2, status2 = data.construct_phase_labels(state, far)
    assert "R2" in status2 and lab2.max() == data.ACT


def test_preprocessing_removes_wait_jitter_and_reanchors(tiny):
    demos = data.load_demonstrations(tiny)
    rep = data.preprocessing_report(demos)
    assert rep["wait_spread_raw"] > 1e-3 and rep["wait_spread_processed"] < 1e-6
    assert rep["boundary_step_processed_max"] <= rep["typical_act_step"]
    for ep, proc, lab in zip(demos.episodes, demos.actions, demos.labels):
        np.testing.assert_array_equal(proc[:, 7], ep.action[:, 7])  # hand command untouched
        late = lab == data.RELEASE
        np.testing.assert_array_equal(proc[late], ep.action[late])  # only WAIT and the blend change


def test_windows_follow_the_index_convention(tiny):
    demos = data.load_demonstrations(tiny)
    split = data.split_episodes(len(demos.episodes), 0.25, seed=0)
    assert sorted(split["train"] + split["val"]) == list(range(4)) and len(split["val"]) == 1
    assert split == data.split_episodes(4, 0.25, seed=0)
    norm = data.QuantileNormalizer.fit(demos, split["train"])
    ds = data.WindowDataset(demos, split["train"], norm, H=16)
    i = split["train"][0]
    T = len(demos.episodes[i])
    assert len(ds) == sum(len(demos.episodes[j]) for j in split["train"])
    item = ds[5]  # episode i, frame 5
    np.testing.assert_allclose(item["actions_raw"].numpy(), demos.actions[i][5:21])
    np.testing.assert_array_equal(item["phase"].numpy(), demos.labels[i][5:21])
    assert item["valid"].all() and bool(item["full"])
    last = ds[T - 3]  # 3 frames before the end: 3 valid positions
    assert last["valid"].tolist() == [True] * 3 + [False] * 13 and not bool(last["full"])
    assert item["head"].shape == (3, 64, 64) and -1.0 <= item["head"].min() and item["head"].max() <= 1.0
    back = norm.unnormalize(item["actions"].numpy(), "action")
    np.testing.assert_allclose(back, item["actions_raw"].numpy(), atol=1e-5)


def test_windows_hold_the_head_view_k_frames_earlier_and_the_belt_speed(tiny):
    demos = data.load_demonstrations(tiny)
    norm = data.QuantileNormalizer.fit(demos, [0])
    plain, ds = (data.WindowDataset(demos, [0, 1], norm, H=16, history=k) for k in (1, 3))
    for t, earlier in ((5, 2), (3, 0), (1, 0)):  # before frame k: the episode's first frame
        assert torch.equal(ds[t]["head_past"], plain[earlier]["head"]) and torch.equal(ds[t]["head"], plain[t]["head"])
    assert "wrist_past" not in ds[5]
    first, second = ds[0]["speed"], ds[len(ds) - 1]["speed"]  # one speed per episode, each its boxes'
    assert float(first) == pytest.approx(demos.speed[0]) and float(second) == pytest.approx(demos.speed[1])
    assert 0 < demos.speed[0] and demos.speed[0] != demos.speed[1]


def test_the_belt_speed_is_the_median_shift_of_the_packages_boxes():
    """belt_speed by hand: two packages moving 2 px per frame along x, one moving with the hand (an
    outlier the median ignores), two boxes at the image edge (clipped, left out), 10 fps, 40 px wide."""

    def frame(t):
        return [
            {"label": "target_package", "id": "p0", "bbox": [5 + 2 * t, 10, 9 + 2 * t, 14]},
            {"label": "package", "id": "p1", "bbox": [20 + 2 * t, 10, 24 + 2 * t, 14]},
            {"label": "package", "id": "p2", "bbox": [0, 20, 3 + 5 * t, 24]},  # at the left edge: clipped
            {"label": "package", "id": "p4", "bbox": [0, 30, 1 + 5 * t, 34]},  # the same
            {"label": "gripper", "id": "g", "bbox": [10, 10 + 6 * t, 14, 14 + 6 * t]},  # not a package
            {"label": "package", "id": "p3", "bbox": None},  # not seen
        ]

    frames = [frame(t) for t in range(4)]
    assert data.belt_speed(frames, (40, 40), 10.0) == pytest.approx(2 * 10 / 40)
    frames[3][0]["bbox"] = [11, 25, 15, 29]  # p0 lifted 15 px in its last frame: the median stays 2 px
    assert data.belt_speed(frames, (40, 40), 10.0) == pytest.approx(2 * 10 / 40)
    assert data.belt_speed([frame(0)], (40, 40), 10.0) == 0.0  # one frame: no motion seen


def test_window_index_on_hand_made_labels():
    """(episode, t, full, cross) of every frame, worked by hand for H = 3: cross-phase comes from
    the ground-truth labels of the valid positions only."""
    demos = SimpleNamespace(labels=[np.array([0, 0, 0, 1, 1, 2]), np.array([3, 3])])
    rows = data.window_index(demos, [0, 1], H=3).tolist()
    assert rows == [
        [0, 0, 1, 0],
        [0, 1, 1, 1],
        [0, 2, 1, 1],
        [0, 3, 1, 1],
        [0, 4, 0, 1],
        [0, 5, 0, 0],
        [1, 0, 0, 0],
        [1, 1, 0, 0],
    ]
    assert data.window_index(demos, [1], H=3).tolist() == [[1, 0, 0, 0], [1, 1, 0, 0]]


def test_short_episode_is_kept_and_masked(tiny):
    demos = data.load_demonstrations(tiny)
    ep = demos.episodes[0]
    cut = 10  # shorter than H
    demos.data.episodes[0] = data.LeRobotEpisode(
        ep.episode_index, ep.task, ep.state[:cut], ep.action[:cut], {k: v[:cut] for k, v in ep.images.items()}
    )
    demos.labels[0], demos.actions[0] = demos.labels[0][:cut], demos.actions[0][:cut]
    norm = data.QuantileNormalizer.fit(demos, [1, 2, 3])
    ds = data.WindowDataset(demos, [0], norm, H=16)
    assert len(ds) == cut and not any(bool(ds[n]["full"]) for n in range(cut))
    assert int(ds[0]["valid"].sum()) == cut


def test_cli_summarizes(tiny, capsys):
    s = data.main(["--data", str(tiny), "--check-labels"])
    out = capsys.readouterr().out
    assert s["episodes"] == 4 and "frame agreement" in out and "cross phases" in out


def test_dataset_key_flags_set_only_the_keys_they_name():
    """DataFlags ('' = the default) -> DataKeys values: the cameras split at the comma, the hand parsed."""
    cfg = data.DataCommand(image_keys="top,wrist", hand_dim="none", image_size=32)
    assert data.DataKeys(**data.given_keys(cfg)) == data.DataKeys(("top", "wrist"), hand_dim=None, image_size=32)
    assert data.given_keys(data.DataCommand()) == {}
    with pytest.raises(FlagError, match="--workers must be >= 1, got 0"):
        data.main(["--preset", "tiny", "--workers", "0"])


def _small_dataset(root, skill=None, T=20):
    ep = {
        "task": "sort",
        "observation.state": np.zeros((T, 8), np.float32),
        "action": np.zeros((T, 8), np.float32),
        "observation.images.head": np.zeros((T, 8, 8, 3), np.uint8),
        "observation.images.wrist": np.zeros((T, 8, 8, 3), np.uint8),
    }
    if skill is not None:
        ep["observation.skill_id"] = np.asarray(skill, np.int64)
    return data.write_lerobot_dataset(root, [ep], fps=10)


def test_phase_column_replaces_label_construction(tmp_path):
    skill = np.r_[np.zeros(5), np.ones(10), 2 * np.ones(2), 3 * np.ones(3)].astype(np.int64)
    root = _small_dataset(tmp_path / "d", skill)
    demos = data.load_demonstrations(root, keys=data.DataKeys(phase_key="observation.skill_id"))
    np.testing.assert_array_equal(demos.labels[0], skill)
    assert demos.label_status == ["column observation.skill_id"]


def test_missing_boxes_and_bad_phase_values_are_named(tmp_path):
    root = _small_dataset(tmp_path / "a")
    with pytest.raises(data.DatasetError, match="boxes.jsonl"):
        data.load_demonstrations(root)
    bad = np.zeros(20, np.int64)
    bad[7] = 9
    root = _small_dataset(tmp_path / "b", bad)
    with pytest.raises(data.DatasetError, match="episode 0, frame 7"):
        data.load_demonstrations(root, keys=data.DataKeys(phase_key="observation.skill_id"))


def test_resize_with_pad_keeps_the_aspect_and_centres():
    x = np.full((2, 48, 64, 3), 200, np.uint8)  # landscape: 64 wide -> 32, 48 high -> 24
    y = data.resize_with_pad(x, 32)
    assert y.shape == (2, 32, 32, 3) and y.dtype == np.uint8
    assert (y[:, :4] == 0).all() and (y[:, 28:] == 0).all()  # 4 black rows above and below
    assert (y[:, 4:28] == 200).all()
    tall = data.resize_with_pad(np.full((96, 48, 3), 9, np.uint8), 64)  # portrait: padded left and right
    assert (tall[:, :16] == 0).all() and (tall[:, 16:48] == 9).all() and (tall[:, 48:] == 0).all()
    same = np.random.default_rng(0).integers(0, 255, (64, 64, 3), dtype=np.uint8)
    assert data.resize_with_pad(same, 64) is same
    with pytest.raises(ValueError, match="uint8"):
        data.resize_with_pad(np.zeros((8, 8, 3), np.float32), 4)


def test_box_token_masks_map_the_boxes_onto_each_token_grid(tmp_path):
    """A target box x 10-30, y 20-25 px on a 64-px head image: on the 8 x 8 grid (8-px cells) it
    overlaps columns 1-3 of rows 2-3; the arm's box and an invisible basket never count. Read at
    32 px (grid 4 x 4, the box halved to x 5-15, y 10-12.5) it overlaps columns 0-1 of row 1."""
    objects = [
        {"label": "target_package", "bbox": [10, 20, 30, 25], "visible": True},
        {"label": "arm", "bbox": [0, 0, 64, 64], "visible": True},
        {"label": "basket", "bbox": None, "visible": False},
    ]
    (tmp_path / "annotations").mkdir()
    (tmp_path / data.BOXES_FILE).write_text(json.dumps({"episode_index": 7, "frame_index": 0, "objects": objects}))
    key = data.IMAGE_KEYS[0]

    def demos(size):  # one episode of one frame, its head image read at `size` px
        images = {key: np.zeros((1, size, size, 3), np.uint8)}
        ep = lerobot_io.LeRobotEpisode(7, "task", np.zeros((1, 8), np.float32), np.zeros((1, 8), np.float32), images)
        info = {"features": {key: {"shape": [64, 64, 3]}}}
        return SimpleNamespace(image_keys=(key,), data=SimpleNamespace(info=info), episodes=[ep])

    (m8,) = data.box_token_masks(tmp_path, demos(64), 8)
    want = np.zeros((8, 8), bool)
    want[2:4, 1:4] = True
    assert m8.shape == (1, 64) and (m8[0].reshape(8, 8) == want).all()
    (m4,) = data.box_token_masks(tmp_path, demos(32), 4)
    want = np.zeros((4, 4), bool)
    want[1, 0:2] = True
    assert (m4[0].reshape(4, 4) == want).all()
