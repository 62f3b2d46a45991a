"""The scene TOML schema: one table of fields per kind of table, and the checker that reads them.

Each field is a parser (raw TOML value -> checked value, or ``Invalid``), a default (or
``REQUIRED``) and optionally the name of the ``DeviceConfig`` limit it must respect unless the
scene sets ``allow_unsafe_stiffness``. ``read`` applies a schema to a table and turns every
problem into a ``SceneError`` naming the file, the object and the dotted field.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import partial
from typing import Any, Callable

import numpy as np
from trimesh import transformations as tf

from ..config import clipped, finite_number, shown
from ..errors import SceneError
from ..rendering import layout

REQUIRED = object()


class Invalid(ValueError):
    """A value breaks its field's rule; the message is the reason."""


@dataclass(frozen=True)
class Field:
    parse: Callable[[Any], Any]
    default: Any = REQUIRED
    limit: str | None = None  # DeviceConfig attribute bounding the value (unless allow_unsafe_stiffness)


# --- parsers ---------------------------------------------------------------------------------


#: The highest friction coefficient a material may have: beyond any real pair of surfaces.
MAX_FRICTION = 5.0


#: How far from the device's origin a scene may reach (m). The Omni's workspace is a few tens of
#: cm across; a length past this is a units mistake, and FCL's fitting of a box 1e154 m across
#: fails on stderr (eigen's "too many iterations in Jacobi transform").
MAX_REACH = 100.0


def number(*, gt: float | None = None, ge: float | None = None, le: float | None = None,
           reach: float = math.inf) -> Callable[[Any], float]:  # fmt: skip
    """A finite number within the bounds given, and within ``reach`` of 0."""

    def parse(v):
        v = finite_number(v, Invalid)
        if abs(v) > reach:
            raise Invalid(f"must be within {reach:g} m of 0, got {v:g}")
        if gt is not None and not v > gt:
            raise Invalid(f"must be greater than {gt:g}, got {v:g}")
        if ge is not None and not v >= ge:
            raise Invalid(f"must be at least {ge:g}, got {v:g}")
        if le is not None and not v <= le:
            raise Invalid(f"must be at most {le:g}, got {v:g}")
        return v

    return parse


#: A length or coordinate (m).
length = partial(number, reach=MAX_REACH)


def vector(n: int, **bounds) -> Callable[[Any], np.ndarray]:
    item = number(**bounds)

    def parse(v):
        if not isinstance(v, list) or len(v) != n:
            raise Invalid(f"must be a list of {n} numbers, got {shown(v)}")
        return np.array([item(x) for x in v])

    return parse


def instance(kind: type, words: str) -> Callable[[Any], Any]:
    """A parser accepting values of ``kind`` only; ``words`` names them in the reason."""

    def parse(v):
        if not isinstance(v, kind):
            raise Invalid(f"must be {words}, got {shown(v)}")
        return v

    return parse


string = instance(str, "a string")
table = instance(dict, "a table")
flag = instance(bool, "true or false")


def text(v) -> str:
    if not string(v):
        raise Invalid("must not be empty")
    return v


#: The longest name of a scene or an object: a label, quoted whole in every error about it.
MAX_LABEL = 64


def label(v) -> str:
    if len(text(v)) > MAX_LABEL:
        raise Invalid(f"must be at most {MAX_LABEL} characters, got {shown(v)} ({len(v)} characters)")
    return v


#: The longest mesh file name, in UTF-8 bytes: per folder or file name (Linux's NAME_MAX), in all.
MAX_NAME_PART, MAX_PATH = 255, 1024


def file_name(v) -> str:
    """A mesh's file name, within what a file system takes: past it, a name is refused here
    rather than by the operating system."""
    raw = text(v).encode("utf-8")
    if b"\0" in raw:
        raise Invalid(f"must not hold a NUL character, got {shown(v)}")
    if len(raw) > MAX_PATH or any(len(part) > MAX_NAME_PART for part in raw.split(b"/")):
        raise Invalid(f"must be at most {MAX_PATH} bytes long, {MAX_NAME_PART} per name between slashes, "
                      f"got {shown(v)} ({len(raw)} bytes)")  # fmt: skip
    return v


def type_of(*options: str) -> Callable[[Any], str]:
    def parse(v):
        if v not in options:
            raise Invalid(f"unknown type {shown(v)} (expected one of: {', '.join(options)})")
        return v

    return parse


#: The largest and smallest scale factor: a mesh in km or in nm is a units mistake, and past these
#: the geometry's arithmetic (normals, FCL's fitting) loses its digits.
MAX_SCALE, MIN_SCALE = 1e4, 1e-6
_positive3 = vector(3, gt=0.0)


