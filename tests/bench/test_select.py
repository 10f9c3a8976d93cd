"""`ckil bench --only`: a slice of a sweep, with the same run_ids as the whole sweep."""

import pytest

from ckil.bench.config import expand_runs, load_profile, parse_selection, select_runs
from ckil.errors import ConfigError


def test_a_slice_keeps_the_run_ids_of_the_whole_sweep():
    runs = expand_runs(load_profile("paper"))
    sel = parse_selection(
        ["experiment=figure1,table2", "env=LunarLander-v3", "label=bc", "tau=1,3"]
    )
    part = select_runs(runs, sel)
    # figure1 and table2, LunarLander, BC, tau 1 and 3, 10 repeats each
    assert len(part) == 2 * 2 * 10
    assert {(r.experiment, r.env_id, r.label, r.tau) for r in part} == {
        (e, "LunarLander-v3", "bc", t) for e in ("figure1", "table2") for t in (1, 3)
    }
    whole = {r.run_id: r for r in runs}
    assert all(whole[r.run_id] == r for r in part)
    assert select_runs(runs, {}) == runs


def test_a_repeat_slice_now_and_the_rest_later_make_the_whole_cell():
    runs = expand_runs(load_profile("paper"))
    cell = {"experiment": ("ablation_lr",), "env": ("Acrobot-v1",), "tau": ("3",)}
    first = select_runs(runs, {**cell, "repeat": tuple("01234")})
    rest = select_runs(runs, {**cell, "repeat": tuple("56789")})
    whole = select_runs(runs, cell)
    assert sorted(r.repeat for r in first) == sorted(list(range(5)) * 3)  # 3 learning rates
    assert {r.run_id for r in first} | {r.run_id for r in rest} == {r.run_id for r in whole}
    assert not {r.run_id for r in first} & {r.run_id for r in rest}
    with pytest.raises(ConfigError, match="repeat=10 matches no run"):
        select_runs(runs, {**cell, "repeat": ("10",)})


def test_selection_keys_take_the_union_of_repeated_values():
    assert parse_selection(["label=bc", "label=ckil,bc"]) == {"label": ("bc", "ckil")}


@pytest.mark.parametrize(
    "items, needle",
    [
        (["experiment"], "expected KEY=V1,V2"),
        (["colour=red"], "KEY one of experiment, env, tau, label, algorithm, repeat"),
        (["label="], "expected KEY=V1,V2"),
    ],
)
def test_bad_selections_are_one_line_errors(items, needle):
    with pytest.raises(ConfigError, match=needle):
        parse_selection(items)


def test_a_value_that_matches_nothing_names_the_possible_values():
    runs = expand_runs(load_profile("quick"))
    with pytest.raises(ConfigError) as e:
        select_runs(runs, {"env": ("Cartpole-v1",)})
    msg = str(e.value)
    assert "env=Cartpole-v1 matches no run" in msg and "CartPole-v1" in msg
    assert "\n" not in msg
