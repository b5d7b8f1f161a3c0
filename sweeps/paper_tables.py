"""Regenerate the numbers of docs/reproduction.md: the paper's comparison for both knowledge settings.

    python sweeps/paper_tables.py [--out results/paper] [--markdown docs/reproduction_results.md]

Runs PD, SMC (sign, as in the paper, and the boundary-layer 'sat' variant) and MPC (offset-free and plain
estimator) over the paper's 11 load masses, once with controllers that know only m_q and once with the
true load mass given, writes each sweep's results.csv, and writes a markdown file with the tables and each
of the paper's claims evaluated from these numbers (nothing here is typed in by hand but the paper's own
values).
"""

from __future__ import annotations

import argparse
import io
import os
import sys

import numpy as np

from quadload_jax.model import plant
from quadload_jax.controllers.registry import get_controller
from quadload_jax.io import atomic_write
from quadload_jax.missions.square import square_mission
from quadload_jax.paper import PAPER_MASSES, PAPER_TABLE3, PAPER_TABLE4, run_comparison
from quadload_jax.model.params import make_params
from quadload_jax.simulation.rollout import SimConfig

CONTROLLERS = ("pd", "smc", "smc-sat", "mpc", "mpc-plain")


def _series(rows, ctrl, key):
    sel = sorted((r for r in rows if r["controller"] == ctrl), key=lambda r: r["load_mass_kg"])
    return np.array([r[key] for r in sel]), np.array([r["status"] & plant.STATUS_FATAL for r in sel])


def _reduction(rows, ctrl, key):
    """Mean over masses of 1 - metric(ctrl)/metric(pd), in % (the paper's 'reduces ... by')."""
    a, bad_a = _series(rows, ctrl, key)
    b, _ = _series(rows, "pd", key)
    ok = (bad_a == 0) & (b > 0)
    return 100.0 * float(np.mean(1.0 - a[ok] / b[ok])) if ok.any() else float("nan")


def claims(rows) -> list:
    """(claim, verdict, evidence) for the paper's claims, evaluated on ``rows``."""
    e = {c: _series(rows, c, "e_max_m")[0] for c in CONTROLLERS}
    ts = {c: _series(rows, c, "t_smax_s")[0] for c in CONTROLLERS}
    phi = {c: _series(rows, c, "phi_max_deg")[0] for c in CONTROLLERS}
    out = []
    order = bool(np.all(e["mpc"] < e["smc"]) and np.all(e["smc"] < e["pd"]))
    order_sat = bool(np.all(e["mpc"] < e["smc-sat"]) and np.all(e["smc-sat"] < e["pd"]))
    out.append(("MPC < SMC < PD in e_max at every mass", "reproduced" if order else "not reproduced",
                f"e_max mm, mean over masses: PD {1e3 * e['pd'].mean():.2f}, SMC(sign) {1e3 * e['smc'].mean():.2f}, "
                f"SMC(sat) {1e3 * e['smc-sat'].mean():.2f}, MPC {1e3 * e['mpc'].mean():.2f}; "
                f"with SMC(sat) the order holds: {order_sat}"))
    for c, ts_paper, e_paper in (("smc", 42.9, 21.9), ("mpc", 72.1, 66.4)):
        rt, re = _reduction(rows, c, "t_smax_s"), _reduction(rows, c, "e_max_m")
        hits = (abs(rt - ts_paper) < 10) + (abs(re - e_paper) < 10)
        verdict = ("reproduced", "partly reproduced (one of the two within 10 points)", "not reproduced")[2 - hits]
        extra = ""
        if c == "smc":
            extra = (f"; SMC(sat): t_smax {_reduction(rows, 'smc-sat', 't_smax_s'):+.1f} %, "
                     f"e_max {_reduction(rows, 'smc-sat', 'e_max_m'):+.1f} %")
        out.append((f"{c.upper()} cuts t_smax by {ts_paper} % and e_max by {e_paper} % against PD", verdict,
                    f"ours: t_smax {rt:+.1f} %, e_max {re:+.1f} % (mean of per-mass reductions){extra}"))
    flat = {c: (e[c].max() - e[c].min()) / e[c].mean() for c in ("pd", "smc", "mpc")}
    ok = all(v < 0.1 for v in flat.values())
    out.append(("e_max nearly flat in load mass (paper: +2 % from 0.005 to 0.5 kg)",
                "reproduced" if ok else "not reproduced",
                "spread (max-min)/mean: " + ", ".join(f"{c.upper()} {100 * v:.0f} %" for c, v in flat.items())))
    grow = {c: float(np.corrcoef(np.array(PAPER_MASSES), ts[c])[0, 1]) for c in ("pd", "smc", "smc-sat", "mpc")}
    mpc_spread = (ts["mpc"].max() - ts["mpc"].min())
    ok = grow["pd"] > 0.8 and grow["smc"] > 0.8 and mpc_spread < 0.05
    out.append(("t_smax grows with mass for PD and SMC, constant for MPC", "reproduced" if ok else "not reproduced",
                "correlation of t_smax with mass: " + ", ".join(f"{c.upper()} {v:+.2f}" for c, v in grow.items())
                + f"; MPC t_smax range {ts['mpc'].min():.2f}-{ts['mpc'].max():.2f} s"))
    largest = max(("pd", "smc", "mpc"), key=lambda c: phi[c].mean())
    out.append(("Phi_max largest for MPC", "reproduced" if largest == "mpc" else "not reproduced",
                "mean Phi_max deg: " + ", ".join(f"{c.upper()} {phi[c].mean():.3f}" for c in ("pd", "smc", "smc-sat", "mpc"))))
    return out


