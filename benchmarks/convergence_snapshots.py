"""Budget curves from one long run per cell, read at snapshots (issue 12, item 3).

    OMP_NUM_THREADS=1 python benchmarks/convergence_snapshots.py CONFIG.toml RESULTS.jsonl [--algos A,B] [--only KEY=V1,V2]

A budget sweep (``ablation`` on ``steps``) trains one run per budget. For a learner whose
training has no schedule that depends on the total number of updates, the policy after k
updates of a run trained for K > k updates *is* the final policy of the run trained for k
updates (same data draw, same seed, the same minibatches and noise, drawn in the same order).
This script uses that: for every cell of CONFIG whose runs differ only in ``steps`` (across
experiments too), it trains the repeats once, batched (``Learner.fit_many``), for the largest
budget, reads every run's policy after each smaller budget's number of updates, and writes
for each budget the row the ordinary sweep would write (the same run id, data, seeds and
evaluation; ``ckil bench`` on the same config then finds those runs done), plus
``"snapshot": {"trained_steps": K, "read_after": k}``. ``train_wall_s`` is the time the long
run took to reach k updates (per run). Resumable: a cell whose rows are all present is
skipped; a cell with some rows missing is trained again and only the missing rows are written.

``--only`` selects a slice of the sweep as ``ckil bench --only`` does (KEY: experiment, env,
tau, label, algorithm). The results file is locked while the script runs, so two slices run
side by side write to two files; their rows keep their run ids, and appending one file's run
rows to the other merges them.

``tests/bench/test_convergence_snapshots.py`` checks the premise for every learner the
script accepts: the snapshot at k equals the policy of a fit with ``steps = k``.
"""

from __future__ import annotations

import argparse
import copy
import logging
import sys
import time
from collections.abc import Sequence
from typing import Any

from ckil.algorithms.base import FitResult, Learner, TrainingLog, build_config, config_to_dict
from ckil.bench.config import (
    RunSpec,
    expand_runs,
    load_config,
    parse_selection,
    select_runs,
    stable_hash,
)

#: learners with one training stage of ``steps`` updates and no schedule over the total
SNAPSHOT_ALGOS = ("bc", "rcal", "avril", "iq_learn", "valuedice", "edm")


def fit_snapshots(
    learner: Learner[Any, Any],
    datasets: Sequence[Any],
    seeds: Sequence[int],
    budgets: Sequence[int],
) -> dict[int, list[FitResult]]:
    """Train ``fit_many(datasets, seeds)`` for ``max(budgets)`` updates; return, for every
    budget k, each run's policy after k updates as the :class:`FitResult` a fit with
    ``steps = k`` returns (its log holds the loss terms of update k only)."""
    if learner.name not in SNAPSHOT_ALGOS:
        raise ValueError(f"{learner.name}: snapshots are only proven for {SNAPSHOT_ALGOS}")
    cls = type(learner)
    wanted = sorted({int(k) for k in budgets})
    top = wanted[-1]
    cfg = build_config(cls.Config, learner.config, {"seed": int(seeds[0]), "steps": top}, cls.name)
    snaps: dict[int, list[FitResult | None]] = {k: [None] * len(seeds) for k in wanted}
    # fit_many batches only the runs that agree on group_key; train each group here, so
    # that every snapshot knows which runs its batched terms and policies belong to.
    groups: dict[Any, list[int]] = {}
    for r, d in enumerate(datasets):
        groups.setdefault(learner.group_key(d, cfg) if learner.batchable else r, []).append(r)
    for members in groups.values():
        _train_group(cls, cfg, [datasets[r] for r in members], members, seeds, snaps, top)
    out: dict[int, list[FitResult]] = {}
    for k, fits in snaps.items():
        if any(f is None for f in fits):  # pragma: no cover - every run reaches every budget
            raise RuntimeError(f"{cls.name}: no snapshot after {k} updates for some run")
        out[k] = [f for f in fits if f is not None]
    return out


def _train_group(
    cls: Any,
    cfg: Any,
    datasets: list[Any],
    members: list[int],
    seeds: Sequence[int],
    snaps: dict[int, list[FitResult | None]],
    top: int,
) -> None:
    """One batched group of :func:`fit_snapshots` (runs ``members``): fill ``snaps[k][r]``."""
    t0 = time.perf_counter()
    group_seeds = [int(seeds[r]) for r in members]

    class _Snapshotting(cls):  # type: ignore[valid-type, misc]
        def update(self, state: Any, batch: Any, step: int) -> Any:
            terms = super().update(state, batch, step)
            k = step + 1
            if k in snaps:
                n = len(members)
                wall = (time.perf_counter() - t0) / n
                vals = {name: v.detach().double().reshape(n).tolist() for name, v in terms.items()}
                policies = self.policies(state, cfg)
                for i, (r, policy, seed) in enumerate(
                    zip(members, policies, group_seeds, strict=True)
                ):
                    policy.algo = cls.name
                    policy.config = config_to_dict(
                        build_config(cls.Config, cfg, {"seed": seed, "steps": k}, cls.name)
                    )
                    log = TrainingLog()
                    log.append(k - 1, {name: vals[name][i] for name in vals})
                    log.info["snapshot_of_steps"] = top
                    snaps[k][r] = FitResult(copy.deepcopy(policy), log, wall)
            return terms

    _Snapshotting(cfg).fit_many(datasets, group_seeds)


