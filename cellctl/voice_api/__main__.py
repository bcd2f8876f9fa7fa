"""``python -m cellctl.voice_api``: the voice API on its own, over an in-memory cell link.

For developing an HMI or trying the skill with an offline Alexa client (virtual-alexa): nothing
reaches a robot; voice inputs and loop commands stay in memory (``GET /v1/audit`` shows them),
and robot prompts are created with ``POST /v1/prompts`` (controller scope). The real cell is
``cellctl run``, whose web process serves the same app over the loop's channels.
"""

from __future__ import annotations

import argparse
import logging
import sys

from cellctl.cell_link import LocalCellLink
from cellctl.config import ConfigError, load_config
from cellctl.voice_api.app import create_app, serve


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m cellctl.voice_api", description=__doc__.splitlines()[0])
    parser.add_argument("--config", help="a cellctl.toml (default: the built-in defaults)")
    parser.add_argument("--host", help="bind address (default: voice.bind_host, 127.0.0.1)")
    parser.add_argument("--port", type=int, help="port (default: voice.port)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        app = create_app(load_config(args.config), LocalCellLink())
    except ConfigError as exc:
        print(f"cellctl voice API: {exc}", file=sys.stderr)
        return 2
    serve(app, args.host, args.port)
    return 0


if __name__ == "__main__":
    sys.exit(main())
