"""Training stages (pretrain.py, train_planner.py, train_actions.py) on the tiny preset, CPU:
smoke runs, frozen parts, Ours-P = Original, resume, bad input, two-process torchrun."""

import dataclasses
import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import conveyor
import data
import phaseplan as pp
import pretrain
import train_actions
import train_planner
import trainer
from conftest import with_mixture
from flags import make_config
from trainer import StageError

REPO = Path(__file__).resolve().parents[1]


def run_with_timeout(cmd, timeout):
    """Run a command in its own process group; on timeout the whole group is killed."""
    proc = subprocess.Popen(
        cmd,
        cwd=REPO,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
        text=True,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        start_new_session=True,
    )
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, err = proc.communicate()
    return proc.returncode, out, err


def flags(runs, dataset, *extra):
    return ["--preset", "tiny", "--runs", str(runs), "--data", str(dataset), "--device", "cpu", *extra]


@pytest.fixture(scope="module")
def runs(tmp_path_factory, dataset, mixture):
    """Base policy and planner, made once by train_planner (which pretrains the base first)."""
    runs = with_mixture(tmp_path_factory.mktemp("runs"), mixture)
    train_planner.main(flags(runs, dataset))
    return runs


def weights(folder):
    return torch.load(Path(folder) / "weights.pt", weights_only=True)


def part(state, name):
    return {k: v for k, v in state.items() if k.split(".")[0] == name}


def identical(a, b):
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_pipeline_writes_its_run_folders(runs, dataset, capsys):
    root = runs / "tiny"
    for name in ("split.json", "normalizer.json"):
        assert (root / name).is_file()
    for stage, steps in (("base", 8), ("planner", 8)):
        folder = root / stage
        config = json.loads((folder / "config.json").read_text())
        assert {"stage", "script", "model", "dataset"} <= set(config) and config["model"]["H"] == 16
        assert config["model"]["image_size"] == 64 and config["dataset"]["config"]["episodes"] == 6
        lines = [json.loads(ln) for ln in (folder / "metrics.jsonl").read_text().splitlines()]
        assert [ln["step"] for ln in lines] == list(range(2, steps + 1, 2))
        assert not (folder / "checkpoint.pt").exists()
    summary = json.loads((root / "planner" / "summary.json").read_text())
    assert len(summary["val"]["val_acc_h"]) == 16 and 0 <= summary["val"]["val_acc"] <= 1
    assert set(part(weights(root / "planner"), "planner")) and not part(weights(root / "base"), "planner")
    train_planner.main(flags(runs, dataset))  # finished: reused, not retrained
    assert "reusing" in capsys.readouterr().out


def test_stage2_keeps_frozen_parts_bit_identical(runs, dataset):
    base, planner = weights(runs / "tiny" / "base"), weights(runs / "tiny" / "planner")
    for method in ("phaseplan", "unfrozen"):
        summary = train_actions.main(flags(runs, dataset, "--method", method))
        assert summary["method"] == method and summary["val"]["val_flow"] > 0
        state = weights(runs / "tiny" / "actions" / method / "seed0")
        assert identical(part(state, "encoder"), part(base, "encoder"))  # E never trains
        assert not identical(part(state, "expert"), part(base, "expert"))
        assert identical(part(state, "planner"), part(planner, "planner")) == pp.METHODS[method].planner_frozen


def test_stage2_fits_the_speed_estimator_first_and_carries_it_frozen(runs, dataset, capsys):
    """train_actions.py fits <runs>/<preset>/speed (speed.py) where it is missing, once; every stage-2 run
    carries that estimator bit for bit and names it among its parents; the speed parts of the expert train."""
    root = runs / "tiny"
    shutil.rmtree(root / "speed", ignore_errors=True)  # fitted again from the same seed: the same weights
    train_actions.main(flags(runs, dataset, "--method", "original", "--name", "speed-a"))
    assert "fitting it first" in capsys.readouterr().out
    summary = json.loads((root / "speed" / "summary.json").read_text())
    assert summary["stage"] == "speed" and summary["val"]["val_rmse"] > 0
    train_actions.main(flags(runs, dataset, "--method", "original", "--name", "speed-b"))
    assert "fitting it first" not in capsys.readouterr().out
    fitted, base = weights(root / "speed"), weights(root / "base")
    assert set(fitted) == set(part(fitted, "speed_est")) and not part(base, "speed_est")
    for name in ("speed-a", "speed-b"):
        state = weights(root / "actions" / name / "seed0")
        assert identical(part(state, "speed_est"), fitted)
        assert not identical(part(state, "speed_x"), part(base, "speed_x"))  # trained from the base's
        config = json.loads((root / "actions" / name / "seed0" / "config.json").read_text())
        assert config["parents"]["speed"]["weights_sha256"] == trainer.file_digest(root / "speed" / "weights.pt")


