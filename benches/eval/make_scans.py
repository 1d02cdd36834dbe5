#!/usr/bin/env python3
"""Build the evaluation set: simulated incomplete scans of the ground-truth meshes + a manifest.

    python benches/eval/make_scans.py [--data /work/shared/data] [--out /tmp/eval-set] [--seed 7]

For each shape of SHAPES (camel, spot, hand, bumps, plane) it simulates a 1-view and a 2-view
scan of `<shape>_mesh.ply` with the recipe of the data set's README ("How the files were
made"): pinhole cameras at centre + 2.5·diag·d (d a unit direction), 200 × 200 rays per camera
over a square field of view that just holds the bounding sphere, first hits only
(open3d's RaycastingScene), hits at more than 80° grazing angle dropped, Gaussian noise along
each ray (σ = 0.002 · bbox diagonal), normals by PCA over the 12 nearest noisy points (the
point itself included) of the merged cloud, each turned toward the camera that saw the point.

Camera directions come from one seeded generator per shape (numpy default_rng(seed, crc32 of
the name)): the first is uniform on the sphere, the second is uniform among the directions
60–120° away from it, so the two views overlap a little and leave a large part unseen. For
the hand both are drawn again until each is more than 30° from the two directions the data
set's own `hand_scan2v_*` used. The 1-view scan is the first camera of the 2-view scan
(same rays, same noise).

Writes `<shape>_sim1v.ply` and `<shape>_sim2v.ply` (binary LE, float x y z nx ny nz) into
the output directory and `manifest.json`, which lists every cloud of the evaluation set with
its truth mesh and kind:
  - "real scan": bunny_realscan_1view, bunny_realscan_4views (truth bunny_zipper_mesh, open at
    the bottom);
  - "simulated 2-view" (from the data set): hand_scan2v_clean, hand_scan2v_noisy;
  - "benchmark scan": bumps_benchscan (the Berger et al. benchmark's scanner simulation);
  - "simulated 1-view" / "simulated 2-view" (made here), with their cameras;
  - "complete": camel_10k, spot_10k, hand_10k.
Clouds of the data set are referenced in place, not copied. Same seed, same bytes.
"""

import argparse
import json
import os
import zlib

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from plyio import read_ply, write_cloud

SHAPES = ["camel", "spot", "hand", "bumps", "plane"]
RAYS = 200                 # rays per camera side
DISTANCE = 2.5             # camera distance from the centre, in bbox diagonals
GRAZING_DEG = 80.0         # hits with a larger angle between ray and normal are dropped
NOISE = 0.002              # depth noise σ, in bbox diagonals
KNN = 12                   # PCA neighbourhood
README_HAND_DIRS = [(0.25, -0.15, 1.0), (-0.45, 0.35, 0.8)]

DATA_SET_CLOUDS = [
    ("bunny_realscan_1view", "bunny_zipper_mesh", "real scan"),
    ("bunny_realscan_4views", "bunny_zipper_mesh", "real scan"),
    ("hand_scan2v_clean", "hand_mesh", "simulated 2-view"),
    ("hand_scan2v_noisy", "hand_mesh", "simulated 2-view"),
    ("bumps_benchscan", "bumps_mesh", "benchmark scan"),
    ("camel_10k", "camel_mesh", "complete"),
    ("spot_10k", "spot_mesh", "complete"),
    ("hand_10k", "hand_mesh", "complete"),
]


def unit(v):
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


def angle_deg(a, b):
    return np.degrees(np.arccos(np.clip(np.dot(unit(a), unit(b)), -1.0, 1.0)))


def camera_directions(name, seed):
    """Two unit directions for the shape, 60–120° apart; for the hand away from the README's."""
    rng = np.random.default_rng([seed, zlib.crc32(name.encode())])
    while True:
        d1 = unit(rng.normal(size=3))
        while True:
            d2 = unit(rng.normal(size=3))
            if 60.0 <= angle_deg(d1, d2) <= 120.0:
                break
        if name != "hand" or all(angle_deg(d, r) > 30.0 for d in (d1, d2) for r in README_HAND_DIRS):
            return d1, d2


