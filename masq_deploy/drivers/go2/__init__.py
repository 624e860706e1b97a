"""Unitree Go2 driver: DDS wire types, the fast LowCmd/LowState codec, the frame CRC and DDS configuration."""
