"""Trained policies in the MuJoCo world (simulate.py, paper Sec. 4.2): closed loop, replay,
side by side, video, bad input. Uses the tiny runs reproduced once for the whole session."""

import json

import av
import numpy as np
import pytest

import conveyor
import simulate as sim


def _args(root, *extra):
    return ["--preset", "tiny", "--runs", str(root.parent), *extra]


def test_tiny_policy_runs_closed_loop_side_by_side_with_a_video(reproduced, tmp_path):
    root = reproduced[0]
    video = tmp_path / "rollout.mp4"
    out = sim.main(
        _args(
            root,
            "--policy",
            "phaseplan,original,expert",
            "--episodes",
            "1",
            "--seed",
            "500",
            "--execute-steps",
            "8",
            "--video",
            str(video),
            "--out",
            str(tmp_path),
        )
    )
    assert set(out["summary"]) == {"phaseplan", "original", "expert"}
    for name, eps in out["episodes"].items():
        assert eps[0]["seed"] == 500 and eps[0]["frames"] > 0, name
    assert out["summary"]["expert"]["success_rate"] == 1.0
    with av.open(str(video)) as c:
        n = sum(1 for _ in c.decode(video=0))
    assert n == out["episodes"]["phaseplan"][0]["frames"]  # the first policy's frames
    saved = json.loads((tmp_path / "summary.json").read_text())
    assert saved["policies"] == ["phaseplan", "original", "expert"]
    assert saved["execute_steps"] == {"phaseplan": 8, "original": 8}


def test_replay_mode_on_the_tiny_dataset(reproduced, tmp_path):
    out = sim.main(
        _args(reproduced[0], "--mode", "replay", "--run", "phaseplan", "--episodes", "1", "--out", str(tmp_path))
    )
    ep = out["episodes"][0]
    split = json.loads((reproduced[0] / "split.json").read_text())
    assert out["summary"]["episodes"] == 1 and ep["error"] is None
    assert np.isfinite(ep["tracking_mae_rad"]) and 0.0 <= ep["plan_accuracy"] <= 1.0
    assert ep["frames"] == len(ep["plan"]) and split["val"]


def test_run_of_another_world_configuration_is_refused(reproduced, tmp_path):
    with pytest.raises(conveyor.SimulationError, match="camera size 64"):
        sim.main(_args(reproduced[0], "--image-size", "32", "--episodes", "1", "--out", str(tmp_path)))


def test_run_of_another_state_width_is_refused_without_the_camera_hint(reproduced, tmp_path, monkeypatch):
    """The state width cannot be set by a flag: the error names it and does not offer --image-size."""
    monkeypatch.setattr(sim, "STATE_WIDTH", 9)
    with pytest.raises(conveyor.SimulationError, match="state width 8, this world has state width 9") as err:
        sim.main(_args(reproduced[0], "--episodes", "1", "--out", str(tmp_path)))
    assert "--image-size" not in str(err.value) and not (tmp_path / "summary.json").exists()


def test_policy_returning_nan_ends_the_episode_not_the_evaluation(reproduced):
    folder = reproduced[0] / "actions" / "phaseplan" / "seed0"
    world = conveyor.ConveyorWorld()
    policy = sim.TrainedPolicy(folder, world.cfg)
    real = policy.predict
    policy.predict = lambda obs: (real(obs)[0] * np.nan, None)
    r = sim.run_policy_episode(world, policy, 3)
    assert not r["success"] and "non-finite" in r["error"] and r["frames"] == 0