def scale(v) -> np.ndarray:
    """A number or [sx, sy, sz], each within MIN_SCALE..MAX_SCALE -> (3,)."""
    s = _positive3(v if isinstance(v, list) else [v] * 3)
    if np.any(s > MAX_SCALE) or np.any(s < MIN_SCALE):
        raise Invalid(f"must be within {MIN_SCALE:g} and {MAX_SCALE:g}, got {shown(v)}")
    return s


def quaternion(v) -> np.ndarray:
    """[w, x, y, z] -> unit quaternion (4,)."""
    q = vector(4)(v)
    big = np.abs(q).max()
    if big == 0.0:
        raise Invalid("must not be the zero quaternion")
    q = q / big  # scaled first, so that [1e308, 1e308, 0, 0] does not overflow the norm
    return q / np.linalg.norm(q)


def points(v) -> np.ndarray:
    """A non-empty list of [x, y, z] (m) -> (K, 3)."""
    if not isinstance(v, list) or not v:
        raise Invalid(f"must be a non-empty list of [x, y, z] points, got {shown(v)}")
    return np.array([vector(3, reach=MAX_REACH)(p) for p in v])


# --- schemas ---------------------------------------------------------------------------------

SCENE = {
    "name": Field(label, None),
    "description": Field(string, ""),
    "allow_unsafe_stiffness": Field(flag, False),
    "waypoints": Field(points, None),
}

SHAPES = {
    "mesh": {"mesh": Field(file_name)},
    "box": {"size": Field(vector(3, gt=0.0, reach=MAX_REACH))},
    "sphere": {"radius": Field(length(gt=0.0))},
    "cylinder": {"radius": Field(length(gt=0.0)), "height": Field(length(gt=0.0))},
    "plane": {},
}

OBJECT = {
    "name": Field(label),
    "type": Field(type_of(*SHAPES)),
    "position": Field(vector(3, reach=MAX_REACH), np.zeros(3)),
    "rpy": Field(vector(3), None),
    "quaternion": Field(quaternion, None),
    "scale": Field(scale, np.ones(3)),
    "material": Field(table, {}),  # read with MATERIAL
}

MATERIAL = {
    "stiffness": Field(number(gt=0.0), 400.0, "max_stiffness"),
    "damping": Field(number(ge=0.0), 0.5, "max_damping"),
    "static_friction": Field(number(ge=0.0, le=MAX_FRICTION), 0.0),
    "dynamic_friction": Field(number(ge=0.0, le=MAX_FRICTION), 0.0),
}

EFFECTS = {
    "viscous": {"center": Field(vector(3, reach=MAX_REACH)), "radius": Field(length(gt=0.0)), "damping": Field(number(ge=0.0))},
    "spring": {
        "center": Field(vector(3, reach=MAX_REACH)),
        "radius": Field(length(ge=0.0), 0.0),
        "stiffness": Field(number(gt=0.0), limit="max_stiffness"),
    },
    "magnet": {
        "object": Field(label),
        "radius": Field(length(gt=0.0)),
        "stiffness": Field(number(gt=0.0), limit="max_stiffness"),
    },
}

EFFECT = {"type": Field(type_of(*EFFECTS)), "max_force": Field(number(gt=0.0))}

EFFECT_CODES = {"viscous": layout.EFFECT_VISCOUS, "spring": layout.EFFECT_SPRING, "magnet": layout.EFFECT_MAGNET}


# --- checked tables --------------------------------------------------------------------------


@dataclass(frozen=True)
class Material:
    """Contact material: stiffness N/m, damping N s/m, friction coefficients."""

    stiffness: float = 400.0
    damping: float = 0.5
    static_friction: float = 0.0
    dynamic_friction: float = 0.0

    def row(self) -> np.ndarray:
        """(N_MATERIAL,) in the column order of ``rendering.layout``."""
        r = np.empty(layout.N_MATERIAL)
        r[layout.MAT.stiffness] = self.stiffness
        r[layout.MAT.damping] = self.damping
        r[layout.MAT.static_friction] = self.static_friction
        r[layout.MAT.dynamic_friction] = self.dynamic_friction
        return r


@dataclass(frozen=True, eq=False)
class Effect:
    """A force field of the scene (m, N, N/m, N s/m); fields a kind does not use are None."""

    kind: str
    max_force: float
    radius: float
    center: np.ndarray | None = None
    damping: float | None = None
    stiffness: float | None = None
    object: str | None = None

    def row(self, object_index: int) -> np.ndarray:
        """(N_EFFECT,) in the column order of ``rendering.layout``; ``object_index`` -1 when unused."""
        r = np.zeros(layout.N_EFFECT)
        r[layout.EF.type] = EFFECT_CODES[self.kind]
        if self.center is not None:
            r[layout.EF.center : layout.EF.center + 3] = self.center
        r[layout.EF.radius] = self.radius
        r[layout.EF.gain] = self.damping if self.kind == "viscous" else self.stiffness
        r[layout.EF.max_force] = self.max_force
        r[layout.EF.object] = object_index
        return r


