"""The controllers: the affine law and its designs (MPC-I, MPC-PI of eq 21-24, LQR-I, slider PI), presets,
gain schedules over the slider travel, remote tuning, and the move reference generator."""
