#!/usr/bin/env python3
"""Room-build speed, one omt-sim binary against another in one run.

Builds the same rooms with both binaries in alternating turns (--rounds, default 2; old first in
odd rounds, new first in even ones), each into its own temporary folder with --force, and prints a
markdown table: per binary and round the views, wall seconds, wall and process CPU milliseconds per
view (CPU: user + system of the build process, all threads), and the per-stage CPU milliseconds per
view that `omt-sim build` reports in its last line (binaries that report them; setup is wall
time: loading the encoders, checking files, generating the rooms). Then the ratios
old / new of the medians. On a machine shared with other work, the CPU columns say what a build
costs and the wall columns what it took under that load; compare rows of one run only.

Usage:
    .venv/bin/python deploy/bench_room_build.py OLD_OMT_SIM [--new target/release/omt-sim]
        [--scenes FloorPlan1,FloorPlan201,FloorPlan301,FloorPlan401] [--rounds 2] [-- extra args]

Extra arguments after `--` go to both binaries' `build` (for example `--workers 2`). The old binary
comes from a checkout of the commit to compare with, built beside this one, for example
`git worktree add ../omt-old COMMIT`, a `.venv` link to this checkout's (`ln -s "$PWD/.venv"
../omt-old/.venv`: the binary finds its encoder weights there) and `cargo build --release -p omt-sim`
in it.
"""

import argparse
import os
import re
import resource
import statistics
import subprocess
import sys
import tempfile

STAGES = ("render", "boxes", "encoder", "goals", "write", "setup")
BUILT = re.compile(r"built (\d+) room\(s\) \((\d+) states\) in ([0-9.]+) s")


def parse_summary(text):
    """The views and per-stage milliseconds per view from a build's standard output."""
    built = BUILT.search(text)
    if not built:
        raise ValueError(f"no 'built N room(s) (M states) in S s' line in the build's output:\n{text}")
    stages = {}
    line = next((l for l in text.splitlines() if l.startswith("ms per view:")), "")
    for name in STAGES:
        m = re.search(rf"\b{name} ([0-9.]+)", line)
        if m:
            stages[name] = float(m.group(1))
    return int(built.group(2)), stages


def run_build(binary, scenes, extra):
    """Builds `scenes` into a fresh folder; returns views, wall s, CPU s and the stage times."""
    with tempfile.TemporaryDirectory(prefix="omt-bench-rooms-") as out:
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = os.times().elapsed
        proc = subprocess.run(
            [binary, "build", "--scenes", scenes, "--out", out, "--force", *extra],
            capture_output=True,
            text=True,
        )
        wall = os.times().elapsed - t0
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        raise SystemExit(f"{binary} build failed ({proc.returncode}):\n{proc.stderr[-2000:]}")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    views, stages = parse_summary(proc.stdout)
    return views, wall, cpu, stages


def table(rows):
    """Markdown lines for rows of (label, round, views, wall, cpu, stages) and the ratio line."""
    lines = [
        "| binary | round | views | wall s | wall ms/view | CPU ms/view | "
        + " | ".join(f"{s} {'wall' if s == 'setup' else 'CPU'}" for s in STAGES)
        + " |",
        "|---|---|---|---|---|---|" + "---|" * len(STAGES),
    ]
    for label, rnd, views, wall, cpu, stages in rows:
        cells = [f"{stages[s]:.2f}" if s in stages else "-" for s in STAGES]
        lines.append(
            f"| {label} | {rnd} | {views} | {wall:.1f} | {1e3 * wall / views:.2f} | {1e3 * cpu / views:.2f} | "
            + " | ".join(cells)
            + " |"
        )
    med = {}
    for label in ("old", "new"):
        mine = [r for r in rows if r[0] == label]
        med[label] = (
            statistics.median(1e3 * r[3] / r[2] for r in mine),
            statistics.median(1e3 * r[4] / r[2] for r in mine),
        )
    lines.append(
        f"\nold / new (medians): wall per view {med['old'][0] / med['new'][0]:.2f}x, "
        f"CPU per view {med['old'][1] / med['new'][1]:.2f}x"
    )
    return lines


def main(argv):
    if "--" in argv:
        cut = argv.index("--")
        argv, extra = argv[:cut], argv[cut + 1 :]
    else:
        extra = []
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("old", help="the omt-sim binary to compare with")
    p.add_argument("--new", default="target/release/omt-sim")
    p.add_argument("--scenes", default="FloorPlan1,FloorPlan201,FloorPlan301,FloorPlan401")
    p.add_argument("--rounds", type=int, default=2)
    a = p.parse_args(argv)
    for b in (a.old, a.new):
        if not os.access(b, os.X_OK):
            raise SystemExit(f"{b} is not an executable omt-sim (fix: cargo build --release -p omt-sim)")
    if a.rounds < 1:
        raise SystemExit(f"--rounds {a.rounds}: use 1 or more")
    with open("/proc/loadavg") as f:
        print(f"load average at start: {f.read().strip()}; rooms {a.scenes}; extra args {extra}\n")
    rows = []
    for rnd in range(1, a.rounds + 1):
        order = [("old", a.old), ("new", a.new)]
        for label, binary in order if rnd % 2 else order[::-1]:
            print(f"round {rnd}: {label} ...", file=sys.stderr, flush=True)
            rows.append((label, rnd, *run_build(binary, a.scenes, extra)))
    print("\n".join(table(rows)))


if __name__ == "__main__":
    main(sys.argv[1:])
