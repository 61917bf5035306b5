"""Atomic file output and map_server writing.

Every output of the project goes through :func:`atomic_write`: the data is written to a
temporary file in the destination folder, flushed, and renamed over the final name, so an
interrupted run never leaves a truncated file under its final name.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

import numpy as np
import yaml
from numpy.typing import NDArray

from mapping.core.errors import EuclidSlamError, OutputError


def ensure_dir(path: str | Path) -> Path:
    """Create a folder (and parents) and check that it is writable.

    Raises
    ------
    OutputError
        When the folder cannot be created or written.
    """
    folder = Path(path)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(
            f"{folder}: cannot create the output folder ({exc.strerror}); choose another with --out"
        ) from None
    if not os.access(folder, os.W_OK | os.X_OK):
        raise OutputError(f"{folder}: the output folder is not writable; choose another with --out")
    return folder


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it is renamed to ``path``.

    For writers that want a file name (numpy, open3d, rerun). On an exception the temporary file
    is removed and the final name is left untouched.
    """
    final = Path(path)
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{final.name}.", suffix=f".tmp{final.suffix}", dir=final.parent)
    except OSError as exc:
        raise OutputError(f"{final}: cannot write here ({exc.strerror}); choose another output folder") from None
    os.close(fd)
    tmp_path = Path(tmp)
    # mkstemp creates the file readable by its owner only; give it the usual umask-based mode.
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp_path, 0o666 & ~umask)
    try:
        yield tmp_path
        try:
            os.replace(tmp_path, final)
        except OSError as exc:
            raise OutputError(
                f"{final}: cannot write the file ({exc.strerror}); check free disk space and permissions"
            ) from None
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


@contextlib.contextmanager
def atomic_write(path: str | Path, mode: str = "w", encoding: str | None = "utf-8") -> Iterator[IO]:
    """Open a temporary file beside ``path`` for writing; rename it to ``path`` on success."""
    with atomic_path(path) as tmp:
        kwargs = {} if "b" in mode else {"encoding": encoding}
        fh = open(tmp, mode, **kwargs)
        try:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        except OSError as exc:
            if exc.filename not in (None, str(tmp)):
                raise
            raise OutputError(
                f"{path}: cannot write the file ({exc.strerror}); check free disk space and permissions"
            ) from None
        finally:
            fh.close()


def write_pgm(path: str | Path, image: NDArray[np.uint8]) -> None:
    """Write an 8-bit binary PGM (P5), atomically. ``image`` is ``(H, W)`` with row 0 at the top."""
    img = np.ascontiguousarray(image, dtype=np.uint8)
    header = f"P5\n{img.shape[1]} {img.shape[0]}\n255\n".encode("ascii")
    with atomic_write(path, "wb") as fh:
        fh.write(header)
        fh.write(img.tobytes())


def write_map_server(
    stem: str | Path,
    image: NDArray[np.uint8],
    resolution: float,
    origin: tuple[float, float, float],
    occupied_thresh: float = 0.65,
    free_thresh: float = 0.196,
) -> tuple[Path, Path]:
    """Write a trinary map_server pair ``stem.pgm`` + ``stem.yaml`` atomically.

    ``image`` uses map_server's trinary values: 0 occupied, 254 free, 205 unknown, row 0 at top.
    Returns the two paths written.
    """
    stem = Path(stem)
    pgm = stem.with_suffix(".pgm")
    yml = stem.with_suffix(".yaml")
    write_pgm(pgm, image)
    text = (
        f"image: {pgm.name}\n"
        f"mode: trinary\n"
        f"resolution: {resolution:.6f}\n"
        f"origin: [{origin[0]:.6f}, {origin[1]:.6f}, {origin[2]:.6f}]\n"
        f"negate: 0\n"
        f"occupied_thresh: {occupied_thresh}\n"
        f"free_thresh: {free_thresh}\n"
    )
    with atomic_write(yml) as fh:
        fh.write(text)
    return pgm, yml


def read_yaml_mapping(
    path: str | Path, error: type[EuclidSlamError], kind: str, expected: str, empty_ok: bool = False
) -> dict:
    """Read a YAML file that must hold a mapping; every failure is a one-line ``error``.

    ``kind`` names the file in messages ("YAML", "config YAML"); ``expected`` says what the
    mapping should hold, for the message when it is not one. An empty file is ``{}`` when
    ``empty_ok``.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        reason = getattr(exc, "strerror", None) or exc.__class__.__name__
        raise error(f"{p}: cannot read the {kind} file ({reason}); check the path") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        at = f" at line {mark.line + 1}" if mark is not None else ""
        raise error(f"{p}: the {kind} does not parse{at}; fix its syntax") from None
    if data is None and empty_ok:
        return {}
    if not isinstance(data, dict):
        raise error(f"{p}: the {kind} is not a mapping of keys; expected {expected}")
    return data


def _json_ready(value: Any) -> Any:
    """``value`` with numpy scalars as Python numbers and non-finite floats as None (JSON null)."""
    if isinstance(value, dict):
        return {k: _json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_ready(v) for v in value]
    if isinstance(value, (np.floating, float)):
        f = float(value)
        return f if np.isfinite(f) else None
    if isinstance(value, np.integer):
        return int(value)
    return value


def write_json(path: Path, data: Any) -> None:
    """Write JSON atomically (NaN becomes null)."""
    with atomic_write(path) as fh:
        json.dump(_json_ready(data), fh, indent=2)
        fh.write("\n")
