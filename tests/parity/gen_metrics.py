"""Reference values for include/fcm/eval/metrics.hpp, checked by tests/eval_metrics_test.cpp ([eval][metrics]).

The metrics are written out here with NumPy and SciPy the way the field's evaluation code computes them
(GuyTevet/motion-diffusion-model data_loaders/humanml/utils/metrics.py and eval/eval_humanml.py): the distance
matrix through |a|^2 + |b|^2 - 2 a.b, R-precision through np.argsort of each batch's distance rows, whole batches
of 32 only (the loaders' drop_last=True), FID through scipy.linalg.sqrtm of sigma1 @ sigma2 with the original's
eps retry, np.cov(rowvar=False), diversity and MModality on given index lists, np.std (ddof=0) for the interval.
Independent of the C++ route on purpose: FID there takes eigenvalues of sqrt(S1) S2 sqrt(S1) instead of sqrtm.

    /usr/bin/python3 tests/parity/gen_metrics.py

Cases:
  metrics_small   text/motion [100, 16] (3 whole batches, 4 rows dropped), real [120, 16], MModality set
                  [6 captions, 12 repeats, 16], explicit index lists, a list of replication values
  metrics_d512    [640, 512] embeddings (20 batches) and real [704, 512], not stored: both sides build them from a
                  counter-based splitmix64 stream (integer arithmetic, identical in C++) mixed by a random matrix
"""
import numpy as np
from scipy import linalg

from fixture_io import save_case

BATCH = 32


def distance_matrix(a, b):
    sq = -2.0 * a @ b.T + np.sum(a * a, axis=1)[:, None] + np.sum(b * b, axis=1)[None, :]
    return np.sqrt(np.maximum(sq, 0.0))


