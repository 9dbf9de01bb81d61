"""Figures written by ``jaxtrack run`` (matplotlib, Agg backend, PNG)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def crawler_velocity_figures(arrays: dict, names: list[str], out: Path) -> list[Path]:
    """Trajectory (true vs encoder odometry), crawler speeds, slip ratios and driving forces of each variant."""
    out = Path(out)
    time = arrays["time"]
    paths = []

    fig, ax = plt.subplots(figsize=(6, 5))
    for name in names:
        pose, odo = arrays[f"{name}/pose"], arrays[f"{name}/odometry"]
        (line,) = ax.plot(pose[:, 0], pose[:, 1], label=f"{name}: true")
        ax.plot(odo[:, 0], odo[:, 1], "--", color=line.get_color(), label=f"{name}: encoder odometry")
    ax.set(xlabel="x [m]", ylabel="y [m]", title="Trajectory: truth vs slip-blind odometry")
    ax.axis("equal")
    ax.legend(fontsize=8)
    paths.append(out / "trajectory.png")
    fig.savefig(paths[-1], dpi=120, bbox_inches="tight")
    plt.close(fig)

    fig, axes = plt.subplots(3, len(names), figsize=(5 * len(names), 8), sharex=True, squeeze=False)
    for column, name in enumerate(names):
        speed_ax, slip_ax, force_ax = axes[:, column]
        crawler = arrays[f"{name}/crawler_speed"]
        velocity = arrays[f"{name}/body_velocity"]
        ground = np.stack([velocity[:, 0] + 0.12 * velocity[:, 2], velocity[:, 0] - 0.12 * velocity[:, 2]], axis=1)
        for side, label in enumerate(("right", "left")):
            speed_ax.plot(time, arrays[f"{name}/reference_speed"][:, side], ":", label=f"{label} reference")
            speed_ax.plot(time, crawler[:, side], label=f"{label} crawler")
            speed_ax.plot(time, ground[:, side], "--", label=f"{label} ground")
            slip_ax.plot(time, arrays[f"{name}/slip_ratio"][:, side], label=label)
            force_ax.plot(time, arrays[f"{name}/driving_force"][:, side], label=label)
        speed_ax.set(ylabel="speed [m/s]", title=name)
        slip_ax.set(ylabel="slip ratio λ [-]")
        force_ax.set(ylabel="driving force [N]", xlabel="time [s]")
        for ax in (speed_ax, slip_ax, force_ax):
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7)
    paths.append(out / "crawlers.png")
    fig.savefig(paths[-1], dpi=110, bbox_inches="tight")
    plt.close(fig)
    return paths
