"""INRIA 3DGS PLY reader and writer.

Binary little-endian files (what every 3DGS trainer writes) take a fast path: the header is parsed here
and the body is read through a numpy memmap of a structured dtype, so only the rows that are used are
converted. ASCII and big-endian files go through plyfile.

Property layout (INRIA): ``x y z [nx ny nz] f_dc_0..2 f_rest_0..(3*(K-1)-1) opacity scale_0..2 rot_0..3``.
``f_rest`` is channel-major: all R coefficients of degrees 1..d, then all G, then all B.
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError
from .model import Gaussians, activate, deactivate

PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}
FORMATS = ("ascii", "binary_little_endian", "binary_big_endian")
REQUIRED = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity",
            "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
NORMALS = ["nx", "ny", "nz"]
MAX_HEADER_BYTES = 1 << 20


@dataclass
class PlyElement:
    name: str
    count: int
    properties: list[tuple[str, str]] = field(default_factory=list)  # (name, numpy type code or "list")

    def dtype(self, byte_order: str) -> np.dtype:
        return np.dtype([(n, byte_order + t) for n, t in self.properties])


@dataclass
class PlyHeader:
    format: str
    elements: list[PlyElement]
    header_size: int  # bytes up to and including the end_header line
    comments: list[str]

    def element(self, name: str) -> PlyElement | None:
        return next((e for e in self.elements if e.name == name), None)


def read_header(path: str | Path) -> PlyHeader:
    """Parse a PLY header; raise InputError for anything that is not a readable PLY header."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            head = f.read(MAX_HEADER_BYTES)
    except OSError as e:
        raise InputError(f"cannot read ({e.strerror})", path) from None
    if not (head.startswith(b"ply\n") or head.startswith(b"ply\r\n")):
        raise InputError(f"not a PLY file (starts with {head[:16]!r})", path)
    m = re.search(rb"end_header\r?\n", head)
    if m is None:
        raise InputError("PLY header has no end_header line", path)
    try:
        lines = head[: m.start()].decode("ascii").splitlines()[1:]
    except UnicodeDecodeError:
        raise InputError("PLY header is not ASCII text", path) from None
    fmt, elements, comments = None, [], []
    for raw in lines:
        words = raw.split()
        if not words:
            continue
        key = words[0]
        if key == "format":
            if len(words) < 2 or words[1] not in FORMATS:
                raise InputError(f"unknown PLY format line {raw!r}", path)
            fmt = words[1]
        elif key in ("comment", "obj_info"):
            comments.append(raw[len(key):].strip())
        elif key == "element":
            if len(words) != 3 or not words[2].isdigit():
                raise InputError(f"bad PLY element line {raw!r}", path)
            elements.append(PlyElement(words[1], int(words[2])))
        elif key == "property":
            if not elements:
                raise InputError(f"PLY property before any element: {raw!r}", path)
            if len(words) >= 2 and words[1] == "list":
                elements[-1].properties.append((words[-1], "list"))
            elif len(words) == 3 and words[1] in PLY_TYPES:
                elements[-1].properties.append((words[2], PLY_TYPES[words[1]]))
            else:
                raise InputError(f"bad PLY property line {raw!r}", path)
            if [n for n, _ in elements[-1].properties].count(elements[-1].properties[-1][0]) > 1:
                raise InputError(f"property {elements[-1].properties[-1][0]!r} occurs twice in element "
                                 f"{elements[-1].name!r}", path)
        else:
            raise InputError(f"unexpected PLY header line {raw!r}", path)
    if fmt is None:
        raise InputError("PLY header has no format line", path)
    return PlyHeader(fmt, elements, m.end(), comments)


