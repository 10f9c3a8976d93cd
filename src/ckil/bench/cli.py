"""``ckil bench`` and ``ckil report``."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from ckil.console import subcommand
from ckil.errors import CkilError
from ckil.fileio import check_output


def cmd_bench(args: argparse.Namespace) -> int:
    from ckil.bench.config import load_config, load_profile, parse_selection
    from ckil.bench.runner import plan_sweep, run_sweep

    if args.profile and args.config:
        raise CkilError("give either --profile or --config, not both")
    only = parse_selection(args.only or ())
    cfg = load_config(args.config) if args.config else load_profile(args.profile or "quick")
    results = args.results or f"bench-{cfg.name}.jsonl"
    check_output(results, inputs=[args.config], what="results file")
    if args.dry_run:
        return _print_plan(
            plan_sweep(
                cfg,
                results,
                ray=args.ray or args.ray_address is not None,
                retry_failed=args.retry_failed,
                group=not args.no_batch,
                only=only,
            ),
            args.json,
        )

    try:
        res = run_sweep(
            cfg,
            results,
            workers=args.workers,
            ray=args.ray,
            ray_address=args.ray_address,
            cache=args.cache_dir,
            retry_failed=args.retry_failed,
            progress=not args.no_progress,
            group=not args.no_batch,
            only=only,
        )
    except KeyboardInterrupt:
        print(
            f"finished runs are kept in {results}; rerun the same command to resume",
            file=sys.stderr,
        )
        raise
    text = (
        f"{res['runs_done']} runs done ({res['runs_failed']} failed), {res['runs_skipped']} already "
        f"finished, {res['runs_total']} in the sweep; {res['wall_s']:.1f}s with "
        f"{res['workers']} worker(s) [{res['runner']}, {res['threads']} torch thread(s) each]\n"
        f"results: {res['results']}  (ckil report {res['results']} --out DIR)"
    )
    if args.json:
        print(json.dumps(res))
    else:
        print(text)
    return 1 if res["runs_failed"] else 0


def _print_plan(plan: dict[str, Any], as_json: bool) -> int:
    if as_json:
        print(json.dumps(plan))
        return 0
    tasks = plan["tasks"]
    print(
        f"sweep {plan['sweep']} ({plan['config_hash']}): {plan['runs_total']} runs selected, "
        f"{plan['runs_finished']} already in {plan['results']}, {plan['runs_todo']} to do in "
        f"{len(tasks)} task(s), in this order (dry run: nothing trained or written)"
    )
    for i, t in enumerate(tasks, 1):
        reps = t["repeats"]
        rep = f"repeat {reps[0]}" if len(reps) == 1 else f"repeats {reps[0]}-{reps[-1]}"
        if len(reps) > 1 and reps != list(range(reps[0], reps[-1] + 1)):
            rep = "repeats " + ",".join(map(str, reps))
        line = f"{i:4d}. {t['experiment']} {t['env_id']} tau={t['tau']} {t['label']}, {rep}"
        c = t["checkpoint"]
        if c is not None:
            line += f": resumes at {_resume_point(c)} from {c['path']}"
        print(line)
    return 0


def _resume_point(c: dict[str, Any]) -> str:
    """'update 413,000 of 495,000 in stage 'train' (83 %; 0.99 h trained, about 0.20 h to go
    in the stage at that pace)'."""
    if "step" not in c:
        return f"an unreadable checkpoint ({c['elapsed_s'] / 3600:.2f} h trained)"
    at, done = f"update {c['step']:,}", f"{c['elapsed_s'] / 3600:.2f} h trained"
    if c["steps"]:
        at += f" of {c['steps']:,}"
        done = f"{100 * c['step'] / c['steps']:.0f} %; {done}"
    at += f" in stage {c['name']!r}" + (f" (stage {c['stage'] + 1})" if c["stage"] else "")
    if c["remaining_s"] is not None:
        done += f", about {c['remaining_s'] / 3600:.2f} h to go in the stage at that pace"
    return f"{at} ({done})"


def cmd_report(args: argparse.Namespace) -> int:
    from ckil.bench.report import write_report

    out = args.out or "bench-report"
    spec: dict[str, Any] | None = None
    if args.template and args.sections:
        raise CkilError("give either --template or --sections, not both")
    if args.template:
        spec = {"template": args.template}
    elif args.sections:
        spec = {"sections": [x for x in args.sections.split(",") if x]}
    res = write_report(
        args.results,
        out,
        spec,
        explain_with=tuple(args.explain_with or ()),
        bootstrap_seed=args.bootstrap_seed,
    )
    for n in res.get("notices", []):
        print(f"notice: {n}", file=sys.stderr)
    if args.json:
        print(json.dumps(res))
    else:
        print(f"wrote {res['report']} ({len(res['figures'])} figures, {res['n_runs']} runs)")
    return 0


def add_commands(subparsers: Any, common: Any, formatter: Any) -> None:
    from ckil.bench.config import profile_names

    with subcommand(
        subparsers,
        "bench",
        "run a benchmark sweep (profile or TOML config), resumable",
        cmd_bench,
        formatter,
        common,
    ) as b:
        b.add_argument(
            "--profile",
            default=None,
            help="shipped profile (default quick): " + ", ".join(profile_names()),
        )
        b.add_argument("--config", default=None, help="TOML sweep config (see docs/benchmark.md)")
        b.add_argument(
            "--results",
            default=None,
            help="results file (JSONL); default bench-NAME.jsonl. Rerunning resumes it",
        )
        b.add_argument(
            "--workers",
            type=int,
            default=None,
            help="parallel worker processes (default 1; with --ray, the local instance's CPUs, default all)",
        )
        b.add_argument("--ray", action="store_true", help="run on a local Ray instance (ckil[ray])")
        b.add_argument("--ray-address", default=None, help="join this Ray cluster (implies --ray)")
        b.add_argument(
            "--cache-dir",
            default=None,
            help="expert pool cache (default $CKIL_CACHE_DIR or ~/.cache/ckil)",
        )
        b.add_argument("--retry-failed", action="store_true", help="rerun runs recorded as failed")
        b.add_argument(
            "--dry-run",
            action="store_true",
            help="print the tasks the sweep would train, in its order, and where each "
            "half-trained one resumes; train and write nothing",
        )
        b.add_argument(
            "--no-batch",
            action="store_true",
            help="train every run alone (default: the repeats of a cell in one batched model; "
            "the same numbers up to float rounding)",
        )
        b.add_argument(
            "--only",
            action="append",
            metavar="KEY=V1,V2",
            help="run only this slice of the sweep (repeatable; KEY: experiment, env, tau, label, "
            "algorithm, repeat). Its runs keep their run_id, so the whole sweep later resumes "
            "from them",
        )

    with subcommand(
        subparsers,
        "report",
        "figures, tables and a markdown report (beside the paper's numbers) from a results file",
        cmd_report,
        formatter,
        common,
    ) as r:
        r.add_argument("results", help="results file written by ckil bench")
        r.add_argument("--out", default=None, help="output folder (default bench-report)")
        r.add_argument(
            "--explain-with",
            action="append",
            metavar="RESULTS",
            help="another results file whose configurations the explain-the-paper table also "
            "searches (repeatable)",
        )
        r.add_argument(
            "--bootstrap-seed",
            type=int,
            default=0,
            help="seed of the statistics section's bootstrap generator (default 0)",
        )
        r.add_argument(
            "--template",
            default=None,
            help="report template (generic, paper); default: the one the sweep's config named",
        )
        r.add_argument(
            "--sections", default=None, help="comma-separated report sections instead of a template"
        )
