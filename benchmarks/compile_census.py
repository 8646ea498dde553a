"""Where a pytest run spends its time compiling: a pytest plugin and its summary.

Record (every pytest-xdist worker writes its own file)::

    SDM_TEST_XLA_CACHE=off SDM_CENSUS_DIR=/tmp/census python -m pytest -p benchmarks.compile_census

(``SDM_TEST_XLA_CACHE=off``: with the suite's persistent XLA cache warm, programs load instead of
compiling and the census shows little.)

Summarise (per test file: XLA compiles over 1 s, compile and trace+lower seconds, test wall
time; per jitted function: programs and compile seconds; the costliest tests)::

    python -m benchmarks.compile_census /tmp/census

The plugin listens to JAX's own compile events (``jax.monitoring``: backend compile, jaxpr
trace and MLIR lowering durations, with the jitted function's name) and tags each with the
test that was running. Nothing is recorded unless ``SDM_CENSUS_DIR`` is set.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import time
from pathlib import Path

_EVENTS = {"/jax/core/compile/backend_compile_duration": "compile",
           "/jax/core/compile/jaxpr_trace_duration": "trace",
           "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower"}
_state = {"test": "<collection>", "out": None}


def _write(**record):
    record.update(test=_state["test"], t=time.time())
    _state["out"].write(json.dumps(record) + "\n")
    _state["out"].flush()


def pytest_configure(config):
    where = os.environ.get("SDM_CENSUS_DIR")
    if not where:
        return
    from jax import monitoring

    Path(where).mkdir(parents=True, exist_ok=True)
    worker = os.environ.get("PYTEST_XDIST_WORKER", "main")
    _state["out"] = open(Path(where) / f"census_{worker}_{os.getpid()}.jsonl", "w")  # noqa: SIM115

    def listen(event, duration, **kwargs):
        if event in _EVENTS and duration > 0.05:
            _write(event=_EVENTS[event], fun=kwargs.get("fun_name"), seconds=duration)

    monitoring.register_event_duration_secs_listener(listen)


def pytest_unconfigure(config):
    if _state["out"] is not None:
        _state["out"].close()
        _state["out"] = None


def pytest_runtest_logstart(nodeid, location):
    _state["test"] = nodeid


def pytest_runtest_logreport(report):
    # under pytest-xdist the controller receives every worker's reports again (with the worker
    # as report.node): only the process that ran the test records it
    if (_state["out"] is not None and report.when == "call"
            and getattr(report, "node", None) is None):
        _write(event="test", seconds=report.duration)


def summarise(where: Path, top: int = 15) -> str:
    """The census in ``where`` as a Markdown report."""
    records = [json.loads(line) for f in sorted(Path(where).glob("census_*.jsonl"))
               for line in f.read_text().splitlines() if line]
    by_file = collections.defaultdict(lambda: {"n": 0, "compile": 0.0, "trace": 0.0, "test": 0.0})
    by_fun = collections.defaultdict(lambda: [0, 0.0])
    by_test = collections.Counter()
    for r in records:
        f = by_file[r["test"].split("::")[0]]
        if r["event"] == "compile" and r["seconds"] > 1.0:
            f["n"] += 1
            by_fun[r["fun"]][0] += 1
            by_fun[r["fun"]][1] += r["seconds"]
            by_test[r["test"]] += r["seconds"]
        if r["event"] == "compile":
            f["compile"] += r["seconds"]
        elif r["event"] in ("trace", "lower"):
            f["trace"] += r["seconds"]
        elif r["event"] == "test":
            f["test"] += r["seconds"]
    lines = ["| test file | compiles over 1 s | compile s | trace+lower s | tests s |",
             "|---|---|---|---|---|"]
    for name, f in sorted(by_file.items(), key=lambda kv: -kv[1]["test"]):
        lines.append(f"| {name} | {f['n']} | {f['compile']:.0f} | {f['trace']:.0f} | "
                     f"{f['test']:.0f} |")
    total = {k: sum(f[k] for f in by_file.values()) for k in ("compile", "trace", "test")}
    summary = (f"all: compile {total['compile']:.0f} s, trace+lower {total['trace']:.0f} s, "
               f"tests {total['test']:.0f} s (summed over workers)")
    lines += ["", summary, "", "| jitted function | programs over 1 s | compile s |",
              "|---|---|---|"]
    for fun, (n, s) in sorted(by_fun.items(), key=lambda kv: -kv[1][1])[:top]:
        lines.append(f"| {fun} | {n} | {s:.0f} |")
    lines += ["", "| test | compile s |", "|---|---|"]
    lines += [f"| {t} | {s:.0f} |" for t, s in by_test.most_common(top)]
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("where", type=Path, help="the SDM_CENSUS_DIR of a recorded run")
    p.add_argument("--top", type=int, default=15)
    args = p.parse_args(argv)
    print(summarise(args.where, args.top))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
