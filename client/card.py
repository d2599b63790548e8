"""Write evaluation results into a model card (and the card's hash into the manifest).

    python -m client.card models/pointmaze-medium-stitch/v1 results/pointmaze-medium-stitch/*.json

Everything from the card's ``## Evaluation`` heading on is replaced by a table built from the JSON
reports of ``python -m client.evaluate``, each row with the command that produced it.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from compdiffuser.checkpoint import CARD, write_text_file
from compdiffuser.cube_episodes import CUBE_MAX_STEPS
from compdiffuser.envs import LEGACY_ENV, Env, get_env

HEADING = "## Evaluation"


def _family(report: dict) -> Env:
    """The env family of a report (reports from before the ``env`` key are point-maze ones)."""
    return get_env(report.get("env", LEGACY_ENV))


def evaluation_section(reports: list[dict]) -> str:
    family = _family(reports[0])
    lines = [
        HEADING,
        "",
        *family.card_intro,
        family.card_routes,
        "",
        "| mode | route | control | n | candidates | denoising steps | guidance | obstacle guidance | "
        "seeds × episodes/task | success % | task 1 | task 2 | task 3 | task 4 | task 5 | mean steps | "
        "plan p50 s | plan p95 s |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in reports:
        by_task = r["success_by_task"]
        tasks = " | ".join(f"{by_task[str(t)]:.0f}" if str(t) in by_task else "—" for t in range(1, 6))
        guidance = r.get("guidance_weight", "model's")  # reports before the field ran the model's weight
        if r["mode"] == "monolithic" or guidance is None:
            # The Decision-Diffuser baseline has no condition to guide (method.md §6.1). Its reports before
            # the field was null carry the manifest's unused weight.
            guidance = "none"
        route = r.get("route", "off")
        sampling = (r["mode"], r["num_chunks"], r["num_candidates"], r["denoise_steps"], guidance)
        if route == "direct":
            sampling = ("—",) * 5
        steps = r.get("success_steps_mean")
        replans = r.get("max_replans")  # absent in reports from before the field
        control = r["control"] + ("" if replans is None else f", ≤ {replans} replans" if replans else ", one plan")
        if r.get("replan_every") and r["replan_every"] < CUBE_MAX_STEPS:  # a route's: only when it runs out
            control += f", a plan every {r['replan_every']} steps"
        if r.get("replan_drift"):
            control += f", and at {r['replan_drift'] * 100:g} cm of cube drift"
        batched = r.get("batch_episodes", 1)
        passes = f" (passes of ≤ {batched} plans)" if batched > 1 else ""  # compute time of batched passes
        p50, p95 = (f"{r[f'plan_latency_{q}_s']:.3f}{passes}" for q in ("p50", "p95"))
        lines.append(
            f"| {sampling[0]} | {route} | {control} | {sampling[1]} | {sampling[2]} | {sampling[3]} | "
            f"{sampling[4]} | {r.get('obstacle_guidance', 0.0):g} | "
            f"{len(r['seeds'])} × {r['episodes_per_task']} | {r['success_mean']:.1f} ± {r['success_std']:.1f} | "
            f"{tasks} | {'—' if steps is None else f'{steps:.0f}'} | {p50} | {p95} |"
        )
    lines += ["", "Commands (seeds as listed; each report's JSON is committed under `results/`):", ""]
    lines += [f"- `{command}`" for command in map(_reproducing, reports)]
    return "\n".join(lines) + "\n"


def _reproducing(report: dict) -> str:
    """The report's command, made to reproduce it today (as its env family says)."""
    command = report["command"].replace(" --resume", "")  # reports before the command dropped it themselves
    return _family(report).reproducing(report, command)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m client.card", description=__doc__.split("\n\n")[0])
    parser.add_argument("model_dir", type=Path)
    parser.add_argument("reports", type=Path, nargs="+", help="JSON reports of client.evaluate")
    args = parser.parse_args(argv)
    reports = [json.loads(path.read_text()) for path in args.reports]
    card = (args.model_dir / CARD).read_text()
    head = card.split(HEADING, 1)[0].rstrip() + "\n\n"
    write_text_file(args.model_dir, CARD, head + evaluation_section(reports))
    print(f"updated {args.model_dir / CARD}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
