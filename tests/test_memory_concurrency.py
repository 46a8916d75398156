"""One thread appends and commits, the background consolidator runs, another thread searches."""

import threading
import time
from collections import Counter

import numpy as np
import torch

from echo_vla.memory import BackgroundConsolidator, ConeTreeConfig, MemoryBank, MemoryEntry
from echo_vla.memory.lorentz_np import dist_rows
from echo_vla.memory.synthetic import SyntheticConfig, synthetic_memories

DIM = 33


def test_append_consolidate_search_concurrently(tmp_path):
    z, _ = synthetic_memories(1400, SyntheticConfig(dim=DIM), seed=0)
    queries = synthetic_memories(20, SyntheticConfig(dim=DIM), seed=1)[0]
    bank = MemoryBank(tmp_path / "b", dim=DIM, config=ConeTreeConfig(leaf_capacity=32, min_split_size=8))
    bank.append_many([MemoryEntry(z=torch.from_numpy(z[i]), episode_id="seed", id=f"s{i}") for i in range(200)])
    bank.commit("seed")
    bank.consolidate()
    committed = {f"s{i}" for i in range(200)}
    discarded: set[str] = set()
    errors: list[BaseException] = []
    torn: list[str] = []
    done = threading.Event()
    searches = [0]

    def writer():
        try:
            i, ep = 200, 0
            while i + 10 <= len(z):
                ids = [f"e{j}" for j in range(i, i + 10)]
                bank.append_many([MemoryEntry(z=torch.from_numpy(z[j]), episode_id=f"ep{ep}", id=f"e{j}")
                                  for j in range(i, i + 10)])
                if ep % 4 == 3:
                    bank.discard(f"ep{ep}")
                    discarded.update(ids)
                else:
                    bank.commit(f"ep{ep}")
                    committed.update(ids)
                i, ep = i + 10, ep + 1
                time.sleep(0.002)
        except BaseException as exc:
            errors.append(exc)
        finally:
            done.set()

    def searcher():
        r = bank.retriever("cone_tree", beam_width=3, count_hits=False)
        k = 0
        while not done.is_set() or k < 50:
            q = queries[k % len(queries)]
            k += 1
            try:
                res = r.search(torch.from_numpy(q), 5)
                hits, scores, vectors = res.entries[0], res.scores[0], res.vectors[0]
                if len(hits) != 5:
                    torn.append(f"{len(hits)} hits")
                    continue
                v = vectors.numpy()
                expect = np.exp(-dist_rows(v, q))
                if not np.allclose(scores.numpy(), expect, atol=1e-4):
                    torn.append("scores do not match the returned vectors")
                if any(not torch.equal(e.z, vectors[j]) for j, e in enumerate(hits)):
                    torn.append("entries do not match vectors")
                if len(set(hits.ids)) != 5:
                    torn.append("duplicate hits")
                if not bool((scores[:-1] >= scores[1:]).all()):
                    torn.append("not sorted")
            except BaseException as exc:
                errors.append(exc)
                return
        searches[0] = k

    cons = BackgroundConsolidator(bank, pool_trigger=40, poll_s=0.01)
    with cons:
        threads = [threading.Thread(target=writer), threading.Thread(target=searcher)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(120)
        cons.wait(cons.idle(), timeout=60)
    assert not errors, errors
    assert not cons.errors, cons.errors
    assert not torn, torn[:5]
    assert len(cons.reports) >= 2  # the consolidator really ran while the others worked
    assert searches[0] >= 50
    ids = bank.tree.table.ids.to_list()
    counts = Counter(ids)
    assert set(counts) == committed and max(counts.values()) == 1  # every committed entry exactly once
    assert not (set(ids) & discarded)
    assert bank.counts()["committed"] == 0
    bank.tree.check()
    bank.close()
