"""``mlmd bench tasks --against CHECKOUT``: every job also run with another checkout's code.

This machine's speed drifts by tens of percent between whole runs, so a change of code is
measured in pairs, as ``--paired`` measures a change of setting: each job runs under both,
back to back, the order alternating. The other checkout's code runs in a process of its
own (:mod:`.against_worker`, started by path so that it imports that checkout's ``mlmd``),
which builds the method's cell from that checkout's own default cell (or ``--cell``) with
the same weights, and runs each job it is sent with its own ``run_job``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path
from typing import IO, Any

#: the bench flags the other checkout builds its method's cell with
FORWARDED = (
    "weights_small",
    "weights_normal",
    "detector_weights_small",
    "detector_weights_normal",
    "backend_mode",
)
WORKER = Path(__file__).with_name("against_worker.py")


def commit_of(checkout: Path) -> str:
    """The checkout's commit (short), or ``unknown`` when git cannot say."""
    git = ["git", "-C", str(checkout), "rev-parse", "--short", "HEAD"]
    done = subprocess.run(git, capture_output=True, text=True, check=False)
    return done.stdout.strip() or "unknown"


class OtherCheckout:
    """A process running bench jobs with the code of ``checkout``, for one method."""

    def __init__(self, checkout: Path, method: str, args: argparse.Namespace, out: Path, runs: Path) -> None:
        self.checkout = Path(checkout).resolve()
        if not (self.checkout / "mlmd" / "__init__.py").is_file() or not (self.checkout / "plugins").is_dir():
            raise ValueError(f"--against {checkout}: not a checkout of mlmd (no mlmd/ and plugins/ in it)")
        self.commit = commit_of(self.checkout)
        folder = out / "against"
        folder.mkdir(parents=True, exist_ok=True)
        settings = {
            "cell": str(args.cell) if args.cell else None,
            "out": str(folder),
            "runs": str(runs / f"{method}-against"),
            "args": {
                k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items() if k in FORWARDED
            },
        }
        self.log = folder / f"{method}.log"
        self._stderr: IO[str] = self.log.open("w")
        self.proc = subprocess.Popen(
            [sys.executable, str(WORKER), str(self.checkout), method, json.dumps(settings)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=self._stderr,
            text=True,
        )
        self.code = Path(self._reply("ready"))  # where its mlmd was imported from

    @property
    def label(self) -> str:
        return f"the code of {self.checkout} ({self.commit})"

    def run(self, folder: Path, job_id: str, state: Path, keep_state: bool):
        """One job with the other checkout's code: its JobResult."""
        from .bench import JobResult

        request = {"folder": str(folder), "job_id": job_id, "state": str(state), "keep_state": keep_state}
        assert self.proc.stdin is not None
        self.proc.stdin.write(json.dumps(request) + "\n")
        self.proc.stdin.flush()
        r = self._reply("result")
        r["readings"] = {int(k): v for k, v in r.get("readings", {}).items()}  # JSON keys are text
        return JobResult(**r)

    def _reply(self, key: str) -> Any:
        """The next JSON line's ``key`` (other output of the other code is passed over)."""
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            if line.startswith("{") and key in (reply := json.loads(line)):
                return reply[key]
        self._stderr.flush()
        tail = self.log.read_text()[-2000:]
        raise RuntimeError(f"--against {self.checkout}: its worker stopped (log {self.log}):\n{tail}")

    def close(self) -> None:
        """Stop the worker (it deactivates its components on the end of its input)."""
        if self.proc.stdin is not None and not self.proc.stdin.closed:
            self.proc.stdin.close()
        try:
            self.proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
        self._stderr.close()
