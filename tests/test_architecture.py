"""The shape of the code: layering, no reaching into another package's privates, the
generated key reference current, the README within its budget, and one dispatch of a case
kind (a coupled case calibrates coupled)."""
import ast
import json
import re
from pathlib import Path

import pytest

from .conftest import needs_gmsh

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("geometry", "dem", "fem", "coupling", "studsim")
# what each library may import of the others (geometry <- dem, fem <- coupling <- studsim)
ALLOWED = {"geometry": set(), "dem": {"geometry"}, "fem": {"geometry"}, "coupling": {"geometry", "dem", "fem"},
           "studsim": {"geometry", "dem", "fem", "coupling"}}
# NamedTuple's own API carries a leading underscore so as not to clash with field names
NAMEDTUPLE_API = {"_fields", "_asdict", "_replace", "_make", "_field_defaults"}


def _sources(*folders):
    for folder in folders:
        yield from sorted((ROOT / folder).rglob("*.py"))


def _imports(tree):
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                yield a.name, []
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            yield node.module, [a.name for a in node.names]


@pytest.mark.parametrize("package", PACKAGES)
def test_layering(package):
    """A library imports only the libraries below it (and never the application)."""
    bad = []
    for path in _sources(package):
        for module, _ in _imports(ast.parse(path.read_text())):
            top = module.split(".")[0]
            if top in PACKAGES and top != package and top not in ALLOWED[package]:
                bad.append(f"{path.relative_to(ROOT)} imports {module}")
    assert not bad, bad


def test_no_access_to_another_packages_private_names():
    """Outside its own class, nobody reads an attribute or imports a name with a leading
    underscore from another module's objects (``self._x`` and ``cls._x`` are the object's own)."""
    bad = []
    for path in _sources(*PACKAGES, "tests", "benchmarks", "validation", "tools", "docs"):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.Attribute) and node.attr.startswith("_") and not node.attr.startswith("__"):
                owner = node.value
                if isinstance(owner, ast.Name) and owner.id in ("self", "cls"):
                    continue
                if node.attr in NAMEDTUPLE_API:
                    continue
                if isinstance(owner, ast.Name) and owner.id == "os" and node.attr == "_exit":
                    continue  # os._exit is public (documented) API
                bad.append(f"{path.relative_to(ROOT)}:{node.lineno} .{node.attr}")
        for module, names in _imports(tree):
            top = module.split(".")[0]
            if top in PACKAGES and top != path.relative_to(ROOT).parts[0]:
                bad += [f"{path.relative_to(ROOT)} imports {module}.{n}" for n in names if n.startswith("_")]
    assert not bad, bad


def test_case_keys_reference_is_current():
    from studsim.config import keys_markdown
    assert (ROOT / "docs" / "case-keys.md").read_text() == keys_markdown(), \
        "docs/case-keys.md is stale: run python docs/make_case_keys.py"


def test_readme_is_a_guide_within_its_budget():
    text = (ROOT / "README.md").read_text()
    assert len(text.splitlines()) <= 250
    heads = [h.strip("# ").lower() for h in re.findall(r"^## .*$", text, flags=re.M)]
    for must in ("set-up", "outputs", "architecture", "layout"):
        assert any(must in h for h in heads), must
    for link in re.findall(r"\]\((docs/[^)#]+)", text):
        assert (ROOT / link).is_file(), link


def test_no_dates_or_issue_numbers_in_code():
    """Code comments say why, not when: no dates, session or issue numbers."""
    pat = re.compile(r"(20[0-9]{2}-[01][0-9]-[0-3][0-9]|\bissues? [0-9]+|\bsession [0-9]+)", re.I)
    bad = [f"{p.relative_to(ROOT)}:{i}" for p in _sources(*PACKAGES, "tests", "benchmarks", "validation", "tools")
           for i, line in enumerate(p.read_text().splitlines(), 1) if pat.search(line) and "results/" not in line]
    assert not bad, bad


