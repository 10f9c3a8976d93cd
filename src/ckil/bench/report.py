"""``ckil report RESULTS --out DIR``: figures, tables and ``report.md`` from a results file.

What is aggregated (choices where the spec is silent)
-----------------------------------------------------
* A run's score is its mean return over its evaluation episodes. A curve point is the mean
  of those scores over the repeats; the band is +- one standard deviation over the repeats
  (the paper's "mean and spread over the repeats").
* Table 2 shows, like the paper, mean +- std of the return; our std is over every
  evaluation episode of every repeat pooled (the paper does not say over what its std is
  taken), and the std over repeats is given beside it.
* When a run appears more than once (``--retry-failed``, or two sweeps writing one file) the
  last row wins; the report says how many rows that replaced.
* Runs are grouped by (experiment, environment, variant). Groups on MountainCar-v0 give a
  Figure 2 panel (KL and return), start-shift groups give Table 2, groups from an
  ``ablation`` give ablation plots, all others give Figure 1 style plots. Every Figure 1
  style group on CartPole, Acrobot or LunarLander is compared with the paper's Figure 1,
  whatever its subsampling (the paper does not say which data its CKIL numbers used).
* Expert level: mean return of the pool's episodes. Random level: a uniformly random policy
  on the evaluation episodes (same variant).
"""

from __future__ import annotations

import math
import re
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from ckil.bench import paper
from ckil.bench.store import read_rows
from ckil.errors import CkilError
from ckil.fileio import atomic_write_text, check_output, save_figure

__all__ = ["aggregate", "write_report"]

_ENV_SHORT = {
    "CartPole-v1": "cartpole",
    "Acrobot-v1": "acrobot",
    "LunarLander-v3": "lunarlander",
    "MountainCar-v0": "mountaincar",
}


def _slug(s: str) -> str:
    return re.sub(r"[^A-Za-z0-9]+", "_", s).strip("_").lower()


def _fmt(x: float | None, nd: int = 1) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "-"
    return f"{x:.{nd}f}"


def _latest(rows: list[dict[str, Any]]) -> tuple[list[dict[str, Any]], int]:
    """The last row of every run key, and how many earlier rows it replaced."""
    by_key: dict[tuple[Any, ...], dict[str, Any]] = {}
    replaced = 0
    for r in rows:
        key = (r["experiment"], r["env_id"], r["variant"], r["tau"], r["label"], r["repeat"])
        if key in by_key:
            replaced += 1
        by_key[key] = r
    return list(by_key.values()), replaced


def aggregate(
    runs: list[dict[str, Any]], metric: str = "return"
) -> dict[str, dict[int, dict[str, float]]]:
    """label -> tau -> {mean, std, n, pooled_std, pooled_mean} over the repeats' scores."""
    acc: dict[str, dict[int, list[dict[str, Any]]]] = defaultdict(lambda: defaultdict(list))
    for r in runs:
        acc[r["label"]][int(r["tau"])].append(r)
    out: dict[str, dict[int, dict[str, float]]] = {}
    for label, per_tau in acc.items():
        out[label] = {}
        for tau, rs in sorted(per_tau.items()):
            if metric == "return":
                vals = np.array([r["eval"]["mean"] for r in rs], np.float64)
                pooled = np.concatenate([np.asarray(r["eval"]["returns"], np.float64) for r in rs])
            else:
                vals = np.array([r["metrics"][metric] for r in rs], np.float64)
                pooled = vals
            out[label][tau] = {
                "mean": float(vals.mean()),
                "std": float(vals.std()),
                "n": len(vals),
                "pooled_mean": float(pooled.mean()),
                "pooled_std": float(pooled.std()),
                "train_s": float(np.mean([r.get("train_wall_s", np.nan) for r in rs])),
            }
    return out


# --------------------------------------------------------------------------- plotting
def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _curve(
    ax: Any,
    agg: dict[str, dict[int, dict[str, float]]],
    order: list[str],
    refs: dict[str, Any] | None,
    ylabel: str,
) -> None:
    colors = _plt().get_cmap("tab10")
    taus: set[int] = set()
    for i, label in enumerate(order):
        pts = agg[label]
        x = np.array(sorted(pts))
        taus.update(x.tolist())
        m = np.array([pts[t]["mean"] for t in x])
        s = np.array([pts[t]["std"] for t in x])
        c = colors(i % 10)
        n = min(pts[t]["n"] for t in x)
        ax.plot(x, m, marker="o", ms=4, color=c, label=f"{label} ({n} repeats)")
        ax.fill_between(x, m - s, m + s, color=c, alpha=0.18, linewidth=0)
    if refs:
        if refs.get("expert") is not None:
            ax.axhline(
                refs["expert"],
                ls="--",
                color="black",
                lw=1.2,
                label=f"expert ({refs['expert']:.0f})",
            )
        if refs.get("random") is not None:
            ax.axhline(
                refs["random"],
                ls="--",
                color="gray",
                lw=1.2,
                label=f"random ({refs['random']:.0f})",
            )
    ax.set_xticks(sorted(taus))
    ax.set_xlabel("expert trajectories in the training set (τ)")
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)


