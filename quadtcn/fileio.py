"""Files on disk: one atomic writer, one JSON serialiser, checksums.

Every file quadtcn writes goes through ``atomic_write`` (a temporary file in the same folder, then
a rename), so an interrupted run never leaves half a file where a good one was.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any, Callable

import numpy as np


def atomic_write(target: str | os.PathLike, write: Callable) -> None:
    """Write through a temporary file in ``target``'s folder, then rename it over ``target``.

    write(handle) gets the binary file. On any failure the temporary file is removed and ``target``
    is left as it was.
    """
    target = Path(target)
    fd, temp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as handle:
            write(handle)
        os.replace(temp, target)
    except BaseException:
        if os.path.exists(temp):
            os.remove(temp)
        raise


def to_jsonable(value: Any) -> Any:
    """Dataclasses, dicts, tuples, numpy and jax arrays and scalars as JSON-ready values."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: to_jsonable(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, dict):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    if hasattr(value, "__array__") and not isinstance(value, (str, bytes)):
        return np.asarray(value).tolist()
    if isinstance(value, Path):
        return str(value)
    return value


def dumps(data: Any, *, indent: int = 2) -> str:
    """``data`` as JSON text (sorted keys), through ``to_jsonable``."""
    return json.dumps(to_jsonable(data), indent=indent, sort_keys=True)


def write_json(path: str | os.PathLike, data: Any, *, indent: int = 2) -> None:
    """Write ``data`` as JSON to ``path`` atomically."""
    text = dumps(data, indent=indent) + "\n"
    atomic_write(path, lambda handle: handle.write(text.encode()))


def write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    atomic_write(path, lambda handle: handle.write(text.encode()))


def save_figure(fig, path: str | os.PathLike, **options) -> None:
    """``fig.savefig`` to ``path`` atomically (the format from the suffix; ``options`` to savefig)."""
    path = Path(path)
    atomic_write(path, lambda handle: fig.savefig(handle, format=path.suffix.lstrip(".") or "png", **options))


def sha256(path: str | os.PathLike) -> str:
    """Hex SHA-256 of a file's bytes."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for chunk in iter(lambda: handle.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def tree_checksums(root: str | os.PathLike, *, exclude: tuple[str, ...] = ()) -> dict[str, str]:
    """{relative path: sha256} of every file under ``root`` except the names in ``exclude``."""
    root = Path(root)
    return {str(p.relative_to(root)): sha256(p) for p in sorted(root.rglob("*"))
            if p.is_file() and p.name not in exclude}


def damaged_files(root: str | os.PathLike, expected: dict[str, str]) -> list[str]:
    """The files of ``expected`` under ``root`` that are missing or whose checksum differs."""
    root = Path(root)
    return [name for name, digest in sorted(expected.items())
            if not (root / name).is_file() or sha256(root / name) != digest]
