"""Shared test setup: offscreen rendering and the repository root on sys.path."""

import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")   # must be set before anything imports mujoco
os.environ.setdefault("OMP_NUM_THREADS", "1")  # the tiny models run fastest on one thread
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