@dataclass
class GaussianLayout:
    """Which columns of the vertex table hold which Gaussian parameter."""

    names: list[str]           # every vertex property, in file order
    sh_degree: int
    has_normals: bool
    ignored: list[str]         # properties that are not part of the INRIA layout

    @property
    def rest_names(self) -> list[str]:
        k = (self.sh_degree + 1) ** 2 - 1
        return [f"f_rest_{i}" for i in range(3 * k)]

    @property
    def used(self) -> list[str]:
        return (["x", "y", "z"] + (NORMALS if self.has_normals else []) + ["f_dc_0", "f_dc_1", "f_dc_2"]
                + self.rest_names + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"])


def layout_from_header(header: PlyHeader, path: Path) -> GaussianLayout:
    vertex = header.element("vertex")
    if vertex is None:
        raise InputError("PLY file has no 'vertex' element", path)
    names = [n for n, _ in vertex.properties]
    lists = [n for n, t in vertex.properties if t == "list"]
    if lists:
        raise InputError(f"vertex has list properties {lists}; a 3DGS PLY has scalar properties only", path)
    missing = [n for n in REQUIRED if n not in names]
    if missing:
        raise InputError(f"not a 3DGS PLY: missing required properties {', '.join(missing)}", path)
    rest = [n for n in names if n.startswith("f_rest_")]
    degree = {0: 0, 9: 1, 24: 2, 45: 3}.get(len(rest))
    if degree is None:
        raise InputError(f"{len(rest)} f_rest properties; a 3DGS PLY has 0, 9, 24 or 45", path)
    if sorted(rest, key=lambda n: int(n[7:]) if n[7:].isdigit() else -1) != [f"f_rest_{i}" for i in range(len(rest))]:
        raise InputError("f_rest properties are not numbered 0..n-1", path)
    has_normals = all(n in names for n in NORMALS)
    layout = GaussianLayout(names, degree, has_normals, [])
    used = set(layout.used)
    layout.ignored = [n for n in names if n not in used]
    return layout


class VertexTable:
    """The vertex rows of a 3DGS PLY, read lazily.

    ``block(rows)`` returns a (len(rows), U) float32 matrix of the used columns in ``layout.used`` order.
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.header = read_header(self.path)
        self.layout = layout_from_header(self.header, self.path)
        self.count = self.header.element("vertex").count
        self._matrix = None  # (N, P) float32 view when every property is little-endian float32
        if self.header.format == "binary_little_endian":
            self._table = self._memmap()
        else:
            self._table = self._plyfile()
        dt = self._table.dtype
        used_idx = [self.layout.names.index(n) for n in self.layout.used]
        if all(dt[i] == np.dtype("<f4") for i in range(len(dt))) and dt.itemsize == 4 * len(dt):
            self._matrix = self._table.view(np.float32).reshape(self.count, len(dt)) if self.count else (
                np.zeros((0, len(dt)), np.float32))
            self._cols = None if used_idx == list(range(len(dt))) else np.asarray(used_idx)
        self._used_idx = used_idx

    def _memmap(self) -> np.ndarray:
        h, path = self.header, self.path
        if h.elements[0].name != "vertex":
            return self._plyfile()  # vertex is not the first element: let plyfile walk the others
        dtype = h.elements[0].dtype("<")
        size = path.stat().st_size
        body = size - h.header_size
        need = self.count * dtype.itemsize
        if need > size:
            raise InputError(f"vertex count {self.count:,} is impossible for a file of {size:,} bytes "
                             f"({dtype.itemsize} bytes per vertex)", path)
        if body < need:
            raise InputError(f"truncated body: the header declares {self.count:,} vertices ({need:,} bytes) "
                             f"but the file holds {body:,} bytes after the header", path)
        if len(h.elements) == 1 and body != need:
            raise InputError(f"header does not match body: {self.count:,} vertices of {dtype.itemsize} bytes "
                             f"need {need:,} bytes, the body has {body:,}", path)
        if self.count == 0:
            return np.zeros(0, dtype)
        return np.memmap(path, dtype=dtype, mode="r", offset=h.header_size, shape=(self.count,))

    def _check_counts(self) -> None:
        """Refuse element counts that the file cannot hold before plyfile allocates them: an absurd count in
        an ASCII or big-endian header would otherwise be a MemoryError (or minutes of work)."""
        h, size = self.header, self.path.stat().st_size
        body = size - h.header_size
        fixed = h.format != "ascii" and all(t != "list" for e in h.elements for _, t in e.properties)
        least = 0  # bytes the declared rows need at the very least (exactly, for fixed-size binary rows)
        for el in h.elements:
            if h.format == "ascii":  # a value is one character and a separator
                per_row = 2 * max(len(el.properties), 1)
            else:
                per_row = sum(1 if t == "list" else np.dtype(t).itemsize for _, t in el.properties)
            least += el.count * per_row
        if fixed and size >= least > body:
            raise InputError(f"truncated body: the header declares rows of {least:,} bytes but the file holds "
                             f"{body:,} bytes after the header", self.path)
        if least > body:
            counts = ", ".join(f"{e.name} {e.count:,}" for e in h.elements)
            raise InputError(f"element counts ({counts}) are impossible for a file of {size:,} bytes "
                             f"({body:,} after the header)", self.path)

    def _plyfile(self) -> np.ndarray:
        import plyfile

        self._check_counts()

        try:
            data = plyfile.PlyData.read(str(self.path))
            return data["vertex"].data
        except (plyfile.PlyParseError, ValueError, KeyError, IndexError, EOFError) as e:
            raise InputError(f"cannot parse PLY body ({type(e).__name__}: {e})".replace("\n", " "), self.path) from None

    def block(self, rows: slice | np.ndarray) -> np.ndarray:
        """(n, U) float32 of the used columns for ``rows`` (a slice or sorted integer indices)."""
        if self._matrix is not None:
            m = self._matrix[rows]
            return np.ascontiguousarray(m if self._cols is None else m[:, self._cols])
        t = self._table[rows]
        out = np.empty((len(t), len(self._used_idx)), np.float32)
        for j, name in enumerate(self.layout.used):
            out[:, j] = t[name]
        return out

    def column(self, name: str) -> np.ndarray:
        """One used column over all rows, float32."""
        j = self.layout.used.index(name)
        if self._matrix is not None:
            return np.asarray(self._matrix[:, self._used_idx[j]], np.float32)
        return np.asarray(self._table[name], np.float32)

    def gaussians(self, block_U: np.ndarray, source_index: np.ndarray) -> Gaussians:
        """Activated Gaussians from a block returned by :meth:`block`."""
        lay = self.layout
        col = {n: j for j, n in enumerate(lay.used)}
        k = (lay.sh_degree + 1) ** 2
        n = len(block_U)
        sh = np.empty((n, k, 3), np.float32)
        sh[:, 0, :] = block_U[:, col["f_dc_0"]:col["f_dc_0"] + 3]
        if k > 1:
            r0 = col["f_rest_0"]
            rest = block_U[:, r0:r0 + 3 * (k - 1)].reshape(n, 3, k - 1)  # channel-major
            sh[:, 1:, :] = rest.transpose(0, 2, 1)
        op, sc, q = activate(block_U[:, col["opacity"]], block_U[:, col["scale_0"]:col["scale_0"] + 3],
                             block_U[:, col["rot_0"]:col["rot_0"] + 4])
        notes = [f"ignored extra vertex properties: {', '.join(lay.ignored)}"] if lay.ignored else []
        return Gaussians(
            means_N3=np.ascontiguousarray(block_U[:, 0:3]),
            quats_N4=q, scales_N3=sc, opacities_N=op, sh_NK3=sh,
            normals_N3=np.ascontiguousarray(block_U[:, 3:6]) if lay.has_normals else None,
            source_index_N=np.asarray(source_index, np.int64), notes=notes,
        )


def read_ply(path: str | Path) -> Gaussians:
    """Every Gaussian of an INRIA PLY, activated (no filtering; non-finite values are kept as read)."""
    table = VertexTable(path)
    return table.gaussians(table.block(slice(None)), np.arange(table.count, dtype=np.int64))


def _raw_columns(g: Gaussians, with_normals: bool) -> tuple[list[str], np.ndarray]:
    n, k = len(g), g.sh_NK3.shape[1]
    op, log_s, q = deactivate(g.opacities_N, g.scales_N3, g.quats_N4)
    normals = g.normals_N3 if g.normals_N3 is not None else np.zeros((n, 3), np.float32)
    rest = g.sh_NK3[:, 1:, :].transpose(0, 2, 1).reshape(n, 3 * (k - 1))  # channel-major
    parts = [g.means_N3] + ([normals] if with_normals else []) + [g.sh_NK3[:, 0, :], rest, op[:, None], log_s, q]
    names = (["x", "y", "z"] + (NORMALS if with_normals else []) + ["f_dc_0", "f_dc_1", "f_dc_2"]
             + [f"f_rest_{i}" for i in range(3 * (k - 1))] + ["opacity", "scale_0", "scale_1", "scale_2",
                                                               "rot_0", "rot_1", "rot_2", "rot_3"])
    # every part is (n, width) already; no reshape(n, -1), which fails for n = 0 (an empty scene)
    return names, np.concatenate([np.asarray(p, np.float32) for p in parts], axis=1)


def write_ply(path: str | Path, g: Gaussians, fmt: str = "binary_little_endian", with_normals: bool = True) -> Path:
    """Write ``g`` as an INRIA PLY (raw values), atomically. ``fmt``: one of :data:`FORMATS`."""
    from ..artifacts.atomic import atomic_path

    if fmt not in FORMATS:
        raise ValueError(f"unknown PLY format {fmt!r}; expected one of {FORMATS}")
    names, raw = _raw_columns(g, with_normals)
    path = Path(path)
    with atomic_path(path) as tmp:
        if fmt == "binary_little_endian":
            header = "ply\nformat binary_little_endian 1.0\n" + f"element vertex {len(g)}\n"
            header += "".join(f"property float {n}\n" for n in names) + "end_header\n"
            with open(tmp, "wb") as f:
                f.write(header.encode("ascii"))
                f.write(np.ascontiguousarray(raw, dtype="<f4").tobytes())
        else:
            import plyfile

            order = ">" if fmt == "binary_big_endian" else "="
            arr = np.empty(len(g), dtype=[(n, order + "f4") for n in names])
            for j, n in enumerate(names):
                arr[n] = raw[:, j]
            el = plyfile.PlyElement.describe(arr, "vertex")
            plyfile.PlyData([el], text=(fmt == "ascii"), byte_order=">" if order == ">" else "<").write(str(tmp))
    return path
