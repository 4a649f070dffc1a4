"""Regenerate docs/load.md and docs/img/load.png: the service under load on this machine.

    .venv/bin/python bench/load_report.py                 # the embedded default model
    .venv/bin/python bench/load_report.py --quick         # small counts, for a smoke check

One run, in order, against ``monopair serve`` started here on a free loopback port with its
default settings (workers and ORT threads derived from the CPUs, queue limit, deadline):

1. single stream: concurrency 1, per-stage server time from ``/metrics`` and client latency;
2. closed-loop levels 1, 2, 4, 8, 16: throughput, p50/p95/p99, 503 and error rates;
3. ONNX Runtime alone, in this process, with the server's worker x thread plan and the same
   network input, on the same cores (the server idles meanwhile): the throughput ceiling;
4. 4x overload: open-loop arrivals at 4x the saturated throughput for 2,000 requests, the
   server's RSS sampled from /proc all along.

The targets of issue 8 are checked against the numbers and the verdicts written with them.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, replace
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from models.preprocess import letterbox_affine, to_network_input  # noqa: E402
from models.runtime import DEFAULT_MODEL, OnnxModel, RuntimeOptions  # noqa: E402
from monopair.images import decode_image  # noqa: E402
from monopair.loadtest import (  # noqa: E402
    LevelResult,
    LoadConfig,
    probe,
    run_level,
    run_load,
    scene_frame,
    summarize,
    wait_ready,
)
from service.settings import ServiceSettings  # noqa: E402

LEVELS = (1, 2, 4, 8, 16)
BACKGROUND_LIMIT = 0.10  # other processes' CPU share past which a run is marked skewed
COMPARE_LEVELS = (1, 2, 4, 8)  # enough to saturate any plan of 2 CPUs
STAGES = (
    "upload_read",
    "queue_wait",
    "image_decode",
    "preprocess",
    "inference",
    "head_decode",
    "pair_solve",
    "serialize",
    "total",
)


# ----------------------------------------------------------------------------- server


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_server(
    model: Path, log_path: Path, flags: list[str] | None = None
) -> tuple[subprocess.Popen, str]:
    """``python -m service`` on a free loopback port (default settings + ``flags``)."""
    port = _free_port()
    cmd = [sys.executable, "-m", "service", "--host", "127.0.0.1", "--port", str(port)]
    cmd += ["--model", str(model), "--log-level", "warning", *(flags or [])]
    log = open(log_path, "wb")  # noqa: SIM115 - lives as long as the server
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=log, stderr=subprocess.STDOUT)
    return proc, f"http://127.0.0.1:{port}"


def get_json(url: str) -> dict:
    with urllib.request.urlopen(url, timeout=10) as response:
        return json.load(response)


def rss_mb(pid: int) -> float:
    """Resident set size of ``pid`` in MB (VmRSS from /proc)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError(f"no VmRSS for pid {pid}")


