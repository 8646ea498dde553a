"""How the SDM solution is differentiated: the policy objects :class:`Implicit` and
:class:`Unrolled`, apart from the mathematics of the solver.

Both drive the production solver of :mod:`sdm_jax.solvers.alternating` (``init`` / ``step`` /
``terminate``); they differ only in how a derivative of its solution is defined.

``Implicit`` (the default): the primal is :func:`~sdm_jax.solvers.alternating.solve` on stopped
gradients. At its solution ``(R*, cu*, cv*)`` the problem is smooth in a neighbourhood once two
non-smooth pieces are fixed:

* **l1 term.** On the active support ``A = {k : cu*_k != 0}`` with signs ``s``,
  ``alpha ||cu||_1`` equals the linear ``alpha <s, cu_A>``, and off the support ``cu`` stays 0
  while the support is stable (strict complementarity). All ``K`` coordinates are kept (static
  shapes under ``vmap``) in the restricted objective::

      phi(z) = f_smooth(omega, m * cu, cv) + alpha <m s, cu> + 1/2 ||(1 - m) * cu||^2

  with ``m`` the 0/1 support mask: its stationarity gives the lasso KKT equalities on ``A`` and
  ``cu_k = 0`` off it. Its Hessian is symmetric (identity on inactive rows).
* **rotation.** ``R`` lives on the Stiefel manifold of ``2 x 3`` orthonormal rows, i.e. SO(3),
  charted by ``Q(omega) = expm([omega]_x) Q*`` around ``Q* = [r1; r2; r1 x r2]``, so ``omega = 0``
  at the solution and stationarity in ``z = (omega, cu, cv)`` is a smooth square system
  ``grad_z phi(z; theta) = 0`` of size ``3 + K + Kv``.

The implicit function theorem gives ``dz/dtheta = -H^-1 d_theta grad_z phi`` with
``H = hess_z phi`` (``theta = (X, Bu, Bv, alpha, beta)``). :func:`implicit_point` attaches it as a
``jax.custom_jvp`` rule: the Hessian and its factorisation are built only when a derivative is
asked for (forward or reverse mode: the rule's linear part is an LU solve, which transposes),
never in a plain forward call. ``polish`` Newton steps on the same restricted system (kept only
when they lower its residual without changing a sign on the support) refine the primal to
machine precision first, so the derivative is that of the returned point.

``Unrolled(n_steps, n_inner)``: automatic differentiation through ``n_steps`` production outer
steps (:func:`~sdm_jax.solvers.alternating.run_block`) with exactly ``n_inner`` FISTA iterations
each (``Config.fixed_inner``: the same iterates as the early-stopping loop, frozen once its test
holds). Memory grows with ``n_steps``; Anderson mixing is off (its SO(3) logarithm has no
derivative at a zero angle).

Why a custom rule and not optimistix's ``ImplicitAdjoint``: the primal is the alternating
solver, not an optimistix solver, and the smooth system exists only after the support and the
chart are fixed (docs/optimistix.md).
"""

from __future__ import annotations

from functools import partial

import equinox as eqx
import jax
import jax.numpy as jnp

from sdm_jax.camera import complete_rotation
from sdm_jax.solvers import alternating as alt
from sdm_jax.solvers.rotation import expm_so3

sg = jax.lax.stop_gradient


# -- a differentiable stationary point ---------------------------------------------------------
@partial(jax.custom_jvp, nondiff_argnums=(0, 1))
def _stationary(objective, damping, z, theta, consts):
    return z


@_stationary.defjvp
def _stationary_jvp(objective, damping, primals, tangents):
    z, theta, consts = primals
    _, dtheta, _ = tangents
    _, rhs = jax.jvp(lambda th: jax.grad(objective)(z, th, *consts), (theta,), (dtheta,))
    H = jax.hessian(objective)(z, theta, *consts)
    dz = -_dense_solve(0.5 * (H + H.T), rhs, damping)
    return z, dz


def _dense_solve(H, g, damping):
    """``(H + damping I)^-1 g`` by LU (``jnp.linalg.solve``): ``(n, n), (n,) -> (n,)``; linear
    in ``g``, and JAX transposes it for reverse mode.

    A singular system (degenerate support) gives inf/NaN in that frame's derivative, in forward
    and reverse mode alike, instead of a runtime error that would abort a training batch.
    Not ``lineax.linear_solve``: its transpose checks the solve with a host callback whatever
    ``throw`` says, so reverse mode raised there, and a program with a callback is never written
    to JAX's persistent compilation cache (docs/optimistix.md).
    """
    Hd = H + damping * jnp.eye(H.shape[0], dtype=H.dtype)
    return jnp.linalg.solve(Hd, g)


