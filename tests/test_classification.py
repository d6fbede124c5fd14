"""Gaussian Bayes classifiers, tissue libraries and zone comparison."""

from __future__ import annotations

import json

import numpy as np
import pytest

from classification import (
    FullCovarianceGaussianClassifier,
    GaussianBayesClassifier,
    TissueLibrary,
    ZoneEstimates,
    compare_zones,
    paper_library,
    unit_factor,
)
from classification.library import Provenance
from device.errors import ConfigError, DataFormatError, NotFittedError
from device.tissue.materials import PAPER_SILICONES, PAPER_TABLE1, PAPER_TABLE2
from estimation.identification import LINEAR, identify

CLASSES = list(PAPER_SILICONES)  # gel, 00-50, DS10, DS30
# Tables 1–2 in per-mm units: columns k_l (N/mm), k_nl (N/mm^3)
MEANS = np.array([[PAPER_TABLE1[c]["k_l"], PAPER_TABLE1[c]["k_nl"]] for c in CLASSES])
SDS = np.array([[PAPER_TABLE2[c]["k_l"], PAPER_TABLE2[c]["k_nl"]] for c in CLASSES])


def draw(rng, n_per_class, cols=(0, 1)):
    """Samples from the paper's class Gaussians (independent features, as tabulated)."""
    cols = list(cols)
    X = np.concatenate([rng.normal(MEANS[j, cols], SDS[j, cols], (n_per_class, len(cols)))
                        for j in range(len(CLASSES))])
    y = np.repeat(np.array(CLASSES), n_per_class)
    return X, y


def expected_rates(means, sds, n_grid):
    """Per-class correct-classification rate of the equal-prior Bayes rule.

    Integrates each class's pdf over its own decision region on a grid of
    ±7σ around its mean (independent Gaussian features).
    """
    k, d = means.shape
    rates = []
    for c in range(k):
        axes = [np.linspace(means[c, j] - 7 * sds[c, j], means[c, j] + 7 * sds[c, j], n_grid) for j in range(d)]
        pts = np.stack([m.ravel() for m in np.meshgrid(*axes, indexing="ij")], axis=1)
        ll = np.sum(-0.5 * ((pts[:, None, :] - means[None]) / sds[None]) ** 2 - np.log(sds[None]), axis=2)
        w = np.exp(ll[:, c] - ll[:, c].max())
        rates.append(w[np.argmax(ll, axis=1) == c].sum() / w.sum())
    return np.array(rates)


# --------------------------------------------------------------------------
# classifiers reach the rates implied by the Gaussians' overlap
# --------------------------------------------------------------------------


@pytest.mark.parametrize("cols, make, n_grid", [
    ((0,), GaussianBayesClassifier, 20001),          # BC on k_l (eq 20)
    ((1,), GaussianBayesClassifier, 20001),          # BC on k_nl
    ((0, 1), GaussianBayesClassifier, 601),          # SBC on (k_l, k_nl) (eq 21)
    ((0, 1), FullCovarianceGaussianClassifier, 601),  # full covariance: same truth, same rates
])
def test_per_class_rates_match_gaussian_overlap(cols, make, n_grid):
    """Trained on 10 000 draws per class, tested on 5 000 fresh ones.

    The test rate's binomial sd is <= 0.0071 and training error moves the
    boundary by ~1 % of σ, so |measured − expected| <= 0.03 (> 3.5 sd).
    """
    rng = np.random.default_rng(42)
    expected = expected_rates(MEANS[:, list(cols)], SDS[:, list(cols)], n_grid)
    Xtr, ytr = draw(rng, 10_000, cols)
    clf = make().fit(Xtr, ytr)
    Xte, yte = draw(rng, 5_000, cols)
    pred = clf.predict(Xte)
    measured = np.array([np.mean(pred[yte == c] == c) for c in CLASSES])
    np.testing.assert_allclose(measured, expected, atol=0.03)
    # sanity of the overlap itself: k_l alone confuses 00-50 and DS10
    if cols == (0,):
        assert expected[1] < 0.75 and expected[2] < 0.75


