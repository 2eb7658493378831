"""What a lab sees (issue 22): results that warn (and ``--strict``), replays to the end of the
file, the hint for a built-in protocol given as a missing path."""

from __future__ import annotations

import json
import re
from types import SimpleNamespace

import numpy as np
import pytest

from softlab.commands.motion import control_warnings, move_warnings
from softlab.store import SessionReader

from .conftest import REPLAYS, assert_one_line_error

ARM_REPLAY = REPLAYS / "sperling-arm-pull.h5"


# --- results built on flagged samples warn; --strict exits 4 ---------------------------------
def _fake_calibration(monkeypatch, outside: float):
    """A calibration whose lengths are the true ones, with the first ``outside`` share of the
    samples outside its range (the cc model flags those ``out_of_range``)."""
    from softlab.protocols import estimate as protocol

    with SessionReader(ARM_REPLAY) as r:
        truth = r.stream("truth")
    first_inside = truth["t"][int(np.ceil(outside * len(truth["t"])))]

    class Fake:
        def check_rig(self, rig):
            pass

        def apply(self, samples):
            n = len(samples["t"])
            lengths = {f"stretch{i}": truth[f"sensor_length{i}"][:n] for i in (1, 2, 3)}
            inside = samples["t"] >= first_inside
            return SimpleNamespace(lengths=lengths, in_range={k: inside for k in lengths},
                                   reference={})

    monkeypatch.setattr(protocol, "load_calibration", lambda path, rig: Fake())


def test_a_result_mostly_on_flagged_samples_warns_and_strict_exits_4(cli, monkeypatch):
    with SessionReader(ARM_REPLAY) as r:
        n = r.stream_length("samples")
    _fake_calibration(monkeypatch, 0.75)
    result = cli("estimate", ARM_REPLAY, "--model", "cc", "--calibration", "cal.h5")
    assert result.code == 0, result
    flagged = int(np.ceil(0.75 * n))
    text = " ".join(result.out.split())
    assert f"warning: cc: {flagged:,} of {n:,} samples" in text
    assert "calibrate over the range" in text
    strict = cli("estimate", ARM_REPLAY, "--model", "cc", "--calibration", "cal.h5",
                 "--strict", "--json")
    assert strict.code == 4, strict
    report = json.loads(strict.out)
    (m,) = report["models"]
    assert m["flags"]["out_of_range"] == flagged
    assert report["warnings"] and report["warnings"][0].startswith("cc: ")
    assert "warning" in strict.err


def test_a_result_mostly_on_nominal_samples_does_not_warn(cli, monkeypatch):
    _fake_calibration(monkeypatch, 0.25)
    result = cli("estimate", ARM_REPLAY, "--model", "cc", "--calibration", "cal.h5",
                 "--strict", "--json")
    assert result.code == 0, result
    assert json.loads(result.out)["warnings"] == []


def test_move_warnings_name_the_counters_and_the_tracked_error():
    summary = {"targets": 12, "reached": 12, "tracking_rmse_m": 0.0176}
    (line,) = move_warnings(summary, 0.005)
    assert "17.6 mm RMS" in line and "12/12" in line
    assert move_warnings({**summary, "tracking_rmse_m": 0.004}, 0.005) == []
    assert move_warnings({**summary, "tracking_rmse_m": None}, 0.005) == []
    (line,) = move_warnings({**summary, "reached": 10, "tracking_rmse_m": None}, 0.005)
    assert line.startswith("2 of 12 targets not reached by the counters")


def test_control_that_never_settles_says_so_and_strict_exits_4(cli, tmp_path):
    out = tmp_path / "c.h5"
    result = cli("control", "--device", "sim://sperling-arm?clock=virtual&seed=1", "--tendon",
                 "1", "--step", "-0.01", "--duration", "1", "--no-plot", "-o", out, "--json",
                 "--strict")
    assert result.code == 4, result
    summary = json.loads(result.out)
    assert summary["truth_settling_time_s"] is None  # the true length never entered 2 %
    assert any("true tendon length did not settle" in w for w in summary["warnings"])
    assert "did not settle" in " ".join(result.err.split())
    assert control_warnings({**summary, "steps": []}) == []


