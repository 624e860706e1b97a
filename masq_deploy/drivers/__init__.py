"""Robot drivers: the Go2 over DDS, and the MuJoCo fake robot that speaks the same topics."""
