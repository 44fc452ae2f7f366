"""The local occupancy network whose decoder activations are L-NDF's point descriptors.

A convolutional occupancy network in the spirit of L-NDF (Chun et al.) and ConvONet:

    cloud (B, N, 3) --local PointNet--> per-point features --scatter-mean--> feature grid
        --U-Net--> feature grid;   query (B, M, 3) --sample grid--> residual MLP --> logit
                                                                  \\--> descriptor

The feature grid is either three axis-aligned planes (`triplane`, sampled bilinearly and summed)
or one 3-D grid (`grid3d`, sampled trilinearly); the tri-plane is the default because 2-D
convolution and 2-D `grid_sample` are far cheaper on a CPU at the same resolution (see
`benchmarks/grasp_speed.py`). Pure torch: scatter operations use `index_add_` and
`scatter_reduce_`, so no torch_scatter is needed.

Coordinates: the model takes points in the world frame and the cloud's mean as `centre`;
`normalise` maps them to the unit cube, so the caller never deals with model units.

Weights files are safetensors with the architecture config in their metadata; their content
hash (sha256 of the file) is what episode logs record.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from safetensors.torch import load_file, save_file
from torch import nn

from ballpit.pipeline.grasping.config import LNDFConfig

_PLANES = ((0, 1), (0, 2), (1, 2))  # xy, xz, yz: coordinate pairs of the tri-plane


class ResnetBlockFC(nn.Module):
    """Two-layer residual MLP block (pre-activation), with a linear shortcut when widths differ."""

    def __init__(self, size_in: int, size_out: int) -> None:
        super().__init__()
        self.fc_0 = nn.Linear(size_in, size_out)
        self.fc_1 = nn.Linear(size_out, size_out)
        self.shortcut = nn.Linear(size_in, size_out, bias=False) if size_in != size_out else None
        nn.init.zeros_(self.fc_1.weight)  # starts as the identity (ConvONet's initialisation)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        dx = self.fc_1(F.relu(self.fc_0(F.relu(x))))
        return (x if self.shortcut is None else self.shortcut(x)) + dx


@dataclass(frozen=True)
class FeatureGrid:
    """An encoded cloud: the U-Net's output and the frame it lives in.

    `features` is (B, 3, C, R, R) for a tri-plane or (B, C, R, R, R) for a 3-D grid; `centre`
    (B, 3) is the cloud mean in the world frame.
    """

    kind: str  # "triplane" | "grid3d"
    features: torch.Tensor
    centre: torch.Tensor


class LocalPointNet(nn.Module):
    """ConvONet's local-pool PointNet: between residual blocks, every point gets the max of the
    features of the points that share its cell; the result is mean-pooled into the grid."""

    def __init__(self, cfg: LNDFConfig) -> None:
        super().__init__()
        h = cfg.encoder_hidden
        self.cfg = cfg
        self.fc_pos = nn.Linear(3, 2 * h)
        self.blocks = nn.ModuleList(ResnetBlockFC(2 * h, h) for _ in range(cfg.encoder_blocks))
        self.fc_c = nn.Linear(h, cfg.latent_dim)

    def cell_indices(self, p: torch.Tensor) -> list[torch.Tensor]:
        """Per feature grid, the flat cell index (B, N) of each point of (B, N, 3) in [-1, 1]."""
        r = self.cfg.resolution
        cell = ((p + 1.0) * 0.5 * r).long().clamp_(0, r - 1)
        if self.cfg.feature_grid == "triplane":
            return [cell[..., i] * r + cell[..., j] for i, j in _PLANES]
        return [(cell[..., 0] * r + cell[..., 1]) * r + cell[..., 2]]

    def forward(self, p: torch.Tensor) -> torch.Tensor:
        """(B, N, 3) points in grid coordinates ([-1, 1]) -> feature grid before the U-Net."""
        indices = self.cell_indices(p)
        net = self.blocks[0](self.fc_pos(p))
        for block in self.blocks[1:]:
            maxima = [_local_max(net, idx, self._num_cells()) for idx in indices]
            pooled = maxima[0]
            for more in maxima[1:]:
                pooled = pooled + more
            net = block(torch.cat([net, pooled], dim=-1))
        c = self.fc_c(net)
        grids = [_scatter_mean(c, idx, self._num_cells()) for idx in indices]
        r = self.cfg.resolution
        b, ch = c.shape[0], c.shape[-1]
        if self.cfg.feature_grid == "triplane":
            return torch.stack(grids, 1).reshape(b, 3, ch, r, r)
        return grids[0].reshape(b, ch, r, r, r)

    def _num_cells(self) -> int:
        dims = 2 if self.cfg.feature_grid == "triplane" else 3
        return self.cfg.resolution**dims


def _flat_index(idx: torch.Tensor, num_cells: int) -> torch.Tensor:
    """Per-cloud cell indices (B, N) -> indices into one (B * num_cells) table."""
    offsets = torch.arange(idx.shape[0], device=idx.device).unsqueeze(1) * num_cells
    return (idx + offsets).reshape(-1)


def _local_max(x: torch.Tensor, idx: torch.Tensor, num_cells: int) -> torch.Tensor:
    """(B, N, C): for each point, the element-wise max of x over the points of its cell."""
    b, n, c = x.shape
    flat = _flat_index(idx, num_cells)
    table = x.new_full((b * num_cells, c), float("-inf"))
    table = table.scatter_reduce(0, flat.unsqueeze(1).expand(-1, c), x.reshape(-1, c), "amax")
    return table[flat].reshape(b, n, c)


def _scatter_mean(x: torch.Tensor, idx: torch.Tensor, num_cells: int) -> torch.Tensor:
    """(B, N, C) -> (B, C, num_cells): mean of x over the points in each cell (0 if empty)."""
    b, n, c = x.shape
    flat = _flat_index(idx, num_cells)
    total = x.new_zeros(b * num_cells, c).index_add_(0, flat, x.reshape(-1, c))
    count = x.new_zeros(b * num_cells).index_add_(0, flat, x.new_ones(b * n))
    mean = total / count.clamp_min(1.0).unsqueeze(1)
    return mean.reshape(b, num_cells, c).transpose(1, 2)


class UNet(nn.Module):
    """A plain U-Net (two 3x3 convolutions per level, max-pool down, nearest-upsample up)
    in 2-D or 3-D; the tri-plane's three planes share one 2-D U-Net, as in ConvONet."""

    def __init__(self, channels: int, base: int, levels: int, dims: int) -> None:
        super().__init__()
        conv = nn.Conv2d if dims == 2 else nn.Conv3d
        self.pool = F.max_pool2d if dims == 2 else F.max_pool3d
        widths = [base * 2**i for i in range(levels)]
        self.down = nn.ModuleList()
        c_in = channels
        for w in widths:
            self.down.append(_double_conv(conv, c_in, w))
            c_in = w
        self.up = nn.ModuleList(
            _double_conv(conv, widths[i + 1] + widths[i], widths[i]) for i in range(levels - 1)
        )
        self.out = conv(widths[0], channels, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        skips = []
        for i, block in enumerate(self.down):
            if i > 0:
                x = self.pool(x, 2)
            x = block(x)
            skips.append(x)
        for i in reversed(range(len(self.up))):
            x = F.interpolate(x, size=skips[i].shape[2:], mode="nearest")
            x = self.up[i](torch.cat([x, skips[i]], dim=1))
        return self.out(x)


def _double_conv(conv, c_in: int, c_out: int) -> nn.Sequential:
    return nn.Sequential(conv(c_in, c_out, 3, padding=1), nn.ReLU(), conv(c_out, c_out, 3, padding=1), nn.ReLU())


class LocalDecoder(nn.Module):
    """ConvONet's local decoder: each residual block adds a projection of the sampled feature."""

    def __init__(self, cfg: LNDFConfig) -> None:
        super().__init__()
        h = cfg.decoder_hidden
        self.fc_p = nn.Linear(3, h)
        self.fc_c = nn.ModuleList(nn.Linear(cfg.latent_dim, h) for _ in range(cfg.decoder_blocks))
        self.blocks = nn.ModuleList(ResnetBlockFC(h, h) for _ in range(cfg.decoder_blocks))
        self.fc_out = nn.Linear(h, 1)

    def forward(self, p: torch.Tensor, c: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """(B, M, 3) points, (B, M, C) sampled features -> logits (B, M), block activations."""
        activations = self.activations(p, c)
        return self.fc_out(F.relu(activations[-1])).squeeze(-1), activations

    def activations(self, p: torch.Tensor, c: torch.Tensor) -> list[torch.Tensor]:
        """The blocks' activations (each (B, M, hidden)) without the occupancy read-out."""
        net = self.fc_p(p)
        activations = []
        for fc_c, block in zip(self.fc_c, self.blocks):
            net = block(net + fc_c(c))
            activations.append(net)
        return activations


class LNDF(nn.Module):
    """The occupancy network. `encode` once per cloud, then `occupancy_logits` / `descriptors`
    at any number of query points (only the decoder runs)."""

    def __init__(self, cfg: LNDFConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.encoder = LocalPointNet(cfg)
        dims = 2 if cfg.feature_grid == "triplane" else 3
        self.unet = UNet(cfg.latent_dim, cfg.unet_channels, cfg.unet_levels, dims)
        self.decoder = LocalDecoder(cfg)
        for i in cfg.descriptor_layers:
            if not -cfg.decoder_blocks <= i < cfg.decoder_blocks:
                raise ValueError(f"descriptor layer {i} out of range for {cfg.decoder_blocks} blocks")

    @property
    def descriptor_dim(self) -> int:
        return self.cfg.decoder_hidden * len(self.cfg.descriptor_layers)

    def normalise(self, points: torch.Tensor, centre: torch.Tensor) -> torch.Tensor:
        """World points (B, M, 3) -> grid coordinates in [-1, 1] (the padded unit cube)."""
        half_side = 0.5 + 0.5 * self.cfg.padding
        return (points - centre.unsqueeze(1)) / (self.cfg.extent * half_side)

    def encode(self, cloud: torch.Tensor) -> FeatureGrid:
        """(B, N, 3) world-frame clouds -> their feature grids, centred on each cloud's mean."""
        centre = cloud.mean(dim=1)
        features = self.encoder(self.normalise(cloud, centre))
        if self.cfg.feature_grid == "triplane":
            b, _, c, r, _ = features.shape
            features = self.unet(features.reshape(b * 3, c, r, r)).reshape(b, 3, c, r, r)
        else:
            features = self.unet(features)
        return FeatureGrid(self.cfg.feature_grid, features, centre)

    def decode(self, grid: FeatureGrid, points: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """(B, M, 3) world points -> occupancy logits (B, M) and the decoder's block activations."""
        p = self.normalise(points, grid.centre)
        return self.decoder(p, sample_features(grid, p))

    def occupancy_logits(self, grid: FeatureGrid, points: torch.Tensor) -> torch.Tensor:
        return self.decode(grid, points)[0]

    def descriptors(self, grid: FeatureGrid, points: torch.Tensor) -> torch.Tensor:
        """(B, M, 3) world points -> (B, M, D) L2-normalised descriptors."""
        return F.normalize(self.descriptor_activations(grid, points), dim=-1)

    def descriptor_activations(self, grid: FeatureGrid, points: torch.Tensor) -> torch.Tensor:
        """(B, M, 3) world points -> (B, M, D) descriptors before their L2 normalisation (the
        occupancy read-out is not computed)."""
        p = self.normalise(points, grid.centre)
        activations = self.decoder.activations(p, sample_features(grid, p))
        return torch.cat([activations[i] for i in self.cfg.descriptor_layers], dim=-1)


def sample_features(grid: FeatureGrid, p: torch.Tensor) -> torch.Tensor:
    """Interpolate a feature grid at (B, M, 3) grid coordinates -> (B, M, C).

    Points outside the grid take the border's features (ConvONet clamps its coordinates).
    """
    if grid.kind == "triplane":
        return _sample_triplane(grid.features, p)
    # grid_sample orders the last grid dimension as (x, y, z) = (W, H, D): reverse ours.
    xyz = p.flip(-1)[:, :, None, None, :]
    out = F.grid_sample(grid.features, xyz, mode="bilinear", padding_mode="border", align_corners=False)
    return out[:, :, :, 0, 0].transpose(1, 2)


def _sample_triplane(features: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    b, _, c, r, _ = features.shape
    m = p.shape[1]
    # One grid_sample call for all three planes: planes go into the batch dimension.
    uv = torch.stack([p[..., [j, i]] for i, j in _PLANES], 1).reshape(b * 3, m, 1, 2)
    out = F.grid_sample(
        features.reshape(b * 3, c, r, r), uv, mode="bilinear", padding_mode="border", align_corners=False
    )
    # Contiguous, so that the decoder's linear layers take it as one matrix product each (a
    # transposed view goes through a batched product: the same values, slower).
    return out.reshape(b, 3, c, m).sum(1).transpose(1, 2).contiguous()


def content_hash(path: str | Path) -> str:
    """sha256 of a weights file, hex: the identity of a model in episode logs."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def save_model(model: LNDF, path: str | Path) -> str:
    """Write weights and architecture to a safetensors file; return its content hash.

    safetensors is byte-for-byte deterministic (unlike torch.save, whose archive carries a
    serialisation id), so the same weights always give the same hash.
    """
    state = {k: v.detach().contiguous() for k, v in model.state_dict().items()}
    save_file(state, str(path), metadata={"lndf_config": model.cfg.model_dump_json()})
    # safetensors writes the file 0600; a weights file is an output like any other (umask's mode)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(path, 0o666 & ~umask)
    return content_hash(path)


def load_model(path: str | Path) -> tuple[LNDF, str]:
    """Read a weights file written by `save_model` -> (model in eval mode, content hash)."""
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as f:
        cfg = LNDFConfig.model_validate(json.loads(f.metadata()["lndf_config"]))
    model = LNDF(cfg)
    model.load_state_dict(load_file(str(path)))
    return model.eval(), content_hash(path)
