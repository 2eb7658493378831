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
    check_pipeline(pipeline, len(contact.FEATURES), path)
    return model


def _fail(path, what: str) -> BadInput:
    return BadInput(f"'{path}' is a damaged or crafted contact model: {what}; not used")


def _array(obj, name: str, path, shape: tuple, kinds: str = "fiu"):
    """``obj.name`` as an array of ``shape`` (None: any length) with finite values of ``kinds``."""
    import numpy as np

    value = getattr(obj, name, None)
    if value is None:
        raise _fail(path, f"{type(obj).__name__} has no {name}")
    a = np.asarray(value)
    if a.ndim != len(shape) or any(s is not None and s != n for s, n in zip(shape, a.shape,
                                                                           strict=True)):
        raise _fail(path, f"{type(obj).__name__}.{name} has shape {a.shape}, expected "
                    f"{tuple('any' if s is None else s for s in shape)}")
    if a.dtype.kind not in kinds or (a.dtype.kind == "f" and not np.isfinite(a).all()):
        raise _fail(path, f"{type(obj).__name__}.{name} holds {a.dtype} values that are not "
                    "finite numbers")
    return a


def _check_tree(tree, n_features: int, n_classes: int, path) -> None:
    """A fitted tree's arrays: every internal node's children after it and inside the tree (no
    cycle, no index out of range), its feature one of the model's, leaves marked, values per
    class. sklearn reads these in C without checks: a crafted index is a segfault."""
    import numpy as np

    n = int(getattr(tree, "node_count", 0))
    if n < 1 or int(tree.n_features) != n_features or int(tree.n_outputs) != 1:
        raise _fail(path, f"a tree has {n} nodes, {tree.n_features} features and "
                    f"{tree.n_outputs} outputs (expected >= 1, {n_features} and 1)")
    left = _array(tree, "children_left", path, (n,), "i")
    right = _array(tree, "children_right", path, (n,), "i")
    feature = _array(tree, "feature", path, (n,), "i")
    _array(tree, "threshold", path, (n,), "f")
    _array(tree, "value", path, (n, 1, n_classes), "f")
    if list(np.asarray(tree.n_classes).reshape(-1)) != [n_classes]:
        raise _fail(path, f"a tree has {tree.n_classes} classes, the model {n_classes}")
    index = np.arange(n)
    leaf = left == -1
    if not np.array_equal(leaf, right == -1):
        raise _fail(path, "a tree node has one child")
    inner = ~leaf
    if inner.any():
        ok = ((left[inner] > index[inner]) & (left[inner] < n) & (right[inner] > index[inner])
              & (right[inner] < n) & (feature[inner] >= 0) & (feature[inner] < n_features))
        if not ok.all():
            bad = int(index[inner][~ok][0])
            raise _fail(path, f"tree node {bad} points to child {left[bad]}/{right[bad]} or "
                        f"feature {feature[bad]} outside the tree ({n} nodes, {n_features} "
                        "features)")


