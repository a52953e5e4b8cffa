"""Point clouds and their PLY files.

`PointCloud` holds points with colours and optional normals (what `iimdepth.reconstruct` builds);
`write_ply` writes one as binary little-endian PLY (x, y, z float32; nx, ny, nz float32; red, green,
blue uint8), atomically, readable by MeshLab, CloudCompare, Open3D, trimesh; `read_ply` reads binary
little-endian or ASCII vertex PLY files.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from iimdepth.errors import InputError, one_line
from iimdepth.io.atomic import atomic_path

__all__ = ["PointCloud", "write_ply", "read_ply"]


@dataclass(frozen=True, eq=False)
class PointCloud:
    """Points ``(N, 3)`` float32 with colours ``(N, 3)`` uint8 and optional normals ``(N, 3)`` float32."""

    points: np.ndarray
    colours: np.ndarray
    normals: np.ndarray | None = None
    unit: str = ""

    def __post_init__(self) -> None:
        p, c = self.points, self.colours
        if not isinstance(p, np.ndarray) or p.ndim != 2 or p.shape[1] != 3:
            raise InputError(f"points must be an (N, 3) array, got {getattr(p, 'shape', type(p))}")
        if not isinstance(c, np.ndarray) or c.shape != p.shape or c.dtype != np.uint8:
            raise InputError(f"colours must be (N, 3) uint8 like the points {p.shape}, got "
                             f"{getattr(c, 'shape', None)} {getattr(c, 'dtype', None)}")
        if self.normals is not None and self.normals.shape != p.shape:
            raise InputError(f"normals must match the points {p.shape}, got {self.normals.shape}")

    def __len__(self) -> int:
        return self.points.shape[0]

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return self.points.min(axis=0), self.points.max(axis=0)


_PLY_TYPES = {"float": "f4", "float32": "f4", "double": "f8", "float64": "f8", "uchar": "u1", "uint8": "u1",
              "char": "i1", "int8": "i1", "ushort": "u2", "uint16": "u2", "short": "i2", "int16": "i2",
              "uint": "u4", "uint32": "u4", "int": "i4", "int32": "i4"}


def write_ply(path: str | os.PathLike, cloud: PointCloud, *, comment: str | None = None) -> Path:
    """Write `cloud` as a binary little-endian PLY (atomically: temporary name, then rename)."""
    if not isinstance(cloud, PointCloud):
        raise InputError(f"write_ply takes a PointCloud, got {type(cloud).__name__}")
    names = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if cloud.normals is not None:
        names += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    names += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    rec = np.empty(len(cloud), dtype=names)
    rec["x"], rec["y"], rec["z"] = cloud.points.T
    if cloud.normals is not None:
        rec["nx"], rec["ny"], rec["nz"] = cloud.normals.T
    rec["red"], rec["green"], rec["blue"] = cloud.colours.T
    header = ["ply", "format binary_little_endian 1.0", "comment written by iimdepth"]
    if cloud.unit:
        header.append(f"comment unit {cloud.unit}")
    if comment:
        header += [f"comment {line}" for line in comment.splitlines()]
    header.append(f"element vertex {len(cloud)}")
    for n, t in names:
        header.append(f"property {'float' if t == '<f4' else 'uchar'} {n}")
    header.append("end_header")
    # a PLY header is ASCII: a scene or optics name such as "20×/0.5 µ-lens" is kept as \xd7 escapes
    data = ("\n".join(header) + "\n").encode("ascii", "backslashreplace") + rec.tobytes()
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def read_ply(path: str | os.PathLike) -> PointCloud:
    """Read a binary little-endian or ASCII vertex PLY (x, y, z; optional normals and colours)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    raw = path.read_bytes()
    end = raw.find(b"end_header")
    if not raw.startswith(b"ply") or end < 0:
        raise InputError(f"{path}: not a PLY file (no 'ply' magic or 'end_header')")
    newline = raw.find(b"\n", end)
    if newline < 0:  # 'end_header' as the file's last bytes: no line of vertices follows
        raise InputError(f"{path}: truncated PLY (nothing after 'end_header')")
    body_start = newline + 1
    lines = raw[:end].decode("ascii", "replace").splitlines()
    fmt, unit = None, ""
    elements: list[list] = []  # [name, count, [(property, type) or (property, None) for a list]]
    for line in lines:
        tok = line.split()
        if not tok:
            continue
        if tok[0] == "format":
            fmt = tok[1] if len(tok) > 1 else ""  # a bare 'format' line: unsupported, said below
        elif tok[0] == "comment" and len(tok) >= 3 and tok[1] == "unit":
            unit = tok[2]
        elif tok[0] == "element" and len(tok) >= 3:
            try:
                count = int(tok[2])
            except ValueError:
                raise InputError(f"{path}: bad element line {line!r}") from None
            if count < 0:  # numpy reads count -1 as 'all there is': a negative count was read as the whole file
                raise InputError(f"{path}: bad element line {line!r} (a negative count)")
            elements.append([tok[1], count, []])
        elif tok[0] == "property" and elements and len(tok) >= 3:
            kind = None if tok[1] == "list" else _PLY_TYPES.get(tok[1], "?")
            elements[-1][2].append((tok[-1], kind))
    which = [i for i, e in enumerate(elements) if e[0] == "vertex"]
    if not which:
        raise InputError(f"{path}: no vertex element in the PLY header")
    before, (_, n, props) = elements[: which[0]], elements[which[0]]
    for prop, kind in props:
        if kind is None or kind == "?":
            raise InputError(f"{path}: unsupported vertex property {prop!r} (a list or an unknown type)")
    if fmt == "binary_little_endian":
        # elements before the vertices (a camera, say) are skipped; their size is known unless they hold lists
        offset = body_start
        for name, count, eprops in before:
            if any(kind in (None, "?") for _, kind in eprops):
                raise InputError(f"{path}: the element {name!r} before the vertices holds a list or an unknown "
                                 f"type; only fixed-size elements can come before them")
            offset += count * np.dtype([(f"p{i}", "<" + kind) for i, (_, kind) in enumerate(eprops)]).itemsize
        dt = np.dtype([(name, "<" + t) for name, t in props])
        if len(raw) - offset < n * dt.itemsize:
            raise InputError(f"{path}: truncated PLY ({n} vertices of {dt.itemsize} bytes declared)")
        rec = np.frombuffer(raw, dtype=dt, count=n, offset=offset)
    elif fmt == "ascii":
        skip = sum(count for _, count, _ in before)  # one line per item of each element before the vertices
        rows = [r for r in raw[body_start:].split(b"\n")[skip : skip + n] if r.strip()]
        try:  # no rows (no vertices): no table for numpy to warn about ("input contained no data")
            table = np.loadtxt([r.decode("ascii") for r in rows], ndmin=2) if rows else np.zeros((0, len(props)))
        except ValueError as exc:  # words for numbers, rows of unequal length, bytes beyond ASCII
            raise InputError(f"{path}: ASCII PLY vertices unreadable ({one_line(exc)[:200]})") from None
        if table.shape[1] != len(props):
            raise InputError(f"{path}: ASCII PLY vertices have {table.shape[1]} values each, the header declares "
                             f"{len(props)} properties")
        if table.shape[0] < n:
            raise InputError(f"{path}: truncated PLY ({n} vertices declared, {table.shape[0]} found)")
        rec = {name: table[:, i] for i, (name, _) in enumerate(props)}
    else:
        raise InputError(f"{path}: unsupported PLY format {fmt!r}")
    names = [p[0] for p in props]
    if not {"x", "y", "z"} <= set(names):
        raise InputError(f"{path}: PLY vertices lack x, y, z")
    pts = np.stack([np.asarray(rec[k], np.float32) for k in ("x", "y", "z")], axis=1)
    if {"red", "green", "blue"} <= set(names):
        col = np.stack([np.asarray(rec[k]) for k in ("red", "green", "blue")], axis=1).astype(np.uint8)
    else:
        col = np.full(pts.shape, 200, np.uint8)
    nrm = None
    if {"nx", "ny", "nz"} <= set(names):
        nrm = np.stack([np.asarray(rec[k], np.float32) for k in ("nx", "ny", "nz")], axis=1)
    return PointCloud(points=pts, colours=col, normals=nrm, unit=unit)
