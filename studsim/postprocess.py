"""Post-processing as the thesis's Appendices D-G: zero-lag Butterworth filter, average and
maximum, push averages, slopes, and the lab-data reader.

* Filter: 3rd-order Butterworth low-pass at 20 Hz (section 4.1, App. D-G), applied forward and
  backward (scipy.signal.filtfilt) so it has no phase lag (the thesis's "filter, flip, then
  filter again").
* Rotation: average and maximum of the filtered torque over the rotation (App. F:
  ``sum(tor)/size``, ``max(abs(tor))``).
* Push: the maximum of the filtered force, and the average from the start up to the first
  negative value after the maximum (App. G: ``first_neg``).
* Slopes (Table 4.1): least-squares lines of the filtered signal over 0-2 s (initial
  ascending) and 2 s-end (descending).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy import signal, stats

from .errors import UserError

#: a rotation that starts with more than this on the studs [N·mm] starts jammed: the lowering left
#: grains pinched under the tips and the maximum is that jam being worked off
#: (docs/study-stud-shapes.md: the 4 mm runs' start torques split into two groups at about it)
JAM_THRESHOLD_NMM = 200.0


SHORT_PERIODS = 10.0  # a series shorter than this many filter periods is filtered with Gustafsson's method


def lowpass(x, fs_hz: float, cutoff_hz: float = 20.0, order: int = 3) -> np.ndarray:
    """Zero-phase Butterworth low-pass of ``x`` sampled at ``fs_hz``.

    A padded forward-backward filter starts from edge states that take a few filter
    periods (1 / cutoff) to fade: over a series shorter than that — a 2.58 m/s push lasts
    23 ms, half a period at 20 Hz — they decide the whole output (a ramp's mean came out
    38 % low, and a 4 ms smoke push's sign flipped).  Series shorter than
    ``SHORT_PERIODS`` periods are therefore filtered with Gustafsson's initial conditions
    (``scipy.signal.filtfilt(method="gust")``; Gustafsson 1996, IEEE Trans. Signal Process.
    44:988), which keep the mean and match the padded filter in the interior of a long
    series to ~1e-9 relative; longer series (the 60 s rotations) keep the padded filter."""
    x = np.asarray(x, dtype=float)
    if cutoff_hz >= 0.5 * fs_hz:
        return x.copy()
    if len(x) < SHORT_PERIODS * fs_hz / cutoff_hz:
        if len(x) < 2:
            return x.copy()
        b, a = signal.butter(order, cutoff_hz, btype="low", fs=fs_hz)
        return signal.filtfilt(b, a, x, method="gust")
    sos = signal.butter(order, cutoff_hz, btype="low", fs=fs_hz, output="sos")
    padlen = min(3 * (2 * len(sos) + 1), len(x) - 1)
    if padlen < 1:
        return x.copy()
    return signal.sosfiltfilt(sos, x, padlen=padlen)


def rotation_metrics(t_s, y) -> dict:
    """Average and maximum (of |y|) of a filtered torque series, as App. F."""
    y = np.asarray(y, float)
    return {"average": float(y.mean()), "maximum": float(np.abs(y).max()),
            "time_of_maximum_s": float(np.asarray(t_s)[int(np.argmax(np.abs(y)))])}


def push_metrics(t_s, y) -> dict:
    """Peak of the filtered resisting force y and the average of y from the push's start up
    to the first negative value after the peak (App. G).

    App. G's script takes ``max(abs(y))`` and then finds that value in y (``find(y ==
    max)``), which finds only a positive peak: where the largest |y| is negative (as the
    padded filter's edge states once made the start of a short push, see :func:`lowpass`)
    its index is empty and the script fails.  So the peak here is the largest
    resisting value, max(y), the same wherever the script works.  The script also uses the
    first negative's index counted from the peak as if counted from the start; here the
    window ends at that value itself."""
    y = np.asarray(y, float)
    k = int(np.argmax(y))
    neg = np.nonzero(y[k:] < 0)[0]
    end = k + int(neg[0]) + 1 if len(neg) else len(y)
    return {"average": float(y[:end].mean()), "maximum": float(y[k]),
            "time_of_maximum_s": float(np.asarray(t_s)[k]), "average_until_s": float(np.asarray(t_s)[end - 1])}


#: the trend's slope in :func:`end_value` is fitted over this many windows (fewer where the
#: series is shorter): an oscillation of the window's period tilts a line over N periods by
#: about 1 / N^2 of its amplitude at the end
END_TREND_WINDOWS = 3.0


def end_value(x, y, window) -> float:
    """:func:`end_trend`'s value."""
    return end_trend(x, y, window)[0]


def end_trend(x, y, window) -> tuple[float, float]:
    """(value, slope): the value of y's trend at the last x (x increasing; the units of y): the mean of y over
    the last ``window`` of x, carried to the last x along the slope of a least-squares line
    through the last :data:`END_TREND_WINDOWS` windows.

    The force on studs pressed into a bed of grains oscillates about its trend with the
    period of the grain layers the tips pass, about one grain diameter of travel (the
    lowering force's autocorrelation on 1 mm beds: +0.3 at a quarter diameter, -0.3 at half,
    docs/validation/graded-bed.md), so its last sample says where in that period the lowering
    stopped as much as what the bed holds.  The mean over one period removes the oscillation;
    a line over that period alone would not (a sine over one period tilts it by its own
    amplitude at the end).  With fewer than two samples in the window, the last sample (and a
    slope of nan)."""
    x = np.asarray(x, float)
    y = np.asarray(y, float)
    if len(x) == 0:
        return float("nan"), float("nan")
    m = x >= x[-1] - window
    if m.sum() < 2 or np.ptp(x[m]) == 0:
        return float(y[-1]), float("nan")
    t = x >= x[-1] - END_TREND_WINDOWS * window
    slope = float(np.polyfit(x[t], y[t], 1)[0])
    return float(y[m].mean() + slope * (x[-1] - x[m].mean())), slope


def second_half_drift(x, y) -> float:
    """How far y's trend moves over the second half of x (x increasing; the units of y): the
    slope of a least-squares line through the samples with x at or past the middle of x's span,
    times half that span.  Near zero when y has settled (a steady torque); a torque still
    rising at the end of a turn gives a drift of the order of its level.  A chaotic signal
    drifts by chance too: over a seed ensemble the mean drift and its standard error say
    whether a set-up settles (docs/validation/quick-steady.md).  nan with fewer than three
    samples in the half."""
    x = np.asarray(x, float)
    y = np.asarray(y, float)
    if len(x) < 2:
        return float("nan")
    mid = 0.5 * (x[0] + x[-1])
    h = x >= mid
    if h.sum() < 3 or np.ptp(x[h]) == 0:
        return float("nan")
    return float(np.polyfit(x[h], y[h], 1)[0] * (x[-1] - mid))


def slopes(t_s, y, split_s: float = 2.0) -> dict:
    """Initial ascending (t <= split) and descending (t > split) least-squares slopes [unit/s]."""
    t = np.asarray(t_s, float) - float(np.asarray(t_s)[0])
    y = np.asarray(y, float)
    out = {}
    a = t <= split_s
    if a.sum() >= 2:
        out["initial_slope_per_s"] = float(np.polyfit(t[a], y[a], 1)[0])
    b = t > split_s
    if b.sum() >= 2:
        out["descending_slope_per_s"] = float(np.polyfit(t[b], y[b], 1)[0])
    return out


# ----------------------------------------------------------------------------- lab data
def read_specimen(path: Path) -> np.ndarray:
    """A load-frame ``specimen.dat``: six header lines, then ``time [s], angle [deg], torque [N.mm]``
    comma-separated.  Returns an (n, 3) array with all-zero-time rows dropped (App. D)."""
    path = Path(path)
    if not path.exists():
        raise UserError(f"{path}: no such file")
    try:
        data = np.loadtxt(path, delimiter=",", skiprows=6, ndmin=2, usecols=(0, 1, 2))
    except ValueError as e:
        raise UserError(f"{path}: cannot read three comma-separated columns after 6 header lines: {e}") from None
    if data.shape[0] == 0:
        raise UserError(f"{path}: no data rows")
    return data[data[:, 0] != 0]


def process_lab_folder(folder: Path, cutoff_hz=20.0, order=3, angle_deg=60.0, shift_samples=100,
                       split_s=2.0) -> dict:
    """App. D/E for one folder of repeats (``*/specimen.dat`` or ``*.dat``).

    Each repeat: zero rows dropped, cut at the first sample with angle >= ``angle_deg`` (all
    repeats cut to the shortest), time shifted by the zero of a line fitted to the first
    ``shift_samples`` torques, filtered; then the repeats are averaged sample by sample and the
    average and maximum of that mean curve reported, with per-repeat figures and slopes.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise UserError(f"{folder}: no such folder")
    files_ = sorted(folder.glob("*/specimen.dat")) or sorted(folder.glob("*.dat"))
    if not files_:
        raise UserError(f"{folder}: no specimen.dat files (looked for */specimen.dat and *.dat)")
    runs = [read_specimen(f) for f in files_]
    cut = []
    for f, d in zip(files_, runs):
        idx = np.nonzero(d[:, 1] >= angle_deg)[0]
        cut.append(int(idx[0]) + 1 if len(idx) else len(d))
    n = min(cut)
    times, torques, per, angles = [], [], [], []
    for f, d in zip(files_, runs):
        t, q = d[:n, 0].copy(), d[:n, 2].copy()
        angles.append(d[:n, 1].copy())
        m = min(shift_samples, n)
        p = np.polyfit(t[:m], q[:m], 1)
        if p[0] != 0:
            t = t + p[1] / p[0]  # App. D: Time += P(2)/P(1)
        fs = 1.0 / (t[1] - t[0])
        qf = lowpass(q, fs, cutoff_hz, order)
        times.append(t)
        torques.append(qf)
        per.append({"file": str(f), **rotation_metrics(t, qf)})
    tm = np.mean(times, axis=0)
    qm = np.mean(torques, axis=0)
    avgs = np.array([p["average"] for p in per])
    maxs = np.array([p["maximum"] for p in per])
    return {"folder": str(folder), "repeats": len(files_), "samples": int(n),
            "average_torque_Nmm": float(qm.mean()), "maximum_torque_Nmm": float(qm.max()),
            "repeat_average_sd_Nmm": float(avgs.std(ddof=1)) if len(avgs) > 1 else 0.0,
            "repeat_maximum_sd_Nmm": float(maxs.std(ddof=1)) if len(maxs) > 1 else 0.0,
            **{k.replace("_per_s", "_Nmm_per_s"): v for k, v in slopes(tm - tm[0], qm, split_s).items()},
            # a file that says it is not a measurement (examples/lab/) marks the whole folder
            "synthetic": any(_says_synthetic(f) for f in files_),
            "per_repeat": per, "_time": tm, "_torque": qm, "_repeat_averages": avgs, "_repeat_maxima": maxs,
            "_torques": np.array(torques), "_angle_deg": np.mean(angles, axis=0)}


def _says_synthetic(path: Path) -> bool:
    try:
        with open(path, errors="replace") as fh:
            return any("SYNTHETIC" in fh.readline() for _ in range(3))
    except OSError:
        return False


def compare_folders(a: dict, b: dict) -> dict:
    """Two-sample t-test (Welch) between the repeat averages and the repeat maxima of two folders,
    as the thesis compares 17 mm and 19.05 mm depths."""
    ta = stats.ttest_ind(a["_repeat_averages"], b["_repeat_averages"], equal_var=False)
    tm = stats.ttest_ind(a["_repeat_maxima"], b["_repeat_maxima"], equal_var=False)
    return {"average": {"t": float(ta.statistic), "p": float(ta.pvalue)},
            "maximum": {"t": float(tm.statistic), "p": float(tm.pvalue)}}


def calibrate_density(rho1, value1, rho2, value2, target) -> float:
    """Density at which a torque that is linear in density between (rho1, value1) and
    (rho2, value2) reaches ``target`` (linear interpolation / extrapolation)."""
    if value2 == value1:
        raise UserError("calibrate: the two runs gave the same value; cannot interpolate")
    return float(rho1 + (target - value1) * (rho2 - rho1) / (value2 - value1))


def thesis_density_estimate(rho1, value1, rho2, value2, target) -> float:
    """The thesis's App. D estimate: the mean over the two runs of rho_k * target / value_k
    (each run scaled proportionally to the target)."""
    return float(0.5 * (target * rho1 / value1 + target * rho2 / value2))
