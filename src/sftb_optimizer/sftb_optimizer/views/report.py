"""A self-contained HTML report of a run (pure): figures embedded as base64 PNG, tables.

:func:`codesign_report` is what every ``~/optimize`` run of ``sftb-optimizer`` writes next to
its MCAP (``<run>-report.html``): the outcome, the comparison of the given, start and final
designs (index, margins, Ms, step figures), every constraint with its margin to its limit,
the live verification, what was pushed, and the run's figures. :func:`demo_report` gathers
the demo's table and each run's report figures in one file. One file, no external resource:
it can be mailed or archived as is.
"""

from __future__ import annotations

import base64
import html
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

__all__ = [
    "codesign_report",
    "constraint_rows",
    "demo_report",
    "html_report",
    "write_run_views_and_report",
]

_STYLE = (
    "body{font-family:sans-serif;margin:2em;max-width:70em}table{border-collapse:collapse;"
    "margin:1em 0}td,th{border:1px solid #bbb;padding:.25em .6em;text-align:right}"
    "th{background:#eee}td:first-child,th:first-child{text-align:left}.bad{color:#b00;"
    "font-weight:bold}img{max-width:100%;border:1px solid #ddd;margin:.5em 0}pre{background:"
    "#f6f6f6;padding:.6em}"
)

Table = tuple[str, Sequence[str], Sequence[Sequence[Any]]]
"""``(caption, column headings, rows)``."""


def _cell(value: Any) -> str:
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else '<span class="bad">NO</span>'
    if isinstance(value, float):
        return "-" if not math.isfinite(value) else f"{value:.5g}"
    return html.escape(str(value))


def _relative(live: float | None, predicted: float | None) -> float | None:
    if live is None or not predicted or not math.isfinite(live):
        return None
    return live / predicted - 1.0


def _image(path: Path) -> str:
    data = base64.b64encode(Path(path).read_bytes()).decode("ascii")
    return f'<img alt="{html.escape(Path(path).name)}" src="data:image/png;base64,{data}">'


def html_report(
    path: str | os.PathLike[str],
    title: str,
    paragraphs: Sequence[str] = (),
    tables: Sequence[Table] = (),
    images: Mapping[str, str | os.PathLike[str]] | None = None,
    preformatted: str = "",
) -> Path:
    """Write one self-contained HTML file.

    Parameters
    ----------
    path
        File to write (its folder must exist).
    title
        Heading and page title.
    paragraphs
        Text paragraphs, in order (escaped).
    tables
        ``(caption, headings, rows)`` each; cells formatted (None ``-``, bools yes/NO).
    images
        Caption -> PNG file, embedded as base64 (missing files are listed as missing).
    preformatted
        A block of fixed-width text (e.g. a printed table).

    Returns
    -------
    pathlib.Path
        The absolute path written.
    """
    parts = [
        f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
        f"<style>{_STYLE}</style></head><body><h1>{html.escape(title)}</h1>"
    ]
    parts += [f"<p>{html.escape(p)}</p>" for p in paragraphs]
    if preformatted:
        parts.append(f"<pre>{html.escape(preformatted)}</pre>")
    for caption, headings, rows in tables:
        parts.append(f"<h2>{html.escape(caption)}</h2><table><tr>")
        parts += [f"<th>{html.escape(h)}</th>" for h in headings]
        parts.append("</tr>")
        for row in rows:
            parts.append("<tr>" + "".join(f"<td>{_cell(v)}</td>" for v in row) + "</tr>")
        parts.append("</table>")
    for caption, image in (images or {}).items():
        parts.append(f"<h2>{html.escape(caption)}</h2>")
        parts.append(
            _image(Path(image))
            if Path(image).is_file()
            else f"<p class='bad'>missing: {html.escape(str(image))}</p>"
        )
    parts.append("</body></html>")
    path = Path(path).resolve()
    path.write_text("\n".join(parts), encoding="utf-8")
    return path


def constraint_rows(checks: Sequence[Mapping[str, Any]]) -> list[list[Any]]:
    """Rows ``constraint, value, lower, upper, margin, satisfied`` of a co-design's checks.

    The margin is the distance to the nearer limit, positive when the constraint holds
    (``value - lower`` or ``upper - value``).
    """
    rows = []
    for c in checks:
        value, lower, upper = c.get("value"), c.get("lower"), c.get("upper")
        margin = None
        if isinstance(value, int | float) and not isinstance(value, bool):
            gaps = [value - lower] if lower is not None else []
            gaps += [upper - value] if upper is not None else []
            margin = min(gaps) if gaps else None
        rows.append([c["constraint"], value, lower, upper, margin, c["satisfied"]])
    return rows


