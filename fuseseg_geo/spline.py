r"""Batched polyharmonic spline interpolation (planar for warps; any dimension works).

.. math::

    f(x) = \sum_i w_i \, \phi(\lVert x - c_i \rVert) + a_0 + \sum_j a_j x_j, \qquad
    \phi(r) = r^k \;(k \text{ odd}), \quad \phi(r) = r^k \log r \;(k \text{ even}),

with the side conditions :math:`\sum_i w_i = 0, \sum_i w_i c_i = 0`. Order 1 (:math:`\phi(r) = r`) is the
FuseSeg warp (docs/paper.md "The feature warp"), order 2 the thin-plate spline of kornia / TF Addons.

Where this departs from kornia's ``get_tps_transform`` / ``warp_points_tps`` (kornia 0.9.2, whose order-2 spline
is the same function: :meth:`PolyharmonicSpline.to_kornia` / :meth:`PolyharmonicSpline.from_kornia` convert), and
why:

- any order, not only the thin-plate kernel, and a ``mask`` of valid centres, so that samples with different
  numbers of correspondences batch together (a masked centre gets an identity row and a zero weight);
- centres and queries are normalised per sample (masked mean, largest radius) before the solve. The interpolant
  is invariant to it (the :math:`r^k \log s` term a rescaling adds is a polynomial the side conditions absorb),
  but in pixel units the order-2 system has a condition number around 1e6;
- the solve runs in float64: without autograd on CPU with the symmetric ``ldl_factor`` / ``ldl_solve`` (half
  LU's flops), otherwise with ``lu_factor`` / ``lu_solve``, batched only for small systems on CPU: torch's
  batched CPU LU (``lu_factor`` and ``linalg.solve``, which kornia calls) calls MKL's ``getrf`` from several
  threads at once, and past ~150 x 150 that fails ("Parameter 6 was incorrect on entry to DLASWP") and can hang
  once ``torch.set_num_threads(n > 1)`` is set (pytorch issues 142815 / 141358). Larger CPU systems are factorised
  one sample at a time, which is also no slower there (tests/geo/test_spline_threads.py runs 1, 2 and 4 threads);
- evaluation runs in query tiles of ``(B, T, N)`` instead of kornia's ``(B, Q, N, 2)`` difference tensor:
  memory stays flat and it is faster; on a feature map's pixel grid (:meth:`PolyharmonicSpline.level_positions`)
  the squared distances are separable, ``dy^2`` per row plus ``dx^2`` per column, one add per kernel entry and
  as exact as explicit differences at any ``N``;
- regularisation adds :math:`\sigma \lambda I` with the sign :math:`\sigma` that makes :math:`\sigma \phi`
  conditionally positive definite, so it smooths for every order (TF Addons adds :math:`+\lambda I`, which
  sharpens order 1, :math:`\phi = r` being conditionally *negative* definite, and turns singular at some
  :math:`\lambda`). :math:`\lambda` acts in the normalised frame, so with :math:`\lambda > 0` the spline depends
  on the normalisation and gradients flow through it (with :math:`\lambda = 0` they are exactly zero and skipped).

Precision: the solve runs in float64 whatever the input; float16 / bfloat16 centres and values are fitted and the
spline stored in float32 (half precision cannot hold pixel positions: bfloat16 steps by 4 px at 1000 px).

Compilation: fit and evaluation trace with ``torch.compile(fullgraph=True, dynamic=True)`` (no host
synchronisation; value checks are skipped while tracing, see :mod:`fuseseg_geo._checks`). ``torch.func.vmap`` over
:meth:`PolyharmonicSpline.fit` is not supported: its value checks read the data (vmap refuses data-dependent control
flow), and without them the saddle-point system is assembled in place (``out=`` writes) in one fresh buffer, which
vmap cannot batch.
The fit is batched already: pass ``(B, N, C)`` and a ``mask`` (:class:`~fuseseg_geo.RigWarp` flattens a camera
dimension that way).

Degenerate but legal input (documented behaviour, tested):

- duplicate valid centres: the first occurrence is kept, later ones are masked out;
- fewer than C + 1 valid centres, or valid centres that do not span the C-dimensional space (collinear in the
  plane): the affine part is not determined; such a sample's spline is marked ``valid = False`` and evaluates to
  zero everywhere.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

from fuseseg_geo._checks import (
    check_finite,
    check_floating,
    check_mask,
    check_same_device,
    check_shape,
    check_size,
    opaque_ops,
)
from fuseseg_geo.frames import feature_pixel_centres

__all__ = ["PolyharmonicSpline", "polyharmonic_kernel"]

QUERY_TILE_ELEMENTS = 1 << 20  # kernel entries per evaluation tile (B * T * N): flat memory, ~2.5x faster than
# one (B, Q, N) block at N = 384 here
MATMUL_DISTANCE_MAX_CENTERS = 128  # see PolyharmonicSpline._radial_fast
BATCHED_LU_MAX_SIZE = 128  # torch's batched CPU LU breaks from n = 151 on; below, batching is faster
_FLATNESS_TOL = 1e-10  # on det(cov) / (trace(cov) / C)^C of the normalised valid centres


def _regularization_sign(order: int) -> float:
    """Sign that makes ``sign * phi`` conditionally positive definite (``phi = r^k`` or ``r^k log r``)."""
    power = (order + 1) // 2 if order % 2 else order // 2 + 1
    return -1.0 if power % 2 else 1.0


def polyharmonic_kernel(squared_distance: Tensor, order: int) -> Tensor:
    r""":math:`\phi(r)` from :math:`r^2`, zero (with a zero gradient) at :math:`r = 0`.

    Negative inputs (round-off of a matrix-product distance) count as zero.

    Args:
        squared_distance: :math:`(*)` squared distances.
        order: the order :math:`k \ge 1`.

    Half-precision input is evaluated in float32 and cast back: the clamp below would leave
    ``sqrt(finfo(float16).tiny) = 0.0078`` at :math:`r = 0` instead of zero.
    """
    if isinstance(order, bool) or not isinstance(order, int) or order < 1:
        raise ValueError(f"order must be an int >= 1, got {order!r}")
    if squared_distance.dtype in (torch.float16, torch.bfloat16):
        return polyharmonic_kernel(squared_distance.float(), order).to(squared_distance.dtype)
    # The clamp keeps sqrt / log finite at r = 0, and its zero gradient there is the right subgradient.
    tiny = torch.finfo(squared_distance.dtype).tiny
    clamped = squared_distance.clamp_min(tiny)
    if order % 2:
        return clamped.sqrt() if order == 1 else clamped.pow(order / 2)
    return 0.5 * clamped.pow(order // 2) * clamped.log()  # r^k log r = 0.5 r^k log r^2


def _polyharmonic_kernel_(squared_distance: Tensor, order: int) -> Tensor:
    """In-place :func:`polyharmonic_kernel`, for evaluation without autograd (saves two full passes)."""
    squared_distance.clamp_min_(torch.finfo(squared_distance.dtype).tiny)
    if order % 2:
        return squared_distance.sqrt_() if order == 1 else squared_distance.pow_(order / 2)
    log = squared_distance.log()
    return squared_distance.pow_(order // 2).mul_(log).mul_(0.5)


def _symmetric_solve(system: Tensor, rhs: Tensor, track: bool) -> Tensor:
    """Solve the symmetric saddle-point system ``(B, n, n)`` for ``(B, n, D)``.

    Without autograd on CPU: Bunch-Kaufman ``L D L^T`` (``ldl_factor`` / ``ldl_solve``, LAPACK ``sytrf``), half
    the flops of LU and stable on symmetric indefinite systems; torch factorises its batch one sample after the
    other, so it has none of the batched LU's threading trouble (B = 8, n = 387, one thread: 1.5x faster than the
    per-sample LU). It factorises ``system`` in place (its transposed view is the column-major layout LAPACK
    works in, and the matrix is symmetric): no copy of the (B, n, n) buffer. With autograd, on other devices and
    while tracing: :func:`_lu_solve`, which leaves ``system`` as it is.
    """
    if not track and system.device.type == "cpu" and not torch.compiler.is_compiling():
        factor = system.mT
        pivots = torch.empty(system.shape[:-1], dtype=torch.int32, device=system.device)
        info = torch.empty(system.shape[:-2], dtype=torch.int32, device=system.device)
        torch.linalg.ldl_factor_ex(factor, check_errors=True, out=(factor, pivots, info))
        return torch.linalg.ldl_solve(factor, pivots, rhs)
    return _lu_solve(system, rhs)


def _lu_solve(system: Tensor, rhs: Tensor) -> Tensor:
    """Solve ``system @ x = rhs`` for ``(B, n, n)`` / ``(B, n, D)`` without torch's batched CPU LU past its limit.

    See the module docstring: above :data:`BATCHED_LU_MAX_SIZE` a CPU batch is factorised sample by sample (one
    unbatched LAPACK call each, which MKL threads safely); CUDA and small systems keep the batched call.
    """
    if system.device.type != "cpu" or system.shape[-1] <= BATCHED_LU_MAX_SIZE or system.shape[0] <= 1:
        lu, pivots = torch.linalg.lu_factor(system)
        return torch.linalg.lu_solve(lu, pivots, rhs)
    rows = []
    for sample_system, sample_rhs in zip(system.unbind(0), rhs.unbind(0)):
        lu, pivots = torch.linalg.lu_factor(sample_system)
        rows.append(torch.linalg.lu_solve(lu, pivots, sample_rhs))
    return torch.stack(rows)


def _storage_dtype(dtype: torch.dtype) -> torch.dtype:
    """The dtype a spline of ``dtype`` input is stored and evaluated in: float32 for half precision."""
    return torch.float32 if dtype in (torch.float16, torch.bfloat16) else dtype


def _pairwise_squared(a: Tensor, b: Tensor) -> Tensor:
    """``(B, P, Q)`` squared distances from explicit differences (no |a|^2 + |b|^2 - 2ab cancellation).

    One coordinate at a time from contiguous columns: broadcasting the strided ``a[..., dim]`` directly runs
    torch's non-vectorised strided loop, several times slower on ``(8, 384, 384)``.
    """
    out = None
    for a_col, b_col in zip(a.unbind(-1), b.unbind(-1)):
        diff = a_col.contiguous()[:, :, None] - b_col.contiguous()[:, None, :]
        out = diff * diff if out is None else out + diff * diff
    assert out is not None
    return out


@torch.library.custom_op("fuseseg_geo::polyharmonic_lattice", mutates_args=())
def _lattice_op(
    centers: Tensor, weights: Tensor, affine: Tensor, offset: Tensor, scale: Tensor, grid: Tensor, order: int
) -> Tensor:
    """:meth:`PolyharmonicSpline._evaluate_lattice` as an opaque op for ``torch.compile`` (no autograd): inductor
    fuses the traced evaluation into one loop over ``(B, Q, N)`` that takes no advantage of the grid (one add per
    kernel entry here) and runs slower than the eager tiles, so a compiled graph calls them instead."""
    return PolyharmonicSpline(centers, weights, affine, offset, scale, order=order)._evaluate_lattice(grid)


@_lattice_op.register_fake
def _(centers: Tensor, weights: Tensor, affine: Tensor, offset: Tensor, scale: Tensor, grid: Tensor, order: int):
    return weights.new_empty(centers.shape[0], weights.shape[-1], grid.shape[0] * grid.shape[1])


class PolyharmonicSpline:
    r"""A fitted polyharmonic spline :math:`\mathbb{R}^C \to \mathbb{R}^D` per batch sample (C = 2 for warps).

    Build one with :meth:`fit` (or :meth:`from_kornia`); the constructor takes the fitted state as plain tensors so
    that a fit made outside an exported graph can be fed into it (ONNX has no linear solve): :meth:`to_tensors` /
    :meth:`from_tensors` are that layout.

    Args:
        centers: :math:`(B, N, C)` centres in the caller's frame.
        weights: :math:`(B, N, D)` kernel weights (zero for masked centres).
        affine: :math:`(B, C + 1, D)` coefficients of ``[1, x_1, ..., x_C]`` in the normalised frame.
        offset: :math:`(B, 1, C)` normalisation offset, ``x_normalised = (x - offset) / scale``.
        scale: :math:`(B, 1, 1)` normalisation scale.
        order: the order :math:`k`.
        valid: :math:`(B,)` bool, false for samples whose fit was degenerate (they evaluate to zero).
    """

    #: The fitted state in the order of :meth:`to_tensors` / :meth:`from_tensors`.
    TENSOR_NAMES: tuple[str, ...] = ("centers", "weights", "affine", "offset", "scale", "valid")

    def __init__(
        self,
        centers: Tensor,
        weights: Tensor,
        affine: Tensor,
        offset: Tensor,
        scale: Tensor,
        order: int = 1,
        valid: Tensor | None = None,
    ) -> None:
        self.centers = centers
        self.weights = weights
        self.affine = affine
        self.offset = offset
        self.scale = scale
        self.order = int(order)
        self.valid = (
            valid if valid is not None else torch.ones(centers.shape[0], dtype=torch.bool, device=centers.device)
        )
        self._levels: dict[tuple[tuple[int, int], tuple[int, int], bool], Tensor] = {}

    @property
    def num_centers(self) -> int:
        return int(self.centers.shape[1])

    @property
    def device(self) -> torch.device:
        return self.weights.device

    @property
    def dtype(self) -> torch.dtype:
        """The dtype the spline evaluates in (of its weights)."""
        return self.weights.dtype

    def __repr__(self) -> str:
        batch, num, _ = self.centers.shape
        return f"PolyharmonicSpline(order={self.order}, batch={batch}, centers={num}, dims={self.weights.shape[-1]})"

    # -- the exchanged layouts ---------------------------------------------------------------------------------

    def to_tensors(self) -> tuple[Tensor, ...]:
        """The fitted state as tensors, in the order of :data:`TENSOR_NAMES` (``valid`` is ``(B,)`` bool).

        Example:
            >>> c = torch.tensor([[[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]])
            >>> spline = PolyharmonicSpline.fit(c, 2 * c)
            >>> [tuple(t.shape) for t in spline.to_tensors()]
            [(1, 3, 2), (1, 3, 2), (1, 3, 2), (1, 1, 2), (1, 1, 1), (1,)]
        """
        return (self.centers, self.weights, self.affine, self.offset, self.scale, self.valid)

    @classmethod
    def from_tensors(
        cls,
        centers: Tensor,
        weights: Tensor,
        affine: Tensor,
        offset: Tensor,
        scale: Tensor,
        valid: Tensor | None = None,
        *,
        order: int,
    ) -> PolyharmonicSpline:
        """The spline of :meth:`to_tensors`' tensors (``order`` is not a tensor: the caller keeps it).

        Traceable: only shapes are checked, so an exported graph can rebuild the spline from its inputs.
        """
        batch = centers.shape[0]
        check_shape(centers, "centers", (batch, "N", "C"))
        check_shape(weights, "weights", (batch, centers.shape[1], "D"))
        check_shape(affine, "affine", (batch, centers.shape[2] + 1, weights.shape[2]))
        check_shape(offset, "offset", (batch, 1, centers.shape[2]))
        check_shape(scale, "scale", (batch, 1, 1))
        if valid is not None:
            check_shape(valid, "valid", (batch,))
        return PolyharmonicSpline(centers, weights, affine, offset, scale, order=order, valid=valid)

    def to_kornia(self) -> tuple[Tensor, Tensor, Tensor]:
        r"""``(kernel_centers, kernel_weights, affine_weights)`` of kornia's thin-plate spline, in the caller's frame.

        ``kornia.geometry.transform.warp_points_tps(q, *spline.to_kornia())`` equals ``spline(q)`` (kornia >= 0.9.2).
        The normalisation is folded into the weights exactly: with :math:`\hat x = (x - o) / s`,
        :math:`U(r / s) = U(r) / s^2 - r^2 \log s / s^2`, and :math:`\sum_i w_i r_i^2 = \sum_i w_i |c_i - o|^2` is a
        constant by the side conditions, so kernel weights :math:`w / s^2`, matrix :math:`A / s` and translation
        :math:`a_0 - o A / s - \log s / s^2 \sum_i w_i |c_i - o|^2`. Masked centres (zero weight) are moved to the
        offset, so NaN padding stays out of kornia's sums; invalid samples get zero weights (kornia evaluates them
        to zero, as this spline does).

        Returns:
            ``(B, N, 2)`` kernel centres, ``(B, N, 2)`` kernel weights, ``(B, 3, 2)`` affine weights (rows: the
            translation, then the matrix that multiplies a point as ``p @ A``).

        Raises:
            ValueError: for an order other than 2 (kornia has only the thin-plate kernel :math:`r^2 \log r`), or a
                spline that is not planar.

        Example:
            >>> from kornia.geometry.transform import warp_points_tps
            >>> c = torch.tensor([[[0.0, 0.0], [9.0, 0.0], [0.0, 9.0], [9.0, 9.0], [4.0, 5.0]]])
            >>> spline = PolyharmonicSpline.fit(c, c.flip(-1) * 3, order=2)
            >>> q = torch.tensor([[[2.0, 7.0]]])
            >>> torch.allclose(warp_points_tps(q, *spline.to_kornia()), spline(q), atol=1e-3)
            True
        """
        if self.order != 2:
            raise ValueError(
                f"to_kornia needs an order-2 spline (kornia's thin-plate kernel r^2 log r); this one has order "
                f"{self.order}, which kornia cannot represent"
            )
        if self.centers.shape[-1] != 2:
            raise ValueError(f"to_kornia needs a planar spline (centers (B, N, 2)), got {tuple(self.centers.shape)}")
        scale = self.scale  # (B, 1, 1)
        used = self.weights.ne(0).any(-1, keepdim=True)  # (B, N, 1): masked and dropped centres carry zero weight
        centred = torch.where(used, self.centers - self.offset, 0.0)
        keep = self.valid[:, None, None].to(self.weights.dtype)
        weights = self.weights * keep
        linear = self.affine[:, 1:] * keep / scale  # (B, 2, 2)
        constant = (weights * centred.square().sum(-1, keepdim=True)).sum(1, keepdim=True)  # (B, 1, 2)
        translation = self.affine[:, :1] * keep - self.offset @ linear - scale.log() / scale.square() * constant
        return centred + self.offset, weights / scale.square(), torch.cat([translation, linear], 1)

    @classmethod
    def from_kornia(cls, kernel_centers: Tensor, kernel_weights: Tensor, affine_weights: Tensor) -> PolyharmonicSpline:
        r"""The order-2 spline of kornia's ``get_tps_transform`` weights (kornia >= 0.9.2), so that a kornia fit
        warps features through :class:`~fuseseg_geo.SplineWarp`.

        The inverse of :meth:`to_kornia`: the state is re-expressed in the normalised frame of the centres (mean,
        largest radius), which evaluates in float32 more accurately than kornia's pixel-unit kernels.

        Args:
            kernel_centers: :math:`(B, N, 2)` the kernel centres (the first argument of ``get_tps_transform``).
            kernel_weights: :math:`(B, N, 2)` kernel weights.
            affine_weights: :math:`(B, 3, 2)` affine weights (translation, then ``A`` of ``p @ A``).

        Example:
            >>> from kornia.geometry.transform import get_tps_transform
            >>> import warnings
            >>> c = torch.tensor([[[0.0, 0.0], [9.0, 0.0], [0.0, 9.0], [9.0, 9.0], [4.0, 5.0]]])
            >>> with warnings.catch_warnings():
            ...     warnings.simplefilter("ignore", FutureWarning)  # kornia 0.9.2's notice on its centres
            ...     kw, aw = get_tps_transform(c, 2 * c)
            >>> spline = PolyharmonicSpline.from_kornia(c, kw, aw)
            >>> spline(torch.tensor([[[1.0, 2.0]]])).round(decimals=3).tolist()
            [[[2.0, 4.0]]]
        """
        check_shape(kernel_centers, "kernel_centers", ("B", "N", 2))
        check_floating(kernel_centers, "kernel_centers")
        check_shape(kernel_weights, "kernel_weights", tuple(kernel_centers.shape))
        check_shape(affine_weights, "affine_weights", (kernel_centers.shape[0], 3, 2))
        for name, tensor in (("kernel_weights", kernel_weights), ("affine_weights", affine_weights)):
            if tensor.dtype != kernel_centers.dtype:
                raise TypeError(
                    f"{name} must have the dtype of kernel_centers ({kernel_centers.dtype}), got {tensor.dtype}"
                )
        check_same_device(
            {"kernel_centers": kernel_centers, "kernel_weights": kernel_weights, "affine_weights": affine_weights}
        )
        offset = kernel_centers.mean(1, keepdim=True)
        radius = (kernel_centers - offset).norm(dim=-1).amax(1).reshape(-1, 1, 1)
        scale = torch.where(radius > 0, radius, torch.ones_like(radius))
        weights = kernel_weights * scale.square()
        linear = affine_weights[:, 1:] * scale
        constant = (kernel_weights * (kernel_centers - offset).square().sum(-1, keepdim=True)).sum(1, keepdim=True)
        translation = affine_weights[:, :1] + offset @ affine_weights[:, 1:] + scale.log() * constant
        return cls(kernel_centers, weights, torch.cat([translation, linear], 1), offset, scale, order=2)

    # -- moving a fitted spline ----------------------------------------------------------------------------------

    def _replace(self, convert: Callable[[Tensor], Tensor]) -> PolyharmonicSpline:
        """A plain spline of the converted tensors (subclasses keep their extra state)."""
        centers, weights, affine, offset, scale, valid = (convert(t) for t in self.to_tensors())
        return PolyharmonicSpline(centers, weights, affine, offset, scale, order=self.order, valid=valid)

    def to(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> PolyharmonicSpline:
        """The spline on another device and / or in another floating dtype (``valid`` stays bool); a new object.

        Example:
            >>> c = torch.tensor([[[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]])
            >>> PolyharmonicSpline.fit(c, c).to(dtype=torch.float64).weights.dtype
            torch.float64
        """
        if dtype is not None and not dtype.is_floating_point:
            raise TypeError(f"dtype must be a floating dtype, got {dtype}")

        def convert(t: Tensor) -> Tensor:
            return t.to(device=device, dtype=dtype if t.is_floating_point() else None)

        return self._replace(convert)

    def detach(self) -> PolyharmonicSpline:
        """The spline without autograd history (shares the tensors' storage); a new object."""
        return self._replace(Tensor.detach)

    # -- fitting --------------------------------------------------------------------------------------------------

    @classmethod
    def fit(
        cls,
        centers: Tensor,
        values: Tensor,
        order: int = 1,
        regularization: float = 0.0,
        mask: Tensor | None = None,
        normalize: bool = True,
    ) -> PolyharmonicSpline:
        r"""Fit the spline that interpolates ``values`` at ``centers``.

        Args:
            centers: :math:`(B, N, C)` float centres, :math:`(B, N, 2)` for warps.
            values: :math:`(B, N, D)` values at the centres, same dtype and device.
            order: kernel order :math:`k \ge 1`; 1 is FuseSeg's :math:`\phi(r) = r`, 2 the thin-plate spline.
            regularization: :math:`\lambda \ge 0`; 0 interpolates exactly, larger values smooth.
            mask: :math:`(B, N)` bool, false for centres to ignore (padding). A masked centre does not change
                the result: the fit equals the fit on the valid subset.
            normalize: solve in the normalised frame (see the module docstring). The interpolant does not
                change; ``regularization`` acts in the normalised frame when true, in the caller's when false.

        Returns:
            the fitted :class:`PolyharmonicSpline`, differentiable with respect to ``centers`` and ``values``; in
            float32 for float16 / bfloat16 input, else in the input's dtype.

        Example:
            >>> c = torch.tensor([[[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [1.0, 1.0]]])
            >>> v = torch.tensor([[[0.0], [1.0], [1.0], [3.0]]])
            >>> spline = PolyharmonicSpline.fit(c, v)
            >>> torch.allclose(spline(c), v, atol=1e-5)
            True
        """
        check_shape(centers, "centers", ("B", "N", None))
        check_floating(centers, "centers")
        if not isinstance(values, Tensor) or values.ndim != 3 or values.shape[:2] != centers.shape[:2]:
            got = tuple(values.shape) if isinstance(values, Tensor) else type(values).__name__
            raise ValueError(f"Invalid shape for values, expected {tuple(centers.shape[:2])}xD. Got {got}")
        if values.dtype != centers.dtype:
            raise TypeError(f"values must have the dtype of centers ({centers.dtype}), got {values.dtype}")
        check_same_device({"centers": centers, "values": values})
        if not isinstance(order, int) or isinstance(order, bool) or order < 1:
            raise ValueError(f"order must be an int >= 1, got {order!r}")
        if not (float(regularization) >= 0.0):
            raise ValueError(f"regularization must be >= 0, got {regularization!r}")
        batch, num, dims = values.shape
        space = centers.shape[-1]
        valid = check_mask(mask, "mask", (batch, num), centers.device)
        check_finite(centers, "centers", valid)
        check_finite(values, "values", valid)

        out_dtype = _storage_dtype(centers.dtype)
        work = torch.float64  # see the module docstring: the solve is cheap and float32 costs accuracy here
        zero = torch.zeros((), dtype=centers.dtype, device=centers.device)
        c = torch.where(valid[..., None], centers, zero).to(work)
        v = torch.where(valid[..., None], values, zero).to(work)
        track = torch.is_grad_enabled() and (centers.requires_grad or values.requires_grad)

        # The saddle-point system [[K + sigma lambda I, P], [P^T, 0]] is built in one buffer: on CPU each fresh
        # (B, N, N) float64 temporary costs page faults on the scale of the factorisation. Without autograd in
        # eager mode the squared distances are written into the buffer's kernel block and turned into the kernel
        # in place (rounded as _pairwise_squared's).
        size = num + space + 1
        in_place = not track and not torch.compiler.is_compiling()  # a traced graph does not take out= views
        # Eager on CPU a host read is free: it skips work that has nothing to do (traced, it would break the graph;
        # on an accelerator it would synchronise).
        host_reads = not torch.compiler.is_compiling() and c.device.type == "cpu"
        system = torch.empty(batch, size, size, dtype=work, device=c.device) if in_place else None
        # Later duplicates of a valid centre are dropped: identical rows would make the system singular.
        with torch.no_grad():
            if system is not None:
                squared = system[:, :num, :num]
                scratch = None
                for column in c.unbind(-1):
                    column = column.contiguous()
                    if scratch is None:
                        torch.sub(column[:, :, None], column[:, None, :], out=squared).mul_(squared)
                        scratch = squared.new_empty(num, num) if space > 1 else None
                        continue
                    # one sample at a time through an (N, N) scratch: a fresh (B, N, N) one costs page faults
                    for sample, sample_squared in zip(column, squared):
                        torch.sub(sample[:, None], sample[None, :], out=scratch)
                        sample_squared.add_(scratch.mul_(scratch))
                if squared.numel() == 0 or space == 0:
                    squared.zero_()
            else:
                squared = _pairwise_squared(c, c)
            # In eager mode on CPU one host read skips the rest where no two centres coincide (the usual case;
            # masked centres sit at the origin together, so a masked batch takes the full test): the smallest
            # off-diagonal squared distance, one pass where counting the zeros takes two. The diagonal is
            # overwritten with the regularisation below.
            if in_place and host_reads:
                squared.diagonal(dim1=1, dim2=2).fill_(float("inf"))
                distinct = squared.numel() == 0 or bool(squared.amin() > 0)
            else:
                distinct = False
            if not distinct:
                earlier = torch.ones(num, num, dtype=torch.bool, device=c.device).tril_(-1)
                valid = valid & ~((squared == 0) & earlier & valid[:, None, :]).any(-1)
        count = valid.sum(1).clamp_min(1).to(work)  # (B,)
        weight = valid.to(work)[..., None]
        # The interpolant depends on the normalisation only through the regularisation (which acts in the
        # normalised frame): without it offset and scale stay out of the autograd graph, their gradient being zero.
        frame = c if regularization > 0 else c.detach()
        if normalize:
            offset = (frame * weight).sum(1, keepdim=True) / count[:, None, None]  # (B, 1, C)
            distance = (frame - offset).norm(dim=-1) * valid
            radius = (distance.amax(1) if num else distance.new_zeros(batch)).reshape(batch, 1, 1)  # amax refuses N = 0
            scale = torch.where(radius > 0, radius, torch.ones_like(radius))
        else:
            offset = c.new_zeros(batch, 1, space)
            scale = c.new_ones(batch, 1, 1)
        with torch.no_grad():
            centred = (c - offset) / scale * weight
            cov = centred.transpose(1, 2) @ centred / count[:, None, None]
            # Scale-free flatness test: det / (trace / C)^C is 1 for an isotropic cloud, 0 for a flat one.
            trace = cov.diagonal(dim1=1, dim2=2).sum(-1) / space
            spans = torch.linalg.det(cov) > _FLATNESS_TOL * trace.pow(space)
            sample_ok = (valid.sum(1) >= space + 1) & spans
        normalised = (c - offset) / scale

        diagonal = torch.where(valid, _regularization_sign(order) * float(regularization), 1.0).to(work)
        if system is None:
            system = torch.zeros(batch, size, size, dtype=work, device=c.device)
        else:
            system[:, num:, num:] = 0.0
        if track:
            kernel = polyharmonic_kernel(_pairwise_squared(normalised, normalised), order)
            pair = valid[:, :, None] & valid[:, None, :]
            system[:, :num, :num] = torch.where(pair, kernel, 0.0) + torch.diag_embed(diagonal)
        else:
            # the rows, then the columns of the masked centres: two broadcast fills, no (B, N, N) mask
            squared.div_(scale.square())
            # explicit differences are never negative: order 1 needs no clamp before the square root
            kernel = squared.sqrt_() if order == 1 else _polyharmonic_kernel_(squared, order)
            if not (host_reads and bool(valid.all())):  # skipped when every centre is valid
                kernel.masked_fill_(~valid[:, :, None], 0.0).masked_fill_(~valid[:, None, :], 0.0)
            kernel.diagonal(dim1=1, dim2=2).copy_(diagonal)  # phi(0) = 0, so this adds sigma * lambda
            if not in_place:
                system[:, :num, :num] = kernel
        system[:, :num, num] = weight[..., 0]
        system[:, :num, num + 1 :] = normalised * weight
        system[:, num:, :num] = system[:, :num, num:].transpose(1, 2)
        rhs = torch.cat([v * weight, torch.zeros(batch, space + 1, dims, dtype=work, device=c.device)], 1)
        # A degenerate sample solves the identity system for zeros: traced or on an accelerator one select over
        # the systems, without a data-dependent branch; eager on CPU only the degenerate ones are overwritten.
        eye = torch.eye(num + space + 1, dtype=work, device=c.device)
        if not host_reads:
            system = torch.where(sample_ok[:, None, None], system, eye)
            rhs = torch.where(sample_ok[:, None, None], rhs, 0.0)
        else:
            degenerate = ~sample_ok
            if bool(degenerate.any()):
                system[degenerate] = eye
                rhs[degenerate] = 0.0

        solution = _symmetric_solve(system, rhs, track)
        return cls(
            centers=centers if centers.dtype == out_dtype else centers.to(out_dtype),
            weights=solution[:, :num].to(out_dtype),
            affine=solution[:, num:].to(out_dtype),
            offset=offset.to(out_dtype),
            scale=scale.to(out_dtype),
            order=order,
            valid=sample_ok,
        )

    # -- evaluation -----------------------------------------------------------------------------------------------

    def __call__(self, queries: Tensor) -> Tensor:
        r"""Evaluate at ``queries``.

        Args:
            queries: :math:`(B, Q, C)` points, dtype and device of the spline (float16 / bfloat16 queries of a
                float32 spline are upcast).

        Returns:
            :math:`(B, Q, D)` values; zero for samples with ``valid == False``.
        """
        return self._evaluate(queries)

    def positions(self, query_xy: Tensor) -> Tensor:
        """Source-frame positions ``(B, Q, 2)`` the warp assigns to target-frame points ``(B, Q, 2)``: the spline."""
        return self._evaluate(query_xy, "query_xy")

    def level_positions(self, level_size: tuple[int, int], frame_size: tuple[int, int]) -> Tensor:
        """Source positions ``(B, h * w, 2)`` of the pixel centres of a target feature map, row-major.

        Args:
            level_size: ``(h, w)`` of the target feature map.
            frame_size: ``(H, W)`` of the target frame it covers (FuseSeg: ``(64, 512)``).

        Evaluated once per distinct ``(level_size, frame_size)`` (and autograd mode) and cached on the field:
        the feature maps of one forward pass that share a size share the work. The result is shared, so do not
        modify it in place; the field's tensors are not expected to change after the fit.
        """
        level_size = check_size(level_size, "level_size")
        frame_size = check_size(frame_size, "frame_size")
        if torch.compiler.is_compiling():  # a traced graph reuses equal subexpressions itself
            return self._level_positions(level_size, frame_size)
        key = (level_size, frame_size, torch.is_grad_enabled())
        if key not in self._levels:
            self._levels[key] = self._level_positions(level_size, frame_size)
        return self._levels[key]

    def _level_positions(self, level_size: tuple[int, int], frame_size: tuple[int, int]) -> Tensor:
        queries = feature_pixel_centres(level_size, frame_size, self.device, self.dtype)
        if self.centers.shape[-1] == 2 and not self._tracks_gradients():
            grid = queries.view(*level_size, 2)
            if not torch.compiler.is_compiling():
                return self._evaluate_lattice(grid).transpose(1, 2)
            if opaque_ops():  # an exported graph keeps plain ops
                tensors = (self.centers, self.weights, self.affine, self.offset, self.scale)
                return _lattice_op(*tensors, grid, self.order).transpose(1, 2)
        return self._evaluate(queries.expand(self.centers.shape[0], -1, -1))

    def _tracks_gradients(self, *extra: Tensor) -> bool:
        return torch.is_grad_enabled() and any(
            t.requires_grad for t in (*extra, self.centers, self.weights, self.affine, self.offset, self.scale)
        )

    def _evaluate_lattice(self, grid: Tensor) -> Tensor:
        """The planar spline on a regular grid of queries ``(h, w, 2)`` (rows share y, columns x), without
        autograd, as ``(B, D, h * w)`` (contiguous; :meth:`_level_positions` returns its transposed view).

        A squared distance is the ``dy^2`` of its row plus the ``dx^2`` of its column, so each kernel entry costs
        one add where explicit differences cost two subtractions, two products and an add, and it is exact as they
        are (each square rounded once, then one add; no ``|q|^2 - 2 q c + |c|^2`` cancellation, at any ``N``). The
        ``(B, rows, cols, N)`` tiles of :data:`QUERY_TILE_ELEMENTS` reuse one buffer.
        """
        batch, num, _ = self.centers.shape
        height, width = grid.shape[:2]
        dims = self.weights.shape[-1]
        centers = self._normalised_centers()
        # The normalised grid coordinates per sample, the values _evaluate's (q - offset) / scale gives them.
        xs = (grid[0, :, 0][None] - self.offset[:, :, 0]) / self.scale[:, :, 0]  # (B, w)
        ys = (grid[:, 0, 1][None] - self.offset[:, :, 1]) / self.scale[:, :, 0]  # (B, h)
        centers_x, centers_y = (c.contiguous() for c in centers.unbind(-1))  # (B, N) each
        dx2 = (xs[:, :, None] - centers_x[:, None, :]).square_()  # (B, w, N)
        dy2 = (ys[:, :, None] - centers_y[:, None, :]).square_()  # (B, h, N)
        per_row = max(batch * width * num, 1)  # empty batches and splines still take one (empty) tile
        cols = width if per_row <= QUERY_TILE_ELEMENTS else max(1, QUERY_TILE_ELEMENTS // max(batch * num, 1))
        rows = max(1, QUERY_TILE_ELEMENTS // per_row) if cols == width else 1
        rows = min(rows, height)
        storage = xs.new_empty(batch * rows * cols * num)
        weights_t = self.weights.transpose(1, 2)  # (B, D, N): the wide (D, T) product beats (T, D) for D = 2
        out = xs.new_empty(batch, dims, height, width)
        flat = out.view(batch, dims, height * width)
        for top in range(0, height, rows):
            bottom = min(top + rows, height)
            for left in range(0, width, cols):
                right = min(left + cols, width)
                block = storage[: batch * (bottom - top) * (right - left) * num]
                block = block.view(batch, bottom - top, right - left, num)
                torch.add(dy2[:, top:bottom, None], dx2[:, None, left:right], out=block)
                # a sum of squares is never negative: no clamp before the square root
                kernel = block.sqrt_() if self.order == 1 else _polyharmonic_kernel_(block, self.order)
                kernel = kernel.view(batch, (bottom - top) * (right - left), num).transpose(1, 2)
                if right - left == width:
                    torch.bmm(weights_t, kernel, out=flat[:, :, top * width : bottom * width])
                else:
                    out[:, :, top:bottom, left:right] = torch.bmm(weights_t, kernel).view(
                        batch, dims, bottom - top, right - left
                    )
        # The affine part in place, in _evaluate's order: constant, then x, then y.
        affine = self.affine[..., None, None]  # (B, 3, D, 1, 1)
        out.add_(affine[:, 0]).addcmul_(xs[:, None, None, :], affine[:, 1]).addcmul_(ys[:, None, :, None], affine[:, 2])
        return flat

    def _normalised_centers(self) -> Tensor:
        """The centres ``(B, N, C)`` in the normalised frame, non-finite (masked padding) ones at the origin.

        Masked centres carry zero weight, but their coordinates may be NaN padding. They are replaced before the
        arithmetic: cleaning the normalised result instead (``nan_to_num``) would leave the NaN in the graph, and
        its zero gradient times NaN reaches ``offset`` / ``scale``, which carry gradients under regularisation.
        """
        centers = torch.where(torch.isfinite(self.centers), self.centers, self.offset)
        return (centers - self.offset) / self.scale

    def _evaluate(self, queries: Tensor, name: str = "queries") -> Tensor:
        """The spline at ``queries`` (:meth:`__call__`; subclasses that redefine calling keep this)."""
        check_shape(queries, name, (self.centers.shape[0], "Q", self.centers.shape[-1]))
        if queries.dtype != self.weights.dtype:
            if _storage_dtype(queries.dtype) != self.weights.dtype:
                raise TypeError(f"{name} must have dtype {self.weights.dtype}, got {queries.dtype}")
            queries = queries.to(self.weights.dtype)
        if queries.device != self.weights.device:
            raise ValueError(f"{name} is on {queries.device}, the spline on {self.weights.device}")
        centers = self._normalised_centers()
        normalised = (queries - self.offset) / self.scale
        track = self._tracks_gradients(queries)
        if track or centers.dtype == torch.float64:
            radial = self._radial_reference(normalised, centers)
        elif torch.compiler.is_compiling():
            radial = self._radial_traceable(normalised, centers)
        else:
            radial = self._radial_fast(normalised, centers)
        affine = self.affine
        if track:
            return radial + affine[:, :1] + normalised @ affine[:, 1:]
        if torch.compiler.is_compiling():  # the in-place sum below, out of place
            radial = radial + affine[:, :1]
            for dim in range(normalised.shape[-1]):
                radial = torch.addcmul(radial, normalised[..., dim : dim + 1], affine[:, dim + 1 : dim + 2])
            return radial
        # In place on the radial part, one coordinate at a time: every fresh (B, Q, D) temporary costs page faults
        # on CPU, and a K = C matrix product is slow in CPU BLAS for C = 2.
        radial.add_(affine[:, :1])
        for dim in range(normalised.shape[-1]):
            radial.addcmul_(normalised[..., dim : dim + 1], affine[:, dim + 1 : dim + 2])
        return radial

    def _tile(self, batch: int, num_queries: int) -> int:
        if torch.compiler.is_compiling():  # one block: the compiler fuses it, and a symbolic count has no tiles
            return num_queries
        return max(1, min(num_queries, QUERY_TILE_ELEMENTS // max(1, batch * self.num_centers)))

    def _radial_reference(self, normalised: Tensor, centers: Tensor) -> Tensor:
        """Kernel part from explicit differences, differentiable: the float64 and autograd path."""
        batch, num_queries = normalised.shape[:2]
        tile = self._tile(batch, num_queries)
        blocks = [
            polyharmonic_kernel(_pairwise_squared(normalised[:, start : start + tile], centers), self.order)
            @ self.weights
            for start in range(0, num_queries, tile)
        ]
        if not blocks:
            return normalised.new_zeros(batch, 0, self.weights.shape[-1])
        return torch.cat(blocks, 1) if len(blocks) > 1 else blocks[0]

    def _radial_traceable(self, normalised: Tensor, centers: Tensor) -> Tensor:
        """The kernel part as one out-of-place expression, for graphs that ``torch.compile`` / ``torch.export``
        trace, without the reused buffers and ``out=`` views, which a compiler fuses away and which break its
        graph. Squared distances from explicit differences at every ``N``: the rounding of the grid evaluation
        (:meth:`_evaluate_lattice`, each square rounded once, then one add), so an exported model's level
        positions match eager's to float rounding."""
        squared = _pairwise_squared(normalised, centers)
        kernel = polyharmonic_kernel(squared, self.order)
        return torch.bmm(self.weights.transpose(1, 2), kernel.transpose(1, 2)).transpose(1, 2)

    def _radial_fast(self, normalised: Tensor, centers: Tensor) -> Tensor:
        """Kernel part without autograd, in reused tile buffers; ``(B, Q, D)`` (a transposed view)."""
        batch, num_queries = normalised.shape[:2]
        tile = self._tile(batch, num_queries)
        buffer = normalised.new_empty(batch, min(tile, num_queries), self.num_centers)
        # Up to MATMUL_DISTANCE_MAX_CENTERS centres, squared distances come from one product of augmented
        # coordinates, [q, |q|^2, 1] . [-2c, 1, |c|^2], 2.2x faster than explicit differences. Its float32
        # round-off (~1e-7 in r^2 in the normalised frame) is amplified by the weights, which grow with N: on the
        # real KITTI frames it moves order-1 warps by < 0.01 px at N = 48 but 0.022 px at N = 384, so larger N
        # take explicit differences (0.004 px there; tests/geo/test_spline.py).
        use_matmul = self.num_centers <= MATMUL_DISTANCE_MAX_CENTERS
        space = centers.shape[-1]
        if use_matmul:
            centers_aug = torch.cat(
                [-2.0 * centers, torch.ones_like(centers[..., :1]), centers.square().sum(-1, keepdim=True)], -1
            ).transpose(1, 2)
            query_aug = normalised.new_empty(batch, num_queries, space + 2)
            query_aug[..., :space] = normalised
            torch.sum(normalised.square(), -1, out=query_aug[..., space])
            query_aug[..., space + 1] = 1.0
        else:
            centers_cols = [v.contiguous()[:, None, :] for v in centers.unbind(-1)]
            queries_cols = [v.contiguous()[:, :, None] for v in normalised.unbind(-1)]
            scratch = torch.empty_like(buffer)
        weights_t = self.weights.transpose(1, 2)  # (B, D, N): the wide (D, T) product beats (T, D) for D = 2
        radial = normalised.new_empty(batch, self.weights.shape[-1], num_queries)
        for start in range(0, num_queries, tile):
            stop = min(start + tile, num_queries)
            squared = buffer[:, : stop - start]
            if use_matmul:
                torch.bmm(query_aug[:, start:stop], centers_aug, out=squared)
            else:
                torch.sub(queries_cols[0][:, start:stop], centers_cols[0], out=squared).square_()
                for query_col, center_col in zip(queries_cols[1:], centers_cols[1:]):
                    diff = torch.sub(query_col[:, start:stop], center_col, out=scratch[:, : stop - start])
                    squared.addcmul_(diff, diff)
            kernel = _polyharmonic_kernel_(squared, self.order)
            torch.bmm(weights_t, kernel.transpose(1, 2), out=radial[:, :, start:stop])
        return radial.transpose(1, 2)
