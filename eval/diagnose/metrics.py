"""Pure-numpy metrics of ``goinav diagnose`` (paper A.2.9, A.7): effective rank, mean feature std,
centered linear CKA, ridge probes (Pearson r, R^2; grouped k-fold and held-out-layout splits) and the
CEM ranking metrics of Table 24. No torch, no simulator: golden tests check each against hand cases.

Conventions: a latent is an (n, d) array of n observations; a metric that cannot be computed
(too few samples, zero variance) returns ``None`` and its caller says why.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

RIDGE_ALPHA = 1.0
"""Ridge regularisation of every probe (A.2.9: "regularization coefficient 1.0")."""
FOLDS = 5
"""Table 4's cross validation: five folds grouped by layout (A.2.9)."""


@dataclass(frozen=True)
class Missing:
    """A metric that could not be computed, and why (a plain sentence); the report writes it as
    ``null`` with a sibling ``<name>_reason``."""

    reason: str


RANKING_KEYS = ("spearman", "spearman_se", "elite_remaining", "elite_regret", "overlap", "goal_rate")
"""The metrics :func:`ranking_metrics` returns for one target (Table 24)."""


def _as2d(z) -> np.ndarray:
    z = np.asarray(z, dtype=np.float64)
    return z.reshape(len(z), -1)


def effective_rank(z) -> float | None:
    """erank(Z) = exp(-sum_j p_j log p_j), p_j = lambda_j / sum_k lambda_k over the covariance
    eigenvalues of Z (n, d) (A.2.9). 0.0 for a constant latent (no variance at all); None for n < 2."""
    z = _as2d(z)
    if len(z) < 2:
        return None
    zc = z - z.mean(0)
    # the covariance eigenvalues are the squared singular values of the centred data over n - 1
    s = np.linalg.svd(zc, compute_uv=False)
    lam = s * s / (len(z) - 1)
    total = lam.sum()
    if not total > 1e-30 * max(1.0, float(np.abs(z).max()) ** 2):
        return 0.0
    p = lam[lam > 0] / total
    return float(np.exp(-(p * np.log(p)).sum()))


def feature_std(z) -> float | None:
    """Mean over the feature dimensions of each dimension's standard deviation (A.2.9, Table 15)."""
    z = _as2d(z)
    if len(z) < 2:
        return None
    return float(z.std(0).mean())


def linear_cka(x, y) -> float | None:
    """Centered linear CKA = ||Y_c^T X_c||_F^2 / (||X_c^T X_c||_F ||Y_c^T Y_c||_F) of two
    representations of the same n samples (Kornblith et al. 2019; A.2.9). None if either is constant."""
    x, y = _as2d(x), _as2d(y)
    if len(x) != len(y):
        raise ValueError(f"CKA needs the same samples: {len(x)} vs {len(y)} rows")
    if len(x) < 2:
        return None
    x, y = x - x.mean(0), y - y.mean(0)
    # Gram form (n x n) when n is smaller than the widths: the same value, cheaper
    if len(x) < max(x.shape[1], y.shape[1]):
        kx, ky = x @ x.T, y @ y.T
        num, dx, dy = (kx * ky).sum(), np.sqrt((kx * kx).sum()), np.sqrt((ky * ky).sum())
    else:
        num = np.square(y.T @ x).sum()
        dx, dy = np.linalg.norm(x.T @ x), np.linalg.norm(y.T @ y)
    if dx <= 1e-300 or dy <= 1e-300:
        return None
    return float(num / (dx * dy))


def mse(a, b) -> float:
    """Mean squared difference over samples and feature dimensions (A.2.9)."""
    return float(np.mean(np.square(_as2d(a) - _as2d(b))))


