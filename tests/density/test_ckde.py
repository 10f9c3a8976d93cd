"""ConditionalKDE against a slow brute-force double sum written straight from equation (9)."""

import math

import numpy as np
import pytest
import torch

from ckil.density import ConditionalKDE, default_h3
from ckil.errors import CkilError, ConfigError, DataError


def _gauss(x, h, normalize):
    x = np.atleast_1d(np.asarray(x, float))
    c = (2 * math.pi * h) ** (-x.size / 2) if normalize else 1.0
    return c * math.exp(-float(x @ x) / (2 * h))


def _act(a, b, kind, h, normalize, c, lam=0.1):
    if kind == "gaussian":
        return _gauss(np.array([a - b], float), h, normalize)
    if kind == "indicator":
        return float(a == b)
    return (1 - lam) if a == b else lam / (c - 1)


def brute_force(s, a, s2, a2, h1, h2, h3, kind, normalize, balance, c, lam=0.1):
    """A, B, C by explicit loops over balance points j, conditioning points i and data k
    (``lam``: the Aitchison-Aitken lambda)."""
    n = len(a)
    if balance == "observed":
        pts = [(j, a2[j]) for j in range(n)]
    else:
        pts = [(j, b) for j in range(n) for b in range(c)]

    def k2(i, k):
        return _gauss(s[i] - s[k], h2, normalize) * _act(a[i], a[k], kind, h2, normalize, c, lam)

    A, B, C = [], [], []
    for j, aj in pts:
        Aj = Bj = Cj = 0.0
        for i in range(n):
            den = sum(k2(i, k) for k in range(n))
            P = (
                sum(
                    _gauss(s2[j] - s2[k], h1, normalize)
                    * _act(aj, a2[k], kind, h1, normalize, c, lam)
                    * k2(i, k)
                    for k in range(n)
                )
                / den
            )
            T = sum(_gauss(s2[j] - s2[k], h3, normalize) * k2(i, k) for k in range(n)) / den
            Aj += P * T
            Bj += T * T
            Cj += P * P
        A.append(Aj)
        B.append(Bj)
        C.append(Cj)
    return np.array(A), np.array(B), np.array(C)


def _data(n=14, d=3, c=3, seed=0):
    rng = np.random.default_rng(seed)
    s = rng.normal(size=(n, d))
    s2 = s + 0.3 * rng.normal(size=(n, d))
    return s, rng.integers(c, size=n), s2, rng.integers(c, size=n)


@pytest.mark.parametrize("kind", ["gaussian", "indicator", "aitchison_aitken"])
@pytest.mark.parametrize("balance", ["observed", "all_actions"])
@pytest.mark.parametrize("normalize", [True, False])
@pytest.mark.parametrize("backend", ["dense", "neighbors"])
def test_statistics_match_brute_force(kind, balance, normalize, backend):
    """Three different bandwidths, given to the brute force as literals (not read back from
    the estimator), so a swap of any two of h1, h2, h3 fails; an Aitchison-Aitken lambda of
    0.3, not the default 0.1, which must reach both action kernels."""
    s, a, s2, a2 = _data()
    kde = ConditionalKDE(
        0.5,
        0.8,
        0.3,
        action_kernel=kind,
        aa_lambda=0.3,
        normalize=normalize,
        backend=backend,
        tol=1e-300,
        max_block=50,
    )
    kde.fit(s, a, s2, a2, n_actions=3)
    st = kde.balance_statistics(balance)
    A, B, C = brute_force(s, a, s2, a2, 0.5, 0.8, 0.3, kind, normalize, balance, 3, lam=0.3)
    for got, want in ((st.A, A), (st.B, B), (st.C, C)):
        np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-12 * np.abs(want).max())


@pytest.mark.parametrize("kind", ["gaussian", "indicator"])
def test_default_bandwidths_against_brute_force(kind):
    """h2 defaults to h1 and h3 to h1^((m+1)/m) (gaussian action) or h1 (else); m = 3."""
    s, a, s2, a2 = _data(n=10)
    kde = ConditionalKDE(0.4, action_kernel=kind, backend="dense").fit(s, a, s2, a2, 3)
    h3 = 0.4 ** (4 / 3) if kind == "gaussian" else 0.4
    assert (kde.h1_, kde.h2_) == (0.4, 0.4) and kde.h3_ == pytest.approx(h3, rel=1e-12)
    st = kde.balance_statistics("all_actions")
    A, B, C = brute_force(s, a, s2, a2, 0.4, 0.4, h3, kind, True, "all_actions", 3)
    np.testing.assert_allclose(st.A, A, rtol=1e-6)
    np.testing.assert_allclose(st.B, B, rtol=1e-6)
    np.testing.assert_allclose(st.C, C, rtol=1e-6)


