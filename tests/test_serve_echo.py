"""Serving TinyPi0 through the websocket server: actions equal the policy's own, episodes are reproducible."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest
import torch

from echo_vla.policies.text import TEXT_DIM, pad_token_rows
from echo_vla.policies.tiny_pi0 import TinyPi0, TinyPi0Config
from echo_vla.serve import BackgroundServer, PolicyClient, ServerConfig, ServerError
from echo_vla.serve.echo import EchoPolicyService


class HashTextEncoder:
    """Deterministic stand-in for MiniLM (no model load): 4 token rows per instruction from its sha256."""

    dim = TEXT_DIM

    def encode(self, instructions):
        rows = []
        for text in instructions:
            seed = int.from_bytes(hashlib.sha256(text.encode()).digest()[:4], "little")
            rows.append(torch.from_numpy(np.random.default_rng(seed).standard_normal((4, TEXT_DIM)).astype(np.float32)))
        return pad_token_rows(rows, TEXT_DIM)


def tiny_policy(seed: int = 0) -> TinyPi0:
    torch.manual_seed(seed)
    cfg = TinyPi0Config(state_dim=8, action_dim=7, chunk_size=10, width=32, depth=1, heads=2, expert_width=32,
                        expert_depth=1, expert_heads=2, num_steps=4)
    return TinyPi0(cfg, text_encoder=HashTextEncoder()).eval()


def wire(k: int, prompt: str = "put the bowl on the plate", images: bool = True) -> dict:
    obs = {"observation/state": np.linspace(-1.0, 1.0, 8) * (k + 1), "prompt": prompt}
    if images:
        obs["observation/image"] = np.full((224, 224, 3), k, np.uint8)
        obs["observation/wrist_image"] = np.zeros((224, 224, 3), np.uint8)
    return obs


def direct(policy: TinyPi0, states: list[np.ndarray], prompt: str, seed: int) -> list[np.ndarray]:
    g = torch.Generator().manual_seed(seed)
    return [policy.act({"state": s.astype(np.float32)}, prompt, generator=g) for s in states]


@pytest.fixture()
def policy_dir(tmp_path):
    policy = tiny_policy(1)
    policy.set_normalization(torch.randn(64, 8) * 2 + 1, torch.randn(64, 7) * 0.5)
    return policy.save(tmp_path / "policy")


def test_served_actions_equal_the_policy(policy_dir):
    service = EchoPolicyService.from_paths(policy_dir, variant="vanilla", seed=5, text_encoder=HashTextEncoder())
    reference = TinyPi0.load(policy_dir, text_encoder=HashTextEncoder())
    obs = [wire(k) for k in range(3)]
    want = direct(reference, [o["observation/state"] for o in obs], obs[0]["prompt"], seed=5)
    with BackgroundServer(service, ServerConfig(port=0)) as srv, PolicyClient(srv.url) as client:
        meta = client.metadata
        got = [client.infer(o)["actions"] for o in obs]
    assert (meta["action_horizon"], meta["action_dim"], meta["state_dim"]) == (10, 7, 8)
    assert meta["policy"] == "tiny-pi0:policy" and meta["variant"] == "vanilla"
    for g, w in zip(got, want, strict=True):
        assert g.shape == (10, 7)
        np.testing.assert_allclose(g, w, rtol=1e-5, atol=1e-5)
    assert not np.allclose(got[0], got[1])  # the state (and the noise stream) moves the actions


def test_episodes_are_reproducible_and_independent_across_clients():
    service = EchoPolicyService(tiny_policy(2), seed=0)
    with BackgroundServer(service, ServerConfig(port=0)) as srv:
        with PolicyClient(srv.url) as a, PolicyClient(srv.url) as b:
            a0 = a.infer(wire(0))["actions"]
            b0 = b.infer(wire(0))["actions"]  # interleaved with a's episode
            a1 = a.infer(wire(1))["actions"]
            b1 = b.infer(wire(1))["actions"]
            a_again = a.infer(dict(wire(0), reset=True))["actions"]  # a new episode re-seeds the noise
        np.testing.assert_array_equal(a0, b0)
        np.testing.assert_array_equal(a1, b1)
        np.testing.assert_array_equal(a0, a_again)


def test_failed_requests_leave_the_episode_untouched():
    service = EchoPolicyService(tiny_policy(3), seed=1)
    with BackgroundServer(service, ServerConfig(port=0)) as srv, PolicyClient(srv.url) as client:
        first = client.infer(wire(0, images=False))["actions"]  # cameras are optional for this policy
        with pytest.raises(ServerError, match=r"'observation/state' has shape \[39\], expected \[8\]"):
            client.infer(dict(wire(1), **{"observation/state": np.zeros(39)}))
        with pytest.raises(ServerError, match="'prompt' is empty"):
            client.infer(dict(wire(1), prompt="  "))
        with pytest.raises(ServerError, match="'observation/image' has shape"):
            client.infer(dict(wire(1), **{"observation/image": np.zeros((10, 10, 3), np.uint8)}))
        second = client.infer(wire(1))
    want = direct(service.policy, [wire(0)["observation/state"], wire(1)["observation/state"]], wire(0)["prompt"], 1)
    np.testing.assert_allclose(first, want[0], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(second["actions"], want[1], rtol=1e-5, atol=1e-5)
    assert second["step"] == 1


def test_refuses_policies_the_wire_cannot_feed():
    cfg = TinyPi0Config(state_dim=8, action_dim=7, image_dim=16, width=32, heads=2, expert_width=32, expert_heads=2)
    with pytest.raises(ValueError, match="image features"):
        EchoPolicyService(TinyPi0(cfg, text_encoder=HashTextEncoder()))


def test_batcher_groups_waiting_requests_and_isolates_failures():
    import threading

    from echo_vla.serve.echo import Batcher, _Request

    gate, sizes = threading.Event(), []

    def run_batch(batch):
        sizes.append(len(batch))
        if len(sizes) == 1:
            gate.wait(10)  # hold the first batch while the others queue up
        if any(r.prompt == "bad" for r in batch):
            raise ValueError("bad prompt")
        return np.stack([np.full((2, 2), r.state[0]) for r in batch])

    batcher = Batcher(run_batch, max_batch=8)
    results: dict = {}

    def call(i, prompt="ok"):
        try:
            results[i] = batcher.submit(_Request(np.array([float(i)], np.float32), prompt, torch.zeros(1, 2, 2)))
        except ValueError as exc:
            results[i] = exc

    threads = [threading.Thread(target=call, args=(0,))]
    threads[0].start()
    while not sizes:
        threading.Event().wait(0.01)
    threads += [threading.Thread(target=call, args=(i, "bad" if i == 3 else "ok")) for i in range(1, 6)]
    for t in threads[1:]:
        t.start()
    while batcher._queue.qsize() < 5:
        threading.Event().wait(0.01)
    gate.set()
    for t in threads:
        t.join(10)
    batcher.close()
    assert sizes[:2] == [1, 5]  # the five that queued ran together, then one by one after the failure
    assert isinstance(results[3], ValueError)
    for i in (0, 1, 2, 4, 5):
        np.testing.assert_array_equal(results[i], np.full((2, 2), float(i)))


def test_concurrent_clients_get_their_own_episode_actions():
    import threading

    service = EchoPolicyService(tiny_policy(4), seed=2)
    prompts = ["put the bowl on the plate", "open the top drawer", "turn on the stove", "pick up the book"]
    want = {p: direct(service.policy, [wire(k, p)["observation/state"] for k in range(4)], p, 2) for p in prompts}
    got: dict = {}
    with BackgroundServer(service, ServerConfig(port=0)) as srv:
        def robot(p):
            with PolicyClient(srv.url) as c:
                got[p] = [c.infer(wire(k, p))["actions"] for k in range(4)]

        threads = [threading.Thread(target=robot, args=(p,)) for p in prompts]
        for t in threads:
            t.start()
        for t in threads:
            t.join(60)
    assert service.batcher.rows >= 16
    for p in prompts:
        for g, w in zip(got[p], want[p], strict=True):
            np.testing.assert_allclose(g, w, rtol=1e-4, atol=1e-5)


# ------------------------------------------------------------------------------------ ECHO memory
def echo_parts(tmp_path, variant: str = "echo", proj_scale: float = 0.0, seed: int = 0, prefill: int = 0):
    from echo_vla.fusion import EchoConfig, EchoMemory
    from echo_vla.hae.model import HyperbolicAutoencoder
    from echo_vla.memory.store import MemoryBank

    torch.manual_seed(seed)
    policy = tiny_policy(seed)
    hae = HyperbolicAutoencoder(in_dim=32, latent_dim=16, hidden_dim=32, dropout=0.0).eval()
    bank = MemoryBank(tmp_path / "bank", dim=17)
    if prefill:  # memories near the states the policy produces, consolidated into the tree
        from echo_vla.memory import MemoryEntry

        with torch.no_grad():
            z = hae.encode(torch.randn(prefill, 32))
        # fixed ids: the tree breaks exact ties by entry order, and random ids would make the lookups vary
        bank.append_many([MemoryEntry(z=z[i], instruction="earlier task", subgoal=f"sg{i % 3}", actions=torch.zeros(10, 7),
                                      episode_id=f"old{i // 4}", step=i % 4, id=f"m{seed}-{i:04d}")
                          for i in range(prefill)])
        for e in {f"old{i // 4}" for i in range(prefill)}:
            bank.commit(e)
        bank.consolidate()
    echo = EchoMemory(hae, 32, memory=bank, config=EchoConfig(variant=variant, latent_dim=16, heads=8, k_ret=2))
    if proj_scale:
        with torch.no_grad():  # a "trained" pathway: the residual is no longer zero
            echo.injector.proj.weight.copy_(torch.randn_like(echo.injector.proj.weight) * proj_scale)
            echo.injector.alpha_0 = 1.0
    return policy, echo.eval(), bank


def local_echo_episode(policy, echo_proto, states, prompt, seed):
    """What one robot would get running TinyPi0 + its own EchoMemory locally (no server, no batching)."""
    from echo_vla.policies.tiny_pi0 import TinyPi0Adapter
    from echo_vla.serve.echo import _session_echo

    echo = _session_echo(echo_proto)
    echo.reset(prompt, episode_id="local")
    g = torch.Generator().manual_seed(seed)
    with TinyPi0Adapter().attach(policy, echo):
        return [policy.act({"state": s.astype(np.float32)}, prompt, generator=g) for s in states]


def test_fresh_pathway_leaves_actions_unchanged(tmp_path):
    policy, echo, bank = echo_parts(tmp_path)
    want = direct(policy, [wire(k)["observation/state"] for k in range(3)], wire(0)["prompt"], 0)
    service = EchoPolicyService(policy, echo=echo, bank=bank, seed=0, judge="client")
    with BackgroundServer(service, ServerConfig(port=0)) as srv, PolicyClient(srv.url) as client:
        assert client.metadata["variant"] == "echo" and client.metadata["memory"]["entries"] == 0
        got = [client.infer(wire(k))["actions"] for k in range(3)]
    for g, w in zip(got, want, strict=True):
        np.testing.assert_allclose(g, w, rtol=1e-5, atol=1e-5)
    assert service.closed and bank._closed


@pytest.mark.parametrize("variant", ["short_term", "echo", "echo_start"])
def test_each_robot_gets_its_own_memory_state_in_a_batch(tmp_path, variant):
    """Batched rows equal each robot's own EchoMemory; "echo_start": every lookup asks with the robot's own
    episode start (``query="episode_start"``) and s_t comes from that match (``match_tau``)."""
    import threading

    start = variant == "echo_start"
    policy, echo, bank = echo_parts(tmp_path, variant="echo" if start else variant, proj_scale=0.5,
                                    prefill=80 if start else 24)
    if start:
        echo.config.query, echo.config.lookahead, echo.config.match_tau = "episode_start", "outcome", 1.0
    prompts = ["put the bowl on the plate", "open the top drawer", "turn on the stove"]
    seqs = {p: [wire(k + 3 * i, p)["observation/state"] for k in range(4)] for i, p in enumerate(prompts)}
    want = {p: local_echo_episode(policy, echo, seqs[p], p, 0) for p in prompts}
    vanilla = direct(policy, seqs[prompts[0]], prompts[0], 0)
    assert not np.allclose(want[prompts[0]][1], vanilla[1], atol=1e-4)  # the short-term memory acts
    service = EchoPolicyService(policy, echo=echo, bank=bank, seed=0, judge="client")
    got: dict = {}
    barrier = threading.Barrier(len(prompts))
    opened = []  # every robot's session (the router only holds the last batch's)
    open_session = service.open_session
    service.open_session = lambda: opened.append(open_session()) or opened[-1]
    with BackgroundServer(service, ServerConfig(port=0)) as srv:
        def robot(p):
            with PolicyClient(srv.url) as c:
                out = []
                for s in seqs[p]:
                    barrier.wait(10)  # all robots in flight together, so their rows share batches
                    out.append(c.infer({"observation/state": s, "prompt": p})["actions"])
                got[p] = out

        threads = [threading.Thread(target=robot, args=(p,)) for p in prompts]
        for t in threads:
            t.start()
        for t in threads:
            t.join(60)
    assert service.batcher.rows > service.batcher.batches  # some batches held several robots
    sessions_traces = [t for t in opened if getattr(t, "echo", None) is not None]
    assert len(sessions_traces) == len(prompts) and all(len(s.echo.traces) == 4 for s in sessions_traces)
    if variant != "short_term":
        assert all(len(s.echo.traces[-1]["ids"]) == 2 for s in sessions_traces)  # k_ret memories retrieved
    if start:  # one answer per episode, the first frame's; the robots' first frames differ, and so do theirs
        assert all(len({tuple(t["ids"]) for t in s.echo.traces}) == 1 for s in sessions_traces)
        assert len({tuple(s.echo.traces[0]["ids"]) for s in sessions_traces}) > 1
    for p in prompts:
        for g, w in zip(got[p], want[p], strict=True):
            np.testing.assert_allclose(g, w, rtol=1e-4, atol=1e-5)


def test_memory_commit_discard_and_failed_requests(tmp_path):
    from echo_vla.memory.store import MemoryBank

    policy, echo, bank = echo_parts(tmp_path, variant="cone_tree")
    service = EchoPolicyService(policy, echo=echo, bank=bank, seed=0, judge="client")
    with BackgroundServer(service, ServerConfig(port=0)) as srv:
        with PolicyClient(srv.url) as client:
            client.infer(wire(0))
            client.infer(dict(wire(1), subgoal="grasp bowl"))
            with pytest.raises(ServerError, match="has shape"):  # a failed request with a mark writes nothing
                client.infer(dict(wire(2), subgoal="bad", **{"observation/state": np.zeros(5)}))
            with pytest.raises(ServerError, match="'subgoal' must be a non-empty string"):
                client.infer(dict(wire(2), subgoal=""))
            assert bank.counts()["pool"] == 1
            client.infer(dict(wire(2), subgoal="place bowl"))
            summary = client.end_episode(True)
            assert summary["committed"] == 2 and len(summary["entry_ids"]) == 2
            assert bank.counts() == {"pool": 0, "committed": 2, "tree": 0}
            kept = [bank.get(i) for i in summary["entry_ids"]]
            assert [e.subgoal for e in kept] == ["grasp bowl", "place bowl"]
            assert all(e.instruction == wire(0)["prompt"] and e.episode_id == summary["episode_id"] for e in kept)
            assert [e.step for e in kept] == [1, 2] and kept[0].actions.shape == (10, 7)
            failed = client.infer(dict(wire(3, "open the drawer"), subgoal="pull"))["episode_id"]
            assert client.end_episode(False) == {"committed": 0, "discarded": 1, "entry_ids": [], "lookups": 1,
                                                 "episode_id": failed, "success": False, "steps": 1}
            assert bank.counts()["pool"] == 0
            client.infer(dict(wire(5), subgoal="left open"))  # the disconnect discards it
            assert bank.counts()["pool"] == 1
    reopened = MemoryBank.open(tmp_path / "bank")
    assert reopened.counts() == {"pool": 0, "committed": 2, "tree": 0}
    reopened.close()


def test_episode_start_query_records_the_first_frame_as_a_start_memory(tmp_path):
    """With ``EchoConfig.query="episode_start"`` the session records each episode's first frame as a "start"
    memory (what later episodes' first frames are compared with), committed with the episode."""
    policy, echo, bank = echo_parts(tmp_path, variant="cone_tree")
    echo.config.query, echo.config.lookahead = "episode_start", "outcome"
    service = EchoPolicyService(policy, echo=echo, bank=bank, seed=0, judge="client")
    with BackgroundServer(service, ServerConfig(port=0)) as srv:
        with PolicyClient(srv.url) as client:
            client.infer(wire(0))
            client.infer(dict(wire(1), subgoal="grasp bowl"))
            summary = client.end_episode(True)
            kept = [bank.get(i) for i in summary["entry_ids"]]
    assert [(e.subgoal, e.step) for e in kept] == [("start", 0), ("grasp bowl", 1)]


def test_gripper_judge_records_grasp_and_release(tmp_path):
    policy, echo, bank = echo_parts(tmp_path, variant="cone_tree")
    service = EchoPolicyService(policy, echo=echo, bank=bank, seed=0, judge="gripper")

    def libero_state(width):
        return np.array([0.1, 0.0, 0.2, 0.0, 0.0, 0.0, width / 2, -width / 2])

    widths = [0.078] * 3 + [0.06, 0.045, 0.04, 0.04, 0.04, 0.04] + [0.06, 0.078, 0.078, 0.078, 0.078]
    with BackgroundServer(service, ServerConfig(port=0)) as srv, PolicyClient(srv.url) as client:
        for w in widths:
            client.infer({"observation/state": libero_state(w), "prompt": "put the bowl on the plate"})
        summary = client.end_episode(True)
        subgoals = [bank.get(i).subgoal for i in summary["entry_ids"]]
    assert subgoals == ["grasp_1", "release_1"]


def test_echo_variant_consolidates_in_the_background(tmp_path):
    policy, echo, bank = echo_parts(tmp_path, variant="echo")
    service = EchoPolicyService(policy, echo=echo, bank=bank, seed=0, judge="client")
    with BackgroundServer(service, ServerConfig(port=0)) as srv, PolicyClient(srv.url) as client:
        for k in range(3):
            client.infer(dict(wire(k), subgoal=f"step {k}"))
        summary = client.end_episode(True)
        assert summary["consolidation"] == "scheduled"
        assert service.consolidator.wait(timeout=30)
        counts = bank.counts()
        assert counts["committed"] == 0 and counts["pool"] == 0 and bank.version >= 1
        assert sum(e.count for e in bank.tree.table.entries()) == 3  # every committed entry (merged or not)
        # the next episode retrieves from the consolidated tree
        client.infer(wire(9, "put the bowl on the plate"))
        assert service.metadata()["memory"]["tree"] == counts["tree"]


def test_overflowing_state_is_refused_by_name_and_changes_nothing(tmp_path):
    """Defect 4: 1e300 / 3e38 state slipped past validation, failed as "v contains NaN or Inf", and, sent with
    a new prompt, still ended the running episode (its memories discarded)."""
    policy, echo, bank = echo_parts(tmp_path, variant="cone_tree")
    service = EchoPolicyService(policy, echo=echo, bank=bank, seed=0, judge="client")
    with BackgroundServer(service, ServerConfig(port=0)) as srv, PolicyClient(srv.url) as client:
        first = client.infer(dict(wire(0), subgoal="grasp bowl"))
        for bad in (np.full(8, 1e300), np.full(8, 3e38, np.float32), np.full(8, -2e4)):
            with pytest.raises(ServerError, match=r"'observation/state' holds a value of magnitude \S+, beyond the "
                                                  r"limit of 10000"):
                client.infer(dict(wire(1, "open the drawer"), **{"observation/state": bad}))  # a new prompt, too
        assert bank.counts()["pool"] == 1  # the running episode's memory is still pending
        second = client.infer(wire(1))
        assert second["episode_id"] == first["episode_id"] and second["step"] == 1
        assert client.end_episode(True)["committed"] == 1


def test_a_new_episode_whose_first_request_fails_leaves_the_running_one(tmp_path):
    """Defect 4, second half: a policy failure after validation on a new prompt changes nothing either."""
    policy, echo, bank = echo_parts(tmp_path, variant="cone_tree")
    service = EchoPolicyService(policy, echo=echo, bank=bank, seed=0, judge="client")
    real = service._prefix

    def flaky(batch):
        if any(r.prompt == "explode" for r in batch):
            raise RuntimeError("simulated model failure")
        return real(batch)

    service._prefix = flaky
    with BackgroundServer(service, ServerConfig(port=0)) as srv:
        with PolicyClient(srv.url) as clean:  # the same episode without the failure in the middle
            want = [clean.infer(wire(k))["actions"] for k in range(3)]
        with PolicyClient(srv.url) as client:
            got = [client.infer(dict(wire(0), subgoal="grasp bowl"))["actions"]]
            with pytest.raises(ServerError, match="internal error: RuntimeError: simulated model failure"):
                client.infer(wire(1, "explode"))
            for k in (1, 2):
                reply = client.infer(wire(k))
                assert reply["step"] == k
                got.append(reply["actions"])
            summary = client.end_episode(True)
    assert summary["committed"] == 1 and summary["steps"] == 3
    for g, w in zip(got, want, strict=True):  # the noise stream and the short-term buffer were untouched
        np.testing.assert_allclose(g, w, rtol=1e-5, atol=1e-6)


def test_handshake_metadata_reports_the_current_bank(tmp_path):
    """Defect 5: the memory counts in the metadata were fixed at server start."""
    policy, echo, bank = echo_parts(tmp_path, variant="echo", prefill=8)
    service = EchoPolicyService(policy, echo=echo, bank=bank, seed=0, judge="client")
    with BackgroundServer(service, ServerConfig(port=0)) as srv:
        with PolicyClient(srv.url) as client:
            start = client.metadata["memory"]
            assert (start["entries"], start["version"]) == (8, 1)
            for k in range(3):
                client.infer(dict(wire(k), subgoal=f"step {k}"))
            assert client.end_episode(True)["committed"] == 3
            assert service.consolidator.wait(timeout=30)
        with PolicyClient(srv.url) as later:
            now = later.metadata["memory"]
    assert now["version"] == 2 and now["committed"] == 0 and now["pool"] == 0
    assert now["entries"] == now["tree"] == 11  # 8 prefilled + 3 committed by this server


WARM = r'''
import json, sys
from pathlib import Path
sys.path.insert(0, sys.argv[1])
from test_serve_echo import echo_parts
from echo_vla.serve.echo import EchoPolicyService
from echo_vla.memory import retrieval

policy, echo, bank = echo_parts(Path(sys.argv[2]), variant="cone_tree")  # an empty bank: no search reaches the kernel
compiled_before = bool(retrieval._KERNEL and retrieval._KERNEL[0] is not None and retrieval._KERNEL[0].signatures)
service = EchoPolicyService(policy, echo=echo, bank=bank, judge="client")
report = service.warm_up()
kernel = retrieval._KERNEL[0] if retrieval._KERNEL else None
print(json.dumps({"before": compiled_before, "report": report, "signatures": len(kernel.signatures) if kernel else 0}))
service.close()
'''


def test_warm_up_compiles_the_beam_kernel_even_for_an_empty_bank(tmp_path):
    """Defect 3: on a cold numba cache the first request took 7.5-19 s while the server said "listening"."""
    import json
    import os
    import subprocess
    import sys
    from pathlib import Path

    pytest.importorskip("numba")
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "cold-cache"))
    done = subprocess.run([sys.executable, "-c", WARM, str(Path(__file__).parent), str(tmp_path)], capture_output=True,
                          text=True, timeout=600, env=env)
    assert done.returncode == 0, done.stderr[-3000:]
    out = json.loads(done.stdout.strip().splitlines()[-1])
    assert out["before"] is False and out["report"]["beam_kernel"] == "numba" and out["signatures"] == 1


