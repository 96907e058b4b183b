"""The matplotlib figures of a sweep: stability map, tail ratios, designs side by side, and the channel maps
(verdict per delay x mesh, robustness to actuator gains)."""
from __future__ import annotations

import io
import os

import numpy as np

from fmus.packaging.files import write_text_nofollow
from orchestrator.spec.sweep import SweepSpec


def _channel_figures(spec: SweepSpec, out: str, maps: dict) -> list:
    """stability_delay_map.png (verdict per delay x mesh at nominal gains) and gain_robustness.png (stable
    fraction of the gain draws per delay x mesh), one panel per design (columns) and bond kind (rows)."""
    import matplotlib  # matplotlib only when figures are drawn (0.5 s import)
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # matplotlib only when figures are drawn (0.5 s import)
    from matplotlib.patches import Rectangle  # matplotlib only when figures are drawn (0.5 s import)

    labels = [lab for lab, _ in spec.designs]
    kinds = sorted({m["bond_kind"] for m in maps.values()}, key=lambda k: (k != "direct", str(k)))
    files = []
    for name, what in (("stability_delay_map.png", "nominal_gains"), ("gain_robustness.png", "gain_draws")):
        if what == "gain_draws" and not any(m["gain_draws"] for m in maps.values()):
            continue
        fig, axs = plt.subplots(len(kinds), len(labels), figsize=(3.6 * len(labels), 3.0 * len(kinds)),
                                squeeze=False)
        for i, kind in enumerate(kinds):
            for j, lab in enumerate(labels):
                a = axs[i][j]
                m = maps[f"{lab}/{kind or 'bonds'}"]
                cells = m[what]
                ds = sorted({c["delay"] for c in cells}, key=lambda x: (x is None, x))
                ns = sorted({c["N"] for c in cells}, key=lambda x: (x is None, x))
                for c in cells:
                    x, y = ds.index(c["delay"]), ns.index(c["N"])
                    if what == "nominal_gains":
                        face = {True: "tab:green", False: "tab:red", None: "0.6"}[c["stable"]]
                        g = c["eig_max_real"]
                        text = "" if g is None else f"{g:+.1e}"
                    else:
                        frac = c["stable"] / c["draws"] if c["draws"] else 0.0
                        face = (1.0 - frac, 0.25 + 0.5 * frac, 0.2)
                        text = f"{c['stable']}/{c['draws']}"
                    a.add_patch(Rectangle((x - 0.5, y - 0.5), 1, 1, facecolor=face, edgecolor="white"))
                    a.text(x, y, text, ha="center", va="center", fontsize=6, color="white")
                a.set_xlim(-0.5, len(ds) - 0.5)
                a.set_ylim(-0.5, len(ns) - 0.5)
                a.set_xticks(range(len(ds)), ["" if d is None else f"{1e3 * d:g}" for d in ds], fontsize=7)
                a.set_yticks(range(len(ns)), ["" if n is None else str(n) for n in ns], fontsize=7)
                a.set_title(f"{lab}, {kind or 'bonds'} bonds", fontsize=9)
                if i == len(kinds) - 1:
                    a.set_xlabel("bond delay [ms]")
                if j == 0:
                    a.set_ylabel("true-plant mesh N")
        fig.suptitle(f"{spec.name}: " + ("verdict at nominal actuator gains (number: growth rate of the "
                                         "co-simulated loop, 1/s)" if what == "nominal_gains" else
                                         "stable fraction of the actuator-gain draws"), fontsize=10)
        fig.tight_layout()
        fig.savefig(os.path.join(out, name), dpi=110)
        plt.close(fig)
        files.append(name)
    return files


def _heatmap(a, rs, ax_x, ax_y, colors) -> None:
    """Grid cells over two list axes: red unstable (any sample of the cell), grey failed or undecided,
    else green shaded by the cell's largest tail ratio (the number printed in the cell)."""
    from matplotlib.patches import Rectangle  # matplotlib only when figures are drawn (0.5 s import)

    xv, yv = list(ax_x.values), list(ax_y.values)
    for i, x in enumerate(xv):
        for j, y in enumerate(yv):
            cell = [r for r in rs if r.get(f"axis:{ax_x.name}") == x and r.get(f"axis:{ax_y.name}") == y]
            if not cell:
                continue
            verdicts = [r.get("stable") for r in cell]
            if False in verdicts:
                face, text = colors[False], "unstable"
            elif None in verdicts:
                face, text = colors[None], "failed"
            else:
                tails = [r.get("tail_ratio") for r in cell if isinstance(r.get("tail_ratio"), (int, float))]
                tail = max(tails) if tails else None
                shade = 0.35 + 0.5 * (1 - min(1.0, tail)) if tail is not None else 0.6
                face, text = (0.1, shade, 0.2), (f"{tail:.2g}" if tail is not None else "")
            a.add_patch(Rectangle((i - 0.5, j - 0.5), 1, 1, facecolor=face, edgecolor="white"))
            a.text(i, j, text, ha="center", va="center", fontsize=6, color="white")
    a.set_xlim(-0.5, len(xv) - 0.5)
    a.set_ylim(-0.5, len(yv) - 0.5)
    a.set_xticks(range(len(xv)), [f"{v:g}" if isinstance(v, float) else str(v) for v in xv], fontsize=7)
    a.set_yticks(range(len(yv)), [f"{v:g}" if isinstance(v, float) else str(v) for v in yv], fontsize=7)


