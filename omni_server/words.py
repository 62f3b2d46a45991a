"""Flat arrays declared once: every array the nogil code shares with the shell is a ``Layout``.

A layout is a list of fields (name, count, kind, meaning). From it come the offsets, as a
namedtuple that numba folds into constants (``CT.period_ns``), the length, a zeroed array and
``describe(array)``, which names every word for debugging. Fields are float64 ("f8") or int64
("i8"). A layout with both kinds lives in one int64 buffer seen two ways, a ``Words`` pair of
views, as the tick record does (``servo/record.py``): integer times and counts are exact, and
``describe`` reads each word through its own view.
"""

from __future__ import annotations

from collections import namedtuple
from typing import NamedTuple

import numpy as np
from numba import njit


@njit(cache=True, nogil=True, inline="always")
def copy_into(dst, src):
    """``dst[...] = src`` for arrays of one shape. The kernels copy with this loop because numba's
    slice assignment carries a formatted shape-mismatch error whose compile costs seconds in
    every process and adds string code to every kernel that uses one."""
    for i in range(dst.size):
        dst.flat[i] = src.flat[i]


class Field(NamedTuple):
    name: str
    count: int
    kind: str  # "f8" or "i8"
    doc: str
    unit: str = ""  # SI, "" for a count, an index or bits


class Words(NamedTuple):
    """One buffer of a mixed layout, as float64 and as int64 words."""

    f8: np.ndarray
    i8: np.ndarray


def f8(name: str, doc: str, count: int = 1, unit: str = "") -> Field:
    return Field(name, count, "f8", doc, unit)


def i8(name: str, doc: str, count: int = 1, unit: str = "") -> Field:
    return Field(name, count, "i8", doc, unit)


class Layout:
    """The words of one flat array. ``at``: offsets by field name; ``size``: the length; ``mixed``:
    float and integer fields, so its arrays are ``Words``."""

    def __init__(self, name: str, *fields: Field):
        self.name, self.fields = name, fields
        offsets, end = [], 0
        for f in fields:
            offsets.append(end)
            end += f.count
        self.at = namedtuple(name, [f.name for f in fields])(*offsets)
        self.size = end
        self.kinds = {f.kind for f in fields}
        self.mixed = len(self.kinds) > 1

    def new(self, rows: tuple[int, ...] = ()):
        """A zeroed array of this layout (``rows`` leading axes), or its ``Words`` when mixed."""
        if self.mixed:
            raw = np.zeros((*rows, self.size), dtype=np.int64)
            return Words(raw.view(np.float64), raw)
        return np.zeros((*rows, self.size), dtype=np.float64 if self.kinds == {"f8"} else np.int64)

    @property
    def dtype(self) -> np.dtype:
        """One row of this layout as a structured dtype, a vector field as a sub-array."""
        return np.dtype([(f.name, f.kind, (f.count,)) if f.count > 1 else (f.name, f.kind) for f in self.fields])

    def view(self, words, kind: str) -> np.ndarray:
        if isinstance(words, Words):
            return words.f8 if kind == "f8" else words.i8
        return words

    def describe(self, words) -> dict:
        """Every field of one array of this layout: a number, or a list for a vector."""
        out = {}
        for f, at in zip(self.fields, self.at):
            values = self.view(words, f.kind)[at : at + f.count].tolist()
            out[f.name] = values[0] if f.count == 1 else values
        return out