def test_default_h3_by_hand():
    assert default_h3(0.01, 4, "gaussian") == pytest.approx(0.01**1.25, rel=1e-12)
    assert default_h3(0.25, 1, "gaussian") == pytest.approx(0.0625, rel=1e-12)
    assert default_h3(0.01, 4, "indicator") == 0.01
    assert default_h3(0.01, 4, "aitchison_aitken") == 0.01


def _separated(n=12, d=2, c=2, seed=0):
    """Next states 10 apart from each other (far beyond any kernel's reach at h <= 0.05), so
    every kernel sum over data tuples l keeps only l = j."""
    rng = np.random.default_rng(seed)
    s2 = 10.0 * np.arange(n)[:, None] * np.ones((1, d)) + 0.01 * rng.normal(size=(n, d))
    s = rng.normal(size=(n, d))
    return s, rng.integers(c, size=n), s2, rng.integers(c, size=n)


@pytest.mark.parametrize("backend", ["dense", "neighbors"])
def test_pi_star_of_the_literal_reading_is_one_over_root_two_pi(backend):
    """The algebra (ckil-notes): with the action as a Gaussian coordinate, constants kept and
    h3 = h1^((m+1)/m), K1 / K3 = (2 pi)^(-1/2) at a data point whose only kernel neighbour is
    itself, so P_ji = (2 pi)^(-1/2) T_ji for every i and A_j / B_j = 0.39894..."""
    s, a, s2, a2 = _separated()
    for h1 in (0.05, 0.01):
        kde = ConditionalKDE(h1, action_kernel="gaussian", backend=backend).fit(s, a, s2, a2, 2)
        ps = kde.balance_statistics("observed").pi_star
        np.testing.assert_allclose(ps, 1 / math.sqrt(2 * math.pi), rtol=1e-7)
    # Without the constants the ratio is one (h3 = h1 cancels it)...
    kde = ConditionalKDE(0.05, action_kernel="gaussian", normalize=False, h3=0.05).fit(
        s, a, s2, a2, 2
    )
    np.testing.assert_allclose(kde.balance_statistics("observed").pi_star, 1.0, rtol=1e-9)
    # ... and with the indicator kernel pi* is the data's own next action: one-hot.
    kde = ConditionalKDE(0.05, action_kernel="indicator", backend=backend).fit(s, a, s2, a2, 2)
    ps = kde.balance_statistics("all_actions").pi_star.reshape(-1, 2)
    np.testing.assert_allclose(ps, np.eye(2)[a2], atol=1e-12)


def test_truncated_neighbors_close_to_dense_at_stated_tolerance():
    rng = np.random.default_rng(1)
    n, d = 600, 2
    s = rng.uniform(-3, 3, size=(n, d))
    s2 = s + 0.05 * rng.normal(size=(n, d))
    a, a2 = rng.integers(2, size=n), rng.integers(2, size=n)
    tol = 1e-8
    dense = (
        ConditionalKDE(0.01, backend="dense").fit(s, a, s2, a2, 2).balance_statistics("all_actions")
    )
    sp = (
        ConditionalKDE(0.01, backend="neighbors", tol=tol)
        .fit(s, a, s2, a2, 2)
        .balance_statistics("all_actions")
    )
    assert sp.nnz < dense.nnz / 4  # it really is sparse
    # Dropping kernel values below tol * peak moves every statistic by at most a few tol
    # relative to its largest value, and B (a sum of squares) by a few tol pointwise.
    assert np.abs(sp.A - dense.A).max() <= 10 * tol * np.abs(dense.A).max()
    assert np.abs(sp.B - dense.B).max() <= 10 * tol * np.abs(dense.B).max()
    assert (np.abs(sp.B - dense.B) / dense.B).max() <= 10 * tol


def test_loss_gradient_matches_brute_force_squared_loss():
    """d/dpi of sum_j sum_i (P_ji - pi_j T_ji)^2 equals d/dpi of sum_j B pi^2 - 2 A pi."""
    s, a, s2, a2 = _data(n=10, c=2, seed=3)
    kde = ConditionalKDE(0.4, action_kernel="indicator", backend="dense").fit(s, a, s2, a2, 2)
    st = kde.balance_statistics("observed")
    pi = torch.tensor(
        np.random.default_rng(0).uniform(0.1, 0.9, size=10), dtype=torch.float64, requires_grad=True
    )
    loss = (
        torch.as_tensor(st.B) * pi**2 - 2 * torch.as_tensor(st.A) * pi + torch.as_tensor(st.C)
    ).sum()
    (g,) = torch.autograd.grad(loss, pi)
    # Brute force: build P and T explicitly from pointwise densities.
    P = np.array(
        [[kde.joint_density(s[i], [a[i]], s2[j], [a2[j]])[0] for i in range(10)] for j in range(10)]
    )
    T = np.array(
        [[kde.transition_density(s[i], [a[i]], s2[j])[0] for i in range(10)] for j in range(10)]
    )
    pi_np = pi.detach().numpy()
    brute_loss = float(((P - pi_np[:, None] * T) ** 2).sum())
    brute_grad = (-2 * (P - pi_np[:, None] * T) * T).sum(1)
    assert loss.item() == pytest.approx(brute_loss, rel=1e-9)
    np.testing.assert_allclose(g.numpy(), brute_grad, rtol=1e-9)


