"""Ahead-of-time compiled trunks (compdiffuser.compiled): a real AOTInductor build of a tiny model, loaded by
the planner and by a real server on loopback, against eager."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import build_model_dir

from client.client import PlannerClient
from compdiffuser import compiled
from compdiffuser.checkpoint import ModelLoadError
from compdiffuser.planner import Planner
from compdiffuser.runtime import inference_shortcuts
from server.app import PlanningServer
from server.settings import ServerSettings

ROOT = Path(__file__).resolve().parent.parent
START, GOAL = [1.0, 1.0], [18.0, 17.0]
MAX_ROWS = 64
TRUNKS = {"unet", "start_encoder", "end_encoder"}
PLAN_ATOL = 2e-2
"""How far a compiled plan may lie from eager's (maze units; the tiny maze is 20 across): float rounding, which
20 denoising steps amplify. Measured in session 18 (a throwaway loop over the 4 modes x seeds 0-3 on this tiny
model): eager alone moves up to 8.9e-3 on a change of rounding (its 1-D layout against the channels-last one),
the compiled plans up to 1.0e-2 from eager; a wrong kernel moves plans by whole units."""


@pytest.fixture(scope="module")
def built(tmp_path_factory) -> Path:
    """A tiny chunk model with this machine's build (about a minute and a half on two cores: three trunks)."""
    directory = build_model_dir(tmp_path_factory.mktemp("compiled"))
    compiled.build(directory, max_rows=MAX_ROWS)
    return directory


@pytest.fixture
def copy(built, tmp_path) -> Path:
    """The built model directory, copied so that a test may damage it."""
    target = tmp_path / "tiny" / "v1"
    shutil.copytree(built, target)
    return target


def the_build(directory: Path) -> Path:
    (found,) = [p for p in (directory / compiled.COMPILED_DIR).iterdir() if p.is_dir()]
    return found


class Counting:
    """Counts the calls that reach a package."""

    def __init__(self, runner):
        self.runner, self.calls = runner, 0

    def __call__(self, *inputs):
        self.calls += 1
        return self.runner(*inputs)


def count_calls(planner: Planner) -> dict[str, Counting]:
    counters = {}
    for name, module in compiled.trunks(planner.denoiser).items():
        counters[name] = module.compiled.runner = Counting(module.compiled.runner)
    return counters


def test_build_records_what_it_was_made_from(built):
    build = the_build(built)
    record = json.loads((build / compiled.BUILD_RECORD).read_text())
    manifest = json.loads((built / "manifest.json").read_text())
    assert record["weights_sha256"] == manifest["files"]["planner.safetensors"]
    assert record["torch"] == torch.__version__ and record["isa_flags"] == compiled.isa_flags()
    assert set(record["packages"]) == TRUNKS and record["max_rows"] == MAX_ROWS
    assert record["graph_revision"] == compiled.GRAPH_REVISION
    for name, entry in record["packages"].items():
        assert (build / entry["file"]).is_file() and entry["max_abs_diff"] <= compiled.TOLERANCE, name
    assert not [p for p in build.parent.iterdir() if p.name.startswith(".")]  # no staging left behind


@pytest.mark.parametrize("mode", ["gsc", "parallel", "autoregressive", "backward_autoregressive"])
def test_compiled_plans_are_eager_plans(built, mode):
    fast = Planner.load(built, compiled="require")
    eager = Planner.load(built, compiled="off")
    assert fast.compiled.used and fast.compiled.directory == the_build(built)
    assert not eager.compiled.used and eager.compiled.reason == "off"
    counters = count_calls(fast)
    a = fast.plan(START, GOAL, seed=3, mode=mode, num_chunks=3)
    b = eager.plan(START, GOAL, seed=3, mode=mode, num_chunks=3)
    # float rounding only, amplified through the sampler's steps
    np.testing.assert_allclose(a.trajectory, b.trajectory, atol=PLAN_ATOL)
    np.testing.assert_allclose(a.candidate_scores, b.candidate_scores, rtol=1e-3, atol=1e-3)
    assert counters["unet"].calls > 0
    if mode == "gsc":  # a planner made around the loaded one's denoiser runs (and says) the same build
        again = Planner(fast.manifest, fast.denoiser, fast.invdyn)
        assert again.compiled == fast.compiled and again.compiled.used
        assert Planner(eager.manifest, eager.denoiser, eager.invdyn).compiled.reason == "not loaded from a directory"
        autocast = Planner(fast.manifest, fast.denoiser, fast.invdyn, compute_dtype="bfloat16")
        assert not autocast.compiled.used and autocast.compiled.reason == "the denoiser runs under bfloat16 autocast"
    # GSC conditions on no overlap, so its encoders never run; the other modes use them
    assert (counters["start_encoder"].calls > 0) == (mode != "gsc")


