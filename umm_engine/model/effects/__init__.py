"""Physical effects beyond eq 10 (frictions, extra stiffness, actuator lag, delay, gain, sensor bias, user
effects): their specification, the compiled catalog, and the transforms they apply to inputs and outputs."""
