"""The simulated Ouster OS1's configuration and the sensor metadata JSON it serves.

``LidarConfig`` holds what a real OS1 could be set to (beams, columns, rate, beam angles, range limits, noise,
UDP profile); ``make_sensor_info`` turns it into the metadata an OS1 with that configuration reports, which
both the simulator (``sim_bridge.lidar``) and every consumer read the beam geometry from.
"""

from __future__ import annotations

import math
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Final, Literal

import numpy as np
import numpy.typing as npt
import ouster.sdk.core as core

__all__ = [
    "FRAME_ID_MODULO",
    "LidarConfig",
    "UdpProfile",
    "make_sensor_info",
    "metadata_json",
    "write_metadata",
]

FRAME_ID_MODULO: Final = 65536
"""Frame ids on the wire wrap at 16 bits."""
_NS_PER_S: Final = 1_000_000_000
# Ouster's lidar modes: (columns, rate) pairs the firmware offers.
_LIDAR_MODES: Final = {(512, 10), (512, 20), (1024, 10), (1024, 20), (2048, 10), (4096, 5)}
_BEAM_COUNTS: Final = (16, 32, 64, 128)
_COLUMNS_PER_PACKET: Final = (1, 2, 4, 8, 16)
_RANGE_BITS: Final = {"LEGACY": 20, "RNG19_RFL8_SIG16_NIR16": 19}

UdpProfile = Literal["LEGACY", "RNG19_RFL8_SIG16_NIR16"]


