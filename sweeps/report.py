"""The report of a parameter sweep: figures and a markdown summary from its results Parquet.

Reads a sweep output directory (``sweep.json``, ``points.json``, ``results/part-*.parquet``, as
written by ``preshape sweep``) and writes ``reports/sweeps/<name>/``:

- ``figures/saving_heatmap.png``: mean saving over (s_up, s_down) (closed loop), or median
  frames to detection (open loop, where no unassisted twin exists);
- ``figures/detection_latency.png``: median frames to detection against the window length,
  one line per A's diagonal;
- ``figures/tradeoff.png``: mean saving against time with assistance toward a wrong
  configuration, one dot per point;
- ``tables/points.csv`` (every point's estimates) and ``report.md`` (the best settings with
  bootstrap CIs, the estimands, and what was swept).

The paper's setting (s_up = 3, s_down = 0.2, A_ii = 0.9, W = 100; paper §III–IV) is marked on
every figure, whether or not the sweep contains it.

Estimands (per point, over its ``ok`` trials):
- saving = (mean unassisted − mean assisted completion time) / mean unassisted, the assisted and
  unassisted runs being the same simulated subjects and trial seeds (DESIGN §7's definition,
  pooled over the point's trials);
- frames to detection: median over trials, never-detected trials counting as +∞
  (right-censored: the median is +∞ when half or more were never detected);
- wrong-assistance time: mean seconds per trial with assistance on toward a configuration other
  than the one asked for.
CIs are 95 % percentile bootstrap intervals resampling simulated subjects (closed loop) or
trials (open loop), 2000 resamples, a fixed seed (the report is deterministic).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import matplotlib
import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

matplotlib.use("Agg")  # files only, never a window: before pyplot is imported

import matplotlib.pyplot as plt
from matplotlib import ticker
from numpy.typing import ArrayLike

from preshape.io import atomic_path, atomic_write_text, contained
from preshape.sweeps.errors import SweepError
from preshape.text import csv_safe_frame, for_markdown, literal_figure_text

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

__all__ = ["bootstrap_saving", "point_estimates", "read_sweep", "write_sweep_report"]

N_BOOT = 2000
#: tick values of the log axes of a random sweep's map
_NICE = (0.05, 0.1, 0.2, 0.3, 0.5, 1.0, 1.5, 2.0, 3.0, 5.0, 8.0, 10.0)
BOOT_SEED = 20140101
PAPER_FALLBACK: dict[str, Any] = {
    "s_up": 3.0,
    "s_down": 0.2,
    "scaling_mode": "paper",
    "transmat_diagonal": 0.9,
    "window": 100,
    "rule": "majority",
    "decoder": "viterbi",
}


def _mark_paper(
    ax: Axes,
    x: ArrayLike,
    y: ArrayLike,
    *,
    ms: float = 16,
    mew: float | None = None,
    label: str = "paper's setting (this run's value at it)",
) -> None:
    """The paper's setting (s_up = 3, s_down = 0.2, W = 100, A_ii = 0.9): one open star.

    The star marks where the paper's *parameters* sit; its value is this sweep's result there,
    not a number the paper reported (the label says so)."""
    style: dict[str, Any] = {"marker": "*", "ms": ms, "mfc": "none", "mec": "k", "ls": "none"}
    if mew is not None:
        style["mew"] = mew
    ax.plot(x, y, label=label, **style)


def read_sweep(sweep_dir: str | Path) -> tuple[dict[str, Any], pd.DataFrame, pd.DataFrame]:
    """Read a sweep output directory.

    Returns:
        The ``sweep.json`` manifest, the points (one row per point: ``point_hash``, its
        parameters and ``population.<field>`` overrides) and the result rows of those points.

    Raises:
        SweepError: the manifest or a results file is missing or unreadable.
    """
    d = Path(sweep_dir)
    try:
        sweep = json.loads((d / "sweep.json").read_text(encoding="utf-8"))
        points = json.loads((d / "points.json").read_text(encoding="utf-8"))
    except FileNotFoundError as exc:
        raise SweepError(f"{d}: not a sweep output directory ({exc.filename} missing)") from exc
    except (OSError, json.JSONDecodeError) as exc:
        raise SweepError(f"{d}: unreadable sweep manifest ({exc})") from exc
    prow = []
    for p in points:
        row = {"point_hash": p["hash"], "point_index": p["index"], **p["params"]}
        row.update({f"population.{k}": v for k, v in p["population"].items()})
        prow.append(row)
    pts = pd.DataFrame(prow)
    files = sorted((d / "results").glob("part-*.parquet"))
    tables = []
    for f in files:
        try:
            tables.append(pq.read_table(f))
        except (OSError, pa.ArrowException) as exc:
            raise SweepError(f"{f}: unreadable results file ({exc})") from exc
    if not tables:
        raise SweepError(f"{d / 'results'}: no results yet (run `preshape sweep` first)")
    res = pa.concat_tables(tables).to_pandas()
    res = res[res["point_hash"].isin(set(pts["point_hash"]))]
    res = res.sort_values(["point_hash", "trial"], kind="stable").reset_index(drop=True)
    return sweep, pts, res


def bootstrap_saving(
    assisted: np.ndarray,
    unassisted: np.ndarray,
    clusters: np.ndarray,
    *,
    n_boot: int = N_BOOT,
    seed: int = BOOT_SEED,
) -> tuple[float, float, float]:
    """Saving (ratio of means) and its 95 % percentile bootstrap CI, resampling clusters.

    Args:
        assisted: completion times of the assisted runs.
        unassisted: completion times of the same trials unassisted.
        clusters: the resampling unit of each trial (simulated subject, or the trial itself).

    Returns:
        (saving, low, high); NaNs when there is no trial.
    """
    if len(assisted) == 0:
        return math.nan, math.nan, math.nan
    ids, inv = np.unique(clusters, return_inverse=True)
    k = len(ids)
    sa = np.bincount(inv, weights=assisted, minlength=k)
    su = np.bincount(inv, weights=unassisted, minlength=k)
    estimate = 1.0 - sa.sum() / su.sum()
    rng = np.random.default_rng(seed)
    draw = rng.integers(0, k, size=(n_boot, k))
    boot = 1.0 - sa[draw].sum(axis=1) / su[draw].sum(axis=1)
    low, high = np.quantile(boot, [0.025, 0.975])
    return float(estimate), float(low), float(high)


def _median_censored(frames: np.ndarray, detected: np.ndarray) -> float:
    if len(frames) == 0:
        return math.nan
    x = np.where(detected, frames.astype(np.float64), np.inf)
    x.sort()
    n = len(x)
    mid = x[(n - 1) // 2] if n % 2 else 0.5 * (x[n // 2 - 1] + x[n // 2])
    return float(mid)


def point_estimates(sweep: Mapping[str, Any], pts: pd.DataFrame, res: pd.DataFrame) -> pd.DataFrame:
    """One row per point: its parameters and estimates with CIs (see the module docstring)."""
    rows = []
    closed = sweep.get("kind") == "closed-loop"
    for h, g in res.groupby("point_hash", sort=False):
        ok = g[g["status"] == "ok"]
        row: dict[str, Any] = {
            "point_hash": h,
            "n_trials": len(g),
            "n_failed": int((g["status"] != "ok").sum()),
        }
        cluster = ok["subject"].to_numpy() if closed else ok["trial"].to_numpy()
        if closed:
            s, lo, hi = bootstrap_saving(
                ok["duration_assisted_s"].to_numpy(float),
                ok["duration_unassisted_s"].to_numpy(float),
                cluster,
            )
            row.update(saving=s, saving_low=lo, saving_high=hi)
            row["mean_assisted_s"] = float(ok["duration_assisted_s"].mean())
            row["mean_unassisted_s"] = float(ok["duration_unassisted_s"].mean())
            row["completed_assisted"] = float(ok["completed_assisted"].astype(float).mean())
            row["overshoot_rad"] = float(ok["overshoot_rad"].mean())
            row["toggles"] = float(ok["toggles"].mean())
        row["wrong_assist_s"] = float(ok["wrong_assist_s"].mean())
        row["median_frames_to_detection"] = _median_censored(
            ok["frames_to_detection"].fillna(-1).to_numpy(),
            ok["detected"].fillna(False).to_numpy(bool),
        )
        row["detected"] = float(ok["detected"].fillna(False).astype(float).mean())
        row["false_switches"] = float(ok["false_switches"].mean())
        rows.append(row)
    est = pd.DataFrame(rows)
    return pts.merge(est, on="point_hash", how="inner").sort_values(
        "point_index", ignore_index=True
    )


def _paper(sweep: Mapping[str, Any]) -> dict[str, Any]:
    return dict(sweep.get("paper_setting") or PAPER_FALLBACK)


def _slice_at_paper(
    est: pd.DataFrame, keep: list[str], paper: Mapping[str, Any]
) -> tuple[pd.DataFrame, str]:
    """Rows whose parameters other than ``keep`` are at the paper's values, if any exist."""
    others = [c for c in paper if c in est.columns and c not in keep and est[c].nunique() > 1]
    pop = [
        c for c in est.columns if c.startswith("population.") and est[c].nunique(dropna=False) > 1
    ]
    tail = f"; averaged over {', '.join(pop)}" if pop else ""
    if not others:
        return est, "no other parameter varies" + tail
    mask = np.ones(len(est), dtype=bool)
    for c in others:
        mask &= (est[c] == paper[c]).to_numpy()
    if mask.any():
        return est[mask], "other parameters at the paper's values" + tail
    return est, f"averaged over {', '.join(others + pop)}"


