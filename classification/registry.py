"""The zone registry: every zone palpated so far, identified, classified and compared (docs/method.md, eq 15–21).

A *zone* is one completed palpation.  :class:`ZoneRegistry` turns its
pressing record (plain arrays) into a zone entry:

1. identify the linear and cubic models (eqs 15–17,
   :func:`estimation.identification.identify_press`);
2. classify the stiffnesses (k_l, k_nl) with the tissue library's Gaussian
   naive Bayes classifier (eqs 19–21, :mod:`classification.bayes`):
   posterior probabilities, the maximum-posterior class ("unknown" when no
   class explains the estimate: predictive p-value below 1e-3), and the
   novelty p-value;
3. compare the zone with the previous one and with the newest earlier zone
   of each label the operator gave (:func:`classification.zones.compare_zones`,
   library rule).

The entry is a JSON-ready dict, the document the slave publishes (fields in
:meth:`ZoneRegistry.add`).  The registry holds state but no process, pipe
or network: the slave runs one in its zone worker process
(teleop.nodes.zone_worker), which wraps entries into replies and events.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from importlib import resources

import numpy as np

from classification.library import TissueLibrary
from classification.zones import compare_zones
from estimation.identification import IdentificationResult, identify_press
from estimation.identification.result import MAX_RELATIVE_STDERR
from estimation.identification.twin import CORRECTION_NOTE

__all__ = ["STIFFNESS_FEATURES", "UNKNOWN_THRESHOLD", "ZoneRegistry", "classification_fields", "default_library_path", "fit_summary"]

#: Predictive p-value of the best class below which a zone is "unknown" (the classifier's ``unknown_threshold``).
UNKNOWN_THRESHOLD = 1e-3
#: Library features the registry classifies on, when the library has them (N/m, N/m³).
STIFFNESS_FEATURES = ("k_l", "k_nl")


def default_library_path() -> str:
    """The tissue library shipped with palpate (``classification/data/tissue_library.json``)."""
    return str(resources.files("classification") / "data" / "tissue_library.json")


#: Why a zone entry never reports a damping as identified: the registry fits the observer's causal signals.
DAMPING_NOT_REPORTED = ("the observer's lag biases a damping fitted to its causal signals (docs/identification.md, "
                        "'What uses which identification'); identify the joint log after the press instead")


def fit_summary(r: IdentificationResult) -> dict:
    """One model's fit as it appears in a zone entry: parameters, standard errors, table units, R², RMS, x0 (SI).

    ``identifiable`` flags each parameter (:attr:`IdentificationResult.identifiable`), except that a
    damping (``b…``) of a fit that no twin corrected is never flagged identified: the registry's own
    records come from the observer's causal signals, whose lag biases it (``DAMPING_NOT_REPORTED``).
    ``params`` keeps every value; a non-finite standard error is None.
    """
    twin_corrected = any(c.startswith(CORRECTION_NOTE) for c in r.corrections)
    why = {}
    for n, good in zip(r.parameter_names, r.identifiable):
        if n.startswith("b") and not twin_corrected:
            why[n] = "damping: " + DAMPING_NOT_REPORTED
        elif not good:
            why[n] = f"not positive, or its standard error exceeds {MAX_RELATIVE_STDERR:.0%} of it"
    return {
        "params": {n: float(v) for n, v in zip(r.parameter_names, r.theta)},
        "identifiable": {n: n not in why for n in r.parameter_names},
        "not_identifiable_because": why,
        "stderr": {n: (float(v) if math.isfinite(v) else None) for n, v in zip(r.parameter_names, r.stderr)},
        "table_units": {k: float(v) for k, v in r.as_table_units().items()},
        "r2": float(r.r2),
        "residual_rms_N": float(r.residual_rms),
        "x0_m": None if r.x0 is None else float(r.x0),
    }


def classification_fields(classifier, x: np.ndarray) -> dict:
    """Classify one feature row: ``class``, ``most_likely``, ``novelty_p_value``, ``probabilities``.

    Parameters
    ----------
    classifier : classification.bayes.GaussianBayesClassifier
        Fitted, with unknown-tissue detection.
    x : ndarray, shape (1, d)
        The zone's features.

    Returns
    -------
    dict
        ``class``: the predicted class, "unknown" when no class explains x;
        ``most_likely``: the maximum-posterior class whatever its density;
        ``novelty_p_value``: the largest per-class novelty p-value;
        ``probabilities``: ``{class: P(c | x)}`` (eq 21).
    """
    proba = classifier.predict_proba(x)[0]
    cls = str(classifier.predict(x)[0])          # "unknown" when no class explains the estimate
    likely = str(classifier.classes_[int(np.argmax(proba))])
    novelty = float(np.max(classifier.novelty_pvalue(x)))
    return {
        "class": cls,
        "most_likely": likely,
        "novelty_p_value": novelty,
        "probabilities": {str(c): float(p) for c, p in zip(classifier.classes_, proba)},
    }


class ZoneRegistry:
    """The zones explored so far: identification results, classes and comparisons.

    Parameters
    ----------
    library_path : str, optional
        Tissue library JSON (default :func:`default_library_path`).  An
        unreadable library raises here (DataFormatError / OSError).

    Attributes
    ----------
    library : TissueLibrary
    library_path : str
    features : list of str
        The stiffness features classified on (those of ``("k_l", "k_nl")`` the library has).
    classifier : GaussianBayesClassifier
        Naive Bayes on ``features`` with unknown-tissue detection.
    zones : list of dict
        The zone entries, in order.

    Notes
    -----
    Not thread-safe: one caller at a time (the zone worker serves its requests in turn).
    """

    def __init__(self, library_path: str | None = None) -> None:
        path = library_path or default_library_path()
        self.library = TissueLibrary.load(path)
        self.library_path = path
        self.features = [f for f in STIFFNESS_FEATURES if f in self.library.feature_names]
        self.classifier = self.library.to_classifier(kind="naive", features=self.features,
                                                     unknown_threshold=UNKNOWN_THRESHOLD)
        self.zones: list[dict] = []
        self._results: dict[str, list[tuple[IdentificationResult, IdentificationResult]]] = {}

    # ------------------------------------------------------------ the steps
    @staticmethod
    def identify(record: Mapping[str, np.ndarray], contact_x0: float | None,
                 transient: float) -> dict[str, IdentificationResult]:
        """Step 1: both models from a pressing record (``t``, ``x``, ``v``, ``f`` arrays, shape (N,), SI).

        ``contact_x0`` (m) is the contact point shared by both models;
        ``transient`` (s) is recorded but not fitted.  Raises IdentificationError.
        """
        return identify_press(record["t"], record["x"], record["v"], record["f"],
                              contact_x0=contact_x0, discard=transient)

    def features_of(self, ident: Mapping[str, IdentificationResult]) -> np.ndarray:
        """The classifier's feature row from both models' stiffnesses, shape (1, d)."""
        lin, cub = ident["linear"], ident["cubic"]
        return np.array([[lin.theta[0] if f == "k_l" else cub.theta[0] for f in self.features]])

    def classify(self, ident: Mapping[str, IdentificationResult]) -> dict:
        """Step 2: :func:`classification_fields` of the zone's stiffnesses."""
        return classification_fields(self.classifier, self.features_of(ident))

    def _compare_trials(self, trial, zone_id: str) -> dict:
        cmp = compare_zones(trial, self._results[zone_id], library=self.library, parameters=self.features)
        return cmp.to_dict()

    def comparisons(self, trial) -> tuple[dict | None, dict[str, list[dict]]]:
        """Step 3: the new zone against the previous one and against the newest zone of each label.

        Parameters
        ----------
        trial : list of (IdentificationResult, IdentificationResult)
            The new zone's trials (linear, cubic).

        Returns
        -------
        differs_from_previous : dict or None
            ``{"zone", "label", **ZoneComparison.to_dict()}``; None for the first zone.
        compared_with_named : dict
            ``{label: [{"zone", **ZoneComparison.to_dict()}]}``: the newest earlier
            zone of each label that is not a zone id (one comparison per label).
        """
        previous = self.zones[-1] if self.zones else None
        differs_prev = None
        if previous is not None:
            differs_prev = {"zone": previous["id"], "label": previous["label"],
                            **self._compare_trials(trial, previous["id"])}
        # the newest earlier zone of each label the operator gave: an entry's size (and the work) grows with the
        # number of labels, not with the session's length (comparing with every earlier visit made a session's
        # memory grow with the square of its zones); any two zones can still be compared on request (compare)
        newest: dict[str, str] = {}      # label → its newest zone, ordered by that zone's place in the session
        for z in self.zones:
            if z["label"] != z["id"]:
                newest.pop(z["label"], None)
                newest[z["label"]] = z["id"]
        named = {label: [{"zone": zid, **self._compare_trials(trial, zid)}] for label, zid in newest.items()}
        return differs_prev, named

    # ------------------------------------------------------------ registering
    def add(self, ident: Mapping[str, IdentificationResult], label: str | None, position: Sequence[float],
            palpation_summary: dict, t: float) -> dict:
        """Register an identification (steps 2–3) and return its zone entry.

        Parameters
        ----------
        ident : dict
            ``{"linear": IdentificationResult, "cubic": IdentificationResult}``.
        label : str or None
            The operator's name for the zone (None: its id, ``zone-<n>``).
        position : sequence of 3 float
            Base-frame contact position, m.
        palpation_summary : dict
            The palpation's summary, copied into the entry.
        t : float
            Time of the identification request, s (the caller's clock).

        Returns
        -------
        dict
            ``id``, ``label``, ``t``, ``position``, ``class``, ``most_likely``,
            ``novelty_p_value``, ``probabilities``, ``linear`` and ``cubic``
            (:func:`fit_summary`), ``differs_from_previous``,
            ``compared_with_named``, ``palpation``.
        """
        lin, cub = ident["linear"], ident["cubic"]
        classified = self.classify(ident)
        zid = f"zone-{len(self.zones) + 1}"
        label = label or zid
        trial = [(lin, cub)]   # one trial whose two models are merged by parameter name
        differs_prev, named = self.comparisons(trial)
        entry = {
            "id": zid,
            "label": label,
            "t": t,
            "position": [float(v) for v in position],
            **classified,
            "linear": fit_summary(lin),
            "cubic": fit_summary(cub),
            "differs_from_previous": differs_prev,
            "compared_with_named": named,
            "palpation": palpation_summary,
        }
        self.zones.append(entry)
        self._results[zid] = trial
        return entry

    def add_press(self, record: Mapping[str, np.ndarray], contact_x0: float | None, transient: float,
                  label: str | None, position: Sequence[float], palpation_summary: dict, t: float) -> dict:
        """Identify a pressing record (:meth:`identify`) and register it (:meth:`add`); returns the zone entry.

        Raises IdentificationError when the record cannot identify both models
        (nothing is registered then).
        """
        ident = self.identify(record, contact_x0, transient)
        return self.add(ident, label, position, palpation_summary, t)

    # ------------------------------------------------------------ queries
    def find(self, key: str) -> dict:
        """The zone entry whose id or label is ``key`` (KeyError naming the known ones)."""
        ids = {z["id"]: z for z in self.zones} | {z["label"]: z for z in self.zones}
        if key not in ids:
            raise KeyError(f"unknown zone {key!r}; known: {sorted(ids)}")
        return ids[key]

    def compare(self, a: str, b: str) -> dict:
        """Compare two registered zones (by id or label), by the library rule and statistically.

        Returns
        -------
        dict
            ``a``, ``b`` (zone ids), ``library`` and ``statistical``
            (:meth:`classification.zones.ZoneComparison.to_dict`).

        Raises
        ------
        KeyError
            An unknown zone (the message lists the known ones).
        """
        za, zb = self.find(a), self.find(b)
        ra, rb = self._results[za["id"]], self._results[zb["id"]]
        cmp = compare_zones(ra, rb, library=self.library, parameters=self.features)
        stat = compare_zones(ra, rb, parameters=self.features)
        return {"a": za["id"], "b": zb["id"], "library": cmp.to_dict(), "statistical": stat.to_dict()}
