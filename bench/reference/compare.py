#!/usr/bin/env python3
"""Prints a Markdown table comparing `indoor-geonet bench --out ours.json` with
`bench.py --out reference.json`.

    python compare.py ours.json reference.json [--out table.md] [--note "text"]

ratio = ours / PyTorch seconds per iteration (below 1: indoor-geonet is faster). GFLOP is the
reference's FlopCounterMode count per iteration (the same work on both sides), so GFLOP/s
of both columns divide the same number. When a case's samples per iteration differ
(data_loading, if the two sides read different numbers of batches), seconds are compared
per sample and the row says so.

When both sides ran `sgemm_2048` (one 2048x2048 product, each side's practical ceiling
on this machine), each case's GFLOP/s is also given as a share of its own side's SGEMM rate.

With several records per case (run.sh --rounds R: each tagged with its `round`), each side's
seconds are the median over its rounds, the ratio is the median of the per-round ratios (each
round's two runs were back to back, so the machine's drift cancels in it), and a column gives
the ratios' range.
"""

from __future__ import annotations

import argparse
import json
import sys


def fmt(v, spec):
    return "-" if v is None else format(v, spec)


def median(values):
    """The element len/2 of the sorted values (as src/bench.rs and bench.py take it)."""
    return sorted(values)[len(values) // 2]


def by_case(records):
    """Each case's records in the order first seen (several where there were rounds)."""
    grouped = {}
    for r in records:
        grouped.setdefault(r["case"], []).append(r)
    return grouped


def summary(records):
    """One record standing for a case's rounds: the median round's by seconds."""
    return sorted(records, key=lambda r: r["seconds"])[len(records) // 2]


def round_ratios(a_records, b_records):
    """ours/PyTorch per round (per sample where the samples differ), rounds both sides ran."""
    b_by_round = {r.get("round"): r for r in b_records}
    out = []
    for a in a_records:
        b = b_by_round.get(a.get("round"))
        if b and a["seconds"] and b["seconds"]:
            out.append((a["seconds"] / a["samples"]) / (b["seconds"] / b["samples"]))
    return out


def table(ours, ref, note=None):
    og, pg = by_case(ours), by_case(ref)
    rounds = max([len({r.get("round") for r in v}) for v in list(og.values()) + list(pg.values())] or [1])
    o = {c: summary(v) for c, v in og.items()}
    p = {c: summary(v) for c, v in pg.items()}
    cases = list(og) + [c for c in pg if c not in og]
    lines = []
    torch_version = next((r.get("torch_version") for r in ref if r.get("torch_version")), "?")
    threads_o = sorted({r.get("threads") for r in ours})
    threads_p = sorted({r.get("threads") for r in ref})
    lines.append(f"indoor-geonet threads {threads_o}, PyTorch {torch_version} threads {threads_p}; "
                 f"median of {sorted({r.get('iterations') for r in ours + ref})} iterations after one warm-up."
                 + (f" {rounds} interleaved rounds: seconds are each side's median round, ours/PyTorch the median of the per-round ratios, with their range." if rounds > 1 else "")
                 + (f" {note}" if note else ""))
    def sgemm_rate(side):
        r = side.get("sgemm_2048")
        gflop = (r or {}).get("gflop") or (2.0 * 2048 ** 3 / 1e9)
        return gflop / r["seconds"] if r and r.get("seconds") else None

    ceiling_o, ceiling_p = sgemm_rate(o), sgemm_rate(p)
    if ceiling_o or ceiling_p:
        lines.append(f"SGEMM ceiling (sgemm_2048): ours {fmt(ceiling_o, '.1f')} GFLOP/s, PyTorch {fmt(ceiling_p, '.1f')} GFLOP/s.")
    lines.append("")
    extra = " ratio range |" if rounds > 1 else ""
    lines.append("| case | ours (s) | PyTorch (s) | ours/PyTorch |" + extra + " GFLOP | ours GFLOP/s | PyTorch GFLOP/s | ours % of SGEMM | PyTorch % of SGEMM | ours peak MiB | PyTorch peak MiB |")
    lines.append("|---|---:|---:|---:|" + ("---:|" if rounds > 1 else "") + "---:|---:|---:|---:|---:|---:|---:|")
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
        ratios = round_ratios(og.get(c, []), pg.get(c, []))
        if len(ratios) > 1:
            ratio = median(ratios)
        spread = f" {min(ratios):.2f}-{max(ratios):.2f} |" if len(ratios) > 1 else (" - |" if rounds > 1 else "")
        gps_o = gflop / so if (gflop and so and (not b or a["samples"] == b["samples"])) else None
        gps_p = gflop / sp if (gflop and sp) else None
        share_o = 100.0 * gps_o / ceiling_o if (gps_o and ceiling_o) else None
        share_p = 100.0 * gps_p / ceiling_p if (gps_p and ceiling_p) else None
        lines.append(f"| {name} | {fmt(so, '.4f')} | {fmt(sp, '.4f')} | {fmt(ratio, '.2f')} |{spread} {fmt(gflop, '.2f')} | "
                     f"{fmt(gps_o, '.1f')} | {fmt(gps_p, '.1f')} | {fmt(share_o, '.0f')} | {fmt(share_p, '.0f')} | "
                     f"{fmt(a.get('peak_mib') if a else None, '.0f')} | {fmt(b.get('peak_mib') if b else None, '.0f')} |")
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