def _row(rows, controller, mass):
    return next(r for r in rows if r["controller"] == controller and abs(r["load_mass_kg"] - mass) < 1e-12)


def _mark(r):
    return " (!)" if r["status"] & plant.STATUS_FATAL else ""


def markdown(results: dict) -> str:
    buf = io.StringIO()
    w = lambda s="": buf.write(s + "\n")  # noqa: E731
    w("# Reproduction results (generated by `python sweeps/paper_tables.py`; do not edit by hand)")
    w()
    for setting, rows in results.items():
        w(f"## Controllers {setting}")
        w()
        w("| m_L (kg) | " + " | ".join(f"{c} e_max (mm)" for c in CONTROLLERS) + " | paper PD / SMC / MPC (mm) |")
        w("|---" * (len(CONTROLLERS) + 2) + "|")
        for m in PAPER_MASSES:
            cells = [f"{1e3 * r['e_max_m']:.2f}{_mark(r)}" for r in (_row(rows, c, m) for c in CONTROLLERS)]
            paper = " / ".join(f"{1e3 * v:.1f}" for v in PAPER_TABLE3[m])
            w(f"| {m:g} | " + " | ".join(cells) + f" | {paper} |")
        w()
        w("| m_L (kg) | " + " | ".join(f"{c} Φ_max (°) / t_smax (s)" for c in CONTROLLERS)
          + " | paper PD / SMC / MPC |")
        w("|---" * (len(CONTROLLERS) + 2) + "|")
        for m in PAPER_MASSES:
            cells = [f"{r['phi_max_deg']:.3f} / {r['t_smax_s']:.2f}{_mark(r)}"
                     for r in (_row(rows, c, m) for c in CONTROLLERS)]
            paper = " / ".join(f"{a:.2f}, {b:.2f} s" for a, b in PAPER_TABLE4[m])
            w(f"| {m:g} | " + " | ".join(cells) + f" | {paper} |")
        w()
        w("| m_L (kg) | " + " | ".join(f"{c} e_z (mm)" for c in CONTROLLERS) + " |")
        w("|---" * (len(CONTROLLERS) + 1) + "|")
        for m in PAPER_MASSES:
            cells = [f"{1e3 * _row(rows, c, m)['e_max_z_m']:.1f}" for c in CONTROLLERS]
            w(f"| {m:g} | " + " | ".join(cells) + " |")
        w()
        w("(!) = fatal status bit (diverged, slack cable or load above the vehicle): numbers not valid.")
        w()
        w("| claim | verdict | our numbers |")
        w("|---|---|---|")
        for claim, verdict, evidence in claims(rows):
            w(f"| {claim} | **{verdict}** | {evidence} |")
        w()
    return buf.getvalue()


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="results/paper", help="directory for the two sweeps' CSV files")
    ap.add_argument("--markdown", default="docs/reproduction_results.md")
    args = ap.parse_args(argv)
    params, mission = make_params(0.3), square_mission()
    controllers = {c: get_controller(c) for c in CONTROLLERS}
    configs = {c: SimConfig(log_every=max(10, ctrl.control_every)) for c, (ctrl, _) in controllers.items()}
    results = {}
    for setting, estimate in (("knowing only m_q (default)", False), ("given the true load mass", True)):
        out = os.path.join(args.out, "estimate" if estimate else "nominal")
        os.makedirs(out, exist_ok=True)
        print(f"\n=== controllers {setting} ===", flush=True)
        results[setting] = run_comparison(controllers, list(PAPER_MASSES), params, mission, configs, out,
                                          estimate_load=estimate, figures=not estimate, file=sys.stdout)
        for claim, verdict, evidence in claims(results[setting]):
            print(f"- {claim}: {verdict} ({evidence})")
    os.makedirs(os.path.dirname(os.path.abspath(args.markdown)), exist_ok=True)
    atomic_write(args.markdown, markdown(results))
    print(f"\nwrote {args.markdown}")


if __name__ == "__main__":
    main()
