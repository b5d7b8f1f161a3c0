"""TRANSITIONAL wrapper of quadload critical-mass."""
from .. import critical_mass as _cm


def add_parser(sub):
    return _cm.add_critical_mass_parser(sub)


def run(args):
    return _cm.cmd_critical_mass(args)
