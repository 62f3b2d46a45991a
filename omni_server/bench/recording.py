"""``omni-server bench recording``: what recording costs the servo, and how fast recordings are
read back, re-simulated and analysed.

All on the configuration given (the defaults: the simulated device's demo script on the default
scene), zenoh off. A source recording made first (with ``Recorder``, as ``run --record``) gives
the file figures: bytes per tick of the whole file and of a file holding only the tick channel
(the same messages, one a tick, in the same zstd chunks), ``reader.read`` throughput (ticks/s)
on both, and ``Resimulation.run`` speed (recorded seconds per
second; compiled first, untimed). Then the servo runs in alternating blocks with and without a
``Recorder``, and each side's period error (p50/p99/p99.9/max) and missed deadlines are the
median over its blocks. Last, the source recording is tiled into one hour (ticks, times and
geometry ticks made continuous), written with ``write_records``, and ``analyze`` (read,
summarize, figures) is timed end to end on it, once. Medians of repeats elsewhere.
``OMNI_BENCH_QUICK=1``: a short smoke run (the long recording is 2 minutes, not an hour).
"""

from __future__ import annotations

import os
import tempfile
import time
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path

import numpy as np
from mcap.writer import CompressionType, Writer

from ..analysis import recording as analysis
from ..config import Config
from ..recording import reader, ticks
from ..recording.resim import Resimulation, compare, recorded_config, recorded_scene
from ..recording.writer import CHUNK_BYTES, Recorder, write_records
from ..server import Server
from . import median_s
from .servo import timing

#: The servo targets kept with the recorder on (the servo bench's ``targets_1kHz``), and how
#: far its p99 may rise over the p99 without it: in microseconds, not as a ratio, since both
#: sit near the timer's resolution when the machine is quiet (a quarter of the p99 budget).
SERVO_TARGETS = {"period_error_p99_us_max": 20.0, "p99_increase_us_max": 5.0, "excess_missed_share_max": 1e-4,
                 "recorder_records_dropped": 0}  # fmt: skip
TICK_BYTES_MAX = 160
DECODE_TICKS_PER_S_MIN = 1_000_000
RESIM_REAL_TIME_MIN = 50
ANALYSIS_S_MAX = 60.0


def _run(config: Config, seconds: float, path: Path | None) -> tuple[np.ndarray, dict]:
    """One server run of ``seconds``, recording to ``path`` when given: (period errors ns, summary)."""
    errors: list[np.ndarray] = []
    server = Server(config, sinks=[lambda batch: errors.append(batch["period_error_ns"].copy())])
    recorder = None
    if path is not None:
        recorder = Recorder(server, path)
        server.add_service(recorder)
    server.compile()
    server.start(duration_s=seconds)
    server.wait(seconds + 30)
    summary = server.stop()
    if recorder is not None:
        if recorder.error is not None:
            raise RuntimeError(f"recorder failed: {recorder.error!r}")
        summary["recorder"] = {"ticks": recorder.ticks, "dropped": recorder.reader.missed}
    return np.concatenate(errors), summary


def _ratio(a: float, b: float) -> float | None:
    return a / b if b > 0 else (1.0 if a == 0 else None)


QUANTILES = ("p50", "p99", "p99.9", "max")


def _median_timing(blocks: list[dict]) -> dict:
    """The median over blocks of each of ``servo.timing``'s figures."""
    return {
        "blocks": len(blocks),
        "period_error_us": {q: float(np.median([b["period_error_us"][q] for b in blocks])) for q in QUANTILES},
        "missed_deadlines": float(np.median([b["missed_deadlines"] for b in blocks])),
        "missed_share": float(np.median([b["missed_share"] for b in blocks])),
    }