def test_conditional_distribution_sums_to_one_over_actions():
    s, a, s2, a2 = _data(n=30, c=3, seed=4)
    for kind in ("indicator", "aitchison_aitken"):
        kde = ConditionalKDE(0.3, action_kernel=kind).fit(s, a, s2, a2, 3)
        st = kde.balance_statistics("all_actions")
        pi_star = st.pi_star.reshape(-1, 3)
        np.testing.assert_allclose(pi_star.sum(1), 1.0, rtol=1e-9)


def test_bad_inputs():
    s, a, s2, a2 = _data()
    with pytest.raises(ConfigError, match="positive"):
        ConditionalKDE(-1.0).fit(s, a, s2, a2)
    with pytest.raises(ConfigError, match="h3"):
        ConditionalKDE(0.1, h3=0.0).fit(s, a, s2, a2)
    with pytest.raises(DataError, match="next_actions"):
        ConditionalKDE(0.1).fit(s, a, s2, np.full_like(a2, -1))
    with pytest.raises(DataError, match="NaN"):
        bad = s.copy()
        bad[0, 0] = np.nan
        ConditionalKDE(0.1).fit(bad, a, s2, a2)
    with pytest.raises(CkilError, match=r"^ConditionalKDE is not fitted yet; call fit first$"):
        ConditionalKDE(0.1).balance_statistics()
    with pytest.raises(CkilError, match="not finite"):
        ConditionalKDE(1e-300, backend="dense").fit(s, a, s2, a2).balance_statistics()


def test_neighbour_cap_is_reported_and_harmless_when_loose():
    rng = np.random.default_rng(2)
    n = 400
    s = rng.uniform(-2, 2, size=(n, 2))
    s2 = s + 0.05 * rng.normal(size=(n, 2))
    a, a2 = rng.integers(2, size=n), rng.integers(2, size=n)
    full = ConditionalKDE(0.01, backend="neighbors", tol=1e-8).fit(s, a, s2, a2, 2)
    ref = full.balance_statistics("all_actions")
    loose = ConditionalKDE(0.01, backend="neighbors", tol=1e-8, max_neighbors=n - 1).fit(
        s, a, s2, a2, 2
    )
    np.testing.assert_allclose(loose.balance_statistics("all_actions").B, ref.B, rtol=1e-12)
    tight = ConditionalKDE(0.01, backend="neighbors", tol=1e-8, max_neighbors=3).fit(
        s, a, s2, a2, 2
    )
    st = tight.balance_statistics("all_actions")
    assert tight.truncation_["rows_capped"] > 0.5
    assert 1e-8 < tight.truncation_["max_dropped_relative"] <= 1.0
    assert np.all(np.isfinite(st.A)) and np.all(st.B > 0)


def test_neighbour_cap_report_by_hand():
    """``max_neighbors = k`` on 1-D points whose gaps are known: a row is capped when its k-th
    nearest point (itself included) lies inside the tol radius r; ``truncation_`` keeps, over
    the state and next-state pair sets, the largest capped fraction and the largest bound
    tol^(d_k^2 / r^2) on a dropped kernel value, d_k the nearest capped k-th distance."""
    tol, r = 1e-8, 2.5
    h = r**2 / (2 * math.log(1 / tol))  # truncation radius exactly r
    s = np.array([0.0, 0.5, 1.6, 2.4, 10.0, 20.0, 20.8])[:, None]  # k = 3: rows 0-3 capped
    s2 = np.array([0.0, 1.2, 2.4, 10.0, 20.0, 30.0, 40.0])[:, None]  # rows 0-2 capped
    a = np.array([0, 1, 0, 1, 0, 1, 0])
    kde = ConditionalKDE(
        h, action_kernel="indicator", backend="neighbors", tol=tol, max_neighbors=3
    )
    kde.fit(s, a, s2, a, n_actions=2).balance_statistics("observed")
    # states: 3rd-nearest distances 1.6, 1.1, 1.1, 1.9 inside r (the 2nd-nearest: 0.5, 0.5,
    # 0.8, 0.8; rows 5, 6 have only two points within r); next states: 2.4, 1.2, 2.4. The
    # largest fraction and bound both come from the states, the first pair set.
    assert kde.truncation_["rows_capped"] == pytest.approx(4 / 7, rel=1e-12)
    want = max(tol ** (1.1**2 / r**2), tol ** (1.2**2 / r**2))
    assert want == tol ** (1.1**2 / r**2)
    assert kde.truncation_["max_dropped_relative"] == pytest.approx(want, rel=1e-9)
    # A cap of n neighbours cuts nothing and reports nothing, even when every point lies
    # within r of every other.
    near = 0.1 * s
    full = ConditionalKDE(h, backend="neighbors", tol=tol, max_neighbors=7)
    full.fit(near, a, near, a, 2)
    full.balance_statistics("observed")
    assert full.truncation_ == {"tol": tol, "max_neighbors": 7}


