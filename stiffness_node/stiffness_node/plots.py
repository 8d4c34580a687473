"""Figures of a stiffness analysis (matplotlib Figure API on Agg canvases; no pyplot state).

Each ``*_figure`` function returns a :class:`matplotlib.figure.Figure`;
:func:`analysis_figures` makes all of them for one analysis and :func:`save_figure` writes one
in several formats.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.ticker import NullLocator
from numpy.typing import NDArray

from .bag_io import Trial
from .fit import (
    ImpedanceFit,
    StiffnessEllipse,
    ground_truth_matrices,
    lowpass_force,
    predict_force,
    stiffness_ellipse,
)
from .spectral import ImpedanceEstimate

AXES = "xyz"
STYLE = {"font.size": 10, "axes.titlesize": 10, "axes.labelsize": 10, "legend.fontsize": 8}
MEASURED = "#1f77b4"
MODEL = "#d62728"
TRUTH = "#2ca02c"


def _figure(width_in: float, height_in: float, layout: str | None = "constrained") -> Figure:
    # a layout engine makes grids of log axes slow to save: those are laid out by hand
    fig = Figure(figsize=(width_in, height_in), dpi=120, layout=layout)
    FigureCanvasAgg(fig)
    return fig


def save_figure(
    fig: Figure, stem: str | Path, formats: Sequence[str] = ("png", "svg")
) -> list[Path]:
    """Write ``stem.<format>`` for each format and return the paths."""
    paths = []
    for fmt in formats:
        path = Path(f"{stem}.{fmt}")
        fig.savefig(path, format=fmt, dpi=150 if fmt == "png" else None)
        paths.append(path)
    return paths


def _apply_style(fig: Figure) -> None:
    for ax in fig.axes:
        for item in [ax.xaxis.label, ax.yaxis.label, ax.title]:
            item.set_fontsize(STYLE["axes.labelsize"])
        ax.tick_params(labelsize=8)


def impedance_figure(
    estimate: ImpedanceEstimate,
    fit: ImpedanceFit | None = None,
    *,
    truth: dict[str, NDArray[np.float64]] | None = None,
    kind: str = "magnitude",
    f_max_hz: float | None = None,
) -> Figure:
    """Return the 3x3 grid of |Z_ij(f)| or of its phase [deg] (``kind``).

    The estimate (magnitude: with its 2-sigma random-error band), the fit and the truth (K, B, I
    by name) when given, up to ``f_max_hz`` (default: a little above the fit band).
    """
    if kind not in ("magnitude", "phase"):
        raise ValueError(f"{kind=} must be 'magnitude' or 'phase'")
    # past the perturbation band there is no input power and Z_hat is noise: show a little beyond
    f_max_hz = f_max_hz or (fit.band_hz[1] * 1.2 if fit else estimate.f_hz[-1])
    shown = estimate.f_hz <= f_max_hz
    f = estimate.f_hz[shown]
    z = estimate.impedance[shown]
    sigma = estimate.impedance_std[shown]
    in_band = (
        (f >= fit.band_hz[0]) & (f <= fit.band_hz[1]) if fit is not None else np.ones(f.size, bool)
    )
    fig = _figure(10.0, 8.0, layout=None)
    fig.subplots_adjust(left=0.08, right=0.98, bottom=0.07, top=0.89, wspace=0.28, hspace=0.32)
    axes = fig.subplots(3, 3, sharex=True)
    model = fit.impedance(f) if fit is not None else None
    # (label, Z (nf, 3, 3), line style) of each curve, drawn in this order
    curves: list[tuple[str, NDArray[np.complex128], dict[str, object]]] = [
        ("estimate (Welch)", z, {"ls": "none", "marker": ".", "ms": 3, "color": MEASURED})
    ]
    if model is not None:
        curves.append(("I-B-K fit", model, {"ls": "-", "color": MODEL, "lw": 1.5}))
    if truth is not None:
        w = 2 * np.pi * f[:, None, None]
        truth_z = truth["stiffness"] - w**2 * truth["inertia"] + 1j * w * truth["viscosity"]
        curves.append(("ground truth", truth_z, {"ls": "--", "color": TRUTH, "lw": 1.0}))
    for i in range(3):
        for j in range(3):
            ax = axes[i, j]
            if kind == "magnitude":
                mag = np.abs(z[:, i, j])
                # a log axis cannot show mag - 2 sigma <= 0: the band's lower edge stops at mag / 5
                ax.fill_between(
                    f,
                    np.maximum(mag - 2 * sigma[:, i, j], mag / 5),
                    mag + 2 * sigma[:, i, j],
                    color=MEASURED,
                    alpha=0.2,
                    lw=0,
                    label="estimate ± 2σ",
                )
                for label, values, style in curves:
                    ax.loglog(f, np.abs(values[:, i, j]), label=label, **style)
                shown_values = np.concatenate(
                    [mag[in_band]] + ([np.abs(model[:, i, j])] if model is not None else [])
                )
                ax.set_ylim(np.min(shown_values) / 3, np.max(shown_values) * 3)
            else:
                for label, values, style in curves:
                    ax.semilogx(f, np.degrees(np.angle(values[:, i, j])), label=label, **style)
                ax.set_ylim(-185, 185)
                ax.set_yticks([-180, -90, 0, 90, 180])
            if fit is not None:
                ax.axvspan(f[0], fit.band_hz[0], color="0.9", lw=0)
                ax.axvspan(fit.band_hz[1], f[-1], color="0.9", lw=0)
            # a fixed title position and no y minor ticks: automatic ones dominate the draw time
            ax.set_title(
                f"$Z_{{{AXES[i]}{AXES[j]}}}$: force {AXES[i]}, displacement {AXES[j]}",
                y=1.0,
                pad=4,
            )
            ax.yaxis.set_minor_locator(NullLocator())
            ax.set_xlim(f[0], f[-1])
            ax.grid(True, which="major", lw=0.3, alpha=0.5)
            if i == 2:
                ax.set_xlabel("frequency [Hz]")
            if j == 0:
                ax.set_ylabel("|Z| [N/m]" if kind == "magnitude" else "phase [deg]")
    handles, labels = axes[0, 0].get_legend_handles_labels()
    fig.legend(
        handles,
        labels,
        loc="center",
        bbox_to_anchor=(0.5, 0.945),
        ncol=len(labels),
        frameon=False,
        fontsize=9,
    )
    what = "magnitude" if kind == "magnitude" else "phase"
    fig.suptitle(f"Endpoint impedance {what}, -F = Z X (grey: outside the fit band)", y=0.995)
    _apply_style(fig)
    return fig


def coherence_figure(
    estimate: ImpedanceEstimate, fit: ImpedanceFit | None = None, f_max_hz: float | None = None
) -> Figure:
    """Return the multiple coherence of each force axis with the displacement."""
    f_max_hz = f_max_hz or (fit.band_hz[1] * 1.5 if fit else estimate.f_hz[-1])
    shown = estimate.f_hz <= f_max_hz
    fig = _figure(6.5, 3.5)
    ax = fig.subplots()
    for j, color in enumerate(("#1f77b4", "#ff7f0e", "#2ca02c")):
        ax.semilogx(
            estimate.f_hz[shown],
            estimate.coherence[shown, j],
            "-",
            color=color,
            label=f"force {AXES[j]}",
        )
    if fit is not None:
        ax.axvspan(*fit.band_hz, color="0.92", lw=0, label="fit band")
    ax.set_ylim(0, 1.02)
    ax.set_xlabel("frequency [Hz]")
    ax.set_ylabel("multiple coherence $\\gamma^2$ [-]")
    ax.set_title("Multiple coherence of force with displacement")
    ax.grid(True, which="both", lw=0.3, alpha=0.5)
    ax.legend(loc="lower center", ncol=4)
    _apply_style(fig)
    return fig


def time_series_figure(
    trial: Trial,
    fit: ImpedanceFit | None = None,
    *,
    start_s: float | None = None,
    duration_s: float = 2.0,
) -> Figure:
    """Return an excerpt of displacement [mm] and force [N] per axis, and the fit's force.

    ``duration_s`` from ``start_s`` (default: centred in the trial).
    """
    fs = trial.sample_rate_hz
    n = trial.t_s.size
    length = min(int(duration_s * fs), n)
    start = int((start_s if start_s is not None else 0.5 * (trial.t_s[-1] - duration_s)) * fs)
    window = slice(max(0, min(start, n - length)), max(0, min(start, n - length)) + length)
    t = trial.t_s[window]
    fig = _figure(10.0, 6.5, layout=None)
    fig.subplots_adjust(left=0.08, right=0.98, bottom=0.08, top=0.86, wspace=0.22, hspace=0.15)
    axes = fig.subplots(3, 2, sharex=True)
    force = trial.force_n - trial.force_n.mean(axis=0)
    predicted = None
    if fit is not None:
        lowpass = fit.band_hz[1]
        predicted = predict_force(fit, trial.displacement_m, fs, lowpass_hz=lowpass)[window]
        filtered = lowpass_force(trial.force_n, fs, lowpass_hz=lowpass)[window]
    for i in range(3):
        ax_x, ax_f = axes[i]
        ax_x.plot(
            t, 1e3 * trial.displacement_m[window, i], color=MEASURED, lw=0.8, label="measured"
        )
        if trial.reference_m is not None:
            ax_x.plot(
                t,
                1e3 * trial.reference_m[window, i],
                color="0.5",
                lw=0.6,
                ls="--",
                label="commanded offset",
            )
        ax_x.set_ylabel(f"$x_{AXES[i]}$ [mm]")
        ax_f.plot(t, force[window, i], color="0.6", lw=0.6, label="measured")
        if predicted is not None:
            ax_f.plot(t, filtered[:, i], color=MEASURED, lw=0.8, label=f"< {lowpass:g} Hz")
            ax_f.plot(t, predicted[:, i], color=MODEL, lw=0.8, ls="--", label="fit prediction")
        ax_f.set_ylabel(f"$F_{AXES[i]}$ [N]")
        for ax in (ax_x, ax_f):
            ax.grid(True, lw=0.3, alpha=0.5)
    axes[0, 0].set_title("Endpoint displacement (from rest)", loc="left")
    axes[0, 1].set_title("Force of the hand on the robot (mean removed)", loc="left")
    axes[0, 0].legend(loc="lower left", bbox_to_anchor=(0.0, 1.12), ncol=2, frameon=False)
    axes[0, 1].legend(loc="lower left", bbox_to_anchor=(0.0, 1.12), ncol=3, frameon=False)
    for ax in axes[2]:
        ax.set_xlabel("time [s]")
    _apply_style(fig)
    return fig


def ellipse_figure(ellipse: StiffnessEllipse, truth: StiffnessEllipse | None = None) -> Figure:
    """Return the stiffness ellipse in the xy plane and the 3-D ellipsoid's principal axes."""
    fig = _figure(10.0, 4.6)
    ax = fig.add_subplot(1, 2, 1)
    outline = ellipse.planar_outline()
    ax.plot(outline[:, 0], outline[:, 1], color=MODEL, lw=1.8, label="estimate")
    for value, axis in zip(ellipse.planar_principal_n_per_m, ellipse.planar_axes.T, strict=True):
        ax.plot(
            [-value * axis[0], value * axis[0]],
            [-value * axis[1], value * axis[1]],
            color=MODEL,
            lw=0.8,
            ls=":",
        )
    if truth is not None:
        outline_t = truth.planar_outline()
        ax.plot(
            outline_t[:, 0], outline_t[:, 1], color=TRUTH, lw=1.2, ls="--", label="ground truth"
        )
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("force x per unit displacement [N/m]")
    ax.set_ylabel("force y per unit displacement [N/m]")
    k1, k2 = ellipse.planar_principal_n_per_m
    ax.set_title(
        f"xy stiffness ellipse: {k1:.0f} / {k2:.0f} N/m, "
        f"major axis {np.degrees(ellipse.orientation_rad):.0f}° from x"
    )
    ax.grid(True, lw=0.3, alpha=0.5)
    ax.legend(loc="upper right")

    ax3 = fig.add_subplot(1, 2, 2, projection="3d")
    u, v = np.meshgrid(np.linspace(0, 2 * np.pi, 36), np.linspace(0, np.pi, 18))
    sphere = np.stack([np.cos(u) * np.sin(v), np.sin(u) * np.sin(v), np.cos(v)])
    k_sym = ellipse.axes @ np.diag(ellipse.principal_n_per_m) @ ellipse.axes.T
    surface = np.einsum("ij,jab->iab", k_sym, sphere)
    ax3.plot_wireframe(*surface, color=MODEL, lw=0.3, alpha=0.6)
    principal = zip(ellipse.principal_n_per_m, ellipse.axes.T, ("k", "0.35", "0.6"), strict=True)
    for value, axis, color in principal:
        ax3.plot(
            *np.outer([-value, value], axis).T,
            color=color,
            lw=2,
            label=f"{value:.0f} N/m along ({axis[0]:.2f}, {axis[1]:.2f}, {axis[2]:.2f})",
        )
    limit = float(np.max(np.abs(ellipse.principal_n_per_m)))
    for setter in (ax3.set_xlim, ax3.set_ylim, ax3.set_zlim):
        setter(-limit, limit)
    ax3.set_box_aspect((1, 1, 1))
    ax3.set_xlabel("x [N/m]")
    ax3.set_ylabel("y [N/m]")
    ax3.set_zlabel("z [N/m]")
    ax3.set_title("3-D stiffness ellipsoid (symmetric part of K)")
    ax3.legend(loc="upper left", fontsize=7)
    _apply_style(fig)
    return fig


FIGURE_NAMES = (
    "impedance_magnitude",
    "impedance_phase",
    "coherence",
    "time_series",
    "stiffness_ellipse",
)


def analysis_figures(
    trial: Trial, estimate: ImpedanceEstimate, fit: ImpedanceFit, ellipse: StiffnessEllipse
) -> dict[str, Figure]:
    """Return the figures of an analysis by name (:data:`FIGURE_NAMES`, in that order).

    The impedance and ellipse figures show the ground truth when the trial carries one.
    """
    truth = ground_truth_matrices(trial.ground_truth)
    truth_ellipse = None if truth is None else stiffness_ellipse(truth["stiffness"])
    return {
        "impedance_magnitude": impedance_figure(estimate, fit, truth=truth, kind="magnitude"),
        "impedance_phase": impedance_figure(estimate, fit, truth=truth, kind="phase"),
        "coherence": coherence_figure(estimate, fit),
        "time_series": time_series_figure(trial, fit),
        "stiffness_ellipse": ellipse_figure(ellipse, truth_ellipse),
    }


__all__ = [
    "FIGURE_NAMES",
    "analysis_figures",
    "coherence_figure",
    "ellipse_figure",
    "impedance_figure",
    "save_figure",
    "time_series_figure",
]
