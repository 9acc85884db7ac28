"""The conveyor world and the scripted teleoperator (simulate.py)."""

import json
import subprocess
import sys
from pathlib import Path

import mujoco
import numpy as np
import pytest

import conveyor
import simulate as sim

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def world():
    return conveyor.ConveyorWorld(conveyor.WorldConfig())


def test_world_renders_two_different_non_blank_views(world):
    obs = world.reset(0)
    for key in ("head", "wrist"):
        img = obs[key]
        assert img.shape == (64, 64, 3) and img.dtype == np.uint8
        assert img.std() > 10, f"{key} view looks blank"
    assert np.abs(obs["head"].astype(int) - obs["wrist"].astype(int)).mean() > 10
    assert obs["state"].shape == (8,) and obs["instruction"] == conveyor.INSTRUCTION


def test_image_size_is_configurable():
    w = conveyor.ConveyorWorld(conveyor.WorldConfig(image_size=32))
    assert w.reset(0)["head"].shape == (32, 32, 3)


def test_worlds_sharing_one_renderer_draw_what_each_would_draw_with_its_own():
    """simulate.make_worlds: one GL context for many worlds; a world holding another package (a weld in its
    own model) in another episode renders the same pixels as a world of its own renderer."""
    cfg = conveyor.WorldConfig()
    first, second = sim.make_worlds(cfg, 2)
    own = conveyor.ConveyorWorld(cfg)
    assert second.renderer is first.renderer and own.renderer is not first.renderer
    first.reset(3)
    a, b = second.reset(4), own.reset(4)
    for _ in range(5):
        first.step(np.r_[conveyor.HOME_Q, 1.0])
        a, b = second.step(np.r_[conveyor.HOME_Q + 0.2, 0.0]), own.step(np.r_[conveyor.HOME_Q + 0.2, 0.0])
    assert np.array_equal(a["head"], b["head"]) and np.array_equal(a["wrist"], b["wrist"])
    assert not np.array_equal(a["head"], first.observe()["head"])  # the scenes differ
    with pytest.raises(conveyor.SimulationError, match="same WorldConfig"):
        conveyor.ConveyorWorld(conveyor.WorldConfig(image_size=32), share_renderer=first)


def test_the_worlds_get_a_process_per_core_unless_there_is_one_core_or_one_world(monkeypatch):
    monkeypatch.setattr(sim.os, "sched_getaffinity", lambda pid: {0, 1}, raising=False)
    assert [sim.world_processes(n) for n in (1, 2, 50)] == [0, 2, 2]
    assert sim.world_processes(50, 0) == 0 and sim.world_processes(3, 8) == 3
    monkeypatch.setattr(sim.os, "sched_getaffinity", lambda pid: {0}, raising=False)
    assert sim.world_processes(50) == 0


def _segmentation_boxes(world):
    """Pixel boxes of each package from MuJoCo's segmentation render of the head camera."""
    m = world.model
    r = mujoco.Renderer(m, world.cfg.image_size, world.cfg.image_size)
    r.enable_segmentation_rendering()
    r.update_scene(world.data, camera="head")
    seg = r.render()[..., 0]  # (S, S) geom id per pixel, -1 for background
    r.close()
    out = {}
    for k in range(world.n_packages):
        ys, xs = np.nonzero(seg == m.geom(f"package{k}").id)
        if len(xs) >= 4:
            out[f"package{k}"] = (xs.min(), ys.min(), xs.max() + 1, ys.max() + 1)
    return out


