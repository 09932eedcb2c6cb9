"""The physics: Table 1 parameters, the exact nonlinear model of eq 10-12, its equilibrium (eq 15-18) and
linearisation (eq 19-20), the cable stiffness, the sensors, and the physical effects that extend the model."""
