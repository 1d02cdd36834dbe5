"""medial-stream from Python: run a job, and load a finished run's arrays into NumPy.

    import medial_stream as ms
    run_dir = ms.run(overrides={"job": {"input": "builtin:hand-missing", "run_dir": "runs/demo"}})
    r = ms.load_run(run_dir)
    r.labels          # the part of every input point
    r.map             # the diffusion map, one row per working point (r.input_index says which)
    r.mesh_vertices, r.mesh_faces

`run` runs the job in this process (the Rust library; the GIL is released meanwhile) and
raises `ConfigError` (a `ValueError`) or `MedialStreamError` (a `RuntimeError`) with the
same one-line message the command line prints. `load_run` copies nothing: the `.npy` files
are opened with `mmap_mode="r"` and the PLY files are mapped as structured arrays, so a
run's arrays cost no memory until they are read.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any, Dict, Iterable, Mapping, Optional, Union

import numpy as np

from ._native import ConfigError, MedialStreamError, __version__
from ._native import check as _check
from ._native import run as _run

__all__ = [
    "run",
    "check",
    "load_run",
    "read_ply",
    "Run",
    "ConfigError",
    "MedialStreamError",
    "__version__",
]

PathLike = Union[str, "os.PathLike[str]"]
Overrides = Union[Mapping[str, Mapping[str, Any]], Iterable[str], None]


def _toml(value: Any) -> str:
    """A Python value as a TOML value, for a `section.key=value` override."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, (str, os.PathLike)):
        # JSON's string escapes are TOML's basic-string escapes.
        return json.dumps(os.fspath(value))
    if isinstance(value, Mapping):
        return "{" + ", ".join(f"{k} = {_toml(v)}" for k, v in value.items()) + "}"
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    raise TypeError(f"cannot write {type(value).__name__} {value!r} as a job value")


def _overrides(overrides: Overrides) -> list:
    """`{"section": {"key": value}}` (or `"section.key=value"` strings) as `--set` strings."""
    if overrides is None:
        return []
    if isinstance(overrides, Mapping):
        out = []
        for section, table in overrides.items():
            if not isinstance(table, Mapping):
                raise TypeError(
                    f"overrides[{section!r}] must be a table of keys, e.g. "
                    f"{{'{section}': {{'key': value}}}}"
                )
            out.extend(f"{section}.{key}={_toml(v)}" for key, v in table.items())
        return out
    return [str(s) for s in overrides]


def _config(config: Union[PathLike, Mapping, None], overrides: Overrides):
    """A job file path, or a job given as a dict (then it is all overrides)."""
    if isinstance(config, Mapping):
        return None, _overrides(config) + _overrides(overrides)
    return (os.fspath(config) if config is not None else None), _overrides(overrides)


def run(
    config: Union[PathLike, Mapping, None] = None,
    overrides: Overrides = None,
    force: bool = False,
) -> Path:
    """Run a job and return its run directory.

    `config` is a job file (TOML) or the job as a dict of tables, e.g.
    `{"job": {"input": "scan.ply"}, "segment": {"parts": 4}}`; `overrides` are applied
    after it, as `--set` would. A run directory that holds a finished run of the same job
    is reused stage by stage; `force=True` starts over in one made by another job.
    """
    path, sets = _config(config, overrides)
    return Path(_run(path, sets, force))


def check(config: Union[PathLike, Mapping, None] = None, overrides: Overrides = None) -> dict:
    """The job with every default filled in, or `ConfigError` saying what is wrong."""
    path, sets = _config(config, overrides)
    return json.loads(_check(path, sets))


_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


def read_ply(path: PathLike) -> Dict[str, np.ndarray]:
    """The elements of a binary little-endian PLY file as read-only structured arrays mapped
    from the file (no copy), by element name. A list property (a face's vertex indices) must
    have the same length in every element, as a triangle mesh's do; it becomes a
    fixed-size field.
    """
    path = os.fspath(path)
    elements = []
    with open(path, "rb") as f:
        if f.readline().strip() != b"ply":
            raise ValueError(f"{path}: not a PLY file")
        fmt = None
        while True:
            line = f.readline()
            if not line:
                raise ValueError(f"{path}: header has no end_header")
            words = line.decode("ascii", "replace").split()
            if not words:
                continue
            if words[0] == "format":
                fmt = words[1]
            elif words[0] == "element":
                elements.append((words[1], int(words[2]), []))
            elif words[0] == "property":
                if words[1] == "list":
                    elements[-1][2].append((words[4], words[2], words[3]))
                else:
                    elements[-1][2].append((words[2], words[1], None))
            elif words[0] == "end_header":
                break
        offset = f.tell()
    if fmt != "binary_little_endian":
        raise ValueError(f"{path}: {fmt} PLY; only binary_little_endian is mapped")
    data = np.memmap(path, mode="r")
    out = {}
    for name, count, props in elements:
        fields = []
        at = offset
        for prop, kind, item in props:
            if item is None:
                fields.append((prop, "<" + _PLY_TYPES[kind]))
                continue
            # The list's length, read from the first element.
            head = np.dtype(fields) if fields else None
            first = at + (head.itemsize if head is not None else 0)
            n = int(np.frombuffer(data, dtype="<" + _PLY_TYPES[kind], count=1, offset=first)[0]) if count else 0
            fields.append((prop + "_count", "<" + _PLY_TYPES[kind]))
            fields.append((prop, "<" + _PLY_TYPES[item], (n,)))
        dtype = np.dtype(fields)
        array = np.ndarray((count,), dtype=dtype, buffer=data, offset=offset)
        for prop, kind, item in props:
            if item is not None and count and (array[prop + "_count"] != array[prop].shape[1]).any():
                raise ValueError(f"{path}: element {name}: lists of different lengths")
        out[name] = array
        offset += count * dtype.itemsize
    return out


