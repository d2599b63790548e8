"""Evaluate a model on OGBench's five tasks of its maze: success per task and seed, latency, figures.

    python -m client.evaluate --model models/pointmaze-giant-stitch --episodes-per-task 20 --seeds 0 1 2 \\
        --mode autoregressive --json OUT.json --figures DIR

``--model`` is a model name directory (its latest version is used) or a version directory. Each
(seed, task, episode) gets its own reset seed (``compdiffuser.episodes.episode_seed``), so runs are
reproducible and different seeds see different start/goal noise. The table shows success per task as
the mean over seeds, and the overall success rate as mean ± std over seeds (each seed's rate is the mean
over its 5 × N episodes). One PNG per task shows the first episode of the first seed, and another the
first failed episode of a task whose first episode succeeded. ``--tasks`` restricts the run to some tasks,
``--guidance-weight`` overrides the model's (in-process only), and ``--replay SEED TASK EPISODE`` runs and
draws just that episode of a report, with every plan it made.

A long evaluation (plain composition on giant takes an hour or more per mode) can be stopped and resumed:
with ``--json OUT.json``, every finished episode is appended to ``OUT.json.partial.jsonl``; run the same
command again with ``--resume`` and the episodes already in it are kept, not run again. The journal is
removed once the report is written; a journal written with other settings is refused.

``--batch-episodes K`` (an in-process maze model) runs K episodes side by side, each on its own thread and
env, and computes their plans together on the main thread (``client.lockstep``): the autoregressive modes,
whose calls are small, gain most (``python -m bench.batched_episodes``: giant's 8 first plans in one pass
give 2.2x the plans per second of one; results/bench/batched_episodes.txt). The same command gives the
same report (a resumed one batches its remaining episodes differently);
against K = 1 the outcomes are equal in distribution, not bit for bit (float32 rounding of batched kernels),
and the plan latencies are the passes' compute times, so time single plans with ``bench.plan_latency``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import shlex
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from client.client import PlannerClient
from client.lockstep import run_lockstep
from compdiffuser.ant_episodes import AntReplan
from compdiffuser.cube_episodes import CubeReplan
from compdiffuser.envs import LEGACY_ENV, Env, env_names, get_env
from compdiffuser.episodes import PlannerLike, ReplanPolicy, episode_seed
from compdiffuser.errors import PlanArgumentError
from compdiffuser.model_info import describe
from compdiffuser.runtime import available_cpus
from compdiffuser.types import ModelInfo, PlanOptions, Route
from compdiffuser_api.convert import model_info


def resolve_model_dir(path: Path) -> Path:
    """A version directory as given, or the latest version under a model-name directory."""
    if (path / "manifest.json").is_file():
        return path
    from compdiffuser.checkpoint import find_model_dirs  # in process only (it loads PyTorch)

    versions = find_model_dirs(path.parent).get(path.name)
    if not versions:
        raise SystemExit(f"--model {path}: neither a model version directory nor a directory of versions")
    return versions[-1]


@dataclass(frozen=True)
class ModelFacts:
    """What the report needs to know about the model, from a loaded Planner or from the server."""

    name: str
    version: str
    maze: str | None
    env: str = LEGACY_ENV
    state_indices: tuple[int, ...] = ()  # observation indices of the planned state (empty: all of it)
    state_fields: tuple[str, ...] = ()
    default_route: str = "off"
    act_aim: float | None = None  # the aim the model was evaluated at (ModelInfo.act_aim), for an ant's closed loop

    @classmethod
    def of(cls, planner) -> ModelFacts:
        """From a loaded Planner."""
        return cls.of_model(describe(planner))

    @classmethod
    def of_info(cls, info) -> ModelFacts:
        """From the server's ``ModelInfo`` message."""
        return cls.of_model(model_info(info))

    @classmethod
    def of_model(cls, info: ModelInfo) -> ModelFacts:
        """From a model's ``ModelInfo``, in process or decoded from the wire."""
        fields = (info.name, info.version, info.maze, info.env, info.state_indices, info.state_fields)
        return cls(*fields, info.default_route.value, info.act_aim or None)

    @property
    def family(self) -> Env:
        """The model's env family (``compdiffuser.envs``): its episodes, tasks and figures."""
        return get_env(self.env)

    def episode_settings(
        self,
        control: str | None,
        routed: bool,
        every: int | None = None,
        max_replans: int | None = None,
        drift: float | None = None,
        aim: float | None = None,
    ) -> tuple[str, object]:
        """The family's (control, replanning) for these flags, the aim defaulting to the one the model carries."""
        aim = self.act_aim if aim is None else aim
        return self.family.episode_settings(self, control, routed, every, max_replans, drift, aim)

    @property
    def dataset(self) -> str:
        return self.family.dataset_name(self.maze, None)

    @property
    def task_count(self) -> int:
        return self.family.task_count(self)

    def make_env(self):
        """The OGBench env the model's episodes run in."""
        return self.family.make_env(self)


