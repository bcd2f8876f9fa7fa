"""``cellctl config FILE``: validate a cellctl.toml and print the effective values."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys

from cellctl.config import ConfigError, load_config


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", nargs="?", help="cellctl.toml to check (default: the built-in defaults)")
    parser.add_argument("--json", action="store_true", help="print the effective configuration as JSON")


def main(args: argparse.Namespace) -> int:
    try:
        config = load_config(args.file)
    except ConfigError as exc:
        print(f"cellctl config: invalid configuration: {exc}", file=sys.stderr)
        return 1
    values = dataclasses.asdict(config)
    if args.json:
        print(json.dumps(values, indent=2, sort_keys=True))
    else:
        for section, fields in values.items():
            print(f"[{section}]")
            for key, value in fields.items():
                print(f"{key} = {json.dumps(value)}")
            print()
    print(f"# {args.file or 'defaults'}: valid, sha256 {config.digest()[:16]}", file=sys.stderr)
    return 0
