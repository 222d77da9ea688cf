"""Configuration of the PX4 SITL MAVLink presentation, and loading of MAVLink 2 signing keys."""

from __future__ import annotations

import os
import stat
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

from configflags import flag

SIGNING_KEY_LEN = 32


@dataclass(frozen=True)
class MavlinkConfig:
    """Ports, ids, home and stream rates of the two MAVLink links, as PX4 SITL instance 0 has them.

    Attributes:
        host: address both links bind to and send to (loopback by default).
        onboard_bind_port: local UDP port of the onboard/API link (PX4: 14580; 0 = OS-assigned).
        onboard_remote_port: where the onboard link speaks first, its remote port (PX4: 14540,
            MAVSDK/MAVROS listen there).
        gcs_enabled: whether the GCS link is opened at all.
        gcs_bind_port: local UDP port of the GCS link (PX4: 18570; 0 = OS-assigned).
        gcs_remote_port: where the GCS link speaks first, its remote port (14550, QGroundControl/MAVProxy).
        sysid: MAVLink system id (MAV_SYS_ID).
        compid: MAVLink component id of the autopilot (MAV_COMP_ID, 1 = AUTOPILOT1).
        onboard_signing_key_path: 32-byte MAVLink 2 signing key file for the onboard link, or None (no
            signing, which MAVSDK needs: it cannot sign).
        gcs_signing_key_path: signing key file for the GCS link, or None (no signing).
        home_lat_deg: latitude of the boot home position (PX4 SITL default, Zurich).
        home_lon_deg: longitude of the boot home position.
        home_alt_amsl_m: altitude of the boot home position above mean sea level.
        onboard_rates_hz: overrides of the onboard link's default stream rates, by message name
            ("ATTITUDE": 200.0); 0 switches a stream off.
        gcs_rates_hz: the same for the GCS link.
        gcs_sitl_extras: add PX4 SITL's 50 Hz extras on the GCS link (LOCAL_POSITION_NED,
            GLOBAL_POSITION_INT, ATTITUDE, ATTITUDE_QUATERNION, ATTITUDE_TARGET, SERVO_OUTPUT_RAW).
        max_datagrams_per_service: bound on the datagrams read per link in one ``service()`` call, so a
            flood cannot stall the simulation loop.
    """

    host: str = "127.0.0.1"
    onboard_bind_port: int = 14580
    onboard_remote_port: int = field(default=14540, metadata=flag(name="--onboard-port"))
    gcs_enabled: bool = True
    gcs_bind_port: int = 18570
    gcs_remote_port: int = field(default=14550, metadata=flag(name="--gcs-port"))
    sysid: int = 1
    compid: int = 1
    onboard_signing_key_path: Path | None = field(
        default=None, metadata=flag(name="--onboard-signing-key", metavar="FILE")
    )
    gcs_signing_key_path: Path | None = field(
        default=None, metadata=flag(name="--gcs-signing-key", metavar="FILE")
    )
    home_lat_deg: float = 47.397742
    home_lon_deg: float = 8.545594
    home_alt_amsl_m: float = 488.0
    # Rate tables have no command-line form (a program that needs one can parse its own).
    onboard_rates_hz: Mapping[str, float] = field(default_factory=dict, metadata=flag(skip=True))
    gcs_rates_hz: Mapping[str, float] = field(default_factory=dict, metadata=flag(skip=True))
    gcs_sitl_extras: bool = True
    max_datagrams_per_service: int = 512


def load_signing_key(path: Path | str) -> bytes:
    """Loads a MAVLink 2 signing key: 32 raw bytes, or 64 hex digits (surrounding whitespace allowed).

    The file must be a regular file that neither group nor others can read or write (``chmod 600``), as for
    an SSH key. The key itself is never put into an error message or a log.

    Raises:
        PermissionError: the file's permissions are too open.
        ValueError: the file is not a regular file or does not hold a 32-byte key.
        OSError: the file cannot be opened (missing, or a symbolic link).
    """
    path = Path(path)
    # O_NOFOLLOW + fstat: the file whose mode is checked is the file read (no symlink swap in between);
    # O_NONBLOCK: a FIFO put in the key's place cannot hang the start-up.
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_NONBLOCK", 0))
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise ValueError(f"signing key {path} is not a regular file")
        if st.st_mode & 0o077:
            raise PermissionError(
                f"signing key {path} has mode {stat.S_IMODE(st.st_mode):o}; it must not be accessible by "
                "group or others (chmod 600)"
            )
        with os.fdopen(fd, "rb", closefd=False) as handle:
            data = handle.read(1024)
    finally:
        os.close(fd)
    if len(data) == SIGNING_KEY_LEN:
        return data
    try:
        text = data.decode("ascii").strip()
        key = bytes.fromhex(text)
    except (UnicodeDecodeError, ValueError):
        key = b""
    if len(key) != SIGNING_KEY_LEN:
        raise ValueError(f"signing key {path} must hold {SIGNING_KEY_LEN} raw bytes or 64 hex digits")
    return key
