"""reproduce.py and evaluate.py on the tiny preset (paper Sec. 3.2, 4): the reproduction of every
method and study, the report and its files, Table 1's Ours-P = Original, spreads over seeds and
noise draws, shared noise, predictions.npz, missing runs, the tables written into a docs file,
bad input."""

import json
import math
import shutil
import statistics

import numpy as np
import pytest
import torch

import data
import evaluate
import phaseplan as pp
import reproduce
import train_actions
import trainer


def metrics(root):
    return json.loads((root / "metrics.json").read_text(), parse_constant=lambda c: pytest.fail(f"{c} in JSON"))


def test_reproduce_writes_report_metrics_and_plots(reproduced):
    root, stdout = reproduced
    stage1, methods = 2 + 2 + 1, len(pp.METHODS)  # base, planner, 2 planner ablations, planner_histogram; methods
    assert f"[{stage1}/{stage1}]" in stdout and f"[{methods}/{methods}]" in stdout and "Table 1" in stdout
    for name in ("report.md", "metrics.json", "accuracy_vs_horizon.png", "confusion_planner.png", "examples.png"):
        assert (root / name).stat().st_size > 0, name
    report = (root / "report.md").read_text()
    assert "![examples.png](examples.png)" in report and "| PhasePlan " in report
    m = metrics(root)
    assert set(m["timings"]) >= {"dataset", "base", "planner", "actions/phaseplan/seed0"}
    full = m["windows"]["full"]
    assert full == m["planner"]["full"]["windows"] == m["actions"]["original"]["per_seed"]["0"]["windows"] > 0


def test_a_finished_base_is_reused_whatever_pretraining_made_it(tmp_path):
    """The released base was made by two pretrainings (the second with --init), so a reproduction's
    plain pretrain.py would refuse it as another run: a finished base is reused, a missing one trained."""
    stage = trainer.StageConfig(preset="tiny", runs=str(tmp_path))
    assert list(reproduce.base_job(stage, [])) == ["base"]
    base = trainer.base_folder(stage)
    base.mkdir(parents=True)
    (base / "weights.pt").write_bytes(b"")
    assert list(reproduce.base_job(stage, [])) == ["base"]  # an interrupted pretraining goes on
    (base / "summary.json").write_text("{}")
    assert reproduce.base_job(stage, []) == {}


def test_heldout_keeps_only_a_method_that_beats_phaseplan_there(reproduced):
    """reproduce.study_heldout: this project's Table 1 methods trained and scored on held-out training
    episodes (never the validation split); kept exactly where their joint MAE is below PhasePlan's."""
    h = json.loads((reproduced[0] / "heldout.json").read_text())
    assert set(h["rows"]) == {pp.PROPOSED, *evaluate.TABLE1_OWN}
    assert h["scored_on"]["what"].startswith("held-out training episodes")
    split = json.loads((reproduced[0] / "split.json").read_text())
    assert not set(h["scored_on"]["episodes"]) & set(split["val"])
    ref = h["rows"][pp.PROPOSED]["joint_mae"][0]
    assert h["kept"] == [m for m in evaluate.TABLE1_OWN if h["rows"][m]["joint_mae"][0] < ref]


def test_ours_p_row_equals_original_exactly(reproduced):
    m = metrics(reproduced[0])["actions"]
    assert m["ours_p"]["mean_spread"] == m["original"]["mean_spread"]
    assert m["ours_p"]["mean_spread_seeds_draws"] == m["original"]["mean_spread_seeds_draws"]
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
        x = [m["per_draw"][s][d][key] for s in ("0", "1") for d in ("0", "1", "2")]  # 2 seeds x 3 draws
        assert m["mean_spread_seeds_draws"][key] == pytest.approx([statistics.mean(x), statistics.stdev(x)])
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
    # three draws, one after the other: the tensors of seeds noise_seed, noise_seed + 1, noise_seed + 2
    N = metrics(root)["windows"]["full"]
    draws = first.reshape(3, N, *first.shape[1:])
    for d in range(3):
        assert torch.equal(draws[d], torch.randn(draws[d].shape, generator=torch.Generator().manual_seed(d)))
    assert not torch.equal(draws[0], draws[1])


