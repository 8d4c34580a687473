"""JSON and Markdown report of a stiffness analysis.

The report holds K, B, I with error bars, VAF, coherence, settings, data quality and, when the
bag carries one, the comparison with the ground truth.
"""

from __future__ import annotations

import json
from dataclasses import asdict, is_dataclass
from enum import Enum
from pathlib import Path
from typing import Any

import numpy as np

from .bag_io import Trial
from .fit import (
    MATRIX_NAMES,
    ImpedanceFit,
    StiffnessEllipse,
    VarianceAccountedFor,
    ground_truth_matrices,
    relative_frobenius_error,
    stiffness_ellipse,
)
from .spectral import ImpedanceEstimate

MATRIX_UNITS = {"stiffness": "N/m", "viscosity": "N s/m", "inertia": "kg"}
# 2-sigma: the reported error bars are +- 2 standard errors (about 95 %)
COVERAGE_SIGMAS = 2.0


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (np.floating, np.integer, np.bool_)):
        return value.item()
    if isinstance(value, Enum):
        return value.value
    if is_dataclass(value) and not isinstance(value, type):
        return _jsonable(asdict(value))
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, float) and not np.isfinite(value):
        return None
    return value


def ground_truth_comparison(fit: ImpedanceFit, truth: dict[str, Any]) -> dict[str, Any] | None:
    """Compare the fit with a ground-truth dict; None when it has no 3x3 K, B and I.

    Returns, per matrix, the relative Frobenius error and the 2-sigma coverage of the error
    bars (per element, and of the matrix as a whole), and whether the true K is positive
    definite with its principal stiffnesses.
    """
    matrices = ground_truth_matrices(truth)
    if matrices is None:
        return None
    estimates, errors = fit.matrices(), fit.standard_errors()
    out: dict[str, Any] = {}
    for name, true in matrices.items():
        delta = estimates[name] - true
        sigma = errors[name]
        out[name] = {
            "relative_frobenius_error": relative_frobenius_error(estimates[name], true),
            "elements_within_2_sigma": float(np.mean(np.abs(delta) <= COVERAGE_SIGMAS * sigma)),
            # ||delta||_F <= 2 sqrt(sum sigma^2): the matrix's error bars hold the truth
            "within_frobenius_2_sigma": bool(
                np.linalg.norm(delta) <= COVERAGE_SIGMAS * np.sqrt(np.sum(sigma**2))
            ),
        }
    truth_ellipse = stiffness_ellipse(matrices["stiffness"])
    out["truth_stiffness_positive_definite"] = truth_ellipse.positive_definite
    out["truth_principal_stiffness_n_per_m"] = truth_ellipse.principal_n_per_m
    return _jsonable(out)


def build_report(
    trial: Trial,
    estimate: ImpedanceEstimate,
    fit: ImpedanceFit,
    vaf: VarianceAccountedFor,
    ellipse: StiffnessEllipse,
    settings: dict[str, Any],
) -> dict[str, Any]:
    """Return everything of an analysis as a JSON-able dict (non-finite floats become None).

    ``settings`` are the options of the run, stored as given.
    """
    band = (estimate.f_hz >= fit.band_hz[0]) & (estimate.f_hz <= fit.band_hz[1])
    coherence_band = estimate.coherence[band]
    report: dict[str, Any] = {
        "bag": trial.path,
        "convention": "F_hand_on_robot = -(I a + B v + K x); -F(f) = Z(f) X(f), "
        "Z(s) = I s^2 + B s + K, s = j 2 pi f; rows: force axes, columns: displacement axes; "
        "base frame",
        "fit": {
            **{
                name: {"value": m, "std": fit.standard_errors()[name], "unit": MATRIX_UNITS[name]}
                for name, m in fit.matrices().items()
            },
            "band_hz": fit.band_hz,
            "n_bins": fit.n_bins,
            "symmetric": fit.symmetric,
            "weighting": fit.weighting,
            "chi2_per_dof": fit.chi2_per_dof,
            "error_bars": "standard errors by a delete-a-group jackknife over "
            f"{fit.jackknife_groups} groups of Welch segments",
            "refinement": fit.refinement,
            "notes": fit.notes,
        },
        "vaf": {
            "per_axis": vaf.per_axis,
            "total": vaf.total,
            "lowpass_hz": vaf.lowpass_hz,
            "trim_s": vaf.trim_s,
        },
        "stiffness_ellipse": {
            "principal_stiffness_n_per_m": ellipse.principal_n_per_m,
            "principal_axes_columns": ellipse.axes,
            "xy_principal_stiffness_n_per_m": ellipse.planar_principal_n_per_m,
            "xy_major_axis_deg_from_x": float(np.degrees(ellipse.orientation_rad)),
            "positive_definite": ellipse.positive_definite,
            "asymmetry": ellipse.asymmetry,
        },
        "coherence": {
            "band_mean_per_force_axis": coherence_band.mean(axis=0),
            "band_min_per_force_axis": coherence_band.min(axis=0),
            "fraction_of_band_bins_above_0.9": float(np.mean(coherence_band > 0.9)),
        },
        "spectral": {
            "estimator": estimate.estimator,
            "leakage_correction": estimate.leakage_correction,
            "window": estimate.settings.window,
            "nperseg": estimate.settings.nperseg,
            "noverlap": estimate.settings.noverlap,
            "detrend": estimate.settings.detrend,
            "frequency_resolution_hz": estimate.frequency_resolution_hz,
            "n_averages": estimate.n_averages,
            "n_effective": estimate.n_effective,
            "median_relative_random_error_in_band": np.median(
                estimate.relative_random_error[band], axis=0
            ),
        },
        "settings": settings,
        "data_quality": trial.quality.to_dict(),
        "ground_truth": None,
    }
    if trial.ground_truth is not None:
        report["ground_truth"] = ground_truth_comparison(fit, trial.ground_truth)
    return _jsonable(report)


