"""``softlab estimate -o``'s copy goes through the store (issue 19): its partial file is the
store's (exclusive, locked), each model's room is reserved before HDF5 writes it, so a full
disk is one line (exit 3) that leaves neither the output nor its partial file, and the room
not used is given back."""

from __future__ import annotations

import errno
import os

import h5py

from softlab.store import partial_path

from .conftest import REPLAYS, assert_one_line_error

ARM_REPLAY = REPLAYS / "sperling-arm-pull.h5"


def _hdf5_end(path) -> int:
    """The end-of-file address in a version-0 superblock (the store's format)."""
    head = path.read_bytes()[:48]
    assert head[:8] == b"\x89HDF\r\n\x1a\n" and head[8] == 0
    return int.from_bytes(head[40:48], "little")


def test_a_full_disk_is_one_line_before_hdf5_writes_and_leaves_nothing(tmp_path, cli,
                                                                        monkeypatch):
    asked = []

    def full(fd, offset, length):
        asked.append(length)
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "posix_fallocate", full)
    out = tmp_path / "est.h5"
    assert_one_line_error(cli("estimate", ARM_REPLAY, "--model", "cc", "-o", out), 3,
                          "disk is full", str(out))
    assert not out.exists() and not partial_path(out).exists()
    with h5py.File(ARM_REPLAY, "r") as f:
        n = f["samples/t"].shape[0]
    assert asked and asked[0] >= 8 * n * 4  # tip (3) and flags (1) at least, 8 bytes each


def test_the_room_reserved_is_given_back(tmp_path, cli):
    out = tmp_path / "est.h5"
    assert cli("estimate", ARM_REPLAY, "--model", "cc", "-o", out).code == 0
    assert out.stat().st_size == _hdf5_end(out)  # no reserved tail left beyond HDF5's end
    with h5py.File(out, "r") as f:
        assert f["estimates/cc/tip"].shape[0] == f["samples/t"].shape[0]
