"""Contact classifiers by feature group: ablation, permutation importances, the model to save.

Seed 001 trains its classifiers on every sensor of Squishy together; a lab wants to know what
each sensor group brings. Here (``softlab train-contact --features ... --ablation
--importances``):

* **feature groups** (:data:`FEATURE_GROUPS`): ``pressure`` (the chamber pressure), ``imus``
  (IMU 1 roll and pitch, IMU 2 pitch), ``photocells`` (the four voltages), ``all``; a set may
  join groups with ``+`` (``photocells+imus``). The pipeline's first step selects the set's
  columns, so a model always takes the eight features of :data:`softlab.contact.FEATURES` as
  input and ``detect-contact`` runs any of them;
* **preprocessing only when asked** (:data:`PREPROCESS`): ``auto`` (the default: the plain
  classifier for the random forest, the decision tree and naive Bayes, which do not depend on
  the features' scales; a ``StandardScaler`` first for logistic regression, the SVM and
  k-nearest neighbours, whose margins and distances do, with a pressure in Pa beside voltages),
  ``none``, ``scale``, ``scale+pca`` (and a whitened PCA: softlab's earlier default for all);
* the **ablation table**: grouped (held-out trials) and random-split accuracy of the classifier
  on each of ``photocells``, ``imus``, ``pressure`` and ``all``;
* **permutation importances** (``sklearn.inspection.permutation_importance``) on held-out
  trials: for each grouped fold the model is fitted on the other trials and each feature column
  of the held-out ones is shuffled ``n_repeats`` times; the importance is the mean drop in
  accuracy, weighted by fold size (a column the set does not use scores exactly 0);
* **the model saved**: the classifier named with ``--classifier``; with ``all``, the paper's
  random forest unless ``--save best`` asks for the best grouped accuracy (the JSON and the
  table say which and why).
"""

from __future__ import annotations

import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from softlab.errors import BadInput
from softlab.numerics import contact

FEATURE_GROUPS: dict[str, tuple[str, ...]] = {
    "pressure": ("chamber_pressure",),
    "imus": ("imu1_roll", "imu1_pitch", "imu2_pitch"),
    "photocells": ("photocell1", "photocell2", "photocell3", "photocell4"),
    "all": contact.FEATURES,
}
PREPROCESS = ("auto", "none", "scale", "scale+pca")
#: Classifiers that do not depend on the features' scales: ``auto`` gives them no preprocessing.
SCALE_FREE = ("rf", "dt", "nb")


def resolve_preprocess(name: str, preprocess: str) -> str:
    """``auto`` -> ``none`` for the scale-free classifiers, ``scale`` for the others."""
    if preprocess not in PREPROCESS:
        raise BadInput(f"--preprocess must be one of {', '.join(PREPROCESS)}, got "
                       f"'{preprocess}'")
    if preprocess == "auto":
        return "none" if name in SCALE_FREE else "scale"
    return preprocess
ABLATION_SETS = ("photocells", "imus", "pressure", "all")


def feature_set(spec: str) -> tuple[str, ...]:
    """The features of a set: a group name or groups joined by ``+``, in FEATURES order."""
    names = [s.strip() for s in str(spec).split("+") if s.strip()]
    if not names:
        raise BadInput(f"--features: no feature group in '{spec}' (groups: "
                       f"{', '.join(FEATURE_GROUPS)})")
    chosen: set[str] = set()
    for name in names:
        if name not in FEATURE_GROUPS:
            raise BadInput(f"--features: unknown feature group '{name}' (groups: "
                           f"{', '.join(FEATURE_GROUPS)}; join them with +)")
        chosen.update(FEATURE_GROUPS[name])
    return tuple(f for f in contact.FEATURES if f in chosen)


def make_pipeline(name: str, seed: int = 0, features: Sequence[str] = contact.FEATURES,
                  preprocess: str = "auto", probability: bool = True):
    """``Pipeline([select], [scale], [rotate], classify)`` over the eight FEATURES columns."""
    from sklearn.compose import ColumnTransformer
    from sklearn.decomposition import PCA
    from sklearn.pipeline import Pipeline
    from sklearn.preprocessing import StandardScaler

    preprocess = resolve_preprocess(name, preprocess)
    clf = contact.make_pipeline(name, seed, probability).named_steps["classify"]
    steps: list[tuple[str, Any]] = []
    if tuple(features) != contact.FEATURES:
        index = [contact.FEATURES.index(f) for f in features]
        steps.append(("select", ColumnTransformer([("features", "passthrough", index)])))
    if preprocess in ("scale", "scale+pca"):
        steps.append(("scale", StandardScaler()))
    if preprocess == "scale+pca":
        steps.append(("rotate", PCA(whiten=True, random_state=seed)))
    steps.append(("classify", clf))
    return Pipeline(steps)


