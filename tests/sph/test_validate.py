"""Validations at their quick size: measured numbers against the references."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from torchfluid import checks, cli
from torchfluid.errors import UserError
from torchfluid.sph import validate
from torchfluid.sph.solvers import SOLVERS

CPU = torch.device("cpu")


def test_validations_are_registered():
    checks.load_all()
    assert {"neighbors", "hydrostatic", "dam-break"} <= set(checks.VALIDATIONS)
    assert {"sph", "peers"} <= set(checks.BENCHMARKS)


@pytest.mark.slow
def test_neighbors_validation_quick():
    out = validate.validate_neighbors(True, CPU)
    assert out["passed"] and out["cases_identical"] == out["cases_total"] >= 30
    assert out["verlet_list_identical"] and out["overflow_detected"]
    sets = {c["set"] for c in out["cases"]}
    assert {
        "random",
        "jittered_lattice",
        "clustered",
        "on_cell_faces",
        "single_particle",
        "empty",
        "two_sets_periodic_x",
    } <= sets


@pytest.fixture(scope="module")
def hydrostatic_quick():
    return validate.validate_hydrostatic(True, CPU)


@pytest.mark.slow
def test_hydrostatic_quick_against_rho_g_d(hydrostatic_quick):
    assert hydrostatic_quick["passed"] == all(
        r["passed"] for r in hydrostatic_quick["solvers"].values()
    )
    out = hydrostatic_quick["solvers"]["wcsph"]
    assert out["finite"] and out["wall_crossings"] == 0
    assert out["density_max_deviation"] < 0.01  # target 1 %
    deep = [r for r in out["pressure_layers"] if r["depth_m"] >= 0.1]
    assert deep and max(abs(r["rel_error"]) for r in deep) < 0.03  # deep layers: rho g d
    assert out["pressure_particle_rms_rel_error"] < 0.15
    assert out["drift_max_over_spacing"] < 1.0
    assert out["passed"] == (
        out["pressure_layer_max_rel_error"] <= 0.02 and out["density_max_deviation"] <= 0.01
    )
    # raw particle pressures under the surface alternate layer by layer (odd-even mode set off by
    # the zero-pressure surface layer); the SPH interpolation removes most of it
    by_layer = {r["layer"]: r for r in out["pressure_layers"]}
    assert by_layer[2]["particle_rel_error"] < 0 < by_layer[3]["particle_rel_error"]
    for k in (2, 3, 4):
        assert abs(by_layer[k]["rel_error"]) < 0.5 * abs(by_layer[k]["particle_rel_error"])
    assert out["pressure_layer_max_rel_error_particle_values"] > out["pressure_layer_max_rel_error"]
    json.dumps(out)


@pytest.fixture(scope="module")
def dam_break_quick():
    return validate.validate_dam_break(True, CPU)


@pytest.mark.slow
@pytest.mark.parametrize("kind", sorted(validate.SPLISHSPLASH_SERIES.keys() & SOLVERS.keys()))
def test_dam_break_quick_against_splishsplash(dam_break_quick, kind):
    out = dam_break_quick["solvers"][kind]
    assert out["finite"] and out["wall_crossings"] == 0
    peer = out["peer_points"]
    checked = [p for p in peer if p["checked"]]
    assert [p["T"] for p in checked] == pytest.approx([0.5 + 0.05 * k for k in range(51)])
    # a / 16 against the peer's a / 40: WCSPH is already within the 3 % of the criterion; DFSPH
    # lags by 5.5-7.2 % at this size, as the order of its sums goes (the criterion is at a / 40,
    # where it is within 1.9 %)
    bound = {"wcsph": validate.FRONT_TARGET, "dfsph": 0.09}[kind]
    assert max(abs(p["rel_error"]) for p in checked) < bound
    assert out["passed"] == (out["front_max_rel_error_peer"] <= validate.FRONT_TARGET)
    fronts = [p["Z_sph"] for p in peer]
    # the front advances; at a / 16 a front particle that loses its neighbours leaves the front's
    # definition, which may step it back by less than a spacing (DFSPH: a third of one)
    spacing = 1.0 / out["resolution_a_over_spacing"]
    assert all(b >= a - spacing for a, b in zip(fronts, fronts[1:], strict=False))


@pytest.mark.slow
def test_dam_break_martin_moyce_is_reported_with_its_release_delay(dam_break_quick):
    out = dam_break_quick["solvers"]["wcsph"]
    mm = [p for p in out["experiment_points"] if p["series"] in validate.MARTIN_MOYCE]
    assert len(mm) == 9  # the Martin & Moyce points up to T = 3
    # every SPH code leads the experiment (its gate release), by less than 25 %
    assert all(0.0 < p["rel_error"] < 0.25 for p in mm)
    # a release delay of about 15 ms (T ~ 0.25) brings every point within 5 %
    assert 0.15 <= out["martin_moyce_release_delay_T"] <= 0.35
    assert out["front_max_rel_error_martin_moyce_release_delayed"] < 0.05
    assert max(abs(p["rel_error_release_delayed"]) for p in mm) == pytest.approx(
        out["front_max_rel_error_martin_moyce_release_delayed"]
    )
    # the lead is not a front-definition effect: where the experiment saw its leading edge, the
    # SPH fluid is already more than one particle spacing deep
    depths = [p["sph_depth_at_reference_front_over_a"] for p in mm]
    assert min(depths) > 1.0 / 16
    assert dam_break_quick["passed"] == all(
        r["passed"] for r in dam_break_quick["solvers"].values()
    )


def test_release_delay_finds_the_shift():
    history = [(0.1 * k, 1.0 + 0.1 * k) for k in range(31)]  # Z = 1 + T
    rows = [{"T": 1.0, "Z": 1.8}, {"T": 2.0, "Z": 2.8}]  # the same curve 0.2 later
    delay, err = validate.release_delay(history, rows)
    assert delay == pytest.approx(0.2) and err < 1e-9


def test_reference_dir_from_env(tmp_path, monkeypatch):
    (tmp_path / "dam_break_front.csv").write_text("# comment\nseries,T,Z\nx,0.5,1.2\n")
    monkeypatch.setenv("TORCHFLUID_REFERENCE_DIR", str(tmp_path))
    assert validate.reference_dir() == tmp_path
    assert validate.read_dam_break_reference() == [{"series": "x", "T": 0.5, "Z": 1.2}]
    monkeypatch.setenv("TORCHFLUID_REFERENCE_DIR", str(tmp_path / "missing"))
    with pytest.raises(UserError, match="not a directory"):
        validate.reference_dir()


def test_reference_data_ship_with_the_package(monkeypatch):
    monkeypatch.delenv("TORCHFLUID_REFERENCE_DIR", raising=False)
    path = validate.reference_dir()
    assert path.parent == Path(validate.__file__).resolve().parents[1]  # torchfluid/data
    assert (path / "dam_break_front.csv").is_file()
    assert "Martin and W. J. Moyce" in (path / "dam_break_front.csv").read_text()


def test_bad_reference_file_is_a_user_error(tmp_path):
    bad = tmp_path / "dam_break_front.csv"
    bad.write_text("series,T,Z\nx,abc,1\n")
    with pytest.raises(UserError, match="bad row"):
        validate.read_dam_break_reference(bad)


@pytest.mark.slow
def test_cli_writes_validation_json(tmp_path, capsys):
    out = tmp_path / "neighbors.json"
    code = cli.main(["validate", "neighbors", "--quick", "--device", "cpu", "--json", str(out)])
    assert code == 0
    data = json.loads(out.read_text())
    assert data["name"] == "neighbors" and data["passed"] is True
    capsys.readouterr()
