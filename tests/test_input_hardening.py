"""Every file and TOML input is refused in one line naming where and why, never with a traceback,
a hang or a server path: config files, --set values, scene files (local and remote), mesh files."""

import json
import os
import struct
import time

import pytest
import trimesh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from omni_server.config import DeviceConfig, load_config
from omni_server.errors import ConfigError, SceneError
from omni_server.scene import SceneLimits, load_scene, load_scene_apart, load_scene_text

from .conftest import run_cli
from .test_hardening import one_line_without_traceback

HEX = "0x" + "f" * 300  # an integer of 1,200 bits: float() overflows
DIGITS = "_".join(["1_000"] * 1200)  # 4,800 digits in runs of three: past Python's int_max_str_digits
DOTTED = ".".join(["a"] * 3000)  # nests without a bracket
BIG = "_".join(["1000"] * 90)  # 360 digits: within the text's bound, beyond a float
HIDDEN = '["""\\\n#""", ' + "[" * 2000 + "]" * 2000 + "]"  # the scan takes the line-continued string for a comment

#: (a value for a number field, what its refusal says)
BAD_VALUES = {
    "hex": (HEX, "must be finite, got <an integer of 1200 bits>"),
    "digits": (DIGITS, "not accepted as TOML: an integer of more than 4300 digits"),
    "dotted": ("{" + DOTTED + " = 1}", "not accepted as TOML: nested more than 32 deep"),
    "hidden": (HIDDEN, "not accepted as TOML: nested more than 32 deep"),
}

BOX = '[[object]]\nname = "b"\ntype = "box"\nsize = [0.01, 0.01, 0.01]\n'
MESH = '[[object]]\nname = "m"\ntype = "mesh"\nmesh = {}\n'


#: The server's default limits.
LIMITS = SceneLimits(max_objects=64, max_triangles=400_000, max_mesh_bytes=32_000_000)


def mesh_scene(name: str) -> str:
    return MESH.format(json.dumps(name))


def refused_in_one_line(*args, code: int, timeout: float = 300) -> str:
    r = run_cli(*args, timeout=timeout)
    assert r.returncode == code, r.stderr
    return one_line_without_traceback(r.stderr)


# --- TOML past its bounds, from every source --------------------------------------------------


@pytest.mark.parametrize("case", BAD_VALUES)
def test_toml_past_its_bounds_is_one_line_through_the_cli_from_every_source(tmp_path, case):
    value, why = BAD_VALUES[case]
    config = tmp_path / "c.toml"
    config.write_text(f"[device]\nmax_force = {value}\n")
    line = refused_in_one_line("--config", config, "run", "--duration", "1", code=ConfigError.exit_code)
    assert line.startswith(f"omni-server: error: {config}: ") and why in line
    line = refused_in_one_line("--set", f"device.max_force={value}", "run", "--duration", "1", code=ConfigError.exit_code)
    assert line.startswith("omni-server: error: --set: device.max_force: ") and why in line
    scene = tmp_path / "s.toml"
    scene.write_text(BOX + f"[object.material]\nstiffness = {value}\n")
    line = refused_in_one_line("run", "--scene", scene, "--duration", "1", code=SceneError.exit_code)
    assert line.startswith(f"omni-server: error: {scene}: ") and why in line


@pytest.mark.parametrize("case", BAD_VALUES)
def test_toml_past_its_bounds_is_refused_by_the_loaders(tmp_path, case):
    value, why = BAD_VALUES[case]
    path = tmp_path / "c.toml"
    path.write_text(f"[device]\nmax_force = {value}\n")
    for load in (lambda: load_config(path), lambda: load_config(None, [f"device.max_force={value}"])):
        with pytest.raises(ConfigError, match=why):
            load()
    text = BOX + f"[object.material]\nstiffness = {value}\n"
    path.write_text(text)
    for load in (lambda: load_scene(path), lambda: load_scene_text(text, "<t>", tmp_path),
                 lambda: load_scene_apart(text, "<remote>", tmp_path, DeviceConfig(), confined=True)):  # fmt: skip
        with pytest.raises(SceneError, match=why):
            load()


