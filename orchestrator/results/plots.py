"""PNG figures for the command line (matplotlib, Agg backend)."""
from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import io
import warnings

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from fmus.packaging.files import write_text_nofollow

#: Values beyond this magnitude are clipped in a figure (a diverged run reaches 1e308; axis arithmetic overflows).
PLOT_LIMIT = 1e150


def _clip_lines(fig) -> None:
    """Clip every line of ``fig`` to +-PLOT_LIMIT (non-finite values left out) and say so in the title."""

    for ax in fig.axes:
        for line in ax.get_lines():
            y = np.asarray(line.get_ydata(), dtype=float)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                y = np.where(np.isfinite(y), np.clip(y, -PLOT_LIMIT, PLOT_LIMIT), np.nan)
            line.set_ydata(y)
        ax.relim()
        ax.autoscale_view()
    if fig.axes:
        ax = fig.axes[0]
        ax.set_title(ax.get_title() + f"\n(values beyond +-{PLOT_LIMIT:.0e} clipped: the run diverged)", fontsize=9)


def _save(fig, path):
    """Save ``fig`` as PNG at ``path``: written beside and renamed, never through a symbolic link; a figure
    whose values overflow the axis arithmetic (a diverged run) is drawn with them clipped instead of failing."""


    buf = io.BytesIO()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            try:
                fig.tight_layout()
                fig.savefig(buf, dpi=120, format="png")
            except (OverflowError, ValueError, FloatingPointError):
                buf = io.BytesIO()
                _clip_lines(fig)
                fig.tight_layout()
                fig.savefig(buf, dpi=120, format="png")
    finally:
        plt.close(fig)
    write_text_nofollow(path, buf.getvalue())


#: Line styles for overlaid curves: the first wide and light, later ones narrower and on top, so that
#: curves that coincide stay visible (a wide band with a dashed or dotted line inside it).
_STYLES = ({"color": "C0", "lw": 3.2, "alpha": 0.45, "ls": "-"},
           {"color": "C3", "lw": 1.3, "ls": "--"},
           {"color": "k", "lw": 1.0, "ls": ":"},
           {"color": "C2", "lw": 1.0, "ls": "-."})


def plot_series(path, t, series: dict, ylabel: str, title: str):
    """One axis, one line per entry of ``series`` (label -> values), every curve visible.

    Overlaid curves get the styles of ``_STYLES`` (wide light band, dashed, dotted, ...). When several
    curves agree to within 1 % of their range, a second panel shows each one's difference from the first
    (so a curve hidden by agreement still shows how it differs) and the legend gives the max difference.
    """
    items = list(series.items())
    ref = np.asarray(items[0][1], dtype=float)
    span = float(np.ptp(ref)) if ref.size else 0.0
    diffs = {label: np.asarray(y, dtype=float) - ref for label, y in items[1:]}
    close = bool(diffs) and span > 0 and all(np.nanmax(np.abs(d)) <= 0.01 * span for d in diffs.values())
    if close:
        fig, (ax, ax2) = plt.subplots(2, 1, figsize=(8, 5.5), sharex=True, gridspec_kw={"height_ratios": [3, 1.3]})
    else:
        fig, ax = plt.subplots(figsize=(8, 4))
    for i, (label, y) in enumerate(items):
        style = _STYLES[i % len(_STYLES)]
        if i > 0 and close:
            label = f"{label} (max |difference| {np.nanmax(np.abs(diffs[items[i][0]])):.1e})"
        ax.plot(t, y, label=label, zorder=2 + i, **style)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    if len(items) > 1:
        ax.legend(fontsize=8)
    if close:
        for i, (label, d) in enumerate(diffs.items(), start=1):
            ax2.plot(t, d, label=f"{label} - {items[0][0]}", **dict(_STYLES[i % len(_STYLES)], alpha=1.0, lw=0.8, ls="-"))
        ax2.set_ylabel("difference")
        ax2.grid(True, alpha=0.3)
        ax2.legend(fontsize=8)
        ax2.set_xlabel("time [s]")
    else:
        ax.set_xlabel("time [s]")
    _save(fig, path)


def plot_comparison(path, t, y_open, y_closed, *, open_label: str, closed_label: str, closed_final: float,
                    ylabel: str, title: str, caption: str = "", band: float = 0.05, t_open=None):
    """Open- against closed-loop response (the paper's Fig. 4) with the closed loop's settling band.

    The open loop is drawn as a light wide line under the closed loop; the shaded band is
    ``closed_final (1 +- band)``, the band the 5 % settling time refers to (see :mod:`fmus.metrics`).
    """
    fig, ax = plt.subplots(figsize=(9, 4.8))
    ax.plot(t if t_open is None else t_open, y_open, color="0.45", lw=1.0, alpha=0.8, label=open_label, zorder=2)
    ax.plot(t, y_closed, color="C3", lw=1.6, label=closed_label, zorder=3)
    lo, hi = sorted((closed_final * (1 - band), closed_final * (1 + band)))
    ax.axhspan(lo, hi, color="C3", alpha=0.12, lw=0, zorder=1, label=f"closed-loop final value ± {100 * band:g} %")
    ax.set_xlabel("time [s]")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8, loc="upper right")
    if caption:
        fig.text(0.01, 0.01, caption, fontsize=8, ha="left", va="bottom", wrap=True)
        fig.tight_layout(rect=(0, 0.05, 1, 1))
    else:
        fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_energy(path, t, terms: dict, title: str):
    """Energy terms over time, with the balance residual on a second axis."""
    fig, axes = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for i, (label, y) in enumerate(k for k in terms.items() if k[0] != "residual"):
        axes[0].plot(t, y, label=label, zorder=2 + i, **_STYLES[i % len(_STYLES)])
    axes[0].set_ylabel("energy [J]")
    axes[0].legend(fontsize=8)
    axes[0].grid(True, alpha=0.3)
    axes[0].set_title(title)
    if "residual" in terms:
        axes[1].plot(t, terms["residual"], color="k", lw=1.0)
    axes[1].set_ylabel("balance residual [J]")
    axes[1].set_xlabel("time [s]")
    axes[1].grid(True, alpha=0.3)
    _save(fig, path)


