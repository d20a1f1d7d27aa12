"""The order examples are read in: one shuffled permutation per epoch, cut into host batches.

Batch b of host `process_index` (of `process_count`) holds the global stream positions
p = process_index + (b * B + j) * process_count, j < B: the hosts' batches interleave into the
global batches of B * process_count, and together they read every example once per epoch.
Position p is example perm_e[p mod n] of epoch e = p // n, with perm_e a numpy permutation
seeded by (seed, e), or by (seed, 0) in every epoch when reshuffle is off (validation: one fixed
sequence, repeated).

Why not grain's MapDataset.shuffle: its index_shuffle costs 20-100 us per index on one CPU core,
which, with grain's per-element map and np.stack over dicts, was most of a cached pipeline's time
per sample (BENCHMARKS.md, input pipeline). A whole permutation costs ~10 ms per epoch of 600k
examples (4.8 MB) and a batch of positions is a few vectorised numpy operations.
"""

from __future__ import annotations

import sys

import numpy as np

_MASK64 = 0xFFFFFFFFFFFFFFFF


class BatchOrder:
    """Random-access source for grain: batch index -> {"ids": int64 [B], "positions": int64 [B]}.

    "ids" are flat example ids (relabel.py); "positions" the global stream positions, from which
    training draws its goals (so an example gets a new goal every epoch).
    """

    def __init__(self, n: int, seed: int, batch: int, process_index=0, process_count=1,
                 reshuffle=True):  # fmt: skip
        if n < 1 or batch < 1:
            raise ValueError(f"BatchOrder needs n >= 1 and batch >= 1 (got {n}, {batch})")
        self.n, self.seed, self.batch = int(n), int(seed) & _MASK64, int(batch)
        self.process_index, self.process_count = int(process_index), int(process_count)
        self.reshuffle = bool(reshuffle)
        self._perms: dict[int, np.ndarray] = {}

    def __len__(self) -> int:  # endless: epochs repeat; grain asks for a length
        return sys.maxsize // (self.batch * self.process_count) - 1

    def permutation(self, epoch: int) -> np.ndarray:
        """int64 [n]: the examples of `epoch` in reading order (cached: the last two epochs)."""
        key = int(epoch) if self.reshuffle else 0
        perm = self._perms.get(key)
        if perm is None:
            rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence([self.seed, key])))
            perm = rng.permutation(self.n).astype(np.int64)
            if len(self._perms) >= 2:
                self._perms.pop(min(self._perms))
            self._perms[key] = perm
        return perm

    def positions(self, index: int) -> np.ndarray:
        """int64 [B]: the global stream positions of this host's batch `index`."""
        j = np.arange(self.batch, dtype=np.int64)
        return self.process_index + (int(index) * self.batch + j) * self.process_count

    def __getitem__(self, index: int) -> dict:
        p = self.positions(index)
        epoch, k = np.divmod(p, self.n)
        ids = np.empty_like(p)
        for e in np.unique(epoch):  # a batch spans at most a few epochs
            sel = epoch == e
            ids[sel] = self.permutation(int(e))[k[sel]]
        return {"ids": ids, "positions": p}

    def __getstate__(self):  # grain pickles sources into its worker processes
        d = dict(self.__dict__)
        d["_perms"] = {}
        return d
