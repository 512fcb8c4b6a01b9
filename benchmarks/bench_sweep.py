"""Wall time of the full paper sweep on this machine (issue: under 30 minutes on 2 cores).

Every available env, every available method, the paper's full grids, 5 seeds and
1000-episode evaluations of each task's best grid point (the ``full`` profile of
``sltd reproduce``), all in one sweep (one worker pool, longest tasks first), into a
fresh JSON-lines file. The printed ratio is the sweep's wall time against the 30-minute
target.

``--sensitivity`` times the declared sensitivity study instead (``sltd reproduce
--sensitivity``: the main rows at each setting of the declared grid, one seed), which the
issue asks to time separately; it has no target of its own.

Run:
    python benchmarks/bench_sweep.py --backend process --workers 2
    python benchmarks/bench_sweep.py --env synthetic --seeds 1   # a quick look
    python benchmarks/bench_sweep.py --sensitivity
    python benchmarks/bench_sweep.py --results out/results.jsonl   # keep them: then
    sltd reproduce --env all --full --no-figures --out out             # prints the tables
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from agents.experiments.backends import run_sweep
from agents.experiments.registry import DEFAULT_METHODS, available_envs
from agents.experiments.reproduce import PROFILES, STUDY, sensitivity, sensitivity_settings
from agents.experiments.tasks import make_tasks

TARGET_S = 30 * 60


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", nargs="+", default=None, help="default: every available env")
    parser.add_argument("--seeds", type=int, default=PROFILES["full"])
    parser.add_argument("--backend", choices=["local", "process", "ray"], default="process")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--sensitivity", action="store_true", help="time the declared sensitivity study instead")
    parser.add_argument("--results", help="keep the results here (a fresh file: an existing one is refused)")
    args = parser.parse_args()
    envs = args.env or available_envs()
    if args.sensitivity:
        time_sensitivity(envs, args.backend, args.workers)
        return
    methods = list(DEFAULT_METHODS)
    print(f"envs {envs}; methods {methods}; {args.seeds} seeds; backend {args.backend} x {args.workers}")
    tasks = make_tasks(envs, range(args.seeds), methods, STUDY)
    if args.results and Path(args.results).exists():
        raise SystemExit(f"bench_sweep: {args.results} exists; a timing needs a fresh results file")
    with tempfile.TemporaryDirectory() as tmp:
        # One sweep for everything, as `sltd reproduce --env all --full` runs it: one pool,
        # longest tasks first.
        path = Path(args.results) if args.results else Path(tmp) / "all.jsonl"
        path.parent.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        rows = run_sweep(tasks, path, backend=args.backend, workers=args.workers, progress=False)
        total = time.perf_counter() - t0
    for env in envs:
        n_tasks = sum(t.env == env for t in tasks)
        print(f"  {env:<10} {n_tasks:4d} tasks  {sum(r['env'] == env for r in rows):6d} rows")
    print(f"total wall time {total:.1f} s = {total / 60:.1f} min; {total / TARGET_S:.2f} of the 30-minute target")


def time_sensitivity(envs: list[str], backend: str, workers: int) -> None:
    """Wall time of the declared sensitivity study, per env and in all."""
    print(f"sensitivity study: envs {envs}; backend {backend} x {workers}")
    total = 0.0
    with tempfile.TemporaryDirectory() as tmp:
        for env in envs:
            t0 = time.perf_counter()
            sensitivity([env], out=tmp, config=STUDY, backend=backend, workers=workers, progress=False)
            took = time.perf_counter() - t0
            total += took
            print(f"  {env:<12} {len(sensitivity_settings(env))} settings  {took:7.1f} s")
    print(f"total wall time {total:.1f} s = {total / 60:.1f} min")


if __name__ == "__main__":
    main()
