"""Figures for the documentation: the rendered filings beside conventional field lines, and the
settling curve (alignment against step) from a trajectory's H5MD ``/observables``.

The field lines are matplotlib streamlines of the in-plane components (B_x, B_y) of the scene's
applied field sampled on the plate's top surface, the textbook drawing the filings should
reproduce. Rendering is left to ``warpmag.render``; this module only lays out the panels.
"""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np

__all__ = ["field_line_figure", "settling_curve", "comparison_figure"]


def _agg():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def field_line_figure(ax, scene, resolution: int = 160, height: float = 1.0e-4):
    """Draw the streamlines of the in-plane applied field at ``height`` above the plate on ``ax``."""
    hx, hy = scene.plate.size[0] / 2, scene.plate.size[1] / 2
    x = np.linspace(-hx, hx, resolution)
    y = np.linspace(-hy, hy, max(8, int(resolution * hy / hx)))
    gx, gy = np.meshgrid(x, y)
    pts = np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, scene.plate.z + height)])
    b = scene.field.field(pts)
    bx, by = b[:, 0].reshape(gx.shape), b[:, 1].reshape(gx.shape)
    mag = np.hypot(bx, by)
    ax.set_facecolor("#f4f1e8")
    ax.streamplot(x * 1e3, y * 1e3, bx, by, color=np.log10(np.maximum(mag, 1e-9)), cmap="copper_r", density=2.2, linewidth=0.6, arrowsize=0.6)
    ax.set_aspect("equal")
    ax.set_xlim(-hx * 1e3, hx * 1e3)
    ax.set_ylim(-hy * 1e3, hy * 1e3)
    ax.set_xlabel("x [mm]")
    ax.set_ylabel("y [mm]")
    ax.set_title("field lines of B on the plate (in-plane part)")


def settling_curve(ax, h5_path):
    """Plot median and 90th-percentile alignment angles (3-D, and in the plate's plane when the
    trajectory has them) against step from ``/observables``."""
    with h5py.File(h5_path, "r") as f:
        if "observables/alignment_median_deg" not in f:
            ax.text(0.5, 0.5, "no observables in this trajectory", ha="center", transform=ax.transAxes)
            return
        step = f["observables/alignment_median_deg/step"][:]
        med = f["observables/alignment_median_deg/value"][:]
        p90 = f["observables/alignment_p90_deg/value"][:]
        ip = "observables/alignment_inplane_median_deg"
        inplane = (f[ip + "/value"][:], f["observables/alignment_inplane_p90_deg/value"][:]) if ip in f else None
    ax.plot(step, med, label="median", color="#333")
    ax.plot(step, p90, label="90th percentile", color="#a55", ls="--")
    if inplane is not None:
        ax.plot(step, inplane[0], label="median, in the plate's plane", color="#333", lw=0.8, alpha=0.55)
        ax.plot(step, inplane[1], label="90th percentile, in the plane", color="#a55", ls="--", lw=0.8, alpha=0.55)
    ax.axhline(5.0, color="#333", lw=0.5, ls=":")
    ax.axhline(15.0, color="#a55", lw=0.5, ls=":")
    ax.set_xlabel("step")
    ax.set_ylabel("angle between long axis and B [deg]")
    ax.set_ylim(0, 90)
    ax.legend(frameon=False)
    ax.set_title("settling")


def comparison_figure(h5_path, out_path, image: np.ndarray | None = None, frame: int = -1, device=None, progress: bool = False) -> Path:
    """Write a three-panel PNG: rendered filings, field lines of the same source, settling curve.

    ``progress`` shows a bar over its four parts (render, field lines, settling curve, PNG).
    """
    from .io.h5md import read_scene

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=4, desc=f"figure of {Path(h5_path).name}", unit="part", dynamic_ncols=True, mininterval=0.0)

    def tick(what):
        if bar is not None:
            bar.set_postfix_str(what)
            bar.update(1)

    try:
        return _comparison_figure(h5_path, out_path, image, frame, device, read_scene(h5_path), tick)
    finally:
        if bar is not None:
            bar.close()


def _comparison_figure(h5_path, out_path, image, frame, device, scene, tick) -> Path:
    plt = _agg()
    if image is None:
        from .render.frames import render_trajectory_frame

        image = render_trajectory_frame(Path(h5_path), frame, "top", 1200, None, "iron", 2, True, device)
    tick("filings rendered")
    aspect = scene.plate.size[1] / scene.plate.size[0]
    fig = plt.figure(figsize=(18, 6.2 * max(aspect, 0.5) + 0.8), dpi=110)
    gs = fig.add_gridspec(1, 3, width_ratios=[1.0, 1.0, 0.7])
    a0 = fig.add_subplot(gs[0])
    a0.imshow(image)
    a0.set_axis_off()
    a0.set_title(f"{scene.name}: simulated filings")
    field_line_figure(fig.add_subplot(gs[1]), scene)
    tick("field lines drawn")
    settling_curve(fig.add_subplot(gs[2]), h5_path)
    tick("settling curve drawn")
    fig.tight_layout()
    out_path = Path(out_path)
    fig.savefig(out_path, format="png")
    plt.close(fig)
    tick("saved")
    return out_path
