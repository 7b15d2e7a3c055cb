"""Two sensors joined by a joint: the relative orientation of sensor 2 in sensor 1 on the dfjimu recordings.

Per file and mean, RMSE in degrees after 5 s (the data's README metric), every method in one run:

* ``track_pair`` (:mod:`agof_viz.joints`, 6D): the relative orientation from the joint itself (its
  centre's acceleration, the fitted axes of a hinge or an elbow), nothing given: no axes, no lever arms,
  no alignment;
* AGOF and vqf per sensor, 6D, each heading aligned once to the reference at 5 s (an oracle the joint
  methods do not get);
* MEKF-acc (Weygers & Kok 2020, the ``dfjimu`` package, optional) given the rig's lever arms, as its
  authors run it, and with its own lever-arm estimate;
* qmt's ``headingCorrection`` (Laidig, Lehmann, Bégin and Seel; the ``qmt`` package, optional) on vqf 6D
  per sensor, given the joint's true axes (fitted on the reference), for the hinge and the elbow.

Speed: µs per sample pair of each method's whole run, same run; ``track_pair`` is run once on the first
minute of the first file beforehand, untimed, so that loading its compiled kernels (numba's cache) is not
counted.

The dfjimu rig has no magnetometers, so a second table compares the methods with them on the simulator's
arm (``sim://arm``, 120 s; the truth is the simulator's): in a clean field, and with a magnet lying near
the forearm (a dipole: the field differs between the two sensors and changes with the arm's pose), the
magnetometers in arbitrary units (×1000): ``track_pair`` 9D and 6D, AGOF and vqf 9D per sensor, aligned
at 5 s."""

from __future__ import annotations

import argparse
import json
import time
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np
import numpy.typing as npt

from agof_viz import quaternion as qt
from agof_viz.bench import dfjimu
from agof_viz.filters import peers
from agof_viz.filters.agof import AgofParams, agof_batch
from agof_viz.joints import PairResult, track_pair, unit_free
from agof_viz.recordings.raw import JointTrial, read_joint_trial

FloatArray = npt.NDArray[np.float64]
TARGET_US = 5.0
"""µs per sample pair that ``track_pair`` may take offline (issue 19)."""
Method = Callable[[JointTrial], tuple[FloatArray, FloatArray]]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", type=Path, default=None, help="folder of dfjimu recordings (.mat)")
    parser.add_argument("--json", metavar="FILE", help="write {method: {recording: RMSE}} in degrees")
    parser.add_argument("--plot", type=Path, metavar="FILE.png",
                        help="error over time per method for one recording (plot extra)")
    parser.add_argument("--plot-file", metavar="NAME", default="data_2D_07", help="the recording to plot")


def _aligned(run: Callable[[FloatArray, FloatArray, FloatArray, FloatArray], FloatArray]) -> Method:
    def method(trial: JointTrial) -> tuple[FloatArray, FloatArray]:
        q1, q2 = (run(s.t, s.gyr, s.acc, s.mag) for s in trial.sensors)
        i0 = int(np.searchsorted(trial.sensors[0].t, dfjimu.ALIGN_AT))
        return (dfjimu.heading_aligned(q1, trial.sensors[0].truth, i0),  # type: ignore[arg-type]
                dfjimu.heading_aligned(q2, trial.sensors[1].truth, i0))  # type: ignore[arg-type]
    return method


def _track_pair(trial: JointTrial) -> tuple[FloatArray, FloatArray]:
    s1, s2 = trial.sensors
    joint = f"{max(trial.dof, 1)}d"
    r = track_pair(s1.t, s1.gyr, s1.acc, None, s2.gyr, s2.acc, None, joint=joint)  # type: ignore[arg-type]
    return r.quat1, r.quat2


def _mekf(given_levers: bool) -> Method:
    def method(trial: JointTrial) -> tuple[FloatArray, FloatArray]:
        import dfjimu as mekf

        s1, s2 = trial.sensors
        r1 = r2 = None
        if given_levers and trial.levers is not None:  # dfjimu's point from the joint centre to the sensor
            r1, r2 = -trial.levers[0], -trial.levers[1]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            q1, q2 = mekf.mekf_acc(s1.gyr, s2.gyr, s1.acc, s2.acc, r1=r1, r2=r2, Fs=trial.rate,
                                   q_init=np.array([1.0, 0.0, 0.0, 0.0]))
        return np.asarray(q1, float), np.asarray(q2, float)
    return method