@pytest.mark.parametrize("h3", [0.02, 0.05])  # h3 != h1 (a pair set of its own), h3 == h1
def test_neighbors_backend_counts_its_stored_entries_by_hand(h3):
    """``nnz`` of the neighbours backend is the number of stored kernel entries: W's (pairs
    of conditioning states within h2's radius sqrt(2 h ln(1/tol)), with equal actions under
    the indicator kernel), S1's (next states within h1's radius), K3's when h3 != h1 (within
    h3's), and T = K3 W^T's (j, i with some l linking them); 300 balance points make two row
    blocks. The dense backend reports n_j * n_i (n_j = 2n with every action)."""
    rng = np.random.default_rng(4)
    n, tol, h1, h2 = 300, 1e-6, 0.05, 0.03
    s = rng.uniform(-1, 1, (n, 2))
    s2 = s + 0.05 * rng.normal(size=(n, 2))
    a, a2 = rng.integers(2, size=n), rng.integers(2, size=n)
    kde = ConditionalKDE(h1, h2, h3, backend="neighbors", tol=tol).fit(s, a, s2, a2, 2)
    st = kde.balance_statistics("observed")

    def within(x, h):
        d2 = ((x[:, None] - x[None]) ** 2).sum(-1)
        return d2 <= 2 * h * math.log(1 / tol)

    w = within(s, h2) & (a[:, None] == a[None])
    k1, k3 = within(s2, h1), within(s2, h3)
    t = (k3.astype(np.int64) @ w.T.astype(np.int64)) > 0
    want = w.sum() + k1.sum() + (k3.sum() if h3 != h1 else 0) + t.sum()
    assert 0 < t.sum() < n * n  # sparse, and not trivially so
    assert (st.backend, st.nnz) == ("neighbors", want)
    dense = ConditionalKDE(h1, h2, h3, backend="dense").fit(s, a, s2, a2, 2)
    observed, every = dense.balance_statistics("observed"), dense.balance_statistics("all_actions")
    assert (observed.backend, observed.nnz, every.nnz) == ("dense", n * n, 2 * n * n)
    # the truncation report: the neighbours backend's settings, nothing for the exact dense one
    assert kde.truncation_ == {"tol": tol, "max_neighbors": None} and dense.truncation_ == {}


def test_neighbour_cap_with_repeated_states_keeps_every_row():
    """Repeated states (here the last four, e.g. episodes that start alike) with a neighbour
    cap below their number: the cap may drop a point's own pair in favour of an equal one,
    yet every row, the last included, gets its statistics, finite, as without the cap
    where no row is capped."""
    rng = np.random.default_rng(0)
    n = 40
    s = np.stack(np.meshgrid(np.arange(8.0), np.arange(5.0)), -1).reshape(n, 2)  # 1 apart
    s[-4:] = s[-5]  # five equal states, the last rows of the data
    s2 = s.copy()  # so the next states repeat too
    a, a2 = rng.integers(2, size=n), rng.integers(2, size=n)
    fit = {"h1": 1e-4, "h2": 1e-4, "h3": 2e-4, "backend": "neighbors", "action_kernel": "gaussian"}
    capped = ConditionalKDE(**fit, max_neighbors=3).fit(s, a, s2, a2, 2)
    st = capped.balance_statistics("all_actions")
    assert st.A.shape == st.B.shape == st.C.shape == (2 * n,)
    assert np.isfinite(st.A).all() and np.isfinite(st.B).all() and (st.B > 0).all()
    assert capped.truncation_["rows_capped"] == 5 / n
    free = ConditionalKDE(**fit).fit(s, a, s2, a2, 2).balance_statistics("all_actions")
    ok = np.repeat(np.arange(n) < n - 5, 2)  # isolated points: nothing within reach is capped
    np.testing.assert_allclose(st.B[ok], free.B[ok], rtol=1e-12)
    np.testing.assert_allclose(st.A[ok], free.A[ok], rtol=1e-12)