def test_eager_takes_what_the_package_was_not_built_for(built):
    planner = Planner.load(built, compiled="require")
    counters = count_calls(planner)
    unet = planner.denoiser.unet
    x, cond = compiled.example_inputs(planner.denoiser, "unet", 4)
    with torch.no_grad():
        expected = unet.eager_forward(x, cond)
        assert torch.allclose(unet(x, cond), expected, atol=compiled.TOLERANCE)
        assert counters["unet"].calls == 1
        big = compiled.example_inputs(planner.denoiser, "unet", MAX_ROWS + 1)
        unet(*big)  # more rows than exported
        assert not unet.compiled.applies((x.double(), cond.double()))  # another dtype
        assert not unet.compiled.applies((x[:, :8], cond))  # another chunk length
        with inference_shortcuts(compiled=False):  # the benchmarks' switch
            unet(x, cond)
        threads = torch.get_num_threads()
        torch.set_num_threads(threads + 1)  # not the thread count the package was generated for
        try:
            unet(x, cond)
        finally:
            torch.set_num_threads(threads)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            unet(x, cond)
    assert counters["unet"].calls == 1
    # training: gradients flow through eager
    x.requires_grad_(True)
    unet(x, cond).sum().backward()
    assert x.grad is not None and counters["unet"].calls == 1
    # a non-contiguous input is made dense for the package, not misread
    wide = torch.randn(4, x.shape[1], 2 * x.shape[2])[..., ::2]
    with torch.no_grad():
        assert torch.allclose(unet(wide, cond), unet.eager_forward(wide, cond), atol=compiled.TOLERANCE)
    assert counters["unet"].calls == 2


def edit_record(directory: Path, **changes) -> None:
    path = the_build(directory) / compiled.BUILD_RECORD
    record = json.loads(path.read_text())
    record.update(changes)
    path.write_text(json.dumps(record))


@pytest.mark.parametrize(
    ("damage", "reason"),
    [
        (lambda d: edit_record(d, torch="1.0.0"), r"built with torch 1\.0\.0, this is"),
        (lambda d: edit_record(d, isa_flags=[*compiled.isa_flags(), "avx1024"]), r"lacks: \['avx1024'\]"),
        (lambda d: edit_record(d, weights_sha256="0" * 64), "built from other weights"),
        (lambda d: edit_record(d, built_with_threads=torch.get_num_threads() + 1), r"built for \d+ torch threads"),
        (lambda d: edit_record(d, format=7), "build record format: expected 1, got 7"),
        (
            lambda d: edit_record(d, graph_revision=compiled.GRAPH_REVISION + 1),
            rf"graph revision {compiled.GRAPH_REVISION + 1}, this code reads 1 to {compiled.GRAPH_REVISION}",
        ),
        (lambda d: edit_record(d, graph_revision=True), "graph revision True, this code reads"),
        (lambda d: edit_record(d, graph_revision="2"), "graph revision '2', this code reads"),
        (lambda d: edit_record(d, graph_revision=None), "graph revision None, this code reads"),
        (lambda d: edit_record(d, packages={"unet": {"file": "unet.pt2"}}), r"packages with \['file', 'inputs'"),
        (
            lambda d: (the_build(d) / compiled.BUILD_RECORD).write_text("[1, 2]"),
            "build record: expected a JSON object, got list",
        ),
        (lambda d: (the_build(d) / "unet.pt2").write_bytes(b"not a package"), r"unet\.pt2: sha256 mismatch"),
        (lambda d: (the_build(d) / "end_encoder.pt2").unlink(), r"end_encoder\.pt2: listed in build\.json but missing"),
        (lambda d: shutil.rmtree(d / compiled.COMPILED_DIR), r"no compiled/ builds \(python -m compdiffuser"),
    ],
    ids=[
        "torch",
        "isa",
        "weights",
        "threads",
        "format",
        "revision",
        "revision-bool",
        "revision-text",
        "revision-null",
        "fields",
        "not-an-object",
        "tampered",
        "missing",
        "none",
    ],
)
def test_a_build_that_does_not_apply_runs_eager_or_is_refused(copy, damage, reason):
    damage(copy)
    planner = Planner.load(copy)  # auto
    assert not planner.compiled.used
    assert all(m.compiled is None for m in compiled.trunks(planner.denoiser).values())
    assert planner.plan(START, GOAL, seed=0).trajectory.shape[1] == 2
    with pytest.raises(ModelLoadError, match=reason):
        Planner.load(copy, compiled="require")


