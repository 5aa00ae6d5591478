"""The compiled kernels of a process: numba's JIT, or one ahead-of-time (AOT) extension module that needs only
numpy at run time.

The kernel modules (`MODULES`) decorate their loops with `njit` from here, and each names the functions that
Python calls in a table `SIGNATURES` (name -> numba signature). `build()` compiles every table's functions,
with everything they call, into CPython extension modules with numba.pycc, from the same njit functions:
one for the entries compiled without numba's reference counting (`_nrt=False`), one for the others. The
modules live in a cache directory under file names that hash the kernel sources, the versions of Python,
numpy and numba, and the CPU. A process resolves its mode once, at the first `njit`: when the modules for the
current key exist (and FALCONET_KERNELS is not "jit"), every table entry is a module's function and numba is
never imported; otherwise every kernel is numba's `njit(cache=True)`. docs/kernels.md, "Ahead-of-time
kernels", says who builds it and what each process loads.
"""

from __future__ import annotations

import contextlib
import fcntl
import functools
import hashlib
import importlib
import importlib.machinery
import importlib.util
import logging
import os
import sys
import sysconfig
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger("falconet.kernels")

MODULES = (
    "policy_store.kernels",
    "policy_store.exact_index",
    "agent_node.learner",
    "world_server.rng",
    "world_server.sensing",
    "world_server.domains.minefield",
)
"""The modules whose `SIGNATURES` tables the AOT module exports (their njit functions come from `njit` here): the
field's, the learner's, and the worlds' (seeding, sensing, the minefield sonar)."""
EXTENSION = "falconet_kernels"
EXTENSION_NO_REFCOUNT = "falconet_kernels_norc"
"""The module of the entries compiled without reference counting: pycc sets that for a whole module."""
EXTENSIONS = (EXTENSION, EXTENSION_NO_REFCOUNT)
"""Both modules, in the order a process loads them; it needs both."""
ENV_MODE = "FALCONET_KERNELS"
"""'auto' (the default): the AOT module when it is built for the current key, else numba JIT; 'jit': numba JIT."""
ENV_DIR = "FALCONET_KERNEL_DIR"
"""The cache directory of the AOT modules; default $XDG_CACHE_HOME/falconet/kernels (~/.cache/falconet/kernels)."""
BUILD_TIMEOUT = 900.0  # seconds a build may take (about 50 s of wall time on the shared 2-core machine)


@dataclass(frozen=True)
class Mode:
    """How this process runs its kernels: `module` and `no_refcount` are the loaded AOT modules, or None with
    `reason` saying why the kernels are numba JIT."""

    module: Any
    reason: str
    no_refcount: Any = None

    @property
    def name(self) -> str:
        return "aot" if self.module is not None else "jit"


def cache_dir() -> Path:
    """Where the AOT modules are kept: $FALCONET_KERNEL_DIR, else the user cache directory."""
    if os.environ.get(ENV_DIR):
        return Path(os.environ[ENV_DIR])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "falconet" / "kernels"


@functools.cache
def key() -> str:
    """The hash that names the AOT module: the kernel modules' sources and this file, Python, numpy, numba
    (its version file, read without importing it) and the CPU's flags (the module is compiled for this CPU)."""
    h = hashlib.sha256()
    for name in (*MODULES, __name__):
        h.update(_source(name))
    numba_spec = importlib.util.find_spec("numba")
    if numba_spec is None or numba_spec.origin is None:
        raise RuntimeError("numba is not installed")
    h.update(Path(numba_spec.origin).with_name("_version.py").read_bytes())
    h.update(f"{sys.version} {np.__version__} {sysconfig.get_platform()} {_cpu_flags()}".encode())
    return h.hexdigest()[:20]


def module_path(extension: str = EXTENSION) -> Path:
    """The file of AOT module `extension` (EXTENSION or EXTENSION_NO_REFCOUNT) for the current key."""
    return cache_dir() / f"{extension}-{key()}{importlib.machinery.EXTENSION_SUFFIXES[0]}"


def _built() -> bool:
    """Whether both AOT modules exist for the current key."""
    return all(module_path(extension).exists() for extension in EXTENSIONS)


def failure_path() -> Path:
    """The note a failed build leaves (its reason), so later processes name it and launches do not retry."""
    return cache_dir() / f"{EXTENSION}-{key()}.failed"


