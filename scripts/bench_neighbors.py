#!/usr/bin/env python
"""Neighbour-search benchmark: every backend side by side on jittered 3D lattices.

Each (backend, size) runs in a fresh subprocess so that its peak memory is its own; times are
medians over repeats after one warm-up. Prints a markdown table (time, pairs, time and peak
memory per particle, ratio to the cell list) and the fitted scaling exponent t ~ N^k.

    python scripts/bench_neighbors.py                      # 10k, 100k, 1M
    python scripts/bench_neighbors.py --sizes 2000 --repeats 1 --json out.json   # quick
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import resource
import statistics
import subprocess
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

# SPlisHSPlasH CompactNSearch on this 2-core machine (../shared/anchors/splishsplash/README.md,
# corner dam 27k fluid + 33,752 boundary and 125k + 93,752 boundary, dt 1 ms): ms per search.
ANCHOR = {"particles": 218_752, "ms": 148.6, "source": "SPlisHSPlasH 2.19 CompactNSearch, 2 threads"}


def lattice(n_target: int, dtype, device, seed=0):
    import torch

    k = max(2, round(n_target ** (1 / 3)))
    spacing = 0.01
    ax = torch.arange(k, dtype=torch.float64) * spacing
    pts = torch.stack(torch.meshgrid(ax, ax, ax, indexing="ij"), -1).reshape(-1, 3)
    g = torch.Generator().manual_seed(seed)
    pts += (torch.rand(pts.shape, generator=g, dtype=torch.float64) - 0.5) * 0.2 * spacing
    return pts.to(dtype=dtype, device=device), 2 * spacing


def worker(args):
    import torch

    import torchsph

    torch.set_num_threads(args.threads) if args.threads else None
    dtype = getattr(torch, args.dtype)
    pos, radius = lattice(args.size, dtype, args.device)
    sync = torch.cuda.synchronize if pos.is_cuda else (lambda: None)
    base_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    if pos.is_cuda:
        torch.cuda.reset_peak_memory_stats()
    times = []
    for rep in range(args.repeats + 1):  # first run is the warm-up
        sync()
        t = time.perf_counter()
        nb = torchsph.find_neighbors(pos, radius, backend=args.backend)
        sync()
        if rep:
            times.append(time.perf_counter() - t)
        pairs = len(nb)
        del nb
    if pos.is_cuda:
        peak = torch.cuda.max_memory_allocated()
    else:
        peak = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - base_rss) * 1024
    print(json.dumps(dict(n=pos.shape[0], pairs=pairs, times=times, peak_bytes=peak)))


def run_one(backend, size, args):
    cmd = [
        sys.executable, __file__, "--worker", "--backend", backend, "--sizes", str(size),
        "--repeats", str(args.repeats), "--device", args.device, "--dtype", args.dtype,
        "--threads", str(args.threads),
    ]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=args.timeout)
    if out.returncode != 0:
        return dict(error=out.stderr.strip().splitlines()[-1] if out.stderr.strip() else "failed")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="10000,100000,1000000", help="comma-separated particle counts")
    ap.add_argument("--backends", default="cell_list_compiled,cell_list,torch_cluster,brute_force")
    ap.add_argument("--brute-max", type=int, default=20000, help="largest size for the O(N^2) backend")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--dtype", default="float32", choices=["float32", "float64"])
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    ap.add_argument("--timeout", type=float, default=900.0, help="seconds per (backend, size)")
    ap.add_argument("--json", help="also write the raw results here")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--backend", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        args.size = int(args.sizes)
        return worker(args)

    import torchsph

    sizes = [int(s) for s in args.sizes.split(",")]
    backends = args.backends.split(",")
    if "torch_cluster" in backends and not torchsph.torch_cluster_available():
        print("torch-cluster is not installed: skipping that backend", file=sys.stderr)
        backends.remove("torch_cluster")
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    results = []
    for size in sizes:
        for backend in backends:
            if backend == "brute_force" and size > args.brute_max:
                continue
            r = run_one(backend, size, args)
            r.update(backend=backend, size=size)
            if "times" in r:
                r["median_s"] = statistics.median(r["times"])
            results.append(r)
            print(f"  {backend:>13} N={size:>8}: " + (f"{r['median_s']:.4f} s" if "median_s" in r else r["error"]),
                  file=sys.stderr, flush=True)

    print(f"\nNeighbour search, jittered 3D lattice (radius = 2 spacings), {args.dtype} on {args.device}, "
          f"{args.repeats} repeats (median); load average at start {load:.2f}; {platform.processor() or platform.machine()}\n")
    anchor_us = 1e3 * ANCHOR["ms"] / ANCHOR["particles"]
    print("| N | backend | pairs | median s | us / particle | peak MiB | bytes / particle | time vs cell_list | "
          "per particle vs SPlisHSPlasH |")
    print("|---|---|---|---|---|---|---|---|---|")
    ref = {r["size"]: r["median_s"] for r in results if r["backend"] == "cell_list" and "median_s" in r}
    for r in results:
        if "median_s" not in r:
            print(f"| {r['size']} | {r['backend']} | failed: {r['error']} | | | | | | |")
            continue
        n = r["n"]
        ratio = r["median_s"] / ref[r["size"]] if r["size"] in ref else float("nan")
        print(f"| {n} | {r['backend']} | {r['pairs']} | {r['median_s']:.4f} | {1e6 * r['median_s'] / n:.2f} | "
              f"{r['peak_bytes'] / 2**20:.0f} | {r['peak_bytes'] / n:.0f} | {ratio:.2f} | "
              f"{1e6 * r['median_s'] / n / anchor_us:.2f} |")
    print(f"\nReference: {ANCHOR['source']}: {ANCHOR['ms']} ms for {ANCHOR['particles']} particles = "
          f"{1e3 * ANCHOR['ms'] / ANCHOR['particles']:.2f} us / particle (from the anchor runs, not measured here).")
    print("\nScaling exponent k in t ~ N^k (least squares over the sizes measured):")
    for backend in backends:
        pts = [(math.log(r["n"]), math.log(r["median_s"])) for r in results if r["backend"] == backend and "median_s" in r]
        if len(pts) >= 2:
            mx = sum(p[0] for p in pts) / len(pts)
            my = sum(p[1] for p in pts) / len(pts)
            k = sum((x - mx) * (y - my) for x, y in pts) / sum((x - mx) ** 2 for x, _ in pts)
            print(f"  {backend}: k = {k:.2f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(dict(results=results, load=load, dtype=args.dtype, device=args.device), f, indent=1)


if __name__ == "__main__":
    main()
