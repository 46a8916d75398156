"""Episode storage: round trip, filters, validation, and crash safety of writes."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from echo_vla.envs import episodes as ep_mod
from echo_vla.envs.episodes import (
    Episode,
    EpisodeWriter,
    SubgoalEvent,
    list_episodes,
    load_episode,
    read_episodes,
)


def _episode(t=6, seed=0, success=True, verified=True, images=True, hidden=True) -> Episode:
    rng = np.random.default_rng(seed)
    return Episode(
        instruction="put the soup in the basket", task="libero:libero_10:0", suite="libero_10",
        state=rng.normal(size=(t, 8)), action=rng.uniform(-1, 1, size=(t, 7)), success=success, seed=seed,
        init_state=seed, reward=np.arange(t, dtype=np.float32),
        images={"image": rng.integers(0, 255, size=(t, 4, 5, 3), dtype=np.uint8)} if images else {},
        hidden=rng.normal(size=(t, 16)) if hidden else None,
        instruction_hidden=rng.normal(size=16) if hidden else None,
        signals={"in(a, b)": np.r_[np.zeros(t - 2, bool), np.ones(2, bool)]},
        events=[SubgoalEvent(step=1, name="grasp", source="gripper"), SubgoalEvent(step=t - 2, name="in(a, b)")],
        plan=["in(a, b)"], verified=verified, episode_id=f"ep-{seed}", meta={"note": "x"},
    )


def test_round_trip_preserves_every_field(tmp_path):
    w = EpisodeWriter(tmp_path)
    src = _episode()
    w.write(src)
    got = load_episode(tmp_path, "ep-0")
    for name in ("state", "action", "reward", "hidden", "instruction_hidden"):
        assert np.array_equal(getattr(got, name), getattr(src, name).astype(np.float32)), name
    assert got.state.dtype == np.float32
    assert np.array_equal(got.images["image"], src.images["image"])
    assert np.array_equal(got.signals["in(a, b)"], src.signals["in(a, b)"]) and got.signals["in(a, b)"].dtype == bool
    assert [(e.step, e.name, e.source) for e in got.events] == [(1, "grasp", "gripper"), (4, "in(a, b)", "")]
    assert (got.instruction, got.task, got.suite, got.seed, got.success, got.verified, got.plan, got.meta) == (
        src.instruction, src.task, src.suite, 0, True, True, ["in(a, b)"], {"note": "x"})
    meta = json.loads((tmp_path / "episodes" / "ep-0.json").read_text())
    assert meta["state_dim"] == 8 and meta["hidden_dim"] == 16 and meta["images"] == {"image": [4, 5, 3]}


def test_segments_split_at_events():
    ep = _episode(t=10)
    assert [(e.name, a, b) for e, a, b in ep.segments()] == [("grasp", 0, 2), ("in(a, b)", 2, 9)]


def test_filters_and_reopening_append(tmp_path):
    w = EpisodeWriter(tmp_path)
    w.write(_episode(seed=0, verified=True))
    w.write(_episode(seed=1, verified=False))
    w.write(_episode(seed=2, success=False, verified=None))
    w2 = EpisodeWriter(tmp_path)  # reopening keeps what is there
    w2.write(_episode(seed=3, verified=True, images=False, hidden=False))
    assert [e["episode_id"] for e in list_episodes(tmp_path)] == ["ep-0", "ep-1", "ep-2", "ep-3"]
    assert [e.episode_id for e in read_episodes(tmp_path, verified_only=True)] == ["ep-0", "ep-3"]
    assert [e.episode_id for e in read_episodes(tmp_path, successful_only=True)] == ["ep-0", "ep-1", "ep-3"]
    last = load_episode(tmp_path, "ep-3")
    assert last.hidden is None and last.images == {}
    with pytest.raises(ValueError, match="already exists"):
        w2.write(_episode(seed=3))


@pytest.mark.parametrize("bad", [
    dict(action=np.zeros((5, 7))),  # T mismatch
    dict(state=np.zeros(6)),  # not 2-d
    dict(images={"image": np.zeros((6, 4, 4, 3), np.float32)}),  # not uint8
    dict(hidden=np.zeros((5, 3))),
    dict(signals={"x": np.zeros(4, bool)}),
    dict(events=[SubgoalEvent(step=6, name="late")]),
    dict(episode_id="../escape"),
])
def test_bad_episodes_are_rejected_with_a_clear_error(bad):
    kwargs = dict(instruction="i", task="t", suite="s", state=np.zeros((6, 3)), action=np.zeros((6, 2)), success=True)
    kwargs.update(bad)
    with pytest.raises(ValueError):
        Episode(**kwargs)


def test_a_crash_while_writing_leaves_no_half_episode_listed(tmp_path, monkeypatch):
    w = EpisodeWriter(tmp_path)
    w.write(_episode(seed=0))
    real_replace = os.replace

    def crash_on_index(src, dst):
        if str(dst).endswith("index.json"):
            raise OSError("disk full")
        return real_replace(src, dst)

    monkeypatch.setattr(ep_mod.os, "replace", crash_on_index)
    with pytest.raises(OSError):
        w.write(_episode(seed=1))
    monkeypatch.setattr(ep_mod.os, "replace", real_replace)
    assert [e.episode_id for e in read_episodes(tmp_path)] == ["ep-0"]  # index untouched, episode 0 intact
    assert len(w) == 1 and not w.has("ep-1")  # the writer's view did not move either
    assert not list(tmp_path.rglob("*.tmp")), "temporary files must be cleaned up"

    def crash_on_arrays(src, dst):
        if str(dst).endswith(".safetensors"):
            raise OSError("killed")
        return real_replace(src, dst)

    monkeypatch.setattr(ep_mod.os, "replace", crash_on_arrays)
    with pytest.raises(OSError):
        w.write(_episode(seed=2))
    monkeypatch.setattr(ep_mod.os, "replace", real_replace)
    assert not (tmp_path / "episodes" / "ep-2.json").exists()
    assert [e["episode_id"] for e in list_episodes(tmp_path)] == ["ep-0"]


def test_not_an_episode_directory(tmp_path):
    with pytest.raises(ValueError, match="no index.json"):
        list(read_episodes(tmp_path))
    (tmp_path / "index.json").write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        list_episodes(tmp_path)
    (tmp_path / "index.json").write_text(json.dumps({"format": "other", "episodes": []}))
    with pytest.raises(ValueError, match="index"):
        EpisodeWriter(tmp_path)


def test_collect_with_an_unknown_task_is_one_line_and_writes_nothing(tmp_path):
    """Defect 8: a 45-line traceback, and ``episodes/`` and ``index.json`` left behind."""
    pytest.importorskip("metaworld")
    from typer.testing import CliRunner

    from echo_vla.cli import app

    out = tmp_path / "runs" / "c"
    res = CliRunner().invoke(app, ["collect", "--env", "metaworld:nonexistent-v3", "--out", str(out), "-n", "1"])
    assert res.exit_code == 1, res.output
    lines = [ln for ln in res.output.strip().splitlines() if not ln.startswith("collect:")]  # tqdm's bar
    assert len(lines) == 1 and "Traceback" not in res.output, res.output
    assert lines[0].startswith("echo-vla collect: error: --env metaworld:nonexistent-v3: unknown Meta-World task")
    assert not out.exists()