class Journal:
    """Finished episodes of one evaluation, one JSON line each, so that a stopped run can resume.

    The first line is a header with everything that decides the episodes (model, version, seeds, tasks,
    episodes per task, the episode settings); resuming under a different header is refused, since the
    kept episodes would then belong to another evaluation."""

    def __init__(self, path: Path, header: dict, resume: bool):
        self.path = path
        self.entries: list[dict] = []
        header = json.loads(json.dumps(header))  # as it will read back (tuples become lists)
        if path.exists() and resume:
            lines = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
            if not lines or lines[0].get("header") != header:
                found = lines[0].get("header") if lines else None
                raise SystemExit(
                    f"--resume: {path} was written by an evaluation with other settings "
                    f"(expected {header}, found {found}); remove it or run without --resume"
                )
            self.entries = lines[1:]
        else:
            if path.exists():
                print(f"starting afresh: {path} exists (pass --resume to keep its episodes)", file=sys.stderr)
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps({"header": header}) + "\n")

    def append(self, entry: dict) -> None:
        with self.path.open("a") as stream:
            stream.write(json.dumps(entry) + "\n")
            stream.flush()

    def remove(self) -> None:
        self.path.unlink(missing_ok=True)


def evaluate(
    planner: PlannerLike,
    facts: ModelFacts,
    seeds: list[int],
    episodes_per_task: int,
    options: PlanOptions | None = None,
    *,
    tasks: list[int] | None = None,
    control: str = "waypoints",
    replan: ReplanPolicy | None = None,
    figures: Path | None = None,
    progress: bool = True,
    journal: Journal | None = None,
    batch_episodes: int = 1,
) -> dict:
    """Run ``episodes_per_task`` episodes of every task under every seed, planning with ``options``;
    returns the report (``print_report`` shows it). Episodes already in ``journal`` are kept, not run.
    ``batch_episodes`` > 1 (an in-process maze model only) runs that many episodes side by side with their
    plans computed in batched passes (``client.lockstep``); the report's plan latencies are then those
    passes' compute times."""
    tasks = list(tasks or range(1, facts.task_count + 1))
    if not set(tasks) <= set(range(1, facts.task_count + 1)):
        raise SystemExit(f"--tasks: expected task ids 1..{facts.task_count}, got {tasks}")
    if batch_episodes < 1:
        raise ValueError(f"batch_episodes: expected at least 1, got {batch_episodes}")
    if batch_episodes > 1 and (not facts.family.lockstep or not hasattr(planner, "plan_batch")):
        raise ValueError("batch_episodes: only for an in-process Planner (not a PlannerClient) of a lockstep env")
    options = options or PlanOptions()
    entries = journal.entries if journal is not None else []
    done = {(e["record"]["seed"], e["record"]["task"], e["record"]["episode"]): e for e in entries}
    runs = _Runs(facts, figures, control, seeds[0])
    order = [(seed, task, episode) for seed in seeds for task in tasks for episode in range(episodes_per_task)]
    todo = [key for key in order if key not in done]
    position = {key: i for i, key in enumerate(order)}
    cursor = 0  # episodes of ``order`` before it are in ``runs``, in that order (so figures are the same)
    desc = f"{facts.name} {options.mode or 'default mode'}"

    with tqdm(total=len(order), desc=desc, unit="ep", disable=not progress) as bar:

        def keep_until(limit: int) -> None:  # resumed from the journal: kept, not run again
            nonlocal cursor
            for key in order[cursor:limit]:
                runs.keep(done[key])
                bar.update(1)
            cursor = max(cursor, limit)

        def record(index: int, result) -> dict:  # the journal's entry, written as soon as an episode ends
            entry = _entry(*todo[index], result)
            if journal is not None:
                journal.append(entry)
            return entry

        def add(index: int, entry: dict, result) -> None:  # in ``order``: records and figures as run one by one
            nonlocal cursor
            keep_until(position[todo[index]])
            runs.add(entry, result)
            cursor += 1
            bar.update(1)
            bar.set_postfix(success=f"{np.mean([r['success'] for r in runs.records]):.0%}")

        def run_one(source, key, env):
            seed, task, episode = key
            return run_model_episode(
                source, facts, task, episode_seed(seed, task, episode), options, control=control, replan=replan, env=env
            )

        if batch_episodes == 1:
            with _env(facts) as env:
                for index, key in enumerate(todo):
                    result = run_one(planner, key, env)
                    add(index, record(index, result), result)
        else:
            entries: dict[int, dict] = {}
            run_lockstep(
                planner,
                todo,
                run_one,
                lambda index, result: add(index, entries.pop(index), result),
                batch_episodes,
                resource=lambda: _env(facts),  # one env per worker: an OGBench env leaks a file descriptor
                on_finished=lambda index, result: entries.__setitem__(index, record(index, result)),
            )
        keep_until(len(order))
    report = _report(facts, runs, seeds, tasks, episodes_per_task, control)
    if batch_episodes > 1:
        report["batch_episodes"] = batch_episodes
    return report


