"""Rerun component columns built directly as arrow arrays, for :class:`~controller.record.viz.RerunLogger`.

rerun's ``Archetype.columns()`` builds every column through its per-call archetype machinery (a
strip at a time for line strips); one flush of the logger makes some forty columns, so the logger
builds the arrays itself, vectorized, and hands them to ``rr.send_columns`` wrapped in
:class:`ArrowBatch`. The arrow types are the ones rerun's own component batches report, asked once
per process (:func:`arrow_type`), so they follow the installed SDK version; component descriptors
are cached likewise (:func:`descriptor`).

Positions (``position`` columns, line strips, trails) are mission ENU metres, stored as float32 as
rerun stores them. rerun and pyarrow are imported on first use, so importing this module is cheap.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["ArrowBatch", "arrow_type", "column", "descriptor", "strip_column", "trail_column", "vec3_array"]


class ArrowBatch:
    """A component batch that is already an arrow array, for ``rr.ComponentColumn``.

    rerun's ``Archetype.columns()`` builds every column through its per-call archetype machinery
    (about half a millisecond a call, and a strip at a time for line strips); a flush makes some
    forty such columns, so the logger builds the arrays itself, vectorized, with the arrow types
    rerun's own component batches report (asked once, so they follow the SDK version).
    """

    def __init__(self, descriptor: Any, array: Any) -> None:
        self._descriptor = descriptor
        self._array = array

    def component_descriptor(self) -> Any:
        return self._descriptor

    def as_arrow_array(self) -> Any:
        return self._array


_ARROW_TYPES: dict[str, Any] = {}


def arrow_type(kind: str) -> Any:
    """The arrow type of one rerun component batch kind (``position``, ``strip``, ``scalar``, ...)."""
    if kind not in _ARROW_TYPES:
        import rerun as rr

        c = rr.components
        sample = {"position": lambda: c.Position3DBatch(np.zeros((1, 3))),
                  "strip": lambda: c.LineStrip3DBatch([np.zeros((2, 3))]),
                  "scalar": lambda: c.ScalarBatch([0.0]),
                  "text": lambda: c.TextBatch(["x"]),
                  "color": lambda: c.ColorBatch([(0, 0, 0)]),
                  "radius": lambda: c.RadiusBatch([1.0])}[kind]
        _ARROW_TYPES[kind] = sample().as_arrow_array().type
    return _ARROW_TYPES[kind]


def vec3_array(points_m: NDArray[np.float64]) -> Any:
    import pyarrow as pa

    flat = pa.array(np.ascontiguousarray(points_m, dtype=np.float32).reshape(-1), type=pa.float32())
    return pa.FixedSizeListArray.from_arrays(flat, 3).cast(arrow_type("position"))


def column(descriptor: Any, kind: str, values: Any, lengths: NDArray[np.int64] | None = None) -> Any:
    """One ``rr.ComponentColumn`` from plain values, rows of ``lengths`` items (default one each).

    ``kind``: ``position`` (``(K, 3)`` mission ENU m), ``scalar``, ``text``, ``color`` (``(K, 3)``
    uint8 RGB), ``radius``.
    """
    import pyarrow as pa
    import rerun as rr

    if kind == "position":
        arr = vec3_array(values)
    elif kind == "color":
        rgb = np.asarray(values, dtype=np.uint32).reshape(-1, 3)
        packed = (rgb[:, 0] << 24) | (rgb[:, 1] << 16) | (rgb[:, 2] << 8) | np.uint32(255)
        arr = pa.array(packed, type=pa.uint32()).cast(arrow_type("color"))
    elif kind == "text":
        arr = pa.array(list(values), type=pa.string()).cast(arrow_type("text"))
    else:
        dtype = np.float64 if kind == "scalar" else np.float32
        arr = pa.array(np.asarray(values, dtype=dtype).reshape(-1)).cast(arrow_type(kind))
    n = len(arr)
    return rr.ComponentColumn(descriptor, ArrowBatch(descriptor, arr),
                              lengths=np.ones(n, dtype=np.int64) if lengths is None else lengths)


def strip_column(points_m: NDArray[np.float64], strip_offsets: NDArray[np.int64],
                  strips_per_row: NDArray[np.int64]) -> Any:
    """A LineStrips3D ``strips`` column: strip ``k`` is ``points_m[offsets[k]:offsets[k+1]]``."""
    import pyarrow as pa
    import rerun as rr

    arr = pa.ListArray.from_arrays(pa.array(strip_offsets.astype(np.int32), type=pa.int32()),
                                   vec3_array(points_m)).cast(arrow_type("strip"))
    desc = descriptor("LineStrips3D", "strips")
    return rr.ComponentColumn(desc, ArrowBatch(desc, arr), lengths=strips_per_row)


_DESCRIPTORS: dict[tuple[str, str], Any] = {}


def descriptor(archetype: str, component: str) -> Any:
    """``rr.<archetype>.descriptor_<component>()``, cached."""
    key = (archetype, component)
    if key not in _DESCRIPTORS:
        import rerun as rr

        _DESCRIPTORS[key] = getattr(getattr(rr, archetype), f"descriptor_{component}")()
    return _DESCRIPTORS[key]


def trail_column(trail_m: NDArray[np.float64], lengths: NDArray[np.int64]) -> Any:
    """One strip per row: the first ``lengths[r]`` points of ``trail_m`` (``(L, 3)``, mission ENU m)."""
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    idx = np.arange(int(lengths.sum())) - np.repeat(starts, lengths)
    return strip_column(trail_m[idx], np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64),
                         np.ones(len(lengths), dtype=np.int64))