def ridge_fit(x, y, alpha: float = RIDGE_ALPHA) -> tuple[np.ndarray, np.ndarray]:
    """Ridge regression with an unpenalised intercept: (w (d, k), b (k,)) minimising
    ||y - x w - b||^2 + alpha ||w||^2; the dual form when there are fewer samples than features."""
    x = _as2d(x)
    y = np.asarray(y, dtype=np.float64).reshape(len(x), -1)
    mx, my = x.mean(0), y.mean(0)
    xc, yc = x - mx, y - my
    n, d = xc.shape
    if n < d:
        w = xc.T @ np.linalg.solve(xc @ xc.T + alpha * np.eye(n), yc)
    else:
        w = np.linalg.solve(xc.T @ xc + alpha * np.eye(d), xc.T @ yc)
    return w, my - mx @ w


def pearson_r(pred, target) -> float | None:
    """Pearson correlation of two vectors; None when either is constant."""
    p = np.asarray(pred, dtype=np.float64).ravel()
    t = np.asarray(target, dtype=np.float64).ravel()
    p, t = p - p.mean(), t - t.mean()
    den = np.sqrt((p * p).sum() * (t * t).sum())
    if len(p) < 2 or den <= 1e-300:
        return None
    return float((p * t).sum() / den)


def r_squared(pred, target) -> float | None:
    """Coefficient of determination 1 - SS_res / SS_tot (may be negative out of sample)."""
    p = np.asarray(pred, dtype=np.float64).ravel()
    t = np.asarray(target, dtype=np.float64).ravel()
    ss_tot = np.square(t - t.mean()).sum()
    if len(t) < 2 or ss_tot <= 1e-300:
        return None
    return float(1.0 - np.square(t - p).sum() / ss_tot)


def group_folds(groups, k: int = FOLDS) -> list[np.ndarray]:
    """Fold index of each sample: the sorted distinct groups (layouts) dealt round-robin into
    ``min(k, groups)`` folds, so no layout is in two folds. Empty list for fewer than 2 groups."""
    groups = np.asarray(groups)
    uniq = np.unique(groups)
    if len(uniq) < 2:
        return []
    k = min(k, len(uniq))
    fold_of = {g: i % k for i, g in enumerate(uniq)}
    fold = np.array([fold_of[g] for g in groups])
    return [np.flatnonzero(fold == f) for f in range(k)]


def cv_probe(x, y, groups, k: int = FOLDS, alpha: float = RIDGE_ALPHA) -> dict:
    """Ridge probe with k-fold cross validation grouped by ``groups``: every sample predicted by a
    probe that never saw its group; {"r", "r2", "n"} over the pooled out-of-fold predictions."""
    x = _as2d(x)
    y = np.asarray(y, dtype=np.float64).ravel()
    folds = group_folds(groups, k)
    if not folds:
        return {"r": None, "r2": None, "n": len(y), "reason": "fewer than 2 layouts to cross-validate over"}
    pred = np.empty_like(y)
    for test in folds:
        train = np.setdiff1d(np.arange(len(y)), test)
        w, b = ridge_fit(x[train], y[train], alpha)
        pred[test] = (x[test] @ w + b).ravel()
    return _scores(pred, y)


def holdout_probe(x, y, groups, train_share: float = 2 / 3, alpha: float = RIDGE_ALPHA) -> dict:
    """Ridge probe fitted on the first ``train_share`` of the sorted distinct groups (layouts) and
    tested on the others (Table 22: 20 layouts in, 10 out); {"r", "r2", "n"} on the test samples."""
    x = _as2d(x)
    y = np.asarray(y, dtype=np.float64).ravel()
    groups = np.asarray(groups)
    uniq = np.unique(groups)
    if len(uniq) < 2:
        return {"r": None, "r2": None, "n": len(y), "reason": "fewer than 2 layouts to hold out"}
    n_train = min(max(1, int(round(train_share * len(uniq)))), len(uniq) - 1)
    train = np.isin(groups, uniq[:n_train])
    w, b = ridge_fit(x[train], y[train], alpha)
    return _scores((x[~train] @ w + b).ravel(), y[~train])


