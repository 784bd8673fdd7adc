"""Compile the CasADi rod model to C, cache it on disk, and call it.

One shared library per model layout (steps, obstacle count) holds the
CasADi-generated functions and the Newton driver of ``newton.c``. It is
keyed by a hash of everything that shapes the code, so a changed model
never reuses a stale library. Without a C compiler (or with
``CRHIL_NO_COMPILE=1``) the same CasADi functions run on the CasADi VM,
15-25x slower, with a warning.

This module touches the file system and a compiler, but only to build the
math; it keeps no clocks, threads or CAN. One process builds a library at
a time: every builder, in this process or another, takes the target's lock
file first (``_build_lock``), so the tests' and a run's many processes that
want one layout at once compile it once, and the rest wait for it.
"""

from __future__ import annotations

import contextlib
import ctypes
import fcntl
import hashlib
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

from crhil.model import energy, rod
from crhil.model.rod import Layout

_HERE = Path(__file__).resolve().parent
# -ffast-math for FMA and reassociation, but NaN/Inf must stay detectable:
# the Newton driver uses them to reject diverging steps. It is a compile
# flag only: linking with it pulls in crtfastmath.o, which switches the
# whole process to flush-to-zero when the library loads (numpy included).
# -O3 and -fno-semantic-interposition (CasADi's helpers, casadi_sq, _copy,
# _fmax, are global functions, which a shared library may not inline
# otherwise): a warm scenario 2 solve 1.18 M -> 0.76 M instructions
# (callgrind), about 195 -> 120 us of C; the free-space fj 20 % faster.
_CFLAGS = ["-O3", "-march=native", "-ffast-math", "-fno-finite-math-only", "-fno-semantic-interposition",
           "-fPIC"]
_LDFLAGS = ["-shared"]
# The solve library is all `crhil statics` needs; the rest compiles meanwhile.
_LIBRARIES = {"solve": ("fj", "fe", "lambda_ad", "shape"), "full": ("fjt", "measure", "fx"),
              "stability": ("stability", "stability_at_nodes")}

STATUS_NAMES = ("converged", "max_iterations", "singular", "stalled", "non_finite")


class CompiledModelWarning(UserWarning):
    """The compiled model is unavailable; crhil runs on the CasADi VM."""


@dataclass(frozen=True, slots=True)
class BuildEvent:
    """A library this process waits for: ``state`` is "start", "done" or "failed".

    ``index`` / ``count`` place it among the layout's libraries (solve, full,
    stability); ``source_bytes`` is the size of its generated C.
    """

    layout: Layout
    kind: str
    state: str
    index: int
    count: int
    source_bytes: int = 0


_build_listeners: list[Callable[[BuildEvent], None]] = []


def add_build_listener(listener: Callable[[BuildEvent], None]) -> Callable[[], None]:
    """Call ``listener`` whenever this process starts or ends waiting for a
    compile (the CLI shows it on one line); returns its removal."""
    _build_listeners.append(listener)
    return lambda: _build_listeners.remove(listener) if listener in _build_listeners else None


def _notify(layout: Layout, kind: str, state: str, source: Path | None = None) -> None:
    size = source.stat().st_size if source is not None and source.exists() else 0
    event = BuildEvent(layout, kind, state, list(_LIBRARIES).index(kind) + 1, len(_LIBRARIES), size)
    for listener in list(_build_listeners):
        listener(event)


def cache_dir() -> Path:
    """Where compiled libraries live (``CRHIL_CACHE_DIR`` overrides)."""
    env = os.environ.get("CRHIL_CACHE_DIR")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "crhil"


def _compiler() -> str | None:
    if os.environ.get("CRHIL_NO_COMPILE"):
        return None
    for cand in (os.environ.get("CC"), "cc", "gcc", "clang"):
        if cand and shutil.which(cand):
            return shutil.which(cand)
    return None


def _cpu_flags() -> str:
    # -march=native code must not be reused on a different CPU.
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("flags", "Features")):
                return line
    except OSError:
        pass
    return platform.processor()


