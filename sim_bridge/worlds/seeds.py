"""Disjoint seed ranges for training, validation and test layouts (DESIGN.md "Seeds")."""

from __future__ import annotations

SEED_RANGES: dict[str, range] = {
    "train": range(0, 1_000_000),
    "val": range(1_000_000, 1_100_000),
    "test": range(1_100_000, 1_200_000),
}
"""Split name -> the seeds reserved for it. The ranges do not overlap."""


def split_of(seed: int) -> str:
    """Returns the split ("train", "val" or "test") a seed belongs to.

    Raises:
        ValueError: If the seed lies in no split's range.
    """
    for split, seeds in SEED_RANGES.items():
        if seed in seeds:
            return split
    raise ValueError(
        f"seed {seed} is in no split: "
        + ", ".join(f"{name} [{r.start}, {r.stop})" for name, r in SEED_RANGES.items())
    )


def seeds_for(split: str, n: int, offset: int = 0) -> range:
    """Returns n consecutive seeds of a split, starting offset seeds into its range.

    Args:
        split: "train", "val" or "test".
        n: Number of seeds (>= 0).
        offset: Position in the split's range of the first seed (>= 0).

    Returns:
        A range of seeds, all inside the split's range.

    Raises:
        ValueError: For an unknown split, negative n or offset, or a request past the range's end.
    """
    if split not in SEED_RANGES:
        raise ValueError(f"unknown split {split!r}; known: {sorted(SEED_RANGES)}")
    if n < 0 or offset < 0:
        raise ValueError(f"n and offset must be non-negative, got n={n}, offset={offset}")
    seeds = SEED_RANGES[split]
    if offset + n > len(seeds):
        raise ValueError(f"split {split!r} holds {len(seeds)} seeds; offset {offset} + n {n} is past its end")
    return range(seeds.start + offset, seeds.start + offset + n)