def evaluate(name: str, X, y, groups, seed: int = 0, features=contact.FEATURES,
             preprocess: str = "auto") -> contact.Evaluation:
    """As :func:`softlab.contact.evaluate`, for a feature set and a preprocessing."""
    n_splits = contact.check_dataset(y, groups)

    def factory():
        return make_pipeline(name, seed, features, preprocess, probability=False)

    labels = [label for label in contact.LABELS if label in set(y)] + sorted(
        set(y) - set(contact.LABELS))
    predicted = contact.grouped_predictions(factory, X, y, groups, n_splits, seed)
    grouped = float(np.mean(predicted == y))
    random = contact.random_split_accuracy(factory, X, y, 0.2, seed)
    start = time.perf_counter()
    factory().fit(X, y)
    fit_s = time.perf_counter() - start
    return contact.Evaluation(name, grouped, random, contact.confusion(y, predicted, labels),
                              labels, fit_s)


@dataclass
class Ablation:
    feature_set: str
    features: tuple[str, ...]
    evaluation: contact.Evaluation


def ablation(name: str, X, y, groups, seed: int = 0, preprocess: str = "auto",
             sets: Iterable[str] = ABLATION_SETS) -> list[Ablation]:
    """One classifier on each feature set: grouped and random-split accuracy."""
    out = []
    for spec in sets:
        features = feature_set(spec)
        out.append(Ablation(spec, features, evaluate(name, X, y, groups, seed, features,
                                                     preprocess)))
    return out


def permutation_importances(name: str, X, y, groups, seed: int = 0,
                            features=contact.FEATURES, preprocess: str = "auto",
                            n_repeats: int = 5) -> dict[str, tuple[float, float]]:
    """{feature: (mean, std) drop in held-out-trial accuracy when that column is shuffled}.

    Every column of FEATURES is scored; those the set leaves out score exactly 0.
    """
    from sklearn.inspection import permutation_importance

    n_splits = contact.check_dataset(y, groups)
    drops = []
    weights = []
    for train, test in contact.grouped_splits(y, groups, n_splits, seed):
        model = make_pipeline(name, seed, features, preprocess, probability=False)
        model.fit(X[train], y[train])
        result = permutation_importance(model, X[test], y[test], scoring="accuracy",
                                        n_repeats=n_repeats, random_state=seed)
        drops.append(result.importances)          # (F, n_repeats)
        weights.append(len(test))
    w = np.asarray(weights, float)[:, None, None] / np.sum(weights)
    stacked = np.asarray(drops)                    # (folds, F, n_repeats)
    mean = (w * stacked).sum(axis=0)               # (F, n_repeats): fold-weighted
    return {f: (float(mean[k].mean()), float(mean[k].std()))
            for k, f in enumerate(contact.FEATURES)}


@dataclass
class FeatureTrainResult:
    """``pc.TrainResult``'s fields, plus what this module adds."""

    model: dict
    evaluations: list[contact.Evaluation]
    chosen: contact.Evaluation
    campaign: Any
    fit_s: float
    feature_set: str = "all"
    preprocess: str = "auto"
    saved_because: str = ""
    ablation: list[Ablation] = field(default_factory=list)
    importances: dict[str, tuple[float, float]] | None = None


