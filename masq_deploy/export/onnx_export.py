"""Checkpoint + policy spec -> one self-contained ONNX file, written only if onnxruntime reproduces torch.

The graph is traced with torch's TorchScript-based exporter (``dynamo=False``): it emits ONNX's own GRU and
LayerNormalization operators and keeps every weight inside the protobuf, so the file needs no ``.onnx.data``
companion. Parity is part of export: torch eager (in MAPPO's own convention, agent-major state and reset masks)
and onnxruntime (through :class:`~masq_deploy.runtime.onnx_policy.OnnxPolicy`, exactly as the robot loads it)
step side by side; the file only moves into place when every value agrees as ``|a - b| <= atol + rtol * |b|``
(b the torch value): the absolute term covers values near zero, the relative one float32 rounding in large outputs.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import os
import uuid
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

import masq_deploy
from masq_deploy.contract import PolicyContract, load_policy_spec
from masq_deploy.errors import ContractError, ExportError, require_package
from masq_deploy.export.checkpoint import ActorSpec, Checkpoint, load_checkpoint, sha256_file
from masq_deploy.export.parity import ATOL, RTOL, Agreement
from masq_deploy.runtime.onnx_policy import (
    META_CHECKPOINT_SHA256,
    META_CONTRACT,
    META_SOURCE_CHECKPOINT,
    META_VERSION,
    OnnxPolicy,
    graph_parameter_count,
)

if TYPE_CHECKING:
    from torch import nn

#: The parity rollout's observation segments, in order; the GRU state is reset where "constant" begins.
PARITY_SEGMENTS = ("random", "sinusoid", "constant", "large")

#: The activations export's actors are built with.
EXPORT_ACTIVATIONS = ("relu", "tanh", "elu")

#: ONNX opset: 17 is the first with a LayerNormalization operator, which onnxruntime runs as one fused kernel.
OPSET = 17

@dataclasses.dataclass(frozen=True, kw_only=True)
class ParityResult:
    """torch eager vs onnxruntime over one recurrent rollout."""

    #: Largest |torch - onnxruntime| over every action and GRU-state value of every step.
    max_abs_err: float
    #: Largest |torch - onnxruntime| relative to the largest |torch| of the same step's tensor.
    max_rel_err: float
    #: Largest |torch - onnxruntime| / (atol + rtol |torch|): at most 1 when the rollout agrees.
    worst: float
    #: The same, over actions only.
    action_err: float
    #: The same, over the GRU state only (0 for a feed-forward policy).
    hidden_err: float
    #: Steps rolled out.
    steps: int
    #: The step before which both sides zeroed the GRU state.
    reset_step: int
    #: Whether every output on both sides was finite.
    finite: bool
    #: Largest error within each segment of :data:`PARITY_SEGMENTS`.
    segments: dict[str, float]


@dataclasses.dataclass(frozen=True, kw_only=True)
class ExportReport:
    """What export did, whether or not it wrote the file."""

    #: Where the policy was (or would have been) written.
    path: Path
    #: True once the file is in place.
    written: bool
    #: Parity figures: the largest |torch - onnxruntime| over actions and GRU state, and the largest relative one.
    max_abs_err: float
    max_rel_err: float
    #: The tolerances they were held to: |a - b| <= atol + rtol * |b|.
    atol: float
    rtol: float
    #: Steps of the parity rollout.
    steps: int
    #: Details of the parity rollout.
    parity: ParityResult
    #: The checkpoint file read, and the SHA-256 of its bytes (also stored in the ONNX metadata).
    checkpoint: Path
    checkpoint_sha256: str
    #: SHA-256 of the ONNX file's bytes.
    onnx_sha256: str
    #: Size of the ONNX file (bytes).
    file_bytes: int
    #: Values in the graph's weights.
    num_params: int
    #: The network the checkpoint holds.
    actor: ActorSpec
    #: The full contract stored in the file, network section included.
    contract: PolicyContract


def check_compatible(contract: PolicyContract, ckpt: Checkpoint, spec_path: Path) -> None:
    """Refuse a spec that cannot describe this checkpoint.

    Args:
        contract: The policy spec, not yet holding a network section.
        ckpt: The validated checkpoint.
        spec_path: The spec file, named in messages.

    Raises:
        ContractError: Policy kind vs layout, observation size or action size disagree.
    """
    a = ckpt.spec
    if contract.policy.activation not in EXPORT_ACTIVATIONS:
        raise ContractError(f"{spec_path}: policy.activation = {contract.policy.activation!r}: export builds "
                            f"{', '.join(EXPORT_ACTIVATIONS)}; a policy with another activation comes in through "
                            "'masq-deploy import'")
    recurrent_layouts = ("mappo_rnn", "harl_rnn")
    if contract.multi_agent and a.layout not in recurrent_layouts:
        raise ContractError(f"{spec_path}: policy.kind = 'multi_agent' but {ckpt.path} holds a {a.layout} actor "
                            f"({a.describe()}); set policy.kind = 'single_agent' for a whole-body policy")
    if not contract.multi_agent and a.layout in recurrent_layouts:
        raise ContractError(f"{spec_path}: policy.kind = 'single_agent' but {ckpt.path} holds a {a.layout} actor "
                            f"shared by the legs; set policy.kind = 'multi_agent'")
    if contract.obs_dim != a.obs_dim:
        terms = " + ".join(f"{t.term} {t.size}" for t in contract.observation)
        raise ContractError(f"{spec_path}: observation layout sums to {contract.obs_dim} ({terms}) but "
                            f"{ckpt.path} expects {a.obs_dim} ({a.obs_dim_key})")
    if contract.act_dim != a.act_dim:
        raise ContractError(f"{spec_path}: a {contract.policy.kind} policy outputs {contract.act_dim} actions per "
                            f"agent but {ckpt.path} outputs {a.act_dim} ({a.act_dim_key})")


def with_network(contract: PolicyContract, actor: ActorSpec, source: str) -> PolicyContract:
    """The contract with its network section filled in, rebuilt from plain values so every check reruns."""
    data = contract.to_dict()
    data["network"] = dataclasses.asdict(actor.network_section())
    return PolicyContract.from_dict(data, source)


def segment_starts(steps: int) -> list[int]:
    """Segment boundaries: the first step of each segment, then ``steps``."""
    return [round(steps * q) for q in (0.0, 0.25, 0.5, 0.75, 1.0)]


def parity_observations(steps: int, num_agents: int, obs_dim: int, *, seed: int, magnitude: float) -> np.ndarray:
    """Observations for the parity rollout: four segments of equal length.

    Random normal values; sinusoids over time (a different frequency and phase per value); one random vector
    held constant; then uniform values up to ``magnitude``, the largest the runtime can feed after clipping.

    Args:
        steps: Rollout length.
        num_agents: Rows per step.
        obs_dim: Observation size per agent.
        seed: Seed of the random generator.
        magnitude: Bound of the large-magnitude segment.

    Returns:
        float32 [steps, num_agents, obs_dim].
    """
    rng = np.random.default_rng(seed)
    shape = (num_agents, obs_dim)
    cut = segment_starts(steps)
    out = np.empty((steps, *shape), np.float32)
    out[cut[0]:cut[1]] = rng.standard_normal((cut[1] - cut[0], *shape))
    t = np.arange(cut[2] - cut[1])[:, None, None] * 0.02
    freq, phase, amp = rng.uniform(0.2, 5.0, shape), rng.uniform(0, 2 * np.pi, shape), rng.uniform(0.1, 3.0, shape)
    out[cut[1]:cut[2]] = amp * np.sin(2 * np.pi * freq * t + phase)
    out[cut[2]:cut[3]] = rng.standard_normal(shape)
    out[cut[3]:cut[4]] = rng.uniform(-magnitude, magnitude, (cut[4] - cut[3], *shape))
    return out


def run_parity(actor: nn.Module, policy: OnnxPolicy, obs: np.ndarray, reset_step: int, *, atol: float = ATOL,
               rtol: float = RTOL) -> ParityResult:
    """Step torch eager and onnxruntime side by side and measure how far apart they get.

    torch runs MAPPO's convention (state [N, recurrent_n, H], a mask of zeros at ``reset_step``); onnxruntime
    runs the exported one (state [recurrent_n, N, H], :meth:`OnnxPolicy.reset` at ``reset_step``).

    Args:
        actor: The torch actor (eval mode).
        policy: The exported file, loaded.
        obs: float32 [steps, N, obs_dim].
        reset_step: Step index before which both sides reset.
        atol: Absolute tolerance of the agreement figure.
        rtol: Relative tolerance of the agreement figure.

    Returns:
        The errors over the rollout.
    """
    torch = require_package("torch", "export")
    steps, n = obs.shape[0], obs.shape[1]
    act_err, hid_err = np.zeros(steps), np.zeros(steps)
    agree = Agreement(atol=atol, rtol=rtol)
    policy.reset()
    with torch.inference_mode():
        state = None
        if policy.recurrent:
            net = policy.contract.network
            state = torch.zeros(n, net.recurrent_n, net.rnn_hidden)
        ones, zeros = torch.ones(n, 1), torch.zeros(n, 1)
        for k in range(steps):
            if k == reset_step:
                policy.reset()
            x = torch.from_numpy(obs[k])
            if state is not None:
                ref, state = actor(x, state, zeros if k == reset_step else ones)
            else:
                ref = actor(x)
            got = policy.step(obs[k])
            act_err[k] = agree.add(ref.numpy(), got)
            if state is not None:
                hid_err[k] = agree.add(state.transpose(0, 1).numpy(), policy.hidden)
    worst = np.maximum(act_err, hid_err)
    cut = segment_starts(steps)
    segments = {name: float(worst[cut[i]:cut[i + 1]].max(initial=0.0)) for i, name in enumerate(PARITY_SEGMENTS)}
    finite = agree.finite
    return ParityResult(max_abs_err=agree.max_abs if finite else float("nan"), max_rel_err=agree.max_rel,
                        worst=agree.worst if finite else float("inf"), action_err=float(np.nanmax(act_err)),
                        hidden_err=float(np.nanmax(hid_err)), steps=steps, reset_step=reset_step, finite=finite,
                        segments=segments)


def trace_onnx(actor: nn.Module, spec: ActorSpec, num_agents: int) -> bytes:
    """Trace the actor into a serialized ONNX model (no metadata yet), all weights inside.

    Args:
        actor: A torch actor from :meth:`Checkpoint.build_actor`.
        spec: Its dimensions.
        num_agents: Batch rows (4 or 1); the graph's shapes are static.

    Returns:
        The model's bytes.
    """
    torch = require_package("torch", "export")
    from masq_deploy.export.actor import StepGraph  # imports torch

    args: tuple[Any, ...] = (torch.zeros(num_agents, spec.obs_dim),)
    names_in, names_out = ["obs"], ["actions"]
    if spec.recurrent:
        args += (torch.zeros(spec.recurrent_n, num_agents, spec.rnn_hidden),)
        names_in.append("h_in")
        names_out.append("h_out")
    buf = io.BytesIO()
    with warnings.catch_warnings():
        # The TorchScript exporter announces its deprecation, and warns that GRU batch sizes other than 1 need
        # h0 as an input, which h_in is.
        warnings.simplefilter("ignore")
        torch.onnx.export(StepGraph(actor).eval(), args, buf, input_names=names_in, output_names=names_out,
                          opset_version=OPSET, do_constant_folding=True, dynamo=False)
    return buf.getvalue()


def seal_model(raw: bytes, meta: dict[str, str], doc: str, source: Path, what: str) -> bytes:
    """A serialized graph with masq-deploy's metadata, checked by the ONNX checker, every weight inside.

    Args:
        raw: The model's bytes.
        meta: The metadata_props to set (replacing any the graph had).
        doc: The model's doc string.
        source: The file it came from, named in errors.
        what: What the graph is, for errors ("traced", "imported").

    Raises:
        ExportError: A tensor stored outside the file, or a graph the checker refuses.
    """
    import onnx  # a few hundred ms to load: only when a file is written
    from onnx.external_data_helper import uses_external_data

    model = onnx.load_from_string(raw)
    external = [t.name for t in model.graph.initializer if uses_external_data(t)]
    if external:
        raise ExportError(f"{source}: the {what} graph stores {len(external)} tensors outside the file "
                          f"({', '.join(external[:3])}); refusing to write a multi-file policy")
    del model.metadata_props[:]
    for key, value in meta.items():
        model.metadata_props.add(key=key, value=value)
    model.producer_name = "masq-deploy"
    model.producer_version = masq_deploy.__version__
    model.doc_string = doc
    try:
        onnx.checker.check_model(model, full_check=True)
    except onnx.checker.ValidationError as exc:
        first = " ".join(str(exc).split())[:200]
        raise ExportError(f"{source}: the {what} graph fails the ONNX checker ({first})") from None
    return model.SerializeToString()


def _finish_model(raw: bytes, contract: PolicyContract, ckpt: Checkpoint) -> bytes:
    """The traced graph with the contract and the checkpoint's provenance in its metadata."""
    meta = {
        META_CONTRACT: contract.to_json(),
        META_CHECKPOINT_SHA256: ckpt.sha256,
        META_VERSION: masq_deploy.__version__,
        META_SOURCE_CHECKPOINT: ckpt.path.name,
    }
    doc = f"{contract.policy.name}: {contract.policy.kind} policy from {ckpt.path.name}"
    return seal_model(raw, meta, doc, ckpt.path, "traced")


