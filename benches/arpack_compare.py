#!/usr/bin/env python3
"""ARPACK yardstick for the eigen bench (issue 4).

Reads the kernel M that `cargo bench --bench eigen -- lanczos export` wrote (MatrixMarket,
symmetric, in MS_EIGEN_CACHE), builds S = D^-1/2 M D^-1/2 over the connected rows exactly as
the eigen stage does, and times scipy.sparse.linalg.eigsh(S, k=300, which='LA', tol=1e-8).
When the directory also holds our eigenvalues.txt and lanczos_seconds.txt, prints the largest
eigenvalue difference and the time ratio.

    python3 benches/arpack_compare.py DIR [RUNS]

Needs numpy and scipy (pip install scipy). The timing covers eigsh only, not the file read.
"""
import os
import statistics
import sys
import time

import numpy as np
import scipy
import scipy.io
import scipy.sparse as sp
import scipy.sparse.linalg as sla


def main():
    d = sys.argv[1]
    runs = int(sys.argv[2]) if len(sys.argv) > 2 else 3
    m = scipy.io.mmread(os.path.join(d, "M.mtx")).tocsr().astype(np.float64)
    deg = np.asarray(m.sum(axis=1)).ravel()
    keep = np.flatnonzero(deg > 0)
    m = m[keep][:, keep]
    inv = sp.diags(1.0 / np.sqrt(deg[keep]))
    s = (inv @ m @ inv).tocsr()
    print(f"# scipy {scipy.__version__}, numpy {np.__version__}, "
          f"OPENBLAS_CORETYPE={os.environ.get('OPENBLAS_CORETYPE', '(unset)')}, "
          f"n {s.shape[0]}, nnz {s.nnz}")
    times = []
    for r in range(runs):
        t0 = time.perf_counter()
        vals, vecs = sla.eigsh(s, k=300, which="LA", tol=1e-8, v0=np.random.default_rng(1).random(s.shape[0]) - 0.5)
        times.append(time.perf_counter() - t0)
    resid = np.linalg.norm(s @ vecs - vecs * vals[None, :], axis=0).max()
    vals = np.sort(vals)[::-1]
    print(f"arpack: eigsh k=300 LA tol=1e-8: min {min(times):.2f} s, "
          f"median {statistics.median(times):.2f} s ({runs} runs); "
          f"lambda_1 {vals[0]:.9f} lambda_300 {vals[-1]:.6f}, max residual {resid:.1e}")
    ours = os.path.join(d, "eigenvalues.txt")
    secs = os.path.join(d, "lanczos_seconds.txt")
    if os.path.exists(ours):
        mine = np.loadtxt(ours)
        k = min(len(mine), len(vals))
        print(f"arpack: max |lambda_ours - lambda_arpack| over {k} pairs: "
              f"{np.max(np.abs(mine[:k] - vals[:k])):.2e}")
    if os.path.exists(secs):
        t, passes = open(secs).read().split()
        print(f"arpack: block Lanczos {float(t):.2f} s ({passes} passes) vs ARPACK "
              f"{statistics.median(times):.2f} s: ratio ours/ARPACK "
              f"{float(t) / statistics.median(times):.2f}")


if __name__ == "__main__":
    main()