# --- replays run to the end of their file ----------------------------------------------------
def test_a_replay_records_to_the_end_of_its_file(cli, tmp_path):
    source = tmp_path / "long.h5"
    assert cli("record", "-d", "sim://sperling-arm?clock=virtual&seed=3", "--duration", "12",
               "--rate", "50", "-o", source).code == 0
    copy = tmp_path / "copy.h5"
    result = cli("record", "-d", f"replay://{source}?clock=virtual", "-o", copy)
    assert result.code == 0, result
    assert "the replay ended" in result.err
    with SessionReader(source) as a, SessionReader(copy) as b:
        assert b.stream_length() == a.stream_length() == 600
        np.testing.assert_array_equal(b.stream("samples", ["stretch1"])["stretch1"],
                                      a.stream("samples", ["stretch1"])["stretch1"])
    short = tmp_path / "short.h5"
    assert cli("record", "-d", f"replay://{source}?clock=virtual", "--duration", "3", "-o",
               short).code == 0
    with SessionReader(short) as r:
        assert r.stream_length() == pytest.approx(150, abs=1)


# --- a built-in protocol given as a missing path gets the hint ----------------------------------
@pytest.mark.parametrize("args", [
    ["calibrate", "-p", "protocols/sperling-cycles.toml", "-o", "cal.h5"],
    ["record-protocol", "protocols/lvpcc-56.toml", "-o", "x.h5"],
    ["move", "--trajectory", "protocols/circle.toml"],
    ["steer", "protocols/growing-steering.toml", "-o", "s.h5"],
])
def test_a_missing_protocol_path_names_the_builtin(cli, tmp_path, monkeypatch, args):
    monkeypatch.chdir(tmp_path)
    stem = args[2 if args[0] in ("calibrate", "move") else 1].split("/")[-1][:-5]
    assert_one_line_error(cli(*args), 2, "does not exist", f"give it as '{stem}'")
    assert not list(tmp_path.iterdir())


# --- boolean options are flags, shown without a value ------------------------------------------
def _commands():
    import typer

    from softlab.cli import app

    root = typer.main.get_command(app)
    out = []
    for name, cmd in root.commands.items():
        subs = getattr(cmd, "commands", None)
        out += [[name, sub] for sub in subs] if subs else [[name]]
    return out


def test_the_readme_names_the_papers_once_and_no_seed_numbers():
    from .conftest import ROOT

    text = (ROOT / "README.md").read_text(encoding="utf-8")
    assert re.search(r"seeds? 00[0-4]", text, re.I) is None
    sources = text.split("## Sources", 1)[1].split("\n## ", 1)[0]
    for name in ("Sorensen & Killpack", "Squishy", "Maselli et al.", "Sperling 2018",
                 "the growing-robot paper"):
        assert f"**{name}**" in sources


def test_no_option_shows_a_bool_value_and_force_has_its_negative(cli, monkeypatch):
    monkeypatch.setenv("COLUMNS", "200")
    commands = _commands()
    assert len(commands) > 20
    for words in commands:
        result = cli(*words, "--help")
        assert result.code == 0, (words, result)
        assert "<bool>" not in result.out, words
        assert re.search(r"seeds? 00[0-4]", result.out, re.I) is None, words  # the papers' names
        assert re.search(r"protocols/[\w-]+\.toml", result.out) is None, words  # built-in names
    help_text = cli("record", "--help").out
    assert "--no-force" in help_text and "--json" in help_text


def test_a_flag_given_a_value_is_one_line_naming_the_flag(cli, tmp_path):
    result = cli("record", "-o", tmp_path / "x.h5", "--force", "true")
    assert_one_line_error(result, 2, "--force is a flag and takes no value")
    assert not (tmp_path / "x.h5").exists()


# --- every softlab file kind: inspect shows it, others name it; export writes every group -------
def _calibration_file(path):
    from softlab.formats.calibration import save_calibration
    from softlab.numerics.calibration import Calibration, Curve, SensorCalibration

    sensors = [SensorCalibration(
        sensor=f"stretch{i}", kind="poly", reference=f"sensor_length{i}",
        curve=Curve.from_power([2e-5, 0.12], (3000.0, 4000.0)),
        quality={"r2": 0.99, "residual_rmse_m": 4e-4},
        range={"resistance_ohm": [3000.0, 4000.0], "length_m": [0.18, 0.2]},
    ) for i in (1, 2, 3)]
    cal = Calibration(rig="sperling-arm", sensors=sensors, protocol="sperling-cycles")
    r = np.linspace(3000.0, 4000.0, 7)
    cal.points = {s.sensor: {"resistance_ohm": r, "length_m": s.curve(r)} for s in sensors}
    return save_calibration(cal, path)


