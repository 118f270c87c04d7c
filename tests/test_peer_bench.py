"""The peer benchmark against pypbd (issue #13): the block, taichi_splat's side
alone (no pypbd needed), and the whole benchmark at a tiny size when pypbd is installed."""
import numpy as np
import pytest

from taichi_splat.bench import peer


def test_block_memberships_and_pins():
    blk = peer.block(20, 0.1)
    assert len(blk.positions) == 8000 and blk.memberships == 58 ** 3 == 195_112  # 3x3x3, clipped at the faces
    assert blk.counts.min() == 8 and blk.counts.max() == 27 and blk.pinned.sum() == 400
    small = peer.block(4, 0.1)
    assert small.memberships == 10 ** 3 and np.all(small.positions[small.pinned, 0] == 0.0)
    # cluster c holds particle c and its grid neighbours only
    c = 21
    mem = small.members[small.offsets[c]:small.offsets[c + 1]]
    assert c in mem and np.abs(small.positions[mem] - small.positions[c]).max() <= 0.1 + 1e-12


def test_ours_alone_runs_without_pypbd(monkeypatch):
    def no_pypbd():
        raise ImportError("no module named pypbd (test)")
    monkeypatch.setattr(peer, "import_pypbd", no_pypbd)
    result = peer.run(n=4, rounds=2, steps=2, check_steps=4, solid_check=False, progress=lambda *a, **k: None)
    assert "pypbd is not installed" in result["pypbd_missing"]
    assert [r["engine"] for r in result["rows"]] == ["points", "splats"]
    for r in result["rows"]:
        assert r["memberships"] == 1000 and r["clusters"] == 64 and np.isfinite(r["best_ns"]) and 0 < r["best_ns"] <= r["median_ns"]
    for d in result["dynamics"]:
        assert d["pinned"] < 1e-6 and 0 < d["tip_sag"] < 0.5  # the pinned face holds, the block sags
    text = peer.tables(result)
    assert "SKIPPED pypbd" in text and "cpu_max_num_threads" in text


def test_peer_benchmark_tiny():
    pytest.importorskip("pypbd")
    result = peer.run(n=4, rounds=2, steps=2, check_steps=4, progress=lambda *a, **k: None)
    assert result["pypbd_missing"] is None and result["pypbd_groups"] == 27
    rows = {r["engine"]: r for r in result["rows"]}
    assert set(rows) == set(peer.ENGINES)
    assert all(np.isfinite(r["best_ns"]) and r["best_ns"] > 0 and len(r["rounds_ns"]) == 2 for r in rows.values())
    # the same work: every engine holds the same clusters and memberships
    assert {(r["clusters"], r["memberships"]) for r in rows.values()} == {(64, 1000)}
    dyn = {d["engine"]: d for d in result["dynamics"]}
    assert set(dyn) == {"pypbd", "points", "splats", "splats, solid 0.5"}
    for d in dyn.values():
        assert d["steps"] == 4 and d["pinned"] < 1e-6 and 0 < d["tip_sag"] < 0.5
    assert result["env"]["pypbd_threads"] >= 1 and result["env"]["taichi_threads"] >= 1
    assert "best / pypbd" in peer.tables(result)
