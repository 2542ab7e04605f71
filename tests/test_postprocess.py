"""Post-processing on signals with known answers."""
import numpy as np
import pytest

from studsim import postprocess as pp


def test_lowpass_removes_noise_without_phase_lag():
    fs = 1000.0
    t = np.arange(0, 10, 1 / fs)
    clean = 100 * np.sin(2 * np.pi * 0.5 * t)
    noisy = clean + 20 * np.sin(2 * np.pi * 150 * t) + np.random.default_rng(0).normal(0, 5, t.size)
    f = pp.lowpass(noisy, fs, 20.0, 3)
    core = slice(500, -500)
    assert np.sqrt(np.mean((f[core] - clean[core]) ** 2)) < 1.5
    # zero lag: a smooth pulse plus high-frequency noise keeps its peak where it was
    pulse = np.exp(-((t - 3.0) / 0.2) ** 2)
    g = pp.lowpass(pulse + 0.2 * np.sin(2 * np.pi * 180 * t), fs, 20.0, 3)
    assert abs(t[np.argmax(g)] - 3.0) < 1.5 / fs


def test_lowpass_gain_at_cutoff_is_butterworth():
    fs = 2000.0
    t = np.arange(0, 20, 1 / fs)
    x = np.sin(2 * np.pi * 20.0 * t)
    y = pp.lowpass(x, fs, 20.0, 3)
    # filtfilt squares the magnitude response: |H(fc)|^2 = 1/2
    amp = np.sqrt(2) * np.std(y[4000:-4000])
    assert amp == pytest.approx(0.5, rel=0.02)


def test_rotation_metrics_on_a_ramp():
    t = np.linspace(0, 60, 6001)
    y = 10 * t
    m = pp.rotation_metrics(t, y)
    assert m["average"] == pytest.approx(300.0)
    assert m["maximum"] == pytest.approx(600.0)
    s = pp.slopes(t, np.where(t <= 2, 30 * t, 60 - 0.5 * (t - 2)), 2.0)
    assert s["initial_slope_per_s"] == pytest.approx(30.0)
    assert s["descending_slope_per_s"] == pytest.approx(-0.5)


def test_push_average_stops_at_first_negative_after_maximum():
    t = np.linspace(0, 1, 1001)
    y = np.where(t < 0.5, 100 * t, 50 - 200 * (t - 0.5))  # peak 50 at 0.5, crosses 0 at 0.75
    m = pp.push_metrics(t, y)
    assert m["maximum"] == pytest.approx(50.0, rel=1e-3)
    assert m["average_until_s"] == pytest.approx(0.751, abs=2e-3)
    k = np.nonzero(t > 0.75)[0][0] + 1
    assert m["average"] == pytest.approx(y[:k].mean())


def test_lowpass_of_a_series_shorter_than_the_filter_keeps_its_mean():
    """A push lasts less than one period of the 20 Hz filter: the filtered series keeps the
    raw mean (within 1 %) and its sign, and a long series is filtered as before."""
    fs = 1 / 3.1e-5
    rng = np.random.default_rng(0)
    for n in (125, 750):  # 4 ms (a smoke push) and 23 ms (a thesis push)
        x = np.linspace(19, 125, n) + rng.normal(0, 10, n)
        y = pp.lowpass(x, fs, 20.0, 3)
        assert abs(y.mean() - x.mean()) < 0.01 * x.mean() and y.min() > 0
    t = np.arange(200_000) / 4000.0
    x = 100 + 50 * np.sin(2 * np.pi * 0.3 * t) + rng.normal(0, 30, t.size)
    y = pp.lowpass(x, 4000.0, 20.0, 3)
    assert abs(y.mean() - x.mean()) < 1e-3 * x.mean()
    assert np.abs(y - (100 + 50 * np.sin(2 * np.pi * 0.3 * t)))[1000:-1000].max() < 20.0  # raw noise: +-120


def test_push_peak_is_the_largest_resisting_force_not_a_negative_spike():
    """A negative excursion larger than the resisting peak at the push's start is not the
    peak: the window runs to the first negative after the positive peak, as App. G's
    script (which finds only positive peaks) does where it works."""
    t = np.linspace(0, 1, 1001)
    y = np.where(t < 0.5, 100 * t, 50 - 200 * (t - 0.5))
    y[0:3] = -120.0
    m = pp.push_metrics(t, y)
    assert m["maximum"] == pytest.approx(50.0, rel=1e-3)
    assert m["time_of_maximum_s"] == pytest.approx(0.5, abs=2e-3)
    assert m["average_until_s"] == pytest.approx(0.751, abs=2e-3)
    k = np.nonzero(t > 0.75)[0][0] + 1
    assert m["average"] == pytest.approx(y[:k].mean())


