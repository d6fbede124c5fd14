"""Calibrated class probabilities (issue 18, item 5): ECE, temperature, the overlapping pair.

Ecoflex 00-50 and Dragon Skin 10 overlap (k_l about 2 within-class standard
deviations apart), and k_l and k_nl of one palpation are almost perfectly
correlated within a class, so the naive product of eq 21 counts the same
evidence twice.  These tests measure the calibration of the classifiers on
held-out samples (synthetic draws with that structure, and the 190 measured
phantom curves) and check that the cross-validated posterior temperature the
library carries fixes the over-confidence without changing a single
prediction.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats
from scipy.special import softmax

from classification import TissueLibrary, ZoneEstimates, compare_zones
from classification.bayes import (
    GaussianBayesClassifier,
    calibration_curve,
    calibration_summary,
    expected_calibration_error,
    fit_temperature,
    stratified_folds,
)
from classification.registry import ZoneRegistry, classification_fields
from device.errors import ConfigError, DataFormatError

FEATURES = ["k_l", "k_nl"]
# four classes like the simulated silicones: (k_l N/m, k_nl N/m^3) means, relative spread 3 % (k_l) and 9 % (k_nl),
# within-class correlation 0.999; "b" and "c" are 2 standard deviations apart along the correlation (00-50 / DS10)
MEANS = {"a": (230.0, 1.05e7), "b": (480.0, 9.0e7), "c": (510.0, 1.08e8), "d": (730.0, 3.2e8)}
SPREAD = (0.03, 0.09)
RHO = 0.999


def class_cov(mean):
    s = np.array(mean) * SPREAD
    return np.array([[s[0] ** 2, RHO * s[0] * s[1]], [RHO * s[0] * s[1], s[1] ** 2]])


def draw(rng, n_per_class, names=None):
    names = list(names or MEANS)
    X = np.vstack([rng.multivariate_normal(MEANS[c], class_cov(MEANS[c]), n_per_class) for c in names])
    return X, np.repeat(np.array(names), n_per_class)


def b_c_separation():
    """Mahalanobis distance of classes b and c (equal-ish covariances, pooled)."""
    d = np.subtract(MEANS["c"], MEANS["b"])
    S = 0.5 * (class_cov(MEANS["b"]) + class_cov(MEANS["c"]))
    D = np.sqrt(np.diag(S))
    return float(np.sqrt((d / D) @ np.linalg.solve(S / np.outer(D, D), d / D)))


# --------------------------------------------------------------------------
# the measures
# --------------------------------------------------------------------------


def test_ece_and_reliability_bins_match_a_hand_computed_case():
    classes = ["x", "y"]
    P = np.array([[0.95, 0.05], [0.95, 0.05], [0.4, 0.6], [0.4, 0.6]])
    y = ["x", "y", "y", "y"]
    curve = calibration_curve(y, P, classes, n_bins=10)
    # bin [0.9, 1]: confidence 0.95, accuracy 1/2; bin [0.6, 0.7): confidence 0.6, accuracy 1
    assert curve.count.tolist() == [0, 0, 0, 0, 0, 0, 2, 0, 0, 2]
    assert curve.accuracy[9] == pytest.approx(0.5) and curve.confidence[6] == pytest.approx(0.6)
    assert np.isnan(curve.accuracy[0])
    ece = 0.5 * abs(0.5 - 0.95) + 0.5 * abs(1.0 - 0.6)
    assert expected_calibration_error(y, P, classes) == pytest.approx(ece, abs=1e-12)
    s = calibration_summary(y, P, classes)
    assert s["accuracy"] == 0.75 and s["n"] == 4
    assert s["log_loss"] == pytest.approx(-np.mean(np.log([0.95, 0.05, 0.6, 0.6])))
    assert s["brier"] == pytest.approx(np.mean([2 * 0.05**2, 2 * 0.95**2, 2 * 0.4**2, 2 * 0.4**2]))
    assert s["bins"]["accuracy"][0] is None
    with pytest.raises(DataFormatError, match="label 'z' is not one of the classes"):
        expected_calibration_error(["z"] * 4, P, classes)
    with pytest.raises(DataFormatError, match="proba must have shape"):
        expected_calibration_error(y, P[:, :1], classes)
    with pytest.raises(ConfigError, match="n_bins"):
        calibration_curve(y, P, classes, n_bins=0)


def test_ece_of_calibrated_and_of_over_confident_probabilities():
    """Outcomes drawn with the stated probability: ECE is binning noise only
    (n = 20 000, 10 bins: expected ≈ 0.006); stated 0.9 for a 0.75 truth: ECE ≈ 0.15."""
    rng = np.random.default_rng(5)
    p = rng.uniform(0.5, 1.0, 20_000)
    right = rng.uniform(size=p.size) < p
    P = np.column_stack([p, 1 - p])
    y = np.where(right, "x", "y")
    assert expected_calibration_error(y, P, ["x", "y"]) < 0.015
    right = rng.uniform(size=p.size) < 0.75
    P = np.tile([0.9, 0.1], (p.size, 1))
    assert expected_calibration_error(np.where(right, "x", "y"), P, ["x", "y"]) == pytest.approx(0.15, abs=0.02)


def test_fit_temperature_recovers_a_known_temperature_and_never_sharpens():
    rng = np.random.default_rng(6)
    n, k = 20_000, 3
    ll = rng.normal(0.0, 3.0, (n, k))
    truth = softmax(ll / 2.0, axis=1)                  # the true posterior is the likelihood tempered by T = 2
    y = np.array([rng.choice(k, p=row) for row in truth])
    T = fit_temperature(ll, y, np.arange(k))
    assert T == pytest.approx(2.0, rel=0.06)           # NLL curvature at 20 000 samples: sd of T ≈ 1.5 %
    # separable held-out samples: the loss falls as T → 0; the fit stays at the lower bound, 1
    sep = np.where(np.arange(k)[None, :] == y[:, None], 0.0, -50.0)
    assert fit_temperature(sep, y, np.arange(k)) == 1.0
    with pytest.raises(ConfigError, match="temperature"):
        fit_temperature(ll, y, np.arange(k), bounds=(0.0, 10.0))
    with pytest.raises(ConfigError, match="temperature must be"):
        GaussianBayesClassifier(temperature=-1.0).fit(ll[:, :1], y)


# --------------------------------------------------------------------------
# correlated features: the naive product is over-confident; the library's temperature fixes it
# --------------------------------------------------------------------------


def test_cross_validated_temperature_calibrates_the_naive_classifier_on_held_out_draws():
    """A library of 200 trials per class, 2 000 fresh draws per class.

    With ρ = 0.999 the naive product counts k_l's evidence twice: the
    cross-validated temperature must land near 2 (bound [1.6, 2.6]; 1.83–2.29
    over 40 seeds).  Held-out bounds: ECE after ≤ 0.025 (0.003–0.016 over 40
    seeds), below the uncalibrated ECE (0.028–0.047); log loss lower;
    predictions identical (tempering cannot change an equal-prior argmax)
    and accuracy within 0.02 of the Bayes rate of the true Gaussians.
    """
    rng = np.random.default_rng(7)
    Xtr, ytr = draw(rng, 200)
    lib = TissueLibrary.from_samples(Xtr, ytr, FEATURES, feature_units=["N/m", "N/m^3"])
    cal = lib.calibration_for("naive", FEATURES)
    assert cal is not None and 1.6 <= cal.temperature <= 2.6
    assert cal.n_samples == 800 and "10-fold" in cal.method
    assert cal.log_loss_after <= cal.log_loss_before
    Xte, yte = draw(rng, 2000)
    calibrated = lib.to_classifier("naive")
    raw = lib.to_classifier("naive", temperature=1.0)
    assert calibrated.temperature == cal.temperature
    after = calibration_summary(yte, calibrated.predict_proba(Xte), calibrated.classes_)
    before = calibration_summary(yte, raw.predict_proba(Xte), raw.classes_)
    assert after["ece"] <= 0.025 and after["ece"] < before["ece"]
    assert after["log_loss"] < before["log_loss"]
    np.testing.assert_array_equal(calibrated.predict(Xte), raw.predict(Xte))
    # the Bayes rate of the true classes (a and d are never confused; b vs c: Φ(Δ/2) each)
    bayes = (2 + 2 * stats.norm.cdf(b_c_separation() / 2)) / 4
    assert after["accuracy"] >= bayes - 0.02


def test_libraries_of_32_trials_are_calibrated_on_average():
    """As shipped: 32 trials per class.  One library's held-out ECE also carries
    the error of its 32-trial means and sds (0.003–0.053 over 40 seeds), so the
    bound is on the mean over 10 libraries: ≤ 0.025 calibrated (measured
    0.016), and below the uncalibrated mean (0.04)."""
    rng = np.random.default_rng(10)
    before, after = [], []
    for _ in range(10):
        lib = TissueLibrary.from_samples(*draw(rng, 32), FEATURES)
        Xte, yte = draw(rng, 1000)
        for clf, out in ((lib.to_classifier("naive", temperature=1.0), before), (lib.to_classifier("naive"), after)):
            out.append(expected_calibration_error(yte, clf.predict_proba(Xte), clf.classes_))
    assert np.mean(after) <= 0.025 and np.mean(after) < np.mean(before)


def test_overlapping_pair_posterior_is_not_near_one_between_the_two_classes():
    """Samples between the means of the overlapping pair b and c (library of 200 trials per class).

    The true posterior of the pair (one effective feature, Mahalanobis
    separation Δ ≈ 2.0) at a fraction f of the way from b to c is
    1/(1 + exp(−Δ² |½ − f|)): 0.88 at a mean, 0.73 a quarter of the way.
    Bounds: calibrated top posterior ≤ 0.82 for f in [0.25, 0.75] (≤ 0.80
    over 40 seeds) and in [0.78, 0.96] at the means (0.82–0.94); uncalibrated
    it is ≥ 0.96 at the means (the double-counted evidence: 0.98).  Far from
    the pair (class a's mean) the posterior stays ≥ 0.999: calibration does
    not blur separated classes.
    """
    rng = np.random.default_rng(8)
    lib = TissueLibrary.from_samples(*draw(rng, 200), FEATURES)
    calibrated, raw = lib.to_classifier("naive"), lib.to_classifier("naive", temperature=1.0)
    b, c = (lib[n].mean for n in ("b", "c"))
    inner = np.array([b + f * (c - b) for f in np.linspace(0.25, 0.75, 11)])
    assert calibrated.predict_proba(inner).max(axis=1).max() <= 0.82
    ends = np.array([b, c])
    top = calibrated.predict_proba(ends).max(axis=1)
    assert np.all((top >= 0.78) & (top <= 0.96)), top
    assert np.all(raw.predict_proba(ends).max(axis=1) >= 0.96)
    assert calibrated.predict_proba(lib["a"].mean[None]).max() >= 0.999


def test_zone_comparison_uses_the_temperature():
    """P(differ) between one trial at b's mean and one at c's (library of 200 per
    class): the library rule's two posteriors are tempered, so it is less sure
    that they differ than the untempered rule; a vs d still differ (> 0.99)."""
    rng = np.random.default_rng(9)
    lib = TissueLibrary.from_samples(*draw(rng, 200), FEATURES)
    b, c = (ZoneEstimates.from_arrays(lib[n].mean, parameter_names=FEATURES) for n in ("b", "c"))
    calibrated = lib.to_classifier("naive")
    p_cal = compare_zones(b, c, classifier=calibrated).probability
    p_raw = compare_zones(b, c, classifier=lib.to_classifier("naive", temperature=1.0)).probability
    # posteriors (0.9, 0.1) vs (0.1, 0.9) give 0.82; (0.98, 0.02) vs (0.02, 0.98) give 0.96
    assert 0.6 <= p_cal <= 0.9 and p_raw > p_cal + 0.05, (p_cal, p_raw)
    a, d = (ZoneEstimates.from_arrays(lib[n].mean, parameter_names=FEATURES) for n in ("a", "d"))
    assert compare_zones(a, d, library=lib).probability > 0.99


# --------------------------------------------------------------------------
# the shipped library: the identify reply's probabilities
# --------------------------------------------------------------------------


def test_shipped_library_reply_is_calibrated_for_ecoflex_00_50_and_dragon_skin_10():
    """The zone registry's classifier (the identify reply's ``probabilities``).

    The shipped library's k_l and k_nl are 2 class sds apart for this pair
    (Mahalanobis 1.96 with the full covariance), so a zone a quarter to
    three quarters of the way between them must not get more than 0.80
    (ideal ≤ 0.72), and one at either mean at most 0.93 (ideal 0.87;
    untempered eq 21 gives 0.98); Ecoflex Gel and Dragon Skin 30, far
    from every other class, keep ≥ 0.99 at their means.
    """
    reg = ZoneRegistry()
    cal = reg.library.calibration_for("naive", reg.features)
    assert cal is not None and cal.temperature > 1.5 and reg.classifier.temperature == cal.temperature
    a, b = (reg.library.subset(reg.features)[n].mean for n in ("ecoflex-00-50", "dragon-skin-10"))
    for f in np.linspace(0.25, 0.75, 5):
        fields = classification_fields(reg.classifier, (a + f * (b - a))[None])
        assert max(fields["probabilities"].values()) <= 0.80
    for name, x in (("ecoflex-00-50", a), ("dragon-skin-10", b)):
        fields = classification_fields(reg.classifier, x[None])
        assert fields["most_likely"] == name and 0.75 <= fields["probabilities"][name] <= 0.93
    for name in ("ecoflex-gel", "dragon-skin-30"):
        x = reg.library.subset(reg.features)[name].mean[None]
        assert classification_fields(reg.classifier, x)["probabilities"][name] >= 0.99


# --------------------------------------------------------------------------
# measured phantoms (190 compression curves): nested cross-validation
# --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def phantom_features():
    from teleop.experiments.phantoms import elastic_features

    return elastic_features()


def _nested(X, y, fold_of, kind):
    """Out-of-fold posteriors: per outer fold a library (calibrated by its own inner CV) from the other folds."""
    classes = np.unique(y)
    P0, P1 = np.zeros((y.size, classes.size)), np.zeros((y.size, classes.size))
    for f in np.unique(fold_of):
        te = fold_of == f
        lib = TissueLibrary.from_samples(X[~te], y[~te], FEATURES)
        P0[te] = lib.to_classifier(kind, temperature=1.0).predict_proba(X[te])
        P1[te] = lib.to_classifier(kind).predict_proba(X[te])
    return calibration_summary(y, P0, classes), calibration_summary(y, P1, classes)


def test_phantom_curves_held_out_calibration_and_accuracy(phantom_features):
    """19 recipes × 10 curves, stratified 5-fold (seed 1) outer cross-validation.

    Bounds: naive SBC(k_l, k_nl) and full classifier: held-out ECE ≤ 0.03
    after calibration (measured 0.019 and 0.010), log loss not worse,
    accuracy unchanged and ≥ 0.95 (measured 0.979 / 0.984).
    """
    X, y, _ = phantom_features
    folds = stratified_folds(y, 5, seed=1)
    for kind in ("naive", "full"):
        before, after = _nested(X, y, folds, kind)
        assert after["ece"] <= 0.03, (kind, after["ece"])
        assert after["log_loss"] <= before["log_loss"] + 1e-9
        assert after["accuracy"] == before["accuracy"] >= 0.95


def test_phantom_specimen_shift_calibration_softens_confident_mistakes(phantom_features):
    """Train on one specimen of each recipe, test on the other (a shift the
    library never saw).  Uncalibrated, wrong calls come at P ≈ 1 (log loss
    > 10, measured 23.7 for the naive classifier); the temperature cuts the
    log loss at least 4-fold (measured 8.7×) and the ECE (0.168 → 0.127),
    but not to a calibrated level: within-library cross-validation cannot
    see specimen-to-specimen variation (docs/classification.md)."""
    X, y, spec = phantom_features
    folds = np.unique(spec, return_inverse=True)[1]
    before, after = _nested(X, y, folds, "naive")
    assert before["log_loss"] > 10.0
    assert after["log_loss"] < before["log_loss"] / 4
    assert after["ece"] < before["ece"]
    assert after["accuracy"] == before["accuracy"] >= 0.8
