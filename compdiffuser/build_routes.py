"""Build a model's route graph (``compdiffuser.routes``) from the dataset it was trained on.

    python -m compdiffuser.build_routes --model models/pointmaze-giant-stitch/v1 --version v2 [--kind sparse]

The model directory is copied to a new version directory (weights unchanged, so git stores them once) with
``routes.safetensors`` added and listed, with its sha256, in the manifest; ``--default-route`` also sets the
manifest's ``planning.route``. The dataset is regenerated first if it is missing (same seed, same episodes).
"""

from __future__ import annotations

import argparse
import shutil
import sys
import time
from pathlib import Path

from compdiffuser.manip_routes import ManipulationGraph, ManipulationSpec, build_manipulation_graph
from compdiffuser.routes import GRAPH_KINDS, ROUTES_FILE, GraphSpec, build_graph


def build_for_model(
    model_dir: Path,
    version: str,
    spec: GraphSpec | None,
    dataset: Path | None,
    models_dir: Path | None,
    default_route: str | None = None,
):
    """Copy ``model_dir`` to a new version directory with a route graph built from the model's own dataset,
    listed and hashed in its manifest (``default_route``, when given, becomes its ``planning.route``).
    ``spec`` configures a point-maze graph (None: the defaults); a cube model's graph has its own
    (``ManipulationSpec``) and refuses one. Returns (directory, graph, build seconds)."""
    from compdiffuser import data as datasets
    from compdiffuser.checkpoint import read_manifest, sha256_file, verify_files

    manifest = read_manifest(model_dir)
    verify_files(model_dir, manifest)
    d = manifest.data
    if d.env not in ("pointmaze", "cube-single"):
        raise SystemExit(f"--model: expected a point-maze or cube-single model, got env {d.env!r}")
    if d.env == "cube-single" and spec is not None:
        raise SystemExit(
            "--kind/--every/--centres/--link-radius/--attach-radius: these configure a point-maze graph; "
            f"{model_dir} is a cube-single model, whose manipulation graph takes none of them"
        )
    target = (models_dir or model_dir.parent) / version
    if target.exists():
        raise SystemExit(f"{target}: exists; choose another --version")
    path = dataset or datasets.dataset_path_for(d)
    states = datasets.split_episodes(datasets.ensure_dataset(d, path), "observations")
    if d.episodes is not None and len(states) != d.episodes:
        raise SystemExit(f"{path}: {len(states)} episodes, the model was trained on {d.episodes}")
    began = time.perf_counter()
    if d.env == "cube-single":
        indices = list(d.state_indices)
        graph = build_manipulation_graph([e[:, indices] for e in states], d.state_fields, ManipulationSpec())
    else:
        graph = build_graph(states, spec or GraphSpec())
    seconds = time.perf_counter() - began
    shutil.copytree(model_dir, target)
    graph.save(target / ROUTES_FILE)
    manifest.version = version
    manifest.files[ROUTES_FILE] = sha256_file(target / ROUTES_FILE)
    if default_route is not None:
        manifest.planning.route = default_route
    (target / "manifest.json").write_text(manifest.model_dump_json(indent=2) + "\n")
    write_card_section(target, graph, seconds, source=model_dir, default_route=default_route)
    return target, graph, seconds


CARD_SECTION = "## Route graph"


def write_card_section(directory: Path, graph, seconds: float, source: Path, default_route: str | None = None) -> None:
    """Put a "Route graph" section (what was built, from what, how long it took, the command that rebuilds
    it) before the card's evaluation section, replacing an earlier one; the card's hash in the manifest follows."""

    spec = graph.spec
    rebuild = f"python -m compdiffuser.build_routes --model {source} --version {directory.name}"
    rebuild += f" --models-dir {directory.parent}"
    if not isinstance(graph, ManipulationGraph):  # a manipulation graph's spec is fixed: no graph flags
        nodes_flag = f"--every {spec.every}" if spec.kind == "dense" else f"--centres {spec.centres}"
        rebuild += f" --kind {spec.kind} {nodes_flag} --link-radius {spec.link_radius:g}"
        rebuild += f" --attach-radius {spec.attach_radius:g}"
    rebuild += "" if default_route is None else f" --default-route {default_route}"
    if isinstance(graph, ManipulationGraph):
        write_manipulation_section(directory, graph, seconds, source, rebuild)
        return
    if spec.kind == "dense":
        nodes = f"every {spec.every}th state of every episode (and its last)"
        edges = (
            f"consecutive nodes of one episode both ways (cost: env steps), and up to {spec.max_links} links per node "
            f"to nodes of other episodes within {spec.link_radius:g} units (cost: distance / {spec.link_speed:g} + 1)"
        )
    else:
        nodes = f"{spec.centres} k-means centres of all dataset states (seed {spec.seed})"
        edges = (
            "centres whose cells an episode passes between in consecutive states "
            f"(cost: distance / {spec.link_speed:g})"
        )
    size = (directory / ROUTES_FILE).stat().st_size
    section = (
        f"{CARD_SECTION}\n\n"
        f"`{ROUTES_FILE}` ({size / 1e6:.2f} MB, built in {seconds:.1f} s from the training dataset, without the wall "
        f"map): {graph.num_nodes:,} nodes, {graph.num_edges:,} directed edges. Nodes: {nodes}. Edges: {edges}. "
        f"Start and goal link to their {spec.attach_neighbours} nearest nodes within {spec.attach_radius:g} units. "
        f"The planner's weights are those of `{source}`. Rebuild: `{rebuild}`\n\n"
    )
    _put_section(directory, section)


