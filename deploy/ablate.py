#!/usr/bin/env python3
"""Learning ablations: train every arm of an arms file with several seeds, evaluate each run on the
validation rooms (never the eval rooms), and print / write a table of SR and SPL with standard errors.

    .venv/bin/python deploy/ablate.py config/ablations/quick.json --seeds 0,1,2 --out runs/ablate

The arms file is JSON:

    {"doc": "docs/experiments/<study>.md", "base": {"preset": "quick", "model": {...}, ...},
     "eval_scenes": ["val"], "episodes": 20,
     "arms": {"name": {"config": {"model": {"init": "kaiming"}}, "local_actors": 1}, ...}}

"base" is a full overlay (the preset and every value in which the study's base differs from the paper),
frozen when the study ran, so a later change of a preset cannot move an old arm; an arm's "config" goes
over it (TOML sections and keys of config/default.toml), and its optional "local_actors" (a process
setting, not a config key) trains it with that many local actor processes instead of --local-actors.
"doc" names the page with the study's reasons and results. Every run's resolved config is saved in
its run folder (config.toml) and the arm's overrides in <out>/<arm>__s<seed>/arm.json. Resumable: a
run with an evaluation summary is skipped; a run folder with checkpoints but no summary is resumed; a
folder whose arm.json records other settings than the arm has now is refused (rename the changed arm).
Progress is printed as each run starts and ends; the training itself logs every 5 s.
"""
import argparse
import json
import math
import os
import subprocess
import sys
import time

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10: the same parser, published as tomli
    import tomli as tomllib

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# BIN=dir runs a copy of the binaries, so that a rebuild of target/release mid-run changes nothing.
BIN = os.environ.get("BIN") or os.path.join(ROOT, "target", "release")


def read_json(path):
    with open(path) as f:
        return json.load(f)


def toml_value(v):
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    raise ValueError(f"cannot write {v!r} as TOML")


def merged(*tables):
    """The tables merged left to right, key by key into nested tables (the inputs are not changed)."""
    out = {}
    for table in tables:
        for k, v in table.items():
            if isinstance(v, dict) and isinstance(out.get(k), dict):
                out[k] = merged(out[k], v)
            else:
                out[k] = merged(v) if isinstance(v, dict) else v
    return out


def toml_text(table, prefix=""):
    """`table` as TOML: its plain keys, then each sub-table under its dotted name."""
    plain = "".join(f"{k} = {toml_value(v)}\n" for k, v in table.items() if not isinstance(v, dict))
    subs = [(k, v) for k, v in table.items() if isinstance(v, dict)]
    body = plain
    for k, v in subs:
        name = f"{prefix}{k}"
        body += f"\n[{name}]\n" + toml_text(v, name + ".")
    return body


def write_config(path, base, overrides, seed):
    """The study's base overlay, the arm's overrides over it, and the run seed, as one TOML file."""
    with open(path, "w") as f:
        f.write(toml_text(merged(base, overrides, {"run": {"seed": seed}})))


def run(cmd, log):
    # OMT_ABLATE_NICE (e.g. -5 as root) lifts the experiment above builds sharing the machine.
    nice = os.environ.get("OMT_ABLATE_NICE")
    if nice:
        cmd = ["nice", "-n", nice, *cmd]
    with open(log, "a") as out:
        p = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=out, text=True, cwd=ROOT)
    if p.returncode != 0:
        raise SystemExit(f"failed ({p.returncode}): {' '.join(cmd)}; see {log}")
    return p.stdout


def finished(run_dir):
    """Whether the run trained its whole budget (a run stopped by a signal also writes summary.json)."""
    try:
        frames = read_json(os.path.join(run_dir, "summary.json"))["frames"]
        with open(os.path.join(run_dir, "config.toml"), "rb") as f:
            total = tomllib.load(f)["a3c"]["total_frames"]
    except (OSError, KeyError, ValueError):
        return False
    return frames >= total


def train_success(run_dir, last=1000):
    eps = []
    with open(os.path.join(run_dir, "episodes.jsonl")) as f:
        for line in f:
            try:
                eps.append(json.loads(line))
            except json.JSONDecodeError:
                pass
    tail = eps[-last:]
    if not tail:
        return None, None
    return (100.0 * sum(e["success"] for e in tail) / len(tail), sum(e["length"] for e in tail) / len(tail))


