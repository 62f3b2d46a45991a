"""Offline analysis of a recording: the paper's validation and manipulability figures (section V,
Figs. 7-12; section VI, Figs. 13-14) and a summary of timing, contact and motor performance.

Functional core: ``summarize`` is pure numpy/scipy over the tick records. Shell: ``figures`` draws
PNGs with matplotlib (Agg) and ``analyze`` reads the MCAP file, rebuilds the arm and the scene
from its metadata and writes the figures and ``summary.json``.

Motor metrics (the paper's experiment 2 tells a healthy operator from one with a motor
disability). All come from the tip position x resampled onto the uniform tick grid:

* ``path_length_m``: length of x low-passed at ``SMOOTH_HZ`` (zero-phase 4th-order Butterworth),
  which keeps voluntary motion and tremor but not the encoder's quantisation steps, whose
  staircase would otherwise lengthen the path. ``mean_speed_m_s`` = path length / duration.
* ``rms_jerk_m_s3``: sqrt(mean |d^3 x/dt^3|^2) of the same smoothed x (central differences),
  leaving out ``EDGE_S`` at either end where the filter's edge handling adds jerk of its own.
* ``normalised_jerk``: sqrt(T^5 / (2 L^2) * integral |jerk|^2 dt) over the whole recording
  (Teulings et al. 1997), the integral taken as T times the mean above; dimensionless. It is
  sqrt(360) = 19.0 for one minimum-jerk reach and grows as T^2 for a steady task, so compare
  recordings of the same task and length.
* ``pauses``: intervals longer than ``PAUSE_MIN_S`` in which the speed of x low-passed at
  ``VOLUNTARY_HZ`` (below the tremor band, so a trembling hand that has stopped counts as stopped)
  is under ``PAUSE_SPEED_M_S``; ``pause_time_s`` is their total length.
* ``tremor_rms_m``: RMS displacement of x band-passed to ``TREMOR_BAND_HZ``, the square root of
  the band's power (without the ends, as the jerk).

Each is larger for the impaired operator.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .. import faults
from .. import kinematics as kin
from .. import tolerances as tol
from ..errors import SceneError

#: Low-pass for path length and jerk (Hz): above voluntary motion and tremor (< 12 Hz).
SMOOTH_HZ = 20.0
#: Low-pass that isolates the intended motion for pause detection (Hz): below the tremor band.
VOLUNTARY_HZ = 2.0
#: Physiological and pathological tremor band (Hz).
TREMOR_BAND_HZ = (4.0, 12.0)
#: A pause: voluntary speed under this (m/s) ...
PAUSE_SPEED_M_S = 0.01
#: ... for longer than this (s).
PAUSE_MIN_S = 0.2
#: Filters are padded with this much odd-extended signal (s), so their start-up transients stay
#: outside the recording (a ramp then shows no spurious jerk at the ends).
PAD_S = 1.0
#: Jerk and tremor are averaged without this much (s) at either end (at most a quarter each): odd
#: extension flips the acceleration at the ends, and the filters smear that step this far in.
EDGE_S = 0.5

#: Most points drawn per line; longer series are reduced to a min/max envelope.
MAX_PLOT_POINTS = 20_000
#: Most scene triangles drawn; larger scenes are subsampled.
MAX_TRIANGLES = 20_000

MOTOR_METRICS = ["path_length_m", "mean_speed_m_s", "rms_jerk_m_s3", "normalised_jerk", "pauses", "pause_time_s",
                 "tremor_rms_m"]  # fmt: skip

#: Units of the summary's values, for the keys whose name does not end in one.
UNITS = {
    "ticks": "count", "late_ticks": "count", "missing_ticks": "count", "deadlines_missed": "count",
    "contacts": "count", "manipulability_min": "m^3", "manipulability_mean": "m^3", "manipulability_max": "m^3",
    "fkmp_unreachable": "count", "normalised_jerk": "dimensionless", "pauses": "count",
}  # fmt: skip

FIGURES = {
    "trajectory": "fig07_10_trajectory.png",
    "fkmp": "fig08_09_11_fkmp.png",
    "fkmv": "fig12_fkmv.png",
    "manipulability": "fig13_14_manipulability.png",
    "force": "force_contact.png",
    "view": "view_still.png",
}


# --------------------------------------------------------------------------------------------
# Core
# --------------------------------------------------------------------------------------------


def _max(a: np.ndarray) -> float | None:
    """Largest finite value, None when there is none (JSON null)."""
    a = a[np.isfinite(a)]
    return float(a.max()) if a.size else None


def _runs(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Start and end (exclusive) indices of the runs of True in a 1-D bool array."""
    edges = np.diff(np.concatenate([[0], mask.view(np.int8), [0]]))
    return np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)


