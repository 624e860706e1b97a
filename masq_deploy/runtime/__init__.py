"""What runs on the robot computer: onnxruntime and numpy only, never torch."""

from masq_deploy.runtime.onnx_policy import REQUIRED_METADATA, OnnxPolicy

__all__ = ["REQUIRED_METADATA", "OnnxPolicy"]