def _save(fig: Any, path: Path) -> None:
    fig.tight_layout()
    try:
        save_figure(fig, path, dpi=120)
    finally:
        _plt().close(fig)


def _returns_plot(
    path: Path,
    title: str,
    agg: dict[str, dict[int, dict[str, float]]],
    refs: dict[str, Any] | None,
    n_eval: int,
) -> None:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(9, 4.6))
    _curve(
        ax, agg, sorted(agg), refs, f"mean return per episode\n(over {n_eval} evaluation episodes)"
    )
    ax.set_title(title + " · band: ±1 std over repeats", fontsize=10)
    ax.legend(fontsize=8, loc="center left", bbox_to_anchor=(1.01, 0.5), framealpha=0.85)
    _save(fig, path)


def _figure2_plot(
    path: Path,
    title: str,
    agg_ret: dict[str, dict[int, dict[str, float]]],
    agg_kl: dict[str, dict[int, dict[str, float]]],
    refs: dict[str, Any] | None,
    n_eval: int,
) -> None:
    plt = _plt()
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(12, 4.6))
    if agg_kl:
        _curve(
            a1,
            agg_kl,
            sorted(agg_kl),
            None,
            "KL(expert ‖ learner), nats\n(mean over visited states)",
        )
        a1.set_title("(a) empirical KL divergence (lower is better)", fontsize=10)
        a1.legend(fontsize=8)
    _curve(
        a2,
        agg_ret,
        sorted(agg_ret),
        refs,
        f"mean return per episode\n(over {n_eval} evaluation episodes)",
    )
    a2.set_title("(b) return (higher is better)", fontsize=10)
    a2.legend(fontsize=8)
    fig.suptitle(title + " · band: ±1 std over repeats", fontsize=10)
    _save(fig, path)


# ----------------------------------------------------------------------------- report
def _describe_group(rs: list[dict[str, Any]]) -> str:
    r = rs[0]
    sub = r["subsample"]
    data = (
        "full trajectories"
        if sub["stride"] == 1
        else f"every {sub['stride']}-th transition (offset {sub['offset']})"
    )
    pool = r["pool"]
    eps = f", ε = {pool['epsilon']:g}" if pool["epsilon"] else ""
    return f"{data}; pool: {pool['size']} episodes of expert `{pool['expert']}`{eps}; variant `{r['variant']}`"


