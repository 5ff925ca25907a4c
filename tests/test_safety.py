"""The safety filter: its guarantee under random proposals, obstacles, NaN, the fence."""

from __future__ import annotations

import numpy as np
import pytest

from mbc_gcs.safety import SafetyFilter, segment_box_hits, swept_min_distance


def make_filter(**kw) -> SafetyFilter:
    args = dict(
        fence_lo=np.array([0.0, 0.0, 0.0]),
        fence_hi=np.array([100.0, 100.0, 60.0]),
        fence_margin_m=2.0,
        obstacles=[(np.array([40.0, 40.0, 0.0]), np.array([60.0, 60.0, 40.0]))],
        obstacle_margin_m=1.0,
        min_separation_m=4.0,
        step_cap_m=5.0,
    )
    args.update(kw)
    return SafetyFilter(**args)


def valid_start(rng: np.random.Generator, f: SafetyFilter, n: int) -> np.ndarray:
    pts: list[np.ndarray] = []
    while len(pts) < n:
        p = rng.uniform(f.keep_lo, f.keep_hi)
        if any(np.all((p >= lo) & (p <= hi)) for lo, hi in f.no_go):
            continue
        if all(np.linalg.norm(p - q) >= f.d_s for q in pts):
            pts.append(p)
    return np.array(pts)


def check(f: SafetyFilter, x: np.ndarray, p: np.ndarray) -> None:
    assert np.all(np.linalg.norm(p - x, axis=1) <= f.cap + 1e-9)
    assert np.all(p >= f.keep_lo - 1e-9) and np.all(p <= f.keep_hi + 1e-9)
    for lo, hi in f.no_go:
        hit, _, _, inside = segment_box_hits(x, p, lo, hi)
        assert not hit.any()
    n = len(x)
    iu, ju = np.triu_indices(n, 1)
    sw = swept_min_distance(x, p, np.stack([iu, ju], 1))
    assert sw.min() >= f.d_s - 1e-9


def test_random_proposals_never_break_a_rule() -> None:
    rng = np.random.default_rng(0)
    f = make_filter()
    for trial in range(60):
        x = valid_start(rng, f, 12)
        for _ in range(10):
            # aggressive proposals: long steps, towards each other, into the obstacle
            p = x + rng.normal(0, 8.0, x.shape)
            if trial % 3 == 0:
                p = x + (np.array([50.0, 50.0, 20.0]) - x) * rng.uniform(0.2, 1.0)
            out, rep = f.apply(x, p)
            check(f, x, out)
            x = out


def test_blocked_step_slides_along_the_obstacle() -> None:
    f = make_filter(min_separation_m=0.0)
    x = np.array([[35.0, 50.0, 10.0]])
    p = np.array([[39.5, 52.0, 10.0]])  # into the grown box (face at x = 39), moving in y too
    out, rep = f.apply(x, p)
    assert rep.slid == 1
    assert out[0, 0] < 39.0
    assert out[0, 1] == pytest.approx(52.0)  # the y motion survives


def test_nan_and_huge_proposals_hold_or_are_capped() -> None:
    f = make_filter()
    x = np.array([[10.0, 10.0, 10.0], [30.0, 10.0, 10.0]])
    p = np.array([[np.nan, 10.0, 10.0], [1e9, 1e9, -1e9]])
    out, rep = f.apply(x, p)
    np.testing.assert_array_equal(out[0], x[0])
    assert 0 in rep.held
    assert np.linalg.norm(out[1] - x[1]) <= 5.0 + 1e-9
    check(f, x, out)


def test_crossing_agents_are_kept_apart_along_the_way() -> None:
    f = make_filter(obstacles=[], step_cap_m=10.0)
    x = np.array([[20.0, 20.0, 20.0], [28.0, 20.0, 20.0]])
    p = np.array([[28.0, 20.0, 20.0], [20.0, 20.0, 20.0]])  # swap: endpoints fine, paths cross
    out, _ = f.apply(x, p)
    check(f, x, out)


def test_an_agent_inside_an_obstacle_is_only_let_out() -> None:
    f = make_filter(min_separation_m=0.0)
    x = np.array([[45.0, 50.0, 20.0]])  # inside (a measured position after a gust)
    out, _ = f.apply(x, x + np.array([[2.0, 0.0, 0.0]]))
    assert out[0, 0] < 39.0 + 1e-6 or np.array_equal(out, x)


def test_swept_min_distance_closed_form() -> None:
    x = np.array([[0.0, 0, 0], [10.0, 1.0, 0]])
    p = np.array([[10.0, 0, 0], [0.0, 1.0, 0]])
    d = swept_min_distance(x, p, np.array([[0, 1]]))
    assert d[0] == pytest.approx(1.0)


