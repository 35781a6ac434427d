"""Image augmentation of training windows: :class:`RandomShift`, a TorchRL ``Transform``.

Pixel policies overfit a hundred demos' camera views quickly; Diffusion Policy (Chi et al. 2023) trains its
image encoders on random crops for that reason. A shift (DrQ's form of the same idea: pad with edge copies,
crop back to the original size at a random offset) keeps the image size, so the network is the same at training
and at evaluation, where no augmentation runs: :class:`~torchrl_frmd.data.dataset.DemoDataset` applies it to its
sampled windows only (``image_transform``; the training stages pass ``RandomShift(cfg.crop_pad)``), never the env.

Every frame (and camera) of one window gets the same offset, so the motion between frames is kept. The offsets come
from ``generator`` or, by default, torch's global generator, whose state the training engine checkpoints (a
resumed run draws the same shifts as an uninterrupted one).
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.envs.transforms import Transform

from torchrl_frmd import keys as K

__all__ = ["RandomShift", "shift_images"]


def shift_images(images: torch.Tensor, dy: torch.Tensor, dx: torch.Tensor) -> torch.Tensor:
    """Shift each image of ``images`` (N, ..., h, w) by ``(dy[n], dx[n])`` pixels, repeating the edge pixels.

    Output pixel ``(y, x)`` of item n is input pixel ``(clamp(y + dy[n]), clamp(x + dx[n]))``: the same as padding
    by replication and cropping at offset ``(pad + dy, pad + dx)``. Works on any dtype (uint8 stays uint8).

    Examples:
        >>> img = torch.arange(9, dtype=torch.uint8).reshape(1, 3, 3)
        >>> shift_images(img, torch.tensor([1]), torch.tensor([-1]))[0].tolist()
        [[3, 3, 4], [6, 6, 7], [6, 6, 7]]
    """
    n, h, w = images.shape[0], images.shape[-2], images.shape[-1]
    rows = (torch.arange(h, device=images.device)[None] + dy.reshape(n, 1)).clamp(0, h - 1)  # (N, h)
    cols = (torch.arange(w, device=images.device)[None] + dx.reshape(n, 1)).clamp(0, w - 1)  # (N, w)
    lead = images.shape[1:-2]
    view = (n,) + (1,) * len(lead)
    out = torch.gather(images, -2, rows.reshape(*view, h, 1).expand(images.shape))
    return torch.gather(out, -1, cols.reshape(*view, 1, w).expand(images.shape))


class RandomShift(Transform):
    """Shift the images of every sampled window by a random offset in ``[-pad, pad]`` pixels (module docstring).

    Args:
        pad: the largest shift in pixels along each axis (``0`` returns the input unchanged).
        in_keys: the image entries, ``(*batch, m, [C,] 3, h, w)``; the tensordict's batch dims are the windows.
        generator: draws the offsets; ``None`` uses torch's global generator.

    Examples:
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"pixels": torch.randint(0, 256, (4, 2, 3, 8, 8), dtype=torch.uint8)}, [4])
        >>> out = RandomShift(2)(td.clone())
        >>> out["pixels"].dtype, out["pixels"].shape
        (torch.uint8, torch.Size([4, 2, 3, 8, 8]))
    """

    def __init__(self, pad: int, in_keys=(K.PIXELS,), generator: torch.Generator | None = None):
        if int(pad) != pad or pad < 0:
            raise ValueError(f"RandomShift pad must be an integer >= 0, got {pad!r}")
        super().__init__(in_keys=list(in_keys), out_keys=list(in_keys))
        self.pad = int(pad)
        self.generator = generator

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.pad == 0:
            return tensordict
        windows = tensordict.batch_size.numel()
        offsets = torch.randint(-self.pad, self.pad + 1, (2, windows), generator=self.generator)
        for key in self.in_keys:
            images = tensordict.get(key)
            flat = images.reshape(windows, *images.shape[tensordict.batch_dims:])
            offsets_here = offsets.to(images.device)
            tensordict.set(key, shift_images(flat, offsets_here[0], offsets_here[1]).reshape(images.shape))
        return tensordict

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self.forward(next_tensordict)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(pad={self.pad}, in_keys={self.in_keys})"