def test_inspect_shows_the_rate_achieved_and_each_channels_range(cli, monkeypatch):
    monkeypatch.setenv("COLUMNS", "200")
    summary = json.loads(cli("inspect", ARM_REPLAY, "--json").out)
    with SessionReader(ARM_REPLAY) as r:
        samples, truth = r.stream("samples"), r.stream("truth")
    t = samples["t"]
    assert summary["rate_hz"] == pytest.approx((len(t) - 1) / (t[-1] - t[0]), rel=1e-12)
    for name in summary["channels"]:
        assert summary["channel_ranges"][name] == [float(np.min(samples[name])),
                                                   float(np.max(samples[name]))]
    assert summary["channel_ranges"]["truth/tip_z"][1] == float(np.max(truth["tip_z"]))
    text = cli("inspect", ARM_REPLAY).out
    assert "rate achieved" in text and f"{summary['rate_hz']:.2f} Hz" in text
    lo_mm = summary["channel_ranges"]["truth/tip_z"][0] * 1000
    assert f"{lo_mm:.6g}" in text  # lengths shown in mm


def test_a_calibration_file_is_named_where_a_session_is_expected(cli, tmp_path, monkeypatch):
    monkeypatch.setenv("COLUMNS", "200")
    cal = _calibration_file(tmp_path / "cal.h5")
    for command in ("estimate", "plot"):
        assert_one_line_error(cli(command, cal), 2, "is a calibration file (softlab calibrate)",
                              f"--calibration {cal}")
    result = cli("inspect", cal, "--json")
    assert result.code == 0, result
    info = json.loads(result.out)
    assert info["kind"] == "calibration" and info["rig"] == "sperling-arm"
    assert [s["sensor"] for s in info["sensors"]] == ["stretch1", "stretch2", "stretch3"]
    assert info["sensors"][0]["range"]["resistance_ohm"] == [3000.0, 4000.0]
    text = cli("inspect", cal).out
    assert "a calibration file" in text and "3000 – 4000" in text
    archive = tmp_path / "model.skops"
    import zipfile

    with zipfile.ZipFile(archive, "w") as z:
        z.writestr("schema.json", "{}")
    assert_one_line_error(cli("estimate", archive), 2, "zip archive", "detect-contact --model")
    assert_one_line_error(cli("inspect", archive), 2, "not a softlab contact model")


def test_export_writes_the_estimates_and_says_what_it_left_out(cli, tmp_path):
    from scipy.io import loadmat

    est = tmp_path / "est.h5"
    assert cli("estimate", ARM_REPLAY, "--model", "cc", "-o", est).code == 0
    result = cli("export", est, "-o", tmp_path / "csv")
    assert result.code == 0, result
    table = tmp_path / "csv" / "estimates__cc.csv"
    assert table.exists()
    header = table.read_text().splitlines()[0].split(",")
    assert header[:2] == ["t [s]", "flags [1]"] and "tip_z [m]" in header
    values = np.loadtxt(table, delimiter=",", skiprows=1)
    with SessionReader(est) as r:
        tip = r.file["estimates/cc/tip"][()]
        t = r.stream("samples", ["t"])["t"]
        kappa = r.file["estimates/cc/params/kappa"][()]
    np.testing.assert_array_equal(values[:, 0], t)  # exact: repr round trip
    np.testing.assert_array_equal(values[:, header.index("tip_z [m]")], tip[:, 2])
    params = (tmp_path / "csv" / "estimates__cc__params.csv").read_text().splitlines()
    assert "kappa [1/m]" in params[0].split(",")
    assert float(params[1].split(",")[params[0].split(",").index("kappa [1/m]")]) == kappa[0]
    err = " ".join(result.err.split())
    assert "not exported: wire" in err and "attributes" in err
    mat = tmp_path / "est.mat"
    assert cli("export", est, "-f", "mat", "-o", mat).code == 0
    m = loadmat(mat, simplify_cells=True)
    np.testing.assert_array_equal(m["estimates_cc"]["data"]["tip_x"], tip[:, 0])
    assert json.loads(m["estimates_cc"]["attributes"]["metrics"])["model"] == "cc"


def test_export_of_a_calibration_file_writes_its_points(cli, tmp_path):
    from softlab.formats.calibration import load_calibration

    cal = _calibration_file(tmp_path / "cal.h5")
    loaded = load_calibration(cal)
    result = cli("export", cal, "-f", "mat", "-o", tmp_path / "cal.mat")
    assert result.code == 0, result
    from scipy.io import loadmat

    m = loadmat(tmp_path / "cal.mat", simplify_cells=True)
    assert m["file"]["format"] == "softlab-calibration"
    spec = json.loads(m["calibration"]["attributes"]["spec"])
    assert spec["rig"] == loaded.rig == "sperling-arm"
    points = m["calibration_points_stretch2"]["data"]
    np.testing.assert_array_equal(points["length_m"], loaded.points["stretch2"]["length_m"])
    assert cli("export", cal, "-o", tmp_path / "csv").code == 0
    csv = np.loadtxt(tmp_path / "csv" / "calibration__points__stretch1.csv", delimiter=",",
                     skiprows=1)
    np.testing.assert_array_equal(csv[:, 1], loaded.points["stretch1"]["resistance_ohm"])


