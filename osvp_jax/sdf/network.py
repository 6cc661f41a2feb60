"""The SDF network: iSDF's design in Flax (ref. [20] of the paper, used in Sections IV-B and IV-D).

phi(x) = max(s * MLP(gamma(x_local)), d_region(x)) inside the object region (outside: see `sdf`),
x_local = (x - center) * input_scale:

* gamma: positional embedding; x_local is projected onto 21 fixed directions (one of each antipodal
  pair of a once-subdivided icosahedron), and sin(2^k * proj) for k = 0..max_freq_log2 is
  concatenated with x_local itself.
* MLP: softplus(beta) activations, `n_layers` hidden layers of `width`, the embedding concatenated
  again after the first half (iSDF's skip connection), one scalar out scaled by s (0.14 in iSDF).
* d_region: the signed distance of the object region, a box (center, half extents). Taking the max
  intersects the learned shape with the region: outside it phi is positive (free space) and grows
  with the distance to the region, so meshes over a grid that covers the region are closed.

The network's weights, the region centre and its half extents are arrays in `SDFParams`; the
architecture is the static, hashable `NetworkConfig`.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from osvp_jax.numerics import safe_norm


@dataclasses.dataclass(frozen=True)
class NetworkConfig:
    """Architecture of the SDF network (static: it sets shapes)."""

    width: int = 256  # hidden units per layer
    n_layers: int = 6  # hidden layers; the embedding is concatenated again after n_layers // 2
    max_freq_log2: int = 8  # embedding frequencies 2^0 .. 2^max_freq_log2
    input_scale: float = 0.4  # x_local = (x - center) * input_scale (x in m)
    beta: float = 100.0  # softplus sharpness
    output_scale: float = 0.14  # SDF = output_scale * network output [m]
    matmul_dtype: str | None = None  # "bfloat16": hidden matmuls in bfloat16, accumulated in float32; None: as stored

    def __post_init__(self):
        if self.matmul_dtype not in (None, "bfloat16"):
            raise ValueError(f"NetworkConfig.matmul_dtype must be None or 'bfloat16', got {self.matmul_dtype!r}")
        for name in ("width", "n_layers"):
            if getattr(self, name) < 1:
                raise ValueError(f"NetworkConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.max_freq_log2 < 0:
            raise ValueError(f"NetworkConfig.max_freq_log2 must be >= 0, got {self.max_freq_log2}")
        if not (self.beta > 0 and self.input_scale > 0 and self.output_scale > 0):
            raise ValueError("NetworkConfig.beta, input_scale and output_scale must be positive")

    @property
    def embedding_size(self) -> int:
        return 3 + len(EMBED_DIRECTIONS) * (self.max_freq_log2 + 1)


def isdf_network() -> NetworkConfig:
    """iSDF's network for the Franka/RealSense configuration: 6 x 256, softplus(100), n = 8, scale 0.4."""
    return NetworkConfig()


def cpu_network() -> NetworkConfig:
    """The CPU preset: 4 x 64 with 6 frequency bands (chosen by measured speed; benchmarks/README.md)."""
    return NetworkConfig(width=64, n_layers=4, max_freq_log2=5, input_scale=1.0)


def _embed_directions() -> np.ndarray:
    """21 unit directions: one of each antipodal pair of the 42 vertices of a subdivided icosahedron."""
    t = (1.0 + 5.0**0.5) / 2.0
    v = np.array(
        [
            [-1, t, 0],
            [1, t, 0],
            [-1, -t, 0],
            [1, -t, 0],
            [0, -1, t],
            [0, 1, t],
            [0, -1, -t],
            [0, 1, -t],
            [t, 0, -1],
            [t, 0, 1],
            [-t, 0, -1],
            [-t, 0, 1],
        ],
        float,
    )
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    d = v @ v.T
    mids = [v[i] + v[j] for i in range(12) for j in range(i + 1, 12) if d[i, j] > 0.4]  # the 30 edges
    allv = np.concatenate([v, np.array(mids) / np.linalg.norm(mids, axis=1, keepdims=True)])
    keep = []
    for p in allv:
        if not any(np.allclose(p, -k) or np.allclose(p, k) for k in keep):
            keep.append(p)
    out = np.array(keep)
    assert out.shape == (21, 3), out.shape
    return out


EMBED_DIRECTIONS = _embed_directions()