def test_pretraining_from_another_base_starts_at_its_weights(runs, dataset, tmp_path):
    """pretrain.py --init: E, the expert and the speed parts start from that base (at a vanishing learning
    rate they stay there), not from the seed; its config names the base it started from."""
    other = with_mixture(tmp_path / "r", runs / "tiny" / "mixture")
    base = runs / "tiny" / "base"
    pretrain.main(flags(other, dataset, "--init", str(base), "--lr", "1e-12", "--seed", "5"))
    start, now = weights(base), weights(other / "tiny" / "base")
    assert now.keys() == start.keys() and all(torch.allclose(now[k], start[k], atol=1e-6) for k in start)
    config = json.loads((other / "tiny" / "base" / "config.json").read_text())
    assert config["parents"]["init"] == {
        "folder": str(base),
        "weights_sha256": trainer.file_digest(base / "weights.pt"),
    }


def test_pretraining_from_a_folder_that_is_no_base_writes_nothing(runs, dataset, tmp_path):
    other = with_mixture(tmp_path / "r", runs / "tiny" / "mixture")
    with pytest.raises(StageError, match=r"no finished base to start from in .*planner_not_here"):
        pretrain.main(flags(other, dataset, "--init", str(tmp_path / "planner_not_here")))
    assert not (other / "tiny" / "base").exists()


def test_ours_p_is_bit_identical_to_original(runs, dataset):
    states, actions = {}, {}
    for method in ("original", "ours_p"):
        train_actions.main(flags(runs, dataset, "--method", method, "--seed", "3"))
        states[method] = weights(runs / "tiny" / "actions" / method / "seed3")
        model = pp.PhasePlanModel(pp.make_config("tiny", method=method))
        model.load_state_dict(states[method])
        batch = pp.random_batch(model.cfg, 4, torch.Generator().manual_seed(0))
        actions[method] = model.sample_actions(batch, generator=torch.Generator().manual_seed(1))
    for name in pp.BASE_PARTS:
        assert identical(part(states["original"], name), part(states["ours_p"], name))
    assert torch.equal(actions["original"], actions["ours_p"])


def test_cached_features_give_the_naive_loss(dataset, tmp_path):
    cfg = make_config(train_actions.ActionsConfig, train_actions.PRESETS, "tiny", runs=str(tmp_path), data=str(dataset))
    d = trainer.setup_device("cpu")
    D = trainer.prepare_data(cfg, d)
    for method in ("phaseplan", "histogram_film", "oracle"):
        torch.manual_seed(0)
        model = pp.PhasePlanModel(trainer.model_config(cfg, D, method=method))
        for p in model.parameters():  # no zero-initialised path
            p.data.add_(0.05 * torch.randn(p.shape))
        batch = trainer.Windows(D.windows("train", model.cfg)).batch(range(0, 40, 5))
        cached = {**batch, **model.frozen_features(batch, 2)}
        naive_loss = model.compute_loss(batch, 2, torch.Generator().manual_seed(0))["loss"]
        cached_loss = model.compute_loss(cached, 2, torch.Generator().manual_seed(0))["loss"]
        assert torch.allclose(naive_loss, cached_loss, rtol=1e-5), method


@pytest.mark.parametrize("script", ["pretrain", "train_actions"])
def test_resume_reproduces_the_uninterrupted_run(script, runs, dataset, mixture, tmp_path, monkeypatch):
    module = {"pretrain": pretrain, "train_actions": train_actions}[script]
    for r in ("a", "b"):  # train_actions starts from the module's base and its speed estimator
        if script == "pretrain":
            with_mixture(tmp_path / r, mixture)
        else:
            shutil.copytree(runs / "tiny" / "speed", tmp_path / r / "tiny" / "speed")
    extra = ("--method", "original", "--base", str(runs / "tiny" / "base")) if script == "train_actions" else ()
    argv = lambda r: flags(r, dataset, "--steps", "8", "--ckpt-every", "4", *extra)  # noqa: E731
    folder = lambda r: r / "tiny" / ("base" if script == "pretrain" else "actions/original/seed0")  # noqa: E731
    module.main(argv(tmp_path / "a"))
    real_lr = trainer.lr_at

    def interrupt_at_step_7(step, cfg):  # after step 6 was logged
        if step == 6:
            raise KeyboardInterrupt
        return real_lr(step, cfg)

    monkeypatch.setattr(trainer, "lr_at", interrupt_at_step_7)
    with pytest.raises(KeyboardInterrupt):
        module.main(argv(tmp_path / "b"))
    monkeypatch.setattr(trainer, "lr_at", real_lr)
    b = folder(tmp_path / "b")
    assert torch.load(b / "checkpoint.pt", weights_only=True)["step"] == 4 and not (b / "summary.json").exists()
    with pytest.raises(StageError, match="unfinished run: pass --resume"):
        module.main(argv(tmp_path / "b"))
    module.main(argv(tmp_path / "b") + ["--resume"])
    assert identical(weights(folder(tmp_path / "a")), weights(b))
    steps = [json.loads(ln)["step"] for ln in (b / "metrics.jsonl").read_text().splitlines()]
    assert steps == [2, 4, 6, 8]  # step 6 redone, logged once


