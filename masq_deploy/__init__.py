"""masq-deploy: take a MASQ quadruped policy from a training checkpoint to a Unitree Go2, safely."""

__version__ = "0.1.0"