def test_the_newest_graph_revision_is_taken_and_an_older_one_still_used(copy, caplog):
    # A build from before graph revisions were recorded (revision 1) beside this code's: the newer is taken
    # whichever sorts first; alone, the older still runs (it computes the same function) and the log and
    # status say that a rebuild makes the newer graph.
    new = the_build(copy)
    for name in ("0" * 16, "f" * 16):  # sorts before and after the new build's key
        old = new.parent / name
        shutil.copytree(new, old)
        record = json.loads((old / compiled.BUILD_RECORD).read_text())
        del record["graph_revision"]
        (old / compiled.BUILD_RECORD).write_text(json.dumps(record))
    assert Planner.load(copy, compiled="require").compiled.key == new.name
    shutil.rmtree(new)
    with caplog.at_level("INFO", logger="compdiffuser.compiled"):
        planner = Planner.load(copy, compiled="require")
    assert planner.compiled.key in {"0" * 16, "f" * 16} and compiled.revision(planner.compiled.record) == 1
    hint = f"`python -m compdiffuser.compiled build {copy} --threads {torch.get_num_threads()}`"
    assert f"graph revision 1; {hint} makes revision {compiled.GRAPH_REVISION} (faster)" in caplog.text
    status = subprocess.run(
        [sys.executable, "-m", "compdiffuser.compiled", "status", str(copy.parent.parent)],
        capture_output=True,
        text=True,
        cwd=ROOT,
    )
    assert status.returncode == 0, status.stderr
    assert f"compiled {planner.compiled.key}, graph revision 1 (its record matches" in status.stdout, status.stdout
    assert f"{hint} makes revision {compiled.GRAPH_REVISION}, faster)" in status.stdout
    assert np.allclose(
        planner.plan(START, GOAL, seed=0).trajectory,
        Planner.load(copy, compiled="off").plan(START, GOAL, seed=0).trajectory,
        atol=PLAN_ATOL,
    )


def test_a_build_that_fails_its_checks_passes_to_the_next(copy, caplog):
    # The newest build's package is damaged: the load passes over it to an older build beside it, and says so.
    new = the_build(copy)
    old = new.parent / ("0" * 16)
    shutil.copytree(new, old)
    record = json.loads((old / compiled.BUILD_RECORD).read_text())
    record["graph_revision"] = 1
    (old / compiled.BUILD_RECORD).write_text(json.dumps(record))
    (new / "unet.pt2").write_bytes(b"damaged")
    with caplog.at_level("INFO", logger="compdiffuser.compiled"):
        planner = Planner.load(copy, compiled="require")
    assert planner.compiled.key == old.name
    assert f"using build {old.name}; passed over: {new / 'unet.pt2'}: sha256 mismatch" in caplog.text
    (old / "unet.pt2").write_bytes(b"damaged too")  # none left: both reasons are named
    with pytest.raises(ModelLoadError, match=rf"{new.name}/unet\.pt2: sha256 mismatch.*; .*{old.name}/unet\.pt2"):
        Planner.load(copy, compiled="require")
    assert not Planner.load(copy).compiled.used


def test_a_new_build_removes_only_the_builds_it_supersedes(copy):
    new = the_build(copy)
    record = json.loads((new / compiled.BUILD_RECORD).read_text())
    variants = {
        "0" * 16: {"graph_revision": 1},  # superseded: removed
        "1" * 16: {"graph_revision": 1, "built_with_threads": record["built_with_threads"] + 1},  # other threads
        "2" * 16: {"graph_revision": 1, "torch": "1.0.0"},  # another PyTorch
    }
    for name, changes in variants.items():
        shutil.copytree(new, new.parent / name)
        (new.parent / name / compiled.BUILD_RECORD).write_text(json.dumps(record | changes))
    (new.parent / ("3" * 16)).mkdir()  # no record: not ours to judge
    compiled._remove_superseded(copy, record, new)
    assert sorted(p.name for p in new.parent.iterdir()) == sorted([new.name, "1" * 16, "2" * 16, "3" * 16])


