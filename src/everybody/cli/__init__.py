"""Command-line interface: thin wrappers around the library (``everybody --help``).

Modules: ``app`` (the Typer app, ``--threads``, the entry point ``main``), ``options`` (checks of
option values), ``data`` (synth, detect, convert), ``fitting`` (fit, label), ``runs`` (train,
train-parts, eval, benchmark, demo). The command table below fixes the order of ``everybody --help``.

Start-up time: each command imports the library when it runs (the imports marked "on use: CLI
start-up"). ``everybody --help`` and ``everybody CMD --help`` then load Typer only, 0.25 s; the
library's modules load torch (2.4 s on a 2-core CPU) or at least numpy and Pillow
(``everybody.detect``, ``everybody.photos``: 0.15 s).
"""

from __future__ import annotations

from everybody.cli.app import app, main
from everybody.cli.data import convert_cmd, detect, synth
from everybody.cli.fitting import fit, label
from everybody.cli.runs import benchmark, demo, eval_cmd, train, train_parts

__all__ = ["app", "main"]

app.command()(synth)
app.command()(train)
app.command(name="train-parts")(train_parts)
app.command()(detect)
app.command()(fit)
app.command()(label)
app.command(name="eval")(eval_cmd)
app.command()(benchmark)
app.command()(demo)
app.command(name="convert")(convert_cmd)
