"""Bad input and interrupted work, as a careful user and a test engineer would try them on the tiny
preset: every flag and file is checked before anything is written or deleted, a run folder is
fingerprinted by what it was made from, one process per run folder, and every error a user can
cause is one line naming the file and the field."""

import fcntl
import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

import data
import lerobot_io
import pretrain
import simulate
import train_actions
import train_planner
import trainer
from conftest import with_mixture
from conveyor import SimulationError
from flags import FlagError
from trainer import StageError

REPO = Path(__file__).resolve().parents[1]


def flags(runs, dataset, *extra):
    return ["--preset", "tiny", "--runs", str(runs), "--data", str(dataset), "--device", "cpu", *extra]


def run(cmd, timeout=120):
    """A script in a fresh process: (returncode, stdout, stderr); killed with its group on timeout."""
    proc = subprocess.Popen(
        [sys.executable, *cmd],
        cwd=REPO,
        text=True,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        start_new_session=True,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, err = proc.communicate()
        return "timeout", out, err
    return proc.returncode, out, err


def one_line_error(result, *words):
    """Exit status 1, no traceback, and a last stderr line `error: ...` that holds every word."""
    code, _, err = result
    assert code == 1 and "Traceback" not in err, (code, err[-2000:])
    line = err.strip().splitlines()[-1]
    assert line.startswith("error: ") and all(w in line for w in words), line
    return line


def refused(main, argv, *words):
    """A script's main(argv) refuses with an error whose text holds every word on one line: the
    line its command line prints as `error: ...` before exiting 1 (one_line_error runs the
    command line itself, as a subprocess, for --episodes)."""
    with pytest.raises((StageError, SimulationError, lerobot_io.DatasetError)) as err:
        main(argv)
    line = str(err.value)
    assert "\n" not in line and all(w in line for w in words), line
    return line


@pytest.fixture(scope="module")
def finished(tmp_path_factory, dataset, mixture):
    """A finished base, planner and Original stage-2 run in their own folder."""
    runs = with_mixture(tmp_path_factory.mktemp("runs"), mixture)
    train_planner.main(flags(runs, dataset))
    train_actions.main(flags(runs, dataset, "--method", "original"))
    return runs


def snapshot(folder):
    return {p.name: p.read_bytes() for p in sorted(Path(folder).iterdir()) if p.is_file()}


def copy_runs(finished, tmp_path):
    shutil.copytree(finished, tmp_path / "runs")
    return tmp_path / "runs"


# ---- flags checked before anything is deleted -------------------------------------------------


@pytest.mark.parametrize(
    "bad",
    [
        ["--batch-size", "100000"],
        ["--lr", "nan"],
        ["--lr", "-1"],
        ["--warmup", "-5"],
    ],
)
def test_overwrite_with_a_bad_flag_keeps_the_finished_run(finished, dataset, tmp_path, bad):
    runs = copy_runs(finished, tmp_path)
    folder = runs / "tiny" / "actions" / "original" / "seed0"
    before = snapshot(folder)
    with pytest.raises((StageError, FlagError), match=bad[0].lstrip("-").replace("-", "[-_]")):
        train_actions.main(flags(runs, dataset, "--method", "original", "--overwrite", *bad))
    assert snapshot(folder) == before


@pytest.mark.parametrize(
    "bad",
    [
        ["--box-weight", "nan"],
        ["--box-weight", "-1"],
        ["--box-weight", "1", "--inputs", "state_language"],
    ],
)
def test_box_weight_that_cannot_work_is_refused_before_the_planner_is_touched(finished, dataset, tmp_path, bad):
    runs = copy_runs(finished, tmp_path)
    folder = runs / "tiny" / "planner"
    before = snapshot(folder)
    with pytest.raises((StageError, FlagError), match="box-weight"):
        train_planner.main(flags(runs, dataset, "--overwrite", "--name", "planner", *bad))
    assert snapshot(folder) == before


@pytest.mark.parametrize("steps", ["0", "-1", "100"])
@pytest.mark.parametrize("mode", ["closed_loop", "replay"])
def test_execute_steps_outside_1_to_H_is_refused(reproduced, tmp_path, steps, mode):
    extra = ["--policy", "original"] if mode == "closed_loop" else ["--run", "original"]
    argv = ["--preset", "tiny", "--runs", str(reproduced[0].parent), "--mode", mode, *extra, "--episodes", "1"]
    refused(simulate.main, [*argv, "--execute-steps", steps, "--out", str(tmp_path)], "--execute-steps", steps, "16")
    assert not (tmp_path / "summary.json").exists() and not (tmp_path / "replay.json").exists()


@pytest.mark.parametrize("episodes", ["0", "-3"])
def test_simulate_zero_episodes_is_refused_and_the_summary_kept(tmp_path, episodes):
    (tmp_path / "summary.json").write_text('{"kept": true}')
    result = run(["simulate.py", "--policy", "expert", "--episodes", episodes, "--out", str(tmp_path)], timeout=60)
    one_line_error(result, "--episodes", episodes)
    assert json.loads((tmp_path / "summary.json").read_text()) == {"kept": True}


@pytest.mark.parametrize("scale", ["-1", "nan", "inf"])
def test_simulate_bad_noise_scale_is_refused_and_the_summary_kept(tmp_path, scale):
    (tmp_path / "summary.json").write_text('{"kept": true}')
    argv = ["--policy", "expert", "--noise-scale", scale, "--episodes", "1", "--out", str(tmp_path)]
    refused(simulate.main, argv, "--noise-scale", "finite number >= 0")
    assert json.loads((tmp_path / "summary.json").read_text()) == {"kept": True}


@pytest.mark.parametrize("flag,episodes", [("--episodes", "0"), ("--episodes", "-2"), ("--mixture-episodes", "0")])
def test_data_zero_episodes_is_refused(tmp_path, flag, episodes):
    mixture = ["--mixture"] if flag == "--mixture-episodes" else []
    result = run(["data.py", "--preset", "tiny", "--runs", str(tmp_path), flag, episodes, *mixture], timeout=60)
    one_line_error(result, flag, episodes)
    assert not (tmp_path / "tiny" / "dataset").exists() and not (tmp_path / "tiny" / "mixture").exists()


# ---- what a run folder was made from -------------------------------------------------------------


def test_changed_parquet_data_is_another_dataset(finished, dataset, tmp_path):
    """Same meta/, other frames: the split, normalizer and base made from the old data are refused."""
    runs = copy_runs(finished, tmp_path)
    changed = tmp_path / "dataset"
    shutil.copytree(dataset, changed)
    for f in (runs / "tiny").rglob("config.json"):  # the runs name the copied dataset
        f.write_text(f.read_text().replace(str(dataset), str(changed)))
    split = runs / "tiny" / "split.json"
    split.write_text(split.read_text().replace(str(dataset), str(changed)))
    path = changed / "data" / "chunk-000" / "file-000.parquet"
    table = pq.read_table(path)
    action = table.column("action").to_pylist()
    action[3] = [v + 0.01 for v in action[3]]
    table = table.set_column(
        table.schema.get_field_index("action"), "action", pa.array(action, table.schema.field("action").type)
    )
    pq.write_table(table, path)
    with pytest.raises(StageError, match=r"split\.json was made from dataset .* fingerprint"):
        train_actions.main(flags(runs, changed, "--method", "phaseplan"))


def test_summarizing_the_dataset_again_keeps_its_fingerprint(dataset, tmp_path):
    """data.py rewrites <dataset>/summary.json on every summary: that must not make the runs refuse
    the dataset (found: a summary after training changed the fingerprint); a data file still does."""
    copy = tmp_path / "dataset"
    shutil.copytree(dataset, copy)
    before = trainer.dataset_fingerprint(copy)
    (copy / "summary.json").write_text('{"rewritten": true}')
    assert trainer.dataset_fingerprint(copy) == before
    (copy / "annotations" / "episodes.jsonl").write_text("{}\n")
    assert trainer.dataset_fingerprint(copy) != before


def test_edited_normalizer_is_refused_by_training_and_execution(finished, dataset, tmp_path):
    runs = copy_runs(finished, tmp_path)
    norm = runs / "tiny" / "normalizer.json"
    d = json.loads(norm.read_text())
    d["q01"]["action"][0] -= 0.5
    norm.write_text(json.dumps(d))
    with pytest.raises(StageError, match=r"normalizer\.json has q01\.action"):
        train_actions.main(flags(runs, dataset, "--method", "phaseplan"))
    with pytest.raises(StageError, match=r"normalizer\.json"):
        trainer.load_run(runs / "tiny" / "actions" / "original" / "seed0")


def test_a_changed_base_is_refused_by_the_runs_made_from_it(finished, dataset, tmp_path):
    runs = copy_runs(finished, tmp_path)
    base = runs / "tiny" / "base" / "weights.pt"
    state = torch.load(base, weights_only=True)
    first = next(iter(state))
    state[first] = state[first] + 1
    torch.save(state, base)
    with pytest.raises(StageError, match=r"base.*weights\.pt.*changed"):
        train_actions.main(flags(runs, dataset, "--method", "original"))


# ---- files that cannot be read, or do not fit ---------------------------------------------------


@pytest.mark.parametrize(
    "name,garbage", [("weights.pt", b"PK\x03\x04 not a zip"), ("config.json", b"{not json"), ("summary.json", b"")]
)
def test_unreadable_run_files_name_the_file(finished, tmp_path, name, garbage):
    runs = copy_runs(finished, tmp_path)
    folder = runs / "tiny" / "actions" / "original" / "seed0"
    (folder / name).write_bytes(garbage)
    with pytest.raises(StageError, match=rf"{folder / name}"):
        trainer.load_run(folder)
    argv = ["--preset", "tiny", "--runs", str(runs), "--policy", "original", "--episodes", "1"]
    refused(simulate.main, [*argv, "--out", str(tmp_path / "sim")], str(folder / name))


def test_truncated_checkpoint_names_the_file(dataset, mixture, tmp_path):
    with_mixture(tmp_path, mixture)
    with pytest.raises(StageError):  # stopped after a checkpoint
        pretrain.main(flags(tmp_path, dataset, "--ckpt-every", "2", "--lr", "1e30"))
    ckpt = tmp_path / "tiny" / "base" / "checkpoint.pt"
    if not ckpt.exists():
        torch.save({"step": 2}, ckpt)
    ckpt.write_bytes(ckpt.read_bytes()[:100])
    with pytest.raises(StageError, match=rf"{ckpt}"):
        pretrain.main(flags(tmp_path, dataset, "--resume"))


@pytest.mark.parametrize("field,value", [("H", 8), ("method", "phaseplan"), ("d_model", 16)])
def test_a_config_that_does_not_fit_its_weights_is_named(finished, tmp_path, field, value):
    runs = copy_runs(finished, tmp_path)
    folder = runs / "tiny" / "actions" / "original" / "seed0"
    config = json.loads((folder / "config.json").read_text())
    config["model"][field] = value
    (folder / "config.json").write_text(json.dumps(config))
    with pytest.raises(StageError, match=rf"{folder / 'weights.pt'} does not fit {folder / 'config.json'}"):
        trainer.load_run(folder)


# ---- one process per run folder; resume after a stop ---------------------------------------------


def test_a_run_folder_in_use_is_refused(finished, dataset, tmp_path):
    runs = copy_runs(finished, tmp_path)
    folder = runs / "tiny" / "actions" / "phaseplan" / "seed0"
    folder.mkdir(parents=True)
    with open(folder / ".lock", "w") as held:
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)  # another process trains it
        with pytest.raises(StageError, match=rf"{folder} is in use by another process"):
            train_actions.main(flags(runs, dataset, "--method", "phaseplan", "--resume"))
    train_actions.main(flags(runs, dataset, "--method", "phaseplan"))  # released: it trains
    assert trainer.is_finished(folder)


