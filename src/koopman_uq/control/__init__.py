"""Closed-loop control with Koopman models: MPC, tube-tightened constraints, a closed-loop simulator.

- `mpc`: Koopman MPC (condensed QP over the inputs, DAQP, soft/hard constraints, recorded fallbacks).
- `tightening`: constraint margins from any tube method of a certificate; closed-loop calibration.
- `simulate`: the true system in the loop (process and measurement noise, seeded episodes).
- `summary`: the metrics of a set of episodes (violations, tracking RMSE, solve times).
"""
