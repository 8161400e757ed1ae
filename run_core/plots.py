"""PNG figures reproducing the paper's Fig. 2a/2b and Fig. 3a/3b from a trajectory."""
from __future__ import annotations

from pathlib import Path

import numpy as np


def out_of_view_spans(t: np.ndarray, visible: np.ndarray) -> list[tuple[float, float]]:
    """[(t_start, t_end), ...] of the runs of samples with visible < 0.5 (t_end: the next sample)."""
    lost = np.asarray(visible) < 0.5
    if not lost.any():
        return []
    edges = np.flatnonzero(np.diff(np.r_[0, lost.astype(np.int8), 0]))
    t_next = np.r_[t, t[-1] + (t[-1] - t[-2] if len(t) > 1 else 0.0)]
    return [(float(t[a]), float(t_next[b])) for a, b in zip(edges[::2], edges[1::2])]


def write_figures(rows: np.ndarray, columns: tuple[str, ...], targets, out_dir: Path) -> list[Path]:
    """Write fig2a_position.png, fig2b_euler.png, fig3a_image_error.png, fig3b_projection_error.png.

    Parameters
    ----------
    rows : ndarray, shape (n, len(columns))
        Trajectory rows as written to trajectory.csv.
    columns : tuple of str
        Column names of ``rows``.
    targets : run_core.results.Targets
        Desired pixel, used for the image errors.
    out_dir : Path
        Destination folder.
    """
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    c = {name: rows[:, i] for i, name in enumerate(columns)}
    t = c["t"]
    paths = []

    def save(fig, name):
        p = out_dir / name
        fig.tight_layout()
        fig.savefig(p, dpi=110)
        plt.close(fig)
        paths.append(p)

    fig, ax = plt.subplots(3, 1, sharex=True, figsize=(7, 6))
    for a, name in zip(ax, ("x", "y", "z")):
        a.plot(t, c[name])
        a.set_ylabel(f"{name} (NED) [m]")
        a.grid(True)
    ax[-1].set_xlabel("time [s]")
    fig.suptitle("Fig. 2a: position of the helicopter")
    save(fig, "fig2a_position.png")

    fig, ax = plt.subplots(3, 1, sharex=True, figsize=(7, 6))
    for a, name, label in zip(ax, ("phi", "theta", "psi"), ("roll phi", "pitch theta", "yaw psi")):
        a.plot(t, np.degrees(c[name]))
        a.set_ylabel(f"{label} [deg]")
        a.grid(True)
    ax[-1].set_xlabel("time [s]")
    fig.suptitle("Fig. 2b: Euler angles (ZYX)")
    save(fig, "fig2b_euler.png")

    fig, ax = plt.subplots(figsize=(7, 4))
    vis = c["visible"] >= 0.5
    ax.plot(t, np.where(vis, c["img_u"] - targets.y_d[0], np.nan), label="u - u_d")
    ax.plot(t, np.where(vis, c["img_v"] - targets.y_d[1], np.nan), label="v - v_d")
    spans = out_of_view_spans(t, c["visible"])
    for i, (a, b) in enumerate(spans):
        ax.axvspan(a, b, color="0.8", label=f"out of view ({sum(e - s for s, e in spans):.2f} s)" if i == 0 else None)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("image error [px]")
    ax.grid(True)
    ax.legend()
    ax.set_title("Fig. 3a: position errors on the image plane")
    save(fig, "fig3a_image_error.png")

    fig, ax = plt.subplots(figsize=(7, 4))
    if np.isfinite(c["e1_u"]).any():
        ax.plot(t, c["e1_u"], label="e_1 (u row)")
        ax.plot(t, c["e1_v"], label="e_1 (v row)")
        ax.legend()
    else:
        ax.text(0.5, 0.5, "no estimator diagnostics in this run", ha="center", transform=ax.transAxes)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("estimated projection error e_1 [px * m]")
    ax.grid(True)
    ax.set_title("Fig. 3b: an estimated projection error (eq. 35)")
    save(fig, "fig3b_projection_error.png")
    return paths


def write_points_figure(points: np.ndarray, points_d: np.ndarray, out_dir: Path) -> Path:
    """fig_points_image.png: each feature point's path in the image (several points).

    Parameters
    ----------
    points : ndarray, shape (m, n, 2)
        Pixels of the n points at m instants, px (NaN while out of view).
    points_d : ndarray, shape (n, 2)
        The desired image, px.
    out_dir : Path
        Destination folder.
    """
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 5.5))
    for k in range(points.shape[1]):
        line, = ax.plot(points[:, k, 0], points[:, k, 1], lw=1.0, label=f"point {k + 1}")
        ax.plot(points[0, k, 0], points[0, k, 1], "o", color=line.get_color(), ms=4)
        ax.plot(*points_d[k], "x", color=line.get_color(), ms=9, mew=2)
    ax.invert_yaxis()                    # image v grows downwards
    ax.set_xlabel("u [px]")
    ax.set_ylabel("v [px]")
    ax.set_title("Feature points in the image (o start, x desired)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(fontsize=8)
    p = out_dir / "fig_points_image.png"
    fig.tight_layout()
    fig.savefig(p, dpi=110)
    plt.close(fig)
    return p