@functools.cache
def mode() -> Mode:
    """This process's kernels, resolved once: the AOT modules if they are built for the current key."""
    setting = os.environ.get(ENV_MODE, "auto")
    if setting not in ("auto", "jit"):
        raise ValueError(f"{ENV_MODE} must be 'auto' or 'jit', got {setting!r}")
    if setting == "jit":
        return Mode(None, f"{ENV_MODE}=jit")
    paths = [module_path(extension) for extension in EXTENSIONS]
    missing = [p for p in paths if not p.exists()]
    if missing:
        failed = failure_path()
        if failed.exists():
            return Mode(None, f"the ahead-of-time build failed: {failed.read_text().strip()} ({failed})")
        return Mode(
            None, f"no ahead-of-time module for these sources at {missing[0]} (`falconet build-kernels` builds it)"
        )
    try:
        module, no_refcount = (_load(name, path) for name, path in zip(EXTENSIONS, paths))
    except ImportError as exc:
        return Mode(None, f"the ahead-of-time module {exc.path} does not load: {exc}")
    return Mode(module, "", no_refcount)


def _load(name: str, path: Path) -> Any:
    """Import the extension module `name` from `path` (ImportError, with its path, if it does not load)."""
    loader = importlib.machinery.ExtensionFileLoader(name, str(path))
    spec = importlib.util.spec_from_file_location(name, path, loader=loader)
    assert spec is not None
    try:
        module = importlib.util.module_from_spec(spec)
        loader.exec_module(module)
    except ImportError as exc:
        raise ImportError(str(exc), path=str(path)) from exc
    return module


def symbol(module: str, name: str) -> str:
    """The AOT module's name for function `name` of kernel module `module`."""
    return f"{module.replace('.', '_')}__{name}"


class Internal:
    """A kernel of the AOT mode that is not in its module's SIGNATURES: compiled only into the entry points that
    call it, so Python cannot call it; `py_func` is the Python function."""

    def __init__(self, func: Callable[..., Any]) -> None:
        self.py_func = func
        functools.update_wrapper(self, func)

    def __call__(self, *args: Any) -> Any:
        raise RuntimeError(
            f"{self.py_func.__module__}.{self.py_func.__name__} is not an entry point of the ahead-of-time kernels: "
            "add it to its module's SIGNATURES (and the module to aot.MODULES) to call it from Python"
        )


NO_REFCOUNT: set[tuple[str, str]] = set()
"""(module, name) of every kernel decorated with `_nrt=False`: build() exports those of SIGNATURES into
EXTENSION_NO_REFCOUNT. Everything such a kernel calls must be `inline="always"`: a call to a reference-counted
kernel would leave that module with an undefined NRT symbol, which build() reports."""


def njit(*, cache: bool = True, **options: Any) -> Callable[[Callable[..., Any]], Any]:
    """The kernel decorator: numba's `njit(cache=cache, **options)` in JIT mode; in AOT mode the AOT module's
    function for an entry point of SIGNATURES (compiled with pycc's options, reference counting on unless
    `_nrt=False`), an `Internal` for any other kernel."""

    def decorate(func: Callable[..., Any]) -> Any:
        if options.get("_nrt") is False:
            NO_REFCOUNT.add((func.__module__, func.__name__))
        m = mode()
        if m.module is None:
            import numba

            return numba.njit(cache=cache, **options)(func)
        module = m.no_refcount if (func.__module__, func.__name__) in NO_REFCOUNT else m.module
        compiled = getattr(module, symbol(func.__module__, func.__name__), None)
        return compiled if compiled is not None else Internal(func)

    return decorate


def entry_point(func: Any, signature: str) -> Callable[..., Any]:
    """The function to call for kernel `func` with `signature` (its SIGNATURES entry): in JIT mode numba's
    compiled entry point for that one signature (no type dispatch per call), in AOT mode the module's function.
    The caller passes exactly the signature's types."""
    return func if mode().module is not None else func.compile(signature)


# ---------------------------------------------------------------------------------------------------- build


