"""Trained policies in the MuJoCo world (simulate.py, paper Sec. 4.2): closed loop, replay,
side by side, video, bad input. Uses the tiny runs reproduced once for the whole session."""

import json
import re
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import av
import numpy as np
import pytest
import torch

import conveyor
import simulate as sim

REPO = Path(__file__).resolve().parents[1]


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


def test_batched_and_sequential_episodes_draw_the_same_noise_and_agree_on_the_first_chunk(reproduced):
    """predict_many with one generator per episode draws each episode's noise as predict after reset
    does, chunk after chunk (a stream per world seed); the chunks agree up to the rounding of batched
    matrix products."""
    folder = reproduced[0] / "actions" / "phaseplan" / "seed0"
    world = conveyor.ConveyorWorld()
    policy = sim.TrainedPolicy(folder, world.cfg)
    noises, real = [], policy.served.model.sample_actions
    policy.served.model.sample_actions = lambda batch, noise, **kw: (
        noises.append(noise.clone()) or real(batch, noise=noise, **kw)
    )
    seeds = (7, 8, 9)
    observations = [{**(o := world.reset(seed)), "head_past": o["head"]} for seed in seeds]  # as at frame 0
    alone = []  # per episode: its first two chunks and their noises, one episode after another
    for seed, obs in zip(seeds, observations):
        policy.reset(seed)
        alone.append([(policy.predict(obs)[0], noises[-1][0]) for _ in range(2)])
    generators = [policy.new_generator(seed) for seed in seeds]
    together = [(policy.predict_many(observations, generators), noises[-1]) for _ in range(2)]
    for k, (replies, noise) in enumerate(together):  # k: the episode's k-th chunk
        assert noise.shape[0] == len(observations)
        for b, (chunk, _) in enumerate(replies):
            assert torch.equal(noise[b], alone[b][k][1])  # the same noise, bit for bit
            np.testing.assert_allclose(chunk, alone[b][k][0], rtol=0, atol=1e-4)
    assert not np.allclose(alone[0][0][0], alone[0][1][0])  # the second chunk drew new noise
    assert not torch.equal(alone[0][0][1], alone[1][0][1])  # each world seed its own stream
    policy.reset(seeds[0])
    policy.predict(observations[0])
    assert torch.equal(noises[-1][0], alone[0][0][1])  # and the same one when the episode runs again


def test_episodes_side_by_side_are_the_episodes_one_after_another(reproduced):
    """run_policy_episodes on 2 worlds for 3 seeds (a world starts the next seed when its episode ends),
    and on 3 worlds in 2 processes of their own: the results in seed order, each the same episode as
    run_policy_episode's."""
    folder = reproduced[0] / "actions" / "phaseplan" / "seed0"
    cfg = conveyor.WorldConfig(max_frames=24)
    worlds = sim.make_worlds(cfg, 2)  # one renderer for both
    policy = sim.TrainedPolicy(folder, cfg)
    seeds, ended = [11, 12, 13], []
    frames = [[] for _ in seeds]
    groups = [sim.LocalWorlds(worlds)]
    together = sim.run_policy_episodes(groups, policy, seeds, 4, frames, "arm", 4.0, lambda i, r: ended.append(i))
    alone = [sim.run_policy_episode(worlds[0], policy, s, 4, ensemble="arm", ensemble_tau=4.0) for s in seeds]
    groups = sim.world_groups(cfg, 3, processes=2)  # 2 worlds in one process, 1 in another
    try:
        assert [len(g) for g in groups] == [2, 1]
        elsewhere = sim.run_policy_episodes(groups, policy, seeds, 4, None, "arm", 4.0)
    finally:
        sim.close_groups(groups)
    assert sorted(ended) == [0, 1, 2] and [r["seed"] for r in together] == seeds
    for a, b, c, f in zip(together, alone, elsewhere, frames):
        assert (
            a["frames"] == b["frames"] == c["frames"] == len(f) == 24 and a["success"] == b["success"] == c["success"]
        )
        assert a["belt_speed"] == b["belt_speed"] == c["belt_speed"]