def _write_specimen(path, t0_shift, slope, plateau, rng, n=8000, dt=0.01):
    t = np.arange(1, n + 1) * dt
    angle = t * 1.0  # 1 deg/s
    torque = np.minimum(slope * (t + t0_shift), plateau) + rng.normal(0, 2, n)
    torque = np.maximum(torque, 0)
    rows = np.column_stack([t, angle, torque])
    rows = np.vstack([np.zeros((3, 3)), rows])  # leading all-zero rows, dropped by the reader
    path.parent.mkdir(parents=True, exist_ok=True)
    header = "\n".join(["load frame export", "test", "rate 100 Hz", "", "columns", "time,angle,torque"])
    np.savetxt(path, rows, delimiter=",", header=header, comments="", fmt="%.6f")


def test_lab_folder_reader_and_t_test(tmp_path):
    rng = np.random.default_rng(1)
    for k in range(5):
        _write_specimen(tmp_path / "a" / f"run_{k}" / "specimen.dat", 0.1 * k, 40.0, 200.0 + 5 * k, rng)
        _write_specimen(tmp_path / "b" / f"run_{k}" / "specimen.dat", 0.05 * k, 40.0, 300.0 + 5 * k, rng)
    a = pp.process_lab_folder(tmp_path / "a")
    b = pp.process_lab_folder(tmp_path / "b")
    assert a["repeats"] == 5
    # cut at 60 deg: 60 s at 1 deg/s, 100 Hz
    assert a["samples"] == 6000
    # plateaus 200..220 -> the mean curve reaches about 210
    assert a["maximum_torque_Nmm"] == pytest.approx(210, abs=8)
    # time-shifted repeats line up: initial slope close to the 40 N.mm/s used
    assert a["initial_slope_Nmm_per_s"] == pytest.approx(40, rel=0.15)
    c = pp.compare_folders(a, b)
    assert c["average"]["p"] < 1e-3
    aa = pp.compare_folders(a, a)
    assert aa["average"]["p"] > 0.99


def test_lab_reader_bad_file(tmp_path):
    from studsim.errors import UserError
    p = tmp_path / "x" / "specimen.dat"
    p.parent.mkdir()
    p.write_text("h\nh\nh\nh\nh\nh\n1,2\n")
    with pytest.raises(UserError, match="specimen.dat"):
        pp.process_lab_folder(tmp_path / "x")


def test_density_calibration_linear():
    # torque linear in density: T = 0.013 rho + 1
    rho = pp.calibrate_density(1522, 0.013 * 1522 + 1, 15220, 0.013 * 15220 + 1, 0.013 * 9000 + 1)
    assert rho == pytest.approx(9000)
    # the thesis's App. D estimate with its own numbers and a lab target
    est = pp.thesis_density_estimate(15220, 201.255, 1522, 16.251, 127.0)
    assert est == pytest.approx(0.5 * (127 * 15220 / 201.255 + 127 * 1522 / 16.251))


def _runs(noise_Nmm, n_low=5, n_high=5):
    """Runs whose torques are 0.01 rho N.mm (average) and 0.03 rho (maximum) with a symmetric
    spread of +-noise at each density (1522 and 15220 kg/m3), seeds 1..n."""
    out = []
    for rho, n in ((1522.0, n_low), (15220.0, n_high)):
        for i in range(n):
            e = noise_Nmm * (-1) ** i * (1 + i % 3) / 2
            out.append({"density_kg_m3": rho, "seed": i + 1, "average_torque_Nmm": 0.01 * rho + e,
                        "maximum_torque_Nmm": 0.03 * rho + 3 * e})
    return out


def test_calibration_interval_covers_the_density_and_scales_with_the_seed_spread():
    from studsim.studies.calibrate import calibration_from_runs
    widths = []
    for noise in (1.0, 2.0):
        res, _ = calibration_from_runs(_runs(noise), [1522.0, 15220.0], 113.6, 340.8)
        b = res["bootstrap"]
        lo, hi = b["density_for_average_kg_m3"]["ci95"]
        assert lo < 11360.0 < hi                       # the exact line's answer
        assert lo <= res["density_for_average_kg_m3"] <= hi
        assert b["fixed_densities_kg_m3"] == []
        widths.append(hi - lo)
    # at small spread the interval is close to linear in it
    assert 1.7 < widths[1] / widths[0] < 2.3