def one(arm, overrides, seed, spec, out, actors):
    folder = os.path.join(out, f"{arm}__s{seed}")
    run_dir = os.path.join(folder, "run")
    evals = [(scenes, eval_dir(folder, scenes)) for scenes in spec["eval_scenes"]]
    record = {"arm": arm, "seed": seed, "base": spec["base"], "overrides": overrides, "local_actors": actors}
    check_record(folder, record)
    if all(os.path.exists(os.path.join(x, "summary.json")) for _, d in evals for x in (d, d.replace("eval-", "oracle-"))):
        return folder
    os.makedirs(folder, exist_ok=True)
    cfg = os.path.join(folder, "config.toml")
    write_config(cfg, spec["base"], overrides, seed)
    with open(os.path.join(folder, "arm.json"), "w") as f:
        json.dump(record, f, indent=1)
    log = os.path.join(folder, "log.txt")
    started = time.time()
    if not finished(run_dir):
        resume = ["--resume"] if os.path.isdir(run_dir) and any(
            n.startswith("ckpt-") for n in os.listdir(run_dir)) else []
        print(f"[{time.strftime('%H:%M:%S')}] train {arm} seed {seed} {' '.join(resume)}", flush=True)
        run([os.path.join(BIN, "omt-learner"), "train", "--config", cfg, "--run-dir", run_dir,
             "--local-actors", str(actors), "--listen", "tcp/127.0.0.1:0", *resume], log)
        if not finished(run_dir):
            # A signal ends `train` cleanly (exit 0) with a checkpoint: evaluating now would record the
            # partial run as the arm's result and the next call would skip it.
            raise SystemExit(f"{arm} seed {seed} stopped before its budget (a signal?); run the same command "
                             f"again to resume it from {run_dir}")
    for scenes, d in evals:
        oracle_dir = d.replace("eval-", "oracle-")
        if not os.path.exists(os.path.join(oracle_dir, "summary.json")):
            # The full-knowledge optimum of the same rooms, starts and rewards: the ceiling of the arm.
            run([os.path.join(BIN, "omt-learner"), "oracle", "--config", cfg, "--scenes", scenes,
                 "--episodes", str(spec["episodes"]), "--out", oracle_dir], log)
        if os.path.exists(os.path.join(d, "summary.json")):
            continue
        print(f"[{time.strftime('%H:%M:%S')}] eval {arm} seed {seed} on {scenes}", flush=True)
        run([os.path.join(BIN, "omt-learner"), "eval", "--checkpoint", run_dir, "--scenes", scenes,
             "--episodes", str(spec["episodes"]), "--workers", "2", "--out", d], log)
    print(f"[{time.strftime('%H:%M:%S')}] done {arm} seed {seed} in {time.time() - started:.0f} s", flush=True)
    return folder


def check_record(folder, record):
    """Refuses to reuse or resume a run whose arm.json records other settings than the arm has now: its
    results would be reported under the arm's name."""
    try:
        with open(os.path.join(folder, "arm.json")) as f:
            old = json.load(f)
    except FileNotFoundError:
        return
    except (OSError, ValueError) as e:
        raise SystemExit(f"{folder}/arm.json is unreadable ({e}); move {folder} away to run the arm again")
    changed = sorted(k for k in record if old.get(k) != record[k])
    if changed:
        detail = "; ".join(f"{k}: {json.dumps(old.get(k))} -> {json.dumps(record[k])}" for k in changed)
        raise SystemExit(f"{folder} was run with other settings than arm {record['arm']} has now ({detail}); "
                         f"give the changed arm a new name, use another --out, or move {folder} away")


def eval_dir(folder, scenes):
    return os.path.join(folder, "eval-" + ("rooms" if "," in scenes or scenes.startswith("FloorPlan") else scenes))


def mean_se(xs):
    xs = [x for x in xs if x is not None]
    if not xs:
        return None, None
    m = sum(xs) / len(xs)
    if len(xs) < 2:
        return m, None
    var = sum((x - m) ** 2 for x in xs) / (len(xs) - 1)
    return m, math.sqrt(var / len(xs))


def fmt(m, se):
    if m is None:
        return "-"
    return f"{m:.1f}" if se is None else f"{m:.1f} ± {se:.1f}"


