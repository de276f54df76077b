"""Runtime benchmark: every row of the runtime's speed table (docs/runtime.md, "Performance") in one run, on one
bundle and one set of orbit-camera rays, plus where the cycles go.

    python bench/runtime.py BUNDLE ASSET [--rays 65536] [--repeat 3] [--out bench/results/runtime.json]
                            [--no-profile] [--baseline-lib OLD/libnbvh_runtime.so]

Rows (closest hit, rays per second):

* onnxruntime (reference): ``NeuralBVH(backend="onnxruntime")``, all cores;
* native C++, 1 and 2 threads (the 2-thread row gives the scaling ratio), with the MLP's GFLOP/s over the whole
  query and the MLP kernels' own GFLOP/s (the profile's share of the query time), against the FMA peak of the
  kernels' ISA;
* Embree on the original triangles: the Python oracle (``EmbreeOracle``, 1 and 2 threads, as before) and Embree 3
  from C++ (``rtcIntersect1`` per ray, the tool below);
* the Embree adapter: the same camera rays through the bundle as Embree user geometry, per-ray callbacks
  (``rtcIntersect1``) and the batched two-pass API (``nbvh::embree::BatchIntersector``), as a fraction of the
  direct runtime;
* secondary rays (bounces): rays from the native runtime's camera hits, cosine-distributed about the predicted
  normal with nbvh-trace's offsets (``tnear`` = 3 held-out depth errors), native 1 and 2 threads.

The C++ rows come from ``nbvh_runtime_bench`` (client/runtime/tools/bench_main.cpp) in the runtime's build folder
(``$NBVH_RUNTIME_BUILD``, default build/runtime). The profile: ``perf record`` of the native 1-thread row when
``perf`` works, else the tool's own SIGPROF sampler (symbolised with ``nm``); the summary (share of samples per
phase and the top functions) is written next to the JSON (``<out>.profile.txt``) and into it.

``--baseline-lib`` times the native rows of a second build of ``libnbvh_runtime.so`` in the same run, interleaved
with the current one (best of the repeats each), and prints the ratio; ``--baseline-tool`` does the same for the C++
rows with a second build's ``nbvh_runtime_bench`` (the two tools alternate, two rounds each): how changes are
compared on a noisy machine.

Exits 1 when the native runtime's hits disagree with the reference on more than 0.1 % of the camera or bounce rays
(so the short run in scripts/test.sh is a check, not only a timing).
"""

from __future__ import annotations

import argparse
import ctypes
import functools
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from nbvh.client.query import NeuralBVH
from nbvh.worker.assets import load_asset
from nbvh.worker.fidelity.render import orbit_cameras
from nbvh.worker.oracle import EmbreeOracle

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))  # for tests.support, the helpers the secondary-ray tests use too

from tests.support.secondary_rays import cosine_directions, held_out_depth_error  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"
MIN_AGREEMENT = 0.999
BOUNCE_TNEAR_ERRORS = 3.0  # nbvh-trace's --neural-tnear default
BOUNCE_OFFSET = 1e-4  # nbvh-trace's ray_epsilon, a fraction of the scene radius
BOUNCES_PER_HIT = 4

# Profile phases: the first pattern that matches a symbol names its phase.
PHASES = [
    ("MLP (dense layers)", r"dense|gemm|mlp_layer"),
    ("grid encoding", r"encode|grid|gather"),
    ("sigmoid / decoding", r"exp|evaluate_block|decode|finish_block"),
    ("traversal", r"trace|advance|slab|Runtime::Impl|wavefront|leaf"),
    ("thread pool / sync", r"ThreadPool|parallel_|Job::|futex|sched|pthread|condition"),
]


def build_dir() -> Path:
    path = Path(os.environ.get("NBVH_RUNTIME_BUILD", "build/runtime"))
    return path if path.is_absolute() else REPO / path


def cpu_mhz() -> float:
    mhz = 0.0
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("cpu MHz"):
                mhz = max(mhz, float(line.split(":")[1]))
    except OSError:
        pass
    return mhz or 2000.0


def cpu_peak_gflops(threads: int, lanes: int = 8) -> tuple[float, str]:
    """FMA peak: threads x GHz x 2 FMA ports x ``lanes`` fp32 lanes (8: AVX2, 16: AVX-512) x 2 flops; clock from
    /proc/cpuinfo."""
    ghz = cpu_mhz() / 1000
    return threads * ghz * 2 * lanes * 2, f"{threads} x {ghz:.2f} GHz x 2 FMA x {lanes} lanes x 2"