def _filtfilt(x: np.ndarray, rate_hz: float, cutoff, btype: str = "lowpass") -> np.ndarray:
    """Zero-phase 4th-order Butterworth along axis 0 (the response applied twice, no lag)."""
    from scipy import signal  # here: its import takes a second, and a bad file is told at once

    sos = signal.butter(4, cutoff, btype=btype, fs=rate_hz, output="sos")
    return signal.sosfiltfilt(sos, x, axis=0, padlen=min(len(x) - 1, int(PAD_S * rate_hz)))


def times(records: np.ndarray, rate_hz: float, time_base: str) -> np.ndarray:
    """Seconds since the first record: from ``t_ns`` (the wall clock, right for a real device) or
    from ``tick`` (one period per tick, right for the simulated device, whose physics advances one
    period per tick however late the tick ran)."""
    if time_base == "t_ns":
        return (records["t_ns"] - records["t_ns"][0]) * 1e-9
    if time_base == "tick":
        return (records["tick"] - records["tick"][0]) / rate_hz
    raise ValueError(f"time_base must be 't_ns' or 'tick', got {time_base!r}")


def validation(records: np.ndarray, arm: kin.Arm) -> dict[str, np.ndarray]:
    """Per-tick model errors (section V.B, Fig. 4): (N,) arrays, NaN where inverse fails.

    ``fkmp_roundtrip``: |FKMP(IKMP(x)) - x| (eqs. 2, 4-13) on the recorded tip positions (m);
    ``fk``: |FKMP(q) - x| (m); ``fkmv``: |J(q) qdot - xdot| (eqs. 14-15, m/s). Also the round
    trip and recomputed positions/velocities themselves, for the figures.
    """
    x, q = records["x"], records["q"]
    q_ik, ok = kin.inverse(x, arm)
    x_rt = kin.forward(q_ik, arm)
    x_fk = kin.forward(q, arm)
    xdot_fk = kin.tip_velocity(q, records["qdot"], arm)
    return {
        "x_roundtrip": x_rt,
        "x_fk": x_fk,
        "xdot_fk": xdot_fk,
        "ik_ok": ok,
        "fkmp_roundtrip": np.linalg.norm(x_rt - x, axis=1),
        "fk": np.linalg.norm(x_fk - x, axis=1),
        "fkmv": np.linalg.norm(xdot_fk - records["xdot"], axis=1),
    }


