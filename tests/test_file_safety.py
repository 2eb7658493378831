"""Issue 20 (items 1-7, 13, 15): no file touched but the output.

Every file a command reads is an input (declared where its option is declared) and is never its
output, by inode; figures obey the output rule; partial files are created exclusively, never
through a link; outputs and inputs are regular files; HDF5 files from elsewhere (links, external
storage, virtual datasets) and damaged sessions are one-line exit-2 refusals; a crafted contact
model is refused before it predicts; rig files refuse misspelt keys and absurd values; CSV export
never loses a group to a name collision.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess

import h5py
import numpy as np
import pytest

from softlab.errors import BadInput, OutputExists, SessionFileError
from softlab.store import PartialOutput, SessionReader, check_output, partial_path

from .conftest import REPLAYS, ROOT, SOFTLAB, assert_one_line_error

VSIM = "sim://sperling-arm?seed=1&clock=virtual"


@pytest.fixture
def run(tmp_path):
    path = tmp_path / "run.h5"
    shutil.copyfile(REPLAYS / "sperling-arm-idle.h5", path)
    return path


def _bytes(path):
    return path.read_bytes()


# --- 1. every file a command reads is an input ------------------------------------------------
@pytest.mark.parametrize("name", ["same", "hardlink", "symlink"])
@pytest.mark.parametrize("command", [
    lambda cal, out: ["record", "-d", VSIM, "--duration", "0.2", "--calibration", cal, "-o", out],
    lambda cal, out: ["estimate", REPLAYS / "sperling-arm-idle.h5", "--model", "cc",
                      "--calibration", cal, "-o", out],
    lambda cal, out: ["calibrate", "-d", VSIM, "-p", "sperling-cycles", "--compare", cal,
                      "-o", out],
    lambda cal, out: ["calibrate", "-d", VSIM, "-p", "sperling-cycles", "--compare", cal,
                      "-o", out.with_name("other.h5"), "--session", out],
    lambda cal, out: ["control", "-d", VSIM, "--tendon", "1", "--step", "-0.005", "--duration",
                      "0.3", "--calibration", cal, "-o", out, "--no-plot"],
], ids=["record", "estimate", "calibrate", "calibrate-session", "control"])
def test_a_file_read_through_any_option_is_never_the_output(tmp_path, cli, run, command, name):
    cal = run  # any file: the refusal comes before it is read
    out = {"same": cal, "hardlink": tmp_path / "hard.h5",
           "symlink": tmp_path / "soft.h5"}[name]
    if name == "hardlink":
        os.link(cal, out)
    elif name == "symlink":
        out.symlink_to(cal)
    before = _bytes(cal)
    result = cli(*command(cal, out), "--force")
    assert_one_line_error(result, 2, "also an input of this command")
    assert _bytes(cal) == before
    assert not partial_path(out).exists()


def test_rig_and_protocol_files_are_inputs_too(tmp_path, cli):
    rig = tmp_path / "rig.toml"
    shutil.copyfile(ROOT / "data" / "rigs" / "sperling-arm.toml", rig)
    before = _bytes(rig)
    assert_one_line_error(cli("record", "-d", VSIM, "--rig", rig, "--duration", "0.2", "-o", rig,
                              "--force"), 2, "also an input")
    plan = tmp_path / "plan.toml"
    shutil.copyfile(ROOT / "protocols" / "pi-step.toml", plan)
    assert_one_line_error(cli("control", "-d", VSIM, "--protocol", plan, "-o", plan, "--force",
                              "--no-plot"), 2, "also an input")
    assert _bytes(rig) == before and _bytes(plan) == (ROOT / "protocols" / "pi-step.toml"
                                                       ).read_bytes()


# --- 2. figures obey the output rule ----------------------------------------------------------
def test_a_figure_never_writes_through_a_link_into_an_input(tmp_path, cli, run):
    figs = tmp_path / "figs"
    figs.mkdir()
    (figs / "error_histogram.png").symlink_to(run)
    before = _bytes(run)
    result = cli("estimate", run, "--model", "cc", "--plot", figs, "--force")
    assert_one_line_error(result, 2, "also an input")
    assert _bytes(run) == before


def test_figures_are_replaced_only_with_force_and_links_are_replaced_not_followed(
        tmp_path, cli, run):
    figs = tmp_path / "figs"
    figs.mkdir()
    old = figs / "error_histogram.png"
    old.write_bytes(b"an older figure")
    result = cli("estimate", run, "--model", "cc", "--plot", figs, "-o", tmp_path / "est.h5")
    assert_one_line_error(result, 2, "already exists", "--force")
    assert old.read_bytes() == b"an older figure"
    assert not (tmp_path / "est.h5").exists()  # refused before the work, not after it
    victim = tmp_path / "victim.txt"
    victim.write_bytes(b"not a figure")
    old.unlink()
    old.symlink_to(victim)
    assert cli("estimate", run, "--model", "cc", "--plot", figs, "--force").code == 0
    assert victim.read_bytes() == b"not a figure"
    assert not old.is_symlink() and old.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not list(figs.glob("*.part"))


def test_calibrate_and_train_contact_refuse_existing_figures_before_they_run(tmp_path, cli, run):
    figs = tmp_path / "figs"
    figs.mkdir()
    (figs / "calibration-fit.png").write_bytes(b"old")
    (figs / "confusion.png").write_bytes(b"old")
    result = cli("calibrate", "-d", VSIM, "-p", "sperling-cycles", "-o", tmp_path / "cal.h5",
                 "--plot", figs)
    assert_one_line_error(result, 2, "calibration-fit.png", "already exists")
    assert not (tmp_path / "cal.h5").exists() and not (tmp_path / "cal-run.h5").exists()
    result = cli("train-contact", run, "-o", tmp_path / "m.skops", "--plot", figs)
    assert_one_line_error(result, 2, "confusion.png", "already exists")
    assert {p.read_bytes() for p in figs.iterdir()} == {b"old"}


def test_control_refuses_its_existing_figure_before_it_runs(tmp_path, cli):
    out = tmp_path / "ctl.h5"
    png = tmp_path / "ctl.png"
    png.write_bytes(b"last week's step response")
    result = cli("control", "-d", VSIM, "--tendon", "1", "--step", "-0.005", "--duration", "0.3",
                 "-o", out)
    assert_one_line_error(result, 2, "ctl.png", "already exists")
    assert png.read_bytes() == b"last week's step response" and not out.exists()


# --- 3. partial files: created exclusively, never through a link --------------------------------
def test_a_planted_partial_link_is_never_written_through(tmp_path, cli, run):
    victim = tmp_path / "victim2.h5"
    shutil.copyfile(run, victim)
    before = _bytes(victim)
    out = tmp_path / "out2.h5"
    partial_path(out).symlink_to(victim)
    assert_one_line_error(cli("record", "-d", VSIM, "--duration", "0.2", "-o", out), 2,
                          "partial file")
    assert cli("record", "-d", VSIM, "--duration", "0.2", "-o", out, "--force").code == 0
    assert _bytes(victim) == before
    with SessionReader(out) as r:
        assert r.exit_status == "ok" and r.summary()["samples"] > 0
    assert not partial_path(out).exists() and not partial_path(out).is_symlink()


def test_estimates_partial_file_is_the_stores_exclusive_one(tmp_path, cli, run):
    victim = tmp_path / "victim3.h5"
    victim.write_bytes(b"precious")
    out = tmp_path / "est3.h5"
    for planted in (partial_path(out), tmp_path / ".est3.h5.part"):  # today's and the old name
        planted.symlink_to(victim)
    assert_one_line_error(cli("estimate", run, "--model", "cc", "-o", out), 2, "partial file")
    assert cli("estimate", run, "--model", "cc", "-o", out, "--force").code == 0
    assert victim.read_bytes() == b"precious"
    with SessionReader(out) as r:
        assert "estimates" in r.file and "cc" in r.file["estimates"]


def test_two_estimates_of_the_same_output_never_delete_each_others_work(tmp_path, cli, run):
    from softlab.protocols.estimate import _OutputWriter

    out = tmp_path / "same.h5"
    first = _OutputWriter(run, out, None, False)  # the first estimate, still writing
    first.group.attrs["mark"] = "first"
    second = cli("estimate", run, "--model", "cc", "-o", out, "--force")
    assert second.code == 2
    first.close()  # its partial file is still whole, still its own
    with h5py.File(out, "r") as f:
        assert f["estimates"].attrs["mark"] == "first"
    assert not partial_path(out).exists()
    assert_one_line_error(second, 2, "in use by another softlab process")


def test_a_writer_never_publishes_or_removes_a_partial_file_that_is_not_its_own(tmp_path):
    out = tmp_path / "x.h5"
    w = PartialOutput(out)
    os.write(w.fd, b"mine")
    w.path.unlink()  # someone removes it and puts another file there
    w.path.write_bytes(b"theirs")
    with pytest.raises(SessionFileError, match="replaced or removed"):
        w.commit()
    assert w.path.read_bytes() == b"theirs" and not out.exists()
    w2 = PartialOutput(tmp_path / "y.h5")
    w2.path.unlink()
    w2.path.write_bytes(b"theirs")
    w2.abort()
    assert w2.path.read_bytes() == b"theirs"


# --- 4. outputs and inputs are regular files ----------------------------------------------------
def _softlab(*args, timeout=30):
    """The CLI in a child process with a time limit: a FIFO opened for reading would block."""
    done = subprocess.run([*SOFTLAB, *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT, stdin=subprocess.DEVNULL)
    return done.returncode, done.stderr


def test_a_fifo_is_refused_as_input_and_output_without_blocking(tmp_path):
    fifo = tmp_path / "ff.h5"
    os.mkfifo(fifo)
    for args in (("inspect", fifo),
                 ("record", "-d", f"replay://{fifo}", "--duration", "0.2", "-o",
                  tmp_path / "r.h5"),
                 ("record", "-d", VSIM, "--duration", "0.2", "-o", fifo, "--force")):
        code, err = _softlab(*args)
        assert code == 2, (args, err)
        lines = [x for x in err.splitlines() if x.strip()]
        assert len(lines) == 1 and "FIFO" in lines[0] and "regular file" in lines[0], err
    assert fifo.exists() and not fifo.is_file()  # still the FIFO: never replaced


def test_a_device_node_is_never_an_output_even_with_force():
    with pytest.raises(OutputExists, match="character device"):
        check_output("/dev/null", force=True)


# --- 5. HDF5 files from elsewhere ---------------------------------------------------------------
def test_an_external_link_is_refused_and_the_other_file_untouched(tmp_path, cli, run):
    other = tmp_path / "other.h5"
    with h5py.File(other, "w") as f:
        f.create_group("x")
    before = _bytes(other)
    with h5py.File(run, "a") as f:
        f["estimates"] = h5py.ExternalLink(str(other), "/x")
    for args in (("estimate", run, "--model", "cc", "-o", tmp_path / "out.h5"),
                 ("inspect", run), ("export", run)):
        assert_one_line_error(cli(*args), 2, "links 'estimates' to another file",
                              "self-contained")
    assert _bytes(other) == before
    assert not (tmp_path / "out.h5").exists() and not (tmp_path / "run-csv").exists()


def test_external_storage_and_virtual_datasets_are_refused(tmp_path, cli, run):
    secret = tmp_path / "secret.txt"
    secret.write_bytes(b"root:x:0:0:root:/root:/bin/bash\n" * 4)
    ext = tmp_path / "ext.h5"
    shutil.copyfile(run, ext)
    with h5py.File(ext, "a") as f:
        n = f["truth"]["t"].shape[0]
        del f["truth"]["tip_x"]
        f["truth"].create_dataset("tip_x", shape=(n,), dtype="u1",
                                  external=[(str(secret), 0, n)])
    assert_one_line_error(cli("export", ext, "-o", tmp_path / "csv"), 2, "external storage")
    assert not (tmp_path / "csv").exists()
    vds = tmp_path / "vds.h5"
    shutil.copyfile(run, vds)
    with h5py.File(vds, "a") as f:
        layout = h5py.VirtualLayout(shape=(4,), dtype="f8")
        layout[:] = h5py.VirtualSource(str(run), "samples/t", shape=(4,))
        f.create_virtual_dataset("view", layout)
    assert_one_line_error(cli("inspect", vds), 2, "virtual dataset")


def test_a_soft_link_that_resolves_nowhere_is_refused(tmp_path, cli, run):
    with h5py.File(run, "a") as f:
        f["estimates"] = h5py.SoftLink("/nowhere")
    assert_one_line_error(cli("inspect", run), 2, "soft link", "not in the file")


# --- 6. crafted contact models ------------------------------------------------------------------
def _model_file(tmp_path, name, craft=None):
    import skops.io

    from softlab.formats.contact_model import MODEL_FORMAT, MODEL_FORMAT_VERSION
    from softlab.numerics import contact

    rng = np.random.default_rng(0)
    x = rng.normal(size=(240, len(contact.FEATURES)))
    y = np.array(contact.LABELS)[np.arange(240) % 12]
    pipeline = contact.make_pipeline("dt" if craft != "knn" else "knn").fit(x, y)
    if craft is not None and craft != "knn":
        craft(pipeline.steps[-1][1].tree_)
    path = tmp_path / name
    skops.io.dump({"format": MODEL_FORMAT, "format_version": MODEL_FORMAT_VERSION,
                   "pipeline": pipeline, "features": list(contact.FEATURES),
                   "labels": [str(c) for c in pipeline.classes_],
                   "spheres": {"disc2": [0.0, 0.0, 0.0, 0.01]}}, path)
    return path, x


def _set(name, index, value):
    def craft(tree):
        getattr(tree, name)[index] = value
    return craft


@pytest.mark.parametrize(("craft", "words"), [
    (_set("children_left", 0, 10 ** 6), "outside the tree"),
    (_set("children_right", 0, 0), "outside the tree"),  # a cycle back to the root
    (_set("feature", 0, 999), "feature 999"),
    (_set("children_left", 1, -1), "one child"),
])
def test_a_crafted_tree_is_refused_before_it_predicts(tmp_path, craft, words):
    from softlab.formats.contact_model import load_model

    good, x = _model_file(tmp_path, "good.skops")
    model = load_model(good)
    assert model["pipeline"].predict(x[:5]).shape == (5,)
    bad, _ = _model_file(tmp_path, "bad.skops", craft)
    with pytest.raises(BadInput, match=words) as info:
        load_model(bad)
    assert "crafted" in str(info.value) and info.value.exit_code == 2


def test_a_checked_neighbours_model_predicts_as_before(tmp_path):
    from softlab.formats.contact_model import load_model
    from softlab.numerics import contact

    path, x = _model_file(tmp_path, "knn.skops", "knn")
    expected = contact.make_pipeline("knn").fit(
        x, np.array(contact.LABELS)[np.arange(240) % 12]).predict_proba(x[:40])
    np.testing.assert_array_equal(load_model(path)["pipeline"].predict_proba(x[:40]), expected)


# --- 7. damaged and crafted sessions ------------------------------------------------------------
def _edit(path, change):
    with h5py.File(path, "a") as f:
        change(f)


def _replace(f, name, **kw):
    del f[name]
    f.create_dataset(name, **kw)


def _nest(f, depth):
    g = f["events"]
    for _ in range(depth):
        g = g.create_group("e")


CRAFTED = {
    "format_version text": (lambda f: f.attrs.__setitem__("format_version", "one"),
                            "format_version 'one'"),
    "channels not JSON": (lambda f: f["samples"].attrs.__setitem__("channels", "stretch1"),
                          "'channels' attribute of 'samples'"),
    "channels names a missing dataset": (
        lambda f: f["samples"].attrs.__setitem__("channels", json.dumps(["nothing"])),
        "no such dataset"),
    "t 2-D": (lambda f: _replace(f, "samples/t", data=np.zeros((200, 2))), "shape (200, 2)"),
    "t strings": (lambda f: _replace(f, "samples/t", data=np.array([b"x"] * 200)),
                  "not numbers"),
    "samples a dataset": (lambda f: (f.__delitem__("samples"),
                                     f.create_dataset("samples", data=np.zeros(3))),
                          "'samples' is a dataset"),
    "events 40 deep": (lambda f: _nest(f, 40), "nests groups more than"),
    "stream named events": (lambda f: f["events"].attrs.__setitem__("kind", "stream"),
                            "'events' is marked as a stream"),
    "300-character name": (lambda f: f.move("truth", "t" * 300), "longer than 128 bytes"),
    "event times strings": (lambda f: _replace(f, "events/t", data=np.array([b"x"] * 3)),
                            "event log's 't'"),
}


@pytest.mark.parametrize("case", list(CRAFTED))
def test_a_crafted_session_is_one_line_exit_2_naming_the_file(tmp_path, cli, run, case):
    change, words = CRAFTED[case]
    _edit(run, change)
    before = sorted(p.name for p in tmp_path.iterdir())
    for args in (("inspect", run), ("export", run), ("plot", run)):
        assert_one_line_error(cli(*args), 2, str(run), words)
    assert sorted(p.name for p in tmp_path.iterdir()) == before


def test_hdf5_errors_inside_a_damaged_file_are_exit_2(tmp_path, cli, run):
    cut = tmp_path / "cut.h5"
    data = run.read_bytes()
    cut.write_bytes(data[: len(data) // 2])  # HDF5: "actual len exceeds EOA"
    for args in (("inspect", cut), ("export", cut, "-o", tmp_path / "csv")):
        assert_one_line_error(cli(*args), 2, str(cut))
    assert not (tmp_path / "csv").exists()


# --- 13. rig files ------------------------------------------------------------------------------
SPERLING = (ROOT / "data" / "rigs" / "sperling-arm.toml").read_text()


@pytest.mark.parametrize(("edit", "words"), [
    (lambda t: t.replace("\nlength_m = 0.200", "\nlenght_m = 0.200", 1),
     ["unknown key 'geometry.lenght_m'", "did you mean 'length_m'"]),
    (lambda t: t.replace('board = "sperling-arm"', 'bord = "sperling-arm"', 1),
     ["unknown key 'serial.bord'", "did you mean 'board'"]),
    (lambda t: t.replace('name = "stretch1"', 'name = "t"', 1),
     ["channels[0].name", "other than t, seq"]),
    (lambda t: t.replace("\nlength_m = 0.200", "\nlength_m = 1e-300", 1),
     ["geometry.length_m", "between 1e-06 and 1000 m", "1e-300"]),
    (lambda t: t + "\nextra = " + "[" * 3000 + "]" * 3000 + "\n",
     ["nested too deep"]),
], ids=["misspelt-free-key", "misspelt-key", "channel-t", "absurd-length", "deep-nesting"])
def test_bad_rig_files_are_one_line_with_the_nearest_key(tmp_path, cli, edit, words):
    path = tmp_path / "bad.toml"
    path.write_text(edit(SPERLING))
    assert_one_line_error(cli("rigs", "show", path), 2, str(path), *words)


def test_a_new_free_key_stays_welcome(tmp_path, cli):
    path = tmp_path / "new.toml"
    path.write_text(SPERLING.replace("\nlength_m = 0.200", "\nlength_m = 0.200\n"
                                     "mid_length_m = 0.1", 1))
    assert cli("rigs", "show", path).code == 0


def test_a_missing_geometry_key_is_a_rig_error_with_a_suggestion():
    from softlab.errors import RigError
    from softlab.rigs import parse_rig

    rig = parse_rig(SPERLING.replace("\nlength_m = 0.200", "\nlenght_m = 0.200", 1)
                    .replace("lenght_m", "lenxth_m"))
    with pytest.raises(RigError, match="no geometry key 'length_m'.*did you mean 'lenxth_m'"):
        rig.geometry["length_m"]


# --- 15. CSV name collisions --------------------------------------------------------------------
def test_groups_whose_csv_names_collide_each_get_their_own_file(tmp_path, cli, run):
    from softlab.formats.export import csv_names

    assert csv_names(["a/b", "a__b", "A__B", "events"]) == [
        "a__b.csv", "a__b~2.csv", "A__B~3.csv", "events~2.csv"]

    def copies(f):
        for name, scale in (("a/b", 1.0), ("a__b", 2.0)):
            f.copy(f["samples"], name)
            f[name]["stretch1"][...] = f["samples"]["stretch1"][...] * scale
    _edit(run, copies)
    out = tmp_path / "csv"
    result = cli("export", run, "-o", out, "--force")
    assert result.code == 0, result
    with SessionReader(run) as r:
        want = {"a/b": r.stream("a/b")["stretch1"], "a__b": r.stream("a__b")["stretch1"]}
    files = {p.name for p in out.iterdir()}
    assert {"a__b.csv", "a__b~2.csv", "samples.csv", "events.csv"} <= files
    import csv

    def column(name):
        with open(out / name, newline="") as fh:
            rows = list(csv.reader(fh))
        k = rows[0].index("stretch1 [ohm]")
        return np.array([float(row[k]) for row in rows[1:]])
    got = {column("a__b.csv")[1], column("a__b~2.csv")[1]}
    assert got == {want["a/b"][1], want["a__b"][1]}  # both groups, bit for bit


def test_a_commands_inputs_are_forgotten_when_it_ends(tmp_path, cli, run):
    """Declared inputs belong to one command: after it, the same process may write that file."""
    from softlab.store import ColumnSpec, SessionWriter

    assert cli("inspect", run).code == 0
    w = SessionWriter(run, rig_text="", rig_name="r", device_url="sim://x",
                      device_info={"protocol": 1}, protocol="record", params={},
                      streams={"samples": [ColumnSpec("a", "m")]}, force=True)
    w.close("ok")
    with SessionReader(run) as r:
        assert r.attr("rig_name") == "r"
