"""The report of a sensitivity analysis: indices, prior-predictive summaries, figures, pages.

From the per-sample outputs (:func:`preshape.sweeps.sensitivity.sample_table`) this writes,
under ``reports/sensitivity/<name>/``:

- ``samples.parquet``: one row per sample: every parameter, then its outputs
  (``saving_<task>``, ``saving_overall`` as fractions, their ``saving_paired_*`` twins,
  ``detection_median_<part>``, ``change_latency_median``, the time-out and failure shares);
- ``indices.csv``: ``method,output,parameter,mu_star,sigma,S1,S1_conf,ST,ST_conf,mu_star_conf``
  from SALib (Morris μ*, σ and μ*'s bootstrap interval half-width; or Sobol S1, ST with their
  interval half-widths), empty where the method gives no such column; μ* is in the output's unit
  per unit step of the parameter's prior quantile (the design is on the unit hypercube);
- ``summary.json``: per output the prior-predictive quantiles 5/25/50/75/95, the paper's
  reported value and its percentile among the samples (None where the paper gives no number),
  and the probability of each qualitative conclusion;
- ``report.md`` / ``report.html`` (self-contained) and ``figures/`` (prior-predictive histograms
  with the paper's values marked, the indices, the paired saving against the three most
  influential parameters).

This is a report module: it alone (with ``analysis/report.py``) reads the paper's reported
numbers (:mod:`preshape.analysis.paper_reported`), to place them among the samples; nothing here
feeds them back into a simulation.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from preshape.analysis.analyze import json_ready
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
from preshape.analysis.paper_reported import (
    PAPER_REPORTED_OVERALL_SAVING_PCT,
    PAPER_REPORTED_SAVING_PCT,
    PAPER_SOURCE,
)
from preshape.analysis.style import COLORS, figure_style, save_figure, task_label
from preshape.io import atomic_write_json, atomic_write_parquet, atomic_write_text, contained
from preshape.sweeps.sensitivity import SensitivityPlan
from preshape.text import csv_safe_frame

__all__ = [
    "INDEX_COLUMNS",
    "QUANTILES",
    "compute_indices",
    "conclusions",
    "output_columns",
    "summarise",
    "write_sensitivity_report",
]

INDEX_COLUMNS = [
    "method", "output", "parameter", "mu_star", "sigma", "S1", "S1_conf", "ST", "ST_conf",
    "mu_star_conf",
]  # fmt: skip
QUANTILES = (0.05, 0.25, 0.5, 0.75, 0.95)


def output_columns(plan: SensitivityPlan) -> list[str]:
    """The outputs analysed, in report order."""
    cols = [f"saving_{t}" for t in plan.tasks] + ["saving_overall"]
    cols += [f"saving_paired_{t}" for t in plan.tasks] + ["saving_paired_overall"]
    cols += [f"detection_median_{n}" for n in plan.names] + ["change_latency_median"]
    return cols


def compute_indices(plan: SensitivityPlan, samples: pd.DataFrame) -> pd.DataFrame:
    """SALib's indices of every output (outputs with a non-finite sample are skipped)."""
    spec = plan.spec
    problem = spec.problem()
    X = plan.unit
    seed = spec.seed % 2**32
    rows: list[dict[str, Any]] = []
    for output in output_columns(plan):
        Y = samples[output].to_numpy(float)
        if not np.isfinite(Y).all():
            continue
        if spec.method == "morris":
            from SALib.analyze import morris as morris_analyze

            r = morris_analyze.analyze(
                problem,
                X,
                Y,
                num_resamples=spec.resamples,
                conf_level=spec.confidence,
                num_levels=spec.levels,
                seed=seed,
            )
            for j, name in enumerate(problem["names"]):
                rows.append(
                    {"method": "morris", "output": output, "parameter": name,
                     "mu_star": float(r["mu_star"][j]), "sigma": float(r["sigma"][j]),
                     "mu_star_conf": float(r["mu_star_conf"][j])}
                )  # fmt: skip
        else:
            from SALib.analyze import sobol as sobol_analyze

            r = sobol_analyze.analyze(
                problem,
                Y,
                calc_second_order=False,
                num_resamples=spec.resamples,
                conf_level=spec.confidence,
                seed=seed,
            )
            for j, name in enumerate(problem["names"]):
                rows.append(
                    {"method": "sobol", "output": output, "parameter": name,
                     "S1": float(r["S1"][j]), "S1_conf": float(r["S1_conf"][j]),
                     "ST": float(r["ST"][j]), "ST_conf": float(r["ST_conf"][j])}
                )  # fmt: skip
    return pd.DataFrame(rows, columns=INDEX_COLUMNS)


