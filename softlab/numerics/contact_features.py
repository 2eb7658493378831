"""Contact classifiers by feature group: ablation, permutation importances, the model to save.

Squishy trains its classifiers on every sensor of Squishy together; a lab wants to know what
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
* **the model saved** (by the protocol layer): the classifier named with ``--classifier``;
  with ``all``, the paper's random forest unless ``--save best`` asks for the best grouped
  accuracy (the JSON and the table say which and why).
  :func:`softlab.protocols.contact.train_features` reads the campaign and builds the model
  file; ``softlab train-contact`` prints the tables.
"""

from __future__ import annotations

import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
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


__all__ = ["ABLATION_SETS", "FEATURE_GROUPS", "PREPROCESS", "Ablation", "ablation", "evaluate",
           "feature_set", "make_pipeline", "permutation_importances", "resolve_preprocess"]
