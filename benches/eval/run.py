#!/usr/bin/env python3
"""Run the evaluation: peers and our default job on every cloud of the set, scored against the truth.

    python benches/eval/run.py [--manifest /tmp/eval-set/manifest.json] [--out /tmp/eval-out]
                               [--only NAME,...] [--skip-peers] [--skip-ours] [--jobs 1]
                               [--label ours] [--ours-set KEY=VALUE ...] [--views] [--fresh]
                               [--binary PATH]

For each cloud of the manifest (written by make_scans.py):
  1. peers (peers.py) into OUT/clouds/<name>/peers/, unless --skip-peers (then the meshes and
     peers.json already there are reused);
  2. ours: `medial-stream --quiet --set job.input=CLOUD --set job.run_dir=OUT/clouds/<name>/<label>
     [--set KEY=VALUE for each --ours-set]`, with --views also `--set normals.viewpoints=[...]`
     from the manifest's cameras (simulated scans only; the others run without); its mesh is
     <run>/09-reconstruct/mesh.ply. A rerun
     reuses every stage that medial-stream finds complete. Different overrides need a
     different --label (its own run directory), so variants sit side by side; --fresh deletes
     the run directory first. Our time is the wall time of the process (kept from the earlier
     run when every stage was reused; marked when only some stages were). Our segmentation's
     part sizes over the input points come from the segment stage's report
     (`part_sizes_full`, in report.json) or, for a build that does not report them, are
     counted from <run>/07-segment/segments.ply;
  3. every mesh scored with `medial-stream compare MESH TRUTH --json` (cached in
     OUT/clouds/<name>/scores/ while the mesh, the truth and the binary are unchanged). Keys
     that this build of `compare` does not print yet (fscore, precision, recall,
     normal_consistency, self_intersections) are left empty; area_ratio is then computed from
     the two summaries' areas;
  4. OUT/previews/<name>.png: input cloud, ours, the best peer (lowest Chamfer) and the truth,
     from the first camera's side (or the side the normals face, or an oblique view for a
     complete cloud) and from the opposite side.
Results of earlier runs in OUT/results.json are kept and updated, so clouds and labels can be
run at different times; OUT/results.md is rewritten from all of them.
"""

import argparse
import concurrent.futures
import datetime
import json
import os
import shutil
import subprocess
import sys
import time

import numpy as np

from peers import PEERS, run_peers
from plyio import read_ply
from preview import side_by_side

HERE = os.path.dirname(os.path.abspath(__file__))
DEFAULT_BINARY = os.path.join(os.path.dirname(os.path.dirname(HERE)), "target", "release", "medial-stream")
QUALITY_KEYS = ("fscore", "precision", "recall", "normal_consistency", "area_ratio", "self_intersections")


def log(msg):
    print(f"[{datetime.datetime.now():%H:%M:%S}] {msg}", flush=True)


def read_json(path, default=None):
    if os.path.exists(path):
        with open(path) as f:
            return json.load(f)
    return default


def write_json(path, value):
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(value, f, indent=1)
    os.replace(tmp, path)


def seed_run_dir(source, run_dir):
    """Start `run_dir` as a copy of the run directory `source` (another label's), so that our job
    reruns only the stages whose inputs or settings differ: every stage checks its fingerprint
    against the manifest, and a stage the overrides touch (and everything after it) is
    recomputed. The copy's lock file is left out; the source is not touched."""
    if not os.path.isdir(source):
        raise SystemExit(f"--seed-from: {source} is not a run directory (run that label first)")
    shutil.rmtree(run_dir, ignore_errors=True)
    shutil.copytree(source, run_dir, ignore=shutil.ignore_patterns("lock"))