def test_boxes_of_visible_packages_lie_on_their_pixels(world):
    checked = 0
    for seed in range(3):
        world.reset(seed)
        for _ in range(15):  # let the packages travel into different parts of the image
            world.step(np.append(conveyor.HOME_Q, 0.0))
        boxes = {b["id"]: b for b in world.boxes()}
        for oid, (x1, y1, x2, y2) in _segmentation_boxes(world).items():
            box = boxes[oid]
            assert box["visible"], f"{oid} has pixels but is marked invisible"
            bx1, by1, bx2, by2 = box["bbox"]
            # every pixel of the package lies inside its box (1 px slack for rasterisation) ...
            assert bx1 - 1 <= x1 and by1 - 1 <= y1 and x2 <= bx2 + 1 and y2 <= by2 + 1, (oid, box, (x1, y1, x2, y2))
            # ... and the box is not much larger than the pixels (an 8-corner hull of a box).
            assert (bx2 - bx1) * (by2 - by1) <= 3.0 * (x2 - x1) * (y2 - y1) + 8
            checked += 1
    assert checked >= 3
    labels = {b["label"] for b in world.boxes()}
    assert {"basket", "arm", "gripper", "target_package"} <= labels


def test_package_off_screen_is_invisible(world):
    world.reset(0)
    k = world.n_packages
    world.data.qpos[world.pkg_qpos[0] : world.pkg_qpos[0] + 3] = (0.55, -2.0, 0.085)
    mujoco.mj_forward(world.model, world.data)
    box = next(b for b in world.boxes() if b["id"] == "package0")
    assert k >= 2 and not box["visible"] and box["bbox"] is None


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_teleoperator_completes_the_cycle(seed):
    w = conveyor.ConveyorWorld(render=False)
    r = conveyor.run_expert_episode(w, seed, record=False)
    assert r["success"] and r["wrong_picks"] == 0 and r["drops"] == 0
    assert 80 <= r["frames"] <= 200


def test_teleoperator_phases_follow_the_cycle(world):
    r = conveyor.run_expert_episode(world, 4, record=True)
    phases = r["record"]["phase"]
    runs = [int(p) for i, p in enumerate(phases) if i == 0 or p != phases[i - 1]]
    assert runs == [0, 1, 2, 3], runs  # WAIT -> ACT -> RELEASE -> RETURN_HOME, once
    act = r["record"]["action"]
    assert act.shape == (len(phases), 8)
    assert set(np.unique(act[:, 7])) <= {0.0, 1.0}
    wait = act[phases == 0, :7]
    assert wait.std(0).max() > 1e-3, "the operator should jitter while waiting"


def test_same_seed_is_bit_identical_and_seeds_differ(world):
    a = conveyor.run_expert_episode(world, 11, record=True)["record"]
    b = conveyor.run_expert_episode(world, 11, record=True)["record"]
    c = conveyor.run_expert_episode(world, 12, record=True)["record"]
    for key in ("state", "action", "head", "wrist", "phase"):
        assert np.array_equal(a[key], b[key]), key
    assert a["boxes"] == b["boxes"]
    assert len(a["action"]) != len(c["action"]) or not np.array_equal(a["head"], c["head"])


@pytest.mark.parametrize("bad", [np.zeros(7), np.zeros(9), np.full(8, np.nan), np.append(np.zeros(7), np.inf)])
def test_bad_action_raises_without_touching_the_simulation(world, bad):
    world.reset(0)
    before = (world.data.qpos.copy(), world.data.time, world.frame)
    with pytest.raises(conveyor.SimulationError, match="action"):
        world.step(bad)
    assert np.array_equal(world.data.qpos, before[0]) and world.data.time == before[1] and world.frame == before[2]


def test_cli_writes_summary_and_video(tmp_path):
    import av

    video = tmp_path / "demo.mp4"
    out = sim.main(
        ["--policy", "expert", "--episodes", "1", "--seed", "3", "--out", str(tmp_path), "--video", str(video)]
    )
    data = json.loads((tmp_path / "summary.json").read_text())
    assert data["summary"]["expert"] == out["summary"]["expert"] and data["summary"]["expert"]["episodes"] == 1
    frames = data["episodes"]["expert"][0]["frames"]
    with av.open(str(video)) as c:
        n = sum(1 for _ in c.decode(video=0))
    assert n == frames


