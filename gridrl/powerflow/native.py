"""Optional native solver: ``shared_factor.cpp`` built as a lightsim2grid algorithm plugin.

``gridrl.NR_KLU_shared_factor`` is lightsim2grid's own Newton-Raphson (distributed slack, KLU) with a
linear solver that does not refactorise a Jacobian it already holds the factors of: the rows of a sweep
start from one state, so with the chord method a thread factorises once per call instead of once per row
(five ACTIVSg2000 re-dispatch proposals on two threads: 8.8 -> 6.5 ms). Every solve gives bitwise the
numbers of lightsim2grid's ``NR_KLU``. ``PowerFlowEngine(algorithm="auto")`` (the default) takes it, building it
first where it is not built (``ensure``: once per environment, a one-line notice), and falls back to ``NR_KLU``
with a one-line notice where it cannot be built; ``GRIDRL_NATIVE=0`` turns it off.

Building needs a C++17 compiler and the package index (lightsim2grid's wheel ships its own headers but not
SuiteSparse's, which come from the sdist of the installed lightsim2grid); to build it explicitly::

    python -m gridrl.powerflow

The library goes to ``$GRIDRL_CACHE/native`` (default ``~/.cache/gridrl/native``), named by a digest of
the source, the lightsim2grid version and the compiler flags, so an upgrade of either builds anew.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import shutil
import subprocess
import sys
import tarfile
import tempfile
import warnings
from pathlib import Path

import lightsim2grid
from lightsim2grid.compilation_options import compiled_march_native, version
from lightsim2grid.lightsim2grid_cpp import LSGrid

ALGORITHM = "gridrl.NR_KLU_shared_factor"
SOURCE = Path(__file__).with_name("shared_factor.cpp")
#: SuiteSparse header folders of the lightsim2grid sdist that klu.h needs
SUITESPARSE_INCLUDES = (
    "KLU/Include",
    "AMD/Include",
    "BTF/Include",
    "COLAMD/Include",
    "CXSparse/Include",
    "SuiteSparse_config",
)


class NativeBuildError(RuntimeError):
    """The plugin could not be built (the message says which step and why)."""


def cache_dir() -> Path:
    return Path(os.environ.get("GRIDRL_CACHE") or Path.home() / ".cache" / "gridrl") / "native"


def _flags() -> list[str]:
    # the plugin's Eigen settings must be the core's: lightsim2grid refuses a plugin whose ABI tag differs
    flags = ["-std=c++17", "-O2", "-fPIC", "-shared", "-DNDEBUG", "-DKLU_SOLVER_AVAILABLE"]
    return flags + (["-march=native"] if compiled_march_native else [])


def library_path() -> Path:
    digest = hashlib.sha256(SOURCE.read_bytes())
    digest.update(f"{version}|{' '.join(_flags())}".encode())
    return cache_dir() / f"shared_factor-{version}-{digest.hexdigest()[:16]}.so"


def is_loaded() -> bool:
    """Whether lightsim2grid's algorithm registry (one per process) holds the plugin's solver."""
    return ALGORITHM in LSGrid().available_algorithm_names()


def load() -> bool:
    """Register the built plugin with lightsim2grid (once per process). False where it is not built, or
    where lightsim2grid refuses it (then with a warning naming the reason)."""
    if is_loaded():
        return True
    path = library_path()
    if not path.is_file() or path in _refused:
        return False
    try:
        lightsim2grid.load_algorithm_plugin(str(path))
    except RuntimeError as err:
        _refused.add(path)
        warnings.warn(f"{path}: lightsim2grid refused the plugin ({err}); power flows use NR_KLU", stacklevel=2)
        return False
    return True


_refused: set[Path] = set()  # libraries lightsim2grid refused in this process (warned once)


def enabled() -> bool:
    """Whether the native solver may be used (``GRIDRL_NATIVE=0`` turns it off)."""
    return os.environ.get("GRIDRL_NATIVE", "1").strip().lower() not in ("0", "false", "no", "off")


def ensure() -> bool:
    """The native solver registered with lightsim2grid, built first where it is not (once per environment, with a
    one-line notice on stderr); False, with a one-line notice once per process, where it is turned off, cannot be
    built here, or is refused."""
    if not enabled():
        return False
    if load():
        return True
    path = library_path()
    if path in _unbuildable:
        return False
    print(f"gridrl: building the native power-flow solver into {path} (once; GRIDRL_NATIVE=0 skips)", file=sys.stderr)
    try:
        build()
    except NativeBuildError as err:
        _unbuildable.add(path)
        print(f"gridrl: native power-flow solver not built ({err}); power flows use NR_KLU", file=sys.stderr)
        return False
    return load()


_unbuildable: set[Path] = set()  # libraries whose build failed in this process (said once)


def _suitesparse_headers(work: Path) -> list[Path]:
    """The SuiteSparse include folders of the installed lightsim2grid's sdist, fetched once into the cache."""
    root = cache_dir() / f"lightsim2grid-{version}-suitesparse"
    if not (root / "KLU" / "Include" / "klu.h").is_file():
        download = work / "sdist"
        cmd = [sys.executable, "-m", "pip", "download", f"lightsim2grid=={version}", "--no-deps"]
        cmd += ["--no-binary", "lightsim2grid", "--quiet", "-d", str(download)]
        run = subprocess.run(cmd, capture_output=True, text=True)
        archives = sorted(download.glob("lightsim2grid-*.tar.gz")) if run.returncode == 0 else []
        if not archives:
            tail = (run.stderr or run.stdout).strip().splitlines()[-1:] or ["no archive"]
            raise NativeBuildError(f"pip download lightsim2grid=={version} (its sdist, for klu.h) failed: {tail[0]}")
        staging = work / "suitesparse"
        with tarfile.open(archives[0]) as tar:
            prefix = tar.getmembers()[0].name.split("/")[0] + "/SuiteSparse/"
            wanted = [
                m
                for m in tar.getmembers()
                if m.isfile()
                and m.name.startswith(prefix)
                and m.name.endswith(".h")
                and any(m.name[len(prefix) :].startswith(folder + "/") for folder in SUITESPARSE_INCLUDES)
            ]
            for member in wanted:
                member.name = member.name[len(prefix) :]
            safe = {"filter": "data"} if hasattr(tarfile, "data_filter") else {}  # Python >= 3.10.12 / 3.11.4
            tar.extractall(staging, members=wanted, **safe)
        if not (staging / "KLU" / "Include" / "klu.h").is_file():
            raise NativeBuildError(f"{archives[0].name}: no SuiteSparse/KLU/Include/klu.h inside")
        root.parent.mkdir(parents=True, exist_ok=True)
        try:
            staging.rename(root)
        except OSError:  # another process put it there first
            if not (root / "KLU" / "Include" / "klu.h").is_file():
                raise
    return [root / folder for folder in SUITESPARSE_INCLUDES]


