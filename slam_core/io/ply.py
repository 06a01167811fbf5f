"""Point clouds as binary little-endian PLY (CloudCompare, Open3D, MeshLab, plyfile).

Vertices carry ``x y z`` (float32, metres), ``red green blue`` (uint8) and ``label``
(uint8, what the point is: see the writer's caller).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

VERTEX = np.dtype(
    [("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
     ("red", "u1"), ("green", "u1"), ("blue", "u1"), ("label", "u1")]
)  # fmt: skip


def write_vertices(path: Path, vertices: np.ndarray, comment: str = "") -> Path:
    """(N,) ``VERTEX`` records as ``path`` (filled in place by the caller: a large cloud
    needs no (N, 3) float64 copies)."""
    header = ["ply", "format binary_little_endian 1.0"]
    header += [f"comment {line}" for line in comment.splitlines() if line]
    header += [f"element vertex {len(vertices)}"]
    header += [
        f"property {'float' if VERTEX[n].kind == 'f' else 'uchar'} {n}" for n in VERTEX.names or ()
    ]
    header += ["end_header"]
    with path.open("wb") as fh:
        fh.write(("\n".join(header) + "\n").encode("ascii"))
        vertices.tofile(fh)
    return path