def kernel_lanes(kernels: str) -> int:
    return 16 if "avx512" in kernels else 8


def timed(fn, repeat: int, min_seconds: float = 0.25) -> float:
    """Best seconds per call over ``repeat`` rounds. A round calls ``fn`` until ``min_seconds`` have passed: a few
    thousand rays take about a millisecond, far below the timer's and the scheduler's noise."""
    fn()  # warm-up
    best = float("inf")
    for _ in range(repeat):
        calls, start = 0, time.perf_counter()
        while True:
            fn()
            calls += 1
            elapsed = time.perf_counter() - start
            if elapsed >= min_seconds:
                break
        best = min(best, elapsed / calls)
    return best


def timed_interleaved(fns: dict[str, object], repeat: int, min_seconds: float = 0.25) -> dict[str, float]:
    """:func:`timed` for several functions, their rounds interleaved (so load changes hit all of them alike)."""
    for fn in fns.values():
        fn()
    best = dict.fromkeys(fns, float("inf"))
    for _ in range(repeat):
        for name, fn in fns.items():
            calls, start = 0, time.perf_counter()
            while True:
                fn()
                calls += 1
                elapsed = time.perf_counter() - start
                if elapsed >= min_seconds:
                    break
            best[name] = min(best[name], elapsed / calls)
    return best


class LibraryBundle:
    """A bundle opened through a given ``libnbvh_runtime.so`` (for --baseline-lib: two builds in one process)."""

    def __init__(self, lib_path: Path, bundle: Path, threads: int) -> None:
        from nbvh.client.query import native

        self._lib = ctypes.CDLL(str(lib_path))
        native._declare(self._lib)
        self._handle = ctypes.c_void_p()
        options = native._OpenOptions(threads, 0, 0)
        status = self._lib.nbvh_open(os.fsencode(bundle), ctypes.byref(options), ctypes.byref(self._handle))
        if status != 0:
            raise RuntimeError(f"{lib_path}: nbvh_open failed ({status})")
        self._hit_dtype = native.HIT_DTYPE

    def closest_hit(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        out = np.zeros(len(o), self._hit_dtype)
        f32p = ctypes.POINTER(ctypes.c_float)
        status = self._lib.nbvh_closest_hit(
            self._handle, o.ctypes.data_as(f32p), d.ctypes.data_as(f32p), None, None, None, len(o), out.ctypes.data
        )
        if status != 0:
            raise RuntimeError(f"nbvh_closest_hit failed ({status})")
        return out

    def close(self) -> None:
        if self._handle:
            self._lib.nbvh_close(self._handle)
            self._handle = None


def bounce_rays(o, d, hits, radius: float, tnear: float, seed: int = 0):
    """nbvh-trace's bounces off the neural hits: origin offset along the normal facing the ray, cosine directions."""
    rng = np.random.default_rng(seed)
    j = np.repeat(np.nonzero(hits.hit)[0], BOUNCES_PER_HIT)
    d64 = d[j].astype(np.float64)
    n = hits.normal[j].astype(np.float64)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
    n = np.where((np.sum(n * d64, axis=1) > 0)[:, None], -n, n)
    points = o[j] + hits.t[j, None] * d64 + BOUNCE_OFFSET * radius * n
    dirs = cosine_directions(rng, n)
    return points.astype(np.float32), dirs.astype(np.float32), np.full(len(j), tnear, np.float32)


def write_rays(folder: Path, o, d, tmin=None) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    np.ascontiguousarray(o, np.float32).tofile(folder / "origins.f32")
    np.ascontiguousarray(d, np.float32).tofile(folder / "directions.f32")
    if tmin is not None:
        np.ascontiguousarray(tmin, np.float32).tofile(folder / "tmin.f32")
    return folder


def run_tool(args: list[str], prefix: list[str] | None = None) -> dict:
    proc = subprocess.run([*(prefix or []), *args], capture_output=True, text=True, timeout=1800)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(args[:1])} failed ({proc.returncode}): {proc.stderr[-2000:]}")
    text = proc.stdout
    return json.loads(text[text.index("{") :])


def perf_works() -> bool:
    if not shutil.which("perf"):
        return False
    proc = subprocess.run(
        ["perf", "record", "-q", "-o", "/dev/null", "--", "true"], capture_output=True, text=True, timeout=60
    )
    return proc.returncode == 0


