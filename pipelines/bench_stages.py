"""What `make bench` measures (called by bench.py): the stage tools on the
full-size phantoms, and the library benchmark programs in lib/examples."""

import json
import os
import re
import shutil
import subprocess
import sys

import bench_mri

# Noise levels (full-scale units) of the segmentation accuracy table.
SEGMENT_NOISE = [0.0, 0.02, 0.03, 0.05, 0.08, 0.1]

PAPER_TABLE1 = {16: (28, 91, 4, 4), 8: (219, 450, 4, 4), 4: (1840, 2664, 9, 4), 2: (14578, 17723, 11, 9), 1: (116630, 128924, 31, 22)}


# pipelines/chair.mk's CHAIR_SPRING_FLAGS and CHAIR_SIM_FLAGS.
CHAIR_SPRING_FLAGS = ["--spring-youngs", "1e6", "--spring-density", "600", "--spring-damping", "2"]
CHAIR_SIM_FLAGS = ["--scheme", "euler", "--height", "0.3", "--tilt", "1,1,0,20", "--spin", "0,2,0", "--restitution", "0.5", "--friction", "0.5"]
# vx-simulate -v (springs): "... simulation S s (R spring updates/s), writing W s"
CHAIR_LOG = re.compile(r"(\d+) steps of .* simulation ([0-9.]+) s \(([0-9.e+]+) spring updates/s\), writing ([0-9.]+) s")


def chair_samples(cmds, runs, samples):
    """The chair's 936 frames as whole vx-simulate processes, `runs` rounds
    of the commands in `cmds` ({label: command}) one after the other, so
    each label sees the same minutes; appends wall and CPU time, the
    simulation and writing times vx-simulate logs and its spring updates per
    second to samples[label]. Returns the number of steps."""
    import resource
    import time
    steps = 0
    for _ in range(runs):
        for label, cmd in cmds.items():
            r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
            t0 = time.perf_counter()
            p = subprocess.run(cmd, capture_output=True, text=True)
            wall = time.perf_counter() - t0
            r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
            if p.returncode != 0:
                raise SystemExit(f"bench: chair run failed ({p.returncode}):\n{p.stderr}")
            m = CHAIR_LOG.search(p.stderr)
            if not m:
                raise SystemExit(f"bench: no timing line in vx-simulate's log:\n{p.stderr}")
            steps = int(m.group(1))
            got = {"wall_s": wall, "cpu_s": r1.ru_utime + r1.ru_stime - r0.ru_utime - r0.ru_stime,
                   "sim_s": float(m.group(2)), "rate": float(m.group(3)), "write_s": float(m.group(4))}
            for k, v in got.items():
                samples.setdefault(label, {}).setdefault(k, []).append(v)
    return steps


def chair_record(samples, steps, record):
    """Medians (with min and max) of the chair samples: the 2-thread runs
    under the chair.* names, the 1-thread runs beside them as a measure of
    the machine's speed in the same minutes."""
    import statistics
    sizes = {"frames": 936, "steps": steps}
    names = (("wall_s", "whole_process", "s"), ("cpu_s", "whole_process_cpu", "s"), ("sim_s", "simulation", "s"),
             ("write_s", "writing", "s"), ("rate", "spring_updates_per_s", "1/s"))
    out = {}
    for label, suffix in (("2", ""), ("1", "_1thread")):
        got = samples[label]
        runs = len(got["wall_s"])
        med = {k: statistics.median(v) for k, v in got.items()}
        med.update(steps=steps, runs=runs, best_wall_s=min(got["wall_s"]), best_sim_s=min(got["sim_s"]), worst_sim_s=max(got["sim_s"]))
        for key, name, unit in names:
            full = f"chair.spring_updates_per_s{suffix}" if key == "rate" else f"chair.936_frames_{name}{suffix}"
            r = record(full, med[key], unit, sizes=sizes, runs=runs)
            r["min"] = min(got[key])
            r["max"] = max(got[key])
        out[label] = med
    return out


def lattice_table(objs):
    """springs_bench's block-lattice records as {threads: [row by size]}."""
    rows = {}
    for o in objs:
        name, sz = o.get("name", ""), o.get("sizes", {})
        m = re.match(r"lattice\.n(\d+)\.threads(\d+)\.(step_ms|spring_updates_per_s)$", name)
        if not m:
            continue
        threads = int(m.group(2))
        row = rows.setdefault(threads, {}).setdefault(int(m.group(1)), {"n": int(m.group(1)), "nodes": int(sz.get("nodes", 0)), "springs": int(sz.get("springs", 0))})
        row[m.group(3)] = o["value"]
    return {t: [r[n] for n in sorted(r)] for t, r in rows.items()}


def tool(ctx, name):
    return os.path.join(ctx["bin"], name)


def w(ctx, name):
    return os.path.join(ctx["work"], name)


def level_table(ctx, info_text):
    rows = {}
    for line in info_text.splitlines():
        m = re.match(r"\s*(\d+) x \d+ x \d+\s+\S+\s+(\d+)\s+(\d+)\s+(\d+)\s+(\d+)", line)
        if m:
            s, v, n, f, l = map(int, m.groups())
            rows[s] = (v, n, f, l)
    return rows


