"""Estimation: the common result, the factor graph's parts, the staged estimator, the one solver,
random walks, the paper's filter and the EKF, several instruments and nights, the simulator."""
