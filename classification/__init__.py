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
phantoms
    Loading of phantom compression curves / palpate recordings and the
    phantom identification–classification check.
plots
    Confusion matrices and parameter distributions (matplotlib, Agg).
cli
    ``palpate identify | train | classify | phantoms`` subcommands.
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
