"""CLI of contact localization (Squishy): record-contact, train-contact, detect-contact.

``softlab record-contact --device sim://squishy -o campaign.h5 [--trials N]`` runs the campaign
of ``protocols/squishy-contact.toml``; ``softlab train-contact campaign.h5 -o model.skops
[--classifier rf|all] [--plot DIR] [--json]`` evaluates and saves a classifier;
``softlab detect-contact --model model.skops --device URL`` classifies contact events live.
The demo step runs a small simulated campaign in virtual time, trains on it and detects a few
pushes. docs/contact.md describes the files and the simulated pusher.
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path
from typing import Annotated, Any

import typer

from softlab.commands.ui import (
    SetOption,
    Table,
    TrackerOpt,
    input_argument,
    input_option,
    output_option,
    param_options,
    protocol_sets,
    rig_option,
)
from softlab.params.contact import CONTACT

KPA = 1e-3


def _kpa(pa: float) -> str:
    return f"{pa * KPA:.2f}"


# --- record-contact ------------------------------------------------------------------------
def campaign_detail(trials: int):
    """What the shared display says about a campaign, from the runner's phase events."""
    def detail(state) -> str:
        info = state.phase_info
        kpa = f"{info['pressure_pa'] / 1000:.2f} kPa" if "pressure_pa" in info else ""
        if state.phase == "trial":
            return f"trial {info.get('trial', 0) + 1}/{trials} {info.get('label', '')} at {kpa}"
        if state.phase in ("settle", "reference"):
            return f"{state.phase} at {kpa}"
        return {"sweep": "free-space sweep"}.get(state.phase, state.phase)

    return detail


def _campaign_summary(path: Path) -> dict:
    from softlab.store import SessionReader

    with SessionReader(path) as reader:
        summary = reader.summary()
        events = reader.events()
    trials = [e for e in events if e[1] == "phase" and e[2].get("name") == "trial"]
    skipped = [e for e in events if e[1] == "phase" and e[2].get("name") == "skipped"]
    summary["trials"] = len(trials)
    summary["skipped"] = len(skipped)
    return summary


# --- train-contact -------------------------------------------------------------------------
def comparison_table(evaluations, chosen: str) -> Table:
    from softlab.numerics.contact import CLASSIFIERS

    table = Table(title="contact classifiers · accuracy (%)")
    table.add_column("classifier", style="bold")
    table.add_column("held-out trials", justify="right")
    table.add_column("random 80/20", justify="right")
    table.add_column("fit s", justify="right")
    for e in sorted(evaluations, key=lambda e: -e.grouped_accuracy):
        mark = " ◀ saved" if e.classifier == chosen else ""
        table.add_row(f"{e.classifier} ({CLASSIFIERS[e.classifier]}){mark}",
                      f"{100 * e.grouped_accuracy:.1f}", f"{100 * e.random_split_accuracy:.1f}",
                      f"{e.fit_s:.2f}")
    table.caption = ("held-out trials: grouped 5-fold evaluation, every trial tested once and "
                     "never trained on (the honest figure); random 80/20: the paper's split of "
                     "the samples, whose trials sit on both sides")
    return table


def confusion_table(evaluation) -> Table:
    labels = evaluation.labels
    table = Table(title=f"confusion ({evaluation.classifier}, held-out trials): rows true, "
                  "columns predicted")
    table.add_column("", style="bold")
    for label in labels:
        table.add_column(label, justify="right")
    for i, label in enumerate(labels):
        cells = []
        for j in range(len(labels)):
            n = int(evaluation.confusion[i, j])
            cells.append(("[green]" if i == j else "[red]") + str(n) + "[/]" if n else "·")
        table.add_row(label, *cells)
    return table


def train_json(result, output: Path, plots: list[Path]) -> dict:
    e = result.chosen
    return {
        "classifier": e.classifier,
        "grouped_accuracy": e.grouped_accuracy,
        "random_split_accuracy": e.random_split_accuracy,
        "labels": list(e.labels),
        "confusion": e.confusion.tolist(),
        "n_trials": int(result.campaign.n_trials),
        "n_samples": int(len(result.campaign.y)),
        "fit_s": result.fit_s,
        "comparison": {x.classifier: {"grouped_accuracy": x.grouped_accuracy,
                                      "random_split_accuracy": x.random_split_accuracy,
                                      "fit_s": x.fit_s} for x in result.evaluations},
        "files": [f["path"] for f in result.campaign.files],
        "model": str(output),
        "plots": [str(p) for p in plots],
    }


