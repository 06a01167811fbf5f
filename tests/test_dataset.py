from __future__ import annotations

import io
import shutil
import tarfile
import zipfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from slam_core.errors import DatasetError
from slam_core.io.archive import unpack_archive
from slam_core.io.dataset import open_dataset


def _edit_line(path: Path, line: int, new: str) -> None:
    lines = path.read_text().splitlines(keepends=True)
    lines[line - 1] = new + "\n"
    path.write_text("".join(lines))


def _cells(path: Path, line: int) -> list[str]:
    return path.read_text().splitlines()[line - 1].split(",")


def test_folder_loads_with_exact_int64_stamps(small_dataset: Path) -> None:
    ds = open_dataset(small_dataset)
    assert ds.lidar_t.dtype == np.int64 and ds.encoder_t.dtype == np.int64
    first = int(_cells(small_dataset / "sensor_data" / "lidar.csv", 1)[0])
    assert int(ds.lidar_t[0]) == first  # float64 would round this 19-digit stamp
    assert ds.lidar_ranges.shape == (399, 286) and ds.lidar_ranges.dtype == np.float32
    assert ds.encoder_counts.shape == (401, 2) and ds.encoder_counts.dtype == np.int64
    assert ds.fog_delta.shape == (4000, 3)
    assert ds.n_beams == 286 and ds.images == [] and ds.ground_truth is None


@pytest.mark.parametrize("kind", ["zip", "tar.gz", "zip-nested", "tar.gz-nested"])
def test_archives_load_like_the_folder(small_dataset: Path, tmp_path: Path, kind: str) -> None:
    nested = kind.endswith("nested")
    archive = tmp_path / ("drive." + kind.split("-")[0])
    files = [p for p in small_dataset.rglob("*") if p.is_file()]
    prefix = "mydrive/" if nested else ""
    if kind.startswith("zip"):
        with zipfile.ZipFile(archive, "w") as zf:
            for p in files:
                zf.write(p, prefix + str(p.relative_to(small_dataset)))
    else:
        with tarfile.open(archive, "w:gz") as tf:
            for p in files:
                tf.add(p, prefix + str(p.relative_to(small_dataset)))
    a, b = open_dataset(small_dataset), open_dataset(archive)
    assert np.array_equal(a.lidar_ranges, b.lidar_ranges)
    assert np.array_equal(a.encoder_counts, b.encoder_counts)
    assert np.array_equal(a.fog_t, b.fog_t)


def test_a_level_180_beam_5hz_robot_is_a_valid_dataset(small_dataset: Path, tmp_path: Path) -> None:
    lidar = small_dataset / "sensor_data" / "lidar.csv"
    rows = lidar.read_text().splitlines()[::20]  # 5 Hz
    lidar.write_text("".join(",".join(r.split(",")[:181]) + "\n" for r in rows))
    (small_dataset / "param" / "lidar_param.txt").write_text(
        "FOV: 180 (degree)\nStart angle: -90 (degree)\nEnd angle: 90 (degree)\n"
        "Angular resolution: 1 (degree)\nMax range: 30 (meter)\n"
    )
    (small_dataset / "param" / "Vehicle2Lidar.txt").write_text(
        "RPY: 0 0 0\nR: 1 0 0 0 1 0 0 0 1\nT: 0.1 0 0.3\n"
    )
    ds = open_dataset(small_dataset)
    assert ds.lidar_ranges.shape[1] == 180
    assert np.rad2deg(ds.beam_angles()[[0, -1]]).tolist() == pytest.approx([-90, 90])


Mutation = Callable[[Path], None]