def test_spread_over_seeds_and_noise_draws_is_the_sample_std(reproduced):
    """One seed x 3 noise draws: Table 1's mean ± spread is the sample std over the 3 draws, and
    the first draw is what per_seed (and the recorded checksums) hold."""
    m = metrics(reproduced[0])
    assert m["eval_config"]["noise_draws"] == 3 and m["eval_config"]["noise_seed"] == 0
    report = (reproduced[0] / "report.md").read_text()
    for method, r in m["actions"].items():
        assert r["noise_seeds"] == [0, 1, 2] and list(r["per_draw"]["0"]) == ["0", "1", "2"]
        for key in evaluate.ACTION_COLUMNS:
            x = [r["per_draw"]["0"][d][key] for d in ("0", "1", "2")]
            assert r["mean_spread_seeds_draws"][key] == pytest.approx([statistics.mean(x), statistics.stdev(x)])
            assert x[0] == r["per_seed"]["0"][key] and r["mean_spread"][key] == [x[0], 0.0]
        assert r["mean_spread_seeds_draws"]["joint_mae"][1] > 0, method  # the draws do differ
    mean, spread = m["actions"][pp.PROPOSED]["mean_spread_seeds_draws"]["joint_mae"]
    row = next(ln for ln in report.splitlines() if ln.startswith(f"| {pp.METHODS[pp.PROPOSED].title} "))
    assert f"{mean:.6f} ± {spread:.6f}" in row
    assert "× 3 flow-noise draws" in report and "over every (training seed, noise draw) result" in report


def test_predictions_npz_recompute_metrics_json(reproduced):
    """Every evaluated run folder holds its validation predictions; metrics.py recomputes from them
    exactly the numbers of metrics.json."""
    root, m = reproduced[0], metrics(reproduced[0])
    N, H = m["windows"]["full"], 16
    for name, (folder, shuffled, _, _) in evaluate.PLANNERS.items():
        path = evaluate.predictions_file(root / folder, shuffled)
        with np.load(path) as f:
            assert f["p"].shape == (N, H, 4) and f["phase"].shape == f["valid"].shape == (N, H)
            assert ("perm" in f.files) == shuffled and "actions" not in f.files
        again = evaluate.jsonable(evaluate.metrics_from_predictions(path)["phase"])
        assert again == {k: v for k, v in m["planner"][name].items() if k not in ("run", "shuffled_rgb")}, name
    for method in pp.METHOD_TABLE:
        path = root / "actions" / method.name / "seed0" / "predictions.npz"
        with np.load(path) as f:
            assert f["actions"].shape == (3, N, H, 8) and f["target"].shape == (N, H, 8)
            assert f["noise_seeds"].tolist() == [0, 1, 2] and f["full"].all() and f["hand"].tolist() == [7]
            assert set(np.unique(f["target"][..., 7])) <= {0.0, 1.0}  # unnormalized: the hand command is 0/1
            assert len({(e, t) for e, t in zip(f["episode"], f["frame"])}) == N  # one window per (episode, t)
            assert ("p" in f.files) == (method.name in evaluate.WITH_PLANNER)
        again = evaluate.jsonable(evaluate.metrics_from_predictions(path))
        r = m["actions"][method.name]
        assert again["actions"] == r["per_draw"]["0"], method.name
        if "phase" in again:
            assert {f"planner_{k}": again["phase"][k] for k in evaluate.PLANNER_KEYS} == {
                k: v for k, v in r["per_seed"]["0"].items() if k.startswith("planner_")
            }
    assert not list(root.rglob("*.npz.tmp"))  # written through a rename


def test_report_names_the_new_planner_columns_and_the_oracle_input(reproduced):
    m, report = metrics(reproduced[0]), (reproduced[0] / "report.md").read_text()
    full = m["planner"]["full"]
    assert full["timing_coverage"] == full["timing_windows"] / full["transition_windows"]
    cells = lambda ln: [c.strip() for c in ln.split("|")]  # noqa: E731
    header = cells(next(ln for ln in report.splitlines() if ln.startswith("| Planner ")))
    row = cells(next(ln for ln in report.splitlines() if ln.startswith(f"| {evaluate.PLANNER_LABELS['full']} ")))
    shown = dict(zip(header, row))
    assert shown["transition type (cross-phase)"] == evaluate.pct(full["transition_type_accuracy"])
    assert shown["transition type (all windows)"] == evaluate.pct(full["transition_type_accuracy_all"])
    assert shown["timing coverage"] == evaluate.pct(full["timing_coverage"])
    for method in pp.METHOD_TABLE:  # the row of a method that reads the labels says so
        says = "(reads the ground-truth future labels)" in evaluate.TITLE[method.name]
        assert says == method.needs_ground_truth, method.name
        if method.needs_ground_truth:
            assert f"| {evaluate.TITLE[method.name]} " in report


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
        match=r"nothing to evaluate in .*: run python reproduce.py --preset tiny --runs",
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