def json_objects(text):
    """JSON objects printed one per line (also as lines of a JSON array)."""
    try:
        whole = json.loads(text)
        items = whole if isinstance(whole, list) else [whole]
        for o in items:
            if isinstance(o, dict):
                yield o
        return
    except json.JSONDecodeError:
        pass
    for line in text.splitlines():
        line = line.strip().lstrip("[").rstrip(",").rstrip("]")
        if line.startswith("{"):
            try:
                yield json.loads(line)
            except json.JSONDecodeError:
                pass


def flatten(o, prefix=""):
    """Numeric leaves of nested dicts/lists as (dotted key, value)."""
    if isinstance(o, dict):
        for k, v in o.items():
            yield from flatten(v, f"{prefix}{k}.")
    elif isinstance(o, list):
        for i, v in enumerate(o):
            tag = v.get("scheme") or v.get("name") or str(i) if isinstance(v, dict) else str(i)
            yield from flatten(v, f"{prefix}{tag}.")
    elif isinstance(o, (int, float)) and not isinstance(o, bool):
        yield prefix.rstrip("."), o


def unit_of(key):
    for suffix, unit in (("_per_s", "1/s"), ("_ms", "ms"), ("_s", "s"), ("seconds", "s"), ("_mib", "MiB"), ("_mb", "MB"), ("_bytes", "B"), ("_hz", "Hz")):
        if key.endswith(suffix):
            return unit
    return ""


def example_records(ctx, record, name, args, label):
    exe = os.path.join(ctx["examples"], name)
    if not os.path.exists(exe):
        record(f"{label}.missing", 0, "", note=f"{exe} not built")
        return []
    p = subprocess.run([exe] + args, capture_output=True, text=True, env=dict(os.environ, RAYON_NUM_THREADS="2"))
    if p.returncode != 0:
        record(f"{label}.failed", p.returncode, "", note=p.stderr.strip()[-300:])
        return []
    objs = list(json_objects(p.stdout))
    for i, o in enumerate(objs):
        tag = o.get("name") or o.get("case") or str(i)
        if "value" in o and isinstance(o["value"], (int, float)):
            record(f"{label}.{tag}", o["value"], o.get("unit", ""), o.get("level"), o.get("sizes"), runs=o.get("runs", 1))
            continue
        for k, v in flatten(o):
            record(f"{label}.{tag}.{k}", v, unit_of(k), o.get("level"))
    return objs


FEM_KEYS = [
    ("free_dof", ""), ("nnz_k", ""), ("assembly_s", "s"), ("ordering_s", "s"), ("symbolic_s", "s"),
    ("numeric_s", "s"), ("nnz_l", ""), ("factor_gflop", "GFLOP"), ("factor_gflops", "GFLOP/s"),
    ("solve_s", "s"), ("solve_gflops", "GFLOP/s"), ("peak_rss_mib", "MiB"),
]
MODE_KEYS = [("total_s", "s"), ("factor_numeric_s", "s"), ("arpack_s", "s"), ("solves_s", "s"), ("operations", "")]


def fem_breakdown(ctx, record, sysf, s, row):
    """Where the FEM time goes at one level (lib/examples/fem_bench: in-library
    assembly, ordering, symbolic and numeric factorization with flop counts,
    one solve, and 20 modes split into factorization, ARPACK and solves)."""
    exe = os.path.join(ctx["examples"], "fem_bench")
    if not os.path.exists(exe):
        record("fem.missing", 0, "", note=f"{exe} not built")
        return
    p = subprocess.run([exe, sysf, "--modes", "20"], capture_output=True, text=True, env=dict(os.environ, RAYON_NUM_THREADS="2"))
    if p.returncode != 0:
        record("fem.failed", p.returncode, "", level=s, note=p.stderr.strip()[-300:])
        return
    o = json.loads(p.stdout.strip().splitlines()[-1])
    for k, unit in FEM_KEYS:
        record(f"fem.{k}", o[k], unit, level=s)
    for k, unit in MODE_KEYS:
        record(f"fem.modes.{k}", o["modes"][k], unit, level=s)
    row["fem"] = o


def peers(ctx, record, sysf, s, row):
    """CHOLMOD + eigsh and pyamg on the same system file (bench_peers.py in
    the bench venv), OpenBLAS on its own kernel choice, 2 threads."""
    py = ctx.get("peers_python")
    if not py:
        return
    env = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_CORETYPE", "OPENBLAS_L2_SIZE")}
    env.update(OMP_NUM_THREADS="2", OPENBLAS_NUM_THREADS="2")
    script = os.path.join(os.path.dirname(os.path.abspath(__file__)), "bench_peers.py")
    # pyamg's lobpcg takes minutes at the finer levels and does not reach
    # 1e-6 (issue 17's measurement: 352 s at voxel size 2): only at 4.
    extra = [] if s >= 4 else ["--skip-lobpcg"]
    p = subprocess.run([py, "-W", "ignore", script, sysf, "--level", str(s)] + extra, capture_output=True, text=True, env=env)
    if p.returncode != 0:
        record("peer.failed", p.returncode, "", level=s, note=p.stderr.strip()[-300:])
        return
    for o in json_objects(p.stdout):
        record(o["name"], o["value"], o.get("unit", ""), o.get("level"), note=o.get("note"))
        row[o["name"]] = o["value"]
    for peer, mine in (("peer.cholmod.static", "static_mg_s"), ("peer.cholmod_eigsh.modes", "modes_mg_s"), ("peer.pyamg_cg.static", "static_mg_s"), ("peer.pyamg_lobpcg.modes", "modes_mg_s")):
        if peer in row and mine in row:
            record(f"ratio.{peer[5:]}_over_mg", row[peer] / row[mine], "", level=s)