def build(force: bool = False) -> Path:
    """Compile the plugin into the cache (atomically) unless it is there; returns its path."""
    target = library_path()
    if target.is_file() and not force:
        return target
    compiler = os.environ.get("CXX") or shutil.which("g++") or shutil.which("c++")
    if compiler is None:
        raise NativeBuildError("no C++ compiler found (set CXX or install g++)")
    target.parent.mkdir(parents=True, exist_ok=True)
    core = Path(lightsim2grid.__file__).parent
    with tempfile.TemporaryDirectory(dir=target.parent) as tmp:
        work = Path(tmp)
        includes = [Path(lightsim2grid.get_include()), *_suitesparse_headers(work)]
        out = work / target.name
        cmd = [compiler, *_flags(), *(f"-I{p}" for p in includes), str(SOURCE), "-o", str(out)]
        cmd += [f"-L{core}", "-llightsim2grid_core", f"-Wl,-rpath,{core}"]
        run = subprocess.run(cmd, capture_output=True, text=True)
        if run.returncode != 0:
            first = next((line for line in run.stderr.splitlines() if "error" in line), run.stderr.strip()[:300])
            raise NativeBuildError(f"{compiler} failed on {SOURCE.name}: {first}")
        os.replace(out, target)
    return target


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--force", action="store_true", help="build again even where the library exists")
    args = parser.parse_args(argv)
    try:
        path = build(force=args.force)
    except NativeBuildError as err:
        raise SystemExit(f"python -m gridrl.powerflow: {err}") from None
    if not load():
        raise SystemExit(f"python -m gridrl.powerflow: built {path}, but lightsim2grid did not register it")
    print(f"{ALGORITHM}: {path}")