def test_learned_attributes_and_api():
    rng = np.random.default_rng(1)
    X, y = draw(rng, 32)
    clf = GaussianBayesClassifier().fit(X, y, feature_names=["k_l", "k_nl"])
    assert list(clf.classes_) == sorted(CLASSES)
    assert clf.theta_.shape == (4, 2) and clf.var_.shape == (4, 2) and clf.n_features_in_ == 2
    np.testing.assert_allclose(clf.class_prior_, 0.25)
    i = list(clf.classes_).index("ecoflex-gel")
    np.testing.assert_allclose(clf.theta_[i], X[y == "ecoflex-gel"].mean(0))
    np.testing.assert_allclose(clf.var_[i], X[y == "ecoflex-gel"].var(0, ddof=1), rtol=1e-6)
    P = clf.predict_proba(X)
    np.testing.assert_allclose(P.sum(1), 1.0)
    np.testing.assert_allclose(np.exp(clf.predict_log_proba(X)), P)
    assert 0.0 <= clf.score(X, y) <= 1.0
    full = FullCovarianceGaussianClassifier().fit(X, y)
    assert full.covariance_.shape == (4, 2, 2)
    # priors: a mapping is accepted and changes the posterior in the expected direction
    skew = GaussianBayesClassifier(priors={c: (0.7 if c == "dragon-skin-10" else 0.1) for c in CLASSES}).fit(X, y)
    j = list(skew.classes_).index("dragon-skin-10")
    assert np.all(skew.predict_proba(X)[:, j] >= P[:, j] - 1e-12)


def test_full_covariance_beats_naive_on_correlated_features():
    """Two classes whose difference lies mostly across a strong correlation
    (the k_l/k_nl situation): the naive product cannot use it."""
    rng = np.random.default_rng(3)
    C = np.array([[1.0, 0.98], [0.98, 1.0]])
    mb = [0.5, 0.0]
    X = np.vstack([rng.multivariate_normal([0, 0], C, 2000), rng.multivariate_normal(mb, C, 2000)])
    Xt = np.vstack([rng.multivariate_normal([0, 0], C, 2000), rng.multivariate_normal(mb, C, 2000)])
    y = np.repeat(["a", "b"], 2000)
    naive = GaussianBayesClassifier().fit(X, y).score(Xt, y)
    full = FullCovarianceGaussianClassifier().fit(X, y).score(Xt, y)
    # Mahalanobis separation 0.5/√(1 − 0.98²) = 2.51: Bayes accuracy Φ(1.26) = 0.896;
    # the naive rule only sees 0.5 σ: Φ(0.25) = 0.599.  Test sd ≈ 0.008.
    assert full > 0.87 and naive < 0.65, (full, naive)


# --------------------------------------------------------------------------
# bad input
# --------------------------------------------------------------------------


@pytest.mark.parametrize("make", [GaussianBayesClassifier, FullCovarianceGaussianClassifier])
def test_bad_input_is_a_clear_error(make):
    rng = np.random.default_rng(5)
    X, y = draw(rng, 10)
    with pytest.raises(NotFittedError, match="not fitted"):
        make().predict(X)
    bad = X.copy()
    bad[4, 1] = np.nan
    with pytest.raises(DataFormatError, match="NaN/inf.*row 4, feature 1"):
        make().fit(bad, y)
    with pytest.raises(DataFormatError, match="empty"):
        make().fit(np.empty((0, 2)), [])
    with pytest.raises(DataFormatError, match="single class"):
        make().fit(X[:10], y[:10])
    with pytest.raises(DataFormatError, match="labels and rows differ"):
        make().fit(X, y[:-1])
    clf = make().fit(X, y)
    with pytest.raises(DataFormatError, match="3 feature.*fitted with 2"):
        clf.predict(np.ones((2, 3)))
    with pytest.raises(DataFormatError, match="NaN"):
        clf.predict([[np.inf, 0.1]])
    with pytest.raises(ConfigError, match="priors"):
        make(priors=[0.5, 0.5]).fit(X, y)
    with pytest.raises(DataFormatError, match="at least 2"):
        make().fit(np.vstack([X, [[9.0, 9.0]]]), np.append(y, "lonely"))


