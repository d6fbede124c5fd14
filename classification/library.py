"""Tissue libraries: named classes with per-class statistics and provenance.

A :class:`TissueLibrary` is what a training session produces and what a
palpation session classifies against.  It stores, per tissue class, the mean,
standard deviation, covariance (when known) and number of trials of each
feature (e.g. identified k_l and k_nl), the features' names and units, and
where the numbers came from.  It saves to a versioned JSON file
(:data:`SCHEMA_VERSION`; see docs/classification.md for the schema) and turns
into a fitted classifier with :meth:`TissueLibrary.to_classifier`.

A library built from samples also carries its classifiers' posterior
temperatures (:class:`Calibration`), fitted by cross-validation on its own
trials (:meth:`TissueLibrary.from_samples`) or on labelled held-out
estimates (:meth:`TissueLibrary.calibrate`), so that the class probabilities
of :meth:`~TissueLibrary.to_classifier` mean what they say when classes
overlap (docs/classification.md, "Calibrated probabilities").

Units are explicit strings of the form ``"<N or N·s>/<m or mm>[^e]"``.
:func:`unit_factor` converts between metre and millimetre forms, so a library
built from the paper's per-millimetre tables can classify SI estimates
(:meth:`TissueLibrary.to_units`, :meth:`TissueLibrary.features_from`).
"""

from __future__ import annotations

import datetime as _dt
import itertools
import json
import re
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from device.errors import ConfigError, DataFormatError
from device.tissue.materials import PAPER_SILICONES, PAPER_TABLE1, PAPER_TABLE2

from classification.bayes import (
    FullCovarianceGaussianClassifier,
    GaussianBayesClassifier,
    calibration_summary,
    check_features,
    check_temperature,
    cross_validated_log_likelihood,
    fit_temperature,
    stratified_folds,
    tempered_log_posterior,
)

__all__ = [
    "SCHEMA_VERSION",
    "Calibration",
    "Provenance",
    "TissueClass",
    "TissueLibrary",
    "paper_library",
    "software_version",
    "unit_factor",
]

#: Version of the library JSON schema written by :meth:`TissueLibrary.save`.
SCHEMA_VERSION = 1
_TYPE_TAG = "palpate.tissue_library"

_PAPER_FEATURES = ("k_l", "b_l", "k_nl", "b_nl")
_KINDS = ("naive", "full")
#: Folds of the cross-validation that calibrates a library built from samples (fewer when a class is smaller).
CALIBRATION_FOLDS = 10
#: A library of at most this many features calibrates every feature subset; a larger one its singles and all.
_ALL_SUBSETS_UP_TO = 5
_PAPER_UNITS_MM = ("N/mm", "N·s/mm", "N/mm^3", "N·s/mm")


def software_version() -> str:
    """Installed palpate version (``"unknown"`` when not installed)."""
    try:
        from importlib.metadata import version

        return version("palpate")
    except Exception:  # noqa: BLE001 - metadata may be missing in a source tree
        return "unknown"


_UNIT_RE = re.compile(r"^\s*(N|N·s|N\*s|N s)\s*/\s*(m|mm)\s*(?:\^\s*([0-9.]+))?\s*$")


def unit_factor(from_unit: str, to_unit: str) -> float:
    """Multiplier converting a value from ``from_unit`` to ``to_unit``.

    Understands ``"N/m"``, ``"N/mm^3"``, ``"N·s/m"``, ``"N/m^1.5"`` …; equal
    strings give 1.

    Raises
    ------
    ConfigError
        Unparseable or incompatible units.
    """
    if from_unit == to_unit:
        return 1.0
    a, b = _UNIT_RE.match(from_unit or ""), _UNIT_RE.match(to_unit or "")
    if not a or not b:
        raise ConfigError(f"cannot convert units {from_unit!r} -> {to_unit!r}")
    base = lambda s: "N·s" if s != "N" else "N"  # noqa: E731
    ea, eb = float(a.group(3) or 1), float(b.group(3) or 1)
    if base(a.group(1)) != base(b.group(1)) or ea != eb:
        raise ConfigError(f"incompatible units {from_unit!r} and {to_unit!r}")
    per_m = {"m": 1.0, "mm": 1e-3}
    return (per_m[b.group(2)] / per_m[a.group(2)]) ** ea


