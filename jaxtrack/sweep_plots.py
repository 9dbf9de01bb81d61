"""Figures of a sweep (matplotlib, Agg backend, PNG), written by ``jaxtrack sweep``.

* ``histograms.png``: the distribution of each metric over the rollouts that did not diverge;
* ``vs_PARAMETER.png`` (one per swept parameter): each metric against that parameter, one dot per rollout; the
  parameter values of diverged rollouts are marked in red along the bottom edge (their metrics are not plotted);
* ``heatmap.png`` (when exactly two parameters are swept): the mean of each metric over cells of the two parameters
  (the grid's own points for grids and choices, otherwise 4 to 20 equal bins of the sampled range, about 3
  rollouts per cell) and the failure rate
  per cell, e.g. μ × K for the tracked vehicle.
"""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

HEATMAP_BINS = 20


def _grid_of(count: int, columns: int = 3):
    columns = min(columns, max(count, 1))
    rows = math.ceil(max(count, 1) / columns)
    fig, axes = plt.subplots(rows, columns, figsize=(4.2 * columns, 3.2 * rows), squeeze=False)
    for ax in axes.ravel()[count:]:
        ax.set_visible(False)
    return fig, axes.ravel()


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _bins(count: int) -> int:
    """Bins per axis for a heat map of ``count`` random points: about 3 per cell, 4 to HEATMAP_BINS."""
    return int(np.clip(np.sqrt(count / 3.0), 4, HEATMAP_BINS))


def _axis_values(values: np.ndarray, spec: dict):
    """(positions (n,) float, cell edges, tick labels or None) of one parameter for scatter and heat-map axes."""
    if spec["distribution"] == "choice":
        categories = list(spec["values"])
        lookup = {v: k for k, v in enumerate(categories)}
        positions = np.array([lookup[v] for v in values.tolist()], np.float64)
        return positions, np.arange(len(categories) + 1) - 0.5, [str(c) for c in categories]
    values = np.asarray(values, np.float64)
    if spec["distribution"] == "grid" and spec["num"] > 1:
        points = np.linspace(spec["low"], spec["high"], spec["num"])
        middle = 0.5 * (points[1:] + points[:-1])
        first, last = points[0] - (middle[0] - points[0]), points[-1] + (points[-1] - middle[-1])
        edges = np.concatenate([[first], middle, [last]])
        return values, edges, None
    low, high = float(np.min(values)), float(np.max(values))
    if high <= low:
        high = low + 1.0
    return values, np.linspace(low, high, _bins(len(values)) + 1), None


def sweep_figures(table: dict, parameters: dict, metric_names: list[str], out: Path) -> list[Path]:
    """Write the sweep's figures into ``out`` from its table ({column: (R,) array}); returns their paths."""
    out = Path(out)
    diverged = np.asarray(table["diverged"], bool)
    kept = ~diverged
    paths = []

    fig, axes = _grid_of(len(metric_names))
    for ax, name in zip(axes, metric_names):
        values = np.asarray(table[name], np.float64)[kept]
        values = values[np.isfinite(values)]
        if len(values):
            ax.hist(values, bins=min(50, max(5, int(np.sqrt(len(values))))), color="tab:blue")
        ax.set(xlabel=name, ylabel="rollouts")
        ax.set_title(f"{name}\n{len(values)} rollouts, {int(diverged.sum())} diverged", fontsize=9)
    paths.append(_save(fig, out / "histograms.png"))

    for path, spec in parameters.items():
        positions, _, labels = _axis_values(table[path], spec)
        jitter = np.random.default_rng(0).uniform(-0.15, 0.15, len(positions)) if labels else 0.0
        fig, axes = _grid_of(len(metric_names))
        for ax, name in zip(axes, metric_names):
            values = np.asarray(table[name], np.float64)
            ax.plot((positions + jitter)[kept], values[kept], ".", markersize=3, alpha=0.5)
            if diverged.any():
                ax.plot(positions[diverged], np.zeros(int(diverged.sum())), "|", color="tab:red", markersize=10,
                        transform=ax.get_xaxis_transform(), label="diverged")
                ax.legend(fontsize=7)
            if labels:
                ax.set_xticks(range(len(labels)), labels, fontsize=8, rotation=30, ha="right")
            ax.set(xlabel=path, ylabel=name)
        paths.append(_save(fig, out / f"vs_{path}.png"))

    if len(parameters) == 2:
        (path_x, spec_x), (path_y, spec_y) = parameters.items()
        x, edges_x, labels_x = _axis_values(table[path_x], spec_x)
        y, edges_y, labels_y = _axis_values(table[path_y], spec_y)
        cell_x = np.clip(np.searchsorted(edges_x, x, side="right") - 1, 0, len(edges_x) - 2)
        cell_y = np.clip(np.searchsorted(edges_y, y, side="right") - 1, 0, len(edges_y) - 2)
        shape = (len(edges_y) - 1, len(edges_x) - 1)
        count = np.zeros(shape)
        np.add.at(count, (cell_y, cell_x), 1.0)
        failures = np.zeros(shape)
        np.add.at(failures, (cell_y, cell_x), diverged.astype(np.float64))
        panels = [*metric_names, "failure rate"]
        fig, axes = _grid_of(len(panels))
        for ax, name in zip(axes, panels):
            with np.errstate(invalid="ignore", divide="ignore"):
                if name == "failure rate":
                    image = np.where(count > 0, failures / count, np.nan)
                else:
                    values = np.asarray(table[name], np.float64)
                    use = kept & np.isfinite(values)
                    total, number = np.zeros(shape), np.zeros(shape)
                    np.add.at(total, (cell_y[use], cell_x[use]), values[use])
                    np.add.at(number, (cell_y[use], cell_x[use]), 1.0)
                    image = np.where(number > 0, total / number, np.nan)
            limits = {"vmin": 0.0, "vmax": max(0.05, float(np.nanmax(image, initial=0.0)))} \
                if name == "failure rate" else {}
            mesh = ax.pcolormesh(edges_x, edges_y, image, shading="flat", cmap="viridis", **limits)
            fig.colorbar(mesh, ax=ax)
            if labels_x:
                ax.set_xticks(range(len(labels_x)), labels_x, fontsize=8, rotation=30, ha="right")
            if labels_y:
                ax.set_yticks(range(len(labels_y)), labels_y, fontsize=8)
            ax.set(xlabel=path_x, ylabel=path_y)
            ax.set_title(f"mean {name}" if name != "failure rate" else name, fontsize=9)
        paths.append(_save(fig, out / "heatmap.png"))
    return paths
