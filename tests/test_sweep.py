"""``jaxtrack sweep`` / ``jaxtrack replay``: results independent of chunk size, device count and process count
(bitwise), replay reproduces a table row, resume recomputes only missing chunks, divergence is counted and kept out
of the statistics, bad input gives one-line errors with exit code 2.

The sweeps are small (24 rollouts of a 0.6 s sand drive, blocks of 4) and run as CLI subprocesses without
float64, as a user runs them; they share a persistent XLA compilation cache so that the block executable is
compiled once per (device, device count).
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from jaxtrack import cli
from jaxtrack import sweep as sweep_lib

REPO = Path(__file__).resolve().parent.parent
SAND_DRIVE = REPO / "experiments" / "sand_drive.toml"
ROLLOUTS = 24

SWEEP_TOML = f"""
[sweep]
experiment = {json.dumps(str(SAND_DRIVE))}
variant = "loose_sand"
rollouts = {ROLLOUTS}
chunk_size = 8
batch = 4
seed = 3
metrics = ["slip_ratio_mean_abs", "distance_travelled", "odometry_error_final", "speed_rmse"]
experiment_overrides = ["experiment.duration=0.6"]
figures = false

[parameters."terrain.surface"]
distribution = "choice"
values = ["loose_sand", "carpet"]

[parameters."terrain.friction"]
distribution = "uniform"
low = 0.3
high = 0.9