def frames_summary(frames: dict[str, Any]) -> str:
    """Return one line on where the displacement was measured and the force's frame.

    ``frames`` is a :class:`stiffness_node.bag_io.SignalFrames` as a dict (what the report's
    ``data_quality.frames`` holds).
    """
    if frames["displacement_from"] == "pose":
        displacement = "displacement from the pose topic"
    else:
        tool = frames.get("tool")
        point = "KUKA's flange"
        if frames["displacement_point"] == "tool" and tool is not None:
            name = f" {tool['name']!r}" if tool.get("name") else ""
            point = f"the tool frame{name} (xyz {tool['xyz_m']} m, rpy {tool['rpy_rad']} rad)"
        displacement = f"displacement of the origin of {point} by forward kinematics of the joints"
    force = f"force in {frames['force_frame_id']!r} ({frames['force_frame']})"
    if frames["force_frame"] != "base":
        force += ", turned into the base frame at each force stamp"
    return f"{displacement}; {force}"


def _matrix_md(value: Any, std: Any) -> str:
    rows = ["| | x | y | z |", "|---|---|---|---|"]
    for axis, row_v, row_s in zip("xyz", value, std, strict=True):
        rows.append(
            f"| **{axis}** | "
            + " | ".join(f"{v:.4g} ± {2 * s:.2g}" for v, s in zip(row_v, row_s, strict=True))
            + " |"
        )
    return "\n".join(rows)


def markdown_report(report: dict[str, Any]) -> str:
    """Return the report (a :func:`build_report` dict) as a Markdown document."""
    fit = report["fit"]
    lines = [
        f"# Stiffness analysis of `{report['bag']}`",
        "",
        f"Convention: {report['convention']}.",
        "",
        f"Fit band {fit['band_hz'][0]:g}-{fit['band_hz'][1]:g} Hz ({fit['n_bins']} bins), "
        f"{'symmetric' if fit['symmetric'] else 'full'} matrices, {fit['weighting']} weighting, "
        f"chi2/dof {fit['chi2_per_dof']:.2f}. Values ± 2 standard errors ({fit['error_bars']}).",
        "",
    ]
    for name in MATRIX_NAMES:
        lines += [
            f"## {name.capitalize()} [{fit[name]['unit']}]",
            "",
            _matrix_md(fit[name]["value"], fit[name]["std"]),
            "",
        ]
    vaf, ell, coh = report["vaf"], report["stiffness_ellipse"], report["coherence"]
    lines += [
        "## Summary",
        "",
        f"- VAF of the force (< {vaf['lowpass_hz']:g} Hz): total {100 * vaf['total']:.1f} %, "
        "per axis " + ", ".join(f"{100 * v:.1f} %" for v in vaf["per_axis"]),
        "- principal stiffnesses: "
        + ", ".join(f"{v:.0f}" for v in ell["principal_stiffness_n_per_m"])
        + f" N/m; K {'is' if ell['positive_definite'] else 'is NOT'} positive definite; "
        f"xy ellipse major axis {ell['xy_major_axis_deg_from_x']:.0f}° from x",
        "- mean coherence in band per force axis: "
        + ", ".join(f"{v:.3f}" for v in coh["band_mean_per_force_axis"]),
        "",
    ]
    dq = report["data_quality"]
    recovered = ", RECOVERED from an incomplete file" if dq["recovered"] else ""
    lines += [
        "## Data quality",
        "",
        f"- source: {dq['source']}, {dq['n_samples']} samples at {dq['sample_rate_hz']:.4g} Hz "
        f"({dq['duration_s']:.1f} s){recovered}",
    ]
    for role, q in dq["topics"].items():
        lines.append(
            f"- {role} `{q['topic']}`: {q['n_messages']} messages, {q['rate_hz']:.4g} Hz, "
            f"jitter RMS {1e6 * q['jitter_rms_s']:.0f} µs, {q['n_gaps']} gaps "
            f"(longest {1e3 * q['longest_gap_s']:.1f} ms)"
        )
    frames = dq.get("frames")
    if frames:
        lines.append(f"- frames: {frames_summary(frames)}")
    lines += [f"- note: {note}" for note in dq["notes"]]
    gt = report.get("ground_truth")
    if gt:
        lines += [
            "",
            "## Ground truth comparison",
            "",
            "| matrix | relative Frobenius error | elements within 2σ | within Frobenius 2σ |",
            "|---|---|---|---|",
        ]
        for name in MATRIX_NAMES:
            g = gt[name]
            within = "yes" if g["within_frobenius_2_sigma"] else "no"
            lines.append(
                f"| {name} | {100 * g['relative_frobenius_error']:.2f} % | "
                f"{100 * g['elements_within_2_sigma']:.0f} % | {within} |"
            )
    return "\n".join(lines) + "\n"


def write_report(report: dict[str, Any], out_dir: str | Path) -> tuple[Path, Path]:
    """Write ``report.json`` and ``report.md`` into the folder ``out_dir``; return their paths."""
    out_dir = Path(out_dir)
    json_path, md_path = out_dir / "report.json", out_dir / "report.md"
    json_path.write_text(json.dumps(report, indent=2) + "\n")
    md_path.write_text(markdown_report(report))
    return json_path, md_path


__all__ = [
    "build_report",
    "frames_summary",
    "ground_truth_comparison",
    "markdown_report",
    "write_report",
]
