#!/usr/bin/env python3
"""Whole-pipeline figures: run `medial-stream --config CONFIG` RUNS times, each into a fresh
temporary run directory, under /usr/bin/time -v; print the whole command's wall time and peak
RSS, and each stage's wall seconds from report.json, as min / median.

    python3 benches/pipeline.py [BINARY [CONFIG [RUNS]]]

Defaults: target/release/medial-stream, config/demo.toml, 5. Standard library only.
"""
import json
import os
import statistics
import sys
import tempfile

import timev


def main():
    binary = sys.argv[1] if len(sys.argv) > 1 else "target/release/medial-stream"
    config = sys.argv[2] if len(sys.argv) > 2 else "config/demo.toml"
    runs = int(sys.argv[3]) if len(sys.argv) > 3 else 5
    wall, rss, stages = [], [], {}
    order = []
    for _ in range(runs):
        with tempfile.TemporaryDirectory() as tmp:
            run_dir = os.path.join(tmp, "run")
            p, w, r = timev.run([binary, "--config", config,
                                 "--set", f'job.run_dir="{run_dir}"', "--quiet"])
            if p.returncode != 0:
                sys.exit(f"run failed ({p.returncode}):\n{p.stderr}")
            wall.append(w)
            rss.append(r)
            report = json.load(open(os.path.join(run_dir, "report.json")))
            for t in report["timings"]:
                if t["stage"] not in stages:
                    order.append(t["stage"])
                stages.setdefault(t["stage"], []).append(t["wall_seconds"])

    def mm(v):
        return f"{min(v):.3f} / {statistics.median(v):.3f}"

    print(f"pipeline: {binary} --config {config}, {runs} runs, fresh run dir each")
    print(f"pipeline: whole command wall s (min / median) {mm(wall)}; "
          f"peak RSS MiB (min / median) {min(rss):.1f} / {statistics.median(rss):.1f}")
    for s in order:
        print(f"pipeline: stage {s:10s} wall s (min / median) {mm(stages[s])}")


if __name__ == "__main__":
    main()
