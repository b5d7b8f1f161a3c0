"""Regenerate the controller comparison of docs/controllers.md: every controller over the paper's masses and many
seeds on both plant presets, and each controller's critical motor lag and latency from the linearised loop.

    python sweeps/controller_comparison.py --out results/controllers [--seeds 16] [--seed 100]
        [--controllers pd,smc,mpc,mpc-actuated,pid-antiswing,smc-adaptive] [--plants realistic,paper]
        [--gains DIR] [--stability] [--markdown FILE]

Each plant is one ``quadload sweep --controllers ... --masses paper --plant P --seeds N --seed S`` (its folder
``OUT/P``; a finished sweep is not re-run: the sweep resumes), so the numbers are the command line's.  The
seeds start at ``--seed`` (100 by default), away from the tuner's (0 ..) and its held-out seeds (1000 ..).
With ``--gains DIR`` every controller whose ``DIR/<name>.json`` exists (a ``quadload tune`` gains file) flies
those gains instead of its defaults, under the name ``<name>+tuned``, beside the defaults.  ``--stability``
adds ``quadload stability --sweep motor-tau=...`` and ``--sweep latency=...`` at 0.3 kg on the realistic
vehicle for every smooth controller (``smc`` switches discontinuously: its ``smc-sat`` stands in), written to
``OUT/stability.json`` and drawn in ``OUT/stability.png``.  The markdown (stdout, or ``--markdown FILE``)
holds, per plant, mean +- std and worst over seeds of the horizontal e_max, the altitude e_max, the largest
roll and pitch, the swing RMS and settling time, and the fatal share.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import subprocess
import sys

CONTROLLERS = ("pd", "smc", "mpc", "mpc-actuated", "pid-antiswing", "smc-adaptive")
#: (column of seeds_summary.csv, heading, scale, format)
COLUMNS = (("e_max_m", "e_max mm", 1e3, "{:.1f}"), ("e_max_z_m", "e_z max mm", 1e3, "{:.0f}"),
           ("phi_max_deg", "Phi max deg", 1.0, "{:.2f}"), ("theta_max_deg", "Theta max deg", 1.0, "{:.2f}"),
           ("swing_rms_deg", "swing RMS deg", 1.0, "{:.2f}"), ("t_swing_settle_s", "swing settle s", 1.0, "{:.1f}"))
MOTOR_TAUS = "0:0.08:9"
LATENCIES = "0,0.01,0.02,0.04"


def _run(cmd: list, log) -> None:
    print("$ " + " ".join(cmd), file=log, flush=True)
    subprocess.run(cmd, check=True)


def _sweep(args, plant: str, controllers: list, extra: list) -> str:
    out = os.path.join(args.out, plant)
    os.makedirs(args.out, exist_ok=True)
    resume = ["--resume"] if os.path.exists(os.path.join(out, "manifest.json")) else []
    _run(["quadload", "sweep", *resume, "--controllers", ",".join(controllers), "--masses", "paper", "--plant", plant,
          "--seeds", str(args.seeds), "--seed", str(args.seed), "--out", out, "--no-progress", *extra], sys.stderr)
    return os.path.join(out, "seeds_summary.csv")


def _rows(path: str, rename: str | None = None) -> list:
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    for r in rows:
        if rename:
            r["controller"] = rename
    return rows


def _tuned_rows(args, plant: str) -> list:
    """Rows of every tuned gains file in ``--gains``, each its own sweep (a gains file is per controller)."""
    rows = []
    for name in args.controllers:
        path = os.path.join(args.gains, f"{name}.json") if args.gains else ""
        if path and os.path.exists(path):
            sub = argparse.Namespace(**{**vars(args), "out": os.path.join(args.out, f"tuned-{name}")})
            rows += _rows(_sweep(sub, plant, [name], ["--gains", path]), rename=f"{name}+tuned")
    return rows


#: a mean or worst beyond this (in the table's unit) is a run that diverged
DIVERGED = 1e5


def _number(v: float, fmt: str) -> str:
    return "diverged" if not abs(v) < DIVERGED else fmt.format(v)


def _cell(row: dict, col: str, scale: float, fmt: str) -> str:
    mean, std, worst = (float(row[f"{col}_{k}"]) * scale for k in ("mean", "std", "max"))
    if not abs(mean) < DIVERGED:
        return "diverged"
    return f"{fmt.format(mean)} +- {_number(std, fmt)} ({_number(worst, fmt)})"


def markdown_table(rows: list, plant: str, masses=None) -> str:
    """One plant's table: a row per (controller, mass), mean +- std (worst) over seeds."""
    head = ["controller", "m_L kg", *(c[1] for c in COLUMNS), "fatal"]
    lines = [f"**{plant} plant**", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        if masses is not None and float(r["load_mass_kg"]) not in masses:
            continue
        cells = [r["controller"], f"{float(r['load_mass_kg']):g}", *(_cell(r, *c[:1], *c[2:]) for c in COLUMNS),
                 f"{float(r['fatal_fraction']):.2f}"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def worst_table(rows: list, plant: str) -> str:
    """Per controller over every mass: the worst horizontal e_max, the worst |altitude| e_max, the fatal share."""
    by = {}
    for r in rows:
        by.setdefault(r["controller"], []).append(r)
    lines = [f"**{plant} plant, over all masses**", "", "| controller | worst e_max mm | worst e_z max mm | "
             "mean swing RMS deg | fatal runs |", "|---|---|---|---|---|"]
    for name, rs in by.items():
        n = sum(int(r["n"]) for r in rs)
        fatal = sum(round(float(r["fatal_fraction"]) * int(r["n"])) for r in rs)
        lines.append(f"| {name} | {_number(max(float(r['e_max_m_max']) for r in rs) * 1e3, '{:.1f}')} | "
                     f"{_number(max(float(r['e_max_z_m_max']) for r in rs) * 1e3, '{:.0f}')} | "
                     f"{_number(sum(float(r['swing_rms_deg_mean']) for r in rs) / len(rs), '{:.2f}')} | "
                     f"{fatal} / {n} |")
    return "\n".join(lines) + "\n"


def _stability(args) -> dict:
    """``{controller: {sweep: quadload stability --json's object, or {"error": its line}}}``."""
    out = {}
    for name in args.controllers:
        law = "smc-sat" if name == "smc" else name
        out[law] = {}
        for sweep, values in (("motor-tau", MOTOR_TAUS), ("latency", LATENCIES)):
            cmd = ["quadload", "stability", "--controller", law, "--plant", "realistic", "--load-mass", "0.3",
                   "--sweep", f"{sweep}={values}", "--json"]
            print("$ " + " ".join(cmd), file=sys.stderr, flush=True)
            res = subprocess.run(cmd, capture_output=True, text=True)
            out[law][sweep] = json.loads(res.stdout) if res.returncode == 0 else {"error": res.stderr.strip()}
    return out


def stability_figure(results: dict, path: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, (sweep, unit) in zip(axes, (("motor-tau", "motor time constant, ms"), ("latency", "mocap latency, ms"))):
        for i, (name, res) in enumerate(results.items()):
            r = res.get(sweep, {})
            if "values" in r:  # growth rate ln(rho)/T: comparable across cycle lengths
                rate = [math.log(rho) / r["cycle_s"] for rho in r["spectral_radius"]]
                ax.plot([v * 1e3 for v in r["values"]], rate, marker="o", label=name, color=f"C{i}")
        ax.axhline(0.0, color="k", lw=0.8)
        ax.set_xlabel(unit)
        ax.set_ylabel("dominant mode's growth rate, 1/s (> 0: unstable)")
        ax.set_title(f"realistic vehicle, 0.3 kg: {sweep}")
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def stability_table(results: dict) -> str:
    lines = ["| controller | cycle ms | critical motor tau ms | critical latency ms |", "|---|---|---|---|"]
    for name, res in results.items():
        cells = []
        for sweep, top in (("motor-tau", MOTOR_TAUS.split(":")[1]), ("latency", LATENCIES.split(",")[-1])):
            r = res.get(sweep, {})
            if "error" in r:
                cells.append("refused: " + r["error"][:60])
            else:
                c = r.get("critical_value")
                cells.append(f"> {float(top) * 1e3:g} (none)" if c is None else f"{c * 1e3:.1f}")
        cyc = next((r["cycle_s"] * 1e3 for r in res.values() if "cycle_s" in r), float("nan"))
        lines.append(f"| {name} | {cyc:g} | {cells[0]} | {cells[1]} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True)
    p.add_argument("--seeds", type=int, default=16)
    p.add_argument("--seed", type=int, default=100)
    p.add_argument("--controllers", default=",".join(CONTROLLERS))
    p.add_argument("--plants", default="realistic,paper")
    p.add_argument("--gains", default=None, help="folder of tuned gains files <controller>.json")
    p.add_argument("--stability", action="store_true")
    p.add_argument("--markdown", default=None)
    args = p.parse_args(argv)
    args.controllers = args.controllers.split(",")
    text = []
    for plant in filter(None, args.plants.split(",")):
        rows = _rows(_sweep(args, plant, args.controllers, [])) + _tuned_rows(args, plant)
        text += [worst_table(rows, plant), markdown_table(rows, plant, masses=(0.05, 0.2, 0.35, 0.5))]
    if args.stability:
        res = _stability(args)
        os.makedirs(args.out, exist_ok=True)
        with open(os.path.join(args.out, "stability.json"), "w") as f:
            json.dump(res, f, indent=1)
        stability_figure(res, os.path.join(args.out, "stability.png"))
        text.append(stability_table(res))
    md = "\n".join(text)
    if args.markdown:
        with open(args.markdown, "w") as f:
            f.write(md)
    else:
        print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
