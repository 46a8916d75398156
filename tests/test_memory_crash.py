"""A child process appending, committing and consolidating is SIGKILLed at random points (20 times);
every entry whose append returned before the kill is still there after reopening."""

import multiprocessing as mp
import os
import random
import signal
import time
from collections import Counter

import pytest
import torch

from echo_vla.memory import ConeTreeConfig, MemoryBank, MemoryEntry
from echo_vla.memory.synthetic import SyntheticConfig, synthetic_memories

DIM = 33
CFG = ConeTreeConfig(leaf_capacity=32, min_split_size=8)


PER_RUN = 800
Z = synthetic_memories(20 * PER_RUN, SyntheticConfig(dim=DIM), seed=100)[0]  # distinct vectors: no dedup merges


def _child(path: str, log_path: str, run: int) -> None:
    z = Z[run * PER_RUN: (run + 1) * PER_RUN]
    bank = MemoryBank(path, dim=DIM, config=CFG)
    log = os.open(log_path, os.O_WRONLY | os.O_CREAT | os.O_APPEND)
    ep = 0
    i = 0
    while i + 5 <= len(z):
        for _ in range(5):
            eid = f"r{run}-{i}"
            bank.append(MemoryEntry(z=torch.from_numpy(z[i]), episode_id=f"r{run}-ep{ep}", id=eid))
            os.write(log, f"{eid}\n".encode())  # only after append returned
            i += 1
        bank.commit(f"r{run}-ep{ep}")
        bank.consolidate()
        ep += 1
    time.sleep(60)  # out of data: wait for the kill


@pytest.mark.slow
def test_sigkill_at_random_points_loses_no_returned_append(tmp_path):
    ctx = mp.get_context("fork")  # the child inherits the imports: no interpreter start per kill
    path = str(tmp_path / "bank")
    rnd = random.Random(0)
    returned: set[str] = set()
    kills = 0
    for run in range(20):
        log_path = str(tmp_path / f"log{run}.txt")
        p = ctx.Process(target=_child, args=(path, log_path, run), daemon=True)
        p.start()
        time.sleep(rnd.uniform(0.15, 0.6))
        os.kill(p.pid, signal.SIGKILL)
        p.join(10)
        assert p.exitcode == -signal.SIGKILL
        kills += 1
        if os.path.exists(log_path):
            with open(log_path) as f:
                returned.update(line.strip() for line in f if line.endswith("\n"))
        if not os.path.exists(os.path.join(path, "bank.json")):  # killed while creating it
            assert not returned
            continue
        with MemoryBank.open(path) as bank:  # refuses a corrupt bank, finishes interrupted clean-ups
            bank.tree.check()
            tree_ids = bank.tree.table.ids.to_list()
            pool_ids = [e.id for st in ("pool", "committed") for e in bank.pool_entries(st)]
            everything = Counter(tree_ids + pool_ids)
            missing = returned - set(everything)
            assert not missing, f"run {run}: {len(missing)} returned appends lost, e.g. {sorted(missing)[:3]}"
            assert max(everything.values(), default=1) == 1  # nothing duplicated between tree and pool
    assert kills == 20
    with MemoryBank.open(path) as bank:
        assert len(bank.tree) > 50 and bank.version > 5  # consolidations ran (and were interrupted) too
    assert len(returned) > 100  # the children did real work before being killed