def test_calibration_holds_a_single_run_fixed_and_says_so():
    from studsim.studies.calibrate import calibration_from_runs
    res, _ = calibration_from_runs(_runs(2.0, n_high=1), [1522.0, 15220.0], 113.6, 340.8)
    b = res["bootstrap"]
    assert b["fixed_densities_kg_m3"] == [15220.0] and "held fixed" in b["method"]
    lo, hi = b["density_to_use_kg_m3"]["ci95"]
    assert lo < res["density_to_use_kg_m3"] < hi
    # without spread at the resampled density there is nothing left to vary
    res, _ = calibration_from_runs(_runs(0.0, n_high=1), [1522.0, 15220.0], 113.6, 340.8)
    lo, hi = res["bootstrap"]["density_for_average_kg_m3"]["ci95"]
    assert hi - lo == pytest.approx(0.0, abs=1e-6)
    # one run at each density: no interval
    res, _ = calibration_from_runs(_runs(2.0, n_low=1, n_high=1), [1522.0, 15220.0], 113.6, 340.8)
    assert res["bootstrap"] is None


def test_shape_rows_keep_designs_of_other_layouts_apart():
    """3 round studs on the ring and 4 round studs in a layout are two designs (each compared
    with round on its own layout), with the seeds' values and the standard error kept."""
    from studsim.io.plots import shape_rows
    ring = {"count": 3, "ring_radius_m": 0.02}
    four = {"count": 4, "ring_radius_m": None}
    mk = lambda shape, studs, a: {"kind": "rotation", "shape": shape, "studs": studs, "average_torque_Nmm": a,
                                  "maximum_torque_Nmm": 2 * a}
    rows, kind = shape_rows([mk("round", ring, 10.0), mk("round", ring, 12.0), mk("round", four, 20.0),
                             mk("round", four, 22.0), mk("hex", four, 42.0), mk("hex", four, 44.0)])
    by = {r["design"]: r for r in rows}
    assert kind == "torque_Nmm" and sorted(by) == ["hex (4, layout)", "round (3, ring 20 mm)", "round (4, layout)"]
    assert by["round (3, ring 20 mm)"]["average_values"] == [10.0, 12.0]
    assert by["round (4, layout)"]["average_se"] == pytest.approx(1.0)
    assert by["hex (4, layout)"]["average_vs_round_percent"] == pytest.approx(100 * (43 / 21 - 1))


def test_end_value_averages_the_grain_layers_out_and_keeps_the_trend():
    # a force rising 1 N/mm with a layer oscillation of one grain diameter's period (2 mm) and
    # 0.5 N: the last sample depends on the oscillation's phase, the line over one period does not
    from studsim.postprocess import end_value
    x = np.linspace(0.0, 17.0, 4001)
    ends = []
    for phase in np.linspace(0, 2 * np.pi, 7)[:-1]:
        y = 1.0 * x + 0.5 * np.sin(2 * np.pi * x / 2.0 + phase)
        ends.append((y[-1], end_value(x, y, 2.0)))
    last, fit = np.array(ends).T
    assert np.ptp(last) > 0.8  # the last sample swings with the phase
    assert np.ptp(fit) < 0.15 * np.ptp(last) and np.all(np.abs(fit - 17.0) < 0.06)
    # a straight line is returned exactly; a window holding one sample gives that sample
    assert end_value(x, 3.0 * x + 1.0, 2.0) == pytest.approx(52.0)
    assert end_value([0.0, 1.0], [5.0, 7.0], 0.5) == 7.0


def test_second_half_drift_tells_a_settled_torque_from_a_rising_one():
    x = np.linspace(0.0, 60.0, 1201)                      # degrees of the turn
    rng = np.random.default_rng(3)
    settled = 40.0 * (1.0 - np.exp(-x / 1.5)) + 2.0 * np.sin(x * 2.1) + rng.normal(0.0, 0.5, x.size)
    assert abs(pp.second_half_drift(x, settled)) < 1.0
    rising = 3.0 * x                                      # 3 N.mm/deg: 90 N.mm more over 30 deg
    assert pp.second_half_drift(x, rising) == pytest.approx(90.0, rel=1e-9)
    # only the second half counts: a ramp that stops at the middle has settled
    ramp_then_flat = np.minimum(x, 30.0)
    assert abs(pp.second_half_drift(x, ramp_then_flat)) < 1e-9
    assert np.isnan(pp.second_half_drift(x[:3], rising[:3]))