def plot_characteristic_values(path, mu, order):
    fig, ax = plt.subplots(figsize=(7, 4))
    k = np.arange(1, len(mu) + 1)
    ax.semilogy(k, mu, "o-", ms=4)
    ax.axvline(order + 0.5, color="r", ls="--", label=f"order r = {order}")
    ax.set_xlabel("index i")
    ax.set_ylabel("characteristic value mu_i")
    ax.set_title("Q-conjugated LQG characteristic values")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    _save(fig, path)


def plot_frequency_responses(path, w, curves: dict):
    """Largest singular value of G(jw): plant (torques -> collocated outputs) and controller (y -> u).

    ``curves``: {"plant": {label: sigma_max}, "controller": {label: sigma_max}}. The left panel
    compares the full design plant with the reduced model the controller was designed on; the
    right one the reduced controller with the full-order LQG controller of the same weights.
    """
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    titles = {"plant": "plant: torques -> collocated outputs y",
              "controller": "controller: y -> u (feedback torques)"}
    for ax, (key, series) in zip(axes, curves.items()):
        for (label, s), style in zip(series.items(), ("b-", "r--", "g-.")):
            ax.loglog(w, s, style, lw=1.0, label=label)
        ax.set_xlabel("frequency [rad/s]")
        ax.set_ylabel("largest singular value of G(jw)")
        ax.set_title(titles.get(key, key), fontsize=10)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle("Frequency responses, sigma_max: full vs reduced", fontsize=11)
    _save(fig, path)


def plot_step_size(path, history: dict, rejections: dict, title: str, counts=None):
    """Accepted macro steps over time (log scale), rejected attempts marked, and the error estimate.

    ``counts``: (accepted, rejected) for the legend when the histories are decimated.
    """
    fig, axes = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    t = np.asarray(history["time"])
    n_acc, n_rej = counts if counts is not None else (len(t), len(rejections["time"]))
    axes[0].semilogy(t, history["h"], lw=1.0, label=f"accepted ({n_acc})")
    if len(rejections["time"]):
        axes[0].semilogy(rejections["time"], rejections["h"], "rx", ms=4, label=f"rejected ({n_rej})")
    axes[0].set_ylabel("macro step h [s]")
    axes[0].set_title(title)
    axes[0].grid(True, which="both", alpha=0.3)
    axes[0].legend(fontsize=8)
    eps = np.asarray(history["eps"], dtype=float)
    axes[1].semilogy(t, np.where(eps > 0, eps, np.nan), "k", lw=0.6)
    axes[1].axhline(1.0, color="r", ls="--", lw=0.8)
    axes[1].set_ylabel("error estimate eps")
    axes[1].set_xlabel("time [s]")
    axes[1].grid(True, which="both", alpha=0.3)
    _save(fig, path)


def plot_baselines(path, rows):
    """baselines.png: theta_b step responses of every candidate and a bar chart of their margins."""
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(13, 4.5), gridspec_kw={"width_ratios": [3, 2]})
    t = rows[0]["step"]["t"]
    ax.plot(t, rows[0]["step"]["open"], color="0.7", lw=2.5, label="open loop")
    for i, r in enumerate(rows):
        ax.plot(t, r["step"]["closed"], label=r["label"], **dict(_STYLES[i % len(_STYLES)], lw=1.2, alpha=1.0))
    ax.set_xlabel("time [s]")
    ax.set_ylabel("angular position at b [rad]")
    ax.set_title("Unit step torques, exact response on the design mesh")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=6)
    labels = [r["label"].split(",")[0] + ("" if r["kind"] == "design" else f" ({r['kind']})") for r in rows]
    y = np.arange(len(rows))
    def dm(r, key):
        m = r["margins"][key]
        v = m.get("delay_margin")
        return np.nan if "skipped" in m else (np.inf if v is None else 1e3 * v)
    d1 = np.array([dm(r, "design") for r in rows])
    d2 = np.array([dm(r, "refined") for r in rows])
    fin = np.concatenate([d1[np.isfinite(d1)], d2[np.isfinite(d2)], [1.0]])
    cap = 2 * fin.max()
    bx.barh(y - 0.2, np.where(np.isinf(d1), cap, d1), height=0.4,
            label=f"design mesh N = {rows[0]['margins']['design']['N']}")
    bx.barh(y + 0.2, np.where(np.isinf(d2), cap, d2), height=0.4,
            label=f"refined N = {rows[0]['margins']['refined'].get('N')}")
    bx.set_xscale("log")
    bx.set_yticks(y)
    bx.set_yticklabels(labels, fontsize=6)
    bx.set_xlabel("input delay margin [ms] (bar at the right edge: infinite)")
    bx.legend(fontsize=7)
    bx.grid(True, alpha=0.3, axis="x")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