def implicit_point(z_star, objective, theta, *, damping: float = 0.0):
    """Give a stationary point of a smooth objective its implicit-function derivative.

    Args:
      z_star: ``(n,)`` stationary point of ``objective(., theta)`` (its own derivative is
        ignored).
      objective: ``(z (n,), theta pytree) -> ()``, smooth near ``z_star`` with a non-singular
        Hessian in ``z`` there; it may close over arrays (they are not differentiated).
      theta: the parameter pytree the derivative is taken with respect to.
      damping: ``() >= 0`` (Python float) added to the Hessian's diagonal (0: the exact IFT).
    Returns:
      ``(n,)`` equal to ``z_star``, with derivative ``-H^-1 d_theta grad_z objective``.
    """
    z0 = sg(z_star)
    fn, consts = jax.closure_convert(objective, z0, theta)
    consts = [sg(c) for c in consts]
    return _stationary(fn, float(damping), z0, theta, consts)


# -- the SDM's restricted system ---------------------------------------------------------------
def _split(z, K):
    return z[:3], z[3:3 + K], z[3 + K:]


def restricted_objective(z, Q0, theta, S, mask, sign):
    """``phi(z; theta)`` of the module docstring: ``z (3+K+Kv,)`` -> ``()``.

    theta: ``(X (2,P), Bu (K,3P), Bv (Kv,3P), alpha (), beta ())``; Q0 ``(3,3)`` chart centre;
    S ``(P,P)``; mask, sign ``(K,)`` support indicator and signs of ``cu*``.
    """
    X, Bu, Bv, alpha, beta = theta
    omega, u, cv = _split(z, Bu.shape[0])
    Q = expm_so3(omega) @ Q0
    Y = ((mask * u) @ Bu + cv @ Bv).reshape(3, -1)
    r = (X - Q[:2] @ Y) @ S
    off = (1.0 - mask) * u
    return (0.5 * jnp.sum(r * r) + alpha * jnp.sum(mask * sign * u)
            + 0.5 * beta * jnp.sum(cv * cv) + 0.5 * jnp.sum(off * off))


def newton_polish(f, z, carry, n_steps: int, *, damping: float = 0.0, keep=None,
                  recentre=None):
    """``n_steps`` Newton steps on ``grad_z f(z, carry) = 0``, each kept only when it lowers the
    gradient norm, stays finite and ``keep(z_new)`` holds (e.g. "no sign change on the
    support"). ``recentre(z, carry) -> (z, carry)`` re-centres a chart after a step (identity
    when ``None``). ``z``: ``(n,)``; ``carry``: any pytree of arrays. Returns ``(z, carry)``."""
    keep = (lambda z: True) if keep is None else keep
    recentre = (lambda z, c: (z, c)) if recentre is None else recentre

    def body(_, zc):
        z, c = zc
        g = jax.grad(f)(z, c)
        H = jax.hessian(f)(z, c)
        z_new, c_new = recentre(z - _dense_solve(0.5 * (H + H.T), g, damping), c)
        ok = (keep(z_new) & jnp.all(jnp.isfinite(z_new))
              & (jnp.linalg.norm(jax.grad(f)(z_new, c_new)) < jnp.linalg.norm(g)))
        pick = lambda a, b: jnp.where(ok, a, b)
        return pick(z_new, z), jax.tree.map(pick, c_new, c)

    return jax.lax.fori_loop(0, int(n_steps), body, (z, carry))