def h5py_python(ctx):
    """The python that has h5py: the bench's venv (a fresh machine's own
    python3 has none), else this one."""
    return ctx.get("peers_python") or sys.executable


def root_attr(ctx, path, name):
    """A root attribute of an HDF5 file, by h5py in the bench's venv."""
    code = "import sys, h5py; print(h5py.File(sys.argv[1], 'r').attrs[sys.argv[2]])"
    p = subprocess.run([h5py_python(ctx), "-c", code, path, name], capture_output=True, text=True)
    return float(p.stdout) if p.returncode == 0 else None


def slow_mode(ctx, record, sysf, level):
    """The V-cycle's slowest error on a system (lib/examples/mg_slow_mode):
    its convergence factor and how many nodes hold half of its energy."""
    exe = os.path.join(ctx["examples"], "mg_slow_mode")
    if not os.path.exists(exe):
        return None

    def run(extra):
        p = subprocess.run([exe, sysf] + extra, capture_output=True, text=True, env=dict(os.environ, RAYON_NUM_THREADS="2"))
        objs = list(json_objects(p.stdout)) if p.returncode == 0 else []
        if not objs:
            record("mg_slow_mode.failed", p.returncode, "", level, note=p.stderr.strip()[-300:])
            return None
        return objs[0]

    o = run([])
    if o is None:
        return None
    record("mg_slow_mode.factor", o["factor"], "", level, note="stationary V-cycle A-norm reduction of its slowest error")
    record("mg_slow_mode.nodes_half_energy", o["nodes_half_energy"], "", level, note="fewest fine nodes holding half of that error's energy")
    record("mg_slow_mode.patch_nodes", o.get("patch_nodes", 0), "", level, note="fine nodes in the patch smoother's slender-feature patches")
    plain = run(["--thin", "0"])
    if plain is not None:
        o["factor_no_patches"] = plain["factor"]
        record("mg_slow_mode.factor_no_patches", plain["factor"], "", level, note="the same without the patch smoother")
    return o


def large_case(ctx, record, run_timed, scale, fit_exponent, levels):
    """The muscle phantom at --scale SCALE (0.5: 280x440x142, its finest
    level ~2.8M DOF): setup plus one static mg solve, its peak RSS and PCG
    iterations, and how time and iterations grow from the levels above."""
    q = ["-q", "--threads", "2"]
    d = lambda name: w(ctx, f"large_{name}")
    p = subprocess.run([tool(ctx, "vx-phantom"), "muscle", "--scale", str(scale), "-o", d("slices"), "--truth", d("truth.h5")], capture_output=True, text=True, check=True)
    meta = dict(l.split(" ", 1) for l in p.stdout.splitlines() if " " in l)
    subprocess.run([tool(ctx, "vx-segment"), d("slices"), "-o", d("labels.h5"), "--spacing", meta["spacing"].strip(), "--seed", meta["seed"].strip()] + q, check=True)
    subprocess.run([tool(ctx, "vx-pyramid"), d("labels.h5"), "-o", d("hierarchy.h5"), "--levels", "1,2", "--fixed", "bottom:long:4mm", "--loaded", "top:long:4mm"] + q, check=True)
    material = os.path.join(os.path.dirname(os.path.abspath(__file__)), "muscle-material.toml")
    sysf = d("system_1.h5")
    sec, rss, _ = run_timed([tool(ctx, "vx-assemble"), d("hierarchy.h5"), "--level", "1", "-o", sysf, "--material", material] + q, 1)
    out = {"assemble_s": sec, "assemble_rss": rss}
    record("large.assemble", sec, "s", note=f"--scale {scale} phantom, finest level")
    record("large.assemble.peak_rss", rss, "MiB")
    static = d("static_mg.h5")
    sec, rss, _ = run_timed([tool(ctx, "vx-simulate"), sysf, "--method", "static", "--force", "0,0,1000", "--solver", "mg", "-o", static] + q, 1)
    out.update(static_mg_s=sec, static_mg_rss=rss, iterations=root_attr(ctx, static, "solver_iterations"))
    free = None
    code = "import sys, h5py; f = h5py.File(sys.argv[1], 'r'); print(3 * len(f['nodes']) - len(f['fixed_dofs']))"
    pf = subprocess.run([h5py_python(ctx), "-c", code, sysf], capture_output=True, text=True)
    if pf.returncode == 0:
        free = int(pf.stdout)
    out["free_dofs"] = free
    record("large.static_mg", sec, "s", sizes={"free_dofs": free}, note="whole process: read, hierarchy, one PCG solve to 1e-8")
    record("large.static_mg.peak_rss", rss, "MiB")
    if out["iterations"] is not None:
        record("large.static_mg.iterations", out["iterations"], "")
    out["slow_mode"] = slow_mode(ctx, record, sysf, "large")
    # Growth from the phantom's levels 4, 2, 1 to this case.
    xs, ys, its = [], [], []
    for s in (4, 2, 1):
        row = levels.get(s, {})
        f = w(ctx, f"static_mg_{s}.h5")
        if "static_mg_s" in row and os.path.exists(f):
            code = "import sys, h5py; f = h5py.File(sys.argv[1], 'r'); print(f.attrs['n_nodes'])"
            pn = subprocess.run([h5py_python(ctx), "-c", code, f], capture_output=True, text=True)
            if pn.returncode == 0:
                xs.append(float(pn.stdout))
                ys.append(row["static_mg_s"])
                its.append(root_attr(ctx, f, "solver_iterations"))
    code = "import sys, h5py; print(h5py.File(sys.argv[1], 'r').attrs['n_nodes'])"
    pn = subprocess.run([h5py_python(ctx), "-c", code, static], capture_output=True, text=True)
    if pn.returncode == 0 and xs:
        xs.append(float(pn.stdout))
        ys.append(sec)
        e = fit_exponent(xs, ys)
        if e is not None:
            out["exponent"] = e
            record("large.exponent.static_mg", e, "", note="whole static mg process time ~ nodes^exponent, levels 4, 2, 1 and the large case")
        known = [i for i in its if i]
        if known and out["iterations"]:
            growth = out["iterations"] / min(known) - 1.0
            out["iteration_growth"] = growth
            out["level_iterations"] = its
            record("large.iteration_growth", growth, "", note="PCG iterations of the large case over the fewest of levels 4, 2, 1, minus 1")
    for f in (sysf, d("labels.h5"), d("truth.h5")):
        if os.path.exists(f):
            os.remove(f)
    shutil.rmtree(d("slices"), ignore_errors=True)
    return out


