"""Production-size benchmark (issue 14): correspondence and transfer on 175k..2.8M triangles.

Targets are procedural camels of about 175,000, 700,000, 1,400,000 and 2,800,000 triangles
(subdivided creatures, made by code), each with a horse source of the same size ("both
dense": the fitted mesh is dense, coarse-to-fine applies) and with a 17,000-triangle horse
("one dense"); all ~70 named landmarks as markers. Every case runs in child processes (one
for the correspondence, one for the transfer), so each peak memory (``ru_maxrss``) is the
case's own; a guard (``RLIMIT_AS``, default 7.5 GiB) turns a runaway into a reported failure.
The transfer's peak counts from the moment its inputs exist (meshes, correspondence, the
animation's matrices; on Linux the peak count is restarted there): making the procedural
creatures costs more than holding them, and is printed apart as the child's own peak.

Per case it prints: correspondence time and peak memory; transfer setup (build + factor +
one-off source operators) and factor time; per-frame time over 48 frames streamed in
batches of 8 (``TransferSolver.streaming()`` and one reused output array, as the pipeline and
the command line stream a shot; the fastest of ``PASSES`` = 3 passes over the shot, the first
pass paying the first writes to the batch arrays; split into right-hand sides,
back-substitution and placement)
and peak memory; the memory-bandwidth floor of the back-substitution and the ratio to it: the
factor the solver actually uses (the CHOLMOD factor itself when the solver calls CHOLMOD through
ctypes, ``solver/cholmod.py``: simplicial, its exact nonzeros; with cholespy's own API, CHOLMOD's
symbolic analysis of the same matrix run through ctypes: its ordering, the exact nonzeros of L
and the entries supernodes would store), bytes streamed per frame = 2 sweeps x (8 bytes per stored entry + 4 per
row index) / frames per right-hand-side block (``RHS_BLOCK`` / 3), at the measured copy
bandwidth; with another backend no floor is printed.

    .venv/bin/python bench/bench_scale.py [--sizes 175000,700000] [--modes both,one]
        [--frames 48] [--guard-gib 7.5] [--no-floor] [--phases] [--no-transfer]
        [--quality 175000:both,700000:one]

--phases adds the correspondence's phase times (proxy build, proxy fit, interpolation,
full-resolution passes, pairing, statistics, ...); --no-transfer skips the transfer half.
--quality SIZE:MODE,... (its own cases, nothing else runs) fits each case twice, directly at
full resolution (``coarse=False``) and through the automatic coarse-to-fine path, transfers
the benchmark's walk (``--frames`` poses) through both and prints the RMS difference of the
transferred targets as a fraction of the target's diagonal (mean and max over the poses; the
issue's criterion: mean <= 0.1 % at 175,000 triangles).

Targets (2-core machine): both-dense correspondence <= 10 s at 175k, <= 30 s at 700k,
<= 60 s at 1.4M triangles, peak <= 4 GB; one-dense correspondence <= 30 s at 2.8M; per frame
<= 0.25 s at 1.4M target vertices (2.8M triangles); transfer peak <= 3 GB.
"""
import argparse
import ctypes
import json
import os
import resource
import subprocess
import sys
import tempfile
import time

import numpy as np

SOURCE_SMALL = 17_000
PASSES = 3   # per-frame figures: the fastest of this many passes over the shot (the "min of 3")
TARGETS = {"corr_both": {175_000: 10.0, 700_000: 30.0, 1_400_000: 60.0},
           "corr_one": {2_800_000: 30.0}, "per_frame": {2_800_000: 0.25}}


def _peak_bytes():
    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return r if sys.platform == "darwin" else r * 1024