@contextlib.contextmanager
def _env(facts: ModelFacts):
    env = facts.make_env()
    try:
        yield env
    finally:
        env.close()


def _entry(seed: int, task: int, episode: int, result) -> dict:
    """An episode's journal entry and report record."""
    record = {
        "seed": seed,
        "task": task,
        "episode": episode,
        "reset_seed": result.seed,
        "success": result.success,
        "success_step": result.success_step,
        "replans": result.replans,
        "steps": result.steps,
        **result.outcome(),  # what the family's runner adds: an ant's falls and stalls
    }
    return {"record": record, "plan_seconds": list(result.plan_seconds), "settings": result.settings}


def run_model_episode(
    planner, facts: ModelFacts, task: int, seed: int, options=None, *, control=None, replan=None, env=None
):
    """One episode on the model's env with its family's runner (``control``: the family's default when None;
    ``replan``: the family's default for the route in effect)."""
    routed = Route(getattr(options, "route", None) or facts.default_route) != Route.OFF
    control, default_replan = facts.episode_settings(control, routed)
    replan = default_replan if replan is None else replan
    return facts.family.run_episode(planner, facts, task, seed, options, control=control, replan=replan, env=env)


def draw_episode(facts: ModelFacts, result, path: Path, title: str, plan: int = 0) -> Path:
    """A PNG of an episode with its ``plan``-th plan, as the model's env family draws it."""
    return facts.family.draw_episode(facts, result, path, title, plan)


