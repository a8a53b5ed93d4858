"""Defect classifiers (SVM or KNN) stored as skops files pinned by their SHA-256.

A model file holds a dict from a view key (:func:`view_key`: the camera kind,
``colour`` or ``mono``, and whether the bundle has the relief exposure) to a
scikit-learn ``Pipeline`` (``StandardScaler`` then an RBF ``SVC`` with
sigmoid-calibrated probabilities, or a ``NeighborhoodComponentsAnalysis`` metric and a
``KNeighborsClassifier``) trained on that view's features of
:mod:`controller.vision.defects` (:func:`feature_columns`: no colour features from a
monochrome camera, no relief-exposure features without the relief exposure). A file
holding a single ``Pipeline`` is the model of colour views with the relief exposure
alone. Its classes are the defect classes plus ``none``
(a candidate region that is skin, not a defect). Next to it, ``<file>.sha256`` holds
the hex digest that the recipe pins; :func:`load_classifier` refuses a file whose
digest differs from the pinned one, and loads only the scikit-learn types it expects.

Public API: :func:`file_sha256`, :func:`load_classifier`, :func:`save_classifier`,
:func:`make_classifier`, :func:`check_model`, :class:`ClassifierError`, :data:`NONE_CLASS`.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

NONE_CLASS = "none"
KINDS = ("svm", "knn")
VIEW_KEYS = ("colour/relief", "colour/no_relief", "mono/relief", "mono/no_relief")
"""The views a model file can hold a classifier for (see :func:`view_key`)."""


def view_key(camera_kind: str, relief: bool) -> str:
    """The key of the classifier for candidates of a ``camera_kind`` (``colour`` or
    ``mono``) view, from a bundle with (``relief``) or without the relief exposure."""
    return f"{camera_kind}/{'relief' if relief else 'no_relief'}"


def feature_columns(key: str) -> NDArray[np.intp]:
    """Indices into :data:`~controller.vision.defects.FEATURE_NAMES` that the
    classifier of view ``key`` takes: without the colour features for ``mono``, without
    the relief exposure's for ``no_relief``."""
    from controller.vision.defects import COLOUR_FEATURES, FEATURE_NAMES, RELIEF_FEATURES

    kind, _, rel = key.partition("/")
    drop: set[str] = set()
    if kind == "mono":
        drop |= set(COLOUR_FEATURES)
    if rel == "no_relief":
        drop |= set(RELIEF_FEATURES)
    return np.array([i for i, n in enumerate(FEATURE_NAMES) if n not in drop], dtype=np.intp)


def classifier_for(model: Any, key: str) -> Any | None:
    """The classifier of view ``key`` in a loaded model (a dict of them, or a single
    classifier: colour views with the relief exposure), None where it has none."""
    if isinstance(model, dict):
        return model.get(key)
    return model if key == VIEW_KEYS[0] else None


class ClassifierError(Exception):
    """A model file is missing, does not match its pinned checksum, or is not a model."""


def file_sha256(path: str | Path) -> str:
    """Hex SHA-256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 16), b""):
            h.update(chunk)
    return h.hexdigest()


def make_classifier(kind: str) -> Any:
    """An untrained pipeline for ``kind`` (``svm`` or ``knn``)."""
    from sklearn.calibration import CalibratedClassifierCV
    from sklearn.neighbors import KNeighborsClassifier, NeighborhoodComponentsAnalysis
    from sklearn.pipeline import Pipeline
    from sklearn.preprocessing import StandardScaler
    from sklearn.svm import SVC

    if kind == "svm":
        svc = SVC(C=10.0, gamma="scale")
        est: Any = CalibratedClassifierCV(svc, method="sigmoid", cv=3, ensemble=False)
        return Pipeline([("scale", StandardScaler()), ("clf", est)])
    if kind == "knn":
        # The neighbours are found in a metric learned from the labels (NCA: a linear map
        # of the scaled features under which a sample's neighbours share its class), not
        # in the scaled features, where the 24 features weigh alike. On the development
        # seeds 3 / 7 (potato, 480 training scenes) recall 95.48 / 94.50 -> 96.98 / 98.00 %
        # at precision 99.48 / 100 -> 98.97 / 100 % (with 3 neighbours; 5 in the plain
        # metric, where fewer did no better).
        return Pipeline(
            [
                ("scale", StandardScaler()),
                ("nca", NeighborhoodComponentsAnalysis(random_state=0)),
                ("clf", KNeighborsClassifier(n_neighbors=3, weights="distance")),
            ]
        )
    raise ClassifierError(f"classifier {kind!r}: must be one of {', '.join(KINDS)}")


def save_classifier(model: Any, path: str | Path) -> str:
    """Write ``model`` as skops plus ``<path>.sha256``; returns the digest."""
    import skops.io as sio

    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    sio.dump(model, p)
    digest = file_sha256(p)
    Path(str(p) + ".sha256").write_text(f"{digest}  {p.name}\n")
    return digest


# Every type the shipped classifiers are made of (all four files in config/models, read
# from their skops schemas; ``skops.io.get_untrusted_types`` of them lists the two
# ``sklearn.calibration`` internals, skops trusts the rest by default). A model file
# that names any other type, or is assembled by any other skops loader (in particular
# one that calls what it names, such as ``ConstructorFromReduceNode``), is refused
# before skops constructs anything. No prefixes: each type is named.
ALLOWED_MODEL_TYPES = frozenset(
    {
        "builtins.dict",
        "builtins.list",
        "builtins.str",
        "builtins.tuple",
        "numpy.float64",
        "numpy.ndarray",
        "numpy.random.mtrand.RandomState",
        "sklearn.calibration.CalibratedClassifierCV",
        "sklearn.calibration._CalibratedClassifier",
        "sklearn.calibration._SigmoidCalibration",
        "sklearn.neighbors._classification.KNeighborsClassifier",
        "sklearn.neighbors._nca.NeighborhoodComponentsAnalysis",
        "sklearn.pipeline.Pipeline",
        "sklearn.preprocessing._data.StandardScaler",
        "sklearn.svm._classes.SVC",
    }
)
ALLOWED_MODEL_LOADERS = frozenset(
    {
        "DictNode",
        "JsonNode",
        "ListNode",
        "NdArrayNode",
        "ObjectNode",
        "RandomStateNode",
        "TupleNode",
        "TypeNode",
    }
)
MAX_SCHEMA_BYTES = 16 << 20
"""A model's ``schema.json`` larger than this (16 MiB) is refused unread."""

