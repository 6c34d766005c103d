"""Figures 6–13 of the paper from closed-loop runs (matplotlib, Agg backend)."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from hcdrnn.control import ClosedLoopResult  # noqa: E402


def path_3d(runs: dict[str, ClosedLoopResult], title: str):
    """3-D path of the platform origin: the reference and each controller's."""
    fig = plt.figure(figsize=(6.4, 5.2))
    ax = fig.add_subplot(projection="3d")
    first = next(iter(runs.values()))
    ref = first.pose_ref[0].numpy()
    ax.plot(ref[:, 0], ref[:, 1], ref[:, 2], "k--", lw=2, label="reference")
    for name, res in runs.items():
        y = res.pose[0].numpy()
        ax.plot(y[:, 0], y[:, 1], y[:, 2], lw=1.2, label=name + (" (diverged)" if res.failure else ""))
    ax.set(xlabel="x (m)", ylabel="y (m)", zlabel="z (m)", title=title)
    ax.legend(fontsize=7, loc="upper left")
    return fig


def force_link(runs: dict[str, ClosedLoopResult], title: str, link: int = 1, bounds=(0.0, 16.0)):
    """The force on one link (the paper's control signal figures)."""
    fig, ax = plt.subplots(figsize=(7.5, 3.4))
    for name, res in runs.items():
        ax.plot(res.t.numpy(), res.forces[0, :, link - 1].numpy(), lw=1.1, label=name)
    for b in bounds:
        ax.axhline(b, color="grey", ls=":", lw=1)
    ax.set(xlabel="t (s)", ylabel=f"F{link} (N)", title=title)
    ax.legend(fontsize=7, ncol=2)
    return fig


def tracking_error(runs: dict[str, ClosedLoopResult], title: str, window=None):
    """Tracking error R − Y on x, y, z over time; ``window`` (t0, t1) shades a disturbance."""
    fig, axes = plt.subplots(3, 1, figsize=(7.5, 6.0), sharex=True)
    for name, res in runs.items():
        err = res.error[0].numpy()
        for i, ax in enumerate(axes):
            ax.plot(res.t.numpy(), err[:, i] * 1e3, lw=1.0, label=name)
    for ax, axis in zip(axes, "xyz"):
        ax.set_ylabel(f"e{axis} (mm)")
        if window is not None:
            ax.axvspan(*window, color="orange", alpha=0.15)
    axes[0].set_title(title)
    axes[-1].set_xlabel("t (s)")
    axes[0].legend(fontsize=7, ncol=2)
    return fig


def error_log(runs: dict[str, ClosedLoopResult], title: str, window=None, floor: float = 1e-9):
    """Position error ‖R − Y‖ over x, y, z against time on a log scale, one line per controller (the
    scale that separates controllers whose errors differ by orders of magnitude); ``window`` shades a
    disturbance, errors below ``floor`` m are drawn at it."""
    fig, ax = plt.subplots(figsize=(7.5, 3.8))
    for name, res in runs.items():
        err = res.error[0, :, :3].norm(dim=-1).clamp(min=floor).numpy()
        ax.semilogy(res.t.numpy(), err, lw=1.0, label=name + (" (diverged)" if res.failure else ""))
    if window is not None:
        ax.axvspan(*window, color="orange", alpha=0.15)
    ax.set(xlabel="t (s)", ylabel="‖e‖ over x, y, z (m)", title=title)
    ax.grid(True, which="major", alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    return fig


def disturbance_figure(result: ClosedLoopResult, name: str, window):
    """(a) tracking error and (b) all six forces of one controller under the disturbance (Fig. 13)."""
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(7.5, 5.6), sharex=True)
    t, err = result.t.numpy(), result.error[0].numpy() * 1e3
    for i, axis in enumerate("xyz"):
        ax1.plot(t, err[:, i], label=f"e{axis}")
    ax1.set(ylabel="error (mm)", title=f"(a) tracking error, {name}")
    for i in range(6):
        ax2.plot(t, result.forces[0, :, i].numpy(), lw=1.0, label=f"F{i + 1}")
    ax2.set(xlabel="t (s)", ylabel="force (N)", title="(b) control signal")
    for ax in (ax1, ax2):
        ax.axvspan(*window, color="orange", alpha=0.15)
        ax.legend(fontsize=7, ncol=3)
    return fig
