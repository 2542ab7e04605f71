"""FEM cost on the default assembly mesh and two refinements.

    python benchmarks/bench_fem.py [--sizes 4,3,2.2] [--order 2] [--json FILE]

For each global mesh size [mm]: unknowns, assembly, factorization and one solve (s),
the solve of 10 load cases at once, and the lowest natural frequencies (Hz) with the
foot top clamped (is quasi-static justified?  compare with the loading time scale).
"""
import argparse
import json
import time

import numpy as np

from fem.model import ElasticModel
from geometry.builders import AssemblySpec, assembly_volume


def run(size_mm, order, backend, freqs):
    t0 = time.perf_counter()
    vm = assembly_volume(AssemblySpec(mesh_size_m=size_mm * 1e-3))
    t_mesh = time.perf_counter() - t0
    model = ElasticModel(vm, order=order, backend=backend)
    model.assemble()
    model.factorize()
    rng = np.random.default_rng(0)
    F = rng.normal(size=(len(model.load_nodes), 3))
    model.solve(F)
    t = time.perf_counter()
    u = model.solve(F)
    solve_total = time.perf_counter() - t
    t = time.perf_counter()
    f = model.load_vector(F)
    t_load = time.perf_counter() - t
    Fm = rng.normal(size=(len(model.free), 10))
    t = time.perf_counter()
    model.solve_free(Fm)
    t_multi = time.perf_counter() - t
    row = {"mesh_size_mm": size_mm, "order": order, "backend": model.timings.backend,
           "tetrahedra": int(model.mesh.nelements), "unknowns": int(len(model.free)),
           "load_nodes": int(len(model.load_nodes)), "mesh_s": t_mesh,
           "assembly_s": model.timings.assembly_s, "factorization_s": model.timings.factorization_s,
           "solve_s": model.timings.last_solve_s, "load_vector_s": t_load, "solve_total_s": solve_total,
           "solve_10_rhs_s": t_multi}
    if freqs:
        t = time.perf_counter()
        row["frequencies_Hz"] = [float(x) for x in model.natural_frequencies(4)]
        row["eigsh_s"] = time.perf_counter() - t
    t = time.perf_counter()
    model.fields(u)
    row["fields_s"] = time.perf_counter() - t
    return row


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="4,3,2.2", help="global mesh sizes [mm], comma separated")
    ap.add_argument("--order", type=int, default=2)
    ap.add_argument("--backend", default="auto")
    ap.add_argument("--no-frequencies", action="store_true")
    ap.add_argument("--json", help="write the rows to this JSON file")
    a = ap.parse_args()
    rows = []
    for s in [float(x) for x in a.sizes.split(",")]:
        r = run(s, a.order, a.backend, not a.no_frequencies)
        rows.append(r)
        print(json.dumps(r))
    print(f"\n| mesh mm | tets | unknowns | assembly s | factorization s | solve s | f1 Hz |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        f1 = r.get("frequencies_Hz", [float("nan")])[0]
        print(f"| {r['mesh_size_mm']} | {r['tetrahedra']} | {r['unknowns']} | {r['assembly_s']:.2f} | "
              f"{r['factorization_s']:.2f} | {r['solve_s']:.3f} | {f1:.0f} |")
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(rows, fh, indent=1)


if __name__ == "__main__":
    main()
