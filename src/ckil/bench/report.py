"""``ckil report RESULTS --out DIR``: figures, tables and ``report.md`` from a results file.

Sections and templates
----------------------
A report is a list of registered sections (:func:`register_section`): functions that
take a :class:`ReportContext` and return markdown lines, saving figures as they go. A
sweep config's ``[report]`` table names a template (``template = "paper"``) or lists
``sections``; the sweep records it in the results file, and ``ckil report`` uses it unless
told otherwise (``--template``, ``--sections``). ``generic`` (the default) is the protocol,
one plot and table per experiment (every recorded metric included), failed runs and
versions; ``paper`` lays the same runs out as the paper's Figure 1, Figure 2, Table 2 and
Appendix H with the paper's numbers beside ours (:mod:`ckil.bench.paper`) and the
explain-the-paper table; both templates carry the statistics section
(:mod:`ckil.bench.stats_report`: IQM, bootstrap intervals, paired differences). A new section
(statistics, say) is one decorated function.

What is aggregated (choices where the paper is silent)
-----------------------------------------------------
* A run's score is its mean return over its evaluation episodes. A curve point is the mean
  of those scores over the repeats; the band is +- one standard deviation over the repeats
  (the paper's "mean and spread over the repeats").
* Table 2 shows, like the paper, mean +- std of the return; our std is over every
  evaluation episode of every repeat pooled (the paper does not say over what its std is
  taken), and the std over repeats is given beside it.
* When a run appears more than once (``--retry-failed``, or two sweeps writing one file) the
  last row wins; the report says how many rows that replaced.
* Runs are grouped by (experiment, environment, variant). In the ``paper`` template, groups
  that recorded the ``kl`` metric give a Figure 2 panel (KL and return), groups evaluated in
  an environment variant give Table 2, groups from an ``ablation`` give ablation plots, all
  others give Figure 1 style plots. Every Figure 1
  style group on CartPole, Acrobot or LunarLander is compared with the paper's Figure 1,
  whatever its subsampling (the paper does not say which data its CKIL numbers used).
* Expert level: mean return of the pool's episodes. Random level: a uniformly random policy
  on the evaluation episodes (same variant).
"""

from __future__ import annotations

import functools
import math
import re
from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ckil.bench import paper
from ckil.bench.store import read_rows
from ckil.errors import CkilError
from ckil.fileio import atomic_write_text, check_output
from ckil.plotting import pyplot, save_and_close
from ckil.registries import registrar

__all__ = [
    "SECTIONS",
    "TEMPLATES",
    "ReportContext",
    "aggregate",
    "check_report_spec",
    "register_section",
    "write_report",
]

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


def _cell_key(r: dict[str, Any]) -> tuple[Any, ...]:
    """A row's cell: (experiment, environment, variant, τ, label); its repeats share it."""
    return (r.get("experiment"), r.get("env_id"), r.get("variant"), r.get("tau"), r.get("label"))


def _latest(rows: list[dict[str, Any]]) -> tuple[list[dict[str, Any]], int]:
    """The last row of every run key, and how many earlier rows it replaced."""
    by_key: dict[tuple[Any, ...], dict[str, Any]] = {}
    replaced = 0
    for r in rows:
        key = (*_cell_key(r), r["repeat"])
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


#: the paper's curve drawn beside one of ours: (our label, the paper's name, {tau: value})
PaperCurve = tuple[str, str, dict[int, float]]


def _curve(
    ax: Any,
    agg: dict[str, dict[int, dict[str, float]]],
    order: list[str],
    refs: dict[str, Any] | None,
    ylabel: str,
    paper_curves: Sequence[PaperCurve] = (),
) -> None:
    """Our mean against tau (band: std over repeats) per label; each of ``paper_curves``
    dashed with open markers in the colour of the label it belongs to."""
    colors = pyplot().get_cmap("tab10")
    taus: set[int] = set()
    color_of: dict[str, Any] = {}
    for i, label in enumerate(order):
        pts = agg[label]
        x = np.array(sorted(pts))
        taus.update(x.tolist())
        m = np.array([pts[t]["mean"] for t in x])
        s = np.array([pts[t]["std"] for t in x])
        c = color_of[label] = colors(i % 10)
        n = min(pts[t]["n"] for t in x)
        ax.plot(x, m, marker="o", ms=4, color=c, label=f"{label} ({n} repeats)")
        ax.fill_between(x, m - s, m + s, color=c, alpha=0.18, linewidth=0)
    for label, name, values in paper_curves:
        x = np.array(sorted(values))
        taus.update(x.tolist())
        ax.plot(
            x,
            [values[t] for t in x],
            ls=(0, (4, 2)),
            marker="D",
            ms=5,
            mfc="none",
            lw=1.2,
            color=color_of.get(label, "black"),
            label=f"paper: {name}",
        )
    for level, color in (("expert", "black"), ("random", "gray")):
        v = (refs or {}).get(level)
        if v is not None:
            ax.axhline(v, ls="--", color=color, lw=1.2, label=f"{level} ({v:.0f})")
    ax.set_xticks(sorted(taus))
    ax.set_xlabel("expert trajectories in the training set (τ)")
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)


