#!/usr/bin/env python3
"""The eigen stage against ARPACK on the same kernels, run alternately (issue 15).

For each size N:K it makes a run of the default job on the N-point farthest-point subset of
CLOUD (reconstruction off, `eigen.count = K`), exports its kernel, and then, RUNS times in
turn: reruns the eigen stage alone (its directory and those after it removed; the DUB sums are
kept, so nothing runs beside it) and takes its wall time from report.json; and runs
`scipy.sparse.linalg.eigsh(S, K, which='LA', tol=1e-8)` on S = D^-1/2 M D^-1/2 over the
connected rows, as the stage builds it. The stage's time covers all it does (reading the
chunks, the normalisation, the solve, writing the pairs); ARPACK's only eigsh. Prints the
medians, the ratio stage / ARPACK and the largest eigenvalue difference.

    python3 benches/eigen_arpack.py target/release/medial-stream CLOUD.ply [N:K ...] [--runs R] [--work DIR]

Default sizes 10000:100 20000:300 40000:300. Needs numpy and scipy.
"""
import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import time

import numpy as np
import scipy
import scipy.sparse as sp
import scipy.sparse.linalg as sla

LATER = ["05-eigen", "06-diffusion", "07-segment"]


def job(binary, cloud, run_dir, n, k):
    sets = {
        "job.input": json.dumps(os.path.abspath(cloud)),
        "job.run_dir": json.dumps(run_dir),
        "sample.size": str(n),
        "eigen.count": str(k),
        "reconstruct.enabled": "false",
    }
    cmd = [binary, "--quiet"]
    for key, value in sets.items():
        cmd += ["--set", f"{key}={value}"]
    subprocess.run(cmd, check=True)
    with open(os.path.join(run_dir, "report.json")) as f:
        report = json.load(f)
    eigen = [t for t in report["timings"] if t["stage"] == "eigen"][0]
    return eigen, report["stages"]["eigen"]


def normalised(npz):
    m = sp.load_npz(npz).tocsr().astype(np.float64)
    deg = np.asarray(m.sum(axis=1)).ravel()
    keep = np.flatnonzero(deg > 0)
    m = m[keep][:, keep]
    inv = sp.diags(1.0 / np.sqrt(deg[keep]))
    return (inv @ m @ inv).tocsr()


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("binary")
    ap.add_argument("cloud")
    ap.add_argument("sizes", nargs="*", default=["10000:100", "20000:300", "40000:300"])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--work", default="/tmp/medial-eigen-arpack")
    a = ap.parse_args()
    os.makedirs(a.work, exist_ok=True)
    print(f"# scipy {scipy.__version__}, numpy {np.__version__}, {os.cpu_count()} CPUs")
    print("| n | k | nnz | stage (median) | passes of 8 | ARPACK eigsh (median) | products | ratio | max abs eigenvalue diff |")
    print("|---|---|---|---|---|---|---|---|---|")
    for size in a.sizes:
        n, k = (int(x) for x in size.split(":"))
        run_dir = os.path.join(a.work, f"n{n}-k{k}")
        if not os.path.exists(os.path.join(run_dir, "report.json")):
            job(a.binary, a.cloud, run_dir, n, k)
        npz = os.path.join(run_dir, "kernel.npz")
        if not os.path.exists(npz):
            subprocess.run([a.binary, "export", "kernel", "--run", run_dir, "-o", npz],
                           check=True, stdout=subprocess.DEVNULL)
        s = normalised(npz)
        ours, arpack = [], []
        for _ in range(a.runs):
            for d in LATER:
                shutil.rmtree(os.path.join(run_dir, d), ignore_errors=True)
            timing, report = job(a.binary, a.cloud, run_dir, n, k)
            ours.append(timing["wall_seconds"])
            v0 = np.random.default_rng(1).random(s.shape[0]) - 0.5
            t0 = time.perf_counter()
            vals = sla.eigsh(s, k=k, which="LA", tol=1e-8, v0=v0, return_eigenvectors=False)
            arpack.append(time.perf_counter() - t0)
        # The products counted once, untimed (a Python operator slows every product).
        count = [0]

        def mv(x):
            count[0] += 1
            return s @ x

        op = sla.LinearOperator(s.shape, matvec=mv, dtype=np.float64)
        v0 = np.random.default_rng(1).random(s.shape[0]) - 0.5
        sla.eigsh(op, k=k, which="LA", tol=1e-8, v0=v0, return_eigenvectors=False)
        products = count[0]
        mine = np.load(os.path.join(run_dir, "05-eigen", "eigenvalues.npy"))
        theirs = np.sort(vals)[::-1]
        diff = np.max(np.abs(mine[:k] - theirs[:k]))
        o, p = statistics.median(ours), statistics.median(arpack)
        print(f"| {n} | {k} | {s.nnz} | {o:.2f} s | {report['passes']} | {p:.2f} s "
              f"| {products} | **{o / p:.2f}** | {diff:.1e} |")
        sys.stdout.flush()


if __name__ == "__main__":
    main()