@dataclass(frozen=True, eq=False)
class ObjectSpec:
    """A checked ``[[object]]`` table: pose (m, rotation matrix), per-axis scale, shape fields."""

    name: str
    kind: str
    position: np.ndarray  # (3,) m
    rotation: np.ndarray  # (3, 3)
    scale: np.ndarray  # (3,)
    shape: dict  # the SHAPES fields of its kind: size, radius, height or mesh
    material: Material


Fail = Callable[[str | None, str], SceneError]


def failer(source: str, obj: str | int | None = None, item: str = "object") -> Fail:
    """fail(field, reason) -> the SceneError for that place (to raise)."""
    return partial(SceneError, source, obj, item=item)


#: What a scene that breaks a device limit is told.
LIFT = "set [scene] allow_unsafe_stiffness = true to allow it"


def value(table: dict, key: str, field: Field, fail: Fail, limits: dict, prefix: str = "", lift: str = LIFT):
    """One checked field of ``table`` (its default when absent); ``lift`` says how a bound in
    ``limits`` may be lifted."""
    if key not in table:
        if field.default is REQUIRED:
            raise fail(prefix + key, "required")
        return field.default
    try:
        v = field.parse(table[key])
    except Invalid as e:
        raise fail(prefix + key, str(e)) from None
    if field.limit in limits and v > limits[field.limit]:
        raise fail(prefix + key, f"{v:g} exceeds the device's {field.limit} {limits[field.limit]:g} ({lift})")
    return v


def read(table, schema: dict[str, Field], fail: Fail, limits: dict, prefix: str = "", lift: str = LIFT) -> dict:
    """All fields of ``schema`` from ``table``; unknown keys are errors. ``limits``: name -> bound."""
    if not isinstance(table, dict):
        raise fail(prefix.rstrip(".") or None, f"must be a table, got {type(table).__name__}")
    for key in table:
        if key not in schema:
            raise fail(prefix + clipped(key), f"unknown key (expected one of: {', '.join(schema)})")
    return {key: value(table, key, f, fail, limits, prefix, lift) for key, f in schema.items()}


def read_typed(table, common: dict, kinds: dict, fail: Fail, limits: dict) -> tuple[str, dict]:
    """(type, fields) of a table whose ``type`` decides which fields of ``kinds`` join ``common``."""
    if not isinstance(table, dict):
        raise fail(None, f"must be a table, got {type(table).__name__}")
    # Checked first: the other keys only make sense for a known type.
    kind = value(table, "type", common["type"], fail, limits)
    return kind, read(table, common | kinds[kind], fail, limits)


def read_object(table, index: int, source: str, limits: dict) -> ObjectSpec:
    """Check one ``[[object]]`` table; ``index`` is its 1-based position, used when it has no name."""
    name = table.get("name") if isinstance(table, dict) else None
    fail = failer(source, name if isinstance(name, str) and 0 < len(name) <= MAX_LABEL else index)
    kind, v = read_typed(table, OBJECT, SHAPES, fail, limits)
    m = read_material(v["material"], fail, limits, "material.")
    if v["rpy"] is not None and v["quaternion"] is not None:
        raise fail("quaternion", "give either rpy or quaternion, not both")
    if v["quaternion"] is not None:
        rotation = tf.quaternion_matrix(v["quaternion"])[:3, :3]
    elif v["rpy"] is not None:
        rotation = tf.euler_matrix(*v["rpy"], "sxyz")[:3, :3]
    else:
        rotation = np.eye(3)
    shape = {key: v[key] for key in SHAPES[kind]}
    return ObjectSpec(v["name"], kind, v["position"], rotation, v["scale"], shape, m)


def read_material(table, fail: Fail, limits: dict, prefix: str, lift: str = LIFT) -> Material:
    """A checked material: the scene's ``[object.material]`` or a remote parameter change."""
    m = Material(**read(table, MATERIAL, fail, limits, prefix, lift))
    if m.dynamic_friction > m.static_friction:
        raise fail(prefix + "dynamic_friction", f"{m.dynamic_friction:g} exceeds static_friction {m.static_friction:g}")
    return m


def read_effect(table, index: int, source: str, limits: dict) -> Effect:
    """Check one ``[[effect]]`` table; ``index`` is its 1-based position."""
    fail = failer(source, index, "effect")
    kind, v = read_typed(table, EFFECT, EFFECTS, fail, limits)
    del v["type"]
    return Effect(kind, **v)