def write_report(
    results: str | Path,
    out: str | Path,
    explain_with: tuple[str | Path, ...] = (),
    bootstrap_seed: int = 0,
    bootstrap_reps: int = 2000,
) -> dict[str, Any]:
    """Write figures and ``report.md`` into ``out``; return what was written.

    ``explain_with``: more results files whose configurations the "explain the paper"
    table searches as well; ``bootstrap_seed`` seeds the statistics section's generator."""
    if bootstrap_seed < 0 or bootstrap_reps < 1:
        raise CkilError(
            f"bootstrap seed must be >= 0 and resamples >= 1, got {bootstrap_seed} and {bootstrap_reps}"
        )
    notices: list[str] = []  # e.g. a partial last line of a sweep still being written
    rows = read_rows(results, notices)
    all_runs = [r for r in rows if r["type"] == "run"]
    if not all_runs:
        raise CkilError(f"{results}: no finished runs to report")
    latest, replaced = _latest(all_runs)
    ok = [r for r in latest if r["status"] == "ok"]
    failed = [r for r in latest if r["status"] != "ok"]
    refs_rows = [r for r in rows if r["type"] == "reference"]
    sweeps = [r for r in rows if r["type"] == "sweep"]
    out = check_output(out, inputs=[results], what="report", directory=True)
    for name in ("report.md",):
        check_output(out / name, inputs=[results], what="report file")
    out.mkdir(parents=True, exist_ok=True)

    def refs_for(r: dict[str, Any]) -> dict[str, Any] | None:
        for ref in reversed(refs_rows):
            if (
                ref["env_id"] == r["env_id"]
                and ref["variant"] == r["variant"]
                and ref["pool"] == r["pool"]
            ):
                return {"expert": ref["expert"]["mean"], "random": ref["random"]["mean"]}
        return None

    groups: dict[tuple[str, str, str], list[dict[str, Any]]] = defaultdict(list)
    for r in ok:
        groups[(r["experiment"], r["env_id"], r["variant"])].append(r)

    figures: list[str] = []
    md: list[str] = []
    headline: list[str] = []
    fig1: list[str] = []
    fig2: list[str] = []
    tab2: list[str] = []
    abl: list[str] = []
    for (exp, env, variant), rs in sorted(groups.items()):
        n_eval = max(r["eval"]["n_episodes"] for r in rs)
        refs = refs_for(rs[0])
        agg = aggregate(rs)
        algo_of = {r["label"]: r["algorithm"] for r in rs}
        desc = _describe_group(rs)
        name = f"{exp}_{_ENV_SHORT.get(env, _slug(env))}" + (
            "" if variant == "normal" else f"_{variant}"
        )
        title = f"{env} ({variant}) · experiment {exp}\n{desc.split(';')[0]}"
        if any(r.get("ablation") for r in rs):
            path = out / _fig_name("ablation", name)
            _returns_plot(path, title, agg, refs, n_eval)
            figures.append(path.name)
            abl += [f"### {env}: {exp}", "", desc, "", f"![{path.name}]({path.name})", ""]
            abl += [*_plain_table(agg), ""]
        elif env == "MountainCar-v0":
            kl_runs = [r for r in rs if "kl" in r.get("metrics", {})]
            agg_kl = aggregate(kl_runs, "kl") if kl_runs else {}
            path = out / _fig_name("figure2", name)
            _figure2_plot(path, title.replace("\n", " · "), agg, agg_kl, refs, n_eval)
            figures.append(path.name)
            fig2 += [f"### {env}: {exp}", "", desc, "", f"![{path.name}]({path.name})", ""]
            fig2 += [*_figure2_table(agg, agg_kl), ""]
        else:
            path = out / _fig_name("figure1" if variant == "normal" else "table2", name)
            _returns_plot(path, title, agg, refs, n_eval)
            figures.append(path.name)
            sect = fig1 if variant == "normal" else tab2
            sect += [
                f"### {env}: {exp} ({variant})",
                "",
                desc,
                "",
                f"![{path.name}]({path.name})",
                "",
            ]
            if variant == "normal" and env in paper.FIGURE1:
                sect += [*_figure1_table(env, agg, algo_of, refs), ""]
                headline += _headline_rows(env, exp, agg, algo_of)
            elif variant == "start_shift" and env == "LunarLander-v3":
                sect += [*_table2(agg, algo_of), ""]
            else:
                sect += [*_plain_table(agg), ""]

    from ckil.bench.stats_report import completeness_note

    md += ["# ckil benchmark report", "", completeness_note(latest, Path(results).stem), ""]
    md += _protocol(rows, ok, latest, failed, replaced, sweeps, results)
    if headline:
        md += [
            "## Headline: ours beside the paper at τ = 1 and 3",
            "",
            "Ours: mean over repeats of each run's mean evaluation return, ± std over repeats. "
            "Paper: read off its Figure 1 by eye (±10 CartPole and LunarLander, ±5 Acrobot).",
            "",
            "| environment | experiment | algorithm | τ | ours | paper | ours − paper |",
            "|---|---|---|---|---|---|---|",
            *headline,
            "",
        ]
    stats_md, stats_figs, explain_md = _statistics(
        rows, latest, results, out, explain_with, bootstrap_seed, bootstrap_reps
    )
    md += [stats_md, "", explain_md, ""]
    figures += stats_figs
    if fig1:
        md += ["## Figure 1 style: mean return against τ", "", *fig1]
    if fig2:
        md += [
            "## Figure 2 style: tabular MountainCar",
            "",
            "The paper's Figure 2 gives no readable numbers (KL falls with τ; CKIL reaches expert "
            "return at τ = 15 and stays above BC), so there is no paper column here.",
            "",
            *fig2,
        ]
    if tab2:
        md += ["## Table 2: LunarLander with the start moved to the top-left corner", "", *tab2]
    if abl:
        md += [
            "## Ablations (Appendix H)",
            "",
            "The paper's ablation figures give no readable numbers, so there is no paper column.",
            "",
            *abl,
        ]
    if failed:
        md += [
            "## Failed runs",
            "",
            "| experiment | environment | τ | algorithm | repeat | error |",
            "|---|---|---|---|---|---|",
        ]
        for r in sorted(
            failed, key=lambda r: (r["experiment"], r["env_id"], r["tau"], r["label"], r["repeat"])
        ):
            err = str(r.get("error", "")).replace("|", "\\|")
            md.append(
                f"| {r['experiment']} | {r['env_id']} | {r['tau']} | {r['label']} | {r['repeat']} | {err} |"
            )
        md.append("")
    report = out / "report.md"
    atomic_write_text(report, "\n".join(md))
    return {
        "report": str(report),
        "figures": figures,
        "n_runs": len(ok),
        "n_failed": len(failed),
        "replaced_rows": replaced,
        "notices": notices,
    }