def true_axes(trial: JointTrial) -> FloatArray | None:
    """The joint's axes from the reference, as qmt's heading correction takes them: a hinge's (3,) in
    sensor 1, an elbow's rows j₁ (sensor 1) and j₂ (sensor 2); a ball joint's the identity (its default
    Euler convention, 'xyz' over ± π)."""
    from agof_viz import quaternion as qt
    from agof_viz.joints import fit_axes

    dof = trial.dof
    if dof not in (1, 2):
        return np.eye(3)
    s1, s2 = trial.sensors
    ok = np.all(np.isfinite(s1.truth), axis=1) & np.all(np.isfinite(s2.truth), axis=1)  # type: ignore[arg-type]
    rel = qt.multiply(qt.conjugate(s1.truth[ok]), s2.truth[ok])  # type: ignore[index]
    fit = fit_axes(rel[::2], s1.gyr[ok][::2], s2.gyr[ok][::2], dof)
    if fit is None or not np.all(np.isfinite(fit[0])):
        return None
    return fit[0] if dof == 1 else np.vstack([fit[0], fit[1]])


def _qmt(trial: JointTrial) -> tuple[FloatArray, FloatArray]:
    """qmt's ``headingCorrection`` (Laidig et al.) on vqf 6D per sensor, given the true axes (its default
    settings, causal: a backward window); NaN where the axes could not be fitted on the reference."""
    import qmt

    s1, s2 = trial.sensors
    q1, q2 = (peers.run_vqf(s.t, s.gyr, s.acc, None) for s in trial.sensors)
    axes = true_axes(trial)
    if axes is None:
        return q1, np.full_like(q2, np.nan)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        info = {"convention": "xyz", "angle_ranges": np.tile([-np.pi, np.pi], (3, 1))}  # its defaults
        out = qmt.headingCorrection(s1.gyr, s2.gyr, q1, q2, s1.t, axes, info)
    return q1, np.asarray(out[0], float)


def methods() -> dict[str, Method]:
    """The methods compared, by name; peers only where installed."""
    import importlib.util

    out: dict[str, Method] = {"track_pair 6D": _track_pair,
                              "agof aligned": _aligned(peers.RUNNERS["agof"][1])}
    if peers.available("vqf"):
        out["vqf aligned"] = _aligned(peers.run_vqf)
    if peers.available("vqf") and importlib.util.find_spec("qmt") is not None:
        out["qmt heading corr. (axes given)"] = _qmt
    if importlib.util.find_spec("dfjimu") is not None:
        out["MEKF-acc (levers given)"] = _mekf(True)
        out["MEKF-acc (levers estimated)"] = _mekf(False)
    return out


MAG_CASES = {"clean field, seed 1": (1, 0.0), "magnet, seed 1": (1, 200.0), "magnet, seed 2": (2, 200.0)}
"""Simulator cases: the seed and the field (µT) the magnet adds at the forearm sensor 15 cm from it."""
MAG_SECONDS = 120.0
MAG_UNITS = 1000.0
"""The magnetometers' readings are scaled by this (arbitrary units)."""


def magnetometer_table() -> tuple[dict[str, dict[str, float]], dict[str, float]]:
    """The simulator cases of :data:`MAG_CASES`: per method and case the relative-orientation RMSE after
    5 s (degrees), and per method the µs per sample pair."""
    from agof_viz.sources.simulator import Simulator

    def aligned(run: Callable[..., FloatArray]) -> Callable[..., tuple[FloatArray, FloatArray]]:
        def method(t: FloatArray, gyr: FloatArray, acc: FloatArray, mag: FloatArray,
                   truth: FloatArray) -> tuple[FloatArray, FloatArray]:
            i0 = int(np.searchsorted(t, dfjimu.ALIGN_AT))
            q1, q2 = (dfjimu.heading_aligned(run(t, gyr[k], acc[k], mag[k]), truth[k], i0) for k in (0, 1))
            return q1, q2
        return method

    params = unit_free(AgofParams())
    chosen: dict[str, Callable[..., tuple[FloatArray, FloatArray]]] = {
        "track_pair 9D": lambda t, g, a, m, _: _quats(track_pair(t, g[0], a[0], m[0], g[1], a[1], m[1])),
        "track_pair 6D": lambda t, g, a, m, _: _quats(track_pair(t, g[0], a[0], None, g[1], a[1], None)),
        "agof 9D aligned": aligned(lambda t, g, a, m: agof_batch(t, g, a, m, params).quat),
    }
    if peers.available("vqf"):
        chosen["vqf 9D aligned"] = aligned(peers.run_vqf)
    results: dict[str, dict[str, float]] = {n: {} for n in chosen}
    seconds = dict.fromkeys(chosen, 0.0)
    samples = 0
    for case, (seed, magnet) in MAG_CASES.items():
        rec = Simulator(seed=seed, magnet=magnet, magnet_distance=0.15).generate(MAG_SECONDS)
        samples += rec.t.size
        rel = qt.multiply(qt.conjugate(rec.sensor_quat[0]), rec.sensor_quat[1])
        for name, method in chosen.items():
            start = time.perf_counter()
            q1, q2 = method(rec.t, rec.gyr, rec.acc, rec.mag * MAG_UNITS, rec.sensor_quat)
            seconds[name] += time.perf_counter() - start
            err = np.degrees(qt.angle_between(qt.multiply(qt.conjugate(q1), q2), rel))
            results[name][case] = dfjimu.rmse(err[rec.t > dfjimu.ALIGN_AT])
    return results, {n: seconds[n] / samples * 1e6 for n in chosen}


