"""The figure of one replayed trial: what a researcher looks at to understand it.

Seven stacked panels over time: orientation error to each grasp configuration, the
observations (eq. 1), online state and windowed intention against the true target, the
user's toggle and when scaling was applied, |ω_i| against |ω_new| (eqs. 11–13), the arm's
manipulability (with the damping threshold w0) and the smallest joint-limit margin.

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

if TYPE_CHECKING:
    from preshape.model import GraspConfigurations
    from preshape.replay.master_estimate import MasterEstimate
    from preshape.replay.types import TrialResult

__all__ = ["master_estimate_figure", "omega_i_speed", "target_index_over_time", "trial_figure"]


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


def trial_figure(
    result: TrialResult,
    configurations: GraspConfigurations,
    info: dict[str, Any],
    path: str | os.PathLike[str],
    *,
    w0: float | None = None,
) -> None:
    """Draw the trial's figure to ``path`` (PNG, matplotlib's Agg backend).

    Args:
        result: the replayed trial (status ok).
        configurations: its grasp configurations.
        info: the trial's row of ``trials.parquet`` (target, change, mode, phase).
        path: the output file (written as given; the caller keeps it inside its output dir).
        w0: the damping threshold of the WMRA controller, drawn on the manipulability panel.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    f = result.frames
    t = f["t_s"]
    names = configurations.names
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    quat = np.stack([f[f"gripper_q{c}"] for c in "xyzw"], axis=1)
    desired_q = matrix_to_quat(configurations.desired_rotations)
    truth = target_index_over_time(info, configurations, t)

    fig, axes = plt.subplots(7, 1, figsize=(10, 15), sharex=True, constrained_layout=True)
    ax = axes[0]
    for j, name in enumerate(names):
        err = quat_angle(quat, np.broadcast_to(desired_q[j], quat.shape))
        ax.plot(t, np.degrees(err), color=colors[j % len(colors)], label=name)
    ax.set_ylabel("orientation error (deg)")
    ax.legend(loc="upper right", fontsize="small")
    if info.get("phase") is None:
        kind = "master-only recording" if not info.get("has_arm", True) else "trial"
        ax.set_title(f"{result.trial_id} — {result.replay_mode} replay of a {kind}")
    else:
        ax.set_title(
            f"{result.trial_id} — {result.replay_mode} replay, {info.get('mode')} "
            f"{info.get('phase')} trial, task {info.get('task') or info.get('target')}"
        )

    ax = axes[1]
    for j, name in enumerate(names):
        ax.plot(t, f[f"obs_{j}"], color=colors[j % len(colors)], label=f"z·C ({name})")
    ax.set_ylabel("observation (eq. 1)")
    ax.legend(loc="upper right", fontsize="small")

    ax = axes[2]
    ax.step(t, f["online_state"], where="post", color="0.6", lw=0.8, label="online state")
    ax.step(t, f["intention"], where="post", color="C0", lw=1.6, label="windowed intention")
    if (truth >= 0).any():
        ax.step(t, truth, where="post", color="k", ls="--", lw=1.0, label="true target")
    ax.set_yticks(range(-1, len(names)), ["undecided", *names])
    ax.set_ylabel("state")
    ax.legend(loc="upper right", fontsize="small")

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
    ax.set_yticks([0, 1], ["off", "on"])
    ax.set_ylabel("assistance")
    ax.legend(loc="upper right", fontsize="small")

    ax = axes[4]
    ax.plot(t, np.linalg.norm(_vec(f, "omega_i"), axis=1), color="0.4", label="|ω_i| (master)")
    ax.plot(t, np.linalg.norm(_vec(f, "omega_new"), axis=1), color="C1", label="|ω_new| (sent)")
    ax.set_ylabel("angular speed (rad/s)")
    ax.legend(loc="upper right", fontsize="small")

    ax = axes[5]
    ax.plot(t, f["manipulability"], color="C4", label="w = sqrt(det(J W⁻¹ Jᵀ))")
    if w0 is not None:
        ax.axhline(w0, color="k", ls=":", lw=0.8, label="w0 (damping below)")
    ax.set_ylabel("manipulability")
    ax.legend(loc="upper right", fontsize="small")

    ax = axes[6]
    ax.plot(t, np.degrees(f["min_limit_margin_rad"]), color="C5")
    ax.axhline(0.0, color="k", lw=0.6)
    ax.set_ylabel("min joint-limit margin (deg)")
    ax.set_xlabel("time since trial start (s)")

    fig.savefig(path, dpi=110, metadata={"Software": None})
    plt.close(fig)


def omega_i_speed(t_s: NDArray[np.float64], quat: NDArray[np.float64]) -> NDArray[np.float64]:
    """|ω_i| of a control-clock stream as the engine computes it: eq. 10 between consecutive
    orientations / dt (frame 0 has no increment: 0). The WMRA axis map keeps the norm."""
    R = quat_to_matrix(quat)
    out = np.zeros(len(t_s))
    out[1:] = np.linalg.norm(rotation_increment_rows(R[:-1], R[1:]), axis=1) / np.diff(t_s)
    return out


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
