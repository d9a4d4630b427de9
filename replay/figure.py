"""The figure of one replayed trial: what a researcher looks at to understand it.

Seven stacked panels over time: orientation error to each grasp configuration (with the
tolerance the supervisor accepts), the observations (eq. 1), online state and windowed
intention against the true target, the user's toggle and when scaling was applied, |ω_i|
against |ω_new| (eqs. 11–13; |ω_i| is drawn on top, so where the scaling leaves the command
unchanged both are seen), the arm's manipulability and the smallest joint-limit margin.
Vertical lines across every panel mark the change of intention and the completion.

The manipulability panel shows Yoshikawa's measure sqrt(det(J Jᵀ)) of the arm's pose (J with
translation rows in mm and rotation rows in rad, so the unit is mm³ up to the rad factors):
a property of the pose alone. The controller's damping law uses the *weighted* measure
sqrt(det(J W⁻¹ Jᵀ)) whose joint-limit weights W switch as joints approach their limits, so it
jumps from frame to frame; it is drawn (with the damping threshold w0) only on request.

A second run (``compare``, e.g. the closed-loop re-simulation of the same trial with changed
parameters) is overlaid dashed on every panel. Legends sit to the right of the panels, never on
the curves or the completion lines at the end of the trial; the title (one line or more) has
room of its own above the first panel.

A trial whose master stream was resampled or estimated also gets a figure of the master's
angular speed (:func:`master_estimate_figure`): the recorded samples, slerp and the Kalman
filter and smoother on the control clock (``replay.master_estimate``).
"""

from __future__ import annotations

import os
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from preshape.model import matrix_to_quat, quat_to_matrix, rotation_vector
from preshape.replay.frame_math import quat_angle, rotation_increment_rows
from preshape.text import literal_figure_text

if TYPE_CHECKING:
    from matplotlib.axes import Axes

    from preshape.model import GraspConfigurations
    from preshape.replay.master_estimate import MasterEstimate
    from preshape.replay.types import TrialResult

__all__ = [
    "MANIPULABILITY_UNIT",
    "master_estimate_figure",
    "omega_i_speed",
    "target_index_over_time",
    "trial_figure",
    "unweighted_manipulability",
]

#: the manipulability panel's scale: values are divided by this and labelled with it
MANIPULABILITY_UNIT = 1.0e8


def target_index_over_time(
    info: dict[str, Any], configurations: GraspConfigurations, t_s: NDArray[np.float64]
) -> NDArray[np.int64]:
    """The configuration the user was asked for at each frame (−1 where unknown).

    The trial's ``target`` until ``change_time_s``, ``change_to`` from then on (DESIGN §7).
    """
    names = configurations.names
    target = info.get("target")
    out = np.full(len(t_s), names.index(target) if target in names else -1, dtype=np.int64)
    change_to, change_t = info.get("change_to"), info.get("change_time_s")
    if change_to in names and change_t is not None and np.isfinite(change_t):
        out[t_s >= change_t] = names.index(change_to)
    return out


def _vec(frames: dict[str, np.ndarray], name: str) -> NDArray[np.float64]:
    return np.stack([frames[f"{name}_{c}"] for c in "xyz"], axis=1)


def unweighted_manipulability(
    frames: dict[str, np.ndarray], wmra_table: str = "2014"
) -> NDArray[np.float64]:
    """sqrt(det(J Jᵀ)) of each frame's joint angles (mm units of :mod:`replay.wmra`)."""
    from preshape.replay.wmra import WMRA

    q = np.stack([np.asarray(frames[f"q_{j}"], dtype=np.float64) for j in range(7)], axis=1)
    return np.asarray(WMRA(wmra_table).manipulability(q), dtype=np.float64)