@dataclass(frozen=True)
class LidarConfig:
    """Simulated Ouster OS1 parameters (defaults: the thesis's OS1-64, table A.1).

    Attributes:
        beams: Number of beams (rows of the range image).
        columns: Columns per frame (measurements per revolution).
        rate_hz: Frames per second; ``(columns, rate_hz)`` must be an Ouster lidar mode such as 512x10.
        altitude_max_deg: Elevation of the top beam; beams are spaced uniformly down to ``altitude_min_deg``.
        altitude_min_deg: Elevation of the bottom beam.
        azimuth_offsets_deg: Per-beam azimuth offsets, repeated over the beams. The default is the
            four-beam pattern of the ouster-sdk design values for an OS-1-64 (a real unit's calibration
            differs slightly); ``(0.0,)`` gives an unstaggered sensor.
        max_range_m: Farther returns are reported as no return (range 0), as on the real sensor.
        min_range_m: Nearer returns are reported as range 0 (the window blind zone).
        range_noise_sigma_m: Standard deviation of the Gaussian range noise (datasheet 1-sigma: 1.5 cm).
        dropout_prob: Probability that a pixel with a valid return is reported as no return.
        udp_profile: Lidar UDP profile; LEGACY (no packet header, 12,608-byte packets for 64x16) by default.
        columns_per_packet: Columns in one UDP packet.
        udp_port_lidar: Destination port recorded in the metadata (the sender's default too).
        lidar_origin_to_beam_origin_mm: Distance from the lidar axis to the beam origin; the SDK's value for
            OS-1 units (15.806 mm).
        lidar_to_sensor_z_mm: Height of the lidar frame above the sensor frame origin (Ouster: 36.18 mm); the
            lidar frame is also turned 180 deg about z, so the connector (lidar +x) points to sensor -x.
        serial_number: Serial number written into the metadata.
        init_id: Initialization id written into the metadata (and the packets of non-LEGACY profiles).
        initial_frame_id: Frame id of the first frame; ids then increment and wrap at 65536.
    """

    beams: int = 64
    columns: int = 512
    rate_hz: int = 10
    altitude_max_deg: float = 22.5
    altitude_min_deg: float = -22.5
    azimuth_offsets_deg: tuple[float, ...] = (3.164, 1.055, -1.055, -3.164)
    max_range_m: float = 120.0
    min_range_m: float = 0.3
    range_noise_sigma_m: float = 0.015
    dropout_prob: float = 0.001
    udp_profile: UdpProfile = "LEGACY"
    columns_per_packet: int = 16
    udp_port_lidar: int = 7502
    lidar_origin_to_beam_origin_mm: float = 15.806
    lidar_to_sensor_z_mm: float = 36.18
    serial_number: int = 992_100_000_064
    init_id: int = 1
    initial_frame_id: int = 0

    def __post_init__(self) -> None:
        """Rejects configurations that no OS1 could have or that the packet format cannot carry."""
        self._check_scan_pattern()
        self._check_ranges()
        self._check_metadata_fields()

    def _check_scan_pattern(self) -> None:
        if self.beams not in _BEAM_COUNTS:
            raise ValueError(f"beams must be one of {_BEAM_COUNTS}, got {self.beams}")
        if (self.columns, self.rate_hz) not in _LIDAR_MODES:
            modes = ", ".join(f"{c}x{r}" for c, r in sorted(_LIDAR_MODES))
            raise ValueError(f"{self.columns}x{self.rate_hz} is not an Ouster lidar mode ({modes})")
        if self.columns_per_packet not in _COLUMNS_PER_PACKET:
            raise ValueError(f"columns_per_packet must be one of {_COLUMNS_PER_PACKET}")
        if not (-90.0 < self.altitude_min_deg < self.altitude_max_deg < 90.0):
            raise ValueError("need -90 < altitude_min_deg < altitude_max_deg < 90 (degrees)")
        if len(self.azimuth_offsets_deg) == 0 or self.beams % len(self.azimuth_offsets_deg) != 0:
            raise ValueError("azimuth_offsets_deg must be a non-empty pattern whose length divides beams")
        if any(not math.isfinite(a) or abs(a) >= 45.0 for a in self.azimuth_offsets_deg):
            raise ValueError("azimuth offsets must be finite and smaller than 45 deg")

    def _check_ranges(self) -> None:
        if self.udp_profile not in _RANGE_BITS:
            raise ValueError(f"udp_profile must be one of {sorted(_RANGE_BITS)}, got {self.udp_profile!r}")
        wire_max_m = ((1 << _RANGE_BITS[self.udp_profile]) - 1) / 1000.0
        if not (0.0 < self.max_range_m <= wire_max_m):
            raise ValueError(f"max_range_m must be in (0, {wire_max_m}] for {self.udp_profile}")
        if not (0.0 <= self.min_range_m < self.max_range_m):
            raise ValueError("need 0 <= min_range_m < max_range_m")
        if not (math.isfinite(self.range_noise_sigma_m) and self.range_noise_sigma_m >= 0.0):
            raise ValueError("range_noise_sigma_m must be finite and >= 0")
        if not (0.0 <= self.dropout_prob < 1.0):
            raise ValueError("dropout_prob must be in [0, 1)")

    def _check_metadata_fields(self) -> None:
        if not (0 < self.udp_port_lidar < 65536):
            raise ValueError("udp_port_lidar must be in 1..65535")
        if not (0.0 <= self.lidar_origin_to_beam_origin_mm < 100.0):
            raise ValueError("lidar_origin_to_beam_origin_mm must be in [0, 100)")
        if not math.isfinite(self.lidar_to_sensor_z_mm):
            raise ValueError("lidar_to_sensor_z_mm must be finite")
        if not (0 <= self.serial_number < (1 << 40)):
            raise ValueError("serial_number must fit in 40 bits (the packet header field)")
        if not (0 <= self.init_id < (1 << 24)):
            raise ValueError("init_id must fit in 24 bits (the packet header field)")
        if not (0 <= self.initial_frame_id < FRAME_ID_MODULO):
            raise ValueError("initial_frame_id must be in 0..65535")

    @property
    def lidar_mode(self) -> str:
        """Ouster lidar mode string, e.g. ``"512x10"``."""
        return f"{self.columns}x{self.rate_hz}"

    @property
    def frame_period_ns(self) -> int:
        """Duration of one revolution in nanoseconds."""
        return _NS_PER_S // self.rate_hz

    @property
    def packets_per_frame(self) -> int:
        """Number of lidar packets per frame."""
        return self.columns // self.columns_per_packet

    def altitude_angles_deg(self) -> npt.NDArray[np.float64]:
        """Beam elevations, top beam first, uniformly spaced (thesis table A.1)."""
        return np.linspace(self.altitude_max_deg, self.altitude_min_deg, self.beams)

    def azimuth_angles_deg(self) -> npt.NDArray[np.float64]:
        """Per-beam azimuth offsets, the configured pattern tiled over the beams."""
        reps = self.beams // len(self.azimuth_offsets_deg)
        return np.tile(np.asarray(self.azimuth_offsets_deg, dtype=np.float64), reps)