[parameters."vehicle.mass"]
distribution = "normal"
mean = 5.3
std = 0.5
low = 4.5
high = 6.0
"""


@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    root = tmp_path_factory.mktemp("sweep")
    (root / "sweep.toml").write_text(SWEEP_TOML)
    return root


def _env(devices: int, cache: Path) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_ENABLE_X64")}
    env.update(JAXTRACK_HOST_DEVICES=str(devices), JAX_PLATFORMS="cpu", JAX_COMPILATION_CACHE_DIR=str(cache),
               JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0")
    # The processes run in the workspace, not the checkout: put the checkout under test first on their path, so that
    # they import it rather than whatever copy of jaxtrack is installed (or none).
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO), env.get("PYTHONPATH", "")) if p)
    return env


def _jaxtrack(args, workspace: Path, devices: int = 1, check: bool = True, wait: bool = True):
    command = [sys.executable, "-m", "jaxtrack", *map(str, args)]
    process = subprocess.Popen(command, env=_env(devices, workspace / "xla_cache"), stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True, cwd=workspace)
    if not wait:
        return process
    stdout, stderr = process.communicate(timeout=600)
    if check and process.returncode != 0:
        raise AssertionError(f"{' '.join(command)} exited {process.returncode}:\n{stdout}\n{stderr}")
    return process.returncode, stdout, stderr


def _table(directory: Path) -> dict:
    with np.load(directory / "table.npz") as data:
        return {name: data[name] for name in data.files}


def _assert_tables_equal(a: dict, b: dict) -> None:
    assert list(a) == list(b)
    for name in a:
        assert np.array_equal(a[name], b[name], equal_nan=a[name].dtype.kind == "f"), name


@pytest.fixture(scope="module")
def reference(workspace):
    """One process, one device, chunks of 4."""
    out = workspace / "one_device"
    _jaxtrack(["sweep", workspace / "sweep.toml", "--out", out, "--chunk-size", 4], workspace, devices=1)
    return out


def test_table_columns_and_summary(reference):
    table = _table(reference)
    assert list(table) == ["index", "terrain.surface", "terrain.friction", "vehicle.mass", "slip_ratio_mean_abs",
                           "distance_travelled", "odometry_error_final", "speed_rmse", "diverged"]
    assert np.array_equal(table["index"], np.arange(ROLLOUTS))
    assert set(table["terrain.surface"].tolist()) == {"loose_sand", "carpet"}
    assert np.all((table["terrain.friction"] >= 0.3) & (table["terrain.friction"] <= 0.9))
    assert np.all((table["vehicle.mass"] >= 4.5) & (table["vehicle.mass"] <= 6.0))
    # Per-rollout values are a pure function of (seed, index): the library's sampler gives the same column.
    cfg = sweep_lib.load(reference / "sweep.toml")
    values = sweep_lib.sample(cfg, np.arange(ROLLOUTS)[::-1])
    assert np.array_equal(values["terrain.friction"][::-1], table["terrain.friction"])
    assert np.array_equal(values["terrain.surface"][::-1], table["terrain.surface"])
    summary = json.loads((reference / "summary.json").read_text())
    entry = summary["loose_sand"]
    assert entry["failure_rate"] == 0.0 and entry["rollouts"] == ROLLOUTS
    slip = table["slip_ratio_mean_abs"]
    stats = entry["metrics"]["slip_ratio_mean_abs"]
    assert stats["mean"] == pytest.approx(np.mean(slip), rel=1e-12)
    assert stats["q95"] == pytest.approx(np.quantile(slip, 0.95), rel=1e-12)
    # Rollouts really differ: the swept friction changes the slip.
    assert np.std(slip) > 1e-3
    header = (reference / "table.csv").read_text().splitlines()[0]
    assert header.split(",") == list(table)
    assert "sha256 = " in (reference / "sweep.toml").read_text()


@pytest.fixture(scope="module")
def concurrent_runs(workspace, reference):
    """The same sweep on two devices with chunks of 8, and as two one-device processes (jax.distributed on
    localhost), started together so that one's compilation overlaps the other's start-up."""
    with socket.socket() as probe:
        probe.bind(("localhost", 0))
        port = probe.getsockname()[1]
    distributed = ["sweep", workspace / "sweep.toml", "--out", workspace / "two_processes", "--coordinator",
                   f"localhost:{port}", "--num-processes", 2]
    processes = {
        "two_devices": _jaxtrack(["sweep", workspace / "sweep.toml", "--out", workspace / "two_devices",
                                  "--chunk-size", 8], workspace, devices=2, wait=False),
        **{f"process_{i}": _jaxtrack([*distributed, "--process-id", i], workspace, devices=1, wait=False)
           for i in (0, 1)},
    }
    outputs = {name: p.communicate(timeout=600) for name, p in processes.items()}
    for name, process in processes.items():
        assert process.returncode == 0, f"{name}:\n" + "\n".join(outputs[name])
    return outputs


def test_chunk_size_and_device_count_change_nothing(workspace, reference, concurrent_runs):
    out = workspace / "two_devices"
    assert "on 2 device(s)" in concurrent_runs["two_devices"][0]
    assert len(list((out / "chunks").glob("chunk_*.npz"))) == 3
    assert len(list((reference / "chunks").glob("chunk_*.npz"))) == 6
    _assert_tables_equal(_table(reference), _table(out))


def test_two_processes_give_the_same_table(workspace, reference, concurrent_runs):
    out = workspace / "two_processes"
    assert "process 1/2" in concurrent_runs["process_1"][0]
    ran = [json.loads((out / "chunks" / f"process_{i:03d}.json").read_text())["chunks_run"] for i in (0, 1)]
    assert ran == [[0, 2], [1]]
    _assert_tables_equal(_table(reference), _table(out))


def test_replay_reproduces_its_row(workspace, reference):
    index = 13
    out = workspace / "replay"
    _jaxtrack(["replay", reference, index, "--out", out, "--no-figures"], workspace, devices=1)
    document = json.loads((out / "metrics.json").read_text())
    assert {"experiment", "config_sha256", "jax_version", "runs"} <= set(document)
    metrics = document["runs"]["loose_sand"]
    table = _table(reference)
    for name in ("slip_ratio_mean_abs", "distance_travelled", "odometry_error_final", "speed_rmse"):
        assert metrics[name] == pytest.approx(table[name][index], rel=1e-6)
        assert metrics[name] == table[name][index], f"{name}: replay is not bitwise equal to the table"
    assert document["sweep"]["parameters"]["terrain.friction"] == table["terrain.friction"][index]
    assert document["sweep"]["params_max_relative_difference_to_direct_build"] < 1e-6
    with np.load(out / "trajectories.npz") as trajectories:
        assert trajectories["loose_sand/pose"].shape == (200, 3)
    assert "[variants.loose_sand]" in (out / "config.toml").read_text()


def test_resume_recomputes_only_missing_chunks(workspace, reference):
    out = workspace / "resumed"
    shutil.copytree(reference, out)
    (out / "chunks" / "chunk_00002.npz").unlink()
    (out / "table.npz").unlink()
    kept = {p.name: p.stat().st_mtime_ns for p in (out / "chunks").glob("chunk_*.npz")}
    _jaxtrack(["sweep", workspace / "sweep.toml", "--out", out, "--chunk-size", 4, "--resume"], workspace)
    assert json.loads((out / "chunks" / "process_000.json").read_text())["chunks_run"] == [2]
    assert {p.name: p.stat().st_mtime_ns for p in (out / "chunks").glob("chunk_*.npz") if p.name in kept} == kept
    _assert_tables_equal(_table(reference), _table(out))


def test_resume_refuses_another_sweep(workspace, reference, capsys):
    common = ["sweep", str(workspace / "sweep.toml"), "--out", str(reference), "--chunk-size", "4"]
    # A different config is refused, naming what differs.
    assert cli.main([*common, "--resume", "--set", "parameters.terrain.friction.high=0.8"]) == 2
    message = capsys.readouterr().err.strip()
    assert len(message.splitlines()) == 1 and "differs in parameters.terrain.friction.high" in message
    # Without --resume an existing sweep directory is not overwritten.
    assert cli.main(common) == 2
    assert "--resume" in capsys.readouterr().err


@pytest.mark.parametrize(
    "edit, named",
    [
        (("terrain.friction", "terrain.frictio"), "terrain.frictio"),
        (("low = 0.3\nhigh = 0.9", "low = 0.9\nhigh = 0.3"), "parameters.terrain.friction"),
        (("rollouts = 24", "rollouts = -5"), "sweep.rollouts"),
        (("distribution = \"uniform\"", "distribution = \"uniformish\""), "parameters.terrain.friction.distribution"),
        (("metrics = [\"slip_ratio_mean_abs\"", "metrics = [\"slip\""), "sweep.metrics"),
        (("std = 0.5", "std = 0.5\nscale = 2"), "parameters.vehicle.mass.scale"),
    ],
)
def test_bad_input_is_one_line_naming_it(tmp_path, capsys, edit, named):
    path = tmp_path / "bad.toml"
    path.write_text(SWEEP_TOML.replace(*edit))
    assert cli.main(["sweep", str(path), "--out", str(tmp_path / "out")]) == 2
    message = capsys.readouterr().err.strip()
    assert len(message.splitlines()) == 1 and message.startswith("jaxtrack: error:")
    assert named in message


def test_bad_overrides(tmp_path, capsys):
    path = tmp_path / "sweep.toml"
    path.write_text(SWEEP_TOML)
    for override, named in (("sweep.rollouts=0", "sweep.rollouts"), ("sweep.chunk_size=6", "sweep.chunk_size"),
                            ("sweep.rolouts=3", "sweep.rolouts")):
        assert cli.main(["sweep", str(path), "--out", str(tmp_path / "out"), "--set", override]) == 2
        message = capsys.readouterr().err.strip()
        assert len(message.splitlines()) == 1 and named in message


def test_parameter_overrides_accept_the_toml_quoted_key_and_name_a_missing_distribution():
    """``--set parameters."terrain.friction".high=0.8`` (the key as the config file writes it) is the same override
    as ``parameters.terrain.friction.high=0.8``; a field set for a parameter the sweep config does not have names the
    missing distribution instead of reporting ``distribution = None``."""
    import tomllib

    data = tomllib.loads(SWEEP_TOML)
    quoted = sweep_lib.resolve(data, ['parameters."terrain.friction".high=0.8'])
    plain = sweep_lib.resolve(data, ["parameters.terrain.friction.high=0.8"])
    assert quoted.parameters == plain.parameters
    assert plain.parameters["terrain.friction"] == {"distribution": "uniform", "low": 0.3, "high": 0.8}
    with pytest.raises(sweep_lib.ConfigError) as error:
        sweep_lib.resolve(data, ["parameters.terrain.rolling_resistance.low=0.1"])
    message = str(error.value)
    assert "\n" not in message and "parameters.terrain.rolling_resistance.distribution: required" in message
    added = sweep_lib.resolve(data, ["parameters.terrain.rolling_resistance.low=0.05",
                                     "parameters.terrain.rolling_resistance.high=0.1",
                                     'parameters."terrain.rolling_resistance".distribution="uniform"'])
    assert added.parameters["terrain.rolling_resistance"] == {"distribution": "uniform", "low": 0.05, "high": 0.1}


def test_parameter_map_identity_and_affine_leaves():
    """vehicle.mass enters the mass leaves as itself and the default yaw inertia m (L² + W²)/12 affinely; a swept
    key that changes the number of steps is refused."""
    cfg = sweep_lib.resolve({"sweep": {"experiment": str(SAND_DRIVE), "rollouts": 4, "batch": 4, "chunk_size": 4},
                             "parameters": {"vehicle.mass": {"distribution": "uniform", "low": 4.0, "high": 6.0}}},
                            ["experiment.duration=0.1"])
    sw = sweep_lib.Sweep(cfg, log=lambda *_: None)
    import jax

    from jaxtrack import experiment

    described = " ".join(sw.map.describe()["vehicle.mass"])
    assert "params.plant.mass (identity)" in described and "params.plant.yaw_inertia (affine)" in described
    # only the leaves the parameter moves are batched inputs of the block executable; the rest are its constants
    assert [sw.map.names[j] for j in sw.map.varying] == ["params.plant.mass", "params.plant.yaw_inertia"]
    batched, _ = sw._specs(jax.local_devices()[0])
    assert [spec.shape for spec in batched] == [(4,), (4,)]
    leaves, _ = sw.block_inputs(np.arange(4))
    for lane in range(4):
        direct = experiment.build_variant(sw.rollout_resolved(lane), sw.config_dir)
        for want, got in zip(jax.tree.leaves((direct.params, direct.initial_state)), leaves):
            np.testing.assert_allclose(got[lane], np.asarray(want), rtol=1e-6)
        assert leaves[sw.map.names.index("params.plant.mass")][lane] == np.float32(sw.values["vehicle.mass"][lane])
    bad = sweep_lib.resolve({"sweep": {"experiment": str(SAND_DRIVE), "rollouts": 4, "batch": 4, "chunk_size": 4},
                             "parameters": {"experiment.duration": {"distribution": "uniform", "low": 0.1,
                                                                    "high": 0.2}}})
    with pytest.raises(sweep_lib.ConfigError, match="parameters.experiment.duration"):
        sweep_lib.Sweep(bad, log=lambda *_: None)


def test_rollouts_off_their_tvnns_training_ground_are_counted():
    """A circle sweep over surface presets and friction: the sweep's note counts the rollouts whose ground lies
    outside the range their own surface's network was trained on (the friction ranges of experiments/tvnn_*.toml)."""
    circle = REPO / "experiments" / "circle.toml"
    spec = {"sweep": {"experiment": str(circle), "variant": "proposed", "rollouts": 40, "batch": 8, "chunk_size": 40,
                      "seed": 1},
            "parameters": {"terrain.surface": {"distribution": "choice", "values": ["loose_sand", "carpet", "concrete"]},
                           "terrain.friction": {"distribution": "uniform", "low": 0.5, "high": 0.62}}}
    sw = sweep_lib.Sweep(sweep_lib.resolve(spec, ["experiment.duration=0.1"]), log=lambda *_: None)
    trained = {"loose_sand": (0.45, 0.55), "carpet": (0.55, 0.65), "concrete": (0.75, 0.85)}
    expected = sum(not trained[surface][0] <= friction <= trained[surface][1] for surface, friction in
                   zip(sw.values["terrain.surface"].tolist(), sw.values["terrain.friction"].tolist()))
    assert 0 < expected < 40
    note = sw.tvnn_ground_note()
    assert note.startswith(f"{expected} of 40 rollouts lie outside the ground their TVNN was trained on") and "\n" not in note
    assert "tvnn_concrete: terrain.friction in [0.75, 0.85]" in note


