"""The benchmarks run end to end on tiny inputs (their numbers are not checked here: tests pin behaviour)."""

import json
import shutil

import pytest
from conftest import build_model_dir
from test_grid_routes import direct_default_model

from bench import (
    batched_episodes,
    denoiser_parts,
    forward_backends,
    plan_latency,
    scaling,
    service_overhead,
    throughput,
    train_processes,
    train_throughput,
)

TINY_TRAINING_CONFIG = (
    'name = "tiny"\nversion = "v1"\n[data]\nmaze = "medium"\n[geometry]\nhorizon = 16\noverlap = 6\nstride = 4\n'
    "[denoiser]\nbase_dim = 8\ndim_mults = [1, 2]\ntime_dim = 8\noverlap_feature_dim = 8\ntoken_dim = 4\n"
    "encoder_base_dim = 8\nencoder_dim_mults = [1, 2]\nencoder_time_dim = 8\nencoder_mlp_dims = [16]\n"
    "[planner]\nsteps = 10\nbatch_size = 4\n[invdyn]\nbatch_size = 8\n[invdyn.network]\nhidden_dim = 8\n"
)


def test_train_throughput_runs(tmp_path):
    config = tmp_path / "tiny.toml"
    config.write_text(TINY_TRAINING_CONFIG)
    out = tmp_path / "train.json"
    assert (
        train_throughput.main(
            ["--configs", str(config), "--repeats", "1", "--steps", "1", "--no-reference", "--json", str(out)]
        )
        == 0
    )
    report = json.loads(out.read_text())
    rows = report["rows"]
    assert [r["config"] for r in rows] == ["tiny", train_throughput.UNSTRIDED, train_throughput.ONE_D]
    assert all(r["planner_samples_per_s"] > 0 and r["planner_flops_per_sample"] > 0 for r in rows)
    assert all(r["planner_peak_share"] > 0 and r["invdyn_peak_share"] > 0 for r in rows)
    fp32, bf16 = report["sac"]
    # one update at OGBench's sizes: three (256, 256) MLPs' forward and backward passes, about 2.4 MFLOP a sample
    assert fp32["flops_per_sample"] == bf16["flops_per_sample"]
    assert 1.5e6 < fp32["flops_per_sample"] < 4e6
    assert report["sac_bf16_ratio"] == bf16["samples_per_s"] / fp32["samples_per_s"]


def test_plan_latency_runs(tmp_path):
    build_model_dir(tmp_path / "models")
    out = tmp_path / "latency.json"
    assert (
        plan_latency.main(
            [
                "--models",
                str(tmp_path / "models"),
                "--repeats",
                "1",
                "--chunks",
                "1",
                "2",
                "--candidates",
                "1",
                "--steps",
                "2",
                "--no-reference",
                "--json",
                str(out),
            ]
        )
        == 0
    )
    report = json.loads(out.read_text())
    assert set(report["models"]["tiny"]["chunks"]) == {"parallel", "autoregressive", "backward_autoregressive", "gsc"}
    utilisation = report["models"]["tiny"]["utilisation"]
    assert set(utilisation) == {"parallel", "autoregressive", "backward_autoregressive", "gsc", "8 batched"}
    assert all(0 < row["utilisation"] < 1 and row["flops"] > 0 for row in utilisation.values())
    assert set(report["models"]["tiny"]["bfloat16"]) == {"float32_p50_s", "bfloat16_p50_s"}
    assert report["models"]["tiny"]["map_aware"]["on_p50_s"] > 0
    shortcuts = report["models"]["tiny"]["shortcuts"]
    assert set(shortcuts) == {"autoregressive plan (default)", "parallel plan", "8 problems batched"}
    assert all(set(row) == {"none", "mish", "mish + encoders", "+ layout", "+ compiled"} for row in shortcuts.values())
    assert all(row["eager_p50_s"] > 0 and 0 < row["eager_utilisation"] < 1 for row in utilisation.values())
    assert report["models"]["tiny"]["compiled_build"] is None  # no build here: both columns eager


