"""Does a compiler or another runtime pay for the denoiser on this CPU? One forward pass of each shipped
model's chunk denoiser, eager against ``torch.compile`` (inductor), frozen TorchScript and ONNX Runtime's CPU
execution provider, side by side in one run.

    python -m bench.forward_backends [--models models] [--rows 30 240]
                                     [--backends eager compile script ort ort-spin]

ONNX Runtime runs the graph exported once per model (``torch.onnx``, opset 17, rows dynamic) with two
intra-op threads, without spinning (``ort``: its worker threads sleep between calls, as a server next to
PyTorch needs) and with its default spinning (``ort-spin``: idle threads busy-wait, which makes each call
faster and every other thread on the cores slower; the loop pauses 0.2 s after each of its calls so that
the spinning does not land on the next backend's time).

Rows: 30 is one default plan's pass (10 candidates × 3 chunks, GSC), 240 what the server's batcher builds
from 8 such requests. Every backend's output is checked against eager (max abs difference), and its start-up
cost (compilation, tracing, first calls) is printed: a server pays it at every load and reload. It also
prints how eager cost grows from the smallest to the largest row count, the ceiling on what batching
requests can gain for a compute-bound plan. The last
line is the headline: the best backend's speed-up over eager at the largest row count.

Since session 18, anything traced (``torch.compile`` here, the compiled trunks of ``compdiffuser.compiled``)
computes Mish in its one-sigmoid form (``networks.TRACED_MISH``), so the ``compile`` column measured before
then (``results/bench/forward_backends*``) traced ``F.mish`` instead.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import torch

from bench import write_report
from compdiffuser.checkpoint import find_model_dirs
from compdiffuser.networks import ChunkConditions, ChunkDenoiser
from compdiffuser.planner import Planner
from compdiffuser.runtime import available_cpus

BACKENDS = ("eager", "compile", "script", "ort", "ort-spin")
SPINNING = {"ort-spin"}  # backends whose idle threads busy-wait after a call and would slow the next one
SETTLE_S = 0.2


class OrtDenoiser:
    """The denoiser exported to ONNX and run by ONNX Runtime's CPU execution provider. The export computes
    every overlap encoder on every row (the inference shortcut that skips unused ones depends on the data,
    which a traced graph cannot), so the graph does a little more work than eager."""

    def __init__(self, flat: FlatDenoiser, example: tuple[torch.Tensor, ...], threads: int, spin: bool):
        import io

        import onnxruntime

        from compdiffuser.runtime import inference_shortcuts

        names = [f"input{k}" for k in range(len(example))]
        buffer = io.BytesIO()
        with inference_shortcuts(skip_unused_encoders=False):
            torch.onnx.export(
                flat,
                example,
                buffer,
                dynamo=False,
                opset_version=17,
                input_names=names,
                output_names=["x0"],
                dynamic_axes={**{name: {0: "rows"} for name in names}, "x0": {0: "rows"}},
            )
        options = onnxruntime.SessionOptions()
        options.intra_op_num_threads, options.inter_op_num_threads = threads, 1
        options.add_session_config_entry("session.intra_op.allow_spinning", "1" if spin else "0")
        self.names = names
        self.session = onnxruntime.InferenceSession(buffer.getvalue(), options, providers=["CPUExecutionProvider"])

    def __call__(self, *tensors: torch.Tensor) -> torch.Tensor:
        feed = {name: t.numpy() for name, t in zip(self.names, tensors, strict=True)}
        return torch.from_numpy(self.session.run(None, feed)[0])


class FlatDenoiser(torch.nn.Module):
    """The denoiser with its conditions as plain tensors, which tracing needs."""

    def __init__(self, network: ChunkDenoiser):
        super().__init__()
        self.network = network

    def forward(self, x, t, start_overlap, start_t, use_start, end_overlap, end_t, use_end, start_in, end_in):
        conditions = ChunkConditions(start_overlap, start_t, use_start, end_overlap, end_t, use_end, start_in, end_in)
        return self.network(x, t, conditions)


def inputs(network: ChunkDenoiser, rows: int, seed: int = 0) -> tuple[torch.Tensor, ...]:
    """A middle chunk's call at t = 250: both overlaps conditioned, nothing inpainted."""
    g = torch.Generator().manual_seed(seed)
    dim, horizon, overlap = network.state_dim, network.horizon, network.overlap
    level = torch.full((rows,), 250, dtype=torch.long)
    yes, no = torch.ones(rows, dtype=torch.bool), torch.zeros(rows, dtype=torch.bool)
    x = torch.randn(rows, horizon, dim, generator=g)
    start, end = torch.randn(rows, overlap, dim, generator=g), torch.randn(rows, overlap, dim, generator=g)
    return x, level, start, level, yes, end, level, yes, no, no