# NaN injected into the last body velocity of every rollout with μ > 0.7, between the device and the table: the
# sweep's own divergence check must flag exactly those (the executable is the reference's, from the cache).
NAN_DRIVER = """
import sys
import jax
import numpy as np
from jaxtrack import cli, sweep

original = sweep.Sweep.dispatch


def dispatch(self, indices, device):
    records = jax.device_get(original(self, indices, device))
    lanes = self.block_inputs(indices)[1].astype(np.int64)
    velocity = np.array(records.plant.body_velocity)
    velocity[self.values["terrain.friction"][lanes] > 0.7, -1] = np.nan
    return records._replace(plant=records.plant._replace(body_velocity=velocity))


sweep.Sweep.dispatch = dispatch
sys.exit(cli.main(sys.argv[1:]))
"""


def test_divergent_rollouts_are_flagged_counted_and_kept_out_of_stats(workspace, reference):
    out = workspace / "diverging"
    driver = workspace / "nan_driver.py"
    driver.write_text(NAN_DRIVER)
    process = subprocess.run([sys.executable, str(driver), "sweep", str(workspace / "sweep.toml"), "--out", str(out),
                              "--chunk-size", "4", "--set", "sweep.figures=true"], env=_env(1, workspace / "xla_cache"),
                             capture_output=True, text=True, timeout=600)
    assert process.returncode == 0, process.stdout + process.stderr
    table, clean = _table(out), _table(reference)
    blown = table["terrain.friction"] > 0.7
    assert blown.any() and not blown.all()
    assert np.array_equal(table["diverged"], blown)
    metrics = ["slip_ratio_mean_abs", "distance_travelled", "odometry_error_final", "speed_rmse"]
    for name in metrics:
        assert np.all(np.isnan(table[name][blown]))
        assert np.array_equal(table[name][~blown], clean[name][~blown])
    entry = json.loads((out / "summary.json").read_text())["loose_sand"]
    assert entry["failure_rate"] == pytest.approx(blown.mean()) and entry["diverged"] == blown.sum()
    for name in metrics:
        stats = entry["metrics"][name]
        assert stats["count"] == (~blown).sum()
        assert stats["mean"] == pytest.approx(np.mean(clean[name][~blown]), rel=1e-12)
        assert stats["q50"] == pytest.approx(np.median(clean[name][~blown]), rel=1e-12)
    assert "failure rate" in process.stdout
    assert {"histograms.png", "vs_terrain.friction.png", "vs_vehicle.mass.png"} <= {p.name for p in out.iterdir()}


