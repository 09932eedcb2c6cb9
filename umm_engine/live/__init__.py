"""What the live engine runs each tick: the job supervisor (moves, schedule, anti-windup) and the Kalman
estimator of the bridge-backed rig."""