def test_knob_sweep_scores_on_held_out_training_episodes_and_table1_uses_the_choice(reproduced):
    root = reproduced[0]
    knobs = json.loads((root / "knobs.json").read_text())
    split, held = (json.loads((r / "split.json").read_text()) for r in (root, root / "holdout"))
    assert knobs["scored_on"]["episodes"] == held["val"]
    assert not set(held["val"]) & set(split["val"]) and set(held["val"]) <= set(split["train"])
    assert sorted(held["train"] + held["val"]) == sorted(split["train"])
    assert set(knobs["methods"]) == {m.name for m in pp.METHOD_TABLE if m.knob}
    for m, r in knobs["methods"].items():
        scores = {float(v): s["joint_mae"] for v, s in r["scores"].items()}
        assert set(scores) == set(pp.KNOB_VALUES) and r["chosen"] == min(scores, key=scores.get)
        config = json.loads((root / "actions" / m / "seed0" / "config.json").read_text())
        assert config["model"][pp.METHODS[m].knob] == r["chosen"]  # Table 1's run trained at the choice
        # the score is the held-out run's own predictions, recomputed
        name = f"{m}-{r['knob']}-{r['chosen']:g}"
        again = evaluate.metrics_from_predictions(root / "holdout" / "actions" / name / "seed0" / "predictions.npz")
        assert np.mean([x["joint_mae"] for x in again["actions"].values()]) == scores[r["chosen"]]
    assert "Knob sweep" in (root / "report.md").read_text() and "**" in (root / "knobs.md").read_text()


def test_adaptation_data_study_gaps_are_paired_differences(reproduced, tmp_path):
    shutil.copytree(reproduced[0], tmp_path / "tiny")
    root = tmp_path / "tiny"
    argv = ["--preset", "tiny", "--runs", str(tmp_path), "--device", "cpu", "--seeds", "1", "--sizes", "2,99"]
    res = reproduce.main([*argv, "--study", "adaptation-data"])
    split, part = (json.loads((r / "split.json").read_text()) for r in (root, root / "train2"))
    assert res["sizes"] == [2, len(split["train"])]  # sizes beyond the split are dropped; the whole split last
    assert part["train"] == split["train"][:2] and part["val"] == split["val"]
    for row, r in zip(res["rows"], (root / "train2", root)):
        pred = {
            m: evaluate.metrics_from_predictions(r / "actions" / m / "seed0" / "predictions.npz")["actions"]
            for m in ("original", "phaseplan")
        }
        for k in ("joint_mae", "hand_accuracy"):
            gaps = [pred["phaseplan"][z][k] - pred["original"][z][k] for z in pred["original"]]
            assert row[f"gap.{k}"][0] == pytest.approx(np.mean(gaps), abs=1e-12)
            assert row[f"gap.{k}"][1] == pytest.approx(np.std(gaps, ddof=1), abs=1e-12)
    assert (root / "adaptation_data.png").stat().st_size > 0 and "gap" in (root / "adaptation_data.md").read_text()
    with pytest.raises(SystemExit, match="--sizes"):
        reproduce.main([*argv[:-1], "ten", "--study", "adaptation-data"])


@pytest.mark.parametrize(
    "argv, studies",
    [
        ([], ["study_adaptation_data", "study_design"]),
        (["--sizes", ""], ["study_design"]),
        (["--base-data", "task", "--sizes", ""], []),  # the design studies are the default base's
        (["--base-data", "task"], ["study_adaptation_data"]),
    ],
)
def test_a_reproduction_ends_with_the_studies_its_regime_has(argv, studies):
    cfg = reproduce.parse_config(["--preset", "tiny", *argv])
    assert [f.__name__ for f in reproduce.closing_studies(cfg)] == studies


def test_no_knob_sweep_without_a_method_that_has_a_knob(tmp_path):
    cfg = reproduce.parse_config(["--preset", "tiny", "--runs", str(tmp_path), "--methods", "original,phaseplan"])
    assert reproduce.sweep_knobs(cfg) == {"methods": {}} and not any(tmp_path.iterdir())


