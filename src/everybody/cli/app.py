"""The ``everybody`` Typer app, its options for every command (``--threads``) and the entry point."""

from __future__ import annotations

import os
import sys

import typer

from everybody.cli.options import fail
from everybody.threads import configure_threads

app = typer.Typer(add_completion=False, no_args_is_help=True, help="Unbiased human mesh recovery (OMR, SMPLify, EFT).")


@app.callback()
def _options(
    threads: int = typer.Option(
        None, "--threads", help="CPU threads (default: $EVERYBODY_THREADS, else the CPUs this process may use)"
    ),
) -> None:
    """Options for every command (give them before the command: everybody --threads 1 fit ...)."""
    if threads is not None:
        if threads < 1:
            fail(ValueError(f"--threads {threads}: expected >= 1"))
        configure_threads(threads)


def main() -> None:
    """The ``everybody`` entry point. When a command has finished (every file it writes is written
    atomically and closed), the process ends without the interpreter's teardown of torch, warp and
    mediapipe (about a second); stdout and stderr are flushed first."""
    try:
        app()
    except KeyboardInterrupt:
        sys.exit(130)
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
        if isinstance(e.code, str):
            print(e.code, file=sys.stderr)
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
