"""Run a corpus of hostile and careless inputs against the CLI and count the outcomes per class.

    python benchmarks/fuzz_cli.py [--work DIR] [--json]

Each case builds its input from a tiny synthetic dataset (4 items, 96 px), runs one command
in-process (typer's CliRunner) and is classified by what happened:

* ``traceback``: an unhandled exception reached the user;
* ``clear_error``: exit 2 with one ``error:`` line (usage or dataset-level fault);
* ``item_failures``: exit 1, the bad items listed, the good ones fitted / scored;
* ``ok``: exit 0;
* ``hang``: still running after ``--case-timeout`` seconds (stopped by SIGALRM).

Every case also has the class it should get; cases that got another one are listed under
``unexpected`` (e.g. an absurd input reported ``ok`` is silently wrong). Prints JSON.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
from collections import Counter
from pathlib import Path

import numpy as np


def _edit(root: Path, fn) -> None:
    p = root / "annotations.json"
    obj = json.loads(p.read_text())
    fn(obj)
    p.write_text(json.dumps(obj))


def _kp(obj, j, x, y):
    kp = obj["annotations"][j]["keypoints"]
    kp[0], kp[1], kp[2] = x, y, 2


def _cases(base: Path, work: Path):
    """(name, expected class, setup(dir) -> argv)."""
    from PIL import Image

    stems = sorted(p.stem for p in (base / "masks").glob("*.png"))

    def data(d: Path, fn=None) -> Path:
        shutil.copytree(base, d)
        if fn:
            fn(d)
        return d

    def fit(fn=None, extra=()):
        def make(d: Path):
            ds = data(d / "data", fn)
            return ["fit", str(ds), "--out", str(d / "out"), "--method", "regressor", *extra]
        return make

    def evaluate(fn=None, extra=()):
        def make(d: Path):
            ds = data(d / "data")
            from everybody.fit import FitConfig, fit_dataset

            fit_dataset(ds, d / "out", FitConfig(method="regressor"), progress=False)
            if fn:
                fn(ds, d)
            return ["eval", str(d / "out"), "--gt", str(ds), *[a.format(d=d, ds=ds) for a in extra]]
        return make

    def opt(cmd, *argv):
        def make(d: Path):
            ds = data(d / "data")
            return [cmd, *[a.format(d=d, ds=ds) for a in argv]]
        return make

    def mask(ds, i, arr):
        Image.fromarray(arr).save(ds / "masks" / f"{stems[i]}.png")

    m0 = np.asarray(Image.open(base / "masks" / f"{stems[0]}.png"))
    cases = [
        ("synth --batch 0", "clear_error", opt("synth", "{d}/s", "--batch", "0")),
        ("synth --size 7", "clear_error", opt("synth", "{d}/s", "--size", "7")),
        ("synth --size 0", "clear_error", opt("synth", "{d}/s", "--size", "0")),
        ("synth --kp-drop 2", "clear_error", opt("synth", "{d}/s", "--kp-drop", "2")),
        ("synth --mask-noise -4", "clear_error", opt("synth", "{d}/s", "--mask-noise", "-4")),
        ("fit --device banana", "clear_error", opt("fit", "{ds}", "--out", "{d}/o", "--device", "banana")),
        ("fit --device cuda:7", "clear_error", opt("fit", "{ds}", "--out", "{d}/o", "--device", "cuda:7")),
        ("fit --limit 0", "clear_error", opt("fit", "{ds}", "--out", "{d}/o", "--limit", "0")),
        ("fit --limit -2", "clear_error", opt("fit", "{ds}", "--out", "{d}/o", "--limit", "-2")),
        ("fit --iters -5", "clear_error", opt("fit", "{ds}", "--out", "{d}/o", "--iters", "-5")),
        ("fit --batch 0", "clear_error", opt("fit", "{ds}", "--out", "{d}/o", "--batch", "0")),
        ("fit --schedule 0P1Q", "clear_error", opt("fit", "{ds}", "--out", "{d}/o", "--schedule", "0P1Q")),
        ("fit --schedule 99999P99999Q", "clear_error",
         opt("fit", "{ds}", "--out", "{d}/o", "--schedule", "99999P99999Q")),
        ("label --schedule 0P1Q", "clear_error", opt("label", "{ds}", "--out", "{d}/o", "--schedule", "0P1Q")),
        ("eval --device banana", "clear_error", opt("eval", "{d}", "--gt", "{ds}", "--device", "banana")),
        ("annotations 100000 deep", "clear_error",
         fit(lambda d: (d / "annotations.json").write_text("[" * 100_000 + "]" * 100_000))),
        ("annotations invalid JSON", "clear_error", fit(lambda d: (d / "annotations.json").write_text("{"))),
        ("image id 10**30", "clear_error", fit(lambda d: _edit(d, lambda o: o["images"][0].update(id=10**30)))),
        ("fit: one corrupt mask", "item_failures",
         fit(lambda d: (d / "masks" / f"{stems[1]}.png").write_bytes(b"bad"))),
        ("fit: zero-size bbox", "item_failures",
         fit(lambda d: _edit(d, lambda o: o["annotations"][1].update(bbox=[5, 5, 0, 0])))),
        ("fit: keypoint at 1e30", "item_failures", fit(lambda d: _edit(d, lambda o: _kp(o, 1, 1e30, 1e30)))),
        ("fit: principal point -1e9", "item_failures",
         fit(lambda d: _edit(d, lambda o: o["images"][1].update(
             camera={"K": [[200.0, 0, -1e9], [0, 200.0, 48.0], [0, 0, 1]]})))),
        ("fit: all-background mask", "item_failures", fit(lambda d: mask(d, 1, np.zeros_like(m0)))),
        ("fit: silhouette among part masks", "ok", fit(lambda d: mask(d, 1, np.where(m0 > 0, 255, 0).astype(np.uint8)))),
        ("fit --viz: corrupt image (fit ok, picture skipped)", "ok",
         fit(lambda d: (d / "images" / f"{stems[1]}.png").write_bytes(b"\x89PNG\r\n\x1a\nbad"), ["--viz"])),
        ("eval: duplicated image entry", "item_failures",
         evaluate(lambda ds, d: _edit(ds, lambda o: o["images"].append({**o["images"][1], "id": 999})))),
        ("eval: 10x10 mask", "item_failures", evaluate(lambda ds, d: mask(ds, 1, np.zeros((10, 10), np.uint8)))),
        ("eval: gt at 1e30", "item_failures", evaluate(lambda ds, d: _gt(ds, stems[1], 1e30))),
        ("eval: one corrupt gt file", "item_failures",
         evaluate(lambda ds, d: (ds / "gt" / f"{stems[1]}.npz").write_bytes(b"PK\x03\x04x"))),
        ("eval: missing fit", "item_failures", evaluate(lambda ds, d: (d / "out" / "fits" / f"{stems[1]}.npz").unlink())),
        ("eval --per-item annotations.json", "clear_error",
         evaluate(extra=["--per-item", "{ds}/annotations.json"])),
        ("eval --per-item DIR", "clear_error", evaluate(extra=["--per-item", "{d}"])),
        ("fit: clean dataset", "ok", fit()),
        ("fit: another dataset into the same --out", "clear_error", _other_dataset(base)),
    ]
    return cases


def _gt(ds: Path, stem: str, value: float) -> None:
    p = ds / "gt" / f"{stem}.npz"
    z = dict(np.load(p))
    z["joints3d"] = np.full((17, 3), value, np.float32)
    np.savez(p, **z)


def _other_dataset(base: Path):
    def make(d: Path):
        from everybody.fit import FitConfig, fit_dataset

        a, b = d / "a", d / "b"
        shutil.copytree(base, a)
        shutil.copytree(base, b)
        fit_dataset(a, d / "out", FitConfig(method="regressor"), progress=False)
        return ["fit", str(b), "--out", str(d / "out"), "--method", "regressor"]
    return make


def classify(result) -> str:
    if result.exception is not None and not isinstance(result.exception, SystemExit):
        return "traceback"
    if result.exit_code == 0:
        return "ok"
    if result.exit_code == 1:
        return "item_failures"
    errors = [ln for ln in result.output.splitlines() if ln.startswith("error:")]
    if result.exit_code == 2 and len(errors) == 1:
        return "clear_error"
    return "traceback"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, default=None, help="scratch directory (default: a temporary one)")
    ap.add_argument("--case-timeout", type=int, default=120, help="seconds before a case counts as a hang")
    args = ap.parse_args()
    import signal

    class Hang(BaseException):
        pass

    def _alarm(*_):
        raise Hang

    signal.signal(signal.SIGALRM, _alarm)
    from typer.testing import CliRunner

    from everybody.cli import app
    from everybody.synth import SynthConfig, generate

    work = args.work or Path(tempfile.mkdtemp(prefix="fuzz_cli_"))
    base = work / "base"
    if not (base / "annotations.json").exists():
        generate(base, split="standard", n=4, seed=21, config=SynthConfig(image_size=96, batch_size=4), progress=False)
    counts: Counter[str] = Counter()
    unexpected = []
    runner = CliRunner()
    for k, (name, want, make) in enumerate(_cases(base, work)):
        d = work / f"case{k:02d}"
        shutil.rmtree(d, ignore_errors=True)
        d.mkdir(parents=True)
        signal.alarm(args.case_timeout)
        try:
            argv = make(d)
            r = runner.invoke(app, argv, catch_exceptions=True)
            got = classify(r)
            detail = (repr(r.exception) if got == "traceback" else r.output.strip().splitlines()[-1:])
        except Hang:
            got, detail = "hang", f"> {args.case_timeout} s"
        except Exception as e:  # noqa: BLE001 - the setup itself failed (e.g. old code crashing)
            got, detail = "traceback", repr(e)
        finally:
            signal.alarm(0)
        counts[got] += 1
        if got != want:
            unexpected.append({"case": name, "expected": want, "got": got, "detail": str(detail)[:300]})
        print(f"{name}: {got}", file=sys.stderr)
    print(json.dumps({"cases": sum(counts.values()), "counts": dict(counts), "unexpected": unexpected}, indent=1))


if __name__ == "__main__":
    main()
