"""TRANSITIONAL wrapper of quadload tune."""
from .. import tune as _t


def add_parser(sub):
    return _t.add_tune_parser(sub)


def run(args):
    return _t.cmd_tune(args)
