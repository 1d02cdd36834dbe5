#!/usr/bin/env python3
"""Area-uniform samples of a triangle mesh with face normals, as a binary LE float PLY:
the large clouds of the README's scale runs.

    python3 benches/sample_mesh.py ../shared/data/camel_mesh.ply /tmp/camel_2m.ply 2000000

Reads binary little-endian meshes with `float x y z` vertices and `uchar int` triangle lists
(the data set's meshes); seed 7. Needs numpy.
"""
import re
import sys

import numpy as np
src, dst, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
b = open(src, 'rb').read()
h = b.index(b'end_header\n') + len(b'end_header\n')
head = b[:h].decode()
nv = int(re.search(r"element vertex (\d+)", head).group(1))
nf = int(re.search(r"element face (\d+)", head).group(1))
v = np.frombuffer(b, dtype='<f4', count=nv*3, offset=h).reshape(nv, 3).astype(np.float64)
rec = np.frombuffer(b, dtype=np.dtype([('c', 'u1'), ('i', '<i4', 3)]), count=nf, offset=h + nv*12)
assert (rec['c'] == 3).all()
f = rec['i']
a, bb, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
cr = np.cross(bb - a, c - a)
area = np.linalg.norm(cr, axis=1)
nrm = cr / area[:, None]
rng = np.random.default_rng(7)
hdr = f"ply\nformat binary_little_endian 1.0\nelement vertex {n}\nproperty float x\nproperty float y\nproperty float z\nproperty float nx\nproperty float ny\nproperty float nz\nend_header\n"
prob = area / area.sum()
# Written in pieces of 5M points, so that a 100M-point cloud needs no more memory than a 5M
# one; a cloud of at most 5M points is the same draw as in one piece.
PIECE = 5_000_000
with open(dst, 'wb') as o:
    o.write(hdr.encode())
    for start in range(0, n, PIECE):
        k = min(PIECE, n - start)
        idx = rng.choice(nf, size=k, p=prob)
        u, w = rng.random(k), rng.random(k)
        s = np.sqrt(u)
        p = (1 - s)[:, None] * a[idx] + (s * (1 - w))[:, None] * bb[idx] + (s * w)[:, None] * c[idx]
        o.write(np.hstack([p, nrm[idx]]).astype('<f4').tobytes())
