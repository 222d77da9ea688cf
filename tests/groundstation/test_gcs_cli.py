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


def test_report_and_viewer_flags_come_from_their_configs() -> None:
    from groundstation import report, viewer

    parser = viewer.build_arg_parser()
    argv = ["f.rrd", "--decoder", "d.onnx", "--no-decode", "--decode-every", "3", "--no-open", "--web"]
    args = parser.parse_args([*argv, "--port", "9999", "--web-port", "9091", "--bind", "0.0.0.0"])
    cfg = config_from_args(parser, args, base=viewer.ViewerConfig())
    assert cfg == viewer.ViewerConfig(
        decoder_path=Path("d.onnx"),
        decode=False,
        decode_every=3,
        open_viewer=False,
        web=True,
        grpc_port=9999,
        web_port=9091,
        bind="0.0.0.0",
    )
    assert (
        config_from_args(parser, parser.parse_args(["f.rrd"]), base=viewer.ViewerConfig())
        == viewer.ViewerConfig()
    )
    parser = report.build_arg_parser()
    argv = [
        "f.tlog",
        "--out",
        "o",
        "--world",
        "room",
        "--seed",
        "3",
        "--decoder",
        "d.onnx",
        "--recording",
        "r.rrd",
    ]
    args = parser.parse_args(argv)
    assert args.tlog == Path("f.tlog")
    assert config_from_args(parser, args, base=report.ReportConfig()) == report.ReportConfig(
        out_dir=Path("o"),
        world_kind="room",
        world_seed=3,
        decoder_path=Path("d.onnx"),
        recording_path=Path("r.rrd"),
    )
