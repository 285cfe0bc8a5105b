"""The estimator base class (nerfacc 0.5.3's ``AbstractEstimator``)."""

import torch
from torch import nn


class AbstractEstimator(nn.Module):
    """An ``nn.Module`` that proposes samples along rays; ``device`` follows its buffers."""

    def __init__(self) -> None:
        super().__init__()
        self.register_buffer("_dummy", torch.empty(0), persistent=False)

    @property
    def device(self) -> torch.device:
        return self._dummy.device

    def sampling(self, *args, **kwargs):
        raise NotImplementedError

    def update_every_n_steps(self, *args, **kwargs) -> None:
        raise NotImplementedError
