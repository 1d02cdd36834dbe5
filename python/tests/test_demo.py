"""The Python package end to end: build the wheel, install it, run this file (`.ci/run` does).

Runs the demo hand from Python, loads the run and checks the arrays against each other and
against the files, and that bad jobs raise the library's errors. Plain asserts: no test
framework needed.
"""

import os
import sys
import tempfile

import numpy as np

import medial_stream as ms


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        run_dir = os.path.join(tmp, "run")
        job = {
            "job": {"input": "builtin:hand-missing", "run_dir": run_dir},
            "ingest": {"builtin_points": 1500},
            "eigen": {"count": 24},
            "diffusion": {"sources": [0, 7]},
            "reconstruct": {"voxel": 0.02},
        }
        filled = ms.check(job)
        assert filled["segment"]["parts"] == 6, filled["segment"]
        out = ms.run(job)
        assert out == ms.run(job), "a finished run is reused"
        r = ms.load_run(out)

        n = 1500
        assert r.labels.shape == (n,) and r.labels.dtype == np.int32
        parts = np.unique(r.labels)
        assert 2 <= len(parts) <= 6, parts
        w = r.input_index.shape[0]
        assert r.map.shape[0] == w and r.labels_working.shape == (w,)
        # The working points' parts are their input points' parts.
        assert (r.labels[r.input_index] == r.labels_working).all()
        assert r.eigenvectors.shape == (len(r.connected), len(r.eigenvalues)), r.eigenvectors.shape
        assert abs(r.eigenvalues[0] - 1.0) < 1e-6, r.eigenvalues[:3]
        assert sorted(r.distances) == [0, 7]
        assert r.distances[0].shape == (n,) and r.distances[0][0] == 0.0
        # No copies: the arrays are maps of the run's files.
        for a in (r.labels, r.map, r.eigenvectors):
            assert isinstance(a, np.memmap), type(a)
        pts = r.points
        assert pts.shape == (n, 3) and not pts.flags.writeable and not pts.flags.owndata
        wp = r.working_points
        assert np.allclose(wp, pts[r.input_index], atol=1e-6)
        normals = r.working_normals
        assert np.allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-4)
        v, f = r.mesh_vertices, r.mesh_faces
        assert v.shape[1] == 3 and f.shape[1] == 3 and len(f) > 100
        assert f.min() >= 0 and f.max() < len(v)
        # A closed mesh: every edge in exactly two triangles.
        edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
        _, counts = np.unique(edges, axis=0, return_counts=True)
        assert (counts == 2).all(), np.bincount(counts)
        report = r.report
        assert "segment" in report["stages"]

        # Bad jobs raise the library's one-line errors.
        try:
            ms.run({"job": {"input": "builtin:hand", "run_dir": run_dir}, "segment": {"partz": 3}})
        except ms.ConfigError as e:
            assert "partz" in str(e), e
            assert isinstance(e, ValueError)
        else:
            raise AssertionError("an unknown key must raise ConfigError")
        try:
            ms.run({"job": {"input": os.path.join(tmp, "missing.ply"), "run_dir": os.path.join(tmp, "r2")}})
        except ms.MedialStreamError as e:
            assert "missing.ply" in str(e), e
        else:
            raise AssertionError("a missing input must raise MedialStreamError")
        try:
            ms.load_run(tmp)
        except ms.MedialStreamError as e:
            assert "not a medial-stream run directory" in str(e)
        else:
            raise AssertionError("load_run of a non-run directory must raise")
    print(f"python ok: {n} points, {len(parts)} parts, mesh of {len(v)} vertices, {len(f)} faces")


if __name__ == "__main__":
    main()
    sys.exit(0)
