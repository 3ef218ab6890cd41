"""Matrix products in bfloat16 with float32 sums, forward and backward (issue 7).

Parameters, activations, gradients and optimiser state stay float32; only the operands of each
product are rounded to bfloat16, and the tensor cores sum in float32. The backward products
are defined by hand (`jax.custom_vjp`): differentiating `jnp.matmul(x.astype(bf16),
w.astype(bf16), preferred_element_type=f32)` as it stands would multiply the float32
cotangent by a bfloat16 operand (a mixed product, computed in float32) and round the weight
gradient back to bfloat16 on its way through the cast.

    y = bf16_matmul(x, w)          # x [..., K], w [K, N] -> [..., N], all float32
    nn.Dense(..., dot_general=bf16_dot_general)

Mixed precision of this kind (bfloat16 operands, float32 accumulation and master weights):
Micikevicius et al. 2018, "Mixed Precision Training" (arXiv:1710.03740), Sec. 3; Kalamkar et
al. 2019, "A Study of BFLOAT16 for Deep Learning Training" (arXiv:1905.12322).
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
from jax import lax

MATMUL_DTYPES = ("float32", "bfloat16")

_F32 = jnp.float32
_BF16 = jnp.bfloat16


def _product(a: jax.Array, b: jax.Array, contract: tuple[tuple[int, ...], tuple[int, ...]]):
    """A product of bfloat16 operands with float32 sums: [bf16] x [bf16] -> [f32]."""
    dims = (contract, ((), ()))

    def tensor_cores(a, b):
        return lax.dot_general(a, b, dims, preferred_element_type=_F32)

    def upcast(a, b):
        # XLA's CPU runtime has no bf16 x bf16 -> f32 kernel for batched products. The
        # product of two bfloat16 numbers is exact in float32, so this is the same arithmetic
        # up to the order of the sums.
        return lax.dot_general(a.astype(_F32), b.astype(_F32), dims)

    return lax.platform_dependent(a, b, cpu=upcast, default=tensor_cores)


def _rounded(x: jax.Array, w: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The bfloat16 operands; float32 in, since the gradients come back as float32."""
    if x.dtype != _F32 or w.dtype != _F32 or w.ndim != 2 or x.shape[-1:] != w.shape[:1]:
        raise TypeError(
            f"bf16_matmul takes float32 x [..., K] and w [K, N], got {x.dtype}{list(x.shape)} "
            f"and {w.dtype}{list(w.shape)}"
        )
    return x.astype(_BF16), w.astype(_BF16)


@jax.custom_vjp
def bf16_matmul(x: jax.Array, w: jax.Array) -> jax.Array:
    """x @ w with bfloat16 operands and float32 sums.

    Args:
        x: [..., K] float32.
        w: [K, N] float32.

    Returns:
        [..., N] float32.

    Raises:
        TypeError: operands that are not float32 or shapes that do not chain.
    """
    return _fwd(x, w)[0]


def _fwd(x, w):
    xb, wb = _rounded(x, w)
    # The residuals are the rounded operands: half the memory, and no second rounding.
    return _product(xb, wb, ((x.ndim - 1,), (0,))), (xb, wb)


def _bwd(res, g):
    xb, wb = res
    gb = g.astype(_BF16)
    dx = _product(gb, wb, ((g.ndim - 1,), (1,)))  # g w^T: [..., K]
    lead = tuple(range(xb.ndim - 1))
    dw = _product(xb, gb, (lead, lead))  # x^T g, summed over every leading axis: [K, N]
    return dx, dw


bf16_matmul.defvjp(_fwd, _bwd)


def bf16_dot_general(
    lhs: jax.Array,
    rhs: jax.Array,
    dimension_numbers,
    precision=None,
    preferred_element_type=None,
) -> jax.Array:
    """`lax.dot_general` for `flax.linen.Dense`'s one contraction, through `bf16_matmul`.

    Dense contracts the last axis of its input with the first of a [K, N] kernel and has no
    batch axes; anything else is refused rather than silently computed another way.

    Raises:
        NotImplementedError: for other dimension numbers or a kernel that is not 2-D.
    """
    del precision, preferred_element_type  # the precision is this function's choice
    (lhs_c, rhs_c), (lhs_b, rhs_b) = dimension_numbers
    if tuple(lhs_c) != (lhs.ndim - 1,) or tuple(rhs_c) != (0,) or lhs_b or rhs_b or rhs.ndim != 2:
        raise NotImplementedError(
            f"bf16_dot_general handles x [..., K] @ w [K, N] only, got dimension numbers "
            f"{dimension_numbers} for shapes {lhs.shape} and {rhs.shape}"
        )
    return bf16_matmul(lhs, rhs)


def check_matmul_dtype(name: str) -> str:
    """Returns `name` if it is one of `MATMUL_DTYPES`.

    Raises:
        ValueError: naming the unknown dtype and the known ones.
    """
    if name not in MATMUL_DTYPES:
        raise ValueError(f"matmul_dtype must be one of {MATMUL_DTYPES}, got {name!r}")
    return name


def dense_dot_general(name: str) -> Callable | None:
    """The `dot_general` to give `flax.linen.Dense` for a matmul dtype (None: Dense's own)."""
    return bf16_dot_general if check_matmul_dtype(name) == "bfloat16" else None
