"""The one place command-line output goes through: messages, result tables, JSON rows, progress bars, failures."""

from __future__ import annotations

import functools
import json
import logging
import sys
import time
from dataclasses import asdict, dataclass
from typing import Callable


@dataclass(frozen=True)
class Row:
    """One measured figure: what ``vhcap eval`` and ``vhcap bench`` print (``--json``: a list of these)."""

    name: str
    value: float
    unit: str
    note: str = ""


def setup_logging(verbose: bool = False) -> None:
    logging.basicConfig(level=logging.DEBUG if verbose else logging.INFO, format="%(levelname)s %(name)s: %(message)s",
                        stream=sys.stderr)


def say(message: str) -> None:
    """A line for the user (stdout)."""
    print(message, flush=True)


def fail(message: str, code: int = 2) -> int:
    """Print an error for the user (stderr) and return the exit code to use."""
    print(f"error: {message}", file=sys.stderr, flush=True)
    return code


def os_error_text(exc: OSError) -> str:
    """An OS error as a user reads it: the file first, then what went wrong ("rig.toml: No such file or directory"),
    not Python's "[Errno 2] ..." form."""
    what = exc.strerror or str(exc)
    if exc.filename is not None and exc.filename2 is not None:
        return f"{exc.filename} -> {exc.filename2}: {what}"
    if exc.filename is not None:
        return f"{exc.filename}: {what}"
    return what


def guarded(main: Callable[..., int]) -> Callable[..., int]:
    """Wraps a console script's ``main``: an OS error that reaches it (a missing or unreadable file, a full disk)
    ends in one ``error:`` line naming the file and exit code 2, Ctrl-C in 130, never a traceback. Each tool still
    turns its own format errors into ``error:`` lines where it reads the input."""

    @functools.wraps(main)
    def run(argv: list[str] | None = None) -> int:
        try:
            return main(argv)
        except OSError as exc:
            return fail(os_error_text(exc))
        except KeyboardInterrupt:
            return 130

    return run


def not_yet(tool: str, what: str, issue: int) -> int:
    """For tools whose stage does not exist yet: say so and return a non-zero exit code."""
    return fail(f"{tool}: {what} is not implemented yet (tracked in issue {issue})", code=3)


def print_rows(rows: list[Row], *, as_json: bool = False, title: str = "") -> None:
    if as_json:
        print(json.dumps([{k: v for k, v in asdict(r).items() if k != "note" or v} for r in rows], indent=1))
        return
    if title:
        print(title)
    width = max([len(r.name) for r in rows] + [4])
    print(f"{'name':<{width}}  {'value':>12}  unit")
    for r in rows:
        value = f"{r.value:12.4g}" if isinstance(r.value, float) else f"{r.value:>12}"
        print(f"{r.name:<{width}}  {value}  {r.unit}" + (f"   ({r.note})" if r.note else ""))


class Progress:
    """A progress bar on stderr for long offline work (quiet when stderr is not a terminal, except at the end)."""

    def __init__(self, label: str, *, stream=None) -> None:
        stream = sys.stderr if stream is None else stream  # looked up now: tests and callers may redirect stderr
        self.label, self.stream, self.t0 = label, stream, time.perf_counter()
        self.tty = hasattr(stream, "isatty") and stream.isatty()

    def __call__(self, done: int, total: int) -> None:
        if not self.tty and done < total:
            return
        elapsed = time.perf_counter() - self.t0
        eta = elapsed / done * (total - done) if done else 0.0
        bar = "#" * int(30 * done / max(total, 1))
        end = "\n" if done >= total else ""
        self.stream.write(f"\r{self.label} [{bar:<30}] {done}/{total}  {elapsed:5.1f}s elapsed, {eta:5.1f}s left{end}")
        self.stream.flush()


def pair_arg(what: str = "WIDTHxHEIGHT", example: str = "640x480"):
    """An argparse type for ``AxB`` integer pairs (image sizes, board corners), refusing anything else clearly."""
    import argparse

    def parse(text: str) -> tuple[int, int]:
        try:
            a, b = (int(v) for v in text.lower().split("x"))
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what} such as {example}, got {text!r}") from None
        return a, b

    return parse
