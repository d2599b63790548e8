"""Server lifecycle: load models, warm up, serve gRPC (+ health, reflection, metrics), reload, shut down."""

from __future__ import annotations

import logging
import threading
from concurrent import futures

import grpc
import torch
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from compdiffuser.runtime import available_cpus
from compdiffuser_api.v1 import planner_pb2, planner_pb2_grpc
from server.auth import BearerTokenInterceptor
from server.batching import Batcher
from server.metrics import MetricsInterceptor, ServiceMetrics
from server.repository import ModelRepository
from server.servicer import PlannerServicer
from server.settings import ServerSettings

log = logging.getLogger("compdiffuser.server")

SERVICE_NAME = planner_pb2.DESCRIPTOR.services_by_name["Planner"].full_name


class PlanningServer:
    """``start()`` returns once every model is loaded and warm and health says SERVING."""

    def __init__(self, settings: ServerSettings):
        self.settings = settings
        self.metrics = ServiceMetrics()
        self.repository = ModelRepository(
            settings.models,
            settings.pins,
            warmup=settings.warmup,
            compute_dtype=settings.compute_dtype,
            device=settings.device,
            compiled=settings.compiled,
        )
        self.health = health.HealthServicer(experimental_non_blocking=True)
        self.port: int | None = None
        self.metrics_port: int | None = None
        self._grpc: grpc.Server | None = None
        self._metrics_server = None
        self._batcher: Batcher | None = None
        self._stopping = threading.Event()
        self._stop_lock = threading.Lock()
        self._stopped = threading.Event()
        self._serving = False
        self._loaded_once = False  # the first load has finished (until then /ready says it is warming up)

    # ---------------------------------------------------------------- health
    def readiness(self) -> tuple[bool, str]:
        """What ``/ready`` answers: the same state as gRPC health, with the reason when not SERVING."""
        if self._stopping.is_set():
            return False, "shutting down"
        if not self._serving:
            return False, "no model is loaded" if self._loaded_once else "loading and warming up the models"
        return True, f"serving {len(self.repository.models())} model(s)"

    def _set_health(self, serving: bool) -> None:
        self._serving = serving
        status = health_pb2.HealthCheckResponse.SERVING if serving else health_pb2.HealthCheckResponse.NOT_SERVING
        self.health.set("", status)
        self.health.set(SERVICE_NAME, status)
        for model in self.repository.models():
            self.health.set(model.name, status)

    def _after_reload(self) -> None:
        self._loaded_once = True
        self.metrics.set_models(self.repository.models())
        if not self._stopping.is_set():  # a reload racing a shutdown must not report SERVING again
            self._set_health(bool(self.repository.models()))

    # ---------------------------------------------------------------- lifecycle
    def start(self) -> PlanningServer:
        """Raises ``StartupError`` (before binding any port) for a models directory or pin no reload can fix."""
        s = self.settings
        self.repository.check()
        torch.set_num_threads(s.compute_threads or available_cpus())
        self._grpc = self._grpc_server()
        self._batcher = Batcher(
            self.metrics,
            s.queue_size,
            s.batch_window_ms / 1000,
            s.max_batch_requests,
            s.max_batch_candidates,
            max_per_caller=s.max_requests_per_caller,
        )
        self.repository.runner = self._batcher.run  # one thread runs PyTorch (server/batching.py)
        self._add_services()
        self.port = self._bind()
        self._set_health(False)
        self._grpc.start()  # health answers NOT_SERVING while models load
        try:
            if s.metrics:
                self._metrics_server, _ = self.metrics.serve(s.metrics_host, s.metrics_port, self.readiness)
                self.metrics_port = self._metrics_server.server_port
            loaded, failed = self.repository.reload()
            self._after_reload()
        except BaseException:
            self.stop(grace=0)
            raise
        self._log_serving(loaded, failed)
        return self

    def _grpc_server(self) -> grpc.Server:
        """The gRPC server, not yet bound: metrics outermost (it counts every call, refused ones too), then the
        bearer tokens when any is set; one handler thread per admitted concurrent RPC."""
        s = self.settings
        options = [
            ("grpc.max_send_message_length", s.max_message_bytes),
            ("grpc.max_receive_message_length", s.max_message_bytes),
        ]
        interceptors: list[grpc.ServerInterceptor] = [MetricsInterceptor(self.metrics)]  # outermost: counts all
        if s.auth_token or s.admin_token:
            interceptors.append(
                BearerTokenInterceptor(s.auth_token, s.admin_token, protect_reflection=s.auth_reflection)
            )
        return grpc.server(
            futures.ThreadPoolExecutor(max_workers=s.handler_threads, thread_name_prefix="rpc"),
            interceptors=interceptors,
            options=options,
            maximum_concurrent_rpcs=s.handler_threads,
        )

    def _add_services(self) -> None:
        """The Planner service (over the repository and the batcher), health and, when enabled, reflection."""
        s = self.settings
        servicer = PlannerServicer(self.repository, self._batcher, s, reload=self.reload)
        planner_pb2_grpc.add_PlannerServicer_to_server(servicer, self._grpc)
        health_pb2_grpc.add_HealthServicer_to_server(self.health, self._grpc)
        if s.reflection:
            names = (SERVICE_NAME, health_pb2.DESCRIPTOR.services_by_name["Health"].full_name, reflection.SERVICE_NAME)
            reflection.enable_server_reflection(names, self._grpc)

    def _bind(self) -> int:
        """The bound port (the one asked for, or the one chosen for port 0): TLS when a certificate is set,
        mutual TLS when a client CA is set too, else plaintext."""
        s = self.settings
        address = f"{s.host}:{s.port}"
        if s.tls_cert is None:
            return self._grpc.add_insecure_port(address)
        credentials = grpc.ssl_server_credentials(
            [(s.tls_key.read_bytes(), s.tls_cert.read_bytes())],
            root_certificates=None if s.tls_client_ca is None else s.tls_client_ca.read_bytes(),
            require_client_auth=s.tls_client_ca is not None,
        )
        return self._grpc.add_secure_port(address, credentials)

    def _log_serving(self, loaded: list[str], failed: list[str]) -> None:
        """The one log line that says the server is up, and how it is configured."""
        s = self.settings
        log.info(
            "serving",
            extra={
                "port": self.port,
                "metrics_port": self.metrics_port,
                "loaded": loaded,
                "failed": failed,
                "tls": s.tls_cert is not None,
                "mutual_tls": s.tls_client_ca is not None,
                "auth": bool(s.auth_token),
                "reload_rpc": s.reload_rpc,
            },
        )

    def reload(self) -> tuple[list[str], list[str]]:
        loaded, failed = self.repository.reload()
        self._after_reload()
        log.info("reload", extra={"loaded": loaded, "failed": failed})
        return loaded, failed

    def stop(self, grace: float | None = None) -> None:
        """NOT_SERVING, refuse new calls, give in-flight ones ``grace`` seconds, then stop computing."""
        with self._stop_lock:
            first = not self._stopping.is_set()
            self._stopping.set()
        if not first:
            self._stopped.wait()
            return
        grace = self.settings.grace_seconds if grace is None else grace
        self.health.enter_graceful_shutdown()  # NOT_SERVING everywhere, and no later set() can undo it
        log.info("shutting down", extra={"grace_s": grace})
        if self._grpc is not None:
            self._grpc.stop(grace).wait()
        if self._batcher is not None:
            self._batcher.stop()
        if self._metrics_server is not None:
            self._metrics_server.shutdown()
        log.info("stopped")
        self._stopped.set()

    def wait(self, timeout: float | None = None) -> bool:
        """Block until ``stop()`` has finished (True) or ``timeout`` seconds have passed (False)."""
        return self._stopped.wait(timeout)
