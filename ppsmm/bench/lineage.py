"""A rebuilt training's lineage: the stage records it replaced (`rebuilt_from`, and so on back), and which of them
holds the weights that made the recorded evaluation. A rebuild whose own replay ended some recorded episode
differently did not make it, so the weights to compare with are those of the newest record not shown otherwise."""
from __future__ import annotations

from typing import Any, Mapping


def replayed_otherwise(replayed: Mapping[str, Any] | None) -> bool:
    """A rebuilt run's replay that ended some recorded episode differently: its weights did not make them."""
    return bool(replayed) and replayed["identical"] < replayed["episodes"]


def evaluated_weights(earlier: Mapping[str, Any] | None) -> str | None:
    """The weights fingerprint of the run that made the recorded evaluation, searched from `earlier` (the record a
    rebuild replaces) back along `rebuilt_from`; None where that record has none (trained before fingerprints)."""
    while earlier and replayed_otherwise((earlier.get("result") or {}).get("replayed")):
        earlier = earlier.get("rebuilt_from")
    return ((earlier or {}).get("result") or {}).get("weights")


def weights_differ(earlier: Mapping[str, Any] | None, weights: str | None) -> bool | None:
    """Whether `weights` (a rebuild's fingerprint) differ from those that made the recorded evaluation; None where
    either is unknown. Identical replays alone cannot tell where every episode fails: other weights can end them
    all alike."""
    made_it = evaluated_weights(earlier)
    return None if made_it is None or weights is None else made_it != weights
