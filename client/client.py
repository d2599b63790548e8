"""``PlannerClient``: the Python client of the planning service.

    client = PlannerClient("localhost:50051", model="pointmaze-giant-stitch")
    result = client.plan(start=[0, 0], goal=[52, 36], seed=0)   # a compdiffuser.PlanResult

``plan`` returns the same ``PlanResult`` type as the in-process ``Planner``, so the episode runner drives
either. Every failure raises a ``PlannerError`` subclass carrying the status code and the server's message.

Several replicas without a proxy: pass a list of addresses (``["10.0.0.5:50051", "10.0.0.6:50051"]``; host
names in it are resolved once, here) or one gRPC name that resolves to several (``dns:///planner:50051``,
re-resolved by gRPC). The channel then balances per call with gRPC's own ``round_robin`` policy and
gRPC's client-side health checking, so a replica that reports NOT_SERVING (warming up, shutting down) gets
no calls. Retries are gRPC's own (the channel's service config, ``retry_policy``): UNAVAILABLE only, at
most ``retries`` more attempts (gRPC allows four), jittered exponential backoff, all inside the caller's
deadline; a call that failed on one replica is retried on the next. ``wait_for_ready=True`` makes a call
wait, within its deadline, for a replica to come up (a restarting single server) instead of failing fast.
"""

from __future__ import annotations

import ipaddress
import json
import socket
import time
from collections.abc import Sequence
from pathlib import Path

import grpc
import numpy as np
from grpc_health.v1 import health_pb2, health_pb2_grpc

from compdiffuser.errors import PlanArgumentError
from compdiffuser.types import PlanOptions, PlanResult
from compdiffuser_api.convert import from_tensor, local_inverse_dynamics, plan_request, plan_result, to_tensor
from compdiffuser_api.invdyn import LocalInverseDynamics
from compdiffuser_api.status import (
    DeadlineExceeded,
    InvalidArgument,
    NotFound,
    PermissionDenied,
    PlannerError,
    ResourceExhausted,
    Unauthenticated,
    Unavailable,
    Unimplemented,
    error_for,
)
from compdiffuser_api.v1 import planner_pb2 as pb
from compdiffuser_api.v1 import planner_pb2_grpc

MIB = 1024 * 1024
# The failures a call raises (``compdiffuser_api.status``, the vocabulary the server answers in), importable here.
__all__ = [
    "DeadlineExceeded",
    "InvalidArgument",
    "NotFound",
    "PermissionDenied",
    "PlannerClient",
    "PlannerError",
    "ResourceExhausted",
    "Unauthenticated",
    "Unavailable",
    "Unimplemented",
]


def _error(error: grpc.RpcError) -> PlannerError:
    code = error.code() if hasattr(error, "code") else grpc.StatusCode.UNKNOWN
    return error_for(code, error.details() if hasattr(error, "details") else str(error))


SERVICE = pb.DESCRIPTOR.services_by_name["Planner"].full_name
MAX_RETRIES = 4  # gRPC caps a retry policy at 5 attempts


def channel_target(target: str | Sequence[str]) -> str:
    """One gRPC target for one address, a gRPC name (``dns:///…``, ``ipv4:…``, ``unix:…``), or a list of
    ``host:port`` addresses (their names resolved here, once) as an ``ipv4:``/``ipv6:`` address list."""
    if isinstance(target, str):
        return target
    addresses = list(target)
    if not addresses:
        raise ValueError("target: expected an address or a non-empty list of host:port addresses, got []")
    if len(addresses) == 1:
        return addresses[0]
    resolved: list[tuple[int, str]] = []
    for address in addresses:
        host, sep, port = address.rpartition(":")
        if not sep or not port.isdigit():
            raise ValueError(f"target: expected host:port addresses, got {address!r}")
        host = host.strip("[]")
        try:
            ip = ipaddress.ip_address(host)
        except ValueError:
            ip = _resolve(host, int(port), address)
        resolved.append((ip.version, f"[{ip}]:{port}" if ip.version == 6 else f"{ip}:{port}"))
    versions = {version for version, _ in resolved}
    if len(versions) > 1:
        raise ValueError(f"target: mixes IPv4 and IPv6 addresses ({addresses}); gRPC lists take one family")
    return f"ipv{versions.pop()}:" + ",".join(text for _, text in resolved)