# --------------------------------------------------------------------------
# unknown tissue
# --------------------------------------------------------------------------


def test_unknown_far_sample_and_in_distribution_label():
    rng = np.random.default_rng(9)
    X, y = draw(rng, 32)
    for make in (GaussianBayesClassifier, FullCovarianceGaussianClassifier):
        clf = make(unknown_threshold=1e-3).fit(X, y)
        pred = clf.predict([[2.0, 1.5], MEANS[3]])
        assert pred[0] == "unknown" and pred[1] == "dragon-skin-30"
        assert make().fit(X, y).predict([[2.0, 1.5]])[0] in CLASSES  # forced label without threshold


def test_unknown_false_alarm_rate_matches_threshold():
    """Averaged over training sets of the paper's size (32 trials), the full
    classifier flags a fresh in-distribution sample with probability α:
    20 training sets × 4 classes × 500 draws at α = 0.01 -> sd ≈ 0.0006
    (plus training-set variation), bound [0.0075, 0.0125]; a plain χ² rule
    would give ≈ 0.02 here (measured 0.021)."""
    rng = np.random.default_rng(13)
    alpha, flagged, total = 0.01, 0, 0
    for _ in range(20):
        X, y = draw(rng, 32)
        clf = FullCovarianceGaussianClassifier(unknown_threshold=alpha).fit(X, y)
        Xt, _ = draw(rng, 500)
        flagged += int(np.sum(clf.predict(Xt) == "unknown"))
        total += Xt.shape[0]
    assert 0.0075 <= flagged / total <= 0.0125, flagged / total


# --------------------------------------------------------------------------
# library
# --------------------------------------------------------------------------


def test_library_round_trip_gives_identical_predictions(tmp_path):
    rng = np.random.default_rng(17)
    X, y = draw(rng, 32)
    X_si = X * [1e3, 1e9]
    lib = TissueLibrary.from_samples(X_si, y, ["k_l", "k_nl"], feature_units=["N/m", "N/m^3"],
                                     provenance=Provenance(source="synthetic from Tables 1-2", protocol="test"))
    path = lib.save(tmp_path / "lib.json")
    back = TissueLibrary.load(path)
    assert back.provenance == lib.provenance and back.class_names == lib.class_names
    Xt, _ = draw(rng, 200)
    Xt = Xt * [1e3, 1e9]
    for kind, make in (("naive", GaussianBayesClassifier), ("full", FullCovarianceGaussianClassifier)):
        a = lib.to_classifier(kind).predict_proba(Xt)
        b = back.to_classifier(kind).predict_proba(Xt)
        np.testing.assert_array_equal(a, b)
        # the library path and fitting on the samples are the same classifier
        direct = make().fit(X_si, y).predict(Xt)
        np.testing.assert_array_equal(back.to_classifier(kind).predict(Xt), direct)
    # feature subset and unit conversion
    mm = back.to_units("mm")
    assert mm.feature_units == ("N/mm", "N/mm^3")
    np.testing.assert_allclose(mm["ecoflex-gel"].mean, lib["ecoflex-gel"].mean * [1e-3, 1e-9])
    assert back.to_classifier("naive", features=["k_nl"]).n_features_in_ == 1


