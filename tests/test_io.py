"""The npz + JSON file format: every corrupt file raises a ValueError that names it."""

from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest

from sltd_envs.core.io import METADATA_KEY, load_npz, save_npz

KIND = "test.Thing"


def _write(path, arrays, meta):
    np.savez_compressed(path, **arrays, **{METADATA_KEY: np.array(json.dumps(meta))})


def test_round_trip(tmp_path):
    path = save_npz(tmp_path / "a", {"x": np.arange(3)}, {"note": "hi"}, kind=KIND, version=2)
    arrays, meta = load_npz(path, kind=KIND, versions=(1, 2))
    np.testing.assert_array_equal(arrays["x"], np.arange(3))
    assert meta == {"kind": KIND, "format_version": 2, "note": "hi"}


def _flip_member_bytes(path):
    with zipfile.ZipFile(path) as zf:
        info = zf.getinfo("x.npy")
    raw = bytearray(path.read_bytes())
    start = info.header_offset + 30 + len(info.filename) + len(info.extra)
    for i in range(start + 10, start + 40):
        raw[i] ^= 0xFF
    path.write_bytes(bytes(raw))


def _nested(path):
    text = '{"kind": "test.Thing", "format_version": 1, "deep": ' + "[" * 100_000 + "]" * 100_000 + "}"
    np.savez_compressed(path, x=np.arange(3), **{METADATA_KEY: np.array(text)})


def _plain_npy(path):
    with open(path, "wb") as fh:
        np.save(fh, np.arange(3))


CORRUPT = {
    "flipped bytes in a compressed member": _flip_member_bytes,
    "a plain .npy file": _plain_npy,
    "deeply nested metadata": _nested,
    "no metadata": lambda p: np.savez(p, x=np.arange(3)),
    "metadata that is not a string": lambda p: np.savez(p, x=np.arange(3), **{METADATA_KEY: np.arange(2)}),
    "text that is not an archive": lambda p: p.write_text("hello"),
}


@pytest.mark.parametrize(
    ("case", "message"),
    [
        ("flipped bytes in a compressed member", "is corrupt or not an npz archive"),
        ("a plain .npy file", "is corrupt or not an npz archive: it holds a single array"),
        ("deeply nested metadata", "metadata JSON is nested too deeply"),
        ("no metadata", "it has no __metadata__ entry"),
        ("metadata that is not a string", "entry is not a JSON string"),
        ("text that is not an archive", "is corrupt or not an npz archive"),
    ],
)
def test_corrupt_files_raise_value_errors_naming_the_file(tmp_path, case, message):
    path = tmp_path / "thing.npz"
    save_npz(path, {"x": np.arange(100_000) % 7}, {}, kind=KIND, version=1)
    CORRUPT[case](path)
    with pytest.raises(ValueError, match=message) as info:
        load_npz(path, kind=KIND, version=1)
    assert str(path) in str(info.value)


@pytest.mark.parametrize("version", [True, 1.0, "1", None])
def test_a_format_version_must_be_a_genuine_integer(tmp_path, version):
    path = tmp_path / "v.npz"
    _write(path, {"x": np.arange(3)}, {"kind": KIND, "format_version": version})
    with pytest.raises(ValueError, match="has format version"):
        load_npz(path, kind=KIND, version=1)


def test_a_failed_save_leaves_no_temporary_file(tmp_path):
    with pytest.raises(TypeError, match="not JSON serializable"):
        save_npz(tmp_path / "bad", {"x": np.arange(3)}, {"seed": object()}, kind=KIND, version=1)
    assert list(tmp_path.iterdir()) == []