def _quats(r: PairResult) -> tuple[FloatArray, FloatArray]:
    return r.quat1, r.quat2


def run(args: argparse.Namespace) -> int:
    folder = args.data or dfjimu.default_dfjimu()
    files = dfjimu.joint_files(folder)
    if not files:
        print(f"no dfjimu recordings found in {folder} (give --data DIR)")
        return 1
    chosen = methods()
    results: dict[str, dict[str, float]] = {n: {} for n in chosen}
    seconds = dict.fromkeys(chosen, 0.0)
    samples = 0
    traces: dict[str, FloatArray] = {}
    plot_t: FloatArray | None = None
    warm = read_joint_trial(files[0])
    s1, s2 = warm.sensors
    k = int(np.searchsorted(s1.t, s1.t[0] + 60.0))
    track_pair(s1.t[:k], s1.gyr[:k], s1.acc[:k], None, s2.gyr[:k], s2.acc[:k], None, joint="2d")
    for path in files:
        trial = read_joint_trial(path)
        samples += trial.sensors[0].t.shape[0]
        for name, method in chosen.items():
            start = time.perf_counter()
            q1, q2 = method(trial)
            seconds[name] += time.perf_counter() - start
            err = dfjimu.relative_errors(trial, q1, q2, align=False)  # the aligned methods align themselves
            results[name][trial.name] = dfjimu.rmse(err)
            if trial.name == args.plot_file:
                traces[name], plot_t = err, trial.sensors[0].t
    speed = "".join(f"{seconds[n] / samples * 1e6:28.2f}" for n in chosen)
    dfjimu.print_table(f"\nRelative orientation of sensor 2 in sensor 1, RMSE after {dfjimu.ALIGN_AT:g} s "
                       f"(degrees), {folder}", results, 28, {"µs/sample pair": speed})
    print("  (aligned: each sensor's heading set to the reference at 5 s; track_pair and MEKF-acc get no "
          "alignment, MEKF-acc starts both sensors at the same orientation, as the rig does)")
    pair_us = seconds["track_pair 6D"] / samples * 1e6
    print(f"  track_pair 6D: {pair_us:.2f} µs per sample pair (both filters and the tracker), target ≤ "
          f"{TARGET_US:g}: {'ok' if pair_us <= TARGET_US else 'MISSED'}; "
          + ", ".join(f"{n}: {seconds[n] / samples * 1e6:.2f}" for n in chosen if n != "track_pair 6D"))
    mag, mag_speed = magnetometer_table()
    dfjimu.print_table(f"\nWith magnetometers (×{MAG_UNITS:g}, arbitrary units), the simulator's arm, "
                       f"{MAG_SECONDS:g} s, RMSE after {dfjimu.ALIGN_AT:g} s (degrees)", mag, 28,
                       {"µs/sample pair": "".join(f"{v:28.2f}" for v in mag_speed.values())})
    if args.json:
        Path(args.json).write_text(json.dumps({**results, **{f"{k} (simulator)": v for k, v in mag.items()}},
                                              indent=2))
    if args.plot and plot_t is not None:
        from agof_viz.bench.accuracy import new_figure

        fig = new_figure(12.0, 5.0)
        ax = fig.subplots()
        for name, err in traces.items():
            ax.plot(plot_t, err, lw=0.8, label=f"{name} ({results[name][args.plot_file]:.2f}°)")
        ax.set_xlabel("time (s)")
        ax.set_ylabel("relative orientation error (°)")
        ax.set_title(f"{args.plot_file}: error over time")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        fig.savefig(args.plot)
        print(f"plot written to {args.plot}")
    return 0
