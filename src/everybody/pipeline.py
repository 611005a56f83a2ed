"""Photos to meshes in one call: detect, fit, then per-person outputs and a report.

``fit_photos(inputs, OUT)`` writes::

    OUT/dataset/        the detections, a FORMAT.md dataset (``everybody.photos``)
    OUT/fits/           the fits (FORMAT.md fit directory)
    OUT/meshes/         one mesh per person (metres, Y up; ``everybody.viz.person``)
    OUT/pictures/       overlay on the photo, front and side views, part masks
    OUT/measurements.json, OUT/measurements.csv, OUT/report.html

Every stage resumes: photos already detected and people already fitted are skipped.
While the detector runs, this process loads what the fit and the outputs need (the regressor,
both Anny meshes, the warp kernels, the mesh and geometry libraries). On Linux the detector runs
in a forked child process with one torch thread (as PyTorch's DataLoader workers do), so the
two overlap on two cores; a thread could not, as both are mostly Python under one interpreter
lock. Elsewhere, with ``FORK_DETECTION = False``, in a process that runs other Python threads, or
where MediaPipe is already loaded (its native state does not survive a fork), the detector runs
in a thread beside them.
The child reports its result as JSON through a pipe; its errors are raised here.
"""

from __future__ import annotations

import builtins
import json
import os
import signal
import sys
import threading
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import torch

from everybody import regressor as reg
from everybody.body.anny import load_anny
from everybody.data import Dataset
from everybody.detect import MissingExtra
from everybody.fit.config import FitConfig
from everybody.fit.run import fit_dataset
from everybody.photos import PhotoConfig, detect_photos
from everybody.render import hard, soft
from everybody.viz.person import write_person_outputs
from everybody.viz.report import write_report
from everybody.viz.table import format_measurements_table

__all__ = ["fit_photos", "DATASET_SUBDIR"]

DATASET_SUBDIR = "dataset"
FORK_DETECTION = sys.platform.startswith("linux") and hasattr(os, "fork")  # see the module docstring


