"""The statistics section of a benchmark report, and the "explain the paper" table.

``stats_section(rows, out_dir, rng)`` turns result rows into normalised scores
(:mod:`ckil.bench.stats` defines the estimators), draws three figures per group of runs
(aggregate IQM and mean against τ, performance profiles, probability of improvement) with
the paper's values beside ours, and returns the markdown that shows them, with tables of
every estimate and its 95% CI and of the paired differences against BC per cell.

``explain_section(rows)`` finds, for each method's curve in the paper's Figure 1, which of
our configurations comes closest (max |difference| of mean return over the τ both have).

Choices made here (the paper does not say)
------------------------------------------
* A *group* is one (results file, experiment, variant, data) combination; its
  environments are the tasks. The paper's values are drawn only for normal-variant groups
  on the paper's Figure 1 environments.
* The paper reports one mean per (environment, τ, method). Its normalised value uses its
  own expert and random levels (``paper.LEVELS``); its "aggregate" is the mean over
  environments of those means (what IQM and mean both reduce to with one value per task);
  its "profile" is the fraction of environments whose mean exceeds the threshold; its
  "probability of improvement" is the fraction of environments where CKIL's mean is above
  the baseline's (ties one half). They are drawn as hollow markers / dashed lines. For the
  LunarLander start shift the paper's values are its Table 2 means, normalised with its
  Figure 1 levels (Table 2 states none).
* A cell (environment, τ, method) with fewer than ``PROTOCOL_REPEATS`` finished repeats or
  fewer than ``PROTOCOL_EPISODES`` evaluation episodes is marked incomplete, never hidden.
  Failed runs carry no score; they are counted and make their cell incomplete.
* Paired differences are in return units (the environment's own scale), pairs matched on
  the drawn data (data seed and drawn pool episodes); a run without a partner is counted
  but not used.
* Every estimate resamples with its own generator (:class:`Streams`), seeded by one draw
  from the caller's generator and by what it estimates. Rows that land in other cells
  leave its interval unchanged, so the reports of a sweep in progress differ only where
  their runs differ.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
from collections import defaultdict
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ckil.bench import paper
from ckil.bench import stats as st
from ckil.bench.config import derive_seed
from ckil.bench.store import read_rows
from ckil.errors import FormatError, NotResultsFileError
from ckil.fileio import save_figure
from ckil.plotting import pyplot, save_and_close

__all__ = [
    "PROTOCOL_EPISODES",
    "PROTOCOL_REPEATS",
    "AdvantageRow",
    "ExplainRow",
    "RunScore",
    "Streams",
    "advantage_rows",
    "advantage_section",
    "completeness_note",
    "explain_paper",
    "explain_section",
    "load_result_rows",
    "normal_levels",
    "run_scores",
    "stats_section",
]

PROTOCOL_REPEATS = 10
PROTOCOL_EPISODES = 300


@dataclass(frozen=True)
class RunScore:
    """One finished (or failed) run, reduced to what the statistics need."""

    source: str
    experiment: str
    env_id: str
    variant: str
    tau: int
    label: str
    algorithm: str
    repeat: int
    data: str  # "full" or "every 20th transition"
    expert: str  # the pool's expert ("zoo", "heuristic", ...)
    config: str  # a readable description of the configuration
    draw: tuple[Any, ...]  # identifies the drawn training data (pairs runs of one draw)
    ret: float  # mean evaluation return (NaN for a failed run)
    score: float | None  # normalised score, None without reference levels or if failed
    n_episodes: int
    ok: bool
    ablation: bool = False  # a row of an ablation grid (one hyperparameter varied)


# ------------------------------------------------------------------------ reading rows
def load_result_rows(path: str | Path) -> list[dict[str, Any]]:
    """Rows of a results file: a ``ckil bench`` store (read by the store), or a JSONL file
    of the older ``benchmarks/ckil_study.py`` format, converted to run rows."""
    try:
        return read_rows(path)
    except NotResultsFileError:
        return _study_rows(Path(path))


def _study_rows(path: Path) -> list[dict[str, Any]]:
    """The CKIL study's rows (``env``, ``tau``, ``stride``, ``seed``, ``variant``, ...) as
    run rows. The study drew one training set per (env, τ, stride, seed) and trained every
    variant on it, so (seed, drawn episodes) pairs its runs."""
    need = ("env", "tau", "stride", "seed", "variant", "expert", "episodes", "config", "mean")
    out: list[dict[str, Any]] = []
    for n, text in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        if not text.strip():
            continue
        try:
            r = json.loads(text)
        except json.JSONDecodeError:
            raise FormatError(f"{path}: line {n} is not a JSON object") from None
        if not isinstance(r, dict) or any(k not in r for k in need):
            raise FormatError(f"{path}: line {n} is neither a ckil results row nor a study row")
        algo = "bc" if r["variant"].startswith("bc") else r["variant"].split("_")[0]
        out.append(
            {
                "type": "run",
                "status": "ok",
                # one experiment per data set-up, as a bench profile names them
                "experiment": "ckil_study"
                + ("" if int(r["stride"]) == 1 else f"_every{int(r['stride'])}"),
                "config_name": path.stem,
                "env_id": r["env"],
                "variant": "normal",
                "tau": int(r["tau"]),
                "repeat": int(r["seed"]),
                "label": r["variant"],
                "algorithm": algo,
                "pool": {"expert": r["expert"]},
                "subsample": {"stride": int(r["stride"]), "offset": 0},
                "seeds": {"data": ["study", r["seed"]]},
                "episodes": r["episodes"],
                "algo_config": r["config"],
                "eval": {"mean": float(r["mean"]), "n_episodes": int(r["eval_episodes"])},
            }
        )
    return out


def _ordinal(k: int) -> str:
    suffix = "th" if 10 <= k % 100 <= 20 else {1: "st", 2: "nd", 3: "rd"}.get(k % 10, "th")
    return f"{k}{suffix}"


def _data(row: dict[str, Any]) -> str:
    sub = row.get("subsample") or {"stride": 1, "offset": 0}
    if int(sub["stride"]) == 1:
        return "full"
    off = sub.get("offset", 0)
    return f"every {_ordinal(int(sub['stride']))} transition" + (
        f" (offset {off})" if off not in (0, None) else ""
    )


def _default_steps(algorithm: str) -> int | None:
    try:
        from ckil.algorithms import get_learner_class

        steps = getattr(get_learner_class(algorithm).Config(), "steps", None)
    except Exception:  # an algorithm this ckil does not know: no default to compare with
        return None
    return int(steps) if isinstance(steps, int) else None


def _config(row: dict[str, Any], source: str) -> str:
    cfg = row.get("algo_config") or {}
    parts = [f"`{row['label']}`", _data(row)]
    norm = cfg.get("normalize_obs", cfg.get("standardize"))
    if norm is not None:
        parts.append("normalised inputs" if norm else "raw inputs")
    steps = cfg.get("steps")
    if isinstance(steps, int):
        ref = _default_steps(row["algorithm"])
        if ref is not None and steps < ref:
            parts.append(f"reduced budget ({steps} of {ref} updates)")
        else:
            parts.append(f"{steps} updates")
    expert = (row.get("pool") or {}).get("expert")
    if expert:
        parts.append(f"{expert} expert")
    return " · ".join(parts) + f" [{source}]"


def reference_levels(
    rows: Iterable[dict[str, Any]],
) -> dict[tuple[str, str, str], tuple[float, float]]:
    """(env_id, variant, pool) -> (expert mean, random mean) of the last reference row."""
    out: dict[tuple[str, str, str], tuple[float, float]] = {}
    for r in rows:
        if r.get("type") == "reference":
            key = (r["env_id"], r["variant"], json.dumps(r["pool"], sort_keys=True))
            out[key] = (float(r["expert"]["mean"]), float(r["random"]["mean"]))
    return out


def run_scores(rows: Sequence[dict[str, Any]], source: str = "results") -> list[RunScore]:
    """Every run row as a :class:`RunScore`, normalised with its reference row's levels.

    ``rows`` must hold each run key at most once (a report passes its latest rows)."""
    levels = reference_levels(rows)
    seen: set[tuple[Any, ...]] = set()
    out = []
    for r in rows:
        if r.get("type") != "run":
            continue
        key = (
            r["experiment"],
            r["env_id"],
            r["variant"],
            r["tau"],
            r["label"],
            r["repeat"],
            json.dumps(r.get("subsample"), sort_keys=True),
        )
        if key in seen:
            raise ValueError(f"{source}: run {key} appears twice; pass the latest row of each run")
        seen.add(key)
        ok = r.get("status", "ok") == "ok"
        ret = float(r["eval"]["mean"]) if ok else math.nan
        lv = levels.get((r["env_id"], r["variant"], json.dumps(r.get("pool"), sort_keys=True)))
        score = None
        if ok and lv is not None and lv[0] != lv[1]:
            score = (ret - lv[1]) / (lv[0] - lv[1])
        seeds = r.get("seeds") or {}
        draw = (json.dumps(seeds.get("data")), tuple(r.get("episodes") or ()))
        out.append(
            RunScore(
                source=source,
                experiment=r["experiment"],
                env_id=r["env_id"],
                variant=r["variant"],
                tau=int(r["tau"]),
                label=r["label"],
                algorithm=r["algorithm"],
                repeat=int(r["repeat"]),
                data=_data(r),
                expert=str((r.get("pool") or {}).get("expert", "")),
                config=_config(r, source),
                draw=draw,
                ret=ret,
                score=score,
                n_episodes=int(r["eval"]["n_episodes"]) if ok else 0,
                ok=ok,
                ablation=bool(r.get("ablation")),
            )
        )
    return out


# ----------------------------------------------------------------------- helpers
def _is_ckil(algorithm: str) -> bool:
    return algorithm.startswith("ckil")


def _paper_value(variant: str, env: str, col: str, tau: int) -> float | None:
    """The paper's mean return: Figure 1 (normal variant) or Table 2 (LunarLander start
    shift), or None where the paper has no number."""
    if variant == "normal":
        return paper.FIGURE1.get(env, {}).get(col, {}).get(tau)
    if variant == "start_shift" and env == "LunarLander-v3":
        t2 = paper.TABLE2.get(col, {}).get(tau)
        return None if t2 is None else t2[0]
    return None


def _paper_norm(variant: str, env: str, col: str, tau: int) -> float | None:
    v = _paper_value(variant, env, col, tau)
    if v is None or env not in paper.LEVELS:
        return None
    expert, random = paper.LEVELS[env]
    return (v - random) / (expert - random)


def _status(n: int, eps: int, failed: int = 0) -> str:
    bits = []
    if n < PROTOCOL_REPEATS:
        bits.append(f"{n}/{PROTOCOL_REPEATS} repeats")
    if eps < PROTOCOL_EPISODES:
        bits.append(f"{eps}/{PROTOCOL_EPISODES} episodes")
    if failed:
        bits.append(f"{failed} failed")
    return "complete" if not bits else "**incomplete** (" + ", ".join(bits) + ")"


def _slug(s: str) -> str:
    return re.sub(r"[^A-Za-z0-9]+", "_", s).strip("_").lower()


def _fmt(x: float | None, nd: int = 2) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{nd}f}"


@dataclass
class _Group:
    """The runs of one (source, experiment, variant, data) with their scores."""

    name: str
    title: str
    variant: str
    envs: list[str]
    labels: list[str]
    algo_of: dict[str, str]
    taus: list[int]
    cells: dict[tuple[str, int, str], list[RunScore]] = field(default_factory=dict)
    paper_overlay: bool = False

    def scores(self, env: str, tau: int, label: str) -> np.ndarray:
        return np.array(
            [r.score for r in self.cells.get((env, tau, label), []) if r.score is not None]
        )

    def tasks(self, tau: int, label: str, envs: Sequence[str] | None = None) -> list[np.ndarray]:
        return [s for e in (envs or self.envs) if (s := self.scores(e, tau, label)).size]

    def envs_with(self, tau: int, label: str) -> list[str]:
        return [e for e in self.envs if self.scores(e, tau, label).size]

    def cell_status(self, env: str, tau: int, label: str) -> str:
        rs = self.cells.get((env, tau, label), [])
        ok = [r for r in rs if r.ok]
        eps = min((r.n_episodes for r in ok), default=0)
        return _status(len(ok), eps, len(rs) - len(ok))

    def complete(self, tau: int, label: str, envs: Sequence[str]) -> bool:
        return all(self.cell_status(e, tau, label) == "complete" for e in envs)


def _groups(runs: Sequence[RunScore]) -> list[_Group]:
    by: dict[tuple[str, str, str, str], list[RunScore]] = defaultdict(list)
    for r in runs:
        by[(r.source, r.experiment, r.variant, r.data)].append(r)
    out = []
    for (source, exp, variant, data), rs in sorted(by.items()):
        if not any(r.score is not None for r in rs):
            continue  # no reference levels: nothing to normalise
        envs = sorted({r.env_id for r in rs})
        algo_of = {r.label: r.algorithm for r in rs}
        order = {c: i for i, c in enumerate(paper.FIGURE1["CartPole-v1"])}
        labels = sorted(
            algo_of,
            key=lambda lb: (
                not _is_ckil(algo_of[lb]),
                order.get(paper.paper_column(algo_of[lb]) or "", 99),
                lb,
            ),
        )
        name = _slug(f"{source}_{exp}" + ("" if variant == "normal" else f"_{variant}"))
        if data != "full":
            name += "_" + _slug(data)
        g = _Group(
            name=name,
            title=f"{exp} · {variant} · {data} data",
            variant=variant,
            envs=envs,
            labels=labels,
            algo_of=algo_of,
            taus=sorted({r.tau for r in rs}),
            paper_overlay=(variant == "normal" and all(e in paper.FIGURE1 for e in envs))
            or (variant == "start_shift" and envs == ["LunarLander-v3"]),
        )
        for r in rs:
            g.cells.setdefault((r.env_id, r.tau, r.label), []).append(r)
        out.append(g)
    return out


def _colors(labels: Sequence[str]) -> dict[str, Any]:
    cmap = pyplot().get_cmap("tab10")
    return {lb: cmap(i % 10) for i, lb in enumerate(labels)}


def _paper_cols(g: _Group) -> dict[str, str]:
    if not g.paper_overlay:
        return {}
    return {lb: c for lb in g.labels if (c := paper.paper_column(g.algo_of[lb]) or "")}


# ----------------------------------------------------------------- bootstrap streams
class Streams:
    """One bootstrap generator per estimate, keyed by what it estimates.

    ``Streams(rng)`` takes one draw from ``rng`` as its base seed. ``streams(*key)`` is then
    a fresh generator for the key: the group, the statistic and its cell (τ, labels,
    environment). The same key always gives the same generator, whatever else the section
    estimates, so an interval moves only when its own runs change.
    """

    def __init__(self, rng: np.random.Generator) -> None:
        if not isinstance(rng, np.random.Generator):
            raise TypeError("rng must be a numpy.random.Generator (np.random.default_rng(seed))")
        self.base = int(rng.integers(2**62))

    def __call__(self, *key: str | int) -> np.random.Generator:
        return np.random.default_rng([self.base, derive_seed(*key)])


# --------------------------------------------------------------------- aggregates
def _aggregates(
    g: _Group, streams: Streams, reps: int
) -> dict[tuple[int, str], tuple[st.Estimate, st.Estimate, list[str]]]:
    out = {}
    for tau in g.taus:
        for lb in g.labels:
            envs = g.envs_with(tau, lb)
            if not envs:
                continue
            t = g.tasks(tau, lb)
            out[(tau, lb)] = (
                st.iqm(t, streams(g.name, "iqm", tau, lb), reps),
                st.aggregate_mean(t, streams(g.name, "mean", tau, lb), reps),
                envs,
            )
    return out


def _paper_norms(g: _Group, envs: Sequence[str], col: str, tau: int) -> list[float] | None:
    """The paper's normalised values on ``envs``, or None if one is missing."""
    vals = [_paper_norm(g.variant, e, col, tau) for e in envs]
    return [v for v in vals if v is not None] if vals and None not in vals else None