def test_grid_is_a_full_factorial_and_rollouts_default_to_its_size(tmp_path):
    cfg = sweep_lib.resolve({"sweep": {"experiment": str(SAND_DRIVE), "batch": 1, "chunk_size": 4},
                             "parameters": {"terrain.friction": {"distribution": "grid", "low": 0.3, "high": 0.9,
                                                                 "num": 3},
                                            "terrain.shear_modulus": {"distribution": "grid", "low": 0.005,
                                                                      "high": 0.03, "num": 4}}})
    assert cfg.sweep["rollouts"] == 12
    values = sweep_lib.sample(cfg, np.arange(12))
    points = set(zip(values["terrain.friction"].tolist(), values["terrain.shear_modulus"].tolist()))
    assert len(points) == 12
    assert values["terrain.shear_modulus"][:4].tolist() == pytest.approx([0.005, 0.005 + 0.025 / 3,
                                                                           0.005 + 0.05 / 3, 0.03])
    # Rollout i takes grid point i mod 12: more rollouts repeat the grid (with new keys).
    more = sweep_lib.resolve({"sweep": {**cfg.sweep, "rollouts": 24}, "parameters": cfg.parameters})
    repeated = sweep_lib.sample(more, np.arange(24))
    assert np.array_equal(repeated["terrain.friction"][12:], values["terrain.friction"])
    # The heat map, scatter plots and histograms of a grid sweep with diverged rollouts.
    from jaxtrack import sweep_plots

    rng = np.random.default_rng(0)
    table = {"index": np.arange(12), **values, "slip": rng.uniform(size=12), "diverged": np.arange(12) % 5 == 0}
    table["slip"][table["diverged"]] = np.nan
    paths = sweep_plots.sweep_figures(table, cfg.parameters, ["slip"], tmp_path)
    assert {p.name for p in paths} == {"histograms.png", "vs_terrain.friction.png", "vs_terrain.shear_modulus.png",
                                       "heatmap.png"}
    assert all(p.stat().st_size > 0 for p in paths)


