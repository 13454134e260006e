#!/usr/bin/env python3
"""voxsim benchmark report: runs the stage tools and the library benchmark
programs several times, takes medians, writes bench/results.json and
bench/REPORT.md.

Every figure is a record {name, value, unit, level, sizes, runs}; stage tools
are timed as whole processes (wall time, peak RSS from wait4), library
benchmarks print their own records as JSON lines (one object per line with
name/value/unit and optional level/sizes).

Usage: bench.py --bin DIR --examples DIR --out DIR [--runs N] [--quick]
                [--peers-python PY] [--no-mri]
"""

import argparse
import json
import math
import os
import platform
import shlex
import statistics
import subprocess
import sys
import tempfile
import time

RECORDS = []


def record(name, value, unit, level=None, sizes=None, runs=1, note=None):
    r = {"name": name, "value": value, "unit": unit, "runs": runs}
    if level is not None:
        r["level"] = level
    if sizes:
        r["sizes"] = sizes
    if note:
        r["note"] = note
    RECORDS.append(r)
    lvl = f" [level {level}]" if level is not None else ""
    print(f"  {name}{lvl}: {value:.6g} {unit}", file=sys.stderr)
    return r


def run_once(cmd):
    """One run of cmd: (wall s, peak RSS MiB from wait4's rusage, stdout)."""
    with tempfile.TemporaryFile() as out, tempfile.TemporaryFile() as err:
        t0 = time.perf_counter()
        p = subprocess.Popen(cmd, stdout=out, stderr=err)
        # Reap the child here (not through Popen) to get its own rusage.
        _, status, usage = os.wait4(p.pid, 0)
        wall = time.perf_counter() - t0
        p.returncode = os.waitstatus_to_exitcode(status)
        if p.returncode != 0:
            err.seek(0)
            raise SystemExit(f"bench: command failed ({p.returncode}): {shlex.join(cmd)}\n{err.read().decode(errors='replace')}")
        out.seek(0)
        return wall, usage.ru_maxrss / 1024.0, out.read().decode(errors="replace")


def run_timed(cmd, runs):
    """Run cmd `runs` times; return (median wall s, max peak RSS MiB, last stdout)."""
    walls, rss, out = [], [], ""
    for _ in range(runs):
        wall, peak, out = run_once(cmd)
        walls.append(wall)
        rss.append(peak)
    return statistics.median(walls), max(rss), out


def run_records(cmd, runs):
    """Run a library benchmark program that prints JSON-line records; median per name."""
    samples = {}
    meta = {}
    for _ in range(runs):
        p = subprocess.run(cmd, capture_output=True, text=True)
        if p.returncode != 0:
            raise SystemExit(f"bench: {shlex.join(cmd)} failed:\n{p.stderr}")
        for line in p.stdout.splitlines():
            line = line.strip()
            if not line.startswith("{"):
                continue
            r = json.loads(line)
            key = (r["name"], r.get("level"))
            samples.setdefault(key, []).append(float(r["value"]))
            meta[key] = r
    for key, vals in samples.items():
        r = meta[key]
        record(r["name"], statistics.median(vals), r.get("unit", ""), r.get("level"), r.get("sizes"), len(vals), r.get("note"))


def fit_exponent(xs, ys):
    """Least-squares slope of log y against log x."""
    pts = [(math.log(x), math.log(y)) for x, y in zip(xs, ys) if x > 0 and y > 0]
    if len(pts) < 2:
        return None
    mx = sum(p[0] for p in pts) / len(pts)
    my = sum(p[1] for p in pts) / len(pts)
    sxx = sum((p[0] - mx) ** 2 for p in pts)
    if sxx == 0:
        return None
    return sum((p[0] - mx) * (p[1] - my) for p in pts) / sxx


def machine():
    model = ""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    mem = ""
    try:
        with open("/proc/meminfo") as f:
            mem = f.readline().split(":", 1)[1].strip()
    except OSError:
        pass
    return {"cores": os.cpu_count(), "cpu": model, "memory": mem, "system": platform.platform()}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--bin", required=True)
    ap.add_argument("--examples", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--peers-python", default=None, help="python of the venv with scipy, scikit-sparse, pyamg and nibabel")
    ap.add_argument("--no-mri", action="store_true", help="skip the segmentation of real MRI volumes (run with --quick too otherwise)")
    a = ap.parse_args()
    os.makedirs(a.out, exist_ok=True)
    import bench_stages  # noqa: E402  (the stage list lives beside this file)

    load_start = os.getloadavg()[0]
    with tempfile.TemporaryDirectory(prefix="voxsim-bench-") as work:
        ctx = {"bin": a.bin, "examples": a.examples, "work": work, "runs": a.runs, "quick": a.quick, "peers_python": a.peers_python, "mri": not a.no_mri}
        tables = bench_stages.run(ctx, record, run_timed, run_records, fit_exponent)
    result = {"machine": dict(machine(), load_start=load_start, load_end=os.getloadavg()[0]), "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "records": RECORDS}
    with open(os.path.join(a.out, "results.json"), "w") as f:
        json.dump(result, f, indent=1)
    with open(os.path.join(a.out, "REPORT.md"), "w") as f:
        f.write(bench_stages.report(result, tables))
    print(f"bench: wrote {a.out}/results.json and {a.out}/REPORT.md", file=sys.stderr)


if __name__ == "__main__":
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    main()
