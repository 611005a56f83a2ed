"""Shared by the benchmark scripts that run ``everybody`` commands as subprocesses, one thread each."""

from __future__ import annotations

import os
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
EVERYBODY = [str(REPO / ".venv" / "bin" / "everybody"), "--threads", "1"]


def one_thread_env() -> dict[str, str]:
    """This process's environment with the caches' defaults and one passive OpenMP thread."""
    env = dict(os.environ)
    env.setdefault("ANNY_CACHE_DIR", str(Path.home() / ".cache" / "anny"))
    env.setdefault("EVERYBODY_CACHE", str(Path.home() / ".cache" / "everybody"))
    env.update(OMP_NUM_THREADS="1", OMP_WAIT_POLICY="PASSIVE", MKL_NUM_THREADS="1", EVERYBODY_THREADS="1")
    return env
