"""Takeover demonstrations (dagger.py): the operator finishes from the policy's own state, and only
its frames train."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import conveyor
import dagger
import data

REPO = Path(__file__).resolve().parents[1]


class FixedPolicy:
    """Always the same chunk: the arm held at `q` with the hand command `hand`."""

    H = 16

    def __init__(self, q, hand):
        self.chunk = np.tile(np.append(q, hand), (self.H, 1)).astype(np.float32)

    def reset(self):
        pass

    def predict(self, obs):
        return self.chunk, None


@pytest.fixture(scope="module")
def world():
    return conveyor.ConveyorWorld(conveyor.WorldConfig())


@pytest.mark.parametrize("hand, at", [(1.0, "hand closed, empty"), (0.0, "hand open")])
def test_the_operator_takes_over_from_where_the_policy_left_the_arm_and_finishes(world, hand, at):
    # the arm held 20 cm from its home pose (hand down, as the policies hold it)
    ik = conveyor.IK(world.model)
    q = ik.solve(conveyor.HOME_Q, conveyor.HOME_TCP + [0.1, 0.15, -0.1], conveyor.GRASP_ROT, rest=conveyor.HOME_Q)
    assert np.abs(q - conveyor.HOME_Q).max() > 0.3
    r = dagger.run_takeover_episode(world, FixedPolicy(q, hand), seed=0, takeover=5, execute_steps=4)
    rec, k = r["record"], r["takeover_frame"]
    assert r["success"] and r["at_takeover"] == at
    assert (rec["phase"][:k] == -1).all() and (rec["phase"][k:] >= 0).all()
    assert np.allclose(rec["action"][:k], FixedPolicy(q, hand).chunk[0])  # the policy's frames: its actions
    # the operator starts from the arm's actual joints, not from its own home command
    assert np.abs(rec["action"][k, :7] - rec["state"][k, :7]).max() < 0.1
    assert rec["action"][k, 7] == 0.0  # ... and opens the hand to approach the package again
    assert len(rec["state"]) == len(rec["action"]) == len(rec["boxes"]) == world.frame


def test_no_takeover_before_the_red_package_is_actionable(world):
    world.reset(0)
    op = conveyor.make_operator(world, 0)
    assert world.package_pos(0)[1] < world.cfg.actionable_y
    assert not op.take_over() and op.sub == "wait" and op.phase == "WAIT"


def test_windows_and_phase_counts_start_at_the_takeover(dataset):
    D = data.load_demonstrations(dataset)
    assert D.train_from == [0] * len(D.episodes)  # an ordinary dataset trains on every frame
    D.train_from = [7] + [0] * (len(D.episodes) - 1)
    eps = list(range(len(D.episodes)))
    idx = data.window_index(D, eps, 16)
    assert idx[idx[:, 0] == 0, 1].min() == 7 and idx[idx[:, 0] == 1, 1].min() == 0
    counts = np.zeros(4, np.int64)  # every valid position of every window, counted one by one
    for i, t in idx[:, :2]:
        lab = D.labels[i][t : t + 16]
        np.add.at(counts, lab, 1)
    assert (data.phase_position_counts(D, eps, 16, 4) == counts).all()


def test_dagger_adds_takeover_episodes_to_the_unchanged_demonstrations(reproduced, tmp_path):
    runs = reproduced[0].parent
    summary = dagger.main(["--preset", "tiny", "--runs", str(runs), "--out", str(tmp_path)])
    src, dst = runs / "tiny" / "dataset", tmp_path / "tiny" / "dataset"
    old, new = data.load_demonstrations(src), data.load_demonstrations(dst)
    n = len(old.episodes)
    assert len(new.episodes) == n + 2 == summary["source_episodes"] + summary["takeover_episodes"]
    for a, b in zip(old.episodes, new.episodes):
        assert (a.state == b.state).all() and (a.action == b.action).all()
        assert all((a.images[k] == b.images[k]).all() for k in a.images)
    assert all((x == y).all() for x, y in zip(old.labels, new.labels))  # the demonstrations' labels too
    meta = data.read_episode_meta(dst)
    frames = [meta[n + j]["takeover_frame"] for j in range(2)]
    assert new.train_from == [0] * n + frames and min(frames) > 0
    log = data.read_phase_log(dst)
    assert all((log[n + j][: frames[j]] == -1).all() and (log[n + j][frames[j] :] >= 0).all() for j in range(2))
    assert json.loads((tmp_path / "tiny" / "dagger.json").read_text())["takeover_episodes"] == 2


def test_dagger_bad_input_is_refused_in_one_line_and_nothing_is_written(reproduced, tmp_path):
    runs = str(reproduced[0].parent)
    out = tmp_path / "out"
    (out / "tiny" / "dataset").mkdir(parents=True)
    (out / "tiny" / "dataset" / "keep.txt").write_text("mine")
    cases = [
        (["--episodes", "0", "--out", str(tmp_path / "a")], "--episodes must be >= 1"),
        (["--out", runs], "would replace its own source"),
        (["--out", str(out)], "refusing to overwrite"),
        (["--out", str(tmp_path / "b"), "--noise-scale", "-1"], "--noise-scale must be"),
        (["--out", str(tmp_path / "c"), "--policy", "nosuch"], "nosuch"),
        (["--runs", str(tmp_path / "empty"), "--out", str(tmp_path / "d")], "no task dataset"),
    ]
    for extra, message in cases:
        with pytest.raises((conveyor.SimulationError, data.DatasetError), match=message):
            dagger.main(["--preset", "tiny", "--runs", runs, *extra])
    # on the command line: one line, a non-zero exit
    r = subprocess.run(
        [sys.executable, "dagger.py", "--preset", "tiny", "--runs", runs, "--out", str(out)],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
        env=os.environ,
    )
    assert r.returncode != 0 and "refusing to overwrite" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert (out / "tiny" / "dataset" / "keep.txt").read_text() == "mine"
    assert not any((tmp_path / x).exists() for x in "abcd")
