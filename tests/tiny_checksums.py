"""Checksums of every stage's tiny-preset outputs: the weights of every run and the numbers
of evaluate.py's metrics.json, for one full reproduction (reproduce.py: all methods, seed 0, the planner
ablations). Refactoring must leave them bit-identical on the same machine; each entry of the
record lists the machine kinds that produced its checksums.

Usage:
    python tests/tiny_checksums.py RUNS_DIR            # reproduce into RUNS_DIR, print the checksums as JSON
    python tests/tiny_checksums.py RUNS_DIR --write    # ... and record them in tests/tiny_checksums.json
                                                       #     (under this machine kind, replacing what it had)

tests/test_layout.py compares a fresh reproduction with the entry that lists the machine kind and
torch build it runs on, when the record has one.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import subprocess
import sys
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
RECORD = Path(__file__).with_name("tiny_checksums.json")
COMMAND = ["reproduce.py", "--preset", "tiny", "--device", "cpu", "--seeds", "1"]


def machine() -> dict:
    """What decides whether float results can be bit-identical: CPU model (one marketing name, e.g. "AMD EPYC",
    covers generations whose vector units round differently, so its family and model number too), torch build,
    threads."""
    info = {}
    if Path("/proc/cpuinfo").is_file():
        for ln in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = ln.partition(":")
            info.setdefault(key.strip(), value.strip())
    cpu = info.get("model name", platform.processor())
    kind = {"cpu_family": info.get("cpu family", ""), "cpu_model": info.get("model", "")}
    return {"cpu": cpu, **kind, "torch": torch.__version__, "python": platform.python_version(), "threads": 1}


def numbers(x, prefix=""):
    """Every number of a metrics.json, flattened to {path: value} (timings and paths left out)."""
    if isinstance(x, dict):
        return {
            k: v
            for key, val in x.items()
            if key not in ("timings", "root", "eval_config", "dataset", "missing")
            for k, v in numbers(val, f"{prefix}{key}.").items()
        }
    if isinstance(x, list):
        return {k: v for i, val in enumerate(x) for k, v in numbers(val, f"{prefix}{i}.").items()}
    return {prefix[:-1]: x} if isinstance(x, (int, float)) and not isinstance(x, bool) or x is None else {}


def reproduce(runs: Path) -> Path:
    """The command above into `runs`; returns <runs>/tiny."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    subprocess.run(
        [sys.executable, *COMMAND, "--runs", str(runs)],
        cwd=REPO,
        env=env,
        check=True,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        timeout=900,
    )
    return runs / "tiny"


def recorded() -> list[dict]:
    """The record's entries: {"machines": [machine(), ...], "weights": ..., "metrics": ...}."""
    return json.loads(RECORD.read_text()) if RECORD.is_file() else []


def record(result: dict) -> list[dict]:
    """The record with summarize()'s result filed under its machine: added to the entry with the
    same checksums, or a new entry; the machine leaves any other entry (emptied ones are dropped)."""
    here, sums = result["machine"], {k: v for k, v in result.items() if k != "machine"}
    entries = [dict(e, machines=[m for m in e["machines"] if m != here]) for e in recorded()]
    same = next((e for e in entries if {k: v for k, v in e.items() if k != "machines"} == sums), None)
    if same is None:
        entries.append(same := {"machines": [], **sums})
    same["machines"].append(here)
    return [e for e in entries if e["machines"]]


def summarize(root: Path) -> dict:
    """Checksums of the weights of every run under root and of metrics.json's numbers."""
    weights = {}
    for f in sorted(root.rglob("weights.pt")):
        state = torch.load(f, map_location="cpu", weights_only=True)
        h = hashlib.sha256()
        for k in sorted(state):
            h.update(k.encode() + state[k].contiguous().numpy().tobytes())
        weights[str(f.parent.relative_to(root))] = h.hexdigest()[:20]
    metrics = numbers(json.loads((root / "metrics.json").read_text()))
    digest = hashlib.sha256(json.dumps(metrics, sort_keys=True).encode()).hexdigest()[:20]
    return {
        "machine": machine(),
        "command": " ".join(COMMAND),
        "weights": weights,
        "metrics_sha256": digest,
        "metrics": metrics,
    }


if __name__ == "__main__":
    result = summarize(reproduce(Path(sys.argv[1])))
    print(json.dumps({k: v for k, v in result.items() if k != "metrics"}, indent=1))
    if "--write" in sys.argv:
        RECORD.write_text(json.dumps(record(result), indent=1) + "\n")
