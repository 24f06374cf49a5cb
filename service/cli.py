"""The `tessera` command: renderer commands (render, demo), service commands (serve, worker, submit), bench."""

from __future__ import annotations

import argparse
import sys


def build_parser() -> argparse.ArgumentParser:
    """Return the argument parser with every subcommand registered."""
    from renderer import cli as renderer_cli

    parser = argparse.ArgumentParser(prog="tessera", description="Tessera: a distribution ray tracer and render service")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    renderer_cli.register(sub)
    try:
        from service import commands as service_commands
    except ImportError:  # the service layer is optional for a renderer-only install
        service_commands = None
    if service_commands is not None:
        service_commands.register(sub)
    # `tessera bench ...` is dispatched in main() before parsing; listed here for --help
    sub.add_parser("bench", help="run the benchmarks in bench/: tessera bench [SUITE ...] [--quick] (see bench/README.md)")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the `tessera` command line; return the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["bench"]:  # everything after `bench` belongs to the bench runner (argparse would eat --quick)
        from bench.__main__ import main as bench_main

        return int(bench_main(argv[1:], prog="tessera bench") or 0)
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


# commands after which the `tessera` process leaves without the interpreter's teardown (renderer/runtime.py)
RENDER_COMMANDS = ("render", "demo")


def entry() -> None:
    """The `tessera` console script: run `main`; after a render command, exit without the interpreter's teardown."""
    from renderer.runtime import exit_now, one_blas_thread

    one_blas_thread()  # before anything imports numpy (renderer/runtime.py)
    status = main()
    if sys.argv[1:2] and sys.argv[1] in RENDER_COMMANDS:
        exit_now(status)
    sys.exit(status)


if __name__ == "__main__":
    entry()
