"""diagnose_plan.py: the offline diagnostics on the tiny reproduction (every section runs and is
written), the expert conditioned on another plan (the oracle on its own true phases reproduces its
predictions exactly; another plan changes the actions), boundary shifts, plan categories, bad input."""

import json

import numpy as np
import pytest
import torch

import data
import diagnose_plan
import evaluate
import trainer


def test_diagnostics_run_on_the_tiny_reproduction(reproduced, tmp_path):
    root = reproduced[0]
    res = diagnose_plan.main(["--preset", "tiny", "--runs", str(root.parent), "--seeds", "1", "--shifts", "1,2"])
    saved = json.loads((root / "diagnose_plan.json").read_text())
    assert set(saved) >= {"probe", "overtrust", "split", "experts", "timing"}
    assert set(res["experts"]) == {
        "oracle:true", "oracle:shift1", "oracle:shift2", "oracle:planner_argmax", "oracle:planner_soft",
        "phaseplan:true", "original:own", "phaseplan:own", "oracle:own",
    }  # fmt: skip
    # the oracle's expert given its own plan through plan_p is the oracle as evaluate.py ran it, bit for bit
    assert res["oracle_true_matches_predictions"] == 0.0
    assert res["experts"]["oracle:true"]["joint_mae"] == res["experts"]["oracle:own"]["joint_mae"]
    n = sum(r["n"] for r in res["split"] if r["plan"] == "all")
    assert n == res["windows"] > 0
    for what in ("prefix", "expert"):
        assert 0.0 <= res["probe"][what]["accuracy"] <= 1.0
    assert res["timing"]["WAIT -> ACT"]["episodes"] > 0  # the training episodes' cues, found by replaying their seeds
    assert list(res["timing"]) == ["WAIT -> ACT", "ACT -> RELEASE", "RELEASE -> RETURN_HOME"]
    md = (root / "diagnose_plan.md").read_text()
    assert "linear probe of E's prefix tokens" in md and "every boundary moved ±2 steps" in md


def test_another_plan_changes_the_oracles_actions(reproduced):
    """plan_p reaches the expert: the oracle conditioned on a wrong plan samples other actions."""
    root = reproduced[0]
    cfg = diagnose_plan.parse_config(["--preset", "tiny", "--runs", str(root.parent)])
    d = trainer.setup_device("cpu")
    D, mcfg = evaluate.load_runs(cfg, d)
    ds = D.windows("val", mcfg, full_only=True)
    W, noises = evaluate.window_arrays(cfg, D, ds, mcfg), evaluate.noise_tensors(cfg, len(ds), mcfg)
    noises = {0: noises[0]}
    model = trainer.load_run(root / "actions" / "oracle" / "seed0", d.device).model
    K = len(data.PHASES)
    own = diagnose_plan.chunks_with_plan(model, ds, cfg, d.device, noises, D)
    true = diagnose_plan.chunks_with_plan(model, ds, cfg, d.device, noises, D, diagnose_plan.one_hot(W["phase"], K))
    wrong = diagnose_plan.one_hot((W["phase"] + 1) % K, K)
    other = diagnose_plan.chunks_with_plan(model, ds, cfg, d.device, noises, D, wrong)
    assert np.array_equal(own, true) and not np.allclose(own, other)


def test_shifted_phases_move_every_boundary():
    labels = [np.array([0] * 10 + [1] * 10 + [2] * 5)]  # boundaries at frames 10 and 20
    ep, frame, H = np.array([0, 0, 0]), np.array([5, 5, 15]), 8
    z = diagnose_plan.shifted_phases(labels, ep, frame, H, np.array([0, 2, -3]))
    assert z[0].tolist() == [0] * 5 + [1] * 3  # unshifted: frames 5..12
    assert z[1].tolist() == [0] * 7 + [1]  # boundary 2 steps later
    assert z[2].tolist() == [1] * 2 + [2] * 6  # frames 18..25, the boundary at 20 three steps earlier, held at the end


def test_the_timer_guesses_the_median_delay_still_possible():
    W, K = 0, 1  # a boundary from phase 0 to phase 1, timed from a reference event
    frames = {0: (10, 13), 1: (10, 15), 2: (20, 25)}  # episode -> (event frame, boundary frame); 0, 1 train
    labels = np.array([W] * 25 + [K] * 15)  # episode 2's phases by frame
    t = np.array([20, 23, 30])  # windows of episode 2: z_{t+1..t+8}; the last has no transition
    Wd = {"episode": np.array([2, 2, 2]), "frame": t, "phase": np.stack([labels[s + 1 : s + 9] for s in t])}
    z_hat = Wd["phase"].copy()
    z_hat[1] = W  # the planner misses the second window's transition
    r = diagnose_plan.timer_error(frames, {0, 1}, Wd, z_hat, (W, K))
    # delays 3 and 5; at t = 20 both are possible (guess 20 + 4), at t = 23 only 5 (guess 25)
    assert r["episodes"] == 2 and r["windows"] == 2 and r["floor_all"] == 0.5
    assert r["planner_type_accuracy"] == 0.5 and r["floor_matched"] == 1.0 and r["planner_matched"] == 0.0


def test_plan_categories():
    z = np.array([[0, 0, 1, 1], [0, 0, 1, 1], [0, 0, 1, 1], [2, 2, 2, 2]])
    z_hat = np.array([[0, 0, 1, 1], [0, 1, 1, 1], [0, 0, 0, 0], [2, 2, 2, 3]])
    assert diagnose_plan.plan_category(z, z_hat).tolist() == ["exact", "types", "wrong", "wrong"]


@pytest.mark.parametrize(
    "argv, error",
    [
        (["--shifts", "0"], "--shifts must be comma-separated steps >= 1"),
        (["--probe-l2", "x"], "--probe-l2 must be comma-separated numbers > 0"),
        (["--probe-iters", "0"], "--probe-iters must be >= 1"),
    ],
)
def test_bad_flags_are_one_line_errors(argv, error, tmp_path):
    with pytest.raises(SystemExit, match=error):
        diagnose_plan.main(["--preset", "tiny", "--runs", str(tmp_path), *argv])


def test_missing_runs_are_one_line_errors(tmp_path):
    with pytest.raises(SystemExit, match="nothing to evaluate"):
        diagnose_plan.main(["--preset", "tiny", "--runs", str(tmp_path)])
    assert not list(tmp_path.rglob("diagnose_plan.*"))


def test_the_plan_override_needs_the_cached_path():
    import phaseplan as pp

    model = pp.PhasePlanModel(pp.make_config("tiny", method="phaseplan"))
    with pytest.raises(AssertionError, match="cached path"):
        model.sample_actions({"state": torch.zeros(1, model.cfg.d_s)}, cached=False, plan_p=torch.zeros(1))