def _paper_aggregate(g: _Group, envs: Sequence[str], col: str, tau: int) -> float | None:
    vals = _paper_norms(g, envs, col, tau)
    return None if vals is None else float(np.mean(vals))


def _plot_aggregate(g: _Group, agg: dict[Any, Any], path: Path) -> None:
    plt = pyplot()
    colors = _colors(g.labels)
    pcols = _paper_cols(g)
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.6), sharey=True)
    for k, (ax, what) in enumerate(zip(axes, ("IQM", "mean"))):
        drawn: set[str] = set()
        for lb in g.labels:
            pts = [(tau, agg[(tau, lb)][k]) for tau in g.taus if (tau, lb) in agg]
            if not pts:
                continue
            x = np.array([p[0] for p in pts])
            m = np.array([p[1].point for p in pts])
            lo = np.array([p[1].lo for p in pts])
            hi = np.array([p[1].hi for p in pts])
            ax.plot(x, m, marker="o", ms=4, color=colors[lb], label=f"{lb} (ours)")
            ax.fill_between(x, lo, hi, color=colors[lb], alpha=0.18, linewidth=0)
            col = pcols.get(lb)
            if col and col not in drawn:
                drawn.add(col)
                envs = sorted({e for tau in x for e in agg[(int(tau), lb)][2]})
                pv = [_paper_aggregate(g, envs, col, int(tau)) for tau in x]
                px = [t for t, v in zip(x, pv) if v is not None]
                py = [v for v in pv if v is not None]
                if py:
                    ax.plot(
                        px,
                        py,
                        ls="--",
                        marker="s",
                        mfc="none",
                        color=colors[lb],
                        lw=1.0,
                        label=f"{col} (paper)",
                    )
        ax.axhline(1.0, ls=":", color="black", lw=1)
        ax.axhline(0.0, ls=":", color="gray", lw=1)
        ax.set_xticks(g.taus)
        ax.set_xlabel("expert trajectories in the training set (τ)")
        ax.set_title(f"{what} of normalised score · band: 95% stratified-bootstrap CI", fontsize=10)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("normalised score\n(0 = random, 1 = expert)")
    axes[1].legend(fontsize=8, loc="center left", bbox_to_anchor=(1.01, 0.5), framealpha=0.85)
    fig.suptitle(f"{g.title} · tasks: {', '.join(g.envs)}", fontsize=10)
    save_and_close(fig, path, dpi=110)