def _cell_key(spec: RunSpec) -> str:
    d = spec.to_dict()
    for k in ("run_id", "experiment", "label", "ablation", "repeat", "data_seed", "train_seed"):
        d.pop(k, None)
    d["overrides"] = {k: v for k, v in d["overrides"].items() if k != "steps"}
    return stable_hash(d)


def main(argv: Sequence[str] | None = None) -> int:
    from ckil.bench import runner
    from ckil.bench.pools import get_pool
    from ckil.bench.store import ResultsStore

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("config")
    ap.add_argument("results")
    ap.add_argument("--algos", default="", help="only these algorithms (comma-separated)")
    ap.add_argument(
        "--only",
        action="append",
        default=[],
        metavar="KEY=V1,V2",
        help="only this slice of the sweep (repeatable; as ckil bench --only)",
    )
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    log = logging.getLogger("convergence_snapshots")
    cfg = load_config(args.config)
    only = {a for a in args.algos.split(",") if a}
    try:
        runs = select_runs(expand_runs(cfg), parse_selection(args.only))
    except ValueError as err:
        raise SystemExit(f"convergence_snapshots: error: {err}") from None
    specs = [s for s in runs if s.algo in SNAPSHOT_ALGOS and (not only or s.algo in only)]
    if any(s.ablation is None or s.ablation["param"] != "steps" for s in specs):
        raise SystemExit("every run of the config must be an ablation on 'steps'")
    cells: dict[str, list[RunSpec]] = {}
    for s in specs:
        cells.setdefault(_cell_key(s), []).append(s)
    store = ResultsStore(args.results).open(log=log.warning)
    try:
        pools: dict[str, Any] = {}
        for ref in runner._reference_specs(specs):
            key = stable_hash([ref["env_id"], ref["pool"]])
            p = ref["pool"]
            if key not in pools:
                pools[key] = get_pool(
                    ref["env_id"], p["expert"], p["size"], p["seed"], p["epsilon"]
                )
            if not store.finished(ref["run_id"]):
                store.append(runner.reference_row(ref, pools[key]))
        todo = [c for c in cells.values() if not all(store.finished(s.run_id) for s in c)]
        log.info(f"{len(cells)} cells ({len(specs)} runs), {len(todo)} to train")
        for n, cell in enumerate(todo, 1):
            t_cell = time.perf_counter()
            pool = pools[stable_hash([cell[0].env_id, cell[0].pool])]
            by_repeat: dict[int, list[RunSpec]] = {}
            for s in cell:
                by_repeat.setdefault(s.repeat, []).append(s)
            repeats = sorted(by_repeat)
            first = {r: by_repeat[r][0] for r in repeats}
            rows0 = {r: runner._run_row(first[r]) for r in repeats}
            prepared = {r: runner._prepare(first[r], rows0[r], pool, None) for r in repeats}
            budgets = sorted({int(s.ablation["value"]) for s in cell})  # type: ignore[index]
            snaps = fit_snapshots(
                prepared[repeats[0]].learner,
                [prepared[r].trans for r in repeats],
                [int(prepared[r].learner.config.seed) for r in repeats],
                budgets,
            )
            for s in sorted(cell, key=lambda s: (int(s.ablation["value"]), s.repeat)):  # type: ignore[index]
                if store.finished(s.run_id):
                    continue
                k = int(s.ablation["value"])  # type: ignore[index]
                row = runner._run_row(s)
                prep = runner._prepare(s, row, pool, None)
                fit = snaps[k][repeats.index(s.repeat)]
                runner._evaluate_and_save(s, row, prep, fit, False)
                row["status"] = "ok"
                row["batched_runs"] = len(repeats)
                row["snapshot"] = {"trained_steps": budgets[-1], "read_after": k}
                row["run_wall_s"] = None
                row["finished_at"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
                row["policy_path"] = None
                store.append(row)
            log.info(
                f"[{n}/{len(todo)}] {cell[0].algo} {cell[0].env_id} tau={cell[0].tau}: "
                f"budgets {budgets}, {len(repeats)} repeats, {time.perf_counter() - t_cell:.0f} s"
            )
    finally:
        store.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