def _reset_peak():
    """Restart the peak-memory count from the memory now resident (Linux: ``clear_refs`` 5 resets
    VmHWM); True if it could. The transfer's peak then leaves out the transient memory of making
    the benchmark's creatures and animation (the inputs themselves stay counted)."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def _peak_since_reset():
    """VmHWM (bytes) of this process, or None where /proc is not there."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def _creatures(size, mode):
    from deformation_transfer.tooling.procedural import make_creature, marker_pairs
    tgt = make_creature("camel", target_triangles=size, seed=1, triangulation="random",
                        scale=1.3, rotation_z=20.0, location=(0.5, 0.2, 0.0))
    src = make_creature("horse", target_triangles=size if mode == "both" else SOURCE_SMALL,
                        seed=0)
    return src, tgt, marker_pairs(src, tgt)


# the phases --phases prints (timings keys of the correspondence; absent ones skipped)
PHASES = ("validate", "degenerate", "proxy", "proxy_other", "coarse_fit", "interpolate",
          "surface_index", "build", "closest_points", "refine_0", "refine_1", "refine_2",
          "pairing", "stats")


def child_correspond(size, mode, out):
    from deformation_transfer.correspondence import fit_correspondence
    src, tgt, M = _creatures(size, mode)
    t0 = time.perf_counter()
    corr = fit_correspondence(src.vertices, src.triangles, tgt.vertices, tgt.triangles, M)
    wall = time.perf_counter() - t0
    corr.save(out)
    return {"corr_s": wall, "corr_peak": _peak_bytes(), "fitted": corr.fitted,
            "phases": {k: corr.timings[k] for k in PHASES if k in corr.timings},
            "other_proxy": int(corr.stats.get("coarse_other_proxy_triangles", 0)),
            "coarse": int(corr.stats.get("coarse_proxy_triangles", 0)),
            "n_markers": int(len(M)), "src_t": int(len(src.triangles)),
            "tgt_t": int(len(tgt.triangles)), "tgt_v": int(len(tgt.vertices)),
            "coverage_t": corr.stats["target_paired_fraction"],
            "coverage_s": corr.stats["source_paired_fraction"],
            "mean_dist": corr.stats["mean_distance_relative"]}


def child_quality(size, mode, frames):
    """The transfers of the benchmark walk through the direct and the coarse-to-fine fits."""
    from deformation_transfer.correspondence import fit_correspondence
    from deformation_transfer.tooling.procedural import linear_blend_skin, walk_cycle
    from deformation_transfer.solver import TransferSolver
    src, tgt, M = _creatures(size, mode)
    res = {"src_t": int(len(src.triangles)), "tgt_t": int(len(tgt.triangles))}
    corrs = {}
    for name, coarse in (("direct", False), ("c2f", None)):
        t0 = time.perf_counter()
        corrs[name] = fit_correspondence(src.vertices, src.triangles, tgt.vertices, tgt.triangles,
                                         M, coarse=coarse)
        res[f"{name}_s"] = time.perf_counter() - t0
    res["c2f_how"] = ("proxy" if "coarse_proxy_triangles" in corrs["c2f"].stats else
                      "other proxy" if "coarse_other_proxy_triangles" in corrs["c2f"].stats else
                      "direct")
    anim = walk_cycle(src, frames)
    solvers = [TransferSolver(tgt.vertices, tgt.triangles, c.pairs, source_vertices=src.vertices,
                              source_triangles=src.triangles, motion_scale=c.motion_scale)
               for c in (corrs["direct"], corrs["c2f"])]
    diag = float(np.linalg.norm(tgt.vertices.max(0) - tgt.vertices.min(0)))
    rms, moved = [], []
    for s0 in range(0, frames, 8):
        X = linear_blend_skin(src.vertices, src.weights, anim.deform_matrices[s0:s0 + 8])
        Y0, Y1 = (sv.transfer(X) for sv in solvers)
        rms.extend(np.sqrt(((Y0 - Y1) ** 2).sum(-1).mean(-1)) / diag)
        moved.extend(np.sqrt(((Y0 - tgt.vertices) ** 2).sum(-1).mean(-1)) / diag)
        del X, Y0, Y1
    res.update({"rms_mean": float(np.mean(rms)), "rms_max": float(np.max(rms)),
                "moved_mean": float(np.mean(moved)), "peak": _peak_bytes()})
    return res