# --- detect-contact ------------------------------------------------------------------------
class DetectDisplay:
    """A live table of contact events: label and confidence as each is seen and when it ends."""

    def __init__(self, console, classes, show_truth: bool, limit: int = 20):
        self.console = console
        self.classes = classes
        self.show_truth = show_truth
        self.limit = limit
        self.rows: list = []
        self.live = None

    def table(self) -> Table:
        table = Table(title="contact events (bounding sphere)")
        for col in ("#", "t s", "kPa", "label", "confidence", "samples"):
            table.add_column(col, justify="right" if col != "label" else "left")
        if self.show_truth:
            table.add_column("true")
        for k, event in list(enumerate(self.rows, 1))[-self.limit:]:
            label, confidence = event.label(self.classes)
            open_ = event.end_t is None
            cells = [str(k), f"{event.start_t:.1f}", _kpa(event.pressure),
                     f"{label}{' …' if open_ else ''}", f"{100 * confidence:.0f} %",
                     str(event.samples)]
            if self.show_truth:
                truth = event.truth or "?"
                ok = event.truth is not None and label == event.truth
                cells.append(f"[{'green' if ok else 'red'}]{truth}[/]" if event.truth else truth)
            table.add_row(*cells)
        return table

    def __enter__(self):
        from rich.live import Live

        self.live = Live(self.table(), console=self.console, refresh_per_second=4,
                         transient=False)
        self.live.start()
        return self

    def __exit__(self, *exc):
        if self.live is not None:
            self.live.update(self.table())
            self.live.stop()
            if not self.console.is_terminal:
                self.console.line()

    def __call__(self, kind, event) -> None:
        if kind == "open":
            self.rows.append(event)
        if self.live is not None:
            self.live.update(self.table())


def detect_json(result, report, device: str) -> dict:
    events = []
    for e in report.events:
        label, confidence = e.label(report.labels)
        events.append({"start_t": e.start_t, "end_t": e.end_t, "pressure_pa": e.pressure,
                       "label": label, "confidence": confidence, "samples": e.samples,
                       "first_label": e.first_label, "truth": e.truth,
                       "predict_ms": e.predict_ms})
    ms = report.predict_ms
    return {"device": device, "events": events, "n_events": len(events),
            "accuracy": report.accuracy, "tip_source": report.tip_source,
            "predict_ms_mean": float(sum(ms) / len(ms)) if ms else None,
            "predict_ms_max": float(max(ms)) if ms else None,
            "exit_status": result.exit_status, "reason": result.reason}


