"""The ``mlmd`` command line.

Core commands: ``serve``, ``submit``, ``status``, ``jobs``, ``job``, ``confirm``,
``reject``, ``cancel``, ``demo``, ``plugins``, ``check-config``. Plugins add more through
the ``register_commands`` hook (``synth``, ``train ...``, ``bench ...``, ``calibrate ...``,
``fake-controller``), nested under their words.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from mlmd import __version__

SYSTEM_CONFIG = Path("/etc/mlmd/cell.yaml")
#: where the systemd service (StateDirectory=mlmd) keeps its control socket
SERVICE_SOCKET = Path("/var/lib/mlmd/control.sock")

#: Command groups that plugins fill; listed even when empty so `mlmd bench` explains itself.
GROUPS = {
    "train": "train a model on a dataset",
    "bench": "run a benchmark and report what it measured",
    "calibrate": "calibrate the cell camera",
}


def default_config() -> Path:
    """The config a command uses when none is given: /etc/mlmd/cell.yaml, else the
    embedded simulated cell."""
    from mlmd.config import shipped_config

    return SYSTEM_CONFIG if SYSTEM_CONFIG.exists() else shipped_config()


# --------------------------------------------------------------------------- helpers


def _load_cell(path: Path | None) -> Any:
    from mlmd.config import load_cell_config

    return load_cell_config(path or default_config())


def _socket(args: argparse.Namespace) -> Path:
    """The daemon's control socket: --socket, $MLMD_SOCKET, the service's (when neither a
    config nor a state dir is given and the systemd service runs), or the config's."""
    if getattr(args, "socket", None):
        return Path(args.socket)
    if os.environ.get("MLMD_SOCKET"):
        return Path(os.environ["MLMD_SOCKET"])
    told = getattr(args, "config", None) or getattr(args, "state_dir", None)
    if not told and SERVICE_SOCKET.exists():
        return SERVICE_SOCKET
    from mlmd.daemon import control_socket_path, resolve_state_dir

    cell = _load_cell(Path(args.config) if getattr(args, "config", None) else None)
    return control_socket_path(cell, resolve_state_dir(cell, _path(getattr(args, "state_dir", None))))


def _path(value: str | None) -> Path | None:
    return Path(value) if value else None


def _call(args: argparse.Namespace, op: str, **kwargs: Any) -> dict[str, Any]:
    from mlmd.control import call

    return call(_socket(args), op, **kwargs)


def _print(data: Any, as_json: bool) -> None:
    if as_json:
        print(json.dumps(data, indent=2, default=str))


def _when(ts: float) -> str:
    return time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(ts))


# --------------------------------------------------------------------------- commands


def cmd_serve(args: argparse.Namespace) -> int:
    from mlmd.daemon import Daemon
    from mlmd.logs import configure_logging
    from mlmd.plugins import Plugins

    configure_logging(args.log_level)
    cell = _load_cell(_path(args.config))
    daemon = Daemon(cell, Plugins.for_cell(cell), _path(args.state_dir))
    daemon.start()
    daemon.serve_forever()
    return 0


def cmd_submit(args: argparse.Namespace) -> int:
    reply = _call(
        args, "submit", folder=str(Path(args.folder).resolve()), nouns=args.noun or None, task=args.task
    )
    print(reply["job"])
    return 0


def cmd_status(args: argparse.Namespace) -> int:
    reply = _call(args, "status")
    if args.json:
        _print(reply, True)
        return 0
    print(f"mlmd daemon pid {reply['pid']}, cell {reply['cell']} ({reply['config']})")
    print(f"state directory {reply['state_dir']}")
    for kind, name in reply["components"].items():
        print(f"  {kind:13} {name}")
    counts = ", ".join(f"{n} {s}" for s, n in sorted(reply["jobs"].items())) or "no jobs"
    print(f"jobs: {counts}")
    return 0


def cmd_jobs(args: argparse.Namespace) -> int:
    reply = _call(args, "jobs", limit=args.limit)
    if args.json:
        _print(reply["jobs"], True)
        return 0
    for job in reply["jobs"]:
        reason = f"  {job['reason']}" if job["reason"] else ""
        name = job["request"].get("name", "")
        print(f"{job['id']}  {_when(job['created_at'])}  {job['state']:13} {name}{reason}")
    return 0


