"""``latentpilot-gcs``'s link flags come from ``MonitorConfig`` (configflags), every old spelling kept."""

from __future__ import annotations

from pathlib import Path

import pytest

from configflags import config_from_args
from groundstation.gcs_cli import build_arg_parser
from groundstation.monitor import MonitorConfig


def _config(argv: list[str]) -> MonitorConfig:
    parser = build_arg_parser()
    args = parser.parse_args(argv)
    return config_from_args(parser, args, base=MonitorConfig(url=f"udpin:{args.host}:{args.port}"))


def test_defaults_listen_on_the_gcs_port() -> None:
    cfg = _config([])
    assert cfg.url == "udpin:0.0.0.0:14550"
    assert cfg.system_id == 1
    assert cfg.signing_key_path is None


def test_old_spellings_set_the_config_fields() -> None:
    cfg = _config(["--port", "14551", "--sysid", "3", "--signing-key", "k.key"])
    assert (cfg.url, cfg.system_id, cfg.signing_key_path) == ("udpin:0.0.0.0:14551", 3, Path("k.key"))
    assert _config(["--url", "udpout:10.0.0.2:14550", "--port", "1"]).url == "udpout:10.0.0.2:14550"
    assert _config(["--system-id", "7"]).system_id == 7


def test_help_documents_every_link_flag() -> None:
    text = build_arg_parser().format_help()
    for spelling in (
        "--url",
        "--sysid",
        "--signing-key",
        "--port",
        "--host",
        "--tlog",
        "--no-tlog",
        "--command",
    ):
        assert spelling in text


def test_a_bad_number_is_one_line_not_a_traceback(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        build_arg_parser().parse_args(["--sysid", "one"])
    assert exc.value.code == 2
    assert "--sysid" in capsys.readouterr().err
