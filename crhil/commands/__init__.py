"""One module per ``crhil`` subcommand, each with ``register(subparsers)``.

``COMMANDS`` lists them in help order; a new subcommand is a new module here
plus one line in that tuple. The argument types every command shares
(finite numbers, bounded integers, seeds) and the one JSON printer live here
too, so every command rejects the same bad values the same way.
"""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

from crhil.input_limits import SEED_MAX

if TYPE_CHECKING:
    from crhil.model.compiled import BuildEvent

COMMANDS = (
    "crhil.commands.statics",
    "crhil.commands.plan",
    "crhil.commands.plot",
    "crhil.commands.execute",
    "crhil.commands.demo",
    "crhil.commands.bench",
    "crhil.commands.sim",
    "crhil.commands.calibrate",
)



def _json_clean(obj: Any, path: str, bad: dict[str, str]) -> Any:
    if isinstance(obj, bool) or obj is None or isinstance(obj, (str, int)):
        return obj
    if isinstance(obj, float):
        if math.isfinite(obj):
            return obj
        bad[path or "$"] = "nan" if math.isnan(obj) else ("inf" if obj > 0 else "-inf")
        return None
    if isinstance(obj, dict):
        return {k: _json_clean(v, f"{path}.{k}" if path else str(k), bad) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_clean(v, f"{path}[{i}]", bad) for i, v in enumerate(obj)]
    if hasattr(obj, "tolist"):  # numpy scalars and arrays
        return _json_clean(obj.tolist(), path, bad)
    return obj


def strict_json(obj: Any) -> str:
    """``obj`` as strict JSON (RFC 8259): no ``NaN`` or ``Infinity`` tokens.

    Every non-finite number becomes ``null``. If any did and ``obj`` is an
    object, it gains ``"non_finite"``: a map from each such value's path
    (``"lambda[0]"``, ``"loop.cycle_us_p99"``) to ``"nan"``, ``"inf"`` or
    ``"-inf"``, saying why the value is null; and a ``"status"`` of
    ``"non_finite"`` unless it already has a status.
    """
    bad: dict[str, str] = {}
    clean = _json_clean(obj, "", bad)
    if bad and isinstance(clean, dict):
        clean["non_finite"] = bad
        clean.setdefault("status", "non_finite")
    return json.dumps(clean, allow_nan=False)


def print_json(obj: Any) -> None:
    """One strict JSON object on stdout (see :func:`strict_json`)."""
    print(strict_json(obj))  # noqa: T201


def floats(values: Sequence[float]) -> list[float]:
    return [float(v) for v in values]


# ------------------------------------------------------------- argument types


def finite_float(text: str) -> float:
    """argparse type: a finite float (``nan`` and ``inf`` are refused)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"invalid number: {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be a finite number, got {text!r}")
    return value


def float_in(low: float, high: float, *, low_open: bool = False, unit: str = "") -> Callable[[str], float]:
    """argparse type: a finite float in ``[low, high]`` (``(low, high]`` with ``low_open``)."""
    bracket = "(" if low_open else "["
    units = f" {unit}" if unit else ""

    def parse(text: str) -> float:
        value = finite_float(text)
        if value > high or value < low or (low_open and value == low):
            raise argparse.ArgumentTypeError(f"must lie in {bracket}{low:g}, {high:g}]{units}, got {text}")
        return value

    parse.__name__ = "number"
    return parse


def int_in(low: int, high: int) -> Callable[[str], int]:
    """argparse type: an integer in ``[low, high]``."""

    def parse(text: str) -> int:
        try:
            value = int(text, 10)
        except ValueError:
            raise argparse.ArgumentTypeError(f"invalid integer: {text!r}") from None
        if not low <= value <= high:
            raise argparse.ArgumentTypeError(f"must be an integer in [{low}, {high}], got {text}")
        return value

    parse.__name__ = "integer"
    return parse


seed_int = int_in(0, SEED_MAX)
"""argparse type of every ``--seed``: an integer in [0, 2**32 - 1]."""


def refuse_bus_options_with_sim(args: argparse.Namespace) -> None:
    """``--sim`` runs on a private bus of its own: a bus option given with it is an error, not ignored."""
    from crhil.errors import ConfigError

    if not getattr(args, "sim", False):
        return
    given = [flag for flag, key in (("--interface", "interface"), ("--channel", "channel"), ("--bitrate", "bitrate"))
             if getattr(args, key, None) is not None]
    if given:
        raise ConfigError(f"{given[0]} selects a CAN bus, but --sim runs on its own private bus; "
                          f"drop {', '.join(given)} or --sim")


class CompileProgress:
    """One stderr line while the rod model compiles for a new layout.

    On a terminal the line is redrawn every half second with the elapsed
    time; elsewhere (a log, a pipe) each library gets one line when its
    compile starts. Nothing is shown when the cache already holds the model.
    """

    def __init__(self, stream: Any = None) -> None:
        import sys
        import threading

        self._stream = stream if stream is not None else sys.stderr
        self._tty = bool(getattr(self._stream, "isatty", lambda: False)())
        self._lock = threading.Lock()
        self._current: BuildEvent | None = None
        self._started = 0.0
        self._shown: set[tuple[Any, str]] = set()
        self._ticker: threading.Thread | None = None
        self._stop = threading.Event()

    def _text(self, event: BuildEvent, elapsed_s: float) -> str:
        layout = event.layout
        where = f"{layout.n_obstacles} obstacle{'s' if layout.n_obstacles != 1 else ''}, {layout.n_steps} steps"
        size = f", {event.source_bytes / 1e6:.1f} MB of C" if event.source_bytes else ""
        return (f"crhil: compiling the rod model ({where}; first use, cached afterwards): "
                f"{event.kind} library {event.index}/{event.count}{size}, {elapsed_s:.0f} s")

    def __call__(self, event: BuildEvent) -> None:
        import threading
        import time

        with self._lock:
            if event.state == "start":
                if self._current is None or self._current.kind != event.kind:
                    self._started = time.monotonic()
                self._current = event
                if not self._tty:
                    key = (event.layout, event.kind)
                    if key not in self._shown:
                        self._shown.add(key)
                        self._stream.write(self._text(event, 0.0).rsplit(", ", 1)[0] + " ...\n")
                        self._stream.flush()
                    return
                self._draw()
                if self._ticker is None:
                    self._stop.clear()
                    self._ticker = threading.Thread(target=self._tick, name="compile-progress", daemon=True)
                    self._ticker.start()
                return
            if self._current is not None and self._current.kind == event.kind:
                if self._tty:
                    self._draw(final=True)
                self._current = None
                self._stop.set()
                self._ticker = None

    def _draw(self, final: bool = False) -> None:
        import time

        if self._current is None:
            return
        text = self._text(self._current, time.monotonic() - self._started)
        self._stream.write(f"\r{text}\x1b[K" + ("\n" if final else ""))
        self._stream.flush()

    def _tick(self) -> None:
        while not self._stop.wait(0.5):
            with self._lock:
                self._draw()


def show_compile_progress() -> Callable[[], None]:
    """Report every compile of this process on stderr; returns the removal.

    The model module is imported here, not at the top: a command that never
    builds a model keeps its start-up free of CasADi."""
    from crhil.model.compiled import add_build_listener

    return add_build_listener(CompileProgress())
