"""Write the SYNTHETIC load-frame files under examples/lab/ (not measurements: curves of the
thesis's lab shape, for trying ``studsim lab`` and ``studsim plot --reference``).

    python examples/lab/make_synthetic.py

Each repeat is a ``specimen.dat`` as the thesis's load frame writes it (six header lines,
then time [s], angle [deg], torque [N.mm] at 100 Hz over a 60 degree turn at 1 deg/s):
a rise over the first ~2 s to a peak, then a slow decline, with repeat-to-repeat scatter
and sensor noise.  The peak and decline are set so that the repeats' mean curve has about
the average and maximum torque the thesis's App. D implies for round studs (113.6 / 391.7
N.mm, docs/validation-thesis.md); ``wedge`` is 30 % higher.  Deterministic (fixed seeds).
"""
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
DESIGNS = {"round": 1.0, "wedge": 1.3}


def curve(t, peak_Nmm, rng):
    rise = 1.0 - np.exp(-t / 0.45)
    fall = np.where(t > 1.5, np.exp(-(t - 1.5) / 6.5), 1.0) * 0.8 + 0.2
    return peak_Nmm * rise * fall + rng.normal(0.0, 4.0, len(t))


def main():
    t = np.arange(1, 6001) / 100.0
    for k, (name, factor) in enumerate(DESIGNS.items()):
        for rep in range(1, 4):
            rng = np.random.default_rng(100 * k + rep)
            peak = 385.0 * factor * (1 + rng.normal(0.0, 0.08))
            d = HERE / name / f"repeat{rep}"
            d.mkdir(parents=True, exist_ok=True)
            head = ["SYNTHETIC DATA: not a measurement (examples/lab/make_synthetic.py)", f"specimen: {name} studs, "
                    f"repeat {rep}", "test: rotation 60 deg at 1 deg/s", "rate: 100 Hz", "units: s, deg, N.mm",
                    "time,angle,torque"]
            rows = np.column_stack([t, t * 1.0, curve(t, peak, rng)])
            with open(d / "specimen.dat", "w") as fh:
                fh.write("\n".join(head) + "\n")
                np.savetxt(fh, rows, delimiter=",", fmt="%.4f")
    # a reference curve for `studsim plot --reference`: the round repeats' mean, every 0.1 s
    runs = [np.loadtxt(HERE / "round" / f"repeat{r}" / "specimen.dat", delimiter=",", skiprows=6) for r in (1, 2, 3)]
    mean = np.mean([r[:, 2] for r in runs], axis=0)[9::10]
    np.savetxt(HERE / "round_mean_synthetic.csv", np.column_stack([t[9::10], mean]), delimiter=",",
               header="time_s,torque_Nmm", comments="", fmt="%.4f")


if __name__ == "__main__":
    main()
