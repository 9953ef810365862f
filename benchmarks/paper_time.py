"""`contirobot paper` at several revisions: fresh build and warm cache (issue #12, target 4).

    python benchmarks/paper_time.py REV [REV ...] [--rounds N] [--out DIR]

Each ``REV`` (anything ``git rev-parse`` reads; the first is the baseline the others are
divided by) is unpacked by ``git archive`` into a temporary folder, byte-compiled, and run
from there as ``python -c "...; sys.exit(main())" paper --out OUT --quiet`` with
``PYTHONPATH`` set to that folder (checked: the package is imported from it, not from the
installed checkout) and a compile cache of its own, ``CONTIROBOT_CACHE`` (which
``codegen.cache_dir`` reads first at every revision since the cache folder had a name).
Before timing, ``paper --help`` of each revision must list ``--out`` and ``--quiet``.

Per round, the revisions in the order given (A, B, A, B, ...), each:

* ``fresh``: its cache removed, ``paper`` timed from process start to exit: generating
  and compiling every library, the four runs, the report and its figures;
* ``warm``: ``paper`` again with the cache just filled (checked: it adds no build).

Prints the machine's load average at start and end, then markdown tables: per-round
times, the medians per revision with their ratio to the first revision, and the four
simulations' own wall times, which ``paper`` writes in ``metrics.md`` (and, unrounded, in
each run's ``<exp>_<controller>.npz`` meta, read here): ``wall_time_s``, the compiled
loop alone, no build; medians over the warm runs.  A machine shared with other jobs makes
single times noisy: the alternation within each round is what makes the ratios fair.

``--out DIR`` keeps every run's output folder and ``paper_time.json`` (all numbers) in
DIR; without it everything goes to a temporary folder, removed at the end.  A revision
that fails (unknown, missing options, a ``paper`` exiting nonzero) stops the script with
exit status 1 and one line on stderr saying which and why.
"""
from __future__ import annotations

import argparse
import io
import json
import os
import re
import shutil
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
#: The command each revision runs; ``sys.exit`` so that a failed run exits nonzero (the
#: entry point returns its status rather than exiting).
PAPER = "import sys; from contirobot_casadi.cli import main; sys.exit(main())"


class Failed(RuntimeError):
    """A revision that cannot be measured; its message is the one line the script prints."""


@dataclass
class Revision:
    """One revision under test: its unpacked tree, its own cache and its measurements.

    ``fresh``, ``warm`` : process wall times [s], one per round.
    ``sims`` : per round of the warm run, ``{"A_compliance": meta, ...}`` where meta holds
    ``method``, ``dt`` [s], ``steps`` and ``wall_time_s`` [s] of that simulation.
    ``builds`` : build folders in the cache after each fresh run.
    """

    rev: str
    sha: str
    tree: Path
    cache: Path
    fresh: list[float] = field(default_factory=list)
    warm: list[float] = field(default_factory=list)
    sims: list[dict] = field(default_factory=list)
    builds: list[int] = field(default_factory=list)

    @property
    def label(self) -> str:
        return self.sha[:7]

    def env(self) -> dict[str, str]:
        env = dict(os.environ, PYTHONPATH=str(self.tree), CONTIROBOT_CACHE=str(self.cache))
        env.pop("XDG_CACHE_HOME", None)  # (CONTIROBOT_CACHE comes first anyway)
        return env


def _git(*args: str) -> bytes:
    return subprocess.run(["git", "-C", str(ROOT), *args], capture_output=True,
                          check=True).stdout


