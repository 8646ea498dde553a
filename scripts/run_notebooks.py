"""Execute the notebooks top to bottom and save them with their outputs.

    python scripts/run_notebooks.py                        # every notebooks/*.ipynb, in place
    python scripts/run_notebooks.py notebooks/quickstart.ipynb
    python scripts/run_notebooks.py --output-dir /tmp/nb   # leave notebooks/ as it is

The notebooks are committed with their outputs (printed numbers, figures) so that they read on
GitHub without running them; this is the one command that regenerates those outputs after a
change to the package. Each notebook runs in a fresh ``python3`` kernel (nbclient) whose working
folder is the notebook's own, with figures drawn by the inline backend (``MPLBACKEND`` is removed
from the kernel's environment: Agg would leave ``plt.show()`` cells without their picture).
Cell timings are not recorded, so a rerun changes only what the code printed or drew.
``tests/test_notebooks.py`` executes the same notebooks from scratch with :func:`execute`.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
NOTEBOOKS = REPO / "notebooks"


def notebook_paths(names=None) -> list[Path]:
    """The notebooks to run: ``names`` (paths) or every ``notebooks/*.ipynb``, sorted."""
    if not names:
        paths = sorted(NOTEBOOKS.glob("*.ipynb"))
        if not paths:
            raise ValueError(f"no notebooks in {NOTEBOOKS}")
        return paths
    paths = [Path(n) for n in names]
    for p in paths:
        if p.suffix != ".ipynb":
            raise ValueError(f"{p}: not a notebook (.ipynb)")
        if not p.is_file():
            raise ValueError(f"{p}: no such notebook")
    return paths


def execute(path, cwd=None, timeout: int = 900):
    """Run the notebook at ``path`` in a fresh kernel and return it with its outputs.

    Args:
      path: the ``.ipynb`` file (read, not written).
      cwd: the kernel's working folder (default: the notebook's folder).
      timeout: seconds allowed per cell.

    Returns:
      the executed ``nbformat.NotebookNode``; raises ``nbclient.exceptions.CellExecutionError``
      naming the cell when one fails.
    """
    import nbclient
    import nbformat

    path = Path(path)
    nb = nbformat.read(path, as_version=4)
    for cell in nb.cells:  # from scratch: nothing of an earlier run survives
        if cell.cell_type == "code":
            cell.outputs, cell.execution_count = [], None
            cell.metadata.pop("execution", None)
    env = {k: v for k, v in os.environ.items() if k != "MPLBACKEND"}
    client = nbclient.NotebookClient(
        nb, timeout=timeout, kernel_name="python3", record_timing=False,
        resources={"metadata": {"path": str(cwd or path.parent)}})
    client.execute(env=env)  # the kernel's whole environment (jupyter_client's start_kernel)
    return nb


def error_outputs(nb) -> list:
    """The ``error`` outputs of an executed notebook (empty when every cell ran)."""
    return [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])
            if o.get("output_type") == "error"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("notebooks", nargs="*", help="notebooks to run (default: notebooks/*.ipynb)")
    ap.add_argument("--output-dir", type=Path, default=None,
                    help="write the executed notebooks here instead of over the originals")
    ap.add_argument("--timeout", type=int, default=900, help="seconds allowed per cell")
    a = ap.parse_args(argv)
    import nbformat
    from tqdm import tqdm

    try:
        paths = notebook_paths(a.notebooks)
    except ValueError as exc:
        print(f"run_notebooks: error: {exc}", file=sys.stderr)
        return 2
    if a.output_dir is not None:
        a.output_dir.mkdir(parents=True, exist_ok=True)
    for path in tqdm(paths, desc="notebooks", unit="nb"):
        t0 = time.perf_counter()
        nb = execute(path, timeout=a.timeout)
        errors = error_outputs(nb)
        if errors:
            print(f"{path}: {len(errors)} cell(s) raised", file=sys.stderr)
            return 1
        out = path if a.output_dir is None else a.output_dir / path.name
        nbformat.write(nb, out)
        tqdm.write(f"{out}: {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