def _errors_deg(
    frames: dict[str, np.ndarray], configurations: GraspConfigurations
) -> NDArray[np.float64]:
    quat = np.stack([frames[f"gripper_q{c}"] for c in "xyzw"], axis=1)
    desired_q = matrix_to_quat(configurations.desired_rotations)
    return np.stack(
        [
            np.degrees(quat_angle(quat, np.broadcast_to(desired_q[j], quat.shape)))
            for j in range(configurations.n)
        ],
        axis=1,
    )


#: the figure's width (in) and the share of it the panels take (legends to their right)
_WIDTH_IN, _PANELS_RIGHT = 12.5, 0.75
#: the height (in) of the seven panels and of one line of the title
_PANELS_IN, _TITLE_LINE_IN = 15.0, 0.24


def _legend(ax: Axes) -> None:
    """The panel's legend outside it, to the right (never over a curve or an event line)."""
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0, fontsize="small")


def _end_time(result: TrialResult, info: dict[str, Any]) -> float | None:
    """When the trial completed: a closed-loop run's own end, else the logged completion."""
    if result.completed is not None:
        return float(result.duration_s) if result.completed else None
    if info.get("completed") and info.get("duration_s") is not None:
        return float(info["duration_s"])
    return None


@literal_figure_text  # names from logs are drawn as written (no mathtext)
def trial_figure(
    result: TrialResult,
    configurations: GraspConfigurations,
    info: dict[str, Any],
    path: str | os.PathLike[str],
    *,
    w0: float | None = None,
    weighted: bool = False,
    tolerance_deg: float | None = None,
    wmra_table: str = "2014",
    compare: TrialResult | None = None,
    compare_label: str = "",
    title: str | None = None,
    mark: str | None = None,
    pdf_path: str | os.PathLike[str] | None = None,
) -> None:
    """Draw the trial's figure to ``path`` (PNG, matplotlib's Agg backend), and to ``pdf_path``
    as a PDF when given (without varying metadata).

    Args:
        result: the replayed trial (status ok).
        configurations: its grasp configurations.
        info: the trial's row of ``trials.parquet`` (target, change, mode, phase, completion).
        path: the output file (written as given; the caller keeps it inside its output dir).
        w0: the damping threshold of the WMRA controller, drawn with the weighted measure.
        weighted: also draw the weighted manipulability the damping law uses.
        tolerance_deg: the orientation error accepted as aligned (a line on the error panel).
        wmra_table: the DH table of the arm (for the unweighted manipulability).
        compare: a second run of the same trial, overlaid dashed (e.g. closed loop).
        compare_label: what the second run is (legend text).
        title: the figure's title (default: trial id, replay mode and trial kind).
        mark: a note in the bottom right corner (e.g. "simulated subjects").
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    f = result.frames
    t = f["t_s"]
    names = configurations.names
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    truth = target_index_over_time(info, configurations, t)
    other = compare.frames if compare is not None and compare.status == "ok" else None
    label_b = compare_label or (compare.replay_mode if compare is not None else "")

    title = title if title is not None else _default_title(result, info)
    # fixed margins: constrained layout re-measures every text of the seven panels several
    # times, most of the figure's cost; the title's lines get their own height above the panels
    title_in = _TITLE_LINE_IN * (title.count("\n") + 1) + 0.15
    height = _PANELS_IN + title_in
    fig, axes = plt.subplots(7, 1, figsize=(_WIDTH_IN, height), sharex=True)
    fig.subplots_adjust(left=0.08, right=_PANELS_RIGHT, top=1.0 - title_in / height,
                        bottom=0.5 / height, hspace=0.12)  # fmt: skip
    fig.suptitle(title, x=0.5 * (0.08 + _PANELS_RIGHT), y=1.0 - 0.06 / height, va="top")
    ax = axes[0]
    err = _errors_deg(f, configurations)
    for j, name in enumerate(names):
        ax.plot(t, err[:, j], color=colors[j % len(colors)], label=name)
    if other is not None:
        err_b = _errors_deg(other, configurations)
        for j, name in enumerate(names):
            ax.plot(other["t_s"], err_b[:, j], color=colors[j % len(colors)], ls="--", lw=0.9,
                    label=f"{name} ({label_b})")  # fmt: skip
    if tolerance_deg is not None:
        ax.axhline(tolerance_deg, color="k", ls=":", lw=0.8, label=f"tolerance {tolerance_deg:g}°")
    ax.set_ylabel("orientation error (deg)")
    _legend(ax)

    ax = axes[1]
    for j, name in enumerate(names):
        ax.plot(t, f[f"obs_{j}"], color=colors[j % len(colors)], label=f"z·C ({name})")
    if other is not None:
        for j, name in enumerate(names):
            ax.plot(other["t_s"], other[f"obs_{j}"], color=colors[j % len(colors)], ls="--",
                    lw=0.9, label=f"z·C ({name}, {label_b})")  # fmt: skip
    ax.set_ylabel("observation (eq. 1)")
    _legend(ax)

    ax = axes[2]
    ax.step(t, f["online_state"], where="post", color="0.6", lw=0.8, label="online state")
    ax.step(t, f["intention"], where="post", color="C0", lw=1.6, label="windowed intention")
    if other is not None:
        ax.step(other["t_s"], other["intention"], where="post", color="C1", lw=1.0, ls="--",
                label=f"windowed intention ({label_b})")  # fmt: skip
    if (truth >= 0).any():
        ax.step(t, truth, where="post", color="k", ls="--", lw=1.0, label="true target")
    ax.set_yticks(range(-1, len(names)), ["undecided", *names])
    ax.set_ylabel("state")
    _legend(ax)

    ax = axes[3]
    ax.step(t, f["assist_enabled"].astype(int), where="post", color="C2", label="toggle on")
    ax.fill_between(
        t,
        0,
        f["assist_active"].astype(float),
        step="post",
        color="C1",
        alpha=0.4,
        label="scaling applied",
    )
    ax.step(t, 0.5 * f["clutch"].astype(int), where="post", color="C3", lw=0.8, label="clutch")
    if other is not None:
        ax.step(other["t_s"], 0.95 * other["assist_active"].astype(float), where="post",
                color="C4", lw=1.0, ls="--", label=f"scaling applied ({label_b})")  # fmt: skip
    ax.set_yticks([0, 1], ["off", "on"])
    ax.set_ylabel("assistance")
    _legend(ax)

    ax = axes[4]
    # |ω_new| first, |ω_i| on top and thinner: where the scaling leaves the command as it is
    # (unassisted, or not applied) the two coincide and both stay visible
    ax.plot(t, np.linalg.norm(_vec(f, "omega_new"), axis=1), color="C1", lw=1.8,
            label="|ω_new| (sent)", zorder=2)  # fmt: skip
    ax.plot(t, np.linalg.norm(_vec(f, "omega_i"), axis=1), color="0.2", lw=0.8,
            label="|ω_i| (master)", zorder=3)  # fmt: skip
    if other is not None:
        ax.plot(other["t_s"], np.linalg.norm(_vec(other, "omega_new"), axis=1), color="C4",
                lw=0.8, ls="--", label=f"|ω_new| ({label_b})", zorder=1)  # fmt: skip
    ax.set_ylabel("angular speed (rad/s)")
    _legend(ax)

    ax = axes[5]
    w = unweighted_manipulability(f, wmra_table) / MANIPULABILITY_UNIT
    ax.plot(t, w, color="C4", label="sqrt(det(J Jᵀ)) of the pose")
    damped = np.asarray(f.get("damping", np.zeros(len(t))), dtype=float) > 0
    if damped.any():
        ax.fill_between(t, 0, float(np.nanmax(w)) if np.isfinite(w).any() else 1.0,
                        where=damped, step="post", color="C3", alpha=0.15, lw=0,
                        label="damping on (weighted w < w0)")  # fmt: skip
    if weighted:
        ax.plot(t, f["manipulability"] / MANIPULABILITY_UNIT, color="0.5", lw=0.6,
                label="weighted sqrt(det(J W⁻¹ Jᵀ)) (damping law)")  # fmt: skip
        if w0 is not None:
            ax.axhline(w0 / MANIPULABILITY_UNIT, color="k", ls=":", lw=0.8,
                       label="w0 (damping below)")  # fmt: skip
    if other is not None:
        w_b = unweighted_manipulability(other, wmra_table) / MANIPULABILITY_UNIT
        ax.plot(other["t_s"], w_b, color="C4", lw=0.9, ls="--",
                label=f"sqrt(det(J Jᵀ)) ({label_b})")  # fmt: skip
    ax.set_ylabel("manipulability\n(10⁸ mm³; J in mm, rad)")
    ax.set_ylim(bottom=0.0)
    _legend(ax)

    ax = axes[6]
    ax.plot(t, np.degrees(f["min_limit_margin_rad"]), color="C5", label="smallest margin")
    if other is not None:
        ax.plot(other["t_s"], np.degrees(other["min_limit_margin_rad"]), color="C5", lw=0.9,
                ls="--", label=f"smallest margin ({label_b})")  # fmt: skip
        _legend(ax)
    ax.axhline(0.0, color="k", lw=0.6)
    ax.set_ylabel("min joint-limit margin (deg)")
    ax.set_xlabel("time since trial start (s)")

    _event_lines(axes, info, _end_time(result, info), compare, label_b)
    if mark:
        fig.text(0.995, 0.002, mark, ha="right", va="bottom", fontsize=7, color="#D55E00",
                 fontstyle="italic")  # fmt: skip
    fig.savefig(path, format="png", dpi=110, metadata={"Software": None})
    if pdf_path is not None:
        pdf_meta = {"Creator": None, "Producer": None, "CreationDate": None}
        fig.savefig(pdf_path, format="pdf", metadata=pdf_meta)
    plt.close(fig)


def _event_lines(
    axes: Any,
    info: dict[str, Any],
    end_s: float | None,
    compare: TrialResult | None,
    label_b: str,
) -> None:
    """Change of intention and completion as vertical lines on every panel (labelled once)."""
    change_t = info.get("change_time_s")
    lines: list[tuple[float, str, str, str]] = []
    if change_t is not None and np.isfinite(change_t):
        lines.append((float(change_t), "#D55E00", "--", "change of intention"))
    if end_s is not None:
        lines.append((end_s, "#009E73", "-", "completed"))
    if compare is not None and compare.completed:
        lines.append((float(compare.duration_s), "#CC79A7", "-.", f"completed ({label_b})"))
    first: Axes = axes[0]
    for x, color, ls, label in lines:
        for k, ax in enumerate(axes):
            ax.axvline(
                x, color=color, ls=ls, lw=0.9, label=label if ax is first and k == 0 else None
            )
    if lines:
        _legend(first)


def _default_title(result: TrialResult, info: dict[str, Any]) -> str:
    """Trial id, replay mode and trial kind (and a set assistance toggle)."""
    if info.get("phase") is None:
        kind = "master-only recording" if not info.get("has_arm", True) else "trial"
        title = f"{result.trial_id} — {result.replay_mode} replay of a {kind}"
    else:
        task = str(info.get("task") or info.get("target"))
        start, sep, final = task.partition("_to_")
        task = f"{start} → {final}" if sep else task
        title = (
            f"{result.trial_id} — {result.replay_mode} replay, {info.get('mode')} "
            f"{info.get('phase')} trial, task {task}"
        )
    if info.get("assist_toggle") is not None:  # --assist-toggle: the input was changed
        title += f"\nassistance toggle set: {info['assist_toggle']}"
    return title


def omega_i_speed(t_s: NDArray[np.float64], quat: NDArray[np.float64]) -> NDArray[np.float64]:
    """|ω_i| of a control-clock stream as the engine computes it: eq. 10 between consecutive
    orientations / dt (frame 0 has no increment: 0). The WMRA axis map keeps the norm."""
    R = quat_to_matrix(quat)
    out = np.zeros(len(t_s))
    out[1:] = np.linalg.norm(rotation_increment_rows(R[:-1], R[1:]), axis=1) / np.diff(t_s)
    return out


@literal_figure_text
def master_estimate_figure(
    t_src: NDArray[np.float64],
    quat_src: NDArray[np.float64],
    estimates: dict[str, MasterEstimate],
    path: str | os.PathLike[str],
    *,
    title: str,
    used: str,
) -> None:
    """The master's angular speed: raw samples, slerp and the estimates (PNG, Agg backend).

    Three panels: |ω_i| over the whole recording; a 0.6 s zoom where slerp and the smoother
    differ most (slerp's steps at every sample boundary against the smoothed curve); and the
    orientation gap of each estimate to slerp (mrad) with the fitted measurement noise r.

    Args:
        t_src: (T,) sample times (s) of the recorded stream.
        quat_src: (T, 4) recorded orientations.
        estimates: estimator name → its estimate on the control clock (``slerp`` among them).
        path: the output file.
        title: the figure's title (the trial).
        used: the estimator the replay used (drawn thicker, named in the legend).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    R_src = quat_to_matrix(quat_src)
    raw_speed = np.linalg.norm(rotation_vector(R_src[:-1], R_src[1:]), axis=1) / np.diff(t_src)
    t_mid = 0.5 * (t_src[:-1] + t_src[1:])
    style = {"slerp": ("0.45", 1.0), "kalman": ("C0", 0.9), "rts": ("C1", 1.4)}
    speeds = {name: omega_i_speed(e.t_s, e.quat) for name, e in estimates.items()}
    slerp = estimates["slerp"]
    t = slerp.t_s
    zoom_half = 0.3
    if "rts" in speeds and t.size > 2:
        centre = float(t[int(np.argmax(np.abs(speeds["rts"] - speeds["slerp"])))])
    else:
        centre = float(t[int(np.argmax(speeds["slerp"]))])
    window = (centre - zoom_half, centre + zoom_half)

    fig, axes = plt.subplots(3, 1, figsize=(10, 10), constrained_layout=True)
    for ax, zoomed in ((axes[0], False), (axes[1], True)):
        ax.plot(
            t_mid, raw_speed, ".", color="k", ms=2.5 if not zoomed else 5, label="recorded samples"
        )
        for name, speed in speeds.items():
            color, lw = style.get(name, ("C2", 1.0))
            label = f"{name} (used)" if name == used else name
            ax.plot(
                t[1:], speed[1:], color=color, lw=lw * (1.6 if name == used else 1.0), label=label
            )
        ax.set_ylabel("|ω_i| (rad/s, eq. 10)")
        if zoomed:
            ax.set_xlim(*window)
            inside = (t >= window[0]) & (t <= window[1])
            top = max(float(np.max(s[inside])) for s in speeds.values()) if inside.any() else 1.0
            ax.set_ylim(0.0, 1.1 * top + 1e-9)
            ax.set_title("zoom: where slerp and the smoother differ most", fontsize="small")
        ax.legend(loc="upper right", fontsize="small")
    axes[0].set_title(title)

    ax = axes[2]
    for name, e in estimates.items():
        if name == "slerp":
            continue
        color, lw = style.get(name, ("C2", 1.0))
        ax.plot(t, 1e3 * quat_angle(e.quat, slerp.quat), color=color, lw=lw, label=name)
        if e.noise is not None and name == "rts":
            ax.axhline(
                1e3 * e.noise.r_rad,
                color="k",
                ls=":",
                lw=0.8,
                label=f"fitted r = {1e3 * e.noise.r_rad:.2f} mrad ({e.noise.model})",
            )
    ax.set_ylabel("orientation gap to slerp (mrad)")
    ax.set_xlabel("time since trial start (s)")
    ax.legend(loc="upper right", fontsize="small")
    fig.savefig(path, dpi=110, metadata={"Software": None})
    plt.close(fig)