def test_cli_without_a_trained_policy_says_what_to_run(tmp_path):
    with pytest.raises(conveyor.SimulationError, match="train_planner.py"):
        sim.main(["--runs", str(tmp_path), "--episodes", "1"])


@pytest.mark.parametrize("flag", ["--seed", "--policy-seed"])
def test_a_negative_world_or_noise_seed_is_refused_with_one_line_before_anything_is_written(tmp_path, flag):
    out = tmp_path / "sim"
    argv = ["simulate.py", "--policy", "expert", "--episodes", "1", flag, "-5", "--video", "none", "--out", str(out)]
    result = subprocess.run([sys.executable, *argv], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert result.returncode == 1 and "Traceback" not in result.stderr, result.stderr[-2000:]
    assert result.stderr.strip().splitlines()[-1] == f"error: {flag} must be >= 0, got -5"
    assert not out.exists()


@pytest.mark.parametrize("value", ["0", "-3"])
def test_num_envs_below_1_is_refused_with_one_line_before_anything_is_written(tmp_path, value):
    out = tmp_path / "sim"
    argv = ["simulate.py", "--policy", "expert", "--episodes", "1", "--num-envs", value, "--out", str(out)]
    result = subprocess.run([sys.executable, *argv], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert result.returncode == 1 and "Traceback" not in result.stderr, result.stderr[-2000:]
    assert result.stderr.strip().splitlines()[-1] == f"error: --num-envs must be >= 1, got {value}"
    assert not out.exists()


def test_the_expert_runs_one_world_and_the_default_num_envs_is_bounded(tmp_path):
    out = sim.main(["--policy", "expert", "--episodes", "2", "--seed", "5", "--video", "none", "--out", str(tmp_path)])
    assert out["num_envs"] == 1 and [r["seed"] for r in out["episodes"]["expert"]] == [5, 6]
    assert sim.parse_config([]).num_envs is None and sim.MAX_ENVS >= 1
    with pytest.raises(conveyor.SimulationError, match="--world-processes must be >= 0, got -1"):
        sim.parse_config(["--world-processes", "-1"])


class _ReplayPolicy:
    """Plays back a recorded action sequence in chunks of H (the world is deterministic, so the
    teleoperator's own actions must solve the episode again)."""

    def __init__(self, actions, H=16, nan_at=None):
        self.actions, self.H, self.nan_at, self.t = actions, H, nan_at, 0

    def reset(self, episode=None):
        self.t = 0

    def predict(self, obs):
        rows = np.minimum(np.arange(self.t, self.t + self.H), len(self.actions) - 1)
        chunk = self.actions[rows].copy()
        if self.nan_at is not None and self.t >= self.nan_at:
            chunk[0, 0] = np.nan
        self.t += self.H
        return chunk, np.zeros(self.H, int)


def test_closed_loop_executes_chunks_and_nan_is_a_failure_not_a_crash(world):
    rec = conveyor.run_expert_episode(world, 6, record=True)["record"]["action"]
    r = sim.run_policy_episode(world, _ReplayPolicy(rec), 6)
    assert r["success"] and r["error"] is None and r["frames"] % 16 == 0
    bad = sim.run_policy_episode(world, _ReplayPolicy(rec, nan_at=32), 6)
    assert not bad["success"] and "frame 32" in bad["error"] and bad["frames"] == 32


def test_closed_loop_replans_every_execute_steps_by_default():
    """The command line's closed loop asks the policy again after EXECUTE_STEPS actions, a chunk
    shorter than that is executed whole, and --execute-steps wins."""
    assert 1 <= sim.EXECUTE_STEPS < 16
    assert sim.closed_loop_horizon(None, _ReplayPolicy(None, H=16)) == sim.EXECUTE_STEPS
    assert sim.closed_loop_horizon(None, _ReplayPolicy(None, H=2)) == min(2, sim.EXECUTE_STEPS)
    assert sim.closed_loop_horizon(16, _ReplayPolicy(None, H=16)) == 16


def test_replay_mode_tracks_a_demonstration(world):
    r = conveyor.run_expert_episode(world, 7, record=True)
    rec = r["record"]
    out = sim.run_replay_episode(world, _ReplayPolicy(rec["action"]), 7, rec["head"], rec["wrist"], rec["state"])
    # the recorded actions, executed on the simulated robot, reproduce the recorded states
    assert out["error"] is None and out["frames"] == len(rec["state"])
    assert out["tracking_mae_rad"] < 1e-6 and out["plan"][:3] == [0, 0, 0]
    late = sim.run_replay_episode(
        world, _ReplayPolicy(np.roll(rec["action"], 8, axis=0)), 7, rec["head"], rec["wrist"], rec["state"]
    )
    assert late["tracking_mae_rad"] > 1e-3  # a different action sequence is measured as such


class Hold:
    """A policy that holds the home pose, hand open or closed."""

    def __init__(self, hand):
        self.hand = hand

    def predict(self, obs):
        return np.tile(np.append(conveyor.HOME_Q, self.hand), (16, 1)), None


def test_success_is_the_package_in_the_basket_and_the_arm_home(world):
    """One rule (ConveyorWorld.task_done): stopping the teleoperator right after the release leaves
    the package in the basket but the arm over it, which is not a success."""
    world.reset(3)
    op = conveyor.Teleoperator(world, 3)
    while True:
        action, phase = op.act()
        world.step(action)
        if phase == "RETURN_HOME" and world.in_basket(0):
            break
    out = world.outcome()
    assert not out["success"] and out["failure"] == "in basket, arm not home"
    while not op.done:
        world.step(op.act()[0])
    out = world.outcome()
    assert out["success"] and out["failure"] == "success"
    (closing,) = out["closings"]  # one closing, on the package
    assert all(abs(v) < 0.03 for v in closing["offset_m"][:2])


def test_failures_are_diagnosed(world):
    world.cfg.max_frames, saved = 40, world.cfg.max_frames
    try:
        never = sim.run_policy_episode(world, Hold(0.0), seed=5)
        closed = sim.run_policy_episode(world, Hold(1.0), seed=5)
    finally:
        world.cfg.max_frames = saved
    assert never["failure"] == "never closed the hand" and not never["closings"]
    assert closed["failure"].startswith("missed: ") and closed["closings"][0]["frame"] == 0
    dx, dy, dz = closed["closings"][0]["offset_m"]  # the package is far from the home pose
    assert np.linalg.norm([dx, dy, dz]) > 0.1
    summary = sim.summarize([never, closed])
    assert summary["failures"] == {"never closed the hand": 1, closed["failure"]: 1} and summary["success_rate"] == 0


def test_belt_speed_breakdown_counts_each_episode_in_its_part_of_the_range():
    runs = [
        {"belt_speed": 0.05, "success": False, "failure": "missed: closed too early"},  # the range's ends count
        {"belt_speed": 0.062, "success": False, "failure": "missed: closed too early"},
        {"belt_speed": 0.07, "success": True, "failure": "success"},
        {"belt_speed": 0.071, "success": False, "failure": "wrong package"},
        {"belt_speed": 0.09, "success": False, "failure": "missed: closed too late"},
    ]
    rows = sim.by_belt_speed(runs, speeds=(0.05, 0.09))
    assert [r["belt_speed_m_s"][0] for r in rows] == [0.05, 0.0633, 0.0767] and rows[-1]["belt_speed_m_s"][1] == 0.09
    assert [(r["episodes"], r["successes"], r["closed_too_early"], r["closed_too_late"]) for r in rows] == [
        (2, 0, 2, 0),
        (2, 1, 0, 0),
        (1, 0, 0, 1),
    ]


def test_offset_along_the_belt_per_belt_speed_is_the_slope_of_the_attempts_at_the_red_package():
    def closed(v, along):  # a first closing with the red package `along` m downstream of the hand
        return {"belt_speed": v, "success": False, "closings": [{"hand_offset_m": [along, 0.01, 0.0]}]}

    speeds = np.linspace(0.05, 0.09, 9)
    runs = [closed(v, 0.005 + 1.5 * (v - 0.07)) for v in speeds]  # a hand that moves as for 0.07 m/s
    never = {"belt_speed": 0.06, "success": False, "closings": []}
    runs += [closed(0.09, 0.3), closed(0.05, -0.2), never]  # two chases far from the package, a hand never closed
    assert sim.along_per_speed(runs) == pytest.approx(1.5)
    assert [sim.offset_along(r) for r in runs[-3:]] == [None, None, None]
    rows = sim.by_belt_speed(runs, speeds=(0.05, 0.09))
    assert rows[0]["mean_offset_along_m"] == pytest.approx(0.005 + 1.5 * (np.mean(speeds[:3]) - 0.07))
    assert sim.along_per_speed(runs[:2]) is None  # too few to fit


def test_start_delay_counts_from_the_red_packages_cue_to_the_arm_leaving_home(world):
    ep = world.sample_episode(3)
    cue = int(np.ceil((world.cfg.actionable_y - ep.package_start[0, 1]) * world.cfg.control_hz / ep.belt_speed))

    class Home:  # never leaves home
        def predict(self, obs):
            return np.tile(np.append(conveyor.HOME_Q, 0.0), (16, 1)), None

    still = sim.run_policy_episode(world, Home(), 3, execute_steps=4)
    assert abs(still["cue_frame"] - cue) <= 1 and still["start_frame"] is None and still["start_delay_s"] is None
    experts = [conveyor.run_expert_episode(world, s) for s in range(3, 7)]
    assert all(0 <= r["start_delay_s"] <= sim.LATE_START_S for r in experts)  # the operator starts in time
    r = experts[0]
    assert r["start_delay_s"] == (r["start_frame"] - r["cue_frame"]) / world.cfg.control_hz
    assert abs(r["cue_frame"] - cue) <= 1
    s = sim.summarize([still, *experts])
    assert s["late_starts"] == 1 and s["median_start_delay_s"] == np.median([e["start_delay_s"] for e in experts])


class Stamped:
    """Chunk j (the j-th call) offsets joint 1 from home by `unit` j and sets the (open) hand
    command to 0.001 j, on every row."""

    def __init__(self, unit=0.001):
        self.calls, self.unit = 0, unit

    def predict(self, obs):
        chunk = np.tile(np.append(conveyor.HOME_Q, 0.0), (16, 1))
        chunk[:, 0] += self.unit * self.calls
        chunk[:, 7] = 0.001 * self.calls
        self.calls += 1
        return chunk, None


@pytest.mark.parametrize("ensemble, tau", [(e, None) for e in sim.ENSEMBLES] + [("arm", 2.0)])
def test_temporal_ensembling_executes_the_mean_of_every_chunks_joint_targets_for_the_frame(world, ensemble, tau):
    sent, step = [], world.step
    world.step = lambda a: (sent.append(np.array(a)), step(a))[1]
    try:
        world.cfg.max_frames, saved = 30, world.cfg.max_frames
        sim.run_policy_episode(world, Stamped(), seed=1, execute_steps=4, ensemble=ensemble, ensemble_tau=tau)
    finally:
        world.cfg.max_frames = saved
        del world.step
    got = np.array([a[0] - conveyor.HOME_Q[0] for a in sent]) / 0.001
    hand = np.array([a[7] for a in sent]) / 0.001
    for f, (g, c) in enumerate(zip(got, hand)):
        covering = [j for j in range(f // 4 + 1) if 4 * j <= f < 4 * j + 16]  # chunk j is predicted at frame 4 j
        w = [1.0 if tau is None else np.exp(-(f - 4 * j) / tau) for j in covering]  # older chunks weigh less
        mean = np.average(covering, weights=w)
        assert g == pytest.approx(mean if ensemble == "arm" else f // 4), f
        assert c == pytest.approx(f // 4), f  # the hand command: always the newest chunk's
    with pytest.raises(conveyor.SimulationError, match="ensemble must be one of"):
        sim.run_policy_episode(world, Stamped(), seed=1, ensemble="mean")


def test_a_bad_tau_or_execute_steps_is_refused_before_anything_runs(tmp_path):
    for tau in ("0", "-1", "nan"):
        with pytest.raises(conveyor.SimulationError, match="--ensemble-tau must be"):
            sim.main(["--ensemble", "arm", "--ensemble-tau", tau, "--out", str(tmp_path)])
    with pytest.raises(SystemExit) as refused:  # argparse: "argument --execute-steps: invalid int value"
        sim.main(["--policy", "expert", "--execute-steps", "2.5", "--out", str(tmp_path)])
    assert refused.value.code == 2
    assert not any(tmp_path.iterdir())


def test_the_closed_loop_ensembles_the_joint_targets_by_default_and_inf_means_equal_weights(tmp_path):
    """The command line's closed loop runs ENSEMBLE / ENSEMBLE_TAU unless told otherwise; --ensemble-tau
    inf is the plain mean (run_policy_episode's None)."""
    flags = ["--policy", "expert", "--episodes", "1", "--video", "none"]
    out = sim.main(flags + ["--out", str(tmp_path / "a")])
    assert (out["ensemble"], out["ensemble_tau"]) == ("arm", 2.0) == (sim.ENSEMBLE, sim.ENSEMBLE_TAU)
    out = sim.main(flags + ["--ensemble-tau", "inf", "--out", str(tmp_path / "b")])
    assert (out["ensemble"], out["ensemble_tau"]) == ("arm", None)
    assert sim.main(flags + ["--ensemble", "none", "--out", str(tmp_path / "c")])["ensemble"] == "none"


class Recording(Hold):
    """Hold, keeping each observation it is asked about; with `history`, as a policy that reads an earlier view."""

    def __init__(self, history):
        super().__init__(0.0)
        self.history, self.seen = history, []

    def predict(self, obs):
        self.seen.append(obs)
        return super().predict(obs)


def test_a_policy_with_history_sees_the_head_view_k_frames_earlier(world):
    """PolicyEpisode keeps every frame's head view: the observation at frame t carries that of frame t - k
    (frame 0's before frame k), for a policy whose `history` is k; none for the others."""
    saved = world.cfg.max_frames
    world.cfg.max_frames = 12
    try:
        frames, plain = [], Recording(0)
        sim.run_policy_episode(world, plain, seed=2, execute_steps=1, frames=frames)
        policy = Recording(3)
        sim.run_policy_episode(world, policy, seed=2, execute_steps=1)
    finally:
        world.cfg.max_frames = saved
    assert "head_past" not in plain.seen[0] and len(policy.seen) == len(frames) == 12
    for t, obs in enumerate(policy.seen):
        assert np.array_equal(obs["head_past"], frames[max(t - 3, 0)]["head"]) and "wrist_past" not in obs
        for view in ("head", "wrist"):
            assert np.array_equal(obs[view], frames[t][view])


def test_replay_gives_a_policy_with_history_the_recordings_head_view_k_frames_earlier(world):
    """Replay (Sec. 4.2) feeds the recorded images: the past head view is the recording's of frame t - k."""
    T, S = 9, world.cfg.image_size
    head = np.arange(T, dtype=np.uint8)[:, None, None, None] * np.ones((T, S, S, 3), np.uint8)
    wrist = head + 100
    policy = Recording(2)
    sim.run_replay_episode(world, policy, 3, head, wrist, np.zeros((T, 8), np.float32), execute_steps=1)
    assert len(policy.seen) == T
    for t, obs in enumerate(policy.seen):
        assert obs["head"][0, 0, 0] == t and obs["head_past"][0, 0, 0] == max(t - 2, 0)
        assert obs["wrist"][0, 0, 0] == t + 100 and "wrist_past" not in obs
