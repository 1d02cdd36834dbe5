#!/usr/bin/env python3
"""Segmentation against ground-truth parts: the medial kernel next to the heat kernel.

    python3 benches/eval/parts.py [--binary target/release/medial-stream] [--out /tmp/eval-parts]

The built-in demo shapes carry their true parts (`medial-stream info builtin:NAME`): the hand
(palm, thumb, four fingers close together; complete, and with the fingers' undersides
missing) and the plates (two parallel plates a narrow gap apart). Each is segmented by the
default job (reconstruction off: only the parts are scored) into as many parts as it truly
has, once with the default medial kernel and once with the heat kernel of Öztireli et al.
(`kernel.kind = "heat"`), for three seeds (the seed draws the cloud's points and the k-means
starts). The score is the adjusted Rand index of the working points' parts against the true
parts (`ari_vs_truth` in the segment stage's report; 1 = the true parts exactly, about 0 =
chance) and the smallest part's share of the points. Needs only the Python standard library.
"""

import argparse
import json
import os
import statistics
import subprocess
import sys

SHAPES = [("hand", 6), ("hand-missing", 6), ("plates", 2)]
KERNELS = [("medial", []), ("heat", ["kernel.kind=heat"])]
SEEDS = [1, 2, 3]
POINTS = 4000


def run(binary, out, shape, parts, kernel, sets, seed):
    run_dir = os.path.join(out, f"{shape}-{kernel}-{seed}")
    args = [binary, "--quiet",
            "--set", f"job.input=builtin:{shape}",
            "--set", f"job.run_dir={run_dir}",
            "--set", f"job.seed={seed}",
            "--set", f"ingest.builtin_points={POINTS}",
            "--set", f"sample.size={POINTS}",
            "--set", f"segment.parts={parts}",
            "--set", "reconstruct.enabled=false"]
    for s in sets:
        args += ["--set", s]
    done = subprocess.run(args, capture_output=True, text=True)
    if done.returncode != 0:
        sys.exit(f"{shape} {kernel} seed {seed}: {done.stderr.strip()}")
    with open(os.path.join(run_dir, "report.json")) as f:
        seg = json.load(f)["stages"]["segment"]
    sizes = seg["part_sizes"]
    return seg["ari_vs_truth"], min(sizes) / sum(sizes)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--binary", default="target/release/medial-stream")
    ap.add_argument("--out", default="/tmp/eval-parts")
    a = ap.parse_args()
    print("| shape | true parts | medial kernel: ARI (seeds 1, 2, 3) / smallest part | "
          "heat kernel: ARI / smallest part |")
    print("|---|---|---|---|")
    for shape, parts in SHAPES:
        cells = []
        for kernel, sets in KERNELS:
            scores = [run(a.binary, a.out, shape, parts, kernel, sets, s) for s in SEEDS]
            aris = ", ".join(f"{ari:.2f}" for ari, _ in scores)
            smallest = min(share for _, share in scores)
            mean = statistics.mean(ari for ari, _ in scores)
            cells.append(f"{mean:.2f} ({aris}) / {100 * smallest:.1f} %")
        print(f"| `{shape}` | {parts} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
