"""PLY input and output for the evaluation bench (numpy only).

Reads the data set's files and the meshes the bench writes: `format binary_little_endian`,
`element vertex` with scalar properties (any of the PLY scalar types; x y z and, where present,
nx ny nz are taken), an optional `element face` with `property list <count> <index>
vertex_indices` (triangles only). Other elements are not supported: the files the bench reads
have none.

Writes clouds as `float x y z nx ny nz` and meshes as `float x y z` + `element face` with
`property list uchar int vertex_indices`, the layout `medial-stream compare` and the data set
use.
"""

import numpy as np

_SCALARS = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


def _read_header(f):
    """Parse the header: a list of (element name, count, [(property, dtype or (count, index))])."""
    if f.readline().strip() != b"ply":
        raise ValueError("not a PLY file")
    elements = []
    while True:
        line = f.readline()
        if not line:
            raise ValueError("PLY header has no end_header")
        words = line.decode("ascii", "replace").split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "format":
            if words[1] != "binary_little_endian":
                raise ValueError(f"only binary_little_endian PLY is supported, not {words[1]}")
        elif words[0] == "element":
            elements.append((words[1], int(words[2]), []))
        elif words[0] == "property":
            if words[1] == "list":
                elements[-1][2].append((words[4], ("<" + _SCALARS[words[2]], "<" + _SCALARS[words[3]])))
            else:
                elements[-1][2].append((words[2], "<" + _SCALARS[words[1]]))
        elif words[0] == "end_header":
            return elements


def read_ply(path):
    """Read a PLY file: returns (points (n, 3) float64, normals (n, 3) or None, faces (m, 3) int64 or None,
    vertex record array with every vertex property)."""
    with open(path, "rb") as f:
        elements = _read_header(f)
        body = f.read()
    offset = 0
    vertex = None
    faces = None
    for name, count, props in elements:
        if any(isinstance(t, tuple) for _, t in props):
            if name != "face" or len(props) != 1:
                raise ValueError(f"{path}: unsupported list element {name}")
            count_type, index_type = props[0][1]
            rec = np.dtype([("n", count_type), ("v", index_type, 3)])
            arr = np.frombuffer(body, dtype=rec, count=count, offset=offset)
            if count and not np.all(arr["n"] == 3):
                raise ValueError(f"{path}: only triangle faces are supported")
            faces = arr["v"].astype(np.int64)
            offset += rec.itemsize * count
        else:
            rec = np.dtype([(p, t) for p, t in props])
            arr = np.frombuffer(body, dtype=rec, count=count, offset=offset)
            offset += rec.itemsize * count
            if name == "vertex":
                vertex = arr
    if vertex is None:
        raise ValueError(f"{path}: no vertex element")
    points = np.stack([vertex[c] for c in "xyz"], axis=1).astype(np.float64)
    names = vertex.dtype.names
    normals = None
    if all(c in names for c in ("nx", "ny", "nz")):
        normals = np.stack([vertex[c] for c in ("nx", "ny", "nz")], axis=1).astype(np.float64)
    return points, normals, faces, vertex


def write_cloud(path, points, normals, comments=()):
    """Write a cloud as binary LE PLY `float x y z nx ny nz`."""
    data = np.hstack([points, normals]).astype("<f4")
    header = ["ply", "format binary_little_endian 1.0"]
    header += [f"comment {c}" for c in comments]
    header += [f"element vertex {len(data)}"]
    header += [f"property float {p}" for p in ("x", "y", "z", "nx", "ny", "nz")]
    header += ["end_header", ""]
    with open(path, "wb") as f:
        f.write("\n".join(header).encode("ascii"))
        f.write(data.tobytes())


def write_mesh(path, vertices, faces, comments=()):
    """Write a triangle mesh as binary LE PLY: `float x y z`, `property list uchar int vertex_indices`."""
    vertices = np.asarray(vertices, dtype="<f4").reshape(-1, 3)
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    rec = np.dtype([("n", "u1"), ("v", "<i4", 3)])
    body = np.empty(len(faces), dtype=rec)
    body["n"] = 3
    body["v"] = faces
    header = ["ply", "format binary_little_endian 1.0"]
    header += [f"comment {c}" for c in comments]
    header += [f"element vertex {len(vertices)}", "property float x", "property float y", "property float z"]
    header += [f"element face {len(faces)}", "property list uchar int vertex_indices", "end_header", ""]
    with open(path, "wb") as f:
        f.write("\n".join(header).encode("ascii"))
        f.write(vertices.tobytes())
        f.write(body.tobytes())
