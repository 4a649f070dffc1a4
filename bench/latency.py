"""CPU latency of the whole pipeline, stage by stage, each beside its naive counterpart.

    OPENBLAS_NUM_THREADS=1 python -m bench.latency --data data/kitti_synth_v2 \
        [--model M.onnx] [--int8 Q.onnx] [--checkpoint runs/lite/last.pt] \
        [--json docs/performance.json] [--markdown OUT.md]

On 1242x375 rendered val frames, JPEG-encoded (quality 90), it times, in one run:

- image decode: libjpeg-turbo (simplejpeg, what ``decode_image`` uses) vs OpenCV vs PIL;
- preprocess: the letterbox as one uint8 ``warpAffine`` (normalisation is in the graph) vs
  resize + pad + float normalisation in numpy;
- inference: ONNX Runtime with the runtime's options, fused heads, int8 (when given) vs
  ORT with default session options vs PyTorch eager on the same weights;
- head decode: with the in-graph peaks vs numpy peak extraction;
- pair solve: ``refine`` vectorised vs one Python cost block per residual, on the frames'
  detections and on 10 objects / 15 pairs;
- serialize: ``result_to_dict`` + compact ``json.dumps`` vs FastAPI's ``jsonable_encoder``;
- the HTTP round trip through the real service (``python -m service`` on a loopback port)
  at concurrency 1, the server's own stage times and its RSS after a short 4-way burst.

Reports median and p99 per figure, the naive / ours ratios and the model's FLOPs against
this CPU's peak. Variants take turns within a stage so that background load hits all of
them alike: call by call for single-threaded stages, in blocks of 20 calls with a pause
between blocks for the multi-threaded ones (ORT and PyTorch threads spin after a run, and
would otherwise slow the next variant down; PyTorch runs after ORT, by itself).
"""

from __future__ import annotations

import argparse
import http.client
import io
import json
import os
import platform
import socket
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import onnx
from numpy.typing import NDArray

from bench.environment import library_versions
from kitti.dataset import KittiDataset
from models.cpu import cpu_facts, int8_products_saturate
from models.decode import PEAK_INDICES, PEAK_SCORES, decode
from models.layout import Layout
from models.preprocess import letterbox_affine, to_network_input
from models.runtime import FP32_MODEL, OnnxModel, RuntimeOptions
from models.tone import ToneMatch
from models.types import Calibration, Detections, PairConstraints
from monopair.images import decode_image
from monopair.pipeline import DetectionResult, Detector, PipelineOptions, with_location_sigma
from monopair.serialize import result_to_dict
from solver import Formulation, refine

REPO = Path(__file__).resolve().parents[1]
DEFAULT_DATA = REPO / "data" / "kitti_synth_v2"
DEFAULT_CHECKPOINT = REPO / "runs" / "lite" / "last.pt"
# This CPU's limits on its 2 cores (a 4096^2 GEMM, measured when the issue was filed).
PEAK_GFLOPS = {"fp32": 143.0, "bf16": 510.0}
PAPER_MS = 57.0  # MonoPair on a GTX 1080 Ti (paper, Table 2)
JPEG_QUALITY = 90
# Inference variants
ORT_TUNED = "ORT tuned, fp32 export"
ORT_DEFAULT = "ORT default SessionOptions"
ORT_FUSED = "ORT tuned, fused heads fp32"
ORT_INT8 = "ORT tuned, fused heads int8 QDQ"
TORCH_EAGER = "PyTorch eager fp32"
TORCH_BF16 = "PyTorch eager bf16 autocast (oneDNN, AMX)"


# ----------------------------------------------------------------------------- statistics


def summarize(samples_ms: Sequence[float]) -> dict[str, float]:
    """Median, p99, mean and count of a list of milliseconds."""
    values = np.asarray(samples_ms, dtype=np.float64)
    if values.size == 0:
        return {"median": float("nan"), "p99": float("nan"), "mean": float("nan"), "n": 0}
    return {
        "median": float(np.median(values)),
        "p99": float(np.percentile(values, 99)),
        "mean": float(values.mean()),
        "n": int(values.size),
    }


def time_round_robin(
    variants: dict[str, Callable[[int], object]], repeats: int, warmup: int = 2
) -> dict[str, dict[str, float]]:
    """Call every variant with k = 0 .. repeats-1, variants interleaved (order alternating);
    the first ``warmup`` rounds are not recorded. Milliseconds per call."""
    samples: dict[str, list[float]] = {name: [] for name in variants}
    names = list(variants)
    for k in range(warmup + repeats):
        for name in names if k % 2 else names[::-1]:
            tic = time.perf_counter()
            variants[name](k)
            elapsed = (time.perf_counter() - tic) * 1000.0
            if k >= warmup:
                samples[name].append(elapsed)
    return {name: summarize(values) for name, values in samples.items()}


