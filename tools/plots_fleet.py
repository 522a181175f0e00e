"""Fleet figures (matplotlib, Agg): paper Figs. 5, 6, 7 from a `FleetResult`.

- ring / average (Figs. 6, 7): each robot's lateness relative to the active average,
  tau_i - mean(tau over the counting robots), against t; solid vertical lines at launches,
  dashed at stops, dotted at crashes/kills; a second panel zooms to +-5 x the sync threshold.
- clock (Fig. 5): each robot's lateness on the shared schedule h_i = tau* - tau_i against t,
  dashed vertical lines where synchronization is switched on (first launch) and off.
"""
from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from tools.fleet_metrics import relative_lateness  # noqa: E402
from tools.plots import save_figure  # noqa: E402


def _markers(ax, events: dict, with_labels: bool = False) -> None:
    for kind, style, color in (("launches", "-", "0.55"), ("stops", "--", "0.35"),
                               ("kills", ":", "C3")):
        for rid, t in sorted(events.get(kind, {}).items(), key=lambda kv: kv[1]):
            ax.axvline(float(t), ls=style, color=color, lw=0.8)
            if with_labels:
                ax.annotate(f"{'+' if kind == 'launches' else '-'}{rid}", (float(t), 1.0),
                            xycoords=("data", "axes fraction"), fontsize=7,
                            ha="left", va="top", color=color)


def plot_fleet(result, path) -> None:
    """Write the fleet figure for `result` (a FleetResult) to `path` (PNG)."""
    m, s, ev = result.metrics, result.series, result.events
    if m["scheme"] == "clock":
        return _plot_clock(m, s, ev, path)
    t = s["t"]
    rel, spread = relative_lateness(s)
    thr = m["sync_threshold_s"]
    fig, ax = plt.subplots(3, 1, figsize=(10, 9), sharex=True,
                           gridspec_kw={"height_ratios": [3, 2, 1.3]})
    for i in range(rel.shape[0]):
        ax[0].plot(t, rel[i], lw=1.0, label=f"robot {i}")
        ax[1].plot(t, rel[i], lw=0.8)
    ax[0].set_ylabel(r"$\tau_i - \bar\tau$ [s]")
    ax[0].legend(loc="upper right", fontsize=7, ncol=3)
    title = {"ring": "Fig. 6 style: ring (neighbour) reference",
             "average": "Fig. 7 style: average reference"}[m["scheme"]]
    st = m.get("settling_time_s")
    ax[0].set_title(f"{title}, {m['robots']} robots"
                    + (f", first sync after {st:.1f} s" if st is not None else ""))
    ax[1].set_ylim(-5 * thr, 5 * thr)
    ax[1].axhspan(-thr, thr, color="C2", alpha=0.12)
    ax[1].set_ylabel("zoom [s]")
    ax[2].semilogy(t, np.where(spread > 0, spread, np.nan), color="k", lw=0.9)
    ax[2].axhline(thr, color="C2", ls="--", lw=0.8)
    ax[2].set_ylabel("spread [s]")
    ax[2].set_xlabel("t [s]")
    for a in ax:
        _markers(a, ev, with_labels=a is ax[0])
        a.grid(alpha=0.3)
    fig.tight_layout()
    save_figure(fig, path)


def _plot_clock(m, s, ev, path) -> None:
    t = s["t"]
    fig, ax = plt.subplots(2, 1, figsize=(10, 7), sharex=True,
                           gridspec_kw={"height_ratios": [3, 2]})
    for i in range(s["h"].shape[0]):
        ax[0].plot(t, s["h"][i], lw=1.0, label=f"robot {i}")
        ax[1].plot(t, s["h"][i], lw=0.8)
    thr = m["sync_threshold_s"]
    ax[1].set_ylim(-25 * thr, 25 * thr)
    ax[1].axhspan(-thr, thr, color="C2", alpha=0.12)
    ax[0].set_ylabel(r"$h_i = t - \tau_i$ [s]")
    ax[1].set_ylabel("zoom [s]")
    ax[1].set_xlabel("t [s]")
    ax[0].legend(loc="upper right", fontsize=8)
    ax[0].set_title(f"Fig. 5 style: {m['robots']} robots on a shared clock")
    on = min(ev.get("launches", {}).values(), default=None)
    for a in ax:
        if on is not None:
            a.axvline(on, ls="--", color="k", lw=0.8)
        if ev.get("sync_off_s") is not None:
            a.axvline(ev["sync_off_s"], ls="--", color="k", lw=0.8)
        _markers(a, {k: v for k, v in ev.items() if k in ("stops", "kills")})
        a.axhline(0.0, color="k", lw=0.4)
        a.grid(alpha=0.3)
    fig.tight_layout()
    save_figure(fig, path)
