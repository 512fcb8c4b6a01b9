"""One file format for everything we write: an ``.npz`` of arrays plus JSON metadata.

The metadata travels inside the archive as a 0-d unicode array under the key
``__metadata__`` (unicode arrays load with ``allow_pickle=False``), and always carries
``kind`` and ``format_version``. Nothing is ever pickled, and loading never unpickles.
Writes go to a temporary file first and are moved into place, so an interrupted save
never leaves a half-written file under the final name.
"""

from __future__ import annotations

import json
import os
import zipfile
import zlib
from pathlib import Path
from typing import Any

import numpy as np

METADATA_KEY = "__metadata__"
_NPY_MAGIC = b"\x93NUMPY"
_ZIP_MAGIC = (b"PK\x03\x04", b"PK\x05\x06")  # a zip with members, an empty zip


def npz_path(path: str | os.PathLike) -> Path:
    """The path a save will actually write (``.npz`` is appended when missing)."""
    path = Path(path)
    return path if path.suffix == ".npz" else path.with_name(path.name + ".npz")


def save_npz(
    path: str | os.PathLike, arrays: dict[str, np.ndarray], metadata: dict[str, Any], *, kind: str, version: int
) -> Path:
    """Write ``arrays`` and ``metadata`` to ``path`` (``.npz``) and return the path written."""
    if METADATA_KEY in arrays:
        raise ValueError(f"{METADATA_KEY!r} is reserved")
    for name, arr in arrays.items():
        if np.asarray(arr).dtype == object:
            raise TypeError(f"array {name!r} has dtype object, which would need pickle")
    meta = {"kind": kind, "format_version": version, **metadata}
    path = npz_path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, **arrays, **{METADATA_KEY: np.array(json.dumps(meta))})
        os.replace(tmp, path)
    finally:
        # A failed write (a full disk, metadata json cannot encode) leaves nothing behind.
        tmp.unlink(missing_ok=True)
    return path


def _read_member(npz: Any, name: str) -> np.ndarray:
    """One member of an open archive; an object array is corruption, never a pickle to allow."""
    try:
        return npz[name]
    except ValueError as err:
        if "allow_pickle" not in str(err):
            raise
        raise ValueError(f"member {name!r} holds object data, which this format never writes") from None


def load_npz(
    path: str | os.PathLike, *, kind: str, version: int | None = None, versions: tuple[int, ...] = ()
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Read a file written by :func:`save_npz`, checking its kind and format version.

    Pass the one readable ``version`` or a tuple of readable ``versions``; the file's is
    ``metadata["format_version"]`` in the returned ``(arrays, metadata)``.

    Raises:
        FileNotFoundError: if the file does not exist.
        ValueError: if the file is corrupt, is not of this ``kind``, or has a format
            version outside the readable ones.
    """
    readable = tuple(versions) if version is None else (version, *versions)
    if not readable:
        raise TypeError("load_npz needs version= or versions=")
    path = Path(path)
    if not path.exists() and npz_path(path).exists():
        path = npz_path(path)
    if not path.exists():
        raise FileNotFoundError(f"no such file: {path}")
    try:
        with open(path, "rb") as fh:
            magic = fh.read(len(_NPY_MAGIC))
        # np.load reads anything that is neither a zip nor an .npy as a pickle, and its refusal
        # advises allow_pickle=True; this format never pickles, so such a file is just corrupt.
        if magic.startswith(_NPY_MAGIC):
            raise ValueError("it holds a single array, not an archive")
        if not magic.startswith(_ZIP_MAGIC):
            raise ValueError("it is not a zip archive")
        with np.load(path, allow_pickle=False) as npz:
            # zlib.error: flipped bytes in a compressed member surface only on reading it.
            arrays = {k: _read_member(npz, k) for k in npz.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError, zlib.error) as err:
        raise ValueError(f"{path} is corrupt or not an npz archive: {err}") from err
    if METADATA_KEY not in arrays:
        raise ValueError(f"{path} is corrupt: it has no {METADATA_KEY} entry")
    raw = arrays.pop(METADATA_KEY)
    if raw.dtype.kind != "U" or raw.ndim != 0:
        raise ValueError(f"{path} is corrupt: its {METADATA_KEY} entry is not a JSON string")
    try:
        meta = json.loads(str(raw))
    except json.JSONDecodeError as err:
        raise ValueError(f"{path} is corrupt: its metadata is not valid JSON ({err})") from err
    except RecursionError as err:
        raise ValueError(f"{path} is corrupt: its metadata JSON is nested too deeply") from err
    if not isinstance(meta, dict) or meta.get("kind") != kind:
        raise ValueError(f"{path} holds {meta.get('kind') if isinstance(meta, dict) else meta!r}, not a {kind}")
    found = meta.get("format_version")
    # bool is an int subclass (True == 1): a version must be a genuine integer.
    if isinstance(found, bool) or not isinstance(found, int) or found not in readable:
        reads = " or ".join(map(str, readable))
        raise ValueError(f"{path} has format version {meta.get('format_version')!r}; this sltd reads version {reads}")
    return arrays, meta