def train(paths, classifier: str = "rf", seed: int = 0, features: str = "all",
          preprocess: str = "auto", save: str | None = None, with_ablation: bool = False,
          with_importances: bool = False, campaign=None) -> FeatureTrainResult:
    """Evaluate ``classifier`` (or ``all``) on a feature set, fit and describe the model to save.

    save : a classifier code, ``best`` (the best grouped accuracy) or None: the named classifier,
        or with ``all`` the random forest (the paper's).
    """
    from softlab.protocols import contact as pc

    names = list(contact.CLASSIFIERS) if classifier == "all" else [classifier]
    for name in names:
        if name not in contact.CLASSIFIERS:
            raise BadInput(f"unknown classifier '{name}' (classifiers: "
                           f"{', '.join(contact.CLASSIFIERS)}, or all)")
    if save is not None and save != "best" and save not in names:
        raise BadInput(f"--save {save}: not among the classifiers trained "
                       f"({', '.join(names)}); name one of them, or best")
    if preprocess not in PREPROCESS:
        raise BadInput(f"--preprocess must be one of {', '.join(PREPROCESS)}, got "
                       f"'{preprocess}'")
    chosen_features = feature_set(features)
    data = campaign if campaign is not None else pc.load_campaign(paths)
    contact.check_dataset(data.y, data.groups)
    evaluations = [evaluate(n, data.X, data.y, data.groups, seed, chosen_features, preprocess)
                   for n in names]
    if save == "best":
        chosen = max(evaluations, key=lambda e: (e.grouped_accuracy, e.classifier == "rf"))
        because = "best grouped accuracy (--save best)"
    else:
        pick = save or (names[0] if len(names) == 1 else "rf")
        chosen = next(e for e in evaluations if e.classifier == pick)
        because = ("named (--save)" if save else "named (--classifier)" if len(names) == 1
                   else "the paper's random forest (default with --classifier all; --save "
                        "best saves the best)")
    start = time.perf_counter()
    pipeline = make_pipeline(chosen.classifier, seed, chosen_features, preprocess,
                             probability=True).fit(data.X, data.y)
    fit_s = time.perf_counter() - start
    model = {
        "format": pc.MODEL_FORMAT, "format_version": pc.MODEL_FORMAT_VERSION,
        "softlab_version": __import__("softlab").__version__, "created_utc": pc._utc_now(),
        "classifier": chosen.classifier, "pipeline": pipeline,
        "features": list(contact.FEATURES),          # the pipeline's input columns
        "feature_set": features, "features_used": list(chosen_features),
        "preprocess": resolve_preprocess(chosen.classifier, preprocess),
        "saved_because": because,
        "labels": [str(c) for c in pipeline.classes_], "rig": data.rig_name,
        "tip_source": data.tip_source,
        "spheres": {k: v for k, v in data.spheres.items() if v is not None},
        "evaluation": {
            "grouped_accuracy": chosen.grouped_accuracy,
            "random_split_accuracy": chosen.random_split_accuracy,
            "confusion_labels": list(chosen.labels), "confusion": chosen.confusion.tolist(),
            "comparison": {e.classifier: {"grouped_accuracy": e.grouped_accuracy,
                                          "random_split_accuracy": e.random_split_accuracy}
                           for e in evaluations},
            "seed": seed,
        },
        "provenance": {"files": data.files, "samples": int(len(data.y)),
                       "trials": int(data.n_trials), "trained_utc": pc._utc_now()},
    }
    result = FeatureTrainResult(model, evaluations, chosen, data, fit_s, features,
                                model["preprocess"], because)
    if with_ablation:
        result.ablation = ablation(chosen.classifier, data.X, data.y, data.groups, seed,
                                   preprocess)
        model["evaluation"]["ablation"] = {
            a.feature_set: {"grouped_accuracy": a.evaluation.grouped_accuracy,
                            "random_split_accuracy": a.evaluation.random_split_accuracy}
            for a in result.ablation}
    if with_importances:
        result.importances = permutation_importances(chosen.classifier, data.X, data.y,
                                                     data.groups, seed, chosen_features,
                                                     preprocess)
        model["evaluation"]["permutation_importance"] = {
            f: {"mean": m, "std": s} for f, (m, s) in result.importances.items()}
    return result


# --- what train-contact prints --------------------------------------------------------------
def train_extras_json(result: FeatureTrainResult) -> dict[str, Any]:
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


def extra_tables(result: FeatureTrainResult) -> list:
    """Rich tables: the ablation (accuracy per feature set) and the importances."""
    from rich.table import Table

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


__all__ = ["ABLATION_SETS", "FEATURE_GROUPS", "PREPROCESS", "Ablation", "FeatureTrainResult",
           "ablation", "evaluate", "extra_tables", "feature_set", "make_pipeline",
           "permutation_importances", "train", "train_extras_json"]