MODELS_DIR = Path(__file__).resolve().parents[2] / "config" / "models"
"""The models folder: recipes may name model files only in here, unless the cell file
allows others (``vision.allow_models_outside``)."""


def resolve_model_path(model_file: str | Path) -> Path:
    """The model file a recipe's ``vision.model_file`` names: an absolute path as is, a
    relative one from the controller's project root (the folder holding ``config/``).

    The one rule for every user: the vision pipeline, ``controller recipe check``, the
    daemon's start-up and ``cellctl recipe load``.
    """
    p = Path(model_file)
    return p if p.is_absolute() else MODELS_DIR.parents[1] / p


def inside_models_dir(path: str | Path, models_dir: Path = MODELS_DIR) -> bool:
    """Whether ``path`` (symbolic links and ``..`` resolved) lies in ``models_dir``."""
    try:
        return Path(path).resolve().is_relative_to(models_dir.resolve())
    except (OSError, RuntimeError):  # a symbolic link loop
        return False


def model_types(path: str | Path) -> tuple[set[str], set[str]]:
    """``(types, loaders)`` a skops file names, read from its schema without loading it.

    Raises:
        ClassifierError: the file is not a skops zip with a readable schema.
    """
    import json
    import zipfile

    p = Path(path)
    try:
        with zipfile.ZipFile(p) as z:
            info = z.getinfo("schema.json")
            if info.file_size > MAX_SCHEMA_BYTES:
                raise ClassifierError(f"{p}: schema of {info.file_size} bytes; refusing to load")
            with z.open(info) as f:
                raw = f.read(MAX_SCHEMA_BYTES + 1)
        if len(raw) > MAX_SCHEMA_BYTES:
            raise ClassifierError(f"{p}: schema larger than {MAX_SCHEMA_BYTES} bytes")
        schema = json.loads(raw)
    except ClassifierError:
        raise
    except (OSError, KeyError, ValueError, zipfile.BadZipFile, RecursionError) as exc:
        raise ClassifierError(f"{p}: not a skops model file ({exc})") from None
    types: set[str] = set()
    loaders: set[str] = set()
    stack: list[Any] = [schema]
    while stack:
        node = stack.pop()
        if isinstance(node, dict):
            if "__class__" in node or "__module__" in node or "__loader__" in node:
                types.add(f"{node.get('__module__')}.{node.get('__class__')}")
                loaders.add(str(node.get("__loader__")))
            stack.extend(node.values())
        elif isinstance(node, list):
            stack.extend(node)
    return types, loaders


def audit_model_file(path: str | Path) -> list[str]:
    """The types :func:`load_classifier` passes to skops as trusted (each one of
    :data:`ALLOWED_MODEL_TYPES`), after refusing anything else the file names.

    Raises:
        ClassifierError: naming the file and the first untrusted type or loader.
    """
    import skops.io as sio

    p = Path(path)
    types, loaders = model_types(p)
    bad = sorted(types - ALLOWED_MODEL_TYPES)
    if bad:
        raise ClassifierError(
            f"{p}: holds the untrusted type {bad[0]}"
            + (f" (and {len(bad) - 1} more)" if len(bad) > 1 else "")
            + "; refusing to load"
        )
    bad = sorted(loaders - ALLOWED_MODEL_LOADERS)
    if bad:
        raise ClassifierError(f"{p}: uses the untrusted skops loader {bad[0]}; refusing to load")
    try:
        untrusted = sio.get_untrusted_types(file=p)
    except Exception as exc:
        raise ClassifierError(f"{p}: not a skops model file ({exc})") from None
    bad = sorted(set(untrusted) - ALLOWED_MODEL_TYPES)
    if bad:
        raise ClassifierError(f"{p}: holds the untrusted type {bad[0]}; refusing to load")
    return list(untrusted)


