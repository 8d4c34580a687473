"""The analysis as a library: the same K, B, I and report as the `stiffness` command (sample trial
and a synthetic bag), one exception type with a one-line message for bad input, no rclpy."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from stiffness_synthetic import (
    B_TRUE,
    I_TRUE,
    K_TRUE,
    ground_truth_json,
    synthetic_trial,
    write_rosbags_bag,
)

from stiffness_node import analysis_cli, bag_io, experiment
from stiffness_node.analysis import AnalysisError, analyse
from stiffness_node.fit import MATRIX_NAMES
from stiffness_node.plots import FIGURE_NAMES

SAMPLE = Path(__file__).resolve().parents[2] / "bags" / "sample_trial"
REST = (0.5, 0.0, 0.6)
FS_HZ = 250.0


@pytest.fixture(scope="module")
def synthetic_bag(tmp_path_factory):
    path = tmp_path_factory.mktemp("analysis") / "trial"
    x, force, x_true = synthetic_trial(11, duration_s=30.0, fs_hz=FS_HZ, force_noise_n=0.5)
    t_ns = 1_700_000_000_000_000_000 + np.arange(len(x)) * int(1e9 / FS_HZ)
    write_rosbags_bag(path, t_ns, x + np.array(REST), force, x_true, ground_truth_json(REST))
    return path


def without_timings(report):
    return {key: value for key, value in report.items() if key != "timings_s"}


def cli_report(bag, out_dir, *options):
    argv = [str(bag), "--out", str(out_dir), "--no-plots", "--quiet", *options]
    assert analysis_cli.main(argv) == 0
    return json.loads((out_dir / "report.json").read_text())


@pytest.mark.parametrize(
    "bag_name, options, cli_options",
    [
        ("sample", {}, []),
        ("synthetic", {}, []),
        (
            "synthetic",
            {"reference": "offset", "symmetric": True, "nperseg": 250, "band_hz": (2.0, 15.0)},
            ["--reference", "offset", "--symmetric", "--nperseg", "250", "--band", "2", "15"],
        ),
    ],
)
def test_api_gives_the_cli_fit_and_report(bag_name, options, cli_options, synthetic_bag, tmp_path):
    bag = SAMPLE if bag_name == "sample" else synthetic_bag
    result = analyse(bag, plots=False, **options)
    written = cli_report(bag, tmp_path / "cli", *cli_options)
    for name in MATRIX_NAMES:
        np.testing.assert_array_equal(
            getattr(result.fit, name), np.array(written["fit"][name]["value"])
        )
        np.testing.assert_array_equal(
            result.error_bars[name], np.array(written["fit"][name]["std"])
        )
    assert without_timings(result.report) == without_timings(written)
    assert result.outputs is None and result.figures == {}
    # the oracle: the arm in the bag (the simulator's limb, or the synthetic one)
    truth = bag_io.read_trial(bag).ground_truth
    for name, true in zip(MATRIX_NAMES, (K_TRUE, B_TRUE, I_TRUE), strict=True):
        if bag_name == "sample":
            true = np.array(truth[name])
        error = np.linalg.norm(getattr(result.fit, name) - true) / np.linalg.norm(true)
        assert error < (0.15 if bag_name == "sample" else 0.10), (name, error)


def test_out_dir_gets_the_report_the_result_holds(synthetic_bag, tmp_path):
    out_dir = tmp_path / "new" / "analysis"
    result = analyse(synthetic_bag, plots=False, out_dir=out_dir)
    outputs = result.outputs
    assert outputs.out_dir == out_dir and outputs.figures == ()
    assert json.loads(outputs.report_json.read_text()) == result.report
    assert outputs.report_md.read_text() == result.markdown
    assert set(result.report["timings_s"]) == {"read", "spectra", "fit", "total"}
    assert result.data_quality is result.trial.quality
    assert result.data_quality.n_samples == result.report["data_quality"]["n_samples"] == 7500
    assert result.summary_lines()[-1] == f"report: {outputs.report_json} and {outputs.report_md}"


def test_figures_without_out_dir_write_nothing(synthetic_bag):
    before = sorted(synthetic_bag.parent.rglob("*"))
    result = analyse(synthetic_bag, band_hz=(1.0, 20.0))
    assert tuple(result.figures) == FIGURE_NAMES
    # the magnitude figure: one axes per element of Z, each with the estimate, fit and truth
    axes = result.figures["impedance_magnitude"].axes
    assert len(axes) == 9 and all(len(ax.get_lines()) == 3 for ax in axes)
    assert sorted(synthetic_bag.parent.rglob("*")) == before
    assert "plots" in result.report["timings_s"] and result.outputs is None


@pytest.fixture(scope="module")
def not_a_bag(tmp_path_factory):
    path = tmp_path_factory.mktemp("bad") / "trial.mcap"
    path.write_bytes(b"this is not an MCAP file" * 10)
    return path


@pytest.mark.parametrize(
    "bag, options, cause, message",
    [
        ("missing", {}, bag_io.BagError, "no such file"),
        ("not_a_bag", {}, bag_io.CorruptBagError, "trial.mcap"),
        ("synthetic", {"topics": {"force": "/nope"}}, bag_io.MissingTopicError, "/nope"),
        ("synthetic", {"nperseg": 5000}, None, "needs 30000 samples for 11 averages"),
        ("synthetic", {"band_hz": (1.0, 500.0)}, None, "FMAX <= fs/2 = 125 Hz"),
        ("synthetic", {"window": "boxcar"}, ValueError, "window='boxcar'"),
        ("synthetic", {"detrend": "quadratic"}, ValueError, "detrend='quadratic'"),
        ("synthetic", {"overlap": 1.0}, None, "overlap=1.0"),
        ("synthetic", {"reference": "force"}, None, "reference='force'"),
        ("synthetic", {"reference": "offset", "refine": True}, ValueError, "h1 estimator"),
        ("synthetic", {"topics": {"torque": "/x"}}, None, "unknown roles ['torque']"),
        ("synthetic", {"topics": {"force": "nope"}}, ValueError, "absolute topic name"),
        ("synthetic", {"formats": ("png", "nosuch")}, None, "formats=('png', 'nosuch')"),
    ],
)
def test_bad_input_raises_one_line_analysis_error(
    bag, options, cause, message, synthetic_bag, not_a_bag, tmp_path
):
    path = {"missing": tmp_path / "missing", "not_a_bag": not_a_bag, "synthetic": synthetic_bag}
    with pytest.raises(AnalysisError) as caught:
        analyse(path[bag], plots="formats" in options, out_dir=tmp_path / "out", **options)
    text = str(caught.value)
    assert message in text and "\n" not in text, text
    if cause is not None:
        assert isinstance(caught.value.__cause__, cause)
    assert not (tmp_path / "out").exists()  # nothing written for a failed analysis


def test_experiment_analyses_through_the_api(synthetic_bag, tmp_path):
    short = experiment.TrialOptions(trial_dir=tmp_path / "t", duration_s=10.0, rate_hz=200.0)
    options = experiment.analysis_options(short)
    assert options == {"band_hz": (1.0, experiment.DEFAULT_CUTOFF_HZ), "nperseg": 200}
    lines = []
    # the figures are the CLI tests' (tests/system/test_stiffness_cli.py); this checks the plumbing
    report_md = experiment.run_analysis(
        synthetic_bag, tmp_path / "a", {**options, "plots": False}, lines.append
    )
    assert report_md == tmp_path / "a" / "report.md" and report_md.is_file()
    assert lines[0].startswith("K [N/m] = [[") and lines[1].startswith("VAF = ")
    with pytest.raises(experiment.TrialError, match="failed: .*needs 30000 samples"):
        experiment.run_analysis(synthetic_bag, tmp_path / "b", {"nperseg": 5000}, lines.append)


def test_the_library_imports_neither_rclpy_nor_matplotlib():
    code = (
        "import sys, stiffness_node.analysis; "
        "assert not {'rclpy', 'matplotlib'} & set(sys.modules), "
        "sorted(m for m in sys.modules if 'rcl' in m or 'matplotlib' in m)"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)