def test_plan_latency_runs_only_the_sections_asked_for(tmp_path, capsys):
    build_model_dir(tmp_path / "models")
    out = tmp_path / "latency.json"
    args = ["--models", str(tmp_path / "models"), "--repeats", "1", "--sections", "map-aware", "--json", str(out)]
    assert plan_latency.main(args) == 0
    assert capsys.readouterr().out.startswith("machine: fp32 matmul peak")  # first, whatever the sections
    assert json.loads(out.read_text())["matmul_peak_flops"] > 0
    tiny = json.loads(out.read_text())["models"]["tiny"]
    assert "map_aware" in tiny
    assert not tiny["chunks"] and "shortcuts" not in tiny and "utilisation" not in tiny


def test_plan_latency_sweeps_sampling_on_a_model_whose_default_route_is_direct(tmp_path):
    """The candidates × steps grid asks for plain composition: a direct default samples nothing and refuses both."""
    out = tmp_path / "latency.json"
    args = ["--models", str(direct_default_model(tmp_path)), "--repeats", "1", "--sections", "sweeps", "--chunks", "1"]
    assert (
        plan_latency.main([*args, "--candidates", "1", "2", "--steps", "2", "--no-reference", "--json", str(out)]) == 0
    )
    assert set(json.loads(out.read_text())["models"]["tiny"]["grid"]) == {"1x2", "2x2"}


@pytest.mark.parametrize("bench", ["service_overhead", "throughput"])
def test_service_benchmarks_run(tmp_path, bench):
    build_model_dir(tmp_path / "models")
    out = tmp_path / f"{bench}.json"
    if bench == "service_overhead":
        args = ["--models", str(tmp_path / "models"), "--repeats", "2", "--json", str(out)]
        assert service_overhead.main(args) == 0
        assert json.loads(out.read_text())["rows"][0]["ratio"] > 0
    else:
        args = [
            "--models",
            str(tmp_path / "models"),
            "--model",
            "tiny",
            "--seconds",
            "1",
            "--clients",
            "1",
            "2",
            "--json",
            str(out),
        ]
        assert throughput.main([*args, "--ceiling-callers", "2"]) == 0
        report = json.loads(out.read_text())
        assert report["batching on"][0]["requests"] > 0 and report["batching off"][1]["errors"] == 0
        assert report["in_process"]["2"]["problems"] == 2 and report["in_process"]["2"]["plans_per_s"] > 0
        assert report["ceiling_ratio"] > 0 and report["single_ratio"] > 0
        # the transport's floor at 1 and 2 callers, with replies of a plan's size, and the bound it sets
        assert set(report["floor"]) == {"1", "2"} and all(r["requests"] > 0 for r in report["floor"].values())
        assert report["floor_reply_bytes"] > 100
        one, echo = report["in_process"]["1"]["pass_p50_s"], report["floor"]["1"]["p50_s"]
        assert report["best_single_ratio_over_floor"] == pytest.approx(one / (one + echo))


def test_controller_loop_runs_real_episodes(tmp_path):
    from bench import controller_loop

    build_model_dir(tmp_path / "models")
    out = tmp_path / "loop.json"
    args = [
        "--models",
        str(tmp_path / "models"),
        "--cycles",
        "2",
        "--steps",
        "20",
        "--plans",
        "composed",
        "--compare-server-env",
        "GOMP_SPINCOUNT=300000",
        "--json",
        str(out),
    ]
    assert controller_loop.main(args) == 0
    report = json.loads(out.read_text())
    (row,) = report["rows"]
    assert row["model"] == "tiny" and row["plan"] == "composed" and report["matmul_peak_flops"] > 0
    assert len(row["samples"]["served"]["plan_s"]) == len(row["samples"]["in_process"]["plan_s"]) == 2
    assert row["served_compute_p50_s"] > 0 and row["ratio"] > 0
    # the warm-up took each episode's first plan (20 steps cannot reach task 1's goal): the counted ones replan
    assert row["samples"]["served"]["first"] == row["samples"]["in_process"]["first"] == [False, False]
    assert row["replans_n"] == 2 and row["first_plans_n"] == 0 and row["replans_ratio"] > 0
    assert report["compare_server_env"] == {"GOMP_SPINCOUNT": "300000"}
    assert len(row["samples"]["compared"]["plan_s"]) == 2 and row["compared"]["ratio"] > 0
    assert row["compared"]["replans_n"] == 2
    # the floor: a bare echo of the served plan's encoded size, in the same turns, and what is beyond it
    assert report["floor"] and len(row["samples"]["floor"]["plan_s"]) == 2 and row["floor_p50_s"] > 0
    assert row["floor_in_step"]  # the floor's controller played the served side's episodes
    assert row["floor_reply_bytes"] > 100  # a trajectory, actions and chunks of floats, not an empty message
    extra = row["served_plan_p50_s"] - row["in_process_plan_p50_s"] - row["floor_p50_s"]
    assert row["served_beyond_floor_p50_s"] == pytest.approx(extra)
    assert row["replans_beyond_floor_p50_s"] == pytest.approx(row["replans_served_extra_p50_s"] - row["floor_p50_s"])
    with pytest.raises(SystemExit, match="NAME=VALUE, got 'GOMP_SPINCOUNT'"):
        controller_loop.parse_env(["GOMP_SPINCOUNT"])


