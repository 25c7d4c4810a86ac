"""Residual plots like the paper's Fig. 16 and 17: each residual, its adaptive threshold,
the injected fault windows shaded and the confirmed detections marked.

Drawn from the bench's view (the FDI_Residual and FDI_DTC frames), so replay and HIL
plot the same thing. matplotlib is an optional dependency (extra ``plot``).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from ecu_fdi.contract.errors import FdiError
from ecu_fdi.shell.verdict import DtcMonitor, ResidualMonitor

_UNITS = ["m/s"] * 4 + ["N"] * 3


def plot_residuals(
    path: str | Path,
    residuals: ResidualMonitor,
    dtcs: DtcMonitor | None = None,
    injected: Sequence[dict] = (),
    title: str = "",
) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # pragma: no cover - depends on the install
        raise FdiError("--plot needs matplotlib: pip install 'suspension-fdi[plot]'") from None
    fig, axes = plt.subplots(7, 1, figsize=(11, 14), sharex=True)
    for j, ax in enumerate(axes, start=1):
        pts = residuals.series[j]
        if pts:
            t = [p[0] for p in pts]
            ax.plot(t, [p[1] for p in pts], lw=0.7, color="tab:blue", label=f"Res{j}")
            ax.plot(t, [p[2] for p in pts], lw=0.7, color="tab:red", ls="--", label="threshold")
            ax.plot(t, [-p[2] for p in pts], lw=0.7, color="tab:red", ls="--")
            nc = [p[0] for p in pts if p[4]]
            if nc:
                lo, hi = ax.get_ylim()
                ax.plot(nc, [lo] * len(nc), "|", color="0.6", ms=4, label="not completed")
        for inj in injected:
            ax.axvspan(inj["start_s"], inj["end_s"], color="orange", alpha=0.15)
        ax.set_ylabel(f"Res{j} [{_UNITS[j - 1]}]")
        ax.grid(True, lw=0.3)
    if dtcs is not None:
        for det in dtcs.detections():
            for ax in axes:
                ax.axvline(det["detected_s"], color="green", lw=0.8)
            label = det["component"] or "/".join(det["candidates"])
            axes[0].annotate(
                label, (det["detected_s"], 1.0), xycoords=("data", "axes fraction"), fontsize=8, color="green"
            )
    for inj in injected:
        axes[0].annotate(
            f"{inj['component']} {inj['change'] * 100:+.0f} %",
            (inj["start_s"], 1.08),
            xycoords=("data", "axes fraction"),
            fontsize=8,
            color="darkorange",
        )
    axes[0].legend(loc="upper right", fontsize=7)
    axes[-1].set_xlabel("time [s]")
    fig.suptitle(title or "DBG residuals")
    fig.tight_layout()
    try:
        fig.savefig(path, dpi=110)
    except OSError as exc:
        raise FdiError(f"{path}: cannot write plot: {exc.strerror}") from None
    finally:
        plt.close(fig)
