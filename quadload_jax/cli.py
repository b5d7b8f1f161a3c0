"""Command-line interface ``quadload``: ``simulate`` (one closed loop), ``sweep`` (batched grids, the paper's
comparison), ``critical-mass`` (the heaviest flyable load), ``tune`` (gradient gain tuning) and ``flight``
(measured flights as ground truth).

Every bad input is refused at the boundary with one line on stderr and exit code 2; outputs are written
atomically (a temporary file renamed into place), so nothing is half-written.
"""

from __future__ import annotations

import sys

from .commands import critical_mass, flight, simulate, stability, sweep, tune, view
from .commands.compile_cache import set_compile_cache
from .commands.common import CLIError, Parser

#: subcommand -> its module in :mod:`quadload_jax.commands` (``add_parser``, ``run``).
COMMANDS = {"simulate": simulate, "sweep": sweep, "critical-mass": critical_mass, "tune": tune,
            "stability": stability, "flight": flight, "view": view}


def build_parser() -> Parser:
    """The ``quadload`` parser with every subcommand."""
    parser = Parser(prog="quadload", description=" ".join(__doc__.split("\n\n")[0].split()))
    sub = parser.add_subparsers(dest="command", parser_class=Parser)
    for module in COMMANDS.values():
        module.add_parser(sub)
    for command in sub.choices.values():
        command.add_argument("--compile-cache", default=None, metavar="DIR|off",
                             help="directory of the on-disk cache of compiled programs, or 'off' (default: "
                                  "$QUADLOAD_COMPILE_CACHE, else ~/.cache/quadload_jax/xla): a later run of "
                                  "the same programs loads them instead of compiling")
    return parser


def main(argv=None) -> int:
    """Entry point of ``quadload``: parse, run the subcommand, turn a :class:`CLIError` into one line on
    stderr and exit code 2 (130 on Ctrl-C)."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        if args.command is None:
            parser.print_help()
            return 2
        set_compile_cache(args.compile_cache)
        return COMMANDS[args.command].run(args)
    except CLIError as e:
        print(f"quadload: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("quadload: interrupted", file=sys.stderr)
        return 130


def standalone_main(command: str, argv=None) -> int:
    """``python -m quadload_jax.<module> OPTIONS``: the same as ``quadload <command> OPTIONS``."""
    return main([command] + list(sys.argv[1:] if argv is None else argv))


if __name__ == "__main__":
    sys.exit(main())