# --- registration --------------------------------------------------------------------------
def register(app: typer.Typer) -> None:
    @app.command("record-contact")
    @param_options(CONTACT)
    def record_contact(
        output: Annotated[Path, output_option("--output", "-o",
                                             help="Session file to write (.h5).")],
        device: Annotated[str, typer.Option(
            "--device", "-d", help="Device URL: sim://squishy[?seed=N&clock=virtual] (the "
            "simulated pusher does the pushing), a serial port (you push, prompted), ...")]
        = "sim://squishy",
        tracker: TrackerOpt = None,
        rig: Annotated[str | None, rig_option(
            "--rig", help="Rig name or rig file; by default the board's identification.")]
        = None,
        protocol: Annotated[Path | None, input_option(
            "--protocol", help="Campaign file or built-in name (default squishy-contact).")]
        = None,
        sweep_only: Annotated[bool, typer.Option(
            "--sweep-only", help="Record only the free-space sweep (6.89 -> 20.68 -> 6.89 kPa) "
            "for softlab estimate --model discs.")] = False,
        sets: SetOption = None,
        force: Annotated[bool, typer.Option("--force/--no-force",
                                            help="Overwrite an existing output.")] = False,
        as_json: Annotated[bool, typer.Option("--json",
                                              help="Print the file's summary as JSON.")] = False,
        named: dict[str, Any] | None = None,
    ) -> None:
        """Record a labelled contact campaign: 5 pressures x 12 labels x N trials (Squishy).

        Labels are discs 2-4 pushed from East, West (the fabric), South (the ground) or North.
        On a simulator the pusher pushes; on a real rig you are told where to push, and the
        bounding sphere around the free-space tip confirms each contact. Ctrl-C stops cleanly.

        Example: softlab record-contact --device "sim://squishy?clock=virtual" -o campaign.h5
        """
        from softlab.commands.ui import LiveDisplay, err, finish_run, print_result
        from softlab.device import open_device
        from softlab.protocols import contact as pc
        from softlab.store import check_output

        params = pc.load_protocol(protocol, {**protocol_sets(sets), **(named or {})})
        check_output(output, force)
        with open_device(device, rig, tracker=tracker) as dev:
            mode = pc.campaign_mode(dev)
            total = params.sweep_duration_s + params.settle_s if sweep_only else \
                params.duration_s()
            title = f"{'sweep' if sweep_only else 'contact campaign'} on {dev.rig.name} ({mode})"
            detail = campaign_detail(0 if sweep_only else params.n_trials)
            with LiveDisplay(err, total, title, detail) as display:
                result = pc.record_contact(dev, output, params, force=force,
                                           sweep_only=sweep_only, subscribers=[display],
                                           prompt=display.prompt)
        print_result(result, output)
        if as_json:
            print(json.dumps(_campaign_summary(output), indent=2))
        finish_run(result)

    @app.command("train-contact")
    def train_contact(
        files: Annotated[list[Path], input_argument(help="Contact campaign files (.h5).")],
        output: Annotated[Path, output_option("--output", "-o",
                                             help="Model file to write (.skops).")],
        classifier: Annotated[str, typer.Option(
            "--classifier", "-c", help="rf (random forest, the paper's), lr, nb, svm, knn, dt, "
            "or all: compare the six (and save rf, or --save best).")] = "rf",
        features: Annotated[str, typer.Option(
            "--features", help="Feature set: all, photocells, imus, pressure, or groups joined "
            "by + (photocells+imus).")] = "all",
        preprocess: Annotated[str, typer.Option(
            "--preprocess", help="auto (plain rf, dt, nb: the paper's forest; a scaler before "
            "lr, svm, knn), none, scale, or scale+pca.")] = "auto",
        save: Annotated[str | None, typer.Option(
            "--save", help="The classifier to save: one of those trained, or best (the best "
            "on held-out trials); default the one named, rf with --classifier all.")] = None,
        with_ablation: Annotated[bool, typer.Option(
            "--ablation", help="Also compare photocells, imus, pressure and all alone.")]
        = False,
        with_importances: Annotated[bool, typer.Option(
            "--importances", help="Permutation feature importances on held-out trials.")]
        = False,
        plot: Annotated[Path | None, output_option(
            "--plot", help="Folder for confusion.png and classifiers.png.")] = None,
        seed: Annotated[int, typer.Option("--seed", help="Seed of the splits and the "
                                          "classifiers.")] = 0,
        force: Annotated[bool, typer.Option("--force/--no-force",
                                            help="Overwrite an existing model file.")] = False,
        as_json: Annotated[bool, typer.Option(
            "--json", help="Print classifier, grouped_accuracy, random_split_accuracy, labels, "
            "confusion, n_trials (and more) as JSON.")] = False,
    ) -> None:
        """Train a contact classifier on labelled campaigns and save it (skops, never pickle).

        Features (the paper's): chamber pressure, IMU 1 roll and pitch, IMU 2 pitch in place of
        IMU 1's drifting yaw, the four photocell voltages. Reports accuracy on held-out trials
        (grouped: the honest figure) beside the paper's random 80/20 split of the samples, and
        the confusion matrix.

        Example: softlab train-contact campaign.h5 -o contact-model.skops --classifier all
        """
        from softlab.commands.ui import out
        from softlab.protocols import contact as pc
        from softlab.store import check_output, distinct_inputs

        files = distinct_inputs(files, "campaign file")  # a trial counts once
        check_output(output, force, inputs=files)
        if plot is not None:
            from softlab.plots.contact import FIGURES
            from softlab.plots.figures import check_figures

            check_figures(plot, FIGURES, force)
        result = pc.train_features(files, classifier, seed, features=features,
                                   preprocess=preprocess, save=save, with_ablation=with_ablation,
                                   with_importances=with_importances)
        pc.save_model(result.model, output, force=force)
        from softlab.plots.contact import write_plots

        plots = (write_plots(plot, result.evaluations, result.chosen, force=force) if plot
                 else [])
        if as_json:
            print(json.dumps({**train_json(result, output, plots),
                              **train_extras_json(result)}, indent=2))
            return
        c = result.campaign
        out.print(f"{len(c.y):,} labelled contact samples of {c.n_trials} trials from "
                  f"{len(c.files)} file(s), rig {c.rig_name}, tip from the {c.tip_source}",
                  highlight=False)
        out.print(comparison_table(result.evaluations, result.chosen.classifier))
        out.print(confusion_table(result.chosen))
        for table in extra_tables(result):
            out.print(table)
        out.print(f"saved {result.chosen.classifier} → {output} (fit {result.fit_s:.2f} s; "
                  f"{result.saved_because}; features {result.feature_set}, preprocessing "
                  f"{result.preprocess})", highlight=False, markup=False)
        for p in plots:
            out.print(f"plot: {p}", highlight=False, markup=False)

    @app.command("detect-contact")
    def detect_contact(
        model: Annotated[Path, input_option("--model", "-m",
                                            help="A model file from train-contact.")],
        device: Annotated[str, typer.Option(
            "--device", "-d", help="Device URL: sim://squishy (random simulated pushes), "
            "replay://campaign.h5?clock=virtual, a serial port (you push).")]
        = "sim://squishy",
        rig: Annotated[str | None, rig_option("--rig", help="Rig name or rig file.")] = None,
        pushes: Annotated[int | None, typer.Option(
            "--pushes", help="Simulator only: this many random pushes (default 12).")] = None,
        duration: Annotated[float | None, typer.Option(
            "--duration", help="Stop after this many seconds (default: until the replay ends "
            "or Ctrl-C).")] = None,
        output: Annotated[Path | None, output_option(
            "--output", "-o", help="Also keep the session with its detections (.h5).")]
        = None,
        seed: Annotated[int, typer.Option("--seed", help="Seed of the simulated pushes.")] = 0,
        tracker: TrackerOpt = None,
        force: Annotated[bool, typer.Option("--force/--no-force",
                                            help="Overwrite an existing output.")] = False,
        as_json: Annotated[bool, typer.Option("--json",
                                              help="Print the events as JSON.")] = False,
    ) -> None:
        """Classify contacts live: at each bounding-sphere event, the label and its confidence.

        The sphere sits around the free-space tip at the current pressure (from the model's
        training campaign); the tip comes from the tracker when the device has one, else from
        the photocells. On a replay of a campaign the true labels are shown beside.

        Example: softlab detect-contact --model contact-model.skops --device sim://squishy
        """
        from softlab.commands.ui import err, finish_run, print_result
        from softlab.device import open_device
        from softlab.errors import BadInput
        from softlab.protocols import contact as pc
        from softlab.store import check_output

        if output is not None:
            check_output(output, force, inputs=[model, device])
        bundle = pc.load_model(model)
        if duration is not None and not duration > 0:
            raise BadInput(f"--duration must be more than 0 s, got {duration:g}")
        with tempfile.TemporaryDirectory(prefix="softlab-detect-") as tmp:
            path = output if output is not None else Path(tmp) / "detect.h5"
            with open_device(device, rig, tracker=tracker) as dev:
                n = pushes
                if n is None and dev.can_push:
                    n = 12
                pc.check_detect(dev, bundle, n)
                show_truth = n is not None or dev.source_file is not None
                classes = [str(c) for c in bundle["pipeline"].classes_]
                with DetectDisplay(err, classes, show_truth) as display:
                    result, report = pc.detect_contact(
                        dev, bundle, path, force=force or output is None, duration_s=duration,
                        pushes=n, seed=seed, on_event=display)
            if output is not None:
                print_result(result, output)
        summary = detect_json(result, report, device)
        if as_json:
            print(json.dumps(summary, indent=2))
        else:
            acc = summary["accuracy"]
            ms = summary["predict_ms_mean"]
            err.print(f"{summary['n_events']} contact event(s)"
                      + (f", {100 * acc:.0f} % labelled right" if acc is not None else "")
                      + (f", prediction {ms:.2f} ms per event (max "
                         f"{summary['predict_ms_max']:.2f})" if ms is not None else ""),
                      highlight=False)
        finish_run(result)