# ------------------------------------------------------------------------ profiles
def _thresholds(g: _Group) -> np.ndarray:
    allv = np.concatenate([g.scores(*k) for k in g.cells] + [np.zeros(1)])
    lo = max(-1.0, min(0.0, float(allv.min())))
    hi = max(1.05, float(allv.max()) + 0.05)
    return np.linspace(lo, hi, 121)


def _plot_profiles(g: _Group, streams: Streams, reps: int, path: Path) -> None:
    plt = pyplot()
    colors = _colors(g.labels)
    pcols = _paper_cols(g)
    thr = _thresholds(g)
    fig, axes = plt.subplots(1, len(g.taus), figsize=(3.2 * len(g.taus) + 1.8, 3.6), sharey=True)
    axes = np.atleast_1d(axes)
    for ax, tau in zip(axes, g.taus):
        drawn: set[str] = set()
        for lb in g.labels:
            t = g.tasks(tau, lb)
            if not t:
                continue
            p, lo, hi = st.performance_profile(t, thr, streams(g.name, "profile", tau, lb), reps)
            ax.plot(thr, p, color=colors[lb], lw=1.4, label=f"{lb} (ours)")
            ax.fill_between(thr, lo, hi, color=colors[lb], alpha=0.15, linewidth=0)
            col = pcols.get(lb)
            if col and col not in drawn:
                drawn.add(col)
                envs = g.envs_with(tau, lb)
                pv = _paper_norms(g, envs, col, tau)
                if pv is not None:
                    pp = np.mean(np.array(pv)[None, :] > thr[:, None], axis=1)
                    ax.step(
                        thr,
                        pp,
                        where="post",
                        ls="--",
                        lw=1.0,
                        color=colors[lb],
                        label=f"{col} (paper, per-env means)",
                    )
        ax.set_title(f"τ = {tau}", fontsize=10)
        ax.set_xlabel("normalised score threshold t")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("fraction of runs with score > t")
    handles, labels = axes[0].get_legend_handles_labels()
    for ax in axes[1:]:
        for h, lab in zip(*ax.get_legend_handles_labels()):
            if lab not in labels:
                handles.append(h)
                labels.append(lab)
    fig.legend(handles, labels, fontsize=7, loc="center right", framealpha=0.85)
    fig.suptitle(f"Performance profiles · {g.title} · band: 95% CI", fontsize=10)
    fig.tight_layout(rect=(0, 0, 1 - 1.9 / (3.2 * len(g.taus) + 1.8), 1))
    try:
        save_figure(fig, path, dpi=110)
    finally:
        plt.close(fig)


# -------------------------------------------------------- probability of improvement
def _pairs(g: _Group) -> list[tuple[str, str]]:
    ck = [lb for lb in g.labels if _is_ckil(g.algo_of[lb])]
    base = [lb for lb in g.labels if not _is_ckil(g.algo_of[lb])]
    return [(x, y) for x in ck for y in base]


def _poi(
    g: _Group, streams: Streams, reps: int
) -> dict[tuple[int, str, str], tuple[st.Estimate, list[str], float | None]]:
    out = {}
    pcols = _paper_cols(g)
    for tau in g.taus:
        for x, y in _pairs(g):
            envs = [e for e in g.envs_with(tau, x) if e in g.envs_with(tau, y)]
            if not envs:
                continue
            est = st.probability_of_improvement(
                g.tasks(tau, x, envs),
                g.tasks(tau, y, envs),
                streams(g.name, "poi", tau, x, y),
                reps,
            )
            pv = None
            cx, cy = pcols.get(x), pcols.get(y)
            if cx and cy:
                px, py = _paper_norms(g, envs, cx, tau), _paper_norms(g, envs, cy, tau)
                if px is not None and py is not None:
                    pv = float(np.mean([(a > b) + 0.5 * (a == b) for a, b in zip(px, py)]))
            out[(tau, x, y)] = (est, envs, pv)
    return out


