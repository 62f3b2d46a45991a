"""The servo at 1 kHz idle, beside two busy processes, and at 4 kHz beside them, with and without
a SCHED_IDLE keeper process spinning on the servo's CPU (what ``servo.keep_cpu_busy`` starts),
alternated twice in one run. The server's own keeper is turned off so the comparison is clean.

    python benchmarks/keeper.py
"""


from omni_server.bench import servo as B
from omni_server.config import load_config
from omni_server.scene import load_scene
from omni_server.server import REPO
from omni_server.servo import scheduling

config = load_config(None, ["servo.keep_cpu_busy=false"])
scene = load_scene(REPO / "scenes" / "dense_mesh.toml", config.device)
cpu = scheduling.servo_cpu(config.servo)


def line(r) -> str:
    s, b = r["servo"], r["bare_loop"]
    return (f"missed {s['missed_deadlines']}/{s['ticks']} p99 {s['period_error_us']['p99']:.1f} p99.9 {s['period_error_us']['p99.9']:.1f} "
            f"compute p50 {s['compute_us']['p50']:.1f} | bare {b['missed_deadlines']} p99.9 {b['period_error_us']['p99.9']:.1f}")  # fmt: skip


for _ in range(2):
    for keeper in (False, True):
        k = scheduling.start_keeper(cpu) if keeper else None
        try:
            for load in ("idle", "two busy processes"):
                with B.load(load):
                    print(f"keeper={keeper} 1 kHz {load:20} {line(B.compare(config, scene, 1000.0, 2, 5.0))}", flush=True)
            with B.load("two busy processes"):
                print(f"keeper={keeper} 4 kHz two busy processes {line(B.compare(config, scene, 4000.0, 1, 5.0))}", flush=True)
        finally:
            if k is not None:
                k.kill()
                k.wait()