@pytest.mark.parametrize("field,value", [("H", 8), ("n_phases", 5), ("d_a", 7)])
def test_base_from_another_configuration_is_refused(field, value, runs, dataset, tmp_path):
    other = tmp_path / "other_base"
    shutil.copytree(runs / "tiny" / "base", other)
    config = json.loads((other / "config.json").read_text())
    config["model"][field] = value
    (other / "config.json").write_text(json.dumps(config))
    with pytest.raises(StageError, match=rf"{field} = {value}, this run has {field} = \d+"):
        train_planner.main(flags(tmp_path / "r", dataset, "--base", str(other)))


def test_run_folder_from_another_configuration_is_refused(runs, dataset):
    with pytest.raises(StageError, match=r"script.steps = 8, this run has script.steps = 9: pass --overwrite"):
        train_planner.main(flags(runs, dataset, "--steps", "9"))
    with pytest.raises(
        StageError,
        match=r"method = 'phaseplan', --method histogram_film needs method = "
        r"'histogram_film'",
    ):
        train_actions.main(
            flags(runs, dataset, "--method", "histogram_film", "--planner", str(runs / "tiny" / "planner"))
        )


def test_split_from_another_dataset_is_refused(runs, dataset):
    split_file = runs / "tiny" / "split.json"
    saved = split_file.read_text()
    split_file.write_text(json.dumps({**json.loads(saved), "fingerprint": "0123456789abcdef"}))
    try:
        with pytest.raises(StageError, match="split.json was made from dataset"):
            train_actions.main(flags(runs, dataset, "--method", "original"))
    finally:
        split_file.write_text(saved)


def test_nan_loss_stops_and_keeps_the_last_good_checkpoint(dataset, mixture, tmp_path, nan_at_step_6):
    with_mixture(tmp_path, mixture)
    with pytest.raises(StageError, match="loss is nan at step 6"):
        pretrain.main(flags(tmp_path, dataset, "--ckpt-every", "2"))
    folder = tmp_path / "tiny" / "base"
    ckpt = torch.load(folder / "checkpoint.pt", weights_only=True)
    assert ckpt["step"] == 4 and all(torch.isfinite(v).all() for v in ckpt["model"].values())
    assert not (folder / "weights.pt").exists() and not (folder / "summary.json").exists()


def test_missing_base_or_planner_names_the_command(dataset, tmp_path):
    with pytest.raises(
        StageError,
        match=r"no finished planner in .*planner \(--method phaseplan needs one\): "
        r"run: python train_planner.py --preset tiny",
    ):
        train_actions.main(flags(tmp_path, dataset))
    with pytest.raises(
        StageError,
        match=r"no finished planner .* run: python train_planner.py --preset tiny "
        r"--method histogram_film",
    ):
        train_actions.main(flags(tmp_path, dataset, "--method", "histogram_film"))
    with pytest.raises(StageError, match=r"no finished base policy in .*base: run: python train_planner.py"):
        train_actions.main(flags(tmp_path, dataset, "--method", "original"))


