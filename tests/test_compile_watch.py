"""A first run's compilation as progress: the count of the run's kernels in Numba's cache on
the bar that is showing."""
import time

from studsim.io.compile_watch import RUN_KERNELS, CompileWatch, cache_folder, compiled_kernels


class Bar:
    def __init__(self):
        self.texts = []

    def status(self, text):
        self.texts.append(text)


def _index(folder, name, line=10):
    (folder / f"{name}-{line}.py311.nbi").write_bytes(b"")


def _wait(pred, s=5.0):
    t0 = time.perf_counter()
    while not pred() and time.perf_counter() - t0 < s:
        time.sleep(0.02)
    return pred()


def test_the_count_follows_the_cache_and_the_bar_is_cleared_when_all_are_there(tmp_path):
    names = RUN_KERNELS[False]
    _index(tmp_path, names[0])
    (tmp_path / f"{names[1]}-3.py311.1.nbc").write_bytes(b"")  # machine code without its index: not yet
    _index(tmp_path, "engine.not_a_run_kernel")
    assert compiled_kernels(tmp_path, names) == 1
    settle, motion = Bar(), Bar()
    w = CompileWatch(False, period_s=0.02, folder=tmp_path).start()
    w.attach(settle)
    assert settle.texts[-1].startswith(f"compiling the DEM kernels: 1 of {len(names)} cached")
    for n in names[1:5]:
        _index(tmp_path, n)
    assert _wait(lambda: settle.texts[-1].startswith(f"compiling the DEM kernels: 5 of {len(names)}"))
    w.attach(motion)  # the next bar takes the count; the one before is cleared
    assert settle.texts[-1] == "" and motion.texts[-1].startswith("compiling the DEM kernels: 5 of")
    for n in names[5:]:
        _index(tmp_path, n)
    assert _wait(lambda: motion.texts[-1] == "") and _wait(lambda: not w.running)
    assert w.done == w.total == len(names)
    w.stop()  # idempotent


def test_a_warm_cache_starts_no_thread_and_a_stop_clears_the_bar(tmp_path):
    for n in RUN_KERNELS[True]:
        _index(tmp_path, n)
    w = CompileWatch(True, folder=tmp_path).start()
    assert not w.running and w.done == w.total == len(RUN_KERNELS[True])
    cold = CompileWatch(False, period_s=0.02, folder=tmp_path / "empty").start()  # no such folder: 0 cached
    bar = Bar()
    cold.attach(bar)
    assert bar.texts[-1].startswith("compiling the DEM kernels: 0 of")
    cold.stop()
    assert bar.texts[-1] == "" and not cold.running


def test_the_run_kernels_are_the_engine_s_and_the_folder_is_numba_s():
    from dem import engine, fibres, neighbors
    mods = {"engine": engine, "fibres": fibres, "neighbors": neighbors}
    for name in RUN_KERNELS[True]:
        mod, fn = name.split(".")
        assert hasattr(getattr(mods[mod], fn), "py_func"), name  # a compiled kernel of that module
    assert set(RUN_KERNELS[False]) < set(RUN_KERNELS[True])
    assert cache_folder() is not None