def _returns_plot(
    path: Path,
    title: str,
    agg: dict[str, dict[int, dict[str, float]]],
    refs: dict[str, Any] | None,
    n_eval: int,
    paper_curves: Sequence[PaperCurve] = (),
) -> None:
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(9, 4.6))
    _curve(
        ax,
        agg,
        sorted(agg),
        refs,
        f"mean return per episode\n(over {n_eval} evaluation episodes)",
        paper_curves,
    )
    if paper_curves:
        title += "\ndashed, open diamonds: the paper's values"
    ax.set_title(title + " · band: ±1 std over repeats", fontsize=10)
    ax.legend(fontsize=8, loc="center left", bbox_to_anchor=(1.01, 0.5), framealpha=0.85)
    save_and_close(fig, path)


_METRIC_LABELS = {"kl": "KL(expert ‖ learner), nats\n(mean over held-out expert states)"}
_METRIC_TITLES = {"kl": "empirical KL divergence (lower is better)"}


def _metrics_plot(
    path: Path,
    title: str,
    agg_ret: dict[str, dict[int, dict[str, float]]],
    metrics: dict[str, dict[str, dict[int, dict[str, float]]]],
    refs: dict[str, Any] | None,
    n_eval: int,
    paper_curves: Sequence[PaperCurve] = (),
) -> None:
    """Return against τ, and one more panel per recorded metric (the metric panels first);
    ``paper_curves`` are drawn on the return panel."""
    plt = pyplot()
    panels = [m for m, a in metrics.items() if a]
    if not panels:
        _returns_plot(path, title, agg_ret, refs, n_eval, paper_curves)
        return
    fig, axes = plt.subplots(1, len(panels) + 1, figsize=(6 * (len(panels) + 1), 4.6))
    for k, (ax, m) in enumerate(zip(axes, panels, strict=False)):
        _curve(ax, metrics[m], sorted(metrics[m]), None, _METRIC_LABELS.get(m, m))
        ax.set_title(f"({chr(97 + k)}) {_METRIC_TITLES.get(m, m)}", fontsize=10)
        ax.legend(fontsize=8)
    ax = axes[-1]
    _curve(
        ax,
        agg_ret,
        sorted(agg_ret),
        refs,
        f"mean return per episode\n(over {n_eval} evaluation episodes)",
        paper_curves,
    )
    ax.set_title(f"({chr(97 + len(panels))}) return (higher is better)", fontsize=10)
    ax.legend(fontsize=8)
    fig.suptitle(title.replace("\n", " · ") + " · band: ±1 std over repeats", fontsize=10)
    save_and_close(fig, path)


def _metrics_table(
    agg: dict[str, dict[int, dict[str, float]]],
    metrics: dict[str, dict[str, dict[int, dict[str, float]]]],
) -> list[str]:
    names = sorted(m for m, a in metrics.items() if a)
    head = "| algorithm | τ | mean return ± std over repeats | " + "".join(
        f"{m} ± std over repeats | " for m in names
    )
    lines = [head + "repeats | train s/run |", "|---|---|---|" + "---|" * len(names) + "---|---|"]
    for label in sorted(agg):
        for tau, a in sorted(agg[label].items()):
            cells = []
            for m in names:
                k = metrics[m].get(label, {}).get(tau)
                cells.append(f"{k['mean']:.4g} ± {k['std']:.2g}" if k else "-")
            lines.append(
                f"| {label} | {tau} | {_fmt(a['mean'])} ± {_fmt(a['std'])} | "
                + "".join(c + " | " for c in cells)
                + f"{a['n']} | {_fmt(a['train_s'])} |"
            )
    return lines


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