def fit_photos(
    inputs: Sequence[str | os.PathLike[str]],
    out_dir: str | os.PathLike[str],
    fit_config: FitConfig | None = None,
    photo_config: PhotoConfig | None = None,
    *,
    regressor: torch.nn.Module | None = None,
    batch_size: int = 32,
    device: str = "cpu",
    mesh_format: str = "obj",
    height_m: float | None = None,
    limit: int | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Detect every person in ``inputs`` (photos and/or folders), fit each, write the outputs.

    Returns ``{"detect": detect_photos' stats, "fit": the fit summary, "people": per-person
    output rows, "table": the measurements as text, "report": path of report.html, "seconds":
    wall time of each stage}``.
    """
    out = Path(out_dir)
    data_dir = out / DATASET_SUBDIR
    cfg = fit_config or FitConfig()
    t0 = time.perf_counter()
    child = _ForkedDetection(inputs, data_dir, photo_config, progress) if _fork_is_safe() else None
    if child is not None:
        try:
            regressor = _prefetch(cfg, device, regressor)
        except BaseException:
            child.kill()
            raise
        stats = child.result()
    else:
        with ThreadPoolExecutor(1, thread_name_prefix="prefetch") as pool:
            loaded = pool.submit(_prefetch, cfg, device, regressor)
            stats = detect_photos(inputs, data_dir, photo_config, progress=progress)
            regressor = loaded.result()
    t1 = time.perf_counter()
    if len(Dataset(data_dir)) == 0:
        summary: dict[str, Any] = {"method": cfg.method, "items": []}
    else:
        summary = fit_dataset(data_dir, out, cfg, regressor=regressor, batch_size=batch_size, device=device,
                              progress=progress, limit=limit)  # fmt: skip
    t2 = time.perf_counter()
    rows = write_person_outputs(data_dir, out, out, mesh_format=mesh_format, height_m=height_m, progress=progress)
    report = write_report(rows, out)
    t3 = time.perf_counter()
    seconds = {"detect": t1 - t0, "fit": t2 - t1, "outputs": t3 - t2}
    return {"detect": stats, "fit": summary, "people": rows, "table": format_measurements_table(rows),
            "report": str(report), "seconds": {k: round(v, 3) for k, v in seconds.items()}}  # fmt: skip


def _fork_is_safe() -> bool:
    """Fork the detector only where ``FORK_DETECTION`` allows it, from a process running no other
    Python thread (a forked child gets only the calling thread, and locks held by the others stay
    locked), and where MediaPipe has not been loaded yet: its native threads and state do not
    survive a fork (the child aborts). Otherwise the thread path is used; once MediaPipe is
    loaded, detecting in this process costs no import anyway."""
    return FORK_DETECTION and threading.active_count() == 1 and "mediapipe" not in sys.modules


class _ForkedDetection:
    """``detect_photos`` in a forked child process; ``result()`` waits for it and returns its
    statistics, or raises the child's error as the nearest class that exists in this process
    (``MissingExtra``, or a built-in one: a ``DataError`` comes back as a ``ValueError``, with its
    one-line message)."""

    def __init__(self, inputs: Sequence[str | os.PathLike[str]], data_dir: Path, config: PhotoConfig | None,
                 progress: bool) -> None:  # fmt: skip
        sys.stdout.flush()
        sys.stderr.flush()  # else the child would write the parent's buffered output again
        self._read, write = os.pipe()
        self.pid = os.fork()
        if self.pid == 0:  # the child: detect, report, leave without the parent's exit handlers
            os.close(self._read)
            code = 0
            try:
                torch.set_num_threads(1)
                msg: dict[str, Any] = {"stats": detect_photos(inputs, data_dir, config, progress=progress)}
            except BaseException as e:  # reported to the parent, which raises it
                msg, code = {"error": [c.__name__ for c in type(e).__mro__], "message": str(e)}, 1
            try:
                with os.fdopen(write, "w", encoding="utf-8") as f:
                    f.write(json.dumps(msg, default=str))
                sys.stdout.flush()
                sys.stderr.flush()
            finally:
                os._exit(code)
        os.close(write)

    def kill(self) -> None:
        """Stop the child (this process failed before it needed the detections)."""
        try:
            os.kill(self.pid, signal.SIGTERM)
            os.waitpid(self.pid, 0)
        except OSError:
            pass
        os.close(self._read)

    def result(self) -> dict[str, Any]:
        with os.fdopen(self._read, "r", encoding="utf-8") as f:
            text = f.read()
        _, status = os.waitpid(self.pid, 0)
        try:
            msg = json.loads(text)
        except ValueError:
            raise RuntimeError(f"detection: the detector process ended without a result (wait status {status})") from None
        if "stats" in msg:
            return msg["stats"]
        names, message = msg.get("error") or ["Exception"], msg.get("message", "")
        if "KeyboardInterrupt" in names:
            raise KeyboardInterrupt
        for name in names:  # the nearest class of the child's error that exists here: ours or a built-in one
            cls = MissingExtra if name == "MissingExtra" else getattr(builtins, name, None)
            if isinstance(cls, type) and issubclass(cls, Exception) and cls is not Exception:
                raise cls(message)
        raise RuntimeError(f"detection: {names[0]}: {message}")


def _prefetch(cfg: FitConfig, device: str, regressor: torch.nn.Module | None) -> torch.nn.Module | None:
    """Load the warp kernels and, for the default Anny setting, the shipped regressor (unless one
    is given or ``cfg.checkpoint`` names another) and the fit's and outputs' Anny meshes into this
    process's caches, and import what the outputs use (trimesh, scipy's hulls and graphs: about
    0.6 s); returns the regressor to fit with (None: ``fit_dataset`` loads it from ``cfg``)."""
    import scipy.sparse.csgraph  # noqa: F401  - measure: the cuts' loops
    import scipy.spatial  # noqa: F401  - measure: convex hulls
    import trimesh  # noqa: F401  - viz.mesh_io: the mesh files

    soft.kernel_unavailable(torch.device(device))
    hard.kernel_unavailable(torch.device(device))
    if cfg.body_model != "anny":
        return regressor
    net = regressor if regressor is not None or cfg.checkpoint else reg.load_default(device=device)
    body = load_anny(topology=cfg.loss_topology, device=device)
    body.full()
    return net