@pytest.mark.parametrize("admit_after_ms", [0.0, 60_000.0])
def test_a_request_arriving_mid_sampling_joins_at_the_next_step(admit_after_ms):
    """Load: a request that arrived during a batch waited for all of it and ran in the next one (8-client
    p99 2.13x the single-client p99). Now it joins the running integration at a step boundary: the first
    one once it has waited ``admit_after_ms`` (0: the very next step), or when nothing else is in flight."""
    import threading

    service = EchoPolicyService(tiny_policy(5), seed=0, admit_after_ms=admit_after_ms)
    steps_seen: list[list[int]] = []
    hold, held = threading.Event(), threading.Event()
    real = service._denoise

    def logged(active):
        if len(active) == 1 and active[0].step == 3 and not held.is_set():
            held.set()
            hold.wait(10)  # the first request is mid-integration while the second one arrives
        steps_seen.append([a.step for a in active])
        real(active)

    service._denoise = logged
    out: dict = {}
    gens = {p: torch.Generator().manual_seed(0) for p in ("put the bowl on the plate", "open the drawer")}

    def run(p, k):
        out[p] = service.act(wire(k, p)["observation/state"].astype(np.float32), p, gens[p])

    first = threading.Thread(target=run, args=("put the bowl on the plate", 0))
    first.start()
    assert held.wait(30)
    second = threading.Thread(target=run, args=("open the drawer", 1))
    second.start()
    while service.batcher._queue.qsize() < 1:
        threading.Event().wait(0.005)
    hold.set()
    first.join(30)
    second.join(30)
    service.close()
    n = service.policy.config.num_steps
    if admit_after_ms:  # still inside its admission window when the first row finished: admitted then
        assert steps_seen == [[s] for s in range(n)] * 2
        assert (service.batcher.rows, service.batcher.batches, service.batcher.steps) == (2, 2, 2 * n)
    else:
        assert steps_seen[:4] == [[0], [1], [2], [3]]
        assert steps_seen[4:n] == [[s, s - 4] for s in range(4, n)]  # one batch, two flow times
        assert steps_seen[n:] == [[s] for s in range(n - 4, n)]
        assert (service.batcher.rows, service.batcher.batches, service.batcher.steps) == (2, 2, n + 4)
    for p, k in (("put the bowl on the plate", 0), ("open the drawer", 1)):  # what each robot gets alone
        want = direct(service.policy, [wire(k, p)["observation/state"]], p, 0)[0]
        np.testing.assert_allclose(out[p].actions, want, rtol=1e-5, atol=1e-5)