def _statistics(
    rows: list[dict[str, Any]],
    latest: list[dict[str, Any]],
    results: str | Path,
    out: Path,
    explain_with: tuple[str | Path, ...],
    seed: int,
    reps: int,
) -> tuple[str, list[str], str]:
    """The statistics section and the explain-the-paper table (``ckil.bench.stats_report``)."""
    from ckil.bench.stats_report import explain_section, load_result_rows, run_scores, stats_section

    refs = [r for r in rows if r["type"] == "reference"]
    source = Path(results).stem
    md, figs = stats_section(
        [*refs, *latest], out, np.random.default_rng(seed), reps=reps, source=source
    )
    md += f"\n\nBootstrap generator: `numpy.random.default_rng({seed})`.\n"
    runs = run_scores([*refs, *latest], source)
    for extra in explain_with:
        other = load_result_rows(extra)
        other_latest, _ = _latest([r for r in other if r["type"] == "run"])
        runs += run_scores(
            [*(r for r in other if r["type"] == "reference"), *other_latest], Path(extra).stem
        )
    return md, figs, explain_section(runs)


def _fig_name(kind: str, name: str) -> str:
    return f"{name}.png" if name.startswith(kind) else f"{kind}_{name}.png"


def _plain_table(agg: dict[str, dict[int, dict[str, float]]]) -> list[str]:
    lines = [
        "| algorithm | τ | mean return ± std over repeats | repeats | train s/run |",
        "|---|---|---|---|---|",
    ]
    for label in sorted(agg):
        for tau, a in sorted(agg[label].items()):
            lines.append(
                f"| {label} | {tau} | {_fmt(a['mean'])} ± {_fmt(a['std'])} | {a['n']} | {_fmt(a['train_s'])} |"
            )
    return lines


def _figure1_table(
    env: str,
    agg: dict[str, dict[int, dict[str, float]]],
    algo_of: dict[str, str],
    refs: dict[str, Any] | None,
) -> list[str]:
    lines = []
    pe, pr = paper.LEVELS[env]
    if refs:
        lines += [
            f"Reference levels: expert {_fmt(refs['expert'])} (paper ≈ {pe:g}), "
            f"random {_fmt(refs['random'])} (paper ≈ {pr:g}).",
            "",
        ]
    lines += [
        "| algorithm | τ | ours: mean ± std over repeats | repeats | paper | ours − paper | train s/run |",
        "|---|---|---|---|---|---|---|",
    ]
    for label in sorted(agg):
        col = paper.paper_column(algo_of[label])
        for tau, a in sorted(agg[label].items()):
            p = paper.FIGURE1[env].get(col, {}).get(tau) if col else None
            diff = _fmt(a["mean"] - p) if p is not None else "-"
            lines.append(
                f"| {label} | {tau} | {_fmt(a['mean'])} ± {_fmt(a['std'])} | {a['n']} | "
                f"{_fmt(p, 0) if p is not None else '-'} | {diff} | {_fmt(a['train_s'])} |"
            )
    return lines


def _headline_rows(
    env: str, exp: str, agg: dict[str, dict[int, dict[str, float]]], algo_of: dict[str, str]
) -> list[str]:
    out = []
    for label in sorted(agg):
        col = paper.paper_column(algo_of[label])
        if col is None:
            continue
        for tau in (1, 3):
            a = agg[label].get(tau)
            p = paper.FIGURE1[env][col].get(tau)
            if a is None or p is None:
                continue
            out.append(
                f"| {env} | {exp} | {label} | {tau} | {_fmt(a['mean'])} ± {_fmt(a['std'])} (n={a['n']}) "
                f"| {p:g} | {_fmt(a['mean'] - p)} |"
            )
    return out


