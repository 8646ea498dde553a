"""Batch scheduler: runs Algorithm 1 over many frames without waiting for the slowest one.

``vmap`` of a ``while_loop`` runs every frame until the slowest converges. Here the solver runs
in fixed blocks of outer iterations on a fixed-size batch of slots; between blocks, finished
frames are written out and their slots refilled from the queue, and once the queue is empty the
batch shrinks to a smaller bucket, so total work tracks each frame's own iteration count.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from sdm_jax.camera import residual_operator
from sdm_jax.solvers import alternating as alt


@partial(jax.jit, static_argnames=("config", "n_steps"))
def _block(state, X, w, atoms, alpha, beta, config, n_steps):
    S = jax.vmap(residual_operator)(w)
    return jax.vmap(alt.run_block, in_axes=(0, 0, 0, None, None, None, None, None))(
        state, X, S, atoms, alpha, beta, config, n_steps)


@partial(jax.jit, static_argnames=("config",))
def _init(X, atoms, config):
    del config
    return jax.vmap(lambda x: alt.init_state(atoms, x.dtype))(X)


def _bucket(n, batch_size):
    """Batch sizes come from a small set (powers of 4 times 64) so few programs get compiled."""
    b = 64
    while b < n and b < batch_size:
        b *= 4
    return min(b, batch_size) if n > 64 else b


def schedule(Xn, w, atoms, alpha, beta, config, dtype, batch_size, block, progress, init=None):
    """Run the solver over all frames with slot refilling: a finished frame's slot is handed to
    the next waiting frame, and the batch shrinks once the queue is empty, so the work per
    frame is close to its own iteration count rather than the slowest frame's.

    ``init``: optional per-frame start ``(R0 (F,2,3), cu0 (F,K), cv0 (F,Kv))`` (NumPy); the
    identity start of :func:`alt.init_state` otherwise.
    """
    F = Xn.shape[0]
    out = None
    pending = 0
    B = _bucket(F, batch_size)
    slot_frame = np.full(B, -1)
    Xs = np.zeros((B,) + Xn.shape[1:], dtype)
    ws = np.ones((B, Xn.shape[2]), dtype)
    state = None
    bar = None
    if progress:
        from tqdm.auto import tqdm
        bar = tqdm(total=F, desc="lift", unit="frame")
    while True:
        # refill empty slots
        empty = np.flatnonzero(slot_frame < 0)
        n_new = min(len(empty), F - pending)
        fresh = empty[:n_new]
        if n_new:
            idx = np.arange(pending, pending + n_new)
            pending += n_new
            slot_frame[fresh] = idx
            Xs[fresh] = Xn[idx]
            ws[fresh] = w[idx]
        if state is None:
            state = jax.device_get(_init(jnp.asarray(Xs), atoms, config))
            state = alt.State(*[np.array(a) for a in state])
            init_row = jax.tree.map(lambda a: a[0].copy(), state)
        elif n_new:
            for name, a in zip(alt.State._fields, state):
                a[fresh] = getattr(init_row, name)
        if n_new and init is not None:
            state.R[fresh], state.cu[fresh], state.cv[fresh] = (a[idx] for a in init)
        # padding slots are marked converged so they do no work
        state.converged[slot_frame < 0] = True
        if (slot_frame >= 0).sum() == 0:
            break
        new = _block(alt.State(*map(jnp.asarray, state)), jnp.asarray(Xs), jnp.asarray(ws),
                     atoms, alpha, beta, config, block)
        state = alt.State(*[np.array(a) for a in jax.device_get(new)])
        done = (state.converged | (state.iterations >= config.max_iter)) & (slot_frame >= 0)
        if out is None:
            out = alt.State(*[np.zeros((F,) + a.shape[1:], a.dtype) for a in state])
        finished = np.flatnonzero(done)
        if finished.size:
            for name, a in zip(alt.State._fields, state):
                getattr(out, name)[slot_frame[finished]] = a[finished]
            slot_frame[finished] = -1
            if bar is not None:
                bar.update(finished.size)
        n_live = int((slot_frame >= 0).sum()) + (F - pending)
        if n_live == 0:
            break
        # shrink the batch once the queue is drained
        if pending == F:
            nb = _bucket(n_live, batch_size)
            if nb < B:
                live = np.flatnonzero(slot_frame >= 0)
                keep = np.concatenate([live, np.flatnonzero(slot_frame < 0)[: nb - live.size]])
                slot_frame, Xs, ws = slot_frame[keep], Xs[keep], ws[keep]
                state = alt.State(*[a[keep] for a in state])
                B = nb
    if bar is not None:
        bar.close()
    return out
