"""Buffers the rerun writer process fills tick by tick and sends as columns: scalar rows and 3D scene frames."""

from __future__ import annotations

from typing import Any

import numpy as np

from masq_deploy.telemetry import paths


def rerun_module() -> Any:
    """rerun, imported in the writer process only: the run process never loads it."""
    import rerun

    return rerun


class ScalarRows:
    """Rows of scalar entities that share a rate: preallocated, filled per tick, sent as one record batch.

    Args:
        entities: ``(path, columns)`` pairs: each entity's series are the columns ``columns`` of a row.
        width: Numbers per row.
        capacity: Rows per batch; a full buffer is sent at once.
    """

    def __init__(self, entities: list[tuple[str, slice]], width: int, capacity: int) -> None:
        import pyarrow as pa

        self.entities = entities
        self.capacity = max(1, capacity)
        self.t = np.zeros(self.capacity)
        self.tick = np.zeros(self.capacity, dtype=np.int64)
        self.data = np.zeros((self.capacity, width))
        self.n = 0

        def field(name: str, typ: Any, meta: dict[str, str]) -> Any:
            return pa.field(name, typ, metadata={k.encode(): v.encode() for k, v in meta.items()})

        fields = [
            field(paths.TIME, pa.duration("ns"), {"rerun:kind": "index", "rerun:index_name": paths.TIME}),
            field(paths.TICK, pa.int64(), {"rerun:kind": "index", "rerun:index_name": paths.TICK}),
        ]
        for path, _ in entities:
            fields.append(
                field(
                    f"/{path}:Scalars:scalars",
                    pa.list_(pa.float64()),
                    {
                        "rerun:entity_path": f"/{path}",
                        "rerun:archetype": "rerun.archetypes.Scalars",
                        "rerun:component": "Scalars:scalars",
                        "rerun:component_type": "rerun.components.Scalar",
                        "rerun:kind": "data",
                    },
                )
            )
        self._schema = pa.schema(fields)
        self._pa = pa

    def row(self, t: float, tick: int) -> np.ndarray:
        """The next row to fill, stamped ``t`` (s since the first tick) and ``tick``."""
        i = self.n
        self.t[i] = t
        self.tick[i] = tick
        self.n += 1
        return self.data[i]

    @property
    def full(self) -> bool:
        """No room for another row."""
        return self.n >= self.capacity

    def send(self, rec: Any) -> None:
        """Send the rows so far, every entity in one record batch, and start over."""
        n, self.n = self.n, 0
        if n == 0:
            return
        pa = self._pa
        # Copies throughout: arrow wraps numpy memory without copying, rerun encodes it later on its own thread,
        # and these buffers are refilled right away.
        arrays = [
            pa.array(np.round(self.t[:n] * 1e9).astype(np.int64), type=pa.duration("ns")),
            pa.array(self.tick[:n].copy()),
        ]
        for _, cols in self.entities:
            block = self.data[:n, cols].copy()
            width = block.shape[1]
            offsets = pa.array(np.arange(0, n * width + 1, width, dtype=np.int32))
            arrays.append(pa.ListArray.from_arrays(offsets, pa.array(block.ravel())))
        rerun_module().send_record_batch(pa.RecordBatch.from_arrays(arrays, schema=self._schema), recording=rec)


class SceneFrames:
    """The 3D scene (trunk pose, leg strips, feet, force arrows) at one rate."""

    def __init__(self, capacity: int) -> None:
        self.capacity = c = max(1, capacity)
        self.t = np.zeros(c)
        self.tick = np.zeros(c, dtype=np.int64)
        self.translation = np.zeros((c, 3))
        self.quat = np.zeros((c, 4))
        self.strips = np.zeros((c, 4, 4, 3), dtype=np.float32)
        self.colors = np.zeros((c, 4, 4), dtype=np.uint8)
        self.arrows = np.zeros((c, 4, 3), dtype=np.float32)
        self.n = 0

    @property
    def full(self) -> bool:
        return self.n >= self.capacity

    def send(self, rec: Any) -> None:
        n, self.n = self.n, 0
        if n == 0:
            return
        rr = rerun_module()
        # Copies: the buffers are refilled while rerun may still hold what it was given (see ScalarRows.send).
        t, tick = self.t[:n].copy(), self.tick[:n].copy()
        idx = [rr.TimeColumn(paths.TIME, duration=t), rr.TimeColumn(paths.TICK, sequence=tick)]
        per_row = [4] * n
        strips = self.strips[:n].copy()
        feet = strips[:, :, 3].reshape(n * 4, 3)
        rec.send_columns(
            paths.SCENE_TRUNK,
            indexes=idx,
            columns=rr.Transform3D.columns(translation=self.translation[:n].copy(), quaternion=self.quat[:n].copy()),
        )
        rec.send_columns(
            paths.SCENE_LEGS,
            indexes=idx,
            columns=rr.LineStrips3D.columns(strips=strips.reshape(n * 4, 4, 3)).partition(per_row),
        )
        rec.send_columns(
            paths.SCENE_FEET,
            indexes=idx,
            columns=rr.Points3D.columns(positions=feet, colors=self.colors[:n].reshape(n * 4, 4).copy()).partition(
                per_row
            ),
        )
        rec.send_columns(
            paths.SCENE_FOOT_FORCES,
            indexes=idx,
            columns=rr.Arrows3D.columns(vectors=self.arrows[:n].reshape(n * 4, 3).copy(), origins=feet).partition(
                per_row
            ),
        )