def _table2(agg: dict[str, dict[int, dict[str, float]]], algo_of: dict[str, str]) -> list[str]:
    lines = [
        "Ours: mean ± std of the return over every evaluation episode of every repeat "
        "(std over repeats in brackets). Paper: its Table 2.",
        "",
        "| algorithm | τ | ours: mean ± std (episodes) | (std over repeats) | repeats | paper | ours − paper (mean) |",
        "|---|---|---|---|---|---|---|",
    ]
    for label in sorted(agg):
        col = paper.paper_column(algo_of[label])
        for tau, a in sorted(agg[label].items()):
            p = paper.TABLE2.get(col, {}).get(tau) if col else None
            ptxt = f"{p[0]:.2f} ± {p[1]:.2f}" if p else "-"
            diff = _fmt(a["pooled_mean"] - p[0], 2) if p else "-"
            lines.append(
                f"| {label} | {tau} | {_fmt(a['pooled_mean'], 2)} ± {_fmt(a['pooled_std'], 2)} | "
                f"({_fmt(a['std'], 2)}) | {a['n']} | {ptxt} | {diff} |"
            )
    return lines


def _figure2_table(
    agg: dict[str, dict[int, dict[str, float]]], agg_kl: dict[str, dict[int, dict[str, float]]]
) -> list[str]:
    lines = [
        "| algorithm | τ | KL(expert ‖ learner) ± std over repeats | mean return ± std over repeats | repeats |",
        "|---|---|---|---|---|",
    ]
    for label in sorted(agg):
        for tau, a in sorted(agg[label].items()):
            k = agg_kl.get(label, {}).get(tau)
            ktxt = f"{k['mean']:.4f} ± {k['std']:.4f}" if k else "-"
            lines.append(
                f"| {label} | {tau} | {ktxt} | {_fmt(a['mean'])} ± {_fmt(a['std'])} | {a['n']} |"
            )
    return lines


def _protocol(
    rows: list[dict[str, Any]],
    ok: list[dict[str, Any]],
    latest: list[dict[str, Any]],
    failed: list[dict[str, Any]],
    replaced: int,
    sweeps: list[dict[str, Any]],
    results: str | Path,
) -> list[str]:
    cfgs = sorted({(r["config_name"], r["config_hash"]) for r in latest})
    lines = ["## Protocol", ""]
    lines.append(
        f"- Results file: `{Path(results).name}`; configs: "
        + ", ".join(f"`{n}` ({h})" for n, h in cfgs)
    )
    lines.append(
        f"- Runs: {len(ok)} finished, {len(failed)} failed"
        + (f"; {replaced} earlier rows of re-run keys replaced by later ones" if replaced else "")
    )
    by_exp: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for r in latest:
        by_exp[r["experiment"]].append(r)
    for exp, rs in sorted(by_exp.items()):
        envs = sorted({r["env_id"] for r in rs})
        taus = sorted({r["tau"] for r in rs})
        reps = len({r["repeat"] for r in rs})
        labels = sorted({r["label"] for r in rs})
        n_eval = sorted({r["eval"]["n_episodes"] for r in rs if r["status"] == "ok"})
        r0 = rs[0]
        lines.append(
            f"- Experiment `{exp}`: {', '.join(envs)}; τ = {', '.join(map(str, taus))}; {reps} repeats; "
            f"{'/'.join(map(str, n_eval)) or '-'} evaluation episodes (seeds from {r0['seeds']['eval']}); "
            f"{_describe_group(rs)}; algorithms: {', '.join(labels)}"
        )
    lines.append(
        "- Data: each repeat draws its τ episodes from the pool with a seed hashed from (base seed, "
        "pool, environment, τ, repeat), so every algorithm of a repeat trains on the same episodes; "
        "evaluation is deterministic (argmax) on the same seeded episodes for every run."
    )
    if sweeps:
        wall = sum(s["wall_s"] for s in sweeps)
        desc = sorted(
            {
                f"{s['runner']} × {s['workers']} worker(s), {s['torch_threads_per_worker']} torch thread(s) each"
                for s in sweeps
            }
        )
        hosts = sorted({s.get("host", "?") for s in sweeps})
        interrupted = sum(1 for s in sweeps if s.get("interrupted"))
        lines.append(
            f"- Sweep wall time: {wall:.1f} s over {len(sweeps)} invocation(s) ({'; '.join(desc)}; "
            f"host(s) {', '.join(hosts)})"
            + (f"; {interrupted} interrupted and resumed" if interrupted else "")
        )
    train = [r["train_wall_s"] for r in ok if "train_wall_s" in r]
    if train:
        lines.append(
            f"- Training wall time: {sum(train):.1f} s in total, {np.mean(train):.2f} s per run on average"
        )
    vers: dict[str, set[str]] = defaultdict(set)
    for r in rows:
        for k, v in (r.get("versions") or {}).items():
            vers[k].add(v)
    lines += ["", "## Versions", "", "| package | version(s) |", "|---|---|"]
    lines += [f"| {k} | {', '.join(sorted(v))} |" for k, v in sorted(vers.items())]
    lines.append("")
    return lines
