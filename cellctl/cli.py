"""The ``cellctl`` command line: one subcommand per module, imported only when used.

Each subcommand module exposes ``add_arguments(parser)`` and ``main(args) -> int``. Keeping the
imports lazy keeps torch and the web stack off the paths that do not need them.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# name -> (module, one-line help)
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("cellctl.demo", "run the simulated cell end to end (the README's main job)"),
    "safety-demo": ("cellctl.safety_demo", "scripted SSM scene in virtual time, printed as a table"),
    "sim": ("sim_backend.cli", "serve a simulated UR10e on loopback (RTDE, script, dashboard)"),
    "run": ("cellctl.run", "run the cell: control loop, web API, supervisor"),
    "audit": ("cellctl.audit", "re-check a safety trace against the ISO/TS 15066 bound"),
    "predict": ("cellctl.predictor.cli", "one forecast of a scenario file"),
    "gestures": ("cellctl.gestures.cli", "train or evaluate the gesture classifier"),
    "fusion": ("cellctl.fusion.cli", "train or evaluate the fused-command classifier"),
    "experiment": ("cellctl.experiment.cli", "the paper's experiment in simulation"),
    "config": ("cellctl.config_cli", "validate a cellctl.toml and print the effective values"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="cellctl", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (_module, help_text) in SUBCOMMANDS.items():
        sub.add_parser(name, help=help_text, add_help=False)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    if not argv or argv[0] not in SUBCOMMANDS:
        parser.print_help()
        return 0 if not argv or argv[0] in ("-h", "--help") else 2
    name, rest = argv[0], argv[1:]
    module = importlib.import_module(SUBCOMMANDS[name][0])
    sub_parser = argparse.ArgumentParser(prog=f"cellctl {name}", description=SUBCOMMANDS[name][1])
    module.add_arguments(sub_parser)
    return int(module.main(sub_parser.parse_args(rest)) or 0)


if __name__ == "__main__":
    sys.exit(main())
