#!/usr/bin/env python3
"""Large clouds under a memory budget: the default job (mesh included) on area-uniform
samples of a mesh, written in sampling order (no spatial order), at several sizes, in one
budget. Prints, per size, each stage's seconds and the process's peak RSS (VmHWM, all of
it: heap and mapped pages) after it, then the whole run's seconds per million points and
peak bytes per input point.

    python3 benches/cloud_scale.py --bin target/release/medial-stream \\
        --mesh ../shared/data/camel_mesh.ply --sizes 2e6,20e6,100e6 --budget 2GiB \\
        --work /tmp/scale

With `--extra normals.recompute=true` the samples' normals are ignored and estimated and
oriented again (in tiles, above 1M points); the report's `disagree_with_input` then counts
the estimates that face against the sampled face normals.

With `--format xyz` the samples are written as text (`x y z nx ny nz`, 6 and 5 decimals),
with `--format laz` as LAZ without normals (scale 1e-5; needs `pip install laspy lazrs`), to
measure the streamed text and LAS/LAZ readers; LAZ has no normals, so they are estimated.

Needs numpy (for benches/sample_mesh.py) and about 90 bytes of disk per point at the
largest size (the input, the run's columns and its per-point outputs). Clouds already in
`--work` are reused. Float32 samples coincide now and then at these sizes, so the job
drops exact duplicates (`ingest.duplicates = "drop"`), as a user would.
"""
import argparse
import json
import os
import subprocess
import sys
import time

here = os.path.dirname(os.path.abspath(__file__))
ap = argparse.ArgumentParser()
ap.add_argument("--bin", default=os.path.join(here, "..", "target", "release", "medial-stream"))
ap.add_argument("--mesh", required=True)
ap.add_argument("--sizes", default="2e6,20e6")
ap.add_argument("--budget", default="2GiB")
ap.add_argument("--work", default="/tmp/medial-scale")
ap.add_argument("--extra", action="append", default=[], help="more --set KEY=VALUE")
ap.add_argument("--format", choices=["ply", "xyz", "laz"], default="ply")
a = ap.parse_args()
os.makedirs(a.work, exist_ok=True)



def convert(ply, fmt):
    """`ply` (binary float x y z nx ny nz, as sample_mesh.py writes it) as text or LAZ beside
    it, in the same order."""
    out = ply[:-len(".ply")] + "." + fmt
    if os.path.exists(out):
        return out
    import numpy as np
    head = open(ply, "rb").read(4096)
    body = head.index(b"end_header\n") + len(b"end_header\n")
    a = np.memmap(ply, dtype="<f4", mode="r", offset=body).reshape(-1, 6)
    tmp = out + ".part"
    if fmt == "xyz":
        with open(tmp, "w") as f:
            for lo in range(0, len(a), 1_000_000):
                np.savetxt(f, a[lo:lo + 1_000_000], fmt="%.6f %.6f %.6f %.5f %.5f %.5f")
    else:
        import laspy
        h = laspy.LasHeader(point_format=1, version="1.4")
        h.scales = np.array([1e-5] * 3)
        h.offsets = np.zeros(3)
        las = laspy.LasData(h)
        las.x, las.y, las.z = (a[:, k].astype(np.float64) for k in range(3))
        las.write(tmp, do_compress=True)
    os.rename(tmp, out)
    return out


rows = []
for size in [int(float(s)) for s in a.sizes.split(",")]:
    cloud = os.path.join(a.work, f"cloud_{size}.ply")
    if not os.path.exists(cloud):
        subprocess.run([sys.executable, os.path.join(here, "sample_mesh.py"), a.mesh, cloud,
                        str(size)], check=True)
    if a.format != "ply":
        cloud = convert(cloud, a.format)
    run = os.path.join(a.work, f"run_{size}_{a.format}")
    subprocess.run(["rm", "-rf", run], check=True)
    sets = [f"job.input={json.dumps(cloud)}", f"job.run_dir={json.dumps(run)}",
            f'job.memory_budget="{a.budget}"', 'ingest.duplicates="drop"'] + a.extra
    cmd = [a.bin, "--quiet"] + [x for s in sets for x in ("--set", s)]
    t0 = time.time()
    subprocess.run(cmd, check=True)
    wall = time.time() - t0
    report = json.load(open(os.path.join(run, "report.json")))
    stages = [(t["stage"], t["wall_seconds"], t["peak_rss_bytes"]) for t in report["timings"]]
    peak = max(p for _, _, p in stages)
    print(f"\n{size:,} points, budget {a.budget}: {wall:.1f} s, peak RSS {peak / 2**20:.0f} MiB")
    for name, sec, p in stages:
        print(f"  {name:12s} {sec:7.2f} s   peak so far {p / 2**20:7.0f} MiB")
    rows.append((size, wall, peak))

print("\n| points | seconds | s per M points | peak RSS | bytes per point |")
print("|---|---|---|---|---|")
for size, wall, peak in rows:
    print(f"| {size / 1e6:g}M | {wall:.1f} | {wall / size * 1e6:.2f} | {peak / 2**20:.0f} MiB | "
          f"{peak / size:.1f} |")
