"""``stiffness BAG``: endpoint impedance, I-B-K fit, plots and report of a recorded trial.

The command line of :func:`stiffness_node.analysis.analyse` (no rclpy), also run as
``ros2 run stiffness_node stiffness``. Exit codes: 0 done, 2 bad input (one line on stderr).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any, Sequence, TextIO

from . import analysis

#: below this many messages (or bytes) to read, no progress bar
PROGRESS_MIN_TOTAL = 20_000


class ProgressBar:
    """A one-line text progress bar, called as ``bar(done, total)``; silent for small totals."""

    def __init__(self, label: str, stream: TextIO = sys.stderr, width: int = 30) -> None:
        self.label, self.stream, self.width = label, stream, width
        self.last_fraction = -1.0

    def __call__(self, done: int, total: int) -> None:
        """Redraw the bar at ``done / total`` when it moved by 2 % or more."""
        if total < PROGRESS_MIN_TOTAL:
            return
        fraction = min(done / total, 1.0)
        if fraction - self.last_fraction < 0.02 and fraction < 1.0:
            return
        self.last_fraction = fraction
        filled = int(round(fraction * self.width))
        bar = "#" * filled + "." * (self.width - filled)
        self.stream.write(f"\r{self.label} [{bar}] {100 * fraction:3.0f} %")
        if fraction >= 1.0:
            self.stream.write("\n")
        self.stream.flush()


def _parse_topics(items: Sequence[str] | None) -> dict[str, str | None]:
    """Roles to topics of ``--topics ROLE=TOPIC ...``; an empty or ``none`` topic is not read."""
    topics: dict[str, str | None] = {}
    for item in items or ():
        role, sep, topic = item.partition("=")
        if not sep or role not in analysis.TOPIC_ROLES:
            raise analysis.AnalysisError(
                f"--topics takes ROLE=TOPIC with ROLE in {analysis.TOPIC_ROLES}; got {item!r}"
            )
        topics[role] = None if topic in ("", "none") else topic
    return topics


def build_parser() -> argparse.ArgumentParser:
    """Return the parser of the ``stiffness`` command line."""
    parser = argparse.ArgumentParser(
        prog="stiffness",
        description="Endpoint impedance Z(f) of the human arm from a bag (rosbag2 directory or "
        ".mcap): Welch spectra, I-B-K fit with error bars, plots and a JSON/Markdown report. "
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
        default=analysis.DEFAULT_BAND_HZ,
        help="fit band [Hz] (default: %(default)s)",
    )
    parser.add_argument(
        "--nperseg",
        type=int,
        default=None,
        help="Welch segment length [samples] "
        f"(default: {analysis.DEFAULT_SEGMENT_S:g} s of samples)",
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
        help="topic names, ROLE in displacement, force, reference, ground_truth, joints "
        "(e.g. force=/ft/wrench reference=none); joints: a sensor_msgs/JointState topic "
        "(KUKA's convention, iiwa_joint_1..7 or lbr_A1..A7 by name) whose forward kinematics "
        "gives the displacement when no displacement topic is named, and turns a force in the "
        "flange or tool frame into the base frame",
    )
    parser.add_argument(
        "--tool-xyz",
        nargs=3,
        type=float,
        metavar=("X", "Y", "Z"),
        help="origin of a tool frame in KUKA's flange frame <prefix>link_ee [m]: the "
        "displacement from the joints is measured there (default: at the flange)",
    )
    parser.add_argument(
        "--tool-rpy",
        nargs=3,
        type=float,
        metavar=("R", "P", "Y"),
        help="orientation of the tool frame in the flange frame [rad], URDF roll-pitch-yaw "
        "(about the flange's fixed x, y, z axes; default: 0 0 0)",
    )
    parser.add_argument(
        "--tool-frame",
        metavar="NAME",
        help="frame_id of the tool frame, for a force topic measured in it (an F/T sensor)",
    )
    parser.add_argument(
        "--base-frame",
        action="append",
        default=[],
        metavar="NAME",
        help="another name of the robot's base frame beside <prefix>link_0 (repeatable)",
    )
    parser.add_argument("--no-plots", action="store_true", help="skip the figures")
    parser.add_argument(
        "--formats", default="png,svg", help="figure formats, comma separated (default: png,svg)"
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    return parser


def _tool(args: argparse.Namespace) -> analysis.ToolFrame | None:
    """Return the tool frame of ``--tool-xyz``, ``--tool-rpy``, ``--tool-frame`` (or None)."""
    if args.tool_xyz is None and args.tool_rpy is None and args.tool_frame is None:
        return None
    try:
        return analysis.ToolFrame(
            name=args.tool_frame,
            xyz_m=tuple(args.tool_xyz or (0.0, 0.0, 0.0)),
            rpy_rad=tuple(args.tool_rpy or (0.0, 0.0, 0.0)),
        )
    except ValueError as err:
        raise analysis.AnalysisError(str(err)) from err


def options_from_arguments(args: argparse.Namespace) -> dict[str, Any]:
    """Return the keyword arguments of :func:`analysis.analyse` for the parsed command line.

    Raises
    ------
    analysis.AnalysisError
        For a malformed ``--topics`` item or tool frame.
    """
    return {
        "band_hz": tuple(args.band),
        "nperseg": args.nperseg,
        "overlap": args.overlap,
        "window": args.window,
        "detrend": args.detrend,
        "leakage_correction": not args.no_leakage_correction,
        "reference": args.reference,
        "symmetric": args.symmetric,
        "refine": args.refine,
        "topics": _parse_topics(args.topics),
        "tool": _tool(args),
        "base_frames": tuple(args.base_frame),
        "plots": not args.no_plots,
        "formats": tuple(f.strip() for f in args.formats.split(",") if f.strip()),
        "out_dir": args.out or analysis.default_out_dir(args.bag),
        "progress": None if args.quiet else ProgressBar("reading bag"),
    }


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``stiffness`` command; 0 on success, 2 (and a one-line message) for bad input."""
    args = build_parser().parse_args(argv)
    try:
        result = analysis.analyse(args.bag, **options_from_arguments(args))
    except analysis.AnalysisError as err:
        print(f"stiffness: error: {err}", file=sys.stderr)
        return 2
    for line in result.summary_lines():
        print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
