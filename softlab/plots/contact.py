"""The figures of a contact classifier (``softlab train-contact --plot``): the confusion matrix
of the saved classifier on held-out trials and the classifiers' accuracies."""

from __future__ import annotations

from pathlib import Path

#: The files :func:`write_plots` writes.
FIGURES = ("confusion.png", "classifiers.png")


def write_plots(folder: Path, evaluations, chosen, *, force: bool = False) -> list[Path]:
    """confusion.png (the saved classifier, held-out trials) and classifiers.png."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    from softlab.errors import BadInput
    from softlab.plots.figures import save_png

    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise BadInput(f"cannot create the plot folder '{folder}': {exc}") from None
    paths = []
    cm = chosen.confusion
    fig, ax = plt.subplots(figsize=(6.4, 5.6))
    ax.imshow(cm, cmap="Blues")
    ax.set_xticks(range(len(chosen.labels)), chosen.labels)
    ax.set_yticks(range(len(chosen.labels)), chosen.labels)
    ax.set_xlabel("predicted")
    ax.set_ylabel("true")
    for i in range(cm.shape[0]):
        for j in range(cm.shape[1]):
            if cm[i, j]:
                ax.text(j, i, str(cm[i, j]), ha="center", va="center", fontsize=7,
                        color="white" if cm[i, j] > cm.max() / 2 else "black")
    ax.set_title(f"{chosen.classifier}: {100 * chosen.grouped_accuracy:.1f} % on held-out trials")
    paths.append(save_png(fig, folder / "confusion.png", force=force, dpi=120))
    fig, ax = plt.subplots(figsize=(7.6, 3.6))
    names = [e.classifier.upper() for e in evaluations]
    x = range(len(evaluations))
    ax.bar([i - 0.2 for i in x], [100 * e.grouped_accuracy for e in evaluations], 0.4,
           label="held-out trials")
    ax.bar([i + 0.2 for i in x], [100 * e.random_split_accuracy for e in evaluations], 0.4,
           label="random 80/20")
    ax.set_xticks(list(x), names)
    ax.set_ylabel("accuracy (%)")
    ax.set_ylim(0, 100)  # bars from zero: their heights compare
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)  # off the bars
    paths.append(save_png(fig, folder / "classifiers.png", force=force, dpi=120))
    return paths


__all__ = ["FIGURES", "write_plots"]