def _columns(array: np.ndarray, names) -> Optional[np.ndarray]:
    """Fields `names` of a structured array as an (n, k) view, when they are consecutive
    fields of one type (x y z, nx ny nz); else a copy."""
    if not all(n in (array.dtype.names or ()) for n in names):
        return None
    kinds = {array.dtype[n] for n in names}
    offsets = [array.dtype.fields[n][1] for n in names]
    kind = next(iter(kinds))
    if len(kinds) == 1 and all(b - a == kind.itemsize for a, b in zip(offsets, offsets[1:])):
        first = array[names[0]]
        return np.lib.stride_tricks.as_strided(
            first, shape=(len(array), len(names)), strides=(array.itemsize, kind.itemsize), writeable=False
        )
    return np.stack([array[n] for n in names], axis=1)


class Run:
    """A finished run's outputs, loaded lazily and without copies (see the module's doc)."""

    def __init__(self, run_dir: PathLike):
        self.dir = Path(run_dir)
        if not (self.dir / "manifest.json").is_file():
            raise MedialStreamError(f"{self.dir}: not a medial-stream run directory (no manifest.json)")

    def _npy(self, rel: str) -> Optional[np.ndarray]:
        p = self.dir / rel
        return np.load(p, mmap_mode="r") if p.is_file() else None

    @property
    def report(self) -> dict:
        """`report.json`: per-stage statistics and timings."""
        return json.loads((self.dir / "report.json").read_text())

    # The arrays of 03-sample .. 07-segment (see the README's table of outputs).
    labels = property(lambda self: self._npy("07-segment/labels.npy"), doc="Part of every input point.")
    labels_working = property(lambda self: self._npy("07-segment/labels_working.npy"), doc="Part of every working point.")
    map = property(lambda self: self._npy("06-diffusion/map.npy"), doc="Diffusion map: one row per working point.")
    eigenvalues = property(lambda self: self._npy("05-eigen/eigenvalues.npy"), doc="Spectrum of the normalised kernel.")
    eigenvectors = property(lambda self: self._npy("05-eigen/eigenvectors.npy"), doc="One column per eigenvalue.")
    connected = property(lambda self: self._npy("05-eigen/connected.npy"), doc="Working points the eigenvectors' rows are.")
    degree = property(lambda self: self._npy("05-eigen/degree.npy"), doc="Kernel row sums.")
    input_index = property(lambda self: self._npy("03-sample/input_index.npy"), doc="Input index of each working point.")
    nearest_working = property(lambda self: self._npy("03-sample/nearest_working.npy"), doc="Working point of each input point.")

    @property
    def distances(self) -> Dict[int, np.ndarray]:
        """Diffusion distance fields over the input points, by source point."""
        out = {}
        for p in sorted((self.dir / "06-diffusion").glob("distance-*.npy")):
            out[int(p.stem.split("-", 1)[1])] = np.load(p, mmap_mode="r")
        return out

    def _ply(self, rel: str) -> Optional[Dict[str, np.ndarray]]:
        p = self.dir / rel
        return read_ply(p) if p.is_file() else None

    @property
    def working_points(self) -> np.ndarray:
        """Positions of the working points, (n, 3)."""
        return _columns(self._ply("03-sample/working.ply")["vertex"], ["x", "y", "z"])

    @property
    def working_normals(self) -> Optional[np.ndarray]:
        """Oriented normals of the working points, (n, 3)."""
        return _columns(self._ply("03-sample/working.ply")["vertex"], ["nx", "ny", "nz"])

    @property
    def points(self) -> np.ndarray:
        """Positions of every input point, (N, 3), from `07-segment/segments.ply`."""
        return _columns(self._ply("07-segment/segments.ply")["vertex"], ["x", "y", "z"])

    @property
    def mesh_vertices(self) -> Optional[np.ndarray]:
        """The reconstructed mesh's vertices, (V, 3); None when the job made no mesh."""
        mesh = self._ply("09-reconstruct/mesh.ply")
        return None if mesh is None else _columns(mesh["vertex"], ["x", "y", "z"])

    @property
    def mesh_faces(self) -> Optional[np.ndarray]:
        """The reconstructed mesh's triangles as vertex indices, (F, 3)."""
        mesh = self._ply("09-reconstruct/mesh.ply")
        if mesh is None:
            return None
        face = mesh["face"]
        return face[face.dtype.names[-1]]

    def __repr__(self) -> str:
        return f"medial_stream.Run({str(self.dir)!r})"


def load_run(run_dir: PathLike) -> Run:
    """A finished run's outputs (`Run`), read lazily from `run_dir` without copies."""
    return Run(run_dir)
