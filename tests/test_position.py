"""The position-control experiments of paper 1 through ``jaxtrack run``: bad input, and the turning claim."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from jaxtrack import cli

ROOT = Path(__file__).resolve().parent.parent
TURNING = ROOT / "experiments" / "turning.toml"


def _main(capsys, *argv):
    code = cli.main([str(a) for a in argv])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


@pytest.mark.parametrize(
    "override, named",
    [
        ("controller.position_p=[-100.0, 100.0, 9.0]", "controller.position_p"),
        ("controller.position_d=[20.0, 20.0]", "controller.position_d"),
        ("controller.force_i=-500", "controller.force_i"),
        ("controller.distribution=weights", "controller.distribution"),
        ("terrain.surface=ice", "terrain.surface"),
        ("controller.tvnn_checkpoint=/nonexistent/tvnn", "controller.tvnn_checkpoint"),
    ],
)
def test_bad_position_input_is_one_line_error(tmp_path, capsys, override, named):
    code, _, err = _main(capsys, "run", TURNING, "--out", tmp_path, "--set", override, "--no-figures")
    assert code == 2
    assert len(err.strip().splitlines()) == 1 and named in err and "Traceback" not in err


def test_turning_proposed_distribution_decouples_the_crawlers(tmp_path, capsys):
    """Figs. 8–9: with the ITC distribution the heading RMS error is at most a third of matrix D's and the two
    crawler forces take opposite signs during the turn; with D they move together."""
    code, _, err = _main(capsys, "run", TURNING, "--out", tmp_path, "--no-figures")
    assert code == 0, err
    runs = json.loads((tmp_path / "metrics.json").read_text())["runs"]
    itc, matrix_d = runs["itc"], runs["matrix_d"]
    assert not itc["diverged"] and not matrix_d["diverged"]
    assert itc["heading_rmse"] <= matrix_d["heading_rmse"] / 3
    assert itc["force_opposite_sign_fraction"] > 0.5
    assert matrix_d["force_opposite_sign_fraction"] < 0.1
    assert itc["slip_ratio_mean_abs"] >= 0.05