def test_torchrun_two_processes(dataset, mixture, tmp_path):
    with_mixture(tmp_path, mixture)
    for script in ("train_planner.py", "train_actions.py"):  # stages 0 + 1, then stage 2
        cmd = [
            sys.executable,
            "-m",
            "torch.distributed.run",
            "--standalone",
            "--nproc_per_node=2",
            str(REPO / script),
            *flags(tmp_path, dataset),
        ]
        rc, out, err = run_with_timeout(cmd, timeout=240)
        assert rc == 0, err[-3000:]
        if script == "train_planner.py":
            assert out.count("pretraining it first") == 1  # rank 0 speaks, once
    for stage in ("base", "planner", "actions/phaseplan/seed0"):
        folder = tmp_path / "tiny" / stage
        steps = [json.loads(ln)["step"] for ln in (folder / "metrics.jsonl").read_text().splitlines()]
        assert steps == [2, 4, 6, 8]  # written once, not per process
        assert json.loads((folder / "summary.json").read_text())["steps"] == 8
        assert sorted(p.name for p in folder.iterdir()) == [
            ".lock",  # one process per run folder (trainer.RunLock)
            "config.json",
            "metrics.jsonl",
            "summary.json",
            "weights.pt",
        ]
    state = weights(tmp_path / "tiny" / "actions" / "phaseplan" / "seed0")
    assert identical(part(state, "planner"), part(weights(tmp_path / "tiny" / "planner"), "planner"))


def test_seeds_give_different_data_order_and_noise():
    seeds = {trainer.mix_seed(s, 0) for s in range(4)} | {trainer.mix_seed(0, step) for step in range(1, 4)}
    assert len(seeds) == 7 and all(0 <= s < 2**32 for s in seeds)
    a = torch.randn(4, generator=torch.Generator().manual_seed(trainer.mix_seed(0, 5)))
    b = torch.randn(4, generator=torch.Generator().manual_seed(trainer.mix_seed(1, 5)))
    assert not torch.equal(a, b)


def test_inverse_frequency_weighting_trains_its_own_run(runs, dataset):
    extra = ("--method", "phaseplan", "--phase-weighting", "inverse_frequency", "--name", "phaseplan-ipf")
    summary = train_actions.main(flags(runs, dataset, *extra))
    w = torch.tensor(summary["phase_weights"])
    assert (
        len(w) == 4 and (w >= 0).all() and not torch.allclose(w[w > 0], w[w > 0][0])
    )  # unequal: phases differ in frequency
    plain = train_actions.main(flags(runs, dataset, "--method", "phaseplan"))
    assert plain["phase_weights"] is None
    a, b = (
        weights(runs / "tiny" / "actions" / "phaseplan-ipf" / "seed0"),
        weights(runs / "tiny" / "actions" / "phaseplan" / "seed0"),
    )
    assert not identical(part(a, "expert"), part(b, "expert"))  # the weighting changed what was learned


def test_a_run_made_before_a_field_existed_is_refused_naming_it(runs, dataset):
    train_actions.main(flags(runs, dataset, "--method", "original", "--name", "older"))
    config = runs / "tiny" / "actions" / "older" / "seed0" / "config.json"
    record = json.loads(config.read_text())
    del record["script"]["phase_weighting"]  # as a run made before --phase-weighting existed
    config.write_text(json.dumps(record))
    with pytest.raises(StageError, match="script.phase_weighting = None, this run has script.phase_weighting = 'none'"):
        train_actions.main(flags(runs, dataset, "--method", "original", "--name", "older"))


def test_a_planner_made_before_the_stage2_fields_is_reused_and_an_actions_run_is_not(runs, dataset, capsys):
    """A base's or a planner's config.json made before ModelConfig.history existed is the same run (stage 2's
    fields shape nothing of it); an actions run made before it is refused, naming the field."""
    config = runs / "tiny" / "planner" / "config.json"
    kept = config.read_text()
    record = json.loads(kept)
    del record["model"]["history"]
    config.write_text(json.dumps(record))
    try:
        train_planner.main(flags(runs, dataset, "--resume"))
        assert "finished planner: reusing it" in capsys.readouterr().out
    finally:
        config.write_text(kept)
    train_actions.main(flags(runs, dataset, "--method", "original", "--name", "before-history"))
    config = runs / "tiny" / "actions" / "before-history" / "seed0" / "config.json"
    record = json.loads(config.read_text())
    del record["model"]["history"]
    config.write_text(json.dumps(record))
    with pytest.raises(StageError, match="model.history = None, this run has model.history = 20"):
        train_actions.main(flags(runs, dataset, "--method", "original", "--name", "before-history"))


def test_the_released_base_is_intact_and_fits_the_default_model():
    """bases/default (what the stages start from when no base is there): its weights match the
    digest the code pins, it is a pretrain run of the generalist regime on the human operator's
    mixture, and its E + action expert load into the default preset's model."""
    release = trainer.RELEASES / "default"
    assert trainer.file_digest(release / "weights.pt") == trainer.RELEASED_BASE_DIGEST["default"]
    record = json.loads((release / "config.json").read_text())
    assert record["stage"] == "pretrain" and record["script"]["preset"] == "default"
    assert record["script"]["base_data"] == "mixture" and record["script"]["operator"] == "human"
    width = conveyor.ACTION_WIDTH
    mcfg = pp.make_config("default", d_s=width, d_a=width, n_phases=len(data.PHASES))
    now = json.loads(json.dumps(dataclasses.asdict(mcfg)))
    assert {k: record["model"].get(k) for k in trainer.BASE_MODEL_FIELDS} == {
        k: now[k] for k in trainer.BASE_MODEL_FIELDS
    }
    pp.PhasePlanModel(mcfg).load_parts(weights(release))


