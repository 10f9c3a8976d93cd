"""The statistics section and the "explain the paper" table, on hand-made result rows."""

from __future__ import annotations

import json

import numpy as np
import pytest

from ckil.bench import paper
from ckil.bench import stats_report as sr

POOL = {"expert": "zoo", "size": 1000, "seed": 0, "epsilon": 0.0}


def ref(env, expert=500.0, random=20.0, variant="normal", pool=POOL):
    return {
        "type": "reference",
        "env_id": env,
        "variant": variant,
        "pool": pool,
        "expert": {"mean": expert},
        "random": {"mean": random},
    }


def run(
    env,
    tau,
    label,
    repeat,
    ret,
    *,
    algo=None,
    episodes=300,
    stride=1,
    status="ok",
    pool=POOL,
    data_seed=None,
    cfg=None,
):
    return {
        "type": "run",
        "experiment": "figure1",
        "env_id": env,
        "variant": "normal",
        "tau": tau,
        "label": label,
        "algorithm": algo or label,
        "repeat": repeat,
        "status": status,
        "pool": pool,
        "subsample": {"stride": stride, "offset": 0},
        "seeds": {"data": 1000 + repeat if data_seed is None else data_seed, "eval": 10000},
        "episodes": [repeat, repeat + 7],
        "algo_config": cfg if cfg is not None else {"steps": 100},
        "eval": {"mean": ret, "n_episodes": episodes},
    }


def test_scores_are_normalised_with_the_reference_levels():
    rows = [ref("CartPole-v1", 500.0, 20.0), run("CartPole-v1", 1, "bc", 0, 260.0)]
    (r,) = sr.run_scores(rows)
    assert r.score == pytest.approx((260.0 - 20.0) / 480.0)
    other = dict(POOL, expert="heuristic")
    (r,) = sr.run_scores([ref("CartPole-v1"), run("CartPole-v1", 1, "bc", 0, 260.0, pool=other)])
    assert r.score is None  # no reference for that pool: never normalised with another's
    (r,) = sr.run_scores([ref("CartPole-v1"), run("CartPole-v1", 1, "bc", 0, 1.0, status="failed")])
    assert r.score is None and not r.ok
    with pytest.raises(ValueError, match="twice"):
        sr.run_scores([run("CartPole-v1", 1, "bc", 0, 1.0), run("CartPole-v1", 1, "bc", 0, 2.0)])


def test_paired_difference_matches_runs_by_drawn_data(tmp_path):
    env = "CartPole-v1"
    bc = {0: 100.0, 1: 200.0, 2: 300.0}
    ck = {0: 150.0, 1: 180.0, 2: 330.0}
    rows = [ref(env)]
    # rows in scrambled order; ckil's repeat numbers shifted, so pairing by repeat index
    # would be wrong: the drawn data (seed + episodes) decides
    for k in (2, 0, 1):
        rows.append(run(env, 1, "bc", k, bc[k]))
    for k in (1, 2, 0):
        r = run(env, 1, "ckil", k + 10, ck[k], data_seed=1000 + k)
        r["episodes"] = [k, k + 7]
        rows.append(r)
    rows.append(run(env, 1, "ckil", 99, 0.0, data_seed=5))  # no partner
    md, _ = sr.stats_section(rows, tmp_path, np.random.default_rng(0), reps=200)
    line = next(ln for ln in md.splitlines() if ln.startswith(f"| {env} | 1 | ckil |"))
    assert f"| {np.mean([50.0, -20.0, 30.0]):.1f} [" in line
    assert "| 3 (1 unpaired) |" in line


def _full_rows(n_rep=10, episodes=300):
    rows = [ref(e, *paper.LEVELS[e]) for e in paper.FIGURE1]
    rng = np.random.default_rng(0)
    for env in paper.FIGURE1:
        ex, rd = paper.LEVELS[env]
        for tau in (1, 3):
            for k in range(n_rep):
                rows.append(
                    run(
                        env, tau, "bc", k, rd + (ex - rd) * rng.uniform(0.5, 1.0), episodes=episodes
                    )
                )
                rows.append(
                    run(
                        env,
                        tau,
                        "ckil",
                        k,
                        rd + (ex - rd) * rng.uniform(0.0, 0.6),
                        episodes=episodes,
                    )
                )
    return rows