def _plot_poi(g: _Group, poi: dict[Any, Any], path: Path) -> None:
    plt = pyplot()
    pairs = _pairs(g)
    colors = _colors(g.labels)
    fig, axes = plt.subplots(
        1, len(g.taus), figsize=(2.8 * len(g.taus) + 2.5, 0.45 * len(pairs) + 1.6), sharey=True
    )
    axes = np.atleast_1d(axes)
    ys = np.arange(len(pairs))[::-1]
    for ax, tau in zip(axes, g.taus):
        for yv, (x, y) in zip(ys, pairs):
            if (tau, x, y) not in poi:
                continue
            est, _, pv = poi[(tau, x, y)]
            ax.barh(yv, est.hi - est.lo, left=est.lo, height=0.55, color=colors[y], alpha=0.55)
            ax.plot([est.point], [yv], "|", color="black", ms=14, mew=2)
            if pv is not None:
                ax.plot([pv], [yv], "D", mfc="none", color="black", ms=6)
        ax.axvline(0.5, ls="--", color="gray", lw=1)
        ax.set_xlim(-0.02, 1.02)
        ax.set_title(f"τ = {tau}", fontsize=10)
        ax.set_xlabel("P(X > Y)")
        ax.grid(alpha=0.3, axis="x")
    axes[0].set_yticks(ys)
    axes[0].set_yticklabels([f"{x} > {y}" for x, y in pairs], fontsize=8)
    fig.suptitle(
        f"Probability of improvement · {g.title} · bar: 95% CI, tick: ours, ◇: paper "
        "(fraction of environments where its CKIL mean is higher)",
        fontsize=9,
    )
    save_and_close(fig, path, dpi=110)


# ----------------------------------------------------------------- paired differences
def _paired(
    g: _Group, streams: Streams, reps: int
) -> list[tuple[str, int, str, str, st.Estimate | None, int, int, str, float | None]]:
    bcs = [lb for lb in g.labels if g.algo_of[lb] == "bc"]
    if not bcs:
        return []
    bc = "bc" if "bc" in bcs else bcs[0]
    out = []
    pcols = _paper_cols(g)
    for env in g.envs:
        for tau in g.taus:
            ref = {r.draw: r for r in g.cells.get((env, tau, bc), []) if r.ok}
            for lb in g.labels:
                if lb == bc or (env, tau, lb) not in g.cells:
                    continue
                mine = [r for r in g.cells[(env, tau, lb)] if r.ok]
                pairs = [(r.ret, ref[r.draw].ret) for r in mine if r.draw in ref]
                unpaired = len(mine) - len(pairs)
                est = None
                if pairs:
                    a = np.array(pairs)
                    key = (g.name, "paired", env, tau, lb, bc)
                    est = st.paired_difference(a[:, 0], a[:, 1], streams(*key), reps)
                pd = None
                cx, cb = pcols.get(lb), pcols.get(bc)
                if cx and cb:
                    vx = _paper_value(g.variant, env, cx, tau)
                    vb = _paper_value(g.variant, env, cb, tau)
                    pd = None if vx is None or vb is None else vx - vb
                status = _status(
                    len(pairs),
                    min(
                        [r.n_episodes for r in mine] + [r.n_episodes for r in ref.values()],
                        default=0,
                    ),
                )
                out.append((env, tau, lb, bc, est, len(pairs), unpaired, status, pd))
    return out


# ------------------------------------------------------------------------ the section
_READ_ME = (
    "Scores are normalised per environment, (return − random) / (expert − random), with the "
    "levels of each environment's reference row. **IQM**: mean of the middle 50% of all runs "
    "of all environments pooled; **mean**: mean over environments of each environment's mean; "
    "**performance profile**: fraction of runs whose score exceeds a threshold; "
    "**P(X > Y)**: probability that a random run of X beats a random run of Y on the same "
    "environment (ties ½), averaged over environments. Intervals: 95% percentile intervals of "
    "a stratified bootstrap (runs resampled with replacement within each environment). "
    "docs/benchmark.md explains how to read them."
)


def stats_section(
    rows: Sequence[dict[str, Any]],
    out_dir: str | Path,
    rng: np.random.Generator,
    reps: int = 2000,
    source: str = "results",
    heading: str = "##",
) -> tuple[str, list[str]]:
    """Markdown of the statistics section and the names of the figures written to
    ``out_dir``. ``rows``: reference rows and each run's latest row."""
    streams = Streams(rng)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    runs = run_scores(rows, source)
    groups = _groups(runs)
    h, hh = heading, heading + "#"
    md = [f"{h} Statistics: normalised scores, IQM, bootstrap CIs", ""]
    figures: list[str] = []
    if not groups:
        md += ["No group of runs has reference levels to normalise with.", ""]
        return "\n".join(md), figures
    md += [_READ_ME, "", *_completeness(runs), "", *_levels_table(rows, groups), ""]
    md += [
        f"Bootstrap: {reps} resamples per estimate, each estimate from its own generator "
        "keyed by its cell (runs added to other cells leave its interval unchanged).",
        "",
    ]
    for g in groups:
        md += [f"{hh} {g.title}", "", f"Tasks: {', '.join(g.envs)}.", ""]
        agg = _aggregates(g, streams, reps)
        p1 = f"stats_{g.name}_aggregate.png"
        _plot_aggregate(g, agg, out / p1)
        p2 = f"stats_{g.name}_profiles.png"
        _plot_profiles(g, streams, reps, out / p2)
        figures += [p1, p2]
        md += [f"![{p1}]({p1})", "", *_aggregate_table(g, agg), "", f"![{p2}]({p2})", ""]
        poi = _poi(g, streams, reps)
        if poi:
            p3 = f"stats_{g.name}_poi.png"
            _plot_poi(g, poi, out / p3)
            figures.append(p3)
            md += [f"![{p3}]({p3})", "", *_poi_table(g, poi), "", *_verdict(poi), ""]
        paired = _paired(g, streams, reps)
        if paired:
            md += [*_paired_table(paired), ""]
    return "\n".join(md), figures


def completeness_note(
    rows: Sequence[dict[str, Any]],
    source: str = "results",
    plan: dict[str, Any] | None = None,
    config_name: str = "",
) -> str:
    """One paragraph: whether every cell has the protocol's repeats and episodes; with the
    sweep's ``plan`` (its last ``sweep`` row's, :func:`ckil.bench.config.plan_cells`), also
    how many planned runs are finished and which planned cells were never started."""
    runs = run_scores(rows, source)
    lines = _plan_progress(runs, plan, config_name) if plan else []
    return "\n".join([*lines, *_completeness(runs)])


