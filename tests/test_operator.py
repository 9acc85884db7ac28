"""The demonstrations' operators (conveyor.HumanTeleoperator, conveyor.Teleoperator) and the
--operator flag that picks one (data.py, the stage scripts, evaluate.py, simulate.py)."""

import hashlib
import json
from types import SimpleNamespace

import numpy as np
import pytest

import conveyor
import data
import trainer


@pytest.fixture(scope="module")
def world():
    return conveyor.ConveyorWorld(conveyor.TASK.world_config(64))


@pytest.fixture(scope="module")
def human_episodes(world):
    return {s: conveyor.run_expert_episode(world, s, record=True) for s in (0, 1, 2)}


def test_scripted_operator_is_unchanged(world):
    """--operator scripted keeps the earlier operator: its episode of seed 0, byte for byte."""
    rec = conveyor.run_expert_episode(world, 0, record=True, operator="scripted")["record"]
    digest = hashlib.sha256(rec["action"].tobytes() + rec["phase"].tobytes()).hexdigest()[:16]
    assert digest == "7e4b9aba8a0ac9b5"


def test_human_operator_succeeds_and_its_phases_are_labelled(human_episodes):
    """Every human-operator episode succeeds; the label rules (boxes, hand, joints) agree with its log."""
    labels, log = {}, {}
    for seed, r in human_episodes.items():
        assert r["success"], f"seed {seed}: the human operator failed ({r})"
        labels[seed], status = data.construct_phase_labels(r["record"]["state"], r["record"]["boxes"])
        assert status == "ok", f"seed {seed}: {status}"
        log[seed] = r["record"]["phase"]
    agreement = data.label_agreement(labels, log)
    assert agreement["frame_agreement"] >= 0.98 and agreement["boundaries_within_tol"] == 1.0, agreement


def test_human_operator_varies_per_episode_and_holds_home_within_tolerance(world):
    ops = [conveyor.HumanTeleoperator(world, s) for s in range(30)]
    assert {op.style.name for op in ops} == {s.name for s in conveyor.STYLES}
    for name in ("speed", "hover", "lift_z", "carry_drop", "reaction", "release_frames", "return_frames"):
        assert len({round(float(getattr(op, name)), 6) for op in ops}) > 5, f"{name} does not vary"
    assert len({tuple(op.release_xy.round(6)) for op in ops}) == 30
    home = np.array([op.ik.fk(op.home_q)[0] for op in ops])  # (30, 3) where each episode's return ends
    off = np.linalg.norm(home - conveyor.HOME_TCP, axis=1)
    assert off.max() < conveyor.HOME_TOL and np.ptp(off) > 0.01  # held within the tolerance, not exactly


def test_human_operator_stops_mid_motion(world, human_episodes):
    """Somewhere in the moving phases the hand stops (the same command on consecutive frames),
    which the scripted operator never does."""

    def stops(rec):  # repeated commands while moving: before the last change, outside WAIT and RELEASE
        a, ph = rec["action"][:, :7], rec["phase"]
        same = np.all(a[1:] == a[:-1], axis=1) & (ph[1:] != data.WAIT) & (ph[1:] != data.RELEASE)
        return int(same[: np.flatnonzero(~same).max()].sum())  # the rest at home after the return is no stop

    runs = [conveyor.run_expert_episode(world, s, record=True)["record"] for s in range(3, 9)]
    assert sum(stops(r) for r in runs) + sum(stops(r["record"]) for r in human_episodes.values()) > 0
    assert stops(conveyor.run_expert_episode(world, 3, record=True, operator="scripted")["record"]) == 0


def test_unknown_operator_is_refused_before_anything_is_written(world, tmp_path):
    with pytest.raises(ValueError, match="operator must be one of"):
        conveyor.make_operator(world, 0, operator="robot")
    root = tmp_path / "dataset"
    with pytest.raises(data.DatasetError, match="operator must be one of"):
        data.generate_dataset(root, data.DataConfig(episodes=1, operator="robot"), progress=False)
    assert not root.exists()


def test_operator_picks_the_folders_and_a_mismatched_dataset_is_refused(tmp_path):
    places = dict(runs=str(tmp_path), preset="tiny", data="", base_data="mixture", holdout=False, train_episodes=0)
    human = SimpleNamespace(**places, operator="human")
    scripted = SimpleNamespace(**{**vars(human), "operator": "scripted"})
    assert trainer.task_dataset(human) == tmp_path / "tiny" / "dataset"
    assert trainer.task_dataset(scripted) == tmp_path / "tiny-scripted" / "dataset"
    assert trainer.base_folder(scripted) == tmp_path / "tiny-scripted" / "base"
    assert trainer.mixture_dataset(scripted) == tmp_path / "tiny-scripted" / "mixture"
    task_base = SimpleNamespace(**{**vars(scripted), "base_data": "task"})
    assert trainer.run_root(task_base) == tmp_path / "tiny-scripted-taskbase"
    root = trainer.task_dataset(human)
    (root / "annotations").mkdir(parents=True)
    (root / data.EPISODES_FILE).write_text(json.dumps({"episode_index": 0, "operator": "scripted"}) + "\n")
    with pytest.raises(trainer.StageError, match="recorded by the scripted operator, but --operator is human"):
        trainer.check_operator(human, root)
    trainer.check_operator(SimpleNamespace(**{**vars(human), "operator": "scripted"}), root)  # agrees: no error


def test_trajectory_spread_is_the_std_across_episodes_at_equal_phase_progress():
    """Two episodes whose ACT differs by a constant 0.2 rad on every joint: spread 0.1 (the std
    of two values 0.2 apart); identical WAIT segments of different lengths: spread 0."""
    eps, labels = [], []
    for n_wait, shift in [(5, 0.0), (9, 0.2)]:
        n_act = 11
        q = np.concatenate([np.zeros((n_wait, 7)), np.linspace(0, 1, n_act)[:, None] + shift + np.zeros((n_act, 7))])
        state = np.concatenate([q, np.zeros((len(q), 1))], 1).astype(np.float32)
        eps.append(SimpleNamespace(state=state))
        labels.append(np.r_[np.full(n_wait, data.WAIT), np.full(n_act, data.ACT)])
    spread = data.trajectory_spread(SimpleNamespace(data=SimpleNamespace(episodes=eps), labels=labels))
    assert spread["WAIT"] == pytest.approx(0.0, abs=1e-7)
    assert spread["ACT"] == pytest.approx(0.1, abs=1e-6)
    assert np.isnan(spread["RELEASE"])


def test_a_planner_on_the_scripted_data_pretrains_its_base_on_the_scripted_mixture(tmp_path):
    """train_planner.py --operator scripted with no base yet: the base it pretrains first belongs to
    <runs>/tiny-scripted and learns from the scripted operator's mixture (found: that pretraining
    forgot --operator and went to the human operator's folders)."""
    import train_planner

    train_planner.main(["--preset", "tiny", "--runs", str(tmp_path), "--device", "cpu", "--operator", "scripted"])
    root = tmp_path / "tiny-scripted"
    assert trainer.is_finished(root / "base") and trainer.is_finished(root / "planner")
    assert data.dataset_operator(root / "mixture") == "scripted" and not (tmp_path / "tiny").exists()
