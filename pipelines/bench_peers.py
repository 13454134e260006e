#!/usr/bin/env python3
"""Peers of voxsim's solvers on the very same K and M (read from a
voxsim/system file with h5py): what a Python user would run.

- CHOLMOD (scikit-sparse, on OpenBLAS): factor + solve of the static
  1000 N case, and scipy's eigsh in shift-invert mode over that factor for
  the 20 lowest modes (the strong peer).
- pyamg smoothed aggregation with the six rigid-body modes as the near
  null space, as the preconditioner of scipy's cg (static, to 1e-8) and of
  scipy's lobpcg (modes, residual 1e-6, at most --lobpcg-iter iterations).

Prints one JSON record per line: {"name", "value", "unit", "level", "note"}.
Usage: bench_peers.py SYSTEM.h5 --level S [--modes 20] [--skip-lobpcg]
Run by pipelines/bench_stages.py inside bench's own venv; the project's
tests never need it.
"""

import argparse
import json
import time

import h5py
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as sla


def record(name, value, unit, level, note=None):
    r = {"name": name, "value": value, "unit": unit, "level": level}
    if note:
        r["note"] = note
    print(json.dumps(r), flush=True)


def load(path):
    with h5py.File(path, "r") as f:
        n = int(f["K"].attrs["shape"][0])
        k = sp.csr_matrix((f["K/data"][:], f["K/indices"][:], f["K/indptr"][:]), shape=(n, n))
        m = f["M/diagonal"][:]
        fixed = f["fixed_dofs"][:].astype(np.int64)
        loaded = f["loaded_nodes"][:].astype(np.int64)
        nodes = f["nodes"][:]
    free = np.setdiff1d(np.arange(n), fixed)
    kf = k[free][:, free].tocsc()
    mf = m[free]
    f_full = np.zeros(n)
    f_full[3 * loaded + 2] = 1000.0 / len(loaded)
    return kf, mf, f_full[free], free, nodes


def rigid_modes(free, nodes):
    p = nodes - nodes.mean(axis=0)
    b = np.zeros((3 * len(nodes), 6))
    for c in range(3):
        b[c::3, c] = 1.0
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    b[1::3, 3], b[2::3, 3] = -z, y
    b[0::3, 4], b[2::3, 4] = z, -x
    b[0::3, 5], b[1::3, 5] = -y, x
    return b[free]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("system")
    ap.add_argument("--level", type=int, required=True)
    ap.add_argument("--modes", type=int, default=20)
    ap.add_argument("--lobpcg-iter", type=int, default=100)
    ap.add_argument("--skip-lobpcg", action="store_true")
    a = ap.parse_args()
    s = a.level
    kf, mf, f, free, nodes = load(a.system)
    n = kf.shape[0]

    from sksparse.cholmod import cholesky  # noqa: E402

    t0 = time.perf_counter()
    fac = cholesky(kf)
    t1 = time.perf_counter()
    u = fac(f)
    t2 = time.perf_counter()
    record("peer.cholmod.factor", t1 - t0, "s", s)
    record("peer.cholmod.static", t2 - t0, "s", s, "factor + one solve")
    res = np.linalg.norm(kf @ u - f) / np.linalg.norm(f)
    record("peer.cholmod.static_residual", float(res), "", s)
    try:
        nnz_l = fac.L().nnz
        record("peer.cholmod.nnz_l", nnz_l, "", s)
    except Exception:  # noqa: BLE001 (an older scikit-sparse)
        pass

    t0 = time.perf_counter()
    fac = cholesky(kf)
    op = sla.LinearOperator((n, n), matvec=lambda x: fac(x), dtype=float)
    vals = sla.eigsh(kf, k=a.modes, M=sp.diags(mf), sigma=0.0, which="LM", OPinv=op, tol=1e-12, return_eigenvectors=False)
    t1 = time.perf_counter()
    record("peer.cholmod_eigsh.modes", t1 - t0, "s", s, f"{a.modes} modes, factor included")
    record("peer.cholmod_eigsh.lambda1", float(np.sort(vals)[0]), "rad^2/s^2", s)
    del fac

    import pyamg  # noqa: E402

    b = rigid_modes(free, nodes)
    t0 = time.perf_counter()
    ml = pyamg.smoothed_aggregation_solver(kf.tocsr(), B=b, max_coarse=2000)
    prec = ml.aspreconditioner(cycle="V")
    t1 = time.perf_counter()
    its = [0]

    def count(_):
        its[0] += 1

    try:
        u, info = sla.cg(kf, f, rtol=1e-8, maxiter=2000, M=prec, callback=count)
    except TypeError:  # scipy < 1.12 spells it tol
        u, info = sla.cg(kf, f, tol=1e-8, maxiter=2000, M=prec, callback=count)
    t2 = time.perf_counter()
    record("peer.pyamg_cg.static", t2 - t0, "s", s, f"setup {t1 - t0:.2f} s, {its[0]} CG iterations, info {info}")
    record("peer.pyamg_cg.iterations", its[0], "", s)
    if not a.skip_lobpcg:
        rng = np.random.default_rng(1)
        x0 = rng.standard_normal((n, a.modes + 2))
        t0 = time.perf_counter()
        vals, _, hist = sla.lobpcg(kf, x0, B=sp.diags(mf), M=prec, tol=1e-6, maxiter=a.lobpcg_iter, largest=False, retResidualNormsHistory=True)
        t1 = time.perf_counter()
        record("peer.pyamg_lobpcg.modes", t1 - t0, "s", s, f"{a.modes + 2} vectors, {len(hist)} iterations (at most {a.lobpcg_iter}), residual 1e-6")


if __name__ == "__main__":
    main()
