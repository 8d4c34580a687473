"""The sample trial in bags/ (made by stiffness_experiment) is analysed offline on a fresh clone,
and the analysis finds the simulated arm it carries as ground truth."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from stiffness_node import bag_io

SAMPLE = Path(__file__).resolve().parents[2] / "bags" / "sample_trial"


def test_sample_trial_is_a_complete_recording_with_its_ground_truth():
    trial = bag_io.read_trial(SAMPLE)
    assert not trial.quality.recovered and trial.ground_truth is not None
    assert trial.sample_rate_hz == 500.0 and trial.quality.duration_s > 20.0
    assert trial.reference_m is not None  # the commanded offsets are in it too
    assert (SAMPLE / "parameters.yaml").is_file() and (SAMPLE / "analysis" / "report.md").is_file()


def test_stiffness_cli_on_the_sample_trial_recovers_the_arm(tmp_path):
    completed = subprocess.run(
        [
            str(Path(sys.executable).parent / "stiffness"),
            str(SAMPLE),
            "--out",
            str(tmp_path),
            "--no-plots",
            "--quiet",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert completed.returncode == 0, completed.stderr
    assert str(tmp_path / "report.json") in completed.stdout
    report = json.loads((tmp_path / "report.json").read_text())
    truth = np.array(bag_io.read_trial(SAMPLE).ground_truth["stiffness"])
    estimate = np.array(report["fit"]["stiffness"]["value"])
    assert np.linalg.norm(estimate - truth) / np.linalg.norm(truth) < 0.15
    assert report["ground_truth"]["stiffness"]["relative_frobenius_error"] < 0.15
