"""The deployment fast path of a chunk policy: its whole tensor path as one traced or compiled graph.

:meth:`torchrl_frmd.policy.ChunkPolicy.compile` stores a :class:`CompiledCall`; each call then runs one graph
per input-shape signature (built lazily, see :meth:`ChunkPolicy.compile`). The graph is
:meth:`ChunkPolicy.chunk_from_raw` -- normalisation, init conditions, every network evaluation and sampler update,
un-normalisation and the projection onto the spec -- plus the screen's values
(:func:`~torchrl_frmd.screen.screen_values`). Random draws stay outside it: the graph takes unit-variance latents
as inputs, drawn eagerly by the policy (:meth:`ChunkPolicy.unit_latents`), so exploration types and seeds behave
exactly as in eager mode. What stays eager is the TensorDict wiring and the checks that raise.
"""

from __future__ import annotations

import warnings
import torch
from torch import nn

from torchrl_frmd.screen import screen_values

__all__ = ["trace_frozen", "present_inputs"]  # CompiledCall is reached through ChunkPolicy.compile


class LatentFeed:
    """Hands out the graph's latent inputs in order (or, when recording, zeros of the requested shapes)."""

    def __init__(self, latents=None, device=None):
        self.latents, self.device, self.shapes, self.i = latents, device, [], 0

    def take(self, shape) -> torch.Tensor:
        shape = tuple(int(n) for n in shape)
        if self.latents is None:  # recording pass: remember the shape, return a placeholder
            self.shapes.append(shape)
            return torch.zeros(shape, device=self.device)
        z = self.latents[self.i]
        if tuple(z.shape) != shape:
            raise RuntimeError(f"latent {self.i} has shape {tuple(z.shape)}, the graph asks for {shape}")
        self.i += 1
        return z


class _WholeCall(nn.Module):
    """``chunk_from_raw`` with positional tensor inputs and the latents as explicit inputs (traceable).

    Returns ``(chunk, *screen, params, obs_n)``, leaving out the screen's values
    (:func:`~torchrl_frmd.screen.screen_values`) when the policy's ``check_finite`` is off, ``params`` when the
    policy has none and ``obs_n`` when it reads no state: a graph cannot raise on data, so the values come out and
    the caller raises or holds.
    """

    def __init__(self, policy: nn.Module, layout: tuple[bool, bool, bool], check: bool):
        super().__init__()
        self.policy = policy  # a submodule here (the tracer needs the weights as parameters); this wrapper
        # itself lives outside the policy's module tree (ChunkPolicy._fast), so state_dict() is unchanged
        self.layout, self.check = layout, check

    def forward(self, *flat):
        it = iter(flat)
        obs = next(it) if self.layout[0] else None
        pix = next(it) if self.layout[1] else None
        prev, num_prev = next(it), next(it)
        is_init = next(it) if self.layout[2] else None
        latents = list(it)
        policy = self.policy
        object.__setattr__(policy, "_latent_feed", LatentFeed(latents))
        try:
            chunk, params, obs_n = policy.chunk_from_raw(obs, pix, prev, num_prev, is_init)
        finally:
            object.__setattr__(policy, "_latent_feed", None)
        out = (chunk, *screen_values(obs_n, prev, num_prev, chunk)) if self.check else (chunk,)
        return out + ((params,) if params is not None else ()) + ((obs_n,) if obs_n is not None else ())


class CompiledCall:
    """One compiled graph of :class:`_WholeCall` per input-shape signature, plus its latent shapes."""

    def __init__(self, backend: str, compile_kwargs: dict):
        self.backend, self.compile_kwargs = backend, dict(compile_kwargs)
        self._cache: dict = {}

    def _build(self, policy: nn.Module, obs, pix, prev, num_prev, is_init, check: bool):
        feed = LatentFeed(device=prev.device)  # recording pass: which random draws does one call make?
        object.__setattr__(policy, "_latent_feed", feed)
        try:
            with torch.no_grad():
                has_params = policy.chunk_from_raw(obs, pix, prev, num_prev, is_init)[1] is not None
        finally:
            object.__setattr__(policy, "_latent_feed", None)
        shapes = feed.shapes
        module = _WholeCall(policy, (obs is not None, pix is not None, is_init is not None), check).eval()
        example = present_inputs(obs, pix, prev, num_prev, is_init) + tuple(torch.zeros(s, device=prev.device)
                                                                      for s in shapes)
        if self.backend == "jit":
            fn = trace_frozen(module, example)
        else:
            kw = {"dynamic": False, **self.compile_kwargs}
            fn = torch.compile(module, backend=self.backend, **kw)
        return fn, shapes, has_params

    def __call__(self, policy: nn.Module, obs, pix, prev, num_prev, is_init=None):
        """``(chunk, params or None, normalised observation or None, the screen's values or None)`` of one call."""
        zero = policy.deterministic_now()
        check = bool(policy.check_finite)
        # the number of draws may depend on the exploration type (e.g. DDPM injects noise only when random);
        # the key is built from shapes/dtypes directly: this runs on every call, so it stays a few microseconds
        key = (None if obs is None else (obs.shape, obs.dtype), None if pix is None else (pix.shape, pix.dtype),
               prev.shape, prev.dtype, prev.device, num_prev.shape, num_prev.dtype,
               None if is_init is None else is_init.shape, zero, zero and policy.deterministic_latent, check,
               policy.upsample)
        entry = self._cache.get(key)
        if entry is None:
            fn, shapes, has_params = self._build(policy, obs, pix, prev, num_prev, is_init, check)
            # the fixed latents are reused: the graph never writes into its inputs
            fixed = policy.unit_latents(shapes, prev.device, seeded=False) if zero else None
            entry = self._cache[key] = (fn, shapes, fixed, has_params)
        fn, shapes, latents, has_params = entry
        if latents is None:
            latents = policy.unit_latents(shapes, prev.device)
        out = fn(*present_inputs(obs, pix, prev, num_prev, is_init), *latents)
        n_screen = (5 if num_prev.is_floating_point() and num_prev.numel() else 4) if check else 0  # screen_values
        screen = out[1:1 + n_screen] if check else None
        rest = list(out[1 + n_screen:])
        params = rest.pop(0) if has_params else None
        return out[0], params, (rest[0] if rest else None), screen


def trace_frozen(module: nn.Module, example: tuple):
    """``torch.jit.freeze(torch.jit.trace(module, example))`` without autograd. The tracer's warnings are
    silenced: python-float constants and shape checks are baked in, and callers re-trace per input signature."""
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        return torch.jit.freeze(torch.jit.trace(module, example, check_trace=False))


def present_inputs(*tensors) -> tuple:
    """The given inputs in order, without the absent (``None``) ones: the positional layout of the graph."""
    return tuple(t for t in tensors if t is not None)
