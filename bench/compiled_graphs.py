"""The compiled U-Net by graph revision (``compdiffuser.compiled.GRAPH_REVISION``): what the traced network code
gives one call of the package, side by side in one run.

    python -m bench.compiled_graphs [--models models] [--model NAME ...] [--repeats 15] [--profile CALLS]
                                    [--json OUT.json]

For each model's newest version, its U-Net is exported and compiled twice into a temporary directory (the model
directory is not touched): with Mish traced as ``F.mish`` (revision 1, session 17's builds) and as
``networks.mish_fusable_form`` (revision 2, what ``python -m compdiffuser.compiled build`` makes now), each
checked against eager. Then eager and both packages are called at the row counts the U-Net sees in the model's
GSC plan and in 8 such plans batched (recorded from real plans), interleaved: medians of ``repeats`` rounds of
5 calls each. Utilisation is the call's FLOPs (counted on eager) over the time, against the median of the fp32
matmul peaks sampled in the same rounds. The U-Net is nearly all of a composed plan (89 % of a medium
GSC plan, docs/BENCHMARKS.md); ``python -m bench.plan_latency --sections flops`` times whole plans.

With ``--profile CALLS``, each revision is built once more with inductor's kernel profile (its generated loops
report to ``torch.profiler``) and called CALLS times at the GSC plan's rows under the profiler: the shares of the
call's time in convolutions, linear layers, fused loops (GroupNorm, Mish, the adds), other operators and time
no event covers. These builds are never timed against the others (the profile hooks cost time of their own).
"""

from __future__ import annotations

import functools
import statistics
import tempfile
import time
from collections import Counter
from pathlib import Path

import torch
import torch.nn.functional as F
from torch.utils.flop_counter import FlopCounterMode

from bench import interleaved, models_parser, peak_text, write_report
from bench.plan_latency import problem
from compdiffuser import networks
from compdiffuser.checkpoint import find_model_dirs
from compdiffuser.compiled import (
    DEFAULT_MAX_ROWS,
    GRAPH_REVISION,
    CompiledBuildError,
    _verify,
    compile_trunk,
    example_inputs,
)
from compdiffuser.planner import Planner
from compdiffuser.runtime import available_cpus, machine_line, matmul_peak

TRACED_MISH = {1: F.mish, 2: networks.mish_fusable_form}
"""How each graph revision's trace computes Mish (the only difference between revisions 1 and 2)."""
OLDER, NEWER = sorted(TRACED_MISH)[-2:]  # the ratio column: the newest revision against the one before


def unet_rows(planner: Planner) -> list[int]:
    """The U-Net's rows per call in the model's GSC plan and in 8 such plans batched (route off)."""
    seen: Counter = Counter()
    hook = planner.denoiser.unet.register_forward_hook(lambda module, inputs, out: seen.update([len(inputs[0])]))
    try:
        start, goal = problem(planner)
        planner.plan(start, goal, seed=0, return_chunks=False, route="off", mode="gsc")
        batch = [planner.problem(start, goal, seed) for seed in range(8)]
        planner.plan_batch(batch, planner.settings(route="off", mode="gsc"), return_chunks=False)
    finally:
        hook.remove()
    return sorted(seen)


def compile_revision(planner: Planner, revision: int, directory: Path, profiled: bool = False):
    """The U-Net's package with ``revision``'s graph, loaded; checked against eager at 3 and 61 rows. ``profiled``:
    a build whose generated kernels report to ``torch.profiler`` (inductor's ``cpp.enable_kernel_profile``; for
    operator shares only, never timed against the others)."""
    configs = {"cpp.enable_kernel_profile": True} if profiled else None
    package = directory / f"unet-r{revision}{'-profiled' if profiled else ''}.pt2"
    path, _ = compile_trunk(
        planner.denoiser, "unet", package, DEFAULT_MAX_ROWS, mish=TRACED_MISH[revision], inductor_configs=configs
    )
    runner = torch._inductor.aoti_load_package(path)
    try:
        _verify(planner.denoiser, "unet", runner, [3, 61])
    except CompiledBuildError as error:
        raise SystemExit(f"{planner.name}: revision {revision}: {error}") from None
    return runner


def model_rows(planner: Planner, repeats: int, workdir: Path) -> dict:
    unet = planner.denoiser.unet
    packages, build_s = {}, {}
    for revision in sorted(TRACED_MISH):
        began = time.perf_counter()
        packages[revision] = compile_revision(planner, revision, workdir)
        build_s[revision] = round(time.perf_counter() - began, 1)
    rows_seen = unet_rows(planner)
    measured, peaks = {}, []
    with torch.inference_mode():
        for rows in rows_seen:
            inputs = example_inputs(planner.denoiser, "unet", rows)
            with FlopCounterMode(display=False) as counter:
                unet.eager_forward(*inputs)
            fns = {"eager": functools.partial(unet.eager_forward, *inputs)}
            fns |= {f"r{r}": functools.partial(run, *inputs) for r, run in packages.items()}
            measured[rows] = (counter.get_total_flops(), interleaved(fns, repeats, calls=5, peaks=peaks))
    peak = statistics.median(peaks)
    built = " / ".join(str(build_s[r]) for r in sorted(build_s))
    print(f"{planner.name} (peak in these rounds: {peak_text(peaks)}; built in {built} s)")
    entry = {"peak_flops": peak, "peak_samples": peaks, "build_s": build_s, "rows": {}}
    for rows, (flops, times) in measured.items():
        cells = "  ".join(f"{times[k] * 1e3:8.2f} ms {flops / times[k] / peak:4.0%}" for k in times)
        gain = times[f"r{OLDER}"] / times[f"r{NEWER}"]
        print(f"  {rows:5d} rows  {flops / 1e9:7.3f} GFLOP  {cells}  {gain:5.2f}x")
        entry["rows"][str(rows)] = {
            "flops": flops,
            **{f"{k}_s": v for k, v in times.items()},
            **{f"{k}_utilisation": flops / v / peak for k, v in times.items()},
            f"r{NEWER}_over_r{OLDER}": gain,
        }
    return entry