@contextlib.contextmanager
def staged_file(out: Path, data: bytes) -> Iterator[Path]:
    """``data`` in a temporary file beside ``out`` (same file system, so the final move is atomic).

    The file is deleted on exit unless the caller moved it into place. It is created with ``open(..., "xb")``
    rather than :func:`tempfile.mkstemp`, whose 0600 mode would carry over to the policy file.
    """
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp"
    try:
        with open(tmp, "xb") as f:
            f.write(data)
        yield tmp
    finally:
        tmp.unlink(missing_ok=True)


def export_policy(checkpoint: str | Path, spec: str | Path, out: str | Path, *, steps: int = 200,
                  atol: float = ATOL, rtol: float = RTOL, seed: int = 0) -> ExportReport:
    """Export a training checkpoint to a self-describing ONNX policy, verified against torch.

    Args:
        checkpoint: The actor checkpoint (see :func:`~masq_deploy.export.checkpoint.load_checkpoint`).
        spec: The policy spec (TOML) of the training run.
        out: Where to write the ``.onnx`` file; an existing file is replaced only on success.
        steps: Length of the parity rollout (>= 8: four observation segments and a reset midway).
        atol: Absolute tolerance: every action and GRU-state value must agree as |a - b| <= atol + rtol * |b|.
        rtol: Relative tolerance of the same bound.
        seed: Seed of the parity observations.

    Returns:
        The report; ``written`` is True.

    Raises:
        ConfigError: The spec file is malformed.
        CheckpointError: The checkpoint cannot be read or matches no layout.
        ContractError: The spec cannot describe the checkpoint (kind, observation or action size).
        ExportError: A value is outside the parity bound or not finite; nothing is written, the report is in
            the exception's ``report`` attribute.
        MissingDependencyError: torch is not installed.
    """
    require_package("torch", "export")
    if steps < 8:
        raise ExportError(f"parity needs at least 8 steps (four segments and a reset), got {steps}")
    for name, value in (("atol", atol), ("rtol", rtol)):
        if not value >= 0.0:
            raise ExportError(f"{name} must be a number >= 0, got {value}")
    checkpoint, spec, out = Path(checkpoint), Path(spec), Path(out)
    contract = load_policy_spec(spec)
    ckpt = load_checkpoint(checkpoint)
    check_compatible(contract, ckpt, spec)
    contract = with_network(contract, ckpt.spec, str(spec))
    actor = ckpt.build_actor(contract.policy.activation)
    data = _finish_model(trace_onnx(actor, ckpt.spec, contract.num_agents), contract, ckpt)

    magnitude = contract.obs_clip if contract.obs_clip > 0 else 100.0
    obs = parity_observations(steps, contract.num_agents, ckpt.spec.obs_dim, seed=seed, magnitude=magnitude)
    with staged_file(out, data) as tmp:
        parity = run_parity(actor, OnnxPolicy.load(tmp), obs, reset_step=segment_starts(steps)[2], atol=atol, rtol=rtol)
        ok = parity.finite and parity.worst <= 1.0
        if ok:
            num_params = graph_parameter_count(tmp)
            os.replace(tmp, out)
    report = ExportReport(path=out, written=ok, max_abs_err=parity.max_abs_err, max_rel_err=parity.max_rel_err,
                          atol=atol, rtol=rtol, steps=steps, parity=parity,
                          checkpoint=ckpt.path, checkpoint_sha256=ckpt.sha256,
                          onnx_sha256=sha256_file(out) if ok else "", file_bytes=len(data),
                          num_params=num_params if ok else 0, actor=ckpt.spec, contract=contract)
    if not ok:
        why = ("outputs are not finite (NaN or inf)" if not parity.finite else
               f"max abs error {parity.max_abs_err:.3g}, max rel error {parity.max_rel_err:.3g} exceed atol {atol:g} "
               f"+ rtol {rtol:g} * |value| ({parity.worst:.3g} times the bound)")
        err = ExportError(f"{ckpt.path}: torch and onnxruntime disagree over {steps} steps: {why} (actions "
                          f"{parity.action_err:.3g}, GRU state {parity.hidden_err:.3g}); {out} was not written")
        err.report = report  # type: ignore[attr-defined]
        raise err
    return report
