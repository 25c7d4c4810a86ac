"""The figures of a campaign report (matplotlib, optional: extra ``plot``)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from plant_sim.bench.campaign.summary import RATE_TARGET, ReportError


def pyplot():
    """matplotlib.pyplot on the Agg backend, or None when matplotlib is not installed."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    return plt


def _save(plt, fig, path: Path) -> None:
    try:
        fig.savefig(path, dpi=110)
    except OSError as exc:
        raise ReportError(f"{path}: cannot write plot: {exc.strerror or exc}") from None
    finally:
        plt.close(fig)


def plot_confusion(plt, s: dict, path: Path) -> None:
    conf = s["confusion"]
    m = np.array(conf["counts"], dtype=float)
    fig, ax = plt.subplots(figsize=(1.0 + 0.75 * len(conf["columns"]), 1.2 + 0.6 * len(conf["rows"])))
    ax.imshow(m, cmap="Blues", aspect="auto", vmin=0, vmax=max(1.0, m.max()))
    for i in range(m.shape[0]):
        for j in range(m.shape[1]):
            color = "white" if m[i, j] > 0.6 * max(1.0, m.max()) else "black"
            ax.text(j, i, f"{int(m[i, j])}", ha="center", va="center", fontsize=9, color=color)
    ax.set_xticks(range(len(conf["columns"])), conf["columns"], rotation=45, ha="right")
    ax.set_yticks(range(len(conf["rows"])), conf["rows"])
    ax.set_xlabel("reported")
    ax.set_ylabel("injected")
    ax.set_title(f"{s['campaign']['name']}: injected vs reported")
    fig.tight_layout()
    _save(plt, fig, path)


def _grid(plt, n: int, sharex: bool = True):
    ncols = min(4, max(1, n))
    nrows = max(1, math.ceil(n / ncols))
    fig, axes = plt.subplots(nrows, ncols, figsize=(3.2 * ncols, 2.8 * nrows), squeeze=False, sharex=sharex)
    return fig, axes.ravel()


def plot_detection_vs_size(plt, s: dict, faulty: list[dict], path: Path) -> None:
    comps = list(s["smallest_change"])
    fig, axes = _grid(plt, len(comps))
    for ax, c in zip(axes, comps):
        runs = [r for r in faulty if r["params"]["component"] == c]
        for sign, marker, label in ((1.0, "^", "+ change"), (-1.0, "v", "− change")):
            pts = [r for r in runs if math.copysign(1.0, r["params"]["change"]) == sign]
            if pts:
                # deterministic jitter from the run index, so that coincident points stay visible
                y = [float(r["outcome"]["detected"]) + 0.04 * (((r["index"] * 0.618034) % 1.0) - 0.5) for r in pts]
                ax.scatter([abs(r["params"]["change"]) for r in pts], y, marker=marker, s=18, alpha=0.7, label=label)
        bins = [b for b in s["smallest_change"][c]["bins"] if b["n"]]
        if bins:
            x = [math.sqrt(b["lo"] * b["hi"]) for b in bins]
            ax.plot(x, [b["detection_rate"] for b in bins], "-o", color="k", lw=1, ms=3, label="binned detection")
            ax.plot(x, [b["isolation_rate"] for b in bins], "--", color="0.5", lw=1, label="binned isolation")
        ax.axhline(RATE_TARGET, color="tab:red", lw=0.6, ls=":")
        ax.set_xscale("log")
        ax.set_ylim(-0.1, 1.1)
        ax.set_title(c, fontsize=10)
        ax.grid(True, lw=0.3)
    for ax in axes[len(comps) :]:
        ax.set_visible(False)
    if comps and axes[0].get_legend_handles_labels()[0]:
        axes[0].legend(fontsize=6, loc="center right")
    fig.supxlabel("|relative change|")
    fig.supylabel("detected (0/1), rate")
    fig.tight_layout()
    _save(plt, fig, path)