def _put_section(directory: Path, section: str) -> None:
    """The card with ``section`` before its evaluation (replacing an earlier route section), retitled to the
    new version; the card's hash in the manifest follows."""
    from compdiffuser.checkpoint import CARD, write_text_file

    card = (directory / CARD).read_text()
    title, _, body = card.partition("\n")
    if title.startswith("# "):  # "# <name> <version>" of the model it was copied from
        card = f"# {title[2:].rsplit(' ', 1)[0]} {directory.name}\n{body}"
    if CARD_SECTION in card:
        before, rest = card.split(CARD_SECTION, 1)
        after = rest[rest.index("\n## ") + 1 :] if "\n## " in rest else ""
        card = before + after
    head, evaluation = card.split("## Evaluation", 1) if "## Evaluation" in card else (card, None)
    card = head.rstrip() + "\n\n" + section + ("" if evaluation is None else "## Evaluation" + evaluation)
    write_text_file(directory, CARD, card)


def write_manipulation_section(
    directory: Path, graph: ManipulationGraph, seconds: float, source: Path, rebuild: str
) -> None:
    spec = graph.spec
    size = (directory / ROUTES_FILE).stat().st_size
    section = (
        f"{CARD_SECTION}\n\n"
        f"`{ROUTES_FILE}` ({size / 1e6:.2f} MB, built in {seconds:.1f} s from the training play data): a manipulation "
        f"graph (`compdiffuser.manip_routes`), {graph.num_nodes:,} nodes (every {spec.every}th planned state of every "
        f"episode, float16), {graph.num_edges:,} directed edges: forward in time within an episode (cost: env steps) "
        f"and up to {spec.max_links} links per node to states of other episodes within {spec.link_radius * 100:g} cm "
        f"(arm, cube, gripper opening x {spec.gripper_weight:g} m, yaws x {spec.yaw_weight:g} m; cost: distance / "
        f"{spec.link_speed:g} m per step + 1). A start attaches to resting cubes within {spec.attach_cube * 100:g} cm "
        f"(2 and 4 times that where none is so close) with the gripper open above them, or to states within "
        f"{spec.attach_radius * 100:g} cm; the goal is every state with the cube within {spec.goal_radius * 100:g} cm "
        f"of the goal's. The planner's and inverse dynamics' weights are those of `{source}`. Rebuild: "
        f"`{rebuild}`\n\n"
    )
    _put_section(directory, section)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m compdiffuser.build_routes", description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", type=Path, required=True, help="models/<name>/<version> to start from")
    parser.add_argument("--version", required=True, help="the new version directory's name, e.g. v2")
    parser.add_argument("--models-dir", type=Path, default=None, help="default: beside --model")
    parser.add_argument(
        "--dataset",
        type=Path,
        default=None,
        help="default: data/pointmaze-<maze>-<kind>-seed<s>.npz or data/cube-single-play-seed<s>.npz",
    )
    maze = parser.add_argument_group("point-maze graphs (a cube model's graph takes none of these)")
    maze.add_argument("--kind", choices=GRAPH_KINDS, default=None, help="default: dense")
    maze.add_argument("--every", type=int, default=None, help=f"dense: env steps between nodes ({GraphSpec.every})")
    maze.add_argument("--centres", type=int, default=None, help=f"sparse: k-means centres ({GraphSpec.centres})")
    maze.add_argument("--link-radius", type=float, default=None, help=f"default {GraphSpec.link_radius:g}")
    maze.add_argument(
        "--attach-radius",
        type=float,
        default=None,
        help="how far a start or goal may be from its nearest node (default: 2 dense, 4 sparse: one cell)",
    )
    parser.add_argument("--default-route", choices=("off", "segments", "direct"), default=None)
    args = parser.parse_args(argv)
    given = {
        name: value
        for name in ("kind", "every", "centres", "link_radius", "attach_radius")
        if (value := getattr(args, name)) is not None
    }
    spec = None
    if given:
        kind = given.pop("kind", "dense")
        attach = given.pop("attach_radius", 2.0 if kind == "dense" else 4.0)
        try:
            spec = GraphSpec(kind=kind, attach_radius=attach, **given)
        except ValueError as error:
            parser.error(str(error))
    target, graph, seconds = build_for_model(
        args.model, args.version, spec, args.dataset, args.models_dir, default_route=args.default_route
    )
    size = (target / ROUTES_FILE).stat().st_size
    print(
        f"{target}: {graph.num_nodes} nodes, {graph.num_edges} edges, built in {seconds:.1f} s, "
        f"{ROUTES_FILE} {size / 1e6:.2f} MB",
        file=sys.stderr,
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