def test_pointwise_densities_of_a_query_batch_by_brute_force():
    """T-hat and P-hat at five queries in one call (one block of rows), against the formula
    with literal bandwidths, W normalised per query; one query lies far
    from the data, where T-hat underflows but log T-hat is finite and exact; actions as a
    column, a list or (one query) a scalar give the same; a query whose action never occurs
    is refused, named, even among valid ones."""
    s, _, s2, a2 = _data(n=14, d=3, seed=5)
    a = np.random.default_rng(5).integers(2, size=14)  # action 2 never occurs
    h1, h2, h3 = 0.3, 0.5, 0.2
    kde = ConditionalKDE(h1, h2, h3).fit(s, a, s2, a2, 3)  # one block of query rows
    qs = np.vstack([s[:4] + 0.1, [[40.0, 0.0, 0.0]]])  # the last query: far from every s_k
    qa, qs2, qa2 = (
        np.array([0, 1, 1, 0, 1]),
        np.vstack([s2[3:7] - 0.2, [[0.0, 30.0, 0.0]]]),
        [0, 2, 1, 1, 0],
    )

    def log_w(q, b):  # log W_k(q, b) over the data k (indicator action kernel)
        lk = np.array(
            [-((q - s[k]) @ (q - s[k])) / (2 * h2) if a[k] == b else -np.inf for k in range(14)]
        )
        return lk - (lk.max() + np.log(np.exp(lk - lk.max()).sum()))

    def log_t(q, b, q2):
        lk = log_w(q, b) + np.array([-((q2 - s2[k]) @ (q2 - s2[k])) / (2 * h3) for k in range(14)])
        return lk.max() + np.log(np.exp(lk - lk.max()).sum()) - 1.5 * math.log(2 * math.pi * h3)

    want_log_t = [log_t(qs[q], qa[q], qs2[q]) for q in range(5)]
    # Row blocks of one query (max_block = n) only bound memory: the same numbers.
    small = ConditionalKDE(h1, h2, h3, max_block=14).fit(s, a, s2, a2, 3)
    np.testing.assert_allclose(small.log_transition_density(qs, qa, qs2), want_log_t, rtol=1e-10)
    got = kde.log_transition_density(qs, qa[:, None], qs2)
    np.testing.assert_allclose(got, want_log_t, rtol=1e-10)
    assert want_log_t[4] < -1000  # T-hat itself underflows there
    t = [
        sum(np.exp(log_w(qs[q], qa[q])[k]) * _gauss(qs2[q] - s2[k], h3, True) for k in range(14))
        for q in range(4)
    ]
    np.testing.assert_allclose(kde.transition_density(qs[:4], list(qa[:4]), qs2[:4]), t, rtol=1e-10)
    p = [
        sum(
            np.exp(log_w(qs[q], qa[q])[k])
            * _gauss(qs2[q] - s2[k], h1, True)
            * _act(qa2[q], a2[k], "indicator", h1, True, 3)
            for k in range(14)
        )
        for q in range(4)
    ]
    np.testing.assert_allclose(kde.joint_density(qs[:4], qa[:4], qs2[:4], qa2[:4]), p, rtol=1e-10)
    column = np.array(qa2[:4])[:, None]
    np.testing.assert_allclose(kde.joint_density(qs[:4], qa[:4], qs2[:4], column), p, rtol=1e-10)
    assert kde.transition_density(qs[1], 1, qs2[1])[0] == pytest.approx(t[1], rel=1e-12)
    with pytest.raises(
        CkilError,
        match=r"^a query \(s, a\) has zero kernel weight on every data tuple \(its action never occurs\)$",
    ):
        kde.transition_density(qs[:3], [0, 2, 1], qs2[:3])


def test_auto_backend_warns_before_a_large_dense_computation(monkeypatch, caplog):
    """``auto`` picks dense when the kernels reach >= 5 % of the data; above DENSE_WARN_N
    tuples it says so (O(n^2)) once, naming the way out; a narrow kernel picks neighbors."""
    from ckil.density import ckde

    monkeypatch.setattr(ckde, "DENSE_WARN_N", 2_500)
    s, a, s2, a2 = _data(n=3_000, d=2, c=2)
    wide = ConditionalKDE(4.0).fit(s, a, s2, a2, 2)
    with caplog.at_level("WARNING", logger="ckil.density"):
        assert wide.choose_backend() == "dense"
    (rec,) = caplog.records
    assert "3000 tuples" in rec.getMessage() and "backend='neighbors'" in rec.getMessage()
    caplog.clear()
    narrow = ConditionalKDE(1e-4).fit(s, a, s2, a2, 2)
    small = ConditionalKDE(4.0).fit(s[:2_000], a[:2_000], s2[:2_000], a2[:2_000], 2)
    with caplog.at_level("WARNING", logger="ckil.density"):
        assert narrow.choose_backend() == "neighbors"
        assert small.choose_backend() == "dense"  # below the threshold: no warning
    assert not caplog.records


