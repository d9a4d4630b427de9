"""The study report's view of the sensitivity analysis: each saving beside its prior-predictive
interval.

``preshape sensitivity`` (``sweeps/sensitivity*.py``) writes ``reports/sensitivity/<name>/
summary.json``: for each output of the synthetic study (the saving per task and overall, paired
and unpaired, detection medians) the distribution it takes over the priors of the operator
model. A study report in ``reports/<study>/`` finds the summary of an analysis of its own
study among its siblings (the one named ``default`` first) and shows, beside each of its
savings, the 90 % prior-predictive interval (5th to 95th percentile) of the same estimand and
where the paper's reported value falls in it; the percentile is read from the summary, computed
there (this module reads no paper numbers itself).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from preshape.analysis.document import Block, Code, Heading, Link, Paragraph, Table
from preshape.analysis.labels import task_label

__all__ = ["SensitivityView", "design_blocks", "find_sensitivity", "sensitivity_blocks"]


@dataclass(frozen=True)
class SensitivityView:
    """What the study report shows of one sensitivity analysis.

    Attributes:
        name: the analysis' name (its folder under ``reports/sensitivity``).
        link: its ``report.html`` relative to the study report's folder.
        method: ``morris`` or ``sobol``.
        n_samples: samples the intervals come from.
        outputs: output name (``saving_<task>``, ``saving_overall``, ``saving_paired_*``) →
            its summary (``quantiles``, ``paper``, ``paper_percentile``).
        most_influential: output → its three most influential parameters.
    """

    name: str
    link: str
    method: str
    n_samples: int
    outputs: Mapping[str, Mapping[str, Any]]
    most_influential: Mapping[str, Sequence[str]]

    def interval(self, output: str) -> tuple[float, float] | None:
        """The 90 % prior-predictive interval (5th, 95th percentile) of an output, or None."""
        o = self.outputs.get(output)
        if not o:
            return None
        q = o.get("quantiles") or {}
        lo, hi = q.get("5"), q.get("95")
        if not isinstance(lo, int | float) or not isinstance(hi, int | float):
            return None
        return float(lo), float(hi)


def find_sensitivity(report_dir: str | Path, study: str) -> SensitivityView | None:
    """The sensitivity analysis of ``study`` next to the report folder ``report_dir``.

    Looks in ``<report_dir>/../sensitivity/*/summary.json`` for a summary whose study is
    ``study`` (``default`` first, then by name). Unreadable or foreign summaries are skipped.
    """
    root = Path(report_dir).resolve().parent / "sensitivity"
    if not root.is_dir():
        return None
    candidates = sorted(root.glob("*/summary.json"), key=lambda p: (p.parent.name != "default", p))
    for path in candidates:
        try:
            doc = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            continue
        spec = doc.get("sensitivity") if isinstance(doc, dict) else None
        if not isinstance(spec, dict) or Path(str(spec.get("study", ""))).stem != study:
            continue
        outputs = doc.get("outputs")
        if not isinstance(outputs, dict):
            continue
        html = path.parent / "report.html"
        rel = Path("..") / "sensitivity" / path.parent.name / html.name
        return SensitivityView(
            name=path.parent.name,
            link=rel.as_posix(),
            method=str(spec.get("method", "")),
            n_samples=int(doc.get("n_samples", 0)),
            outputs=outputs,
            most_influential=doc.get("most_influential") or {},
        )
    return None


def _pct(x: float | None) -> str:
    return "-" if x is None or not math.isfinite(x) else f"{100 * x:.1f} %"


def _interval(view: SensitivityView, output: str) -> str:
    iv = view.interval(output)
    return "-" if iv is None else f"[{100 * iv[0]:.1f}, {100 * iv[1]:.1f}] %"


def _percentile(view: SensitivityView, output: str) -> str:
    p = (view.outputs.get(output) or {}).get("paper_percentile")
    return "-" if not isinstance(p, int | float) else f"{p:.0f}"


def _num(x: object) -> str:
    return "-" if not isinstance(x, int | float) else f"{x:.1f}"


