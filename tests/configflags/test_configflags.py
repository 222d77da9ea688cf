"""configflags: flags derived from config dataclasses parse into the same configs a caller would build."""

from __future__ import annotations

import argparse
import enum
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import pytest

from configflags import add_config_flags, attribute_docs, config_from_args, config_overrides, flag


class Caster(enum.Enum):
    AUTO = "auto"
    ANALYTIC = "analytic"


@dataclass(frozen=True)
class Inner:
    """The nested part.

    Attributes:
        retry_s: wait after a failed plan.
        seed: the inner seed.
    """

    retry_s: float = 0.0
    seed: int = 7


@dataclass(frozen=True)
class Outer:
    """A run.

    Attributes:
        episodes_per_iteration: rollouts per iteration
            (each on a new layout; 5% of them on val).
        max_episode_s: cap on each rollout (None: no cap; see ``RolloutConfig``).
        guard: the student flies through the guard.
        worlds: layout families flown in turn.
        architecture: the network's shape.
        caster: the LiDAR caster.
        out_dir: where results go.
        inner: nested settings.
    """

    episodes_per_iteration: int = field(default=20, metadata=flag(aliases=("--episodes",)))
    max_episode_s: float | None = None
    guard: bool = True
    worlds: tuple[str, ...] = ()
    architecture: Literal["large", "small"] = "large"
    caster: Caster = Caster.AUTO
    out_dir: Path = Path("out")
    inner: Inner = field(default_factory=Inner)

    def __post_init__(self) -> None:
        if self.episodes_per_iteration < 1:
            raise ValueError(f"episodes_per_iteration must be >= 1, got {self.episodes_per_iteration}")


def _parse(argv: list[str], base: Outer | None = None) -> Outer:
    parser = argparse.ArgumentParser(prog="prog")
    add_config_flags(parser, Outer)
    args = parser.parse_args(argv)
    return config_from_args(parser, args, base or Outer())


def test_no_flags_give_the_base_unchanged() -> None:
    base = Outer(episodes_per_iteration=3, guard=False)
    assert _parse([], base) is base


def test_every_kind_of_field_parses() -> None:
    got = _parse(
        [
            "--episodes",
            "5",
            "--max-episode-s",
            "12.5",
            "--no-guard",
            "--worlds",
            "room, poles,hall",
            "--architecture",
            "small",
            "--caster",
            "analytic",
            "--out-dir",
            "runs/x",
            "--inner-retry-s",
            "0.5",
        ]
    )
    assert got == Outer(
        episodes_per_iteration=5,
        max_episode_s=12.5,
        guard=False,
        worlds=("room", "poles", "hall"),
        architecture="small",
        caster=Caster.ANALYTIC,
        out_dir=Path("runs/x"),
        inner=Inner(retry_s=0.5, seed=7),
    )


def test_flags_override_only_what_is_given_on_a_preset() -> None:
    preset = Outer(episodes_per_iteration=24, max_episode_s=30.0, inner=Inner(seed=3))
    got = _parse(["--episodes-per-iteration", "2", "--max-episode-s", "none", "--guard"], preset)
    assert got == Outer(episodes_per_iteration=2, max_episode_s=None, guard=True, inner=Inner(seed=3))


