"""A reader for legacy VTK ``DATASET POLYDATA`` files (numpy only), the format 3D Slicer writes models in.

meshio reads no legacy POLYDATA (it exits the process instead), and trimesh hands ``.vtk`` to
meshio, so :func:`read` reads it. The format is the one in "VTK File Formats" (the VTK User's
Guide, legacy section) and VTK's own vtkDataReader.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from shared.errors import ConfigError

# Legacy type names; "long" is 64-bit as VTK writes it on Linux and macOS.
DTYPES = {
    "unsigned_char": "u1",
    "char": "i1",
    "unsigned_short": "u2",
    "short": "i2",
    "unsigned_int": "u4",
    "int": "i4",
    "unsigned_long": "u8",
    "long": "i8",
    "float": "f4",
    "double": "f8",
    "vtkidtype": "i4",
    "vtktypeint8": "i1",
    "vtktypeuint8": "u1",
    "vtktypeint16": "i2",
    "vtktypeuint16": "u2",
    "vtktypeint32": "i4",
    "vtktypeuint32": "u4",
    "vtktypeint64": "i8",
    "vtktypeuint64": "u8",
    "vtktypefloat32": "f4",
    "vtktypefloat64": "f8",
}
CELL_SECTIONS = ("VERTICES", "LINES", "POLYGONS", "TRIANGLE_STRIPS")


class VtkError(ConfigError):
    """A legacy VTK file that cannot be read; the message names the file and what is wrong."""


@dataclasses.dataclass(frozen=True, eq=False)
class PolyData:
    points: np.ndarray  # (N, 3) float64
    triangles: np.ndarray  # (F, 3) int32: POLYGONS fan-triangulated, TRIANGLE_STRIPS split
    lines: tuple[np.ndarray, ...]  # each LINES cell: point indices (int64) along the polyline
    polygons: tuple[np.ndarray, ...]  # each POLYGONS cell as written
    point_data: dict[str, np.ndarray]  # SCALARS/VECTORS/NORMALS/FIELD arrays over points, by name
    cell_data: dict[str, np.ndarray]  # the same over cells (in file order: verts, lines, polys, strips)
    title: str
    binary: bool


def _header(data: bytes, path: Path) -> tuple[str, bool, str, int]:
    """(title, binary, dataset type, offset after the DATASET line)."""
    lines: list[str] = []
    pos = 0
    while len(lines) < 4 and pos < len(data):
        end = data.find(b"\n", pos)
        end = len(data) if end < 0 else end
        text = data[pos:end].decode("latin-1").strip()
        pos = end + 1
        if text or len(lines) == 1:  # the title may be empty, other header lines may not
            lines.append(text)
    if len(lines) < 4 or not lines[0].lower().startswith("# vtk datafile version"):
        raise VtkError(f"VTK file {path}: not a legacy VTK file (no '# vtk DataFile Version' header)")
    mode = lines[2].upper()
    if mode not in ("ASCII", "BINARY"):
        raise VtkError(f"VTK file {path}: third line must be ASCII or BINARY, got {lines[2][:40]!r}")
    words = lines[3].split()
    if len(words) != 2 or words[0].upper() != "DATASET":
        raise VtkError(f"VTK file {path}: expected 'DATASET <type>', got {lines[3][:40]!r}")
    return lines[1], mode == "BINARY", words[1].upper(), pos


def is_polydata(path: str | Path) -> bool:
    """Whether a file is legacy VTK with ``DATASET POLYDATA`` (reads only its first kilobyte)."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            head = f.read(1024)
        return _header(head, path)[2] == "POLYDATA"
    except (OSError, VtkError):
        return False


