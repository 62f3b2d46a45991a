"""The remote commands a server takes (a scene, parameters) and the description it gives (info):
checked here, with the scene schema's own rules, then carried out by the server. A refused
command raises an ``OmniError`` that names the field and the reason; the run loses nothing.

The force command is checked on the wire (``transport/wire.py decode_force``) and carried out by
``Server.apply_force``: it is two words of the loop's control array.
"""

from __future__ import annotations

import dataclasses

from . import __version__
from .config import clipped, shown
from .errors import ConfigError, SceneError
from .rendering.layout import MAT
from .rendering.safety import SP
from .scene import load_scene_apart
from .scene.schema import MATERIAL, read_material


def checked_scene(server, text: str, source: str, scene_dir):
    """A remote scene given as TOML text, loaded in a process of its own and checked against what
    this server holds (objects, effects, triangles); it is not yet swapped in."""
    c, exchange = server.config.control, server.exchange
    limits = dataclasses.replace(server.scene_limits, max_objects=exchange.max_objects)
    scene = load_scene_apart(text, source, scene_dir, server.config.device, allow_unsafe=c.allow_unsafe_scenes,
                             confined=True, limits=limits)  # fmt: skip
    if len(scene.objects) > exchange.max_objects or len(scene.effects) > exchange.max_effects:
        raise SceneError(source, None, None, f"at most {exchange.max_objects} objects and {exchange.max_effects} effects fit this server")
    if not server.arena.fits(scene.mesh):
        raise SceneError(source, None, None, f"{len(scene.tris)} triangles: at most {server.arena.max_tris} fit this server (scene.max_triangles)")
    return scene


def _params_error(field: str | None, reason: str) -> ConfigError:
    return ConfigError("params", field or "", reason)


def changed_materials(rows, scene, materials: dict, limits: dict, own_limits: bool):
    """``rows`` (n_objects, N_MATERIAL), a copy of the scene's material rows, with ``materials``
    (object name -> {field: value}) applied, each object's material checked as a scene's is
    (scene/schema.py MATERIAL) against the stiffness and damping ``limits`` in force."""
    names = {o.name: i for i, o in enumerate(scene.objects)}
    whose = "the lower of the configuration's and the device's own limit" if own_limits else "the configuration's limit"
    bounds = {key: limits[key] for key in ("max_stiffness", "max_damping")}
    for name, change in materials.items():
        if name not in names:
            raise ConfigError("params", f"materials.{clipped(name)}", f"no object {shown(name)} in scene {scene.name!r}")
        if not isinstance(change, dict):
            raise ConfigError("params", f"materials.{name}", "must be an object of material fields")
        row = rows[names[name]]
        current = {key: float(row[getattr(MAT, key)]) for key in MATERIAL}
        m = read_material(current | change, _params_error, bounds, f"materials.{name}.", f"{whose}; a remote client cannot lift it")
        row[:] = m.row()
    return rows


def checked_max_force(max_force, limits: dict, own_limits: bool) -> float | None:
    """A new force limit (N): above zero and never above the limit in force."""
    if max_force is None:
        return None
    whose = " (the lower of the configuration's and the device's own limit)" if own_limits else ""
    if isinstance(max_force, bool) or not isinstance(max_force, (int, float)) or not 0 < max_force <= limits["max_force"]:
        raise ConfigError("params", "max_force", f"must be in (0, {limits['max_force']:g}] N{whose}, got {shown(max_force)}")
    return float(max_force)


def info(host, keys: dict, replay: bool) -> dict:
    """What a client is told of the server (or replay) it reached."""
    device = host.config.device
    return {
        "software": f"omni_server {__version__}",
        "replay": replay,
        "device": {"model": device.model, "label": device.device_model.label, **host.limits,
                   "max_force": float(host.safety[SP.max_force])},  # as lowered by set_params
        "driver": host.driver_description(),
        "rate_hz": 1e9 / host.period_ns,
        "keys": keys,
        "scene": host.scene.summary(),
        "config": dataclasses.asdict(host.config),
        "remote_control": host.config.control.allow_remote,
    }  # fmt: skip