def phase_of(symbol: str) -> str:
    for name, pattern in PHASES:
        if re.search(pattern, symbol):
            return name
    return "other"


def summarise(symbols: list[tuple[str, float]], source: str) -> dict:
    total = sum(s for _, s in symbols) or 1.0
    phases: dict[str, float] = {}
    for sym, share in symbols:
        phases[phase_of(sym)] = phases.get(phase_of(sym), 0.0) + share / total
    top = sorted(symbols, key=lambda x: -x[1])[:25]
    return {
        "source": source,
        "phases": dict(sorted(phases.items(), key=lambda x: -x[1])),
        "top": [{"symbol": s, "share": v / total} for s, v in top],
    }


def profile_perf(tool_args: list[str], workdir: Path) -> tuple[dict, str]:
    data = workdir / "perf.data"
    run_tool(tool_args, ["perf", "record", "-q", "-F", "1999", "-g", "-o", str(data), "--"])
    report = subprocess.run(
        ["perf", "report", "-i", str(data), "--no-children", "--sort", "symbol", "--stdio", "-g", "none"],
        capture_output=True,
        text=True,
        timeout=600,
    ).stdout
    symbols = []
    for line in report.splitlines():
        m = re.match(r"\s*([\d.]+)%\s+\[[.k]\]\s+(.*?)(\s+-\s+-)?\s*$", line)
        if m:
            symbols.append((m.group(2), float(m.group(1))))
    return summarise(symbols, "perf record -F 1999 (self time per symbol)"), report