def test_rover_rows_use_the_rovers_divergence_limits_and_flag_non_finite_commands():
    """A pdw (rover) block's rows are flagged with the rover's limits, as ``jaxtrack run`` flags them
    (``experiment_pdw.diverged``: max(1 m/s, 10 |v_ref|), not the tracked vehicle's 50 m/s), and a NaN control
    command flags its row although every plant state is finite (``experiment.records_diverged``)."""
    import jax

    from jaxtrack import engine, experiment, experiment_pdw

    spec = {"sweep": {"experiment": str(REPO / "experiments" / "pdw_task1.toml"), "variant": "vfc", "rollouts": 4,
                      "batch": 4, "chunk_size": 4, "metrics": ["slip"]},
            "parameters": {"terrain.slope_deg": {"distribution": "uniform", "low": 0.0, "high": 2.0}}}
    sw = sweep_lib.Sweep(sweep_lib.resolve(spec, ["experiment.duration=0.05", "evaluation.settle_time=0.02"]),
                         log=lambda *_: None)
    reference = sw.map.reference
    shapes = jax.eval_shape(lambda p, s, k: engine.rollout(sw.loop, p, s, k, sw.num_steps)[1],
                            reference.params, reference.initial_state, jax.random.key(0))
    records = jax.tree.map(lambda s: np.zeros((4,) + s.shape, s.dtype), shapes)
    velocity = np.array(records.plant.body_velocity)
    velocity[1, -1, 0] = 2.0  # 2 m/s: far beyond the rover at 55 mm/s, far below the tracked vehicle's 50 m/s
    control = jax.tree.map(np.array, records.control)
    first = jax.tree.leaves(control)[0]
    first[2, -1] = np.nan  # a NaN command, finite states
    records = records._replace(plant=records.plant._replace(body_velocity=velocity), control=control)
    assert not experiment.diverged(records.plant)[1]  # the tracked vehicle's limits would pass lane 1
    expected = experiment_pdw.diverged(records, [sw.rollout_resolved(i) for i in range(4)])
    assert expected.tolist() == [False, True, False, False]
    assert sw.rows(records, np.arange(4))["diverged"].tolist() == [False, True, True, False]
    # A short last block: lanes outside ``indices`` take a block rollout's config, their flags are dropped.
    assert sw.rows(records, np.arange(2))["diverged"].tolist() == [False, True]


def _circle_sweep_file(folder: Path, experiments: Path) -> Path:
    path = folder / "sweep_circle.toml"
    path.write_text(f"""
[sweep]
experiment = {json.dumps(str(experiments / "circle.toml"))}
variant = "proposed"
rollouts = 2
batch = 2
chunk_size = 2
experiment_overrides = ["experiment.duration=0.1"]
figures = false

[parameters."terrain.friction"]
distribution = "uniform"
low = 0.45
high = 0.5
""")
    return path


