"""The ``sdm`` command line: a thin layer over the public API.

Each subcommand is a module ``sdm_jax.cli.<name>`` (``-`` as ``_``; see :data:`COMMANDS`)
defining ``register(subparsers) -> argparse.ArgumentParser``, which adds its sub-parser and sets its
handler with ``set_defaults(func=run)``; ``run(args) -> int`` parses nothing itself: it calls
the public functions, writes files and prints. Bad input raises ``ValueError`` /
``FileNotFoundError``, which :func:`main` prints as ``sdm <command>: error: ...`` (exit 2).
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

#: Subcommands in ``sdm --help`` order; each is the module ``sdm_jax.cli.<name>`` (``-`` -> ``_``).
COMMANDS = ("demo", "lift", "show", "eval", "learn", "learn-start", "finetune", "tune")

def _registrar(name: str):
    """The ``register`` function of subcommand ``name``, or ``None`` when it is not installed."""
    modname = f"{__name__}.{name.replace('-', '_')}"
    try:
        return importlib.import_module(modname).register
    except ModuleNotFoundError as exc:
        if exc.name != modname:   # the module exists but an import inside it failed
            raise
    return None


def build_parser() -> argparse.ArgumentParser:
    """The ``sdm`` parser with every installed subcommand.

    Raises ``RuntimeError`` when a subcommand's parser has no handler (``func``), so a command
    that would only fail when run fails here, in ``sdm --help`` and in the tests.
    """
    parser = argparse.ArgumentParser(
        prog="sdm", description="Lift 2D human joints to 3D with the Shape Decomposition Model "
                                "(and the SR, convex and PMP baselines). Each subcommand has "
                                "--help.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMANDS:
        register = _registrar(name)
        if register is not None:
            register(sub)
    missing = [n for n, p in sub.choices.items() if p.get_default("func") is None]
    if missing:
        raise RuntimeError(f"sdm: subcommand(s) {missing} registered without a handler "
                           "(register must call set_defaults(func=run))")
    return parser


def subcommands(parser: argparse.ArgumentParser | None = None) -> dict:
    """``{name: sub-parser}`` of the registered subcommands."""
    parser = parser or build_parser()
    act = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(act.choices)


def _compilation_cache():
    """Keep XLA programs between runs (``$SDM_JAX_CACHE``, default ``~/.cache/sdm_jax/xla``;
    ``SDM_JAX_CACHE=off`` disables it). A command compiles several programs of several seconds
    each, which the cache saves on every later run. Left alone when the caller has already
    configured JAX's own cache."""
    import jax

    where = os.environ.get("SDM_JAX_CACHE", os.path.join(
        os.environ.get("XDG_CACHE_HOME", os.path.expanduser("~/.cache")), "sdm_jax", "xla"))
    if where.lower() in ("off", "0", "none", "") or jax.config.jax_compilation_cache_dir:
        return
    try:
        os.makedirs(where, exist_ok=True)
    except OSError:
        return  # read-only home: run without the cache
    jax.config.update("jax_compilation_cache_dir", where)
    # JAX skips programs that compile in under a second; a command runs dozens of those
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)


def main(argv=None) -> int:
    """Entry point of the ``sdm`` console script; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    assert callable(getattr(args, "func", None)), f"sdm {args.command}: no handler"
    _compilation_cache()
    try:
        return int(args.func(args) or 0)
    except (ValueError, FileNotFoundError) as exc:
        print(f"sdm {args.command}: error: {exc}", file=sys.stderr)
        return 2


__all__ = ["COMMANDS", "build_parser", "main", "subcommands"]