class _Cursor:
    def __init__(self, data: bytes, pos: int, binary: bool, path: Path) -> None:
        self.data, self.pos, self.binary, self.path = data, pos, binary, path

    def error(self, what: str) -> VtkError:
        return VtkError(f"VTK file {self.path}: {what}")

    def raw_line(self) -> str | None:
        if self.pos >= len(self.data):
            return None
        end = self.data.find(b"\n", self.pos)
        end = len(self.data) if end < 0 else end
        text = self.data[self.pos : end].decode("latin-1").strip()
        self.pos = end + 1
        return text

    def line(self) -> str | None:
        """The next non-blank line, or None at the end."""
        while True:
            text = self.raw_line()
            if text is None or text:
                return text

    def peek(self) -> str | None:
        pos = self.pos
        text = self.line()
        self.pos = pos
        return text

    def values(self, count: int, type_name: str, what: str) -> np.ndarray:
        """``count`` values of a legacy type, in ASCII or big-endian binary."""
        t = type_name.lower()
        if t == "bit":
            if self.binary:
                nbytes = (count + 7) // 8
                raw = self._bytes(nbytes, what)
                return np.unpackbits(np.frombuffer(raw, np.uint8))[:count].astype(np.uint8)
            return self._ascii(count, np.dtype(np.uint8), what)
        if t not in DTYPES:
            raise self.error(f"{what}: unknown data type {type_name!r}")
        dtype = np.dtype(">" + DTYPES[t])
        if self.binary:
            raw = self._bytes(count * dtype.itemsize, what)
            return np.frombuffer(raw, dtype).astype(dtype.newbyteorder("="))
        return self._ascii(count, dtype.newbyteorder("="), what)

    def _bytes(self, nbytes: int, what: str) -> bytes:
        if self.pos + nbytes > len(self.data):
            raise self.error(f"{what}: file ends {self.pos + nbytes - len(self.data)} bytes early")
        raw = self.data[self.pos : self.pos + nbytes]
        self.pos += nbytes
        return raw

    def _ascii(self, count: int, dtype: np.dtype, what: str) -> np.ndarray:
        tokens: list[bytes] = []
        while len(tokens) < count:
            if self.pos >= len(self.data):
                raise self.error(f"{what}: file ends after {len(tokens)} of {count} values")
            end = self.data.find(b"\n", self.pos)
            end = len(self.data) if end < 0 else end
            tokens.extend(self.data[self.pos : end].split())
            self.pos = end + 1
        if len(tokens) != count:
            raise self.error(f"{what}: {len(tokens)} values where {count} were expected")
        try:
            return np.array(tokens, dtype=np.float64 if dtype.kind == "f" else np.int64).astype(dtype)
        except ValueError as exc:
            raise self.error(f"{what}: {exc}") from None


def _int(word: str, cursor: _Cursor, what: str) -> int:
    try:
        value = int(word)
    except ValueError:
        raise cursor.error(f"{what}: {word!r} is not an integer") from None
    if value < 0:
        raise cursor.error(f"{what}: negative count {value}")
    return value


def _words(line: str, n: int, cursor: _Cursor) -> list[str]:
    words = line.split()
    if len(words) < n:
        raise cursor.error(f"expected {n} fields in {line[:60]!r}")
    return words


def _cells(cursor: _Cursor, words: list[str], n_points: int) -> list[np.ndarray]:
    """The cells of one VERTICES/LINES/POLYGONS/TRIANGLE_STRIPS section, each as point indices."""
    section = words[0].upper()
    first = _int(words[1], cursor, section)
    size = _int(words[2], cursor, section)
    nxt = cursor.peek()
    if nxt is not None and nxt.upper().startswith("OFFSETS"):  # VTK 5.1: offsets, then connectivity
        cursor.line()
        offsets = cursor.values(first, _words(nxt, 2, cursor)[1], f"{section} OFFSETS").astype(np.int64)
        conn_line = cursor.line() or ""
        if not conn_line.upper().startswith("CONNECTIVITY"):
            raise cursor.error(f"{section}: expected CONNECTIVITY after OFFSETS, got {conn_line[:40]!r}")
        conn = cursor.values(size, _words(conn_line, 2, cursor)[1], f"{section} CONNECTIVITY")
        conn = conn.astype(np.int64)
        if first == 0:
            cells: list[np.ndarray] = []
        else:
            if offsets[0] != 0 or offsets[-1] != size or (np.diff(offsets) < 0).any():
                raise cursor.error(f"{section}: OFFSETS do not run from 0 to {size}")
            cells = [conn[offsets[i] : offsets[i + 1]] for i in range(first - 1)]
    else:
        flat = cursor.values(size, "int", section).astype(np.int64)
        cells = []
        k0 = int(flat[0]) + 1 if size else 0
        if first and k0 > 0 and size == first * k0 and (flat[::k0] == k0 - 1).all():  # one cell size
            cells = list(flat.reshape(first, k0)[:, 1:])
        else:
            pos = 0
            for _ in range(first):
                if pos >= size:
                    raise cursor.error(f"{section}: {first} cells do not fit in {size} values")
                k = int(flat[pos])
                if k < 0 or pos + 1 + k > size:
                    raise cursor.error(f"{section}: cell of {k} points overruns the section")
                cells.append(flat[pos + 1 : pos + 1 + k])
                pos += 1 + k
            if pos != size:
                raise cursor.error(f"{section}: {size - pos} values left over after {first} cells")
    for c in cells:
        if len(c) and (c.min() < 0 or c.max() >= n_points):
            raise cursor.error(f"{section}: a cell refers to a point outside 0..{n_points - 1}")
    return cells