def test_resume_refuses_changed_weights_or_versions(tmp_path, capsys, monkeypatch):
    """The sweep's identity covers the content of the TVNN checkpoint the experiment loads (found beside a copy of
    experiments/) and the versions: a resume after the weights were replaced, or under another jaxtrack version, is
    refused naming what differs; the hash is of contents, not of where the files lie."""
    experiments = tmp_path / "experiments"
    shutil.copytree(REPO / "experiments", experiments, ignore=shutil.ignore_patterns("*.py"))
    assert sweep_lib.input_hashes([experiments / "tvnn_loose_ground"]) == \
        sweep_lib.input_hashes([REPO / "experiments" / "tvnn_loose_ground"])
    config = _circle_sweep_file(tmp_path, experiments)
    cfg = sweep_lib.load(config)
    sw = sweep_lib.Sweep(cfg, log=lambda *_: None)
    assert list(sw.inputs) == ["tvnn_loose_ground"]
    out = tmp_path / "out"
    (out / "chunks").mkdir(parents=True)
    sweep_lib._prepare_directory(out, cfg, sw, resume=False)  # what a run writes first
    sweep_lib._prepare_directory(out, cfg, sw, resume=True)  # the same inputs: accepted
    stored = sweep_lib.read_stored(out / "sweep.toml")
    assert stored[2] == sw.inputs and stored[3] == sw.versions
    # another jaxtrack version
    monkeypatch.setattr(sweep_lib, "build_versions",
                        lambda loop=None: {**sw.versions, "jaxtrack_version": "0.0.0-other"})
    newer = sweep_lib.Sweep(cfg, log=lambda *_: None)
    with pytest.raises(sweep_lib.JaxtrackError, match="differs in jaxtrack_version"):
        sweep_lib._prepare_directory(out, cfg, newer, resume=True)
    monkeypatch.undo()
    # another XLA:CPU vector width (as on a CPU with or without AVX-512): the compiled arithmetic differs
    other_width = "256" if sw.versions["cpu_vector_width"] != "256" else "512"
    monkeypatch.setenv("JAXTRACK_CPU_VECTOR_WIDTH", other_width)
    wider = sweep_lib.Sweep(cfg, log=lambda *_: None)
    assert wider.versions["cpu_vector_width"] == other_width
    with pytest.raises(sweep_lib.JaxtrackError, match="differs in cpu_vector_width"):
        sweep_lib._prepare_directory(out, cfg, wider, resume=True)
    monkeypatch.undo()
    # the loose-ground network's weights replaced by the concrete one's (as an in-place retraining would)
    shutil.rmtree(experiments / "tvnn_loose_ground" / "network")
    shutil.copytree(REPO / "experiments" / "tvnn_concrete" / "network", experiments / "tvnn_loose_ground" / "network")
    assert cli.main(["sweep", str(config), "--out", str(out), "--resume"]) == 2
    message = capsys.readouterr().err.strip()
    assert len(message.splitlines()) == 1 and message.startswith("jaxtrack: error: --resume")
    assert "differs in the content of tvnn_loose_ground" in message


