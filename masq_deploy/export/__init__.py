"""Training checkpoint -> verified, self-describing ONNX policy.

Importing this package does not import torch: :mod:`masq_deploy.export.actor` (the torch modules) is imported
only when a checkpoint is read or traced, behind an install hint when torch is missing.
"""

from masq_deploy.export.checkpoint import LAYOUTS, ActorSpec, Checkpoint, load_checkpoint
from masq_deploy.export.onnx_export import ExportReport, ParityResult, export_policy

__all__ = ["LAYOUTS", "ActorSpec", "Checkpoint", "ExportReport", "ParityResult", "export_policy", "load_checkpoint"]
