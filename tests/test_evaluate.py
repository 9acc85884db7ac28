"""evaluate.py on the tiny preset (paper Sec. 3.2, 4): --reproduce of a minimal run set, the
report and its files, Table 1's Ours-P = Original, missing runs, bad input."""
import json
import math
import shutil

import pytest

import evaluate


def metrics(root):
    return json.loads((root / "metrics.json").read_text(), parse_constant=lambda c: pytest.fail(f"{c} in JSON"))


def test_reproduce_writes_report_metrics_and_plots(reproduced):
    root, stdout = reproduced
    assert "[1/5]" in stdout and "[5/5]" in stdout and "Table 1" in stdout          # progress, then tables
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
    assert metrics(reproduced[0])["ours_p_equals_original"] == {"seeds": [0], "max_abs_difference": [0.0],
                                                                "equal": True}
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
    for method in ("original", "ours_p", "phaseplan"):
        for key in evaluate.ACTION_COLUMNS:
            mean, spread = m["actions"][method]["mean_spread"][key]
            assert 0 <= mean < 10 and spread == 0.0                    # radians / fraction; one seed
    assert 0 <= m["planner"]["full"]["accuracy"] <= 1 and len(m["planner"]["full"]["accuracy_per_h"]) == 16


def test_missing_run_row_shows_the_command(reproduced):
    root = reproduced[0]
    lines = (root / "report.md").read_text().splitlines()
    row = next(ln for ln in lines if ln.startswith("| Future-skill histogram"))
    assert f"— run: python train_actions.py --preset tiny --method histogram --seed 0 --runs {root.parent}" in row
    missing = metrics(root)["missing"]
    assert missing["planner interactive"].startswith("python train_planner.py --preset tiny --queries interactive")


def test_empty_folder_says_what_to_run(tmp_path):
    with pytest.raises(SystemExit, match=r"nothing to evaluate in .*: run python evaluate.py --preset tiny "
                                         r"--reproduce --runs"):
        evaluate.main(["--preset", "tiny", "--runs", str(tmp_path), "--device", "cpu"])
    (tmp_path / "tiny" / "base").mkdir(parents=True)                  # a folder without runs: the same
    with pytest.raises(SystemExit, match="nothing to evaluate"):
        evaluate.main(["--preset", "tiny", "--runs", str(tmp_path), "--device", "cpu"])


@pytest.mark.parametrize("folder,section,field,value", [
    ("actions/phaseplan/seed0", "model", "H", 8),
    ("planner", "dataset", "fingerprint", "0123456789abcdef"),
    ("actions/original/seed0", "script", "preset", "default")])
def test_mixed_configurations_are_refused(folder, section, field, value, reproduced, tmp_path):
    root = tmp_path / "tiny"
    shutil.copytree(reproduced[0], root)
    config = json.loads((root / folder / "config.json").read_text())
    config[section][field] = value
    (root / folder / "config.json").write_text(json.dumps(config))
    with pytest.raises(SystemExit, match=rf"{folder} was made with {section}.{field} = {value!r}, but .*split.json"):
        evaluate.main(["--preset", "tiny", "--runs", str(tmp_path), "--device", "cpu"])