class RssSampler:
    """Samples a process's RSS every ``period_s`` in a thread: [(seconds, MB)]."""

    def __init__(self, pid: int, period_s: float = 0.25) -> None:
        self.pid, self.period_s = pid, period_s
        self.samples: list[tuple[float, float]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        start = time.monotonic()
        while not self._stop.is_set():
            self.samples.append((time.monotonic() - start, rss_mb(self.pid)))
            self._stop.wait(self.period_s)

    def __enter__(self) -> RssSampler:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()


def _cpu_ticks() -> tuple[int, int]:
    """(busy, total) clock ticks of all CPUs since boot, from /proc/stat."""
    fields = [int(x) for x in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    idle = fields[3] + fields[4]  # idle + iowait
    total = sum(fields[:8])  # user .. steal (guest time is already in user)
    return total - idle, total


def _process_ticks(pid: int) -> int:
    """utime + stime of a process (all its threads), in clock ticks."""
    stat = Path(f"/proc/{pid}/stat").read_text()
    fields = stat[stat.rindex(")") + 2 :].split()
    return int(fields[11]) + int(fields[12])


class BackgroundCpu:
    """Share of all cores used by *other* processes while the block runs: what skews a
    measurement on shared cores (a training run, a test suite)."""

    def __init__(self, *pids: int) -> None:
        self.pids = pids
        self.share = 0.0  # other processes' ticks / all ticks of all CPUs
        self.own_share = 0.0  # the listed processes' ticks / all ticks

    def _own(self) -> int:
        return sum(_process_ticks(pid) for pid in self.pids)

    def __enter__(self) -> BackgroundCpu:
        self._busy, self._total = _cpu_ticks()
        self._own0 = self._own()
        return self

    def __exit__(self, *exc) -> None:
        busy, total = _cpu_ticks()
        own = self._own() - self._own0
        elapsed = max(1, total - self._total)
        self.own_share = round(own / elapsed, 3)
        self.share = round(max(0.0, ((busy - self._busy) - own) / elapsed), 3)


# ----------------------------------------------------------------------------- ORT alone


def ort_alone(model_path: Path, workers: int, threads: int, seconds: float) -> dict:
    """Inference-only throughput: ``workers`` threads each running the ORT session (with
    ``threads`` intra-op threads, as the service configures it) on the synthetic frame."""
    model = OnnxModel(model_path, RuntimeOptions(intra_op_threads=threads, allow_spinning=False))
    image = decode_image(scene_frame().image)
    size = (model.layout.input_width, model.layout.input_height)
    batch = to_network_input(image, letterbox_affine(image.shape[1::-1], size), size)
    for _ in range(3):
        model.run(batch)
    stop_at = time.perf_counter() + seconds
    durations: list[list[float]] = [[] for _ in range(workers)]

    def loop(k: int) -> None:
        while time.perf_counter() < stop_at:
            tic = time.perf_counter()
            model.run(batch)
            durations[k].append(time.perf_counter() - tic)

    start = time.perf_counter()
    with ThreadPoolExecutor(workers) as pool:
        list(pool.map(loop, range(workers)))
    wall = time.perf_counter() - start
    runs = np.concatenate([np.asarray(d) for d in durations])
    return {
        "workers": workers,
        "intra_op_threads": threads,
        "runs": int(runs.size),
        "wall_s": round(wall, 3),
        "throughput_rps": round(runs.size / wall, 3),
        "mean_ms": round(1000 * float(runs.mean()), 3),
        "p50_ms": round(1000 * float(np.percentile(runs, 50)), 3),
    }


# ----------------------------------------------------------------------------- the run


async def overload(
    base_url: str, pid: int, rate: float, requests: int, timeout_s: float, cap: int
) -> tuple[LevelResult, list[tuple[float, float]]]:
    frame = scene_frame()
    with RssSampler(pid) as sampler:
        samples, wall = await run_level(
            base_url, frame, cap, requests, requests / rate + 30.0, rate, timeout_s
        )
    level = summarize(samples, cap, rate, wall)
    return level, sampler.samples


def machine() -> dict:
    cpu = "unknown"
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("model name"):
            cpu = line.split(":", 1)[1].strip()
            break
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "load_average_at_start": [round(x, 2) for x in os.getloadavg()],
    }


def measure_plan(
    model: Path,
    args: argparse.Namespace,
    levels: tuple[int, ...],
    plan: tuple[int, int] | None = None,
    with_overload: bool = False,
) -> dict:
    """Start a server (default plan, or ``plan`` = (workers, ORT threads)) and measure it:
    single stream, the closed-loop ``levels``, ORT alone with the same plan, and optionally
    the 4x overload run with its RSS trace."""
    log_dir = Path(tempfile.mkdtemp(prefix="monopair-load-"))
    flags = [] if plan is None else ["--workers", str(plan[0]), "--intra-op-threads", str(plan[1])]
    proc, base = start_server(model, log_dir / "server.log", flags)
    out: dict = {}
    try:
        asyncio.run(wait_ready(base, timeout_s=120))
        info = get_json(base + "/v1/model")
        runtime = info["runtime"]
        # the server reads the same environment: its deadline is this one
        settings = {**runtime, "request_timeout_s": ServiceSettings().request_timeout_s}
        client_timeout = settings["request_timeout_s"] + 5.0  # so a timeout is past the deadline
        frame = scene_frame()
        print(f"server {base}: {runtime}", file=sys.stderr)
        answer = asyncio.run(probe(base, frame, (), client_timeout))
        if answer["status"] != 200:
            raise SystemExit(f"the frame gets {answer}: not a load worth measuring")
        background: dict[str, float] = {}
        pids = (proc.pid, os.getpid())
        with BackgroundCpu(*pids) as cpu:
            single = asyncio.run(
                run_load(base, frame, LoadConfig((1,), args.single, 120.0, None, client_timeout, 5))
            )[0]
        background["single"] = cpu.share
        print(f"  single stream: {single.latency_ms}", file=sys.stderr)
        with BackgroundCpu(*pids) as cpu:
            results = asyncio.run(
                run_load(
                    base, frame, LoadConfig(levels, args.requests, 90.0, None, client_timeout, 2)
                )
            )
        background["levels"] = cpu.share
        polite = None
        if with_overload:  # the top level again, with clients that wait Retry-After
            config = LoadConfig((levels[-1],), args.requests, 90.0, None, client_timeout, 0)
            polite = asyncio.run(run_load(base, frame, replace(config, honor_retry_after=True)))[0]
            print(f"  c={levels[-1]} polite: {polite.throughput_rps} rps", file=sys.stderr)
        for lv in results:
            print(f"  c={lv.concurrency}: {lv.throughput_rps} rps {lv.latency_ms}", file=sys.stderr)
        with BackgroundCpu(*pids) as cpu:
            alone = ort_alone(
                model, runtime["workers"], runtime["intra_op_threads"], args.ort_seconds
            )
        background["ort_alone"] = cpu.share
        print(f"  ORT alone: {alone}", file=sys.stderr)
        saturation = max(lv.throughput_rps for lv in results)
        out = {
            "model": {k: info.get(k) for k in ("path", "sha256", "variant", "version")},
            "frame": {"source": frame.source, "bytes": len(frame.image), **answer},
            "settings": settings,
            "single": asdict(single),
            "levels": [asdict(lv) for lv in results],
            "polite": asdict(polite) if polite else None,
            "ort_alone": alone,
            "saturation_rps": saturation,
            "background_cpu": background,
        }
        if with_overload:
            rate = 4.0 * saturation
            rss_before = rss_mb(proc.pid)
            with BackgroundCpu(*pids) as cpu:
                over, rss = asyncio.run(
                    overload(base, proc.pid, rate, args.overload, client_timeout, args.overload_cap)
                )
            background["overload"] = cpu.share
            print(f"  overload: {over.status_counts}", file=sys.stderr)
            out["overload"] = {
                "rate_rps": round(rate, 2),
                "level": asdict(over),
                "rss_mb": [(round(t, 2), round(m, 1)) for t, m in rss],
                "rss_before_mb": round(rss_before, 1),
                "rss_after_mb": round(rss_after_mb(proc.pid), 1),
            }
        print(f"  other processes' share of the CPUs: {background}", file=sys.stderr)
    finally:
        proc.terminate()
        proc.wait(timeout=60)
    return out


def rss_after_mb(pid: int) -> float:
    """RSS once the overload's last answers are out (a short settle first)."""
    time.sleep(1.0)
    return rss_mb(pid)


def run(args: argparse.Namespace) -> dict:
    """The whole report: the default plan in full, then each ``--compare`` plan briefly."""
    model = Path(args.model)
    host = machine()
    report = measure_plan(model, args, LEVELS, None, with_overload=True)
    default = (report["settings"]["workers"], report["settings"]["intra_op_threads"])
    report["plans"] = [_plan_row(report)]
    for plan in args.compare:
        if plan == default:
            continue
        if plan[0] * plan[1] > report["settings"]["cpus"]:
            print(f"skipping plan {plan}: more threads than CPUs", file=sys.stderr)
            continue
        report["plans"].append(_plan_row(measure_plan(model, args, COMPARE_LEVELS, plan)))
    report |= {
        "generated": datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "command": " ".join(
            ["python bench/load_report.py"]
            + (["--quick"] if args.quick else [])
            + ([] if model == DEFAULT_MODEL else ["--model", str(model)])
        ),
        "default_model": model.resolve() == DEFAULT_MODEL.resolve(),
        "quick": bool(args.quick),
        "machine": host,
    }
    return report


def _plan_row(measured: dict) -> dict:
    """One line of the plan comparison: single p50, p99 at 2, saturation, ORT alone."""
    (c2,) = [lv for lv in measured["levels"] if lv["concurrency"] == 2]
    return {
        "workers": measured["settings"]["workers"],
        "intra_op_threads": measured["settings"]["intra_op_threads"],
        "single_p50_ms": measured["single"]["latency_ms"]["p50"],
        "c2_p99_ms": c2["latency_ms"]["p99"],
        "saturation_rps": measured["saturation_rps"],
        "ort_alone_rps": measured["ort_alone"]["throughput_rps"],
        "ort_alone_ms": measured["ort_alone"]["mean_ms"],
        "server_inference_ms": measured["single"]["server_stages"]["inference"]["mean_ms"],
        "background_cpu": max(measured.get("background_cpu", {}).values(), default=0.0),
    }


# ----------------------------------------------------------------------------- verdicts


def rss_growth(rss: list[tuple[float, float]]) -> dict:
    """RSS over the overload run: first/last/max, and growth over the second half (MB)."""
    mb = np.asarray([m for _, m in rss])
    half = mb[len(mb) // 2 :]
    return {
        "first_mb": round(float(mb[0]), 1),
        "last_mb": round(float(mb[-1]), 1),
        "max_mb": round(float(mb.max()), 1),
        "second_half_growth_mb": round(float(half[-1] - half[0]), 1),
    }


def targets(report: dict) -> list[tuple[str, str, bool]]:
    """(target, measured, met) for the three targets of issue 8."""
    alone = report["ort_alone"]["throughput_rps"]
    saturation = report["saturation_rps"]
    single_p50 = report["single"]["latency_ms"]["p50"]
    (c2,) = [lv for lv in report["levels"] if lv["concurrency"] == 2]
    over = report["overload"]["level"]
    deadline = report["settings"]["request_timeout_s"]
    growth = rss_growth(report["overload"]["rss_mb"])
    late = over["latency_all_ms"]["max"] or 0.0
    five_hundreds = sum(
        v for k, v in over["status_counts"].items() if k.startswith("5") and k != "503"
    )
    return [
        (
            "throughput at saturation within 10% of ORT alone",
            f"{saturation:.2f} vs {alone:.2f} req/s ({100 * saturation / alone:.0f}%)",
            saturation >= 0.9 * alone,
        ),
        (
            "p99 at concurrency 2 <= 2x single-stream p50",
            f"{c2['latency_ms']['p99']:.1f} ms vs 2 x {single_p50:.1f} = {2 * single_p50:.1f} ms",
            c2["latency_ms"]["p99"] <= 2 * single_p50,
        ),
        (
            "4x overload: no 500s",
            f"{five_hundreds} 5xx other than 503 of {over['requests']}",
            five_hundreds == 0,
        ),
        (
            "4x overload: no timeouts past the deadline",
            f"{over['timeouts']} client timeouts; slowest answer {late / 1000:.2f} s "
            f"(deadline {deadline:.0f} s)",
            over["timeouts"] == 0 and late <= 1000 * (deadline + 1.0),
        ),
        (
            "4x overload: memory flat over the run",
            f"RSS {growth['first_mb']:.0f} -> {growth['last_mb']:.0f} MB "
            f"(max {growth['max_mb']:.0f}); second half {growth['second_half_growth_mb']:+.1f} MB",
            abs(growth["second_half_growth_mb"]) <= 10.0,
        ),
    ]


# ----------------------------------------------------------------------------- output


def _ms(v: float | None) -> str:
    return "-" if v is None else f"{v:.1f}"


def _caveats(report: dict) -> list[str]:
    """A warning paragraph when this is not the real thing (another model, small counts)."""
    notes = []
    if not report.get("default_model", True):
        notes.append(f"measured with `{report['model']['path']}`, not the embedded default model")
    if report.get("quick"):
        notes.append("`--quick` counts: percentiles of a few dozen requests")
    background = report.get("background_cpu", {})
    if background and max(background.values()) > BACKGROUND_LIMIT:
        busiest = max(background, key=background.__getitem__)
        notes.append(
            f"other processes used up to {100 * background[busiest]:.0f}% of the cores "
            f"(during {busiest}), so the numbers are skewed"
        )
    if not notes:
        return []
    return [
        "> **Provisional**: " + "; ".join(notes) + ". Regenerate with "
        "`python bench/load_report.py` with the default model on quiet cores.",
        "",
    ]


def _frame_text(frame: dict) -> str:
    source = frame.get("source", "")
    what = (
        f"a rendered 1242x375 street (`monopair loadtest`'s default, `synth` seed "
        f"{source.split(':', 1)[1]})"
        if source.startswith("scene:")
        else f"`{source}`"
    )
    if frame.get("detections") is not None:
        what += f", {frame['bytes'] // 1024} KB JPEG, on which the model finds "
        what += f"{frame['detections']} objects and {frame['pairs']} pairs"
    return what


def render_markdown(report: dict, image_rel: str) -> str:
    m, s = report["machine"], report["settings"]
    single = report["single"]
    lines = [
        "# Load report",
        "",
        f"Generated {report['generated']} by `{report['command']}` (the one command that "
        "regenerates this page and the plot). Machine: "
        f"{m['cpu']}, {m['cores']} cores, Python {m['python']}; load average at start "
        f"{', '.join(str(x) for x in m['load_average_at_start'])}; other processes' share of "
        "the cores during each phase: "
        + (
            ", ".join(f"{k} {100 * v:.0f}%" for k, v in report.get("background_cpu", {}).items())
            or "not measured"
        )
        + " (the cores are shared: a training run or a test suite skews every number below).",
        "",
        f"Model `{report['model']['path']}` (sha256 `{(report['model']['sha256'] or '')[:12]}`), "
        f"server defaults: {s['workers']} worker x {s['intra_op_threads']} ORT threads on "
        f"{s['cpus']} CPUs, queue limit {s['queue_limit']}, deadline "
        f"{s['request_timeout_s']:.0f} s. Frame: {_frame_text(report.get('frame', {}))}, "
        "pair refinement on (the service default).",
        "",
        *_caveats(report),
        f"![latency, throughput and RSS]({image_rel})",
        "",
        "## Single stream (concurrency 1)",
        "",
        f"{single['requests']} requests. Client latency p50 {_ms(single['latency_ms']['p50'])} ms, "
        f"p95 {_ms(single['latency_ms']['p95'])} ms, p99 {_ms(single['latency_ms']['p99'])} ms; "
        "the server's own time per stage (mean, from the `/metrics` histograms):",
        "",
        "| stage | mean ms | share of total |",
        "|---|---:|---:|",
    ]
    stages = single["server_stages"]
    total = stages.get("total", {}).get("mean_ms") or float("nan")
    for name in STAGES:
        if name in stages:
            mean = stages[name]["mean_ms"]
            share = "" if name == "total" else f"{100 * mean / total:.0f}%"
            lines.append(f"| {name} | {mean:.2f} | {share} |")
    lines += [
        "",
        "## Concurrency 1, 2, 4, 8, 16 (closed loop)",
        "",
        "Each level sends its requests from that many clients, each waiting for its answer. "
        "Latency is of the 200 answers; 503s are the admission control (workers + queue full) "
        "answering at once with Retry-After.",
        "",
        "| concurrency | requests | 200/s | p50 ms | p95 ms | p99 ms | 503 | other errors | "
        "timeouts | server queue_wait ms | server total ms |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for lv in report["levels"]:
        lat, st = lv["latency_ms"], lv["server_stages"]
        lines.append(
            f"| {lv['concurrency']} | {lv['requests']} | {lv['throughput_rps']:.2f} | "
            f"{_ms(lat['p50'])} | {_ms(lat['p95'])} | {_ms(lat['p99'])} | "
            f"{100 * lv['rate_503']:.1f}% | {100 * lv['error_rate']:.1f}% | {lv['timeouts']} | "
            f"{_ms(st.get('queue_wait', {}).get('mean_ms'))} | "
            f"{_ms(st.get('total', {}).get('mean_ms'))} |"
        )
    polite = report.get("polite")
    if polite:
        lat, st = polite["latency_ms"], polite["server_stages"]
        lines.append(
            f"| {polite['concurrency']}, clients wait Retry-After | {polite['requests']} | "
            f"{polite['throughput_rps']:.2f} | {_ms(lat['p50'])} | {_ms(lat['p95'])} | "
            f"{_ms(lat['p99'])} | {100 * polite['rate_503']:.1f}% | "
            f"{100 * polite['error_rate']:.1f}% | {polite['timeouts']} | "
            f"{_ms(st.get('queue_wait', {}).get('mean_ms'))} | "
            f"{_ms(st.get('total', {}).get('mean_ms'))} |"
        )
        lines += [
            "",
            "A client here sends its next request as soon as it has an answer, 503 or not, so "
            "past the admission limit (workers + queue) it retries at once and the 503 storm "
            "takes CPU from the detections; the last row repeats the top level with clients "
            "that wait the `Retry-After` of a 503 first.",
        ]
    alone = report["ort_alone"]
    lines += [
        "",
        "## Saturation vs inference alone",
        "",
        f"ONNX Runtime alone, same model, same input, {alone['workers']} worker thread(s) "
        f"each running the session with {alone['intra_op_threads']} intra-op thread(s), same cores, measured in the same run: "
        f"**{alone['throughput_rps']:.2f} inferences/s** ({alone['mean_ms']:.1f} ms each). "
        f"The service at saturation: **{report['saturation_rps']:.2f} req/s** "
        f"({100 * report['saturation_rps'] / alone['throughput_rps']:.0f}% of it). The gap is "
        "what a request costs beyond the network: upload, JPEG decode, letterbox, head decode, "
        "the Ceres pair solve, JSON, and the HTTP client itself, which shares these cores.",
        "",
        "### Worker x thread plans",
        "",
        "The same measurements, briefly, for other ways to spend the cores (`monopair serve "
        "--workers W --intra-op-threads T`); the first row is the default above. With one "
        "worker, a second request in flight waits for the first, so p99 at concurrency 2 "
        "is about twice the service time; two workers run them side by side, each inference "
        "on one thread.",
        "",
        "| workers x ORT threads | single p50 ms | p99 at 2 ms | p99 at 2 / single p50 | "
        "saturation req/s | ORT alone inf/s | saturation / ORT alone | "
        "server inference ms (single) | others' CPU, max |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for row in report["plans"]:
        ratio = (row["c2_p99_ms"] or float("nan")) / (row["single_p50_ms"] or float("nan"))
        lines.append(
            f"| {row['workers']} x {row['intra_op_threads']} | {_ms(row['single_p50_ms'])} | "
            f"{_ms(row['c2_p99_ms'])} | {ratio:.2f} | {row['saturation_rps']:.2f} | "
            f"{row['ort_alone_rps']:.2f} | "
            f"{100 * row['saturation_rps'] / row['ort_alone_rps']:.0f}% | "
            f"{row['server_inference_ms']:.1f} | {100 * row.get('background_cpu', 0.0):.0f}% |"
        )
    if len(report["plans"]) > 1:
        default, *_ = report["plans"]
        best = max(report["plans"], key=lambda r: r["saturation_rps"])
        meets = [
            f"{r['workers']} x {r['intra_op_threads']}"
            for r in report["plans"]
            if r["c2_p99_ms"] is not None and r["c2_p99_ms"] <= 2 * r["single_p50_ms"]
        ]
        lines += [
            "",
            f"Highest saturated throughput: {best['workers']} x {best['intra_op_threads']}, "
            f"{best['saturation_rps']:.2f} req/s "
            f"({100 * best['saturation_rps'] / default['saturation_rps'] - 100:+.0f}% vs the "
            "default). p99 at concurrency 2 within 2x its own single-stream p50: "
            + (", ".join(meets) if meets else "no plan")
            + ".",
        ]
    lines += [""]
    over = report["overload"]
    lv = over["level"]
    growth = rss_growth(over["rss_mb"])
    lines += [
        "## 4x overload",
        "",
        f"Open loop: {lv['requests']} requests arriving at {over['rate_rps']:.1f}/s (4x the "
        f"saturated throughput; the client sent {lv['sent_rps']:.1f}/s, send lag p99 "
        f"{_ms(lv['send_lag_ms']['p99'])} ms), at most {lv['concurrency']} in flight from the "
        "client. "
        f"Answers: {', '.join(f'{k}: {v}' for k, v in lv['status_counts'].items())}; "
        f"{lv['throughput_rps']:.2f} 200/s. Latency of the 200s p50 {_ms(lv['latency_ms']['p50'])}"
        f" / p99 {_ms(lv['latency_ms']['p99'])} ms; of all answers p50 "
        f"{_ms(lv['latency_all_ms']['p50'])} / max {_ms(lv['latency_all_ms']['max'])} ms. "
        f"Server RSS {over['rss_before_mb']:.0f} MB before, {growth['first_mb']:.0f} -> "
        f"{growth['last_mb']:.0f} MB over the run (max {growth['max_mb']:.0f} MB), "
        f"{over['rss_after_mb']:.0f} MB after.",
        "",
        "## Targets (issue 8)",
        "",
        "| target | measured | met |",
        "|---|---|:---:|",
    ]
    for name, measured, met in targets(report):
        lines.append(f"| {name} | {measured} | {'yes' if met else '**no**'} |")
    lines += ["", WHY_NOT_LOCUST, ""]
    return "\n".join(lines)


WHY_NOT_LOCUST = """\
## Why `monopair loadtest` and not locust

- **Measurement on 2 shared cores.** The load generator runs on the same cores as the
  server. `monopair loadtest` is one asyncio process that encodes the multipart body once and
  only does HTTP; locust runs gevent users, its stats machinery and (usually) a web UI or
  master/worker processes, all taking CPU from the server being measured.
- **Open-loop arrivals without coordinated omission.** With `--rate` latency is counted from
  each request's scheduled time, so a stalled server shows up as latency instead of as a
  client that quietly slowed down (the JSON reports the send lag). A locust user waits for
  its answer before its next task; `constant_throughput` only paces each user.
- **The server's own breakdown.** Each level scrapes `/metrics` before and after and reports
  the difference of the stage histograms, next to the client's percentiles; locust would need
  a plugin for that.
- **Bounded and loopback-only by construction**: a count and a time limit per level, and a
  non-loopback URL is refused unless `--allow-remote`, so a load test cannot hit a server
  nobody meant to load.
- **No new dependency** (httpx, numpy, matplotlib are already there), and exact percentiles
  from every sample rather than locust's rounded response-time buckets.

Locust remains the better tool for multi-machine load, user journeys across endpoints, or a
live web UI; `loadtest` JSON is easy to compare across runs in CI instead."""


def plot(report: dict, path: Path) -> None:
    """Latency and throughput vs concurrency (with the ORT-alone ceiling), and RSS in overload."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    levels = report["levels"]
    conc = [lv["concurrency"] for lv in levels]
    fig, (ax_lat, ax_thr, ax_rss) = plt.subplots(1, 3, figsize=(14, 4))
    for key, style in (("p50", "o-"), ("p95", "s--"), ("p99", "^:")):
        ax_lat.plot(conc, [lv["latency_ms"][key] or np.nan for lv in levels], style, label=key)
    ax_lat.set(xlabel="concurrency", ylabel="latency of 200s (ms)", title="latency")
    ax_thr.plot(conc, [lv["throughput_rps"] for lv in levels], "o-", label="service, 200/s")
    ax_thr.axhline(report["ort_alone"]["throughput_rps"], color="k", ls="--", label="ORT alone")
    ax_thr.set(xlabel="concurrency", ylabel="requests / s", title="throughput")
    ax_thr.set_ylim(bottom=0)
    ax_503 = ax_thr.twinx()
    ax_503.bar(
        conc,
        [100 * lv["rate_503"] for lv in levels],
        width=[0.3 * c for c in conc],
        color="tab:red",
        alpha=0.3,
        label="503 share",
    )
    ax_503.set(ylabel="503 share (%)", ylim=(0, 100))
    handles = [h for ax in (ax_thr, ax_503) for h in ax.get_legend_handles_labels()[0]]
    ax_thr.legend(handles, [h.get_label() for h in handles], loc="lower left")
    for ax in (ax_lat, ax_thr):
        ax.set_xscale("log", base=2)
        ax.set_xticks(conc, [str(c) for c in conc])
        ax.grid(True, alpha=0.3)
    ax_lat.legend()
    over = report["overload"]
    t, mb = zip(*over["rss_mb"], strict=True) if over["rss_mb"] else ((), ())
    ax_rss.plot(t, mb, "-")
    ax_rss.set(
        xlabel="seconds into the 4x overload run",
        ylabel="server RSS (MB)",
        title=f"memory, {over['level']['requests']} requests at {over['rate_rps']:.0f}/s",
    )
    if mb:
        ax_rss.set_ylim(0, max(mb) * 1.2)
    ax_rss.grid(True, alpha=0.3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plans(text: str) -> list[tuple[int, int]]:
    plans = []
    for item in filter(None, (x.strip() for x in text.split(","))):
        workers, _, threads = item.partition("x")
        plans.append((int(workers), int(threads)))
    return plans


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--model", default=str(DEFAULT_MODEL), help="ONNX model (default: embedded)")
    p.add_argument("--single", type=int, default=100, help="single-stream requests")
    p.add_argument("--requests", type=int, default=200, help="requests per concurrency level")
    p.add_argument("--overload", type=int, default=2000, help="requests in the 4x overload run")
    p.add_argument("--overload-cap", type=int, default=64, help="client in-flight cap, overload")
    p.add_argument("--ort-seconds", type=float, default=10.0, help="ORT-alone measuring time")
    p.add_argument(
        "--compare",
        type=_plans,
        default=_plans("1x2,2x1"),
        help="other worker x thread plans to measure briefly (default 1x2,2x1; '' for none)",
    )
    p.add_argument("--quick", action="store_true", help="small counts (a smoke run)")
    p.add_argument("--doc", default=str(REPO / "docs" / "load.md"))
    p.add_argument("--img", default=str(REPO / "docs" / "img" / "load.png"))
    p.add_argument("--json", default=str(REPO / "test-artifacts" / "load_report.json"))
    p.add_argument("--from-json", default=None, help="re-render a saved report, measure nothing")
    args = p.parse_args(argv)
    if args.from_json:
        report = json.loads(Path(args.from_json).read_text())
        return write_outputs(report, Path(args.doc), Path(args.img))
    if args.quick:
        args.single, args.requests, args.overload, args.ort_seconds = 20, 30, 200, 3.0
    if not Path(args.model).is_file():
        raise SystemExit(f"no model at {args.model}: export one or pass --model")
    report = run(args)
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(report, indent=1) + "\n")
    print(f"wrote {args.json}")
    return write_outputs(report, Path(args.doc), Path(args.img))


def write_outputs(report: dict, doc: Path, img: Path) -> int:
    """The plot and the Markdown page; the target verdicts on stdout."""
    plot(report, img)
    doc.parent.mkdir(parents=True, exist_ok=True)
    doc.write_text(render_markdown(report, os.path.relpath(img, doc.parent)))
    for name, measured, met in targets(report):
        print(f"{'PASS' if met else 'FAIL'}  {name}: {measured}")
    print(f"wrote {doc}, {img}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