def test_a_pair_at_the_separation_distance_climbs_together_instead_of_holding_each_other() -> None:
    # Two agents exactly min_separation_m apart at 5 m, each asked to climb 4 m and to swing
    # sideways past the other: the ends are far enough apart, but the straight segments come
    # within 4.85 m. Held in place, they would ask the same again next iteration, for good
    # (seen with PBC on 16 agents: two agents stuck at 5 m for 500 iterations).
    f = make_filter(min_separation_m=5.0, obstacles=[])
    x = np.array([[10.0, 10.0, 5.0], [15.0, 10.0, 5.0]])
    p = x + np.array([[0.5, 2.0, 4.0], [-0.5, -2.0, 4.0]])
    assert swept_min_distance(x, p, np.array([[0, 1]]))[0] < 5.0
    out, rep = f.apply(x, p)
    check(f, x, out)
    assert rep.held == []
    np.testing.assert_allclose(out - x, [[0.0, 0.0, 4.0], [0.0, 0.0, 4.0]])


def test_a_nan_proposal_holds_exactly_when_neighbours_crowd_it() -> None:
    # The passes before the fallback (push apart, move together) move every agent, the one with
    # a NaN proposal too; it must still end where it is, and the commands keep every rule. Random
    # crowded teams, one NaN proposal each (a filter that let the pushed agent go kept broken
    # pairs: 16 of 1,500 such calls).
    rng = np.random.default_rng(3)
    f = make_filter(obstacles=[], min_separation_m=4.0)
    for _ in range(40):
        x = valid_start(rng, make_filter(obstacles=[], min_separation_m=4.0, fence_hi=np.array([30.0, 30.0, 20.0])), 14)
        p = x + rng.normal(0.0, 3.0, x.shape)
        k = int(rng.integers(len(x)))
        p[k] = np.nan
        out, rep = f.apply(x, p)
        np.testing.assert_array_equal(out[k], x[k])
        assert k in rep.held
        check(f, x, out)


def _hold_pairs_reference(x, p, held, cand, floor, broken) -> None:  # type: ignore[no-untyped-def]
    """The fallback's pair loop as numpy wrote it before it was compiled: every round checks
    every candidate pair again."""
    n = len(x)
    ci, cj = cand[:, 0], cand[:, 1]
    while True:
        bp = np.flatnonzero(broken)
        if bp.size == 0:
            return
        bi, bj = ci[bp], cj[bp]
        on_held = held[bi] | held[bj]
        if np.any(on_held):
            hold = np.unique(np.concatenate([bi[on_held], bj[on_held]]))
            hold = hold[~held[hold]]
        else:
            count = np.bincount(np.concatenate([bi, bj]), minlength=n)
            hold = np.array([n - 1 - int(np.argmax(count[::-1]))])
        held[hold] = True
        p[hold] = x[hold]
        broken[:] = swept_min_distance(x, p, cand) < floor


@pytest.mark.parametrize("n", [30, 200])
def test_the_compiled_fallback_holds_as_the_numpy_loop_did(n: int) -> None:
    # Crowded random teams with wild proposals: the compiled loop holds the same agents and
    # gives the same commands to the bit as a loop that checks every pair each round.
    from mbc_gcs import safety

    rng = np.random.default_rng(11)
    held_any = 0
    for _ in range(30):
        side = 3.0 * np.sqrt(n)
        x = rng.uniform(0.0, side, (n, 3))
        p = x + rng.normal(0.0, 2.5, x.shape)
        f = make_filter(obstacles=[], min_separation_m=2.0, fence_hi=np.array([side, side, side]))
        held = rng.random(n) < 0.05
        p[held] = x[held]
        cand, floor, broken = f._pair_check(x, p, None)
        p_ref, held_ref, broken_ref = p.copy(), held.copy(), broken.copy()
        _hold_pairs_reference(x, p_ref, held_ref, cand, floor, broken_ref)
        safety._hold_pairs(x, p, held, np.ascontiguousarray(cand), floor, broken)
        np.testing.assert_array_equal(held, held_ref)
        np.testing.assert_array_equal(p, p_ref)
        assert not broken.any()
        held_any += int(held.sum())
    assert held_any > 30 * n * 0.05 * 1.5  # the loop did hold agents beyond those held on entry


def test_the_compiled_swept_distance_is_the_numpy_one_to_the_bit() -> None:
    from mbc_gcs.safety import _swept_numpy

    rng = np.random.default_rng(5)
    x = rng.uniform(-50.0, 50.0, (300, 3))
    p = x + rng.normal(0.0, 3.0, x.shape)
    p[::7] = x[::7]  # some agents hold: parallel or zero relative steps
    p[1::11] = x[1::11] + 1.5  # some move together: dd == 0
    iu, ju = np.triu_indices(300, 1)
    pairs = np.stack([iu, ju], axis=1)
    np.testing.assert_array_equal(swept_min_distance(x, p, pairs), _swept_numpy(x, p, pairs))


