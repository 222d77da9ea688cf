"""The command line of ``latentpilot-sim``: ``SitlConfig`` and the parser derived from it.

Every setting is declared once, in ``SitlConfig`` (the run) or ``sim_bridge.mavlink.MavlinkConfig`` (the
links, nested in it as ``mavlink``); ``configflags`` builds the flags from those declarations. The MAVLink
flags carry no prefix (``--host``, ``--onboard-port``), the spellings PX4 users and the harnesses use.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

from configflags import add_config_flags, config_from_args, flag
from sim_bridge.lidar import CasterName
from sim_bridge.mavlink.config import MavlinkConfig
from sim_bridge.worlds import WORLD_KINDS

__all__ = ["SitlConfig", "build_arg_parser", "parse_args"]

# MavlinkConfig fields the simulator's command line leaves at their PX4 SITL values.
_MAVLINK_FIXED = (
    "gcs_enabled",
    "sysid",
    "compid",
    "home_lat_deg",
    "home_lon_deg",
    "home_alt_amsl_m",
    "gcs_sitl_extras",
    "max_datagrams_per_service",
)


def _xy(text: str) -> tuple[float, float]:
    parts = text.split(",")
    try:
        x, y = (float(v) for v in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected 'x,y' in metres, got {text!r}") from None
    if not (math.isfinite(x) and math.isfinite(y)):
        raise argparse.ArgumentTypeError(f"expected finite numbers, got {text!r}")
    return x, y


@dataclass(frozen=True)
class SitlConfig:
    """One ``latentpilot-sim`` run: the world, the pacing, the sensors and where their traffic goes.

    Attributes:
        world: world kind.
        seed: world and noise seed.
        spawn_xy_m: home: where the vehicle boots on the floor, ENU m (none: the world's spawn;
            --spawn=-1,2 for a negative x).
        yaw_deg: initial heading, deg from east, CCW.
        speed: sim seconds per wall second.
        duration_s: stop after this many sim seconds (none: run until SIGTERM or Ctrl-C).
        onboard_host: where the onboard link speaks first, the companion computer (PX4 'mavlink start -t';
            none: --host).
        gcs_host: where the GCS link speaks first (none: --host).
        onboard_serial: run the onboard link on a serial line instead of UDP, as PX4 on TELEM2 (baud
            default 921600).
        lidar: simulate the OS1 and send its packets (--no-lidar: run without the LiDAR).
        lidar_host: LiDAR destination, the OS1's udp_dest (none: --host).
        lidar_port: LiDAR UDP destination port.
        lidar_caster: LiDAR ray caster: analytic (closed forms for the worlds' primitives), mujoco
            (mj_multiRay, the reference), auto (analytic where the world allows it).
        metadata: where to write the Ouster sensor metadata JSON.
        perfect_estimate: report ground truth (no noise, no latency).
        summary_json: write the run summary (collisions, modes, counters) here at shutdown, also on
            SIGTERM/SIGINT (none: no summary).
        param_overrides: PX4 parameter overrides at boot, by name (``--param NAME=VALUE``, repeatable).
        mavlink: the MAVLink links: addresses, ports, signing keys.
    """

    world: str = field(
        default="empty",
        metadata=flag(choices=sorted(WORLD_KINDS), metavar="{" + ",".join(sorted(WORLD_KINDS)) + "}"),
    )
    seed: int = 0
    spawn_xy_m: tuple[float, float] | None = field(
        default=None, metadata=flag(name="--spawn", parse=_xy, metavar="X,Y")
    )
    yaw_deg: float = 0.0
    speed: float = 1.0
    duration_s: float | None = field(default=None, metadata=flag(name="--duration"))
    onboard_host: str | None = None
    gcs_host: str | None = None
    onboard_serial: str | None = field(default=None, metadata=flag(metavar="DEVICE[,BAUD]"))
    lidar: bool = True
    lidar_host: str | None = None
    lidar_port: int = 7502
    lidar_caster: CasterName = "auto"
    metadata: Path = Path("out/os1_metadata.json")
    perfect_estimate: bool = False
    summary_json: Path | None = None
    # ``--param`` repeats (NAME=VALUE each), which configflags does not model: a plain argparse flag fills it.
    param_overrides: Mapping[str, float] = field(default_factory=dict, metadata=flag(skip=True))
    # Its flags are added without a prefix, in their own group (see build_arg_parser).
    mavlink: MavlinkConfig = field(default_factory=MavlinkConfig, metadata=flag(skip=True))

    def __post_init__(self) -> None:
        if not (math.isfinite(self.speed) and self.speed > 0):
            raise ValueError(f"speed must be a positive number, got {self.speed}")
        if self.duration_s is not None and not (math.isfinite(self.duration_s) and self.duration_s >= 0):
            raise ValueError(f"duration must be a non-negative number of seconds, got {self.duration_s}")


def build_arg_parser() -> argparse.ArgumentParser:
    """Returns the command-line parser of ``latentpilot-sim``."""
    p = argparse.ArgumentParser(
        prog="latentpilot-sim",
        description=(
            "MuJoCo quadrotor SITL that PX4 clients can fly. Takes a world and a seed; emits PX4-style MAVLink "
            "(onboard link bound on UDP 14580 sending to 14540, GCS link to 14550) and Ouster OS1-64 LEGACY "
            "LiDAR packets (UDP 7502), and writes the sensor metadata JSON."
        ),
    )
    add_config_flags(p, SitlConfig, namespace="sitl")
    add_config_flags(
        p.add_argument_group("MAVLink links"), MavlinkConfig, exclude=_MAVLINK_FIXED, namespace="mavlink"
    )
    p.add_argument(
        "--param",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="PX4 parameter override at boot, repeatable (e.g. COM_OF_LOSS_T=1.0)",
    )
    p.add_argument("--log-level", default="INFO", help="logging level (default: INFO)")
    return p


def _parse_params(items: list[str]) -> dict[str, float]:
    out: dict[str, float] = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"--param expects NAME=VALUE, got {item!r}")
        try:
            out[name.strip()] = float(value)
        except ValueError:
            raise SystemExit(f"--param {name}: {value!r} is not a number") from None
    return out


def parse_args(argv: list[str] | None = None) -> tuple[SitlConfig, str]:
    """Returns the run's config and the log level from a ``latentpilot-sim`` command line.

    An invalid command line exits with status 2 and one line that names the problem.
    """
    parser = build_arg_parser()
    args = parser.parse_args(argv)
    mavlink = config_from_args(parser, args, MavlinkConfig(), namespace="mavlink")
    base = SitlConfig(param_overrides=_parse_params(args.param), mavlink=mavlink)
    return config_from_args(parser, args, base, namespace="sitl"), str(args.log_level)