def _paper_value(output: str) -> float | None:
    """The paper's reported value of an output, as a fraction (None: not reported)."""
    if output == "saving_overall":
        return PAPER_REPORTED_OVERALL_SAVING_PCT / 100.0
    task = output.removeprefix("saving_")
    if output.startswith("saving_") and not output.startswith("saving_paired_"):
        pct = PAPER_REPORTED_SAVING_PCT.get(task)
        return None if pct is None else pct / 100.0
    return None


def _percentile(values: np.ndarray, x: float) -> float:
    """Percentile of ``x`` among ``values`` (ties count half: scipy's ``kind="mean"``)."""
    below = float(np.mean(values < x))
    at_or_below = float(np.mean(values <= x))
    return 100.0 * (below + at_or_below) / 2.0


def conclusions(plan: SensitivityPlan, samples: pd.DataFrame) -> dict[str, dict[str, Any]]:
    """The probability, over the prior, of each qualitative conclusion of the paper."""
    out: dict[str, dict[str, Any]] = {}
    for task in plan.tasks:
        s = samples[f"saving_{task}"].to_numpy(float)
        out[f"assisted_faster_{task}"] = {
            "statement": f"assisted is faster than unassisted ({task_label(task)})",
            "probability": float(np.mean(s > 0)),
        }
    if len(plan.names) >= 2:
        a, b = plan.names[0], plan.names[1]
        da = samples[f"detection_median_{a}"].to_numpy(float)
        db = samples[f"detection_median_{b}"].to_numpy(float)
        out[f"{b}_detected_faster_than_{a}"] = {
            "statement": f"the {b} is detected faster than the {a} (median frames)",
            "probability": float(np.mean(db < da)),
        }
    direct = [t for t in plan.tasks if "_to_" not in t]
    change = [t for t in plan.tasks if "_to_" in t]
    if direct and change:
        d = samples[[f"saving_{t}" for t in direct]].mean(axis=1).to_numpy(float)
        c = samples[[f"saving_{t}" for t in change]].mean(axis=1).to_numpy(float)
        out["change_tasks_save_less"] = {
            "statement": "the change-of-intention tasks save less than the direct ones (means)",
            "probability": float(np.mean(c < d)),
        }
    return out


def summarise(plan: SensitivityPlan, samples: pd.DataFrame) -> dict[str, Any]:
    """The content of ``summary.json``."""
    outputs: dict[str, Any] = {}
    for output in output_columns(plan):
        y = samples[output].to_numpy(float)
        y = y[np.isfinite(y)]
        paper = _paper_value(output)
        qs = np.quantile(y, QUANTILES) if y.size else [math.nan] * len(QUANTILES)
        outputs[output] = {
            "n_samples": int(y.size),
            "quantiles": {
                f"{round(q * 100)}": float(v) for q, v in zip(QUANTILES, qs, strict=True)
            },
            "mean": float(y.mean()) if y.size else None,
            "paper": paper,
            "paper_percentile": _percentile(y, paper) if paper is not None and y.size else None,
        }
    return {
        "sensitivity": plan.spec.to_dict(),
        "n_samples": len(samples),
        "n_parameters": len(plan.spec.priors),
        "tasks": plan.tasks,
        "configurations": list(plan.names),
        "units": {
            "saving": "fraction (0.5 = 50 %)",
            "detection": "control frames (one online Viterbi run each, 450 Hz)",
        },
        "paper_source": PAPER_SOURCE,
        "outputs": outputs,
        "conclusions": conclusions(plan, samples),
        "timeout_fraction_mean": float(samples["timeout_fraction"].mean()),
        "failed_fraction_mean": float(samples["failed_fraction"].mean()),
    }


def _ranked(indices: pd.DataFrame, output: str) -> pd.DataFrame:
    g = indices[indices["output"] == output]
    key = "mu_star" if g["mu_star"].notna().any() else "ST"
    return g.sort_values([key, "parameter"], ascending=[False, True], kind="stable")