def test_device_auto_is_cuda_when_available_else_cpu():
    """``device="auto"`` computes the dense statistics where CUDA is, else on the CPU, with
    the CPU's numbers; an explicit CUDA device without CUDA is a clear error."""
    s, a, s2, a2 = _data(n=12)
    cpu = ConditionalKDE(0.5, backend="dense", device="cpu").fit(s, a, s2, a2, 3)
    auto = ConditionalKDE(0.5, backend="dense", device="auto").fit(s, a, s2, a2, 3)
    want = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    assert auto._torch_device() == want
    st, ref = auto.balance_statistics("observed"), cpu.balance_statistics("observed")
    for got, exp in ((st.A, ref.A), (st.B, ref.B), (st.C, ref.C)):
        np.testing.assert_allclose(got, exp, rtol=1e-9)
    if not torch.cuda.is_available():
        kde = ConditionalKDE(0.5, backend="dense", device="cuda:0").fit(s, a, s2, a2, 3)
        with pytest.raises(
            ConfigError, match=r"^device 'cuda:0' requested but no CUDA device is available$"
        ):
            kde.balance_statistics("observed")


@pytest.mark.parametrize("backend", ["dense", "neighbors"])
def test_an_action_that_never_comes_next_against_brute_force(backend):
    """The expert never takes the last action as a next action a' (n_actions = 3, a' in
    {0, 1}): the statistics of every balance point, that action's included, are the brute
    force's."""
    s, a, s2, _ = _data(n=12, seed=6)
    a2 = np.random.default_rng(6).integers(2, size=12)
    kde = ConditionalKDE(
        0.5, 0.8, 0.3, action_kernel="aitchison_aitken", backend=backend, tol=1e-300
    )
    st = kde.fit(s, a, s2, a2, 3).balance_statistics("all_actions")
    A, B, C = brute_force(s, a, s2, a2, 0.5, 0.8, 0.3, "aitchison_aitken", True, "all_actions", 3)
    for got, want in ((st.A, A), (st.B, B), (st.C, C)):
        np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-12 * np.abs(want).max())


def test_overflowing_kernel_constants_are_refused_with_the_remedies():
    """Normalised kernels at h = 1e-10 in 40 dimensions: (2 pi h)^(-20) ~ 1e189, whose square
    overflows float64: ``balance_statistics`` refuses, counting the non-finite points of the
    first such statistic and naming the two remedies."""
    rng = np.random.default_rng(0)
    s = rng.normal(size=(6, 40))
    s2 = s + 0.1 * rng.normal(size=(6, 40))
    kde = ConditionalKDE(1e-10, backend="dense").fit(
        s, [0, 1, 0, 1, 0, 1], s2, [1, 0, 0, 1, 1, 0], 2
    )
    msg = (
        r"^CKDE statistic A is not finite \(inf/NaN in 6 of 6 points\): the kernel normalising "
        r"constants overflow float64; use a larger bandwidth or normalize_kernels=False$"
    )
    with pytest.raises(CkilError, match=msg):
        kde.balance_statistics("observed")
    fine = ConditionalKDE(1e-10, normalize=False, backend="dense").fit(
        s, [0, 1, 0, 1, 0, 1], s2, [1, 0, 0, 1, 1, 0], 2
    )
    assert np.isfinite(fine.balance_statistics("observed").A).all()


def test_auto_backend_rule():
    """``backend="auto"``: dense up to 2000 tuples; above that, the neighbours backend when the
    balance states have on average fewer than 5% of the next states within the largest
    kernel's truncation radius sqrt(2 h ln(1/tol)), dense otherwise. Here clusters 100 apart
    of points 0.01 apart: h1 = 1e-6 reaches no other point (radius 0.007), h2 = 1 the whole
    cluster (7.4), so each point counts its cluster's size. An explicit backend is kept."""

    def fitted(n_clusters, size, backend="auto"):
        x = np.repeat(100.0 * np.arange(n_clusters), size) + 0.01 * np.tile(
            np.arange(size), n_clusters
        )
        x = np.stack([x, np.zeros_like(x)], 1)
        a = np.arange(len(x)) % 2
        return ConditionalKDE(1e-6, 1.0, backend=backend).fit(x, a, x, 1 - a, 2)

    assert fitted(40, 50).choose_backend() == "dense"  # n = 2000, sparse as it is
    assert fitted(69, 29).choose_backend() == "neighbors"  # n = 2001
    assert fitted(21, 100).choose_backend() == "neighbors"  # n = 2100: 100 < 5% of n = 105
    assert fitted(20, 104).choose_backend() == "dense"  # n = 2080: 104 is not below 104
    assert fitted(21, 100, backend="dense").choose_backend() == "dense"
    assert fitted(2, 3, backend="neighbors").choose_backend() == "neighbors"


