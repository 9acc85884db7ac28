"""Shared test setup: offscreen rendering and the repository root on sys.path."""

import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")  # must be set before anything imports mujoco
os.environ.setdefault("OMP_NUM_THREADS", "1")  # the tiny models run fastest on one thread
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))


import shutil  # noqa: E402
import subprocess  # noqa: E402

import pytest  # noqa: E402

import tiny_checksums  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def reproduced(tmp_path_factory):
    """One reproduction on the tiny preset in a fresh process (dataset, base, every planner, every
    method x seed 0: tests/tiny_checksums.py's command), shared by the evaluation, rollout and
    layout tests. Returns (<runs>/tiny, the command's stdout)."""
    runs = tmp_path_factory.mktemp("eval_runs")
    cmd = [sys.executable, *tiny_checksums.COMMAND, "--runs", str(runs)]
    out = subprocess.run(
        cmd, cwd=REPO, env={**os.environ, "OMP_NUM_THREADS": "1"}, capture_output=True, text=True, timeout=600
    )
    assert out.returncode == 0, out.stderr[-3000:]
    return runs / "tiny", out.stdout


@pytest.fixture(scope="session")
def dataset(tmp_path_factory):
    """The tiny dataset, recorded once per session in a fresh process (its worker pool then
    forks a process without torch threads or renderers from earlier tests)."""
    root = tmp_path_factory.mktemp("tiny") / "dataset"
    code = f"import data; data.generate_dataset({str(root)!r}, data.PRESETS['tiny'], progress=False)"
    subprocess.run([sys.executable, "-c", code], cwd=REPO, check=True, timeout=300)
    return root


@pytest.fixture(scope="session")
def mixture(tmp_path_factory):
    """The tiny pretraining mixture, recorded once per session in a fresh process. A test that
    pretrains a base in a run root of its own copies it in with `with_mixture` rather than
    recording the same ten episodes again (pretrain.py records one only where none is)."""
    root = tmp_path_factory.mktemp("tiny_mixture") / "mixture"
    code = f"import data; data.generate_dataset({str(root)!r}, data.PRESETS['tiny'], progress=False, mixture=True)"
    subprocess.run([sys.executable, "-c", code], cwd=REPO, check=True, timeout=300)
    return root


def with_mixture(runs, mixture, preset="tiny"):
    """`runs`, with the session's tiny mixture at <runs>/<preset>/mixture, where pretrain.py looks."""
    shutil.copytree(mixture, Path(runs) / preset / "mixture")
    return Path(runs)


@pytest.fixture
def nan_at_step_6(monkeypatch):
    """The training loss turns NaN at the 6th step of the next stage run in this process."""
    import trainer

    real_forward, calls = trainer.StageLoss.forward, []

    def forward(self, batch, generator=None):
        out = real_forward(self, batch, generator)
        calls.append(1)
        return {**out, "loss": out["loss"] * float("nan")} if len(calls) == 6 else out

    monkeypatch.setattr(trainer.StageLoss, "forward", forward)
    return real_forward
