"""Per-stage contact sets: which of the problem's contacts (the candidates) are active at each stage."""

from __future__ import annotations

import numpy as np

__all__ = ["contact_sets", "force_columns"]


def contact_sets(contacts, N: int, active) -> np.ndarray:
    """The (N, n_contacts) boolean table of the contacts active at each stage.

    ``active``: None (every contact at every stage), an (N, n_contacts) boolean array, or N sequences of
    contact names (``contact.name``, the problem's contacts) — one per stage, possibly empty. Raises
    ``ValueError`` (``TypeError`` for a wrong kind of input) naming the problem: a wrong shape, a number of
    stages other than N, an unknown contact name.
    """
    nc = len(contacts)
    if active is None:
        return np.ones((N, nc), dtype=bool)
    if isinstance(active, np.ndarray):
        if active.dtype != bool:
            raise TypeError(f"contact sets as an array must be boolean (N, n_contacts), got dtype {active.dtype}")
        if active.shape != (N, nc):
            raise ValueError(f"contact sets have shape {active.shape}; expected (N, n_contacts) = ({N}, {nc})")
        return active.copy()
    if isinstance(active, str):
        raise TypeError("contact sets must be one sequence of contact names per stage, got a string")
    seq = list(active)
    if len(seq) != N:
        raise ValueError(f"contact sets given for {len(seq)} stages; the horizon has N = {N} stages")
    names = [c.name for c in contacts]
    out = np.zeros((N, nc), dtype=bool)
    for i, stage in enumerate(seq):
        if isinstance(stage, str):
            raise TypeError(f"stage {i}'s contact set must be a sequence of contact names, got the string {stage!r}")
        for name in stage:
            if name not in names:
                raise ValueError(f"stage {i}: unknown contact {name!r} (the problem's contacts: "
                                 f"{', '.join(map(repr, names)) or 'none'})")
            out[i, names.index(name)] = True
    return out


def force_columns(contacts) -> tuple[list, np.ndarray]:
    """(per contact its columns in f (point: 3, surface: 6) as an int array, the contact of each column of f)."""
    cols, owner, k = [], [], 0
    for c, contact in enumerate(contacts):
        cols.append(np.arange(k, k + contact.dim, dtype=np.int64))
        owner += [c] * contact.dim
        k += contact.dim
    return cols, np.asarray(owner, dtype=np.int64)
