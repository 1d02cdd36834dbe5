#!/usr/bin/env python3
"""Large working sets end to end (issue 15, item 3): the default job, mesh included, on a
large area-uniform sample of a closed mesh, with the exact kernel at one working-set size
and scale mode (`kernel.pairs = "local"`) at a larger one. Prints, per case, the whole run's
wall time and peak RSS (VmHWM, from /usr/bin/time), each stage's seconds, the kernel's pairs
and entries, the eigen stage's passes, and the mesh against the truth (`medial-stream
compare`: Chamfer and F-score in % of the diagonal, genus).

    python3 benches/large_sets.py --bin target/release/medial-stream \\
        --mesh ../shared/data/spot_mesh.ply --points 1000000 \\
        --cases exact:50000,local:200000 --work /tmp/large

Needs numpy (for benches/sample_mesh.py). The cloud is made once in `--work` and reused.
"""
import argparse
import json
import os
import subprocess
import sys

import timev


def run_case(args, cloud, mode, n):
    run = os.path.join(args.work, f"run-{mode}-{n}")
    subprocess.run(["rm", "-rf", run], check=True)
    cmd = [
        args.bin,
        "--set", f'job.input="{cloud}"',
        "--set", f'job.run_dir="{run}"',
        "--set", f"sample.size={n}",
        "--quiet",
    ]
    if mode == "local":
        cmd += ["--set", 'kernel.pairs="local"']
    elif mode != "exact":
        sys.exit(f"unknown mode {mode!r} (exact or local)")
    for kv in args.set:
        cmd += ["--set", kv]
    p, wall, rss = timev.run(cmd)
    if p.returncode != 0:
        sys.exit(f"{mode} {n} failed ({p.returncode}):\n{p.stderr[-2000:]}")
    rep = json.load(open(os.path.join(run, "report.json")))
    k, e = rep["stages"]["kernel"], rep["stages"]["eigen"]
    stages = " ".join(f"{t['stage']} {t['wall_seconds']:.1f}" for t in rep["timings"])
    print(f"large_sets: {mode} n={n} | wall {wall:.1f} s | peak RSS {rss:.0f} MiB | "
          f"{stages}")
    print(f"large_sets: {mode} n={n} | kernel pairs evaluated {k['pairs']['evaluated']:,} "
          f"entries {k['nnz']:,} | eigen {e['count']} pairs, {e['passes']} passes, "
          f"{e['restarts']} restarts")
    mesh = os.path.join(run, "09-reconstruct", "mesh.ply")
    if args.truth and os.path.exists(mesh):
        c = subprocess.run([args.bin, "compare", mesh, args.truth, "--json"],
                           capture_output=True, text=True, check=True)
        d = json.loads(c.stdout)
        topo = d["mesh"]["summary"]
        print(f"large_sets: {mode} n={n} | mesh Chamfer {d['chamfer_percent']:.3f} % of the "
              f"diagonal, F@1% {d['fscore']:.3f}, normal consistency "
              f"{d['normal_consistency']:.3f}, area ratio {d['area_ratio']:.3f}, "
              f"{topo.get('components')} component(s), genus {topo.get('genus')}, "
              f"{d['self_intersections']} self-intersections")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bin", default="target/release/medial-stream")
    ap.add_argument("--mesh", default="../shared/data/spot_mesh.ply")
    ap.add_argument("--truth", default=None, help="reference mesh (default: --mesh)")
    ap.add_argument("--points", type=int, default=1_000_000)
    ap.add_argument("--cases", default="exact:50000,local:200000")
    ap.add_argument("--work", default="/tmp/large")
    ap.add_argument("--set", action="append", default=[], help="extra KEY=VALUE")
    args = ap.parse_args()
    args.truth = args.truth or args.mesh
    os.makedirs(args.work, exist_ok=True)
    name = os.path.splitext(os.path.basename(args.mesh))[0]
    cloud = os.path.join(args.work, f"{name}_{args.points}.ply")
    if not os.path.exists(cloud):
        here = os.path.dirname(os.path.abspath(__file__))
        subprocess.run([sys.executable, os.path.join(here, "sample_mesh.py"), args.mesh,
                        cloud, str(args.points)], check=True)
    print(f"# bench large_sets: {os.cpu_count()} CPUs, load {os.getloadavg()[0]:.2f}, "
          f"cloud {cloud}")
    for case in args.cases.split(","):
        mode, n = case.split(":")
        run_case(args, cloud, mode, int(n))


if __name__ == "__main__":
    main()
