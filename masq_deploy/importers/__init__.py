"""Policies from other stacks -> verified, self-describing masq-deploy ONNX files.

Each importer reads one stack's files and returns a :class:`~masq_deploy.importers.common.SourcePolicy`;
:func:`~masq_deploy.importers.common.write_imported` checks it against the source and writes it. Importing this
package imports neither torch nor yaml: each format's module is imported when it is used.

==================  =============================================================================================
``isaaclab``        an Isaac Lab rsl_rl run: ``exported/policy.onnx`` and ``params/env.yaml``
``unitree_rl_lab``  a unitree_rl_lab policy: ``exported/policy.onnx`` and ``params/deploy.yaml``
``legged_gym``      legged_gym / unitree_rl_gym TorchScript (``policy_1.pt``) and the task's config
``rsl_rl``          an rsl_rl checkpoint (``model_N.pt``, MLP, LSTM or GRU) and ``params/env.yaml`` or a spec
==================  =============================================================================================
"""

from __future__ import annotations

from pathlib import Path

from masq_deploy.contract import load_policy_spec
from masq_deploy.errors import ContractError
from masq_deploy.importers.common import ImportReport, Reference, SourcePolicy, write_imported

__all__ = ["FORMATS", "ImportReport", "Reference", "SourcePolicy", "load_source", "write_imported"]

#: Format name -> what it reads, for help texts.
FORMATS = {
    "isaaclab": "Isaac Lab rsl_rl run directory (exported/policy.onnx + params/env.yaml)",
    "unitree_rl_lab": "unitree_rl_lab policy directory (exported/policy.onnx + params/deploy.yaml)",
    "legged_gym": "legged_gym / unitree_rl_gym TorchScript policy_1.pt + --config (deploy yaml or cfg dump)",
    "rsl_rl": "rsl_rl checkpoint model_N.pt + params/env.yaml beside it, or --spec",
}


def load_source(fmt: str, path: Path, *, config: Path | None = None, spec: Path | None = None,
                onnx: Path | None = None, joint_order: list[str] | None = None,
                map_term: dict[str, str] | None = None) -> SourcePolicy:
    """Read a policy in format ``fmt`` (a key of :data:`FORMATS`).

    Args:
        fmt: The source stack.
        path: The file or run directory the format reads.
        config: legged_gym: the task config (required).
        spec: rsl_rl: a masq-deploy policy spec (TOML) for the observation layout, instead of ``params/env.yaml``.
        onnx: isaaclab, unitree_rl_lab: the graph, when not at ``exported/policy.onnx``.
        joint_order: The policy's 12 joint names in order, overriding the format's default.
        map_term: isaaclab, unitree_rl_lab, rsl_rl with env.yaml: source term name -> masq-deploy term.

    Raises:
        ContractError: A flag the format does not take, or files that do not describe one policy.
    """
    path = Path(path)
    given = {"--config": config, "--spec": spec, "--onnx": onnx, "--map-term": map_term}
    takes = {"isaaclab": {"--onnx", "--map-term"}, "unitree_rl_lab": {"--onnx", "--map-term"},
             "legged_gym": {"--config"}, "rsl_rl": {"--spec", "--map-term"}}
    if fmt not in takes:
        raise ContractError(f"unknown format {fmt!r}: expected one of {', '.join(FORMATS)}")
    extra = [flag for flag, value in given.items() if value and flag not in takes[fmt]]
    if extra:
        raise ContractError(f"{path}: {', '.join(extra)} does not apply to format {fmt!r} (it takes "
                            f"{', '.join(sorted(takes[fmt])) or 'no such flag'})")
    if fmt == "isaaclab":
        from masq_deploy.importers import isaaclab

        return isaaclab.load(path, onnx=onnx, joint_order=joint_order, map_term=map_term)
    if fmt == "unitree_rl_lab":
        from masq_deploy.importers import isaaclab

        return isaaclab.load_unitree_rl_lab(path, onnx=onnx, joint_order=joint_order, map_term=map_term)
    if fmt == "legged_gym":
        from masq_deploy.importers import legged_gym

        if config is None:
            raise ContractError(f"{path}: format 'legged_gym' needs --config: the task's deploy yaml "
                                "(unitree_rl_gym) or a dump of its cfg class")
        return legged_gym.load(path, config=config, joint_order=joint_order)
    from masq_deploy.importers import rsl_rl

    return rsl_rl.load(path, contract=_rsl_rl_contract(path, spec, joint_order, map_term))


def _rsl_rl_contract(path: Path, spec: Path | None, joint_order: list[str] | None,
                     map_term: dict[str, str] | None) -> dict:
    """The observation layout of an rsl_rl checkpoint: a spec, or the Isaac Lab run's env.yaml beside it."""
    if spec is not None:
        if map_term:
            raise ContractError(f"{spec}: --map-term applies to an env.yaml, not to a policy spec")
        data = load_policy_spec(spec).to_dict()
        data.pop("network", None)
        if joint_order is not None:
            data["policy"]["joint_order"] = joint_order
        return data
    run = path.parent if path.is_file() else path
    env = run / "params" / "env.yaml"
    if not env.is_file():
        raise ContractError(f"{path}: no params/env.yaml beside the checkpoint (an Isaac Lab run directory has one); "
                            "give the observation layout with --spec POLICY_SPEC.toml")
    from masq_deploy.importers import isaaclab

    return isaaclab.contract_from_env_yaml(env, joint_order=joint_order, map_term=map_term)