class _Runs:
    """The episodes of one evaluation as they finish: their records, plan latencies and figures."""

    def __init__(self, facts: ModelFacts, figures: Path | None, control: str, first_seed: int):
        self.facts, self.figures, self.control, self.first_seed = facts, figures, control, first_seed
        self.records: list[dict] = []
        self.latencies: list[float] = []
        self.settings: dict = {}  # of the first episode's first plan
        self.failures_drawn: set[int] = set()  # tasks whose first failed episode has a figure

    def keep(self, entry: dict) -> None:
        self.records.append(entry["record"])
        self.latencies.extend(entry["plan_seconds"])
        self.settings = self.settings or entry["settings"]
        if not entry["record"]["success"]:
            self.failures_drawn.add(entry["record"]["task"])

    def add(self, entry: dict, result) -> None:
        """A finished episode: its entry (``_entry``) and, for its figure, the result."""
        seed, task, episode = (entry["record"][k] for k in ("seed", "task", "episode"))
        first_episode = seed == self.first_seed and episode == 0
        first_failure = not result.success and task not in self.failures_drawn
        if self.figures is not None and (first_episode or first_failure):
            self._draw(task, result, "" if first_episode else "-first-failure")
        self.keep(json.loads(json.dumps(entry)))  # as a resumed run will read it back

    def _draw(self, task: int, result, suffix: str) -> None:
        outcome = "success" if result.success else "failure"
        title = (
            f"{self.facts.name} {self.facts.version} task {task}: {outcome} ({self.control}, seed "
            f"{result.seed}, {result.replans} replans; first plan shown)"
        )
        draw_episode(self.facts, result, self.figures / f"{self.facts.name}-task{task}{suffix}.png", title)


def _report(facts: ModelFacts, runs: _Runs, seeds: list[int], tasks: list[int], per_task: int, control: str) -> dict:
    records, settings = runs.records, runs.settings
    by_seed = {s: 100 * np.mean([r["success"] for r in records if r["seed"] == s]) for s in seeds}
    by_task = {
        t: [100 * np.mean([r["success"] for r in records if r["seed"] == s and r["task"] == t]) for s in seeds]
        for t in tasks
    }
    return {
        "model": facts.name,
        "version": facts.version,
        "maze": facts.maze,
        "env": facts.env,
        "dataset": facts.dataset,
        "mode": None if settings["mode"] is None else str(settings["mode"]),  # None: a direct route sampled nothing
        "control": control,
        "num_chunks": settings["num_chunks"],  # of each episode's first plan; replans may use fewer
        "num_candidates": settings["num_candidates"],
        "denoise_steps": settings["denoise_steps"],
        "obstacle_guidance": settings.get("obstacle_guidance", 0.0),
        "route": str(settings.get("route", "off")),
        "max_replans": settings.get("max_replans"),
        **({"replan_every": settings["replan_every"]} if "replan_every" in settings else {}),
        **({"replan_drift": settings["replan_drift"]} if settings.get("replan_drift") else {}),
        "seeds": seeds,
        "episodes_per_task": per_task,
        "success_by_task": {str(t): float(np.mean(v)) for t, v in by_task.items()},
        "success_by_seed": {str(s): float(v) for s, v in by_seed.items()},
        "success_mean": float(np.mean(list(by_seed.values()))),
        "success_std": float(np.std(list(by_seed.values()))),
        "success_steps_mean": _mean_or_none([r["success_step"] for r in records if r["success"]]),
        "replans_mean": float(np.mean([r["replans"] for r in records])),
        **_outcome_counts(records),
        "plan_latency_p50_s": float(np.percentile(runs.latencies, 50)),
        "plan_latency_p95_s": float(np.percentile(runs.latencies, 95)),
        "plans": len(runs.latencies),
        "episodes": records,
    }


def _outcome_counts(records: list[dict]) -> dict:
    """How many episodes ended each way a family's runner records (the ant's ``fell`` and ``stuck``), if any."""
    flags = [k for k in ("fell", "stuck") if records and k in records[0]]
    return {f"episodes_{k}": int(sum(bool(r[k]) for r in records)) for k in flags}


def _mean_or_none(values: list) -> float | None:
    return float(np.mean(values)) if values else None


