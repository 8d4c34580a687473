"""The `stiffness` command: end to end on a synthetic bag (report, plots, ground-truth comparison),
the reference option, and a one-line message with exit code 2 for bad input."""

import json
import subprocess
import sys

import numpy as np
import pytest
from stiffness_synthetic import ground_truth_json, synthetic_trial, write_rosbags_bag

from stiffness_node import analysis_cli

REST = (0.5, 0.0, 0.6)


@pytest.fixture(scope="module")
def bag(tmp_path_factory):
    path = tmp_path_factory.mktemp("cli") / "trial"
    x, force, x_true = synthetic_trial(7, duration_s=30.0, fs_hz=250.0, force_noise_n=0.5)
    t_ns = 1_700_000_000_000_000_000 + np.arange(len(x)) * 4_000_000
    write_rosbags_bag(path, t_ns, x + np.array(REST), force, x_true, ground_truth_json(REST))
    return path


def test_full_analysis_writes_report_and_plots(bag, tmp_path, capsys):
    out = tmp_path / "out"
    assert analysis_cli.main([str(bag), "--out", str(out), "--band", "1", "20", "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert f"report: {out / 'report.json'}" in printed and "plots:" in printed
    report = json.loads((out / "report.json").read_text())
    gt = report["ground_truth"]
    assert gt["stiffness"]["relative_frobenius_error"] < 0.10
    assert gt["viscosity"]["relative_frobenius_error"] < 0.05
    assert gt["inertia"]["relative_frobenius_error"] < 0.05
    assert report["stiffness_ellipse"]["positive_definite"]
    assert report["vaf"]["total"] > 0.95
    assert report["data_quality"]["n_samples"] == 7500
    assert report["settings"]["nperseg"] == 500  # 2 s default
    assert "## Stiffness [N/m]" in (out / "report.md").read_text()
    for stem in (
        "impedance_magnitude",
        "impedance_phase",
        "coherence",
        "time_series",
        "stiffness_ellipse",
    ):
        for ext in ("png", "svg"):
            assert (out / f"{stem}.{ext}").stat().st_size > 5000


def test_reference_option_symmetric_no_plots_default_out_dir(bag, capsys):
    assert (
        analysis_cli.main(
            [str(bag), "--reference", "offset", "--symmetric", "--no-plots", "--quiet"]
        )
        == 0
    )
    report = json.loads((bag / "analysis" / "report.json").read_text())
    assert report["spectral"]["estimator"] == "reference" and report["fit"]["symmetric"]
    k = np.array(report["fit"]["stiffness"]["value"])
    np.testing.assert_array_equal(k, k.T)
    assert not list((bag / "analysis").glob("*.png"))


@pytest.mark.parametrize(
    "args, message",
    [
        (["{missing}"], "no such file"),
        (["{bag}", "--topics", "force=/nope"], "force topic /nope is not in the bag"),
        (["{bag}", "--nperseg", "5000"], "needs 30000 samples for 11 averages"),
        (["{bag}", "--band", "1", "500"], "FMAX <= fs/2"),
        (["{bag}", "--window", "boxcar"], "vanishes"),
        (["{bag}", "--topics", "bogus=/x"], "ROLE=TOPIC"),
        (["{bag}", "--reference", "offset", "--refine"], "h1"),
    ],
)
def test_bad_input_exits_2_with_one_line(bag, tmp_path, capsys, args, message):
    argv = [a.format(bag=bag, missing=tmp_path / "missing") for a in args] + [
        "--no-plots",
        "--quiet",
        "--out",
        str(tmp_path / "o"),
    ]
    assert analysis_cli.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("stiffness: error:") and message in err and "\n" not in err


def test_help_and_no_rclpy_import():
    code = (
        "import sys; from stiffness_node import analysis_cli; "
        "assert 'rclpy' not in sys.modules; analysis_cli.main(['--help'])"
    )
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert run.returncode == 0 and "--band FMIN FMAX" in run.stdout and "--reference" in run.stdout