def test_section_marks_incomplete_cells_and_never_hides_them(tmp_path):
    md, figs = sr.stats_section(
        _full_rows(n_rep=3, episodes=50), tmp_path, np.random.default_rng(0), reps=100
    )
    assert "Incomplete relative to the protocol" in md
    assert "12 of 12 cells" in md
    assert "3/10 repeats, 50/300 episodes" in md
    rows_shown = [ln for ln in md.splitlines() if ln.startswith("| 1 | ckil |")]
    assert rows_shown and all("**incomplete**" in ln for ln in rows_shown)
    for f in figs:
        assert (tmp_path / f).stat().st_size > 1000
    assert {
        "stats_results_figure1_aggregate.png",
        "stats_results_figure1_profiles.png",
        "stats_results_figure1_poi.png",
    } <= set(figs)


def test_section_complete_run_and_its_numbers(tmp_path):
    rows = _full_rows()
    md, _ = sr.stats_section(rows, tmp_path, np.random.default_rng(0), reps=300)
    assert "All 12 cells have the protocol's 10 repeats" in md
    assert "**incomplete**" not in md
    # the table's IQM is the estimator's on the same normalised scores
    runs = sr.run_scores(rows)
    tasks = [
        np.array([r.score for r in runs if r.env_id == e and r.tau == 1 and r.label == "ckil"])
        for e in sorted(paper.FIGURE1)
    ]
    from ckil.bench.stats import iqm, probability_of_improvement

    line = next(ln for ln in md.splitlines() if ln.startswith("| 1 | ckil |"))
    assert f"| {iqm(tasks).point:.2f} [" in line
    bc = [
        np.array([r.score for r in runs if r.env_id == e and r.tau == 1 and r.label == "bc"])
        for e in sorted(paper.FIGURE1)
    ]
    p = probability_of_improvement(tasks, bc).point
    line = next(ln for ln in md.splitlines() if ln.startswith("| 1 | ckil | bc |"))
    assert f"| {p:.2f} [" in line
    # the paper's P(CKIL > BC) at tau = 1: its CKIL mean is above its BC mean everywhere
    assert line.split("|")[6].strip() == "1.00"
    # deterministic given the generator's seed
    md2, _ = sr.stats_section(rows, tmp_path, np.random.default_rng(0), reps=300)
    assert md == md2


def test_an_interval_does_not_move_when_other_cells_gain_runs(tmp_path):
    """Each estimate resamples with its own keyed generator: adding a method's runs (whose
    estimates come first in the tables) leaves every existing cell's line as it was."""
    rows = _full_rows()
    md, _ = sr.stats_section(rows, tmp_path, np.random.default_rng(0), reps=300)
    more = list(rows)
    rng = np.random.default_rng(1)
    for env in paper.FIGURE1:
        ex, rd = paper.LEVELS[env]
        for k in range(10):
            more.append(run(env, 1, "avril", k, rd + (ex - rd) * rng.uniform(0.2, 0.9)))
    md2, _ = sr.stats_section(more, tmp_path, np.random.default_rng(0), reps=300)
    estimates = [ln for ln in md.splitlines() if ln.startswith("| ") and " [" in ln]
    assert len(estimates) >= 8  # IQM/mean, P(X > Y) and paired lines of bc and ckil
    new_lines = set(md2.splitlines())
    assert [ln for ln in estimates if ln not in new_lines] == []
    assert any(ln.startswith("| 1 | avril |") for ln in new_lines)  # the new cell is there


def test_streams_are_keyed_and_reproducible():
    a, b = sr.Streams(np.random.default_rng(5)), sr.Streams(np.random.default_rng(5))
    assert a("g", "iqm", 1, "bc").random() == b("g", "iqm", 1, "bc").random()
    assert a("g", "iqm", 1, "bc").random() != a("g", "iqm", 3, "bc").random()
    assert (
        a("g", "iqm", 1, "bc").random()
        != sr.Streams(np.random.default_rng(6))("g", "iqm", 1, "bc").random()
    )
    with pytest.raises(TypeError, match="Generator"):
        sr.Streams(5)  # type: ignore[arg-type]


