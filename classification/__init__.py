"""Tissue classification from identified biomechanical parameters.

Modules
-------
bayes
    Gaussian Bayes classifiers: BC/SBC of the paper (eqs 19–21) and a
    full-covariance variant, with optional unknown-tissue detection.
library
    :class:`TissueLibrary`: per-class statistics with provenance, JSON I/O.
zones
    :func:`compare_zones`: do two palpated zones differ?
registry
    :class:`~classification.registry.ZoneRegistry`: the zones palpated so
    far — identify a press, classify it, its novelty, compare it with the
    previous and the labelled zones, the zone entry.  Import it from
    ``classification.registry`` (it loads the identification code).
plots
    Confusion matrices and parameter distributions (matplotlib, Agg).

The phantom study is in teleop.experiments.phantoms and the
``palpate identify | train | classify | phantoms`` commands in
teleop.cli.classification.
"""

from classification.bayes import FullCovarianceGaussianClassifier, GaussianBayesClassifier
from classification.library import Provenance, TissueClass, TissueLibrary, paper_library, unit_factor
from classification.zones import Driver, ZoneComparison, ZoneEstimates, compare_zones

__all__ = [
    "Driver",
    "FullCovarianceGaussianClassifier",
    "GaussianBayesClassifier",
    "Provenance",
    "TissueClass",
    "TissueLibrary",
    "ZoneComparison",
    "ZoneEstimates",
    "compare_zones",
    "paper_library",
    "unit_factor",
]
