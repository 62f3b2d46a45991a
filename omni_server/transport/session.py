"""A zenoh session's settings and the server's key names, for both sides: the server's bridge
and its clients (``omni_server.client``, the CLI's client commands), which need nothing else of it.

Keys (``<prefix>/<device>/...``) are listed in ``TOPICS``; what each carries is in ``bridge.py``.
"""

from __future__ import annotations

import json
import re
from functools import partial

import zenoh

from ..config import MAX_TOML_BYTES, ZenohConfig, read_regular
from ..errors import ConfigError, describe

TOPICS = ("state", "joint_states", "pose", "button", "contact", "stats", "alive", "info",
          "force_feedback", "cmd/scene", "cmd/params")  # fmt: skip


def session_config(zc: ZenohConfig, *, listen: bool) -> zenoh.Config:
    """The zenoh config: the json5 file if one is given (a client's ``connect`` endpoints, when
    given, replace the file's), else the loopback-only defaults. Either way with the handshake and
    session limits of ``zc``, and without shared memory: zenoh copies any message over 3 kB from a
    local peer into a 16 MB pool of the peer's, which the server mapped and kept after the peer
    left (a client that sent four 50 kB commands and quit cost the server 12 MB for good), and
    which an untrusted peer could rewrite under it."""
    if zc.config_file:
        # zenoh would open a FIFO and wait on it for ever: a regular file only, of TOML's bound.
        read_regular(zc.config_file, partial(ConfigError, zc.config_file, "zenoh.config_file"), MAX_TOML_BYTES, "a config file may be")
        try:
            conf = zenoh.Config.from_file(zc.config_file)
        except zenoh.ZError as e:
            raise ConfigError(zc.config_file, "zenoh.config_file", f"not a usable zenoh json5 file: {zenoh_reason(e)}") from None
        if not listen and zc.connect:
            conf.insert_json5("connect/endpoints", json.dumps(list(zc.connect)))
    else:
        conf = zenoh.Config()
        conf.insert_json5("mode", json.dumps(zc.mode))
        conf.insert_json5("listen/endpoints", json.dumps(list(zc.listen) if listen else []))
        conf.insert_json5("connect/endpoints", json.dumps(list(zc.connect)))
        conf.insert_json5("scouting/multicast/enabled", json.dumps(zc.multicast_scouting))
    conf.insert_json5("transport/shared_memory/enabled", "false")
    # Over a config_file too: zenoh's defaults wait 10 s for a handshake and hold 100 at once, so
    # a burst of idle TCP connections locked every new client out for those 10 s.
    limits = {"accept_timeout": round(zc.accept_timeout_s * 1000), "accept_pending": zc.accept_pending, "max_sessions": zc.max_sessions}
    for key, value in limits.items():
        conf.insert_json5(f"transport/unicast/{key}", json.dumps(value))
    return conf


def keys(zc: ZenohConfig) -> dict[str, str]:
    return {name: f"{zc.prefix}/{zc.device}/{name}" for name in TOPICS}


def zenoh_reason(e: Exception) -> str:
    """A zenoh error as one line, without the Rust source locations it carries."""
    return re.sub(r"\s+at /\S+?\.rs:\d+\.?", "", describe(e))


LOOPBACK = re.compile(r"^[a-z]+/(127\.\d+\.\d+\.\d+|localhost|\[::1\]):\d+$")


def exposed_without_login(conf: zenoh.Config) -> list[str]:
    """The endpoints a session listens on beyond this machine with no login: neither user/password
    authentication nor TLS (loopback endpoints are not counted)."""
    endpoints = json.loads(conf.get_json("listen/endpoints") or "[]")
    endpoints = endpoints if isinstance(endpoints, list) else [e for ends in endpoints.values() for e in ends]
    if json.loads(conf.get_json("transport/auth/usrpwd/dictionary_file") or "null"):
        return []
    return [e for e in endpoints if not LOOPBACK.match(e) and not e.startswith(("tls/", "quic/"))]