def _bad_cases() -> list[tuple[str, Mutation, str]]:
    lidar, enc, fog = "sensor_data/lidar.csv", "sensor_data/encoder.csv", "sensor_data/fog.csv"

    def edit(rel: str, line: int, fn: Callable[[list[str]], list[str]]) -> Mutation:
        def apply(root: Path) -> None:
            path = root / rel
            _edit_line(path, line, ",".join(fn(_cells(path, line))))

        return apply

    def setcell(rel: str, line: int, col: int, value: str) -> Mutation:
        return edit(rel, line, lambda c: [*c[:col], value, *c[col + 1 :]])

    def remove(rel: str) -> Mutation:
        return lambda root: (root / rel).unlink()

    def empty(rel: str) -> Mutation:
        return lambda root: (root / rel).write_text("")

    def copy_stamp(rel: str, line: int, delta: int) -> Mutation:
        def apply(root: Path) -> None:
            prev = int(_cells(root / rel, line - 1)[0])
            setcell(rel, line, 0, str(prev + delta))(root)

        return apply

    return [
        ("missing lidar", remove(lidar), r"lidar.csv: missing sensor file"),
        (
            "missing encoder param",
            remove("param/EncoderParameter.txt"),
            r"EncoderParameter.txt: missing parameter file",
        ),
        (
            "wrong column count",
            edit(lidar, 7, lambda c: c[:-1]),
            r"lidar.csv, line 7: expected 287 columns, found 286",
        ),
        (
            "non-numeric",
            setcell(lidar, 12, 5, "abc"),
            r"lidar.csv, line 12, column 5: 'abc' is not a number",
        ),
        (
            "non-integer stamp",
            setcell(enc, 3, 0, "1.5e18"),
            r"encoder.csv, line 3, column 0: '1.5e18' is not an integer",
        ),
        ("nan range", setcell(lidar, 20, 3, "nan"), r"lidar.csv, line 20, column 3: .*not finite"),
        ("inf gyro", setcell(fog, 30, 3, "inf"), r"fog.csv, line 30, column 3: .*not finite"),
        (
            "negative range",
            setcell(lidar, 9, 2, "-1.5"),
            r"lidar.csv, line 9, column 2: range -1.5 is negative",
        ),
        (
            "backwards stamp",
            copy_stamp(enc, 50, -5),
            r"encoder.csv, line 50, column 0: .*backwards",
        ),
        ("repeated stamp", copy_stamp(fog, 8, 0), r"fog.csv, line 8, column 0: .*repeats"),
        (
            "encoder jump",
            setcell(enc, 100, 2, "99999999"),
            r"encoder.csv, line 100, column 2: right count jumps .* impossible",
        ),
        ("empty file", empty(fog), r"fog.csv: empty file"),
        (
            "param missing key",
            lambda root: (root / "param/lidar_param.txt").write_text("FOV: 190\nStart angle: -5\n"),
            r"lidar_param.txt: missing key 'end angle'",
        ),
        ("empty cell", setcell(enc, 4, 1, ""), r"encoder.csv, line 4, column 1"),
    ]


@pytest.mark.parametrize("case", _bad_cases(), ids=lambda c: c[0])
def test_bad_input_gets_a_clear_error(
    dataset_factory: Callable[..., Path], case: tuple[str, Mutation, str]
) -> None:
    _, mutate, pattern = case
    root = dataset_factory()
    mutate(root)
    with pytest.raises(DatasetError, match=pattern):
        open_dataset(root)


def test_not_an_archive_and_missing_path(tmp_path: Path) -> None:
    junk = tmp_path / "junk.zip"
    junk.write_bytes(b"this is not a zip")
    with pytest.raises(DatasetError, match="not a dataset folder, zip or tar"):
        open_dataset(junk)
    with pytest.raises(DatasetError, match="no such file"):
        open_dataset(tmp_path / "nothing")


def _zip_with(names: dict[str, bytes], path: Path, link: str | None = None) -> Path:
    with zipfile.ZipFile(path, "w") as zf:
        for name, data in names.items():
            zf.writestr(name, data)
        if link:
            info = zipfile.ZipInfo(link)
            info.external_attr = 0o120777 << 16
            zf.writestr(info, "/etc/passwd")
    return path


@pytest.mark.parametrize(
    ("names", "link", "pattern"),
    [
        ({"../evil.txt": b"x"}, None, "climbs out of the archive"),
        ({"/abs/evil.txt": b"x"}, None, "absolute path"),
        ({"ok.txt": b"x"}, "link", "symbolic link"),
    ],
)
def test_unsafe_archives_refused_and_nothing_left(
    tmp_path: Path, names: dict[str, bytes], link: str | None, pattern: str
) -> None:
    archive = _zip_with(names, tmp_path / "a.zip", link)
    dest = tmp_path / "out"
    with pytest.raises(DatasetError, match=pattern):
        unpack_archive(archive, dest)
    assert not dest.exists() and not (tmp_path / "evil.txt").exists()


def test_archive_bomb_capped(tmp_path: Path) -> None:
    archive = tmp_path / "bomb.zip"
    with zipfile.ZipFile(archive, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("zeros.bin", b"\0" * (20 << 20))
    assert archive.stat().st_size < 100_000
    with pytest.raises(DatasetError, match="more than"):
        unpack_archive(archive, tmp_path / "out", max_bytes=1 << 20)
    assert not (tmp_path / "out").exists()


def test_tar_link_and_truncation_refused(small_dataset: Path, tmp_path: Path) -> None:
    archive = tmp_path / "l.tar.gz"
    with tarfile.open(archive, "w:gz") as tf:
        info = tarfile.TarInfo("sensor_data")
        info.type = tarfile.SYMTYPE
        info.linkname = "/etc"
        tf.addfile(info)
    with pytest.raises(DatasetError, match="is a link"):
        open_dataset(archive)
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tf:
        tf.add(small_dataset, "d")
    truncated = tmp_path / "t.tar.gz"
    truncated.write_bytes(buf.getvalue()[: len(buf.getvalue()) // 2])
    with pytest.raises(DatasetError, match="corrupt or truncated"):
        open_dataset(truncated)
    shutil.rmtree(small_dataset / "param")