def gripper_trial(success: bool, x0: float = 0.0) -> list[np.ndarray]:
    """LIBERO-layout states at each request of one pick-and-place trial (the hand moves along x)."""
    frames, x = [(x0, 0.078)] * 2, x0
    frames += [(x := x + 0.04, 0.078) for _ in range(3)]
    frames += [(x, w) for w in (0.06, 0.045, 0.04, 0.04, 0.04, 0.04)]
    frames += [(x := x + 0.04, 0.04) for _ in range(3)]
    frames += [(x, w) for w in ((0.06, 0.078, 0.078, 0.078, 0.078) if success else (0.02, 0.0, 0.0, 0.0, 0.0))]
    return [np.array([x, 0.1, 1.1, np.pi, 0.0, 0.0, w / 2, -w / 2]) for x, w in frames]


def test_gripper_commit_judge_decides_episodes_that_end_without_episode_end(tmp_path):
    policy, echo, bank = echo_parts(tmp_path, variant="cone_tree")
    with pytest.raises(ValueError, match="commit_judge must be None or 'gripper'"):
        EchoPolicyService(policy, echo=echo, bank=bank, commit_judge="vlm")
    service = EchoPolicyService(policy, echo=echo, bank=bank, seed=0, judge="gripper", commit_judge="gripper")
    prompt = "put the bowl on the plate"
    with BackgroundServer(service, ServerConfig(port=0)) as srv:
        with PolicyClient(srv.url) as client:
            assert client.metadata["commit_judge"] == "gripper"
            for s in gripper_trial(True):
                client.infer({"observation/state": s, "prompt": prompt})
            starts = []
            for s in gripper_trial(False):  # the next trial: back at the start pose
                starts.append(client.infer({"observation/state": s, "prompt": prompt}).get("episode_start"))
            first = starts[0]
            assert first["reason"] == "start_pose" and first["previous"]["success"] is True
            assert first["previous"]["committed"] == 2 and first["previous"]["verdict"]["reached"] == ["grasp_1",
                                                                                                       "release_1"]
            assert bank.counts() == {"pool": 1, "committed": 2, "tree": 0}  # trial 2's grasp is pending
            for s in gripper_trial(True)[:4]:  # a third trial, cut off by the disconnect before any grasp
                client.infer({"observation/state": s, "prompt": prompt})
            assert bank.counts()["pool"] == 0  # trial 2 (the object was lost) was judged and discarded
    reopened = type(bank).open(tmp_path / "bank")
    assert reopened.counts() == {"pool": 0, "committed": 2, "tree": 0}
    reopened.close()
