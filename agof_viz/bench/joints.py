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

Speed: µs per sample pair of each method's whole run, same run."""

from __future__ import annotations

import argparse
import json
import time
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np
import numpy.typing as npt

from agof_viz.bench import dfjimu
from agof_viz.filters import peers
from agof_viz.joints import track_pair
from agof_viz.sources.files import JointTrial, read_joint_trial

FloatArray = npt.NDArray[np.float64]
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
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))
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