def test_explain_paper_finds_the_closest_configuration():
    env = "CartPole-v1"
    pts = paper.FIGURE1[env]["BC"]
    rows = []
    for tau, v in pts.items():
        for k in range(2):
            rows.append(
                run(
                    env,
                    tau,
                    "bc_near",
                    k,
                    v + 4.0,
                    algo="bc",
                    stride=20,
                    cfg={"normalize_obs": False, "steps": 10000},
                )
            )
            rows.append(
                run(
                    env,
                    tau,
                    "bc_far",
                    k,
                    v + 100.0 * (tau == 3),
                    algo="bc",
                    cfg={"normalize_obs": True, "steps": 10000},
                )
            )
            # heuristic-expert data is not the paper's set-up: never a candidate
            rows.append(
                run(env, tau, "bc_heur", k, v, algo="bc", pool=dict(POOL, expert="heuristic"))
            )
    closest, every = sr.explain_paper(sr.run_scores(rows, "mine"))
    by = {(r.env_id, r.method): r for r in closest}
    bc = by[(env, "BC")]
    assert "`bc_near`" in bc.config and "every 20th transition" in bc.config
    assert "raw inputs" in bc.config
    assert bc.max_abs == pytest.approx(4.0)
    assert bc.taus == (1, 3, 7, 10, 15) and bc.min_repeats == 2 and not bc.complete
    assert bc.candidates == 2
    assert [r.max_abs for r in every if r.method == "BC" and r.env_id == env] == [4.0, 100.0]
    assert by[(env, "EDM")].config is None  # not run: listed, not hidden
    md = sr.explain_section(sr.run_scores(rows, "mine"))
    assert "| BC · CartPole-v1 | `bc_near`" in md
    assert "| EDM · CartPole-v1 | none" in md
    assert "**incomplete** (2/10 repeats)" in md


def test_study_rows_are_read_and_paired(tmp_path):
    path = tmp_path / "study.jsonl"
    recs = [
        {
            "env": "Acrobot-v1",
            "tau": 1,
            "stride": 1,
            "seed": s,
            "variant": v,
            "expert": "zoo",
            "eval_episodes": 100,
            "episodes": [s],
            "config": {"steps": 10},
            "mean": m,
        }
        for s, v, m in [(0, "bc", -90.0), (0, "ckil_default", -80.0), (1, "bc", -100.0)]
    ]
    path.write_text("\n".join(json.dumps(r) for r in recs) + "\n")
    rows = sr.load_result_rows(path)
    runs = sr.run_scores(rows, "study")
    assert [r.algorithm for r in runs] == ["bc", "ckil", "bc"]
    assert runs[0].draw == runs[1].draw != runs[2].draw
    path.write_text('{"env": "x"}\n')
    from ckil.errors import FormatError

    with pytest.raises(FormatError, match="line 1"):
        sr.load_result_rows(path)


def test_only_a_file_that_is_not_a_results_file_is_read_as_study_rows(tmp_path):
    from ckil.bench.store import read_rows
    from ckil.errors import FormatError, NotResultsFileError

    other = tmp_path / "other.jsonl"
    other.write_text('{"env": "x"}\n')
    with pytest.raises(NotResultsFileError):
        read_rows(other)
    # A results file's other format errors are not taken for the study format, even where
    # the message happens to hold the words of the "not a results file" one: here the
    # directory's name. (Matching the message's text read the directory as study rows, and
    # a raw IsADirectoryError came out of the read.)
    folder = tmp_path / "not a ckil results file"
    folder.mkdir()
    with pytest.raises(FormatError, match="is a directory") as info:
        sr.load_result_rows(folder)
    assert not isinstance(info.value, NotResultsFileError)


