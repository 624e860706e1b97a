"""A rerun recording read back: its scalar series, text logs and values, by entity path."""

from __future__ import annotations

import dataclasses
import math
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from masq_deploy.errors import MasqDeployError
from masq_deploy.telemetry import paths


class RecordingError(MasqDeployError, ValueError):
    """A recording that is missing or is not a rerun recording."""


@dataclasses.dataclass
class Series:
    """One scalar entity's rows, sorted by time.

    Attributes:
        t: (n,) time (s since the recording's first tick).
        tick: (n,) tick index (-1 where the row has none).
        values: (n, k) the k series.
        names: The series names (from the entity's static style), or empty.
    """

    t: np.ndarray
    tick: np.ndarray
    values: np.ndarray
    names: list[str] = dataclasses.field(default_factory=list)


@dataclasses.dataclass
class TextRow:
    """One text log row."""

    t: float
    level: str
    text: str


class Recording:
    """What a ``telemetry.rrd`` holds, as arrays per entity path (paths without the leading ``/``)."""

    def __init__(self) -> None:
        self.scalars: dict[str, Series] = {}
        self.texts: dict[str, list[TextRow]] = {}
        self.documents: dict[str, str] = {}
        self.values: dict[str, dict[str, Any]] = {}
        #: Rows logged over time per entity, whatever their kind (static rows not counted).
        self.rows: dict[str, int] = {}

    @classmethod
    def load(cls, path: str | Path) -> Recording:
        """Read every chunk of the file's first recording (a file cut short by a crash reads up to the cut).

        Raises:
            RecordingError: the file is missing or is not a rerun recording.
        """
        from rerun.chunk import RrdReader

        path = Path(path)
        if not path.is_file():
            raise RecordingError(f"{path}: no such recording")
        parts: dict[str, list[tuple[np.ndarray, np.ndarray, np.ndarray]]] = {}
        names: dict[str, list[str]] = {}
        texts: dict[str, list[TextRow]] = {}
        out = cls()
        try:
            with warnings.catch_warnings():
                # A recording still being written, or cut by a crash, has no footer; a whole-file scan is fine here.
                warnings.simplefilter("ignore")
                chunks = list(RrdReader(path).stream())
        except Exception as exc:
            raise RecordingError(f"{path}: not a readable rerun recording ({exc})") from None
        for ch in chunks:
            entity = ch.entity_path.lstrip("/")
            rb = ch.to_record_batch()
            cols = rb.schema.names
            if "SeriesLines:names" in cols:
                names[entity] = [str(n) for n in rb.column("SeriesLines:names")[0].as_py() or []]
            if "TextDocument:text" in cols:
                out.documents[entity] = rb.column("TextDocument:text")[0].as_py()[0]
            for c in cols:
                if c == paths.CLOCK_ORIGIN:
                    out.values.setdefault(entity, {})[c] = rb.column(c)[0].as_py()[0]
            n = rb.num_rows
            if not ch.is_static:
                out.rows[entity] = out.rows.get(entity, 0) + n
            t = _seconds(rb, paths.TIME, n)
            tick = rb.column(paths.TICK).to_numpy(zero_copy_only=False) if paths.TICK in cols else np.full(n, -1)
            if "Scalars:scalars" in cols:
                parts.setdefault(entity, []).append((t, np.asarray(tick, dtype=np.int64), _matrix(rb, n)))
            if "TextLog:text" in cols:
                text = rb.column("TextLog:text").to_pylist()
                level = rb.column("TextLog:level").to_pylist() if "TextLog:level" in cols else [None] * n
                rows = texts.setdefault(entity, [])
                for i in range(n):
                    rows.append(TextRow(float(t[i]), (level[i] or ["INFO"])[0], text[i][0]))
        for entity, chunks_of in parts.items():
            t = np.concatenate([p[0] for p in chunks_of])
            order = np.argsort(t, kind="stable")
            out.scalars[entity] = Series(
                t[order],
                np.concatenate([p[1] for p in chunks_of])[order],
                np.concatenate([p[2] for p in chunks_of])[order],
                names.get(entity, []),
            )
        for entity, rows in texts.items():
            out.texts[entity] = sorted(rows, key=lambda r: r.t)
        return out

    def series(self, path: str) -> Series | None:
        """The scalar entity at ``path``, or None if the recording has none."""
        return self.scalars.get(path)

    def legs(self) -> list[str]:
        """Leg names that have measured contact, front-left first."""
        found = [p.split("/")[2] for p in self.scalars if p.startswith(paths.LEGS_ROOT) and p.endswith("/measured")]
        return paths.display_order(found)


def _seconds(rb: Any, name: str, n: int) -> np.ndarray:
    if name not in rb.schema.names:
        return np.zeros(n)
    col = rb.column(name).to_numpy(zero_copy_only=False)
    return col.astype("timedelta64[ns]").astype(np.int64) / 1e9


def _matrix(rb: Any, n: int) -> np.ndarray:
    col = rb.column("Scalars:scalars")
    flat = col.flatten().to_numpy(zero_copy_only=False).astype(np.float64)
    width = len(flat) // n if n else 0
    if width * n != len(flat):  # rows of unequal width: pad with NaN
        rows = col.to_pylist()
        width = max(len(r) for r in rows)
        return np.array([list(r) + [math.nan] * (width - len(r)) for r in rows], dtype=np.float64)
    return flat.reshape(n, width)
