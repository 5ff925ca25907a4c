"""The engine: the laws, gains, reproducibility, Lloyd's optimum, altitude policy."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import MISSIONS, make_mission, thesis_raw

from mbc_gcs.engine import Engine, gain_a, gain_c, lambda_weights
from mbc_gcs.metrics import lloyd_polish
from mbc_gcs.planner import run_trace


def starts(engine: Engine) -> np.ndarray:
    return np.array([a.start for a in engine.agents], dtype=float)


def test_mbc_with_k1_equals_pbc() -> None:
    m = make_mission(thesis_raw(9, K=1, perturbation="rademacher", smoothing=0.0, anneal=None))
    mbc = Engine(m, seed=7, variant="mbc", lookahead=False)  # the laws alone
    pbc = Engine(m, seed=7, variant="pbc")
    assert mbc.k == 1
    x = starts(mbc)
    for _ in range(40):
        # both from the same positions (rounding differences must not compound)
        ra, rb = mbc.step(x), pbc.step(x)
        np.testing.assert_allclose(ra.targets, rb.targets, rtol=0, atol=1e-9)
        np.testing.assert_allclose(ra.sigma, rb.sigma, rtol=1e-9)
        x = ra.targets
    assert np.abs(x - starts(mbc)).max() > 10  # they moved


@pytest.mark.parametrize("perturbation", ["rademacher", "hadamard", "foldover"])
def test_sigma_is_the_chain_of_j_differences(perturbation: str) -> None:
    m = make_mission(thesis_raw(9, K=6, perturbation=perturbation))
    eng = Engine(m, seed=3)
    rng = np.random.default_rng(0)
    x = np.column_stack([rng.uniform(10, 190, (9, 2)), np.full(9, 100.0)])
    # reproduce the draw with a twin engine, then build the chain by hand
    twin = Engine(m, seed=3)
    delta = twin.draw()
    a, c = twin.gains(0, 9)
    r = eng.step(x)
    xc = x[:, :2]
    chain = [xc]
    for k in range(eng.k):
        chain.append(chain[-1] + c * delta[k])
    g = eng.grid
    j = [float((((g.points[:, None, :] - p[None]) ** 2).sum(2).min(1) @ g.weights + g.total_mass * g.cell_second_moment) / g.total_mass) for p in chain]
    np.testing.assert_allclose(r.sigma, np.diff(j), rtol=1e-9, atol=1e-10)
    assert r.sigma.shape == (eng.k,)
    # the control law from those sigma
    lam = eng.lam
    u = -a / lam.sum() * np.einsum("k,k,kid->id", lam, np.diff(j) / c, delta)
    np.testing.assert_allclose(eng.mbc_control(r.sigma, delta, a, c), u, rtol=1e-9)


@pytest.mark.parametrize("perturbation,k", [("hadamard", 32), ("foldover", 64)])
def test_hadamard_signs_are_orthogonal_across_agents(perturbation: str, k: int) -> None:
    m = make_mission(thesis_raw(9, perturbation=perturbation))
    eng = Engine(m, seed=1)
    assert eng.k == k
    for _ in range(3):
        d = eng.draw().reshape(eng.k, -1)
        np.testing.assert_array_equal(d.T @ d, eng.k * np.eye(d.shape[1]))
        assert set(np.unique(d)) == {-1.0, 1.0}
        # no agent coordinate gets the all-ones column (it would carry the curvature term)
        assert np.all(np.abs(d.sum(axis=0)) < eng.k)
        if perturbation == "foldover":
            # every second step undoes the one before: the chain returns to x(t)
            np.testing.assert_array_equal(d[1::2], -d[0::2])
            assert np.all(np.abs(d.sum(axis=0)) == 0)


def test_gain_schedules() -> None:
    t = np.arange(1000)
    a = gain_a(t, 2.0, 50.0, 0.602)
    c = gain_c(t, 0.05, 0.101)
    assert a[0] == pytest.approx(2.0 / 51**0.602)
    assert c[0] == pytest.approx(0.05)
    assert c[9] == pytest.approx(0.05 / 10**0.101)
    assert np.all(np.diff(a) < 0) and np.all(np.diff(c) < 0)
    # SPSA conditions: alpha <= 1 so sum a diverges; 2(alpha - gamma) > 1 so sum (a/c)^2 converges
    assert 2 * (0.602 - 0.101) > 1
    np.testing.assert_allclose(lambda_weights(4, "flat"), [1, 1, 1, 1])
    np.testing.assert_allclose(lambda_weights(4, "geometric", 0.5), [1, 0.5, 0.25, 0.125])
    np.testing.assert_allclose(lambda_weights(4, "linear"), [1, 0.75, 0.5, 0.25])


def test_auto_gain_makes_a_lloyd_sized_first_step() -> None:
    m = make_mission(thesis_raw(9, smoothing=0.0))
    eng = Engine(m, seed=0)
    a, _ = eng.gains(0, 9)
    assert a * 2 / 9 == pytest.approx(1.0)


def test_same_seed_same_run_other_seed_other_run(mission9) -> None:
    r1 = run_trace(mission9, seed=11)
    r2 = run_trace(mission9, seed=11)
    r3 = run_trace(mission9, seed=12)
    np.testing.assert_array_equal(r1.history, r2.history)
    np.testing.assert_array_equal(r1.j, r2.j)
    assert not np.array_equal(r1.history, r3.history)


@pytest.mark.parametrize("n", [4, 9])
def test_lloyd_reaches_the_lattice_optimum(n: int) -> None:
    m = make_mission(thesis_raw(n, grid_m=2.0))
    eng = Engine(m, variant="lloyd")
    x0 = starts(eng)[:, :2]
    x, j = lloyd_polish(eng.grid, x0)
    assert j == pytest.approx(200.0**2 / (6 * n), rel=2e-3)
    side = int(round(n**0.5))
    lattice = (np.arange(side) + 0.5) * 200 / side
    for p in x:
        assert np.min(np.abs(lattice - p[0])) < 1.5 and np.min(np.abs(lattice - p[1])) < 1.5


def test_mbc_converges_and_climbs(mission9) -> None:
    r = run_trace(mission9, seed=1)
    j_opt = 200.0**2 / 54
    assert r.j[-1] < 1.02 * j_opt
    assert r.j[0] > 20 * j_opt
    np.testing.assert_allclose(r.history[-1][:, 2], 200.0)
    steps = np.linalg.norm(np.diff(r.history, axis=0), axis=2)
    assert steps.max() <= 5.0 + 1e-9


def test_altitude_caps_by_area_and_by_id() -> None:
    raw = thesis_raw(9, iterations=150)
    raw["altitude"]["aoi_caps"] = [{"min": [0, 0], "max": [135, 135], "cap_m": 100}]
    raw["altitude"]["id_caps"] = [{"ids": [9], "cap_m": 60}]
    m = make_mission(raw)
    r = run_trace(m, seed=2)
    final = r.history[-1]
    eng = Engine(m)
    zt = eng.z_targets(final)
    np.testing.assert_allclose(final[:, 2], zt, atol=1e-6)
    assert final[8, 2] == pytest.approx(60.0)
    others = np.arange(9) != 8
    in_aoi = (final[:, 0] < 135 + 10) & (final[:, 1] < 135 + 10)
    far = (final[:, 0] > 135 + 20) | (final[:, 1] > 135 + 20)
    assert in_aoi[others].sum() >= 2 and far[others].sum() >= 2
    np.testing.assert_allclose(final[in_aoi & others, 2], 100.0)
    np.testing.assert_allclose(final[far & others, 2], 200.0)
    # never above the cap over the area
    h = r.history
    over = (h[:, :, 0] > 0) & (h[:, :, 0] < 135) & (h[:, :, 1] > 0) & (h[:, :, 1] < 135) & (h[:, :, 2] > 100 + 1e-6)
    assert not over.any()


def test_bad_positions_are_rejected(mission9) -> None:
    eng = Engine(mission9)
    x = starts(eng)
    with pytest.raises(ValueError, match="shape"):
        eng.step(x[:3])
    x[2, 1] = np.nan
    with pytest.raises(ValueError, match="finite"):
        eng.step(x)


def test_inactive_agents_hold_and_others_cover(mission9) -> None:
    eng = Engine(mission9, seed=0)
    x = starts(eng)
    active = np.ones(9, dtype=bool)
    active[4] = False
    for _ in range(80):
        r = eng.step(x, active)
        np.testing.assert_array_equal(r.targets[4], x[4])
        x = r.targets
    assert len(r.mass) == 8
    assert r.mass.sum() == pytest.approx(1.0)


def test_free_volumetric_policy_spreads_in_z() -> None:
    raw = thesis_raw(8, iterations=150, grid_m=10.0)
    raw["altitude"] = {"policy": "free"}
    m = make_mission(raw)
    r = run_trace(m, seed=0)
    z = r.history[-1][:, 2]
    assert z.max() - z.min() > 50  # a 2 x 2 x 2 arrangement, not a plane
    assert r.j[-1] < 0.2 * r.j[0]


@pytest.mark.parametrize("perturbation", ["foldover", "hadamard"])
def test_the_signs_are_drawn_as_before_to_the_bit_and_laid_out_alike(perturbation: str) -> None:
    # The Hadamard signs as numpy's row and column indexing gave them: the same values from the
    # same draws, and the same memory layout (each coordinate's signs side by side), which
    # steers the order in which einsum sums the chain.
    from scipy.linalg import hadamard

    from mbc_gcs.engine import SignSource
    from mbc_gcs.mission import derive, load_mission

    m = derive(load_mission(MISSIONS / "9agents.yaml"), {"controller.perturbation": perturbation})
    for n, nc in ((9, 2), (9, 3), (40, 2)):
        src = SignSource(m, "mbc", n, nc, 7)
        rng = np.random.default_rng(7)
        h0 = hadamard(src.hadamard.shape[0]).astype(float)
        for _ in range(3):
            h = h0[rng.permutation(h0.shape[0])]
            cols = 1 + rng.permutation(h.shape[1] - 1)[: n * nc]
            codes = h[:, cols] * (rng.integers(0, 2, size=n * nc).astype(float) * 2.0 - 1.0)
            if perturbation == "foldover":
                codes = np.stack([codes, -codes], axis=1).reshape(2 * codes.shape[0], -1)
            want = codes.reshape(src.k, n, nc)
            got = src.draw()
            np.testing.assert_array_equal(got, want)
            assert got.strides == want.strides


@pytest.mark.parametrize(("k", "n", "nc", "layout"), [(64, 9, 2, "F"), (64, 9, 3, "F"), (2048, 40, 2, "F"), (20, 300, 2, "C"),
                                                     (20, 300, 2, "picked"), (64, 9, 2, "F-picked"), (1, 5, 2, "C")])
def test_the_chain_displacements_are_numpys_running_sums_to_the_bit_and_laid_out_alike(k: int, n: int, nc: int,
                                                                                      layout: str) -> None:
    # The compiled running sums against the numpy they replaced (the steps c delta summed by
    # cumsum after a zero row): the same values, and the same memory layout, which steers the
    # order of einsum's sums over the chain (Hadamard codes column by column, random signs row by row).
    from mbc_gcs.engine import chain_displacements

    signs = np.random.default_rng(k + n).choice([-1.0, 1.0], (k, n * nc))
    delta = (np.asfortranarray(signs) if layout.startswith("F") else np.ascontiguousarray(signs)).reshape(k, n, nc)
    if layout.endswith("picked"):  # the active agents' signs, as the engine takes them
        delta = delta[:, np.arange(n)]
    c = 0.0731
    want = np.concatenate([np.zeros((1, n, nc)), np.cumsum(c * delta, axis=0)])
    got = chain_displacements(delta, c)
    np.testing.assert_array_equal(got, want)
    assert got.strides == want.strides