def test_deep_keys_tables_and_hidden_nesting_are_refused_before_they_cost_a_recursion(tmp_path):
    deep_inline = "x = " + "{a = " * 40 + "1" + "}" * 40  # too shallow for a RecursionError, too deep for the bound
    hidden_inline = 'x = ["""\\\n#""", ' + "{a = " * 40 + "1" + "}" * 40 + "]"
    for text in (f"{DOTTED} = 1", f"[{DOTTED}]", f"[[{DOTTED}]]", f"x = {HIDDEN}", deep_inline, hidden_inline):
        path = tmp_path / "deep.toml"
        path.write_text(text + "\n")
        with pytest.raises(ConfigError, match="nested more than 32 deep"):
            load_config(path)
        with pytest.raises(SceneError, match="nested more than 32 deep"):
            load_scene_text(text, "<t>", tmp_path)
    assert load_config(None, ["device.waist=[-1.0, 1.0]"]).device.waist == (-1.0, 1.0)  # the bound leaves real values alone
    assert load_config(None, ["device.model=touch"]).device.model == "touch"  # and a --set that is not TOML is text


def test_integers_beyond_a_float_are_refused_with_their_field(tmp_path):
    with pytest.raises(ConfigError, match=r"device\.waist: must be finite") as e:
        load_config(None, [f"device.waist=[0, {HEX}]"])
    assert len(str(e.value)) < 200
    for text, field in ((BOX.replace("0.01]", f"{HEX}]"), "size"), (BOX + f"position = [0, 0, -{BIG}]\n", "position"),
                        (BOX + f"scale = {HEX}\n", "scale"), ("[[effect]]\ntype = 'viscous'\ncenter = [0, 0, 0]\n"
                         f"radius = {HEX}\ndamping = 1\nmax_force = 1\n" + BOX, "radius")):  # fmt: skip
        with pytest.raises(SceneError, match=r"must be finite, got <an integer of 1(200|193) bits>") as e:
            load_scene_text(text, "<t>", tmp_path)
        assert e.value.field == field


# --- files: regular ones only, UTF-8; names bounded, values quoted short ------------------------


def test_a_fifo_or_a_device_as_config_or_scene_is_refused_at_once(tmp_path):
    fifo = tmp_path / "fifo.toml"
    os.mkfifo(fifo)
    line = refused_in_one_line("--config", fifo, "run", "--duration", "1", code=ConfigError.exit_code, timeout=60)
    assert line == f"omni-server: error: {fifo}: file is a FIFO, not a regular file"
    line = refused_in_one_line("run", "--scene", fifo, "--duration", "1", code=SceneError.exit_code, timeout=150)
    assert line == f"omni-server: error: {fifo}: scene file is a FIFO, not a regular file"
    json5 = tmp_path / "fifo.json5"
    os.mkfifo(json5)  # zenoh opened it and waited for a writer
    line = refused_in_one_line("run", "--duration", "1", "--set", f"zenoh.config_file={str(json5)!r}", code=ConfigError.exit_code, timeout=150)
    assert line == f"omni-server: error: {json5}: zenoh.config_file: is a FIFO, not a regular file"
    with pytest.raises(ConfigError, match="file is a device, not a regular file"):
        load_config("/dev/zero")
    with pytest.raises(SceneError, match="scene file is a folder, not a regular file"):
        load_scene(tmp_path)


def test_a_mesh_name_past_what_a_file_system_takes_is_one_short_line(tmp_path):
    for name in ("a" * 5000 + ".stl", "d/" * 600 + "m.stl", "m\0.stl"):
        for confined in (False, True):
            with pytest.raises(SceneError, match="field 'mesh': must") as e:
                load_scene_text(mesh_scene(name), "<t>", tmp_path, confined=confined)
            assert len(str(e.value)) < 300
    scene = tmp_path / "long.toml"
    scene.write_text(mesh_scene("a" * 5000 + ".stl"))
    line = refused_in_one_line("run", "--scene", scene, "--duration", "1", code=SceneError.exit_code)
    assert "must be at most 1024 bytes long, 255 per name between slashes" in line and len(line) < 400


