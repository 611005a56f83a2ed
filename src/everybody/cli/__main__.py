"""``python -m everybody.cli``: the ``everybody`` command."""

from everybody.cli import main

main()