def _frac_index(values: list[float], x: float) -> float:
    """Position of ``x`` on a categorical axis of sorted ``values`` (interpolated, clipped)."""
    return float(np.interp(x, values, np.arange(len(values)))) if len(values) > 1 else 0.0


def _savefig(fig: Figure, path: Path) -> None:
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, format="png", dpi=120, metadata={"Software": None})


@literal_figure_text  # names from logs are drawn as written (no mathtext)
def _heatmap(est: pd.DataFrame, sweep: Mapping[str, Any], path: Path) -> str:
    paper = _paper(sweep)
    closed = sweep.get("kind") == "closed-loop"
    metric = "saving" if closed else "median_frames_to_detection"
    if sweep.get("sampling") == "random":
        return _scatter_map(est, sweep, path, metric)
    sub, how = _slice_at_paper(est, ["s_up", "s_down"], paper)
    cell = sub.groupby(["s_up", "s_down"])[metric].mean().unstack("s_down")
    ups, downs = list(cell.index), list(cell.columns)
    fig, ax = plt.subplots(figsize=(1.2 + 0.9 * len(downs), 1.2 + 0.7 * len(ups)))
    data = cell.to_numpy(dtype=float) * (100.0 if closed else 1.0)
    finite = data[np.isfinite(data)]
    vmax = float(np.max(np.abs(finite))) if closed and finite.size else None
    im = ax.imshow(
        data,
        origin="lower",
        aspect="auto",
        cmap="RdBu" if closed else "viridis_r",
        vmin=-vmax if vmax else None,
        vmax=vmax,
    )
    for i in range(len(ups)):
        for j in range(len(downs)):
            v = data[i, j]
            ax.text(j, i, "∞" if np.isinf(v) else f"{v:.0f}", ha="center", va="center", fontsize=8)
    ax.set_xticks(range(len(downs)), [f"{d:g}" for d in downs])
    ax.set_yticks(range(len(ups)), [f"{u:g}" for u in ups])
    ax.set_xlabel("s_down (eq. 12)")
    ax.set_ylabel("s_up (eq. 12)")
    px, py = _frac_index(downs, paper["s_down"]), _frac_index(ups, paper["s_up"])
    _mark_paper(ax, px, py, mew=1.5)
    ax.legend(loc="upper right", fontsize=7)
    label = "mean saving (%)" if closed else "median frames to detection"
    fig.colorbar(im, ax=ax, label=label)
    ax.set_title(f"{label}\n({how})", fontsize=9)
    fig.tight_layout()
    _savefig(fig, path)
    plt.close(fig)
    return how