def cmd_job(args: argparse.Namespace) -> int:
    reply = _call(args, "job", job=args.job)
    if args.json:
        _print(reply, True)
        return 0
    job = reply["job"]
    print(f"job {job['id']}: {job['state']}" + (f" ({job['reason']})" if job["reason"] else ""))
    for t in reply["transitions"]:
        print(f"  {_when(t['at'])}  {t['from'] or '-':12} --{t['outcome']}--> {t['to']:12} {t['detail']}")
    return 0


def cmd_operator(args: argparse.Namespace) -> int:
    op = args.command
    if op == "confirm" and args.task is not None:
        op = "override"
    reply = _call(args, op, job=args.job, task=getattr(args, "task", None))
    print(f"{args.job}: {reply['state']}")
    return 0


def cmd_plugins(args: argparse.Namespace) -> int:
    from mlmd.plugins import Plugins, describe

    plugins = Plugins()
    listing = describe(plugins)
    if args.json:
        _print({"plugins": plugins.plugin_names(), "components": listing}, True)
        return 0
    print("plugins: " + ", ".join(plugins.plugin_names()))
    for kind, names in listing.items():
        print(f"  {kind:15} {', '.join(names) or '(none)'}")
    return 0


def cmd_check_config(args: argparse.Namespace) -> int:
    from mlmd.config import ConfigError
    from mlmd.plugins import REGISTRATION_HOOKS, Plugins

    failed = 0
    for file in args.files:
        try:
            cell = _load_cell(Path(file))
            plugins = Plugins.for_cell(cell)
            for kind in REGISTRATION_HOOKS:
                plugins.choose(cell, kind)
            print(f"{file}: ok ({cell.name})")
        except ConfigError as exc:
            print(f"error: {exc}", file=sys.stderr)
            failed += 1
    return 1 if failed else 0


def cmd_demo(args: argparse.Namespace) -> int:
    from mlmd.demo import run_demo

    state_dir = _path(args.state_dir) or Path(tempfile.mkdtemp(prefix="mlmd-demo-"))
    cell = _load_cell(_path(args.config))
    return run_demo(cell, state_dir, args.task, args.seed, args.lighting, play_operator=not args.no_operator)


# --------------------------------------------------------------------------- parser


def _client_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--socket", help="the daemon's control socket (default: from the config's state dir)")
    p.add_argument("--config", help="cell config, to find the state dir (default: %(default)s)")
    p.add_argument("--state-dir", help="the daemon's state directory")