def _clustered(sizes):
    """States in groups 100 apart (points 0.001 apart within a group), in this order; with
    h1 = 1e-6 and h2 = 1 each state counts exactly its own group's size."""
    x = np.concatenate([100.0 * g + 0.001 * np.arange(m) for g, m in enumerate(sizes)])
    x = np.stack([x, np.zeros_like(x)], 1)
    a = np.arange(len(x)) % 2
    return ConditionalKDE(1e-6, 1.0).fit(x, a, x, 1 - a, 2)


def test_auto_backend_averages_the_neighbour_counts_of_many_states():
    """Counts that vary around the 5% line: the rule compares their mean, not one state's.
    n = 4000, 5% = 200. In A the first 3080 states sit in 14 groups of 220 (above the line
    each) and 920 are alone: mean 169.6, so ``neighbors``. In B the first 1200 states form
    one group and 2800 are alone: mean 360.7, so ``dense``. Both means are over 4 standard
    errors from the line for a sample of 200 states, so any such sample decides right. The
    clustered states of B lie inside those of A: an estimate from one state fails A if that
    state is among the first 3080 and B otherwise, whichever state it draws."""
    assert _clustered([220] * 14 + [1] * 920).choose_backend() == "neighbors"
    assert _clustered([1200] + [1] * 2800).choose_backend() == "dense"


def test_auto_backend_samples_200_distinct_states_the_same_on_every_call(monkeypatch):
    """The rule's cost is bounded and its choice reproducible: it counts the neighbours of
    200 distinct next states of the data (not all n, which costs O(n^2) exactly where the
    data are dense), and the same 200 on every call and for every fit of the same data."""
    import scipy.spatial

    queried = []

    class RecordingTree(scipy.spatial.cKDTree):
        def query_ball_point(self, x, *args, **kwargs):
            queried.append(np.array(x, copy=True))
            return super().query_ball_point(x, *args, **kwargs)

    monkeypatch.setattr(scipy.spatial, "cKDTree", RecordingTree)
    sizes = [220] * 14 + [1] * 920
    kde = _clustered(sizes)
    assert kde.choose_backend() == kde.choose_backend() == _clustered(sizes).choose_backend()
    assert len(queried) == 3
    first = queried[0]
    assert first.shape == (200, 2)
    assert len(np.unique(first, axis=0)) == 200
    assert np.isin(first[:, 0], kde.next_states_[:, 0]).all()
    for later in queried[1:]:
        np.testing.assert_array_equal(later, first)


def test_auto_backend_warning_states_the_share_the_size_and_the_way_out(monkeypatch, caplog):
    """The O(n^2) warning's numbers by hand: three groups of 1000 states, each state reaching
    its own group, i.e. 33% of the 3000 tuples; 3000^2 = 9e+06 kernel pairs."""
    from ckil.density import ckde

    monkeypatch.setattr(ckde, "DENSE_WARN_N", 2_500)
    kde = _clustered([1000, 1000, 1000])
    with caplog.at_level("WARNING", logger="ckil.density"):
        assert kde.choose_backend() == "dense"
    (rec,) = caplog.records
    assert rec.getMessage() == (
        "ckde: the kernels reach 33% of the 3000 tuples, so the statistics are computed "
        "densely (9e+06 kernel pairs, O(n^2); at this size this can take hours). "
        "backend='neighbors' with max_neighbors bounds the cost, with truncation."
    )


def test_neighbour_pairs_hold_int32_indices_and_query_on_the_callers_threads(monkeypatch):
    """The pair indices are int32 (half the memory of int64: at 10^6 points and 128
    neighbours each index array is 0.5 GB), with and without a neighbour cap; the capped
    k-d query runs on torch's thread budget (which ``ckil bench`` sets per worker), 1 or 2."""
    import scipy.spatial

    workers = []

    class RecordingTree(scipy.spatial.cKDTree):
        def query(self, x, *args, **kwargs):
            workers.append(kwargs.get("workers", 1))
            return super().query(x, *args, **kwargs)

    monkeypatch.setattr(scipy.spatial, "cKDTree", RecordingTree)
    s, a, s2, a2 = _data(n=100, d=2, c=2)
    for cap in (None, 5):
        kde = ConditionalKDE(0.05, max_neighbors=cap).fit(s, a, s2, a2, 2)
        rows, cols, d2 = kde._pairs(kde.states_, 0.5)
        assert rows.dtype == cols.dtype == np.int32 and d2.dtype == np.float64
    threads = torch.get_num_threads()
    try:
        for t in (1, 2):
            torch.set_num_threads(t)
            kde._pairs(kde.states_, 0.5)
    finally:
        torch.set_num_threads(threads)
    assert workers == [threads, 1, 2]