def time_blocks(
    variants: dict[str, Callable[[int], object]],
    repeats: int,
    block: int = 20,
    pause_s: float = 0.05,
) -> dict[str, dict[str, float]]:
    """Like ``time_round_robin`` for multi-threaded runtimes: each variant runs ``block``
    timed calls in a row (after one untimed call), variants take turns block by block, with
    a pause between blocks. Interleaving call by call would time each session against the
    previous one's intra-op threads, which keep spinning for a while after a run."""
    samples: dict[str, list[float]] = {name: [] for name in variants}
    names = list(variants)
    k = 0
    for round_ in range(max(1, -(-repeats // block))):
        for name in names if round_ % 2 else names[::-1]:
            time.sleep(pause_s)
            variants[name](k)
            for _ in range(min(block, repeats - len(samples[name]))):
                k += 1
                tic = time.perf_counter()
                variants[name](k)
                samples[name].append((time.perf_counter() - tic) * 1000.0)
    return {name: summarize(values) for name, values in samples.items()}


# ----------------------------------------------------------------------------- frames


@dataclass(frozen=True)
class Frame:
    """One benchmark frame: JPEG bytes, its camera and the calib file's text."""

    frame_id: str
    jpeg: bytes
    calib: Calibration
    calib_text: str


def load_frames(root: Path, split: str, count: int, quality: int = JPEG_QUALITY) -> list[Frame]:
    """The first ``count`` frames of ``split``, re-encoded as JPEG of ``quality``."""
    ds = KittiDataset(root)
    frames = []
    for frame_id in ds.frames(split)[:count]:
        bgr = cv2.imread(str(ds.image_path(frame_id)), cv2.IMREAD_COLOR)
        if bgr is None:
            raise ValueError(f"cannot read {ds.image_path(frame_id)}")
        ok, jpeg = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, quality])
        if not ok:  # pragma: no cover - OpenCV encodes any uint8 BGR image
            raise RuntimeError("JPEG encoding failed")
        text = ds.calib_path(frame_id).read_text()
        frames.append(Frame(frame_id, jpeg.tobytes(), ds.calib(frame_id).camera, text))
    if not frames:
        raise ValueError(f"no frames in split {split!r} under {root}")
    return frames


# ----------------------------------------------------------------------------- decode


def decode_opencv(data: bytes) -> NDArray[np.uint8]:
    """OpenCV's JPEG decode, converted to RGB."""
    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError("OpenCV cannot decode these bytes")
    return np.asarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), dtype=np.uint8)


def decode_pil(data: bytes) -> NDArray[np.uint8]:
    """PIL's JPEG decode to an RGB array."""
    from PIL import Image

    with Image.open(io.BytesIO(data)) as image:
        return np.asarray(image.convert("RGB"), dtype=np.uint8)


# ----------------------------------------------------------------------------- preprocess

PRE_OURS = "warpAffine uint8 (+ the model's tone matching), normalise in graph"
PRE_UNTONED = "the same without tone matching"


def naive_preprocess(image_rgb: NDArray[np.uint8], layout: Layout) -> NDArray[np.float32]:
    """The usual three-pass letterbox: resize, pad onto a grey canvas, normalise in float."""
    h, w = image_rgb.shape[:2]
    s = min(layout.input_width / w, layout.input_height / h)
    nw, nh = round(w * s), round(h * s)
    resized = cv2.resize(image_rgb, (nw, nh), interpolation=cv2.INTER_LINEAR)
    canvas = np.full((layout.input_height, layout.input_width, 3), 114, np.uint8)
    top, left = (layout.input_height - nh) // 2, (layout.input_width - nw) // 2
    canvas[top : top + nh, left : left + nw] = resized
    mean = np.asarray(layout.mean, np.float32)
    std = np.asarray(layout.std, np.float32)
    x = (canvas.astype(np.float32) / np.float32(255.0) - mean) / std
    return np.ascontiguousarray(x.transpose(2, 0, 1)[None], dtype=np.float32)


# ----------------------------------------------------------------------------- model facts


def tensor_shapes(model: onnx.ModelProto, names: Sequence[str]) -> dict[str, list[int]]:
    """Shapes of the named tensors at batch 1, measured by one ONNX Runtime run on zeros
    (static inference leaves dims unknown behind computed pads, e.g. EfficientNet's)."""
    import onnxruntime as ort
    from onnx import helper

    probe = onnx.ModelProto()
    probe.CopyFrom(model)
    known = {o.name for o in probe.graph.output}
    probe.graph.output.extend(
        helper.make_empty_tensor_value_info(n) for n in names if n not in known
    )
    session = ort.InferenceSession(probe.SerializeToString(), providers=["CPUExecutionProvider"])
    inits = {i.name for i in model.graph.initializer}
    feeds = {}
    for value in model.graph.input:
        if value.name in inits:
            continue
        dims = [d.dim_value or 1 for d in value.type.tensor_type.shape.dim]
        dtype = helper.tensor_dtype_to_np_dtype(value.type.tensor_type.elem_type)
        feeds[value.name] = np.zeros(dims, dtype=dtype)
    outputs = [o.name for o in session.get_outputs()]
    values = session.run(outputs, feeds)
    return {n: list(v.shape) for n, v in zip(outputs, values, strict=True) if n in names}