def _push_reference(p, movable, d_s):  # type: ignore[no-untyped-def]
    """The push rounds as numpy wrote them before they were compiled (pairs by brute force)."""
    def within(q, r):  # type: ignore[no-untyped-def]
        iu, ju = np.triu_indices(len(q), 1)
        keep = np.sum((q[iu] - q[ju]) ** 2, axis=1) < r * r
        return np.stack([iu[keep], ju[keep]], axis=1)

    pushed = np.zeros(len(p), dtype=bool)
    p0 = p
    cand = within(p0, d_s + 2.0)
    for _ in range(6):
        if float(np.max(np.abs(p - p0), initial=0.0)) * np.sqrt(3.0) > 1.0:
            p0 = p
            cand = within(p0, d_s + 2.0)
        r = p[cand[:, 0]] - p[cand[:, 1]]
        dist = np.sqrt(np.sum(r * r, axis=1))
        close = dist < d_s
        if not close.any():
            break
        pairs, r, dist = cand[close], r[close], dist[close]
        i, j = pairs[:, 0], pairs[:, 1]
        e = np.where(dist[:, None] > 1e-9, r / np.maximum(dist, 1e-9)[:, None], [1.0, 0, 0])
        overlap = d_s - dist + 2e-3
        wi, wj = movable[i].astype(float), movable[j].astype(float)
        tot = wi + wj
        ok = tot > 0
        share_i = np.where(ok, wi / np.where(ok, tot, 1), 0)
        share_j = np.where(ok, wj / np.where(ok, tot, 1), 0)
        delta = np.zeros_like(p)
        np.add.at(delta, i, e * (overlap * share_i)[:, None])
        np.add.at(delta, j, -e * (overlap * share_j)[:, None])
        p = p + delta
        pushed[i[share_i > 0]] = True
        pushed[j[share_j > 0]] = True
    return p, pushed


@pytest.mark.parametrize("n", [2, 9, 40])
def test_the_compiled_push_is_the_numpy_one_to_the_bit(n: int) -> None:
    # Crowded teams (some agents on one spot, some not movable): the same positions to the bit
    # and the same agents pushed as the numpy rounds (whose pairs came in the same order).
    from mbc_gcs.safety import _push_rounds

    rng = np.random.default_rng(n)
    for _ in range(20):
        p = rng.uniform(0.0, 2.0 * np.sqrt(n), (n, 3))
        p[: max(1, n // 8)] = p[0]
        movable = rng.random(n) < 0.8
        ref, pushed_ref = _push_reference(p.copy(), movable, 2.5)
        q = p.copy()
        pushed = _push_rounds(q, movable, 2.5)
        np.testing.assert_array_equal(q, ref)
        np.testing.assert_array_equal(pushed, pushed_ref)


@pytest.mark.parametrize("case", ["spread", "stacked", "layer", "wide", "tiny-reach", "one-bucket"])
def test_the_pair_search_finds_every_close_pair_once(case: str) -> None:
    # Above the brute-force size the pairs come from buckets: the same set as checking every
    # pair (each pair once, i < j, with its distance as numpy computes it), whatever the spread.
    from mbc_gcs.safety import _BRUTE_MAX, _close_pairs

    rng = np.random.default_rng(len(case))
    n, r = 600, 6.0
    x = rng.uniform(0.0, 200.0, (n, 3)) * [1.0, 1.0, 0.15]
    if case == "stacked":
        x[: n // 6] = x[0]
    elif case == "layer":
        x[:, 2] = 10.0
    elif case == "wide":
        x[:50] *= 1e4
    elif case == "tiny-reach":
        r = 1e-3
        x[1] = x[0] + 1e-4
    elif case == "one-bucket":
        r = 1e3
    assert n > _BRUTE_MAX
    pairs, dist = _close_pairs(np.ascontiguousarray(x), r)
    iu, ju = np.triu_indices(n, 1)
    d2 = np.sum((x[iu] - x[ju]) ** 2, axis=1)
    ref = {(int(i), int(j)) for i, j in zip(iu[d2 < r * r], ju[d2 < r * r])}
    got = [(int(i), int(j)) for i, j in pairs]
    assert len(got) == len(set(got)) and set(got) == ref
    assert all(i < j for i, j in got)
    np.testing.assert_array_equal(dist, np.sqrt(np.sum((x[pairs[:, 0]] - x[pairs[:, 1]]) ** 2, axis=1)))
    if case != "one-bucket":
        assert 0 < len(ref) < n * (n - 1) // 4  # the case has pairs, and far fewer than all


def test_groups_of_broken_pairs_are_their_connected_components() -> None:
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    from mbc_gcs.safety import _group_labels

    rng = np.random.default_rng(2)
    for _ in range(100):
        n = int(rng.integers(2, 120))
        pairs = np.sort(rng.integers(0, n, (int(rng.integers(0, 2 * n)), 2)), axis=1)
        pairs = np.ascontiguousarray(pairs[pairs[:, 0] != pairs[:, 1]], dtype=np.intp)
        graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
        _, ref = connected_components(graph, directed=False)
        label = _group_labels(n, pairs)
        for k in range(n):  # the same groups, each labelled by its lowest index
            group = np.flatnonzero(ref == ref[k])
            assert np.all(label[group] == group[0])
