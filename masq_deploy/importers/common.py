"""What every importer hands over, and the one path that turns it into a verified masq-deploy policy file.

An importer reads a policy as another stack saved it and returns a :class:`SourcePolicy`: the contract (what the
stack's config says about observations, joints, gains and timing), an ONNX graph with masq-deploy's input and output
names, and a :class:`Reference` that steps the source file itself as its own stack would. :func:`write_imported`
attaches the metadata, rolls the reference and the written file (run by onnxruntime, as the robot runs it) side by
side, and moves the file into place only when every action agrees within the parity bound.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Protocol

import numpy as np

import masq_deploy
from masq_deploy.contract import PolicyContract
from masq_deploy.errors import ExportError
from masq_deploy.export.checkpoint import sha256_file
from masq_deploy.export.onnx_export import parity_observations, seal_model, segment_starts, staged_file
from masq_deploy.export.parity import ATOL, RTOL, Agreement
from masq_deploy.runtime.onnx_policy import (
    META_CHECKPOINT_SHA256,
    META_CONTRACT,
    META_SOURCE_CHECKPOINT,
    META_VERSION,
    OnnxPolicy,
)

#: Actions of a Go2 whole-body policy.
ACT_DIM = 12
#: Extra metadata key of an imported file: the stack it came from.
META_SOURCE_FORMAT = "masq_deploy.source_format"


class Reference(Protocol):
    """The source policy, stepped as its own stack steps it."""

    def reset(self) -> None:
        """Zero the recurrent state (an episode start)."""

    def step(self, obs: np.ndarray) -> np.ndarray:
        """One step: float32 [1, obs_dim] -> a copy of the float32 [1, 12] actions."""


@dataclasses.dataclass
class SourcePolicy:
    """A policy read from another stack, ready to be written as a masq-deploy file."""

    #: The source stack: ``isaaclab``, ``unitree_rl_lab``, ``legged_gym`` or ``rsl_rl``.
    format: str
    #: The complete contract, network section included.
    contract: PolicyContract
    #: The ONNX model (bytes): obs [, h_in [, c_in]] -> actions [, h_out [, c_out]], all weights inside.
    graph: bytes
    #: The source, stepped as its stack does, for the parity check.
    reference: Reference
    #: The file whose SHA-256 the metadata records (the source .onnx or .pt).
    source: Path
    #: What the importer assumed or mapped, one line each.
    notes: list[str] = dataclasses.field(default_factory=list)


@dataclasses.dataclass(frozen=True, kw_only=True)
class ImportReport:
    """What an import did."""

    path: Path
    format: str
    source: Path
    source_sha256: str
    contract: PolicyContract
    notes: list[str]
    #: The parity rollout: reference vs the written file.
    parity: Agreement
    steps: int
    reset_step: int
    file_bytes: int
    onnx_sha256: str


def finish_graph(src: SourcePolicy, sha256: str) -> bytes:
    """The graph with masq-deploy's metadata (the contract, the source's SHA-256 and format), checked."""
    meta = {
        META_CONTRACT: src.contract.to_json(),
        META_CHECKPOINT_SHA256: sha256,
        META_VERSION: masq_deploy.__version__,
        META_SOURCE_CHECKPOINT: src.source.name,
        META_SOURCE_FORMAT: src.format,
    }
    doc = f"{src.contract.policy.name}: imported from {src.format} ({src.source.name})"
    return seal_model(src.graph, meta, doc, src.source, "imported")


def parity_rollout(reference: Reference, policy: OnnxPolicy, obs: np.ndarray, reset_step: int, *,
                   atol: float = ATOL, rtol: float = RTOL) -> Agreement:
    """Step the source and the written file side by side on the same observations; both reset at ``reset_step``.

    The recurrent state is compared through the actions it produces over the rollout.
    """
    agree = Agreement(atol=atol, rtol=rtol)
    reference.reset()
    policy.reset()
    for k in range(obs.shape[0]):
        if k == reset_step:
            reference.reset()
            policy.reset()
        ref = reference.step(obs[k])
        agree.add(ref, policy.step(obs[k]))
    return agree


def write_imported(src: SourcePolicy, out: str | Path, *, steps: int = 200, atol: float = ATOL, rtol: float = RTOL,
                   seed: int = 0) -> ImportReport:
    """Write ``src`` to ``out`` once its parity rollout agrees; an existing file is replaced only on success.

    Raises:
        ExportError: Disagreement over the rollout (nothing is written; the report is the ``report`` attribute), a
            graph the ONNX checker refuses, or a bad argument.
        PolicyLoadError: The graph's inputs and outputs do not match the contract.
    """
    if steps < 8:
        raise ExportError(f"parity needs at least 8 steps (four segments and a reset), got {steps}")
    for name, value in (("atol", atol), ("rtol", rtol)):
        if not value >= 0.0:
            raise ExportError(f"{name} must be a number >= 0, got {value}")
    out = Path(out)
    sha = sha256_file(src.source)
    data = finish_graph(src, sha)
    c = src.contract
    magnitude = c.obs_clip if c.obs_clip > 0 else 10.0
    obs = parity_observations(steps, 1, c.obs_dim, seed=seed, magnitude=magnitude)
    reset_step = segment_starts(steps)[2]
    with staged_file(out, data) as tmp:
        agree = parity_rollout(src.reference, OnnxPolicy.load(tmp), obs, reset_step, atol=atol, rtol=rtol)
        if agree.ok:
            os.replace(tmp, out)
    report = ImportReport(path=out, format=src.format, source=src.source, source_sha256=sha, contract=c,
                          notes=list(src.notes), parity=agree, steps=steps, reset_step=reset_step,
                          file_bytes=len(data), onnx_sha256=sha256_file(out) if agree.ok else "")
    if not agree.ok:
        err = ExportError(f"{src.source}: the {src.format} source and the imported graph disagree over {steps} "
                          f"steps: {agree.why()}; {out} was not written")
        err.report = report  # type: ignore[attr-defined]
        raise err
    return report
