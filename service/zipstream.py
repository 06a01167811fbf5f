"""A zip of files streamed while it is written: no temporary file, memory of one block."""

from __future__ import annotations

import zipfile
from collections.abc import Iterator
from pathlib import Path

BLOCK = 1 << 20


class _Sink:
    """What zipfile writes into: no seek or tell, so it writes data descriptors."""

    def __init__(self) -> None:
        self.parts: list[bytes] = []

    def write(self, data: bytes) -> int:
        self.parts.append(bytes(data))
        return len(data)

    def flush(self) -> None:
        pass

    def take(self) -> bytes:
        out = b"".join(self.parts)
        self.parts.clear()
        return out


def zip_stream(paths: list[Path]) -> Iterator[bytes]:
    """The bytes of a zip (stored: the artefacts are mostly compressed already) holding
    each of ``paths`` under its name, with fixed stamps."""
    sink = _Sink()
    archive = zipfile.ZipFile(sink, "w", compression=zipfile.ZIP_STORED)  # type: ignore[call-overload]
    try:
        for path in paths:
            info = zipfile.ZipInfo(path.name, date_time=(1980, 1, 1, 0, 0, 0))
            info.external_attr = 0o644 << 16
            with path.open("rb") as src, archive.open(info, "w", force_zip64=True) as dst:
                while block := src.read(BLOCK):
                    dst.write(block)
                    yield sink.take()
    finally:
        archive.close()
    yield sink.take()
