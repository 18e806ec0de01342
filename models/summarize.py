#!/usr/bin/env python3
"""Prints the markdown tables of models/README.md from the eval JSON that models/reproduce.sh writes.

Usage: models/summarize.py [WORK_DIR]   (default /tmp/balltraj-models; standard library only)
Pooled figures (the 5-fold table) take the median and 90th percentile over the raw per-flight errors
of all folds together, with numpy's default linear interpolation, like balltraj_client::accuracy.
"""
import json
import sys
from pathlib import Path

WORK = Path(sys.argv[1] if len(sys.argv) > 1 else "/tmp/balltraj-models")
SHOWN = [300, 200, 100, 50]
NAMES = {"seed-mlp": "seed + MLP (this model)", "seed-fit": "control: seed-fit, 9 constants, no MLP",
         "physics": "physics baseline (gravity + drag)"}


def pct(v, q):
    v = sorted(x for x in v if x == x)
    if not v:
        return None
    pos = q * (len(v) - 1)
    lo, hi = int(pos), min(int(pos) + 1, len(v) - 1)
    return v[lo] + (pos - lo) * (v[hi] - v[lo])


def errors(doc):
    """{method: {remaining_ms: [errors]}} of one eval JSON."""
    out = {}
    for m in doc["methods"]:
        out[m["method"]] = {b["remaining_ms"]: b["errors"] for b in m["horizontal_errors_m"]}
    return out


def table(errs, flights):
    lines = ["| method | " + " | ".join(f"{r} ms: median / p90 (mm)" for r in SHOWN) + " |",
             "|---|" + "---|" * len(SHOWN)]
    for method in ["seed-mlp", "seed-fit", "physics"]:
        if method not in errs:
            continue
        cells = []
        for r in SHOWN:
            e = errs[method].get(r, [])
            med, p90 = pct(e, 0.5), pct(e, 0.9)
            cells.append("n/a" if med is None else f"{med * 1e3:.0f} / {p90 * 1e3:.0f} (n={len(e)})")
        lines.append(f"| {NAMES[method]} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + f"\n\n({flights} held-out recordings.)\n"


def load(name):
    p = WORK / name
    return json.loads(p.read_text()) if p.exists() else None


for ball in ["table_tennis", "throw", "badminton", "tennis", "pickleball"]:
    doc = load(f"{ball}.json")
    if doc:
        print(f"### {ball} (shipped model, held out: {doc['held_out']}, trained on {doc['train_flights']} flights)\n")
        print(table(errors(doc), doc["methods"][0]["flights"]))

pooled, flights = {}, 0
for k in range(5):
    doc = load(f"tt-cv{k}.json")
    if not doc:
        continue
    flights += doc["methods"][0]["flights"]
    for method, per in errors(doc).items():
        for r, e in per.items():
            pooled.setdefault(method, {}).setdefault(r, []).extend(e)
if pooled:
    print("### table_tennis, 5-fold cross-validation (pooled over the five held-out folds)\n")
    print(table(pooled, flights))

rows = []
for n in [10, 30, 90]:
    doc = load(f"tt-n{n}.json")
    if doc:
        e = errors(doc)["seed-mlp"]
        cells = [f"{pct(e[r], 0.5) * 1e3:.0f} / {pct(e[r], 0.9) * 1e3:.0f}" for r in SHOWN]
        rows.append(f"| {n} ({doc['train_flights']} train + early-stopping split) | " + " | ".join(cells) + " |")
if rows:
    print("### table_tennis: accuracy against the number of training flights (fold 4 held out)\n")
    print("| flights | " + " | ".join(f"{r} ms: median / p90 (mm)" for r in SHOWN) + " |")
    print("|---|" + "---|" * len(SHOWN))
    print("\n".join(rows) + "\n")

doc = load("tt-mix.json")
if doc:
    print("### table_tennis + 120 simulated flights (fold 4 held out)\n")
    print(table(errors(doc), doc["methods"][0]["flights"]))