def conv_flops(model: onnx.ModelProto) -> int:
    """FLOPs (2 x multiply-adds) of the Conv / ConvTranspose / MatMul / Gemm nodes at batch 1;
    a QDQ int8 graph's weights are read through their DequantizeLinear."""
    counted = ("Conv", "ConvTranspose", "MatMul", "Gemm")
    nodes = [n for n in model.graph.node if n.op_type in counted]
    weights = {i.name: list(i.dims) for i in model.graph.initializer}
    for node in model.graph.node:
        if node.op_type == "DequantizeLinear" and node.input[0] in weights:
            weights[node.output[0]] = weights[node.input[0]]
    shapes = tensor_shapes(model, sorted({t for n in nodes for t in (n.input[0], n.output[0])}))
    shapes.update(weights)
    macs = 0
    for node in nodes:
        x, out = shapes[node.input[0]], shapes[node.output[0]]
        if node.op_type == "Conv":
            w = shapes[node.input[1]]
            macs += int(np.prod(out[1:])) * int(np.prod(w[1:]))  # (Cout H W) x (Cin/g kh kw)
        elif node.op_type == "ConvTranspose":
            macs += int(np.prod(x[1:])) * int(np.prod(shapes[node.input[1]][1:]))
        else:
            macs += int(np.prod(out)) * int(x[-1])
    return 2 * macs


def torch_eager(
    checkpoint: Path | None, onnx_network: str
) -> tuple[Callable[[NDArray[np.uint8], bool], list[NDArray]], str]:
    """PyTorch eager of the exported graph's module (normalise, network, activations, peaks):
    the checkpoint's weights when it exists, else an untrained network of the same config.
    The returned ``run(batch, bf16)`` runs fp32, or under bf16 CPU autocast."""
    import torch

    from models.export import DeployModel
    from models.network import MonoPairNet, NetworkConfig
    from models.train import load_network

    torch.set_num_threads(max(1, len(os.sched_getaffinity(0))))
    torch.set_flush_denormal(True)  # as ORT may do on this thread: same footing
    if checkpoint is not None and checkpoint.is_file():
        net, _ = load_network(checkpoint)
        source = str(checkpoint)
    else:
        net = MonoPairNet(Layout(), NetworkConfig.from_dict(json.loads(onnx_network)))
        source = "untrained network (no checkpoint)"
    model = DeployModel(net.eval()).eval()

    def run(batch: NDArray[np.uint8], bf16: bool = False) -> list[NDArray]:
        with (
            torch.inference_mode(),
            torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16),
        ):
            return [t.float().numpy() for t in model(torch.from_numpy(batch))]

    return run, source


def measure_peaks(n: int = 4096) -> dict[str, float]:
    """This machine's GEMM throughput now, all cores (GFLOP/s, best of 3): fp32 and bf16
    through torch's oneDNN (AMX for bf16 where the CPU has it); without torch, fp32 through
    numpy's BLAS (single-threaded under OPENBLAS_NUM_THREADS=1)."""

    def best(run: Callable[[], object]) -> float:
        run()
        times = []
        for _ in range(3):
            tic = time.perf_counter()
            run()
            times.append(time.perf_counter() - tic)
        return 2 * n**3 / min(times) / 1e9

    rng = np.random.default_rng(0)
    a = rng.random((n, n), dtype=np.float32)
    b = rng.random((n, n), dtype=np.float32)
    try:
        import torch
    except ImportError:
        return {"fp32": best(lambda: a @ b)}
    torch.set_num_threads(max(1, len(os.sched_getaffinity(0))))
    ta, tb = torch.from_numpy(a), torch.from_numpy(b)
    ha, hb = ta.bfloat16(), tb.bfloat16()
    return {"fp32": best(lambda: ta @ tb), "bf16": best(lambda: ha @ hb)}


def _busy_seconds() -> float:
    """CPU seconds the whole machine has spent busy since boot (from /proc/stat)."""
    fields = [int(v) for v in Path("/proc/stat").read_text().split("\n")[0].split()[1:]]
    user, nice, system, _idle, _iowait, irq, softirq, steal = fields[:8]
    return (user + nice + system + irq + softirq + steal) / os.sysconf("SC_CLK_TCK")


def _own_seconds() -> float:
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


# ----------------------------------------------------------------------------- HTTP


