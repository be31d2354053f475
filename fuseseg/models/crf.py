"""SqueezeSeg's recurrent CRF (``docs/paper.md``, section "SqueezeSeg (range branch)").

Mean-field inference over a 3 x 5 neighbourhood of the range image, unrolled as a recurrent layer
(CRF-as-RNN, Zheng et al. 2015) and trained with the network. Per class ``c`` and neighbour offset
``(dy, dx)`` (rows, columns; the centre excluded) there are two Gaussian kernels:

- angular: ``k_a = exp(-(dy^2 + dx^2) / (2 theta_a[c]^2))``
- bilateral: ``k_b = exp(-(dy^2 + dx^2) / (2 theta_a[c]^2) - |p_i - p_j|^2 / (2 theta_r[c]^2))``

with ``p`` the point's (x, y, z). One iteration computes ``Q = softmax(logits)``, the messages
``m_a[c] = sum_j k_a[c] Q_j[c]`` and ``m_b[c] = sum_j k_b[c] Q_j[c]``, the compatibility transform
``pairwise[d] = sum_c A[c, d] m_a[c] + sum_c M[c, d] m_b[c]`` and the update ``logits_out = unary - pairwise``.

Convention:
    - The unary stays the network's logits in every iteration (standard mean field), so with zero
      compatibility matrices the layer is the identity on the logits.
    - ``p`` are the *normalised* x, y, z channels (``(x - mean) / std``), which is what the SqueezeSeg release
      feeds its bilateral filter (it normalises in the data pipeline); ``theta_r = 0.015`` is in those units.
    - Only valid pixels exchange messages: a pixel without a return neither sends nor receives (its output
      equals its input); image borders are treated as pixels without a return. The full-turn seam is not wrapped.

Departures from the TensorFlow release, and why:
    - The release returns ``softmax(x) + pairwise`` (``tf.add(unary, pairwise)``) from each iteration, which is
      neither a mean-field update nor the identity at zero compatibility; we subtract the pairwise energy from
      the unary logits as mean field does.
    - The release multiplies the bilateral sum by the separately filtered angular sum
      (``bi_output *= bi_ang_output``); we use the product kernel inside the sum, as the SqueezeSeg paper writes it.
    - The release masks only the bilateral message; we mask both, as the paper asks ("masked by the validity mask").
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from fuseseg.models.row_strips import strips_apply

__all__ = ["CRF_STRIP_ROWS", "RecurrentCRF", "neighbourhood_offsets"]


# Floor of the bilateral kernel's exponent (no denormal floats, see forward()).
_MIN_EXPONENT = -60.0

#: Output rows per strip of :class:`RecurrentCRF` without gradients on the CPU (attribute ``strip_rows``; 0: the
#: whole map at once); measured best on KITTI's 64 x 512 at batch 1 (``benchmarks/test_bench_rgb_crop.py``).
CRF_STRIP_ROWS = 32


def neighbourhood_offsets(kernel_size: tuple[int, int] = (3, 5)) -> list[tuple[int, int]]:
    """The ``(dy, dx)`` offsets of a ``kernel_size`` neighbourhood, row-major, without the centre."""
    kh, kw = kernel_size
    if kh % 2 == 0 or kw % 2 == 0 or kh < 1 or kw < 1:
        raise ValueError(f"kernel_size must be odd and positive in both dimensions. Got {kernel_size}")
    return [
        (dy, dx) for dy in range(-(kh // 2), kh // 2 + 1) for dx in range(-(kw // 2), kw // 2 + 1) if (dy, dx) != (0, 0)
    ]


def _neighbours(x: Tensor, offsets: Sequence[tuple[int, int]], pad: tuple[int, int]) -> Tensor:
    """Stack the neighbour of every pixel at each offset: ``(B, C, H, W) -> (B, K, C, H, W)`` (zero outside)."""
    ph, pw = pad
    H, W = x.shape[-2:]
    padded = F.pad(x, (pw, pw, ph, ph))
    return torch.stack([padded[..., ph + dy : ph + dy + H, pw + dx : pw + dx + W] for dy, dx in offsets], dim=1)


class RecurrentCRF(nn.Module):
    """Recurrent mean-field CRF on range-image logits, masked by the validity mask.

    Args:
        num_classes: number of classes ``C``.
        num_iterations: mean-field iterations (paper: 3).
        kernel_size: ``(rows, columns)`` of the neighbourhood (paper: 3 x 5).
        theta_a: angular bandwidth per class, in pixels (paper: 0.9, 0.9, 0.6, 0.6).
        theta_r: bilateral bandwidth per class on the normalised x, y, z (paper: 0.015, 0.015, 0.01, 0.01).
        angular_coef: the angular compatibility matrix starts as ``(1 - I) * angular_coef`` (paper: 0.02).
        bilateral_coef: the bilateral compatibility matrix starts as ``(1 - I) * bilateral_coef`` (paper: 0.1).

    Without gradients on the CPU the map is refined in strips of :data:`CRF_STRIP_ROWS` rows (``strip_rows``),
    each with the halo rows its iterations read: the same values, with the per-neighbour kernels in cache.

    Shape:
        - logits: ``(B, C, H, W)``
        - xyz: ``(B, 3, H, W)`` normalised x, y, z
        - mask: ``(B, H, W)`` bool
        - Output: ``(B, C, H, W)`` refined logits

    Example:
        >>> crf = RecurrentCRF()
        >>> crf(torch.randn(1, 4, 64, 32), torch.randn(1, 3, 64, 32), torch.ones(1, 64, 32, dtype=torch.bool)).shape
        torch.Size([1, 4, 64, 32])
    """

    def __init__(
        self,
        num_classes: int = 4,
        num_iterations: int = 3,
        kernel_size: tuple[int, int] = (3, 5),
        theta_a: Sequence[float] = (0.9, 0.9, 0.6, 0.6),
        theta_r: Sequence[float] = (0.015, 0.015, 0.01, 0.01),
        angular_coef: float = 0.02,
        bilateral_coef: float = 0.1,
    ) -> None:
        super().__init__()
        if len(theta_a) != num_classes or len(theta_r) != num_classes:
            raise ValueError(
                f"theta_a and theta_r need one value per class ({num_classes}). Got {len(theta_a)} and {len(theta_r)}"
            )
        if num_iterations < 1:
            raise ValueError(f"num_iterations must be >= 1. Got {num_iterations}")
        self.num_classes = num_classes
        self.num_iterations = num_iterations
        self.kernel_size = tuple(kernel_size)
        self.offsets = neighbourhood_offsets(self.kernel_size)
        off = torch.tensor(self.offsets, dtype=torch.float64)  # (K, 2); float64 so .double() loses nothing
        pixel_sq = (off**2).sum(-1)  # (K,) squared pixel distance of each neighbour
        theta_a_t = torch.tensor(theta_a, dtype=torch.float64)
        # (K, C) exponent of the angular term; the bilateral kernel shares it (paper: "the same angular term").
        self.register_buffer("angular_exponent", -pixel_sq[:, None] / (2 * theta_a_t[None, :] ** 2), persistent=False)
        self.register_buffer(
            "inv_two_theta_r_sq", 1.0 / (2 * torch.tensor(theta_r, dtype=torch.float64) ** 2), persistent=False
        )
        off_diag = 1 - torch.eye(num_classes)
        # (C_in, C_out) as the release's 1x1 compatibility convolution [1, 1, C, C].
        self.angular_compatibility = nn.Parameter(off_diag * angular_coef)
        self.bilateral_compatibility = nn.Parameter(off_diag * bilateral_coef)
        self.strip_rows = CRF_STRIP_ROWS

    def kernels(self, xyz: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:
        """The masked angular and bilateral kernel of every pixel and neighbour.

        Args:
            xyz: ``(B, 3, H, W)`` normalised x, y, z.
            mask: ``(B, H, W)`` bool.

        Returns:
            ``(k_angular, k_bilateral)``, each ``(B, K, C, H, W)`` with ``K`` neighbours, zero where the pixel or
            its neighbour is invalid.
        """
        pad = (self.kernel_size[0] // 2, self.kernel_size[1] // 2)
        valid = mask.unsqueeze(1).to(xyz.dtype)  # (B, 1, H, W)
        pair_valid = _neighbours(valid, self.offsets, pad) * valid.unsqueeze(1)  # (B, K, 1, H, W)
        diff_sq = ((xyz.unsqueeze(1) - _neighbours(xyz, self.offsets, pad)) ** 2).sum(2, keepdim=True)  # (B,K,1,H,W)
        ang_exp = self.angular_exponent.to(xyz.dtype)[None, :, :, None, None]  # (1, K, C, 1, 1)
        inv_r = self.inv_two_theta_r_sq.to(xyz.dtype)[None, None, :, None, None]  # (1, 1, C, 1, 1)
        k_angular = torch.exp(ang_exp) * pair_valid
        k_bilateral = torch.exp(ang_exp - diff_sq * inv_r) * pair_valid
        return k_angular, k_bilateral

    def forward(self, logits: Tensor, xyz: Tensor, mask: Tensor) -> Tensor:
        if logits.ndim != 4 or logits.shape[1] != self.num_classes:
            raise ValueError(f"Invalid shape for logits, expected Bx{self.num_classes}xHxW. Got {tuple(logits.shape)}")
        if xyz.shape != (logits.shape[0], 3, *logits.shape[-2:]):
            raise ValueError(
                f"Invalid shape for xyz, expected Bx3x{logits.shape[-2]}x{logits.shape[-1]}. Got {tuple(xyz.shape)}"
            )
        if tuple(mask.shape) != (logits.shape[0], *logits.shape[-2:]):
            raise ValueError(
                f"Invalid shape for mask, expected Bx{logits.shape[-2]}x{logits.shape[-1]}. Got {tuple(mask.shape)}"
            )
        height, rows = int(logits.shape[-2]), self.strip_rows
        if not rows or rows >= height or torch.is_grad_enabled() or not strips_apply(logits):
            return self._refine(logits, xyz, mask)
        # Strips (fuseseg.models.row_strips): each iteration reads one neighbour row further, so a strip refined
        # on its rows and num_iterations * (kernel rows // 2) more on each side is exact on its own rows (the
        # halo rows, which see the strip's edge as a border, are dropped); the (B, K, C, H, W) kernels and
        # messages stay in cache. The same values as the whole map.
        halo = self.num_iterations * (self.kernel_size[0] // 2)
        strips = []
        for start in range(0, height, rows):
            stop = min(start + rows, height)
            lo, hi = max(0, start - halo), min(height, stop + halo)
            refined = self._refine(logits[:, :, lo:hi], xyz[:, :, lo:hi], mask[:, lo:hi])
            strips.append(refined[:, :, start - lo : stop - lo])
        return torch.cat(strips, dim=2)

    def _refine(self, logits: Tensor, xyz: Tensor, mask: Tensor) -> Tensor:
        pad = (self.kernel_size[0] // 2, self.kernel_size[1] // 2)
        dtype = logits.dtype
        valid = mask.unsqueeze(1).to(dtype)  # (B, 1, H, W)
        xyz = xyz.to(dtype)
        # Masking without a (B, K, C, H, W) pair mask: invalid pixels send zero probability (Q is masked at the
        # source, and the zero padding does the same at the borders) and receive nothing (the pairwise term is
        # masked at the receiver). The kernels' values at such pairs then never matter.
        ang_exp = self.angular_exponent.to(dtype)  # (K, C)
        diff_sq = ((xyz.unsqueeze(1) - _neighbours(xyz, self.offsets, pad)) ** 2).sum(2, keepdim=True)  # (B,K,1,H,W)
        inv_r = self.inv_two_theta_r_sq.to(dtype)[None, None, :, None, None]  # (1, 1, C, 1, 1)
        exponent = ang_exp[None, :, :, None, None] - diff_sq * inv_r  # (B, K, C, H, W), once per call
        # The kernel is floored at exp(-60) ~ 9e-27 (instead of reaching 0): below about exp(-87) float32 exp
        # yields denormal numbers, which CPUs compute many times slower than normal ones, and most neighbour
        # pairs across a depth edge land there. The floor is far below float32's resolution of any non-zero message.
        k_bilateral = torch.exp(exponent.clamp_(min=_MIN_EXPONENT))
        # The angular kernel does not depend on the points: a fixed depthwise convolution (C, 1, kh, kw).
        k_angular = ang_exp.new_zeros(self.num_classes, 1, *self.kernel_size)
        for k, (dy, dx) in enumerate(self.offsets):
            # conv2d correlates: output (i, j) reads input (i + dy', j + dx') at kernel tap (pad_h + dy', pad_w + dx').
            k_angular[:, 0, pad[0] + dy, pad[1] + dx] = torch.exp(ang_exp[k])
        # conv2d weights are (out, in, 1, 1): the transpose of the (C_in, C_out) compatibility matrix.
        w_ang = self.angular_compatibility.t()[:, :, None, None].to(dtype)
        w_bil = self.bilateral_compatibility.t()[:, :, None, None].to(dtype)
        out = logits
        for _ in range(self.num_iterations):
            prob = torch.softmax(out, dim=1) * valid  # (B, C, H, W), zero at pixels without a return
            m_ang = F.conv2d(prob, k_angular, padding=pad, groups=self.num_classes)
            m_bil = (k_bilateral * _neighbours(prob, self.offsets, pad)).sum(1)  # (B, C, H, W)
            out = logits - (F.conv2d(m_ang, w_ang) + F.conv2d(m_bil, w_bil)) * valid
        return out
