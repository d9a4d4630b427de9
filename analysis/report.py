"""``report.md`` and ``report.html`` from ``stats.json``, the analysis tables and the figures.

The report leads with its answer (the summary: savings beside the paper's, detection, how many
trials completed, whether the subjects are simulated), then the statistics, the figures, a
per-trial table that can be sorted and filtered in the page, and ends with the provenance.

Every statistic is read from ``stats.json`` (written by ``preshape analyze``); the per-trial
table is read from the analysis tables (``tables/*.csv``) and the ingest ``trials.parquet``.
The only other numbers are the paper's reported savings, shown in their own "paper reported"
column from :mod:`analysis.paper_reported`. Statistics are written in APA style
(``t(4) = -4.46, p = .011, d_z = -2.19``). Task ids are shown as "plate → knob".
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from decimal import ROUND_HALF_UP, Decimal
from pathlib import Path
from typing import Any

import pandas as pd

from preshape.analysis.csv_tables import read_csv
from preshape.analysis.document import (
    Banner,
    Block,
    Cell,
    Contents,
    Figure,
    Heading,
    Link,
    Paragraph,
    Table,
    to_html,
    to_markdown,
)
from preshape.analysis.errors import AnalysisError
from preshape.analysis.influence import ESTIMANDS, influence_move, influence_sentence
from preshape.analysis.labels import task_label
from preshape.analysis.manifest import FigureInfo, read_manifest, trial_figure_name
from preshape.analysis.paper_reported import (
    PAPER_REPORTED_OVERALL_SAVING_PCT,
    PAPER_REPORTED_SAVING_PCT,
    PAPER_SOURCE,
)
from preshape.analysis.sensitivity_summary import sensitivity_blocks
from preshape.io import OutputPathError, atomic_write_text, contained, safe_name

__all__ = [
    "build_blocks",
    "fmt_num",
    "fmt_p",
    "fmt_pct",
    "fmt_t",
    "task_label",
    "trial_rows",
    "write_report",
    "write_trial_pages",
]

NA = "n/a"
TRIALS_TABLE_ID = "trial-table"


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


def _significant(p: float | None) -> bool | None:
    return None if p is None else p < 0.05


# ---- the summary (first screen) ---------------------------------------------------------------


def _saving_ci(r: Mapping[str, Any]) -> str:
    """A model saving with its 95 % CI: "33.4 % [-7.3, 58.6]"."""
    return f"{fmt_pct(r.get('saving'))} {_ci_pct(r.get('saving_ci_low'), r.get('saving_ci_high'))}"


def _time_change(r: Mapping[str, Any]) -> str:
    """The mixed model's change of completion time, exp(β) − 1, with its 95 % CI, in %."""
    if r.get("saving") is None:
        return NA
    lo, hi = r.get("saving_ci_high"), r.get("saving_ci_low")  # time change = −saving
    ci = NA if lo is None or hi is None else f"[{-100 * lo:+.1f}, {-100 * hi:+.1f}]"
    return f"{-100 * float(r['saving']):+.1f} % {ci}"


def _trial_href(out_dir: Path | None, trial_id: str) -> str | None:
    """The link to a trial's page (else its figure) under ``figures/trials/``, when written."""
    if out_dir is None:
        return None
    stem = trial_figure_name(trial_id)[: -len(".png")]
    for suffix in (".html", ".png"):
        if contained(out_dir, "figures", "trials", stem + suffix).is_file():
            return f"figures/trials/{stem}{suffix}"
    return None


def _trial_cell(out_dir: Path | None, trial_id: str) -> Cell:
    href = _trial_href(out_dir, trial_id)
    return Link(trial_id, href) if href else trial_id


def _open_first(stats: Mapping[str, Any], out_dir: Path | None) -> list[Cell]:
    """The trials a reader opens first (analyze's ``highlighted_trials``), linked, with why."""
    items = stats.get("highlighted_trials") or []
    if not items:
        return []
    cells: list[Cell] = ["Open first: "]
    for k, h in enumerate(items):
        if k:
            cells.append("; ")
        cells += [_trial_cell(out_dir, str(h["trial_id"])), f" ({'; '.join(h['why'])}"]
        if h.get("partner"):
            cells += [", pair partner ", _trial_cell(out_dir, str(h["partner"]))]
        cells.append(")")
    cells += [". Every leave-one-out estimate: ", Link("Influence of single pairs", "#influence")]
    cells.append(".")
    return cells


def _bottom_line(stats: Mapping[str, Any], mm: Mapping[str, Any]) -> str:
    """The headline in words, from the mixed model's numbers only (the primary estimand)."""
    o = mm.get("overall") or {}
    if mm.get("error") or not o:
        return (
            "Bottom line: the primary model (mixed model on log time) could not be fitted"
            + (f" ({mm['error']})" if mm.get("error") else "")
            + "; only the paper's estimand is shown below."
        )
    tasks = mm.get("tasks") or {}
    holm = len(tasks) > 1
    per_task = ", ".join(
        f"{task_label(t)} {_time_change(r)} ({fmt_p(r.get('p'))}"
        + (f", Holm-adjusted {fmt_p(r.get('p_holm'))}" if holm else "")
        + ")"
        for t in stats["study"]["tasks"]
        if (r := tasks.get(t))
    )
    verdict = (
        "a difference this interval does not distinguish from none"
        if o.get("saving_ci_low") is not None and o["saving_ci_low"] <= 0 <= o["saving_ci_high"]
        else (f"a saving of {fmt_pct(o['saving'])}" if float(o["saving"]) > 0 else "more time")
    )
    return (
        f"Bottom line: assistance changed completion time by {_time_change(o)} overall "
        f"(95 % CI; mixed model on log time, {fmt_t(o.get('t'), o.get('df'))}, "
        f"{fmt_p(o.get('p'))}): {verdict}. Per task: {per_task}."
    )