def _model_key(layout: Layout, compiler: str, kind: str) -> str:
    h = hashlib.sha256()
    sources = [_HERE / "rod.py", _HERE / "newton.c", _HERE / "calls.h", Path(__file__)]
    if kind == "stability":
        sources.append(_HERE / "energy.py")
    for path in sources:
        h.update(path.read_bytes())
    h.update(ca.__version__.encode())
    h.update(repr((layout, kind, platform.machine(), compiler, _cpu_flags(), _CFLAGS, _LDFLAGS)).encode())
    return h.hexdigest()[:20]


def _write_source(functions: list[ca.Function], kind: str, path: Path) -> None:
    """Generated model + call shims (+ the Newton driver for ``solve``) in one file."""
    with tempfile.TemporaryDirectory(dir=path.parent) as tmp:
        gen = ca.CodeGenerator("crhil_model.c", {"with_header": False})
        for f in functions:
            gen.add(f)
        gen.generate(tmp + os.sep)
        text = (Path(tmp) / "crhil_model.c").read_text()
    text += "\n" + (_HERE / "calls.h").read_text() + "\n"
    if kind == "solve":
        # A layout without load solves Lambda(0) = 0 in closed form (rod._fj_at_rest).
        if any(f.name() == "fj_rest" for f in functions):
            text += "#define CRHIL_FJ_REST 1\n"
        text += (_HERE / "newton.c").read_text()
    else:
        text += "".join(f"CRHIL_CALL({f.name()})\n" for f in functions)
    tmp_path = path.with_suffix(f".{os.getpid()}.c")
    tmp_path.write_text(text)
    os.replace(tmp_path, path)


def _compile_command(compiler: str, source: Path, target: Path) -> list[str]:
    # Compile to a private name, then rename: concurrent builders never see
    # half a library, and a detached build finishes even if we exit.
    tmp = f"{target}.{os.getpid()}.tmp"
    obj = f"{target}.{os.getpid()}.o"
    script = (
        f'"{compiler}" {" ".join(_CFLAGS)} -c -o "{obj}" "{source}" && '
        f'"{compiler}" {" ".join(_LDFLAGS)} -o "{tmp}" "{obj}" -lm && rm -f "{obj}" && mv -f "{tmp}" "{target}"'
    )
    return ["sh", "-c", script]


def _lock_path(target: Path) -> Path:
    return target.with_suffix(".lock")


@contextlib.contextmanager
def _build_lock(target: Path, *, wait: bool = True) -> Iterator[bool]:
    """Hold ``target``'s build lock (yields True); without ``wait``, yields False if another builder holds it.

    An advisory ``flock`` on a file beside the target: the kernel drops it
    when its holder exits, so a killed builder never leaves it stuck.
    """
    fd = os.open(_lock_path(target), os.O_CREAT | os.O_RDWR, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | (0 if wait else fcntl.LOCK_NB))
        except BlockingIOError:
            yield False
            return
        yield True
    finally:
        os.close(fd)


# A detached build: under the target's lock, compile unless someone else already has.
_LOCKED_BUILD = (
    "import fcntl, os, subprocess, sys\n"
    "lock, target, *cmd = sys.argv[1:]\n"
    "fd = os.open(lock, os.O_CREAT | os.O_RDWR, 0o644)\n"
    "fcntl.flock(fd, fcntl.LOCK_EX)\n"
    "sys.exit(0 if os.path.exists(target) else subprocess.call(cmd))\n"
)


def _locked_build_command(target: Path, compile_command: list[str]) -> list[str]:
    return [sys.executable, "-c", _LOCKED_BUILD, str(_lock_path(target)), str(target), *compile_command]


