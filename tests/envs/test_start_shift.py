"""The LunarLander start shift spends no environment step and only moves x."""

import numpy as np
import pytest

from ckil.envs.registry import START_SHIFT_X, make_env
from ckil.errors import CkilError


@pytest.mark.parametrize("x", [START_SHIFT_X, 3.0])
def test_shift_translates_only_x_and_spends_no_step(x):
    plain = make_env("LunarLander-v3")
    shifted = make_env("LunarLander-v3", "start_shift", start_shift_x=x)
    for seed in range(3):
        o_plain, _ = plain.reset(seed=seed)
        o_shift, _ = shifted.reset(seed=seed)
        u = shifted.unwrapped
        assert u.lander.position[0] == pytest.approx(x)
        assert o_shift[0] == pytest.approx((x - 10.0) / 10.0, abs=1e-6)
        np.testing.assert_array_equal(o_shift[1:], o_plain[1:])  # same frame, same velocities
        # Same physics afterwards: the first step from both gives the same y and velocities.
        s_plain = plain.step(0)[0]
        s_shift = shifted.step(0)[0]
        np.testing.assert_allclose(s_shift[1:6], s_plain[1:6], atol=1e-4)
    plain.close()
    shifted.close()


def test_shift_outside_the_viewport_is_refused():
    with pytest.raises(CkilError, match="start_shift_x"):
        make_env("LunarLander-v3", "start_shift", start_shift_x=25.0)
