"""Disjoint splits of the procedural containers, by seed.

An instance is the pair (class, seed) (`ballpit.datasets.containers.make_container`). The splits
are disjoint seed ranges, so no instance is in two splits:

    split   seeds                   classes
    demo    [0, 1000)               mug only: the scripted demonstrations
    train   [1000, 1000000)         every class, with the extras cup, bottle, box
    eval    [1000000, 2000000)      mug, basket, bowl: held out from demos and training

`split_seed(split, index)` numbers the instances of a split from 0.
"""

from __future__ import annotations

from ballpit.datasets.containers import CLASSES, EVAL_CLASSES, Container, make_container

SPLIT_SEEDS: dict[str, tuple[int, int]] = {
    "demo": (0, 1000),
    "train": (1000, 1_000_000),
    "eval": (1_000_000, 2_000_000),
}
SPLIT_CLASSES: dict[str, tuple[str, ...]] = {"demo": ("mug",), "train": CLASSES, "eval": EVAL_CLASSES}


def split_seed(split: str, index: int) -> int:
    """The seed of instance `index` (from 0) of `split`."""
    if split not in SPLIT_SEEDS:
        raise ValueError(f"unknown split '{split}' (known: {', '.join(SPLIT_SEEDS)})")
    start, stop = SPLIT_SEEDS[split]
    if not 0 <= index < stop - start:
        raise ValueError(f"split '{split}' has {stop - start} instances, index {index} is out of range")
    return start + index


def split_of(seed: int) -> str:
    """The split a seed belongs to."""
    for name, (start, stop) in SPLIT_SEEDS.items():
        if start <= seed < stop:
            return name
    raise ValueError(f"seed {seed} is in no split")


def split_container(split: str, object_class: str, index: int, sizes: str = "compact") -> Container:
    """Instance `index` of `object_class` in `split`, its dimensions drawn from the `sizes`
    ranges (`ballpit.datasets.containers.SIZES`); the class must belong to the split."""
    if object_class not in SPLIT_CLASSES.get(split, ()):
        allowed = ", ".join(SPLIT_CLASSES.get(split, ()))
        raise ValueError(f"class '{object_class}' is not in split '{split}' ({allowed})")
    return make_container(object_class, split_seed(split, index), sizes)