@pytest.fixture
def tiny_release(runs, tmp_path, monkeypatch):
    """A release of the tiny preset (the module's base), where trainer looks for releases."""
    release = tmp_path / "bases" / "tiny"
    release.mkdir(parents=True)
    for name in trainer.RELEASED_FILES:
        shutil.copy2(runs / "tiny" / "base" / name, release / name)
    monkeypatch.setattr(trainer, "RELEASES", tmp_path / "bases")
    monkeypatch.setattr(trainer, "RELEASED_BASE_DIGEST", {"tiny": trainer.file_digest(release / "weights.pt")})
    return release


def test_stage1_starts_from_the_released_base_instead_of_pretraining(tiny_release, dataset, tmp_path, monkeypatch):
    monkeypatch.setattr(pretrain, "run_pretraining", lambda cfg: pytest.fail("pretrained although a release fits"))
    train_planner.main(flags(tmp_path / "r", dataset))
    base = tmp_path / "r" / "tiny" / "base"
    for name in trainer.RELEASED_FILES:
        assert (base / name).read_bytes() == (tiny_release / name).read_bytes(), name
    record = json.loads((tmp_path / "r" / "tiny" / "planner" / "config.json").read_text())
    assert record["parents"]["base"]["weights_sha256"] == trainer.RELEASED_BASE_DIGEST["tiny"]


def test_a_damaged_release_is_refused_and_nothing_is_written(tiny_release, dataset, tmp_path):
    with open(tiny_release / "weights.pt", "r+b") as f:
        f.seek(100)
        byte = f.read(1)
        f.seek(100)
        f.write(bytes([byte[0] ^ 1]))
    with pytest.raises(StageError, match=r"weights.pt: sha256 [0-9a-f]{16}, the release is [0-9a-f]{16}"):
        train_planner.main(flags(tmp_path / "r", dataset))
    assert not (tmp_path / "r" / "tiny" / "base").exists()


@pytest.mark.parametrize(
    "change",
    [dict(operator="scripted"), dict(base_data="task"), dict(preset="default")],
    ids=["scripted operator", "task-fitted base", "no release of the preset"],
)
def test_the_release_applies_to_its_regime_alone(change, tiny_release, tmp_path):
    cfg = trainer.StageConfig(**{"preset": "tiny", "runs": str(tmp_path / "r"), **change})
    assert not trainer.install_released_base(cfg, release_model(tiny_release), trainer.setup_device("cpu"))
    assert not (tmp_path / "r").exists()
    cfg = trainer.StageConfig(preset="tiny", runs=str(tmp_path / "r"))  # the regime it applies to
    assert trainer.install_released_base(cfg, release_model(tiny_release), trainer.setup_device("cpu"))


def release_model(release, **change):
    """The ModelConfig a release was made with, fields changed."""
    model = json.loads((release / "config.json").read_text())["model"]
    return pp.ModelConfig(**{**model, "vocab": tuple(model["vocab"]), **change})


def test_a_release_of_another_model_shape_is_not_installed(tiny_release, tmp_path, capsys):
    cfg = trainer.StageConfig(preset="tiny", runs=str(tmp_path / "r"))
    assert not trainer.install_released_base(cfg, release_model(tiny_release, d_model=8), trainer.setup_device("cpu"))
    assert "has d_model = " in capsys.readouterr().out and not (tmp_path / "r").exists()


def test_a_release_made_before_a_model_field_existed_is_not_installed(tiny_release, tmp_path, capsys):
    """A config.json without a ModelConfig field added since (here proprio) names the field and the
    stages pretrain instead."""
    record = json.loads((tiny_release / "config.json").read_text())
    model = release_model(tiny_release)
    del record["model"]["proprio"]
    (tiny_release / "config.json").write_text(json.dumps(record))
    cfg = trainer.StageConfig(preset="tiny", runs=str(tmp_path / "r"))
    assert not trainer.install_released_base(cfg, model, trainer.setup_device("cpu"))
    assert "was made with proprio = None, this run has proprio = 'joints+hand'" in capsys.readouterr().out
    assert not (tmp_path / "r").exists()
