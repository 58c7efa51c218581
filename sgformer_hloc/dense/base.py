"""What every part of a dense-matching run shares: its error, its statistics, the pair type."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

Pair = tuple[str, str]
Matcher = Callable[[dict], dict]


class DenseMatchingError(RuntimeError):
    """Bad inputs or outputs of a dense-matching run (images, provenance, paths)."""


@dataclasses.dataclass
class DenseStats:
    """Timings (s) and counts of one run; ``outside_forward`` is the share of wall time spent
    outside the network forward (data loading stalls, aggregation, writing, setup)."""

    pairs_total: int = 0
    pairs_matched: int = 0
    pairs_from_journal: int = 0
    images_built: int = 0
    keypoints_per_image: float = 0.0
    wall: float = 0.0
    forward: float = 0.0
    setup: float = 0.0
    model_build: float = 0.0
    matching: float = 0.0
    aggregation: float = 0.0
    writing: float = 0.0
    loop: float = 0.0  # matching loop without the model build (sharded: the slowest rank's)
    world_size: int = 1

    @property
    def pairs_per_s(self) -> float:
        return self.pairs_matched / self.loop if self.loop > 0 else float("nan")

    @property
    def outside_forward(self) -> float:
        """Share of the processes' time outside the forward (sharded: over all ranks)."""
        busy = self.wall * self.world_size
        return 1.0 - self.forward / busy if busy > 0 else float("nan")

    def summary(self) -> str:
        """One line for the log."""
        by = f" by {self.world_size} processes" if self.world_size > 1 else ""
        return (f"{self.pairs_total} pairs ({self.pairs_matched} matched now{by}) in {self.wall:.1f} s, "
                f"{self.pairs_per_s:.2f} pairs/s, {100 * self.outside_forward:.1f}% of the time "
                "outside the network forward.")

    def merge_ranks(self, ranks: list[dict]) -> None:
        """Rank 0's view of a sharded run: pairs and forward time of all ranks, the slowest loop."""
        self.world_size = len(ranks)
        self.pairs_matched = sum(r["pairs_matched"] for r in ranks)
        self.forward = sum(r["forward"] for r in ranks)
        self.loop = max(r["loop"] for r in ranks)
        self.matching = max(r["matching"] for r in ranks)
        self.model_build = max(r["model_build"] for r in ranks)

