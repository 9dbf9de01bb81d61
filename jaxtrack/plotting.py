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


def pdw_figures(arrays: dict, names: list[str], out: Path, settle_time: float = 0.0) -> list[Path]:
    """Paper 2's Figs. 8 and 10 for every variant overlaid (``pdw_forces.png``): velocities, PDW steering angle, F_DP,
    F_L (Fig. 8) and the internal force and torque f_in, T_in of eq. (4) (Fig. 10), true values with the force
    sensor's readings faint; and the paths (``trajectory.png``, Fig. 9). A dotted line marks the start of the
    metrics window (``settle_time`` [s]). Angles and lateral forces in the plant's frames (counter-clockwise δ, F_L
    to the left; the paper's φ = −δ and F_L,paper = −F_L); f_in, T_in as in the paper."""
    out = Path(out)
    time = arrays["time"]
    paths = []

    fig, ax = plt.subplots(figsize=(6, 5))
    for name in names:
        pose = arrays[f"{name}/pose"]
        ax.plot(pose[:, 0], pose[:, 1], label=name)
    ax.set(xlabel="X [m] (up the slope)", ylabel="Y [m]", title="Paths of the centre of mass")
    ax.axis("equal")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    paths.append(out / "trajectory.png")
    fig.savefig(paths[-1], dpi=120, bbox_inches="tight")
    plt.close(fig)

    fig, axes = plt.subplots(3, 2, figsize=(12, 10), sharex=True)
    (speed_ax, steer_ax), (pull_ax, lateral_ax), (force_ax, torque_ax) = axes
    for name in names:
        (line,) = speed_ax.plot(time, arrays[f"{name}/body_velocity"][:, 0] * 1e3, label=f"{name}: body v_r")
        color = line.get_color()
        speed_ax.plot(time, arrays[f"{name}/body_reference"][:, 0] * 1e3, ":", color=color, label=f"{name}: v_b command")
        steer_ax.plot(time, arrays[f"{name}/steer_angle"], color=color, label=f"{name}: δ")
        steer_ax.plot(time, arrays[f"{name}/steer_command"], ":", color=color, label=f"{name}: δ command")
        for axis, true_key, measured_key in (
            (pull_ax, "drawbar_pull", "drawbar_pull_measured"),
            (lateral_ax, "lateral_force", "lateral_force_measured"),
            (force_ax, "internal_force", "internal_force_measured"),
            (torque_ax, "internal_torque", "internal_torque_measured"),
        ):
            true_value = arrays[f"{name}/{true_key}"]
            true_value = true_value[:, 2] if true_value.ndim == 2 else true_value
            axis.plot(time, arrays[f"{name}/{measured_key}"], color=color, alpha=0.25, linewidth=0.6)
            axis.plot(time, true_value, color=color, label=f"{name}")
    speed_ax.set(ylabel="speed [mm/s]", title="(a) body velocity")
    steer_ax.set(ylabel="δ [rad]", title="(b) PDW steering angle (counter-clockwise)")
    pull_ax.set(ylabel="F_DP [N]", title="(c) PDW drawbar pull (faint: sensor)")
    lateral_ax.set(ylabel="F_L [N]", title="(d) PDW lateral force, to the left (faint: sensor)")
    force_ax.set(ylabel="f_in [N]", xlabel="time [s]", title="(e) internal force f_in, eq. (4)")
    torque_ax.set(ylabel="T_in [N m]", xlabel="time [s]", title="(f) internal torque T_in, eq. (4)")
    for axis in axes.ravel():
        if settle_time > 0:
            axis.axvline(settle_time, color="k", linestyle=":", linewidth=0.8)
        axis.grid(alpha=0.3)
        axis.legend(fontsize=7)
    paths.append(out / "pdw_forces.png")
    fig.savefig(paths[-1], dpi=100, bbox_inches="tight")
    plt.close(fig)
    return paths