def test_design_study_compares_weighted_and_plain_phaseplan_on_the_same_draws(reproduced):
    root = reproduced[0]
    res = json.loads((root / "design_studies.json").read_text())["inverse_frequency"]
    for variant, folder in (("without", "phaseplan"), ("with", "phaseplan-ipf")):
        pred = evaluate.metrics_from_predictions(root / "actions" / folder / "seed0" / "predictions.npz")["actions"]
        for k in ("release_hand_accuracy", "joint_mae"):
            values = [x[k] for x in pred.values()]
            assert res["rows"][variant][k] == pytest.approx([np.mean(values), np.std(values, ddof=1)], abs=1e-12)
    config = json.loads((root / "actions" / "phaseplan-ipf" / "seed0" / "config.json").read_text())
    assert config["script"]["phase_weighting"] == "inverse_frequency" and len(res["phase_weights"]) == 4
    assert "Design studies" in (root / "report.md").read_text()


def test_box_supervision_study_measures_both_planners_on_the_same_windows(reproduced):
    root = reproduced[0]
    box = json.loads((root / "design_studies.json").read_text())["box_supervision"]
    for variant in ("without", "with"):
        shares = [r["attention_share"] for r in box["planners"][variant]["per_seed"]]
        assert len(shares) == len(box["seeds"]) and all(0 < x < 1 for x in shares)
        assert box["planners"][variant]["attention_share"][0] == pytest.approx(np.mean(shares), abs=1e-12)
    for s in box["seeds"]:
        config = json.loads((root / f"planner-box-seed{s}" / "config.json").read_text())["script"]
        assert config["box_weight"] == reproduce.BOX_WEIGHT and config["seed"] == s
        summary = json.loads((root / f"planner-box-seed{s}" / "summary.json").read_text())
        assert summary["val"]["val_box_share"] == pytest.approx(
            box["planners"]["with"]["per_seed"][s]["attention_share"], abs=1e-6
        )
    pred = evaluate.metrics_from_predictions(root / "actions" / "phaseplan-box" / "seed0" / "predictions.npz")[
        "actions"
    ]
    values = [x["joint_mae"] for x in pred.values()]
    assert box["actions"]["with"]["joint_mae"] == pytest.approx([np.mean(values), np.std(values, ddof=1)], abs=1e-12)
    assert (root / "attention_maps.png").stat().st_size > 0
    assert "attention inside boxes" in (root / "design_studies.md").read_text()


@pytest.mark.parametrize("script", [evaluate, reproduce])
@pytest.mark.parametrize("flag", ["--noise-seed", "--shuffle-seed"])
def test_a_negative_noise_or_shuffle_seed_is_refused_before_anything_is_written(script, flag, tmp_path):
    with pytest.raises(SystemExit, match=rf"^error: {flag} must be >= 0, got -1$"):
        script.main(["--preset", "tiny", "--runs", str(tmp_path), "--device", "cpu", flag, "-1"])
    assert not any(tmp_path.iterdir())


def docs_file(path, blocks):
    """A docs file: prose around a <!-- evaluate.py:NAME --> block per item NAME: content of `blocks`."""
    parts = ["# Results\n\nProse before the tables, kept.\n"]
    for n, content in blocks.items():
        parts.append(f"\n## {n}\n\n<!-- evaluate.py:{n} -->\n{content}\n<!-- /evaluate.py:{n} -->\n\nkept: {n}\n")
    path.write_text("".join(parts) + "\nThe end.\n")
    return path


def test_docs_blocks_get_the_fresh_tables_and_the_rest_of_the_file_stays(reproduced, tmp_path):
    root = tmp_path / "tiny"
    shutil.copytree(reproduced[0], root)
    blocks = ["table1", "planner", "knobs", "design_studies"]
    doc = docs_file(tmp_path / "results.md", dict.fromkeys(blocks, "a stale table"))
    argv = ["--preset", "tiny", "--runs", str(tmp_path), "--device", "cpu", "--docs", str(doc)]
    res = evaluate.main(argv)
    tables = {
        "table1": evaluate.table1(res),
        "planner": evaluate.planner_tables(res)[0],
        "knobs": (root / "knobs.md").read_text().strip(),
        "design_studies": (root / "design_studies.md").read_text().strip(),
    }
    expected = docs_file(tmp_path / "expected.md", tables).read_text()
    assert doc.read_text() == expected
    report = (root / "report.md").read_text()
    assert all(t in report for t in tables.values()) and "| PhasePlan " in tables["table1"]
    evaluate.main(argv)  # again: the blocks are replaced, not appended to
    assert doc.read_text() == expected


