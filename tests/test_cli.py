from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from mlmd import cli


def _args(**kw: object) -> argparse.Namespace:
    return argparse.Namespace(**{"socket": None, "config": None, "state_dir": None, **kw})


def test_the_socket_is_found_in_the_order_documented(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    service = tmp_path / "service.sock"
    monkeypatch.setattr(cli, "SERVICE_SOCKET", service)
    monkeypatch.delenv("MLMD_SOCKET", raising=False)
    monkeypatch.delenv("STATE_DIRECTORY", raising=False)
    assert cli._socket(_args(state_dir=str(tmp_path / "s"))) == tmp_path / "s" / "control.sock"
    service.touch()
    assert cli._socket(_args()) == service  # the systemd service's, when it runs
    assert cli._socket(_args(state_dir=str(tmp_path / "s"))) == tmp_path / "s" / "control.sock"
    monkeypatch.setenv("MLMD_SOCKET", str(tmp_path / "env.sock"))
    assert cli._socket(_args()) == tmp_path / "env.sock"
    assert cli._socket(_args(socket="/x.sock")) == Path("/x.sock")


def test_client_commands_explain_a_missing_daemon(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["status", "--socket", str(tmp_path / "none.sock")]) == 1
    assert "no daemon" in capsys.readouterr().err


def test_a_bad_config_is_reported_with_its_key(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "cell.yaml"
    bad.write_text("name: x\n")
    assert cli.main(["check-config", str(bad)]) == 1
    assert f"{bad}: camera: missing; this key is required" in capsys.readouterr().err


def test_openmp_threads_wait_passively_unless_the_operator_chose(monkeypatch: pytest.MonkeyPatch) -> None:
    import os

    monkeypatch.delenv("OMP_WAIT_POLICY", raising=False)
    cli.main(["plugins"])
    assert os.environ["OMP_WAIT_POLICY"] == "PASSIVE"
    monkeypatch.setenv("OMP_WAIT_POLICY", "ACTIVE")
    cli.main(["plugins"])
    assert os.environ["OMP_WAIT_POLICY"] == "ACTIVE"