def _check_classifier(clf, n_features: int, classes, path) -> None:
    """The fitted internals sklearn reads without checks, by classifier type."""
    import numpy as np
    from sklearn.calibration import CalibratedClassifierCV
    from sklearn.ensemble import RandomForestClassifier
    from sklearn.neighbors import KNeighborsClassifier
    from sklearn.svm import SVC
    from sklearn.tree import DecisionTreeClassifier

    k = len(classes)
    if int(getattr(clf, "n_features_in_", n_features)) != n_features:
        raise _fail(path, f"{type(clf).__name__} takes {clf.n_features_in_} features, the "
                    f"steps before it give {n_features}")
    if isinstance(clf, DecisionTreeClassifier):
        _check_tree(clf.tree_, n_features, k, path)
    elif isinstance(clf, RandomForestClassifier):
        trees = getattr(clf, "estimators_", None)
        if not trees:
            raise _fail(path, "a random forest without trees")
        for t in trees:
            if not isinstance(t, DecisionTreeClassifier):
                raise _fail(path, f"a random forest holds a {type(t).__name__}")
            _check_tree(t.tree_, n_features, k, path)
    elif isinstance(clf, KNeighborsClassifier):
        fit_x = _array(clf, "_fit_X", path, (None, n_features), "f")
        y = _array(clf, "_y", path, (fit_x.shape[0],), "i")
        if len(y) < int(clf.n_neighbors) or (len(y) and (y.min() < 0 or y.max() >= k)):
            raise _fail(path, "the neighbours' labels or their count are out of range")
        # The search tree is rebuilt from the checked points (its own arrays are not trusted).
        clf.fit(fit_x, np.asarray(clf.classes_)[y])
    elif isinstance(clf, CalibratedClassifierCV):
        for cc in getattr(clf, "calibrated_classifiers_", None) or [None]:
            if cc is None:
                raise _fail(path, "a calibrated classifier without its fits")
            _check_classifier(cc.estimator, n_features, classes, path)
            for cal in cc.calibrators:
                for name in ("a_", "b_"):
                    _array(cal, name, path, (), "f")
    elif isinstance(clf, SVC):
        sv = _array(clf, "support_vectors_", path, (None, n_features), "f")
        n_sv = sv.shape[0]
        n_support = _array(clf, "_n_support", path, (k,), "i")
        if n_support.min() < 0 or int(n_support.sum()) != n_sv:
            raise _fail(path, f"the SVM's support counts {n_support.tolist()} do not add up to "
                        f"its {n_sv} support vectors")
        _array(clf, "_dual_coef_", path, (k - 1, n_sv), "f")
        _array(clf, "_intercept_", path, (k * (k - 1) // 2,), "f")
        _array(clf, "support_", path, (n_sv,), "i")
        for name in ("_probA", "_probB"):
            a = _array(clf, name, path, (None,), "f")
            if len(a) not in (0, k * (k - 1) // 2):
                raise _fail(path, f"the SVM's {name} has {len(a)} values")
        if not np.isfinite(float(clf._gamma)) or clf.kernel not in ("rbf", "linear", "poly",
                                                                       "sigmoid"):
            raise _fail(path, "the SVM's kernel or gamma is not one sklearn fits")


def check_pipeline(pipeline, n_features: int, path) -> None:
    """Validate a loaded Pipeline's fitted internals before it predicts (BadInput if not):
    each step takes the features the step before gives, the classes are the labels, and the
    arrays sklearn indexes in C (trees' children and features, the SVM's support counts, the
    neighbours' points) are in range. A crafted model is refused, never run."""
    import numpy as np
    from sklearn.compose import ColumnTransformer
    from sklearn.decomposition import PCA
    from sklearn.preprocessing import FunctionTransformer, StandardScaler

    classes = np.asarray(pipeline.classes_)
    if classes.ndim != 1 or len(set(classes.tolist())) != len(classes) or len(classes) < 2:
        raise _fail(path, "its classes are not a list of distinct labels")
    width = n_features
    for name, step in pipeline.steps[:-1]:
        if isinstance(step, ColumnTransformer):  # a feature set: columns picked by index
            picked = []
            for _, how, index in getattr(step, "transformers_", ()):
                if how == "drop":
                    continue
                index = np.asarray(index)
                identity = isinstance(how, FunctionTransformer) and how.func is None
                if not (identity or (isinstance(how, str) and how == "passthrough")) \
                        or index.dtype.kind not in "iu" or index.ndim != 1 \
                        or (len(index) and (index.min() < 0 or index.max() >= width)):
                    raise _fail(path, f"its step '{name}' picks columns outside the "
                                f"{width} features")
                picked += index.tolist()
            if not picked:
                raise _fail(path, f"its step '{name}' picks no feature")
            width = len(picked)
        elif isinstance(step, StandardScaler):
            for attr in ("mean_", "scale_"):
                if getattr(step, attr, None) is not None:
                    _array(step, attr, path, (width,), "f")
        elif isinstance(step, PCA):
            comps = _array(step, "components_", path, (None, width), "f")
            _array(step, "mean_", path, (width,), "f")
            _array(step, "explained_variance_", path, (comps.shape[0],), "f")
            width = comps.shape[0]
        elif step is not None and step != "passthrough":
            raise _fail(path, f"its step '{name}' is a {type(step).__name__}, which a softlab "
                        "contact model never holds")
    clf = pipeline.steps[-1][1]
    if not np.array_equal(np.asarray(clf.classes_), classes):
        raise _fail(path, "the classifier's classes are not the model's")
    _check_classifier(clf, width, classes, path)
    try:  # the numpy-only classifiers (lr, nb): a shape mismatch shows in one prediction
        pipeline.predict_proba(np.zeros((1, n_features)))
    except Exception as exc:  # noqa: BLE001 - any failure means the same to the user
        raise _fail(path, f"it cannot predict ({type(exc).__name__})") from None


__all__ = ["MODEL_FORMAT", "MODEL_FORMAT_VERSION", "TRUSTED_TYPES", "check_pipeline", "load_model",
           "save_model"]
