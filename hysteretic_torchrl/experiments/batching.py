"""The points of one batch: configs that differ only in
:data:`~hysteretic_torchrl.experiments.configs.BATCHED` (seed and rates) run side by side in one
tensor program, and share one identity. Plain Python, no torch."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from hysteretic_torchrl.experiments.configs import BATCHED
from hysteretic_torchrl.output.files import identity


def batch_key(config: Any) -> dict:
    """Every field of ``config`` but those the points of one batch may differ in
    (:data:`~hysteretic_torchrl.experiments.configs.BATCHED`)."""
    values = {f.name: getattr(config, f.name) for f in dataclasses.fields(config)}
    return {k: str(v) if isinstance(v, Path) else v for k, v in values.items() if k not in BATCHED}


def batch_identity(configs: Sequence[Any]) -> dict:
    """The identity of a batch of points (configs whose :func:`batch_key` is the same,
    checked): one config's own :func:`identity`, or each point's."""
    if not configs:
        raise ValueError("a batch needs at least one config")
    first = batch_key(configs[0])
    for config in configs[1:]:
        if type(config) is not type(configs[0]):
            raise ValueError("the points of a batch are configs of one experiment")
        other = batch_key(config)
        diff = sorted(k for k in first if first[k] != other[k])
        if diff:
            raise ValueError(
                f"the points of a batch may differ only in {', '.join(BATCHED)}, not in "
                f"{', '.join(diff)}"
            )
    if len(configs) == 1:
        return identity(configs[0])
    return {"batch": [identity(config) for config in configs]}