def run_quality(size, mode, frames, guard):
    q = _run_child({"what": "quality", "size": size, "mode": mode, "frames": frames}, guard)
    if "error" in q:
        print(f"{size:>9,} t target, {mode}-dense: quality FAILED: {q['error']}", flush=True)
        return
    ok = "" if size != 175_000 or mode != "both" else _mark(q["rms_mean"], 1e-3)
    print(f"quality {q['tgt_t']:,} t target, source {q['src_t']:,} t ({mode} dense): direct fit "
          f"{q['direct_s']:.1f} s, automatic ({q['c2f_how']}) {q['c2f_s']:.1f} s; transfers differ by "
          f"{q['rms_mean']:.2e} of the diagonal (mean RMS over {frames} poses{ok}; max "
          f"{q['rms_max']:.2e}; the walk moves the target by {q['moved_mean']:.2e}), peak "
          f"{_gib(q['peak'])}", flush=True)


def _copy_bandwidth(nbytes=256 << 20):
    """Bytes per second of a large array copy (read + write counted)."""
    a = np.ones(nbytes // 8)
    b = np.empty_like(a)
    best = np.inf
    for _ in range(3):
        t0 = time.perf_counter()
        np.copyto(b, a)
        best = min(best, time.perf_counter() - t0)
    return 2 * nbytes / best


class _CholmodSparse(ctypes.Structure):          # cholmod_sparse (CHOLMOD 3..5 layout)
    _fields_ = [("nrow", ctypes.c_size_t), ("ncol", ctypes.c_size_t), ("nzmax", ctypes.c_size_t),
                ("p", ctypes.c_void_p), ("i", ctypes.c_void_p), ("nz", ctypes.c_void_p),
                ("x", ctypes.c_void_p), ("z", ctypes.c_void_p), ("stype", ctypes.c_int),
                ("itype", ctypes.c_int), ("xtype", ctypes.c_int), ("dtype", ctypes.c_int),
                ("sorted", ctypes.c_int), ("packed", ctypes.c_int)]


class _CholmodFactor(ctypes.Structure):          # the leading fields of cholmod_factor
    _fields_ = [("n", ctypes.c_size_t), ("minor", ctypes.c_size_t), ("Perm", ctypes.c_void_p),
                ("ColCount", ctypes.c_void_p), ("IPerm", ctypes.c_void_p),
                ("nzmax", ctypes.c_size_t)] + [(f, ctypes.c_void_p) for f in
                                                ("p", "i", "x", "z", "nz", "next", "prev")] + \
               [(f, ctypes.c_size_t) for f in ("nsuper", "ssize", "xsize", "maxcsize", "maxesize")] + \
               [(f, ctypes.c_void_p) for f in ("super", "pi", "px", "s")] + \
               [(f, ctypes.c_int) for f in ("ordering", "is_ll", "is_super")]


def cholmod_factor_size(K):
    """The size of the factor cholespy makes of K: CHOLMOD's symbolic analysis (``cholmod_analyze``,
    cholespy's settings: automatic supernodal/simplicial choice, the default ordering methods) run
    through ctypes on the CHOLMOD that cholespy bundles. Returns ``{"lnz": nonzeros of L (exact,
    the column counts), "stored": values a supernodal solve streams (relaxed supernodes hold some
    explicit zeros), "indices": row indices it streams, "supernodal", "ordering"}``, or None when
    the library or its struct layout does not check out (then nothing is claimed)."""
    try:
        import cholespy
        d = os.path.dirname(cholespy.__file__)
        lib = ctypes.CDLL(os.path.join(d, next(f for f in os.listdir(d) if f.startswith("_cholespy_core"))))
        lib.cholmod_analyze.restype = ctypes.POINTER(_CholmodFactor)
    except Exception:
        return None
    common = ctypes.create_string_buffer(1 << 16)     # larger than any cholmod_common
    if not lib.cholmod_start(common):
        return None
    n = K.shape[0]
    K = K.tocsc()
    K.sort_indices()
    p, i = K.indptr.astype(np.int32), K.indices.astype(np.int32)
    x = np.ascontiguousarray(K.data, dtype=np.float64)
    A = _CholmodSparse(n, n, K.nnz, p.ctypes.data, i.ctypes.data, None, x.ctypes.data, None,
                       -1, 0, 1, 0, 1, 1)                # lower part, int, real, double, sorted, packed
    out = None
    f = lib.cholmod_analyze(ctypes.byref(A), common)
    if f:
        F = f.contents
        if F.n == n and F.Perm and F.ColCount:
            perm = np.ctypeslib.as_array(ctypes.cast(F.Perm, ctypes.POINTER(ctypes.c_int32)), (n,))
            cc = np.ctypeslib.as_array(ctypes.cast(F.ColCount, ctypes.POINTER(ctypes.c_int32)), (n,))
            lnz = int(cc.astype(np.int64).sum())
            if np.array_equal(np.sort(perm), np.arange(n)) and lnz >= n and F.is_super in (0, 1):
                names = {0: "natural", 1: "given", 2: "AMD", 3: "METIS", 4: "NESDIS", 5: "COLAMD"}
                sup = bool(F.is_super)
                stored = int(F.xsize) if sup else lnz
                if not sup or stored >= lnz:
                    out = {"lnz": lnz, "stored": stored, "indices": int(F.ssize) if sup else lnz,
                           "supernodal": sup, "ordering": names.get(F.ordering, str(F.ordering))}
        lib.cholmod_free_factor(ctypes.byref(f), common)
    lib.cholmod_finish(common)
    return out


def _floor(solver):
    """The memory-bandwidth floor of the back-substitution for the factor the solver uses: its
    stored values (8 bytes) and row indices (4 bytes) streamed twice (L, then L^T) per block of
    RHS_BLOCK right-hand-side columns (RHS_BLOCK / 3 frames), at the measured copy bandwidth."""
    from deformation_transfer.solver.sparse import RHS_BLOCK, BackgroundFactor
    factor = solver._factor.result() if isinstance(solver._factor, BackgroundFactor) else solver._factor
    if hasattr(factor, "factor_size"):  # CHOLMOD through ctypes (solver/cholmod.py): its own factor
        size = factor.factor_size()
    else:
        size = cholmod_factor_size(solver._split.K_ff) if solver.backend == "cholespy" else None
    if size is None:
        return {}
    per_block = RHS_BLOCK / 3                          # frames per right-hand-side block
    bytes_frame = 2 * (8 * size["stored"] + 4 * size["indices"]) / per_block
    bw = _copy_bandwidth()
    return {"factor_nnz": size["lnz"], "factor_stored": size["stored"],
            "ordering": size["ordering"], "bytes_frame": bytes_frame, "bandwidth": bw,
            "floor": bytes_frame / bw}


def child_transfer(size, mode, corr_path, frames, floor):
    from deformation_transfer.correspondence import Correspondence
    from deformation_transfer.tooling.procedural import linear_blend_skin, walk_cycle
    from deformation_transfer.solver import TransferSolver
    src, tgt, _ = _creatures(size, mode)
    corr = Correspondence.load(corr_path)
    anim = walk_cycle(src, frames)
    made_peak = _peak_bytes()          # the child's peak so far: making creatures and animation
    reset = _reset_peak()
    t0 = time.perf_counter()
    solver = TransferSolver(tgt.vertices, tgt.triangles, corr.pairs,
                            source_vertices=src.vertices, source_triangles=src.triangles,
                            motion_scale=corr.motion_scale)
    solver._prepare_source_rhs()
    setup = time.perf_counter() - t0
    batch = 8                         # frames stream: memory does not grow with their number
    out = np.empty((batch, len(tgt.vertices), 3))  # one output buffer for every batch, as a
    best = None                                    # streaming caller (pipeline, CLI) uses it
    from deformation_transfer.solver.sparse import single_threaded_blas
    with solver.streaming(), single_threaded_blas():  # as the command line's batch loop
        for _ in range(PASSES):       # the shot PASSES times; the fastest pass is reported
            for k in ("rhs", "solve", "place"):
                solver.timings.pop(k, None)
            t_frames = 0.0
            for s0 in range(0, frames, batch):
                X = linear_blend_skin(src.vertices, src.weights, anim.deform_matrices[s0:s0 + batch])
                t1 = time.perf_counter()
                Y = solver.transfer(X, out=out[:len(X)])
                t_frames += time.perf_counter() - t1
                assert np.isfinite(Y).all()
                del X, Y
            if best is None or t_frames < best[0]:
                best = (t_frames, {k: solver.timings.get(k, 0.0) for k in ("rhs", "solve", "place")})
    t_frames, phase = best
    from deformation_transfer.solver.sparse import BackgroundFactor
    factor = solver._factor.result() if isinstance(solver._factor, BackgroundFactor) else solver._factor
    threads = getattr(factor, "threads", None)   # set by the ctypes CHOLMOD factor only
    res = {"setup_s": setup, "factor_s": solver.timings["factor"],
           "backend": solver.backend + (f", CHOLMOD via ctypes, {threads} solve threads" if threads else ""),
           "build_s": solver.timings["build"], "prepare_s": solver.timings["prepare"],
           "per_frame": t_frames / frames,
           "rhs": phase["rhs"] / frames, "solve": phase["solve"] / frames,
           "place": phase["place"] / frames,
           "transfer_peak": (_peak_since_reset() if reset else None) or _peak_bytes(),
           "child_peak": max(made_peak, _peak_bytes()), "unknowns": int(solver.system_size)}
    if floor:
        res.update(_floor(solver))
    return res


def _run_child(args, guard):
    env = dict(os.environ)
    cmd = [sys.executable, os.path.abspath(__file__), "--child", json.dumps(args),
           "--guard-gib", str(guard)]
    p = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if p.returncode != 0:
        tail = (p.stderr.strip().splitlines() or ["?"])[-1]
        return {"error": tail[:200]}
    return json.loads(p.stdout.strip().splitlines()[-1])


def _gib(b):
    return f"{b / (1 << 30):.2f} GiB"


def _mark(value, limit):
    return "" if limit is None else (" OK" if value <= limit else " MISSED")


def run_case(size, mode, frames, guard, floor, phases=False, transfer=True):
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "corr.npz")
        c = _run_child({"what": "corr", "size": size, "mode": mode, "out": path}, guard)
        if "error" in c:
            print(f"{size:>9,} t target, {mode}-dense: correspondence FAILED: {c['error']}",
                  flush=True)
            return
        lim = TARGETS["corr_both" if mode == "both" else "corr_one"].get(size)
        how = (f"coarse-to-fine, proxy {c['coarse']:,} t" if c["coarse"] else
               f"onto the other's proxy {c['other_proxy']:,} t, refined" if c["other_proxy"] else
               "direct")
        print(f"{c['tgt_v']:>9,} v / {c['tgt_t']:>9,} t target, source {c['src_t']:,} t "
              f"({mode} dense), {c['n_markers']} markers, fitted {c['fitted']} ({how}): "
              f"correspondence {c['corr_s']:.1f} s"
              f"{'' if lim is None else f' (target {lim:g} s' + _mark(c['corr_s'], lim) + ')'}, "
              f"peak {_gib(c['corr_peak'])}{_mark(c['corr_peak'], 4e9)}; coverage "
              f"{c['coverage_t']:.1%} / {c['coverage_s']:.1%}, mean distance "
              f"{c['mean_dist']:.2e} of the diagonal", flush=True)
        if phases:
            print("    phases: " + ", ".join(f"{k} {v:.2f}" for k, v in c["phases"].items()) + " s",
                  flush=True)
        if not transfer:
            return
        t = _run_child({"what": "transfer", "size": size, "mode": mode, "corr": path,
                        "frames": frames, "floor": floor}, guard)
        if "error" in t:
            print(f"    transfer FAILED: {t['error']}", flush=True)
            return
        plim = TARGETS["per_frame"].get(size)
        line = (f"    transfer ({t['backend']}, {t['unknowns']:,} unknowns): setup "
                f"{t['setup_s']:.2f} s (build {t['build_s']:.2f}, factor {t['factor_s']:.2f}, source "
                f"operators {t['prepare_s']:.2f} s), per frame "
                f"{t['per_frame'] * 1e3:.1f} ms{_mark(t['per_frame'], plim)} over {frames} frames (fastest of {PASSES} passes) "
                f"(rhs {t['rhs'] * 1e3:.1f}, back-substitution {t['solve'] * 1e3:.1f}, placement "
                f"{t['place'] * 1e3:.1f} ms), peak {_gib(t['transfer_peak'])}"
                f"{_mark(t['transfer_peak'], 3e9)} (the child with the making of the creatures "
                f"{_gib(t['child_peak'])})")
        if "floor" in t:
            line += (f"; floor: CHOLMOD factor ({t['ordering']}) {t['factor_nnz'] / 1e6:.1f} M nonzeros "
                     f"({t['factor_stored'] / 1e6:.1f} M stored), "
                     f"{t['bytes_frame'] / 1e6:.1f} MB streamed per frame, copy "
                     f"{t['bandwidth'] / 1e9:.1f} GB/s -> {t['floor'] * 1e3:.2f} ms "
                     f"(back-substitution {t['solve'] / t['floor']:.1f}x, whole frame "
                     f"{t['per_frame'] / t['floor']:.1f}x the floor); per target vertex "
                     f"{t['per_frame'] / t['unknowns'] * 1e9:.0f} ns a frame, "
                     f"{t['factor_stored'] / t['unknowns']:.1f} stored factor entries")
        print(line, flush=True)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="175000,700000,1400000,2800000")
    ap.add_argument("--modes", default="both,one")
    ap.add_argument("--frames", type=int, default=48)
    ap.add_argument("--guard-gib", type=float, default=7.5)
    ap.add_argument("--no-floor", action="store_true")
    ap.add_argument("--phases", action="store_true")
    ap.add_argument("--no-transfer", action="store_true")
    ap.add_argument("--quality", default=None)
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.child:
        guard = int(a.guard_gib * (1 << 30))
        resource.setrlimit(resource.RLIMIT_AS, (guard, guard))
        job = json.loads(a.child)
        if job["what"] == "corr":
            res = child_correspond(job["size"], job["mode"], job["out"])
        elif job["what"] == "quality":
            res = child_quality(job["size"], job["mode"], job["frames"])
        else:
            res = child_transfer(job["size"], job["mode"], job["corr"], job["frames"],
                                 job["floor"])
        print(json.dumps(res))
        return 0
    if a.quality:
        for case in a.quality.split(","):
            size, _, mode = case.partition(":")
            run_quality(int(size), mode or "both", a.frames, a.guard_gib)
        return 0
    for size in [int(s) for s in a.sizes.split(",")]:
        for mode in a.modes.split(","):
            run_case(size, mode, a.frames, a.guard_gib, not a.no_floor, a.phases,
                     not a.no_transfer)
    return 0


if __name__ == "__main__":
    sys.exit(main())
