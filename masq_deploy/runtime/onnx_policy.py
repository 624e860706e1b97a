"""Run an exported policy with onnxruntime: no torch, no allocation per step, one thread.

An exported file holds the policy contract in its metadata, so :meth:`OnnxPolicy.load` checks the graph
against it before anything moves: input/output names and shapes, the metadata keys, and that the contract's
dimensions agree with the graph's.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from masq_deploy.contract import PolicyContract
from masq_deploy.errors import ContractError, PolicyLoadError

#: Metadata keys an exported file carries.
META_CONTRACT = "masq_deploy.contract"
META_CHECKPOINT_SHA256 = "masq_deploy.checkpoint_sha256"
META_VERSION = "masq_deploy.version"
META_SOURCE_CHECKPOINT = "masq_deploy.source_checkpoint"
REQUIRED_METADATA = (META_CONTRACT, META_CHECKPOINT_SHA256, META_VERSION, META_SOURCE_CHECKPOINT)

#: Graph input and output names: a GRU carries its state through h_in -> h_out, an LSTM through h_in, c_in ->
#: h_out, c_out.
RECURRENT_IO = (("obs", "h_in"), ("actions", "h_out"))
LSTM_IO = (("obs", "h_in", "c_in"), ("actions", "h_out", "c_out"))
FEEDFORWARD_IO = (("obs",), ("actions",))
#: What :meth:`OnnxPolicy.state` reads for a state the graph does not carry.
_NO_STATE = np.zeros((0,), np.float32)
_NO_STATE.flags.writeable = False
_FLOAT32 = np.dtype(np.float32)


def _session(path: Path) -> Any:
    import onnxruntime as ort  # a few hundred ms to load: only once a policy is opened

    so = ort.SessionOptions()
    # The control loop owns the only busy core; ORT's thread pools would spin or migrate across cores and add
    # jitter for a graph this small, where a single thread is also the fastest.
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.log_severity_level = 3
    try:
        return ort.InferenceSession(str(path), sess_options=so, providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises its own pybind exception types (InvalidProtobuf, Fail, ...)
        text = " ".join(str(exc).split())
        raise PolicyLoadError(f"{path}: not an ONNX model ({type(exc).__name__}: {text[:200]})") from None


def _shape(arg: Any) -> tuple[int | str | None, ...]:
    return tuple(arg.shape)


def _fmt(shape: tuple[Any, ...]) -> str:
    return "[" + ", ".join(str(d) for d in shape) + "]"


class OnnxPolicy:
    """An exported policy, ready to step.

    Not thread-safe: one control loop owns it. :meth:`step` writes into buffers allocated at load time.

    Attributes:
        path: The ONNX file.
        contract: The policy contract stored in the file.
        recurrent: True when the policy carries a recurrent state (a GRU's h, or an LSTM's h and c).
        num_agents: Rows of obs/actions: 4 (one agent per leg) or 1 (whole body).
        obs_dim: Observation size per agent.
        act_dim: Action size per agent.
        metadata: The file's metadata_props (contract JSON, checkpoint sha256, version, source checkpoint).
        inputs: Graph inputs, name -> (shape, element type), e.g. ``{"obs": ((4, 35), "tensor(float)")}``.
        outputs: Graph outputs, in the same form.
    """

    def __init__(self, path: Path, session: Any, contract: PolicyContract, metadata: dict[str, str]) -> None:
        import onnxruntime as ort  # loaded already by _session

        self.path = path
        self.contract = contract
        self.metadata = metadata
        net = contract.network
        assert net is not None
        self.recurrent = net.recurrent_n > 0
        self.num_agents = contract.num_agents
        self.obs_dim = net.obs_dim
        self.act_dim = net.act_dim
        self.inputs = {a.name: (_shape(a), a.type) for a in session.get_inputs()}
        self.outputs = {a.name: (_shape(a), a.type) for a in session.get_outputs()}
        self._session = session
        self._obs = np.zeros((self.num_agents, self.obs_dim), np.float32)
        self._actions = np.zeros((self.num_agents, self.act_dim), np.float32)
        #: The recurrent state's (input, output) names: none, h, or h and c.
        self.state_names = net.state_names()
        # Two buffers per state: each step reads one and writes the other, so the state never moves or gets copied.
        state_shape = (net.recurrent_n, self.num_agents, net.rnn_hidden)
        self._states = [(np.zeros(state_shape, np.float32), np.zeros(state_shape, np.float32))
                        for _ in self.state_names]
        self._k = 0
        # OrtValues over the numpy buffers share their memory; keep them referenced for the bindings' lifetime.
        ov_obs, ov_act = (ort.OrtValue.ortvalue_from_numpy(a) for a in (self._obs, self._actions))
        ov_states = [tuple(ort.OrtValue.ortvalue_from_numpy(a) for a in pair) for pair in self._states]
        self._values = [ov_obs, ov_act, *ov_states]
        self._bindings = []
        for k in (0, 1) if self.recurrent else (0,):
            binding = session.io_binding()
            binding.bind_ortvalue_input("obs", ov_obs)
            binding.bind_ortvalue_output("actions", ov_act)
            for (name_in, name_out), pair in zip(self.state_names, ov_states, strict=True):
                binding.bind_ortvalue_input(name_in, pair[k])
                binding.bind_ortvalue_output(name_out, pair[1 - k])
            self._bindings.append(binding)
        self._expected_obs = (self.num_agents, self.obs_dim)
        self._run = session.run_with_iobinding

    # ---- loading --------------------------------------------------------------------------------------------------
    @classmethod
    def load(cls, path: str | Path) -> OnnxPolicy:
        """Open an exported policy and check it against its contract.

        Args:
            path: An ``.onnx`` file written by ``masq-deploy export``.

        Returns:
            The policy, with its GRU state zeroed.

        Raises:
            PolicyLoadError: Missing file, not an ONNX model, wrong input/output names or shapes, missing
                metadata keys, or a contract that disagrees with the graph.
            ContractError: The contract JSON is invalid or incomplete.
        """
        path = Path(path)
        if not path.is_file():
            raise PolicyLoadError(f"{path}: file not found" if not path.exists() else f"{path}: not a file")
        session = _session(path)
        inputs = {a.name: a for a in session.get_inputs()}
        outputs = {a.name: a for a in session.get_outputs()}
        io = (tuple(inputs), tuple(outputs))
        if io not in (RECURRENT_IO, LSTM_IO, FEEDFORWARD_IO):
            raise PolicyLoadError(
                f"{path}: graph has inputs {list(io[0])} and outputs {list(io[1])}; expected inputs "
                f"{list(RECURRENT_IO[0])} -> outputs {list(RECURRENT_IO[1])} (GRU), {list(LSTM_IO[0])} -> "
                f"{list(LSTM_IO[1])} (LSTM) or {list(FEEDFORWARD_IO[0])} -> {list(FEEDFORWARD_IO[1])} (feed-forward)")
        metadata = dict(session.get_modelmeta().custom_metadata_map)
        missing = [k for k in REQUIRED_METADATA if k not in metadata]
        if missing:
            raise PolicyLoadError(f"{path}: metadata keys missing: {', '.join(missing)} (is this a file written by "
                                  "'masq-deploy export'?)")
        contract = PolicyContract.from_json(metadata[META_CONTRACT], str(path))
        _check_graph(path, contract, inputs, outputs)
        return cls(path, session, contract, metadata)

    # ---- stepping -------------------------------------------------------------------------------------------------
    def reset(self) -> None:
        """Zero the recurrent state, as at an episode start (MAPPO's mask = 0). A no-op for feed-forward policies."""
        for pair in self._states:
            pair[0].fill(0.0)
            pair[1].fill(0.0)
        self._k = 0

    def step(self, obs: np.ndarray) -> np.ndarray:
        """Run one policy step and advance the GRU state.

        Args:
            obs: Observations, float32 [num_agents, obs_dim], already scaled and clipped per the contract.

        Returns:
            Actions, float32 [num_agents, act_dim]. This is an internal buffer that the next call overwrites:
            copy it to keep it.

        Raises:
            ValueError: ``obs`` is not a float32 array of shape [num_agents, obs_dim].
        """
        # Identity checks for the common case (a plain float32 array of the right shape); anything else takes the
        # full check, which lets an ndarray subclass or an equal dtype through.
        if obs.__class__ is not np.ndarray or obs.dtype is not _FLOAT32 or obs.shape != self._expected_obs:
            self._check(obs)
        np.copyto(self._obs, obs)
        self._run(self._bindings[self._k])
        if self.recurrent:
            self._k ^= 1
        return self._actions

    def _check(self, obs: object) -> None:
        if not isinstance(obs, np.ndarray) or obs.dtype != np.float32 or obs.shape != self._expected_obs:
            got = f"{obs.dtype} {list(obs.shape)}" if isinstance(obs, np.ndarray) else type(obs).__name__
            raise ValueError(f"obs: expected a float32 array of shape {list(self._expected_obs)}, got {got}")

    @property
    def hidden(self) -> np.ndarray:
        """The state h the next step reads, [recurrent_n, num_agents, rnn_hidden]; a read-only view (empty for a
        feed-forward policy)."""
        return self.state("h_in")

    def state(self, name: str) -> np.ndarray:
        """The state the next step reads as input ``name`` (``h_in`` or ``c_in``); a read-only view."""
        names = [n for n, _ in self.state_names]
        if name not in names:
            return _NO_STATE
        view = self._states[names.index(name)][self._k].view()
        view.flags.writeable = False
        return view

    def __repr__(self) -> str:
        kind = "recurrent" if self.recurrent else "feed-forward"
        return (f"OnnxPolicy({str(self.path)!r}, {kind}, obs [{self.num_agents}, {self.obs_dim}] -> "
                f"actions [{self.num_agents}, {self.act_dim}])")


def _check_graph(path: Path, contract: PolicyContract, inputs: dict[str, Any], outputs: dict[str, Any]) -> None:
    """Check the graph's shapes and dtypes against the contract; every disagreement is listed."""
    net = contract.network
    if net is None:
        raise ContractError(f"{path}: the policy contract has no network section (export fills it in)")
    recurrent = "h_in" in inputs
    if recurrent != (net.recurrent_n > 0):
        raise PolicyLoadError(f"{path}: graph is {'recurrent' if recurrent else 'feed-forward'} but the contract "
                              f"says recurrent_n = {net.recurrent_n}")
    lstm = "c_in" in inputs
    if recurrent and lstm != (net.rnn_type == "lstm"):
        raise PolicyLoadError(f"{path}: graph carries {'h and c (an LSTM)' if lstm else 'h only (a GRU)'} but the "
                              f"contract says rnn_type = {net.rnn_type!r}")
    n = contract.num_agents
    expected = {"obs": (n, net.obs_dim), "actions": (n, net.act_dim)}
    for name_in, name_out in net.state_names():
        expected[name_in] = expected[name_out] = (net.recurrent_n, n, net.rnn_hidden)
    problems = []
    for name, arg in {**inputs, **outputs}.items():
        shape = _shape(arg)
        want = expected[name]
        # A symbolic dimension (str/None) accepts the contract's size; the buffers are sized from the contract.
        if len(shape) != len(want) or any(isinstance(d, int) and d != w for d, w in zip(shape, want, strict=True)):
            problems.append(f"{name} {_fmt(shape)} expected {_fmt(want)}")
        if arg.type != "tensor(float)":
            problems.append(f"{name} is {arg.type}, expected tensor(float)")
    if problems:
        raise PolicyLoadError(f"{path}: graph disagrees with its contract ({contract.policy.kind}, "
                              f"{net.architecture}): " + "; ".join(problems))


def graph_parameter_count(path: str | Path) -> int:
    """Number of values in the graph's floating-point initializers (the deployed weights).

    Args:
        path: An ONNX file.

    Returns:
        The parameter count; the training-only log-std is not in the graph and not counted.
    """
    import onnx  # the robot's runtime needs only onnxruntime; this count is for inspect and export

    model = onnx.load(str(path), load_external_data=False)
    floating = {onnx.TensorProto.FLOAT, onnx.TensorProto.DOUBLE, onnx.TensorProto.FLOAT16}
    return sum(int(np.prod(t.dims)) for t in model.graph.initializer if t.data_type in floating)