def _fig_prior_predictive(plan: SensitivityPlan, samples: pd.DataFrame, stem: Path) -> None:
    import matplotlib.pyplot as plt

    outs = [f"saving_{t}" for t in plan.tasks] + ["saving_overall"]
    outs += [f"detection_median_{n}" for n in plan.names] + ["change_latency_median"]
    ncol = 4
    nrow = -(-len(outs) // ncol)
    with figure_style():
        fig, axes = plt.subplots(nrow, ncol, figsize=(7.2, 1.9 * nrow), squeeze=False)
        for ax, output in zip(axes.flat, outs, strict=False):
            y = samples[output].to_numpy(float)
            y = y[np.isfinite(y)]
            scale = 100.0 if output.startswith("saving") else 1.0
            ax.hist(y * scale, bins=15, color=COLORS[0], alpha=0.8)
            paper = _paper_value(output)
            if paper is not None:
                ax.axvline(paper * scale, color=COLORS[3], linestyle="--", label="paper")
                ax.legend(loc="upper right", frameon=False)
            label = output.removeprefix("saving_").removeprefix("detection_median_")
            ax.set_title(task_label(label) if output.startswith("saving") else output)
            ax.set_xlabel("saving (%)" if scale == 100.0 else "frames")
        for ax in list(axes.flat)[len(outs) :]:
            ax.set_visible(False)
        fig.tight_layout()
        save_figure(fig, stem, mark="simulated subjects: prior predictive")


def _fig_indices(plan: SensitivityPlan, indices: pd.DataFrame, stem: Path) -> None:
    import matplotlib.pyplot as plt

    outs = ["saving_overall", "saving_paired_overall"]
    outs += [f"detection_median_{n}" for n in plan.names]
    with figure_style():
        ncol = 2
        nrow = -(-len(outs) // ncol)
        fig, axes = plt.subplots(nrow, ncol, figsize=(7.2, 2.6 * nrow), squeeze=False)
        for ax in list(axes.flat)[len(outs) :]:
            ax.set_visible(False)
        for ax, output in zip(axes.flat, outs, strict=False):
            g = _ranked(indices, output).head(8)[::-1]
            if g.empty:
                ax.set_visible(False)
                continue
            if plan.spec.method == "morris":
                # one unit with the table: percentage points of saving (frames for detection)
                scale, unit = _index_unit(output)
                ax.barh(g["parameter"], scale * g["mu_star"], xerr=scale * g["mu_star_conf"],
                        color=COLORS[0])  # fmt: skip
                ax.set_xlabel(f"Morris μ* ({unit})")
            else:
                ax.barh(g["parameter"], g["ST"], xerr=g["ST_conf"], color=COLORS[0], label="ST")
                ax.barh(g["parameter"], g["S1"], color=COLORS[1], label="S1", height=0.4)
                ax.set_xlabel("Sobol index")
                ax.legend(frameon=False)
            ax.set_title(output, fontsize=7)
            ax.tick_params(axis="y", labelsize=5.5)
        fig.tight_layout()
        save_figure(fig, stem, mark="simulated subjects")


def _fig_scatter(
    plan: SensitivityPlan, samples: pd.DataFrame, indices: pd.DataFrame, stem: Path
) -> list[str]:
    import matplotlib.pyplot as plt

    top = list(_ranked(indices, "saving_paired_overall").head(3)["parameter"])
    with figure_style():
        fig, axes = plt.subplots(1, max(1, len(top)), figsize=(7.2, 2.4), squeeze=False)
        for ax, name in zip(axes.flat, top, strict=False):
            ax.scatter(samples[name], 100 * samples["saving_paired_overall"], s=6, color=COLORS[0])
            ax.set_xlabel(name)
            ax.set_ylabel("paired overall saving (%)")
        fig.tight_layout()
        save_figure(fig, stem, mark="simulated subjects")
    return top


def _pct(v: float | None) -> str:
    return "—" if v is None or not math.isfinite(v) else f"{100 * v:.1f} %"


def _index_unit(output: str) -> tuple[float, str]:
    """The factor and unit Morris μ* and σ of ``output`` are shown in, in the table and the
    plot alike: a saving (a fraction in the samples) in percentage points of saving, detection
    in control frames; both per unit step of the parameter's prior quantile."""
    if output.startswith("saving"):
        return 100.0, "percentage points of saving"
    return 1.0, "frames"


def _where_paper(o: Mapping[str, Any], n: int) -> str | None:
    """Where the paper's value falls among the samples, in words (None: not reported)."""
    p = o.get("paper_percentile")
    if p is None or o.get("paper") is None:
        return None
    value = f"the paper's {_pct(o['paper'])}"
    if p >= 100.0:
        return f"{value} is above every one of the {n} samples"
    if p <= 0.0:
        return f"{value} is below every one of the {n} samples"
    return f"{value} sits at the {p:.0f}th percentile of the {n} samples"


def _in_words(
    plan: SensitivityPlan, summary: Mapping[str, Any], indices: pd.DataFrame
) -> list[Block]:
    """What the analysis says, in sentences generated from its numbers."""
    outs = summary["outputs"]
    sentences = []
    for output, name in (("saving_overall", "overall saving (the paper's estimand)"),
                         ("saving_paired_overall", "paired overall saving")):  # fmt: skip
        o = outs.get(output)
        if not o:
            continue
        q = o["quantiles"]
        text = (
            f"Over the priors, the {name} lies between {_pct(q['5'])} and {_pct(q['95'])} in 90 % "
            f"of the samples (median {_pct(q['50'])})"
        )
        where = _where_paper(o, int(o["n_samples"]))
        top = list(_ranked(indices, output).head(3)["parameter"])
        if where:
            text += f"; {where}"
        if top:
            text += f"; it moves most with {', '.join(top)}"
        sentences.append(text + ".")
    tasks = [
        f"{task_label(t)} ({w})"
        for t in plan.tasks
        if (w := _where_paper(outs.get(f"saving_{t}") or {}, int(summary["n_samples"])))
    ]
    if tasks:
        sentences.append("Per task: " + "; ".join(tasks) + ".")
    conc = [
        f"{c['statement']}: in {100 * c['probability']:.0f} % of the samples"
        for c in summary["conclusions"].values()
    ]
    if conc:
        sentences.append(
            "The paper's qualitative conclusions under the prior: " + "; ".join(conc) + "."
        )
    return [Heading(2, "What this says"), Paragraph(" ".join(sentences))] if sentences else []


def _blocks(
    plan: SensitivityPlan, summary: Mapping[str, Any], indices: pd.DataFrame, top: Sequence[str]
) -> list[Block]:
    spec = plan.spec
    outs = summary["outputs"]
    design = (
        f"Morris screening, {spec.trajectories} trajectories × {len(spec.priors) + 1} = "
        f"{summary['n_samples']} samples on a {spec.levels}-level grid"
        if spec.method == "morris"
        else f"Sobol (Saltelli) design, N = {spec.sobol_base}: {summary['n_samples']} samples"
    )
    blocks: list[Block] = [
        Heading(1, f"Sensitivity of the synthetic study: {spec.name}"),
        Banner(
            "Simulated subjects. Every number below is what the closed-loop operator model "
            "gives under the priors; it says how much of the study's result is the model's "
            "assumptions, not what people do."
        ),
        Paragraph(
            f"Study {spec.study!r}; {design}; each sample is one replicate of the comparison "
            f"phase: {spec.subjects} simulated subjects × {len(plan.tasks)} tasks × "
            f"{spec.pairs_per_task} pairs (unassisted and assisted runs sharing start pose and "
            "operator streams). The online system (HMM, s_up = 3, s_down = 0.2, window 100) is "
            "the study's. Savings are the paper's estimand on each sample's trials; 'paired' "
            "is the mean of the pairs' savings. Detection: median frames to detection of the "
            "unassisted direct runs (from the trial start) and of the change runs (from the "
            f"change). Mean share of pairs with a time-out: "
            f"{100 * summary['timeout_fraction_mean']:.1f} %."
        ),
    ]
    blocks += _in_words(plan, summary, indices)
    blocks.append(Heading(2, "Prior-predictive distributions"))
    rows = []
    for output, o in outs.items():
        q = o["quantiles"]
        is_saving = output.startswith("saving")
        fmt = _pct if is_saving else (lambda v: "—" if v is None else f"{v:.0f}")
        rows.append(
            [
                output,
                fmt(q["5"]),
                fmt(q["50"]),
                fmt(q["95"]),
                _pct(o["paper"]) if o["paper"] is not None else "not reported",
                "—" if o["paper_percentile"] is None else f"{o['paper_percentile']:.0f}",
            ]
        )
    blocks.append(
        Table(
            ["output", "5 %", "median", "95 %", "paper", "paper's percentile"],
            rows,
            note=f"Paper values: {PAPER_SOURCE}. Percentile: share of samples below the "
            "paper's value (ties count half).",
        )
    )
    blocks.append(
        Figure(
            "figures/prior_predictive.png",
            "Prior-predictive distributions",
            "Histograms over the samples; dashed: the paper's reported value.",
        )
    )
    blocks.append(Heading(2, "Qualitative conclusions"))
    blocks.append(
        Table(
            ["conclusion", "probability under the prior"],
            [[c["statement"], f"{c['probability']:.2f}"] for c in summary["conclusions"].values()],
        )
    )
    blocks.append(Heading(2, "Which parameters matter"))
    key = "mu_star" if spec.method == "morris" else "ST"
    for output in ("saving_overall", "saving_paired_overall"):
        g = _ranked(indices, output).head(5)
        if g.empty:
            continue
        cells = []
        for r in g.itertuples(index=False):
            if spec.method == "morris":
                scale, _ = _index_unit(output)
                cells.append(
                    [r.parameter, f"{scale * r.mu_star:.1f} ± {scale * r.mu_star_conf:.1f}",
                     f"{scale * r.sigma:.1f}"]
                )  # fmt: skip
            else:
                cells.append(
                    [r.parameter, f"{r.S1:.2f} ± {r.S1_conf:.2f}", f"{r.ST:.2f} ± {r.ST_conf:.2f}"]
                )
        unit = _index_unit(output)[1]
        header = (
            ["parameter", f"μ* ({unit})", f"σ ({unit})"]
            if spec.method == "morris"
            else ["parameter", "S1", "ST"]
        )
        per = (
            f" (μ* and σ in {unit} per unit step of the parameter's prior quantile, as in the "
            "figure below)"
            if spec.method == "morris"
            else " (shares of the output's variance)"
        )
        blocks.append(Paragraph(f"{output}: the five largest {key}{per}"))
        blocks.append(Table(header, cells))
    blocks.append(
        Figure(
            "figures/indices.png",
            "Sensitivity indices",
            "The eight most influential parameters per output, with SALib's bootstrap "
            f"{round(100 * spec.confidence)} % intervals"
            + (
                "; μ* in percentage points of saving (frames for detection), the table's unit."
                if spec.method == "morris"
                else "."
            ),
        )
    )
    if top:
        blocks.append(
            Figure(
                "figures/saving_vs_parameters.png",
                "Paired saving against the most influential parameters",
                "One dot per sample: " + ", ".join(top) + ".",
            )
        )
    blocks.append(Heading(2, "Priors"))
    blocks.append(
        Table(
            ["parameter", "prior", "source"],
            [[p.name, f"{p.dist} [{p.low:g}, {p.high:g}]", p.source] for p in spec.priors]
            + [[k, "fixed", v] for k, v in spec.fixed.items()],
        )
    )
    return blocks


def write_sensitivity_report(
    plan: SensitivityPlan, samples: pd.DataFrame, out_dir: str | Path
) -> dict[str, Any]:
    """Write every output of the report (module docstring) into ``out_dir``; returns the
    summary."""
    out = Path(out_dir)
    atomic_write_parquet(contained(out, "samples.parquet"), samples)
    indices = compute_indices(plan, samples)
    atomic_write_text(
        contained(out, "indices.csv"),
        csv_safe_frame(indices).to_csv(index=False, lineterminator="\n", float_format="%.12g"),
    )
    summary = summarise(plan, samples)
    ranked = _ranked(indices, "saving_paired_overall").head(3)
    summary["most_influential"] = {
        o: list(_ranked(indices, o).head(3)["parameter"])
        for o in ("saving_overall", "saving_paired_overall")
    }
    atomic_write_json(contained(out, "summary.json"), json_ready(summary))
    figures = contained(out, "figures")
    _fig_prior_predictive(plan, samples, figures / "prior_predictive")
    _fig_indices(plan, indices, figures / "indices")
    top = (
        _fig_scatter(plan, samples, indices, figures / "saving_vs_parameters")
        if len(ranked)
        else []
    )
    blocks = _blocks(plan, summary, indices, top)
    atomic_write_text(contained(out, "report.md"), to_markdown(blocks))
    atomic_write_text(
        contained(out, "report.html"), to_html(blocks, f"Sensitivity: {plan.spec.name}", out)
    )
    return summary
