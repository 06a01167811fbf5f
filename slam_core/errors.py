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

    def __reduce__(self) -> tuple[object, ...]:
        # Keyword-only fields: the default pickling (``args`` only) would lose them when the
        # error crosses a process boundary (the API validates uploads in a child process).
        return (_rebuild, (type(self), self.reason, self.file, self.line, self.field))

    def relative_to(self, root: Path) -> DatasetError:
        """The same error with its file shown relative to ``root`` (or by name if outside)."""
        if self.file is None:
            return self
        path = Path(self.file)
        try:
            shown = str(path.resolve().relative_to(root.resolve())) or "."
        except ValueError:
            shown = path.name
        return type(self)(self.reason, file=shown, line=self.line, field=self.field)


class ArchiveError(DatasetError):
    """An archive is not one we unpack, or it is unsafe, corrupt or truncated.

    ``file`` is the member the problem is in (a name inside the archive), when known.
    """


def _rebuild(
    cls: type[DatasetError], reason: str, file: str | None, line: int | None, field: str | None
) -> DatasetError:
    return cls(reason, file=file, line=line, field=field)


class ParameterError(SlamError):
    """A run parameter or calibration value is out of range or inconsistent."""


class GeometryError(SlamError):
    """Arrays of the wrong shape or values a transform cannot take."""