def cast_view(scene, centre, diag, direction):
    """Cast one camera's RAYS × RAYS rays; returns (camera position, unit ray directions, ray depths t) of the kept hits."""
    origin = centre + DISTANCE * diag * direction
    forward = -direction
    helper = np.array([0.0, 0.0, 1.0]) if abs(forward[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    right = unit(np.cross(forward, helper))
    up = np.cross(right, forward)
    half = np.tan(np.arcsin(0.5 / DISTANCE))   # the bounding sphere (radius diag / 2) just fits
    s = np.linspace(-half, half, RAYS)
    u, v = np.meshgrid(s, s, indexing="xy")
    dirs = forward + u[..., None] * right + v[..., None] * up
    dirs = (dirs / np.linalg.norm(dirs, axis=-1, keepdims=True)).reshape(-1, 3)
    rays = np.hstack([np.broadcast_to(origin, dirs.shape), dirs]).astype(np.float32)
    hit = scene.cast_rays(o3d.core.Tensor(rays))
    t = hit["t_hit"].numpy().astype(np.float64)
    normals = hit["primitive_normals"].numpy().astype(np.float64)
    keep = np.isfinite(t)
    cos = np.abs(np.einsum("ij,ij->i", normals, dirs))
    keep &= cos >= np.cos(np.radians(GRAZING_DEG))
    return origin, dirs[keep], t[keep]


def pca_normals(points, toward):
    """PCA normals over the KNN nearest points, each turned toward its camera position `toward`."""
    _, idx = cKDTree(points).query(points, k=KNN)
    nbrs = points[idx] - points[idx].mean(axis=1, keepdims=True)
    _, vecs = np.linalg.eigh(np.einsum("nki,nkj->nij", nbrs, nbrs))
    normals = vecs[:, :, 0]
    flip = np.einsum("ij,ij->i", normals, toward - points) < 0
    normals[flip] *= -1
    return normals


def simulate(mesh_path, name, seed):
    """The two views of one shape: returns (camera records, noisy points, each point's camera position,
    each point's view index, bbox diagonal)."""
    vertices, _, faces, _ = read_ply(mesh_path)
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    centre, diag = (lo + hi) / 2, float(np.linalg.norm(hi - lo))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))
    rng = np.random.default_rng([seed, zlib.crc32(name.encode()), 1])
    cameras, points, origins, views = [], [], [], []
    for view, direction in enumerate(camera_directions(name, seed)):
        origin, dirs, t = cast_view(scene, centre, diag, direction)
        t = t + rng.normal(scale=NOISE * diag, size=t.shape)
        points.append(origin + t[:, None] * dirs)
        origins.append(np.broadcast_to(origin, dirs.shape))
        views.append(np.full(len(t), view))
        cameras.append({"direction": direction.round(6).tolist(), "position": origin.round(6).tolist(),
                        "points": int(len(t))})
    points, origins, views = np.vstack(points), np.vstack(origins), np.concatenate(views)
    return cameras, points, origins, views, diag


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", default="/work/shared/data", help="the developer data set")
    ap.add_argument("--out", default="/tmp/eval-set", help="output directory")
    ap.add_argument("--seed", type=int, default=7, help="seed of the camera directions and the noise")
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)
    data = os.path.abspath(args.data)

    entries = []
    for cloud, truth, kind in DATA_SET_CLOUDS:
        entries.append({"name": cloud, "cloud": os.path.join(data, cloud + ".ply"),
                        "truth": os.path.join(data, truth + ".ply"), "kind": kind, "source": "data set"})
    for shape in SHAPES:
        truth = os.path.join(data, shape + "_mesh.ply")
        cameras, points, origins, views, diag = simulate(truth, shape, args.seed)
        for nviews, label in ((1, "1v"), (2, "2v")):
            sel = views < nviews
            normals = pca_normals(points[sel], origins[sel])
            name = f"{shape}_sim{label}"
            path = os.path.join(os.path.abspath(args.out), name + ".ply")
            write_cloud(path, points[sel], normals, comments=[
                f"source: simulated {nviews}-view scan of {shape}_mesh.ply by benches/eval/make_scans.py, seed {args.seed}",
                f"noise: gaussian along the ray, sigma {NOISE * diag:.6g} ({NOISE} x bbox diagonal)",
                f"normals: PCA k={KNN} on the noisy points, turned toward the camera",
            ])
            entries.append({"name": name, "cloud": path, "truth": truth, "kind": f"simulated {nviews}-view",
                            "source": "make_scans.py", "seed": args.seed, "points": int(sel.sum()),
                            "noise_sigma": NOISE * diag, "cameras": cameras[:nviews]})
            print(f"{name}: {int(sel.sum())} points, cameras {[c['direction'] for c in cameras[:nviews]]}")
    manifest = os.path.join(args.out, "manifest.json")
    with open(manifest, "w") as f:
        json.dump({"clouds": entries}, f, indent=1)
    print(f"{len(entries)} clouds -> {manifest}")


if __name__ == "__main__":
    main()
