"""The contact model file: a skops file (never pickle) holding a dict with the fitted
scikit-learn Pipeline, its features, labels and bounding spheres. Written whole through
:func:`softlab.store.atomic_output`; read trusting only the types a softlab model uses."""

from __future__ import annotations

import os
from pathlib import Path

from softlab.errors import BadInput, SessionFileError
from softlab.numerics import contact
from softlab.store import atomic_output

MODEL_FORMAT = "softlab-contact-model"
MODEL_FORMAT_VERSION = 1
#: Types a contact model may hold beyond those skops trusts by default: the trees of the forest
#: and of the decision tree, the neighbours' search tree and its metric, the SVM's probability
#: calibration. A file holding any other type is refused, never loaded.
TRUSTED_TYPES = (
    "sklearn.tree._tree.Tree",
    "sklearn.neighbors._kd_tree.KDTree",
    "sklearn.neighbors._ball_tree.BallTree",
    "sklearn.metrics._dist_metrics.EuclideanDistance64",
    "sklearn.calibration._CalibratedClassifier",
    "sklearn.calibration._SigmoidCalibration",
)


def save_model(model: dict, path: str | os.PathLike, force: bool = False) -> Path:
    """Write the model dict as a skops file (refuses to overwrite without ``force``)."""
    import skops.io

    path = Path(path)
    try:
        with atomic_output(path, force=force) as tmp:
            skops.io.dump(model, tmp)
    except OSError as exc:
        raise SessionFileError(f"cannot write '{path}': {exc}") from None
    return path


def load_model(path: str | os.PathLike) -> dict:
    """A contact model from a skops file, trusting only the types a softlab model uses.

    Raises BadInput (exit 2) for a missing file, a file that is not a skops file or not a
    softlab contact model, untrusted types, other features or unknown labels.
    """
    import skops.io

    path = Path(path)
    if not path.is_file():
        raise BadInput(f"model file '{path}' does not exist")
    try:
        untrusted = skops.io.get_untrusted_types(file=path)
    except Exception:  # noqa: BLE001 - any parse failure means the same to the user
        raise BadInput(f"'{path}' is not a softlab contact model (not a skops file)") from None
    unknown = [t for t in untrusted if t not in TRUSTED_TYPES]
    if unknown:
        raise BadInput(f"'{path}' holds types a softlab contact model never uses "
                       f"({', '.join(unknown[:5])}): not loaded")
    try:
        model = skops.io.load(path, trusted=list(untrusted))
    except Exception as exc:  # noqa: BLE001
        raise BadInput(f"'{path}' is not a readable softlab contact model: "
                       f"{type(exc).__name__}") from None
    if not isinstance(model, dict) or model.get("format") != MODEL_FORMAT:
        raise BadInput(f"'{path}' is a skops file but not a softlab contact model (no "
                       f"'format' = '{MODEL_FORMAT}')")
    version = model.get("format_version")
    if not isinstance(version, int) or version > MODEL_FORMAT_VERSION:
        raise BadInput(f"'{path}' has model format version {version}; this softlab reads up "
                       f"to {MODEL_FORMAT_VERSION}: upgrade softlab")
    from sklearn.pipeline import Pipeline

    pipeline = model.get("pipeline")
    if not isinstance(pipeline, Pipeline) or not hasattr(pipeline, "classes_"):
        raise BadInput(f"'{path}' holds no fitted scikit-learn Pipeline")
    features = list(model.get("features") or [])
    if features != list(contact.FEATURES):
        raise BadInput(f"'{path}' uses the features {features}; this softlab computes "
                       f"{list(contact.FEATURES)}: retrain it with softlab train-contact")
    labels = [str(c) for c in pipeline.classes_]
    unknown_labels = [c for c in labels if c not in contact.LABELS]
    if unknown_labels or labels != list(model.get("labels") or []):
        raise BadInput(f"'{path}' has unknown labels {unknown_labels or labels} (labels: "
                       f"{', '.join(contact.LABELS)})")
    if not isinstance(model.get("spheres"), dict) or not model["spheres"]:
        raise BadInput(f"'{path}' has no bounding sphere")
    return model


__all__ = ["MODEL_FORMAT", "MODEL_FORMAT_VERSION", "TRUSTED_TYPES", "load_model", "save_model"]
