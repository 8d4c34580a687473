"""Stiffness analysis of a recorded trial: bag -> Z(f) -> I-B-K fit with error bars -> report.

The library behind the ``stiffness`` command, for scripts and notebooks::

    from stiffness_node.analysis import analyse

    result = analyse("bags/sample_trial", band_hz=(1.0, 20.0), plots=False)
    result.fit.stiffness, result.error_bars["stiffness"], result.report["vaf"]["total"]

Imports no rclpy (nor matplotlib unless figures are asked for). Conventions as in
:mod:`stiffness_node.spectral`: ``F (hand on robot) = -(I a + B v + K x)``.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Mapping, Sequence

import numpy as np
from numpy.typing import NDArray

from . import bag_io, spectral
from . import fit as fit_mod
from . import report as report_mod
from .robot_frames import ToolFrame

if TYPE_CHECKING:
    from matplotlib.figure import Figure

__all__ = [
    "AnalysisError",
    "AnalysisOutputs",
    "AnalysisResult",
    "ToolFrame",
    "analyse",
    "default_out_dir",
]

DEFAULT_BAND_HZ = (1.0, 20.0)
#: default Welch segment: 2 s of samples (0.5 Hz resolution)
DEFAULT_SEGMENT_S = 2.0
DEFAULT_FORMATS = ("png", "svg")
REFERENCES = ("displacement", "offset")
TOPIC_ROLES = ("displacement", "force", "reference", "ground_truth", "joints")
ProgressCallback = Callable[[int, int], None]


class AnalysisError(Exception):
    """The analysis cannot run on this input; the one-line message says what is wrong.

    Raised ``from`` the error of the stage that failed (a :class:`bag_io.BagError` or the
    ``ValueError`` of a spectral or fit option), which stays available as ``__cause__``.
    """

    def __init__(self, message: str) -> None:
        super().__init__(" ".join(str(message).split()))


@dataclass(frozen=True)
class AnalysisOutputs:
    """The files an analysis wrote into ``out_dir``."""

    out_dir: Path
    report_json: Path
    report_md: Path
    figures: tuple[Path, ...]


@dataclass(frozen=True)
class AnalysisResult:
    """Everything an analysis computed.

    Attributes
    ----------
    trial : the signals read from the bag, on a uniform time base.
    estimate : the nonparametric impedance Z(f) with its random errors.
    fit : K [N/m], B [N s/m], I [kg] with their standard errors.
    vaf : variance of the measured force accounted for by the fit.
    ellipse : principal stiffnesses of the symmetric part of K.
    report : the JSON-able report (what ``report.json`` holds; ``timings_s`` included).
    figures : the figures by name (``impedance_magnitude``, ...); empty with ``plots=False``.
    outputs : the files written, or None when no ``out_dir`` was given.
    """

    trial: bag_io.Trial
    estimate: spectral.ImpedanceEstimate
    fit: fit_mod.ImpedanceFit
    vaf: fit_mod.VarianceAccountedFor
    ellipse: fit_mod.StiffnessEllipse
    report: dict[str, Any]
    figures: Mapping[str, Figure] = field(default_factory=dict)
    outputs: AnalysisOutputs | None = None

    @property
    def error_bars(self) -> dict[str, NDArray[np.float64]]:
        """Standard errors of K, B and I by name (the report shows +- 2 of them)."""
        return self.fit.standard_errors()

    @property
    def data_quality(self) -> bag_io.DataQuality:
        """How the bag was read and how good its timing is."""
        return self.trial.quality

    @property
    def markdown(self) -> str:
        """The report as Markdown (what ``report.md`` holds)."""
        return report_mod.markdown_report(self.report)

    def summary_lines(self) -> list[str]:
        """Return the lines the ``stiffness`` command prints: K, VAF, frames, recovery, files."""
        lines = [
            f"K [N/m] = {self.report['fit']['stiffness']['value']}",
            f"VAF = {100 * self.report['vaf']['total']:.1f} %",
        ]
        frames = self.data_quality.frames
        if frames is not None and (
            frames.displacement_from != "pose" or frames.force_frame != "base"
        ):
            lines.append(
                "frames: " + report_mod.frames_summary(self.report["data_quality"]["frames"])
            )
        if self.data_quality.recovered:
            lines.append(
                "note: the bag was incomplete and recovered up to its last complete chunk "
                "(see report)"
            )
        if self.outputs is not None:
            lines.append(f"report: {self.outputs.report_json} and {self.outputs.report_md}")
            if self.outputs.figures:
                stems = ", ".join(sorted({p.stem for p in self.outputs.figures}))
                lines.append(
                    f"plots:  {self.outputs.out_dir} ({len(self.outputs.figures)} files: {stems})"
                )
        return lines


def default_out_dir(bag: str | os.PathLike[str]) -> Path:
    """Return where the ``stiffness`` command writes: ``BAG/analysis``, or ``<file>_analysis``."""
    bag = Path(bag)
    return bag / "analysis" if bag.is_dir() else bag.with_name(bag.stem + "_analysis")


def _trial_topics(
    topics: bag_io.TrialTopics | Mapping[str, str | None] | None,
) -> bag_io.TrialTopics:
    """Return the topics of a mapping of roles.

    A joints topic in a mapping without a displacement topic gives the displacement.
    """
    if topics is None or isinstance(topics, bag_io.TrialTopics):
        return topics or bag_io.TrialTopics()
    unknown = sorted(set(topics) - set(TOPIC_ROLES))
    if unknown:
        raise AnalysisError(f"topics: unknown roles {unknown}; roles are {TOPIC_ROLES}")
    roles = dict(topics)
    if roles.get("joints") is not None:
        roles.setdefault("displacement", None)
    try:
        return bag_io.TrialTopics(**roles)
    except ValueError as err:
        raise AnalysisError(str(err)) from err


def _check_options(
    reference: str, topics: bag_io.TrialTopics, overlap: float, band_hz: Sequence[float]
) -> None:
    """Reject the options that are wrong whatever the bag holds, before it is read."""
    if reference not in REFERENCES:
        raise AnalysisError(f"reference={reference!r} must be one of {REFERENCES}")
    if reference == "offset" and topics.reference is None:
        raise AnalysisError(
            "reference='offset' needs the perturbation offset topic (topics.reference); "
            "without one use reference='displacement'"
        )
    if not 0.0 <= overlap < 1.0:
        raise AnalysisError(f"overlap={overlap} must be in [0, 1)")
    if len(band_hz) != 2:
        raise AnalysisError(f"band_hz={tuple(band_hz)} must be (FMIN, FMAX) [Hz]")


def _check_formats(formats: Sequence[str]) -> None:
    from matplotlib.backend_bases import FigureCanvasBase

    supported = FigureCanvasBase.get_supported_filetypes()
    unknown = [fmt for fmt in formats if fmt not in supported]
    if unknown:
        raise AnalysisError(f"formats={tuple(formats)}: {unknown} not in {sorted(supported)}")


def _welch_settings(
    trial: bag_io.Trial,
    topics: bag_io.TrialTopics,
    nperseg: int | None,
    overlap: float,
    window: str,
    detrend: str,
    leakage_correction: bool,
) -> spectral.WelchSettings:
    """Welch settings for the trial, checked against the averages the estimate needs."""
    fs = trial.sample_rate_hz
    try:
        settings = spectral.WelchSettings.from_overlap(
            nperseg or int(round(DEFAULT_SEGMENT_S * fs)), overlap, window, detrend
        )
    except ValueError as err:
        raise AnalysisError(str(err)) from err
    # the per-bin regression needs two segments more than it has regressors
    min_averages = (9 if leakage_correction else 3) + 2
    needed = bag_io.required_samples(settings.nperseg, settings.noverlap, min_averages)
    quality = trial.quality
    if quality.n_samples < needed:
        raise AnalysisError(
            f"{trial.path}: topics {topics.displacement_source}, {topics.force} give "
            f"{quality.n_samples} samples ({quality.duration_s:.3g} s at {fs:.4g} Hz); "
            f"nperseg={settings.nperseg} ({fs / settings.nperseg:.3g} Hz resolution) needs "
            f"{needed} samples for {min_averages} averages"
        )
    return settings


def analyse(
    bag: str | os.PathLike[str],
    *,
    band_hz: tuple[float, float] = DEFAULT_BAND_HZ,
    nperseg: int | None = None,
    overlap: float = 0.5,
    window: str = "hann",
    detrend: str = "constant",
    leakage_correction: bool = True,
    reference: str = "displacement",
    symmetric: bool = False,
    refine: bool = False,
    topics: bag_io.TrialTopics | Mapping[str, str | None] | None = None,
    tool: ToolFrame | None = None,
    base_frames: Sequence[str] = (),
    plots: bool = True,
    formats: Sequence[str] = DEFAULT_FORMATS,
    out_dir: str | os.PathLike[str] | None = None,
    progress: ProgressCallback | None = None,
) -> AnalysisResult:
    """Analyse one trial: endpoint impedance, I-B-K fit with error bars, figures and report.

    Parameters
    ----------
    bag : rosbag2 directory or ``.mcap`` file (one left by a killed recorder is recovered).
    band_hz : (FMIN, FMAX) fit band [Hz], inclusive; ``0 <= FMIN < FMAX <= fs / 2``.
    nperseg : Welch segment length [samples]; None: ``DEFAULT_SEGMENT_S`` of samples.
    overlap : segment overlap fraction in [0, 1).
    window : a ``scipy.signal.get_window`` name; the leakage correction needs one that vanishes
        at the segment ends (hann, blackman, ...).
    detrend : per-segment detrend, "constant", "linear" (needs ``leakage_correction=False``) or
        "none".
    leakage_correction : regress out the window transients (False: plain H1 = Gxx^-1 Gxy).
    reference : input of the estimate: "displacement" (H1) or "offset", the commanded offset as
        instrumental variable (needs the reference topic).
    symmetric : constrain K, B and I to be symmetric.
    refine : refine the linear fit by Nelder-Mead (needs ``reference="displacement"``).
    topics : topic names, a :class:`bag_io.TrialTopics` or a mapping from roles
        (displacement, force, reference, ground_truth, joints) to topics (None: not read) that
        replaces those roles of the defaults. A joints topic (sensor_msgs/JointState, KUKA's
        convention, joints by name) in a mapping without a displacement topic gives the
        displacement by forward kinematics; it also turns a force in the flange or tool frame
        into the base frame (:mod:`stiffness_node.bag_io`, Frames).
    tool : a frame fixed to KUKA's flange (:class:`ToolFrame`): the displacement from the joints
        is measured at its origin, and the force topic may be in its frame. None: the flange.
    base_frames : further names of the robot's base frame beside ``<prefix>link_0``.
    plots : make the figures (``result.figures``; saved when ``out_dir`` is given).
    formats : file formats of the saved figures.
    out_dir : folder to write ``report.json``, ``report.md`` and the figures into (made if
        missing); None writes nothing.
    progress : called as ``progress(done, total)`` while the bag is read.

    Returns
    -------
    AnalysisResult
        The trial, estimate, fit, report and figures; ``outputs`` lists what was written.

    Raises
    ------
    AnalysisError
        The bag or an option cannot give an analysis; the one-line message names the file,
        topic or option.
    """
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    trial_topics = _trial_topics(topics)
    _check_options(reference, trial_topics, overlap, band_hz)
    if plots and out_dir is not None:
        _check_formats(formats)
    use_reference = reference == "offset"
    try:
        trial = bag_io.read_trial(
            bag,
            topics=trial_topics,
            tool=tool,
            base_frames=tuple(base_frames),
            require_reference=use_reference,
            progress=progress,
        )
    except bag_io.BagError as err:
        raise AnalysisError(str(err)) from err
    timings["read"] = time.perf_counter() - t0

    settings = _welch_settings(
        trial, trial_topics, nperseg, overlap, window, detrend, leakage_correction
    )
    fs = trial.sample_rate_hz
    fmin, fmax = (float(f) for f in band_hz)
    if not 0 <= fmin < fmax <= fs / 2:
        raise AnalysisError(
            f"band_hz=({fmin:g}, {fmax:g}) must satisfy 0 <= FMIN < FMAX <= fs/2 = {fs / 2:g} Hz"
        )
    t1 = time.perf_counter()
    try:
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
            estimate, band_hz=(fmin, fmax), symmetric=symmetric, refine=refine
        )
    except ValueError as err:
        raise AnalysisError(str(err)) from err
    vaf = fit_mod.variance_accounted_for(fit, trial.displacement_m, trial.force_n, fs)
    ellipse = fit_mod.stiffness_ellipse(fit.stiffness)
    timings["fit"] = time.perf_counter() - t1

    out_path = None if out_dir is None else Path(out_dir)
    if out_path is not None:
        out_path.mkdir(parents=True, exist_ok=True)
    figures: dict[str, Figure] = {}
    figure_paths: list[Path] = []
    if plots:
        t1 = time.perf_counter()
        from . import plots as plots_mod

        figures = plots_mod.analysis_figures(trial, estimate, fit, ellipse)
        if out_path is not None:
            for name, figure in figures.items():
                figure_paths += plots_mod.save_figure(figure, out_path / name, formats)
        timings["plots"] = time.perf_counter() - t1
    run_settings = {
        "band_hz": [fmin, fmax],
        "nperseg": settings.nperseg,
        "overlap": overlap,
        "window": settings.window,
        "detrend": settings.detrend,
        "leakage_correction": leakage_correction,
        "reference": reference,
        "symmetric": symmetric,
        "refine": refine,
        "topics": {role: getattr(trial_topics, role) for role in TOPIC_ROLES},
        "tool": tool,
        "base_frames": list(base_frames),
    }
    report = report_mod.build_report(trial, estimate, fit, vaf, ellipse, run_settings)
    timings["total"] = time.perf_counter() - t0
    report["timings_s"] = timings
    outputs = None
    if out_path is not None:
        json_path, md_path = report_mod.write_report(report, out_path)
        outputs = AnalysisOutputs(out_path, json_path, md_path, tuple(figure_paths))
    return AnalysisResult(trial, estimate, fit, vaf, ellipse, report, figures, outputs)
