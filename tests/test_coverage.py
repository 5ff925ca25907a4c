"""The coverage grid: exact chain evaluation, closed forms, density and holes."""

from __future__ import annotations

import numpy as np
import pytest

from mbc_gcs.coverage import Box, CoverageGrid


def brute_j(grid: CoverageGrid, x: np.ndarray) -> float:
    """An independent float64 reference: sum_q w_q min_i |q - x_i|^2 plus the cell moment."""
    d2 = ((grid.points[:, None, :] - x[None, :, :]) ** 2).sum(axis=2)
    return float(d2.min(axis=1) @ grid.weights + grid.total_mass * grid.cell_second_moment)


@pytest.mark.parametrize("n", [2, 3])
def test_chain_values_equal_brute_force(n: int) -> None:
    rng = np.random.default_rng(3)
    grid = CoverageGrid(
        [0.0] * n,
        [100.0] * n,
        5.0 if n == 3 else 2.0,
        density_boxes=[(Box((0.0,) * n, (40.0,) * n), 3.0)],
        holes=[Box((60.0,) * n, (80.0,) * n)],
    )
    x = rng.uniform(0, 100, (7, n))
    steps = rng.choice([-1.0, 1.0], (12, 7, n)) * 0.3
    disp = np.concatenate([np.zeros((1, 7, n)), np.cumsum(steps, axis=0)])
    fast, base = grid.chain_values(x, disp)
    ref = np.array([brute_j(grid, x + d) for d in disp])
    np.testing.assert_allclose(fast, ref, rtol=1e-12)
    # the differences (what is broadcast) too, relative to their own size
    np.testing.assert_allclose(np.diff(fast), np.diff(ref), rtol=0, atol=1e-9 * np.abs(ref).max())
    assert base.j == pytest.approx(ref[0], rel=1e-12)


def test_chain_values_large_displacements_still_exact() -> None:
    rng = np.random.default_rng(4)
    grid = CoverageGrid([0, 0], [50, 50], 1.0)
    x = rng.uniform(0, 50, (5, 2))
    disp = rng.normal(0, 5.0, (6, 5, 2))
    disp[0] = 0
    fast, _ = grid.chain_values(x, disp)
    np.testing.assert_allclose(fast, [brute_j(grid, x + d) for d in disp], rtol=1e-12)


@pytest.mark.parametrize(("agents", "n", "step_m"), [(30, 2, 0.4), (80, 2, 0.4), (80, 2, 3.0), (60, 3, 1.0)])
def test_many_agent_chain_equals_brute_force(agents: int, n: int, step_m: float) -> None:
    # Above 24 agents the cells near a boundary are done against their nearest few agents only
    # (above 48 taken from the base pass's k-d tree); cells with two, three or more candidates,
    # and cells whose candidates are incomplete, all occur with these steps.
    rng = np.random.default_rng(agents + n)
    grid = CoverageGrid([0.0] * n, [100.0] * n, 2.0 if n == 2 else 5.0, holes=[Box((60.0,) * n, (80.0,) * n)])
    x = rng.uniform(0, 100, (agents, n))
    steps = rng.choice([-1.0, 1.0], (9, agents, n)) * step_m
    disp = np.concatenate([np.zeros((1, agents, n)), np.cumsum(steps, axis=0)])
    fast, base = grid.chain_values(x, disp)
    assert (base.near is not None) == (agents > 48)
    ref = np.array([brute_j(grid, x + d) for d in disp])
    np.testing.assert_allclose(fast, ref, rtol=1e-12)
    np.testing.assert_allclose(np.diff(fast), np.diff(ref), rtol=0, atol=1e-9 * np.abs(ref).max())


