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


def test_selection_keys_take_the_union_of_repeated_values():
    assert parse_selection(["label=bc", "label=ckil,bc"]) == {"label": ("bc", "ckil")}


@pytest.mark.parametrize(
    "items, needle",
    [
        (["experiment"], "expected KEY=V1,V2"),
        (["colour=red"], "KEY one of experiment, env, tau, label, algorithm"),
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
