#!/usr/bin/env python3
"""Peer reconstructions of one oriented point cloud, for the evaluation bench.

    python benches/eval/peers.py CLOUD.ply OUT_DIR [--only NAME,...] [--timeout 1800]

Runs each peer of PEERS on the cloud's own normals and writes `OUT_DIR/<peer>.ply` (binary LE
PLY, `float x y z` + `element face` with `property list uchar int vertex_indices`, which
`medial-stream compare` reads) and `OUT_DIR/peers.json`: per peer its status ("ok" or
"failed"), its parameters, `seconds` (the reconstruction and its post-processing, measured in
the worker around the library call, without interpreter start-up, imports and file I/O),
`wall_seconds` (the whole worker process), the mesh size and, on failure, the error. Every
peer runs in a worker process of its own (`peers.py --worker PEER CLOUD OUT.ply`), so a crash,
a hang (`--timeout`) or a missing library fails that peer only.

Every peer runs on one thread (OMP_NUM_THREADS=1 and each library's own thread setting):
MeshLab's Poisson with more threads gives a slightly different mesh from run to run, and one
thread is the same for all peers. The peers:

  poisson_neumann    screened Poisson (Kazhdan & Hoppe 2013) through pymeshlab, MeshLab's
                     defaults: depth 8, full depth 5, scale 1.1, 1.5 samples per node, point
                     weight 4, 8 Gauss-Seidel iterations, B-spline degree 2, Neumann boundary.
                     Not trimmed.
  poisson_dirichlet  screened Poisson through pypoisson2 (PoissonRecon v18.74), the same
                     parameters as above but a Dirichlet boundary (the implicit function is
                     "outside" on the box), which closes open scans inside the box instead of
                     letting the surface run into its walls. Not trimmed.
  cgal_poisson       CGAL::poisson_surface_reconstruction_delaunay with CGAL's defaults
                     (spacing = average 6-NN distance, sm_angle 20, sm_radius 30,
                     sm_distance 0.375), the driver cgal_poisson.cpp built by setup.sh into
                     the venv's bin/.
  open3d_trim_fill   Open3D's Poisson (depth 8, scale 1.1, no linear fit) with the common
                     clean-up: vertices whose density (the number of input points that
                     support them) lies below the 5 % quantile are deleted (Open3D's tutorial
                     uses 1 %; 5 % was fixed before any run, not tuned on this set), then
                     pymeshfix (MeshFix) fills the holes, removes self-intersections and keeps
                     the largest component, which makes a closed manifold.
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

from plyio import read_ply, write_mesh

HERE = os.path.dirname(os.path.abspath(__file__))
DEPTH = 8
MESHLAB = {"depth": DEPTH, "fulldepth": 5, "cgdepth": 0, "scale": 1.1, "samplespernode": 1.5,
           "pointweight": 4.0, "iters": 8, "confidence": False, "preclean": False}
DENSITY_QUANTILE = 0.05


def poisson_neumann(points, normals, cloud):
    import pymeshlab

    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=points, v_normals_matrix=normals))
    ms.generate_surface_reconstruction_screened_poisson(threads=1, **MESHLAB)
    m = ms.current_mesh()
    return m.vertex_matrix(), m.face_matrix(), {"params": dict(MESHLAB, degree=2, boundary="neumann")}


def poisson_dirichlet(points, normals, cloud):
    from poisson import poisson_reconstruction

    params = {"depth": DEPTH, "full_depth": 5, "cg_depth": 0, "scale": 1.1, "samples_per_node": 1.5,
              "point_weight": 4.0, "iters": 8, "degree": 2, "confidence": False, "boundary": "dirichlet"}
    vertices, faces = poisson_reconstruction(points, normals, **params)
    return vertices, faces, {"params": params}


def cgal_poisson(points, normals, cloud):
    """Runs the C++ driver on the cloud file itself (it reads the PLY); its own timing replaces ours."""
    exe = os.environ.get("EVAL_CGAL_POISSON", os.path.join(sys.prefix, "bin", "cgal_poisson"))
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "mesh.ply")
        run = subprocess.run([exe, cloud, out], capture_output=True, text=True)
        if run.returncode != 0:
            raise RuntimeError(f"cgal_poisson exited {run.returncode}: {run.stderr.strip()[-2000:]}")
        report = json.loads(run.stdout.strip().splitlines()[-1])
        vertices, _, faces, _ = read_ply(out)
    return vertices, faces, {"params": {"spacing": report["spacing"], "spacing_knn": 6, "sm_angle": 20.0,
                                        "sm_radius": 30.0, "sm_distance": 0.375},
                             "seconds": report["seconds"]}


def open3d_trim_fill(points, normals, cloud):
    import numpy as np
    import open3d as o3d
    import pymeshfix

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    pcd.normals = o3d.utility.Vector3dVector(normals)
    mesh, density = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(
        pcd, depth=DEPTH, width=0, scale=1.1, linear_fit=False, n_threads=1)
    density = np.asarray(density)
    poisson_vertices = len(density)
    mesh.remove_vertices_by_mask(density < np.quantile(density, DENSITY_QUANTILE))
    trimmed = (len(mesh.vertices), len(mesh.triangles))
    fix = pymeshfix.MeshFix(np.asarray(mesh.vertices), np.asarray(mesh.triangles))
    fix.repair()
    return fix.points, fix.faces, {
        "params": {"depth": DEPTH, "scale": 1.1, "linear_fit": False, "density_quantile": DENSITY_QUANTILE,
                   "meshfix": "repair(joincomp=False, remove_smallest_components=True)"},
        "poisson_vertices": poisson_vertices, "trimmed_vertices": trimmed[0], "trimmed_faces": trimmed[1]}


PEERS = {
    "poisson_neumann": poisson_neumann,
    "poisson_dirichlet": poisson_dirichlet,
    "cgal_poisson": cgal_poisson,
    "open3d_trim_fill": open3d_trim_fill,
}


def worker(peer, cloud, out):
    """Reconstruct with one peer and write the mesh; prints one JSON line."""
    points, normals, _, _ = read_ply(cloud)
    if normals is None:
        raise SystemExit(f"{cloud}: no normals (nx ny nz)")
    t0 = time.perf_counter()
    vertices, faces, info = PEERS[peer](points, normals, cloud)
    seconds = info.pop("seconds", time.perf_counter() - t0)
    if len(faces) == 0:
        raise SystemExit(f"{peer}: empty mesh")
    write_mesh(out, vertices, faces, comments=[f"{peer} reconstruction of {os.path.basename(cloud)}"])
    print(json.dumps(dict(info, seconds=seconds, vertices=int(len(vertices)), faces=int(len(faces)))))


def run_peers(cloud, out_dir, names, timeout):
    """Run the named peers one after another in worker processes; returns and writes peers.json."""
    os.makedirs(out_dir, exist_ok=True)
    path = os.path.join(out_dir, "peers.json")
    results = {}
    if os.path.exists(path):
        with open(path) as f:
            results = json.load(f)
    env = dict(os.environ, OMP_NUM_THREADS="1")
    for name in names:
        mesh = os.path.join(out_dir, name + ".ply")
        if os.path.exists(mesh):
            os.remove(mesh)
        t0 = time.perf_counter()
        try:
            run = subprocess.run([sys.executable, os.path.abspath(__file__), "--worker", name, cloud, mesh],
                                 capture_output=True, text=True, timeout=timeout, env=env)
            wall = time.perf_counter() - t0
            if run.returncode == 0:
                entry = dict(json.loads(run.stdout.strip().splitlines()[-1]), status="ok", mesh=mesh)
            else:
                entry = {"status": "failed", "error": f"exit {run.returncode}: " + (run.stderr.strip() or run.stdout.strip())[-2000:]}
        except subprocess.TimeoutExpired:
            wall = time.perf_counter() - t0
            entry = {"status": "failed", "error": f"timed out after {timeout} s"}
        entry["wall_seconds"] = wall
        results[name] = entry
        shown = f"{entry['seconds']:.1f} s, {entry['faces']} faces" if entry["status"] == "ok" else entry["error"].splitlines()[-1]
        print(f"  {name}: {entry['status']} ({shown})", flush=True)
        with open(path, "w") as f:
            json.dump(results, f, indent=1)
    return results


def main():
    if len(sys.argv) == 5 and sys.argv[1] == "--worker":
        worker(*sys.argv[2:])
        return
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("cloud", help="oriented point cloud (PLY with nx ny nz)")
    ap.add_argument("out_dir", help="where the meshes and peers.json go")
    ap.add_argument("--only", help=f"comma-separated subset of {','.join(PEERS)}")
    ap.add_argument("--timeout", type=float, default=1800, help="seconds per peer (default 1800)")
    args = ap.parse_args()
    names = args.only.split(",") if args.only else list(PEERS)
    unknown = [n for n in names if n not in PEERS]
    if unknown:
        ap.error(f"unknown peer(s) {unknown}; known: {list(PEERS)}")
    run_peers(os.path.abspath(args.cloud), args.out_dir, names, args.timeout)


if __name__ == "__main__":
    main()
