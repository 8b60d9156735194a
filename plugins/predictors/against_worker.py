"""The other side of ``mlmd bench tasks --against CHECKOUT``: runs bench jobs with the code
of another checkout of mlmd, one per request line on stdin, one JSON line back each.

Run by path, never imported: it must import ``mlmd`` and ``mlmd_plugins`` from the
checkout given, not from the installation that started it. So the editable install's
import hook is dropped and a folder of two links (``mlmd`` and ``mlmd_plugins`` into the
checkout) goes first on ``sys.path``, before anything of mlmd is imported.

Usage: ``python against_worker.py CHECKOUT METHOD SETTINGS_JSON``; then lines of
``{"folder": ..., "job_id": ..., "state": ..., "keep_state": ...}`` on stdin.
"""

from __future__ import annotations

import json
import shutil
import sys
import tempfile
from pathlib import Path


def use_checkout(checkout: Path) -> Path:
    """Make ``import mlmd`` / ``import mlmd_plugins`` load the checkout's code; returns the
    folder of links that does it (removed at the end)."""
    links = Path(tempfile.mkdtemp(prefix="mlmd-against-"))
    (links / "mlmd").symlink_to(checkout / "mlmd")
    (links / "mlmd_plugins").symlink_to(checkout / "plugins")
    finders = [f for f in sys.meta_path if "editable" not in getattr(f, "__name__", "") + type(f).__module__]
    sys.meta_path[:] = finders
    sys.path.insert(0, str(links))
    return links


def main() -> int:
    checkout, method, settings = Path(sys.argv[1]).resolve(), sys.argv[2], json.loads(sys.argv[3])
    links = use_checkout(checkout)
    try:
        return _serve(checkout, method, settings)
    finally:
        shutil.rmtree(links, ignore_errors=True)


def _serve(checkout: Path, method: str, settings: dict) -> int:
    """Build the method's setup with the checkout's bench and run the jobs asked for."""
    import argparse

    from mlmd_plugins.predictors import bench

    import mlmd
    from mlmd.logs import configure_logging
    from mlmd.plugins import Plugins

    if not Path(mlmd.__file__).resolve().is_relative_to(checkout):
        print(f"mlmd came from {mlmd.__file__}, not from {checkout}", file=sys.stderr)
        return 2
    configure_logging("warning")
    _as_its_cli_would()
    from mlmd_plugins.synthetic import default_cell_path

    out = Path(settings["out"])
    args = argparse.Namespace(**settings["args"])
    base = Path(settings["cell"]) if settings["cell"] else default_cell_path()  # the checkout's own
    cell, data = bench.method_cell(base, method, args, out)
    setup = bench.build_setup(f"{method}-against", cell, data, Path(settings["runs"]))
    plugins = Plugins.for_cell(setup.cell)
    print(json.dumps({"ready": str(Path(mlmd.__file__).resolve().parent)}), flush=True)
    try:
        for line in sys.stdin:
            job = json.loads(line)
            r = bench.run_job(
                setup, plugins, Path(job["folder"]), job["job_id"], Path(job["state"]), job["keep_state"]
            )
            print(json.dumps({"result": r.__dict__}), flush=True)
    finally:
        for component in setup.components.values():
            getattr(component, "deactivate", lambda: None)()
    return 0


def _as_its_cli_would() -> None:
    """Set the process up as the checkout's own ``mlmd`` command does before a job: its
    allocator settings, where it has them (a checkout before session 21 has none)."""
    try:
        from mlmd.memory import keep_freed_memory
    except ImportError:
        return
    keep_freed_memory()


if __name__ == "__main__":
    sys.exit(main())