def test_a_package_that_disagrees_with_eager_is_refused(copy):
    # The weights change (as a retrained model's would) while the record still names the old ones: the load's
    # own check against eager catches it.
    from safetensors.torch import load_file, save_file

    from compdiffuser.checkpoint import sha256_file

    weights = copy / "planner.safetensors"
    tensors = load_file(weights)
    tensors = {k: v + 0.05 if k.startswith("unet.") else v for k, v in tensors.items()}
    save_file(tensors, weights)
    manifest = json.loads((copy / "manifest.json").read_text())
    manifest["files"]["planner.safetensors"] = sha256_file(weights)
    (copy / "manifest.json").write_text(json.dumps(manifest))
    edit_record(copy, weights_sha256=manifest["files"]["planner.safetensors"])
    with pytest.raises(ModelLoadError, match=r"unet\.pt2: does not run as eager does here: unet: package differs"):
        Planner.load(copy, compiled="require")
    assert not Planner.load(copy).compiled.used


def test_only_the_compiled_directory_is_let_through(copy, tmp_path):
    (copy / "compiled.pt2").write_bytes(b"x")
    with pytest.raises(ModelLoadError, match=r"compiled\.pt2: file not listed in the manifest"):
        Planner.load(copy, compiled="off")
    (copy / "compiled.pt2").unlink()
    shutil.move(copy / compiled.COMPILED_DIR, tmp_path / "elsewhere")
    (copy / compiled.COMPILED_DIR).symlink_to(tmp_path / "elsewhere")  # not a directory of the model's own
    with pytest.raises(ModelLoadError, match=r"compiled: file not listed in the manifest"):
        Planner.load(copy, compiled="off")


def test_a_bfloat16_planner_runs_eager_and_says_so(copy):
    planner = Planner.load(copy, compute_dtype="bfloat16")
    assert not planner.compiled.used and planner.compiled.reason == "the denoiser runs under bfloat16 autocast"
    assert all(m.compiled is None for m in compiled.trunks(planner.denoiser).values())
    with pytest.raises(ModelLoadError, match="compiled trunks are float32 CPU code and the denoiser runs under"):
        Planner.load(copy, compute_dtype="bfloat16", compiled="require")


def test_a_bad_setting_is_refused(copy):
    with pytest.raises(ValueError, match=r"compiled: expected one of \['auto', 'require', 'off'\], got 'yes'"):
        Planner.load(copy, compiled="yes")


def test_cli_status_and_build_refusal(copy, tmp_path):
    status = subprocess.run(
        [sys.executable, "-m", "compdiffuser.compiled", "status", str(copy.parent.parent)],
        capture_output=True,
        text=True,
        cwd=ROOT,
    )
    assert status.returncode == 0 and f"{copy}: compiled {the_build(copy).name}" in status.stdout
    missing = subprocess.run(
        [sys.executable, "-m", "compdiffuser.compiled", "build", str(tmp_path / "nowhere")],
        capture_output=True,
        text=True,
        cwd=ROOT,
    )
    assert missing.returncode == 1 and "nowhere: not a directory" in missing.stderr
    # a models root stands for its newest versions; an existing build is kept, not rebuilt
    again = subprocess.run(
        [sys.executable, "-m", "compdiffuser.compiled", "build", str(copy.parent.parent)],
        capture_output=True,
        text=True,
        cwd=ROOT,
    )
    assert again.returncode == 0 and f"{copy}: {the_build(copy)}" in again.stdout, again.stderr


@pytest.mark.parametrize("setting", ["auto", "off"])
def test_the_server_serves_and_reports_the_build(copy, setting):
    settings = ServerSettings(models=copy.parent.parent, port=0, metrics_port=0, grace_seconds=5, compiled=setting)
    server = PlanningServer(settings).start()
    try:
        with PlannerClient(f"127.0.0.1:{server.port}", model="tiny", timeout=30, retries=0) as client:
            info = client.get_model()
            result = client.plan(START, GOAL, seed=1, num_chunks=3, mode="gsc")
    finally:
        server.stop(grace=0)
    reference = Planner.load(copy, compiled="off").plan(START, GOAL, seed=1, num_chunks=3, mode="gsc")
    np.testing.assert_allclose(result.trajectory, reference.trajectory, atol=PLAN_ATOL)
    if setting == "auto":
        assert info.compiled_build == the_build(copy).name and info.compiled_reason == ""
    else:
        assert info.compiled_build == "" and info.compiled_reason == "off"


