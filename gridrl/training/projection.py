"""A fixed linear projection of the observation (standardise, then principal components) for large grids.

On activsg2000 the flat observation (eq. 17) has 9,520 features, and every SAC update multiplies it
through the first layer of five networks (actor, twin critics, twin cost critics) plus their targets:
about 1 s per update at batch 256 on one core. The features are strongly correlated (bus voltages and
branch flows follow a few hundred injections), so a principal-component basis fitted once on the reset
states keeps nearly all of their variance in a few hundred numbers. The projection is applied once per
transition when it enters the replay buffer (the critics and the actor learn on the projected features),
and it is the first, frozen module of the deployed actor, which therefore still reads the full observation.
"""

from __future__ import annotations

import torch
from torch import nn

from gridrl.errors import InputError


class ObservationProjection(nn.Module):
    """(B, obs_size) observation -> (B, n_components): ``((x - obs_mean) / obs_std) @ basis``.

    All three are buffers (state dict, checkpoints, policy files, exports); nothing here is trained.
    ``basis`` (obs_size, n_components) has orthonormal columns: the leading principal directions of
    the standardised observations it was fitted on.
    """

    def __init__(self, obs_size: int, n_components: int):
        super().__init__()
        self.register_buffer("obs_mean", torch.zeros(obs_size))
        self.register_buffer("obs_std", torch.ones(obs_size))
        self.register_buffer("basis", torch.zeros(obs_size, n_components))

    @property
    def n_components(self) -> int:
        return int(self.basis.shape[1])

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        return ((observation - self.obs_mean) / self.obs_std) @ self.basis


def fit_projection(observations: torch.Tensor, n_components: int, min_std: float = 1e-3) -> tuple:
    """Fit an ``ObservationProjection`` on (N, obs_size) observations.

    Features are standardised (std floored at ``min_std`` as for the networks' own standardisation),
    then the leading ``n_components`` principal directions are taken from the eigenvectors of the
    smaller of the (obs_size, obs_size) scatter and the (N, N) Gram matrix, in float32.

    Returns (projection, explained): ``explained`` is the share of the standardised observations'
    total variance that the kept components carry, in [0, 1].
    """
    n, obs_size = observations.shape
    if not 0 < n_components < min(n, obs_size):
        raise InputError(
            f"config algo.observation_projection={n_components}: needs 0 < components < "
            f"min(reset sample {n}, observation size {obs_size})"
        )
    x = observations.double()
    mean, std = x.mean(0), x.std(0).clamp_min(min_std)  # as builders.observation_statistics
    z = ((x - mean) / std).float()  # float32: activsg2000's 4096 x 9634 Gram matrix and eigh in seconds
    if obs_size <= n:  # principal directions from the (obs_size, obs_size) scatter matrix
        eigval, eigvec = torch.linalg.eigh(z.T @ z)
        eigval, basis = eigval.flip(0).clamp_min(0.0), eigvec.flip(1)[:, :n_components]
    else:  # from the (n, n) Gram matrix: its eigenvectors map to the right singular vectors of z
        eigval, eigvec = torch.linalg.eigh(z @ z.T)
        eigval, eigvec = eigval.flip(0).clamp_min(0.0), eigvec.flip(1)[:, :n_components]
        basis = (z.T @ eigvec) / eigval[:n_components].sqrt().clamp_min(1e-12)
    top = eigval[:n_components]
    projection = ObservationProjection(obs_size, n_components)
    projection.obs_mean.copy_(mean)
    projection.obs_std.copy_(std)
    projection.basis.copy_(basis)
    explained = float(top.sum() / eigval.sum().clamp_min(1e-30))
    return projection, explained