@dataclass
class ReportContext:
    """What every report section sees: the results file's rows, split and de-duplicated,
    the output folder, the report options (the config's ``[report]`` table) and the figures
    written so far (a section that saves a figure appends its file name)."""

    results: Path
    out: Path
    rows: list[dict[str, Any]]
    latest: list[dict[str, Any]]
    ok: list[dict[str, Any]]
    failed: list[dict[str, Any]]
    replaced: int
    sweeps: list[dict[str, Any]]
    references: list[dict[str, Any]]
    options: dict[str, Any]
    figures: list[str] = field(default_factory=list)
    explain_with: tuple[str | Path, ...] = ()  # more results files for the explain table
    bootstrap_seed: int = 0
    bootstrap_reps: int = 2000

    @functools.cached_property
    def explain_runs(self) -> list[Any]:
        """Scored runs of this results file and of every ``explain_with`` file (read once
        for the explain and advantage sections)."""
        from ckil.bench.stats_report import load_result_rows, run_scores

        runs = run_scores([*self.references, *self.latest], self.results.stem)
        for extra in self.explain_with:
            other = load_result_rows(extra)
            other_latest, _ = _latest([r for r in other if r["type"] == "run"])
            runs += run_scores(
                [*(r for r in other if r["type"] == "reference"), *other_latest], Path(extra).stem
            )
        return runs

    def groups(self) -> list[tuple[tuple[str, str, str], list[dict[str, Any]]]]:
        """Finished runs grouped by (experiment, environment, variant), sorted."""
        g: dict[tuple[str, str, str], list[dict[str, Any]]] = defaultdict(list)
        for r in self.ok:
            g[(r["experiment"], r["env_id"], r["variant"])].append(r)
        return sorted(g.items())

    def refs_for(self, r: dict[str, Any]) -> dict[str, Any] | None:
        """Expert and random levels for a run's environment, variant and pool."""
        for ref in reversed(self.references):
            if (
                ref["env_id"] == r["env_id"]
                and ref["variant"] == r["variant"]
                and ref["pool"] == r["pool"]
            ):
                return {"expert": ref["expert"]["mean"], "random": ref["random"]["mean"]}
        return None


Section = Callable[[ReportContext], list[str]]
SECTIONS: dict[str, Section] = {}
# Named section lists. A config's [report] table names one (``template = "paper"``) or lists
# its own ``sections``; without either the report is ``generic``.
TEMPLATES: dict[str, tuple[str, ...]] = {
    "generic": (
        "completeness",
        "protocol",
        "versions",
        "statistics",
        "explain",
        "experiments",
        "failed",
    ),
    "paper": (
        "completeness",
        "protocol",
        "versions",
        "headline",
        "statistics",
        "explain",
        "advantage",
        "figure1",
        "figure2",
        "table2",
        "ablations",
        "failed",
    ),
}


register_section = registrar(SECTIONS, "report section")
"""Decorator: ``@register_section("name")`` registers a report section, a function
``(ReportContext) -> markdown lines`` that may also write figures into ``ctx.out``.
Templates and ``[report] sections`` name sections by these names."""


def resolve_sections(spec: dict[str, Any]) -> tuple[str, ...]:
    """The section names a ``[report]`` table asks for (``template`` or ``sections``)."""
    if "sections" in spec and "template" in spec:
        raise CkilError("give either 'template' or 'sections', not both")
    if "sections" in spec:
        names = spec["sections"]
        if not isinstance(names, list | tuple) or not all(isinstance(x, str) for x in names):
            raise CkilError(f"sections must be a list of section names, got {names!r}")
        names = tuple(names)
    else:
        t = spec.get("template", "generic")
        if t not in TEMPLATES:
            raise CkilError(f"unknown report template {t!r}; known: {', '.join(TEMPLATES)}")
        names = TEMPLATES[t]
    unknown = [n for n in names if n not in SECTIONS]
    if unknown:
        raise CkilError(
            f"unknown report section {unknown[0]!r}; registered: {', '.join(sorted(SECTIONS))}"
        )
    return names


def check_report_spec(spec: dict[str, Any]) -> None:
    """Raise a one-line :class:`CkilError` if ``spec`` names no valid template or sections."""
    resolve_sections(spec)