def unpack(rev: str, index: int, work: Path) -> Revision:
    """``git archive rev`` unpacked and byte-compiled under ``work``; its cache folder named."""
    try:
        sha = _git("rev-parse", "--verify", f"{rev}^{{commit}}").decode().strip()
        tar = _git("archive", "--format=tar", sha)
    except subprocess.CalledProcessError as exc:
        raise Failed(f"{rev}: not a revision of this repository "
                     f"({exc.stderr.decode().strip().splitlines()[-1]})") from None
    tree = work / f"tree-{index}-{sha[:7]}"
    with tarfile.open(fileobj=io.BytesIO(tar)) as tf:
        tf.extractall(tree, filter="data")
    # Byte-compiled now, so that no timed run pays for it (the first would, the others not).
    subprocess.run([sys.executable, "-m", "compileall", "-q", str(tree / "contirobot_casadi")],
                   check=True, capture_output=True)
    return Revision(rev, sha, tree, work / f"cache-{index}-{sha[:7]}")


def check(r: Revision) -> None:
    """The package imports from ``r.tree`` and its ``paper`` takes ``--out`` and ``--quiet``."""
    probe = subprocess.run([sys.executable, "-c",
                            "import contirobot_casadi as c; print(c.__file__)"],
                           env=r.env(), cwd=r.tree, capture_output=True, text=True)
    where = Path(probe.stdout.strip() or ".").resolve()
    if probe.returncode or r.tree.resolve() not in where.parents:
        raise Failed(f"{r.rev}: the package imports from {probe.stdout.strip() or '?'}, "
                     f"not from its unpacked tree")
    helptext = subprocess.run([sys.executable, "-c", PAPER, "paper", "--help"], env=r.env(),
                              cwd=r.tree, capture_output=True, text=True).stdout
    missing = [o for o in ("--out", "--quiet") if o not in helptext]
    if missing:
        raise Failed(f"{r.rev}: its `paper` has no {' or '.join(missing)} option")


def cache_builds(cache: Path) -> int:
    """Build folders (``<name>-<16 hex>``) in a cache folder (0 if it does not exist)."""
    build = re.compile(r".+-[0-9a-f]{16}")
    return sum(1 for p in cache.iterdir() if p.is_dir() and build.fullmatch(p.name)) \
        if cache.is_dir() else 0


def simulation_meta(out: Path) -> dict[str, dict]:
    """``{"A_compliance": {...}, ...}``: the meta of each ``<exp>_<controller>.npz`` in ``out``."""
    keys = ("method", "dt", "steps", "wall_time_s")
    metas = {}
    for f in sorted(out.glob("*.npz")):
        with np.load(f, allow_pickle=False) as d:
            meta = json.loads(str(d["meta"]))
        metas[f.stem] = {k: meta.get(k) for k in keys}
    return metas


def run_paper(r: Revision, out: Path, what: str) -> float:
    """One ``paper`` run of ``r`` into ``out``; process wall time [s]."""
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", PAPER, "paper", "--out", str(out), "--quiet"],
                          env=r.env(), cwd=r.tree, capture_output=True, text=True)
    seconds = time.perf_counter() - t0
    if proc.returncode:
        last = (proc.stderr.strip() or proc.stdout.strip() or "no output").splitlines()[-1]
        raise Failed(f"{r.rev} ({r.label}): `paper` ({what}) exited {proc.returncode}: {last}")
    return seconds


def measure_round(r: Revision, k: int, work: Path) -> None:
    """Round ``k`` of ``r``: a fresh build from an empty cache, then a warm run."""
    shutil.rmtree(r.cache, ignore_errors=True)
    r.fresh.append(run_paper(r, work / f"out-{r.label}-r{k}-fresh", "fresh build"))
    r.builds.append(cache_builds(r.cache))
    out = work / f"out-{r.label}-r{k}-warm"
    r.warm.append(run_paper(r, out, "warm cache"))
    if cache_builds(r.cache) != r.builds[-1]:
        raise Failed(f"{r.rev} ({r.label}): the warm run built "
                     f"{cache_builds(r.cache) - r.builds[-1]} libraries: the cache was not warm")
    r.sims.append(simulation_meta(out))
    print(f"round {k} {r.label}: fresh {r.fresh[-1]:.1f} s ({r.builds[-1]} builds), "
          f"warm {r.warm[-1]:.1f} s, four simulations "
          f"{sum(m['wall_time_s'] for m in r.sims[-1].values()):.2f} s", flush=True)