@dataclass(frozen=True)
class Provenance:
    """Where a library's numbers come from.

    Attributes
    ----------
    source : str
        Data source (lab, dataset, publication).
    created : str
        ISO 8601 date of creation.
    software_version : str
        palpate version that produced it.
    protocol : str
        Acquisition protocol (force profile, duration, discarded transient, model, window …).
    notes : str
        Anything else.
    """

    source: str = ""
    created: str = field(default_factory=lambda: _dt.date.today().isoformat())
    software_version: str = field(default_factory=software_version)
    protocol: str = ""
    notes: str = ""


@dataclass(frozen=True)
class Calibration:
    """Posterior temperature of one classifier of a library over one set of features.

    ``to_classifier(kind, features)`` uses ``temperature`` T:
    ``P(c | x) ∝ π_c p(x | c)^(1/T)`` (:func:`classification.bayes.fit_temperature`).

    Attributes
    ----------
    kind : {"naive", "full"}
    features : tuple of str
        The classifier's features (the match ignores their order).
    temperature : float
        T ≥ 1 when fitted here.
    n_samples : int
        Held-out samples it was fitted on.
    method : str
        How (e.g. ``"10-fold cross-validation of the training trials"``).
    ece_before, ece_after : float or None
        Expected calibration error (10 bins) of those held-out posteriors at T = 1 and at T.
    log_loss_before, log_loss_after : float or None
        Their mean −ln P(true class) at T = 1 and at T.
    """

    kind: str
    features: tuple[str, ...]
    temperature: float
    n_samples: int = 0
    method: str = ""
    ece_before: float | None = None
    ece_after: float | None = None
    log_loss_before: float | None = None
    log_loss_after: float | None = None

    def matches(self, kind: str, features: Sequence[str]) -> bool:
        """True when this calibration is the one of ``kind`` over ``features`` (any order)."""
        return self.kind == kind and set(self.features) == set(features) and len(self.features) == len(features)

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "features": list(self.features), "temperature": self.temperature,
                "n_samples": self.n_samples, "method": self.method, "ece_before": self.ece_before,
                "ece_after": self.ece_after, "log_loss_before": self.log_loss_before,
                "log_loss_after": self.log_loss_after}


def _fit_calibration(ll, log_prior, classes, y, kind, features, method) -> Calibration:
    """A :class:`Calibration` from held-out log-likelihoods (n, k) and their labels."""
    T = fit_temperature(ll, y, classes, log_prior)
    before = calibration_summary(y, np.exp(tempered_log_posterior(ll, log_prior, 1.0)), classes)
    after = calibration_summary(y, np.exp(tempered_log_posterior(ll, log_prior, T)), classes)
    return Calibration(kind, tuple(features), T, len(y), method, before["ece"], after["ece"],
                       before["log_loss"], after["log_loss"])


@dataclass(frozen=True, eq=False)
class TissueClass:
    """Statistics of one tissue class over its training trials.

    Attributes
    ----------
    name : str
    mean, std : ndarray, shape (d,)
    covariance : ndarray, shape (d, d), or None
        Unbiased sample covariance (None when only means/stds are known).
    n_trials : int or None
    """

    name: str
    mean: np.ndarray
    std: np.ndarray
    covariance: np.ndarray | None = None
    n_trials: int | None = None