def servo_side_by_side(config: Config, pairs: int, block_s: float, tmp: Path) -> dict:
    period = int(round(1e9 / config.servo.rate_hz))
    on, off, dropped = [], [], 0
    for i in range(pairs):
        for recording in (True, False) if i % 2 == 0 else (False, True):  # alternate which goes first
            path = tmp / f"block{i}.mcap" if recording else None
            err, summary = _run(config, block_s, path)
            (on if recording else off).append(timing(err, period))
            if recording:
                dropped += summary["recorder"]["dropped"] + summary["dropped_records"]
                path.unlink()
    with_rec, without = _median_timing(on), _median_timing(off)
    ratio = {q: _ratio(with_rec["period_error_us"][q], without["period_error_us"][q]) for q in QUANTILES}
    ratio["missed_deadlines"] = _ratio(with_rec["missed_deadlines"], without["missed_deadlines"])
    excess = with_rec["missed_share"] - without["missed_share"]
    increase = with_rec["period_error_us"]["p99"] - without["period_error_us"]["p99"]
    t = SERVO_TARGETS
    meets = (with_rec["period_error_us"]["p99"] <= t["period_error_p99_us_max"] and increase <= t["p99_increase_us_max"]
             and excess <= t["excess_missed_share_max"] and dropped == t["recorder_records_dropped"])  # fmt: skip
    return {
        "rate_hz": config.servo.rate_hz,
        "block_s": block_s,
        "with_recording": with_rec,
        "without_recording": without,
        "ratio_with_to_without": ratio,
        "p99_increase_us": increase,
        "excess_missed_share": excess,
        "recorder_records_dropped": dropped,
        "target": dict(t),
        "meets_target": bool(meets),
    }


def _tick_channel_file(records: np.ndarray, path: Path, device: str) -> int:
    """The records as a recording's tick channel alone (same messages and chunks); its size."""
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=CHUNK_BYTES, compression=CompressionType.ZSTD)
        w.start(profile="", library="omni_server bench")
        schema = w.register_schema(ticks.SCHEMA_NAME, ticks.SCHEMA_ENCODING, ticks.schema())
        channel = w.register_channel(f"/{device}/ticks", ticks.MESSAGE_ENCODING, schema)
        for seq, (t, data) in enumerate(zip(records["t_ns"].tolist(), ticks.payloads(records))):
            w.add_message(channel, log_time=t, data=data, publish_time=t, sequence=seq)
        w.finish()
    return path.stat().st_size


def file_figures(path: Path, records: np.ndarray, device: str, tmp: Path) -> dict:
    n = len(records)
    whole = path.stat().st_size / n
    tick_only = _tick_channel_file(records, tmp / "ticks_only.mcap", device) / n
    return {
        "ticks": n,
        "uncompressed_record_bytes": records.dtype.itemsize,
        "whole_file_bytes_per_tick": whole,
        "tick_channel_bytes_per_tick": tick_only,
        "other_channels_bytes_per_tick": whole - tick_only,
        "target": {"whole_file_bytes_per_tick_max": TICK_BYTES_MAX},
        "meets_target": bool(whole <= TICK_BYTES_MAX),
    }


def decode_figures(path: Path, tick_only: Path, n: int, repeats: int) -> dict:
    read_s = median_s(lambda: reader.read(path), repeats)
    tick_only_s = median_s(lambda: reader.read(tick_only), repeats)
    return {
        "ticks": n,
        "repeats": repeats,
        "reader_read_ticks_per_s": n / read_s,
        "tick_channel_only_ticks_per_s": n / tick_only_s,
        "target": {"reader_read_ticks_per_s_min": DECODE_TICKS_PER_S_MIN},
        "meets_target": bool(n / read_s >= DECODE_TICKS_PER_S_MIN),
    }


def resim_figures(path: Path, repeats: int) -> dict:
    resim = Resimulation(path)
    compile_s = resim.compile()
    n = len(resim.recorded)
    seconds = median_s(resim.run, repeats)
    factor = n / resim.config.servo.rate_hz / seconds
    return {
        "ticks": n,
        "repeats": repeats,
        "compile_s": compile_s,
        "run_s": seconds,
        "real_time_factor": factor,
        "bit_exact": compare(resim.recorded, resim.run())["bit_exact"],
        "target": {"real_time_factor_min": RESIM_REAL_TIME_MIN},
        "meets_target": bool(factor >= RESIM_REAL_TIME_MIN),
    }


