"""6. Sweeps on Dask: the same 32-point sweep on one and on two local workers, and the
engine's cost per point against a plain loop of ``run_experiment`` calls.

Every configuration is warmed up first (worker processes started, the loop compiled
or loaded once per process), so the figures are the steady state of a long sweep;
the start-up is recorded separately.  The speed-up is asserted (>= 1.7x) only on a
machine that is otherwise idle (1-min load average < 0.5 at the start): on a shared
machine the second worker competes with other work and the figure says nothing.
"""
import os
import time

import pytest

from contirobot_casadi.experiments import run_experiment
from contirobot_casadi.sweep import Range, grid_points, run_sweep

pytest.importorskip("distributed")

GRID = {"k_ai": Range(0.2, 4.0, 8), "k_ap": [0.5, 0.7, 0.9, 1.1]}
FIXED = {"duration": 5.0}
N_POINTS = 32


def _sweep(client):
    t0 = time.perf_counter()
    table = run_sweep("B", "admittance", GRID, fixed=FIXED, client=client, progress=False,
                      timeout=600)
    assert len(table) == N_POINTS and table.count("ok") == N_POINTS
    return time.perf_counter() - t0, sum(r["wall_s"] for r in table)


def _cluster_time(n_workers):
    from distributed import Client, LocalCluster

    t0 = time.perf_counter()
    with LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True,
                      dashboard_address=":0", silence_logs=40, memory_limit=0,
                      timeout=60) as cluster, Client(cluster, timeout=60) as client:
        # warm-up: every worker builds the model and loads the compiled loop once
        client.run(lambda: run_experiment("B", "admittance", duration=0.1))
        start = time.perf_counter() - t0
        return _sweep(client), start


def test_sweep_scaling_and_engine_overhead(benchmark):
    idle = os.getloadavg()[0] < 0.5
    points = grid_points(GRID)
    assert len(points) == N_POINTS
    run_experiment("B", "admittance", duration=0.1)  # compile / load once in this process
    t0 = time.perf_counter()
    for p in points:
        run_experiment("B", "admittance", **FIXED, **p)
    plain = time.perf_counter() - t0
    (one, in_worker), start1 = _cluster_time(1)
    (two, _), start2 = benchmark.pedantic(_cluster_time, args=(2,), rounds=1, iterations=1)
    speedup = one / two
    overhead = (one - plain) / N_POINTS
    # what the points took inside the worker: the rest of `one` is the engine itself
    engine = (one - in_worker) / N_POINTS
    benchmark.group = "sweep"
    benchmark.extra_info.update(
        points=N_POINTS, plain_loop_s=plain, one_worker_s=one, two_workers_s=two,
        speedup=speedup, engine_overhead_per_point_s=overhead,
        overhead_pct=100 * (one - plain) / plain, in_worker_s=in_worker,
        engine_only_per_point_s=engine, cluster_start_1_s=start1,
        cluster_start_2_s=start2, idle_machine=idle, load_avg=os.getloadavg()[0])
    print(f"\n32 points of B (5 s each): plain loop {plain:.2f} s, 1 worker {one:.2f} s, "
          f"2 workers {two:.2f} s: speed-up {speedup:.2f}x; engine overhead "
          f"{1e3 * overhead:.1f} ms per point ({100 * (one - plain) / plain:.1f} %), of which "
          f"{1e3 * engine:.1f} ms outside the point's own run; "
          f"cluster start-up and warm-up {start1:.1f} s / {start2:.1f} s; load "
          f"{os.getloadavg()[0]:.2f}")
    if idle:
        assert speedup >= 1.7, f"2 workers only {speedup:.2f}x faster than 1"