def _summary(stats: dict[str, Any], out_dir: Path | None = None) -> list[Block]:
    s = stats["study"]
    comp = stats["completion"]
    prim = comp["primary"]
    sv = prim["savings"]
    mm = prim["mixed_model"]
    mm_tasks = (mm.get("tasks") or {}) if not mm.get("error") else {}
    holm = len(mm_tasks) > 1
    rows: list[list[Cell]] = []
    for task in s["tasks"]:
        t = sv["per_task"][task]
        m = mm_tasks.get(task) or {}
        paper = PAPER_REPORTED_SAVING_PCT.get(task)
        row: list[Cell] = [
            task_label(task),
            f"{paper:.0f} %" if paper is not None else "-",
            _saving_ci(m),
            f"{fmt_t(m.get('t'), m.get('df'))}, {fmt_p(m.get('p'))}",
        ]
        if holm:
            row.append(fmt_p(m.get("p_holm")))
        row.append(f"{fmt_pct(t['mean'])} {_ci_pct(t['ci_low'], t['ci_high'])}")
        rows.append(row)
    o = sv["overall"]
    mo = (mm.get("overall") or {}) if not mm.get("error") else {}
    row = [
        "overall (mean of the task effects)",
        f"{PAPER_REPORTED_OVERALL_SAVING_PCT:.0f} %",
        _saving_ci(mo),
        f"{fmt_t(mo.get('t'), mo.get('df'))}, {fmt_p(mo.get('p'))}",
    ]
    if holm:
        row.append("one test, not adjusted")
    row.append(f"{fmt_pct(o['mean'])} {_ci_pct(o['ci_low'], o['ci_high'])}")
    rows.append(row)
    header = [
        "task",
        "paper reported",
        "this run: saving 1 − exp(β) [95 % CI]",
        "its test (Wald t)",
        *([f"its p, Holm over {len(mm_tasks)} tasks"] if holm else []),
        "paper's estimand: mean of subject savings [95 % t CI], no test",
    ]
    n_compare = int(prim["n_trials"])
    n_done = n_compare - int(prim["n_incomplete"])
    rate = float(s["rate_hz"])
    who = (
        f"{s['n_subjects']} simulated subjects (the synthetic operator model, seed "
        f"{', '.join(str(x) for x in stats['provenance']['seeds'])}): a test of the pipeline, "
        "not evidence about people"
        if s["synthetic"]
        else f"{s['n_subjects']} recorded subjects"
    )
    lines: list[Block] = [
        Heading(2, "Summary", "summary"),
        Paragraph(
            f"Study {s['name']}: {who}. {_bottom_line(stats, mm)} The paper's estimand, the mean "
            f"over subjects of the percentage saving, gives {_more_or_less(o['mean'])} overall "
            f"(mean saving {fmt_pct(o['mean'])}, 95 % t CI over subjects "
            f"{_ci_pct(o['ci_low'], o['ci_high'])} %; the paper reported a saving of "
            f"{PAPER_REPORTED_OVERALL_SAVING_PCT:.0f} %). "
            f"{n_done} of {n_compare} comparison trials completed within the time-out"
            + (
                (
                    "; the other is kept at its time-out duration"
                    if n_compare - n_done == 1
                    else f"; the {n_compare - n_done} others are kept at their time-out duration"
                )
                if n_done < n_compare
                else ""
            )
            + "."
        ),
        Table(
            header,
            rows,
            css_class="summary",
            note="Each row's saving, interval and test come from one estimator, the primary "
            "one (DESIGN §7): the linear mixed model on log completion time, saving = "
            "1 − exp(β), its 95 % CI and its Wald t with n_subjects − 1 df"
            + (", the p also Holm-adjusted over the tasks" if holm else "")
            + ". The last column is the paper's estimand (mean over subjects of (mean "
            "unassisted − mean assisted) / mean unassisted; overall = unweighted mean of the "
            "tasks) with its own t interval over subjects; it has no test of its own. The "
            "paper column is copied from the paper for comparison only.",
        ),
    ]
    first = _open_first(stats, out_dir)
    if first:
        lines.append(Paragraph(first))
    d = stats["detection"]
    lines.append(
        Paragraph(
            f"Intention detection, test trials: the windowed intention first equalled the true "
            f"target after {_medians(d, rate)}; {d['n_censored']} of {d['n_trials']} test "
            "trials never detected it."
            + (
                f" After a change of target ({d['change_trials']['n_trials']} comparison "
                f"trials), counted from the change: {_medians(d['change_trials'], rate)}; "
                f"{d['change_trials']['n_censored']} never."
                if d["change_trials"]["n_trials"]
                else ""
            )
        )
    )
    return lines


def _more_or_less(saving: float | None) -> str:
    """A saving as a reader says it: "20.1 % less time", "0.3 % more time"."""
    if saving is None:
        return "n/a less time"
    return f"{fmt_pct(abs(saving))} {'less' if saving >= 0 else 'more'} time"