def print_report(report: dict) -> None:
    dataset = report.get("dataset") or get_env(report.get("env", LEGACY_ENV)).dataset_name(report["maze"], None)
    print(
        f"{report['model']} {report['version']} on {dataset}: mode {report['mode']}, "
        f"route {report.get('route', 'off')}, "
        f"{report['control']} control, n={report['num_chunks']}, {report['num_candidates']} candidates, "
        f"{report['denoise_steps']} denoising steps; seeds {report['seeds']}, "
        f"{report['episodes_per_task']} episodes per task"
    )
    print(f"{'task':>6} {'success %':>10}")
    for task, value in report["success_by_task"].items():
        print(f"{task:>6} {value:>10.1f}")
    print(
        f"plan latency p50 {report['plan_latency_p50_s']:.3f} s, p95 {report['plan_latency_p95_s']:.3f} s "
        f"over {report['plans']} plans"
        + (
            f" (compute time of batched passes of up to {report['batch_episodes']} episodes' plans)"
            if report.get("batch_episodes", 1) > 1
            else ""
        )
    )
    steps = report.get("success_steps_mean")
    print(
        f"overall success {report['success_mean']:.1f} ± {report['success_std']:.1f} % (std over seeds); "
        f"mean success step {'—' if steps is None else f'{steps:.0f}'}, "
        f"mean replans {report.get('replans_mean', 0.0):.2f}"
        + "".join(
            f", {report[k]} {k.removeprefix('episodes_')}" for k in ("episodes_fell", "episodes_stuck") if k in report
        )
    )


