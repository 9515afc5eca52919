"""Networks of the Diffusion Policy (CNN form), written in this project.

* `ResNet18`: the standard ResNet-18 trunk (He et al. 2016) with GroupNorm in place of
  BatchNorm, no pretrained weights (none can be downloaded), followed by `SpatialSoftmax`
  (Levine et al. 2016) in place of global average pooling, as in Chi et al. 2023.
* `MLP`: the low-dimensional state encoder.
* `ConditionalUnet1D`: the 1-D temporal convolutional U-Net over the action chunk, with FiLM
  conditioning (per-channel scale and bias) on [diffusion-step embedding, global condition].
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn


def _gn(channels: int, groups: int = 8) -> nn.GroupNorm:
    g = groups
    while channels % g:
        g //= 2
    return nn.GroupNorm(max(g, 1), channels)


# ----------------------------------------------------------------------------- image encoder


class BasicBlock(nn.Module):
    def __init__(self, cin: int, cout: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.norm1 = _gn(cout, max(cout // 16, 1))
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.norm2 = _gn(cout, max(cout // 16, 1))
        self.down = None
        if stride != 1 or cin != cout:
            self.down = nn.Sequential(
                nn.Conv2d(cin, cout, 1, stride, bias=False), _gn(cout, max(cout // 16, 1))
            )

    def forward(self, x: Tensor) -> Tensor:
        y = torch.relu(self.norm1(self.conv1(x)))
        y = self.norm2(self.conv2(y))
        return torch.relu(y + (x if self.down is None else self.down(x)))


class ResNet18(nn.Module):
    """ResNet-18 trunk (conv1 … layer4) with GroupNorm(C/16 groups); output (B, 8w, H/32, W/32)."""

    def __init__(self, base_width: int = 64) -> None:
        super().__init__()
        w = base_width
        self.stem = nn.Sequential(
            nn.Conv2d(3, w, 7, 2, 3, bias=False),
            _gn(w, max(w // 16, 1)),
            nn.ReLU(inplace=True),
            nn.MaxPool2d(3, 2, 1),
        )
        layers = []
        cin = w
        for i, cout in enumerate((w, 2 * w, 4 * w, 8 * w)):
            stride = 1 if i == 0 else 2
            layers.append(nn.Sequential(BasicBlock(cin, cout, stride), BasicBlock(cout, cout)))
            cin = cout
        self.layers = nn.Sequential(*layers)
        self.out_channels = cin
        # torchvision's ResNet initialisation, so a GPU run starts where Chi et al.'s does:
        # Kaiming-normal convolutions (fan_out, ReLU gain), norm layers at weight 1, bias 0.
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.GroupNorm):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def forward(self, x: Tensor) -> Tensor:
        return self.layers(self.stem(x))


class SpatialSoftmax(nn.Module):
    """Per-keypoint softmax over the feature map -> expected (x, y) in [−1, 1]; (B, 2K)."""

    def __init__(self, in_channels: int, num_keypoints: int = 32) -> None:
        super().__init__()
        self.proj = nn.Conv2d(in_channels, num_keypoints, 1)
        self.num_keypoints = num_keypoints

    def forward(self, x: Tensor) -> Tensor:
        f = self.proj(x)
        b, k, h, w = f.shape
        attn = torch.softmax(f.reshape(b, k, h * w), dim=-1)
        ys = torch.linspace(-1, 1, h, device=x.device, dtype=x.dtype)
        xs = torch.linspace(-1, 1, w, device=x.device, dtype=x.dtype)
        gy, gx = torch.meshgrid(ys, xs, indexing="ij")
        ex = (attn * gx.reshape(1, 1, -1)).sum(-1)
        ey = (attn * gy.reshape(1, 1, -1)).sum(-1)
        return torch.stack([ex, ey], dim=-1).reshape(b, 2 * k)


class SmallConvTrunk(nn.Module):
    """A CPU-sized trunk for the `cpu-image` preset: Conv–GroupNorm–ReLU layers (5×5 stride 2
    first, then 3×3, stride 2 on every second layer); output (B, channels[-1], H/4, W/4)."""

    def __init__(self, channels: tuple[int, ...] = (32, 32, 64, 64)) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        cin = 3
        for i, c in enumerate(channels):
            k, stride = (5, 2) if i == 0 else (3, 2 if i == 2 else 1)
            layers += [nn.Conv2d(cin, c, k, stride, k // 2, bias=False), _gn(c), nn.ReLU()]
            cin = c
        self.net = nn.Sequential(*layers)
        self.out_channels = cin
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    def forward(self, x: Tensor) -> Tensor:
        return self.net(x)


class ImageEncoder(nn.Module):
    """Trunk (ResNet-18 GN, or the small trunk) -> spatial softmax -> linear; input float
    (B,3,H,W) in [0, 1]."""

    def __init__(
        self,
        feature_dim: int = 64,
        num_keypoints: int = 32,
        base_width: int = 64,
        trunk: str = "resnet18",
        channels: tuple[int, ...] = (32, 32, 64, 64),
    ):
        super().__init__()
        self.trunk = ResNet18(base_width) if trunk == "resnet18" else SmallConvTrunk(channels)
        self.pool = SpatialSoftmax(self.trunk.out_channels, num_keypoints)
        self.out = nn.Linear(2 * num_keypoints, feature_dim)
        self.register_buffer("mean", torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1))

    def forward(self, img: Tensor) -> Tensor:
        return self.out(self.pool(self.trunk((img - self.mean) / self.std)))


# ----------------------------------------------------------------------------- state encoder


class MLP(nn.Module):
    def __init__(self, din: int, hidden: tuple[int, ...], dout: int) -> None:
        super().__init__()
        dims = (din, *hidden)
        layers: list[nn.Module] = []
        for a, b in zip(dims[:-1], dims[1:], strict=True):
            layers += [nn.Linear(a, b), nn.Mish()]
        layers.append(nn.Linear(dims[-1], dout))
        self.net = nn.Sequential(*layers)

    def forward(self, x: Tensor) -> Tensor:
        return self.net(x)


# ----------------------------------------------------------------------------- temporal U-Net


class SinusoidalPosEmb(nn.Module):
    def __init__(self, dim: int) -> None:
        super().__init__()
        self.dim = dim

    def forward(self, t: Tensor) -> Tensor:
        half = self.dim // 2
        freq = torch.exp(
            torch.arange(half, device=t.device, dtype=torch.float32)
            * (-math.log(10000) / (half - 1))
        )
        arg = t.float().unsqueeze(-1) * freq.unsqueeze(0)
        return torch.cat([arg.sin(), arg.cos()], dim=-1)


class Conv1dBlock(nn.Module):
    def __init__(self, cin: int, cout: int, kernel: int, groups: int) -> None:
        super().__init__()
        self.block = nn.Sequential(
            nn.Conv1d(cin, cout, kernel, padding=kernel // 2), _gn(cout, groups), nn.Mish()
        )

    def forward(self, x: Tensor) -> Tensor:
        return self.block(x)


class ConditionalResBlock1D(nn.Module):
    """Two conv blocks; FiLM (scale, bias) from the condition after the first."""

    def __init__(self, cin: int, cout: int, cond_dim: int, kernel: int, groups: int) -> None:
        super().__init__()
        self.b1 = Conv1dBlock(cin, cout, kernel, groups)
        self.b2 = Conv1dBlock(cout, cout, kernel, groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * cout))
        self.res = nn.Conv1d(cin, cout, 1) if cin != cout else nn.Identity()
        self.cout = cout

    def forward(self, x: Tensor, cond: Tensor) -> Tensor:
        y = self.b1(x)
        scale, bias = self.film(cond).unsqueeze(-1).chunk(2, dim=1)
        y = scale * y + bias
        return self.b2(y) + self.res(x)


class ConditionalUnet1D(nn.Module):
    """Chi et al.'s temporal U-Net: input (B, H, D) action chunk, t (B,), cond (B, C)."""

    def __init__(
        self,
        action_dim: int,
        global_cond_dim: int,
        down_dims: tuple[int, ...],
        kernel_size: int = 5,
        n_groups: int = 8,
        step_embed_dim: int = 64,
    ) -> None:
        super().__init__()
        self.step_emb = nn.Sequential(
            SinusoidalPosEmb(step_embed_dim),
            nn.Linear(step_embed_dim, 4 * step_embed_dim),
            nn.Mish(),
            nn.Linear(4 * step_embed_dim, step_embed_dim),
        )
        cond_dim = step_embed_dim + global_cond_dim
        dims = (action_dim, *down_dims)
        pairs = list(zip(dims[:-1], dims[1:], strict=True))
        self.down = nn.ModuleList()
        for i, (a, b) in enumerate(pairs):
            last = i == len(pairs) - 1
            self.down.append(
                nn.ModuleList(
                    [
                        ConditionalResBlock1D(a, b, cond_dim, kernel_size, n_groups),
                        ConditionalResBlock1D(b, b, cond_dim, kernel_size, n_groups),
                        nn.Conv1d(b, b, 3, 2, 1) if not last else nn.Identity(),
                    ]
                )
            )
        mid = down_dims[-1]
        self.mid = nn.ModuleList(
            [
                ConditionalResBlock1D(mid, mid, cond_dim, kernel_size, n_groups),
                ConditionalResBlock1D(mid, mid, cond_dim, kernel_size, n_groups),
            ]
        )
        self.up = nn.ModuleList()
        # As in Chi et al.'s code every up level upsamples (the first skip is unused).
        for a, b in reversed(pairs[1:]):
            self.up.append(
                nn.ModuleList(
                    [
                        ConditionalResBlock1D(2 * b, a, cond_dim, kernel_size, n_groups),
                        ConditionalResBlock1D(a, a, cond_dim, kernel_size, n_groups),
                        nn.ConvTranspose1d(a, a, 4, 2, 1),
                    ]
                )
            )
        start = down_dims[0]
        self.final = nn.Sequential(
            Conv1dBlock(start, start, kernel_size, n_groups), nn.Conv1d(start, action_dim, 1)
        )

    def forward(self, x: Tensor, t: Tensor, global_cond: Tensor) -> Tensor:
        h = x.transpose(1, 2)  # (B, D, H)
        cond = torch.cat([self.step_emb(t), global_cond], dim=-1)
        skips = []
        for r1, r2, down in self.down:
            h = r2(r1(h, cond), cond)
            skips.append(h)
            h = down(h)
        for m in self.mid:
            h = m(h, cond)
        for r1, r2, up in self.up:
            h = torch.cat([h, skips.pop()], dim=1)
            h = r2(r1(h, cond), cond)
            h = up(h)
        return self.final(h).transpose(1, 2)
