"""Accuracy and speed of the stiffness analysis (stiffness_node.spectral, fit, `stiffness` CLI).

Recovery error (relative Frobenius) of K, B, I against the ground truth over seeds and conditions,
the coverage of the reported error bars, and the end-to-end time of a 60 s, 1 kHz bag.

The limb is simulated here in the frequency domain (independent of sim_bridge): a periodic,
band-limited random displacement per axis with exact derivatives, F = -(I a + B v + K x) + noise.

Perturbation: flat spectrum 0.2-20 Hz, 1.5 mm RMS per axis. Why so wide: the limb's natural
frequencies sqrt(K/I) / 2 pi are 1.5-2.3 Hz; K is only seen below them, I only well above them and
B only near them (B w never dominates). A band to 20 Hz gives a decade where I dominates and
~40 bins of 0.5 Hz, so the three are separated and the normal equations are well conditioned;
the thesis's 5 Hz cut-off leaves I and B poorly separated.

Usage: python benchmarks/stiffness_accuracy.py [--quick] [--seeds N] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "stiffness_node"))

from stiffness_node import fit, spectral  # noqa: E402

K_TRUE = np.array([[300.0, -60.0, 20.0], [-60.0, 150.0, 15.0], [20.0, 15.0, 200.0]])
B_TRUE = 0.05 * K_TRUE + 2.0 * np.eye(3)
I_TRUE = np.array([[1.5, -0.4, 0.05], [-0.4, 1.2, 0.0], [0.05, 0.0, 1.0]])
TRUTH = {"stiffness": K_TRUE, "viscosity": B_TRUE, "inertia": I_TRUE}
# compliant robot (position-controlled, not infinitely stiff): M s^2 + B s + K per axis
ROBOT = {"mass": 2.0, "damping": 60.0, "stiffness": 3000.0}
BAND_HZ = (1.0, 20.0)
PERTURBATION_HZ = (0.2, 20.0)
TARGETS = {
    "noise-free": {"stiffness": 0.01, "viscosity": 0.01, "inertia": 0.01},
    "noisy": {"stiffness": 0.10, "viscosity": 0.05, "inertia": 0.05},
}


def _band_noise(n, fs_hz, band_hz, rms, rng):
    f = np.fft.rfftfreq(n, 1 / fs_hz)
    spec = (rng.standard_normal((f.size, 3)) + 1j * rng.standard_normal((f.size, 3))) * (
        (f >= band_hz[0]) & (f <= band_hz[1])
    )[:, None]
    return spec, rms / np.fft.irfft(spec, n=n, axis=0).std(axis=0)


def simulate(
    seed,
    *,
    duration_s=45.0,
    fs_hz=500.0,
    rms_m=1.5e-3,
    force_noise_n=0.0,
    drift_n=0.0,
    compliant_robot=False,
    voluntary_n=0.0,
    displacement_noise_m=0.0,
):
    """(x measured, F measured, commanded offset r) (n, 3) each."""
    rng = np.random.default_rng(seed)
    n = int(round(duration_s * fs_hz))
    f = np.fft.rfftfreq(n, 1 / fs_hz)
    s = 2j * np.pi * f[:, None, None]
    z_limb = K_TRUE + B_TRUE * s + I_TRUE * s**2
    r_spec, r_scale = _band_noise(n, fs_hz, PERTURBATION_HZ, rms_m, rng)
    r_spec = r_spec * r_scale
    voluntary = np.zeros_like(r_spec)
    if voluntary_n:
        v_spec, v_scale = _band_noise(n, fs_hz, (0.2, 10.0), voluntary_n, rng)
        voluntary = v_spec * v_scale
    if compliant_robot:
        z_robot = np.eye(3) * (ROBOT["stiffness"] + ROBOT["damping"] * s + ROBOT["mass"] * s**2)
        x_spec = np.linalg.solve(
            z_robot + z_limb, (ROBOT["stiffness"] * r_spec + voluntary)[:, :, None]
        )[:, :, 0]
    else:
        x_spec = r_spec
    force_spec = -np.einsum("kij,kj->ki", z_limb, x_spec) + voluntary
    x = np.fft.irfft(x_spec, n=n, axis=0)
    force = np.fft.irfft(force_spec, n=n, axis=0)
    r = np.fft.irfft(r_spec, n=n, axis=0)
    force = force + force_noise_n * rng.standard_normal((n, 3))
    if drift_n:
        d_spec, d_scale = _band_noise(n, fs_hz, (1 / duration_s, 0.5), drift_n, rng)
        force = force + np.fft.irfft(d_spec, n=n, axis=0) * d_scale
    x = x + displacement_noise_m * rng.standard_normal((n, 3))
    return x, force, r


def analyse(x, force, r, fs_hz, estimator="h1"):
    settings = spectral.WelchSettings.from_overlap(int(round(2.0 * fs_hz)), 0.5)
    est = spectral.estimate_impedance(
        x, force, fs_hz, settings, reference_m=r, estimator=estimator
    )
    return fit.fit_impedance(est, band_hz=BAND_HZ)


def evaluate(result):
    out = {}
    for name, m in result.matrices().items():
        delta = m - TRUTH[name]
        sigma = result.standard_errors()[name]
        out[name] = {
            "error": fit.relative_frobenius_error(m, TRUTH[name]),
            "elements_in_2sigma": float(np.mean(np.abs(delta) <= 2 * sigma)),
            "frobenius_in_2sigma": bool(np.linalg.norm(delta) <= 2 * np.sqrt(np.sum(sigma**2))),
        }
    out["pd"] = fit.stiffness_ellipse(result.stiffness).positive_definite
    return out


NOISY = dict(force_noise_n=0.5, drift_n=0.3)
#: a compliant robot moved by the hand, plus displacement noise: analysed by H1 and the reference
COMPLIANT = dict(NOISY, compliant_robot=True, voluntary_n=0.3, displacement_noise_m=5e-5)
CONDITIONS = {
    "noise-free": dict(),
    "noisy": NOISY,
    "compliant robot + x noise, H1": COMPLIANT,
    "compliant robot + x noise, reference": COMPLIANT,
}


def accuracy_table(n_seeds, duration_s):
    rows = {}
    for name, kwargs in CONDITIONS.items():
        estimator = "reference" if name.endswith("reference") else "h1"
        seeds = range(1 if name == "noise-free" else n_seeds)
        results = [
            evaluate(analyse(*simulate(seed, duration_s=duration_s, **kwargs), 500.0, estimator))
            for seed in seeds
        ]
        rows[name] = results
    return rows


def format_accuracy(rows, duration_s):
    lines = [
        f"## Recovery error over seeds ({duration_s:g} s at 500 Hz, 1.5 mm RMS "
        f"{PERTURBATION_HZ[0]:g}-{PERTURBATION_HZ[1]:g} Hz, fit band "
        f"{BAND_HZ[0]:g}-{BAND_HZ[1]:g} Hz)",
        "",
        "| condition | seeds | K error median / max | B error median / max | I error median / max "
        "| K PD | elements in ±2σ | seeds with K, B, I all in Frobenius ±2σ |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, results in rows.items():
        cells = []
        for m in ("stiffness", "viscosity", "inertia"):
            e = np.array([r[m]["error"] for r in results])
            cells.append(f"{100 * np.median(e):.2f} % / {100 * e.max():.2f} %")
        pd = all(r["pd"] for r in results)
        elements = np.mean(
            [
                r[m]["elements_in_2sigma"]
                for r in results
                for m in ("stiffness", "viscosity", "inertia")
            ]
        )
        frob = np.mean(
            [
                all(r[m]["frobenius_in_2sigma"] for m in ("stiffness", "viscosity", "inertia"))
                for r in results
            ]
        )
        lines.append(
            f"| {name} | {len(results)} | "
            + " | ".join(cells)
            + f" | {'yes' if pd else 'NO'} | {100 * elements:.0f} % | {100 * frob:.0f} % |"
        )
    lines += [
        "",
        "noisy = 0.5 N white sensor noise + 0.3 N RMS drift (< 0.5 Hz) per axis; compliant robot "
        f"= {ROBOT['stiffness']:g} N/m, {ROBOT['damping']:g} N s/m, {ROBOT['mass']:g} kg per "
        "axis, moved by a 0.3 N RMS voluntary force (0.2-10 Hz) of the hand, plus 0.05 mm white "
        "displacement noise.",
        "",
    ]
    return "\n".join(lines)


def check_targets(rows):
    failures = []
    for condition, limits in TARGETS.items():
        for m, limit in limits.items():
            worst = max(r[m]["error"] for r in rows[condition])
            if worst > limit:
                failures.append(f"{condition}: {m} error {100 * worst:.2f} % > {100 * limit:g} %")
    noisy = rows["noisy"]
    if not all(r["pd"] for r in noisy):
        failures.append("noisy: K not positive definite in some seed")
    coverage = np.mean([all(r[m]["frobenius_in_2sigma"] for m in TRUTH) for r in noisy])
    if coverage < 0.9:
        failures.append(
            f"noisy: error bars hold the truth in {100 * coverage:.0f} % < 90 % of seeds"
        )
    return failures


def write_bag(path, duration_s, fs_hz):
    """A rosbags bag (version 9, MCAP) of PoseStamped + WrenchStamped + ground truth."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    x, force, _ = simulate(0, duration_s=duration_s, fs_hz=fs_hz, force_noise_n=0.5, drift_n=0.3)
    rest = np.array([0.5, 0.0, 0.6])
    ts = get_typestore(Stores.ROS2_JAZZY)
    T = ts.types
    truth = json.dumps(
        {
            "inertia": I_TRUE.tolist(),
            "viscosity": B_TRUE.tolist(),
            "stiffness": K_TRUE.tolist(),
            "rest_position": rest.tolist(),
        }
    )
    t0 = 1_700_000_000_000_000_000
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        c_pose = w.add_connection("/iiwa/ee_pose", "geometry_msgs/msg/PoseStamped", typestore=ts)
        c_wrench = w.add_connection(
            "/iiwa/ee_wrench", "geometry_msgs/msg/WrenchStamped", typestore=ts
        )
        c_truth = w.add_connection("/sim_bridge/ground_truth", "std_msgs/msg/String", typestore=ts)
        w.write(
            c_truth,
            t0,
            ts.serialize_cdr(T["std_msgs/msg/String"](data=truth), "std_msgs/msg/String"),
        )
        for i in range(x.shape[0]):
            stamp = t0 + int(round(i * 1e9 / fs_hz))
            header = T["std_msgs/msg/Header"](
                stamp=T["builtin_interfaces/msg/Time"](sec=stamp // 10**9, nanosec=stamp % 10**9),
                frame_id="iiwa_link_0",
            )
            p = x[i] + rest
            pose = T["geometry_msgs/msg/PoseStamped"](
                header=header,
                pose=T["geometry_msgs/msg/Pose"](
                    position=T["geometry_msgs/msg/Point"](x=p[0], y=p[1], z=p[2]),
                    orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
                ),
            )
            fv = T["geometry_msgs/msg/Vector3"](x=force[i, 0], y=force[i, 1], z=force[i, 2])
            wrench = T["geometry_msgs/msg/WrenchStamped"](
                header=header,
                wrench=T["geometry_msgs/msg/Wrench"](
                    force=fv, torque=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
                ),
            )
            w.write(c_pose, stamp, ts.serialize_cdr(pose, "geometry_msgs/msg/PoseStamped"))
            w.write(c_wrench, stamp, ts.serialize_cdr(wrench, "geometry_msgs/msg/WrenchStamped"))


def speed(duration_s, fs_hz):
    """Wall time of `stiffness BAG` in a fresh process (imports included) and its stage times."""
    with tempfile.TemporaryDirectory() as tmp:
        bag = Path(tmp) / "speed_bag"
        write_bag(bag, duration_s, fs_hz)
        env = dict(os.environ, PYTHONPATH=str(REPO / "stiffness_node"))
        t0 = time.perf_counter()
        run = subprocess.run(
            [sys.executable, "-m", "stiffness_node.analysis_cli", str(bag), "--quiet"],
            capture_output=True,
            text=True,
            env=env,
            timeout=300,
        )
        wall = time.perf_counter() - t0
        if run.returncode != 0:
            raise RuntimeError(run.stderr)
        report = json.loads((bag / "analysis" / "report.json").read_text())
    return {
        "messages": int(2 * duration_s * fs_hz),
        "wall_s": wall,
        "stages_s": report["timings_s"],
        "stiffness_error": report["ground_truth"]["stiffness"]["relative_frobenius_error"],
    }


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument(
        "--quick", action="store_true", help="smoke run: 3 seeds, 20 s trials, 15 s speed bag"
    )
    parser.add_argument("--seeds", type=int, default=20)
    parser.add_argument("--json", type=Path, default=None, help="also write the results as JSON")
    args = parser.parse_args(argv)
    n_seeds, duration_s = (3, 20.0) if args.quick else (args.seeds, 45.0)
    speed_duration_s = 15.0 if args.quick else 60.0

    t0 = time.perf_counter()
    rows = accuracy_table(n_seeds, duration_s)
    accuracy_s = time.perf_counter() - t0
    print("# Stiffness analysis benchmark\n")
    print(format_accuracy(rows, duration_s))
    failures = check_targets(rows) if not args.quick else []
    sp = speed(speed_duration_s, 1000.0)
    stages = ", ".join(f"{k} {v:.2f} s" for k, v in sp["stages_s"].items())
    print(
        "## End-to-end speed\n\n"
        "| bag | messages | wall time (fresh process) | stages | K error |\n"
        "|---|---|---|---|---|\n"
        f"| {speed_duration_s:g} s at 1 kHz, rosbags MCAP | {sp['messages']} | "
        f"{sp['wall_s']:.2f} s | {stages} | {100 * sp['stiffness_error']:.2f} % |\n"
    )
    if not args.quick and sp["wall_s"] > 5.0:
        failures.append(f"speed: {sp['wall_s']:.2f} s > 5 s")
    print(f"accuracy runs took {accuracy_s:.1f} s")
    print(
        "targets: " + ("all met" if not failures else "MISSED: " + "; ".join(failures))
        if not args.quick
        else "targets: not checked in --quick mode"
    )
    if args.json:
        args.json.write_text(
            json.dumps(
                {"accuracy": rows, "speed": sp, "failures": failures}, indent=2, default=str
            )
        )
    return 0 if not failures else 1


if __name__ == "__main__":
    sys.exit(main())