# --- tables and the live display read whole; live values and sparklines ------------------------
def test_sparkline_scales_bins_and_marks_gaps():
    from softlab.commands.ui import SPARKS, sparkline

    assert sparkline(range(8)) == SPARKS
    assert sparkline([5.0] * 30) == SPARKS[0] * 24  # flat: the lowest glyph, one per bin
    # 48 samples in 24 bins: each glyph is the mean of two, a straight ramp gives every level
    ramp = sparkline(np.linspace(0.0, 1.0, 48))
    means = np.linspace(0.0, 1.0, 48).reshape(24, 2).mean(axis=1)
    assert ramp == "".join(SPARKS[int(round(m * 7))] for m in means)
    assert sparkline([np.nan, 1.0, 2.0]) == " " + SPARKS[0] + SPARKS[-1]


def test_live_values_are_shown_with_their_unit():
    from softlab.commands.ui import value_text

    assert value_text(0.19512, "m") == "195.12 mm"
    assert value_text(np.pi / 2, "rad") == "90.0°"
    assert value_text(3930.0, "ohm") == "3930 ohm"
    assert value_text(float("nan"), "ohm") == "– ohm"


def _state(elapsed, samples):
    return SimpleNamespace(elapsed_s=elapsed, samples=samples, lost=0, corrupt=0,
                           phase="record", rate_hz=100.0)


def _batch(n, start=0):
    t = np.arange(start, start + n) / 100.0
    return SimpleNamespace(values=np.column_stack([3900 + 10 * np.sin(t), 0.2 + 0 * t]))


def test_outside_a_terminal_the_live_display_prints_whole_lines_at_most_once_a_second():
    import io

    from rich.console import Console

    from softlab.commands.ui import LiveDisplay

    buf = io.StringIO()
    title = "recording a-rig-with-a-rather-long-name-indeed on sim://it"
    with LiveDisplay(Console(file=buf, width=40), 10.0, title,
                     channels=[("stretch1", "ohm"), ("tip_z", "m")]) as live:
        for k in range(50):  # 50 batches in well under a second of wall time
            live(_batch(10, 10 * k), _state(0.1 * (k + 1), 10 * (k + 1)))
    lines = buf.getvalue().splitlines()
    assert 2 <= len(lines) <= 3  # the first, maybe one a second later, and the last
    assert lines[0].startswith(title + ": 0.1/10.0 s")
    assert lines[-1].startswith(title + ": 5.0/10.0 s, record, 500 samples")
    assert "tip_z 200.00 mm" in lines[-1] and "…" not in buf.getvalue()


def test_a_narrow_terminal_drops_columns_before_it_cuts_names():
    import io

    from rich.console import Console

    from softlab.commands.ui import LiveDisplay, sparkline

    buf = io.StringIO()
    console = Console(file=buf, width=60, force_terminal=True, color_system=None)
    live = LiveDisplay(console, 10.0, "recording sperling-arm", channels=[("stretch1", "ohm")])
    batch = _batch(300)
    batch.values = batch.values[:, :1]
    live(batch, _state(3.0, 300))
    live.progress.refresh()
    live.__exit__(None, None, None)
    text = buf.getvalue()
    assert "recording sperling-arm" in text and "3.0/10.0 s" in text and "record" in text
    assert "…" not in text
    assert "stretch1" in text and sparkline(batch.values[-500:, 0]) in text


def test_tables_print_whole_when_piped(monkeypatch):
    import io

    from rich.table import Table

    from softlab.commands.ui import _Console

    buf = io.StringIO()
    console = _Console(file=buf, width=80)
    t = Table(title="pattern errors")
    for name in ("pattern", "file", "tip RMSE x mm", "tip RMSE y mm", "tip RMSE z mm",
                 "NRMSE x %", "NRMSE y %"):
        t.add_column(name)
    t.add_row("pattern1", "p1-run-with-a-long-name.h5", "1.234", "2.345", "3.456", "4.5",
              "5.6")
    console.print(t)
    text = buf.getvalue()
    assert "p1-run-with-a-long-name.h5" in text and "tip RMSE z mm" in text
    assert "…" not in text and console.width == 80