def test_library_rejects_unknown_schema_and_malformed_files(tmp_path):
    lib = paper_library()
    d = lib.to_dict()
    p = tmp_path / "v99.json"
    p.write_text(json.dumps(dict(d, schema_version=99)))
    with pytest.raises(DataFormatError, match="unsupported schema_version 99"):
        TissueLibrary.load(p)
    p.write_text(json.dumps({k: v for k, v in d.items() if k != "schema_version"}))
    with pytest.raises(DataFormatError, match="missing 'schema_version'"):
        TissueLibrary.load(p)
    p.write_text('{"schema_version": 1,\n "classes": [')
    with pytest.raises(DataFormatError, match=r"v99.json:2: invalid JSON"):
        TissueLibrary.load(p)
    broken = json.loads(json.dumps(d))
    broken["classes"][1]["mean"] = [1.0]
    p.write_text(json.dumps(broken))
    with pytest.raises(DataFormatError, match="ecoflex-00-50.*mean and std need 4"):
        TissueLibrary.load(p)
    with pytest.raises(DataFormatError, match="cannot read"):
        TissueLibrary.load(tmp_path / "missing.json")


def test_paper_library_and_table_units():
    lib = paper_library()
    assert lib.feature_units == ("N/m", "N·s/m", "N/m^3", "N·s/m")
    assert lib["ecoflex-00-50"].mean[0] == pytest.approx(489.9)
    assert lib["ecoflex-00-50"].mean[2] == pytest.approx(0.1101e9)
    with pytest.raises(ConfigError, match="kind='full' needs covariances"):
        lib.to_classifier("full", features=["k_l", "k_nl"])
    assert unit_factor("N/mm^3", "N/m^3") == pytest.approx(1e9)
    with pytest.raises(ConfigError):
        unit_factor("N/m", "N/m^3")
    built = TissueLibrary.from_table({"a": [1.0], "b": [2.0]}, {"a": [0.1], "b": [0.1]}, ["k_l"], ["N/mm"])
    assert built.to_classifier().predict([[1.9]])[0] == "b"
    # a table has no trials to calibrate on: its classifiers are untempered
    assert lib.calibrations == () and lib.to_classifier("naive").temperature == 1.0


# --------------------------------------------------------------------------
# calibration stored in the library
# --------------------------------------------------------------------------


def test_library_calibrations_survive_json_subset_and_units(tmp_path):
    """from_samples calibrates both kinds over every feature subset; the
    temperatures round-trip through JSON bit for bit, follow subset() and
    to_units(), and to_classifier applies them unless told otherwise."""
    rng = np.random.default_rng(31)
    X, y = draw(rng, 32)
    X_si = X * [1e3, 1e9]
    lib = TissueLibrary.from_samples(X_si, y, ["k_l", "k_nl"], feature_units=["N/m", "N/m^3"])
    got = {(c.kind, tuple(sorted(c.features))) for c in lib.calibrations}
    assert got == {(k, f) for k in ("naive", "full") for f in (("k_l",), ("k_nl",), ("k_l", "k_nl"))}
    for c in lib.calibrations:
        assert c.temperature >= 1.0 and c.n_samples == 128
        assert c.log_loss_after <= c.log_loss_before + 1e-12   # the fit minimises it; T = 1 is a candidate
    back = TissueLibrary.load(lib.save(tmp_path / "lib.json"))
    assert back.calibrations == lib.calibrations
    T = lib.calibration_for("naive", ["k_nl", "k_l"]).temperature   # any feature order
    assert back.to_classifier("naive").temperature == T
    assert back.to_classifier("naive", temperature=1.0).temperature == 1.0
    mm = back.to_units("mm")
    Xt = draw(rng, 50)[0]
    np.testing.assert_allclose(mm.to_classifier("naive").predict_proba(Xt),
                               back.to_classifier("naive").predict_proba(Xt * [1e3, 1e9]), rtol=1e-9, atol=1e-12)
    sub = back.subset(["k_l"])
    assert {c.features for c in sub.calibrations} == {("k_l",)}
    assert sub.to_classifier("naive").temperature == lib.calibration_for("naive", ["k_l"]).temperature
    # calibrate() on held-out labelled estimates replaces the kind's entry
    Xh, yh = draw(rng, 200)
    re = back.calibrate(Xh * [1e3, 1e9], yh, kind="naive", method="held-out draws")
    cal = re.calibration_for("naive")
    assert cal.method == "held-out draws" and cal.n_samples == 800 and 1.0 <= cal.temperature
    assert len(re.calibrations) == len(back.calibrations)
    # too few trials per class to cross-validate: no calibration, T = 1
    tiny = TissueLibrary.from_samples(X_si[[0, 1, 32, 33]], y[[0, 1, 32, 33]], ["k_l", "k_nl"])
    assert tiny.calibrations == () and tiny.to_classifier("naive").temperature == 1.0
    assert TissueLibrary.from_samples(X_si, y, ["k_l", "k_nl"], calibrate=False).calibrations == ()