def build_parser(plugin_commands: list | None = None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="mlmd", description="mlmd: learn a pick-and-place task from one demo"
    )
    parser.add_argument("--version", action="version", version=f"mlmd {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    p = sub.add_parser("serve", help="run the cell controller daemon")
    p.add_argument("--config", help=f"cell config (default: {SYSTEM_CONFIG} if present, else the sim cell)")
    p.add_argument("--state-dir", help="state directory (default: $STATE_DIRECTORY or ~/.local/state/mlmd)")
    p.add_argument("--log-level", default="info", choices=["debug", "info", "warning", "error"])
    p.set_defaults(func=cmd_serve)

    p = sub.add_parser("submit", help="submit a job folder to the daemon")
    p.add_argument("folder", help="a job folder: demo.mp4, scene_rgb.png, scene_depth.png, job.yaml")
    p.add_argument("--noun", action="append", help="a novel noun (task 3), in the demo's order; repeat")
    p.add_argument("--task", type=int, metavar="N", help="task override: a registered task number")
    _client_options(p)
    p.set_defaults(func=cmd_submit)

    for name, helptext, func in (
        ("status", "the daemon's status", cmd_status),
        ("jobs", "list the newest jobs", cmd_jobs),
    ):
        p = sub.add_parser(name, help=helptext)
        p.add_argument("--json", action="store_true")
        if name == "jobs":
            p.add_argument("--limit", type=int, default=20)
        _client_options(p)
        p.set_defaults(func=func)

    p = sub.add_parser("job", help="one job with its transitions")
    p.add_argument("job")
    p.add_argument("--json", action="store_true")
    _client_options(p)
    p.set_defaults(func=cmd_job)

    for name, helptext in (
        ("confirm", "confirm a held job (with --task: override the task)"),
        ("reject", "reject a held job"),
        ("cancel", "cancel a job, stopping the robot"),
    ):
        p = sub.add_parser(name, help=helptext)
        p.add_argument("job")
        if name == "confirm":
            p.add_argument("--task", type=int, metavar="N", help="the task to use (a registered task number)")
        _client_options(p)
        p.set_defaults(func=cmd_operator)

    p = sub.add_parser("demo", help="run one full job on the embedded simulated cell, stage by stage")
    p.add_argument("--config", help="cell config (default: the embedded simulated cell)")
    p.add_argument("--state-dir", help="where to keep the job's record (default: a new temp dir)")
    p.add_argument(
        "--task", type=int, default=1, choices=range(1, 7), metavar="N", help="task to demonstrate"
    )
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--lighting", default="bright", choices=["bright", "dim"])
    p.add_argument(
        "--no-operator",
        action="store_true",
        help="stop at the first hold instead of answering it as the operator would",
    )
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("plugins", help="list plugins and the components they register")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_plugins)

    p = sub.add_parser("check-config", help="validate cell config files")
    p.add_argument("files", nargs="+")
    p.set_defaults(func=cmd_check_config)

    _add_plugin_commands(sub, plugin_commands or [])
    return parser


def _add_plugin_commands(sub: Any, commands: list) -> None:
    groups: dict[tuple[str, ...], Any] = {(): sub}
    parsers: dict[tuple[str, ...], argparse.ArgumentParser] = {}
    for name, helptext in GROUPS.items():
        group = sub.add_parser(name, help=helptext)
        group.set_defaults(func=_group_help(group, name))
        parsers[(name,)] = group
    for command in sorted(commands, key=lambda c: c.path):
        for depth in range(1, len(command.path)):
            prefix = command.path[:depth]
            if prefix not in groups:
                parent = parsers.get(prefix) or groups[prefix[:-1]].add_parser(prefix[-1])
                parsers[prefix] = parent
                groups[prefix] = parent.add_subparsers(dest=f"sub{depth}", metavar="COMMAND")
        p = groups[command.path[:-1]].add_parser(command.path[-1], help=command.help)
        command.setup(p)
        p.set_defaults(func=command.run)


def _group_help(parser: argparse.ArgumentParser, name: str) -> Any:
    def run(args: argparse.Namespace) -> int:
        if parser._subparsers is None:
            print(f"mlmd {name}: no plugin installed provides a '{name}' command yet", file=sys.stderr)
            return 2
        parser.print_help()
        return 2

    return run


def main(argv: list[str] | None = None) -> int:
    # OpenMP threads that wait by spinning stall torch whenever another process holds a
    # core (a 2-thread detector measured 2149 ms a scene that way, 84 ms on 1 thread); set
    # before any plugin loads torch, and only where the operator has not chosen otherwise
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    from mlmd.memory import keep_freed_memory

    keep_freed_memory()  # before the first large buffer (see mlmd.memory)
    from mlmd.components import StageError
    from mlmd.config import ConfigError
    from mlmd.control import ControlError
    from mlmd.daemon import DaemonError
    from mlmd.plugins import PluginError, Plugins

    try:
        errors: list[str] = []
        plugin_commands = Plugins().commands(errors)
        for error in errors:
            print(f"warning: {error}", file=sys.stderr)
        args = build_parser(plugin_commands).parse_args(argv)
        if not getattr(args, "func", None):
            build_parser(plugin_commands).print_help()
            return 2
        if args.command != "serve":  # the daemon logs every stage; other commands print their own
            from mlmd.logs import configure_logging

            configure_logging("warning")
        return int(args.func(args) or 0)
    except (ConfigError, ControlError, DaemonError, PluginError, StageError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
