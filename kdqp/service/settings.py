"""Service settings: one :class:`Settings` object read from ``KDQP_*`` environment variables.

Every limit of the service is a field here with its default; ``GET /v1/info`` reports
the values in force. Example: ``KDQP_WORKERS=4 KDQP_MAX_SAMPLES=20000 kdqp serve``.
"""

from __future__ import annotations

from typing import Any

from pydantic import Field, SecretStr
from pydantic_settings import BaseSettings, SettingsConfigDict

from kdqp.compile import RequestLimits

#: Names of the settings that limit a request (reported by ``GET /v1/info``).
LIMIT_FIELDS = (
    "max_body_bytes", "max_robots", "max_joints", "max_waypoints", "max_samples",
    "max_obstacles", "max_mesh_vertices", "plan_timeout_s", "workers", "queue_size",
    "max_jobs", "job_ttl_s", "max_batch", "max_batches", "worker_memory_mb",
    "job_store_mb", "max_shapes", "max_pairs", "max_result_mb", "compile_workers",
    "compile_timeout_s",
    # connection limits (kdqp.service.connection)
    "max_header_bytes", "max_headers", "header_timeout_s", "body_timeout_s", "keepalive_s",
    "max_connections", "max_concurrency",
    # online control sessions (kdqp.service.routes.control)
    "control_max_sessions", "control_max_rate_hz", "control_max_message_bytes",
    "control_idle_timeout_s",
)

#: Bytes of result JSON per trajectory value (``q`` and ``qd``), for ``max_result_mb``: a
#: float written with 17 significant digits, its sign, point, exponent and comma.
RESULT_BYTES_PER_VALUE = 24


