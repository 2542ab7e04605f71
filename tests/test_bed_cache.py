"""The settled-bed cache: a run from a cached bed gives the same numbers to the bit as one
that built its own, the key separates what changes the bed from what does not, and a
damaged cache file is rebuilt."""
import json

import pytest

import studsim
from studsim import bed_cache

from .test_cases import CASES, SMOKE

SETS = [*SMOKE, "record.field_interval_s=0", "solver.threads=1"]


@pytest.fixture()
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("STUDSIM_CACHE", str(tmp_path / "cache"))
    return tmp_path / "cache" / "beds"


def _run(out, extra=()):
    return studsim.run(CASES / "infill-rotation", [*SETS, *extra], out, progress=False)


def test_a_cached_bed_gives_the_same_run_to_the_bit(cache, tmp_path):
    own = _run(tmp_path / "own", ["solver.bed_cache=false"])
    assert not cache.exists()
    first = _run(tmp_path / "first")
    assert len(list(cache.glob("bed-*.npz"))) == 1 and not first.summary["bed_from_cache"]
    second = _run(tmp_path / "second")
    assert second.summary["bed_from_cache"]
    for r in (first, second):
        assert (r.out / "timeseries.csv").read_bytes() == (own.out / "timeseries.csv").read_bytes()
        for k in ("average_torque_Nmm", "maximum_torque_Nmm", "bed_top_m", "bed_packing_fraction", "spheres",
                  "settle_steps"):
            assert r.summary[k] == own.summary[k]


def test_the_key_follows_the_bed_not_the_protocol(cache, tmp_path):
    from studsim.runner import resolve
    cfg, _ = resolve(CASES / "infill-rotation", SETS)
    k = bed_cache.key(cfg)
    for change, same in ((["protocol.rotation_deg=2"], True), (["studs.shape=\"hex\""], True),
                         (["solver.threads=2"], True), (["solver.seed=2"], False),
                         (["materials.infill.density_kg_m3=1522"], False), (["bed.radius_m=0.003"], False),
                         (["solver.settle_steps_max=400"], False)):
        c2, _ = resolve(CASES / "infill-rotation", [*SETS, *change])
        assert (bed_cache.key(c2) == k) is same, change


def test_a_damaged_cache_file_is_rebuilt(cache, tmp_path, caplog):
    first = _run(tmp_path / "a")
    (f,) = cache.glob("bed-*.npz")
    f.write_bytes(f.read_bytes()[:100])
    again = _run(tmp_path / "b")
    assert not again.summary["bed_from_cache"] and "unreadable" in caplog.text
    assert again.summary["average_torque_Nmm"] == first.summary["average_torque_Nmm"]
    assert json.loads((again.out / "summary.json").read_text())["bed_from_cache"] is False
    assert _run(tmp_path / "c").summary["bed_from_cache"]  # the rebuilt file serves the next run


def test_a_changed_cache_file_is_caught_and_rebuilt(cache, tmp_path, caplog):
    """A cached bed with one sphere moved 2 mm (a valid file, the zip's CRCs rewritten): its
    checksum does not match, the bed is built again and the run is the one it would have been."""
    import numpy as np
    first = _run(tmp_path / "a")
    (f,) = cache.glob("bed-*.npz")
    d = dict(np.load(f))
    d["scene.pos"] = d["scene.pos"].copy()
    d["scene.pos"][0, 0] += 0.002
    np.savez(f, **d)
    again = _run(tmp_path / "b")
    assert not again.summary["bed_from_cache"] and "checksum does not match" in caplog.text
    assert again.summary["average_torque_Nmm"] == first.summary["average_torque_Nmm"]


def test_another_beds_file_under_this_key_is_caught(cache, tmp_path, caplog):
    """Seed 2's cached bed copied over seed 1's (a whole, valid file with a matching checksum,
    the wrong bed): the key inside it is not its name's, so seed 1's bed is built again and the
    run is seed 1's."""
    import shutil
    first = _run(tmp_path / "a")
    (f1,) = cache.glob("bed-*.npz")
    _run(tmp_path / "b", ["solver.seed=2"])
    (f2,) = [p for p in cache.glob("bed-*.npz") if p != f1]
    shutil.copy(f2, f1)
    again = _run(tmp_path / "c")
    assert not again.summary["bed_from_cache"] and "holds another bed" in caplog.text
    assert again.summary["average_torque_Nmm"] == first.summary["average_torque_Nmm"]


def test_two_runs_that_need_one_bed_at_once_build_it_once(cache):
    """Two runs of one sweep asking for the same bed at the same time (two shapes on one
    seed): the second waits on the first's build lock and loads the bed it wrote; the lock
    file stays (a lock, not a bed), and a third run after them builds nothing."""
    import threading
    import time

    import numpy as np

    from dem.materials import FrictMat
    from dem.scene import Scene
    cfg = {"solver": {"bed_cache": True, "seed": 1}, "bed": {"packing": "random", "fine_zone_radius_m": 0.0}}

    def base(_cfg):
        s = Scene(gravity_m_s2=(0.0, 0.0, -9.81))
        s.add_material(FrictMat(young_Pa=3e6, poisson=0.48, density_kg_m3=1000.0, friction_deg=38.0))
        return s

    builds = []

    def build():
        builds.append(threading.get_ident())
        time.sleep(0.6)  # the second run asks meanwhile
        s = base(cfg)
        s.add_spheres(np.array([[0.0, 0.0, 0.004], [0.0075, 0.0, 0.004]]), np.full(2, 0.004), 0)
        s.set_time_step(1e-5)
        return s, 0.008, 7, 0.55

    got = {}
    threads = [threading.Thread(target=lambda n=n: got.__setitem__(n, bed_cache.load_or_build(cfg, build, base)))
               for n in ("first", "second")]
    for t in threads:
        t.start()
        time.sleep(0.15)
    for t in threads:
        t.join(timeout=30)
    assert len(builds) == 1
    assert got["first"][-1] is False and got["second"][-1] is True
    assert np.array_equal(got["second"][0].pos, got["first"][0].pos) and got["second"][1:4] == (0.008, 7, 0.55)
    assert len(list(cache.glob("bed-*.npz"))) == 1 and len(list(cache.glob("bed-*.building"))) == 1
    assert bed_cache.load_or_build(cfg, build, base)[-1] is True and len(builds) == 1
