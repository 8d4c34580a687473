"""``stiffness BAG``: endpoint impedance, I-B-K fit, plots and report of a recorded trial.

Runs offline (no rclpy). Also the entry point of ``ros2 run stiffness_node stiffness``.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

from . import bag_io

DEFAULT_BAND_HZ = (1.0, 20.0)
DEFAULT_SEGMENT_S = 2.0  # nperseg default: 2 s of samples (0.5 Hz resolution)
PROGRESS_MIN_TOTAL = 20_000  # show a progress bar for more messages (or bytes) than this


class _Progress:
    """A one-line text progress bar on stderr."""

    def __init__(self, label: str, stream=sys.stderr, width: int = 30) -> None:
        self.label, self.stream, self.width = label, stream, width
        self.last_fraction = -1.0

    def __call__(self, done: int, total: int) -> None:
        if total < PROGRESS_MIN_TOTAL:
            return
        fraction = min(done / total, 1.0)
        if fraction - self.last_fraction < 0.02 and fraction < 1.0:
            return
        self.last_fraction = fraction
        filled = int(round(fraction * self.width))
        self.stream.write(
            f"\r{self.label} [{'#' * filled}{'.' * (self.width - filled)}] {100 * fraction:3.0f} %"
        )
        if fraction >= 1.0:
            self.stream.write("\n")
        self.stream.flush()


def _parse_topics(items: Sequence[str] | None) -> bag_io.TrialTopics:
    if not items:
        return bag_io.TrialTopics()
    fields: dict[str, Any] = {}
    valid = ("displacement", "force", "reference", "ground_truth")
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or key not in valid:
            raise ValueError(f"--topics takes ROLE=TOPIC with ROLE in {valid}; got {item!r}")
        fields[key] = None if value in ("", "none") else value
    return bag_io.TrialTopics(**fields)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="stiffness",
        description="Endpoint impedance Z(f) of the human arm from a bag (rosbag2 directory or .mcap): "
        "Welch spectra, I-B-K fit with error bars, plots and a JSON/Markdown report. "
        "Convention: F (hand on robot) = -(I a + B v + K x).",
    )
    parser.add_argument("bag", type=Path, help="rosbag2 directory or .mcap file")
    parser.add_argument(
        "--out",
        type=Path,
        default=None,
        help="output directory (default: BAG/analysis, or <file>_analysis next to an .mcap)",
    )
    parser.add_argument(
        "--band",
        nargs=2,
        type=float,
        metavar=("FMIN", "FMAX"),
        default=DEFAULT_BAND_HZ,
        help="fit band [Hz] (default: %(default)s)",
    )
    parser.add_argument(
        "--nperseg",
        type=int,
        default=None,
        help=f"Welch segment length [samples] (default: {DEFAULT_SEGMENT_S:g} s of samples)",
    )
    parser.add_argument(
        "--overlap", type=float, default=0.5, help="segment overlap fraction (default: 0.5)"
    )
    parser.add_argument(
        "--window",
        default="hann",
        help="Welch window, a scipy.signal.get_window name (default: hann)",
    )
    parser.add_argument(
        "--detrend",
        choices=("constant", "linear", "none"),
        default="constant",
        help="per-segment detrend (default: constant; linear needs --no-leakage-correction)",
    )
    parser.add_argument(
        "--no-leakage-correction",
        action="store_true",
        help="plain H1 = Gxx^-1 Gxy without the window-transient regressors",
    )
    parser.add_argument(
        "--reference",
        choices=("displacement", "offset"),
        default="displacement",
        help="input of the estimate: measured displacement (H1) or the commanded offset "
        "(instrumental variable; needs the reference topic)",
    )
    parser.add_argument(
        "--symmetric", action="store_true", help="constrain K, B, I to be symmetric"
    )
    parser.add_argument(
        "--refine", action="store_true", help="refine the linear fit by Nelder-Mead"
    )
    parser.add_argument(
        "--topics",
        nargs="+",
        metavar="ROLE=TOPIC",
        help="topic names, ROLE in displacement, force, reference, ground_truth "
        "(e.g. force=/ft/wrench reference=none)",
    )
    parser.add_argument("--no-plots", action="store_true", help="skip the figures")
    parser.add_argument(
        "--formats", default="png,svg", help="figure formats, comma separated (default: png,svg)"
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    return parser


@dataclass(frozen=True)
class AnalysisOutput:
    out_dir: Path
    report_json: Path
    report_md: Path
    figures: tuple[Path, ...]
    report: dict[str, Any]
    timings_s: dict[str, float]


def default_out_dir(bag: Path) -> Path:
    return bag / "analysis" if bag.is_dir() else bag.with_name(bag.stem + "_analysis")


def analyse(args: argparse.Namespace) -> AnalysisOutput:
    """The whole pipeline; raises bag_io.BagError or ValueError for bad input."""
    from . import fit as fit_mod
    from . import report as report_mod
    from . import spectral

    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    topics = _parse_topics(args.topics)
    use_reference = args.reference == "offset"
    if use_reference and topics.reference is None:
        raise ValueError("--reference offset needs a reference topic")
    if not 0.0 <= args.overlap < 1.0:
        raise ValueError(f"--overlap {args.overlap} must be in [0, 1)")
    progress = None if args.quiet else _Progress("reading bag")
    trial = bag_io.read_trial(
        args.bag, topics=topics, require_reference=use_reference, progress=progress
    )
    timings["read"] = time.perf_counter() - t0

    fs = trial.sample_rate_hz
    nperseg = args.nperseg or int(round(DEFAULT_SEGMENT_S * fs))
    settings = spectral.WelchSettings.from_overlap(
        nperseg, args.overlap, args.window, args.detrend
    )
    leakage_correction = not args.no_leakage_correction
    min_averages = (9 if leakage_correction else 3) + 2
    needed = bag_io.required_samples(settings.nperseg, settings.noverlap, min_averages)
    if trial.quality.n_samples < needed:
        raise bag_io.InsufficientDataError(
            f"{args.bag}: topics {topics.displacement}, {topics.force} give {trial.quality.n_samples} samples "
            f"({trial.quality.duration_s:.3g} s at {fs:.4g} Hz); nperseg={settings.nperseg} "
            f"({fs / settings.nperseg:.3g} Hz resolution) needs {needed} samples for {min_averages} averages"
        )
    fmin, fmax = args.band
    if not 0 <= fmin < fmax <= fs / 2:
        raise ValueError(
            f"--band {fmin:g} {fmax:g} must satisfy 0 <= FMIN < FMAX <= fs/2 = {fs / 2:g} Hz"
        )
    t1 = time.perf_counter()
    estimate = spectral.estimate_impedance(
        trial.displacement_m,
        trial.force_n,
        fs,
        settings,
        reference_m=trial.reference_m,
        estimator=spectral.Estimator.REFERENCE if use_reference else spectral.Estimator.H1,
        leakage_correction=leakage_correction,
    )
    timings["spectra"] = time.perf_counter() - t1
    t1 = time.perf_counter()
    fit = fit_mod.fit_impedance(
        estimate, band_hz=(fmin, fmax), symmetric=args.symmetric, refine=args.refine
    )
    vaf = fit_mod.variance_accounted_for(fit, trial.displacement_m, trial.force_n, fs)
    ellipse = fit_mod.stiffness_ellipse(fit.stiffness)
    timings["fit"] = time.perf_counter() - t1

    out_dir = args.out or default_out_dir(args.bag)
    out_dir.mkdir(parents=True, exist_ok=True)
    figures: list[Path] = []
    if not args.no_plots:
        t1 = time.perf_counter()
        from . import plots

        formats = [f.strip() for f in args.formats.split(",") if f.strip()]
        truth = None
        truth_ellipse = None
        if trial.ground_truth is not None and all(
            k in trial.ground_truth for k in fit_mod.MATRIX_NAMES
        ):
            import numpy as np

            truth = {
                k: np.asarray(trial.ground_truth[k], dtype=float) for k in fit_mod.MATRIX_NAMES
            }
            truth_ellipse = fit_mod.stiffness_ellipse(truth["stiffness"])
        for name, fig in (
            (
                "impedance_magnitude",
                plots.impedance_figure(estimate, fit, truth=truth, kind="magnitude"),
            ),
            ("impedance_phase", plots.impedance_figure(estimate, fit, truth=truth, kind="phase")),
            ("coherence", plots.coherence_figure(estimate, fit)),
            ("time_series", plots.time_series_figure(trial, fit)),
            ("stiffness_ellipse", plots.ellipse_figure(ellipse, truth_ellipse)),
        ):
            figures += plots.save_figure(fig, out_dir / name, formats)
        timings["plots"] = time.perf_counter() - t1
    run_settings = {
        "band_hz": [fmin, fmax],
        "nperseg": settings.nperseg,
        "overlap": args.overlap,
        "window": settings.window,
        "detrend": settings.detrend,
        "leakage_correction": leakage_correction,
        "reference": args.reference,
        "symmetric": args.symmetric,
        "refine": args.refine,
        "topics": {
            "displacement": topics.displacement,
            "force": topics.force,
            "reference": topics.reference,
            "ground_truth": topics.ground_truth,
        },
    }
    report = report_mod.build_report(trial, estimate, fit, vaf, ellipse, run_settings)
    timings["total"] = time.perf_counter() - t0
    report["timings_s"] = timings
    json_path, md_path = report_mod.write_report(report, out_dir)
    return AnalysisOutput(out_dir, json_path, md_path, tuple(figures), report, timings)


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        output = analyse(args)
    except (bag_io.BagError, ValueError) as err:
        print(f"stiffness: error: {err}", file=sys.stderr)
        return 2
    k = output.report["fit"]["stiffness"]["value"]
    print(f"K [N/m] = {k}")
    print(f"VAF = {100 * output.report['vaf']['total']:.1f} %")
    if output.report["data_quality"]["recovered"]:
        print(
            "note: the bag was incomplete and recovered up to its last complete chunk (see report)"
        )
    print(f"report: {output.report_json} and {output.report_md}")
    if output.figures:
        print(
            f"plots:  {output.out_dir} ({len(output.figures)} files: "
            + ", ".join(sorted({p.stem for p in output.figures}))
            + ")"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
