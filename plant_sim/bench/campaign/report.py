"""The report of a campaign: ``summary.md`` (read it first), ``summary.json`` and plots.

:func:`write_report` writes the folder: the numbers come from
:mod:`~plant_sim.bench.campaign.summary` (whose docstring defines every figure), the
tables from :mod:`~plant_sim.bench.campaign.markdown`, the figures from
:mod:`~plant_sim.bench.campaign.plots`. matplotlib is optional (extra ``plot``): without it
the plots are skipped and ``summary.md`` says how to get them.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

from plant_sim.bench.campaign import markdown, plots
from plant_sim.bench.campaign.spec import CampaignSpec
from plant_sim.bench.campaign.summary import ReportError, poisson_upper, summarise, wilson

__all__ = ["ReportError", "poisson_upper", "summarise", "wilson", "write_fleet_report", "write_report"]


def _write_text(path: Path, text: str) -> None:
    try:
        path.write_text(text, encoding="utf-8")
    except OSError as exc:
        raise ReportError(f"{path}: cannot write: {exc.strerror or exc}") from None


def write_report(
    out_dir: Path,
    spec: CampaignSpec,
    records: Sequence[dict],
    factors: Sequence[float] | None = None,
    timing: dict | None = None,
) -> dict:
    """Write ``summary.md``, ``summary.json`` and the plots into ``out_dir``.

    Returns the :func:`summarise` dict with ``files`` (the paths written) and
    ``plots_skipped`` (why, or ``None``). ``timing`` ({"workers", "scheduler", "wall_s",
    "runs_per_min", ...}) goes into summary.md only.
    """
    out_dir = Path(out_dir)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ReportError(f"{out_dir}: cannot create the report folder: {exc.strerror or exc}") from None
    summary = summarise(spec, records, factors)
    faulty = [r for r in records if r.get("status") == "ok" and r["params"]["component"] is not None]
    drawn, skipped = _figures(out_dir, summary, faulty, factors)
    _write_text(out_dir / "summary.json", json.dumps(summary, indent=2) + "\n")
    _write_text(out_dir / "summary.md", markdown.render(spec, summary, timing, drawn, skipped))
    files = [str(out_dir / name) for name in ("summary.md", "summary.json", *drawn)]
    return {**summary, "files": files, "plots_skipped": skipped}


def write_fleet_report(
    out_dir: Path,
    spec,
    cars: Sequence[dict],
    records: Sequence[dict],
    factors: Sequence[float] | None = None,
    timing: dict | None = None,
) -> dict:
    """The report of a fleet (:mod:`~plant_sim.bench.campaign.fleet_summary` defines its figures):
    ``summary.md``, ``summary.json`` and the campaign plots over roads B-D."""
    from plant_sim.bench.campaign.fleet_markdown import render_fleet
    from plant_sim.bench.campaign.fleet_summary import summarise_fleet

    out_dir = Path(out_dir)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ReportError(f"{out_dir}: cannot create the report folder: {exc.strerror or exc}") from None
    summary = summarise_fleet(spec, cars, records, factors)
    body = summary["body"]
    faulty = [
        r
        for r in records
        if r.get("status") == "ok" and r["params"]["component"] is not None and r["params"]["road"]["class"] != "A"
    ]
    drawn, skipped = _figures(out_dir, body, faulty, factors)
    _write_text(out_dir / "summary.json", json.dumps(summary, indent=2) + "\n")
    _write_text(out_dir / "summary.md", render_fleet(spec, summary, timing, drawn, skipped))
    files = [str(out_dir / name) for name in ("summary.md", "summary.json", *drawn)]
    return {**summary, "files": files, "plots_skipped": skipped}


def _figures(out_dir: Path, summary: dict, faulty: list[dict], factors) -> tuple[list[str], str | None]:
    """The report's figures from ``summary`` (a campaign's, or a fleet's B-D body): the files
    drawn, and why none were (None if they were)."""
    plt = plots.pyplot()
    if plt is None:
        return [], "matplotlib is not installed"
    plots.plot_confusion(plt, summary, out_dir / "confusion.png")
    plots.plot_detection_vs_size(plt, summary, faulty, out_dir / "detection_vs_size.png")
    plots.plot_delays(plt, summary, faulty, out_dir / "delay.png")
    drawn = ["confusion.png", "detection_vs_size.png", "delay.png"]
    if any("bound" in r["outcome"] for r in faulty):
        name = summary["campaign"]["name"]
        plots.plot_bound(plt, name, faulty, out_dir / "bound.png")
        drawn.append("bound.png")
    if factors is not None and len(factors) > 1:
        plots.plot_roc(plt, summary, out_dir / "roc.png")
        drawn.append("roc.png")
    return drawn, None