def plot_delays(plt, s: dict, faulty: list[dict], path: Path) -> None:
    comps = list(s["components"])
    delays = [
        [r["outcome"]["delay_s"] for r in faulty if r["params"]["component"] == c and r["outcome"]["detected"]]
        for c in comps
    ]
    fig, ax = plt.subplots(figsize=(1.5 + 0.9 * max(1, len(comps)), 4))
    pos = [i + 1 for i, d in enumerate(delays) if d]
    if pos:
        ax.boxplot([d for d in delays if d], positions=pos, widths=0.5, showfliers=False)
        for p, d in zip(pos, [d for d in delays if d]):
            ax.scatter(
                [p + 0.15 * (((k * 0.618034) % 1.0) - 0.5) for k in range(len(d))], d, s=10, alpha=0.6, color="tab:blue"
            )
    else:
        ax.text(0.5, 0.5, "no detections", transform=ax.transAxes, ha="center", va="center")
    ax.set_xticks(range(1, len(comps) + 1), comps)
    ax.set_xlim(0.5, len(comps) + 0.5)
    ax.set_ylabel("detection delay [s]")
    ax.set_title(f"{s['campaign']['name']}: delay from onset to detection")
    ax.grid(True, axis="y", lw=0.3)
    fig.tight_layout()
    _save(plt, fig, path)


def plot_roc(plt, s: dict, path: Path) -> None:
    fig, ax = plt.subplots(figsize=(6, 4.5))
    for fam, color, style in (("spring", "tab:blue", "-o"), ("damper", "tab:orange", "--s")):
        pts = [
            (p[fam]["per_hour"], p[fam]["detection"]["rate"], p["factor"])
            for p in s["roc"]
            if p[fam]["per_hour"] is not None and p[fam]["detection"]["rate"] is not None
        ]
        if not pts:
            continue
        pts.sort(key=lambda t: t[2])
        ax.plot([x for x, _, _ in pts], [y for _, y, _ in pts], style, color=color, ms=4, label=fam)
        for x, y, f in pts:
            ax.annotate(f"{f:g}", (x, y), textcoords="offset points", xytext=(4, 3), fontsize=7, color=color)
    ax.set_xscale("symlog", linthresh=1.0)
    ax.set_xlabel("false alarms per hour of healthy driving")
    ax.set_ylabel("detection rate")
    ax.set_ylim(-0.05, 1.05)
    ax.set_title(f"{s['campaign']['name']}: ROC over the threshold factor")
    ax.grid(True, lw=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8)
    fig.tight_layout()
    _save(plt, fig, path)


def plot_bound(plt, name: str, faulty: list[dict], path: Path) -> None:
    """Per component: each run's detection delay (the tests' decision) against its Lorden bound
    (``outcome["bound"]``, :mod:`~plant_sim.bench.campaign.bound`), log-log, with the lines
    delay = bound (optimal) and delay = 2 bound (the target)."""
    from ecu_fdi.contract.names import COMPONENTS

    fig, axes = _grid(plt, len(COMPONENTS), sharex=False)
    for ax, c in zip(axes, COMPONENTS):
        runs = [r for r in faulty if r["params"]["component"] == c and "bound" in r["outcome"]]
        pts = [
            (r["outcome"]["bound"]["bound_s"], r["outcome"]["decision"]["delay_s"])
            for r in runs
            if r["outcome"]["bound"]["bound_s"] and r["outcome"]["decision"]["delay_s"]
        ]
        missed = [  # the data allowed a detection, the ECU made none
            r["outcome"]["bound"]["bound_s"]
            for r in runs
            if r["outcome"]["bound"]["bound_s"] and not r["outcome"]["decision"]["delay_s"]
        ]
        if pts:
            ax.scatter([b for b, _ in pts], [d for _, d in pts], s=14, alpha=0.7, label="detected")
        if missed:
            ax.scatter(missed, [max(missed) * 3.0] * len(missed), marker="x", s=14, color="tab:red", label="missed")
        lo = min([b for b, _ in pts] + [d for _, d in pts] + missed + [1e-2])
        hi = max([b for b, _ in pts] + [d for _, d in pts] + missed + [1.0]) * 4.0
        x = np.array([lo, hi])
        ax.plot(x, x, color="k", lw=0.8, label="= bound")
        ax.plot(x, 2.0 * x, color="tab:red", lw=0.6, ls=":", label="2 x bound")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_title(f"{c} ({len(pts)} detected / {len(runs)})", fontsize=10)
        ax.grid(True, lw=0.3)
    if axes[0].get_legend_handles_labels()[0]:
        axes[0].legend(fontsize=6, loc="upper left")
    fig.supxlabel("Lorden bound from the run's information [s after onset]")
    fig.supylabel("ECU detection delay [s]")
    fig.suptitle(f"{name}: detection delay against the bound", fontsize=11)
    fig.tight_layout()
    _save(plt, fig, path)
