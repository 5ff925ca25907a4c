"""Geodesic distances among box obstacles (mbc_gcs/geodesic.py): exact against hand-computed paths,
against scipy's Dijkstra on a fine grid, and the anchor form the coverage chain will use."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from mbc_gcs.geodesic import BoxGeodesic, segments_free

WALL = [((47.0, -1.0), (53.0, 18.0)), ((47.0, 22.0), (53.0, 41.0))]  # a wall across x = 50, gap y 18-22
FIELD = ((0.0, 0.0), (100.0, 40.0))
U = [((25.0, 20.0), (75.0, 27.0)), ((25.0, 27.0), (32.0, 65.0)), ((68.0, 27.0), (75.0, 65.0))]  # opens north
U_FIELD = ((0.0, 0.0), (100.0, 90.0))


def cells(lo: tuple[float, float], hi: tuple[float, float], h: float) -> np.ndarray:
    xs = np.arange(lo[0] + h / 2, hi[0], h)
    ys = np.arange(lo[1] + h / 2, hi[1], h)
    return np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1).reshape(-1, 2)


def test_without_obstacles_it_is_the_straight_line() -> None:
    pts = cells(*FIELD, 2.0)
    g = BoxGeodesic([], pts, bounds=FIELD)
    x = np.array([12.3, 7.7])
    np.testing.assert_allclose(g.distance(x), np.linalg.norm(pts - x, axis=1), rtol=0, atol=1e-12)


def test_the_way_through_the_gap_bends_at_its_corners() -> None:
    pts = cells(*FIELD, 1.0)
    g = BoxGeodesic(WALL, pts, bounds=FIELD)
    assert len(g.corners) == 4  # the wall's ends at the field's edges have no way round
    x = np.array([20.0, 5.0])
    q = np.array([80.5, 5.5])
    k = int(np.argmin(np.linalg.norm(pts - q, axis=1)))
    by_hand = np.linalg.norm(np.array([47.0, 18.0]) - x) + 6.0 + np.linalg.norm(q - np.array([53.0, 18.0]))
    assert g.distance(x)[k] == pytest.approx(by_hand, abs=1e-5)
    # a point x sees: the straight line
    k2 = int(np.argmin(np.linalg.norm(pts - np.array([30.5, 30.5]), axis=1)))
    assert g.distance(x)[k2] == pytest.approx(np.linalg.norm(pts[k2] - x), abs=1e-12)


def _grid_dijkstra(free_fn, lo, hi, h, source):  # type: ignore[no-untyped-def]
    pts = cells(lo, hi, h)
    nx, ny = len(np.arange(lo[0] + h / 2, hi[0], h)), len(np.arange(lo[1] + h / 2, hi[1], h))
    free = free_fn(pts).reshape(nx, ny)
    idx = np.arange(nx * ny).reshape(nx, ny)
    rows, cols, w = [], [], []
    for dx, dy in ((1, 0), (0, 1), (1, 1), (1, -1), (2, 1), (1, 2), (2, -1), (1, -2)):
        a = idx[max(0, -dx):nx - max(0, dx), max(0, -dy):ny - max(0, dy)]
        b = idx[max(0, dx):nx + min(0, dx), max(0, dy):ny + min(0, dy)]
        # both ends and the midpoint free (the grid is fine against the obstacles)
        mid = 0.5 * (pts[a.ravel()] + pts[b.ravel()])
        ok = free.ravel()[a.ravel()] & free.ravel()[b.ravel()] & free_fn(mid)
        rows += list(a.ravel()[ok])
        cols += list(b.ravel()[ok])
        w += [h * float(np.hypot(dx, dy))] * int(ok.sum())
    graph = coo_matrix((w, (rows, cols)), shape=(nx * ny, nx * ny)).tocsr()
    src = int(np.argmin(np.linalg.norm(pts - source, axis=1)))
    return pts, pts[src], dijkstra(graph, directed=False, indices=src)


@pytest.mark.parametrize("boxes,field", [(WALL, FIELD), (U, U_FIELD)], ids=["wall", "u-building"])
def test_it_agrees_with_scipy_dijkstra_on_a_fine_grid(boxes, field) -> None:  # type: ignore[no-untyped-def]
    g0 = BoxGeodesic(boxes, np.zeros((0, 2)), bounds=field)
    start = np.array([50.0, 80.0]) if boxes is U else np.array([20.0, 5.0])
    pts, src, ref = _grid_dijkstra(g0.free, *field, 0.5, start)
    g = BoxGeodesic(boxes, pts, bounds=field)
    d = g.distance(src)
    reached = np.isfinite(ref)
    assert reached.mean() > 0.8
    assert np.all(np.isfinite(d[reached]))
    ratio = ref[reached] / np.maximum(d[reached], 1e-9)
    far = d[reached] > 5.0
    # the 16-neighbour grid path is never shorter than the true one, and at most ~3 % longer
    assert ratio[far].min() > 0.999 and ratio[far].max() < 1.03
    if boxes is U:  # behind the U's base, from its open side: the way round is far longer than straight
        k = int(np.argmin(np.linalg.norm(pts - np.array([50.0, 10.0]), axis=1)))
        assert d[k] > 1.4 * np.linalg.norm(pts[k] - src)


def test_the_anchor_form_gives_the_distance_near_the_agent() -> None:
    pts = cells(*FIELD, 1.0)
    g = BoxGeodesic(WALL, pts, bounds=FIELD)
    x = np.array([20.0, 5.0])
    anchor, rest = g.anchors(x)
    ok = np.isfinite(rest)  # the cells inside the wall are reached by no path
    assert np.any(rest[ok] > 0) and ok.mean() > 0.9  # some points are behind the wall
    for delta in ([0.05, 0.0], [0.0, -0.05], [0.03, 0.04]):
        x2 = x + np.array(delta)
        err = np.abs(np.linalg.norm(anchor[ok] - x2, axis=1) + rest[ok] - g.distance(x2)[ok])
        # exact wherever the best route keeps its corner; where two routes nearly tie, the switch
        # costs only second order in the step (5 cm: below 1e-4 m)
        assert np.mean(err < 1e-9) > 0.99 and err.max() < 1e-4


def test_a_closed_courtyard_cannot_be_reached() -> None:
    ring = [((20.0, 20.0), (60.0, 24.0)), ((20.0, 56.0), (60.0, 60.0)), ((20.0, 24.0), (24.0, 56.0)), ((56.0, 24.0), (60.0, 56.0))]
    pts = cells((0.0, 0.0), (80.0, 80.0), 2.0)
    g = BoxGeodesic(ring, pts, bounds=((0.0, 0.0), (80.0, 80.0)))
    d = g.distance(np.array([5.0, 5.0]))
    inside = np.all((pts > 24.0) & (pts < 56.0), axis=1)
    assert np.all(np.isinf(d[inside])) and np.all(np.isfinite(d[~inside & g.free(pts)]))


def test_segments_may_touch_a_face_but_not_cross() -> None:
    box = [(np.array([0.0, 0.0]), np.array([10.0, 10.0]))]
    a = np.array([[-5.0, 0.0], [-5.0, 5.0], [-5.0, -5.0], [5.0, 15.0]])
    b = np.array([[15.0, 0.0], [15.0, 5.0], [15.0, 15.0], [15.0, 5.0]])
    assert segments_free(a, b, box).tolist() == [True, False, False, True]


def test_the_geodesic_lloyd_step_is_the_centroid_in_the_open_and_heads_for_the_gap_behind_a_wall() -> None:
    from mbc_gcs.coverage import Box, CoverageGrid
    from mbc_gcs.geodesic import GeodesicGrid

    open_grid = CoverageGrid((0.0, 0.0), (100.0, 40.0), 1.0)
    x = np.array([[20.0, 10.0], [70.0, 30.0], [40.0, 35.0]])
    g = GeodesicGrid((0.0, 0.0), (100.0, 40.0), 1.0)
    own = g._pass(x, *g._anchors(x))  # the geodesic formulas themselves, not the straight-line fast path
    np.testing.assert_allclose(own.centroid, open_grid.full_pass(x).centroid, atol=1e-9)
    assert own.j == pytest.approx(open_grid.full_pass(x).j, rel=1e-9)

    # the wall: one agent west of it owns the whole field; its step heads for the gap (y 18-22),
    # where the straight-line centroid would pull it into the wall
    holes = [Box((48.0, 0.0), (52.0, 17.0)), Box((48.0, 23.0), (52.0, 40.0))]
    grid = CoverageGrid((0.0, 0.0), (100.0, 40.0), 1.0, density_boxes=[(Box((52.0, 0.0), (100.0, 40.0)), 4.0)], holes=holes)
    gg = GeodesicGrid((0.0, 0.0), (100.0, 40.0), 1.0, density_boxes=[(Box((52.0, 0.0), (100.0, 40.0)), 4.0)], holes=holes,
                      blocked=WALL, bounds=FIELD)
    geo = gg.geo
    one = np.array([[30.0, 5.0]])
    step = gg.full_pass(one).centroid[0]
    straight = grid.full_pass(one).centroid[0]
    assert not segments_free(one[0], straight[None], geo.boxes)[0]  # straight to it runs into the wall

    def angle_to_gap(p: np.ndarray) -> float:
        u, v = p - one[0], np.array([47.0, 18.0]) - one[0]
        return float(np.degrees(np.arccos(u @ v / np.linalg.norm(u) / np.linalg.norm(v))))

    # the geodesic step turns towards the gap's corner: far closer to its direction than the straight one
    assert angle_to_gap(step) < 5.0 and angle_to_gap(straight) > 3 * angle_to_gap(step)


# -- the geodesic grid and the engine --------------------------------------------------------
def _chain(rng: np.random.Generator, n: int, k: int) -> np.ndarray:
    d = 0.05 * rng.choice([-1.0, 1.0], (k, n, 2))
    steps = np.stack([d, -d], axis=1).reshape(2 * k, n, 2)  # a foldover chain
    return np.concatenate([np.zeros((1, n, 2)), np.cumsum(steps, axis=0)])


def test_the_geodesic_grid_is_the_straight_line_grid_when_nothing_blocks_and_exact_along_the_chain() -> None:
    from mbc_gcs.coverage import Box, CoverageGrid
    from mbc_gcs.geodesic import GeodesicGrid

    dens = [(Box((52.0, 0.0), (100.0, 40.0)), 4.0)]
    rng = np.random.default_rng(3)
    x = rng.uniform((0.0, 0.0), (40.0, 40.0), (6, 2))
    disp = _chain(rng, 6, 16)
    e = CoverageGrid((0.0, 0.0), (100.0, 40.0), 1.0, density_boxes=dens)
    g0 = GeodesicGrid((0.0, 0.0), (100.0, 40.0), 1.0, density_boxes=dens)
    assert g0.full_pass(x).j == e.full_pass(x).j
    np.testing.assert_array_equal(g0.chain_values(x, disp)[0], e.chain_values(x, disp)[0])
    holes = [Box((48.0, 0.0), (52.0, 17.0)), Box((48.0, 23.0), (52.0, 40.0))]
    g = GeodesicGrid((0.0, 0.0), (100.0, 40.0), 1.0, density_boxes=dens, holes=holes, blocked=WALL)
    chain, _ = g.chain_values(x, disp)
    brute = np.array([g.full_pass(x + d).j for d in disp])
    sigma_chain, sigma_brute = np.diff(chain), np.diff(brute)
    # what MBC broadcasts (the differences along the chain) matches a full evaluation per configuration
    assert np.abs(sigma_chain - sigma_brute).max() < 1e-4 * np.abs(sigma_brute).max()
    assert g.full_pass(x).j > e.full_pass(x).j  # the way round is longer than through the wall


def test_the_metric_is_geodesic_where_an_obstacle_reaches_the_flight_altitude() -> None:
    from conftest import MISSIONS

    from mbc_gcs.engine import build_grid
    from mbc_gcs.geodesic import GeodesicGrid
    from mbc_gcs.mission import load_mission

    want = {"wall-gap": "geodesic", "u-building": "geodesic", "l-street": "geodesic", "row": "geodesic", "tower": "geodesic",
            "buildings": "euclidean", "9agents": "euclidean", "aoi-altitude": "euclidean", "volume": "euclidean",
            "planar-2d": "euclidean", "id-altitude": "euclidean"}
    for name, metric in want.items():
        m = load_mission(MISSIONS / f"{name}.yaml")
        assert m.metric == metric, name
        assert isinstance(build_grid(m), GeodesicGrid) == (metric == "geodesic"), name


def test_in_space_the_way_goes_over_a_low_wall_within_a_fraction_of_the_node_spacing() -> None:
    from scipy.optimize import minimize

    from mbc_gcs.geodesic import box_nodes

    # a wall across the whole field (grown: x 27-33, y -1-41, z up to 16): the only way is over it
    wall = [((27.0, -1.0, -1.0), (33.0, 41.0, 16.0))]
    lo, hi = (0.0, 0.0, 0.0), (60.0, 40.0, 30.0)
    pts = np.stack(np.meshgrid(np.arange(1.0, 60, 2), np.arange(1.0, 40, 2), np.arange(1.0, 30, 2), indexing="ij"), -1).reshape(-1, 3)
    g = BoxGeodesic(wall, pts, bounds=(lo, hi), spacing=2.0)
    assert len(box_nodes(np.array(wall[0][0]), np.array(wall[0][1]), 2.0)) == 8 + 4 * (8 + 8 + 2)
    assert np.all(g.corners[:, 2] > 16.0 - 1e-5) and len(g.corners) == 16  # only the top edges inside the field
    x = np.array([10.0, 12.0, 5.0])
    d = g.distance(x)
    for q in (np.array([45.0, 31.0, 3.0]), np.array([55.0, 5.0, 25.0]), np.array([35.0, 20.0, 1.0])):
        k = int(np.argmin(np.linalg.norm(pts - q, axis=1)))
        p = pts[k]

        def over(y: np.ndarray, p: np.ndarray = p) -> float:  # up to the near top edge, across, down
            a, b = np.array([27.0, y[0], 16.0]), np.array([33.0, y[1], 16.0])
            return float(np.linalg.norm(a - x) + np.linalg.norm(b - a) + np.linalg.norm(p - b))

        def near(y: np.ndarray, p: np.ndarray = p) -> float:  # over the near edge, then straight (a cell above the top)
            a = np.array([27.0, y[0], 16.0])
            return float(np.linalg.norm(a - x) + np.linalg.norm(p - a))

        exact = minimize(over, x0=[20.0, 20.0], bounds=[(0.0, 40.0)] * 2, method="L-BFGS-B").fun
        r = minimize(near, x0=[20.0], bounds=[(0.0, 40.0)], method="L-BFGS-B")
        if segments_free(np.array([27.0 - 1e-6, r.x[0], 16.0 + 1e-6]), p[None, :], wall)[0]:
            exact = min(exact, r.fun)
        assert exact - 1e-6 <= d[k] <= exact * 1.01  # never shorter, within 1 %
    # a cell x sees: the straight line
    k = int(np.argmin(np.linalg.norm(pts - np.array([20.0, 30.0, 25.0]), axis=1)))
    assert d[k] == pytest.approx(np.linalg.norm(pts[k] - x), abs=1e-12)


def test_a_volume_with_obstacles_is_geodesic_by_default_and_a_too_large_one_is_refused_with_a_clear_line() -> None:
    from conftest import MISSIONS, make_mission, thesis_raw

    from mbc_gcs.mission import MissionError, load_mission

    m = load_mission(MISSIONS / "wall-volume.yaml")
    assert m.altitude.policy == "free" and m.metric == "geodesic" and m.relocation
    assert load_mission(MISSIONS / "volume.yaml").metric == "euclidean"  # no obstacle
    raw = thesis_raw(4, metric="geodesic")
    raw["altitude"] = {"policy": "free"}
    raw["controller"]["grid_m"] = 2.0  # 1 million cells of a 200 m cube
    raw["obstacles"] = [{"name": f"b{i}", "min": [20 + 40 * i, 50, 0], "max": [40 + 40 * i, 150, 60]} for i in range(4)]
    with pytest.raises(MissionError) as err:
        make_mission(raw)
    assert any(p.startswith("controller.metric: geodesic would keep") and "raise controller.grid_m" in p
               for p in err.value.problems)
    raw["controller"]["metric"] = "auto"  # auto falls back to straight lines there
    assert make_mission(raw).metric == "euclidean"


def test_mbc_covers_a_volume_over_a_wall_it_cannot_go_round() -> None:
    from conftest import MISSIONS

    from mbc_gcs.mission import derive, load_mission
    from mbc_gcs.planner import run_plan

    m = derive(load_mission(MISSIONS / "wall-volume.yaml"), {"controller.iterations": 200})
    res = run_plan(m, seed=0, reference=False)
    final = res.run.history[-1]
    assert np.count_nonzero(final[:, 0] > 33.0) >= 3  # over the wall to the weighted side
    mt = res.metrics
    assert mt["obstacle_violations"] == 0 and mt["separation_violations"] == 0 and mt["geofence_violations"] == 0
    assert mt["j_ratio"] <= 1.05  # straight-line MBC: 3.4 in its own metric, agents against the wall


def no_lookahead(path: Path) -> str:
    """A mission file's text with ``controller.lookahead: null`` (each iteration's step flown)."""
    raw = yaml.safe_load(path.read_text())
    raw.setdefault("controller", {})["lookahead"] = None
    return yaml.safe_dump(raw)


def test_mbc_goes_through_the_gap_in_the_wall(tmp_path) -> None:  # type: ignore[no-untyped-def]
    import json
    import subprocess
    import sys

    from conftest import MISSIONS

    # as a user plans it: the relocation is printed, summary.json lists it (each iteration's step
    # flown: with the lookahead the agents find the gap without one, tests/test_lookahead.py)
    path = tmp_path / "wall-gap.yaml"
    path.write_text(no_lookahead(MISSIONS / "wall-gap.yaml"))
    proc = subprocess.run([sys.executable, "-m", "mbc_gcs", "plan", str(path), "--no-plots",
                           "--no-reference", "--out", str(tmp_path / "plan")], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    summ = json.loads((tmp_path / "plan" / "summary.json").read_text())
    final = np.array(list(summ["final_positions_enu"].values()))
    assert np.count_nonzero(final[:, 0] > 53.0) == 4  # the optimum's split: four on the weighted side
    assert summ["obstacle_violations"] == 0 and summ["separation_violations"] == 0 and summ["geofence_violations"] == 0
    # straight-line MBC ends 13.7 times the geodesic optimum here, geodesic MBC without relocation
    # 1.22 (three agents on each side; bench/geodesic.py)
    assert summ["j_ratio"] <= 1.05
    assert summ["relocation"] is True and summ["relocations"]
    first = summ["relocations"][0]
    assert first["from"][0] < 47.0 < 53.0 < first["to"][0] and first["j_polished_after"] < first["j_polished_before"]
    assert f"relocation at iteration {first['iteration']}: agent {first['id']} (" in proc.stdout