@literal_figure_text
def _scatter_map(est: pd.DataFrame, sweep: Mapping[str, Any], path: Path, metric: str) -> str:
    """The heat map of a random sweep: one dot per point at its (s_down, s_up), coloured."""
    paper = _paper(sweep)
    closed = metric == "saving"
    values = est[metric].to_numpy(float) * (100.0 if closed else 1.0)
    finite = values[np.isfinite(values)]
    vmax = float(np.max(np.abs(finite))) if closed and finite.size else None
    fig, ax = plt.subplots(figsize=(5.5, 4.2))
    sc = ax.scatter(
        est["s_down"],
        est["s_up"],
        c=values,
        s=40,
        cmap="RdBu" if closed else "viridis_r",
        vmin=-vmax if vmax else None,
        vmax=vmax,
        edgecolors="k",
        linewidths=0.3,
    )
    _mark_paper(ax, paper["s_down"], paper["s_up"])
    for axis, name in ((ax.xaxis, "s_down"), (ax.yaxis, "s_up")):
        (ax.set_xscale if name == "s_down" else ax.set_yscale)("log")
        lo, hi = float(np.nanmin(est[name])), float(np.nanmax(est[name]))
        lo, hi = min(lo, paper[name]), max(hi, paper[name])
        axis.set_major_locator(ticker.FixedLocator([v for v in _NICE if lo / 1.2 <= v <= hi * 1.2]))
        axis.set_major_formatter(ticker.FuncFormatter(lambda v, _: f"{v:g}"))
        axis.set_minor_formatter(ticker.NullFormatter())
    ax.set_xlabel("s_down (eq. 12)")
    ax.set_ylabel("s_up (eq. 12)")
    ax.legend(loc="upper right", fontsize=7)
    label = "mean saving (%)" if closed else "median frames to detection"
    fig.colorbar(sc, ax=ax, label=label)
    how = "one dot per random point, every other parameter as sampled"
    ax.set_title(f"{label}\n({how})", fontsize=9)
    fig.tight_layout()
    _savefig(fig, path)
    plt.close(fig)
    return how


