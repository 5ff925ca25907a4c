"""Metrics: convergence iteration, path bound, separation, violations, J_opt cache."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from mbc_gcs.coverage import CoverageGrid
from mbc_gcs.metrics import (
    converged_iteration,
    j_opt,
    path_lengths,
    path_lower_bound,
    separation_stats,
    violations,
)
from mbc_gcs.safety import swept_min_distance


def test_converged_iteration() -> None:
    j = [10, 5, 1.04, 1.06, 1.02, 1.0, 1.0]
    assert converged_iteration(j, 1.0, 0.05) == 4
    assert converged_iteration(j, 1.0, 0.01) == 5
    assert converged_iteration([1.0, 1.0], 1.0, 0.05) == 0
    assert converged_iteration([1.0, 2.0], 1.0, 0.05) is None


def test_path_lower_bound_uses_the_optimal_assignment() -> None:
    starts = np.array([[0.0, 0, 0], [10.0, 0, 0]])
    goals = np.array([[10.0, 1, 0], [0.0, 1, 0]])  # crossed: the bound pairs them straight
    assert path_lower_bound(starts, goals) == pytest.approx(1.0)
    hist = np.stack([starts, starts + [0, 0.5, 0], goals[::-1]])
    np.testing.assert_allclose(path_lengths(hist), [1.0, 1.0])


def test_separation_stats_against_brute_force() -> None:
    rng = np.random.default_rng(2)
    for n in (5, 60):
        hist = np.cumsum(rng.normal(0, 1.0, (30, n, 3)), axis=0) + rng.uniform(0, 40, (1, n, 3))
        best, events = separation_stats(hist, 3.0)
        iu, ju = np.triu_indices(n, 1)
        pairs = np.stack([iu, ju], 1)
        ref_best, ref_events = np.inf, 0
        for t in range(len(hist) - 1):
            sw = swept_min_distance(hist[t], hist[t + 1], pairs)
            now = np.linalg.norm(hist[t][iu] - hist[t][ju], axis=1)
            ref_best = min(ref_best, sw.min())
            ref_events += int(np.sum((sw < 3.0 - 1e-6) & (now >= 3.0 - 1e-6)))
        assert best == pytest.approx(ref_best)
        assert events == ref_events


def test_violations_counts_entries_and_exits() -> None:
    hist = np.array([[[0.0, 0, 0]], [[5.0, 0, 0]], [[12.0, 0, 0]]])
    obst = [(np.array([2.0, -1, -1]), np.array([3.0, 1, 1]))]
    n_obst, n_fence = violations(hist, obst, np.array([-1.0, -1, -1]), np.array([10.0, 10, 10]))
    assert n_obst == 1 and n_fence == 1


def test_j_opt_finds_the_lattice_and_caches(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("MBC_GCS_CACHE", str(tmp_path))
    grid = CoverageGrid([0, 0], [200, 200], 4.0)
    first = j_opt(grid, 4, restarts=4)
    assert first.source == "computed"
    assert first.value == pytest.approx(200**2 / 24, rel=1e-9)
    again = j_opt(grid, 4, restarts=4)
    assert again.source == "cache" and again.value == first.value
    assert list(tmp_path.glob("jopt/*.json"))


def test_j_opt_keeps_enough_restarts_for_a_large_team(tmp_path, monkeypatch) -> None:
    """Above 16 agents the restarts thin out with N, but never below 8 on a plane (a 100-agent
    reference from 5 restarts was 0.3 % off the best of 12); and no J_opt beats the hexagonal
    bound of Fejes Toth's theorem (5 / (18 sqrt 3) A / N on a square, uniform density)."""
    monkeypatch.setenv("MBC_GCS_CACHE", str(tmp_path))
    grid = CoverageGrid([0, 0], [100, 100], 2.0)
    for n in (20, 100):
        jo = j_opt(grid, n)
        assert jo.restarts == (max(8, int(24 * 16 / n) + 2)) and jo.restarts >= 8
        hex_bound = 5.0 / (18.0 * np.sqrt(3.0)) * 100.0 * 100.0 / n
        # the grid's cells are points: J on it may sit below the continuous bound by at most the
        # cells' own second moment (cell^2 / 6)
        assert jo.value >= hex_bound - 2.0**2 / 6, (n, jo.value, hex_bound)
        assert jo.value < 1.08 * hex_bound, (n, jo.value, hex_bound)  # and the restarts got near it


def _children_running(module: str) -> list[int]:
    """Pids of this process's children whose command line names ``module``."""
    pids = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            ppid = int(stat.read_text().rsplit(")", 1)[1].split()[1])
            cmd = (stat.parent / "cmdline").read_bytes()
        except (OSError, IndexError, ValueError):
            continue
        if ppid == os.getpid() and module.encode() in cmd:
            pids.append(int(stat.parent.name))
    return pids


async def test_j_opt_beside_a_flight_matches_and_a_cancelled_one_leaves_no_worker(tmp_path, monkeypatch) -> None:
    """J_opt from the worker process equals the in-process value; cancelled mid-run (a flight
    stopped during bring-up) the worker is killed and reaped before the cancellation goes on,
    and nothing is left for the garbage collector to warn about (warnings are errors here)."""
    import asyncio
    import gc

    from mbc_gcs.flight.loop import j_opt_beside

    monkeypatch.setenv("MBC_GCS_CACHE", str(tmp_path))
    grid = CoverageGrid([0, 0], [100, 100], 4.0)
    assert await j_opt_beside(grid, 4) == pytest.approx(j_opt(grid, 4).value, rel=1e-12)
    for _ in range(3):
        task = asyncio.create_task(j_opt_beside(CoverageGrid([0, 0], [300, 300], 2.0), 50))
        await asyncio.sleep(0.05)  # the worker is still importing numpy
        assert _children_running("mbc_gcs.flight.jopt_worker")
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
        assert not _children_running("mbc_gcs.flight.jopt_worker")
    gc.collect()