def run_ours(entry, run_dir, overrides, binary, fresh, views=False):
    """Run (or resume) our default job; returns a dict with status, mesh, time and segmentation."""
    record_path = run_dir + ".run.json"
    if fresh:
        shutil.rmtree(run_dir, ignore_errors=True)
    previous = read_json(record_path, {})
    cmd = [binary, "--quiet", "--set", f"job.input={json.dumps(entry['cloud'])}", "--set", f"job.run_dir={json.dumps(run_dir)}"]
    if views and entry.get("cameras"):
        eyes = [c["position"] for c in entry["cameras"]]
        cmd += ["--set", f"normals.viewpoints={json.dumps(eyes)}"]
    for kv in overrides:
        cmd += ["--set", kv]
    t0 = time.perf_counter()
    with open(run_dir + ".log", "w") as logfile:
        run = subprocess.run(cmd, stdout=logfile, stderr=subprocess.STDOUT)
    wall = time.perf_counter() - t0
    built = datetime.datetime.fromtimestamp(os.path.getmtime(binary)).isoformat(timespec="seconds")
    result = {"command": cmd, "overrides": overrides, "run_dir": run_dir, "binary_built": built}
    if run.returncode != 0:
        with open(run_dir + ".log") as f:
            tail = f.read()[-2000:]
        return dict(result, status="failed", error=f"exit {run.returncode}: {tail.strip()}")
    report = read_json(os.path.join(run_dir, "report.json"))
    timings = report.get("timings", [])
    reused = sum(1 for t in timings if t.get("reused"))
    if timings and reused == len(timings) and previous.get("status") == "ok":
        wall, timed = previous["seconds"], previous["timed"]
    else:
        timed = "a whole run" if reused == 0 else f"a run that reused {reused} of {len(timings)} stages"
    mesh = os.path.join(run_dir, "09-reconstruct", "mesh.ply")
    listed = [o["path"] for o in report.get("outputs", [])]
    if "09-reconstruct/mesh.ply" not in listed or not os.path.exists(mesh):
        return dict(result, status="failed", error=f"no 09-reconstruct/mesh.ply in {run_dir} (report lists {listed})")
    result.update(status="ok", mesh=mesh, seconds=wall, timed=timed,
                  peak_rss_bytes=max((t.get("peak_rss_bytes", 0) for t in timings), default=None),
                  stage_seconds={t["stage"]: t["wall_seconds"] for t in timings},
                  segmentation=segmentation(run_dir, report),
                  reconstruct={k: report["stages"]["reconstruct"].get(k) for k in ("parts", "balls", "h")})
    write_json(record_path, {k: result[k] for k in ("status", "seconds", "timed", "command")})
    return result


def segmentation(run_dir, report):
    """Part sizes of our segmentation: the segment stage's `part_sizes_full` (over the input
    points; `part_sizes`, over the working set, where only those are reported), else counted
    from the per-point labels of 07-segment/segments.ply. Returns None without either."""
    seg = report["stages"]["segment"]
    sizes, source = seg.get("part_sizes_full") or seg.get("part_sizes"), "report.json"
    path = os.path.join(run_dir, "07-segment", "segments.ply")
    if sizes is None:
        if not os.path.exists(path):
            return None
        sizes, source = np.bincount(np.asarray(read_ply(path)[3]["label"])).tolist(), "07-segment/segments.ply"
    sizes = sorted((int(n) for n in sizes if n > 0), reverse=True)
    return {"parts": seg.get("parts"), "parts_requested": seg.get("parts_requested"), "sizes": sizes,
            "sizes_from": source, "points": sum(sizes),
            "smallest_percent": 100.0 * sizes[-1] / sum(sizes) if sizes else None}


def score(mesh, truth, cache_path, binary):
    """`medial-stream compare --json`, cached while mesh, truth and binary are unchanged."""
    key = [[os.path.getsize(p), os.path.getmtime(p)] for p in (mesh, truth, binary)]
    cached = read_json(cache_path)
    if cached and cached.get("_key") == key:
        return cached
    run = subprocess.run([binary, "compare", mesh, truth, "--json"], capture_output=True, text=True)
    if run.returncode != 0:
        return {"_error": f"compare exited {run.returncode}: {run.stderr.strip()[-1000:]}"}
    out = dict(json.loads(run.stdout), _key=key)
    write_json(cache_path, out)
    return out


