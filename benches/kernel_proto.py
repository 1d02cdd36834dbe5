#!/usr/bin/env python3
"""The kernel stage against the reference prototype, alternately, on the same clouds.

    python3 benches/kernel_proto.py PROTO_BIN MEDIAL_STREAM_BIN CLOUD.ply [N ...] [--runs K]

PROTO_BIN is the stand-alone exact-kernel program the kernel stage is measured against
(`kernel-proto`, built with `cargo build --release` in its own directory); it makes the
farthest-point subsets (`PROTO_BIN fps CLOUD prefix N`) and times its fastest exact mode
(`kernel tree --witness --batch`). For each subset size N (default 10000 20000 40000; a size
at or above the cloud's count uses the whole cloud) the two run one after the other, K times
(default 3), so that both see the same load; the line gives each side's median and the ratio
stage / prototype (below 1: the stage is faster). Both compute the exact kernel (the stage's
`kernel.max_radius` unset, its default) on the same points, and the line checks that they
keep the same number of pairs.

The stage's time is its wall time in the run's `report.json` (evaluation, transpose merge
and chunk writing); `evaluate` is the evaluation alone. The whole job runs (without
reconstruction, 4 eigenpairs) because the stage has no stand-alone entry; only the kernel's
times are read.
"""

import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile


def proto_kernel(proto, ply):
    out = subprocess.run(
        [proto, "kernel", "tree", ply, "--witness", "--batch"],
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    line = [l for l in out.splitlines() if l.startswith("{")][-1]
    d = json.loads(line)
    return d["secs"], d["nnz"], d["n"]


def stage_kernel(ms, ply, n, scratch):
    run = os.path.join(scratch, "run")
    shutil.rmtree(run, ignore_errors=True)
    subprocess.run(
        [
            ms,
            "--set", f'job.input="{ply}"',
            "--set", f'job.run_dir="{run}"',
            "--set", f"sample.size={n}",
            "--set", "reconstruct.enabled=false",
            "--set", "eigen.count=4",
            "--set", "diffusion.sources=[]",
        ],
        check=True,
        capture_output=True,
    )
    rep = json.load(open(os.path.join(run, "report.json")))
    wall = next(t["wall_seconds"] for t in rep["timings"] if t["stage"] == "kernel")
    k = rep["stages"]["kernel"]
    return wall, k["evaluate_seconds"], k["nnz"] // 2, k["n"]


def main():
    args = [a for a in sys.argv[1:] if not a.startswith("--")]
    runs = 3
    if "--runs" in sys.argv:
        runs = int(sys.argv[sys.argv.index("--runs") + 1])
        args = [a for a in args if a != str(runs)]
    if len(args) < 3:
        sys.exit(__doc__)
    proto, ms, cloud = args[:3]
    sizes = [int(a) for a in args[3:]] or [10000, 20000, 40000]
    load = os.getloadavg()[0]
    print(f"# bench kernel_proto: {os.cpu_count()} CPUs, load {load:.2f}, {runs} runs each")
    with tempfile.TemporaryDirectory() as scratch:
        for n in sizes:
            prefix = os.path.join(scratch, "sub")
            subprocess.run([proto, "fps", cloud, prefix, str(n)], check=True, capture_output=True)
            ply = f"{prefix}_{n}.ply"
            if not os.path.exists(ply):
                ply = cloud  # n at or above the cloud's size: the whole cloud
            p_t, s_t, s_e = [], [], []
            for _ in range(runs):
                t, p_nnz, p_n = proto_kernel(proto, ply)
                p_t.append(t)
                w, e, s_nnz, s_n = stage_kernel(ms, os.path.abspath(ply), n, scratch)
                s_t.append(w)
                s_e.append(e)
            same = "same pairs" if (p_nnz, p_n) == (s_nnz, s_n) else f"DIFFERENT: {p_nnz} vs {s_nnz}"
            pm, sm, em = (statistics.median(v) for v in (p_t, s_t, s_e))
            print(
                f"kernel_proto: {os.path.basename(cloud)} n={s_n} | prototype {pm:.2f} s | "
                f"stage {sm:.2f} s (evaluate {em:.2f} s) | ratio {sm / pm:.2f} "
                f"(evaluate {em / pm:.2f}) | {same}"
            )


if __name__ == "__main__":
    main()