def run(ctx, record, run_timed, run_records, fit_exponent):
    runs = ctx["runs"]
    t = {"levels": {}, "headline": {}}
    q = ["-q", "--threads", "2"]

    # What the machine can do at best (FMA peak, faer's dense product, read
    # bandwidth), to read the FEM rates against.
    t["machine"] = example_records(ctx, record, "machine_bench", [], "machine")

    # Muscle: phantom -> segment -> pyramid.
    p = subprocess.run([tool(ctx, "vx-phantom"), "muscle", "-o", w(ctx, "slices"), "--truth", w(ctx, "truth.h5")], capture_output=True, text=True, check=True)
    meta = dict(l.split(" ", 1) for l in p.stdout.splitlines() if " " in l)
    sec, rss, _ = run_timed([tool(ctx, "vx-segment"), w(ctx, "slices"), "-o", w(ctx, "labels.h5"), "--spacing", meta["spacing"].strip(), "--seed", meta["seed"].strip()] + q, runs)
    record("segment.full_phantom", sec, "s", sizes={"voxels": 140 * 220 * 71})
    record("segment.full_phantom.peak_rss", rss, "MiB")
    t["headline"]["segment"] = sec
    # Accuracy against the ground truth over noise levels, automatic class
    # count (in-library, phantom generation excluded from the times).
    t["segment_dice"] = example_records(ctx, record, "segment_bench", [",".join(str(n) for n in SEGMENT_NOISE)], "segment")
    # vx-segment on brain templates from PyPI wheels against the packages'
    # own tissue maps (pipelines/bench_mri.py, prepared in the bench venv);
    # a couple of minutes, so --quick runs it too, --no-mri skips it.
    if ctx.get("mri", True):
        t["segment_mri"] = bench_mri.run(ctx, record, run_timed)
    sec, rss, _ = run_timed([tool(ctx, "vx-pyramid"), w(ctx, "labels.h5"), "-o", w(ctx, "hierarchy.h5"), "--levels", "1,2,4,8,16", "--fixed", "bottom:long:4mm", "--loaded", "top:long:4mm"] + q, runs)
    record("pyramid.full_phantom_5_levels", sec, "s")
    record("pyramid.peak_rss", rss, "MiB")
    info = subprocess.run([tool(ctx, "vx-info"), w(ctx, "hierarchy.h5")], capture_output=True, text=True, check=True).stdout
    table = level_table(ctx, info)
    t["table1"] = table

    material = os.path.join(os.path.dirname(os.path.abspath(__file__)), "muscle-material.toml")
    levels = [16, 8, 4, 2] if ctx["quick"] else [16, 8, 4, 2, 1]
    for s in levels:
        row = {}
        sysf = w(ctx, f"system_{s}.h5")
        sec, rss, _ = run_timed([tool(ctx, "vx-assemble"), w(ctx, "hierarchy.h5"), "--level", str(s), "-o", sysf, "--material", material] + q, runs)
        row["assemble_s"], row["assemble_rss"] = sec, rss
        record("assemble", sec, "s", level=s, sizes={"nodes": table.get(s, (0, 0))[1]})
        fem_breakdown(ctx, record, sysf, s, row)
        # Level 1 takes minutes a run: once.
        sec, rss, _ = run_timed([tool(ctx, "vx-simulate"), sysf, "--method", "static", "--force", "0,0,1000", "--solver", "direct", "-o", w(ctx, f"static_{s}.h5")] + q, 1 if s == 1 else runs)
        row["static_s"], row["static_rss"] = sec, rss
        record("static_solve", sec, "s", level=s)
        r = 1 if s <= 2 else runs
        sec, rss, _ = run_timed([tool(ctx, "vx-modes"), sysf, "--modes", "20", "--solver", "direct", "-o", w(ctx, f"modes_{s}.h5")] + q, r)
        row["modes_s"], row["modes_rss"] = sec, rss
        record("modes_20", sec, "s", level=s)
        # The multigrid solver on the same systems, in the same run.
        if s <= 4:
            sec, rss, _ = run_timed([tool(ctx, "vx-simulate"), sysf, "--method", "static", "--force", "0,0,1000", "--solver", "mg", "-o", w(ctx, f"static_mg_{s}.h5")] + q, runs)
            row["static_mg_s"], row["static_mg_rss"] = sec, rss
            record("static_solve_mg", sec, "s", level=s)
            row["slow_mode"] = slow_mode(ctx, record, sysf, s)
            record("static_solve_mg.peak_rss", rss, "MiB", level=s)
            record("ratio.static_direct_over_mg", row["static_s"] / sec, "", level=s)
            sec, rss, _ = run_timed([tool(ctx, "vx-modes"), sysf, "--modes", "20", "--solver", "mg", "-o", w(ctx, f"modes_mg_{s}.h5")] + q, r)
            row["modes_mg_s"], row["modes_mg_rss"] = sec, rss
            record("modes_20_mg", sec, "s", level=s)
            record("modes_20_mg.peak_rss", rss, "MiB", level=s)
            record("ratio.modes_direct_over_mg", row["modes_s"] / sec, "", level=s)
            newmark = ["--method", "direct", "--scheme", "newmark", "--force", "0,0,1000", "--duration", "0.21", "--dt", "1e-3", "--frame-every", "10"]
            for solver in ("direct", "mg"):
                sec, rss, _ = run_timed([tool(ctx, "vx-simulate"), sysf] + newmark + ["--solver", solver, "-o", w(ctx, f"newmark_{solver}_{s}.h5")] + q, 1 if s <= 2 else runs)
                row[f"newmark_{solver}_s"] = sec
                record(f"newmark_22_frames_{solver}", sec, "s", level=s)
            record("ratio.newmark_direct_over_mg", row["newmark_direct_s"] / row["newmark_mg_s"], "", level=s)
            peers(ctx, record, sysf, s, row)
        if s >= 4:
            sec, rss, _ = run_timed([tool(ctx, "vx-simulate"), sysf, "--method", "direct", "--scheme", "seed", "--force", "0,0,1000", "--duration", "0.21", "--dt", "1e-3", "--frame-every", "10", "-o", w(ctx, f"direct_{s}.h5")] + q, runs)
            row["direct_s"] = sec
            record("direct_22_frames", sec, "s", level=s)
        record("peak_rss_level", max(v for k, v in row.items() if k.endswith("_rss")), "MiB", level=s)
        t["levels"][s] = row
        for f in (sysf,):
            if s == 1 and os.path.exists(f):
                os.remove(f)

    if not ctx["quick"]:
        t["large"] = large_case(ctx, record, run_timed, 0.5, fit_exponent, t["levels"])

    nodes = [table[s][1] for s in levels if s in table and "assemble_s" in t["levels"][s]]
    for key in ("assemble_s", "static_s", "modes_s"):
        xs = [table[s][1] for s in levels if key in t["levels"][s]]
        ys = [t["levels"][s][key] for s in levels if key in t["levels"][s]]
        e = fit_exponent(xs, ys)
        if e is not None:
            record(f"exponent.{key[:-2]}", e, "", note="time ~ nodes^exponent over the levels")
            t.setdefault("exponents", {})[key[:-2]] = e
    _ = nodes

    # The paper's muscle run: 450 nodes (level 8), 22 frames, 0.76 s.
    if 8 in t["levels"] and "direct_s" in t["levels"][8]:
        t["headline"]["muscle"] = t["levels"][8]["direct_s"]

    # Chair: the chair pipeline's stages and flags (pipelines/chair.mk):
    # phantom -> voxelize (resolution 21) -> pyramid -> springs -> 936 frames.
    subprocess.run([tool(ctx, "vx-phantom"), "chair", "-o", w(ctx, "chair.obj")], check=True, capture_output=True)
    sec, _, _ = run_timed([tool(ctx, "vx-voxelize"), w(ctx, "chair.obj"), "-o", w(ctx, "chair_labels.h5"), "--resolution", "21"] + q, runs)
    record("voxelize.chair", sec, "s")
    subprocess.run([tool(ctx, "vx-pyramid"), w(ctx, "chair_labels.h5"), "-o", w(ctx, "chair_h.h5"), "--levels", "1", "--fixed", "none", "--loaded", "none", "-q"], check=True)
    subprocess.run([tool(ctx, "vx-assemble"), w(ctx, "chair_h.h5"), "--level", "1", "--model", "springs", "-o", w(ctx, "chair_springs.h5")] + CHAIR_SPRING_FLAGS + ["-q"], check=True)
    chair_cmd = [tool(ctx, "vx-simulate"), w(ctx, "chair_springs.h5"), "-o", w(ctx, "chair_traj.h5")] + CHAIR_SIM_FLAGS + ["-v", "--threads"]
    chair_cmds = {"2": chair_cmd + ["2"], "1": chair_cmd + ["1"]}
    # The VM's speed drifts over minutes: half the chair runs here, half
    # after the library benchmarks, each 2-thread run next to a 1-thread one.
    chair_batch = max(runs, 5)
    chair = {}
    chair_samples(chair_cmds, chair_batch, chair)
    chair_info = subprocess.run([tool(ctx, "vx-info"), w(ctx, "chair_springs.h5")], capture_output=True, text=True).stdout
    t["chair_info"] = chair_info[chair_info.find("summary:"):] if "summary:" in chair_info else ""

    # Library benchmark programs.
    example_records(ctx, record, "render_bench", ["3"], "render")
    example_records(ctx, record, "bench_dynamics", ["390000", "20", "20"], "dynamics")
    objs = example_records(ctx, record, "springs_bench", (["--quick"] if ctx["quick"] else []) + [w(ctx, "chair_springs.h5")], "springs")
    t["lattice"] = lattice_table(objs)
    steps = chair_samples(chair_cmds, chair_batch, chair)
    both = chair_record(chair, steps, record)
    t["chair"], t["chair_1thread"] = both["2"], both["1"]
    t["headline"]["chair"] = t["chair"]["wall_s"]
    for threads, rows in sorted(t["lattice"].items()):
        e = fit_exponent([r["springs"] for r in rows], [r["step_ms"] for r in rows])
        if e is not None:
            record(f"exponent.springs_step.threads{threads}", e, "", note="Euler step time ~ springs^exponent over the block lattices")
            t.setdefault("lattice_exponents", {})[threads] = e
    return t


