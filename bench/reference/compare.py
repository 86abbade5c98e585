#!/usr/bin/env python3
"""Prints a Markdown table comparing `indoor-geonet bench --out ours.json` with
`bench.py --out reference.json`.

    python compare.py ours.json reference.json [--out table.md] [--note "text"]

ratio = ours / PyTorch seconds per iteration (below 1: indoor-geonet is faster). GFLOP is the
reference's FlopCounterMode count per iteration (the same work on both sides), so GFLOP/s
of both columns divide the same number. When a case's samples per iteration differ
(data_loading, if the two sides read different numbers of batches), seconds are compared
per sample and the row says so.
"""

from __future__ import annotations

import argparse
import json
import sys


def fmt(v, spec):
    return "-" if v is None else format(v, spec)


def table(ours, ref, note=None):
    o = {r["case"]: r for r in ours}
    p = {r["case"]: r for r in ref}
    cases = [r["case"] for r in ours] + [c for c in p if c not in o]
    lines = []
    torch_version = next((r.get("torch_version") for r in ref if r.get("torch_version")), "?")
    threads_o = sorted({r.get("threads") for r in ours})
    threads_p = sorted({r.get("threads") for r in ref})
    lines.append(f"indoor-geonet threads {threads_o}, PyTorch {torch_version} threads {threads_p}; "
                 f"median of {sorted({r.get('iterations') for r in ours + ref})} iterations after one warm-up."
                 + (f" {note}" if note else ""))
    lines.append("")
    lines.append("| case | ours (s) | PyTorch (s) | ours/PyTorch | GFLOP | ours GFLOP/s | PyTorch GFLOP/s | ours peak MiB | PyTorch peak MiB |")
    lines.append("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    footnotes = []
    for c in cases:
        a, b = o.get(c), p.get(c)
        so = a["seconds"] if a else None
        sp = b["seconds"] if b else None
        gflop = b.get("gflop") if b else None
        if gflop is not None and gflop <= 0:
            gflop = None
        ratio = None
        name = c
        if so and sp:
            if a["samples"] != b["samples"]:
                ratio = (so / a["samples"]) / (sp / b["samples"])
                name = f"{c} *"
                footnotes.append(f"* {c}: {a['samples']} samples per iteration (ours) vs {b['samples']} (PyTorch); the ratio is per sample.")
            else:
                ratio = so / sp
        gps_o = gflop / so if (gflop and so and (not b or a["samples"] == b["samples"])) else None
        gps_p = gflop / sp if (gflop and sp) else None
        lines.append(f"| {name} | {fmt(so, '.4f')} | {fmt(sp, '.4f')} | {fmt(ratio, '.2f')} | {fmt(gflop, '.2f')} | "
                     f"{fmt(gps_o, '.1f')} | {fmt(gps_p, '.1f')} | {fmt(a.get('peak_mib') if a else None, '.0f')} | {fmt(b.get('peak_mib') if b else None, '.0f')} |")
    if footnotes:
        lines.append("")
        lines.extend(footnotes)
    return "\n".join(lines) + "\n"


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("ours", help="JSON of indoor-geonet bench --out")
    p.add_argument("reference", help="JSON of bench.py --out")
    p.add_argument("--out", help="also write the table to this file")
    p.add_argument("--note", help="a sentence to add under the table's header line")
    args = p.parse_args()
    text = table(json.load(open(args.ours)), json.load(open(args.reference)), args.note)
    sys.stdout.write(text)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text)


if __name__ == "__main__":
    main()
