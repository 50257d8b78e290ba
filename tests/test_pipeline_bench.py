"""The whole-pipeline benchmarks run (quick sizes) and report what they promise."""

import math

import pytest
import torch

from torchfluid.bench import bench_failures, bench_learned, bench_pipeline, bench_tank

#: Every test here runs a reconstruction (or uses a fixture that does).
pytestmark = pytest.mark.slow


@pytest.mark.slow
def test_pipeline_bench_reports_both_lights():
    out = bench_pipeline(True, torch.device("cpu"))
    assert [(r["scene"], r["light"]) for r in out["runs"]] == [
        ("gentle_waves", "oblique"), ("gentle_waves", "paper")]
    for row in out["runs"]:
        assert row["seconds_per_frame"] > 0 and math.isfinite(row["surface_rmse_mean"])
        assert row["depth_rmse_mean"] is None  # an analytic scene has no particles to match


@pytest.mark.slow
def test_failure_bench_holds_the_black_frame_and_stays_finite():
    out = bench_failures(True, torch.device("cpu"))
    cases = {r["case"]: r for r in out["cases"]}
    assert cases["all-black frame 1"]["held_frames"] == 1
    assert cases["baseline (oblique light)"]["held_frames"] == 0
    assert all(r["finite"] for r in out["cases"])


@pytest.mark.slow
def test_tank_bench_reports_both_guidances_and_the_twin_floor():
    out = bench_tank(True, torch.device("cpu"))
    assert len(out["frames"]) == 3
    for row in out["frames"]:
        for key in ("depth_rmse", "depth_rmse_static", "depth_rmse_paper_guidance"):
            assert math.isfinite(row[key]) and row[key] >= 0
    fine, coarse = out["frames"][0]["depth_rmse_twins"]  # frame 0: the jittered start itself
    assert fine < 1e-4 and 0.5e-3 < coarse < 2e-3
    assert [t["perturbation_m"] for t in out["twins"]] == [1e-5, 1e-3]
    assert out["summary"]["depth_rmse_gain"] > 0
    assert out["paper_guidance"]["summary"]["depth_rmse_mean"] != out["summary"]["depth_rmse_mean"]


@pytest.mark.slow
def test_learned_bench_runs_the_quickstart_tank_and_failures_with_both_stages():
    out = bench_learned(True, torch.device("cpu"))
    assert [r["stage"] for r in out["quickstart"]] == ["pentland", "learned", "learned@estimate"]
    assert out["quickstart"][0]["light_error_deg_mean"] is None
    assert out["quickstart"][1]["light_error_deg_mean"] is None  # the light given: not estimated
    assert out["quickstart"][2]["light_error_deg_mean"] is not None
    assert all(math.isfinite(r["depth_rmse_mean"]) for r in out["tank"])
    stages = [(r["case"], r["stage"]) for r in out["failures"]]
    assert ("paper light, tsai_shah", "learned") in stages
    assert all(r["finite"] for r in out["failures"])
