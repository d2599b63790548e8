"""Ahead-of-time compiled trunks: the denoiser's convolution trunks built once per model version and machine
with AOTInductor, stored in the model directory, and loaded in milliseconds by every later process.

    python -m compdiffuser.compiled build models/pointmaze-large-stitch/v2 [--max-rows 16384]
    python -m compdiffuser.compiled build models        # the newest version of every model (make compile)
    python -m compdiffuser.compiled status [models]

What is compiled: each ``TemporalUNet`` and ``OverlapEncoder`` of the denoiser (``torch.export`` with the
rows dynamic, and for a monolithic model's U-Net the plan length too, then
``torch._inductor.aoti_compile_and_package``, weights frozen into the package). Inductor fuses each GroupNorm
with its Mish (traced in its one-sigmoid form, ``GRAPH_REVISION`` 2) and the adds around them into one pass
over memory and calls the convolutions without PyTorch's per-op dispatch; ``python -m bench.plan_latency
--sections flops`` measures what that gives each model and mode, eager and compiled side by side, and
``python -m bench.compiled_graphs`` one U-Net call per graph revision. The data-dependent parts of the
forward (which rows use an overlap encoder) stay in eager Python around the compiled pieces, so plans compute
what eager computes, to float rounding (checked at build and again at every load).

Where it lives: ``<model>/compiled/<key>/`` holds one ``<module>.pt2`` per trunk and ``build.json``, the build
record: each package's sha256, the sha256 of the weights it was built from, the PyTorch version, the CPU's
instruction-set flags, the torch thread count, the largest row count exported, and the verification figures.
``key`` is a hash of the weights' sha256, the PyTorch version, those flags, the thread count and the graph
revision (``GRAPH_REVISION``), so one model directory can hold builds for several machines. A build is a
machine-specific native library: a process uses it only when the record matches this process (same weights,
same PyTorch, every instruction-set flag of the build machine present here, the same torch thread count, a
graph revision this code knows), its hashes match, and one call agrees with eager; of several such builds the
newest revision is tried first (then one made on a CPU with exactly this one's flags), and the next where one
fails its checks. Otherwise the trunks run eager (``compiled="auto"``, the default) or the load fails naming
the reasons (``compiled="require"``). ``compiled="off"`` never loads native code from a model directory. A new
build removes the builds it supersedes: older graph revisions made for the same weights, PyTorch, CPU flags and
thread count.

Eager is still used, per call, for whatever the package was not built for: gradients (training), other dtypes
(bfloat16 autocast), other devices, more rows than ``max_rows``, and benchmarks that switch the shortcut off
(``InferenceShortcuts.compiled``).
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import logging
import os
import platform
import re
import shutil
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

from compdiffuser import networks
from compdiffuser.checkpoint import (
    COMPILED_DIR,
    MANIFEST,
    PLANNER_WEIGHTS,
    ModelLoadError,
    find_model_dirs,
    read_manifest,
    sha256_file,
)
from compdiffuser.loader import load_model
from compdiffuser.runtime import SHORTCUTS, available_cpus

log = logging.getLogger("compdiffuser.compiled")

BUILD_RECORD = "build.json"
RECORD_FORMAT = 1
GRAPH_REVISION = 2
"""What the exported graph computes with, raised whenever the network code traced for a build changes how it
computes (not what): 1, session 17's builds (``F.mish``, which inductor lowers to exp, log1p and tanh); 2, Mish
in its one-sigmoid form (``networks.mish_fusable_form``), 1.29-1.60x faster per U-Net call
(``python -m bench.compiled_graphs``). Part of the build key, so builds of two revisions sit side by side; a
loader takes the newest revision that applies and says when a newer one could be built."""
MODES = ("auto", "require", "off")
DEFAULT_MAX_ROWS = 16384
"""The server's largest pass is max_batch_candidates (256) x max_num_chunks x 2 (guidance) rows; more than
this runs eager."""
INDUCTOR_CONFIGS = {"freezing": True}
"""Weights frozen in (constant-folded, convolution weights pre-laid-out). Inductor sizes its parallel loops
and per-thread buffers for the build process's thread count, so a package runs only in a process with the
same torch thread count (``CompiledTrunk.applies``); build with the threads you plan with (``--threads``,
default the CPUs available, which is also the server's default)."""
MAX_FRAMES = 4096
"""The longest plan a monolithic model's package takes (frames); longer ones run eager."""
TOLERANCE = 1e-4
"""Largest absolute difference from eager accepted at build and load (float32 rounding is ~1e-6 here)."""
_ISA_FLAG = re.compile(r"^(sse|ssse|avx|amx|fma|f16c|bmi|adx|aes|sha|vaes|vpclmul|gfni|movbe|popcnt|abm|pclmul)")


class CompiledBuildError(RuntimeError):
    """A build that cannot be made or does not agree with eager."""


def isa_flags() -> list[str]:
    """This CPU's instruction-set flags (what a package built with ``-march=native`` may use), sorted; empty
    where the platform does not say (then no build is ever trusted)."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return []
    for line in text.splitlines():
        if line.startswith("flags"):
            return sorted({f for f in line.split(":", 1)[1].split() if _ISA_FLAG.match(f)})
    return []


def build_key(weights_sha256: str, torch_version: str, flags: list[str], threads: int) -> str:
    text = json.dumps([weights_sha256, torch_version, platform.machine(), sorted(flags), threads, GRAPH_REVISION])
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def trunks(denoiser: nn.Module) -> dict[str, nn.Module]:
    """The denoiser's compilable trunks by attribute name: its U-Net and, for chunk models, both encoders."""
    from compdiffuser.networks import Trunk  # the networks import compdiffuser.runtime, not this module

    return {name: m for name, m in denoiser.named_children() if isinstance(m, Trunk)}


def example_inputs(denoiser: nn.Module, name: str, rows: int, seed: int = 0) -> tuple[torch.Tensor, ...]:
    """Inputs a trunk sees in a plan: the U-Net a noisy chunk and a conditioning vector, an encoder a noisy
    overlap and its noise labels."""
    from compdiffuser.networks import OverlapEncoder

    g = torch.Generator().manual_seed(seed)
    module = getattr(denoiser, name)
    dim = denoiser.state_dim
    if isinstance(module, OverlapEncoder):  # noise labels as the sampler passes them: int64 steps
        return (
            torch.randn(rows, denoiser.overlap, dim, generator=g),
            torch.randint(0, 1000, (rows,), generator=g),
        )
    cond_dim = module.downs[0][0].cond[0].in_features
    return torch.randn(rows, denoiser.horizon, dim, generator=g), torch.randn(rows, cond_dim, generator=g)


def signature(inputs: tuple[torch.Tensor, ...]) -> list[list]:
    """Each input's dtype and its shape past the rows: what a package was exported for."""
    return [[str(t.dtype).removeprefix("torch."), list(t.shape[1:])] for t in inputs]


def _fits(inputs: tuple[torch.Tensor, ...], exported: list[list]) -> bool:
    """``inputs`` match an exported signature, where a dimension recorded as a negative number -m stands for
    any multiple of m up to ``MAX_FRAMES`` (a monolithic model's plan length)."""
    return len(inputs) == len(exported) and all(
        [str(t.dtype).removeprefix("torch."), len(t.shape) - 1] == [dtype, len(dims)]
        and all(
            d == e if e > 0 else 0 < d <= MAX_FRAMES and d % -e == 0 for d, e in zip(t.shape[1:], dims, strict=True)
        )
        for t, (dtype, dims) in zip(inputs, exported, strict=True)
    )


def _export_spec(denoiser: nn.Module, name: str, example: tuple[torch.Tensor, ...], max_rows: int):
    """``torch.export``'s dynamic shapes for a trunk and the signature its package is recorded with. The rows
    vary always; for a monolithic model's U-Net also the plan's length (it denoises the whole plan at once, in
    multiples of the U-Net's length multiple), which the signature records as minus that multiple."""
    rows = torch.export.Dim("rows", min=1, max=max_rows)
    dynamic = [{0: rows} for _ in example]
    exported = signature(example)
    if getattr(denoiser, "kind", "") == "monolithic" and name == "unet":
        multiple = denoiser.unet.length_multiple
        dynamic[0][1] = multiple * torch.export.Dim("blocks", min=1, max=MAX_FRAMES // multiple)
        exported[0][1][0] = -multiple
    return tuple(dynamic), exported


class CompiledTrunk:
    """One trunk's package, called in place of the eager forward where the package applies: no gradients,
    no autocast, CPU tensors of the dtypes and shapes it was exported for, 1 to ``max_rows`` rows, and the
    torch thread count it was built with."""

    def __init__(self, runner: Callable, inputs: list[list], max_rows: int, threads: int):
        self.runner = runner
        self.inputs = inputs
        self.max_rows = max_rows
        self.threads = threads

    def applies(self, inputs: tuple[torch.Tensor, ...]) -> bool:
        return (
            SHORTCUTS.compiled
            and not torch.is_grad_enabled()
            and not torch.is_autocast_enabled("cpu")
            and not torch.compiler.is_compiling()
            and not torch.jit.is_tracing()  # a tracer must see the eager graph, not an opaque native call
            and torch.get_num_threads() == self.threads  # what its loops and buffers were generated for
            and all(t.device.type == "cpu" for t in inputs)
            and 1 <= inputs[0].shape[0] <= self.max_rows
            and all(t.shape[0] == inputs[0].shape[0] for t in inputs)
            and _fits(inputs, self.inputs)
        )

    def __call__(self, *inputs: torch.Tensor) -> torch.Tensor:
        return self.runner(*(t.contiguous() for t in inputs))  # the package was built for dense inputs


@dataclass
class Build:
    """What ``attach`` found: the build's directory and record, or why none was used."""

    directory: Path | None
    record: dict | None
    reason: str

    @property
    def used(self) -> bool:
        return self.directory is not None

    @property
    def key(self) -> str:
        """The build's directory name, "" when the trunks run eager."""
        return self.directory.name if self.directory is not None else ""

    @property
    def summary(self) -> str:
        """One phrase for reports and logs: the build's key, or why the trunks run eager."""
        return self.key or f"eager ({self.reason})"


def _verify(denoiser: nn.Module, name: str, runner: Callable, rows: list[int]) -> float:
    """Largest absolute difference between the package and eager over ``rows``; raises past ``TOLERANCE``."""
    module = getattr(denoiser, name)
    worst = 0.0
    with torch.inference_mode():
        for r in rows:
            inputs = example_inputs(denoiser, name, r, seed=r)
            eager = module.eager_forward(*inputs)
            diff = float((runner(*inputs) - eager).abs().max())
            if not diff <= TOLERANCE:  # also catches NaN
                raise CompiledBuildError(f"{name}: package differs from eager by {diff:.3g} at {r} rows")
            worst = max(worst, diff)
    return worst


def _compiler() -> str:
    compiler = os.environ.get("CXX") or shutil.which("g++") or shutil.which("clang++") or shutil.which("c++")
    if not compiler:
        raise CompiledBuildError("AOTInductor needs a C++ compiler: none on PATH (Debian: apt-get install g++)")
    return compiler


def compile_trunk(
    denoiser: nn.Module,
    name: str,
    package: Path,
    max_rows: int,
    *,
    mish: Callable[[torch.Tensor], torch.Tensor] | None = None,
    inductor_configs: dict | None = None,
) -> tuple[str, list[list]]:
    """Export the trunk ``name`` of ``denoiser`` and compile it into the package file ``package``; returns the
    package's path and the input signature it was exported for. ``mish``: what the graph computes Mish with
    (default: this revision's, ``networks.TRACED_MISH``); ``inductor_configs``: more inductor settings over
    ``INDUCTOR_CONFIGS`` (``bench.compiled_graphs`` builds other revisions and profiling builds with them; a
    model's builds use neither)."""
    compiler = _compiler()
    configs = INDUCTOR_CONFIGS | (inductor_configs or {})
    with torch.no_grad(), networks.traced_mish(mish) if mish is not None else contextlib.nullcontext():
        example = example_inputs(denoiser, name, 8)
        dynamic, inputs = _export_spec(denoiser, name, example, max_rows)
        exported = torch.export.export(_Eager(getattr(denoiser, name)), example, dynamic_shapes=dynamic)
        try:
            path = torch._inductor.aoti_compile_and_package(
                exported, package_path=str(package), inductor_configs=configs
            )
        except Exception as error:  # inductor's compile errors have no common base class
            first = str(error).strip().splitlines()[0] if str(error).strip() else ""
            kind = type(error).__name__
            raise CompiledBuildError(f"{name}: AOTInductor failed with {compiler}: {kind}: {first}") from error
    return path, inputs


def build(directory: str | Path, max_rows: int = DEFAULT_MAX_ROWS, force: bool = False) -> Path:
    """Compile the trunks of the model in ``directory`` for this machine; returns the build's directory.

    Takes 24-51 s per trunk on this project's two-core machine (each trunk's time is in build.json). Writes
    into a temporary directory and renames it into place, so a build that fails or is interrupted leaves
    nothing a loader would pick up."""
    directory = Path(directory)
    model = load_model(directory)  # as a planner loads it, eager, whatever builds the directory holds
    manifest, denoiser = model.manifest, model.denoiser
    weights = manifest.files[PLANNER_WEIGHTS]
    flags = isa_flags()
    if not flags:
        raise CompiledBuildError("this platform does not report its CPU's instruction-set flags (/proc/cpuinfo)")
    _compiler()  # before any work
    key = build_key(weights, torch.__version__, flags, torch.get_num_threads())
    target = directory / COMPILED_DIR / key
    if target.exists() and not force:
        log.info("%s: build %s exists (use --force to rebuild)", directory, key)
        return target
    staging = directory / COMPILED_DIR / f".{key}.partial"
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir(parents=True)
    record: dict = {
        "format": RECORD_FORMAT,
        "model": manifest.name,
        "version": manifest.version,
        "weights_sha256": weights,
        "torch": torch.__version__,
        "machine": platform.machine(),
        "isa_flags": flags,
        "max_rows": max_rows,
        "tolerance": TOLERANCE,
        "built_with_threads": torch.get_num_threads(),
        "graph_revision": GRAPH_REVISION,
        "packages": {},
    }
    for name in trunks(denoiser):
        began = time.perf_counter()
        path, inputs = compile_trunk(denoiser, name, staging / f"{name}.pt2", max_rows)
        runner = torch._inductor.aoti_load_package(path)
        worst = _verify(denoiser, name, runner, sorted(r for r in {1, 3, 8, 61, 256} if r <= max_rows) or [1])
        record["packages"][name] = {
            "file": f"{name}.pt2",
            "inputs": inputs,
            "sha256": sha256_file(Path(path)),
            "build_s": round(time.perf_counter() - began, 1),
            "max_abs_diff": worst,
        }
        log.info("%s: %s compiled in %.0f s, max |diff| %.2g", directory, name, time.perf_counter() - began, worst)
    (staging / BUILD_RECORD).write_text(json.dumps(record, indent=2) + "\n")
    shutil.rmtree(target, ignore_errors=True)
    staging.rename(target)
    _remove_superseded(directory, record, target)
    return target


def _remove_superseded(directory: Path, record: dict, kept: Path) -> None:
    """Delete the builds that ``record``'s supersedes: older graph revisions made from the same weights with the
    same PyTorch, architecture, CPU flags and thread count (each holds a copy of the weights)."""
    same = ("weights_sha256", "torch", "machine", "isa_flags", "built_with_threads")
    for other in sorted((directory / COMPILED_DIR).iterdir()):
        if other == kept or not other.is_dir() or other.name.startswith("."):
            continue
        try:
            old = _read_record(other)
        except ModelLoadError:
            continue  # not ours to judge: a malformed build is left as it is
        if all(old.get(k) == record[k] for k in same) and revision(old) < revision(record):
            shutil.rmtree(other)
            log.info(
                "%s: removed build %s (graph revision %d, superseded by %s)",
                directory,
                other.name,
                revision(old),
                kept.name,
            )


class _Eager(nn.Module):
    """A trunk's eager forward as a module of its own, for export (the trunk's ``forward`` would dispatch)."""

    def __init__(self, module: nn.Module):
        super().__init__()
        self.module = module

    def forward(self, first: torch.Tensor, second: torch.Tensor) -> torch.Tensor:  # every trunk takes two
        return self.module.eager_forward(first, second)


def revision(record: dict) -> int:
    """A build record's graph revision: records from before revisions were recorded are revision 1; anything
    but an integer (a bool, a string, null) is 0, which no code reads."""
    value = record.get("graph_revision", 1)
    return value if type(value) is int else 0


def _rebuild_hint(directory: Path) -> str:
    return f"python -m compdiffuser.compiled build {directory} --threads {torch.get_num_threads()}"


def _usable(directory: Path, weights: str) -> tuple[list[tuple[Path, dict]], str]:
    """The builds under ``directory/compiled/`` this process may use, in the order to try them: made from these
    weights with this PyTorch on this architecture, on a CPU whose instruction-set flags this one all has, with
    the same torch thread count and a known graph revision; newest revision first, then one built on a CPU with
    exactly this one's flags. Returns them and why the others do not apply."""
    root = directory / COMPILED_DIR
    if not root.is_dir():
        return [], f"no {COMPILED_DIR}/ builds ({_rebuild_hint(directory)})"
    flags = set(isa_flags())
    reasons = []
    usable = []
    for candidate in sorted(p for p in root.iterdir() if p.is_dir() and not p.name.startswith(".")):
        try:
            record = _read_record(candidate)
        except ModelLoadError as error:
            reasons.append(str(error))
            continue
        missing = sorted(set(record.get("isa_flags") or ["(none recorded)"]) - flags)
        if record.get("weights_sha256") != weights:
            reasons.append(f"{candidate.name}: built from other weights")
        elif record.get("torch") != torch.__version__:
            reasons.append(f"{candidate.name}: built with torch {record.get('torch')}, this is {torch.__version__}")
        elif record.get("machine") != platform.machine():
            reasons.append(f"{candidate.name}: built for {record.get('machine')}, this is {platform.machine()}")
        elif missing:
            reasons.append(f"{candidate.name}: built on a CPU with instruction sets this one lacks: {missing}")
        elif record.get("built_with_threads") != torch.get_num_threads():
            reasons.append(
                f"{candidate.name}: built for {record.get('built_with_threads')} torch threads, this process has "
                f"{torch.get_num_threads()} (build with --threads {torch.get_num_threads()})"
            )
        elif not 1 <= revision(record) <= GRAPH_REVISION:
            reasons.append(
                f"{candidate.name}: graph revision {record.get('graph_revision')!r}, this code reads "
                f"1 to {GRAPH_REVISION}"
            )
        else:
            usable.append((candidate, record))
    usable.sort(key=lambda u: (revision(u[1]), set(u[1]["isa_flags"]) == flags, u[0].name), reverse=True)
    return usable, "; ".join(reasons) or f"no build in {root}"


def _read_record(build_dir: Path) -> dict:
    path = build_dir / BUILD_RECORD
    try:
        record = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as error:
        raise ModelLoadError(f"{path}: unreadable build record: {error}") from None
    if not isinstance(record, dict):
        raise ModelLoadError(f"{path}: build record: expected a JSON object, got {type(record).__name__}")
    if record.get("format") != RECORD_FORMAT:
        raise ModelLoadError(f"{path}: build record format: expected {RECORD_FORMAT}, got {record.get('format')!r}")
    packages = record.get("packages")
    fields = {"file": str, "sha256": str, "inputs": list}

    def well_formed(entry) -> bool:
        return isinstance(entry, dict) and all(isinstance(entry.get(k), t) for k, t in fields.items())

    if (
        not isinstance(packages, dict)
        or not isinstance(record.get("max_rows"), int)
        or not isinstance(record.get("built_with_threads"), int)
        or not all(well_formed(e) for e in packages.values())
    ):
        raise ModelLoadError(
            f"{path}: build record: expected max_rows and built_with_threads (integers) and packages with "
            f"{sorted(fields)} each"
        )
    return record


def attach(denoiser: nn.Module, directory: Path, weights_sha256: str, mode: str) -> Build:
    """Give ``denoiser``'s trunks this machine's compiled packages from ``directory``, if there is a build
    that applies (see the module docstring); ``mode`` is ``auto``, ``require`` or ``off``."""
    if mode not in MODES:
        raise ValueError(f"compiled: expected one of {list(MODES)}, got {mode!r}")
    if mode == "off":
        return Build(None, None, "off")
    try:
        usable, reason = _usable(directory, weights_sha256)
        if not usable:
            raise ModelLoadError(f"{directory}: no compiled build applies here: {reason}")
        failures = []
        for found, record in usable:  # the next build where one fails its checks
            try:
                runners = _load_packages(denoiser, found, record)
                break
            except ModelLoadError as error:
                failures.append(str(error))
        else:
            raise ModelLoadError("; ".join(failures))
    except (ModelLoadError, OSError) as error:
        if mode == "require" and isinstance(error, ModelLoadError):
            raise
        if mode == "require":
            raise ModelLoadError(f"{directory / COMPILED_DIR}: unreadable: {error}") from None
        log.info("trunks run eager: %s", error)
        return Build(None, None, str(error))
    for name, runner in runners.items():
        getattr(denoiser, name).compiled = CompiledTrunk(
            runner, record["packages"][name]["inputs"], record["max_rows"], record["built_with_threads"]
        )
    if failures:
        log.info("%s: using build %s; passed over: %s", directory, found.name, "; ".join(failures))
    if revision(record) < GRAPH_REVISION:
        log.info(
            "%s: using build %s, graph revision %d; `%s` makes revision %d (faster)",
            directory,
            found.name,
            revision(record),
            _rebuild_hint(directory),
            GRAPH_REVISION,
        )
    build = Build(found, record, "")
    denoiser.compiled_build = build  # what a Planner made around this denoiser reports (Planner.compiled)
    return build


def eager_reason(device: torch.device, compute_dtype: str) -> str:
    """Why a denoiser run on ``device`` under ``compute_dtype`` never calls compiled packages ("" where it would):
    they are float32 CPU code, never run under autocast or on another device."""
    if device.type != "cpu":
        return f"the denoiser runs on {device}"
    if compute_dtype != "float32":
        return f"the denoiser runs under {compute_dtype} autocast"
    return ""


def inherited_build(denoiser: nn.Module, eager: str) -> Build:
    """The build of a planner made around ``denoiser`` before anything is loaded: the one the denoiser was given
    before (another planner's) where packages can run at all, else none yet (``eager`` says why they cannot)."""
    build = None if eager else getattr(denoiser, "compiled_build", None)
    return build or Build(None, None, eager or "not loaded from a directory")


def place_build(denoiser: nn.Module, directory: Path, weights_sha256: str, mode: str, eager: str) -> Build:
    """The build of a planner loaded from ``directory``: ``attach``'s where packages can run (or ``mode`` is off),
    ``ModelLoadError`` for ``require`` where they cannot, else none (``eager`` says why)."""
    if not eager or mode == "off":
        return attach(denoiser, directory, weights_sha256, mode)
    if mode == "require":
        raise ModelLoadError(f"{directory}: compiled='require', but compiled trunks are float32 CPU code and {eager}")
    return Build(None, None, eager)


def _load_packages(denoiser: nn.Module, found: Path, record: dict) -> dict[str, Callable]:
    """The build's packages, loaded after their hashes and one call against eager are checked."""
    names = set(trunks(denoiser))
    packages = record.get("packages", {})
    if set(packages) != names:
        raise ModelLoadError(f"{found / BUILD_RECORD}: packages {sorted(packages)}, the model has {sorted(names)}")
    runners = {}
    for name, entry in packages.items():
        path = found / entry["file"]
        if not path.is_file():
            raise ModelLoadError(f"{path}: listed in {BUILD_RECORD} but missing")
        actual = sha256_file(path)
        if actual != entry["sha256"]:
            expected = entry["sha256"]
            raise ModelLoadError(f"{path}: sha256 mismatch, {BUILD_RECORD} says {expected}, file has {actual}")
        try:
            runners[name] = torch._inductor.aoti_load_package(str(path))
            _verify(denoiser, name, runners[name], [3])
        except Exception as error:  # whatever a foreign package raises, the load must name it, not crash
            raise ModelLoadError(f"{path}: does not run as eager does here: {error}") from None
    return runners


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m compdiffuser.compiled", description=__doc__.split("\n\n")[0])
    commands = parser.add_subparsers(dest="command", required=True)
    make = commands.add_parser("build", help="compile the trunks of model version directories for this machine")
    make.add_argument(
        "directories",
        type=Path,
        nargs="+",
        help="model version directories (models/<name>/<version>), or a models root: the newest version of each",
    )
    make.add_argument("--max-rows", type=int, default=DEFAULT_MAX_ROWS, help="largest rows per call compiled for")
    make.add_argument("--force", action="store_true", help="rebuild even where this machine's build exists")
    make.add_argument("--threads", type=int, default=None, help="torch threads (default: the CPUs available)")
    show = commands.add_parser("status", help="which model versions have a build this machine uses")
    show.add_argument("root", type=Path, nargs="?", default=Path("models"))
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    if args.command == "build":
        if args.max_rows < 1:
            parser.error(f"--max-rows: expected at least 1, got {args.max_rows}")
        torch.set_num_threads(args.threads or available_cpus())
        directories = []
        for path in args.directories:  # a models root stands for the newest version of each of its models
            found = find_model_dirs(path) if path.is_dir() and not (path / MANIFEST).exists() else {}
            directories += [versions[-1] for versions in found.values()] or [path]
        for directory in directories:
            try:
                target = build(directory, args.max_rows, args.force)
            except (ModelLoadError, CompiledBuildError) as error:
                print(f"error: {error}", file=sys.stderr)
                return 1
            print(f"{directory}: {target}")
        return 0
    for versions in find_model_dirs(args.root).values():
        for directory in versions:
            weights = read_manifest(directory).files[PLANNER_WEIGHTS]
            usable, reason = _usable(directory, weights)
            if not usable:
                print(f"{directory}: eager ({reason})")
                continue
            found, record = usable[0]  # the one a load tries first
            checks = "its record matches; hashes and one call are checked at load"
            if revision(record) < GRAPH_REVISION:
                checks += f"; `{_rebuild_hint(directory)}` makes revision {GRAPH_REVISION}, faster"
            print(f"{directory}: compiled {found.name}, graph revision {revision(record)} ({checks})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