OPERATOR_KINDS = (  # how a profile's events are grouped: the first kind whose test a name passes
    ("fused loops", lambda name: "cpp_fused" in name),  # inductor's generated loops: graph_N_cpp_fused_...
    ("convolutions", lambda name: "conv" in name),
    ("linear layers", lambda name: any(k in name for k in ("linear", "addmm", "::mm", "matmul"))),
)
SHARE_ORDER = ("convolutions", "linear layers", "fused loops")  # as printed


def operator_shares(runner, inputs: tuple, calls: int) -> tuple[dict[str, float], list[tuple[str, float]]]:
    """Shares of the package's time by kind of operator over ``calls`` calls under ``torch.profiler`` (self CPU
    time of every event; what no event covers inside the call is "not attributed"), and the ten events
    with the most self time (name, share)."""
    from torch.profiler import ProfilerActivity, profile

    runner(*inputs)  # warm-up outside the profile
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        began = time.perf_counter()
        for _ in range(calls):
            runner(*inputs)
        wall = time.perf_counter() - began
    events = [(e.key, e.self_cpu_time_total / 1e6) for e in prof.key_averages()]
    total = max(wall, sum(t for _, t in events))
    shares = dict.fromkeys([*SHARE_ORDER, "other", "not attributed"], 0.0)
    for name, seconds in events:
        kind = next((k for k, test in OPERATOR_KINDS if test(name.lower())), "other")
        shares[kind] += seconds / total
    shares["not attributed"] = max(0.0, 1.0 - sum(shares.values()))
    top = sorted(((name, seconds / total) for name, seconds in events), key=lambda item: -item[1])[:10]
    return shares, top


def profile_rows(planner: Planner, calls: int, workdir: Path) -> dict:
    """Each revision's operator shares at the rows of the model's GSC plan (the fewest rows it calls with)."""
    rows = unet_rows(planner)[0]
    inputs = example_inputs(planner.denoiser, "unet", rows)
    entry: dict = {"rows": rows, "calls": calls, "revisions": {}}
    print(f"{planner.name}: operator shares of one U-Net call at {rows} rows, {calls} profiled calls")
    with torch.inference_mode():
        for revision in sorted(TRACED_MISH):
            shares, top = operator_shares(compile_revision(planner, revision, workdir, profiled=True), inputs, calls)
            entry["revisions"][str(revision)] = {"shares": shares, "top": top}
            print(f"  revision {revision}: " + ", ".join(f"{kind} {share:.0%}" for kind, share in shares.items()))
            print("    most self time: " + "; ".join(f"{name} {share:.0%}" for name, share in top[:5]))
    return entry


def main(argv: list[str] | None = None) -> int:
    parser = models_parser("bench.compiled_graphs", __doc__, repeats=15)
    parser.add_argument("--model", nargs="+", default=None, help="model names (default: every model)")
    parser.add_argument(
        "--profile",
        type=int,
        default=0,
        metavar="CALLS",
        help="also build each revision with inductor's kernel profile and print its operator shares over CALLS "
        "calls at the GSC plan's rows (two more builds per model)",
    )
    args = parser.parse_args(argv)
    torch.set_num_threads(available_cpus())
    found = find_model_dirs(args.models)
    unknown = sorted(set(args.model or ()) - set(found))
    if unknown:
        parser.error(f"--model: no such model under {args.models}: {unknown} (there: {sorted(found)})")
    directories = [versions[-1] for name, versions in found.items() if args.model is None or name in args.model]
    if not directories:
        parser.error(f"--models: no model directories under {args.models}")
    peak = matmul_peak()
    print(machine_line(peak))
    print(
        f"one U-Net call: eager, compiled revision 1 (Mish as F.mish) and revision 2 (one sigmoid; this code builds "
        f"revision {GRAPH_REVISION}), medians of {args.repeats} interleaved rounds of 5 calls; "
        f"x = r{OLDER} / r{NEWER} time"
    )
    print(f"  {'rows':>10}  {'GFLOP':>13}  {'eager':>16}  {'revision 1':>16}  {'revision 2':>16}")
    report: dict = {"matmul_peak_flops": peak, "graph_revision": GRAPH_REVISION, "models": {}}
    with tempfile.TemporaryDirectory(prefix="compiled-graphs-") as workdir:
        for directory in directories:
            planner = Planner.load(directory, compiled="off")
            if "gsc" not in planner.modes:  # a monolithic model: its U-Net takes whole plans, not chunks
                print(f"{planner.name}: skipped (no chunk composition)")
                continue
            report["models"][planner.name] = model_rows(planner, args.repeats, Path(workdir))
            if args.profile:
                report["models"][planner.name]["profile"] = profile_rows(planner, args.profile, Path(workdir))
    write_report(args.json, report)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
