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


def position_figures(arrays: dict, names: list[str], out: Path) -> list[Path]:
    """Figures corresponding to paper 1's Figs. 8–11: trajectory, position response, heading, crawler driving forces
    with references and DFOB estimates, and the equivalent lateral disturbance with the virtual-turning rate."""
    out = Path(out)
    time = arrays["time"]
    paths = []
    fig, ax = plt.subplots(figsize=(6, 5))
    for name in names:
        pose, command, response = arrays[f"{name}/pose"], arrays[f"{name}/command"], arrays[f"{name}/response"]
        (line,) = ax.plot(pose[:, 0], pose[:, 1], label=f"{name}: true")
        ax.plot(response[:, 0], response[:, 1], "--", color=line.get_color(), label=f"{name}: response x^res")
    ax.plot(command[:, 0], command[:, 1], "k:", label="command")
    ax.set(xlabel="x [m]", ylabel="y [m]", title="Trajectory")
    ax.axis("equal")
    ax.legend(fontsize=8)
    paths.append(out / "trajectory.png")
    fig.savefig(paths[-1], dpi=120, bbox_inches="tight")
    plt.close(fig)

    fig, axes = plt.subplots(5, len(names), figsize=(5 * len(names), 13), sharex=True, squeeze=False)
    for column, name in enumerate(names):
        pose, command = arrays[f"{name}/pose"], arrays[f"{name}/command"]
        response = arrays[f"{name}/response"]
        position_ax, heading_ax, force_ax, lateral_ax, speed_ax = axes[:, column]
        for axis, label in ((0, "x"), (1, "y")):
            (line,) = position_ax.plot(time, pose[:, axis], label=f"{label} true")
            position_ax.plot(time, command[:, axis], ":", color=line.get_color(), label=f"{label} command")
        position_ax.set(ylabel="position [m]", title=name)
        heading_ax.plot(time, pose[:, 2], label="φ true")
        heading_ax.plot(time, response[:, 2], "--", label="φ estimated")
        heading_ax.plot(time, command[:, 2], ":", label="φ command")
        heading_ax.set(ylabel="heading [rad]")
        force = arrays[f"{name}/driving_force"]
        for side, label in enumerate(("right", "left")):
            (line,) = force_ax.plot(time, force[:, side], label=f"F_dr {label}")
            force_ax.plot(time, arrays[f"{name}/force_reference"][:, side], ":", color=line.get_color(),
                          label=f"F_ref {label}")
        force_ax.set(ylabel="driving force [N]")
        lateral_ax.plot(time, arrays[f"{name}/lateral_disturbance"], label="equivalent lateral disturbance [m/s²]")
        lateral_ax.plot(time, arrays[f"{name}/virtual_turning_rate"], label="φ̇_vt^ref [rad/s]")
        lateral_ax.set(ylabel="lateral")
        speed_ax.plot(time, arrays[f"{name}/body_velocity"][:, 0], label="v_x true")
        speed_ax.plot(time, arrays[f"{name}/velocity_estimate"], label="v̂_x TVNN")
        speed_ax.plot(time, arrays[f"{name}/naive_velocity"], ":", label="R(θ̇_r+θ̇_l)/2")
        speed_ax.set(ylabel="speed [m/s]", xlabel="time [s]")
        for axis in axes[:, column]:
            axis.grid(alpha=0.3)
            axis.legend(fontsize=7)
    paths.append(out / "response.png")
    fig.savefig(paths[-1], dpi=100, bbox_inches="tight")
    plt.close(fig)
    return paths
