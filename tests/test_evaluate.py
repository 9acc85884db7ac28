"""evaluate.py on the tiny preset (paper Sec. 3.2, 4): --reproduce of every method, the report
and its files, Table 1's Ours-P = Original, spreads over seeds, shared noise, missing runs, bad input."""

import json
import math
import shutil

import pytest
import torch

import evaluate
import phaseplan as pp
import train_actions


def metrics(root):
    return json.loads((root / "metrics.json").read_text(), parse_constant=lambda c: pytest.fail(f"{c} in JSON"))


def test_reproduce_writes_report_metrics_and_plots(reproduced):
    root, stdout = reproduced
    jobs = 2 + 2 + 1 + len(pp.METHODS)  # base, planner, 2 planner ablations, planner_histogram, every method
    assert "[1/" in stdout and f"[{jobs}/{jobs}]" in stdout and "Table 1" in stdout  # progress, then tables
    for name in ("report.md", "metrics.json", "accuracy_vs_horizon.png", "confusion_planner.png", "examples.png"):
        assert (root / name).stat().st_size > 0, name
    report = (root / "report.md").read_text()
    assert "![examples.png](examples.png)" in report and "| PhasePlan " in report
    m = metrics(root)
    assert set(m["timings"]) >= {"dataset", "base", "planner", "actions/phaseplan/seed0"}
    full = m["windows"]["full"]
    assert full == m["planner"]["full"]["windows"] == m["actions"]["original"]["per_seed"]["0"]["windows"] > 0


def test_ours_p_row_equals_original_exactly(reproduced):
    m = metrics(reproduced[0])["actions"]
    assert m["ours_p"]["mean_spread"] == m["original"]["mean_spread"]
    assert metrics(reproduced[0])["ours_p_equals_original"] == {
        "seeds": [0],
        "max_abs_difference": [0.0],
        "equal": True,
    }
    assert "Ours-P equals Original exactly: yes" in (reproduced[0] / "report.md").read_text()


def test_metrics_are_finite(reproduced):
    m = metrics(reproduced[0])

    def numbers(x):
        if isinstance(x, dict):
            return [v for y in x.values() for v in numbers(y)]
        if isinstance(x, list):
            return [v for y in x for v in numbers(y)]
        return [x] if isinstance(x, (int, float)) and not isinstance(x, bool) else []

    assert all(math.isfinite(v) for v in numbers(m))
    assert 0 <= m["planner"]["full"]["accuracy"] <= 1 and len(m["planner"]["full"]["accuracy_per_h"]) == 16


def test_every_method_runs_through_evaluation(reproduced):
    m = metrics(reproduced[0])
    assert set(m["actions"]) == set(pp.METHODS) and not m["missing"]
    report = (reproduced[0] / "report.md").read_text()
    for method in pp.METHOD_TABLE:
        for key in evaluate.ACTION_COLUMNS:
            mean, _ = m["actions"][method.name]["mean_spread"][key]
            assert 0 <= mean < 10, (method.name, key)  # radians / fraction
        row = next(ln for ln in report.splitlines() if ln.startswith(f"| {method.title} "))
        assert "—" not in row.split("|")[2], row  # a number, not a missing run
    assert set(m["planner"]) == set(evaluate.PLANNERS)
    for name in evaluate.WITH_PLANNER:  # planners evaluated after stage 2
        assert 0 <= m["actions"][name]["per_seed"]["0"]["planner_accuracy"] <= 1


def test_spread_over_seeds_is_the_sample_std(reproduced, tmp_path):
    """A second seed of Original: mean and spread in metrics.json against the two per-seed values."""
    root = tmp_path / "tiny"
    shutil.copytree(reproduced[0], root)
    train_actions.main(
        ["--preset", "tiny", "--runs", str(tmp_path), "--device", "cpu", "--method", "original", "--seed", "1"]
    )
    evaluate.main(["--preset", "tiny", "--runs", str(tmp_path), "--device", "cpu"])
    m = metrics(root)["actions"]["original"]
    assert m["seeds"] == [0, 1]
    for key in evaluate.ACTION_COLUMNS:
        a, b = m["per_seed"]["0"][key], m["per_seed"]["1"][key]
        mean, spread = m["mean_spread"][key]
        assert mean == pytest.approx((a + b) / 2) and spread == pytest.approx(abs(a - b) / math.sqrt(2))
    assert m["mean_spread"]["joint_mae"][1] > 0  # two seeds do differ


def test_every_method_and_seed_samples_the_same_noise(reproduced, tmp_path, monkeypatch):
    """The flow noise of every window is one tensor, shared by every method and seed."""
    root = tmp_path / "tiny"
    shutil.copytree(reproduced[0], root)
    seen, real = {}, pp.PhasePlanModel.sample_actions

    def spy(self, batch, noise=None, **kw):
        seen.setdefault(self.cfg.method, []).append(noise.clone())
        return real(self, batch, noise=noise, **kw)

    monkeypatch.setattr(pp.PhasePlanModel, "sample_actions", spy)
    evaluate.main(["--preset", "tiny", "--runs", str(tmp_path), "--device", "cpu"])
    assert set(seen) == set(pp.METHODS)
    first = torch.cat(seen["original"])
    assert first.std() > 0.5  # real Gaussian noise
    for method, chunks in seen.items():
        assert torch.equal(torch.cat(chunks), first), method


def test_missing_run_row_shows_the_command(reproduced, tmp_path):
    root = tmp_path / "tiny"
    shutil.copytree(reproduced[0], root)
    shutil.rmtree(root / "actions" / "histogram")
    shutil.rmtree(root / "planner_interactive")
    evaluate.main(["--preset", "tiny", "--runs", str(tmp_path), "--device", "cpu"])
    lines = (root / "report.md").read_text().splitlines()
    row = next(ln for ln in lines if ln.startswith("| Future-skill histogram"))
    assert f"— run: python train_actions.py --preset tiny --method histogram --seed 0 --runs {tmp_path}" in row
    missing = metrics(root)["missing"]
    assert missing["planner interactive"].startswith("python train_planner.py --preset tiny --queries interactive")


def test_empty_folder_says_what_to_run(tmp_path):
    with pytest.raises(
        SystemExit,
        match=r"nothing to evaluate in .*: run python evaluate.py --preset tiny "
        r"--reproduce --runs",
    ):
        evaluate.main(["--preset", "tiny", "--runs", str(tmp_path), "--device", "cpu"])
    (tmp_path / "tiny" / "base").mkdir(parents=True)  # a folder without runs: the same
    with pytest.raises(SystemExit, match="nothing to evaluate"):
        evaluate.main(["--preset", "tiny", "--runs", str(tmp_path), "--device", "cpu"])


@pytest.mark.parametrize(
    "folder,section,field,value",
    [
        ("actions/phaseplan/seed0", "model", "H", 8),
        ("planner", "dataset", "fingerprint", "0123456789abcdef"),
        ("actions/original/seed0", "script", "preset", "default"),
    ],
)
def test_mixed_configurations_are_refused(folder, section, field, value, reproduced, tmp_path):
    root = tmp_path / "tiny"
    shutil.copytree(reproduced[0], root)
    config = json.loads((root / folder / "config.json").read_text())
    config[section][field] = value
    (root / folder / "config.json").write_text(json.dumps(config))
    with pytest.raises(SystemExit, match=rf"{folder} was made with {section}.{field} = {value!r}, but .*split.json"):
        evaluate.main(["--preset", "tiny", "--runs", str(tmp_path), "--device", "cpu"])