def write_report(
    results: str | Path,
    out: str | Path,
    spec: dict[str, Any] | None = None,
    *,
    explain_with: tuple[str | Path, ...] = (),
    bootstrap_seed: int = 0,
    bootstrap_reps: int = 2000,
) -> dict[str, Any]:
    """Write figures and ``report.md`` into ``out``; return what was written.

    ``spec`` is a ``[report]`` table (``{"template": "paper"}`` or ``{"sections": [...]}``);
    by default the one the sweep recorded in the results file (its last ``sweep`` row), else
    the ``generic`` template.
    ``explain_with``: more results files whose configurations the "explain the paper"
    table searches as well; ``bootstrap_seed`` seeds the statistics section's generator."""
    if bootstrap_seed < 0 or bootstrap_reps < 1:
        raise CkilError(
            f"bootstrap seed must be >= 0 and resamples >= 1, got {bootstrap_seed} and {bootstrap_reps}"
        )
    results = Path(results)
    notices: list[str] = []  # e.g. a partial last line of a sweep still being written
    rows = read_rows(results, notices)
    all_runs = [r for r in rows if r["type"] == "run"]
    if not all_runs:
        raise CkilError(f"{results}: no finished runs to report")
    sweeps = [r for r in rows if r["type"] == "sweep"]
    if spec is None:
        recorded = [s["report"] for s in sweeps if s.get("report")]
        spec = dict(recorded[-1]) if recorded else {}
    names = resolve_sections(spec)
    latest, replaced = _latest(all_runs)
    out = check_output(out, inputs=[results], what="report", directory=True)
    for name in ("report.md",):
        check_output(out / name, inputs=[results], what="report file")
    out.mkdir(parents=True, exist_ok=True)
    ctx = ReportContext(
        results=results,
        out=out,
        rows=rows,
        latest=latest,
        ok=[r for r in latest if r["status"] == "ok"],
        failed=[r for r in latest if r["status"] != "ok"],
        replaced=replaced,
        sweeps=sweeps,
        references=[r for r in rows if r["type"] == "reference"],
        options=spec,
        explain_with=tuple(explain_with),
        bootstrap_seed=bootstrap_seed,
        bootstrap_reps=bootstrap_reps,
    )
    md = ["# ckil benchmark report", ""]
    for name in names:
        md += SECTIONS[name](ctx)
    report = out / "report.md"
    atomic_write_text(report, "\n".join(md))
    return {
        "report": str(report),
        "sections": list(names),
        "figures": ctx.figures,
        "n_runs": len(ctx.ok),
        "n_failed": len(ctx.failed),
        "replaced_rows": replaced,
        "notices": notices,
    }


def _group_name(exp: str, env: str, variant: str) -> str:
    return f"{exp}_{_ENV_SHORT.get(env, _slug(env))}" + (
        "" if variant == "normal" else f"_{variant}"
    )


def _group_title(exp: str, env: str, variant: str, desc: str) -> str:
    return f"{env} ({variant}) · experiment {exp}\n{desc.split(';')[0]}"


def _metric_names(rs: list[dict[str, Any]]) -> list[str]:
    return sorted({k for r in rs for k, v in r.get("metrics", {}).items() if _is_number(v)})


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


# --------------------------------------------------------------------- generic sections
@register_section("completeness")
def _completeness_section(ctx: ReportContext) -> list[str]:
    """A banner under the title: how complete the sweep is (``ckil.bench.stats_report``)."""
    from ckil.bench.stats_report import completeness_note

    planned = [s for s in ctx.sweeps if s.get("plan")]
    if not planned:
        return [completeness_note(ctx.latest, ctx.results.stem), ""]
    last = planned[-1]  # the plan of the config the newest sweep ran
    return [
        completeness_note(
            ctx.latest, ctx.results.stem, plan=last["plan"], config_name=last.get("config_name", "")
        ),
        "",
    ]


@register_section("statistics")
def _statistics_section(ctx: ReportContext) -> list[str]:
    """IQM and mean with stratified-bootstrap intervals, performance profiles, P(X > Y) and
    paired differences (``ckil.bench.stats_report``)."""
    from ckil.bench.stats_report import stats_section

    rng = np.random.default_rng(ctx.bootstrap_seed)
    md, figs = stats_section(
        [*ctx.references, *ctx.latest],
        ctx.out,
        rng,
        reps=ctx.bootstrap_reps,
        source=ctx.results.stem,
    )
    ctx.figures.extend(figs)
    return [md, "", f"Bootstrap generator: `numpy.random.default_rng({ctx.bootstrap_seed})`.", ""]


@register_section("explain")
def _explain_section(ctx: ReportContext) -> list[str]:
    """The explain-the-paper table: which of our configurations come closest to each of the
    paper's numbers, over this results file and ``explain_with``."""
    from ckil.bench.stats_report import explain_section

    return [explain_section(ctx.explain_runs), ""]


@register_section("advantage")
def _advantage_section(ctx: ReportContext) -> list[str]:
    """Questions 1 and 2 of the paper comparison: P(CKIL > X) for every baseline, with every
    method as the paper ran it and with every method well trained."""
    from ckil.bench.stats_report import advantage_section, normal_levels

    rng = np.random.default_rng(ctx.bootstrap_seed)
    levels = normal_levels(ctx.references)
    md, figures = advantage_section(
        ctx.explain_runs, levels, rng, ctx.bootstrap_reps, ctx.results.stem, out_dir=ctx.out
    )
    ctx.figures.extend(figures)
    return [md, f"Bootstrap generator: `numpy.random.default_rng({ctx.bootstrap_seed})`.", ""]