class _CallPlan:
    """One CasADi function's ctypes call through a single fresh block per call.

    The block holds the inputs and then the outputs, dense and column-major
    as CasADi lays them out, back to back; the library's
    ``crhil_block_<name>`` (calls.h) finds each in it, so the call passes
    one address. It is a ctypes array seen through numpy: its address costs
    0.1 us, where each ``ndarray.ctypes`` pointer costs about 2 us (that
    per-call plumbing was 45 us of a 150 us ``measure``), and pointer tables
    written from Python cost 2-5 us more per call than the C routine does
    (a scenario 2 plan makes about 1,650 such calls). The outputs are views
    of the block, which nothing else sees: fresh arrays the caller may keep.
    ``entry`` is the function's ``crhil_call_<name>`` (``Backend.entry_address``).
    """

    def __init__(self, fn: ctypes._CFuncPtr, entry: ctypes._CFuncPtr, function: ca.Function,
                 out_shapes: list[tuple[int, ...]]) -> None:
        self._fn = fn
        self.entry = entry
        in_sizes = [int(function.numel_in(i)) for i in range(function.n_in())]
        out_sizes = [int(np.prod(shape)) for shape in out_shapes]
        starts = np.cumsum([0, *in_sizes, *out_sizes])
        n_in = len(in_sizes)
        self._inputs = [slice(int(a), int(b)) for a, b in zip(starts[:n_in], starts[1 : n_in + 1])]
        # Each output as a C-order reshape to the reversed shape, transposed: the
        # same column-major view as ``reshape(shape, order="F")``, a little cheaper.
        self._outputs = [
            (slice(int(a), int(b)), shape[::-1])
            for a, b, shape in zip(starts[n_in:-1], starts[n_in + 1 :], out_shapes)
        ]
        self._buffer = ctypes.c_double * max(int(starts[-1]), 1)

    def __call__(self, inputs: tuple[np.ndarray, ...]) -> list[np.ndarray]:
        buf = self._buffer()
        block = np.frombuffer(buf)
        for sl, value in zip(self._inputs, inputs, strict=True):
            block[sl] = value
        self._fn(ctypes.addressof(buf))
        return [block[sl].reshape(reversed_shape).T for sl, reversed_shape in self._outputs]

    def call_with_matrix(self, first: np.ndarray, rest: tuple[np.ndarray, ...]) -> list[np.ndarray]:
        """``self((first.ravel(order="F"), *rest))`` with the (r, c) ``first`` written in place,
        column-major, without the flat copy."""
        buf = self._buffer()
        block = np.frombuffer(buf)
        rows, cols = first.shape
        block[: rows * cols].reshape(cols, rows).T[...] = first
        for sl, value in zip(self._inputs[1:], rest, strict=True):
            block[sl] = value
        self._fn(ctypes.addressof(buf))
        return [block[sl].reshape(reversed_shape).T for sl, reversed_shape in self._outputs]