def load_classifier(path: str | Path, sha256: str) -> Any:
    """Load a model file after checking its SHA-256 against the pinned ``sha256``.

    Raises:
        ClassifierError: the file is missing, no checksum is pinned, the checksum
            differs, the file names a type outside :data:`ALLOWED_MODEL_TYPES` (the
            message names it; nothing of the file is constructed then), or it does not
            hold a fitted classifier the pipeline can use (:func:`check_model`).
    """
    import skops.io as sio

    p = Path(path)
    if not p.is_file():
        raise ClassifierError(f"{p}: model file not found")
    if not sha256:
        raise ClassifierError(f"{p}: no sha256 pinned for the model file; refusing to load")
    digest = file_sha256(p)
    if digest.lower() != sha256.strip().lower():
        raise ClassifierError(
            f"{p}: sha256 {digest} differs from the pinned {sha256.strip()}; refusing to load"
        )
    trusted = audit_model_file(p)
    try:
        model = sio.load(p, trusted=trusted)
    except Exception as exc:
        raise ClassifierError(f"{p}: cannot load ({exc})") from exc
    check_model(model, p)
    return model


_VERIFIED: set[str] = set()
"""Digests of model files :func:`verify_model` has loaded and found fit."""


def verify_model(path: str | Path, sha256: str) -> None:
    """Check a model file as :func:`load_classifier` loads it, without keeping the model.

    A file whose content (its digest, computed each time) passed once is not loaded
    again in this process, so checking many recipes stays cheap.

    Raises:
        ClassifierError: as :func:`load_classifier`.
    """
    p = Path(path)
    if p.is_file() and sha256:
        digest = file_sha256(p)
        if digest == sha256.strip().lower() and digest in _VERIFIED:
            return
    load_classifier(p, sha256)
    _VERIFIED.add(sha256.strip().lower())  # the content that was loaded matched the pin


def check_model(model: Any, path: str | Path) -> None:
    """Refuse a model that cannot classify the pipeline's candidates: each classifier
    (one, or a dict of them by :data:`VIEW_KEYS`) must give class probabilities, know
    the ``none`` class, and take exactly the features of its view
    (:func:`feature_columns`; a model trained on another feature set would fail on
    every object, or worse, misread them).

    Raises:
        ClassifierError: naming the file (and view) and what does not fit.
    """
    if isinstance(model, dict):
        if not model:
            raise ClassifierError(f"{path}: holds no classifier")
        for key, sub in model.items():
            if key not in VIEW_KEYS:
                raise ClassifierError(f"{path}: view {key!r} is not one of {', '.join(VIEW_KEYS)}")
            _check_one(sub, f"{path} [{key}]", key)
        return
    _check_one(model, str(path), VIEW_KEYS[0])


def _check_one(model: Any, path: str, key: str) -> None:
    from controller.vision.defects import FEATURE_NAMES

    cols = feature_columns(key)
    if not hasattr(model, "predict_proba") or not hasattr(model, "classes_"):
        raise ClassifierError(f"{path}: not a fitted classifier with class probabilities")
    classes = {str(c) for c in model.classes_}
    if NONE_CLASS not in classes:
        raise ClassifierError(
            f"{path}: classes {sorted(classes)} lack {NONE_CLASS!r} (skin regions)"
        )
    n_in = getattr(model, "n_features_in_", None)
    if n_in is not None and int(n_in) != cols.size:
        names = [FEATURE_NAMES[i] for i in cols]
        raise ClassifierError(
            f"{path}: trained on {int(n_in)} features, the pipeline gives "
            f"{cols.size} ({', '.join(names)}); retrain it with "
            "`controller vision train`"
        )


def pinned_sha256(path: str | Path) -> str:
    """The digest written next to a model file by :func:`save_classifier` ('' if none)."""
    side = Path(str(path) + ".sha256")
    if not side.is_file():
        return ""
    text = side.read_text().split()
    return text[0] if text else ""


def predict(model: Any, features: NDArray[np.float64]) -> tuple[list[str], NDArray[np.float64]]:
    """Class names and (N, n_classes) probabilities of feature rows."""
    if features.shape[0] == 0:
        return [], np.zeros((0, len(model.classes_)))
    proba = np.asarray(model.predict_proba(features), dtype=np.float64)
    classes = [str(c) for c in model.classes_]
    return [classes[i] for i in np.argmax(proba, axis=1)], proba