def metrics(cmp):
    """The numbers the tables show, from one compare output."""
    if "_error" in cmp:
        return {"score_error": cmp["_error"]}
    s, r = cmp["mesh"]["summary"], cmp["reference"]["summary"]
    m = {"chamfer_percent": cmp["chamfer_percent"], "hausdorff_percent": cmp["hausdorff_percent"],
         "components": s["components"], "genus": s["genus"], "closed_manifold": s["closed_manifold"],
         "boundary_edges": s["boundary_edges"], "vertices": s["vertices"], "faces": s["faces"], "area": s["area"]}
    for k in QUALITY_KEYS:
        m[k] = cmp.get(k)
    if m["area_ratio"] is None:
        m["area_ratio"], m["area_ratio_from"] = s["area"] / r["area"], "summaries"
    return m


def preview_view(entry, points, normals):
    """The first camera's direction, else the side the normals face on average, else an oblique view."""
    if entry.get("cameras"):
        return np.array(entry["cameras"][0]["direction"]), ("seen side", "opposite side")
    mean = normals.mean(axis=0)
    if np.linalg.norm(mean) > 0.3:
        return mean / np.linalg.norm(mean), ("side the normals face", "opposite side")
    return np.array([0.6, 0.5, 0.62]), ("view", "opposite side")


def make_preview(entry, methods, ours_label, png):
    points, normals, _, _ = read_ply(entry["cloud"])
    peers_ok = [(m["chamfer_percent"], name) for name, m in methods.items()
                if name in PEERS and m.get("status") == "ok" and "chamfer_percent" in m]
    panels = [(f"{entry['name']} ({len(points)} pts)", "cloud", (points, normals))]
    for name in [ours_label] + ([min(peers_ok)[1]] if peers_ok else []):
        m = methods.get(name, {})
        if m.get("status") == "ok" and "chamfer_percent" in m:
            v, _, f, _ = read_ply(m["mesh"])
            panels.append((f"{name}: Chamfer {m['chamfer_percent']:.3f} %", "mesh", (v, f)))
        else:
            panels.append((name, None, "failed" if m else "not run"))
    tv, _, tf, _ = read_ply(entry["truth"])
    panels.append(("truth", "mesh", (tv, tf)))
    view, labels = preview_view(entry, points, normals)
    side_by_side(png, panels, view, labels)


def evaluate(entry, args, earlier):
    """Peers, ours, scores and the preview for one cloud; `earlier` is its methods from an earlier
    results.json (kept unless rerun). Returns its record for results.json."""
    name = entry["name"]
    base = os.path.join(args.out, "clouds", name)
    os.makedirs(os.path.join(base, "scores"), exist_ok=True)
    peer_dir = os.path.join(base, "peers")
    if args.skip_peers:
        peers = read_json(os.path.join(peer_dir, "peers.json"), {})
    else:
        log(f"{name}: peers")
        peers = run_peers(entry["cloud"], peer_dir, list(PEERS), args.timeout)
    methods = dict(earlier)
    for peer, p in peers.items():
        methods[peer] = {"status": p["status"], "seconds": p.get("seconds"), "mesh": p.get("mesh"),
                         "error": p.get("error"), "params": p.get("params")}
    if not args.skip_ours:
        log(f"{name}: ours ({args.label})")
        if args.seed_from:
            seed_run_dir(os.path.join(base, args.seed_from), os.path.join(base, args.label))
        methods[args.label] = run_ours(entry, os.path.join(base, args.label), args.ours_set, args.binary, args.fresh,
                                     args.views)
        if methods[args.label]["status"] != "ok":
            log(f"{name}: ours failed: {methods[args.label]['error'].splitlines()[-1]}")
    for method, m in methods.items():
        if m["status"] == "ok" and not os.path.exists(m["mesh"]):
            m.update(status="failed", error=f"mesh {m['mesh']} is gone")
        if m["status"] == "ok":
            m.update(metrics(score(m["mesh"], entry["truth"], os.path.join(base, "scores", method + ".json"), args.binary)))
    png = os.path.join(args.out, "previews", name + ".png")
    os.makedirs(os.path.dirname(png), exist_ok=True)
    try:
        make_preview(entry, methods, args.label, png)
    except Exception as e:  # noqa: BLE001 - a picture must not lose the numbers
        log(f"{name}: preview failed: {e}")
        png = None
    log(f"{name}: done")
    return {"methods": methods, "preview": png}