@dataclass
class HttpResult:
    round_trip: dict[str, float]
    server_total: dict[str, float]
    server_stages: dict[str, dict[str, float]]
    rss_mb: float
    peak_rss_mb: float
    burst_requests: int
    errors: int = 0
    notes: list[str] = field(default_factory=list)


def multipart(frame: Frame, fields: dict[str, str]) -> tuple[bytes, str]:
    """A ``POST /v1/detect`` multipart body: the JPEG, the calib text and form fields."""
    boundary = uuid.uuid4().hex
    parts = [
        f'--{boundary}\r\nContent-Disposition: form-data; name="image"; '
        f'filename="{frame.frame_id}.jpg"\r\nContent-Type: image/jpeg\r\n\r\n'.encode()
        + frame.jpeg
    ]
    for name, value in {"calib": frame.calib_text, **fields}.items():
        parts.append(
            f'--{boundary}\r\nContent-Disposition: form-data; name="{name}"\r\n\r\n{value}'.encode()
        )
    return b"\r\n".join(parts) + f"\r\n--{boundary}--\r\n".encode(), (
        f"multipart/form-data; boundary={boundary}"
    )


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _rss_mb(pid: int) -> tuple[float, float]:
    """(VmRSS, VmHWM) of a process in MiB."""
    values = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        key, _, rest = line.partition(":")
        if key in ("VmRSS", "VmHWM"):
            values[key] = float(rest.split()[0]) / 1024.0
    return values.get("VmRSS", float("nan")), values.get("VmHWM", float("nan"))


def _post(conn: http.client.HTTPConnection, body: bytes, ctype: str) -> tuple[int, bytes]:
    conn.request("POST", "/v1/detect", body=body, headers={"Content-Type": ctype})
    response = conn.getresponse()
    return response.status, response.read()


