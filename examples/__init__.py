"""Experiment and trajectory files that ship with uavfusion (TOML), readable as package data."""
