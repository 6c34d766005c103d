"""The array operations of the plant's hot path, for torch tensors and for NumPy arrays.

The stacked dynamics (:mod:`hcdrnn.plant.kinematics`, :mod:`hcdrnn.plant.dynamics`) are written
against the namespace :func:`ops_of` picks for their operands. Torch spends a few microseconds on
every call, NumPy under one, and a batch of a few dozen poses costs a dynamics call some 400 of them;
so a forward or inverse dynamics call that needs no autograd runs on NumPy views of its tensors
(:func:`numpy_ready`): its rows in the arrangement of :mod:`hcdrnn.plant.numpy_path`, which takes from
here what must round as torch rounds (:class:`_NumpyOps`); the stacked code itself runs on torch.

Both paths give the same bits. NumPy computes only what rounds the same everywhere: +, −, × and
÷ element by element (IEEE 754 rounds each correctly), copies and views, and sums of fewer than 8
terms in a fixed order (:meth:`_NumpyOps.sum_in_order`: its reduction adds so few in order). What
rounds as its implementation chooses is computed by torch, on the same memory (``torch.from_numpy``):
other reductions, whose order torch picks by shape; the square root, sine and cosine (torch's
vectorised square root is not always correctly rounded); the matrix product and the linear solve.
``tests/test_plant.py`` checks both paths for equal bits.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.autograd.forward_ad as forward_ad

# Largest batch the dynamics run on NumPy: above it the cost per element dominates, where torch's
# kernels are as fast and may use several threads (``bench/bench_plant.py``).
NUMPY_MAX_BATCH = 512


class _TorchOps:
    """The hot path's operations on torch tensors."""

    cat = staticmethod(torch.cat)
    stack = staticmethod(torch.stack)
    unbind = staticmethod(torch.unbind)
    sqrt = staticmethod(torch.sqrt)
    cos = staticmethod(torch.cos)
    sin = staticmethod(torch.sin)
    where = staticmethod(torch.where)
    zeros_like = staticmethod(torch.zeros_like)
    matmul = staticmethod(torch.matmul)
    solve = staticmethod(torch.linalg.solve)

    @staticmethod
    def solve_spd(A: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        """``A⁻¹ b`` for symmetric positive definite ``A`` (B, n, n) and ``b`` (B, n): ``torch.linalg.solve``
        (LU), except under ``torch.compile``, where an unrolled Cholesky factorisation and substitution
        (:func:`cholesky_solve_unrolled`) fuse with the rest of the graph instead of calling LAPACK once per
        matrix. The two agree to rounding (a few 1e−16 relative on the plant's mass matrices)."""
        if torch.compiler.is_compiling():
            return cholesky_solve_unrolled(A, b)
        return torch.linalg.solve(A, b)

    @staticmethod
    def sum(x: torch.Tensor, dim: int, keepdim: bool = False) -> torch.Tensor:
        return x.sum(dim, keepdim=keepdim)

    @staticmethod
    def sum_in_order(x: torch.Tensor, dim: int) -> torch.Tensor:
        """``(((0 + x_0) + x_1) + …)`` over ``dim``: the terms added one at a time, as a batched matmul adds."""
        return _add_in_order(x.unbind(dim))

    @staticmethod
    def permute(x: torch.Tensor, *dims: int) -> torch.Tensor:
        return x.permute(*dims)

    _indices: dict = {}

    @classmethod
    def take(cls, x: torch.Tensor, index: tuple[int, ...]) -> torch.Tensor:
        """The entries ``index`` of the first dimension (index tensors cached per device, outside
        ``torch.compile``, which traces the indexing)."""
        key = (index, x.device)
        if key not in cls._indices:
            if torch.compiler.is_compiling():
                return x[list(index)]
            with torch.inference_mode(False):  # a normal tensor: the cache serves autograd callers too
                cls._indices[key] = torch.tensor(index, device=x.device)
        return x.index_select(0, cls._indices[key])

    _eyes: dict = {}

    @classmethod
    def eye3(cls, like: torch.Tensor) -> torch.Tensor:
        """The (3, 3, 1) boolean identity on ``like``'s device (cached)."""
        key = like.device
        if key not in cls._eyes:
            with torch.inference_mode(False):
                cls._eyes[key] = torch.eye(3, dtype=torch.bool, device=key)[:, :, None]
        return cls._eyes[key]


def cholesky_solve_unrolled(A: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``A⁻¹ b`` (B, n) for symmetric positive definite ``A`` (B, n, n) by ``A = L Lᵀ``, written entry by entry
    as elementwise operations over the batch (for small ``n``: one fused loop under ``torch.compile``).
    A matrix that is not positive definite gives NaN (the square root of a negative pivot)."""
    n = A.shape[-1]
    L = [[A[..., i, j] for j in range(n)] for i in range(n)]  # overwritten by the factor, column by column
    inv = []
    for j in range(n):
        pivot = L[j][j]
        for k in range(j):
            pivot = pivot - L[j][k] * L[j][k]
        inv.append(1.0 / torch.sqrt(pivot))
        for i in range(j + 1, n):
            entry = L[i][j]
            for k in range(j):
                entry = entry - L[i][k] * L[j][k]
            L[i][j] = entry * inv[j]
    y: list[torch.Tensor] = []
    for i in range(n):  # L y = b
        entry = b[..., i]
        for k in range(i):
            entry = entry - L[i][k] * y[k]
        y.append(entry * inv[i])
    x: list[torch.Tensor | None] = [None] * n
    for i in reversed(range(n)):  # Lᵀ x = y
        entry = y[i]
        for k in range(i + 1, n):
            entry = entry - L[k][i] * x[k]
        x[i] = entry * inv[i]
    return torch.stack(x, -1)


def _add_in_order(terms):
    """``(((0 + t_0) + t_1) + …)`` of tensors or arrays of one shape."""
    acc = terms[0] + 0.0
    for t in terms[1:]:
        acc += t  # in place: ``acc`` is this function's own array
    return acc


def _by_torch(fn):
    """``fn`` of torch applied to one or two NumPy arrays (on their memory)."""
    wrap = torch.from_numpy
    return lambda a, b=None: (fn(wrap(a)) if b is None else fn(wrap(a), wrap(b))).numpy()


class _NumpyOps:
    """The operations that the NumPy path (:mod:`hcdrnn.plant.numpy_path`, and the dynamics' checks on its
    results) takes from this module, on NumPy arrays with torch's rounding (see the module docstring)."""

    sqrt = staticmethod(_by_torch(torch.sqrt))
    cos = staticmethod(_by_torch(torch.cos))
    sin = staticmethod(_by_torch(torch.sin))
    solve = staticmethod(_by_torch(torch.linalg.solve))

    @staticmethod
    def sum_in_order(x: np.ndarray, dim: int) -> np.ndarray:
        """``(((0 + x_0) + x_1) + …)`` over ``dim``, in one reduction: NumPy adds a reduction of fewer than
        8 terms in order (its pairwise summation starts at 8; ``tests/test_plant.py`` checks the bits)."""
        if x.shape[dim] >= 8:
            return _add_in_order(_NumpyOps.unbind(x, dim))
        return np.add.reduce(x, axis=dim, initial=0.0)

    @staticmethod
    def unbind(x: np.ndarray, dim: int = 0) -> tuple[np.ndarray, ...]:
        """The views along ``dim`` (another than the first: by indexing, faster than transposing)."""
        dim %= x.ndim
        if not dim:
            return tuple(x)
        lead = (slice(None),) * dim
        return tuple([x[lead + (i,)] for i in range(x.shape[dim])])

    @staticmethod
    def permute(x: np.ndarray, *dims: int) -> np.ndarray:
        return x.transpose(dims)


TORCH, NUMPY = _TorchOps(), _NumpyOps()


def ops_of(x) -> _TorchOps | _NumpyOps:
    """The namespace for operands like ``x``: NumPy's for an ndarray, torch's otherwise."""
    return NUMPY if isinstance(x, np.ndarray) else TORCH


def numpy_ready(*tensors: torch.Tensor) -> bool:
    """Whether a dynamics call on ``tensors`` (batch-last rows (d, B)) may run on NumPy views of them:
    small batches of CPU floats that carry no gradient (autograd, forward mode or ``torch.func``),
    outside ``torch.compile`` (which traces the torch path)."""
    if torch.compiler.is_compiling():
        return False
    grad = torch.is_grad_enabled()
    dual = forward_ad._current_level >= 0  # tangents exist only inside a dual level
    for t in tensors:
        if (t.device.type != "cpu" or t.dtype not in (torch.float64, torch.float32) or t.shape[-1] > NUMPY_MAX_BATCH
                or (grad and t.requires_grad) or torch._C._functorch.is_functorch_wrapped_tensor(t)
                or (dual and forward_ad.unpack_dual(t).tangent is not None)):
            return False
    return True
