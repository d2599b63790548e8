"""The compiled U-Net by graph revision (``compdiffuser.compiled.GRAPH_REVISION``): what the traced network code
gives one call of the package, side by side in one run.

    python -m bench.compiled_graphs [--models models] [--repeats 15] [--json OUT.json]

For each model's newest version, its U-Net is exported and compiled twice into a temporary directory (the model
directory is not touched): with Mish traced as ``F.mish`` (revision 1, session 17's builds) and as
``networks.mish_fusable_form`` (revision 2, what ``python -m compdiffuser.compiled build`` makes now), each
checked against eager. Then eager and both packages are called at the row counts the U-Net sees in the model's
GSC plan and in 8 such plans batched (recorded from real plans), interleaved: medians of ``repeats`` rounds of
5 calls each. Utilisation is the call's FLOPs (counted on eager) over the time, against the median of the fp32
matmul peaks sampled in the same rounds. The U-Net is nearly all of a composed plan (89 % of a medium
GSC plan, docs/BENCHMARKS.md); ``python -m bench.plan_latency --sections flops`` times whole plans.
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


def compile_revision(planner: Planner, revision: int, directory: Path):
    """The U-Net's package with ``revision``'s graph, loaded; checked against eager at 3 and 61 rows."""
    saved = networks.TRACED_MISH
    networks.TRACED_MISH = TRACED_MISH[revision]
    try:
        path, _ = compile_trunk(planner.denoiser, "unet", directory / f"unet-r{revision}.pt2", DEFAULT_MAX_ROWS)
    finally:
        networks.TRACED_MISH = saved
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


def main(argv: list[str] | None = None) -> int:
    parser = models_parser("bench.compiled_graphs", __doc__, repeats=15)
    args = parser.parse_args(argv)
    torch.set_num_threads(available_cpus())
    directories = [versions[-1] for versions in find_model_dirs(args.models).values()]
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
    write_report(args.json, report)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
