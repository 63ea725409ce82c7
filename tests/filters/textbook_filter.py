"""A filter written in a test with only ``predict`` and ``update``, registered (on import) so the
shared batteries (tests/filters/test_contract.py, test_recovery.py) run it like the shipped
ones: what a researcher adding a filter writes, and the proof that the shared loop
(:mod:`uavfusion.filters.loop`) gives it gating, lock-out recovery and the output."""

from dataclasses import dataclass

import numpy as np

from uavfusion.filters.base import register
from uavfusion.filters.kf import KfConfig
from uavfusion.filters.loop import KinematicFilter


@dataclass(frozen=True, kw_only=True)
class TextbookConfig(KfConfig):
    type: str = "textbook"


@register("textbook", TextbookConfig)
class TextbookKF(KinematicFilter):
    """The Kalman filter as the textbook writes it (covariance form, Joseph update)."""

    def predict(self, F, Q):
        self.x = F @ self.x
        self.P = F @ self.P @ F.T + Q

    def update(self, z, H, R):
        S = H @ self.P @ H.T + R
        K = np.linalg.solve(S, H @ self.P).T
        self.x = self.x + K @ (z - H @ self.x)
        A = np.eye(len(self.x)) - K @ H
        self.P = A @ self.P @ A.T + K @ R @ K.T