def _resolve(host: str, port: int, address: str) -> ipaddress.IPv4Address | ipaddress.IPv6Address:
    """A host name's first IPv4 address, else its first IPv6 one."""
    for family in (socket.AF_INET, socket.AF_INET6):
        try:
            return ipaddress.ip_address(socket.getaddrinfo(host, port, family, socket.SOCK_STREAM)[0][4][0])
        except OSError:
            continue
    raise ValueError(f"target: cannot resolve {address!r}")


def service_config(retries: int, backoff: float, max_backoff: float, health_check: bool) -> str:
    """The channel's gRPC service config: round_robin, client-side health checking, the retry policy."""
    if not 0 <= retries <= MAX_RETRIES:
        raise ValueError(
            f"retries: expected 0..{MAX_RETRIES} (gRPC allows at most 5 attempts a call), got {retries}; "
            "for a server that takes longer to come back, pass wait_for_ready=True"
        )
    if not 0 < backoff <= max_backoff:
        raise ValueError(f"backoff, max_backoff: expected 0 < backoff <= max_backoff, got {backoff}, {max_backoff}")
    config: dict = {"loadBalancingConfig": [{"round_robin": {}}]}
    if health_check:
        config["healthCheckConfig"] = {"serviceName": ""}
    if retries:
        config["methodConfig"] = [
            {
                "name": [{"service": SERVICE}],
                "retryPolicy": {
                    "maxAttempts": retries + 1,
                    "initialBackoff": f"{backoff:.3f}s",
                    "maxBackoff": f"{max_backoff:.3f}s",
                    "backoffMultiplier": 2,
                    "retryableStatusCodes": ["UNAVAILABLE"],
                },
            }
        ]
    return json.dumps(config)


def _pem(value: Path | bytes | None) -> bytes | None:
    return value.read_bytes() if isinstance(value, Path) else value