# --- figures: one colour per model, bars from zero, flagged results say so --------------------
def test_every_model_has_its_own_colour_in_every_figure():
    from softlab.estimators import available
    from softlab.plots.figures import MODEL_COLOURS, model_colour

    models = [m for m in available() if m != "truth"]
    colours = [model_colour(m) for m in models]
    assert len(set(colours)) == len(colours), dict(zip(models, colours, strict=True))
    assert model_colour("truth") not in colours
    assert model_colour("a-new-model") == model_colour("a-new-model")  # by name, not place
    assert model_colour("a-new-model") not in MODEL_COLOURS.values()


def test_a_figure_on_mostly_flagged_samples_says_so(tmp_path):
    import matplotlib

    from softlab.plots import estimates

    ok = SimpleNamespace(model="lvpcc", metrics={"samples": 100, "flags": {"nominal": 90}})
    bad = SimpleNamespace(model="cc", metrics={"samples": 100, "flags": {"nominal": 3}})
    assert estimates.flagged_note([ok]) == ""
    note = estimates.flagged_note([ok, bad])
    assert note.startswith("mostly flagged samples (cc 97 % flagged)")
    drawn = {}
    matplotlib.use("Agg", force=True)
    import matplotlib.figure

    save = matplotlib.figure.Figure.savefig

    def keep(fig, path, *a, **k):
        drawn["fig"] = fig
        return save(fig, path, *a, **k)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(matplotlib.figure.Figure, "savefig", keep)
        estimates.error_per_marker(tmp_path / "e.png", {"cc": np.array([0.0098]),
                                                        "lvpcc": np.array([0.002])},
                                   ["tip"], note=note)
    (ax,) = drawn["fig"].axes
    bars = [p.get_height() for p in ax.patches]
    assert bars == pytest.approx([9.8, 2.0])  # one bar per model, mm
    assert ax.get_ylim()[0] == 0.0 and ax.get_title() == note
    assert [p.get_facecolor() for p in ax.patches] == [
        matplotlib.colors.to_rgba("tab:green"), matplotlib.colors.to_rgba("black")]


# --- softlab watch: the channels drawn live --------------------------------------------------
def test_watch_redraws_a_png_in_place_without_a_display(cli, tmp_path, monkeypatch):
    import matplotlib.image

    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    png = tmp_path / "live.png"
    result = cli("watch", "sim://sperling-arm?clock=virtual&seed=2", "-o", png, "--duration",
                 "2", "--every", "0.5", "--rate", "50")
    assert result.code == 0, result
    err = " ".join(result.err.split())
    frames = int(re.search(r"drew (\d+) frames of (\d+) samples", err).group(1))
    assert 4 <= frames <= 6  # every 0.5 s of 2 s, and the last
    assert int(re.search(r"frames of (\d+) samples", err).group(1)) == pytest.approx(100, abs=3)
    image = matplotlib.image.imread(png)
    assert image.shape[0] > 200 and image.shape[1] > 400
    assert [p.name for p in tmp_path.iterdir()] == ["live.png"]  # no temporary left
    assert_one_line_error(cli("watch", tmp_path / "none.h5"), 2, "neither a device URL")
    assert_one_line_error(cli("watch", "--every", "0", "-o", png), 2, "--every")
    result = cli("watch", ARM_REPLAY, "-o", tmp_path / "replay.png", "--every", "1")
    assert result.code == 0, result
    with SessionReader(ARM_REPLAY) as r:
        n = r.stream_length()
    assert f"of {n:,} samples" in " ".join(result.err.split())  # the whole file, played back


def test_a_narrow_terminal_drops_table_columns_and_says_which():
    import io

    from rich.table import Table

    from softlab.commands.ui import _Console

    console = _Console(file=io.StringIO(), force_terminal=True, width=70, color_system=None)
    t = Table(title="calibration")
    for name in ("sensor", "kind", "R²", "fit RMSE mm", "R range Ω", "length range mm",
                 "reference"):
        t.add_column(name)
    t.add_row("stretch1", "poly", "0.94814", "0.811", "3134.3 – 3736.3", "188.26 – 199.93",
              "sensor_length1")
    console.print(t)
    text = console.file.getvalue()
    assert "…" not in text and "stretch1" in text and "3134.3 – 3736.3" in text
    assert "sensor_length1" not in text  # dropped whole, not cut
    assert "length range mm, reference" in " ".join(text.split())
    assert max(len(line) for line in text.splitlines()) <= 70
    wide = _Console(file=io.StringIO(), force_terminal=True, width=200, color_system=None)
    wide.print(t)
    assert "sensor_length1" in wide.file.getvalue()  # a wide terminal keeps every column
