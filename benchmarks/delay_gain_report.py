"""The numbers of docs/sweeps.md#delay-and-actuator-gains from a run of scenarios/robustness_delay_gain.toml.

Reads OUT/sweep.json and OUT/records.jsonl of ``python -m orchestrator sweep
scenarios/robustness_delay_gain.toml --out OUT`` and writes, between the markers
``<!-- delay-gain:begin -->`` and ``<!-- delay-gain:end -->`` of docs/sweeps.md, per design and bond
kind: the verdict of every (delay, N) cell at nominal actuator gains with the growth rate of the
co-simulated loop, and the stable fraction of the actuator-gain draws per cell; plus the check of
the co-simulated subset; and copies the sweep's two figures to docs/figures (FIGURES). ``--print`` only prints
the text.

Run: python benchmarks/delay_gain_report.py results/robustness_delay_gain [--print]
"""
import argparse
import json
import os
import shutil
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DOC = os.path.join(ROOT, "docs", "sweeps.md")
BEGIN, END = "<!-- delay-gain:begin -->", "<!-- delay-gain:end -->"
#: the sweep's figure -> its copy in docs/figures (docs/sweeps.md shows the copies)
FIGURES = {"stability_delay_map.png": "delay_gain_stability_map.png", "gain_robustness.png": "delay_gain_robustness.png"}


def report(out: str) -> str:
    with open(os.path.join(out, "sweep.json")) as f:
        s = json.load(f)
    with open(os.path.join(out, "records.jsonl")) as f:
        recs = [json.loads(line) for line in f]
    maps = s["channel_maps"]
    lines = [f"Run of `{s['name']}`: {s['done']} samples ({s['failed']} failed), {s['wall_time_s']:.0f} s on "
             f"{s['workers']} workers; stability by {s['stability_decided_by']}.", ""]
    designs = list(dict.fromkeys(m["design"] for m in maps.values()))
    kinds = list(dict.fromkeys(m["bond_kind"] for m in maps.values()))
    delays = sorted({c["delay"] for m in maps.values() for c in m["nominal_gains"]})
    meshes = sorted({c["N"] for m in maps.values() for c in m["nominal_gains"]})
    head = "| design | bonds | N | " + " | ".join(f"T = {1e3 * d:g} ms" for d in delays) + " |"

    def table(title, what, fmt):
        out = [title, "", head, "|" + " --- |" * (3 + len(delays))]
        for dsg in designs:
            for kind in kinds:
                m = maps[f"{dsg}/{kind}"]
                for n in meshes:
                    cells = {c["delay"]: c for c in m[what] if c["N"] == n}
                    out.append(f"| {dsg} | {kind} | {n} | " + " | ".join(fmt(cells.get(d)) for d in delays) + " |")
        return out + [""]

    lines += table("Verdict at nominal actuator gains (growth rate of the co-simulated loop in 1/s; S stable, "
                   "U unstable), bond delay T (loop delay 2T) x true-plant mesh N:", "nominal_gains",
                   lambda c: "--" if c is None or c["stable"] is None else
                   f"{'S' if c['stable'] else 'U'} {c['eig_max_real']:+.1e}")
    if any(m["gain_draws"] for m in maps.values()):
        lines += table("Stable fraction of the actuator-gain draws (Latin hypercube in [0.5, 2]^3), per cell:",
                       "gain_draws", lambda c: "--" if c is None else f"{c['stable']}/{c['draws']}")
    tot = ["Totals per design and bond kind (every delay and mesh): stable cells at nominal gains, stable gain draws,",
           "and the same without delay (T = 0) and with a delay (T > 0):", "",
           "| design | bonds | nominal, all | draws, all | draws, T = 0 | draws, T > 0 |", "|" + " --- |" * 6]
    for dsg in designs:
        for kind in kinds:
            m = maps[f"{dsg}/{kind}"]
            nom, dr = m["nominal_gains"], m["gain_draws"]

            def frac(cells):
                return f"{sum(c['stable'] for c in cells)}/{sum(c['draws'] for c in cells)}"
            tot.append(f"| {dsg} | {kind} | {sum(bool(c['stable']) for c in nom)}/{len(nom)} | {frac(dr)} | "
                       f"{frac([c for c in dr if c['delay'] == 0])} | {frac([c for c in dr if c['delay'] > 0])} |")
    if any(m["gain_draws"] for m in maps.values()):
        lines += tot + [""]
    chk = s["eigen_vs_cosim"]
    cos = [r for r in recs if r.get("prediction_error") is not None]     # co-simulated (verdict may be undecided)
    lines.append(f"Co-simulated check: {len(cos)} samples co-simulated, {chk['checked']} of them decisive "
                 f"(|growth| x T_run/4 >= 0.1), verdicts agree on {chk['agree']} of {chk['checked']}.")
    return "\n".join(lines) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", help="the sweep's output folder")
    ap.add_argument("--print", action="store_true", help="print only, do not edit docs/sweeps.md")
    args = ap.parse_args(argv)
    text = report(args.out)
    if args.print:
        print(text)
        return 0
    with open(DOC) as f:
        doc = f.read()
    if BEGIN not in doc or END not in doc:
        print(f"{DOC}: markers {BEGIN} / {END} not found", file=sys.stderr)
        return 2
    head, rest = doc.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    with open(DOC, "w") as f:
        f.write(head + BEGIN + "\n" + text + END + tail)
    for src, dst in FIGURES.items():
        shutil.copyfile(os.path.join(args.out, src), os.path.join(ROOT, "docs", "figures", dst))
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