@needs_gmsh
def test_calibrating_a_coupled_case_runs_the_coupled_scheme(tmp_path):
    """The case kind is dispatched in one place: ``studsim calibrate`` on a coupled case runs
    the staggered loop (its summaries carry the coupling's record), not the rigid bracket."""
    from studsim.cli import main
    from .test_coupling import CASE, SMOKE
    args = ["calibrate", str(CASE), "--densities", "9615.2,15220", "--target", "100", "--out", str(tmp_path),
            "--quiet"]
    for s in SMOKE + ['coupling.scheme="explicit"', "protocol.rotation_deg=1"]:
        args += ["--set", s]
    assert main(args) == 0
    runs = sorted(tmp_path.glob("rho*_seed1"))
    assert len(runs) == 2
    for r in runs:
        s = json.loads((r / "summary.json").read_text())
        assert s["coupling"]["scheme"] == "explicit" and s["coupling"]["coupling_steps"] > 0
        assert (r / "coupling.csv").is_file()
    assert json.loads((tmp_path / "calibration.json").read_text())["density_to_use_kg_m3"] > 0


def _module_graph():
    """{module: the modules of the five packages it imports} (every import, a function's own
    included; ``from . import x`` names the module x when there is one)."""
    mods = {}
    for pkg in PACKAGES:
        for p in (ROOT / pkg).rglob("*.py"):
            parts = list(p.relative_to(ROOT).with_suffix("").parts)
            mods[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = p

    def known(name):
        while name and name not in mods:
            name = name.rpartition(".")[0]
        return name or None

    graph = {}
    for m, p in mods.items():
        base = m.split(".") if p.name == "__init__.py" else m.split(".")[:-1]
        edges = set()
        for node in ast.walk(ast.parse(p.read_text())):
            if isinstance(node, ast.Import):
                edges |= {known(a.name) for a in node.names}
            elif isinstance(node, ast.ImportFrom):
                src = ".".join(base[:len(base) - node.level + 1] + ([node.module] if node.module else [])) \
                    if node.level else (node.module or "")
                edges |= {f"{src}.{a.name}" if f"{src}.{a.name}" in mods else known(src) for a in node.names}
        graph[m] = edges - {None, m}
    return graph


def test_no_module_imports_one_that_imports_it_back():
    """No import circles, direct or through others (Tarjan's strongly connected components of
    the module graph): a pair that needs each other's helpers shares them from a third module."""
    graph = _module_graph()
    index, low, stack, on, circles = {}, {}, [], set(), []

    def visit(v, counter=[0]):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                circles.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    assert len(graph) > 50 and not circles, circles


def test_the_cycle_check_sees_a_circle(tmp_path, monkeypatch):
    """The check itself: two modules importing each other (inside a function, too) are found."""
    import sys
    for name, other in (("a", "b"), ("b", "a")):
        (tmp_path / "geometry").mkdir(exist_ok=True)
        (tmp_path / "geometry" / f"{name}.py").write_text(f"def f():\n    from . import {other}\n")
    for pkg in PACKAGES[1:]:
        (tmp_path / pkg).mkdir(exist_ok=True)
    monkeypatch.setattr(sys.modules[__name__], "ROOT", tmp_path)
    g = _module_graph()
    assert g["geometry.a"] == {"geometry.b"} and g["geometry.b"] == {"geometry.a"}


def test_folders_say_what_they_hold():
    """cases/ holds runnable cases (a case.toml each), studies/ the sweeps (a sweep.toml each),
    benchmarks/ the speed benchmarks (bench_*.py, the LAMMPS peer they run and the case states
    they time) and their results only."""
    cases = [p for p in (ROOT / "cases").iterdir() if p.is_dir()]
    assert sum((p / "case.toml").is_file() for p in cases) >= 10
    assert all((p / "sweep.toml").is_file() for p in (ROOT / "studies").iterdir() if p.is_dir())
    assert not any((p / "sweep.toml").is_file() for p in cases)
    scripts = {p.name for p in (ROOT / "benchmarks").glob("*.py")}
    assert scripts and all(n.startswith("bench_") or n in ("lammps_peer.py", "case_state.py") for n in scripts), scripts
    assert all(p.name.startswith(("bench_", "compile_ahead", "rebuild_ab", "threading_layers", "bed_build"))
               for p in (ROOT / "benchmarks" / "results").iterdir())