def make_sensor_info(config: LidarConfig | None = None) -> core.SensorInfo:
    """Builds the metadata a real OS1 with this configuration would report.

    The result is normalised through its own JSON, so ``core.SensorInfo(metadata_json(info)) == info``.

    Args:
        config: Sensor configuration; the default OS1-64 in 512x10 when omitted.

    Returns:
        The sensor metadata (beam angles, transforms, data format and config).
    """
    cfg = config if config is not None else LidarConfig()
    info = core.SensorInfo.from_default(core.LidarMode(cfg.lidar_mode))
    azimuth_deg = cfg.azimuth_angles_deg()
    info.format.pixels_per_column = cfg.beams
    info.format.columns_per_packet = cfg.columns_per_packet
    info.format.udp_profile_lidar = core.UDPProfileLidar[cfg.udp_profile]
    # The destagger shift is the integer column equivalent of each beam's azimuth offset, relative to the
    # beam that trails most; the SDK's OS-1-64 design values follow exactly this rule ({9, 6, 3, 0} at 512).
    shift = np.rint((azimuth_deg - azimuth_deg.min()) * cfg.columns / 360.0).astype(int)
    info.format.pixel_shift_by_row = [int(s) for s in shift]
    info.beam_altitude_angles = [float(a) for a in cfg.altitude_angles_deg()]
    info.beam_azimuth_angles = [float(a) for a in azimuth_deg]
    info.lidar_origin_to_beam_origin_mm = cfg.lidar_origin_to_beam_origin_mm
    beam_to_lidar = np.eye(4)
    beam_to_lidar[0, 3] = cfg.lidar_origin_to_beam_origin_mm
    info.beam_to_lidar_transform = beam_to_lidar
    lidar_to_sensor = np.diag([-1.0, -1.0, 1.0, 1.0])
    lidar_to_sensor[2, 3] = cfg.lidar_to_sensor_z_mm
    info.lidar_to_sensor_transform = lidar_to_sensor
    info.prod_line = f"OS-1-{cfg.beams}"
    info.sn = cfg.serial_number
    info.init_id = cfg.init_id
    info.fw_rev = "v2.5.3"
    info.image_rev = "sim_bridge.lidar"
    info.client_version = core.client_version()
    sensor_config = info.config
    sensor_config.lidar_mode = core.LidarMode(cfg.lidar_mode)
    sensor_config.udp_profile_lidar = core.UDPProfileLidar[cfg.udp_profile]
    sensor_config.columns_per_packet = cfg.columns_per_packet
    # The parser treats port 0 as "lidar stream off" and drops the profile, so the port must be real.
    sensor_config.udp_port_lidar = cfg.udp_port_lidar
    info.config = sensor_config
    # Parsing our own JSON fills the derived fields exactly as any consumer will see them.
    return core.SensorInfo(info.to_json_string())


def metadata_json(info: core.SensorInfo) -> str:
    """Returns the metadata JSON (the string an OS1 serves at ``/api/v1/sensor/metadata``)."""
    return str(info.to_json_string())


def write_metadata(path: str | os.PathLike[str], info: core.SensorInfo) -> Path:
    """Writes the metadata JSON atomically (temporary file in the same folder, then rename).

    Args:
        path: Destination file.
        info: Sensor metadata, e.g. from ``make_sensor_info``.

    Returns:
        The destination path.
    """
    dest = Path(path)
    text = metadata_json(info)
    # The default destination is out/, which a fresh clone does not have.
    dest.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{dest.name}.", suffix=".tmp", dir=dest.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as handle:
            handle.write(text)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp_name, dest)
    except BaseException:
        Path(tmp_name).unlink(missing_ok=True)
        raise
    return dest
