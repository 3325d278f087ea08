"""`qpsfly` command line: a thin dispatcher over the subcommand modules.

Each area module exposes ``register(subparsers)``, adding its subcommands with
``parser.set_defaults(func=handler)``; a handler takes the parsed ``argparse.Namespace`` and
returns an exit code. Area modules import their heavy dependencies inside the handlers so
that ``qpsfly --help`` stays fast.

User-facing failures are :class:`qpsfly.errors.QpsflyError`: printed as one line
``qpsfly: error: ...`` on stderr, exit code 2 (or the error's own ``exit_code``).
"""

from __future__ import annotations

import argparse
import importlib
import re
import sys

from qpsfly import __version__
from qpsfly.errors import QpsflyError

#: (module, what it adds) in help order.
AREA_MODULES = (
    ("qpsfly.app.cli.terrain", "terrain build|info|synth"),
    ("qpsfly.app.cli.plan", "plan"),
    ("qpsfly.app.cli.sitl", "sitl"),
    ("qpsfly.app.cli.link", "upload, download, fly"),
    ("qpsfly.app.cli.logs", "check, report"),
    ("qpsfly.app.cli.demo", "demo"),
    ("qpsfly.app.cli.scale", "montecarlo, batch"),
)


#: A negative number, or a comma-separated list that starts with one (``-35.36,149.17,584``).
_NEGATIVE_VALUE = re.compile(r"^-(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?(,[-+]?[\d.eE+-]*)*$")


class _Parser(argparse.ArgumentParser):
    """argparse, but a value such as ``-35.363261,149.16523,584`` (a southern latitude, a
    western longitude, a wind component) is a value, not an unknown option.

    argparse only recognises plain negative numbers (``-35.3``); coordinates travel as
    comma-separated lists, so the matcher is widened. Subparsers inherit the class.
    """

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._negative_number_matcher = _NEGATIVE_VALUE


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="qpsfly",
        description="Fast and safe aerial payload transport: terrain, planning, SITL, logs.",
    )
    parser.add_argument("--version", action="version", version=f"qpsfly {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for module_name, _ in AREA_MODULES:
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            # An area not built yet; anything else missing is a real error.
            if exc.name and module_name.startswith(exc.name):
                continue
            raise
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run a command; ``argv`` None: this process's own arguments (``sys.argv[1:]``)."""
    if argv is None:  # the console script or ``python -m qpsfly``: one command per process
        from qpsfly.app.cli.startup import claim_process

        claim_process()
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except QpsflyError as exc:
        print(f"qpsfly: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print("qpsfly: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 1


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
