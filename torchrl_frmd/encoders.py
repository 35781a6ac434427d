"""Observation encoders: per-frame features for the denoisers' observation tokens.

Every encoder maps an observation *history* of m frames to m feature vectors, one per frame, so the
denoiser can give each frame its own memory token (``docs/prodmp.md`` §Denoiser tokens, step 3)::

    observation (B, m, S) float   --StateEncoder-->  (B, m, E_s)
    pixels (B, m, 3, h, w) uint8  --ImageEncoder-->  (B, m, 128)       (one ResNet18GN or ConvEncoder per camera)
    pixels (B, m, C, 3, h, w)     --ImageEncoder-->  (B, m, C * 128)   (C cameras)
                                  --ObservationEncoder: concat per frame [+ Linear]--> (B, m, E)

The image backbone follows FRMD Sec. IV (and Diffusion Policy, Chi et al. 2023): a ResNet-18 trained from
scratch with GroupNorm instead of BatchNorm (batch statistics are never EMA'd and break at batch 1) and
spatial-softmax keypoint pooling instead of global average pooling (keeps *where* things are).
torchvision is not a dependency, so the ResNet is defined here. :class:`ConvEncoder` is the CPU-sized
alternative of the ``cpu-pixels`` preset: four 3x3 convolutions (two of stride 2) with GroupNorm and the same
spatial-softmax pooling, at a fraction of the ResNet's cost (``docs/benchmarks.md`` §Pixels).
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import nn

__all__ = ["SpatialSoftmax", "ResNet18GN", "ConvEncoder", "StateEncoder", "ImageEncoder", "ObservationEncoder",
           "IMAGE_BACKBONES"]


class SpatialSoftmax(nn.Module):
    """Spatial soft-argmax keypoints (Levine et al. 2016, "End-to-end training of deep visuomotor policies").

    A 1x1 convolution makes ``num_keypoints`` heat maps; a softmax over each map's pixels gives a
    distribution whose expected (x, y) position, on a grid spanning [-1, 1], is the keypoint. The grid is
    built from the input size, so one module works at any resolution.

    Args:
        in_channels: channels of the feature map.
        num_keypoints: number of keypoints K; ``None`` uses the input channels directly (no 1x1 conv).
        temperature: softmax temperature (fixed).

    Shapes:
        (B, C, h, w) -> (B, 2K), laid out ``[x_1, y_1, x_2, y_2, ...]``, every entry in [-1, 1].

    Examples:
        >>> import torch
        >>> pool = SpatialSoftmax(8, num_keypoints=4)
        >>> out = pool(torch.randn(2, 8, 5, 7))
        >>> out.shape, bool(out.abs().max() <= 1)
        (torch.Size([2, 8]), True)
        >>> peak = torch.full((1, 1, 3, 3), -1e4); peak[0, 0, 2, 0] = 0  # bottom-left pixel
        >>> SpatialSoftmax(1, num_keypoints=None)(peak).tolist()
        [[-1.0, 1.0]]
    """

    def __init__(self, in_channels: int, num_keypoints: int | None = 32, temperature: float = 1.0):
        super().__init__()
        self.keypoints = nn.Conv2d(in_channels, num_keypoints, 1) if num_keypoints is not None else nn.Identity()
        self.num_keypoints = num_keypoints if num_keypoints is not None else in_channels
        self.temperature = float(temperature)

    @property
    def out_dim(self) -> int:
        return 2 * self.num_keypoints

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        maps = self.keypoints(features)  # (B, K, h, w)
        b, k, h, w = maps.shape
        attn = torch.softmax(maps.reshape(b, k, h * w) / self.temperature, dim=-1)  # (B, K, h*w)
        ys = torch.linspace(-1.0, 1.0, h, device=maps.device, dtype=maps.dtype)
        xs = torch.linspace(-1.0, 1.0, w, device=maps.device, dtype=maps.dtype)
        grid_y, grid_x = torch.meshgrid(ys, xs, indexing="ij")  # (h, w) each
        grid = torch.stack([grid_x.reshape(-1), grid_y.reshape(-1)], dim=-1)  # (h*w, 2)
        return (attn @ grid).reshape(b, 2 * k)  # (B, 2K)


def _group_norm(channels: int, num_groups: int | None) -> nn.GroupNorm:
    # Diffusion Policy's rule: 16 channels per group unless told otherwise.
    groups = num_groups if num_groups is not None else max(1, channels // 16)
    if channels % groups:
        raise ValueError(f"GroupNorm: {channels} channels are not divisible into {groups} groups")
    return nn.GroupNorm(groups, channels)


class _BasicBlock(nn.Module):
    """ResNet basic block (He et al. 2016) with GroupNorm."""

    def __init__(self, c_in: int, c_out: int, stride: int, num_groups: int | None):
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False)
        self.norm1 = _group_norm(c_out, num_groups)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False)
        self.norm2 = _group_norm(c_out, num_groups)
        self.act = nn.ReLU(inplace=True)
        self.down = None
        if stride != 1 or c_in != c_out:
            self.down = nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride, bias=False), _group_norm(c_out, num_groups))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        skip = x if self.down is None else self.down(x)
        y = self.act(self.norm1(self.conv1(x)))
        y = self.norm2(self.conv2(y))
        return self.act(y + skip)


class ResNet18GN(nn.Module):
    """ResNet-18 from scratch with GroupNorm and spatial-softmax pooling (FRMD Sec. IV).

    Stem conv 7x7/2 + max-pool, four stages of two basic blocks (widths w, 2w, 4w, 8w, strides 1, 2, 2, 2),
    then :class:`SpatialSoftmax` and a linear projection to ``out_dim``. The overall stride is 32, so a 64 px
    image leaves a 2x2 map and 96 px a 3x3 map.

    Args:
        in_channels: image channels.
        out_dim: feature size (the paper's 128).
        num_groups: GroupNorm groups; ``None`` uses ``channels // 16`` per layer (Diffusion Policy).
        base_width: channels of the first stage (64 for a standard ResNet-18; tests use fewer).
        num_keypoints: spatial-softmax keypoints.

    Shapes:
        (B, in_channels, h, w) float -> (B, out_dim).

    Examples:
        >>> import torch
        >>> net = ResNet18GN(out_dim=16, base_width=16, num_keypoints=8)
        >>> net(torch.rand(2, 3, 64, 64)).shape
        torch.Size([2, 16])
    """

    def __init__(self, in_channels: int = 3, out_dim: int = 128, num_groups: int | None = None, *,
                 base_width: int = 64, num_keypoints: int = 32):
        super().__init__()
        w = base_width
        self.stem = nn.Sequential(nn.Conv2d(in_channels, w, 7, 2, 3, bias=False), _group_norm(w, num_groups),
                                  nn.ReLU(inplace=True), nn.MaxPool2d(3, 2, 1))
        layers, c_in = [], w
        for i, c_out in enumerate((w, 2 * w, 4 * w, 8 * w)):
            stride = 1 if i == 0 else 2
            layers += [_BasicBlock(c_in, c_out, stride, num_groups), _BasicBlock(c_out, c_out, 1, num_groups)]
            c_in = c_out
        self.stages = nn.Sequential(*layers)
        self.pool = SpatialSoftmax(c_in, num_keypoints)
        self.proj = nn.Linear(self.pool.out_dim, out_dim)
        self.out_dim = out_dim

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        if images.ndim != 4:
            raise ValueError(f"ResNet18GN expects (B, C, h, w) images, got shape {tuple(images.shape)}")
        feats = self.stages(self.stem(images))  # (B, 8w, h/32, w/32)
        return self.proj(self.pool(feats))  # (B, out_dim)


class ConvEncoder(nn.Module):
    """A small convolutional image encoder with GroupNorm and spatial-softmax pooling (the ``cpu-pixels`` preset).

    Four 3x3 convolutions of ``base_width`` channels (strides 2, 2, 1, 1; GroupNorm and ReLU after each), then
    :class:`SpatialSoftmax` and a linear projection to ``out_dim``. A 64 px image leaves a 16x16 map, fine enough
    for the keypoints to say where the gripper and the object are. Same interface as :class:`ResNet18GN`.

    Args:
        in_channels: image channels. out_dim: feature size.
        num_groups: GroupNorm groups; ``None`` uses ``channels // 16``.
        base_width: channels of every convolution.
        num_keypoints: spatial-softmax keypoints.

    Shapes:
        (B, in_channels, h, w) float -> (B, out_dim).

    Examples:
        >>> import torch
        >>> ConvEncoder(out_dim=16, base_width=8, num_keypoints=4)(torch.rand(2, 3, 64, 64)).shape
        torch.Size([2, 16])
    """

    def __init__(self, in_channels: int = 3, out_dim: int = 64, num_groups: int | None = None, *,
                 base_width: int = 32, num_keypoints: int = 32):
        super().__init__()
        layers, c_in = [], in_channels
        for stride in (2, 2, 1, 1):
            layers += [nn.Conv2d(c_in, base_width, 3, stride, 1, bias=False), _group_norm(base_width, num_groups),
                       nn.ReLU(inplace=True)]
            c_in = base_width
        self.stages = nn.Sequential(*layers)
        self.pool = SpatialSoftmax(base_width, num_keypoints)
        self.proj = nn.Linear(self.pool.out_dim, out_dim)
        self.out_dim = out_dim

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        if images.ndim != 4:
            raise ValueError(f"ConvEncoder expects (B, C, h, w) images, got shape {tuple(images.shape)}")
        return self.proj(self.pool(self.stages(images)))  # (B, out_dim)


#: image backbone name -> class (``ImageEncoder(backbone=...)``; the presets' ``image_encoder`` field)
IMAGE_BACKBONES = {"resnet18": ResNet18GN, "conv": ConvEncoder}


class StateEncoder(nn.Module):
    """Per-frame state features: an MLP, or a pass-through as in MPD's shipped configs.

    Args:
        obs_dim: state size S.
        out_dim: feature size E; with ``mlp=False`` and ``out_dim`` None or equal to S it is the identity,
            otherwise a single ``Linear``.
        hidden: hidden width of the MLP.
        mlp: use a two-layer Mish MLP (``torchrl.modules.MLP``).

    Shapes:
        (B, m, S) -> (B, m, E).

    Examples:
        >>> import torch
        >>> StateEncoder(5, 8, hidden=16)(torch.randn(2, 3, 5)).shape
        torch.Size([2, 3, 8])
        >>> x = torch.randn(2, 3, 5)
        >>> bool((StateEncoder(5, mlp=False)(x) == x).all())
        True
    """

    def __init__(self, obs_dim: int, out_dim: int | None = None, hidden: int = 256, mlp: bool = True):
        super().__init__()
        out_dim = obs_dim if out_dim is None else out_dim
        if mlp:
            from torchrl.modules import MLP

            self.net = MLP(in_features=obs_dim, out_features=out_dim, num_cells=[hidden], activation_class=nn.Mish)
        elif out_dim == obs_dim:
            self.net = nn.Identity()
        else:
            self.net = nn.Linear(obs_dim, out_dim)
        self.obs_dim, self.out_dim = obs_dim, out_dim

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        if observation.shape[-1] != self.obs_dim:
            raise ValueError(f"observation has {observation.shape[-1]} features, the encoder expects {self.obs_dim}")
        return self.net(observation)


class ImageEncoder(nn.Module):
    """Applies one image backbone per camera to every frame of an image history.

    Images travel as uint8 (the dataset's memmap and the env's frames) and are normalised here, inside the
    network: scaled to [0, 1]; float images are taken as already in [0, 1].

    Args:
        image_shape: ``(3, h, w)`` of one camera image.
        num_cameras: C cameras; their features are concatenated per frame.
        out_dim: features per camera (128 in the paper).
        backbone: ``"resnet18"`` (:class:`ResNet18GN`, the paper's) or ``"conv"`` (:class:`ConvEncoder`).
        **resnet_kwargs: forwarded to the backbone (``num_groups``, ``base_width``, ``num_keypoints``).

    Shapes:
        (B, m, 3, h, w) (one camera) or (B, m, C, 3, h, w) -> (B, m, C * out_dim).

    Examples:
        >>> import torch
        >>> enc = ImageEncoder((3, 64, 64), out_dim=16, base_width=8, num_keypoints=4)
        >>> enc(torch.randint(0, 256, (2, 3, 3, 64, 64), dtype=torch.uint8)).shape
        torch.Size([2, 3, 16])
    """

    def __init__(self, image_shape: Sequence[int], num_cameras: int = 1, out_dim: int = 128, *,
                 backbone: str = "resnet18", **resnet_kwargs):
        super().__init__()
        if len(image_shape) != 3:
            raise ValueError(f"image_shape must be (channels, height, width), got {tuple(image_shape)}")
        if backbone not in IMAGE_BACKBONES:
            raise ValueError(f"unknown image backbone {backbone!r}; choose from {sorted(IMAGE_BACKBONES)}")
        self.image_shape = tuple(int(s) for s in image_shape)
        self.num_cameras = int(num_cameras)
        net = IMAGE_BACKBONES[backbone]
        self.backbones = nn.ModuleList(net(self.image_shape[0], out_dim, **resnet_kwargs)
                                       for _ in range(self.num_cameras))
        self.out_dim = self.num_cameras * out_dim

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        if pixels.ndim == 5:  # one camera: (B, m, 3, h, w) -> (B, m, 1, 3, h, w)
            pixels = pixels.unsqueeze(2)
        if pixels.ndim != 6 or tuple(pixels.shape[2:]) != (self.num_cameras, *self.image_shape):
            raise ValueError(f"pixels must be (B, m, {self.num_cameras}, {', '.join(map(str, self.image_shape))}) "
                             f"(camera dim optional for one camera), got {tuple(pixels.shape)}")
        b, m = pixels.shape[:2]
        images = pixels.float() / 255.0 if pixels.dtype == torch.uint8 else pixels.float()
        feats = [net(images[:, :, c].reshape(b * m, *self.image_shape)) for c, net in enumerate(self.backbones)]
        return torch.cat(feats, dim=-1).reshape(b, m, self.out_dim)  # (B, m, C * out_dim)


class ObservationEncoder(nn.Module):
    """Fuses state and image features frame by frame.

    Args:
        obs_dim: state size S, or ``None`` for image-only observations.
        image_shape: ``(3, h, w)``, or ``None`` for state-only observations.
        out_dim: fused feature size; ``None`` keeps the concatenation ``[state, image]`` as is, otherwise a
            ``Linear`` maps it to ``out_dim``.

    Keyword Args:
        state_mlp: encode the state with an MLP (:class:`StateEncoder`) instead of passing it through.
        state_dim: the state MLP's output size (default: ``obs_dim``).
        num_cameras, image_feature_dim, image_backbone, num_groups, base_width, num_keypoints: image-encoder
            options (:class:`ImageEncoder`).

    Shapes:
        ``observation`` (B, m, S) and/or ``pixels`` (B, m, [C,] 3, h, w) -> (B, m, E).

    Examples:
        >>> import torch
        >>> enc = ObservationEncoder(5, (3, 64, 64), image_feature_dim=8, base_width=8, num_keypoints=4)
        >>> pix = torch.randint(0, 256, (2, 3, 3, 64, 64), dtype=torch.uint8)
        >>> enc.out_dim, enc(torch.randn(2, 3, 5), pix).shape
        (13, torch.Size([2, 3, 13]))
    """

    def __init__(self, obs_dim: int | None = None, image_shape: Sequence[int] | None = None,
                 out_dim: int | None = None, *, state_mlp: bool = False, state_dim: int | None = None,
                 state_hidden: int = 256, num_cameras: int = 1, image_feature_dim: int = 128,
                 image_backbone: str = "resnet18", num_groups: int | None = None, base_width: int = 64,
                 num_keypoints: int = 32):
        super().__init__()
        if obs_dim is None and image_shape is None:
            raise ValueError("ObservationEncoder needs a state (obs_dim) or an image (image_shape) input")
        self.state = StateEncoder(obs_dim, state_dim, state_hidden, mlp=state_mlp) if obs_dim is not None else None
        self.image = None
        if image_shape is not None:
            self.image = ImageEncoder(image_shape, num_cameras, image_feature_dim, backbone=image_backbone,
                                      num_groups=num_groups, base_width=base_width, num_keypoints=num_keypoints)
        fused = (self.state.out_dim if self.state is not None else 0) + (
            self.image.out_dim if self.image is not None else 0)
        self.proj = nn.Identity() if out_dim is None or out_dim == fused else nn.Linear(fused, out_dim)
        self.out_dim = fused if out_dim is None else out_dim

    @property
    def uses_state(self) -> bool:
        return self.state is not None

    @property
    def uses_pixels(self) -> bool:
        return self.image is not None

    def forward(self, observation: torch.Tensor | None = None, pixels: torch.Tensor | None = None) -> torch.Tensor:
        parts = []
        if self.state is not None:
            if observation is None:
                raise ValueError("this encoder reads a state observation, but observation=None was given")
            parts.append(self.state(observation))  # (B, m, E_s)
        if self.image is not None:
            if pixels is None:
                raise ValueError("this encoder reads pixels, but pixels=None was given")
            parts.append(self.image(pixels))  # (B, m, C * 128)
        if len(parts) == 2 and parts[0].shape[:2] != parts[1].shape[:2]:
            raise ValueError(f"state frames {tuple(parts[0].shape[:2])} and image frames "
                             f"{tuple(parts[1].shape[:2])} differ")
        return self.proj(torch.cat(parts, dim=-1))  # (B, m, E)
