"""Training-time augmentation of stereo frames (``trainer.augment``), applied to training batches only.

- **mirror** (probability per item): both views flipped left-right and swapped (the flipped left view
  is what a right camera would see of the mirrored scene), steering negated, zone label kept. The
  expert's pure pursuit is mirror-symmetric and the track's cone shades are per row (outer / inner),
  so a mirrored clockwise frame is a plausible counter-clockwise frame of a mirrored track: twice the
  poses from the same laps. A recurrent servant's item (a segment of consecutive frames) is mirrored
  as a whole.
- **brightness** (relative, per item): every pixel of the item scaled by one factor in
  ``[1 - b, 1 + b]``, as a change of light between laps would.
- **erase** (probability per item): one random rectangle (10-35 % of the frame's width and height, at
  the same place in both views and every frame of a segment) painted the frame's mean colour, so a
  network cannot lean on one cone (the nearest cone of a row pops in and out from frame to frame).

All draw from torch's global generator, which `train.seed_everything` seeds: the same seed repeats
the same augmentation.
"""
from __future__ import annotations

import torch

# channel order of a network frame: left R, G, B, then right R, G, B
_SWAP = [3, 4, 5, 0, 1, 2]


def mirror(x: torch.Tensor) -> torch.Tensor:
    """Mirror stereo frames (..., 6, H, W): flip left-right and swap the two views."""
    return x.flip(-1)[..., _SWAP, :, :]


def augment_batch(x: torch.Tensor, y: torch.Tensor, acfg, servant: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """(x, y) of one training batch -> augmented copies. x: (B, [T,] 6, H, W) uint8; y: (B,) or (B, L)
    steering for a servant, (B,) class indices for a classifier. `acfg`: ``trainer.augment``."""
    p, b, e = float(acfg.mirror), float(acfg.brightness), float(acfg.erase)
    if p <= 0 and b <= 0 and e <= 0:
        return x, y
    n = x.shape[0]
    if p > 0:
        flip = torch.rand(n) < p
        if bool(flip.any()):
            x = x.clone()
            x[flip] = mirror(x[flip])
            if servant:
                y = y.clone()
                y[flip] = -y[flip]
    if b > 0:
        shape = (n,) + (1,) * (x.dim() - 1)
        factor = (1.0 + (torch.rand(n) * 2.0 - 1.0) * b).reshape(shape).to(x.device)
        x = (x.float() * factor).round_().clamp_(0, 255).to(torch.uint8)
    if e > 0:
        x = erase(x, torch.rand(n) < e)
    return x, y


def erase(x: torch.Tensor, which: torch.Tensor) -> torch.Tensor:
    """Paint one random rectangle of each chosen item (bool (B,)) its mean colour, per view."""
    if not bool(which.any()):
        return x
    x = x.clone()
    h, w = x.shape[-2:]
    for i in torch.nonzero(which).flatten().tolist():
        rh = max(1, int(h * float(torch.empty(1).uniform_(0.10, 0.35))))
        rw = max(1, int(w * float(torch.empty(1).uniform_(0.10, 0.35))))
        top = int(torch.randint(0, h - rh + 1, (1,)))
        left = int(torch.randint(0, w - rw + 1, (1,)))
        item = x[i]
        mean = item.float().mean(dim=(-2, -1), keepdim=True).round().to(torch.uint8)  # (..., C, 1, 1)
        item[..., top:top + rh, left:left + rw] = mean.expand(*mean.shape[:-2], rh, rw)
    return x
