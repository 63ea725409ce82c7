"""Estimators (KF, EKF, UKF, PF) and their process/measurement models, registered by name."""