def test_library_rejects_malformed_calibrations(tmp_path):
    rng = np.random.default_rng(32)
    X, y = draw(rng, 8)
    d = TissueLibrary.from_samples(X, y, ["k_l", "k_nl"]).to_dict()
    p = tmp_path / "cal.json"
    cases = [
        ({"kind": "naive", "features": ["k_l"], "temperature": -2.0}, r"cal.json: .*temperature must be a finite number > 0"),
        ({"kind": "naive", "features": ["b_l"], "temperature": 2.0}, r"cal.json: calibration of 'naive' names features \['b_l'\]"),
        ({"kind": "lda", "features": ["k_l"], "temperature": 2.0}, r"cal.json: calibration kind must be one of"),
        ({"kind": "naive", "features": ["k_l"], "temperature": "2"}, r"calibration\[0\].temperature must be a number"),
        ({"kind": "naive", "features": ["k_l"]}, r"calibration\[0\] needs 'kind', 'features' and 'temperature'"),
        ({"kind": "naive", "features": ["k_l"], "temperature": 2.0, "colour": 1}, r"unknown field\(s\) \['colour'\]"),
    ]
    for row, match in cases:
        p.write_text(json.dumps(dict(d, calibration=[row])))
        with pytest.raises(DataFormatError, match=match):
            TissueLibrary.load(p)
    twice = {"kind": "naive", "features": ["k_l", "k_nl"], "temperature": 2.0}
    p.write_text(json.dumps(dict(d, calibration=[twice, dict(twice, features=["k_nl", "k_l"])])))
    with pytest.raises(DataFormatError, match="two calibrations of 'naive'"):
        TissueLibrary.load(p)
    # a library file without the field (written before calibration existed) loads, uncalibrated
    p.write_text(json.dumps({k: v for k, v in d.items() if k != "calibration"}))
    assert TissueLibrary.load(p).calibrations == ()


# --------------------------------------------------------------------------
# zones
# --------------------------------------------------------------------------


def _trial(rng, k, b=4.0, x0=0.012, noise=0.01):
    t = np.arange(400) * 0.005
    delta = 2.5e-3 + 0.8e-3 * np.sin(np.pi * t) + 0.3e-3 * np.sin(7 * t)
    v = np.gradient(delta, t)
    f = LINEAR.predict([k, b], delta, v) + rng.normal(0, noise, t.size)
    return identify(x0 + delta, v, f, "linear", x0=x0)


def test_wald_same_material_false_positive_rate_is_bounded():
    """One trial each, identical tissue: P(differs) = α = 0.05; over 300
    seeds binomial sd = 0.0126, so the rate stays below 0.09 (> 3 sd)."""
    rng = np.random.default_rng(23)
    fp = sum(compare_zones(_trial(rng, 490.0), _trial(rng, 490.0)).differs for _ in range(300))
    assert fp / 300 <= 0.09


def test_wald_different_materials_differ_and_name_the_driver():
    rng = np.random.default_rng(24)
    res = compare_zones(_trial(rng, 516.0), _trial(rng, 490.0))  # DS10 vs 00-50 k_l
    assert res.differs and res.method == "wald" and res.p_value < 1e-6
    assert res.drivers[0].parameter == "k_l" and res.drivers[0].statistic > 0
    json.dumps(res.to_dict())