def _medians(block: Mapping[str, Any], rate_hz: float) -> str:
    """Median frames to first detection per configuration, with seconds at the control rate."""
    parts = []
    for conf, c in (block.get("per_configuration") or {}).items():
        m = (c.get("first") or {}).get("median_frames")
        if m is None:
            parts.append(f"{conf}: median n/a")
        else:
            parts.append(f"{conf}: median {m:.0f} frames ({m / rate_hz:.2f} s)")
    return "; ".join(parts) or "n/a"


# ---- savings and statistics -------------------------------------------------------------------


def _side_by_side(stats: dict[str, Any]) -> list[Block]:
    prim = stats["completion"]["primary"]
    sv = prim["savings"]
    mm = prim["mixed_model"]
    rows: list[list[Cell]] = []
    for task in stats["study"]["tasks"]:
        paper = PAPER_REPORTED_SAVING_PCT.get(task)
        t = sv["per_task"][task]
        m = (mm.get("tasks") or {}).get(task) or {}
        rows.append(
            [
                task_label(task),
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
        Heading(2, "Time savings: the paper's reported numbers and this run's", "savings"),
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


# ---- influence of single pairs and damped time (issue: one stalled run decides a sign) --------


def _influence(stats: dict[str, Any]) -> list[Block]:
    """Leave-one-out range of each saving, its most influential unit, and the damped time."""
    comp = stats["completion"]
    block = comp.get("influence") or {}
    labels = {"unpaired": "paper's estimand", "paired": "paired estimand"}
    rows: list[list[Cell]] = []
    sentences: list[str] = []
    units: set[str] = set()
    largest: tuple[float, str, str, Mapping[str, Any]] | None = None
    for estimand in ESTIMANDS:
        for task in stats["study"]["tasks"]:
            s = (block.get(estimand) or {}).get(task)
            if not s:
                continue
            top = s.get("most_influential") or {}
            units.add(str(s["unit"]))
            shift = abs(float(top.get("shift") or 0.0))
            if estimand == "unpaired" and (largest is None or shift > largest[0]):
                largest = (shift, estimand, task, s)
            n = int(s["n_units"])
            rows.append(
                [
                    task_label(task),
                    labels[estimand],
                    fmt_pct(s.get("estimate")),
                    f"{fmt_pct(s.get('loo_min'))} to {fmt_pct(s.get('loo_max'))}",
                    f"{top.get('left_out', NA)} ({fmt_pct(top.get('estimate_without'))})",
                    f"{s['n_sign_flips']} of {n} {s['unit']}{'s' if n != 1 else ''}",
                ]
            )
            if s["n_sign_flips"]:
                sentences.append(f"{labels[estimand]}: {influence_sentence(task, s)}")
    blocks: list[Block] = [
        Heading(2, "Influence of single pairs on the savings", "influence"),
    ]
    if not rows:
        blocks.append(Paragraph("No task saving to leave a pair or trial out of."))
    else:
        if sentences:
            lead = "; ".join(sentences) + "."
        else:
            unit = " or ".join(sorted(units))
            lead = f"No single {unit} left out changes the sign of any task's saving"
            if largest is not None:
                move = influence_move(largest[2], largest[3])
                lead += f" (the paper's estimand's largest move: {move})" if move else ""
            lead += "."
        blocks += [
            Paragraph(
                "Each task's saving recomputed with one unit left out (a pair, both of its "
                "runs, where the trials come in pairs; else one trial): the range of those "
                f"estimates and the unit that moves the saving most. {lead[0].upper()}{lead[1:]}"
            ),
            Table(
                [
                    "task",
                    "estimand",
                    "saving",
                    "leave-one-out range",
                    "most influential (saving without it)",
                    "sign flips when left out",
                ],
                rows,
                note="Every leave-one-out estimate is in tables/influence.csv.",
            ),
        ]
    damped = comp.get("damped") or {}
    if damped.get("available"):
        per_mode = damped.get("per_mode") or {}
        means = ", ".join(
            f"{m} {fmt_num((per_mode.get(m) or {}).get('mean_s'), 1)} s "
            f"({(per_mode.get(m) or {}).get('n_damped_runs', 0)} of "
            f"{(per_mode.get(m) or {}).get('n_runs', 0)} runs damped at all)"
            for m in ("unassisted", "assisted")
        )
        lr = damped.get("longest") or {}
        longest = (
            f"; the longest is {lr['trial_id']} ({task_label(lr['task'])}, {lr['mode']}"
            f"{', pair ' + lr['pair_id'] if lr.get('pair_id') else ''}): "
            f"{fmt_num(lr['damped_s'], 1)} s of its {fmt_num(lr['duration_s'], 1)} s"
            if lr and lr.get("damped_s")
            else ""
        )
        blocks.append(
            Paragraph(
                "Time damped near a singularity (weighted manipulability below w0, where the "
                f"WMRA's damping passes little of the commanded rotation), mean per run: {means}"
                f"{longest}. Per run: column damped_s of tables/completion_times.csv."
            )
        )
    return blocks


# ---- end of influence ---------------------------------------------------------------------------


def _apa_paired(r: Mapping[str, Any], holm: bool = True) -> str:
    text = f"{fmt_t(r.get('t'), r.get('df'))}, {fmt_p(r.get('p'))}"
    if holm:
        text += f" (Holm-adjusted {fmt_p(r.get('p_holm'))})"
    text += f", d_z = {fmt_num(r.get('d_z'))}"
    return text


def _assumptions(mm: Mapping[str, Any]) -> str:
    """What each per-task test assumes, stated without ranking them by a fixed claim."""
    paired = (
        "Two kinds of per-task test are reported, and they assume different things. The paired "
        "t test uses one number per subject and task (the difference of the subject's mean log "
        "times); it assumes the subjects are independent and these differences roughly normal, "
        "and its error is how much the assistance effect varies between subjects in that task "
        "alone. "
    )
    if mm.get("error"):
        return paired
    if mm.get("random_effects") == "intercept+mode slope":
        mixed = (
            "The mixed model uses every trial; with a random mode slope per subject it lets the "
            "assistance effect vary between subjects (one variance shared by all tasks) and "
            "assumes normal random effects and residuals. "
        )
    else:
        mixed = (
            "The mixed model uses every trial; with a random intercept only, it assumes that "
            "every subject has the same assistance effect in a task, and it takes a task's "
            "error from the trial-to-trial residual pooled over all tasks and modes: a task's "
            "interval is as wide as the noisiest tasks make it, and differences between "
            "subjects' effects are not in it. "
        )
    return (
        paired + mixed + "Neither is the more conservative in general: which one gives the "
        "wider interval depends on the data, compared task by task below."
    )


def _compare_tests(stats: dict[str, Any], block: Mapping[str, Any]) -> str:
    """Where the two per-task tests agree and where they do not, from this run's numbers."""
    mm = block["mixed_model"]
    tasks = (mm.get("tasks") or {}) if not mm.get("error") else {}
    wider: list[str] = []
    narrower: list[str] = []
    disagree: list[str] = []
    for task in stats["study"]["tasks"]:
        m, r = tasks.get(task), block["paired_t"].get(task)
        if not m or not r or r.get("ci_low") is None:
            continue
        w_mixed = float(m["ci_high"]) - float(m["ci_low"])
        w_paired = float(r["ci_high"]) - float(r["ci_low"])
        (wider if w_mixed > w_paired else narrower).append(task_label(task))
        sm, sp = _significant(m.get("p")), _significant(r.get("p"))
        if sm is not None and sp is not None and sm != sp:
            disagree.append(
                f"{task_label(task)} (paired t {fmt_p(r.get('p'))}, saving CI "
                f"{_ci_pct(r.get('saving_ci_low'), r.get('saving_ci_high'))} %; mixed model "
                f"{fmt_p(m.get('p'))}, CI "
                f"{_ci_pct(m.get('saving_ci_low'), m.get('saving_ci_high'))} %)"
            )
    if not wider and not narrower:
        return ""
    text = "In this run the mixed model's interval is wider than the paired t interval for "
    text += (
        (", ".join(wider) or "no task") + " and narrower for " + (", ".join(narrower) or "no task")
    )
    text += ". "
    if disagree:
        text += (
            "At α = .05 the two disagree on " + "; ".join(disagree) + ": read each by the "
            "assumptions above (does the effect plausibly vary between subjects? is this task's "
            "noise like the others'?) rather than picking the smaller p."
        )
    else:
        text += "At α = .05 they agree on every task."
    return text


def _statistics(
    stats: dict[str, Any], key: str, title: str, intro: str, anchor: str
) -> list[Block]:
    block = stats["completion"][key]
    mm = block["mixed_model"]
    blocks: list[Block] = [Heading(2, title, anchor), Paragraph(intro)]
    if key != "primary" and stats["completion"]["primary"]["n_incomplete"] == 0:
        blocks.append(
            Paragraph("Every comparison trial completed: this analysis equals the primary one.")
        )
        return blocks
    blocks.append(Paragraph(_assumptions(mm)))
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
            "back to a random intercept."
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
                f"Mixed model: linear mixed model on log completion time with mode x task "
                f"fixed effects and {re_text} (statsmodels MixedLM, REML), "
                f"{mm['n_trials']} trials of {mm['n_subjects']} subjects. Wald statistics are "
                f"referred to t with n_subjects - 1 = {mm['df']} df.{fallback}"
            )
        )
        rows: list[list[Cell]] = []
        for task in stats["study"]["tasks"]:
            r = (mm.get("tasks") or {}).get(task)
            if r:
                holm_p = f" (Holm-adjusted {fmt_p(r['p_holm'])})" if "p_holm" in r else ""
                rows.append(
                    [task_label(task), f"{fmt_t(r['t'], r['df'])}, {fmt_p(r['p'])}{holm_p}",
                     fmt_num(r["beta"], 3), fmt_pct(r["saving"]),
                     _ci_pct(r["saving_ci_low"], r["saving_ci_high"])]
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
    n_tasks = len(block["paired_t"])
    for task in stats["study"]["tasks"]:
        r = block["paired_t"][task]
        rows.append(_paired_row(task_label(task), r, holm=n_tasks > 1))
    overall = block.get("paired_t_overall")
    if overall:
        rows.append(
            _paired_row("overall (each subject's mean log ratio over tasks)", overall, False)
        )
    any_task: dict[str, Any] = next(iter(block["paired_t"].values()), {})
    floor = any_task.get("wilcoxon_p_floor")
    mdz = any_task.get("min_detectable_dz")
    n = any_task.get("n")
    holm_note = (
        f"Holm's correction across the {n_tasks} tasks (the overall row is one test of its own, "
        "not adjusted). "
        if n_tasks > 1
        else "One task: one test, nothing to adjust. "
    )
    blocks.append(
        Table(
            [
                "task",
                "n",
                "paired t on subject mean log times",
                "saving",
                "95 % CI",
                "exact Wilcoxon (robustness check)",
            ],
            rows,
            note=(
                f"{holm_note}The exact Wilcoxon signed-rank test is a robustness check of the t "
                f"test: with n = {n} pairs its two-sided p can never be below "
                f"{fmt_num(floor, 4)}, so it cannot reach .05 whatever the data when that floor "
                "is above .05. Power, from the design and not from the observed effect: with "
                f"n = {n}, a two-sided paired t test at alpha = .05 detects |d_z| >= "
                f"{fmt_num(mdz)} with 80 % power (a sensitivity power analysis). No post-hoc "
                "power or sample size from the observed d_z is shown: it is a function of the p "
                "value and says nothing new."
            ),
        )
    )
    compared = _compare_tests(stats, block)
    if compared:
        blocks.append(Paragraph(compared))
    return blocks


def _paired_row(label: str, r: Mapping[str, Any], holm: bool) -> list[Cell]:
    w = (
        f"W = {fmt_num(r['wilcoxon_statistic'], 1)}, {fmt_p(r['wilcoxon_p'])} "
        f"({r['wilcoxon_method']})"
        if r.get("wilcoxon_p") is not None
        else NA
    )
    return [
        label,
        str(r["n"]),
        _apa_paired(r, holm=holm),
        fmt_pct(r.get("saving")),
        _ci_pct(r.get("saving_ci_low"), r.get("saving_ci_high")),
        w,
    ]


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
        Heading(2, "Frames to detection (Fig. 6)", "detection"),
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
    several = len(d["comparison"]) > 1
    for pair, r in d["comparison"].items():
        a, _, b = pair.partition("_vs_")
        blocks.append(
            Paragraph(
                f"{a} vs {b} across subjects (subject mean frames to first detection, "
                f"{fmt_num(r.get('mean_a_frames'), 1)} vs {fmt_num(r.get('mean_b_frames'), 1)}): "
                f"{_apa_paired(r, holm=several)}; exact Wilcoxon "
                f"{fmt_p(r.get('wilcoxon_p'))} (floor {fmt_num(r.get('wilcoxon_p_floor'), 4)})."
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
        Heading(2, "Recognition over time", "recognition"),
        Paragraph(
            "Among the trials still running at each time, the fraction whose decided intention "
            "equals the true target (n = trials still running)."
        ),
        Table(["measured", "group", "trials", *[f"at {t} s" for t in times]], rows),
    ]


def _exclusions(stats: dict[str, Any]) -> list[Block]:
    blocks: list[Block] = [
        Heading(2, "Failed, excluded and flagged trials", "exclusions"),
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
    odd = stats.get("out_of_design_trials") or []
    if odd:
        rows: list[list[Cell]] = [
            [r["trial_id"], r["field"], "(null)" if r["value"] is None else r["value"]] for r in odd
        ]
        header = ["trial", "field", "value outside the study's design (trial left out)"]
        blocks.append(Table(header, rows))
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


def _left_out(stats: Mapping[str, Any]) -> list[Block]:
    """Notices on top: trials left out of every estimand for a value outside the study's
    design, and a replay that lacks trials of the tables (issue 29: never silently)."""
    blocks: list[Block] = []
    odd = stats.get("out_of_design_trials") or []
    if odd:
        ids = sorted({str(r["trial_id"]) for r in odd})
        what = "; ".join(f"{r['trial_id']}: {r['field']} {r['value']!r}" for r in odd[:5])
        more = f"; and {len(odd) - 5} more" if len(odd) > 5 else ""
        blocks.append(
            Banner(
                f"{len(ids)} trial(s) left out of every estimand: a phase, mode, start kind or "
                f"target that is not one of the study's ({what}{more}). See Failed, excluded "
                "and flagged trials."
            )
        )
    cov = stats.get("replay_coverage") or {}
    missing = {p: n for p, n in (cov.get("missing_per_phase") or {}).items() if p != "train"}
    if missing:
        per = ", ".join(f"{n} {p}" for p, n in sorted(missing.items()))
        blocks.append(
            Banner(
                f"The replay holds {cov['n_trials_replayed']} of the tables' "
                f"{cov['n_trials_in_tables']} trials; missing from it: {per}. Detection, "
                "recognition and damped time use only the replayed trials; completion times "
                "come from the logs."
            )
        )
    return blocks


def _provenance(stats: dict[str, Any]) -> list[Block]:
    prov = stats["provenance"]
    git = prov["git"]
    rev = git.get("revision") or "unknown (not a git checkout)"
    if git.get("dirty"):
        rev += " (with uncommitted changes)"
    s = stats["study"]
    per_phase = ", ".join(f"{n} {p}" for p, n in s["trials_per_phase"].items())
    blocks: list[Block] = [
        Heading(2, "Study and provenance", "provenance"),
        Paragraph(
            f"{s['n_subjects']} subjects ({', '.join(s['subjects'])}); grasp configurations "
            f"{', '.join(s['configurations'])}; tasks "
            f"{', '.join(task_label(t) for t in s['tasks'])}; trials: {per_phase}; control "
            f"rate {fmt_num(s['rate_hz'], 1)} Hz."
        ),
    ]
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
    rows: list[list[Cell]] = [
        ["study", str(s["name"])],
        ["code revision (git)", rev],
        ["replay configuration sha256", str(prov.get("config_sha256") or NA)],
        ["model sha256", str(prov.get("model_sha256") or NA)],
        ["replay mode", ", ".join(s["replay_mode"]) or NA],
        ["study seed(s)", ", ".join(str(x) for x in prov["seeds"]) or "none (recorded logs)"],
        ["tables", str(s["tables"])],
        ["replay run", str(s["replay"])],
    ]
    rows += [[f"sha256 of {k}", str(v or NA)] for k, v in prov["inputs_sha256"].items()]
    rows += [[f"version of {k}", str(v or NA)] for k, v in prov["packages"].items()]
    blocks.append(Table(["item", "value"], rows))
    return blocks


# ---- figures, data files and the per-trial table ---------------------------------------------


def _figures(figures: Sequence[FigureInfo]) -> list[Block]:
    blocks: list[Block] = [Heading(2, "Figures", "figures")]
    entries: list[Cell] = ["Jump to: "]
    for f in figures:
        if any(n.endswith(".png") for n in f.files):
            entries += [Link(f.title, f"#fig-{f.name}"), " · "]
    blocks.append(Paragraph(entries[:-1] if len(entries) > 1 else "No figures."))
    for f in figures:
        png = next((n for n in f.files if n.endswith(".png")), None)
        if png is None:
            continue
        pdf = next((n for n in f.files if n.endswith(".pdf")), None)
        try:  # names from the manifest (built from task names): one path component each
            for name in (png, pdf) if pdf else (png,):
                safe_name(name, f"figure file of {f.title!r}")
        except OutputPathError as exc:
            raise AnalysisError(f"figures.json: {exc}") from None
        links = [Link("PNG", f"figures/{png}")]
        if pdf:
            links.append(Link("PDF", f"figures/{pdf}"))
        links += [Link(f"data: {Path(d).name}", d) for d in f.data]
        blocks.append(Figure(f"figures/{png}", f.title, f.caption, links, f"fig-{f.name}"))
    return blocks


def _data_files(out_dir: Path) -> list[Block]:
    """Links to every table behind the report (the CSVs and stats.json)."""
    from preshape.io import owned_files

    owned = owned_files(out_dir)  # what preshape wrote there, never a file dropped in (a glob)
    files = ["stats.json"]
    for folder in ("tables", "figures"):
        files += sorted(
            f
            for f in owned
            if f.startswith(f"{folder}/") and f.count("/") == 1 and f.endswith(".csv")
        )
    entries: list[Cell] = ["Every number above comes from these files: "]
    for f in files:
        entries += [Link(f, f), ", "]
    entries[-1] = "."
    return [Heading(2, "Data files", "data"), Paragraph(entries)]


def _read_csv(path: Path) -> pd.DataFrame:
    if not path.is_file():
        raise AnalysisError(f"{path}: not found (run `preshape analyze` first)")
    return read_csv(path)


def _trials_table(tables_dir: Path | None) -> pd.DataFrame | None:
    """The ingest trials (test and comparison phases), with the columns the table shows."""
    if tables_dir is None:
        return None
    path = tables_dir / "trials.parquet"
    if not path.is_file():
        return None
    import pyarrow.parquet as pq

    want = [
        "trial_id",
        "phase",
        "subject",
        "mode",
        "task",
        "start_kind",
        "duration_s",
        "completed",
        "quality_flags",
        "pair_id",
        "start_error_deg",
    ]
    have = set(pq.read_schema(path).names)
    df = pd.read_parquet(path, columns=[c for c in want if c in have])
    return df[df["phase"].isin(["test", "compare"])]


def _num_key(x: object) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return ""
    try:
        return repr(float(x))  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return ""


def _present(x: object) -> bool:
    return x is not None and not (isinstance(x, float) and math.isnan(x)) and str(x) != ""


def trial_rows(
    stats: dict[str, Any], out_dir: Path, tables_dir: Path | None
) -> tuple[list[list[Cell]], list[list[str]]]:
    """The per-trial table: one row per test and comparison trial, and its sort keys.

    Columns: trial (a link to its figure when drawn), phase, subject, task, mode, pair, start,
    completion, frames to detection, flags. Comparison trials come from
    ``tables/completion_times.csv``, test trials from ``tables/detection.csv``; the ingest
    ``trials.parquet`` adds the test trials' durations, the start kind and quality flags
    when the tables are at hand. ``pair_id`` / ``start_error_deg`` are shown where a table
    has them.
    """
    comp = _read_csv(out_dir / "tables" / "completion_times.csv")
    det = _read_csv(out_dir / "tables" / "detection.csv")
    change_path = out_dir / "tables" / "change_detection.csv"
    change = _read_csv(change_path) if change_path.is_file() else det.iloc[0:0]
    ingest = _trials_table(tables_dir)
    info: dict[str, dict[str, Any]] = {}
    if ingest is not None:
        info = {str(r["trial_id"]): r for r in ingest.to_dict("records")}
    base: dict[str, dict[str, Any]] = {}
    for r in det.to_dict("records"):
        tid = str(r["trial_id"])
        base[tid] = {
            "phase": "test",
            "subject": r["subject"],
            "task": r["configuration"],
            "mode": "unassisted",
            **info.get(tid, {}),
            "det": r,
        }
    for r in comp.to_dict("records"):
        tid = str(r["trial_id"])
        base[tid] = {**info.get(tid, {}), "phase": "compare", **r}
    for r in change.to_dict("records"):
        if str(r["trial_id"]) in base:
            base[str(r["trial_id"])]["det"] = r
    excluded = {str(e["trial_id"]): str(e["reason"]) for e in stats.get("excluded_trials", [])}
    example = (stats.get("example_trial") or {}).get("trial_id")
    highlighted = {str(h["trial_id"]): h["why"] for h in stats.get("highlighted_trials") or []}
    rows: list[list[Cell]] = []
    keys: list[list[str]] = []
    for tid in sorted(base):
        r = base[tid]
        trial = _trial_cell(out_dir, tid)
        pair = str(r.get("pair_id")) if _present(r.get("pair_id")) else "-"
        start = str(r.get("start_kind") or "-")
        err = r.get("start_error_deg", "")  # "" (no value) where the column is absent
        if _present(err):
            start += f", {float(err):.1f}°"
        dur = r.get("duration_s", "")
        done = r.get("completed")
        if _present(dur):
            completion = f"{float(dur):.2f} s" + (
                "" if done is None or bool(done) else " (time-out)"
            )
        else:
            completion = "-"
        d = r.get("det")
        flags = []
        if d is not None:
            if bool(d["censored"]):
                detection, dkey = "never", ""
                flags.append("never detected")
            else:
                after = " from the change" if r["phase"] == "compare" else ""
                detection, dkey = (
                    f"{int(d['frames_to_detection'])}{after}",
                    _num_key(d["frames_to_detection"]),
                )
        else:
            detection, dkey = "-", ""
        if done is not None and _present(done) and not bool(done):
            flags.append("did not complete")
        if _present(r.get("quality_flags")):
            flags.append(str(r["quality_flags"]))
        if tid in excluded:
            flags.append(f"excluded: {excluded[tid]}")
        if tid == example:
            flags.append("example trial")
        if tid in highlighted:
            flags.append("open first: " + "; ".join(highlighted[tid]))
        rows.append(
            [
                trial,
                r["phase"],
                str(r["subject"]),
                task_label(str(r["task"])),
                str(r["mode"]),
                pair,
                start,
                completion,
                detection,
                "; ".join(flags),
            ]
        )
        keys.append(
            [
                tid,
                r["phase"],
                str(r["subject"]),
                task_label(str(r["task"])),
                str(r["mode"]),
                _num_key(r.get("pair_id")) or pair,
                _num_key(err) if _present(err) else start,
                _num_key(dur),
                dkey,
                "; ".join(flags),
            ]
        )
    return rows, keys


TRIAL_COLUMNS = [
    "trial", "phase", "subject", "task", "mode", "pair", "start", "completion",
    "frames to detection", "flags",
]  # fmt: skip


def _cell_text(cell: Cell) -> str:
    return cell.text if isinstance(cell, Link) else str(cell)


def write_trial_pages(
    stats: Mapping[str, Any], out_dir: Path, rows: Sequence[Sequence[Cell]]
) -> list[Path]:
    """One small page per trial with a figure, ``figures/trials/<trial>.html``: the figure
    (PNG, its PDF), the CSV of its frames, its row of the per-trial table, why it was drawn
    (when it is one of the trials a reader opens first) and a link to its pair partner.

    ``rows``: :func:`trial_rows`. Written atomically inside the report folder; returns the
    pages written.
    """
    highlighted = {str(h["trial_id"]): h for h in stats.get("highlighted_trials") or []}
    folder = contained(out_dir, "figures", "trials")
    by_id = {_cell_text(r[0]): r for r in rows}
    by_pair: dict[str, list[str]] = {}
    for tid, r in by_id.items():
        if str(r[5]) != "-":
            by_pair.setdefault(f"{r[1]}:{r[5]}", []).append(tid)
    written = []
    for tid in sorted(by_id):
        stem = trial_figure_name(tid)[: -len(".png")]
        png = folder / f"{stem}.png"
        if not png.is_file():
            continue
        r = by_id[tid]
        links: list[Link] = [Link("PNG", png.name)]
        for suffix, label in ((".pdf", "PDF"), (".csv", "frames (CSV)")):
            if (folder / f"{stem}{suffix}").is_file():
                links.append(Link(label, f"{stem}{suffix}"))
        blocks: list[Block] = [Heading(1, f"Trial {tid}")]
        if stats["study"].get("synthetic"):
            blocks.append(Banner("Simulated subjects: a trial of the synthetic operator model."))
        nav: list[Cell] = [Link("Back to the report", "../../report.html#trials")]
        partners = [p for p in by_pair.get(f"{r[1]}:{r[5]}", []) if p != tid]
        for p in partners:
            pstem = trial_figure_name(p)[: -len(".png")]
            nav.append(" · pair partner: ")
            drawn = (folder / f"{pstem}.png").is_file()
            nav.append(
                Link(p, f"{pstem}.html") if drawn else f"{p} (no figure: make report TRIALS={p})"
            )
        blocks.append(Paragraph(nav))
        h = highlighted.get(tid)
        if h:
            blocks.append(Paragraph("Flagged: " + "; ".join(h["why"]) + "."))
        blocks.append(Table(TRIAL_COLUMNS[1:], [[_cell_text(c) for c in r[1:]]]))
        blocks.append(
            Figure(png.name, f"Trial {tid}", "The replayed trial (replay.figure): orientation "
                   "errors, the intention over time, the scaling, manipulability and damping.",
                   links, "figure")
        )  # fmt: skip
        page = folder / f"{stem}.html"
        atomic_write_text(page, to_html(blocks, f"preshape trial {tid}", folder))
        written.append(page)
    return written


def _per_trial(stats: dict[str, Any], out_dir: Path, tables_dir: Path | None) -> list[Block]:
    rows, keys = trial_rows(stats, out_dir, tables_dir)
    n_figs = sum(isinstance(r[0], Link) for r in rows)
    return [
        Heading(2, "Every trial", "trials"),
        Paragraph(
            "Test and comparison trials, one row each: click a column heading to sort, type in "
            "the box to filter (every word must begin a word of the row: "
            '"S02 assisted" leaves out unassisted trials). Frames '
            "to detection count online Viterbi runs to the first correct windowed intention "
            "(for a change trial, from the change). "
            f"{n_figs} of {len(rows)} trials have a figure (their id links to the trial's page: "
            'figure, PDF, frames, pair partner); flagged "open first": the trials that '
            "decide the most (most influential pair, longest trial, most damped time). "
            "make report TRIALS=ID adds a trial's figure to these; TRIALS=all draws every "
            "trial's."
        ),
        Table(
            [
                "trial",
                "phase",
                "subject",
                "task",
                "mode",
                "pair",
                "start",
                "completion",
                "frames to detection",
                "flags",
            ],
            rows,
            interactive=TRIALS_TABLE_ID,
            sort_keys=keys,
        ),
    ]


# ---- the document -----------------------------------------------------------------------------


def build_blocks(
    stats: dict[str, Any],
    figures: Sequence[FigureInfo],
    out_dir: Path | None = None,
    tables_dir: Path | None = None,
) -> list[Block]:
    """The report as document blocks, every statistic taken from ``stats``.

    ``out_dir`` (the report folder) adds the per-trial table and the list of data files.
    """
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
    blocks += _left_out(stats)
    blocks += _summary(stats, out_dir)
    sections = [
        ("savings", "Time savings beside the paper's"),
        ("influence", "Influence of single pairs on the savings"),
        ("primary", "Statistics (primary analysis)"),
        ("excluding", "Robustness check: incomplete trials excluded"),
        ("detection", "Frames to detection"),
        ("recognition", "Recognition over time"),
        ("figures", "Figures"),
        ("trials", "Every trial (sortable, filterable)"),
        ("exclusions", "Failed, excluded and flagged trials"),
        ("data", "Data files"),
        ("provenance", "Study and provenance"),
    ]
    if out_dir is None:
        sections = [x for x in sections if x[0] not in {"trials", "data"}]
    blocks.append(Contents([Link(text, f"#{a}") for a, text in sections]))
    blocks += _side_by_side(stats)
    blocks += _influence(stats)  # leave-one-out influence and damped time, next to the savings
    if out_dir is not None:  # each saving beside its prior-predictive interval (issue 11)
        blocks += sensitivity_blocks(stats, out_dir)
    blocks += _statistics(
        stats,
        "primary",
        "Statistics (primary analysis)",
        "All comparison trials, incomplete trials kept at their time-out duration.",
        "primary",
    )
    blocks += _statistics(
        stats,
        "excluding_incomplete",
        "Robustness check: incomplete trials excluded",
        f"The same analyses without the {stats['completion']['primary']['n_incomplete']} "
        "comparison trials that did not complete.",
        "excluding",
    )
    blocks += _detection(stats)
    blocks += _recognition(stats)
    blocks += _figures(figures)
    if out_dir is not None:
        blocks += _per_trial(stats, out_dir, tables_dir)
    blocks += _exclusions(stats)
    if out_dir is not None:
        blocks += _data_files(out_dir)
    blocks += _provenance(stats)
    return blocks


def write_report(out_dir: str | Path, tables_dir: str | Path | None = None) -> tuple[Path, Path]:
    """Write ``report.md`` and ``report.html`` in ``out_dir`` from its stats.json and figures.

    Args:
        out_dir: the report folder (``stats.json``, ``tables/``, ``figures/``).
        tables_dir: the ingest tables (for the per-trial table's durations and flags); by
            default the folder ``stats.json`` names.

    Raises:
        AnalysisError: ``stats.json``, the analysis tables or the figures are missing.
    """
    out_dir = Path(out_dir)
    stats_path = out_dir / "stats.json"
    if not stats_path.is_file():
        raise AnalysisError(f"{stats_path}: not found (run `preshape analyze` first)")
    stats = json.loads(stats_path.read_text(encoding="utf-8"))
    tables = Path(tables_dir) if tables_dir is not None else out_dir / str(stats["study"]["tables"])
    figures = read_manifest(out_dir)
    write_trial_pages(stats, out_dir, trial_rows(stats, out_dir, tables)[0])  # linked below
    blocks = build_blocks(stats, figures, out_dir, tables)
    md, page = contained(out_dir, "report.md"), contained(out_dir, "report.html")
    atomic_write_text(md, to_markdown(blocks))
    atomic_write_text(page, to_html(blocks, f"preshape report: {stats['study']['name']}", out_dir))
    return md, page
