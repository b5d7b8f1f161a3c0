"""TRANSITIONAL wrapper of quadload sweep (replaced by the sweep package's command)."""
from .. import bigsweep


def add_parser(sub):
    p = sub.add_parser("sweep", help="batched sweeps over grids of load mass, cable length, thrust, gains "
                                     "(Tables 3, 4 for the paper's masses)")
    bigsweep.add_sweep_arguments(p)
    return p


def run(args):
    return bigsweep.cmd_sweep(args)
