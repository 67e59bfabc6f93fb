"""The fast engine's kernels compiled ahead of time: a warm start that imports no numba.

The generated engine module (:func:`drake_systems.fast_engine.engine_source`) is built once more
by ``numba.pycc`` into a CPython extension exporting ``road_eval``, ``measure``,
``advance_logged`` and ``run_sync`` at the signatures the JIT-compiled module was called with,
plus ``derive`` as a plain-Python file: loading both costs ~1 ms where numba's import and target
initialisation cost ~0.45 s CPU. Same LLVM code for the same (host) CPU, same results bit for
bit (``tests/test_fast_engine.py``); a build for another CPU (a cache directory shared between
machines) is not loaded, this one's is built. The build (~12 s CPU, a C compiler) runs niced in a
detached process (``python -m drake_systems.engine_aot SPEC.json``) started after a run with no
build yet; until it is done, and wherever it cannot be done, the JIT module serves.
``PALS_ENGINE_AOT=0`` turns it off, ``=sync`` builds in the calling process. Figures:
docs/fast-engine.md.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.machinery
import importlib.util
import json
import logging
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace

log = logging.getLogger(__name__)

#: The kernels a run calls from Python (everything else is reached from them)
EXPORTS = ("road_eval", "measure", "advance_logged", "run_sync")
#: A build that started this long ago [s] and left no module is taken as dead (retried)
STALE_BUILD_S = 600.0
_JIT_DECORATOR = '@numba.njit(cache=True, fastmath=False, error_model="numpy")'


def mode() -> str:
    """``PALS_ENGINE_AOT``: "background" (default), "sync" or "off" ("0")."""
    value = os.environ.get("PALS_ENGINE_AOT", "background").strip().lower()
    return "off" if value in ("0", "off", "no", "false") else value


def signature_text(dispatcher) -> str:
    """The pycc signature ("float64(float64[::1], int64, ...)") of a JIT dispatcher's one
    compiled signature; ValueError if it has none or several, or a non-C-contiguous array."""
    from numba.core import types

    (sig,) = dispatcher.signatures
    ret = dispatcher.overloads[sig].signature.return_type
    args = []
    for t in sig:
        if isinstance(t, types.Array):
            if t.layout != "C":
                raise ValueError(f"{dispatcher.__name__}: array argument of layout {t.layout}")
            args.append(f"{t.dtype}[{', '.join([':'] * (t.ndim - 1) + ['::1'])}]")
        else:
            args.append(str(t))
    rtext = "void" if ret in (types.none, types.void) else str(ret)
    return f"{rtext}({', '.join(args)})"


@functools.lru_cache(maxsize=1)
def host_cpu() -> str:
    """This machine's CPU as the extension depends on it (it is compiled for the host's model
    and instruction set, as numba's JIT is): a hash of the architecture (``os.uname``; not
    ``platform.processor``, which starts a process) and /proc/cpuinfo's model and feature
    lines where there is one. No numba imported."""
    text = os.uname().machine if hasattr(os, "uname") else sys.platform
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            lines = f.read(65536).splitlines()
        keys = ("model name", "flags", "Features", "CPU implementer", "CPU part")
        seen = [ln for ln in lines if ln.split(":")[0].strip() in keys]
        text += "\n".join(dict.fromkeys(seen))  # the first processor's (all alike)
    except OSError:
        pass
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def usable(entry: dict | None) -> bool:
    """Whether an index's "aot" entry is a build for this CPU whose file is there."""
    return bool(
        entry
        and "path" in entry
        and entry.get("cpu") == host_cpu()
        and Path(entry["path"]).is_file()
    )


def build_name(module_name: str, signatures: dict[str, str]) -> str:
    """The extension's module name: a hash of what it is built from (the generated module,
    named by its source's hash; the signatures; this module's code; numba's version; the
    Python ABI; the host CPU), so a structure key that changes with the same generated source
    reuses it."""
    from importlib.metadata import version

    h = hashlib.sha256(module_name.encode() + json.dumps(signatures, sort_keys=True).encode())
    h.update(Path(__file__).read_bytes() + version("numba").encode())
    h.update(sys.implementation.cache_tag.encode() + host_cpu().encode())
    return f"pals_aot_{h.hexdigest()[:20]}"


def existing(out_dir: Path, name: str) -> dict | None:
    """The index entry of a build of ``name`` already in ``out_dir``, else None."""
    suffixes = importlib.machinery.EXTENSION_SUFFIXES
    derive = out_dir / f"{name}_derive.py"
    for so in (out_dir / f"{name}{suffix}" for suffix in suffixes):
        if so.is_file() and derive.is_file():
            return {"path": str(so), "derive": str(derive), "name": name, "cpu": host_cpu()}
    return None


