"""The real robot link: the RAPID socket backend and a fake IRB120 controller (issue 9).

* backend "rapid": streams plans to MlmdComm.mod / MlmdMotion.mod on the controller
  (``plugins/rapid/rapid/``), over the protocol in docs/protocol.md;
* ``mlmd fake-controller``: a fake IRB120 controller on a TCP port, with fault injection.

Heavy work is imported inside the factory and the command, so ``mlmd --help`` stays fast.
"""

from __future__ import annotations

import argparse

from mlmd import hookimpl


def _make_backend(context):  # type: ignore[no-untyped-def]
    from .backend import RapidBackend

    return RapidBackend(context)


@hookimpl
def register_backends(register):  # type: ignore[no-untyped-def]
    register("rapid", _make_backend)


def _setup_fake_controller(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1)")
    parser.add_argument("--port", type=int, default=11000, help="TCP port (default 11000; 0 picks one)")
    parser.add_argument("--queue", type=int, default=16, help="motion queue capacity (default 16)")
    parser.add_argument(
        "--time-scale",
        type=float,
        default=1.0,
        help="wall seconds per robot second (default 1; 0.1 runs ten times faster than real time)",
    )
    parser.add_argument(
        "--home-deg",
        default="0,0,0,0,90,0",
        help="the arm's joint angles at start, degrees (default 0,0,0,0,90,0)",
    )
    parser.add_argument(
        "--faults",
        default="",
        help="faults to inject, comma separated: split, merge, delay_s=S, drop_after=N, restart_after=N, "
        "restart_s=S, error_after=N, busy=N, silent_after=N (N counts motion commands)",
    )


def _run_fake_controller(args: argparse.Namespace) -> int:
    import asyncio
    import sys

    from .fake_controller import FakeConfig, Faults, serve

    try:
        home = tuple(float(v) for v in args.home_deg.split(","))
        config = FakeConfig(
            capacity=args.queue, time_scale=args.time_scale, home_deg=home, faults=Faults.parse(args.faults)
        )
    except ValueError as exc:
        print(f"mlmd fake-controller: {exc}", file=sys.stderr)
        return 2
    try:
        asyncio.run(serve(config, args.host, args.port))
    except KeyboardInterrupt:
        return 0
    except OSError as exc:
        print(f"mlmd fake-controller: cannot listen on {args.host}:{args.port}: {exc}", file=sys.stderr)
        return 1
    return 0


@hookimpl
def register_commands(register):  # type: ignore[no-untyped-def]
    register(
        ("fake-controller",),
        "run a fake IRB120 controller speaking mlmd's RAPID protocol (try a cell with no robot)",
        _setup_fake_controller,
        _run_fake_controller,
    )