def motor_metrics(t: np.ndarray, x: np.ndarray, rate_hz: float) -> dict:
    """The module docstring's motor metrics of tip positions x (N, 3) m at times t (N,) s."""
    # Gaps and jitter in the tick times would bend the filters: resample onto the ideal grid.
    dt = 1.0 / rate_hz
    tu = t[0] + np.arange(max(2, round((t[-1] - t[0]) * rate_hz) + 1)) * dt
    xu = np.stack([np.interp(tu, t, x[:, k]) for k in range(3)], axis=1)
    duration = tu[-1] - tu[0]
    inner = slice(min(int(EDGE_S * rate_hz), len(tu) // 4), len(tu) - min(int(EDGE_S * rate_hz), len(tu) // 4))
    xs = _filtfilt(xu, rate_hz, SMOOTH_HZ)
    length = float(np.linalg.norm(np.diff(xs, axis=0), axis=1).sum())
    jerk = np.gradient(np.gradient(np.gradient(xs, dt, axis=0), dt, axis=0), dt, axis=0)[inner]
    mean_jerk2 = float(np.einsum("ij,ij->i", jerk, jerk).mean())
    del xs, jerk
    # The integral of |jerk|^2 over the recording, as its duration times the interior's mean.
    nj = np.sqrt(0.5 * mean_jerk2 * duration**6 / length**2) if length > 0 else None

    xv = _filtfilt(xu, rate_hz, VOLUNTARY_HZ)
    slow = np.linalg.norm(np.gradient(xv, dt, axis=0), axis=1) < PAUSE_SPEED_M_S
    starts, ends = _runs(slow)
    long = (ends - starts) * dt > PAUSE_MIN_S

    band = _filtfilt(xu, rate_hz, TREMOR_BAND_HZ, "bandpass")[inner]
    return {
        "path_length_m": length,
        "mean_speed_m_s": float(length / duration),
        "rms_jerk_m_s3": float(np.sqrt(mean_jerk2)),
        "normalised_jerk": None if nj is None else float(nj),
        "pauses": int(long.sum()),
        "pause_time_s": float((ends - starts)[long].sum() * dt),
        "tremor_rms_m": float(np.sqrt(np.einsum("ij,ij->i", band, band).mean())),
    }


def summarize(records: np.ndarray, arm: kin.Arm, rate_hz: float, time_base: str = "t_ns") -> dict:
    """Timing, contact, force, manipulability, model validation and motor metrics of a recording.

    ``records``: tick records (``servo.record.TICK_DTYPE``), at least two; ``rate_hz``: the servo
    rate they were recorded at; ``time_base``: the clock of the durations and motor metrics, see
    ``times``. Returns a JSON-serialisable dict; units are in the key names or in its "units" map,
    and "motor_metrics" names the keys that rate the operator.
    """
    if len(records) < 2:
        raise ValueError(f"a summary needs at least 2 tick records, got {len(records)}")
    t = times(records, rate_hz, time_base)
    period_ns = 1e9 / rate_hz
    late = int(np.count_nonzero(records["period_error_ns"] > period_ns))
    steps = np.diff(records["tick"])
    missing = int((steps[steps > 1] - 1).sum())
    contact = (records["flags"] & faults.CONTACT) != 0
    q = records["q"]
    w = kin.manipulability(q, arm)  # eq. 20
    near = kin.near_singular(q, arm)
    errors = validation(records, arm)
    summary = {
        "duration_s": float(t[-1]),
        "ticks": int(len(records)),
        "rate_hz": float(rate_hz),
        "time_base": time_base,
        "late_ticks": late,
        "missing_ticks": missing,
        "deadlines_missed": late + missing,
        "time_in_contact_s": float(contact.sum() / rate_hz),
        "contacts": int(len(_runs(contact)[0])),
        "max_force_n": float(np.linalg.norm(records["force"], axis=1).max()),
        "manipulability_min": float(w.min()),
        "manipulability_mean": float(w.mean()),
        "manipulability_max": float(w.max()),
        "near_singular_s": float(near.sum() / rate_hz),
        "fkmp_roundtrip_max_m": _max(errors["fkmp_roundtrip"]),
        "fkmp_unreachable": int(np.count_nonzero(~errors["ik_ok"])),
        "fk_max_m": _max(errors["fk"]),
        "fkmv_max_m_s": _max(errors["fkmv"]),
    }
    summary.update(motor_metrics(t, records["x"], rate_hz))
    summary["motor_metrics"] = list(MOTOR_METRICS)
    summary["units"] = dict(UNITS)
    return summary


# --------------------------------------------------------------------------------------------
# Shell
# --------------------------------------------------------------------------------------------


def _envelope(t: np.ndarray, y: np.ndarray, max_points: int = MAX_PLOT_POINTS):
    """(t, y) cut to at most ``max_points`` rows: per bin the min then the max, so spikes survive."""
    if len(t) <= max_points:
        return t, y
    starts = np.arange(0, len(t), -(-2 * len(t) // max_points))
    lo, hi = np.fmin.reduceat(y, starts, axis=0), np.fmax.reduceat(y, starts, axis=0)
    return np.repeat(t[starts], 2), np.stack([lo, hi], axis=1).reshape(-1, *y.shape[1:])


def _shade(ax, t: np.ndarray, mask: np.ndarray, color: str, label: str) -> None:
    """Shade the time intervals where ``mask`` is True (whole plot height)."""
    tt, mm = _envelope(t, mask.astype(float))
    ax.fill_between(tt, 0, 1, where=mm > 0.5, transform=ax.get_xaxis_transform(), color=color, alpha=0.25,
                    linewidth=0, label=label)  # fmt: skip


def _scene_triangles(scene, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """The triangles to draw (T, 3, 3) m: at most ``MAX_TRIANGLES`` of the solid objects, and each
    plane (a square far larger than the workspace) shrunk to the view box lo..hi."""
    off = scene.tri_offset
    planes = [i for i, o in enumerate(scene.objects) if o.kind == "plane"]
    solid = np.concatenate([scene.tris[off[i]:off[i + 1]] for i in range(len(scene.objects)) if i not in planes]
                           or [np.empty((0, 3, 3))])  # fmt: skip
    drawn = [solid[:: max(1, -(-len(solid) // MAX_TRIANGLES))]]
    centre, half = 0.5 * (lo + hi), 0.5 * (hi - lo).max()
    for i in planes:
        block, n = scene.tris[off[i]:off[i + 1]], scene.normals[off[i]]
        c = centre - np.dot(centre - block[0, 0], n) * n  # the view centre dropped onto the plane
        drawn.append(c + (block - c) * (half / np.abs(block - c).max()))
    return np.concatenate(drawn)


def _plot_trajectory(ax3, ax2, t, x, contact, scene):
    """Figs. 7 and 10: the tip path coloured by time over the scene, in 3-D and seen from above.

    Matplotlib's vertical axis is the paper's y (up); the labyrinth lies in the x-z plane. Returns
    the 3-D path, for the colour bar.
    """
    from matplotlib.collections import LineCollection, PolyCollection
    from mpl_toolkits.mplot3d.art3d import Line3DCollection, Poly3DCollection

    stride = max(1, -(-len(t) // MAX_PLOT_POINTS))
    p, tt, c = x[::stride], t[::stride], contact[::stride]
    lo, hi = p.min(axis=0), p.max(axis=0)
    if scene is not None:
        lo, hi = np.minimum(lo, scene.bounds[0]), np.maximum(hi, scene.bounds[1])
    pad = 0.05 * (hi - lo).max() + 1e-3
    lo, hi = lo - pad, hi + pad
    if scene is not None:
        tris = _scene_triangles(scene, lo, hi)
        ax3.add_collection3d(Poly3DCollection(tris[..., [0, 2, 1]], facecolor="0.75", edgecolor="0.55", linewidth=0.2,
                                              alpha=0.25))  # fmt: skip
        ax2.add_collection(PolyCollection(tris[..., [0, 2]], facecolor="0.8", edgecolor="0.6", linewidth=0.2, alpha=0.3))
    seg = np.stack([p[:-1], p[1:]], axis=1)
    touching = seg[c[:-1] & c[1:]]  # a wide red band under the path where it is in contact
    ax3.add_collection3d(Line3DCollection(touching[..., [0, 2, 1]], color="red", alpha=0.35, linewidth=5))
    ax2.add_collection(LineCollection(touching[..., [0, 2]], color="red", alpha=0.35, linewidth=5, label="in contact"))
    path3 = Line3DCollection(seg[..., [0, 2, 1]], array=tt[:-1], cmap="viridis", linewidth=1.2)
    ax3.add_collection3d(path3)
    ax2.add_collection(LineCollection(seg[..., [0, 2]], array=tt[:-1], cmap="viridis", linewidth=1.2))
    ax3.set(xlim=(lo[0], hi[0]), ylim=(lo[2], hi[2]), zlim=(lo[1], hi[1]), xlabel="x (m)", ylabel="z (m)", zlabel="y (m)")
    ax3.set_box_aspect(hi[[0, 2, 1]] - lo[[0, 2, 1]])
    ax3.set_title("tip path in 3-D (y up)")
    ax2.set(xlim=(lo[0], hi[0]), ylim=(hi[2], lo[2]), xlabel="x (m)", ylabel="z (m)", aspect="equal")
    ax2.set_title("seen from above (x-z plane, user at the bottom)")
    ax2.legend(loc="upper right", fontsize=8)
    return path3


def _plot_still(ax, records: np.ndarray, i: int, rate_hz: float, scene, arm: kin.Arm) -> None:
    """The live view's 3-D scene at tick ``i``, as Foxglove draws it from the haptics channel: the
    scene, the arm and stylus (``ros2.arm_outline``), the tip, the proxy and the force arrow (at
    ros2.ARROW_M_PER_N), with the tip's path over the second around it."""
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    from ..recording import ros2

    def up(p):  # matplotlib's vertical axis is the paper's y
        return np.asarray(p)[..., [0, 2, 1]]

    rec, span = records[i], int(rate_hz)
    outline = ros2.arm_outline(rec, arm)
    near = records["x"][max(0, i - span) : i + span]
    lo = np.minimum(outline.min(axis=0), near.min(axis=0))
    hi = np.maximum(outline.max(axis=0), near.max(axis=0))
    if scene is not None:
        lo, hi = np.minimum(lo, scene.bounds[0]), np.maximum(hi, scene.bounds[1])
    pad = 0.03 * (hi - lo).max()
    lo, hi = lo - pad, hi + pad
    if scene is not None:
        ax.add_collection3d(Poly3DCollection(up(_scene_triangles(scene, lo, hi)), facecolor="0.7", edgecolor="0.5", linewidth=0.2,
                                             alpha=0.35))  # fmt: skip
    ax.plot(*up(near).T, color="tab:blue", linewidth=0.8, alpha=0.5, label="tip path, 2 s")
    ax.plot(*up(outline[:4]).T, color="0.35", linewidth=5, solid_capstyle="round", label="arm (turret, upper arm, forearm)")
    ax.plot(*up(outline[3:]).T, color="0.55", linewidth=3, solid_capstyle="round", label="stylus")
    ax.scatter(*up(rec["x"]), color="gold", s=30, depthshade=False, label="tip")
    ax.scatter(*up(rec["proxy"]), color="tab:blue", s=30, depthshade=False, label="proxy")
    tip, arrow = up(rec["x"]), up(rec["force"]) * ros2.ARROW_M_PER_N
    ax.quiver(*tip, *arrow, color="tab:red", linewidth=2, arrow_length_ratio=0.3, label=f"force {np.linalg.norm(rec['force']):.2f} N")
    ax.set(xlim=(lo[0], hi[0]), ylim=(lo[2], hi[2]), zlim=(lo[1], hi[1]), xlabel="x (m)", ylabel="z (m)", zlabel="y (m)")
    ax.set_box_aspect(up(hi - lo))
    ax.view_init(elev=20, azim=-60)
    ax.legend(loc="upper left", fontsize=8)


def _plot_validation(fig, t, recorded, model, err_main, err_extra, labels) -> None:
    """Three component panels (recorded vs model) and one error panel; Figs. 8, 9, 11 and 12."""
    axes = fig.subplots(4, 1, sharex=True)
    for k, ax in enumerate(axes[:3]):
        ax.plot(*_envelope(t, recorded[:, k]), color="tab:blue", linewidth=1.6, label=labels["recorded"])
        ax.plot(*_envelope(t, model[:, k]), color="tab:orange", linewidth=0.9, linestyle="--", label=labels["model"])
        ax.set_ylabel(f"{'xyz'[k]}{labels['unit']}")
    axes[0].legend(loc="upper right", fontsize=8)
    axes[3].plot(*_envelope(t, err_main), color="tab:red", linewidth=0.9, label=labels["error"])
    if err_extra is not None:
        axes[3].plot(*_envelope(t, err_extra), color="tab:purple", linewidth=0.9, label=labels["extra"])
    axes[3].set(xlabel=labels["time"], ylabel=f"error{labels['unit']}")
    axes[3].legend(loc="upper right", fontsize=8)


def figures(records: np.ndarray, scene, arm: kin.Arm, out_dir: Path, summary: dict) -> list[Path]:
    """Write the figures listed in ``FIGURES`` into ``out_dir``; returns their paths.

    ``scene`` is the recording's ``Scene`` (or None to draw the path alone); ``summary`` is what
    ``summarize`` returned for the same records (used in the titles).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    t = times(records, summary["rate_hz"], summary["time_base"])
    tlabel = {"t_ns": "time (s, wall clock)", "tick": "time (s, one period per tick)"}[summary["time_base"]]
    x = records["x"]
    contact = (records["flags"] & faults.CONTACT) != 0
    errors = validation(records, arm)
    written = []

    def save(fig, key):
        path = out_dir / FIGURES[key]
        fig.savefig(path, dpi=100)
        plt.close(fig)
        written.append(path)

    fig = plt.figure(figsize=(14, 6.5), constrained_layout=True)
    ax3 = fig.add_subplot(1, 2, 1, projection="3d")
    ax2 = fig.add_subplot(1, 2, 2)
    path3 = _plot_trajectory(ax3, ax2, t, x, contact, scene)
    fig.colorbar(path3, ax=[ax3, ax2], label=tlabel, shrink=0.7)
    name = f" over scene {scene.name!r}" if scene is not None else ""
    fig.suptitle(f"Tip trajectory{name} (paper Figs. 7, 10), coloured by time\n{summary['path_length_m']:.3f} m in "
                 f"{summary['duration_s']:.1f} s, {summary['time_in_contact_s']:.1f} s in contact (red band)")  # fmt: skip
    save(fig, "trajectory")

    fig = plt.figure(figsize=(11, 9), constrained_layout=True)
    _plot_validation(fig, t, x, errors["x_roundtrip"], errors["fkmp_roundtrip"], errors["fk"], {
        "recorded": "recorded x", "model": "FKMP(IKMP(x))", "unit": " (m)",
        "error": "|FKMP(IKMP(x)) - x|", "extra": "|FKMP(q) - x|", "time": tlabel})  # fmt: skip
    fig.suptitle(f"FKMP validation (paper Figs. 8, 9, 11; eqs. 2, 4-13): recorded tip vs FKMP(IKMP(x))\n"
                 f"round-trip error max {_fmt(summary['fkmp_roundtrip_max_m'])} m, FKMP(q) error max "
                 f"{_fmt(summary['fk_max_m'])} m, {summary['fkmp_unreachable']} ticks outside the inverse's branch")  # fmt: skip
    save(fig, "fkmp")

    fig = plt.figure(figsize=(11, 9), constrained_layout=True)
    _plot_validation(fig, t, records["xdot"], errors["xdot_fk"], errors["fkmv"], None, {
        "recorded": "recorded xdot", "model": "J(q) qdot", "unit": " (m/s)", "error": "|J(q) qdot - xdot|",
        "time": tlabel})  # fmt: skip
    fig.suptitle(f"FKMV validation (paper Fig. 12; eqs. 14-15): recorded tip velocity vs J(q) qdot\n"
                 f"error max {_fmt(summary['fkmv_max_m_s'])} m/s")  # fmt: skip
    save(fig, "fkmv")

    q = records["q"]
    w = kin.manipulability(q, arm)
    near = kin.near_singular(q, arm)
    dist = kin.singularity(q, arm)
    fig, axes = plt.subplots(3, 1, figsize=(11, 8), sharex=True, constrained_layout=True)
    axes[0].plot(*_envelope(t, w * 1e6), color="tab:green", linewidth=1.0, label="MI = |det J|")
    axes[0].set_ylabel("manipulability (cm^3)")
    axes[1].plot(*_envelope(t, dist[:, 0]), color="tab:blue", linewidth=1.0, label="|theta3 - theta2| to pi/2")
    axes[1].axhline(tol.NEAR_ELBOW_SINGULAR, color="red", linestyle=":", label="near-singular threshold")
    axes[1].set_ylabel("elbow set (rad)")
    axes[2].plot(*_envelope(t, dist[:, 1] * 1e3), color="tab:blue", linewidth=1.0, label="tip to theta1 axis")
    axes[2].axhline(tol.NEAR_AXIS_SINGULAR * 1e3, color="red", linestyle=":", label="near-singular threshold")
    axes[2].set(ylabel="axis set (mm)", xlabel=tlabel)
    for ax in axes:
        _shade(ax, t, near, "red", "near a singular set")
        ax.set_ylim(bottom=0)
        ax.legend(loc="upper right", fontsize=8)
    fig.suptitle(f"Manipulability (paper eq. 20, Figs. 13, 14) and distance to the singular sets\n"
                 f"{summary['manipulability_min'] * 1e6:.4g} to {summary['manipulability_max'] * 1e6:.4g} cm^3; "
                 f"{summary['near_singular_s']:.2f} s near a singular set (shaded)")  # fmt: skip
    save(fig, "manipulability")

    fig, ax = plt.subplots(figsize=(11, 4.5), constrained_layout=True)
    force = records["force"]
    for k in range(3):
        ax.plot(*_envelope(t, force[:, k]), linewidth=0.6, alpha=0.7, label=f"F{'xyz'[k]}")
    ax.plot(*_envelope(t, np.linalg.norm(force, axis=1)), color="black", linewidth=1.0, label="|F|")
    _shade(ax, t, contact, "tab:orange", "in contact")
    ax.set(xlabel=tlabel, ylabel="force sent (N)")
    ax.legend(loc="upper right", fontsize=8, ncol=5)
    ax.set_title(f"Force feedback: max {summary['max_force_n']:.2f} N, {summary['contacts']} contacts, "
                 f"{summary['time_in_contact_s']:.2f} s in contact")  # fmt: skip
    save(fig, "force")

    i = int(np.argmax(np.linalg.norm(force, axis=1)))
    fig = plt.figure(figsize=(9, 8), constrained_layout=True)
    _plot_still(fig.add_subplot(projection="3d"), records, i, summary["rate_hz"], scene, arm)
    fig.suptitle(f"The live view at its largest force, {t[i] - t[0]:.2f} s in (tick {int(records['tick'][i])})")
    save(fig, "view")
    return written


def _fmt(v: float | None) -> str:
    return "n/a" if v is None else f"{v:.2g}"


def in_base_frame(records: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """``records`` (tick records, their tip, proxy, force and normal in the scene's frame) with
    those in the base frame of a device whose base has ``pose`` (kinematics.BASE_POSE), where the
    paper's models hold."""
    out = records.copy()
    R = pose[kin.BP.rotation : kin.BP.rotation + 9].reshape(3, 3)
    for field in ("x", "proxy"):
        out[field] = kin.to_base(pose, records[field])
    for field in ("xdot", "force", "normal"):
        out[field] = records[field] @ R
    return out


def analyze(path: str | Path, out_dir: str | Path, device_name: str | None = None) -> dict:
    """Read a recording, write its figures and ``summary.json`` into ``out_dir``; returns the summary.

    The arm comes from the recorded config, the scene from the recorded scene text (its meshes
    are looked up next to the scene's recorded path). ``device_name``: which device of a recording
    of several. A device placed in the scene by a base pose is analysed in its own frame. A scene that no longer loads is left out of
    the trajectory figure and its error is kept in the summary as "scene_error".
    """
    # MCAP and trimesh/FCL load only when a file is analysed, not for ``summarize``; the scene's
    # once the file has read.
    from ..recording.reader import read

    records, _, metadata = read(path, device_name)
    from ..recording.resim import recorded_config, recorded_scene

    config = recorded_config(metadata, str(path))
    device = config.device
    placed = config.base.placed
    if placed:  # the models, and so the figures, are the device's own frame's
        records = in_base_frame(records, config.base.pose())
    time_base = "tick" if config.driver.kind == "sim" else "t_ns"
    summary = summarize(records, device.arm, config.servo.rate_hz, time_base)
    summary["file"] = str(path)
    try:
        scene = recorded_scene(metadata, str(path), config)
        summary["scene"] = scene.name
    except SceneError as e:
        scene, summary["scene_error"] = None, str(e)
    if placed:
        summary["frame"] = "the device's base frame: the scene, in its own, is left out of the figures"
        scene = None
    out_dir = Path(out_dir)
    written = figures(records, scene, device.arm, out_dir, summary)
    summary["figures"] = [p.name for p in written]
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
    return summary