def test_the_echo_server_replies_with_the_size_asked_and_refuses_anything_else():
    import grpc

    from bench.echo_server import METHOD, EchoServer

    with EchoServer() as echo:
        assert echo.call(0) == 0 and echo.call(3000) == 3000
        raw = echo.channel.unary_unary(METHOD)
        for bad, said in ((b"three", "decimal byte count, got b'three'"), (b"-1", "in 0..67108864, got -1")):
            with pytest.raises(grpc.RpcError) as caught:
                raw(bad, timeout=10)
            assert caught.value.code() == grpc.StatusCode.INVALID_ARGUMENT and said in caught.value.details()
        assert echo.call(5) == 5  # still serving after the refusals
        process = echo.process
    assert process.poll() is not None  # stopped on leaving the block
    echo.stop()  # a second stop (as after a failed start) is harmless
    with pytest.raises(RuntimeError, match="not started"):
        EchoServer().call(3)


def test_soak_runs_mixed_traffic_and_reloads_halfway(tmp_path, capsys):
    from bench import soak

    build_model_dir(tmp_path / "models", name="tiny")
    build_model_dir(tmp_path / "models", name="tiny-dd", architecture="monolithic")
    out = tmp_path / "soak.json"
    args = ["--models", str(tmp_path / "models"), "--minutes", "0.25", "--clients", "2", "--json", str(out)]
    assert soak.main(args) == 0, capsys.readouterr().out
    report = json.loads(out.read_text())
    assert report["reload"]["loaded"] == ["tiny/v1-soak"] and not report["reload"]["failed"]
    assert report["plans_served"] > 0 and not report["unexpected"]
    # 15 s of slow plans is a few dozen calls, so a kind drawn 10 % of the time may not come up at all.
    kinds = {key.split("/")[0] for key in report["calls"]}
    assert {"plan"} <= kinds <= {"plan", "bad_plan", "query", "health"} and len(kinds) >= 2
    assert report["rss_mib"]["end"] > 0 and report["threads"]["end"] > 0
    assert (tmp_path / "models" / "tiny").is_dir() and not (tmp_path / "models" / "tiny" / "v1-soak").exists()


def test_forward_backends_runs_and_checks_outputs(tmp_path):
    build_model_dir(tmp_path / "models")
    out = tmp_path / "backends.json"
    args = ["--models", str(tmp_path / "models"), "--rows", "3", "6", "--backends", "script", "ort", "--repeats", "2"]
    assert forward_backends.main([*args, "--json", str(out)]) == 0
    tiny = json.loads(out.read_text())["models"]["tiny"]
    assert set(tiny["startup_s"]) == {"eager", "script", "ort"}
    assert tiny["max_abs_diff"] < 1e-4  # the traced and the exported networks compute the same function


