"""``report.md`` and ``report.html`` from ``stats.json`` and the drawn figures.

Every number in the report is read from ``stats.json`` (written by ``preshape analyze``); the
only other numbers are the paper's reported savings, shown in their own "paper reported" column
from :mod:`analysis.paper_reported`. Statistics are written in APA style
(``t(4) = -4.46, p = .011, d_z = -2.19``).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from decimal import ROUND_HALF_UP, Decimal
from pathlib import Path
from typing import Any

from preshape.analysis.document import (
    Banner,
    Block,
    Figure,
    Heading,
    Paragraph,
    Table,
    to_html,
    to_markdown,
)
from preshape.analysis.errors import AnalysisError
from preshape.analysis.figures import FigureInfo, read_manifest
from preshape.analysis.paper_reported import (
    PAPER_REPORTED_OVERALL_SAVING_PCT,
    PAPER_REPORTED_SAVING_PCT,
    PAPER_SOURCE,
)
from preshape.io import atomic_write_text, contained

__all__ = ["build_blocks", "fmt_num", "fmt_p", "fmt_pct", "fmt_t", "write_report"]

NA = "n/a"


def fmt_num(x: float | None, digits: int = 2) -> str:
    """A number with ``digits`` decimals, or n/a."""
    return NA if x is None else f"{x:.{digits}f}"


def fmt_p(p: float | None) -> str:
    """APA p value: ``p = .011``, ``p < .001``; no leading zero."""
    if p is None:
        return "p = n/a"
    if p < 0.001:
        return "p < .001"
    # Round half up (0.0625 -> .063), as a reader rounding by hand would.
    text = str(Decimal(repr(p)).quantize(Decimal("0.001"), rounding=ROUND_HALF_UP))
    return "p = " + (text[1:] if text.startswith("0") else text)


def fmt_t(t: float | None, df: int | None) -> str:
    """APA t statistic: ``t(4) = -4.46``."""
    return f"t({df if df is not None else NA}) = {fmt_num(t)}"


def fmt_pct(x: float | None, digits: int = 1) -> str:
    """A fraction as a percentage."""
    return NA if x is None else f"{100 * x:.{digits}f} %"


def _ci_pct(lo: float | None, hi: float | None) -> str:
    return NA if lo is None or hi is None else f"[{100 * lo:.1f}, {100 * hi:.1f}]"


def _provenance(stats: dict[str, Any]) -> list[Block]:
    prov = stats["provenance"]
    git = prov["git"]
    rev = git.get("revision") or "unknown (not a git checkout)"
    if git.get("dirty"):
        rev += " (with uncommitted changes)"
    rows = [
        ["study", str(stats["study"]["name"])],
        ["code revision (git)", rev],
        ["replay configuration sha256", str(prov.get("config_sha256") or NA)],
        ["model sha256", str(prov.get("model_sha256") or NA)],
        ["replay mode", ", ".join(stats["study"]["replay_mode"]) or NA],
        ["study seed(s)", ", ".join(str(s) for s in prov["seeds"]) or "none (recorded logs)"],
        ["tables", str(stats["study"]["tables"])],
        ["replay run", str(stats["study"]["replay"])],
    ]
    rows += [[f"sha256 of {k}", str(v or NA)] for k, v in prov["inputs_sha256"].items()]
    rows += [[f"version of {k}", str(v or NA)] for k, v in prov["packages"].items()]
    blocks: list[Block] = [Heading(2, "Study and provenance"), Table(["item", "value"], rows)]
    s = stats["study"]
    per_phase = ", ".join(f"{n} {p}" for p, n in s["trials_per_phase"].items())
    blocks.append(
        Paragraph(
            f"{s['n_subjects']} subjects ({', '.join(s['subjects'])}); grasp configurations "
            f"{', '.join(s['configurations'])}; tasks {', '.join(s['tasks'])}; trials: "
            f"{per_phase}; control rate {fmt_num(s['rate_hz'], 1)} Hz."
        )
    )
    tr = stats.get("training")
    if tr:
        text = (
            f"The model was trained on {tr['n_trials']} training trials of subjects "
            f"{', '.join(tr['subjects'])} (transition matrix: {tr['transmat']}, ridge "
            f"{tr['ridge']:g})"
        )
        if tr.get("holdout_subject"):
            text += (
                f"; subject {tr['holdout_subject']} was held out, so its detection results are "
                "out of sample"
            )
        rec = tr.get("recorded")
        if rec is None:
            text += ". The logs came without a recorded model to compare with."
        elif not rec.get("comparable"):
            text += f". The recorded model cannot be compared: {rec.get('reason')}."
        else:
            verdict = "agrees with" if rec["agree"] else "differs from"
            text += (
                f". The trained model {verdict} the model the logs were recorded with: largest "
                f"absolute parameter difference {rec['max_abs_diff_all']:.3g} (tolerance "
                f"{rec['tolerance']:g})."
            )
        blocks.append(Paragraph(text))
    return blocks


def _side_by_side(stats: dict[str, Any]) -> list[Block]:
    prim = stats["completion"]["primary"]
    sv = prim["savings"]
    mm = prim["mixed_model"]
    rows = []
    for task in stats["study"]["tasks"]:
        paper = PAPER_REPORTED_SAVING_PCT.get(task)
        t = sv["per_task"][task]
        m = (mm.get("tasks") or {}).get(task) or {}
        rows.append(
            [
                task,
                f"{paper:.0f} %" if paper is not None else "-",
                fmt_pct(t["mean"]),
                _ci_pct(t["ci_low"], t["ci_high"]),
                fmt_pct(m.get("saving")),
                _ci_pct(m.get("saving_ci_low"), m.get("saving_ci_high")),
                str(t["n_subjects"]),
            ]
        )
    o = sv["overall"]
    mo = mm.get("overall") or {}
    rows.append(
        [
            "overall (unweighted mean of tasks)",
            f"{PAPER_REPORTED_OVERALL_SAVING_PCT:.0f} %",
            fmt_pct(o["mean"]),
            _ci_pct(o["ci_low"], o["ci_high"]),
            fmt_pct(mo.get("saving")),
            _ci_pct(mo.get("saving_ci_low"), mo.get("saving_ci_high")),
            str(o["n_subjects_all_tasks"]),
        ]
    )
    header = [
        "task",
        "paper reported",
        "this run: mean saving over subjects",
        "95 % CI",
        "this run: mixed model 1 - exp(beta)",
        "95 % CI",
        "subjects",
    ]
    return [
        Heading(2, "Time savings: the paper's reported numbers and this run's"),
        Paragraph(
            "Saving per subject and task = (mean unassisted - mean assisted) / mean unassisted; "
            "the task figure is the mean over subjects, the overall figure the unweighted mean "
            "of the task figures. The mixed-model column is the model-based saving "
            "1 - exp(beta) of the primary analysis below."
        ),
        Table(
            header,
            rows,
            note="The 'paper reported' column is copied from the paper for comparison only "
            f"({PAPER_SOURCE}); it is not computed here. Every other number is this run's.",
        ),
    ]


def _apa_paired(r: dict[str, Any], holm: bool = True) -> str:
    text = f"{fmt_t(r.get('t'), r.get('df'))}, {fmt_p(r.get('p'))}"
    if holm:
        text += f" (Holm-adjusted {fmt_p(r.get('p_holm'))})"
    text += f", d_z = {fmt_num(r.get('d_z'))}"
    return text


def _statistics(stats: dict[str, Any], key: str, title: str, intro: str) -> list[Block]:
    block = stats["completion"][key]
    mm = block["mixed_model"]
    blocks: list[Block] = [Heading(2, title), Paragraph(intro)]
    if key != "primary" and stats["completion"]["primary"]["n_incomplete"] == 0:
        blocks.append(
            Paragraph("Every comparison trial completed: this analysis equals the primary one.")
        )
        return blocks
    if mm.get("error"):
        blocks.append(Paragraph(f"The mixed model could not be fitted: {mm['error']}."))
    else:
        re_text = (
            "a random intercept and a random mode slope per subject"
            if mm["random_effects"] == "intercept+mode slope"
            else "a random intercept per subject only"
        )
        fallback = (
            f" The random-slope model was rejected ({mm['fallback_reason']}) and the model fell "
            "back to a random intercept. Its per-task tests then rest on the trial-level residual, "
            "not on how the assistance effect varies between subjects: read the paired t tests on "
            "subject means below as the more conservative per-task tests."
            if mm.get("fallback_reason")
            else ""
        )
        if mm.get("fallback_warning"):
            fallback += (
                f" The random-intercept fit is itself {mm['fallback_warning']} (the subject "
                "variance is estimated as about zero); its estimates are used as they are."
            )
        blocks.append(
            Paragraph(
                f"Primary analysis: linear mixed model on log completion time with mode x task "
                f"fixed effects and {re_text} (statsmodels MixedLM, REML), "
                f"{mm['n_trials']} trials of {mm['n_subjects']} subjects. Wald statistics are "
                f"referred to t with n_subjects - 1 = {mm['df']} df.{fallback}"
            )
        )
        rows = []
        for task in stats["study"]["tasks"]:
            r = (mm.get("tasks") or {}).get(task)
            if r:
                rows.append(
                    [task, f"{fmt_t(r['t'], r['df'])}, {fmt_p(r['p'])}", fmt_num(r["beta"], 3),
                     fmt_pct(r["saving"]), _ci_pct(r["saving_ci_low"], r["saving_ci_high"])]
                )  # fmt: skip
        o = mm.get("overall")
        if o:
            rows.append(
                ["overall (mean of task effects)", f"{fmt_t(o['t'], o['df'])}, {fmt_p(o['p'])}",
                 fmt_num(o["beta"], 3), fmt_pct(o["saving"]),
                 _ci_pct(o["saving_ci_low"], o["saving_ci_high"])]
            )  # fmt: skip
        blocks.append(Table(["task", "Wald t", "beta (log ratio)", "saving", "95 % CI"], rows))
        inter = mm.get("interaction")
        if inter:
            blocks.append(
                Paragraph(
                    f"Does the effect of assistance differ between tasks? F({inter['df1']}, "
                    f"{inter['df2']}) = {fmt_num(inter['F'])}, {fmt_p(inter['p'])}."
                )
            )
    rows = []
    for task in stats["study"]["tasks"]:
        r = block["paired_t"][task]
        w = (
            f"W = {fmt_num(r['wilcoxon_statistic'], 1)}, {fmt_p(r['wilcoxon_p'])} "
            f"({r['wilcoxon_method']})"
            if r.get("wilcoxon_p") is not None
            else NA
        )
        rows.append(
            [task, str(r["n"]), _apa_paired(r), fmt_pct(r.get("saving")),
             _ci_pct(r.get("saving_ci_low"), r.get("saving_ci_high")), w,
             str(r["n_needed_80"]) if r.get("n_needed_80") is not None else NA]
        )  # fmt: skip
    any_task: dict[str, Any] = next(iter(block["paired_t"].values()), {})
    floor = any_task.get("wilcoxon_p_floor")
    mdz = any_task.get("min_detectable_dz")
    n = any_task.get("n")
    blocks.append(
        Table(
            [
                "task",
                "n",
                "paired t on subject mean log times",
                "saving",
                "95 % CI",
                "exact Wilcoxon",
                "n for 80 % power",
            ],
            rows,
            note=(
                f"Holm's correction across the {len(rows)} tasks. With n = {n} pairs the exact "
                f"two-sided Wilcoxon p can never be below {fmt_num(floor, 4)}, so it cannot "
                "reach .05 whatever the data. Sensitivity power: with n = "
                f"{n}, a two-sided paired t test at alpha = .05 detects |d_z| >= "
                f"{fmt_num(mdz)} with 80 % power. The last column is the number of subjects a "
                "follow-up study would need to detect the observed d_z with 80 % power."
            ),
        )
    )
    return blocks


def _detection(stats: dict[str, Any]) -> list[Block]:
    d = stats["detection"]
    rows = []
    for subject, per in d["per_subject"].items():
        for conf, s in per.items():
            f, st = s["first"], s["stable"]
            mean = (
                f"{fmt_num(f['mean_frames'], 1)} ± {fmt_num(f['se_frames'], 1)}"
                if f["mean_frames"] is not None
                else NA
            )
            iqr = (
                f"{fmt_num(f['median_frames'], 1)} [{fmt_num(f['q1_frames'], 1)}, "
                f"{fmt_num(f['q3_frames'], 1)}]"
            )
            rows.append(
                [subject, conf, str(f["n_trials"]), mean, iqr, str(f["n_censored"]),
                 fmt_num(st["median_frames"], 1), str(st["n_censored"]),
                 fmt_num(s["false_switches_per_trial"], 2)]
            )  # fmt: skip
    blocks: list[Block] = [
        Heading(2, "Frames to detection (Fig. 6)"),
        Paragraph(
            "Definition: "
            + d["definition"]
            + ". "
            + (
                f"The windowed intention is undecided until the window of W = "
                f"{d['window_frames']} frames is full, so no trial is detected in fewer than "
                f"{d['window_frames']} frames. "
                if d.get("window_frames") is not None
                else ""
            )
            + "Mean ± standard error over the detected trials "
            "(the paper's figure); median [quartiles] with never-detected trials ranked last "
            "(n/a where a quartile falls among them)."
        ),
        Table(
            [
                "subject",
                "configuration",
                "trials",
                "first: mean ± SE",
                "first: median [IQR]",
                "never",
                "stable: median",
                "stable never",
                "false switches / trial",
            ],
            rows,
        ),
    ]
    for pair, r in d["comparison"].items():
        a, _, b = pair.partition("_vs_")
        blocks.append(
            Paragraph(
                f"{a} vs {b} across subjects (subject mean frames to first detection, "
                f"{fmt_num(r.get('mean_a_frames'), 1)} vs {fmt_num(r.get('mean_b_frames'), 1)}): "
                f"{_apa_paired(r)}; exact Wilcoxon {fmt_p(r.get('wilcoxon_p'))} (floor "
                f"{fmt_num(r.get('wilcoxon_p_floor'), 4)})."
            )
        )
    ch = d["change_trials"]
    blocks.append(
        Paragraph(
            f"Test trials: {d['n_trials']}, never detected: {d['n_censored']}, never stably "
            f"detected: {d['n_stable_censored']}; false switches per test trial: "
            f"{fmt_num(d['false_switches_per_trial'])}. Change trials: {ch['n_trials']} "
            f"(detection of the new target counted from the change), never detected: "
            f"{ch['n_censored']}; false switches per change trial: "
            f"{fmt_num(ch['false_switches_per_trial'])}."
        )
    )
    return blocks


def _recognition(stats: dict[str, Any]) -> list[Block]:
    curves = stats["recognition"]["curves"]
    times = sorted({t for c in curves.values() for g in c.values() for t in g["at_s"]}, key=float)
    rows = []
    for curve, groups in curves.items():
        for group, g in groups.items():
            cells = []
            for t in times:
                v = g["at_s"].get(t)
                cells.append(
                    NA if v is None else f"{fmt_pct(v['fraction_right'], 0)} (n = {v['n_at_risk']})"
                )
            rows.append([curve.replace("_", " "), group, str(g["n_trials"]), *cells])
    return [
        Heading(2, "Recognition over time"),
        Paragraph(
            "Among the trials still running at each time, the fraction whose decided intention "
            "equals the true target (n = trials still running)."
        ),
        Table(["measured", "group", "trials", *[f"at {t} s" for t in times]], rows),
    ]


def _exclusions(stats: dict[str, Any]) -> list[Block]:
    blocks: list[Block] = [
        Heading(2, "Failed, excluded and flagged trials"),
        Paragraph("Rule for incomplete trials: " + stats["completion"]["rule"] + "."),
    ]
    ex = stats["excluded_trials"]
    if ex:
        blocks.append(
            Table(
                ["trial", "phase", "excluded from", "reason"],
                [[r["trial_id"], r["phase"], r["excluded_from"], r["reason"]] for r in ex],
            )
        )
    else:
        blocks.append(Paragraph("No trial was excluded."))
    if stats["flagged_trials"]:
        blocks.append(
            Table(
                ["trial", "phase", "ingest quality flags (kept)"],
                [[r["trial_id"], r["phase"], r["flags"]] for r in stats["flagged_trials"]],
            )
        )
    if stats["failed_files"]:
        blocks.append(
            Table(
                ["log file", "ingest status", "error"],
                [[r["file"], r["status"], r["error"] or ""] for r in stats["failed_files"]],
            )
        )
    return blocks


def build_blocks(stats: dict[str, Any], figures: Sequence[FigureInfo]) -> list[Block]:
    """The report as document blocks, every number taken from ``stats``."""
    s = stats["study"]
    blocks: list[Block] = [Heading(1, f"preshape report: study {s['name']}")]
    if s["synthetic"]:
        blocks.append(
            Banner(
                "The subjects of this study are simulated: the logs were generated by the "
                "synthetic operator model of preshape (datasets/), not recorded from people. "
                "The numbers test the pipeline; they are not evidence about human users."
            )
        )
    blocks += _provenance(stats)
    blocks += _side_by_side(stats)
    blocks += _statistics(
        stats,
        "primary",
        "Statistics (primary analysis)",
        "All comparison trials, incomplete trials kept at their time-out duration.",
    )
    blocks += _statistics(
        stats,
        "excluding_incomplete",
        "Sensitivity analysis: incomplete trials excluded",
        f"The same analyses without the {stats['completion']['primary']['n_incomplete']} "
        "comparison trials that did not complete.",
    )
    blocks += _detection(stats)
    blocks += _recognition(stats)
    blocks.append(Heading(2, "Figures"))
    for f in figures:
        png = next((n for n in f.files if n.endswith(".png")), None)
        if png is not None:
            pdf = next((n for n in f.files if n.endswith(".pdf")), None)
            extra = f" (PDF: figures/{pdf})" if pdf else ""
            blocks.append(Figure(f"figures/{png}", f.title, f.caption + extra))
    blocks += _exclusions(stats)
    return blocks


def write_report(out_dir: str | Path) -> tuple[Path, Path]:
    """Write ``report.md`` and ``report.html`` in ``out_dir`` from its stats.json and figures.

    Raises:
        AnalysisError: ``stats.json`` or the figures are missing.
    """
    out_dir = Path(out_dir)
    stats_path = out_dir / "stats.json"
    if not stats_path.is_file():
        raise AnalysisError(f"{stats_path}: not found (run `preshape analyze` first)")
    stats = json.loads(stats_path.read_text(encoding="utf-8"))
    blocks = build_blocks(stats, read_manifest(out_dir))
    md, page = contained(out_dir, "report.md"), contained(out_dir, "report.html")
    atomic_write_text(md, to_markdown(blocks))
    atomic_write_text(page, to_html(blocks, f"preshape report: {stats['study']['name']}", out_dir))
    return md, page