def test_resume_recomputes_an_unreadable_chunk(workspace, reference):
    """A truncated chunk file (a bad zip) is computed again on --resume, with a one-line note, like a missing one."""
    out = workspace / "truncated"
    shutil.copytree(reference, out)
    chunk = out / "chunks" / "chunk_00004.npz"
    chunk.write_bytes(chunk.read_bytes()[: chunk.stat().st_size // 2])
    (out / "table.npz").unlink()
    _, stdout, stderr = _jaxtrack(["sweep", workspace / "sweep.toml", "--out", out, "--chunk-size", 4, "--resume"],
                                  workspace)
    assert "Traceback" not in stderr
    assert f"note: {chunk} is unreadable (truncated or corrupted); it is computed again" in stdout
    assert json.loads((out / "chunks" / "process_000.json").read_text())["chunks_run"] == [4]
    _assert_tables_equal(_table(reference), _table(out))


def test_merge_wait_is_bounded_and_names_the_missing_chunks(reference, tmp_path, monkeypatch):
    """Process 0's wait for the other processes' chunks ends with one line naming the missing (or unreadable)
    chunks and their processes after ``timeout_s`` without progress; a chunk file that appears restarts the
    timeout; another process's reported error ends the wait at once with it."""
    import threading
    import time
    from types import SimpleNamespace

    (tmp_path / "chunks").mkdir()
    for path in (reference / "chunks").glob("chunk_*.npz"):
        shutil.copy(path, tmp_path / "chunks" / path.name)
    with np.load(reference / "chunks" / "chunk_00000.npz") as data:
        sw = SimpleNamespace(num_chunks=6, rollouts=ROLLOUTS, sha256=str(data["sha256"]))
    held = {n: (tmp_path / "chunks" / f"chunk_0000{n}.npz").read_bytes() for n in (3, 5)}
    (tmp_path / "chunks" / "chunk_00003.npz").unlink()
    (tmp_path / "chunks" / "chunk_00005.npz").write_bytes(b"garbage")
    start = time.monotonic()
    with pytest.raises(sweep_lib.PeerLost) as error:
        sweep_lib.merge(tmp_path, sw, wait=True, log=lambda *_: None, processes=2, timeout_s=0.3)
    assert time.monotonic() - start < 10
    message = str(error.value)
    assert "\n" not in message and message.startswith("--merge-timeout 0.3: no progress for 0.3 s")
    assert "(chunk_00003.npz, chunk_00005.npz (unreadable)) from process(es) 1 of 2" in message

    # Chunk 3 appears after 1 s, chunk 5 after 2.5 s: the 2 s timeout restarts at chunk 3, so the merge completes.
    def write_later():
        for delay, n in ((1.0, 3), (1.5, 5)):
            time.sleep(delay)
            temporary = tmp_path / "chunks" / f"part_{n}.tmp"
            temporary.write_bytes(held[n])
            os.replace(temporary, tmp_path / "chunks" / f"chunk_0000{n}.npz")

    writer = threading.Thread(target=write_later)
    writer.start()
    try:
        table = sweep_lib.merge(tmp_path, sw, wait=True, log=lambda *_: None, processes=2, timeout_s=2.0)
    finally:
        writer.join()
    _assert_tables_equal(_table(reference), table)
    # Another process's one-line error (jax.distributed's key-value store) ends the wait with it.
    (tmp_path / "chunks" / "chunk_00003.npz").unlink()
    monkeypatch.setattr(sweep_lib, "_key_values", lambda prefix: {f"{prefix}1": "sweep.seed differs"}
                        if prefix == sweep_lib.FAILED_KEY else {})
    with pytest.raises(sweep_lib.JaxtrackError, match="^process 1 stopped: sweep.seed differs$"):
        sweep_lib.merge(tmp_path, sw, wait=True, log=lambda *_: None, processes=2, timeout_s=60.0)


@pytest.mark.parametrize("flags, named", [
    (["--coordinator", "localhost:99999"], "PORT must be an integer in [1, 65535]"),
    (["--coordinator", "localhost:abc"], "PORT must be an integer in [1, 65535]"),
    (["--coordinator", "localhost:0"], "PORT must be an integer in [1, 65535]"),
    (["--coordinator", ":7531"], "expected HOST:PORT with a non-empty HOST"),
    (["--coordinator", "localhost"], "expected HOST:PORT"),
    (["--merge-timeout", "0"], "--merge-timeout 0: expected a number of seconds > 0"),
    (["--merge-timeout", "nan"], "--merge-timeout nan: expected a number of seconds > 0"),
])
def test_bad_multi_process_flags(tmp_path, capsys, flags, named):
    path = tmp_path / "sweep.toml"
    path.write_text(SWEEP_TOML)
    if flags[0] == "--coordinator":
        flags = [*flags, "--num-processes", "1", "--process-id", "0"]
    assert cli.main(["sweep", str(path), "--out", str(tmp_path / "out"), *flags]) == 2
    message = capsys.readouterr().err.strip()
    assert len(message.splitlines()) == 1 and message.startswith("jaxtrack: error:") and named in message
    assert not (tmp_path / "out").exists()


def test_corrupt_sweep_toml_is_one_line_naming_it(workspace, reference, tmp_path, capsys):
    out = tmp_path / "corrupt"
    shutil.copytree(reference, out)
    stored = out / "sweep.toml"
    stored.write_text(stored.read_text() + "\n[sweep\n")
    for argv in (["replay", str(out), "3", "--out", str(tmp_path / "replay")],
                 ["sweep", str(workspace / "sweep.toml"), "--out", str(out), "--chunk-size", "4", "--resume"]):
        assert cli.main(argv) == 2
        message = capsys.readouterr().err.strip()
        assert len(message.splitlines()) == 1 and message.startswith(f"jaxtrack: error: {stored}: malformed TOML")


def test_replay_index_outside_the_sweep_is_one_line_before_any_build(reference, tmp_path, capsys, monkeypatch):
    """INDEX is checked against sweep.toml's rollouts before the sweep's loop is built (which takes seconds)."""
    def no_build(*args, **kwargs):
        raise AssertionError("the sweep was built before INDEX was checked")

    monkeypatch.setattr(sweep_lib, "Sweep", no_build)
    rollouts = _table(reference)["index"].size
    for index in (rollouts, 10**6):
        assert cli.main(["replay", str(reference), str(index), "--out", str(tmp_path / "replay")]) == 2
        message = capsys.readouterr().err.strip()
        assert message == f"jaxtrack: error: INDEX {index}: outside the sweep's rollouts 0..{rollouts - 1}"
    assert not (tmp_path / "replay").exists()


# An undefined metric (NaN, e.g. a correlation of a constant signal) in a replayed rollout.
NAN_METRIC_DRIVER = """
import sys
from jaxtrack import cli, experiment

original = experiment.variant_metrics


def variant_metrics(*args, **kwargs):
    return {**original(*args, **kwargs), "heading_error_final": float("nan")}


experiment.variant_metrics = variant_metrics
sys.exit(cli.main(sys.argv[1:]))
"""


def test_replay_writes_strict_json_with_null_for_nan(workspace, reference):
    driver = workspace / "nan_metric_driver.py"
    driver.write_text(NAN_METRIC_DRIVER)
    out = workspace / "replay_nan"
    process = subprocess.run([sys.executable, str(driver), "replay", str(reference), "5", "--out", str(out),
                              "--no-figures"], env=_env(1, workspace / "xla_cache"), capture_output=True, text=True,
                             timeout=600)
    assert process.returncode == 0, process.stdout + process.stderr

    def no_constants(name):
        raise AssertionError(f"metrics.json holds {name}, which is not JSON")

    document = json.loads((out / "metrics.json").read_text(), parse_constant=no_constants)
    metrics = document["runs"]["loose_sand"]
    assert metrics["heading_error_final"] is None
    assert metrics["speed_rmse"] == _table(reference)["speed_rmse"][5]


def test_affine_check_probes_more_than_the_middle():
    """A leaf that is not affine but odd about the middle of the range (sin of the value in degrees over [-5, 5])
    passes a midpoint check; the quarter points refuse it (it is off by ~1e-3 relative there, 100x the tolerance)."""
    from types import SimpleNamespace

    def build(assignment):
        value = assignment["terrain.slope_deg"]
        return SimpleNamespace(params={"slope": np.asarray(np.sin(np.radians(value)), np.float64),
                                       "rate": np.asarray(2.0 * value + 1.0, np.float64)},
                               initial_state=np.zeros(2), loop="loop", num_steps=10)

    with pytest.raises(sweep_lib.ConfigError) as error:
        sweep_lib.ParameterMap(build, {"terrain.slope_deg": (-5.0, 5.0)}, {})
    message = str(error.value)
    assert "\n" not in message and message.startswith("parameters.terrain.slope_deg: params['slope'] is not affine")
    assert "at -2.5" in message

    def affine(assignment):  # the same with the slope leaf affine: accepted
        built = build(assignment)
        built.params["slope"] = np.asarray(0.01 * assignment["terrain.slope_deg"], np.float64)
        return built

    kinds = sweep_lib.ParameterMap(affine, {"terrain.slope_deg": (-5.0, 5.0)}, {}).kinds["terrain.slope_deg"]
    assert sorted(kinds.values()) == ["affine", "affine"]


def test_a_failing_process_stops_the_others_with_exit_code_2(workspace, reference):
    """Two processes whose configs differ (``--set sweep.seed=1`` on process 1 only): process 1's one-line error
    reaches process 0, which stops too, naming it, instead of waiting forever for process 1's chunks; both exit
    with code 2 (none hangs in jax.distributed's shutdown barrier)."""
    with socket.socket() as probe:
        probe.bind(("localhost", 0))
        port = probe.getsockname()[1]
    common = ["sweep", workspace / "sweep.toml", "--out", workspace / "failing_processes", "--coordinator",
              f"localhost:{port}", "--num-processes", 2, "--merge-timeout", 120]
    processes = [_jaxtrack([*common, "--process-id", 0], workspace, wait=False),
                 _jaxtrack([*common, "--process-id", 1, "--set", "sweep.seed=1"], workspace, wait=False)]
    outputs = []
    for process in processes:
        try:
            outputs.append(process.communicate(timeout=180))
        except subprocess.TimeoutExpired:
            for other in processes:
                other.kill()
            raise AssertionError("a process of a failing multi-process sweep hangs") from None
    errors = [stderr.strip().splitlines() for _, stderr in outputs]
    assert [p.returncode for p in processes] == [2, 2], outputs
    assert errors[1] == ["jaxtrack: error: process 0 runs a different sweep (sha256 differs); start every process "
                         "with the same config and --set options"]
    assert errors[0][-1] == "jaxtrack: error: process 1 stopped: " + errors[1][0][len("jaxtrack: error: "):]
