"""Training throughput of one process against ``torchrun`` data-parallel processes on this machine.

    python -m bench.train_processes [--config configs/pointmaze-medium-stitch.toml] [--processes 1 2]
                                    [--steps 60] [--repeats 3] [--episodes 200] [--json OUT.json]

Each layout runs the real CLI (``python -m compdiffuser.train``, under ``torchrun --standalone`` for more than
one process) on a copy of the config cut to ``--steps`` planner and inverse-dynamics steps, from scratch,
on one regenerated dataset of ``--episodes`` episodes (throughput does not depend on how many). The layouts
take turns, ``--repeats`` times, so that this machine's drift hits each alike; samples/s are the trainer's
own (step time only: start-up, data loading and the export are left out) and the table shows medians.
Processes split the CPUs (threads = CPUs / processes), as training does without a ``threads`` setting.
The last line is the headline: each layout's planner samples/s against one process's.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from bench import write_report
from compdiffuser import data as datasets
from compdiffuser.config import load_config
from compdiffuser.distributed import threads_per_process
from compdiffuser.runtime import machine_line, matmul_peak

ROOT = Path(__file__).resolve().parent.parent
RATE = re.compile(r"^(planner|invdyn): (\d+) steps, (\d+) samples/s", re.MULTILINE)


def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    return repr(value)


def to_toml(table: dict, prefix: str = "") -> str:
    """A config's dict as TOML (scalars and lists first, then sub-tables; unset fields left out)."""
    lines = [f"{k} = {_toml_value(v)}" for k, v in table.items() if v is not None and not isinstance(v, dict)]
    for key, sub in table.items():
        if isinstance(sub, dict):
            name = f"{prefix}{key}"
            lines += ["", f"[{name}]", to_toml(sub, name + ".").strip()]
    return "\n".join(lines) + "\n"


def bench_config(config_path: Path, steps: int, episodes: int, dataset: Path) -> str:
    """The config cut to ``steps`` steps per phase, logging once, never checkpointing before the end."""
    fields = load_config(config_path).model_dump(mode="json")
    fields["threads"] = None  # each layout splits the CPUs
    fields["data"] |= {"episodes": episodes, "path": str(dataset)}
    for phase in ("planner", "invdyn"):
        fields[phase] |= {"steps": steps, "log_every": steps, "checkpoint_every": 10 * steps}
    fields["planner"]["ema_start"] = min(fields["planner"]["ema_start"], steps)
    return to_toml(fields)


def torchrun_executable() -> str:
    """The ``torchrun`` beside this Python (a virtual environment's), else the one on PATH."""
    runner = shutil.which("torchrun", path=str(Path(sys.executable).parent)) or shutil.which("torchrun")
    if runner is None:
        raise SystemExit("torchrun (part of torch) is not on PATH")
    return runner


def run_layout(config: Path, processes: int, work: Path) -> dict[str, float]:
    """One fresh training run with ``processes`` processes; the trainer's samples/s per phase."""
    run_dir, models = work / f"run-{processes}", work / f"models-{processes}"
    shutil.rmtree(run_dir, ignore_errors=True)
    shutil.rmtree(models, ignore_errors=True)
    module = ["-m", "compdiffuser.train", "--config", str(config), "--run-dir", str(run_dir)]
    module += ["--models-dir", str(models), "--no-progress", "--fresh"]
    if processes == 1:
        command = [sys.executable, *module]
    else:
        command = [torchrun_executable(), "--standalone", "--nproc-per-node", str(processes), *module]
    env = {**os.environ, "OMP_NUM_THREADS": str(threads_per_process(processes))}
    result = subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True)
    if result.returncode != 0:
        raise SystemExit(f"{' '.join(command)} failed ({result.returncode}):\n{result.stderr[-3000:]}")
    rates = {phase: float(rate) for phase, _, rate in RATE.findall(result.stderr)}
    if set(rates) != {"planner", "invdyn"}:
        raise SystemExit(f"no samples/s in the trainer's output:\n{result.stderr[-3000:]}")
    return rates


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.train_processes", description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", type=Path, default=ROOT / "configs" / "pointmaze-medium-stitch.toml")
    parser.add_argument("--processes", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--steps", type=int, default=60, help="planner and inverse-dynamics steps per run")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--episodes", type=int, default=200, help="episodes of the regenerated dataset")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    if 1 not in args.processes:
        parser.error("--processes: expected 1 among the layouts (the others are compared with it)")
    if min(args.processes) < 1 or args.steps < 1 or args.repeats < 1:
        parser.error("--processes, --steps, --repeats: expected positive integers")
    print(machine_line(matmul_peak()))
    spec = load_config(args.config).data
    with tempfile.TemporaryDirectory(prefix="train-processes-") as tmp:
        work = Path(tmp)
        dataset = work / "data.npz"
        datasets.save(
            dataset, datasets.generate(spec.maze, spec.kind, seed=spec.seed, episodes=args.episodes, progress=False)
        )
        config = work / "bench.toml"
        config.write_text(bench_config(args.config, args.steps, args.episodes, dataset))
        runs: dict[int, list[dict[str, float]]] = {n: [] for n in args.processes}
        for _ in range(args.repeats):
            for n in args.processes:
                runs[n].append(run_layout(config, n, work))
    name = load_config(args.config).name
    rows = []
    base = statistics.median(r["planner"] for r in runs[1])
    print(f"\n{name}, {args.steps} steps per phase, medians of {args.repeats} runs per layout")
    print(f"{'processes × threads':>20} {'planner samples/s':>18} {'invdyn samples/s':>17} {'vs 1 process':>13}")
    for n in args.processes:
        planner = statistics.median(r["planner"] for r in runs[n])
        invdyn = statistics.median(r["invdyn"] for r in runs[n])
        threads = threads_per_process(n)
        rows.append(
            {"processes": n, "threads": threads, "planner_samples_per_s": planner, "invdyn_samples_per_s": invdyn}
        )
        print(f"{f'{n} × {threads}':>20} {planner:>18.0f} {invdyn:>17.0f} {planner / base:>12.2f}x")
    headline = ", ".join(f"{r['processes']} processes {r['planner_samples_per_s'] / base:.2f}x" for r in rows[1:])
    print(f"headline: planner samples/s against one process: {headline or 'one layout only'}")
    write_report(
        args.json,
        {"config": name, "steps": args.steps, "repeats": args.repeats, "runs": runs, "rows": rows},
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
