"""Shared test setup: offscreen rendering, the repository root on sys.path, and the tiny runs several
test files share (the reproduction, the dataset, the pretraining mixture)."""

import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")  # must be set before anything imports mujoco
os.environ.setdefault("OMP_NUM_THREADS", "1")  # the tiny models run fastest on one thread
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))


import shutil  # noqa: E402
import subprocess  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

import pytest  # noqa: E402

import tiny_checksums  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


class Reproduction:
    """The tiny reproduction (tests/tiny_checksums.py's command) in a process of its own, started as
    soon as collection shows a test that needs it: the tests run on one thread, so it runs on the
    machine's other core meanwhile, and the tests that wait for it run last."""

    proc, root, started = None, None, 0.0
    TIMEOUT_S = 600

    @classmethod
    def start(cls):
        cls.root = Path(tempfile.mkdtemp(prefix="phaseplan_tiny_reproduction_"))
        cmd = [sys.executable, *tiny_checksums.COMMAND, "--runs", str(cls.root / "runs")]
        with open(cls.root / "stdout", "w") as out, open(cls.root / "stderr", "w") as err:
            env = {**os.environ, "OMP_NUM_THREADS": "1"}
            cls.proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=out, stderr=err)
        cls.started = time.monotonic()

    @classmethod
    def stop(cls):
        if cls.proc is not None and cls.proc.poll() is None:
            cls.proc.kill()
            cls.proc.wait()
        if cls.root is not None:
            shutil.rmtree(cls.root, ignore_errors=True)


@pytest.hookimpl(trylast=True)  # after -k / -m have deselected what will not run
def pytest_collection_modifyitems(session, config, items):
    waiting = [it for it in items if "reproduced" in getattr(it, "fixturenames", ())]
    if not waiting or config.option.collectonly:
        return
    ids = {id(it) for it in waiting}
    items[:] = [it for it in items if id(it) not in ids] + waiting
    Reproduction.start()


def pytest_unconfigure(config):
    Reproduction.stop()


@pytest.fixture(scope="session")
def reproduced():
    """One reproduction on the tiny preset in a fresh process (dataset, base, every planner, every
    method x seed 0: tests/tiny_checksums.py's command), shared by the evaluation, rollout and
    layout tests; started at collection (Reproduction). Returns (<runs>/tiny, the command's stdout)."""
    R = Reproduction
    assert R.proc is not None, "the reproduction starts at collection (pytest_collection_modifyitems)"
    try:
        R.proc.wait(timeout=max(1.0, R.TIMEOUT_S - (time.monotonic() - R.started)))
    except subprocess.TimeoutExpired:
        R.proc.kill()
        pytest.fail(f"the tiny reproduction took over {R.TIMEOUT_S} s")
    assert R.proc.returncode == 0, (R.root / "stderr").read_text()[-3000:]
    return R.root / "runs" / "tiny", (R.root / "stdout").read_text()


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