def codesign_report(
    path: str | os.PathLike[str],
    title: str,
    design: Any,
    views: Sequence[Any],
    images: Mapping[str, str | os.PathLike[str]],
    *,
    verification: Mapping[str, Any] | None = None,
    pushed: bool | None = None,
    message: str = "",
) -> Path:
    """The report of one co-design (module docstring).

    Parameters
    ----------
    path
        HTML file to write.
    title
        Its title (the run's name).
    design : sftb_optimizer.design.codesign.CodesignResult
        The co-design.
    views
        :class:`sftb_optimizer.views.loop_views.LoopView` of the given, start and final designs.
    images
        Caption -> PNG (the loop views, convergence, sensitivities).
    verification
        ``{"predicted", "live", "mcap"}`` of the live trial (None: none ran).
    pushed
        Whether the final gains were pushed (None: not asked).
    message
        The run's outcome in words.

    Returns
    -------
    pathlib.Path
        The absolute path written.
    """
    from sftb_optimizer.views.loop_views import views_table

    cfg = design.config
    objective = cfg.objective.upper()
    indices = {"given": design.objective_initial, "final": design.objective_final}
    if views and len(views) == 3:
        indices[views[1].design.label] = design.start.get("objective")
    comparison = [
        [r["design"], indices.get(r["design"]), r["kp"], r["ki"], r["stable"],
         r["gain_margin_db"], r["phase_margin_deg"], r["gain_crossover_hz"],
         r["peak_sensitivity"], r["rise_time_s"], r["settling_time_s"], r["overshoot_pct"]]
        for r in views_table(views)
    ]  # fmt: skip
    variables = [[k, design.initial["parameters"][k], design.final["parameters"][k]]
                 for k in cfg.variables]  # fmt: skip
    tables: list[Table] = [
        (
            "Designs compared",
            [
                "design",
                f"{objective}",
                "kp [V/Pa]",
                "ki [V/(Pa*s)]",
                "stable",
                "GM [dB]",
                "PM [deg]",
                "crossover [Hz]",
                "Ms",
                "rise [s]",
                "settling [s]",
                "overshoot [%]",
            ],
            comparison,
        ),
        ("Design variables", ["variable", "given", "final"], variables),
        (
            "Constraints of the final design (independent check)",
            ["constraint", "value", "lower", "upper", "margin", "satisfied"],
            constraint_rows(design.checks),
        ),
    ]
    if verification is not None:
        tables.append(
            (
                "Verification through the live loop",
                ["predicted", "live", "live / predicted - 1", "recording"],
                [
                    [
                        verification.get("predicted"),
                        verification.get("live"),
                        _relative(verification.get("live"), verification.get("predicted")),
                        verification.get("mcap"),
                    ]
                ],
            )
        )
    loop = (
        f"deployed loop (Ts = {cfg.period_s:g} s, {cfg.loop_model.delay} sample(s) of delay)"
        if cfg.loop == "deployed"
        else "continuous loop (the thesis's PI)"
    )
    improvement = "-" if design.improvement is None else f"{100 * design.improvement:.1f} %"
    paragraphs = [
        f"Co-design {cfg.mode} on the {loop}: {design.status} ({design.message}).",
        f"{objective}: {_cell(design.objective_initial)} given -> "
        f"{_cell(design.objective_final)} final (improvement {improvement}); ceilings "
        f"{cfg.ceilings} on band {cfg.band}; margin floor GM >= {cfg.min_gm_db:g} dB, "
        f"PM >= {cfg.min_pm_deg:g} deg; {design.evaluations} simulations in "
        f"{design.wall_s:.1f} s.",
        "Constraints satisfied: "
        + ("yes" if design.constraints_satisfied else "NO")
        + f"; binding: {', '.join(design.binding) or '-'}.",
    ]
    if pushed is not None:
        paragraphs.append(
            "Pushed to the controller: "
            + (f"yes, kp={design.kp:g} ki={design.ki:g}" if pushed else "no")
        )
    if message:
        paragraphs.append(f"Run: {message}")
    return html_report(path, title, paragraphs, tables, images)


def demo_report(
    path: str | os.PathLike[str],
    table: Sequence[str],
    images: Mapping[str, str | os.PathLike[str]],
    paragraphs: Sequence[str] = (),
) -> Path:
    """The demo's report: its printed table and the runs' figures, in one file.

    Parameters
    ----------
    path
        HTML file to write.
    table
        The demo's table, one printed line each.
    images
        Caption -> PNG.
    paragraphs
        Text before the table.

    Returns
    -------
    pathlib.Path
        The absolute path written.
    """
    return html_report(path, "SFTB demo", paragraphs, images=images, preformatted="\n".join(table))


def write_run_views_and_report(
    out_dir: str | os.PathLike[str],
    run_id: str,
    design: Any,
    result: Any,
    figures: Mapping[str, str | os.PathLike[str]] = (),
) -> Path:
    """The loop views and the report of one ``~/optimize`` run, next to its MCAP.

    Parameters
    ----------
    out_dir
        The optimizer's output folder.
    run_id
        Name of the run (prefix of its files).
    design : sftb_optimizer.design.codesign.CodesignResult
        The co-design.
    result : sftb_msgs.msg.OptimizeResult-like
        Has ``mcap_path`` (the verification trial, empty if none), ``final_iae`` and
        ``live_iae``, ``pushed`` and ``message``.
    figures
        More captions -> PNG files to embed (convergence, sensitivities).

    Returns
    -------
    pathlib.Path
        The report, ``<out_dir>/<run_id>-report.html``.
    """
    from sftb_optimizer.views.loop_views import codesign_designs, write_loop_views

    cfg = design.config
    paths, views = write_loop_views(
        out_dir, codesign_designs(design), cfg.loop_model, prefix=f"{run_id}-"
    )
    images = {f"{name} (given, start, final)": p for name, p in paths.items()}
    verification = None
    if result.mcap_path:
        verification = {"predicted": float(result.final_iae), "live": float(result.live_iae),
                        "mcap": result.mcap_path}  # fmt: skip
    return codesign_report(
        Path(out_dir) / f"{run_id}-report.html", f"Co-design run {run_id}", design, views,
        {**images, **dict(figures)}, verification=verification, pushed=bool(result.pushed),
        message=result.message,
    )  # fmt: skip
