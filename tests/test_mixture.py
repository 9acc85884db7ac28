"""The pretraining mixture (conveyor.MIXTURE, data.generate_dataset(mixture=True)) and the two
base regimes: the mixture never performs the evaluated task, the base learns from it by default,
--base-data task keeps the task-fitted base, --holdout validates on held-out training episodes."""

import json

import numpy as np
import pyarrow.parquet as pq
import pytest

import conveyor
import data
import pretrain
import train_actions
import train_planner
import trainer
from conftest import with_mixture
from flags import FlagError
from trainer import StageError


def red_into_basket_frames(task: conveyor.Task, seed: int) -> tuple[int, bool]:
    """Run the operator on `task` and count, in the world itself, the frames at which a red
    package rests in the basket; also whether the operator reached the task's goal."""
    world = conveyor.ConveyorWorld(task.world_config(), render=False)
    world.reset(seed)
    op = conveyor.Teleoperator(world, seed, goal=task.goal)
    reds = [k for k in range(world.n_packages) if world.cfg.colors[k] == "red"]
    frames = 0
    while not op.done and world.frame < world.cfg.max_frames:
        world.step(op.act()[0])
        frames += any(world.in_basket(k) for k in reds)
    return frames, conveyor.goal_done(world, task.goal)


def test_no_mixture_task_puts_a_red_package_into_the_basket():
    # the same check on the evaluated task itself must fire: it is able to fail
    frames, done = red_into_basket_frames(conveyor.TASK, seed=0)
    assert done and frames > 0
    instructions = set()
    for task, _, seed in data.mixture_plan(data.PRESETS["tiny"]):
        frames, done = red_into_basket_frames(task, seed)
        assert done, f"the operator failed {task.name}"
        assert frames == 0, f"{task.name} put a red package into the basket"
        assert not conveyor.performs_the_task(task) and task.instruction != conveyor.INSTRUCTION
        instructions.add(task.instruction)
    assert len(instructions) == len(conveyor.MIXTURE)  # every task has its own instruction


def test_the_evaluated_task_is_the_default_world_and_instruction():
    assert conveyor.TASK.world_config() == conveyor.WorldConfig()
    assert conveyor.performs_the_task(conveyor.TASK)
    assert conveyor.performs_the_task(conveyor.Task("red_stopped", "red", "basket", belt_speed=(0.0, 0.0)))


def test_mixture_dataset_lists_its_tasks_and_never_the_evaluated_instruction(mixture):
    names = set(pq.read_table(mixture / "meta" / "tasks.parquet").column("__index_level_0__").to_pylist())
    assert names == {t.instruction for t in conveyor.MIXTURE} and conveyor.INSTRUCTION not in names
    meta = [json.loads(ln) for ln in (mixture / data.EPISODES_FILE).read_text().splitlines()]
    plan = data.mixture_plan(data.PRESETS["tiny"])
    assert [m["task"] for m in meta] == [t.name for t, n, _ in plan for _ in range(n)]
    assert all(m["red_in_basket_frames"] == 0 for m in meta)
    demos = data.load_unlabelled(mixture)
    assert {ep.task for ep in demos.episodes} == names and all((lab == -1).all() for lab in demos.labels)
    assert all(np.array_equal(a, ep.action) for a, ep in zip(demos.actions, demos.episodes))  # not preprocessed


def test_mixture_shares_are_kept():
    plan = data.mixture_plan(data.DataConfig(mixture_episodes=165))
    counts = {t.name: n for t, n, _ in plan}
    assert counts["green_to_basket"] == 2 * counts["hover_red"] and sum(counts.values()) == 165
    assert len({s for _, _, s in plan}) == len(plan)


def flags(runs, *extra):
    return ["--preset", "tiny", "--runs", str(runs), "--device", "cpu", *extra]


def test_base_regimes(tmp_path, dataset, mixture):
    runs = with_mixture(tmp_path, mixture)
    (runs / "tiny" / "dataset").symlink_to(dataset)
    mixture = pretrain.main(flags(runs))  # the default: the mixture
    config = json.loads((runs / "tiny" / "base" / "config.json").read_text())
    assert mixture["data"] == "mixture" and mixture["tasks"] == len(conveyor.MIXTURE)
    assert config["dataset"]["root"] == str(runs / "tiny" / "mixture")
    assert not (runs / "tiny" / "split.json").exists()  # the task's data is not read
    task = pretrain.main(flags(runs, "--base-data", "task"))
    config = json.loads((runs / "tiny-taskbase" / "base" / "config.json").read_text())
    assert task["data"] == "task" and task["tasks"] == 1 and config["dataset"]["root"] == str(runs / "tiny" / "dataset")
    # stage 1 starts from its regime's base, and records which
    train_planner.main(flags(runs, "--base-data", "task"))
    planner = json.loads((runs / "tiny-taskbase" / "planner" / "config.json").read_text())
    assert planner["base"] == str(runs / "tiny-taskbase" / "base")


def test_holdout_split_never_touches_the_reported_validation_episodes():
    dcfg = data.PRESETS["default"]
    full, held = trainer.split_of(100, dcfg), trainer.split_of(100, dcfg, holdout=True)
    assert sorted(held["train"] + held["val"]) == sorted(full["train"])
    assert len(held["val"]) == len(full["val"]) and held["unused_val"] == full["val"]
    with pytest.raises(StageError, match="--holdout needs more than"):
        trainer.split_of(2, dcfg, holdout=True)


def test_aux_weight_is_the_methods_knob(tmp_path):
    with pytest.raises(StageError, match="has no auxiliary loss"):
        train_actions.main(flags(tmp_path, "--method", "original", "--aux-weight", "0.3"))
    for bad in (("--aux-weight", "-1"), ("--aux-weight", "nan"), ("--name", "../x"), ("--name", "..")):
        with pytest.raises(FlagError, match=bad[0]):
            train_actions.main(flags(tmp_path, "--method", "histogram", *bad))
    assert not any(tmp_path.iterdir())  # refused before anything was written