def _plan_progress(
    runs: Sequence[RunScore], plan: dict[str, Any], config_name: str = ""
) -> list[str]:
    try:
        fields = list(plan["fields"])
        cells = [dict(zip(fields, c, strict=True)) for c in plan["cells"]]
    except (KeyError, TypeError, ValueError) as e:
        raise FormatError(f"the sweep row's plan is malformed ({e})") from None
    done: dict[tuple[Any, ...], int] = defaultdict(int)
    for r in runs:
        if r.ok:
            done[(r.experiment, r.env_id, r.variant, r.data, r.tau, r.label)] += 1
    total = finished = n_full = n_short = 0
    missing: dict[tuple[str, str, str], list[tuple[str, int]]] = defaultdict(list)
    for c in cells:
        data = _data({"subsample": {"stride": c["stride"], "offset": c["offset"]}})
        key = (c["experiment"], c["env_id"], c["variant"], data, int(c["tau"]), c["label"])
        want, have = int(c["repeats"]), done.get(key, 0)
        total += want
        finished += min(have, want)
        if have >= want:
            n_full += 1
        elif have:
            n_short += 1
        else:
            env = c["env_id"] + ("" if c["variant"] == "normal" else f" ({c['variant']})")
            missing[(c["experiment"], data, c["label"])].append((env, int(c["tau"])))
    n_missing = len(cells) - n_full - n_short
    name = f" `{config_name}`" if config_name else ""
    lines = [
        f"**Progress against the sweep's plan** (config{name}, as its last `ckil bench` "
        f"recorded it): {finished:,} of {total:,} planned runs finished "
        f"({100 * finished / max(total, 1):.1f} %); of {len(cells):,} planned cells "
        f"(experiment × data × environment × τ × method), {n_full:,} have all their planned "
        f"repeats, {n_short:,} are started but short, and {n_missing:,} are not started."
    ]
    if missing:
        lines += [
            "",
            "<details><summary>Planned cells not started yet</summary>",
            "",
            "| experiment | data | method | not started (environment: τ) |",
            "|---|---|---|---|",
        ]
        for (exp, data, label), where in missing.items():
            by_env: dict[str, list[int]] = defaultdict(list)
            for env, tau in where:
                by_env[env].append(tau)
            cells_txt = "; ".join(
                f"{env}: {', '.join(map(str, sorted(ts)))}" for env, ts in by_env.items()
            )
            lines.append(f"| {exp} | {data} | {label} | {cells_txt} |")
        lines += ["", "</details>"]
    return [*lines, ""]


def _completeness(runs: Sequence[RunScore]) -> list[str]:
    cells: dict[tuple[Any, ...], list[RunScore]] = defaultdict(list)
    for r in runs:
        cells[(r.experiment, r.env_id, r.variant, r.data, r.tau, r.label)].append(r)
    incomplete = 0
    for rs in cells.values():
        ok = [r for r in rs if r.ok]
        if (
            _status(len(ok), min((r.n_episodes for r in ok), default=0), len(rs) - len(ok))
            != "complete"
        ):
            incomplete += 1
    reps = sorted({sum(r.ok for r in rs) for rs in cells.values()})
    eps = sorted({r.n_episodes for r in runs if r.ok})
    if not incomplete:
        return [
            f"All {len(cells)} cells have the protocol's {PROTOCOL_REPEATS} repeats of "
            f"{PROTOCOL_EPISODES} evaluation episodes."
        ]
    return [
        f"> **Incomplete relative to the protocol.** {incomplete} of {len(cells)} cells "
        f"(environment × τ × method) have fewer than the protocol's {PROTOCOL_REPEATS} repeats "
        f"or {PROTOCOL_EPISODES} evaluation episodes (repeats per cell here: "
        f"{', '.join(map(str, reps))}; evaluation episodes per run: {', '.join(map(str, eps))}). "
        "Every such cell is marked **incomplete** below and still shown. With so few runs per "
        "environment the bootstrap intervals are wide and, being percentile intervals of a "
        "handful of values, too narrow rather than too wide: read them as a lower bound on "
        "the uncertainty."
    ]


def _levels_table(rows: Sequence[dict[str, Any]], groups: Sequence[_Group]) -> list[str]:
    envs = sorted({e for g in groups for e in g.envs})
    lines = [
        "| environment | variant | expert level | random level | paper's expert | paper's random |",
        "|---|---|---|---|---|---|",
    ]
    seen = set()
    for r in rows:
        if r.get("type") != "reference" or r["env_id"] not in envs:
            continue
        key = (r["env_id"], r["variant"], json.dumps(r["pool"], sort_keys=True))
        if key in seen:
            continue
        seen.add(key)
        pe, pr = paper.LEVELS.get(r["env_id"], (None, None))
        lines.append(
            f"| {r['env_id']} | {r['variant']} | {_fmt(r['expert']['mean'], 1)} | "
            f"{_fmt(r['random']['mean'], 1)} | {_fmt(pe, 0)} | {_fmt(pr, 0)} |"
        )
    return lines


def _aggregate_table(g: _Group, agg: dict[Any, Any]) -> list[str]:
    pcols = _paper_cols(g)
    lines = [
        "| τ | method | IQM [95% CI] | mean [95% CI] | runs per environment | paper (mean of env means) | cells |",
        "|---|---|---|---|---|---|---|",
    ]
    for tau in g.taus:
        for lb in g.labels:
            if (tau, lb) not in agg:
                continue
            i, m, envs = agg[(tau, lb)]
            n = [len(g.scores(e, tau, lb)) for e in envs]
            col = pcols.get(lb)
            pv = _paper_aggregate(g, envs, col, tau) if col else None
            missing = [e for e in g.envs if e not in envs]
            status = "complete" if g.complete(tau, lb, envs) and not missing else "**incomplete**"
            if missing:
                status += f" (no runs on {', '.join(missing)})"
            lines.append(
                f"| {tau} | {lb} | {i.fmt()} | {m.fmt()} | {'/'.join(map(str, n))} | "
                f"{_fmt(pv)}{f' ({col})' if pv is not None else ''} | {status} |"
            )
    return lines


def _poi_table(g: _Group, poi: dict[Any, Any]) -> list[str]:
    lines = [
        "| τ | X | Y | P(X > Y) [95% CI] | environments | paper | cells |",
        "|---|---|---|---|---|---|---|",
    ]
    for (tau, x, y), (est, envs, pv) in sorted(poi.items()):
        done = g.complete(tau, x, envs) and g.complete(tau, y, envs)
        lines.append(
            f"| {tau} | {x} | {y} | {est.fmt()} | {len(envs)} | {_fmt(pv)} | "
            f"{'complete' if done else '**incomplete**'} |"
        )
    return lines


def _verdict(poi: dict[Any, Any]) -> list[str]:
    """At a glance: at which τ the 95% CI of P(X > Y) lies above or below one half."""
    items = [((x, y), tau, est) for (tau, x, y), (est, _, _) in sorted(poi.items())]
    lines = [
        "Read at a glance (95% CI of P(X > Y) entirely above ½: X better; below: Y better):",
        "",
    ]
    for (x, y), what in _decisions(items).items():
        lines.append(f"- `{x}` against `{y}`: " + what(f"`{x}`", f"`{y}`") + ".")
    return lines


def _decisions(
    items: Iterable[tuple[Any, int, st.Estimate]],
) -> dict[Any, Callable[[str, str], str]]:
    """key -> a phrase maker ``(X name, Y name) -> "X better at τ = ..; no decision at .."``
    from ``(key, τ, P(X > Y) estimate)`` items: X better where the CI is above ½, Y below."""
    by: dict[Any, dict[str, list[int]]] = defaultdict(lambda: {"x": [], "y": [], "open": []})
    for key, tau, est in items:
        kind = "x" if est.lo > 0.5 else "y" if est.hi < 0.5 else "open"
        by[key][kind].append(tau)

    def phrase(d: dict[str, list[int]]) -> Callable[[str, str], str]:
        def make(x: str, y: str) -> str:
            names = {"x": f"{x} better", "y": f"{y} better", "open": "no decision"}
            return "; ".join(
                f"{names[k]} at τ = {', '.join(map(str, d[k]))}" for k in names if d[k]
            )

        return make

    return {key: phrase(d) for key, d in by.items()}


