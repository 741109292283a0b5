"""Figures of a calibration (matplotlib, Agg): measured vs predicted, residuals, correlation,
held-out predictions of a cross-validation."""

from __future__ import annotations

import numpy as np

from .plots import _save, plt

RESIDUAL_LABELS = {"log": "residual log(predicted / measured) [/ sigma_log]",
                   "relative": "residual (predicted - measured) / |measured| [or / sigma]",
                   "absolute": "residual (predicted - measured) / sigma [or column rms]"}


def plot_fit(result, j: int, path):
    """Column ``j``: measured (with sigma where given) and predicted before and after the fit,
    over speed and over torque."""
    m = result.measurements
    col = m.columns[j]
    pts = m.points
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), sharey=True)
    for ax, x, label in ((axes[0], "speed_rpm", "gear 1 speed (r/min)"), (axes[1], "torque_nm", "input torque (N m)")):
        xs = pts[x].to_numpy()
        sig = m.sigma[:, j]
        ok = np.isfinite(m.values[:, j])
        ax.errorbar(xs[ok], m.values[ok, j], yerr=np.where(np.isfinite(sig[ok]), sig[ok], 0.0), fmt="o", color="k",
                    ms=6, mfc="none", label="measured", zorder=3)
        ax.plot(xs, result.predicted_before[:, j], "x", color="tab:red", ms=7, label="predicted, initial config")
        ax.plot(xs, result.predicted_after[:, j], "+", color="tab:blue", ms=10, mew=2, label="predicted, calibrated")
        ax.set_xlabel(label)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel(col)
    axes[0].legend(fontsize=8)
    fig.suptitle(f"{col}: measured vs predicted")
    return _save(fig, path)


def plot_residuals(result, path):
    """Weighted residual of every point and column, before and after the fit."""
    m = result.measurements
    labels = [f"{r.speed_rpm:.0f} r/min\n{r.torque_nm:.0f} N m" for r in m.points.itertuples()]
    n, k = result.residuals_after.shape
    fig, ax = plt.subplots(figsize=(max(8, 0.7 * n + 2), 4.5))
    width = 0.8 / max(k, 1)
    for j, c in enumerate(m.columns):
        x = np.arange(n) + (j - (k - 1) / 2) * width
        ax.bar(x, result.residuals_before[:, j], width, color="tab:red", alpha=0.25,
               label="initial" if j == 0 else None)
        ax.bar(x, result.residuals_after[:, j], width, label=f"{c}, calibrated")
    ax.axhline(0, color="k", lw=0.8)
    ax.set_xticks(np.arange(n))
    ax.set_xticklabels(labels, fontsize=7)
    ax.set_ylabel(RESIDUAL_LABELS[result.residual])
    lim = np.nanmax(np.abs(result.residuals_after)) if np.isfinite(result.residuals_after).any() else 1.0
    ax.set_ylim(-3 * lim - 1e-12, 3 * lim + 1e-12)
    ax.legend(fontsize=7, ncol=2)
    ax.set_title("Residual per point (initial config in the background, clipped)")
    return _save(fig, path)


def plot_correlation(result, path):
    names = [p.name for p in result.params]
    c = np.asarray(result.correlation, dtype=float)
    fig, ax = plt.subplots(figsize=(1.6 * len(names) + 3, 1.3 * len(names) + 2))
    im = ax.imshow(np.nan_to_num(c), vmin=-1, vmax=1, cmap="RdBu_r")
    for a in range(len(names)):
        for b in range(len(names)):
            ax.text(b, a, "n/a" if not np.isfinite(c[a, b]) else f"{c[a, b]:.2f}", ha="center", va="center", fontsize=9)
    ax.set_xticks(range(len(names)))
    ax.set_xticklabels(names, rotation=30, ha="right", fontsize=8)
    ax.set_yticks(range(len(names)))
    ax.set_yticklabels(names, fontsize=8)
    fig.colorbar(im, ax=ax, shrink=0.8)
    ax.set_title("Parameter correlation (scaled coordinates)")
    return _save(fig, path)


def plot_validation(result, path):
    """Held-out prediction against measured value, every column (ratio to measured, log
    axis): the fit's own prediction and that of the fold's fit that did not see the point."""
    m, v = result.measurements, result.validation
    fig, ax = plt.subplots(figsize=(9, 4.5))
    n = len(m)
    for j, c in enumerate(m.columns):
        ok = np.isfinite(m.values[:, j])
        x = np.arange(n)[ok] + (j - (len(m.columns) - 1) / 2) * 0.8 / max(len(m.columns), 1)
        ax.plot(x, v.predicted[ok, j] / m.values[ok, j], "o", ms=6, label=f"{c}, held out")
        ax.plot(x, result.predicted_after[ok, j] / m.values[ok, j], "+", color="k", ms=6)
    ax.axhline(1.0, color="k", lw=0.8)
    ax.set_yscale("log")
    ax.set_xticks(np.arange(n))
    ax.set_xticklabels([f"{r.speed_rpm:.0f} r/min\n{r.torque_nm:.0f} N m\nfold {f + 1}"
                        for r, f in zip(m.points.itertuples(), v.fold)], fontsize=7)
    ax.set_ylabel("predicted / measured")
    ax.legend(fontsize=7, ncol=2, title="+: the full fit", title_fontsize=7)
    ax.set_title("Cross-validation: each point predicted by a fit that did not use it")
    return _save(fig, path)