def fmt(value, spec):
    return "—" if value is None else format(value, spec)


def ordered(names):
    """Our labels first (in the order given), then the peers in PEERS order."""
    return [n for n in names if n not in PEERS] + [p for p in PEERS if p in names]


def table_rows(methods):
    rows = []
    for name in ordered(list(methods)):
        m = methods[name]
        if m.get("status") != "ok" or "chamfer_percent" not in m:
            why = (m.get("error") or m.get("score_error") or "").strip().splitlines()
            rows.append(f"| {name} | failed: {why[-1][:120] if why else ''} |" + " |" * 8)
            continue
        genus = ", ".join("open" if g is None else str(g) for g in m["genus"][:6]) + (" …" if len(m["genus"]) > 6 else "")
        closed = "yes" if m["closed_manifold"] else f"no ({m['boundary_edges']} boundary edges)"
        area = fmt(m["area_ratio"], ".3f") + ("*" if m.get("area_ratio_from") else "")
        partial = "†" if "reused" in m.get("timed", "") else ""
        rows.append(f"| {name} | {m['chamfer_percent']:.3f} | {m['hausdorff_percent']:.2f} | "
                    f"{fmt(m['fscore'], '.3f')} | {fmt(m['normal_consistency'], '.3f')} | {area} | "
                    f"{m['components']} | {genus} | {closed} | {fmt(m.get('seconds'), '.1f')}{partial} |")
    return rows


