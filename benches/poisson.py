#!/usr/bin/env python3
"""Screened Poisson reconstruction of a point cloud with normals: the reference point of issue 5.

    python3 benches/poisson.py CLOUD.ply OUT.ply [--depth 8] [--point-weight 4] [--threads 1]
                               [--samples-per-node 1.5] [--json]

Runs Kazhdan & Hoppe's screened Poisson reconstruction (2013) through pymeshlab (MeshLab's
filter `generate_surface_reconstruction_screened_poisson`) or, when pymeshlab is not
installed, open3d (`TriangleMesh.create_from_point_cloud_poisson`), on the cloud's own normals,
and writes the mesh as binary PLY (`element face` with `vertex_indices`, which
`medial-stream compare` reads). The mesh is not trimmed by density: screened Poisson closes
the unseen parts of a scan, as our reconstruction does.

Prints the backend and its version, the parameters, the vertex and face counts, the
reconstruction time (wall clock and CPU time of the reconstruction call alone, and wall
clock of load + reconstruct + save) and the peak resident set size of this process (`getrusage` high-water mark, before
and after the reconstruction: the difference is what the reconstruction added on top of the
interpreter, the library and the loaded cloud).

Neither library is a dependency of the crate. Install one into a throw-away venv:

    python3 -m venv /tmp/poisson-venv && /tmp/poisson-venv/bin/pip install pymeshlab
    # or: /tmp/poisson-venv/bin/pip install open3d

Then compare with the ground truth:

    /tmp/poisson-venv/bin/python benches/poisson.py ../shared/data/camel_10k.ply /tmp/camel_poisson.ply
    medial-stream compare /tmp/camel_poisson.ply ../shared/data/camel_mesh.ply
"""

import argparse
import json
import resource
import sys
import time


def cpu_seconds():
    """User + system CPU time of this process so far (all threads)."""
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def peak_rss_bytes():
    """This process's peak resident set size (Linux reports ru_maxrss in KiB)."""
    kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return kib * 1024 if sys.platform != "darwin" else kib


def ply_has_normals(path):
    """Whether the PLY header declares vertex properties nx ny nz (MeshLab would silently
    make normals up otherwise)."""
    props, element = set(), None
    with open(path, "rb") as f:
        for raw in f:
            words = raw.decode("latin-1").split()
            if words[:1] == ["end_header"]:
                break
            if words[:1] == ["element"] and len(words) >= 2:
                element = words[1]
            elif words[:1] == ["property"] and element == "vertex":
                props.add(words[-1])
    return {"nx", "ny", "nz"} <= props


def with_pymeshlab(args):
    import pymeshlab

    ms = pymeshlab.MeshSet()
    t0 = time.perf_counter()
    ms.load_new_mesh(args.cloud)
    points = ms.current_mesh().vertex_number()
    rss_before = peak_rss_bytes()
    c1 = cpu_seconds()
    t1 = time.perf_counter()
    ms.generate_surface_reconstruction_screened_poisson(
        depth=args.depth,
        pointweight=args.point_weight,
        samplespernode=args.samples_per_node,
        threads=args.threads,
        preclean=False,
    )
    t2 = time.perf_counter()
    c2 = cpu_seconds()
    rss_after = peak_rss_bytes()
    mesh = ms.current_mesh()
    ms.save_current_mesh(
        args.out,
        binary=True,
        save_vertex_normal=False,
        save_vertex_color=False,
        save_vertex_quality=False,
        save_face_color=False,
        save_face_quality=False,
        save_wedge_texcoord=False,
        save_wedge_normal=False,
    )
    t3 = time.perf_counter()
    version = getattr(pymeshlab, "__version__", None) or _dist_version("pymeshlab")
    return {
        "backend": f"pymeshlab {version}",
        "points": points,
        "vertices": mesh.vertex_number(),
        "faces": mesh.face_number(),
        "reconstruct_seconds": t2 - t1,
        "reconstruct_cpu_seconds": c2 - c1,
        "total_seconds": t3 - t0,
        "peak_rss_before": rss_before,
        "peak_rss_after": rss_after,
    }


