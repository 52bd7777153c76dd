"""The network as the tracker's ``predict`` callable (numpy in, numpy out)."""

from __future__ import annotations

import numpy as np
import torch

from .network import VIPoseNet

__all__ = ["NetworkPredictor"]


class NetworkPredictor:
    """``predict(img_t, img_r, imu) -> (B, 6)`` with a :class:`VIPoseNet`.

    ``use_imu=False`` always uses the visual head (the visual-only baseline),
    whatever IMU window it is given. Batches go through the network at once.
    """

    def __init__(self, model: VIPoseNet, use_imu: bool = True,
                 device: str | torch.device = "cpu") -> None:
        self.model = model.to(device).eval()
        self.use_imu = use_imu
        self.device = torch.device(device)

    @property
    def input_hw(self) -> tuple[int, int]:
        """(height, width) the network takes."""
        return self.model.cfg.in_h, self.model.cfg.in_w

    def __call__(self, img_t: np.ndarray, img_r: np.ndarray, imu: np.ndarray | None
                 ) -> np.ndarray:
        """img_t, img_r: (B, H, W, 3) uint8 RGB; imu: (B, 6, K) float32 or None."""
        with torch.inference_mode():
            a = torch.from_numpy(np.ascontiguousarray(img_t)).to(self.device)
            b = torch.from_numpy(np.ascontiguousarray(img_r)).to(self.device)
            a = a.permute(0, 3, 1, 2).float()
            b = b.permute(0, 3, 1, 2).float()
            m = None
            if self.use_imu and imu is not None:
                m = torch.from_numpy(np.asarray(imu, np.float32)).to(self.device)
            out = self.model(a, b, m)
        return out.double().cpu().numpy()