def profile_sampler(tool_args: list[str], tool: Path, workdir: Path) -> tuple[dict, str]:
    samples = workdir / "samples.txt"
    run_tool([*tool_args, "--sample-out", str(samples)])
    nm = subprocess.run(["nm", "-C", "--defined-only", "-n", str(tool)], capture_output=True, text=True).stdout
    addrs, names = [], []
    for line in nm.splitlines():
        parts = line.split(" ", 2)
        if len(parts) == 3 and parts[1].lower() in ("t", "w"):
            addrs.append(int(parts[0], 16))
            names.append(parts[2])
    order = np.argsort(addrs)
    addrs_s = np.asarray(addrs, np.int64)[order]
    names_s = [names[i] for i in order]
    pcs = [int(x, 16) for x in samples.read_text().split() if not x.startswith("#") and re.fullmatch(r"[0-9a-f]+", x)]
    counts: dict[str, float] = {}
    for pc in pcs:
        k = int(np.searchsorted(addrs_s, pc, side="right")) - 1
        sym = names_s[k] if 0 <= k < len(names_s) else "[outside the executable]"
        counts[sym] = counts.get(sym, 0.0) + 1
    text = "\n".join(f"{100 * c / max(len(pcs), 1):6.2f}%  {s}" for s, c in sorted(counts.items(), key=lambda x: -x[1]))
    return summarise(list(counts.items()), f"SIGPROF sampler, {len(pcs)} samples (self time per symbol)"), text


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("bundle", type=Path)
    parser.add_argument("asset", type=Path)
    parser.add_argument("--rays", type=int, default=1 << 16)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--out", type=Path, default=RESULTS / "runtime.json")
    parser.add_argument("--no-profile", action="store_true", help="skip the profile of the native 1-thread row")
    parser.add_argument("--baseline-lib", type=Path, help="a second libnbvh_runtime.so to time side by side")
    parser.add_argument(
        "--baseline-tool", type=Path, help="a second build's nbvh_runtime_bench: its native rows, alternated with ours"
    )
    args = parser.parse_args()
    scene = load_asset(args.asset).scene
    lo, hi = scene.bounds()
    radius = 0.5 * float(np.linalg.norm(np.asarray(hi) - np.asarray(lo)))
    side = int(np.sqrt(args.rays))
    cam = orbit_cameras(scene.bounds(), "Y", 1, side, side)[0]
    origins, dirs = cam.rays()
    o32, d32 = np.ascontiguousarray(origins, np.float32), np.ascontiguousarray(dirs, np.float32)
    rows: list[dict] = []
    reference = NeuralBVH.open(args.bundle, backend="onnxruntime")
    ref_hits = reference.closest_hit(o32, d32)
    segments = ref_hits.segments_evaluated
    m = reference.model
    dims = [m.input_width] + [m.mlp_width] * m.mlp_hidden_layers + [m.output_count]
    flops_per_segment = 2 * sum(dims[i] * dims[i + 1] for i in range(len(dims) - 1))
    if m.point_normal_width:
        pdims = [m.levels * m.features_per_level] + [m.point_normal_width] * m.point_normal_layers + [3]
        flops_per_segment += 2 * sum(pdims[i] * pdims[i + 1] for i in range(len(pdims) - 1))
    t = timed(lambda: reference.closest_hit(o32, d32), max(1, args.repeat // 2))
    rows.append({"path": "onnxruntime (reference)", "rays": "camera", "threads": os.cpu_count(), "seconds": t})

    # Native, through the Python binding (what NeuralBVH users get), interleaved with --baseline-lib if given.
    print(f"load average {os.getloadavg()[0]:.1f} at the start", file=sys.stderr)
    natives = {threads: NeuralBVH.open(args.bundle, backend="native", threads=threads) for threads in (1, 2)}
    native_hits = natives[1].closest_hit(o32, d32)
    agreement = {"camera": float(np.mean(native_hits.hit == ref_hits.hit))}
    fns = {f"native {k}": functools.partial(v.closest_hit, o32, d32) for k, v in natives.items()}
    baselines = {}
    if args.baseline_lib:
        baselines = {k: LibraryBundle(args.baseline_lib, args.bundle, k) for k in (1, 2)}
        fns |= {f"baseline {k}": functools.partial(v.closest_hit, o32, d32) for k, v in baselines.items()}
    best = timed_interleaved(fns, args.repeat)
    for threads in (1, 2):
        rows.append({"path": "native C++", "rays": "camera", "threads": threads, "seconds": best[f"native {threads}"]})
        if baselines:
            rows.append(
                {
                    "path": f"native C++, baseline {args.baseline_lib}",
                    "rays": "camera",
                    "threads": threads,
                    "seconds": best[f"baseline {threads}"],
                }
            )
    for b in baselines.values():
        b.close()

    for threads in (1, 2):
        oracle = EmbreeOracle(scene, threads=threads)
        t = timed(functools.partial(oracle.closest_hit, o32, d32), args.repeat)
        rows.append(
            {
                "path": "Embree on the original triangles (Python oracle)",
                "rays": "camera",
                "threads": threads,
                "seconds": t,
            }
        )

    # Secondary rays: bounces off the native camera hits.
    error = held_out_depth_error(args.bundle)
    tnear = BOUNCE_TNEAR_ERRORS * error if error > 0 else 0.0
    bo, bd, bt = bounce_rays(o32, d32, native_hits, radius, tnear)
    ref_bounce = reference.closest_hit(bo, bd, bt)
    nat_bounce = natives[1].closest_hit(bo, bd, bt)
    agreement["bounce"] = float(np.mean(nat_bounce.hit == ref_bounce.hit)) if len(bo) else 1.0

    # The C++ rows, in one process: native (again, for the profile's phases), Embree 3 on the triangles, the adapter.
    tool = build_dir() / "nbvh_runtime_bench"
    tool_json: dict = {}
    profile: dict | None = None
    with tempfile.TemporaryDirectory(prefix="nbvh-bench-") as tmp:
        work = Path(tmp)
        cam_dir = write_rays(work / "camera", o32, d32)
        bounce_dir = write_rays(work / "bounce", bo, bd, bt)
        mesh_dir = work / "mesh"
        mesh_dir.mkdir()
        np.ascontiguousarray(scene.positions, np.float32).tofile(mesh_dir / "positions.f32")
        np.ascontiguousarray(scene.triangles, np.uint32).tofile(mesh_dir / "triangles.u32")
        if tool.is_file():
            common = [
                str(args.bundle),
                "--rays",
                f"camera={cam_dir}",
                "--rays",
                f"bounce={bounce_dir}",
                "--mesh",
                str(mesh_dir),
                "--threads",
                "1,2",
            ]
            rows_arg = ["--rows", "native,triangles,adapter-callback,adapter-stream,adapter-batch"]
            if args.baseline_tool:
                # Two processes cannot interleave their rounds: alternate them instead, best of each row kept.
                rounds = max(1, (args.repeat + 1) // 2)
                runs = []
                for _ in range(2):
                    runs.append(("", run_tool([str(tool), *common, *rows_arg, "--repeat", str(rounds)])))
                    runs.append(
                        (
                            ", baseline",
                            run_tool([str(args.baseline_tool), *common, "--rows", "native", "--repeat", str(rounds)]),
                        )
                    )
                tool_json = {"kernels": runs[0][1].get("kernels", ""), "rows": []}
                bests: dict[tuple, dict] = {}
                for suffix, out in runs:
                    for r in out["rows"]:
                        key = (r["row"] + suffix, r["rays"], r["threads"])
                        if key not in bests or r["seconds"] < bests[key]["seconds"]:
                            bests[key] = {**r, "row": r["row"] + suffix}
                tool_json["rows"] = list(bests.values())
            else:
                tool_json = run_tool([str(tool), *common, *rows_arg, "--repeat", str(args.repeat)])
            if not args.no_profile:
                prof_args = [
                    str(tool),
                    str(args.bundle),
                    "--rays",
                    f"camera={cam_dir}",
                    "--rows",
                    "native",
                    "--threads",
                    "1",
                    "--seconds",
                    "1.0",
                    "--repeat",
                    "3",
                ]
                if perf_works():
                    profile, report_text = profile_perf(prof_args, work)
                elif shutil.which("nm"):
                    profile, report_text = profile_sampler(prof_args, tool, work)
                if profile is not None:
                    profile["report"] = report_text
        else:
            print(f"{tool} not built: no C++ rows (Embree 3, adapter) and no profile", file=sys.stderr)

    kernels = tool_json.get("kernels", "")
    lanes = kernel_lanes(kernels)
    tool_rows = tool_json.get("rows", [])
    names = {
        "native": "native C++ (C++ caller)",
        "native, baseline": "native C++ (C++ caller), baseline build",
        "triangles": "Embree 3 on the original triangles (C++, rtcIntersect1)",
        "adapter-callback": "Embree adapter: rtcIntersect1, a callback per ray",
        "adapter-stream": "Embree adapter: rtcIntersect1M streams",
        "adapter-batch": "Embree adapter: BatchIntersector (two passes)",
    }
    for r in tool_rows:
        rows.append(
            {"path": names.get(r["row"], r["row"]), "rays": r["rays"], "threads": r["threads"], "seconds": r["seconds"]}
        )
    # The bounce rows through the Python binding too (the tool's are the C++ caller's).
    bounce_best = timed_interleaved(
        {k: functools.partial(v.closest_hit, bo, bd, bt) for k, v in natives.items()}, args.repeat
    )
    for threads in (1, 2):
        rows.append({"path": "native C++", "rays": "bounce", "threads": threads, "seconds": bounce_best[threads]})
    natives.clear()

    bounce_segments = next((r["segments"] for r in tool_rows if r["rays"] == "bounce" and r["row"] == "native"), 0)
    counts = {"camera": len(o32), "bounce": len(bo)}
    segs = {"camera": segments, "bounce": bounce_segments}
    for r in rows:
        r["rays_per_s"] = counts[r["rays"]] / r["seconds"]
        if r["path"].startswith("native C++"):
            peak, how = cpu_peak_gflops(r["threads"], lanes)
            flops = flops_per_segment * segs[r["rays"]]
            r["mlp_gflops"] = flops / r["seconds"] / 1e9
            r["fma_peak_gflops"] = peak
            r["peak_formula"] = how

    def row(path: str, rays: str, threads: int) -> dict | None:
        return next((r for r in rows if r["path"] == path and r["rays"] == rays and r["threads"] == threads), None)

    native_1, native_2 = row("native C++", "camera", 1), row("native C++", "camera", 2)
    ratios: dict[str, float] = {"native_2_over_1_threads": native_2["rays_per_s"] / native_1["rays_per_s"]}
    cxx_native_1 = row(names["native"], "camera", 1)
    for key in ("adapter-callback", "adapter-stream", "adapter-batch"):
        for threads in (1, 2):
            a, n = row(names[key], "camera", threads), row(names["native"], "camera", threads)
            if a and n:
                ratios[f"{key}_{threads}_over_native"] = a["rays_per_s"] / n["rays_per_s"]
    tri = row(names["triangles"], "camera", 1)
    if tri and cxx_native_1:
        ratios["embree3_triangles_over_native_1_thread"] = tri["rays_per_s"] / cxx_native_1["rays_per_s"]
    py_tri = row("Embree on the original triangles (Python oracle)", "camera", 1)
    ratios["embree_oracle_over_native_1_thread"] = py_tri["rays_per_s"] / native_1["rays_per_s"]
    ratios["native_over_onnxruntime"] = native_1["rays_per_s"] / rows[0]["rays_per_s"]
    for threads in (1, 2):
        a, b = row(names["native"], "camera", threads), row(names["native, baseline"], "camera", threads)
        if a and b:
            ratios[f"cxx_native_{threads}_over_baseline_build"] = a["rays_per_s"] / b["rays_per_s"]
        a, b = row(names["native"], "bounce", threads), row(names["native, baseline"], "bounce", threads)
        if a and b:
            ratios[f"cxx_native_bounce_{threads}_over_baseline_build"] = a["rays_per_s"] / b["rays_per_s"]
    if args.baseline_lib:
        for threads in (1, 2):
            b = row(f"native C++, baseline {args.baseline_lib}", "camera", threads)
            ratios[f"native_{threads}_over_baseline"] = (
                row("native C++", "camera", threads)["rays_per_s"] / b["rays_per_s"]
            )

    mlp_kernel = None
    if profile is not None and cxx_native_1:
        share = profile["phases"].get("MLP (dense layers)", 0.0)
        if share > 0:
            peak, how = cpu_peak_gflops(1, lanes)
            gflops = flops_per_segment * segments / (cxx_native_1["seconds"] * share) / 1e9
            mlp_kernel = {"share_of_query": share, "gflops": gflops, "fma_peak_gflops": peak, "peak_formula": how}

    print(
        f"{len(o32)} camera rays, {segments} leaf segments ({segments / len(o32):.2f} per ray); {len(bo)} bounce rays "
        f"(tnear {tnear:.4g}), {bounce_segments} segments ({bounce_segments / max(len(bo), 1):.2f} per ray); "
        f"{scene.triangle_count:,} triangles in the original; kernels {kernels or '?'}; "
        f"{flops_per_segment} MLP flops per segment"
    )
    print("path | rays | threads | rays/s | MLP GFLOP/s over the query (of FMA peak)")
    print("--- | --- | --- | --- | ---")
    for r in rows:
        extra = (
            f"{r['mlp_gflops']:.1f} ({r['mlp_gflops'] / r['fma_peak_gflops']:.1%} of {r['fma_peak_gflops']:.0f})"
            if "mlp_gflops" in r
            else ""
        )
        print(f"{r['path']} | {r['rays']} | {r['threads']} | {r['rays_per_s']:,.0f} | {extra}")
    for k, v in ratios.items():
        print(f"{k}: {v:.2f}")
    if mlp_kernel:
        print(
            f"MLP kernels alone (profile share {mlp_kernel['share_of_query']:.1%} of the 1-thread query): "
            f"{mlp_kernel['gflops']:.1f} GFLOP/s = {mlp_kernel['gflops'] / mlp_kernel['fma_peak_gflops']:.1%} of "
            f"{mlp_kernel['fma_peak_gflops']:.0f} ({mlp_kernel['peak_formula']})"
        )
    if profile:
        print(f"profile ({profile['source']}):")
        for k, v in profile["phases"].items():
            print(f"  {k}: {v:.1%}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    result = {
        "bundle": str(args.bundle),
        "asset": str(args.asset),
        "rays": len(o32),
        "segments": segments,
        "bounce_rays": len(bo),
        "bounce_segments": bounce_segments,
        "bounce_tnear": tnear,
        "kernels": kernels,
        "load_average": os.getloadavg(),
        "mlp_flops_per_segment": flops_per_segment,
        "hit_agreement_vs_reference": agreement,
        "rows": rows,
        "ratios": ratios,
        "mlp_kernel": mlp_kernel,
    }
    if profile:
        report_text = profile.pop("report", "")
        result["profile"] = profile
        prof_path = args.out.with_suffix(".profile.txt")
        lines = [f"# {args.bundle}: native C++, 1 thread, camera rays; {profile['source']}", "", "phase | share"]
        lines += [f"{k} | {v:.1%}" for k, v in profile["phases"].items()]
        lines += ["", "top symbols (self):"] + [f"{t['share']:6.1%}  {t['symbol']}" for t in profile["top"]]
        lines += ["", "# full report", report_text]
        prof_path.write_text("\n".join(lines) + "\n")
        print(f"profile summary: {prof_path}")
    args.out.write_text(json.dumps(result, indent=2))
    worst = min(agreement.values())
    if worst < MIN_AGREEMENT:
        print(f"native vs reference hit agreement {agreement} < {MIN_AGREEMENT:.1%}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