def test_refusals_quote_at_most_a_short_piece_of_what_was_given(tmp_path):
    huge = "x" * 5000
    long_list = "[" + ", ".join(["1.0"] * 300_000) + "]"
    hex_name = "0x" + "f" * 4000  # its repr() would raise: 4,817 digits
    texts = [BOX.replace('"b"', json.dumps(huge)), BOX + f"position = {long_list}\n", BOX.replace('"b"', hex_name),
             BOX + f"{huge} = 1\n", BOX.replace('"box"', json.dumps(huge)), f"{huge} = 1\n",
             "[[effect]]\ntype = 'magnet'\nradius = 0.01\nstiffness = 10\nmax_force = 1\nobject = 'nope'\n"
             + "".join(BOX.replace('"b"', f'"{"o" * 60}{i}"') for i in range(20))]  # fmt: skip
    for text in texts:
        with pytest.raises(SceneError) as e:
            load_scene_text(text, "<t>", tmp_path)
        assert len(str(e.value)) < 400, str(e.value)[:500]
    for override in (f"device.model={huge}", f"device.waist={long_list}", f"device.model={hex_name}", f"{huge}=1",
                     f"device.{huge}=1", huge, "device.\n[x]=1"):  # fmt: skip
        with pytest.raises(ConfigError) as e:
            load_config(None, [override])
        assert len(str(e.value)) < 400 and "\n" not in str(e.value), str(e.value)[:500]


def test_text_that_is_not_utf8_is_refused_at_its_byte(tmp_path):
    scene = tmp_path / "latin1.toml"
    scene.write_bytes(BOX.encode() + b'[scene]\nname = "caf\xe9"\n')
    offset = len(BOX.encode()) + len(b'[scene]\nname = "caf')
    with pytest.raises(SceneError) as e:
        load_scene(scene)
    assert str(e.value) == f"{scene}: scene file is not UTF-8 text: byte {offset} (line 6) is 0xe9"
    line = refused_in_one_line("run", "--scene", scene, "--duration", "1", code=SceneError.exit_code)
    assert line.endswith(f"byte {offset} (line 6) is 0xe9")
    config = tmp_path / "latin1_config.toml"
    config.write_bytes(b"[device]\n# caf\xe9\n")
    with pytest.raises(ConfigError, match=r"file is not UTF-8 text: byte 14 \(line 2\) is 0xe9"):
        load_config(config)


# --- fuzzing: whatever the text, the refusal is a ConfigError or a SceneError ------------------

#: Pieces of TOML that reach tomllib's corners and the checks' bounds when strung together.
PIECES = ["[", "]", "{", "}", "[[", "]]", '"""', "'''", '"', "'", "\\\n", "\n", "=", ".", ",", "#", " ", "a",
          "device", "object", "material", "scene", "effect", "type", "box", "mesh", "0x", "0o", "0b", "ff", "1_000",
          "9" * 50, "1e308", "1e400", "-", "+", "nan", "inf", "true", "1979-05-27T07:32:00Z", "\\u0000", "\xe9",
          HEX, "[" * 20, "{a = " * 20, "a." * 20, '"""\\\n#"""']  # fmt: skip

SCALARS = st.one_of(
    st.integers(),
    st.integers(min_value=1 << 1020, max_value=1 << 1100),  # about where a float ends
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=20),
    st.booleans(),
)


