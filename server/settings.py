"""Server settings: defaults, overridden by ``COMPDIFFUSER_*`` environment variables, overridden by flags.

Every field is a flag of ``python -m server`` (``--metrics-port 9100``) and an environment variable
(``COMPDIFFUSER_METRICS_PORT=9100``); ``python -m server --help`` lists them with their defaults.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Literal

from pydantic import Field, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

MIB = 1024 * 1024
HEADROOM_RPCS = 16  # handler threads beyond the admission queue: health checks, ListModels, refusals


class ServerSettings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="COMPDIFFUSER_", extra="forbid")

    models: Path = Field(Path("models"), description="model repository: <models>/<name>/<version>/")
    pins: dict[str, str] = Field(
        default_factory=dict, description="serve this version instead of the latest, as name=version"
    )
    host: str = Field("127.0.0.1", description="bind address of the gRPC port (0.0.0.0 in a container)")
    port: int = Field(50051, ge=0, le=65535, description="gRPC port (0 picks a free one)")
    metrics: bool = Field(True, description="serve /metrics (Prometheus), /ready and /healthz on metrics_port")
    metrics_port: int = Field(9100, ge=0, le=65535, description="Prometheus /metrics port (0 picks a free one)")
    metrics_host: str = Field("127.0.0.1", description="bind address of the metrics port")
    handler_threads: int | None = Field(
        None,
        ge=1,
        description="gRPC handler threads = maximum concurrent RPCs (default: queue_size + 16, so "
        "health checks and model queries still get through when the queue is full)",
    )
    compute_threads: int | None = Field(None, ge=1, description="torch threads (default: the CPUs available)")
    compute_dtype: Literal["float32", "bfloat16"] = Field(
        "float32",
        description="denoiser precision: bfloat16 autocast needs AMX or AVX512-BF16 to be fast, and even with "
        "AMX it measured slower than float32 on the shipped models (docs/BENCHMARKS.md)",
    )
    device: str = Field(
        "cpu",
        description="where the denoisers run: cpu, cuda, cuda:N, or auto (a GPU when PyTorch sees one); the "
        "route, ranking and inverse dynamics stay on the CPU",
    )
    compiled: Literal["auto", "require", "off"] = Field(
        "auto",
        description="the denoisers' ahead-of-time compiled trunks (python -m compdiffuser.compiled build): auto "
        "uses a model directory's build for this machine where there is one, require refuses a model without one, "
        "off never loads native code from the model directories",
    )
    queue_size: int = Field(
        32, ge=1, description="admitted Plan requests waiting or computing; more get RESOURCE_EXHAUSTED"
    )
    batch_window_ms: float = Field(
        5.0,
        ge=0,
        description="how long a batch waits at most for compatible requests (it stops waiting once as many are "
        "in as were answered with the same settings since their last batch)",
    )
    max_batch_requests: int = Field(16, ge=1, description="requests merged into one denoising pass at most")
    max_batch_candidates: int = Field(256, ge=1, description="candidates (summed over requests) in one pass at most")
    max_num_chunks: int | None = Field(None, ge=1, description="cap below the models' own max_num_chunks")
    max_num_candidates: int | None = Field(None, ge=1, description="cap below the models' own max_candidates")
    max_denoise_steps: int | None = Field(None, ge=1, description="cap below the diffusion step count")
    grace_seconds: float = Field(10.0, ge=0, description="on SIGTERM/SIGINT, time given to in-flight requests")
    warmup: bool = Field(True, description="plan once with every model before reporting SERVING")
    reflection: bool = Field(True, description="serve gRPC server reflection")
    max_message_bytes: int = Field(16 * MIB, ge=MIB, description="gRPC send/receive message limit")
    tls_cert: Path | None = Field(None, description="PEM server certificate; with tls_key enables TLS")
    tls_key: Path | None = Field(None, description="PEM private key of tls_cert")
    auth_token: str | None = Field(None, description="require 'authorization: Bearer <token>' metadata")
    auth_reflection: bool = Field(True, description="with auth_token, also require it for reflection")
    tls_client_ca: Path | None = Field(
        None,
        description="PEM CA bundle: with TLS on, require a client certificate signed by it (mutual TLS); clients "
        "without one are refused at the handshake",
    )
    reload_rpc: bool = Field(
        False,
        description="serve the ReloadModels RPC (off: it answers UNIMPLEMENTED; SIGHUP still reloads); with "
        "auth_token it needs admin_token",
    )
    admin_token: str | None = Field(
        None,
        description="the token ReloadModels requires ('authorization: Bearer <admin_token>'); the Plan token "
        "(auth_token) is refused for it with PERMISSION_DENIED; it is accepted for every other RPC too",
    )
    max_request_cost: int = Field(
        60_000,
        ge=1,
        description="the most denoiser rows one request may cost (rows per network call × calls, summed over its "
        "segments); above it the request is refused at once with INVALID_ARGUMENT naming the settings to lower",
    )
    max_request_seconds: float = Field(
        120.0,
        gt=0,
        description="the most seconds one request (or the batch it is in) may compute, whatever deadline its "
        "caller set; then it ends with DEADLINE_EXCEEDED, so the compute thread is never held longer by one request",
    )
    caller_metadata: str | None = Field(
        None,
        description="behind a proxy: take the caller's identity (for per-caller shares) from this request "
        "metadata key, which the proxy must set and overwrite (docker/haproxy.cfg sets x-compdiffuser-caller); "
        "unset, a caller is its client certificate or its connection",
    )
    max_requests_per_caller: int | None = Field(
        None,
        ge=1,
        description="admitted Plan requests (queued + computing) one caller may hold; more get "
        "RESOURCE_EXHAUSTED (default: a quarter of queue_size, at least 1). A caller is its client certificate's "
        "subject with mutual TLS, else its connection (peer address)",
    )
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = Field("INFO", description="log threshold")
    log_format: Literal["json", "text"] = Field("json", description="one JSON object per line, or plain text")
    ports_file: Path | None = Field(
        None,
        description="once serving, write the bound ports here as JSON (for launchers that ask for port 0)",
    )

    @field_validator("device")
    @classmethod
    def _device(cls, value: str) -> str:
        from compdiffuser.runtime import resolve_device

        resolve_device(value)  # refuses a malformed name or a GPU PyTorch does not see, naming the field
        return value.strip().lower()

    @model_validator(mode="after")
    def _consistent(self) -> ServerSettings:
        if (self.tls_cert is None) != (self.tls_key is None):
            raise ValueError("tls_cert and tls_key: expected both or neither")
        if self.tls_client_ca is not None and self.tls_cert is None:
            raise ValueError("tls_client_ca: needs TLS on (tls_cert and tls_key)")
        if self.reload_rpc and self.auth_token and not self.admin_token:
            raise ValueError(
                "admin_token: expected a token when reload_rpc is on and auth_token is set (the Plan token may not "
                "reload models)"
            )
        if self.admin_token is not None and self.admin_token == self.auth_token:
            raise ValueError("admin_token: expected a token other than auth_token")
        if self.max_requests_per_caller is None:
            self.max_requests_per_caller = max(1, self.queue_size // 4)
        if self.handler_threads is None:
            self.handler_threads = self.queue_size + HEADROOM_RPCS
        elif self.handler_threads < self.queue_size + 2:
            raise ValueError(
                f"handler_threads: expected at least queue_size + 2 = {self.queue_size + 2} (room for health checks "
                f"beside a full queue), got {self.handler_threads}"
            )
        return self


def parse_settings(argv: list[str] | None = None) -> ServerSettings:
    """Flags generated from the settings model; only the flags given override env and defaults."""
    parser = argparse.ArgumentParser(
        prog="python -m server",
        description="CompDiffuser gRPC planning server",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    for name, field in ServerSettings.model_fields.items():
        flag = "--" + name.replace("_", "-")
        help_text = f"{field.description or ''} [env COMPDIFFUSER_{name.upper()}]"
        if name == "pins":
            parser.add_argument(flag, nargs="*", metavar="NAME=VERSION", default=None, help=help_text)
        elif field.annotation is bool:
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, default=None, help=help_text)
        else:
            parser.add_argument(flag, default=None, help=help_text)
    args = vars(parser.parse_args(argv))
    overrides = {k: v for k, v in args.items() if v is not None}
    if "pins" in overrides:
        pins = {}
        for item in overrides["pins"]:
            name, sep, version = item.partition("=")
            if not sep or not name or not version:
                parser.error(f"--pins: expected NAME=VERSION, got {item!r}")
            pins[name] = version
        overrides["pins"] = pins
    return ServerSettings(**overrides)