@register_section("protocol")
def _protocol_section(ctx: ReportContext) -> list[str]:
    """What ran: configs, experiments, seeds, wall times."""
    return _protocol(ctx.ok, ctx.latest, ctx.failed, ctx.replaced, ctx.sweeps, ctx.results)


@register_section("experiments")
def _experiments_section(ctx: ReportContext) -> list[str]:
    """One subsection per (experiment, environment, variant): a plot of the return (and of
    every recorded metric) against τ, and a table of every algorithm and τ."""
    md = ["## Experiments", ""]
    for (exp, env, variant), rs in ctx.groups():
        n_eval = max(r["eval"]["n_episodes"] for r in rs)
        desc = _describe_group(rs)
        name = _group_name(exp, env, variant)
        title = _group_title(exp, env, variant, desc)
        agg = aggregate(rs)
        metrics = {m: aggregate([r for r in rs if m in r["metrics"]], m) for m in _metric_names(rs)}
        path = ctx.out / f"{name}.png"
        _metrics_plot(path, title, agg, metrics, ctx.refs_for(rs[0]), n_eval)
        ctx.figures.append(path.name)
        md += [f"### {exp}: {env} ({variant})", "", desc, "", f"![{path.name}]({path.name})", ""]
        md += [*_metrics_table(agg, metrics), ""]
    return md


@register_section("failed")
def _failed_section(ctx: ReportContext) -> list[str]:
    """Every failed run with its one-line reason."""
    if not ctx.failed:
        return []
    md = [
        "## Failed runs",
        "",
        "| experiment | environment | τ | algorithm | repeat | error |",
        "|---|---|---|---|---|---|",
    ]
    for r in sorted(
        ctx.failed,
        key=lambda r: (r["experiment"], r["env_id"], r["tau"], r["label"], r["repeat"]),
    ):
        err = str(r.get("error", "")).replace("|", "\\|")
        md.append(
            f"| {r['experiment']} | {r['env_id']} | {r['tau']} | {r['label']} | {r['repeat']} | {err} |"
        )
    return [*md, ""]


@register_section("versions")
def _versions_section(ctx: ReportContext) -> list[str]:
    """Every package version any row recorded."""
    vers: dict[str, set[str]] = defaultdict(set)
    for r in ctx.rows:
        for k, v in (r.get("versions") or {}).items():
            vers[k].add(v)
    lines = ["## Versions", "", "| package | version(s) |", "|---|---|"]
    lines += [f"| {k} | {', '.join(sorted(v))} |" for k, v in sorted(vers.items())]
    sources = {(r.get("versions") or {}).get("ckil_source") for r in ctx.latest}
    sources.discard(None)
    if len(sources) > 1:
        lines += [
            "",
            f"The runs come from {len(sources)} versions of ckil's source (`ckil_source`, a "
            "hash of its files): a sweep resumed after the code changed. Runs whose "
            "hyperparameters changed were retrained; others were kept as they were trained.",
        ]
    return [*lines, ""]


# ----------------------------------------------------------------- the paper's template
@register_section("headline")
def _headline_section(ctx: ReportContext) -> list[str]:
    """Ours beside the paper's Figure 1 at τ = 1 and 3."""
    headline: list[str] = []
    for (exp, env, variant), rs in ctx.groups():
        if _paper_kind(rs, env, variant) == "figure1" and env in paper.FIGURE1:
            headline += _headline_rows(env, exp, aggregate(rs), _algo_of(rs))
    if not headline:
        return []
    return [
        "## Headline: ours beside the paper at τ = 1 and 3",
        "",
        "Ours: mean over repeats of each run's mean evaluation return, ± std over repeats. "
        "Every std in this report is the population std (numpy's default, ddof = 0): with "
        "3 repeats it is 0.82× the sample std, with 10 it is 0.95×. "
        "Paper: read off its Figure 1 by eye (±10 CartPole and LunarLander, ±5 Acrobot).",
        "",
        "| environment | experiment | algorithm | τ | ours | paper | ours − paper |",
        "|---|---|---|---|---|---|---|",
        *headline,
        "",
    ]


def _algo_of(rs: list[dict[str, Any]]) -> dict[str, str]:
    return {r["label"]: r["algorithm"] for r in rs}


def _paper_kind(rs: list[dict[str, Any]], env: str, variant: str) -> str:
    """Which part of the paper a group is laid out like: an ablation, Figure 2 (groups that
    recorded the KL metric), Table 2 (groups in an evaluation variant) or Figure 1."""
    if any(r.get("ablation") for r in rs):
        return "ablations"
    if any("kl" in r.get("metrics", {}) for r in rs):
        return "figure2"
    return "figure1" if variant == "normal" else "table2"


