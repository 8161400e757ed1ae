"""PNG figures of a :class:`StabilityReport` (:func:`write_plots`)."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .common import PLANT_INPUTS
from .loop import closed_loop, default_omega, freq_response, loop_channel
from .report import StabilityReport, _estimate_label

# ------------------------------------------------------------------------------------------
# plots

def write_plots(report: StabilityReport, out_dir) -> list[Path]:
    """PNG figures: eigenvalue maps, K1 root locus, singular values and per-channel Bode of L.

    Returns
    -------
    list of Path
        ``eigenvalues.png`` (s-plane: continuous and sampled-equivalent closed-loop eigenvalues,
        full and zoomed; z-plane with the unit circle), ``k1_locus.png`` (closed-loop eigenvalues
        as K1 grows to 1.5 x its margin), ``singular_values.png`` (sigma of L, S and T,
        continuous and sampled) and ``bode_channels.png`` (loop-at-a-time L_i, with the margins).
    """
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files = []
    sc = report.scenario
    sc_c = np.array([m["s"] for m in report.modes])
    sc_d = np.array([m["s"] for m in report.modes_sampled])
    zd = np.array([m["eig"] for m in report.modes_sampled])

    fig, ax = plt.subplots(1, 3, figsize=(15, 4.8))
    for a, lim in ((ax[0], None), (ax[1], 0.5)):
        a.axvline(0, color="k", lw=0.8)
        a.axhline(0, color="k", lw=0.5)
        a.plot(sc_c.real, sc_c.imag, "o", mfc="none", ms=8, label="continuous")
        a.plot(sc_d.real, sc_d.imag, "x", ms=7, label=f"sampled, ln(z)/h (h = {sc.period_s} s)")
        a.set_xlabel("Re s (1/s)")
        a.set_ylabel("Im s (rad/s)")
        a.grid(alpha=0.3)
        if lim:
            a.set_xlim(-lim, 0.1)
            a.set_ylim(-2.0, 2.0)
            a.set_title("zoom: slow modes")
        else:
            a.set_title(f"closed-loop eigenvalues ({sc.name}, estimate "
                        f"{_estimate_label(report.estimate)})")
        a.legend(fontsize=8)
    th = np.linspace(0, 2 * np.pi, 400)
    ax[2].plot(np.cos(th), np.sin(th), "k", lw=0.8)
    ax[2].plot(zd.real, zd.imag, "x")
    ax[2].set_xlim(0.98, 1.002)
    ax[2].set_ylim(-0.01, 0.01)
    ax[2].set_title("z-plane (near z = 1)")
    ax[2].set_xlabel("Re z")
    ax[2].set_ylabel("Im z")
    ax[2].grid(alpha=0.3)
    fig.tight_layout()
    files.append(out / "eigenvalues.png")
    fig.savefig(files[-1], dpi=110)
    plt.close(fig)

    km = report.k1["continuous"]["upper"]
    kmax = 1.5 * km if math.isfinite(km) else 3.0
    A0 = closed_loop(report.plant, report.controller_k1_zero.continuous).A
    dA = report.closed_loop.A - A0
    ks = np.linspace(0.05, kmax, 120)
    fig, ax = plt.subplots(figsize=(7, 5.5))
    pts = np.array([np.linalg.eigvals(A0 + k * dA) for k in ks])
    for j in range(pts.shape[1]):
        sca = ax.scatter(pts[:, j].real, pts[:, j].imag, c=ks, s=6, cmap="viridis")
    ax.plot(sc_c.real, sc_c.imag, "ro", mfc="none", ms=9, label="K1 x 1 (nominal)")
    if math.isfinite(km):
        lm = np.linalg.eigvals(A0 + km * dA)
        ax.plot(lm.real, lm.imag, "k+", ms=10, label=f"K1 x {km:.3f} (margin)")
    ax.axvline(0, color="k", lw=0.8)
    ax.set_xlim(-1.5, 0.4)
    ax.set_ylim(-2.5, 2.5)
    ax.set_xlabel("Re s (1/s)")
    ax.set_ylabel("Im s (rad/s)")
    ax.set_title("closed-loop eigenvalues vs K1 factor")
    fig.colorbar(sca, label="K1 factor")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    files.append(out / "k1_locus.png")
    fig.savefig(files[-1], dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(1, 2, figsize=(13, 4.8), sharey=True)
    for a, Ls, title in ((ax[0], report.loop, "continuous"),
                         (ax[1], report.loop_sampled, f"sampled (h = {sc.period_s} s)")):
        w = default_omega(Ls.dt, 800)
        Lw = freq_response(Ls, w)
        I = np.eye(4)
        sv = np.array([np.linalg.svd(X, compute_uv=False) for X in Lw])
        Sw = np.array([np.linalg.svd(np.linalg.inv(I + X), compute_uv=False) for X in Lw])
        Tw = np.array([np.linalg.svd(X @ np.linalg.inv(I + X), compute_uv=False) for X in Lw])
        a.loglog(w, sv, "C0", lw=1)
        a.loglog(w, Sw[:, 0], "C3", lw=1.5, label="sigma_max(S)")
        a.loglog(w, Tw[:, 0], "C2", lw=1.5, label="sigma_max(T)")
        a.plot([], [], "C0", label="sigma_i(L)")
        a.axhline(1, color="k", lw=0.6)
        a.set_xlabel("w (rad/s)")
        a.set_title(f"L = -K P at the plant input, {title}")
        a.grid(alpha=0.3, which="both")
        a.legend(fontsize=8)
    ax[0].set_ylabel("singular value")
    fig.tight_layout()
    files.append(out / "singular_values.png")
    fig.savefig(files[-1], dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(2, 4, figsize=(16, 6.5), sharex=True)
    w = default_omega(None, 800)
    for i, name in enumerate(PLANT_INPUTS):
        Li = freq_response(loop_channel(report.plant, report.controller.continuous, i), w)[:, 0, 0]
        mg = report.margins["channels"][name]
        ax[0, i].loglog(w, np.abs(Li))
        ax[0, i].axhline(1, color="k", lw=0.6)
        ax[0, i].set_title(f"L_{name} (others closed)\nPM {mg['phase_margin_deg']:.1f} deg, "
                           f"GM {mg['gain_margin']:.3g}, disk {mg['disk_margin']:.2f}",
                           fontsize=9)
        ph = np.degrees(np.unwrap(np.angle(Li)))
        ph -= 360.0 * math.ceil(ph[-1] / 360.0)          # high-frequency end in (-360, 0]
        ax[1, i].semilogx(w, ph)
        ax[1, i].set_xlabel("w (rad/s)")
        ax[0, i].grid(alpha=0.3, which="both")
        ax[1, i].grid(alpha=0.3, which="both")
    ax[0, 0].set_ylabel("|L_i|")
    ax[1, 0].set_ylabel("phase (deg)")
    fig.tight_layout()
    files.append(out / "bode_channels.png")
    fig.savefig(files[-1], dpi=110)
    plt.close(fig)
    return files
