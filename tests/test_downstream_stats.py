"""Statistics of the downstream study: Wilson intervals, McNemar, the paired hierarchical bootstrap, Holm."""

from __future__ import annotations

import math

import numpy as np
import pytest

from splatkit import downstream as ds

Z95 = 1.959963984540054  # the 0.975 standard-normal quantile


def wilson_by_quadratic(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """The Wilson bounds as the roots p0 of (k/n - p0)^2 = z^2 p0 (1 - p0) / n (an independent route)."""
    ph = k / n
    # (1 + z^2/n) p0^2 - (2 ph + z^2/n) p0 + ph^2 = 0
    roots = np.roots([1.0 + z * z / n, -(2.0 * ph + z * z / n), ph * ph])
    return float(min(roots.real)), float(max(roots.real))


@pytest.mark.parametrize("k,n", [(0, 10), (5, 10), (10, 10), (1, 3), (37, 200), (199, 200)])
def test_wilson_matches_the_score_test_roots(k, n):
    lo, hi = ds.wilson_interval(k, n)
    rlo, rhi = wilson_by_quadratic(k, n)
    assert lo == pytest.approx(max(rlo, 0.0), abs=1e-9) and hi == pytest.approx(min(rhi, 1.0), abs=1e-9)


def test_wilson_textbook_values():
    # n = 10: 0/10 -> [0, 0.2775], 5/10 -> [0.2366, 0.7634], 10/10 -> [0.7225, 1] (e.g. Newcombe 1998)
    assert ds.wilson_interval(0, 10) == (0.0, pytest.approx(0.27753, abs=1e-5))
    assert ds.wilson_interval(5, 10) == (pytest.approx(0.23659, abs=1e-5), pytest.approx(0.76341, abs=1e-5))
    assert ds.wilson_interval(10, 10) == (pytest.approx(0.72247, abs=1e-5), 1.0)
    lo90, hi90 = ds.wilson_interval(5, 10, confidence=0.90)
    assert 0.2366 < lo90 < 0.5 < hi90 < 0.7634  # narrower at a lower level
    with pytest.raises(ValueError, match="successes"):
        ds.wilson_interval(11, 10)
    with pytest.raises(ValueError, match="successes"):
        ds.wilson_interval(0, 0)


def test_wilson_matches_scipy():
    stats = pytest.importorskip("scipy.stats")
    for k, n in [(3, 17), (0, 400), (123, 400)]:
        ci = stats.binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
        assert ds.wilson_interval(k, n) == (pytest.approx(ci.low, abs=1e-12), pytest.approx(ci.high, abs=1e-12))


def _pairs(n10: int, n01: int, n11: int = 7, n00: int = 4) -> tuple[np.ndarray, np.ndarray]:
    a = np.array([1] * n10 + [0] * n01 + [1] * n11 + [0] * n00)
    b = np.array([0] * n10 + [1] * n01 + [1] * n11 + [0] * n00)
    return a, b


def test_mcnemar_exact_against_binomtest():
    stats = pytest.importorskip("scipy.stats")
    for n10, n01 in [(3, 0), (0, 3), (5, 5), (12, 3), (40, 61), (1, 2), (0, 17)]:
        r = ds.mcnemar_exact(*_pairs(n10, n01))
        assert (r["n10"], r["n01"], r["n_pairs"]) == (n10, n01, n10 + n01 + 11)
        assert r["p_value"] == pytest.approx(stats.binomtest(n10, n10 + n01, 0.5).pvalue, rel=1e-12)
    # by hand: 12 vs 3 discordant pairs -> 2 * sum_{i<=3} C(15, i) / 2^15
    assert ds.mcnemar_exact(*_pairs(12, 3))["p_value"] == pytest.approx(2 * (1 + 15 + 105 + 455) / 2 ** 15)
    assert ds.mcnemar_exact(*_pairs(0, 0))["p_value"] == 1.0  # no discordant pair
    with pytest.raises(ValueError, match="pairs"):
        ds.mcnemar_exact([1, 0], [1])


def test_majority_mcnemar_by_hand():
    # 2 x 2 runs per arm would tie; use 1 x 3 runs: episode majorities of A = [1, 1, 0, 1], of B = [0, 1, 0, 0]
    a = np.array([[[[1, 1, 0, 1]], [[1, 0, 0, 1]], [[0, 1, 1, 0]]]], dtype=float)  # [1, 3, 1, 4]
    b = np.array([[[[0, 1, 0, 0]], [[1, 1, 0, 0]], [[0, 0, 1, 1]]]], dtype=float)
    r = ds.majority_mcnemar(a, b)
    assert (r["n10"], r["n01"], r["n_tied"]) == (2, 0, 0) and r["p_value"] == pytest.approx(0.5)
    # ties (2 of 4 runs) leave episodes out; different run counts give no p
    t = ds.majority_mcnemar(np.array([[[[1, 1, 1]], [[0, 1, 1]]]], float), np.array([[[[0, 1, 0]], [[0, 1, 0]]]], float))
    assert t["n_tied"] == 1 and t["n10"] == 1 and t["n01"] == 0 and t["n_pairs"] == 2
    assert ds.majority_mcnemar(a, b[:, :1])["p_value"] is None
    # two tasks: the pairs are the episode seeds, each seed's majority over runs x tasks (3 x 2 votes)
    a2 = np.concatenate([a, np.array([[[[1, 1, 0, 0]], [[1, 1, 0, 0]], [[1, 0, 1, 0]]]], float)], axis=2)
    b2 = np.concatenate([b, np.array([[[[0, 0, 0, 1]], [[0, 1, 0, 0]], [[0, 1, 0, 1]]]], float)], axis=2)
    r2 = ds.majority_mcnemar(a2, b2)  # votes of A per seed 5, 4, 2, 2 of 6; of B 1, 4, 1, 3 (a tie)
    assert (r2["n_pairs"], r2["n_tied"], r2["n10"], r2["n01"]) == (3, 1, 1, 0) and r2["p_value"] == 1.0
    t1 = ds.compare_arms(a2, b2, n_boot=50, seed=0)["task"][0]["mcnemar"]
    assert (t1["n10"], t1["n01"], t1["n_tied"]) == (2, 0, 0)  # task 0 alone: the one-task case above


def _arm(rng, p_episode: np.ndarray, P: int, S: int, unit_sd: float = 0.0) -> np.ndarray:
    """[P, S, T, E] bits with per-episode logits p_episode [T, E] and a per-unit logit effect."""
    eff = rng.normal(0.0, unit_sd, size=(P, 1, 1, 1))
    pr = 1.0 / (1.0 + np.exp(-(p_episode[None, None] + eff)))
    return (rng.random((P, S) + p_episode.shape) < pr).astype(float)


def test_bootstrap_known_variances():
    rng = np.random.default_rng(0)
    # one run: the replicates are an episode bootstrap, std sqrt(p (1 - p) / E) (T = 1)
    x = (rng.random((1, 1, 1, 400)) < 0.3).astype(float)
    rep = ds.bootstrap_success([x], n_boot=4000, seed=1)
    p = x.mean()
    assert rep["observed"][0] == pytest.approx(p)
    assert rep["overall"][:, 0].std() == pytest.approx(math.sqrt(p * (1 - p) / 400), rel=0.08)
    # three units, constant within each (all-success, all-fail, all-fail): the rate is the share of
    # draws of unit 0, Binomial(3, 1/3) / 3: mean 1/3, std sqrt(2/27)
    u = np.zeros((3, 2, 2, 50))
    u[0] = 1.0
    r = ds.bootstrap_success([u], n_boot=6000, seed=2)["overall"][:, 0]
    assert set(np.round(r * 3).astype(int)) == {0, 1, 2, 3}
    assert r.mean() == pytest.approx(1 / 3, abs=0.02) and r.std() == pytest.approx(math.sqrt(2 / 27), rel=0.05)


def test_bootstrap_resamples_an_episode_seed_for_every_task_at_once():
    """The tasks share their episode seeds: with the same outcome on both tasks of each seed, the
    overall rate is the one-task rate and its replicates spread as one task's,
    sqrt(p (1 - p) / E), not sqrt(2) less as if the 2 E trials were independent."""
    rng = np.random.default_rng(4)
    one = (rng.random((1, 1, 1, 300)) < 0.4).astype(float)
    both = np.concatenate([one, one], axis=2)
    p = one.mean()
    rep = ds.bootstrap_success([both], n_boot=4000, seed=1)
    assert np.array_equal(rep["task"][:, 0, 0], rep["task"][:, 0, 1])
    assert rep["overall"][:, 0].std() == pytest.approx(math.sqrt(p * (1 - p) / 300), rel=0.08)
    unpaired = ds.bootstrap_success([both, both], n_boot=2000, seed=1, paired=False)["task"]
    assert np.array_equal(unpaired[:, 1, 0], unpaired[:, 1, 1])  # within an arm also without pairing


def test_bootstrap_is_deterministic_and_paired():
    rng = np.random.default_rng(3)
    logit = rng.normal(0.0, 5.0, size=(2, 150))  # episodes differ a lot in difficulty, shared by both arms
    a, b = _arm(rng, logit + 0.3, 3, 3), _arm(rng, logit, 1, 3)
    r1 = ds.compare_arms(a, b, n_boot=2000, seed=5)
    r2 = ds.compare_arms(a, b, n_boot=2000, seed=5)
    assert r1 == r2
    assert ds.compare_arms(a.tolist(), b.tolist(), n_boot=2000, seed=5) == r1  # nested lists as arrays
    assert ds.compare_arms(a, b, n_boot=2000, seed=6)["ci"] != r1["ci"]
    assert r1["diff"] == pytest.approx(a.mean() - b.mean())
    assert len(r1["task"]) == 2
    # pairing: the shared episodes cancel the difficulty, so the paired replicates spread less
    paired = ds.bootstrap_success([a, b], n_boot=2000, seed=5, paired=True)["overall"]
    unpaired = ds.bootstrap_success([a, b], n_boot=2000, seed=5, paired=False)["overall"]
    assert np.std(paired[:, 0] - paired[:, 1]) < 0.7 * np.std(unpaired[:, 0] - unpaired[:, 1])
    # an arm against a copy of itself: its seeds are resampled independently, so the replicates
    # scatter around 0; with a single run each, every replicate difference is exactly 0 and p = 1
    same = ds.compare_arms(a, a.copy(), n_boot=500, seed=0)
    assert same["diff"] == 0.0 and same["ci"][0] < 0.0 < same["ci"][1] and same["p_value"] > 0.5
    one = ds.compare_arms(a[:1, :1], a[:1, :1].copy(), n_boot=500, seed=0)
    assert one["ci"] == [0.0, 0.0] and one["p_value"] == 1.0
    with pytest.raises(ValueError, match="same episodes"):
        ds.compare_arms(a, b[..., :100])
    with pytest.raises(ValueError, match="0/1"):
        ds.bootstrap_success([a * 0.5])


def test_bootstrap_detects_a_large_effect_and_not_a_null():
    rng = np.random.default_rng(4)
    logit = rng.normal(0.0, 1.0, size=(2, 200))
    big = ds.compare_arms(_arm(rng, logit + 1.5, 3, 3, 0.2), _arm(rng, logit - 1.0, 3, 3, 0.2), n_boot=2000, seed=0)
    assert big["diff"] > 0.4 and big["ci"][0] > 0.3
    assert big["p_value"] == pytest.approx(2 / 2001)  # no replicate at or below 0: the smallest p
    assert big["mcnemar"]["p_value"] < 1e-6
    null = ds.compare_arms(_arm(rng, logit, 3, 3), _arm(rng, logit, 3, 3), n_boot=2000, seed=0)
    assert null["ci"][0] < 0.0 < null["ci"][1] and null["p_value"] > 0.2


def test_bootstrap_interval_covers_the_true_difference():
    # 40 synthetic studies, 3 units x 3 policy seeds, 2 tasks x 100 episodes, per-episode success
    # probabilities known: the true difference is their mean difference
    rng = np.random.default_rng(11)
    covered = 0
    for i in range(40):
        pa = rng.uniform(0.2, 0.8, size=(2, 100))
        pb = np.clip(pa - 0.1, 0.0, 1.0)
        a = (rng.random((3, 3, 2, 100)) < pa).astype(float)
        b = (rng.random((3, 3, 2, 100)) < pb).astype(float)
        r = ds.compare_arms(a, b, n_boot=500, seed=i)
        covered += r["ci"][0] <= float((pa - pb).mean()) <= r["ci"][1]
    assert covered >= 36  # nominal 95 %; without seed effects the crossed bootstrap is conservative


def test_holm_and_summaries_by_hand():
    assert ds.holm([0.01, 0.04, 0.03]) == pytest.approx([0.03, 0.06, 0.06])
    assert ds.holm([0.5, 0.001]) == pytest.approx([0.5, 0.002])
    # a family of three with one comparison missing: the adjustment stays over three
    assert ds.holm([0.01, 0.04], family=3) == pytest.approx([0.03, 0.08])
    assert ds.holm([], family=3) == []
    with pytest.raises(ValueError, match="family"):
        ds.holm([0.1, 0.2], family=1)
    bits = np.zeros((2, 1, 2, 5))
    bits[0, 0, 0, :3] = 1.0  # unit 0, task 0: 3 of 5
    bits[1, 0, 1, :] = 1.0  # unit 1, task 1: 5 of 5
    s = ds.summarize_arm(bits, n_boot=200, seed=0)
    assert [t["k"] for t in s["task"]] == [3, 5] and [t["n"] for t in s["task"]] == [10, 10]
    assert s["overall"]["k"] == 8 and s["overall"]["n"] == 20 and s["overall"]["rate"] == 0.4
    assert s["task"][0]["wilson"] == pytest.approx(list(ds.wilson_interval(3, 10)))
    assert s["run_rates"] == [[0.3], [0.5]]


def test_bits_array_grid():
    runs = [{"unit": u, "policy_seed": s, "success": {"t0": [u, s, 1], "t1": [0, 0, s]}}
            for u in (1, 0) for s in (1, 0)]
    x = ds.bits_array(runs, ["t0", "t1"])
    assert x.shape == (2, 2, 2, 3)
    assert x[0, 1, 0].tolist() == [1, 1, 1] and x[1, 0, 1].tolist() == [0, 0, 0]  # unit 1 first, seeds sorted
    with pytest.raises(ValueError, match="missing"):
        ds.bits_array(runs[:3], ["t0", "t1"])
    with pytest.raises(ValueError, match="twice"):
        ds.bits_array(runs + runs[:1], ["t0", "t1"])