def _savefig(fig, path: str) -> None:
    """Save a sweep figure beside and rename it (never through a symbolic link)."""
    import matplotlib.pyplot as plt  # matplotlib only when figures are drawn (0.5 s import)

    b = io.BytesIO()
    try:
        fig.savefig(b, dpi=110, format="png")
    finally:
        plt.close(fig)
    write_text_nofollow(path, b.getvalue())


def _figures(spec: SweepSpec, out: str, rows) -> list:
    import matplotlib  # matplotlib only when figures are drawn (0.5 s import)
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # matplotlib only when figures are drawn (0.5 s import)

    files = []
    num_axes = [a for a in spec.axes if a.kind == "plant" or a.name == "step_size"
                or (a.values and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in a.values))]
    labels = [lab for lab, _ in spec.designs]
    colors = {True: "tab:green", False: "tab:red", None: "0.6"}

    def logish(vals):
        v = [x for x in vals if isinstance(x, (int, float)) and x > 0]
        return len(v) == len(vals) and v and max(v) / min(v) >= 10

    if len(num_axes) >= 2 and rows:
        ax_x, ax_y = num_axes[0], num_axes[1]
        fig, axs = plt.subplots(1, len(labels), figsize=(4.5 * len(labels), 4), squeeze=False, sharey=True)
        for k, lab in enumerate(labels):
            a = axs[0][k]
            rs = [r for r in rows if r.get("design") == lab]
            if ax_x.values is not None and ax_y.values is not None:
                _heatmap(a, rs, ax_x, ax_y, colors)
            else:
                for st in (True, False, None):
                    pts = [(r[f"axis:{ax_x.name}"], r[f"axis:{ax_y.name}"]) for r in rs if r.get("stable") is st]
                    if pts:
                        a.scatter(*zip(*pts), c=colors[st], marker="s", s=60,
                                  label={True: "stable", False: "unstable", None: "failed / undecided"}[st])
                xs = [r[f"axis:{ax_x.name}"] for r in rs]
                ys = [r[f"axis:{ax_y.name}"] for r in rs]
                if logish(xs):
                    a.set_xscale("log")
                if logish(ys):
                    a.set_yscale("log")
            a.set_xlabel(ax_x.name + (" / nominal" if ax_x.relative else ""))
            a.set_title(f"{lab}: stable {sum(1 for r in rs if r.get('stable') is True)}/{len(rs)}")
            a.grid(True, alpha=0.3)
        axs[0][0].set_ylabel(ax_y.name + (" / nominal" if ax_y.relative else ""))
        if axs[0][-1].get_legend_handles_labels()[0]:
            axs[0][-1].legend(loc="best", fontsize=8)
        fig.suptitle(f"{spec.name}: stability map (decided by {spec.metric}; number: largest theta_b tail ratio)")
        fig.tight_layout()
        _savefig(fig, os.path.join(out, "stability_map.png"))
        files.append("stability_map.png")
    if num_axes and rows:
        fig, axs = plt.subplots(1, len(num_axes), figsize=(4.5 * len(num_axes), 4), squeeze=False)
        for k, ax in enumerate(num_axes):
            a = axs[0][k]
            for lab in labels:
                pts = [(r[f"axis:{ax.name}"], r["tail_ratio"]) for r in rows
                       if r.get("design") == lab and isinstance(r.get("tail_ratio"), (int, float))]
                if pts:
                    a.scatter(*zip(*pts), label=lab, s=25, alpha=0.8)
            if logish([r[f"axis:{ax.name}"] for r in rows]):
                a.set_xscale("log")
            a.set_yscale("log")
            a.set_xlabel(ax.name + (" / nominal" if ax.relative else ""))
            a.set_ylabel("theta_b tail variance ratio (closed / open)")
            a.grid(True, which="both", alpha=0.3)
            if a.get_legend_handles_labels()[0]:
                a.legend(fontsize=8)
        fig.suptitle(f"{spec.name}: tail ratio against each axis")
        fig.tight_layout()
        _savefig(fig, os.path.join(out, "tail_ratio.png"))
        files.append("tail_ratio.png")
    if rows:
        fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 4))
        x = np.arange(len(labels))
        for st, off, name in ((True, -0.25, "stable"), (False, 0.0, "unstable"), (None, 0.25, "failed / undecided")):
            counts = [sum(1 for r in rows if r.get("design") == lab and r.get("stable") is st) for lab in labels]
            a1.bar(x + off, counts, width=0.25, color=colors[st], label=name)
        passive = {lab: next((r.get("controller_passive") for r in rows if r.get("design") == lab), None)
                   for lab in labels}
        a1.set_xticks(x, [f"{lab}\n({'passive' if passive[lab] else 'not certified passive'})" for lab in labels])
        a1.set_ylabel("samples")
        a1.legend(fontsize=8)
        data = [[r["tail_ratio"] for r in rows if r.get("design") == lab and isinstance(r.get("tail_ratio"), float)
                 and np.isfinite(r["tail_ratio"]) and r["tail_ratio"] > 0] for lab in labels]
        if any(data):
            a2.boxplot([d or [np.nan] for d in data])
            a2.set_xticks(x + 1, labels)
            a2.set_yscale("log")
        a2.set_ylabel("theta_b tail variance ratio")
        fig.suptitle(f"{spec.name}: controllers side by side")
        fig.tight_layout()
        _savefig(fig, os.path.join(out, "designs.png"))
        files.append("designs.png")
    return files
