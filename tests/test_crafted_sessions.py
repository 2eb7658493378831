"""Property: a crafted or damaged session (links to other files, external storage, virtual
datasets, wrong types and shapes, deep nesting, long names, a broken format attribute) is a
one-line exit 2 from every reader (inspect, export, estimate), and no file changes: not the
session, not the files it points to, and no output appears (issue 20, items 5 and 7).

Hypothesis draws the damage (which one, where, how deep, which garbage); a bounded, derandomized
number of examples keeps it fast and the same on every run."""

from __future__ import annotations

import hashlib
import json
import shutil
import tempfile
from pathlib import Path

import h5py
import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from .conftest import REPLAYS, assert_one_line_error

SOURCE = REPLAYS / "sperling-arm-idle.h5"
GROUPS = ("", "samples", "truth", "events", "wire")
COLUMNS = ("samples/t", "samples/seq", "samples/stretch1", "truth/t", "truth/tip_x")


def _external_link(f, where, d):
    f[f"{where}/elsewhere" if where else "elsewhere"] = h5py.ExternalLink(str(d / "other.h5"),
                                                                         "/g")


def _soft_link_nowhere(f, where, d):
    f[f"{where}/nowhere" if where else "nowhere"] = h5py.SoftLink("/no/such/object")


def _external_storage(f, column, d):
    n = f[column].shape[0]
    del f[column]
    f.create_dataset(column, shape=(n,), dtype="u1", external=[(str(d / "secret.txt"), 0, n)])


def _virtual(f, column, d):
    n = f[column].shape[0]
    layout = h5py.VirtualLayout(shape=(n,), dtype=f[column].dtype)
    layout[:] = h5py.VirtualSource(str(d / "other.h5"), "/g/x", shape=(n,))
    del f[column]
    f.create_virtual_dataset(column, layout)


def _bad_column(f, column, kind):
    n = f[column].shape[0]
    data = {"2-D": np.zeros((n, 2)), "strings": np.array([b"x"] * n),
            "scalar": np.float64(1.0), "group": None}[kind]
    del f[column]
    if data is None:
        f.create_group(column)
    else:
        f.create_dataset(column, data=data)


def _nest(f, where, depth):
    g = f[where] if where else f
    for _ in range(depth):
        g = g.require_group("n")


def _long_name(f, where, length):
    (f[where] if where else f).create_group("x" * length)


def _channels(f, group, text):
    f[group].attrs["channels"] = text


def _format_version(f, _, value):
    f.attrs["format_version"] = value


def _group_as_dataset(f, name, _):
    del f[name]
    f.create_dataset(name, data=np.zeros(3))


DAMAGE = st.one_of(
    st.tuples(st.just(_external_link), st.sampled_from(GROUPS)),
    st.tuples(st.just(_soft_link_nowhere), st.sampled_from(GROUPS)),
    st.tuples(st.just(_external_storage), st.sampled_from(COLUMNS)),
    st.tuples(st.just(_virtual), st.sampled_from(COLUMNS)),
    st.tuples(st.just(_bad_column), st.sampled_from(COLUMNS),
              st.sampled_from(("2-D", "strings", "scalar", "group"))),
    st.tuples(st.just(_nest), st.sampled_from(GROUPS), st.integers(16, 60)),
    st.tuples(st.just(_long_name), st.sampled_from(GROUPS), st.integers(129, 400)),
    st.tuples(st.just(_channels), st.sampled_from(("samples", "truth")),
              st.one_of(st.text(max_size=20).map(lambda s: "not json " + s),
                        st.sampled_from(('{"a": 1}', "[1, 2]", '["stretch1", "stretch1"]',
                                         '["t"]', '["no_such_channel"]', "null")))),
    st.tuples(st.just(_format_version), st.just(None),
              st.sampled_from(("one", "1", 1.5, -3, 0, True))),
    st.tuples(st.just(_group_as_dataset), st.sampled_from(("samples", "truth", "events",
                                                           "wire")), st.just(None)),
)


def _snapshot(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


COMMANDS = ("inspect", "export", "estimate")


@settings(max_examples=30, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(damage=DAMAGE, command=st.sampled_from(COMMANDS))
def test_a_crafted_session_is_exit_2_and_no_file_changes(cli, damage, command):
    """Each example: the three readers through their functions (a SessionFileError is exit 2),
    and one of them through the command line (the exit code and the one line)."""
    from softlab.errors import SessionFileError
    from softlab.formats.export import export
    from softlab.protocols.estimate import estimate_session
    from softlab.store import SessionReader

    change, *args = damage
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        (d / "secret.txt").write_bytes(b"root:x:0:0:root:/root:/bin/bash\n" * 64)
        with h5py.File(d / "other.h5", "w") as f:
            f.create_group("g").create_dataset("x", data=np.arange(1000.0))
        session = d / "run.h5"
        shutil.copyfile(SOURCE, session)
        with h5py.File(session, "a") as f:
            change(f, *args, d) if change in (_external_link, _soft_link_nowhere,
                                              _external_storage, _virtual) else change(f, *args)
        before = _snapshot(d)
        readers = {"inspect": lambda: SessionReader(session).summary(),
                   "export": lambda: export(session, "csv", d / "csv"),
                   "estimate": lambda: estimate_session(session, "cc", d / "est.h5")}
        for name, read in readers.items():
            try:
                read()
            except SessionFileError as exc:
                assert exc.exit_code == 2 and str(session) in str(exc), (damage, name)
                assert "\n" not in str(exc)
            else:
                raise AssertionError(f"{name} read the damaged file: {damage}")
            assert _snapshot(d) == before, (damage, name)
        argv = {"inspect": ("inspect", session), "export": ("export", session, "-o", d / "csv"),
                "estimate": ("estimate", session, "--model", "cc", "-o", d / "est.h5")}
        assert_one_line_error(cli(*argv[command]), 2, str(session))
        assert _snapshot(d) == before, (damage, command)
        assert not (d / "csv").exists() and not (d / "est.h5").exists()


def test_the_undamaged_session_reads(cli, tmp_path):
    """The property's control: the same file, untouched, is read by all three commands."""
    session = tmp_path / "run.h5"
    shutil.copyfile(SOURCE, session)
    assert json.loads(cli("inspect", session, "--json").out)["samples"] == 200
    assert cli("export", session, "-o", tmp_path / "csv").code == 0
    assert cli("estimate", session, "--model", "cc", "-o", tmp_path / "est.h5").code == 0