def _paper_groups(
    ctx: ReportContext, kind: str
) -> list[tuple[tuple[str, str, str], list[dict[str, Any]]]]:
    return [(k, rs) for k, rs in ctx.groups() if _paper_kind(rs, k[1], k[2]) == kind]


_Agg = dict[str, dict[int, dict[str, float]]]
_Table = Callable[[str, str, list[dict[str, Any]], _Agg, dict[str, _Agg], Any], list[str]]


def _paper_curves(kind: str, env: str, variant: str, rs: list[dict[str, Any]]) -> list[PaperCurve]:
    """The paper's Figure 1 curves (or Table 2 means) of the methods a group has, each drawn
    in the colour of our label of the same method (the label named like the algorithm, e.g.
    ``ckil`` rather than ``ckil[paper]``, when there is one)."""
    if kind == "figure1" and env in paper.FIGURE1:
        source = paper.FIGURE1[env]
    elif kind == "table2" and (env, variant) == (paper.TABLE2_ENV, paper.TABLE2_VARIANT):
        source = {c: {t: mv[0] for t, mv in v.items()} for c, v in paper.TABLE2.items()}
    else:
        return []
    owner: dict[str, str] = {}
    for label, algo in sorted(_algo_of(rs).items(), key=lambda kv: (kv[0] != kv[1], kv[0])):
        col = paper.paper_column(algo)
        if col is not None and col in source:
            owner.setdefault(col, label)
    return [(label, col, source[col]) for col, label in sorted(owner.items())]


def _paper_subsections(
    ctx: ReportContext, kind: str, prefix: str, table: _Table, metric: str | None = None
) -> list[str]:
    """One figure and one table per group laid out like ``kind`` (``_paper_kind``)."""
    sect: list[str] = []
    for (exp, env, variant), rs in _paper_groups(ctx, kind):
        agg, refs, desc = aggregate(rs), ctx.refs_for(rs[0]), _describe_group(rs)
        metrics: dict[str, _Agg] = {}
        if metric is not None:
            m_runs = [r for r in rs if metric in r.get("metrics", {})]
            metrics = {metric: aggregate(m_runs, metric)} if m_runs else {}
        path = ctx.out / _fig_name(prefix, _group_name(exp, env, variant))
        n_eval = max(r["eval"]["n_episodes"] for r in rs)
        curves = _paper_curves(kind, env, variant, rs)
        title = _group_title(exp, env, variant, desc)
        _metrics_plot(path, title, agg, metrics, refs, n_eval, curves)
        ctx.figures.append(path.name)
        heading = f"### {env}: {exp}" + (f" ({variant})" if kind in ("figure1", "table2") else "")
        sect += [heading, "", desc, "", f"![{path.name}]({path.name})", ""]
        sect += [*table(env, variant, rs, agg, metrics, refs), ""]
    return sect


@register_section("figure1")
def _figure1_section(ctx: ReportContext) -> list[str]:
    """Figure 1 style: return against τ, with the paper's Figure 1 numbers beside ours."""

    def table(
        env: str, variant: str, rs: list[dict[str, Any]], agg: _Agg, m: Any, refs: Any
    ) -> list[str]:
        if env in paper.FIGURE1:
            return _figure1_table(env, agg, _algo_of(rs), refs)
        return _plain_table(agg)

    sect = _paper_subsections(ctx, "figure1", "figure1", table)
    return ["## Figure 1 style: mean return against τ", "", *sect] if sect else []


@register_section("figure2")
def _figure2_section(ctx: ReportContext) -> list[str]:
    """Figure 2 style: KL and return against τ (groups that recorded the ``kl`` metric)."""

    def table(
        env: str, variant: str, rs: list[dict[str, Any]], agg: _Agg, m: Any, refs: Any
    ) -> list[str]:
        return _figure2_table(agg, m.get("kl", {}))

    sect = _paper_subsections(ctx, "figure2", "figure2", table, metric="kl")
    if not sect:
        return []
    return [
        "## Figure 2 style: tabular MountainCar",
        "",
        "The paper's Figure 2 gives no readable numbers (KL falls with τ; CKIL reaches expert "
        "return at τ = 15 and stays above BC), so there is no paper column here.",
        "",
        *sect,
    ]


@register_section("table2")
def _table2_section(ctx: ReportContext) -> list[str]:
    """Table 2: groups evaluated in a variant, beside the paper's Table 2 (start shift)."""

    def table(
        env: str, variant: str, rs: list[dict[str, Any]], agg: _Agg, m: Any, refs: Any
    ) -> list[str]:
        if variant == paper.TABLE2_VARIANT and env == paper.TABLE2_ENV:
            return _table2(agg, _algo_of(rs))
        return _plain_table(agg)

    sect = _paper_subsections(ctx, "table2", "table2", table)
    if not sect:
        return []
    return ["## Table 2: LunarLander with the start moved to the top-left corner", "", *sect]


