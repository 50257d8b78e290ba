"""The SPH benchmark runs at its quick size and reports the documented fields."""

from __future__ import annotations

import json

import pytest
import torch

from torchfluid import cli
from torchfluid.sph.bench import bench_sph, bench_threads, pays_from


@pytest.mark.slow
def test_bench_quick_structure():
    out = bench_sph(True, torch.device("cpu"))
    rows = out["particle_steps_per_s"]
    assert [(r["scene"], r["particles"]) for r in rows] == [
        ("resting", 512), ("resting", 2048), ("dam_break", 512)
    ]
    assert all(r["particle_steps_per_s"] > 0 for r in rows)
    assert all(r["particle_steps_per_s_median_step"] > 0 for r in rows)
    assert all(r["rebuilds_during_timing"] >= 0 for r in rows)
    resting, dam = (
        next(r for r in out["results"] if r["scene"] == s and r["particles"] == 512)
        for s in ("resting", "dam_break")
    )
    # the dam break's tank is three columns long and two high: more wall than the block's
    assert dam["boundary_particles"] > 2 * resting["boundary_particles"]
    assert out["dam_break_warmup_s"] > 0
    assert out["scaling_exponent"] is not None
    assert "dam_break_eager_1_threads" in out["scaling_exponents"]
    assert out["brute_force"]["cell_list_over_brute_force"] > 0
    assert all(r["rebuild_ms"] > 0 and r["mean_neighbors_within_h"] > 20 for r in out["results"])
    json.dumps(out)


@pytest.mark.slow
def test_bench_cli_json(tmp_path, capsys):
    path = tmp_path / "b.json"
    assert cli.main(["bench", "sph", "--quick", "--device", "cpu", "--json", str(path)]) == 0
    assert json.loads(path.read_text())["name"] == "sph"
    capsys.readouterr()


def test_bench_threads_quick_structure():
    out = bench_threads(True, torch.device("cpu"))
    assert {r["scene"] for r in out["rows"]} == {"resting", "dam_break"}
    assert all(r["step_ms_1_thread"] > 0 and r["step_ms_2_threads"] > 0 for r in out["rows"])
    assert all(len(r["step_ms_1_thread_all"]) == out["rounds"] for r in out["rows"])
    assert set(out["two_threads_pay_from_particles"]) == {"resting", "dam_break"}
    json.dumps(out)


def test_pays_from_is_the_size_from_which_every_larger_one_pays():
    def rows(*speedups):
        return [{"particles": 1000 * (k + 1), "speedup": s} for k, s in enumerate(speedups)]

    assert pays_from(rows(0.5, 0.9, 1.2, 1.4)) == 3000
    assert pays_from(rows(0.5, 1.2, 0.9, 1.4)) == 4000  # a size between that does not pay
    assert pays_from(rows(1.1, 1.3)) == 1000
    assert pays_from(rows(1.5, 0.8)) is None  # the largest does not pay
