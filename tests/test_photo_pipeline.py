"""``fit_photos`` end to end on a real photo, and its detector process (``pipeline._ForkedDetection``)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest
from PIL import Image

from everybody import pipeline
from everybody.data.photo import PhotoError
from everybody.detect import MissingExtra
from everybody.fit import FitConfig, QStepConfig
from everybody.fit.recover import RecoveryConfig

FAST = FitConfig(p_step=replace(FitConfig().p_step, iters=2), q_step=QStepConfig(iters=2, lr=1e-2),
                 recovery=RecoveryConfig(iters=2))  # fmt: skip


def _photo(tmp_path):
    matplotlib = pytest.importorskip("matplotlib.cbook")
    pytest.importorskip("mediapipe", reason="the photo extra (make test installs it)")
    src = tmp_path / "photos"
    src.mkdir()
    path = matplotlib.get_sample_data("grace_hopper.jpg", asfileobj=False)
    Image.open(path).convert("RGB").save(src / "grace.jpg", quality=92)
    return src


def test_fit_photos_end_to_end(tmp_path, monkeypatch):
    monkeypatch.setattr(pipeline, "FORK_DETECTION", False)  # the detector in a thread (this process)
    src = _photo(tmp_path)
    out = tmp_path / "out"
    res = pipeline.fit_photos([src], out, FAST, progress=False)
    assert res["detect"]["people"] == 1 and res["detect"]["failed"] == []
    assert [it["status"] for it in res["fit"]["items"]] == ["ok"]
    (row,) = res["people"]
    assert row["status"] == "ok" and 1.0 < row["height_m"] < 2.3
    assert (out / row["mesh"]).is_file() and (out / "report.html").is_file()
    assert all((out / p).is_file() for p in row["pictures"].values())
    ann = json.loads((out / "dataset" / "annotations.json").read_text())
    kp = np.asarray(ann["annotations"][0]["keypoints"], float).reshape(17, 3)
    assert (kp[:, 2] > 0).sum() >= 5  # head and shoulders of the portrait


@pytest.mark.skipif(not pipeline.FORK_DETECTION, reason="no fork on this platform")
def test_cli_fit_photo_in_a_fresh_process(tmp_path):
    """As a user runs it: a fresh process, where the detector runs in a forked child."""
    src = _photo(tmp_path)
    out = tmp_path / "cli"
    cmd = [sys.executable, "-m", "everybody.cli", "--threads", "2", "fit", str(src / "grace.jpg"), "--out", str(out),
           "--iters", "2", "--no-recover"]  # fmt: skip
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "1 people in 1 photos" in r.stdout and "grace_p1" in r.stdout
    assert (out / "meshes" / "grace_p1.obj").is_file() and (out / "report.html").is_file()
    assert len(json.loads((out / "measurements.json").read_text())) == 1


def _raises(monkeypatch, tmp_path, err: BaseException | None):
    def fake(inputs, out_dir, config=None, *, progress=True):
        if err is None:
            os._exit(3)  # the child dies without a word
        raise err

    monkeypatch.setattr(pipeline, "detect_photos", fake)
    monkeypatch.setattr(pipeline, "_fork_is_safe", lambda: True)  # the fake needs no MediaPipe
    monkeypatch.setattr(pipeline, "_prefetch", lambda cfg, device, regressor: regressor)
    return pipeline.fit_photos([tmp_path], tmp_path / "out", FAST, progress=False)


@pytest.mark.skipif(not pipeline.FORK_DETECTION, reason="no fork on this platform")
def test_forked_detection_errors_reach_the_parent(monkeypatch, tmp_path):
    with pytest.raises(ValueError, match=r"^x\.jpg: truncated$"):  # a DataError comes back a ValueError
        _raises(monkeypatch, tmp_path, PhotoError("x.jpg", "truncated"))
    with pytest.raises(MissingExtra, match="photo extra"):
        _raises(monkeypatch, tmp_path, MissingExtra("install the photo extra"))
    with pytest.raises(PermissionError, match="read-only"):
        _raises(monkeypatch, tmp_path, PermissionError("out: read-only"))

    class Odd(Exception):
        pass

    with pytest.raises(RuntimeError, match="detection: Odd: strange"):
        _raises(monkeypatch, tmp_path, Odd("strange"))
    with pytest.raises(RuntimeError, match="ended without a result"):
        _raises(monkeypatch, tmp_path, None)


@pytest.mark.skipif(not pipeline.FORK_DETECTION, reason="no fork on this platform")
def test_a_failed_model_load_stops_the_detector_child(monkeypatch, tmp_path):
    started = []

    def slow(inputs, out_dir, config=None, *, progress=True):
        import time

        time.sleep(60)  # would outlive the parent's failure
        return {}

    def broken(cfg, device, regressor):
        raise OSError("regressor: cannot read the weights")

    real = pipeline._ForkedDetection

    def spy(*a, **k):
        child = real(*a, **k)
        started.append(child.pid)
        return child

    monkeypatch.setattr(pipeline, "detect_photos", slow)
    monkeypatch.setattr(pipeline, "_prefetch", broken)
    monkeypatch.setattr(pipeline, "_fork_is_safe", lambda: True)
    monkeypatch.setattr(pipeline, "_ForkedDetection", spy)
    with pytest.raises(OSError, match="cannot read the weights"):
        pipeline.fit_photos([tmp_path], tmp_path / "out", FAST, progress=False)
    (pid,) = started
    with pytest.raises(ChildProcessError):  # already reaped: no child left behind
        os.waitpid(pid, os.WNOHANG)