def test_several_trials_hotelling_and_welch():
    """10 trials per zone from Table 1–2 Gaussians (SI).  Same material:
    false-positive rate <= 0.09 over 200 seeds (α = 0.05, sd 0.015);
    00-50 vs DS10 (k_nl 4 sd apart): detected in >= 95 % of seeds."""
    rng = np.random.default_rng(29)
    lib = paper_library(features=["k_l", "k_nl"])
    m50, s50 = lib["ecoflex-00-50"].mean, lib["ecoflex-00-50"].std
    m10, s10 = lib["dragon-skin-10"].mean, lib["dragon-skin-10"].std

    def zone(m, s):
        return ZoneEstimates.from_arrays(rng.normal(m, s, (10, 2)), parameter_names=["k_l", "k_nl"],
                                         units=["N/m", "N/m^3"])

    fp = sum(compare_zones(zone(m50, s50), zone(m50, s50)).differs for _ in range(200))
    hits = [compare_zones(zone(m10, s10), zone(m50, s50)) for _ in range(200)]
    assert fp / 200 <= 0.09
    assert np.mean([h.differs for h in hits]) >= 0.95
    assert hits[0].method == "hotelling" and hits[0].drivers[0].parameter == "k_nl"
    one = compare_zones(zone(m10, s10), zone(m50, s50), parameters=["k_l"])
    assert one.method == "welch" and one.drivers[0].kind == "t"
    single = ZoneEstimates.from_arrays(rng.normal(m50, s50), parameter_names=["k_l", "k_nl"])
    pred = compare_zones(single, zone(m50, s50))
    assert pred.method == "prediction" and 0.0 <= pred.p_value <= 1.0


def test_prediction_false_positive_rate():
    """One trial against 10: same distribution -> rate α (exact F test);
    bound 0.09 over 300 seeds."""
    rng = np.random.default_rng(31)
    names = ["k_l", "k_nl"]
    fp = 0
    for _ in range(300):
        one = ZoneEstimates.from_arrays(rng.normal(MEANS[1], SDS[1]), parameter_names=names)
        many = ZoneEstimates.from_arrays(rng.normal(MEANS[1], SDS[1], (10, 2)), parameter_names=names)
        fp += compare_zones(one, many).differs
    assert fp / 300 <= 0.09


def test_library_rule():
    """P(differ) = 1 − Σ P(c|A) P(c|B): same class -> small, different -> large."""
    rng = np.random.default_rng(37)
    lib = paper_library(units="mm", features=["k_l", "k_nl"])
    names, units = ["k_l", "k_nl"], ["N/mm", "N/mm^3"]

    def zone(c, n=3):
        return ZoneEstimates.from_arrays(rng.normal(MEANS[c], SDS[c], (n, 2)), parameter_names=names, units=units)

    same = [compare_zones(zone(1), zone(1), library=lib) for _ in range(100)]
    assert np.mean([s.differs for s in same]) <= 0.05
    diff = compare_zones(zone(2), zone(1), library=lib)
    assert diff.differs and diff.probability > 0.9 and diff.method == "library"
    assert diff.classes == ("dragon-skin-10", "ecoflex-00-50")
    assert diff.drivers[0].parameter == "k_nl"
    # SI estimates against a per-mm library are converted
    si = ZoneEstimates.from_arrays(rng.normal(MEANS[0], SDS[0], (2, 2)) * [1e3, 1e9], parameter_names=names,
                                   units=["N/m", "N/m^3"])
    assert compare_zones(si, zone(3), library=lib).classes == ("ecoflex-gel", "dragon-skin-30")
    with pytest.raises(ConfigError, match="standard errors"):
        compare_zones(ZoneEstimates.from_arrays([1.0, 2.0]), ZoneEstimates.from_arrays([1.0, 2.0]))