def test_the_command_line_runs_the_episodes_side_by_side_unless_num_envs_is_1(reproduced, tmp_path):
    runs = []
    for n in ([], ["--num-envs", "1"]):
        argv = _args(reproduced[0], "--episodes", "2", "--seed", "600", "--video", "none", *n)
        runs.append(sim.main(argv + ["--out", str(tmp_path / str(len(runs)))]))
    assert [out["num_envs"] for out in runs] == [2, 1]
    batched, sequential = (out["episodes"]["phaseplan"] for out in runs)
    assert [r["seed"] for r in batched] == [r["seed"] for r in sequential] == [600, 601]


def test_the_diagnosis_records_each_commitment_and_probes_the_encoder(reproduced, tmp_path):
    """diagnose.py on the tiny runs: per run the closed loop and its recoloured twin on the same seeds,
    each episode's commitment read from the world's trace, and the probes of E scored on held-out seeds."""
    import diagnose

    argv = ["--runs", str(reproduced[0].parent), "--preset", "tiny", "--policy", "phaseplan", "--policy-seed", "0"]
    argv += ["--episodes", "4", "--seed", "900", "--recolour", "blue", "--reword", "white"]
    report = diagnose.main([*argv, "--out", str(tmp_path / "d.json")])
    assert json.loads((tmp_path / "d.json").read_text()) == json.loads(json.dumps(report))
    run = report["runs"]["phaseplan/seed0"]
    assert [run[w]["episodes"] for w in ("world", "white_as_blue", "instruction_says_white")] == [4, 4, 4]
    assert sum(run["world"]["failures"].values()) == 4
    descents, failures = run["world"]["descent"], run["world"]["failures"]
    assert descents["all"]["n"] == sum(e["descent"] is not None for e in run["episodes"])
    assert all(descents[k]["n"] <= failures.get(k, 0) for k in diagnose.DESCENT_CLASSES)
    operator = report["pooled"]["expert"]  # the human operator model on the same worlds closes on the package
    assert operator["successes"] == 4 and operator["descent"]["success"]["window_before_closing"] == 1.0
    probe = report["probe"]
    assert probe["frames_train"] > 0 and probe["frames_test"] > 0 and probe["features"] > 0
    assert 0.5 <= probe["red_past_line_majority"] <= 1 and -1e9 < probe["red_belt_y_r2"] <= 1


def test_a_reworded_twin_changes_the_colour_word_alone():
    """diagnose.reworded: the task's instruction with another colour named, the world otherwise the same."""
    import diagnose

    cfg = conveyor.WorldConfig()
    twin = diagnose.reworded(cfg, "white")
    assert twin.instruction == conveyor.INSTRUCTION.replace("red", "white") != cfg.instruction
    assert replace(twin, instruction=cfg.instruction) == cfg


def test_the_colour_word_is_replaced_in_the_package_alone():
    import diagnose

    said = diagnose.with_colour(conveyor.INSTRUCTION, "white")
    assert said == conveyor.INSTRUCTION.replace("the red package", "the white package") and "blue basket" in said
    other_word = "put the green package by the red mark"
    assert diagnose.with_colour(other_word, "white") == "put the white package by the red mark"
    assert diagnose.with_colour("stay at the home position", "white") == "stay at the home position"


def test_the_word_readout_scores_every_colour_word_on_the_same_draws(reproduced, tmp_path):
    """diagnose.py --words on the tiny runs: naming the colour a window was recorded with is the recorded
    instruction itself, so its L_flow is the same number (the same tau and noise); another colour is another
    prefix, so some loss moves."""
    import diagnose

    argv = ["--runs", str(reproduced[0].parent), "--preset", "tiny", "--policy", "phaseplan", "--policy-seed", "0"]
    report = diagnose.main([*argv, "--words", "--out", str(tmp_path / "w.json")])
    assert json.loads((tmp_path / "w.json").read_text()) == json.loads(json.dumps(report))
    rows = list(report["base"].items())
    assert rows and all(row["episodes"] >= 1 for _, row in rows)
    for task, row in rows:
        named = [k for k in diagnose.WORD_COLOURS if f"the {k} package" in task]
        for k in named:
            assert row[k] == row["as_recorded"], task
    assert any(row[k] != row["as_recorded"] for _, row in rows for k in diagnose.WORD_COLOURS)
    run = report["runs"]["phaseplan/seed0"]
    assert run["red"] == run["as_recorded"] != run["yellow"]


