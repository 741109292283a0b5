"""Reading a Rerun recording back with rerun's own reader (tests only)."""

from __future__ import annotations

from pathlib import Path
def read_series(path: str | Path) -> dict:
    """Rows per entity path of a recording, read back with rerun's own reader."""
    from rerun.chunk import RrdReader

    rows: dict[str, int] = {}
    for chunk in RrdReader(str(path)).stream():
        rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
    return rows
