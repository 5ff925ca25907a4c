"""The researcher's bench: per-variant defaults, the no-motion warning, `plan --variant`, per-run
folders, trajectories.csv, `compare --mission`, the figures' labels and legends, listings."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from conftest import MISSIONS, ROOT, make_mission

from mbc_gcs.engine import Engine
from mbc_gcs.mission import VARIANT_DEFAULTS, derive, load_mission, mission_schema
from mbc_gcs.planner import run_plan, summary


def small_raw(**controller: Any) -> dict[str, Any]:
    """A 4-agent field with an obstacle and a weighted corner (fast to plan)."""
    ctrl = {"iterations": 60, "grid_m": 2.0}
    ctrl.update(controller)
    return {
        "fileversion": 1,
        "name": "small",
        "domain": {"min": [0, 0, 0], "max": [60, 40, 30]},
        "density": {"default": 1.0, "boxes": [{"min": [40, 25, 0], "max": [60, 40, 30], "weight": 3.0}]},
        "obstacles": [{"name": "tower", "min": [28, 18, 0], "max": [32, 22, 40]}],
        "agents": {"count": 4, "layout": {"kind": "grid", "x": [5, 15], "y": [5, 10], "z": 0}},
        "controller": ctrl,
        "altitude": {"policy": "target", "target_m": 20, "aoi_caps": [{"min": [0, 30], "max": [15, 40], "cap_m": 12}]},
        "safety": {"geofence": {"min": [-5, -5, 0], "max": [65, 45, 35]}, "geofence_margin_m": 2},
    }


def _cli(*args: str, cwd: Path = ROOT) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "mbc_gcs", *args], capture_output=True, text=True, cwd=cwd, timeout=300)


# -- per-variant defaults and the no-motion warning ---------------------------------------------
def test_fields_the_file_leaves_out_take_the_variants_defaults_and_set_ones_are_kept() -> None:
    m = load_mission(MISSIONS / "9agents.yaml")
    for variant, table in VARIANT_DEFAULTS.items():
        c = derive(m, {"controller.variant": variant}).controller
        assert c.variant == variant
        assert c.deadband_m == table["deadband_m"] and c.smoothing == table["smoothing"]
        assert c.gains.step_gain == table["gains"]["step_gain"] and c.gains.c0 == table["gains"]["c0"]
        assert (c.anneal is None) == (table["anneal"] is None)
        assert "deadband_m" in c.defaulted
    raw = small_raw(variant="bc", deadband_m=0.3, gains={"c0": 0.2})
    c = make_mission(raw).controller
    assert c.deadband_m == 0.3 and c.gains.c0 == 0.2  # what the file says wins
    assert c.smoothing == VARIANT_DEFAULTS["bc"]["smoothing"] and c.gains.step_gain == VARIANT_DEFAULTS["bc"]["gains"]["step_gain"]
    assert "deadband_m" not in c.defaulted and "gains.c0" not in c.defaulted and "gains.step_gain" in c.defaulted


def test_bc_moves_under_its_defaults_and_converges() -> None:
    # The report that started this: BC's 5 cm probes were all swallowed by the 0.1 m dead-band
    # (J/J_opt 16, the agents only climbed). The probe always flies now; BC reaches its figures.
    res = run_plan(make_mission(small_raw(variant="bc", iterations=300)), reference=False)
    assert res.run.warnings == []
    assert res.metrics["j_ratio"] < 1.1
    xy = res.run.history[:, :, :2]
    assert np.linalg.norm(xy[-1] - xy[0], axis=1).min() > 3.0  # every agent left its start


def test_a_configuration_that_cannot_move_is_reported_once() -> None:
    mission = make_mission(small_raw(deadband_m=2.0, gains={"step_gain": 0.01}))
    eng = Engine(mission)
    x = np.array([a.start for a in mission.agent_list()], dtype=float)
    found = []
    for it in range(30):
        r = eng.step(x)
        found += [(it, e) for e in r.events if e.startswith("no motion")]
        x = r.targets
    assert len(found) == 1 and found[0][0] == 9, found
    assert "deadband_m 2 m" in found[0][1] and "MBC" in found[0][1]
    # the defaults move: no warning over a whole plan
    assert run_plan(make_mission(small_raw()), reference=False).run.warnings == []


def test_plan_prints_the_no_motion_warning_and_keeps_it_in_the_summary(tmp_path: Path) -> None:
    (tmp_path / "stuck.yaml").write_text(yaml.safe_dump(small_raw(deadband_m=2.0, gains={"step_gain": 0.01}, iterations=20)))
    proc = _cli("plan", str(tmp_path / "stuck.yaml"), "--out", str(tmp_path / "out"), "--no-plots", "--no-reference")
    assert proc.returncode == 0, proc.stderr
    assert "warning: iteration 9: no motion" in proc.stderr
    summ = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert len(summ["warnings"]) == 1 and summ["tuning"]["deadband_m"] == {"value": 2.0, "from": "mission"}


# -- plan: --variant, --iterations, per-run folders, trajectories.csv -----------------------------
def test_plan_writes_one_folder_per_run_named_by_mission_variant_and_seed(tmp_path: Path) -> None:
    (tmp_path / "m.yaml").write_text(yaml.safe_dump(small_raw()))
    runs = [("--variant", "pbc"), ("--seed", "3"), ("--variant", "bc", "--iterations", "30")]
    for extra in runs:
        proc = _cli("plan", "m.yaml", "--no-plots", "--no-reference", *extra, cwd=tmp_path)
        assert proc.returncode == 0, proc.stderr
    folders = sorted(p.name for p in (tmp_path / "plans").iterdir())
    assert folders == ["small-bc-seed1-it30", "small-mbc-seed3", "small-pbc-seed1"]
    bc = json.loads((tmp_path / "plans" / "small-bc-seed1-it30" / "summary.json").read_text())
    assert bc["variant"] == "bc" and bc["iterations"] == 30 and bc["seed"] == 1
    assert bc["overrides"] == {"controller.variant": "bc", "controller.iterations": 30}
    assert bc["tuning"]["smoothing"] == {"value": VARIANT_DEFAULTS["bc"]["smoothing"], "from": "variant default"}
    assert _cli("plan", "m.yaml", "--variant", "nope", cwd=tmp_path).returncode == 2
    assert _cli("plan", "m.yaml", "--iterations", "0", cwd=tmp_path).returncode == 2


def test_trajectories_csv_holds_every_step_of_the_plan_and_the_summary_its_final_positions(tmp_path: Path) -> None:
    from mbc_gcs.export import COLUMNS, plan_rows, write_trajectories

    for dim in (3, 2):
        res = run_plan(make_mission(small_raw(dimension=dim, iterations=25)), reference=False)
        path = write_trajectories(tmp_path / f"t{dim}.csv", plan_rows(res))
        with path.open() as f:
            rows = list(csv.DictReader(f))
        assert tuple(rows[0].keys()) == COLUMNS
        h = res.run.history
        assert len(rows) == h.shape[0] * 4
        climb = res.run.climb_steps
        assert (climb > 0) == (dim == 2)
        for r in rows:
            k, i = int(r["step"]), int(r["id"]) - 1
            assert np.allclose([float(r["x_m"]), float(r["y_m"]), float(r["z_m"])], h[k, i], atol=1e-4)
            if r["phase"] == "final":
                assert k == h.shape[0] - 1 and r["target_x_m"] == ""
            else:
                assert np.allclose([float(r[c]) for c in ("target_x_m", "target_y_m", "target_z_m")], h[k + 1, i], atol=1e-4)
            if r["phase"] == "climb":
                assert k < climb and r["iteration"] == "" and r["j_m2"] == ""
            else:
                it = int(r["iteration"])
                assert it == k - climb and float(r["j_m2"]) == res.run.j[it]
                assert float(r["j_ratio"]) == pytest.approx(res.run.j[it] / res.jopt.value, rel=1e-12)
        summ = summary(res)
        assert summ["final_positions_enu"] == {str(i + 1): [round(float(v), 4) for v in h[-1, i]] for i in range(4)}


# -- compare --mission --------------------------------------------------------------------------
def test_compare_on_a_mission_makes_one_table_and_one_plot(tmp_path: Path) -> None:
    # The case: 6 agents, a tower and a weighted corner, BC, PBC and MBC over 5 seeds.
    proc = _cli("compare", "--mission", str(MISSIONS / "tower.yaml"), "--variants", "bc", "pbc", "mbc", "--seeds", "5",
                "--out", str(tmp_path / "cmp"))
    assert proc.returncode == 0, proc.stderr
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("| ")]
    assert [ln.split("|")[1].strip() for ln in lines[1:]] == ["BC", "PBC", "MBC"]
    data = json.loads((tmp_path / "cmp" / "compare.json").read_text())
    assert [r["variant"] for r in data["rows"]] == ["bc", "pbc", "mbc"]
    for r in data["rows"]:
        assert r["seeds"] == 5 and len(r["runs"]) == 5 and len(r["j_ratio_series"][0]) == 301
        assert r["violations"] == 0 and r["warnings"] == 0
        # every variant moves and ends where docs/missions.md says: PBC and MBC within 5 % on every
        # seed, BC (one noisy probe per two iterations, still descending at 300 iterations on some
        # seeds: 2 of 10 end near 1.14) in median and on most seeds
        assert r["j_ratio"] < 1.05 and r["reached_5pct"] >= (3 if r["variant"] == "bc" else 5), r["variant"]
        assert r["variant"] == "bc" or r["j_ratio_max"] < 1.05
        assert r["tuning"]["deadband_m"]["from"] == "variant default"
    by = {r["variant"]: r for r in data["rows"]}
    assert by["mbc"]["convergence_5pct"] < by["pbc"]["convergence_5pct"] and by["mbc"]["path_ratio"] < by["bc"]["path_ratio"]
    assert (tmp_path / "cmp" / "compare.png").stat().st_size > 10_000
    assert _cli("compare", "--variants", "bc").returncode == 2  # --variants needs --mission


# -- figures: labelled axes, a legend naming every kind of element drawn ---------------------------
def assert_readable(fig: Any, name: str) -> None:
    from mbc_gcs.style import unlabelled_kinds

    drawn = [ax for ax in fig.axes if ax.lines or ax.collections or ax.patches or ax.images]
    assert drawn, name
    for ax in drawn:
        assert ax.get_xlabel() and ax.get_ylabel(), f"{name}: an axis without a label"
        if hasattr(ax, "get_zlabel"):
            assert ax.get_zlabel(), f"{name}: no z label"
        for label in (ax.get_xlabel(), ax.get_ylabel()):
            unitless = ("iteration", "agent id", "J / J_opt", "case")
            assert "[" in label or any(u in label for u in unitless), f"{name}: {label!r} has no unit"
        assert ax.get_legend() is not None, f"{name}: no legend"
        assert unlabelled_kinds(ax) == set(), f"{name}: {unlabelled_kinds(ax)} drawn but not in the legend"


def test_every_plan_and_compare_figure_has_labelled_axes_and_a_legend_for_what_it_draws() -> None:
    from mbc_gcs.compare import fig_mission_compare, fig_thesis_compare
    from mbc_gcs.plots import FIGURES
    from mbc_gcs.style import plt

    for raw in (small_raw(iterations=30), small_raw(iterations=20, dimension=2), {**small_raw(iterations=20),
                "altitude": {"policy": "free"}}):
        res = run_plan(make_mission(raw))
        for name, build in FIGURES:
            fig = build(res)
            assert_readable(fig, name)
            plt().close(fig)
    fig = fig_mission_compare(make_mission(small_raw()), [
        {"variant": "mbc", "seeds": 2, "j_ratio": 1.0, "j_ratio_series": [[3.0, 1.5, 1.0], [2.0, 1.2, 1.01]]}])
    assert_readable(fig, "compare --mission")
    rows = [{"dimension": 2, "agents": 4, "wall_s": 0.1, "convergence_5pct": 50, "lloyd_convergence_5pct": 45,
             "mean_path_m": 280.0, "thesis": {"time_s": 1.9, "convergence": 55, "path_m": 287.6}}]
    assert_readable(fig_thesis_compare(rows), "compare (thesis)")


def test_the_legend_check_finds_an_element_left_out() -> None:
    from mbc_gcs.style import plt, tag, unlabelled_kinds

    fig, ax = plt().subplots()
    seen: set[str] = set()
    tag(ax.plot([0, 1], [0, 1])[0], "run", "run", seen)
    ax.plot([0, 1], [1, 0])  # drawn without a kind
    ax.legend()
    assert unlabelled_kinds(ax) == {"<untagged>"}
    tag(ax.axhline(0.5), "limit", None, seen)  # a kind with no label
    assert "limit" in unlabelled_kinds(ax)
    plt().close(fig)


# -- listings ---------------------------------------------------------------------------------
def test_validate_says_what_it_read() -> None:
    proc = _cli("validate", str(MISSIONS / "buildings.yaml"), str(MISSIONS / "tower.yaml"), str(MISSIONS / "aoi-altitude.yaml"))
    assert proc.returncode == 0, proc.stderr
    out = proc.stdout.splitlines()
    assert "9 agents" in out[0] and "4 obstacles" in out[0] and "geofence" in out[0] and "step cap 5 m" in out[0]
    assert "1 obstacle" in out[1] and "1 density box" in out[1] and "6 agents" in out[1]
    assert "1 altitude cap over an area" in out[2]


def test_schema_describes_every_section() -> None:
    schema = mission_schema()
    for name, prop in schema["properties"].items():
        assert prop.get("description"), f"{name} has no description"
    for name, model in schema["$defs"].items():
        assert model.get("description"), f"{name} has no description"