def toml_value(v) -> str:
    """``v`` as an inline TOML value (json's strings are TOML's basic strings)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return hex(v) if v > 0 else str(v)  # hex: a large one stays short, as TOML has no signed hex
    if isinstance(v, float):
        return {"nan": "nan", "inf": "inf", "-inf": "-inf"}.get(str(v), repr(v))
    if isinstance(v, list):
        return "[" + ", ".join(map(toml_value, v)) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{json.dumps(k)} = {toml_value(x)}" for k, x in v.items()) + "}"
    return json.dumps(v)


VALUES = st.recursive(SCALARS, lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=3),
                      max_leaves=12)  # fmt: skip
CONFIG_KEYS = st.sampled_from(["device.max_force", "device.waist", "device.model", "servo.rate_hz", "servo.ring_size",
                               "scene.path", "zenoh.listen", "driver.sim.script", "foxglove.port", "device", "x.y"])  # fmt: skip
#: A sound object of each kind, whose fields the scene fuzzer changes.
SHAPES = {"box": {"size": [0.01, 0.01, 0.01]}, "sphere": {"radius": 0.01}, "cylinder": {"radius": 0.01, "height": 0.02},
          "plane": {}, "mesh": {"mesh": "m.stl"}}  # fmt: skip
SCENE_KEYS = st.sampled_from(["name", "type", "size", "radius", "height", "mesh", "position", "rpy", "quaternion", "scale",
                              "material", "material.stiffness", "material.damping", "material.static_friction", "x"])  # fmt: skip
FUZZ = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@FUZZ
@given(st.lists(st.sampled_from(PIECES), max_size=60))
def test_fuzzed_toml_text_is_refused_as_config_or_scene(pieces):
    text = "".join(pieces)
    for load, error in ((lambda: load_config(None, [f"device.max_force={text}"]), ConfigError),
                        (lambda: load_scene_text(text, "<t>", "."), SceneError)):  # fmt: skip
        try:
            load()
        except error as e:
            assert "\n" not in str(e) and len(str(e)) < 600


@FUZZ
@given(st.dictionaries(CONFIG_KEYS, VALUES, max_size=4))
def test_fuzzed_config_values_are_taken_or_refused_as_config(tmp_path_factory, values):
    path = tmp_path_factory.mktemp("fuzz") / "c.toml"
    path.write_text("".join(f"{key} = {toml_value(v)}\n" for key, v in values.items()), encoding="utf-8")
    for load in (lambda: load_config(path), lambda: load_config(None, [f"{k}={toml_value(v)}" for k, v in values.items()])):
        try:
            load()
        except ConfigError as e:
            assert "\n" not in str(e) and len(str(e)) < 600


@FUZZ
@given(st.lists(st.tuples(st.sampled_from(sorted(SHAPES)), st.dictionaries(SCENE_KEYS, VALUES, max_size=3)), min_size=1, max_size=3))
def test_fuzzed_scene_values_are_taken_or_refused_as_scene(tmp_path_factory, objects):
    tables = [{"name": f"o{i}", "type": kind, **SHAPES[kind], **changed} for i, (kind, changed) in enumerate(objects)]
    text = "".join("[[object]]\n" + "".join(f"{k} = {toml_value(v)}\n" for k, v in t.items()) for t in tables)
    try:
        load_scene_text(text, "<t>", tmp_path_factory.getbasetemp(), limits=LIMITS)
    except SceneError as e:
        assert "\n" not in str(e) and len(str(e)) < 600


# --- meshes: linked files, regular files only, names as given ---------------------------------


def glb(header: dict, binary: bytes = b"") -> bytes:
    """A GLB file of a glTF ``header`` and an optional binary chunk."""
    text = json.dumps(header).encode()
    text += b" " * (-len(text) % 4)
    chunks = struct.pack("<II", len(text), 0x4E4F534A) + text
    if binary:
        binary += b"\0" * (-len(binary) % 4)
        chunks += struct.pack("<II", len(binary), 0x004E4942) + binary
    return struct.pack("<III", 0x46546C67, 2, 12 + len(chunks)) + chunks


def box_glb() -> tuple[dict, bytes]:
    """(header, binary chunk) of a 12-triangle box exported by trimesh."""
    data = trimesh.creation.box(extents=[0.01] * 3).export(file_type="glb")
    (length,) = struct.unpack_from("<I", data, 12)
    return json.loads(data[20 : 20 + length]), data[20 + length + 8 :]


def test_a_mesh_that_names_another_file_is_refused_without_reading_it(tmp_path):
    header, binary = box_glb()
    with open(tmp_path / "big.bin", "wb") as f:  # 3 GB that take no disk: read, they would take 3 GB of memory
        f.truncate(3 << 30)
    header["buffers"] = [{"uri": "big.bin", "byteLength": header["buffers"][0]["byteLength"]}]
    (tmp_path / "linked.glb").write_bytes(glb(header))
    (tmp_path / "s.toml").write_text(mesh_scene("linked.glb"))
    why = "object 'm': field 'mesh': 'linked.glb' names another file, 'big.bin': a mesh must be one self-contained file"
    t0 = time.monotonic()
    for source, load in ((tmp_path / "s.toml", lambda: load_scene(tmp_path / "s.toml", limits=LIMITS)),
                         ("<remote>", lambda: load_scene_apart(mesh_scene("linked.glb"), "<remote>", tmp_path, DeviceConfig(),
                                                               confined=True, limits=LIMITS))):  # fmt: skip
        with pytest.raises(SceneError) as e:
            load()
        assert str(e.value) == f"{source}: {why}"
    assert time.monotonic() - t0 < 30.0
    # An OBJ's material file is never opened: this one is a FIFO, which would hang its reader.
    os.mkfifo(tmp_path / "box.mtl")
    (tmp_path / "box.obj").write_text("mtllib box.mtl\nusemtl red\nv 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n")
    assert len(load_scene_text(mesh_scene("box.obj"), "<t>", tmp_path, limits=LIMITS).tris) == 4


def test_a_small_glb_cannot_ask_for_more_than_the_limits(tmp_path):
    # Sized so that without the checks this fails on its message, not by taking the machine's memory.
    limits = SceneLimits(max_triangles=100_000, max_mesh_bytes=4_000_000)
    header, binary = box_glb()
    zeros = json.loads(json.dumps(header))
    for a in zeros["accessors"]:  # no bytes behind them: trimesh makes zeros, as many as they say (300 M: 14 GB)
        del a["bufferView"]
        a["count"] = 200_000 * (3 if a["type"] == "SCALAR" else 1)
    (tmp_path / "zeros.glb").write_bytes(glb(zeros, binary))
    with pytest.raises(SceneError, match=r"'zeros.glb' declares arrays of 4.8 MB, more than the 4 MB a mesh may be \(scene.max_mesh_mb\)"):
        load_scene_text(mesh_scene("zeros.glb"), "<t>", tmp_path, limits=limits)
    n = 20_000  # one box placed 20,000 times: 240,000 triangles from a 1 MB file, 12 s to build
    placed = dict(header, nodes=[{"mesh": 0, "translation": [i * 1e-3, 0, 0]} for i in range(n)], scenes=[{"nodes": list(range(n))}])
    (tmp_path / "placed.glb").write_bytes(glb(placed, binary))
    with pytest.raises(SceneError, match="'placed.glb' holds 240000 triangles, more than the 100000 left of scene.max_triangles"):
        load_scene_text(mesh_scene("placed.glb"), "<t>", tmp_path, limits=limits)


def test_a_fifo_or_a_device_as_a_mesh_is_refused_at_once(tmp_path):
    os.mkfifo(tmp_path / "fifo.stl")
    (tmp_path / "s.toml").write_text(mesh_scene("fifo.stl"))
    line = refused_in_one_line("run", "--scene", tmp_path / "s.toml", "--duration", "1", code=SceneError.exit_code, timeout=150)
    assert line.endswith("object 'm': field 'mesh': mesh file 'fifo.stl' is a FIFO, not a regular file")
    (tmp_path / "zero.stl").symlink_to("/dev/zero")
    with pytest.raises(SceneError, match="mesh file 'zero.stl' is a device, not a regular file"):
        load_scene_text(mesh_scene("zero.stl"), "<t>", tmp_path)


def test_a_mesh_is_named_as_the_scene_gave_it_never_as_resolved(tmp_path):
    (tmp_path / "loop_a.stl").symlink_to("loop_b.stl")
    (tmp_path / "loop_b.stl").symlink_to("loop_a.stl")
    text = mesh_scene("loop_a.stl")
    for load in (lambda: load_scene_text(text, "<t>", tmp_path),
                 lambda: load_scene_apart(text, "<remote>", tmp_path, DeviceConfig(), confined=True)):  # fmt: skip
        with pytest.raises(SceneError) as e:
            load()
        assert str(e.value).endswith("field 'mesh': mesh file 'loop_a.stl' cannot be read: Too many levels of symbolic links")
        assert str(tmp_path) not in str(e.value)
    with pytest.raises(SceneError) as e:
        load_scene_text(mesh_scene("missing.stl"), "<t>", tmp_path)
    assert "'missing.stl' not found" in str(e.value) and str(tmp_path) not in str(e.value)


def test_a_script_file_is_a_regular_utf8_csv_or_one_line(tmp_path):
    from omni_server.drivers.scripts import from_csv

    good = tmp_path / "path.csv"
    good.write_text("t,x,y,z\n# a comment\n0,0,0,0\n1,0.01,0.02,-0.03\n")
    assert from_csv(str(good)).tolist() == [[0, 0, 0, 0, 0], [1, 0.01, 0.02, -0.03, 0]]
    latin = tmp_path / "latin.csv"
    latin.write_bytes(b"t,x,y,z\n0,0,0,0\n# caf\xe9\n")
    with pytest.raises(ConfigError, match=r"driver.sim.script_file: is not UTF-8 text: byte 21 \(line 3\) is 0xe9"):
        from_csv(str(latin))
    fifo = tmp_path / "fifo.csv"
    os.mkfifo(fifo)  # was opened, and waited on for ever
    line = refused_in_one_line("run", "--duration", "1", "--set", "driver.sim.script='file'", "--set", f"driver.sim.script_file={str(fifo)!r}",
                               code=ConfigError.exit_code, timeout=300)  # fmt: skip
    assert line == f"omni-server: error: {fifo}: driver.sim.script_file: is a FIFO, not a regular file"