def _sim_total(sims: dict) -> float:
    return sum(m["wall_time_s"] for m in sims.values())


def report(revs: list[Revision]) -> str:
    """Markdown tables of the measurements of ``revs`` (each with at least one round)."""
    base = revs[0]
    lines = ["| round | revision | fresh build [s] | warm cache [s] | four simulations [s] |",
             "|---|---|---|---|---|"]
    for k in range(len(base.fresh)):
        for r in revs:
            lines.append(f"| {k + 1} | {r.label} | {r.fresh[k]:.1f} | {r.warm[k]:.1f} | "
                         f"{_sim_total(r.sims[k]):.2f} |")

    def med(r: Revision) -> tuple[float, float, float]:
        return (statistics.median(r.fresh), statistics.median(r.warm),
                statistics.median(_sim_total(s) for s in r.sims))

    b = med(base)
    lines += ["", f"| revision | builds | fresh build [s] | warm cache [s] | four simulations [s] "
              f"| fresh / {base.label} | warm / {base.label} | simulations / {base.label} |",
              "|---|---|---|---|---|---|---|---|"]
    for r in revs:
        m = med(r)
        lines.append(f"| {r.label} | {max(r.builds)} | {m[0]:.1f} | {m[1]:.1f} | {m[2]:.2f} | "
                     + " | ".join(f"{x / y:.2f}" for x, y in zip(m, b)) + " |")
    runs = sorted(set().union(*(s.keys() for r in revs for s in r.sims)))
    lines += ["", "| simulation | " + " | ".join(f"{r.label} [s]" for r in revs) + " |",
              "|---|" + "---|" * len(revs)]
    for run in runs:
        cells = []
        for r in revs:
            got = [s[run] for s in r.sims if run in s]
            if not got:
                cells.append("–")
                continue
            m = got[-1]
            cells.append(f"{statistics.median(g['wall_time_s'] for g in got):.3f} "
                         f"({m['method']}, dt = {m['dt']:g} s, {m['steps']} steps)")
        lines.append(f"| {run} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def save(path: Path, argv: list[str], revs: list[Revision]) -> None:
    """Every number so far as JSON (rewritten after each round: a stopped run keeps them)."""
    path.write_text(json.dumps(
        {"command": "python benchmarks/paper_time.py " + " ".join(argv),
         "revisions": [{k: getattr(r, k) for k in ("rev", "sha", "fresh", "warm", "builds", "sims")}
                       for r in revs]}, indent=2))


def _load() -> str:
    return " ".join(f"{x:.2f}" for x in os.getloadavg())


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("revs", nargs="+", metavar="REV")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--out", type=Path, help="keep the runs and paper_time.json here")
    argv = sys.argv[1:] if argv is None else argv
    args = ap.parse_args(argv)
    if args.rounds < 1:
        ap.error("--rounds must be at least 1")
    with tempfile.TemporaryDirectory(prefix="paper-time-") as tmp:
        work = Path(tmp) if args.out is None else args.out.resolve()
        work.mkdir(parents=True, exist_ok=True)
        print(f"load average at start (1, 5, 15 min): {_load()}", flush=True)
        revs: list[Revision] = []
        try:
            for i, rev in enumerate(args.revs):
                revs.append(unpack(rev, i, work))
                check(revs[-1])
            print("revisions: " + ", ".join(f"{r.rev} = {r.sha}" for r in revs), flush=True)
            for k in range(1, args.rounds + 1):
                for r in revs:
                    measure_round(r, k, work)
                if args.out is not None:
                    save(work / "paper_time.json", argv, revs)
        except Failed as exc:
            print(f"paper_time: {exc}", file=sys.stderr)
            return 1
        finally:
            if args.out is not None:
                save(work / "paper_time.json", argv, revs)
        print(f"load average at end (1, 5, 15 min): {_load()}\n", flush=True)
        print(report(revs))
    return 0


if __name__ == "__main__":
    sys.exit(main())
