"""Shaft-torque estimation: the mill EKF and the CasADi functions of its numerics."""
