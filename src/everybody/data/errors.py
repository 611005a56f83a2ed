"""The one exception type of dataset / fit I/O.

``DataError`` messages are a single line ``"<file>: <field>: <problem>"``, e.g.
``annotations.json: annotations[3].keypoints: expected 51 numbers, got 48``.
``DataFileNotFound`` (also a ``FileNotFoundError``) is raised for missing files.
"""

from __future__ import annotations


class DataError(ValueError):
    """Invalid dataset / fit / ground-truth data. ``str(err)`` is one line naming file and field."""

    def __init__(self, file: str, field: str | None, problem: str) -> None:
        self.file = str(file)
        self.field = field
        self.problem = " ".join(str(problem).split())
        parts = [self.file] + ([field] if field else []) + [self.problem]
        super().__init__(": ".join(parts))

    def __reduce__(self) -> tuple[type, tuple[str, str | None, str]]:  # picklable across processes
        return (type(self), (self.file, self.field, self.problem))


class DataFileNotFound(DataError, FileNotFoundError):
    """A required or referenced file is missing."""

    def __init__(self, file: str, field: str | None, problem: str = "file not found") -> None:
        DataError.__init__(self, file, field, problem)

    def __str__(self) -> str:  # FileNotFoundError's __str__ would show errno formatting
        return str(self.args[0]) if self.args else ""