def chair_size(t):
    m = re.search(r"(\d+) nodes.*?(\d+) springs", t.get("chair_info", ""), re.S)
    return f"{int(m.group(1)):,} nodes, {int(m.group(2)):,} springs" if m else "see vx-info"


def report(result, t):
    m = result["machine"]
    recs = result["records"]
    out = ["# voxsim benchmark report", "",
           f"Machine: {m['cores']} cores, {m['cpu']}, {m['memory']}; {m['system']}. Created {result['created']}."
           + (f" Load average (1 min) {m['load_start']:.2f} at the start, {m['load_end']:.2f} at the end: other work on the machine slows every figure, and two threads most." if "load_start" in m else ""),
           "Every time is the median of several runs (see `runs` in results.json); stage tools are timed as whole processes (reading and writing files included) with `--threads 2`.", ""]
    out += ["## The paper's Table 1 on the phantom, with our per-level costs", "",
            "| voxel size | voxels (paper) | nodes (paper) | fixed (paper) | loaded (paper) | assemble s | static s | 20 modes s | 22 direct frames s | peak RSS MiB |",
            "|---|---|---|---|---|---|---|---|---|---|"]
    for s in sorted(t.get("table1", {}), reverse=True):
        v, n, f, l = t["table1"][s]
        pv, pn, pf, pl = PAPER_TABLE1.get(s, ("", "", "", ""))
        row = t["levels"].get(s, {})
        fmt = lambda k: f"{row[k]:.3f}" if k in row else "-"
        rss = max([row[k] for k in row if k.endswith("_rss")], default=None)
        out.append(f"| {s} | {v} ({pv}) | {n} ({pn}) | {f} ({pf}) | {l} ({pl}) | {fmt('assemble_s')} | {fmt('static_s')} | {fmt('modes_s')} | {fmt('direct_s')} | {rss:.0f} |" if rss else f"| {s} | {v} ({pv}) | {n} ({pn}) | {f} ({pf}) | {l} ({pl}) | - | - | - | - | - |")
    out += ["", "Fixed/loaded sets here are the 4 mm end slabs the pipeline uses (the paper's counts are of its own selection).", ""]
    out += ["## The paper's headline runs beside ours", "",
            "| run | paper (195 MHz R10000) | ours |", "|---|---|---|"]
    if "chair" in t.get("headline", {}):
        c = t["chair"]
        c1 = t.get("chair_1thread")
        one = f"; at 1 thread in the same minutes {c1['sim_s']:.3f} s simulation, {c1['wall_s']:.3f} s whole process" if c1 else ""
        out.append(f"| chair: 936 frames of the lattice (paper: 888 nodes, 6,326 springs; ours: {chair_size(t)}) | 93 s (with display) | {c['wall_s']:.3f} s whole vx-simulate process, median of {c['runs']} in two batches minutes apart (fastest {c['best_wall_s']:.3f} s; {c['cpu_s']:.3f} s of CPU): {c['sim_s']:.3f} s simulation (runs {c['best_sim_s']:.3f}-{c['worst_sim_s']:.3f} s), {c['write_s']:.3f} s writing the trajectory; {c['rate']:.3g} spring updates/s; {c['steps']:,} Euler steps{one} |")
    if "muscle" in t["headline"]:
        out.append(f"| muscle: 22 frames of direct integration at voxel size 8 (paper: 450 nodes) | 0.76 s | {t['headline']['muscle']:.3f} s (whole vx-simulate process) |")
    if "segment" in t["headline"]:
        out.append(f"| muscle: segment the 140x220x71 phantom (issue target: under 2 s on 2 cores) | - | {t['headline']['segment']:.2f} s (whole vx-segment process) |")
    rows = [o for o in t.get("segment_dice", []) if "dice_fcm" in o]
    if rows:
        out += ["", "## Segmentation accuracy against the phantom's ground truth", "",
                "Dice of the target mask; automatic class count (from the histogram valleys); seed voxel selection; in-library times (2 threads), phantom generation excluded.", "",
                "| noise | classes fcm / otsu | Dice fcm | Dice otsu | fcm s | otsu s |", "|---|---|---|---|---|---|"]
        for o in rows:
            out.append(f"| {o['noise']} | {o['classes_fcm']} / {o['classes_otsu']} | {o['dice_fcm']:.4f} | {o['dice_otsu']:.4f} | {o['fcm_s']:.3f} | {o['otsu_s']:.3f} |")
    out += bench_mri.report(t.get("segment_mri"))
    mg_rows = [s for s in sorted(t.get("levels", {}), reverse=True) if "static_mg_s" in t["levels"][s]]
    if mg_rows:
        out += ["", "## Multigrid (--solver mg) against the sparse Cholesky (--solver direct), same systems, same run", "",
                "Whole vx-simulate / vx-modes processes, 2 threads; ratio = direct time / mg time. Static: 1000 N on the loaded nodes, PCG to 1e-8. "
                "Modes: 20, LOBPCG residuals 1e-9 against ARPACK at 1e-12. Newmark: 210 steps of 1 ms, 22 frames, each step's solve warm-started.", "",
                "| voxel size | static direct s | static mg s | ratio | mg peak RSS MiB | 20 modes direct s | 20 modes mg s | ratio | Newmark direct s | Newmark mg s | ratio |",
                "|---|---|---|---|---|---|---|---|---|---|---|"]
        for s in mg_rows:
            row = t["levels"][s]
            f = lambda k: f"{row[k]:.2f}" if k in row else "-"
            ratio = lambda a, b: f"{row[a] / row[b]:.1f}x" if a in row and b in row else "-"
            out.append(f"| {s} | {f('static_s')} | {f('static_mg_s')} | {ratio('static_s', 'static_mg_s')} | {row.get('static_mg_rss', 0):.0f} | {f('modes_s')} | {f('modes_mg_s')} | {ratio('modes_s', 'modes_mg_s')} | {f('newmark_direct_s')} | {f('newmark_mg_s')} | {ratio('newmark_direct_s', 'newmark_mg_s')} |")
        if any("peer.cholmod.static" in t["levels"][s] for s in mg_rows):
            out += ["", "Peers on the same K and M (pipelines/bench_peers.py, in-process compute only, so they are favoured against our whole processes; 2 threads, OpenBLAS): ratio = peer time / mg time.", "",
                    "| voxel size | CHOLMOD factor+solve s | ratio | CHOLMOD + eigsh 20 modes s | ratio | pyamg SA + cg s | CG its | ratio | pyamg + lobpcg s | ratio |",
                    "|---|---|---|---|---|---|---|---|---|---|"]
            for s in mg_rows:
                row = t["levels"][s]
                f = lambda k: f"{row[k]:.2f}" if k in row else "-"
                ratio = lambda a, b: f"{row[a] / row[b]:.1f}x" if a in row and b in row else "-"
                its = f"{row['peer.pyamg_cg.iterations']:.0f}" if "peer.pyamg_cg.iterations" in row else "-"
                out.append(f"| {s} | {f('peer.cholmod.static')} | {ratio('peer.cholmod.static', 'static_mg_s')} | {f('peer.cholmod_eigsh.modes')} | {ratio('peer.cholmod_eigsh.modes', 'modes_mg_s')} | {f('peer.pyamg_cg.static')} | {its} | {ratio('peer.pyamg_cg.static', 'static_mg_s')} | {f('peer.pyamg_lobpcg.modes')} | {ratio('peer.pyamg_lobpcg.modes', 'modes_mg_s')} |")
    big = t.get("large")
    if big:
        its = ", ".join(f"{i:.0f}" for i in big.get("level_iterations", []) if i)
        out += ["", "## The large case: the --scale 0.5 phantom's finest level", "",
                f"{big.get('free_dofs') or 0:,} free DOFs. vx-assemble {big['assemble_s']:.1f} s ({big['assemble_rss']:.0f} MiB peak). "
                f"Static 1000 N by mg, whole process (read, hierarchy, one PCG solve to 1e-8): {big['static_mg_s']:.1f} s, peak RSS {big['static_mg_rss']:.0f} MiB (issue target: within 8 GB), "
                f"{big['iterations'] or 0:.0f} PCG iterations against {its} at levels 4, 2, 1 (growth {100 * big.get('iteration_growth', float('nan')):.0f} %, target at most 30 %); "
                f"time ~ nodes^{big.get('exponent', float('nan')):.2f} over levels 4, 2, 1 and this case (target at most 1.15)."]
        modes = [(str(lv), t["levels"].get(lv, {}).get("slow_mode")) for lv in (4, 2, 1)] + [("large", big.get("slow_mode"))]
        modes = [(lv, o) for lv, o in modes if o]
        if modes:
            out += ["", "Where the V-cycle is weak (lib/examples/mg_slow_mode: the cycle run as a stationary iteration, its slowest error after 30 steps; "
                    "a clamped block gives a factor under 0.3):", "",
                    "| level | convergence factor | without patches | fine nodes in patches | nodes holding half its energy | node holding most (grid index) |", "|---|---|---|---|---|---|"]
            for lv, o in modes:
                plain = o.get("factor_no_patches")
                plain = f"{plain:.2f}" if plain is not None else "-"
                out.append(f"| {lv} | {o['factor']:.2f} | {plain} | {o.get('patch_nodes', 0):,} | {o['nodes_half_energy']} of {o['nodes']:,} | {o['top_node_grid']} |")
    out += ["", "## Where the FEM time goes, per level (in-library, 2 threads)", "",
            "| voxel size | free DOF | nnz(K) | assembly s | ordering s | symbolic s | numeric s | nnz(L) | factor GFLOP | GFLOP/s | one solve s | 20 modes s | of which solves s | OP x |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for s in sorted(t.get("levels", {}), reverse=True):
        o = t["levels"][s].get("fem")
        if not o:
            continue
        md = o["modes"]
        out.append(f"| {s} | {o['free_dof']} | {o['nnz_k']} | {o['assembly_s']:.3f} | {o['ordering_s']:.3f} | {o['symbolic_s']:.3f} | {o['numeric_s']:.3f} | {o['nnz_l']} | {o['factor_gflop']:.1f} | {o['factor_gflops']:.1f} | {o['solve_s']:.4f} | {md['total_s']:.2f} | {md['solves_s']:.2f} | {md['operations']} |")
    out += ["", "A single-vector solve reads L twice, so it runs at memory speed; the 20 modes take one factorization plus one solve per ARPACK OP x.", ""]
    if t.get("machine"):
        out += ["## What this machine can do at best (lib/examples/machine_bench, best of 3)", "",
                "The FEM rates above against the machine's ceilings: independent fused multiply-adds on the widest vectors, "
                "faer's dense product C -= A B at the sizes of the top separators' updates, and the read bandwidth of main memory.", "",
                "| measure | 1 thread | 2 threads |", "|---|---|---|"]
        by = {}
        for o in t["machine"]:
            by.setdefault((o["name"], o.get("unit", "")), {})[o.get("sizes", {}).get("threads")] = o["value"]
        for (name, unit), v in by.items():
            cell = lambda k: f"{v[k]:.1f} {unit}" if k in v else "-"
            out.append(f"| {name} | {cell(1)} | {cell(2)} |")
        out.append("")
    out += ["", "## How cost grows with the number of nodes", ""]
    for k, e in t.get("exponents", {}).items():
        out.append(f"- {k}: time ~ nodes^{e:.2f}")
    if t.get("lattice"):
        out += ["", "## Mass-spring lattice: cost of a symplectic Euler step against size", "",
                "Block lattices of n x n x n voxels (structural, shear and flexion springs; springs counted exactly), "
                "median time per step (no output) at each thread count; spring updates/s = springs / step time. "
                "Every thread count gives the same bits.", ""]
        threads = sorted(t["lattice"])
        head = "| n | nodes | springs | " + " | ".join(f"{k} thread{'s' if k > 1 else ''}: ms/step | spring updates/s" for k in threads) + " |"
        out += [head, "|" + "---|" * (3 + 2 * len(threads))]
        by_n = {}
        for k in threads:
            for r in t["lattice"][k]:
                by_n.setdefault(r["n"], {"nodes": r["nodes"], "springs": r["springs"]})[k] = r
        for n in sorted(by_n):
            b = by_n[n]
            cells = [f"{b[k]['step_ms']:.3f} | {b[k]['spring_updates_per_s']:.3g}" if k in b else "- | -" for k in threads]
            out.append(f"| {n} | {b['nodes']:,} | {b['springs']:,} | " + " | ".join(cells) + " |")
        out.append("")
        for k, e in sorted(t.get("lattice_exponents", {}).items()):
            out.append(f"- {k} thread{'s' if k > 1 else ''}: step time ~ springs^{e:.2f}")
    out += ["", "## Every figure", "", "| name | level | value | unit | runs |", "|---|---|---|---|---|"]
    for r in recs:
        out.append(f"| {r['name']} | {r.get('level', '')} | {r['value']:.6g} | {r['unit']} | {r['runs']} |")
    out.append("")
    return "\n".join(out)