def table(spec, out, seeds):
    rows = []
    for arm in spec["arms"]:
        row = {"arm": arm, "seeds": []}
        per = {scenes: ([], [], []) for scenes in spec["eval_scenes"]}
        tr, ln = [], []
        for seed in seeds:
            folder = os.path.join(out, f"{arm}__s{seed}")
            paths = {sc: os.path.join(eval_dir(folder, sc), "summary.json") for sc in spec["eval_scenes"]}
            if not all(os.path.exists(p) for p in paths.values()):
                continue
            for sc, p in paths.items():
                s = read_json(p)["all"]["overall"]
                per[sc][0].append(s["sr"])
                per[sc][1].append(s["spl"])
                o = p.replace(os.sep + "eval-", os.sep + "oracle-")
                if os.path.exists(o):
                    oracle_sr = read_json(o)["all"]["overall"]["sr"]
                    per[sc][2].append(100.0 * s["sr"] / max(oracle_sr, 1e-9))
            t, l = train_success(os.path.join(folder, "run"))
            tr.append(t)
            ln.append(l)
            row["seeds"].append(seed)
        for sc, (sr, spl, share) in per.items():
            row[sc] = {"sr": mean_se(sr), "spl": mean_se(spl), "sr_of_oracle": mean_se(share),
                       "sr_runs": sr, "spl_runs": spl}
        row["train_sr_last1000"] = mean_se(tr)
        row["train_len_last1000"] = mean_se(ln)
        rows.append(row)
    cols = spec["eval_scenes"]
    lines = [f"SR / SPL (%) on each room set, {spec['episodes']} seeded episodes per (room, target), "
             "mean ± standard error over seeds; \"of oracle\": SR as a share of the full-knowledge optimum's SR on "
             "the same starts and rewards (`omt-learner oracle`); training success and episode length over each "
             "run's last 1000 training episodes.", "",
             "| arm | seeds | " + " | ".join(f"SR {c} | SPL {c} | SR of oracle" for c in cols)
             + " | training success | length |",
             "|---|---|" + "---|---|---|" * len(cols) + "---|---|"]
    for r in rows:
        cells = " | ".join(f"{fmt(*r[c]['sr'])} | {fmt(*r[c]['spl'])} | {fmt(*r[c]['sr_of_oracle'])}" for c in cols)
        lines.append(f"| {r['arm']} | {','.join(map(str, r['seeds']))} | {cells} | "
                     f"{fmt(*r['train_sr_last1000'])} | {fmt(*r['train_len_last1000'])} |")
    return rows, "\n".join(lines)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("arms", help="the arms file (JSON)")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--out", default="runs/ablate")
    ap.add_argument("--only", default="", help="comma-separated arm names to run (default: all)")
    ap.add_argument("--local-actors", type=int, default=2)
    ap.add_argument("--table", action="store_true", help="only print the table of what has finished")
    a = ap.parse_args()
    spec = read_json(a.arms)
    if not isinstance(spec.get("base"), dict):
        raise SystemExit(f"{a.arms}: \"base\" must be the study's full config overlay, a JSON object such as "
                         "{\"preset\": \"quick\", \"a3c\": {\"gamma\": 0.9}} (see deploy/ablate.py's header)")
    spec.setdefault("eval_scenes", ["val"])
    if isinstance(spec["eval_scenes"], str):
        spec["eval_scenes"] = [spec["eval_scenes"]]
    spec.setdefault("episodes", 20)
    seeds = [int(s) for s in a.seeds.split(",") if s]
    only = [x for x in a.only.split(",") if x]
    for name in only:
        if name not in spec["arms"]:
            raise SystemExit(f"--only {name}: no such arm in {a.arms}; arms are {', '.join(spec['arms'])}")
    if not a.table:
        for seed in seeds:
            for arm, overrides in spec["arms"].items():
                if only and arm not in only:
                    continue
                unknown = sorted(set(overrides) - {"config", "local_actors"})
                if unknown:
                    raise SystemExit(f"{a.arms}: arm {arm} has {', '.join(unknown)}: an arm holds only \"config\" "
                                     "(config overrides) and \"local_actors\" (see deploy/ablate.py's header)")
                actors = int(overrides.get("local_actors", a.local_actors))
                one(arm, overrides.get("config", {}), seed, spec, a.out, actors)
    rows, text = table(spec, a.out, seeds)
    print(text)
    os.makedirs(a.out, exist_ok=True)
    with open(os.path.join(a.out, "results.json"), "w") as f:
        json.dump(rows, f, indent=1)
    with open(os.path.join(a.out, "results.md"), "w") as f:
        f.write(text + "\n")


if __name__ == "__main__":
    sys.exit(main())
