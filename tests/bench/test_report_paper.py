"""The paper template draws the paper's own values beside ours: which curve goes with which
of our labels."""

from ckil.bench import paper
from ckil.bench.report import _paper_curves


def _rows(*labels: tuple[str, str]) -> list[dict]:
    return [{"label": label, "algorithm": algo} for label, algo in labels]


def test_figure1_curves_follow_the_label_named_like_the_method():
    rs = _rows(
        ("ckil[paper]", "ckil"),
        ("ckil", "ckil"),
        ("bc[raw inputs]", "bc"),
        ("iq_learn", "iq_learn"),
        ("bc_tabular", "bc_tabular"),  # no column in the paper's Figure 1
    )
    got = _paper_curves("figure1", "Acrobot-v1", "normal", rs)
    assert got == [
        ("bc[raw inputs]", "BC", paper.FIGURE1["Acrobot-v1"]["BC"]),
        ("ckil", "CKIL", paper.FIGURE1["Acrobot-v1"]["CKIL"]),
        ("iq_learn", "IQ-Learn", paper.FIGURE1["Acrobot-v1"]["IQ-Learn"]),
    ]
    assert got[1][2][1] == -82 and got[0][2][1] == -158  # the paper's tau = 1 values
    # without a label named like the method, the first label of it (sorted) carries it
    only_presets = _rows(("ckil[paper_unnormalized]", "ckil"), ("ckil[paper]", "ckil"))
    assert [c[:2] for c in _paper_curves("figure1", "CartPole-v1", "normal", only_presets)] == [
        ("ckil[paper]", "CKIL")
    ]


def test_table2_curves_are_the_printed_means_and_other_groups_get_none():
    rs = _rows(("edm", "edm"), ("ckil", "ckil"), ("bc", "bc"))
    got = _paper_curves("table2", "LunarLander-v3", "start_shift", rs)
    assert [c[:2] for c in got] == [("ckil", "CKIL"), ("edm", "EDM")]  # Table 2 has no BC
    assert got[1][2] == {t: mv[0] for t, mv in paper.TABLE2["EDM"].items()}
    assert got[1][2][1] == -406.37
    assert _paper_curves("figure1", "MountainCar-v0", "normal", rs) == []
    assert _paper_curves("figure2", "MountainCar-v0", "normal", rs) == []
    assert _paper_curves("table2", "LunarLander-v3", "normal", rs) == []
