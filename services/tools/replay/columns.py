"""Columns for `rr.send_columns`, built with Rerun's public archetype API only.

Every helper takes numpy arrays and returns what `send_columns` wants: the time columns,
and an archetype's `.columns(...)` partitioned into one row per time (`lengths`: how many
instances each row holds; 0 is an empty row, which clears what the entity showed).
"""

from __future__ import annotations

import numpy as np


def timelines(**columns) -> list:
    import rerun as rr

    return [rr.TimeColumn(name, sequence=np.asarray(v, dtype=np.int64))
            for name, v in columns.items()]


def scalars(values: np.ndarray, width: int = 1):
    """Rows of `width` float64 scalars (several series of one entity when width > 1)."""
    import rerun as rr

    values = np.ascontiguousarray(values, dtype=np.float64).reshape(-1)
    n = len(values) // width
    return rr.Scalars.columns(scalars=values).partition(np.full(n, width))


def points(xy: np.ndarray, lengths: np.ndarray, class_ids: np.ndarray | None = None,
           labels: list[str] | None = None):
    """Rows of 2-D points (float32), optionally each with a class id or a label."""
    import rerun as rr

    fields = {"positions": np.ascontiguousarray(xy, dtype=np.float32).reshape(-1, 2)}
    if class_ids is not None:
        fields["class_ids"] = np.asarray(class_ids, dtype=np.uint16)
    if labels is not None:
        fields["labels"] = labels
    return rr.Points2D.columns(**fields).partition(np.asarray(lengths))


def arrows(vectors: np.ndarray, lengths: np.ndarray):
    """Rows of 2-D arrow vectors (their origins are static)."""
    import rerun as rr

    flat = np.ascontiguousarray(vectors, dtype=np.float32).reshape(-1, 2)
    return rr.Arrows2D.columns(vectors=flat).partition(np.asarray(lengths))