@pytest.mark.parametrize(("dims", "agents"), [(2, 400), (3, 150), (2, 60)])
def test_the_reach_search_finds_every_agent_within_reach_of_the_nearest(dims: int, agents: int) -> None:
    # For every point: the agents whose distance is within `reach` of the nearest one's (all of
    # them when there are at most kc, else only that there are more), as a check of every agent
    # gives; points inside and outside the agents' box, some agents stacked.
    from mbc_gcs.coverage import _reach_candidates

    rng = np.random.default_rng(dims * 7 + agents)
    hi = np.array([200.0, 150.0, 30.0][:dims])
    x = rng.uniform(0.0, hi, (agents, dims))
    x[: agents // 10] = x[0]
    q = rng.uniform(-30.0, hi + 30.0, (500, dims))
    d = np.sqrt(np.sum((q[:, None, :] - x[None, :, :]) ** 2, axis=2))
    d0 = d.min(axis=1)
    kc = 8
    seen = set()
    for reach in (1e-3, 2.0, 9.0, 40.0):
        cand, count = _reach_candidates(q, x, d0, reach, kc)
        within = d - d0[:, None] <= reach
        true = within.sum(axis=1)
        np.testing.assert_array_equal(count, np.minimum(true, kc + 1))
        for u in np.flatnonzero(true <= kc):
            assert set(cand[u, : count[u]].tolist()) == set(np.flatnonzero(within[u]).tolist())
        seen |= {int(min(t, kc + 1)) for t in true}
    assert {1, 2, 3, kc + 1} <= seen  # one, a few and too many candidates all occurred


@pytest.mark.parametrize("side", [2, 4])
def test_lattice_matches_closed_form(side: int) -> None:
    """A side x side lattice on a square of side L: J = L^4 / (6 N)."""
    L = 200.0
    n = side * side
    grid = CoverageGrid([0, 0], [L, L], 2.0)  # cell edges on the Voronoi boundaries
    c = (np.arange(side) + 0.5) * L / side
    x = np.array([(a, b) for a in c for b in c])
    assert grid.value(x) == pytest.approx(L**4 / (6 * n), rel=1e-12)


def test_lattice_of_nine_close_to_closed_form_and_refined_closer() -> None:
    L = 200.0
    grid = CoverageGrid([0, 0], [L, L], 2.0)
    c = (np.arange(3) + 0.5) * L / 3
    x = np.array([(a, b) for a in c for b in c])
    exact = L**4 / 54
    mid = grid.value(x)
    fine = grid.refined_value(x)
    assert abs(mid / exact - 1) < 1e-3
    assert abs(fine / exact - 1) < abs(mid / exact - 1) / 4


def test_cube_lattice_closed_form_3d() -> None:
    """2 x 2 x 2 lattice in a cube: J = 3 * L^2 / (12 * 4) per unit volume (each axis (L/2)^2 / 12)."""
    L = 100.0
    grid = CoverageGrid([0, 0, 0], [L, L, L], 5.0)
    c = np.array([25.0, 75.0])
    x = np.array([(a, b, d) for a in c for b in c for d in c])
    assert grid.value(x) / grid.total_mass == pytest.approx(3 * (L / 2) ** 2 / 12, rel=1e-12)


def test_density_box_and_hole_masses() -> None:
    grid = CoverageGrid([0, 0], [10, 10], 1.0, density_boxes=[(Box((0, 0), (5, 10)), 3.0)], holes=[Box((8.5, 0), (10, 10))])
    # left half weight 3 (50 m^2 x 3), right half weight 1 minus the 1.5 m wide hole
    assert grid.total_mass == pytest.approx(150 + 35)


def test_empty_density_is_an_error() -> None:
    with pytest.raises(ValueError, match="no mass"):
        CoverageGrid([0, 0], [10, 10], 1.0, holes=[Box((0, 0), (10, 10))])


@pytest.mark.parametrize("n", [2, 3])
def test_the_compiled_sweep_is_the_python_sweep_and_the_brute_force_owner(n: int) -> None:
    """The full pass's sweep over agents runs compiled (numba): interpreted it gives the same
    owners, distances and sums to the bit (ties included), and every owner is a nearest agent."""
    import mbc_gcs.coverage as cov

    compiled = cov._sweep
    python = getattr(compiled, "py_func", None)
    if python is None:
        pytest.skip("numba is not installed: the sweep runs as Python")
    rng = np.random.default_rng(n)
    grid = CoverageGrid([0, 0], [60, 40], 2.0) if n == 2 else CoverageGrid([0, 0, 0], [30, 20, 16], 2.0)
    for agents in (1, 2, 7, 30):
        x = rng.uniform(-5, 65, (agents, n))
        if agents > 2:
            x[2] = x[1]  # two agents at one place: the first keeps the cells
        runs = []
        for fn in (compiled, python):
            cov._sweep = fn
            try:
                runs.append(grid.full_pass(x))
            finally:
                cov._sweep = compiled
        a, b = runs
        for name in ("owner", "best_d2", "gap_d", "mass", "moment", "spread", "centroid"):
            assert np.array_equal(getattr(a, name), getattr(b, name)), (agents, name)
        assert a.j == b.j
        d2 = ((grid.points[:, None, :] - x[None, :, :]) ** 2).sum(axis=2)
        nearest = d2.min(axis=1)
        assert np.allclose(d2[np.arange(len(d2)), a.owner], nearest, rtol=1e-5, atol=1e-4)
        if agents > 2:
            assert not np.any(a.owner == 2)


@pytest.mark.parametrize("n", [2, 3])
def test_the_sweep_is_the_vectorised_numpy_sweep_to_the_bit(n: int) -> None:
    # The compiled sweep against the numpy one it replaced (agent by agent over the whole grid
    # in float32, sums by np.bincount): owners, distances, gaps and sums to the bit.
    from mbc_gcs.coverage import _sweep

    rng = np.random.default_rng(10 + n)
    grid = CoverageGrid([0, 0], [60, 44], 2.0) if n == 2 else CoverageGrid([0, 0, 0], [30, 22, 16], 2.0)
    shape = tuple(len(a) for a in grid.axes)
    for agents in (1, 3, 9, 40):
        x = rng.uniform(-5, 65, (agents, n))
        if agents > 2:
            x[2] = x[1]
        f = grid._sq_dist_fields(x)
        d = [f[0][i][:, None, None] + f[1][i][None, :, None] + (f[2][i][None, None, :] if n == 3 else np.float32(0))
             for i in range(agents)]
        best = d[0].copy()
        second = np.full(best.shape, np.inf, dtype=np.float32)
        own = np.zeros(best.shape, dtype=np.intp)
        for i in range(1, agents):
            second = np.minimum(second, np.maximum(best, d[i]))
            lt = d[i] < best
            own = np.where(lt, i, own)
            best = np.where(lt, d[i], best)
        own, best, second = own.reshape(-1), best.reshape(-1), second.reshape(-1)
        assert best.shape[0] == int(np.prod(shape))
        f2 = f[2] if n == 3 else np.zeros((agents, 1), dtype=np.float32)
        owner, best32, gap, mass, moment, q2sum = _sweep(f[0], f[1], f2, grid.weights, grid._wpoints, grid._wq2)
        np.testing.assert_array_equal(owner, own)
        np.testing.assert_array_equal(best32, best)
        if agents > 1:
            np.testing.assert_array_equal(gap, np.sqrt(second.astype(float)) - np.sqrt(best.astype(float)))
        np.testing.assert_array_equal(mass, np.bincount(own, weights=grid.weights, minlength=agents))
        for k in range(n):
            np.testing.assert_array_equal(moment[:, k], np.bincount(own, weights=grid._wpoints[:, k], minlength=agents))
        np.testing.assert_array_equal(q2sum, np.bincount(own, weights=grid._wq2, minlength=agents))


@pytest.mark.parametrize(("dims", "agents", "k"), [(2, 1024, 3), (2, 60, 9), (3, 300, 3), (3, 100, 9), (2, 5, 8)])
def test_the_bucket_search_finds_the_nearest_agents_as_the_k_d_tree_does(dims: int, agents: int, k: int) -> None:
    # Random agents (some outside the grid's box, some stacked in a thin layer): the same
    # distances to the bit and the same indices as cKDTree, padded with inf and N past the N-th.
    from scipy.spatial import cKDTree

    from mbc_gcs.coverage import _knn

    rng = np.random.default_rng(dims * 1000 + agents)
    hi = np.array([200.0, 150.0, 30.0][:dims])
    x = rng.uniform(-20.0, 1.1 * hi, (agents, dims))
    x[: agents // 4, -1] = 7.5  # a layer: many agents at one altitude (one coordinate)
    pts = CoverageGrid(np.zeros(dims), hi, 4.0 if dims == 2 else 6.0).points
    d_ref, i_ref = cKDTree(x).query(pts, k=k)
    d, i = _knn(pts, x, k)
    np.testing.assert_array_equal(d, d_ref)
    np.testing.assert_array_equal(i, i_ref)


def test_the_bucket_search_gives_equidistant_agents_in_index_order() -> None:
    # Two agents at one spot (one above the other, seen from the ground) and a symmetric pair:
    # every cell lists them lower index first, whatever order they were bucketed in.
    from mbc_gcs.coverage import _knn

    x = np.array([[50.0, 50.0], [10.0, 10.0], [50.0, 50.0], [30.0, 70.0], [70.0, 30.0]])
    x = np.vstack([x, np.random.default_rng(0).uniform(0.0, 100.0, (60, 2)) + 200.0])
    pts = CoverageGrid([0.0, 0.0], [100.0, 100.0], 5.0).points
    d, i = _knn(pts, x, 3)
    for row_d, row_i in zip(d, i):
        for s in range(2):
            if row_d[s] == row_d[s + 1]:
                assert row_i[s] < row_i[s + 1]
    cell = int(np.flatnonzero(np.all(np.abs(pts - [52.5, 52.5]) < 1e-9, axis=1))[0])
    assert i[cell, :2].tolist() == [0, 2]