def _paired_table(paired: Sequence[tuple[Any, ...]]) -> list[str]:
    bc = paired[0][3]
    lines = [
        f"Paired difference of mean return against `{bc}` per cell (runs trained on the same "
        "drawn data; return units).",
        "",
        f"| environment | τ | method | method − {bc} [95% CI] | pairs | paper: method − {bc} | cell |",
        "|---|---|---|---|---|---|---|",
    ]
    for env, tau, lb, _, est, n, unpaired, status, pd in paired:
        e = est.fmt(1) if est is not None else "-"
        extra = f" ({unpaired} unpaired)" if unpaired else ""
        lines.append(f"| {env} | {tau} | {lb} | {e} | {n}{extra} | {_fmt(pd, 0)} | {status} |")
    return lines


# ------------------------------------------------------------------ explain the paper
@dataclass(frozen=True)
class ExplainRow:
    """One paper curve (environment, method) and its closest configuration of ours."""

    env_id: str
    method: str  # the paper's column name
    config: str | None  # None: no configuration of ours runs this method
    taus: tuple[int, ...]
    differences: tuple[float, ...]  # ours − paper at each τ in ``taus``
    max_abs: float  # over ``taus``
    min_repeats: int
    min_episodes: int
    candidates: int
    # the ranking: max |ours − paper| over the τ that every candidate of this paper row has
    common_taus: tuple[int, ...] = ()
    common_max_abs: float = math.nan

    @property
    def complete(self) -> bool:
        return self.min_repeats >= PROTOCOL_REPEATS and self.min_episodes >= PROTOCOL_EPISODES


def _paper_rows() -> list[tuple[str, str, str, dict[int, float]]]:
    """Every method row of the paper as (variant, env, column, tau -> mean return): its
    Figure 1 curves and its Table 2 (LunarLander start shift) columns."""
    out = [
        ("normal", env, col, dict(pts))
        for env, cols in paper.FIGURE1.items()
        for col, pts in cols.items()
    ]
    out += [
        ("start_shift", "LunarLander-v3", col, {t: v[0] for t, v in pts.items()})
        for col, pts in paper.TABLE2.items()
    ]
    return out


def _config_curves(
    runs: Iterable[RunScore], experts: Sequence[str]
) -> dict[tuple[str, str, str, str], dict[int, tuple[float, int, int]]]:
    """(variant, env, paper column, config) -> tau -> (mean return over repeats, repeats,
    min episodes)."""
    acc: dict[tuple[str, str, str, str], dict[int, list[RunScore]]] = defaultdict(
        lambda: defaultdict(list)
    )
    for r in runs:
        col = paper.paper_column(r.algorithm)
        if r.ok and col and r.expert in experts and not r.ablation:
            acc[(r.variant, r.env_id, col, r.config)][r.tau].append(r)
    return {
        k: {
            tau: (float(np.mean([r.ret for r in rs])), len(rs), min(r.n_episodes for r in rs))
            for tau, rs in per.items()
        }
        for k, per in acc.items()
    }


def _row_name(variant: str, col: str) -> str:
    return col if variant == "normal" else f"{col} ({variant.replace('_', ' ')}, Table 2)"


def explain_paper(
    runs: Sequence[RunScore], experts: Sequence[str] = ("zoo",)
) -> tuple[list[ExplainRow], list[ExplainRow]]:
    """(closest, all): for every (environment, method) row of the paper's Figure 1 and
    Table 2, the configuration of ours with the smallest max |ours − paper|, and every
    candidate sorted the same way. Candidates are ranked on the τ of the candidates that
    cover the most of the paper's τ; a configuration lacking some of those τ is ranked after
    every one that has them all (it is not favoured for having fewer chances to differ).
    Ties go to the smaller max over each one's own τ, then to more repeats. Only runs on data of the
    given pool ``experts`` are candidates (the paper's data came from RL-Zoo agents,
    ckil's ``zoo`` experts), and no ablation run is: an ablation grid varies one
    hyperparameter around a configuration for analysis, and picking its value closest to
    the paper would select on seed noise (CKIL's λ has no effect, docs/results/paper)."""
    curves = _config_curves(runs, experts)
    closest: list[ExplainRow] = []
    every: list[ExplainRow] = []
    for variant, env, col, pts in _paper_rows():
        cands = []
        for (v, e, c, cfg), ours in curves.items():
            if (v, e, c) != (variant, env, col):
                continue
            taus = tuple(t for t in sorted(ours) if t in pts)
            if not taus:
                continue
            diffs = tuple(ours[t][0] - pts[t] for t in taus)
            cands.append(
                ExplainRow(
                    env,
                    _row_name(variant, col),
                    cfg,
                    taus,
                    diffs,
                    float(max(abs(d) for d in diffs)),
                    min(ours[t][1] for t in taus),
                    min(ours[t][2] for t in taus),
                    0,
                )
            )
        # Rank on the τ of the best-covered candidates; one that lacks some of them is ranked
        # after every one that has them all (by its own max).
        most = max((len(r.taus) for r in cands), default=0)
        best = [set(r.taus) for r in cands if len(r.taus) == most]
        common = set.intersection(*best) if best else set()
        cands = [_ranked(r, common) for r in cands]
        cands.sort(
            key=lambda r: (
                not r.common_taus,
                r.common_max_abs,
                r.max_abs,
                -r.min_repeats,
                r.config or "",
            )
        )
        n = len(cands)
        cands = [dataclasses.replace(r, candidates=n) for r in cands]
        every += cands
        closest.append(
            cands[0]
            if cands
            else ExplainRow(env, _row_name(variant, col), None, (), (), math.nan, 0, 0, 0)
        )
    return closest, every


def _ranked(r: ExplainRow, common: set[int]) -> ExplainRow:
    """``r`` with its ranking distance: the max |ours − paper| over ``common`` if it has all
    of those τ, else over its own τ (and no ``common_taus``)."""
    if not common or not common <= set(r.taus):
        return dataclasses.replace(r, common_taus=(), common_max_abs=r.max_abs)
    return dataclasses.replace(
        r,
        common_taus=tuple(sorted(common)),
        common_max_abs=max(
            abs(d) for t, d in zip(r.taus, r.differences, strict=True) if t in common
        ),
    )