#: The demo's contact campaign: the shipped protocol (protocols/squishy-contact.toml) with
#: these values in place of its own, read and checked as ``record-contact``'s named options
#: are. Its lowest and highest pressure, two trials of each label (the fewest a grouped
#: evaluation holds out), no free-space sweep, and each push held 1.2 s and released 1.0 s
#: (the file's 2.4 s and 1.8 s: the pusher's lag is 0.12 s): 117 s of virtual time instead
#: of 213 s, the plant's work about halved; the forest sees 6 samples of a push, not 12.
DEMO_CAMPAIGN: dict[str, Any] = {"trials": 2, "sweep": False, "hold_s": 1.2, "after_s": 1.0}


def demo_step(ctx) -> None:
    """A small simulated campaign in virtual time, a random forest trained on it, detections."""
    from softlab.device import open_device
    from softlab.protocols import contact as pc

    console = ctx.console
    folder = ctx.output_dir
    campaign = folder / "contact-campaign.h5"
    pressures = pc.load_protocol().pressures_pa
    params = pc.load_protocol(pressures_pa=(pressures[0], pressures[-1]), **DEMO_CAMPAIGN)
    console.print(f"[bold]contact[/bold]: a simulated campaign of {params.n_trials} pushes "
                  f"({len(params.pressures_pa)} pressures x {len(params.labels)} labels x "
                  f"{params.trials} trials, held {params.hold_s:g} s, virtual time) → "
                  f"{campaign}")
    with open_device("sim://squishy?seed=1&clock=virtual") as dev:
        result = pc.record_contact(dev, campaign, params, force=True)
    if result.exit_status != "ok":
        console.print(f"[red]contact campaign {result.exit_status}: {result.reason}[/red]")
        if result.exit_status == "interrupted":
            from softlab.commands.ui import finish_run

            finish_run(result)  # a stop signal stops the whole demo (128 + signal)
        return
    trained = pc.train([campaign], "rf", seed=0)
    model_path = pc.save_model(trained.model, folder / "contact-model.skops", force=True)
    e = trained.chosen
    console.print(f"  random forest: {100 * e.grouped_accuracy:.1f} % on held-out trials, "
                  f"{100 * e.random_split_accuracy:.1f} % on the paper's random split "
                  f"({len(trained.campaign.y):,} samples, {trained.campaign.n_trials} trials) "
                  f"→ {model_path}", highlight=False)
    model = pc.load_model(model_path)
    with open_device("sim://squishy?seed=2&clock=virtual") as dev:
        _result, report = pc.detect_contact(dev, model, folder / "contact-detect.h5",
                                            force=True, pushes=6, seed=4, params=params)
    for event in report.events:
        label, confidence = event.label(report.labels)
        mark = "✓" if label == event.truth else f"✗ (pushed {event.truth})"
        console.print(f"  contact at {event.pressure * KPA:.2f} kPa: {label} "
                      f"({100 * confidence:.0f} %) {mark}", highlight=False)


