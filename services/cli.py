"""The ``pfc`` command line: one entry point, subcommands registered by modules.

Each ``services.cli_*`` module exposes ``register(subparsers)`` and keeps its
heavy imports inside the handlers, so ``pfc --help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import sys

_COMMAND_MODULES = (
    "services.cli_bench", "services.cli_windid", "services.cli_serve", "services.cli_up", "services.cli_record",
    "services.cli_export", "services.cli_view", "services.cli_design", "services.cli_calibrate",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="pfc",
        description="Predictive Fourier Control: bench simulator, real-time loop over Zenoh, wind ID, tools.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in _COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name != name:
                raise
            continue
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "handler", None):
        parser.print_help()
        return 2
    try:
        return int(args.handler(args) or 0)
    except KeyboardInterrupt:
        return 130
    except Exception as exc:  # noqa: BLE001 - the CLI's job is a clear message, not a traceback
        from services.config import ConfigError

        if isinstance(exc, (ConfigError, FileNotFoundError, ValueError)):
            print(f"pfc: error: {exc}", file=sys.stderr)
            return 2
        raise


if __name__ == "__main__":
    sys.exit(main())