def explain_section(
    runs: Sequence[RunScore], heading: str = "##", experts: Sequence[str] = ("zoo",)
) -> str:
    """The "explain the paper" table: paper row — our closest configuration — max |diff|."""
    closest, every = explain_paper(runs, experts)
    sources = sorted({r.source for r in runs})
    md = [
        f"{heading} Explain the paper: which of our configurations each paper curve resembles",
        "",
        "For every method's row in the paper (its Figure 1 curves of mean return against τ, and "
        "its Table 2 means on the LunarLander start shift), the "
        "configuration of ours (data: full or subsampled; inputs: normalised or raw; "
        "training budget; for CKIL, the reading) whose mean return over repeats is closest, "
        "measured as the largest |ours − paper| over the τ both have. The paper's Figure 1 "
        "values are read off its plots (±10 CartPole and LunarLander, ±5 Acrobot), so "
        "distances below that are a match; Table 2 is printed. A configuration run at fewer τ "
        "has fewer chances to differ, so the candidates of a paper row are ranked on the τ of "
        'the candidates that cover the most of them ("ranked on τ"), and one that lacks some '
        "of those τ is ranked after every one that has them all; the max over each one's own "
        "τ is beside it. "
        f"Results searched: {', '.join(sources)}; only runs "
        f"on data of the {', '.join(f'`{e}`' for e in experts)} expert pools (the paper's "
        "RL-Zoo experts) are candidates.",
        "",
        "| paper row | our closest configuration | ranked on τ | max \\|difference\\| there | its τ | ours − paper at each of its τ | max \\|difference\\| over its τ | repeats | status | candidates |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in closest:
        if r.config is None:
            md.append(
                f"| {r.method} · {r.env_id} | none: this method has no result of ours | - | - | - | - | - | - | not run | 0 |"
            )
            continue
        md.append(_explain_line(r))
    md += [
        "",
        "<details><summary>Every candidate configuration, closest first</summary>",
        "",
        "| paper row | configuration | ranked on τ | max \\|difference\\| there | its τ | ours − paper at each of its τ | max \\|difference\\| over its τ | repeats | status | candidates |",
        "|---|---|---|---|---|---|---|---|---|---|",
        *[_explain_line(r) for r in every],
        "",
        "</details>",
        "",
    ]
    return "\n".join(md)


def _explain_line(r: ExplainRow) -> str:
    status = _status(r.min_repeats, r.min_episodes)
    diffs = ", ".join(f"{d:+.0f}" for d in r.differences)
    ranked = ", ".join(map(str, r.common_taus or r.taus))
    return (
        f"| {r.method} · {r.env_id} | {r.config} | {ranked} | {r.common_max_abs:.0f} | "
        f"{', '.join(map(str, r.taus))} | {diffs} | {r.max_abs:.0f} | {r.min_repeats} | "
        f"{status} | {r.candidates} |"
    )


# ------------------------------------------------- does CKIL's advantage hold?
# Issue 13's questions 1 and 2, as numbers: CKIL against every baseline of Figure 1, once
# with every method as the paper evidently ran it (the closest configuration of ours to the
# paper's curve, per environment, from :func:`explain_paper`) and once with every method
# well trained (our Figure 1 defaults). The paper's own numbers are beside them.
_CKIL_COLUMN = "CKIL"


@dataclass(frozen=True)
class AdvantageRow:
    """CKIL against one baseline at one τ, in one of the two settings."""

    setting: str  # "as the paper ran them" or "well trained"
    tau: int
    baseline: str  # the paper's column name
    envs: tuple[str, ...]  # the environments where both have runs
    poi: st.Estimate  # P(CKIL > baseline), averaged over ``envs``
    ckil_mean: float  # mean over ``envs`` of the mean normalised score
    baseline_mean: float
    paper_ckil: float | None  # the paper's normalised means on ``envs``
    paper_baseline: float | None
    paper_poi: float | None  # the fraction of ``envs`` where the paper's CKIL mean is higher
    status: str  # "complete", or what the least complete cell lacks


def _cells(
    runs: Iterable[RunScore], experts: Sequence[str], levels: dict[str, tuple[float, float]]
) -> dict[tuple[str, str, int], tuple[np.ndarray, int, int]]:
    """(env, config, τ) -> (the normalised scores of that configuration's runs, finished
    repeats, fewest evaluation episodes), normal variant. Every source is normalised with
    the same ``levels`` (env -> (expert, random)), so a results file without reference rows
    of its own (the CKIL study's) is scored too."""
    acc: dict[tuple[str, str, int], list[RunScore]] = defaultdict(list)
    for r in runs:
        if r.variant == "normal" and r.ok and r.expert in experts and r.env_id in levels:
            acc[(r.env_id, r.config, r.tau)].append(r)
    out = {}
    for k, rs in acc.items():
        expert, random = levels[k[0]]
        scores = np.array([(r.ret - random) / (expert - random) for r in rs])
        out[k] = (scores, len(rs), min(r.n_episodes for r in rs))
    return out


def _well_trained(
    runs: Iterable[RunScore], source: str, experts: Sequence[str]
) -> dict[tuple[str, str], str]:
    """(env, paper column) -> the configuration of our Figure 1 default of that method: the
    run label equal to the algorithm's name, on full data of an ``experts`` pool, in
    ``source``."""
    out = {}
    for r in runs:
        col = paper.paper_column(r.algorithm)
        if (
            col
            and r.source == source
            and r.expert in experts
            and r.experiment == "figure1"
            and r.variant == "normal"
            and r.data == "full"
            and r.label == r.algorithm
        ):
            out[(r.env_id, col)] = r.config
    return out


def advantage_rows(
    runs: Sequence[RunScore],
    levels: dict[str, tuple[float, float]],
    rng: np.random.Generator,
    reps: int = 2000,
    source: str = "results",
    experts: Sequence[str] = ("zoo",),
    closest: Sequence[ExplainRow] | None = None,
) -> list[AdvantageRow]:
    """P(CKIL > X) with its stratified-bootstrap CI for every Figure 1 baseline X and τ, in
    both settings. Each environment is a task; an environment counts at a τ where both
    configurations have runs. ``levels``: env -> (expert, random) return, the one
    normalisation of every run (see :func:`normal_levels`). ``closest``:
    :func:`explain_paper`'s first result for these runs, if the caller has it already."""
    streams = Streams(rng)
    if closest is None:
        closest, _ = explain_paper(runs, experts)
    as_paper = {
        (r.env_id, r.method): r.config
        for r in closest
        if r.config is not None and r.method in paper.FIGURE1.get(r.env_id, {})
    }
    settings = {
        "as the paper ran them": as_paper,
        "well trained": _well_trained(runs, source, experts),
    }
    cells = _cells(runs, experts, levels)
    envs_all = sorted(paper.FIGURE1)
    columns = [c for c in paper.FIGURE1["CartPole-v1"] if c != _CKIL_COLUMN]
    taus = sorted({t for cols in paper.FIGURE1.values() for pts in cols.values() for t in pts})
    out = []
    for setting, chosen in settings.items():
        for tau in taus:
            for col in columns:
                keys = [
                    (
                        env,
                        (env, chosen.get((env, _CKIL_COLUMN), ""), tau),
                        (env, chosen.get((env, col), ""), tau),
                    )
                    for env in envs_all
                ]
                keys = [k for k in keys if k[1] in cells and k[2] in cells]
                if not keys:
                    continue
                xs = [cells[k][0] for _, k, _ in keys]
                ys = [cells[k][0] for _, _, k in keys]
                envs = tuple(e for e, _, _ in keys)
                used = [cells[k] for _, a, b in keys for k in (a, b)]
                least = (min(n for _, n, _ in used), min(e for _, _, e in used))
                out.append(
                    AdvantageRow(
                        setting,
                        tau,
                        col,
                        envs,
                        st.probability_of_improvement(
                            xs, ys, streams("advantage", setting, tau, col), reps
                        ),
                        float(np.mean([x.mean() for x in xs])),
                        float(np.mean([y.mean() for y in ys])),
                        *_paper_comparison(envs, col, tau),
                        _status(*least),
                    )
                )
    return out


def _paper_comparison(
    envs: Sequence[str], col: str, tau: int
) -> tuple[float | None, float | None, float | None]:
    """The paper's normalised means of CKIL and ``col`` on ``envs``, and the fraction of
    ``envs`` where its CKIL mean is the higher (ties ½); Nones where a value is missing."""
    ck = [_paper_norm("normal", e, _CKIL_COLUMN, tau) for e in envs]
    ba = [_paper_norm("normal", e, col, tau) for e in envs]
    pairs = [(a, b) for a, b in zip(ck, ba, strict=True) if a is not None and b is not None]
    if len(pairs) < len(envs):
        return None, None, None
    wins = [float(a > b) + 0.5 * float(a == b) for a, b in pairs]
    return (
        float(np.mean([a for a, _ in pairs])),
        float(np.mean([b for _, b in pairs])),
        float(np.mean(wins)),
    )


def _short_env(env: str) -> str:
    return env.split("-")[0]


def normal_levels(
    rows: Iterable[dict[str, Any]], experts: Sequence[str] = ("zoo",)
) -> dict[str, tuple[float, float]]:
    """env -> (expert, random) mean return of the last ``normal``-variant reference row whose
    pool is of one of ``experts``."""
    return {
        env: lv
        for (env, variant, pool), lv in reference_levels(rows).items()
        if variant == "normal" and json.loads(pool).get("expert") in experts
    }


def advantage_section(
    runs: Sequence[RunScore],
    levels: dict[str, tuple[float, float]],
    rng: np.random.Generator,
    reps: int = 2000,
    source: str = "results",
    heading: str = "##",
    experts: Sequence[str] = ("zoo",),
    out_dir: str | Path | None = None,
) -> tuple[str, list[str]]:
    """Markdown of "does CKIL's advantage hold against the baselines as the paper ran them,
    and against well-trained ones?" (issue 13, questions 1 and 2), and the figure written to
    ``out_dir`` (none without it, or without rows)."""
    closest, _ = explain_paper(runs, experts)
    rows = advantage_rows(runs, levels, rng, reps, source, experts, closest)
    figures: list[str] = []
    md = [
        f"{heading} Does CKIL's advantage hold? Against the baselines as the paper ran them, "
        "and against well-trained ones",
        "",
        "P(CKIL > X): the probability that a random run of CKIL scores higher than a random "
        "run of baseline X in the same environment, averaged over the environments where both "
        "have runs, with a 95% stratified-bootstrap CI. Every run, of every results file searched, "
        "is normalised with this results file's expert and random levels. **As the paper ran them**: every method, CKIL included, in the configuration "
        "of ours closest to its curve in the paper (the explain table above, chosen per "
        "environment on the paper's reported returns; this describes the paper and picks no "
        f"setting of ours). **Well trained**: our Figure 1 defaults (label = algorithm, full "
        f"data, `{source}`). Paper: the paper's normalised means on the same environments "
        "(its Figure 1 read off the plots), and the fraction of them where the paper's CKIL "
        "mean is the higher. A row is as complete as its least complete cell.",
        "",
        "| setting | τ | X | P(CKIL > X) [95% CI] | mean score CKIL / X | paper: CKIL / X "
        "(CKIL higher in) | environments | cells |",
        "|---|---|---|---|---|---|---|---|",
    ]
    if rows and out_dir is not None:
        name = "advantage_ckil.png"
        _plot_advantage(rows, Path(out_dir) / name)
        figures.append(name)
        md[2:2] = [f"![{name}]({name})", ""]
    for r in rows:
        pp = (
            f"{_fmt(r.paper_ckil)} / {_fmt(r.paper_baseline)} ({_fmt(r.paper_poi)})"
            if r.paper_ckil is not None and r.paper_baseline is not None
            else "-"
        )
        md.append(
            f"| {r.setting} | {r.tau} | {r.baseline} | {r.poi.fmt(2)} | "
            f"{r.ckil_mean:.2f} / {r.baseline_mean:.2f} | {pp} | "
            f"{', '.join(_short_env(e) for e in r.envs)} | {r.status} |"
        )
    if not rows:
        md.append("| - | - | - | no baseline has runs beside CKIL's | - | - | - | - |")
    md += ["", "Read at a glance (CI entirely above ½: CKIL better; below: X better):", ""]
    items = [((r.setting, r.baseline), r.tau, r.poi) for r in rows]
    for (setting, col), what in _decisions(items).items():
        md.append(f"- {setting}, CKIL against {col}: " + what("CKIL", col) + ".")
    missing = [c for c in paper.FIGURE1["CartPole-v1"] if c != _CKIL_COLUMN]
    missing = [c for c in missing if not any(r.baseline == c for r in rows)]
    if missing:
        md += ["", f"No comparison yet (no runs of ours): {', '.join(missing)}."]
    chosen = [
        r for r in closest if r.config is not None and r.method in paper.FIGURE1.get(r.env_id, {})
    ]
    md += [
        "",
        "<details><summary>The configurations “as the paper ran them”</summary>",
        "",
        "| paper row | our closest configuration | max \\|difference\\| | repeats |",
        "|---|---|---|---|",
        *[
            f"| {r.method} · {r.env_id} | {r.config} | {r.common_max_abs:.0f} | {r.min_repeats} |"
            for r in chosen
        ],
        "",
        "</details>",
        "",
    ]
    return "\n".join(md), figures


def _plot_advantage(rows: Sequence[AdvantageRow], path: Path) -> None:
    """One panel per setting: P(CKIL > X) against τ for every baseline X (bar: 95% CI,
    dot: ours, open diamond: the paper's fraction of environments), ½ dashed."""
    plt = pyplot()
    settings = list(dict.fromkeys(r.setting for r in rows))
    cols = list(dict.fromkeys(r.baseline for r in rows))
    taus = sorted({r.tau for r in rows})
    colors = _colors(cols)
    fig, axes = plt.subplots(1, len(settings), figsize=(5.2 * len(settings), 3.6), sharey=True)
    axes = np.atleast_1d(axes)
    width = 0.8 / max(len(cols), 1)
    for ax, setting in zip(axes, settings, strict=True):
        for c, col in enumerate(cols):
            for r in rows:
                if r.setting != setting or r.baseline != col:
                    continue
                x = taus.index(r.tau) + (c - (len(cols) - 1) / 2) * width
                ax.plot([x, x], [r.poi.lo, r.poi.hi], color=colors[col], lw=4, alpha=0.55)
                ax.plot([x], [r.poi.point], "o", color=colors[col], ms=4)
                if r.paper_poi is not None:
                    ax.plot([x], [r.paper_poi], "D", mfc="none", color=colors[col], ms=5)
        ax.axhline(0.5, ls="--", color="gray", lw=1)
        ax.set_xticks(range(len(taus)))
        ax.set_xticklabels([str(t) for t in taus])
        ax.set_xlabel("τ (expert trajectories)")
        ax.set_ylim(-0.03, 1.03)
        ax.set_title(setting, fontsize=10)
        ax.grid(alpha=0.3, axis="y")
    axes[0].set_ylabel("P(CKIL > X)")
    handles = [plt.Line2D([], [], color=colors[c], lw=4, alpha=0.55, label=c) for c in cols]
    axes[-1].legend(handles=handles, loc="lower right", fontsize=7, ncol=2, frameon=False)
    fig.suptitle(
        "CKIL against each baseline X · bar: 95% CI, dot: ours, ◇: paper (fraction of "
        "environments where its CKIL mean is higher)",
        fontsize=9,
    )
    save_and_close(fig, path, dpi=110)