class PlannerClient:
    def __init__(
        self,
        target: str | Sequence[str],
        model: str = "",
        version: str = "",
        timeout: float = 60.0,
        retries: int = MAX_RETRIES,
        backoff: float = 0.2,
        max_backoff: float = 5.0,
        token: str | None = None,
        root_certificates: Path | bytes | None = None,
        certificate_chain: Path | bytes | None = None,
        private_key: Path | bytes | None = None,
        max_message_bytes: int = 16 * MIB,
        wait_for_ready: bool = False,
        health_check: bool | None = None,
        reconnect_backoff: float | None = None,
    ):
        """``target``: an address, a gRPC name, or a list of addresses (module docstring). ``timeout``: the
        default deadline of a call, retries included. ``health_check``: gRPC client-side health checking of
        every replica (the server's ``grpc.health.v1`` service); by default on for a list of addresses and
        a ``dns:`` name, off for one address, so that a lone server's own refusal ("no model is loaded")
        reaches the caller instead of a channel that never connects. ``reconnect_backoff``: the most seconds the
        channel waits before it tries a lost replica again (gRPC's default: 120)."""
        self.target, self.model, self.version = channel_target(target), model, version
        if health_check is None:
            several = self.target.startswith(("ipv4:", "ipv6:")) and "," in self.target
            health_check = several or self.target.startswith("dns:")
        self.timeout, self.wait_for_ready = timeout, wait_for_ready
        self._metadata = (("authorization", f"Bearer {token}"),) if token else ()
        options = [
            ("grpc.max_send_message_length", max_message_bytes),
            ("grpc.max_receive_message_length", max_message_bytes),
            ("grpc.service_config", service_config(retries, backoff, max_backoff, health_check)),
            ("grpc.enable_retries", 1),
            # Its own connections: gRPC otherwise shares one connection among a process's channels to the same
            # target, and the server tells callers apart by connection (per-caller shares).
            ("grpc.use_local_subchannel_pool", 1),
        ]
        if reconnect_backoff is not None:
            milliseconds = max(int(reconnect_backoff * 1000), 100)
            options += [
                ("grpc.initial_reconnect_backoff_ms", min(milliseconds, 1000)),
                ("grpc.min_reconnect_backoff_ms", min(milliseconds, 1000)),
                ("grpc.max_reconnect_backoff_ms", milliseconds),
            ]
        if (certificate_chain is None) != (private_key is None):
            raise ValueError("certificate_chain and private_key: expected both (mutual TLS) or neither")
        if root_certificates is not None:
            credentials = grpc.ssl_channel_credentials(
                _pem(root_certificates), private_key=_pem(private_key), certificate_chain=_pem(certificate_chain)
            )
            self._channel = grpc.secure_channel(self.target, credentials, options=options)
        else:
            self._channel = grpc.insecure_channel(self.target, options=options)
        self._stub = planner_pb2_grpc.PlannerStub(self._channel)
        self._health = health_pb2_grpc.HealthStub(self._channel)

    def close(self) -> None:
        self._channel.close()

    def __enter__(self) -> PlannerClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _call(self, method, request, timeout: float | None = None):
        """One call; gRPC retries UNAVAILABLE by the channel's policy, all inside ``timeout``."""
        timeout = self.timeout if timeout is None else timeout
        try:
            return method(request, timeout=timeout, metadata=self._metadata, wait_for_ready=self.wait_for_ready)
        except grpc.RpcError as error:
            raise _error(error) from None

    def plan(
        self,
        start: Sequence[float] | np.ndarray,
        goal: Sequence[float] | np.ndarray,
        options: PlanOptions | None = None,
        *,
        seed: int | None = None,
        return_chunks: bool = True,
        model: str | None = None,
        version: str | None = None,
        timeout: float | None = None,
        **overrides,
    ) -> PlanResult:
        """Same arguments and result as ``Planner.plan``: ``options`` (``PlanOptions``) with keyword
        overrides of its fields, ``None`` meaning the model's default."""
        try:
            options = PlanOptions.of(options, **overrides)
        except PlanArgumentError as error:  # an unknown mode or route name, refused before the call
            raise InvalidArgument(str(error)) from None
        request = plan_request(
            start,
            goal,
            options,
            seed=seed,
            model=self.model if model is None else model,
            version=self.version if version is None else version,
            return_chunks=return_chunks,
        )
        began = time.perf_counter()
        response = self._call(self._stub.Plan, request, timeout)
        return plan_result(response, total_s=time.perf_counter() - began)

    def act(
        self, states, targets, *, model: str | None = None, version: str | None = None, timeout: float | None = None
    ) -> np.ndarray:
        """Same as ``Planner.act``: closed-loop actions (rows, action_dim) from observed states toward targets."""
        states, targets = (np.atleast_2d(np.asarray(x, dtype=np.float32)) for x in (states, targets))
        request = pb.ActRequest(
            model=self.model if model is None else model,
            version=self.version if version is None else version,
            states=to_tensor(states),
            targets=to_tensor(targets),
        )
        return from_tensor(self._call(self._stub.Act, request, timeout).actions)

    def inverse_dynamics(self, model: str | None = None, version: str | None = None) -> LocalInverseDynamics:
        """The served model's inverse dynamics in NumPy alone (``compdiffuser_api.invdyn``), fetched once: its
        ``act(states, targets)`` gives ``act``'s actions (to float32 rounding) on the caller's thread, with no
        call per control step. Its ``version`` is the one fetched; after a reload, fetch again."""
        request = pb.GetModelRequest(
            model=self.model if model is None else model, version=self.version if version is None else version
        )
        return local_inverse_dynamics(self._call(self._stub.GetInverseDynamics, request))

    def list_models(self) -> list[pb.ModelInfo]:
        return list(self._call(self._stub.ListModels, pb.ListModelsRequest()).models)

    def get_model(self, model: str | None = None, version: str | None = None) -> pb.ModelInfo:
        request = pb.GetModelRequest(
            model=self.model if model is None else model, version=self.version if version is None else version
        )
        return self._call(self._stub.GetModel, request)

    def reload_models(self) -> pb.ReloadModelsResponse:
        return self._call(self._stub.ReloadModels, pb.ReloadModelsRequest())

    def health(self, service: str = "", timeout: float = 5.0) -> str:
        """``SERVING``, ``NOT_SERVING``, ``SERVICE_UNKNOWN`` or ``UNKNOWN``; no retries."""
        try:
            response = self._health.Check(
                health_pb2.HealthCheckRequest(service=service), timeout=timeout, metadata=self._metadata
            )
        except grpc.RpcError as error:
            raise _error(error) from None
        return health_pb2.HealthCheckResponse.ServingStatus.Name(response.status)