def tile(records: np.ndarray, total: int, period_ns: int) -> np.ndarray:
    """``records`` repeated up to ``total`` ticks, as one continuous run: ticks, times and the
    geometry's source ticks shifted by a tile's length each time."""
    n = len(records)
    out = np.tile(records, -(-total // n))[:total]
    k = np.arange(total, dtype=np.int64) // n
    out["tick"] = records["tick"][0] + np.arange(total, dtype=np.int64)
    out["t_ns"] += k * (n * period_ns)
    g = out["geometry"]
    out["geometry"] = np.where(g >= 0, g + k * n, g)
    return out


@contextmanager
def _spans(*targets):
    """Seconds spent in each ``(module, name)`` function while the block runs (wrapped, then
    restored): splits one timed ``analyze`` call into its parts without running it twice."""
    spans = dict.fromkeys((name for _, name in targets), 0.0)
    saved = [(module, name, getattr(module, name)) for module, name in targets]

    def timed(name, fn):
        def call(*a, **kw):
            t0 = time.perf_counter()
            try:
                return fn(*a, **kw)
            finally:
                spans[name] += time.perf_counter() - t0

        return call

    for module, name, fn in saved:
        setattr(module, name, timed(name, fn))
    try:
        yield spans
    finally:
        for module, name, fn in saved:
            setattr(module, name, fn)


def analysis_figures(path: Path, records: np.ndarray, metadata: dict, seconds: float, tmp: Path) -> dict:
    config = recorded_config(metadata, str(path))
    scene = recorded_scene(metadata, str(path), config)
    rate = config.servo.rate_hz
    total = int(round(seconds * rate))
    long = tile(records, total, int(round(1e9 / rate)))
    long_path = tmp / "long.mcap"
    t0 = time.perf_counter()
    write_records(long_path, long, metadata, scene, f"bench: {path.name} tiled to {seconds:g} s")
    write_s = time.perf_counter() - t0
    del long
    with _spans((reader, "read"), (analysis, "summarize"), (analysis, "figures")) as spans:
        t0 = time.perf_counter()
        summary = analysis.analyze(long_path, tmp / "analysis")  # imports ``reader.read`` when called
        analyze_s = time.perf_counter() - t0
    size = long_path.stat().st_size
    target = ANALYSIS_S_MAX * seconds / 3600.0  # the hour's budget, pro rata for a shorter file
    return {
        "recording_s": seconds,
        "one_hour": seconds == 3600.0,
        "ticks": total,
        "tiled_from_ticks": len(records),
        "file_bytes": size,
        "file_bytes_per_tick": size / total,
        "write_records_s": write_s,
        "analyze_s": analyze_s,
        "analyze_parts_s": {"read": spans["read"], "summarize": spans["summarize"], "figures": spans["figures"],
                            "rest": analyze_s - sum(spans.values())},  # fmt: skip
        "read_ticks_per_s": total / spans["read"],
        "figures_written": len(summary["figures"]),
        "target": {"analyze_s_max": target, "for_one_hour_s_max": ANALYSIS_S_MAX}
        | ({} if seconds == 3600.0 else {"note": "a shorter recording (quick mode): the hour's budget pro rata"}),
        "meets_target": bool(analyze_s <= target),
    }


def run(config: Config, args) -> dict:
    quick = os.environ.get("OMNI_BENCH_QUICK") == "1"  # a short smoke run for tests
    # Source recording: two cycles of the default demo script (3.6 s per object); the hour tiles
    # it without the ramp-out, so each tile starts where the last one ended.
    source_s, pairs, block_s, repeats, long_s = (2.0, 1, 1.5, 3, 120.0) if quick else (14.4, 3, 5.0, 7, 3600.0)
    config = replace(config, zenoh=replace(config.zenoh, enabled=False))
    t_start, load = time.perf_counter(), os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        source = tmp / "source.mcap"
        _run(config, source_s, source)  # also warms the compile caches before the timed blocks
        records, _, metadata = reader.read(source)
        result = {
            "quick": quick,
            "load_average_1min_at_start": load,  # the machine is shared
            "source_recording_s": source_s,
            "bytes_per_tick": file_figures(source, records, config.zenoh.device, tmp),
            "servo": servo_side_by_side(config, pairs, block_s, tmp),
            "decode": decode_figures(source, tmp / "ticks_only.mcap", len(records), repeats),
            "resimulation": resim_figures(source, repeats),
            "analysis": analysis_figures(source, records[: int(round(source_s * config.servo.rate_hz))], metadata, long_s, tmp),
        }
    result["load_average_1min_at_end"] = os.getloadavg()[0]
    result["bench_s"] = time.perf_counter() - t_start
    return result
