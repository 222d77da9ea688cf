"""Long fuzz run of every outside-facing parser: N inputs each, crashes and hangs counted, a JSON summary.

Run from the repository root (the documented run, ~25 min of one core)::

    nice .venv/bin/python -m benchmarks.fuzz_parsers --inputs 100000 --out docs/results/fuzz_parsers.json

The harnesses and input generators are gathered by ``benchmarks/fuzz_targets.py`` (the CI's short run in
``tests/fuzz`` uses the same ones through hypothesis). Inputs are seeded mutational fuzzing rather than
coverage-guided: a CRC-protected protocol is explored far better by building valid messages with hostile field
values than by flipping bits, and a seed makes every run reproducible (``--seed``; a finding prints the input).

Each target runs in a child process, so that a native crash (a segfault in pymavlink's, ouster-sdk's or
numpy's C code) or a native hang is seen by the parent instead of taking the run down:

* crash: the harness raised (an unexpected exception, or the property was broken: see ``FuzzFailure``), or
  the child died; the input is kept (hex, first 4 KiB) with the traceback, and the harness is rebuilt;
* hang: one input (with its recovery probe) ran past ``--time-limit`` (SIGALRM), or the child stopped
  reporting progress for ``--watchdog`` seconds (killed, counted, restarted on the remaining inputs).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import multiprocessing as mp
import os
import platform
import random
import struct
import sys
import tempfile
import time
import traceback
from collections import Counter
from dataclasses import asdict, is_dataclass
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

from benchmarks.fuzz_targets import FuzzHang, Target, all_targets, time_limit

_MAX_REPORTS = 10
_PROGRESS_EVERY = 250


def _signature(exc: BaseException) -> str:
    """Where an exception came from: its type and the innermost frame (to deduplicate reports)."""
    tb = traceback.extract_tb(exc.__traceback__)
    where = f"{Path(tb[-1].filename).name}:{tb[-1].lineno}" if tb else "?"
    return f"{type(exc).__name__} at {where}"


def _harness_stats(harness: Any) -> dict[str, Any]:
    """Counters that show how deep the inputs reached (accepted vs rejected, per reason)."""
    for attr in ("ap", "link", "asm"):
        obj = getattr(harness, attr, None)
        if obj is None:
            continue
        counters = getattr(obj, "counters", None) or getattr(obj, "stats", None)
        if isinstance(counters, dict):
            return dict(counters)
        if is_dataclass(counters) and not isinstance(counters, type):
            return asdict(counters)
    mon = getattr(harness, "mon", None)
    if mon is not None:
        return {"ignored": mon.state.ignored_messages, **mon.state.message_counts}
    outcomes = getattr(harness, "outcomes", None)
    return dict(outcomes) if outcomes is not None else {}


def _child(
    target_name: str, inputs: int, seed: str, limit_s: float, pipe: Connection, input_file: str
) -> None:
    """Runs ``inputs`` inputs of one target, reporting progress and findings through ``pipe``."""
    logging.disable(logging.CRITICAL)  # handler tracebacks are collected, not logged
    target: Target = all_targets()[target_name]
    rng = random.Random(f"{seed}:{target_name}")
    fd = os.open(input_file, os.O_RDWR | os.O_CREAT, 0o600)
    harness = target.make()
    crashes = hangs = 0
    reports: dict[str, dict[str, Any]] = {}
    stats: Counter[str] = Counter()
    max_input_s = 0.0
    t0 = time.perf_counter()
    for i in range(inputs):
        data = target.generate(rng)
        # Kept where the parent can read it if this process dies in native code.
        os.pwrite(fd, struct.pack("<I", len(data)) + data, 0)
        t_in = time.perf_counter()
        try:
            with time_limit(limit_s):
                harness.feed(data)
                if (i + 1) % target.check_every == 0:
                    harness.check()
        except FuzzHang as exc:
            hangs += 1
            _report(reports, f"hang: {exc}", exc, data)
            harness = _rebuild(target, harness, stats)
        except Exception as exc:
            crashes += 1
            _report(reports, _signature(exc), exc, data)
            harness = _rebuild(target, harness, stats)
        max_input_s = max(max_input_s, time.perf_counter() - t_in)
        if (i + 1) % _PROGRESS_EVERY == 0:
            pipe.send(("progress", i + 1))
    stats.update(_harness_stats(harness))
    harness.close()
    os.close(fd)
    pipe.send(
        (
            "done",
            {
                "inputs": inputs,
                "crashes": crashes,
                "hangs": hangs,
                "wall_s": time.perf_counter() - t0,
                "max_input_s": max_input_s,
                "findings": list(reports.values()),
                "parser_counters": dict(stats),
            },
        )
    )


def _rebuild(target: Target, harness: Any, stats: Counter[str]) -> Any:
    stats.update({k: v for k, v in _harness_stats(harness).items() if isinstance(v, int)})
    with contextlib.suppress(Exception):  # a broken harness is replaced, whatever state it is in
        harness.close()
    return target.make()


def _report(reports: dict[str, dict[str, Any]], key: str, exc: BaseException, data: bytes) -> None:
    entry = reports.get(key)
    if entry is not None:
        entry["count"] += 1
        return
    if len(reports) >= _MAX_REPORTS:
        return
    reports[key] = {
        "kind": key,
        "count": 1,
        "message": str(exc)[:2000],
        "traceback": "".join(traceback.format_exception(exc))[-4000:],
        "input_len": len(data),
        "input_hex": data[:4096].hex(),
    }


def run_target(
    name: str, inputs: int, seed: str, limit_s: float, watchdog_s: float, log: Any = sys.stderr
) -> dict[str, Any]:
    """Fuzzes one target in child processes (restarted after a native crash or hang) and returns its record."""
    ctx = mp.get_context("fork")
    done = 0
    crashes = hangs = 0
    findings: list[dict[str, Any]] = []
    counters: Counter[str] = Counter()
    max_input_s = 0.0
    restarts = 0
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="fuzz_parsers_") as tmp:
        input_file = os.path.join(tmp, "current_input")
        while done < inputs and restarts <= 5:
            parent_end, child_end = ctx.Pipe(duplex=False)
            proc = ctx.Process(
                target=_child,
                args=(name, inputs - done, f"{seed}:{restarts}", limit_s, child_end, input_file),
                daemon=True,
            )
            proc.start()
            child_end.close()
            progress = 0
            result: dict[str, Any] | None = None
            while True:
                if parent_end.poll(watchdog_s):
                    try:
                        kind, payload = parent_end.recv()
                    except EOFError:
                        break  # the child died
                    if kind == "progress":
                        progress = payload
                        if progress % 10_000 == 0:
                            rate = (done + progress) / (time.perf_counter() - t0)
                            print(f"  {name}: {done + progress} inputs, {rate:.0f}/s", file=log, flush=True)
                        continue
                    result = payload
                    break
                hangs += 1  # no progress for watchdog_s: stuck in native code
                findings.append({"kind": "hang: no progress (native)", **_last_input(input_file)})
                proc.kill()
                break
            proc.join(timeout=10)
            if result is not None:
                done += int(result["inputs"])
                crashes += int(result["crashes"])
                hangs += int(result["hangs"])
                findings.extend(result["findings"])
                counters.update(result["parser_counters"])
                max_input_s = max(max_input_s, float(result["max_input_s"]))
                break
            if proc.exitcode not in (None, 0) and proc.exitcode != -9:
                crashes += 1
                findings.append({"kind": f"child died, exit code {proc.exitcode}", **_last_input(input_file)})
            # Skip the input that killed it: the progress count is at most _PROGRESS_EVERY behind.
            done += progress + 1
            restarts += 1
    wall_s = time.perf_counter() - t0
    return {
        "parser": all_targets()[name].parser,
        "inputs": done,
        "crashes": crashes,
        "hangs": hangs,
        "wall_s": round(wall_s, 2),
        "inputs_per_s": round(done / wall_s, 1) if wall_s > 0 else None,
        "max_input_s": round(max_input_s, 4),
        "restarts": restarts,
        "findings": findings,
        "parser_counters": dict(counters),
    }


def _last_input(path: str) -> dict[str, Any]:
    try:
        raw = Path(path).read_bytes()
        n = struct.unpack("<I", raw[:4])[0]
        data = raw[4 : 4 + n]
    except (OSError, struct.error):
        return {"input_hex": None}
    return {"input_len": len(data), "input_hex": data[:4096].hex()}


def main(argv: list[str] | None = None) -> int:
    """Command line entry; exits 1 if any target had a crash or a hang."""
    targets = all_targets()
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--inputs", type=int, default=100_000, help="inputs per target (default 100000)")
    parser.add_argument("--targets", nargs="*", choices=sorted(targets), help="default: all")
    parser.add_argument("--seed", default="1", help="run seed (any string)")
    parser.add_argument("--time-limit", type=float, default=2.0, help="per-input limit, s (a hang past it)")
    parser.add_argument("--watchdog", type=float, default=60.0, help="native-hang limit without progress, s")
    parser.add_argument("--out", type=Path, default=Path("out/fuzz/fuzz_parsers.json"), help="JSON summary")
    args = parser.parse_args(argv)
    names = args.targets or list(targets)
    summary: dict[str, Any] = {
        "command": "python -m benchmarks.fuzz_parsers "
        + " ".join(argv if argv is not None else sys.argv[1:]),
        "seed": args.seed,
        "inputs_per_target": args.inputs,
        "time_limit_s": args.time_limit,
        "python": platform.python_version(),
        "machine": f"{platform.machine()}, {os.cpu_count()} CPUs",
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "targets": {},
    }
    t0 = time.perf_counter()
    for name in names:
        print(f"{name}: {args.inputs} inputs", file=sys.stderr, flush=True)
        record = run_target(name, args.inputs, args.seed, args.time_limit, args.watchdog)
        summary["targets"][name] = record
        print(
            f"{name}: {record['inputs']} inputs, {record['crashes']} crashes, {record['hangs']} hangs, "
            f"{record['wall_s']:.0f} s, {record['inputs_per_s']:.0f} inputs/s",
            file=sys.stderr,
            flush=True,
        )
        # Written after every target, so an interrupted run keeps what it measured.
        summary["wall_s"] = round(time.perf_counter() - t0, 1)
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(summary, indent=1) + "\n")
    bad = sum(r["crashes"] + r["hangs"] for r in summary["targets"].values())
    print(f"summary: {args.out}; {bad} crashes + hangs in total", file=sys.stderr)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
