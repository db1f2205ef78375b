"""Frame iteration speed of fieldeval.logs (no JPEG decode): frames/s over a log of small
JPEG frames, for MCAP (fieldeval's chunk reader, and mcap's own decoded iteration for
comparison) and for the same log converted to a ROS 2 bag (sqlite3) and a ROS 1 bag.

``--signals LOG``: instead, the signal and ground-truth readers of the read stage on LOG
(e.g. a sample log), seconds each, with the batch decoding of fixed-layout messages and the
one read-ahead pass (as shipped) and with the per-message decoder (the fallback path).

    .venv/bin/python benchmarks/bench_read.py [--frames 2000] [--size 320x240] [--repeat 3]
    .venv/bin/python benchmarks/bench_read.py --signals sample_logs/zhou2021_E2.mcap
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))

from logfactory import convert_log  # noqa: E402

from fieldeval.logs import images, open_log  # noqa: E402
from fieldeval.logs.writer import McapLogWriter, header  # noqa: E402

T0 = 1_700_000_000_000_000_000


def write_frames(path: Path, n: int, w: int, h: int) -> int:
    rng = np.random.default_rng(0)
    base = np.full((h, w, 3), (40, 70, 110), np.uint8)
    total = 0
    with McapLogWriter(path, chunk_size=1024 * 1024) as wr:
        for i in range(n):
            img = base.copy()
            cv2.circle(img, (w // 2, (i * 7) % h), h // 6, (40, 180, 60), -1)
            img = cv2.add(img, rng.integers(0, 8, img.shape, dtype=np.uint8))
            data = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 85])[1].tobytes()
            total += len(data)
            t = T0 + i * 33_333_333
            wr.write("/camera/image/compressed", "sensor_msgs/msg/CompressedImage",
                     {"header": header(t - 10_000_000, "camera"), "format": "jpeg", "data": data}, t)
            for k in range(3):   # other traffic in the same chunks: 100 Hz pressure
                tp = t + k * 10_000_000
                wr.write("/boom/pressure", "sensor_msgs/msg/FluidPressure",
                         {"header": header(tp), "fluid_pressure": 3e5 + k, "variance": 0.0}, tp)
    return total


def best_rate(fn, n: int, repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        t = time.perf_counter()
        got = fn()
        best = min(best, time.perf_counter() - t)
        assert got == n, (got, n)
    return n / best


def read_signals(path: Path) -> dict[str, float]:
    """Seconds of each reader of the read stage on one open log, in the stage's order."""
    from fieldeval.logs import ground_truth, signals

    out = {}
    with open_log(path) as log:
        for name, fn in (("wheels", signals.read_wheels), ("pressure", signals.read_pressure),
                         ("pump", signals.read_pump), ("gt_pose", signals.read_gt_pose),
                         ("valves", signals.read_valves), ("gt_plants", ground_truth.read_gt_plants),
                         ("gt_boxes", ground_truth.read_gt_boxes), ("gt_stains", ground_truth.read_gt_stains),
                         ("camera_info", signals.read_camera_info)):
            t = time.perf_counter()
            fn(log)
            out[name] = time.perf_counter() - t
    return out


def bench_signals(path: Path, repeat: int) -> None:
    from fieldeval.logs import cdr, ground_truth

    def best():
        runs = [read_signals(path) for _ in range(repeat)]
        return {k: min(r[k] for r in runs) for k in runs[0]}

    fast = best()
    real_fixed, real_string = cdr.decode_fixed, ground_truth.cdr_string
    cdr.decode_fixed, ground_truth.cdr_string = (lambda payloads, spec: None), (lambda buf: None)
    try:
        slow = best()
    finally:
        cdr.decode_fixed, ground_truth.cdr_string = real_fixed, real_string
    print(f"{path.name}: readers of the read stage, best of {repeat}, s (batch+read-ahead / per message)")
    for k in fast:
        print(f"  {k:<12s} {fast[k]:7.4f} {slow[k]:7.4f}")
    print(f"  {'total':<12s} {sum(fast.values()):7.4f} {sum(slow.values()):7.4f}")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=2000)
    ap.add_argument("--size", default="320x240")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--signals", metavar="LOG", help="time the signal readers on LOG instead")
    a = ap.parse_args()
    if a.signals:
        bench_signals(Path(a.signals), a.repeat)
        return
    w, h = (int(v) for v in a.size.split("x"))
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        src = tmp / "frames.mcap"
        jpeg_bytes = write_frames(src, a.frames, w, h)
        print(f"{a.frames} JPEG frames {w}x{h}, mean {jpeg_bytes / a.frames / 1024:.1f} KiB, "
              f"log {src.stat().st_size / 2**20:.1f} MiB (+{3 * a.frames} pressure messages)")
        topic = "/camera/image/compressed"

        def frames(path):
            def run():
                with open_log(path) as log:
                    return sum(1 for _ in images.iter_frames(log, topic))
            return run

        def raw(path):
            def run():
                with open_log(path) as log:
                    return sum(1 for _ in log.raw_messages([topic]))
            return run

        def mcap_lib():
            from mcap.reader import make_reader
            from mcap_ros2.decoder import DecoderFactory
            with open(src, "rb") as f:
                r = make_reader(f, validate_crcs=True, decoder_factories=[DecoderFactory()])
                return sum(1 for _ in r.iter_decoded_messages(topics=[topic], log_time_order=True))

        def jpeg_decode():
            with open_log(src) as log:
                n = 0
                for fr in images.iter_frames(log, topic):
                    cv2.imdecode(np.frombuffer(fr.data, np.uint8), cv2.IMREAD_COLOR)
                    n += 1
                return n

        print(f"mcap       iter_frames        {best_rate(frames(src), a.frames, a.repeat):9.0f} frames/s")
        print(f"mcap       raw_messages       {best_rate(raw(src), a.frames, a.repeat):9.0f} frames/s")
        print(f"mcap       mcap lib (decoded) {best_rate(mcap_lib, a.frames, a.repeat):9.0f} frames/s  (reference)")
        print(f"mcap       iter_frames+imdecode {best_rate(jpeg_decode, a.frames, 1):7.0f} frames/s  (reference)")
        import tracemalloc

        with open_log(src) as log:           # memory held while iterating: one chunk, not the log
            tracemalloc.start()
            for _ in images.iter_frames(log, topic):
                pass
            peak = tracemalloc.get_traced_memory()[1]
            tracemalloc.stop()
        print(f"mcap       peak Python memory while iterating: {peak / 2**20:.1f} MiB "
              f"(log {src.stat().st_size / 2**20:.1f} MiB, 1 MiB chunks)")
        for name, dst, storage in [("ros2 sqlite", tmp / "bag2", "sqlite3"), ("ros1 bag", tmp / "b.bag", "sqlite3")]:
            convert_log(src, dst, storage)
            print(f"{name:10s} iter_frames        {best_rate(frames(dst), a.frames, a.repeat):9.0f} frames/s")


if __name__ == "__main__":
    main()