def _scores(pred: np.ndarray, y: np.ndarray) -> dict:
    out = {"r": pearson_r(pred, y), "r2": r_squared(pred, y), "n": int(len(y))}
    if out["r"] is None or out["r2"] is None:
        out["reason"] = "the target or the prediction is constant over the test samples"
    return out


# ------------------------------------------------------------------------------ CEM ranking (A.7)


def rankdata(a) -> np.ndarray:
    """Ranks 1..n with ties given their average rank (as scipy.stats.rankdata)."""
    a = np.asarray(a, dtype=np.float64).ravel()
    order = np.argsort(a, kind="stable")
    ranks = np.empty(len(a))
    sa = a[order]
    i = 0
    while i < len(a):
        j = i
        while j + 1 < len(a) and sa[j + 1] == sa[i]:
            j += 1
        ranks[order[i : j + 1]] = (i + j) / 2.0 + 1.0
        i = j + 1
    return ranks


def spearman(a, b) -> float | None:
    """Spearman rank correlation (Pearson on average ranks); None when either side is constant."""
    return pearson_r(rankdata(a), rankdata(b))


def elites(costs, k: int) -> np.ndarray:
    """Indices of the ``k`` cheapest candidates by a stable sort (``eval.cem._refit``'s rule)."""
    return np.argsort(np.asarray(costs, dtype=np.float64), kind="stable")[:k]


def ranking_metrics(target_costs, oracle_dist, reached, k: int) -> dict:
    """Table 24 for S start states of N candidates each: ``target_costs`` (S, N) the objective's
    costs, ``oracle_dist`` (S, N) the physical remaining geodesic distance after executing each
    candidate, ``reached`` (S, N) whether it reached the goal, ``k`` elites. Per start, then averaged:

    - ``spearman``: rank correlation of the costs with the oracle distances (``spearman_se``: its
      standard error over the starts; starts where either side is constant are skipped);
    - ``elite_remaining``: mean oracle distance of the objective's k elites (metres);
    - ``elite_regret``: that minus the mean oracle distance of the oracle's own k best (metres, >= 0);
    - ``overlap``: |objective elites ∩ oracle elites| / k (chance: k / N);
    - ``goal_rate``: share of the objective's elites that reach the goal.
    """
    c = np.asarray(target_costs, dtype=np.float64)
    d = np.asarray(oracle_dist, dtype=np.float64)
    g = np.asarray(reached, dtype=bool)
    if c.ndim != 2 or c.shape != d.shape or c.shape != g.shape:
        raise ValueError(
            f"costs, distances and reached must be (S, N) alike: {c.shape}, {d.shape}, {g.shape}"
        )
    rho, rem, regret, overlap, goal = [], [], [], [], []
    for cs, ds, gs in zip(c, d, g, strict=True):
        r = spearman(cs, ds)
        if r is not None:
            rho.append(r)
        e, o = elites(cs, k), elites(ds, k)
        rem.append(ds[e].mean())
        regret.append(ds[e].mean() - ds[o].mean())
        overlap.append(len(np.intersect1d(e, o)) / k)
        goal.append(gs[e].mean())
    out = {
        "spearman": float(np.mean(rho)) if rho else None,
        "spearman_se": float(np.std(rho, ddof=1) / np.sqrt(len(rho))) if len(rho) > 1 else None,
        "elite_remaining": float(np.mean(rem)),
        "elite_regret": float(np.mean(regret)),
        "overlap": float(np.mean(overlap)),
        "chance_overlap": k / c.shape[1],
        "goal_rate": float(np.mean(goal)),
        "starts": int(c.shape[0]),
    }
    if out["spearman"] is None:
        out["reason"] = "every start had constant costs or constant oracle distances"
    return out


def better_than_chance(spearman_mean: float | None, spearman_se: float | None) -> bool:
    """Whether a mean Spearman is clearly above 0: more than two standard errors over the starts
    (more than 0 with a single start)."""
    if spearman_mean is None:
        return False
    return spearman_mean > (2.0 * spearman_se if spearman_se is not None else 0.0)