class Backend:
    """Evaluates the model functions of one layout, compiled or on the VM.

    Every method takes and returns float64 numpy arrays; outputs are fresh
    copies the caller may keep.
    """

    def __init__(self, layout: Layout) -> None:
        self.layout = layout
        self._functions = rod.build_functions(layout)
        self._by_name = {f.name(): f for f in self._functions}
        self.compiled = False
        self.library_path: Path | None = None
        self._full_lib: ctypes.CDLL | None = None
        self._full_build: subprocess.Popen[bytes] | None = None  # its failure shows when the first use builds again
        self._stability_lib: ctypes.CDLL | None = None
        self._params_address: tuple[np.ndarray | None, int] = (None, 0)
        self._newton_options: dict[tuple[bool, int, float, int, bool], np.ndarray] = {}
        self._compiler = _compiler()
        if self._compiler is None:
            self._fallback("no C compiler found (or CRHIL_NO_COMPILE set)")
            return
        try:
            self._lib = self._library("solve", background=False)
            if not self._target("full").exists():
                self._library("full", background=True)
        except (OSError, RuntimeError) as exc:
            self._fallback(f"compiling the rod model failed: {exc}")
            return
        self.compiled = True
        self.library_path = self._target("solve")
        self._setup_compiled()

    @staticmethod
    def _fallback(reason: str) -> None:
        warnings.warn(
            f"{reason}: the rod model runs on the CasADi VM, 15-25x slower",
            CompiledModelWarning,
            stacklevel=4,
        )

    def _target(self, kind: str) -> Path:
        assert self._compiler is not None
        return cache_dir() / f"crhil_{kind}_{_model_key(self.layout, self._compiler, kind)}.so"

    def _library(self, kind: str, *, background: bool) -> ctypes.CDLL | None:
        """Load the ``kind`` library, building it first if the cache lacks it."""
        assert self._compiler is not None
        target = self._target(kind)
        if not target.exists():
            target.parent.mkdir(parents=True, exist_ok=True)
            source = target.with_suffix(".c")
            funcs = [self._function(n) for n in _LIBRARIES[kind]]
            if kind == "solve" and "fj_rest" in self._by_name:
                funcs.append(self._by_name["fj_rest"])
            if background:
                with _build_lock(target, wait=False) as free:
                    if not free or target.exists():
                        return None  # another builder has it; the first use waits for its lock
                    _write_source(funcs, kind, source)
                # The detached builder takes the lock itself (and finishes even if we exit).
                self._full_build = subprocess.Popen(
                    _locked_build_command(target, _compile_command(self._compiler, source, target)),
                    stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
                )
                return None
            _notify(self.layout, kind, "start")
            with _build_lock(target):
                if not target.exists():
                    _write_source(funcs, kind, source)
                    _notify(self.layout, kind, "start", source)
                    cmd = _compile_command(self._compiler, source, target)
                    proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
                    if proc.returncode != 0 or not target.exists():
                        _notify(self.layout, kind, "failed", source)
                        raise RuntimeError(proc.stderr.strip()[:500] or "no library produced")
            _notify(self.layout, kind, "done", source)
        return ctypes.CDLL(str(target))

    def _function(self, name: str) -> ca.Function:
        """A model function by name; the energy Hessian is built on first use
        (it is not needed by most commands, and building it costs a second)."""
        if name not in self._by_name:
            if name == "stability":
                self._by_name[name] = energy.build_stability(self.layout)
            elif name == "stability_at_nodes":
                self._by_name[name] = energy.build_stability_at_nodes(self.layout)
        return self._by_name[name]

    def _stability(self) -> None:
        if self._stability_lib is None:
            lib = self._library("stability", background=False)
            assert lib is not None
            self._stability_lib = lib
            self._setup_calls(lib, _LIBRARIES["stability"])

    def _full(self) -> ctypes.CDLL:
        if self._full_lib is None:
            if self._full_build is not None:
                if self._full_build.poll() is None:
                    _notify(self.layout, "full", "start", self._target("full").with_suffix(".c"))
                    self._full_build.wait()
                    _notify(self.layout, "full", "done", self._target("full").with_suffix(".c"))
                self._full_build = None
            lib = self._library("full", background=False)
            assert lib is not None
            self._full_lib = lib
            self._setup_calls(lib, _LIBRARIES["full"])
        return self._full_lib

    # -- compiled plumbing -------------------------------------------------
    def _setup_compiled(self) -> None:
        n = self.layout.n_steps
        self._newton = self._lib.crhil_newton
        self._newton.restype = ctypes.c_int
        self._newton.argtypes = [ctypes.c_void_p] * 5
        self._shape_dims = (rod.N_CORE + 5, n + 1)
        self._shape_buffer = ctypes.c_double * ((rod.N_CORE + 5) * (n + 1))
        out_shapes = {
            "fj": [(6,), (6, 6), (12,), (1,)],
            "fj_rest": [(6,), (6, 6), (12,), (1,)],
            "fe": [(6,), (12,), (1,)],
            "fjt": [(6,), (6, 6), (6, 3), (12,), (1,)],
            "measure": [(6,), (6, 9), (4,), (4, 9), (12,)],
            "fx": [(6,), (4,), (12,)],
            "shape": [(rod.N_CORE + 5, n + 1)],
            "lambda_ad": [(6,)],
            "stability": [(6, 6 * n), (6, 6 * n), (6, 6 * max(n - 1, 0)), (1,), (1,), (6, n)],
            "stability_at_nodes": [(6, 6 * n), (6, 6 * n), (6, 6 * max(n - 1, 0)), (1,), (1,), (6, n)],
        }
        self._out_shapes = out_shapes
        self._calls: dict[str, _CallPlan] = {}
        self._setup_calls(self._lib, _LIBRARIES["solve"] + (("fj_rest",) if self.at_rest_closed_form else ()))

    def _setup_calls(self, lib: ctypes.CDLL, names: tuple[str, ...]) -> None:
        for name in names:
            entry = getattr(lib, f"crhil_call_{name}")
            entry.restype = ctypes.c_int
            entry.argtypes = [ctypes.c_void_p, ctypes.c_void_p]
            fn = getattr(lib, f"crhil_block_{name}")
            fn.restype = ctypes.c_int
            fn.argtypes = [ctypes.c_void_p]
            self._calls[name] = _CallPlan(fn, entry, self._function(name), self._out_shapes[name])

    def _call(self, name: str, *inputs: np.ndarray) -> list[np.ndarray]:
        if not self.compiled:
            out = self._function(name)(*inputs)
            if not isinstance(out, (list, tuple)):
                out = [out]
            return [np.array(o, dtype=float) for o in out]
        if name not in self._calls:
            if name in _LIBRARIES["stability"]:
                self._stability()
            else:
                self._full()
        # A fresh buffer every call: one backend serves every model of its
        # layout, ctypes releases the GIL during the call, and the executor,
        # the emulator and calibration's workers call it from their own
        # threads. Shared buffers would let one thread's inputs overwrite
        # another's mid-call. (The C side keeps its work arrays on the stack.)
        return self._calls[name](inputs)

    def load_all(self) -> None:
        """Build every library of this layout that the cache lacks, and load it.

        For a process about to start another that models the same layout
        (``crhil execute --sim`` and its emulator process): the child then
        finds them cached instead of compiling while its parent waits.
        """
        if self.compiled:
            self._full()
            self._stability()

    # -- public evaluation --------------------------------------------------
    def fj(self, lam0: np.ndarray, tau: np.ndarray, params: np.ndarray) -> list[np.ndarray]:
        """F (6,), dF/dLambda(0) (6,6), tip (12,), clearance (1,)."""
        out = self._call("fj", lam0, tau, params)
        out[0] = out[0].reshape(6)
        out[1] = out[1].reshape(6, 6, order="F") if out[1].ndim == 1 else out[1]
        out[2] = out[2].reshape(12)
        out[3] = out[3].reshape(1)
        return out

    @property
    def at_rest_closed_form(self) -> bool:
        """Whether ``fj_rest`` exists: the layout carries no load (no obstacles, no tip wrench)."""
        return "fj_rest" in self._by_name

    def fj_rest(self, tau: np.ndarray, params: np.ndarray) -> list[np.ndarray]:
        """``fj`` at Lambda(0) = 0 in closed form (layouts without load, ``rod._fj_at_rest``)."""
        out = self._call("fj_rest", tau, params)
        return [out[0].reshape(6), out[1].reshape(6, 6, order="F") if out[1].ndim == 1 else out[1],
                out[2].reshape(12), out[3].reshape(1)]

    def fe(self, lam0: np.ndarray, tau: np.ndarray, params: np.ndarray) -> list[np.ndarray]:
        """F (6,), tip (12,), clearance (1,): the residual without sensitivities."""
        out = self._call("fe", lam0, tau, params)
        return [out[0].reshape(6), out[1].reshape(12), out[2].reshape(1)]

    def fjt(self, lam: np.ndarray, tau: np.ndarray, params: np.ndarray) -> list[np.ndarray]:
        """F (6,), F_lambda (6,6), F_tau (6,3), tip (12,), clearance (1,)."""
        out = self._call("fjt", lam, tau, params)
        if self.compiled:  # _CallPlan's outputs have these shapes already
            return out
        return [out[0].reshape(6), out[1].reshape(6, 6), out[2].reshape(6, 3),
                out[3].reshape(12), out[4].reshape(1)]

    def fx(self, lam: np.ndarray, tau: np.ndarray, params: np.ndarray) -> list[np.ndarray]:
        """Residual, excursions and tip at (lambda, tau), without sensitivities."""
        return self._call("fx", lam, tau, params)

    def measure(self, lam: np.ndarray, tau: np.ndarray, params: np.ndarray) -> list[np.ndarray]:
        """F (6,), [F_lambda F_tau] (6,9), excursions (4,), their Jacobian (4,9), tip (12,)."""
        out = self._call("measure", lam, tau, params)
        return [out[0].reshape(6), out[1].reshape(6, 9), out[2].reshape(4),
                out[3].reshape(4, 9), out[4].reshape(12)]

    def shape(self, lam0: np.ndarray, tau: np.ndarray, params: np.ndarray) -> np.ndarray:
        """State at every node, (23, N+1)."""
        states = self._call("shape", lam0, tau, params)[0]
        return states if self.compiled else states.reshape(rod.N_CORE + 5, -1)

    def stability(self, lam0: np.ndarray, tau: np.ndarray, params: np.ndarray) -> list[np.ndarray]:
        """Riccati pivots (6, 6N), Hessian diagonal (6, 6N) and off-diagonal
        (6, 6(N-1)) blocks (scaled), energy (1,) [J], least |d - b| (1,) [m],
        and the scalar LDL^T pivots of each Riccati pivot (6, N)."""
        return self._stability_out(self._call("stability", lam0, tau, params))

    def stability_at_nodes(self, poses: np.ndarray, tau: np.ndarray, params: np.ndarray) -> list[np.ndarray]:
        """``stability`` from the backbone's poses (12, N+1), rows 0:12 of ``shape``
        (``energy.build_stability_at_nodes``), instead of integrating them again."""
        if not self.compiled:
            return self._stability_out(self._call("stability_at_nodes", poses, tau, params))
        if "stability_at_nodes" not in self._calls:
            self._stability()
        # The compiled call takes its inputs column-major as CasADi lays them out.
        return self._calls["stability_at_nodes"].call_with_matrix(poses, (tau, params))

    def _stability_out(self, out: list[np.ndarray]) -> list[np.ndarray]:
        if self.compiled:  # _CallPlan's outputs have these shapes already
            return out
        n = self.layout.n_steps
        return [out[0].reshape(6, 6 * n, order="F"), out[1].reshape(6, 6 * n, order="F"),
                out[2].reshape(6, 6 * max(n - 1, 0), order="F"), out[3].reshape(1), out[4].reshape(1),
                out[5].reshape(6, n, order="F")]

    def entry_address(self, name: str) -> int | None:
        """The address of the compiled ``int crhil_call_<name>(const double **arg, double **res)``
        (calls.h: inputs and outputs dense and column-major, in the function's order), for a
        caller that calls it from its own C (the estimator's kernel); None on the CasADi VM."""
        if not self.compiled:
            return None
        if name not in self._calls:
            self._stability() if name in _LIBRARIES["stability"] else self._full()
        return ctypes.cast(self._calls[name].entry, ctypes.c_void_p).value

    def lambda_ad(self, tau: np.ndarray, params: np.ndarray) -> np.ndarray:
        """Actuation wrench, (6,) [N m, N]."""
        return self._call("lambda_ad", tau, params)[0].reshape(6)

    def newton(
        self,
        guess: np.ndarray,
        guess_is_lambda0: bool,
        tau: np.ndarray,
        params: np.ndarray,
        *,
        max_iterations: int,
        tolerance_n: float,
        max_halvings: int,
        jacobian_guess: np.ndarray | None = None,
        quasi: bool = True,
        with_shape: bool = False,
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """Quasi-Newton for Lambda(0) from a guess of lambda (or of Lambda(0)).

        ``jacobian_guess`` (6, 6), e.g. a neighbour's F_lambda, saves the first
        Jacobian evaluation. ``params`` must be a contiguous float64 array.
        Returns one fresh block laid out as ``NEWTON_OUT`` describes and, with
        ``with_shape`` when it converged collision-free, ``shape`` (23, N+1) at
        its Lambda(0) and tau from the same call (else None): the same numbers
        as ``shape(block[0:6], tau, params)``.
        """
        return self._solve(guess, guess_is_lambda0, tau, params, max_iterations, tolerance_n, max_halvings,
                           jacobian_guess, quasi, with_shape)

    def _solve(self, guess: np.ndarray, guess_is_lambda0: bool, tau: np.ndarray, params: np.ndarray,
               max_iterations: int, tolerance_n: float, max_halvings: int, jacobian_guess: np.ndarray | None,
               quasi: bool, with_shape: bool) -> tuple[np.ndarray, np.ndarray | None]:
        if not self.compiled:
            out = _newton_python(
                self, guess, guess_is_lambda0, tau, params, max_iterations, tolerance_n,
                max_halvings, jacobian_guess, quasi,
            )
            converged = with_shape and out[73] == 0.0 and out[66] > 0.0  # status, clearance (NEWTON_OUT)
            return out, self.shape(out[0:6], tau, params) if converged else None
        # One fresh buffer per call, inputs (and the Jacobian guess) after
        # the output block (thread safety: see ``_call``). It is a ctypes
        # array seen through numpy: its address costs 0.1 us, where every
        # ``ndarray.ctypes`` access costs about 2 us (that was a third of a
        # free solve's Python time). The parameters' address is kept while
        # the same array comes back (one tuple: threads swap it atomically).
        buf = _NEWTON_BUFFER()
        block = np.frombuffer(buf)
        address = ctypes.addressof(buf)
        n = NEWTON_OUT_SIZE
        block[n : n + 6] = guess
        block[n + 6 : n + 9] = tau
        # The options as the block holds them, made once per combination (a
        # tuple's conversion costs a microsecond or two on every solve).
        key = (guess_is_lambda0, max_iterations, tolerance_n, max_halvings, quasi)
        options = self._newton_options.get(key)
        if options is None:
            options = self._newton_options[key] = np.array(key, dtype=float)
        block[n + 9 : n + 14] = options
        j_ptr = None
        if jacobian_guess is not None:
            block[n + 14 : n + 50] = np.asarray(jacobian_guess, dtype=float).T.reshape(36)
            j_ptr = address + 8 * (n + 14)
        known = self._params_address
        if known[0] is not params:
            known = (params, params.ctypes.data)
            self._params_address = known
        if not with_shape:
            self._newton(address + 8 * n, known[1], j_ptr, address, None)
            return block[:n], None
        # The shape in a buffer of its own, as ``shape`` lays it out: a kept point holds
        # views of the block (its tip, its F_lambda), not of the nodes it copied.
        shape_buf = self._shape_buffer()
        self._newton(address + 8 * n, known[1], j_ptr, address, ctypes.addressof(shape_buf))
        if block[73] != 0.0 or block[66] <= 0.0:
            return block[:n], None
        return block[:n], np.frombuffer(shape_buf).reshape(self._shape_dims[::-1]).T


# Layout of the block crhil_newton writes (newton.c).
NEWTON_OUT = {"L0": slice(0, 6), "lam_ad": slice(6, 12), "F": slice(12, 18), "J": slice(18, 54),
              "tip": slice(54, 66), "clear": slice(66, 67), "info": slice(67, 73), "status": 73}
NEWTON_OUT_SIZE = 74
# The output block, the inputs (14) and a Jacobian guess (36, column-major).
_NEWTON_BUFFER = ctypes.c_double * (NEWTON_OUT_SIZE + 50)


def _scaled_norm(res: np.ndarray, length: float) -> float:
    w = np.abs(res) * np.array([1 / length] * 3 + [1.0] * 3)
    return float(np.max(w)) if np.all(np.isfinite(w)) else float("inf")


def _newton_python(
    backend: Backend,
    guess: np.ndarray,
    guess_is_lambda0: bool,
    tau: np.ndarray,
    params: np.ndarray,
    max_iterations: int,
    tol: float,
    max_halvings: int,
    jacobian_guess: np.ndarray | None,
    quasi: bool,
) -> np.ndarray:
    """The VM twin of ``crhil_newton`` in newton.c (same steps, same codes)."""
    length = float(tau[2])
    d = np.array([1 / length] * 3 + [1.0] * 3)
    lam_ad = backend.lambda_ad(tau, params)
    lam0 = np.array(guess, dtype=float) + (0.0 if guess_is_lambda0 else lam_ad)
    counts = {"jac": 0, "res": 0}

    def exact_at(point: np.ndarray, start: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        counts["jac"] += 1
        if start and backend.at_rest_closed_form and not np.any(point):
            res, jac, tip, clear = backend.fj_rest(tau, params)  # as newton.c's eval_fj_at
        else:
            res, jac, tip, clear = backend.fj(point, tau, params)
        return res, jac, tip, clear

    if jacobian_guess is not None:
        res, tip, clear = backend.fe(lam0, tau, params)
        counts["res"] += 1
        jac, exact = np.array(jacobian_guess, dtype=float), False
    else:
        res, jac, tip, clear = exact_at(lam0, start=True)
        exact = True
    a = jac * d[:, None] / d[None, :]
    r = _scaled_norm(res, length)
    it, status = 0, 4 if not np.isfinite(r) else 1
    while np.isfinite(r):
        if r <= tol:
            if exact:
                status = 0
                break
            res, jac, tip, clear = exact_at(lam0)
            a, r, exact = jac * d[:, None] / d[None, :], _scaled_norm(res, length), True
            continue
        if it >= max_iterations:
            status = 1
            break
        try:
            step = np.linalg.solve(a, -res * d)
        except np.linalg.LinAlgError:
            if not exact:
                res, jac, tip, clear = exact_at(lam0)
                a, exact = jac * d[:, None] / d[None, :], True
                continue
            status = 2
            break
        alpha, accepted = 1.0, False
        for _ in range(max_halvings + 1):
            trial = lam0 + alpha * step / d
            if quasi:
                f_t, tip_t, clear_t = backend.fe(trial, tau, params)
                counts["res"] += 1
            else:
                f_t, jac_t, tip_t, clear_t = exact_at(trial)
            rt = _scaled_norm(f_t, length)
            if np.isfinite(rt) and (rt <= (1 - 1e-4 * alpha) * r or rt <= tol):
                accepted = True
                break
            if not exact:
                break
            alpha *= 0.5
        it += 1
        if not accepted:
            if not exact:
                res, jac, tip, clear = exact_at(lam0)
                a, exact = jac * d[:, None] / d[None, :], True
                continue
            status = 3
            break
        if quasi:
            sv, yv = alpha * step, (f_t - res) * d
            ss = float(sv @ sv)
            if ss > 0.0:
                a = a + np.outer(yv - a @ sv, sv) / ss
        else:
            jac = jac_t
            a = jac * d[:, None] / d[None, :]
        exact = not quasi
        lam0, res, tip, clear, r = trial, f_t, tip_t, clear_t, rt
    if not exact:
        jac = a / d[:, None] * d[None, :]
    scaled = jac * d[:, None] / d[None, :]
    try:
        inv = np.linalg.inv(scaled)
        rcond = 1.0 / (np.linalg.norm(scaled, 1) * np.linalg.norm(inv, 1))
        det_sign = float(np.sign(np.linalg.det(scaled)))
    except np.linalg.LinAlgError:
        rcond, det_sign = 0.0, 0.0
    out = np.zeros(NEWTON_OUT_SIZE)
    out[NEWTON_OUT["L0"]] = lam0
    out[NEWTON_OUT["lam_ad"]] = lam_ad
    out[NEWTON_OUT["F"]] = res
    out[NEWTON_OUT["J"]] = np.asarray(jac).reshape(-1, order="F")
    out[NEWTON_OUT["tip"]] = tip
    out[NEWTON_OUT["clear"]] = clear
    out[NEWTON_OUT["info"]] = [it, r, rcond, det_sign, counts["jac"], counts["res"]]
    out[NEWTON_OUT["status"]] = status
    return out
