"""One exception hierarchy for the core, so callers (CLI, service) catch one base class."""

from __future__ import annotations

from pathlib import Path


class SlamError(Exception):
    """Base class of every error the core raises on purpose."""


class DatasetError(SlamError):
    """A dataset file is missing or malformed.

    The message names the file, and the line (1-based) and field where known, so a user
    can open the file and fix it.
    """

    def __init__(
        self,
        message: str,
        *,
        file: str | Path | None = None,
        line: int | None = None,
        field: str | None = None,
    ) -> None:
        self.file = str(file) if file is not None else None
        self.line = line
        self.field = field
        self.reason = message
        where = []
        if self.file is not None:
            where.append(self.file)
        if line is not None:
            where.append(f"line {line}")
        if field is not None:
            where.append(field)
        super().__init__(f"{': '.join([', '.join(where), message]) if where else message}")


class ParameterError(SlamError):
    """A run parameter or calibration value is out of range or inconsistent."""


class GeometryError(SlamError):
    """Arrays of the wrong shape or values a transform cannot take."""