def write_markdown(results, path):
    clouds = results["clouds"]
    methods = []
    for c in clouds.values():
        methods += [m for m in c["methods"] if m not in methods]
    methods = ordered(methods)
    lines = ["# Evaluation results", "",
             f"Written {results['updated']} by benches/eval/run.py; binary {results['binary']} "
             f"(repository at {results['commit']}). Distances in % of the truth's bounding-box diagonal; "
             "F@1% and NC from `medial-stream compare` (— where this build does not print them); "
             "area ratio = mesh area / truth area (* = computed from the two summaries); time in seconds "
             "(peers: one thread, the library call; ours: the whole process, default threads; † = a run "
             "that reused some stages, see the line under the table).", "",
             "## Chamfer % (lower is better; best per cloud in bold)", "",
             "| cloud | kind | " + " | ".join(methods) + " |", "|---|---|" + "---|" * len(methods)]
    for name, c in clouds.items():
        vals = {m: c["methods"][m].get("chamfer_percent") for m in methods if m in c["methods"]}
        best = min((v for v in vals.values() if v is not None), default=None)
        cells = []
        for m in methods:
            v = vals.get(m)
            cells.append("—" if v is None else (f"**{v:.3f}**" if v == best else f"{v:.3f}"))
        lines.append(f"| {name} | {c['kind']} | " + " | ".join(cells) + " |")
    for name, c in clouds.items():
        lines += ["", f"## {name}", "",
                  f"{c['kind']}, {c['points']} points; truth `{os.path.basename(c['truth'])}`; cloud `{c['cloud']}`", "",
                  "| method | Chamfer % | Hausdorff % | F@1% | NC | area ratio | components | genus | closed | time s |",
                  "|---|---|---|---|---|---|---|---|---|---|"]
        lines += table_rows(c["methods"])
        for label in ordered(list(c["methods"])):
            m = c["methods"][label]
            seg = m.get("segmentation")
            if seg and seg.get("sizes"):
                asked = f" of {seg['parts_requested']} requested" if seg.get("parts_requested") else ""
                lines += ["", f"{label}: {len(seg['sizes'])} segments{asked}, smallest part "
                          f"**{seg['smallest_percent']:.2f} %** of {seg['points']} points "
                          f"(sizes {', '.join(str(s) for s in seg['sizes'])}); "
                          f"time from {m.get('timed')}; overrides: {' '.join(m['overrides']) or 'none'}; "
                          f"binary built {m.get('binary_built')}"]
        if c.get("preview"):
            lines += ["", f"![{name}]({os.path.relpath(c['preview'], os.path.dirname(path))})"]
    with open(path, "w") as f:
        f.write("\n".join(lines) + "\n")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--manifest", default="/tmp/eval-set/manifest.json", help="written by make_scans.py")
    ap.add_argument("--out", default="/tmp/eval-out", help="output directory")
    ap.add_argument("--only", help="comma-separated cloud names (default: all of the manifest)")
    ap.add_argument("--skip-peers", action="store_true", help="reuse the peer meshes already in OUT")
    ap.add_argument("--skip-ours", action="store_true", help="do not run ours (earlier results are kept)")
    ap.add_argument("--fresh", action="store_true",
                    help="delete our run directory first, so that our time is that of a whole run")
    ap.add_argument("--label", default="ours", help="name of our variant: its run directory and table row")
    ap.add_argument("--ours-set", action="append", default=[], metavar="KEY=VALUE",
                    help="extra `--set` for our job (repeatable); give the variant its own --label")
    ap.add_argument("--views", action="store_true",
                    help="give our job the manifest's cameras as normals.viewpoints (its lines of sight); "
                         "give the variant its own --label")
    ap.add_argument("--seed-from", metavar="LABEL",
                    help="start the variant's run directory as a copy of LABEL's (e.g. ours), so that only the "
                         "stages its --ours-set touches rerun (a reconstruct-only variant takes seconds, not "
                         "minutes); its time is then partial (†)")
    ap.add_argument("--binary", default=DEFAULT_BINARY, help=f"medial-stream binary (default {DEFAULT_BINARY})")
    ap.add_argument("--jobs", type=int, default=1, help="clouds processed at once (default 1)")
    ap.add_argument("--timeout", type=float, default=1800, help="seconds per peer (default 1800)")
    args = ap.parse_args()
    args.out = os.path.abspath(args.out)
    if (args.ours_set or args.views) and args.label == "ours":
        ap.error("--ours-set and --views change the job: give the variant its own --label")
    if args.label in PEERS:
        ap.error(f"--label {args.label} is the name of a peer")
    if args.seed_from and (args.seed_from == args.label or args.fresh):
        ap.error("--seed-from needs a label other than --label, and no --fresh")

    entries = read_json(args.manifest)["clouds"]
    order = {e["name"]: i for i, e in enumerate(entries)}
    if args.only:
        wanted = args.only.split(",")
        unknown = set(wanted) - {e["name"] for e in entries}
        if unknown:
            ap.error(f"not in the manifest: {sorted(unknown)}")
        entries = [e for e in entries if e["name"] in wanted]
    os.makedirs(args.out, exist_ok=True)
    results_path = os.path.join(args.out, "results.json")
    results = read_json(results_path, {"clouds": {}})
    commit = subprocess.run(["git", "-C", os.path.dirname(os.path.dirname(HERE)), "rev-parse", "--short", "HEAD"],
                            capture_output=True, text=True).stdout.strip() or "unknown"

    with concurrent.futures.ThreadPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        futures = {pool.submit(evaluate, e, args, results["clouds"].get(e["name"], {}).get("methods", {})): e
                   for e in entries}
        for future in concurrent.futures.as_completed(futures):
            e = futures[future]
            record = future.result()
            results["clouds"][e["name"]] = {
                "kind": e["kind"], "cloud": e["cloud"], "truth": e["truth"],
                "points": int(read_ply(e["cloud"])[0].shape[0]), **record}
            results["clouds"] = dict(sorted(results["clouds"].items(), key=lambda kv: order.get(kv[0], len(order))))
            results.update(updated=datetime.datetime.now().isoformat(timespec="seconds"),
                           binary=args.binary, commit=commit)
            write_json(results_path, results)
            write_markdown(results, os.path.join(args.out, "results.md"))
    log(f"wrote {results_path} and {os.path.join(args.out, 'results.md')}")


if __name__ == "__main__":
    sys.exit(main())