@register_section("ablations")
def _ablations_section(ctx: ReportContext) -> list[str]:
    """Appendix H style: one plot and table per ablation experiment."""

    def table(
        env: str, variant: str, rs: list[dict[str, Any]], agg: _Agg, m: Any, refs: Any
    ) -> list[str]:
        return _plain_table(agg)

    sect = _paper_subsections(ctx, "ablations", "ablation", table)
    if not sect:
        return []
    return [
        "## Ablations (Appendix H)",
        "",
        "The paper's ablation figures give no readable numbers, so there is no paper column.",
        "",
        *sect,
    ]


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
    lines.append("")
    lines += _experiment_times(latest)
    lines += _longest_cells(latest)
    lines += _sweep_log(sweeps)
    return lines


def cells_cost(rows: list[dict[str, Any]]) -> float:
    """What these finished runs cost in worker seconds, summed cell by cell.

    ``run_wall_s`` is measured in the invocation that finished a run: its share of its
    batch's training there, its evaluation and its bookkeeping. ``train_wall_s`` is the
    fit's own training time, over every invocation, since a resumed fit adds the time its
    checkpoint recorded. A cell (experiment, environment, variant, τ, label) trained in one
    invocation costs the sum of its ``run_wall_s``, which includes the rest; one that
    resumed a checkpoint costs more, by the earlier invocations' training, and then the sum
    of ``train_wall_s + eval_wall_s`` is the larger. So a cell costs the larger of the two
    sums. (Per run the comparison would overcount: a batch split into sub-models charges
    each run the batch's mean share, while a run's ``train_wall_s`` is its sub-model's.)
    Training done after a task's last checkpoint and lost with an interrupted invocation is
    counted nowhere: at most ``checkpoint_every`` updates per interruption.
    """
    cells: dict[tuple[Any, ...], list[dict[str, Any]]] = defaultdict(list)
    for r in rows:
        cells[_cell_key(r)].append(r)
    total = 0.0
    for rs in cells.values():
        run = sum(float(r["run_wall_s"]) for r in rs)
        trained = sum(
            float(r.get("train_wall_s", 0.0)) + float(r.get("eval_wall_s", 0.0)) for r in rs
        )
        total += max(run, trained)
    return total


def _experiment_times(latest: list[dict[str, Any]]) -> list[str]:
    """Per experiment: what its runs cost in worker seconds (a batched run is charged its
    share of the batch's training plus its own evaluation; a run that resumed a checkpoint
    is charged its training over every invocation, see :func:`cells_cost`), and when its rows
    landed; then the same cost per algorithm, training and evaluation apart, which is what
    an estimate of the rest of a sweep multiplies."""
    timed = [r for r in latest if "run_wall_s" in r]
    if not timed:
        return []
    by_exp: dict[str, list[dict[str, Any]]] = defaultdict(list)
    by_algo: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for r in timed:
        by_exp[r["experiment"]].append(r)
        by_algo[r.get("algorithm", "?")].append(r)
    lines = [
        "### Wall time per experiment",
        "",
        "Worker seconds summed over the runs (one worker process runs one task at a time, so "
        "with W workers the elapsed time is about the total divided by W); the evaluation part "
        "is included in the total. A run that resumed a checkpoint is charged its training in "
        "every invocation that trained it (as far as its last checkpoint recorded), not only in "
        "the one that finished it. First and last are the times the experiment's first and last "
        "rows landed.",
        "",
        "| experiment | runs | total (s) | evaluation (s) | per run (s) | first row | last row |",
        "|---|---|---|---|---|---|---|",
    ]

    def cost(rs: list[dict[str, Any]]) -> tuple[float, float]:
        """Worker seconds of these runs in all, and of their evaluation."""
        return cells_cost(rs), sum(float(r.get("eval_wall_s", 0.0)) for r in rs)

    for exp in sorted(by_exp, key=lambda e: min(r.get("finished_at", "") for r in by_exp[e])):
        rs = by_exp[exp]
        total, ev = cost(rs)
        stamps = sorted(r["finished_at"] for r in rs if r.get("finished_at"))
        first, last = (stamps[0], stamps[-1]) if stamps else ("-", "-")
        lines.append(
            f"| {exp} | {len(rs)} | {total:.0f} | {ev:.0f} | {total / len(rs):.1f} | {first} | {last} |"
        )
    lines += [
        "",
        "### Wall time per algorithm",
        "",
        "The same worker seconds by algorithm over every experiment, per run: the rest of a run "
        "after its evaluation is its share of the (batched) training. Evaluation episodes differ "
        "between experiments (300, or 100 for the explain candidates).",
        "",
        "| algorithm | runs | total (s) | training per run (s) | evaluation per run (s) |",
        "|---|---|---|---|---|",
    ]
    for algo in sorted(by_algo):
        rs = by_algo[algo]
        total, ev = cost(rs)
        lines.append(
            f"| {algo} | {len(rs)} | {total:.0f} | {(total - ev) / len(rs):.1f} | {ev / len(rs):.1f} |"
        )
    lines.append("")
    return lines