class Implicit(eqx.Module):
    """Implicit differentiation at the solution (memory independent of the iteration count).

    polish: Newton steps on the restricted system after the primal (0: none, and then a
      forward call builds no Hessian at all). damping: ``>= 0`` added to the Hessian diagonal
      of the implicit solve (0: the exact IFT).
    """

    polish: int = eqx.field(static=True, default=2)
    damping: float = eqx.field(static=True, default=0.0)

    def __check_init__(self):
        if isinstance(self.polish, bool) or int(self.polish) != self.polish or self.polish < 0:
            raise ValueError(f"polish must be an integer >= 0, got {self.polish!r}")
        if not self.damping >= 0:
            raise ValueError(f"damping must be >= 0, got {self.damping!r}")

    def solve(self, Xn, S, Bu_f, Bv_f, alpha, beta, config: alt.Config, R0=None):
        """``(Q (3,3), cu (K,), cv (Kv,), info)`` for one normalised frame ``Xn (2, P)``,
        residual operator ``S (P, P)``, flat atoms ``(K, 3P)`` / ``(Kv, 3P)``; ``R0 (2, 3)``
        or ``None`` (identity) starts the primal."""
        K, Kv, P = Bu_f.shape[0], Bv_f.shape[0], S.shape[0]
        atoms = alt.Atoms.build(sg(Bu_f).reshape(K, 3, P),
                                None if Kv == 0 else sg(Bv_f).reshape(Kv, 3, P))
        start = alt.init(atoms, Xn.dtype, config, R0=None if R0 is None else sg(R0))
        st = alt.solve(sg(Xn), sg(S), atoms, sg(alpha), sg(beta), config, state=start)
        mask, sign = (st.cu != 0).astype(Xn.dtype), jnp.sign(st.cu)
        theta = (Xn, Bu_f, Bv_f, alpha, beta)
        z = jnp.concatenate([jnp.zeros(3, Xn.dtype), st.cu, st.cv])
        Q0 = complete_rotation(st.R)
        if self.polish > 0:
            z, Q0 = _polish_sdm(z, Q0, sg(theta), sg(S), mask, sign, self.polish, self.damping)
        Q0 = sg(Q0)
        obj = lambda z, th: restricted_objective(z, Q0, th, sg(S), mask, sign)
        z = implicit_point(z, obj, theta, damping=self.damping)
        stationarity = jnp.linalg.norm(jax.grad(obj)(sg(z), sg(theta)))
        omega, cu, cv = _split(z, K)
        info = {"iterations": st.iterations, "converged": st.converged,
                "stationarity": stationarity}
        return expm_so3(omega) @ Q0, cu, cv, info


def _polish_sdm(z, Q0, theta, S, mask, sign, n_steps, damping):
    """:func:`newton_polish` on the restricted system, re-centring the SO(3) chart after each
    step and keeping the support's signs, so polishing never leaves the solution's stratum.
    Returns ``(z, Q0)``."""
    K = mask.shape[0]
    f = lambda z, Q0: restricted_objective(z, Q0, theta, S, mask, sign)
    recentre = lambda z, Q0: (z.at[:3].set(0.0), expm_so3(z[:3]) @ Q0)
    keep = lambda z: jnp.all(jnp.where(mask > 0, jnp.sign(_split(z, K)[1]) == sign, True))
    return newton_polish(f, z, Q0, n_steps, damping=damping, keep=keep, recentre=recentre)


class Unrolled(eqx.Module):
    """Automatic differentiation through ``n_steps`` production outer steps of ``n_inner``
    FISTA iterations each (reverse-mode friendly; memory grows with ``n_steps``)."""

    n_steps: int = eqx.field(static=True, default=50)
    n_inner: int = eqx.field(static=True, default=50)

    def __check_init__(self):
        for v, name in ((self.n_steps, "n_steps"), (self.n_inner, "n_inner")):
            if isinstance(v, bool) or int(v) != v or v < 1:
                raise ValueError(f"{name} must be a positive integer, got {v!r}")

    def solve(self, Xn, S, Bu_f, Bv_f, alpha, beta, config: alt.Config, R0=None):
        """As :meth:`Implicit.solve`; ``config`` supplies the rotation settings and ``tol``."""
        K, Kv, P = Bu_f.shape[0], Bv_f.shape[0], S.shape[0]
        cfg = config.replace(fixed_inner=True, inner_max_iter=int(self.n_inner), anderson=0,
                             max_iter=int(self.n_steps))
        atoms = alt.Atoms.build(Bu_f.reshape(K, 3, P), None if Kv == 0 else
                                Bv_f.reshape(Kv, 3, P))
        st = alt.init(atoms, Xn.dtype, cfg, R0=None if R0 is None else sg(R0))
        st = alt.run_block(st, Xn, S, atoms, alpha, beta, cfg, int(self.n_steps))
        info = {"iterations": st.iterations, "converged": st.converged,
                "stationarity": jnp.asarray(jnp.nan, Xn.dtype)}
        return complete_rotation(st.R), st.cu, st.cv, info


AbstractAdjoint = Implicit | Unrolled