def test_denoiser_parts_runs(tmp_path):
    build_model_dir(tmp_path / "models")
    out = tmp_path / "parts.json"
    assert (
        denoiser_parts.main(["--models", str(tmp_path / "models"), "--rows", "4", "--repeats", "2", "--json", str(out)])
        == 0
    )
    report = json.loads(out.read_text())
    # A share of two medians of two timings: the encoders are part of the forward, but on a toy model the two are
    # close enough that noise may put the ratio above 1, so only its sign is checked (timings are not behaviour).
    assert report["models"]["tiny"]["4"]["encoders_share"] > 0
    assert set(report["mish_us"]["4096"]) == {"mish", "ours", "silu"}


def test_scaling_runs_replicas_behind_the_real_proxy(tmp_path, capsys):
    if shutil.which("haproxy") is None:
        pytest.skip("haproxy is not installed (`apt-get install haproxy`; .ci/run installs it)")
    build_model_dir(tmp_path / "models")
    out = tmp_path / "scaling.json"
    args = ["--models", str(tmp_path / "models"), "--model", "tiny", "--replicas", "1", "2", "--callers", "2"]
    assert scaling.main([*args, "--seconds", "1", "--plans", "gsc", "--json", str(out)]) == 0
    rows = json.loads(out.read_text())["rows"]
    assert [(r["replicas"], r["plan"]) for r in rows] == [(1, "gsc"), (2, "gsc")]
    assert all(r["requests"] > 0 and r["errors"] == 0 for r in rows)
    assert min(rows[1]["per_replica"]) > 0  # both replicas served through the proxy
    assert "headline: 2 replicas over 1" in capsys.readouterr().out


def test_fairness_runs_both_scenes(tmp_path):
    from bench import fairness

    build_model_dir(tmp_path / "models")
    out = tmp_path / "fairness.json"
    args = ["--models", str(tmp_path / "models"), "--model", "tiny", "--seconds", "3", "--max-request-seconds", "5"]
    args += ["--max-request-cost", "1000000"]  # the greedy request: 8 chunks × 64 candidates × 512 steps
    assert fairness.main([*args, "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    assert report["flood"]["flooder"]["shed"] > 0 and not report["flood"]["polite_errors"]
    assert report["greedy"]["greedy"].startswith("DEADLINE_EXCEEDED") and not report["greedy"]["polite_errors"]


def test_batched_episodes_runs_one_and_k_plans_in_one_pass(tmp_path, capsys):
    model = build_model_dir(tmp_path / "models")
    out = tmp_path / "batched.json"
    args = ["--model", str(model), "--mode", "autoregressive", "-k", "3", "--repeats", "2", "--json", str(out)]
    assert batched_episodes.main(args) == 0
    report = json.loads(out.read_text())
    assert set(report["seconds"]) == {"1", "3"} and all(len(s) == 2 for s in report["seconds"].values())
    assert report["rates"]["3"] > 0 and report["rates"]["1"] > 0 and "autoregressive" in report["settings"]
    assert "headline: 3 plans in one pass give" in capsys.readouterr().out
    args = ["--model", str(model), "--mode", "parallel", "-k", "4", "--chunk-counts", "3", "1", "--json", str(out)]
    assert batched_episodes.main(args) == 0
    report = json.loads(out.read_text())
    assert report["chunk_counts"] == [3, 1, 3, 1] and set(report["rates"]) == {"per_count", "one_pass"}
    assert "4 plans of 2 chunk counts in one pass give" in capsys.readouterr().out


def test_train_processes_runs_one_process_and_torchrun(tmp_path):
    config = tmp_path / "tiny.toml"
    config.write_text(TINY_TRAINING_CONFIG)
    out = tmp_path / "processes.json"
    argv = ["--config", str(config), "--steps", "2", "--repeats", "1", "--episodes", "20", "--json", str(out)]
    assert train_processes.main(argv) == 0
    rows = json.loads(out.read_text())["rows"]
    assert [r["processes"] for r in rows] == [1, 2]
    assert all(r["planner_samples_per_s"] > 0 and r["invdyn_samples_per_s"] > 0 for r in rows)
    with pytest.raises(SystemExit):
        train_processes.main(["--config", str(config), "--processes", "2"])
