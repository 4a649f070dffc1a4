"""Service settings (environment ``MONOPAIR_*`` and CLI flags) and the CPU thread plan."""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

from models.runtime import DEFAULT_MODEL


class ServiceSettings(BaseSettings):
    """Everything the service can be told; ``0`` for workers / threads means "derive"."""

    model_config = SettingsConfigDict(env_prefix="MONOPAIR_", extra="forbid", frozen=True)

    host: str = "127.0.0.1"
    port: int = Field(default=8000, ge=0, le=65535)
    model_path: Path = DEFAULT_MODEL
    workers: int = Field(
        default=0, ge=0, description="worker threads running detections (0: derive)"
    )
    intra_op_threads: int = Field(default=0, ge=0, description="ORT intra-op threads (0: derive)")
    allow_spinning: bool = False  # ORT busy-waiting burns CPU other requests could use
    # RuntimeOptions.exact_int8: "auto" multiplies int8 exactly on x86 CPUs without VNNI,
    # whose products saturate otherwise (models.cpu); true / false force it
    exact_int8: Literal["auto"] | bool = "auto"
    queue_limit: int = Field(
        default=8, ge=0, description="requests waiting for a worker, past it 503"
    )
    request_timeout_s: float = Field(default=10.0, gt=0, description="per-request deadline (504)")
    retry_after_s: int = Field(default=1, ge=1)
    max_upload_bytes: int = Field(default=16 << 20, ge=1024)
    max_pixels: int = Field(default=4096 * 4096, ge=64)
    max_batch_images: int = Field(default=32, ge=1)
    max_batch_bytes: int = Field(default=64 << 20, ge=1024)
    stream_queue_frames: int = Field(default=4, ge=1, description="frames a stream may queue")
    max_streams: int = Field(
        default=4, ge=0, description="open WebSocket streams at once; more are closed with 1013"
    )
    max_header_bytes: int = Field(
        default=32 << 10,
        ge=1024,
        description="request line + headers; past it the connection closes",
    )
    header_timeout_s: float = Field(
        default=10.0, gt=0, description="time to send the request line and headers"
    )
    max_inflight_bytes: int = Field(
        default=96 << 20,
        ge=1024,
        description="request bodies being received at once (declared or, if not, the upload "
        "limit each); past it 503 before a byte is read",
    )
    principal_point_margin: float = Field(
        default=0.5, ge=0, description="how far (x image size) cx, cy may lie outside the image"
    )
    warmup_runs: int = Field(default=2, ge=0)
    shutdown_timeout_s: float = Field(default=30.0, gt=0)
    log_level: str = "info"


@dataclass(frozen=True)
class ThreadPlan:
    """Worker threads x ORT intra-op threads, never more than the CPUs we may use."""

    workers: int
    intra_op_threads: int
    cpus: int


def cgroup_cpu_limit(cpu_max: str) -> int | None:
    """CPUs granted by a cgroup v2 ``cpu.max`` line ("max 100000" or "200000 100000")."""
    parts = cpu_max.split()
    if len(parts) != 2 or parts[0] == "max":
        return None
    try:
        quota, period = int(parts[0]), int(parts[1])
    except ValueError:
        return None
    if quota <= 0 or period <= 0:
        return None
    return max(1, math.ceil(quota / period))


def available_cpus() -> int:
    """The CPUs this process may run on: its affinity mask, capped by a cgroup quota."""
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    limits = [cpus or 1]
    v2 = Path("/sys/fs/cgroup/cpu.max")
    v1_quota = Path("/sys/fs/cgroup/cpu/cpu.cfs_quota_us")
    v1_period = Path("/sys/fs/cgroup/cpu/cpu.cfs_period_us")
    try:
        if v2.is_file():
            quota = cgroup_cpu_limit(v2.read_text())
        elif v1_quota.is_file() and v1_period.is_file():
            quota = cgroup_cpu_limit(f"{v1_quota.read_text().strip()} {v1_period.read_text()}")
        else:
            quota = None
    except OSError:
        quota = None
    if quota is not None:
        limits.append(quota)
    return max(1, min(limits))


def plan_threads(workers: int, intra_op_threads: int, cpus: int) -> ThreadPlan:
    """Derive the unset numbers; refuse a plan whose workers x threads exceed ``cpus``."""
    if workers == 0:
        workers = max(1, cpus // (intra_op_threads or 2))
    if intra_op_threads == 0:
        intra_op_threads = max(1, cpus // workers)
    if workers * intra_op_threads > cpus:
        raise ValueError(
            f"{workers} workers x {intra_op_threads} ORT intra-op threads = "
            f"{workers * intra_op_threads} threads exceeds the {cpus} CPUs this process may use"
        )
    return ThreadPlan(workers, intra_op_threads, cpus)