def test_each_regime_checks_and_rewrites_only_its_own_docs_blocks(tmp_path):
    blocks = {"table1": "the mixture's table", "knobs": "the mixture's sweep", "taskbase_table1": "a stale table"}
    doc = docs_file(tmp_path / "results.md", blocks)
    root = tmp_path / "runs"
    root.mkdir()  # no knobs.md here: only the mixture regime's knobs block needs one
    assert evaluate.docs_blocks(doc, root, evaluate.DOCS_PREFIX["task"]) == list(blocks)
    with pytest.raises(evaluate.StageError, match=r"the block knobs needs .*knobs\.md"):
        evaluate.docs_blocks(doc, root, evaluate.DOCS_PREFIX["mixture"])
    evaluate.write_docs(doc, {"taskbase_table1": "the task-fitted table"})
    expected = docs_file(tmp_path / "expected.md", blocks | {"taskbase_table1": "the task-fitted table"})
    assert doc.read_text() == expected.read_text()


@pytest.mark.parametrize(
    "text,error",
    [
        ("# Results\n\nno block at all\n", "needs blocks"),
        ("<!-- evaluate.py:table1 -->\nnever closed\n", "needs blocks"),
        ("<!-- evaluate.py:table1 -->\n<!-- evaluate.py:planner -->\n<!-- /evaluate.py:planner -->\n", "needs blocks"),
        ("<!-- evaluate.py:tabel1 -->\n<!-- /evaluate.py:tabel1 -->\n", "no table tabel1"),
    ],
)
def test_a_docs_file_without_its_blocks_is_refused_before_anything_is_written(text, error, tmp_path):
    doc = tmp_path / "results.md"
    doc.write_text(text)
    for script in (evaluate, reproduce):
        with pytest.raises(SystemExit, match=error) as err:
            script.main(["--preset", "tiny", "--runs", str(tmp_path / "runs"), "--device", "cpu", "--docs", str(doc)])
        assert "\n" not in str(err.value) and str(doc) in str(err.value)
    assert doc.read_text() == text and [p.name for p in tmp_path.iterdir()] == ["results.md"]
    with pytest.raises(SystemExit, match="no such file"):
        evaluate.main(["--preset", "tiny", "--runs", str(tmp_path), "--docs", str(tmp_path / "none.md")])


def test_a_docs_block_of_a_study_not_run_is_refused_before_anything_is_written(reproduced, tmp_path):
    root = tmp_path / "tiny"
    shutil.copytree(reproduced[0], root)
    for name in ("knobs.md", "report.md", "metrics.json"):
        (root / name).unlink()
    npz = root / "planner" / "predictions.npz"
    stamp = npz.stat().st_mtime_ns
    doc = docs_file(tmp_path / "results.md", {"table1": "", "knobs": ""})
    text = doc.read_text()
    with pytest.raises(SystemExit, match=r"the block knobs needs .*knobs\.md, which is missing"):
        evaluate.main(["--preset", "tiny", "--runs", str(tmp_path), "--device", "cpu", "--docs", str(doc)])
    assert doc.read_text() == text and not (root / "report.md").exists() and not (root / "metrics.json").exists()
    assert npz.stat().st_mtime_ns == stamp


def test_the_evaluation_reads_the_speed_from_the_views_not_the_boxes(reproduced):
    """Table 1's chunks come from what the policy sees: the estimator's belt speed from the head views at t and
    t - history (the windows built with the run's history), never the boxes' speed the windows carry for
    training; a window set built with another history is read with the run's."""
    run = trainer.load_run(reproduced[0] / "actions" / "phaseplan" / "seed0")
    demos, ids, k = data.load_demonstrations(reproduced[0] / "dataset"), trainer.instruction_ids(run.model.cfg), 2
    assert run.model.cfg.history != k
    ds = data.WindowDataset(demos, [0], run.normalizer, run.model.cfg.H, ids, full_only=True, history=k)
    cfg, noise = evaluate.EvalConfig(batch_size=4), torch.randn(len(ds), run.model.cfg.H, run.model.cfg.d_a)
    got = evaluate.infer(run.model, ds, cfg, "cpu", noise)["actions"]
    items = [ds.with_history(run.model.cfg.history)[n] for n in range(len(ds))]
    batch = trainer.collate(items)
    with torch.no_grad():
        from_views = run.model.sample_actions(batch, noise=noise).double().numpy()
        told = run.model.sample_actions({**batch, "speed": torch.stack([it["speed"] for it in items])}, noise=noise)
    np.testing.assert_allclose(got, from_views, atol=1e-5)
    assert not np.allclose(got, told.double().numpy(), atol=1e-4)
