"""``bench peers`` without the peers: the scene, the peers' scene file, the protocol, the install
failure and the report when no peer is available (no network, nothing installed)."""

from __future__ import annotations

import json
import logging
import shutil
import sys
import textwrap
from pathlib import Path

import pytest
import torch

from torchfluid.sph.bench import dam_break_solver
from torchfluid.sph.peers import bench, env, worker
from torchfluid.sph.peers.scene import peer_scene
from torchfluid.sph.peers.splishsplash_sph import scene_file


def test_peer_scene_is_the_dam_break_solver_s():
    shape = (6, 4, 5)
    scene = peer_scene(shape, warmup_steps=5)
    solver, state = dam_break_solver(shape, torch.device("cpu"), compile=False)
    assert scene.particles == state.n == 120
    assert scene.support_radius == solver.h == 2 * scene.spacing
    assert scene.tank_hi == tuple(round(v, 9) for v in solver.hi)
    assert scene.sound_speed == solver.sound_speed
    assert 0 < scene.dt <= solver.config.dt_max
    json.dumps(scene.as_dict())


def test_splishsplash_scene_matches_the_scene():
    scene = peer_scene((6, 4, 5), warmup_steps=0).as_dict()
    f = scene_file(scene, "UnitBox.obj")
    config = f["Configuration"]
    # SPlisHSPlasH's support radius is 4 particle radii
    assert 4 * config["particleRadius"] == pytest.approx(scene["support_radius"])
    # WCSPH, Akinci 2012 boundary particles
    assert config["simulationMethod"] == 0 and config["boundaryHandlingMethod"] == 0
    assert config["cflMethod"] == 0 and config["timeStepSize"] == scene["dt"]  # fixed dt
    assert config["WCSPH"]["stiffness"] == pytest.approx(1000 * scene["sound_speed"] ** 2 / 7)
    # y is up in SPlisHSPlasH; the block (6, 4, 5) and the tank are one spacing larger along
    # each side (its boundary particles lie on the walls)
    assert f["FluidBlocks"][0]["end"] == [0.07, 0.06, 0.05]
    assert f["RigidBodies"][0]["scale"] == pytest.approx([0.19, 0.11, 0.05])


def _fake_peer(tmp_path, body: str) -> env.Peer:
    """A peer script of ``body`` beside a copy of the protocol (as the real ones sit)."""
    script = tmp_path / "peer.py"
    script.write_text(textwrap.dedent(body))
    shutil.copy(worker.__file__, tmp_path / "worker.py")
    return env.Peer("fake", Path(sys.executable), script, {"PATH": "/usr/bin:/bin"})


def test_peer_process_speaks_the_protocol_among_other_output(tmp_path):
    peer = _fake_peer(tmp_path, """
        import time
        from worker import serve
        print("a peer's own chatter")
        serve(lambda n: time.sleep(0.001 * n), lambda: 0.5,
              {"particles": 8, "boundary_particles": 0, "threads": 1})
    """)
    proc = bench.PeerProcess(peer, peer_scene((2, 2, 2), 0))
    try:
        assert proc.info["ready"] and proc.info["particles"] == 8
        assert proc.seconds(5) >= 0.005
        assert proc.max_speed == 0.5
    finally:
        proc.close()


def test_a_crashing_peer_is_one_line(tmp_path):
    peer = _fake_peer(tmp_path, """
        raise SystemExit("no scene for you")
    """)
    with pytest.raises(bench.PeerError, match="fake: exited .*no scene for you"):
        bench.PeerProcess(peer, peer_scene((2, 2, 2), 0))


def test_failed_install_is_a_one_line_reason(tmp_path):
    # a venv whose pip fails as it would without network
    python = tmp_path / "venv" / "bin" / "python"
    python.parent.mkdir(parents=True)
    python.write_text("#!/bin/sh\necho 'ERROR: No matching distribution found' >&2\nexit 1\n")
    python.chmod(0o755)
    reason = env.ensure_peer("warp", root=tmp_path)
    assert isinstance(reason, str) and "\n" not in reason
    assert reason.startswith("warp: pip install warp-lang==") and "No matching" in reason


def test_ratios_and_goal():
    rows = [
        {"size": "16k", "code": "torchfluid", "particle_steps_per_s": 9.0},
        {"size": "16k", "code": "warp", "particle_steps_per_s": 2.0},
        {"size": "16k", "code": "splishsplash", "particle_steps_per_s": 3.0},
        {"size": "64k", "code": "torchfluid", "particle_steps_per_s": 9.0},
    ]
    r16, r64 = bench.ratio_rows(rows, ["warp", "splishsplash"])
    assert r16["torchfluid_over_warp"] == 4.5 and r16["torchfluid_over_splishsplash"] == 3.0
    assert r16["met"] is True
    assert r64["torchfluid_over_warp"] is None and r64["met"] is None


@pytest.mark.slow
def test_bench_reports_torchfluid_when_no_peer_is_available(monkeypatch, caplog):
    monkeypatch.setattr(bench, "ensure_peer", lambda name: f"{name}: pip install failed: offline")
    with caplog.at_level(logging.WARNING):
        out = bench.bench_peers(True, torch.device("cpu"))
    assert [r["code"] for r in out["rows"]] == ["torchfluid"]
    assert out["rows"][0]["particle_steps_per_s"] > 0
    assert 0 <= out["rows"][0]["max_speed_m_s"] < 5
    assert set(out["unavailable"]) == {"warp", "splishsplash"}
    assert out["ratios"][0]["met"] is None
    messages = [r.getMessage() for r in caplog.records if "unavailable" in r.getMessage()]
    assert len(messages) == 2 and all("\n" not in m for m in messages)
    json.dumps(out)
