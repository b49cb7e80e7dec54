"""triscan's own PLY parser: every element of an ASCII or binary (either byte order) file.

Open3D's PLY reader crashes the process (a segmentation fault) on some damaged
files and returns zero-filled points for truncated ones, so PLY files are read
here, with numpy, and each damage is a :class:`~scanner.errors.BadFile` naming
the file: an unknown header line, a count larger than the data, a list length
out of range, a value that is not a number.  Scalar-only elements (vertices)
and elements whose lists all have one length (triangles) are read as whole
arrays; other lists row by row.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from scanner.errors import BadFile

__all__ = ["PLY_TYPES", "PlyElement", "read_elements"]

#: PLY scalar types and their little-endian numpy dtypes.
PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "<i2", "int16": "<i2", "ushort": "<u2", "uint16": "<u2",
    "int": "<i4", "int32": "<i4", "uint": "<u4", "uint32": "<u4",
    "float": "<f4", "float32": "<f4", "double": "<f8", "float64": "<f8",
}
_FORMATS = {"ascii": "", "binary_little_endian": "<", "binary_big_endian": ">"}
# A list longer than this in one row is damage, not a polygon.
_MAX_LIST = 1 << 16


@dataclass
class PlyElement:
    """One element of a PLY file.

    ``data`` maps each scalar property to a (count,) array of its type, and
    each list property to a (count, k) array when every row has ``k`` items,
    else to a list of ``count`` 1-D arrays.
    """

    name: str
    count: int
    props: list[tuple[str, str, str | None]]  # (name, item type, list count type or None)
    data: dict[str, np.ndarray | list[np.ndarray]] = field(default_factory=dict)


def _header(path: Path, raw: bytes) -> tuple[str, list[PlyElement], int]:
    """The format, the elements (without data) and the header's length in bytes."""
    if not raw.startswith(b"ply"):
        raise BadFile(f"cannot read {path}: not a PLY file")
    end = raw.find(b"end_header")
    newline = raw.find(b"\n", end)
    if end < 0 or newline < 0:
        raise BadFile(f"cannot read {path}: PLY header has no end_header")
    fmt = None
    elements: list[PlyElement] = []
    lines = raw[:end].decode("ascii", errors="replace").splitlines()[1:]
    for number, line in enumerate(lines, start=2):
        parts = line.split()
        bad = f"cannot read {path}: PLY header line {number} ({line.strip()[:40]!r})"
        if not parts or parts[0] in ("comment", "obj_info"):
            continue
        if parts[0] == "format" and len(parts) == 3 and parts[1] in _FORMATS:
            fmt = parts[1]
        elif parts[0] == "element" and len(parts) == 3:
            try:
                count = int(parts[2])
            except ValueError:
                raise BadFile(f"{bad}: the count is not a number") from None
            if count < 0:
                raise BadFile(f"{bad}: a negative count")
            elements.append(PlyElement(parts[1], count, []))
        elif parts[0] == "property" and elements and len(parts) == 3 \
                and parts[1] in PLY_TYPES:
            elements[-1].props.append((parts[2], parts[1], None))
        elif parts[0] == "property" and elements and len(parts) == 5 and parts[1] == "list" \
                and parts[2] in PLY_TYPES and parts[3] in PLY_TYPES \
                and np.dtype(PLY_TYPES[parts[2]]).kind in "ui":
            elements[-1].props.append((parts[4], parts[3], parts[2]))
        else:
            raise BadFile(f"{bad}: not a PLY format, element or property line")
    if fmt is None:
        raise BadFile(f"cannot read {path}: PLY header has no valid format line")
    return fmt, elements, newline + 1


def _dtype(type_name: str, order: str) -> np.dtype:
    return np.dtype(PLY_TYPES[type_name].replace("<", order))


def _binary(path: Path, raw: bytes, start: int, elements: list[PlyElement],
            order: str) -> None:
    pos = start
    for el in elements:
        truncated = f"cannot read {path}: PLY data end inside element {el.name!r} " \
                    "(truncated, or the header's counts are wrong)"
        lists = [p for p in el.props if p[2] is not None]
        if not lists:
            dtype = np.dtype([(n, _dtype(t, order)) for n, t, _ in el.props])
            if pos + el.count * dtype.itemsize > len(raw):
                raise BadFile(truncated)
            rows = np.frombuffer(raw, dtype, el.count, pos)
            el.data = {n: rows[n].copy() for n, _, _ in el.props}
            pos += el.count * dtype.itemsize
            continue
        # Most often every row's lists have the first row's lengths (triangles): one array.
        after = _read_uniform(raw, pos, el, order) if el.count else None
        pos = after if after is not None else _read_rows(path, raw, pos, el, order, truncated)