def replay(
    planner: PlannerLike,
    facts: ModelFacts,
    seed: int,
    task: int,
    episode: int,
    figures: Path,
    options: PlanOptions,
    **run_settings,
) -> int:
    """Run one episode of a report again (``options`` and ``run_settings``: ``run_episode``'s, as the
    report used them) and draw each plan it made over the executed path."""
    result = run_model_episode(planner, facts, task, episode_seed(seed, task, episode), options, **run_settings)
    outcome = f"success at step {result.success_step}" if result.success else "failure"
    print(f"seed {seed} task {task} episode {episode} (reset seed {result.seed}): {outcome}, {result.replans} replans")
    for index, (step, _) in enumerate(result.plans):
        name = f"{facts.name}-seed{seed}-task{task}-episode{episode}-plan{index}.png"
        title = (
            f"{facts.name} {facts.version} seed {seed} task {task} episode {episode}: {outcome}; "
            f"plan {index} made at step {step}"
        )
        print(f"wrote {draw_episode(facts, result, figures / name, title, index)}")
    return 0


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m client.evaluate", description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--model", required=True, help="models/<name> or models/<name>/<version>; with --target, the model's name"
    )
    parser.add_argument("--target", default=None, help="evaluate through a planning server at HOST:PORT")
    parser.add_argument("--episodes-per-task", type=int, default=20)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--mode", default=None, help="composition mode (default: the model's)")
    parser.add_argument(
        "--control",
        default=None,
        choices=sorted({control for name in env_names() for control in get_env(name).controls}),
        help="maze: waypoints (default) or actions; cube-single: track (default: closed-loop inverse dynamics toward "
        "the plan's next frame, the service's Act) or actions (the plan's own, open loop)",
    )
    parser.add_argument("--num-chunks", type=int, default=None)
    parser.add_argument("--num-candidates", type=int, default=None)
    parser.add_argument("--denoise-steps", type=int, default=None)
    parser.add_argument("--max-replans", type=int, default=None, help="default: the maze's reference setting")
    parser.add_argument(
        "--replan-every",
        type=int,
        default=None,
        help=f"cube-single: replan from the observed state every N env steps (default {CubeReplan.every})",
    )
    parser.add_argument(
        "--replan-drift",
        type=float,
        default=None,
        help="cube-single: also replan when the observed cube is this many metres from where the plan has it "
        "(default: 0.03 with a route, none without; 0: never)",
    )
    parser.add_argument(
        "--aim",
        type=float,
        default=None,
        help="ant: how far along the plan (units of path) the inverse dynamics is aimed every step (default: the "
        f"model's act_aim where its manifest sets one, else {AntReplan.aim:g}; further walks faster and cuts corners "
        "closer)",
    )
    parser.add_argument("--tasks", type=int, nargs="+", default=None, help="task ids (default: all five)")
    parser.add_argument(
        "--guidance-weight", type=float, default=None, help="override the model's CFG weight (in-process only)"
    )
    parser.add_argument(
        "--obstacle-guidance",
        type=float,
        default=None,
        help="map-aware planning weight in [0, 1] (compdiffuser.obstacles; default: the model's)",
    )
    parser.add_argument(
        "--route",
        choices=("off", "segments", "direct"),
        default=None,
        help="plan over the model's route graph (compdiffuser.routes; default: the model's)",
    )
    parser.add_argument(
        "--compute-dtype",
        choices=("float32", "bfloat16"),
        default="float32",
        help="denoiser precision (in-process only)",
    )
    parser.add_argument(
        "--compiled",
        choices=("auto", "require", "off"),
        default="auto",
        help="the denoiser's compiled trunks (in-process only; python -m compdiffuser.compiled): auto uses the "
        "model directory's build for this machine where there is one",
    )
    parser.add_argument(
        "--replay",
        type=int,
        nargs=3,
        metavar=("SEED", "TASK", "EPISODE"),
        default=None,
        help="run only this episode and draw every plan it made into --figures",
    )
    parser.add_argument("--json", type=Path, default=None, help="write the full report here")
    parser.add_argument("--figures", type=Path, default=None, help="write one PNG per task here")
    parser.add_argument(
        "--resume",
        action="store_true",
        help="keep the finished episodes of a stopped run with the same settings (from --json's .partial.jsonl)",
    )
    parser.add_argument(
        "--batch-episodes",
        type=int,
        default=1,
        metavar="K",
        help="run K episodes side by side and compute their plans in batched passes (in-process maze models; "
        "see python -m bench.batched_episodes for the gain; outcomes equal in distribution, not bit for bit, "
        "and plan latencies are the passes' compute times; client.lockstep)",
    )
    parser.add_argument("--no-progress", action="store_true")
    return parser


def _planner(args: argparse.Namespace, options: PlanOptions):
    """The planner to evaluate (a server's model through PlannerClient, or a model loaded here), its facts,
    and, in process, ``options`` resolved against it (every option checked before any episode)."""
    resolved = None
    if args.target:
        planner = PlannerClient(args.target, model=args.model, timeout=300)
        info = planner.get_model()
        facts = ModelFacts.of_info(info)
        if args.compute_dtype != "float32":
            raise SystemExit("--compute-dtype: only for an in-process model (without --target)")
        if args.compiled != "auto":
            raise SystemExit("--compiled: only for an in-process model (without --target; the server has its own)")
    else:
        import torch  # in process only: evaluating through a server needs neither PyTorch nor the Planner

        from compdiffuser.checkpoint import ModelLoadError
        from compdiffuser.planner import Planner

        torch.set_num_threads(available_cpus())
        try:
            planner = Planner.load(
                resolve_model_dir(Path(args.model)), compute_dtype=args.compute_dtype, compiled=args.compiled
            )
        except ModelLoadError as error:
            raise SystemExit(f"--model: {error}") from None
        facts = ModelFacts.of(planner)
        try:  # every option through the planner's own resolution, before any episode
            resolved = planner.settings(options)
        except PlanArgumentError as error:
            raise SystemExit(f"--{error.field.replace('_', '-')}: {error}") from None
    return planner, facts, resolved


def _journal(args: argparse.Namespace, facts: ModelFacts, replan: ReplanPolicy | None) -> Journal:
    header = {  # everything that decides the episodes
        "model": facts.name,
        "version": facts.version,
        "seeds": args.seeds,
        "tasks": args.tasks,
        "episodes_per_task": args.episodes_per_task,
        "guidance_weight": args.guidance_weight,
        "compute_dtype": args.compute_dtype,
        "target": bool(args.target),
        "control": args.control,
        "mode": args.mode,
        "num_chunks": args.num_chunks,
        "num_candidates": args.num_candidates,
        "denoise_steps": args.denoise_steps,
        "replan": None if replan is None else asdict(replan),
        "obstacle_guidance": args.obstacle_guidance,
        "route": args.route,
    }
    if args.batch_episodes > 1:  # absent at 1, so that journals from before the option still resume
        header["batch_episodes"] = args.batch_episodes
    return Journal(args.json.with_name(args.json.name + ".partial.jsonl"), header, args.resume)


def _resolved_command(argv: list[str], args: argparse.Namespace, replan) -> str:
    """The command line as given, with the episode settings it left to defaults appended as flags (the
    control, the route, and a cube model's replanning), so that it reproduces the report after a default
    changes."""
    added = {"--control": args.control, "--route": args.route}
    if isinstance(replan, CubeReplan):
        added |= {
            "--replan-every": replan.every,
            "--max-replans": replan.max_replans,
            "--replan-drift": 0 if replan.drift is None else f"{replan.drift:g}",
        }
    if isinstance(replan, AntReplan):
        added |= {"--aim": f"{replan.aim:g}"}
    argv = [item for item in argv if item != "--resume"]  # how the run was carried out, not what it ran
    given = {item.split("=", 1)[0] for item in argv}
    extra = [part for flag, value in added.items() if flag not in given for part in (flag, str(value))]
    return shlex.join(["python", "-m", "client.evaluate", *argv, *extra])


def main(argv: list[str] | None = None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    if args.resume and args.json is None:
        parser.error("--resume: needs --json OUT.json (the journal is OUT.json.partial.jsonl)")
    if args.batch_episodes < 1:
        parser.error(f"--batch-episodes: expected at least 1, got {args.batch_episodes}")
    if args.batch_episodes > 1 and (args.target or args.replay is not None):
        parser.error("--batch-episodes: only for an in-process evaluation (not with --target or --replay)")
    if args.obstacle_guidance is not None and not 0 <= args.obstacle_guidance <= 1:
        parser.error(f"--obstacle-guidance: expected a number in [0, 1], got {args.obstacle_guidance}")

    options = PlanOptions(
        num_chunks=args.num_chunks,
        mode=args.mode,
        num_candidates=args.num_candidates,
        denoise_steps=args.denoise_steps,
        obstacle_guidance=args.obstacle_guidance,
        guidance_weight=args.guidance_weight,
        route=args.route,
    )
    planner, facts, resolved = _planner(args, options)
    args.route = options.route_for(Route(facts.default_route)).value  # as run: the journal and the command say it
    if args.batch_episodes > 1 and not facts.family.lockstep:
        parser.error(f"--batch-episodes: not for {facts.env} models (their episodes do not run in lockstep)")
    try:
        args.control, replan = facts.episode_settings(
            args.control, args.route != "off", args.replan_every, args.max_replans, args.replan_drift, args.aim
        )
    except ValueError as error:
        parser.error(str(error))  # a flag or a model the family's episodes cannot take
    episode = {"control": args.control, "replan": replan}
    if args.replay is not None:
        if args.figures is None:
            raise SystemExit("--replay: needs --figures DIR for its pictures")
        return replay(planner, facts, *args.replay, args.figures, options, **episode)
    journal = _journal(args, facts, replan) if args.json is not None else None
    report = evaluate(
        planner,
        facts,
        args.seeds,
        args.episodes_per_task,
        options,
        tasks=args.tasks,
        figures=args.figures,
        progress=not args.no_progress,
        journal=journal,
        batch_episodes=args.batch_episodes,
        **episode,
    )
    if not args.target:
        # A monolithic model has no condition to guide (method.md §6.1): no weight, rather than the manifest's.
        report["guidance_weight"] = resolved.guidance_weight if planner.architecture.guided else None
        report["compute_dtype"] = args.compute_dtype
        report["compiled"] = planner.compiled.summary
    report["command"] = _resolved_command(argv if argv is not None else sys.argv[1:], args, replan)
    print_report(report)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=2) + "\n")
    if journal is not None:
        journal.remove()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
