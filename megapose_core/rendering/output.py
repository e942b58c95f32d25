"""What a render returns."""
from __future__ import annotations

import dataclasses

import torch


@dataclasses.dataclass
class RenderOutput:
    """Renders of B views at (H, W); an output that was not asked for is None.

    Attributes:
        rgb: [B, 3, H, W] float32 in [0, 1], uint8 read-back / 255 (official RGB pass, black background).
        normals: [B, 3, H, W] float32 in [0, 1], uint8 / 255 (official normals encoding, black background).
        depth: [B, 1, H, W] float32 metric z in metres (not ray length), 0 = background.
    """

    rgb: torch.Tensor | None
    normals: torch.Tensor | None
    depth: torch.Tensor | None

    @property
    def mask(self) -> torch.Tensor:
        """[B, 1, H, W] bool: pixels covered by the object (depth > 0)."""
        if self.depth is None:
            raise ValueError("this render has no depth output; render with 'depth' in outputs")
        return self.depth > 0
