"""Runs a command pinned to CPU cores with matching thread counts, as on a companion computer's budget.

    python -m hil.pin --cores 0,1 -- latentpilot-onboard ...
    python -m hil.pin --nice -5 -- latentpilot-sim ...      # a real-time process on a shared bench machine

Sets the CPU affinity of this process (inherited by the command and every thread it starts), caps the
thread pools of OpenMP, BLAS and numba at the number of cores (so a library does not start one worker per
host core and oversubscribe the pinned ones), then replaces itself with the command. Pure Python, so it
needs no ``taskset``; being an exec, the command keeps this process id (a harness can signal and wait on it).
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Iterable, Mapping

# Thread-pool sizes read at start-up by the libraries the onboard runtime loads (onnxruntime takes its own
# intra-op count from --threads).
THREAD_ENV_VARS = (
    "OMP_NUM_THREADS",
    "OPENBLAS_NUM_THREADS",
    "MKL_NUM_THREADS",
    "NUMEXPR_NUM_THREADS",
    "NUMBA_NUM_THREADS",
)


def parse_cores(text: str, available: Iterable[int] | None = None) -> list[int]:
    """Parses a core list such as ``0,1`` or ``2-3`` and checks every core is one this process may use.

    Args:
        text: comma-separated cores and inclusive ranges.
        available: the usable cores (default: this process's current affinity).

    Returns:
        The sorted, distinct cores.

    Raises:
        ValueError: the list is empty or malformed, or names a core outside ``available``.
    """
    usable = set(os.sched_getaffinity(0) if available is None else available)
    cores: set[int] = set()
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        lo, sep, hi = part.partition("-")
        try:
            first, last = (int(lo), int(hi)) if sep else (int(lo), int(lo))
        except ValueError:
            raise ValueError(f"bad core list {text!r}: {part!r} is not a core number or range") from None
        if first < 0 or last < first:
            raise ValueError(f"bad core list {text!r}: {part!r} is not a valid range")
        cores.update(range(first, last + 1))
    if not cores:
        raise ValueError(f"bad core list {text!r}: no cores")
    missing = sorted(cores - usable)
    if missing:
        raise ValueError(f"cores {missing} are not available here (usable: {sorted(usable)})")
    return sorted(cores)


def pinned_env(n_cores: int, base: Mapping[str, str] | None = None) -> dict[str, str]:
    """Returns ``base`` (default: this environment) with every thread-pool size set to ``n_cores``."""
    env = dict(os.environ if base is None else base)
    for name in THREAD_ENV_VARS:
        env[name] = str(n_cores)
    return env


def pin_command(cores: Iterable[int] | None, command: list[str], nice: int = 0) -> list[str]:
    """Returns ``command`` prefixed so that it runs pinned to ``cores`` at niceness ``nice`` (this module).

    Args:
        cores: the cores, or None to leave the affinity alone.
        command: the command and its arguments.
        nice: added to the niceness (negative raises the priority and needs root or CAP_SYS_NICE).
    """
    prefix = [sys.executable, "-m", "hil.pin"]
    if cores is not None:
        prefix += ["--cores", ",".join(str(c) for c in cores)]
    if nice:
        prefix += ["--nice", str(nice)]
    return [*prefix, "--", *command]


def main(argv: list[str] | None = None) -> int:
    """Pins, sets the thread counts and execs the command; returns only on an error (exit code 2).

    Returns:
        2 when the arguments are bad or the command cannot be started (otherwise this never returns).
    """
    p = argparse.ArgumentParser(prog="python -m hil.pin", description=__doc__)
    p.add_argument("--cores", default=None, help="cores to run on: '0,1' or '2-3' (default: unchanged)")
    p.add_argument(
        "--nice", type=int, default=0, help="niceness increment; negative (higher priority) needs root"
    )
    p.add_argument("command", nargs=argparse.REMAINDER, help="-- then the command and its arguments")
    args = p.parse_args(argv)
    command = args.command[1:] if args.command[:1] == ["--"] else args.command
    if not command:
        p.error("no command given (put it after --)")
    try:
        cores = parse_cores(args.cores) if args.cores is not None else None
    except ValueError as exc:
        print(f"hil.pin: {exc}", file=sys.stderr)
        return 2
    if args.nice:
        try:
            os.nice(args.nice)
        except PermissionError:
            print(f"hil.pin: --nice {args.nice} needs root (CAP_SYS_NICE)", file=sys.stderr)
            return 2
    env = dict(os.environ)
    if cores is not None:
        os.sched_setaffinity(0, cores)
        env = pinned_env(len(cores))
    try:
        os.execvpe(command[0], command, env)
    except OSError as exc:
        print(f"hil.pin: cannot run {command[0]!r}: {exc}", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