def build() -> Path:
    """Compile every SIGNATURES entry of MODULES into the AOT modules and return module_path().

    Runs in a process in JIT mode (FALCONET_KERNELS=jit; `ensure_built` starts one): the exported functions
    are the modules' njit functions themselves, those of NO_REFCOUNT into EXTENSION_NO_REFCOUNT (compiled
    without reference counting, as numba's `_nrt=False`), the others into EXTENSION. Compiles into a temporary
    directory beside the targets, loads the reference-count-free module once (an undefined NRT symbol there
    names a kernel that should be inline="always") and renames it, then the other module, into place: a
    reader that finds module_path() finds both whole."""
    if mode().module is not None:
        raise RuntimeError(f"build() needs a process in JIT mode ({ENV_MODE}=jit)")
    import shutil  # here, not at the top: every process imports this module, few build
    import tempfile
    import warnings

    from numba.core import codegen

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # pycc's pending-deprecation notice
        from numba.pycc import CC

    # The AOT code generator targets the host CPU model by name only; give it the host's feature flags as
    # numba's JIT does, so the module is compiled exactly for the CPU it runs on (key() includes the CPU).
    codegen.AOTCPUCodegen._customize_tm_features = codegen.CPUCodegen._get_host_cpu_features  # type: ignore[method-assign]
    ccs = {EXTENSION: CC(EXTENSION), EXTENSION_NO_REFCOUNT: CC(EXTENSION_NO_REFCOUNT)}
    ccs[EXTENSION_NO_REFCOUNT].use_nrt = False
    for name in MODULES:
        mod = importlib.import_module(name)
        for func_name, signature in mod.SIGNATURES.items():
            extension = EXTENSION_NO_REFCOUNT if (name, func_name) in NO_REFCOUNT else EXTENSION
            ccs[extension].export(symbol(name, func_name), signature)(getattr(mod, func_name))
    target = module_path()
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".build-", dir=target.parent))
    try:
        for cc in ccs.values():
            cc.target_cpu = "host"
            cc.output_dir = str(tmp)
            cc.compile()
        no_refcount = tmp / ccs[EXTENSION_NO_REFCOUNT].output_file
        try:
            _load(EXTENSION_NO_REFCOUNT, no_refcount)
        except ImportError as exc:
            raise RuntimeError(
                f"the kernels compiled without reference counting ({sorted(NO_REFCOUNT)}) call a kernel that is "
                f'not inline="always": {exc}'
            ) from exc
        os.replace(no_refcount, module_path(EXTENSION_NO_REFCOUNT))
        os.replace(tmp / ccs[EXTENSION].output_file, target)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return target


def ensure_built(force: bool = False) -> tuple[Path | None, str]:
    """Build the AOT module for the current key in a child process unless it exists; returns (its path, "") or
    (None, the reason it is not there). A failed build leaves `failure_path()` with its reason, and later calls
    report it without building again unless `force` (`falconet build-kernels` forces). Concurrent callers take
    a lock file: one builds, the others wait and find the module."""
    import subprocess

    target, failed = module_path(), failure_path()
    if _built():
        return target, ""
    if failed.exists() and not force:
        return (
            None,
            f"the ahead-of-time build failed earlier: {failed.read_text().strip()} ({failed}; `falconet build-kernels` tries again)",
        )
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        with _locked(cache_dir() / f"{EXTENSION}-{key()}.lock"):
            if _built():
                return target, ""
            start = time.monotonic()
            log.info("building the ahead-of-time kernels into %s", target)
            env = {**os.environ, ENV_MODE: "jit"}
            proc = subprocess.run(
                [sys.executable, "-c", f"from {__name__} import _build_child; _build_child()"],
                env=env,
                capture_output=True,
                text=True,
                timeout=BUILD_TIMEOUT,
            )
            if proc.returncode == 0 and _built():
                failed.unlink(missing_ok=True)
                log.info("built the ahead-of-time kernels in %.1f s", time.monotonic() - start)
                return target, ""
            lines = [line for line in proc.stderr.splitlines() if line.strip()]
            reason = lines[-1] if lines else f"the build process exited with status {proc.returncode}"
            failed.write_text(reason + "\n")
    except (OSError, subprocess.TimeoutExpired) as exc:
        reason = f"{type(exc).__name__}: {exc}"
    return None, f"the ahead-of-time build failed: {reason}"


def _build_child() -> None:
    """build() in the child of ensure_built: a failure ends it with its reason as the last line of stderr."""
    try:
        build()
    except Exception as exc:  # the reason goes to the caller, whatever failed (compiler, disk, numba)
        print(f"{type(exc).__name__}: {' '.join(str(exc).split())}", file=sys.stderr)
        sys.exit(1)


@contextlib.contextmanager
def _locked(path: Path) -> Iterator[None]:
    with open(path, "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def _source(module: str) -> bytes:
    """The source of kernel module `module`, found from its top-level package's location without importing any
    package: a package's __init__ may import kernel modules, whose `njit` would resolve mode() inside key()."""
    top, *rest = module.split(".")
    spec = importlib.util.find_spec(top)
    if spec is None or not spec.submodule_search_locations:
        raise RuntimeError(f"kernel module {module} not found")
    for location in spec.submodule_search_locations:
        path = Path(location).joinpath(*rest).with_suffix(".py")
        if path.exists():
            return path.read_bytes()
    raise RuntimeError(f"kernel module {module} not found")


def _cpu_flags() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith(("flags", "Features")):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return ""
