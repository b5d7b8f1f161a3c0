"""The command line's subcommands: argparse and validation only, each module ``add_parser(subparsers)`` and
``run(args) -> exit code``.  The top floor: nothing in the library imports it."""