def _triangulate(polygons: list[np.ndarray], strips: list[np.ndarray]) -> np.ndarray:
    tris = []
    for poly in polygons:
        if len(poly) >= 3:  # a fan from the first corner
            tris.append(np.column_stack([np.full(len(poly) - 2, poly[0]), poly[1:-1], poly[2:]]))
    for strip in strips:
        if len(strip) >= 3:
            t = np.column_stack([strip[:-2], strip[1:-1], strip[2:]])
            t[1::2, :2] = t[1::2, 1::-1]  # every other triangle is flipped to keep one orientation
            tris.append(t)
    if not tris:
        return np.zeros((0, 3), np.int32)
    return np.concatenate(tris).astype(np.int32)


def _skip_metadata(cursor: _Cursor) -> None:
    """A METADATA block runs to the first empty line."""
    while True:
        text = cursor.raw_line()
        if text is None or text == "":
            return


def _field(cursor: _Cursor, words: list[str], store: dict[str, np.ndarray]) -> None:
    n_arrays = _int(_words(" ".join(words), 3, cursor)[2], cursor, "FIELD")
    for _ in range(n_arrays):
        header = cursor.line()
        if header is None:
            raise cursor.error("FIELD: file ends inside the field data")
        if header.upper() == "METADATA":
            _skip_metadata(cursor)
            header = cursor.line() or ""
        if header.upper().startswith("NULL_ARRAY"):
            continue
        name, ncomp, ntuples, type_name = _words(header, 4, cursor)[:4]
        ncomp_i = _int(ncomp, cursor, f"FIELD array {name}")
        ntuples_i = _int(ntuples, cursor, f"FIELD array {name}")
        if type_name.lower() in ("string", "utf8_string"):
            if cursor.binary:  # length-prefixed strings; nothing here needs them
                raise cursor.error(f"FIELD array {name}: binary string arrays are not supported")
            for _ in range(ncomp_i * ntuples_i):  # one string a line
                if cursor.raw_line() is None:
                    raise cursor.error(f"FIELD array {name}: file ends inside its strings")
            continue
        values = cursor.values(ncomp_i * ntuples_i, type_name, f"FIELD array {name}")
        store[name] = values.reshape(ntuples_i, ncomp_i) if ncomp_i > 1 else values
        if (cursor.peek() or "").upper() == "METADATA":
            cursor.line()
            _skip_metadata(cursor)


def _attribute(cursor: _Cursor, words: list[str], n: int, store: dict[str, np.ndarray]) -> None:
    """One attribute of a POINT_DATA/CELL_DATA section over ``n`` points or cells."""
    kind = words[0].upper()
    if kind == "SCALARS":
        name, type_name = _words(" ".join(words), 3, cursor)[1:3]
        ncomp = _int(words[3], cursor, f"SCALARS {name}") if len(words) > 3 else 1
        if (cursor.peek() or "").upper().startswith("LOOKUP_TABLE"):
            cursor.line()
        values = cursor.values(n * ncomp, type_name, f"SCALARS {name}")
        store[name] = values.reshape(n, ncomp) if ncomp > 1 else values
    elif kind == "COLOR_SCALARS":
        name, ncomp_s = _words(" ".join(words), 3, cursor)[1:3]
        ncomp_i = _int(ncomp_s, cursor, f"COLOR_SCALARS {name}")
        cursor.values(n * ncomp_i, "unsigned_char" if cursor.binary else "float", f"COLOR_SCALARS {name}")
    elif kind == "LOOKUP_TABLE":
        name, size = _words(" ".join(words), 3, cursor)[1:3]
        size_i = _int(size, cursor, f"LOOKUP_TABLE {name}")
        cursor.values(size_i * 4, "unsigned_char" if cursor.binary else "float", f"LOOKUP_TABLE {name}")
    elif kind in ("VECTORS", "NORMALS", "TENSORS", "TENSORS6"):
        name, type_name = _words(" ".join(words), 3, cursor)[1:3]
        ncomp = {"VECTORS": 3, "NORMALS": 3, "TENSORS": 9, "TENSORS6": 6}[kind]
        store[name] = cursor.values(n * ncomp, type_name, f"{kind} {name}").reshape(n, ncomp)
    elif kind == "TEXTURE_COORDINATES":
        name, dim, type_name = _words(" ".join(words), 4, cursor)[1:4]
        dim_i = _int(dim, cursor, f"TEXTURE_COORDINATES {name}")
        store[name] = cursor.values(n * dim_i, type_name, f"TEXTURE_COORDINATES {name}").reshape(n, dim_i)
    elif kind in ("GLOBAL_IDS", "PEDIGREE_IDS"):
        name, type_name = _words(" ".join(words), 3, cursor)[1:3]
        store[name] = cursor.values(n, type_name, f"{kind} {name}")
    elif kind == "FIELD":
        _field(cursor, words, store)
    else:
        raise cursor.error(f"unknown attribute {kind!r}")


