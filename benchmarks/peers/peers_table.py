"""Tabulates one peers speed job's results, wme beside OfflineRL-Kit and unifloral (results in benchmarks/peers/README.md; their place on the site: docs/performance.md).

The peers' table from one ``run_peers.sh`` job: ``python benchmarks/peers/peers_table.py OUT`` reads
OUT/{orlkit,unifloral,wme}.json and OUT/machine.txt, prints a markdown table (with wme's ratio to each peer and
the 1-minute load average beside every figure) and writes OUT/table.md."""

import json
import os
import sys

ROWS = [("ensemble", "rows_per_second", "ensemble training, rows/s", True),
        ("mstep", "updates_per_second", "policy learning incl. rollouts, SAC updates/s", True),
        ("sac", "updates_per_second", "SAC only, updates/s", True),
        ("rollout", "seconds_median", "one rollout round (50,000 x 5 model steps), s", False)]
PEERS = [("orlkit", "OfflineRL-Kit e3ce697"), ("unifloral", "unifloral f2dc127"), ("wme", "wme")]


def _load(out, name):
    try:
        with open(os.path.join(out, f"{name}.json")) as f:
            return json.load(f)
    except (OSError, ValueError):
        return {}


def _load_at(j, part):
    la = j.get("loadavg", {})
    vals = [v for k, v in la.items() if k.startswith(part)]
    return f" (load {max(vals):.0f})" if vals else ""


def table(out: str) -> str:
    js = {k: _load(out, k) for k, _ in PEERS}
    head = "| | " + " | ".join(label for _, label in PEERS) + " | wme / OfflineRL-Kit | wme / unifloral |"
    lines = [head, "| --- " * (len(PEERS) + 3) + "|"]
    for part, key, label, higher in ROWS:
        vals = {k: (js[k].get(part) or {}).get(key) for k, _ in PEERS}
        cells = [("not run" if vals[k] is None else f"{vals[k]:,.{2 if part == 'rollout' else 1}f}{_load_at(js[k], part)}")
                 for k, _ in PEERS]
        ratios = []
        for peer in ("orlkit", "unifloral"):
            a, b = vals["wme"], vals[peer]
            ratios.append("n/a" if a is None or b is None else f"{(a / b if higher else b / a):.2f}x")
        lines.append(f"| {label} | " + " | ".join(cells + ratios) + " |")
    text = "\n".join(lines)
    mt = os.path.join(out, "machine.txt")
    if os.path.exists(mt):
        text += "\n\n```\n" + open(mt).read().strip() + "\n```"
    return text


if __name__ == "__main__":
    t = table(sys.argv[1])
    print(t)
    with open(os.path.join(sys.argv[1], "table.md"), "w") as f:
        f.write(t + "\n")
