"""The device's reachable workspace and its manipulability (paper section VI, eq. 20)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import kinematics as kin
from .. import tolerances as tol


@dataclass(frozen=True)
class WorkspaceSummary:
    """Figures over a uniform grid of the admissible joint space."""

    samples: int  # admissible configurations on the grid
    bbox_min: tuple[float, float, float]  # m
    bbox_max: tuple[float, float, float]  # m
    manipulability_min: float  # m^3
    manipulability_max: float  # m^3
    near_singular_joint_fraction: float  # share of the admissible joint-space grid
    near_singular_volume_fraction: float  # share of the Cartesian volume (samples weighted by |det J|)

    def as_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


def joint_grid(arm: kin.Arm = kin.OMNI, n: int = 41) -> np.ndarray:
    """The admissible configurations of an n x n x n grid over the joint limits: (M, 3) rad."""
    t1 = np.linspace(*arm.waist, n)
    t2 = np.linspace(*arm.shoulder, n)
    e = np.linspace(*arm.elbow, n)
    g1, g2, ge = np.meshgrid(t1, t2, e, indexing="ij")
    q = np.stack([g1.ravel(), g2.ravel(), (g2 + ge).ravel()], axis=1)
    return q[kin.admissible(q, arm)]


def summarize(arm: kin.Arm = kin.OMNI, n: int = 41) -> WorkspaceSummary:
    q = joint_grid(arm, n)
    x = kin.forward(q, arm)
    w = kin.manipulability(q, arm)
    near = kin.near_singular(q, arm)
    return WorkspaceSummary(
        samples=len(q),
        bbox_min=tuple(float(v) for v in x.min(axis=0)),
        bbox_max=tuple(float(v) for v in x.max(axis=0)),
        manipulability_min=float(w.min()),
        manipulability_max=float(w.max()),
        near_singular_joint_fraction=float(near.mean()),
        near_singular_volume_fraction=float(w[near].sum() / w.sum()),
    )


def slice_map(arm: kin.Arm, summary: WorkspaceSummary, plane: str, resolution: int = 160):
    """Manipulability on a Cartesian slice through the middle of the workspace.

    ``plane`` is "xz" (at the middle height y) or "yz" (at x = 0). Returns (u, v, w, near): the
    two axes (m), manipulability (m^3, NaN where unreachable) and the near-singular mask, each
    (resolution, resolution) indexed [v, u].
    """
    lo, hi = np.array(summary.bbox_min), np.array(summary.bbox_max)
    axes = {"xz": (0, 2, 1), "yz": (2, 1, 0)}[plane]
    iu, iv, ifix = axes
    pad = 0.05 * (hi - lo)
    u = np.linspace(lo[iu] - pad[iu], hi[iu] + pad[iu], resolution)
    v = np.linspace(lo[iv] - pad[iv], hi[iv] + pad[iv], resolution)
    gu, gv = np.meshgrid(u, v)
    pts = np.zeros((gu.size, 3))
    pts[:, iu], pts[:, iv] = gu.ravel(), gv.ravel()
    pts[:, ifix] = 0.0 if plane == "yz" else 0.5 * (lo[ifix] + hi[ifix])
    q, ok = kin.inverse(pts, arm)
    w = np.full(len(pts), np.nan)
    near = np.zeros(len(pts), dtype=bool)
    w[ok] = kin.manipulability(q[ok], arm)
    near[ok] = kin.near_singular(q[ok], arm)
    shape = (resolution, resolution)
    return u, v, w.reshape(shape), near.reshape(shape)


def plot(arm: kin.Arm, summary: WorkspaceSummary, path: str | Path) -> Path:
    """Write the x-z and y-z manipulability slices, singular zones marked, as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, panels = plt.subplots(1, 2, figsize=(12, 5.2), constrained_layout=True)
    labels = {"xz": ("x (m)", "z (m)", "y"), "yz": ("z (m)", "y (m)", "x")}
    for ax, plane in zip(panels, ("xz", "yz")):
        u, v, w, near = slice_map(arm, summary, plane)
        mesh = ax.pcolormesh(u, v, w * 1e6, shading="auto", cmap="viridis")
        if near.any():
            ax.contourf(u, v, near.astype(float), levels=[0.5, 1.5], colors="none", hatches=["////"])
            ax.contour(u, v, near.astype(float), levels=[0.5], colors="red", linewidths=1.0)
        xl, yl, fixed = labels[plane]
        ax.set(xlabel=xl, ylabel=yl, aspect="equal", title=f"{plane} slice ({fixed} fixed)")
        fig.colorbar(mesh, ax=ax, label="manipulability |det J| (cm^3)")
    fig.suptitle(
        "Manipulability over the reachable workspace (eq. 20); hatched red: within "
        f"{tol.NEAR_ELBOW_SINGULAR} rad / {tol.NEAR_AXIS_SINGULAR * 1e3:.0f} mm of a singular set"
    )
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
