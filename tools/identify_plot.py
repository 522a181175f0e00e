"""`bfly identify --plot F.png`: the fits against the data they came from.

Panels (those the runs allow): the frame's torque balance (measured torque against
J_f ddvartheta + friction of the fit), the friction curve (u - J_f ddvartheta against
dvartheta with the fitted Coulomb + viscous line), and the camera's centre path (|p - c|
against varphi with the model's r(varphi)).
"""
from __future__ import annotations

import math

import numpy as np

from tools.plots import plt, save_figure


def _frame_panels(ax_bal, ax_fric, segs, f: dict) -> None:
    from gains.identify.frame import frame_samples
    a, w, u = np.concatenate([frame_samples(s) for s in segs], axis=1)
    J, b = f["frame_inertia_kgm2"]["value"], f["viscous_nms"]["value"]
    cp, cn = f["coulomb_pos_nm"]["value"], f["coulomb_neg_nm"]["value"]
    fric = b * w + np.where(w > 0, cp, -cn)
    ax_bal.plot(J * a + fric, u, ".", ms=2)
    lim = [float(np.min(u)), float(np.max(u))]
    ax_bal.plot(lim, lim, "k-", lw=0.7)
    ax_bal.set_xlabel("J_f ddvartheta + friction (fit) [N m]")
    ax_bal.set_ylabel("torque [N m]")
    ax_bal.set_title(f"frame: J_f = {J * 1e3:.4g} g m^2, residual {f['residual_rms_nm'] * 1e3:.2g} mN m")
    ax_fric.plot(w, u - J * a, ".", ms=2)
    v = np.linspace(float(np.min(w)), float(np.max(w)), 200)
    ax_fric.plot(v, b * v + np.where(v > 0, cp, -cn), "k-", lw=0.9)
    ax_fric.set_xlabel("dvartheta [rad/s]")
    ax_fric.set_ylabel("u - J_f ddvartheta [N m]")
    ax_fric.set_title(f"friction: c+ {cp * 1e3:.3g}, c- {cn * 1e3:.3g} mN m, b {b * 1e3:.3g} mN m s")


def _path_panel(ax, segs, g: dict, params) -> None:
    from gains.identify.ball import _points
    th, x, y = _points(segs)
    d, (cx, cy) = g["offset_rad"]["value"], g["pivot_m"]
    dx, dy = x - cx, y - cy
    ph = (th + d + np.arctan2(dx, dy)) % (2 * math.pi)
    ax.plot(ph, np.hypot(dx, dy) * 1e3, ".", ms=2, label="camera")
    grid = np.linspace(0, 2 * math.pi, 400)
    ax.plot(grid, params.centre_path().r(grid) * 1e3, "k-", lw=0.9, label="model r(varphi)")
    ax.set_xlabel("varphi mod 2 pi [rad]")
    ax.set_ylabel("|p - c| [mm]")
    ax.set_title(f"centre path: {g['path_rms_mm']:.3g} mm RMS, offset {d:.4g} rad")
    ax.legend(fontsize=8)


def plot_identify(segments, r: dict, params, path) -> None:
    """Write the figure of the result `r` of `bfly identify` to `path` (PNG)."""
    frame = [s for s in segments if not s.has_ball]
    ball = [s for s in segments if s.has_ball]
    panels = (2 if "frame" in r else 0) + (1 if "geometry" in r else 0)
    fig, ax = plt.subplots(max(1, panels), 1, figsize=(8, 3.6 * max(1, panels)), squeeze=False)
    ax = ax[:, 0]
    i = 0
    if "frame" in r:
        _frame_panels(ax[0], ax[1], frame, r["frame"])
        i = 2
    if "geometry" in r:
        _path_panel(ax[i], ball, r["geometry"], params)
    fig.tight_layout()
    save_figure(fig, path)
