"""``kdqp plan --batch FILE.jsonl [--ray [ADDRESS]]``: plan every request of an NDJSON file.

Each non-blank line of the file is one request document (it may carry an ``"id"``).
Results are written as NDJSON, one :meth:`kdqp.batch.BatchResult.to_json` line per
request as it finishes (``index`` counts the non-blank lines from 0); a line that is not
a JSON object becomes an error result, never a stop. A summary goes to stderr.

Exit codes: 0 every plan ``ok``; 1 some request ended otherwise (``infeasible``,
``solver_failed`` or an error result); 2 unreadable input or bad options.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

from kdqp.batch import InvalidRequest, batch
from kdqp.errors import KdqpError

EXIT_OK, EXIT_PLAN, EXIT_INPUT = 0, 1, 2


def register(plan: argparse.ArgumentParser) -> None:
    """Add the batch options to the ``kdqp plan`` parser."""
    group = plan.add_argument_group("batch planning")
    group.add_argument("--batch", metavar="FILE.jsonl", help="plan every request of an NDJSON "
                       "file ('-': stdin) and write NDJSON results (to -o or stdout)")
    group.add_argument("--ray", metavar="ADDRESS", nargs="?", const="local",
                       help="run the batch on a Ray cluster (ADDRESS such as 'auto' or "
                       "'ray://host:10001'; without one a local cluster starts)")
    group.add_argument("--batch-workers", type=int, metavar="N",
                       help="local worker processes (default: the usable CPUs)")
    group.add_argument("--deadline", type=float, metavar="S",
                       help="wall-time limit of each plan [s]")


def read_lines(stream: IO[str], name: str) -> Iterator[dict[str, Any] | InvalidRequest]:
    """The requests of an NDJSON stream, lazily; a bad line becomes an :class:`InvalidRequest`."""
    def refuse(constant: str) -> Any:
        raise ValueError(f"non-finite number {constant}")

    for number, line in enumerate(stream, start=1):
        if not line.strip():
            continue
        try:
            doc = json.loads(line, parse_constant=refuse)
        except (ValueError, RecursionError) as exc:
            reason = exc.msg if isinstance(exc, json.JSONDecodeError) else str(exc)[:100]
            yield InvalidRequest({"type": "RequestError", "field": "request",
                                  "message": f"{name} line {number} is not valid JSON: {reason}"})
            continue
        if not isinstance(doc, dict):
            yield InvalidRequest({"type": "RequestError", "field": "request", "message":
                                  f"{name} line {number}: a request is a JSON object, not "
                                  f"{type(doc).__name__}"})
            continue
        yield doc


def _open(path: str) -> IO[str]:
    if path == "-":
        return sys.stdin
    try:
        return Path(path).open(encoding="utf-8")
    except OSError as exc:
        raise KdqpError(f"cannot read {path}: {exc.strerror or exc}", field="batch") from None


def run(args: argparse.Namespace) -> int:
    """Run ``kdqp plan --batch`` (see the module docstring); returns the exit code."""
    show = sys.stderr.isatty() if args.progress is None else bool(args.progress)
    ray = args.ray is not None
    tic = time.perf_counter()
    with contextlib.ExitStack() as stack:
        try:
            source = _open(args.batch)
            if source is not sys.stdin:
                stack.enter_context(source)
            out: IO[str] = (stack.enter_context(Path(args.output).open("w", encoding="utf-8"))
                            if args.output else sys.stdout)
            results = stack.enter_context(batch(
                read_lines(source, args.batch), executor="ray" if ray else "local",
                address=None if args.ray in (None, "local") else args.ray,
                max_workers=args.batch_workers, deadline_s=args.deadline, progress=show))
            for rec in results:
                out.write(rec.to_json().decode() + "\n")
                out.flush()
        except (KdqpError, OSError, UnicodeDecodeError) as exc:
            print(f"kdqp plan: error: {exc}", file=sys.stderr)
            return EXIT_INPUT
    return _summary(results.counts, results.done, time.perf_counter() - tic)


def _summary(counts: dict[str, int], done: int, wall: float) -> int:
    parts = ", ".join(f"{counts[k]} {k}" for k in ("ok", "relaxed", "infeasible",
                                                   "solver_failed", "error") if counts.get(k))
    rate = done / wall if wall > 0 else 0.0
    print(f"kdqp plan --batch: {done} requests in {wall:.2f} s ({rate:.1f}/s): "
          f"{parts or 'nothing to plan'}", file=sys.stderr)
    return EXIT_OK if counts.get("ok", 0) == done else EXIT_PLAN