def _read_uniform(raw: bytes, pos: int, el: PlyElement, order: str) -> int | None:
    """Read ``el`` as if every row had the first row's list lengths; None if not so."""
    fields, p = [], pos
    for name, t, ct in el.props:
        if ct is not None:
            cdt = _dtype(ct, order)
            if p + cdt.itemsize > len(raw):
                return None
            k = int(np.frombuffer(raw, cdt, 1, p)[0])
            if not 0 <= k <= _MAX_LIST:
                return None
            fields += [(f"#{name}", cdt), (name, _dtype(t, order), (k,))]
            p += cdt.itemsize + k * _dtype(t, order).itemsize
        else:
            fields.append((name, _dtype(t, order)))
            p += _dtype(t, order).itemsize
    dtype = np.dtype(fields)
    if pos + el.count * dtype.itemsize > len(raw):
        return None
    rows = np.frombuffer(raw, dtype, el.count, pos)
    for name, _, ct in el.props:
        if ct is not None and not (rows[f"#{name}"] == dtype[name].shape[0]).all():
            return None
    el.data = {n: rows[n].copy() for n, _, _ in el.props}
    return pos + el.count * dtype.itemsize


def _read_rows(path: Path, raw: bytes, pos: int, el: PlyElement, order: str,
               truncated: str) -> int:
    """Read ``el`` row by row (lists of varying length)."""
    out: dict[str, list] = {n: [] for n, _, _ in el.props}
    for _ in range(el.count):
        for name, t, ct in el.props:
            if ct is not None:
                cdt = _dtype(ct, order)
                if pos + cdt.itemsize > len(raw):
                    raise BadFile(truncated)
                k = int(np.frombuffer(raw, cdt, 1, pos)[0])
                pos += cdt.itemsize
                if not 0 <= k <= _MAX_LIST:
                    raise BadFile(f"cannot read {path}: a list of {k} items in element "
                                  f"{el.name!r} (damaged data)")
            else:
                k = 1
            dt = _dtype(t, order)
            if pos + k * dt.itemsize > len(raw):
                raise BadFile(truncated)
            values = np.frombuffer(raw, dt, k, pos).copy()
            pos += k * dt.itemsize
            out[name].append(values if ct is not None else values[0])
    el.data = {n: (v if ct is not None else np.array(v, _dtype(t, "<")))
               for (n, t, ct), v in zip(el.props, out.values(), strict=True)}
    return pos


def _ascii(path: Path, raw: bytes, start: int, elements: list[PlyElement]) -> None:
    tokens = raw[start:].split()
    pos = 0
    for el in elements:
        truncated = f"cannot read {path}: PLY data end inside element {el.name!r} " \
                    "(truncated, or the header's counts are wrong)"
        try:
            if not any(ct is not None for _, _, ct in el.props):
                n = len(el.props)
                if pos + el.count * n > len(tokens):
                    raise BadFile(truncated)
                table = np.array(tokens[pos:pos + el.count * n], np.float64).reshape(
                    el.count, n)
                pos += el.count * n
                el.data = {name: _cast(path, table[:, i], t, el.name)
                           for i, (name, t, _) in enumerate(el.props)}
                continue
            out: dict[str, list] = {n: [] for n, _, _ in el.props}
            for _ in range(el.count):
                for name, _t, ct in el.props:
                    k = 1
                    if ct is not None:
                        if pos >= len(tokens):
                            raise BadFile(truncated)
                        k = int(tokens[pos])
                        pos += 1
                        if not 0 <= k <= _MAX_LIST:
                            raise BadFile(f"cannot read {path}: a list of {k} items in "
                                          f"element {el.name!r} (damaged data)")
                    if pos + k > len(tokens):
                        raise BadFile(truncated)
                    values = np.array(tokens[pos:pos + k], np.float64)
                    pos += k
                    out[name].append(values if ct is not None else values[0])
            el.data = {n: ([_cast(path, v, t, el.name) for v in vals] if ct is not None
                           else _cast(path, np.array(vals), t, el.name))
                       for (n, t, ct), vals in zip(el.props, out.values(), strict=True)}
        except ValueError:
            raise BadFile(f"cannot read {path}: a value of element {el.name!r} is not a "
                          "number") from None


def _cast(path: Path, values: np.ndarray, type_name: str, element: str) -> np.ndarray:
    """ASCII values as their declared type; integers must be whole and in range."""
    dt = np.dtype(PLY_TYPES[type_name])
    if dt.kind == "f":
        return values.astype(dt)
    info = np.iinfo(dt)
    if not (np.isfinite(values).all() and (values == np.rint(values)).all()
            and (values >= info.min).all() and (values <= info.max).all()):
        raise BadFile(f"cannot read {path}: a value of element {element!r} is not a "
                      f"{type_name}")
    return values.astype(dt)


def read_elements(path: Path) -> dict[str, PlyElement]:
    """Every element of a PLY file, by name.

    Parameters
    ----------
    path : Path
        A PLY file (ASCII, binary little- or big-endian).

    Returns
    -------
    dict of str to PlyElement
        In the file's order.

    Raises
    ------
    BadFile
        The header or the data are damaged (the message names the file and why).
    OSError
        The file cannot be read.
    """
    raw = path.read_bytes()
    fmt, elements, start = _header(path, raw)
    if fmt == "ascii":
        _ascii(path, raw, start, elements)
    else:
        _binary(path, raw, start, elements, _FORMATS[fmt])
    return {el.name: el for el in elements}
