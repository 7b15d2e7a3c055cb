"""The peers behind one batch interface, for side-by-side runs: vqf, offline vqf, imufusion, ahrs.

Every runner takes (t, gyr rad/s, acc m/s², mag µT) arrays and returns (N, 4) quaternions sensor → ENU,
initialised from the data only; a magnetometer that is all NaN means none (6D: each peer's own 6D
variant). Peers that work in another earth frame are rotated into ENU here, once.
They come from the ``peers`` extra; :func:`available` says which are installed.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import numpy.typing as npt

from agof_viz import quaternion as qt
from agof_viz.core import STANDARD_GRAVITY
from agof_viz.filters.agof import AgofParams, agof_batch, enu_from

FloatArray = npt.NDArray[np.float64]
Runner = Callable[[FloatArray, FloatArray, FloatArray, FloatArray], FloatArray]

# NWU (x north, y west, z up: Madgwick's and Fusion's default) → ENU: +90° about up.
NWU_TO_ENU = enu_from("NWU")


def _period(t: FloatArray) -> float:
    return float(np.median(np.diff(t)))


def _contiguous(*arrays: FloatArray) -> list[FloatArray]:
    return [np.ascontiguousarray(a, dtype=np.float64) for a in arrays]


def has_mag(mag: FloatArray | None) -> bool:
    """Whether a magnetometer array holds any reading (all NaN: a 6D recording)."""
    return mag is not None and bool(np.isfinite(mag).any())


def run_agof(params: AgofParams) -> Runner:
    def run(t: FloatArray, gyr: FloatArray, acc: FloatArray, mag: FloatArray) -> FloatArray:
        return agof_batch(t, gyr, acc, mag, params).quat

    return run


def vqf_batch(t: FloatArray, gyr: FloatArray, acc: FloatArray, mag: FloatArray) -> dict[str, FloatArray]:
    """Everything ``VQF.updateBatch`` returns (quat9D in ENU, bias in rad/s, magDistDetected, …), so a
    diagnosis can set vqf's internal states beside AGOF's."""
    from vqf import VQF

    g, a, m = _contiguous(gyr, acc, mag)
    out = VQF(_period(t)).updateBatch(g, a, m) if has_mag(mag) else VQF(_period(t)).updateBatch(g, a)
    return {k: np.asarray(v) for k, v in out.items()}


def run_vqf(t: FloatArray, gyr: FloatArray, acc: FloatArray, mag: FloatArray) -> FloatArray:
    return vqf_batch(t, gyr, acc, mag)["quat9D" if has_mag(mag) else "quat6D"]


def run_vqf_offline(t: FloatArray, gyr: FloatArray, acc: FloatArray, mag: FloatArray) -> FloatArray:
    from vqf import offlineVQF

    g, a, m = _contiguous(gyr, acc, mag)
    if not has_mag(mag):
        return np.asarray(offlineVQF(g, a, None, _period(t))["quat6D"])
    return np.asarray(offlineVQF(g, a, m, _period(t))["quat9D"])


def run_imufusion(t: FloatArray, gyr: FloatArray, acc: FloatArray, mag: FloatArray,
                  gyr_range_dps: float = 2000.0) -> FloatArray:
    """x-io Fusion with the settings BROAD's peers table used (gain 0.1, rejection and bias on); its
    NWU output rotated into ENU (its ``convention`` setting is ignored in 1.3.3). ``gyr_range_dps``:
    Fusion's gyroscope range (°/s), above which it starts its own recovery."""
    import imufusion

    rate = 1.0 / _period(t)
    settings = imufusion.AhrsSettings()
    settings.gain = 0.1
    settings.gyroscope_range = gyr_range_dps
    settings.acceleration_rejection = 10.0
    settings.magnetic_rejection = 10.0
    settings.rejection_timeout = round(5 * rate)
    settings.sample_rate = round(rate)
    ahrs = imufusion.Ahrs()
    ahrs.set_settings(settings)
    bias = imufusion.Bias()
    bias_settings = imufusion.BiasSettings()
    bias_settings.sample_rate = round(rate)
    bias.set_settings(bias_settings)
    g_deg = np.ascontiguousarray(np.degrees(gyr))
    a_g = np.ascontiguousarray(acc / STANDARD_GRAVITY)
    m = np.ascontiguousarray(mag)
    out = np.empty((t.shape[0], 4))
    nine = has_mag(mag)
    for i in range(t.shape[0]):
        if nine:
            ahrs.update(bias.update(g_deg[i]), a_g[i], m[i])
        else:
            ahrs.update_no_magnetometer(bias.update(g_deg[i]), a_g[i])
        out[i] = ahrs.get_quaternion()
    return qt.multiply(NWU_TO_ENU, out)


def _ahrs(kind: str, nwu: bool) -> Runner:
    """ahrs 0.4 filters; its Madgwick works in NWU, its Mahony already in ENU (checked on BROAD)."""
    def run(t: FloatArray, gyr: FloatArray, acc: FloatArray, mag: FloatArray) -> FloatArray:
        import ahrs.filters

        cls = getattr(ahrs.filters, kind)
        m = mag if has_mag(mag) else None
        q = np.asarray(cls(gyr=gyr, acc=acc, mag=m, frequency=1.0 / _period(t)).Q)
        return qt.multiply(NWU_TO_ENU, q) if nwu else q

    return run


RUNNERS: dict[str, tuple[str, Runner]] = {
    "agof-paper": ("agof_viz", run_agof(AgofParams.paper())),
    "agof": ("agof_viz", run_agof(AgofParams.recommended())),
    "vqf": ("vqf", run_vqf),
    "vqf-offline": ("vqf", run_vqf_offline),
    "imufusion": ("imufusion", run_imufusion),
    "madgwick": ("ahrs", _ahrs("Madgwick", nwu=True)),
    "mahony": ("ahrs", _ahrs("Mahony", nwu=False)),
}
"""name → (the module it needs, runner)."""


def available(name: str) -> bool:
    """Whether the package behind ``name`` is installed."""
    import importlib.util

    module = RUNNERS[name][0]
    return importlib.util.find_spec(module) is not None