def test_no_dense_warning_at_exactly_the_threshold(monkeypatch, caplog):
    """The O(n^2) warning is for more than DENSE_WARN_N tuples, not for exactly that many;
    an unknown balance layout is refused, naming the choices."""
    from ckil.density import ckde

    s, a, s2, a2 = _data(n=3_000, d=2, c=2)
    monkeypatch.setattr(ckde, "DENSE_WARN_N", 3_000)
    with caplog.at_level("WARNING", logger="ckil.density"):
        assert ConditionalKDE(4.0).fit(s, a, s2, a2, 2).choose_backend() == "dense"
    assert not caplog.records
    kde = ConditionalKDE(0.5).fit(s[:5], a[:5], s2[:5], a2[:5], 2)
    msg = r"^balance_points must be one of observed, all_actions, got 'every'$"
    with pytest.raises(ConfigError, match=msg):
        kde.balance_statistics("every")


def test_fit_converts_its_inputs_and_checks_their_shapes():
    """float32 states (Gymnasium's observations) and actions as float columns give the
    float64 / integer-vector numbers exactly; states that are not (n, d), next states of
    another shape, no tuples and mismatched lengths are refused, each naming the shapes."""
    s, a, s2, a2 = _data(n=12, d=3, c=2, seed=7)
    s32, s2_32 = s.astype(np.float32), s2.astype(np.float32)
    ref = ConditionalKDE(0.5).fit(s32.astype(np.float64), a, s2_32.astype(np.float64), a2, 2)
    got = ConditionalKDE(0.5).fit(
        s32, a.astype(np.float64)[:, None], s2_32, a2.astype(np.float64)[:, None], 2
    )
    q, q2 = s[:4] + 0.05, s2[:4] - 0.05
    np.testing.assert_array_equal(
        got.log_transition_density(q, a[:4], q2), ref.log_transition_density(q, a[:4], q2)
    )
    for layout in ("observed", "all_actions"):
        st, want = got.balance_statistics(layout), ref.balance_statistics(layout)
        np.testing.assert_allclose(st.A, want.A, rtol=1e-12)
        np.testing.assert_allclose(st.C, want.C, rtol=1e-12)
    kde = ConditionalKDE(0.5)
    with pytest.raises(
        DataError, match=r"^states and next_states must both be \(n, d\); got \(12,\) and \(12,\)$"
    ):
        kde.fit(s[:, 0], a, s2[:, 0], a2, 2)
    with pytest.raises(
        DataError,
        match=r"^states and next_states must both be \(n, d\); got \(12, 3\) and \(12, 2\)$",
    ):
        kde.fit(s, a, s2[:, :2], a2, 2)
    with pytest.raises(
        DataError, match=r"^ConditionalKDE.fit needs at least one \(s, a, s', a'\) tuple$"
    ):
        kde.fit(s[:0], a[:0], s2[:0], a2[:0], 2)
    with pytest.raises(
        DataError, match=r"^length mismatch: 12 states, 11 actions, 12 next actions$"
    ):
        kde.fit(s, a[:11], s2, a2, 2)
    with pytest.raises(DataError, match=r"^states contain NaN or inf$"):
        kde.fit(np.where(s > 1, np.inf, s), a, s2, a2, 2)
    msg = r"^next_actions contain -1: pass only tuples whose next action is known$"
    with pytest.raises(DataError, match=msg):
        kde.fit(s, a, s2, np.where(a2 == 1, -1, a2), 2)
    msg = r"^backend must be one of auto, dense, neighbors, got 'sparse'$"
    with pytest.raises(ConfigError, match=msg):
        ConditionalKDE(0.5, backend="sparse").fit(s, a, s2, a2, 2)
    for tol in (0.0, 1.0):
        with pytest.raises(ConfigError, match=rf"^tol must be in \(0, 1\), got {tol}$"):
            ConditionalKDE(0.5, tol=tol).fit(s, a, s2, a2, 2)
    for h, name in (((0.0, None), "h1"), ((0.5, -1.0), "h2"), ((0.5, None, -2.0), "h3")):
        msg = rf"^bandwidth {name} must be a positive number, got {min(x for x in h if x is not None)}$"
        with pytest.raises(ConfigError, match=msg):
            ConditionalKDE(*h).fit(s, a, s2, a2, 2)
    for h, shown in ((True, "True"), ("0.5", "'0.5'"), (math.inf, "inf"), (math.nan, "nan")):
        msg = rf"^bandwidth h1 must be a positive number, got {shown}$"
        with pytest.raises(ConfigError, match=msg):  # not a number, or not finite
            ConditionalKDE(h).fit(s, a, s2, a2, 2)
    assert ConditionalKDE(0.5).fit(s, a, s2, a2).n_actions_ == 2  # inferred: largest action + 1
