"""``jaxtrack train-tvnn CONFIG --end-to-end [--out DIR] [--resume]``: fine-tune the TVNN through the closed loop.

Starts from a supervised checkpoint (``network.start``, e.g. ``experiments/tvnn_firm_ground`` written by
``jaxtrack train-tvnn experiments/tvnn_firm_ground.toml``) and optimises the network's weights (not its input and
output standardisation) by gradient descent through batches of closed-loop rollouts of the experiment, with the
machinery of ``jaxtrack tune`` (:mod:`training.tune`: randomised terrain, initial speed and noise, Adam with
clipping and a schedule, checkpoints that resume exactly, held-out before/after metrics). The objective is
``objective.tracking`` × the mean positioning error [m] plus ``objective.velocity`` × the mean squared error of the
TVNN's own output v_x^NN against the true v_x [m²/s²] over each training rollout (and optionally effort and CVaR
terms, as for tuning).

The config is a tune config (see :mod:`training.tune`) whose ``[network]`` section replaces ``tune.params`` and
``tune.start_scale``::

    [network]
    start = "tvnn_firm_ground"        # supervised checkpoint (relative to this file)
    output = "tvnn_firm_ground_e2e"   # checkpoint written (relative to this file)
    overwrite = false                 # true allows output == start (the shipped network is kept by default)

The experiment's ``controller.tvnn_checkpoint`` is set to ``network.start``. Outputs: the new checkpoint directory
(orbax item ``network`` and ``tvnn.json``, loadable as ``controller.tvnn_checkpoint``), and in DIR (default
``runs/<config name>``) ``tune.json`` (held-out metrics with the supervised and the fine-tuned network),
``log.jsonl`` and ``checkpoints/``.

Gradients reach the weights through every use of v_x^NN in the loop (velocity fusion, heading filter, dead
reckoning, WOB, distribution); with ``gradients.encoder_floor = "straight_through"`` also through the TVNN's
encoder-derived inputs. The non-smooth points met on the way are listed in :mod:`training.tune`.
"""

from __future__ import annotations

import hashlib
import json
import sys
import time
from pathlib import Path

from jaxtrack import tuning
from jaxtrack.errors import ConfigError
from training import train_tvnn, tune


def run(config_path: str, out: str | None = None, overrides=(), resume: bool = False, log=print,
        progress=tune._stderr) -> dict:
    """The ``train-tvnn --end-to-end`` command. Returns the ``tune.json`` document."""
    command_start = time.perf_counter()
    cfg = tune.load_config(config_path, overrides, purpose="network")
    network = cfg["network"]
    start = tune.resolve_path(cfg, network["start"]).resolve()
    output = tune.resolve_path(cfg, network["output"]).resolve()
    if not (start / "network").is_dir():
        raise ConfigError(f"network.start = {network['start']!r}: no TVNN checkpoint at {str(start)!r}")
    if output == start and not network["overwrite"]:
        raise ConfigError(f"network.output = {network['output']!r}: would overwrite the start checkpoint; choose "
                          "another directory (or set network.overwrite = true)")
    setup = tune.prepare(cfg, parameterisation=tuning.NetworkWeights(),
                         experiment_overrides=[f"controller.tvnn_checkpoint={json.dumps(str(start))}"])
    out_dir = Path(out) if out else Path("runs") / Path(config_path).stem
    out_dir.mkdir(parents=True, exist_ok=True)
    log(f"jaxtrack train-tvnn --end-to-end: fine-tuning {start.name} through {Path(cfg['tune']['experiment']).name}")
    document, raw = tune.finish(setup, out_dir, resume=resume, log=log, progress=progress,
                                command_start=command_start, extra={"network": {"start": str(start),
                                                                                 "output": str(output)}})
    params = tuning.get_path(setup.built.params, ("controller", "network"))._replace(network=raw)
    canonical = json.dumps({k: v for k, v in cfg.items() if k != "source"}, sort_keys=True, default=list)
    metadata = {
        "config": cfg,
        "config_sha256": hashlib.sha256(canonical.encode()).hexdigest(),
        "fitting": f"end-to-end fine-tuning through the closed loop from {start.name} (training/tvnn_end_to_end.py)",
        "report": {"before": document["before"], "after": document["after"], "steps": document["steps"]},
    }
    train_tvnn.save(params, output, metadata)
    log(f"wrote {output}")
    return document


if __name__ == "__main__":
    sys.exit(0 if run(sys.argv[1]) else 1)