class TissueLibrary:
    """Named tissue classes with per-class feature statistics and provenance.

    Parameters
    ----------
    feature_names : sequence of str, length d
    classes : sequence of TissueClass
    feature_units : sequence of str, length d, optional
        Unit of each feature (``""`` when unknown).
    provenance : Provenance, optional
    calibrations : sequence of Calibration, optional
        Posterior temperatures of its classifiers (at most one per kind and feature set).
    """

    def __init__(self, feature_names: Sequence[str], classes: Sequence[TissueClass],
                 feature_units: Sequence[str] | None = None, provenance: Provenance | None = None,
                 calibrations: Sequence[Calibration] = ()):
        self.feature_names = tuple(str(n) for n in feature_names)
        d = len(self.feature_names)
        if d == 0 or len(set(self.feature_names)) != d:
            raise DataFormatError(f"feature names must be non-empty and unique, got {self.feature_names}")
        self.feature_units = tuple(feature_units) if feature_units is not None else ("",) * d
        if len(self.feature_units) != d:
            raise DataFormatError(f"{len(self.feature_units)} feature units for {d} features")
        self.provenance = provenance if provenance is not None else Provenance()
        names = [c.name for c in classes]
        if len(names) < 1 or len(set(names)) != len(names):
            raise DataFormatError(f"class names must be non-empty and unique, got {names}")
        checked = []
        for c in classes:
            mean = np.asarray(c.mean, float).reshape(-1)
            std = np.asarray(c.std, float).reshape(-1)
            if mean.shape != (d,) or std.shape != (d,):
                raise DataFormatError(f"class {c.name!r}: mean and std need {d} values")
            if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(std))) or np.any(std < 0):
                raise DataFormatError(f"class {c.name!r}: means must be finite and stds finite and >= 0")
            cov = None
            if c.covariance is not None:
                cov = np.asarray(c.covariance, float)
                if cov.shape != (d, d) or not np.all(np.isfinite(cov)):
                    raise DataFormatError(f"class {c.name!r}: covariance must be a finite {d}x{d} matrix")
                if not np.allclose(cov, cov.T, rtol=1e-9, atol=0):
                    raise DataFormatError(f"class {c.name!r}: covariance is not symmetric")
                if not np.allclose(np.sqrt(np.clip(np.diag(cov), 0, None)), std, rtol=1e-6, atol=0):
                    raise DataFormatError(f"class {c.name!r}: std disagrees with sqrt(diag(covariance))")
            n = None if c.n_trials is None else int(c.n_trials)
            if n is not None and n < 1:
                raise DataFormatError(f"class {c.name!r}: n_trials must be >= 1, got {c.n_trials!r}")
            checked.append(TissueClass(str(c.name), mean, std, cov, n))
        self.classes = tuple(checked)
        cals: list[Calibration] = []
        for cal in calibrations:
            if cal.kind not in _KINDS:
                raise DataFormatError(f"calibration kind must be one of {list(_KINDS)}, got {cal.kind!r}")
            unknown = [f for f in cal.features if f not in self.feature_names]
            if not cal.features or unknown or len(set(cal.features)) != len(cal.features):
                raise DataFormatError(f"calibration of {cal.kind!r} names features {list(cal.features)};"
                                      f" the library has {list(self.feature_names)}")
            try:
                check_temperature(cal.temperature)
            except ConfigError as exc:
                raise DataFormatError(f"calibration of {cal.kind!r} over {list(cal.features)}: {exc}") from None
            if any(c.matches(cal.kind, cal.features) for c in cals):
                raise DataFormatError(f"two calibrations of {cal.kind!r} over {sorted(cal.features)}")
            cals.append(cal)
        self.calibrations = tuple(cals)

    # -- access -----------------------------------------------------------------
    @property
    def class_names(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.classes)

    def __len__(self) -> int:
        return len(self.classes)

    def __getitem__(self, name: str) -> TissueClass:
        for c in self.classes:
            if c.name == name:
                return c
        raise KeyError(name)

    def __repr__(self) -> str:
        return (f"TissueLibrary(features={list(self.feature_names)}, classes={list(self.class_names)},"
                f" source={self.provenance.source!r})")

    def calibration_for(self, kind: str, features: Sequence[str] | None = None) -> Calibration | None:
        """The calibration of classifier ``kind`` over ``features`` (default all), or None."""
        feats = [self.feature_names[i] for i in self._feature_index(features)]
        for cal in self.calibrations:
            if cal.matches(kind, feats):
                return cal
        return None

    def with_calibration(self, calibration: Calibration) -> "TissueLibrary":
        """This library with ``calibration`` added, replacing one of the same kind and features."""
        keep = [c for c in self.calibrations if not c.matches(calibration.kind, calibration.features)]
        return TissueLibrary(self.feature_names, self.classes, self.feature_units, self.provenance,
                             keep + [calibration])

    def calibrate(self, X, y, kind: str = "naive", features: Sequence[str] | None = None,
                  method: str = "held-out labelled estimates") -> "TissueLibrary":
        """Fit the posterior temperature of one classifier on labelled held-out estimates.

        Parameters
        ----------
        X : array_like, shape (n, len(features))
            Estimates the library was not built from, in library units,
            columns in ``features`` order.
        y : array_like, shape (n,)
            Their true classes (library class names).
        kind : {"naive", "full"}
        features : sequence of str, optional
            Default all library features.
        method : str
            Recorded in the calibration (where X comes from).

        Returns
        -------
        TissueLibrary
            A copy with that calibration (:meth:`with_calibration`).
        """
        feats = [self.feature_names[i] for i in self._feature_index(features)]
        clf = self.to_classifier(kind, feats, temperature=1.0)
        X = check_features(X, n_features=len(feats))
        y = np.asarray(y)
        if y.shape != (X.shape[0],):
            raise DataFormatError(f"labels and rows differ: X has {X.shape[0]} row(s), y has shape {y.shape}")
        ll = clf.log_likelihood(X)
        return self.with_calibration(
            _fit_calibration(ll, np.log(clf.class_prior_), clf.classes_, y, kind, feats, method))

    def _feature_index(self, features: Sequence[str] | None) -> list[int]:
        if features is None:
            return list(range(len(self.feature_names)))
        if isinstance(features, str):
            features = [features]
        idx = []
        for f in features:
            if f not in self.feature_names:
                raise ConfigError(f"feature {f!r} not in the library (has {list(self.feature_names)})")
            idx.append(self.feature_names.index(f))
        if not idx:
            raise ConfigError("no features selected")
        return idx

    def subset(self, features: Sequence[str]) -> "TissueLibrary":
        """Library restricted to ``features`` (in that order)."""
        idx = self._feature_index(features)
        names = [self.feature_names[i] for i in idx]
        return TissueLibrary(
            names,
            [TissueClass(c.name, c.mean[idx], c.std[idx],
                         None if c.covariance is None else c.covariance[np.ix_(idx, idx)], c.n_trials)
             for c in self.classes],
            [self.feature_units[i] for i in idx], self.provenance,
            [cal for cal in self.calibrations if set(cal.features) <= set(names)])

    def to_units(self, units: Sequence[str] | str) -> "TissueLibrary":
        """Library with features converted to ``units``.

        Parameters
        ----------
        units : sequence of str, or ``"SI"`` / ``"mm"``
            Target unit per feature, or all metre / all millimetre forms.
        """
        if isinstance(units, str):
            if units not in ("SI", "mm"):
                raise ConfigError(f"units must be 'SI', 'mm' or a list, got {units!r}")
            target = "m" if units == "SI" else "mm"
            units = [re.sub(r"/(mm|m)\b", "/" + target, u) if u else u for u in self.feature_units]
        units = list(units)
        if len(units) != len(self.feature_names):
            raise ConfigError(f"{len(units)} units for {len(self.feature_names)} features")
        a = np.array([unit_factor(u0, u1) for u0, u1 in zip(self.feature_units, units)])
        return TissueLibrary(
            self.feature_names,
            [TissueClass(c.name, c.mean * a, c.std * a,
                         None if c.covariance is None else c.covariance * np.outer(a, a), c.n_trials)
             for c in self.classes],
            units, self.provenance, self.calibrations)  # a temperature does not depend on units

    def features_from(self, results, features: Sequence[str] | None = None) -> np.ndarray:
        """Feature vector of one trial from identification results, in library units.

        Parameters
        ----------
        results : IdentificationResult or sequence of them
            One trial; parameters are looked up by name across the results
            (e.g. ``k_l`` from a linear fit and ``k_nl`` from a cubic one).
        features : sequence of str, optional
            Default: all library features.

        Returns
        -------
        ndarray, shape (d,)
        """
        if not isinstance(results, (list, tuple)):
            results = [results]
        idx = self._feature_index(features)
        out = []
        for i in idx:
            name, unit = self.feature_names[i], self.feature_units[i]
            for r in results:
                if name in r.parameter_names:
                    j = r.parameter_names.index(name)
                    out.append(float(r.theta[j]) * (unit_factor(r.units[j], unit) if unit else 1.0))
                    break
            else:
                raise ConfigError(f"feature {name!r} is not a parameter of the given results")
        return np.array(out)

    # -- construction ---------------------------------------------------------------
    @classmethod
    def from_samples(cls, X, y, feature_names: Sequence[str], provenance: Provenance | None = None,
                     feature_units: Sequence[str] | None = None, calibrate: bool = True) -> "TissueLibrary":
        """Per-class statistics of labelled samples, and their classifiers' calibration.

        Parameters
        ----------
        X : array_like, shape (n, d)
            Feature estimates, one row per trial.
        y : array_like, shape (n,)
            Class names.
        feature_names : sequence of str, length d
        provenance : Provenance, optional
        feature_units : sequence of str, optional
        calibrate : bool
            Fit the posterior temperature of the naive and the full classifier
            over every feature subset (a library of more than five features:
            each feature alone and all of them) by stratified
            :data:`CALIBRATION_FOLDS`-fold cross-validation of these samples
            (fewer folds when a class has fewer trials; seed 0).  A classifier
            that a fold cannot fit (too few trials per class) is left
            uncalibrated (T = 1).

        Notes
        -----
        std and covariance are unbiased (ddof = 1); every class needs ≥ 2 trials.
        """
        X = check_features(X)
        y = np.asarray(y)
        if y.ndim != 1 or y.shape[0] != X.shape[0]:
            raise DataFormatError(f"labels and rows differ: X has {X.shape[0]} row(s), y has shape {y.shape}")
        if len(feature_names) != X.shape[1]:
            raise DataFormatError(f"{len(feature_names)} feature names for {X.shape[1]} features")
        classes = []
        for c in np.unique(y):
            Xc = X[y == c]
            if Xc.shape[0] < 2:
                raise DataFormatError(f"class {c!r} has 1 trial; at least 2 are needed for its spread")
            cov = np.atleast_2d(np.cov(Xc, rowvar=False, ddof=1))
            classes.append(TissueClass(str(c), Xc.mean(axis=0), np.sqrt(np.diag(cov)), cov, Xc.shape[0]))
        cals = _cross_validated_calibrations(X, y.astype(str), list(feature_names)) if calibrate else []
        return cls(feature_names, classes, feature_units, provenance, cals)

    @classmethod
    def from_table(cls, means: Mapping[str, Sequence[float]], stds: Mapping[str, Sequence[float]],
                   feature_names: Sequence[str], feature_units: Sequence[str] | None = None,
                   n_trials: int | Mapping[str, int] | None = None,
                   provenance: Provenance | None = None) -> "TissueLibrary":
        """Library from published means and standard deviations (no covariances).

        Parameters
        ----------
        means, stds : mapping class name -> sequence of d floats
        feature_names : sequence of str, length d
        feature_units : sequence of str, optional
        n_trials : int or mapping, optional
            Trials behind each row (e.g. 32 for the paper).
        provenance : Provenance, optional
        """
        if set(means) != set(stds):
            raise DataFormatError("means and stds must name the same classes")
        classes = []
        for name in means:
            n = n_trials.get(name) if isinstance(n_trials, Mapping) else n_trials
            classes.append(TissueClass(name, np.asarray(means[name], float), np.asarray(stds[name], float),
                                       None, n))
        return cls(feature_names, classes, feature_units, provenance)

    # -- classifiers ------------------------------------------------------------------
    def to_classifier(self, kind: str = "naive", features: Sequence[str] | None = None, **params):
        """A fitted classifier over (a subset of) the library's features.

        Parameters
        ----------
        kind : {"naive", "full"}
            :class:`GaussianBayesClassifier` (BC/SBC, eqs 20–21) or
            :class:`FullCovarianceGaussianClassifier`.
        features : sequence of str, optional
            Features to use, in order (default all).
        **params
            Classifier parameters (priors, unknown_threshold, shrinkage, …).
            ``temperature`` defaults to the library's calibration of this
            kind over these features (:meth:`calibration_for`), 1 without one.

        Raises
        ------
        ConfigError
            Unknown kind or feature; ``"full"`` on a library without covariances.
        """
        lib = self.subset(features) if features is not None else self
        if "temperature" not in params:
            cal = lib.calibration_for(kind) if kind in _KINDS else None
            params["temperature"] = cal.temperature if cal is not None else 1.0
        if kind == "naive":
            klass = GaussianBayesClassifier
            cov = np.array([c.std**2 for c in lib.classes])
        elif kind == "full":
            klass = FullCovarianceGaussianClassifier
            missing = [c.name for c in lib.classes if c.covariance is None]
            if missing and len(lib.feature_names) > 1:
                raise ConfigError(
                    f"kind='full' needs covariances, which classes {missing} lack (a library built"
                    " from a table of means and stds): use kind='naive'")
            cov = np.array([c.covariance if c.covariance is not None else np.diag(c.std**2)
                            for c in lib.classes])
        else:
            raise ConfigError(f"kind must be 'naive' or 'full', got {kind!r}")
        counts = [c.n_trials or 0 for c in lib.classes]
        return klass.from_statistics(lib.class_names, [c.mean for c in lib.classes], cov, counts,
                                     feature_names=lib.feature_names, **params)

    # -- persistence --------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dictionary (schema :data:`SCHEMA_VERSION`)."""
        return {
            "schema_version": SCHEMA_VERSION,
            "type": _TYPE_TAG,
            "feature_names": list(self.feature_names),
            "feature_units": list(self.feature_units),
            "provenance": asdict(self.provenance),
            "classes": [
                {"name": c.name, "n_trials": c.n_trials, "mean": c.mean.tolist(), "std": c.std.tolist(),
                 "covariance": None if c.covariance is None else c.covariance.tolist()}
                for c in self.classes
            ],
            "calibration": [cal.to_dict() for cal in self.calibrations],
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], source: str = "<dict>") -> "TissueLibrary":
        """Inverse of :meth:`to_dict`; ``source`` names the origin in error messages.

        Raises
        ------
        DataFormatError
            Unknown schema version, wrong type tag, missing or malformed field.
        """
        def bad(msg):
            return DataFormatError(f"{source}: {msg}")

        if not isinstance(data, Mapping):
            raise bad("top level must be a JSON object")
        if "schema_version" not in data:
            raise bad("missing 'schema_version' (not a palpate tissue library?)")
        if data["schema_version"] != SCHEMA_VERSION:
            raise bad(f"unsupported schema_version {data['schema_version']!r}; this palpate reads"
                      f" version {SCHEMA_VERSION}")
        if data.get("type", _TYPE_TAG) != _TYPE_TAG:
            raise bad(f"type is {data.get('type')!r}, expected {_TYPE_TAG!r}")
        for key in ("feature_names", "classes"):
            if not isinstance(data.get(key), list):
                raise bad(f"'{key}' must be a list")
        prov = data.get("provenance") or {}
        if not isinstance(prov, Mapping):
            raise bad("'provenance' must be an object")
        known = {f for f in Provenance.__dataclass_fields__}
        unknown = set(prov) - known
        if unknown:
            raise bad(f"unknown provenance field(s) {sorted(unknown)}")
        classes = []
        for i, c in enumerate(data["classes"]):
            where = f"classes[{i}]"
            if not isinstance(c, Mapping) or "name" not in c or "mean" not in c or "std" not in c:
                raise bad(f"{where} needs 'name', 'mean' and 'std'")
            try:
                mean = np.asarray(c["mean"], float)
                std = np.asarray(c["std"], float)
                cov = None if c.get("covariance") is None else np.asarray(c["covariance"], float)
            except (TypeError, ValueError):
                raise bad(f"{where} ({c.get('name')!r}) has non-numeric statistics") from None
            n = c.get("n_trials")
            if n is not None and (not isinstance(n, int) or isinstance(n, bool)):
                raise bad(f"{where}.n_trials must be an integer or null, got {n!r}")
            classes.append(TissueClass(str(c["name"]), mean, std, cov, n))
        cal_rows = data.get("calibration") or []
        if not isinstance(cal_rows, list):
            raise bad("'calibration' must be a list")
        cals = []
        fields_ = set(Calibration.__dataclass_fields__)
        for i, row in enumerate(cal_rows):
            where = f"calibration[{i}]"
            if not isinstance(row, Mapping) or not {"kind", "features", "temperature"} <= set(row):
                raise bad(f"{where} needs 'kind', 'features' and 'temperature'")
            extra = set(row) - fields_
            if extra:
                raise bad(f"{where} has unknown field(s) {sorted(extra)}")
            if not isinstance(row["features"], list) or not all(isinstance(f, str) for f in row["features"]):
                raise bad(f"{where}.features must be a list of feature names")
            t = row["temperature"]
            if isinstance(t, bool) or not isinstance(t, (int, float)):
                raise bad(f"{where}.temperature must be a number, got {t!r}")
            opt = {}
            for k in ("ece_before", "ece_after", "log_loss_before", "log_loss_after"):
                v = row.get(k)
                if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float))):
                    raise bad(f"{where}.{k} must be a number or null, got {v!r}")
                opt[k] = None if v is None else float(v)
            n_s = row.get("n_samples", 0)
            if isinstance(n_s, bool) or not isinstance(n_s, int):
                raise bad(f"{where}.n_samples must be an integer, got {n_s!r}")
            cals.append(Calibration(str(row["kind"]), tuple(row["features"]), float(t), n_s,
                                    str(row.get("method") or ""), **opt))
        try:
            return cls(data["feature_names"], classes, data.get("feature_units"),
                       Provenance(**{k: str(prov.get(k) or "") for k in known}), cals)
        except DataFormatError as exc:
            raise bad(str(exc)) from None

    def save(self, path) -> Path:
        """Write the library as JSON; returns the path."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(self.to_dict(), indent=2, ensure_ascii=False) + "\n", encoding="utf-8")
        return path

    @classmethod
    def load(cls, path) -> "TissueLibrary":
        """Read a library JSON written by :meth:`save`.

        Raises
        ------
        DataFormatError
            Unreadable file, invalid JSON (with line), or invalid content.
        """
        path = Path(path)
        try:
            text = path.read_text(encoding="utf-8")
        except OSError as exc:
            raise DataFormatError(f"{path}: cannot read ({exc.strerror or exc})") from None
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise DataFormatError(f"{path}:{exc.lineno}: invalid JSON ({exc.msg})") from None
        return cls.from_dict(data, source=str(path))


def _calibration_subsets(names: Sequence[str]) -> list[tuple[str, ...]]:
    d = len(names)
    if d <= _ALL_SUBSETS_UP_TO:
        return [s for r in range(1, d + 1) for s in itertools.combinations(names, r)]
    return [(n,) for n in names] + [tuple(names)]


def _cross_validated_calibrations(X: np.ndarray, y: np.ndarray, names: list[str]) -> list[Calibration]:
    """Calibrations of both kinds over the feature subsets, by stratified cross-validation of (X, y)."""
    counts = np.unique(y, return_counts=True)[1]
    if counts.size < 2 or counts.min() < 3:  # a fold must leave ≥ 2 trials of every class to fit on
        return []
    k = int(min(CALIBRATION_FOLDS, counts.min()))
    fold_of = stratified_folds(y, k, seed=0)
    method = f"{k}-fold cross-validation of the training trials (stratified, seed 0)"
    makers = {"naive": GaussianBayesClassifier, "full": FullCovarianceGaussianClassifier}
    out = []
    for feats in _calibration_subsets(names):
        cols = [names.index(f) for f in feats]
        for kind in _KINDS:
            try:
                ll, lp, classes = cross_validated_log_likelihood(makers[kind], X[:, cols], y, fold_of)
            except DataFormatError:
                continue   # a fold cannot fit this classifier (e.g. a full covariance from ≤ d trials)
            if not np.all(np.isfinite(ll)):
                continue
            out.append(_fit_calibration(ll, lp, classes, y, kind, feats, method))
    return out


def paper_library(units: str = "SI", features: Iterable[str] | None = None) -> TissueLibrary:
    """The paper's Tables 1–2 (four silicones, 32 trials each) as a library.

    Class names are the simulator's material names (``"ecoflex-gel"``,
    ``"ecoflex-00-50"``, ``"dragon-skin-10"``, ``"dragon-skin-30"``); the
    numbers are :data:`device.tissue.materials.PAPER_TABLE1` / ``PAPER_TABLE2``.

    Parameters
    ----------
    units : {"SI", "mm"}
        SI (N/m, N·s/m, N/m³) or the tables' per-millimetre units.
    features : iterable of str, optional
        Subset of ``("k_l", "b_l", "k_nl", "b_nl")``.
    """
    means = {c: [PAPER_TABLE1[c][f] for f in _PAPER_FEATURES] for c in PAPER_SILICONES}
    stds = {c: [PAPER_TABLE2[c][f] for f in _PAPER_FEATURES] for c in PAPER_SILICONES}
    lib = TissueLibrary.from_table(
        means, stds, _PAPER_FEATURES, _PAPER_UNITS_MM, n_trials=32,
        provenance=Provenance(
            source="Gutierrez-Giles et al., Sensors 2022, 22(22), 8670, Tables 1-2",
            protocol="Phantom Omni, force profile eq 22, 2 s trials, first ~1 s discarded, "
                     "FTO-estimated force and velocity",
            notes="means/stds only: no covariances (use kind='naive')"))
    if features is not None:
        lib = lib.subset(list(features))
    return lib.to_units(units) if units != "mm" else lib
