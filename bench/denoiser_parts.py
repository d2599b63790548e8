"""Where a denoiser forward spends its time: the figures behind the inference shortcuts of
``compdiffuser.networks``, with the shortcuts off (the reference's computation).

    python -m bench.denoiser_parts [--models models] [--rows 30 240] [--json OUT.json]

1. torch.profiler self-CPU share of the top operators in one forward of each chunk model (every row using
   both overlaps, t = 250).
2. The two overlap encoders' share of that forward: the encoders alone against the whole forward, interleaved.
3. Mish: PyTorch's kernel against ``compdiffuser.networks.Mish`` (and SiLU for scale) on 1-D tensors of
   growing size, interleaved, which places the crossover ``MISH_MIN_ELEMENTS`` rests on.
4. The layout: one forward with the shortcuts on, its trunks in 1-D (batch, channels, length) against the
   channels-last (batch, channels, 1, length) layout, interleaved, and the operator shares of the latter.
The last line is the headline: the encoders' and Mish's shares at the largest row count, and the layout's
speed-up there.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch
import torch.nn.functional as F
from torch.profiler import profile

from bench import interleaved, write_report
from bench.forward_backends import inputs
from compdiffuser.checkpoint import find_model_dirs
from compdiffuser.networks import ChunkConditions, ChunkDenoiser, mish_sigmoid_form
from compdiffuser.planner import Planner
from compdiffuser.runtime import available_cpus, inference_shortcuts

SIZES = (1024, 2048, 4096, 8192, 32768, 131072, 307200)


def op_shares(fn, calls: int = 5, top: int = 6) -> dict[str, float]:
    """The ``top`` operators' shares of self CPU time (torch.profiler) over ``calls`` calls of ``fn``."""
    with profile() as prof:
        for _ in range(calls):
            fn()
    events = sorted(prof.key_averages(), key=lambda e: e.self_cpu_time_total, reverse=True)
    total = sum(e.self_cpu_time_total for e in events)
    return {e.key: e.self_cpu_time_total / total for e in events[:top]}


def forward_parts(net: ChunkDenoiser, rows: int, repeats: int) -> dict:
    """Operator shares (profiler, self CPU) and the encoders' share of one forward at ``rows`` rows."""
    x, t, so, st, us, eo, et, ue, si, ei = inputs(net, rows)
    cond = ChunkConditions(so, st, us, eo, et, ue, si, ei)
    net(x, t, cond)
    shares = op_shares(lambda: net(x, t, cond))

    def encoders():
        net.start_encoder(so, st)
        net.end_encoder(eo, et)

    timed = interleaved({"forward": lambda: net(x, t, cond), "encoders": encoders}, repeats)
    return {
        "op_shares": shares,
        "forward_s": timed["forward"],
        "encoders_share": timed["encoders"] / timed["forward"],
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.denoiser_parts", description=__doc__.split("\n\n")[0])
    parser.add_argument("--models", type=Path, default=Path("models"))
    parser.add_argument("--rows", type=int, nargs="+", default=[30, 240])
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    torch.set_num_threads(available_cpus())
    # eager trunks: what these benches take apart (compiled ones are bench.plan_latency's)
    planners = [Planner.load(v[-1], compiled="off") for v in find_model_dirs(args.models).values()]
    planners = [p for p in planners if isinstance(p.denoiser, ChunkDenoiser)]
    if not planners:
        raise SystemExit(f"no chunk models under {args.models}/")
    report: dict = {"threads": torch.get_num_threads(), "models": {}, "mish_us": {}}
    headline = {}
    with torch.inference_mode(), inference_shortcuts(mish=False, skip_unused_encoders=False, channels_last=False):
        for planner in planners:
            net = planner.denoiser
            entry: dict = {}
            for rows in args.rows:
                entry[rows] = forward_parts(net, rows, args.repeats)
                share, shares = entry[rows]["encoders_share"], entry[rows]["op_shares"]
                forward_ms = entry[rows]["forward_s"] * 1e3
                print(f"\n{planner.name}, {rows} rows: forward {forward_ms:.1f} ms, overlap encoders {share:.0%}")
                print("  " + ", ".join(f"{k} {v:.0%}" for k, v in shares.items()))
                if rows == max(args.rows):
                    headline[planner.name] = (share, shares.get("aten::mish", 0.0))
            report["models"][planner.name] = entry

    print(f"\nMish on 1-D float32 tensors, median µs of {args.repeats * 5} interleaved calls")
    print(f"{'elements':>10}{'PyTorch mish':>14}{'ours':>10}{'silu':>10}{'ours x':>9}")
    with torch.inference_mode():
        for n in SIZES:
            v = torch.randn(n)
            # Mish() takes PyTorch's kernel below MISH_MIN_ELEMENTS; its formula is timed at every size
            fns = {
                "mish": lambda v=v: F.mish(v),
                "ours": lambda v=v: mish_sigmoid_form(v),
                "silu": lambda v=v: F.silu(v),
            }
            timed = interleaved(fns, args.repeats * 5)
            report["mish_us"][n] = {k: s * 1e6 for k, s in timed.items()}
            print(
                f"{n:>10}{timed['mish'] * 1e6:>14.1f}{timed['ours'] * 1e6:>10.1f}{timed['silu'] * 1e6:>10.1f}"
                f"{timed['mish'] / timed['ours']:>8.2f}x"
            )
    print("\nthe trunks' layout, one forward with the other shortcuts on: 1-D against channels-last, median ms")
    report["layout"] = {}
    with torch.inference_mode():
        for planner in planners:
            net = planner.denoiser
            report["layout"][planner.name] = {}
            for rows in args.rows:
                x, t, so, st, us, eo, et, ue, si, ei = inputs(net, rows)
                cond = ChunkConditions(so, st, us, eo, et, ue, si, ei)

                def forward(layout: bool, net=net, x=x, t=t, cond=cond):
                    with inference_shortcuts(channels_last=layout):
                        net(x, t, cond)

                timed = interleaved(
                    {"1-d": lambda: forward(False), "channels-last": lambda: forward(True)}, args.repeats
                )
                shares = op_shares(lambda: forward(True))
                speedup = timed["1-d"] / timed["channels-last"]
                report["layout"][planner.name][rows] = {**{k: v * 1e3 for k, v in timed.items()}, "op_shares": shares}
                print(
                    f"{planner.name}, {rows} rows: 1-D {timed['1-d'] * 1e3:.1f} ms, channels-last "
                    f"{timed['channels-last'] * 1e3:.1f} ms ({speedup:.2f}x)"
                )
                print("  channels-last: " + ", ".join(f"{k} {v:.0%}" for k, v in shares.items()))
                if rows == max(args.rows):
                    headline[planner.name] = (*headline[planner.name], speedup)
    write_report(args.json, report)
    print(
        "headline: at "
        + str(max(args.rows))
        + " rows, "
        + "; ".join(
            f"{name}: encoders {e:.0%}, Mish {m:.0%} of the forward, channels-last layout {x:.2f}x"
            for name, (e, m, x) in headline.items()
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