def build(backend: str, flat: FlatDenoiser, rows: list[int]):
    """The backend's callable and its start-up seconds (including two calls at every row count)."""
    began = time.perf_counter()
    if backend == "eager":
        fn = flat
    elif backend == "compile":
        fn = torch.compile(flat, dynamic=True)
    elif backend in ("ort", "ort-spin"):
        fn = OrtDenoiser(flat, inputs(flat.network, rows[0]), torch.get_num_threads(), spin=backend == "ort-spin")
    else:
        fn = torch.jit.optimize_for_inference(torch.jit.freeze(torch.jit.trace(flat, inputs(flat.network, rows[0]))))
    for r in rows:
        fn(*inputs(flat.network, r))
        fn(*inputs(flat.network, r))
    return fn, time.perf_counter() - began


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.forward_backends", description=__doc__.split("\n\n")[0])
    parser.add_argument("--models", type=Path, default=Path("models"))
    parser.add_argument("--rows", type=int, nargs="+", default=[30, 240])
    parser.add_argument("--backends", nargs="+", choices=BACKENDS, default=list(BACKENDS))
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    torch.set_num_threads(available_cpus())
    backends = ["eager", *[b for b in args.backends if b != "eager"]]

    # eager trunks: what these benches take apart (compiled ones are bench.plan_latency's)
    planners = [Planner.load(v[-1], compiled="off") for v in find_model_dirs(args.models).values()]
    planners = [p for p in planners if isinstance(p.denoiser, ChunkDenoiser)]
    if not planners:
        raise SystemExit(f"no chunk models under {args.models}/")
    report: dict = {"threads": torch.get_num_threads(), "repeats": args.repeats, "models": {}}
    print(f"denoiser forward on {torch.get_num_threads()} CPU threads, medians of {args.repeats} interleaved calls")
    best = ("eager", 1.0)
    with torch.no_grad():
        for planner in planners:
            flat = FlatDenoiser(planner.denoiser).eval()
            built = {b: build(b, flat, args.rows) for b in backends}
            entry: dict = {"startup_s": {b: s for b, (_, s) in built.items()}, "rows": {}}
            print(
                f"\n{planner.name} {planner.version}: start-up "
                + ", ".join(f"{b} {s:.1f} s" for b, (_, s) in built.items())
            )
            print(
                f"{'rows':>6}"
                + "".join(f"{b + ' ms':>14}" for b in backends)
                + "".join(f"{b + ' x':>12}" for b in backends[1:])
            )
            for rows in args.rows:
                a = inputs(planner.denoiser, rows, seed=1)
                exact = flat(*a)
                times: dict[str, list[float]] = {b: [] for b in backends}
                for _ in range(args.repeats):
                    for b in backends:
                        began = time.perf_counter()
                        built[b][0](*a)
                        times[b].append(time.perf_counter() - began)
                        if b in SPINNING:
                            time.sleep(SETTLE_S)  # its idle threads busy-wait; let them stop before the next
                p50 = {b: statistics.median(v) for b, v in times.items()}
                error = {b: float((built[b][0](*a) - exact).abs().max()) for b in backends}
                entry["rows"][rows] = {"p50_s": p50, "max_abs_diff": error}
                speedups = [p50["eager"] / p50[b] for b in backends[1:]]
                print(
                    f"{rows:>6}"
                    + "".join(f"{p50[b] * 1e3:>14.2f}" for b in backends)
                    + "".join(f"{x:>12.2f}" for x in speedups)
                )
                if rows == max(args.rows):
                    for b, x in zip(backends[1:], speedups, strict=True):
                        if x > best[1]:
                            best = (b, x)
            small, large = min(args.rows), max(args.rows)
            if large > small:  # the most a batcher can gain when the plan is all network calls
                eager = {r: entry["rows"][r]["p50_s"]["eager"] for r in (small, large)}
                gain = large / small * eager[small] / eager[large]
                entry["eager_batch_gain"] = gain
                print(
                    f"eager: {large} rows cost {eager[large] / eager[small]:.2f}x {small} rows, so batching "
                    f"{large // small} passes into one gives at most {gain:.2f}x the throughput"
                )
            entry["max_abs_diff"] = max(max(r["max_abs_diff"].values()) for r in entry["rows"].values())
            report["models"][planner.name] = entry
    report["headline"] = {"backend": best[0], "speedup": best[1]}
    print(f"headline: best backend at {max(args.rows)} rows is {best[0]}, {best[1]:.2f}x eager")
    write_report(args.json, report)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