@literal_figure_text
def _latency(est: pd.DataFrame, sweep: Mapping[str, Any], path: Path) -> str:
    paper = _paper(sweep)
    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    if sweep.get("sampling") == "random":
        sub, how = est, "one dot per random point, coloured by A_ii"
        sc = ax.scatter(
            sub["window"],
            sub["median_frames_to_detection"],
            c=sub["transmat_diagonal"],
            s=30,
            cmap="viridis",
        )
        fig.colorbar(sc, ax=ax, label="A_ii (eq. 6)")
    else:
        sub, how = _slice_at_paper(est, ["window", "transmat_diagonal"], paper)
        for a, g in sub.groupby("transmat_diagonal"):
            line = g.groupby("window")["median_frames_to_detection"].mean()
            ax.plot(line.index, line.to_numpy(), marker="o", label=f"A_ii = {a:g}")
    ref = sub[
        (sub["window"] == paper["window"])
        & (sub["transmat_diagonal"] == paper["transmat_diagonal"])
    ]
    y = float(ref["median_frames_to_detection"].mean()) if len(ref) else math.nan
    if math.isfinite(y):
        _mark_paper(ax, paper["window"], y)
    else:
        ax.axvline(
            paper["window"], color="k", ls=":", label="paper's setting (W = 100, A_ii = 0.9)"
        )
    ax.set_xlabel("window length W (frames)")
    ax.set_ylabel("median frames to detection\n(∞ when half never detected: not drawn)")
    ax.set_title(f"detection latency ({how})", fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    _savefig(fig, path)
    plt.close(fig)
    return how


@literal_figure_text
def _tradeoff(est: pd.DataFrame, sweep: Mapping[str, Any], path: Path) -> None:
    closed = sweep.get("kind") == "closed-loop"
    ycol = "saving" if closed else "median_frames_to_detection"
    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    y = est[ycol].to_numpy(float) * (100.0 if closed else 1.0)
    ax.scatter(est["wrong_assist_s"], y, s=18, c="tab:blue", alpha=0.7, label="points")
    if closed:
        ax.errorbar(
            est["wrong_assist_s"],
            y,
            yerr=[
                100 * (est["saving"] - est["saving_low"]),
                100 * (est["saving_high"] - est["saving"]),
            ],
            fmt="none",
            ecolor="tab:blue",
            alpha=0.3,
            lw=0.8,
        )
    is_paper = _is_paper(est, _paper(sweep))
    if is_paper.any():
        _mark_paper(ax, est.loc[is_paper, "wrong_assist_s"], y[is_paper.to_numpy()])
    else:
        _mark_paper(ax, [], [], ms=12, label="paper's setting (not in this sweep)")
    ax.set_xlabel("assistance toward a wrong configuration (s per trial)")
    ax.set_ylabel("mean saving (%) [95% bootstrap CI]" if closed else "median frames to detection")
    ax.set_title(
        "saving vs wrong assistance" if closed else "latency vs wrong assistance", fontsize=9
    )
    ax.legend(fontsize=7)
    fig.tight_layout()
    _savefig(fig, path)
    plt.close(fig)


def _is_paper(est: pd.DataFrame, paper: Mapping[str, Any]) -> pd.Series:
    mask = pd.Series(True, index=est.index)
    for k, v in paper.items():
        if k in est.columns and k != "filter_threshold":
            mask &= est[k] == v
    pop = [c for c in est.columns if c.startswith("population.")]
    for c in pop:  # a factor of 1 is the study's own population
        mask &= est[c].isna() | (est[c] == 1.0)
    return mask


def _param_columns(est: pd.DataFrame) -> list[str]:
    cols = [c for c in PAPER_FALLBACK if c in est.columns]
    cols += ["filter_threshold"] if "filter_threshold" in est.columns else []
    cols += sorted(c for c in est.columns if c.startswith("population."))
    return cols


def _md(value: object) -> str:
    """A value from the spec or the tables (a study name, a parameter) as literal Markdown."""
    return for_markdown(str(value), line_start=False)


def _markdown(sweep: Mapping[str, Any], est: pd.DataFrame, hows: Mapping[str, str]) -> str:
    closed = sweep.get("kind") == "closed-loop"
    params = _param_columns(est)
    varied = [c for c in params if est[c].nunique(dropna=False) > 1]
    key = "saving" if closed else "median_frames_to_detection"
    ranked = est.sort_values(key, ascending=not closed, kind="stable")
    top = ranked.head(10)
    paper_rows = est[_is_paper(est, _paper(sweep))]
    lines = [
        f"# Sweep `{sweep['name']}`",
        "",
        f"- kind: **{sweep['kind']}**"
        + (
            " (labelled counterfactual: logged master inputs, the user could not react)"
            if not closed
            else " (synthetic operators react to the assisted arm)"
        ),
        f"- source: {_md(sweep.get('study') or sweep.get('tables'))}; seed {sweep['seed']}",
        f"- points: {len(est)}; trials per point: {sweep['trials_per_point']}"
        + (
            f" ({sweep['subjects']} simulated subjects × {sweep['trials_per_subject']} trials)"
            if closed
            else ""
        ),
        f"- failed trials: {int(est['n_failed'].sum())}",
        f"- swept: {_md(', '.join(varied)) if varied else 'nothing (one point)'}",
        "",
        "## Estimands",
        "",
        "- saving = (mean unassisted − mean assisted completion time) / mean unassisted, over "
        "the point's trials; the unassisted runs are the same simulated subjects with the same "
        "trial seeds (common random numbers)."
        if closed
        else "- no saving in open loop: the logged user could not react to other settings.",
        "- completion times include trials that timed out, at the time-out (the share completed "
        "is shown): a time-out under assistance counts against it."
        if closed
        else "- trials are the recorded ones of the selected phases, in trial-id order.",
        "- frames to detection: from trial start to the first frame whose windowed intention is "
        "the configuration asked for; never detected = right-censored (∞ in the median).",
        "- wrong-assistance time: seconds per trial with assistance on toward a configuration "
        "other than the one asked for; false switches: changes of the windowed intention to such "
        "a configuration.",
        "- CIs: 95 % percentile bootstrap, "
        + ("resampling simulated subjects" if closed else "resampling trials")
        + f", {N_BOOT} resamples.",
        "",
        "## Best settings"
        + (" (by mean saving)" if closed else " (by median frames to detection)"),
        "",
    ]
    cols = varied or params[:2]
    head = [_md(c).replace("|", "\\|") for c in cols]
    if closed:
        head += [
            "saving % [95% CI]",
            "assisted s",
            "unassisted s",
            "completed (assisted)",
            "wrong assist s",
            "overshoot rad",
        ]
    head += ["median frames to det.", "detected", "false switches"]
    lines.append("| " + " | ".join(head) + " |")
    lines.append("|" + "---|" * len(head))

    def fmt_row(r: pd.Series, mark: str = "") -> str:
        cells = [f"{r[c]:g}" if isinstance(r[c], float) else _md(r[c]).replace("|", "\\|")
                 for c in cols]  # fmt: skip
        if mark:
            cells[0] = f"{cells[0]} {mark}"
        if closed:
            cells += [
                f"{100 * r['saving']:.1f} "
                f"[{100 * r['saving_low']:.1f}, {100 * r['saving_high']:.1f}]",
                f"{r['mean_assisted_s']:.2f}",
                f"{r['mean_unassisted_s']:.2f}",
                f"{100 * r['completed_assisted']:.0f} %",
                f"{r['wrong_assist_s']:.2f}",
                f"{r['overshoot_rad']:.3f}",
            ]
        cells += [
            f"{r['median_frames_to_detection']:g}",
            f"{100 * r['detected']:.0f} %",
            f"{r['false_switches']:.2f}",
        ]
        return "| " + " | ".join(cells) + " |"

    lines += [fmt_row(r) for _, r in top.iterrows()]
    lines += ["", "The paper's setting (s_up = 3, s_down = 0.2, A_ii = 0.9, W = 100, Viterbi):", ""]
    if len(paper_rows):
        lines.append("| " + " | ".join(head) + " |")
        lines.append("|" + "---|" * len(head))
        lines += [fmt_row(r, "(paper)") for _, r in paper_rows.iterrows()]
    else:
        lines.append("not among this sweep's points (marked on the figures by its location).")
    lines += [
        "",
        "## Figures",
        "",
        f"![heat map](figures/saving_heatmap.png) — {_md(hows['heatmap'])}",
        "",
        f"![detection latency](figures/detection_latency.png) — {_md(hows['latency'])}",
        "",
        "![trade-off](figures/tradeoff.png)",
        "",
        "Every point's estimates: `tables/points.csv`.",
        "",
    ]
    return "\n".join(lines)


def write_sweep_report(sweep_dir: str | Path, out_dir: str | Path) -> Path:
    """Write the figures, ``tables/points.csv`` and ``report.md`` of a sweep; return report.md.

    Raises:
        SweepError: the sweep directory has no readable results.
    """
    sweep, pts, res = read_sweep(sweep_dir)
    est = point_estimates(sweep, pts, res)
    if est.empty:
        raise SweepError(f"{sweep_dir}: no result rows for the sweep's points")
    out = Path(out_dir)
    hows = {
        "heatmap": _heatmap(est, sweep, contained(out, "figures", "saving_heatmap.png")),
        "latency": _latency(est, sweep, contained(out, "figures", "detection_latency.png")),
    }
    _tradeoff(est, sweep, contained(out, "figures", "tradeoff.png"))
    csv_path = contained(out, "tables", "points.csv")
    with atomic_path(csv_path, suffix=".csv") as tmp:
        csv_safe_frame(est).to_csv(tmp, index=False, float_format="%.6g")
    report = contained(out, "report.md")
    atomic_write_text(report, _markdown(sweep, est, hows))
    return report
