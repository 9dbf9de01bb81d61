"""``jaxtrack`` command line: run bundled experiments, inspect configs, benchmark the engine.

Errors in the input (config keys, ranges, files, options) print one line ``jaxtrack: error: ...`` on stderr and
exit with code 2; no traceback.
"""

from __future__ import annotations

import argparse
import sys

from jaxtrack.errors import JaxtrackError

EPILOG = """examples:
  jaxtrack run experiments/sand_drive.toml --out runs/sand_drive
  jaxtrack run experiments/sand_drive.toml --out runs/carpet --set variants.loose_sand.terrain.surface=carpet
  jaxtrack config experiments/sand_drive.toml --set controller.kp=3     (print the resolved config)
  jaxtrack config --schema                                              (every key with unit and range)
  jaxtrack train-tvnn experiments/tvnn_training.toml                    (re-create experiments/tvnn)
  jaxtrack tune experiments/tune_circle.toml --out runs/tune_circle     (gradient tuning of gains)
  jaxtrack train-tvnn experiments/tvnn_end_to_end.toml --end-to-end     (fine-tune the TVNN in the loop)
  jaxtrack sweep experiments/sweep_circle.toml --out runs/sweep --set sweep.rollouts=256   (Monte-Carlo sweep)
  jaxtrack replay runs/sweep 17 --out runs/rollout_17                     (one rollout of a sweep, alone)
  jaxtrack bench --quick
  jaxtrack wheel --soil lete_sand --load 80 --slips 0,0.1,0.2,0.4 --json   (single wheel on soil)
"""


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # argparse's own errors: one line, exit code 2
        self.exit(2, f"jaxtrack: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="jaxtrack",
        description="Batched, differentiable closed-loop simulation of slip-prone ground vehicles "
        "(tracked vehicle with crawler slip; observers and controllers).",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    commands = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    run = commands.add_parser(
        "run",
        help="run an experiment config (all its variants side by side)",
        description="Run every variant of CONFIG as one batch and write DIR/metrics.json, DIR/config.toml "
        "(the resolved config), DIR/trajectories.npz and figures; print a summary table.",
    )
    run.add_argument("config", metavar="CONFIG", help="experiment TOML file (see experiments/)")
    run.add_argument("--out", metavar="DIR", required=True, help="output directory (created if missing)")
    run.add_argument(
        "--set",
        metavar="SECTION.KEY=VALUE",
        action="append",
        default=[],
        help="override a config value (repeatable); variants.NAME.SECTION.KEY=VALUE for one variant",
    )
    run.add_argument("--no-figures", action="store_true", help="skip the matplotlib figures")

    show = commands.add_parser(
        "config",
        help="print the resolved config of CONFIG, or the schema",
        description="Validate CONFIG with its overrides and print the resolved config as TOML, or, with --schema, "
        "every key with its default, unit and allowed range.",
    )
    show.add_argument("config", metavar="CONFIG", nargs="?", help="experiment TOML file")
    show.add_argument("--set", metavar="SECTION.KEY=VALUE", action="append", default=[], help="override a value")
    show.add_argument("--schema", action="store_true", help="print the schema instead")

    train = commands.add_parser(
        "train-tvnn",
        help="train the TVNN velocity estimator on simulated data and save an orbax checkpoint",
        description="Simulate closed-loop rollouts over random surfaces and references, fit the TVNN (5 inputs, 15 "
        "tanh units, linear output) by L2-regularised least squares with Adam, and write the checkpoint directory "
        "named by the config's output.checkpoint (relative to the config file).",
    )
    train.add_argument("config", metavar="CONFIG", help="training TOML (see experiments/tvnn_training.toml)")
    train.add_argument("--set", metavar="SECTION.KEY=VALUE", action="append", default=[], help="override a value")
    train.add_argument("--end-to-end", action="store_true",
                       help="fine-tune a supervised TVNN through the closed loop (CONFIG like "
                       "experiments/tvnn_end_to_end.toml; training/tvnn_end_to_end.py)")
    train.add_argument("--out", metavar="DIR", help="with --end-to-end: log, checkpoints and tune.json (default: "
                       "runs/<config name>)")
    train.add_argument("--resume", action="store_true", help="with --end-to-end: continue from DIR's checkpoints")

    tune = commands.add_parser(
        "tune",
        help="tune controller gains by gradient descent through batches of closed-loop rollouts",
        description="Optimise the gains named in CONFIG (e.g. experiments/tune_circle.toml) with Adam on a weighted "
        "tracking/effort objective differentiated through randomised closed-loop rollouts; write DIR/tune.json "
        "(held-out metrics before/after), DIR/tuned.toml (the gains as a config fragment), DIR/log.jsonl and "
        "DIR/checkpoints/ (training/tune.py documents the config).",
    )
    tune.add_argument("config", metavar="CONFIG", help="tune TOML (see experiments/tune_circle.toml)")
    tune.add_argument("--out", metavar="DIR", required=True, help="output directory (created if missing)")
    tune.add_argument("--set", metavar="SECTION.KEY=VALUE", action="append", default=[], help="override a value")
    tune.add_argument("--resume", action="store_true", help="continue from the newest intact checkpoint in DIR")

    bench = commands.add_parser(
        "bench",
        help="benchmark the closed loop against a vectorised NumPy version",
        description="Closed-loop control steps per second of the tracked-vehicle loop at several batch sizes, "
        "forward and gradient, with compile time and peak memory, next to the same loop in vectorised NumPy.",
    )
    from jaxtrack import bench as bench_module

    bench_module.add_arguments(bench)

    wheel = commands.add_parser(
        "wheel",
        help="single-wheel testbed: rigid wheel on soil (Wong–Reece) over a slip sweep",
        description="Solve the vertical balance of a rigid wheel on a soil preset or inline Bekker–Wong parameters "
        "at each slip and print drawbar pull, driving torque, sinkage and entry angle (table or --json, SI units); "
        "plot them to --plot.",
    )
    from jaxtrack import wheel_cli

    wheel_cli.add_arguments(wheel)

    from jaxtrack import sweep as sweep_module

    sweep = commands.add_parser(
        "sweep",
        help="Monte-Carlo / grid sweep of one experiment variant, chunked over devices and processes",
        description="Run the rollouts of CONFIG (a sweep TOML: distributions over config values, see\n"
        "experiments/sweep_circle.toml and jaxtrack/sweep.py) in chunks over all local devices (and processes,\n"
        "with --coordinator); write DIR/table.npz, DIR/table.csv, DIR/summary.json, DIR/sweep.toml, chunk files\n"
        "and figures.",
        epilog=sweep_module.SWEEP_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sweep_module.add_arguments(sweep)
    replay = commands.add_parser(
        "replay",
        help="rerun one rollout of a sweep alone, with its trajectories, figures and metrics.json",
        description="Rebuild rollout INDEX of the sweep in SWEEP_DIR (same key, same sampled values) and write "
        "DIR/metrics.json (the form of jaxtrack run), DIR/config.toml, DIR/trajectories.npz and figures; its metrics "
        "equal row INDEX of SWEEP_DIR/table.npz.",
    )
    sweep_module.add_replay_arguments(replay)
    return parser


def _run(args) -> int:
    from jaxtrack import config, experiment

    cfg = config.load(args.config, args.set)
    experiment.run(cfg, args.out, figures=False if args.no_figures else None)
    return 0


def _config(args) -> int:
    from jaxtrack import config

    if args.schema:
        print(config.describe_schema())
        return 0
    if not args.config:
        raise JaxtrackError("config: give CONFIG or --schema")
    cfg = config.load(args.config, args.set)
    print(f"# config_sha256 = {cfg.sha256()}")
    print(config.to_toml(cfg.as_dict()))
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    try:
        if args.command == "run":
            return _run(args)
        if args.command == "config":
            return _config(args)
        if args.command == "train-tvnn":
            if args.end_to_end:
                from training import tvnn_end_to_end

                tvnn_end_to_end.run(args.config, args.out, args.set, resume=args.resume)
                return 0
            if args.out or args.resume:
                raise JaxtrackError("train-tvnn: --out and --resume apply to --end-to-end only")
            from training import train_tvnn

            train_tvnn.run(args.config, args.set)
            return 0
        if args.command == "tune":
            from training import tune

            tune.run(args.config, args.out, args.set, resume=args.resume)
            return 0
        if args.command in ("sweep", "replay"):
            from jaxtrack import sweep as sweep_module

            return sweep_module.run_cli(args) if args.command == "sweep" else sweep_module.replay_cli(args)
        if args.command == "wheel":
            from jaxtrack import wheel_cli

            return wheel_cli.run(args)
        from jaxtrack import bench

        return bench.run(args)
    except JaxtrackError as error:
        print(f"jaxtrack: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("jaxtrack: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