class Settings(BaseSettings):
    """Configuration of the planning service (environment variables ``KDQP_<FIELD>``)."""

    model_config = SettingsConfigDict(env_prefix="KDQP_", extra="ignore")

    host: str = Field(default="127.0.0.1", description="Bind address (loopback).")
    port: int = Field(default=8000, ge=0, le=65535, description="TCP port.")
    workers: int = Field(default=2, ge=1, le=64,
                         description="Planning worker processes; one plan each at a time.")
    compile_workers: int = Field(default=1, ge=1, le=16,
                                 description="Worker processes admitting requests (decoding, "
                                 "counting, compiling), one request each at a time.")
    compile_timeout_s: float = Field(default=10.0, gt=0.0, le=3600.0,
                                     description="Deadline of admitting one request in its "
                                     "worker [s]; the worker is then replaced (504).")
    queue_size: int = Field(default=8, ge=0,
                            description="Plans allowed to wait for a free worker; beyond, "
                            "503 with Retry-After.")
    plan_timeout_s: float = Field(default=120.0, gt=0.0,
                                  description="Deadline of one plan in its worker [s]; the "
                                  "worker is then killed and replaced (504).")
    retry_after_s: int = Field(default=1, ge=0, description="Retry-After of 503 answers [s].")
    max_body_bytes: int = Field(default=4 * 1024 * 1024, ge=1024,
                                description="Largest request body [bytes] (413 beyond, "
                                "before the body is read whole).")
    max_robots: int = Field(default=8, ge=1, description="Robots per request.")
    max_joints: int = Field(default=32, ge=1, description="Joints per robot.")
    max_waypoints: int = Field(default=10_000, ge=2,
                               description="Trajectory waypoints per request (summed over "
                               "all trajectories).")
    max_samples: int = Field(default=20_000, ge=1,
                             description="Planning samples per request (duration / dt + 1).")
    max_obstacles: int = Field(default=256, ge=0, description="Obstacles per request.")
    max_mesh_vertices: int = Field(default=20_000, ge=4,
                                   description="Mesh vertices per request (summed over all "
                                   "meshes).")
    max_shapes: int = Field(default=512, ge=0,
                            description="Collision shapes per request: robot links (inline "
                            "URDF ones included), object links and obstacles.")
    max_pairs: int = Field(default=20_000, ge=0,
                           description="Checked collision pairs per request (≈ 550 B of "
                           "worker memory each).")
    max_result_mb: float = Field(default=64.0, gt=0.0,
                                 description="Largest result per request [MB], estimated "
                                 "before planning as samples × joints × 2 values × "
                                 f"{RESULT_BYTES_PER_VALUE} B.")
    max_jobs: int = Field(default=64, ge=1,
                          description="Jobs kept by the jobs API (oldest finished dropped "
                          "first; 503 when all are unfinished).")
    job_ttl_s: float = Field(default=600.0, gt=0.0,
                             description="How long a finished job is kept [s].")
    api_token: SecretStr | None = Field(default=None,
                                        description="Bearer token required on every route "
                                        "but /v1/health when set.")
    cors_origins: list[str] = Field(default_factory=list,
                                    description="Origins allowed by CORS (JSON list); empty: "
                                    "CORS off.")
    test_hooks: bool = Field(default=False,
                             description="Honour the X-Kdqp-Test-Hook header (simulated "
                             "hang/crash); for the test suite only.")
    log_level: str = Field(default="info", description="uvicorn log level.")
    # connection limits (kdqp.service.connection): slow clients, header floods, fd exhaustion
    max_header_bytes: int = Field(default=16 * 1024, ge=1024,
                                  description="Largest request line + headers [bytes] (431 "
                                  "beyond, connection closed).")
    max_headers: int = Field(default=100, ge=8, description="Most request headers (431 beyond).")
    header_timeout_s: float = Field(default=10.0, gt=0.0, le=3600.0,
                                    description="Time to receive a request's headers, from "
                                    "the connection (or its first byte after a keep-alive "
                                    "pause) [s]; 408 and close beyond.")
    body_timeout_s: float = Field(default=30.0, gt=0.0, le=3600.0,
                                  description="Reading time allowed for a request's whole "
                                  "body, after its headers (not counted while the service "
                                  "is not reading) [s]; 408 and close beyond.")
    keepalive_s: int = Field(default=5, ge=1,
                             description="Idle keep-alive connections are closed after [s].")
    max_connections: int = Field(default=1000, ge=8,
                                 description="Open connections; beyond, a new connection is "
                                 "answered 503 and closed (capped below the fd limit).")
    max_concurrency: int = Field(default=32, ge=1,
                                 description="Requests answered at once (/v1/health not "
                                 "counted); beyond, 503 with Retry-After.")
    # memory (kdqp.service.worker, kdqp.service.jobs)
    worker_memory_mb: int = Field(default=2048, ge=0,
                                  description="Address-space cap of each planning worker "
                                  "[MB] (RLIMIT_AS; 0: none); a plan beyond it is answered "
                                  "413 and its worker replaced.")
    job_store_mb: int = Field(default=1024, ge=1,
                              description="Disk budget of the jobs' results [MB] (temporary "
                              "files; the oldest results and their jobs are evicted first; "
                              "a larger result fails its job with 413).")
    # batches (kdqp.service.routes.batches): POST /v1/batches runs kdqp.batch in the service
    max_batch: int = Field(default=256, ge=1, description="Requests per batch (413 beyond); "
                           "the whole body is held to max_body_bytes.")
    max_batches: int = Field(default=4, ge=1, description="Unfinished batches at once (503 "
                             "beyond); finished ones are kept job_ttl_s.")
    batch_workers: int | None = Field(default=None, ge=1, description="Local worker "
                                      "processes of a batch (default: workers).")
    ray_address: str | None = Field(default=None, description="Run batches on this Ray "
                                    "cluster ('auto', 'ray://host:10001'; 'local' starts "
                                    "one in the service); unset: local worker processes.")
    # online control (kdqp.service.routes.control): the WebSocket /v1/control
    control_max_sessions: int = Field(default=8, ge=1, description="Control sessions open "
                                      "at once; beyond, a new one is closed with 4503.")
    control_max_rate_hz: float = Field(default=2000.0, gt=0.0, description="Ticks per "
                                       "second of one control session (bursts of one "
                                       "second's worth); beyond, closed with 4429.")
    control_max_message_bytes: int = Field(default=64 * 1024, ge=1024, description="Largest "
                                           "tick message of a control session [bytes] (the "
                                           "description: max_body_bytes); beyond, closed "
                                           "with 4413.")
    control_idle_timeout_s: float = Field(default=10.0, gt=0.0, le=3600.0, description="Longest "
                                          "wait for the next message of a control session "
                                          "[s]; beyond, closed with 4408.")

    def request_limits(self) -> RequestLimits:
        """The counted limits of one request, for :func:`kdqp.compile.compile_request`."""
        return RequestLimits(max_robots=self.max_robots, max_joints=self.max_joints,
                             max_waypoints=self.max_waypoints, max_samples=self.max_samples,
                             max_obstacles=self.max_obstacles,
                             max_mesh_vertices=self.max_mesh_vertices,
                             max_shapes=self.max_shapes, max_pairs=self.max_pairs,
                             max_result_values=self.max_result_values())

    def max_result_values(self) -> int:
        """``max_result_mb`` as a count of trajectory values (``RequestLimits``)."""
        return int(self.max_result_mb * 2**20 / RESULT_BYTES_PER_VALUE)

    def limits(self) -> dict[str, Any]:
        """The limits in force, as reported by ``GET /v1/info``."""
        return {name: getattr(self, name) for name in LIMIT_FIELDS}