def bench_http(
    model_path: str, frames: Sequence[Frame], requests: int, env: dict[str, str] | None = None
) -> HttpResult:
    """Start the service on a free loopback port, post ``requests`` frames one at a time
    (keep-alive), then 4 concurrent streams of ``requests // 2`` each for the RSS."""
    port = _free_port()
    server_env = {**os.environ, **(env or {})}
    proc = subprocess.Popen(
        [sys.executable, "-m", "service", "--port", str(port), "--model", model_path]
        + ["--log-level", "warning"],
        cwd=REPO,
        env=server_env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    try:
        deadline = time.monotonic() + 120.0
        while True:
            if proc.poll() is not None:
                err = proc.stderr.read().decode(errors="replace") if proc.stderr else ""
                raise RuntimeError(f"service exited with {proc.returncode}: {err[-2000:]}")
            try:
                conn = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
                conn.request("GET", "/readyz")
                if conn.getresponse().status == 200:
                    conn.close()
                    break
                conn.close()
            except OSError:
                pass
            if time.monotonic() > deadline:
                raise TimeoutError("service not ready after 120 s")
            time.sleep(0.2)
        bodies = [multipart(f, {}) for f in frames]
        conn = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
        round_trip: list[float] = []
        server_total: list[float] = []
        stages: dict[str, list[float]] = {}
        errors = 0
        for k in range(requests + 3):
            body, ctype = bodies[k % len(bodies)]
            tic = time.perf_counter()
            status, payload = _post(conn, body, ctype)
            elapsed = (time.perf_counter() - tic) * 1000.0
            if status != 200:
                errors += 1
                continue
            if k < 3:  # warm-up: connection, first allocations
                continue
            round_trip.append(elapsed)
            timings = json.loads(payload)["timings_ms"]
            server_total.append(float(timings.get("total", float("nan"))))
            for stage, value in timings.items():
                stages.setdefault(stage, []).append(float(value))
        conn.close()
        rss, _ = _rss_mb(proc.pid)

        burst = max(4, requests // 2)

        burst_status: list[int] = []

        def stream(offset: int) -> None:
            c = http.client.HTTPConnection("127.0.0.1", port, timeout=60)
            for k in range(burst):
                body, ctype = bodies[(k + offset) % len(bodies)]
                burst_status.append(_post(c, body, ctype)[0])  # list.append is atomic
            c.close()

        threads = [threading.Thread(target=stream, args=(i,)) for i in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        _, peak = _rss_mb(proc.pid)
        errors += sum(status not in (200, 503) for status in burst_status)
        return HttpResult(
            summarize(round_trip),
            summarize(server_total),
            {k: summarize(v) for k, v in stages.items()},
            rss,
            peak,
            4 * burst,
            errors,
        )
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


# ----------------------------------------------------------------------------- ORT options

_ORT_LIKE = {"stop_spinning_after_run": False}
SWEEP: dict[str, dict[str, Any]] = {
    "2 threads, spinning (ORT's defaults)": {"intra_op_threads": 2, **_ORT_LIKE},
    "2 threads, no spinning (the service's default)": {
        "intra_op_threads": 2,
        "allow_spinning": False,
    },
    "2 threads, spinning, stop after each run (RuntimeOptions default)": {"intra_op_threads": 2},
    "... + dynamic block base 4": {"intra_op_threads": 2, "dynamic_block_base": 4},
    "... + denormal flush": {"intra_op_threads": 2, "denormal_as_zero": True},
    "1 thread": {"intra_op_threads": 1},
}


def sweep_runtime(
    paths: dict[str, str], batches: Sequence[NDArray[np.uint8]], repeats: int
) -> dict[str, dict[str, dict[str, float]]]:
    """Inference time of each model under each ``SWEEP`` setting, settings interleaved."""
    out: dict[str, dict[str, dict[str, float]]] = {}
    for model_name, path in paths.items():
        sessions = {name: OnnxModel(path, RuntimeOptions(**opts)) for name, opts in SWEEP.items()}

        def runner(m: OnnxModel) -> Callable[[int], object]:
            return lambda k: m.run(batches[k % len(batches)])

        out[model_name] = time_blocks({name: runner(m) for name, m in sessions.items()}, repeats)
    return out


# ----------------------------------------------------------------------------- the run


def run_benchmark(args: argparse.Namespace) -> dict[str, Any]:
    frames = load_frames(Path(args.data), args.split, args.frames)
    repeats = args.repeats
    report: dict[str, Any] = {
        "machine": {
            "cpus": len(os.sched_getaffinity(0)),
            "processor": platform.processor() or platform.machine(),
            **library_versions(),
            "cpu": cpu_facts(),
            "openblas_threads": os.environ.get("OPENBLAS_NUM_THREADS", "unset"),
        },
        "frames": {"count": len(frames), "split": args.split, "jpeg_quality": JPEG_QUALITY},
        "stages": {},
    }
    stages: dict[str, dict[str, Any]] = report["stages"]
    wall, busy, own = time.perf_counter(), _busy_seconds(), _own_seconds()
    if not args.no_peak:
        report["measured_peak_gflops"] = measure_peaks()

    # --- decode
    jpegs = [f.jpeg for f in frames]
    stages["image_decode"] = time_round_robin(
        {
            "libjpeg-turbo (simplejpeg)": lambda k: decode_image(jpegs[k % len(jpegs)]),
            "OpenCV imdecode": lambda k: decode_opencv(jpegs[k % len(jpegs)]),
            "PIL": lambda k: decode_pil(jpegs[k % len(jpegs)]),
        },
        repeats,
    )
    images = [decode_image(j) for j in jpegs]
    report["frames"]["size"] = list(images[0].shape[1::-1])

    # --- preprocess
    detector = Detector(args.model, RuntimeOptions(**args.runtime))
    layout = detector.layout
    size = (layout.input_width, layout.input_height)

    tone = detector.model.info.tone_match  # the model's own preprocessing, when it has one

    def ours_pre(k: int, tone: ToneMatch | None = tone) -> NDArray[np.uint8]:
        image = images[k % len(images)]
        return to_network_input(image, letterbox_affine(image.shape[1::-1], size), size, tone)

    pre_variants: dict[str, Callable[[int], object]] = {
        PRE_OURS: ours_pre,
        "resize + pad + numpy float normalise": lambda k: naive_preprocess(
            images[k % len(images)], layout
        ),
    }
    if tone is not None:
        pre_variants[PRE_UNTONED] = lambda k: ours_pre(k, None)
    stages["preprocess"] = time_round_robin(pre_variants, repeats)
    affines = [letterbox_affine(im.shape[1::-1], size) for im in images]
    batches = [to_network_input(im, a, size, tone) for im, a in zip(images, affines, strict=True)]

    # --- inference
    import onnxruntime as ort

    source = onnx.load(args.model)
    meta = {p.key: p.value for p in source.metadata_props}
    flops = conv_flops(source)
    default_session = ort.InferenceSession(args.model, providers=["CPUExecutionProvider"])
    names = [o.name for o in default_session.get_outputs()]
    variants: dict[str, Callable[[int], object]] = {
        ORT_TUNED: lambda k: detector.model.run(batches[k % len(batches)]),
        ORT_DEFAULT: lambda k: default_session.run(names, {"image": batches[k % len(batches)]}),
    }
    tmp = tempfile.TemporaryDirectory()
    models = {ORT_TUNED: str(args.model)}
    if not args.no_fuse:
        from bench.quantize import fuse_heads

        fused_path = str(Path(tmp.name) / "fused.onnx")
        onnx.save(fuse_heads(source), fused_path)
        fused = OnnxModel(fused_path, RuntimeOptions(**args.runtime))
        variants[ORT_FUSED] = lambda k: fused.run(batches[k % len(batches)])
        models[ORT_FUSED] = fused_path
    if args.int8:
        int8 = OnnxModel(args.int8, RuntimeOptions(**args.runtime))
        variants[ORT_INT8] = lambda k: int8.run(batches[k % len(batches)])
        models[ORT_INT8] = args.int8
    inference = time_blocks(variants, repeats)
    torch_note = "skipped (--no-torch)"
    if not args.no_torch:
        try:
            eager, torch_note = torch_eager(
                Path(args.checkpoint) if args.checkpoint else None,
                meta.get("monopair.network", "{}"),
            )
        except ImportError as exc:
            torch_note = f"skipped: {exc}"
        else:
            time.sleep(0.5)
            inference |= time_blocks(
                {
                    TORCH_EAGER: lambda k: eager(batches[k % len(batches)], False),
                    TORCH_BF16: lambda k: eager(batches[k % len(batches)], True),
                },
                repeats,
            )
            want = eager(batches[0], False)
            got = detector.model.run(batches[0])
            diff = max(
                float(np.max(np.abs(got[n].astype(np.float64) - w)))
                for n, w in zip(names, want, strict=True)
                if n != PEAK_INDICES
            )
            torch_note += f"; max |ORT - torch| over the outputs {diff:.2e}"
    stages["inference"] = inference
    loads: dict[str, float] = {}
    for name, path in models.items():
        times = []
        for _ in range(3):
            tic = time.perf_counter()
            OnnxModel(path, RuntimeOptions(**args.runtime))
            times.append((time.perf_counter() - tic) * 1000.0)
        loads[name] = float(np.median(times))
    report["model_load"] = loads
    report["inference"] = {
        "model": str(args.model),
        "flops": flops,
        "torch": torch_note,
        "peak_gflops": PEAK_GFLOPS,
        "models": models,
        "runtime_options": args.runtime,
        "achieved_gflops": {
            name: flops / (s["median"] * 1e6) for name, s in inference.items() if s["n"]
        },
    }

    if not args.no_sweep:
        report["runtime_sweep"] = sweep_runtime(
            {k: v for k, v in models.items() if k != ORT_FUSED}, batches, max(20, repeats // 2)
        )

    # --- head decode, on this model's outputs for the frames
    outputs = [detector.model.run(b) for b in batches]
    no_peaks = [
        {k: v for k, v in o.items() if k not in (PEAK_SCORES, PEAK_INDICES)} for o in outputs
    ]
    config = detector.decode_config(PipelineOptions(args.score_threshold))

    def head_decode(k: int, outs: list[dict[str, NDArray]]) -> tuple[Detections, PairConstraints]:
        i = k % len(outs)
        image = images[i]
        dets, pairs = decode(
            outs[i], layout, frames[i].calib, affines[i], image.shape[1::-1], config
        )
        return with_location_sigma(dets, frames[i].calib), pairs

    stages["head_decode"] = time_round_robin(
        {
            "in-graph peaks": lambda k: head_decode(k, outputs),
            "numpy peak extraction": lambda k: head_decode(k, no_peaks),
        },
        repeats,
    )
    decoded = [head_decode(i, outputs) for i in range(len(frames))]

    # --- pair solve
    # the solve the model records (its weighting and pair sigma factor), as the service runs it
    opts = {f: replace(detector.refine_options, formulation=f) for f in Formulation}

    def solve(k: int, f: Formulation) -> object:
        dets, pairs = decoded[k % len(decoded)]
        return refine(dets, pairs, frames[k % len(frames)].calib, opts[f])

    stages["pair_solve"] = time_round_robin(
        {
            "vectorised": lambda k: solve(k, Formulation.VECTORISED),
            "per-residual blocks": lambda k: solve(k, Formulation.PER_RESIDUAL),
        },
        repeats,
    )
    report["pair_solve_frames"] = {
        "detections_per_frame": float(np.mean([len(d) for d, _ in decoded])),
        "pairs_per_frame": float(np.mean([len(p) for _, p in decoded])),
    }
    from bench.solver import NoiseModel, timing_scene

    rng = np.random.default_rng(0)
    scenes = [timing_scene(rng, 10, 15, NoiseModel()) for _ in range(20)]

    def solve10(k: int, f: Formulation) -> object:
        s = scenes[k % len(scenes)]
        return refine(s.detections, s.pairs, Calibration(s.layout.P), opts[f])

    stages["pair_solve_10_objects"] = time_round_robin(
        {
            "vectorised": lambda k: solve10(k, Formulation.VECTORISED),
            "per-residual blocks": lambda k: solve10(k, Formulation.PER_RESIDUAL),
        },
        repeats,
    )

    # --- serialize (the service's JSON answer vs FastAPI's default encoder)
    from fastapi.encoders import jsonable_encoder

    results = []
    for i in range(len(frames)):
        dets, pairs = decoded[i]
        refined, summary = detector.refine(dets, pairs, frames[i].calib)
        results.append(DetectionResult(refined, pairs, summary, images[i].shape[1::-1]))
    classes = detector.classes

    def ours_json(k: int) -> bytes:
        d = result_to_dict(results[k % len(results)], classes)
        return json.dumps(d, allow_nan=False, separators=(",", ":")).encode()

    def naive_json(k: int) -> bytes:
        d = result_to_dict(results[k % len(results)], classes)
        return json.dumps(jsonable_encoder(d), ensure_ascii=False).encode()

    stages["serialize"] = time_round_robin(
        {"result_to_dict + json.dumps": ours_json, "+ FastAPI jsonable_encoder": naive_json},
        repeats,
    )

    # --- the library call end to end (decode + detect + serialize), in process
    options = PipelineOptions(score_threshold=args.score_threshold)

    def end_to_end(k: int, d: Detector) -> bytes:
        f = frames[k % len(frames)]
        result = d.detect(decode_image(f.jpeg), f.calib, options)
        body = result_to_dict(result, classes)
        return json.dumps(body, allow_nan=False, separators=(",", ":")).encode()

    def pipeline_of(d: Detector) -> Callable[[int], bytes]:
        return lambda k: end_to_end(k, d)

    e2e: dict[str, Callable[[int], object]] = {}
    for name, path in models.items():
        d = detector if path == args.model else Detector(path, RuntimeOptions(**args.runtime))
        e2e[name] = pipeline_of(d)
    stages["in_process_total"] = time_blocks(e2e, repeats)

    # --- HTTP: the service as configured (its own thread plan and ORT settings)
    report["http"] = {}
    if not args.no_http:
        spin = {"MONOPAIR_ALLOW_SPINNING": "true"}
        runs: list[tuple[str, str, dict[str, str]]] = [
            ("fp32 export, service defaults", str(args.model), {})
        ]
        runs.append(("fp32 export, MONOPAIR_ALLOW_SPINNING=true", str(args.model), spin))
        if args.int8:
            runs.append(("int8, service defaults", str(args.int8), {}))
            runs.append(("int8, MONOPAIR_ALLOW_SPINNING=true", str(args.int8), spin))
            if int8_products_saturate():  # what the default's exact int8 products cost here
                native = {"MONOPAIR_EXACT_INT8": "false"}
                runs.append(("int8, MONOPAIR_EXACT_INT8=false", str(args.int8), native))
        for name, path, env in runs:
            result = bench_http(path, frames, args.http_requests, env)
            report["http"][name] = result.__dict__ | {"env": env}
    tmp.cleanup()
    wall = time.perf_counter() - wall
    others = (_busy_seconds() - busy) - (_own_seconds() - own)
    report["background_cpu_load"] = max(0.0, others) / (wall * report["machine"]["cpus"])
    return report


# ----------------------------------------------------------------------------- report


def _ms(s: dict[str, float]) -> str:
    return f"{s['median']:.2f} / {s['p99']:.2f}"


# (row label, stage, ours, counterparts); rows whose variants were not measured are skipped
TABLE: tuple[tuple[str, str, str, tuple[str, ...]], ...] = (
    (
        "image decode",
        "image_decode",
        "libjpeg-turbo (simplejpeg)",
        ("OpenCV imdecode", "PIL"),
    ),
    (
        "preprocess",
        "preprocess",
        PRE_OURS,
        ("resize + pad + numpy float normalise", PRE_UNTONED),
    ),
    ("inference, fp32", "inference", ORT_TUNED, (ORT_DEFAULT, TORCH_EAGER)),
    ("inference, fused heads", "inference", ORT_FUSED, (ORT_TUNED, ORT_DEFAULT, TORCH_EAGER)),
    ("inference, int8", "inference", ORT_INT8, (ORT_TUNED, ORT_DEFAULT, TORCH_EAGER)),
    ("head decode", "head_decode", "in-graph peaks", ("numpy peak extraction",)),
    ("pair solve (frames)", "pair_solve", "vectorised", ("per-residual blocks",)),
    (
        "pair solve, 10 objects / 15 pairs",
        "pair_solve_10_objects",
        "vectorised",
        ("per-residual blocks",),
    ),
    (
        "serialize (JSON)",
        "serialize",
        "result_to_dict + json.dumps",
        ("+ FastAPI jsonable_encoder",),
    ),
)


def markdown(report: dict[str, Any]) -> str:
    """The results as markdown tables (ms: median / p99; ratios of medians)."""
    stages = report["stages"]
    lines = [
        "| stage | ours | median / p99 (ms) | counterpart | median / p99 (ms) | counterpart / ours |",
        "|---|---|---|---|---|---|",
    ]
    for label, stage, ours, counterparts in TABLE:
        rows = stages[stage]
        if ours not in rows:
            continue
        base = rows[ours]
        others = [(n, rows[n]) for n in counterparts if n in rows]
        for i, (name, s) in enumerate(others):
            first = i == 0
            lines.append(
                f"| {label if first else ''} | {ours if first else ''} "
                f"| {_ms(base) if first else ''} | {name} | {_ms(s)} "
                f"| {s['median'] / base['median']:.2f}x |"
            )
    inf = report["inference"]
    lines += [
        "",
        f"Model `{Path(inf['model']).name}`: {inf['flops'] / 1e9:.2f} GFLOP per frame "
        f"(convs, counted from the ONNX graph). PyTorch: {inf['torch']}.",
        "",
        "| inference variant | median / p99 (ms) | GFLOP/s | of 143 (issue, fp32) "
        "| of 510 (issue, bf16) | of fp32 GEMM now | of bf16 GEMM now |",
        "|---|---|---|---|---|---|---|",
    ]
    measured = report.get("measured_peak_gflops", {})

    def share(g: float, peak: float | None) -> str:
        return f"{100 * g / peak:.0f}%" if peak else "-"

    for name, s in stages["inference"].items():
        g = inf["achieved_gflops"].get(name, float("nan"))
        lines.append(
            f"| {name} | {_ms(s)} | {g:.0f} | {share(g, PEAK_GFLOPS['fp32'])} "
            f"| {share(g, PEAK_GFLOPS['bf16'])} | {share(g, measured.get('fp32'))} "
            f"| {share(g, measured.get('bf16'))} |"
        )
    peaks = ", ".join(f"{k} {v:.0f}" for k, v in measured.items()) or "not measured"
    lines += [
        "",
        f"GEMM 4096^2 in this run (GFLOP/s): {peaks}. Background CPU load from other "
        f"processes during the run: {100 * report.get('background_cpu_load', 0.0):.0f}% "
        "of the machine.",
    ]
    if "runtime_sweep" in report:
        sweep = report["runtime_sweep"]
        names = list(sweep)
        lines += [
            "",
            "| ORT session options | "
            + " | ".join(f"{n}: median / p99 (ms)" for n in names)
            + " |",
            "|---|" + "---|" * len(names),
        ]
        for setting in SWEEP:
            lines.append(
                f"| {setting} | " + " | ".join(_ms(sweep[n][setting]) for n in names) + " |"
            )
    if "model_load" in report:
        lines += ["", "| session create (ms, median of 3) | |", "|---|---|"]
        lines += [f"| {k} | {v:.0f} |" for k, v in report["model_load"].items()]
    lines += ["", "| in process: decode + detect + JSON | median / p99 (ms) |", "|---|---|"]
    for name, s in stages["in_process_total"].items():
        lines.append(f"| {name} | {_ms(s)} |")
    if report["http"]:
        lines += [
            "",
            "| HTTP, concurrency 1 | round trip median / p99 (ms) | server total | "
            "server stages (median ms) | RSS after / peak in 4-way burst (MiB) |",
            "|---|---|---|---|---|",
        ]
        for name, h in report["http"].items():
            st = ", ".join(
                f"{k} {v['median']:.1f}" for k, v in h["server_stages"].items() if k != "total"
            )
            lines.append(
                f"| {name} | {_ms(h['round_trip'])} | {_ms(h['server_total'])} | {st} "
                f"| {h['rss_mb']:.0f} / {h['peak_rss_mb']:.0f} |"
            )
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--data", default=str(DEFAULT_DATA), help="rendered KITTI-layout root")
    parser.add_argument("--split", default="val")
    parser.add_argument("--frames", type=int, default=40, help="distinct frames, cycled")
    parser.add_argument("--repeats", type=int, default=200, help="timed calls per variant")
    parser.add_argument("--model", default=str(FP32_MODEL), help="fp32 ONNX export")
    parser.add_argument("--int8", default=None, help="int8 QDQ model (bench.quantize)")
    parser.add_argument(
        "--checkpoint", default=str(DEFAULT_CHECKPOINT), help="weights for PyTorch eager"
    )
    parser.add_argument(
        "--score-threshold", type=float, default=None, help="default: the model's recommendation"
    )
    parser.add_argument("--http-requests", type=int, default=100)
    parser.add_argument("--no-http", action="store_true")
    parser.add_argument("--no-torch", action="store_true")
    parser.add_argument("--no-fuse", action="store_true", help="skip the fused-heads variant")
    parser.add_argument("--no-sweep", action="store_true", help="skip the ORT options sweep")
    parser.add_argument("--no-peak", action="store_true", help="skip measuring GEMM peaks")
    parser.add_argument(
        "--runtime",
        type=json.loads,
        default={},
        help='RuntimeOptions as JSON, e.g. {"intra_op_threads": 2}',
    )
    parser.add_argument("--json", default=None, help="write the full report here")
    parser.add_argument("--markdown", default=None, help="write the tables here")
    args = parser.parse_args(argv)
    report = run_benchmark(args)
    table = markdown(report)
    print(table)
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1))
    if args.markdown:
        Path(args.markdown).write_text(table + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