LONG_CELL_S = 1800.0
"""A cell whose runs trained this many worker seconds or more, summed, gets a row in the
report's table of the longest cells."""


def _longest_cells(latest: list[dict[str, Any]]) -> list[str]:
    """The cells (experiment, environment, variant, τ, label) whose training took at least
    :data:`LONG_CELL_S` worker seconds, in the order their last rows landed: their size,
    their budget and their cost per update. A batched run records its share of the batch's
    training, and a run resumed from a checkpoint the training of every session, so the sum
    over a cell's runs is what training the cell cost. Divided by the updates of one run, it
    is the cell's cost per update: one batched update of all its runs."""
    cells: dict[tuple[Any, ...], list[dict[str, Any]]] = defaultdict(list)
    for r in latest:
        if r.get("status") == "ok" and "train_wall_s" in r:
            cells[_cell_key(r)].append(r)
    trained = {key: sum(float(r["train_wall_s"]) for r in rs) for key, rs in cells.items()}
    long = [(key, rs) for key, rs in cells.items() if trained[key] >= LONG_CELL_S]
    if not long:
        return []
    long.sort(key=lambda kr: max(r.get("finished_at", "") for r in kr[1]))
    lines = [
        "### The longest cells",
        "",
        f"Every cell whose runs trained for {LONG_CELL_S:.0f} worker seconds or more in all, in "
        "the order their last rows landed. Training is summed over the cell's runs: a batched "
        "run records its share of the batch, and a run resumed from a checkpoint the training "
        "of every session it took. Per update is that sum over one run's updates, the cost of "
        "one update of the cell's runs together.",
        "",
        "| last row | experiment | environment | τ | algorithm | runs | transitions | updates "
        "| training (s) | per update (ms) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for key, rs in long:
        exp, env, variant, tau, label = key
        train = trained[key]
        sizes = sorted(int(r["n_transitions"]) for r in rs if "n_transitions" in r)
        size = (
            "-"
            if not sizes
            else f"{sizes[0]:,}"
            if sizes[0] == sizes[-1]
            else f"{sizes[0]:,}–{sizes[-1]:,}"
        )
        steps = {(r.get("algo_config") or {}).get("steps") for r in rs}
        n_steps = steps.pop() if len(steps) == 1 else None
        per = f"{1000 * train / n_steps:.1f}" if isinstance(n_steps, int) and n_steps > 0 else "-"
        env_col = env if variant == "normal" else f"{env} ({variant})"
        lines.append(
            f"| {max(r.get('finished_at', '-') for r in rs)} | {exp} | {env_col} | {tau} | {label} "
            f"| {len(rs)} | {size} | {f'{n_steps:,}' if isinstance(n_steps, int) else '-'} "
            f"| {train:.0f} | {per} |"
        )
    lines.append("")
    return lines


def _sweep_log(sweeps: list[dict[str, Any]]) -> list[str]:
    """Every invocation of the sweep, as its ``sweep`` row recorded it: when it started,
    how long it ran, on what, what it finished, whether it was interrupted, and the
    ``--only`` filters it ran with."""
    if not sweeps:
        return []
    lines = [
        "### Sweep invocations",
        "",
        "One row per `ckil bench` invocation on this results file, from its `sweep` row. Runs "
        "are those it finished; an interrupted invocation's unfinished tasks resumed in a later "
        "one (from their checkpoints where they had them).",
        "",
        "| started | wall (s) | runner | runs finished | interrupted | `--only` |",
        "|---|---|---|---|---|---|",
    ]
    for s in sorted(sweeps, key=lambda s: s.get("started", "")):
        only = s.get("only") or {}
        filters = " ".join(f"{k}={','.join(map(str, v))}" for k, v in sorted(only.items())) or "-"
        lines.append(
            f"| {s.get('started', '-')} | {float(s.get('wall_s', 0.0)):.0f} "
            f"| {s.get('runner', '?')} × {s.get('workers', '?')} | {s.get('runs_done', '-')} "
            f"| {'yes' if s.get('interrupted') else 'no'} | {filters} |"
        )
    lines.append("")
    return lines