def embed(x_local: jax.Array, max_freq_log2: int) -> jax.Array:
    """iSDF's positional embedding of points (..., 3) -> (..., 3 + 21 (max_freq_log2 + 1))."""
    proj = x_local @ jnp.asarray(EMBED_DIRECTIONS.T, x_local.dtype)  # (..., 21)
    freqs = 2.0 ** jnp.arange(max_freq_log2 + 1, dtype=x_local.dtype)
    s = jnp.sin(proj[..., None, :] * freqs[:, None])  # (..., F, 21)
    return jnp.concatenate([x_local, s.reshape(*x_local.shape[:-1], -1)], axis=-1)


def _bf16_dot_general(lhs, rhs, dimension_numbers, precision=None, preferred_element_type=None):
    """lax.dot_general on bfloat16 copies of both operands, accumulated and returned in lhs's dtype."""
    del precision, preferred_element_type
    out = jax.lax.dot_general(
        lhs.astype(jnp.bfloat16), rhs.astype(jnp.bfloat16), dimension_numbers, preferred_element_type=jnp.float32
    )
    return out.astype(lhs.dtype)


class SDFNet(nn.Module):
    """The MLP of iSDF on embedded points; returns the raw scalar (before output_scale)."""

    config: NetworkConfig

    @nn.compact
    def __call__(self, e: jax.Array) -> jax.Array:
        c = self.config

        def act(h):
            return jax.nn.softplus(c.beta * h) / c.beta

        init = nn.initializers.xavier_normal()
        dot = _bf16_dot_general if c.matmul_dtype == "bfloat16" else None
        h = e
        for i in range(c.n_layers):
            if i == c.n_layers // 2 and c.n_layers > 1:
                h = jnp.concatenate([h, e], axis=-1)
            h = act(nn.Dense(c.width, kernel_init=init, dtype=e.dtype, param_dtype=e.dtype, dot_general=dot)(h))
        return nn.Dense(1, kernel_init=init, dtype=e.dtype, param_dtype=e.dtype)(h)[..., 0]


class SDFParams(NamedTuple):
    """Everything phi depends on besides the architecture: network weights and the object region."""

    net: dict  # Flax parameters of SDFNet
    center: jax.Array  # (3,) region centre, world frame [m]
    half_extent: jax.Array  # (3,) region half extents [m]


def init_params(config: NetworkConfig, key: jax.Array, center, half_extent, dtype=jnp.float32) -> SDFParams:
    """Xavier-normal initial weights (explicit PRNG key) and the object region box."""
    e = jnp.zeros((1, config.embedding_size), dtype)
    net = SDFNet(config).init(key, e)["params"]
    return SDFParams(net, jnp.asarray(center, dtype).reshape(3), jnp.asarray(half_extent, dtype).reshape(3))


def box_sdf(p_local: jax.Array, half_extent: jax.Array) -> jax.Array:
    """Signed distance to an axis-aligned box centred at the origin (negative inside) [m]."""
    q = jnp.abs(p_local) - half_extent
    return safe_norm(jnp.maximum(q, 0.0)) + jnp.minimum(jnp.max(q, axis=-1), 0.0)


def network_sdf(config: NetworkConfig, params: SDFParams, p_world: jax.Array) -> jax.Array:
    """The unclipped network SDF s * MLP(gamma(x_local)) at points (..., 3) [m]."""
    x_local = (p_world - params.center) * config.input_scale
    e = embed(x_local, config.max_freq_log2)
    return config.output_scale * SDFNet(config).apply({"params": params.net}, e)


def sdf(config: NetworkConfig, params: SDFParams, p_world: jax.Array) -> jax.Array:
    """phi at points (..., 3) in the world frame [m]: the phi of Eqs. (3)-(5) of the paper.

    Inside the region box, phi = max(f(x), d_box(x)), f the network SDF; outside it,
    phi = d_box(x) + max(f(y), 0) with y the nearest point of the box (triangle inequality: an upper
    bound on the distance when f is right at y, exact for points straight out from a face). phi is
    continuous across the box, > 0 outside it, and costs one network evaluation per point.
    Negative inside the object. Pure and jit/vmap/grad-friendly; `config` static, `params` traced.
    """
    q = p_world - params.center
    d_box = box_sdf(q, params.half_extent)
    outside = d_box > 0
    y = params.center + jnp.clip(q, -params.half_extent, params.half_extent)
    f = network_sdf(config, params, jnp.where(outside[..., None], y, p_world))
    return jnp.where(outside, d_box + jnp.maximum(f, 0.0), jnp.maximum(f, d_box))


@functools.partial(jax.jit, static_argnums=0)
def sdf_jit(config: NetworkConfig, params: SDFParams, p_world: jax.Array) -> jax.Array:
    return sdf(config, params, p_world)