def build_source(src: str, signatures: dict[str, str], name: str) -> str:
    """The pycc build script of the engine source ``src``: its functions as plain (uncached)
    njit functions and one exported wrapper per :data:`EXPORTS` entry (an exported function
    cannot call another exported one)."""
    body = src.replace(_JIT_DECORATOR, '@numba.njit(fastmath=False, error_model="numpy")')
    body = body.replace(
        "import numba\n", f"import numba\nfrom numba.pycc import CC\n\ncc = CC({name!r})\n", 1
    )
    for fn in EXPORTS:
        start = body.index(f"def {fn}(") + len(f"def {fn}(")
        params = body[start : body.index("):", start)]
        args = ", ".join(a.strip() for a in params.replace("\n", " ").split(",") if a.strip())
        body += (
            f"\n\n@cc.export({fn!r}, {signatures[fn]!r})\n"
            f"def _export_{fn}({args}):\n    return {fn}({args})\n"
        )
    return body


def derive_source(src: str) -> str:
    """``derive(q)`` of the engine source as a module of its own (no numba import)."""
    head = src[: src.index("@numba.njit")]
    return head.replace("import numba\n", "")


def build(spec: dict) -> dict:
    """Compile the extension described by ``spec`` (``source``: the engine module's path,
    ``signatures``, ``name``, ``out_dir``) and return its index entry (paths, name)."""
    import warnings

    from numba.core.errors import NumbaPendingDeprecationWarning

    with warnings.catch_warnings():
        # pycc is pending deprecation; where a numba drops it, the build fails and JIT serves
        warnings.simplefilter("ignore", NumbaPendingDeprecationWarning)
        return _build(spec)


def _build(spec: dict) -> dict:
    src = Path(spec["source"]).read_text()
    out_dir, name = Path(spec["out_dir"]), spec["name"]
    with tempfile.TemporaryDirectory(dir=out_dir, prefix=f".{name}.") as tmp:
        script = Path(tmp) / f"build_{name}.py"
        script.write_text(build_source(src, spec["signatures"], name))
        namespace = {"__name__": f"_build_{name}", "__file__": str(script)}
        exec(compile(script.read_text(), str(script), "exec"), namespace)  # noqa: S102
        cc = namespace["cc"]
        cc.target_cpu = "host"  # as the JIT module (generic code ran ~1.2x slower), see host_cpu
        cc.output_dir = tmp
        cc.compile()
        (built,) = [p for p in Path(tmp).iterdir() if p.name.startswith(name + ".")]
        so_path = out_dir / built.name
        derive_path = out_dir / f"{name}_derive.py"
        derive_tmp = Path(tmp) / derive_path.name
        derive_tmp.write_text(derive_source(src))
        os.replace(derive_tmp, derive_path)
        shutil.move(str(built), so_path.with_suffix(".tmp"))
        os.replace(so_path.with_suffix(".tmp"), so_path)
    return {"path": str(so_path), "derive": str(derive_path), "name": name, "cpu": host_cpu()}


def load(entry: dict) -> SimpleNamespace:
    """The built kernels and ``derive`` as one namespace (what ``fast_engine.prepare`` runs)."""
    spec = importlib.util.spec_from_file_location(entry["name"], entry["path"])
    ext = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(ext)
    dspec = importlib.util.spec_from_file_location(entry["name"] + "_derive", entry["derive"])
    dmod = importlib.util.module_from_spec(dspec)
    dspec.loader.exec_module(dmod)
    kernels = {fn: getattr(ext, fn) for fn in EXPORTS}
    return SimpleNamespace(derive=dmod.derive, __file__=entry["path"], **kernels)


def start(spec: dict, index_path: Path, sync: bool = False) -> None:
    """Build ``spec`` (in a detached, niced process unless ``sync``) and record the result in
    the index file under "aot"; a failure is recorded too (no retry for this structure)."""
    spec = {**spec, "index": str(index_path)}
    if sync:
        _build_and_record(spec)
        return
    spec_path = Path(spec["out_dir"]) / f".{spec['name']}.spec.json"
    spec_path.write_text(json.dumps(spec))
    cmd = [sys.executable, "-m", "drake_systems.engine_aot", str(spec_path)]
    subprocess.Popen(
        cmd,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
        preexec_fn=lambda: os.nice(10),
        env={**os.environ, "PYTHONWARNINGS": "ignore"},
    )


def _build_and_record(spec: dict) -> None:
    from drake_systems.fast_engine import update_json

    try:
        entry = build(spec)
    except Exception as exc:  # no compiler, no pycc, a numba that cannot: the JIT module serves
        log.info("fast engine ahead-of-time build failed (%s): the JIT module serves", exc)
        update_json(Path(spec["index"]), {"aot": {"failed": f"{type(exc).__name__}: {exc}"}})
        return
    update_json(Path(spec["index"]), {"aot": entry})


def pending(entry: dict | None) -> bool:
    """Whether an index's "aot" entry says a build is running (started less than
    :data:`STALE_BUILD_S` ago) or failed: then no new one is started."""
    if not entry:
        return False
    if "failed" in entry:
        return True
    return time.time() - float(entry.get("started", 0.0)) < STALE_BUILD_S


if __name__ == "__main__":  # the detached build process
    _spec = json.loads(Path(sys.argv[1]).read_text())
    try:
        _build_and_record(_spec)
    finally:
        Path(sys.argv[1]).unlink(missing_ok=True)