def read(path: str | Path) -> PolyData:
    """A legacy VTK POLYDATA file's points, triangles, polylines and point/cell arrays.

    It reads ASCII and BINARY (big-endian, as the format says); ``POINTS n float|double|...``;
    ``POLYGONS``, ``TRIANGLE_STRIPS``, ``LINES`` and ``VERTICES`` both in the classic layout
    (``n size`` then ``count i j k ...`` per cell) and in VTK 5.1's
    ``OFFSETS``/``CONNECTIVITY`` layout. Polygons are fan-triangulated and strips
    split into triangles. ``POINT_DATA``/``CELL_DATA`` attributes, ``FIELD``
    arrays and ``METADATA`` blocks are parsed past; point and cell arrays are
    kept by name (a centreline's ``Radius``, for instance).
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise VtkError(f"VTK file not found: {path}") from None
    except OSError as exc:
        raise VtkError(f"VTK file {path}: cannot read: {exc}") from None
    title, binary, dataset, pos = _header(data, path)
    if dataset != "POLYDATA":
        raise VtkError(f"VTK file {path}: DATASET {dataset}, expected POLYDATA")
    cursor = _Cursor(data, pos, binary, path)
    points: np.ndarray | None = None
    cells: dict[str, list[np.ndarray]] = {s: [] for s in CELL_SECTIONS}
    point_data: dict[str, np.ndarray] = {}
    cell_data: dict[str, np.ndarray] = {}
    store: dict[str, np.ndarray] | None = None  # the attribute section we are in, if any
    n_attr = 0
    while (line := cursor.line()) is not None:
        words = line.split()
        key = words[0].upper()
        if key == "POINTS":
            n, type_name = _words(line, 3, cursor)[1:3]
            n_points = _int(n, cursor, "POINTS")
            points = cursor.values(3 * n_points, type_name, "POINTS").reshape(n_points, 3).astype(np.float64)
            store = None
        elif key in CELL_SECTIONS:
            if points is None:
                raise cursor.error(f"{key} before POINTS")
            _words(line, 3, cursor)
            cells[key].extend(_cells(cursor, words, len(points)))
            store = None
        elif key in ("POINT_DATA", "CELL_DATA"):
            n_attr = _int(_words(line, 2, cursor)[1], cursor, key)
            store = point_data if key == "POINT_DATA" else cell_data
        elif key == "METADATA":
            _skip_metadata(cursor)
        elif key == "FIELD" and store is None:
            _field(cursor, words, {})  # dataset-level field data (e.g. a time value)
        elif store is not None:
            _attribute(cursor, words, n_attr, store)
        else:
            raise cursor.error(f"unexpected section {key!r}")
    if points is None:
        raise VtkError(f"VTK file {path}: no POINTS")
    if not np.isfinite(points).all():
        raise VtkError(f"VTK file {path}: POINTS has non-finite coordinates")
    return PolyData(
        points=points,
        triangles=_triangulate(cells["POLYGONS"], cells["TRIANGLE_STRIPS"]),
        lines=tuple(c for c in cells["LINES"] if len(c) >= 2),
        polygons=tuple(cells["POLYGONS"]),
        point_data=point_data,
        cell_data=cell_data,
        title=title,
        binary=binary,
    )
