"""One table of PX4 modes (``onboard.io.px4_modes``) for the onboard link, the ground station and hil."""

from __future__ import annotations

import pytest

from groundstation import px4 as gcs_px4
from hil import px4_client
from onboard.io import autopilot_link, px4_modes
from onboard.io.px4_modes import (
    PX4_MODES,
    px4_custom_mode,
    px4_mode_from_name,
    px4_mode_name,
    split_custom_mode,
)


def test_every_name_round_trips_through_the_custom_mode_word() -> None:
    for name, (main, sub) in PX4_MODES.items():
        word = px4_custom_mode(main, sub)
        assert split_custom_mode(word) == (main, sub)
        assert px4_mode_name(word) == name
        assert px4_mode_from_name(name.lower()) == (main, sub)


def test_names_and_numbers_as_px4_defines_them() -> None:
    assert PX4_MODES["OFFBOARD"] == (6, 0)
    assert PX4_MODES["AUTO.LOITER"] == (4, 3)
    assert PX4_MODES["AUTO.LAND"] == (4, 6)
    assert PX4_MODES["POSCTL.ORBIT"] == (3, 1)
    assert px4_mode_name(0x03040000) == "AUTO.LOITER"
    assert px4_mode_name(px4_custom_mode(4, 7)) == "UNKNOWN(4.7)"
    assert px4_mode_name(px4_custom_mode(6, 1)) == "UNKNOWN(6.1)"  # OFFBOARD has no sub modes


@pytest.mark.parametrize(
    ("name", "message"),
    [
        ("HOVER", "unknown PX4 mode 'HOVER'"),
        ("OFFBOARD.FAST", "PX4 mode OFFBOARD has no sub-modes"),
        ("AUTO.HOVER", "unknown PX4 AUTO sub-mode"),
    ],
)
def test_unknown_names_are_refused_with_what_is_known(name: str, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        px4_mode_from_name(name)


def test_the_link_the_ground_station_and_hil_decode_with_the_same_table() -> None:
    assert autopilot_link.PX4_MODES is px4_modes.PX4_MODES
    assert autopilot_link.px4_mode_name is px4_modes.px4_mode_name
    assert px4_client.px4_mode_name is px4_modes.px4_mode_name
    for name, (main, sub) in PX4_MODES.items():
        word = px4_custom_mode(main, sub)
        assert gcs_px4.px4_mode_name(word) == name
        assert gcs_px4.px4_custom_mode(name) == word
    assert px4_client.PX4_MAIN_MODE["OFFBOARD"] == gcs_px4.PX4_MAIN_MODES["OFFBOARD"] == 6
    assert px4_client.PX4_AUTO_SUB["LAND"] == gcs_px4.PX4_AUTO_SUB_MODES["LAND"] == 6