def test_the_word_readout_reads_the_told_speed_as_training_validates(reproduced):
    """A run's L_flow under each colour word runs on windows with the boxes' belt speed (the estimator's
    would score another input than the one the validation loss trained on), and naming the recorded colour
    is still the recorded instruction."""
    import data
    import diagnose
    import trainer

    run = trainer.load_run(reproduced[0] / "actions" / "phaseplan" / "seed0")
    demos = data.load_demonstrations(reproduced[0] / "dataset")
    losses = diagnose.word_losses(run.model, demos, [0], run.normalizer, 2)
    assert losses["red"] == losses["as_recorded"] != losses["yellow"]
    ids = trainer.instruction_ids(run.model.cfg)
    windows = data.WindowDataset(demos, [0], run.normalizer, run.model.cfg.H, ids, full_only=True)
    told = trainer.flow_loss_on(run.model, trainer.Windows(windows, extra=("speed",)), 2, "cpu")
    assert (
        losses["as_recorded"]
        == round(told, 5)
        != round(trainer.flow_loss_on(run.model, trainer.Windows(windows), 2, "cpu"), 5)
    )


def test_the_word_readout_without_a_mixture_is_one_line_and_writes_nothing(reproduced, tmp_path):
    root = tmp_path / "runs" / "tiny"
    root.mkdir(parents=True)
    for entry in reproduced[0].iterdir():  # the tiny runs, less the pretraining mixture
        if entry.name != "mixture":
            (root / entry.name).symlink_to(entry)
    out = tmp_path / "w.json"
    argv = [sys.executable, "diagnose.py", "--runs", str(root.parent), "--preset", "tiny", "--words"]
    argv += ["--policy", "phaseplan", "--policy-seed", "0", "--out", str(out)]
    result = subprocess.run(argv, cwd=REPO, capture_output=True, text=True, timeout=120)
    assert result.returncode == 1 and "Traceback" not in result.stderr, result.stderr[-2000:]
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: no pretraining mixture in {root / 'mixture'}"), lines
    assert not out.exists()


def test_a_commitment_is_read_at_the_frame_the_arm_left_home():
    """diagnose.commitment on a hand-made trace: a distractor just past the line, the red one 0.2 m short."""
    import diagnose

    cfg = conveyor.WorldConfig()
    y = cfg.actionable_y
    packages = [np.array([[cfg.belt_x, y - 0.5], [cfg.belt_x, y + 0.2]])] * 3
    packages.append(np.array([[cfg.belt_x, y - 0.2], [cfg.belt_x, y + 0.05]]))  # frame 3
    trace = {"packages": packages, "tcp": [np.array([0.3, 0.0])] * 4, "plans": {3: 1}, "grasps": [(9, 1)]}
    outcome = {"start_frame": 3, "start_delay_s": None, "belt_speed": 0.1}
    c = diagnose.commitment(trace, outcome, cfg)
    assert c["red_to_line_s"] == pytest.approx(2.0) and c["first_grasp"] == "distractor"
    assert c["distractor_just_past_line"] and c["nearest_line"] == "distractor" and c["plan_at_start"] == "ACT"
    assert diagnose.commitment(trace, dict(outcome, start_frame=None), cfg) is None


@pytest.mark.parametrize(
    "flag, value, message",
    [
        ("--recolour", "purple", "error: --recolour must be comma-separated colours of"),
        ("--runs", "/nonexistent/runs", "error: no finished run in /nonexistent/runs/default/actions/phaseplan/seed0"),
    ],
)
def test_a_bad_diagnosis_flag_or_a_missing_run_is_one_line_and_writes_nothing(tmp_path, flag, value, message):
    out = tmp_path / "d.json"
    argv = [sys.executable, "diagnose.py", flag, value, "--out", str(out)]
    result = subprocess.run(argv, cwd=REPO, capture_output=True, text=True, timeout=120)
    assert result.returncode == 1 and "Traceback" not in result.stderr, result.stderr[-2000:]
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(message), lines
    assert not out.exists()