def test_validation_errors_become_one_line_usage_errors(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        _parse(["--episodes", "0"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "episodes_per_iteration must be >= 1, got 0" in err
    assert "Traceback" not in err


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--architecture", "medium"], "'medium' is not one of large, small"),
        (["--caster", "gpu"], "'gpu' is not one of auto, analytic"),
        (["--episodes", "x"], "invalid int value: 'x'"),
        (["--worlds"], "expected one argument"),
    ],
)
def test_bad_values_are_refused(argv: list[str], message: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        _parse(argv)
    err = capsys.readouterr().err
    assert f"argument {argv[0]}" in err and message in err


def test_help_documents_every_flag_with_its_default(capsys: pytest.CaptureFixture[str]) -> None:
    parser = argparse.ArgumentParser(prog="prog")
    add_config_flags(parser, Outer, defaults=Outer(episodes_per_iteration=24))
    text = parser.format_help()
    flat = " ".join(text.split())
    assert "--episodes-per-iteration EPISODES_PER_ITERATION, --episodes EPISODES_PER_ITERATION" in flat
    assert "rollouts per iteration (each on a new layout; 5% of them on val). (default: 24)" in flat
    assert "--guard, --no-guard" in flat
    assert "cap on each rollout (None: no cap; see 'RolloutConfig'). (default: none)" in flat
    assert "{large,small}" in flat
    assert "--inner-retry-s" in flat and "wait after a failed plan. (default: 0.0)" in flat


def test_an_undocumented_field_is_refused_when_the_parser_is_built() -> None:
    @dataclass(frozen=True)
    class Bare:
        """No attributes section."""

        x: int = 1

    with pytest.raises(TypeError, match=r"Bare\.x has no description"):
        add_config_flags(argparse.ArgumentParser(), Bare)


def test_an_unsupported_type_needs_a_parser() -> None:
    @dataclass(frozen=True)
    class Odd:
        """Odd.

        Attributes:
            table: a mapping.
            ok: parsed by hand.
        """

        table: dict[str, int] = field(default_factory=dict)
        ok: dict[str, str] = field(
            default_factory=lambda: {"b": "2"},
            metadata=flag(
                parse=lambda s: dict(kv.split("=") for kv in s.split(",")),
                show=lambda d: ",".join(f"{k}={v}" for k, v in d.items()),
            ),
        )

    with pytest.raises(TypeError, match=r"Odd\.table: unsupported flag type"):
        add_config_flags(argparse.ArgumentParser(), Odd)
    parser = argparse.ArgumentParser()
    add_config_flags(parser, Odd, exclude=("table",))
    assert config_from_args(parser, parser.parse_args(["--ok", "a=1"]), Odd()).ok == {"a": "1"}
    assert "(default: b=2)" in " ".join(parser.format_help().split())


def test_two_configs_in_one_parser_use_namespaces_and_prefixes() -> None:
    parser = argparse.ArgumentParser()
    add_config_flags(parser, Inner, namespace="a")
    add_config_flags(parser, Inner, namespace="b", prefix="b-", exclude=("retry_s",))
    args = parser.parse_args(["--seed", "1", "--b-seed", "2"])
    assert config_overrides(args, namespace="a") == {"seed": 1}
    assert config_from_args(parser, args, Inner(), namespace="b") == Inner(seed=2)
    with pytest.raises(SystemExit):
        parser.parse_args(["--b-retry-s", "1"])


def test_a_clashing_spelling_is_refused() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--episodes")
    with pytest.raises(argparse.ArgumentError):
        add_config_flags(parser, Outer)


def test_attribute_docs_read_continuations_and_bases() -> None:
    @dataclass(frozen=True)
    class Sub(Inner):
        """Sub.

        Attributes:
            seed (int): overridden here.
        """

    docs = attribute_docs(Sub)
    assert docs["retry_s"] == "wait after a failed plan."
    assert docs["seed"] == "overridden here."
    assert attribute_docs(Outer)["episodes_per_iteration"] == (
        "rollouts per iteration (each on a new layout; 5% of them on val)."
    )


def test_lists_written_space_separated_or_by_repeating_the_flag(capsys: pytest.CaptureFixture[str]) -> None:
    @dataclass(frozen=True)
    class Lists:
        """Lists.

        Attributes:
            sets: the splits flown.
            runs: earlier runs continued.
            only: these scenarios alone (None: all).
        """

        sets: tuple[str, ...] = field(
            default=("train", "test"), metadata=flag(nargs="+", choices=("train", "val", "test"))
        )
        runs: tuple[Path, ...] = field(default=(), metadata=flag(name="--continue-from", nargs="append"))
        only: tuple[int, ...] | None = field(default=None, metadata=flag(nargs="+", show=lambda _: "all"))

    parser = argparse.ArgumentParser()
    add_config_flags(parser, Lists)
    args = parser.parse_args(["--sets", "val", "test", "--continue-from", "a", "--continue-from", "b/c"])
    assert config_from_args(parser, args, Lists()) == Lists(
        sets=("val", "test"), runs=(Path("a"), Path("b/c")), only=None
    )
    assert config_from_args(parser, parser.parse_args(["--only", "3", "1"]), Lists()).only == (3, 1)
    flat = " ".join(parser.format_help().split())
    assert "the splits flown. (default: train test)" in flat
    assert "(default: all)" in flat
    with pytest.raises(SystemExit):
        parser.parse_args(["--sets", "holdout"])
    assert "invalid choice: 'holdout'" in capsys.readouterr().err

    @dataclass(frozen=True)
    class Bad:
        """Bad.

        Attributes:
            n: a number.
        """

        n: int = field(default=1, metadata=flag(nargs="+"))

    with pytest.raises(TypeError, match=r"Bad\.n: flag\(nargs=...\) needs a tuple"):
        add_config_flags(argparse.ArgumentParser(), Bad)