def test_a_killed_process_leaves_no_stuck_lock(tmp_path):
    folder = tmp_path / "run"
    folder.mkdir()
    code = (
        "import sys, time, trainer; lock = trainer.RunLock(sys.argv[1]); lock.acquire(); "
        "print('held', flush=True); time.sleep(60)"
    )
    proc = subprocess.Popen([sys.executable, "-c", code, str(folder)], cwd=REPO, stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "held"
    with pytest.raises(StageError, match="in use"):
        trainer.RunLock(folder).acquire()
    proc.kill()
    proc.wait()
    lock = trainer.RunLock(folder)
    lock.acquire()  # the kernel freed it
    lock.release()


def test_after_a_nan_loss_resume_with_a_lower_lr(dataset, mixture, tmp_path, monkeypatch, nan_at_step_6):
    real_forward = nan_at_step_6
    with_mixture(tmp_path, mixture)
    with pytest.raises(StageError, match=r"loss is nan at step 6") as err:
        pretrain.main(flags(tmp_path, dataset, "--ckpt-every", "2"))
    ckpt = tmp_path / "tiny" / "base" / "checkpoint.pt"
    assert str(ckpt) in str(err.value) and ckpt.is_file()  # the message names a file that exists
    monkeypatch.setattr(trainer.StageLoss, "forward", real_forward)
    summary = pretrain.main(flags(tmp_path, dataset, "--resume", "--lr", "1e-4"))
    assert summary["steps"] == 8
    config = json.loads((tmp_path / "tiny" / "base" / "config.json").read_text())
    assert config["script"]["lr"] == 1e-4 and config["resumed"][0]["step"] == 4


def test_a_nan_loss_before_any_checkpoint_says_so(dataset, mixture, tmp_path, monkeypatch):
    with_mixture(tmp_path, mixture)
    real_forward = trainer.StageLoss.forward
    monkeypatch.setattr(
        trainer.StageLoss,
        "forward",
        lambda self, b, g=None: {**(o := real_forward(self, b, g)), "loss": o["loss"] * float("nan")},
    )
    with pytest.raises(StageError, match=r"no checkpoint was saved yet") as err:
        pretrain.main(flags(tmp_path, dataset, "--ckpt-every", "4"))
    assert "checkpoint.pt is kept" not in str(err.value)


def test_stale_tmp_files_are_removed_by_the_next_run(dataset, mixture, tmp_path):
    """A write killed between the temporary file and the rename leaves *.tmp; the stage's next run
    (here one that reuses the finished run and writes nothing) removes them. The task-fitted base
    also owns its run root's normalizer.json."""
    task = ["--base-data", "task"]
    with_mixture(tmp_path, mixture)
    pretrain.main(flags(tmp_path, dataset))
    pretrain.main(flags(tmp_path, dataset, *task))
    (tmp_path / "tiny" / "base" / "weights.pt.tmp").write_bytes(b"half a file")
    (tmp_path / "tiny-taskbase" / "base" / "weights.pt.tmp").write_bytes(b"half a file")
    (tmp_path / "tiny-taskbase" / "normalizer.json.tmp").write_text("{")
    pretrain.main(flags(tmp_path, dataset))
    pretrain.main(flags(tmp_path, dataset, *task))
    assert not list(tmp_path.rglob("*.tmp"))


# ---- the dataset: paths stay inside it; errors are one line -----------------------------------


@pytest.mark.parametrize(
    "template",
    [
        "../elsewhere/x-{file_index:03d}.parquet",
        "/tmp/x-{file_index:03d}.parquet",
        "data/chunk-{chunk_index.__class__}/file-{file_index:03d}.parquet",
        "data/{chunk_index!r}/file-{file_index:03d}.parquet",
    ],
)
def test_info_json_paths_stay_inside_the_dataset(dataset, tmp_path, template):
    root = tmp_path / "ds"
    shutil.copytree(dataset, root)
    info = json.loads((root / "meta" / "info.json").read_text())
    info["data_path"] = template
    (root / "meta" / "info.json").write_text(json.dumps(info))
    with pytest.raises(lerobot_io.DatasetError, match=r"info\.json: data_path"):
        lerobot_io.load_lerobot_dataset(root, image_keys=data.IMAGE_KEYS)


def test_a_dataset_error_in_a_training_script_is_one_line(dataset, tmp_path):
    root = tmp_path / "ds"
    shutil.copytree(dataset, root)
    (root / "meta" / "stats.json").write_text("{broken")
    stages = (["pretrain.py", "--base-data", "task"], ["train_planner.py"], ["train_actions.py"])  # the mixture base
    for script in (*stages, ["reproduce.py"]):  # reads no --data: pretrain.py is tried on the task
        one_line_error(run([*script, *flags(tmp_path / "runs", root)], timeout=120), "stats.json")
