#!/usr/bin/env python3
"""Per-stage medians of a C++ (insmos_offline) and a PyTorch (train.py predict) timing.json of the
same scans, their ratio, and (with --docs) a section of docs/BENCHMARKS.md. Called by
scripts/benchmark.sh; usable on its own:

    scripts/bench_compare.py --cpp OUT/cpp/timing.json --python OUT/py/timing.json \
        [--baseline OUT/prev/timing.json] --title "simulated hdl64" [--skip 9] \
        [--docs docs/BENCHMARKS.md --key sim_hdl64 --command "..."]

--baseline adds the previous release's C++ binary on the same scans (columns "previous C++" and
"this / previous").

Medians are taken over the scans after the first --skip ones (default: the model's window length
minus one, so that every scan counted has a full window). Stages: window (validity, alignment, 4D
voxels), network (MotionNet + detector + fusion), refinement (labels, refinement, instance ids),
total; the C++ side also splits the network.
"""
from __future__ import annotations

import argparse
import json
import re
import statistics
import sys
from pathlib import Path

STAGES = [("window", "window"), ("network", "network"), ("refinement", "refinement"), ("total", "total")]
CPP_ONLY = [("network_input", "  of window: 4D quantisation + voxels"), ("motion_net", "  of network: MotionNet"),
            ("detector", "  of network: detector"), ("fusion", "  of network: fusion")]


def load(path: Path) -> dict:
    data = json.loads(Path(path).read_text())
    if not data.get("scans"):
        raise SystemExit(f"{path}: no scans")
    return data


def medians(data: dict, skip: int, keys) -> dict:
    scans = data["scans"][skip:] or data["scans"]
    return {k: statistics.median(s[k] for s in scans) for k in keys if all(k in s for s in scans)}


def _same_scans(a: dict, b: dict) -> None:
    frames_a, frames_b = [s["frame"] for s in a["scans"]], [s["frame"] for s in b["scans"]]
    if frames_a != frames_b:
        raise SystemExit(f"the runs cover different scans: {frames_a[:3]}... vs {frames_b[:3]}...")


def _cell(value) -> str:
    return "—" if value is None else f"{value:.1f}"


def _ratio(a, b) -> str:
    return f"{a / b:.3f}" if a is not None and b else "—"


def table(cpp: dict, py: dict, skip: int, baseline: dict | None = None) -> tuple[str, int]:
    _same_scans(cpp, py)
    cpp_keys = [k for k, _ in STAGES + CPP_ONLY]
    mc = medians(cpp, skip, cpp_keys)
    mp = medians(py, skip, [k for k, _ in STAGES])
    mb = {}
    head = "| stage (median ms a scan) | C++ core |"
    rule = "|---|---:|"
    if baseline is not None:
        _same_scans(cpp, baseline)
        mb = medians(baseline, skip, cpp_keys)
        head += " previous C++ | this / previous |"
        rule += "---:|---:|"
    lines = [head + " PyTorch | C++ / PyTorch |", rule + "---:|---:|"]
    for key, label in STAGES + CPP_ONLY:
        c = mc.get(key)
        if c is None:
            continue
        row = f"| {label} | {c:.1f} |"
        if baseline is not None:
            row += f" {_cell(mb.get(key))} | {_ratio(c, mb.get(key))} |"
        p = mp.get(key)
        lines.append(row + f" {_cell(p)} | {_ratio(c, p)} |")
    counted = len(cpp["scans"][skip:] or cpp["scans"])
    return "\n".join(lines), counted


def points_summary(cpp: dict) -> str:
    pts = [s["points"] for s in cpp["scans"]]
    return f"{min(pts):,}–{max(pts):,} points a scan"


def write_section(docs: Path, key: str, text: str) -> None:
    begin, end = f"<!-- bench:{key} -->", f"<!-- /bench:{key} -->"
    block = f"{begin}\n{text.rstrip()}\n{end}"
    old = docs.read_text() if docs.exists() else "# Benchmarks\n"
    pattern = re.compile(re.escape(begin) + r".*?" + re.escape(end), re.S)
    new = pattern.sub(lambda _: block, old) if pattern.search(old) else old.rstrip() + "\n\n" + block + "\n"
    docs.write_text(new)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--cpp", required=True, type=Path)
    p.add_argument("--python", required=True, type=Path)
    p.add_argument("--baseline", type=Path, default=None, help="timing.json of the previous release's C++ binary")
    p.add_argument("--title", default="benchmark")
    p.add_argument("--skip", type=int, default=None, help="scans left out at the start (default: N - 1)")
    p.add_argument("--docs", type=Path, default=None, help="markdown file whose section --key is (re)written")
    p.add_argument("--key", default=None)
    p.add_argument("--command", default=None, help="the command line, for the docs")
    p.add_argument("--machine", default=None, help="a line describing the machine, for the docs")
    args = p.parse_args(argv)
    cpp, py = load(args.cpp), load(args.python)
    skip = args.skip if args.skip is not None else max(int(cpp.get("n_scans", 1)) - 1, 0)
    text, counted = table(cpp, py, skip, load(args.baseline) if args.baseline else None)
    head = (f"{len(cpp['scans'])} scans ({points_summary(cpp)}), medians over the last {counted} "
            f"(full windows of {cpp.get('n_scans')} scans), {cpp.get('threads')} thread(s), "
            f"refinement {'on' if cpp.get('refine') else 'off'}, model {cpp.get('model')}")
    print(f"{args.title}: {head}")
    print(text)
    if args.docs:
        if not args.key:
            raise SystemExit("--docs needs --key")
        parts = [f"### {args.title}, {cpp.get('threads')} thread(s)", "", head + ".", ""]
        if args.machine:
            parts += [args.machine, ""]
        parts += [text, ""]
        if args.command:
            parts += ["Command:", "", f"    {args.command}", ""]
        write_section(args.docs, args.key, "\n".join(parts))
        print(f"wrote section '{args.key}' of {args.docs}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
