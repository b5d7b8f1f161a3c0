"""TRANSITIONAL (removed when bigsweep.py, critical_mass.py and tune.py have moved to their packages):
the old private names of cli.py, for the modules not yet moved."""
from .commands.common import (DT_MAX, CLIError, Parser as _Parser, add_plant_args as _add_plant_args,  # noqa: F401
                              finite_float as _finite_float, load_estimate as _le, output_dir, plant_setup as _common_setup)
from .commands.common import build_controller, sim_config as _config  # noqa: F401


def check_output_dir(path, flag="--out"):
    return output_dir(path, flag)


def _load_estimate(args):
    return _le(args.load_estimate)


def _controller(args, name):
    return build_controller(name, dt=args.dt, switching=args.switching, x64=args.x64)


def main(argv=None, parser=None):
    import sys
    try:
        args = parser.parse_args(argv)
        from .bigsweep import cmd_sweep
        return cmd_sweep(args)
    except CLIError as e:
        print(f"quadload: error: {e}", file=sys.stderr)
        return 2