# --- what train-contact prints --------------------------------------------------------------
def train_extras_json(result) -> dict[str, Any]:
    """The keys ``train-contact --json`` adds: saved_because, features, preprocess, ablation,
    permutation_importance (SI: accuracies as fractions)."""
    out: dict[str, Any] = {"saved_because": result.saved_because,
                           "feature_set": result.feature_set,
                           "features_used": list(result.model["features_used"]),
                           "preprocess": result.preprocess}
    if result.ablation:
        out["ablation"] = result.model["evaluation"]["ablation"]
    if result.importances is not None:
        out["permutation_importance"] = result.model["evaluation"]["permutation_importance"]
    return out


def extra_tables(result) -> list:
    """Rich tables: the ablation (accuracy per feature set) and the importances."""
    tables = []
    if result.ablation:
        t = Table(title=f"feature sets · {result.chosen.classifier} · accuracy (%)")
        t.add_column("features", style="bold")
        t.add_column("columns")
        t.add_column("held-out trials", justify="right")
        t.add_column("random 80/20", justify="right")
        for a in result.ablation:
            t.add_row(a.feature_set, ", ".join(a.features),
                      f"{100 * a.evaluation.grouped_accuracy:.1f}",
                      f"{100 * a.evaluation.random_split_accuracy:.1f}")
        tables.append(t)
    if result.importances is not None:
        t = Table(title=f"permutation importance · {result.chosen.classifier} · held-out "
                        "trials (accuracy drop, points)")
        t.add_column("feature", style="bold")
        t.add_column("mean", justify="right")
        t.add_column("std", justify="right")
        for f, (m, s) in sorted(result.importances.items(), key=lambda kv: -kv[1][0]):
            t.add_row(f, f"{100 * m:.1f}", f"{100 * s:.1f}")
        tables.append(t)
    return tables
