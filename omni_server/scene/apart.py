"""``python -m omni_server.scene.apart``: load one scene in a process of its own (see
``loader.load_scene_apart``). Reads the pickled arguments on stdin, writes ("ok", scene) or
("error", the OmniError) pickled on stdout."""

from __future__ import annotations

import pickle
import sys

from ..errors import OmniError, SceneError
from .loader import load_scene_text


def main() -> None:
    text, source, base_dir, device, options = pickle.loads(sys.stdin.buffer.read())
    try:
        result = ("ok", load_scene_text(text, source, base_dir, device, fcl=False, **options))
    except OmniError as e:
        result = ("error", e)
    except Exception as e:  # a bug: only its kind is told, as its message may hold the server's paths
        result = ("error", SceneError(source, None, None, f"the scene loader failed: {type(e).__name__}"))
    sys.stdout.buffer.write(pickle.dumps(result, protocol=pickle.HIGHEST_PROTOCOL))


if __name__ == "__main__":
    main()