def test_plan_latency_puts_eager_and_compiled_side_by_side(copy, tmp_path):
    from bench import plan_latency

    out = tmp_path / "latency.json"
    args = ["--models", str(copy.parent.parent), "--repeats", "1", "--sections", "flops", "--json", str(out)]
    assert plan_latency.main([*args, "--no-reference"]) == 0
    tiny = json.loads(out.read_text())["models"]["tiny"]
    assert tiny["compiled_build"] == the_build(copy).name
    rows = tiny["utilisation"].values()
    assert all(r["p50_s"] > 0 and r["eager_p50_s"] > 0 and 0 < r["utilisation"] < 1 for r in rows)
    # the FLOPs are the plan's whole work, not only what runs outside the packages
    eager = Planner.load(copy, compiled="off")
    assert tiny["utilisation"]["gsc"]["flops"] == plan_latency.plan_flops(eager, route="off", mode="gsc")


def test_compiled_graphs_puts_both_revisions_side_by_side(built, tmp_path):
    # bench.compiled_graphs compiles the U-Net with each revision's Mish in a temporary directory (two more
    # tiny builds) and times them at the rows a GSC plan and 8 batched ones call the U-Net with.
    from bench import compiled_graphs

    def listing() -> dict:
        return {str(p): p.stat().st_mtime_ns for p in built.parent.parent.rglob("*")}

    before = listing()
    out = tmp_path / "graphs.json"
    models = str(built.parent.parent)
    args = ["--models", models, "--model", "tiny", "--repeats", "1", "--profile", "3", "--json", str(out)]
    assert compiled_graphs.main(args) == 0
    report = json.loads(out.read_text())
    assert report["graph_revision"] == compiled.GRAPH_REVISION
    tiny = report["models"]["tiny"]
    planner = Planner.load(built, compiled="off")
    gsc = planner.settings(route="off", mode="gsc")
    assert str(gsc.num_chunks * gsc.num_candidates) in tiny["rows"]
    assert len(tiny["rows"]) >= 2  # and the batched pass's
    for entry in tiny["rows"].values():
        assert entry["flops"] > 0 and all(0 < entry[f"{k}_utilisation"] < 1 for k in ("eager", "r1", "r2"))
    # --profile: two more builds whose kernels report to the profiler, their time split by kind of operator
    profile = tiny["profile"]
    assert profile["rows"] == min(int(r) for r in tiny["rows"]) and set(profile["revisions"]) == {"1", "2"}
    for entry in profile["revisions"].values():
        shares, top = entry["shares"], dict(entry["top"])
        assert all(0 <= v <= 1 for v in shares.values()) and shares["not attributed"] < 0.5
        assert shares["convolutions"] > shares["other"] and shares["fused loops"] > 0
        assert any("convolution" in name for name in top)  # the most self time: oneDNN's convolutions
    assert listing() == before  # the models directory is not touched
    with pytest.raises(SystemExit):
        compiled_graphs.main(["--models", models, "--model", "no-such-model"])


def test_a_build_without_a_compiler_says_so(copy, monkeypatch, tmp_path):
    monkeypatch.delenv("CXX", raising=False)
    monkeypatch.setenv("PATH", str(tmp_path))  # no g++, clang++ or c++ here
    with pytest.raises(compiled.CompiledBuildError, match=r"needs a C\+\+ compiler: none on PATH"):
        compiled.build(copy, force=True)
    assert the_build(copy).is_dir()  # the existing build is untouched


def test_a_monolithic_model_builds_and_plans_as_eager(tmp_path):
    directory = build_model_dir(tmp_path, name="tiny-dd", architecture="monolithic")
    compiled.build(directory, max_rows=MAX_ROWS)
    fast = Planner.load(directory, compiled="require")
    assert set(compiled.trunks(fast.denoiser)) == {"unet"}
    # it denoises the whole plan at once: any length in multiples of the U-Net's, the rest eager
    package, multiple = fast.denoiser.unet.compiled, fast.denoiser.unet.length_multiple
    cond = torch.randn(2, 8)
    with torch.no_grad():
        assert package.applies((torch.randn(2, 18 * multiple, 2), cond))
        assert not package.applies((torch.randn(2, 18 * multiple + 1, 2), cond))
        longest = compiled.MAX_FRAMES // multiple * multiple  # the exported range of lengths ends here
        assert package.applies((torch.randn(1, longest, 2), cond[:1]))
        assert not package.applies((torch.randn(1, longest + multiple, 2), cond[:1]))
    counters = count_calls(fast)
    a = fast.plan(START, GOAL, seed=2)
    b = Planner.load(directory, compiled="off").plan(START, GOAL, seed=2)
    np.testing.assert_allclose(a.trajectory, b.trajectory, atol=PLAN_ATOL)
    assert counters["unet"].calls > 0