@pytest.mark.parametrize(
    "flag, value, message",
    [
        ("--recolour", "blue,white", "--recolour must be comma-separated colours of"),
        ("--reword", "white,red", "--reword must be comma-separated colours of"),
        ("--policy-seed", "0,x", "--policy-seed must be comma-separated integers, got '0,x'"),
        ("--episodes", "1", "--episodes must be >= 2"),
    ],
)
def test_every_diagnosis_flag_is_checked_before_anything_runs(flag, value, message):
    import diagnose
    import flags

    with pytest.raises(flags.FlagError, match=re.escape(message)):
        diagnose.main([flag, value, "--runs", "/nonexistent/runs"])


def test_the_diagnosis_hands_a_policy_with_history_its_earlier_views():
    """diagnose.py's PlanRecorder wraps the policy for the closed loop; PolicyEpisode reads `history` off the
    wrapper, so the wrapper carries the policy's, or a run with earlier views gets none."""
    import diagnose

    class Policy:
        name, H, metadata, history = "p", 16, {}, 2

    assert diagnose.PlanRecorder(Policy(), probe=False).history == 2


def test_the_descent_tells_a_hand_that_comes_straight_down_from_one_that_goes_with_the_package():
    """diagnose.descent on made-up traces (10 Hz, belt 0.1 m/s): the hand comes down 1 tolerance a frame
    from 5 tolerances high, the package 4 cm upstream of it at the start; straight down, the package is
    1 cm downstream when the hand reaches its height, inside the grasp window for the two frames before
    the closing; going with the package, the hand keeps it 4 cm upstream, never inside the window."""
    import diagnose

    cfg, v, n = conveyor.WorldConfig(), 0.1, 8
    for pace, along, window in ((0.0, 0.01, 2), (1.0, -0.04, 0)):
        y_red = -0.04 + v / cfg.control_hz * np.arange(n)  # (n,) the package along the belt
        y_hand = pace * v / cfg.control_hz * np.arange(n)  # (n,) the hand
        height = np.maximum(5.0 - np.arange(n), 0.5)  # (n,) tolerances above the package
        over = np.stack([np.full(n, 0.1), np.abs(y_red - y_hand) / conveyor.GRASP_TOL[1], height], 1)
        trace = {"over": list(over), "tcp": [np.array([0.0, y]) for y in y_hand]}
        trace["packages"] = [np.array([[0.0, y]]) for y in y_red]
        outcome = {"closings": [{"frame": n - 1}], "belt_speed": v}
        got = diagnose.descent(trace, outcome, cfg)
        assert got["along_at_height_m"] == pytest.approx(along, abs=1e-9), pace
        assert got["hand_pace"] == pytest.approx(pace, abs=1e-9) and got["descent_frames"] == 3
        assert got["window_frames"] == window, pace
    assert diagnose.descent(trace, {"closings": [], "belt_speed": v}, cfg) is None


def test_the_diagnosis_draws_the_flow_noise_of_the_training_seed_it_diagnoses(reproduced, monkeypatch):
    """diagnose.py's closed loop of training seed k runs simulate.py's episodes of that seed: the policy
    draws its noise stream from seed k (serve.noise_seed), not from seed 0's."""
    import diagnose

    seeds_drawn, policy_class = [], sim.TrainedPolicy

    def recording(*args, **kwargs):
        policy = policy_class(*args, **kwargs)
        seeds_drawn.append(policy.metadata["noise_seed"])
        return policy

    monkeypatch.setattr(diagnose.simulate, "TrainedPolicy", recording)
    folder = reproduced[0] / "actions" / "phaseplan" / "seed0"
    results, _ = diagnose.closed_loop(folder, conveyor.WorldConfig(), [900], 7)
    assert seeds_drawn == [7] and len(results) == 1