def test_start_shift_group_is_drawn_beside_the_papers_table2(tmp_path):
    env = "LunarLander-v3"
    rows = [ref(env, *paper.LEVELS[env], variant="start_shift")]
    for k in range(3):
        for label, ret in (("ckil", 10.0 * k), ("iq_learn", 5.0 * k), ("bc", -50.0)):
            r = run(env, 1, label, k, ret)
            r["variant"], r["experiment"] = "start_shift", "table2"
            rows.append(r)
    md, figs = sr.stats_section(rows, tmp_path, np.random.default_rng(0), reps=100)
    ex, rd = paper.LEVELS[env]
    want = (paper.TABLE2["CKIL"][1][0] - rd) / (ex - rd)
    line = next(ln for ln in md.splitlines() if ln.startswith("| 1 | ckil |"))
    assert f"| {want:.2f} (CKIL) |" in line
    line = next(ln for ln in md.splitlines() if ln.startswith("| 1 | ckil | iq_learn |"))
    # paper: CKIL -0.81 against IQ-Learn 5.12 on the one task: P = 0
    assert line.split("|")[6].strip() == "0.00"
    assert "stats_results_table2_start_shift_poi.png" in figs


def test_report_cli_statistics_options(tmp_path, capsys):
    from ckil.bench.store import ResultsStore
    from ckil.cli import main

    store = ResultsStore(tmp_path / "r.jsonl")
    store.open()
    rows = _full_rows(n_rep=2, episodes=20)
    for i, r in enumerate(rows):
        r = dict(r, run_id=f"id{i}", config_name="t", config_hash="h")
        if r["type"] == "run":
            r["eval"] = dict(r["eval"], returns=[r["eval"]["mean"]] * 20)
            r.update(preset=None, overrides={}, ablation=None, train_wall_s=1.0, metrics={})
        store.append(r)
    out = tmp_path / "rep"
    assert main(["report", str(store.path), "--out", str(out), "--bootstrap-seed", "3"]) == 0
    md = (out / "report.md").read_text()
    assert "numpy.random.default_rng(3)" in md and "## Explain the paper" in md
    assert main(["report", str(store.path), "--out", str(out), "--bootstrap-seed", "-1"]) == 2
    assert "bootstrap seed must be >= 0" in capsys.readouterr().err
    missing = tmp_path / "nope.jsonl"
    assert main(["report", str(store.path), "--out", str(out), "--explain-with", str(missing)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "nope.jsonl" in err


def test_explain_paper_never_picks_an_ablation_run():
    env = "CartPole-v1"
    rows = []
    for tau, v in paper.FIGURE1[env]["BC"].items():
        rows.append(run(env, tau, "bc", 0, v + 30.0))
        exact = run(env, tau, "bc lr=0.1", 0, v, algo="bc", cfg={"steps": 100, "lr": 0.1})
        exact["experiment"] = "ablation_lr"
        exact["ablation"] = {"param": "lr", "value": 0.1}
        rows.append(exact)
    closest, every = sr.explain_paper(sr.run_scores(rows, "mine"))
    (row,) = [r for r in closest if r.env_id == env and r.method == "BC"]
    assert row.max_abs == pytest.approx(30.0)  # the plain run, not the exact ablation run
    assert all("lr" not in r.config for r in every if r.env_id == env and r.method == "BC")


def test_explain_paper_covers_table2_rows():
    env = "LunarLander-v3"
    rows = []
    for tau, (mean, _) in paper.TABLE2["IQ-Learn"].items():
        r = run(env, tau, "iq_learn", 0, mean - 7.0)
        r["variant"] = "start_shift"
        rows.append(r)
        rows.append(run(env, tau, "iq_learn", 0, 0.0))  # the normal variant: not Table 2
    closest, _ = sr.explain_paper(sr.run_scores(rows))
    by = {(r.env_id, r.method): r for r in closest}
    t2 = by[(env, "IQ-Learn (start shift, Table 2)")]
    assert t2.max_abs == pytest.approx(7.0) and t2.taus == (1, 3, 7, 10, 15)
    assert by[(env, "CKIL (start shift, Table 2)")].config is None
    assert by[(env, "IQ-Learn")].max_abs == pytest.approx(250.0)  # Figure 1 at tau = 3, 10


def test_explain_ranks_candidates_on_the_tau_they_share():
    """A configuration run at fewer τ is not favoured for having fewer chances to differ."""
    env = "Acrobot-v1"
    p = paper.FIGURE1[env]["BC"]
    rows = [
        run(env, 1, "a", 0, p[1] + 1.0, algo="bc"),
        run(env, 3, "a", 0, p[3] + 50.0, algo="bc"),
        run(env, 1, "b", 0, p[1] + 10.0, algo="bc"),  # only τ = 1
    ]
    closest, every = sr.explain_paper(sr.run_scores(rows))
    bc = next(r for r in closest if (r.env_id, r.method) == (env, "BC"))
    # b is closer at its one τ, but a covers more of the paper's τ: a is ranked first
    assert "`a`" in bc.config and bc.common_taus == (1, 3) and bc.common_max_abs == 50.0
    assert bc.max_abs == 50.0 and bc.taus == (1, 3)
    b = next(r for r in every if r.config and "`b`" in r.config)
    assert b.common_taus == () and b.common_max_abs == 10.0


def test_explain_a_short_candidate_does_not_narrow_the_ranking():
    """A candidate at two τ (the CKIL study's) must not make a curve that is far off at the
    other τ win: the ranking uses the τ of the best-covered candidates."""
    env = "CartPole-v1"
    p = paper.FIGURE1[env]["BC"]
    rows = []
    for t, v in p.items():
        rows.append(run(env, t, "close_everywhere", 0, v + 60.0, algo="bc"))
        rows.append(run(env, t, "close_early", 0, v + (5.0 if t <= 3 else 400.0), algo="bc"))
    rows += [run(env, t, "study", 0, p[t] + 100.0, algo="bc") for t in (1, 3)]
    closest, every = sr.explain_paper(sr.run_scores(rows))
    bc = next(r for r in closest if (r.env_id, r.method) == (env, "BC"))
    assert "`close_everywhere`" in bc.config and bc.common_max_abs == 60.0
    assert bc.common_taus == (1, 3, 7, 10, 15)
    order = [r.config.split("`")[1] for r in every if r.method == "BC" and r.env_id == env]
    assert order == ["close_everywhere", "close_early", "study"]


def test_advantage_compares_ckil_as_the_paper_ran_it_and_well_trained(tmp_path):
    """Questions 1 and 2: P(CKIL > X) with every method as the paper ran it (its closest
    configuration) and with every method's Figure 1 default, scored on one normalisation."""
    env = "CartPole-v1"
    pc, pb = paper.FIGURE1[env]["CKIL"], paper.FIGURE1[env]["BC"]
    rows = [ref(env, 500.0, 20.0), ref(env, 0.0, -10.0, variant="start_shift")]
    for tau in pc:
        for k in range(10):
            # as the paper ran them: the configurations that reproduce the paper's curves
            rows.append(run(env, tau, "ckil[like]", k, pc[tau], algo="ckil"))
            rows.append(run(env, tau, "bc[raw]", k, pb[tau] + 1.0, algo="bc"))
    # well trained: the Figure 1 defaults (label = algorithm), far from the paper
    for k, (c, b) in enumerate([(300.0, 200.0), (300.0, 200.0), (100.0, None)]):
        rows.append(run(env, 3, "ckil", k, c))
        if b is not None:
            rows.append(run(env, 3, "bc", k, b, episodes=50))
    # not candidates: another pool's data, and the start-shift variant
    rows.append(run(env, 3, "bc", 5, 0.0, pool=dict(POOL, expert="heuristic")))
    shifted = run(env, 3, "ckil", 7, 0.0)
    shifted["variant"] = "start_shift"
    rows.append(shifted)
    runs = sr.run_scores(rows, "mine")
    levels = sr.normal_levels(rows)
    assert levels == {env: (500.0, 20.0)}
    rng = np.random.default_rng(0)
    got = {
        (r.setting, r.tau, r.baseline): r for r in sr.advantage_rows(runs, levels, rng, 200, "mine")
    }

    q1 = got[("as the paper ran them", 1, "BC")]
    assert q1.envs == (env,)
    assert (q1.poi.point, q1.poi.lo, q1.poi.hi) == (1.0, 1.0, 1.0)  # 455 against 131
    assert q1.ckil_mean == pytest.approx((pc[1] - 20.0) / 480.0)
    assert q1.baseline_mean == pytest.approx((pb[1] + 1.0 - 20.0) / 480.0)
    assert q1.paper_ckil == pytest.approx(sr._paper_norm("normal", env, "CKIL", 1))
    assert q1.paper_baseline == pytest.approx(sr._paper_norm("normal", env, "BC", 1))
    assert q1.status == "complete"
    assert q1.paper_poi == 1.0  # the paper's CKIL 455 above its BC 130

    q2 = got[("well trained", 3, "BC")]
    # CKIL runs 300, 300, 100 against BC runs 200, 200: 4 wins of 6 pairs
    assert q2.poi.point == pytest.approx(4 / 6)
    assert q2.poi.lo <= q2.poi.point <= q2.poi.hi
    # the least complete of both sides: CKIL's 3 repeats of 300, BC's 2 repeats of 50
    assert q2.status == "**incomplete** (2/10 repeats, 50/300 episodes)"
    mixed = [r for r in rows if not (r.get("label") == "bc" and r.get("tau") == 3)]
    mixed += [run(env, 3, "bc", k, 200.0, episodes=100) for k in range(10)]
    # CKIL: 3 repeats of 300 episodes; BC: 10 repeats of 100. The row lacks both.
    got2 = sr.advantage_rows(sr.run_scores(mixed, "mine"), levels, rng, 50, "mine")
    q2b = next(r for r in got2 if (r.setting, r.tau, r.baseline) == ("well trained", 3, "BC"))
    assert q2b.status == "**incomplete** (3/10 repeats, 100/300 episodes)"
    assert ("well trained", 1, "BC") not in got  # the defaults ran at τ = 3 only
    assert not any(r.baseline in ("EDM", "CKIL") for r in got.values())

    md, figs = sr.advantage_section(
        runs, levels, np.random.default_rng(0), 200, "mine", out_dir=tmp_path
    )
    assert figs == ["advantage_ckil.png"] and (tmp_path / figs[0]).stat().st_size > 0
    assert "![advantage_ckil.png](advantage_ckil.png)" in md
    assert "| as the paper ran them | 1 | BC | 1.00 [1.00, 1.00] |" in md
    assert "| as the paper ran them | 15 | BC | 0.00 [0.00, 0.00] |" in md
    p15 = sr._paper_norm("normal", env, "CKIL", 15)
    assert f"| {p15:.2f} / {p15:.2f} (0.50) |" in md  # the paper ties at 500
    # the paper's BC reaches CKIL's 500 at τ = 15, and bc[raw] is 1 above the paper
    verdict = "- as the paper ran them, CKIL against BC: CKIL better at τ = 1, 3, 7, 10; BC better at τ = 15."
    assert verdict in md
    assert "No comparison yet (no runs of ours): IQ-Learn, EDM, RCAL, VDICE, AVRIL, DSFN." in md
    assert "| CKIL · CartPole-v1 | `ckil[like]`" in md


def test_advantage_scores_a_results_file_without_reference_rows():
    """The CKIL study's file has no reference rows: its runs are normalised with the given
    levels, not dropped."""
    env = "Acrobot-v1"
    rows = [run(env, 1, "ckil", k, -90.0 + k) for k in range(3)]
    rows += [run(env, 1, "bc", k, -100.0 - k) for k in range(3)]
    runs = sr.run_scores(rows, "study")
    assert all(r.score is None for r in runs)
    got = sr.advantage_rows(runs, {env: (-80.0, -500.0)}, np.random.default_rng(1), 100, "study")
    well = [r for r in got if r.setting == "well trained"]
    assert len(well) == 1 and well[0].poi.point == 1.0
    assert well[0].ckil_mean == pytest.approx((-89.0 + 500.0) / 420.0)
    assert sr.advantage_rows(runs, {}, np.random.default_rng(1), 100, "study") == []