def _in_words(view: SensitivityView, own: float | None) -> str:
    """The overall saving's interval, this run's place in it and the paper's, in words."""
    o = view.outputs.get("saving_overall") or {}
    iv = view.interval("saving_overall")
    if iv is None:
        return ""
    text = (
        f"Over the priors the overall saving (the paper's estimand) lies in "
        f"[{100 * iv[0]:.1f}, {100 * iv[1]:.1f}] % in 90 % of the {view.n_samples} samples"
    )
    if own is not None and math.isfinite(own):
        inside = iv[0] <= own <= iv[1]
        text += f"; this run's {_pct(own)} is {'inside' if inside else 'outside'} it"
    p, paper = o.get("paper_percentile"), o.get("paper")
    if isinstance(p, int | float) and isinstance(paper, int | float):
        if p >= 100:
            where = f"above every one of the {view.n_samples} samples"
        elif p <= 0:
            where = f"below every one of the {view.n_samples} samples"
        else:
            where = f"at the {p:.0f}th percentile of the samples"
        text += f"; the paper's {_pct(paper)} is {where}"
    return text + ". "


def design_blocks(stats: Mapping[str, Any]) -> list[Block]:
    """The start poses as run (per phase, mode and kind): error to the target and to the
    nearest other configuration; with target-independent, paired starts the two modes match."""
    rows = []
    for r in (stats.get("design") or {}).get("start_errors") or []:
        t, o = r["start_error_deg"], r["start_error_other_deg"]
        rows.append(
            [
                str(r["phase"]), str(r["mode"]), str(r["start_kind"]), str(r["n"]),
                f"{_num(t['mean'])} ({_num(t['q05'])}-{_num(t['q95'])})",
                f"{_num(o['mean'])} ({_num(o['q05'])}-{_num(o['q95'])})",
            ]
        )  # fmt: skip
    if not rows:
        return []
    return [
        Paragraph(
            "Start poses as run: drawn about a neutral orientation between the configurations, "
            "independent of the trial's target; near and far bound the error to the target and "
            "to the other configuration; the two runs of a comparison pair share their start."
        ),
        Table(
            [
                "phase",
                "mode",
                "start",
                "trials",
                "error to target, deg: mean (5-95 %)",
                "error to the other configuration",
            ],
            rows,
        ),
    ]


def sensitivity_blocks(stats: Mapping[str, Any], out_dir: str | Path) -> list[Block]:
    """The report section: each saving of ``stats`` beside its prior-predictive interval.

    A study without a sensitivity analysis next to it gets one paragraph saying how to run one.
    """
    study = stats["study"]
    if not study.get("synthetic"):
        return []
    view = find_sensitivity(out_dir, str(study["name"]))
    head: list[Block] = [
        Heading(2, "The synthetic design, and how much of each saving is the operator model "
                "(global sensitivity analysis)", "prior-predictive"),
        *design_blocks(stats),
    ]  # fmt: skip
    if view is None:
        return [
            *head,
            Paragraph(
                [
                    "No global sensitivity analysis of this study was found next to this "
                    "report: run ",
                    Code("make sensitivity"),
                    " (reports/sensitivity/<name>/), then ",
                    Code("make report"),
                    " (which is redone when a sensitivity summary appears or changes), to see "
                    "the interval each saving takes over the priors of the operator model.",
                ]
            ),
        ]
    comp = stats["completion"]
    unpaired = comp["primary"]["savings"]
    paired = comp.get("paired") or {}
    rows = []
    for task in [*study["tasks"], "overall"]:
        own = unpaired["overall"] if task == "overall" else unpaired["per_task"].get(task, {})
        pair = (
            paired.get("overall", {})
            if task == "overall"
            else (paired.get("per_task") or {}).get(task, {})
        )
        rows.append(
            [
                "overall" if task == "overall" else task_label(task),
                _pct(own.get("mean")),
                _interval(view, f"saving_{task}"),
                _percentile(view, f"saving_{task}"),
                _pct(pair.get("mean")),
                _interval(view, f"saving_paired_{task}"),
            ]
        )
    top = ", ".join(view.most_influential.get("saving_paired_overall", [])) or "-"
    words = _in_words(view, unpaired["overall"].get("mean"))
    return [
        *head,
        Paragraph(
            [
                "Beside each saving of this run, the interval the same estimand takes over the "
                f"priors of the operator model ({view.method}, {view.n_samples} samples, each a "
                "replicate of the comparison phase with as many subjects and pairs; 5th to 95th "
                "percentile), and where the paper's reported value falls among the samples. "
                f"Most influential on the paired overall saving: {top}. {words}",
                Link("The sensitivity report", view.link),
                ".",
            ]
        ),
        Table(
            [
                "task",
                "this run: saving",
                "90 % prior-predictive",
                "paper's percentile",
                "this run: paired saving",
                "90 % prior-predictive (paired)",
            ],
            rows,
        ),
    ]