def r_precision(text, motion, batch=BATCH, top_k=3):
    """Counts of texts whose own motion is within the k nearest of its batch (k = 1..top_k), and MM-Dist."""
    whole = (len(text) // batch) * batch
    counts = np.zeros(top_k, dtype=np.int64)
    trace = 0.0
    gaps = []
    for start in range(0, whole, batch):
        d = distance_matrix(text[start:start + batch], motion[start:start + batch])
        trace += np.trace(d)
        order = np.argsort(d, axis=1)
        hit = np.zeros(batch, dtype=bool)
        for k in range(top_k):
            hit = hit | (order[:, k] == np.arange(batch))
            counts[k] += hit.sum()
        # how far each own distance is from its nearest competitor: a near tie would make the counts fragile
        others = d + np.diag(np.full(batch, np.inf))
        gaps.append(np.min(np.abs(others - np.diag(d)[:, None]), axis=1) / np.diag(d))
    return counts, counts / whole, trace / whole, whole, float(np.min(np.concatenate(gaps)))


def statistics(x):
    return np.mean(x, axis=0), np.cov(x, rowvar=False)


def frechet(mu1, s1, mu2, s2, eps=1e-6):
    root, _ = linalg.sqrtm(s1 @ s2, disp=False)
    if not np.isfinite(root).all():
        offset = np.eye(len(s1)) * eps
        root = linalg.sqrtm((s1 + offset) @ (s2 + offset))
    if np.iscomplexobj(root):
        assert np.allclose(np.diagonal(root).imag, 0, atol=1e-3)
        root = root.real
    diff = mu1 - mu2
    return float(diff @ diff + np.trace(s1) + np.trace(s2) - 2.0 * np.trace(root))


def pair_distance(x, first, second):
    return float(np.linalg.norm(x[first] - x[second], axis=1).mean())


def mmodality(per_caption, first, second):
    """per_caption [captions, repeats, d]; one pair of lists for every caption."""
    return float(np.linalg.norm(per_caption[:, first] - per_caption[:, second], axis=2).mean())


def mean_ci(values):
    values = np.asarray(values)
    return float(np.mean(values)), float(1.96 * np.std(values) / np.sqrt(len(values)))


MASK = (1 << 64) - 1


def splitmix_uniform(seed, rows, cols):
    """U[0, 1) from splitmix64 of the counter seed + (i + 1) * golden, i the row-major index; 53 bits."""
    i = np.arange(rows * cols, dtype=np.uint64)
    with np.errstate(over="ignore"):
        z = np.uint64(seed) + (i + np.uint64(1)) * np.uint64(0x9E3779B97F4A7C15)
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        z = z ^ (z >> np.uint64(31))
    return ((z >> np.uint64(11)).astype(np.float64) * (1.0 / 9007199254740992.0)).reshape(rows, cols)


def d512_embeddings():
    """The construction tests/eval_metrics_test.cpp repeats: correlated columns through a mixing matrix."""
    n, n_real, d = 640, 704, 512
    w = (splitmix_uniform(1, d, d) - 0.5) / np.sqrt(d)
    text = (splitmix_uniform(2, n, d) - 0.5) @ w
    motion = text + 4.0 * ((splitmix_uniform(3, n, d) - 0.5) @ w)
    real = 1.1 * ((splitmix_uniform(4, n_real, d) - 0.5) @ w) + 0.01
    return text, motion, real


def small_case():
    rng = np.random.default_rng(20220612)
    n, d = 100, 16
    scale = np.linspace(0.5, 2.0, d)
    text = rng.standard_normal((n, d)) * scale
    motion = text + 0.8 * rng.standard_normal((n, d)) * scale
    real = rng.standard_normal((120, d)) @ (np.eye(d) + 0.3 * rng.standard_normal((d, d))) + 0.2
    counts, top, mm_dist, whole, gap = r_precision(text, motion)
    assert whole == 96 and gap > 1e-6, gap
    assert 0.2 < top[0] < 0.9, top
    mu_m, s_m = statistics(motion[:whole])
    mu_r, s_r = statistics(real)
    div_first = rng.choice(whole, 50, replace=False)
    div_second = rng.choice(whole, 50, replace=False)
    mm = rng.standard_normal((6, 12, d))
    mm_first = rng.choice(12, 5, replace=False)
    mm_second = rng.choice(12, 5, replace=False)
    reps = 10.0 + rng.standard_normal(20)
    rep_mean, rep_ci = mean_ci(reps)
    save_case("metrics_small", {
        "text": text, "motion": motion, "real": real,
        "dist": distance_matrix(text[:40], motion[:24]),
        "r_counts": counts, "r_top": top, "mm_dist": np.array([mm_dist]),
        "mu_motion": mu_m, "sigma_motion": s_m, "mu_real": mu_r, "sigma_real": s_r,
        "fid": np.array([frechet(mu_r, s_r, mu_m, s_m)]),
        "div_first": div_first, "div_second": div_second, "diversity": np.array([pair_distance(motion[:whole], div_first, div_second)]),
        "mm": mm.reshape(6 * 12, d), "mm_first": mm_first, "mm_second": mm_second,
        "mmodality": np.array([mmodality(mm, mm_first, mm_second)]),
        "reps": reps, "rep_mean": np.array([rep_mean]), "rep_ci": np.array([rep_ci]),
    }, {"batch": BATCH, "top_k": 3, "whole_rows": whole, "mm_captions": 6, "mm_repeats": 12, "min_rank_gap": gap})


def d512_case():
    text, motion, real = d512_embeddings()
    counts, top, mm_dist, whole, gap = r_precision(text, motion)
    assert whole == 640 and gap > 1e-6, gap
    assert 0.1 < top[0] < 0.95, top
    mu_m, s_m = statistics(motion)
    mu_r, s_r = statistics(real)
    rng = np.random.default_rng(512)
    first = rng.choice(whole, 300, replace=False)
    second = rng.choice(whole, 300, replace=False)
    save_case("metrics_d512", {
        "r_counts": counts, "r_top": top, "mm_dist": np.array([mm_dist]),
        "fid": np.array([frechet(mu_r, s_r, mu_m, s_m)]),
        "trace_sigma_real": np.array([np.trace(s_r)]), "trace_sigma_motion": np.array([np.trace(s_m)]),
        "div_first": first, "div_second": second, "diversity": np.array([pair_distance(motion, first, second)]),
        "corner": motion[:3, :5], "dist_corner": distance_matrix(text[:4], motion[:4]),
    }, {"batch": BATCH, "top_k": 3, "rows": 640, "real_rows": 704, "d": 512, "min_rank_gap": gap})


if __name__ == "__main__":
    small_case()
    d512_case()