def with_open3d(args):
    import open3d as o3d

    t0 = time.perf_counter()
    pcd = o3d.io.read_point_cloud(args.cloud)
    if not pcd.has_normals():
        sys.exit(f"{args.cloud}: the cloud has no normals (screened Poisson needs them)")
    rss_before = peak_rss_bytes()
    c1 = cpu_seconds()
    t1 = time.perf_counter()
    mesh, _densities = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(
        pcd,
        depth=args.depth,
        scale=1.1,
        linear_fit=False,
        n_threads=args.threads,
    )
    t2 = time.perf_counter()
    c2 = cpu_seconds()
    rss_after = peak_rss_bytes()
    o3d.io.write_triangle_mesh(args.out, mesh, write_ascii=False, write_vertex_normals=False)
    t3 = time.perf_counter()
    return {
        "backend": f"open3d {o3d.__version__}",
        "points": len(pcd.points),
        "vertices": len(mesh.vertices),
        "faces": len(mesh.triangles),
        "reconstruct_seconds": t2 - t1,
        "reconstruct_cpu_seconds": c2 - c1,
        "total_seconds": t3 - t0,
        "peak_rss_before": rss_before,
        "peak_rss_after": rss_after,
    }


def _dist_version(name):
    try:
        from importlib.metadata import version

        return version(name)
    except Exception:  # noqa: BLE001 - a version string is only for the report
        return "unknown version"


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("cloud", help="point cloud PLY with nx ny nz")
    p.add_argument("out", help="output mesh PLY")
    p.add_argument("--depth", type=int, default=8, help="octree depth (default 8)")
    p.add_argument(
        "--point-weight",
        type=float,
        default=4.0,
        help="screening weight (pymeshlab only; 0 is unscreened Poisson; default 4)",
    )
    p.add_argument(
        "--samples-per-node",
        type=float,
        default=1.5,
        help="minimum samples per octree node (pymeshlab only; default 1.5)",
    )
    p.add_argument(
        "--threads",
        type=int,
        default=1,
        help="threads (default 1: MeshLab's Poisson with more threads gives a slightly different "
        "mesh from run to run; one thread is byte-for-byte reproducible)",
    )
    p.add_argument(
        "--backend",
        choices=["auto", "pymeshlab", "open3d"],
        default="auto",
        help="auto: pymeshlab if it imports, else open3d",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    args = p.parse_args()

    if args.cloud.lower().endswith(".ply") and not ply_has_normals(args.cloud):
        sys.exit(f"{args.cloud}: no vertex normals nx ny nz (screened Poisson needs them)")
    runners = {"pymeshlab": with_pymeshlab, "open3d": with_open3d}
    order = ["pymeshlab", "open3d"] if args.backend == "auto" else [args.backend]
    result = None
    for name in order:
        try:
            __import__(name)
        except ImportError:
            continue
        result = runners[name](args)
        break
    if result is None:
        sys.exit("neither pymeshlab nor open3d is installed (see the docstring: pip install one)")

    result.update(
        {
            "cloud": args.cloud,
            "out": args.out,
            "depth": args.depth,
            "threads": args.threads,
        }
    )
    if args.json:
        print(json.dumps(result, indent=2))
        return
    mib = 1024 * 1024
    print(f"backend:      {result['backend']} (screened Poisson, depth {args.depth}, "
          f"{args.threads} threads)")
    print(f"cloud:        {args.cloud} ({result['points']} points)")
    print(f"mesh:         {args.out} ({result['vertices']} vertices, {result['faces']} faces)")
    print(f"time:         {result['reconstruct_seconds']:.3f} s reconstruction "
          f"({result['reconstruct_cpu_seconds']:.3f} s CPU), "
          f"{result['total_seconds']:.3f} s with load and save")
    print(f"peak RSS:     {result['peak_rss_after'] / mib:.1f} MiB "
          f"({result['peak_rss_before'] / mib:.1f} MiB before the reconstruction, "
          f"+{(result['peak_rss_after'] - result['peak_rss_before']) / mib:.1f} MiB)")


if __name__ == "__main__":
    main()
